"""The simulated arm: a fixed-base URDF in a headless PyBullet (DIRECT) world under torque control.

This is the only module of nullguard that imports PyBullet. Conventions:

- Joint order is the detector model's (`RobotModel.joint_names`, the URDF's); PyBullet
  indices are looked up by joint name, never assumed.
- Every joint that the detector model locks (e.g. the Panda's fingers) is *held* here by a
  stiff position motor at the locked position (`RobotModel.locked_positions`: 0, or the
  limit nearest to 0 for a joint whose range excludes it, as `RobotModel.from_urdf` locks them), so
  that the 7-DOF dynamics of the simulated arm are those of the reduced model.
- PyBullet's link damping (default 0.04) and the URDF joint damping are zeroed: the detector
  model has neither. Unmodelled effects are added back on purpose via `Mismatch`.
- Links whose URDF has no ``<inertial>`` get 1 kg and unit inertia in PyBullet but 0 in
  Pinocchio; they are set massless here (fixed-joint links) so both sides agree. A moving
  body that is massless in the model cannot be simulated consistently: ModelError.
- External forces are applied in the WORLD frame at a WORLD point, and must be re-applied at
  every step (PyBullet clears them after `stepSimulation`).
- `calculateMassMatrix` / `calculateInverseDynamics` / `calculateJacobian` segfault on
  numpy arrays: every call below passes Python lists.
"""

from __future__ import annotations

import contextlib
import logging
import tempfile
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pybullet as pb

from detector.errors import ConfigError, ModelError
from detector.model import RobotModel
from detector.resolve import mesh_file
from detector.robots import RobotSpec, robot_spec

from .sensors import per_joint

log = logging.getLogger(__name__)

GRAVITY = (0.0, 0.0, -9.81)  # [m/s²], world z up, as Pinocchio's default


@dataclass(frozen=True)
class Mismatch:
    """Deliberate differences between the simulated arm and the detector's model (0 = none).

    mass_scale: every moving link's mass and inertia are multiplied by (1 + mass_scale) in
    the simulation (e.g. 0.05 = the real arm is 5 % heavier than the model);
    inertia_scale: the rotational inertias (about each link's CoM) are further multiplied by
    (1 + inertia_scale).
    Joint friction on the link side of the torque sensor (the sensor does not see it; the
    detector sees it as part of τ_ext), scalars or one value per joint:
    friction_coulomb [Nm]: dry friction, simulated by PyBullet's velocity motor with target
    velocity 0 and this maximum force (a constraint, so it sticks and slips without the
    stiffness problems of a tanh model); friction_viscous [Nm s/rad]: −b q̇, applied
    explicitly, so b·dt must stay well below each joint's inertia (checked by the simulator).
    The friction torque that acted over each step is reported as `tau_friction` (the arm
    received τ_cmd − τ_friction).
    """
    mass_scale: float = 0.0
    inertia_scale: float = 0.0
    friction_viscous: float | tuple[float, ...] = 0.0
    friction_coulomb: float | tuple[float, ...] = 0.0


def _friction(x: object, n: int, name: str) -> np.ndarray:
    """(n,) of `Mismatch.<name>`: one value or one per joint, each >= 0."""
    a = per_joint(x, n, f"mismatch.{name}")
    if np.any(a < 0):
        raise ConfigError(f"mismatch.{name} must be >= 0, got {x!r}")
    return a


def _links_without_inertial(urdf: Path) -> set[str]:
    root = ET.parse(urdf).getroot()
    return {link.get("name", "") for link in root.iter("link") if link.find("inertial") is None}


@contextlib.contextmanager
def _without_missing_meshes(urdf: Path) -> Iterator[Path]:
    """`urdf`, or while any mesh it names is missing, a copy without the <visual> and
    <collision> elements of those (the dynamics need no geometry: collisions here are applied
    forces) and the others' paths made absolute. A real robot's URDF names package://
    meshes that rarely resolve on another machine; PyBullet refused to load it at all."""
    root = ET.parse(urdf).getroot()
    missing = []
    for link in root.iter("link"):
        for tag in ("visual", "collision"):
            for elem in link.findall(tag):
                mesh = elem.find("geometry/mesh")
                if mesh is None:
                    continue
                found = mesh_file(urdf, mesh.get("filename", ""))
                if found is None:
                    missing.append(mesh.get("filename", ""))
                    link.remove(elem)
                else:
                    mesh.set("filename", str(found))
    if not missing:
        yield urdf
        return
    log.warning("%s: %d mesh file(s) not found (e.g. %s): simulated without their geometry",
                urdf, len(missing), missing[0])
    with tempfile.TemporaryDirectory(prefix="nullguard-urdf-") as tmp:
        copy = Path(tmp) / urdf.name
        ET.ElementTree(root).write(copy, encoding="unicode")
        yield copy


def _unphysical_inertias(urdf: Path) -> list[str]:
    """Links whose <inertia> no rigid body can have (a principal moment above the sum of
    the other two, or below zero): PyBullet replaces such a tensor by zero ("Bad inertia
    tensor properties"), the model keeps it, and the simulation would then disagree with
    the model by that much."""
    bad = []
    for link in ET.parse(urdf).getroot().iter("link"):
        node = link.find("inertial/inertia")
        if node is None:
            continue
        try:
            v = {k: float(node.get(k, 0.0)) for k in ("ixx", "iyy", "izz", "ixy", "ixz", "iyz")}
        except ValueError:
            continue  # (the URDF parser reports it)
        inertia = np.array([[v["ixx"], v["ixy"], v["ixz"]], [v["ixy"], v["iyy"], v["iyz"]],
                            [v["ixz"], v["iyz"], v["izz"]]])
        lam = np.linalg.eigvalsh(inertia)
        tol = 1e-6 * max(float(np.abs(lam).max()), 1e-12)
        if lam[0] < -tol or lam[2] > lam[0] + lam[1] + tol:
            bad.append(f"{link.get('name')} (principal moments {np.round(lam, 6).tolist()})")
    return bad


class SimRobot:
    """One arm in its own PyBullet DIRECT client, stepped at `dt` [s].

    `model` is the detector's model of the same URDF (joint order, locked joints, ranges).
    """

    def __init__(self, spec: RobotSpec, model: RobotModel, dt: float = 1e-3,
                 mismatch: Mismatch | None = None):
        self.spec, self.model, self.dt = spec, model, float(dt)
        self.mismatch = mismatch or Mismatch()
        # checked before connecting, so that a bad value leaks no PyBullet client
        self._viscous = _friction(self.mismatch.friction_viscous, model.n, "friction_viscous")
        self._coulomb = _friction(self.mismatch.friction_coulomb, model.n, "friction_coulomb")
        if model.massless_links:
            raise ModelError(f"moving bodies without mass in {spec.urdf_path()}: "
                             f"{list(model.massless_links)}; give each an <inertial> with a mass > 0 (a "
                             "mass of 0, or one the URDF parser could not read, such as "
                             "\"4kg\", is none)")
        bad = _unphysical_inertias(spec.urdf_path())
        if bad:
            raise ModelError(f"{spec.urdf_path()}: inertia tensors no rigid body has (a "
                             f"principal moment above the sum of the other two): {bad}; "
                             "PyBullet would set them to zero and the simulation would "
                             "disagree with the model: fix them in the URDF")
        self.client: int | None = pb.connect(pb.DIRECT)
        c = self.client
        try:
            pb.setGravity(*GRAVITY, physicsClientId=c)
            pb.setTimeStep(self.dt, physicsClientId=c)
            with _without_missing_meshes(spec.urdf_path()) as urdf:
                self.body = pb.loadURDF(str(urdf), useFixedBase=True,
                                        flags=pb.URDF_USE_INERTIA_FROM_FILE, physicsClientId=c)
        except pb.error as exc:
            pb.disconnect(c)
            raise ModelError(f"PyBullet cannot load {spec.urdf_path()}: {exc}") from exc
        self._map_joints()
        self._reconcile_dynamics(spec.urdf_path())
        self._enable_torque_control()
        n = model.n
        self._has_coulomb = bool(np.any(self._coulomb))
        self._has_friction = bool(np.any(self._viscous) or self._has_coulomb)
        self._no_friction = np.zeros(n)
        self._no_friction.setflags(write=False)

    # setup ----------------------------------------------------------------------------------
    def _map_joints(self) -> None:
        c, b = self.client, self.body
        by_name: dict[str, int] = {}
        self.link_index: dict[str, int] = {}
        base = pb.getBodyInfo(b, physicsClientId=c)[0].decode()
        self.link_index[base] = -1
        self._pb_types: dict[int, int] = {}
        for j in range(pb.getNumJoints(b, physicsClientId=c)):
            info = pb.getJointInfo(b, j, physicsClientId=c)
            by_name[info[1].decode()] = j
            self.link_index[info[12].decode()] = j
            self._pb_types[j] = info[2]
        missing = [name for name in self.model.joint_names if name not in by_name]
        if missing:
            raise ModelError(f"joints {missing} of the model are not in PyBullet's "
                             f"{self.spec.urdf_path().name}")
        self.joint_index = [by_name[name] for name in self.model.joint_names]
        self.held_index = [by_name[name] for name in self.spec.locked_joints]
        self._held_q = [self.model.locked_positions.get(name, 0.0)
                        for name in self.spec.locked_joints]
        moving = {j for j, t in self._pb_types.items() if t != pb.JOINT_FIXED}
        free = moving - set(self.joint_index) - set(self.held_index)
        if free:
            names = [pb.getJointInfo(b, j, physicsClientId=c)[1].decode() for j in sorted(free)]
            raise ModelError(f"joints {names} are neither in the model nor locked; pass them as "
                             "locked joints")
        # PyBullet's calculate* functions want every non-fixed joint, in index order.
        self._dof_index = sorted(moving)
        self._arm_in_dof = [self._dof_index.index(j) for j in self.joint_index]

    def _reconcile_dynamics(self, urdf: Path) -> None:
        c, b = self.client, self.body
        no_inertial = _links_without_inertial(urdf)
        scale = 1.0 + self.mismatch.mass_scale
        i_scale = scale * (1.0 + self.mismatch.inertia_scale)
        if scale <= 0.0:
            raise ConfigError(f"mismatch.mass_scale must be > -1, got {self.mismatch.mass_scale}")
        if i_scale <= 0.0:
            raise ConfigError("mismatch.inertia_scale must be > -1, got "
                              f"{self.mismatch.inertia_scale}")
        for name, j in self.link_index.items():
            pb.changeDynamics(b, j, linearDamping=0.0, angularDamping=0.0, jointDamping=0.0,
                              physicsClientId=c)
            if j < 0:
                continue
            if name in no_inertial:  # PyBullet's 1 kg default vs Pinocchio's 0
                pb.changeDynamics(b, j, mass=0.0, localInertiaDiagonal=[0.0, 0.0, 0.0],
                                  physicsClientId=c)
            elif (scale != 1.0 or i_scale != 1.0) and self._moves(j):
                info = pb.getDynamicsInfo(b, j, physicsClientId=c)
                pb.changeDynamics(b, j, mass=info[0] * scale,
                                  localInertiaDiagonal=[x * i_scale for x in info[2]],
                                  physicsClientId=c)
        self.links_without_inertial = tuple(sorted(no_inertial))

    def _moves(self, j: int) -> bool:
        """True if link j is carried by an arm joint (i.e. not welded to the base)."""
        while j >= 0:
            if j in self.joint_index:
                return True
            j = pb.getJointInfo(self.body, j, physicsClientId=self.client)[16]
        return False

    def _enable_torque_control(self) -> None:
        c, b = self.client, self.body
        coulomb = self._coulomb
        # Velocity motors are on by default and would fight the commanded torques: off, or,
        # for dry friction, a velocity motor at 0 rad/s limited to the Coulomb torque.
        pb.setJointMotorControlArray(b, self.joint_index, pb.VELOCITY_CONTROL,
                                     targetVelocities=[0.0] * len(self.joint_index),
                                     forces=coulomb.tolist(), physicsClientId=c)
        if self.held_index:  # locked joints: a stiff position motor where the model holds them
            pb.setJointMotorControlArray(b, self.held_index, pb.POSITION_CONTROL,
                                         targetPositions=self._held_q,
                                         forces=[1e4] * len(self.held_index),
                                         positionGains=[1.0] * len(self.held_index),
                                         physicsClientId=c)

    # state ------------------------------------------------------------------------------------
    def reset(self, q: np.ndarray, dq: np.ndarray | None = None) -> None:
        """Teleport to (q, q̇) [rad, rad/s]; held joints to where the model holds them, at
        rest."""
        dq = np.zeros(self.model.n) if dq is None else dq
        for j, qi, vi in zip(self.joint_index, q, dq, strict=True):
            pb.resetJointState(self.body, j, float(qi), float(vi), physicsClientId=self.client)
        for j, qj in zip(self.held_index, self._held_q, strict=True):
            pb.resetJointState(self.body, j, qj, 0.0, physicsClientId=self.client)

    def state(self) -> tuple[np.ndarray, np.ndarray]:
        """True (q, q̇) of the arm joints, (n,) each [rad, rad/s]."""
        states = pb.getJointStates(self.body, self.joint_index, physicsClientId=self.client)
        return np.array([s[0] for s in states]), np.array([s[1] for s in states])

    @property
    def has_friction(self) -> bool:
        return self._has_friction

    def viscous_friction(self, dq: np.ndarray) -> np.ndarray:
        """The explicit part of the friction torque, b q̇ [Nm] (opposes motion when subtracted)."""
        return self._viscous * dq

    def coulomb_friction(self) -> np.ndarray:
        """The dry friction torque [Nm] that opposed motion during the last step (PyBullet's
        velocity-motor torque, sign flipped: the arm received −this)."""
        if not self._has_coulomb:
            return self._no_friction
        states = pb.getJointStates(self.body, self.joint_index, physicsClientId=self.client)
        return -np.array([s[3] for s in states])

    # one step ---------------------------------------------------------------------------------
    def link_pose(self, link: str) -> tuple[np.ndarray, np.ndarray]:
        """World position (3,) and rotation matrix (3, 3) of `link`'s URDF frame (not its CoM)."""
        j = self.link_index[link]
        if j < 0:
            pos, orn = pb.getBasePositionAndOrientation(self.body, physicsClientId=self.client)
        else:
            ls = pb.getLinkState(self.body, j, computeForwardKinematics=True,
                                 physicsClientId=self.client)
            pos, orn = ls[4], ls[5]  # worldLinkFrame (URDF frame); [0], [1] are the CoM frame
        R = np.array(pb.getMatrixFromQuaternion(orn)).reshape(3, 3)  # quaternion xyzw
        return np.array(pos), R

    def apply_force(self, link: str, point_world: np.ndarray, force_world: np.ndarray) -> None:
        """Force [N] ON the robot at a world point [m] of `link`, for the next step only."""
        pb.applyExternalForce(self.body, self.link_index[link], force_world.tolist(),
                              point_world.tolist(), pb.WORLD_FRAME, physicsClientId=self.client)

    def apply_torque(self, link: str, torque_world: np.ndarray) -> None:
        """Pure moment [Nm] ON `link`, world axes, for the next step only."""
        pb.applyExternalTorque(self.body, self.link_index[link], torque_world.tolist(),
                               pb.WORLD_FRAME, physicsClientId=self.client)

    def step(self, tau: np.ndarray) -> None:
        """Apply joint torques `tau` (n,) [Nm] for one step dt (dry friction, if any, acts
        on top through the velocity motors)."""
        pb.setJointMotorControlArray(self.body, self.joint_index, pb.TORQUE_CONTROL,
                                     forces=tau.tolist(), physicsClientId=self.client)
        pb.stepSimulation(physicsClientId=self.client)

    # PyBullet's own dynamics (the independent reference in tests) --------------------------------
    def _full(self, x: np.ndarray) -> list[float]:
        full = [0.0] * len(self._dof_index)
        for k, i in enumerate(self._arm_in_dof):
            full[i] = float(x[k])
        return full

    def pb_mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """PyBullet's M(q) restricted to the arm joints, (n, n)."""
        M = np.array(pb.calculateMassMatrix(self.body, self._full(q), physicsClientId=self.client))
        return M[np.ix_(self._arm_in_dof, self._arm_in_dof)]

    def pb_inverse_dynamics(self, q: np.ndarray, dq: np.ndarray, ddq: np.ndarray) -> np.ndarray:
        """PyBullet's τ = M q̈ + C q̇ + g for the arm joints (held joints at rest), (n,)."""
        tau = pb.calculateInverseDynamics(self.body, self._full(q), self._full(dq),
                                          self._full(ddq), physicsClientId=self.client)
        return np.asarray(tau)[self._arm_in_dof]

    def close(self) -> None:
        if self.client is not None and pb.isConnected(self.client):
            pb.disconnect(self.client)
        self.client = None

    def __del__(self) -> None:
        with contextlib.suppress(Exception):
            self.close()


def load_robot(name_or_urdf: str = "iiwa", ee_frame: str | None = None,
               locked_joints: tuple[str, ...] = ()) -> tuple[RobotSpec, RobotModel]:
    """Spec and detector model of a preset ('iiwa', 'panda') or of a URDF path + ee frame."""
    spec = robot_spec(name_or_urdf, ee_frame, locked_joints)
    model = RobotModel.from_urdf(spec.urdf_path(), spec.ee_frame, spec.locked_joints)
    model.name = spec.name
    return spec, model
