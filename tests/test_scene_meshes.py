"""The 3D view's meshes: decimated to the triangle budget (`scene_faces`) and still the arm."""

from __future__ import annotations

import numpy as np
import pytest

from detector.robots import robot_spec
from server.scene import MIN_MESH_FACES, decimate, load_urdf

pytestmark = pytest.mark.parallel


@pytest.mark.parametrize("robot", ["iiwa", "panda"])
@pytest.mark.parametrize("budget", [3000, 6000])
def test_decimated_meshes_meet_the_budget_and_keep_their_shape(robot: str, budget: int):
    full = load_urdf(robot_spec(robot).urdf_path()).scene
    scene = load_urdf(robot_spec(robot).urdf_path()).scene
    before, after = decimate(scene, budget)
    assert before == sum(len(m.faces) for m in full.geometry.values()) > budget
    assert after == sum(len(m.faces) for m in scene.geometry.values())
    assert after < before / 2  # (the panda's 49 parts keep 200 each: above the budget)
    # each mesh gets its share; a small one keeps at least MIN_MESH_FACES (or all it had)
    assert after <= budget + MIN_MESH_FACES * len(scene.geometry)
    assert list(scene.geometry) == list(full.geometry)  # every part is still there
    for name, mesh in scene.geometry.items():
        original = full.geometry[name]
        # (the decimator reaches its target within a few faces; degenerate ones are dropped)
        assert len(mesh.faces) >= 0.95 * min(MIN_MESH_FACES, len(original.faces))
        assert len(mesh.nondegenerate_faces()) == len(mesh.faces)
        # the same place and size: bounding boxes within 3 % of the part's size (or 2 mm)
        tol = max(0.03 * float(np.max(original.extents)), 2e-3)
        np.testing.assert_allclose(mesh.bounds, original.bounds, atol=tol, err_msg=name)


@pytest.mark.parametrize("budget", [0, 10**6])
def test_no_budget_or_a_large_one_keeps_every_triangle(budget: int):
    scene = load_urdf(robot_spec("iiwa").urdf_path()).scene
    faces = {n: m.faces.copy() for n, m in scene.geometry.items()}
    before, after = decimate(scene, budget)
    assert before == after == sum(len(f) for f in faces.values())
    assert all(np.array_equal(scene.geometry[n].faces, f) for n, f in faces.items())


def test_a_received_urdfs_package_meshes_are_found_on_ros_package_path(tmp_path, monkeypatch):
    """The dashboard draws a URDF robot from its copy of the received description, in a cache
    folder: its package:// meshes are looked for as the simulator looks for them (the URDF's
    folders) and in $ROS_PACKAGE_PATH, which the demo sets to the original's folders (the 3D
    view of an example-robot-data arm had 0 triangles)."""
    import shutil

    from detector.resolve import mesh_file

    spec = robot_spec("iiwa")
    pkg = tmp_path / "share" / "cell_description"
    shutil.copytree(spec.urdf_path().parent / "meshes", pkg / "meshes")
    cached = tmp_path / "cache" / "0123abcd.urdf"
    cached.parent.mkdir()
    cached.write_text(spec.urdf_path().read_text().replace(
        'filename="meshes/', 'filename="package://cell_description/meshes/'))
    monkeypatch.delenv("ROS_PACKAGE_PATH", raising=False)
    assert mesh_file(cached, "package://cell_description/meshes/link_1.obj") is None
    assert sum(len(m.faces) for m in load_urdf(cached).scene.geometry.values()) == 0
    monkeypatch.setenv("ROS_PACKAGE_PATH", f"/nowhere:{tmp_path / 'share'}")
    assert mesh_file(cached, "package://cell_description/meshes/link_1.obj") == \
        pkg / "meshes" / "link_1.obj"
    full = load_urdf(spec.urdf_path()).scene
    assert sum(len(m.faces) for m in load_urdf(cached).scene.geometry.values()) == \
        sum(len(m.faces) for m in full.geometry.values()) > 0


def test_the_demo_tells_its_dashboard_where_a_urdf_robots_meshes_are(tmp_path):
    from detector.settings import DemoSettings
    from server.commands import _urdf_folders

    urdf = tmp_path / "robots" / "arm_description" / "urdf" / "arm.urdf"
    assert _urdf_folders(DemoSettings.load(robot="iiwa")) == []
    assert _urdf_folders(DemoSettings.load(robot=str(urdf), ee_frame="tool")) == [
        str(d) for d in (urdf.parent, *urdf.parent.parents)][:4]
