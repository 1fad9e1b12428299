"""`nullguard demo` as a supervisor, on real processes and real Zenoh on loopback.

- Its services stop with it however it ends: `timeout -s INT 20` (two SIGINTs: to the demo
  and to its process group) leaves nothing behind, SIGTERM then SIGINT is a clean stop, and
  after `kill -9` of the demo every service is gone within 2 s and its ports are free
  (`detector.supervision`).
- Stale processes holding the default Zenoh ports (7451-7453) do not block a new demo, and two demos side by side run on separate buses: each shows only its own robot and
  an injection on one never reaches the other. A port taken between the demo's check and its
  service's bind makes it start its services again on other ports. A demo whose dashboard port is taken by
  another demo's dashboard names that demo and does not start.
- The lifeline pipe alone (the portable fallback, without the parent-death signal) stops a
  child whose parent was killed.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
import zenoh

from detector.settings import SERVICE_PORTS, endpoint
from detector.transport import explicit_config
from server.ports import describe_holder, free_ports, holder, port_free
from server.testing import wait_until

ROOT = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "server.cli"]
TIMEOUT_S = 20  # `timeout -s INT 20 nullguard demo`
PUSH = {"link": "lbr_iiwa_link_3", "direction": [0.0, 1.0, 0.0], "magnitude": 100.0,
        "duration": 0.3}


def _env() -> dict[str, str]:
    return {k: v for k, v in os.environ.items() if not k.startswith("NULLGUARD_")}


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state != "Z"  # a zombie has exited; only its parent (init) has not reaped it yet


def _children(pid: int) -> list[int]:
    out = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True).stdout
    return [int(x) for x in out.split()]


def _quiet_scenario(tmp_path: Path) -> Path:
    """The shipped free_motion scenario without its collisions: any alert is our push."""
    text = (ROOT / "sim" / "scenarios" / "free_motion.toml").read_text()
    text = re.sub(r"\[\[collisions\]\].*?(?=\n\[[a-z])", "", text, flags=re.S)
    path = tmp_path / "quiet.toml"
    path.write_text(text.replace('name = "free_motion"', 'name = "quiet"'))
    return path


class Demo:
    """One `nullguard demo` process (optionally under `timeout -s INT`), its log in a file."""

    def __init__(self, tmp_path: Path, name: str, port: int, *args: str,
                 timeout_s: float | None = None) -> None:
        self.log = tmp_path / f"{name}.log"
        wrap = ["timeout", "-s", "INT", str(timeout_s)] if timeout_s else []
        self.proc = subprocess.Popen(
            [*wrap, *CLI, "demo", "--no-3d", "--port", str(port), *args], env=_env(),
            stdout=subprocess.PIPE, stderr=self.log.open("w"), text=True)
        self.url = f"http://127.0.0.1:{port}/"
        self.demo_pid = self.proc.pid
        self.services: list[int] = []

    def wait_url(self) -> None:
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline().strip()  # blocks until the dashboard answers
        assert line == self.url, f"{line!r}\n{self.text()[-3000:]}"
        if self.proc.args[0] == "timeout":
            (self.demo_pid,) = _children(self.proc.pid)
        self.services = _children(self.demo_pid)
        assert len(self.services) == 3

    def text(self) -> str:
        return self.log.read_text()

    def zenoh_ports(self) -> list[int]:
        """The demo's Zenoh ports: the moved ones it announced, else the defaults."""
        moved = re.search(r"listen on free ports.*", self.text())
        if moved is None:
            return list(SERVICE_PORTS.values())
        return [int(p) for p in re.findall(r"tls/127\.0\.0\.1:(\d+)", moved.group(0))[:3]]

    def get(self, path: str) -> object:
        return httpx.get(self.url + path, timeout=15).json()

    def robots(self) -> list[str]:
        return [r["id"] for r in self.get("api/robots")]  # type: ignore[union-attr]

    def flowing(self) -> bool:
        robots = self.get("api/robots")
        return bool(robots) and robots[0]["received"].get("summary", 0) > 10  # type: ignore

    def collisions(self, robot_id: str) -> list[dict]:
        return [a for a in self.get(f"api/robots/{robot_id}/alerts")  # type: ignore
                if a["level"] == "collision"]

    def cleanup(self) -> None:
        for pid in [self.proc.pid, self.demo_pid, *self.services]:
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)
        self.proc.wait()


def _descendants(pid: int) -> set[int]:
    found, todo = set(), [pid]
    while todo:
        kids = _children(todo.pop())
        found.update(kids)
        todo += kids
    return found


def test_demo_under_timeout_leaves_nothing_behind(tmp_path):
    """`timeout -s INT 20 nullguard demo`, as a user ran it: SIGINT to the demo and to its
    process group, wherever the demo is by then (on a loaded machine: maybe still starting)."""
    port = free_ports(1)[0]
    demo = Demo(tmp_path, "demo", port, timeout_s=TIMEOUT_S)
    seen: set[int] = set()
    try:
        while demo.proc.poll() is None:  # everything it started, until it ends
            seen |= _descendants(demo.proc.pid)
            time.sleep(0.2)
        assert demo.proc.returncode == 124  # ended by timeout's signal, not by an error
        assert len(seen) >= 1
        out = demo.proc.stdout.read() if demo.proc.stdout else ""
        assert out in ("", demo.url + "\n"), out  # at most one URL
        wait_until(lambda: not any(_alive(p) for p in seen), 5, 0.1)
        assert all(port_free(p) for p in [port, *demo.zenoh_ports()])
        if out:  # it had come up: every service stopped cleanly
            for line in ("detector stopped", "sim stopped", "dashboard stopped"):
                assert line in demo.text(), demo.text()[-3000:]
    finally:
        demo.services = sorted(seen)
        demo.cleanup()


def test_two_demos_beside_stale_services_never_share_a_bus(tmp_path):
    stale: dict[int, zenoh.Session] = {}  # Zenoh peers on 7451-7453, as stale services hold them
    demos: list[Demo] = []

    def hold_default_ports() -> bool:
        for port in SERVICE_PORTS.values():
            if port not in stale and port_free(port):
                with contextlib.suppress(zenoh.ZError):  # taken meanwhile: held all the same
                    stale[port] = zenoh.open(explicit_config(listen=[endpoint(port)]))
        return not any(port_free(p) for p in SERVICE_PORTS.values())

    try:
        wait_until(hold_default_ports, 30, 0.1)
        port_a, port_b = free_ports(2)
        scenario = str(_quiet_scenario(tmp_path))
        # six services (two sims in SCHED_FIFO) on two cores starve each other at real time
        # (a CI run: minutes for one page); this test is about ports and buses, not speed
        slow = ("--scenario", scenario, "--rate", "0.25")
        a = Demo(tmp_path, "a", port_a, "--robot-id", "left", *slow)
        b = Demo(tmp_path, "b", port_b, "--robot-id", "right", *slow)
        demos += [a, b]
        # another process takes A's sim port after A's check, before its sim binds it
        wait_until(lambda: _children(a.proc.pid), 120, 0.05)
        thief = socket.socket()
        try:
            thief.bind(("127.0.0.1", a.zenoh_ports()[0]))
            thief.listen()
        except OSError:  # the sim was quicker: nothing to race
            thief.close()
        a.wait_url()  # A started its services again, on other ports
        if thief.fileno() != -1:
            assert "taken by another process while the services started" in a.text()
            thief.close()
        b.wait_url()
        for demo in (a, b):  # it said which ports it moved to, and why
            assert "Zenoh port 7451 is taken by" in demo.text(), demo.text()[-2000:]
            assert "a Zenoh bus of their own" in demo.text()
            assert not set(demo.zenoh_ports()) & set(SERVICE_PORTS.values())
        assert not set(a.zenoh_ports()) & set(b.zenoh_ports())
        own = holder(SERVICE_PORTS["sim"])
        if own is not None and own.pid == os.getpid():  # ours, not another program's
            assert f"is taken by pid {own.pid}" in a.text()

        wait_until(lambda: a.flowing() and b.flowing(), 60, 0.5)
        assert a.robots() == ["left"] and b.robots() == ["right"]
        assert httpx.get(a.url, timeout=15).status_code == 200  # the page is served
        r = httpx.post(f"{a.url}api/robots/left/cmd/inject", json=PUSH, timeout=15)
        assert r.status_code == 200, r.text
        wait_until(lambda: a.collisions("left"), 30, 0.2)  # the push reached A's detector
        time.sleep(1.0)
        assert b.robots() == ["right"] and not b.collisions("right")  # and nothing of B's

        # a third demo on B's dashboard port names B and starts nothing
        third = subprocess.run([*CLI, "demo", "--no-3d", "--port", str(port_b)], env=_env(),
                               capture_output=True, text=True, timeout=60)
        assert third.returncode == 2
        assert f"of a running `nullguard demo` (pid {b.demo_pid})" in third.stderr, third.stderr

        # A: SIGTERM and an impatient SIGINT at once (pending together, they run SIGINT first),
        # one more SIGINT during the shutdown: a clean stop all the same
        t0 = time.monotonic()
        a.proc.send_signal(signal.SIGSTOP)
        a.proc.send_signal(signal.SIGTERM)
        a.proc.send_signal(signal.SIGINT)
        a.proc.send_signal(signal.SIGCONT)
        time.sleep(0.2)
        a.proc.send_signal(signal.SIGINT)
        assert a.proc.wait(timeout=20) == 0
        assert time.monotonic() - t0 < 15
        wait_until(lambda: not any(_alive(p) for p in a.services), 5, 0.1)
        assert "http" not in (a.proc.stdout.read() if a.proc.stdout else "")  # one URL
        for line in ("detector stopped", "sim stopped", "dashboard stopped"):
            assert line in a.text()  # final counts logged, sessions closed

        # kill -9 of B: within 2 s none of its services is alive and its ports are free
        ports_b = [port_b, *b.zenoh_ports()]
        b.proc.kill()
        t0 = time.monotonic()
        b.proc.wait()
        wait_until(lambda: not any(_alive(p) for p in b.services), 2.0, 0.05)
        wait_until(lambda: all(port_free(p) for p in ports_b), 2.0 - (time.monotonic() - t0),
                   0.05)
        for line in ("detector stopped", "sim stopped", "dashboard stopped"):
            assert line in b.text()  # each stopped as on SIGTERM, not killed
        # and its credentials (private keys) went with them: the demo could not remove them
        creds = re.search(r"fresh Zenoh credentials for this run in (\S+) ", b.text())
        assert creds, b.text()[-2000:]
        wait_until(lambda: not os.path.exists(creds.group(1)), 12.0, 0.05)  # (grace: 5 s)
    finally:
        for demo in demos:
            demo.cleanup()
        for session in stale.values():
            session.close()


def test_lifeline_pipe_alone_stops_an_orphan(tmp_path):
    """Without the parent-death signal (as off Linux): the pipe's end stops the child."""
    flag = tmp_path / "stopped"
    child = ("import signal, sys, time; from detector.supervision import watch_parent; "
             f"signal.signal(signal.SIGTERM, lambda *_: open({str(flag)!r}, 'w').close() "
             "or sys.exit(0)); watch_parent(); print('ready', flush=True); time.sleep(60)")
    parent = ("import os, subprocess, sys; r, w = os.pipe(); "
              "env = {**os.environ, 'NULLGUARD_LIFELINE_FD': str(r)}; "
              f"p = subprocess.Popen([sys.executable, '-c', {child!r}], env=env, "
              "pass_fds=(r,)); print(p.pid, flush=True); p.wait()")
    proc = subprocess.Popen([sys.executable, "-c", parent], stdout=subprocess.PIPE, text=True,
                            cwd=ROOT, env=_env())
    assert proc.stdout is not None
    pid = int(proc.stdout.readline())
    try:
        assert proc.stdout.readline().strip() == "ready"
        proc.kill()
        proc.wait()
        wait_until(lambda: not _alive(pid), 5, 0.05)
        assert flag.exists()  # it stopped through its SIGTERM handler, not by a kill
    finally:
        if _alive(pid):
            os.kill(pid, signal.SIGKILL)


def _fake_proc(root: Path, port: int, procs: dict[int, tuple[int, list[str]]],
               listener: int) -> Path:
    """A /proc tree: `procs` maps pid -> (ppid, argv); `listener` holds a LISTEN socket."""
    (root / "net").mkdir(parents=True)
    head = "  sl  local_address rem_address   st tx_queue rx_queue tr tm->when retrnsmt   uid  " \
           "timeout inode\n"
    row = (f"   0: 0100007F:{port:04X} 00000000:0000 0A 00000000:00000000 00:00000000 "
           "00000000     0        0 4242 1 0000000000000000 100 0 0 10 0\n")
    (root / "net" / "tcp").write_text(head + row)
    for pid, (ppid, argv) in procs.items():
        d = root / str(pid)
        (d / "fd").mkdir(parents=True)
        (d / "cmdline").write_bytes(b"".join(a.encode() + b"\0" for a in argv))
        (d / "stat").write_text(f"{pid} (python) S {ppid} {pid} {pid} 0 -1\n")
        if pid == listener:
            (d / "fd" / "7").symlink_to("socket:[4242]")
    return root


def test_holder_descriptions_say_how_to_stop_it(tmp_path):
    py = "/venv/bin/python"
    procs = {10: (1, [py, "/venv/bin/nullguard", "demo", "--port", "8000"]),
             11: (10, [py, "-m", "server.cli", "serve", "--no-3d"]),
             20: (1, [py, "-m", "server.cli", "sim", "serve", "--zenoh-connect", ""]),
             30: (1, ["nginx", "-g", "daemon off;"])}
    text = {pid: describe_holder(8000, _fake_proc(tmp_path / str(pid), 8000, procs, pid))
            for pid in (11, 20, 30)}
    assert text[11] == ("`nullguard serve --no-3d` (pid 11) of a running `nullguard demo` "
                        "(pid 10): stop that demo with Ctrl-C or `kill 10`")
    assert text[20] == ("`nullguard sim serve --zenoh-connect ''` (pid 20), a nullguard "
                        "service left running: stop it with `kill 20`")
    assert text[30] == "pid 30 (nginx -g 'daemon off;')"
    assert describe_holder(8001, tmp_path / "30").startswith("another process")


def test_port_holder_is_named(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        assert not port_free(port)
        if not Path("/proc/net/tcp").exists():
            pytest.skip("no /proc: holders are not named on this system")
        h = holder(port)
        assert h is not None and h.pid == os.getpid()
        assert f"pid {os.getpid()}" in describe_holder(port)
        # a holder that is no nullguard service: no "; or" without a first way out
        from detector.errors import ConfigError
        from detector.settings import DemoSettings
        from server.commands import plan_ports

        with pytest.raises(ConfigError, match=rf"port {port} is taken by pid {os.getpid()} "
                                              r"\(.*\); choose another with --port$"):
            plan_ports(DemoSettings.load(port=port), False)
    assert port_free(port)
    assert holder(port) is None


def test_the_demo_dashboard_holds_the_first_alerts_of_the_run(tmp_path):
    """The demo starts its dashboard first, subscribed before the robot moves: a collision
    0.3 s into the run is in its alert list, which begins with a start. Started together,
    the sim's first collision went by before the dashboard subscribed (its list began with
    an end)."""
    text = (ROOT / "sim" / "scenarios" / "free_motion.toml").read_text()
    assert text.count("start = 3.0") == 1
    path = tmp_path / "early.toml"
    path.write_text(text.replace("start = 3.0", "start = 0.3"))
    demo = Demo(tmp_path, "demo", free_ports(1)[0], "--scenario", str(path))
    try:
        demo.wait_url()
        wait_until(lambda: "arm0" in demo.robots(), 90)  # the sim waits for its detector
        wait_until(lambda: demo.collisions("arm0"), 60)
        alerts = demo.get("api/robots/arm0/alerts")
        assert alerts[0]["edge"] == "start", alerts[:3]
        first = demo.collisions("arm0")[0]
        assert first["edge"] == "start" and first["seq"] < 1000, first  # 300 ms + detection
    finally:
        demo.proc.send_signal(signal.SIGINT)
        try:
            demo.proc.wait(30)
        finally:
            demo.cleanup()


def test_a_detector_that_dies_is_started_again_and_detects(tmp_path):
    """kill -9 of the demo's detector: the demo says so and starts it again, the dashboard
    shows the robot NOT MONITORED meanwhile and monitored by the new detector after, and a
    push injected then is detected (the demo ended at the first exit of a service)."""
    demo = Demo(tmp_path, "demo", free_ports(1)[0], "--scenario",
                str(_quiet_scenario(tmp_path)))
    try:
        demo.wait_url()
        wait_until(lambda: "arm0" in demo.robots(), 90)

        def robot() -> dict:
            return demo.get("api/robots/arm0/status")  # type: ignore[return-value]

        wait_until(lambda: robot()["monitored"], 60)
        (first,) = robot()["monitors"]
        detector = next(p for p in demo.services
                        if " detect" in Path(f"/proc/{p}/cmdline").read_text().replace("\0", " "))
        os.kill(detector, signal.SIGKILL)
        wait_until(lambda: "detector exited with -9; starting it again" in demo.text(), 10)
        wait_until(lambda: not robot()["monitored"], 30)
        wait_until(lambda: robot()["monitored"] and robot()["monitors"] != [first], 90)
        assert demo.proc.poll() is None
        before = len(demo.collisions("arm0"))
        r = httpx.post(f"{demo.url}api/robots/arm0/cmd/inject", json=PUSH, timeout=15)
        assert r.status_code == 200 and r.json()["applied"] is True, r.text  # its audit
        wait_until(lambda: len(demo.collisions("arm0")) > before, 30)
        # a scenario file the sim cannot read: its refusal is the answer (it was a 200)
        r = httpx.post(f"{demo.url}api/robots/arm0/cmd/scenario", json={"name": "gone.toml"},
                       timeout=30)
        assert r.status_code == 409, r.text
        assert r.json()["detail"] == "sim refused it: scenario file not found: gone.toml"
    finally:
        demo.proc.send_signal(signal.SIGINT)
        try:
            assert demo.proc.wait(30) == 0
        finally:
            demo.cleanup()


def test_a_service_that_keeps_failing_stops_the_demo(tmp_path):
    """Three restarts a minute at most: the fourth kill -9 of the detector within a minute
    stops the demo, status 1, and its other services with it."""
    demo = Demo(tmp_path, "demo", free_ports(1)[0])
    try:
        demo.wait_url()

        def detector() -> int | None:
            for pid in _children(demo.demo_pid):
                with contextlib.suppress(FileNotFoundError, ProcessLookupError):
                    if " detect" in Path(f"/proc/{pid}/cmdline").read_text().replace("\0", " "):
                        return pid
            return None

        for k in range(1, 5):
            pid = detector()
            assert pid is not None, demo.text()[-2000:]
            os.kill(pid, signal.SIGKILL)
            if k < 4:
                wait_until(lambda k=k: f"starting it again ({k} of 3 restarts" in demo.text(), 10)
                wait_until(lambda pid=pid: detector() not in (None, pid), 10)
        assert demo.proc.wait(30) == 1
        assert "detector exited with -9, 4 times in 60 s; stopping" in demo.text()
        wait_until(lambda: not any(_alive(p) for p in demo.services), 10)
    finally:
        demo.cleanup()


def test_a_scenario_that_does_not_fit_the_robot_stops_the_demo_before_it_starts(tmp_path):
    """`demo --robot panda --scenario paper` (the iiwa's moves): the demo built its robot and
    scenario only in its sim, which failed a few seconds into the run, its reason among the
    three services' logs. Now the demo says why at once and starts nothing."""
    t0 = time.monotonic()
    out = subprocess.run([sys.executable, "-m", "server.cli", "demo", "--robot", "panda",
                          "--scenario", "paper", "--port", str(free_ports(1)[0])],
                         cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=60)
    assert out.returncode == 2, out.stderr  # a usage error, as the sim's
    assert "nullguard: error: scenario paper: trajectory.waypoints[0][3] = 0.087 rad is " \
        "outside the limits of panda_joint4" in out.stderr
    assert "zenoh" not in out.stderr and "credentials" not in out.stderr  # nothing started
    assert time.monotonic() - t0 < 30
