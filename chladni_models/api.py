"""Public API, grouped by pipeline stage: every public name of the library (import from here in other lab tools).

Each name is the one its module lists in ``__all__`` (``tests/test_api.py`` checks that this module exports
exactly their union); the modules' docstrings say what each stage does.
"""

# isort: skip_file
# (the grouping by stage is the point of this module, so imports are not sorted alphabetically)


# --- Errors, file IO and provenance, worker pools, table contracts, notes
from .errors import InputError
from .fileio import (
    METADATA_KEY, atomic_folder, atomic_path, atomic_paths, check_output_file, check_output_files,
    check_output_folder, interrupts_deferred, json_safe, provenance, read_parquet_table, sha256_file, source_record,
    write_parquet_table,
)
from .workers import process_pool
from .tables import (
    KINDS, LEARNING_LOG, NOTES, PLATE_FIELDS, PLATE_MODEL, PLAYS, SAMPLES, TRACKS, TRAJECTORIES, TRAJECTORY_COLUMNS,
    TRUTH_TRACKS, TableKind, normalise_notes, notes_records, read_table, table_metadata,
)
from .notes import (
    DEFAULT_DURATION_MS, DEFAULT_N_NOTES, NOTE_COLUMNS, as_note_indices, chromatic_notes, frequency_to_name,
    note_name, notes_table, parse_note, resolve_notes,
)

# --- Plate models: the format, comparison, plots, realism statistics
from .plate_model import COLUMNS, FIELDS, FORMAT_VERSION, MIN_NODE_SPACING_FRACTION, PlateModel
from .compare import compare_models, weighted_median
from .plotting import FIGURE_FORMATS, check_figure_path, note_label, plate_axes, plot_fields, save_figure
from .realism import REAL_PLATE_RANGES, plate_statistics

# --- Import of the lab's MATLAB maps
from .matlab import read_mat_maps, read_mode_info, write_mat_maps

# --- Physical reference plate (ground truth)
from .reference_plate import ReferencePlateParameters, draw_parameters, reference_plate

# --- Recordings, synthetic recordings, tracking and samples
from .recording import (
    DEFAULT_PARTICLE_DIAMETER_MM, IMAGE_SUFFIXES, PAIR_PATTERN, PLAYS_COLUMNS, RECORDING_FORMAT_VERSION,
    VIDEO_SUFFIXES, FrameSource, Recording, corner_list, homography, load_json, mm_to_px, notes_from_info,
    open_recording, pair_filename, plate_size_from_info, px_to_mm, read_plays,
)
from .synth_recording import TRUTH_FILE, SynthRecordingParameters, synth_recording
from .tracking import (
    TRACK_COLUMNS, DetectionParameters, detect_frame, detect_frames, detection_parameters, link_pairs, link_video,
    track, track_recording,
)
from .samples import SAMPLE_COLUMNS, displacement_errors, extract_samples, pool_samples, samples_from_recording
from .synthetic_samples import SAMPLES_TABLE_COLUMNS, draw_samples, samples_metadata

# --- Plate-model fitting: the LOESS engine and the fitter
from .loess import (
    AUTO_SPANS, ROBUST_CUTOFF, FitSettings, NoteFit, engine_version, fit_note, loess_fit, loess_predict,
    skmisc_points,
)
from .fitting import InvalidParameterError, NotFittedError, PlateFitter

# --- Episode rules, simulation, the Gymnasium environment and the reference controllers
from .task import (
    EVAL_MAX_PLAYS, START_MODES, TOLERANCE_MM, TRAIN_MAX_PLAYS, EpisodeSummary, Task, as_positions,
    distance_to_target, draw_starts, episode_end, keep_last_known, progress_reward, reached, summarise,
)
from .simulator import MAX_TABLE_BYTES, NOISE_MODES, Simulator, load_model
from .envs import ENV_ID, PlateEnv, Rig, SimulatedRig
from .controllers import (
    CONTROLLERS, Controller, DPController, GreedyController, RandomController, RolloutResult, make_controller,
    rollout,
)

# --- Learning, run folders, evaluation and the report
from .learning import (
    ALGORITHMS, DEFAULT_ALGORITHM, Algorithm, EnsembleMLP, EpisodeRecord, EvaluationResult, Learner,
    LinearEpsilonConfig, MLPConfig, MLPLearner, PaperConfig, PaperLearner, PaperNetworks, RBFConfig, RBFLearner,
    RBFNetwork, TrainingResult, TrainingState, Transitions, algorithm_of, config_from_dict, config_to_dict, evaluate,
    levenberg_marquardt, make_learner, probe_states, q_targets_paper, run_episode, scale_inputs, train,
)
from .policy import (
    CHECKPOINT_EVERY, CHECKPOINT_FILE, PARTIAL_SUFFIX, POLICY_FILE, POLICY_VERSION, SNAPSHOTS_FILE, TRAINING_FILE,
    WEIGHTS_FILE, load_checkpoint, load_policy, locate_model, model_record, partial_path, read_training,
    run_model_path, save_checkpoint, save_policy, save_snapshots, training_lock, write_training,
)
from .evaluation import (
    BASELINES, RunEvaluation, evaluate_run, evaluation_frame, export_csv, read_evaluation, wilson_interval,
)
from .report import DIVERGENCE_FACTOR, PAPER, write_report

# --- Assembly of many particles into a shape
from .assembly import (
    BUILTIN_SHAPES, AcoShapeController, AssemblyResult, Placement, aligned_cost, assign, builtin_mask, drop_strays,
    feasible_rotations, kabsch, kabsch_fit, read_mask, read_points_csv, rollout_assembly, rotation_matrix,
    target_points,
)

# --- The rig: configuration and signal outputs
from .rig import (
    CAMERA_BACKENDS, DEFAULT_MAX_LOST_FRAMES, DEFAULT_RAMP_MS, DEFAULT_SETTLE_MS, MIN_SAMPLES_PER_CYCLE,
    RIG_FORMAT_VERSION, SIGNAL_BACKENDS, CameraConfig, NidaqmxOutput, NullOutput, PlayRecord, RigConfig, SafetyConfig,
    SignalConfig, SignalOutput, SoundDeviceOutput, open_signal_output, read_rig_config, tone,
)

__all__ = [
    "ALGORITHMS",
    "AUTO_SPANS",
    "BASELINES",
    "BUILTIN_SHAPES",
    "CAMERA_BACKENDS",
    "CHECKPOINT_EVERY",
    "CHECKPOINT_FILE",
    "COLUMNS",
    "CONTROLLERS",
    "DEFAULT_ALGORITHM",
    "DEFAULT_DURATION_MS",
    "DEFAULT_MAX_LOST_FRAMES",
    "DEFAULT_N_NOTES",
    "DEFAULT_PARTICLE_DIAMETER_MM",
    "DEFAULT_RAMP_MS",
    "DEFAULT_SETTLE_MS",
    "DIVERGENCE_FACTOR",
    "ENV_ID",
    "EVAL_MAX_PLAYS",
    "FIELDS",
    "FIGURE_FORMATS",
    "FORMAT_VERSION",
    "IMAGE_SUFFIXES",
    "KINDS",
    "LEARNING_LOG",
    "MAX_TABLE_BYTES",
    "METADATA_KEY",
    "MIN_NODE_SPACING_FRACTION",
    "MIN_SAMPLES_PER_CYCLE",
    "NOISE_MODES",
    "NOTES",
    "NOTE_COLUMNS",
    "PAIR_PATTERN",
    "PAPER",
    "PARTIAL_SUFFIX",
    "PLATE_FIELDS",
    "PLATE_MODEL",
    "PLAYS",
    "PLAYS_COLUMNS",
    "POLICY_FILE",
    "POLICY_VERSION",
    "REAL_PLATE_RANGES",
    "RECORDING_FORMAT_VERSION",
    "RIG_FORMAT_VERSION",
    "ROBUST_CUTOFF",
    "SAMPLES",
    "SAMPLES_TABLE_COLUMNS",
    "SAMPLE_COLUMNS",
    "SIGNAL_BACKENDS",
    "SNAPSHOTS_FILE",
    "START_MODES",
    "TOLERANCE_MM",
    "TRACKS",
    "TRACK_COLUMNS",
    "TRAINING_FILE",
    "TRAIN_MAX_PLAYS",
    "TRAJECTORIES",
    "TRAJECTORY_COLUMNS",
    "TRUTH_FILE",
    "TRUTH_TRACKS",
    "VIDEO_SUFFIXES",
    "WEIGHTS_FILE",
    "AcoShapeController",
    "Algorithm",
    "AssemblyResult",
    "CameraConfig",
    "Controller",
    "DPController",
    "DetectionParameters",
    "EnsembleMLP",
    "EpisodeRecord",
    "EpisodeSummary",
    "EvaluationResult",
    "FitSettings",
    "FrameSource",
    "GreedyController",
    "InputError",
    "InvalidParameterError",
    "Learner",
    "LinearEpsilonConfig",
    "MLPConfig",
    "MLPLearner",
    "NidaqmxOutput",
    "NotFittedError",
    "NoteFit",
    "NullOutput",
    "PaperConfig",
    "PaperLearner",
    "PaperNetworks",
    "Placement",
    "PlateEnv",
    "PlateFitter",
    "PlateModel",
    "PlayRecord",
    "RBFConfig",
    "RBFLearner",
    "RBFNetwork",
    "RandomController",
    "Recording",
    "ReferencePlateParameters",
    "Rig",
    "RigConfig",
    "RolloutResult",
    "RunEvaluation",
    "SafetyConfig",
    "SignalConfig",
    "SignalOutput",
    "SimulatedRig",
    "Simulator",
    "SoundDeviceOutput",
    "SynthRecordingParameters",
    "TableKind",
    "Task",
    "TrainingResult",
    "TrainingState",
    "Transitions",
    "algorithm_of",
    "aligned_cost",
    "as_note_indices",
    "as_positions",
    "assign",
    "atomic_folder",
    "atomic_path",
    "atomic_paths",
    "builtin_mask",
    "check_figure_path",
    "check_output_file",
    "check_output_files",
    "check_output_folder",
    "chromatic_notes",
    "compare_models",
    "config_from_dict",
    "config_to_dict",
    "corner_list",
    "detect_frame",
    "detect_frames",
    "detection_parameters",
    "displacement_errors",
    "distance_to_target",
    "draw_parameters",
    "draw_samples",
    "draw_starts",
    "drop_strays",
    "engine_version",
    "episode_end",
    "evaluate",
    "evaluate_run",
    "evaluation_frame",
    "export_csv",
    "extract_samples",
    "feasible_rotations",
    "fit_note",
    "frequency_to_name",
    "homography",
    "interrupts_deferred",
    "json_safe",
    "kabsch",
    "kabsch_fit",
    "keep_last_known",
    "levenberg_marquardt",
    "link_pairs",
    "link_video",
    "load_checkpoint",
    "load_json",
    "load_model",
    "load_policy",
    "locate_model",
    "loess_fit",
    "loess_predict",
    "make_controller",
    "make_learner",
    "mm_to_px",
    "model_record",
    "normalise_notes",
    "note_label",
    "note_name",
    "notes_from_info",
    "notes_records",
    "notes_table",
    "open_recording",
    "open_signal_output",
    "pair_filename",
    "parse_note",
    "partial_path",
    "plate_axes",
    "plate_size_from_info",
    "plate_statistics",
    "plot_fields",
    "pool_samples",
    "probe_states",
    "process_pool",
    "progress_reward",
    "provenance",
    "px_to_mm",
    "q_targets_paper",
    "reached",
    "read_evaluation",
    "read_mask",
    "read_mat_maps",
    "read_mode_info",
    "read_parquet_table",
    "read_plays",
    "read_points_csv",
    "read_rig_config",
    "read_table",
    "read_training",
    "reference_plate",
    "resolve_notes",
    "rollout",
    "rollout_assembly",
    "rotation_matrix",
    "run_episode",
    "run_model_path",
    "samples_from_recording",
    "samples_metadata",
    "save_checkpoint",
    "save_figure",
    "save_policy",
    "save_snapshots",
    "scale_inputs",
    "sha256_file",
    "skmisc_points",
    "source_record",
    "summarise",
    "synth_recording",
    "table_metadata",
    "target_points",
    "tone",
    "track",
    "track_recording",
    "train",
    "training_lock",
    "weighted_median",
    "wilson_interval",
    "write_mat_maps",
    "write_parquet_table",
    "write_report",
    "write_training",
]
