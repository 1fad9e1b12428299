"""Wire messages: one frozen `msgspec.Struct` per message, JSON through `msgspec.json`.

Everything that crosses Zenoh is defined here and nowhere else. A field's type carries its
constraints and units (`Annotated[..., Meta(...)]`); one `msgspec.json.Decoder` per message
parses and validates in one call, one `msgspec.json.Encoder` writes, and the JSON Schema
files in `detector/schemas/` are generated from the same classes (`msgspec.json.schema`,
`python -m detector.wire`).

Conventions (docs/wire.md is the public description): SI units ([s], [rad], [rad/s], [Nm],
[N], [m]); stamps in seconds; vectors are JSON arrays of numbers in the joint order named by
`name`; forces and wrenches world-aligned. Numbers are finite: JSON has no NaN / inf token
and msgspec rejects numbers beyond float range when decoding; a message built in Python
checks its floats once, in `__post_init__` (msgspec would write NaN as null). Unknown fields
are ignored so that producers can add fields; `schema_version` may be omitted (the current
version is assumed), a different version is rejected.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal, TypeVar

import msgspec
from msgspec import Meta

from .errors import WireError

SCHEMA_VERSION = 2
ENCODING = "application/json"

#: why a message was rejected: WireError.reason is one of these
REASONS = ("garbage", "json", "nonfinite", "length", "schema", "version")


def _doc(text: str, **constraints: Any) -> Meta:
    return Meta(description=text, **constraints)


Vector = list[float]
Names = Annotated[tuple[str, ...], Meta(extra_json_schema={"uniqueItems": True})]
Vec3 = Annotated[Vector, Meta(min_length=3, max_length=3)]


class Part(msgspec.Struct, frozen=True, gc=False):
    """Base of every struct on the wire: validated once, on decode and on construction."""

    def __post_init__(self) -> None:
        plan = _PLANS.get(type(self)) or _plan(type(self))
        total = 0.0
        for name, is_vector in plan:  # NaN / inf make the sum NaN / inf
            v = getattr(self, name)
            if v is not None:
                total += sum(v) if is_vector else v
        if total - total != 0.0:
            _check_finite(self, plan)
        if getattr(self, "schema_version", SCHEMA_VERSION) != SCHEMA_VERSION:
            raise WireError(f"unsupported schema_version {self.schema_version} (this "
                            f"nullguard speaks {SCHEMA_VERSION})", "version")
        self._check()

    def _check(self) -> None:
        """Cross-field checks (equal lengths, unique names); raise WireError."""

    def to_json(self) -> bytes:
        return _ENCODER.encode(self)

    @classmethod
    def from_json(cls: type[M], payload: bytes | bytearray | memoryview | str) -> M:
        return decode(cls, payload)


_VERSION = Annotated[int, Meta(ge=1, description=f"wire schema version, now {SCHEMA_VERSION}",
                               extra_json_schema={"const": SCHEMA_VERSION})]


class Message(Part, frozen=True, kw_only=True):
    """A top-level message (its own key expression, its own schema file)."""

    KIND: ClassVar[str] = ""
    schema_version: _VERSION = SCHEMA_VERSION


M = TypeVar("M", bound=Part)

_PLANS: dict[type, tuple[tuple[str, bool], ...]] = {}


def _plan(cls: type) -> tuple[tuple[str, bool], ...]:
    """(field, is_vector) of the float and float-vector fields of `cls`."""
    ins = msgspec.inspect
    out = []
    for f in ins.type_info(cls).fields:
        t = f.type.type if isinstance(f.type, ins.Metadata) else f.type
        if isinstance(t, ins.UnionType):  # X | None
            t = next(x for x in t.types if not isinstance(x, ins.NoneType))
        t = t.type if isinstance(t, ins.Metadata) else t
        if isinstance(t, ins.FloatType):
            out.append((f.name, False))
        elif isinstance(t, ins.ListType | ins.VarTupleType) and isinstance(t.item_type,
                                                                            ins.FloatType):
            out.append((f.name, True))
    _PLANS[cls] = plan = tuple(out)
    return plan


def _check_finite(msg: Part, plan: tuple[tuple[str, bool], ...]) -> None:
    for name, is_vector in plan:
        v = getattr(msg, name)
        if v is not None and not all(map(math.isfinite, v if is_vector else (v,))):
            raise WireError(f"{type(msg).__name__}.{name}: NaN / inf is not a valid number",
                            "nonfinite")
    # finite values whose sum overflowed: valid


def _same_len(ref: str, n: int, **vectors: Any) -> None:
    for k, v in vectors.items():
        if v is not None and len(v) != n:
            raise WireError(f"{k}: expected {n} values (one per entry of {ref}), got "
                            f"{len(v)}", "length")


def sha256_hex(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


def _unique(field: str, names: Names) -> None:
    if len(set(names)) != len(names):
        raise WireError(f"{field}: names must be unique, got {list(names)}", "schema")


# --------------------------------------------------------------------------------------------
# telemetry: <prefix>/robot/<id>/{state,truth,index,alert,status}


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

    def _check(self) -> None:
        _same_len("name", len(self.name), position=self.position, velocity=self.velocity,
                  effort=self.effort)
        _unique("name", self.name)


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
    F_e: Annotated[Vector, _doc("end-effector wrench ON the robot, force [N] then moment "
                                "[Nm], world-aligned at the end-effector frame origin",
                                min_length=6, max_length=6)]
    F_c: Annotated[Vec3, _doc("collision force ON the robot [N], world frame (0 if none)")]
    collision: Annotated[Collision | None, _doc("active collision, or null")]

    def _check(self) -> None:
        _same_len("tau_ext", len(self.tau_ext), tau_e=self.tau_e, tau_c=self.tau_c)


Positive = Annotated[float, Meta(gt=0.0)]


class Threshold(Part, frozen=True, kw_only=True):
    """Thresholds: on the score, per row of N [Nm], per joint of τ_ext [Nm], and on the
    sequential statistic; null where not used (in a command: unchanged)."""

    score: Annotated[Positive | None, _doc("threshold on the score (dimensionless)")] = None
    rows: Annotated[list[Positive] | None, _doc(
        "per-joint thresholds on |N| [Nm] (paper rule); one value: every joint")] = None
    residual: Annotated[list[Positive] | None, _doc(
        "per-joint thresholds on |τ_ext| [Nm]; one value: every joint")] = None
    sequential: Annotated[Positive | None, _doc(
        "threshold on the sequential statistic (dimensionless)")] = None


class Flags(Part, frozen=True, kw_only=True):
    """Decision state after this sample."""

    contact: Annotated[bool, _doc("end-effector contact detected")]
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
    sequential: Annotated[float | None, _doc(
        "the sequential statistic of the detector's rule (dimensionless), null when the "
        "rule has none")] = None
    threshold: Annotated[Threshold, _doc("thresholds in force")]
    flags: Annotated[Flags, _doc("decision state")]
    latency: Annotated[Latency, _doc("detector timing")]

    def _check(self) -> None:
        _same_len("tau_ext", len(self.tau_ext), N=self.N)


class Alert(Sample, frozen=True, kw_only=True):
    """A detection event (start or end of a contact or a collision), on
    <prefix>/robot/<id>/alert; stamp and seq are those of the sample where the edge
    happened."""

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
    errors: Annotated[dict[str, Count], _doc(
        "invalid samples by reason (garbage, json, nonfinite, length, schema, version, "
        "unknown_joints, stamp, model)")] = {}
    last_error: Annotated[str | None, _doc("last problem seen, human-readable")] = None


class Info(Message, frozen=True, kw_only=True):
    """Robot description, answered by the robot's (simulator's) queryable
    <prefix>/robot/<id>/info."""

    KIND = "info"
    robot: Annotated[str, _doc("robot model name (e.g. iiwa)")]
    joint_names: Annotated[Names, _doc("joint names in model order")]
    lower: Annotated[Vector, _doc("lower position limits [rad]")]
    upper: Annotated[Vector, _doc("upper position limits [rad]")]
    effort: Annotated[Vector, _doc("torque limits [Nm] (torque sensor range)")]
    urdf: Annotated[str, _doc("the robot description by content: the URDF's XML text (mesh "
                              "files are the receiver's business)", min_length=1)]
    urdf_sha256: Annotated[str, _doc("SHA-256 of urdf's UTF-8 bytes, hex",
                                     pattern="^[0-9a-f]{64}$")]
    preset: Annotated[str | None, _doc(
        "the shipped preset (iiwa, panda) this URDF is, if any: a receiver may use its own "
        "copy, meshes included, when the hash matches")] = None
    ee_frame: Annotated[str, _doc("end-effector frame name in the URDF")]
    locked_joints: Annotated[Names, _doc("URDF joints held fixed (e.g. fingers)")] = ()
    scenario: Annotated[str | None, _doc(
        "scenario being played (a simulator; null for a real robot)")] = None

    def _check(self) -> None:
        _same_len("joint_names", len(self.joint_names), lower=self.lower, upper=self.upper,
                  effort=self.effort)
        _unique("joint_names", self.joint_names)
        if sha256_hex(self.urdf) != self.urdf_sha256:
            raise WireError("urdf_sha256 is not the SHA-256 of urdf", "schema")


class DetectorInfo(Message, frozen=True, kw_only=True):
    """The detector's configuration for one robot, answered by the detector's queryable
    <prefix>/robot/<id>/info/detector."""

    KIND = "detector_info"
    robot: Annotated[str, _doc("robot model name the detector uses")]
    joint_names: Annotated[Names, _doc("joint order of index vectors")]
    ee_frame: Annotated[str, _doc("end-effector frame")]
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
    """Restart the current scenario from t = 0 (seq restarts at 0)."""

    KIND = "cmd/sim/reset"


class Thresholds(Threshold, frozen=True, kw_only=True):
    """Change the detector's thresholds for this robot (omitted fields are unchanged)."""

    KIND: ClassVar[str] = "cmd/detector/thresholds"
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


#: top-level messages by kind (the schema files are named after these)
MESSAGES: dict[str, type[Part]] = {
    c.KIND: c for c in (State, Truth, Index, Alert, Status, Info, DetectorInfo, Event, Inject,
                        Wrench, ErrorLevel, Scenario, Pause, Reset, Thresholds, Clear)}
#: commands by `<service>/<verb>` (the key after <prefix>/robot/<id>/cmd/)
COMMANDS: dict[str, type[Part]] = {
    k.removeprefix("cmd/"): c for k, c in MESSAGES.items() if k.startswith("cmd/")}


def commands_of(service: str) -> dict[str, type[Part]]:
    """verb → command class of the commands `service` ('sim', 'detector') obeys."""
    return {k.partition("/")[2]: c for k, c in COMMANDS.items()
            if k.partition("/")[0] == service}


# --------------------------------------------------------------------------------------------
# decoding and encoding

_ENCODER = msgspec.json.Encoder()
_DECODERS: dict[type, msgspec.json.Decoder] = {}
_NONFINITE_TOKENS = (b"NaN", b"Infinity", b"-Infinity")


def decode(cls: type[M], payload: bytes | bytearray | memoryview | str) -> M:
    """Parse and validate one `cls` message, or raise WireError (`.reason` in REASONS)."""
    dec = _DECODERS.get(cls)
    if dec is None:
        dec = _DECODERS[cls] = msgspec.json.Decoder(cls)
    try:
        return dec.decode(payload)
    except msgspec.ValidationError as exc:
        cause = exc.__cause__
        if isinstance(cause, WireError):  # raised by __post_init__
            raise WireError(f"{_kind(cls)}: {exc}", cause.reason) from None
        text = str(exc)
        reason = "nonfinite" if text.startswith("Number out of range") else "schema"
        raise WireError(f"{_kind(cls)}: {text}", reason) from None
    except msgspec.DecodeError as exc:
        raise WireError(f"{_kind(cls)}: {exc}", _malformed(payload, str(exc))) from None


def _kind(cls: type) -> str:
    return getattr(cls, "KIND", "") or cls.__name__


def _malformed(payload: bytes | bytearray | memoryview | str, text: str) -> str:
    """Reason of a DecodeError: not UTF-8 (garbage), a NaN / Infinity token, or bad JSON."""
    raw = payload.encode() if isinstance(payload, str) else bytes(payload)
    try:
        raw.decode("utf-8")
    except UnicodeDecodeError:
        return "garbage"
    at = text.rpartition("(byte ")[2].rstrip(")")
    if at.isdigit() and raw[int(at):].startswith(_NONFINITE_TOKENS):
        return "nonfinite"
    return "json"


def encode(msg: Part) -> bytes:
    """UTF-8 JSON of a message (its floats were checked finite when it was built)."""
    return _ENCODER.encode(msg)


def convert(obj: Any, cls: type[M]) -> M:
    """The `cls` message from a decoded JSON object (e.g. the dashboard's dicts), or
    WireError."""
    try:
        return msgspec.convert(obj, cls)
    except msgspec.ValidationError as exc:
        cause = exc.__cause__
        raise WireError(f"{_kind(cls)}: {exc}", cause.reason if isinstance(
            cause, WireError) else "schema") from None


def decode_command(name: str, payload: bytes | str) -> Part:
    """The command `name` (`<service>/<verb>`, e.g. sim/inject), or WireError."""
    cls = COMMANDS.get(name)
    if cls is None:
        raise WireError(f"unknown command {name!r}; commands are {sorted(COMMANDS)}")
    return decode(cls, payload)


def decode_obj(kind: str, payload: bytes | str) -> dict[str, Any]:
    """The validated message of `kind` (a key of MESSAGES) as plain JSON values, or
    WireError (for the dashboard, which forwards JSON to its page)."""
    return msgspec.to_builtins(decode(MESSAGES[kind], payload))


# --------------------------------------------------------------------------------------------
# JSON Schema files (generated from the same classes)

SCHEMA_DIR = Path(__file__).with_name("schemas")


def json_schema(cls: type[Message]) -> dict[str, Any]:
    """JSON Schema (draft 2020-12) of a top-level message."""
    return {"$schema": "https://json-schema.org/draft/2020-12/schema",
            "$id": f"nullguard/{schema_filename(cls.KIND)}", "title": f"nullguard {cls.KIND}",
            **msgspec.json.schema(cls)}


def schema_filename(kind: str) -> str:
    return kind.replace("/", "_") + ".schema.json"


def schema_texts() -> dict[str, str]:
    """File name → content of every schema file (what `write_schemas` writes)."""
    return {schema_filename(k): json.dumps(json_schema(c), indent=2, ensure_ascii=False) + "\n"
            for k, c in MESSAGES.items()}


def write_schemas(folder: Path = SCHEMA_DIR) -> list[Path]:
    """Regenerate the schema files (removing stale ones): `python -m detector.wire`."""
    folder.mkdir(parents=True, exist_ok=True)
    texts = schema_texts()
    for old in folder.glob("*.schema.json"):
        if old.name not in texts:
            old.unlink()
    for name, text in texts.items():
        (folder / name).write_text(text, encoding="utf-8")
    return [folder / name for name in texts]


_J = ("j1", "j2", "j3")
_URDF = '<robot name="arm"><link name="base"/></robot>'
_EXAMPLES: dict[type[Message], Callable[[], Message]] = {
    State: lambda: State(1765650000.001, 1, _J, [0.0, 0.5, -0.2], [0.0, 0.1, 0.0],
                         [0.1, -12.3, 4.0]),
    Truth: lambda: Truth(1765650000.001, 1, [0.0, 1.0, 2.0], [0.0, 1.0, 1.5], [0.0, 0.0, 0.5],
                         [0.0, 0.0, 50.0, 0.0, 0.0, 0.0], [0.0, 50.0, 0.0],
                         Collision(2, "lbr_iiwa_link_3", [0.0, 0.1, 0.5], [0.0, 50.0, 0.0])),
    Index: lambda: Index(stamp=1765650000.001, seq=1, tau_ext=[0.0, 1.0, 2.0],
                         N=[0.0, 0.1, -0.1], s=[0.14], score=0.7,
                         threshold=Threshold(score=5.0, rows=[0.15] * 3),
                         flags=Flags(contact=False, collision=False, cond=12.0, null_dim=1),
                         latency=Latency(8e-5, 4e-4)),
    Alert: lambda: Alert(stamp=1765650006.012, seq=6012, level="collision", edge="start",
                         rule="score", peak_score=9.3, link="lbr_iiwa_link_3"),
    Status: lambda: Status(stamp=1765650010.0, samples=10000, invalid=2, dropped=0, late=0,
                           out_of_order=0, duplicates=0, restarts=0, lagging=False,
                           latency_p50_s=3e-4, latency_p99_s=9e-4, errors={"json": 2}),
    Info: lambda: Info(robot="iiwa", joint_names=_J, lower=[-2.9, -2.0, -2.9],
                       upper=[2.9, 2.0, 2.9], effort=[300.0] * 3, urdf=_URDF,
                       urdf_sha256=sha256_hex(_URDF), ee_frame="lbr_iiwa_link_7"),
    Event: lambda: Event(stamp=1765650010.2, kind="monitor_lost",
                         reason="no detector holds this robot's monitor token"),
    DetectorInfo: lambda: DetectorInfo(robot="iiwa", joint_names=_J, ee_frame="lbr_iiwa_link_7",
                                       source="info", config={"dt": 0.001, "gain": 1000.0},
                                       threshold=Threshold(score=5.0)),
    Inject: lambda: Inject(link="lbr_iiwa_link_3", force=[50.0, 0.0, 0.0], duration=0.2),
    Wrench: lambda: Wrench(wrench=[0.0, 0.0, 20.0, 0.0, 0.0, 0.0]),
    ErrorLevel: lambda: ErrorLevel(percent=5.0),
    Scenario: lambda: Scenario(name="paper"),
    Pause: lambda: Pause(paused=True),
    Reset: lambda: Reset(),
    Thresholds: lambda: Thresholds(score=6.0),
    Clear: lambda: Clear(),
}


def example(cls: type[Message]) -> Message:
    """A small valid instance (docs, tests)."""
    return _EXAMPLES[cls]()


if __name__ == "__main__":
    for p in write_schemas():
        print(p)
