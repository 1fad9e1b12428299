"""Wire format: round trips, strict validation, the schema files, settings → Zenoh config."""

from __future__ import annotations

import json

import jsonschema
import numpy as np
import pytest

from detector import wire
from detector.errors import ConfigError, WireError
from detector.settings import SERVICE_PORTS, Settings, add_arguments, from_args, load
from detector.transport import Keys, zenoh_config

ALL = list(wire.MESSAGES.values())


@pytest.mark.parametrize("cls", ALL, ids=lambda c: c.KIND)
def test_round_trip_is_exact(cls):
    msg = wire.example(cls)
    payload = msg.to_json()
    back = cls.from_json(payload)
    assert back.to_json() == payload
    assert json.loads(payload)["schema_version"] == wire.SCHEMA_VERSION


@pytest.mark.parametrize("cls", ALL, ids=lambda c: c.KIND)
def test_examples_validate_against_schema_files(cls):
    schema = json.loads((wire.SCHEMA_DIR / wire.schema_filename(cls.KIND)).read_text())
    jsonschema.Draft202012Validator.check_schema(schema)
    jsonschema.validate(json.loads(wire.example(cls).to_json()), schema)


def test_schema_files_are_current():
    expected = wire.schema_texts()
    on_disk = {p.name: p.read_text(encoding="utf-8") for p in wire.SCHEMA_DIR.glob("*.json")}
    assert on_disk == expected, "run `python -m detector.wire` to regenerate detector/schemas"


def test_schema_rejects_what_decoder_rejects():
    schema = json.loads((wire.SCHEMA_DIR / "state.schema.json").read_text())
    bad = json.loads(wire.example(wire.State).to_json())
    del bad["effort"]
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(bad, schema)
    with pytest.raises(WireError, match="missing field 'effort'"):
        wire.State.from_obj(bad)


def test_decoded_vectors_are_readonly():
    msg = wire.State.from_json(wire.example(wire.State).to_json())
    assert isinstance(msg.position, np.ndarray)
    with pytest.raises(ValueError):
        msg.position[0] = 1.0
    with pytest.raises(AttributeError):
        msg.seq = 3  # frozen


def _state(**changes):
    obj = json.loads(wire.example(wire.State).to_json())
    obj.update(changes)
    return obj


BAD = [
    (b"\xff\xfe\x00garbage", "garbage", "not UTF-8"),
    (b'{"stamp": 1.0,', "json", "invalid JSON"),
    (b"[1, 2, 3]", "schema", "expected a JSON object"),
    (json.dumps(_state(stamp=float("nan"))).encode(), "nonfinite", "NaN"),
    (json.dumps(_state(position=[0.0, float("inf"), 0.0])).encode(), "nonfinite", "NaN"),
    (json.dumps(_state()).replace("0.5", "1e999").encode(), "nonfinite", "NaN / inf"),
    (json.dumps(_state(position=[0.0, 1.0])).encode(), "length", "expected 3 values"),
    (json.dumps(_state(name=["a", "a", "b"])).encode(), "schema", "unique"),
    (json.dumps(_state(seq=-1)).encode(), "schema", "≥ 0"),
    (json.dumps(_state(seq=1.5)).encode(), "schema", "integer"),
    (json.dumps(_state(stamp="now")).encode(), "schema", "expected a number"),
    (json.dumps(_state(position=[0.0, True, 0.0])).encode(), "schema", "expected a number"),
    (json.dumps(_state(schema_version=2)).encode(), "version", "unsupported schema_version"),
    (json.dumps({k: v for k, v in _state().items() if k != "schema_version"}).encode(),
     "schema", "missing field 'schema_version'"),
]


@pytest.mark.parametrize(("payload", "reason", "text"), BAD, ids=[b[1] + str(i)
                                                                 for i, b in enumerate(BAD)])
def test_bad_state_is_rejected_with_a_reason(payload, reason, text):
    with pytest.raises(WireError, match=text) as info:
        wire.State.from_json(payload)
    assert wire.error_reason(info.value) == reason


def test_fixed_lengths_and_enums():
    with pytest.raises(WireError, match="expected 6 numbers"):
        wire.Wrench.from_obj({"wrench": [1, 2, 3]})
    with pytest.raises(WireError, match="must be one of"):
        wire.Inject.from_obj({"link": "l", "point": [0, 0, 0], "force": [1, 0, 0],
                              "duration": 0.1, "shape": "square"})
    with pytest.raises(WireError, match="unknown command"):
        wire.decode_command("explode", b"{}")


def test_commands_need_no_version_and_ignore_unknown_fields():
    assert isinstance(wire.decode_command("reset", b"{}"), wire.Reset)
    msg = wire.decode_command("thresholds", b'{"score": 7, "future_field": 1}')
    assert msg.score == 7.0 and msg.rows is None


def test_encoding_nan_is_an_error():
    msg = wire.Alert(1.0, 1, "collision", "start", "score", float("nan"))
    with pytest.raises(WireError, match="cannot encode"):
        msg.to_json()


def test_keys():
    keys = Keys("ng")
    assert keys.state("r1") == "ng/robot/r1/state"
    assert keys.cmd("r1", "inject") == "ng/robot/r1/cmd/inject"
    assert keys.parse("ng/robot/r1/info/detector") == ("r1", "info/detector")
    with pytest.raises(ValueError):
        keys.parse("other/robot/r1/state")


def test_settings_env_flags_and_defaults(monkeypatch):
    monkeypatch.setenv("NULLGUARD_ZENOH_MODE", "client")
    monkeypatch.setenv("NULLGUARD_ZENOH_CONNECT", "tcp/10.0.0.1:7447, tcp/10.0.0.2:7447")
    monkeypatch.setenv("NULLGUARD_PREFIX", "plant7")
    import argparse

    p = argparse.ArgumentParser()
    add_arguments(p)
    s = from_args(p.parse_args(["--robot-id", "cell3", "--no-loop"]))
    assert (s.zenoh_mode, s.prefix, s.robot_id, s.loop) == ("client", "plant7", "cell3", False)
    assert s.connect_endpoints("detector") == ["tcp/10.0.0.1:7447", "tcp/10.0.0.2:7447"]
    s = from_args(p.parse_args(["--zenoh-connect", ""]))
    assert s.connect_endpoints("detector") == []


def test_default_peer_endpoints_are_fixed_loopback(monkeypatch):
    for k in ("NULLGUARD_ZENOH_MODE", "NULLGUARD_ZENOH_CONNECT", "NULLGUARD_ZENOH_LISTEN"):
        monkeypatch.delenv(k, raising=False)
    s = Settings()
    assert s.zenoh_mode == "peer" and not s.zenoh_multicast
    assert s.listen_endpoints("detector") == [f"tcp/127.0.0.1:{SERVICE_PORTS['detector']}"]
    assert f"tcp/127.0.0.1:{SERVICE_PORTS['sim']}" in s.connect_endpoints("detector")
    assert f"tcp/127.0.0.1:{SERVICE_PORTS['detector']}" not in s.connect_endpoints("detector")
    assert s.listen_endpoints(None) == []  # tools only connect
    conf = zenoh_config(s, "detector")
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("listen/endpoints")) == s.listen_endpoints("detector")


def test_invalid_settings_are_config_errors():
    with pytest.raises(ConfigError, match="zenoh_mode"):
        load(zenoh_mode="router-ish")
    with pytest.raises(ConfigError, match="robot id"):
        load(robot_id="a/b")
    with pytest.raises(ConfigError, match="not valid JSON"):
        load(detector_config="{oops").detector_config_dict()


def _doc_examples():
    import re

    text = (wire.SCHEMA_DIR.parents[1] / "docs" / "wire.md").read_text(encoding="utf-8")
    return re.findall(r"<!-- message: (\S+) -->\s*```json\n(.*?)```", text, re.S)


def test_docs_examples_are_valid_messages():
    examples = _doc_examples()
    kinds = {k for k, _ in examples}
    assert {"state", "truth", "index", "alert", "status", "info", "detector_info"} <= kinds
    for kind, body in examples:
        wire.MESSAGES[kind].from_json(body)
        schema = json.loads((wire.SCHEMA_DIR / wire.schema_filename(kind)).read_text())
        jsonschema.validate(json.loads(body), schema)


def test_zenoh_config_file_with_overrides(tmp_path, monkeypatch):
    for k in ("NULLGUARD_ZENOH_MODE", "NULLGUARD_ZENOH_CONNECT", "NULLGUARD_ZENOH_LISTEN"):
        monkeypatch.delenv(k, raising=False)
    path = tmp_path / "zenoh.json5"
    path.write_text('{mode: "client", connect: {endpoints: ["tcp/10.1.1.1:7447"]}, '
                    'scouting: {multicast: {enabled: false}}}')
    conf = zenoh_config(load(zenoh_config=path), "detector")
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/10.1.1.1:7447"]
    conf = zenoh_config(load(zenoh_config=path, zenoh_connect="tcp/10.2.2.2:7447"), "detector")
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/10.2.2.2:7447"]
    with pytest.raises(ConfigError, match="cannot load Zenoh config"):
        zenoh_config(load(zenoh_config=tmp_path / "missing.json5"))
