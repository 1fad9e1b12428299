"""detector.detectability: maps agree with the per-point `detectability`, identities hold."""

from __future__ import annotations

import numpy as np
import pytest

from detector import RobotModel, detectability, detectability_along, detectability_map
from detector.detectability import moving_links, snr

pytestmark = pytest.mark.parallel  # offline: scripts/test.sh runs it on every core


@pytest.fixture(scope="module", params=["iiwa", "panda"])
def model(request) -> RobotModel:
    return RobotModel.preset(request.param)


def _random_q(model: RobotModel, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    lo, hi = np.asarray(model.lower), np.asarray(model.upper)
    return rng.uniform(lo + 0.1 * (hi - lo), hi - 0.1 * (hi - lo))


@pytest.mark.parametrize("task_dims", [None, "force"])
def test_map_matches_pointwise_detectability(model: RobotModel, task_dims) -> None:
    for seed in range(3):
        q = _random_q(model, seed)
        m = detectability_map(model, q, point=(0.0, 0.01, 0.05), task_dims=task_dims)
        assert m.fractions.shape == m.gains.shape == m.best_directions.shape == \
            (len(m.links), 3)
        assert m.null_dim == (1 if task_dims is None else 4)
        for i, link in enumerate(m.links):
            d = detectability(model, q, link, (0.0, 0.01, 0.05), task_dims)
            np.testing.assert_allclose(m.gains[i], d.gain, atol=1e-12)
            np.testing.assert_allclose(m.fractions[i], d.fraction, atol=1e-12)
            assert m.best_gains[i] == pytest.approx(d.best_gain, abs=1e-12)
        assert np.all((m.fractions >= -1e-12) & (m.fractions <= 1 + 1e-9))
        assert not m.gains.flags.writeable
        d = m.to_dict()
        assert d["links"] == list(m.links) and len(d["gains_nm_per_n"]) == len(m.links)


def test_end_effector_force_is_invisible_to_the_full_task(model: RobotModel) -> None:
    q = _random_q(model, 7)
    m = detectability_map(model, q, links=[model.ee_frame])
    np.testing.assert_allclose(m.gains, 0.0, atol=1e-9)  # P Jᵀ F_e = 0
    assert model.link_names[0] not in moving_links(model, q)  # the base never moves


def test_snr_is_gain_over_sigma_in_a_1d_null_space(model: RobotModel) -> None:
    q = _random_q(model, 3)
    m = detectability_map(model, q)
    i = int(np.argmax(m.best_gains))
    F = 40.0 * m.best_directions[i]
    # uniform σ: Σ_s = σ² Bᵀ B = σ² for an orthonormal basis
    assert snr(model, q, m.links[i], (0, 0, 0), F, 0.5) == pytest.approx(
        40.0 * m.best_gains[i] / 0.5, rel=1e-9)


def test_along_a_trajectory_stacks_maps(model: RobotModel) -> None:
    qs = np.stack([_random_q(model, s) for s in range(4)])
    links, fr, ga = detectability_along(model, qs)
    assert fr.shape == ga.shape == (4, len(links), 3)
    np.testing.assert_allclose(ga[2], detectability_map(model, qs[2], links).gains)
