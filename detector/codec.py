"""The codec under `detector.wire`: the base struct of every wire message, with the one check
of its values (finite numbers, equal lengths, unique names, the schema version) that runs on
decode and on construction, and decoding / encoding through `msgspec.json` with the reason
of every rejection. The messages themselves are in `detector.wire` (which re-exports these).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from typing import Annotated, Any, ClassVar, TypeVar

import msgspec
from msgspec import Meta

from .errors import WireError

SCHEMA_VERSION = 2

#: why a message was rejected: WireError.reason is one of these
REASONS = ("garbage", "json", "nonfinite", "length", "schema", "version")


#: top-level messages by kind (the schema files are named after these), as `detector.wire`
#: defines them: every subclass of Part with a KIND of its own
MESSAGES: dict[str, type[Part]] = {}
#: commands by `<service>/<verb>` (the key after <prefix>/robot/<id>/cmd/)
COMMANDS: dict[str, type[Part]] = {}


class Part(msgspec.Struct, frozen=True, gc=False):
    """Base of every struct on the wire: validated once, on decode and on construction.
    `SAME_LENGTH`: vector fields that must have as many entries as the first; `UNIQUE`: a
    field of names that must differ."""

    KIND: ClassVar[str] = ""  # a top-level message's kind (its topic or command)
    SAME_LENGTH: ClassVar[tuple[str, ...]] = ()
    UNIQUE: ClassVar[str] = ""

    def __post_init__(self) -> None:
        mode = _LOCAL.__dict__.get("mode")
        if mode is _TRUSTED:
            return
        if mode is not _FROM_JSON:  # JSON has no NaN / inf; msgspec rejects numbers beyond float
            _check_finite(self)
        cls = type(self)
        cross = _CROSS.get(cls)
        if cross is None:
            cross = _CROSS[cls] = bool(cls.SAME_LENGTH or cls.UNIQUE or "schema_version" in
                                       cls.__struct_fields__ or cls._check is not Part._check)
        if cross:
            check_fields(cls, self)
            self._check()

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        if "KIND" in cls.__dict__:  # a top-level message: registered by its kind
            if cls.KIND in MESSAGES:
                raise TypeError(f"two messages of kind {cls.KIND!r}")
            MESSAGES[cls.KIND] = cls
            if cls.KIND.startswith("cmd/"):
                COMMANDS[cls.KIND.removeprefix("cmd/")] = cls

    def _check(self) -> None:
        """Other cross-field checks; raise WireError."""

    def to_json(self) -> bytes:
        return _ENCODER.encode(self)

    @classmethod
    def from_json(cls: type[M], payload: bytes | bytearray | memoryview | str) -> M:
        return decode(cls, payload)


def _check_finite(msg: Part) -> None:
    total = 0.0
    for name in msg.__struct_fields__:  # NaN / inf make the sum NaN / inf
        v = getattr(msg, name)
        if type(v) is float:
            total += v
        elif type(v) is list and not (v and isinstance(v[0], Part)):
            try:
                total += sum(v)  # a list of numbers (a list of structs: each checked itself)
            except TypeError:  # numbers and nulls (Info's limits: null for none)
                total += sum(x for x in v if x is not None)
    if total - total != 0.0:  # (finite values whose sum overflowed are valid)
        for name in msg.__struct_fields__:
            v = getattr(msg, name)
            numbers = (v,) if type(v) is float else v if type(v) is list and not (
                v and isinstance(v[0], Part)) else ()
            if not all(math.isfinite(x) for x in numbers if x is not None):
                raise WireError(f"{type(msg).__name__}.{name}: NaN / inf is not a valid number",
                                "nonfinite")


def check_fields(cls: type[Part], msg: Any) -> None:
    """The checks of `cls` that its schema cannot express: the schema version,
    `cls.SAME_LENGTH`, `cls.UNIQUE` (on `msg`, a `cls` or a struct of its fields); WireError."""
    version = getattr(msg, "schema_version", SCHEMA_VERSION)
    if version != SCHEMA_VERSION:
        raise WireError(f"unsupported schema_version {version} (this nullguard speaks "
                        f"{SCHEMA_VERSION})", "version")
    if cls.SAME_LENGTH:
        ref, *others = cls.SAME_LENGTH
        n = len(getattr(msg, ref))
        for k in others:
            if len(getattr(msg, k)) != n:
                raise WireError(f"{k}: expected {n} values (one per entry of {ref}), got "
                                f"{len(getattr(msg, k))}", "length")
    names = getattr(msg, cls.UNIQUE) if cls.UNIQUE else ()
    if len(set(names)) != len(names):
        raise WireError(f"{cls.UNIQUE}: names must be unique, got {list(names)}", "schema")


_VERSION = Annotated[int, Meta(ge=1, description=f"wire schema version, now {SCHEMA_VERSION}",
                               extra_json_schema={"const": SCHEMA_VERSION})]


class Message(Part, frozen=True, kw_only=True):
    """A top-level message (its own key expression, its own schema file)."""

    schema_version: _VERSION = SCHEMA_VERSION


M = TypeVar("M", bound=Part)
#: how `Part.__post_init__` checks the structs being built on this thread: every check (None:
#: built in Python, or `convert` from objects), all but the finiteness pass (decoding JSON,
#: which cannot hold NaN / inf), or none (`trusted`)
_LOCAL = threading.local()
_FROM_JSON, _TRUSTED = object(), object()
_CROSS: dict[type, bool] = {}  # struct class → whether it has checks across its fields


def trusted(build: Callable[[], M]) -> M:
    """`build()`, its messages built without `__post_init__`'s checks: only for values this
    process computed and knows valid (the detector's index: Detector.step keeps its outputs
    finite, its vectors one per joint). Decoded messages are always checked."""
    _LOCAL.mode = _TRUSTED
    try:
        return build()
    finally:
        _LOCAL.mode = None


_ENCODER = msgspec.json.Encoder()
_DECODERS: dict[type, msgspec.json.Decoder] = {}
_NONFINITE_TOKENS = (b"NaN", b"Infinity", b"-Infinity")


def decode(cls: type[M], payload: bytes | bytearray | memoryview | str) -> M:
    """Parse and validate one `cls` message, or raise WireError (`.reason` in REASONS)."""
    dec = _DECODERS.get(cls)
    if dec is None:
        dec = _DECODERS[cls] = msgspec.json.Decoder(cls)
    _LOCAL.mode = _FROM_JSON
    try:
        return dec.decode(payload)
    except msgspec.ValidationError as exc:
        raise _invalid(cls, exc) from None
    except msgspec.DecodeError as exc:
        reason = _malformed(payload, str(exc))
        text = str(exc) if reason != "nonfinite" else (  # not msgspec's "invalid character"
            f"{exc}: a NaN / Infinity value, which JSON cannot carry (a reading that is no "
            "number)")
        raise WireError(f"{_kind(cls)}: {text}", reason) from None
    finally:
        _LOCAL.mode = None


def convert(obj: Any, cls: type[M]) -> M:
    """The `cls` message from a decoded JSON object (e.g. the dashboard's dicts), or
    WireError."""
    try:
        return msgspec.convert(obj, cls)
    except msgspec.ValidationError as exc:
        raise _invalid(cls, exc) from None


def _invalid(cls: type[Part], exc: msgspec.ValidationError) -> WireError:
    cause, text = exc.__cause__, str(exc)
    if isinstance(cause, WireError):  # raised by __post_init__
        return WireError(f"{_kind(cls)}: {text}", cause.reason)
    return WireError(f"{_kind(cls)}: {text}", "nonfinite" if text.startswith(
        "Number out of range") else "schema")


def _kind(cls: type[Part]) -> str:
    return cls.KIND or cls.__name__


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


def decode_command(name: str, payload: bytes | str) -> Part:
    """The command `name` (`<service>/<verb>`, e.g. sim/inject), or WireError."""
    cls = COMMANDS.get(name)
    if cls is None:
        raise WireError(f"unknown command {name!r}; commands are {sorted(COMMANDS)}")
    return decode(cls, payload)


def decode_obj(kind: str, payload: bytes | str) -> dict[str, Any]:
    """The validated message of `kind` (in MESSAGES) as plain JSON values, or WireError."""
    return msgspec.to_builtins(decode(MESSAGES[kind], payload))
