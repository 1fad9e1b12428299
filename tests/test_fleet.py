"""The fleet view: `GET /api/fleet` and web/fleet.html in a real headless Chromium, against a
real dashboard (uvicorn + Zenoh) and 50 synthetic robots on real Zenoh. Monitor tokens are
declared by this test's session as detectors would (`<prefix>/robot/<id>/monitor/<det>`)."""

from __future__ import annotations

import asyncio
import json
import os
import threading
import time
from pathlib import Path

import httpx
import pytest
import websockets
import zenoh

from detector.transport import Keys, explicit_config
from server.testing import SyntheticRobot, fresh_dashboard, wait_until

N = 50
UNMONITORED = {"arm48", "arm49"}
COLLIDING = "arm7"
HUNG = "arm47"  # its detector's token lives, but no index or summary comes: state only
QUIET: set[str] = set()  # robots whose index stops from a moment of a test on
CHROMIUM = "/usr/bin/chromium"
ARTIFACTS = Path(__file__).resolve().parent.parent / "artifacts"


@pytest.fixture(scope="module")
def fleet():
    """(base url, session, tokens by (robot, detector)) with N robots streaming at 20 Hz;
    the dashboard takes a robot at full rate while somebody views it (--full-rate-views)."""
    _, dashboard, listen = fresh_dashboard(full_rate_views=True)
    with dashboard as server:
        session = zenoh.open(explicit_config(connect=[listen]))
        keys = Keys()
        robots = [SyntheticRobot(session, f"arm{i}") for i in range(N)]
        tokens = {}
        for i, r in enumerate(robots):
            rid = r.base.rsplit("/", 1)[1]
            if rid in UNMONITORED:
                continue
            dets = ["det-a", "det-b"] if i % 2 == 0 else ["det-b"]
            for d in dets:
                tokens[(rid, d)] = session.liveliness().declare_token(keys.monitor(rid, d))
        stop = threading.Event()

        def stream() -> None:
            while not stop.is_set():
                for r in robots:
                    rid = r.base.rsplit("/", 1)[1]
                    r.sample(collision=rid == COLLIDING, index=rid != HUNG and rid not in QUIET)
                time.sleep(0.05)

        thread = threading.Thread(target=stream, daemon=True)
        thread.start()
        robots[7].alert("start")
        try:
            wait_until(lambda: len(_rows(server.url)) == N
                       and all(r["score"] is not None for r in _rows(server.url)
                               if r["id"] != HUNG), 20)
            yield server.url, session, tokens
        finally:
            stop.set()
            thread.join(5)
            for t in tokens.values():
                t.undeclare()
            for r in robots:
                r.close()
            session.close()


def _rows(base: str) -> list[dict]:
    return httpx.get(f"{base}/api/fleet", timeout=5).json()["robots"]


def test_fleet_endpoint_lists_every_robot_with_its_monitor(fleet):
    base, _, _ = fleet
    t0 = time.perf_counter()
    r = httpx.get(f"{base}/api/fleet", timeout=5)
    elapsed = time.perf_counter() - t0
    rows = {row["id"]: row for row in r.json()["robots"]}
    assert len(rows) == N and len(r.content) < 40_000 and elapsed < 1.0
    assert rows["arm0"]["monitored_by"] == "det-a" and rows["arm0"]["monitors"] == ["det-a",
                                                                                     "det-b"]
    assert rows["arm1"]["monitored_by"] == "det-b"
    assert all(rows[u]["monitored_by"] is None and rows[u]["monitors"] == []
               and rows[u]["monitored"] is False for u in UNMONITORED)
    assert rows["arm0"]["monitored"] is True and rows["arm0"]["monitor_reason"] is None
    assert rows[COLLIDING]["collision"] is True and rows["arm1"]["collision"] is False
    row = rows["arm3"]
    assert row["name"] is None or row["name"] == "iiwa"
    assert row["threshold"] == 3.0 and row["latency_s"] == pytest.approx(3e-4)
    assert 0 <= row["age_s"] < 2.0 and row["alerts"] == 0 and rows[COLLIDING]["alerts"] == 1
    # 50 robots, nobody viewing one: the rows come from the detectors' summaries; at full
    # rate only the hung detector's robot, probed (and, for a few seconds after the start,
    # a robot whose state came before its first summary)
    wait_until(lambda: set(_full_rate(base)) <= {HUNG}, 10)


def test_a_hung_detector_of_a_robot_nobody_views_is_found_by_probing_its_state(fleet):
    """arm47's token lives but no index or summary comes; the dashboard does not take its
    state (50 robots, nobody viewing): monitoring takes it for a while, finds it flowing,
    says NOT MONITORED, and keeps saying it (no flapping when the probe would end)."""
    base, _, _ = fleet

    def status() -> dict:
        r = httpx.get(f"{base}/api/robots/{HUNG}/status", timeout=5)
        return r.json() if r.status_code == 200 else {}

    wait_until(lambda: status().get("monitored") is False, 10)
    assert "state flows but no index" in status()["monitor_reason"]
    deadline = time.monotonic() + 5.0  # longer than one probe (monitoring.PROBE_S)
    while time.monotonic() < deadline:
        assert status()["monitored"] is False
        time.sleep(0.25)
    assert HUNG in _full_rate(base)


def _full_rate(base: str) -> list[str]:
    return httpx.get(f"{base}/api/fleet", timeout=5).json()["full_rate"]


def test_a_robot_is_taken_at_full_rate_while_its_live_stream_is_open(fleet):
    """The page's WebSocket for one robot: the dashboard subscribes to that robot's 1 kHz
    state and index (its traces and ring fill), and lets go when the socket closes."""
    base, _, _ = fleet

    async def watch() -> tuple[list[str], int]:
        async with websockets.connect(base.replace("http", "ws") + "/ws?robot=arm5") as ws:
            assert json.loads(await ws.recv())["robot"] == "arm5"
            deadline = time.monotonic() + 10
            while "arm5" not in _full_rate(base) and time.monotonic() < deadline:
                await asyncio.sleep(0.1)
            during = _full_rate(base)
            traces = httpx.get(f"{base}/api/robots/arm5/traces?seconds=60", timeout=5).json()
            return during, len(traces["rows"])

    def rows_of(robot: str) -> int:
        return len(httpx.get(f"{base}/api/robots/{robot}/traces?seconds=600",
                             timeout=5).json()["rows"])

    during, rows = asyncio.run(watch())
    assert set(during) - {HUNG} == {"arm5"} and rows > 0
    wait_until(lambda: "arm5" not in _full_rate(base), 5)
    # neither arm6 (nobody viewed it) nor arm5 (no longer viewed) fills its full-rate ring,
    # at 20 samples/s streamed
    before = [rows_of("arm5"), rows_of("arm6")]
    time.sleep(1.0)
    assert [rows_of("arm5"), rows_of("arm6")] == before


@pytest.mark.browser
def test_fleet_page_in_chromium(fleet):
    if not os.access(CHROMIUM, os.X_OK):
        pytest.skip(f"{CHROMIUM} not installed")
    from playwright.sync_api import sync_playwright

    base, _, tokens = fleet
    errors: list[str] = []
    sockets: list[str] = []
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM,
                                     args=["--headless", "--no-sandbox", "--disable-gpu"])
        try:
            page = browser.new_page(viewport={"width": 1400, "height": 900})
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.on("websocket", lambda ws: sockets.append(ws.url))
            page.goto(base + "/fleet.html")
            page.wait_for_function(f"window.ngFleet.robots === {N}", timeout=20_000)
            cards = page.locator(".robot-card")
            assert cards.count() == N
            # the two without a token, and the hung detector's robot (its token lives)
            page.wait_for_function(
                f"document.querySelectorAll('.robot-card.unmonitored').length === "
                f"{len(UNMONITORED) + 1}", timeout=10_000)
            assert page.locator("#fleet-unmonitored").inner_text() == "3 not monitored"
            assert "NOT MONITORED" in page.locator(f'[data-robot="{HUNG}"]').inner_text()
            assert "NOT MONITORED" in page.locator('[data-robot="arm48"]').inner_text()
            card0 = page.locator('[data-robot="arm0"]')
            assert "monitored by det-a +1 standby" in card0.inner_text()
            ARTIFACTS.mkdir(exist_ok=True)
            page.screenshot(path=str(ARTIFACTS / "e2e_fleet.png"), timeout=30_000)
            colliding = page.locator(f'[data-robot="{COLLIDING}"]')
            assert "collision" in (colliding.get_attribute("class") or "")
            assert "COLLISION" in colliding.inner_text()
            # the active detector of arm0 goes away: the card follows within a couple of polls
            tokens.pop(("arm0", "det-a")).undeclare()
            page.wait_for_function(
                "document.querySelector('[data-robot=\"arm0\"] .by').textContent"
                " === 'monitored by det-b'", timeout=5_000)
            page.fill("#fleet-filter", "arm4")  # arm4, arm40..arm49
            assert page.locator(".robot-card:visible").count() == 11
            polls = page.evaluate("window.ngFleet.polls")
            assert not sockets, f"the fleet page opened a stream: {sockets}"
            page.locator('[data-robot="arm42"]').click()
            page.wait_for_url("**/?robot=arm42", timeout=10_000)
        finally:
            browser.close()
    assert polls >= 2 and not errors, errors


def test_a_robot_whose_index_stops_shows_no_score(fleet):
    """The row kept the last score of a detector that had died (its index gone, the state
    still flowing), as if it were the robot's now: after 1 s without an index its score,
    contact and latency are null, its threshold stays, and `index_age_s` says since when."""
    from server.fleet import INDEX_STALE_S

    base, _, _ = fleet
    row = next(r for r in _rows(base) if r["id"] == "arm9")
    assert row["score"] is not None and row["index_age_s"] < INDEX_STALE_S
    QUIET.add("arm9")
    try:
        wait_until(lambda: next(r for r in _rows(base) if r["id"] == "arm9")["score"] is None,
                   5)
        row = next(r for r in _rows(base) if r["id"] == "arm9")
        assert row["contact"] is None and row["latency_s"] is None
        assert row["threshold"] == 3.0 and row["index_age_s"] > INDEX_STALE_S
        assert row["age_s"] < INDEX_STALE_S  # its state still comes
    finally:
        QUIET.discard("arm9")
    wait_until(lambda: next(r for r in _rows(base) if r["id"] == "arm9")["score"] is not None,
               5)
