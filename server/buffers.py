"""Bounded per-robot buffers of live telemetry: the hub's ingest thread writes, the event loop
reads.

A `TraceRing` is a fixed-capacity numpy ring with a monotonically increasing write counter:
readers remember the counter they saw and ask for everything written since (`since`), which
is how the WebSocket stream builds min/max envelopes that lose no spike to decimation.
A `RobotFeed` holds one robot's index ring, latest messages and alert history behind one lock,
so the hub's ingest thread only parses and copies (it never calls Zenoh or the event loop);
1 kHz `state` / `truth` payloads are only stored, and parsed when somebody reads them.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from detector import wire
from detector.errors import WireError

#: seconds of 1 kHz history kept per robot
DEFAULT_CAPACITY = 60_000
#: alerts kept per robot
ALERT_HISTORY = 2_000


class TraceRing:
    """Rows of `width` float64 columns; column 0 is the stamp [s]."""

    def __init__(self, width: int, capacity: int = DEFAULT_CAPACITY) -> None:
        self.width = width
        self.capacity = capacity
        self._data = np.full((capacity, width), np.nan)
        self.count = 0  # rows ever written

    def append(self, row: np.ndarray | list[float]) -> None:
        """One row (NumPy converts a list of numbers; None becomes NaN)."""
        self._data[self.count % self.capacity] = row
        self.count += 1

    def since(self, start: int, limit: int | None = None) -> tuple[np.ndarray, int]:
        """Rows written at counter >= start (older ones are gone), and the current counter."""
        start = max(start, self.count - self.capacity, 0)
        stop = self.count if limit is None else min(self.count, start + limit)
        if stop <= start:
            return np.empty((0, self.width)), self.count
        idx = np.arange(start, stop) % self.capacity
        return self._data[idx].copy(), stop

    def window(self, seconds: float) -> np.ndarray:
        """Rows whose stamp lies within `seconds` of the newest one, oldest first."""
        rows, _ = self.since(self.count - self.capacity)
        if rows.shape[0] == 0:
            return rows
        return rows[rows[:, 0] >= rows[-1, 0] - seconds]


@dataclass
class IndexLayout:
    """Column layout of the index ring for a robot with n joints and k null directions."""

    n: int
    k: int

    @property
    def width(self) -> int:
        # stamp, score, threshold, cond, null_dim, contact, collision, tau_ext[n], N[n], s[k]
        return 7 + 2 * self.n + self.k

    def columns(self) -> list[str]:
        return (["stamp", "score", "threshold", "cond", "null_dim", "contact", "collision"]
                + [f"tau_ext_{i + 1}" for i in range(self.n)]
                + [f"N_{i + 1}" for i in range(self.n)]
                + [f"s_{i + 1}" for i in range(self.k)])


def _num(value: Any) -> float:
    return float(value) if isinstance(value, (int, float)) else float("nan")


@dataclass
class RobotFeed:
    """Everything the dashboard knows about one robot. Guard all access with `lock`."""

    robot_id: str
    capacity: int = DEFAULT_CAPACITY
    lock: threading.Lock = field(default_factory=threading.Lock)
    index: TraceRing | None = None
    layout: IndexLayout | None = None
    # state and truth arrive at 1 kHz but only their newest sample is shown (3D view, ~30 Hz):
    # keep the raw payload and parse it when read
    _raw: dict[str, bytes] = field(default_factory=dict)
    _parsed: dict[str, dict[str, Any] | None] = field(default_factory=dict)
    decode_errors: int = 0
    last_index: dict[str, Any] | None = None
    status: dict[str, Any] | None = None
    info: dict[str, Any] | None = None
    detector_info: dict[str, Any] | None = None
    alerts: deque[dict[str, Any]] = field(default_factory=lambda: deque(maxlen=ALERT_HISTORY))
    alert_count: int = 0  # alerts ever received; each alert carries its ordinal as `n`
    active_alert: dict[str, Any] | None = None  # latest collision 'start' without its 'end'
    received: dict[str, int] = field(default_factory=dict)
    last_seen: float = 0.0  # time.monotonic() of the newest sample
    seen_at: dict[str, float] = field(default_factory=dict)  # kind → monotonic of its newest

    def _touch(self, kind: str) -> None:
        self.received[kind] = self.received.get(kind, 0) + 1
        self.last_seen = self.seen_at[kind] = time.monotonic()

    def on_raw(self, kind: str, payload: bytes) -> None:
        """Keep the newest payload of a lazily parsed topic ('state', 'truth')."""
        with self.lock:
            self._raw[kind] = payload
            self._touch(kind)

    def latest(self, kind: str) -> dict[str, Any] | None:
        """The newest valid message of a lazily parsed topic (caller holds the lock)."""
        raw = self._raw.pop(kind, None)
        if raw is not None:
            try:
                self._parsed[kind] = wire.decode_obj(kind, raw)
            except WireError:
                self.decode_errors += 1
        return self._parsed.get(kind)

    @property
    def last_state(self) -> dict[str, Any] | None:
        return self.latest("state")

    @property
    def last_truth(self) -> dict[str, Any] | None:
        return self.latest("truth")

    @property
    def joint_names(self) -> list[str]:
        state = self.latest("state")
        return list(state["name"]) if state else []

    def on_index(self, msg: dict[str, Any]) -> None:
        """One index message into the ring (1 kHz per robot: one row built as a list, which
        NumPy converts on assignment; a row of the wrong length raises ValueError)."""
        tau, N, s = msg.get("tau_ext") or [], msg.get("N") or [], msg.get("s") or []
        flags = msg.get("flags") or {}
        thr = msg.get("threshold") or {}
        n, k = len(tau), len(s)
        if len(N) != n:
            raise ValueError(f"index: {len(N)} values of N for {n} of tau_ext")
        row = [_num(msg.get("stamp")), _num(msg.get("score")), _num(thr.get("score")),
               _num(flags.get("cond")), _num(flags.get("null_dim")),
               float(bool(flags.get("contact"))), float(bool(flags.get("collision"))),
               *tau, *N, *s]
        with self.lock:
            if self.layout is None or (self.layout.n, self.layout.k) != (n, k):
                self.layout = IndexLayout(n, k)
                self.index = TraceRing(self.layout.width, self.capacity)
            assert self.index is not None
            self.index.append(row)
            self.last_index = msg
            self._touch("index")

    def on_alert(self, msg: dict[str, Any]) -> None:
        with self.lock:
            self.alert_count += 1
            entry = {**msg, "n": self.alert_count, "robot": self.robot_id,
                     "received": time.time()}
            self.alerts.append(entry)
            if msg.get("level") == "collision":
                self.active_alert = entry if msg.get("edge") == "start" else None
            self._touch("alert")

    def on_status(self, msg: dict[str, Any]) -> None:
        with self.lock:
            self.status = msg
            self._touch("status")

    def alerts_after(self, n: int) -> list[dict[str, Any]]:
        """Alerts whose ordinal is > n that are still in the history (caller holds the lock)."""
        if not self.alerts or self.alerts[-1]["n"] <= n:
            return []
        return [a for a in self.alerts if a["n"] > n]
