"""nullguard's detector core: dynamics, momentum observer, null-space index and decisions.

Pure numerics (Pinocchio + NumPy); no PyBullet, FastAPI, uvicorn or Viser. The Zenoh service
(`detector.service`) is a thin adapter beside it.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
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

_LAZY = {  # name → submodule: `import detector` stays cheap (the CLI, HEALTHCHECKs)
    "NoiseModel": "calibration",
    "calibrate": "calibration",
    "fit_noise_model": "calibration",
    "BASE_RULES": "decision",
    "RULES": "decision",
    "SEQUENTIAL_RULES": "decision",
    "DetectionResult": "decision",
    "Detector": "decision",
    "DetectorConfig": "decision",
    "Event": "decision",
    "compile_kernels": "decision",
    "DetectabilityMap": "detectability",
    "detectability_along": "detectability",
    "detectability_map": "detectability",
    "ConfigError": "errors",
    "InputError": "errors",
    "ModelError": "errors",
    "NullguardError": "errors",
    "WireError": "errors",
    "RobotModel": "model",
    "Terms": "model",
    "Detectability": "nullspace",
    "IndexResult": "nullspace",
    "NullSpace": "nullspace",
    "collision_index": "nullspace",
    "detectability": "nullspace",
    "normalized_score": "nullspace",
    "null_space": "nullspace",
    "task_rows": "nullspace",
    "MomentumObserver": "observer",
    "Replay": "replay",
    "TrajectoryTerms": "replay",
    "replay": "replay",
    "replay_stats": "replay",
    "PRESETS": "robots",
    "RobotSpec": "robots",
    "robot_spec": "robots",
}


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))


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
