"""Live detectability: which links and world directions a collision would show up in, right now.

A thin adapter on `detector.detectability`: per robot, a `RobotModel` built from the robot's
`info` (URDF, end-effector frame, locked joints) and the detector's task dims (from its
`info/detector` configuration), evaluated at the newest `state` no more than `MIN_PERIOD_S`
apart (the result is cached). Pure Pinocchio / numpy; callers run it in a worker thread.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

import numpy as np

from detector.detectability import DetectabilityMap, detectability_map
from detector.errors import NullguardError
from detector.model import RobotModel
from detector.resolve import description_path

from .hub import ZenohHub

log = logging.getLogger(__name__)

#: recompute at most this often [s]
MIN_PERIOD_S = 0.25


class LiveDetectability:
    def __init__(self, hub: ZenohHub) -> None:
        self.hub = hub
        self._models: dict[str, RobotModel | None] = {}
        self._cache: dict[str, tuple[float, dict[str, Any]]] = {}
        self._lock = threading.Lock()

    def _model(self, robot_id: str, info: dict[str, Any]) -> RobotModel | None:
        if robot_id not in self._models:
            try:
                self._models[robot_id] = RobotModel.from_urdf(
                    description_path(info), info["ee_frame"],
                    tuple(info.get("locked_joints") or ()))
            except (NullguardError, KeyError, OSError) as exc:
                log.warning("no detectability for %s: %s", robot_id, exc)
                self._models[robot_id] = None
        return self._models[robot_id]

    def current(self, robot_id: str) -> dict[str, Any] | None:
        """The map at the newest state as a JSON-ready dict (None: no model or no state yet)."""
        feed = self.hub.feed(robot_id)
        if feed is None:
            return None
        with self._lock:
            cached = self._cache.get(robot_id)
            if cached is not None and time.monotonic() - cached[0] < MIN_PERIOD_S:
                return cached[1]
            with feed.lock:
                info, det, pose = feed.info, feed.detector_info, feed.last_position()
            if info is None or pose is None:
                return None
            model = self._model(robot_id, info)
            if model is None:
                return None
            q = self._q(model, pose[0], pose[1])
            task_dims = ((det or {}).get("config") or {}).get("task_dims")
            try:
                dmap = detectability_map(model, q, task_dims=task_dims)
            except NullguardError as exc:
                log.warning("detectability for %s failed: %s", robot_id, exc)
                return None
            out = {**dmap.to_dict(), "stamp": pose[2],
                   "link_origins_world": self._origins(model, q, dmap)}
            self._cache[robot_id] = (time.monotonic(), out)
            return out

    @staticmethod
    def _q(model: RobotModel, names: list[str], position: list[float]) -> np.ndarray:
        """Positions by joint name in the model's joint order (unknown joints at 0)."""
        by_name = dict(zip(names, position, strict=False))
        return np.array([float(by_name.get(j, 0.0)) for j in model.joint_names])

    @staticmethod
    def _origins(model: RobotModel, q: np.ndarray, dmap: DetectabilityMap) -> list[list[float]]:
        return [model.frame_pose(q, link)[:3, 3].tolist() for link in dmap.links]
