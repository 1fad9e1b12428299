"""Wire messages: one frozen dataclass per message, JSON (de)serialization and validation.

Everything that crosses Zenoh is defined here and nowhere else. Each message type lists its
fields once, as dataclass fields whose `metadata["wire"]` is a small converter; the same
converters decode and validate incoming JSON, encode outgoing messages and generate the
JSON Schema files in `detector/schemas/` (see `json_schema`, `write_schemas`).

Conventions (docs/wire.md is the public description): SI units ([s], [rad], [rad/s], [Nm],
[N], [m]); stamps in seconds; vectors are JSON arrays of numbers in the robot's joint order as
named by `name`; forces and wrenches world-aligned; NaN / inf are never valid (JSON has no
token for them and we reject Python's `NaN` / `Infinity` extensions). Unknown fields are
ignored so that producers can add fields without breaking consumers.
"""

# ruff: noqa: RUF009 - message fields are declared with `_f`, a wrapper of dataclasses.field
from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, TypeVar

import msgspec
import numpy as np
import orjson

from .errors import WireError

SCHEMA_VERSION = 1
ENCODING = "application/json"

#: why a message was rejected: WireError.reason is one of these
REASONS = ("garbage", "json", "nonfinite", "length", "schema", "version")


def _werr(msg: str, reason: str = "schema") -> WireError:
    """A WireError carrying `.reason` (one of REASONS) so that services can count by cause."""
    exc = WireError(msg)
    exc.reason = reason  # type: ignore[attr-defined]
    return exc


def error_reason(exc: WireError) -> str:
    """The REASONS entry of a WireError ('schema' when it carries none)."""
    return getattr(exc, "reason", "schema")


# --------------------------------------------------------------------------------------------
# converters: decode (JSON value -> Python), encode (Python -> JSON value), schema


class _Conv:
    description = ""

    def decode(self, v: Any, path: str) -> Any:
        raise NotImplementedError

    def encode(self, v: Any) -> Any:
        return v

    def text(self, v: Any) -> str:
        """JSON text of `v` (the encoder's hot path; must equal json.dumps(encode(v)) up to
        vector precision). NaN / inf raise ValueError."""
        return _ENCODER.encode(self.encode(v))

    def schema(self) -> dict[str, Any]:
        raise NotImplementedError



def _type_name(v: Any) -> str:
    return "null" if v is None else type(v).__name__


class _Num(_Conv):
    def __init__(self, minimum: float | None = None):
        self.minimum = minimum

    def decode(self, v, path):
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise WireError(f"{path}: expected a number, got {_type_name(v)}")
        try:
            v = float(v)
        except OverflowError:  # an integer beyond float range
            raise _werr(f"{path}: number out of range", "nonfinite") from None
        if not math.isfinite(v):
            raise _werr(f"{path}: NaN / inf is not a valid number", "nonfinite")
        if self.minimum is not None and v < self.minimum:
            raise WireError(f"{path}: must be ≥ {self.minimum}, got {v}")
        return v

    def encode(self, v):
        return float(v)

    def text(self, v):
        v = float(v)
        if v - v != 0.0:
            raise ValueError(f"{v!r} is not JSON compliant")
        return repr(v)


    def schema(self):
        s: dict[str, Any] = {"type": "number"}
        if self.minimum is not None:
            s["minimum"] = self.minimum
        return s


class _Int(_Conv):
    def __init__(self, minimum: int | None = 0):
        self.minimum = minimum

    def decode(self, v, path):
        if isinstance(v, bool) or not isinstance(v, int):
            if isinstance(v, float) and v.is_integer():
                v = int(v)
            else:
                raise WireError(f"{path}: expected an integer, got {_type_name(v)} {v!r}")
        if self.minimum is not None and v < self.minimum:
            raise WireError(f"{path}: must be ≥ {self.minimum}, got {v}")
        return v

    def encode(self, v):
        return int(v)

    def text(self, v):
        return str(int(v))


    def schema(self):
        s: dict[str, Any] = {"type": "integer"}
        if self.minimum is not None:
            s["minimum"] = self.minimum
        return s


class _Bool(_Conv):
    def decode(self, v, path):
        if not isinstance(v, bool):
            raise WireError(f"{path}: expected true or false, got {_type_name(v)}")
        return v

    def text(self, v):
        return "true" if v else "false"

    def schema(self):
        return {"type": "boolean"}


class _Str(_Conv):
    def __init__(self, choices: tuple[str, ...] | None = None):
        self.choices = choices

    def decode(self, v, path):
        if not isinstance(v, str):
            raise WireError(f"{path}: expected a string, got {_type_name(v)}")
        if self.choices is not None and v not in self.choices:
            raise WireError(f"{path}: must be one of {list(self.choices)}, got {v!r}")
        return v

    def schema(self):
        return {"type": "string", "enum": list(self.choices)} if self.choices else {
            "type": "string"}



class _Opt(_Conv):
    def __init__(self, inner: _Conv):
        self.inner = inner

    def decode(self, v, path):
        return None if v is None else self.inner.decode(v, path)

    def encode(self, v):
        return None if v is None else self.inner.encode(v)

    def text(self, v):
        return "null" if v is None else self.inner.text(v)


    def schema(self):
        return {"anyOf": [self.inner.schema(), {"type": "null"}]}


_NUMBER_TYPES = frozenset((float, int))


class _Vec(_Conv):
    """A float vector, decoded to a read-only numpy array; `length` fixed or free."""

    def __init__(self, length: int | None = None, digits: int | None = None):
        """`digits`: significant digits when encoding (None: exact round trip). Inputs
        (state) stay exact so that a recording replays bit for bit; outputs (index, truth)
        use 12 digits, about twice as cheap to format and far below any sensor's noise."""
        self.length = length
        self._fmt = float.__repr__ if digits is None else ("{:.%dg}" % digits).format  # noqa: UP031

    def decode(self, v, path):
        if type(v) is not list:
            raise WireError(f"{path}: expected an array of numbers, got {_type_name(v)}")
        if self.length is not None and len(v) != self.length:
            raise _werr(f"{path}: expected {self.length} numbers, got {len(v)}", "length")
        if not _NUMBER_TYPES.issuperset(map(type, v)):  # the hot path: no per-item Python
            for i, x in enumerate(v):
                if type(x) not in _NUMBER_TYPES:
                    raise WireError(f"{path}[{i}]: expected a number, got {_type_name(x)}")
        try:
            total = sum(v)
            a = np.array(v, dtype=float)
        except OverflowError:  # an integer beyond float range
            raise _werr(f"{path}: number out of range", "nonfinite") from None
        if total - total != 0.0 and not np.all(np.isfinite(a)):  # NaN / inf make total NaN
            raise _werr(f"{path}: contains NaN / inf", "nonfinite")
        a.setflags(write=False)
        return a

    def encode(self, v):
        return np.asarray(v, dtype=float).tolist()

    def text(self, v):
        items = np.asarray(v, dtype=float).tolist()
        total = sum(items)
        if total - total != 0.0:
            raise ValueError("NaN / inf is not JSON compliant")
        return "[" + ",".join(map(self._fmt, items)) + "]"


    def schema(self):
        s: dict[str, Any] = {"type": "array", "items": {"type": "number"}}
        if self.length is not None:
            s["minItems"] = s["maxItems"] = self.length
        return s


class _Strs(_Conv):
    def __init__(self, unique: bool = True):
        self.unique = unique
        self._valid: set[tuple[str, ...]] = set()  # name lists already checked (a robot
        # sends the same joint names in every sample)

    def known(self, names: tuple[str, ...]) -> bool:
        """Whether `names` was decoded and found valid before (decoders' fast paths)."""
        return names in self._valid

    def decode(self, v, path):
        if type(v) is not list:
            raise WireError(f"{path}: expected an array of strings, got {_type_name(v)}")
        t = tuple(v)
        if t in self._valid:
            return t
        if not all(isinstance(x, str) for x in v):
            raise WireError(f"{path}: expected an array of strings")
        if self.unique and len(set(v)) != len(v):
            raise WireError(f"{path}: names must be unique, got {v}")
        if len(self._valid) < 4096:  # bounded: a stream of ever new names takes the slow path
            self._valid.add(t)
        return t

    def encode(self, v):
        return list(v)


    def schema(self):
        s: dict[str, Any] = {"type": "array", "items": {"type": "string"}}
        if self.unique:
            s["uniqueItems"] = True
        return s


class _Nested(_Conv):
    def __init__(self, cls: type[Message]):
        self.cls = cls

    def decode(self, v, path):
        return self.cls.from_obj(v, path)

    def encode(self, v):
        return v.to_obj()

    def text(self, v):
        return v.to_text()


    def schema(self):
        return _object_schema(self.cls)


class _Any(_Conv):
    """A free-form JSON object (configuration snapshots)."""

    def decode(self, v, path):
        if not isinstance(v, dict):
            raise WireError(f"{path}: expected an object, got {_type_name(v)}")
        return v

    def schema(self):
        return {"type": "object"}



_MISSING = dataclasses.MISSING
_UNSET: Any = object()  # a field without a default, in a message's template


def _f(conv: _Conv, doc: str, default: Any = _MISSING, default_factory: Any = _MISSING) -> Any:
    """A message field: its converter, a one-line description (units!) and maybe a default."""
    kw: dict[str, Any] = {"metadata": {"wire": conv, "doc": doc}}
    if default is not _MISSING:
        kw["default"] = default
    if default_factory is not _MISSING:
        kw["default_factory"] = default_factory
    return field(**kw)


def _version_field() -> Any:
    return _f(_Int(minimum=1), f"wire schema version, currently {SCHEMA_VERSION}",
              default=SCHEMA_VERSION)


# --------------------------------------------------------------------------------------------
# message base

M = TypeVar("M", bound="Message")


class Message:
    """Base of every wire message: `to_obj` / `to_json` and `from_obj` / `from_json`."""

    KIND: ClassVar[str] = ""
    DOC: ClassVar[str] = ""
    #: whether `schema_version` must be present (telemetry) or may be omitted (commands)
    VERSION_REQUIRED: ClassVar[bool] = True
    _fields_cache: ClassVar[tuple[tuple[str, _Conv, bool], ...]]

    @classmethod
    def _wire_fields(cls) -> tuple[tuple[str, _Conv, bool], ...]:
        cached = cls.__dict__.get("_fields_cache")
        if cached is None:
            out = []
            for f in dataclasses.fields(cls):  # type: ignore[arg-type]
                required = f.default is _MISSING and f.default_factory is _MISSING
                if f.name == "schema_version":
                    required = cls.VERSION_REQUIRED
                out.append((f.name, f.metadata["wire"], required))
            cached = tuple(out)
            cls._fields_cache = cached
        return cached

    @classmethod
    def _defaults(cls) -> dict[str, Any]:
        """Field defaults (default_factory fields are rebuilt per message)."""
        # Every field, in declaration order (a template: the messages' __dict__ keep this
        # order, which is the key order orjson writes); _UNSET where there is no default.
        return {f.name: _UNSET if f.default is _MISSING else f.default
                for f in dataclasses.fields(cls)}  # type: ignore[arg-type]

    @classmethod
    def from_obj(cls: type[M], obj: Any, path: str | None = None) -> M:
        """Validate a decoded JSON value and build the message, or raise WireError."""
        path = path or cls.KIND or cls.__name__
        if type(obj) is not dict:
            raise WireError(f"{path}: expected a JSON object, got {_type_name(obj)}")
        fields = cls._wire_fields()
        cached = cls.__dict__.get("_defaults_cache")
        values = dict(cls._cache_defaults() if cached is None else cached)
        for name, conv, required in fields:
            if name in obj:
                values[name] = conv.decode(obj[name], f"{path}.{name}")
            elif required:
                raise WireError(f"{path}: missing field {name!r}")
            elif values[name] is _UNSET:  # a default_factory field
                values[name] = cls.__dataclass_fields__[name].default_factory()  # type: ignore
        if values.get("schema_version", SCHEMA_VERSION) != SCHEMA_VERSION:
            raise _werr(f"{path}: unsupported schema_version {values['schema_version']} "
                        f"(this nullguard speaks {SCHEMA_VERSION})", "version")
        # Build the frozen instance without its __init__ (every field is set just above;
        # __init__'s object.__setattr__ per field would double the cost of a state sample).
        msg = object.__new__(cls)
        msg.__dict__.update(values)
        msg._check(path)
        return msg

    @classmethod
    def make(cls: type[M], **values: Any) -> M:
        """Build a message from trusted values without dataclass __init__ (hot path of the
        services: a frozen __init__ sets each field through object.__setattr__). Missing
        fields take their defaults; no validation (encoding still rejects NaN / inf)."""
        cached = cls.__dict__.get("_defaults_cache")
        d = dict(cls._cache_defaults() if cached is None else cached)
        d.update(values)
        for name, v in d.items():
            if v is _UNSET:
                factory = cls.__dataclass_fields__[name].default_factory  # type: ignore
                if factory is _MISSING:
                    raise TypeError(f"{cls.__name__}.make: missing field {name!r}")
                d[name] = factory()
        msg = object.__new__(cls)
        msg.__dict__.update(d)
        return msg

    @classmethod
    def _cache_defaults(cls) -> dict[str, Any]:
        d = cls._defaults()
        cls._defaults_cache = d  # type: ignore[attr-defined]
        return d

    def _check(self, path: str) -> None:
        """Cross-field checks (equal lengths, ...); raise WireError."""

    def to_obj(self) -> dict[str, Any]:
        return {name: conv.encode(getattr(self, name))
                for name, conv, _ in self._wire_fields()}

    def to_text(self) -> str:
        """JSON text; raises ValueError on NaN / inf. Vectors carry 12 significant digits,
        scalars (stamps!) full precision."""
        return "{" + ",".join([f'"{name}":{conv.text(getattr(self, name))}'
                               for name, conv, _ in self._wire_fields()]) + "}"

    @classmethod
    def _null_plan(cls) -> tuple[tuple[str, ...], ...] | None:
        """Attribute paths of the optional fields, nested ones included (None: a free-form
        field makes the orjson fast path unsafe for this class)."""
        cached = cls.__dict__.get("_null_plan_cache", False)
        if cached is not False:
            return cached
        paths: list[tuple[str, ...]] = []
        safe = True

        def walk(c: type[Message], prefix: tuple[str, ...]) -> None:
            nonlocal safe
            for name, conv, _ in c._wire_fields():
                inner = conv.inner if isinstance(conv, _Opt) else conv
                if isinstance(conv, _Opt):
                    paths.append((*prefix, name))
                if isinstance(inner, _Any):
                    safe = False
                elif isinstance(inner, _Nested):
                    walk(inner.cls, (*prefix, name))

        walk(cls, ())
        plan = tuple(paths) if safe else None
        cls._null_plan_cache = plan  # type: ignore[attr-defined]
        return plan

    def _expected_nulls(self, plan: tuple[tuple[str, ...], ...]) -> int:
        count = 0
        for path in plan:
            obj: Any = self
            for i, attr in enumerate(path):
                obj = getattr(obj, attr)
                if obj is None:
                    count += i == len(path) - 1  # a None further up is its own path
                    break
        return count

    def to_json(self) -> bytes:
        """UTF-8 JSON; raises WireError if the message holds NaN / inf.

        Fast path (the services' 1 kHz messages): orjson writes the dataclass directly (keys
        in declaration order, full float precision). orjson writes NaN / inf as null, so the output is kept
        only if it holds exactly as many nulls as the message has None fields; otherwise
        (NaN, or a string that contains "null") `to_text` encodes it, rejecting NaN / inf."""
        plan = self._null_plan()
        if plan is not None:
            try:
                out = _orjson_dumps(self, option=_ORJSON_OPTIONS)
            except (_OrjsonEncodeError, TypeError):
                pass
            else:
                if _nulls(out) == self._expected_nulls(plan):
                    return out
        try:
            return self.to_text().encode()
        except ValueError as exc:
            raise _werr(f"{self.KIND}: cannot encode: {exc}", "nonfinite") from exc

    @classmethod
    def from_json(cls: type[M], payload: bytes | bytearray | memoryview | str) -> M:
        return cls.from_obj(loads(payload, cls.KIND or cls.__name__))


def _nulls(text: bytes) -> int:
    """How many JSON null values `text` holds: a null follows ':' (in an object) or '[' / ','
    (in an array); keys such as "null_dim" do not count."""
    return text.count(b":null") + text.count(b"[null") + text.count(b",null")


def _reject_constant(token: str) -> Any:
    raise _werr(f"{token} is not valid JSON (NaN / inf are not allowed)", "nonfinite")


# Built once: json.loads / json.dumps with non-default options build a new decoder (and its
# scanner) / encoder per call, a large share of a 7-joint message's cost.
_DECODER = json.JSONDecoder(parse_constant=_reject_constant)
_orjson_loads, _OrjsonError = orjson.loads, orjson.JSONDecodeError
_orjson_dumps, _OrjsonEncodeError = orjson.dumps, orjson.JSONEncodeError
_ORJSON_OPTIONS = orjson.OPT_SERIALIZE_NUMPY
_ENCODER = json.JSONEncoder(allow_nan=False, separators=(",", ":"))


def loads(payload: bytes | bytearray | memoryview | str, what: str = "message") -> Any:
    """Parse JSON bytes strictly (UTF-8, no NaN / Infinity), or raise WireError.

    orjson (strict RFC 8259: it rejects NaN / Infinity and invalid UTF-8) parses the common
    valid message about 5× faster than the standard library; anything it rejects is parsed
    again by the standard decoder below, whose errors say precisely what is wrong.
    """
    try:
        return _orjson_loads(payload)
    except (_OrjsonError, TypeError):
        pass
    if isinstance(payload, memoryview | bytearray):
        payload = bytes(payload)
    if isinstance(payload, bytes):
        try:
            payload = payload.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise _werr(f"{what}: payload is not UTF-8 text ({exc.reason} at byte "
                        f"{exc.start})", "garbage") from exc
    try:
        return _DECODER.decode(payload)
    except WireError as exc:
        raise _werr(f"{what}: {exc}", error_reason(exc)) from exc
    except json.JSONDecodeError as exc:
        raise _werr(f"{what}: invalid JSON: {exc}", "json") from exc
    except RecursionError as exc:
        raise _werr(f"{what}: JSON nested too deeply", "json") from exc


def _same_len(path: str, ref_name: str, n: int, **vectors: Any) -> None:
    for k, v in vectors.items():
        if v is not None and len(v) != n:
            raise _werr(f"{path}.{k}: expected {n} values (one per entry of "
                        f"{ref_name}), got {len(v)}", "length")


# --------------------------------------------------------------------------------------------
# telemetry



_STATE_NAMES = _Strs()  # State.name's converter; its cache of valid name lists feeds the fast path


class _StateFast(msgspec.Struct):
    """The shape of a valid state message, for msgspec's one-call parse and type check
    (strict: no bool for a number, no float for an int; unknown fields ignored)."""

    stamp: float
    seq: int
    name: list[str]
    position: list[float]
    velocity: list[float]
    effort: list[float]
    schema_version: int


_STATE_FAST = msgspec.json.Decoder(_StateFast)


@dataclass(frozen=True, eq=False)
class State(Message):
    KIND = "state"
    DOC = ("Joint state of one robot at one sample (ROS 2 sensor_msgs/JointState names). "
           "Published by the robot or simulator on <prefix>/robot/<id>/state.")
    stamp: float = _f(_Num(), "measurement time [s], Unix epoch (wall clock)")
    seq: int = _f(_Int(), "sample counter, +1 per sample; going back means the robot restarted")
    name: tuple[str, ...] = _f(_STATE_NAMES, "joint names, any order; vectors follow this order")
    position: np.ndarray = _f(_Vec(), "joint positions q [rad]")
    velocity: np.ndarray = _f(_Vec(), "joint velocities q̇ [rad/s]")
    effort: np.ndarray = _f(_Vec(), "measured joint torques τ_m [Nm] (torque sensors)")
    schema_version: int = _version_field()

    def _check(self, path):
        _same_len(path, "name", len(self.name), position=self.position,
                  velocity=self.velocity, effort=self.effort)

    @classmethod
    def from_json(cls, payload: bytes | bytearray | memoryview | str) -> State:
        """Decode and validate one state sample (the detector's 1 kHz-per-robot input).

        Fast path for the common valid sample: msgspec parses and type-checks it in one
        call, then lengths, joint names already seen and finite numbers are checked; the
        three vectors become parts of one read-only array. Anything else goes through the
        generic validation (`from_obj`), whose errors name the field; both paths accept
        exactly the same messages (tests/test_wire_fast.py)."""
        try:
            m = _STATE_FAST.decode(payload)
        except (msgspec.ValidationError, msgspec.DecodeError, TypeError):
            m = None
        if m is not None and m.seq >= 0 and m.schema_version == SCHEMA_VERSION:
            name, pos, vel, eff = tuple(m.name), m.position, m.velocity, m.effort
            stamp = m.stamp
            total = stamp + sum(pos) + sum(vel) + sum(eff)
            if len(pos) == len(vel) == len(eff) == len(name) and total - total == 0.0 \
                    and _STATE_NAMES.known(name):  # finite: NaN / inf make total NaN
                a = np.array(pos + vel + eff, dtype=float)  # flat: cheaper than 2-D
                a.setflags(write=False)
                n = len(pos)
                msg = object.__new__(cls)
                msg.__dict__.update(stamp=stamp, seq=m.seq, name=name, position=a[:n],
                                    velocity=a[n:2 * n], effort=a[2 * n:],
                                    schema_version=SCHEMA_VERSION)
                return msg
        return cls.from_obj(loads(payload, cls.KIND))


@dataclass(frozen=True, eq=False)
class Collision(Message):
    KIND = "collision"
    DOC = "A collision force being applied in simulation."
    id: int = _f(_Int(), "collision number within the scenario")
    link: str = _f(_Str(), "link the force is applied to")
    point_world: np.ndarray = _f(_Vec(3), "application point [m], world frame")
    force_world: np.ndarray = _f(_Vec(3), "force ON the robot [N], world frame")


@dataclass(frozen=True, eq=False)
class Truth(Message):
    KIND = "truth"
    DOC = ("Ground truth of the simulator (sim only) for the sample with the same seq, on "
           "<prefix>/robot/<id>/truth. τ_ext = τ_e + τ_c = J_eᵀ F_e + J_cᵀ F_c.")
    stamp: float = _f(_Num(), "time of the state sample [s]")
    seq: int = _f(_Int(), "seq of the matching state sample")
    tau_ext: np.ndarray = _f(_Vec(digits=12), "true external joint torque [Nm]")
    tau_e: np.ndarray = _f(_Vec(digits=12), "part of tau_ext due to the end-effector wrench [Nm]")
    tau_c: np.ndarray = _f(_Vec(digits=12), "part of tau_ext due to the collision force [Nm]")
    F_e: np.ndarray = _f(_Vec(6), "end-effector wrench ON the robot, force [N] then moment "
                                  "[Nm], world-aligned at the end-effector frame origin")
    F_c: np.ndarray = _f(_Vec(3), "collision force ON the robot [N], world frame (0 if none)")
    collision: Collision | None = _f(_Opt(_Nested(Collision)), "active collision or null")
    schema_version: int = _version_field()

    def _check(self, path):
        _same_len(path, "tau_ext", len(self.tau_ext), tau_e=self.tau_e, tau_c=self.tau_c)


@dataclass(frozen=True, eq=False)
class Threshold(Message):
    KIND = "threshold"
    DOC = "Thresholds in force: on the score, per row of N [Nm], per row of τ_ext [Nm]."
    score: float | None = _f(_Opt(_Num(0.0)), "threshold on the score (null: not used)",
                             default=None)
    rows: np.ndarray | None = _f(_Opt(_Vec()), "per-joint thresholds on |N| [Nm] (paper rule)",
                                 default=None)
    residual: np.ndarray | None = _f(_Opt(_Vec()), "per-joint thresholds on |τ_ext| [Nm]",
                                     default=None)

    def to_text(self) -> str:
        # Sent with every index sample and rarely changed: computed once per instance.
        text = self.__dict__.get("_text")
        if text is None:
            text = super().to_text()
            object.__setattr__(self, "_text", text)
        return text


@dataclass(frozen=True, eq=False)
class Flags(Message):
    KIND = "flags"
    DOC = "Decision state after this sample."
    contact: bool = _f(_Bool(), "end-effector contact detected")
    collision: bool = _f(_Bool(), "body collision detected")
    rule: str | None = _f(_Opt(_Str()), "rule that fired (null when none)", default=None)
    cond: float | None = _f(_Opt(_Num()), "condition number of the task Jacobian", default=None)
    null_dim: int = _f(_Int(), "dimension of the null space used", default=0)


@dataclass(frozen=True, eq=False)
class Latency(Message):
    KIND = "latency"
    DOC = "Detector timing of this sample."
    compute_s: float = _f(_Num(), "time spent in the detector step [s]")
    e2e_s: float = _f(_Num(), "publish time minus the state's stamp [s] (same clock assumed)")


@dataclass(frozen=True, eq=False)
class Index(Message):
    KIND = "index"
    DOC = ("Detector output for one state sample, on <prefix>/robot/<id>/index; same stamp and "
           "seq as the state sample it was computed from.")
    stamp: float = _f(_Num(), "stamp of the state sample [s]")
    seq: int = _f(_Int(), "seq of the state sample")
    tau_ext: np.ndarray = _f(_Vec(digits=12), "estimated external torque (observer residual r) [Nm]")
    N: np.ndarray = _f(_Vec(digits=12), "null-space collision index N = P r [Nm]")
    s: np.ndarray = _f(_Vec(digits=12), "null-space coordinates s = Bᵀ r [Nm], one per null dimension")
    score: float = _f(_Num(), "test statistic (|s| over its noise level)")
    threshold: Threshold = _f(_Nested(Threshold), "thresholds in force")
    flags: Flags = _f(_Nested(Flags), "decision state")
    latency: Latency = _f(_Nested(Latency), "detector timing")
    schema_version: int = _version_field()

    def _check(self, path):
        _same_len(path, "tau_ext", len(self.tau_ext), N=self.N)


class IndexWriter:
    """Encodes one robot's index messages, the detector's 1 kHz output: one orjson call per
    sample, with the thresholds (changed only by cmd/thresholds) encoded once. The JSON is
    that of `Index.make(...).to_json()` (tests/test_wire_fast.py), NaN / inf rejected alike.
    """

    def __init__(self, threshold: Threshold):
        self.threshold = threshold
        text = threshold.to_json()
        self._fragment = orjson.Fragment(text)
        self._nulls = _nulls(text)

    def encode(self, stamp: float, seq: int, tau_ext: np.ndarray, N: np.ndarray,
               s: np.ndarray, score: float, contact: bool, collision: bool, rule: str | None,
               cond: float | None, null_dim: int, compute_s: float, e2e_s: float) -> bytes:
        flags = {"contact": contact, "collision": collision, "rule": rule, "cond": cond,
                 "null_dim": null_dim}
        latency = {"compute_s": compute_s, "e2e_s": e2e_s}
        try:
            out = _orjson_dumps({"stamp": stamp, "seq": seq, "tau_ext": tau_ext, "N": N, "s": s,
                                 "score": score, "threshold": self._fragment, "flags": flags,
                                 "latency": latency, "schema_version": SCHEMA_VERSION},
                                option=_ORJSON_OPTIONS)
        except (_OrjsonEncodeError, TypeError):  # e.g. a non-contiguous array
            out = b""
        if out and _nulls(out) == self._nulls + (rule is None) + (cond is None):
            return out
        # orjson wrote NaN / inf as null, or a string holds "null": the exact encoder decides
        return Index.make(stamp=stamp, seq=seq, tau_ext=tau_ext, N=N, s=s, score=score,
                          threshold=self.threshold, flags=Flags.make(**flags),
                          latency=Latency.make(**latency)).to_json()



@dataclass(frozen=True, eq=False)
class Alert(Message):
    KIND = "alert"
    DOC = ("A detection event (start or end of a contact or a collision), on "
           "<prefix>/robot/<id>/alert.")
    stamp: float = _f(_Num(), "stamp of the state sample where the edge happened [s]")
    seq: int = _f(_Int(), "seq of that state sample")
    level: str = _f(_Str(("contact", "collision")), "what was detected")
    edge: str = _f(_Str(("start", "end")), "rising or falling edge")
    rule: str | None = _f(_Opt(_Str()), "decision rule that fired")
    peak_score: float = _f(_Num(), "highest score over the event so far")
    link: str | None = _f(_Opt(_Str()), "suspected link when known, else null", default=None)
    schema_version: int = _version_field()


@dataclass(frozen=True, eq=False)
class Status(Message):
    KIND = "status"
    DOC = ("Health of the detector for one robot, about once a second on "
           "<prefix>/robot/<id>/status. Counters are totals since the detector started.")
    stamp: float = _f(_Num(), "detector wall clock at publish [s]")
    samples: int = _f(_Int(), "state samples processed")
    invalid: int = _f(_Int(), "samples rejected (garbage, bad JSON, schema, lengths, NaN, "
                              "unknown joints); see errors")
    dropped: int = _f(_Int(), "samples never received (gaps in seq)")
    late: int = _f(_Int(), "samples processed more than late_s after their stamp")
    out_of_order: int = _f(_Int(), "samples older than one already processed (discarded)")
    duplicates: int = _f(_Int(), "samples repeating the last seq (discarded)")
    restarts: int = _f(_Int(), "seq went back: robot restarted, observer re-initialized")
    lagging: bool = _f(_Bool(), "the detector is falling behind this robot's stream")
    latency_p50_s: float | None = _f(_Opt(_Num()), "median stamp→publish latency [s]")
    latency_p99_s: float | None = _f(_Opt(_Num()), "99th percentile latency [s]")
    compute_p99_s: float | None = _f(_Opt(_Num()), "99th percentile detector step time [s]")
    last_error: str | None = _f(_Opt(_Str()), "last problem seen, human-readable")
    gaps: int = _f(_Int(), "time gaps larger than max_gap_s (observer re-initialized)",
                   default=0)
    compute_p50_s: float | None = _f(_Opt(_Num()), "median detector step time [s]",
                                     default=None)
    latency_max_s: float | None = _f(_Opt(_Num()), "largest latency in the window [s]",
                                     default=None)
    errors: dict[str, int] = _f(_Any(), "invalid samples by reason (garbage, json, schema, "
                                        "length, nonfinite, unknown_joints, stamp, model)",
                                default_factory=dict)
    ready: bool = _f(_Bool(), "a detector (model) exists for this robot", default=True)
    schema_version: int = _version_field()


@dataclass(frozen=True, eq=False)
class Info(Message):
    KIND = "info"
    DOC = ("Robot description, answered by the robot / simulator's queryable "
           "<prefix>/robot/<id>/info.")
    robot: str = _f(_Str(), "robot model name (e.g. iiwa)")
    joint_names: tuple[str, ...] = _f(_Strs(), "joint names in model order")
    lower: np.ndarray = _f(_Vec(), "lower position limits [rad]")
    upper: np.ndarray = _f(_Vec(), "upper position limits [rad]")
    effort: np.ndarray = _f(_Vec(), "torque limits [Nm] (torque sensor range)")
    urdf: str = _f(_Str(), "absolute path of the URDF on the publishing machine")
    ee_frame: str = _f(_Str(), "end-effector frame name in the URDF")
    locked_joints: tuple[str, ...] = _f(_Strs(), "URDF joints held fixed (e.g. fingers)",
                                        default=())
    schema_version: int = _version_field()

    def _check(self, path):
        _same_len(path, "joint_names", len(self.joint_names), lower=self.lower,
                  upper=self.upper, effort=self.effort)


@dataclass(frozen=True, eq=False)
class DetectorInfo(Message):
    KIND = "detector_info"
    DOC = ("The detector's configuration for one robot, answered by the detector's queryable "
           "<prefix>/robot/<id>/info/detector.")
    robot: str = _f(_Str(), "robot model name the detector uses")
    joint_names: tuple[str, ...] = _f(_Strs(), "joint order of index vectors")
    ee_frame: str = _f(_Str(), "end-effector frame")
    source: str = _f(_Str(("info", "preset", "none")), "where the model came from")
    config: dict[str, Any] = _f(_Any(), "detector configuration (DetectorConfig fields)")
    threshold: Threshold = _f(_Nested(Threshold), "thresholds in force")
    schema_version: int = _version_field()


# --------------------------------------------------------------------------------------------
# commands: <prefix>/robot/<id>/cmd/<verb>


@dataclass(frozen=True, eq=False)
class Inject(Message):
    KIND = "cmd/inject"
    DOC = "Apply a collision force to a link of the simulated robot."
    VERSION_REQUIRED = False
    link: str = _f(_Str(), "link name")
    point: np.ndarray = _f(_Vec(3), "application point [m] in the link frame")
    force: np.ndarray = _f(_Vec(3), "force ON the robot [N], world frame")
    duration: float = _f(_Num(0.0), "duration [s]")
    shape: str = _f(_Str(("rect", "ramp", "half_sine")), "force profile over time",
                    default="rect")
    schema_version: int = _version_field()


@dataclass(frozen=True, eq=False)
class Wrench(Message):
    KIND = "cmd/wrench"
    DOC = "Set the end-effector wrench (the deliberate contact)."
    VERSION_REQUIRED = False
    wrench: np.ndarray = _f(_Vec(6), "force [N] then moment [Nm], world-aligned at the "
                                     "end-effector frame origin, ON the robot")
    schema_version: int = _version_field()


@dataclass(frozen=True, eq=False)
class ErrorLevel(Message):
    KIND = "cmd/error"
    DOC = "Set the torque-sensor error level."
    VERSION_REQUIRED = False
    percent: float = _f(_Num(0.0), "error on τ_ext as a percentage of the sensor range [%]")
    schema_version: int = _version_field()


@dataclass(frozen=True, eq=False)
class Scenario(Message):
    KIND = "cmd/scenario"
    DOC = "Load and play a named scenario."
    VERSION_REQUIRED = False
    name: str = _f(_Str(), "scenario name (nullguard sim list)")
    loop: bool = _f(_Bool(), "restart the scenario when it ends", default=True)
    schema_version: int = _version_field()


@dataclass(frozen=True, eq=False)
class Pause(Message):
    KIND = "cmd/pause"
    DOC = "Pause or resume the simulation (no state is published while paused)."
    VERSION_REQUIRED = False
    paused: bool = _f(_Bool(), "true to pause")
    schema_version: int = _version_field()


@dataclass(frozen=True, eq=False)
class Reset(Message):
    KIND = "cmd/reset"
    DOC = "Restart the current scenario from t = 0 (seq restarts at 0)."
    VERSION_REQUIRED = False
    schema_version: int = _version_field()


@dataclass(frozen=True, eq=False)
class Thresholds(Message):
    KIND = "cmd/thresholds"
    DOC = "Change the detector's thresholds for this robot (omitted fields are unchanged)."
    VERSION_REQUIRED = False
    score: float | None = _f(_Opt(_Num(0.0)), "threshold on the score", default=None)
    rows: np.ndarray | None = _f(_Opt(_Vec()), "per-joint thresholds on |N| [Nm]",
                                 default=None)
    residual: np.ndarray | None = _f(_Opt(_Vec()), "per-joint thresholds on |τ_ext| [Nm]",
                                     default=None)
    schema_version: int = _version_field()


@dataclass(frozen=True, eq=False)
class Clear(Message):
    KIND = "cmd/clear"
    DOC = ("Release a latched collision alert of this robot (to the detector); the detector "
           "publishes the collision's end alert.")
    VERSION_REQUIRED = False
    schema_version: int = _version_field()


#: top-level messages by kind (the schema files are named after these)
MESSAGES: dict[str, type[Message]] = {
    c.KIND: c for c in (State, Truth, Index, Alert, Status, Info, DetectorInfo, Inject,
                        Wrench, ErrorLevel, Scenario, Pause, Reset, Thresholds, Clear)
}
#: commands by verb (the last chunk of <prefix>/robot/<id>/cmd/<verb>)
COMMANDS: dict[str, type[Message]] = {
    k.split("/", 1)[1]: c for k, c in MESSAGES.items() if k.startswith("cmd/")}


def decode_command(verb: str, payload: bytes | str) -> Message:
    """The command message for `verb` (inject, wrench, ...), or WireError."""
    cls = COMMANDS.get(verb)
    if cls is None:
        raise WireError(f"unknown command {verb!r}; commands are {sorted(COMMANDS)}")
    return cls.from_json(payload)


def decode_obj(kind: str, payload: bytes | str, validate: bool = True) -> dict[str, Any]:
    """The plain JSON object of a `kind` message (a key of MESSAGES), validated as that
    message unless `validate` is False (then only parsed strictly); or WireError. For
    consumers that keep JSON (the dashboard) rather than message objects."""
    obj = loads(payload, kind)
    if validate:
        MESSAGES[kind].from_obj(obj)  # raises WireError naming the bad field
    elif type(obj) is not dict:
        raise WireError(f"{kind}: expected a JSON object, got {_type_name(obj)}")
    return obj


# --------------------------------------------------------------------------------------------
# JSON Schema (generated from the same field converters)


def _object_schema(cls: type[Message]) -> dict[str, Any]:
    props: dict[str, Any] = {}
    required = []
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        conv: _Conv = f.metadata["wire"]
        s = dict(conv.schema())
        s["description"] = f.metadata["doc"]
        if f.name == "schema_version":
            s["const"] = SCHEMA_VERSION
        props[f.name] = s
    required = [name for name, _c, req in cls._wire_fields() if req]
    return {"type": "object", "description": cls.DOC, "properties": props,
            "required": required, "additionalProperties": True}


def json_schema(cls: type[Message]) -> dict[str, Any]:
    """JSON Schema (draft 2020-12) of a top-level message."""
    s = {"$schema": "https://json-schema.org/draft/2020-12/schema",
         "$id": f"nullguard/{cls.KIND}.schema.json", "title": f"nullguard {cls.KIND}"}
    s.update(_object_schema(cls))
    return s


SCHEMA_DIR = Path(__file__).with_name("schemas")


def schema_filename(kind: str) -> str:
    return kind.replace("/", "_") + ".schema.json"


def schema_texts() -> dict[str, str]:
    """File name → file content of every schema file (what `write_schemas` writes)."""
    return {schema_filename(k): json.dumps(json_schema(c), indent=2, ensure_ascii=False) + "\n"
            for k, c in MESSAGES.items()}


def write_schemas(folder: Path = SCHEMA_DIR) -> list[Path]:
    """Regenerate the schema files: `python -m detector.wire`."""
    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for name, text in schema_texts().items():
        path = folder / name
        path.write_text(text, encoding="utf-8")
        out.append(path)
    return out


def example(cls: type[Message]) -> Message:
    """A small valid instance (docs, tests)."""
    return _EXAMPLES[cls]()


_J = ("j1", "j2", "j3")
_EXAMPLES: Mapping[type[Message], Callable[[], Message]] = {
    State: lambda: State(1765650000.001, 1, _J, np.array([0.0, 0.5, -0.2]),
                         np.array([0.0, 0.1, 0.0]), np.array([0.1, -12.3, 4.0])),
    Truth: lambda: Truth(1765650000.001, 1, np.array([0.0, 1.0, 2.0]),
                         np.array([0.0, 1.0, 1.5]), np.array([0.0, 0.0, 0.5]),
                         np.array([0, 0, 50.0, 0, 0, 0]), np.array([0, 50.0, 0]),
                         Collision(2, "lbr_iiwa_link_3", np.array([0.0, 0.1, 0.5]),
                                   np.array([0, 50.0, 0]))),
    Index: lambda: Index(1765650000.001, 1, np.array([0.0, 1.0, 2.0]),
                         np.array([0.0, 0.1, -0.1]), np.array([0.14]), 0.7,
                         Threshold(score=5.0), Flags(False, False, None, 12.0, 1),
                         Latency(8e-5, 4e-4)),
    Alert: lambda: Alert(1765650006.012, 6012, "collision", "start", "score", 9.3,
                         "lbr_iiwa_link_3"),
    Status: lambda: Status(1765650010.0, 10000, 2, 0, 0, 0, 0, 0, False, 3e-4, 9e-4, 2e-4,
                           None),
    Info: lambda: Info("iiwa", _J, np.array([-2.9, -2.0, -2.9]), np.array([2.9, 2.0, 2.9]),
                       np.array([300.0, 300.0, 300.0]), "/abs/path/model.urdf",
                       "lbr_iiwa_link_7"),
    DetectorInfo: lambda: DetectorInfo("iiwa", _J, "lbr_iiwa_link_7", "info",
                                       {"dt": 0.001, "gain": 1000.0}, Threshold(score=5.0)),
    Inject: lambda: Inject("lbr_iiwa_link_3", np.zeros(3), np.array([50.0, 0, 0]), 0.2),
    Wrench: lambda: Wrench(np.array([0, 0, 20.0, 0, 0, 0])),
    ErrorLevel: lambda: ErrorLevel(5.0),
    Scenario: lambda: Scenario("paper"),
    Pause: lambda: Pause(True),
    Reset: lambda: Reset(),
    Thresholds: lambda: Thresholds(score=6.0),
    Clear: lambda: Clear(),
}


if __name__ == "__main__":
    for p in write_schemas():
        print(p)
