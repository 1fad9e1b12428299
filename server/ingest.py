"""Validated decoding of the 1 kHz index stream at a few µs per sample.

`detector.wire.Index` validates twice on decode: msgspec checks the JSON against the schema
in C (types, constraints, finite numbers: JSON has no NaN / Infinity and msgspec rejects
numbers out of float range), then every `Part.__post_init__` re-checks finiteness in Python
and converts nothing. At 20 robots × 1 kHz that Python pass, and `msgspec.to_builtins` after
it, were most of the dashboard's ingest CPU. `unchecked(cls)` is the same schema as a wire
struct (same fields, types, constraints and defaults, derived from the class, so it cannot
drift) without the Python hooks; `decode_index` adds back the checks the hooks did that JSON
does not already guarantee (`detector.codec.check_fields`: the schema version, equal
lengths of τ_ext and N).
tests/test_server_ingest.py holds the two to the same JSON Schema and the same verdicts.
"""

from __future__ import annotations

import types
import typing
from typing import Any

import msgspec

from detector import wire
from detector.codec import check_fields

_VIEWS: dict[type, type] = {}


def _view_type(tp: Any) -> Any:
    """`tp` with every wire struct in it replaced by its unchecked twin."""
    if isinstance(tp, type) and issubclass(tp, wire.Part):
        return unchecked(tp)
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if not args:
        return tp
    if origin is typing.Annotated:
        return typing.Annotated[(_view_type(args[0]), *tp.__metadata__)]
    if origin in (types.UnionType, typing.Union):
        return typing.Union[tuple(_view_type(a) for a in args)]  # noqa: UP007
    return origin[tuple(_view_type(a) for a in args)]


def unchecked(cls: type[wire.Part]) -> type[msgspec.Struct]:
    """A struct with `cls`'s JSON schema and no `__post_init__` (nested parts likewise)."""
    view = _VIEWS.get(cls)
    if view is None:
        fields: list[tuple[Any, ...]] = []
        for f in msgspec.structs.fields(cls):
            tp = _view_type(f.type)
            if f.required:
                fields.append((f.name, tp))
            elif f.default_factory is not msgspec.NODEFAULT:
                fields.append((f.name, tp, msgspec.field(default_factory=f.default_factory)))
            else:
                fields.append((f.name, tp, f.default))
        view = _VIEWS[cls] = msgspec.defstruct(
            cls.__name__, fields, kw_only=True, frozen=True, gc=False,
            module=__name__, forbid_unknown_fields=cls.__struct_config__.forbid_unknown_fields)
        view.__doc__, view.KIND = cls.__doc__, cls.KIND  # (KIND: named in errors)
    return view


assert wire.Index._check is wire.Part._check  # nothing beyond what `check_fields` does
IndexView = unchecked(wire.Index)


def decode_index(payload: bytes) -> Any:
    """One index sample as an `IndexView`, validated as `wire.decode(wire.Index, …)` would
    (WireError with the same `reason` otherwise)."""
    msg = wire.decode(IndexView, payload)
    check_fields(wire.Index, msg)  # what JSON does not already guarantee (finite numbers)
    return msg
