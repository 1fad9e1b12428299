"""The orjson fast paths of the wire codec agree with the exact standard-library paths."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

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


# --- the state decoder's fast path accepts exactly what the validating path accepts --------

_NAMES = [f"j{i}" for i in range(7)]
_ODD_VALUES = [0.5, -3, 2**70, 10**400, True, None, "1.5", [1.0], {"a": 1}, 1e308, -0.0]


def _slow(payload: bytes):
    """The generic validating decoder (what the fast path must agree with)."""
    try:
        return wire.State.from_obj(wire.loads(payload, "state"))
    except WireError as exc:
        return wire.error_reason(exc)


def _fast(payload: bytes):
    try:
        return wire.State.from_json(payload)
    except WireError as exc:
        return wire.error_reason(exc)


def _same(a, b) -> None:
    if isinstance(a, str) or isinstance(b, str):
        assert a == b
        return
    assert (a.stamp, a.seq, a.name, a.schema_version) == (b.stamp, b.seq, b.name,
                                                          b.schema_version)
    for f in ("position", "velocity", "effort"):
        x, y = getattr(a, f), getattr(b, f)
        np.testing.assert_array_equal(x, y)
        assert x.dtype == y.dtype == np.float64 and not x.flags.writeable


@given(st.data())
@settings(max_examples=400, deadline=None)
def test_state_fast_path_agrees_with_validation(data) -> None:
    n = data.draw(st.integers(1, 7), label="n")
    obj: dict = {"schema_version": 1, "stamp": data.draw(st.floats(0, 2e9), label="stamp"),
                 "seq": data.draw(st.integers(0, 2**40), label="seq"), "name": _NAMES[:n]}
    for f in ("position", "velocity", "effort"):
        obj[f] = data.draw(st.lists(st.floats(-1e3, 1e3), min_size=n, max_size=n), label=f)
    mutation = data.draw(st.sampled_from(
        ["none", "value", "length", "missing", "field", "version", "names", "extra", "twice"]))
    if mutation == "value":  # an odd value in a vector or a scalar field
        where = data.draw(st.sampled_from(["position", "velocity", "effort", "stamp", "seq"]))
        odd = data.draw(st.sampled_from(_ODD_VALUES))
        if where in ("stamp", "seq"):
            obj[where] = odd
        else:
            obj[where][data.draw(st.integers(0, n - 1))] = odd
    elif mutation == "length":
        obj[data.draw(st.sampled_from(["position", "velocity", "effort"]))].append(0.0)
    elif mutation == "missing":
        del obj[data.draw(st.sampled_from(sorted(obj)))]
    elif mutation == "field":
        obj[data.draw(st.sampled_from(sorted(obj)))] = data.draw(st.sampled_from(_ODD_VALUES))
    elif mutation == "version":
        obj["schema_version"] = data.draw(st.sampled_from([2, 0, 1.0, "1", None]))
    elif mutation == "names":
        obj["name"] = data.draw(st.sampled_from([["a"] * n, [1] * n, "j0", _NAMES[1:n + 1]]))
    elif mutation == "extra":
        obj["comment"] = "producers may add fields"
    payload = json.dumps(obj).encode()
    if mutation == "twice":  # a key given twice: the last one counts, on both paths
        key = data.draw(st.sampled_from(sorted(obj)))
        odd = json.dumps(data.draw(st.sampled_from([*_ODD_VALUES, [0.0] * n])))
        payload = payload.replace(b"{", b'{"%s": %s, ' % (key.encode(), odd.encode()), 1)
    for _ in range(2):  # the second time the joint names are known (the fast path's case)
        _same(_fast(payload), _slow(payload))


def test_state_fast_path_is_taken_for_a_valid_sample(monkeypatch) -> None:
    payload = wire.example(wire.State).to_json()
    wire.State.from_json(payload)  # names now known

    def fail(*args, **kwargs):
        raise AssertionError("the validating path was used")

    monkeypatch.setattr(wire.State, "from_obj", classmethod(fail))
    msg = wire.State.from_json(payload)
    assert msg.position.base is msg.effort.base  # one array for the three vectors


# --- the index writer writes what the Index message encodes -----------------------------


@given(st.data())
@settings(max_examples=200, deadline=None)
def test_index_writer_equals_index_message(data) -> None:
    n = data.draw(st.integers(1, 9), label="n")
    k = data.draw(st.integers(0, 3), label="k")
    finite = st.floats(-1e6, 1e6)
    vec = lambda m: np.array(data.draw(st.lists(finite, min_size=m, max_size=m)))  # noqa: E731
    thr = wire.Threshold.make(score=data.draw(st.one_of(st.none(), st.floats(0, 10))),
                              rows=vec(n), residual=data.draw(st.one_of(st.none(), st.just(
                                  vec(n)))))
    fields = dict(stamp=data.draw(st.floats(0, 2e9)), seq=data.draw(st.integers(0, 2**40)),
                  tau_ext=vec(n), N=vec(n), s=vec(k), score=data.draw(finite))
    flags = dict(contact=data.draw(st.booleans()), collision=data.draw(st.booleans()),
                 rule=data.draw(st.sampled_from([None, "score", "rows", "null"])),
                 cond=data.draw(st.one_of(st.none(), st.floats(1, 1e12))),
                 null_dim=k)
    latency = dict(compute_s=data.draw(st.floats(0, 1)), e2e_s=data.draw(finite))
    fast = wire.IndexWriter(thr).encode(*fields.values(), *flags.values(), *latency.values())
    exact = wire.Index.make(**fields, threshold=thr, flags=wire.Flags.make(**flags),
                            latency=wire.Latency.make(**latency)).to_json()
    assert json.loads(fast) == json.loads(exact)
    assert wire.Index.from_json(fast).to_json() == exact


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_index_writer_rejects_nan(bad: float) -> None:
    writer = wire.IndexWriter(wire.Threshold.make(score=5.0, rows=None, residual=None))
    tau = np.zeros(7)
    tau[2] = bad
    with pytest.raises(WireError, match="cannot encode"):
        writer.encode(1.0, 1, tau, np.zeros(7), np.zeros(1), 0.0, False, False, None, None,
                      1, 0.0, 0.0)
