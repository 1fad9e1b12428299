"""Momentum observer: convergence to a known τ_ext with time constant 1/K, discretization."""

from __future__ import annotations

import numpy as np
import pytest

from detector import InputError, MomentumObserver, RobotModel

pytestmark = pytest.mark.parallel  # offline: scripts/test.sh runs it on every core


def _trajectory(model: RobotModel, seconds: float, dt: float, seed: int = 0):
    """A smooth joint trajectory q(t) with analytic q̇, q̈."""
    rng = np.random.default_rng(seed)
    q0 = model.random_configuration(rng, margin=0.3)
    w = rng.uniform(0.5, 1.5, model.n)
    a = rng.uniform(0.1, 0.3, model.n)
    t = np.arange(round(seconds / dt)) * dt
    q = q0 + a * np.sin(np.outer(t, w))
    dq = a * w * np.cos(np.outer(t, w))
    ddq = -a * w**2 * np.sin(np.outer(t, w))
    return t, q, dq, ddq


@pytest.mark.parametrize("gain", [100.0, 800.0])
def test_converges_to_constant_wrench_with_time_constant(robot: RobotModel, gain: float) -> None:
    """τ_m = ID(q, q̇, q̈) − Jᵀ F for a constant wrench F on a moving arm: r → Jᵀ F, first
    order with time constant 1/K."""
    dt = 1e-3
    _t, q, dq, ddq = _trajectory(robot, 1.0, dt)
    F = np.array([20.0, -10.0, 30.0, 2.0, -1.0, 1.5])
    # the torque applied over [t_k, t_k+1] is the mean of its ends (trapezoid)
    tau_ext = np.array([robot.frame_jacobian(qk).T @ F for qk in q])
    tau_id = np.array([robot.inverse_dynamics(*x) for x in zip(q, dq, ddq, strict=True)])
    tau_m = tau_id - tau_ext
    tau_m_step = tau_m.copy()
    tau_m_step[:-1] = 0.5 * (tau_m[:-1] + tau_m[1:])
    obs = MomentumObserver(robot, gain, dt)
    r = np.array([obs.update(*x) for x in zip(q, dq, tau_m_step, strict=True)])
    # first order: after k steps the response covers 1 − (1 − K dt)^k of the way, the
    # discrete form of 1 − e^(−K t); at t = 1/K that is ≈ 1 − e⁻¹
    for k in (1, 2, 5, round(1.0 / gain / dt)):
        frac = (r[k] @ tau_ext[k]) / (tau_ext[k] @ tau_ext[k])
        assert frac == pytest.approx(1 - (1 - gain * dt) ** k, abs=0.02)
    if gain * dt <= 0.1:
        k = round(1.0 / gain / dt)
        frac = (r[k] @ tau_ext[k]) / (tau_ext[k] @ tau_ext[k])
        assert frac == pytest.approx(1 - np.exp(-1), abs=0.03)
    # steady state: tracks τ_ext up to the lag (≈ τ̇_ext / K) and the O(dt) integration
    settle = int(10 / gain / dt)
    err = np.abs(r[settle:] - tau_ext[settle:]).max()
    lag = np.abs(np.diff(tau_ext, axis=0)).max() / dt / gain
    assert err < 2 * lag + 0.02 * np.abs(tau_ext).max()


def test_static_arm_residual_is_exact(iiwa: RobotModel) -> None:
    """At rest with τ_m = g − τ_ext the residual converges to τ_ext to machine precision."""
    q = iiwa.random_configuration(np.random.default_rng(1))
    dq = np.zeros(iiwa.n)
    tau_ext = np.linspace(-3, 3, iiwa.n)
    obs = MomentumObserver(iiwa, 500.0, 1e-3)
    for _ in range(200):
        r = obs.update(q, dq, iiwa.gravity(q) - tau_ext)
    # the arm is held: p stays 0, so r integrates exactly like ṙ = K(τ_ext − r)
    np.testing.assert_allclose(r, tau_ext * (1 - (1 - 0.5) ** 199), rtol=1e-9)


def test_uses_torque_of_previous_step() -> None:
    """The torque at sample k drives the momentum change from k to k+1, not k−1 to k."""
    model = RobotModel.preset("iiwa")
    q = model.random_configuration(np.random.default_rng(2))
    dq = np.zeros(model.n)
    g = model.gravity(q)
    obs = MomentumObserver(model, 100.0, 1e-3)
    obs.update(q, dq, g)
    r1 = obs.update(q, dq, g + 5.0)  # new torque applied from now on: not yet in r
    np.testing.assert_allclose(r1, 0.0, atol=1e-12)
    r2 = obs.update(q, dq, g + 5.0)  # the arm did not move although 5 Nm acted: τ_ext = −5
    np.testing.assert_allclose(r2, -0.5, rtol=1e-9)


def test_gain_and_input_validation(iiwa: RobotModel) -> None:
    with pytest.raises(InputError, match="K·dt"):
        MomentumObserver(iiwa, 1000.0, 1e-3)
    with pytest.raises(InputError, match="positive"):
        MomentumObserver(iiwa, -1.0, 1e-3)
    with pytest.raises(InputError, match="7 positive"):
        MomentumObserver(iiwa, [100.0, 200.0], 1e-3)
    obs = MomentumObserver(iiwa, np.full(iiwa.n, 300.0), 1e-3)
    with pytest.raises(InputError, match="shape"):
        obs.update(np.zeros(6), np.zeros(7), np.zeros(7))
    with pytest.raises(InputError, match="NaN"):
        obs.update(np.zeros(7), np.full(7, np.nan), np.zeros(7))
    with pytest.raises(InputError, match="all of"):
        obs.reset(q=np.zeros(7))
