"""`nullguard ros2-bridge`: live ROS 2 JointState over rmw_zenoh into nullguard, no ROS 2.

    ROS 2 node (rmw_zenoh_cpp) ──put──▶ ROS 2 Zenoh router ──▶ this bridge (client mode)
        key <domain>/<topic>/sensor_msgs::msg::dds_::JointState_/* , CDR payload + attachment
        ──detector.ros2 (rosbags CDR, joints by name)──▶ <prefix>/robot/<id>/state ──▶ detect

Two Zenoh sessions: one in client mode to the ROS 2 router (`--ros2-connect`, default
rmw_zenoh's `tcp/127.0.0.1:7447`), one on nullguard's own network (the usual `--zenoh-*`
settings), so the two can be different Zenoh networks. The type hash chunk is a wildcard:
any ROS 2 release's JointState definition is accepted (they decode the same).

`seq` is the attachment's sequence number (a new publisher GID counts as a restart, which
re-initializes the detector's observer); `stamp` is the message's header stamp, or for a
stream whose first message has none, the attachment's source timestamp (one clock per
stream: a message without a header stamp in a stream timed by them is dropped, counted).
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from dataclasses import dataclass
from typing import Any

from detector import RobotModel
from detector.errors import InputError, WireError
from detector.health import Rejects
from detector.ros2 import Attachment, JointMap, decode_joint_state, topic_key
from detector.settings import Settings
from detector.transport import explicit_config, open_session

from .producer import RobotPublisher

log = logging.getLogger("nullguard.ros2")
ROS2_ROUTER = "tcp/127.0.0.1:7447"


@dataclass
class BridgeStats(Rejects):
    received: int = 0
    published: int = 0
    restarts: int = 0

    def bad(self, reason: str, text: str) -> None:
        so_far = self.count_invalid(reason, text)
        if so_far == 1 or so_far % 1000 == 0:
            log.warning("ros2: %s (%d so far): %s", reason, so_far, text)


class Ros2Bridge:
    """Subscribes to one rmw_zenoh JointState topic, republishes it as nullguard `state`."""

    def __init__(self, settings: Settings, model: RobotModel, topic: str = "/joint_states",
                 domain_id: int = 0, ros2_connect: list[str] | None = None,
                 effort_sign: float = 1.0, locked_joints: tuple[str, ...] = (),
                 session: Any = None, joint_prefix: str = ""):
        self.settings = settings
        self.model = model
        self.key = topic_key(topic, domain_id)
        self.ros2_connect = ros2_connect or [ROS2_ROUTER]
        self.map = JointMap(model.joint_names, effort_sign, joint_prefix)
        self.locked = locked_joints
        self.stats = BridgeStats()
        self._session = session
        self._gid: bytes | None = None
        self._header_clock: bool | None = None  # the stream's clock, from its first sample

    def _sample(self, payload: bytes, attachment: bytes | None) -> tuple[float, int, Any] | None:
        """(stamp, seq, (q, dq, tau)) of one ROS 2 sample; None if invalid (counted)."""
        st = self.stats
        try:
            js = decode_joint_state(payload)
            qdt = self.map(js)
        except (WireError, InputError) as exc:
            st.bad("decode" if isinstance(exc, WireError) else "joints", str(exc))
            return None
        att = None
        if attachment:
            try:
                att = Attachment.from_bytes(attachment)
            except WireError as exc:
                st.bad("attachment", str(exc))
        if att is not None:
            if self._gid is not None and att.gid != self._gid:
                st.restarts += 1  # another publisher (a restarted driver): seq starts anew
                log.info("ros2: new publisher GID %s: treated as a restart", att.gid.hex())
                self._header_clock = None
            self._gid = att.gid
            seq = max(att.sequence_number, 0)
        else:
            seq = st.received
        # one clock per stream, as its first sample has it: the header stamps, or (none
        # there) the publisher's source timestamp; never mixed sample by sample (a driver's
        # header clock and the source clock differ: sim time against wall time)
        if self._header_clock is None:
            self._header_clock = bool(js.stamp_ns)
        if self._header_clock:
            if not js.stamp_ns:
                st.bad("stamp", "a JointState without a header stamp in a stream timed by "
                       "its header stamps: dropped")
                return None
            return js.stamp, seq, qdt
        return (att.source_timestamp_ns * 1e-9 if att else time.time()), seq, qdt

    def run(self, stop: threading.Event, max_samples: int | None = None) -> BridgeStats:
        """Bridge until `stop` is set (or `max_samples` were published)."""
        import zenoh

        ros = zenoh.open(explicit_config(connect=self.ros2_connect, mode="client"))
        own = self._session is None
        session = self._session if not own else open_session(self.settings, None)
        robot = RobotPublisher(session, self.settings.prefix, self.settings.robot_id,
                               self.model, self.locked)
        sub = ros.declare_subscriber(self.key, zenoh.handlers.FifoChannel(8192))
        log.info("ros2: %s (client of %s) → %s", self.key, ",".join(self.ros2_connect),
                 robot.keys.state(self.settings.robot_id))
        try:
            while not stop.is_set():
                sample = sub.try_recv()
                if sample is None:
                    stop.wait(0.0005)
                    continue
                self.stats.received += 1
                att = sample.attachment
                out = self._sample(sample.payload.to_bytes(),
                                   att.to_bytes() if att is not None else None)
                if out is None:
                    continue
                stamp, seq, (q, dq, tau) = out
                robot.publish(stamp, seq, q, dq, tau)
                self.stats.published += 1
                if max_samples is not None and self.stats.published >= max_samples:
                    break
        finally:
            with contextlib.suppress(Exception):
                sub.undeclare()
            robot.close()
            ros.close()
            if own:
                session.close()
        return self.stats
