"""Wire format: round trips, strict validation, the schema files, the command keys."""

from __future__ import annotations

import json
import math
import sys

import jsonschema
import msgspec
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from detector import RobotModel, wire
from detector import schema as wire_schema
from detector.errors import WireError
from detector.transport import Keys

pytestmark = pytest.mark.parallel  # offline: scripts/test.sh runs it on every core

ALL = list(wire.MESSAGES.values())


@pytest.mark.parametrize("cls", ALL, ids=lambda c: c.KIND)
def test_round_trip_is_exact(cls):
    msg = wire_schema.example(cls)
    payload = wire.encode(msg)
    back = wire.decode(cls, payload)
    assert back == msg and wire.encode(back) == payload
    assert json.loads(payload)["schema_version"] == wire.SCHEMA_VERSION


def _schema(kind: str) -> dict:
    return json.loads((wire_schema.SCHEMA_DIR / wire_schema.schema_filename(kind)).read_text())


@pytest.mark.parametrize("cls", ALL, ids=lambda c: c.KIND)
def test_examples_validate_against_schema_files(cls):
    schema = _schema(cls.KIND)
    jsonschema.Draft202012Validator.check_schema(schema)
    jsonschema.validate(json.loads(wire.encode(wire_schema.example(cls))), schema)


def test_schema_files_are_current():
    expected = wire_schema.schema_texts()
    on_disk = {p.name: p.read_text(encoding="utf-8") for p in wire_schema.SCHEMA_DIR.glob("*.json")}
    assert on_disk == expected, "run `python -m detector.schema` to regenerate detector/schemas"


def test_decoded_messages_are_frozen_with_plain_vectors():
    msg = wire.decode(wire.State, wire.encode(wire_schema.example(wire.State)))
    assert type(msg.position) is list and all(type(x) is float for x in msg.position)
    with pytest.raises(AttributeError):
        msg.seq = 3  # frozen


def _state(**changes):
    obj = json.loads(wire.encode(wire_schema.example(wire.State)))
    obj.update(changes)
    return obj


BAD = [
    (b"\xff\xfe\x00garbage", "garbage", "malformed"),
    (b'{"stamp": 1.0,', "json", "truncated"),
    (b"[1, 2, 3]", "schema", "Expected `object`"),
    (json.dumps(_state(stamp=float("nan"))).encode(), "nonfinite", "malformed"),
    # said for what it is (it read "invalid character" alone)
    (json.dumps(_state(position=[0.0, float("nan"), 0.0])).encode(), "nonfinite",
     "a NaN / Infinity value, which JSON cannot carry"),
    (json.dumps(_state(position=[0.0, float("inf"), 0.0])).encode(), "nonfinite", "malformed"),
    (json.dumps(_state(position=[0.0, float("-inf"), 0.0])).encode(), "nonfinite", "malformed"),
    (json.dumps(_state()).replace("0.5", "1e999").encode(), "nonfinite", "out of range"),
    (json.dumps(_state(stamp=10**400)).encode(), "nonfinite", "out of range"),
    (json.dumps(_state(position=[0.0, 1.0])).encode(), "length", "expected 3 values"),
    (json.dumps(_state(name=["a", "a", "b"])).encode(), "schema", "unique"),
    (json.dumps(_state(seq=-1)).encode(), "schema", ">= 0"),
    (json.dumps(_state(seq=1.5)).encode(), "schema", "Expected `int`"),
    (json.dumps(_state(stamp="now")).encode(), "schema", "Expected `float`"),
    (json.dumps(_state(position=[0.0, True, 0.0])).encode(), "schema", "Expected `float`"),
    (json.dumps(_state(schema_version=1)).encode(), "version", "unsupported schema_version"),
    (json.dumps({k: v for k, v in _state().items() if k != "effort"}).encode(),
     "schema", "missing required field `effort`"),
]


@pytest.mark.parametrize(("payload", "reason", "text"), BAD, ids=[b[1] + str(i)
                                                                 for i, b in enumerate(BAD)])
def test_bad_state_is_rejected_with_a_reason(payload, reason, text):
    with pytest.raises(WireError, match=text) as info:
        wire.decode(wire.State, payload)
    assert info.value.reason == reason and reason in wire.REASONS


def test_fixed_lengths_and_enums():
    with pytest.raises(WireError, match="length >= 6"):
        wire.decode(wire.Wrench, b'{"wrench": [1, 2, 3]}')
    with pytest.raises(WireError, match="Invalid enum value 'square'"):
        wire.decode(wire.Inject, b'{"link": "l", "force": [1, 0, 0], "duration": 0.1, '
                                 b'"shape": "square"}')
    with pytest.raises(WireError, match="unknown command"):
        wire.decode_command("sim/explode", b"{}")
    with pytest.raises(WireError, match="unknown command"):
        wire.decode_command("inject", b"{}")  # the service is part of the name


def test_commands_need_no_version_and_ignore_unknown_fields():
    assert isinstance(wire.decode_command("sim/reset", b"{}"), wire.Reset)
    msg = wire.decode_command("detector/thresholds", b'{"score": 7, "future_field": 1}')
    assert msg.score == 7.0 and msg.rows is None and msg.sequential is None
    inject = wire.decode_command("sim/inject", b'{"link": "l", "force": [1, 0, 0], "duration": 1}')
    assert inject.point == [0.0, 0.0, 0.0] and inject.shape == "rect"


def test_index_carries_the_sequential_statistic_or_null():
    index = wire_schema.example(wire.Index)
    assert json.loads(wire.encode(index))["sequential"] is None
    index = msgspec.structs.replace(index, sequential=3.5, threshold=wire.Threshold(
        score=5.0, sequential=8.0))
    back = wire.decode(wire.Index, wire.encode(index))
    assert (back.sequential, back.threshold.sequential) == (3.5, 8.0)


_FLOAT_FIELDS = [("Alert", "peak_score"), ("Latency", "e2e_s"), ("Index", "score"),
                 ("Index", "tau_ext"), ("Flags", "cond"), ("Collision", "force_world"),
                 ("Threshold", "rows"), ("State", "effort")]


@pytest.mark.parametrize(("cls", "name"), _FLOAT_FIELDS)
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_nan_and_inf_never_leave_as_null(cls, name, bad):
    """msgspec writes NaN as null: every message checks its floats when it is built."""
    base = {"Alert": lambda: wire_schema.example(wire.Alert), "Index": lambda: wire_schema.example(wire.Index),
            "State": lambda: wire_schema.example(wire.State),
            "Latency": lambda: wire.Latency(1e-5, 1e-4),
            "Flags": lambda: wire.Flags(contact=True, collision=False, cond=1.0),
            "Collision": lambda: wire.Collision(0, "l", [0.0] * 3, [1.0] * 3),
            "Threshold": lambda: wire.Threshold(rows=[1.0] * 3)}[cls]()
    value = getattr(base, name)
    value = [*value[:-1], bad] if isinstance(value, list) else bad
    with pytest.raises(WireError, match="NaN / inf") as info:
        msgspec.structs.replace(base, **{name: value})
    assert info.value.reason == "nonfinite"


def test_finite_values_whose_sum_overflows_are_valid():
    msg = wire.State(1.0, 0, ("a", "b"), [1e308, 1e308], [0.0, 0.0], [0.0, 0.0])
    assert wire.decode(wire.State, wire.encode(msg)) == msg


# --- the decoder accepts exactly what the JSON Schema (plus equal lengths) accepts ----------

_NAMES = [f"j{i}" for i in range(7)]
_ODD_VALUES = [0.5, -3, 2**70, 10**400, True, None, "1.5", [1.0], {"a": 1}, 1e308, -0.0]
# strict JSON types: an integer is a JSON integer token (not 1.0), a number is finite
def _finite_number(_checker, x) -> bool:
    if type(x) is float:
        return math.isfinite(x)
    return type(x) is int and abs(x) <= sys.float_info.max


_CHECKER = jsonschema.Draft202012Validator.TYPE_CHECKER.redefine_many({
    "integer": lambda _c, x: type(x) is int, "number": _finite_number})
_STRICT = jsonschema.validators.extend(jsonschema.Draft202012Validator, type_checker=_CHECKER)


def _schema_accepts(obj: dict) -> bool:
    return _STRICT(_schema("state")).is_valid(obj)


def _reference_accepts(obj: dict) -> bool:
    if not _schema_accepts(obj):
        return False
    return len(obj["position"]) == len(obj["velocity"]) == len(obj["effort"]) == \
        len(obj["name"]) and obj.get("schema_version", wire.SCHEMA_VERSION) == \
        wire.SCHEMA_VERSION


@given(st.data())
@settings(max_examples=400, deadline=None)
def test_state_decoder_agrees_with_the_schema(data) -> None:
    n = data.draw(st.integers(1, 7), label="n")
    obj: dict = {"schema_version": wire.SCHEMA_VERSION,
                 "stamp": data.draw(st.floats(0, 2e9), label="stamp"),
                 "seq": data.draw(st.integers(0, 2**40), label="seq"), "name": _NAMES[:n]}
    for f in ("position", "velocity", "effort"):
        obj[f] = data.draw(st.lists(st.floats(-1e3, 1e3), min_size=n, max_size=n), label=f)
    mutation = data.draw(st.sampled_from(
        ["none", "value", "length", "missing", "field", "version", "names", "extra", "twice"]))
    if mutation == "value":  # an odd value in a vector or a scalar field
        where = data.draw(st.sampled_from(["position", "velocity", "effort", "stamp", "seq"]))
        odd = data.draw(st.sampled_from(_ODD_VALUES))
        if where in ("stamp", "seq"):
            obj[where] = odd
        else:
            obj[where][data.draw(st.integers(0, n - 1))] = odd
    elif mutation == "length":
        obj[data.draw(st.sampled_from(["position", "velocity", "effort"]))].append(0.0)
    elif mutation == "missing":
        del obj[data.draw(st.sampled_from(sorted(obj)))]
    elif mutation == "field":
        obj[data.draw(st.sampled_from(sorted(obj)))] = data.draw(st.sampled_from(_ODD_VALUES))
    elif mutation == "version":
        obj["schema_version"] = data.draw(st.sampled_from([1, 3, 0, 2.0, "2", None]))
    elif mutation == "names":
        obj["name"] = data.draw(st.sampled_from([["a"] * n, [1] * n, "j0", _NAMES[1:n + 1]]))
    elif mutation == "extra":
        obj["comment"] = "producers may add fields"
    payload = json.dumps(obj).encode()
    valid = _reference_accepts(obj)
    if mutation == "twice":  # a key given twice: each value must have the field's type, the
        # last one counts
        key = data.draw(st.sampled_from(sorted(set(obj) - {"schema_version"})))
        odd = data.draw(st.sampled_from([*_ODD_VALUES, [0.0] * n]))
        first = b'{"%s": %s, ' % (key.encode(), json.dumps(odd).encode())
        payload = payload.replace(b"{", first, 1)
        valid = valid and _schema_accepts({**obj, key: odd})
    try:
        msg = wire.decode(wire.State, payload)
    except WireError as exc:
        assert exc.reason in wire.REASONS
        assert not valid, exc
    else:
        assert valid
        ref = json.loads(payload)
        assert (msg.stamp, msg.seq, list(msg.name)) == (ref["stamp"], ref["seq"], ref["name"])
        for f in ("position", "velocity", "effort"):
            assert getattr(msg, f) == [float(x) for x in ref[f]]


def test_keys():
    keys = Keys("ng")
    assert keys.state("r1") == "ng/robot/r1/state"
    assert keys.cmd("r1", "sim", "inject") == "ng/robot/r1/cmd/sim/inject"
    assert keys.command("r1", wire.Thresholds()) == "ng/robot/r1/cmd/detector/thresholds"
    # the sender's name, which the access policy checks (detector.access)
    assert keys.command("r1", wire.Clear, by="operator") == \
        "ng/robot/r1/cmd/detector/clear/by/operator"
    from bridge.record import kind_of  # the recorder types it as the command it is
    assert kind_of("cmd/detector/clear/by/operator") == "cmd/detector/clear"
    assert keys.cmd("*", "detector") == "ng/robot/*/cmd/detector/*"
    assert keys.parse("ng/robot/r1/info/detector") == ("r1", "info/detector")
    with pytest.raises(ValueError):
        keys.parse("other/robot/r1/state")


def _doc_examples():
    import re

    text = (wire_schema.SCHEMA_DIR.parents[1] / "docs" / "wire.md").read_text(encoding="utf-8")
    return re.findall(r"<!-- message: (\S+) -->\s*```json\n(.*?)```", text, re.S)


def test_docs_examples_are_valid_messages():
    examples = _doc_examples()
    kinds = {k for k, _ in examples}
    assert {"state", "truth", "index", "alert", "status", "info", "detector_info"} <= kinds
    for kind, body in examples:
        wire.decode(wire.MESSAGES[kind], body)
        jsonschema.validate(json.loads(body), _schema(kind))


def test_the_docs_state_example_keeps_the_sign_convention():
    """The iiwa at rest: effort is g(q) (it had the other sign, a 75 Nm residual for a tool
    that copied it)."""
    body = next(b for k, b in _doc_examples() if k == "state")
    msg = wire.decode(wire.State, body)
    iiwa = RobotModel.preset("iiwa")
    np.testing.assert_allclose(msg.effort, iiwa.gravity(np.array(msg.position)), atol=0.06)


def test_each_service_obeys_exactly_its_own_commands():
    from sim.serve import SIM_COMMANDS

    sim, detector = ({k.partition("/")[2]: c for k, c in wire.COMMANDS.items()
                      if k.startswith(f"{service}/")} for service in ("sim", "detector"))
    assert set(SIM_COMMANDS) == set(sim.values())
    assert set(detector.values()) == {wire.Thresholds, wire.Clear}
    assert set(wire.COMMANDS.values()) == set(sim.values()) | set(detector.values())
    for service, commands in (("sim", sim), ("detector", detector)):
        for verb, cls in commands.items():
            assert Keys().command("r", cls) == f"nullguard/robot/r/cmd/{service}/{verb}"
