"""End to end in a real headless Chromium: the real simulator, detector and dashboard processes.

`nullguard sim serve` (a collision-free copy of the paper scenario, so that the only collision
is the one we inject), `nullguard detect` and `nullguard serve` run as separate processes on
free loopback ports (explicit Zenoh endpoints, no multicast). Playwright drives Debian's
/usr/bin/chromium: the page loads, the Viser canvas renders (SwiftShader WebGL), the traces
update, a collision injected from the page's controls shows up in the alert log within one
second, and a screenshot lands in artifacts/.
"""

from __future__ import annotations

import contextlib
import os
import re
import subprocess
import sys
from pathlib import Path

import httpx
import pytest

from server.testing import free_port, wait_until

pytestmark = pytest.mark.browser

ROOT = Path(__file__).resolve().parent.parent
ARTIFACTS = ROOT / "artifacts"
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]


def _quiet_scenario(tmp: Path) -> Path:
    """The paper scenario without its scripted collisions and F_e, for two minutes (YAML)."""
    import tomllib

    import yaml

    from sim.scenario import scenario_dir

    data = tomllib.loads((scenario_dir() / "paper.toml").read_text())
    data.pop("collisions", None)
    data.pop("wrench", None)
    data.update(name="quiet", duration_s=120.0)
    path = tmp / "quiet.yaml"
    path.write_text(yaml.safe_dump(data))
    return path


@pytest.fixture(scope="module")
def live_stack(tmp_path_factory):
    if not os.access(CHROMIUM, os.X_OK):
        pytest.skip(f"{CHROMIUM} not installed")
    tmp = tmp_path_factory.mktemp("e2e")
    scenario = _quiet_scenario(tmp)
    zs, zd, zw = (f"tcp/127.0.0.1:{free_port()}" for _ in range(3))
    port, vport = free_port(), free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("NULLGUARD_")}
    env["PYTHONUNBUFFERED"] = "1"
    cli = [sys.executable, "-m", "server.cli"]
    plan = {
        "sim": [*cli, "sim", "serve", "--scenario", str(scenario), "--zenoh-listen", zs,
                "--zenoh-connect", ""],
        "detect": [*cli, "detect", "--zenoh-listen", zd, "--zenoh-connect", zs],
        "serve": [*cli, "serve", "--port", str(port), "--viser-port", str(vport),
                  "--zenoh-listen", zw, "--zenoh-connect", f"{zs},{zd}"],
    }
    procs = {}
    logs = {}
    try:
        for name, argv in plan.items():
            logs[name] = (tmp / f"{name}.log").open("w")
            procs[name] = subprocess.Popen(argv, env=env, stdout=logs[name],
                                           stderr=subprocess.STDOUT, cwd=ROOT)
        base = f"http://127.0.0.1:{port}"

        def ready() -> bool:
            for name, p in procs.items():
                if p.poll() is not None:
                    raise RuntimeError(f"{name} exited: {(tmp / f'{name}.log').read_text()}")
            try:
                robots = httpx.get(f"{base}/api/robots", timeout=1).json()
            except httpx.HTTPError:
                return False
            return bool(robots) and robots[0]["received"].get("index", 0) > 500

        wait_until(ready, 60, 0.25)
        yield base
    finally:
        for p in reversed(list(procs.values())):
            if p.poll() is None:
                p.terminate()
        for p in procs.values():
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for f in logs.values():
            f.close()


def test_page_shows_arm_traces_and_an_injected_collision(live_stack):
    from playwright.sync_api import sync_playwright

    base = live_stack
    ARTIFACTS.mkdir(exist_ok=True)
    errors: list[str] = []
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 1600, "height": 900})
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(base + "/?dpr=0.6")  # software WebGL: keep the 3D view cheap
            try:
                _drive(page)
            except Exception:
                with contextlib.suppress(Exception):  # keep the original error
                    page.screenshot(path=str(ARTIFACTS / "e2e_failure.png"), timeout=20_000)
                raise
        finally:
            browser.close()
    assert not errors, errors


def _drive(page) -> None:
    """The checks, in the order a user would see things."""

    # the 3D view: Viser's WebGL canvas inside the iframe, with a real size
    big_canvas = ("Array.from(document.querySelectorAll('canvas'))"
                  ".some(c => c.width > 200 && c.height > 200)")
    viser = page.frame_locator("#viser-frame").locator("body")
    viser.wait_for(state="attached", timeout=30_000)
    frame = next(f for f in page.frames if f.parent_frame is not None)
    frame.wait_for_function(big_canvas, timeout=30_000, polling=250)
    assert frame.evaluate("!!document.querySelector('canvas')")
    base = page.url.split("/?")[0]
    wait_until(lambda: httpx.get(f"{base}/api/scene").json()["frames"] > 10, 20)
    scene = httpx.get(f"{base}/api/scene").json()
    assert scene["viewers"] >= 1 and scene["robot"] == "arm0"

    # the traces update: frames arrive and uPlot redraws
    page.wait_for_function("window.ngStats.frames > 20", timeout=30_000, polling=250)
    before = page.evaluate("({...window.ngStats})")
    # 10 more frames: 0.25 s at the idle rate of 40/s; allow a loaded 2-core machine (the
    # browser, three services and pytest share it) up to 10 s
    page.wait_for_function(f"window.ngStats.frames >= {before['frames'] + 10}",
                           timeout=10_000, polling=100)
    after = page.evaluate("({...window.ngStats})")
    assert after["frames"] - before["frames"] >= 10
    assert after["renders"] > before["renders"]
    assert after["lastFrameT"] > before["lastFrameT"]
    assert page.locator("#chart-tau canvas").count() == 1
    assert page.locator("#robot-select").input_value() == "arm0"
    assert re.match(r"\d+ Hz", page.locator("#rate").inner_text())
    assert page.locator("#cond").inner_text().startswith("cond ")
    # which links / directions a collision would be visible in, right now
    page.wait_for_function("document.querySelectorAll('#det-table tbody tr').length >= 7",
                           timeout=20_000, polling=250)

    # inject a 100 N push on link 3 along world y from the page's controls
    page.wait_for_function(
        "document.querySelectorAll('#inj-link option').length > 3", timeout=10_000, polling=250)
    page.select_option("#inj-link", "lbr_iiwa_link_3")
    page.fill("#inj-dx", "0")
    page.fill("#inj-dy", "1")
    page.fill("#inj-dz", "0")
    page.fill("#inj-mag", "100")
    page.fill("#inj-dur", "0.3")
    page.check("#trigger")  # freeze the charts 2 s after the collision, for the screenshot
    rows = page.locator("#alert-log tbody tr.collision.start")
    n0 = rows.count()
    page.click("#inject-btn")
    # the page times click -> row itself (Playwright's own round trips are slow headless)
    page.wait_for_function("window.ngStats.injectToAlertMs !== null", timeout=20_000, polling=250)
    elapsed_ms = page.evaluate("window.ngStats.injectToAlertMs")
    assert rows.count() > n0
    row = rows.first.inner_text()
    assert "collision" in row and "start" in row
    # the trigger fired
    page.wait_for_function("window.ngStats.paused", timeout=30_000, polling=250)
    assert page.locator("#scrollback").is_visible()
    frozen = page.evaluate("window.ngStats.renders")
    page.wait_for_timeout(300)
    assert page.evaluate("window.ngStats.renders") == frozen  # paused: no redraws
    page.screenshot(path=str(ARTIFACTS / "e2e_dashboard.png"), timeout=60_000)
    page.click("#pause-view")  # back to live
    page.wait_for_function(f"window.ngStats.renders > {frozen}", timeout=10_000, polling=250)
    print(f"inject -> alert in the log: {elapsed_ms:.0f} ms")
    assert elapsed_ms < 1000, f"alert took {elapsed_ms:.0f} ms to reach the log"
    assert page.locator("#toast").inner_text().startswith("inject")
