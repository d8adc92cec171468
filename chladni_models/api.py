"""Public API, grouped by pipeline stage (import from here in other lab tools)."""

# ruff: noqa: F401
# Plate model and its format
from .compare import compare_models

# Simulation, environment and model-based reference controllers
from .controllers import CONTROLLERS, DPController, GreedyController, RandomController, make_controller, rollout
from .envs import ENV_ID, PlateEnv, Rig, SimulatedRig
from .errors import InputError
from .fileio import atomic_path, provenance, read_parquet_table, sha256_file, write_parquet_table

# Import of the lab's MATLAB maps
from .matlab import read_mat_maps, read_mode_info
from .notes import chromatic_notes, frequency_to_name, note_name, notes_table, resolve_notes
from .plate_model import COLUMNS, FIELDS, FORMAT_VERSION, PlateModel
from .plotting import plot_fields
from .realism import REAL_PLATE_RANGES, plate_statistics

# Physical reference plate (ground truth)
from .reference_plate import ReferencePlateParameters, draw_parameters, reference_plate
from .simulator import Simulator, distance_to_target, progress_reward
