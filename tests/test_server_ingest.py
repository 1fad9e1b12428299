"""The dashboard's fast index decode accepts and rejects exactly what `wire.Index` does."""

from __future__ import annotations

import json

import msgspec
import pytest

from detector import wire
from detector.errors import WireError
from server.ingest import IndexView, decode_index
from server.testing import index_message


def test_same_json_schema_as_the_wire_message() -> None:
    assert msgspec.json.schema(IndexView) == msgspec.json.schema(wire.Index)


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


ACCEPTED = {"good", "optional nulls", "unknown field"}


@pytest.mark.parametrize(("name", "payload"), _variants(), ids=[n for n, _ in _variants()])
def test_same_verdict_as_the_wire_decoder(name: str, payload: bytes) -> None:
    try:
        ref = msgspec.to_builtins(wire.decode(wire.Index, payload))
    except WireError as exc:
        assert name not in ACCEPTED, exc
        with pytest.raises(WireError) as got:
            decode_index(payload)
        assert got.value.reason == exc.reason, (name, str(got.value), str(exc))
        return
    assert name in ACCEPTED
    assert msgspec.to_builtins(decode_index(payload)) == ref, name
