"""The 3D view's page and its frame cap, in a real headless Chromium against a real dashboard,
Viser server and Zenoh session on loopback, with a synthetic robot whose arm keeps moving.

Viser draws every display frame for 250 ms after each scene update, so a moving arm keeps it
drawing all the time; in software GL that CPU is what the traces wait for. The dashboard's
/3d/ page (Viser's own client with web/viser-fps.js in front) caps the frames while nobody
touches the view and lifts the cap while somebody does.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from urllib.parse import urlparse

import httpx
import pytest

from bench.bench_browser import CHROMIUM, CHROMIUM_ARGS, COUNT_CLEARS_JS, view3d_frame
from server.scene import FRAME_CAP_SCRIPT
from server.testing import free_port, fresh_dashboard, wait_until

WINDOW_S = 4.0


@pytest.fixture(scope="module")
def moving_arm():
    """(dashboard url, viser port, app) with one synthetic robot whose arm moves for two
    minutes; the 3D view's triangle budget is 2500."""
    vport = free_port()
    app, dashboard, listen = fresh_dashboard(viser_port=vport, scene_faces=2500)
    with dashboard as server:
        publisher = subprocess.Popen(
            [sys.executable, "-m", "server.testing", "--connect", listen, "--seconds", "120",
             "--rate", "200"], stdout=subprocess.DEVNULL)
        try:
            wait_until(lambda: httpx.get(f"{server.url}/api/robots").json(), 15)
            yield server.url, vport, app
        finally:
            publisher.kill()
            publisher.wait(timeout=10)


def test_the_3d_page_is_vipers_client_with_the_cap_first(moving_arm):
    url, _, app = moving_arm
    page = httpx.get(f"{url}/3d/")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    head = page.text[page.text.index("<head>"):]
    scripts = [i for i in range(len(head)) if head.startswith("<script", i)]
    assert head[scripts[0]:].startswith(f'<script src="{FRAME_CAP_SCRIPT}"></script>')
    assert len(scripts) >= 2 and len(page.text) > 100_000  # Viser's bundle follows it
    script = httpx.get(url + FRAME_CAP_SCRIPT)
    assert script.status_code == 200 and "requestAnimationFrame" in script.text
    assert "/3d/" not in httpx.get(f"{url}/openapi.json").json()["paths"]
    # the arm shown has the dashboard's triangle budget (the iiwa's 8 parts: one at the floor)
    wait_until(lambda: app.state.scene._arm is not None, 15)
    before, after = app.state.scene._arm.faces
    assert before == 14758 and 2400 <= after <= 2600, (before, after)


def _frames(view, seconds: float, during=None) -> float:
    """The 3D view's frames per second (its WebGL clears) over `seconds`, calling `during`
    (with the time left) meanwhile."""
    n0, t0 = view.evaluate("window.ngClears"), time.monotonic()
    while (left := seconds - (time.monotonic() - t0)) > 0:
        if during is not None:
            during(left)
        else:
            time.sleep(min(left, 0.25))
    return (view.evaluate("window.ngClears") - n0) / (time.monotonic() - t0)


def _open(browser, url: str, query: str):
    page = browser.new_page(viewport={"width": 1280, "height": 800})
    page.add_init_script(COUNT_CLEARS_JS)  # runs in the 3D view's iframe too
    page.goto(f"{url}/{query}")
    view = view3d_frame(page, timeout_s=60)
    assert view is not None, "the 3D view's page did not load within 60 s"
    view.wait_for_function("window.ngClears > 0", timeout=60_000)  # Viser connected, drew
    return page, view


@pytest.mark.browser
@pytest.mark.skipif(not os.access(CHROMIUM, os.X_OK), reason="needs /usr/bin/chromium")
def test_the_3d_view_keeps_its_cap_until_touched(moving_arm):
    from playwright.sync_api import sync_playwright

    url, vport, _ = moving_arm
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            page, view = _open(browser, url, "?fps3d=2")
            # Viser's client from the dashboard, on the other loopback name (its own
            # renderer process), talking to the Viser server
            where = urlparse(view.url)
            assert where.path == "/3d/" and where.hostname == "localhost"
            assert where.port == urlparse(url).port
            assert f"ws://localhost:{vport}" in view.evaluate("decodeURIComponent(location.search)")
            assert view.evaluate("window.ngFrameCap") == 2
            page.wait_for_timeout(3000)  # Viser's client settles (the scene's replay, its DPR)
            untouched = _frames(view, WINDOW_S)
            assert 0 < untouched <= 2 + 0.5, untouched  # the arm is drawn, at the cap

            box = page.locator("#viser-frame").bounding_box()
            x0, y0 = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2

            def hover(left: float) -> None:  # the pointer moving over the view
                page.mouse.move(x0 + 40 * (left % 1.0), y0 + 20 * (left % 0.5), steps=2)
                time.sleep(0.05)
            touched = _frames(view, WINDOW_S, hover)
            assert touched > 2 * untouched + 2, (touched, untouched)
            page.close()

            # ?fps3d=0: no cap; the moving arm keeps Viser drawing above the cap's rate
            page, view = _open(browser, url, "?fps3d=0")
            assert view.evaluate("window.ngFrameCap") is None
            uncapped = _frames(view, WINDOW_S)
            print(f"3D view frames/s: {untouched:.1f} at the cap of 2, {touched:.1f} touched, "
                  f"{uncapped:.1f} uncapped")
            assert uncapped > 2 * untouched + 2, (uncapped, untouched)
            page.close()

            # the default: 5 frames a second where WebGL is software-rendered, else none
            page, view = _open(browser, url, "")
            software = page.evaluate("Boolean(S.softwareGL)")
            assert view.evaluate("window.ngFrameCap") == (5 if software else None)
        finally:
            browser.close()
