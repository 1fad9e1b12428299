"""A robot's side of the nullguard wire for bridges: publish `state`, answer `info`.

What `nullguard ros2-bridge` and `nullguard play` are to the detector: a robot like the
simulator (`sim/serve.py`), publishing `<prefix>/robot/<id>/state` and serving the `info`
queryable of its model from our own thread (Zenoh callbacks never call Zenoh).
"""

from __future__ import annotations

import contextlib
import logging
import threading
from typing import Any

import numpy as np

from detector import RobotModel, wire
from detector.resolve import info_for
from detector.transport import Keys

log = logging.getLogger("nullguard.bridge")


def info_of(model: RobotModel, locked_joints: tuple[str, ...] = ()) -> wire.Info:
    """The `info` message describing `model`."""
    return info_for(model, model.urdf_path, locked_joints)


class RobotPublisher:
    """Publishes one robot's `state` samples on `session` and answers its `info` queries."""

    def __init__(self, session: Any, prefix: str, robot_id: str, model: RobotModel,
                 locked_joints: tuple[str, ...] = (), info: wire.Info | None = None):
        import zenoh

        self.keys = Keys(prefix)
        self.robot_id = robot_id
        self.model = model
        self.info = info or info_of(model, locked_joints)
        self._info_payload = self.info.to_json()
        self._zenoh = zenoh
        self._pub = session.declare_publisher(
            self.keys.state(robot_id), encoding=zenoh.Encoding.APPLICATION_JSON,
            express=True, congestion_control=zenoh.CongestionControl.BLOCK)
        self._queryable = session.declare_queryable(self.keys.info(robot_id),
                                                    zenoh.handlers.FifoChannel(64))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._answer, name="info", daemon=True)
        self._thread.start()
        self.published = 0

    def publish(self, stamp: float, seq: int, q: np.ndarray, dq: np.ndarray,
                tau_m: np.ndarray, names: tuple[str, ...] | None = None) -> None:
        """One `state` sample: stamp [s] (wall clock), seq, q, q̇, τ_m in `names`' order
        (default: the model's)."""
        msg = wire.State(float(stamp), int(seq), names or self.model.joint_names,
                         np.asarray(q, float).tolist(), np.asarray(dq, float).tolist(),
                         np.asarray(tau_m, float).tolist())
        self._pub.put(msg.to_json())
        self.published += 1

    def _answer(self) -> None:
        key = self.keys.info(self.robot_id)
        while not self._stop.is_set():
            query = self._queryable.try_recv()
            if query is None:
                self._stop.wait(0.01)
                continue
            try:
                query.reply(key, self._info_payload,
                            encoding=self._zenoh.Encoding.APPLICATION_JSON)
            finally:
                query.drop()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        for ent in (self._queryable, self._pub):
            with contextlib.suppress(Exception):
                ent.undeclare()
