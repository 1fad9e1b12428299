"""The sweep's matched-filter reference (`evaluation.oracle`) against NumPy references."""

from __future__ import annotations

import math

import numpy as np
import pytest

from evaluation import metrics
from evaluation.oracle import Oracle, innovations, matched, whitener

pytestmark = pytest.mark.parallel  # offline: scripts/test.sh runs it on every core


def test_matched_filter_is_the_causal_windowed_sum(rng) -> None:
    z, h = rng.standard_normal((300, 2)), rng.standard_normal((40, 2))
    ref = np.zeros(300)
    for k in range(300):
        acc = 0.0
        for j in range(40):
            i = k - 40 + 1 + j
            if i >= 0:
                acc += z[i] @ h[j]
        ref[k] = abs(acc) / np.linalg.norm(h)
    assert np.allclose(matched(z, h), ref, atol=1e-12)


def _ar1(rng, T: int, a: float, mix: np.ndarray) -> np.ndarray:
    """(T, k) s[k] = a s[k−1] + A e[k], e white unit noise: an observer's residual."""
    e = rng.standard_normal((T, mix.shape[0])) @ mix.T
    s = np.zeros_like(e)
    for k in range(1, T):
        s[k] = a * s[k - 1] + e[k]
    return s


def test_whitened_innovations_of_ar1_noise_are_white_with_unit_covariance(rng) -> None:
    mix = np.array([[2.0, 0.0], [0.7, 0.3]])
    s = _ar1(rng, 200_000, 0.2, mix)
    z = innovations(s, 0.2) @ whitener(innovations(s, 0.2)).T
    assert np.allclose(np.cov(z[1:], rowvar=False), np.eye(2), atol=0.02)
    lag1 = [np.corrcoef(z[1:-1, a], z[2:, a])[0, 1] for a in range(2)]
    assert max(abs(x) for x in lag1) < 0.01


def test_oracle_deflection_threshold_and_detection_on_synthetic_collisions(rng) -> None:
    dt, a, T = 1e-3, 0.2, 12_000
    t = np.arange(T) * dt
    mix = np.array([[1.5]])
    # a collision adds a bump to the innovation; s is its AR(1) response
    shape = np.zeros(T)
    iv = [(4.0, 4.2), (8.0, 8.2)]
    amp = (1.0, 0.05)  # a strong and a hopeless one, in units of the innovation's σ = 1.5
    for (t0, t1), m in zip(iv, amp, strict=True):
        on = (t >= t0) & (t <= t1)
        shape[on] = m * 1.5 * np.sin(np.pi * (t[on] - t0) / (t1 - t0))
    s0 = np.zeros((T, 1))
    for k in range(1, T):
        s0[k] = a * s0[k - 1] + shape[k]
    s_cal = _ar1(rng, T, a, mix)
    oracle = Oracle(t, s0, iv, t, s_cal, a, margin=1.25)
    sigma = np.std(innovations(s_cal, a)[50:])
    for (t0, t1), d, m in zip(iv, oracle.deflection, amp, strict=True):
        on = (t >= t0) & (t <= t1)
        assert math.isclose(d, np.linalg.norm(shape[on]) / sigma, rel_tol=0.02)
        assert math.isclose(d, m * math.sqrt(np.count_nonzero(on) / 2), rel_tol=0.02)
    keep = t >= metrics.SKIP_S
    zc = oracle.whiten(s_cal)
    for h, u in zip(oracle.templates, oracle.threshold, strict=True):
        assert math.isclose(u, max(matched(zc, h)[keep].max() * 1.25, 1.0))
    bound = oracle.gaussian_bound()
    assert bound[0] > 0.999 and bound[1] < 0.01
    hits = np.zeros(2)
    for _ in range(10):
        o = metrics.outcome(t, oracle.ratio(s0 + _ar1(rng, T, a, mix)), iv)
        hits += o.detected
    assert hits[0] == 10 and hits[1] <= 2


def test_the_sweep_scores_the_reference_beside_the_rules(tmp_path) -> None:
    """One level of the sweep on the paper scenario cropped after C3: the reference row is
    scored like a rule, with its deflections, thresholds and Gaussian bound."""
    import sim
    from evaluation.sweep import SWEEP_RULES, run_level, simulate

    recs = simulate(tmp_path, sim.load_scenario("paper").with_changes(duration_s=9.0))
    # (a high rate for the rate-calibrated row keeps its Monte Carlo short)
    out = run_level(1.0, str(recs), seeds=2, heldout_min=0.1, fa_per_hour=1000.0)
    assert set(out["rules"]) == set(SWEEP_RULES)
    ref, o = out["rules"]["oracle"], out["oracle"]
    assert ref["p_detect"] == [1.0, 1.0, 1.0]  # d ≈ 8 / 42 / 8 against u ≈ 4.5 at 1 %
    assert ref["false_alarms_scored"] == 0
    assert all(u >= 1.0 for u in o["threshold"]) and len(o["deflection"]) == 3
    assert o["deflection"][1] > 3 * max(o["deflection"][0], o["deflection"][2])  # C2: strong
    assert all(d > u for d, u in zip(o["deflection"], o["threshold"], strict=True))
    assert all(0.99 < b <= 1.0 for b in o["gaussian_bound"])
