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
