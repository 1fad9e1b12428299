"""Scenario files, force profiles, sensors, trajectories, recordings, seeds and the CLI."""

from __future__ import annotations

import importlib
import itertools

import numpy as np
import pytest
from conftest import iiwa_urdf_text

import sim
from detector.errors import ConfigError
from detector.model import RobotModel
from sim.forces import Collision, WrenchProfile
from sim.generator import random_scenario
from sim.recording import ARRAYS, Recording
from sim.runner import run_scenario
from sim.scenario import list_scenarios, load_scenario, parse_scenario
from sim.sensors import SensorModel
from sim.trajectory import QuinticTrajectory, cartesian_waypoints

pytestmark = pytest.mark.parallel  # offline: scripts/test.sh runs it on every core


def test_every_exported_name_resolves():
    for name in sim.__all__:
        assert getattr(sim, name) is not None, name


def test_shipped_scenarios_load_and_paper_matches_the_paper():
    assert {"paper", "free_motion"} <= set(list_scenarios())
    sc = load_scenario("paper")
    assert sc.duration_s == 12.0 and sc.dt == 0.001 and sc.robot.name == "iiwa"
    assert len(sc.trajectory.waypoints) == 6 and sc.trajectory.segment_s == 2.0
    assert sc.trajectory.waypoints[3] == [1.2, 6.9, -20.1, 72.9, -1.9, -58.9, 6.27]
    assert sc.wrench.amplitude == (50, 50, 50, 10, 10, 10)
    assert sc.wrench.period == (5, 3, 2, 5, 3, 2)
    assert [(c.start, c.duration, c.force) for c in sc.collisions] == [
        (6.0, 0.2, (50, 0, 0)), (6.9, 0.2, (0, 50, 0)), (7.8, 0.2, (0, 0, 50))]
    assert {c.link for c in sc.collisions} == {"lbr_iiwa_link_3"}
    assert sc.sensors.torque_range == [176, 176, 110, 110, 110, 40, 40]
    assert load_scenario("free_motion").wrench.kind == "none"


@pytest.mark.parametrize(("patch", "field"), [
    ({"trajectroy": {}}, "trajectroy"),
    ({"trajectory": {"waypoints": [[0.0] * 7], "segment_s": -1.0}}, "trajectory.segment_s"),
    ({"collisions": [{"link": "l", "force": [1, 0, 0], "start": 1, "duration": 0.1,
                      "shape": "square"}]}, "collisions.0.shape"),
    ({"sensors": {"eror_percent": 5}}, "sensors.eror_percent"),
    ({"wrench": {"kind": "sinusoid", "amplitude": [1, 2, 3]}}, "wrench.amplitude"),
])
def test_wrong_field_is_named(patch, field):
    data = {"duration_s": 1.0, "trajectory": {"waypoints": [[0.0] * 7]}}
    data.update(patch)
    import re

    with pytest.raises(ConfigError, match=r"scenario <dict>: .*" + re.escape(field + ":")):
        parse_scenario(data)


_COLL = {"link": "lbr_iiwa_link_3", "force": [50, 0, 0], "start": 0.5, "duration": 0.1}


@pytest.mark.parametrize(("patch", "message"), [
    ({"duration_s": float("inf")}, r"duration_s: Input should be a finite number"),
    ({"duration_s": float("nan")}, r"duration_s: Input should be a finite number"),
    ({"duration_s": 1e-6}, r"duration_s = 1e-06 s is shorter than one step \(dt = 0\.001 s\)"),
    ({"collisions": [{**_COLL, "force": [float("nan"), 0, 0]}]},
     r"collisions\.0\.force\.0: Input should be a finite number"),
    ({"collisions": [{**_COLL, "force": [0, float("inf"), 0]}]},
     r"collisions\.0\.force\.1: Input should be a finite number"),
    ({"collisions": [{**_COLL, "start": 1.0}]},
     r"collisions\.0\.start = 1 s is after the run's last step at 0\.999 s"),
    ({"collisions": [_COLL, {**_COLL, "start": 0.9995}]}, r"collisions\.1\.start = 0\.9995 s"),
    ({"collisions": [{**_COLL, "duration": 1e-9}]},
     r"collisions\.0\.duration = 1e-09 s is shorter than one step"),
    ({"collisions": [{**_COLL, "duration": 0.001, "shape": "ramp"}]},
     r"collisions\.0\.duration = 0\.001 s is shorter than two steps .* 'ramp' starts at 0"),
    ({"wrench": {"kind": "sinusoid", "amplitude": 10.0, "period": 0.0}},
     r"wrench: period must be > 0 s on every axis with an amplitude: axis 0"),
    ({"wrench": {"kind": "sinusoid", "amplitude": [0, 0, 5, 0, 0, 0], "period": [1, 1, 0, 1, 1, 1]}},
     r"wrench: period .* axis 2 has amplitude 5 and period 0"),
    ({"mismatch": {"friction_viscous": "x"}},
     r"mismatch\.friction_viscous: Input should be a valid number"),
])
def test_values_that_cannot_simulate_are_rejected(patch, message):
    """Non-finite numbers, runs without a step, collisions that would never apply and
    sinusoids without a period fail at validation, naming the field."""
    data = {"duration_s": 1.0, "trajectory": {"waypoints": [[0.0] * 7]}}
    data.update(patch)
    with pytest.raises(ConfigError, match=r"^scenario <dict>: " + message):
        parse_scenario(data)


def test_a_collision_at_the_last_step_applies_and_a_crop_drops_the_later_ones():
    sc = parse_scenario({"duration_s": 0.05, "trajectory": {"waypoints": [[0.0] * 7]},
                         "collisions": [{**_COLL, "start": 0.049, "duration": 0.001}]})
    rec = run_scenario(sc)
    assert np.flatnonzero(rec.active >= 0).tolist() == [49]
    paper = load_scenario("paper")
    assert [c.start for c in paper.with_changes(duration_s=6.5).collisions] == [6.0]
    assert paper.with_changes(duration_s=3.0).collisions == []
    assert len(paper.with_changes(duration_s=7.8).collisions) == 2  # last step at 7.799 s
    assert paper.with_changes(duration_s=7.801).collisions == paper.collisions
    with pytest.raises(ConfigError, match=r"collisions\.0\.start = 6 s is after"):
        paper.with_changes(duration_s=3.0, collisions=paper.collisions)
    sine = parse_scenario({"duration_s": 0.1, "trajectory": {"waypoints": [[0.0] * 7]},
                           "wrench": {"kind": "sinusoid", "amplitude": [5, 0, 0, 0, 0, 0],
                                      "period": [1, 0, 0, 0, 0, 0]}})
    assert sine.wrench.period[0] == 1  # period 0 where the amplitude is 0 stays allowed


@pytest.mark.parametrize(("table", "field"), [
    ({"mismatch": {"friction_viscous": [0.1, 0.2]}}, "mismatch.friction_viscous"),
    ({"mismatch": {"friction_coulomb": [0.1, 0.2, 0.3]}}, "mismatch.friction_coulomb"),
    ({"controller": {"omega": [100.0, 200.0]}}, "controller.omega"),
])
def test_per_joint_lists_need_one_value_or_one_per_joint(table, field):
    """As sensors.tau_bias: a wrong length is a ConfigError naming the field and the count."""
    import re

    sc = parse_scenario({"duration_s": 0.01, "trajectory": {"waypoints": [[0.0] * 7]}, **table})
    with pytest.raises(ConfigError, match=re.escape(field) + r" must be a number.* 7 "):
        run_scenario(sc)
    (section, values), = table.items()
    (name, value), = values.items()
    ok = parse_scenario({"duration_s": 0.01, "trajectory": {"waypoints": [[0.0] * 7]},
                         section: {name: [value[0]] * 7}})
    assert run_scenario(ok).n_samples == 10


def test_random_scenario_rejects_a_run_without_time():
    with pytest.raises(ConfigError, match=r"random_scenario: duration_s must be a positive"):
        random_scenario(0, duration_s=0.0)


def test_wrong_field_in_a_file_names_file_and_field(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text('duration_s = 1.0\n[trajectory]\nwaypoints = [[0,0,0,0,0,0,0]]\n'
                    '[[collisions]]\nlink = "lbr_iiwa_link_3"\nforce = [1, 0, 0]\n'
                    'start = 0.5\nduration = 0.0\n')
    with pytest.raises(ConfigError, match=r"bad\.toml: collisions\.0\.duration"):
        load_scenario(path)
    with pytest.raises(ConfigError, match="unknown scenario"):
        load_scenario("no_such_scenario")
    yml = tmp_path / "bad.yaml"
    yml.write_text("duration_s: 1.0\ntrajectory:\n  waypoints: [[0, 0, 0, 0, 0, 0, 0]]\n"
                   "mismatch:\n  mass_scael: 0.1\n")
    with pytest.raises(ConfigError, match=r"bad\.yaml: mismatch\.mass_scael: unknown field"):
        load_scenario(yml)
    yml.write_text("duration_s: 1.0\ntrajectory:\n  waypoints: [[0, 0, 0, 0, 0, 0, 0]]\n")
    assert load_scenario(yml).duration_s == 1.0
    yml.write_text("duration_s: 5.0\ntrajectory:\n  waypoints: [[0, 0, 0, 0, 0, 0, 0]]\n"
                   "duration_s: 1.0\n")  # the last one won, silently
    with pytest.raises(ConfigError, match=r"bad\.yaml: cannot parse: .*'duration_s' is given "
                                          r"twice.*line 4"):
        load_scenario(yml)
    # times out of order: named with their field (the trajectory's own message had none)
    path.write_text('duration_s = 1.0\n[trajectory]\nwaypoints = [[0,0,0,0,0,0,0],'
                    '[0,0,0,0,0,0,0]]\ntimes = [0.5, 0.5]\n')
    with pytest.raises(ConfigError, match=r"bad\.toml: trajectory: times must increase"):
        load_scenario(path)
    # another extension is named, not parsed as TOML ("Invalid statement" for a JSON file)
    for name in ("real.json", "notes.txt", "scenario"):
        other = tmp_path / name
        other.write_text('{"duration_s": 1.0}')
        with pytest.raises(ConfigError, match=rf"scenario {name}: a scenario file is TOML "
                                              r"\(\.toml\) or YAML"):
            load_scenario(other)


def test_unknown_link_is_named():
    sc = parse_scenario({"duration_s": 0.01, "trajectory": {"waypoints": [[0.0] * 7]},
                         "collisions": [{"link": "elbow", "force": [1, 0, 0], "start": 0,
                                         "duration": 0.1}]})
    with pytest.raises(ConfigError, match=r"collisions\.0\.link.*elbow"):
        run_scenario(sc)


def test_wrench_profiles(tmp_path):
    w = WrenchProfile.sinusoid([50, 50, 50, 10, 10, 10], [5, 3, 2, 5, 3, 2])
    t = 0.7
    expected = np.array([50, 50, 50, 10, 10, 10]) * np.sin(2 * np.pi * t / np.array([5, 3, 2,
                                                                                     5, 3, 2]))
    np.testing.assert_allclose(w(t), expected)
    np.testing.assert_allclose(WrenchProfile.constant([1, 2, 3, 4, 5, 6])(3.0), [1, 2, 3, 4, 5, 6])
    vals = [[0.0] * 6, [10.0] * 6]
    np.testing.assert_allclose(WrenchProfile.piecewise([0, 1], vals)(0.25), [2.5] * 6)
    np.testing.assert_allclose(WrenchProfile.piecewise([0, 1], vals, "hold")(0.99), [0] * 6)
    np.testing.assert_allclose(WrenchProfile.piecewise([0, 1], vals, "hold")(1.5), [10] * 6)
    csv = tmp_path / "w.csv"
    csv.write_text("t,fx,fy,fz,mx,my,mz\n0,0,0,0,0,0,0\n2,2,4,6,8,10,12\n")
    np.testing.assert_allclose(WrenchProfile.table(csv)(1.0), [1, 2, 3, 4, 5, 6])
    csv.write_text("0,10,0,0,0,0,0\n1,20,0,0,0,0,0\n")  # no header: every row is data
    np.testing.assert_allclose(WrenchProfile.table(csv)(0.0), [10, 0, 0, 0, 0, 0])
    csv.write_text("t,fx,fy,fz,mx,my,mz\n0,0,0,0,0,0,0\n2,2,4,nan,8,10,12\n")  # NaN out
    with pytest.raises(ConfigError, match=r"data row 2, column fz: nan is not a finite"):
        WrenchProfile.table(csv)
    with pytest.raises(ConfigError, match=r"wrench\.amplitude"):
        WrenchProfile.sinusoid([1, 2], 1.0)


def test_collision_shapes():
    rect = Collision("l", (0, 0, 0), (1, 0, 0), 1.0, 0.2, "rect")
    ramp = Collision("l", (0, 0, 0), (1, 0, 0), 1.0, 0.2, "ramp")
    sine = Collision("l", (0, 0, 0), (1, 0, 0), 1.0, 0.2, "half_sine")
    assert rect.factor(0.999) == 0.0 and rect.factor(1.0) == 1.0 and rect.factor(1.2) == 0.0
    assert ramp.factor(1.1) == pytest.approx(0.5)
    assert sine.factor(1.1) == pytest.approx(1.0) and sine.factor(1.05) == pytest.approx(
        np.sin(np.pi / 4))
    with pytest.raises(ConfigError, match="shape"):
        Collision("l", (0, 0, 0), (1, 0, 0), 1.0, 0.2, "square")


def test_paper_error_model_is_x_percent_of_range():
    R = np.array([176, 176, 110, 110, 110, 40, 40.0])
    rngs = tuple(np.random.default_rng(s) for s in range(3))
    s = SensorModel(R, error_percent=5.0)
    z = np.zeros(7)
    e = np.array([s.measure(rngs, z, z, z)[2] for _ in range(4000)])
    assert np.all(np.abs(e) <= 0.05 * R)  # uniform on ±5 % of each range
    np.testing.assert_allclose(e.std(axis=0), 0.05 * R / np.sqrt(3), rtol=0.05)
    g = SensorModel(R, error_percent=5.0, error_dist="gaussian")
    e = np.array([g.measure(rngs, z, z, z)[2] for _ in range(4000)])
    np.testing.assert_allclose(e.std(axis=0), 0.05 * R, rtol=0.05)
    qz = SensorModel(R, tau_quantum=0.1, encoder_quantum=1e-3, tau_bias=1.0)
    q_m, _dq_m, tau_m = qz.measure(rngs, np.full(7, 0.12345), z, np.full(7, 0.33))
    np.testing.assert_allclose(q_m, 0.123)
    np.testing.assert_allclose(tau_m, 1.3)


def test_quintic_trajectory_passes_waypoints_and_is_smooth():
    W = np.array([[0.0, 1.0], [1.0, -1.0], [2.0, 0.5]])
    for via in ("stop", "smooth"):
        tr = QuinticTrajectory([0, 1, 3], W, via)
        for k, t in enumerate([0, 1, 3]):
            np.testing.assert_allclose(tr.sample(t)[0], W[k], atol=1e-12)
        h = 1e-6
        for t in (0.3, 1.7, 2.4):
            q0, dq0, ddq0 = tr.sample(t)
            q1, dq1, _ = tr.sample(t + h)
            np.testing.assert_allclose((q1 - q0) / h, dq0, atol=1e-4)
            np.testing.assert_allclose((dq1 - dq0) / h, ddq0, atol=1e-3)
        np.testing.assert_allclose(tr.sample(5.0)[1], 0.0)
    np.testing.assert_allclose(QuinticTrajectory([0, 1, 3], W, "stop").sample(1.0)[1], 0.0)


def test_cartesian_waypoints_reach_the_positions():
    model = RobotModel.preset("iiwa")
    q0 = np.radians([0, 45, 0, -90, 0, 45, 0])
    p0 = model.frame_pose(q0)[:3, 3]
    targets = p0 + np.array([[0.0, -0.2, 0.0], [0.1, -0.2, 0.0], [0.1, 0.0, 0.0],
                             [-0.1, 0.0, 0.1]])
    W = cartesian_waypoints(model, q0, targets)
    for w, p in zip(W[1:], targets, strict=True):
        T = model.frame_pose(w)
        np.testing.assert_allclose(T[:3, 3], p, atol=1e-5)
        np.testing.assert_allclose(T[:3, :3], model.frame_pose(q0)[:3, :3], atol=1e-5)


SHORT = {"duration_s": 0.3, "trajectory": {"waypoints": [[5, 5, -5, 5, -5, 5, -5],
                                                         [10, 10, -10, 20, 0, -10, 0]],
                                           "segment_s": 0.3},
         "wrench": {"kind": "constant", "wrench": [5, 0, -5, 0, 0.5, 0]},
         "collisions": [{"link": "lbr_iiwa_link_4", "point": [0, 0, 0.05],
                         "force": [0, 30, 0], "start": 0.1, "duration": 0.1}],
         "sensors": {"error_percent": 5.0, "tau_noise_std": 0.1, "velocity_noise_std": 1e-3}}


def test_seed_reproduces_bit_for_bit_and_save_load_round_trips(tmp_path):
    sc = parse_scenario(SHORT)
    a, b = run_scenario(sc, seed=42), run_scenario(sc, seed=42)
    c = run_scenario(sc, seed=43)
    for name in ARRAYS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    assert not np.array_equal(a.tau_m, c.tau_m)
    np.testing.assert_array_equal(a.tau_cmd[0], c.tau_cmd[0])  # same physics at t = 0
    path = a.save(tmp_path / "rec.npz")
    r = Recording.load(path)
    for name in ARRAYS:
        np.testing.assert_array_equal(getattr(r, name), getattr(a, name), err_msg=name)
        assert getattr(r, name).dtype == getattr(a, name).dtype
    assert r.metadata == a.metadata
    assert r.metadata["seed"] == 42 and r.metadata["robot"] == "iiwa"
    assert r.metadata["joint_names"][0] == "lbr_iiwa_joint_1"
    assert r.metadata["scenario"]["sensors"]["error_percent"] == 5.0


def test_recording_ground_truth_is_consistent():
    rec = run_scenario(parse_scenario(SHORT), seed=0)
    model = RobotModel.preset("iiwa")
    T, n = rec.n_samples, model.n
    assert rec.t.shape == (T,) and rec.q.shape == (T, n) and rec.F_e.shape == (T, 6)
    assert rec.F_c.shape == (T, 3) and rec.contact_point.shape == (T, 3)
    np.testing.assert_allclose(rec.t, np.arange(T) * 1e-3)
    on = rec.active >= 0
    np.testing.assert_array_equal(on, (rec.t >= 0.1 - 1e-9) & (rec.t < 0.2 - 1e-9))
    assert np.all(np.isnan(rec.contact_point[~on])) and np.all(np.isfinite(rec.contact_point[on]))
    np.testing.assert_array_equal(rec.F_c[on], np.tile([0.0, 30.0, 0.0], (on.sum(), 1)))
    np.testing.assert_allclose(rec.tau_ext, rec.tau_e + rec.tau_c)
    for k in (0, 150, 299):
        q = rec.q_true[k]
        np.testing.assert_allclose(rec.tau_e[k], model.frame_jacobian(q).T @ rec.F_e[k])
        if on[k]:
            np.testing.assert_allclose(rec.contact_point[k],
                                       model.point_position(q, "lbr_iiwa_link_4", [0, 0, 0.05]),
                                       atol=1e-6)
            np.testing.assert_allclose(rec.tau_c[k], model.point_jacobian(
                q, "lbr_iiwa_link_4", [0, 0, 0.05]).T @ rec.F_c[k])
    # the paper's error: τ_m − τ_cmd within ±5 % of the range (+ the white noise)
    err = rec.tau_m - rec.tau_cmd
    assert np.all(np.abs(err) <= 0.05 * np.asarray(rec.metadata["torque_range"]) + 1.0)


def test_random_scenarios_are_valid_and_seeded():
    a, b, c = random_scenario(5), random_scenario(5), random_scenario(6)
    assert a == b and a != c
    assert len(a.collisions) >= 1
    model = RobotModel.preset("iiwa")
    W = np.array(a.trajectory.waypoints)
    assert np.all(model.lower <= W) and np.all(model.upper >= W)
    ends = [(k.start, k.start + k.duration) for k in a.collisions]
    assert all(e0 <= s1 for (_, e0), (s1, _) in itertools.pairwise(ends))
    rec = run_scenario(a.with_changes(duration_s=0.5), seed=1)
    assert np.all(np.isfinite(rec.q))


def test_cli_list_and_run(tmp_path, capsys):
    cli = importlib.import_module("server.cli")
    assert cli.main(["sim", "list"]) == 0
    out = capsys.readouterr().out
    assert "paper" in out and "free_motion" in out
    path = tmp_path / "short.toml"
    path.write_text('duration_s = 0.05\n[trajectory]\nwaypoints = [[0,0,0,0,0,0,0]]\n')
    out_npz = tmp_path / "r.npz"
    assert cli.main(["sim", "run", "--scenario", str(path), "--out", str(out_npz), "-q",
                     "--seed", "3"]) == 0
    rec = Recording.load(out_npz)
    assert rec.n_samples == 50 and rec.metadata["seed"] == 3
    assert "warning" not in capsys.readouterr().err  # it followed its trajectory
    # the output's folder is made before the run; one that cannot be made is said at once
    assert cli.main(["sim", "run", "--scenario", str(path), "--out",
                     str(tmp_path / "new" / "r.npz"), "-q"]) == 0
    assert (tmp_path / "new" / "r.npz").is_file()
    assert cli.main(["sim", "run", "--scenario", str(path), "--out",
                     str(out_npz / "r.npz"), "-q"]) == 2
    assert "cannot make its folder" in capsys.readouterr().err
    # an --out with no file, a folder, or a place that cannot be written: said before the
    # run (they gave a traceback or an error only once the run was over); a seed < 0 too
    stamp = out_npz.stat().st_mtime_ns
    for out, said in (("", "--out is empty"), (str(tmp_path), "is a folder; give a file"),
                      ("/proc/nullguard/r.npz", "cannot make its folder"),
                      ("/proc/r.npz", "cannot write /proc/r.npz")):
        assert cli.main(["sim", "run", "--scenario", str(path), "--out", out, "-q"]) == 2
        assert said in capsys.readouterr().err, out
    with pytest.raises(SystemExit):
        cli.main(["sim", "run", "--scenario", str(path), "--out", str(out_npz), "--seed", "-1"])
    assert "--seed: must be 0 or more" in capsys.readouterr().err
    assert out_npz.stat().st_mtime_ns == stamp  # the checks leave an existing file as it was
    # six waypoint values for the iiwa's seven joints: the joints named, and the lock
    path.write_text('duration_s = 0.05\n[trajectory]\nwaypoints = [[0,0,0,0,0,0]]\n')
    assert cli.main(["sim", "run", "--scenario", str(path), "--out", str(out_npz), "-q"]) == 2
    err = capsys.readouterr().err
    assert "have 6 joints, robot iiwa has 7 (['lbr_iiwa_joint_1'" in err
    assert "[robot] locked_joints" in err
    # ... which --locked-joints gives: joint 7 held, the six others follow the waypoints
    # (on the preset too: a preset's lock was dropped when no frame was given)
    assert cli.main(["sim", "run", "--scenario", str(path), "--out", str(out_npz), "-q",
                     "--locked-joints", "lbr_iiwa_joint_7"]) == 0
    rec = Recording.load(out_npz)
    assert rec.joint_names == [f"lbr_iiwa_joint_{i}" for i in range(1, 7)]
    assert rec.metadata["locked_joints"] == ["lbr_iiwa_joint_7"]
    # --ee-frame without --robot: the scenario's robot with that frame (it was ignored)
    assert cli.main(["sim", "run", "--scenario", str(path), "--out", str(out_npz), "-q",
                     "--locked-joints", "lbr_iiwa_joint_7", "--ee-frame", "lbr_iiwa_link_6"]) == 0
    assert Recording.load(out_npz).metadata["ee_frame"] == "lbr_iiwa_link_6"
    assert cli.main(["sim", "run", "--scenario", str(path), "--out", str(out_npz), "-q",
                     "--ee-frame", "nothere"]) == 2
    assert "unknown frame 'nothere'" in capsys.readouterr().err
    assert "warning" not in capsys.readouterr().err
    # a joint's name as the end-effector frame: PyBullet's links are listed
    from detector.robots import robot_spec

    path.write_text('duration_s = 0.05\n[trajectory]\nwaypoints = [[0,0,0,0,0,0,0]]\n')
    assert cli.main(["sim", "run", "--scenario", str(path), "--out", str(out_npz), "-q",
                     "--robot", str(robot_spec("iiwa").urdf_path()), "--ee-frame",
                     "lbr_iiwa_joint_7"]) == 2
    err = capsys.readouterr().err
    assert "'lbr_iiwa_joint_7' is not a PyBullet link of model.urdf (a joint's name?)" in err
    assert "its links are ['lbr_iiwa_link_0'" in err
    # the base as the end-effector frame: refused before the run, as a detector would
    assert cli.main(["sim", "run", "--scenario", str(path), "--out", str(out_npz), "-q",
                     "--robot", str(robot_spec("iiwa").urdf_path()), "--ee-frame",
                     "lbr_iiwa_link_0"]) == 2
    assert "end-effector frame 'lbr_iiwa_link_0' does not move with the joints" in \
        capsys.readouterr().err
    # a link the robot does not have: likely a scenario of another robot, which says so
    path.write_text('duration_s = 0.05\n[trajectory]\nwaypoints = [[0,0,0,0,0,0,0]]\n'
                    "[[collisions]]\nlink = 'link3'\nstart = 0.01\nduration = 0.01\n"
                    "force = [10, 0, 0]\n")
    assert cli.main(["sim", "run", "--scenario", str(path), "--out", str(out_npz), "-q"]) == 2
    assert "collisions.0.link: unknown link 'link3'" in (err := capsys.readouterr().err)
    assert "random:SEED makes one that fits iiwa" in err
    # an arm pushed beyond its effort limits does not follow the scenario: said
    path.write_text('duration_s = 0.3\n[trajectory]\nwaypoints = [[0,0,0,0,0,0,0]]\n'
                    '[wrench]\nkind = "constant"\nwrench = [3000, 0, 0, 0, 0, 0]\n')
    assert cli.main(["sim", "run", "--scenario", str(path), "--out", str(out_npz), "-q"]) == 0
    assert "warning: the arm did not follow the scenario's trajectory" in \
        capsys.readouterr().err
    assert cli.main(["sim", "run", "--scenario", "nope", "--out", str(out_npz), "-q"]) == 2
    assert cli.main(["sim", "run", "--scenario", "random:x", "--out", str(out_npz), "-q"]) == 2
    traj = "[trajectory]\nwaypoints = [[0,0,0,0,0,0,0]]\n"
    push = "[[collisions]]\nlink = 'lbr_iiwa_link_3'\nstart = 0.01\nduration = 0.01\n"
    for head, tail, field in (("duration_s = inf\n", "", "duration_s"),
                              ("duration_s = 1e-6\n", "", "duration_s"),
                              ("duration_s = 0.05\n", push + "force = [nan, 0, 0]\n",
                               "collisions.0.force")):
        path.write_text(head + traj + tail)
        capsys.readouterr()
        assert cli.main(["sim", "run", "--scenario", str(path), "--out", str(out_npz),
                         "-q"]) == 2, head + tail
        assert f"short.toml: {field}" in capsys.readouterr().err, head + tail


def test_tabulated_trajectory_equals_sampled():
    W = np.radians([[5, 5, -5, 5, -5, 5, -5], [11.3, 11.7, -18.9, 38.3, 12.1, -32.8, -6.3],
                    [11.5, 1.7, -20.9, 38.2, -5.1, -35.9, 9.3]])
    for via in ("stop", "smooth"):
        tr = QuinticTrajectory([0.0, 2.0, 4.0], W, via)
        q, dq, ddq = tr.tabulate(1e-3, 5000)
        for i in (0, 1, 999, 2000, 2001, 3999, 4000, 4999):
            for a, b in zip((q[i], dq[i], ddq[i]), tr.sample(i * 1e-3), strict=True):
                np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)


def test_cartesian_scenario_follows_the_square():
    from sim.engine import build_trajectory

    sc = load_scenario("cartesian_square")
    model = RobotModel.preset("iiwa")
    tr = build_trajectory(sc, model)
    p = np.array([model.frame_pose(tr.sample(2.0 * k)[0])[:3, 3] for k in range(6)])
    np.testing.assert_allclose(p[1:] - p[0], np.array(sc.trajectory.waypoints), atol=1e-5)


def test_band_limited_paper_error_keeps_its_marginal_and_is_correlated():
    R = np.full(7, 100.0)
    rngs = tuple(np.random.default_rng(s) for s in range(3))
    s = SensorModel(R, error_percent=10.0, error_bandwidth_hz=2.0, dt=1e-3)
    z = np.zeros(7)
    e = np.array([s.measure(rngs, z, z, z)[2] for _ in range(20000)])
    assert np.all(np.abs(e) <= 10.0)
    lag1 = np.corrcoef(e[:-1, 0], e[1:, 0])[0, 1]
    assert lag1 > 0.95  # a = exp(−2π·2·1e-3) ≈ 0.9875 for the Gaussian before erf
    g = SensorModel(R, error_percent=10.0, error_dist="gaussian", error_bandwidth_hz=50.0)
    e = np.array([g.measure(rngs, z, z, z)[2] for _ in range(20000)])
    np.testing.assert_allclose(e.std(axis=0), 10.0, rtol=0.1)


def test_random_panda_scenario_is_feasible_and_avoids_the_hand():
    sc = random_scenario(3, robot="panda", duration_s=6.0)
    hand = {"panda_link7", "panda_link8", "panda_hand", "panda_leftfinger",
            "panda_rightfinger", "panda_grasptarget"}
    assert sc.collisions and not {c.link for c in sc.collisions} & hand
    rec = run_scenario(sc, seed=0)
    assert np.degrees(rec.tracking_error()).max() < 2.0
    assert np.all(np.abs(rec.tau_cmd) < np.asarray(rec.metadata["effort"]))


def test_random_scenarios_fit_a_urdf_robot(tmp_path, capsys):
    """random:SEED for a robot of one's own (a URDF path with its end-effector frame, here
    the iiwa renamed, with a continuous last joint): its links, its limits. It was made for
    the iiwa and failed on the first collision's link; `sim run` had no --ee-frame."""
    import re

    from detector.errors import ModelError
    from detector.settings import SimSettings
    from server.cli import main
    from sim.serve import _scenario

    text = iiwa_urdf_text().replace("lbr_iiwa_", "cell_")
    text, count = re.subn(r'(<joint name="cell_joint_7" type=)"revolute"(.*?)lower="[^"]*" '
                          r'upper="[^"]*" ', r'\1"continuous"\2', text, count=1, flags=re.S)
    assert count == 1
    urdf = tmp_path / "cell.urdf"
    urdf.write_text(text)
    sc = load_scenario("random:4", robot=str(urdf), ee_frame="cell_link_7")
    model = RobotModel.from_urdf(urdf, "cell_link_7")
    assert sc.robot.urdf == str(urdf.resolve()) and sc.robot.ee_frame == "cell_link_7"
    assert sc.collisions and {c.link for c in sc.collisions} <= set(model.link_names)
    assert sc == random_scenario(4, robot=str(urdf), ee_frame="cell_link_7")  # reproducible
    short = sc.with_changes(duration_s=2.0)
    rec = run_scenario(short)
    assert rec.metadata["robot"] == "cell" and np.degrees(rec.tracking_error()).max() < 2.0
    with pytest.raises(ModelError, match=r"is a URDF: give its end-effector frame too "
                                         r"\(--ee-frame"):
        load_scenario("random:4", robot=str(urdf))
    live = _scenario(SimSettings.load(robot=str(urdf), ee_frame="cell_link_7",
                                      scenario="random:4"))
    assert live.collisions == sc.collisions and live.robot.urdf == sc.robot.urdf
    out = tmp_path / "r.npz"
    assert main(["sim", "run", "--robot", str(urdf), "--ee-frame", "cell_link_7", "--scenario",
                 "random:4", "--out", str(out), "--quiet"]) == 0
    assert "robot cell" in capsys.readouterr().out and out.exists()


def test_a_robot_override_of_a_scenario_written_for_another_robot_is_said(caplog):
    """`sim serve --robot panda --scenario paper` (the iiwa's): its collisions then name links
    the panda has not; the log says why before the link error does."""
    from detector.settings import SimSettings
    from sim.serve import _scenario

    with caplog.at_level("WARNING", logger="nullguard.sim.serve"):
        sc = _scenario(SimSettings.load(robot="panda", scenario="paper"))
    assert sc.robot.name == "panda"
    assert "scenario paper was written for robot 'iiwa'; --robot panda replaces it" in caplog.text
    caplog.clear()
    with caplog.at_level("WARNING", logger="nullguard.sim.serve"):
        _scenario(SimSettings.load(robot="panda", scenario="random:2"))  # made for the panda
    assert "was written for robot" not in caplog.text


def test_without_a_scenario_another_robot_plays_one_made_for_it(tmp_path, caplog):
    """`sim serve --robot panda` (and `demo --robot panda`) played the iiwa's paper scenario,
    outside the panda's limits: the sim failed a few seconds into the demo. Without
    --scenario, a robot the paper scenario does not fit plays random:0, made for it; the
    iiwa given by its URDF path still plays the paper scenario."""
    from detector.settings import SimSettings
    from sim.serve import _scenario, check_scenario

    with caplog.at_level("INFO", logger="nullguard.sim.serve"):
        sc = _scenario(SimSettings.load(robot="panda"))
    assert sc == _scenario(SimSettings.load(robot="panda", scenario="random:0"))
    assert {c.link for c in sc.collisions} <= set(RobotModel.preset("panda").link_names)
    assert "no --scenario: playing random:0, made for panda (paper is iiwa's)" in caplog.text
    assert check_scenario(SimSettings.load(robot="panda")).name == "panda"
    urdf = tmp_path / "iiwa.urdf"
    urdf.write_text(iiwa_urdf_text())
    own = _scenario(SimSettings.load(robot=str(urdf), ee_frame="lbr_iiwa_link_7"))
    assert own.name == "paper" and own.robot.urdf == str(urdf.resolve())
    with pytest.raises(ConfigError, match=r"waypoints\[0\]\[3\] = 0.087 rad is outside the "
                                          r"limits of panda_joint4"):
        check_scenario(SimSettings.load(robot="panda", scenario="paper"))


def test_random_scenario_of_a_urdf_without_effort_limits_says_so(tmp_path):
    """random:SEED scales its forces to the joints' ratings: a URDF without them (effort
    0) is refused naming the joints (it divided by zero and asked for a scenario setting
    that a random scenario has no file for)."""
    import re

    text, count = re.subn(r'effort="[^"]*"', 'effort="0"', iiwa_urdf_text())
    assert count == 7
    urdf = tmp_path / "bare.urdf"
    urdf.write_text(text)
    with pytest.raises(ConfigError, match=r"bare gives no effort limit for \['lbr_iiwa_joint_1',"
                                          r".*add them to the URDF"):
        random_scenario(0, robot=str(urdf), ee_frame="lbr_iiwa_link_7")


def test_random_scenario_of_a_six_joint_arm_has_no_end_effector_moments():
    """A 6-joint arm is watched with a force-only task (a 6-D one leaves no null space), and
    end-effector moments reach that null space: its random scenarios push forces only (a
    UR5's read as one contact from start to end). A 7-joint arm's keep their moments."""
    from detector.robots import robot_spec

    urdf = str(robot_spec("iiwa").urdf_path())
    arm6 = random_scenario(5, robot=urdf, ee_frame="lbr_iiwa_link_7",
                           locked_joints=("lbr_iiwa_joint_7",))
    arm7 = random_scenario(5, robot=urdf, ee_frame="lbr_iiwa_link_7")
    assert len(arm6.trajectory.waypoints[0]) == 6
    a6, a7 = np.asarray(arm6.wrench.amplitude), np.asarray(arm7.wrench.amplitude)
    assert np.all(a6[3:] == 0) and np.all(a6[:3] > 0) and np.all(a7[3:] > 0)
