"""The live dashboard: FastAPI app (REST + /ws), Viser 3D view, and the serve / demo commands.

Names are imported lazily so that `nullguard --help` (which imports `server.cli`) does not pay
for FastAPI, Zenoh and Viser.
"""

from __future__ import annotations

import importlib
from typing import Any

_WHERE = {
    "create_app": "app", "DashboardOptions": "app",
    "ZenohHub": "hub", "RobotFeed": "buffers", "TraceRing": "buffers",
    "Broadcaster": "stream", "ArmScene": "scene",
    "InjectBody": "schemas", "WrenchBody": "schemas", "ErrorBody": "schemas",
    "ScenarioBody": "schemas", "PauseBody": "schemas", "ResetBody": "schemas",
    "ThresholdsBody": "schemas", "ClearBody": "schemas",
    "check_bind": "security",
}
__all__ = sorted(_WHERE)


def __getattr__(name: str) -> Any:
    if name not in _WHERE:
        raise AttributeError(f"module 'server' has no attribute {name!r}")
    return getattr(importlib.import_module(f".{_WHERE[name]}", __name__), name)
