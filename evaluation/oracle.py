"""The sweep's reference: matched filters that know each collision's shape in advance.

No detector can know what a collision will look like; this one is told. It bounds what any
rule on the null-space residual can reach under the sweep's protocol, so that a target
above it reads as a limit of the data, not of the rules.

- Whitening, as the sequential rules do it (`detector.decision`): the innovation of the
  null-space coordinates, w[k] = s[k] − a s[k−1] (a: the calibrated AR(1) coefficient),
  whitened with the Cholesky factor of its covariance on the calibration run, z = L⁻¹ w.
- Templates: for collision c, h_c = the whitened innovation of the *noise-free* scored run
  over [start, end] (D_c samples, k coordinates): exactly what the collision adds to z.
- The statistic of c, causal: y_c[k] = |Σ_j ⟨h_c[j], z[k − D_c + 1 + j]⟩| / ‖h_c‖, the
  matched filter of the last D_c samples. Under white unit noise it is |N(0, 1)|; aligned
  on the collision its mean is the deflection d_c = ‖h_c‖, the Neyman-Pearson SNR of a
  known signal at a known time.
- Thresholds as `calibrate` sets every rule's: u_c = max of y_c over the collision-free
  calibration run (after `SKIP_S`) × `MARGIN`. The oracle's ratio trace is max_c y_c / u_c,
  scored by `metrics.outcome` like any rule (debounce, latch, windows, false alarms).
- `gaussian_bound`: Φ(d_c − u_c), the detection probability of a test that also knew the
  collision's time, at the same threshold.
"""

from __future__ import annotations

import math

import numpy as np

from .metrics import SKIP_S

FLOOR = 1e-3  # [Nm] innovation scale below which the covariance is floored (0 % error)


def innovations(s: np.ndarray, a: float) -> np.ndarray:
    """(T, k) w[k] = s[k] − a s[k−1] (w[0] = 0); NaN (absent coordinates) read as 0."""
    s = np.nan_to_num(np.asarray(s, float))
    w = np.zeros_like(s)
    w[1:] = s[1:] - a * s[:-1]
    return w


def whitener(w_cal: np.ndarray) -> np.ndarray:
    """(k, k) L⁻¹ with L Lᵀ the covariance of the calibration run's innovations (floored)."""
    w = np.asarray(w_cal, float)
    cov = np.atleast_2d(np.cov(w, rowvar=False)) + FLOOR ** 2 * np.eye(w.shape[1])
    return np.linalg.inv(np.linalg.cholesky(cov))


def matched(z: np.ndarray, h: np.ndarray) -> np.ndarray:
    """(T,) y[k] = |Σ_j ⟨h[j], z[k − D + 1 + j]⟩| / ‖h‖ for z (T, k), h (D, k); samples
    before the start read as 0 (causal)."""
    z, h = np.atleast_2d(np.asarray(z, float)), np.asarray(h, float)
    T = len(z)
    acc = np.zeros(T)
    for a in range(h.shape[1]):
        acc += np.convolve(z[:, a], h[::-1, a])[:T]
    norm = float(np.linalg.norm(h))
    return np.abs(acc) / norm if norm > 0 else acc * 0.0


class Oracle:
    """Matched filters of one scored run's collisions (module docstring).

    s0: (T, k) null-space coordinates of the scored run without sensor error; t: (T,);
    intervals: [(start, end)] of its collisions; s_cal: (T', k) of the noisy calibration
    run, t_cal its times; a: the calibrated AR(1) coefficient; margin as `calibrate`'s."""

    def __init__(self, t, s0, intervals, t_cal, s_cal, a: float, margin: float):
        self.a = float(a)
        t, t_cal = np.asarray(t, float), np.asarray(t_cal, float)
        keep = t_cal - t_cal[0] >= SKIP_S
        self.Linv = whitener(innovations(s_cal, self.a)[keep])
        z0 = self.whiten(s0)
        self.templates = [z0[(t >= a0) & (t <= b0)] for a0, b0 in intervals]
        self.deflection = [float(np.linalg.norm(h)) for h in self.templates]
        zc = self.whiten(s_cal)
        self.threshold = [max(float(matched(zc, h)[keep].max()) * margin, 1.0)
                          for h in self.templates]

    def whiten(self, s: np.ndarray) -> np.ndarray:
        return innovations(s, self.a) @ self.Linv.T

    def ratio(self, s: np.ndarray) -> np.ndarray:
        """(T,) max_c y_c / u_c of a run along the scored trajectory."""
        z = self.whiten(s)
        return np.max([matched(z, h) / u for h, u in
                       zip(self.templates, self.threshold, strict=True)], axis=0)

    def gaussian_bound(self) -> list[float]:
        """Φ(d_c − u_c) per collision (known time, same threshold)."""
        return [0.5 * (1.0 + math.erf((d - u) / math.sqrt(2.0)))
                for d, u in zip(self.deflection, self.threshold, strict=True)]


__all__ = ["Oracle", "innovations", "matched", "whitener"]
