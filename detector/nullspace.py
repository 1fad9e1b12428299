"""The null space of the task Jacobian: projector, null-space statistic and detectability.

For a 7-DOF arm and a full 6-D task wrench the null space of J is one-dimensional, so the
paper's index N = (I − Jᵀ(JJᵀ)⁻¹J) τ_ext equals n s with n the unit null vector and
s = nᵀ τ_ext. We never form (JJᵀ)⁻¹: a column-pivoted Householder QR of Jᵀ gives an
orthonormal null-space basis B (n × k) directly, stays finite at singular J, and its
rank-revealing diagonal gives the rank and a condition estimate. P = B Bᵀ. The basis
depends only on null(J), so the units of J's rows (m vs rad) do not change P.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from ._kernels import null_basis_qr
from .errors import InputError

AXES = ("fx", "fy", "fz", "mx", "my", "mz")
_TASKS = {"wrench": (0, 1, 2, 3, 4, 5), "force": (0, 1, 2), "moment": (3, 4, 5)}

TaskDims = str | Sequence[int | str] | None


def task_rows(task_dims: TaskDims = None) -> tuple[int, ...]:
    """Rows of the 6-D wrench that the task can exert: None / 'wrench' (all six), 'force'
    (fx, fy, fz: a point contact), 'moment', or a sequence of indices or axis names."""
    if task_dims is None:
        return _TASKS["wrench"]
    if isinstance(task_dims, str):
        if task_dims not in _TASKS:
            raise InputError(f"task_dims must be one of {sorted(_TASKS)} or a list of axes "
                             f"{AXES}, got {task_dims!r}")
        return _TASKS[task_dims]
    rows = []
    for d in task_dims:
        if isinstance(d, str):
            if d not in AXES:
                raise InputError(f"unknown task axis {d!r}; axes are {AXES}")
            rows.append(AXES.index(d))
        elif isinstance(d, int | np.integer) and not isinstance(d, bool | np.bool_) \
                and 0 <= int(d) < 6:  # (True is 1 to Python: no axis)
            rows.append(int(d))
        else:
            raise InputError(f"task axis index must be in 0..5, got {d!r}")
    if not rows or len(set(rows)) != len(rows):
        raise InputError(f"task_dims must be non-empty without repeats, got {task_dims!r}")
    return tuple(sorted(rows))


class NullSpace(NamedTuple):
    """Null space of the task Jacobian J_t (m × n).

    basis: (n, k) orthonormal columns spanning {v : J_t v = 0}; P: (n, n) = B Bᵀ, the
    projector of the paper's eq. (10); rank: numerical rank of J_t; cond: condition number
    estimate of J_t from the pivoted QR (|R_11| / |R_mm|, inf when rank-deficient).
    """

    basis: np.ndarray
    P: np.ndarray
    rank: int
    cond: float


def null_basis(J_task: np.ndarray, rcond: float = 1e-6) -> tuple[np.ndarray, int, float]:
    """(basis (n, k), rank, cond) of the null space of `J_task` (m × n), m < n.

    Column-pivoted Householder QR of J_taskᵀ; pivots below `rcond` × the largest count as
    lost rank (rank-aware: the null space grows instead of (JJᵀ)⁻¹ blowing up). cond is the
    QR's estimate |R_11| / |R_mm| of J_task's condition number (inf when rank-deficient).
    """
    J_task = np.asarray(J_task, dtype=float)
    basis, rank, cond = null_basis_qr(J_task, float(rcond))
    return basis, int(rank), float(cond)


def null_space(J: np.ndarray, task_dims: TaskDims = None, rcond: float = 1e-6) -> NullSpace:
    """Null space of the rows `task_dims` of the 6 × n Jacobian `J` (see `task_rows`)."""
    J = np.asarray(J, dtype=float)
    if J.ndim != 2 or J.shape[0] != 6 or not np.all(np.isfinite(J)):
        raise InputError(f"J must be a finite 6 x n array, got shape {J.shape}")
    rows = task_rows(task_dims)
    if len(rows) >= J.shape[1]:
        raise InputError(f"a {len(rows)}-D task leaves no null space on a {J.shape[1]}-DOF arm")
    basis, rank, cond = null_basis(J[list(rows)], rcond)
    return NullSpace(basis, basis @ basis.T, rank, cond)


class IndexResult(NamedTuple):
    """N: (n,) the paper's index P τ_ext [Nm]; s: (k,) null-space coordinates Bᵀ τ_ext [Nm];
    rank and cond of the task Jacobian; null_dim = k."""

    N: np.ndarray
    s: np.ndarray
    rank: int
    cond: float
    null_dim: int


def collision_index(J: np.ndarray, tau_ext: np.ndarray, task_dims: TaskDims = None,
                    rcond: float = 1e-6) -> IndexResult:
    """The paper's collision detection index N = (I − Jᵀ(Jᵀ)⁺) τ_ext, computed rank-aware."""
    tau_ext = np.asarray(tau_ext, dtype=float)
    ns = null_space(J, task_dims, rcond)
    if tau_ext.shape != (ns.P.shape[0],) or not np.all(np.isfinite(tau_ext)):
        raise InputError(f"tau_ext must be {ns.P.shape[0]} finite numbers, got {tau_ext.shape}")
    s = ns.basis.T @ tau_ext
    return IndexResult(ns.basis @ s, s, ns.rank, ns.cond, ns.basis.shape[1])


def normalized_score(s: np.ndarray, basis: np.ndarray, noise_std: np.ndarray) -> float:
    """√(sᵀ Σ_s⁻¹ s) with Σ_s = Bᵀ diag(σ²) B: |s| in units of its own noise level.

    `noise_std` (n,) is the per-joint standard deviation [Nm] of the τ_ext estimate's error.
    The score does not depend on the choice of basis.
    """
    if basis.shape[1] == 1:
        var = float(np.dot(basis[:, 0] ** 2, noise_std**2))
        return float(abs(s[0]) / np.sqrt(var))
    Bs = basis * noise_std[:, None]
    cov = Bs.T @ Bs
    return float(np.sqrt(s @ np.linalg.solve(cov, s)))


class Detectability(NamedTuple):
    """How a force at a point on a link shows up in the index, per world axis x, y, z.

    fraction: (3,) |P J_cᵀ e_i| / |J_cᵀ e_i|, the share of the joint torque of a unit force
    along e_i that survives the projection (0 = invisible, 1 = fully visible);
    gain: (3,) |Bᵀ J_cᵀ e_i| [Nm/N], the null-space signal per newton;
    best_direction: (3,) unit world direction with the largest signal per newton;
    best_gain: that signal [Nm/N].
    """

    fraction: np.ndarray
    gain: np.ndarray
    best_direction: np.ndarray
    best_gain: float


def detectability_from_jacobians(J_ee: np.ndarray, J_point: np.ndarray,
                                 task_dims: TaskDims = None) -> Detectability:
    """Detectability of forces at a point with linear Jacobian `J_point` (3 × n)."""
    return detectability_in(null_space(J_ee, task_dims).basis, J_point)


def detectability_in(basis: np.ndarray, J_point: np.ndarray) -> Detectability:
    """Detectability of forces at a point with linear Jacobian `J_point` (3 × n) in the
    null space spanned by `basis` (n × k), e.g. one basis shared by every link of a map."""
    G = basis.T @ J_point.T  # (k, 3): null-space signal per unit force along x, y, z
    tau = np.linalg.norm(J_point, axis=1)  # |J_cᵀ e_i|
    gain = np.linalg.norm(G, axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        fraction = np.where(tau > 1e-12, gain / np.where(tau > 0, tau, 1.0), 0.0)
    _, sv, vt = np.linalg.svd(G)
    best = vt[0] if sv.size and sv[0] > 0 else np.zeros(3)
    return Detectability(fraction, gain, best, float(sv[0]) if sv.size else 0.0)


def detectability(model, q: np.ndarray, link: str, point_link: Sequence[float] = (0, 0, 0),
                  task_dims: TaskDims = None) -> Detectability:
    """Detectability of a collision at `point_link` (m, in `link`'s frame) at configuration q.

    `model` is a `detector.RobotModel`.
    """
    return detectability_from_jacobians(model.frame_jacobian(q), model.point_jacobian(
        q, link, point_link), task_dims)
