"""`nullguard analyze` against independent implementations: bags written by rosbags' own
Writer (sqlite3 and mcap storage) from a simulated run give the events that
`detector.replay` gives on the original arrays (collisions released after
`AUTO_RESET_S`, the offline default); messy bags (joint order, extra joints, effort sign,
jitter, gaps, a driver restart) and broken ones (truncated, corrupt, no topic, no effort,
NaN, an --out that is a file)."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from bridge.analyze import AUTO_RESET_S, analyze
from detector import DetectorConfig, Event, calibrate, replay
from detector.errors import InputError
from server.cli import main

pytestmark = pytest.mark.parallel  # offline: scripts/test.sh runs it on every core

JS = "sensor_msgs/msg/JointState"
BASE_NS = 1_765_650_000_000_000_000
CAL = (0.0, 5.5)  # the paper scenario's first collision starts at 6.0 s
TS = get_typestore(Stores.ROS2_HUMBLE)  # another store than nullguard's (Jazzy): same bytes


def joint_state(stamp_ns, names, q, dq, tau):
    Time, Header = TS.types["builtin_interfaces/msg/Time"], TS.types["std_msgs/msg/Header"]
    sec, nsec = divmod(int(stamp_ns), 10**9)
    return TS.serialize_cdr(TS.types[JS](Header(Time(sec, nsec), "base"), list(names),
                                         np.asarray(q, float), np.asarray(dq, float),
                                         np.asarray(tau, float)), JS)


def write_bag(path: Path, rec, plugin=StoragePlugin.SQLITE3, stamps_ns=None, rows=None,
              names=None, perm=None, extra=0, effort_sign=1.0, topic="/joint_states",
              no_effort=False, log_ns=None, gripper_every=0) -> Path:
    """`rec` as a rosbag2 bag: header stamps `stamps_ns`, log (receive) times `log_ns`
    (default 150 µs after the stamps; readers return messages in log time order);
    `gripper_every` > 0: another device's JointState (two fingers) on the same topic after
    every that many samples."""
    stamps_ns = stamps_ns if stamps_ns is not None else BASE_NS + np.round(
        rec.t * 1e9).astype(np.int64)
    log_ns = stamps_ns + 150_000 if log_ns is None else log_ns
    rows = range(rec.n_samples) if rows is None else rows
    names = list(rec.joint_names) + [f"extra_{i}" for i in range(extra)]
    perm = np.arange(len(names)) if perm is None else perm
    with Writer(path, version=9, storage_plugin=plugin) as w:
        conn = w.add_connection(topic, JS, typestore=TS)
        for k in rows:
            pad = np.full(extra, 0.5)
            q, dq = np.r_[rec.q[k], pad][perm], np.r_[rec.dq[k], pad][perm]
            tau = (effort_sign * np.r_[rec.tau_m[k], pad])[perm]
            w.write(conn, int(log_ns[k]),
                    joint_state(stamps_ns[k], np.array(names)[perm], q, dq,
                                [] if no_effort else tau))
            if gripper_every and k % gripper_every == 0:
                w.write(conn, int(log_ns[k]) + 1000,
                        joint_state(stamps_ns[k], ["finger_1", "finger_2"], [0.01, 0.01],
                                    [0.0, 0.0], [1.5, 1.5]))
    return path


@pytest.fixture(scope="module")
def rec():
    """The paper scenario cut after its third collision (8.5 s), to keep the tests short."""
    from sim import run_scenario
    from sim.recording import ARRAYS

    full = run_scenario("paper", seed=0)
    return dataclasses.replace(full, **{a: getattr(full, a)[:8500].copy() for a in ARRAYS})


@pytest.fixture(scope="module")
def bags(rec, tmp_path_factory):
    """The run as rosbags writes it, in both storages."""
    root = tmp_path_factory.mktemp("bags")
    return {p: write_bag(root / p.name.lower(), rec, p)
            for p in (StoragePlugin.SQLITE3, StoragePlugin.MCAP)}


@pytest.fixture(scope="module")
def reference(rec, iiwa):
    """Events of detector.replay on the simulator's own arrays, calibrated on CAL, with the
    offline release of a collision (analyze's default), on the stamps as a bag holds them
    (whole ns: the release after exactly 0.3 s may fall a sample either side of rec.t)."""
    t = np.round(rec.t * 1e9) * 1e-9
    span = (t >= CAL[0]) & (t < CAL[1])
    cfg = calibrate(iiwa, t[span], rec.q[span], rec.dq[span], rec.tau_m[span],
                    config=DetectorConfig(auto_reset_s=AUTO_RESET_S))
    return replay(iiwa, t, rec.q, rec.dq, rec.tau_m, cfg).events


def assert_same_events(an, ref):
    got = an.result.events
    assert [(e.level, e.edge, e.rule) for e in got] == [(e.level, e.edge, e.rule) for e in ref]
    assert any(e.level == "collision" for e in ref)
    np.testing.assert_allclose([e.stamp for e in got], [e.stamp for e in ref], atol=1e-9)
    np.testing.assert_allclose([e.peak_score for e in got], [e.peak_score for e in ref],
                               rtol=1e-6)
    np.testing.assert_allclose([d["stamp"] for d in an.events()],
                               [BASE_NS * 1e-9 + e.stamp for e in ref], atol=1e-6)


@pytest.mark.parametrize("plugin", [StoragePlugin.SQLITE3, StoragePlugin.MCAP])
def test_rosbags_bag_gives_replay_events(bags, reference, iiwa, plugin):
    bag = bags[plugin]
    an = analyze(bag, iiwa, calibration=CAL)
    assert an.stream.storage == f"rosbag2/{plugin.name.lower()}"
    assert len(an.regular.segments) == 1 and not an.regular.segments[0].resampled
    assert_same_events(an, reference)
    if plugin == StoragePlugin.MCAP:  # the storage file alone is an MCAP file
        assert_same_events(analyze(next(bag.glob("*.mcap")), iiwa, calibration=CAL), reference)


def test_every_collision_episode_is_reported_unless_latched(bags, iiwa):
    """The live detector latches a collision until an operator clears it; a recording has
    none, so analyze releases it and the paper's three collisions are three episodes."""
    def starts(events):
        return [e.stamp for e in events if e.level == "collision" and e.edge == "start"]

    bag = bags[StoragePlugin.MCAP]
    an = analyze(bag, iiwa, calibration=CAL)
    assert an.config.auto_reset_s == AUTO_RESET_S and an.release == "default"
    got = starts(an.result.events)
    assert len(got) == 3 and all(a <= s < a + 0.1 for a, s in zip((6.0, 6.9, 7.8), got,
                                                                    strict=True)), got
    held = analyze(bag, iiwa, calibration=CAL, latch=True)  # as live: the first one only
    assert held.config.auto_reset_s is None and held.report()["collision_release"] == {
        "auto_reset_s": None, "source": "latch"}
    assert len(starts(held.result.events)) == 1
    own = analyze(bag, iiwa, calibration=CAL, config=DetectorConfig(auto_reset_s=2.0))
    assert own.config.auto_reset_s == 2.0 and own.release == "config"  # 2 s: C1 holds on
    assert len(starts(own.result.events)) < 3


def test_a_driver_restart_is_a_new_part_analyzed_in_order_of_arrival(tmp_path, rec, iiwa,
                                                                      capsys):
    """At 4.5 s the driver restarts: its stamps start again 0.2 s after the first one. The
    two parts are analyzed one after the other (a fresh detector for the second, as the
    live detector does on a restart), never merged by stamp."""
    cut = 4500
    rel_ns = np.round(rec.t * 1e9).astype(np.int64)
    rel_ns[cut:] = rel_ns[cut:] - rel_ns[cut] + 200_000_000
    arrival_ns = BASE_NS + np.round(rec.t * 1e9).astype(np.int64) + 150_000
    bag = write_bag(tmp_path / "restart", rec, StoragePlugin.MCAP, stamps_ns=BASE_NS + rel_ns,
                    log_ns=arrival_ns)
    out = tmp_path / "out"
    assert main(["analyze", str(bag), "--robot", "iiwa", "--calibrate", "0:4", "--quiet",
                 "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "1 segment(s)" not in text and "1 restart(s), 0 repeated stamps dropped" in text
    assert "the stamps went back 4.299 s (to 1765650000.200000)" in text, text
    report = json.loads((out / "analysis.json").read_text())
    timing = report["timing"]
    assert timing["segments"] == 2 and timing["gaps"] == [] and timing["dropped"] == 0
    assert [r["stamp_s"] for r in timing["restarts"]] == pytest.approx([0.2], abs=1e-9)
    assert report["duration_s"] == pytest.approx((cut - 1 + rec.n_samples - cut - 1) * 1e-3,
                                                 abs=1e-6)

    # the reference: each part replayed by a fresh detector, with the analysis's config
    cfg = DetectorConfig.from_dict(report["config"])
    t = rel_ns * 1e-9
    first = replay(iiwa, t[:cut], rec.q[:cut], rec.dq[:cut], rec.tau_m[:cut], cfg)
    second = replay(iiwa, t[cut:], rec.q[cut:], rec.dq[cut:], rec.tau_m[cut:], cfg)
    def peaks(level):  # of the episode open at the cut, since its start
        start = [e.stamp for e in first.events if e.level == level and e.edge == "start"][-1]
        return first.score[first.t >= start].max(), first.ratio[first.t >= start].max()

    ended = [Event(level, "end", t[cut], "restart", *peaks(level)) for level, on in
             (("contact", first.contact[-1]), ("collision", first.collision[-1])) if on]
    ref = [*first.events, *ended, *second.events]
    assert sum(e.level == "collision" and e.edge == "start" for e in second.events) == 3
    got = report["events"]
    assert [(e["level"], e["edge"], e["rule"]) for e in got] == [
        (e.level, e.edge, e.rule) for e in ref]
    np.testing.assert_allclose([e["stamp"] for e in got],
                               [BASE_NS * 1e-9 + e.stamp for e in ref], atol=1e-6)
    np.testing.assert_allclose([e["peak"] for e in got], [e.peak_score for e in ref],
                               rtol=1e-6)
    assert np.all(np.diff([e["t"] for e in got]) >= 0)  # t: in order of arrival


def test_joint_order_extra_joints_and_effort_sign(tmp_path, rec, reference, iiwa):
    perm = np.random.default_rng(3).permutation(9)
    bag = write_bag(tmp_path / "bag", rec, StoragePlugin.MCAP, perm=perm, extra=2,
                    effort_sign=-1.0)
    an = analyze(bag, iiwa, calibration=CAL, effort_sign=-1.0)
    assert_same_events(an, reference)
    # nothing implausible (the paper run at 0 % error is noise-free, which is said)
    assert [n for n in an.stream.notes if "look noise-free" not in n] == []
    # the sign forgotten: analyzed all the same, with a hint
    notes = analyze(bag, iiwa, calibration=CAL).report()["notes"]
    assert "the effort looks sign-flipped" in notes[0], notes
    assert "(--effort-sign -1)" in notes[0]
    # and its consequence: an alarm that never ends
    assert len(notes) == 2 and "still on at the end of the recording" in notes[1], notes
    # judged on the calibration span (the first 1000 messages missed it on an arm whose
    # first second looked alike with both signs)
    notes = analyze(bag, iiwa, calibration=(1.0, 4.0)).report()["notes"]
    assert "the null-space index over 1–4 s is" in notes[0], notes


def test_positions_beyond_the_urdf_limits_are_pointed_out(tmp_path, rec, iiwa, caplog):
    """Positions in degrees (a driver's unit) are no radians: the analysis runs and says so
    (it gave a 20x threshold and missed the collisions without a word)."""
    deg = dataclasses.replace(rec, q=np.degrees(rec.q), dq=np.degrees(rec.dq))
    with caplog.at_level("WARNING", logger="nullguard.analyze"):
        an = analyze(write_bag(tmp_path / "deg", deg, rows=range(2000)), iiwa,
                     calibration=(0.0, 1.5))
    notes = an.report()["notes"]
    j = int(np.argmax(np.abs(np.degrees(rec.q[:2000])).max(axis=0) - iiwa.upper))
    assert any(n.startswith(f"{iiwa.joint_names[j]} reaches") and "outside its URDF limits"
               in n and "in radians" in n for n in notes), notes
    assert "outside its URDF limits" in caplog.text


def test_another_devices_joint_states_on_the_topic_are_skipped(tmp_path, rec, reference,
                                                                iiwa):
    """A gripper that publishes its own JointState on the arm's topic (one topic, two
    devices): its messages name none of the model's joints and are skipped, counted; the
    arm's give the same events (it was an error at the first gripper message)."""
    bag = write_bag(tmp_path / "bag", rec, StoragePlugin.MCAP, gripper_every=10)
    an = analyze(bag, iiwa, calibration=CAL)
    assert_same_events(an, reference)
    assert an.report()["messages_of_other_joints_skipped"] == len(range(0, rec.n_samples, 10))


def _arms_bag(path: Path, rec, prefixes: tuple[str, ...]) -> Path:
    """One JointState per sample naming every arm's joints as <prefix><joint>: the last arm
    moves as `rec`, the others hold still with other torques."""
    stamps = BASE_NS + np.round(rec.t * 1e9).astype(np.int64)
    names = [p + j for p in prefixes for j in rec.joint_names]
    hold = np.zeros(len(rec.joint_names))
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conn = w.add_connection("/joint_states", JS, typestore=TS)
        for k in range(rec.n_samples):
            others = len(prefixes) - 1
            w.write(conn, int(stamps[k]) + 150_000, joint_state(
                stamps[k], names, np.r_[np.tile(hold, others), rec.q[k]],
                np.r_[np.tile(hold, others), rec.dq[k]],
                np.r_[np.tile(hold + 3.0, others), rec.tau_m[k]]))
    return path


def test_one_arm_of_a_joint_state_of_prefixed_arms(tmp_path, rec, reference, iiwa):
    """A JointState of two arms (left_joint..., right_joint...) and a URDF of one arm
    (joint...): --joint-prefix picks the arm, and without it the error says which prefixes
    there are (all messages were skipped as another device's before)."""
    bag = _arms_bag(tmp_path / "two", rec, ("left_", "right_"))
    assert_same_events(analyze(bag, iiwa, calibration=CAL, joint_prefix="right_"), reference)
    with pytest.raises(InputError, match=r"prefixes \['left_', 'right_'\]: pass --joint-prefix"):
        analyze(bag, iiwa, calibration=CAL)
    one = _arms_bag(tmp_path / "one", rec, ("arm1/",))
    with pytest.raises(InputError, match="under the prefix 'arm1/': pass --joint-prefix arm1/"):
        analyze(one, iiwa, calibration=CAL)
    assert main(["analyze", str(one), "--robot", "iiwa", "--joint-prefix", "arm1/",
                 "--calibrate", f"{CAL[0]}:{CAL[1]}", "--quiet"]) == 0


def test_a_collision_in_the_calibration_span_is_pointed_out(bags, iiwa):
    """Calibrated on 0–7 s, which holds the paper's first two collisions (6.0–6.2 and
    6.9–7.1 s): the thresholds rise to them, and the analysis says where, the largest
    first; on 0–5.5 s it says nothing."""
    bag = bags[StoragePlugin.MCAP]
    notes = analyze(bag, iiwa, calibration=(0.0, 7.0)).report()["notes"]
    hits = [n for n in notes if "the calibration span 0–7 s holds" in n]
    assert len(hits) == 1 and "--calibrate FROM:TO" in hits[0], notes
    runs = [(float(a), float(b.split(" s (")[0]), float(b.split(" s (")[1].split("×")[0]))
            for a, b in (r.split("–") for r in hits[0].split("the largest first): ")[1]
                         .split(". If")[0].split(", "))]
    assert [p for *_, p in runs] == sorted((p for *_, p in runs), reverse=True), hits[0]
    for start in (6.0, 6.9):  # each collision is a run beginning within 50 ms of it
        assert any(abs(a - start) < 0.05 for a, *_ in runs), hits[0]
    assert not any("calibration span" in n for n in analyze(bag, iiwa, calibration=CAL)
                   .report()["notes"])


def test_jitter_and_gap_are_resampled_and_reinitialized(tmp_path, rec, iiwa):
    rng = np.random.default_rng(0)
    stamps = BASE_NS + np.round(rec.t * 1e9 + rng.uniform(-3e5, 3e5, rec.n_samples)
                                ).astype(np.int64)
    rows = [k for k in range(rec.n_samples) if not 4000 <= k < 4200]  # 200 ms lost at 4 s
    an = analyze(write_bag(tmp_path / "bag", rec, stamps_ns=stamps, rows=rows), iiwa,
                 calibration=(0.0, 3.5))
    rep = an.report()["timing"]
    assert rep["segments"] == 2 and rep["resampled_segments"] == 2
    assert rep["gaps"][0]["after_s"] == pytest.approx(4.0, abs=3e-3)
    assert rep["gaps"][0]["length_s"] == pytest.approx(0.2, abs=3e-3)
    np.testing.assert_allclose(np.diff(an.regular.t[:3000]), an.regular.nominal_dt, rtol=1e-6)
    starts = [e["t"] for e in an.events() if e["level"] == "collision" and e["edge"] == "start"]
    assert starts and 6.0 <= starts[0] < 6.05, an.events()


def test_a_short_calibration_span_is_said_to_be_one(bags, iiwa):
    notes = analyze(bags[StoragePlugin.SQLITE3], iiwa, calibration=(2.0, 2.1)).report()["notes"]
    assert any("the calibration span 2–2.1 s covers only 0.099 s (100 samples)" in n
               for n in notes), notes
    assert not any("covers only" in n for n in analyze(
        bags[StoragePlugin.SQLITE3], iiwa, calibration=CAL).report()["notes"])


def test_an_alert_open_at_a_gap_ends_there_with_rule_gap(tmp_path, rec, iiwa):
    """500 ms lost inside the first collision (6.0–6.2 s): its alert ends at the first
    sample after the gap with rule "gap" (one detector over the gap stamped the end 0.3 s
    after it, rule score), and the next collisions are found as without the gap."""
    lost = (rec.t >= 6.1) & (rec.t < 6.6)
    an = analyze(write_bag(tmp_path / "bag", rec, rows=np.flatnonzero(~lost)), iiwa,
                 calibration=CAL)
    col = [(e["edge"], round(e["t"], 3), e["rule"]) for e in an.events()
           if e["level"] == "collision"]
    assert col[1] == ("end", 6.6, "gap"), col
    # with its episode's peak score (0 before), the largest since the collision began
    start, end = [e for e in an.events() if e["level"] == "collision"][:2]
    t, score = an.regular.t, an.result.score
    assert end["peak"] == pytest.approx(score[(t >= start["t"]) & (t < 6.6)].max(), rel=1e-9)
    assert end["peak"] > 10 * an.config.score_threshold, end
    assert 6.0 <= col[0][1] < 6.05 and col[0][0] == "start", col
    starts = [t for edge, t, _ in col if edge == "start"]
    assert len(starts) == 3 and 6.9 <= starts[1] < 6.95 and 7.8 <= starts[2] < 7.85, col


def test_cli_writes_table_json_figure(tmp_path, bags, reference, capsys):
    bag = bags[StoragePlugin.SQLITE3]
    out = tmp_path / "out"
    assert main(["analyze", str(bag), "--robot", "iiwa", "--calibrate", "0:5.5", "--quiet",
                 "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "collision start" in text and "1 segment(s), 0 resampled" in text
    assert "0 restart(s)" in text and "a collision ends 0.3 s below its release level " \
        "(offline default" in text
    assert "null space of the end-effector frame lbr_iiwa_link_7: 1 dimension(s)" in text
    report = json.loads((out / "analysis.json").read_text())
    assert report["null_space"] == {"ee_frame": "lbr_iiwa_link_7", "dim_min": 1, "dim_max": 1}
    assert report["collision_release"] == {"auto_reset_s": AUTO_RESET_S, "source": "default"}
    assert [(e["level"], e["edge"]) for e in report["events"]] == [
        (e.level, e.edge) for e in reference]
    assert set(report["events"][0]) >= {"level", "edge", "stamp", "rule", "peak"}
    assert report["calibration"] == {"from_s": 0.0, "to_s": 5.5}
    assert len((out / "events.csv").read_text().splitlines()) == len(reference) + 1
    assert (out / "analysis.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    # a failing analysis into the same folder leaves the earlier outputs as they were
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert main(["analyze", str(bag), "--robot", "iiwa", "--topic", "/nope", "--quiet",
                 "--out", str(out)]) == 2
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


def test_a_sim_run_recording_is_analyzed_as_its_arrays(tmp_path, rec, reference, iiwa, capsys):
    """A `nullguard sim run` .npz: its sensor readings, timed by its simulated time, give the
    events of detector.replay on the same arrays; the robot is the one it simulated."""
    path = rec.save(tmp_path / "run.npz")
    an = analyze(path, iiwa, calibration=CAL)
    assert an.stream.storage == "npz" and len(an.regular.segments) == 1
    got = an.result.events
    assert [(e.level, e.edge, e.rule) for e in got] == [
        (e.level, e.edge, e.rule) for e in reference]
    np.testing.assert_allclose([e.stamp for e in got], [e.stamp for e in reference], atol=1e-9)
    out = tmp_path / "out"
    assert main(["analyze", str(path), "--calibrate", "0:5.5", "--quiet", "--out",
                 str(out)]) == 0  # no --robot: the recording names it
    text = capsys.readouterr().out
    assert "robot iiwa from the recording" in text and "collision start" in text
    assert len((out / "events.csv").read_text().splitlines()) == len(reference) + 1
    err = _one_line_error(capsys, ["analyze", str(path), "--topic", "/joint_states"])
    assert "a nullguard recording has no topics" in err


def test_what_analyze_changes_of_the_config_is_said(tmp_path, rec, iiwa):
    """The gain lowered for the recording's step (per joint, only where it must be), a
    max_gap_s raised to 5 steps, an auto_reset_s that --latch drops, and a collision alarm
    still on at the end (it hides any later collision): each said in a note. They were
    silent, and a per-joint gain became one value."""
    path = rec.save(tmp_path / "run.npz")
    cfg = DetectorConfig(gain=(100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 950.0),
                         max_gap_s=0.0005, auto_reset_s=0.2)
    an = analyze(path, iiwa, config=cfg, calibration=None, latch=True)
    assert an.config.gain == pytest.approx((100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 800.0))
    notes = " | ".join(an.stream.notes)
    assert "gain [100, 200, 300, 400, 500, 600, 950] 1/s lowered to [100, 200, 300, 400, " \
        "500, 600, 800] 1/s" in notes
    assert "max_gap_s = 0.0005 s is under 5 of the recording's steps (1 ms): 0.005 s" in notes
    assert "--latch: the config's auto_reset_s = 0.2 s is not used" in notes
    assert "still on at the end" not in notes  # latched: every collision stays, as asked
    clipped = analyze(path, iiwa, calibration=(0.0, 30.0))  # past the end: said
    assert clipped.calibration == (0.0, pytest.approx(8.499))
    assert any("the calibration span 0–30 s runs past the recording's end: calibrated on "
               "0–8.499 s" in n for n in clipped.stream.notes), clipped.stream.notes
    # the residual rule takes the end-effector wrench for a collision that never ends
    an = analyze(path, iiwa, config=DetectorConfig(rule="residual"), calibration=None)
    assert an.result.collision[-1]
    assert any("a collision alarm is still on at the end of the recording (since "
               in n and "rule residual" in n for n in an.stream.notes), an.stream.notes
    assert not any("lowered to" in n for n in an.stream.notes)  # 800 at 1 kHz: unchanged


def test_noise_free_readings_are_said_to_make_thresholds_of_the_model_error(tmp_path, rec,
                                                                            iiwa):
    """At 0 % sensor error (`sim run`'s default) the calibrated σ sits at its floor and the
    score measures the model's error, which grows with other motions: the default 0–3 s
    calibration then gave a false collision at 3.16 s of the paper run without a word."""
    an = analyze(rec.save(tmp_path / "run.npz"), iiwa, calibration=(0.0, 3.0))
    assert any("the torque readings look noise-free: the noise σ of 5 of 7 joints is at its "
               "1 mNm floor" in n and "thresholds set on 0–3 s may not hold" in n
               for n in an.stream.notes), an.stream.notes
    noisy = dataclasses.replace(rec, tau_m=rec.tau_m + np.random.default_rng(0).normal(
        0.0, 0.05, rec.tau_m.shape))
    an = analyze(noisy.save(tmp_path / "noisy.npz"), iiwa, calibration=(0.0, 3.0))
    assert not any("noise-free" in n for n in an.stream.notes), an.stream.notes


def test_a_contact_still_on_at_the_end_is_said(tmp_path, rec, iiwa):
    """An open collision at the end had a note; an open contact, whose start has no end
    edge either, had none."""
    path = rec.save(tmp_path / "run.npz")
    cfg = DetectorConfig(contact_ratio=1e-9, score_threshold=1e6)  # contact all along
    an = analyze(path, iiwa, config=cfg, calibration=None)
    assert an.result.contact[-1] and not an.result.collision[-1]
    assert any(n.startswith("a contact is still on at the end of the recording (since ")
               for n in an.stream.notes), an.stream.notes
    quiet = analyze(path, iiwa, config=DetectorConfig(score_threshold=1e6,
                                                      contact_ratio=0.99), calibration=None)
    assert not quiet.result.contact[-1]
    assert not any("a contact is still on" in n for n in quiet.stream.notes)


def test_the_detector_config_comes_from_the_environment_too(tmp_path, rec, capsys,
                                                            monkeypatch):
    """NULLGUARD_DETECTOR_CONFIG[__FIELD], as every other command takes it (analyze ignored
    it, bad values and all)."""
    path = rec.save(tmp_path / "run.npz")
    monkeypatch.setenv("NULLGUARD_DETECTOR_CONFIG__RULE", "rows")
    assert main(["analyze", str(path), "--calibrate", "0:5.5", "--quiet"]) == 0
    assert "rule rows, row thresholds [" in capsys.readouterr().out  # the rule's own
    monkeypatch.setenv("NULLGUARD_DETECTOR_CONFIG__GAIN", "abc")
    assert "detector_config.gain" in _one_line_error(capsys, ["analyze", str(path)])
    # the flag goes first
    assert main(["analyze", str(path), "--calibrate", "0:5.5", "--quiet", "--detector-config",
                 '{"rule": "residual"}']) == 0
    assert "rule residual," in capsys.readouterr().out


def _one_line_error(capsys, argv) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("nullguard: error: ") and "\n" not in err and "Traceback" not in err
    return err


def test_broken_inputs_give_one_line_errors(tmp_path, rec, bags, iiwa, capsys):
    mcap = next(bags[StoragePlugin.MCAP].glob("*.mcap"))  # 1 MiB chunks: 4 of them
    data = mcap.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) * 2 // 3])
    # the same file cut short in its rosbag2 folder (metadata.yaml kept, as a killed
    # `ros2 bag record` leaves it): the same error, and --salvage reads it too
    folder = tmp_path / "killed"
    shutil.copytree(bags[StoragePlugin.MCAP], folder)
    next(folder.glob("*.mcap")).write_bytes(data[: len(data) * 2 // 3])
    for broken in (cut, folder):
        err = _one_line_error(capsys, ["analyze", str(broken), "--robot", "iiwa", "--quiet"])
        assert "truncated" in err and "--salvage" in err
        assert main(["analyze", str(broken), "--robot", "iiwa", "--quiet", "--salvage",
                     "--calibrate", "0:1"]) == 0
        got = int(capsys.readouterr().out.split(" messages")[0].split()[-1])
        assert 0 < got < rec.n_samples, broken

    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"not an mcap file at all" * 10)
    assert "not an MCAP" in _one_line_error(capsys, ["analyze", str(garbage), "--robot",
                                                     "iiwa", "--quiet"])

    db = write_bag(tmp_path / "sq", rec, rows=range(500))
    db3 = next(db.glob("*.db3"))
    raw = bytearray(db3.read_bytes())
    raw[:100] = b"\x00" * 100  # the SQLite header
    db3.write_bytes(bytes(raw))
    assert "cannot" in _one_line_error(capsys, ["analyze", str(db), "--robot", "iiwa",
                                                "--quiet"])

    other = write_bag(tmp_path / "other", rec, rows=range(500), topic="/arm/joint_states")
    write_bag(tmp_path / "two", rec, rows=range(10))
    err = _one_line_error(capsys, ["analyze", str(other), "--robot", "iiwa", "--quiet",
                                   "--topic", "/joint_states"])
    assert "no topic '/joint_states'" in err and "/arm/joint_states" in err

    short = write_bag(tmp_path / "short", rec, rows=range(55))  # the observer settles 50 ms
    err = _one_line_error(capsys, ["analyze", str(short), "--robot", "iiwa", "--quiet"])
    assert "calibration on 0–3 s of" in err and "(0.054 s long)" in err, err
    assert "too short" in err and "--calibrate FROM:TO" in err and "--no-calibrate" in err

    from mcap.writer import Writer as McapWriter  # a JointState in JSON: not ROS 2's CDR

    with open(tmp_path / "json.mcap", "wb") as f:
        w = McapWriter(f)
        w.start()
        sid = w.register_schema("sensor_msgs/msg/JointState", "jsonschema", b"{}")
        cid = w.register_channel("/joint_states", "json", sid)
        w.add_message(cid, log_time=1, publish_time=1, data=b'{"name": []}')
        w.finish()
    for extra in ([], ["--topic", "/joint_states"]):
        err = _one_line_error(capsys, ["analyze", str(tmp_path / "json.mcap"), "--robot",
                                       "iiwa", "--quiet", *extra])
        assert "/joint_states (sensor_msgs/msg/JointState in json encoding, not CDR)" in err \
            or "is sensor_msgs/msg/JointState in json encoding, not CDR" in err, err

    err = _one_line_error(capsys, ["analyze", str(other), "--quiet"])  # a ROS 2 bag: no info
    assert "give the robot: --robot iiwa | --urdf FILE --ee-frame NAME (the recording holds " \
        "no nullguard info" in err, err

    (tmp_path / "empty.mcap").write_bytes(b"")  # a recorder killed before its first write
    for cmd in (["analyze", str(tmp_path / "empty.mcap"), "--robot", "iiwa", "--quiet"],
                ["analyze", str(tmp_path / "empty.mcap"), "--robot", "iiwa", "--salvage"],
                ["play", str(tmp_path / "empty.mcap"), "--robot", "iiwa"]):
        err = _one_line_error(capsys, cmd)
        assert "an empty file (0 bytes): nothing was recorded in it" in err, (cmd, err)
    for name, with_metadata in (("mcap", False), ("db3", True)):  # bag folders of such files
        folder = tmp_path / f"empty_{name}"
        folder.mkdir()
        (folder / f"empty_{name}_0.{name}").write_bytes(b"")
        if with_metadata:
            (folder / "metadata.yaml").write_text("rosbag2_bagfile_information: {}\n")
        err = _one_line_error(capsys, ["analyze", str(folder), "--robot", "iiwa", "--quiet"])
        assert f"its recording files ['empty_{name}_0.{name}'] are empty (0 bytes)" in err, err

    no_effort = write_bag(tmp_path / "ne", rec, rows=range(500), no_effort=True)
    assert "effort is empty" in _one_line_error(capsys, ["analyze", str(no_effort), "--robot",
                                                         "iiwa", "--quiet"])

    panda = _one_line_error(capsys, ["analyze", str(other), "--robot", "panda", "--quiet"])
    assert "has no messages with the model's joints ['panda_joint1'" in panda
    assert "its 500 messages name other joints, e.g. ['lbr_iiwa_joint_1'" in panda

    tau = rec.tau_m.copy()
    tau[300, 2], tau[400, 0] = np.nan, np.inf
    nan_bag = write_bag(tmp_path / "nan", dataclasses.replace(rec, tau_m=tau), rows=range(500))
    err = _one_line_error(capsys, ["analyze", str(nan_bag), "--robot", "iiwa", "--quiet"])
    stamp = BASE_NS + round(rec.t[300] * 1e9)
    assert str(nan_bag) in err and "message 300 " in err, err
    assert f"(stamp {stamp // 10**9}.{stamp % 10**9:09d} s)" in err, err
    assert "effort of ['lbr_iiwa_joint_3']" in err and "1 later message(s)" in err, err
    from bridge.play import load_track  # play refuses it before publishing anything

    with pytest.raises(InputError, match="message 300 "):
        load_track(nan_bag, iiwa)

    afile = tmp_path / "afile"
    afile.write_text("not a folder")
    for out in (afile, afile / "sub"):  # refused before the analysis: nothing printed
        assert main(["analyze", str(bags[StoragePlugin.SQLITE3]), "--robot", "iiwa",
                     "--quiet", "--out", str(out)]) == 2
        text = capsys.readouterr()
        assert text.out == "" and text.err.count("\n") == 1, text
        assert f"--out {out} " in text.err and "not a folder" in text.err, text.err
    assert afile.read_text() == "not a folder"

    assert "no such file" in _one_line_error(capsys, ["analyze", str(tmp_path / "missing"),
                                                      "--robot", "iiwa"])


def test_play_reads_a_ros2_bag_and_keeps_stamp_spacing_exactly(bags, rec, iiwa):
    from bridge.play import exact_shift, load_track

    track = load_track(bags[StoragePlugin.MCAP], iiwa)
    np.testing.assert_array_equal(track.q, rec.q)
    np.testing.assert_array_equal(track.tau_m, rec.tau_m)
    for start in (1.8e9 + 0.123456789, 1.1e9, 12.5):
        moved = track.stamp + exact_shift(track.stamp, start)
        assert abs(moved[0] - start) < 1e-6
        np.testing.assert_array_equal(np.diff(moved), np.diff(track.stamp))


def _iiwa_with_continuous_joint_2(tmp_path):
    """The iiwa with its shoulder (joint 2, which gravity loads most) a URDF continuous joint
    (no position limits)."""
    import re

    from detector import RobotModel

    iiwa = RobotModel.preset("iiwa")
    text, count = re.subn(r'(<joint name="lbr_iiwa_joint_2" type=)"revolute"(.*?)'
                          r'lower="[^"]*" upper="[^"]*" ', r'\1"continuous"\2',
                          iiwa.urdf_path.read_text(), count=1, flags=re.S)
    assert count == 1
    path = tmp_path / "iiwa_continuous.urdf"
    path.write_text(text)
    return RobotModel.from_urdf(path, iiwa.ee_frame)


def test_a_wrapped_continuous_joint_is_unwrapped_before_resampling(tmp_path):
    """A driver wraps a continuous joint's position to (−π, π]; spinning at 2 rad/s with
    ±30 % jitter (resampled), the analysis equals that of the unwrapped positions. It drew the
    spin back across each jump: false collisions there and a 4× higher threshold."""
    model = _iiwa_with_continuous_joint_2(tmp_path)
    assert np.isinf(model.lower[1]) and np.isfinite(np.delete(model.lower, 1)).all()
    rng = np.random.default_rng(3)
    t = np.cumsum(1e-3 * (1 + rng.uniform(-0.3, 0.3, 5000)))
    w, phase = 2 * np.pi * 0.3, rng.uniform(0, 2 * np.pi, 7)
    amp = np.r_[0.3, 0.0, 0.3 * np.ones(5)]
    q = np.sin(w * t[:, None] + phase) * amp + np.r_[0.0, 0.5, 0.0, -1.2, 0.0, 0.6, 0.0]
    dq = w * np.cos(w * t[:, None] + phase) * amp
    ddq = -w * w * np.sin(w * t[:, None] + phase) * amp
    q[:, 1], dq[:, 1] = 2.0 * t, 2.0  # spins: more than one turn in 5 s
    tau = np.array([model.inverse_dynamics(*x) for x in zip(q, dq, ddq, strict=True)])
    tau += rng.normal(0.0, 0.05, tau.shape)  # sensor noise, for a calibration to fit
    wrapped = q.copy()
    wrapped[:, 1] = np.angle(np.exp(1j * q[:, 1]))
    assert np.abs(np.diff(wrapped[:, 1])).max() > 6  # the jumps are in the recording
    results = []
    for name, positions in (("unwrapped", q), ("wrapped", wrapped)):
        rec = dataclasses.make_dataclass("Rec", ["t", "q", "dq", "tau_m", "n_samples",
                                                 "joint_names"])(
            t, positions, dq, tau, len(t), model.joint_names)
        an = analyze(write_bag(tmp_path / name, rec, StoragePlugin.MCAP), model,
                     calibration=(0.0, 2.0))
        assert an.report()["timing"]["resampled_segments"] == 1
        results.append(an)
    ref, got = results
    assert ref.config.score_threshold == pytest.approx(got.config.score_threshold, rel=1e-6)
    assert [(e["level"], e["edge"]) for e in got.events()] == \
        [(e["level"], e["edge"]) for e in ref.events()]
    assert not any(e["level"] == "collision" for e in got.events())
    np.testing.assert_allclose(got.result.tau_ext, ref.result.tau_ext, atol=1e-6)


def test_a_recording_is_timed_by_one_clock(tmp_path, rec, iiwa, reference):
    """Header stamps in sim time, log times in wall time (another clock), some header stamps
    zero: the recording keeps one clock. A few unstamped messages (a driver's start-up) are
    dropped; many, and the log time times every message. The zero ones took the log time
    message by message: restarts 1.8e9 s apart, a calibration span with 10 samples."""
    sim_ns = np.round(rec.t * 1e9).astype(np.int64) + 1_000_000  # sim clock, from 1 ms
    log_ns = BASE_NS + sim_ns + 150_000
    few = sim_ns.copy()
    few[:5] = 0
    an = analyze(write_bag(tmp_path / "few", rec, stamps_ns=few, log_ns=log_ns), iiwa,
                 calibration=CAL)
    rep = an.report()
    assert rep["messages"] == rec.n_samples - 5 and rep["header_stamps_missing"] == 5
    assert "5 of 8500 messages have no header stamp and were dropped" in rep["notes"][0]
    assert rep["timing"]["restarts"] == [] and an.t0 == pytest.approx(sim_ns[5] * 1e-9)
    assert [(e.level, e.edge) for e in an.result.events] == \
        [(e.level, e.edge) for e in reference]
    many = sim_ns.copy()
    many[::4] = 0
    an = analyze(write_bag(tmp_path / "many", rec, stamps_ns=many, log_ns=log_ns), iiwa,
                 calibration=CAL)
    rep = an.report()
    assert rep["messages"] == rec.n_samples and "timed by its log (receive) time" in \
        rep["notes"][0]
    assert rep["timing"]["restarts"] == [] and an.t0 == pytest.approx(log_ns[0] * 1e-9)
    assert an.regular.duration == pytest.approx(rec.t[-1] - rec.t[0], abs=1e-6)
    assert_same_events(dataclasses.replace(an, t0=an.t0 - 150e-6 - 1e-3), reference)


def test_two_arms_interleaved_on_one_topic_are_pointed_out(tmp_path, rec, iiwa):
    """Two arms with the same joint names on one topic, their stamps 0.5 ms apart: no stamp
    repeats, so the analysis went on without a word on a stream that alternates between two
    poses. Their positions jump between messages as no velocity says: now a note."""
    n = 2000
    stamps = BASE_NS + np.round(rec.t[:n] * 1e9).astype(np.int64)
    with Writer(tmp_path / "mixed", version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conn = w.add_connection("/joint_states", JS, typestore=TS)
        for k in range(n):
            for arm, offset in ((0, 0), (1, 500_000)):  # arm 1: the run 3 s later
                j = k + 3000 * arm
                w.write(conn, int(stamps[k] + offset) + 150_000, joint_state(
                    stamps[k] + offset, list(rec.joint_names), rec.q[j], rec.dq[j],
                    rec.tau_m[j]))
    notes = analyze(tmp_path / "mixed", iiwa, calibration=(0.0, 1.0)).report()["notes"]
    assert any("of the steps between consecutive messages move a joint" in n
               and "two publishers share the topic" in n for n in notes), notes


def test_two_publishers_on_one_topic_are_pointed_out(tmp_path, rec, iiwa):
    """Every stamp twice (two arms with the same joint names on one topic): half the data is
    dropped as repeated stamps, which the analysis now says instead of going on silently."""
    rows = [k for k in range(1500) for _ in (0, 1)]
    an = analyze(write_bag(tmp_path / "two", rec, rows=rows), iiwa, calibration=(0.0, 1.0))
    notes = an.report()["notes"]
    assert an.regular.dropped == 1500
    assert any("1500 of 3000 messages repeat a stamp" in n and "two publishers" in n
               for n in notes), notes


def test_a_six_joint_arm_is_analyzed_with_the_task_axes_given(bags, iiwa):
    """A 6-joint arm has no null space for a 6-D task: analyze says so, and with a force-only
    task (`--detector-config '{"task_dims": "force"}'`) it runs, the effort-sign check
    included (it used the default config and refused every 6-joint arm)."""
    from detector import RobotModel
    from detector.errors import ConfigError

    arm6 = RobotModel.from_urdf(iiwa.urdf_path, iiwa.ee_frame, ("lbr_iiwa_joint_7",))
    assert arm6.n == 6
    bag = bags[StoragePlugin.MCAP]
    with pytest.raises(ConfigError, match="fewer than 6 axes"):
        analyze(bag, arm6, calibration=CAL)
    an = analyze(bag, arm6, calibration=CAL, config=DetectorConfig(task_dims="force"))
    N = an.result.N
    assert N.shape[1] == 6 and np.isfinite(N).all()
    assert an.result.null_dim.max() == 3
