"""The sweep's premise: a run at X % error is the 0 % trajectory with its own noise on τ_m."""

from __future__ import annotations

import numpy as np
import pytest

from evaluation.common import model_for
from evaluation.sweep import _torque_range, noise_torques

pytestmark = pytest.mark.parallel  # offline: scripts/test.sh runs it on every core

pytest.importorskip("pybullet")


def test_noise_draws_reproduce_the_simulator_bit_for_bit() -> None:
    import sim

    sc = sim.load_scenario("paper").with_changes(duration_s=0.4)
    clean = sim.run_scenario(sc, seed=0, error_percent=0.0)
    R = _torque_range(model_for(sc.robot.name), sc)
    for level, seed in ((2.0, 3), (10.0, 1000)):
        noisy = sim.run_scenario(sc, seed=seed, error_percent=level)
        np.testing.assert_array_equal(noisy.q, clean.q)  # the error never reaches the arm
        np.testing.assert_array_equal(noisy.dq, clean.dq)
        tau = noise_torques(clean.tau_cmd, R, sc.sensors.error_dist, level, [seed])[0]
        np.testing.assert_array_equal(tau, noisy.tau_m)
