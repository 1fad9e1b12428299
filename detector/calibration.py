"""Threshold calibration from a collision-free recording, the same way for every rule.

1. Replay the recording with the given configuration.
2. Fit the per-joint noise level σ of the τ_ext estimate from the null-space index alone:
   E[N Nᵀ] = P diag(σ²) P, so each row gives E[N_i²] = Σ_j P_ij² σ_j², a non-negative
   least-squares problem over all samples. Using N (not τ_ext) keeps the task wrench out.
3. For each rule, the threshold is the (1 − false_alarm_rate) quantile of its statistic on
   the recording (per row for the row rules), times `margin`.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.optimize import nnls

from .decision import DetectorConfig
from .errors import InputError
from .model import RobotModel
from .nullspace import null_basis, task_rows
from .replay import replay

SIGMA_FLOOR = 1e-3  # [Nm]: below what a torque sensor or a model can promise


def fit_noise_std(model: RobotModel, q: np.ndarray, N: np.ndarray,
                  config: DetectorConfig, stride: int = 1) -> np.ndarray:
    """Per-joint σ [Nm] with E[N_i²] = Σ_j P_ij² σ_j² over the samples of q (T, n), N (T, n)."""
    rows = list(task_rows(config.task_dims))
    A, y = [], []
    for k in range(0, len(q), stride):
        basis, _, _ = null_basis(model.frame_jacobian(q[k])[rows], config.rcond)
        P = basis @ basis.T
        A.append(P**2)
        y.append(N[k] ** 2)
    A_all = np.vstack(A)
    # A joint the null space never moves (n_4 ≡ 0 on an S-R-S arm like the iiwa) leaves its σ
    # undetermined: NNLS may return anything there. Fit the others, give it their largest σ.
    weight = A_all.sum(axis=0)
    seen = weight > 1e-9 * weight.max()
    var = np.zeros(A_all.shape[1])
    var[seen], _ = nnls(A_all[:, seen], np.concatenate(y))
    sigma = np.maximum(np.sqrt(var), SIGMA_FLOOR)
    sigma[~seen] = sigma[seen].max()
    return sigma


def calibrate(model: RobotModel, t: np.ndarray, q: np.ndarray, dq: np.ndarray,
              tau_m: np.ndarray, config: DetectorConfig | None = None,
              false_alarm_rate: float = 0.0, margin: float = 1.25,
              contact_task: np.ndarray | None = None, skip_s: float = 0.05) -> DetectorConfig:
    """A copy of `config` with noise_std and the thresholds of every rule calibrated on a
    collision-free recording, so that at most `false_alarm_rate` of its samples (after the
    first `skip_s` seconds, while the observer settles) exceed each threshold / margin."""
    config = config or DetectorConfig()
    if not 0.0 <= false_alarm_rate < 1.0:
        raise InputError(f"false_alarm_rate must be in [0, 1), got {false_alarm_rate!r}")
    if not margin >= 1.0:
        raise InputError(f"margin must be ≥ 1, got {margin!r}")
    rep = replay(model, t, q, dq, tau_m, config, contact_task)
    keep = np.asarray(t) - np.asarray(t)[0] >= skip_s
    if np.count_nonzero(keep) < 10:
        raise InputError("calibration recording is too short")
    q_k = np.asarray(q)[keep]
    sigma = fit_noise_std(model, q_k, rep.N[keep], config, stride=max(1, len(q_k) // 4000))
    level = 1.0 - false_alarm_rate

    def thr(x: np.ndarray) -> np.ndarray:
        return np.maximum(np.quantile(np.abs(x), level, axis=0) * margin, SIGMA_FLOOR)

    noisy = dataclasses.replace(config, noise_std=tuple(sigma))
    rescored = replay(model, t, q, dq, tau_m, noisy, contact_task)
    return dataclasses.replace(
        noisy,
        score_threshold=float(thr(rescored.score[keep])),
        row_threshold=tuple(thr(rep.N[keep])),
        residual_threshold=tuple(thr(rep.tau_ext[keep])),
    )
