"""The dashboard's ring of index samples: what the detector writes is what the traces read."""

from __future__ import annotations

import json

import numpy as np
import pytest

from detector import wire
from server.buffers import RobotFeed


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
    assert count == 20 and rows.shape == (16, 7 + 2 * n + k)
    last = json.loads(payloads[-1])
    cols = dict(zip(feed.layout.columns(), rows[-1], strict=True))
    assert cols["stamp"] == last["stamp"] and cols["score"] == last["score"]
    assert cols["threshold"] == 5.0 and cols["cond"] == 12.5 and cols["null_dim"] == k
    assert (cols["contact"], cols["collision"]) == (1.0, 0.0)
    np.testing.assert_array_equal(rows[-1, 7:7 + n], last["tau_ext"])
    np.testing.assert_array_equal(rows[-1, 7 + n:7 + 2 * n], last["N"])
    np.testing.assert_array_equal(rows[-1, 7 + 2 * n:], last["s"])


def test_malformed_index_is_rejected_without_touching_the_ring() -> None:
    rng = np.random.default_rng(0)
    feed = RobotFeed("r", capacity=8)
    good = wire.decode_obj("index", _index_payload(rng))
    feed.on_index(good)
    for bad in ({**good, "N": good["N"][:-1]}, {**good, "tau_ext": ["x"] * 7}):
        with pytest.raises(ValueError):
            feed.on_index(bad)
    assert feed.index.count == 1
    feed.on_index({**good, "score": None})  # a missing number shows as a gap (NaN)
    assert np.isnan(feed.index.since(1)[0][0, 1])
