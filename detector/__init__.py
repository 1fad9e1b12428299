"""nullguard's detector core: dynamics, momentum observer, null-space index and decisions.

Pure numerics (Pinocchio + NumPy); no PyBullet, FastAPI, uvicorn or Viser. The Zenoh service
(`detector.service`) is a thin adapter beside it.
"""

from .calibration import NoiseModel, calibrate, fit_noise_model
from .decision import (
    BASE_RULES,
    RULES,
    SEQUENTIAL_RULES,
    DetectionResult,
    Detector,
    DetectorConfig,
    Event,
    compile_kernels,
)
from .detectability import DetectabilityMap, detectability_along, detectability_map
from .errors import ConfigError, InputError, ModelError, NullguardError, WireError
from .model import RobotModel, Terms
from .nullspace import (
    Detectability,
    IndexResult,
    NullSpace,
    collision_index,
    detectability,
    normalized_score,
    null_space,
    task_rows,
)
from .observer import MomentumObserver
from .replay import Replay, TrajectoryTerms, replay, replay_stats
from .robots import PRESETS, RobotSpec, robot_spec

__all__ = [
    "BASE_RULES",
    "PRESETS",
    "RULES",
    "SEQUENTIAL_RULES",
    "ConfigError",
    "Detectability",
    "DetectabilityMap",
    "DetectionResult",
    "Detector",
    "DetectorConfig",
    "Event",
    "IndexResult",
    "InputError",
    "ModelError",
    "MomentumObserver",
    "NoiseModel",
    "NullSpace",
    "NullguardError",
    "Replay",
    "RobotModel",
    "RobotSpec",
    "Terms",
    "TrajectoryTerms",
    "WireError",
    "calibrate",
    "collision_index",
    "compile_kernels",
    "detectability",
    "detectability_along",
    "detectability_map",
    "fit_noise_model",
    "normalized_score",
    "null_space",
    "replay",
    "replay_stats",
    "robot_spec",
    "task_rows",
]
