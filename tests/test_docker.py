"""The image and the compose demo, built and run in real containers.

Runs where a Docker engine can be had: in CI (`CI=true`; as root it installs and starts one)
or with `NULLGUARD_DOCKER_TEST=1`, and is skipped elsewhere. `scripts/docker-test.sh prepare`
brings up the engine and Docker Compose v2, the local base image (built once with
debootstrap, cached) and builds the nullguard image and the test-only router image once.

- The image: `version`, `sim list`, uid 10001; every compiled module's shared libraries
  resolve (`ldd`) and it imports.
- Compose: one `up` of compose.yaml plus tests/docker/compose.test.yaml, whose only change is
  the router's image: `nullguard-test-router`, zenoh-python as a router with compose.yaml's
  zenohd flags (eclipse/zenoh cannot be pulled here and stays unverified). Through Docker's
  network (DNS name `router`) and the published ports: index samples flow (time from `up`
  measured), the dashboard lists the robot, the control endpoint refuses a request without
  the token, a push injected with it raises an alert that
  `docker compose exec detector nullguard listen` prints; the HEALTHCHECKs turn healthy;
  the stack runs with `nullguard certs` credentials (mutual TLS, the access policy) and a
  container without them cannot change the detector's thresholds;
  a detector started while the router is down is restarted by Docker and then connects;
  `stop` exits every service with 0 and `down` leaves no container or network behind.
Figures (build time, size, up → first index) go to artifacts/docker.json.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from server.testing import free_port

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "scripts" / "docker-test.sh"
FILES = ("-f", str(ROOT / "compose.yaml"), "-f", str(ROOT / "tests/docker/compose.test.yaml"))
TOKEN = "docker-test-token-0123"
ROBOT = "arm0"
SCENARIO_S = 12.0  # duration of the `paper` scenario (sim/scenarios/paper.toml)

if os.environ.get("CI") != "true" and os.environ.get("NULLGUARD_DOCKER_TEST") != "1":
    pytest.skip("Docker test: runs in CI (CI=true) or with NULLGUARD_DOCKER_TEST=1 (it may "
                "install and start a Docker engine as root)", allow_module_level=True)

pytestmark = pytest.mark.timeout(1800)  # the first test builds (minutes on a fresh machine)


def run(*args: str, timeout: float = 120, check: bool = True,
        env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    proc = subprocess.run(args, capture_output=True, text=True, timeout=timeout, env=env,
                          cwd=ROOT, stdin=subprocess.DEVNULL)
    if check and proc.returncode != 0:
        pytest.fail(f"{' '.join(args)} exited {proc.returncode}:\n{proc.stdout[-3000:]}\n"
                    f"{proc.stderr[-3000:]}")
    return proc


def wait_for(pred: Callable[[], Any], timeout: float, what: str | Callable[[], str],
             period: float = 0.5) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if value := pred():
            return value
        time.sleep(period)
    text = what if isinstance(what, str) else what()
    pytest.fail(f"timed out after {timeout:.0f} s waiting for {text}")


@pytest.fixture(scope="module")
def images() -> Iterator[dict[str, Any]]:
    t0 = time.monotonic()
    proc = run("bash", str(SCRIPT), "prepare", timeout=1500)
    prepare_s = time.monotonic() - t0
    # (or scripts/test.sh started it for this run, beside the offline tests: stopped here
    # too, so that the tests after these run without it, as they did)
    started_engine = "starting dockerd" in proc.stderr or bool(
        os.environ.get("NULLGUARD_DOCKER_ENGINE_STARTED"))
    # what an earlier run that was cut short left (a restart policy brings containers back
    # with the engine)
    for ls, rm in ((("ps", "-a"), ("rm", "-f")), (("network", "ls"), ("network", "rm"))):
        rows = run("docker", *ls, "--format",
                   '{{.ID}} {{.Label "com.docker.compose.project"}}').stdout.splitlines()
        if stale := [r.split()[0] for r in rows if " nullguard-test-" in r]:
            run("docker", *rm, *stale)
    image, router = proc.stdout.split()
    built = re.search(r"built \S+ in (\d+) s: (\d+) bytes", proc.stderr)
    figures = {"prepare_s": round(prepare_s, 1), "build_s": built and int(built[1]),
               "image_bytes": built and int(built[2]), "load_1min": os.getloadavg()[0]}
    try:
        yield {"image": image, "router": router, "figures": figures}
    finally:
        out = ROOT / "artifacts"
        out.mkdir(exist_ok=True)
        (out / "docker.json").write_text(json.dumps(figures, indent=2) + "\n")
        if started_engine:  # leave an engine that was running before as it was
            run("bash", str(SCRIPT), "stop-engine", timeout=60, check=False)


def docker_run(image: str, *args: str, entrypoint: str | None = None,
               timeout: float = 120) -> str:
    ep = ("--entrypoint", entrypoint) if entrypoint else ()
    return run("docker", "run", "--rm", "--network", "none", *ep, image, *args,
               timeout=timeout).stdout


def test_image_runs_the_cli_as_uid_10001(images):
    image = images["image"]
    assert docker_run(image, "version").strip() == image.split(":", 1)[1]
    listing = docker_run(image, "sim", "list")
    assert "paper" in listing and "free_motion" in listing
    assert docker_run(image, "-u", entrypoint="id").strip() == "10001"
    assert docker_run(image, "-c", "echo $HOME", entrypoint="sh").strip() == "/home/nullguard"


# Inside the image: ldd on every compiled Python module (the whole chain the loader follows:
# cmeel's Pinocchio libraries, auditwheel's *.libs), then import each. Import failures are
# accepted only when they are not about a shared library (a Tk backend without tkinter, a
# plugin that pybullet loads itself, cffi's optional backend, a Cython module of scipy that
# only its package imports).
LIBRARY_CHECK = textwrap.dedent("""
    import importlib, json, pathlib, subprocess, sys
    roots = [pathlib.Path(p) for p in sys.path if p.endswith("site-packages")]
    modules = {}
    for root in roots:
        for path in root.rglob("*.so"):
            rel = path.relative_to(root)
            if rel.parts[0] == "cmeel.prefix" and root == roots[0]:
                continue  # the nested site-packages is the second root
            if ".cpython-" in path.name or ".abi3." in path.name:
                modules[".".join((*rel.parts[:-1], path.name.split(".")[0]))] = path
    missing, failed = {}, {}
    for name, path in sorted(modules.items()):
        out = subprocess.run(["ldd", str(path)], capture_output=True, text=True).stdout
        if gone := [ln.split()[0] for ln in out.splitlines() if "not found" in ln]:
            missing[name] = gone
        try:
            importlib.import_module(name)
        except Exception as exc:
            failed[name] = f"{type(exc).__name__}: {exc}"
    print(json.dumps({"modules": len(modules), "missing": missing, "failed": failed}))
""")


def test_every_compiled_module_finds_its_shared_libraries(images):
    out = docker_run(images["image"], "-c", LIBRARY_CHECK, entrypoint="python", timeout=300)
    report = json.loads(out.strip().splitlines()[-1])
    assert report["modules"] > 100, report  # numpy, scipy, pinocchio, pybullet, zenoh, ...
    assert report["missing"] == {}, report["missing"]
    loader = re.compile(r"cannot open shared object|undefined symbol|ELF|version `\S+' not found")
    about_libraries = {k: v for k, v in report["failed"].items() if loader.search(v)}
    assert about_libraries == {}, about_libraries
    assert len(report["failed"]) <= 6, report["failed"]


# --- compose ------------------------------------------------------------------------------


class Stack:
    """`docker compose` on one project: compose.yaml + the test override, free host ports."""

    def __init__(self, credentials: Path) -> None:
        self.project = f"nullguard-test-{os.getpid()}"
        self.http_port, self.viser_port = free_port(), free_port()
        self.env = {k: v for k, v in os.environ.items() if not k.startswith("NULLGUARD_")}
        self.env.update(NULLGUARD_TOKEN=TOKEN, NULLGUARD_DASHBOARD_PORT=str(self.http_port),
                        NULLGUARD_CREDENTIALS=str(credentials),
                        NULLGUARD_VISER_PORT=str(self.viser_port),
                        # the scenario plays once, then the arm holds: an alert after its
                        # end comes from the test's push
                        NULLGUARD_LOOP="false")
        self.url = f"http://127.0.0.1:{self.http_port}"

    def __call__(self, *args: str, timeout: float = 120, check: bool = True):
        return run("docker", "compose", "-p", self.project, *FILES, *args, timeout=timeout,
                   check=check, env=self.env)

    def popen(self, *args: str) -> subprocess.Popen[str]:
        return subprocess.Popen(["docker", "compose", "-p", self.project, *FILES, *args],
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                env=self.env, cwd=ROOT, stdin=subprocess.DEVNULL)

    def container(self, service: str) -> dict[str, Any]:
        cid = self("ps", "-aq", service).stdout.split()
        assert cid, f"no container for {service}"
        return json.loads(run("docker", "inspect", cid[0]).stdout)[0]

    def logs(self) -> str:
        return self("logs", "--no-color", "--tail", "40", check=False, timeout=60).stdout


def listen(stack: Stack, service: str, *args: str, seconds: float) -> tuple[
        subprocess.Popen[str], list[str]]:
    """`docker compose exec <service> nullguard listen ...` for `seconds`; its lines, as
    they come, in the returned list."""
    lines: list[str] = []
    proc = stack.popen("exec", "-T", service, "nullguard", "listen", *args,
                       "--duration", str(seconds))

    def pump() -> None:
        assert proc.stdout is not None
        lines.extend(line.rstrip() for line in proc.stdout)

    threading.Thread(target=pump, daemon=True).start()
    return proc, lines


def robot_status(stack: Stack) -> dict[str, Any] | None:
    """The dashboard's /api/robots/<id>/status through the published port (None: not yet)."""
    try:
        r = httpx.get(f"{stack.url}/api/robots/{ROBOT}/status", timeout=2)
    except httpx.HTTPError:
        return None
    return r.json() if r.status_code == 200 else None


@pytest.fixture(scope="module")
def credentials(tmp_path_factory) -> Path:
    """What compose.yaml says to run before `up`: `nullguard certs` with the router's mount
    point, owned by the image's user (uid 10001) so that the services can read their keys."""
    out = tmp_path_factory.mktemp("docker-credentials") / "credentials"
    run(sys.executable, "-m", "server.cli", "certs", str(out), "--hosts", "router",
        "--router-dir", "/credentials")
    for path in (out, *out.rglob("*")):
        if os.geteuid() == 0:
            os.chown(path, 10001, 10001)
        else:  # a user in the docker group: the container's user reads them as "other"
            path.chmod(0o755 if path.is_dir() else 0o644)
    return out


@pytest.fixture(scope="module")
def stack(images, credentials) -> Iterator[Stack]:
    s = Stack(credentials)
    try:
        yield s
    finally:
        s("down", "--volumes", "--remove-orphans", "-t", "10", check=False, timeout=180)


def test_compose_up_flows_alerts_and_health(images, stack):
    load = os.getloadavg()[0]
    t_up = time.monotonic()
    stack("up", "-d", "--no-build", timeout=180)
    # the first index sample that reached the dashboard (through the router, by Docker's DNS
    # name `router`), read on the published port
    wait_for(lambda: (st := robot_status(stack)) and st["stamp"], 120,
             f"an index sample in the dashboard\n{stack.logs()}", period=0.25)
    up_to_index = time.monotonic() - t_up
    images["figures"].update(up_to_first_index_s=round(up_to_index, 1), up_load_1min=load)
    # the target (60 s) holds for a machine that is not busy (at most one runnable task per
    # core when `up` starts); past that the figure is recorded with its load, not judged
    # (CI measured 101 s at load 3.8 on 2 cores, with other work beside it)
    if load <= (os.cpu_count() or 1):
        assert up_to_index <= 60, f"first index {up_to_index:.0f} s after up (load {load:.1f})"

    health = httpx.get(f"{stack.url}/api/health", timeout=5).json()
    assert health["ok"] and ROBOT in health["robots"], health
    page = httpx.get(f"{stack.url}/", timeout=5)
    assert page.status_code == 200 and "<html" in page.text.lower()
    config = httpx.get(f"{stack.url}/api/config", timeout=5).json()
    assert config["viser_port"] == stack.viser_port

    body = {"link": "lbr_iiwa_link_3", "direction": [0.0, 1.0, 0.0], "magnitude": 100.0,
            "duration": 0.3}
    cmd = f"{stack.url}/api/robots/{ROBOT}/cmd/inject"
    assert httpx.post(cmd, json=body, timeout=5).status_code == 401  # token enforced

    # Wait for the end of the scenario and its own three collisions (the sim starts once
    # the detector is up, so the detector's sample count is a lower bound of its steps):
    # an alert after that comes from the test's push.
    def scenario_over() -> float | None:
        st = robot_status(stack)
        return st and (st["detector"] or {}).get("samples", 0) > (SCENARIO_S + 1) * 1000 \
            and st["stamp"]

    after = wait_for(scenario_over, 120, "the end of the scenario")
    # `listen --status` prints the detector's status every second: once one is printed, the
    # listener's subscriptions are in place
    proc, lines = listen(stack, "detector", "--status", seconds=120)
    # the level depends on where the arm is (at rest after the scenario: `contact`)
    pattern = re.compile(rf"^{ROBOT} ALERT (?:contact|collision) start stamp=(\S+)")
    try:
        wait_for(lambda: any(" status " in ln for ln in lines), 90,
                 f"`listen --status` in the detector's container\n{lines}")

        def our_alert() -> re.Match[str] | None:
            return next((m for ln in lines if (m := pattern.match(ln)) and float(m[1]) > after),
                        None)

        r = httpx.post(cmd, json=body, timeout=5, headers={"Authorization": f"Bearer {TOKEN}"})
        assert r.status_code == 200, r.text
        alert = wait_for(our_alert, 20, "the alert printed by `listen`", 0.2)
        assert float(alert[1]) > after
    finally:
        proc.kill()
        proc.wait(10)

    def dashboard_alert() -> bool:
        r = httpx.get(f"{stack.url}/api/robots/{ROBOT}/alerts", timeout=2)
        return r.status_code == 200 and any(
            a["edge"] == "start" and a["stamp"] > after for a in r.json())

    wait_for(dashboard_alert, 10, "the alert in the dashboard's REST API")

    def health() -> dict[str, str]:
        return {s: stack.container(s)["State"].get("Health", {}).get("Status", "none")
                for s in ("sim", "detector", "dashboard")}

    # the image's HEALTHCHECK (sim, detector; every 30 s) and compose's (dashboard)
    wait_for(lambda: set(health().values()) == {"healthy"},
             max(5.0, t_up + 180 - time.monotonic()), lambda: f"healthy services: {health()}",
             2)
    for s in ("router", "sim", "detector", "dashboard"):
        assert stack.container(s)["State"]["Running"], s


# A container on the compose network with no credentials, over plain TCP and over TLS to the
# router, tries to switch detection off (the attack of issue 13). Whatever the session does,
# the detector's thresholds as the dashboard shows them stay the same.
NO_CREDENTIALS = textwrap.dedent("""
    import json, zenoh
    out = {}
    for ep in ("tcp/router:7447", "tls/router:7447"):
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", json.dumps([ep]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        try:
            session = zenoh.open(conf)
        except Exception as exc:
            out[ep] = "refused: " + type(exc).__name__
            continue
        for _ in range(20):
            session.put("nullguard/robot/arm0/cmd/detector/thresholds", json.dumps({"score": 1e6}))
        session.close()
        out[ep] = "opened"
    print(json.dumps(out))
""")


def test_a_container_without_credentials_cannot_change_the_detector(images, stack):
    before = wait_for(lambda: (st := robot_status(stack)) and st.get("threshold"), 60,
                      "the thresholds in force")
    out = run("docker", "run", "--rm", "--network", f"{stack.project}_default",
              "--entrypoint", "python", images["image"], "-c", NO_CREDENTIALS,
              timeout=120).stdout
    attempts = json.loads(out.strip().splitlines()[-1])
    assert set(attempts) == {"tcp/router:7447", "tls/router:7447"}, attempts
    time.sleep(2.0)  # what a put that got through would need to show in the index
    after = robot_status(stack)
    assert after is not None and after["threshold"] == before, (attempts, before, after)
    assert after["threshold"].get("score") != 1e6


def test_a_detector_started_before_the_router_is_restarted_and_connects(stack):
    stack("stop", "-t", "10", "detector", "router", timeout=120)
    stopped_at = time.time()
    stack("up", "-d", "--no-build", "--no-deps", "detector", timeout=120)

    def restarts() -> int:
        return stack.container("detector")["RestartCount"]

    wait_for(lambda: restarts() >= 1, 90, "Docker to restart the detector (no router)")
    stack("start", "router", timeout=120)

    # the new detector's status (its own stamp), seen by the dashboard through the new
    # router: the restarted detector connected and gets the sim's samples again
    def connected() -> bool:
        st = robot_status(stack)
        det = (st or {}).get("detector") or {}
        return det.get("stamp", 0) > stopped_at and det.get("samples", 0) > 0

    wait_for(connected, 120, f"the restarted detector's status\n{stack.logs()}", 1)
    assert restarts() >= 1


def test_stop_exits_cleanly_and_down_leaves_nothing(stack):
    stack("stop", "-t", "20", timeout=180)
    for s in ("sim", "detector", "dashboard"):
        state = stack.container(s)["State"]
        assert state["ExitCode"] == 0, (s, state, stack.logs())
    stack("down", "--volumes", "--remove-orphans", "-t", "10", timeout=180)
    label = f"label=com.docker.compose.project={stack.project}"
    assert run("docker", "ps", "-aq", "--filter", label).stdout.split() == []
    assert run("docker", "network", "ls", "-q", "--filter", label).stdout.split() == []
