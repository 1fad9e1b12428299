"""The detector service's pure pieces, without Zenoh: the stream guard's verdicts, the health
counters and their `status` message, model resolution."""

from __future__ import annotations

import math

import msgspec
import pytest

from detector import ModelError, RobotModel, wire
from detector.health import StreamHealth
from detector.resolve import info_for, resolve_model
from detector.sequence import Check, StreamGuard, Verdict

pytestmark = pytest.mark.parallel  # offline: scripts/test.sh runs it on every core


def _run(samples, max_gap_s=0.05):
    """Feed (seq, stamp) pairs, accepting each NEXT / RESTART; the verdicts in order."""
    guard, out = StreamGuard(), []
    for seq, stamp in samples:
        check = guard.check(seq, stamp, max_gap_s)
        out.append(check)
        if check.verdict in (Verdict.NEXT, Verdict.RESTART):
            guard.accept(seq, stamp)
        elif check.verdict is Verdict.STAMP:  # received, not processed (as the service)
            guard.refused(seq)
    return out


def test_every_verdict():
    got = _run([(0, 1.000), (1, 1.001), (1, 1.001), (5, 1.005), (3, 1.003), (6, 1.005),
                (7, 1.2), (0, 1.3), (1, 1.301), (2, 1.3005)])
    assert [c.verdict for c in got] == [
        Verdict.NEXT, Verdict.NEXT, Verdict.DUPLICATE, Verdict.NEXT, Verdict.OUT_OF_ORDER,
        Verdict.STAMP, Verdict.NEXT, Verdict.RESTART, Verdict.NEXT, Verdict.STAMP]
    assert got[3] == Check(Verdict.NEXT, dropped=3, gap=False)
    # seq 6 was received (and refused for its stamp): none missing; 0.195 s: a gap
    assert got[6] == Check(Verdict.NEXT, dropped=0, gap=True)


def test_a_refused_sample_is_no_dropped_one():
    """`dropped` counts the seqs never received: every sample refused for its stamp (or by
    the detector) was counted dropped too, a different number each run (434 of a stream
    where every seq arrived). A seq that comes after one refused above it is no loss."""
    guard = StreamGuard()
    guard.accept(10, 1.0)
    for seq, stamp in ((11, 0.9), (12, 0.95)):  # stamps back: refused
        assert guard.check(seq, stamp, 0.05).verdict is Verdict.STAMP
        guard.refused(seq)
    assert guard.check(13, 1.003, 0.05) == Check(Verdict.NEXT)  # 11, 12 came
    assert guard.check(15, 1.005, 0.05) == Check(Verdict.NEXT, dropped=2)  # 13, 14 did not
    guard.refused(20)  # refused by the detector
    assert guard.check(18, 1.008, 0.05) == Check(Verdict.NEXT)  # late, below 20: no loss


def test_seq_back_with_a_later_stamp_is_a_restart_even_without_zero():
    got = _run([(100, 5.0), (101, 5.001), (40, 9.0), (10, 4.0)])
    assert [c.verdict for c in got][2:] == [Verdict.RESTART, Verdict.OUT_OF_ORDER]


def test_a_rejected_sample_leaves_the_guard_unchanged():
    guard = StreamGuard()
    guard.accept(10, 1.0)
    assert guard.check(11, 1.001, 0.05).verdict is Verdict.NEXT  # not accepted (step failed)
    assert guard.check(11, 1.001, 0.05).verdict is Verdict.NEXT  # so it is not a duplicate


def test_health_counts_and_renders_status():
    h = StreamHealth(lag_after=0.05, late_after=0.01)
    for check in _run([(0, 1.0), (1, 1.001), (1, 1.001), (4, 1.004), (2, 1.002), (0, 2.0)]):
        h.count(check)
    h.count_invalid("json", "state: JSON is malformed")
    h.count_invalid("model", "no model", n=3)
    assert h.processed(0.002, 0.003, 1e-5) is None
    assert h.processed(0.020, 0.021, 2e-5) is None  # late, not lagging (18 ms above min)
    assert h.processed(0.080, 0.080, 2e-5) == "lagging"
    assert h.processed(0.010, 0.010, 2e-5) == "caught up"
    status = wire.decode(wire.Status, wire.encode(h.status(1.7e9, ready=True)))
    assert (status.samples, status.invalid, status.dropped, status.duplicates,
            status.out_of_order, status.restarts, status.late) == (4, 4, 2, 1, 1, 1, 2)
    assert status.errors == {"json": 1, "model": 3} and not status.lagging
    assert status.latency_max_s == 0.080 and status.compute_p50_s == pytest.approx(2e-5)
    empty = h.status(1.7e9 + 1, ready=True)  # a fresh window
    assert empty.latency_p50_s is None and empty.samples == 4


def test_restart_measures_latency_afresh():
    h = StreamHealth(lag_after=0.05)
    h.processed(0.0, 0.001, 0.0)
    h.count(Check(Verdict.RESTART))
    assert math.isinf(h.min_e2e)
    assert h.processed(0.0, 0.5, 0.0) is None  # a new clock offset, not a lag


def test_one_sample_stamped_ahead_leaves_no_lag_behind():
    """One sample 200 ms ahead of the stream made every later one "lagging" for good (its
    latency, −200 ms, was the lowest seen); a clock that stepped is adopted after
    ADOPT_AFTER samples in a row; a detector that falls behind is still lagging."""
    from detector.health import ADOPT_AFTER

    h = StreamHealth(lag_after=0.05)
    for _ in range(100):
        assert h.processed(0.001, 0.001, 0.0) is None
    assert h.processed(-0.199, -0.199, 0.0) is None  # the glitch
    for _ in range(1000):
        assert h.processed(0.001, 0.001, 0.0) is None and not h.lagging
    for _ in range(ADOPT_AFTER):  # the robot's clock stepped 0.3 s ahead: a new offset
        assert h.processed(-0.299, -0.299, 0.0) is None
    assert h.min_e2e == -0.299
    assert h.processed(-0.2, -0.2, 0.0) == "lagging"  # 99 ms behind the new offset
    assert h.processed(-0.29, -0.29, 0.0) == "caught up"


def test_rejected_samples_are_not_counted_dropped():
    """A sample received and rejected is invalid, not also dropped (seqs never received)."""
    h = StreamHealth()
    h.processed(0.001, 0.001, 0.0)
    h.count_invalid("length", "effort: expected 7 values")  # seq 11, received
    h.count(Check(Verdict.NEXT, dropped=1))  # seq 12 after 10
    h.processed(0.001, 0.001, 0.0)
    h.count(Check(Verdict.NEXT, dropped=3))  # seq 16 after 12: 13-15 never came
    assert (h.invalid, h.dropped) == (1, 3)


def test_model_resolution_in_order():
    iiwa = RobotModel.preset("iiwa")
    names = iiwa.joint_names
    info = info_for(iiwa, iiwa.urdf_path)
    assert info.preset == "iiwa" and "<robot" in info.urdf
    assert resolve_model(names, info).source == "info"
    assert resolve_model(names, None, robot="iiwa").model.joint_names == names
    panda = RobotModel.preset("panda")
    fingers = ("panda_finger_joint1", "panda_finger_joint2")
    found = resolve_model((*fingers, *panda.joint_names))  # by joint names, fingers locked
    assert found.model.joint_names == panda.joint_names and set(found.locked_joints) == set(
        fingers)
    with pytest.raises(ModelError, match="no preset has joints"):
        resolve_model(("a", "b"), None, "no reply")
    # an info reply that was not valid (a wrong urdf_sha256): no model guessed from the
    # iiwa's joint names (it fell back to the iiwa, silently), nor from --robot
    why = "query nullguard/robot/x/info: info: urdf_sha256 is not the SHA-256 of urdf"
    for robot in (None, "iiwa"):
        with pytest.raises(ModelError, match=r"its info was rejected \(query .*SHA-256 of "
                                             r"urdf\): the robot describes itself wrongly"):
            resolve_model(names, None, why, robot=robot, rejected=True)
    # an info naming a preset whose URDF does not load: that preset, and the log says why
    broken = msgspec.structs.replace(info, urdf="<robot>", urdf_sha256=wire.sha256_hex("<robot>"))
    got = resolve_model(names, broken)
    assert got.source == "preset" and got.model.joint_names == names
    assert got.warning.startswith("info's URDF: ") and "the preset 'iiwa' that its info " \
        "names is used instead" in got.warning


def test_a_robot_setting_that_builds_no_model_stops_the_detector_at_start(tmp_path):
    """`detect --robot` names the model of robots whose info gets no answer: a name that is
    no preset, or a URDF that does not load, is the service's error at start (the command's:
    tests/test_package.py), not a log line at the first such robot, maybe hours later."""
    from detector.service import DetectorService
    from detector.settings import DetectorSettings

    with pytest.raises(ModelError, match="unknown robot 'nosuch': use one of"):
        DetectorService(DetectorSettings.load(robot="nosuch"))  # before any session opens
    broken = tmp_path / "broken.urdf"
    broken.write_text("<robot name='x'><link name='a'/>")
    with pytest.raises(ModelError):
        DetectorService(DetectorSettings.load(robot=str(broken), ee_frame="a"))


def test_log_lines_give_clock_times_and_warn_only_when_late():
    import logging
    import time

    from detector.service import clock_text, latency_log_level

    stamp = 1797581193.7271
    local = time.localtime(stamp)
    assert clock_text(stamp) == (f"{local.tm_hour:02d}:{local.tm_min:02d}:"
                                 f"{local.tm_sec:02d}.727 (stamp 1797581193.727)")
    assert clock_text(12.5) == "stamp 12.500 s"  # a clock that counts from the robot's boot
    assert clock_text(1e17) == "stamp 100000000000000000.000 s"  # beyond localtime's range
    assert latency_log_level(False, 0.004, 0.05) is None
    assert latency_log_level(False, 0.0136, 0.05) == logging.INFO  # a loaded host: a note
    assert latency_log_level(False, 0.06, 0.05) == logging.WARNING
    assert latency_log_level(True, 0.002, 0.05) == logging.WARNING
