"""The real `nullguard sim serve` on loopback Zenoh: its 40 Hz `truth_summary` always, its 1 kHz
`truth` only while somebody subscribes (Zenoh's matching status), and the summaries are
exactly those of the truth samples they stand for."""

from __future__ import annotations

import itertools
import re
import time

import pytest
from test_pipeline_support import Service, drain, endpoint, wait_until

from detector import wire
from detector.summary import summarize_truth
from detector.transport import Keys

zenoh = pytest.importorskip("zenoh")
pytest.importorskip("pybullet")

STEPS = 4000
KEYS = Keys("nullguard")


def test_truth_goes_out_while_subscribed_and_its_summaries_always(session, ports, tmp_path):
    summaries_sub = session.declare_subscriber(KEYS.truth_summary("arm0"),
                                               zenoh.handlers.FifoChannel(10_000))
    sim = Service(["sim", "serve", "--scenario", "paper", "--no-loop", "--robot-id", "arm0",
                   "--zenoh-listen", endpoint(ports["sim"]),
                   "--zenoh-connect", endpoint(ports["test"]), "--no-zenoh-multicast",
                   "--max-steps", str(STEPS)], tmp_path / "sim.log")
    summaries: list[wire.TruthSummary] = []
    truth: list[wire.Truth] = []
    truth_sub = None
    try:
        def took(seq: int) -> bool:
            summaries.extend(drain(summaries_sub, lambda s: wire.decode(wire.TruthSummary, s.payload.to_bytes())))
            return bool(summaries) and summaries[-1].seq >= seq

        wait_until(lambda: took(1000), 120, 0.02, what="a second of truth summaries")
        truth_sub = session.declare_subscriber(KEYS.truth("arm0"),
                                               zenoh.handlers.FifoChannel(10_000))
        time.sleep(0.3)  # the sim notices the match within its 10 ms poll
        session.put(KEYS.command("arm0", wire.Inject), wire.encode(wire.Inject(
            link="lbr_iiwa_link_4", force=[0.0, 80.0, 0.0], duration=0.2)))
        wait_until(lambda: not sim.alive(), 120, 0.1, what="the sim to end")
        assert sim.proc.returncode == 0, sim.log()[-3000:]
        took(STEPS - 1)
        truth.extend(drain(truth_sub, lambda s: wire.decode(wire.Truth, s.payload.to_bytes())))
    finally:
        if truth_sub is not None:
            truth_sub.undeclare()
        summaries_sub.undeclare()
        sim.stop()
        print(sim.log()[-2000:])

    # every step in one summary, in order, the last one flushed at the end (the first may
    # go out before our link is up; DROP: a starved machine loses some, a CI run 10.6 % of
    # them in a burst when the 1 kHz truth began to share the link)
    assert summaries[0].first_seq < 200 and summaries[-1].seq == STEPS - 1
    assert all(b.first_seq > a.seq for a, b in itertools.pairwise(summaries))
    assert all(m.seq - m.first_seq + 1 == m.count for m in summaries)
    assert sum(m.count for m in summaries) >= 0.8 * (STEPS - summaries[0].first_seq)
    # the 1 kHz truth from when we subscribed to the end (DROP: a loaded machine loses some;
    # a CI run lost 1.2 %), and the sim sent none before we subscribed
    seqs = [t.seq for t in truth]
    assert seqs == sorted(set(seqs)) and 1000 <= seqs[0] < 2000 and seqs[-1] == STEPS - 1
    assert len(seqs) >= 0.9 * (STEPS - seqs[0])
    published = re.search(r"(\d+) steps published \(truth of (\d+)", sim.log())
    assert published is not None and int(published[1]) == STEPS
    assert STEPS - seqs[0] <= int(published[2]) <= STEPS - 1000
    # each summary the truth samples fully cover is the summary of those samples
    at = {t.seq: t for t in truth}
    covered = [m for m in summaries if all(k in at for k in range(m.first_seq, m.seq + 1))]
    assert len(covered) >= 0.5 * (STEPS - seqs[0]) / 25
    with_collision = 0
    for m in covered:
        assert summarize_truth(at[k] for k in range(m.first_seq, m.seq + 1)) == [m]
        with_collision += bool(m.collisions)
    assert with_collision >= 1
    assert sum(bool(m.collisions) for m in summaries) >= 7  # our 0.2 s push, 25 ms buckets
