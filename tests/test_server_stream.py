"""The `/ws` stream, the 3D scene and `nullguard serve`, with real uvicorn, Zenoh and Viser.

A synthetic robot publishes 1 kHz telemetry from a separate process (a 1 kHz loop in the
server's process would starve it of the GIL); WebSocket clients check the batch rate, that
every sample is accounted for in the envelopes, that a one-sample spike survives
decimation and that no alert is lost.
"""

from __future__ import annotations

import asyncio
import csv as csv_module
import io
import json
import os
import signal
import subprocess
import sys
import time

import httpx
import pytest
import websockets
import zenoh

from detector.transport import explicit_config
from server.testing import SyntheticRobot, free_port, fresh_dashboard, wait_until


async def _collect(url: str, seconds: float) -> list[dict]:
    out = []
    async with websockets.connect(url, max_size=None) as ws:
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            try:
                out.append(json.loads(await asyncio.wait_for(ws.recv(), left)))
            except TimeoutError:
                break
    return out


async def _collect_slowly(url: str, seconds: float, pause: float = 0.15) -> list[dict]:
    """A page that acknowledges (flow control) but takes `pause` per frame: the server keeps
    only the newest frame for it meanwhile."""
    out = []
    async with websockets.connect(url, max_size=None) as ws:
        await ws.send(json.dumps({"type": "ack", "n": 0}))
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            try:
                m = json.loads(await asyncio.wait_for(ws.recv(), left))
            except TimeoutError:
                break
            out.append(m)
            if m["type"] == "batch" and m["frame"]:
                await asyncio.sleep(pause)
                await ws.send(json.dumps({"type": "ack", "n": m["n"]}))
    return out


@pytest.mark.parametrize("full_rate", [True, False], ids=["full-rate", "summaries"])
def test_stream_rate_envelopes_and_every_alert(full_rate: bool):
    """Taken at full rate (the 1 kHz index: frames of ~25 samples) or by its summaries (the
    default: frames of one or two 25 ms buckets), the stream accounts for every sample."""
    vport = free_port()
    app, dashboard, listen = fresh_dashboard(viser_port=vport,
                                             full_rate_robots=4 if full_rate else 0)
    with dashboard as server:
        publisher = subprocess.Popen(
            [sys.executable, "-m", "server.testing", "--connect", listen, "--seconds", "4",
             "--rate", "1000", "--alert-every", "0.25"], stdout=subprocess.PIPE, text=True)
        try:
            wait_until(lambda: httpx.get(f"{server.url}/api/robots").json(), 15)
            ws_url = server.url.replace("http", "ws") + "/ws?robot=arm0"

            async def three_clients():
                return await asyncio.gather(_collect(ws_url, 3.0), _collect(ws_url, 3.0),
                                            _collect_slowly(ws_url, 3.0))

            *streams, slow = asyncio.run(three_clients())
            out, _ = publisher.communicate(timeout=20)
        finally:
            if publisher.poll() is None:
                publisher.kill()
        sent = json.loads(out.strip().splitlines()[-1])

        for msgs in streams:
            assert msgs[0]["type"] == "hello" and msgs[0]["robot"] == "arm0"
            batches = [m for m in msgs if m["type"] == "batch"]
            frames = [m["frame"] for m in batches if m["frame"]]
            rate = len(frames) / 3.0
            assert (30 if full_rate else 20) <= rate <= 60, rate
            samples = sum(f["samples"] for f in frames)
            assert 2500 <= samples <= 3200, samples  # ~1 kHz, every sample in one frame
            # the running count of samples framed for this robot (the page's rate badge)
            totals = [f["samples_total"] for f in frames]
            assert all(b - a >= f["samples"]
                       for a, b, f in zip(totals[:-1], totals[1:], frames[1:], strict=True))
            assert totals[-1] - totals[0] + frames[0]["samples"] >= samples
            stamps = [f["t"] for f in frames]
            assert stamps == sorted(stamps)
            # each alert comes with a one-sample 5 Nm spike: the max envelope keeps it
            spikes = sum(1 for f in frames if f["N"][0][1] > 4.9)
            assert spikes >= 8, spikes
            assert all(f["N"][0][0] < 1.0 for f in frames)  # and the min does not lie
            alerts = [a for m in batches for a in m["alerts"]]
            ns = [a["n"] for a in alerts]
            assert ns == sorted(ns) and len(ns) == len(set(ns))
            assert ns == list(range(ns[0], ns[0] + len(ns)))  # no gap: nothing lost
            assert len(alerts) >= 20
            frame = frames[-1]
            assert len(frame["tau_ext"]) == 7 and len(frame["tau_ext"][0]) == 3
            assert frame["threshold"] == 3.0 and frame["cond"] == 12.5

        # a slow page gets fewer frames, but their running count still covers every sample:
        # samples per second of stamps, as its rate badge shows them
        got = [m["frame"] for m in slow if m["type"] == "batch" and m["frame"]]
        assert 5 <= len(got) < len(frames) / 2, (len(got), len(frames))
        counted = got[-1]["samples_total"] - got[0]["samples_total"]
        assert sum(f["samples"] for f in got[1:]) < counted / 2  # most frames never came
        assert 800 <= counted / (got[-1]["t"] - got[0]["t"]) <= 1200
        # the dashboard received every alert the robot sent
        hist = httpx.get(f"{server.url}/api/robots/arm0/alerts", params={"limit": 2000}).json()
        assert len(hist) == sent["alerts"]
        stats = httpx.get(f"{server.url}/api/stream/stats").json()
        assert stats["ticks"] > 0
        # per-stage latency: the synthetic detector says 0.3 ms; the rest is measured here
        lat = stats["latency"]["arm0"]
        assert lat["sim_to_detector"]["p50_ms"] == pytest.approx(0.3)
        for stage in ("detector_to_dashboard", "dashboard_hold"):  # per sample or summary
            assert lat[stage]["n"] > (1000 if full_rate else 100), lat
            assert 0 <= lat[stage]["p50_ms"] < 1000, lat
        frame = frames[-1]
        assert frame["lat"]["sent"] >= frame["lat"]["recv"] >= frame["t"]

        # the history of the run, binned to 100 points: the spikes and alerts are all there
        hist = httpx.get(f"{server.url}/api/robots/arm0/history",
                         params={"seconds": 10, "points": 100}).json()
        assert hist["source"] == ("raw" if full_rate else "history")
        assert 20 <= len(hist["t"]) <= 100
        assert sum(m > 4.9 for m in hist["max"]["N_1"]) >= 8
        assert len(hist["alerts"]) == sent["alerts"]
        csv = httpx.get(f"{server.url}/api/robots/arm0/history.csv",
                        params={"start": hist["t"][0], "end": hist["t"][-1]}).text.splitlines()
        # every sample, or every 25 ms bucket with each column's min and max
        assert csv[0].startswith("stamp,score," if full_rate else "stamp,score_min,score_max,")
        assert len(csv) > (2500 if full_rate else 100)
        # at most `points` rows (it was ignored): bins with each column's min and max, the
        # spikes in them, and the file named by its resolution
        r = httpx.get(f"{server.url}/api/robots/arm0/history.csv",
                      params={"start": hist["t"][0], "end": hist["t"][-1], "points": 50})
        binned = list(csv_module.DictReader(io.StringIO(r.text)))
        assert 20 <= len(binned) <= 50 and "score_min" in binned[0]
        assert sum(float(row["N_1_max"]) > 4.9 for row in binned) >= 8
        assert "ms_envelopes.csv" in r.headers["content-disposition"]

        # the 3D view: Viser serves its client and the scene loaded this robot's URDF
        assert httpx.get(f"http://127.0.0.1:{vport}/").status_code == 200
        assert httpx.get(f"{server.url}/api/config").json()["scene_robot"] == "arm0"
        scene = app.state.scene
        assert scene._arm is not None and "lbr_iiwa_link_3" in scene._arm.highlights
        assert scene.frames == 0  # nobody watches the 3D view: no redraws (see the e2e test)


def test_robot_selection_over_the_socket():
    _, dashboard, listen = fresh_dashboard()
    with dashboard as server:
        session = zenoh.open(explicit_config(connect=[listen]))
        a, b = SyntheticRobot(session, "arm_a"), SyntheticRobot(session, "arm_b")
        try:
            wait_until(lambda: a.sample() and b.sample() and len(
                httpx.get(f"{server.url}/api/robots").json()) == 2, 10)

            async def talk():
                async with websockets.connect(server.url.replace("http", "ws") + "/ws") as ws:
                    hello = json.loads(await ws.recv())
                    await ws.send(json.dumps({"type": "select", "robot": "arm_b"}))
                    seen = set()
                    end = time.monotonic() + 2
                    while time.monotonic() < end:
                        a.sample()
                        b.sample()
                        try:
                            m = json.loads(await asyncio.wait_for(ws.recv(), 0.05))
                        except TimeoutError:
                            continue
                        if m["type"] == "batch":
                            seen.add(m["robot"])
                    return hello, seen

            hello, seen = asyncio.run(talk())
            assert hello["robots"] == ["arm_a", "arm_b"] and hello["robot"] == "arm_a"
            assert "arm_b" in seen

            async def binary():  # not this protocol: closed with 1003, not an ASGI error
                async with websockets.connect(server.url.replace("http", "ws") + "/ws") as ws:
                    await ws.recv()
                    await ws.send("not json")  # ignored
                    await ws.send(b"\x00\x01")
                    with pytest.raises(websockets.ConnectionClosed) as closed:
                        while True:
                            await asyncio.wait_for(ws.recv(), 5)
                    return closed.value.rcvd.code

            assert asyncio.run(binary()) == 1003
            assert httpx.get(f"{server.url}/api/health").status_code == 200
        finally:
            a.close()
            b.close()
            session.close()


def test_nullguard_serve_stops_cleanly_on_sigterm(tmp_path):
    port, zport = free_port(), free_port()
    env = {**os.environ, "NULLGUARD_ZENOH_CONNECT": "", "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "server.cli", "serve", "--port", str(port), "--no-3d",
         "--zenoh-listen", f"tcp/127.0.0.1:{zport}"], env=env,
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        wait_until(lambda: _up(f"http://127.0.0.1:{port}/api/health") or proc.poll() is not None,
                   30)
        assert proc.poll() is None, proc.stdout.read() if proc.stdout else ""
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(timeout=15)
        out = proc.stdout.read() if proc.stdout else ""
        assert code == 0 and time.monotonic() - t0 < 10, out
        assert "Zenoh session closed" in out  # the lifespan ran its shutdown
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_serve_refuses_a_public_bind_without_token():
    proc = subprocess.run(
        [sys.executable, "-m", "server.cli", "serve", "--host", "0.0.0.0", "--no-3d"],
        env={k: v for k, v in os.environ.items() if k != "NULLGUARD_TOKEN"},
        capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "token" in proc.stderr


def _up(url: str) -> bool:
    try:
        return httpx.get(url, timeout=1).status_code == 200
    except httpx.HTTPError:
        return False


@pytest.fixture(autouse=True)
def _no_token_env(monkeypatch):
    monkeypatch.delenv("NULLGUARD_TOKEN", raising=False)


def test_a_page_latency_report_keeps_the_page_form_only():
    """/api/stream/stats shows what pages report: a client that sent 200 000 stage names
    grew it to 4.9 MB; now names of the page's form, their p50 / p99, at most 16."""
    from server.stream import PAGE_STAGES_MAX, page_stages

    page = {"total": {"p50_ms": 45.2, "p99_ms": 70, "extra": "x" * 10_000},
            "browser_draw": {"p50_ms": None, "p99_ms": float("nan")}}
    assert page_stages(page) == {"total": {"p50_ms": 45.2, "p99_ms": 70.0},
                                 "browser_draw": {"p50_ms": None, "p99_ms": None}}
    flood = {f"s{i}": {"p50_ms": 1.0, "p99_ms": 2.0} for i in range(200_000)}
    assert len(page_stages(flood)) == PAGE_STAGES_MAX == 16
    junk = {"Total": {}, "x" * 33: {}, "a b": {}, "ok": "not a dict", "flag": {"p50_ms": True}}
    assert page_stages(junk) == {"flag": {"p50_ms": None, "p99_ms": None}}
