"""The public API for other lab tools, by pipeline stage: the few dozen names a script needs.

Everything else is importable from its stage package (``chladni_models.tracking``, ``chladni_models.runs``, ...),
whose ``__all__`` lists what it offers; those names may move between releases more freely than these.

Example::

    from chladni_models import api

    model = api.fit_video(["raw_videos/session1"]).model
    run = api.new_run("out/run", "plate.parquet", start=[(10, 10)], target=[(40, 10)])
    api.train_run(run)
    print(api.evaluate_run("out/run", model).success_rate)
"""

# isort: skip_file
# (the grouping by stage is the point of this module, so imports are not sorted alphabetically)

# --- Foundations: errors, the chromatic scale, table contracts, the episode rules
from .core.errors import InputError
from .core.notes import chromatic_notes
from .core.tables import read_table
from .core.task import TOLERANCE_MM, Task, progress_reward

# --- Plate models: the format, the lab's MATLAB maps, a synthetic truth, comparison and figures
from .plates.model import PlateModel
from .plates.matlab import read_mat_maps, write_mat_maps
from .plates.reference import reference_plate
from .plates.compare import compare_models
from .plates.plotting import plot_fields

# --- Recordings: reading one, and synthetic recordings with known truth
from .recordings.folder import Recording, open_recording
from .recordings.synthetic import synth_recording

# --- Tracking: recordings to particle tracks
from .tracking import track, track_recording

# --- Fitting: tracks to displacement samples to a plate model; the lab's one command
from .fitting.samples import extract_samples, samples_from_recording
from .fitting.fitter import PlateFitter
from .fitting.video import fit_video

# --- Simulation: the simulator, the Gymnasium environment, the reference controllers
from .simulation.simulator import Simulator
from .simulation.env import ENV_ID, PlateEnv
from .simulation.controllers import GreedyController, RandomController, make_controller
from .simulation.dp import DPController
from .simulation.rollout import rollout

# --- Learning: the learners by name
from .learning import ALGORITHMS, config_from_dict, make_learner, train

# --- Runs: a learner trained into a run folder and evaluated beside the controllers
from .runs.training import new_run, train_run
from .runs.folder import load_policy
from .runs.evaluation import evaluate_run, read_evaluation

# --- Report: the HTML page of a run
from .report import write_report

# --- Rig: the closed loop on a real or virtual plate
from .rig import open_rig, read_rig_config

# --- Assembly: many particles into a shape
from .assembly import ASSEMBLY_ENV_ID, run_assembly, target_points

# --- Sweeps on Dask
from .sweep import read_sweep, run_sweep

__all__ = [  # noqa: RUF022 (grouped by stage, as the imports)
    # foundations
    "InputError", "chromatic_notes", "read_table", "TOLERANCE_MM", "Task", "progress_reward",
    # plates
    "PlateModel", "read_mat_maps", "write_mat_maps", "reference_plate", "compare_models", "plot_fields",
    # recordings
    "Recording", "open_recording", "synth_recording",
    # tracking
    "track", "track_recording",
    # fitting
    "extract_samples", "samples_from_recording", "PlateFitter", "fit_video",
    # simulation
    "Simulator", "ENV_ID", "PlateEnv", "GreedyController", "RandomController", "make_controller", "DPController",
    "rollout",
    # learning
    "ALGORITHMS", "config_from_dict", "make_learner", "train",
    # runs
    "new_run", "train_run", "load_policy", "evaluate_run", "read_evaluation",
    # report
    "write_report",
    # rig
    "open_rig", "read_rig_config",
    # assembly
    "ASSEMBLY_ENV_ID", "run_assembly", "target_points",
    # sweeps
    "read_sweep", "run_sweep",
]
