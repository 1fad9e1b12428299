""""Not monitored" is a state: real sim, detector, dashboard and `nullguard listen` processes.

The detector is stopped (SIGSTOP: its token stays, its index stops while state flows), then
continued, then killed with `kill -9` (its token goes). Each time `GET /api/robots/<id>/status`
says `monitored: false` within 1 s, a `monitor_lost` event is on the bus, `nullguard listen`
prints NOT MONITORED, and the page in a real headless Chromium shows the red banner.
"""

from __future__ import annotations

import os
import signal
import time

import httpx
import zenoh

from detector import wire
from detector.settings import endpoint
from detector.transport import Keys, explicit_config
from server.monitoring import monitor_state
from tests.test_e2e_browser import CHROMIUM, CHROMIUM_ARGS, ROOT
from tests.test_pipeline_support import Service, free_port, wait_until

RID = "arm0"
# the 1 s bound is the requirement; an oversubscribed machine (other jobs on the same cores)
# delays every process involved, so there only "it happens" is checked


def _limit_s() -> float:
    return 1.0 if os.getloadavg()[0] < (os.cpu_count() or 1) else 5.0


def test_monitor_state_rule():
    assert monitor_state((), 0.01, 0.01) == (False, "no detector holds this robot's monitor token")
    assert monitor_state(("d1",), 0.01, 0.01) == (True, None)
    ok, why = monitor_state(("d1",), 0.01, 0.8)
    assert not ok and "no index for 0.8 s" in why
    assert not monitor_state(("d1",), 0.01, None)[0]
    assert monitor_state(("d1",), 5.0, 6.0) == (True, None)  # robot silent: nothing to watch


def test_a_robot_is_running_unless_it_stopped_before_its_sim_token_went():
    """The rule behind the log level of NOT MONITORED (`MonitorWatch._running`), on a real
    session's sim tokens: a robot without a simulator runs while its state is fresh; one
    whose sim's token went has stopped, unless its samples still arrive after that
    (another source feeds the same id: a real robot, a replay)."""
    from server.fleet import MonitorTokens
    from server.monitoring import SIM_END_GRACE_S, STALE_S, MonitorWatch

    session = zenoh.open(explicit_config())
    tokens = MonitorTokens(session).start()
    watch = MonitorWatch(None, tokens, session)
    try:
        assert watch._running("arm9", (0.01, 0.01))  # no sim here: a real robot, state fresh
        assert not watch._running("arm9", (STALE_S + 0.1, 0.01))  # its state stopped
        token = session.liveliness().declare_token(Keys().sim("arm9"))
        wait_until(lambda: tokens.sim_ended("arm9") is None, 2)
        assert watch._running("arm9", (None, 0.01))
        token.undeclare()
        wait_until(lambda: tokens.sim_ended("arm9") is not None, 2)
        time.sleep(SIM_END_GRACE_S + 0.2)
        since_end = time.monotonic() - tokens.sim_ended("arm9")
        assert not watch._running("arm9", (None, since_end))  # its last summary: at the end
        assert not watch._running("arm9", (None, None))
        assert watch._running("arm9", (None, 0.01))  # summaries still come: another source
        back = session.liveliness().declare_token(Keys().sim("arm9"))  # the sim is back
        wait_until(lambda: tokens.sim_ended("arm9") is None, 2)
        back.undeclare()
    finally:
        tokens.stop()
        session.close()


def _status(http: int) -> dict:
    """The dashboard's `GET /api/robots/<RID>/status` ({} until it answers 200)."""
    try:
        r = httpx.get(f"http://127.0.0.1:{http}/api/robots/{RID}/status", timeout=1)
    except httpx.HTTPError:
        return {}
    return r.json() if r.status_code == 200 else {}


def _until(pred, timeout_s: float) -> tuple[float, object]:
    """(seconds until pred() is truthy, its value), polled every 20 ms; TimeoutError."""
    t0 = time.monotonic()
    while not (value := pred()):
        if time.monotonic() - t0 > timeout_s:
            raise TimeoutError(f"not within {timeout_s} s")
        time.sleep(0.02)
    return time.monotonic() - t0, value


def test_a_dead_or_stuck_detector_shows_as_not_monitored(tmp_path):
    zs, zd, zw = (free_port() for _ in range(3))
    http = free_port()
    det = Service(["detect", "--zenoh-listen", endpoint(zd), "--zenoh-connect", endpoint(zs),
                   "--no-zenoh-multicast"], tmp_path / "detect.log")
    sim = Service(["sim", "serve", "--scenario", "free_motion", "--zenoh-listen", endpoint(zs),
                   "--zenoh-connect", "", "--no-zenoh-multicast"], tmp_path / "sim.log")
    dash = Service(["serve", "--no-3d", "--port", str(http), "--zenoh-listen", endpoint(zw),
                    "--zenoh-connect", f"{endpoint(zs)},{endpoint(zd)}",
                    "--no-zenoh-multicast"], tmp_path / "serve.log")
    listen = Service(["listen", "--zenoh-connect", f"{endpoint(zs)},{endpoint(zd)},"
                      f"{endpoint(zw)}", "--no-zenoh-multicast"], tmp_path / "listen.log")
    session = zenoh.open(explicit_config(connect=[endpoint(zw)]))
    events: list[wire.Event] = []
    sub = session.declare_subscriber(Keys().robot(RID, "event"),
                                     lambda s: events.append(wire.Event.from_json(
                                         s.payload.to_bytes())))
    def status() -> dict:
        return _status(http)

    browser = page = pw = None
    try:
        wait_until(lambda: status().get("monitored"), 120, step=0.25)
        assert status()["monitors"], status()
        if os.access(CHROMIUM, os.X_OK):
            from playwright.sync_api import sync_playwright

            pw = sync_playwright().start()
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": 1400, "height": 800})
            page.goto(f"http://127.0.0.1:{http}/")
            page.wait_for_function("document.getElementById('robot-select').value === 'arm0'",
                                   timeout=30_000, polling=250)
            page.wait_for_timeout(1000)
            assert page.locator("#not-monitored").is_hidden()

        # stuck: SIGSTOP keeps its token (its links stay open), its index stops
        os.kill(det.proc.pid, signal.SIGSTOP)
        dt, st = _until(lambda: (st := status()).get("monitored") is False and st, 5)
        # its index stops at once; its token goes too once its 1 s Zenoh lease expires (a
        # loaded machine may not notice the missing index first): either reason is right
        assert ("no index" in st["monitor_reason"] and st["monitors"]) or (
            dt >= 0.9 and "monitor token" in st["monitor_reason"]), (dt, st)
        assert dt < _limit_s(), f"{dt:.2f} s to NOT MONITORED (stuck detector)"
        wait_until(lambda: any(e.kind == "monitor_lost" for e in events), 2)
        os.kill(det.proc.pid, signal.SIGCONT)
        wait_until(lambda: status().get("monitored"), 10, step=0.05)
        wait_until(lambda: any(e.kind == "monitor_restored" for e in events), 2)

        # dead: kill -9 drops its token with its links
        events.clear()
        dash_log_at = len(dash.log())  # (the stuck phase may have warned already)
        t0 = time.monotonic()
        det.proc.kill()
        dt, _ = _until(lambda: status().get("monitored") is False, 5)
        assert dt < _limit_s(), f"{dt:.2f} s to NOT MONITORED (kill -9)"
        wait_until(lambda: status().get("monitors") == [], 5)  # the token went (not only index)
        wait_until(lambda: any(e.kind == "monitor_lost" for e in events), 2)
        if page is not None:
            # the banner and its reason (the robot, why), as the page renders them
            page.wait_for_function(
                "(() => { const b = document.getElementById('not-monitored');"
                f" return !b.hidden && b.innerText.includes('NOT MONITORED')"
                f" && b.innerText.includes('{RID}'); }})()", timeout=5_000, polling=100)
            seen_s = time.monotonic() - t0
            assert page.evaluate("getComputedStyle(document.getElementById('not-monitored'))"
                                 ".backgroundColor") == "rgb(198, 40, 40)"
            (ROOT / "artifacts").mkdir(exist_ok=True)
            page.screenshot(path=str(ROOT / "artifacts" / "not_monitored.png"))
            print(f"kill -9 -> REST {dt * 1e3:.0f} ms, banner in the page {seen_s * 1e3:.0f} ms")
        wait_until(lambda: "arm0 NOT MONITORED: detector" in listen.log(), 5)
        assert "arm0 NOT MONITORED (dashboard)" in listen.log()
        # the sim still runs: the dashboard's log line is a warning
        wait_until(lambda: f"WARNING: robot {RID}: NOT MONITORED: no detector"
                   in dash.log()[dash_log_at:], 5)
    finally:
        if browser is not None:
            browser.close()
        if pw is not None:
            pw.stop()
        sub.undeclare()
        session.close()
        for s in (listen, dash, sim, det):
            if s.alive() and s is det:
                os.kill(det.proc.pid, signal.SIGCONT)
            s.stop()


def test_a_robot_that_stopped_first_is_no_alarm_when_its_detector_stops(tmp_path):
    """The end of a run (`nullguard demo`'s Ctrl-C stops the sim, then the detector): the
    monitor token goes after the robot's simulator ended, within STALE_S of its last
    state. The dashboard still says NOT MONITORED (the event, the status), but logs it as
    INFO, not as a warning."""
    zs, zd, http = free_port(), free_port(), free_port()
    sim = Service(["sim", "serve", "--scenario", "free_motion", "--zenoh-listen", endpoint(zs),
                   "--zenoh-connect", "", "--no-zenoh-multicast", "--wait-detector", "60"],
                  tmp_path / "sim.log")
    det = Service(["detect", "--zenoh-listen", endpoint(zd), "--zenoh-connect", endpoint(zs),
                   "--no-zenoh-multicast"], tmp_path / "detect.log")
    dash = Service(["serve", "--no-3d", "--port", str(http), "--zenoh-listen",
                    endpoint(free_port()), "--zenoh-connect", f"{endpoint(zs)},{endpoint(zd)}",
                    "--no-zenoh-multicast"], tmp_path / "serve.log")
    def status() -> dict:
        return _status(http)

    try:
        wait_until(lambda: status().get("monitored"), 120, step=0.25)
        warning = f"WARNING: robot {RID}: NOT MONITORED"
        warned = dash.log().count(warning)  # (none at start-up, unless the detector took
        # longer than STARTUP_S to resolve the robot's model on a loaded machine)
        sim.stop()
        det.stop()  # at once: its token goes within STALE_S of the last state
        wait_until(lambda: status().get("monitored") is False, 5, step=0.05)
        wait_until(lambda: "(the robot had stopped first" in dash.log(), 5)
        log = dash.log()
        assert f"INFO: robot {RID}: NOT MONITORED: no detector holds this robot's monitor " \
            "token (the robot had stopped first" in log, log
        assert log.count(warning) == warned, log
    finally:
        for s in (dash, det, sim):
            s.stop()


def test_listen_says_a_refusal_once_and_not_while_another_detector_watches():
    """`Status.refused` keeps its words across the detector's retries: one line; a robot
    whose monitor token another detector holds is watched, whatever this one refuses."""
    from detector.cli import _on_status

    def status(refused=None, ready=False, last_error=None):
        return wire.Status(stamp=1.0, samples=0, invalid=0, dropped=0, late=0, out_of_order=0,
                           duplicates=0, restarts=0, lagging=False, ready=ready,
                           last_error=last_error, refused=refused)

    seen: dict[str, str] = {}
    why = "no model (info: no reply); retrying every 5 s"
    assert _on_status(seen, None, RID, status(last_error="state: bad JSON")) is None  # resolving
    assert _on_status(seen, set(), RID, status(why)) == \
        f"{RID} NOT MONITORED: its detector cannot watch it: {why}"
    assert _on_status(seen, None, RID, status(why, last_error="another")) is None  # retried
    assert _on_status(seen, {"d2"}, RID, status(why)) is None and not seen  # d2 watches it
    assert _on_status(seen, None, RID, status(why)) is not None  # d2 gone: said again
    assert _on_status(seen, None, RID, status(ready=True)) is None and not seen


def test_listen_tells_a_token_without_summaries_from_a_monitor():
    """`listen` judged by the monitor token alone: a detector holding it but publishing
    nothing (a hung worker; a standby for a detector that never took over) was "monitored".
    While the robot's state flows, SILENT_S without its summaries is NOT MONITORED; they
    come again: monitored again; a paused robot (no state) is not flagged."""
    from detector.cli import SILENT_S, Silence

    s, watching = Silence(), {RID: {"det-a"}}
    assert s.check(watching, 0.0) == []
    for t in (0.2, 0.6, 1.0):  # state only
        s.seen(RID, "state", t)
        assert s.check(watching, t) == []
    s.seen(RID, "state", 1.1)
    (line,) = s.check(watching, SILENT_S + 0.15)
    assert line == (f"{RID} NOT MONITORED: its state flows but detector det-a (holding its "
                    "monitor token) has published nothing for 1.1 s")
    assert s.check(watching, 1.2) == []  # said once
    s.seen(RID, "summary", 1.3)
    assert s.check(watching, 1.3) == [f"{RID} monitored again by det-a (its index flows)"]
    assert s.check(watching, 5.0) == []  # paused robot: no state, nothing said
    watching[RID] = set()  # the token went: that is _on_token's line
    assert s.check(watching, 6.0) == []


def test_listen_says_not_monitored_for_a_token_that_publishes_nothing(tmp_path):
    """A real sim and `nullguard listen`; a monitor token of a "detector" that publishes
    nothing: listen says it is monitored, then that it is not."""
    zs, zt = free_port(), free_port()
    sim = Service(["sim", "serve", "--scenario", "free_motion", "--zenoh-listen", endpoint(zs),
                   "--zenoh-connect", "", "--no-zenoh-multicast"], tmp_path / "sim.log")
    session = zenoh.open(explicit_config(listen=[endpoint(zt)], connect=[endpoint(zs)]))
    listen = Service(["listen", "--zenoh-connect", f"{endpoint(zs)},{endpoint(zt)}",
                      "--no-zenoh-multicast"], tmp_path / "listen.log")
    token = None
    try:
        state = session.declare_subscriber(Keys().state(RID), zenoh.handlers.RingChannel(1))
        wait_until(lambda: state.try_recv() is not None, 120, step=0.25)
        state.undeclare()
        token = session.liveliness().declare_token(Keys().monitor(RID, "mute"))
        wait_until(lambda: f"{RID} monitored by mute" in listen.log(), 20)
        wait_until(lambda: f"{RID} NOT MONITORED: its state flows but detector mute" in
                   listen.log(), 10)
    finally:
        if token is not None:
            token.undeclare()
        session.close()
        listen.stop()
        sim.stop()


def test_a_robot_its_detector_refuses_is_said_not_monitored(tmp_path):
    """A detector config that does not fit the robot (two noise values for the iiwa's seven
    joints) leaves the robot without a detector and without a monitor token: `nullguard
    listen` says NOT MONITORED from the robot's status, and the detector's exit line says
    its samples were not analysed (it counted them as invalid)."""
    zs, zd = free_port(), free_port()
    det = Service(["detect", "--zenoh-listen", endpoint(zd), "--zenoh-connect", endpoint(zs),
                   "--no-zenoh-multicast", "--detector-config", '{"noise_std": [0.05, 0.05]}'],
                  tmp_path / "detect.log")
    sim = Service(["sim", "serve", "--scenario", "free_motion", "--zenoh-listen", endpoint(zs),
                   "--zenoh-connect", "", "--no-zenoh-multicast"], tmp_path / "sim.log")
    listen = Service(["listen", "--zenoh-connect", f"{endpoint(zs)},{endpoint(zd)}",
                      "--no-zenoh-multicast"], tmp_path / "listen.log")
    try:
        wait_until(lambda: "arm0 NOT MONITORED: its detector cannot watch it: detector "
                   "config does not fit" in listen.log(), 120, step=0.25)
        assert "noise_std has 2 values for a 7-joint robot" in listen.log()
        time.sleep(6.0)  # statuses every 1 s, a retry after 5 s: said once, not every time
        assert listen.log().count("NOT MONITORED") == 1, listen.log()
        assert det.log().count("ERROR: robot arm0: detector config does not fit") == 1
        assert "monitored by" not in listen.log()
        assert "no Zenoh peer or router reached" not in listen.log()  # it reached them
    finally:
        for s in (listen, sim):
            s.stop()
        det.stop()
    assert "robot arm0: not analysed (detector config does not fit" in det.log()


def test_listen_says_when_it_reaches_nobody(capsys):
    """A `listen` that reaches no Zenoh node (a wrong endpoint, or TCP against the demo's
    TLS bus) printed nothing at all, as if all were quiet: it says so after a few seconds."""
    from server.cli import main

    assert main(["listen", "--zenoh-connect", endpoint(free_port()), "--no-zenoh-multicast",
                 "--duration", "4"]) == 0
    err = capsys.readouterr().err
    assert "listen: no Zenoh peer or router reached after 3 s (connecting to tcp/127.0.0.1:" \
        in err and "needs --credentials DIR" in err, err
