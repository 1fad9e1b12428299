"""Decoding JSON skips the Python finiteness pass (JSON cannot hold NaN / inf and msgspec
rejects numbers beyond float range) and still gives every verdict of a message built in
Python: the same rejections with the same reasons, the same accepted values."""

from __future__ import annotations

import json

import msgspec
import pytest

from detector import wire
from detector.errors import WireError
from server.testing import index_message

pytestmark = pytest.mark.parallel  # offline: scripts/test.sh runs it on every core


def _variants() -> list[tuple[str, bytes]]:
    good = index_message(7, 1.7e9, spike=0.5)
    text = json.dumps(good)
    cases = {
        "good": good,
        "optional nulls": {**good, "sequential": None,
                           "flags": {**good["flags"], "cond": None, "rule": None}},
        "version": {**good, "schema_version": wire.SCHEMA_VERSION + 1},
        "lengths": {**good, "N": good["N"][:-1]},
        "missing": {k: v for k, v in good.items() if k != "score"},
        "type": {**good, "tau_ext": ["x"] * 7},
        "null score": {**good, "score": None},
        "negative threshold": {**good, "threshold": {**good["threshold"], "score": -1.0}},
        "negative seq": {**good, "seq": -1},
        "unknown field": {**good, "extra": 1},
    }
    out = [(name, json.dumps(msg).encode()) for name, msg in cases.items()]
    out += [("overflow", text.replace('"score": ', '"score": 1e999, "x": ', 1).encode()),
            ("nan token", text.replace('"cond": 12.5', '"cond": NaN').encode()),
            ("garbage", b"\xff\xfe not json"),
            ("truncated", text[:-20].encode())]
    return out


#: verdict per variant: accepted (None) or the WireError reason
VERDICTS = {"good": None, "optional nulls": None, "unknown field": None, "version": "version",
            "lengths": "length", "missing": "schema", "type": "schema", "null score": "schema",
            "negative threshold": "schema", "negative seq": "schema", "overflow": "nonfinite",
            "nan token": "nonfinite", "garbage": "garbage", "truncated": "json"}


@pytest.mark.parametrize(("name", "payload"), _variants(), ids=[n for n, _ in _variants()])
def test_decode_gives_the_verdict_of_a_python_built_message(name: str, payload: bytes) -> None:
    try:
        got = wire.decode(wire.Index, payload)
    except WireError as exc:
        assert exc.reason == VERDICTS[name], (name, str(exc))
        return
    assert VERDICTS[name] is None, name
    # the same value, checked in full, when built in Python from the decoded object
    obj = msgspec.to_builtins(got)
    assert msgspec.to_builtins(wire.convert(obj, wire.Index)) == obj
    assert msgspec.to_builtins(wire.decode(wire.Index, wire.encode(got))) == obj


@pytest.mark.parametrize("where", ["score", "tau_ext", "flags"])
def test_python_built_messages_still_reject_nan(where: str) -> None:
    good = index_message(7, 1.7e9, spike=0.5)
    bad = {**good, "score": float("nan")} if where == "score" else (
        {**good, "tau_ext": [float("inf")] * 7} if where == "tau_ext" else
        {**good, "flags": {**good["flags"], "cond": float("nan")}})  # a nested struct
    with pytest.raises(WireError) as exc:
        wire.convert(bad, wire.Index)
    assert exc.value.reason == "nonfinite"
    wire.decode(wire.Index, json.dumps(good).encode())  # a decode between leaves no mode behind
    with pytest.raises(WireError):
        wire.convert(bad, wire.Index)
