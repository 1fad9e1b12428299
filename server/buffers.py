"""Bounded per-robot buffers of live telemetry: the hub's ingest thread writes, the event loop
reads.

A `TraceRing` is a fixed-capacity numpy ring with a monotonically increasing write counter:
readers remember the counter they saw and ask for everything written since (`since`), which
is how the WebSocket stream builds min/max envelopes that lose no spike to decimation.
A `RobotFeed` holds one robot's rings, latest messages, alert history, threshold changes and
the simulator's ground-truth collision windows behind one lock, so the hub's ingest thread
only parses and copies (it never calls Zenoh or the event loop); 1 kHz `state` payloads are
only stored, and parsed (validated) when somebody reads them. The truth comes as the
simulator's 40 Hz `truth_summary` (its newest sample, and its collisions to the ms).

Two rings per robot: the full-rate `index` ring (the last minute at 1 kHz: CSV, zoomed-in
views; fed only while the hub takes the robot's index, see `hub.ZenohHub`) and the decimated
`history` ring: one row per `BUCKET_S` of stamp time holding each channel's min and max over
the bucket (the last `HISTORY_S`, 11 minutes), from the detector's `summary` messages
(`detector.summary`), which flow for every robot. `envelopes` bins either of them into a
requested number of points, so any span of the history can be drawn at screen resolution
without losing a spike.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import msgspec
import numpy as np

from detector import wire
from detector.errors import WireError
from detector.summary import BUCKET_S, IndexLayout, history_row, index_rows

#: seconds of 1 kHz history kept per robot
DEFAULT_CAPACITY = 60_000
#: seconds of decimated history kept per robot (in buckets of detector.summary.BUCKET_S)
HISTORY_S = 660.0
#: a latch release's alert and its audit are matched when received this close [s]
CLEAR_MATCH_S = 5.0
#: alerts, threshold changes and ground-truth collision windows kept per robot
ALERT_HISTORY = 2_000
EVENT_HISTORY = 1_000
#: the messages that carry samples of the robot's stream (its state and what was computed from it)
SAMPLE_KINDS = frozenset({"state", "truth", "truth_summary", "index", "summary"})


class TraceRing:
    """Rows of `width` float64 columns; column 0 is the stamp [s]."""

    def __init__(self, width: int, capacity: int = DEFAULT_CAPACITY) -> None:
        self.width = width
        self.capacity = capacity
        # np.empty: pages are mapped on first write, so a robot's rings cost memory and time
        # as they fill, not when it appears; readers only ever see rows that were written
        self._data = np.empty((capacity, width))
        self.count = 0  # rows ever written

    def append(self, row: np.ndarray | list[float]) -> None:
        """One row (NumPy converts a list of numbers; None becomes NaN)."""
        self._data[self.count % self.capacity] = row
        self.count += 1

    def extend(self, rows: np.ndarray) -> None:
        """(R, width) rows at once (the newest `capacity` of them if there are more)."""
        total, rows = rows.shape[0], rows[-self.capacity:]
        first = self.count + total - rows.shape[0]
        self._data[(first + np.arange(rows.shape[0])) % self.capacity] = rows
        self.count += total

    def since(self, start: int, limit: int | None = None) -> tuple[np.ndarray, int]:
        """Rows written at counter >= start (older ones are gone), and the current counter."""
        start = max(start, self.count - self.capacity, 0)
        stop = self.count if limit is None else min(self.count, start + limit)
        if stop <= start:
            return np.empty((0, self.width)), self.count
        idx = np.arange(start, stop) % self.capacity
        return self._data[idx].copy(), stop

    def all(self) -> np.ndarray:
        """Every row still held, oldest first."""
        return self.since(self.count - self.capacity)[0]

    def window(self, seconds: float) -> np.ndarray:
        """Rows whose stamp lies within `seconds` of the newest one, oldest first."""
        rows = self.all()
        if rows.shape[0] == 0:
            return rows
        return rows[rows[:, 0] >= rows[-1, 0] - seconds]

    def oldest_stamp(self) -> float | None:
        if self.count == 0:
            return None
        return float(self._data[max(self.count - self.capacity, 0) % self.capacity, 0])


def _num(value: Any) -> float:
    return float(value) if isinstance(value, (int, float)) else float("nan")


def _shape(msg: Any) -> tuple[int, int]:
    return len(msg.tau_ext), len(msg.s)


def bin_rows(t: np.ndarray, lo: np.ndarray, hi: np.ndarray, start: float, end: float,
             points: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Min / max of (T, C) `lo` / `hi` in `points` equal bins of [start, end] by stamp `t`.
    Returns the first stamp of each non-empty bin and the (B, C) min and max; bins are
    consecutive runs, so stamps that go back (a robot restart) still lose nothing."""
    keep = (t >= start) & (t <= end)
    t, lo, hi = t[keep], lo[keep], hi[keep]
    if t.shape[0] == 0:
        return t, lo, hi
    if t.shape[0] > points:
        b = np.floor((t - start) * (points / max(end - start, 1e-9))).astype(np.int64)
        b = np.minimum(b, points - 1)  # t == end belongs to the last bin
        cuts = np.flatnonzero(np.diff(b)) + 1
        starts = np.concatenate(([0], cuts))
        with np.errstate(invalid="ignore"):
            t = t[starts]
            lo = np.fmin.reduceat(lo, starts, axis=0)
            hi = np.fmax.reduceat(hi, starts, axis=0)
    return t, lo, hi


@dataclass
class RobotFeed:
    """Everything the dashboard knows about one robot. Guard all access with `lock`."""

    robot_id: str
    capacity: int = DEFAULT_CAPACITY
    lock: threading.Lock = field(default_factory=threading.Lock)
    index: TraceRing | None = None
    layout: IndexLayout | None = None
    #: decimated history, one row per summary: [first stamp, last stamp, min of columns 1..,
    #: max of columns 1..] (detector.summary.buckets' layout)
    history: TraceRing | None = None
    #: beside each history row (same counter): [samples in the bucket, the newest sample's
    #: latency.e2e_s], for the live stream of a robot taken by its summaries
    history_meta: TraceRing | None = None
    #: (stamp, q in model order) of the newest summary that carried a position
    _summary_q: tuple[float, list[float]] | None = None
    # state arrives at 1 kHz but only its newest sample is shown (3D view, 15 Hz): keep the
    # raw payload and parse it when read (and the newest truth, from its summaries)
    _raw: dict[str, bytes] = field(default_factory=dict)
    _parsed: dict[str, dict[str, Any] | None] = field(default_factory=dict)
    decode_errors: int = 0
    _last: Any = None  # newest index sample (a wire.Index), as a dict on demand (`last_index`)
    _last_dict: dict[str, Any] | None = None
    _thr: Any = None  # thresholds of the newest index sample (wire struct)
    status: dict[str, Any] | None = None
    info: dict[str, Any] | None = None
    detector_info: dict[str, Any] | None = None
    alerts: deque[dict[str, Any]] = field(default_factory=lambda: deque(maxlen=ALERT_HISTORY))
    alert_count: int = 0  # alerts ever received; each alert carries its ordinal as `n`
    active_alert: dict[str, Any] | None = None  # latest collision 'start' without its 'end'
    #: the services' `audit` messages (every command they received), each with its ordinal `n`
    audits: deque[dict[str, Any]] = field(default_factory=lambda: deque(maxlen=ALERT_HISTORY))
    audit_count: int = 0
    cleared_by: dict[str, Any] | None = None  # audit of the last clear that released a latch
    #: (stamp, threshold message) each time the thresholds in force changed
    thresholds: deque[tuple[float, dict[str, Any]]] = field(
        default_factory=lambda: deque(maxlen=EVENT_HISTORY))
    #: the simulator's collision windows: {"id", "link", "start", "end" (None: ongoing), "peak_force"}
    truth_windows: deque[dict[str, Any]] = field(
        default_factory=lambda: deque(maxlen=EVENT_HISTORY))
    _truth_open: dict[str, Any] | None = None  # the window open at the last summary's end
    _truth_seq: int | None = None  # seq of the last truth summary's newest sample
    received: dict[str, int] = field(default_factory=dict)
    #: time.monotonic() of the newest sample of the robot's stream (SAMPLE_KINDS: the
    #: detector's status, alerts and audits come without one, and a paused robot is stale)
    last_seen: float = 0.0
    seen_at: dict[str, float] = field(default_factory=dict)  # kind → monotonic of its newest

    def __post_init__(self) -> None:
        self._audited = threading.Condition(self.lock)  # notified by each audit received

    def _touch(self, kind: str, count: int = 1) -> None:
        self.received[kind] = self.received.get(kind, 0) + count
        self.seen_at[kind] = now = time.monotonic()
        if kind in SAMPLE_KINDS:
            self.last_seen = now

    def on_raw(self, kind: str, *payloads: bytes, count: int | None = None) -> None:
        """Samples of a lazily parsed topic ('state'), oldest first: the newest payload is
        kept (parsed when read), `count` (default: the payloads given) samples are counted."""
        with self.lock:
            self._raw[kind] = payloads[-1]
            self._touch(kind, len(payloads) if count is None else count)

    def on_truth_summaries(self, msgs: list[Any], received: float | None = None) -> None:
        """Validated `wire.TruthSummary` messages (oldest first): the newest truth sample,
        and the collision windows. A window goes on from one summary to the next when its
        span reaches the end of its bucket and the next bucket (the next seq) begins with
        a span of the same collision; anything else closes it."""
        if not msgs:
            return
        with self.lock:
            for m in msgs:
                self._truth_bucket(m)
            self._parsed["truth"] = msgspec.to_builtins(msgs[-1].last)
            self._touch("truth_summary", len(msgs))

    def _truth_bucket(self, m: Any) -> None:
        was_open, self._truth_open = self._truth_open, None
        first = m.collisions[0] if m.collisions else None
        goes_on = (was_open is not None and self._truth_seq is not None
                   and m.first_seq == self._truth_seq + 1 and first is not None
                   and first.id == was_open["id"] and first.start == m.first_stamp)
        if was_open is not None and not goes_on:  # it ended at its last sample
            was_open["end"] = was_open["last"]
        self._truth_seq = m.seq
        for i, span in enumerate(m.collisions):
            if i == 0 and goes_on:
                w = was_open
                w["last"], w["peak_force"] = span.end, max(w["peak_force"], span.peak_force)
            else:
                w = {"id": span.id, "link": span.link, "start": span.start, "end": None,
                     "last": span.end, "peak_force": span.peak_force}
                self.truth_windows.append(w)
            if span.end == m.stamp:
                self._truth_open = w  # it may go on in the next bucket
            else:
                w["end"] = w["last"]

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

    def last_position(self) -> tuple[list[str], list[float], float] | None:
        """(joint names, q [rad], stamp [s]) of the newest joint positions known (caller holds
        the lock): the 1 kHz state while it is taken, else the newest summary's `position`
        in the order of the detector's model."""
        if not self._stale("state"):
            state = self.latest("state")
            if state is not None:
                return list(state["name"]), list(state["position"]), float(state["stamp"])
        if self._summary_q is None:
            return None
        names = self.model_joint_names()
        stamp, q = self._summary_q
        if not names or len(names) != len(q):
            return None
        return names, list(q), stamp

    def model_joint_names(self) -> list[str]:
        """Joint names in the order of the robot's model (that of summaries and index
        vectors), from the detector's or the robot's info; [] before either answered."""
        return list((self.detector_info or self.info or {}).get("joint_names") or [])

    @property
    def joint_names(self) -> list[str]:
        state = self.latest("state")
        return list(state["name"]) if state else self.model_joint_names()

    @property
    def last_index(self) -> dict[str, Any] | None:
        """The newest index sample as plain JSON values (caller holds the lock)."""
        if self._last_dict is None and self._last is not None:
            self._last_dict = msgspec.to_builtins(self._last)
        return self._last_dict

    def newest_index(self) -> Any:
        """The newest index sample (a `wire.Index`: of the full-rate index or of the newest
        summary), None before any (caller holds the lock)."""
        return self._last

    def on_index(self, msg: dict[str, Any] | Any, received: float | None = None) -> None:
        """One index sample: a `wire.Index`, or its dict (then validated as `wire.Index`:
        ValueError if it is not a valid index message)."""
        if isinstance(msg, dict):
            msg = msgspec.convert(msg, wire.Index)
        self.on_indexes([msg], received)

    def on_indexes(self, msgs: list[Any], received: float | None = None) -> None:
        """Validated index samples (`wire.Index`, oldest first) into the ring in one go.
        `received`: wall-clock time the dashboard took them off Zenoh [s] (default: now)."""
        if not msgs:
            return
        received = time.time() if received is None else received
        with self.lock:
            start = 0
            for i in range(1, len(msgs) + 1):  # runs of one shape (a new arm: a new layout)
                if i == len(msgs) or _shape(msgs[i]) != _shape(msgs[start]):
                    self._append_run(msgs[start:i], received)
                    start = i
            self._newest(msgs[-1])
            self._touch("index", len(msgs))

    def on_summaries(self, msgs: list[Any], received: float | None = None) -> None:
        """Validated `wire.Summary` messages (oldest first): one history row each; the newest
        sample they carry stands for the robot while its full-rate index is not taken."""
        if not msgs:
            return
        received = time.time() if received is None else received
        with self.lock:
            for m in msgs:
                lay = self._layout(m.last)
                assert self.history is not None and self.history_meta is not None
                self.history.append(history_row(lay, m, received))
                self.history_meta.append([m.count, m.last.latency.e2e_s])
                if self._last is None or m.stamp > self._last.stamp or self._stale("index"):
                    self._newest(m.last)
                if m.position is not None:
                    self._summary_q = (m.stamp, m.position)
            self._touch("summary", len(msgs))

    @property
    def full_rate(self) -> bool:
        """Its full-rate index flows (the hub takes the robot at full rate)."""
        return not self._stale("index")

    def _stale(self, kind: str, after_s: float = 1.0) -> bool:
        seen = self.seen_at.get(kind)
        return seen is None or time.monotonic() - seen > after_s

    def _newest(self, msg: Any) -> None:
        """`msg` (a wire.Index) is the newest sample: shown, and its thresholds tracked."""
        self._last, self._last_dict = msg, None
        self._track_threshold(msg)

    def _track_threshold(self, msg: Any) -> None:
        """Note the thresholds of `msg` if they changed (a struct comparison: cheap while
        they stay the same)."""
        if msg.threshold != self._thr:
            self._thr = msg.threshold
            self.thresholds.append((msg.stamp, msgspec.to_builtins(msg.threshold)))

    def _layout(self, msg: Any) -> IndexLayout:
        """The layout of `msg`'s shape; a new shape (another arm) starts both rings afresh."""
        n, k = _shape(msg)
        if self.layout is None or (self.layout.n, self.layout.k) != (n, k):
            self.layout = IndexLayout(n, k)
            self.index = TraceRing(self.layout.width, self.capacity)
            self.history = TraceRing(2 * self.layout.width, int(HISTORY_S / BUCKET_S))
            self.history_meta = TraceRing(2, self.history.capacity)
        return self.layout

    def _append_run(self, msgs: list[Any], received: float) -> None:
        lay = self._layout(msgs[0])
        assert self.index is not None
        self.index.extend(index_rows(lay, msgs, received))
        for m in msgs:
            self._track_threshold(m)

    @staticmethod
    def _ring_span(ring: TraceRing | None, newest_col: int) -> tuple[float, float] | None:
        """(oldest stamp, newest stamp) of a ring; the newest is in column `newest_col`
        (the index ring: 0; the history: 1, a bucket's last stamp)."""
        if ring is None or ring.count == 0:
            return None
        oldest = ring.oldest_stamp()
        assert oldest is not None
        return oldest, float(ring.since(ring.count - 1)[0][0, newest_col])

    def _raw_span(self) -> tuple[float, float] | None:
        return self._ring_span(self.index, 0)

    def _hist_span(self) -> tuple[float, float] | None:
        return self._ring_span(self.history, 1)

    def span(self) -> tuple[float, float] | None:
        """Oldest and newest stamp the feed can show [s] (caller holds the lock)."""
        spans = [s for s in (self._raw_span(), self._hist_span()) if s is not None]
        if not spans:
            return None
        return min(s[0] for s in spans), max(s[1] for s in spans)

    def envelopes(self, start: float, end: float, points: int) -> dict[str, Any] | None:
        """Min / max of every column over [start, end] in at most `points` bins: from the
        full-rate ring where it reaches back to `start` and is current, else from the
        decimated history (with the full-rate rows newer than it). Returns columns, stamps
        (first of each bin), (B, W) `min` / `max` arrays, the source ('raw' or 'history',
        with its resolution [s]) and whether its rows were binned to `points`; None before
        any sample. Caller holds the lock."""
        if self.layout is None or self.index is None or self.history is None:
            return None
        raw, hist = self._raw_span(), self._hist_span()
        if raw is None and hist is None:
            return None
        if raw is not None and (hist is None or (raw[1] >= hist[1] - BUCKET_S and (
                start >= raw[0] or hist[0] >= raw[0] - BUCKET_S))):
            rows = self.index.all()
            t, lo, hi, source, res = rows[:, 0], rows, rows, "raw", 1e-3
        else:
            h = self.history.all()
            tail = self.index.all() if raw is not None else np.empty((0, self.layout.width))
            tail = tail[tail[:, 0] > h[-1, 1]]  # full rate where the history ends
            w = self.layout.width
            t = np.concatenate([h[:, 0], tail[:, 0]])
            lo = np.concatenate([np.concatenate([h[:, :1], h[:, 2:w + 1]], axis=1), tail])
            hi = np.concatenate([np.concatenate([h[:, :1], h[:, w + 1:]], axis=1), tail])
            source, res = "history", BUCKET_S
        binned = np.count_nonzero((t >= start) & (t <= end)) > points
        t, lo, hi = bin_rows(t, lo, hi, start, end, points)
        if binned:
            res = max(res, (end - start) / points)
        return {"columns": self.layout.columns(), "t": t, "min": lo, "max": hi,
                "source": source, "resolution_s": res, "binned": bool(binned)}

    def _entry(self, msg: dict[str, Any], n: int) -> dict[str, Any]:
        """A message as kept: with its ordinal `n`, the robot and when it was received."""
        return {**msg, "n": n, "robot": self.robot_id, "received": time.time()}

    def on_alert(self, msg: dict[str, Any]) -> None:
        with self.lock:
            self.alert_count += 1
            entry = self._entry(msg, self.alert_count)
            self.alerts.append(entry)
            if msg.get("level") == "collision":
                self.active_alert = entry if msg.get("edge") == "start" else None
                if msg.get("rule") == "clear":
                    self._name_clearer()
            self._touch("alert")

    def on_audit(self, msg: dict[str, Any]) -> None:
        with self.lock:
            self.audit_count += 1
            entry = self._entry(msg, self.audit_count)
            self.audits.append(entry)
            self._audited.notify_all()
            if (msg.get("command") == "detector/clear" and not msg.get("error")
                    and (msg.get("before") or {}).get("collision")
                    and not (msg.get("after") or {}).get("collision")):
                self.cleared_by = entry
                self._name_clearer()
            self._touch("audit")

    def wait_audit(self, after: int, command: str, client: str | None, body: Any,
                   timeout: float) -> dict[str, Any] | None:
        """The first audit after ordinal `after` of `command` ("<service>/<verb>") with this
        body, sent for `client`: the service's answer to a command we published; None if
        none arrives within `timeout` [s]."""
        deadline = time.monotonic() + timeout
        with self._audited:
            while True:
                hit = next((a for a in self.audits if a["n"] > after
                            and a.get("command") == command and a.get("client") == client
                            and a.get("body") == body), None)
                left = deadline - time.monotonic()
                if hit is not None or left <= 0.0:
                    return hit
                self._audited.wait(left)

    def _name_clearer(self) -> None:
        """The collision end of a `clear` says who cleared it (its audit, which arrives on
        another key just before or after it). Caller holds the lock."""
        by = self.cleared_by
        end = next((a for a in reversed(self.alerts) if a.get("rule") == "clear"
                    and a.get("level") == "collision"), None)
        if by is None or end is None or abs(end["received"] - by["received"]) > CLEAR_MATCH_S:
            return
        end["cleared_by"] = by["identity"] + (f" for {by['client']}" if by.get("client") else "")

    def on_status(self, msg: dict[str, Any]) -> None:
        with self.lock:
            self.status = msg
            self._touch("status")

    def alerts_after(self, n: int) -> list[dict[str, Any]]:
        """Alerts whose ordinal is > n that are still in the history (caller holds the lock)."""
        if not self.alerts or self.alerts[-1]["n"] <= n:
            return []
        return [a for a in self.alerts if a["n"] > n]

    def events_in(self, start: float, end: float) -> dict[str, list[Any]]:
        """Alerts, threshold changes and truth collision windows touching [start, end]
        (a threshold change before `start` is included: it was in force then). Caller holds
        the lock."""
        alerts = [a for a in self.alerts if start <= _num(a.get("stamp")) <= end]
        thr = [[s, t] for s, t in self.thresholds if s <= end]
        first = max((i for i, (s, _) in enumerate(thr) if s <= start), default=0)
        windows = [{k: v for k, v in w.items() if k != "last"} for w in self.truth_windows
                   if w["start"] <= end and (w["end"] is None or w["end"] >= start)]
        return {"alerts": alerts, "thresholds": thr[first:], "truth_windows": windows}
