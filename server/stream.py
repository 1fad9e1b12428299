"""The `/ws` live stream: decimated batches at display rate, with every alert and no lost spike.

A ticker task wakes `rate_hz` times a second. For each robot somebody watches it takes the
index rows that arrived since its last tick (typically ~25 at 1 kHz input, for a robot the hub
takes at full rate) and reduces them to [min, max, last] per channel, so a 1 ms spike survives
decimation. A robot drawn from its detector's summaries (the default: server/hub.py) gets a
frame as each summary arrives, from its bucket's min and max and its newest sample: the same
numbers the full-rate rows of that bucket would give. The frame is serialized once
per robot and handed to each watching client's sender task through a one-slot mailbox: a slow
client skips frames (counted) but never blocks the others. Alerts travel separately: every
client keeps the ordinal of the last alert it was sent, and each message carries all newer
alerts, so an alert is never lost even when frames are skipped.

Flow control: a page acknowledges each frame it has taken (`ack`); to such a client at most
MAX_IN_FLIGHT frames are unacknowledged, newer ones wait in its mailbox (only the newest
kept), so a busy browser gets fewer, fresh frames instead of a queue of old ones in the
socket (measured: seconds of latency on a loaded machine). Clients that never acknowledge
get every frame as before.

Messages (JSON text):
    server→client  {"type": "batch", "robot", "n": frames sent, "alerts": [...],
                    "frame": {...} | null}
                   {"type": "meta", "robots": [...], "robot", "status", "stats"} (1 Hz)
    client→server  {"type": "select", "robot": "<id>"}
                   {"type": "ack", "n": <the batch's n>} (opts in to flow control)
                   {"type": "latency", "stages": {name: {"p50_ms", "p99_ms", ...}}, "frames"}
                   (the page's own measurements, shown in /api/stream/stats)

Latency is measured per stage on the same wall clock (one machine, or NTP/PTP): the index
ring keeps each sample's detector latency (`latency.e2e_s`: stamp → detector publish) and
its receipt time (the history ring: per summary, of its newest sample), a frame carries its
build time, and the page adds receipt and draw times.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import re
import time
import warnings
from dataclasses import dataclass, field
from typing import Any

import msgspec
import numpy as np
from fastapi import WebSocket, WebSocketDisconnect

from detector.summary import IndexLayout, index_rows

from .buffers import RobotFeed, TraceRing
from .hub import ZenohHub

log = logging.getLogger(__name__)


def envelope(rows: np.ndarray) -> np.ndarray:
    """Per column of (T, C) rows: (C, 3) [min, max, last], NaN where a column has no value."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns
        lo = np.nanmin(rows, axis=0)
        hi = np.nanmax(rows, axis=0)
    return np.round(np.stack([lo, hi, rows[-1]], axis=1), 6)


def _scalar(x: float) -> float | None:
    return None if not math.isfinite(x) else float(x)


def history_envelope(lay: IndexLayout, hist: np.ndarray, last: np.ndarray) -> np.ndarray:
    """(W, 3) [min, max, last] per index column from (B, 2W) history rows (summaries: first
    stamp, last stamp, min of columns 1.., max of columns 1..) and the newest sample's index
    row `last` (W,), in `envelope`'s layout."""
    w = lay.width
    lo, hi = hist[:, 2:w + 1], hist[:, w + 1:]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN columns
        env = np.stack([np.concatenate(([hist[0, 0]], np.nanmin(lo, axis=0))),
                        np.concatenate(([hist[-1, 1]], np.nanmax(hi, axis=0))), last], axis=1)
    return np.round(env, 6)


def build_frame(feed: RobotFeed, env: np.ndarray, t0: float, samples: int,
                e2e: float, recv: float, now: float) -> dict[str, Any]:
    """One decimated frame (caller holds `feed.lock`) from `env`, (W, 3) [min, max, last]
    per index column, over `samples` samples from stamp `t0`. Vectors are lists of
    [min, max, last] per row; `lat` carries the newest sample's stage times so that the page
    can add its own: `e2e` (state stamp → detector publish), `recv` (dashboard receipt) and
    `sent` (this frame built), all wall clock [s]."""
    lay = feed.layout
    assert lay is not None
    env = env.tolist()  # plain floats; NaN goes out as null
    last = feed.last_index or {}
    thr = last.get("threshold") or {}
    truth = feed.last_truth or {}
    col = lay.col

    def vec(name: str) -> list[list[float]]:
        return env[lay.vector(name)]

    seq = env[col("sequential")]
    return {
        "t": env[0][2], "t0": t0, "samples": samples,
        "score": env[col("score")], "threshold": env[col("threshold")][2],
        "cond": env[col("cond")][2], "null_dim": env[col("null_dim")][2],
        "contact": env[col("contact")][1] == 1.0, "collision": env[col("collision")][1] == 1.0,
        "sequential": seq if math.isfinite(seq[1]) else None,
        "tau_ext": vec("tau_ext"), "N": vec("N"), "s": vec("s"),
        "rows_threshold": thr.get("rows"), "residual_threshold": thr.get("residual"),
        "sequential_threshold": thr.get("sequential"),
        "rule": (last.get("flags") or {}).get("rule"),
        "latency": last.get("latency"),
        "lat": {"e2e": _scalar(e2e), "recv": _scalar(recv), "sent": now},
        "F_e": truth.get("F_e"), "truth_collision": truth.get("collision"),
        "active_alert": feed.active_alert,
    }


#: frames sent to an acknowledging client before its acknowledgement of the oldest
MAX_IN_FLIGHT = 2
#: per-stage latency samples kept per robot for /api/stream/stats (~10 s at 1 kHz)
STAGE_SAMPLES = 10_000
STAGES = ("sim_to_detector", "detector_to_dashboard", "dashboard_hold")


def _percentiles(values: np.ndarray) -> dict[str, float | None]:
    values = values[np.isfinite(values)]
    if values.shape[0] == 0:
        return {"p50_ms": None, "p99_ms": None, "max_ms": None, "n": 0}
    p50, p99 = np.percentile(values, [50, 99])
    return {"p50_ms": round(1e3 * p50, 3), "p99_ms": round(1e3 * p99, 3),
            "max_ms": round(1e3 * float(values.max()), 3), "n": int(values.shape[0])}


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
    #: the page's own measurements (its 'latency' messages): stage percentiles [ms]
    report: dict[str, Any] | None = None
    #: newest frame ordinal the client acknowledged; None: it does not acknowledge
    acked: int | None = None
    held: int = 0  # times a frame waited for an acknowledgement


#: a page's latency report keeps at most this many stages (the page sends eight)
PAGE_STAGES_MAX = 16


def page_stages(stages: dict) -> dict[str, dict[str, float | None]]:
    """What a page reported of its stages, as /api/stream/stats shows it: names of the
    page's form (lower case, digits, underscores, ≤ 32 characters), each with its p50_ms and
    p99_ms (finite numbers or null), at most PAGE_STAGES_MAX of them (a client that sent
    200 000 keys grew the stats to 4.9 MB)."""
    def ms(x: Any) -> float | None:
        ok = isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)
        return float(x) if ok else None

    out: dict[str, dict[str, float | None]] = {}
    for name, row in stages.items():
        if len(out) == PAGE_STAGES_MAX:
            break
        if isinstance(name, str) and _STAGE_NAME.fullmatch(name) and isinstance(row, dict):
            out[name] = {"p50_ms": ms(row.get("p50_ms")), "p99_ms": ms(row.get("p99_ms"))}
    return out


_STAGE_NAME = re.compile(r"[a-z0-9_]{1,32}")


class Broadcaster:
    """Owns the ticker task and the connected clients (all on the event loop thread)."""

    def __init__(self, hub: ZenohHub, rate_hz: float = 40.0) -> None:
        self.hub = hub
        self.rate_hz = rate_hz
        self.clients: set[StreamClient] = set()
        self._cursor: dict[str, int] = {}  # per robot: index-ring counter already framed
        self._hcursor: dict[str, int] = {}  # per robot: history-ring counter already framed
        #: per robot: samples framed so far; a frame carries it (`samples_total`), so that a
        #: page's rate counts the samples of frames it never got (a slow page's mailbox keeps
        #: only the newest frame)
        self._samples: dict[str, int] = {}
        self._stages: dict[str, TraceRing] = {}  # per robot: [sim→det, det→dash, hold] [s]
        self._task: asyncio.Task[None] | None = None
        self._watched: set[str] = set()  # robots some client watches (as of the last tick)
        self.ticks = 0
        self.tick_seconds = 0.0  # cumulated time spent building frames (ticks and summaries)

    def start(self) -> None:
        loop = asyncio.get_running_loop()
        self._task = loop.create_task(self._run(), name="ws-ticker")

        def on_alert(robot_id: str) -> None:
            # alerts do not wait for the next tick: the Zenoh thread only schedules a wake-up
            with contextlib.suppress(RuntimeError):  # loop already closed at shutdown
                loop.call_soon_threadsafe(self._wake_alert, robot_id)

        self.hub.on_alert = on_alert

        def on_summary(robot_id: str) -> None:
            # a robot drawn from its summaries gets its frame as its summary arrives rather
            # than at the next tick (up to 1 / rate_hz later); set membership is GIL-safe
            if robot_id in self._watched:
                with contextlib.suppress(RuntimeError):
                    loop.call_soon_threadsafe(self._push, robot_id, True)

        self.hub.on_summary = on_summary

    def _wake_alert(self, robot_id: str) -> None:
        for client in self.clients:
            if client.robot == robot_id:
                client.wake.set()

    async def stop(self) -> None:
        self.hub.on_alert = None
        self.hub.on_summary = None
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        for client in list(self.clients):
            with contextlib.suppress(Exception):
                await client.ws.close(code=1001)

    def stats(self) -> dict[str, Any]:
        """Counters, and the latency of each stage from a state sample's stamp to the
        browser: per watched robot the last ~10 s of samples (sim → detector: the detector's
        publish; detector → dashboard: the dashboard's receipt; dashboard hold: receipt →
        frame built, i.e. decimation), and per page what it measured itself (frame built →
        received by the page, received → drawn, and the total stamp → drawn)."""
        latency = {}
        for robot_id, ring in self._stages.items():
            rows = ring.all()
            latency[robot_id] = {name: _percentiles(rows[:, i])
                                 for i, name in enumerate(STAGES)}
        return {"clients": len(self.clients), "rate_hz": self.rate_hz, "ticks": self.ticks,
                "tick_ms_mean": 1e3 * self.tick_seconds / max(self.ticks, 1),
                "frames_sent": sum(c.sent for c in self.clients),
                "frames_skipped": sum(c.skipped for c in self.clients),
                "frames_held_for_ack": sum(c.held for c in self.clients),
                "alerts_sent": sum(c.alerts_sent for c in self.clients),
                "latency": latency,
                "pages": [{"robot": c.robot, **c.report} for c in self.clients if c.report]}

    # -- ticker ------------------------------------------------------------------------------
    async def _run(self) -> None:
        period = 1.0 / self.rate_hz
        next_t = time.monotonic()
        next_meta = next_t
        while True:
            next_t += period
            try:
                self._tick()  # (its frames' time is counted in _push)
                if time.monotonic() >= next_meta:
                    next_meta += 1.0
                    self._meta()
            except Exception:  # keep streaming whatever one bad message did
                log.exception("stream tick failed")
            self.ticks += 1
            delay = next_t - time.monotonic()
            if delay < -period:  # fell far behind: do not try to catch up in a burst
                next_t = time.monotonic()
                delay = 0.0
            await asyncio.sleep(max(delay, 0.0))

    def _tick(self) -> None:
        self._watched = {c.robot for c in self.clients if c.robot is not None}
        for robot_id in self._watched:
            self._push(robot_id)

    def _push(self, robot_id: str, summary: bool = False) -> None:
        """Frame what arrived for `robot_id` since its last frame and hand it to the clients
        watching it (event loop: the ticker, or a `summary`'s arrival, which leaves a robot
        taken at full rate to the ticker)."""
        feed = self.hub.feed(robot_id)
        if feed is None or (summary and feed.full_rate):
            return
        t0 = time.perf_counter()
        with feed.lock:
            frame = self._frame(robot_id, feed)
            if frame is not None:
                total = self._samples[robot_id] = self._samples.get(robot_id, 0) + \
                    frame["samples"]
                frame["samples_total"] = total
            frame_json = None if frame is None else msgspec.json.encode(frame).decode()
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
        self.tick_seconds += time.perf_counter() - t0

    def _frame(self, robot_id: str, feed: RobotFeed) -> dict[str, Any] | None:
        """The frame of what arrived since its last frame (caller holds `feed.lock`): from the
        full-rate index rows where the hub takes them, else from the summaries (one history
        row per 25 ms bucket, with the newest sample of the last); None if nothing arrived."""
        lay = feed.layout
        if lay is None or feed.index is None or feed.history is None:
            return None
        assert feed.history_meta is not None  # made with the history, same counter
        rows, stop = feed.index.since(self._cursor.get(robot_id, max(feed.index.count - 1, 0)))
        self._cursor[robot_id] = stop
        start = self._hcursor.get(robot_id, max(feed.history.count - 1, 0))
        hist, self._hcursor[robot_id] = feed.history.since(start)
        meta = feed.history_meta.since(start)[0]
        now = time.time()
        col = lay.col
        if rows.shape[0]:
            stamp, e2e, recv = (rows[:, col(c)] for c in ("stamp", "latency_e2e_s", "received"))
            self._record_stages(robot_id, stamp, e2e, recv, now)
            return build_frame(feed, envelope(rows), float(rows[0, 0]), int(rows.shape[0]),
                               float(e2e[-1]), float(recv[-1]), now)
        newest = feed.newest_index()  # set by the first summary
        if not hist.shape[0] or newest is None:
            return None
        recv = hist[:, 1 + col("received")]  # the min side (column c at 1 + c): one per row
        stamp, e2e = hist[:, 1], meta[:, 1]
        self._record_stages(robot_id, stamp, e2e, recv, now)
        last = index_rows(lay, [newest], float(recv[-1]))[0]
        return build_frame(feed, history_envelope(lay, hist, last), float(hist[0, 0]),
                           int(meta[:, 0].sum()), float(e2e[-1]), float(recv[-1]), now)

    def _record_stages(self, robot_id: str, stamp: np.ndarray, e2e: np.ndarray,
                       recv: np.ndarray, now: float) -> None:
        """Per sample (a full-rate index row) or per summary (its newest sample): sim →
        detector, detector → dashboard, dashboard hold [s]."""
        ring = self._stages.get(robot_id)
        if ring is None:
            ring = self._stages[robot_id] = TraceRing(len(STAGES), STAGE_SAMPLES)
        ring.extend(np.stack([e2e, recv - stamp - e2e, now - recv], axis=1))

    def _meta(self) -> None:
        robots = sorted(self.hub.robots())
        for client in self.clients:
            feed = self.hub.feed(client.robot) if client.robot else None
            status = scenario = None
            if feed is not None:
                with feed.lock:
                    status = feed.status
                    scenario = (feed.info or {}).get("scenario")
            client.meta = json.dumps({"type": "meta", "robots": robots, "robot": client.robot,
                                      "status": status, "scenario": scenario,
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
                frame = await ws.receive()
                if frame["type"] == "websocket.disconnect":
                    break
                msg = frame.get("text")
                if msg is None:  # a binary frame: not this protocol (RFC 6455: 1003)
                    await ws.close(1003, "text frames only (JSON)")
                    break
                try:
                    data = json.loads(msg)
                except ValueError:
                    continue
                if not isinstance(data, dict):
                    continue
                if data.get("type") == "select":
                    self._select(client, str(data.get("robot") or ""))
                elif data.get("type") == "ack" and isinstance(data.get("n"), int):
                    client.acked = data["n"]
                    client.wake.set()
                elif data.get("type") == "latency" and isinstance(data.get("stages"), dict):
                    frames = data.get("frames")
                    client.report = {"stages": page_stages(data["stages"]),
                                     "frames": frames if isinstance(frames, int) else None,
                                     "at": time.time()}
        except (WebSocketDisconnect, RuntimeError):
            pass
        finally:
            self.clients.discard(client)
            if client.robot is not None:
                self.hub.unview(client.robot)
            sender.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await sender

    def _select(self, client: StreamClient, robot_id: str | None) -> None:
        robots = sorted(self.hub.robots())
        if not robot_id or robot_id not in robots:
            robot_id = robots[0] if robots else None
        if robot_id != client.robot:  # the hub takes the robot watched at full rate
            if client.robot is not None:
                self.hub.unview(client.robot)
            if robot_id is not None:
                self.hub.view(robot_id)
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
            if (frame is not None and client.acked is not None
                    and client.sent - client.acked >= MAX_IN_FLIGHT):
                # the page has not taken the last frames yet: keep the newest in the mailbox
                # rather than queue it in the socket (where it would only add latency)
                if client.frame is None:
                    client.frame = frame
                client.held += 1
                frame = None
            alerts: list[dict[str, Any]] = []
            feed = self.hub.feed(client.robot) if client.robot else None
            if feed is not None:
                with feed.lock:
                    alerts = feed.alerts_after(client.alert_cursor)
            if frame is None and not alerts:
                continue
            text = ('{"type":"batch","robot":' + json.dumps(client.robot)
                    + ',"n":' + str(client.sent + (frame is not None)) + ',"alerts":'
                    + json.dumps(alerts) + ',"frame":' + (frame or "null") + "}")
            await client.ws.send_text(text)
            if alerts:
                client.alert_cursor = alerts[-1]["n"]
                client.alerts_sent += len(alerts)
            if frame is not None:
                client.sent += 1
