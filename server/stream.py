"""The `/ws` live stream: decimated batches at display rate, with every alert and no lost spike.

A ticker task wakes `rate_hz` times a second. For each robot somebody watches it takes the
index rows that arrived since its last tick (typically ~25 at 1 kHz input) and reduces them to
[min, max, last] per channel, so a 1 ms spike survives decimation. The frame is serialized once
per robot and handed to each watching client's sender task through a one-slot mailbox: a slow
client skips frames (counted) but never blocks the others. Alerts travel separately: every
client keeps the ordinal of the last alert it was sent, and each message carries all newer
alerts, so an alert is never lost even when frames are skipped.

Messages (JSON text):
    server→client  {"type": "batch", "robot", "alerts": [...], "frame": {...} | null}
                   {"type": "meta", "robots": [...], "robot", "status", "stats"} (1 Hz)
    client→server  {"type": "select", "robot": "<id>"}
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import time
import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from fastapi import WebSocket, WebSocketDisconnect

from .buffers import RobotFeed
from .hub import ZenohHub

log = logging.getLogger(__name__)


def _clean(x: float) -> float | None:
    return None if math.isnan(x) or math.isinf(x) else round(float(x), 6)


def envelope(rows: np.ndarray) -> list[list[float | None]]:
    """Per column of (T, C) rows: [min, max, last], NaN-free (None for missing)."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns
        lo = np.nanmin(rows, axis=0)
        hi = np.nanmax(rows, axis=0)
    return [[_clean(a), _clean(b), _clean(c)] for a, b, c in zip(lo, hi, rows[-1], strict=True)]


def build_frame(feed: RobotFeed, rows: np.ndarray) -> dict[str, Any]:
    """One decimated frame from the index rows of one tick (caller holds `feed.lock`)."""
    assert feed.layout is not None
    n, k = feed.layout.n, feed.layout.k
    env = envelope(rows)
    last = feed.last_index or {}
    thr = last.get("threshold") or {}
    truth = feed.last_truth or {}
    return {
        "t": env[0][2], "samples": int(rows.shape[0]),
        "score": env[1], "threshold": env[2][2], "cond": env[3][2],
        "null_dim": env[4][2], "contact": bool(env[5][1]), "collision": bool(env[6][1]),
        "tau_ext": env[7:7 + n], "N": env[7 + n:7 + 2 * n], "s": env[7 + 2 * n:7 + 2 * n + k],
        "rows_threshold": thr.get("rows"), "residual_threshold": thr.get("residual"),
        "rule": (last.get("flags") or {}).get("rule"),
        "latency": last.get("latency"),
        "F_e": truth.get("F_e"), "truth_collision": truth.get("collision"),
        "active_alert": feed.active_alert,
    }


@dataclass(eq=False)
class StreamClient:
    ws: WebSocket
    robot: str | None = None
    alert_cursor: int = 0
    frame: str | None = None  # mailbox: newest serialized frame not yet sent
    meta: str | None = None
    wake: asyncio.Event = field(default_factory=asyncio.Event)
    sent: int = 0
    skipped: int = 0
    alerts_sent: int = 0
    connected_at: float = field(default_factory=time.monotonic)


class Broadcaster:
    """Owns the ticker task and the connected clients (all on the event loop thread)."""

    def __init__(self, hub: ZenohHub, rate_hz: float = 40.0) -> None:
        self.hub = hub
        self.rate_hz = rate_hz
        self.clients: set[StreamClient] = set()
        self._cursor: dict[str, int] = {}  # per robot: index-ring counter already framed
        self._task: asyncio.Task[None] | None = None
        self.ticks = 0
        self.tick_seconds = 0.0  # cumulated time spent building frames

    def start(self) -> None:
        loop = asyncio.get_running_loop()
        self._task = loop.create_task(self._run(), name="ws-ticker")

        def on_alert(robot_id: str) -> None:
            # alerts do not wait for the next tick: the Zenoh thread only schedules a wake-up
            with contextlib.suppress(RuntimeError):  # loop already closed at shutdown
                loop.call_soon_threadsafe(self._wake_alert, robot_id)

        self.hub.on_alert = on_alert

    def _wake_alert(self, robot_id: str) -> None:
        for client in self.clients:
            if client.robot == robot_id:
                client.wake.set()

    async def stop(self) -> None:
        self.hub.on_alert = None
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        for client in list(self.clients):
            with contextlib.suppress(Exception):
                await client.ws.close(code=1001)

    def stats(self) -> dict[str, Any]:
        return {"clients": len(self.clients), "rate_hz": self.rate_hz, "ticks": self.ticks,
                "tick_ms_mean": 1e3 * self.tick_seconds / max(self.ticks, 1),
                "frames_sent": sum(c.sent for c in self.clients),
                "frames_skipped": sum(c.skipped for c in self.clients),
                "alerts_sent": sum(c.alerts_sent for c in self.clients)}

    # -- ticker ------------------------------------------------------------------------------
    async def _run(self) -> None:
        period = 1.0 / self.rate_hz
        next_t = time.monotonic()
        next_meta = next_t
        while True:
            next_t += period
            t0 = time.perf_counter()
            try:
                self._tick()
                if time.monotonic() >= next_meta:
                    next_meta += 1.0
                    self._meta()
            except Exception:  # keep streaming whatever one bad message did
                log.exception("stream tick failed")
            self.tick_seconds += time.perf_counter() - t0
            self.ticks += 1
            delay = next_t - time.monotonic()
            if delay < -period:  # fell far behind: do not try to catch up in a burst
                next_t = time.monotonic()
                delay = 0.0
            await asyncio.sleep(max(delay, 0.0))

    def _tick(self) -> None:
        watched = {c.robot for c in self.clients if c.robot is not None}
        for robot_id in watched:
            feed = self.hub.feed(robot_id)
            if feed is None:
                continue
            frame_json = None
            with feed.lock:
                if feed.index is not None:
                    start = self._cursor.get(robot_id, max(feed.index.count - 1, 0))
                    rows, stop = feed.index.since(start)
                    self._cursor[robot_id] = stop
                    if rows.shape[0]:
                        frame_json = json.dumps(build_frame(feed, rows))
                has_alerts = feed.alert_count
            for client in self.clients:
                if client.robot != robot_id:
                    continue
                if frame_json is not None:
                    if client.frame is not None:
                        client.skipped += 1
                    client.frame = frame_json
                if frame_json is not None or has_alerts > client.alert_cursor:
                    client.wake.set()

    def _meta(self) -> None:
        robots = sorted(self.hub.robots())
        for client in self.clients:
            feed = self.hub.feed(client.robot) if client.robot else None
            status = None
            if feed is not None:
                with feed.lock:
                    status = feed.status
            client.meta = json.dumps({"type": "meta", "robots": robots, "robot": client.robot,
                                      "status": status,
                                      "stats": {"sent": client.sent, "skipped": client.skipped}})
            client.wake.set()

    # -- one connection ----------------------------------------------------------------------
    async def serve(self, ws: WebSocket) -> None:
        await ws.accept()
        client = StreamClient(ws)
        wanted = ws.query_params.get("robot")
        self._select(client, wanted)
        self.clients.add(client)
        sender = asyncio.get_running_loop().create_task(self._sender(client))
        try:
            await ws.send_text(json.dumps({"type": "hello", "robots": sorted(self.hub.robots()),
                                           "robot": client.robot, "rate_hz": self.rate_hz}))
            while True:
                msg = await ws.receive_text()
                try:
                    data = json.loads(msg)
                except ValueError:
                    continue
                if isinstance(data, dict) and data.get("type") == "select":
                    self._select(client, str(data.get("robot") or ""))
        except (WebSocketDisconnect, RuntimeError):
            pass
        finally:
            self.clients.discard(client)
            sender.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await sender

    def _select(self, client: StreamClient, robot_id: str | None) -> None:
        robots = sorted(self.hub.robots())
        if not robot_id or robot_id not in robots:
            robot_id = robots[0] if robots else None
        client.robot = robot_id
        feed = self.hub.feed(robot_id) if robot_id else None
        if feed is not None:
            with feed.lock:
                client.alert_cursor = feed.alert_count
        client.frame = None

    async def _sender(self, client: StreamClient) -> None:
        while True:
            await client.wake.wait()
            client.wake.clear()
            if client.robot is None:
                # no robot yet: pick the first one as soon as it shows up
                self._select(client, None)
            if client.meta is not None:
                meta, client.meta = client.meta, None
                await client.ws.send_text(meta)
            frame, client.frame = client.frame, None
            alerts: list[dict[str, Any]] = []
            feed = self.hub.feed(client.robot) if client.robot else None
            if feed is not None:
                with feed.lock:
                    alerts = feed.alerts_after(client.alert_cursor)
            if frame is None and not alerts:
                continue
            text = ('{"type":"batch","robot":' + json.dumps(client.robot) + ',"alerts":'
                    + json.dumps(alerts) + ',"frame":' + (frame or "null") + "}")
            await client.ws.send_text(text)
            if alerts:
                client.alert_cursor = alerts[-1]["n"]
                client.alerts_sent += len(alerts)
            if frame is not None:
                client.sent += 1
