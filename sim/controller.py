"""Joint-space trajectory tracker: feed-forward dynamics of the detector's model plus a stiff
PID, saturated at the joints' effort limits.

    τ = RNEA(q, q̇, q̈_d + Kp e + Kd ė + Ki ∫e) = M(q) (q̈_d + Kp e + Kd ė + Ki ∫e) + C q̇ + g,
    e = q_d − q,   clipped to ±effort_limit

The gains are per joint and scaled by M(q) (so in torque units the stiffness is M(q) Kp,
`stiffness(q)`): each joint's error obeys the same decoupled third-order loop with a triple
pole at −ω_i, Kp = 3 ω², Kd = 3 ω, Ki = ω³, whatever the configuration. Measured reasons
(DESIGN §2): a diagonal PD in torque units with gains from M at one pose went unstable on the
iiwa when the elbow bends (coupling, changing inertia) and a soft computed torque
(Kp = 400 s⁻²) let the paper's 10 Nm moments spin the wrist. With ω = 250 rad/s (ω·dt = 0.25
at 1 kHz) and the integral term, the wrist's tiny inertia (≈ 6e-4 kg m²) still tracks the
paper's trajectory within 0.15° under its 2–5 s period wrench: for a slow disturbance d at
ω_d ≪ ω the error is ≈ ω_d |M⁻¹ d| / ω³. `integral=False` gives a PD with a double pole at
−ω (Kp = ω², Kd = 2 ω). The integral is clamped (anti-windup) to what a 0.1 rad proportional
error would command.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from detector.errors import ConfigError
from detector.model import RobotModel

from .sensors import per_joint


@dataclass(frozen=True)
class TrackerGains:
    """omega [rad/s]: closed-loop bandwidth, one value or one per joint; integral: PID or PD."""

    omega: float | tuple[float, ...] = 250.0
    integral: bool = True


class JointTracker:
    """τ(q, q̇, q_d, q̇_d, q̈_d) -> (n,) [Nm]; stateful (the integral), `reset()` on restart."""

    def __init__(self, model: RobotModel, dt: float,
                 gains: TrackerGains | None = None, effort_limit: np.ndarray | None = None):
        g = gains or TrackerGains()
        w = per_joint(g.omega, model.n, "controller.omega")
        if not np.all(w > 0) or np.any(w * dt > 0.3):
            raise ConfigError(f"controller.omega must be in (0, {0.3 / dt:.0f}] rad/s at dt = "
                              f"{dt} s for a stable discrete loop, got {g.omega}")
        self.model, self.dt, self.gains, self.omega = model, float(dt), g, w
        if g.integral:
            self.kp, self.kd, self.ki = 3 * w**2, 3 * w, w**3
        else:
            self.kp, self.kd, self.ki = w**2, 2 * w, np.zeros_like(w)
        self._i_max = self.kp * 0.1  # anti-windup: like a 0.1 rad proportional error
        self.effort_limit = np.asarray(model.effort_limit if effort_limit is None
                                       else effort_limit, dtype=float)
        self._neg_limit = -self.effort_limit
        self._ki_dt = self.ki * self.dt
        self._neg_i_max = -self._i_max
        self._m, self._d = model.model, model.data
        self.reset()

    def reset(self) -> None:
        self._integral = np.zeros(self.model.n)  # Ki ∫ e dt [rad/s²]

    def __call__(self, q: np.ndarray, dq: np.ndarray, q_d: np.ndarray, dq_d: np.ndarray,
                 ddq_d: np.ndarray) -> np.ndarray:
        e = q_d - q
        integ = self._integral
        integ += self._ki_dt * e
        np.minimum(integ, self._i_max, out=integ)
        np.maximum(integ, self._neg_i_max, out=integ)
        a = self.kp * e
        a += self.kd * (dq_d - dq)
        a += integ
        a += ddq_d
        tau = pin.rnea(self._m, self._d, self.model.to_pinocchio(q), dq, a)
        return np.maximum(np.minimum(tau, self.effort_limit), self._neg_limit)
