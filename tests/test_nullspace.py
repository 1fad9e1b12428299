"""Null-space projector, index, score and detectability: identities and references."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg
from hypothesis import given, settings
from hypothesis import strategies as st

from detector import (
    InputError,
    RobotModel,
    collision_index,
    detectability,
    normalized_score,
    null_space,
    task_rows,
)

pytestmark = pytest.mark.parallel  # offline: scripts/test.sh runs it on every core

_MODELS = {name: RobotModel.preset(name) for name in ("iiwa", "panda")}
seeds = st.integers(min_value=0, max_value=2**32 - 1)
robots = st.sampled_from(sorted(_MODELS))
tasks = st.sampled_from([None, "force", "moment", (0, 1, 2, 5), ("fx", "mz")])


def _config(name: str, seed: int) -> tuple[RobotModel, np.ndarray]:
    model = _MODELS[name]
    return model, model.random_configuration(np.random.default_rng(seed))


@settings(max_examples=150, deadline=None)
@given(robots, seeds, tasks)
def test_projector_identities(name: str, seed: int, task) -> None:
    model, q = _config(name, seed)
    J = model.frame_jacobian(q)
    ns = null_space(J, task)
    rows = list(task_rows(task))
    P = ns.P
    np.testing.assert_allclose(P @ P, P, atol=1e-12)  # idempotent
    np.testing.assert_allclose(P, P.T, atol=1e-12)  # symmetric
    np.testing.assert_allclose(ns.basis.T @ ns.basis, np.eye(ns.basis.shape[1]), atol=1e-12)
    F = np.random.default_rng(seed).normal(size=len(rows)) * 50
    np.testing.assert_allclose(P @ J[rows].T @ F, 0.0, atol=1e-10)  # P Jᵀ F = 0
    assert ns.basis.shape[1] == model.n - len(rows)
    assert ns.rank == len(rows)


@settings(max_examples=150, deadline=None)
@given(robots, seeds)
def test_basis_matches_scipy_svd_null_space(name: str, seed: int) -> None:
    """Our QR-based projector equals the one built from SciPy's SVD null space."""
    model, q = _config(name, seed)
    J = model.frame_jacobian(q)
    ref = scipy.linalg.null_space(J)
    np.testing.assert_allclose(null_space(J).P, ref @ ref.T, atol=1e-10)
    # and the paper's formula, whose inverse of J Jᵀ loses digits as J Jᵀ's condition grows
    # (a drawn configuration near a singularity: 1.2e-8 off, at a condition of ~1e6)
    P_paper = np.eye(model.n) - J.T @ np.linalg.inv(J @ J.T) @ J
    np.testing.assert_allclose(null_space(J).P, P_paper,
                               atol=max(1e-8, 1e-13 * np.linalg.cond(J @ J.T)))


@settings(max_examples=100, deadline=None)
@given(robots, seeds, st.lists(st.floats(-200, 200), min_size=6, max_size=6))
def test_index_invariant_to_end_effector_wrench(name: str, seed: int, wrench) -> None:
    """N(τ_c + Jᵀ F_e) = N(τ_c) for every end-effector wrench F_e."""
    model, q = _config(name, seed)
    J = model.frame_jacobian(q)
    tau_c = np.random.default_rng(seed).normal(size=model.n) * 5
    a = collision_index(J, tau_c)
    b = collision_index(J, tau_c + J.T @ np.asarray(wrench))
    np.testing.assert_allclose(a.N, b.N, atol=1e-9)
    assert a.null_dim == 1
    np.testing.assert_allclose(abs(a.s[0]), np.linalg.norm(a.N), rtol=1e-12)


def test_force_only_task_sees_more_directions(iiwa: RobotModel) -> None:
    q = iiwa.random_configuration(np.random.default_rng(3))
    J = iiwa.frame_jacobian(q)
    full, force = null_space(J), null_space(J, "force")
    assert force.basis.shape[1] == 4
    # the force-only null space contains the full one
    np.testing.assert_allclose(force.P @ full.basis, full.basis, atol=1e-10)
    tau = J[3:].T @ np.array([1.0, -2.0, 0.5])  # a pure end-effector moment
    assert np.linalg.norm(collision_index(J, tau).N) < 1e-10
    assert np.linalg.norm(collision_index(J, tau, "force").N) > 1e-3


def test_singular_configuration_stays_finite(iiwa: RobotModel) -> None:
    """At the stretched-out pose J loses rank: the projector stays a finite projector."""
    q = np.zeros(iiwa.n)
    J = iiwa.frame_jacobian(q)
    sv = np.linalg.svd(J, compute_uv=False)
    assert sv[-1] < 1e-9  # genuinely singular
    ns = null_space(J)
    assert np.all(np.isfinite(ns.P)) and ns.rank < 6 and np.isinf(ns.cond)
    assert ns.basis.shape[1] == iiwa.n - ns.rank
    np.testing.assert_allclose(ns.P @ ns.P, ns.P, atol=1e-12)
    F = np.array([10.0, -20.0, 5.0, 1.0, 2.0, -3.0])
    assert np.linalg.norm(ns.P @ J.T @ F) < 1e-8


@pytest.mark.parametrize("eps", [1e-2, 1e-4, 1e-6])
def test_near_singular_reports_conditioning(iiwa: RobotModel, eps: float) -> None:
    q = np.zeros(iiwa.n)
    q[1], q[3] = eps, -eps
    J = iiwa.frame_jacobian(q)
    ns = null_space(J)
    sv = np.linalg.svd(J, compute_uv=False)
    assert np.all(np.isfinite(ns.P))
    # full rank: exact; rank dropped (rank-aware): the leak is bounded by σ_min |F|
    F = np.ones(6)
    bound = 1e-8 if ns.rank == 6 else 1e-8 + 10 * sv[-1] * np.linalg.norm(F)
    assert np.linalg.norm(ns.P @ J.T @ F) <= bound
    if ns.rank == 6:  # the QR estimate is within a modest factor of the SVD condition number
        true = sv[0] / sv[-1]
        assert true / 10 <= ns.cond <= true * 10


def test_condition_estimate_tracks_svd(robot: RobotModel, rng: np.random.Generator) -> None:
    for _ in range(50):
        J = robot.frame_jacobian(robot.random_configuration(rng))
        sv = np.linalg.svd(J, compute_uv=False)
        cond = null_space(J).cond
        assert sv[0] / sv[-1] / 10 <= cond <= sv[0] / sv[-1] * 10


def test_score_is_basis_independent_and_normalized(iiwa: RobotModel,
                                                   rng: np.random.Generator) -> None:
    q = iiwa.random_configuration(rng)
    J = iiwa.frame_jacobian(q)
    ns = null_space(J, "force")
    sigma = rng.uniform(0.1, 1.0, iiwa.n)
    tau = rng.normal(size=iiwa.n)
    s = ns.basis.T @ tau
    Q, _ = np.linalg.qr(rng.normal(size=(4, 4)))
    rotated = ns.basis @ Q
    assert normalized_score(s, ns.basis, sigma) == pytest.approx(
        normalized_score(rotated.T @ tau, rotated, sigma), rel=1e-10)
    # Monte Carlo: noise with std sigma gives E[score²] = null_dim
    e = rng.normal(size=(20000, iiwa.n)) * sigma
    scores = np.array([normalized_score(ns.basis.T @ x, ns.basis, sigma) for x in e[:4000]])
    assert np.mean(scores**2) == pytest.approx(4.0, rel=0.08)


def test_detectability_matches_projection(robot: RobotModel, rng: np.random.Generator) -> None:
    link = robot.link_names[3]
    point = np.array([0.02, -0.03, 0.05])
    for _ in range(20):
        q = robot.random_configuration(rng)
        d = detectability(robot, q, link, point)
        J = robot.frame_jacobian(q)
        Jc = robot.point_jacobian(q, link, point)
        for i in range(3):
            tau = Jc.T[:, i]
            N = collision_index(J, tau).N
            if np.linalg.norm(tau) > 1e-9:
                assert d.fraction[i] == pytest.approx(
                    np.linalg.norm(N) / np.linalg.norm(tau), abs=1e-9)
            assert d.gain[i] == pytest.approx(np.linalg.norm(N), abs=1e-9)
        assert np.all((d.fraction >= 0) & (d.fraction <= 1 + 1e-12))
        # the best direction is along the self-motion velocity J_c n of the contact point
        n = null_space(J).basis[:, 0]
        v = Jc @ n
        if np.linalg.norm(v) > 1e-9:
            assert abs(d.best_direction @ v) / np.linalg.norm(v) == pytest.approx(1.0, abs=1e-9)
            assert d.best_gain == pytest.approx(np.linalg.norm(v), rel=1e-9)


def test_bad_input_is_reported(iiwa: RobotModel) -> None:
    J = iiwa.frame_jacobian(np.zeros(iiwa.n) + 0.3)
    with pytest.raises(InputError, match="6 x n"):
        null_space(J[:5])
    with pytest.raises(InputError, match="finite"):
        null_space(np.full((6, 7), np.nan))
    with pytest.raises(InputError, match="tau_ext"):
        collision_index(J, np.ones(6))
    with pytest.raises(InputError, match="task_dims"):
        task_rows("torque")
    with pytest.raises(InputError, match="unknown task axis"):
        task_rows(["fx", "tz"])
    with pytest.raises(InputError, match="repeats"):
        task_rows([0, 0])
