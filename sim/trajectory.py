"""Time-parametrized joint trajectories: quintic splines through waypoints, and Cartesian
waypoints turned into joint waypoints by inverse kinematics on the detector's model.

Angles in [rad], times in [s]. Before the first knot the trajectory holds the first waypoint,
after the last knot it holds the last one (zero velocity and acceleration).
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from detector.errors import ConfigError, InputError
from detector.model import RobotModel


def _quintic(q0, v0, a0, q1, v1, a1, T):
    """Coefficients (6, n) of q(s) = Σ c_k s^k on s ∈ [0, T] matching the boundary values."""
    h = q1 - q0
    c0, c1, c2 = q0, v0, a0 / 2.0
    c3 = (20 * h - (8 * v1 + 12 * v0) * T - (3 * a0 - a1) * T**2) / (2 * T**3)
    c4 = (-30 * h + (14 * v1 + 16 * v0) * T + (3 * a0 - 2 * a1) * T**2) / (2 * T**4)
    c5 = (12 * h - 6 * (v1 + v0) * T + (a1 - a0) * T**2) / (2 * T**5)
    return np.stack([c0, c1, c2, c3, c4, c5])


class QuinticTrajectory:
    """C² piecewise-quintic joint trajectory through `waypoints` (K, n) at `times` (K,).

    via='stop': rest (zero velocity and acceleration) at every waypoint.
    via='smooth': at inner waypoints the velocity is the mean of the adjacent segment slopes
    (0 where they change sign, so no overshoot at a turning point), acceleration 0.
    """

    def __init__(self, times: object, waypoints: object, via: str = "stop"):
        t = np.asarray(times, dtype=float)
        W = np.asarray(waypoints, dtype=float)
        if W.ndim != 2 or t.shape != (W.shape[0],) or W.shape[0] < 1:
            raise InputError(f"times {t.shape} and waypoints {W.shape} must be (K,) and (K, n)")
        if np.any(np.diff(t) <= 0):
            raise InputError(f"waypoint times must increase strictly, got {t.tolist()}")
        if via not in ("stop", "smooth"):
            raise InputError(f"via must be 'stop' or 'smooth', got {via!r}")
        self.times, self.waypoints = t, W
        K, n = W.shape
        V = np.zeros_like(W)
        if via == "smooth" and K > 2:
            slopes = np.diff(W, axis=0) / np.diff(t)[:, None]
            same = np.sign(slopes[:-1]) == np.sign(slopes[1:])
            V[1:-1] = np.where(same, 0.5 * (slopes[:-1] + slopes[1:]), 0.0)
        Z = np.zeros(n)
        self._coef = [_quintic(W[i], V[i], Z, W[i + 1], V[i + 1], Z, t[i + 1] - t[i])
                      for i in range(K - 1)]

    @property
    def duration(self) -> float:
        return float(self.times[-1])

    def tabulate(self, dt: float, count: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q_d, q̇_d, q̈_d) at t = i·dt for i < count, each (count, n), read-only: the
        simulator's per-step lookup (same values as `sample`, to rounding)."""
        t = np.arange(count) * dt
        n = self.waypoints.shape[1]
        q = np.empty((count, n))
        dq = np.zeros((count, n))
        ddq = np.zeros((count, n))
        times = self.times
        before, after = t <= times[0], t >= times[-1]
        q[before] = self.waypoints[0]
        q[after] = self.waypoints[-1]
        inside = ~(before | after)
        if len(times) > 1 and inside.any():
            seg = np.searchsorted(times, t[inside], side="right") - 1
            s = (t[inside] - times[seg])[:, None]
            C = np.stack(self._coef)[seg]  # (m, 6, n)
            P = s ** np.arange(6)  # (m, 6)
            k = np.arange(6)
            dP = np.where(k >= 1, k * s ** np.maximum(k - 1, 0), 0.0)
            ddP = np.where(k >= 2, k * (k - 1) * s ** np.maximum(k - 2, 0), 0.0)
            q[inside] = np.einsum("mk,mkn->mn", P, C)
            dq[inside] = np.einsum("mk,mkn->mn", dP, C)
            ddq[inside] = np.einsum("mk,mkn->mn", ddP, C)
        for a in (q, dq, ddq):
            a.setflags(write=False)
        return q, dq, ddq

    def sample(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q_d, q̇_d, q̈_d) at time t [s], each (n,)."""
        times = self.times
        n = self.waypoints.shape[1]
        if t <= times[0] or len(times) == 1:
            return self.waypoints[0].copy(), np.zeros(n), np.zeros(n)
        if t >= times[-1]:
            return self.waypoints[-1].copy(), np.zeros(n), np.zeros(n)
        i = int(np.searchsorted(times, t, side="right")) - 1
        c = self._coef[i]
        s = t - times[i]
        s2, s3 = s * s, s * s * s
        basis = np.array(((1.0, s, s2, s3, s3 * s, s3 * s2),
                          (0.0, 1.0, 2 * s, 3 * s2, 4 * s3, 5 * s3 * s),
                          (0.0, 0.0, 2.0, 6 * s, 12 * s2, 20 * s3)))
        q, dq, ddq = basis @ c
        return q, dq, ddq


def inverse_kinematics(model: RobotModel, T_target: np.ndarray, q_init: np.ndarray,
                       position_only: bool = False, tol: float = 1e-6,
                       max_iter: int = 300) -> np.ndarray:
    """Joint angles that put the end-effector frame at `T_target` (4, 4), world.

    Damped least squares from `q_init`, whose null-space motion is pulled back towards
    `q_init` (so consecutive waypoints stay on one IK branch); clamped to the joint limits.
    Raises ConfigError if the pose is not reached to `tol` (position [m], rotation [rad]).
    """
    q = np.array(q_init, dtype=float)
    q_ref = q.copy()
    target = pin.SE3(T_target[:3, :3], T_target[:3, 3])
    err = np.inf
    for _ in range(max_iter):
        T = model.frame_pose(q)
        cur = pin.SE3(T[:3, :3], T[:3, 3])
        e_pos = target.translation - cur.translation
        e_rot = pin.log3(target.rotation @ cur.rotation.T)  # world-aligned rotation error
        e = e_pos if position_only else np.concatenate([e_pos, e_rot])
        err = float(np.linalg.norm(e))
        if err < tol:
            return q
        J = model.frame_jacobian(q)
        J = J[:3] if position_only else J
        lam = 1e-4 * min(err, 1.0)  # damping fades out near the solution
        Jp = J.T @ np.linalg.inv(J @ J.T + lam * np.eye(J.shape[0]))
        # the null-space pull uses the exact projector so that it does not disturb the task
        dq = Jp @ e + 0.1 * (np.eye(model.n) - np.linalg.pinv(J) @ J) @ (q_ref - q)
        q = np.clip(q + dq, model.lower, model.upper)
    raise ConfigError(f"inverse kinematics did not converge (residual {err:.2e}) for target "
                      f"position {T_target[:3, 3].tolist()}")


def cartesian_waypoints(model: RobotModel, q_start: np.ndarray, positions: object,
                        orientation: str = "keep") -> np.ndarray:
    """Joint waypoints (K+1, n): `q_start` then one IK solution per Cartesian position.

    positions (K, 3) [m] are world positions of the end-effector frame origin;
    orientation='keep' holds the start orientation, 'free' solves for position only.
    """
    P = np.asarray(positions, dtype=float)
    if P.ndim != 2 or P.shape[1] != 3:
        raise InputError(f"Cartesian waypoints must be (K, 3) positions, got {P.shape}")
    T0 = model.frame_pose(q_start)
    out = [np.asarray(q_start, dtype=float)]
    for p in P:
        T = T0.copy()
        T[:3, 3] = p
        out.append(inverse_kinematics(model, T, out[-1], position_only=orientation == "free"))
    return np.array(out)
