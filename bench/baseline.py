"""The straightforward detector a reader of the paper would write, as the speed baseline.

Per sample: pin.crba, pin.computeCoriolisMatrix, pin.computeGeneralizedGravity and
pin.computeFrameJacobian, the momentum observer in NumPy, and (Jᵀ)⁺ by np.linalg.pinv,
N = (I − Jᵀ (Jᵀ)⁺) r. Same discretization as `detector.observer`, so outputs must agree.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from detector import RobotModel


class NaiveDetector:
    """τ_ext and N per sample, computed the textbook way (no fused kernels, no reuse)."""

    def __init__(self, model: RobotModel, gain: float = 800.0, dt: float = 1e-3):
        self.model, self.K, self.dt = model, gain, dt
        self.fid = model.model.getFrameId(model.ee_frame)
        self.z: np.ndarray | None = None
        self.beta = np.zeros(model.n)
        self.r = np.zeros(model.n)

    def step(self, q: np.ndarray, dq: np.ndarray, tau_m: np.ndarray) -> tuple[np.ndarray, ...]:
        m, d = self.model.model, self.model.data
        M = pin.crba(m, d, q).copy()
        M = np.triu(M) + np.triu(M, 1).T
        C = pin.computeCoriolisMatrix(m, d, q, dq).copy()
        g = pin.computeGeneralizedGravity(m, d, q).copy()
        J = pin.computeFrameJacobian(m, d, q, self.fid, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        p = M @ dq
        if self.z is None:
            self.z, self.r = p.copy(), np.zeros(len(q))
        else:
            self.z = self.z + self.dt * (self.beta + self.r)
            self.r = self.K * (p - self.z)
        self.beta = tau_m + C.T @ dq - g
        P = np.eye(len(q)) - J.T @ np.linalg.pinv(J.T)
        return self.r.copy(), P @ self.r
