"""Nobody without an identity can change what the detector does (real processes, real Zenoh).

`nullguard detect` and `nullguard sim serve` run as processes with credentials from
`nullguard certs` (mutual TLS, the access policy of detector/access.py on each one's
ingress). From the test process, sessions without credentials, with plain TCP, and with the
read-only `reader` identity (and a robot's identity on another robot) try to change the
thresholds, clear a latched collision, inject a push and feed fake `state` for the running
robot: nothing changes. The `dashboard` identity then does the same and each one works.
"""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
import zenoh

from detector import wire
from detector.access import Credentials, Policy, access_control
from detector.settings import endpoint
from detector.transport import Keys, explicit_config
from tests.test_pipeline_support import REPO, Service, free_port, wait_until

KEYS = Keys("nullguard")
RID = "arm0"
PUSH = {"link": "lbr_iiwa_link_3", "point": [0, 0, 0], "force": [0, 120, 0], "duration": 0.3}


def test_policy_names_every_role_once():
    acl = access_control(Policy.for_robots(["arm0", "arm1"]), "ng")
    ids = [r["id"] for r in acl["rules"]]
    assert len(ids) == len(set(ids)) and acl["default_permission"] == "deny"
    by_id = {r["id"]: r for r in acl["rules"]}
    assert by_id["command"]["key_exprs"] == ["ng/robot/*/cmd/**"]
    assert by_id["robot 1 puts"]["key_exprs"] == [f"ng/robot/arm1/{t}"
                                                 for t in ("state", "truth", "audit")]
    subjects = {s["id"]: s.get("cert_common_names") for s in acl["subjects"]}
    assert subjects["commanders"] == ["dashboard", "operator"]
    assert subjects["robot 0"] == ["robot-arm0"] and subjects["anyone"] is None


@pytest.fixture(scope="module")
def creds(tmp_path_factory):
    out = tmp_path_factory.mktemp("creds")
    subprocess.run([sys.executable, "-m", "server.cli", "certs", str(out), "--robots",
                    "arm0,arm1"], cwd=REPO, check=True, capture_output=True)
    return out


def _session(creds, name: str | None, *ports: int, scheme: str = "tls"):
    cred = Credentials(creds, name) if name else None
    return zenoh.open(explicit_config(connect=[endpoint(p, scheme=scheme) for p in ports],
                                      credentials=cred))


def test_commands_and_fake_state_need_an_identity(creds, tmp_path):
    det_port, sim_port = free_port(), free_port()
    flags = ["--credentials", str(creds), "--no-zenoh-multicast"]
    det = Service(["detect", "--zenoh-listen", endpoint(det_port, scheme="tls"),
                   "--zenoh-connect", "", *flags], tmp_path / "detect.log")
    sim = Service(["sim", "serve", "--scenario", "free_motion", "--wait-detector", "20",
                   "--zenoh-listen", endpoint(sim_port, scheme="tls"), "--zenoh-connect",
                   endpoint(det_port, scheme="tls"), *flags], tmp_path / "sim.log")
    dash = _session(creds, "dashboard", det_port, sim_port)
    try:
        index = dash.declare_subscriber(KEYS.index(RID), zenoh.handlers.RingChannel(20000))
        alerts = dash.declare_subscriber(KEYS.alert(RID), zenoh.handlers.FifoChannel(1000))
        truth = dash.declare_subscriber(KEYS.truth(RID), zenoh.handlers.RingChannel(20000))

        def drain(sub, kind):
            out = []
            while (s := sub.try_recv()) is not None:
                out.append(kind.from_json(s.payload.to_bytes()))
            return out

        def latest_index() -> wire.Index:
            got = wait_until(lambda: drain(index, wire.Index), 60, what="index samples")
            return got[-1]

        first = latest_index()
        score0 = first.threshold.score

        def attack(session) -> None:
            session.put(KEYS.cmd(RID, "detector", "thresholds"), json.dumps({"score": 1e6}))
            session.put(KEYS.cmd(RID, "detector", "clear"), "{}")
            session.put(KEYS.cmd(RID, "sim", "inject"), json.dumps(PUSH))
            for k in range(50):  # fake samples far ahead of the robot's own seq
                session.put(KEYS.state(RID), wire.State(
                    time.time(), 10**9 + k, first_names, [0.0] * 7, [0.0] * 7,
                    [500.0] * 7).to_json())

        first_names = tuple(f"lbr_iiwa_joint_{i}" for i in range(1, 8))
        def injects() -> int:  # pushes the sim accepted (the truth would lag behind them)
            return sim.log().count("cmd/sim/inject applied")

        # a latched collision to try to clear: the dashboard pushes the arm (again each
        # second until the sim has it: its link to the sim may come up after the index)
        push = KEYS.cmd(RID, "sim", "inject")
        wait_until(lambda: injects() or dash.put(push, json.dumps(PUSH)), 20, step=1.0,
                   what="the dashboard's push applied")
        wait_until(lambda: any(a.level == "collision" and a.edge == "start"
                               for a in drain(alerts, wire.Alert)), 10, what="collision")
        wait_until(lambda: drain(index, wire.Index)[-1:] and latest_index().flags.collision,
                   10, what="the latched collision in the index")

        attackers = [("no credentials, tls", None, "tls"), ("plain tcp", None, "tcp"),
                     ("reader", "reader", "tls"), ("another robot", "robot-arm1", "tls"),
                     ("detector", "detector", "tls")]
        for what, name, scheme in attackers:
            s = _session(creds, name, det_port, sim_port, scheme=scheme)
            try:
                time.sleep(1.0)  # links up, declarations exchanged
                attack(s)
                time.sleep(1.0)
            finally:
                s.close()
            after = drain(index, wire.Index)
            assert after, f"{what}: the detector stopped publishing"
            assert all(i.seq < 10**9 for i in after), f"{what}: index from fake state"
            assert all(i.threshold.score == score0 for i in after), f"{what}: thresholds"
            assert all(i.flags.collision for i in after), f"{what}: the latch was cleared"
            assert injects() == 1, f"{what}: a push was injected"
        assert det.alive() and sim.alive()

        # the dashboard's identity can do all of it
        dash.put(KEYS.cmd(RID, "detector", "thresholds"), json.dumps({"score": 7.5}))
        dash.put(KEYS.cmd(RID, "detector", "clear"), "{}")
        ends = wait_until(lambda: [a for a in drain(alerts, wire.Alert)
                                   if a.edge == "end" and a.rule == "clear"], 5,
                          what="the latch cleared")
        assert ends[0].level == "collision"
        wait_until(lambda: any(i.threshold.score == 7.5 and not i.flags.collision
                               for i in drain(index, wire.Index)), 5, what="new threshold")
        dash.put(KEYS.cmd(RID, "sim", "inject"), json.dumps(PUSH))
        wait_until(lambda: injects() == 2, 10, what="the push applied")
        drain(truth, wire.Truth)
        wait_until(lambda: any(t.collision for t in drain(truth, wire.Truth)), 10,
                   what="the push in the truth")
    finally:
        dash.close()
        sim.stop()
        det.stop()
    assert "without credentials" not in det.log()


def test_the_demo_bus_refuses_what_its_dashboard_may_do(tmp_path):
    """`nullguard demo`'s default peers: fresh credentials per run, never on a command line
    or in the log; attackers change nothing, the dashboard (REST) and the operator can."""
    from tests.test_server_demo import Demo, _quiet_scenario

    demo = Demo(tmp_path, "demo", free_port(), "--scenario", str(_quiet_scenario(tmp_path)))
    try:
        demo.wait_url()
        wait_until(demo.flowing, 90, what="index samples at the dashboard")
        text = demo.text()
        creds = re.search(r"fresh Zenoh credentials for this run in (\S+) ", text).group(1)
        assert "PRIVATE KEY" not in text
        for pid in [demo.demo_pid, *demo.services]:
            argv = Path(f"/proc/{pid}/cmdline").read_bytes().decode()
            assert creds not in argv and "PRIVATE KEY" not in argv
        assert not (Path(creds) / "ca.key").exists()  # nobody can issue a new identity
        ports = demo.zenoh_ports()

        def status() -> dict:
            return demo.get(f"api/robots/{RID}/status")  # type: ignore[return-value]

        score0 = status()["threshold"]["score"]
        spy = _session(creds, "reader", *ports)
        index = spy.declare_subscriber(KEYS.index(RID), zenoh.handlers.RingChannel(20000))
        names = tuple(f"lbr_iiwa_joint_{i}" for i in range(1, 8))
        for name, scheme in ((None, "tls"), (None, "tcp"), ("reader", "tls")):
            s = _session(creds, name, *ports, scheme=scheme)
            try:
                time.sleep(1.0)
                s.put(KEYS.cmd(RID, "detector", "thresholds"), json.dumps({"score": 1e6}))
                s.put(KEYS.cmd(RID, "sim", "inject"), json.dumps(PUSH))
                for k in range(50):
                    s.put(KEYS.state(RID), wire.State(time.time(), 10**9 + k, names, [0.0] * 7,
                                                      [0.0] * 7, [500.0] * 7).to_json())
                time.sleep(1.0)
            finally:
                s.close()
        seen = []
        while (x := index.try_recv()) is not None:
            seen.append(wire.Index.from_json(x.payload.to_bytes()).seq)
        assert seen and max(seen) < 10**9, "an index was computed from fake state"
        assert status()["threshold"]["score"] == score0
        assert demo.collisions(RID) == [] and status()["collision_truth"] is None
        # the dashboard, through its REST API, and the operator, on the bus, can
        r = httpx.post(demo.url + f"api/robots/{RID}/cmd/thresholds", json={"score": 7.5})
        assert r.status_code == 200, r.text
        wait_until(lambda: status()["threshold"]["score"] == 7.5, 10, what="REST thresholds")
        op = _session(creds, "operator", *ports)
        try:
            time.sleep(1.0)
            op.put(KEYS.cmd(RID, "detector", "thresholds"), json.dumps({"score": 8.5}))
            wait_until(lambda: status()["threshold"]["score"] == 8.5, 10,
                       what="the operator's thresholds")
        finally:
            op.close()
        spy.close()
    finally:
        demo.proc.send_signal(signal.SIGINT)
        try:
            demo.proc.wait(30)
        finally:
            demo.cleanup()
    assert not Path(creds).exists(), "the run's credentials outlived it"
