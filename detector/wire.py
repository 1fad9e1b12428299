"""Wire messages: one frozen `msgspec.Struct` per message, JSON through `msgspec.json`.

Everything that crosses Zenoh is defined here and nowhere else. A field's type carries its
constraints and units (`Annotated[..., Meta(...)]`); `detector.codec` decodes, validates once
(finite numbers, equal lengths, unique names; not for messages built under `trusted()`) and
encodes them; `detector.schema` generates the JSON Schema files from these classes. SI units,
stamps in seconds, vectors in the joint order of `name`, forces world-aligned (docs/wire.md).
Unknown fields are ignored; an omitted `schema_version` is the current one, another is rejected.
"""

from __future__ import annotations

import hashlib
from typing import Annotated, Any, Literal

import msgspec
from msgspec import Meta

# the codec's names are the wire's (wire.decode, wire.encode, wire.trusted, ...)
from .codec import (  # noqa: F401
    _VERSION,
    COMMANDS,
    MESSAGES,
    REASONS,
    SCHEMA_VERSION,
    Message,
    Part,
    convert,
    decode,
    decode_command,
    decode_obj,
    encode,
    trusted,
)
from .errors import WireError


def _doc(text: str, **constraints: Any) -> Meta:
    return Meta(description=text, **constraints)


Vector = list[float]
Names = Annotated[tuple[str, ...], Meta(extra_json_schema={"uniqueItems": True})]
Vec3 = Annotated[Vector, Meta(min_length=3, max_length=3)]
Limits = list[float | None]  # one per joint; null: no limit (a continuous joint, the URDF's)


def sha256_hex(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


# --------------------------------------------------------------------------------------------
# telemetry: <prefix>/robot/<id>/{state,truth,truth_summary,index,summary,alert,status}


class Sample(Message, frozen=True):
    """A message about one state sample: its stamp and seq come first."""

    stamp: Annotated[float, _doc("measurement time of the state sample [s], Unix epoch")]
    seq: Annotated[int, _doc("the state sample's counter, +1 per sample", ge=0)]


class State(Sample, frozen=True):
    """Joint state of one robot at one sample (ROS 2 sensor_msgs/JointState names), on
    <prefix>/robot/<id>/state. seq going back means the robot restarted."""

    KIND = "state"
    name: Annotated[Names, _doc("joint names (unique, any order); vectors follow this order")]
    position: Annotated[Vector, _doc("joint positions q [rad]")]
    velocity: Annotated[Vector, _doc("joint velocities q̇ [rad/s]")]
    effort: Annotated[Vector, _doc("measured joint torques τ_m [Nm] (torque sensors)")]
    SAME_LENGTH = ("name", "position", "velocity", "effort")
    UNIQUE = "name"


class Collision(Part, frozen=True):
    """A collision force being applied in simulation."""

    id: Annotated[int, _doc("collision number within the scenario", ge=0)]
    link: Annotated[str, _doc("link the force is applied to")]
    point_world: Annotated[Vec3, _doc("application point [m], world frame")]
    force_world: Annotated[Vec3, _doc("force ON the robot [N], world frame")]


class Truth(Sample, frozen=True):
    """Ground truth of the simulator for the state sample with the same seq, on
    <prefix>/robot/<id>/truth. τ_ext = τ_e + τ_c = J_eᵀ F_e + J_cᵀ F_c."""

    KIND = "truth"
    tau_ext: Annotated[Vector, _doc("true external joint torque [Nm]")]
    tau_e: Annotated[Vector, _doc("part of tau_ext due to the end-effector wrench [Nm]")]
    tau_c: Annotated[Vector, _doc("part of tau_ext due to the collision force [Nm]")]
    F_e: Annotated[Vector, _doc("end-effector wrench ON the robot, force [N] then moment [Nm], "
                                "world-aligned at the EE frame origin", min_length=6, max_length=6)]
    F_c: Annotated[Vec3, _doc("collision force ON the robot [N], world frame (0 if none)")]
    collision: Annotated[Collision | None, _doc("active collision, or null")]
    SAME_LENGTH = ("tau_ext", "tau_e", "tau_c")


Positive = Annotated[float, Meta(gt=0.0)]


class Threshold(Part, frozen=True, kw_only=True):
    """Thresholds: on the score, per row of N [Nm], per joint of τ_ext [Nm], and on the
    sequential statistic; null where not used (in a command: unchanged)."""

    score: Annotated[Positive | None, _doc("threshold on the score (dimensionless)")] = None
    rows: Annotated[list[Positive] | None, _doc("per-joint thresholds on |N| [Nm] (paper rule); "
                                                "one value: every joint")] = None
    residual: Annotated[list[Positive] | None, _doc("per-joint thresholds on |τ_ext| [Nm]; one "
                                                    "value: every joint")] = None
    sequential: Annotated[Positive | None, _doc("on the sequential statistic (dimensionless)")
                          ] = None


class Flags(Part, frozen=True, kw_only=True):
    """Decision state after this sample."""

    contact: Annotated[bool, _doc("soft level: the rule's ratio above contact_ratio "
                                  "for contact_hold_s (never latched)")]
    collision: Annotated[bool, _doc("body collision detected (latched until released)")]
    rule: Annotated[str | None, _doc("rule that fired on this sample, or null")] = None
    cond: Annotated[float | None, _doc("condition number of the task Jacobian")] = None
    null_dim: Annotated[int, _doc("dimension of the null space used", ge=0)] = 0


class Latency(Part, frozen=True):
    """Detector timing of this sample."""

    compute_s: Annotated[float, _doc("time spent in the detector step [s]")]
    e2e_s: Annotated[float, _doc("publish time minus the state's stamp [s] (same clock)")]


class Index(Sample, frozen=True, kw_only=True):
    """Detector output for one state sample (same stamp and seq), on
    <prefix>/robot/<id>/index."""

    KIND = "index"
    tau_ext: Annotated[Vector, _doc("estimated external torque (observer residual r) [Nm]")]
    N: Annotated[Vector, _doc("null-space collision index N = P r [Nm]")]
    s: Annotated[Vector, _doc("null-space coordinates s = Bᵀ r [Nm], one per null dimension")]
    score: Annotated[float, _doc("test statistic: |s| over its noise level (dimensionless)")]
    sequential: Annotated[float | None, _doc("the sequential statistic of the detector's rule "
                                             "(dimensionless), null when it has none")] = None
    threshold: Annotated[Threshold, _doc("thresholds in force")]
    flags: Annotated[Flags, _doc("decision state")]
    latency: Annotated[Latency, _doc("detector timing")]
    SAME_LENGTH = ("tau_ext", "N")


class Envelope(Part, frozen=True, kw_only=True):
    """The min or the max of each index field over a summary's bucket (flags as 0 / 1)."""

    score: float
    threshold: float | None = None
    cond: float | None = None
    null_dim: float
    contact: float
    collision: float
    sequential: float | None = None
    latency_e2e_s: float
    tau_ext: Vector
    N: Vector
    s: Vector
    SAME_LENGTH = ("tau_ext", "N")


class _Bucket(Sample, frozen=True, kw_only=True):
    """The fields of a summary of one bucket of stamp time (detector.summary)."""

    first_stamp: Annotated[float, _doc("stamp of the bucket's first sample [s]")]
    first_seq: Annotated[int, _doc("seq of the bucket's first sample", ge=0)]
    count: Annotated[int, _doc("samples in the bucket", ge=1)]
    bucket_s: Annotated[float, _doc("bucket width [s] of stamp time", gt=0.0)]


class Span(Part, frozen=True):
    """One collision's samples within a bucket (consecutive samples that had it)."""

    id: Annotated[int, _doc("collision number within the scenario", ge=0)]
    link: Annotated[str, _doc("link the force is applied to")]
    start: Annotated[float, _doc("stamp of its first sample in the bucket [s]")]
    end: Annotated[float, _doc("stamp of its last sample in the bucket [s]")]
    peak_force: Annotated[float, _doc("largest |force_world| over those samples [N]", ge=0.0)]


class TruthSummary(_Bucket, frozen=True, kw_only=True):
    """The simulator's truth samples of one bucket of stamp time (detector.summary.BUCKET_S),
    on <prefix>/robot/<id>/truth_summary (what a dashboard takes instead of the 1 kHz truth):
    stamp and seq are its newest sample's (`last`)."""

    KIND = "truth_summary"
    last: Annotated[Truth, _doc("the bucket's newest truth sample")]
    collisions: Annotated[list[Span], _doc("the collisions active in the bucket, in order")]


class Summary(_Bucket, frozen=True, kw_only=True):
    """The index samples of one bucket of stamp time (detector.summary.BUCKET_S), on
    <prefix>/robot/<id>/summary: stamp and seq are its newest sample's (`last`)."""

    KIND = "summary"
    min: Annotated[Envelope, _doc("each field's minimum over the bucket")]
    max: Annotated[Envelope, _doc("each field's maximum over the bucket")]
    last: Annotated[Index, _doc("the bucket's newest index sample")]
    position: Annotated[Vector | None, _doc("joint positions q [rad] of the bucket's newest "
                                            "sample, in info/detector's joint order")] = None

    def _check(self) -> None:
        n = len(self.last.tau_ext)
        if self.position is not None and len(self.position) != n:
            raise WireError(f"position: expected {n} values (one per joint of last.tau_ext), "
                            f"got {len(self.position)}", "length")


class Alert(Sample, frozen=True, kw_only=True):
    """A detection event (start or end of a contact or a collision), on
    <prefix>/robot/<id>/alert; stamp and seq: the sample where the edge happened."""

    KIND = "alert"
    level: Annotated[Literal["contact", "collision"], _doc("what was detected")]
    edge: Annotated[Literal["start", "end"], _doc("rising or falling edge")]
    rule: Annotated[str | None, _doc("decision rule, or restart / clear for forced ends")]
    peak_score: Annotated[float, _doc("highest score over the episode so far")]
    link: Annotated[str | None, _doc("suspected link when known, else null")] = None


Count = Annotated[int, Meta(ge=0)]
Seconds = float | None  # latencies may be negative when the robot's clock runs ahead


class Status(Message, frozen=True, kw_only=True):
    """Health of the detector for one robot, about once a second on
    <prefix>/robot/<id>/status. Counters are totals since the detector started."""

    KIND = "status"
    stamp: Annotated[float, _doc("detector wall clock at publish [s]")]
    samples: Annotated[Count, _doc("state samples processed")]
    invalid: Annotated[Count, _doc("samples rejected; by reason in errors")]
    dropped: Annotated[Count, _doc("samples never received (gaps in seq)")]
    late: Annotated[Count, _doc("samples processed more than late_after after their stamp")]
    out_of_order: Annotated[Count, _doc("samples older than one processed (discarded)")]
    duplicates: Annotated[Count, _doc("samples repeating the last seq (discarded)")]
    restarts: Annotated[Count, _doc("seq went back: robot restarted, observer reset")]
    gaps: Annotated[Count, _doc("time gaps over max_gap_s (observer re-initialized)")] = 0
    lagging: Annotated[bool, _doc("the detector is falling behind this robot's stream")]
    latency_p50_s: Annotated[Seconds, _doc("median stamp→publish latency [s]")] = None
    latency_p99_s: Annotated[Seconds, _doc("99th percentile latency [s]")] = None
    latency_max_s: Annotated[Seconds, _doc("largest latency in the window [s]")] = None
    compute_p50_s: Annotated[Seconds, _doc("median detector step time [s]")] = None
    compute_p99_s: Annotated[Seconds, _doc("99th percentile detector step time [s]")] = None
    ready: Annotated[bool, _doc("a detector (model) exists for this robot")] = True
    errors: Annotated[dict[str, Count], _doc("invalid samples by reason: wire.REASONS, "
                                             "unknown_joints, stamp, model")] = {}  # noqa: RUF012
    last_error: Annotated[str | None, _doc("last problem seen, human-readable")] = None
    refused: Annotated[str | None, _doc(
        "why this detector runs nothing for the robot (no model found for it, a detector "
        "config that does not fit it; kept while it retries); null while it runs it or "
        "resolves its model the first time")] = None


class _Model(Message, frozen=True, kw_only=True):
    """The robot model a message is about."""

    robot: Annotated[str, _doc("robot model name (e.g. iiwa)")]
    joint_names: Annotated[Names, _doc("joint names in model order (that of index vectors)")]
    ee_frame: Annotated[str, _doc("end-effector frame name in the URDF")]
    UNIQUE = "joint_names"


class Info(_Model, frozen=True, kw_only=True):
    """Robot description, answered by the robot's (simulator's) queryable
    <prefix>/robot/<id>/info."""

    KIND = "info"
    lower: Annotated[Limits, _doc("lower position limits [rad] (prismatic: [m]); null: none")]
    upper: Annotated[Limits, _doc("upper position limits [rad] (prismatic: [m]); null: none")]
    effort: Annotated[Limits, _doc("torque limits [Nm] (torque sensor range); null: none")]
    urdf: Annotated[str, _doc("the robot description by content: the URDF's XML text (mesh "
                              "files are the receiver's business)", min_length=1)]
    urdf_sha256: Annotated[str, _doc("SHA-256 of urdf's UTF-8 bytes, hex",
                                     pattern="^[0-9a-f]{64}$")]
    preset: Annotated[str | None, _doc("the shipped preset this URDF is (iiwa, panda), if any: "
                                       "a receiver may use its copy if the hash matches")] = None
    locked_joints: Annotated[Names, _doc("URDF joints held fixed (e.g. fingers)")] = ()
    scenario: Annotated[str | None, _doc("scenario being played (null: a real robot)")] = None
    SAME_LENGTH = ("joint_names", "lower", "upper", "effort")

    def _check(self) -> None:
        if sha256_hex(self.urdf) != self.urdf_sha256:
            raise WireError("urdf_sha256 is not the SHA-256 of urdf", "schema")


class DetectorInfo(_Model, frozen=True, kw_only=True):
    """The detector's configuration for one robot, answered by the detector's queryable
    <prefix>/robot/<id>/info/detector (robot: the model the detector uses)."""

    KIND = "detector_info"
    source: Annotated[Literal["info", "preset", "none"], _doc("where the model came from")]
    config: Annotated[dict[str, Any], _doc("detector configuration (DetectorConfig fields)")]
    threshold: Annotated[Threshold, _doc("thresholds in force")]


# --------------------------------------------------------------------------------------------
# commands: <prefix>/robot/<id>/cmd/<service>/<verb>; each service subscribes to its own


class Inject(Message, frozen=True, kw_only=True):
    """Apply a collision force to a link of the simulated robot."""

    KIND = "cmd/sim/inject"
    link: Annotated[str, _doc("link name", min_length=1)]
    point: Annotated[Vec3, _doc("application point [m] in the link frame")] = msgspec.field(
        default_factory=lambda: [0.0, 0.0, 0.0])
    force: Annotated[Vec3, _doc("force ON the robot [N], world frame")]
    duration: Annotated[float, _doc("duration [s]", ge=0.0)]
    shape: Annotated[Literal["rect", "ramp", "half_sine"], _doc("force profile")] = "rect"


class Wrench(Message, frozen=True, kw_only=True):
    """Set the end-effector wrench (the deliberate contact)."""

    KIND = "cmd/sim/wrench"
    wrench: Annotated[Vector, _doc("force [N] then moment [Nm], world-aligned at the "
                                   "end-effector frame origin, ON the robot",
                                   min_length=6, max_length=6)]


class ErrorLevel(Message, frozen=True, kw_only=True):
    """Set the torque-sensor error level."""

    KIND = "cmd/sim/error"
    percent: Annotated[float, _doc("error on τ_ext [% of the sensor range]", ge=0.0)]


class Scenario(Message, frozen=True, kw_only=True):
    """Load and play a named scenario."""

    KIND = "cmd/sim/scenario"
    name: Annotated[str, _doc("scenario name (nullguard sim list)", min_length=1)]
    loop: Annotated[bool, _doc("restart the scenario when it ends")] = True


class Pause(Message, frozen=True, kw_only=True):
    """Pause or resume the simulation (no state is published while paused)."""

    KIND = "cmd/sim/pause"
    paused: Annotated[bool, _doc("true to pause")]


class Reset(Message, frozen=True, kw_only=True):
    """Restart the scenario from its start (a teleport: the stamps jump a gap; seq goes on)."""

    KIND = "cmd/sim/reset"


class Thresholds(Threshold, frozen=True, kw_only=True):
    """Change the detector's thresholds for this robot (omitted fields are unchanged)."""

    KIND = "cmd/detector/thresholds"
    schema_version: _VERSION = SCHEMA_VERSION  # a Message, with Threshold's fields


class Clear(Message, frozen=True, kw_only=True):
    """Release a latched collision alert of this robot; the detector publishes its end."""

    KIND = "cmd/detector/clear"


class Event(Message, frozen=True, kw_only=True):
    """A change of a robot's monitoring state, on <prefix>/robot/<id>/event (published by
    the dashboard): `monitor_lost` when no detector holds the robot's monitor token, or its
    index stopped while its state still flows; `monitor_restored` when both are back."""

    KIND = "event"
    stamp: Annotated[float, _doc("wall clock of the change [s]")]
    kind: Annotated[Literal["monitor_lost", "monitor_restored"], _doc("what changed")]
    reason: Annotated[str | None, _doc("why the robot is not monitored (null: it is)")] = None
    monitors: Annotated[tuple[str, ...], _doc("detector ids holding the robot's monitor "
                                              "token")] = ()


class Audit(Message, frozen=True, kw_only=True):
    """A command a service received, on <prefix>/robot/<id>/audit: who sent it, what it
    asked, the state it changes before and after. Published by the service that acted on it
    (the simulator for cmd/sim/*, the robot's active detector for cmd/detector/*)."""

    KIND = "audit"
    stamp: Annotated[float, _doc("wall clock when the service acted on the command [s]")]
    service: Annotated[str, _doc("who acted: sim, or detector/<detector id>")]
    command: Annotated[str, _doc("<service>/<verb>, e.g. detector/clear")]
    body: Annotated[dict[str, Any], _doc("the command's fields as received")]
    identity: Annotated[str, _doc("the sender's certificate name (Zenoh's access control checks "
                                  "it against the key's by/<name>); else 'unauthenticated'")]
    claimed: Annotated[str | None, _doc("the by/<name> of an unauthenticated command "
                                        "(anyone can write it)")] = None
    client: Annotated[str | None, _doc("whom the sender acts for, as its attachment says (not "
                                       "checked): the dashboard's REST client")] = None
    before: Annotated[dict[str, Any] | None, _doc("what the command changes, before")] = None
    after: Annotated[dict[str, Any] | None, _doc("the same, after")] = None
    error: Annotated[str | None, _doc("why it was not applied (null: applied)")] = None
