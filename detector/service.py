"""`nullguard detect`: the detector as a Zenoh service, one `Detector` per robot.

A thin adapter: it moves bytes and calls the pure pieces, which are testable without Zenoh:
`sequence.StreamGuard` (duplicate / restart / out of order / stamp / gap per sample),
`health.StreamHealth` (counters, latency windows, lag; renders `status`), `resolve`
(which model for a new robot) and `decision.Detector` (the numerics). Data flow:

    <prefix>/robot/<robots>/state ──RingChannel──▶ worker thread ──▶ Detector.step ──▶ index, alert
                                                                            └──▶ summary (40 Hz)
    cmd/detector/*, info/detector ──channels──▶ control thread (transport.Poller) ──▶ status (1 Hz)

`summary` (detector.summary) folds the published index samples into buckets of BUCKET_S: what
a fleet view or a long history takes instead of every robot's 1 kHz index.

The worker takes every sample waiting at each wake-up (up to BATCH_MAX) and handles them
stage by stage: decode all, step all, publish all. With many robots that keeps each stage's
code hot in the CPU caches and lets Zenoh put the index messages that leave together into
one batch (`index` is not `express`; on an idle link Zenoh still sends at once). The batch's
index, summary and alert messages are encoded first and put together at its end (up to
OUTBOX_MAX at a time, in their order): a put that finds Zenoh's transmit thread idle wakes
it, and puts spaced by our own work woke it for nearly every message. With 10 robots
(`python -m bench.bench_pipeline --levels 10`) that took the index latency's p99 from
7–11 ms to 3 ms and the detector's CPU from 0.86–1.0 to 0.8 cores.

Zenoh callbacks never call Zenoh: every subscriber / queryable uses a channel handler and our
own threads publish. The ring channel drops the oldest samples if the worker falls behind;
such losses show up as gaps in `seq` (`dropped`) and as `lagging`.

Extending it: `robots` (a key-expression chunk, default `*`) selects the robots this process
serves; `on_robot_ready(robot_id)` / `on_robot_stop(robot_id)` run on the worker thread when a
robot's detector is installed / when the service stops (liveliness tokens, leases, audit).

Shards and failover (`detector.lease`, `detector.monitor`): `--robots` (one key expression
on the robot id, or a list) picks the robots; for each robot ready this detector holds a
monitor token, and only the robot's active detector (the lowest alive id) publishes its
index, alerts and status, each with its detector id as the Zenoh attachment. A standby runs
the same observer, follows the latch the alerts announce, and takes over at once when the
active token disappears.

Clock assumption: `state.stamp` is the publisher's wall clock (Unix time); `e2e_s = publish
time − stamp` is only meaningful when both clocks agree (same machine, or NTP/PTP).
"""

from __future__ import annotations

import contextlib
import dataclasses
import faulthandler
import gc
import logging
import math
import os
import queue
import socket
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from . import wire
from .decision import (
    DetectionResult,
    Detector,
    DetectorConfig,
    Event,
    compile_kernels,
    fit_config,
    numbers,
)
from .errors import NullguardError, WireError
from .health import StreamHealth
from .latches import LatchStore
from .lease import Lease, Shard, Told, state_before, takeover_edges
from .model import RobotModel
from .monitor import Monitors
from .resolve import given_model, resolve_model
from .ros2 import joint_prefixes
from .sequence import StreamGuard, Verdict
from .settings import DetectorSettings
from .summary import BUCKET_S, Summarizer
from .transport import Command, Keys, Poller, audit_line, command_of, open_session, undeclare

log = logging.getLogger("nullguard.detect")

RING_CAPACITY = 20000  # samples buffered between Zenoh and the worker (2 s of 10 robots)
PENDING_CAPACITY = 5000  # samples kept per robot while its model is being resolved
#: the sample step of a robot is measured on its first RATE_SAMPLES samples (steps up to
#: RATE_MAX_STEP_S [s]); a median step more than RATE_TOLERANCE off the config's dt, or one
#: at which its gain overshoots, fits the config to it (`DetectorService._fit_rate`)
RATE_SAMPLES, RATE_MAX_STEP_S, RATE_TOLERANCE = 50, 0.5, 0.25
HOLD_CAPACITY = 5000  # outputs kept per robot while a handover request is answered
RETRY_INFO_S = 5.0
SUMMARY_IDLE_S = 4 * BUCKET_S  # a bucket no sample reached for this long is published
BATCH_MAX = 256  # samples taken from the ring per worker wake-up
OUTBOX_MAX = 32  # a batch's messages put together, at most (bounds how long they wait)
LATENCY_NOTE_S = 0.01  # a status window's latency p99 above this is logged
SWITCH_INTERVAL_S = 5e-4  # GIL switch interval of the `nullguard detect` process
#: a worker that spends this long on one batch is stuck [s] (more than any compile or load of
#: the kernels from Numba's cache on a loaded machine): the service prints every thread's
#: stack and stops (its tokens go, so a standby takes over and the dashboard shows the robots
#: NOT MONITORED instead of a detector that looks ready and sees nothing)
WORKER_STALL_S = 30.0


class _RateLog:
    """Log the first occurrence of each (robot, reason), then at most one line per `period`."""

    def __init__(self, period: float = 5.0):
        self.period = period
        self._last: dict[tuple[str, str], tuple[float, int]] = {}

    def __call__(self, robot: str, reason: str, msg: str, level: int = logging.WARNING) -> None:
        now = time.monotonic()
        last, skipped = self._last.get((robot, reason), (-1e9, 0))
        if now - last >= self.period:
            more = f" (+{skipped} more since last report)" if skipped else ""
            log.log(level, "robot %s: %s: %s%s", robot, reason, msg, more)
            self._last[(robot, reason)] = (now, 0)
        else:
            self._last[(robot, reason)] = (last, skipped + 1)


@dataclass
class RobotStream:
    """One robot as the service sees it: its detector, stream guard, health and publisher."""

    robot_id: str
    health: StreamHealth
    guard: StreamGuard = field(default_factory=StreamGuard)
    detector: Detector | None = None
    model: RobotModel | None = None
    source: str = "none"
    contact: bool = False  # decision state after the last processed sample
    collision: bool = False
    # model resolution
    pending: deque = field(default_factory=lambda: deque(maxlen=PENDING_CAPACITY))
    resolving: bool = False
    failed_at: float | None = None
    perms: dict[tuple[str, ...], np.ndarray | bool | None] = field(default_factory=dict)
    threshold: wire.Threshold | None = None  # None: rebuilt from the detector's config
    index_pub: Any = None
    summary_pub: Any = None
    # the published index samples in buckets (detector.summary): the worker adds, the
    # control thread flushes a bucket the stream left open
    summarizer: Summarizer = field(default_factory=Summarizer)
    summary_lock: threading.Lock = field(default_factory=threading.Lock)
    summary_at: float = 0.0  # time.monotonic() of the last sample added
    ignored: frozenset[str] = frozenset()  # locked joints that samples may carry
    # lease (detector.lease): only the active detector of a robot publishes for it
    lease: Lease | None = None
    active: bool = False  # as of the last sample published
    told: Told = field(default_factory=Told)  # what the robot's alerts told the bus
    # outputs held during our handover request: (seq, stamp, index, events, contact,
    # collision, q), published from the seq the answer gives, dropped before it
    held: deque = field(default_factory=lambda: deque(maxlen=HOLD_CAPACITY))
    # alerts of the detector we handed over to, for seqs after our range that we have not
    # reached yet: mirrored once we step down (dropping them lost a latch to carry later)
    deferred: deque = field(default_factory=lambda: deque(maxlen=HOLD_CAPACITY))
    # the stream's step, measured on its first RATE_SAMPLES samples (`_fit_rate`)
    steps: list[float] = field(default_factory=list)
    rate_left: int = 0  # samples still to measure (0: done)


#: what a command changed: before, after, why it was refused (None: applied)
_Change = tuple[dict[str, Any] | None, dict[str, Any] | None, str | None]

#: what `_process` hands to `_publish`: stream, sample, receipt time, result, compute [s],
#: events, q in the model's joint order
_Output = tuple[RobotStream, wire.State, float, DetectionResult, float, list[Event],
                np.ndarray]


class DetectorService:
    """Subscribes to the robots' state, publishes index / alert / status per robot."""

    def __init__(self, settings: DetectorSettings, session: Any = None,
                 config: DetectorConfig | None = None, robots: str | None = None):
        import zenoh

        self._zenoh = zenoh
        self.settings = settings
        # the --robot model (of robots whose info gets no answer), checked before anything
        # starts, not at the first such robot: a name that is no preset, or a URDF that does
        # not load, is the command's error
        self._given = given_model(settings.robot, settings.ee_frame, tuple(
            settings.locked_joints)).model if settings.robot else None
        self.keys = Keys(settings.prefix)
        self.shard = Shard(settings.robots if robots is None else robots)
        self.robots = self.shard.subscription()  # the router filters by it; `shard` too
        self._own_session = session is None
        self.session = session if session is not None else open_session(settings, "detector")
        self.config = config or settings.detector_config
        # the collisions latched here, in a file: a latch survives a restart (detector.latches)
        self.latches = LatchStore(settings.state_dir, settings.prefix) \
            if settings.state_dir is not None else None
        self.detector_id = settings.detector_id or default_detector_id()
        self.monitors = Monitors(self.session, self.keys, self.shard, self.detector_id,
                                 settings.handover, self._told_of)
        # built once: a bytes attachment is converted to a ZBytes on every put (~0.4 µs)
        self._attachment = zenoh.ZBytes(self.monitors.attachment)
        self.streams: dict[str, RobotStream] = {}
        self._resolved: queue.SimpleQueue = queue.SimpleQueue()
        self._commands: queue.SimpleQueue = queue.SimpleQueue()
        self._stop = threading.Event()
        self._ratelog = _RateLog()
        self._pubs: dict[tuple[str, str], Any] = {}
        self._lock = threading.Lock()  # guards self.streams' dict and the publisher cache
        self._threads: list[threading.Thread] = []
        self._robot_of_key: dict[str, str] = {}  # state key expression → robot id (worker)
        self._entities: list[Any] = []  # subscribers, queryable, token: undeclared at stop
        self._state_sub: Any = None
        self._batch_since = 0.0  # monotonic start of the worker's current batch (0: idle)
        #: (publisher, payload) of the worker's current batch, put at its end (`_send`); None
        #: outside a batch, and always for other threads
        self._outbox: list[tuple[Any, bytes]] | None = None
        self._worker_ident = -1
        #: held by the worker over each batch, and by the control thread over the commands it
        #: applies while the worker waits for samples: the streams' state has one writer
        self._work_lock = threading.Lock()
        self.stall_s = WORKER_STALL_S
        self.stuck = False  # a thread of ours was still running when `stop` returned

    # hooks (worker thread) -------------------------------------------------------------------
    def on_robot_ready(self, robot_id: str) -> None:
        """A robot's detector was installed: join its lease (index / alerts start when this
        detector is its active one)."""
        self.streams[robot_id].lease = self.monitors.watch(robot_id, time.monotonic())

    def on_robot_stop(self, robot_id: str) -> None:
        """The service stops serving this robot."""

    def _told_of(self, robot_id: str) -> tuple[bool, bool]:
        told = self.streams[robot_id].told
        return told.contact, told.collision

    # lifecycle ----------------------------------------------------------------------------
    def start(self) -> DetectorService:
        zenoh, keys, session = self._zenoh, self.keys, self.session
        _warm_up(self._given, self.config)
        # Everything loaded so far (numpy, Pinocchio, Numba...) is long-lived: keep it out of
        # the cyclic GC's full collections, which would otherwise cost milliseconds of p99.
        gc.collect()
        gc.freeze()
        self.monitors.start()  # before the state: the tokens alive are known by the first
        self._state_sub = session.declare_subscriber(
            keys.state(self.robots), zenoh.handlers.RingChannel(RING_CAPACITY))
        commands = session.declare_subscriber(keys.cmd(self.robots, "detector", "**"),
                                              zenoh.handlers.FifoChannel(256))
        queryable = session.declare_queryable(keys.detector_info(self.robots),
                                              zenoh.handlers.FifoChannel(64))
        token = session.liveliness().declare_token(keys.service("detector"))
        self._entities = [token, self._state_sub, commands, queryable]
        worker = threading.Thread(target=self._work, name="detect-worker", daemon=True)
        worker.start()
        control = (Poller(name="detect-control").on(commands, self._on_command)
                   .on(queryable, self._on_query)
                   .every(self.settings.status_period, self.publish_status))
        self._threads = [worker, control.start(self._stop)]
        log.info("detector %s listening on %s", self.detector_id, keys.state(self.robots))
        return self

    def stop(self) -> None:
        """Undeclare everything, join the threads and close the session (if we opened it)."""
        self._stop.set()
        self.monitors.stop()  # tokens first: a standby takes over at once
        undeclare(*self._entities)
        for t in self._threads:
            t.join(timeout=5.0)
        stuck = [t.name for t in self._threads if t.is_alive()]
        for st in list(self.streams.values()):
            self.on_robot_stop(st.robot_id)
            h = st.health
            if st.detector is None:  # its samples were fine: there was nothing to run them
                log.info("robot %s: not analysed (%s): %d samples discarded", st.robot_id,
                         h.refused or "its model was still being resolved", h.invalid)
                continue
            log.info("robot %s: %d samples, %d invalid, %d dropped, %d restarts, %d gaps",
                     st.robot_id, h.samples, h.invalid, h.dropped, h.restarts, h.gaps)
        with self._lock:
            pubs, self._pubs = list(self._pubs.values()), {}
        undeclare(*pubs)
        self.stuck = bool(stuck)
        if stuck:  # closing the session under a thread inside a Zenoh call crashes the process
            log.error("threads still running at stop: %s; the session is left open",
                      ", ".join(stuck))
        elif self._own_session:
            self.session.close()
        log.info("detector stopped")

    def run(self, stop: threading.Event) -> None:
        """Start, wait until `stop` is set, then stop."""
        self.start()
        try:
            while not stop.wait(0.2):
                if not all(t.is_alive() for t in self._threads):
                    raise NullguardError("a detector thread died; see the log")
                self.check_worker(time.monotonic())
        finally:
            self.stop()

    def check_worker(self, now: float) -> None:
        """Raise (after printing every thread's stack to stderr) if the worker has been on one
        batch for more than `self.stall_s`: a detector that sees nothing must not look alive."""
        since = self._batch_since
        if since and now - since > self.stall_s:
            log.error("the detector worker is stuck: %.1f s on one batch; the threads' stacks "
                      "follow, then the detector stops", now - since)
            faulthandler.dump_traceback(all_threads=True)
            raise NullguardError(f"detector worker stuck for {now - since:.1f} s")

    # publishing ---------------------------------------------------------------------------
    def _pub(self, robot_id: str, topic: str):
        key = (robot_id, topic)
        pub = self._pubs.get(key)
        if pub is None:
            zenoh = self._zenoh
            # DROP: a subscriber that cannot keep up (or has stopped reading) loses samples
            # itself (it sees the seq gaps; every index sample carries the latched state) and
            # never holds up the detector. With BLOCK one such peer stalled every robot's
            # index, alerts and status for seconds at a time (tests/test_slow_subscriber.py).
            with self._lock:
                pub = self._pubs.get(key)
                if pub is None:
                    pub = self._pubs[key] = self.session.declare_publisher(
                        self.keys.robot(robot_id, topic),
                        encoding=zenoh.Encoding.APPLICATION_JSON,
                        congestion_control=zenoh.CongestionControl.DROP, express=False)
        return pub

    def _send(self, pub: Any, payload: bytes) -> None:
        """Put `payload` now, or, from the worker inside a batch, at the batch's end after the
        messages before it (other threads always put at once)."""
        box = self._outbox
        if box is None or threading.get_ident() != self._worker_ident:
            pub.put(payload, attachment=self._attachment)
            return
        box.append((pub, payload))
        if len(box) >= OUTBOX_MAX:
            self._flush_outbox()

    def _flush_outbox(self) -> None:
        box = self._outbox
        if box:
            self._outbox = []
            attachment = self._attachment
            for pub, payload in box:
                pub.put(payload, attachment=attachment)

    def _alert(self, st: RobotStream, seq: int, ev: Event, rule: str | None) -> None:
        if st.told.get(ev.level) == (ev.edge == "start"):
            return  # the bus knows already (told by us or by the detector before us)
        alert = wire.Alert(stamp=ev.stamp, seq=seq, level=ev.level, edge=ev.edge, rule=rule,
                           peak_score=float(ev.peak_score))
        st.told.on_alert(ev.level, ev.edge)
        self._send(self._pub(st.robot_id, "alert"), wire.encode(alert))
        if ev.level == "collision" and self.latches is not None:
            self.latches.latched(st.robot_id, {
                "seq": seq, "stamp": ev.stamp, "rule": rule, "peak_score": alert.peak_score,
                "detector": self.detector_id} if ev.edge == "start" else None)
        log.info("robot %s: %s %s at %s (rule %s, peak score %.2f)", st.robot_id, ev.level,
                 ev.edge, clock_text(ev.stamp), rule, ev.peak_score)

    # worker: the hot path -------------------------------------------------------------------
    def _work(self) -> None:
        sub = self._state_sub
        try:
            for first in sub:  # ends when the subscriber is undeclared
                t_recv = time.time()
                batch = [(str(first.key_expr), first.payload.to_bytes())]
                while len(batch) < BATCH_MAX:  # whatever else is already waiting
                    more = sub.try_recv()
                    if more is None:
                        break
                    batch.append((str(more.key_expr), more.payload.to_bytes()))
                self._batch_since = time.monotonic()
                with self._work_lock:
                    self._drain_control()
                    self._on_batch(batch, t_recv)
                self._batch_since = 0.0
                if self._stop.is_set():
                    break
        except Exception:
            if not self._stop.is_set():
                log.exception("detector worker crashed")
                raise

    def _on_batch(self, samples: list[tuple[str, bytes]], t_recv: float) -> None:
        """The (key, payload) samples waiting at one wake-up, stage by stage (decode all,
        step all, publish all); `t_recv`: when the first was received."""
        robots = self._robot_of_key
        ready = []
        for key, payload in samples:
            robot_id = robots.get(key)
            if robot_id is None:
                try:
                    robot_id, _ = self.keys.parse(key)
                except ValueError:
                    continue
                if not self.shard.matches(robot_id):  # a list of patterns: not ours
                    robot_id = ""
                if len(robots) < 100_000:
                    robots[key] = robot_id
            if not robot_id:
                continue
            item = self._decode(robot_id, payload, t_recv)
            if item is not None:
                ready.append(item)
        outputs = [out for st, msg in ready if (out := self._process(st, msg, t_recv))]
        self._outbox, self._worker_ident = [], threading.get_ident()
        try:
            for out in outputs:
                self._publish(*out)
        finally:
            try:
                self._flush_outbox()
            finally:
                self._outbox = None

    def _on_state(self, robot_id: str, payload: bytes, t_recv: float) -> None:
        """One sample, start to end (benchmarks; the worker goes through `_on_batch`)."""
        item = self._decode(robot_id, payload, t_recv)
        out = self._process(*item, t_recv) if item is not None else None
        if out is not None:
            self._publish(*out)

    def _drain_control(self) -> None:
        """Models resolved, commands received and the lease events since the last batch
        (worker thread)."""
        snapshots, alerts, answered = self.monitors.poll(time.monotonic())
        for robot_id, answer in answered:
            self._answered(robot_id, answer)
        told_at = {}
        for robot_id, index in snapshots:
            told_at[robot_id] = index.seq
            self._mirror_index(robot_id, index)
        for robot_id, alert in alerts:  # an alert not after the index is in its flags
            if alert.seq > told_at.get(robot_id, -1):
                self._mirror(robot_id, alert)
        while not self._resolved.empty():
            self._install(*self._resolved.get_nowait())
        self._drain_commands()

    def _drain_commands(self) -> None:
        """Apply the commands received (under `_work_lock`: the worker, or the control thread
        while the worker waits for samples)."""
        while not self._commands.empty():
            self._apply_command(self._commands.get_nowait())

    def _stream(self, robot_id: str) -> RobotStream:
        st = self.streams.get(robot_id)
        if st is None:
            s = self.settings
            with self._lock:
                st = self.streams[robot_id] = RobotStream(
                    robot_id, StreamHealth(lag_after=s.lag_after, late_after=s.late_after))
            log.info("robot %s: first sample", robot_id)
        return st

    def _invalid(self, st: RobotStream, reason: str, text: str) -> None:
        st.health.count_invalid(reason, text)
        self._ratelog(st.robot_id, reason, text)

    def _decode(self, robot_id: str, payload: bytes, t_recv: float
                ) -> tuple[RobotStream, wire.State] | None:
        """(stream, message) ready to process; None if invalid (counted) or kept until the
        robot's model is resolved."""
        st = self._stream(robot_id)
        try:
            msg = wire.decode(wire.State, payload)
        except WireError as exc:
            self._invalid(st, exc.reason, str(exc))
            return None
        if st.detector is not None:
            return st, msg
        if not st.resolving and st.failed_at is not None \
                and time.monotonic() - st.failed_at < RETRY_INFO_S:
            st.health.count_invalid("model", st.health.refused or "no model for this robot")
            return None
        if not st.resolving:
            st.resolving = True
            threading.Thread(target=self._resolve, args=(robot_id, msg.name),
                             name=f"resolve-{robot_id}", daemon=True).start()
        if len(st.pending) == PENDING_CAPACITY:  # the oldest is pushed out: say so
            st.health.count_invalid("model", "sample buffer full while the model is resolved")
        st.pending.append((msg, t_recv))
        return None

    def _process(self, st: RobotStream, msg: wire.State, t_recv: float) -> _Output | None:
        """Joint order, sequence and time checks, then Detector.step; what `_publish` sends
        (None: the sample is dropped, and counted)."""
        det, model = st.detector, st.model
        assert det is not None and model is not None
        rid = st.robot_id
        perm = st.perms.get(msg.name, False)
        if perm is False:
            perm = _permutation(msg.name, model.joint_names, st.ignored)
            prefix = self.settings.joint_prefix
            if perm is None and prefix:  # the model's joints under the prefix
                perm = _permutation(msg.name, tuple(prefix + j for j in model.joint_names),
                                    frozenset(prefix + j for j in st.ignored))
            if len(st.perms) < 16:
                st.perms[msg.name] = perm
        if perm is None:
            unknown = sorted(set(msg.name) - set(model.joint_names) - st.ignored)
            missing = sorted(set(model.joint_names) - set(msg.name))
            prefixes = joint_prefixes(msg.name, model.joint_names)
            self._invalid(st, "unknown_joints", "joint names do not match the model: "
                          f"unknown {unknown}, missing {missing}" + (
                              f"; they hold the model's joints under the prefix(es) {prefixes}:"
                              f" run the detector with --joint-prefix {prefixes[0]}, or publish "
                              "the model's names (nullguard ros2-bridge / play / analyze "
                              "--joint-prefix map them)" if prefixes else ""))
            return None
        if st.rate_left:
            det = self._fit_rate(st, det, msg.stamp)
        check = st.guard.check(msg.seq, msg.stamp, det.config.max_gap_s)
        verdict = check.verdict
        events: list[Event] = []
        if verdict is Verdict.STAMP:
            st.guard.refused(msg.seq)
            self._invalid(st, "stamp", f"stamp {msg.stamp!r} not after "
                          f"{st.guard.last_stamp!r} at seq {msg.seq}")
            return None
        st.health.count(check)
        if verdict is Verdict.DUPLICATE or verdict is Verdict.OUT_OF_ORDER:
            self._ratelog(rid, verdict.value, f"seq {msg.seq} after {st.guard.last_seq}; "
                          "dropped", logging.INFO)
            return None
        if verdict is Verdict.RESTART:
            self._ratelog(rid, "restart", f"seq went back {st.guard.last_seq} → {msg.seq}: "
                          "robot restarted, observer re-initialized", logging.INFO)
            events.extend(self._end_events(st, msg.stamp, "restart"))
            det.reset()
        else:
            if check.dropped:
                self._ratelog(rid, "dropped", f"{check.dropped} samples missing before seq "
                              f"{msg.seq}")
            if check.gap:  # Detector.step re-initializes its observer on this gap
                self._ratelog(rid, "gap", f"{msg.stamp - (st.guard.last_stamp or 0.0):.3f} s "
                              f"without samples before seq {msg.seq}: observer "
                              "re-initialized", logging.INFO)
        # one writable, C-contiguous float64 vector each: the one signature the kernels have
        # (msgspec gives lists of floats; three 1-D conversions are cheaper than one (3, n)
        # array unpacked into row views; a 1-D `take` is a contiguous copy)
        q, dq, tau = np.array(msg.position), np.array(msg.velocity), np.array(msg.effort)
        if perm is not True:
            q, dq, tau = q.take(perm), dq.take(perm), tau.take(perm)
        t0 = time.perf_counter()
        try:
            res = det.step(msg.stamp, q, dq, tau)
        except NullguardError as exc:
            st.guard.refused(msg.seq)
            self._invalid(st, "model", str(exc))
            return None
        compute = time.perf_counter() - t0
        st.guard.accept(msg.seq, msg.stamp)
        # set here, not at publish: a restart later in the same batch reads them
        st.contact, st.collision = res.contact, res.collision
        events.extend(res.events)
        return st, msg, t_recv, res, compute, events, q

    def _fit_rate(self, st: RobotStream, det: Detector, stamp: float) -> Detector:
        """The detector config fitted to the robot's sample step, as `nullguard analyze`
        fits it (`decision.fit_config`): a config made for 1 kHz diverged at its third
        sample on a 250 Hz stream (gain × step = 3.2), raised a collision that stayed
        latched, and missed the real one. At once when a step makes the gain overshoot,
        then on the median of the first RATE_SAMPLES steps; said in the log."""
        last = st.guard.last_stamp
        if last is not None and 0.0 < stamp - last <= RATE_MAX_STEP_S:
            st.steps.append(stamp - last)
        st.rate_left -= 1
        if not st.steps:
            return det
        cfg = det.config
        # every step so far too long for the gain: before the observer diverges (one long
        # step of a 1 kHz stream's jitter is no reason)
        overshoot = min(st.steps) * float(np.max(cfg.gain)) >= 1.0
        if not overshoot and st.rate_left:
            return det
        step = float(np.median(st.steps))
        if not overshoot and abs(step / cfg.dt - 1.0) <= RATE_TOLERANCE:
            return det
        fitted = fit_config(cfg, step)
        if fitted == cfg:
            return det
        det.configure(fitted)
        st.threshold = None
        log.warning("robot %s: samples %.3g ms apart (%.4g Hz): the detector config is for dt "
                    "%.3g ms%s; using dt %.3g ms, gain %s 1/s, max_gap_s %.3g s (a "
                    "--detector-config with this dt and gain keeps it)", st.robot_id,
                    step * 1e3, 1.0 / step, cfg.dt * 1e3,
                    f", at which its gain overshoots (gain × step {np.max(cfg.gain) * step:.2f})"
                    if overshoot else "", step * 1e3, numbers(fitted.gain, 4),
                    fitted.max_gap_s)
        return det

    def _publish(self, st: RobotStream, msg: wire.State, t_recv: float, res: DetectionResult,
                 compute: float, events: list[Event], q: np.ndarray) -> None:
        e2e = time.time() - msg.stamp
        lease, seq = st.lease, msg.seq
        if lease is not None:
            if self.monitors.connected and lease.publishes(seq):
                self._emit(st, seq, msg.stamp, self._index(st, msg, res, compute, e2e), events,
                           res.contact, res.collision, q)
            elif lease.holds(seq):  # our handover request is out: maybe ours, maybe not
                st.held.append((seq, msg.stamp, self._index(st, msg, res, compute, e2e),
                                events, res.contact, res.collision, q))
            elif st.active:
                st.active = False
                self._flush_summary(st)
                log.info("robot %s: standby from seq %d (%s should be active)", st.robot_id,
                         seq, lease.holder)
                deferred, st.deferred = list(st.deferred), deque(maxlen=HOLD_CAPACITY)
                for alert in deferred:
                    self._mirror(st.robot_id, alert)
                self._latch_told(st)  # announced by the other one while we were both active
            lease.seen(seq, msg.stamp)
        change = st.health.processed(t_recv - msg.stamp, e2e, compute)
        if change is not None:
            log.warning("robot %s: %s (latency %.1f ms)", st.robot_id, change.upper()
                        if change == "lagging" else change, e2e * 1e3)

    def _index(self, st: RobotStream, msg: wire.State, res: DetectionResult, compute: float,
               e2e: float) -> wire.Index | None:
        threshold = st.threshold
        if threshold is None:  # first sample, or the thresholds changed
            threshold = st.threshold = _threshold(st.detector)
        cond, seq = res.cond, res.sequential
        # built from this process's own values, trusted (no second finiteness check):
        # Detector.step keeps its outputs finite (its kernel refuses a step that would not
        # be) and one per joint
        return wire.trusted(lambda: wire.Index(
            stamp=msg.stamp, seq=msg.seq, tau_ext=res.tau_ext.tolist(), N=res.N.tolist(),
            s=res.s.tolist(), score=res.score, sequential=seq if math.isfinite(seq) else None,
            threshold=threshold,
            flags=wire.Flags(contact=res.contact, collision=res.collision, rule=res.fired,
                             cond=cond if math.isfinite(cond) else None,
                             null_dim=res.null_dim),
            latency=wire.Latency(compute, e2e)))

    def _emit(self, st: RobotStream, seq: int, stamp: float, index: wire.Index | None,
              events: list[Event], contact: bool, collision: bool,
              q: np.ndarray | None = None) -> bool:
        """Publish one sample's index and alerts (`contact` / `collision`: the decision after
        it; `q`: its joint positions for the summary); the first one since we became active
        takes over. True if a latch was carried."""
        carried = False
        if not st.active:
            carried, events = self._take_over(st, seq, stamp, events, contact, collision)
        if carried and index is not None:
            index = msgspec.structs.replace(
                index, flags=msgspec.structs.replace(index.flags, collision=True))
        if index is not None:
            self._send(st.index_pub, wire.encode(index))
            with st.summary_lock:
                summary = st.summarizer.add(index, q)
                st.summary_at = time.monotonic()
            if summary is not None:
                self._send(st.summary_pub, wire.encode(summary))
        for ev in events:  # alerts go out even if the index sample could not
            self._alert(st, seq, ev, ev.rule)
        return carried

    def _answered(self, robot_id: str, answer: Any) -> None:
        """Our handover request for `robot_id` is complete: publish what we held from the
        seq we start at (the incumbent published everything before it), drop the rest."""
        st = self.streams.get(robot_id)
        if st is None or st.lease is None:
            return
        first = st.lease.first
        if first is None and (st.lease.asking is not None or st.lease.retrying):
            return  # asked again from the same seq: keep holding
        held, st.held = list(st.held), deque(maxlen=HOLD_CAPACITY)
        if first is None or not self.monitors.connected:
            return
        if answer is not None and st.active:
            # we published alone meanwhile (both went active at once): our own alerts are
            # the bus's latest word on contact; a collision either of us announced stays
            st.told.collision |= answer.collision
            self._latch_told(st)
        elif answer is not None:  # the incumbent's last word: what the bus was told
            st.told.contact, st.told.collision = answer.contact, answer.collision
        # a collision of ours that the incumbent told the bus had ended (or never saw) is
        # older than its word: we were cut off or behind (CI: a push announced twice). It
        # yields; our detector announces a collision again if the evidence is still there
        stale = answer is not None and not st.active and st.collision and not st.told.collision
        if stale:
            self._follow_latch(st, False, 0.0)
        carried = False
        for seq, stamp, index, events, contact, collision, q in held:
            if seq < first:
                continue
            if stale and any(ev.level == "collision" for ev in events):
                stale = False  # the old collision's own end: the bus heard it from them
                events = [ev for ev in events if ev.level != "collision"]
            elif stale:  # held while the old collision was still on
                collision = False
                if index is not None:
                    index = msgspec.structs.replace(
                        index, flags=msgspec.structs.replace(index.flags, collision=False))
            if carried and index is not None:
                index = msgspec.structs.replace(
                    index, flags=msgspec.structs.replace(index.flags, collision=True))
            carried |= self._emit(st, seq, stamp, index, events, contact, collision, q)

    # lease: takeover, and the standby's mirror of what the active one announces -------------
    def _take_over(self, st: RobotStream, seq: int, stamp: float, events: list[Event],
                   contact: bool, collision: bool) -> tuple[bool, list[Event]]:
        """This detector becomes the robot's active one at `seq`: carry the collision latch
        that the bus was told of; announce what the bus was not told (an alert lost with the
        dead detector), against our state before this sample (its own edges follow).
        (latch carried, events to publish with this sample)."""
        det, lease = st.detector, st.lease
        assert det is not None and lease is not None
        st.active = True
        carry, edges = takeover_edges(st.told, *state_before(events, contact, collision))
        if carry:
            det.latch()
            st.collision = True
        log.log(logging.WARNING if len(lease.alive) > 1 or st.health.samples > 1
                else logging.INFO, "robot %s: ACTIVE (%s) from seq %d%s", st.robot_id,
                self.detector_id, seq, "; collision latch carried" if carry else "")
        return carry, [Event(level, edge, stamp, "takeover", 0.0, 0.0)
                       for level, edge in edges] + list(events)

    def _standby(self, robot_id: str, seq: int) -> RobotStream | None:
        """The stream of a robot we watch as standby, the other detector's `seq` noted as
        heard by its lease; None when we are active on it or do not watch it."""
        st = self.streams.get(robot_id)
        if st is None or st.active:
            return None
        if st.lease is not None:
            st.lease.heard(seq)
        return st

    def _mirror(self, robot_id: str, alert: wire.Alert) -> None:
        """An alert of another detector on a robot of ours: a standby follows the latch."""
        st = self.streams.get(robot_id)
        if st is not None and st.active and st.lease is not None:
            if st.lease.after(alert.seq):
                st.deferred.append(alert)  # we still publish up to our `until`: theirs next
            else:
                # both of us active at once (each declared its token before the other's
                # reached it): the bus heard this alert all the same. Dropping it lost the
                # latch that a later takeover had to carry (test_scale's kill -9 test in CI)
                st.told.on_alert(alert.level, alert.edge)
            return
        st = self._standby(robot_id, alert.seq)
        if st is None:
            return
        st.told.on_alert(alert.level, alert.edge)
        if alert.level == "collision":
            self._follow_latch(st, alert.edge == "start", alert.peak_score)

    def _mirror_index(self, robot_id: str, index: wire.Index) -> None:
        """The active detector's index when we joined the robot: what the bus was told."""
        st = self._standby(robot_id, index.seq)
        if st is None:
            return
        st.told.contact, st.told.collision = index.flags.contact, index.flags.collision
        self._follow_latch(st, index.flags.collision, index.score)

    def _latch_told(self, st: RobotStream) -> None:
        """Hold the collision the bus was told of, if our own decision has none."""
        if st.told.collision and not st.collision:
            self._follow_latch(st, True, 0.0)

    def _follow_latch(self, st: RobotStream, latched: bool, score: float) -> None:
        det = st.detector
        if det is None:
            return
        if latched:
            det.latch(score)
        else:
            det.clear_latch()
        st.collision = latched

    def _end_events(self, st: RobotStream, stamp: float, rule: str) -> list[Event]:
        """The end of each open alert, at `stamp` for `rule` (a restart), with its episode's
        peak score and ratio."""
        det = st.detector
        out = [Event(level, "end", stamp, rule, *(det.peak(level) if det else (0.0, 0.0)))
               for level, active in (("contact", st.contact), ("collision", st.collision))
               if active]
        st.contact = st.collision = False
        return out

    # model resolution (own thread per new robot; may call Zenoh: not a callback) ------------
    def _resolve(self, robot_id: str, names: tuple[str, ...]) -> None:
        try:
            info, why, rejected = self._query_info(robot_id)
            s = self.settings
            result: Any = resolve_model(names, info, why, s.robot, s.ee_frame,
                                        tuple(s.locked_joints), rejected)
            _warm_up(result.model, self.config)
        except Exception as exc:  # reported on the worker thread
            result = exc
        self._resolved.put((robot_id, result))

    def _query_info(self, robot_id: str) -> tuple[wire.Info | None, str, bool]:
        """The robot's info reply, or None, why not, and whether it replied with one that
        is not valid."""
        key, why, rejected = self.keys.info(robot_id), "no reply", False
        try:
            for reply in self.session.get(key, timeout=self.settings.info_timeout):
                if reply.ok is None:
                    why = f"error reply: {reply.err.payload.to_string()}"
                    continue
                try:
                    return wire.decode(wire.Info, reply.ok.payload.to_bytes()), "", False
                except WireError as exc:
                    why, rejected = str(exc), True
        except Exception as exc:
            why = f"query failed: {exc}"
        return None, f"query {key}: {why}", rejected

    def _install(self, robot_id: str, result: Any) -> None:
        st = self._stream(robot_id)
        st.resolving = False
        pending = list(st.pending)
        st.pending.clear()
        if isinstance(result, Exception):
            self._refuse(st, f"no model ({result}); retrying every {RETRY_INFO_S:g} s", pending)
            return
        model = result.model
        try:
            st.detector = Detector(model, self.config)
            st.steps, st.rate_left = [], RATE_SAMPLES
        except NullguardError as exc:
            self._refuse(st, f"detector config does not fit {model.name}: {exc}", pending)
            return
        st.health.refused = None
        held = self.latches.get(robot_id) if self.latches is not None else None
        if held is not None:  # latched before a restart: the bus was told, nobody released it
            st.told.collision = True
            log.warning("robot %s: the collision latched at seq %s (stamp %s, rule %s) before "
                        "this detector restarted is held until it is cleared "
                        "(cmd/detector/clear; %s)", robot_id, held.get("seq"),
                        held.get("stamp"), held.get("rule"), self.latches.path)
        st.model, st.source, st.ignored = model, result.source, frozenset(result.locked_joints)
        st.index_pub = self._pub(robot_id, "index")
        st.summary_pub = self._pub(robot_id, "summary")
        log.info("robot %s: detector ready (%s from %s, %d joints, ee %s); %d buffered samples",
                 robot_id, model.name, result.source, model.n, model.ee_frame, len(pending))
        if result.warning:
            log.warning("robot %s: %s", robot_id, result.warning)
        given = self.settings.robot
        if given and result.source == "info" and model.name not in (given, Path(given).stem):
            # (the same robot, as `nullguard demo --robot panda` gives both: nothing to say)
            log.warning("robot %s answers info with its own model (%s): --robot %s is not used "
                        "for it (it is for robots that publish no info)", robot_id, model.name,
                        self.settings.robot)
        self.on_robot_ready(robot_id)
        for msg, t_recv in pending:
            out = self._process(st, msg, t_recv)
            if out is not None:
                self._publish(*out)

    def _refuse(self, st: RobotStream, why: str, pending: list) -> None:
        """No detector for `st` (`why`: the same words until it changes, which the status's
        `refused` carries); its buffered samples are discarded, and counted."""
        st.failed_at = time.monotonic()
        again = why == st.health.refused  # a retry that failed the same way: said once
        st.health.refused = why
        st.health.count_invalid("model", why, len(pending))
        log.log(logging.DEBUG if again else logging.ERROR, "robot %s: %s; %d buffered samples "
                "discarded", st.robot_id, why, len(pending))

    # commands (applied on the worker thread, between samples) -------------------------------
    def _apply_command(self, cmd: Command) -> None:
        """Apply one command, log it with its sender and, on the robot's active detector,
        publish its audit (`wire.Audit`: what it changed, before and after)."""
        st = self.streams.get(cmd.robot_id)
        if st is None or st.detector is None:
            log.warning("robot %s: cmd/%s by %s ignored: no detector for this robot yet",
                        cmd.robot_id, cmd.name, cmd.identity)
            return
        try:
            msg = cmd.decode()
        except WireError as exc:
            before = after = None
            error: str | None = str(exc)
        else:
            before, after, error = DETECTOR_COMMANDS[type(msg)](self, st, msg)
        audit = cmd.audit(f"detector/{self.detector_id}", before, after, error)
        if error is not None:
            st.health.last_error = f"cmd/{cmd.name} rejected: {error}"
        log.log(logging.WARNING if error else logging.INFO, "robot %s: %s", st.robot_id,
                audit_line(audit))
        if st.active:  # a standby applies it too (same state), the active one reports it
            self._pub(st.robot_id, "audit").put(wire.encode(audit), attachment=self._attachment)

    def _set_thresholds(self, st: RobotStream, msg: wire.Thresholds) -> _Change:
        det = st.detector
        assert det is not None
        before = msgspec.to_builtins(_threshold(det))
        changes: dict[str, Any] = {}
        if msg.score is not None:
            changes["score_threshold"] = msg.score
        if msg.sequential is not None:
            seq = det.config.sequential_threshold_field
            if seq is None:
                return before, before, f"rule {det.config.rule!r} has no sequential statistic"
            changes[seq] = msg.sequential
        for name, v in (("row_threshold", msg.rows), ("residual_threshold", msg.residual)):
            if v is not None:
                changes[name] = v[0] if len(v) == 1 else tuple(v)
        try:
            det.configure(dataclasses.replace(det.config, **changes))
        except NullguardError as exc:
            return before, before, str(exc)
        st.threshold = None
        return before, msgspec.to_builtins(_threshold(det)), None

    def _clear(self, st: RobotStream, _msg: wire.Clear) -> _Change:
        assert st.detector is not None
        before = {"collision": st.collision}
        ev = st.detector.clear_latch()
        if ev is not None and st.guard.last_seq is not None:
            st.collision = False
            if st.active:
                self._alert(st, st.guard.last_seq, ev, "clear")
            else:
                st.told.on_alert(ev.level, ev.edge)  # the active one announces it
        return before, {"collision": st.collision}, None

    # control thread: commands, queries, status ----------------------------------------------
    def _on_command(self, sample: Any) -> None:
        cmd = command_of(self.keys, sample, self.settings.credentials is not None)
        if cmd is None:
            return
        if self.shard.matches(cmd.robot_id):  # a list of patterns subscribes to every robot
            self._commands.put(cmd)  # applied between samples: by the worker at its next
            # batch, or here at once while it waits for samples (a paused robot's operator
            # must be able to release a latch); the lock keeps the two apart
            if self._work_lock.acquire(timeout=1.0):  # (a stuck worker: left to it)
                try:
                    self._drain_commands()
                finally:
                    self._work_lock.release()

    def _on_query(self, query: Any) -> None:
        zenoh = self._zenoh
        selector = zenoh.KeyExpr(str(query.key_expr))
        with self._lock:
            streams = list(self.streams.values())
        for st in streams:
            if st.detector is None or st.model is None or not st.active:
                continue
            key = self.keys.detector_info(st.robot_id)
            if not selector.intersects(zenoh.KeyExpr(key)):
                continue
            info = wire.DetectorInfo(robot=st.model.name, joint_names=st.model.joint_names,
                                     ee_frame=st.model.ee_frame, source=st.source,
                                     config=st.detector.config.to_dict(),
                                     threshold=_threshold(st.detector))
            query.reply(key, wire.encode(info), encoding=zenoh.Encoding.APPLICATION_JSON)
        query.drop()

    def status_of(self, st: RobotStream) -> wire.Status:
        return st.health.status(time.time(), ready=st.detector is not None)

    def _flush_summary(self, st: RobotStream, idle_s: float = 0.0) -> None:
        """Publish the open bucket of `st`'s summaries if no sample went into it for
        `idle_s` (the stream stopped, or we stepped down)."""
        with st.summary_lock:
            if time.monotonic() - st.summary_at < idle_s:
                return
            summary = st.summarizer.flush()
        if summary is not None:  # (the worker's, at a handover mid-batch: after its others)
            self._send(st.summary_pub, wire.encode(summary))

    def publish_status(self) -> None:
        with self._lock:
            streams = list(self.streams.values())
        for st in streams:
            time.sleep(0)  # let the worker have the GIL between robots
            self._flush_summary(st, idle_s=SUMMARY_IDLE_S)
            status = self.status_of(st)
            lease = self.monitors.leases.get(st.robot_id)
            if not st.active and lease is not None and lease.holder is not None:
                continue  # another detector reports it (a robot nobody watches: each of us)
            self._pub(st.robot_id, "status").put(wire.encode(status), attachment=self._attachment)
            p99 = status.latency_p99_s or 0.0
            level = latency_log_level(status.lagging, p99, st.health.lag_after)
            if level is not None:
                self._ratelog(st.robot_id, "latency",
                              f"{status.samples} samples, latency p99 {p99 * 1e3:.1f} ms, "
                              f"lagging={status.lagging}", level)


#: what each of the detector's commands (`wire.COMMANDS` under detector/) does
DETECTOR_COMMANDS: dict[type, Any] = {
    wire.Thresholds: DetectorService._set_thresholds,
    wire.Clear: DetectorService._clear,
}


def latency_log_level(lagging: bool, p99_s: float, lag_after_s: float) -> int | None:
    """How a status window's latency is logged: a warning when the index is late enough to
    matter (lagging, or a p99 past the lag threshold), a note for a p99 above
    LATENCY_NOTE_S alone (a loaded host, the first window's samples that waited for the
    model), else nothing."""
    if lagging or p99_s > lag_after_s:
        return logging.WARNING
    return logging.INFO if p99_s > LATENCY_NOTE_S else None


def clock_text(stamp: float) -> str:
    """A stamp for a log line: the local clock time of a Unix-time stamp (with the stamp),
    else the stamp in seconds (a robot whose clock counts from its boot, a recording)."""
    if 1e9 <= stamp < 1e11:  # from 2001-09-09 to the year 5138: a Unix time
        local = time.localtime(stamp)
        ms = int((stamp % 1.0) * 1000)
        return f"{time.strftime('%H:%M:%S', local)}.{ms:03d} (stamp {stamp:.3f})"
    return f"stamp {stamp:.3f} s"


def default_detector_id() -> str:
    """`<hostname>-<pid>` as one key chunk."""
    host = "".join(c if c.isalnum() or c in "-_." else "_" for c in socket.gethostname())
    return f"{host or 'detector'}-{os.getpid()}"


def _warm_up(model: RobotModel | None, config: DetectorConfig) -> None:
    """Compile the kernels for this model and config before its first sample (not on the
    worker's first sample); a config that does not fit the model is reported later."""
    with contextlib.suppress(NullguardError):
        compile_kernels(model, config)


def _permutation(names: tuple[str, ...], model_names: tuple[str, ...],
                 ignored: frozenset[str] = frozenset()):
    """True if `names` is the model's order, else an index array picking the model's joints
    out of `names` in model order; None if some model joint is missing or a name is neither
    a model joint nor an ignored (locked) one."""
    if names == model_names:
        return True
    if set(names) - ignored != set(model_names):
        return None
    where = {n: i for i, n in enumerate(names)}
    return np.array([where[n] for n in model_names])


def _threshold(det: Detector | None) -> wire.Threshold:
    """The thresholds in force, one value per joint for the per-joint ones."""
    if det is None:
        return wire.Threshold()
    cfg, n = det.config, det.model.n

    def vec(v: Any) -> list[float]:
        return np.broadcast_to(np.asarray(v, dtype=float), (n,)).tolist()

    seq = cfg.sequential_threshold
    return wire.Threshold(score=float(cfg.score_threshold), rows=vec(cfg.row_threshold),
                          residual=vec(cfg.residual_threshold),
                          sequential=float(seq) if math.isfinite(seq) else None)


def serve(settings: DetectorSettings, stop: threading.Event) -> None:
    """Run the detector until `stop` is set (the CLI sets it on SIGINT / SIGTERM).

    This process is the detector's alone, so it also shortens the interpreter's GIL switch
    interval (5 → 0.5 ms): another thread (status, commands, Zenoh queries) then holds up
    the worker for at most that long, which keeps the latency tail of many robots short."""
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    service = DetectorService(settings)
    try:
        service.run(stop)
    finally:
        if service.stuck:  # the interpreter's own exit would run into the stuck thread
            logging.shutdown()
            sys.stderr.flush()
            os._exit(3)
