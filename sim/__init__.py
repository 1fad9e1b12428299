"""nullguard's headless PyBullet simulator: a torque-controlled arm with ground truth.

Offline: ``run_scenario("paper", seed=0) -> Recording`` (save/load ``.npz``).
Live: ``LiveSim`` steps at 1 kHz paced to real time and takes commands between steps.
Scenarios are TOML files (``sim/scenarios/``), validated by ``sim.scenario.Scenario``.

Names are imported lazily so that ``import sim`` (and ``nullguard --help``) does not load
PyBullet.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "Collision": "forces",
    "JointTracker": "controller",
    "LiveSim": "live",
    "LiveStats": "live",
    "Mismatch": "robot",
    "QuinticTrajectory": "trajectory",
    "Recording": "recording",
    "Sample": "engine",
    "Scenario": "scenario",
    "SensorModel": "sensors",
    "SimRobot": "robot",
    "Simulation": "engine",
    "TrackerGains": "controller",
    "WrenchProfile": "forces",
    "list_scenarios": "scenario",
    "load_robot": "robot",
    "load_scenario": "scenario",
    "parse_scenario": "scenario",
    "random_scenario": "generator",
    "run_scenario": "runner",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        value = getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'sim' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
