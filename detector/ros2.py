"""ROS 2 `sensor_msgs/msg/JointState` without ROS 2: CDR, joint mapping, rmw_zenoh names.

Pure code, no I/O. CDR (de)serialization is `rosbags`' own (its typestore of ROS 2 Jazzy
message definitions), so the bytes are those any ROS 2 tool reads and writes. What a
JointState means to nullguard:

- `position` q [rad], `velocity` q̇ [rad/s], `effort` τ_m [Nm], in the order of `name`;
  any order and any extra joints (a gripper, a mobile base) are fine: `JointMap` picks the
  model's joints by name.
- Effort sign convention: nullguard's is M q̈ + C q̇ + g = τ_m + τ_ext (DESIGN.md §1), i.e.
  `effort` is the torque the drive applies to the link (positive along the joint axis).
  That is what ros2_control's effort state interface, lbr_fri_ros2_stack's measured torque
  and franka_ros2's `tau_J` report. A driver that reports the opposite sign is read with
  `effort_sign = -1` (`nullguard analyze --effort-sign -1`).
- `header.stamp` is the measurement time; a message whose stamp is zero is given the time
  at which it was logged or received instead.

rmw_zenoh (its docs/design.md, "Topic and Service name mapping to Zenoh key expressions"
and "Publishers") puts each message on the key `<domain_id>/<fully qualified topic without
the leading slash>/<DDS type name>/<type hash>` with an attachment of 8 bytes sequence
number (int64, little-endian), 8 bytes source timestamp (ns since the Unix epoch, int64,
little-endian), 1 byte GID length (16) and the 16-byte publisher GID.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from functools import cache
from typing import Any

import numpy as np

from .errors import InputError, WireError

JOINT_STATE = "sensor_msgs/msg/JointState"
GID_SIZE = 16
_ATTACHMENT = struct.Struct("<qqB")


@cache
def typestore() -> Any:
    """rosbags' typestore of ROS 2 Jazzy messages (JointState is the same in every ROS 2
    release from Humble on)."""
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


def message_definition(msgtype: str = JOINT_STATE) -> str:
    """The `ros2msg` text of a type with its dependencies (what MCAP and rosbag2 store)."""
    msgdef, _ = typestore().generate_msgdef(msgtype, ros_version=2)
    return msgdef


def type_hash(msgtype: str = JOINT_STATE) -> str:
    """The REP-2016 type hash, e.g. 'RIHS01_a13e…' (the last chunk of an rmw_zenoh key)."""
    return typestore().hash_rihs01(msgtype)


def dds_type_name(msgtype: str = JOINT_STATE) -> str:
    """'sensor_msgs/msg/JointState' → 'sensor_msgs::msg::dds_::JointState_'."""
    pkg, kind, name = msgtype.split("/")
    return f"{pkg}::{kind}::dds_::{name}_"


@dataclass(frozen=True)
class JointSample:
    """One decoded JointState: stamp [s] (0.0 if the header has none), names and vectors in
    the message's order (velocity / effort empty when the publisher leaves them out)."""

    stamp: float
    stamp_ns: int
    name: tuple[str, ...]
    position: np.ndarray
    velocity: np.ndarray
    effort: np.ndarray
    frame_id: str = ""


def encode_joint_state(stamp_ns: int, name: tuple[str, ...] | list[str], position: Any,
                       velocity: Any, effort: Any, frame_id: str = "") -> bytes:
    """CDR bytes (with the 4-byte encapsulation header) of a JointState stamped `stamp_ns`."""
    ts = typestore()
    Time = ts.types["builtin_interfaces/msg/Time"]
    Header = ts.types["std_msgs/msg/Header"]
    JointState = ts.types[JOINT_STATE]
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    # contiguous: the CDR writer views each array as bytes (a column slice of a table fails)
    msg = JointState(Header(Time(sec, nanosec), frame_id), list(name),
                     *(np.ascontiguousarray(a, float) for a in (position, velocity, effort)))
    return bytes(ts.serialize_cdr(msg, JOINT_STATE))


def decode_joint_state(data: bytes | memoryview) -> JointSample:
    """A JointSample from CDR bytes; WireError if they are not a JointState."""
    try:
        msg = typestore().deserialize_cdr(bytes(data), JOINT_STATE)
    except Exception as exc:  # rosbags raises SerdeError, struct.error, IndexError...
        raise WireError(f"not a CDR sensor_msgs/msg/JointState: {exc}") from None
    return from_message(msg)


def from_message(msg: Any) -> JointSample:
    """A JointSample from a deserialized rosbags JointState object."""
    st = msg.header.stamp
    stamp_ns = int(st.sec) * 1_000_000_000 + int(st.nanosec)
    return JointSample(stamp_ns * 1e-9, stamp_ns, tuple(msg.name),
                       np.asarray(msg.position, float), np.asarray(msg.velocity, float),
                       np.asarray(msg.effort, float), msg.header.frame_id)


def joint_prefixes(names: tuple[str, ...] | list[str],
                   model_joints: tuple[str, ...] | list[str]) -> list[str]:
    """Every prefix that turns all of the model's joints into names of `names` ('left_' for
    left_joint1... of a model's joint1...; two for a JointState of two such arms)."""
    have, found = set(names), []
    for name in names:
        for j in model_joints:
            if name.endswith(j) and len(name) > len(j):
                prefix = name[: -len(j)]
                if prefix not in found and all(prefix + m in have for m in model_joints):
                    found.append(prefix)
    return found


class JointMap:
    """Picks a model's joints out of JointState vectors by name (any order, extra joints
    ignored). `effort_sign` multiplies the effort (see the module docstring); `prefix` is put
    before each model joint's name to find it ('left_': left_joint1 is the model's joint1,
    for one arm of a robot whose JointState names every arm's joints)."""

    def __init__(self, model_joints: tuple[str, ...] | list[str], effort_sign: float = 1.0,
                 prefix: str = ""):
        if effort_sign not in (1, -1, 1.0, -1.0):
            raise InputError(f"effort_sign must be +1 or -1, got {effort_sign!r}")
        self.model_joints = tuple(model_joints)
        self.prefix = str(prefix or "")
        #: the names looked for in a JointState, in model order
        self.wanted = tuple(self.prefix + j for j in self.model_joints)
        self.effort_sign = float(effort_sign)
        self._perm: dict[tuple[str, ...], np.ndarray] = {}

    def hint(self, names: tuple[str, ...] | list[str]) -> str:
        """What to pass when `names` holds the model's joints under a prefix ('' if not)."""
        found = [p for p in joint_prefixes(names, self.model_joints) if p != self.prefix]
        if not found:
            return ""
        return (f"; they hold the model's joints under the prefix {found[0]!r}: pass "
                f"--joint-prefix {found[0]}") if len(found) == 1 else (
            f"; they hold the model's joints under the prefixes {found}: pass --joint-prefix "
            "with the one of the arm to watch")

    def index(self, names: tuple[str, ...]) -> np.ndarray:
        """Positions of the model's joints in `names`; InputError naming missing joints or a
        joint of the model named twice (which of the two would be the joint?)."""
        perm = self._perm.get(names)
        if perm is None:
            where = {n: i for i, n in enumerate(names)}
            missing = [j for j in self.wanted if j not in where]
            if missing:
                hint = self.hint(names) or (
                    "; a joint of the URDF that the robot does not report (a gripper's) can "
                    "be left out of the model with --locked-joints")
                raise InputError(f"JointState has no joint(s) {missing} of the model "
                                 f"(it has {list(names)}){hint}")
            twice = [j for j in self.wanted if names.count(j) > 1]
            if twice:
                raise InputError(f"JointState names joint(s) {twice} more than once (it has "
                                 f"{list(names)}): their values are ambiguous")
            perm = np.array([where[j] for j in self.wanted], dtype=np.intp)
            if len(self._perm) < 64:
                self._perm[names] = perm
        return perm

    def __call__(self, s: JointSample) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q, q̇, τ_m) in model order; InputError if a vector is missing or short."""
        n = len(s.name)
        for field, v in (("position", s.position), ("velocity", s.velocity),
                         ("effort", s.effort)):
            if len(v) != n:
                what = "empty" if len(v) == 0 else f"{len(v)} values for {n} names"
                raise InputError(f"JointState {field} is {what}: nullguard needs position, "
                                 "velocity and effort (measured joint torque) for every joint")
        perm = self.index(s.name)
        return s.position[perm], s.velocity[perm], self.effort_sign * s.effort[perm]


# --- rmw_zenoh -------------------------------------------------------------------------------
def topic_key(topic: str, domain_id: int = 0, msgtype: str = JOINT_STATE,
              hash_: str | None = "*") -> str:
    """rmw_zenoh's key of `topic` ('/joint_states' or 'ns/joint_states'); `hash_` '*'
    (default) matches any type hash, None puts this rosbags version's hash."""
    name = topic.strip("/")
    if not name or any(c in name for c in "*$?#") or "//" in name:
        raise InputError(f"not a ROS 2 topic name: {topic!r}")
    if not (isinstance(domain_id, int) and 0 <= domain_id <= 232):
        raise InputError(f"ROS domain id must be an integer in [0, 232], got {domain_id!r}")
    return f"{domain_id}/{name}/{dds_type_name(msgtype)}/{type_hash(msgtype) if hash_ is None else hash_}"


@dataclass(frozen=True)
class Attachment:
    """rmw_zenoh's per-message attachment: sequence number, source timestamp [ns], GID."""

    sequence_number: int
    source_timestamp_ns: int
    gid: bytes = bytes(GID_SIZE)

    def to_bytes(self) -> bytes:
        if len(self.gid) != GID_SIZE:
            raise InputError(f"a publisher GID has {GID_SIZE} bytes, got {len(self.gid)}")
        return _ATTACHMENT.pack(self.sequence_number, self.source_timestamp_ns,
                                GID_SIZE) + bytes(self.gid)

    @classmethod
    def from_bytes(cls, data: bytes | memoryview | None) -> Attachment:
        data = bytes(data or b"")
        if len(data) < _ATTACHMENT.size:
            raise WireError(f"rmw_zenoh attachment too short ({len(data)} bytes)")
        seq, ts, n = _ATTACHMENT.unpack_from(data)
        gid = data[_ATTACHMENT.size:]
        if n != len(gid):
            raise WireError(f"rmw_zenoh attachment: GID length {n}, {len(gid)} bytes follow")
        return cls(seq, ts, gid)
