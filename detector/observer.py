"""Generalized-momentum observer (De Luca, Haddadin): the residual r → τ_ext.

    r(t) = K [ p(t) − p(0) − ∫₀ᵗ (τ_m + Cᵀ q̇ − g + r) ds ],   p = M q̇,   ṙ = K (τ_ext − r)

Discretization: the integral is advanced with the torque applied over each step, i.e. the
term at sample k−1 (τ_m[k−1] and the state at k−1) carries the momentum to sample k. With
z = p(0) + ∫…, r_k = K (p_k − z_k) and z_{k+1} = z_k + Δt (β_k + r_k), β = τ_m + Cᵀq̇ − g.
"""

from __future__ import annotations

import numpy as np

from .errors import InputError
from .model import RobotModel


def _gain_vector(gain: float | np.ndarray | tuple[float, ...], n: int, dt: float) -> np.ndarray:
    K = np.broadcast_to(np.asarray(gain, dtype=float), (n,)).copy() if np.ndim(gain) == 0 \
        else np.asarray(gain, dtype=float)
    if K.shape != (n,) or not np.all(np.isfinite(K)) or np.any(K <= 0):
        raise InputError(f"observer gain must be a positive scalar or {n} positive values, "
                         f"got {gain!r}")
    if not np.isfinite(dt) or dt <= 0:
        raise InputError(f"dt must be positive [s], got {dt!r}")
    if np.any(K * dt >= 1.0):
        raise InputError(f"observer gain K = {K.max():g} 1/s with dt = {dt:g} s gives K·dt = "
                         f"{K.max() * dt:g} ≥ 1: the discrete observer would overshoot; "
                         "lower the gain or the step")
    return K


class MomentumObserver:
    """Residual r (n,) [Nm] estimating τ_ext from q [rad], q̇ [rad/s], τ_m [Nm].

    gain: K [1/s], scalar or per joint, the observer's bandwidth (lag ≈ 1/K); dt: nominal
    sample period [s]. `update` may be given the actual step `dt` of each sample.
    """

    def __init__(self, model: RobotModel, gain: float | np.ndarray = 800.0, dt: float = 1e-3):
        self.model = model
        self.dt = float(dt)
        self.K = _gain_vector(gain, model.n, self.dt)
        # z, β and r in one array: the Detector's compiled step updates it in place
        self.state = np.zeros((3, model.n))
        self.initialized = False

    @property
    def r(self) -> np.ndarray:
        """The residual [Nm] at the last sample, (n,): the estimate of τ_ext."""
        return self.state[2]

    def reset(self, q: np.ndarray | None = None, dq: np.ndarray | None = None,
              tau_m: np.ndarray | None = None) -> None:
        """Forget the past. Without arguments the next `update` starts the observer (r = 0
        there); with q, q̇ and τ_m this sample starts it, exactly as an `update` would."""
        self.state[:] = 0.0
        self.initialized = False
        if q is not None or dq is not None or tau_m is not None:
            if q is None or dq is None or tau_m is None:
                raise InputError("reset takes either nothing or all of q, dq and tau_m")
            self.update(q, dq, tau_m)

    def update(self, q: np.ndarray, dq: np.ndarray, tau_m: np.ndarray,
               dt: float | None = None) -> np.ndarray:
        """Advance to a new sample and return r (n,). `tau_m` is the torque applied from this
        sample to the next; `dt` [s] the time since the previous sample (default: nominal)."""
        q, dq = self.model.check(q), self.model.check(dq, "dq")
        tau_m = self.model.check(tau_m, "tau_m")
        t = self.model.terms(q, dq)
        return self.update_terms(t.M, t.C, t.g, dq, tau_m, dt)

    def update_terms(self, M: np.ndarray, C: np.ndarray, g: np.ndarray, dq: np.ndarray,
                     tau_m: np.ndarray, dt: float | None = None) -> np.ndarray:
        """`update` with the dynamics terms already computed (the Detector shares them)."""
        z, beta, r = self.state
        p = M @ dq
        if not self.initialized:
            z[:] = p
            r[:] = 0.0
            self.initialized = True
        else:
            z += (self.dt if dt is None else dt) * (beta + r)
            r[:] = self.K * (p - z)
        beta[:] = tau_m + C.T @ dq - g
        return r.copy()
