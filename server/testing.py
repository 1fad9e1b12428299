"""Test and benchmark helpers: a dashboard in a thread, a synthetic robot on real Zenoh.

`SyntheticRobot` publishes hand-built telemetry that follows docs/contracts.md (state, index,
summary, alert) at a fixed rate and answers the robot's `info` query, so the dashboard can be
exercised without the simulator. Run it in its own process for load tests (a 1 kHz loop in
the dashboard's process would starve it of the GIL):

    python -m server.testing --connect tcp/127.0.0.1:7453 --seconds 10 --rate 1000
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import zenoh

from detector import wire
from detector.robots import PRESETS
from detector.summary import Summarizer
from detector.transport import explicit_config
from detector.wire import SCHEMA_VERSION, sha256_hex

from .ports import free_port  # also re-exported: the tests import it from here

IIWA_JOINTS = [f"lbr_iiwa_joint_{i}" for i in range(1, 8)]


def info_message(robot: str = "iiwa") -> dict[str, Any]:
    spec = PRESETS[robot]
    urdf = spec.urdf_path().read_text(encoding="utf-8")  # the description by content
    return {"schema_version": SCHEMA_VERSION, "robot": robot, "joint_names": IIWA_JOINTS,
            "lower": [-2.9] * 7, "upper": [2.9] * 7, "effort": [320.0] * 7,
            "urdf": urdf, "urdf_sha256": sha256_hex(urdf), "preset": robot,
            "ee_frame": spec.ee_frame, "locked_joints": []}


def state_message(seq: int, stamp: float) -> dict[str, Any]:
    return {"schema_version": SCHEMA_VERSION, "stamp": stamp, "seq": seq, "name": IIWA_JOINTS,
            "position": [0.4 * math.sin(0.5 * stamp + i) for i in range(7)],
            "velocity": [0.2 * math.cos(0.5 * stamp + i) for i in range(7)],
            "effort": [0.0] * 7}


def index_message(seq: int, stamp: float, spike: float = 0.0, score_threshold: float = 3.0,
                  collision: bool = False) -> dict[str, Any]:
    """A plausible index sample; `spike` [Nm] is added to N and the score of this one sample."""
    score = abs(math.sin(stamp)) + spike
    return {"schema_version": SCHEMA_VERSION, "stamp": stamp, "seq": seq,
            "tau_ext": [math.sin(stamp + i) for i in range(7)],
            "N": [0.1 * math.sin(3 * stamp + i) + spike for i in range(7)], "s": [score],
            "score": score,
            "threshold": {"score": score_threshold, "rows": [1.0] * 7, "residual": None},
            "flags": {"contact": True, "collision": collision,
                      "rule": "score" if collision else None, "cond": 12.5, "null_dim": 1},
            "latency": {"compute_s": 1e-4, "e2e_s": 3e-4}}


def alert_message(seq: int, stamp: float, edge: str = "start",
                  link: str | None = "lbr_iiwa_link_3") -> dict[str, Any]:
    return {"schema_version": SCHEMA_VERSION, "stamp": stamp, "seq": seq, "level": "collision",
            "edge": edge, "rule": "score", "peak_score": 5.0, "link": link}


class SyntheticRobot:
    """Publishes one robot's telemetry on an open session (the caller closes the session)."""

    def __init__(self, session: zenoh.Session, robot_id: str = "arm0",
                 prefix: str = "nullguard") -> None:
        self.base = f"{prefix}/robot/{robot_id}"
        self.session = session
        self.info = info_message()
        self._info_json = json.dumps(self.info)
        # BLOCK, not Zenoh's default DROP: a test that bursts samples must not lose any
        self.pubs = {t: session.declare_publisher(
            f"{self.base}/{t}", congestion_control=zenoh.CongestionControl.BLOCK)
            for t in ("state", "index", "summary", "alert", "truth_summary", "status")}
        self.summarizer = Summarizer()  # the summaries a detector would publish
        # a queryable's reply is the one Zenoh call allowed in its own callback
        self.queryable = session.declare_queryable(
            f"{self.base}/info",
            lambda query: query.reply(f"{self.base}/info", self._info_json))
        self.seq = 0

    def put(self, topic: str, msg: dict[str, Any]) -> None:
        self.pubs[topic].put(json.dumps(msg))

    def sample(self, stamp: float | None = None, spike: float = 0.0,
               collision: bool = False, index: bool = True) -> int:
        """Publish one state + index pair (and a summary when a bucket ends; `index` False:
        the state only, as under a hung detector); returns its seq."""
        self.seq += 1
        stamp = time.time() if stamp is None else stamp
        state = state_message(self.seq, stamp)
        self.put("state", state)
        if not index:
            return self.seq
        index = index_message(self.seq, stamp, spike, collision=collision)
        self.put("index", index)
        summary = self.summarizer.add(wire.convert(index, wire.Index), state["position"])
        if summary is not None:
            self.pubs["summary"].put(wire.encode(summary))
        return self.seq

    def alert(self, edge: str = "start", stamp: float | None = None) -> None:
        self.put("alert", alert_message(self.seq, time.time() if stamp is None else stamp, edge))

    def close(self) -> None:
        self.queryable.undeclare()
        for p in self.pubs.values():
            p.undeclare()


def run(connect: str, seconds: float, rate: float = 1000.0, alert_every: float = 0.0,
        robot_id: str = "arm0") -> dict[str, int]:
    """Publish at `rate` Hz for `seconds`, a collision start+end alert every `alert_every` s,
    each with a one-sample spike of 5 Nm in N. Paced with sleeps, not a busy loop."""
    session = zenoh.open(explicit_config(connect=[connect]))
    robot = SyntheticRobot(session, robot_id)
    alerts = 0
    try:
        time.sleep(0.5)  # let the link come up before counting samples
        t0 = time.monotonic()
        next_alert = t0 + alert_every if alert_every > 0 else math.inf
        k = 0
        while (now := time.monotonic()) - t0 < seconds:
            spike = 0.0
            if now >= next_alert:
                next_alert += alert_every
                spike = 5.0
            robot.sample(spike=spike)
            if spike:
                robot.alert("start")
                robot.alert("end")
                alerts += 2
            k += 1
            delay = t0 + k / rate - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        time.sleep(0.3)
        return {"samples": robot.seq, "alerts": alerts}
    finally:
        robot.close()
        session.close()


class ThreadedServer:
    """A real uvicorn server for `app` on 127.0.0.1:`port`, in a thread (tests)."""

    def __init__(self, app: Any, port: int) -> None:
        import uvicorn

        self.port = port
        self.server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port,
                                                    log_level="warning", lifespan="on"))
        self.thread = threading.Thread(target=self.server.run, name="uvicorn", daemon=True)

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def __enter__(self) -> ThreadedServer:
        self.thread.start()
        deadline = time.monotonic() + 20
        while not self.server.started:
            if not self.thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError("uvicorn did not start")
            time.sleep(0.05)
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=15)


def stop_process(proc: subprocess.Popen | None, grace_s: float = 10.0) -> None:
    """SIGTERM a child still running, SIGKILL it after `grace_s`; None: nothing."""
    if proc is not None and proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=grace_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def fresh_dashboard(zenoh_port: int | None = None, **options: Any
                    ) -> tuple[Any, ThreadedServer, str]:
    """A dashboard app whose Zenoh session listens on loopback (`zenoh_port`, default a free
    one), with `options` for `DashboardOptions` (no 3D view unless `viser_port` is given):
    (app, its ThreadedServer on a free port — enter it to start —, the Zenoh endpoint)."""
    from .app import DashboardOptions, create_app

    listen = f"tcp/127.0.0.1:{zenoh_port or free_port()}"
    options.setdefault("viser_port", None)
    app = create_app(DashboardOptions(
        open_session=lambda: zenoh.open(explicit_config(listen=[listen])), **options))
    return app, ThreadedServer(app, free_port()), listen


class LiveStack:
    """`nullguard sim serve`, `nullguard detect` and `nullguard serve` as three processes on
    free loopback ports (explicit Zenoh endpoints, no multicast), logs in `tmp`; entering
    waits until the dashboard has received `ready_index` samples of `ready_topic` (default:
    20 summaries: half a second; `index` only from a dashboard that takes the robot at full
    rate). For browser tests and
    benches of the whole pipeline; `serve_env` adds to the dashboard's environment (e.g.
    NULLGUARD_TOKEN, or TMPDIR for its recordings)."""

    SIM_LINE = re.compile(r"sim: (\d+) steps, late (\d+), overruns (\d+)")

    def __init__(self, tmp: Path, scenario: str = "paper", sim_args: tuple[str, ...] = (),
                 viser: bool = True, ready_index: int = 20,
                 serve_env: dict[str, str] | None = None, ready_topic: str = "summary") -> None:
        self.tmp = Path(tmp)
        self.serve_env = dict(serve_env or {})
        self.scenario = scenario
        self.sim_args = sim_args
        self.viser = viser
        self.ready_index = ready_index
        self.ready_topic = ready_topic
        self.zenoh = {name: f"tcp/127.0.0.1:{free_port()}" for name in ("sim", "detect", "serve")}
        self.port, self.viser_port = free_port(), free_port()
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self._logs: dict[str, Any] = {}

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def log(self, name: str) -> str:
        return (self.tmp / f"{name}.log").read_text()

    def start(self, name: str) -> None:
        """(Re)start one of the three services."""
        z = self.zenoh
        cli = [sys.executable, "-m", "server.cli"]
        argv = {
            "sim": [*cli, "sim", "serve", "--scenario", self.scenario, "--zenoh-listen",
                    z["sim"], "--zenoh-connect", "", "--stats-every", "1", *self.sim_args],
            "detect": [*cli, "detect", "--zenoh-listen", z["detect"], "--zenoh-connect",
                       z["sim"]],
            "serve": [*cli, "serve", "--port", str(self.port), "--zenoh-listen", z["serve"],
                      "--zenoh-connect", f"{z['sim']},{z['detect']}",
                      *(["--viser-port", str(self.viser_port)] if self.viser else ["--no-3d"])],
        }[name]
        env = {k: v for k, v in os.environ.items() if not k.startswith("NULLGUARD_")}
        env["PYTHONUNBUFFERED"] = "1"
        if name == "serve":
            env.update(self.serve_env)
        self._logs[name] = (self.tmp / f"{name}.log").open("a")
        self.procs[name] = subprocess.Popen(argv, env=env, stdout=self._logs[name],
                                            stderr=subprocess.STDOUT,
                                            cwd=Path(__file__).resolve().parent.parent)

    def stop(self, name: str) -> None:
        stop_process(self.procs.pop(name, None))
        log = self._logs.pop(name, None)
        if log is not None:
            log.close()

    def sim_steps(self) -> tuple[int, int, int]:
        """(steps, late steps, overruns) of the simulator's newest report (every second): a
        late step missed its deadline, an overrun also took longer than the period to
        compute (late but no overrun: the loop thread woke or ran late)."""
        found = self.SIM_LINE.findall(self.log("sim"))
        return (int(found[-1][0]), int(found[-1][1]), int(found[-1][2])) if found else (0, 0, 0)

    def __enter__(self) -> LiveStack:
        try:
            for name in ("sim", "detect", "serve"):
                self.start(name)
            self.wait_ready()
        except BaseException:
            self.__exit__()
            raise
        return self

    def wait_ready(self, timeout_s: float = 180.0, more_than: int | None = None) -> None:
        """Until the dashboard has received more than `more_than` (default `ready_index`)
        samples of a robot's `ready_topic`."""
        import httpx

        more_than = self.ready_index if more_than is None else more_than

        def ready() -> bool:
            for name, p in self.procs.items():
                if p.poll() is not None:
                    raise RuntimeError(f"{name} exited: {self.log(name)}")
            try:
                robots = httpx.get(f"{self.url}/api/robots", timeout=1).json()
            except httpx.HTTPError:
                return False
            return bool(robots) and robots[0]["received"].get(self.ready_topic, 0) > more_than

        wait_until(ready, timeout_s, 0.25)

    def __exit__(self, *exc: object) -> None:
        for name in reversed(list(self.procs)):
            self.stop(name)


def wait_until(predicate: Any, timeout_s: float = 5.0, every_s: float = 0.05) -> None:
    """Return once `predicate()` is true; TimeoutError after `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise TimeoutError(f"condition not met within {timeout_s} s")
        time.sleep(every_s)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--connect", required=True, help="Zenoh endpoint of the dashboard")
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--rate", type=float, default=1000.0, help="samples per second")
    p.add_argument("--alert-every", type=float, default=0.5, help="seconds between alerts")
    p.add_argument("--robot-id", default="arm0")
    a = p.parse_args()
    print(json.dumps(run(a.connect, a.seconds, a.rate, a.alert_every, a.robot_id)), flush=True)


if __name__ == "__main__":
    main()
