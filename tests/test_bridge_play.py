"""`nullguard play` / `record` at their edges, with the real components: a ROS 2 bag
(rosbags' Writer) whose driver restarts is played part by part over a real Zenoh session
(loopback, explicit endpoints), the detector's own `StreamGuard` judging what arrives; a
nullguard recording of a Panda (a real `Recorder`) refused for another robot; an empty
recording; non-positive record durations."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import zenoh
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from bridge.play import Player, load_track
from bridge.producer import RobotPublisher
from bridge.record import Recorder
from detector import RobotModel, wire
from detector.errors import InputError
from detector.sequence import StreamGuard, Verdict
from detector.settings import RobotSettings
from detector.transport import Keys, explicit_config
from server.cli import main
from server.testing import free_port

JS = "sensor_msgs/msg/JointState"
TS = get_typestore(Stores.ROS2_HUMBLE)
BASE_NS = 1_765_650_000_000_000_000


def write_bag(path, names, stamps_ns, log_ns, q, dq, tau):
    Time, Header = TS.types["builtin_interfaces/msg/Time"], TS.types["std_msgs/msg/Header"]
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conn = w.add_connection("/joint_states", JS, typestore=TS)
        for k, stamp in enumerate(stamps_ns):
            sec, nsec = divmod(int(stamp), 10**9)
            w.write(conn, int(log_ns[k]), TS.serialize_cdr(TS.types[JS](
                Header(Time(sec, nsec), ""), list(names), q[k], dq[k], tau[k]), JS))
    return path


def _one_line_error(capsys, argv) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("nullguard: error: ") and "\n" not in err and "Traceback" not in err
    return err


def test_a_recorded_restart_is_played_part_by_part_with_increasing_stamps(tmp_path, iiwa):
    """The driver restarts after 200 samples (its stamps go 179 ms back): play sends the
    two parts in recorded order, paced, each with fresh stamps after the last one sent and
    seq from 0, which the detector's guard takes as one restart, not 200 stale stamps."""
    rng = np.random.default_rng(0)
    n, cut = 400, 200
    rel = np.arange(n) * 1_000_000
    rel[cut:] = rel[cut:] - rel[cut] + 20_000_000
    rel[cut + 50] += 300_000  # some jitter: its spacing must survive the shift
    q, dq, tau = rng.normal(size=(3, n, iiwa.n))
    bag = write_bag(tmp_path / "restart", iiwa.joint_names, BASE_NS + rel,
                    BASE_NS + np.arange(n) * 1_000_000 + 150_000, q, dq, tau)
    track = load_track(bag, iiwa)

    port = free_port()
    keys = Keys(f"play{port}")
    session = zenoh.open(explicit_config(listen=[f"tcp/127.0.0.1:{port}"]))
    sub = session.declare_subscriber(keys.state("*"), zenoh.handlers.FifoChannel(4096))
    try:
        player = Player(RobotSettings.load(prefix=keys.prefix), track, iiwa, session=session)
        began = time.monotonic()
        assert player.run(threading.Event()) == n
        took = time.monotonic() - began
        got, deadline = [], time.monotonic() + 10
        while len(got) < n and time.monotonic() < deadline:
            s = sub.try_recv()
            if s is None:
                time.sleep(0.01)
                continue
            got.append(wire.State.from_json(s.payload.to_bytes()))
    finally:
        sub.undeclare()
        session.close()
    assert len(got) == n and took > 0.35  # paced: no burst of the second part
    stamps = np.array([m.stamp for m in got])
    assert np.all(np.diff(stamps) > 0), "stamps go back"
    assert track.parts() == [slice(0, cut), slice(cut, n)]
    assert track.duration == pytest.approx(0.199 + 0.199, abs=1e-6)  # float s at 1.7e9
    for part in track.parts():  # the recorded spacing, bit for bit, within each part
        np.testing.assert_array_equal(np.diff(stamps[part]), np.diff(track.stamp[part]))
    assert [m.seq for m in got] == [*range(cut), *range(n - cut)]
    np.testing.assert_array_equal([m.effort for m in got], tau)
    guard, verdicts = StreamGuard(), []
    for m in got:
        verdicts.append(guard.check(m.seq, m.stamp, 0.05))
        guard.accept(m.seq, m.stamp)
    assert [k for k, v in enumerate(verdicts) if v.verdict is not Verdict.NEXT] == [cut]
    assert verdicts[cut].verdict is Verdict.RESTART
    assert not any(v.gap or v.dropped for v in verdicts)


def test_a_bag_with_neighbours_swapped_is_played_in_stamp_order(tmp_path, iiwa, caplog):
    """A driver that stamps in one thread and publishes in another logs some neighbours
    swapped (stamps 1 ms back), and repeats a message now and then: play sent them as
    logged, the detector discarded every other sample (3000 of 8000) and raised a false
    collision, while `analyze` sorted them. play now reads a bag as analyze does: each part
    in stamp order, a repeated stamp once, and says so."""
    rng = np.random.default_rng(1)
    n = 300
    rel = np.arange(n) * 1_000_000
    order = np.arange(n)
    order[100:200] = order[100:200].reshape(-1, 2)[:, ::-1].ravel()  # pairs swapped
    order = np.insert(order, 250, order[249])  # one message logged twice
    q, dq, tau = rng.normal(size=(3, n, iiwa.n))
    bag = write_bag(tmp_path / "swapped", iiwa.joint_names, BASE_NS + rel[order],
                    BASE_NS + np.arange(len(order)) * 1_000_000 + 150_000, q[order],
                    dq[order], tau[order])
    with caplog.at_level("WARNING", logger="nullguard.play"):
        track = load_track(bag, iiwa)
    assert "its stamps step back 50 times within a part: its messages are sent in stamp " \
        "order; 1 that repeat a stamp are not sent" in caplog.text
    np.testing.assert_array_equal(track.stamp, (BASE_NS + rel) * 1e-9)
    np.testing.assert_array_equal(track.tau_m, tau)
    np.testing.assert_array_equal(track.seq, np.arange(n))


def test_play_waits_for_a_detector_before_its_first_sample(tmp_path, iiwa):
    """A detector whose link to play came up seconds after play began (Zenoh's reconnect
    back-off) missed the recording's start, and every count said nothing was lost: play
    waits for a detector on the bus (`--wait-detector`, default 10 s) first."""
    rng = np.random.default_rng(2)
    n = 50
    q, dq, tau = rng.normal(size=(3, n, iiwa.n))
    rel = np.arange(n) * 1_000_000
    track = load_track(write_bag(tmp_path / "w", iiwa.joint_names, BASE_NS + rel,
                                 BASE_NS + rel, q, dq, tau), iiwa)
    keys = Keys(f"wait{free_port()}")
    session = zenoh.open(explicit_config())
    got: list[float] = []
    sub = session.declare_subscriber(keys.state("*"), lambda s: got.append(time.monotonic()))
    player = Player(RobotSettings.load(prefix=keys.prefix), track, iiwa, session=session)
    done: list[int] = []
    thread = threading.Thread(target=lambda: done.append(player.run(threading.Event(), 10.0)))
    token = None
    try:
        thread.start()
        time.sleep(1.5)
        assert not got and thread.is_alive()  # waiting
        at = time.monotonic()
        token = session.liveliness().declare_token(keys.service("detector"))
        thread.join(15)
        assert done == [n]
        deadline = time.monotonic() + 5
        while len(got) < n and time.monotonic() < deadline:
            time.sleep(0.01)
        assert len(got) == n and got[0] >= at
    finally:
        if token is not None:
            token.undeclare()
        sub.undeclare()
        session.close()


def test_play_takes_the_robot_of_a_sim_run_recording(tmp_path, capsys):
    """A `nullguard sim run` .npz names its robot (analyze reads it); play said that only a
    nullguard MCAP does, and wanted --robot."""
    import dataclasses

    from sim import run_scenario
    from sim.recording import ARRAYS

    full = run_scenario("free_motion", seed=0)
    short = dataclasses.replace(full, **{a: getattr(full, a)[:300].copy() for a in ARRAYS})
    path = short.save(tmp_path / "run.npz")
    assert main(["play", str(path), "--wait-detector", "0", "--rate", "10", "--zenoh-connect",
                 "", "--zenoh-listen", f"tcp/127.0.0.1:{free_port()}"]) == 0
    assert "published 300 state samples" in capsys.readouterr().out


def _record_panda(out, n=40):
    """A nullguard recording of a Panda's state, made by the real Recorder."""
    panda = RobotModel.preset("panda")
    port = free_port()
    prefix = f"recp{port}"
    session = zenoh.open(explicit_config(listen=[f"tcp/127.0.0.1:{port}"]))
    stop = threading.Event()
    rec = Recorder(RobotSettings.load(prefix=prefix, robot_id="arm0"), out, None,
                   session=session)
    th = threading.Thread(target=rec.run, args=(stop,), kwargs={"progress": False})
    th.start()
    robot = None
    try:
        assert rec.ready.wait(20.0)
        robot = RobotPublisher(session, prefix, "arm0", panda)
        q0 = 0.5 * (panda.lower + panda.upper)
        for k in range(n):
            robot.publish(time.time(), k + 1, q0, np.zeros(panda.n), panda.gravity(q0))
            time.sleep(0.002)
        deadline = time.monotonic() + 10
        while rec.stats.by_topic.get("state", 0) < n and time.monotonic() < deadline:
            time.sleep(0.02)
    finally:
        stop.set()
        th.join(20)
        if robot is not None:
            robot.close()
        session.close()
    assert rec.stats.by_topic.get("state") == n
    return panda


def test_play_refuses_a_recording_of_another_robot(tmp_path, iiwa, capsys):
    out = tmp_path / "panda.mcap"
    panda = _record_panda(out)
    with pytest.raises(InputError, match="are not those of iiwa") as exc:
        load_track(out, iiwa)
    assert str(out) in str(exc.value) and "panda_joint1" in str(exc.value)
    err = _one_line_error(capsys, ["play", str(out), "--robot", "iiwa"])
    assert "missing ['lbr_iiwa_joint_1'" in err and "recorded: panda" in err, err
    fingers = ("panda_finger_joint1", "panda_finger_joint2")
    assert load_track(out, panda, locked_joints=fingers).names == panda.joint_names
    assert load_track(out, None).names == panda.joint_names  # its own recorded info


def test_record_rejects_non_positive_durations_and_warns_when_empty(tmp_path, capsys):
    port = free_port()
    out = tmp_path / "r0.mcap"
    argv = ["record", "--out", str(out), "--no-ros2-bag", "--quiet", "--prefix",
            f"empty{port}", "--zenoh-listen", f"tcp/127.0.0.1:{port}", "--zenoh-connect", ""]
    for bad in ("0", "-1"):
        err = _one_line_error(capsys, [*argv, "--duration", bad])
        assert "--duration must be a positive number" in err, err
        assert not out.exists()
    assert main([*argv, "--duration", "0.3"]) == 0  # nobody publishes
    text = capsys.readouterr()
    assert ": 0 messages" in text.out
    assert text.err.startswith("nullguard: warning: ") and "holds no messages" in text.err
    err = _one_line_error(capsys, ["play", str(out)])
    assert str(out) in err and "holds no messages" in err and "ROS 2" not in err, err


def test_record_warns_when_it_got_no_state_of_the_robot(tmp_path, capsys):
    """Only the detector's output reached it (alerts): the recording is of no use to
    analyze or play, and record said nothing (exit 0)."""
    from server.testing import SyntheticRobot

    port = free_port()
    prefix = f"nostate{port}"
    session = zenoh.open(explicit_config(listen=[f"tcp/127.0.0.1:{port}"]))
    robot = SyntheticRobot(session, prefix=prefix)
    stop = threading.Event()

    def alerts() -> None:
        while not stop.wait(0.05):
            robot.alert("start")

    thread = threading.Thread(target=alerts)
    thread.start()
    try:
        out = tmp_path / "r.mcap"
        assert main(["record", "--out", str(out), "--no-ros2-bag", "--quiet", "--prefix",
                     prefix, "--zenoh-connect", f"tcp/127.0.0.1:{port}", "--zenoh-listen", "",
                     "--duration", "1.5"]) == 0
    finally:
        stop.set()
        thread.join()
        robot.close()
        session.close()
    err = capsys.readouterr().err
    assert "holds no `state` of the robot, only ['alert'" in err, err
