"""Sequential rules (CUSUM, matched-window GLR, combined) and the noise-model calibration.

Each statistic is checked against a straightforward NumPy reference (whitening included),
the batched `replay_stats` against `replay`, the false-alarm calibration on synthetic AR(1)
noise over long runs, and the 0 % paper scenario with the combined rule."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from test_detector import _moving  # the same smooth inverse-dynamics trajectory

from detector import (
    Detector,
    DetectorConfig,
    RobotModel,
    calibrate,
    fit_noise_model,
    replay,
    replay_stats,
)
from detector._kernels import sequential_restart, sequential_update
from detector.decision import CUSUM_CAP
from detector.nullspace import null_basis, task_rows

pytestmark = pytest.mark.parallel  # offline: scripts/test.sh runs it on every core


@pytest.fixture(scope="module")
def iiwa() -> RobotModel:
    return RobotModel.preset("iiwa")


def _ref_statistics(z: np.ndarray, drift: float, cap: float, wins: np.ndarray):
    """(cusum (T,), glr (T,)): two-sided CUSUM per column of z (T, k), max over columns and
    sides, and max over windows / columns of |sum of the last min(w, t + 1) z| / √m."""
    T, k = z.shape
    sp, sm = np.zeros(k), np.zeros(k)
    cu, glr = np.zeros(T), np.zeros(T)
    for t in range(T):
        sp = np.minimum(cap, np.maximum(0.0, sp + z[t] - drift))
        sm = np.minimum(cap, np.maximum(0.0, sm - z[t] - drift))
        cu[t] = max(sp.max(), sm.max())
        glr[t] = max(np.abs(z[t - m + 1:t + 1].sum(axis=0)).max() / np.sqrt(m)
                     for m in np.minimum(wins, t + 1))
    return cu, glr


@pytest.mark.parametrize("k", [1, 3])
def test_statistics_match_numpy_on_random_sequences(k: int) -> None:
    rng = np.random.default_rng(k)
    wins = np.array([1, 5, 20, 64])
    for trial in range(3):
        z = rng.normal(0.3 * trial, 1.0, (700, k))  # a mean shift makes the sums grow
        drift, cap = 0.25 * (trial + 1), 8.0 + 20 * trial
        ring = int(wins.max()) + 2
        seq, ctr = np.zeros((2 + ring, k)), np.zeros(2, np.int64)
        sequential_restart(seq, ctr)
        got = np.array([sequential_update(z[t], k, seq, ctr, wins, drift, cap)
                        for t in range(len(z))])
        cu, glr = _ref_statistics(z, drift, cap, wins)
        np.testing.assert_allclose(got[:, 0], cu, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(got[:, 1], glr, rtol=1e-9, atol=1e-9)


def _ref_whitened(model: RobotModel, q: np.ndarray, r: np.ndarray, cfg: DetectorConfig):
    """z (T, k): the innovation r − a r_prev on the (continuously oriented) null-space basis,
    whitened with the Cholesky factor of its covariance, as the decision module describes."""
    rows = list(task_rows(cfg.task_dims))
    a = np.broadcast_to(np.asarray(cfg.ar_coef, float), (model.n,))
    sw2 = np.asarray(cfg.innovation_std, float) ** 2
    out, prev = [], None
    for k in range(len(q)):
        B = null_basis(model.frame_jacobian(q[k])[rows], cfg.rcond)[0]
        if prev is not None:
            U, _, Vt = np.linalg.svd(B.T @ prev)
            B = B @ (U @ Vt)
        prev = B
        w = np.zeros(model.n) if k == 0 else r[k] - a * r[k - 1]
        L = np.linalg.cholesky(B.T @ np.diag(sw2) @ B)
        out.append(np.linalg.solve(L, B.T @ w))
    return np.array(out)


@pytest.mark.parametrize("task_dims", [None, "force"])
def test_detector_sequential_ratios_match_numpy(iiwa: RobotModel, task_dims) -> None:
    """On a moving arm, the Detector's cusum and glr ratios (1-D and 4-D null space) equal
    the NumPy reference run on its own residual; combined is the max with the score."""
    t, q, dq, tau = _moving(iiwa, 900, seed=1, noise=0.3)
    sigma = np.array([0.4, 0.4, 0.3, 0.3, 0.2, 0.1, 0.1])
    cfg = DetectorConfig(rule="combined", task_dims=task_dims, noise_std=tuple(sigma),
                         ar_coef=0.2, innovation_std=tuple(0.9 * sigma), cusum_threshold=3.0,
                         cusum_drift=0.2, glr_threshold=2.0, glr_windows_s=(0.001, 0.01, 0.05))
    rep = replay(iiwa, t, q, dq, tau, cfg)
    z = _ref_whitened(iiwa, q, rep.tau_ext, cfg)
    cu, glr = _ref_statistics(z, cfg.cusum_drift, CUSUM_CAP * cfg.cusum_threshold,
                              cfg.window_samples())
    assert cu.max() > CUSUM_CAP * cfg.cusum_threshold - 1e-9  # the cap was reached
    np.testing.assert_allclose(rep.ratio_of("cusum") * cfg.cusum_threshold, cu, atol=1e-7)
    np.testing.assert_allclose(rep.ratio_of("glr") * cfg.glr_threshold, glr, atol=1e-7)
    np.testing.assert_array_equal(rep.ratio_of("combined"),
                                  np.maximum(rep.ratio_of("score"), rep.ratio_of("cusum")))
    np.testing.assert_allclose(rep.sequential, rep.ratio_of("cusum") * cfg.cusum_threshold)
    assert rep.config.sequential_threshold == cfg.cusum_threshold
    # the batched kernel gives the same ratio traces, for one and for several noise draws
    stats = replay_stats(iiwa, t, q, dq, np.stack([tau, tau]), cfg)
    np.testing.assert_array_equal(stats[0], rep.ratios)
    np.testing.assert_array_equal(stats[1], rep.ratios)


def test_result_fields_and_restart_after_clear(iiwa: RobotModel) -> None:
    q = iiwa.random_configuration(np.random.default_rng(5), margin=0.2)
    g = iiwa.gravity(q)
    cfg = DetectorConfig(rule="cusum", noise_std=0.05, cusum_threshold=5.0)
    det = Detector(iiwa, cfg)
    push = 0.05 * null_basis(iiwa.frame_jacobian(q))[0][:, 0]  # 1 σ along the null space
    res = [det.step(k * 1e-3, q, np.zeros(7), g - (push if k > 10 else 0)) for k in range(60)]
    assert res[-1].collision and res[-1].rule == "cusum" and res[-1].fired == "cusum"
    assert res[-1].sequential == pytest.approx(CUSUM_CAP * 5.0)  # capped
    assert [e.rule for e in res[-1].events] in ([], ["cusum"])
    det.clear_latch()
    after = det.step(0.06, q, np.zeros(7), g - push)
    assert after.sequential < 5.0 and not after.collision  # restarted, accumulates again
    score = Detector(iiwa, dataclasses.replace(cfg, rule="score"))
    assert np.isnan(score.step(0.0, q, np.zeros(7), g).sequential)
    assert np.isnan(dataclasses.replace(cfg, rule="rows").sequential_threshold)
    glr = dataclasses.replace(cfg, rule="combined", sequential_rule="glr")
    assert glr.sequential_threshold == glr.glr_threshold


def test_noise_model_of_white_torque_noise(iiwa: RobotModel) -> None:
    """White torque noise through the observer: r's noise is AR(1) with a = 1 − K dt; σ of r
    is σ_τ · K dt / √(1 − a²); joint 4 of the iiwa is reported as unobservable and gets a
    bounded σ (never a huge number)."""
    sigma_tau = np.array([2.0, 2.0, 1.2, 1.2, 1.2, 0.4, 0.4])
    t, q, dq, tau = _moving(iiwa, 6000, seed=2, noise=0.0)
    tau = tau + np.random.default_rng(3).normal(0, 1, tau.shape) * sigma_tau
    cfg = DetectorConfig()
    rep = replay(iiwa, t, q, dq, tau, cfg)
    nm = fit_noise_model(iiwa, q[50:], rep.tau_ext[50:], cfg, stride=2)
    a = 1 - 800 * 1e-3
    assert nm.ar_coef == pytest.approx(a, abs=0.02)
    assert nm.unobservable_joints() == [3]
    assert np.all(np.isfinite(nm.sigma)) and nm.sigma.max() < 3 * sigma_tau.max()
    # what the score and the whitening use is nᵀ Σ n: predicted within 10 %
    s = rep.s[50:, 0]
    B = np.array([null_basis(iiwa.frame_jacobian(x))[0][:, 0] for x in q[50::50]])
    var_s = np.mean((B**2) @ nm.sigma**2)
    assert np.sqrt(var_s) == pytest.approx(np.std(s), rel=0.1)
    var_w = np.mean((B**2) @ nm.innovation_std**2)
    assert var_w == pytest.approx(var_s * (1 - nm.ar_coef**2), rel=0.1)


@pytest.mark.timeout(1200)
def test_false_alarm_calibration_on_synthetic_ar1_noise(iiwa: RobotModel) -> None:
    """A calibration for X false alarms per hour, checked over 5 minutes of held-out noise
    (white Gaussian torque noise at a fixed pose: r's noise is exactly AR(1)). Stated
    tolerance: the sequential rules' rate is within [0.5 X, 1.6 X] (X = 720/h: 60 expected alarms, Poisson
    ±13 %, plus the Monte Carlo's own ±10 %: about 3 σ either way). A high rate keeps the
    test short; the method does not depend on it (the Monte Carlo runs ≥ 15 alarms' worth)."""
    from evaluation.metrics import alarm_trace

    q = iiwa.random_configuration(np.random.default_rng(7), margin=0.2)
    sig = np.array([2.0, 2.0, 1.2, 1.2, 1.2, 0.4, 0.4])
    rng = np.random.default_rng(11)

    def run(T):
        t = np.arange(T) * 1e-3
        qq, dq = np.tile(q, (T, 1)), np.zeros((T, 7))
        return t, qq, dq, iiwa.gravity(q) + rng.normal(0, 1, (T, 7)) * sig

    per_hour = 720.0
    held = run(300_000)
    hours = 300.0 / 3600.0
    rates = {}
    for rule in ("cusum", "combined"):
        base = DetectorConfig(rule=rule, auto_reset_s=0.1)
        cfg = calibrate(iiwa, *run(8_000), config=base, false_alarms_per_hour=per_hour)
        ratios = replay_stats(iiwa, *held, cfg)
        names = ("score", "cusum", "glr") if rule == "cusum" else ("combined",)
        for name in names:
            from detector import BASE_RULES

            r = ratios[:, BASE_RULES.index(name)]
            r[:50] = 0.0  # the observer's start
            rates[name] = len(alarm_trace(held[0], r)[0]) / hours
    # the sequential statistics reach the rate; the per-sample score cannot at this rate (an
    # alarm holds until |u| stays below 0.8 × threshold for 0.1 s): never more than asked
    assert all(0.5 * per_hour <= rates[x] <= 1.6 * per_hour for x in ("cusum", "glr")), rates
    assert all(rates[x] <= 1.6 * per_hour for x in ("score", "combined")), rates


def test_paper_scenario_at_0_percent_combined_3_of_3_within_2_ms(iiwa: RobotModel) -> None:
    """The Detector's own collision alarm (combined rule, calibrated as `evaluation` does,
    released after 0.1 s) catches the three collisions within 2 ms, no false alarm."""
    import sim
    from evaluation.metrics import GRACE_S

    sc = sim.load_scenario("paper")
    rec = sim.run_scenario(sc, seed=0)
    cal = sim.run_scenario(sc.with_changes(collisions=[]), seed=1000)
    cfg = calibrate(iiwa, cal.t, cal.q, cal.dq, cal.tau_m,
                    config=DetectorConfig(rule="combined", auto_reset_s=0.1), margin=1.25)
    rep = replay(iiwa, rec.t, rec.q, rec.dq, rec.tau_m, cfg)
    starts = [e.stamp for e in rep.events if e.level == "collision" and e.edge == "start"]
    iv = rec.collision_intervals()
    assert len(starts) == len(iv) == 3
    for (a, b), s in zip(iv, starts, strict=True):
        assert a <= s <= a + 0.002 + 1e-9 and s <= b + GRACE_S


def test_a_deterministic_residual_widens_the_innovation_scale(iiwa: RobotModel) -> None:
    """A slow torque error without noise (a model error: what is left at 0 % sensor error)
    makes the whitened coordinates biased, and an unwidened CUSUM would integrate it without
    bound. `adequate_scale` widens the innovation scale until the recording's CUSUM stays
    within ADEQUACY × white noise's; on white torque noise it leaves the scale alone."""
    from detector.calibration import ADEQUACY, adequate_scale, white_maxima

    t, q, dq, tau = _moving(iiwa, 1500, seed=5)
    rng = np.random.default_rng(3)
    keep = t >= 0.05
    base = DetectorConfig(rule="combined")
    for kind in ("white", "slow"):
        if kind == "white":
            tau_m = tau + rng.normal(0.0, 0.3, tau.shape)
        else:
            tau_m = tau + 0.5 * np.sin(2 * np.pi * t / 0.5)[:, None] * np.linspace(1, 2, 7)
        rep = replay(iiwa, t, q, dq, tau_m, base)
        noise = fit_noise_model(iiwa, q[50:], rep.tau_ext[50:], base)
        cfg = dataclasses.replace(base, noise_std=tuple(noise.sigma), ar_coef=noise.ar_coef,
                                  innovation_std=tuple(noise.innovation_std))
        c = adequate_scale(iiwa, t, q, dq, tau_m, cfg, keep, 1)
        if kind == "white":
            assert c == 1.0
            continue
        assert c > 2.0
        widened = dataclasses.replace(cfg, innovation_std=tuple(np.asarray(
            noise.innovation_std) * c), cusum_threshold=1e300)
        cu = replay(iiwa, t, q, dq, tau_m, widened).ratio_of("cusum")[keep] * 1e300
        unwidened = replay(iiwa, t, q, dq, tau_m, dataclasses.replace(
            cfg, cusum_threshold=1e300)).ratio_of("cusum")[keep] * 1e300
        assert cu.max() < unwidened.max() / 2
        white = white_maxima(cfg, int(keep.sum()), 1)[0]
        assert cu.max() <= ADEQUACY * white
        # and calibrate applies it: its CUSUM threshold is the widened statistic's max ×
        # margin, never below white noise's median maximum over as long a recording
        cal = calibrate(iiwa, t, q, dq, tau_m, config=base, margin=1.25)
        assert cal.cusum_threshold == pytest.approx(max(1.25 * cu.max(), white), rel=1e-6)


def test_transients_are_found_in_a_calibration_span_and_noise_makes_none(rng) -> None:
    """`detector.calibration.transients`: white and strongly correlated (AR(1)) noise of any
    scale, over a minute at 1 kHz, make no transient; a 0.1-s bump of 10 σ does, at its
    place, and one outside the span does not count; two bumps covering a quarter of a span
    are both found."""
    from detector.calibration import transients

    t = np.arange(60_000) * 1e-3
    for scale in (1e-3, 1.0, 40.0):
        white = np.abs(rng.normal(0.0, scale, t.size))
        ar = np.empty(t.size)
        ar[0] = 0.0
        w = rng.normal(0.0, scale, t.size)
        for k in range(1, t.size):
            ar[k] = 0.95 * ar[k - 1] + w[k]
        for x in (white, ar):
            assert transients(t, x, (0.0, 60.0)) == [], scale
        x = white.copy()
        x[(t >= 30.0) & (t < 30.1)] += 10.0 * scale
        found = transients(t, x, (0.0, 60.0))
        assert len(found) == 1 and 29.99 < found[0].start < 30.01 < 30.08 < found[0].end < 30.11
        assert found[0].peak > 4.0
        assert transients(t, x, (31.0, 60.0)) == []
        # collisions covering a quarter of a 3-s span (a span's 90th percentile would be
        # theirs, and hide them): each is still named
        y = white[:3000].copy()
        for a in (0.5, 2.0):
            y[(t[:3000] >= a) & (t[:3000] < a + 0.4)] += 10.0 * scale
        found = transients(t[:3000], y, (0.0, 3.0))
        assert [round(f.start, 1) for f in found] == [0.5, 2.0], found
    assert transients(t[:2], t[:2], (0.0, 1.0)) == []  # too short to judge
    assert transients(t, np.zeros(t.size), (0.0, 60.0)) == []  # all zero: nothing stands out
