"""`nullguard record` / `nullguard play` against independent readers: the MCAP is read by
the `mcap` library (messages checked against their JSON Schemas with `jsonschema`, the
JointState CDR decoded by rosbags from the schema stored in the file), the rosbag2 copy by
rosbags; record → play → detect gives the alerts of the recorded live run; `kill -9`
leaves an MCAP readable up to its last complete chunk."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import jsonschema
import numpy as np
import pytest
import zenoh
from mcap.reader import make_reader
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from bridge.analyze import analyze
from bridge.play import Player, exact_shift, load_track
from bridge.producer import RobotPublisher
from bridge.record import Recorder
from detector import RobotModel, wire
from detector.service import DetectorService
from detector.settings import DetectorSettings, RobotSettings
from detector.transport import Keys, alive, explicit_config
from server.testing import free_port

JS = "sensor_msgs/msg/JointState"


def drain(sub, cls, out) -> bool:
    got = False
    while (s := sub.try_recv()) is not None:
        out.append(cls.from_json(s.payload.to_bytes()))
        got = True
    return got


def detector(tag: str):
    """(keys, running DetectorService, a session connected to it) under a fresh prefix."""
    port = free_port()
    det = DetectorService(DetectorSettings.load(
        prefix=f"{tag}{port}", zenoh_listen=f"tcp/127.0.0.1:{port}", zenoh_connect="")).start()
    return Keys(f"{tag}{port}"), det, zenoh.open(explicit_config(
        connect=[f"tcp/127.0.0.1:{port}"]))


def send(robot, t, q, dq, tau, stamp0):
    for k in range(len(t)):
        robot.publish(stamp0 + t[k], k + 1, q[k], dq[k], tau[k])
        if k % 4 == 3:
            time.sleep(0.003)


def test_record_play_detect_gives_the_live_alerts(tmp_path, paper_window, iiwa, capsys):
    t, q, dq, tau = paper_window
    out, bag = tmp_path / "run.mcap", tmp_path / "run_ros2"
    keys, det, own = detector("rec")
    prefix = keys.prefix
    stop = threading.Event()
    recorder = Recorder(RobotSettings.load(prefix=prefix, robot_id="arm0"), out, bag, session=own)
    th = threading.Thread(target=recorder.run, args=(stop,), kwargs={"progress": False})
    th.start()
    robot = None
    try:
        assert alive(own, keys.service("detector"), 5.0)
        assert recorder.ready.wait(20.0), th.is_alive()
        robot = RobotPublisher(own, prefix, "arm0", iiwa)
        send(robot, t, q, dq, tau, exact_shift(np.zeros(1), time.time()))
        deadline = time.monotonic() + 30
        while recorder.stats.by_topic.get("index", 0) < len(t) and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.3)
    finally:
        stop.set()
        th.join(20)
        if robot is not None:
            robot.close()
        det.stop()
        own.close()
    st = recorder.stats
    assert st.by_topic["state"] == len(t) == st.joint_states == st.by_topic["index"]
    assert st.by_topic.get("info") == 1 and st.by_topic.get("alert", 0) >= 2

    # --- read back with the mcap library; JSON against the stored JSON Schemas ----------
    with open(out, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.chunk_indexes
        enc = {c.topic: (summary.schemas[c.schema_id].encoding, c.message_encoding)
               for c in summary.channels.values()}
        assert enc[f"/{keys.state('arm0')}"] == ("jsonschema", "json")
        assert enc["/arm0/joint_states"] == ("ros2msg", "cdr")
        seen: dict[str, list] = {}
        js_store = None
        for schema, channel, msg in reader.iter_messages():
            topic = channel.topic
            if channel.message_encoding == "json":
                obj = json.loads(msg.data)
                if len(seen.get(topic, [])) < 200:  # every kind, not every sample
                    jsonschema.validate(obj, json.loads(schema.data))
                seen.setdefault(topic, []).append(obj)
            else:
                if js_store is None:
                    js_store = get_typestore(Stores.EMPTY)
                    js_store.register(get_types_from_msg(schema.data.decode(), schema.name))
                seen.setdefault(topic, []).append(js_store.deserialize_cdr(msg.data, JS))
    states, cdr = seen[f"/{keys.state('arm0')}"], seen["/arm0/joint_states"]
    recorded_alerts = seen[f"/{keys.alert('arm0')}"]
    assert len(cdr) == len(states) == len(t)
    for s, m in zip(states[::97], cdr[::97], strict=True):
        assert list(m.name) == s["name"]
        np.testing.assert_array_equal(m.effort, s["effort"])
        assert m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 == pytest.approx(
            s["stamp"], abs=1e-6)
    np.testing.assert_array_equal([s["effort"] for s in states], tau)

    # --- nullguard analyze reads the recording's JointState channel: the same events ------
    an = analyze(out, iiwa, calibration=None, latch=True)  # latched, as the live detector
    assert an.stream.topic == "/arm0/joint_states"
    assert [(e["level"], e["edge"]) for e in an.events()] == [
        (a["level"], a["edge"]) for a in recorded_alerts]
    np.testing.assert_allclose([e["stamp"] for e in an.events()],
                               [a["stamp"] for a in recorded_alerts], atol=2e-6)
    # without --robot: the recording's info names the robot (its URDF by content)
    from bridge.play import recorded_model
    from server.cli import main

    rm = recorded_model(out)
    assert rm is not None and rm.joint_names == iiwa.joint_names
    assert rm.ee_frame == iiwa.ee_frame and rm.name == "iiwa"
    capsys.readouterr()
    assert main(["analyze", str(out), "--no-calibrate", "--latch", "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "robot iiwa from the recording's info (ee lbr_iiwa_link_7)" in printed
    assert printed.count("collision") >= sum(a["level"] == "collision" for a in recorded_alerts)

    # --- the rosbag2 copy, with rosbags -----------------------------------------------------
    with AnyReader([bag]) as r:
        conns = [c for c in r.connections if c.msgtype == JS]
        msgs = [r.deserialize(raw, JS) for _, _, raw in r.messages(connections=conns)]
    assert len(msgs) == len(t)
    np.testing.assert_array_equal([m.position for m in msgs], q)

    # --- play into a fresh detector (twice as fast; stamps keep their spacing) ----------
    keys2, det2, own2 = detector("play")
    sub_a = own2.declare_subscriber(keys2.alert("*"), zenoh.handlers.FifoChannel(1024))
    sub_i = own2.declare_subscriber(keys2.index("*"), zenoh.handlers.FifoChannel(8192))
    track = load_track(out, None)
    player = Player(RobotSettings.load(prefix=keys2.prefix), track, None, rate=2.0, session=own2)
    alerts, index = [], []
    try:
        assert alive(own2, keys2.service("detector"), 5.0)
        player.run(threading.Event())
        quiet = time.monotonic()
        deadline = quiet + 30
        while time.monotonic() - quiet < 1.0 and time.monotonic() < deadline:
            if drain(sub_i, wire.Index, index) | drain(sub_a, wire.Alert, alerts):
                quiet = time.monotonic()
            time.sleep(0.02)
    finally:
        sub_a.undeclare()
        sub_i.undeclare()
        det2.stop()
        own2.close()
    assert player.published == len(t) and len(index) == len(t)
    shift = index[0].stamp - states[0]["stamp"]
    assert abs(shift) > 0.0  # fresh stamps
    np.testing.assert_array_equal(np.diff([m.stamp for m in index]),
                                  np.diff([s["stamp"] for s in states]))
    assert [(a.level, a.edge, a.rule, a.seq) for a in alerts] == [
        (a["level"], a["edge"], a["rule"], a["seq"]) for a in recorded_alerts]
    np.testing.assert_array_equal([a.stamp - shift for a in alerts],
                                  [a["stamp"] for a in recorded_alerts])
    np.testing.assert_allclose([a.peak_score for a in alerts],
                               [a["peak_score"] for a in recorded_alerts], rtol=1e-12)


def test_kill_9_leaves_an_mcap_readable_up_to_its_last_chunk(tmp_path, paper_window,
                                                             iiwa: RobotModel):
    t, q, dq, tau = paper_window
    port = free_port()
    prefix = f"kill{port}"
    keys = Keys(prefix)
    out = tmp_path / "killed.mcap"
    session = zenoh.open(explicit_config(listen=[f"tcp/127.0.0.1:{port}"]))
    proc = subprocess.Popen(
        [sys.executable, "-m", "server.cli", "record", "--out", str(out), "--quiet",
         "--no-ros2-bag", "--prefix", prefix, "--zenoh-listen", "",
         "--zenoh-connect", f"tcp/127.0.0.1:{port}"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    robot = None
    try:
        deadline = time.monotonic() + 60
        while not alive(session, keys.service("recorder/arm0"), 1.0):
            assert proc.poll() is None and time.monotonic() < deadline, "recorder never came up"
            time.sleep(0.2)
        robot = RobotPublisher(session, prefix, "arm0", iiwa)
        send(robot, t, q, dq, tau, time.time())  # ≈ 2–3 s: at least two flushes
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
        if robot is not None:
            robot.close()
        session.close()
    assert proc.returncode == -signal.SIGKILL
    with open(out, "rb") as f:  # the mcap library's own stream reader, record by record
        msgs, topics = [], {}
        with pytest.raises(Exception):  # noqa: B017 - the file ends inside a record or chunk
            for rec in StreamReader(f).records:
                if isinstance(rec, Channel):
                    topics[rec.id] = rec.topic
                elif isinstance(rec, Message):
                    msgs.append(rec)
    states = [json.loads(m.data) for m in msgs
              if topics[m.channel_id] == f"/{keys.state('arm0')}"]
    assert len(states) >= 500, len(states)
    assert [s["seq"] for s in states] == list(range(1, len(states) + 1))
    np.testing.assert_array_equal([s["effort"] for s in states], tau[: len(states)])
    assert len(load_track(out, None, salvage=True).stamp) == len(states)
