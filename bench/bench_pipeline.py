"""End-to-end latency of the live pipeline, and how many 1 kHz robots one detector sustains.

Real processes on loopback, explicit endpoints, no multicast:

- latency: this process publishes one robot's `state` at 1 kHz (paced with sleeps) to a
  `nullguard detect` process and timestamps each `index` coming back (same clock, so no
  clock assumption): p50 / p99 / max over ≥ 10 s (quick: 3 s).
- baseline, same run: the same topology with an echo process instead of the detector (it
  receives a state-sized payload through a channel handler and republishes an index-sized
  payload from its own thread): the raw Zenoh + Python round trip.
- capacity: N robots at 1 kHz each, N = 1, 2, 3, 5, 8, 10, 12, 15, 20, 30; a level is
  sustained when every index arrives, the detector never reports `lagging` or `dropped`,
  and p99 stays below 20 ms. Reports the largest sustained N, and the CPU (in cores) of the
  detector process and of this process (the robots' publishers and the index subscriber)
  at each level: both share the machine's cores; and the detector's busiest threads (the
  Python worker, Zenoh's rx / tx / app runtime threads) with their CPU and context switches
  per second, which show where the live cost goes beyond the in-process path below. Then
  the same levels through the echo process (quick: the last level only): the floor, what
  receiving and publishing alone cost here.
- service throughput: the detector service's per-sample path in-process, one sample at a
  time and in batches as the worker takes them when many robots publish; and the CPU
  (thread time) per sample of a batch after a 1 ms idle gap, as live, against one right
  after another (`cpu_after_idle`).
- codec: per-message cost of the wire on the 1 kHz topics (state decode, index encode,
  dashboard ingest), each one msgspec call with validation.
- `--stages` (alone): what each stage of the batched path costs where it runs, among the
  others (`stage_costs`): the loop with the stage and without it, in interleaved blocks.

Run: python -m bench.bench_pipeline [--quick] [--stages] [--out bench/results/pipeline.json]
"""

from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import (
    cpu_seconds,
    machine,
    percentiles,
    save,
    thread_load,
    thread_times,
    time_each,
)
from detector import wire
from detector.wire import SCHEMA_VERSION
from server.testing import free_port

ROOT = Path(__file__).resolve().parents[1]
_SEQ = re.compile(rb'"seq":(\d+)')
SUSTAIN_P99_S = 0.020
_THRESHOLD = wire.Threshold(score=5.0, rows=[0.15] * 7, residual=[2.0] * 7)


def _config(listen=(), connect=()):
    from detector.transport import explicit_config

    return explicit_config(listen=listen, connect=connect)


class _Payloads:
    """Valid iiwa `state` payloads, formatted from a template (cheap enough for 20 kHz)."""

    def __init__(self, n_steps: int = 1000, seed: int = 0):
        from detector import RobotModel

        model = RobotModel.preset("iiwa")
        rng = np.random.default_rng(seed)
        q0 = 0.5 * (model.lower + model.upper) + 0.3
        names = json.dumps(list(model.joint_names), separators=(",", ":"))
        self.head = (f'{{"schema_version":{SCHEMA_VERSION},"stamp":%.6f,"seq":%d,"name":'
                     + names)
        self.tails = []
        g = model.gravity(q0)
        zero = [0.0] * model.n
        for _ in range(n_steps):  # at rest, with sensor noise well below the thresholds
            q = q0
            tau = g + rng.normal(0, 0.002, model.n)
            self.tails.append(
                f',"position":{json.dumps(q.tolist())},"velocity":{json.dumps(zero)},'
                f'"effort":{json.dumps(tau.tolist())}}}')

    def state(self, stamp: float, seq: int) -> bytes:
        return ((self.head % (stamp, seq)) + self.tails[seq % len(self.tails)]).encode()


class _Receiver:
    """Own thread reading a channel: receipt time (perf_counter) per (robot, seq)."""

    def __init__(self, session, key: str, robots: dict[str, int], n_steps: int):
        import zenoh

        self.t = np.full((len(robots), n_steps), np.nan)
        self.robots = robots
        self.sub = session.declare_subscriber(key, zenoh.handlers.FifoChannel(100_000))
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        clock = time.perf_counter
        for sample in self.sub:
            now = clock()
            payload = sample.payload.to_bytes()
            m = _SEQ.search(payload, 0, 200)
            robot = str(sample.key_expr).split("/")[-2]
            i = self.robots.get(robot)
            if m is None or i is None:
                continue
            seq = int(m.group(1))
            if seq < self.t.shape[1]:
                self.t[i, seq] = now

    def close(self):
        self.sub.undeclare()
        self.thread.join(5)


def _run_stream(session, robots: list[str], seconds: float,
                payloads: _Payloads, recv_key: str, publish_key, seq0: int = 0
                ) -> tuple[np.ndarray, np.ndarray]:
    """Publish every robot's state at 1 kHz for `seconds`; returns (t_pub, t_recv)
    (robots, steps) in perf_counter seconds."""
    import zenoh

    n_steps = int(seconds * 1000)
    index = {r: i for i, r in enumerate(robots)}
    rec = _Receiver(session, recv_key, index, seq0 + n_steps)
    # BLOCK: a robot-side publisher that waits rather than dropping; a slow detector then
    # shows up as latency, never as silently missing samples
    pubs = [session.declare_publisher(publish_key(r), express=False,
                                      congestion_control=zenoh.CongestionControl.BLOCK)
            for r in robots]
    t_pub = np.full((len(robots), seq0 + n_steps), np.nan)
    clock = time.perf_counter
    t_start = clock() + 0.01
    stamp0 = time.time() + 0.01
    try:
        for k in range(n_steps):
            delay = t_start + k * 1e-3 - clock()
            if delay > 0:
                time.sleep(delay)
            seq = seq0 + k
            stamp = stamp0 + k * 1e-3
            for i, pub in enumerate(pubs):
                payload = payloads.state(stamp, seq)
                t_pub[i, seq] = clock()
                pub.put(payload)
        deadline = clock() + 2.0
        while clock() < deadline and np.isnan(rec.t[:, -1]).any():
            time.sleep(0.01)
        time.sleep(0.05)
    finally:
        for p in pubs:
            p.undeclare()
        rec.close()
    return t_pub[:, seq0:], rec.t[:, seq0:]


def _echo(port: int) -> None:
    """Baseline peer: state-sized payload in (channel) → index-sized payload out (own thread)."""
    import zenoh

    session = zenoh.open(_config(connect=[f"tcp/127.0.0.1:{port}"]))
    sub = session.declare_subscriber("echo/robot/*/state", zenoh.handlers.RingChannel(20000))
    pubs: dict[str, Any] = {}
    pad = b" " * 400  # an index message is ~400 bytes longer than the seq prefix we keep
    token = session.liveliness().declare_token("echo/service/echo")
    def work():
        for sample in sub:
            key = str(sample.key_expr)
            robot = key.split("/")[-2]
            pub = pubs.get(robot)
            if pub is None:
                pub = pubs[robot] = session.declare_publisher(  # the detector's index QoS
                    f"echo/robot/{robot}/index", express=False,
                    congestion_control=zenoh.CongestionControl.BLOCK)
            payload = sample.payload.to_bytes()
            m = _SEQ.search(payload, 0, 200)
            pub.put(b'{"seq":' + (m.group(1) if m else b"0") + b"," + pad + b"}")

    t = threading.Thread(target=work, daemon=True)
    t.start()
    try:
        sys.stdin.read()  # until the parent closes our stdin
    finally:
        token.undeclare()
        sub.undeclare()
        t.join(5)
        for p in pubs.values():
            p.undeclare()
        session.close()


def _start(args: list[str], log) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, *args], cwd=ROOT, stdin=subprocess.PIPE,
                            stdout=log, stderr=subprocess.STDOUT)


def _stop(proc: subprocess.Popen) -> None:
    import signal

    if proc.poll() is None:
        if proc.stdin:
            proc.stdin.close()
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


def _wait_alive(session, key: str, timeout: float = 60.0) -> None:
    from detector.transport import alive

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if alive(session, key, 2.0):
            return
        time.sleep(0.1)
    raise TimeoutError(f"{key} did not come up in {timeout:g} s")


def _latency(t_pub: np.ndarray, t_recv: np.ndarray, skip: int) -> dict:
    d = (t_recv - t_pub)[:, skip:].ravel()
    lost = int(np.isnan(d).sum())
    out = percentiles(d[~np.isnan(d)], scale=1e3) if (~np.isnan(d)).any() else {}
    out = {f"{k}_ms" if k not in ("n",) else k: v for k, v in out.items()}
    out["lost"] = lost
    return out


def _capacity(session, prefix: str, levels: list[int], level_s: float, payloads: _Payloads,
              pid: int, status_sub) -> list[dict]:
    """N robots at 1 kHz each through the peer `pid` under `prefix` (the detector: its status
    says lagging / dropped; the echo: status_sub None), level by level, up to the first one
    not sustained."""
    from detector import wire

    capacity = []
    state_key, index_key = (lambda r: f"{prefix}/robot/{r}/state"), f"{prefix}/robot/*/index"
    for n in levels:
        robots = [f"cap{i}" for i in range(n)]
        while status_sub is not None and status_sub.try_recv() is not None:
            pass
        # warm-up: 50 samples each, so that every robot has its detector (model resolution
        # buffers the first samples) before the timed run
        _run_stream(session, robots, 0.05, payloads, index_key, state_key)
        time.sleep(1.0)
        while status_sub is not None and status_sub.try_recv() is not None:
            pass
        cpu0, peer_cpu0, wall0 = cpu_seconds(), cpu_seconds(pid), time.perf_counter()
        threads0 = thread_times(pid)
        t_pub, t_recv = _run_stream(session, robots, level_s, payloads, index_key, state_key,
                                    seq0=50)
        wall = time.perf_counter() - wall0
        threads = thread_load(threads0, thread_times(pid), wall)
        worker = next((v for k, v in threads.items() if ":" in k), None)  # busiest
        cpu = {"detector_cores": (cpu_seconds(pid) - peer_cpu0) / wall,
               "bench_cores": (cpu_seconds() - cpu0) / wall, "detector_threads": threads,
               # the worker's CPU per sample, live (the in-process figure below is hot)
               "worker_us_per_sample": worker["cores"] / (n * 1000) * 1e6
               if worker else float("nan")}
        time.sleep(0.6)
        lagging, dropped = False, 0
        for s in iter(status_sub.try_recv, None) if status_sub is not None else ():
            robot = str(s.key_expr).split("/")[-2]
            if robot not in robots:
                continue
            st = wire.Status.from_json(s.payload.to_bytes())
            lagging |= st.lagging
            dropped = max(dropped, st.dropped)  # totals; the warm-up drops none
        lat = _latency(t_pub, t_recv, 500)
        span = float(np.nanmax(t_pub[0]) - np.nanmin(t_pub[0]))
        rate = (t_pub.shape[1] - 1) / span if span > 0 else float("nan")
        lat["publish_rate_hz"] = rate  # per robot, as achieved by this process
        ok = (lat["lost"] == 0 and not lagging and dropped == 0
              and lat.get("p99_ms", 1e9) < SUSTAIN_P99_S * 1e3)
        if rate < 950:  # this process could not publish at 1 kHz: not a verdict
            lat["publisher_limited"] = True
        capacity.append({"robots": n, "sustained": ok, "lagging": lagging,
                         "dropped_total": dropped, **lat, **cpu})
        print(f"  {n:3d} robots: p50 {lat.get('p50_ms', float('nan')):.2f} ms, p99 "
              f"{lat.get('p99_ms', float('nan')):.2f} ms, lost {lat['lost']}, "
              f"lagging {lagging}, published at {rate:.0f} Hz, CPU: {prefix} "
              f"{cpu['detector_cores']:.2f} cores, bench {cpu['bench_cores']:.2f} -> "
              f"{'ok' if ok else 'NOT sustained'}", flush=True)
        print(f"       worker {cpu['worker_us_per_sample']:.0f} µs CPU per sample; "
              f"{prefix} threads (cores, context switches/s): " + ", ".join(
                  f"{k} {v['cores']:.2f} {v['switches_per_s']:.0f}"
                  for k, v in list(cpu["detector_threads"].items())[:6]), flush=True)
        if not ok:
            break
        time.sleep(0.5)
    return capacity


def _statuses(session, prefix: str):
    import zenoh

    return session.declare_subscriber(f"{prefix}/robot/*/status",
                                      zenoh.handlers.FifoChannel(10000))


def _ready_service(session, prefix: str, robot_ids: list[str], payloads: _Payloads,
                   stamp0: float):
    """An in-process DetectorService (iiwa, never lagging) with its monitor tokens and leases
    live (polled per batch, as in the worker) and a resolved model for every robot of
    `robot_ids`, each fed its sample 0 at `stamp0`."""
    from detector.service import DetectorService
    from detector.settings import DetectorSettings

    svc = DetectorService(DetectorSettings.load(robot="iiwa", lag_after=1e9, prefix=prefix),
                          session=session)
    svc.monitors.start()
    for r in robot_ids:
        svc._on_state(r, payloads.state(stamp0, 0), time.time())
    deadline = time.monotonic() + 60
    while any(svc.streams[r].detector is None for r in robot_ids) \
            and time.monotonic() < deadline:
        time.sleep(0.05)
        svc._drain_control()
    return svc


def service_throughput(n: int = 5000, robots: int = 10) -> dict:
    """Samples/s through the detector service's whole per-sample path (decode, checks,
    Detector.step, encode, Zenoh put, and the poll of its control channels before each batch,
    with its monitor tokens and leases live) in this process, no pacing: the CPU bound on how many
    1 kHz robots one detector process can serve (scheduling noise aside). Two ways: one
    sample at a time (one robot), and as the worker takes them when `robots` robots publish
    at the same rate (one batch of `robots` samples per tick, stage by stage)."""
    import zenoh

    payloads = _Payloads()
    session = zenoh.open(_config())
    solo, ids = "tp", [f"tp{i}" for i in range(robots)]
    keys = [f"tp/robot/{r}/state" for r in ids]
    try:
        stamp0 = time.time()
        svc = _ready_service(session, "tp", [solo, *ids], payloads, stamp0)
        data = [payloads.state(stamp0 + k * 1e-3, k) for k in range(1, n + 1)]
        clock = time.perf_counter
        per = np.empty(n)
        for k, p in enumerate(data):
            t0 = clock()
            svc._on_state(solo, p, time.time())
            per[k] = clock() - t0
        ticks = max(1, n // robots)
        batched = np.empty(ticks)
        for k in range(ticks):
            batch = [(key, data[k]) for key in keys]
            t0 = clock()
            svc._drain_control()  # as the worker does before each batch
            svc._on_batch(batch, time.time())
            batched[k] = (clock() - t0) / robots
        # paced as live (1 ms idle before a batch, as the worker waits for the next tick's
        # samples) against back to back, alternately: the CPU per sample [s] of each, one
        # robot (a batch of one) and `robots`
        cap = min(ticks, 500)

        def after(seq: int):  # each robot's seq goes on after its last sample
            return iter([payloads.state(stamp0 + k * 1e-3, k) for k in range(seq + 1,
                                                                             seq + 1 + 2 * cap)])

        idle = {}
        for name, group, fresh in (("one", [f"tp/robot/{solo}/state"], after(n)),
                                   ("batch", keys, after(ticks))):
            cpu = np.empty((2, cap))
            for k in range(cpu.shape[1]):
                for j in (0, 1):
                    p = next(fresh)
                    if j:
                        time.sleep(1e-3)
                    t0 = time.thread_time()
                    svc._drain_control()
                    svc._on_batch([(key, p) for key in group], time.time())
                    cpu[j, k] = (time.thread_time() - t0) / len(group)
            idle[name] = {"robots": len(group), "back_to_back": percentiles(cpu[0]),
                          "after_1ms_idle": percentiles(cpu[1]),
                          "ratio_p50": float(np.median(cpu[1]) / np.median(cpu[0]))}
        floor = _floor(data, svc.streams[solo].index_pub)
        svc.stop()
    finally:
        session.close()
    total = float(per.sum())
    p50 = float(np.percentile(batched, 50)) * 1e6
    return {"samples": n, "samples_per_s": n / total, "per_sample_us": percentiles(per),
            "robots_at_1khz_bound": int(n / total // 1000), "batch_robots": robots,
            "batched_per_sample_us": percentiles(batched),
            "batched_robots_at_1khz_bound": int(1e-3 / float(batched.mean())),
            "floor_us": floor, "bookkeeping_us": p50 - floor["sum"],
            # CPU per sample [µs] of a batch right after another, and after a 1 ms idle gap
            "cpu_after_idle": idle}


#: `stage_costs`: each stage, replaced by what it would return anyway (a cached result, an
#: empty payload, nothing), in the batched loop of `service_throughput`
STAGES = ("step", "index", "encode", "put", "summary", "control")


def stage_costs(robots: int = 10, ticks: int = 3000, blocks: int = 4) -> dict:
    """What each stage of the detector service's batched path costs where it runs, among
    the others (caches and all): the per-sample p50 of the whole batched loop with the stage
    and without it, in interleaved blocks of ticks (`blocks` per variant). Without a stage,
    its result is a cached one (the robot's first `Detector.step` result, its first index),
    an empty payload (encode) or nothing (put, summarizer, the control drain), so the rest
    of the path runs as it does. An in-process measurement, as `service_throughput`."""
    import zenoh

    import detector.service as service_mod
    from detector.decision import Detector
    from detector.service import DetectorService

    payloads = _Payloads()
    session = zenoh.open(_config())
    ids = [f"st{i}" for i in range(robots)]
    keys = [f"st/robot/{r}/state" for r in ids]
    step, index, encode = Detector.step, DetectorService._index, service_mod.wire.encode
    steps: dict[int, Any] = {}
    indexes: dict[str, Any] = {}

    class Silent:  # a publisher, a summarizer: they take what they are given
        def put(self, *_a: Any, **_k: Any) -> None:
            return None

        def add(self, *_a: Any, **_k: Any) -> None:
            return None

        def flush(self) -> None:
            return None

    def cached_step(det, *a, **k):
        res = steps.get(id(det))
        if res is None:
            res = steps[id(det)] = step(det, *a, **k)
        return res

    def cached_index(svc, st, *a):
        msg = indexes.get(st.robot_id)
        if msg is None:
            msg = indexes[st.robot_id] = index(svc, st, *a)
        return msg

    try:
        stamp0 = time.time()
        svc = _ready_service(session, "st", ids, payloads, stamp0)
        streams = [svc.streams[r] for r in ids]
        real = [(st.index_pub, st.summarizer) for st in streams]
        data = iter([payloads.state(stamp0 + k * 1e-3, k)
                     for k in range(1, (len(STAGES) + 1) * blocks * ticks + 2)])

        def run(without: str | None) -> float:
            Detector.step = cached_step if without == "step" else step
            DetectorService._index = cached_index if without == "index" else index
            service_mod.wire.encode = (lambda _m: b"{}") if without == "encode" else encode
            for st, (pub, summ) in zip(streams, real, strict=True):
                st.index_pub = Silent() if without == "put" else pub
                st.summarizer = Silent() if without == "summary" else summ
            per = np.empty(ticks)
            for k in range(ticks):
                p = next(data)
                batch = [(key, p) for key in keys]
                t0 = time.perf_counter()
                if without != "control":
                    svc._drain_control()
                svc._on_batch(batch, time.time())
                per[k] = (time.perf_counter() - t0) / robots
            return float(np.median(per)) * 1e6

        runs: dict[str, list[float]] = {v: [] for v in ("all", *STAGES)}
        try:
            for _ in range(blocks):
                for v in runs:
                    runs[v].append(run(None if v == "all" else v))
        finally:
            Detector.step, DetectorService._index = step, index
            service_mod.wire.encode = encode
            for st, (pub, summ) in zip(streams, real, strict=True):
                st.index_pub, st.summarizer = pub, summ
        svc.stop()
    finally:
        session.close()
    whole = float(np.median(runs["all"]))
    return {"robots": robots, "ticks_per_block": ticks, "blocks": blocks,
            "per_sample_us": whole, "blocks_us": runs,
            "stage_us": {v: whole - float(np.median(runs[v])) for v in STAGES}}


def _floor(payloads: list[bytes], publisher) -> dict[str, float]:
    """p50 [µs] of the per-sample calls no detector service can skip, each alone on the same
    samples right after the service ran them: the state decode, `Detector.step`, and the
    index message's encode and Zenoh put (one of the service's own publishers). The
    service's batched p50 minus their sum is its own bookkeeping (sequence checks, health,
    lease, summary, building the index struct, glue)."""
    from detector import RobotModel, wire
    from detector.decision import Detector

    msgs = [wire.decode(wire.State, p) for p in payloads]
    det = Detector(RobotModel.preset("iiwa"))
    states = [(np.array(m.position), np.array(m.velocity), np.array(m.effort)) for m in msgs]
    res = det.step(msgs[0].stamp, *states[0])
    index = wire.encode(_index(msgs[0].stamp, 0, res.tau_ext, res.N, res.s, res.score,
                               res.cond, res.null_dim))
    index_msg = wire.decode(wire.Index, index)
    m = len(payloads) - 1
    calls = {
        "state_decode": lambda i: wire.decode(wire.State, payloads[i]),
        "detector_step": lambda i: det.step(msgs[i + 1].stamp, *states[i + 1]),
        "index_encode": lambda i: wire.encode(index_msg),
        "zenoh_put": lambda i: publisher.put(index),
    }
    out = {k: float(np.percentile(time_each(f, m, 0), 50)) * 1e6 for k, f in calls.items()}
    out["sum"] = sum(out.values())
    return out


def _index(stamp: float, seq: int, tau: np.ndarray, N: np.ndarray, s: np.ndarray,
           score: float, cond: float, null_dim: int):
    """An iiwa index message of these values (thresholds and timing typical of the demo)."""
    return wire.Index(
        stamp=stamp, seq=seq, tau_ext=tau.tolist(), N=N.tolist(), s=s.tolist(), score=score,
        threshold=_THRESHOLD,
        flags=wire.Flags(contact=False, collision=False, cond=cond, null_dim=null_dim),
        latency=wire.Latency(2e-5, 3e-4))


def codec(n: int = 20000) -> dict:
    """Per-message cost [µs] of the wire on the 1 kHz topics: decoding a state sample (one
    msgspec call, with validation), building and encoding an index message, and the
    dashboard's ingest of an index sample (validate + ring)."""
    from server.buffers import RobotFeed

    payloads = _Payloads()
    states = [payloads.state(1.7e9 + k * 1e-3, k) for k in range(1000)]
    msgs = [wire.decode(wire.State, p) for p in states]
    rng = np.random.default_rng(0)
    outputs = [(rng.normal(size=7), rng.normal(size=7), rng.normal(size=1))
               for _ in range(1000)]

    def index_message(i: int) -> bytes:
        m, (tau, N, s) = msgs[i % 1000], outputs[i % 1000]
        return wire.encode(_index(m.stamp, m.seq, tau, N, s, 0.5, 12.0, 1))

    index_payloads = [index_message(i) for i in range(1000)]
    feed = RobotFeed("bench")
    cases = {
        "state_decode_us": lambda i: wire.decode(wire.State, states[i % 1000]),
        "index_encode_us": index_message,
        "dashboard_index_ingest_us":
            lambda i: feed.on_index(wire.decode_obj("index", index_payloads[i % 1000])),
    }
    return {name: percentiles(time_each(fn, n, 1000)) for name, fn in cases.items()}


def cpu_reference_ms(repeats: int = 5) -> float:
    """Best-of wall time [ms] of a fixed pure-Python loop: how much CPU this process got
    (≈ 25–40 ms on an idle core of this class; higher when the machine is shared)."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        acc = 0
        for i in range(1_000_000):
            acc += i & 7
        best = min(best, time.perf_counter() - t0)
    return best * 1e3


def run(quick: bool = False, log_path: Path | None = None,
        levels: list[int] | None = None) -> dict:
    import zenoh

    seconds = 3.0 if quick else 12.0
    skip = 1000  # first second: model resolution, JIT load, connection warm-up
    levels = levels or ([1, 2, 5, 10, 16] if quick else [1, 2, 3, 5, 8, 10, 12, 16, 20, 30])
    level_s = 2.0 if quick else 4.0
    log_path = log_path or Path("/tmp/nullguard_bench_pipeline.log")
    payloads = _Payloads()
    result: dict = {"machine": machine(), "quick": quick, "rate_hz": 1000,
                    "sustain_p99_ms": SUSTAIN_P99_S * 1e3,
                    "cpu_reference_ms_before": cpu_reference_ms()}
    det_port, bench_port = free_port(), free_port()
    with open(log_path, "w") as log:
        # this process listens; the detector and the echo connect to it
        session = zenoh.open(_config(listen=[f"tcp/127.0.0.1:{bench_port}"]))
        det = _start(["-m", "server.cli", "detect", "--zenoh-listen",
                      f"tcp/127.0.0.1:{det_port}", "--zenoh-connect",
                      f"tcp/127.0.0.1:{bench_port}", "--prefix", "bench",
                      "--no-zenoh-multicast", "--status-period", "0.5"], log)
        echo = _start(["-m", "bench.bench_pipeline", "--echo", str(bench_port)], log)
        try:
            _wait_alive(session, "bench/service/detector")
            _wait_alive(session, "echo/service/echo")
            # 1. end-to-end latency through the detector, one robot, after a warm-up stream
            # (model resolution, Numba's cache or JIT, connection set-up)
            warm = 300
            _run_stream(session, ["lat0"], warm / 1000, payloads, "bench/robot/lat0/index",
                        lambda r: f"bench/robot/{r}/state")
            time.sleep(1.0)
            t_pub, t_recv = _run_stream(session, ["lat0"], seconds, payloads,
                                        "bench/robot/lat0/index",
                                        lambda r: f"bench/robot/{r}/state", seq0=warm)
            result["e2e_state_to_index"] = _latency(t_pub, t_recv, skip)
            result["e2e_seconds"] = seconds - skip / 1000
            # 2. baseline: the same round trip through the echo process
            t_pub, t_recv = _run_stream(session, ["echo0"], seconds, payloads,
                                        "echo/robot/echo0/index",
                                        lambda r: f"echo/robot/{r}/state")
            result["baseline_zenoh_round_trip"] = _latency(t_pub, t_recv, skip)
            e, b = result["e2e_state_to_index"], result["baseline_zenoh_round_trip"]
            if e.get("p50_ms") and b.get("p50_ms"):
                result["e2e_over_baseline_p50"] = e["p50_ms"] / b["p50_ms"]
            # 3. capacity: N robots at 1 kHz, through the detector, then through the echo
            # (the floor: what receiving and publishing alone cost on this machine)
            status_sub = _statuses(session, "bench")
            result["capacity"] = _capacity(session, "bench", levels, level_s, payloads,
                                           det.pid, status_sub)
            status_sub.undeclare()
            ok_levels = [c["robots"] for c in result["capacity"] if c["sustained"]]
            result["robots_sustained"] = max(ok_levels) if ok_levels else 0
            print("  the echo peer instead of the detector (receive + publish only):",
                  flush=True)
            time.sleep(1.0)  # the detector's backlog of a level it did not sustain drains
            result["echo_capacity"] = _capacity(session, "echo", levels[-1:] if quick else
                                                levels, level_s, payloads, echo.pid, None)
            ok_levels = [c["robots"] for c in result["echo_capacity"] if c["sustained"]]
            result["echo_robots_sustained"] = max(ok_levels) if ok_levels else 0
        finally:
            session.close()
            _stop(echo)
            _stop(det)
    result["detector_exit_code"] = det.returncode
    result["service_throughput"] = service_throughput(2000 if quick else 10000)
    result["codec"] = codec(2000 if quick else 20000)
    result["cpu_reference_ms_after"] = cpu_reference_ms()
    return result


def _levels(text: str) -> list[int]:
    try:
        levels = [int(x) for x in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected robot counts like 5,8,12, got {text!r}"
                                         ) from None
    if not levels or min(levels) < 1 or levels != sorted(set(levels)):
        raise argparse.ArgumentTypeError(f"expected ascending robot counts ≥ 1, got {text!r}")
    return levels


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--out", type=Path, default=None, help="save the result as JSON here")
    p.add_argument("--levels", type=_levels, default=None, metavar="N,N,...",
                   help="robot counts of the capacity run, ascending (default 1 2 3 5 8 10 12 "
                        "16 20 30; it stops at the first level not sustained)")
    p.add_argument("--echo", type=int, default=None, help=argparse.SUPPRESS)
    p.add_argument("--stages", action="store_true",
                   help="only the in-process cost of each stage of the batched path, where it "
                        "runs (stage_costs)")
    args = p.parse_args()
    if args.echo is not None:
        _echo(args.echo)
        return
    if args.stages:
        res = {"machine": machine(), "stages": stage_costs()}
        st = res["stages"]
        print(f"batched path, {st['robots']} robots: {st['per_sample_us']:.1f} µs per sample "
              "(p50); each stage where it runs [µs per sample]: " + ", ".join(
                  f"{k} {v:.1f}" for k, v in st["stage_us"].items())
              + f"; the rest {st['per_sample_us'] - sum(st['stage_us'].values()):.1f}")
        if args.out:
            save(res, args.out)
        return
    res = run(args.quick, levels=args.levels)
    e, b = res["e2e_state_to_index"], res["baseline_zenoh_round_trip"]
    print(f"state → index  p50 {e['p50_ms']:.3f} ms  p99 {e['p99_ms']:.3f} ms  "
          f"max {e['max_ms']:.3f} ms  ({e['n']} samples, lost {e['lost']})")
    print(f"raw round trip p50 {b['p50_ms']:.3f} ms  p99 {b['p99_ms']:.3f} ms  "
          f"max {b['max_ms']:.3f} ms")
    print(f"robots at 1 kHz sustained by one detector: {res['robots_sustained']}")
    print(f"robots at 1 kHz sustained by the echo peer (receive + publish only): "
          f"{res['echo_robots_sustained']}")
    tp = res["service_throughput"]
    print(f"service per-sample path: {tp['per_sample_us']['p50']:.0f} µs p50 one at a time, "
          f"{tp['batched_per_sample_us']['p50']:.0f} µs in batches of {tp['batch_robots']} → "
          f"CPU bound {tp['batched_robots_at_1khz_bound']} robots")
    print("  CPU per sample after a 1 ms idle gap (as live) / back to back, p50: " + "; ".join(
        f"batches of {v['robots']}: {v['after_1ms_idle']['p50']:.0f} / "
        f"{v['back_to_back']['p50']:.0f} µs (× {v['ratio_p50']:.2f})"
        for v in tp["cpu_after_idle"].values()))
    fl = tp["floor_us"]
    print("  of which the calls no service can skip (p50 µs each alone): "
          + ", ".join(f"{k} {v:.1f}" for k, v in fl.items() if k != "sum")
          + f"; the rest, the service's own bookkeeping: {tp['bookkeeping_us']:.1f} µs")
    if args.out:
        save(res, args.out)
    print(json.dumps(res, indent=1, default=float))


if __name__ == "__main__":
    main()
