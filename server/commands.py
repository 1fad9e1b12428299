"""`nullguard serve` (the dashboard alone) and `nullguard demo` (sim + detector + dashboard).

`demo` runs the three services as separate processes on the embedded default (Zenoh peers on
loopback, no router) and prints one URL. It supervises them:

- its ports are checked before anything starts: a taken dashboard port is an error that names
  the holder; taken Zenoh ports (7451-7453, another demo's or a stale service's) or 3D-view
  port are replaced by free ones, which it says, so two demos (`--port 8000`, `--port 8010`)
  run side by side on separate buses;
- on Ctrl-C / SIGTERM it stops the children in reverse order (SIGTERM, then SIGKILL after a
  grace period); however else it ends (crash, `kill -9`, OOM kill) the children stop by
  themselves (`detector.supervision`: parent-death signal, lifeline pipe);
- a service that fails while the demo runs (exits with a status other than 0: a crash, a
  `kill -9`) is started again (a detector: the dashboard shows the robot NOT MONITORED
  until the new one holds it), at most RESTARTS_MAX times in RESTART_WINDOW_S; once more,
  or a service that ends with status 0 (stopped on purpose), and the demo stops, status 1.

Settings reach the children through `NULLGUARD_*` environment variables, so a token never
shows up in `ps`.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from detector.errors import ConfigError

log = logging.getLogger(__name__)

STOP_GRACE_S = 5.0
START_TIMEOUT_S = 120.0  # until the dashboard answers (a loaded machine can take a minute)
WAIT_DETECTOR_S = 60.0  # the demo's sim waits this long for its detector, then starts anyway
RESTARTS_MAX = 3  # a service that exits is started again at most this often ...
RESTART_WINDOW_S = 60.0  # ... within this long [s]; once more and the demo stops


def register(subparsers: Any) -> None:
    from detector.settings import DashboardSettings, DemoSettings, add_command

    for name, func, help_, settings in (
            ("serve", _serve, "live dashboard against an existing Zenoh network",
             DashboardSettings),
            ("demo", _demo, "simulator + detector + dashboard, one URL", DemoSettings)):
        p = add_command(subparsers, name, func, help_, __doc__, settings,
                        formatter_class=argparse.RawTextHelpFormatter)
        p.add_argument("--no-3d", action="store_true", help="do not start the Viser 3D view")


def dashboard_url(host: str, port: int) -> str:
    shown = "127.0.0.1" if host in ("0.0.0.0", "::") else host
    return f"http://{shown}:{port}/"


def _say_a_token_flag(args: argparse.Namespace) -> None:
    """A token given as --token is in the process's command line, which every user of the
    machine can read (`ps`); the environment is not."""
    if getattr(args, "token", None):
        log.warning("the dashboard token given as --token can be read by every user of this "
                    "machine (ps, /proc/<pid>/cmdline): give it as NULLGUARD_TOKEN")


def _serve(args: argparse.Namespace) -> int:
    import uvicorn

    from detector import transport
    from detector.settings import from_args
    from detector.supervision import exit_now, watch_parent

    from .app import DashboardOptions, create_app

    watch_parent()  # stop as on SIGTERM when a supervisor (`nullguard demo`) ends
    settings = from_args(args)
    _say_a_token_flag(args)
    options = DashboardOptions(
        open_session=lambda: transport.open_session(settings, "dashboard"),
        prefix=settings.prefix, host=settings.host, token=settings.token,
        identity=settings.identity_for("dashboard") if settings.credentials else None,
        viser_port=None if args.no_3d else settings.viser_port,
        full_rate_robots=settings.full_rate_robots,
        full_rate_views=settings.full_rate_views, scene_hz=settings.scene_hz,
        scene_faces=settings.scene_faces)
    app = create_app(options)
    log.info("dashboard on %s", dashboard_url(settings.host, settings.port))
    # uvicorn shuts down gracefully on SIGINT/SIGTERM, then re-raises the signal with the
    # previous handler: make that one a no-op so a requested stop exits with status 0
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: None)
    uvicorn.run(app, host=settings.host, port=settings.port, log_level="warning",
                timeout_graceful_shutdown=3)
    # stopped: session closed, logged. The interpreter's teardown of the 3D stack's objects
    # alone took 2-10 s on a loaded machine (gdb: the GC in finalize_modules), past the
    # demo's and `docker stop`'s grace, which then SIGKILLed a dashboard that had stopped
    exit_now(0)


@dataclass(frozen=True)
class DemoPorts:
    """The ports one demo uses, all checked free before anything starts."""

    http: int
    viser: int | None  # None: no 3D view
    zenoh: dict[str, int] | None  # loopback listen port per service; None: client mode

    def all(self) -> list[int]:
        return [self.http, *([self.viser] if self.viser else []), *(self.zenoh or {}).values()]


def plan_ports(settings: Any, with_3d: bool) -> tuple[DemoPorts, list[str]]:
    """The demo's ports and the notes to show about them.

    The dashboard's HTTP port is the user's: when it is taken, ConfigError names the holder
    (and how to stop it when that is a nullguard process). The 3D view's port and, in peer
    mode, the three Zenoh ports (`SERVICE_PORTS`) move to free ports when taken, unless the
    3D port was given explicitly. Moved Zenoh ports make the demo a bus of its own.
    """
    from detector.settings import SERVICE_PORTS, endpoint

    from .ports import describe_holder, free_ports, port_free

    def choose(flag: str, holder: str) -> str:  # "or" after a way to stop the holder
        return f"; {'or ' if ': stop' in holder else ''}choose another with {flag}"

    if not port_free(settings.port, settings.host):
        held = describe_holder(settings.port)
        raise ConfigError(f"the dashboard port {settings.port} is taken by {held}"
                          + choose("--port", held))
    spare = [p for p in free_ports(5) if p != settings.port]
    notes: list[str] = []
    viser = settings.viser_port if with_3d else None
    if viser is not None and not port_free(viser, settings.host):
        held = describe_holder(viser)
        taken = f"the 3D view's port {viser} is taken by {held}"
        if "viser_port" in settings.model_fields_set:
            raise ConfigError(taken + choose("--viser-port", held))
        viser = spare.pop()
        notes.append(f"{taken}; this demo's 3D view uses port {viser}")
    zenoh = None
    if settings.zenoh_mode == "peer":
        zenoh = dict(SERVICE_PORTS)
        busy = [p for p in zenoh.values() if not port_free(p)]
        if busy:
            notes += [f"Zenoh port {p} is taken by {describe_holder(p)}" for p in busy]
            zenoh = dict(zip(SERVICE_PORTS, spare, strict=False))
            # the demo's bus is always TLS (its own credentials or the given ones)
            where = ", ".join(f"{s} {endpoint(p, scheme='tls')}" for s, p in zenoh.items())
            notes.append(f"so this demo's services listen on free ports, a Zenoh bus of their "
                         f"own (prefix {settings.prefix!r}): {where}; tools join it with "
                         f"--zenoh-connect {endpoint(zenoh['dashboard'], scheme='tls')}")
    return DemoPorts(settings.port, viser, zenoh), notes


def _plan_and_say(settings: Any, no_3d: bool) -> DemoPorts:
    ports, notes = plan_ports(settings, with_3d=not no_3d)
    for note in notes:
        print(f"nullguard demo: {note}", file=sys.stderr, flush=True)
    return ports


def _base_env(settings: Any) -> dict[str, str]:
    """The children's environment: ours with the demo's settings (those given, and its
    detector config, whose default is the demo's own)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("NULLGUARD_DETECTOR_CONFIG")}
    env.update(settings.to_env({*settings.model_fields_set, "detector_config"}))
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


def _service_env(base: dict[str, str], settings: Any, ports: DemoPorts,
                 service: str) -> dict[str, str]:
    """One child's environment: the demo's settings plus this service's own endpoints."""
    from detector.settings import endpoint

    env = dict(base)
    scheme = "tls" if env.get("NULLGUARD_CREDENTIALS") else "tcp"
    if ports.zenoh is not None:  # peers: listen on its own port, connect to the others
        env["NULLGUARD_ZENOH_LISTEN"] = endpoint(ports.zenoh[service], scheme=scheme)
        env["NULLGUARD_ZENOH_CONNECT"] = ",".join(
            [endpoint(p, scheme=scheme) for s, p in ports.zenoh.items() if s != service]
            + (settings.zenoh_connect or []))
    if service == "dashboard":
        env["NULLGUARD_PORT"] = str(ports.http)
        if ports.viser is not None:
            env["NULLGUARD_VISER_PORT"] = str(ports.viser)
        # its copy of a URDF robot's description sits in a cache folder: its package://
        # meshes are found where the simulator finds them, beside the original
        from detector.resolve import PACKAGE_PATH_ENV

        roots = _urdf_folders(settings)
        if roots:
            env[PACKAGE_PATH_ENV] = os.pathsep.join(
                [*(p for p in env.get(PACKAGE_PATH_ENV, "").split(os.pathsep) if p), *roots])
    return env


def _urdf_folders(settings: Any) -> list[str]:
    """The folders around the demo robot's URDF (its --robot, or its scenario file's
    [robot] urdf) where the simulator looks for package:// meshes; none for a preset."""
    from detector.robots import PRESETS

    urdf = settings.robot if settings.robot and settings.robot not in PRESETS else None
    if urdf is None and settings.scenario and not str(settings.scenario).startswith("random:"):
        with contextlib.suppress(Exception):  # the sim reports a bad scenario itself
            from sim.scenario import load_scenario

            urdf = load_scenario(settings.scenario).robot.urdf
    if not urdf:
        return []
    from detector.resolve import urdf_folders

    return [str(d) for d in urdf_folders(Path(urdf).resolve())]


def _preflight(settings: Any) -> None:
    """The demo's robot and scenario built as its sim builds them, and its detector config
    on that robot: their errors at once, before any service starts (a scenario of another
    robot failed the sim a few seconds into the run, its reason among the services' logs)."""
    from detector import Detector
    from sim.serve import check_scenario

    Detector(check_scenario(settings), settings.detector_config)


def fresh_credentials(settings: Any) -> str:
    """A new credentials directory for one demo run (0700, keys 0600, no CA key kept: no
    one can add an identity to this run); its path only ever goes into the environment."""
    import tempfile
    from pathlib import Path

    from detector.access import Policy
    from detector.certs import issue

    directory = tempfile.mkdtemp(prefix="nullguard-demo-")
    issue(Path(directory), Policy.for_robots([settings.robot_id]), days=2)
    return directory


def _wait_started(url: str, ports: DemoPorts, children: list[tuple[str, subprocess.Popen]],
                  timeout_s: float) -> bool:
    """True once the dashboard answers `url` and each service of `children` listens on its
    Zenoh port; False as soon as a child exits (e.g. its port was taken meanwhile) or at the
    timeout."""
    from .ports import holder, port_free

    pids = {name: proc.pid for name, proc in children}

    def listening(service: str, port: int) -> bool:
        h = holder(port)
        return h.pid == pids[service] if h is not None else not port_free(port)

    deadline = time.monotonic() + timeout_s
    answered = False
    while time.monotonic() < deadline:
        if any(proc.poll() is not None for _, proc in children):
            return False
        if not answered:
            try:
                with urllib.request.urlopen(url, timeout=1.0) as resp:
                    answered = resp.status == 200
            except (urllib.error.URLError, OSError):
                pass
        if answered and all(listening(s, p) for s, p in (ports.zenoh or {}).items()
                            if s in pids):
            return True
        time.sleep(0.2)
    return False


def stop_children(children: list[tuple[str, subprocess.Popen]]) -> None:
    """Stop the children newest first, each after the one before it has exited: the
    dashboard before the detector, so that a clean stop does not report the robot NOT
    MONITORED on the bus (a `monitor_lost` event) as the detector's token goes. One still
    alive `STOP_GRACE_S` after its SIGTERM is killed."""
    for name, proc in reversed(children):
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=STOP_GRACE_S)
        except subprocess.TimeoutExpired:
            log.warning("%s did not stop within %.0f s: killing it", name, STOP_GRACE_S)
            proc.kill()
            proc.wait()


def _stderr_fd() -> int | None:
    """This process's stderr as a file descriptor (None: it has none, e.g. captured)."""
    try:
        return sys.stderr.fileno()
    except (AttributeError, OSError, ValueError):  # io.UnsupportedOperation is an OSError
        return None


class _Terminate(Exception):
    pass


def _demo(args: argparse.Namespace) -> int:
    from detector.settings import from_args
    from detector.supervision import RUN_DIR_ENV, Lifeline

    from .ports import port_free
    from .security import check_bind

    settings = from_args(args)
    _say_a_token_flag(args)
    check_bind(settings.host, settings.token)
    ports = _plan_and_say(settings, args.no_3d)  # before anything starts
    _preflight(settings)
    base = _base_env(settings)
    own_credentials = None
    if settings.credentials is None:  # the bus of this run: mutual TLS + the access policy
        own_credentials = base["NULLGUARD_CREDENTIALS"] = fresh_credentials(settings)
        print(f"nullguard demo: fresh Zenoh credentials for this run in {own_credentials} "
              "(removed at exit); tools join with --credentials DIR (reader: read only; "
              "--identity operator: may command)", file=sys.stderr, flush=True)
    cli = [sys.executable, "-m", "server.cli"]
    # the dashboard first, subscribed before the robot moves, and the sim waits for the
    # detector: the run's first collision is detected and in the dashboard's alerts (started
    # together, the sim's first second went by before either was there); stopped in
    # reverse, the sim first
    plan = [("dashboard", [*cli, "serve", *(["--no-3d"] if args.no_3d else [])]),
            ("detector", [*cli, "detect"]),
            ("sim", [*cli, "sim", "serve", "--wait-detector", f"{WAIT_DETECTOR_S:g}"])]

    stopping = False

    def on_stop(signum: int, _frame: Any) -> None:
        # the first Ctrl-C / SIGTERM stops the run; any later one (an impatient user,
        # `timeout`, a process manager) must not cut the shutdown short, nor kill the
        # process once it is done: the children, in sessions of their own, would be
        # orphaned, and a stop that was asked for exits with status 0. Two signals that
        # arrive together run in signal-number order (SIGINT first), so both are one handler
        nonlocal stopping
        if not stopping:
            stopping = True
            raise _Terminate(signum)

    for sig in (signal.SIGINT, signal.SIGTERM):  # kept to the end: this process ends after
        signal.signal(sig, on_stop)
    lifeline = Lifeline()  # the children end with this process, even on SIGKILL
    children: list[tuple[str, subprocess.Popen]] = []

    def start(name: str) -> subprocess.Popen:
        # own session: Ctrl-C reaches only us, and we stop the children in order
        env = _service_env(base, settings, ports, name)
        if own_credentials is not None:  # removed by the last of them if we die
            env[RUN_DIR_ENV] = own_credentials
        # their stdout is our stderr: the demo's stdout is its URL alone (PyBullet's C code
        # prints warnings to fd 1, e.g. about a link without <inertial>)
        return lifeline.popen(dict(plan)[name], env, start_new_session=True,
                              stdout=_stderr_fd())

    try:
        for attempt in range(2):
            url = dashboard_url(settings.host, ports.http)
            health = url + "api/health"
            for name, _argv in plan:
                children.append((name, start(name)))
                if name == "dashboard" and not _wait_started(health, ports, children,
                                                              START_TIMEOUT_S):
                    break  # (the dashboard first: it holds the run's first alerts)
            if len(children) == len(plan) and _wait_started(health, ports, children,
                                                            START_TIMEOUT_S):
                break
            dead = [f"{n} (exit {p.returncode})" for n, p in children if p.poll() is not None]
            stop_children(children)
            children.clear()
            lost = [p for p in ports.all() if not port_free(p)]
            if attempt == 0 and lost:  # taken by another process between check and bind
                print(f"nullguard demo: taken by another process while the services started: "
                      f"port {', '.join(map(str, lost))}; starting them again",
                      file=sys.stderr, flush=True)
                ports = _plan_and_say(settings, args.no_3d)
                continue
            print(f"nullguard demo: services failed to start: {', '.join(dead) or 'timeout'}",
                  file=sys.stderr)
            return 1
        print(url, flush=True)
        exits: dict[str, list[float]] = {}  # service → monotonic times it exited, recent
        while True:
            for i, (name, proc) in enumerate(children):
                if proc.poll() is None:
                    continue
                now = time.monotonic()
                recent = [t for t in exits.get(name, ()) if now - t < RESTART_WINDOW_S] + [now]
                exits[name] = recent
                if proc.returncode == 0 or len(recent) > RESTARTS_MAX:
                    # (status 0: it was stopped on purpose, e.g. `kill` of its process)
                    print(f"nullguard demo: {name} exited with {proc.returncode}"
                          + (f", {len(recent)} times in {RESTART_WINDOW_S:g} s"
                             if proc.returncode else "") + "; stopping",
                          file=sys.stderr, flush=True)
                    return 1
                # a supervisor's restart (compose's `restart: on-failure`): meanwhile the
                # dashboard shows what the bus says (a detector gone: NOT MONITORED)
                print(f"nullguard demo: {name} exited with {proc.returncode}; starting it "
                      f"again ({len(recent)} of {RESTARTS_MAX} restarts in "
                      f"{RESTART_WINDOW_S:g} s)", file=sys.stderr, flush=True)
                children[i] = (name, start(name))
            time.sleep(0.5)
    except _Terminate:
        return 0
    finally:
        stopping = True  # (a service that exited, or an error: no signal may cut this short)
        try:
            stop_children(children)
        finally:
            lifeline.close()
            if own_credentials is not None:
                import shutil

                shutil.rmtree(own_credentials, ignore_errors=True)
