"""The dashboard's ring of index samples: what the detector writes is what the traces read."""

from __future__ import annotations

import json
import time

import msgspec
import numpy as np
import pytest

from detector import wire
from detector.summary import Summarizer, summarize_truth
from server.buffers import BUCKET_S, HISTORY_S, RobotFeed

pytestmark = pytest.mark.parallel  # offline: scripts/test.sh runs it on every core


def _index_payload(rng: np.random.Generator, n: int = 7, k: int = 1, seq: int = 1) -> bytes:
    return wire.encode(wire.Index(
        stamp=1e9 + seq * 1e-3, seq=seq, tau_ext=rng.normal(size=n).tolist(),
        N=rng.normal(size=n).tolist(), s=rng.normal(size=k).tolist(), score=0.7,
        threshold=wire.Threshold(score=5.0, rows=[0.15] * n),
        flags=wire.Flags(contact=True, collision=False, rule="score", cond=12.5, null_dim=k),
        latency=wire.Latency(2e-5, 4e-4)))


@pytest.mark.parametrize(("n", "k"), [(7, 1), (6, 2), (9, 3)])
def test_index_rows_hold_every_field_in_layout_order(n: int, k: int) -> None:
    rng = np.random.default_rng(n)
    feed = RobotFeed("r", capacity=16)
    payloads = [_index_payload(rng, n, k, seq) for seq in range(20)]  # wraps the ring
    for p in payloads:
        feed.on_index(wire.decode_obj("index", p))
    rows, count = feed.index.since(0)
    lay = feed.layout
    assert count == 20 and rows.shape == (16, len(lay.SCALARS) + 2 * n + k)
    last = json.loads(payloads[-1])
    cols = dict(zip(lay.columns(), rows[-1], strict=True))
    assert cols["stamp"] == last["stamp"] and cols["score"] == last["score"]
    assert cols["threshold"] == 5.0 and cols["cond"] == 12.5 and cols["null_dim"] == k
    assert (cols["contact"], cols["collision"]) == (1.0, 0.0)
    assert cols["latency_e2e_s"] == 4e-4 and abs(cols["received"] - time.time()) < 60
    assert np.isnan(cols["sequential"])  # this detector sends none
    np.testing.assert_array_equal(rows[-1, lay.vector("tau_ext")], last["tau_ext"])
    np.testing.assert_array_equal(rows[-1, lay.vector("N")], last["N"])
    np.testing.assert_array_equal(rows[-1, lay.vector("s")], last["s"])


def test_malformed_index_is_rejected_without_touching_the_ring() -> None:
    rng = np.random.default_rng(0)
    feed = RobotFeed("r", capacity=8)
    good = wire.decode_obj("index", _index_payload(rng))
    feed.on_index(good)
    for bad in ({**good, "N": good["N"][:-1]}, {**good, "tau_ext": ["x"] * 7},
                {**good, "score": None}, {**good, "score": float("nan")}):
        with pytest.raises(ValueError):
            feed.on_index(bad)
    assert feed.index.count == 1
    # an optional number the detector leaves out shows as a gap (NaN)
    feed.on_index({**good, "flags": {**good["flags"], "cond": None}})
    assert np.isnan(feed.index.since(1)[0][0, feed.layout.col("cond")])


def _feed_run(feed: RobotFeed, seconds: float, t0: float = 1.7e9, rate: float = 1000.0,
              spikes: dict[int, float] | None = None, index: bool = True) -> np.ndarray:
    """`seconds` of index samples at `rate` and the detector's summaries of them (`index`:
    the full-rate samples too, as for a robot somebody views); N_1 is 0.1·sin except
    one-sample spikes."""
    rng = np.random.default_rng(1)
    good = wire.decode(wire.Index, _index_payload(rng))
    stamps = t0 + np.arange(int(seconds * rate)) / rate
    spikes = spikes or {}
    msgs = []
    for i, t in enumerate(stamps):
        N = [float(0.1 * np.sin(t - t0))] * 7
        N[0] += spikes.get(i, 0.0)
        msgs.append(msgspec.structs.replace(good, stamp=float(t), seq=i, N=N))
    summarizer = Summarizer()
    for i in range(0, len(msgs), 250):  # in batches, as the hub's ingest thread does
        batch = msgs[i:i + 250]
        if index:
            feed.on_indexes(batch)
        feed.on_summaries([s for s in map(summarizer.add, batch) if s is not None])
    return stamps


def test_history_keeps_ten_minutes_of_envelopes_that_lose_no_spike() -> None:
    """11 minutes at 100 Hz into a 60-sample full-rate ring: the decimated history still
    reaches back past 10 minutes, every bucket's min / max is that of its samples, and a
    single-sample spike 9 minutes back survives any binning."""
    feed = RobotFeed("r", capacity=60)
    rate, seconds = 100.0, HISTORY_S
    spike_at = int(120 * rate)  # 2 minutes in: 9 minutes before the end
    stamps = _feed_run(feed, seconds, rate=rate, spikes={spike_at: 7.0})
    with feed.lock:
        oldest, newest = feed.span()
        assert newest == stamps[-1] and newest - oldest >= 600.0
        col = feed.layout.columns().index("N_1")
        for points in (40, 600, 10_000):
            env = feed.envelopes(stamps[0], stamps[-1], points)
            assert env["source"] == "history" and env["t"].shape[0] <= points
            assert np.nanmax(env["max"][:, col]) == pytest.approx(7.0, abs=0.2)
            assert np.nanmin(env["min"][:, col]) == pytest.approx(-0.1, abs=1e-3)
        # the bins around the spike: the spike is in the bin that holds its stamp
        env = feed.envelopes(stamps[spike_at] - 1.0, stamps[spike_at] + 1.0, 10_000)
        assert env["resolution_s"] == BUCKET_S
        hit = env["t"][np.argmax(env["max"][:, col])]
        assert stamps[spike_at] - BUCKET_S <= hit <= stamps[spike_at]
        # inside the full-rate ring, the envelopes are the samples themselves
        env = feed.envelopes(stamps[-30], stamps[-1], 1000)
        assert env["source"] == "raw" and env["t"].shape[0] == 30
        np.testing.assert_array_equal(env["t"], stamps[-30:])


def test_a_robot_known_by_its_summaries_alone_has_history_and_a_newest_sample() -> None:
    """No full-rate index (nobody views the robot): the history, the span and the newest
    sample come from the summaries; a spike still lands in its bucket."""
    feed = RobotFeed("r", capacity=60)
    stamps = _feed_run(feed, 20.0, spikes={5000: 3.0}, index=False)
    with feed.lock:
        assert feed.index.count == 0 and feed.received["summary"] > 0
        oldest, newest = feed.span()
        assert oldest == stamps[0] and stamps[-1] - BUCKET_S <= newest <= stamps[-1]
        assert feed.last_index["stamp"] == newest
        env = feed.envelopes(stamps[0], stamps[-1], 100)
        col = feed.layout.columns().index("N_1")
        assert env["source"] == "history" and np.nanmax(env["max"][:, col]) == pytest.approx(
            3.0, abs=0.2)
        env = feed.envelopes(stamps[4990], stamps[5010], 1000)
        hit = env["t"][np.argmax(env["max"][:, col])]
        assert stamps[5000] - BUCKET_S <= hit <= stamps[5000]


def _truth(stamp: float, seq: int, col: tuple[int, float] | None) -> wire.Truth:
    """A truth sample; `col`: (collision id, |force| [N]) or None."""
    z7 = [0.0] * 7
    c = None if col is None else wire.Collision(col[0], f"link_{col[0]}", [0.0, 0.0, 0.4],
                                                [0.6 * col[1], 0.8 * col[1], 0.0])
    return wire.Truth(stamp, seq, z7, z7, z7, [0.0] * 6, [0.0] * 3, c)


def _feed_truth(feed: RobotFeed, samples: list[wire.Truth], per_batch: int = 3) -> None:
    """The samples through the simulator's summarizer into the feed, a few per ingest."""
    out = summarize_truth(samples)
    for i in range(0, len(out), per_batch):
        feed.on_truth_summaries(out[i:i + per_batch])


def test_truth_windows_from_summaries_are_the_runs_of_the_samples() -> None:
    """Random collisions (back to back, across buckets, 1 to 80 ms), a restart and lost
    summaries: the windows are the runs of consecutive delivered samples with one collision,
    to the sample, with their peak force."""
    rng = np.random.default_rng(7)
    samples, seq, stamp = [], 0, 1.7e9
    for _ in range(2):  # a restart between the parts: seq back to 0, stamps go on
        seq = 0
        for _ in range(60):
            cid = None if rng.random() < 0.4 else int(rng.integers(0, 4))
            for _ in range(int(rng.integers(1, 80))):
                col = None if cid is None else (cid, float(rng.uniform(5, 100)))
                samples.append(_truth(round(stamp, 6), seq, col))
                seq, stamp = seq + 1, stamp + 1e-3
        stamp += 0.5
    summaries = summarize_truth(samples)
    assert sum(m.count for m in summaries) == len(samples)
    kept = [m for i, m in enumerate(summaries) if i % 17 != 5]  # Zenoh dropped a few
    seqs = {(m.first_stamp, m.stamp) for m in kept}
    delivered = [t for t in samples if any(a <= t.stamp <= b for a, b in seqs)]
    feed = RobotFeed("r")
    for i in range(0, len(kept), 4):
        feed.on_truth_summaries(kept[i:i + 4])
    # the reference: runs over the delivered samples, broken by a seq not +1 or another id
    ref, cur, prev = [], None, None
    for t in delivered:
        cid = None if t.collision is None else t.collision.id
        force = 0.0 if t.collision is None else float(np.linalg.norm(t.collision.force_world))
        if cur is not None and (prev is None or t.seq != prev + 1 or cid != cur[0]):
            ref.append(cur)
            cur = None
        if cid is not None:
            cur = [cid, t.stamp, t.stamp, force] if cur is None else \
                [cid, cur[1], t.stamp, max(cur[3], force)]
        prev = t.seq
    open_at_end = cur is not None
    if cur is not None:
        ref.append(cur)
    got = list(feed.truth_windows)
    assert len(got) == len(ref) > 50
    for i, (w, (cid, start, end, peak)) in enumerate(zip(got, ref, strict=True)):
        assert (w["id"], w["link"], w["start"]) == (cid, f"link_{cid}", start)
        assert w["end"] == (None if open_at_end and i == len(ref) - 1 else end)
        assert w["peak_force"] == pytest.approx(peak)


def test_events_thresholds_and_truth_windows_of_a_span() -> None:
    feed = RobotFeed("r", capacity=1000)
    rng = np.random.default_rng(2)
    good = wire.decode_obj("index", _index_payload(rng))
    t0 = 1.7e9
    truth = []
    for i in range(3000):
        t = t0 + i * 1e-3
        thr = good["threshold"] if i < 1500 else {**good["threshold"], "score": 8.0}
        feed.on_index({**good, "stamp": t, "seq": i, "threshold": thr})
        truth.append(_truth(t, i, (3, 50.0) if 1000 <= i < 1200 else None))
    _feed_truth(feed, truth)
    feed.on_alert({"schema_version": wire.SCHEMA_VERSION, "stamp": t0 + 1.01, "seq": 1010, "level": "collision",
                   "edge": "start", "rule": "score", "peak_score": 9.0, "link": None})
    with feed.lock:
        ev = feed.events_in(t0 + 0.5, t0 + 2.0)
        assert [a["seq"] for a in ev["alerts"]] == [1010]
        (w,) = ev["truth_windows"]
        assert (w["id"], w["link"], w["peak_force"]) == (3, "link_3", pytest.approx(50.0))
        assert w["start"] == t0 + 1.0 and w["end"] == pytest.approx(t0 + 1.199)
        assert feed.last_truth["seq"] == 2999 and feed.last_truth["collision"] is None
        assert [round(s - t0, 3) for s, _ in ev["thresholds"]] == [0.0, 1.5]
        assert ev["thresholds"][1][1]["score"] == 8.0
        assert feed.events_in(t0 + 2.0, t0 + 2.5)["truth_windows"] == []
        # the threshold in force at the start of a later span comes with it
        assert [s - t0 for s, _ in feed.events_in(t0 + 2.0, t0 + 2.5)["thresholds"]] == [1.5]


def _samples(count: int, t0: float = 1.7e9, spike_at: int | None = None) -> list[wire.Index]:
    """1 kHz index samples, stamps half a sample off the 25 ms bucket edges; random vectors
    (one spike of 4 Nm in N_3 at `spike_at`), score and flags changing."""
    rng = np.random.default_rng(5)
    good = wire.decode(wire.Index, _index_payload(rng))
    out = []
    for i in range(count):
        N = rng.normal(scale=0.1, size=7).tolist()
        if i == spike_at:
            N[2] = 4.0
        out.append(msgspec.structs.replace(
            good, stamp=t0 + (i + 0.5) * 1e-3, seq=i, tau_ext=rng.normal(size=7).tolist(), N=N,
            score=float(rng.exponential()),
            flags=msgspec.structs.replace(good.flags, collision=bool(i % 97 == 0)),
            latency=wire.Latency(2e-5, float(rng.uniform(1e-4, 1e-3)))))
    return out


def test_a_live_frame_of_summaries_is_the_full_rate_frame_of_the_same_samples() -> None:
    """The stream's frame for a robot taken by its summaries alone against the frame the
    full-rate index rows of the same 100 samples give: every [min, max, last], the span,
    the sample count and the newest sample's stage times."""
    from server.stream import Broadcaster

    msgs = _samples(1101, spike_at=1042)
    by_summary, by_index = RobotFeed("r"), RobotFeed("r")
    summarizer = Summarizer()

    def summaries(batch: list[wire.Index]) -> list[wire.Summary]:
        return [s for s in map(summarizer.add, batch) if s is not None]

    by_summary.on_summaries(summaries(msgs[:1001]), received=1.7e9 + 1.0)  # up to bucket 39
    by_index.on_indexes(msgs[:1000], received=1.7e9 + 1.0)
    a, b = Broadcaster(None), Broadcaster(None)  # _frame reads the feed only
    with by_summary.lock, by_index.lock:
        assert a._frame("r", by_summary) is not None and b._frame("r", by_index) is not None
    received = 1.7e9 + 1.2
    by_summary.on_summaries(summaries(msgs[1001:]), received=received)  # buckets 40 - 43
    by_index.on_indexes(msgs[1000:1100], received=received)
    with by_summary.lock, by_index.lock:
        got, want = a._frame("r", by_summary), b._frame("r", by_index)
        assert a._frame("r", by_summary) is None  # nothing new since
    assert got is not None and want is not None
    assert (got["t0"], got["t"], got["samples"]) == (msgs[1000].stamp, msgs[1099].stamp, 100)
    assert (got["t0"], got["t"], got["samples"]) == (want["t0"], want["t"], want["samples"])
    for key in ("score", "threshold", "cond", "null_dim", "contact", "collision",
                "sequential", "tau_ext", "N", "s", "rows_threshold", "rule", "latency"):
        assert got[key] == want[key], key
    assert got["N"][2][1] == 4.0 and got["collision"] is True  # the spike, a one-sample flag
    assert got["lat"]["e2e"] == want["lat"]["e2e"] == msgs[1099].latency.e2e_s
    assert got["lat"]["recv"] == want["lat"]["recv"] == received
    stages = a.stats()["latency"]["r"]
    # one per summary, one per full-rate sample (each first frame: the newest row only)
    assert stages["sim_to_detector"]["n"] == 1 + 4
    assert b.stats()["latency"]["r"]["sim_to_detector"]["n"] == 1 + 100


def test_the_arm_is_posed_from_the_state_or_else_from_the_summaries() -> None:
    names = [f"j{i}" for i in range(1, 8)]
    feed = RobotFeed("r")
    msgs = _samples(60)
    summarizer = Summarizer()
    qs = [[0.01 * i + j for j in range(7)] for i in range(len(msgs))]
    out = [s for m, q in zip(msgs, qs, strict=True) if (s := summarizer.add(m, q)) is not None]
    feed.on_summaries(out)
    with feed.lock:
        assert feed.last_position() is None  # no joint names known yet
        feed.detector_info = {"joint_names": names}
        assert feed.last_position() == (names, qs[out[-1].seq], out[-1].stamp)
        assert feed.joint_names == names
    state = {"schema_version": wire.SCHEMA_VERSION, "stamp": 1.7e9 + 5.0, "seq": 7,
             "name": names[::-1], "position": [0.5] * 7, "velocity": [0.0] * 7,
             "effort": [0.0] * 7}
    feed.on_raw("state", json.dumps(state).encode())
    with feed.lock:  # the 1 kHz state, while it flows, in its own order
        assert feed.last_position() == (names[::-1], [0.5] * 7, 1.7e9 + 5.0)


def test_only_samples_keep_a_robot_fresh() -> None:
    """The detector's 1 Hz status (and alerts, audits) carry no sample of the robot: a paused
    robot whose detector still reports goes stale (the fleet view showed it "live" for ever)."""
    rng = np.random.default_rng(3)
    feed = RobotFeed("r", capacity=8)
    feed.on_index(wire.decode_obj("index", _index_payload(rng)))
    assert feed.last_seen > 0
    feed.last_seen = sampled = feed.last_seen - 5.0  # as if the sample were 5 s old
    feed.on_status({"stamp": time.time(), "samples": 1})
    feed.on_alert({"stamp": time.time(), "seq": 1, "level": "contact", "edge": "start"})
    feed.on_audit({"stamp": time.time(), "command": "sim/pause", "identity": "dashboard"})
    assert feed.last_seen == sampled and feed.seen_at["status"] > sampled
    feed.on_raw("state", b"{}")
    assert feed.last_seen > sampled
