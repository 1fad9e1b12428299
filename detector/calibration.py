"""Calibration from a collision-free recording, the same way for every rule.

1. Replay the recording with the given configuration.
2. Fit the noise model of the τ_ext estimate r from the null-space part of the recording
   alone (the task wrench never reaches it), `fit_noise_model`:
   - per-joint σ: E[N Nᵀ] = P diag(σ²) P, so each row gives E[N_i²] = Σ_j P_ij² σ_j², a
     non-negative least-squares problem over all samples. Along one trajectory the null
     space moves little, so these equations only pin down some combinations of the σ_j²:
     the fit is regularized towards the single pooled variance that explains all rows, and
     a joint that the null space never moves (n_4 ≡ 0 on an S-R-S arm like the iiwa) is
     reported as unobservable and given that pooled value (never a huge number);
   - time correlation: the observer turns white sensor noise into an AR(1) residual
     (r[k] = a r[k−1] + w[k], a = 1 − K·dt for white noise). One coefficient a, shared by
     the null-space coordinates, is the least-squares fit of s[k] = Bₖᵀ r[k] on
     a·Bₖᵀ r[k−1]; one coefficient for all joints, because with different a_i the task
     torque itself would leak into the innovation r − a ∘ r_prev. The innovations' σ_w per
     joint are fitted like σ, from P (r[k] − a r[k−1]);
   - adequacy: the sequential rules assume the whitened coordinates are zero-mean white
     noise. A deterministic residual (model error, the observer's lag on the task wrench:
     what is left at 0 % sensor error) violates that and a CUSUM integrates it without
     bound: its threshold becomes huge and, once a collision has pushed it to its cap, it
     never comes down (later collisions are masked). So the innovation scale is widened,
     by the smallest factor, until the CUSUM of the recording stays within `ADEQUACY` times
     the median maximum that white noise of the same length gives (`adequate_scale`); on
     a noise-dominated recording the factor is 1.
3. Thresholds, two ways:
   - `false_alarms_per_hour=None` (default): each rule's threshold is the
     (1 − false_alarm_rate) quantile of its statistic on the recording (per row for the
     row rules; the maximum by default) times `margin` (whitened ones at least 1, the
     sequential ones at least the median maximum that white noise of the fitted scale
     reaches on a recording as long, `white_maxima`: with no sensor noise the σ floor, not
     the data, sets their scale);
   - `false_alarms_per_hour=X`: the thresholds of the whitened rules (score, cusum, glr,
     combined) are chosen so that the fitted noise model raises X collision alarms per hour
     (debounce and release as configured, the hold taken as `auto_reset_s` or 0.1 s), by
     Monte Carlo on the statistics of white Gaussian innovations (`null_alarm_peaks`,
     counted block by block of the hold; a rate that the hold makes unreachable, as for the
     per-sample score at hundreds per hour, gives the threshold with the most alarms); hours of synthetic noise stand in for the
     hours of recording that a rate of one per hour would need. The rows / residual rules
     keep the quantile × margin rule (they have no whitened noise model). Check the rate
     on held-out collision-free data (`evaluation` does).
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import numpy as np
from numba import njit

from ._kernels import sequential_update
from .decision import DetectorConfig, kernel_params
from .errors import InputError
from .model import RobotModel
from .nullspace import null_basis, task_rows
from .replay import TrajectoryTerms, replay, replay_stats

SIGMA_FLOOR = 1e-3  # [Nm]: below what a torque sensor or a model can promise
UNIT_FLOOR = 1.0  # whitened thresholds (score, cusum, glr) below 1 σ mean nothing
UNOBSERVABLE = 1e-6  # a joint whose mean P_ii stays below this is never seen by N
RIDGE = 1e-3  # weight of the pull towards the pooled variance, relative to the data's
HOLD_S = 0.1  # episodes of one false alarm are separated by this long below release
MC_EVENTS = 15  # synthetic false alarms the Monte Carlo aims for (Poisson ±26 %)
MC_HOURS = (0.02, 6.0)  # bounds of the synthetic noise's length [h]
UNCAPPED = 1e300  # a CUSUM threshold that never caps the sums (while calibrating)
ADEQUACY = 2.0  # the recording's CUSUM max may reach this multiple of white noise's median
ADEQUACY_DRAWS = 15  # white-noise runs for that median (fewer for long recordings)


class NoiseModel(NamedTuple):
    """The fitted noise of r: sigma, innovation_std (n,) [Nm]; ar_coef a (one, for every
    null-space coordinate); observable (n,) bool: joints the null space moves."""

    sigma: np.ndarray
    ar_coef: float
    innovation_std: np.ndarray
    observable: np.ndarray

    def unobservable_joints(self) -> list[int]:
        """0-based indices of the joints whose noise the null space cannot see."""
        return np.flatnonzero(~self.observable).tolist()


def _bases(model: RobotModel, q: np.ndarray, config: DetectorConfig, ks: np.ndarray
           ) -> list[np.ndarray]:
    rows = list(task_rows(config.task_dims))
    return [null_basis(model.frame_jacobian(q[k])[rows], config.rcond)[0] for k in ks]


def _joint_weights(bases: list[np.ndarray]) -> np.ndarray:
    """Mean P_jj per joint over the bases: how much the null space moves joint j."""
    return np.array([np.mean([(B[j] ** 2).sum() for B in bases])
                     for j in range(bases[0].shape[0])])


def unobservable_joints(model: RobotModel, q: np.ndarray, config: DetectorConfig,
                        samples: int = 400) -> list[int]:
    """0-based indices of the joints that the null space never moves along q (T, n) (mean
    P_jj ≤ UNOBSERVABLE): their noise cannot be fitted from N, and `calibrate` gives them the
    pooled σ. Reports and configs name them instead of showing a fitted number."""
    q = np.asarray(q, dtype=float)
    ks = np.arange(0, len(q), max(1, len(q) // samples))
    return np.flatnonzero(_joint_weights(_bases(model, q, config, ks)) <= UNOBSERVABLE).tolist()


def _fit_variances(bases: list[np.ndarray], N: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(σ (n,), observable (n,)) with E[N_i²] = Σ_j P_ij² σ_j², N (S, n) at the bases' samples,
    ridge-regularized towards the pooled variance (see the module docstring)."""
    A = np.vstack([(B @ B.T) ** 2 for B in bases])
    y = (N**2).ravel()
    n = A.shape[1]
    seen = _joint_weights(bases) > UNOBSERVABLE
    row = A[:, seen].sum(axis=1)
    pooled = float(max(row @ y, 0.0) / max(row @ row, 1e-300))
    lam = math.sqrt(RIDGE * np.trace(A.T @ A) / n)
    Aa = np.vstack([A[:, seen], lam * np.eye(int(seen.sum()))])
    ya = np.concatenate([y, np.full(int(seen.sum()), lam * pooled)])
    from scipy.optimize import nnls  # here: SciPy's import costs every service ~1 s

    var = np.full(n, pooled)
    var[seen], _ = nnls(Aa, ya)
    return np.maximum(np.sqrt(var), SIGMA_FLOOR), seen


def fit_noise_model(model: RobotModel, q: np.ndarray, r: np.ndarray, config: DetectorConfig,
                    stride: int = 1) -> NoiseModel:
    """The noise model (module docstring) of r (T, n) [Nm] along q (T, n), from the samples
    1, 1 + stride, … (each with its predecessor)."""
    ks = np.arange(1, len(q), max(1, stride))
    if ks.size < 5:
        raise InputError("calibration recording is too short")
    bases = _bases(model, q, config, ks)
    s = np.concatenate([B.T @ r[k] for B, k in zip(bases, ks, strict=True)])
    x = np.concatenate([B.T @ r[k - 1] for B, k in zip(bases, ks, strict=True)])
    a = float(np.clip(s @ x / max(x @ x, 1e-300), -0.99, 0.99))
    N = np.array([B @ (B.T @ r[k]) for B, k in zip(bases, ks, strict=True)])
    Nw = np.array([B @ (B.T @ (r[k] - a * r[k - 1])) for B, k in zip(bases, ks, strict=True)])
    sigma, seen = _fit_variances(bases, N)
    sigw, _ = _fit_variances(bases, Nw)
    return NoiseModel(sigma, a, sigw, seen)


def fit_noise_std(model: RobotModel, q: np.ndarray, N: np.ndarray,
                  config: DetectorConfig, stride: int = 1) -> np.ndarray:
    """Per-joint σ [Nm] with E[N_i²] = Σ_j P_ij² σ_j² over the samples of q (T, n), N (T, n)."""
    ks = np.arange(0, len(q), max(1, stride))
    return _fit_variances(_bases(model, q, config, ks), np.asarray(N)[ks])[0]


@njit(cache=True)
def null_alarm_peaks(seed, T, k, a, drift, wins, ring, debounce, block, weights
                     ):  # pragma: no cover - compiled
    """Block maxima (8, T // block) of the statistics that T samples of white unit-variance
    Gaussian innovations z (k per sample) produce: rows 0-3 debounced (the minimum of the
    last `debounce` samples), rows 4-7 as they are, each for score, cusum, glr and
    max_j weights_j · stat_j (the combined rule's ratio). The score comes from the AR(1)
    coordinates u ← a u + √(1 − a²) z (|u| for k = 1, ‖u‖ otherwise), the sequential
    statistics from z itself, uncapped."""
    np.random.seed(seed)  # noqa: NPY002 - Numba has only the legacy generator
    seq = np.zeros((2 + ring, max(k, 1)))
    ctr = np.zeros(2, np.int64)
    u = np.zeros(k)
    z = np.zeros(k)
    c = np.sqrt(1.0 - a * a)
    hist = np.full((4, debounce), np.inf)
    nb = T // block
    peaks = np.full((8, nb), -np.inf)
    v = np.empty(4)
    for t in range(nb * block):
        sc = 0.0
        for i in range(k):
            z[i] = np.random.standard_normal()  # noqa: NPY002
            u[i] = a * u[i] + c * z[i] if t > 0 else z[i]
            sc += u[i] * u[i]
        cu, glr = sequential_update(z, k, seq, ctr, wins, drift, np.inf)
        v[0], v[1], v[2] = np.sqrt(sc), cu, glr
        v[3] = max(weights[0] * v[0], weights[1] * v[1], weights[2] * v[2])
        b = t // block
        for j in range(4):
            hist[j, t % debounce] = v[j]
            d = hist[j].min()
            if d > peaks[j, b]:
                peaks[j, b] = d
            if v[j] > peaks[4 + j, b]:
                peaks[4 + j, b] = v[j]
    return peaks


@njit(cache=True)
def _episodes(deb, raw, c, release):  # pragma: no cover - compiled
    """Collision alarms at threshold c, block by block: one starts in a block whose debounced
    peak exceeds c; it is released after a whole block stays below release · c (the hold)."""
    n, latched = 0, False
    for b in range(deb.shape[0]):
        if latched:
            if raw[b] < release * c:
                latched = False
        elif deb[b] > c:
            latched = True
            n += 1
    return n


def _threshold_for_rate(deb: np.ndarray, raw: np.ndarray, hours: float, per_hour: float,
                        release: float) -> float:
    """The smallest threshold c above which the alarm count `_episodes` per hour stays at or
    below `per_hour`. The count is not monotone (a threshold that low keeps the alarm
    latched and counts few), so the search comes down from the top: a geometric scan finds
    the first c with too many alarms, bisection refines it."""
    finite = deb[np.isfinite(deb)]
    top = float(finite.max()) * 1.001 + 1e-9
    grid = np.geomspace(top, max(float(np.median(finite)) * 0.5, 1e-6), 200)
    hi = lo = top
    counts = []
    for c in grid:
        counts.append(_episodes(deb, raw, c, release))
        if counts[-1] / hours > per_hour:
            lo = c
            break
        hi = c
    else:  # the latch's hold keeps the rate below per_hour: take the c with the most alarms
        return float(grid[int(np.argmax(counts))])
    for _ in range(40):
        mid = math.sqrt(lo * hi)
        if _episodes(deb, raw, mid, release) / hours > per_hour:
            lo = mid
        else:
            hi = mid
    return hi


def rate_thresholds(config: DetectorConfig, k: int, ar_coef: float, per_hour: float,
                    seed: int = 0) -> dict[str, float]:
    """Thresholds of score, cusum, glr and the combined rule's scale for `per_hour` false
    collision alarms under white innovations (see the module docstring)."""
    hours = float(np.clip(MC_EVENTS / per_hour, *MC_HOURS))
    T = int(hours * 3600.0 / config.dt)
    wins = config.window_samples()
    ring = int(wins.max()) + 2
    hold = max(config.auto_reset_s or 0.0, HOLD_S)
    block = max(1, round(hold / config.dt))
    args = (T, k, ar_coef, config.cusum_drift, wins, ring, config.debounce, block)
    hours = (T // block) * block * config.dt / 3600.0
    out = {}
    peaks = null_alarm_peaks(seed, *args, np.zeros(3))
    rel = config.release_ratio
    for j, name in enumerate(("score", "cusum", "glr")):
        out[name] = _threshold_for_rate(peaks[j], peaks[4 + j], hours, per_hour, rel)
    w = np.zeros(3)
    w[0] = 1.0 / out["score"]
    w[1 + ("cusum", "glr").index(config.sequential_rule)] = 1.0 / out[config.sequential_rule]
    peaks = null_alarm_peaks(seed + 1, *args, w)
    out["combined_scale"] = _threshold_for_rate(peaks[3], peaks[7], hours, per_hour, rel)
    return out


def white_maxima(config: DetectorConfig, T: int, k: int) -> tuple[float, float]:
    """(CUSUM, GLR): the median over `ADEQUACY_DRAWS` runs of T samples of white
    unit-variance innovations (k coordinates) of each statistic's maximum: what the noise
    model alone reaches on a recording of that length."""
    wins = config.window_samples()
    draws = int(np.clip(5_000_000 // max(T, 1), 3, ADEQUACY_DRAWS))
    peaks = null_alarm_peaks(7, T * draws, max(k, 1), 0.0, config.cusum_drift, wins,
                             int(wins.max()) + 2, 1, T, np.zeros(3))
    return float(np.median(peaks[5])), float(np.median(peaks[6]))


def adequate_scale(model: RobotModel, t: np.ndarray, q: np.ndarray, dq: np.ndarray,
                   tau_m: np.ndarray, config: DetectorConfig, keep: np.ndarray, k: int
                   ) -> float:
    """The smallest factor c ≥ 1 on `config.innovation_std` for which the uncapped CUSUM of
    the recording (samples `keep`) stays within `ADEQUACY` × the median maximum of the same
    CUSUM on white noise of that length, k coordinates (module docstring)."""
    cfg = dataclasses.replace(config, cusum_threshold=UNCAPPED)
    limit = ADEQUACY * white_maxima(cfg, int(np.count_nonzero(keep)), k)[0]
    terms = TrajectoryTerms(model, q, dq, cfg.task_dims)
    sig_w = np.asarray(kernel_params(cfg, np.ones(model.n))[5]) ** 0.5

    def peak(c: float) -> float:
        scaled = dataclasses.replace(cfg, innovation_std=tuple(sig_w * c))
        r = replay_stats(model, t, q, dq, tau_m, scaled, terms)[keep, 3]
        return float(np.nanmax(r)) * UNCAPPED

    if peak(1.0) <= limit:
        return 1.0
    lo, hi = 1.0, 2.0
    while peak(hi) > limit and hi < 1e6:  # the CUSUM falls as the scale grows
        lo, hi = hi, hi * 4.0
    for _ in range(12):
        mid = math.sqrt(lo * hi)
        lo, hi = (mid, hi) if peak(mid) > limit else (lo, mid)
    return hi


def calibrate(model: RobotModel, t: np.ndarray, q: np.ndarray, dq: np.ndarray,
              tau_m: np.ndarray, config: DetectorConfig | None = None,
              false_alarm_rate: float = 0.0, margin: float = 1.25,
              contact_task: np.ndarray | None = None, skip_s: float = 0.05,
              false_alarms_per_hour: float | None = None) -> DetectorConfig:
    """A copy of `config` with the noise model and the thresholds of every rule calibrated on
    a collision-free recording (module docstring): at most `false_alarm_rate` of its samples
    (after the first `skip_s` seconds, while the observer settles) exceed each threshold /
    margin, or, with `false_alarms_per_hour`, the whitened rules' thresholds give that many
    false collision alarms per hour under the fitted noise model."""
    config = config or DetectorConfig()
    t, q, dq, tau_m = (np.asarray(a, dtype=float) for a in (t, q, dq, tau_m))  # lists too
    if not 0.0 <= false_alarm_rate < 1.0:
        raise InputError(f"false_alarm_rate must be in [0, 1), got {false_alarm_rate!r}")
    if not margin >= 1.0:
        raise InputError(f"margin must be ≥ 1, got {margin!r}")
    if false_alarms_per_hour is not None and not false_alarms_per_hour > 0:
        raise InputError(f"false_alarms_per_hour must be > 0, got {false_alarms_per_hour!r}")
    rep = replay(model, t, q, dq, tau_m, config, contact_task)
    keep = np.asarray(t) - np.asarray(t)[0] >= skip_s
    if np.count_nonzero(keep) < 10:
        raise InputError(f"calibration recording is too short: {np.count_nonzero(keep)} "
                         f"samples after its first {skip_s:g} s (the observer settling), "
                         "10 needed")
    first = int(np.argmax(keep))
    q_k, r_k = np.asarray(q)[first:], rep.tau_ext[first:]
    noise = fit_noise_model(model, q_k, r_k, config, stride=max(1, len(q_k) // 4000))
    level = 1.0 - false_alarm_rate

    def thr(x: np.ndarray) -> np.ndarray:
        return np.maximum(np.quantile(np.abs(x), level, axis=0) * margin, SIGMA_FLOOR)

    # uncapped sequential statistics while their thresholds are found
    noisy = dataclasses.replace(config, noise_std=tuple(noise.sigma), ar_coef=noise.ar_coef,
                                innovation_std=tuple(noise.innovation_std),
                                cusum_threshold=UNCAPPED)
    k = int(np.median(rep.null_dim[keep]))
    widen = adequate_scale(model, t, q, dq, tau_m, noisy, keep, k)
    if widen > 1.0:
        noisy = dataclasses.replace(
            noisy, innovation_std=tuple(np.asarray(noise.innovation_std) * widen))
    out = dataclasses.replace(noisy, row_threshold=tuple(thr(rep.N[keep])),
                              residual_threshold=tuple(thr(rep.tau_ext[keep])))
    if false_alarms_per_hour is None:
        rescored = replay(model, t, q, dq, tau_m, noisy, contact_task)
        # a sequential threshold never below what white noise at the fitted scale reaches
        # on a recording this long (at 0 % error the σ floor, not the data, sets the scale)
        cu_white, glr_white = white_maxima(noisy, int(np.count_nonzero(keep)), k)

        def unit(x: np.ndarray, white: float = 0.0) -> float:
            return float(max(thr(x), UNIT_FLOOR, white))

        return dataclasses.replace(
            out, score_threshold=unit(rescored.score[keep]),
            cusum_threshold=unit(rescored.ratio_of("cusum")[keep] * UNCAPPED, cu_white),
            glr_threshold=unit(rescored.ratio_of("glr")[keep] * noisy.glr_threshold,
                               glr_white))
    th = rate_thresholds(config, k, noise.ar_coef, float(false_alarms_per_hour))
    c = th["combined_scale"] if config.rule == "combined" else 1.0
    return dataclasses.replace(out, score_threshold=th["score"] * c,
                               cusum_threshold=th["cusum"] * c, glr_threshold=th["glr"] * c)


__all__ = [
    "NoiseModel",
    "adequate_scale",
    "calibrate",
    "fit_noise_model",
    "fit_noise_std",
    "rate_thresholds",
    "unobservable_joints",
    "white_maxima",
]


class Transient(NamedTuple):
    """A run of a statistic that noise does not make (`transients`): [s], and the peak of
    the smoothed statistic over its `TRANSIENT_QUANTILE` in the span."""

    start: float
    end: float
    peak: float


#: `transients`: the span's level (a quantile low enough that collisions covering up to 30 %
#: of the span leave it to the noise), how far above it, for how long, after what smoothing
TRANSIENT_QUANTILE, TRANSIENT_FACTOR, TRANSIENT_MIN_S, TRANSIENT_SMOOTH_S = 0.7, 5.5, 0.02, 0.01


def transients(t: np.ndarray, x: np.ndarray, span: tuple[float, float],
               factor: float = TRANSIENT_FACTOR, min_s: float = TRANSIENT_MIN_S,
               smooth_s: float = TRANSIENT_SMOOTH_S) -> list[Transient]:
    """The runs in `span` = [a, b) of |x| (moving average over `smooth_s`) that stay above
    `factor` × its `TRANSIENT_QUANTILE` in the span for at least `min_s`. Sensor noise does
    not do that (over a minute, white noise's maximum is about 2 such levels and strongly
    correlated AR(1) noise's up to about 4); a collision inside a calibration recording does,
    and calibrating on it raises every threshold to it. The level is the 70th percentile,
    not a higher one, so that collisions covering up to 30 % of the span (two of 0.4 s in a
    3-s span) do not make it theirs and hide."""
    t, x = np.asarray(t, dtype=float), np.asarray(x, dtype=float)
    m = (t >= span[0]) & (t < span[1]) & np.isfinite(x)
    ts, xs = t[m], np.abs(x[m])
    if ts.size < 3:
        return []
    dt = float(np.median(np.diff(ts)))
    w = max(1, round(smooth_s / dt)) if dt > 0 else 1
    xs = np.convolve(xs, np.ones(w) / w, mode="same")
    level = float(np.quantile(xs, TRANSIENT_QUANTILE))
    if not level > 0.0:
        return []
    edges = np.diff(np.r_[0, (xs > factor * level).astype(np.int8), 0])
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1) - 1
    return [Transient(float(ts[a]), float(ts[b]), float(xs[a:b + 1].max() / level))
            for a, b in zip(starts, ends, strict=True) if ts[b] - ts[a] >= min_s]
