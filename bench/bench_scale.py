"""Scale-out and failover behind a real Zenoh router, on loopback.

Every process its own: a zenoh-python router (`mode: "router"`), `nullguard detect`
processes in client mode (as compose runs them), one load generator publishing the robots'
`state` at 1 kHz each (paced with sleeps), and this process collecting `index` and `alert`
(receipt on the wall clock; the generator stamps with it too, same machine). Measured:

- takeover: two detectors (`a`, `b`) watch the same robots; `a` is active. `kill -9` of `a`
  at a random phase, then the time to the first index from `b` per robot, the state samples
  that got no index meanwhile, and duplicate alerts over the whole run (collisions every
  second, latched and auto-released). `a` is restarted each time; it takes the robots back
  after the handover (a preemption, also counted for duplicates).
- capacity: robots sustained at 1 kHz with 1 detector process and with 2 (shards
  `s0-*` / `s1-*`), with the CPU of every process (detectors, router, generator, collector):
  the machine has 2 cores, which all of them share.
- fleet: the dashboard's CPU at 20 robots × 1 kHz (state + index from the generator) with 0
  and with 5 fleet viewers polling `GET /api/fleet` twice a second.

Run: python -m bench.bench_scale [--quick] [--out bench/results/scale.json]
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import itertools
import json
import math
import os
import random
import re
import signal
import subprocess
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import msgspec
import numpy as np

from bench.bench_pipeline import _start, _stop
from bench.common import cpu_seconds, machine, percentiles, save
from detector.summary import BUCKET_S
from server.testing import free_port

PREFIX = "scale"
PERIOD = 1000  # samples: one collision per second of stream
COLLISION = (300, 450)  # samples within the period where the push acts
SUSTAIN_P99_S = 0.020
_SEQ = re.compile(rb'"seq":(\d+)')
_STAMP = re.compile(rb'"stamp":([0-9.e+-]+)')
_COLLIDING = re.compile(rb'"collision":(true|false)')


# --- the processes -------------------------------------------------------------------------
def router_main(port: int) -> None:
    """A zenoh-python router on loopback until stdin closes."""
    import zenoh

    from detector.transport import explicit_config

    session = zenoh.open(explicit_config(listen=[f"tcp/127.0.0.1:{port}"], mode="router"))
    try:
        sys.stdin.read()
    finally:
        session.close()


class Telemetry:
    """iiwa `state` payloads at rest with sensor noise, and a push on link 4 along its most
    visible direction during COLLISION of every PERIOD (τ_m = g − τ_c keeps it at rest)."""

    def __init__(self, force_n: float = 80.0, seed: int = 0):
        from detector import RobotModel
        from detector.wire import SCHEMA_VERSION

        model = RobotModel.preset("iiwa")
        rng = np.random.default_rng(seed)
        q0 = 0.5 * (model.lower + model.upper) + 0.3
        _, _, vt = np.linalg.svd(model.frame_jacobian(q0))
        Jc = model.point_jacobian(q0, model.link_names[4], (0, 0, 0))
        v = Jc @ vt[-1]  # the contact point's self-motion velocity: what the index sees
        tau_c = Jc.T @ (force_n * v / np.linalg.norm(v))
        g = model.gravity(q0)
        names = json.dumps(list(model.joint_names), separators=(",", ":"))
        self.head = (f'{{"schema_version":{SCHEMA_VERSION},"stamp":%.6f,"seq":%d,"name":'
                     + names)
        self.tails = []
        zero = json.dumps([0.0] * model.n)
        for k in range(PERIOD):
            tau = g + rng.normal(0, 0.002, model.n)
            if COLLISION[0] <= k < COLLISION[1]:
                tau = tau - tau_c
            self.tails.append(f',"position":{json.dumps(q0.tolist())},"velocity":{zero},'
                              f'"effort":{json.dumps(tau.tolist())}}}')

    def state(self, stamp: float, seq: int) -> bytes:
        return ((self.head % (stamp, seq)) + self.tails[seq % PERIOD]).encode()


def _index_template() -> str:
    from server.testing import index_message

    text = json.dumps(index_message(0, 0.0), separators=(",", ":"))
    return text.replace('"stamp":0.0', '"stamp":%.6f', 1).replace('"seq":0', '"seq":%d', 1)


class _Summaries:
    """The `summary` a detector publishes per bucket of the template's index samples (all
    alike but their stamp and seq: min = max = the template's values), made by
    `detector.summary.Summarizer` once and re-stamped per bucket."""

    def __init__(self) -> None:
        from detector import wire
        from detector.summary import BUCKET_S, Summarizer
        from server.testing import index_message

        self.wire, self.bucket_s = wire, BUCKET_S
        self.index = wire.convert(index_message(0, 0.0), wire.Index)
        summarizer = Summarizer()
        summarizer.add(self.index)
        self.template = summarizer.flush()

    def bucket(self, stamp: float) -> int:
        return math.floor(stamp / self.bucket_s)

    def payload(self, first: tuple[float, int], last: tuple[float, int]) -> bytes:
        rep = msgspec.structs.replace
        return self.wire.encode(rep(self.template, stamp=last[0], seq=last[1],
                                    first_stamp=first[0], first_seq=first[1],
                                    count=last[1] - first[1] + 1,
                                    last=rep(self.index, stamp=last[0], seq=last[1])))


def generate_main(connect: str, robots: list[str], seconds: float, with_index: bool) -> None:
    """Publish every robot's state at 1 kHz for `seconds` (and, for the fleet benchmark, a
    synthetic index with its 40 Hz summaries and a monitor token per robot, as an active
    detector would); prints what it published (JSON)."""
    import zenoh

    from detector.transport import Keys, explicit_config

    keys = Keys(PREFIX)
    tel = Telemetry()
    index = _index_template() if with_index else None
    summaries = _Summaries() if with_index else None
    session = zenoh.open(explicit_config(connect=[connect], mode="client"))
    qos = {"congestion_control": zenoh.CongestionControl.BLOCK, "express": False}
    pubs = [session.declare_publisher(keys.state(r), **qos) for r in robots]
    ipubs = [session.declare_publisher(keys.index(r), **qos) for r in robots] if index else []
    spubs = [session.declare_publisher(keys.robot(r, "summary"), **qos)
             for r in robots] if index else []
    tokens = [session.liveliness().declare_token(keys.monitor(r, "synthetic"))
              for r in robots] if index else []
    n = int(seconds * 1000)
    clock = time.perf_counter
    time.sleep(0.3)  # the router learns the subscriptions
    print(json.dumps({"started": time.time()}), flush=True)
    t0, late = clock(), 0
    stamp0 = time.time()
    first, prev = (stamp0, 0), stamp0  # the bucket being summarized: its first, last stamp
    try:
        for k in range(n):
            delay = t0 + k * 1e-3 - clock()
            if delay > 0:
                time.sleep(delay)
            elif delay < -0.005:
                late += 1
            # the schedule's stamp, not the (jittery) time of publishing: the robot's clock
            # ticks evenly; a generator that falls behind shows up as latency
            stamp = stamp0 + k * 1e-3
            summary = None
            if summaries is not None:
                if summaries.bucket(stamp) != summaries.bucket(prev):
                    summary = summaries.payload(first, (prev, k - 1))  # alike for all robots
                    first = (stamp, k)
                prev = stamp
            for i, pub in enumerate(pubs):
                pub.put(tel.state(stamp, k))
                if index is not None:
                    ipubs[i].put((index % (stamp, k)).encode())
                if summary is not None:
                    spubs[i].put(summary)
        wall = clock() - t0
    finally:
        for ent in (*pubs, *ipubs, *spubs, *tokens):
            ent.undeclare()
        session.close()
    print(json.dumps({"samples": n, "rate_hz": (n - 1) / wall if wall > 0 else 0.0,
                      "late_ticks": late}), flush=True)


def _detector(endpoint: str, detector_id: str, robots: str, log, config: str = "{}"):
    return _start(["-m", "server.cli", "detect", "--zenoh-mode", "client", "--zenoh-connect",
                   endpoint, "--prefix", PREFIX, "--robot", "iiwa", "--info-timeout", "0.3",
                   "--detector-id", detector_id, "--robots", robots, "--status-period", "0.5",
                   "--detector-config", config], log)


def _generator(endpoint: str, robots: list[str], seconds: float, log,
               with_index: bool = False) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "bench.bench_scale", "--generate", endpoint, "--ids",
         ",".join(robots), "--seconds", str(seconds), *(["--with-index"] if with_index else [])],
        cwd=Path(__file__).resolve().parents[1], stdout=subprocess.PIPE, stderr=log, text=True)


class Forwarder:
    """A TCP forwarder on loopback between a client and the router, that a test can cut.

    `cut()`: bytes stop moving but every socket stays open, as on a pulled cable (what
    arrives is read and dropped, no FIN or reset is passed on): only Zenoh's lease tells
    either end. `heal()`: the connections of the cut are closed (what a peer that the other
    end forgot meanwhile would answer with a reset) and new ones are forwarded again."""

    def __init__(self, target_port: int):
        import socket

        self._target = target_port
        self._server = socket.create_server(("127.0.0.1", 0))
        self.port = self._server.getsockname()[1]
        self._cut = threading.Event()
        self._conns: list[tuple[Any, Any]] = []
        self._lock = threading.Lock()
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        import socket

        while True:
            try:
                client, _ = self._server.accept()
            except OSError:  # closed
                return
            if self._cut.is_set():
                client.close()  # refused while cut: the client retries
                continue
            try:
                upstream = socket.create_connection(("127.0.0.1", self._target), timeout=5)
            except OSError:
                client.close()
                continue
            with self._lock:
                self._conns.append((client, upstream))
            for src, dst in ((client, upstream), (upstream, client)):
                threading.Thread(target=self._pump, args=(src, dst), daemon=True).start()

    def _pump(self, src, dst) -> None:
        while True:
            try:
                data = src.recv(65536)
            except OSError:
                data = b""
            if not data:
                if not self._cut.is_set():  # a close outside a cut is passed on
                    self._close(src, dst)
                return
            if not self._cut.is_set():
                try:
                    dst.sendall(data)
                except OSError:
                    self._close(src, dst)
                    return

    def _close(self, *socks) -> None:
        import socket

        for sock in socks:
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)
            with contextlib.suppress(OSError):
                sock.close()

    def cut(self) -> None:
        self._cut.set()

    def heal(self) -> None:
        with self._lock:
            conns, self._conns = self._conns, []
        for pair in conns:
            self._close(*pair)
        self._cut.clear()

    def close(self) -> None:
        self.heal()
        self._close(self._server)


# --- what comes back -------------------------------------------------------------------------
class Collector:
    """Own thread reading `index` and `alert` of every robot: per index sample (receipt wall
    time, seq, stamp, detector id from the attachment, collision flag); every alert."""

    def __init__(self, session, prefix: str = PREFIX):
        import zenoh

        from detector.transport import Keys

        keys = Keys(prefix)
        self.index: dict[str, list[tuple[float, int, float, str, bool]]] = defaultdict(list)
        self.alerts: list[tuple[float, str, dict, str]] = []
        self.last_from: dict[str, tuple[str, float]] = {}  # robot → (detector, t_recv)
        self._base = len(f"{prefix}/robot/")
        self._subs = [session.declare_subscriber(keys.index("*"),
                                                 zenoh.handlers.FifoChannel(200_000)),
                      session.declare_subscriber(keys.alert("*"),
                                                 zenoh.handlers.FifoChannel(10_000))]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        isub, asub = self._subs
        while not self._stop.is_set():
            busy = False
            for sample in iter(isub.try_recv, None):
                busy = True
                now = time.time()
                p = sample.payload.to_bytes()
                robot = str(sample.key_expr)[self._base:].split("/", 1)[0]
                att = sample.attachment
                det = att.to_bytes().decode() if att is not None else "?"
                m, s, c = _SEQ.search(p), _STAMP.search(p), _COLLIDING.search(p)
                if m is None or s is None:
                    continue
                self.index[robot].append((now, int(m.group(1)), float(s.group(1)), det,
                                          c is not None and c.group(1) == b"true"))
                self.last_from[robot] = (det, now)
            for sample in iter(asub.try_recv, None):
                busy = True
                att = sample.attachment
                robot = str(sample.key_expr)[self._base:].split("/", 1)[0]
                self.alerts.append((time.time(), robot, json.loads(sample.payload.to_bytes()),
                                    att.to_bytes().decode() if att is not None else "?"))
            if not busy:
                time.sleep(0.001)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        for s in self._subs:
            s.undeclare()


def duplicate_alerts(alerts: list[tuple[float, str, dict, str]]) -> int:
    """Alerts published more than once: same robot, seq, level and edge."""
    return sum(len(v) - 1 for v in _alerts_by_key(alerts).values() if len(v) > 1)


def _alerts_by_key(alerts: list[tuple[float, str, dict, str]]) -> dict[tuple, list]:
    seen: dict[tuple, list] = defaultdict(list)
    for received, robot, a, by in alerts:
        seen[(robot, a["seq"], a["level"], a["edge"])].append((received, a.get("rule"), by))
    return seen


def duplicate_alert_details(alerts: list[tuple[float, str, dict, str]], limit: int = 50
                            ) -> list[dict]:
    """The alerts published more than once (up to `limit`): what, by whom, when received."""
    out = []
    for (robot, seq, level, edge), copies in _alerts_by_key(alerts).items():
        if len(copies) > 1:
            out.append({"robot": robot, "seq": seq, "level": level, "edge": edge,
                        "copies": [{"received": round(r, 3), "rule": rule, "by": by}
                                   for r, rule, by in copies]})
    return sorted(out, key=lambda d: d["copies"][0]["received"])[:limit]


def collision_starts_per_push(alerts, robots: list[str], first: int, last: int) -> dict:
    """How many `collision start` alerts each push (PERIOD) got: 1 each is right."""
    counts: dict[tuple[str, int], int] = {(r, p): 0 for r in robots
                                          for p in range(first // PERIOD + 1, last // PERIOD)}
    for _, robot, a, _ in alerts:
        key = (robot, a["seq"] // PERIOD)
        if a["level"] == "collision" and a["edge"] == "start" and key in counts:
            counts[key] += 1
    hist: dict[int, int] = defaultdict(int)
    for n in counts.values():
        hist[n] += 1
    extra = [(t, robot, a["seq"], a["rule"], det) for t, robot, a, det in alerts
             if a["level"] == "collision" and a["edge"] == "start"
             and counts.get((robot, a["seq"] // PERIOD), 0) > 1]
    return {"histogram": {str(k): v for k, v in sorted(hist.items())},
            "more_than_one": [(round(t, 3), r, seq, rule, det)
                              for t, r, seq, rule, det in extra[:12]]}


def _monitors(session, robot: str) -> set[str]:
    from detector.transport import Keys

    replies = session.liveliness().get(Keys(PREFIX).monitor(robot, "*"), timeout=1.0)
    return {str(r.ok.key_expr).rpartition("/")[2] for r in replies if r.ok is not None}


def _wait(pred, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out after {timeout:g} s waiting for {what}")
        time.sleep(0.05)


def connect(endpoint: str, timeout: float = 30.0):
    """A client session to the router at `endpoint`, once it listens."""
    import zenoh

    from detector.transport import explicit_config

    deadline = time.monotonic() + timeout
    while True:
        try:
            return zenoh.open(explicit_config(connect=[endpoint], mode="client"))
        except zenoh.ZError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.2)


def _uptime() -> str:
    return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()


# --- takeover --------------------------------------------------------------------------------
def takeover(endpoint: str, session, kills: int, log, robots: int = 4, cuts: int = 0,
             cut_s: float = 1.5) -> dict[str, Any]:
    """`kills` × `kill -9` of the active detector `a`, then `cuts` × SIGSTOP of it for
    `cut_s` (its link goes silent without a close: only its Zenoh lease tells the router)
    and SIGCONT. After each, `a` comes back (restarted, or resumed) and takes the robots
    back from `b` by a handover on the seq."""
    import zenoh

    from detector.transport import Keys

    ids = [f"t{i}" for i in range(robots)]
    coll = Collector(session)
    tokens: list[tuple[float, str, str, bool]] = []  # the router's view, as this process sees

    def on_token(sample) -> None:
        robot, _, det = str(sample.key_expr)[len(f"{PREFIX}/robot/"):].partition("/monitor/")
        tokens.append((time.time(), robot, det, sample.kind == zenoh.SampleKind.PUT))

    live = session.liveliness().declare_subscriber(Keys(PREFIX).monitor("*", "*"), on_token)
    config = json.dumps({"auto_reset_s": 0.2})
    procs = {"a": _detector(endpoint, "a", "*", log, config),
             "b": _detector(endpoint, "b", "*", log, config)}
    gen = _generator(endpoint, ids, 3600, log)
    events: list[dict[str, Any]] = []
    rng = random.Random(0)
    cpu: dict[str, float] = {}
    try:
        for k in range(kills + cuts):
            kind = "kill" if k < kills else "cut"

            def steady() -> bool:
                now = time.time()
                return all(_monitors(session, r) == {"a", "b"} for r in ids) and all(
                    coll.last_from.get(r, ("", 0))[0] == "a"
                    and now - coll.last_from[r][1] < 0.05 for r in ids)
            _wait(steady, 120, "a active and b standby on every robot")
            if k == 0:  # CPU of the active and of the standby, same robots, same stream
                c0, w0 = {d: cpu_seconds(p.pid) for d, p in procs.items()}, time.perf_counter()
                time.sleep(3.0)
                cpu = {f"{d}_cores": round((cpu_seconds(p.pid) - c0[d])
                                           / (time.perf_counter() - w0), 3)
                       for d, p in procs.items()}
            time.sleep(rng.uniform(0.3, 1.3))  # a random phase of the pushes
            t0 = time.time()
            os.kill(procs["a"].pid, signal.SIGKILL if kind == "kill" else signal.SIGSTOP)

            def taken(t0: float = t0) -> bool:
                return all(coll.last_from.get(r, ("", 0))[0] == "b"
                           and coll.last_from[r][1] > t0 for r in ids)
            _wait(taken, 10, "b taking over every robot")
            events.append({"kind": kind, "t": t0})
            if kind == "kill":
                procs["a"].wait(5)
                procs["a"] = _detector(endpoint, "a", "*", log, config)
            else:
                time.sleep(max(0.0, t0 + cut_s - time.time()))
                os.kill(procs["a"].pid, signal.SIGCONT)
        _wait(steady, 120, "a back after the last event")
        time.sleep(2.0)
    finally:
        for p in procs.values():
            with contextlib.suppress(OSError):
                os.kill(p.pid, signal.SIGCONT)
            _stop(p)
        gen.kill()
        gen.wait(5)
        live.undeclare()
        coll.close()
    out: dict[str, Any] = {"robots": robots, "kills": kills, "cuts": cuts, "cut_s": cut_s}
    for kind in ("kill", "cut"):
        evs = [ev for ev in events if ev["kind"] == kind]
        if evs:
            out[kind] = _takeovers(evs, coll, tokens, ids)
    out.update(_handovers(coll, ids, events))
    seqs = [x[1] for r in ids for x in coll.index[r]]
    out.update({
        "duplicate_alerts": duplicate_alerts(coll.alerts),
        "duplicate_alert_details": duplicate_alert_details(coll.alerts),
        "alerts": len(coll.alerts),
        "collision_starts_per_push": collision_starts_per_push(coll.alerts, ids, min(seqs),
                                                               max(seqs)),
        "event_times": [(ev["kind"], round(ev["t"], 3)) for ev in events],
        "cpu_active_a_and_standby_b": cpu,
    })
    return out


def _takeovers(events: list[dict], coll: Collector, tokens: list, ids: list[str]) -> dict:
    """Per takeover and robot: time to b's first index, split at the moment the router's
    token deletion reached this process (router side | b's reaction, publication and
    delivery); samples without index; whether a latched collision stayed latched."""
    takeover_s, router_s, react_s, missing, latched, carried = [], [], [], [], 0, 0
    early = from_onset = 0
    for ev in events:
        for r in ids:
            rows = coll.index[r]
            before = [x for x in rows if x[0] <= ev["t"]]
            after_b = next(x for x in rows if x[0] > ev["t"] and x[3] == "b")
            takeover_s.append(after_b[0] - ev["t"])
            gone = next((t for t, robot, det, up in tokens
                         if t > ev["t"] and robot == r and det == "a" and not up), None)
            if gone is not None:
                router_s.append(gone - ev["t"])
                react_s.append(after_b[0] - gone)
            s0 = before[-1][1] if before else after_b[1]
            indexed = {x[1] for x in rows if s0 < x[1] < after_b[1]}
            missing.append(after_b[1] - s0 - 1 - len(indexed))
            if before and before[-1][4]:  # while a collision was latched
                latched += 1
                carried += after_b[4]
                # b takes over at its own next sample, which may precede the collision's
                # onset when it lags: then its first index rightly has no collision; what
                # must hold is the latch from the onset's seq on
                onset = max((a["seq"] for t, robot, a, _ in coll.alerts
                             if robot == r and t <= ev["t"] and a["level"] == "collision"
                             and a["edge"] == "start"), default=None)
                if onset is not None and after_b[1] < onset:
                    early += 1
                    at_onset = next((x for x in rows if x[0] > ev["t"] and x[3] == "b"
                                     and x[1] >= onset), after_b)
                    from_onset += at_onset[4]
                else:
                    from_onset += after_b[4]
    return {"events": len(events), "takeovers": len(takeover_s),
            "takeover_ms": percentiles(takeover_s, scale=1e3),
            "token_gone_at_router_ms": percentiles(router_s, scale=1e3) if router_s else None,
            "b_reaction_after_token_ms": percentiles(react_s, scale=1e3) if react_s else None,
            "samples_without_index_per_takeover": percentiles(missing, scale=1.0),
            "during_a_latched_collision": latched,
            "latch_held_in_first_index_after_takeover": carried,
            "of_which_b_started_before_the_onset": early,
            "latch_held_from_the_onset_seq": from_onset}


def _handovers(coll: Collector, ids: list[str], events: list[dict]) -> dict:
    """a taking the robots back from b (planned handovers on the seq): the samples neither
    indexed at each switch; index samples published twice, those within 2 s after a kill
    (b starts at its next sample: it cannot know how far the killed one got) apart."""
    gaps, dup_after_kill, dup_else = [], 0, 0
    kills = [ev["t"] for ev in events if ev["kind"] == "kill"]
    for r in ids:
        rows = sorted(coll.index[r], key=lambda x: (x[1], x[0]))
        first_seen: dict[int, tuple] = {}
        for x in rows:
            if x[1] in first_seen:
                if any(0 <= x[0] - t < 2.0 for t in kills):
                    dup_after_kill += 1
                else:
                    dup_else += 1
            else:
                first_seen[x[1]] = x
        runs = []
        for x in first_seen.values():
            if runs and runs[-1][0] == x[3]:
                runs[-1][2] = x[1]
            else:
                runs.append([x[3], x[1], x[1]])
        gaps += [nxt[1] - prev[2] - 1 for prev, nxt in itertools.pairwise(runs)
                 if prev[0] == "b" and nxt[0] == "a"]
    return {"handovers_b_to_a": len(gaps),
            "samples_without_index_per_handover": percentiles(gaps, scale=1.0) if gaps
            else None,
            "handovers_with_a_gap": sum(g > 0 for g in gaps),
            "duplicate_index_samples_after_kills": dup_after_kill,
            "duplicate_index_samples_elsewhere": dup_else}


# --- capacity --------------------------------------------------------------------------------
def capacity(endpoint: str, session, shards: int, levels: list[int], level_s: float,
             router_pid: int, log) -> dict[str, Any]:
    dets = [_detector(endpoint, f"d{i}", f"s{i}-*" if shards > 1 else "*", log)
            for i in range(shards)]
    out = []
    # the same robots from level to level (models resolved once; each level restarts seq)
    fleet_ids = [f"s{i % shards}-{i}" for i in range(max(levels))]
    try:
        _wait(lambda: all(p.poll() is None for p in dets), 5, "detectors")
        # every robot's model resolved and its kernels warm before the first level (a loaded
        # machine takes tens of seconds to start a detector)
        coll = Collector(session)
        gen = _generator(endpoint, fleet_ids, 300, log)
        try:
            _wait(lambda: all(coll.index.get(r) for r in fleet_ids), 240, "every robot indexed")
        finally:
            gen.kill()
            gen.wait(5)
            coll.close()
        time.sleep(1.0)
        for n in levels:
            ids = fleet_ids[:n]
            coll = Collector(session)
            warm = 1.5
            gen = _generator(endpoint, ids, warm + level_s, log)
            assert gen.stdout is not None
            gen.stdout.readline()  # it publishes from now on
            time.sleep(warm + 0.5)  # model resolution, first samples
            pids = {**{f"detector_{i}": p.pid for i, p in enumerate(dets)},
                    "router": router_pid, "generator": gen.pid}
            c0 = {k: cpu_seconds(pid) for k, pid in pids.items()}
            c0["collector"], w0 = cpu_seconds(), time.perf_counter()
            time.sleep(level_s - 1.0)
            wall = time.perf_counter() - w0
            cpu = {f"{k}_cores": round((cpu_seconds(pid) - c0[k]) / wall, 3)
                   for k, pid in pids.items()}
            cpu["collector_cores"] = round((cpu_seconds() - c0["collector"]) / wall, 3)
            stdout, _ = gen.communicate(timeout=60)
            time.sleep(0.5)
            coll.close()
            sent = json.loads(stdout.strip().splitlines()[-1])
            first = int(warm * 1000) + 500
            lat, lost = [], 0
            for r in ids:
                rows = [x for x in coll.index[r] if x[1] >= first]
                lat.extend(x[0] - x[2] for x in rows)
                lost += (sent["samples"] - first) - len({x[1] for x in rows})
            level = {"robots": n, "lost": int(lost), "publish_rate_hz": round(sent["rate_hz"], 1),
                     **({f"e2e_{k}_ms": v for k, v in percentiles(lat, scale=1e3).items()
                         if k != "n"} if lat else {}), **cpu}
            level["sustained"] = (lost == 0 and sent["rate_hz"] >= 950
                                  and level.get("e2e_p99_ms", 1e9) < SUSTAIN_P99_S * 1e3)
            if sent["rate_hz"] < 950:
                level["generator_limited"] = True
            out.append(level)
            print(f"  {shards} detector(s), {n:3d} robots: p99 "
                  f"{level.get('e2e_p99_ms', float('nan')):.2f} ms, lost {lost}, generator "
                  f"{sent['rate_hz']:.0f} Hz, CPU {cpu} -> "
                  f"{'ok' if level['sustained'] else 'NOT sustained'}", flush=True)
            if not level["sustained"]:
                break
    finally:
        for p in dets:
            _stop(p)
    ok = [lv["robots"] for lv in out if lv["sustained"]]
    return {"detector_processes": shards, "levels": out,
            "robots_sustained": max(ok) if ok else 0}


# --- fleet view ------------------------------------------------------------------------------
def fleet(endpoint: str, robots: int, viewers: int, seconds: float, log) -> dict[str, Any]:
    import httpx

    port = free_port()
    # --full-rate-views: the robot page takes its robot at full rate, as in the README's
    # figures (the default draws it from its summaries)
    server = _start(["-m", "server.cli", "serve", "--zenoh-mode", "client", "--zenoh-connect",
                     endpoint, "--prefix", PREFIX, "--port", str(port), "--no-3d",
                     "--full-rate-views"], log)
    ids = [f"f{i}" for i in range(robots)]
    gen = _generator(endpoint, ids, 4 + 3 * seconds + 10, log, with_index=True)
    base = f"http://127.0.0.1:{port}"
    try:
        def seen() -> bool:
            try:
                body = httpx.get(f"{base}/api/fleet", timeout=2).json()
            except httpx.HTTPError:
                return False
            return sum(r["monitored_by"] is not None and r["score"] is not None
                       for r in body["robots"]) == robots
        _wait(seen, 180, "every robot in the fleet view")
        time.sleep(1.0)
        res: dict[str, Any] = {"robots": robots, "viewers": viewers, "seconds": seconds,
                               "load_average_before": os.getloadavg()}

        def received() -> tuple[int, int]:  # (index samples, summaries) taken in, all robots
            rows = httpx.get(f"{base}/api/robots", timeout=5).json()
            return (sum(r["received"].get("index", 0) for r in rows),
                    sum(r["received"].get("summary", 0) for r in rows))

        def phase(name: str, fleet_viewers: int, stream: str | None) -> None:
            """`fleet_viewers` polling /api/fleet twice a second and, with `stream`, one
            robot page's live stream of that robot (its WebSocket, frames acknowledged)."""
            stop = time.monotonic() + seconds
            polls: list[float] = []
            sizes: list[int] = []
            frames: list[int] = [0]

            def viewer() -> None:
                with httpx.Client(base_url=base, timeout=5) as client:
                    while time.monotonic() < stop:
                        t0 = time.perf_counter()
                        r = client.get("/api/fleet")
                        polls.append(time.perf_counter() - t0)
                        sizes.append(len(r.content))
                        time.sleep(max(0.0, 0.5 - (time.perf_counter() - t0)))

            def page() -> None:
                asyncio.run(_watch_stream(base, stream, stop, frames))

            threads = [threading.Thread(target=viewer, daemon=True)
                       for _ in range(fleet_viewers)]
            if stream is not None:
                threads.append(threading.Thread(target=page, daemon=True))
                time.sleep(0.5)  # the hub subscribes to the viewed robot within SYNC_S
            (i0, s0), c0, w0 = received(), cpu_seconds(server.pid), time.perf_counter()
            for t in threads:
                t.start()
            if threads:
                for t in threads:
                    t.join(seconds + 10)
            else:
                time.sleep(seconds)
            wall = time.perf_counter() - w0
            cpu = cpu_seconds(server.pid) - c0
            (i1, s1) = received()
            out = {"server_cpu_percent": round(100 * cpu / wall, 1),
                   "index_received_per_s": round((i1 - i0) / wall),
                   "summaries_received_per_s": round((s1 - s0) / wall),
                   # what the generator achieved: robots × 40 summaries/s at the nominal rate
                   "rate_fraction": round((s1 - s0) / wall / (robots / BUCKET_S), 3)}
            if polls:
                out.update(poll_ms=percentiles(polls, scale=1e3),
                           response_bytes=int(np.mean(sizes)),
                           polls_per_s=round(len(polls) / seconds, 2))
            if stream is not None:
                out["stream_frames_per_s"] = round(frames[0] / seconds, 1)
            res[name] = out

        phase("no_viewer", 0, None)
        phase("fleet_viewers", viewers, None)
        phase("fleet_viewers_and_one_robot_page", viewers, ids[0])
        res["load_average"] = os.getloadavg()
    finally:
        gen.kill()
        gen.wait(5)
        _stop(server)
    return res


async def _watch_stream(base: str, robot: str, stop: float, frames: list[int]) -> None:
    """The robot page's WebSocket for `robot` until `stop` (monotonic), acknowledging each
    frame as the page does; counts frames into frames[0]."""
    import websockets

    async with websockets.connect(base.replace("http", "ws") + f"/ws?robot={robot}",
                                  max_size=None) as ws:
        while time.monotonic() < stop:
            try:
                msg = json.loads(await asyncio.wait_for(ws.recv(), timeout=1.0))
            except TimeoutError:
                continue
            if msg.get("type") == "batch":
                if msg.get("frame") is not None:
                    frames[0] += 1
                await ws.send(json.dumps({"type": "ack", "n": msg["n"]}))


PARTS = ("takeover", "capacity", "fleet")


def run(quick: bool = False, kills: int | None = None, log_path: Path | None = None,
        parts: tuple[str, ...] = PARTS, cuts: int | None = None,
        fleet_robots: tuple[int, ...] = (20,), takeover_robots: int = 4) -> dict:
    kills = kills or (5 if quick else 24)
    cuts = cuts if cuts is not None else (2 if quick else 8)
    levels = [2, 4, 8] if quick else [2, 4, 6, 8, 10, 12, 14, 16, 20, 24]
    log_path = log_path or Path("/tmp/nullguard_bench_scale.log")
    result: dict[str, Any] = {"machine": machine(), "quick": quick,
                              "uptime_before": _uptime()}
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    with open(log_path, "w") as log:
        router = _start(["-m", "bench.bench_scale", "--router", str(port)], log)
        session = connect(endpoint)
        try:
            if "takeover" in parts:
                result["takeover"] = takeover(endpoint, session, kills, log,
                                              robots=takeover_robots, cuts=cuts)
                result["uptime_after_takeover"] = _uptime()
            if "capacity" in parts:
                result["capacity"] = [capacity(endpoint, session, k, levels,
                                               3.0 if quick else 4.0, router.pid, log)
                                      for k in (1, 2)]
                result["uptime_after_capacity"] = _uptime()
            if "fleet" in parts:
                result["fleet"] = [fleet(endpoint, n, 5, 5.0 if quick else 10.0, log)
                                   for n in fleet_robots]
                result["uptime_after_fleet"] = _uptime()
        finally:
            session.close()
            _stop(router)
    return result


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--kills", type=int, default=None, help="kill -9 takeovers (default 24)")
    p.add_argument("--cuts", type=int, default=None,
                   help="takeovers after a SIGSTOP of the active detector (default 8)")
    p.add_argument("--out", type=Path, default=None, help="save the result as JSON here")
    p.add_argument("--parts", default=",".join(PARTS),
                   help=f"comma-separated, of {', '.join(PARTS)} (default: all)")
    p.add_argument("--takeover-robots", type=int, default=4,
                   help="robots of the takeover part (default 4)")
    p.add_argument("--fleet-robots", default="20",
                   help="comma-separated robot counts of the fleet part (default 20)")
    p.add_argument("--router", type=int, default=None, help=argparse.SUPPRESS)
    p.add_argument("--generate", default=None, help=argparse.SUPPRESS)
    p.add_argument("--ids", default="", help=argparse.SUPPRESS)
    p.add_argument("--seconds", type=float, default=10.0, help=argparse.SUPPRESS)
    p.add_argument("--with-index", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.router is not None:
        router_main(args.router)
        return
    if args.generate is not None:
        generate_main(args.generate, args.ids.split(","), args.seconds, args.with_index)
        return
    res = run(args.quick, args.kills, parts=tuple(args.parts.split(",")), cuts=args.cuts,
              fleet_robots=tuple(int(n) for n in args.fleet_robots.split(",")),
              takeover_robots=args.takeover_robots)
    if args.out:
        save(res, args.out)
    print(json.dumps(res, indent=1, default=float))


if __name__ == "__main__":
    main()
