"""Dashboard REST API against a real uvicorn server and a real Zenoh session (no mocks).

The dashboard listens on a free loopback Zenoh port; the test's own session connects to it,
publishes a synthetic robot's telemetry and answers its `info` query, and subscribes to the
robot's `cmd/**` to check what the control endpoints put on the wire.
"""

from __future__ import annotations

import csv
import io
import json
import math
import threading
import time

import httpx
import pytest
import zenoh

from detector import wire
from detector.errors import ConfigError
from detector.transport import Keys, command_of, explicit_config
from server.app import DashboardOptions, create_app
from server.hub import Unheard, ZenohHub
from server.security import check_bind
from server.testing import (
    SyntheticRobot,
    ThreadedServer,
    free_port,
    fresh_dashboard,
    wait_until,
)

TOKEN = "s3cret-token-for-tests"


REFUSED = "refused-by-the-sim.toml"


@pytest.fixture(scope="module")
def zenoh_port() -> int:
    return free_port()


def _dashboard(zport: int, token: str | None = None) -> ThreadedServer:
    # the robot at full rate: the traces and the CSV hold every sample
    return fresh_dashboard(zport, token=token, full_rate_robots=4)[1]


@pytest.fixture(scope="module")
def stack(zenoh_port):
    """(base url, synthetic robot, received commands) with one robot already streaming."""
    with _dashboard(zenoh_port) as server:
        session = zenoh.open(explicit_config(connect=[f"tcp/127.0.0.1:{zenoh_port}"]))
        robot = SyntheticRobot(session)
        commands: list[tuple[str, bytes]] = []
        lock = threading.Lock()

        def on_cmd(sample: zenoh.Sample) -> None:
            with lock:
                commands.append((str(sample.key_expr), sample.payload.to_bytes()))
            # answer as the sim and the detector do, with the command's audit; a scenario
            # file named REFUSED is one the sim cannot read
            cmd = command_of(Keys(), sample, authenticated=False)
            assert cmd is not None
            refused = cmd.name == "sim/scenario" and REFUSED in cmd.payload.decode()
            session.put("nullguard/robot/arm0/audit", wire.encode(cmd.audit(
                cmd.name.partition("/")[0], {}, {}, "no such file" if refused else None)))

        sub = session.declare_subscriber("nullguard/robot/arm0/cmd/**", on_cmd)
        # what a sim and a detector of arm0 declare after their command subscribers: the
        # dashboard sends a command only while its service's token is alive
        tokens = [session.liveliness().declare_token(k) for k in (
            "nullguard/service/sim/arm0", "nullguard/robot/arm0/monitor/test-detector")]
        try:
            t0 = time.time() - 2.0
            wait_until(lambda: _robots(server.url) == ["arm0"] or robot.sample(t0) < 0, 10)
            for k in range(2000):  # 2 s of 1 kHz history, one spike at 1.5 s
                robot.sample(t0 + k * 1e-3, spike=5.0 if k == 1500 else 0.0)
            robot.alert("start", t0 + 1.5)
            robot.alert("end", t0 + 1.7)
            wait_until(lambda: _received(server.url, "alert") == 2, 10)
            yield server.url, robot, commands
        finally:
            for token in tokens:
                token.undeclare()
            sub.undeclare()
            robot.close()
            session.close()


def _robots(url: str) -> list[str]:
    return [r["id"] for r in httpx.get(f"{url}/api/robots").json()]


def _received(url: str, kind: str) -> int:
    robots = httpx.get(f"{url}/api/robots").json()
    return robots[0]["received"].get(kind, 0) if robots else 0


def test_openapi_lists_reads_and_controls(stack):
    url, _, _ = stack
    spec = httpx.get(f"{url}/openapi.json").json()
    paths = set(spec["paths"])
    for verb in ("inject", "wrench", "error", "scenario", "pause", "reset", "thresholds"):
        assert f"/api/robots/{{robot_id}}/cmd/{verb}" in paths
    assert {"/api/robots", "/api/robots/{robot_id}/traces", "/api/robots/{robot_id}/alerts",
            "/api/robots/{robot_id}/traces.csv", "/api/robots/{robot_id}/status"} <= paths
    assert httpx.get(f"{url}/docs").status_code == 200
    page = httpx.get(f"{url}/")
    assert page.status_code == 200 and "uPlot" in page.text
    assert httpx.get(f"{url}/vendor/uPlot.iife.min.js").status_code == 200


def test_robot_discovered_with_info_from_its_queryable(stack):
    url, robot, _ = stack
    body = httpx.get(f"{url}/api/robots/arm0", timeout=10).json()
    assert body["info"]["robot"] == "iiwa"
    assert body["info"]["urdf"] == robot.info["urdf"]
    assert body["joint_names"] == robot.info["joint_names"]
    assert "lbr_iiwa_link_3" in body["links"] and "lbr_iiwa_link_0" not in body["links"]
    assert httpx.get(f"{url}/api/robots/nope").status_code == 404
    assert httpx.get(f"{url}/api/health").json()["decode_errors"] == 0


def test_status_alerts_and_trace_window(stack):
    url, _, _ = stack
    status = httpx.get(f"{url}/api/robots/arm0/status").json()
    assert status["flags"]["cond"] == 12.5 and status["threshold"]["score"] == 3.0
    alerts = httpx.get(f"{url}/api/robots/arm0/alerts").json()
    assert [(a["edge"], a["n"]) for a in alerts][:2] == [("start", 1), ("end", 2)]
    assert httpx.get(f"{url}/api/robots/arm0/alerts", params={"after": 1}).json()[0]["n"] == 2

    tr = httpx.get(f"{url}/api/robots/arm0/traces", params={"seconds": 30}).json()
    cols = tr["columns"]
    rows = tr["rows"]
    assert cols[:3] == ["stamp", "score", "threshold"] and "N_7" in cols and "tau_ext_1" in cols
    assert len(rows) >= 2000  # full rate, nothing decimated
    assert tr["full_rate"] is True and tr["note"] is None
    stamps = [r[0] for r in rows]
    assert stamps == sorted(stamps)
    n1 = cols.index("N_1")
    assert max(r[n1] for r in rows) > 4.9  # the single-sample spike is there
    short = httpx.get(f"{url}/api/robots/arm0/traces",
                      params={"seconds": 30, "max_points": 100}).json()
    assert len(short["rows"]) == 100


def test_csv_export(stack):
    url, _, _ = stack
    r = httpx.get(f"{url}/api/robots/arm0/traces.csv", params={"seconds": 30})
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    table = list(csv.reader(io.StringIO(r.text)))
    assert table[0][0] == "stamp" and len(table) >= 2001
    assert all(math.isfinite(float(x)) for x in table[1][:3])


def _post_command(url: str, commands, verb: str, body: dict, timeout_s: float = 5.0):
    """POST a control and return the command it published: the first one newer than the
    POST (an earlier test's command of the same verb is already in the list)."""
    before = len(commands)
    r = httpx.post(f"{url}/api/robots/arm0/cmd/{verb}", json=body)
    assert r.status_code == 200, r.text

    def new():
        return [c for c in commands[before:] if c[0].rpartition("/")[2] == verb]
    wait_until(lambda: new(), timeout_s)
    key, payload = new()[0]
    return r, key, wire.decode_command(key.partition("/cmd/")[2], payload)


def test_the_pages_inject_sliders_reach_the_apis_limits():
    """The page's magnitude and duration sliders go as far as the API accepts (they stopped
    at 200 N and 2 s while the API takes 500 N and 5 s)."""
    import re
    from pathlib import Path

    from server.schemas import MAX_DURATION_S, MAX_FORCE_N

    html = (Path(__file__).resolve().parents[1] / "web" / "index.html").read_text()
    for slider, limit in (("inj-mag", MAX_FORCE_N), ("inj-dur", MAX_DURATION_S)):
        tag = re.search(rf'<input id="{slider}"[^>]*>', html)
        assert tag is not None, slider
        assert float(re.search(r'max="([^"]+)"', tag.group(0)).group(1)) == limit, tag.group(0)


def test_inject_publishes_the_agreed_wire_message(stack):
    url, _, commands = stack
    r, key, msg = _post_command(url, commands, "inject", {
        "link": "lbr_iiwa_link_3", "point": [0.0, 0.0, 0.05], "direction": [0, 3, 4],
        "magnitude": 50, "duration": 0.2, "shape": "half_sine"})
    assert r.json()["key"] == "nullguard/robot/arm0/cmd/sim/inject"
    assert key == "nullguard/robot/arm0/cmd/sim/inject"
    assert msg.link == "lbr_iiwa_link_3" and msg.shape == "half_sine"
    assert list(msg.force) == pytest.approx([0.0, 30.0, 40.0])  # 50 N along (0, .6, .8)
    assert list(msg.point) == [0.0, 0.0, 0.05] and msg.duration == 0.2


@pytest.mark.parametrize(("verb", "body", "check"), [
    ("wrench", {"wrench": [0, 0, -20, 0, 1, 0]}, lambda m: list(m.wrench)[2] == -20),
    ("error", {"percent": 5}, lambda m: m.percent == 5),
    ("scenario", {"name": "paper", "loop": False}, lambda m: m.name == "paper" and not m.loop),
    ("scenario", {"name": "random:4"}, lambda m: m.name == "random:4"),  # the robot's own
    ("pause", {"paused": True}, lambda m: m.paused is True),
    ("reset", {}, lambda m: m.schema_version == wire.SCHEMA_VERSION),
    ("thresholds", {"score": 4.5}, lambda m: m.score == 4.5 and m.rows is None),
    ("thresholds", {"rows": [2.0], "residual": [3.0] * 7},
     lambda m: m.rows == [2.0] and m.residual == [3.0] * 7),
    ("clear", {}, lambda m: m.schema_version == wire.SCHEMA_VERSION),
])
def test_other_controls(stack, verb, body, check):
    url, _, commands = stack
    _, _, msg = _post_command(url, commands, verb, body)
    assert check(msg)


@pytest.mark.parametrize(("verb", "body", "field"), [
    ("inject", {"link": "lbr_iiwa_link_3", "direction": [0, 1, 0], "magnitude": 900}, "magnitude"),
    ("inject", {"link": "lbr_iiwa_link_3", "direction": [0, 0, 0], "magnitude": 50}, "direction"),
    ("inject", {"link": "lbr_iiwa_link_3", "direction": [0, 1], "magnitude": 50}, "direction"),
    ("inject", {"link": "lbr_iiwa_link_3", "direction": [0, 1, 0], "magnitude": 50,
                "duration": 60}, "duration"),
    ("inject", {"link": "lbr_iiwa_link_3", "direction": [0, 1, 0], "magnitude": 50,
                "duration": 1e-9}, "duration"),  # shorter than a step: no detector sees it
    ("inject", {"link": "lbr_iiwa_link_3", "direction": [0, 1, 0], "magnitude": 50,
                "shape": "square"}, "shape"),
    ("inject", {"link": "a/b", "direction": [0, 1, 0], "magnitude": 50}, "link"),
    ("inject", {"link": "lbr_iiwa_link_3", "direction": [0, 1, 0], "magnitude": 50,
                "point": [2, 0, 0]}, "point"),
    ("inject", {"link": "lbr_iiwa_link_3", "direction": [0, 1, 0], "magnitude": 50,
                "colour": "red"}, "colour"),
    ("wrench", {"wrench": [0, 0, 0, 0, 0, 500]}, "wrench"),
    ("wrench", {"wrench": [0, 0, 0]}, "wrench"),
    ("error", {"percent": 150}, "percent"),
    ("error", {"percent": -1}, "percent"),
    ("thresholds", {}, "body"),
    ("thresholds", {"score": -1}, "score"),
    ("pause", {"paused": "maybe"}, "paused"),
])
def test_out_of_bounds_bodies_get_a_clear_422(stack, verb, body, field):
    url, _, commands = stack
    before = len(commands)
    r = httpx.post(f"{url}/api/robots/arm0/cmd/{verb}", json=body)
    assert r.status_code == 422, r.text
    detail = r.json()["detail"]
    assert any(field in [str(x) for x in e["loc"]] for e in detail), detail
    assert all(e["msg"] for e in detail)
    time.sleep(0.05)
    assert len(commands) == before  # nothing reached Zenoh


def test_a_wrench_of_three_values_gets_one_error_saying_what_to_give(stack):
    url, _, _ = stack
    r = httpx.post(f"{url}/api/robots/arm0/cmd/wrench", json={"wrench": [0, 0, -20]})
    assert r.status_code == 422
    (err,) = r.json()["detail"]  # one error, not one per missing value
    assert err["loc"] == ["body", "wrench"]
    assert "give 6 values, fx, fy, fz [N] then mx, my, mz [Nm], got 3" in err["msg"]
    assert "add three zeros" in err["msg"]


@pytest.mark.parametrize(("verb", "body", "field"), [
    # valid for some robot, not for this one: a per-joint list of neither 1 nor 7 values (the
    # detector refused it, and then crashed on the next thresholds command), a link it has not
    ("thresholds", {"residual": [2, 2, 2, 2, 2]}, "residual"),
    ("thresholds", {"score": 5, "rows": [1, 1, 1]}, "rows"),
    # a sequential threshold for a detector whose rule has none (refused only in the audit)
    ("thresholds", {"score": 5, "sequential": 10}, "sequential"),
    ("inject", {"link": "lbr_iiwa_link_0", "direction": [0, 1, 0], "magnitude": 50}, "link"),
    ("inject", {"link": "panda_link3", "direction": [0, 1, 0], "magnitude": 50}, "link"),
])
def test_bodies_that_do_not_fit_the_robot_get_a_409(stack, verb, body, field):
    url, _, commands = stack
    before = len(commands)
    r = httpx.post(f"{url}/api/robots/arm0/cmd/{verb}", json=body)
    assert r.status_code == 409, r.text
    assert r.json()["detail"].startswith(f"{field}: ")
    time.sleep(0.05)
    assert len(commands) == before  # nothing reached Zenoh


def test_nan_is_rejected(stack):
    url, _, _ = stack
    r = httpx.post(f"{url}/api/robots/arm0/cmd/error", content=b'{"percent": NaN}',
                   headers={"content-type": "application/json"})
    assert r.status_code == 422


def test_a_command_nobody_would_receive_is_a_503_not_sent(stack):
    """arm1 streams (the dashboard knows it) but has no sim and no detector on the bus (no
    liveliness token): its commands are a 503 and are not published, even while something
    subscribes to all of arm1's keys (a recorder). Once a sim's token is there, sent."""
    url, robot, _ = stack
    other = SyntheticRobot(robot.session, robot_id="arm1")
    got: list[str] = []
    recorder = robot.session.declare_subscriber("nullguard/robot/arm1/**",
                                                lambda s: got.append(str(s.key_expr)))
    push = {"link": "lbr_iiwa_link_3", "direction": [0, 1, 0], "magnitude": 50}
    try:
        wait_until(lambda: other.sample() > 0 and "arm1" in _robots(url), 10)
        for verb, body, what in (("inject", push, "no simulator"),
                                 ("clear", {}, "no detector watching it")):
            r = httpx.post(f"{url}/api/robots/arm1/cmd/{verb}", json=body)
            assert r.status_code == 503, r.text
            assert f"robot 'arm1' has {what} on the bus" in r.json()["detail"]
        time.sleep(0.2)
        assert not [k for k in got if "/cmd/" in k]  # nothing was published
        token = robot.session.liveliness().declare_token("nullguard/service/sim/arm1")
        try:
            t0 = time.monotonic()
            r = httpx.post(f"{url}/api/robots/arm1/cmd/inject", json=push)
            # sent; no audit comes back (nothing acts on arm1's commands): not known applied
            assert r.status_code == 200 and r.json()["applied"] is None, r.text
            assert r.json()["audit"] is None and time.monotonic() - t0 >= 2.0
            wait_until(lambda: any(k.endswith("/cmd/sim/inject") for k in got), 5)
        finally:
            token.undeclare()
    finally:
        recorder.undeclare()
        other.close()


def test_a_command_on_a_closed_session_is_unheard_not_an_error():
    """A REST command that arrives while the dashboard stops (its Zenoh session closed)
    is the 503 of a command not sent, not Zenoh's error (a 500)."""
    session = zenoh.open(explicit_config())
    hub = ZenohHub(session)
    session.close()
    with pytest.raises(Unheard, match=r"session is closed .*stopping.*not sent"):
        hub.publish_command("arm0", wire.Clear())


def test_a_body_over_the_limit_is_a_413_before_it_is_read(stack):
    """One 8 MB body held the event loop for 5 s (REST and /ws with it), and its 422
    echoed it back: the API now refuses any body over 64 KiB, given with its length or
    chunked, at once and in a few bytes."""
    from server.security import MAX_BODY_BYTES

    url, _, _ = stack
    inject = f"{url}/api/robots/arm0/cmd/inject"
    big = b'{"link":"lbr_iiwa_link_3","point":[' + b",".join([b"0.1"] * 40_000) + b"]}"
    assert len(big) > MAX_BODY_BYTES
    t0 = time.perf_counter()
    r = httpx.post(inject, content=big, headers={"content-type": "application/json"})
    assert r.status_code == 413 and "over 65536 bytes" in r.json()["detail"], r.text
    assert len(r.content) < 100 and time.perf_counter() - t0 < 2.0

    def chunks():  # no Content-Length: Transfer-Encoding chunked
        for k in range(0, len(big), 4096):
            yield big[k:k + 4096]

    r = httpx.post(inject, content=chunks(), headers={"content-type": "application/json"})
    assert r.status_code == 413, r.text
    small = b'{"link": "lbr_iiwa_link_3", "direction": [0, 1, 0], "magnitude": 10}'
    r = httpx.post(inject, content=iter([small[:20], small[20:]]),
                   headers={"content-type": "application/json"})
    assert r.status_code == 200, r.text  # a small chunked body is read and handed on


def test_health_answers_head_too(stack):
    url, _, _ = stack
    r = httpx.head(f"{url}/api/health")
    assert r.status_code == 200 and r.content == b"", r
    assert httpx.get(f"{url}/api/health").json()["ok"] is True


def test_a_span_of_nan_seconds_is_said_to_be_no_number(stack):
    """`seconds=nan` was refused as "less than or equal to 600"."""
    url, _, _ = stack
    for path in ("traces", "traces.csv", "history.csv"):
        r = httpx.get(f"{url}/api/robots/arm0/{path}", params={"seconds": "nan"})
        assert r.status_code == 422 and "finite number" in r.text, (path, r.text)


def test_a_command_says_it_was_applied_or_why_its_service_refused_it(stack):
    """The endpoint waits for its command's audit: applied, with the audit; refused by the
    service (a scenario file the sim cannot read, which only the sim can judge) is a 409
    with the service's reason. It was a 200 either way."""
    url, _, commands = stack
    r, _, _ = _post_command(url, commands, "error", {"percent": 2})
    ack = r.json()
    assert ack["applied"] is True and ack["audit"]["command"] == "sim/error", ack
    assert ack["audit"]["body"] == ack["command"] and ack["audit"]["client"].startswith("rest ")
    before = len(commands)
    r = httpx.post(f"{url}/api/robots/arm0/cmd/scenario", json={"name": REFUSED})
    assert r.status_code == 409 and r.json()["detail"] == "sim refused it: no such file", r.text
    assert len(commands) == before + 1  # sent: the sim said no
    r = httpx.post(f"{url}/api/robots/arm0/cmd/scenario", json={"name": "other.toml"})
    assert r.status_code == 200 and r.json()["applied"] is True, r.text


def test_a_page_of_another_site_cannot_command_a_dashboard_without_a_token(stack):
    """Without a token (loopback only) anyone on this machine may command, and a browser
    here is "on this machine" for every site it visits: a page of evil.example released a
    latch with a bodiless POST (no CORS preflight), and a name of its own resolving to
    127.0.0.1 (DNS rebinding) was answered. Now a request a browser marks as cross-origin
    is a 403, as is any request for a host name that is not loopback's, and such a
    WebSocket is closed; the dashboard's own page (same origin) and tools without a browser
    (no Origin) are served."""
    import asyncio

    import websockets

    from server.security import CROSS_SITE

    url, _, commands = stack
    clear = f"{url}/api/robots/arm0/cmd/clear"
    before = len(commands)
    for headers in ({"Origin": "http://evil.example"}, {"Origin": "null"},
                    {"Sec-Fetch-Site": "cross-site", "Content-Type": "text/plain"}):
        r = httpx.post(clear, headers=headers)
        assert r.status_code == 403 and r.json()["detail"] == CROSS_SITE, (headers, r.text)
    r = httpx.get(f"{url}/api/robots", headers={"Host": "evil.example:8000"})
    assert r.status_code == 403 and "unknown host 'evil.example:8000'" in r.text, r.text
    time.sleep(0.1)
    assert len(commands) == before  # nothing was sent
    own = url.removeprefix("http://")
    r = httpx.post(clear, headers={"Origin": url, "Sec-Fetch-Site": "same-origin"})
    assert r.status_code == 200 and len(commands) == before + 1, r.text
    assert httpx.get(f"{url}/api/robots", headers={"Host": f"localhost:{own.split(':')[1]}"}
                     ).status_code == 200

    async def socket(origin: str) -> str:
        async with websockets.connect(f"ws://{own}/ws", origin=origin) as ws:
            return json.loads(await ws.recv())["type"]

    assert asyncio.run(socket(url)) == "hello"
    with pytest.raises(websockets.exceptions.InvalidStatus):
        asyncio.run(socket("http://evil.example"))


def test_an_unknown_scenario_is_a_409_naming_the_shipped_ones(stack):
    url, _, _ = stack
    r = httpx.post(f"{url}/api/robots/arm0/cmd/scenario", json={"name": "nope"})
    assert r.status_code == 409, r.text
    assert "unknown scenario 'nope': give a shipped one ['cartesian_square', 'free_motion', " \
        "'paper'], random:SEED, or a .toml / .yaml file" in r.json()["detail"], r.text


def test_commands_to_unknown_robots_are_refused(stack):
    url, _, _ = stack
    r = httpx.post(f"{url}/api/robots/ghost/cmd/reset", json={})
    assert r.status_code == 404 and "ghost" in r.json()["detail"]


def test_token_is_enforced_on_controls_only():
    zport = free_port()
    with _dashboard(zport, token=TOKEN) as server:
        session = zenoh.open(explicit_config(connect=[f"tcp/127.0.0.1:{zport}"]))
        robot = SyntheticRobot(session)
        sim = session.liveliness().declare_token("nullguard/service/sim/arm0")  # a sim's
        try:
            wait_until(lambda: robot.sample() > 0 and _robots(server.url) == ["arm0"], 10)
            url = f"{server.url}/api/robots/arm0/cmd/error"
            assert httpx.post(url, json={"percent": 1}).status_code == 401
            # refused before its body is read: neither parsed (a 422) nor taken in (a 413)
            for body in (b"not json", b"[" + b"0," * 100_000 + b"0]"):
                r = httpx.post(url, content=body, headers={"content-type": "application/json"})
                assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer", r.text
            assert httpx.post(url, json={"percent": 1},
                              headers={"Authorization": "Bearer wrong-token"}).status_code == 401
            ok = httpx.post(url, json={"percent": 1}, headers={"Authorization": f"Bearer {TOKEN}"})
            assert ok.status_code == 200
            ok = httpx.post(url, json={"percent": 1}, headers={"X-Nullguard-Token": TOKEN})
            assert ok.status_code == 200
            # with the token, another origin (a proxy's name) is no cross-site risk: a page
            # of another site cannot add the header
            ok = httpx.post(url, json={"percent": 1}, headers={
                "X-Nullguard-Token": TOKEN, "Origin": "https://robots.example"})
            assert ok.status_code == 200, ok.text
            # reads stay open, and the page learns that controls need the token
            assert httpx.get(f"{server.url}/api/robots").status_code == 200
            assert httpx.get(f"{server.url}/api/config").json()["auth_required"] is True
        finally:
            sim.undeclare()
            robot.close()
            session.close()


def test_binding_beyond_loopback_needs_a_token():
    with pytest.raises(ConfigError, match="token"):
        check_bind("0.0.0.0", None)
    with pytest.raises(ConfigError, match="token"):
        create_app(DashboardOptions(open_session=lambda: None, host="192.168.1.20"))
    with pytest.raises(ConfigError, match="8 characters"):
        check_bind("0.0.0.0", "short")
    check_bind("0.0.0.0", TOKEN)
    check_bind("127.0.0.1", None)
    check_bind("::1", None)


def test_garbage_on_the_wire_is_counted_and_dropped(stack):
    url, robot, _ = stack
    before = httpx.get(f"{url}/api/health").json()["decode_errors"]
    n_before = httpx.get(f"{url}/api/robots/arm0/alerts").json()
    for topic, payload in [("index", b"{not json"), ("index", b'{"tau_ext": "x", "s": []}'),
                           ("alert", b'{"schema_version": 1, "level": "boom"}'),
                           ("state", b"NaN"), ("status", b"[]")]:
        robot.pubs[topic].put(payload)
    robot.sample()  # a good sample after the bad state: the lazy state parse keeps it
    wait_until(lambda: httpx.get(f"{url}/api/health").json()["decode_errors"] >= before + 4, 5)
    assert httpx.get(f"{url}/api/robots/arm0/alerts").json() == n_before
    status = httpx.get(f"{url}/api/robots/arm0/status")
    assert status.status_code == 200 and status.json()["score"] is not None


def test_public_names_resolve():
    import server

    for name in server.__all__:
        assert getattr(server, name) is not None, name


def test_detectability_now(stack):
    """Per link and world axis at the newest state, from the robot's own URDF (Pinocchio)."""
    url, _, _ = stack
    r = httpx.get(f"{url}/api/robots/arm0/detectability", timeout=30)
    assert r.status_code == 200, r.text
    d = r.json()
    assert d["links"][0] == "lbr_iiwa_link_1" and d["axes"] == ["x", "y", "z"]
    fr = d["fractions"]
    assert len(fr) == len(d["links"]) and all(0.0 <= x <= 1.0 + 1e-9 for row in fr for x in row)
    assert d["null_dim"] == 1  # 7 joints, full 6-D task wrench
    # the base joint's link cannot be seen (its torque is all task-space), the elbow can
    assert max(d["gains_nm_per_n"][0]) < 1e-6 < max(d["gains_nm_per_n"][3])
    assert len(d["link_origins_world"]) == len(d["links"])
    assert httpx.get(f"{url}/api/robots/ghost/detectability").status_code == 404


def test_a_shipped_scenario_of_another_robot_is_a_409():
    """The shipped scenarios are the iiwa's: on another robot the simulator refused them
    while the endpoint answered 200. random:SEED (made for the robot) and a file only the
    simulator can read pass to it."""
    from server.api import urdf_links
    from server.schemas import ScenarioBody
    from server.testing import IIWA_JOINTS, info_message

    iiwa_links = urdf_links(info_message()["urdf"])
    xarm = [f"joint{i}" for i in range(1, 8)], [f"link{i}" for i in range(1, 8)]
    for name in ("paper", "free_motion", "cartesian_square"):
        assert ScenarioBody(name=name).misfits(IIWA_JOINTS, iiwa_links) == [], name
        (field, why), = ScenarioBody(name=name).misfits(*xarm)
        assert field == "name" and f"scenario {name!r} is iiwa's" in why, why
        assert "random:SEED makes one for this robot" in why
    assert ScenarioBody(name="paper").misfits(*xarm)[0][1].startswith(
        "scenario 'paper' is iiwa's: it pushes ['lbr_iiwa_link_")
    for name in ("random:3", "my_scenario.toml"):
        assert ScenarioBody(name=name).misfits(*xarm) == []
    assert ScenarioBody(name="paper").misfits([], []) == []  # nothing known yet: the sim judges


def test_links_a_collision_can_be_injected_on_are_those_a_joint_moves():
    """A tool fixed to the last link moves with it (it was refused with 409, though the sim
    and the detectability table take it); the base and a link fixed to it do not."""
    from server.api import urdf_links

    urdf = ('<robot name="r"><link name="base"/><link name="plate"/><link name="l1"/>'
            '<link name="l2"/><link name="tool"/><link name="tip"/>'
            '<joint name="p" type="fixed"><parent link="base"/><child link="plate"/></joint>'
            '<joint name="j1" type="revolute"><parent link="plate"/><child link="l1"/></joint>'
            '<joint name="j2" type="continuous"><parent link="l1"/><child link="l2"/></joint>'
            '<joint name="t" type="fixed"><parent link="l2"/><child link="tool"/></joint>'
            '<joint name="u" type="fixed"><parent link="tool"/><child link="tip"/></joint>'
            '</robot>')
    assert urdf_links(urdf) == ["l1", "l2", "tool", "tip"]
    assert urdf_links("not xml") == []


def test_a_token_on_the_command_line_is_said_to_be_readable_by_every_user(caplog):
    import argparse

    from server.commands import _say_a_token_flag

    with caplog.at_level("WARNING", logger="server.commands"):
        _say_a_token_flag(argparse.Namespace(token=None))  # NULLGUARD_TOKEN, or none
        assert caplog.text == ""
        _say_a_token_flag(argparse.Namespace(token="t" * 12))
    assert "--token can be read by every user of this machine (ps, /proc/<pid>/cmdline): " \
        "give it as NULLGUARD_TOKEN" in caplog.text
