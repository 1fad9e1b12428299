"""Detectability maps: per link and world force direction, how much of a collision survives.

A force F (world, [N]) at a point c on a link produces τ_c = J_cᵀ F. The index only sees its
null-space part Bᵀ τ_c (B the orthonormal null basis of the task Jacobian), so per unit force
along world axis e_i:

    fraction_i = |P J_cᵀ e_i| / |J_cᵀ e_i|   (share of the joint torque that survives, 0..1)
    gain_i     = |Bᵀ J_cᵀ e_i|              [Nm/N] (null-space signal per newton)

and the best direction is the top right-singular vector of Bᵀ J_c ᵀ (k × 3). A collision of
magnitude |F| along e_i is detectable roughly when gain_i · |F| is well above the noise level
of s (see `snr`). This module is what the dashboard and the evaluation figures call; it is
pure numpy / Pinocchio.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .errors import InputError
from .model import RobotModel, _readonly
from .nullspace import TaskDims, detectability_in, normalized_score, null_space


@dataclass(frozen=True)
class DetectabilityMap:
    """Detectability at one configuration for L links, forces along world x, y, z.

    links: (L,) link names; point: (3,) contact point in each link's frame [m];
    fractions: (L, 3) share of the joint torque that survives the projection (0..1);
    gains: (L, 3) null-space signal per newton along world x, y, z [Nm/N];
    best_directions: (L, 3) unit world direction of the largest signal per newton;
    best_gains: (L,) that signal [Nm/N]; null_dim: dimension of the null space;
    task_dims: the task wrench rows used (None = full 6-D wrench).
    """

    links: tuple[str, ...]
    point: np.ndarray
    fractions: np.ndarray
    gains: np.ndarray
    best_directions: np.ndarray
    best_gains: np.ndarray
    null_dim: int
    task_dims: TaskDims = None

    def to_dict(self) -> dict:
        """JSON-ready dict (lists of floats), e.g. for the dashboard's REST API."""
        return {"links": list(self.links), "point": self.point.tolist(),
                "axes": ["x", "y", "z"], "fractions": self.fractions.tolist(),
                "gains_nm_per_n": self.gains.tolist(),
                "best_directions": self.best_directions.tolist(),
                "best_gains_nm_per_n": self.best_gains.tolist(), "null_dim": self.null_dim,
                "task_dims": self.task_dims if self.task_dims is None or
                isinstance(self.task_dims, str) else list(self.task_dims)}


def moving_links(model: RobotModel, q: np.ndarray | None = None) -> tuple[str, ...]:
    """Links whose origin-Jacobian is not identically zero at q (default: mid-range pose)."""
    q = (np.asarray(model.lower) + np.asarray(model.upper)) / 2 if q is None else q
    out = []
    for name in model.link_names:
        if not np.allclose(model.frame_jacobian(q, name), 0.0):
            out.append(name)
    return tuple(out)


def detectability_map(model: RobotModel, q: np.ndarray, links: Sequence[str] | None = None,
                      point: Sequence[float] = (0.0, 0.0, 0.0),
                      task_dims: TaskDims = None) -> DetectabilityMap:
    """Detectability of a collision at `point` (m, in each link's frame) on every link in
    `links` (default: every moving link, see `moving_links`) at configuration q (n,) [rad]."""
    q = model.check(q, "q")
    links = moving_links(model, q) if links is None else tuple(links)
    if not links:
        raise InputError("detectability_map needs at least one link")
    basis = null_space(model.frame_jacobian(q), task_dims).basis  # one for every link
    fr, ga, bd, bg = [], [], [], []
    for link in links:
        d = detectability_in(basis, model.point_jacobian(q, link, point))
        fr.append(d.fraction)
        ga.append(d.gain)
        bd.append(d.best_direction)
        bg.append(d.best_gain)
    return DetectabilityMap(tuple(links), _readonly(point), _readonly(fr), _readonly(ga),
                            _readonly(bd), _readonly(bg), int(basis.shape[1]), task_dims)


def detectability_along(model: RobotModel, q: np.ndarray, links: Sequence[str] | None = None,
                        point: Sequence[float] = (0.0, 0.0, 0.0), task_dims: TaskDims = None,
                        ) -> tuple[tuple[str, ...], np.ndarray, np.ndarray]:
    """Along a trajectory q (T, n): (links, fractions (T, L, 3), gains (T, L, 3) [Nm/N])."""
    q = np.asarray(q, dtype=float)
    if q.ndim != 2 or q.shape[1] != model.n:
        raise InputError(f"q must have shape (T, {model.n}), got {q.shape}")
    links = moving_links(model, q[0]) if links is None else tuple(links)
    maps = [detectability_map(model, qk, links, point, task_dims) for qk in q]
    return (tuple(links), np.stack([m.fractions for m in maps]),
            np.stack([m.gains for m in maps]))


def snr(model: RobotModel, q: np.ndarray, link: str, point: Sequence[float],
        force_world: Sequence[float], noise_std: Sequence[float] | float,
        task_dims: TaskDims = None) -> float:
    """Predicted null-space signal-to-noise ratio of a force `force_world` [N] at `point` on
    `link`: √(gᵀ Σ_s⁻¹ g) with g = Bᵀ J_cᵀ F and Σ_s = Bᵀ diag(σ²) B, σ = `noise_std` [Nm]
    per joint (the τ_ext estimate's error). This is the normalized score the collision
    would produce without noise: a score threshold of ~5 needs SNR ≳ 5."""
    q = model.check(q, "q")
    B = null_space(model.frame_jacobian(q), task_dims).basis
    g = B.T @ (model.point_jacobian(q, link, point).T @ np.asarray(force_world, dtype=float))
    sigma = np.broadcast_to(np.asarray(noise_std, dtype=float), (model.n,))
    return normalized_score(g, B, sigma)
