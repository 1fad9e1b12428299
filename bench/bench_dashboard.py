"""Dashboard under load: N WebSocket clients on loopback, 1 kHz input, alerts every 0.5 s.

Three processes: the dashboard (`nullguard serve`, real uvicorn + Zenoh), a synthetic robot
publishing state + index at 1 kHz with a collision start/end alert pair every 0.5 s
(`python -m server.testing`), and this one with the N asyncio WebSocket clients. Reported:
the dashboard's CPU (% of one core, from /proc over the measured window), the update rate each
client got, alerts lost per client (ordinals are consecutive, so any gap is a loss), frames
the server skipped for slow clients, and publish→browser-socket alert latency.

    python -m bench.bench_dashboard [--quick] [--clients 20] [--robots 1]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import cpu_seconds
from server.testing import free_port, stop_process, wait_until

CLIENTS = 20
INPUT_HZ = 1000.0
ALERT_EVERY_S = 0.5
WARMUP_S = 2.0


async def _client(url: str, start: float, stop: float) -> dict[str, Any]:
    import websockets

    frames = 0
    samples = 0
    ordinals: list[int] = []
    latencies: list[tuple[float, float]] = []  # (from publish, from server receipt) [s]
    async with websockets.connect(url, max_size=None) as ws:
        while (now := time.time()) < stop:
            try:
                msg = json.loads(await asyncio.wait_for(ws.recv(), stop - now))
            except TimeoutError:
                break
            if msg.get("type") != "batch":
                continue
            t = time.time()
            for a in msg["alerts"]:
                ordinals.append(a["n"])
                if t >= start:
                    latencies.append((t - a["stamp"], t - a["received"]))
            if msg["frame"] and t >= start:
                frames += 1
                samples += msg["frame"]["samples"]
    lost = 0
    if ordinals:
        lost = (ordinals[-1] - ordinals[0] + 1) - len(set(ordinals))
    return {"frames": frames, "samples": samples, "alerts": ordinals, "lost_in_sequence": lost,
            "latencies": latencies}


async def _clients(url: str, n: int, start: float, stop: float) -> list[dict[str, Any]]:
    return await asyncio.gather(*(_client(url, start, stop) for _ in range(n)))


def run(quick: bool = False, clients: int = CLIENTS, seconds: float | None = None,
        with_3d: bool = False, robots: int = 1) -> dict[str, Any]:
    seconds = seconds or (10.0 if quick else 60.0)
    port, zport, vport = free_port(), free_port(), free_port()
    listen = f"tcp/127.0.0.1:{zport}"
    env = {**os.environ, "NULLGUARD_ZENOH_CONNECT": "", "PYTHONUNBUFFERED": "1"}
    env.pop("NULLGUARD_TOKEN", None)
    server = subprocess.Popen(
        [sys.executable, "-m", "server.cli", "serve", "--port", str(port), "--zenoh-listen",
         listen, "--viser-port", str(vport), *([] if with_3d else ["--no-3d"])],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    robot = None
    others: list[subprocess.Popen] = []  # robots arm1.. (no alerts, nobody watches them)
    try:
        import httpx

        base = f"http://127.0.0.1:{port}"

        def up() -> bool:
            try:
                return httpx.get(f"{base}/api/health", timeout=1).status_code == 200
            except httpx.HTTPError:
                return server.poll() is not None

        wait_until(up, 30)
        if server.poll() is not None:
            err = server.stderr.read() if server.stderr else ""
            raise RuntimeError(f"dashboard did not start: {err}")
        robot = subprocess.Popen(
            [sys.executable, "-m", "server.testing", "--connect", listen, "--seconds",
             str(WARMUP_S + seconds + 1.0), "--rate", str(INPUT_HZ), "--alert-every",
             str(ALERT_EVERY_S)], stdout=subprocess.PIPE, text=True)
        others = [subprocess.Popen(
            [sys.executable, "-m", "server.testing", "--connect", listen, "--seconds",
             str(WARMUP_S + seconds + 1.0), "--rate", str(INPUT_HZ), "--robot-id", f"arm{i}"],
            stdout=subprocess.DEVNULL) for i in range(1, robots)]
        wait_until(lambda: len(httpx.get(f"{base}/api/robots").json()) >= robots, 15)
        t0 = time.time()
        start, stop = t0 + WARMUP_S, t0 + WARMUP_S + seconds
        ws_url = f"ws://127.0.0.1:{port}/ws?robot=arm0"

        async def measure() -> tuple[list[dict[str, Any]], float]:
            task = asyncio.ensure_future(_clients(ws_url, clients, start, stop))
            await asyncio.sleep(max(start - time.time(), 0))
            cpu0, w0 = cpu_seconds(server.pid), time.monotonic()
            results = await task
            return results, (cpu_seconds(server.pid) - cpu0) / (time.monotonic() - w0)

        results, cpu = asyncio.run(measure())
        stats = httpx.get(f"{base}/api/stream/stats").json()
        out, _ = robot.communicate(timeout=30)
        sent = json.loads(out.strip().splitlines()[-1])
        history = httpx.get(f"{base}/api/robots/arm0/alerts", params={"limit": 2000}).json()
        received_by_server = len(history)
    finally:
        for proc in (*others, robot, server):
            stop_process(proc)

    # every alert the server got after a client connected must reach that client
    server_ordinals = {a["n"] for a in history}
    per_client_lost = []
    for r in results:
        got = set(r["alerts"])
        first = min(got) if got else max(server_ordinals, default=0) + 1
        # alerts published while this client was listening (a margin before it hung up)
        expected = {a["n"] for a in history if a["n"] >= first and a["stamp"] < stop - 0.25}
        per_client_lost.append(len(expected - got) + r["lost_in_sequence"])
    rates = np.array([r["frames"] / seconds for r in results])
    sample_rates = np.array([r["samples"] / seconds for r in results])
    lat_all = np.array([x for r in results for x in r["latencies"]]).reshape(-1, 2)
    lat, lat_server = lat_all[:, 0], lat_all[:, 1]
    # zenoh leg: robot publish -> dashboard callback
    zlat = np.array([a["received"] - a["stamp"] for a in history])
    report = {
        "benchmark": "dashboard", "quick": quick, "clients": clients, "robots": robots,
        "seconds": seconds,
        "with_3d": with_3d, "input_hz": INPUT_HZ, "stream_rate_hz": stats["rate_hz"],
        "server_cpu_percent_of_one_core": round(100 * cpu, 1),
        "delivered_update_hz": {"mean": round(float(rates.mean()), 2),
                                "min": round(float(rates.min()), 2)},
        "delivered_samples_hz_mean": round(float(sample_rates.mean()), 1),
        "alerts_published": sent["alerts"], "alerts_received_by_server": received_by_server,
        "alerts_lost_per_client_max": int(max(per_client_lost, default=0)),
        "alerts_lost_total": int(sum(per_client_lost)),
        "alert_latency_ms": ({f"p{q}": round(1e3 * float(np.percentile(lat, q)), 2)
                              for q in (50, 95, 99)} if lat.size else None),
        "alert_latency_server_to_client_ms": (
            {f"p{q}": round(1e3 * float(np.percentile(lat_server, q)), 2) for q in (50, 95, 99)}
            if lat.size else None),
        "alert_latency_zenoh_ms": (
            {f"p{q}": round(1e3 * float(np.percentile(zlat, q)), 2) for q in (50, 95, 99)}
            if zlat.size else None),
        "frames_skipped_for_slow_clients": stats["frames_skipped"],
        "tick_ms_mean": round(stats["tick_ms_mean"], 3),
    }
    report["ok"] = (report["alerts_lost_total"] == 0
                    and received_by_server == sent["alerts"]
                    and report["delivered_update_hz"]["min"] >= 25)
    return report


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="10 s instead of 60 s")
    p.add_argument("--clients", type=int, default=CLIENTS)
    p.add_argument("--with-3d", action="store_true", help="also run the Viser scene")
    p.add_argument("--robots", type=int, default=1,
                   help="robots publishing at 1 kHz (the clients watch arm0)")
    p.add_argument("--out", type=Path, default=Path("out/bench_dashboard.json"))
    a = p.parse_args()
    report = run(a.quick, a.clients, with_3d=a.with_3d, robots=a.robots)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(report, indent=2))
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
