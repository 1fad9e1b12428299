"""Nobody without an identity can change what the detector does (real processes, real Zenoh).

`nullguard detect` and `nullguard sim serve` run as processes with credentials from
`nullguard certs` (mutual TLS, the access policy of detector/access.py on each one's
ingress). From the test process, sessions without credentials, with plain TCP, and with the
read-only `reader` identity (and a robot's identity on another robot) try to change the
thresholds, clear a latched collision, inject a push and feed fake `state` for the running
robot, also under the dashboard's and the operator's names (`.../by/dashboard`): nothing
changes and no `audit` appears. The `dashboard` identity then does the same and each one
works, each command with exactly one audit that names the dashboard and what changed.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import msgspec
import pytest
import zenoh

from detector import wire
from detector.access import Credentials, Policy, access_control
from detector.schema import example
from detector.settings import endpoint
from detector.transport import Keys, alive, explicit_config
from tests.test_e2e_browser import CHROMIUM, CHROMIUM_ARGS
from tests.test_pipeline_support import REPO, Service, free_port, wait_until

KEYS = Keys("nullguard")
RID = "arm0"
PUSH = {"link": "lbr_iiwa_link_3", "point": [0, 0, 0], "force": [0, 120, 0], "duration": 0.3}


def test_policy_names_every_role_once():
    acl = access_control(Policy.for_robots(["arm0", "arm1"]), "ng")
    ids = [r["id"] for r in acl["rules"]]
    assert len(ids) == len(set(ids)) and acl["default_permission"] == "deny"
    by_id = {r["id"]: r for r in acl["rules"]}
    # each commander may put commands under its own name only: the key says who sent it
    assert by_id["command by dashboard"]["key_exprs"] == ["ng/robot/*/cmd/*/*/by/dashboard"]
    assert by_id["command by operator"]["key_exprs"] == ["ng/robot/*/cmd/*/*/by/operator"]
    assert by_id["recorder token"]["key_exprs"] == ["ng/service/recorder/*"]
    assert by_id["robot 1 puts"]["key_exprs"] == [f"ng/robot/arm1/{t}"
                                                 for t in ("state", "truth", "truth_summary",
                                                           "audit")]
    subjects = {s["id"]: s.get("cert_common_names") for s in acl["subjects"]}
    assert subjects["commander dashboard"] == ["dashboard"]
    assert subjects["commander operator"] == ["operator"]
    assert subjects["recorders"] == ["recorder", "dashboard"]
    assert subjects["robot 0"] == ["robot-arm0"] and subjects["anyone"] is None


@pytest.fixture(scope="module")
def creds(tmp_path_factory):
    out = tmp_path_factory.mktemp("creds")
    subprocess.run([sys.executable, "-m", "server.cli", "certs", str(out), "--robots",
                    "arm0,arm1"], cwd=REPO, check=True, capture_output=True)
    return out


def test_certs_refuses_bad_input_before_it_writes_anything(tmp_path, capsys):
    """`--days -5` was a traceback and `--days 0` a set already expired; a robot id that is
    no key chunk left half a set (`arm/0`) or an identity that publishes every robot
    (`a$*`); a second run over a set replaced its CA, which every certificate deployed
    from it needs, without a word."""
    from server.cli import main

    for argv, says in ((["--days", "0"], "argument --days: must be 1 or more, got 0"),
                       (["--days", "-5"], "argument --days: must be 1 or more, got -5")):
        with pytest.raises(SystemExit) as exit_:  # argparse's usage error
            main(["certs", str(tmp_path / "x"), *argv])
        assert exit_.value.code == 2 and says in capsys.readouterr().err, argv
    for bad in ("arm/0", "arm0,a$*"):
        assert main(["certs", str(tmp_path / "x"), "--robots", bad]) == 2
        assert "robot id must be one key chunk" in capsys.readouterr().err, bad
    assert not (tmp_path / "x").exists()  # nothing written
    assert main(["certs", str(tmp_path / "set")]) == 0
    ca = (tmp_path / "set" / "ca.pem").read_bytes()
    assert main(["certs", str(tmp_path / "set")]) == 2
    assert "holds a CA already (ca.pem)" in capsys.readouterr().err
    assert (tmp_path / "set" / "ca.pem").read_bytes() == ca
    assert main(["certs", str(tmp_path / "set"), "--force"]) == 0
    assert (tmp_path / "set" / "ca.pem").read_bytes() != ca


def test_rust_log_turns_on_zenohs_own_log(tmp_path):
    """docs/wire.md says where a refusal of the access policy shows: Zenoh's log at trace
    level, `RUST_LOG=zenoh::net::routing::interceptor::access_control=trace`. No service
    turned Zenoh's log on, so RUST_LOG did nothing."""
    env = {**os.environ, "RUST_LOG": "zenoh=info"}
    out = subprocess.run([sys.executable, "-m", "server.cli", "listen", "--duration", "1",
                          "--zenoh-connect", "", "--no-zenoh-multicast"], env=env, cwd=REPO,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "zenoh::net::runtime" in out.stdout + out.stderr, out.stderr


def test_a_key_others_can_read_is_said(tmp_path, caplog):
    from server.cli import main

    assert main(["certs", str(tmp_path / "set")]) == 0
    with caplog.at_level("WARNING", logger="nullguard.access"):
        Credentials(tmp_path / "set", "reader")
    assert "can be read by others" not in caplog.text  # 0600, as certs writes it
    (tmp_path / "set" / "reader.key").chmod(0o644)
    with caplog.at_level("WARNING", logger="nullguard.access"):
        Credentials(tmp_path / "set", "reader")
    assert "reader.key can be read by others (mode 644): anyone who can read it can act as " \
        "'reader' on the bus; chmod 600 it" in caplog.text


def _session(creds, name: str | None, *ports: int, scheme: str = "tls"):
    cred = Credentials(creds, name) if name else None
    return zenoh.open(explicit_config(connect=[endpoint(p, scheme=scheme) for p in ports],
                                      credentials=cred))


def _latch_released_through_rest(demo, status) -> None:
    """A push latches a collision; Clear latch (REST) releases it: the status, the audit list
    and the page's event list say the dashboard did, for which REST client."""
    body = {"link": "lbr_iiwa_link_3", "direction": [0, 1, 0], "magnitude": 150,
            "duration": 0.3}
    r = httpx.post(demo.url + f"api/robots/{RID}/cmd/inject", json=body)
    assert r.status_code == 200, r.text
    wait_until(lambda: (status()["flags"] or {}).get("collision"), 20, what="a latched collision")
    time.sleep(1.0)  # the push is over: the latch holds
    assert status()["flags"]["collision"] and status()["cleared_by"] is None
    r = httpx.post(demo.url + f"api/robots/{RID}/cmd/clear")
    assert r.status_code == 200, r.text
    by = wait_until(lambda: status()["cleared_by"], 10, what="cleared_by in the status")
    assert by["identity"] == "dashboard" and by["client"].startswith("rest 127.0.0.1:")
    assert by["before"] == {"collision": True} and by["after"] == {"collision": False}
    assert not status()["flags"]["collision"]
    end = wait_until(lambda: [a for a in demo.collisions(RID) if a.get("cleared_by")], 10,
                     what="the collision end naming its clearer")
    assert end[-1]["rule"] == "clear" and end[-1]["cleared_by"].startswith("dashboard for rest")
    if not os.access(CHROMIUM, os.X_OK):
        return
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 800})
            page.goto(demo.url + "?no3d")
            row = page.locator('#alert-log tr[data-kind="audit"]',
                               has_text="detector/clear").first
            row.wait_for(timeout=30_000)
            text = row.inner_text()
            assert "by dashboard for rest 127.0.0.1:" in text and "collision true → false" in text
            ended = page.locator('#alert-log tr[data-kind="alert"].collision.end').first
            assert "clear · by dashboard" in ended.inner_text()
        finally:
            browser.close()


def _cmd(verb: str, by: str | None) -> str:
    cls = wire.COMMANDS[verb]
    return KEYS.command(RID, cls, by=by)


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
        audits = dash.declare_subscriber(KEYS.robot(RID, "audit"),
                                         zenoh.handlers.FifoChannel(1000))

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

        def attack(session, name: str | None) -> None:
            for by in (None, name, "dashboard", "operator"):  # plain, own name, impersonation
                session.put(_cmd("detector/thresholds", by), json.dumps({"score": 1e6}))
                session.put(_cmd("detector/clear", by), "{}")
                session.put(_cmd("sim/inject", by), json.dumps(PUSH))
            for k in range(50):  # fake samples far ahead of the robot's own seq
                session.put(KEYS.state(RID), wire.State(
                    time.time(), 10**9 + k, first_names, [0.0] * 7, [0.0] * 7,
                    [500.0] * 7).to_json())

        first_names = tuple(f"lbr_iiwa_joint_{i}" for i in range(1, 8))
        def injects() -> int:  # pushes the sim accepted (the truth would lag behind them)
            return sim.log().count("cmd/sim/inject applied")

        # a latched collision to try to clear: the dashboard pushes the arm (again each
        # second until the sim has it: its link to the sim may come up after the index)
        push = _cmd("sim/inject", "dashboard")
        wait_until(lambda: injects() or dash.put(push, json.dumps(PUSH)), 20, step=1.0,
                   what="the dashboard's push applied")
        wait_until(lambda: any(a.level == "collision" and a.edge == "start"
                               for a in drain(alerts, wire.Alert)), 10, what="collision")
        wait_until(lambda: drain(index, wire.Index)[-1:] and latest_index().flags.collision,
                   10, what="the latched collision in the index")
        first_push = wait_until(lambda: drain(audits, wire.Audit), 5, what="the push's audit")
        assert [(a.command, a.service, a.identity) for a in first_push] == [
            ("sim/inject", "sim", "dashboard")]
        assert len(first_push[0].after["collisions"]) == len(first_push[0].before[
            "collisions"]) + 1, first_push[0]

        attackers = [("no credentials, tls", None, "tls"), ("plain tcp", None, "tcp"),
                     ("reader", "reader", "tls"), ("another robot", "robot-arm1", "tls"),
                     ("detector", "detector", "tls")]
        for what, name, scheme in attackers:
            s = _session(creds, name, det_port, sim_port, scheme=scheme)
            try:
                time.sleep(1.0)  # links up, declarations exchanged
                attack(s, name)
                time.sleep(1.0)
            finally:
                s.close()
            after = drain(index, wire.Index)
            assert after, f"{what}: the detector stopped publishing"
            assert all(i.seq < 10**9 for i in after), f"{what}: index from fake state"
            assert all(i.threshold.score == score0 for i in after), f"{what}: thresholds"
            assert all(i.flags.collision for i in after), f"{what}: the latch was cleared"
            assert injects() == 1, f"{what}: a push was injected"
            assert drain(audits, wire.Audit) == [], f"{what}: a refused command was audited"
        assert det.alive() and sim.alive()

        # a handover request ("hand arm0 over to detector 0") is a detector's to make: the
        # reader's and a robot's are refused by the policy (the reader's switched the
        # detector to standby for good); a detector identity's for an id that never shows
        # a monitor token is taken back after lease.PROOF_S
        def ask_as(name: str, timeout: float) -> list:
            s = _session(creds, name, det_port, sim_port)
            try:
                time.sleep(1.0)  # links up, declarations exchanged
                return [r for r in s.get(KEYS.lease(RID, "*"), payload=json.dumps(
                    {"detector": "0", "seq": 0}), timeout=timeout) if r.ok is not None]
            finally:
                s.close()

        for name in ("reader", "robot-arm0"):
            assert ask_as(name, 2.0) == [], f"{name}: a handover request was answered"
        assert "asks from seq" not in det.log()
        assert len(ask_as("detector", 5.0)) == 1
        assert "0 asks from seq 0; handing over" in det.log()
        wait_until(lambda: "0 asked for it and shows no monitor token" in det.log(), 10,
                   what="the false handover taken back")
        drain(index, wire.Index)
        resumed = wait_until(lambda: drain(index, wire.Index), 5, what="index samples again")
        assert all(i.flags.collision for i in resumed), "the latch was lost in the handover"

        # the dashboard's identity can do all of it, each command audited once
        dash.put(_cmd("detector/thresholds", "dashboard"), json.dumps({"score": 7.5}),
                 attachment=b"rest 127.0.0.1:5555 (token)")
        dash.put(_cmd("detector/clear", "dashboard"), "{}")
        ends = wait_until(lambda: [a for a in drain(alerts, wire.Alert)
                                   if a.edge == "end" and a.rule == "clear"], 5,
                          what="the latch cleared")
        assert ends[0].level == "collision"
        wait_until(lambda: any(i.threshold.score == 7.5 and not i.flags.collision
                               for i in drain(index, wire.Index)), 5, what="new threshold")
        dash.put(_cmd("sim/inject", "dashboard"), json.dumps(PUSH))
        wait_until(lambda: injects() == 2, 10, what="the push applied")
        got: list[wire.Audit] = []
        wait_until(lambda: got.extend(drain(audits, wire.Audit)) or len(got) >= 3, 10,
                   what="three audits")
        time.sleep(0.5)
        got += drain(audits, wire.Audit)
        thr, clear, inject = got
        assert [a.command for a in got] == ["detector/thresholds", "detector/clear",
                                            "sim/inject"]
        assert {a.identity for a in got} == {"dashboard"} and not any(a.error for a in got)
        assert thr.service.startswith("detector/") and thr.client == "rest 127.0.0.1:5555 (token)"
        assert thr.body == {"score": 7.5}
        assert thr.before["score"] == score0 and thr.after["score"] == 7.5
        assert thr.before["rows"] == thr.after["rows"]
        assert clear.before == {"collision": True} and clear.after == {"collision": False}
        assert inject.service == "sim" and inject.body["force"] == PUSH["force"]
        assert len(inject.after["collisions"]) == len(inject.before["collisions"]) + 1
        assert "cmd/detector/clear applied by dashboard" in det.log()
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
    or in the log; attackers change nothing, the dashboard (REST) and the operator can, and
    each command is audited under its sender's name: a latch released through the REST API
    says who released it in the robot's status and in the page's event list (Chromium)."""
    from tests.test_server_demo import Demo, _quiet_scenario

    # the detector's default latch (held until cleared), not the demo's 1 s auto-release
    demo = Demo(tmp_path, "demo", free_port(), "--scenario", str(_quiet_scenario(tmp_path)),
                "--detector-config", "{}")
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
        now = time.time()  # a collision the quiet scenario never has, if it were taken
        fake_truth = wire.encode(msgspec.structs.replace(
            example(wire.TruthSummary), stamp=now, seq=10**9, first_stamp=now,
            first_seq=10**9, collisions=[wire.Span(2, "lbr_iiwa_link_3", now, now, 50.0)]))
        for name, scheme in ((None, "tls"), (None, "tcp"), ("reader", "tls")):
            s = _session(creds, name, *ports, scheme=scheme)
            try:
                time.sleep(1.0)
                s.put(KEYS.cmd(RID, "detector", "thresholds"), json.dumps({"score": 1e6}))
                s.put(KEYS.cmd(RID, "sim", "inject"), json.dumps(PUSH))
                for k in range(50):
                    s.put(KEYS.state(RID), wire.State(time.time(), 10**9 + k, names, [0.0] * 7,
                                                      [0.0] * 7, [500.0] * 7).to_json())
                s.put(KEYS.truth_summary(RID), fake_truth)
                time.sleep(1.0)
            finally:
                s.close()
        seen = []
        while (x := index.try_recv()) is not None:
            seen.append(wire.Index.from_json(x.payload.to_bytes()).seq)
        assert seen and max(seen) < 10**9, "an index was computed from fake state"
        assert status()["threshold"]["score"] == score0
        assert demo.collisions(RID) == [] and status()["collision_truth"] is None
        assert demo.get(f"api/robots/{RID}/history")["truth_windows"] == []
        # the dashboard, through its REST API, and the operator, on the bus, can
        r = httpx.post(demo.url + f"api/robots/{RID}/cmd/thresholds", json={"score": 7.5})
        assert r.status_code == 200, r.text
        wait_until(lambda: status()["threshold"]["score"] == 7.5, 10, what="REST thresholds")
        op = _session(creds, "operator", *ports)
        try:
            time.sleep(1.0)
            op.put(_cmd("detector/thresholds", "operator"), json.dumps({"score": 8.5}))
            wait_until(lambda: status()["threshold"]["score"] == 8.5, 10,
                       what="the operator's thresholds")
        finally:
            op.close()
        spy.close()
        audits = demo.get(f"api/robots/{RID}/audit")
        assert [(a["command"], a["identity"], a["before"]["score"], a["after"]["score"])
                for a in audits] == [("detector/thresholds", "dashboard", score0, 7.5),
                                     ("detector/thresholds", "operator", 7.5, 8.5)], audits
        assert audits[0]["client"].startswith("rest 127.0.0.1:") and audits[1]["client"] is None
        _latch_released_through_rest(demo, status)
    finally:
        demo.proc.send_signal(signal.SIGTERM)  # (SIGINT: ignored where the runner started us in the background)
        try:
            demo.proc.wait(60)
        except subprocess.TimeoutExpired as exc:
            demo.proc.kill()
            raise AssertionError("the demo did not stop within 60 s of SIGTERM; its output:\n"
                                 + demo.text()[-4000:]) from exc
        finally:
            demo.cleanup()
    assert not Path(creds).exists(), "the run's credentials outlived it"


def test_nullguard_record_announces_itself_under_credentials(creds, tmp_path):
    """`nullguard record` with the bus's credentials (its own `recorder` identity) declares
    its token <prefix>/service/recorder/<id>; the same recorder with the read-only `reader`
    identity records but its token is refused (the rule is what lets it through)."""
    port = free_port()
    peer = zenoh.open(explicit_config(listen=[endpoint(port, scheme="tls")],
                                      credentials=Credentials(creds, "dashboard")))
    procs = []
    try:
        for rid, identity in (("arm0", []), ("arm1", ["--identity", "reader"])):
            procs.append(Service(
                ["record", "--out", str(tmp_path / f"{rid}.mcap"), "--quiet", "--no-ros2-bag",
                 "--robot-id", rid, "--credentials", str(creds), *identity,
                 "--zenoh-listen", "", "--zenoh-connect", endpoint(port, scheme="tls"),
                 "--no-zenoh-multicast"], tmp_path / f"record-{rid}.log"))
        wait_until(lambda: alive(peer, KEYS.service("recorder/arm0"), 1.0), 60, step=0.2,
                   what="the recorder's token")
        wait_until(lambda: "zenoh identity 'reader'" in procs[1].log(), 30, what="arm1 up")
        time.sleep(1.0)
        assert not alive(peer, KEYS.service("recorder/arm1"), 1.0), "a reader declared a token"
        assert all(p.alive() for p in procs)
        assert "zenoh identity 'recorder'" in procs[0].log()
    finally:
        for p in procs:
            p.stop()
        peer.close()
