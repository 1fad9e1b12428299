"""nullguard's detector core: dynamics, momentum observer, null-space index and decisions.

Pure numerics (Pinocchio + NumPy); no PyBullet, FastAPI, uvicorn or Viser. The Zenoh service
(`detector.service`) is a thin adapter beside it.
"""

from .calibration import calibrate
from .decision import (
    BASE_RULES,
    RULES,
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
from .replay import Replay, replay
from .robots import PRESETS, RobotSpec, robot_spec

__all__ = [
    "BASE_RULES",
    "PRESETS",
    "RULES",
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
    "NullSpace",
    "NullguardError",
    "Replay",
    "RobotModel",
    "RobotSpec",
    "Terms",
    "WireError",
    "calibrate",
    "collision_index",
    "compile_kernels",
    "detectability",
    "detectability_along",
    "detectability_map",
    "normalized_score",
    "null_space",
    "replay",
    "robot_spec",
    "task_rows",
]
