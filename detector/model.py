"""Rigid-body model of the arm (Pinocchio): M, C, g and Jacobians at a configuration.

Conventions: joint order is the URDF's (Pinocchio's), angles in [rad], torques in [Nm].
Jacobians are 6 x n, world-aligned at the frame origin (Pinocchio LOCAL_WORLD_ALIGNED),
linear rows first. M q̈ + C q̇ + g = τ_m + τ_ext with Ṁ = C + Cᵀ.
"""

from __future__ import annotations

import logging
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pinocchio as pin

from .errors import InputError, ModelError

log = logging.getLogger("nullguard.model")

_LWA = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
# bound once: module attribute lookups add up at 1 kHz per robot
_coriolis, _crba = pin.computeCoriolisMatrix, pin.crba
_gravity, _frame_jacobian = pin.computeGeneralizedGravity, pin.getFrameJacobian
_compute_frame_jacobian = pin.computeFrameJacobian


class Terms(NamedTuple):
    """Dynamics at one sample, computed in one pass (the detector's hot path).

    M: (n, n) mass matrix [kg m²]; C: (n, n) Coriolis matrix; g: (n,) gravity torque [Nm];
    J: (6, n) end-effector Jacobian, world-aligned, linear rows first.
    """

    M: np.ndarray
    C: np.ndarray
    g: np.ndarray
    J: np.ndarray


def _readonly(a: Any) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


def _urdf_hint(path: Path) -> str:
    """What makes a URDF unreadable that urdfdom's message does not name: a revolute or
    prismatic joint without <limit> (the URDF spec requires it; urdfdom says "joint xml is
    not initialized correctly")."""
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        return f" (not XML: {exc})"
    if _looks_like_xacro(root):
        return f" ({XACRO_HINT})"
    moving = [j for j in root.iter("joint") if j.get("type") in ("revolute", "prismatic")]
    bare = [j.get("name") for j in moving if j.find("limit") is None]
    if bare:
        return (f" (joints {bare} have no <limit>, which a revolute or prismatic joint needs: "
                "add one, or make a joint that turns without end a 'continuous' one)")
    short = [j.get("name") for j in moving if (lim := j.find("limit")) is not None
             and (lim.get("effort") is None or lim.get("velocity") is None)]
    return (f" (the <limit> of joints {short} lacks effort= or velocity=, which the URDF "
            "format requires: give both, the drive's torque [Nm] or force [N] limit and its "
            "speed limit)") if short else ""


XACRO_HINT = ("it is an unexpanded xacro file (<xacro:...> elements or ${...} values): expand "
              "it first, e.g. `xacro robot.urdf.xacro > robot.urdf`")


def _looks_like_xacro(root: Any) -> bool:
    """<xacro:...> elements or ${...} attribute values: xacro source, not a URDF (an expanded
    URDF may keep the xmlns:xacro declaration, and nothing else of it)."""
    return any((isinstance(el.tag, str) and el.tag.startswith("{")
                and "xacro" in el.tag.partition("}")[0])
               or any("${" in v for v in el.attrib.values()) for el in root.iter())


def _check_point(point_link: object) -> np.ndarray:
    """`point_link` as a (3,) float array [m], or InputError."""
    try:
        p = np.asarray(point_link, dtype=float)
    except (TypeError, ValueError) as exc:
        p = None
        cause: Exception | None = exc
    else:
        cause = None
    if p is None or p.shape != (3,) or not np.all(np.isfinite(p)):
        # the message (an array repr) is built only when raising: this is on the sim's path
        raise InputError(f"point_link must be 3 finite numbers, got {point_link!r}") from cause
    return p


class RobotModel:
    """A fixed-base arm with 1-DOF joints (revolute, continuous, prismatic), from a URDF.

    Every joint has one coordinate θ in q (n,), also continuous ones; `to_pinocchio` maps q
    to Pinocchio's configuration vector where they differ.
    """

    def __init__(self, model: pin.Model, ee_frame: str, urdf_path: Path | None = None,
                 name: str | None = None, massless_links: tuple[str, ...] = ()):
        # 1-DOF joints only: revolute / prismatic (nq = 1) and continuous revolute joints,
        # which Pinocchio stores as (cos θ, sin θ) (nq = 2); we expose θ for every joint.
        lower, upper = [], []
        self._unbounded: list[tuple[int, int]] = []  # (idx_q, idx_v) of continuous joints
        for j in range(1, model.njoints):
            jm = model.joints[j]
            if jm.nv != 1 or jm.nq not in (1, 2):
                raise ModelError(
                    f"joint {model.names[j]!r} ({jm.shortname()}, nq={jm.nq}, nv={jm.nv}) "
                    "is not a 1-DOF revolute/prismatic joint; lock it with locked_joints=")
            if jm.nq == 2:
                self._unbounded.append((jm.idx_q, jm.idx_v))
                lower.append(-np.inf)
                upper.append(np.inf)
            else:
                lo, hi = model.lowerPositionLimit[jm.idx_q], model.upperPositionLimit[jm.idx_q]
                if lo > hi:
                    raise ModelError(f"joint {model.names[j]!r}: its lower limit {lo:g} is above "
                                     f"its upper limit {hi:g} (swapped in the URDF's <limit>?)")
                if lo == hi:  # urdfdom reads a <limit> without lower / upper as [0, 0]
                    log.warning("joint %r has no range of motion (limits [%g, %g]): a <limit> "
                                "without lower= and upper= reads as [0, 0]; random scenarios "
                                "hold it still", model.names[j], lo, hi)
                lower.append(lo)
                upper.append(hi)
        self.model = model
        self.data = model.createData()
        self.urdf_path = urdf_path
        self.name = name or model.name
        self.n = int(model.nv)
        self.joint_names: tuple[str, ...] = tuple(model.names[j] for j in range(1, model.njoints))
        self.lower = _readonly(lower)  # [rad] or [m]; ±inf for continuous joints
        self.upper = _readonly(upper)
        #: (n,) bool: prismatic joints (their coordinate is a length [m], not an angle)
        self.prismatic = np.array([model.joints[j].shortname().startswith("JointModelP")
                                   for j in range(1, model.njoints)], dtype=bool)
        self.prismatic.setflags(write=False)
        #: (n,) bool: continuous joints (an angle without limits; lower / upper are ±inf)
        self.continuous = np.zeros(self.n, dtype=bool)
        self.continuous[[v for _, v in self._unbounded]] = True
        self.continuous.setflags(write=False)
        self._nq_idx = np.array([model.joints[j].idx_q for j in range(1, model.njoints)
                                 if model.joints[j].nq == 1], dtype=int)
        self._nv_idx = np.array([model.joints[j].idx_v for j in range(1, model.njoints)
                                 if model.joints[j].nq == 1], dtype=int)
        self.velocity_limit = _readonly(model.velocityLimit)
        self.effort_limit = _readonly(model.effortLimit)
        self.link_names: tuple[str, ...] = tuple(
            f.name for f in model.frames if f.type == pin.FrameType.BODY)
        self.massless_links = massless_links
        #: where each locked joint is held [rad] or [m] (`from_urdf`)
        self.locked_positions: dict[str, float] = {}
        self.ee_frame = ee_frame
        self._frame_ids: dict[str, int] = {}
        self._ee_id = self.frame_id(ee_frame)
        # Views onto Pinocchio's own buffers (stable for the life of `data`): reading them
        # once saves a NumPy wrapper per access on the hot path.
        self._M, self._C, self._g = self.data.M, self.data.C, self.data.g

    # construction -------------------------------------------------------------------------
    @classmethod
    def from_urdf(cls, path: str | Path, ee_frame: str, locked_joints: tuple[str, ...] = (),
                  locked_positions: dict[str, float] | None = None) -> RobotModel:
        """Load `path`; joints in `locked_joints` are fixed at `locked_positions` (default 0,
        or the limit nearest to 0 for a joint whose range excludes it: a gripper's fingers
        open from 0.01 m); `.locked_positions` says where each is held."""
        path = Path(path)
        if not path.is_file():
            raise ModelError(f"URDF not found: {path}")
        try:
            full = pin.buildModelFromUrdf(str(path))
        except Exception as exc:  # Pinocchio raises bare RuntimeError / ValueError
            raise ModelError(f"cannot parse URDF {path}: {exc}{_urdf_hint(path)}") from exc
        if _looks_like_xacro(ET.parse(path).getroot()):  # urdfdom read it, wrongly
            raise ModelError(f"{path}: {XACRO_HINT}")
        locked_positions = locked_positions or {}
        held: dict[str, float] = {}  # where each locked joint is held
        if locked_joints:
            unknown = [j for j in locked_joints if not full.existJointName(j)]
            if unknown:
                raise ModelError(f"locked joints not in {path.name}: {unknown}; "
                                 f"joints are {list(full.names)[1:]}")
            q_ref = pin.neutral(full)
            for j in locked_joints:
                jm = full.joints[full.getJointId(j)]
                value = locked_positions.get(j, 0.0)
                if jm.nq == 2:  # continuous joint: (cos θ, sin θ)
                    q_ref[jm.idx_q], q_ref[jm.idx_q + 1] = np.cos(value), np.sin(value)
                elif jm.nq == 1:
                    if j not in locked_positions:  # 0, or the nearest position it can take
                        value = float(np.clip(0.0, full.lowerPositionLimit[jm.idx_q],
                                              full.upperPositionLimit[jm.idx_q]))
                    q_ref[jm.idx_q] = value
                held[j] = float(value)
            ids = [full.getJointId(j) for j in locked_joints]
            model = pin.buildReducedModel(full, ids, q_ref)
        else:
            model = full
        # Bodies that the URDF gives no <inertial>: Pinocchio makes them massless while
        # PyBullet gives them 1 kg; a simulator must reconcile them (see sim/).
        # (named by the link each such joint moves: the one to give an <inertial>)
        massless = tuple(next((f.name for f in model.frames if f.type == pin.FrameType.BODY
                               and f.parentJoint == j), model.names[j])
                         for j in range(1, model.njoints) if model.inertias[j].mass <= 0.0)
        out = cls(model, ee_frame, urdf_path=path.resolve(), name=path.stem,
                  massless_links=massless)
        out.locked_positions = held
        return out

    @classmethod
    def preset(cls, name: str = "iiwa") -> RobotModel:
        """A robot shipped by pybullet_data: 'iiwa' (KUKA LBR iiwa) or 'panda' (fingers locked)."""
        from .robots import robot_spec

        spec = robot_spec(name)
        model = cls.from_urdf(spec.urdf_path(), spec.ee_frame, spec.locked_joints)
        model.name = spec.name
        return model

    # validation ---------------------------------------------------------------------------
    def frame_id(self, frame: str) -> int:
        """Pinocchio's frame of the URDF link `frame`: its body frame where a joint has the
        same name (Unitree's z1 names a link and its fixed joint gripperStator)."""
        fid = self._frame_ids.get(frame)
        if fid is None:
            ids = [i for i, f in enumerate(self.model.frames) if f.name == frame]
            if not ids:
                raise ModelError(f"unknown frame {frame!r}; links are {list(self.link_names)}")
            fid = self._frame_ids[frame] = next(
                (i for i in ids if self.model.frames[i].type == pin.FrameType.BODY), ids[0])
        return fid

    def check(self, x: object, name: str = "q") -> np.ndarray:
        """`x` as a float vector of length n, or InputError naming what is wrong."""
        try:
            a = np.asarray(x, dtype=float)
        except (TypeError, ValueError) as exc:
            raise InputError(f"{name} must be a vector of {self.n} numbers, got {x!r}") from exc
        if a.shape != (self.n,):
            raise InputError(f"{name} must have shape ({self.n},), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise InputError(f"{name} contains NaN or inf: {a}")
        return a

    def to_pinocchio(self, q: np.ndarray) -> np.ndarray:
        """Joint positions (n,) as Pinocchio's configuration vector (nq,): the same array
        unless the arm has continuous joints, which Pinocchio stores as (cos θ, sin θ)."""
        if not self._unbounded:
            return q
        q_pin = np.empty(self.model.nq)
        q_pin[self._nq_idx] = q[self._nv_idx]
        for iq, iv in self._unbounded:
            q_pin[iq], q_pin[iq + 1] = np.cos(q[iv]), np.sin(q[iv])
        return q_pin

    def _q(self, q: object) -> np.ndarray:
        return self.to_pinocchio(self.check(q))

    # dynamics -----------------------------------------------------------------------------
    def mass_matrix(self, q: object) -> np.ndarray:
        """M(q), (n, n), symmetric positive definite."""
        q = self._q(q)
        M = pin.crba(self.model, self.data, q)
        return np.triu(M) + np.triu(M, 1).T

    def coriolis_matrix(self, q: object, dq: object) -> np.ndarray:
        """C(q, q̇), (n, n), the Christoffel-symbol choice, so that Ṁ = C + Cᵀ."""
        return pin.computeCoriolisMatrix(self.model, self.data, self._q(q),
                                         self.check(dq, "dq")).copy()

    def gravity(self, q: object) -> np.ndarray:
        """g(q), (n,) [Nm]."""
        return pin.computeGeneralizedGravity(self.model, self.data, self._q(q)).copy()

    def inverse_dynamics(self, q: object, dq: object, ddq: object) -> np.ndarray:
        """τ = M q̈ + C q̇ + g, (n,) [Nm] (RNEA)."""
        return pin.rnea(self.model, self.data, self._q(q), self.check(dq, "dq"),
                        self.check(ddq, "ddq")).copy()

    def frame_jacobian(self, q: object, frame: str | None = None) -> np.ndarray:
        """(6, n) Jacobian of `frame` (default: end-effector), world-aligned, linear rows first."""
        fid = self._ee_id if frame is None else self.frame_id(frame)
        return self.frame_jacobian_at(self.check(q), fid).copy()

    def frame_pose(self, q: object, frame: str | None = None) -> np.ndarray:
        """T_world_frame, (4, 4) homogeneous transform."""
        fid = self._ee_id if frame is None else self.frame_id(frame)
        pin.framesForwardKinematics(self.model, self.data, self._q(q))
        return self.data.oMf[fid].homogeneous.copy()

    def point_jacobian(self, q: object, link: str, point_link: object) -> np.ndarray:
        """(3, n) Jacobian of the world velocity of a point fixed in `link`.

        `point_link` is the point's position [m] in the link frame; v_point = J q̇.
        """
        p = _check_point(point_link)
        return self.point_jacobian_at(self.check(q), self.frame_id(link), p)

    # unchecked variants for hot paths (a simulator step): q (n,) float, a frame id -------
    def frame_jacobian_at(self, q: np.ndarray, frame_id: int) -> np.ndarray:
        """`frame_jacobian` without input checks; a view into Pinocchio's data (copy it to
        keep it). Also leaves the frame's placement in `data.oMf[frame_id]`."""
        return _compute_frame_jacobian(self.model, self.data, self.to_pinocchio(q),
                                       frame_id, _LWA)

    def point_jacobian_at(self, q: np.ndarray, frame_id: int,
                          point_link: np.ndarray) -> np.ndarray:
        """`point_jacobian` without input checks: J_v − [R p]× J_ω of the frame's Jacobian."""
        J6 = self.frame_jacobian_at(q, frame_id)
        r = self.data.oMf[frame_id].rotation @ point_link
        skew = np.array([[0.0, -r[2], r[1]], [r[2], 0.0, -r[0]], [-r[1], r[0], 0.0]])
        return J6[:3] - skew @ J6[3:]

    def point_position(self, q: object, link: str, point_link: object) -> np.ndarray:
        """World position [m] of a point given in `link`'s frame."""
        p = _check_point(point_link)
        T = self.frame_pose(q, link)
        return T[:3, :3] @ p + T[:3, 3]

    def terms(self, q: np.ndarray, dq: np.ndarray) -> Terms:
        """M, C, g and the end-effector Jacobian in one pass; no input checks (hot path).

        The returned arrays are views into Pinocchio's data and are overwritten by the next
        call; copy what you keep.
        """
        model, data = self.model, self.data
        if self._unbounded:
            q = self.to_pinocchio(q)
        _coriolis(model, data, q, dq)
        _crba(model, data, q)  # fills M fully (both triangles) in Pinocchio ≥ 3
        _gravity(model, data, q)
        return Terms(self._M, self._C, self._g, _frame_jacobian(model, data, self._ee_id, _LWA))

    def random_configuration(self, rng: np.random.Generator, margin: float = 0.05) -> np.ndarray:
        """A configuration uniform within the joint limits shrunk by `margin` of the range
        (continuous joints: within ±π)."""
        lo = np.where(np.isfinite(self.lower), self.lower, -np.pi)
        hi = np.where(np.isfinite(self.upper), self.upper, np.pi)
        span = hi - lo
        return rng.uniform(lo + margin * span, hi - margin * span)

    def __repr__(self) -> str:
        return f"RobotModel({self.name!r}, n={self.n}, ee_frame={self.ee_frame!r})"
