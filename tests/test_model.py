"""RobotModel against independent references: PyBullet, finite differences, a hand-derived arm.

Tolerances, with the maxima measured on 100 seeded configurations (iiwa / Panda):
- M, g, C q̇ + g, full inverse dynamics vs PyBullet: atol 1e-8 [kg m², Nm]; measured ≤ 5e-14.
  (DESIGN §2's ~1e-3 Nm is for the simulated robot; on the bare URDF the libraries agree to
  rounding.)
- Jacobians vs PyBullet (linear, angular, point): atol 1e-8; measured ≤ 8e-16.
- Link poses vs getLinkState: atol 1e-6; measured ≤ 3e-7 (single-precision quaternions).
- Central finite differences, h = 1e-6: atol 1e-7; measured ≤ 1.3e-9 (Ṁ), ≤ 3e-10 (Jacobians).
- Hand-derived planar arm: atol 1e-12; measured ≤ 4e-15.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from detector.errors import InputError, ModelError, NullguardError
from detector.model import RobotModel

pytestmark = pytest.mark.parallel  # offline: scripts/test.sh runs it on every core

pb = pytest.importorskip("pybullet")

N_CONFIGS = 100
TOL_DYN = 1e-8  # [kg m²] / [Nm]
TOL_JAC = 1e-8  # [m/rad], [rad/rad]
TOL_POSE = 1e-6  # [m], rotation-matrix entries
TOL_FD = 1e-7
H_FD = 1e-6
GRAVITY = 9.81  # Pinocchio's default |g|; PyBullet is given the same below


def _floats(a: object) -> list[float]:
    """PyBullet's dynamics calls segfault on numpy arrays: plain lists of floats only."""
    return [float(x) for x in np.ravel(np.asarray(a, dtype=float))]


def _rot(quat_xyzw: object) -> np.ndarray:
    return np.array(pb.getMatrixFromQuaternion(quat_xyzw)).reshape(3, 3)


@dataclass
class Bullet:
    """One robot loaded twice: in Pinocchio (the model under test) and in PyBullet."""

    model: RobotModel
    client: int
    body: int
    movable: list[int]  # PyBullet joint indices that have a DOF (arm first, then fingers)
    link_index: dict[str, int]  # URDF link name -> PyBullet link index

    def full(self, x: np.ndarray) -> list[float]:
        """An arm vector padded with zeros for the locked (finger) joints PyBullet still has."""
        return _floats(np.concatenate([x, np.zeros(len(self.movable) - self.model.n)]))

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        M = np.array(pb.calculateMassMatrix(self.body, self.full(q), physicsClientId=self.client))
        return M[: self.model.n, : self.model.n]

    def inverse_dynamics(self, q: np.ndarray, dq: np.ndarray, ddq: np.ndarray) -> np.ndarray:
        tau = pb.calculateInverseDynamics(self.body, self.full(q), self.full(dq), self.full(ddq),
                                          physicsClientId=self.client)
        return np.array(tau)[: self.model.n]

    def set_state(self, q: np.ndarray, dq: np.ndarray | None = None) -> None:
        qf = self.full(q)
        dqf = self.full(np.zeros(self.model.n) if dq is None else dq)
        for i, j in enumerate(self.movable):
            pb.resetJointState(self.body, j, qf[i], dqf[i], physicsClientId=self.client)

    def point_jacobian(self, q: np.ndarray, link: str, point_link: np.ndarray) -> np.ndarray:
        """(6, n) Jacobian of a point given in the URDF frame of `link`, world axes.

        calculateJacobian's localPosition is the point's offset from the URDF link-frame origin
        expressed in the axes of the link's inertial frame (PyBullet's own link frame), i.e.
        R_link_inertialᵀ p_link; verified against getLinkState's COM velocity in
        `test_pybullet_jacobian_convention`.
        """
        idx = self.link_index[link]
        R_link_inertial = _rot(pb.getDynamicsInfo(self.body, idx, physicsClientId=self.client)[4])
        local = R_link_inertial.T @ np.asarray(point_link, dtype=float)
        zeros = [0.0] * len(self.movable)
        lin, ang = pb.calculateJacobian(self.body, idx, _floats(local), self.full(q), zeros, zeros,
                                        physicsClientId=self.client)
        return np.vstack([np.array(lin), np.array(ang)])[:, : self.model.n]

    def link_pose(self, q: np.ndarray, link: str) -> np.ndarray:
        self.set_state(q)
        state = pb.getLinkState(self.body, self.link_index[link], computeForwardKinematics=1,
                                physicsClientId=self.client)
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = _rot(state[5]), state[4]  # URDF link frame, not the inertial one
        return T


def _load_bullet(model: RobotModel, urdf: Path | None = None) -> Bullet:
    client = pb.connect(pb.DIRECT)
    pb.setGravity(0.0, 0.0, -GRAVITY, physicsClientId=client)
    # Without URDF_USE_INERTIA_FROM_FILE PyBullet recomputes inertias from collision shapes.
    body = pb.loadURDF(str(urdf or model.urdf_path), useFixedBase=True,
                       flags=pb.URDF_USE_INERTIA_FROM_FILE, physicsClientId=client)
    movable, link_index = [], {}
    for j in range(pb.getNumJoints(body, physicsClientId=client)):
        info = pb.getJointInfo(body, j, physicsClientId=client)
        link_index[info[12].decode()] = j
        if info[2] != pb.JOINT_FIXED:
            movable.append(j)
        # Damping plays no part in calculateInverseDynamics (see test below); zeroed anyway so
        # the comparison does not depend on it.
        pb.changeDynamics(body, j, linearDamping=0.0, angularDamping=0.0, jointDamping=0.0,
                          physicsClientId=client)
    names = [pb.getJointInfo(body, j, physicsClientId=client)[1].decode() for j in movable]
    assert tuple(names[: model.n]) == model.joint_names  # same joint order on both sides
    return Bullet(model, client, body, movable, link_index)


@pytest.fixture(scope="module", params=("iiwa", "panda"))
def bullet(request: pytest.FixtureRequest):
    b = _load_bullet(RobotModel.preset(request.param))
    yield b
    pb.disconnect(b.client)


def _configs(model: RobotModel, seed: int, k: int = N_CONFIGS):
    rng = np.random.default_rng(seed)
    for _ in range(k):
        yield model.random_configuration(rng), rng.normal(size=model.n), rng.normal(size=model.n)


# --- PyBullet --------------------------------------------------------------------------------

def test_random_configurations_within_limits(bullet: Bullet) -> None:
    m = bullet.model
    for q, _, _ in _configs(m, 0):
        assert np.all(q >= m.lower) and np.all(q <= m.upper)
    assert np.all(np.isfinite(m.lower)) and np.all(m.upper > m.lower)


def test_dynamics_match_pybullet(bullet: Bullet) -> None:
    m = bullet.model
    for q, dq, ddq in _configs(m, 1):
        M = m.mass_matrix(q)
        g = m.gravity(q)
        C = m.coriolis_matrix(q, dq)
        np.testing.assert_allclose(M, bullet.mass_matrix(q), rtol=0, atol=TOL_DYN)
        np.testing.assert_allclose(g, bullet.inverse_dynamics(q, 0 * dq, 0 * dq), rtol=0,
                                   atol=TOL_DYN)
        np.testing.assert_allclose(C @ dq + g, bullet.inverse_dynamics(q, dq, 0 * dq), rtol=0,
                                   atol=TOL_DYN)
        np.testing.assert_allclose(M @ ddq + C @ dq + g, bullet.inverse_dynamics(q, dq, ddq),
                                   rtol=0, atol=TOL_DYN)
        np.testing.assert_allclose(m.inverse_dynamics(q, dq, ddq),
                                   bullet.inverse_dynamics(q, dq, ddq), rtol=0, atol=TOL_DYN)


def test_gravity_is_not_trivially_zero(bullet: Bullet) -> None:
    """Guards the comparison above: both sides really have gravity and velocity terms."""
    m = bullet.model
    q, dq, _ = next(_configs(m, 2))
    assert np.abs(m.gravity(q)).max() > 1.0  # [Nm]
    assert np.abs(m.coriolis_matrix(q, 3 * dq) @ (3 * dq)).max() > 0.1


def test_pybullet_inverse_dynamics_has_no_damping_term() -> None:
    """The iiwa URDF declares joint damping 0.5 and PyBullet adds link damping 0.04 by
    default: calculateInverseDynamics ignores both, so zeroing them changes nothing."""
    m = RobotModel.preset("iiwa")
    client = pb.connect(pb.DIRECT)
    try:
        pb.setGravity(0.0, 0.0, -GRAVITY, physicsClientId=client)
        body = pb.loadURDF(str(m.urdf_path), useFixedBase=True,
                           flags=pb.URDF_USE_INERTIA_FROM_FILE, physicsClientId=client)
        assert pb.getJointInfo(body, 0, physicsClientId=client)[6] == pytest.approx(0.5)
        samples = list(_configs(m, 3, 10))
        before = [pb.calculateInverseDynamics(body, _floats(q), _floats(dq), _floats(ddq),
                                              physicsClientId=client) for q, dq, ddq in samples]
        for j in range(m.n):
            pb.changeDynamics(body, j, linearDamping=0.0, angularDamping=0.0, jointDamping=0.0,
                              physicsClientId=client)
        after = [pb.calculateInverseDynamics(body, _floats(q), _floats(dq), _floats(ddq),
                                             physicsClientId=client) for q, dq, ddq in samples]
        np.testing.assert_array_equal(np.array(before), np.array(after))
        for (q, dq, ddq), tau in zip(samples, before, strict=True):
            np.testing.assert_allclose(tau, m.inverse_dynamics(q, dq, ddq), rtol=0, atol=TOL_DYN)
    finally:
        pb.disconnect(client)


def test_jacobians_match_pybullet(bullet: Bullet) -> None:
    m = bullet.model
    links = [name for name in m.link_names if name in bullet.link_index
             and m.model.frames[m.frame_id(name)].parentJoint > 0]
    assert m.ee_frame in links and len(links) >= m.n
    rng = np.random.default_rng(4)
    for q, _, _ in _configs(m, 5):
        for link in links:
            # At the link-frame origin: the whole 6 x n frame Jacobian.
            np.testing.assert_allclose(m.frame_jacobian(q, link),
                                       bullet.point_jacobian(q, link, np.zeros(3)),
                                       rtol=0, atol=TOL_JAC, err_msg=link)
            # At a point fixed in the link (a collision point): the 3 x n point Jacobian.
            p = rng.uniform(-0.15, 0.15, size=3)
            J_ref = bullet.point_jacobian(q, link, p)
            np.testing.assert_allclose(m.point_jacobian(q, link, p), J_ref[:3], rtol=0,
                                       atol=TOL_JAC, err_msg=link)
        np.testing.assert_allclose(m.frame_jacobian(q), m.frame_jacobian(q, m.ee_frame), atol=0)


def test_frame_poses_match_pybullet(bullet: Bullet) -> None:
    m = bullet.model
    for q, _, _ in _configs(m, 6, 20):
        for link in (m.ee_frame, m.link_names[3]):
            np.testing.assert_allclose(m.frame_pose(q, link), bullet.link_pose(q, link), rtol=0,
                                       atol=TOL_POSE, err_msg=link)


_ROTATED_INERTIA_URDF = """<robot name="rotated_inertia">
  <link name="base"/>
  <joint name="j1" type="revolute"><parent link="base"/><child link="l1"/>
    <origin xyz="0 0 0.1" rpy="0.3 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-3" upper="3" effort="10" velocity="1"/></joint>
  <link name="l1"><inertial><origin xyz="0.1 0.05 0.2" rpy="0.4 -0.7 1.1"/><mass value="2"/>
    <inertia ixx="0.02" iyy="0.05" izz="0.04" ixy="0" ixz="0" iyz="0"/></inertial></link>
  <joint name="j2" type="revolute"><parent link="l1"/><child link="l2"/>
    <origin xyz="0.3 0 0.1" rpy="0 0.5 0"/><axis xyz="0 1 0"/>
    <limit lower="-3" upper="3" effort="10" velocity="1"/></joint>
  <link name="l2"><inertial><origin xyz="0.2 -0.05 0.02" rpy="-0.9 0.2 0.6"/><mass value="1.5"/>
    <inertia ixx="0.02" iyy="0.04" izz="0.03" ixy="0" ixz="0" iyz="0"/></inertial></link>
</robot>
"""


def test_pybullet_jacobian_convention(tmp_path: Path) -> None:
    """The localPosition conversion used above, pinned down where it matters: a link whose
    inertial frame is both offset and rotated (the presets' inertial frames are unrotated).

    PyBullet-internal check (no Pinocchio): with localPosition = R_link_inertialᵀ p_com, J q̇
    equals the COM velocity that getLinkState reports. Then the same conversion matches
    Pinocchio at arbitrary points, and the naive readings of the docs do not.
    """
    path = tmp_path / "rotated_inertia.urdf"
    path.write_text(_ROTATED_INERTIA_URDF)
    m = RobotModel.from_urdf(path, "l2")
    b = _load_bullet(m, path)
    try:
        rng = np.random.default_rng(7)
        for q, dq, ddq in _configs(m, 8, 20):
            b.set_state(q, dq)
            for link in ("l1", "l2"):
                idx = b.link_index[link]
                info = pb.getDynamicsInfo(b.body, idx, physicsClientId=b.client)
                p_com_link, R_link_inertial = np.array(info[3]), _rot(info[4])
                assert not np.allclose(R_link_inertial, np.eye(3))
                state = pb.getLinkState(b.body, idx, computeLinkVelocity=1,
                                        computeForwardKinematics=1, physicsClientId=b.client)
                J = b.point_jacobian(q, link, p_com_link)
                np.testing.assert_allclose(J[:3] @ dq, state[6], atol=1e-9)
                np.testing.assert_allclose(J[3:] @ dq, state[7], atol=1e-9)
                p = rng.uniform(-0.2, 0.2, size=3)
                np.testing.assert_allclose(m.point_jacobian(q, link, p),
                                           b.point_jacobian(q, link, p)[:3], atol=TOL_JAC)
                zeros = [0.0] * m.n
                naive, _ = pb.calculateJacobian(b.body, idx, _floats(p), _floats(q), zeros, zeros,
                                                physicsClientId=b.client)
                assert np.abs(np.array(naive) - m.point_jacobian(q, link, p)).max() > 1e-3
            np.testing.assert_allclose(m.mass_matrix(q), b.mass_matrix(q), atol=TOL_DYN)
            np.testing.assert_allclose(m.inverse_dynamics(q, dq, ddq),
                                       b.inverse_dynamics(q, dq, ddq), atol=TOL_DYN)
    finally:
        pb.disconnect(b.client)


# --- identities and finite differences -------------------------------------------------------

def test_mdot_equals_c_plus_ct(robot: RobotModel) -> None:
    h = H_FD
    for q, dq, _ in _configs(robot, 9):
        Mdot = (robot.mass_matrix(q + h * dq) - robot.mass_matrix(q - h * dq)) / (2 * h)
        C = robot.coriolis_matrix(q, dq)
        np.testing.assert_allclose(Mdot, C + C.T, rtol=0, atol=TOL_FD)
        # Ṁ − 2C skew-symmetric: no power from the velocity terms.
        assert abs(dq @ (Mdot - 2 * C) @ dq) < 1e-6
        np.testing.assert_allclose(C @ dq + robot.gravity(q),
                                   robot.inverse_dynamics(q, dq, np.zeros(robot.n)),
                                   rtol=0, atol=1e-10)


def test_coriolis_is_quadratic_in_velocity(robot: RobotModel) -> None:
    for q, dq, _ in _configs(robot, 10, 20):
        np.testing.assert_allclose(robot.coriolis_matrix(q, 2.5 * dq),
                                   2.5 * robot.coriolis_matrix(q, dq), rtol=0, atol=1e-10)
        np.testing.assert_allclose(robot.coriolis_matrix(q, np.zeros(robot.n)), 0.0, atol=0)


def test_point_jacobian_matches_finite_differences(robot: RobotModel) -> None:
    h = H_FD
    rng = np.random.default_rng(11)
    links = [robot.ee_frame, robot.link_names[2], robot.link_names[4]]
    for q, _, _ in _configs(robot, 12):
        link = links[rng.integers(len(links))]
        p = rng.uniform(-0.2, 0.2, size=3)
        J = robot.point_jacobian(q, link, p)
        J_fd = np.empty_like(J)
        for j, e in enumerate(np.eye(robot.n)):
            J_fd[:, j] = (robot.point_position(q + h * e, link, p)
                          - robot.point_position(q - h * e, link, p)) / (2 * h)
        np.testing.assert_allclose(J, J_fd, rtol=0, atol=TOL_FD, err_msg=link)


def _vee(S: np.ndarray) -> np.ndarray:
    return np.array([S[2, 1] - S[1, 2], S[0, 2] - S[2, 0], S[1, 0] - S[0, 1]]) / 2


def test_frame_jacobian_matches_finite_differences(robot: RobotModel) -> None:
    """Angular rows: ω = vee(Ṙ Rᵀ) (world axes); linear rows: the frame origin's velocity."""
    h = H_FD
    rng = np.random.default_rng(13)
    frames = [robot.ee_frame, robot.link_names[3], robot.joint_names[5]]  # body and joint frames
    for q, _, _ in _configs(robot, 14):
        frame = frames[rng.integers(len(frames))]
        J = robot.frame_jacobian(q, frame)
        R = robot.frame_pose(q, frame)[:3, :3]
        J_fd = np.empty_like(J)
        for j, e in enumerate(np.eye(robot.n)):
            Tp, Tm = robot.frame_pose(q + h * e, frame), robot.frame_pose(q - h * e, frame)
            J_fd[:3, j] = (Tp[:3, 3] - Tm[:3, 3]) / (2 * h)
            J_fd[3:, j] = _vee((Tp[:3, :3] - Tm[:3, :3]) / (2 * h) @ R.T)
        np.testing.assert_allclose(J, J_fd, rtol=0, atol=TOL_FD, err_msg=frame)


def test_terms_equal_individual_calls(robot: RobotModel) -> None:
    for q, dq, _ in _configs(robot, 15):
        t = robot.terms(q, dq)
        M, C, g, J = (np.array(x) for x in t)  # copies: terms() returns reused buffers
        np.testing.assert_allclose(M, M.T, rtol=0, atol=0)
        assert np.all(np.linalg.eigvalsh(M) > 0)
        np.testing.assert_allclose(M, robot.mass_matrix(q), rtol=0, atol=1e-12)
        np.testing.assert_allclose(C, robot.coriolis_matrix(q, dq), rtol=0, atol=1e-12)
        np.testing.assert_allclose(g, robot.gravity(q), rtol=0, atol=1e-12)
        np.testing.assert_allclose(J, robot.frame_jacobian(q), rtol=0, atol=1e-12)
        assert J.shape == (6, robot.n) and C.shape == M.shape == (robot.n, robot.n)


def test_terms_refreshes_every_call(robot: RobotModel) -> None:
    """Guards against stale buffers: a second call at another state gives that state's terms."""
    (q1, dq1, _), (q2, dq2, _) = _configs(robot, 16, 2)
    robot.terms(q1, dq1)
    robot.mass_matrix(q1)  # other calls in between share the same pin.Data
    robot.frame_jacobian(q1, robot.link_names[2])
    t2 = robot.terms(q2, dq2)
    np.testing.assert_allclose(t2.M, robot.mass_matrix(q2), atol=1e-12)
    t2 = robot.terms(q2, dq2)
    np.testing.assert_allclose(t2.J, robot.frame_jacobian(q2), atol=1e-12)
    np.testing.assert_allclose(t2.C @ dq2 + t2.g, robot.inverse_dynamics(q2, dq2, 0 * dq2),
                               atol=1e-10)


# --- a hand-derived reference ----------------------------------------------------------------

# Three links in the vertical x-z plane, joints about y; link i has length L, COM at c along its
# x axis, mass m, and inertia I about its COM (Iyy is the one that matters).
_L = (0.4, 0.3, 0.2)
_C = (0.15, 0.12, 0.08)
_MASS = (2.0, 1.5, 0.7)
_IYY = (0.03, 0.02, 0.005)


def _planar_urdf(continuous: tuple[int, ...] = ()) -> str:
    """The planar arm; joints listed in `continuous` are URDF continuous joints."""
    parts = ['<robot name="planar3">', '<link name="base"/>']
    parent, x = "base", 0.0
    for i in range(3):
        kind = "continuous" if i in continuous else "revolute"
        parts.append(
            f'<joint name="q{i + 1}" type="{kind}"><parent link="{parent}"/>'
            f'<child link="link{i + 1}"/><origin xyz="{x} 0 0" rpy="0 0 0"/>'
            '<axis xyz="0 1 0"/><limit lower="-2.5" upper="2.5" effort="50" velocity="3"/>'
            '</joint>')
        parts.append(
            f'<link name="link{i + 1}"><inertial><origin xyz="{_C[i]} 0 0" rpy="0 0 0"/>'
            f'<mass value="{_MASS[i]}"/><inertia ixx="0.001" iyy="{_IYY[i]}" '
            f'izz="{_IYY[i]}" ixy="0" ixz="0" iyz="0"/></inertial></link>')
        parent, x = f"link{i + 1}", _L[i]
    parts.append('<joint name="tip_joint" type="fixed"><parent link="link3"/><child link="tip"/>'
                 f'<origin xyz="{_L[2]} 0 0"/></joint><link name="tip"/></robot>')
    return "\n".join(parts)


def _planar_reference(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """M and g of the planar arm by hand: a rotation +θ about y turns x toward −z, so the COM
    of link i sits at x = Σ_k<i L_k cos φ_k + c_i cos φ_i, z = −(Σ_k<i L_k sin φ_k + c_i sin φ_i),
    φ_i = θ_1 + … + θ_i; M = Σ m_i J_iᵀ J_i + I_i (Σ_j≤i e_j)(…)ᵀ, g = ∂/∂θ Σ m_i g z_i."""
    phi = np.cumsum(q)
    M = np.zeros((3, 3))
    g = np.zeros(3)
    for i in range(3):
        Jx, Jz = np.zeros(3), np.zeros(3)
        for j in range(i + 1):
            # d(x, z)/dθ_j: every segment k ≥ j up to the COM turns with θ_j.
            for k in range(j, i + 1):
                r = _C[i] if k == i else _L[k]
                Jx[j] -= r * math.sin(phi[k])
                Jz[j] -= r * math.cos(phi[k])
        Jw = np.array([1.0 if j <= i else 0.0 for j in range(3)])
        M += _MASS[i] * (np.outer(Jx, Jx) + np.outer(Jz, Jz)) + _IYY[i] * np.outer(Jw, Jw)
        g += _MASS[i] * GRAVITY * Jz
    return M, g


def test_planar_arm_matches_analytic_formula(tmp_path: Path) -> None:
    path = tmp_path / "planar3.urdf"
    path.write_text(_planar_urdf())
    m = RobotModel.from_urdf(path, "tip")
    assert m.n == 3 and m.joint_names == ("q1", "q2", "q3")
    np.testing.assert_allclose(m.upper, 2.5)
    # Straight out along x: g_1 = −Σ m_i g x_com,i (gravity pulls the arm toward −z,
    # which is a negative rotation about y), written out once by hand.
    x_com = (_C[0], _L[0] + _C[1], _L[0] + _L[1] + _C[2])
    assert m.gravity(np.zeros(3))[0] == pytest.approx(
        -GRAVITY * sum(mi * xi for mi, xi in zip(_MASS, x_com, strict=True)), abs=1e-12)
    for q, _, _ in _configs(m, 17):
        M_ref, g_ref = _planar_reference(q)
        np.testing.assert_allclose(m.mass_matrix(q), M_ref, rtol=0, atol=1e-12)
        np.testing.assert_allclose(m.gravity(q), g_ref, rtol=0, atol=1e-12)
        # The tip: planar forward kinematics and its Jacobian rows (y linear / x, z angular zero).
        phi = np.cumsum(q)
        tip = m.frame_pose(q, "tip")[:3, 3]
        np.testing.assert_allclose(tip, [np.dot(_L, np.cos(phi)), 0.0, -np.dot(_L, np.sin(phi))],
                                   atol=1e-12)
        J = m.frame_jacobian(q, "tip")
        np.testing.assert_allclose(J[[1, 3, 5]], 0.0, atol=1e-12)
        np.testing.assert_allclose(J[4], 1.0, atol=1e-12)


# --- bad input --------------------------------------------------------------------------------

def test_error_tree() -> None:
    assert issubclass(InputError, NullguardError) and issubclass(ModelError, NullguardError)
    assert issubclass(InputError, ValueError)


@pytest.mark.parametrize("bad, what", [
    (np.zeros(6), r"shape \(7,\), got \(6,\)"),
    (np.zeros(8), r"shape \(7,\), got \(8,\)"),
    (np.zeros((7, 1)), r"shape \(7,\), got \(7, 1\)"),
    (np.r_[np.zeros(6), np.nan], "NaN or inf"),
    (np.r_[np.inf, np.zeros(6)], "NaN or inf"),
    (["a"] * 7, "must be a vector of 7 numbers"),
])
def test_bad_vectors_raise_input_error(iiwa: RobotModel, bad, what: str) -> None:
    q = np.zeros(7)
    calls = {
        "q": [lambda x: iiwa.mass_matrix(x), lambda x: iiwa.gravity(x),
              lambda x: iiwa.frame_jacobian(x), lambda x: iiwa.frame_pose(x),
              lambda x: iiwa.point_jacobian(x, iiwa.ee_frame, np.zeros(3)),
              lambda x: iiwa.point_position(x, iiwa.ee_frame, np.zeros(3))],
        "dq": [lambda x: iiwa.coriolis_matrix(q, x), lambda x: iiwa.inverse_dynamics(q, x, q)],
        "ddq": [lambda x: iiwa.inverse_dynamics(q, q, x)],
    }
    for name, fns in calls.items():
        for fn in fns:
            with pytest.raises(NullguardError, match=what) as info:
                fn(bad)
            assert str(info.value).startswith(name), str(info.value)


@pytest.mark.parametrize("point", [np.zeros(2), ["x", 0, 0], [0.0, np.nan, 0.0], [np.inf, 0.0, 0.0]])
def test_bad_point_raises_input_error(iiwa: RobotModel, point) -> None:
    for fn in (iiwa.point_jacobian, iiwa.point_position):
        with pytest.raises(InputError, match="point_link must be 3 finite numbers"):
            fn(np.zeros(7), iiwa.ee_frame, point)


def test_unknown_frame(iiwa: RobotModel) -> None:
    for fn in (lambda: iiwa.frame_jacobian(np.zeros(7), "no_such_link"),
               lambda: iiwa.frame_pose(np.zeros(7), "no_such_link"),
               lambda: iiwa.point_jacobian(np.zeros(7), "no_such_link", np.zeros(3)),
               lambda: RobotModel.from_urdf(iiwa.urdf_path, "no_such_link")):
        with pytest.raises(ModelError, match=r"unknown frame 'no_such_link'.*lbr_iiwa_link_7"):
            fn()


def test_a_link_named_as_a_joint_is_the_link(tmp_path: Path, iiwa: RobotModel) -> None:
    """A link and a fixed joint of one name (Unitree's z1: gripperStator) name the link, as
    everywhere nullguard takes a link; Pinocchio's own lookup refuses the ambiguous name."""
    from conftest import iiwa_urdf_text

    text = iiwa_urdf_text().replace("</robot>", """
  <link name="tool"><inertial><mass value="0.2"/><origin xyz="0 0 0.05"/>
    <inertia ixx="1e-4" ixy="0" ixz="0" iyy="1e-4" iyz="0" izz="1e-4"/></inertial></link>
  <joint name="tool" type="fixed"><parent link="lbr_iiwa_link_7"/><child link="tool"/>
    <origin xyz="0 0 0.1" rpy="0 0 0"/></joint>
</robot>""")
    (tmp_path / "tool.urdf").write_text(text)
    m = RobotModel.from_urdf(tmp_path / "tool.urdf", "tool")
    q = m.random_configuration(np.random.default_rng(4))
    T7, T = iiwa.frame_pose(q, "lbr_iiwa_link_7"), m.frame_pose(q, "tool")
    np.testing.assert_allclose(T[:3, 3], T7[:3, 3] + 0.1 * T7[:3, 2], atol=1e-12)
    assert m.model.frames[m.frame_id("tool")].type == pin.FrameType.BODY
    np.testing.assert_allclose(m.point_jacobian(q, "tool", np.zeros(3)),
                               m.frame_jacobian(q, "tool")[:3], atol=1e-12)


def test_unknown_locked_joint(iiwa: RobotModel) -> None:
    with pytest.raises(ModelError, match=r"locked joints not in model\.urdf: \['finger'\]"):
        RobotModel.from_urdf(iiwa.urdf_path, iiwa.ee_frame, locked_joints=("finger",))


def test_unknown_preset() -> None:
    with pytest.raises(ModelError, match="unknown robot 'ur5'"):
        RobotModel.preset("ur5")


def test_missing_urdf(tmp_path: Path) -> None:
    with pytest.raises(ModelError, match=r"URDF not found: .*nope.urdf"):
        RobotModel.from_urdf(tmp_path / "nope.urdf", "tip")


@pytest.mark.parametrize("text", [
    "<robot name='x'><link name='a'>",  # truncated XML
    "this is not xml at all",
    "<robot name='x'><link name='a'/><joint name='j' type='revolute'><parent link='a'/>"
    "<child link='missing'/><axis xyz='0 0 1'/></joint></robot>",  # joint to an absent link
])
def test_unparsable_urdf(tmp_path: Path, text: str) -> None:
    path = tmp_path / "broken.urdf"
    path.write_text(text)
    with pytest.raises(ModelError, match=r"cannot parse URDF .*broken.urdf"):
        RobotModel.from_urdf(path, "a")


def test_a_revolute_joint_without_limit_is_named(tmp_path: Path) -> None:
    """urdfdom only says "joint xml is not initialized correctly"; the error names it."""
    path = tmp_path / "nolimit.urdf"
    path.write_text(_planar_urdf().replace(
        '<limit lower="-2.5" upper="2.5" effort="50" velocity="3"/></joint>', "</joint>", 2))
    with pytest.raises(ModelError, match=r"joints \['q1', 'q2'\] have no <limit>.*'continuous'"):
        RobotModel.from_urdf(path, "tip")


@pytest.mark.parametrize("joint_type, extra, dims", [
    ("floating", "", "nq=7, nv=6"),
    ("planar", "<axis xyz='0 0 1'/>", "nq=4, nv=3"),
])
def test_non_1dof_joint_is_rejected(tmp_path: Path, joint_type: str, extra: str,
                                    dims: str) -> None:
    path = tmp_path / f"{joint_type}.urdf"
    path.write_text(
        "<robot name='odd'><link name='base'/>"
        "<link name='arm'><inertial><mass value='1'/>"
        "<inertia ixx='0.01' iyy='0.01' izz='0.01' ixy='0' ixz='0' iyz='0'/></inertial></link>"
        f"<joint name='weird' type='{joint_type}'><parent link='base'/><child link='arm'/>"
        f"{extra}</joint></robot>")
    message = rf"joint 'weird' \(.*{dims}\) is not a 1-DOF.*locked_joints="
    with pytest.raises(ModelError, match=message):
        RobotModel.from_urdf(path, "arm")


def test_input_vectors_are_accepted_as_lists(iiwa: RobotModel) -> None:
    q = [0.1] * 7
    np.testing.assert_allclose(iiwa.mass_matrix(q), iiwa.mass_matrix(np.array(q)), atol=0)


def test_continuous_joints_are_angles(tmp_path: Path) -> None:
    """A URDF continuous joint (Pinocchio: cos θ, sin θ) is exposed as one angle θ, with
    infinite limits, and the dynamics equal the hand-derived planar arm's."""
    path = tmp_path / "planar3c.urdf"
    path.write_text(_planar_urdf(continuous=(0, 2)))
    m = RobotModel.from_urdf(path, "tip")
    assert m.n == 3 and m.model.nq == 5
    assert np.isinf(m.lower[0]) and np.isinf(m.upper[2]) and m.upper[1] == pytest.approx(2.5)
    rng = np.random.default_rng(4)
    for _ in range(20):
        q = m.random_configuration(rng) + np.array([4.0, 0.0, -5.0])  # beyond ±π is fine
        M_ref, g_ref = _planar_reference(q)
        np.testing.assert_allclose(m.mass_matrix(q), M_ref, atol=1e-12)
        np.testing.assert_allclose(m.gravity(q), g_ref, atol=1e-12)
        t = m.terms(q, np.ones(3))
        np.testing.assert_allclose(t.M, M_ref, atol=1e-12)
        np.testing.assert_allclose(t.J, m.frame_jacobian(q), atol=1e-12)
    # the detector runs on it too (its warm-up must not trip over the infinite limits)
    from detector import Detector, DetectorConfig, compile_kernels

    cfg = DetectorConfig(task_dims=("fx",))
    compile_kernels(m, cfg)
    res = Detector(m, cfg).step(0.0, np.array([4.0, 0.3, -5.0]), np.zeros(3), np.zeros(3))
    assert res.null_dim == 2 and np.isfinite(res.score)


# URDF mistakes a new user's arm had (edited copies of the iiwa's URDF) -------------------
J3_LIMIT = '<limit effort="300" lower="-2.96705972839" upper="2.96705972839" velocity="10"/>'
LINK3_MASS = '<mass value="3"/>'


def _edited(tmp_path: Path, old: str, new: str, name: str = "edited.urdf",
            after: str = '<joint name="lbr_iiwa_joint_3"') -> Path:
    """The iiwa's URDF with the first `old` after `after` replaced by `new`."""
    from conftest import iiwa_urdf_text

    text = iiwa_urdf_text()
    at = text.index(after)
    k = text.index(old, at)
    path = tmp_path / name
    path.write_text(text[:k] + new + text[k + len(old):])
    return path


def test_swapped_joint_limits_are_refused_naming_the_joint(tmp_path: Path) -> None:
    path = _edited(tmp_path, J3_LIMIT, J3_LIMIT.replace('lower="-', 'lower="').replace(
        'upper="', 'upper="-'))
    with pytest.raises(ModelError, match=r"joint 'lbr_iiwa_joint_3': its lower limit 2\.967.* "
                                         r"above its upper limit -2\.967"):
        RobotModel.from_urdf(path, "lbr_iiwa_link_7")


def test_a_limit_without_lower_and_upper_is_said_to_hold_the_joint(tmp_path: Path,
                                                                  caplog) -> None:
    """urdfdom reads it as [0, 0], without a word: the model says so."""
    path = _edited(tmp_path, J3_LIMIT, '<limit effort="300" velocity="10"/>')
    with caplog.at_level("WARNING", logger="nullguard.model"):
        m = RobotModel.from_urdf(path, "lbr_iiwa_link_7")
    assert m.lower[2] == m.upper[2] == 0.0
    assert "joint 'lbr_iiwa_joint_3' has no range of motion" in caplog.text, caplog.text
    caplog.clear()
    with caplog.at_level("WARNING", logger="nullguard.model"):
        RobotModel.preset("iiwa")
    assert "no range of motion" not in caplog.text


@pytest.mark.parametrize("mass", ["0", "4kg"])
def test_a_moving_link_without_mass_is_warned_of_by_the_detector(tmp_path: Path, caplog,
                                                                 mass: str) -> None:
    """A mass of 0, or one urdfdom cannot read (it then takes 0): the dynamics leave the link
    out, and a real arm's weight there reads as a collision that never ends."""
    from detector import Detector

    path = _edited(tmp_path, LINK3_MASS, f'<mass value="{mass}"/>')
    m = RobotModel.from_urdf(path, "lbr_iiwa_link_7")
    assert m.massless_links == ("lbr_iiwa_link_3",)
    with caplog.at_level("WARNING", logger="nullguard.detector"):
        Detector(m)
    assert "moving links of edited without mass in its URDF: ['lbr_iiwa_link_3']" \
        in caplog.text, caplog.text
    caplog.clear()
    with caplog.at_level("WARNING", logger="nullguard.detector"):
        Detector(RobotModel.preset("iiwa"))
    assert "without mass" not in caplog.text


def test_a_limit_without_effort_is_named(tmp_path: Path) -> None:
    path = _edited(tmp_path, J3_LIMIT, J3_LIMIT.replace('effort="300" ', ""))
    with pytest.raises(ModelError, match=r"the <limit> of joints \['lbr_iiwa_joint_3'\] lacks "
                                         r"effort= or velocity="):
        RobotModel.from_urdf(path, "lbr_iiwa_link_7")


@pytest.mark.parametrize("edit", [
    (LINK3_MASS, '<mass value="${link_mass}"/>'),  # urdfdom reads it (mass 0)
    ("</robot>", '<xacro:property name="link_mass" value="3"/></robot>'),
])
def test_an_unexpanded_xacro_file_is_refused_with_how_to_expand_it(tmp_path: Path,
                                                                    edit) -> None:
    """The iiwa's own URDF declares xmlns:xacro (xacro leaves it in what it expands): that
    alone is a URDF."""
    path = _edited(tmp_path, *edit, name="arm.urdf.xacro")
    with pytest.raises(ModelError, match=r"unexpanded xacro file.*xacro robot\.urdf\.xacro"):
        RobotModel.from_urdf(path, "lbr_iiwa_link_7")
    assert 'xmlns:xacro="http://www.ros.org/wiki/xacro"' in \
        RobotModel.preset("iiwa").urdf_path.read_text()
