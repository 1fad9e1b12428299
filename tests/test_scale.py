"""Shards and failover with real processes behind a real Zenoh router (zenoh-python, router
mode, loopback): `nullguard detect --robots KEYEXPR` split a fleet, and a standby takes over
from a `kill -9`-ed active detector with its collision latch and without a second alert."""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path

import pytest
import zenoh
from test_pipeline_support import Service, wait_until

from bench.bench_scale import (
    PERIOD,
    Collector,
    Forwarder,
    Telemetry,
    collision_starts_per_push,
    duplicate_alerts,
)
from detector import wire
from detector.transport import Keys, explicit_config
from server.testing import free_port

PREFIX = "scale"


@pytest.fixture
def router():
    port = free_port()
    session = zenoh.open(explicit_config(listen=[f"tcp/127.0.0.1:{port}"], mode="router"))
    try:
        yield session, f"tcp/127.0.0.1:{port}"
    finally:
        session.close()


def _detector(endpoint: str, detector_id: str, robots: str, log: Path,
              config: dict | None = None) -> Service:
    return Service(["detect", "--zenoh-mode", "client", "--zenoh-connect", endpoint,
                    "--prefix", PREFIX, "--robot", "iiwa", "--info-timeout", "0.3",
                    "--detector-id", detector_id, "--robots", robots,
                    "--detector-config", json.dumps(config or {})], log)


class Robots:
    """The robots' state at 1 kHz from this process (paced with sleeps, own thread);
    `add` starts one more robot at any time."""

    def __init__(self, session, ids: list[str]):
        self.session = session
        self.tel = Telemetry()
        self.pubs: dict[str, tuple[object, list[int]]] = {}
        self._lock = threading.Lock()
        for r in ids:
            self.add(r)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def add(self, robot_id: str) -> None:
        pub = self.session.declare_publisher(
            Keys(PREFIX).state(robot_id), congestion_control=zenoh.CongestionControl.BLOCK)
        with self._lock:
            self.pubs[robot_id] = (pub, [0])

    def _run(self) -> None:
        t0, k, stamp0 = time.perf_counter(), 0, time.time()
        while not self._stop.is_set():
            with self._lock:
                pubs = list(self.pubs.values())
            stamp = stamp0 + k * 1e-3  # evenly: the detector sees no jitter of this thread
            for pub, seq in pubs:
                pub.put(self.tel.state(stamp, seq[0]))
                seq[0] += 1
            k += 1
            delay = t0 + k * 1e-3 - time.perf_counter()
            if delay > 0:
                time.sleep(delay)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        for pub, _ in self.pubs.values():
            pub.undeclare()


def _monitors(session, robot: str) -> set[str]:
    replies = session.liveliness().get(Keys(PREFIX).monitor(robot, "*"), timeout=2.0)
    return {str(r.ok.key_expr).rpartition("/")[2] for r in replies if r.ok is not None}


def test_shards_split_a_fleet_and_pick_up_a_late_robot(router, tmp_path):
    session, endpoint = router
    shards = {"d1": "cell1-*", "d2": "cell2-*,arm9"}
    owner = {"cell1-a": "d1", "cell1-b": "d1", "cell2-a": "d2", "arm9": "d2",
             "cell2-late": "d2"}
    coll = Collector(session, PREFIX)
    dets = {d: _detector(endpoint, d, robots, tmp_path / f"{d}.log")
            for d, robots in shards.items()}
    robots = Robots(session, ["cell1-a", "cell1-b", "cell2-a", "arm9", "other"])
    try:
        def indexed(ids) -> bool:
            assert all(d.alive() for d in dets.values()), [d.log()[-2000:] for d in
                                                           dets.values()]
            return all(len(coll.index.get(r, [])) > 200 for r in ids)

        wait_until(lambda: indexed(["cell1-a", "cell1-b", "cell2-a", "arm9"]), 90,
                   what="every robot of a shard indexed")
        robots.add("cell2-late")  # appears later: its shard picks it up
        wait_until(lambda: indexed(owner), 60, what="the late robot indexed")
        tokens = {r: _monitors(session, r) for r in [*owner, "other"]}
    finally:
        robots.close()
        time.sleep(0.3)
        coll.close()
        for d in dets.values():
            d.stop()
    assert tokens == {**{r: {d} for r, d in owner.items()}, "other": set()}
    assert "other" not in coll.index  # no shard matches it: nobody computes it
    for r, d in owner.items():
        rows = coll.index[r]
        assert {x[3] for x in rows} == {d}, r  # one detector only, the attachment says which
        seqs = [x[1] for x in rows]
        assert len(seqs) == len(set(seqs)), f"{r}: an index sample published twice"
        assert seqs == sorted(seqs) and seqs[-1] - seqs[0] + 1 - len(seqs) < 0.01 * len(seqs)


def test_standby_takes_over_a_kill_9_with_the_latch_and_no_second_alert(router, tmp_path):
    """`b` is deaf (its own thresholds never fire): any collision it reports after the
    takeover was carried from `a`'s alert, not detected again."""
    session, endpoint = router
    coll = Collector(session, PREFIX)
    a = _detector(endpoint, "a", "*", tmp_path / "a.log")
    b = _detector(endpoint, "b", "*", tmp_path / "b.log",
                  {"score_threshold": 1e9, "contact_ratio": 1.0})
    robots = Robots(session, ["arm0", "arm1"])
    ids = ["arm0", "arm1"]
    try:
        def latched_on_a() -> bool:
            assert a.alive() and b.alive(), a.log()[-2000:] + b.log()[-2000:]
            rows = {r: coll.index.get(r, []) for r in ids}
            return all(rows[r] and rows[r][-1][3] == "a" and rows[r][-1][4] for r in ids) \
                and all(_monitors(session, r) == {"a", "b"} for r in ids)

        wait_until(latched_on_a, 90, 0.1, what="a active with a collision latched, b standby")
        time.sleep(0.3)
        t_kill = time.time()
        os.kill(a.proc.pid, signal.SIGKILL)
        a.proc.wait(5)

        def on_b() -> bool:
            return all(r in coll.last_from and coll.last_from[r][0] == "b"
                       and coll.last_from[r][1] > t_kill for r in ids)

        wait_until(on_b, 10, 0.01, what="b taking over")
        # more than one push (PERIOD) later: b stayed latched and announced nothing new
        time.sleep(1.5 * PERIOD / 1000)
        # from b's first index on (a's last ones may still be in flight at the kill)
        after = {r: coll.index[r][next(i for i, x in enumerate(coll.index[r])
                                       if x[0] > t_kill and x[3] == "b"):] for r in ids}
        session.put(Keys(PREFIX).cmd("arm0", "detector", "clear"), wire.Clear().to_json())
        wait_until(lambda: coll.index["arm0"][-1][3] == "b" and not coll.index["arm0"][-1][4],
                   10, what="the carried latch cleared on b")
    finally:
        robots.close()
        time.sleep(0.3)
        coll.close()
        a.stop()
        b.stop()
    takeover_s = {r: after[r][0][0] - t_kill for r in ids}
    assert max(takeover_s.values()) < 2.0, takeover_s  # loose: a loaded 2-core machine
    logs = "\n--- a ---\n" + a.log()[-4000:] + "\n--- b ---\n" + b.log()[-4000:]
    for r in ids:
        assert {x[3] for x in after[r]} == {"b"}
        assert all(x[4] for x in after[r]), f"{r}: the latch was not carried{logs}"
    starts = [(robot, a_["seq"], det) for _, robot, a_, det in coll.alerts
              if a_["level"] == "collision" and a_["edge"] == "start"]
    assert sorted(r for r, _, _ in starts) == ids, starts  # one per robot, by a, never again
    assert {det for _, _, det in starts} == {"a"}
    keyed = [(robot, a_["seq"], a_["level"], a_["edge"]) for _, robot, a_, _ in coll.alerts]
    assert len(keyed) == len(set(keyed)), "an alert published twice"
    clears = [a_ for _, robot, a_, det in coll.alerts if a_["rule"] == "clear"]
    assert [(c["level"], c["edge"]) for c in clears] == [("collision", "end")]


def _runs(coll: Collector, r: str) -> tuple[list[tuple[str, int, int]], list[tuple[int, str]]]:
    """Robot `r`'s index in seq order: the runs of seqs by one detector, as (detector, first
    seq, last seq) (a run may have gaps: samples a loaded detector dropped), and the samples
    indexed again (seq, by whom)."""
    runs: list[tuple[str, int, int]] = []
    again, seen = [], set()
    for x in sorted(coll.index[r], key=lambda x: (x[1], x[0])):
        if x[1] in seen:
            again.append((x[1], x[3]))
            continue
        seen.add(x[1])
        if runs and runs[-1][0] == x[3]:
            runs[-1] = (x[3], runs[-1][1], x[1])
        else:
            runs.append((x[3], x[1], x[1]))
    return runs, again


def test_handover_on_the_sequence_and_a_network_cut(router, tmp_path):
    """`b` runs alone; `a` (lower id) joins: `b` hands over on the seq, no seq indexed twice
    or skipped. `a`'s link is cut (a forwarder that stops moving bytes, sockets open): `b`
    takes over within `a`'s Zenoh lease. The link heals: `a` finds its session gone, stands
    by, asks, and takes the robots back on the seq again; never an alert twice."""
    session, endpoint = router
    fwd = Forwarder(int(endpoint.rpartition(":")[2]))
    coll = Collector(session, PREFIX)
    config = {"auto_reset_s": 0.2}
    ids = ["arm0", "arm1"]
    robots = Robots(session, ids)
    b = _detector(endpoint, "b", "*", tmp_path / "b.log", config)
    a = None
    try:
        def all_on(det: str, since: float = 0.0) -> bool:
            assert b.alive() and (a is None or a.alive()), \
                b.log()[-3000:] + (a.log()[-3000:] if a else "")
            return all(coll.last_from.get(r, ("", 0))[0] == det
                       and coll.last_from[r][1] > since for r in ids)

        wait_until(lambda: all_on("b"), 90, 0.05, what="b publishing alone")
        a = _detector(f"tcp/127.0.0.1:{fwd.port}", "a", "*", tmp_path / "a.log", config)
        wait_until(lambda: all_on("a"), 90, 0.05, what="a taking over from b on the seq")
        time.sleep(1.2)  # a push (PERIOD) on a
        t_cut = time.time()
        fwd.cut()
        wait_until(lambda: all_on("b", t_cut), 10, 0.01, what="b taking over the cut a")
        takeover_s = max(coll.last_from[r][1] for r in ids) - t_cut
        tokens_cut = {r: _monitors(session, r) for r in ids}
        time.sleep(1.2)  # a push on b while a still believes it is active
        t_heal = time.time()
        fwd.heal()
        wait_until(lambda: all_on("a", t_heal), 30, 0.05, what="a back, handed over on the seq")
        time.sleep(1.2)
    finally:
        robots.close()
        time.sleep(0.3)
        coll.close()
        for d in (a, b):
            if d is not None:
                d.stop()
        fwd.close()
    log_a = a.log() if a else ""
    assert "session to the router lost" in log_a and "session to the router back" in log_a
    assert tokens_cut == {r: {"b"} for r in ids}  # the router dropped a's tokens
    assert 0.2 < takeover_s < 1.0 + 2.0, takeover_s  # a's lease 1 s (slack: loaded machine)
    for r in ids:
        runs, again = _runs(coll, r)
        dets = [d for d, _, _ in runs]
        # b, a (planned handover), b (the cut), a (back, handed over); on a starved machine
        # a detector whose keep-alives stall past its 1 s lease may fail over once more
        assert dets[:3] == ["b", "a", "b"] and dets[-1] == "a", runs
        (_, _, b1), (_, a1, a2) = runs[0], runs[1]
        # the planned handovers leave no gap, unless the incumbent lagged so far that it did
        # not answer within ASK_TIMEOUT_S and had passed `until` when asked again (a known
        # limitation: then the newcomer starts at its next sample; never a seq twice)
        retried = "asking again" in log_a
        assert a1 == b1 + 1 or retried, runs
        if len(runs) == 4:
            assert runs[3][1] == runs[2][2] + 1 or retried, runs
        # the takeover after the cut starts at b's next sample: if b lagged a, it indexes
        # again what a had published before the cut (counted by bench_scale); nothing else
        assert all(a1 <= seq <= a2 and who == "b" for seq, who in again), (runs, again[:8])
    assert duplicate_alerts(coll.alerts) == 0
    hist = collision_starts_per_push(coll.alerts, ids, 0, min(
        max(x[1] for x in coll.index[r]) for r in ids))["histogram"]
    assert set(hist) <= {"0", "1"} and hist.get("1"), hist  # never a push announced twice
