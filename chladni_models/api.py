"""Public API, grouped by pipeline stage (import from here in other lab tools)."""

# ruff: noqa: F401
# isort: skip_file
# (the grouping by stage is the point of this module, so imports are not sorted alphabetically)

# --- Plate model, its format, provenance and errors
from .errors import InputError
from .fileio import atomic_path, provenance, read_parquet_table, sha256_file, write_parquet_table
from .notes import chromatic_notes, frequency_to_name, note_name, notes_table, resolve_notes
from .plate_model import COLUMNS, FIELDS, FORMAT_VERSION, PlateModel
from .compare import compare_models
from .plotting import plot_fields
from .realism import REAL_PLATE_RANGES, plate_statistics

# --- Import of the lab's MATLAB maps
from .matlab import read_mat_maps, read_mode_info

# --- Physical reference plate (ground truth)
from .reference_plate import ReferencePlateParameters, draw_parameters, reference_plate

# --- Recordings, synthetic recordings, tracking and samples
from .recording import Recording, homography, mm_to_px, open_recording, px_to_mm, read_plays
from .synth_recording import TRUTH_FILE, SynthRecordingParameters, synth_recording
from .tracking import TRACK_COLUMNS, DetectionParameters, track, track_recording
from .samples import SAMPLE_COLUMNS, displacement_errors, extract_samples, samples_from_recording

# --- Plate-model fitting
from .fitting import NotFittedError, PlateFitter
from .synthetic_samples import draw_samples, samples_metadata

# --- Simulation, environment and model-based reference controllers
from .simulator import Simulator, distance_to_target, progress_reward
from .envs import ENV_ID, PlateEnv, Rig, SimulatedRig
from .controllers import CONTROLLERS, DPController, GreedyController, RandomController, make_controller, rollout
