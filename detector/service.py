"""`nullguard detect`: the detector as a Zenoh service, one `Detector` per robot.

Thin adapter; the numerics stay in `detector.decision`. Data flow:

    <prefix>/robot/*/state ──RingChannel──▶ worker thread ──▶ Detector.step ──▶ index, alert
    cmd/thresholds, cmd/clear, info/detector ──channels──▶ control thread ──▶ status (1 Hz)

The worker takes every sample waiting at each wake-up (up to BATCH_MAX) and handles them
stage by stage: decode all, step all, publish all. With many robots that keeps each stage's
code hot in the CPU caches (per-sample cost ≈ 0.8× that of one sample at a time) and lets
Zenoh put the index messages that leave together into one batch (`index` is not `express`;
on an idle link Zenoh still sends at once). One robot alone mostly sees batches of one.

Zenoh callbacks never call Zenoh: every subscriber / queryable uses a channel handler and our
own threads publish. The ring channel drops the oldest samples if the worker falls behind;
such losses show up as gaps in `seq` (`dropped`), and the latency above the lowest latency
seen (`lag`) raises the `lagging` flag, logged and on the status topic.

Clock assumption: `state.stamp` is the wall clock (Unix time) of the publishing machine;
`e2e_s = time.time() at publish − stamp` is only meaningful when both clocks agree (same
machine, or NTP/PTP); `lagging` uses latency minus its minimum, so a constant offset between
clocks does not raise it.
"""

from __future__ import annotations

import contextlib
import dataclasses
import gc
import logging
import math
import queue
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from . import wire
from .decision import DetectionResult, Detector, DetectorConfig, Event, compile_kernels
from .errors import ConfigError, ModelError, NullguardError, WireError
from .model import RobotModel
from .robots import PRESETS, robot_spec
from .settings import Settings
from .transport import Keys, Poller, command_of, open_session, undeclare

log = logging.getLogger("nullguard.detect")

RING_CAPACITY = 20000  # samples buffered between Zenoh and the worker (2 s of 10 robots)
PENDING_CAPACITY = 5000  # samples kept per robot while its model is being resolved
RETRY_INFO_S = 5.0
BATCH_MAX = 256  # samples taken from the ring per worker wake-up
SWITCH_INTERVAL_S = 5e-4  # GIL switch interval of the `nullguard detect` process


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
    """Bookkeeping of one robot's sample stream (no I/O)."""

    robot_id: str
    detector: Detector | None = None
    model: RobotModel | None = None
    source: str = "none"
    samples: int = 0
    invalid: int = 0
    dropped: int = 0
    late: int = 0
    out_of_order: int = 0
    duplicates: int = 0
    restarts: int = 0
    gaps: int = 0
    errors: dict[str, int] = field(default_factory=dict)
    lagging: bool = False
    last_error: str | None = None
    last_seq: int | None = None
    last_stamp: float | None = None
    min_e2e: float = float("inf")
    contact: bool = False
    collision: bool = False
    # window since the last status message
    e2e: list[float] = field(default_factory=list)
    compute: list[float] = field(default_factory=list)
    # model resolution
    pending: deque = field(default_factory=lambda: deque(maxlen=PENDING_CAPACITY))
    resolving: bool = False
    failed_at: float | None = None
    perms: dict[tuple[str, ...], np.ndarray | None] = field(default_factory=dict)
    threshold: wire.Threshold | None = None  # None: rebuilt from the detector's config
    index_pub: Any = None  # this robot's index publisher (declared with its detector)
    ignored: frozenset[str] = frozenset()  # locked joints that samples may carry

    def count_invalid(self, reason: str, msg: str) -> None:
        self.invalid += 1
        self.errors[reason] = self.errors.get(reason, 0) + 1
        self.last_error = msg


#: what `_process` hands to `_publish`: stream, sample, result, compute [s], events, restarted
_Output = tuple[RobotStream, wire.State, DetectionResult, float, list[Event], bool]


class DetectorService:
    """Subscribes to every robot's state, publishes index / alert / status per robot."""

    def __init__(self, settings: Settings, session: Any = None,
                 config: DetectorConfig | None = None):
        import zenoh

        self._zenoh = zenoh
        self.settings = settings
        self.keys = Keys(settings.prefix)
        self._own_session = session is None
        self.session = session if session is not None else open_session(settings, "detector")
        try:
            self.config = config or DetectorConfig.from_dict(settings.detector_config_dict())
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"detector_config: {exc}") from exc
        self.streams: dict[str, RobotStream] = {}
        self._resolved: queue.SimpleQueue = queue.SimpleQueue()
        self._commands: queue.SimpleQueue = queue.SimpleQueue()
        self._stop = threading.Event()
        self._ratelog = _RateLog()
        self._pubs: dict[tuple[str, str], Any] = {}
        self._lock = threading.Lock()  # guards self.streams' dict and the publisher cache
        self._threads: list[threading.Thread] = []
        self._robot_of_key: dict[str, str] = {}  # state key expression → robot id (worker)
        self._state_sub: Any = None
        self._cmd_sub: Any = None
        self._queryable: Any = None
        self._token: Any = None

    # lifecycle ----------------------------------------------------------------------------
    def start(self) -> DetectorService:
        zenoh = self._zenoh
        _warm_up(None, self.config)
        # Everything loaded so far (numpy, Pinocchio, Numba...) is long-lived: keep it out of
        # the cyclic GC's full collections, which would otherwise cost milliseconds of p99.
        gc.collect()
        gc.freeze()
        self._state_sub = self.session.declare_subscriber(
            self.keys.state("*"), zenoh.handlers.RingChannel(RING_CAPACITY))
        self._cmd_sub = self.session.declare_subscriber(
            self.keys.cmd("*", "detector", "*"), zenoh.handlers.FifoChannel(256))
        self._queryable = self.session.declare_queryable(
            self.keys.detector_info("*"), zenoh.handlers.FifoChannel(64))
        self._token = self.session.liveliness().declare_token(self.keys.service("detector"))
        worker = threading.Thread(target=self._work, name="detect-worker", daemon=True)
        worker.start()
        control = (Poller(name="detect-control").on(self._cmd_sub, self._on_command)
                   .on(self._queryable, self._on_query)
                   .every(self.settings.status_period, self.publish_status))
        self._threads = [worker, control.start(self._stop)]
        log.info("detector listening on %s", self.keys.state("*"))
        return self

    def stop(self) -> None:
        """Undeclare everything, join the threads and close the session (if we opened it)."""
        self._stop.set()
        undeclare(self._token, self._state_sub, self._cmd_sub, self._queryable)
        for t in self._threads:
            t.join(timeout=5.0)
        with self._lock:
            pubs, self._pubs = list(self._pubs.values()), {}
        undeclare(*pubs)
        if self._own_session:
            self.session.close()
        for st in list(self.streams.values()):
            log.info("robot %s: %d samples, %d invalid, %d dropped, %d restarts, %d gaps",
                     st.robot_id, st.samples, st.invalid, st.dropped, st.restarts, st.gaps)
        log.info("detector stopped")

    def run(self, stop: threading.Event) -> None:
        """Start, wait until `stop` is set, then stop."""
        self.start()
        try:
            while not stop.wait(0.2):
                if not all(t.is_alive() for t in self._threads):
                    raise NullguardError("a detector thread died; see the log")
        finally:
            self.stop()

    # publishing ---------------------------------------------------------------------------
    def _pub(self, robot_id: str, topic: str):
        key = (robot_id, topic)
        pub = self._pubs.get(key)
        if pub is None:
            zenoh = self._zenoh
            # BLOCK everywhere: a subscriber that cannot keep up makes the detector lag
            # (reported), it never makes index samples or alerts vanish silently.
            with self._lock:
                pub = self._pubs.get(key)
                if pub is None:
                    pub = self.session.declare_publisher(
                        self.keys.robot(robot_id, topic),
                        encoding=zenoh.Encoding.APPLICATION_JSON,
                        congestion_control=zenoh.CongestionControl.BLOCK,
                        express=False)
                    self._pubs[key] = pub
        return pub

    def _alert(self, robot_id: str, seq: int, ev: Event, rule: str | None) -> None:
        alert = wire.Alert(stamp=ev.stamp, seq=seq, level=ev.level, edge=ev.edge, rule=rule,
                           peak_score=float(ev.peak_score))
        self._pub(robot_id, "alert").put(wire.encode(alert))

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
                self._drain_control()
                self._on_batch(batch, t_recv)
                if self._stop.is_set():
                    break
        except Exception:
            if not self._stop.is_set():
                log.exception("detector worker crashed")
                raise

    def _on_batch(self, samples: list[tuple[str, bytes]], t_recv: float) -> None:
        """The (key, payload) samples waiting at one wake-up, stage by stage (decode all,
        step all, publish all): with many robots each stage's code stays in the CPU's caches,
        which lowers the per-sample cost below that of one sample at a time (service
        throughput in bench/bench_pipeline.py). `t_recv`: when the first was received."""
        robots = self._robot_of_key
        ready = []
        for key, payload in samples:
            robot_id = robots.get(key)
            if robot_id is None:
                try:
                    robot_id, _ = self.keys.parse(key)
                except ValueError:
                    continue
                if len(robots) < 100_000:
                    robots[key] = robot_id
            item = self._decode(robot_id, payload, t_recv)
            if item is not None:
                ready.append(item)
        outputs = [out for st, msg in ready if (out := self._process(st, msg, t_recv))]
        for out in outputs:
            self._publish(*out)

    def _drain_control(self) -> None:
        if self._resolved.empty() and self._commands.empty():  # the usual case, per sample
            return
        while True:
            try:
                robot_id, result = self._resolved.get_nowait()
            except queue.Empty:
                break
            self._install(robot_id, result)
        while True:
            try:
                robot_id, msg = self._commands.get_nowait()
            except queue.Empty:
                break
            self._apply_command(robot_id, msg)

    def _stream(self, robot_id: str) -> RobotStream:
        st = self.streams.get(robot_id)
        if st is None:
            with self._lock:
                st = self.streams[robot_id] = RobotStream(robot_id)
            log.info("robot %s: first sample", robot_id)
        return st

    def _on_state(self, robot_id: str, payload: bytes, t_recv: float) -> None:
        """One sample, start to end (benchmarks; the worker goes through `_on_batch`)."""
        item = self._decode(robot_id, payload, t_recv)
        out = self._process(*item, t_recv) if item is not None else None
        if out is not None:
            self._publish(*out)

    def _decode(self, robot_id: str, payload: bytes, t_recv: float
                ) -> tuple[RobotStream, wire.State] | None:
        """(stream, message) ready to process; None if invalid (counted) or kept until the
        robot's model is resolved."""
        st = self._stream(robot_id)
        try:
            msg = wire.decode(wire.State, payload)
        except WireError as exc:
            st.count_invalid(exc.reason, str(exc))
            self._ratelog(robot_id, exc.reason, str(exc))
            return None
        if st.detector is not None:
            return st, msg
        now = time.monotonic()
        if not st.resolving and st.failed_at is not None and now - st.failed_at < RETRY_INFO_S:
            st.count_invalid("model", st.last_error or "no model for this robot")
            return None
        if not st.resolving:
            st.resolving = True
            threading.Thread(target=self._resolve, args=(robot_id, msg.name),
                             name=f"resolve-{robot_id}", daemon=True).start()
        if len(st.pending) == PENDING_CAPACITY:  # the oldest is pushed out: say so
            st.count_invalid("model", "sample buffer full while the model is resolved")
        st.pending.append((msg, t_recv))
        return None

    def _process(self, st: RobotStream, msg: wire.State, t_recv: float) -> _Output | None:
        """Sequence and time checks, then Detector.step; what `_publish` sends (None: the
        sample is dropped, and counted)."""
        det = st.detector
        assert det is not None and st.model is not None
        rid = st.robot_id
        # joint names: any order, exactly the model's joints (plus its locked joints, e.g. a
        # gripper's fingers, which are ignored)
        perm = st.perms.get(msg.name, False)
        if perm is False:
            perm = _permutation(msg.name, st.model.joint_names, st.ignored)
            if len(st.perms) < 16:
                st.perms[msg.name] = perm
        if perm is None:
            unknown = sorted(set(msg.name) - set(st.model.joint_names) - st.ignored)
            missing = sorted(set(st.model.joint_names) - set(msg.name))
            text = f"joint names do not match the model: unknown {unknown}, missing {missing}"
            st.count_invalid("unknown_joints", text)
            self._ratelog(rid, "unknown_joints", text)
            return None
        # one writable float64 array, C-contiguous rows: the one signature the kernels have
        a = np.array((msg.position, msg.velocity, msg.effort))
        q, dq, tau = a if perm is True else a[:, perm]
        # sequence and time
        events: list[Event] = []
        restarted = False
        last_stamp = st.last_stamp if st.last_stamp is not None else -np.inf
        if st.last_seq is not None:
            if msg.seq == st.last_seq:
                st.duplicates += 1
                self._ratelog(rid, "duplicate", f"seq {msg.seq} received twice; dropped",
                              logging.INFO)
                return None
            if msg.seq < st.last_seq:
                if msg.seq == 0 or msg.stamp > last_stamp:
                    st.restarts += 1
                    self._ratelog(rid, "restart", f"seq went back {st.last_seq} → {msg.seq}: "
                                  "robot restarted, observer re-initialized", logging.INFO)
                    events.extend(self._end_events(st, msg.stamp, "restart"))
                    det.reset()
                    restarted = True
                else:
                    st.out_of_order += 1
                    self._ratelog(rid, "out_of_order", f"seq {msg.seq} after {st.last_seq}; "
                                  "dropped")
                    return None
            else:
                if msg.stamp <= last_stamp:
                    text = f"stamp {msg.stamp!r} not after {st.last_stamp!r} at seq {msg.seq}"
                    st.count_invalid("stamp", text)
                    self._ratelog(rid, "stamp", text)
                    return None
                if msg.seq > st.last_seq + 1:
                    st.dropped += msg.seq - st.last_seq - 1
                    self._ratelog(rid, "dropped", f"{msg.seq - st.last_seq - 1} samples "
                                  f"missing before seq {msg.seq}")
                if msg.stamp - last_stamp > det.config.max_gap_s:
                    st.gaps += 1  # Detector.step re-initializes its observer on this gap
                    self._ratelog(rid, "gap", f"{msg.stamp - last_stamp:.3f} s without "
                                  f"samples before seq {msg.seq}: observer re-initialized",
                                  logging.INFO)
        t0 = time.perf_counter()
        try:
            res = det.step(msg.stamp, q, dq, tau)
        except NullguardError as exc:
            st.count_invalid("model", str(exc))
            self._ratelog(rid, "model", str(exc))
            return None
        compute = time.perf_counter() - t0
        st.last_seq, st.last_stamp = msg.seq, msg.stamp
        # set here, not at publish: a restart later in the same batch reads them
        st.contact, st.collision = res.contact, res.collision
        st.samples += 1
        if t_recv - msg.stamp > self.settings.late_after:
            st.late += 1
        events.extend(res.events)
        return st, msg, res, compute, events, restarted

    def _publish(self, st: RobotStream, msg: wire.State, res: DetectionResult, compute: float,
                 events: list[Event], restarted: bool) -> None:
        threshold = st.threshold
        if threshold is None:  # first sample, or the thresholds changed
            threshold = st.threshold = _threshold(st.detector)
        cond = res.cond
        e2e = time.time() - msg.stamp
        try:
            index = wire.Index(
                stamp=msg.stamp, seq=msg.seq, tau_ext=res.tau_ext.tolist(), N=res.N.tolist(),
                s=res.s.tolist(), score=res.score, threshold=threshold,
                flags=wire.Flags(contact=res.contact, collision=res.collision, rule=res.fired,
                                 cond=cond if math.isfinite(cond) else None,
                                 null_dim=res.null_dim),
                latency=wire.Latency(compute, e2e))
        except WireError as exc:  # not expected: Detector.step keeps its outputs finite
            st.count_invalid("nonfinite", f"index of seq {msg.seq} not sent: {exc}")
            self._ratelog(st.robot_id, "nonfinite", str(exc))
        else:
            st.index_pub.put(wire.encode(index))
        for ev in events:  # alerts go out even if the index sample could not
            self._alert(st.robot_id, msg.seq, ev, ev.rule)
            log.info("robot %s: %s %s at %.3f (rule %s, peak score %.2f)", st.robot_id,
                     ev.level, ev.edge, ev.stamp, ev.rule, ev.peak_score)
        st.e2e.append(e2e)
        st.compute.append(compute)
        if restarted:  # the robot's clock may differ now: latency is measured afresh
            st.min_e2e = float("inf")
        st.min_e2e = min(st.min_e2e, e2e)
        lag = e2e - st.min_e2e
        if not st.lagging and lag > self.settings.lag_after:
            st.lagging = True
            st.last_error = f"lagging: {lag * 1e3:.0f} ms behind the stream"
            log.warning("robot %s: LAGGING, %.0f ms behind (latency %.1f ms)", st.robot_id,
                        lag * 1e3, e2e * 1e3)
        elif st.lagging and lag < 0.5 * self.settings.lag_after:
            st.lagging = False
            log.warning("robot %s: caught up (latency %.1f ms)", st.robot_id, e2e * 1e3)

    def _end_events(self, st: RobotStream, stamp: float, rule: str) -> list[Event]:
        out = []
        for level, active in (("contact", st.contact), ("collision", st.collision)):
            if active:
                out.append(Event(level, "end", stamp, rule, 0.0, 0.0))
        st.contact = st.collision = False
        return out

    # model resolution (own thread per new robot; may call Zenoh: not a callback) ------------
    def _resolve(self, robot_id: str, names: tuple[str, ...]) -> None:
        try:
            result: Any = self._model_checked(robot_id, names)
        except Exception as exc:  # reported on the worker thread
            result = exc
        self._resolved.put((robot_id, result))

    def _model_for(self, robot_id: str, names: tuple[str, ...]
                   ) -> tuple[RobotModel, str, tuple[str, ...]]:
        """(model, source, locked joints) for a new robot: from its info queryable, else the
        --robot setting, else the preset whose joints are the sample's."""
        info, why = None, "no reply"
        try:
            replies = self.session.get(self.keys.info(robot_id),
                                       timeout=self.settings.info_timeout)
            for reply in replies:
                if reply.ok is None:
                    why = f"error reply: {reply.err.payload.to_string()}"
                    continue
                try:
                    info = wire.decode(wire.Info, reply.ok.payload.to_bytes())
                    break
                except WireError as exc:
                    why = str(exc)
        except Exception as exc:
            why = f"query failed: {exc}"
        errors = []
        if info is not None:
            try:
                model = RobotModel.from_urdf(info.urdf, info.ee_frame, info.locked_joints)
                model.name = info.robot
                return model, "info", tuple(info.locked_joints)
            except ModelError as exc:
                errors.append(f"info's URDF: {exc}")
            if info.robot in PRESETS:
                return (RobotModel.preset(info.robot), "preset",
                        PRESETS[info.robot].locked_joints)
        else:
            errors.append(f"info query {self.keys.info(robot_id)}: {why}")
        s = self.settings
        if s.robot:
            spec = robot_spec(s.robot, s.ee_frame, s.locked_joint_tuple())
            model = RobotModel.from_urdf(spec.urdf_path(), spec.ee_frame, spec.locked_joints)
            model.name = spec.name
            return model, "preset", spec.locked_joints
        for name in PRESETS:  # a preset whose joints are exactly the sample's
            model = RobotModel.preset(name)
            locked = PRESETS[name].locked_joints
            if set(model.joint_names) == set(names) - set(locked):
                return model, "preset", locked
        raise ModelError("; ".join(errors) + "; no --robot given and no preset has joints "
                         f"{list(names)}")

    def _model_checked(self, robot_id: str, names: tuple[str, ...]):
        model, source, locked = self._model_for(robot_id, names)
        _warm_up(model, self.config)
        return model, source, locked

    def _install(self, robot_id: str, result: Any) -> None:
        st = self._stream(robot_id)
        st.resolving = False
        if isinstance(result, Exception):
            st.failed_at = time.monotonic()
            n = len(st.pending)
            st.pending.clear()
            text = f"no model ({result}); {n} samples discarded, retrying in {RETRY_INFO_S:g} s"
            st.errors["model"] = st.errors.get("model", 0) + n
            st.invalid += n
            st.last_error = text
            log.error("robot %s: %s", robot_id, text)
            return
        model, source, locked = result
        st.model, st.source, st.ignored = model, source, frozenset(locked)
        try:
            st.detector = Detector(model, self.config)
        except NullguardError as exc:
            st.failed_at = time.monotonic()
            st.last_error = f"detector config does not fit {model.name}: {exc}"
            log.error("robot %s: %s", robot_id, st.last_error)
            st.pending.clear()
            return
        st.index_pub = self._pub(robot_id, "index")
        log.info("robot %s: detector ready (%s from %s, %d joints, ee %s); %d buffered samples",
                 robot_id, model.name, source, model.n, model.ee_frame, len(st.pending))
        pending = list(st.pending)
        st.pending.clear()
        for msg, t_recv in pending:
            out = self._process(st, msg, t_recv)
            if out is not None:
                self._publish(*out)

    # commands (applied on the worker thread, between samples) -------------------------------
    def _apply_command(self, robot_id: str, msg: wire.Part) -> None:
        st = self.streams.get(robot_id)
        if st is None or st.detector is None:
            log.warning("robot %s: %s ignored: no detector for this robot yet", robot_id,
                        msg.KIND)
            return
        det = st.detector
        if isinstance(msg, wire.Thresholds):
            changes: dict[str, Any] = {}
            if msg.score is not None:
                changes["score_threshold"] = float(msg.score)
            for field_name, v in (("row_threshold", msg.rows),
                                  ("residual_threshold", msg.residual)):
                if v is not None:
                    changes[field_name] = float(v[0]) if len(v) == 1 else tuple(map(float, v))
            try:
                det.configure(dataclasses.replace(det.config, **changes))
            except NullguardError as exc:
                st.last_error = f"cmd/thresholds rejected: {exc}"
                log.warning("robot %s: %s", robot_id, st.last_error)
                return
            st.threshold = None
            log.info("robot %s: thresholds changed: %s", robot_id, changes)
        elif isinstance(msg, wire.Clear):
            ev = det.clear_latch()
            if ev is not None and st.last_seq is not None:
                st.collision = False
                self._alert(robot_id, st.last_seq, ev, "clear")

    # control thread (a transport.Poller): commands, queries, status -------------------------
    def _on_command(self, sample: Any) -> None:
        try:
            robot_id, msg = command_of(self.keys, sample)
        except (WireError, ValueError) as exc:
            log.warning("bad command on %s: %s", sample.key_expr, exc)
            return
        self._commands.put((robot_id, msg))  # applied by the worker, between samples

    def _on_query(self, query: Any) -> None:
        zenoh = self._zenoh
        selector = zenoh.KeyExpr(str(query.key_expr))
        with self._lock:
            streams = list(self.streams.values())
        for st in streams:
            if st.detector is None or st.model is None:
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
        # swap the windows first (the worker appends to the new lists), then summarize them
        # with one percentile call each: this runs on the control thread and holds the GIL
        # that the worker needs
        e2e_window, st.e2e = st.e2e, []
        compute_window, st.compute = st.compute, []
        e50 = e99 = emax = c50 = c99 = None
        if e2e_window:
            e50, e99, emax = map(float, np.percentile(e2e_window, (50, 99, 100)))
        if compute_window:
            c50, c99 = map(float, np.percentile(compute_window, (50, 99)))
        return wire.Status(
            stamp=time.time(), samples=st.samples, invalid=st.invalid, dropped=st.dropped,
            late=st.late, out_of_order=st.out_of_order, duplicates=st.duplicates,
            restarts=st.restarts, gaps=st.gaps, lagging=st.lagging, latency_p50_s=e50,
            latency_p99_s=e99, latency_max_s=emax, compute_p50_s=c50, compute_p99_s=c99,
            ready=st.detector is not None, errors=dict(st.errors), last_error=st.last_error)

    def publish_status(self) -> None:
        with self._lock:
            streams = list(self.streams.values())
        for st in streams:
            time.sleep(0)  # let the worker have the GIL between robots
            status = self.status_of(st)
            self._pub(st.robot_id, "status").put(wire.encode(status))
            if status.lagging or (status.latency_p99_s and status.latency_p99_s > 0.01):
                self._ratelog(st.robot_id, "latency",
                              f"{status.samples} samples, latency p99 "
                              f"{(status.latency_p99_s or 0) * 1e3:.1f} ms, "
                              f"lagging={status.lagging}")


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

    return wire.Threshold(score=float(cfg.score_threshold), rows=vec(cfg.row_threshold),
                          residual=vec(cfg.residual_threshold))


def serve(settings: Settings, stop: threading.Event) -> None:
    """Run the detector until `stop` is set (the CLI sets it on SIGINT / SIGTERM).

    This process is the detector's alone, so it also shortens the interpreter's GIL switch
    interval (5 → 0.5 ms): another thread (status, commands, Zenoh queries) then holds up
    the worker for at most that long, which keeps the latency tail of many robots short."""
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    DetectorService(settings).run(stop)
