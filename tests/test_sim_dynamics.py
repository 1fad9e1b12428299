"""The simulated arm against the detector's Pinocchio model, on real PyBullet.

Independent references: PyBullet's own mass matrix / inverse dynamics, and the motion PyBullet
produces in one step (semi-implicit Euler: q̇₁ = q̇₀ + dt·q̈₀, so q̈₀ = (q̇₁ − q̇₀)/dt exactly).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
from conftest import iiwa_urdf_text

from detector.errors import ConfigError, ModelError
from detector.model import RobotModel
from sim.robot import Mismatch, SimRobot, load_robot

pytestmark = pytest.mark.parallel  # offline: scripts/test.sh runs it on every core

ROBOTS = ("iiwa", "panda")


@pytest.fixture(scope="module", params=ROBOTS)
def arm(request):
    spec, model = load_robot(request.param)
    robot = SimRobot(spec, model)
    yield spec, model, robot
    robot.close()


def _accel_from_one_step(robot: SimRobot, q, dq, tau) -> np.ndarray:
    robot.step(tau)
    _, dq1 = robot.state()
    return (dq1 - dq) / robot.dt


def test_mass_matrix_gravity_inverse_dynamics_match(arm):
    _spec, model, robot = arm
    rng = np.random.default_rng(7)
    for _ in range(10):
        q = model.random_configuration(rng)
        dq, ddq = rng.normal(size=model.n), rng.normal(size=model.n)
        np.testing.assert_allclose(robot.pb_mass_matrix(q), model.mass_matrix(q), atol=1e-9)
        np.testing.assert_allclose(robot.pb_inverse_dynamics(q, 0 * dq, 0 * ddq),
                                   model.gravity(q), atol=1e-9)
        np.testing.assert_allclose(robot.pb_inverse_dynamics(q, dq, ddq),
                                   model.inverse_dynamics(q, dq, ddq), atol=1e-8)


def test_forward_dynamics_in_motion_match(arm):
    """PyBullet's acceleration under torque, with velocity, equals M⁻¹(τ − C q̇ − g)."""
    _spec, model, robot = arm
    rng = np.random.default_rng(3)
    tol = 1e-6 if model.name == "iiwa" else 1e-3  # Panda: the held fingers' motor (≈1.5e-4)
    for _ in range(5):
        q = model.random_configuration(rng)
        dq = rng.uniform(-0.5, 0.5, model.n)
        tau = rng.uniform(-0.2, 0.2, model.n) * model.effort_limit
        robot.reset(q, dq)
        ddq = _accel_from_one_step(robot, q, dq, tau)
        expected = np.linalg.solve(model.mass_matrix(q),
                                   tau - model.coriolis_matrix(q, dq) @ dq - model.gravity(q))
        np.testing.assert_allclose(model.mass_matrix(q) @ ddq,
                                   model.mass_matrix(q) @ expected, atol=tol)


def test_collision_force_gives_Jc_transpose_Fc(arm):
    """A force at a point of a link (link frame) produces τ = J_cᵀ F_c from the model."""
    _spec, model, robot = arm
    rng = np.random.default_rng(11)
    tol = 1e-5 if model.name == "iiwa" else 1e-3
    links = [name for name in model.link_names[1:] if name in robot.link_index][:8]
    for link in links:
        q = model.random_configuration(rng)
        robot.reset(q)
        p_link = rng.uniform(-0.08, 0.08, 3)
        F = rng.uniform(-40, 40, 3)
        pos, R = robot.link_pose(link)
        p_world = pos + R @ p_link
        np.testing.assert_allclose(p_world, model.point_position(q, link, p_link), atol=1e-6)
        g = model.gravity(q)
        robot.apply_force(link, p_world, F)
        ddq = _accel_from_one_step(robot, q, np.zeros(model.n), g)
        tau_meas = model.mass_matrix(q) @ ddq  # = τ_ext at rest with τ = g
        np.testing.assert_allclose(tau_meas, model.point_jacobian(q, link, p_link).T @ F,
                                   atol=tol, err_msg=link)


def test_end_effector_wrench_gives_Je_transpose_Fe(arm):
    """Force at the EE frame origin + world moment produce J_eᵀ F_e (force, then moment)."""
    _spec, model, robot = arm
    rng = np.random.default_rng(5)
    tol = 1e-5 if model.name == "iiwa" else 1e-3
    for _ in range(4):
        q = model.random_configuration(rng)
        robot.reset(q)
        F_e = np.concatenate([rng.uniform(-50, 50, 3), rng.uniform(-5, 5, 3)])
        pos, _ = robot.link_pose(model.ee_frame)
        robot.apply_force(model.ee_frame, pos, F_e[:3])
        robot.apply_torque(model.ee_frame, F_e[3:])
        ddq = _accel_from_one_step(robot, q, np.zeros(model.n), model.gravity(q))
        np.testing.assert_allclose(model.mass_matrix(q) @ ddq,
                                   model.frame_jacobian(q).T @ F_e, atol=tol)


def test_external_forces_are_cleared_after_a_step(arm):
    _spec, model, robot = arm
    q = model.random_configuration(np.random.default_rng(1))
    robot.reset(q)
    link = model.link_names[3]
    pos, _ = robot.link_pose(link)
    robot.apply_force(link, pos, np.array([0.0, 50.0, 0.0]))
    robot.step(model.gravity(q))
    q1, _dq1 = robot.state()
    robot.reset(q1, np.zeros(model.n))
    ddq = _accel_from_one_step(robot, q1, np.zeros(model.n), model.gravity(q1))
    assert np.abs(model.mass_matrix(q1) @ ddq).max() < 2e-3


def test_panda_fingers_are_held():
    spec, model = load_robot("panda")
    robot = SimRobot(spec, model)
    import pybullet as pb

    q = model.random_configuration(np.random.default_rng(2))
    robot.reset(q)
    for _ in range(300):
        robot.step(model.gravity(robot.state()[0]))
    fingers = [pb.getJointState(robot.body, j, physicsClientId=robot.client)[0]
               for j in robot.held_index]
    robot.close()
    assert len(fingers) == 2
    np.testing.assert_allclose(fingers, 0.0, atol=1e-4)


def test_a_locked_joint_whose_range_excludes_0_is_held_at_its_nearest_limit(tmp_path):
    """A finger whose limits are [0.01, 0.04] m: the model and the simulator held it at 0,
    outside its range; both now hold it at 0.01, and the reduced model's gravity is the full
    model's there."""
    import pybullet as pb

    text = iiwa_urdf_text().replace("</robot>", """
  <link name="finger"><inertial><mass value="0.5"/><origin xyz="0 0 0.02"/>
    <inertia ixx="1e-4" ixy="0" ixz="0" iyy="1e-4" iyz="0" izz="1e-4"/></inertial></link>
  <joint name="finger_joint" type="prismatic"><parent link="lbr_iiwa_link_7"/>
    <child link="finger"/><origin xyz="0 0 0.1"/><axis xyz="1 0 0"/>
    <limit lower="0.01" upper="0.04" effort="20" velocity="0.1"/></joint>
</robot>""")
    (tmp_path / "gripper.urdf").write_text(text)
    spec, model = load_robot(str(tmp_path / "gripper.urdf"), "lbr_iiwa_link_7",
                             ("finger_joint",))
    assert model.locked_positions == {"finger_joint": 0.01}
    full = RobotModel.from_urdf(tmp_path / "gripper.urdf", "lbr_iiwa_link_7")
    q = model.random_configuration(np.random.default_rng(5))
    np.testing.assert_allclose(model.gravity(q), full.gravity(np.r_[q, 0.01])[:7], atol=1e-9)
    assert RobotModel.preset("panda").locked_positions == {
        "panda_finger_joint1": 0.0, "panda_finger_joint2": 0.0}  # 0 is in their range
    robot = SimRobot(spec, model)
    try:
        robot.reset(q)
        for _ in range(300):
            robot.step(model.gravity(robot.state()[0]))
        held = pb.getJointState(robot.body, robot.held_index[0], physicsClientId=robot.client)
    finally:
        robot.close()
    assert held[0] == pytest.approx(0.01, abs=1e-4)


def test_links_without_inertial_are_reconciled(tmp_path):
    """A tool link with no <inertial> (PyBullet would give it 1 kg) is massless on both sides."""
    text = iiwa_urdf_text()
    tool = ('<link name="tool"/>\n<joint name="tool_joint" type="fixed">'
            '<parent link="lbr_iiwa_link_7"/><child link="tool"/>'
            '<origin xyz="0 0 0.15"/></joint>\n</robot>')
    text = text.replace("</robot>", tool)
    urdf = tmp_path / "iiwa_tool.urdf"
    urdf.write_text(text)
    spec2, model = load_robot(str(urdf), ee_frame="tool")
    robot = SimRobot(spec2, model)
    assert "tool" in robot.links_without_inertial
    _assert_pybullet_matches_model(robot, model)
    robot.close()
    # the same URDF from a scenario file, by a path relative to that file
    from sim.runner import run_scenario
    from sim.scenario import load_scenario

    sc_file = tmp_path / "tool.toml"
    sc_file.write_text('duration_s = 0.05\n[robot]\nurdf = "iiwa_tool.urdf"\nee_frame = "tool"\n'
                       '[trajectory]\nwaypoints = [[0, 10, 0, -30, 0, 20, 0]]\n'
                       '[wrench]\nkind = "constant"\nwrench = [0, 0, -10, 0, 0, 0]\n')
    rec = run_scenario(load_scenario(sc_file))
    assert rec.metadata["ee_frame"] == "tool" and rec.metadata["robot"] == "iiwa_tool"
    assert "tool" in rec.metadata["links_without_inertial"]
    np.testing.assert_allclose(rec.tau_e[10], model.frame_jacobian(rec.q_true[10]).T
                               @ rec.F_e[10])


def test_mass_mismatch_changes_the_simulated_arm():
    spec, model = load_robot("iiwa")
    robot = SimRobot(spec, model, mismatch=Mismatch(mass_scale=0.1))
    q = model.random_configuration(np.random.default_rng(4))
    np.testing.assert_allclose(robot.pb_mass_matrix(q), 1.1 * model.mass_matrix(q), rtol=1e-9,
                               atol=1e-12)
    np.testing.assert_allclose(robot.pb_inverse_dynamics(q, 0 * q, 0 * q),
                               1.1 * model.gravity(q), rtol=1e-9, atol=1e-9)
    robot.close()
    with pytest.raises(ConfigError, match="mass_scale"):
        SimRobot(spec, model, mismatch=Mismatch(mass_scale=-1.0))
    # inertia only: gravity unchanged, M changed
    robot = SimRobot(spec, model, mismatch=Mismatch(inertia_scale=0.5))
    np.testing.assert_allclose(robot.pb_inverse_dynamics(q, 0 * q, 0 * q), model.gravity(q),
                               atol=1e-9)
    assert np.abs(robot.pb_mass_matrix(q) - model.mass_matrix(q)).max() > 1e-3
    robot.close()


def test_model_preset_matches_sim_model():
    """The detector's preset and the sim's model of the same robot are the same dynamics."""
    rng = np.random.default_rng(9)
    for name in ROBOTS:
        preset = RobotModel.preset(name)
        _spec, model = load_robot(name)
        q = preset.random_configuration(rng)
        assert preset.joint_names == model.joint_names
        np.testing.assert_allclose(preset.mass_matrix(q), model.mass_matrix(q), atol=1e-12)


def test_a_prismatic_joint_is_in_metres_and_a_joint_without_effort_limit_needs_a_range(
        tmp_path, capsys):
    """The iiwa with joint 3 prismatic and joint 7 continuous without <limit>: a scenario in
    degrees moves the prismatic joint in metres (it was scaled by π/180 too); the sensors'
    default range, the URDF effort limits, has none for joint 7, which the error names (it
    was a broadcast message about a torque_range the user never set)."""
    from sim.runner import run_scenario
    from sim.scenario import load_scenario

    text = iiwa_urdf_text()
    text, n3 = re.subn(r'(<joint name="lbr_iiwa_joint_3" type=)"revolute"(.*?)<limit [^>]*/>',
                       r'\1"prismatic"\2<limit effort="1000" lower="-0.1" upper="0.1" '
                       r'velocity="1"/>', text, count=1, flags=re.S)
    text, n7 = re.subn(r'(<joint name="lbr_iiwa_joint_7" type=)"revolute"(.*?)<limit [^>]*/>',
                       r'\1"continuous"\2', text, count=1, flags=re.S)
    assert n3 == n7 == 1
    (tmp_path / "arm.urdf").write_text(text)
    scenario = ('duration_s = 1.0\n[robot]\nurdf = "arm.urdf"\nee_frame = "lbr_iiwa_link_7"\n'
                '[trajectory]\nunits = "deg"\nsegment_s = 0.5\n'
                'waypoints = [[0, 10, 0, -30, 0, 20, 0], [0, 10, 0.05, -30, 0, 20, 90]]\n')
    (tmp_path / "arm.toml").write_text(scenario)
    with pytest.raises(ConfigError, match=r"joint\(s\) \['lbr_iiwa_joint_7'\] no effort limit.*"
                                          r"set sensors.torque_range"):
        run_scenario(load_scenario(tmp_path / "arm.toml"))
    (tmp_path / "arm.toml").write_text(
        scenario + "[sensors]\ntorque_range = [176, 176, 110, 110, 110, 40, 40]\n")
    rec = run_scenario(load_scenario(tmp_path / "arm.toml"))
    assert rec.q_des[-1, 2] == 0.05  # metres, not 0.05°
    assert rec.q_true[-1, 2] == pytest.approx(0.05, abs=2e-3)
    assert rec.q_true[-1, 6] == pytest.approx(np.pi / 2, abs=2e-2)
    assert rec.metadata["prismatic"] == [False, False, True, False, False, False, False]
    # `sim run` gives the prismatic joint's tracking error in mm, the others' in degrees
    from server.cli import main

    assert main(["sim", "run", "--scenario", str(tmp_path / "arm.toml"), "--quiet",
                 "--out", str(tmp_path / "arm.npz")]) == 0
    line = capsys.readouterr().out
    err = rec.tracking_error().max(axis=0)
    assert f"max tracking error {np.degrees(np.delete(err, 2)).max():.3f} deg, " \
        f"{err[2] * 1e3:.3f} mm (prismatic)" in line, line


def test_inertias_no_rigid_body_has_are_refused_naming_the_links():
    """pybullet_data's xArm6: the inertia tensors of link2 and link3 break the triangle
    inequality; PyBullet sets them to zero ("Bad inertia tensor properties") while the model
    keeps them, and the simulated external torque was off by 4 Nm on collision-free motion."""
    import pybullet_data

    urdf = Path(pybullet_data.getDataPath()) / "xarm" / "xarm6_robot.urdf"
    spec, model = load_robot(str(urdf), ee_frame="link6")
    with pytest.raises(ModelError, match=r"inertia tensors no rigid body has.*\['link2 "
                                         r"\(principal moments .*'link3 "):
        SimRobot(spec, model)


def test_a_moving_body_without_mass_is_named_by_its_link(tmp_path):
    text = iiwa_urdf_text()
    text, count = re.subn(r'(<link name="lbr_iiwa_link_5">\s*)<inertial>.*?</inertial>', r"\1",
                          text, count=1, flags=re.S)
    assert count == 1
    (tmp_path / "arm.urdf").write_text(text)
    spec2, model = load_robot(str(tmp_path / "arm.urdf"), ee_frame="lbr_iiwa_link_7")
    assert model.massless_links == ("lbr_iiwa_link_5",)  # it said the joint, lbr_iiwa_joint_5
    with pytest.raises(ModelError,
                       match=r"\['lbr_iiwa_link_5'\]; give each an <inertial> with a mass > 0"):
        SimRobot(spec2, model)


def test_a_urdf_whose_meshes_are_missing_is_simulated_without_them(tmp_path, caplog):
    """A real robot's URDF names meshes (package://, or files left behind) that do not
    resolve here; the dynamics need none. PyBullet refused to load it ("Cannot load URDF")."""
    spec, _ = load_robot("iiwa")
    text = spec.urdf_path().read_text()  # meshes/link_N.obj: beside the original only
    text = text.replace('filename="meshes/link_3.obj"', 'filename="package://iiwa/link_3.obj"')
    (tmp_path / "arm.urdf").write_text(text)
    spec2, model = load_robot(str(tmp_path / "arm.urdf"), ee_frame="lbr_iiwa_link_7")
    with caplog.at_level("WARNING", logger="sim.robot"):
        robot = SimRobot(spec2, model)
    assert "mesh file(s) not found (e.g. meshes/" in caplog.text
    _assert_pybullet_matches_model(robot, model)
    robot.close()


def test_package_meshes_are_found_in_a_folder_named_as_the_package(tmp_path, caplog):
    """package://<pkg>/path is <pkg>/path beside the URDF or above it, as a ROS package's
    layout has it: the panda preset's package://meshes/collision/link0.obj is its
    meshes/collision/link0.obj (every panda run warned 22 meshes not found)."""
    with caplog.at_level("WARNING", logger="sim.robot"):
        spec, model = load_robot("panda")
        SimRobot(spec, model).close()
        pkg = tmp_path / "cell_description"  # a package folder two levels above the URDF
        (pkg / "meshes").mkdir(parents=True)
        (pkg / "meshes" / "link_3.obj").write_bytes(
            (load_robot("iiwa")[0].urdf_path().parent / "meshes" / "link_3.obj").read_bytes())
        (tmp_path / "robots" / "urdf").mkdir(parents=True)
        urdf = tmp_path / "robots" / "urdf" / "arm.urdf"
        urdf.write_text(iiwa_urdf_text())
        from detector.resolve import mesh_file

        assert mesh_file(urdf, "package://cell_description/meshes/link_3.obj") == \
            pkg / "meshes" / "link_3.obj"
        assert mesh_file(urdf, "package://other/meshes/link_3.obj") is None
    assert "mesh file(s) not found" not in caplog.text


def _assert_pybullet_matches_model(robot: SimRobot, model: RobotModel) -> None:
    """The simulated arm's M(q) and g(q) are the model's, at random configurations."""
    rng = np.random.default_rng(0)
    for _ in range(3):
        q = model.random_configuration(rng)
        np.testing.assert_allclose(robot.pb_mass_matrix(q), model.mass_matrix(q), atol=1e-9)
        np.testing.assert_allclose(robot.pb_inverse_dynamics(q, 0 * q, 0 * q),
                                   model.gravity(q), atol=1e-9)
