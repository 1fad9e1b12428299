"""compose.yaml and the Dockerfile, tested without a Docker engine.

Static: the compose file parses, the router image is the Zenoh release of the Python package,
every service's command is one the `nullguard` CLI accepts and every `NULLGUARD_*` variable
is a settings field with a valid value; the Dockerfile is slim, non-root, has a health check
and the `nullguard` entrypoint.

End to end: the test opens a Zenoh router itself (zenoh-python, `mode: "router"`, loopback,
no multicast) and runs each service's command from compose.yaml as a real process with that
service's environment, the router address rewritten to the test's endpoint, the dashboard
bound to 127.0.0.1 on free ports. It checks that index samples and alerts reach the router's
own subscribers and the dashboard's REST API, after a collision injected through the
dashboard (REST → cmd/inject → sim). The image build and the same checks through real
containers and Docker's network: tests/test_docker.py.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import time
from importlib.metadata import version
from pathlib import Path
from typing import Any

import httpx
import pytest
import yaml
import zenoh

from bench.cli import kill_group
from detector import settings as settings_mod
from detector.access import Credentials
from detector.transport import explicit_config
from server.cli import build_parser
from server.testing import free_port

ROOT = Path(__file__).resolve().parent.parent
COMPOSE = ROOT / "compose.yaml"
DOCKERFILE = ROOT / "Dockerfile"
SERVICES = ("sim", "detector", "dashboard")  # started in dependency order below
START_ORDER = ("detector", "sim", "dashboard")
TOKEN = "compose-test-token-0123"  # what a user would put in NULLGUARD_TOKEN
SHELL_ENV = {"NULLGUARD_TOKEN": TOKEN, "NULLGUARD_CREDENTIALS": "./credentials"}

_VAR = re.compile(r"\$\$|\$\{([A-Za-z_][A-Za-z0-9_]*)(?:(:?[-?])([^}]*))?\}|\$([A-Za-z_]\w*)")


def interpolate(value: Any, env: dict[str, str]) -> Any:
    """Compose's variable interpolation: $V, ${V}, ${V:-d}, ${V-d}, ${V:?e}, ${V?e}, $$."""
    if isinstance(value, dict):
        return {k: interpolate(v, env) for k, v in value.items()}
    if isinstance(value, list):
        return [interpolate(v, env) for v in value]
    if not isinstance(value, str):
        return value

    def sub(m: re.Match) -> str:
        if m.group(0) == "$$":
            return "$"
        name = m.group(1) or m.group(4)
        op, arg = m.group(2), m.group(3) or ""
        val = env.get(name)
        unset_or_empty = val is None or (op is not None and op.startswith(":") and val == "")
        if op in (":-", "-"):
            return arg if unset_or_empty else val  # type: ignore[return-value]
        if op in (":?", "?"):
            if unset_or_empty:
                raise ValueError(f"compose: required variable {name} is missing: {arg}")
            return val  # type: ignore[return-value]
        return val or ""

    return _VAR.sub(sub, value)


def load_compose(env: dict[str, str] | None = None) -> dict[str, Any]:
    return interpolate(yaml.safe_load(COMPOSE.read_text()), SHELL_ENV if env is None else env)


def service_env(svc: dict[str, Any]) -> dict[str, str]:
    env = svc.get("environment") or {}
    if isinstance(env, list):
        env = dict(item.split("=", 1) for item in env)
    return {k: "" if v is None else str(v).lower() if isinstance(v, bool) else str(v)
            for k, v in env.items()}


def entrypoint() -> list[str]:
    """The Dockerfile's ENTRYPOINT (exec form)."""
    lines = [ln for ln in DOCKERFILE.read_text().splitlines() if ln.startswith("ENTRYPOINT")]
    assert len(lines) == 1, "Dockerfile needs exactly one ENTRYPOINT"
    return json.loads(lines[0].split(None, 1)[1])


# --- static checks ---------------------------------------------------------------------------


def test_compose_parses_and_pins_the_zenoh_release():
    doc = load_compose()
    assert set(doc["services"]) == {"router", *SERVICES}
    router = doc["services"]["router"]
    assert router["image"] == f"eclipse/zenoh:{version('eclipse-zenoh')}"
    assert "ports" not in router, "the router is reachable on the compose network only"
    with pytest.raises(ValueError, match="NULLGUARD_TOKEN"):
        load_compose({"NULLGUARD_CREDENTIALS": "c"})  # no token: no dashboard
    with pytest.raises(ValueError, match="NULLGUARD_CREDENTIALS"):
        load_compose({"NULLGUARD_TOKEN": TOKEN})  # no credentials: nothing starts
    for name in ("router", *SERVICES):
        assert doc["services"][name]["volumes"] == ["./credentials:/credentials:ro"]
    assert router["command"][:2] == ["--config", "/credentials/router.json5"]


def test_dockerfile_is_slim_non_root_with_healthcheck():
    text = DOCKERFILE.read_text()
    assert re.search(r"^ARG PYTHON_IMAGE=python:3\.11-slim", text, re.M)
    assert re.search(r"^HEALTHCHECK ", text, re.M)
    users = re.findall(r"^USER (\S+)", text, re.M)
    assert users and users[-1] not in ("root", "0")
    assert entrypoint() == ["nullguard"]
    ignored = (ROOT / ".dockerignore").read_text().split()
    assert ".git" in ignored and ".venv" in ignored


@pytest.mark.parametrize("name", SERVICES)
def test_service_command_and_environment_are_accepted_by_the_cli(name, monkeypatch):
    svc = load_compose()["services"][name]
    env = service_env(svc)
    assert env["NULLGUARD_ZENOH_MODE"] == "client"
    assert env["NULLGUARD_ZENOH_CONNECT"] == "tls/router:7447"
    assert env["NULLGUARD_CREDENTIALS"] == "/credentials"
    argv = svc["command"]
    assert isinstance(argv, list) and all(isinstance(a, str) for a in argv)
    args = build_parser().parse_args(argv)  # argparse exits (SystemExit) on anything unknown
    assert callable(getattr(args, "func", None)), f"{name}: {argv} selects no command"
    fields = set(args._settings_cls.model_fields)  # the settings of this service's command
    for key in env:
        assert key.startswith("NULLGUARD_"), key
        assert key[len("NULLGUARD_"):].lower() in fields, f"{name}: {key} is not its setting"
    for key in [k for k in os.environ if k.startswith("NULLGUARD_")]:
        monkeypatch.delenv(key)
    for key, value in env.items():
        monkeypatch.setenv(key, value)
    s = settings_mod.from_args(args)  # ConfigError on an invalid value
    assert s.zenoh_mode == "client"
    assert s.connect_endpoints(name) == ["tls/router:7447"]
    assert s.listen_endpoints(name) == []
    if name == "dashboard":
        assert s.host == "0.0.0.0" and s.token == TOKEN
        ports = svc["ports"]
        assert all(p.startswith("127.0.0.1:") for p in ports), ports
        published = {int(p.rsplit(":", 1)[1]) for p in ports}
        assert published == {s.port, s.viser_port}


# --- end to end against a loopback router -----------------------------------------------------


def _wait(pred, timeout: float, procs: dict[str, subprocess.Popen], what: str, logs: Path):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for name, p in procs.items():
            if p.poll() is not None:
                log = (logs / f"{name}.log").read_text()[-3000:]
                pytest.fail(f"{name} exited with {p.returncode} while waiting for {what}:\n{log}")
        value = pred()
        if value:
            return value
        time.sleep(0.1)
    tails = "\n".join(f"--- {n}\n{(logs / f'{n}.log').read_text()[-1500:]}" for n in procs)
    pytest.fail(f"timed out after {timeout:.0f} s waiting for {what}\n{tails}")


@pytest.fixture
def credentials(tmp_path_factory):
    """What the README says to run before `docker compose up` (router.json5 with this
    directory's own paths: the test's router is not in a container)."""
    out = tmp_path_factory.mktemp("credentials")
    subprocess.run([sys.executable, "-m", "server.cli", "certs", str(out), "--hosts",
                    "router"], check=True, capture_output=True, cwd=ROOT)
    return out


@pytest.fixture
def router(credentials):
    """A zenoh-python router with the router.json5 of `nullguard certs` (TLS listener,
    mutual TLS, the shipped access policy); only its listen address is rewritten."""
    port = free_port()
    conf = zenoh.Config.from_file(str(credentials / "router.json5"))
    conf.insert_json5("listen/endpoints", json.dumps([f"tls/127.0.0.1:{port}"]))
    session = zenoh.open(conf)
    try:
        yield session, f"tls/127.0.0.1:{port}"
    finally:
        session.close()


def test_compose_services_run_against_a_router_and_alerts_flow(router, credentials, tmp_path):
    session, endpoint = router
    doc = load_compose()
    # COMPOSE_TEST_BIN: another install's bin/ (e.g. a non-editable wheel install laid out
    # like the image) to run the entrypoint from; default: this interpreter's venv
    exe = Path(os.environ.get("COMPOSE_TEST_BIN") or Path(sys.executable).parent) / entrypoint()[0]
    assert exe.is_file(), f"{exe}: the console script of the installed package"
    http_port, viser_port = free_port(), free_port()
    base_env = {k: v for k, v in os.environ.items() if not k.startswith("NULLGUARD_")}
    prefix = service_env(doc["services"]["sim"])["NULLGUARD_PREFIX"]
    robot_id = service_env(doc["services"]["sim"])["NULLGUARD_ROBOT_ID"]

    alerts = session.declare_subscriber(f"{prefix}/robot/*/alert",
                                        zenoh.handlers.FifoChannel(1024))
    index = session.declare_subscriber(f"{prefix}/robot/*/index", zenoh.handlers.RingChannel(64))
    injected: list[float] = []  # truth stamps at which our 100 N push is applied
    busy = [time.monotonic()]  # when the sim last applied any collision (ours or the scenario's)

    def on_truth(sample: zenoh.Sample) -> None:  # no Zenoh calls in here
        msg = json.loads(sample.payload.to_bytes())
        c = msg.get("collision")
        if c:
            busy[0] = time.monotonic()
            if abs(c["force_world"][1] - 100.0) < 1e-6:
                injected.append(msg["stamp"])

    truth = session.declare_subscriber(f"{prefix}/robot/*/truth", on_truth)
    procs: dict[str, subprocess.Popen] = {}
    try:
        for name in START_ORDER:
            svc = doc["services"][name]
            env = service_env(svc)
            # the only rewrites: router address, loopback bind, free ports
            env["NULLGUARD_ZENOH_CONNECT"] = env["NULLGUARD_ZENOH_CONNECT"].replace(
                "tls/router:7447", endpoint)
            env["NULLGUARD_CREDENTIALS"] = str(credentials)  # the mount's source
            if name == "dashboard":
                assert env["NULLGUARD_HOST"] == "0.0.0.0"
                env.update(NULLGUARD_HOST="127.0.0.1", NULLGUARD_PORT=str(http_port),
                           NULLGUARD_VISER_PORT=str(viser_port))
            log = (tmp_path / f"{name}.log").open("wb")
            procs[name] = subprocess.Popen(
                [str(exe), *svc["command"]], env={**base_env, **env, "PYTHONUNBUFFERED": "1"},
                stdout=log, stderr=subprocess.STDOUT, cwd=tmp_path, start_new_session=True)

        def got_index():
            s = index.try_recv()
            return s is not None and json.loads(s.payload.to_bytes())

        first = _wait(got_index, 60, procs, "index samples through the router", tmp_path)
        assert len(first["N"]) == 7 and first["latency"]["e2e_s"] >= 0

        url = f"http://127.0.0.1:{http_port}"

        def dashboard_sees_robot():
            try:
                r = httpx.get(f"{url}/api/health", timeout=2)
                return r.status_code == 200 and robot_id in r.json()["robots"]
            except httpx.HTTPError:
                return False

        _wait(dashboard_sees_robot, 60, procs, "the dashboard to see the robot", tmp_path)
        page = httpx.get(f"{url}/", timeout=5)
        assert page.status_code == 200 and "<html" in page.text.lower()

        # a push on link 3 along world y (the direction the null space sees well on the iiwa)
        body = {"link": "lbr_iiwa_link_3", "direction": [0.0, 1.0, 0.0], "magnitude": 100.0,
                "duration": 0.3}
        cmd = f"{url}/api/robots/{robot_id}/cmd/inject"
        assert httpx.post(cmd, json=body, timeout=5).status_code == 401  # token enforced

        def quiet():
            # the paper scenario pushes link 3 itself (50 N, 6-8 s of every 12 s loop): a push
            # of ours while the detector is still active from one of those has no start edge
            # of its own, so push when neither the sim nor the detector's contact level (the
            # collision level may stay latched) has been busy for 1 s
            while (s := index.try_recv()) is not None:
                if json.loads(s.payload.to_bytes())["flags"]["contact"]:
                    busy[0] = time.monotonic()
            return time.monotonic() - busy[0] > 1.0

        def collision_alert():
            # the first contact or collision start at or after our push's first truth sample
            # (stamps: the sim's clock, as in truth); the level depends on where the arm is
            while (s := alerts.try_recv()) is not None:
                msg = json.loads(s.payload.to_bytes())
                if msg["level"] in ("contact", "collision") and msg["edge"] == "start" and injected \
                        and msg["stamp"] >= injected[0] - 0.01:
                    return msg
            return None

        # a scenario collision may still start between the quiet check and our push: then
        # the alert belongs to it, and the push is tried again (at most 3 times)
        for tries in range(1, 4):  # noqa: B007 (reported below)
            _wait(quiet, 30, procs, "a second without collisions or detections", tmp_path)
            injected.clear()
            while alerts.try_recv() is not None:
                pass
            r = httpx.post(cmd, json=body, timeout=5,
                           headers={"Authorization": f"Bearer {TOKEN}"})
            assert r.status_code == 200, r.text
            alert = _wait(collision_alert, 30, procs, "an alert of our push on the router",
                          tmp_path)
            assert alert["rule"] and alert["peak_score"] > 0
            # it is our push (100 N along y; the scenario's own are 50 N): the sim applied it
            # (truth), and the alert started while it was applied
            pushes = list(injected)
            if alert["stamp"] <= pushes[-1] + 0.05:
                break
        assert pushes[0] - 0.01 <= alert["stamp"] <= pushes[-1] + 0.05, (alert, pushes, tries)

        def dashboard_alerts():
            r = httpx.get(f"{url}/api/robots/{robot_id}/alerts", timeout=2)
            return r.status_code == 200 and [a for a in r.json() if a["stamp"] >= alert["stamp"]]

        assert _wait(dashboard_alerts, 10, procs, "the alert in the dashboard's REST API",
                     tmp_path)
        # a tool with the read-only identity, connected to the router, cannot push (once
        # our push is over: no new truth sample carries it for half a second)
        def push_over():
            n = len(injected)
            time.sleep(0.5)
            return n == len(injected)

        _wait(push_over, 20, procs, "the end of the push", tmp_path)
        injected.clear()
        reader = zenoh.open(explicit_config(connect=[endpoint], mode="client",
                                            credentials=Credentials(credentials, "reader")))
        try:
            reader.put(f"{prefix}/robot/{robot_id}/cmd/sim/inject", json.dumps(
                {"link": "lbr_iiwa_link_3", "point": [0, 0, 0], "force": [0, 100.0, 0],
                 "duration": 0.3}))
            time.sleep(2.0)
        finally:
            reader.close()
        assert not injected, "the router let a reader's command through"
        for name, p in procs.items():
            assert p.poll() is None, f"{name} exited"
    finally:
        for p in reversed(list(procs.values())):
            kill_group(p, 10.0)
        for sub in (alerts, index, truth):
            sub.undeclare()
    for name, p in procs.items():  # clean exit on SIGTERM, as `docker stop` sends it
        assert p.returncode == 0, (
            f"{name} exit code {p.returncode}:\n{(tmp_path / f'{name}.log').read_text()[-2000:]}")


def test_services_exit_non_zero_while_the_router_is_unreachable(credentials, tmp_path):
    """compose's `restart: on-failure` relies on it: a client that starts before the router
    listens exits with an error (rather than hanging), and Docker starts it again. The sim
    opens its session exactly as the detector does (`transport.open_session`), so the
    detector and the dashboard (whose session opens in the app's lifespan) cover the cases."""
    doc = load_compose()
    exe = Path(os.environ.get("COMPOSE_TEST_BIN") or Path(sys.executable).parent) / entrypoint()[0]
    base_env = {k: v for k, v in os.environ.items() if not k.startswith("NULLGUARD_")}
    dead = f"tls/127.0.0.1:{free_port()}"  # nothing listens there
    procs = {}
    for name in ("detector", "dashboard"):
        svc = doc["services"][name]
        env = {**service_env(svc), "NULLGUARD_ZENOH_CONNECT": dead,
               "NULLGUARD_CREDENTIALS": str(credentials)}
        if name == "dashboard":
            env.update(NULLGUARD_HOST="127.0.0.1", NULLGUARD_PORT=str(free_port()),
                       NULLGUARD_VISER_PORT=str(free_port()))
        procs[name] = subprocess.Popen([str(exe), *svc["command"]], env={**base_env, **env},
                                       stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                       cwd=tmp_path, start_new_session=True)
    try:
        for name, p in procs.items():
            out, _ = p.communicate(timeout=60)
            assert p.returncode not in (0, None), (name, out[-2000:])
    finally:
        for p in procs.values():
            kill_group(p, 10.0)
