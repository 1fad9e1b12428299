"""Detector: equals its references, rules, alert levels, bad input, calibration, replay."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from detector import (
    ConfigError,
    Detector,
    DetectorConfig,
    InputError,
    MomentumObserver,
    NullguardError,
    RobotModel,
    calibrate,
    collision_index,
    detectability,
    null_space,
    replay,
)

pytestmark = pytest.mark.parallel  # offline: scripts/test.sh runs it on every core


def _moving(model: RobotModel, n: int, seed: int = 0, noise: float = 0.0):
    """A smooth trajectory with exact inverse-dynamics torques minus a known τ_ext."""
    rng = np.random.default_rng(seed)
    q0 = model.random_configuration(rng, margin=0.3)
    w = rng.uniform(0.5, 1.5, model.n)
    t = np.arange(n) * 1e-3
    q = q0 + 0.3 * np.sin(np.outer(t, w))
    dq = 0.3 * w * np.cos(np.outer(t, w))
    ddq = -0.3 * w**2 * np.sin(np.outer(t, w))
    tau = np.array([model.inverse_dynamics(*x) for x in zip(q, dq, ddq, strict=True)])
    return t, q, dq, tau + rng.normal(0, noise, tau.shape) if noise else tau


def test_step_equals_reference_observer_and_index(robot: RobotModel) -> None:
    t, q, dq, tau = _moving(robot, 400, noise=0.3)
    det, obs = Detector(robot), MomentumObserver(robot, 800.0, 1e-3)
    for k in range(len(t)):
        res = det.step(t[k], q[k], dq[k], tau[k])
        r = obs.update(q[k], dq[k], tau[k])
        np.testing.assert_allclose(res.tau_ext, r, rtol=1e-10, atol=1e-10)
        ref = collision_index(robot.frame_jacobian(q[k]), r)
        np.testing.assert_allclose(res.N, ref.N, atol=1e-9)
        assert res.null_dim == 1 and res.cond == pytest.approx(ref.cond, rel=1e-9)
    assert not res.tau_ext.flags.writeable and not res.N.flags.writeable


def test_s_keeps_its_sign_along_a_trajectory(iiwa: RobotModel) -> None:
    """The QR's sign is arbitrary; the detector orients the basis continuously."""
    t, q, dq, tau = _moving(iiwa, 1500)
    det = Detector(iiwa)
    F_c = np.array([0.0, 30.0, 0.0])
    s = []
    for k in range(len(t)):
        tau_c = iiwa.point_jacobian(q[k], "lbr_iiwa_link_3", [0, 0, 0.1]).T @ F_c
        s.append(det.step(t[k], q[k], dq[k], tau[k] - tau_c).s[0])
    s = np.asarray(s[100:])
    assert np.all(np.abs(np.diff(s)) < 0.2 * np.abs(s).max())


def _static(model: RobotModel, seed: int = 5) -> np.ndarray:
    return model.random_configuration(np.random.default_rng(seed), margin=0.2)


def _hold(det: Detector, q: np.ndarray, tau_ext: np.ndarray, n: int, t0: float = 0.0):
    """Hold the arm still at q while τ_ext acts: τ_m = g − τ_ext keeps it at rest."""
    g = det.model.gravity(q)
    return [det.step(t0 + k * 1e-3, q, np.zeros(det.model.n), g - tau_ext) for k in range(n)]


def _collision_torque(model: RobotModel, q: np.ndarray, F: float, link: str | None = None):
    """τ_c of a force of F newtons along the most visible direction at a link's point."""
    link = link or model.link_names[3]
    d = detectability(model, q, link, [0.0, 0.0, 0.05])
    return model.point_jacobian(q, link, [0.0, 0.0, 0.05]).T @ (F * d.best_direction)


def test_rules_tell_task_wrench_from_collision(robot: RobotModel) -> None:
    q = _static(robot)
    wrench = robot.frame_jacobian(q).T @ np.array([40.0, -30.0, 50.0, 5.0, -4.0, 3.0])
    cfg = DetectorConfig(rule="score", noise_std=0.05, score_threshold=5.0,
                         residual_threshold=2.0, row_threshold=0.2)
    # a large end-effector wrench: invisible to the null-space rules, not to the residual
    res = _hold(Detector(robot, cfg), q, wrench, 100)[-1]
    assert res.ratios[0] < 1e-6 and res.ratios[1] < 1e-6 and res.ratios[2] > 1
    assert not res.collision and not res.contact
    res_r = _hold(Detector(robot, dataclasses.replace(cfg, rule="residual")), q, wrench, 100)
    assert res_r[-1].collision and res_r[-1].fired == "residual"
    # a body collision on top of the wrench: seen by the null-space rules
    tau_c = _collision_torque(robot, q, 20.0)
    for rule in ("score", "rows"):
        out = _hold(Detector(robot, dataclasses.replace(cfg, rule=rule)), q, wrench + tau_c, 100)
        assert out[-1].collision and out[-1].rule == rule
        assert [e.level for e in out[-1].events] == [] and any(
            e.level == "collision" and e.edge == "start" for r in out for e in r.events)


def test_switching_rule_follows_the_contact_task_flag(iiwa: RobotModel) -> None:
    q = _static(iiwa)
    wrench = iiwa.frame_jacobian(q).T @ np.array([40.0, 0, 0, 0, 0, 0])
    cfg = DetectorConfig(rule="switching", residual_threshold=2.0)
    det = Detector(iiwa, cfg)
    det.set_contact_task(True)
    assert not _hold(det, q, wrench, 100)[-1].collision
    assert _hold(det, q, wrench, 1)[-1].rule == "score"
    det2 = Detector(iiwa, cfg)
    out = [det2.step(k * 1e-3, q, np.zeros(7), iiwa.gravity(q) - wrench, contact_task=False)
           for k in range(100)]
    assert out[-1].rule == "residual" and out[-1].collision


def test_contact_hysteresis_and_collision_latch(iiwa: RobotModel) -> None:
    q = _static(iiwa)
    # the per-sample rule: a sequential one (the default, combined) rightly turns a
    # sustained contact below the score's threshold into a collision
    cfg = DetectorConfig(rule="score", noise_std=0.05, score_threshold=5.0, contact_ratio=0.5,
                         release_ratio=0.8, debounce=3)
    unit = _collision_torque(iiwa, q, 1.0)
    s_unit = Detector(iiwa, cfg)
    level = _hold(s_unit, q, unit, 300)[-1].ratio  # ratio per newton
    det = Detector(iiwa, cfg)
    quiet = _hold(det, q, 0 * unit, 50)
    soft = _hold(det, q, unit * (0.7 / level), 300, 0.05)  # above the contact level only
    assert soft[-1].contact and not soft[-1].collision
    hard = _hold(det, q, unit * (2.0 / level), 100, 0.35)
    assert hard[-1].collision
    starts = [e for r in soft + hard for e in r.events if e.edge == "start"]
    assert [e.level for e in starts] == ["contact", "collision"]
    release = _hold(det, q, 0 * unit, 300, 0.45)
    assert not release[-1].contact and release[-1].collision  # latched
    ends = [e for r in release for e in r.events]
    assert [(e.level, e.edge) for e in ends] == [("contact", "end")]
    assert ends[0].peak_ratio >= 1.9
    end = det.clear_latch()
    assert end is not None and end.level == "collision" and end.edge == "end"
    assert det.clear_latch() is None
    assert not any(r.contact for r in quiet)


def test_auto_reset_releases_collision(iiwa: RobotModel) -> None:
    q = _static(iiwa)
    cfg = DetectorConfig(auto_reset_s=0.1)
    tau_c = _collision_torque(iiwa, q, 30.0)
    det = Detector(iiwa, cfg)
    on = _hold(det, q, tau_c, 100)
    off = _hold(det, q, 0 * tau_c, 300, 0.1)
    assert on[-1].collision and not off[-1].collision
    edges = [(e.level, e.edge) for r in on + off for e in r.events if e.level == "collision"]
    assert edges == [("collision", "start"), ("collision", "end")]


def test_a_carried_latch_holds_without_an_event_until_cleared(iiwa: RobotModel) -> None:
    q = _static(iiwa)
    det = Detector(iiwa, DetectorConfig())
    assert det.latch(score=7.0, ratio=2.0) and not det.latch()
    quiet = _hold(det, q, np.zeros(7), 100)
    assert all(r.collision and not r.events for r in quiet)
    end = det.clear_latch()
    assert end is not None and (end.level, end.edge, end.peak_score) == ("collision", "end", 7.0)
    assert not _hold(det, q, np.zeros(7), 1, 0.1)[-1].collision


def test_bad_input_raises_and_leaves_state_alone(iiwa: RobotModel) -> None:
    t, q, dq, tau = _moving(iiwa, 300, noise=0.2)
    a, b = Detector(iiwa), Detector(iiwa)
    bad = [(np.zeros(6), dq[0], tau[0]), (q[0], np.full(7, np.nan), tau[0]),
           (q[0], dq[0], np.full(7, np.inf)), (q[0], dq[0], tau[0][:3]),
           (q[0], np.full(7, 1e200), tau[0])]  # finite, but Cᵀq̇ overflows
    for k in range(len(t)):
        ra = a.step(t[k], q[k], dq[k], tau[k])
        if k % 50 == 10:
            for args in bad:
                with pytest.raises(InputError):
                    b.step(t[k], *args)
            with pytest.raises(InputError, match="stamp"):
                b.step(float("nan"), q[k], dq[k], tau[k])
            with pytest.raises(ValueError):  # a flag whose truth value is ambiguous
                b.step(t[k], q[k], dq[k], tau[k], contact_task=np.array([True, False]))
        rb = b.step(t[k], q[k], dq[k], tau[k])
        np.testing.assert_array_equal(ra.tau_ext, rb.tau_ext)


def test_time_gap_or_restart_reinitializes_observer(iiwa: RobotModel) -> None:
    q = _static(iiwa)
    det = Detector(iiwa)
    tau_c = _collision_torque(iiwa, q, 10.0)
    r = _hold(det, q, tau_c, 50)[-1]
    assert np.linalg.norm(r.tau_ext) > 1
    # time goes back (a restarted robot): the observer starts again from zero
    again = _hold(det, q, tau_c, 1, t0=0.0)[-1]
    np.testing.assert_allclose(again.tau_ext, 0.0)
    gap = _hold(det, q, tau_c, 1, t0=10.0)[-1]
    np.testing.assert_allclose(gap.tau_ext, 0.0)


def test_config_validation(iiwa: RobotModel) -> None:
    with pytest.raises(ConfigError, match="rule"):
        DetectorConfig(rule="magic")
    with pytest.raises(ConfigError, match="gain"):
        DetectorConfig(gain=2000.0)
    with pytest.raises(ConfigError, match="row_threshold"):
        DetectorConfig(row_threshold=-1.0)
    with pytest.raises(ConfigError, match="task_dims"):
        DetectorConfig(task_dims="torque")
    with pytest.raises(ConfigError, match="debounce"):
        DetectorConfig(debounce=0)
    with pytest.raises(ConfigError, match="3 values"):
        Detector(iiwa, DetectorConfig(residual_threshold=(1.0, 2.0, 3.0)))
    with pytest.raises(ConfigError, match="unknown"):
        DetectorConfig.from_dict({"gain": 100.0, "colour": "red"})
    cfg = DetectorConfig(noise_std=[0.1] * 7, task_dims=[0, 1, 2])
    assert DetectorConfig.from_dict(cfg.to_dict()) == cfg
    assert hash(cfg)
    # an rcond ≥ 1 took every pivot for lost rank (no projection: 7 null dimensions); wrong
    # types gave Python's or NumPy's own errors; a dict was an AttributeError
    for kw, msg in (({"rcond": 2.0}, "rcond must be below 1"),
                    ({"contact_ratio": "0.5"}, "contact_ratio"),
                    ({"auto_reset_s": "1"}, "auto_reset_s"),
                    ({"gain": "800"}, "gain must be a number"),
                    ({"noise_std": [0.1, "x"]}, "noise_std must be a number"),
                    ({"debounce": True}, "debounce"),
                    ({"contact_task": "no"}, "contact_task must be true or false"),
                    ({"task_dims": [True, False]}, r"task_dims: task axis index must be in "
                                                   r"0\.\.5, got True")):
        with pytest.raises(ConfigError, match=msg):
            DetectorConfig(**kw)
    with pytest.raises(ConfigError, match="config must be a DetectorConfig, got a dict"):
        Detector(iiwa, {"rule": "residual"})
    # a list of one value is every joint's, as in the wire's thresholds
    assert Detector(iiwa, DetectorConfig(row_threshold=[0.2]))._params[2].tolist() == [0.2] * 7


def test_force_only_task_gives_larger_null_space(iiwa: RobotModel) -> None:
    t, q, dq, tau = _moving(iiwa, 50)
    res = Detector(iiwa, DetectorConfig(task_dims="force")).step(t[0], q[0], dq[0], tau[0])
    assert res.null_dim == 4 and res.s.shape == (4,)


def test_an_end_effector_frame_that_does_not_move_is_refused(robot: RobotModel, caplog) -> None:
    """A fixed frame (the base) as the end effector: its Jacobian is zero, the wrench there
    causes no joint torque, and the null space would keep all of the real tool's; refused.
    A frame on an inner link (Jacobian rank below the task's) is warned about and works."""
    from detector.errors import ModelError

    base = robot.link_names[0]
    fixed = RobotModel.from_urdf(robot.urdf_path, base)
    with pytest.raises(ModelError, match=f"frame '{base}' does not move with the joints"):
        Detector(fixed)
    inner = RobotModel.from_urdf(robot.urdf_path, robot.link_names[4])
    with caplog.at_level("WARNING", logger="nullguard.detector"):
        det = Detector(inner)
    assert "rank" in caplog.text and "is it the frame the wrench acts at" in caplog.text
    t, q, dq, tau = _moving(inner, 20)
    assert det.step(t[0], q[0], dq[0], tau[0]).null_dim > robot.n - 6
    caplog.clear()
    with caplog.at_level("WARNING", logger="nullguard.detector"):
        Detector(robot)  # the tool: no warning
        det.configure(DetectorConfig(score_threshold=9.0))  # the same task: checked once
        # a force-only task: the last joint's axis through the frame zeroes its column, and
        # it still is an arm joint (judged by the tree, not by the column)
        Detector(robot, DetectorConfig(task_dims="force"))
    assert "rank" not in caplog.text and "do not move" not in caplog.text


def test_joints_that_do_not_move_the_end_effector_are_pointed_out(tmp_path, caplog) -> None:
    """A joint after the end-effector frame (a gripper's) is a null direction where only its
    own torque shows: said, and refused when the arm itself is left with none (a 6-joint
    arm and its gripper look like a 7-joint arm)."""
    from conftest import iiwa_urdf_text

    text = iiwa_urdf_text().replace("</robot>", """
  <link name="finger"><inertial><mass value="0.1"/><origin xyz="0 0 0.02"/>
    <inertia ixx="1e-5" ixy="0" ixz="0" iyy="1e-5" iyz="0" izz="1e-5"/></inertial></link>
  <joint name="grip" type="revolute"><parent link="lbr_iiwa_link_7"/><child link="finger"/>
    <origin xyz="0 0 0.1"/><axis xyz="1 0 0"/><limit lower="-1" upper="1" effort="10"
    velocity="1"/></joint>
</robot>""")
    (tmp_path / "grip.urdf").write_text(text)
    model = RobotModel.from_urdf(tmp_path / "grip.urdf", "lbr_iiwa_link_7")
    with caplog.at_level("WARNING", logger="nullguard.detector"):
        det = Detector(model)
    assert "joint(s) ['grip'] of" in caplog.text, caplog.text
    assert "1 of the null space's 2 dimensions hold only their own torques" in caplog.text
    # said once per process: a campaign's runs and a fleet's robots of one model repeat it
    caplog.clear()
    with caplog.at_level("WARNING", logger="nullguard.detector"):
        Detector(model)
    assert "joint(s) ['grip'] of" not in caplog.text, caplog.text
    t, q, dq, tau = _moving(model, 5)
    assert det.step(t[0], q[0], dq[0], tau[0]).null_dim == 2
    # six arm joints and the gripper's: a detector that would look ready and see nothing
    blind = RobotModel.from_urdf(tmp_path / "grip.urdf", "lbr_iiwa_link_7",
                                 ("lbr_iiwa_joint_3",))
    with pytest.raises(ConfigError, match=r"joint\(s\) \['grip'\].*none is left for a "
                       r"collision on the arm before the frame: .*lock them"):
        Detector(blind)


def test_replay_equals_step_loop(iiwa: RobotModel) -> None:
    t, q, dq, tau = _moving(iiwa, 500, noise=0.5)
    tau[250:300] -= np.array([_collision_torque(iiwa, qk, 40.0) for qk in q[250:300]])
    cfg = DetectorConfig(noise_std=0.3, score_threshold=4.0)
    rep = replay(iiwa, t, q, dq, tau, cfg)
    det = Detector(iiwa, cfg)
    events = []
    for k in range(len(t)):
        res = det.step(t[k], q[k], dq[k], tau[k])
        np.testing.assert_array_equal(rep.N[k], res.N)
        assert rep.score[k] == res.score and rep.collision[k] == res.collision
        events.extend(res.events)
    assert tuple(events) == rep.events
    assert rep.ratio_of("score").shape == (500,)
    with pytest.raises(InputError, match="shape"):
        replay(iiwa, t, q[:10], dq, tau)


def test_replay_and_calibrate_refuse_stamps_that_are_not_seconds(iiwa: RobotModel, caplog
                                                                ) -> None:
    """Stamps in ms, sample numbers or reversed restarted the observer at every sample and
    gave no detection and no error; a slower stream than the gain allows overflowed with a
    message that blamed the samples."""
    t, q, dq, tau = _moving(iiwa, 400)
    for bad in (t * 1e3, np.arange(len(t), dtype=float), t[::-1], np.zeros_like(t)):
        for run in (replay, calibrate):
            with pytest.raises(InputError, match=r"steps are not in \(0, max_gap_s"):
                run(iiwa, bad, q, dq, tau)
    with pytest.raises(ConfigError, match=r"4 ms apart .* gain 800 1/s overshoots .* dt = "
                                          r"0\.004 and a gain below 250"):
        replay(iiwa, t[::4], q[::4], dq[::4], tau[::4])
    with caplog.at_level("WARNING", logger="nullguard.replay"):
        replay(iiwa, t[::2], q[::2], dq[::2], tau[::2], DetectorConfig(gain=400.0))
    assert "2 ms apart (median), the config's dt is 1 ms" in caplog.text
    # lists are arrays to calibrate too, as they are to replay (an AttributeError before)
    listed = calibrate(iiwa, t.tolist(), q.tolist(), dq.tolist(), tau.tolist())
    assert listed == calibrate(iiwa, t, q, dq, tau)


def test_calibrate_fits_noise_and_sets_thresholds(iiwa: RobotModel) -> None:
    sigma_m = np.array([0.4, 0.4, 0.3, 0.3, 0.2, 0.1, 0.1])
    t, q, dq, tau = _moving(iiwa, 4000, seed=3)
    rng = np.random.default_rng(9)
    # a slowly varying torque error (passes the observer unfiltered) plus white noise
    slow = np.cumsum(rng.normal(0, 1, tau.shape), axis=0)
    slow = (slow - slow.mean(0)) / slow.std(0) * sigma_m
    noisy = tau + slow
    cfg = calibrate(iiwa, t, q, dq, noisy, false_alarm_rate=0.0, margin=1.2)
    rep = replay(iiwa, t, q, dq, noisy, cfg)
    settle = t >= 0.05
    assert rep.ratio_of("score")[settle].max() <= 1 / 1.2 + 1e-9
    assert rep.ratio_of("rows")[settle].max() <= 1 / 1.2 + 1e-9
    assert rep.ratio_of("residual")[settle].max() <= 1 / 1.2 + 1e-9
    assert not rep.collision.any()
    # the fitted σ explains the null-space noise: the score's RMS is about 1
    assert np.sqrt(np.mean(rep.score[settle] ** 2)) == pytest.approx(1.0, rel=0.35)
    # a target false-alarm rate lowers the thresholds and lets that share through
    cfg2 = calibrate(iiwa, t, q, dq, noisy, false_alarm_rate=0.05, margin=1.0)
    rep2 = replay(iiwa, t, q, dq, noisy, cfg2)
    share = np.mean(rep2.ratio_of("score")[settle] > 1.0)
    assert 0.03 <= share <= 0.07
    with pytest.raises(InputError):
        calibrate(iiwa, t, q, dq, noisy, false_alarm_rate=1.5)


def test_null_space_of_result_matches_model(iiwa: RobotModel) -> None:
    """`cond` reported per sample is the conditioning of the task Jacobian there."""
    q = np.zeros(iiwa.n)
    q[1] = 0.02
    res = _hold(Detector(iiwa), q, np.zeros(iiwa.n), 2)[-1]
    assert res.cond == pytest.approx(null_space(iiwa.frame_jacobian(q)).cond, rel=1e-9)
    assert res.cond > 100


def test_calibrated_noise_of_a_joint_the_null_space_never_moves(iiwa: RobotModel) -> None:
    """On the iiwa n_4 ≡ 0: joint 4's σ is undetermined by N. It is reported unobservable
    and gets the pooled σ, within the others' range (it used to come out as ~1e9 Nm)."""
    from detector import fit_noise_model

    t, q, dq, tau = _moving(iiwa, 1500, seed=4, noise=0.0)
    rng = np.random.default_rng(2)
    slow = np.cumsum(rng.normal(0, 1, tau.shape), axis=0)
    noisy = tau + (slow - slow.mean(0)) / slow.std(0) * 0.2
    cfg = calibrate(iiwa, t, q, dq, noisy)
    sigma = np.asarray(cfg.noise_std)
    others = np.delete(sigma, 3)
    assert np.all(np.isfinite(sigma)) and others.min() <= sigma[3] <= others.max()
    rep = replay(iiwa, t, q, dq, noisy, cfg)
    assert fit_noise_model(iiwa, q, rep.tau_ext, cfg).unobservable_joints() == [3]


def test_configure_switches_rule_and_thresholds_live(iiwa: RobotModel) -> None:
    q = _static(iiwa)
    wrench = iiwa.frame_jacobian(q).T @ np.array([40.0, 0, 0, 0, 0, 0])
    det = Detector(iiwa)
    assert _hold(det, q, wrench, 50)[-1].rule == "score"
    det.configure(dataclasses.replace(det.config, rule="residual"))
    res = _hold(det, q, wrench, 5, t0=0.05)[-1]
    assert res.rule == "residual" and res.collision  # the observer kept running
    det.configure(dataclasses.replace(det.config, rule="switching"))
    det.set_contact_task(True)
    assert _hold(det, q, wrench, 1, t0=0.06)[-1].rule == "score"


def test_a_config_that_does_not_fit_changes_nothing(iiwa: RobotModel) -> None:
    """configure() checks everything before it sets anything: a refused config (per-joint
    thresholds of the wrong size, a gain of the wrong size, a task with no null space) leaves
    the detector with its old one, stepping as before (a half-applied config crashed the
    detector service on the next thresholds command)."""
    q = _static(iiwa)
    wrench = iiwa.frame_jacobian(q).T @ np.array([40.0, 0, 0, 0, 0, 0])
    det, ref = Detector(iiwa), Detector(iiwa)
    _hold(det, q, wrench, 20)
    _hold(ref, q, wrench, 20)
    before = det.config
    for bad in ({"residual_threshold": (2.0,) * 5}, {"row_threshold": (1.0,) * 3},
                {"noise_std": (0.1,) * 8}, {"gain": (800.0,) * 6},
                {"task_dims": ("fx", "fy", "fz", "mx", "my", "mz"), "gain": (800.0,) * 8}):
        config = dataclasses.replace(before, **bad)  # valid alone: it is the robot's misfit
        with pytest.raises(NullguardError):
            det.configure(config)
        assert det.config is before, bad
    a, b = _hold(det, q, wrench, 5, t0=0.02)[-1], _hold(ref, q, wrench, 5, t0=0.02)[-1]
    np.testing.assert_array_equal(a.tau_ext, b.tau_ext)
    np.testing.assert_array_equal(a.N, b.N)
    assert a.ratios == b.ratios


def test_compile_kernels_covers_the_inputs_services_meet(iiwa: RobotModel) -> None:
    """After compile_kernels no sample compiles anything, for the arrays the service builds
    from a decoded wire message (a first-sample JIT stalls a live detector for seconds)."""
    from detector import compile_kernels, wire
    from detector._kernels import detector_step

    compile_kernels(iiwa)
    known = set(detector_step.signatures)
    q = np.full(iiwa.n, 0.2)
    msg = wire.decode(wire.State, wire.encode(wire.State(
        1.0, 1, iiwa.joint_names, q.tolist(), [0.0] * iiwa.n, iiwa.gravity(q).tolist())))
    det = Detector(iiwa)
    det.step(1.0, *np.array((msg.position, msg.velocity, msg.effort)))
    det.step(1.001, q, np.zeros(iiwa.n), iiwa.gravity(q))
    assert set(detector_step.signatures) == known


def test_the_contact_level_needs_an_excess_that_lasts(iiwa: RobotModel) -> None:
    """Noise that crosses the contact level for a few samples is no contact: the level starts
    once ρ has stayed above it for contact_hold_s (it flickered a start and an end per
    millisecond on collision-free data: 378 episodes in 12 s); a lasting push starts one."""
    q = np.array([0.0, 0.6, 0.0, -1.2, 0.0, 0.8, 0.0])
    ext = np.zeros((1200, 7))
    for k in range(0, 600, 50):
        ext[k:k + 4, 3] = 0.9  # 4 ms pulses, 46 ms apart: above the contact level, briefly
    ext[800:1100, 3] = 0.8  # a lasting push at 0.8 of the threshold
    t = np.arange(1200) * 1e-3
    tau = iiwa.gravity(q) - ext  # at rest: τ_m = g(q) − τ_ext
    zero = np.zeros_like(ext)
    starts = {}
    for hold in (0.0, 0.02):
        cfg = DetectorConfig(rule="residual", residual_threshold=1.0, contact_hold_s=hold)
        rep = replay(iiwa, t, np.tile(q, (1200, 1)), zero, tau, cfg)
        assert rep.ratio[:600].max() > cfg.contact_ratio  # the pulses cross the level
        starts[hold] = [e.stamp for e in rep.events if (e.level, e.edge) == ("contact", "start")]
        assert not any(e.level == "collision" for e in rep.events)
    assert len(starts[0.0]) >= 12  # each pulse was a contact
    assert len(starts[0.02]) == 1 and 0.82 <= starts[0.02][0] < 0.86, starts
    with pytest.raises(ConfigError, match="contact_hold_s"):
        DetectorConfig(contact_hold_s=-1.0)
