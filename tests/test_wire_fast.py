"""The orjson fast paths of the wire codec agree with the exact standard-library paths."""

from __future__ import annotations

import json

import numpy as np
import pytest

from detector import WireError, wire

ALL = list(wire.MESSAGES.values())


@pytest.mark.parametrize("cls", ALL, ids=lambda c: c.KIND)
def test_fast_and_exact_encodings_agree(cls) -> None:
    msg = wire.example(cls)
    fast, exact = json.loads(msg.to_json()), json.loads(msg.to_text())
    assert list(fast) == list(exact)  # same keys, same order

    def close(a, b):
        if isinstance(a, dict):
            assert a.keys() == b.keys()
            for k in a:
                close(a[k], b[k])
        elif isinstance(a, list):
            assert len(a) == len(b)
            for x, y in zip(a, b, strict=True):
                close(x, y)
        elif isinstance(a, float):
            assert a == pytest.approx(b, rel=1e-11, abs=1e-300)
        else:
            assert a == b

    close(fast, exact)


def _index(tau_ext: np.ndarray, rule: str | None = None) -> wire.Index:
    thr = wire.Threshold.make(score=5.0, rows=np.ones(7), residual=np.ones(7))
    flags = wire.Flags.make(contact=False, collision=False, rule=rule, cond=3.0, null_dim=1)
    return wire.Index.make(stamp=1.0, seq=2, tau_ext=tau_ext, N=np.zeros(7), s=np.zeros(1),
                           score=1.0, threshold=thr, flags=flags,
                           latency=wire.Latency.make(compute_s=1e-5, e2e_s=1e-4))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_nan_and_inf_never_leave_as_null(bad: float) -> None:
    tau = np.zeros(7)
    tau[3] = bad
    with pytest.raises(WireError, match="cannot encode"):
        _index(tau).to_json()
    with pytest.raises(WireError):
        _index(np.zeros(7), rule=None).__class__.make(
            **{**_index(np.zeros(7)).__dict__, "score": bad}).to_json()


def test_strings_that_contain_null_still_encode() -> None:
    payload = _index(np.arange(7.0), rule="null").to_json()
    assert json.loads(payload)["flags"]["rule"] == "null"
    back = wire.Index.from_json(payload)
    assert back.to_json() == payload
    np.testing.assert_array_equal(back.tau_ext, np.arange(7.0))


def test_fast_decode_rejects_what_the_exact_decoder_rejects() -> None:
    for bad, reason in ((b'{"stamp": NaN}', "nonfinite"), (b"\xff\xfe", "garbage"),
                        (b"{not json", "json")):
        with pytest.raises(WireError) as err:
            wire.State.from_json(bad)
        assert wire.error_reason(err.value) == reason
