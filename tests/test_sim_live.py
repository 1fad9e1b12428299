"""The live loop: commands between steps, looping, resets, pacing (real PyBullet)."""

from __future__ import annotations

import os
import threading
import time

import numpy as np
import pytest
from conftest import iiwa_urdf_text

from detector.errors import ConfigError, InputError
from sim.live import RESET_GAP_S, LiveSim
from sim.scenario import parse_scenario

SHORT = parse_scenario({
    "name": "short", "duration_s": 0.2,
    "trajectory": {"waypoints": [[5, 5, -5, 5, -5, 5, -5], [10, 10, -10, 20, 0, -10, 0]],
                   "segment_s": 0.2},
    "wrench": {"kind": "constant", "wrench": [0, 0, -10, 0, 0, 0]},
})


def test_commands_apply_between_steps_and_loop_continues():
    samples = []
    script = {}

    def on_sample(s):
        samples.append(s)
        action = script.get(s.seq)
        if action:
            action()

    with LiveSim(SHORT, rate=0, on_sample=on_sample, return_s=0.1) as sim:
        script[49] = lambda: sim.inject("lbr_iiwa_link_4", [0, 0, 0.05], [0, 30, 0], 0.02)
        script[99] = lambda: sim.set_wrench([1, 2, 3, 0.1, 0.2, 0.3])
        script[149] = lambda: sim.set_error(5.0)
        script[179] = lambda: sim.set_wrench(None)
        assert sim.run(max_steps=700) == 700
        st = sim.stats()
    t = np.array([s.t for s in samples])
    np.testing.assert_allclose(np.diff(t), 1e-3, atol=1e-12)  # one clock across the loop
    assert [s.seq for s in samples] == list(range(700))
    active = np.array([s.active for s in samples])
    np.testing.assert_array_equal(np.flatnonzero(active >= 0), np.arange(50, 70))
    assert samples[50].F_c.tolist() == [0, 30, 0] and np.isfinite(samples[50].contact_point).all()
    assert samples[99].F_e.tolist() == [0, 0, -10, 0, 0, 0]
    assert samples[100].F_e.tolist() == [1, 2, 3, 0.1, 0.2, 0.3]
    np.testing.assert_array_equal(samples[149].tau_m, samples[149].tau_cmd)
    assert np.abs(samples[150].tau_m - samples[150].tau_cmd).max() > 0
    assert samples[180].F_e.tolist() == [0, 0, -10, 0, 0, 0]  # profile back (inside the pass)
    assert samples[250].F_e.tolist() == [0] * 6  # the return to the start: no F_e
    # after 0.2 s scenario + 0.1 s return, the scenario restarted without a jump in q
    assert st.loops == 2 and st.steps == 700
    q = np.array([s.q_true for s in samples])
    assert np.abs(np.diff(q, axis=0)).max() < 1e-2  # fast (≈ 5 rad/s) but no teleport
    np.testing.assert_allclose(samples[300].q_des, samples[0].q_des, atol=1e-12)
    assert samples[350].F_e.tolist() == [0, 0, -10, 0, 0, 0]


def test_pause_reset_and_load():
    samples = []
    with LiveSim(SHORT, rate=0, on_sample=samples.append) as sim:
        sim.run(max_steps=100)
        sim.reset()
        sim.run(max_steps=10)
        assert samples[100].t == pytest.approx(samples[99].t + RESET_GAP_S)
        np.testing.assert_array_equal(samples[100].q_true, samples[0].q_true)
        np.testing.assert_array_equal(samples[100].tau_m, samples[0].tau_m)
        sim.load("free_motion", loop=False)
        sim.run(max_steps=5)
        assert sim.scenario.name == "free_motion" and sim.loop is False
        assert samples[-1].F_e.tolist() == [0] * 6 and samples[-5].t > samples[109].t
        info = sim.info()
        assert info["robot"] == "iiwa" and len(info["joint_names"]) == 7
        with pytest.raises(ConfigError, match="unknown link") as err:
            sim.inject("no_link", [0, 0, 0], [1, 0, 0])
        assert "random:SEED" not in str(err.value)  # a push, not a scenario of another robot
        # the base moves with no joint: a force there causes no joint torque (it was applied,
        # counted, and no detector could ever see it)
        with pytest.raises(ConfigError, match=r"link 'lbr_iiwa_link_0' does not move with any "
                                              r"joint.*links that move: \['lbr_iiwa_link_1'"):
            sim.inject("lbr_iiwa_link_0", [0, 0, 0], [1, 0, 0])
        sim.load(SHORT.with_changes(collisions=[{"link": "lbr_iiwa_link_0", "force": [
            50, 0, 0], "start": 0.01, "duration": 0.01}]))
        sim.run(max_steps=3)  # (a scenario is built by the loop, which reports its error)
        assert "collisions.0.link: link 'lbr_iiwa_link_0' does not move" in \
            sim.last_command_error
        assert sim.scenario.name == "free_motion"
        with pytest.raises(InputError, match="force"):
            sim.inject("lbr_iiwa_link_3", [0, 0, 0], [1, 0])
        with pytest.raises(ConfigError, match="shape"):
            sim.inject("lbr_iiwa_link_3", [0, 0, 0], [1, 0, 0], shape="square")
        with pytest.raises(InputError, match="wrench"):
            sim.set_wrench([1, 2, 3])
        # a scenario that fails to build in the loop thread is reported, the loop goes on
        bad = SHORT.with_changes(name="beyond", trajectory={
            "waypoints": [[5, 5, -5, 170, -5, 5, -5]], "segment_s": 0.2})
        sim.load(bad)
        n = len(samples)
        sim.run(max_steps=3)
        assert len(samples) == n + 3 and "outside the limits" in sim.last_command_error
        assert sim.scenario.name == "free_motion"
        # a scenario of another robot is refused at once (its detector, its description and
        # the views were made for this one), whatever its name
        for other in (SHORT.with_changes(robot={"name": "panda"}),
                      SHORT.with_changes(robot={"name": "iiwa", "ee_frame": "lbr_iiwa_link_5"})):
            with pytest.raises(ConfigError, match="this simulator runs 'iiwa'"):
                sim.load(other)
        sim.run(max_steps=3)
        assert sim.scenario.name == "free_motion" and sim.model.name == "iiwa"


def test_reset_while_paused_keeps_the_stamps_on_the_wall_clock():
    """The paused time stays in the stamps across a reset or a scenario switch made while
    paused (it was dropped: the stream then ran seconds behind the wall clock for good)."""
    got, seen = [], []

    def on_sample(s):
        got.append(s.t)
        seen.append(time.perf_counter())

    with LiveSim(SHORT, rate=1.0, on_sample=on_sample) as sim:
        sim.start()
        time.sleep(0.2)
        for switch in (sim.reset, lambda: sim.load("free_motion")):
            sim.pause()
            time.sleep(0.5)
            switch()
            sim.resume()
            time.sleep(0.2)
        sim.stop()
        st = sim.stats()
    assert sim.error is None and st.steps == len(got)
    t = np.array(got)
    jumps = np.diff(t)
    assert np.sum(jumps > 0.5) == 2, jumps[jumps > 2e-3]  # ≥ 0.5 s paused + RESET_GAP_S each
    # the stream ends as far from its start as the wall clock (within the loop's lag bound)
    behind = (seen[-1] - seen[0]) - (t[-1] - t[0])
    assert -0.02 < behind < sim.max_lag_s + 0.02, behind


def test_real_time_pacing_in_a_thread_with_pause():
    got = []
    seen = []

    def on_sample(s):
        got.append(s)
        seen.append(time.perf_counter())

    with LiveSim(SHORT, rate=1.0, on_sample=on_sample) as sim:
        t0 = time.perf_counter()
        sim.start()
        time.sleep(0.4)
        sim.pause()
        time.sleep(0.1)
        n_paused = len(got)
        time.sleep(0.2)
        assert len(got) - n_paused <= 2 and sim.paused
        sim.resume()
        time.sleep(0.2)
        sim.stop()
        wall = time.perf_counter() - t0
        st = sim.stats()
    assert sim.error is None
    assert st.steps == len(got) and wall > 0.9
    # one clock: stamps are dt apart except across the pause, where they skip the paused
    # time (and across the loop's own stalls on a loaded machine, each a lag reset), so the
    # last stamp is as far from the first as the wall clock says
    t = np.array([s.t for s in got])
    steps = np.diff(t)
    jumps = np.flatnonzero(np.abs(steps - 1e-3) > 1e-9)
    assert len(jumps) == 1 + st.lag_resets, (steps[jumps], st)
    assert np.sum((steps > 0.25) & (steps < 0.5)) >= 1, steps[jumps]
    # the loop may be behind its schedule by up to max_lag_s (catching up) at the end
    behind = (seen[-1] - seen[0]) - (t[-1] - t[0])
    assert -0.02 < behind < sim.max_lag_s + 0.02, behind
    # ≈ 0.6 s of unpaused wall time at real time → ≈ 600 samples, never more
    assert len(got) <= 650, len(got)
    if os.getloadavg()[0] < (os.cpu_count() or 1):
        # timing bounds only mean something when the machine is not oversubscribed
        assert len(got) >= 500, (len(got), st)
        assert st.step_p50_s < 1e-3 and st.overruns < 0.1 * st.steps
        assert st.slack_p50_s > 0  # the loop sleeps between steps, it does not spin


def test_callback_error_stops_the_thread():
    def boom(_s):
        raise RuntimeError("callback failed")

    with LiveSim(SHORT, rate=0, on_sample=boom) as sim:
        sim.start()
        for _ in range(100):
            if not sim.running:
                break
            time.sleep(0.01)
        assert not sim.running and isinstance(sim.error, RuntimeError)


def test_real_time_class_for_the_paced_loop_only_while_it_runs():
    """`realtime=True`: the loop thread runs in SCHED_FIFO when the OS allows it (root here
    on CI), the process's other threads (here one of ours) one priority below, and all are
    back in the normal class afterwards; an unpaced run never asks for it."""
    from sim.live import RT_PRIORITY

    done = threading.Event()
    helper = threading.Thread(target=done.wait, daemon=True)
    helper.start()
    other = helper.native_id

    def policies(tid: int) -> tuple[int, int]:
        return os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority

    seen: list[tuple[tuple[int, int], tuple[int, int]]] = []
    try:
        with LiveSim(SHORT, rate=1.0, realtime=True,
                     on_sample=lambda s: seen.append((policies(0), policies(other)))) as sim:
            sim.run(max_steps=50)  # in this thread
            assert len(seen) == 50 and sim.scheduling is not None
            if sim.scheduling.startswith("SCHED_FIFO"):
                assert set(seen) == {((os.SCHED_FIFO, RT_PRIORITY),
                                      (os.SCHED_FIFO, RT_PRIORITY - 1))}
            else:  # refused: said why, and stepped at normal priority
                assert sim.scheduling.startswith("normal (")
                assert set(seen) == {((os.SCHED_OTHER, 0), (os.SCHED_OTHER, 0))}
            assert policies(0) == policies(other) == (os.SCHED_OTHER, 0)
    finally:
        done.set()
    with LiveSim(SHORT, rate=0, realtime=True) as fast:
        fast.run(max_steps=10)
        assert fast.scheduling is None


def test_a_second_real_time_loop_leaves_the_first_ones_priority():
    """Two paced real-time loops in one process: the second one's helper threads are the
    process's other threads, but not the first loop's (already real-time): it keeps its
    priority during and after the second run."""
    from sim.live import RT_PRIORITY

    with LiveSim(SHORT, rate=1.0, realtime=True) as first, \
            LiveSim(SHORT, rate=1.0, realtime=True) as second:
        first.start()
        for _ in range(200):
            if first.stats().steps > 5:
                break
            time.sleep(0.01)
        tid = first._thread.native_id
        if not (first.scheduling or "").startswith("SCHED_FIFO"):
            pytest.skip(f"no real-time class here: {first.scheduling}")
        seen: list[tuple[int, int]] = []
        second.on_sample = lambda s: seen.append(
            (os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority))
        second.run(max_steps=30)
        assert set(seen) == {(os.SCHED_FIFO, RT_PRIORITY)}
        assert (os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority) == \
            (os.SCHED_FIFO, RT_PRIORITY)


def test_another_robot_gets_a_random_scenario_that_fits_it():
    """The shipped scenarios are the iiwa's: with another robot the error says how to get one
    that fits, and `random:SEED` (as `sim run` took it) works live too (`sim serve`, demo)."""
    with pytest.raises(ConfigError, match=r"outside the limits of panda_joint.*random:SEED"):
        LiveSim("paper", robot="panda")
    samples = []
    with LiveSim("random:3", robot="panda", rate=0, on_sample=samples.append) as sim:
        assert sim.model.name == "panda" and sim.scenario.name.startswith("random")
        sim.run(max_steps=5)
        sim.load("random:4")  # another of the same robot
        sim.run(max_steps=5)
        with pytest.raises(ConfigError, match="integer seed"):
            sim.load("random:x")
    assert len(samples) == 10 and len(samples[-1].q_true) == 7


def test_random_seed_loaded_live_is_made_for_the_urdf_robot_running(tmp_path):
    """`cmd/sim/scenario random:SEED` on a simulator of a URDF robot (its frame, a locked
    joint) makes one for that robot: it was made for the iiwa and refused as another robot's."""
    from sim.generator import random_scenario

    urdf = tmp_path / "cell.urdf"
    urdf.write_text(iiwa_urdf_text().replace("lbr_iiwa_", "cell_"))
    start = random_scenario(2, robot=str(urdf), ee_frame="cell_link_7",
                            locked_joints=("cell_joint_7",))
    samples = []
    with LiveSim(start, rate=0, on_sample=samples.append) as sim:
        sim.run(max_steps=3)
        sim.load("random:9")
        sim.run(max_steps=3)
        assert sim.scenario.name == "random_9" and sim.scenario.robot == start.robot
        assert {c.link for c in sim.scenario.collisions} <= set(sim.model.link_names)
    assert len(samples[-1].q_true) == 6


def test_a_scenario_file_of_a_urdf_robot_loads_again_by_its_relative_path(tmp_path):
    """A scenario file whose [robot] gives only a URDF, by a path relative to the file: the
    robot is that URDF wherever the file is loaded from, named after it. Switching to the
    running file was refused as "for robot 'iiwa'" (the default name), and with a name as
    "(another URDF)" (the relative path against an absolute one)."""
    import shutil


    (tmp_path / "cellarm.urdf").write_text(iiwa_urdf_text())
    body = ('duration_s = 0.2\n[robot]\nurdf = "cellarm.urdf"\nee_frame = "lbr_iiwa_link_7"\n'
            '[trajectory]\nwaypoints = [[0, 10, 0, -30, 0, 20, 0]]\n')
    (tmp_path / "cell.toml").write_text(body)
    (tmp_path / "sub").mkdir()
    shutil.copy(tmp_path / "cellarm.urdf", tmp_path / "sub" / "cellarm.urdf")  # another file
    (tmp_path / "sub" / "cell.toml").write_text(body)
    with LiveSim(tmp_path / "cell.toml", rate=0) as sim:
        assert sim.scenario.robot.name == "cellarm"
        assert sim.scenario.robot.urdf == str((tmp_path / "cellarm.urdf").resolve())
        sim.load(str(tmp_path / "cell.toml"))  # the running file: the same robot
        with pytest.raises(ConfigError, match=r"is for robot 'cellarm' \(another URDF\); this "
                                              r"simulator runs 'cellarm'"):
            sim.load(str(tmp_path / "sub" / "cell.toml"))
        sim.run(max_steps=3)
        assert sim.last_command_error is None
