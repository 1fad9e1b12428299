"""Settings per command: each lists and accepts only its own flags; lists are lists; the
detector config is a nested model; the demo hands its settings to its children."""

from __future__ import annotations

import argparse
import json

import pytest

from detector.decision import DetectorConfig
from detector.errors import ConfigError
from detector.settings import (
    SERVICE_PORTS,
    DashboardSettings,
    DemoSettings,
    DetectorSettings,
    Settings,
    SimSettings,
    add_arguments,
    from_args,
)
from detector.transport import zenoh_config
from server.cli import build_parser, commands, main


@pytest.fixture(autouse=True)
def _clean_env(monkeypatch):
    import os

    for k in [k for k in os.environ if k.startswith("NULLGUARD_")]:
        monkeypatch.delenv(k)


def _args(cls, argv):
    p = argparse.ArgumentParser()
    add_arguments(p, cls)
    return from_args(p.parse_args(argv))


def test_settings_env_flags_and_defaults(monkeypatch):
    monkeypatch.setenv("NULLGUARD_ZENOH_MODE", "client")
    monkeypatch.setenv("NULLGUARD_ZENOH_CONNECT", "tcp/10.0.0.1:7447, tcp/10.0.0.2:7447")
    monkeypatch.setenv("NULLGUARD_PREFIX", "plant7")
    s = _args(SimSettings, ["--robot-id", "cell3", "--no-loop"])
    assert (s.zenoh_mode, s.prefix, s.robot_id, s.loop) == ("client", "plant7", "cell3", False)
    assert s.zenoh_connect == ["tcp/10.0.0.1:7447", "tcp/10.0.0.2:7447"]
    assert s.connect_endpoints("detector") == ["tcp/10.0.0.1:7447", "tcp/10.0.0.2:7447"]
    assert _args(SimSettings, ["--zenoh-connect", ""]).connect_endpoints("detector") == []


def test_lists_are_lists_repeated_or_comma_separated(monkeypatch):
    s = _args(DetectorSettings, ["--zenoh-connect", "tcp/a:1", "--zenoh-connect",
                                 "tcp/b:2,tcp/c:3", "--robots", "cell1-*,arm7",
                                 "--locked-joints", "f1", "--locked-joints", "f2"])
    assert s.zenoh_connect == ["tcp/a:1", "tcp/b:2", "tcp/c:3"]
    assert s.robots == ["cell1-*", "arm7"] and s.locked_joints == ["f1", "f2"]
    monkeypatch.setenv("NULLGUARD_ROBOTS", "arm0, arm1")
    monkeypatch.setenv("NULLGUARD_LOCKED_JOINTS", "a,b")
    s = DetectorSettings()
    assert s.robots == ["arm0", "arm1"] and s.locked_joints == ["a", "b"]
    assert DetectorSettings(robots=["x"]).robots == ["x"]  # a list from Python stays one
    with pytest.raises(ConfigError, match="robots"):
        DetectorSettings.load(robots=["a/b"])


def test_detector_config_is_a_nested_model(tmp_path, monkeypatch):
    assert DetectorSettings().detector_config == DetectorConfig()
    s = _args(DetectorSettings, ["--detector-config", '{"auto_reset_s": 0.3, "gain": 500}'])
    assert isinstance(s.detector_config, DetectorConfig)
    assert (s.detector_config.auto_reset_s, s.detector_config.gain) == (0.3, 500.0)
    path = tmp_path / "det.json"
    path.write_text('{"rule": "combined", "glr_windows_s": [0.01, 0.02]}')
    s = _args(DetectorSettings, ["--detector-config", str(path)])
    assert s.detector_config.rule == "combined"
    assert s.detector_config.glr_windows_s == (0.01, 0.02)
    monkeypatch.setenv("NULLGUARD_DETECTOR_CONFIG", '{"debounce": 3}')
    assert DetectorSettings().detector_config.debounce == 3
    monkeypatch.delenv("NULLGUARD_DETECTOR_CONFIG")
    monkeypatch.setenv("NULLGUARD_DETECTOR_CONFIG__AUTO_RESET_S", "0.7")
    assert DetectorSettings().detector_config.auto_reset_s == 0.7
    with pytest.raises(ConfigError, match=r"detector_config.*nope"):
        DetectorSettings.load(detector_config='{"nope": 1}')
    # a misspelt key is refused everywhere the config is read (analyze's flag kept the
    # default for it without a word), with the key it was likely meant to be
    from detector.settings import parse_detector_config
    for load in (parse_detector_config,
                 lambda t: DetectorSettings.load(detector_config=t).detector_config):
        with pytest.raises(ConfigError, match=r"unknown key\(s\) \['score_treshold'\]; "
                           r"'score_treshold': did you mean 'score_threshold'\?"):
            load('{"score_treshold": 9, "rule": "combined"}')
        assert load('{"score_threshold": 9}').score_threshold == 9.0
    with pytest.raises(ConfigError, match="gain × dt"):
        DetectorSettings.load(detector_config='{"gain": 5000}')
    with pytest.raises(ConfigError, match="detector_config"):
        DetectorSettings.load(detector_config="{oops")
    # the task's axes by name, as DetectorConfig and docs name them (the flag took indices only)
    for dims, rows in ((["fx", "fy", "fz"], ("fx", "fy", "fz")), ([0, 1, 2], (0, 1, 2)),
                       ("force", "force")):
        s = DetectorSettings.load(detector_config=json.dumps({"task_dims": dims}))
        assert s.detector_config.task_dims == rows
    with pytest.raises(ConfigError, match="unknown task axis 'q'"):
        DetectorSettings.load(detector_config='{"task_dims": ["q"]}')
    with pytest.raises(ConfigError, match="readable file"):
        DetectorSettings.load(detector_config=str(tmp_path / "missing.json"))


def test_default_peer_endpoints_are_fixed_loopback():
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
        Settings.load(zenoh_mode="router-ish")
    with pytest.raises(ConfigError, match="robot id"):
        SimSettings.load(robot_id="a/b")
    with pytest.raises(ConfigError, match="port"):
        SimSettings.load(port=9000)  # not a setting of the simulator


def test_zenoh_config_file_with_overrides(tmp_path):
    path = tmp_path / "zenoh.json5"
    path.write_text('{mode: "client", connect: {endpoints: ["tcp/10.1.1.1:7447"]}, '
                    'scouting: {multicast: {enabled: false}}}')
    conf = zenoh_config(Settings.load(zenoh_config=path), "detector")
    assert json.loads(conf.get_json("mode")) == "client"
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/10.1.1.1:7447"]
    conf = zenoh_config(Settings.load(zenoh_config=path, zenoh_connect="tcp/10.2.2.2:7447"),
                        "detector")
    assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/10.2.2.2:7447"]
    with pytest.raises(ConfigError, match="cannot load Zenoh config"):
        zenoh_config(Settings.load(zenoh_config=tmp_path / "missing.json5"))


#: per command: flags it must list, flags of other commands it must not
OWN_FLAGS = {
    "nullguard sim serve": ({"--robot-id", "--scenario", "--rate", "--loop", "--robot",
                             "--zenoh-listen", "--seed"},
                            {"--port", "--token", "--robots", "--detector-config",
                             "--status-period", "--handover"}),
    "nullguard detect": ({"--robots", "--detector-config", "--status-period", "--handover",
                          "--detector-id", "--robot", "--zenoh-connect"},
                         {"--port", "--host", "--token", "--viser-port", "--scenario",
                          "--rate", "--loop", "--robot-id"}),
    "nullguard serve": ({"--host", "--port", "--viser-port", "--token", "--no-3d",
                         "--zenoh-listen"},
                        {"--robots", "--detector-config", "--scenario", "--robot-id",
                         "--robot", "--status-period", "--rate"}),
    "nullguard demo": ({"--host", "--port", "--token", "--robot", "--robot-id", "--scenario",
                        "--rate", "--detector-config"},
                       {"--zenoh-listen", "--robots", "--status-period", "--handover",
                        "--detector-id"}),
    "nullguard play": ({"--robot-id", "--prefix", "--credentials"},
                       {"--port", "--robots", "--scenario", "--detector-config"}),
    "nullguard listen": ({"--prefix", "--zenoh-connect"},
                         {"--robot-id", "--port", "--robots", "--scenario"}),
}


@pytest.mark.parametrize("command", OWN_FLAGS)
def test_each_command_lists_only_its_own_flags(command):
    parser = commands(build_parser())[command]
    listed = set(parser._option_string_actions)
    shown = parser.format_help()
    own, foreign = OWN_FLAGS[command]
    assert own <= listed, own - listed
    assert not foreign & listed, foreign & listed
    for f in own:
        assert f in shown


@pytest.mark.parametrize(("argv", "owners"), [
    (["detect", "--port", "9000"], "nullguard serve, nullguard demo"),
    (["serve", "--robots", "arm*"], "nullguard detect"),
    (["sim", "serve", "--detector-config", "{}"], "nullguard detect, nullguard demo"),
    (["demo", "--zenoh-listen", "tcp/127.0.0.1:1"], "nullguard sim serve, nullguard detect"),
    (["detect", "--scenario=paper"], "nullguard sim serve, nullguard demo"),
])
def test_a_flag_of_another_command_is_a_clear_error(argv, owners, capsys):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    flag = argv[-1].partition("=")[0] if "=" in argv[-1] else argv[-2]
    command = "nullguard " + " ".join(a for a in argv if not a.startswith("-") and a in (
        "sim", "serve", "detect", "demo"))
    said = err.partition(f"{flag} is not a flag of {command}; it is a flag of ")[2]
    assert said, err
    listed = said.partition(" (see")[0].split(", ")
    assert set(owners.split(", ")) <= set(listed) and command not in listed, err


def test_an_unknown_flag_still_says_unknown(capsys):
    with pytest.raises(SystemExit):
        main(["detect", "--no-such-flag"])
    assert "--no-such-flag is not a flag of nullguard detect (see" in capsys.readouterr().err


@pytest.mark.parametrize(("flags", "says"), [
    (["--count", "-1"], "--count: must be a finite number >= 0"),
    (["--count", "two"], "--count: not a number"),
    (["--duration", "nan"], "--duration: must be a finite number >= 0"),
    (["--duration", "-1"], "--duration: must be a finite number >= 0"),
    (["--robot-filter", "a/b"], "--robot-filter: robot id must be one key chunk"),
])
def test_listen_refuses_limits_it_cannot_keep(capsys, flags, says):
    """`listen` stopped at once (rc 0, nothing printed) on a negative or NaN duration, and
    took a robot filter that no robot id can match."""
    with pytest.raises(SystemExit) as exc:
        main(["listen", *flags])
    assert exc.value.code == 2 and says in capsys.readouterr().err


def test_the_demo_hands_its_settings_to_each_child(monkeypatch):
    from server.commands import DemoPorts, _base_env, _service_env

    demo = _args(DemoSettings, ["--robot", "panda", "--robot-id", "cell2", "--rate", "0.5",
                                "--zenoh-connect", "tcp/10.0.0.9:7447", "--token", "t" * 12,
                                "--no-loop"])
    assert demo.detector_config.auto_reset_s == 1.0  # the demo's own default
    ports = DemoPorts(8000, None, dict(SERVICE_PORTS))
    base = _base_env(demo)
    for service, cls in (("sim", SimSettings), ("detector", DetectorSettings),
                         ("dashboard", DashboardSettings)):
        env = _service_env(base, demo, ports, service)
        for k, v in env.items():
            if k.startswith("NULLGUARD_"):
                monkeypatch.setenv(k, v)
        child = cls()
        assert child.listen_endpoints(service) == [f"tcp/127.0.0.1:{SERVICE_PORTS[service]}"]
        assert "tcp/10.0.0.9:7447" in child.connect_endpoints(service)
        if cls is SimSettings:
            assert (child.robot, child.robot_id, child.rate, child.loop) == (
                "panda", "cell2", 0.5, False)
        if cls is DetectorSettings:
            assert child.detector_config == demo.detector_config
            assert child.robot == "panda"
        if cls is DashboardSettings:
            assert child.token == "t" * 12


def test_dashboard_settings_have_no_default_token():
    s = DashboardSettings()
    assert s.token is None and s.host == "127.0.0.1" and s.port == 8000
    assert json.loads(DashboardSettings(viser_port=9001).model_dump_json())["viser_port"] == 9001
