"""Live ROS 2 without ROS 2: JointState CDR and the rmw_zenoh key / attachment against
independent references, then a JointState serialized by rosbags, put on its rmw_zenoh key
through a real Zenoh router, bridged and detected live.

What this does NOT verify (no ROS 2 here): a real rmw_zenoh_cpp node's traffic. The key
format and the attachment layout follow rmw_zenoh's docs/design.md; the CDR bytes are
checked against a hand-written XCDR1 encoder and rosbags' serializer."""

from __future__ import annotations

import struct
import threading
import time

import numpy as np
import pytest
import zenoh
from rosbags.typesys import Stores, get_typestore

from bridge.ros2live import Ros2Bridge
from detector import DetectorConfig, replay, wire
from detector.errors import InputError, WireError
from detector.ros2 import (
    Attachment,
    JointMap,
    JointSample,
    decode_joint_state,
    encode_joint_state,
    joint_prefixes,
    topic_key,
)
from detector.service import DetectorService
from detector.settings import DetectorSettings, RobotSettings
from detector.transport import Keys, alive, explicit_config
from server.testing import free_port

JS = "sensor_msgs/msg/JointState"
HUMBLE = get_typestore(Stores.ROS2_HUMBLE)
# the key of /joint_states in a public listing of a live rmw_zenoh system (ROS 2 Jazzy)
KEY_SEEN_LIVE = ("0/joint_states/sensor_msgs::msg::dds_::JointState_/"
                 "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e")


def xcdr1_joint_state(sec, nsec, frame, names, q, dq, tau) -> bytes:
    """JointState in plain little-endian CDR, written from the spec (not by rosbags):
    encapsulation 00 01 00 00, then fields aligned to their size from the body's start."""
    body = bytearray()

    def align(n):
        body.extend(b"\0" * (-len(body) % n))

    def string(s):
        align(4)
        raw = s.encode() + b"\0"
        body.extend(struct.pack("<I", len(raw)) + raw)

    align(4)
    body.extend(struct.pack("<iI", sec, nsec))
    string(frame)
    align(4)
    body.extend(struct.pack("<I", len(names)))
    for n in names:
        string(n)
    for v in (q, dq, tau):
        align(4)
        body.extend(struct.pack("<I", len(v)))
        if len(v):
            align(8)
            body.extend(struct.pack(f"<{len(v)}d", *v))
    return b"\x00\x01\x00\x00" + bytes(body)


def humble_joint_state(stamp_ns, names, q, dq, tau, frame=""):
    Time, Header = HUMBLE.types["builtin_interfaces/msg/Time"], HUMBLE.types["std_msgs/msg/Header"]
    sec, nsec = divmod(int(stamp_ns), 10**9)
    return bytes(HUMBLE.serialize_cdr(HUMBLE.types[JS](
        Header(Time(sec, nsec), frame), list(names), np.asarray(q, float),
        np.asarray(dq, float), np.asarray(tau, float)), JS))


@pytest.mark.parametrize("n,frame", [(7, ""), (9, "base_link"), (1, "x"), (0, "")])
def test_cdr_bytes_match_rosbags_and_the_spec(n, frame):
    rng = np.random.default_rng(n)
    names = [f"joint_{i}" * (i % 3 + 1) for i in range(n)]  # odd lengths: padding matters
    q, dq, tau = rng.normal(size=(3, n))
    stamp_ns = 1_765_650_000_123_456_789
    ours = encode_joint_state(stamp_ns, names, q, dq, tau, frame)
    assert ours == humble_joint_state(stamp_ns, names, q, dq, tau, frame)
    assert ours == xcdr1_joint_state(1_765_650_000, 123_456_789, frame, names, q, dq, tau)
    s = decode_joint_state(ours)
    assert s.stamp_ns == stamp_ns and s.name == tuple(names) and s.frame_id == frame
    np.testing.assert_array_equal(s.effort, tau)
    # columns of a (samples, joints) table are strided views: the same bytes
    table = np.stack([q, dq, tau], axis=1)
    assert encode_joint_state(stamp_ns, names, table[:, 0], table[:, 1], table[:, 2],
                              frame) == ours


def test_decoding_garbage_is_a_wire_error():
    with pytest.raises(WireError):
        decode_joint_state(b"\x00\x01\x00\x00\xff\xff")


def test_rmw_zenoh_key_and_attachment_layout():
    assert topic_key("/joint_states", hash_=None) == KEY_SEEN_LIVE
    assert topic_key("/robot1/joint_states", 3) == \
        "3/robot1/joint_states/sensor_msgs::msg::dds_::JointState_/*"
    with pytest.raises(InputError):
        topic_key("/a/*/b")
    gid = bytes(range(16))
    raw = Attachment(42, 1_765_650_000_000_000_001, gid).to_bytes()
    # design.md: int64 LE sequence number, int64 LE timestamp [ns], 1 byte GID length, GID
    assert raw == (42).to_bytes(8, "little") + (1_765_650_000_000_000_001).to_bytes(
        8, "little") + b"\x10" + gid
    assert Attachment.from_bytes(raw) == Attachment(42, 1_765_650_000_000_000_001, gid)
    with pytest.raises(WireError):
        Attachment.from_bytes(raw[:20])


def test_joint_map_by_name_extra_joints_sign():
    m = JointMap(("a", "b", "c"), effort_sign=-1)
    s = JointSample(1.0, 10**9, ("x", "c", "a", "b"), np.array([9, 3, 1, 2.0]),
                    np.array([9, 30, 10, 20.0]), np.array([9, 300, 100, 200.0]))
    q, _dq, tau = m(s)
    np.testing.assert_array_equal(q, [1, 2, 3])
    np.testing.assert_array_equal(tau, [-100, -200, -300])
    with pytest.raises(InputError, match="no joint"):
        m(JointSample(1.0, 10**9, ("a", "b"), np.zeros(2), np.zeros(2), np.zeros(2)))
    with pytest.raises(InputError, match="effort is empty"):
        m(JointSample(1.0, 10**9, ("a", "b", "c"), np.zeros(3), np.zeros(3), np.zeros(0)))
    # a model joint named twice is refused (the last copy won); another device's, ignored
    with pytest.raises(InputError, match=r"names joint\(s\) \['b'\] more than once"):
        m(JointSample(1.0, 10**9, ("a", "b", "c", "b"), np.zeros(4), np.zeros(4), np.zeros(4)))
    q, _dq, _tau = m(JointSample(1.0, 10**9, ("x", "a", "b", "c", "x"), np.arange(5.0),
                                 np.zeros(5), np.zeros(5)))
    np.testing.assert_array_equal(q, [1, 2, 3])


def test_joint_map_with_a_prefix_and_its_hint():
    """`prefix`: the model's joint a is the JointState's r_a; names under a prefix that was
    not given are named in the error, with every prefix that fits."""
    m = JointMap(("a", "b"), prefix="r_")
    assert m.wanted == ("r_a", "r_b")
    s = JointSample(1.0, 10**9, ("l_a", "r_b", "l_b", "r_a"), np.array([1, 2, 3, 4.0]),
                    np.zeros(4), np.array([10, 20, 30, 40.0]))
    q, _dq, tau = m(s)
    np.testing.assert_array_equal(q, [4, 2])
    np.testing.assert_array_equal(tau, [40, 20])
    with pytest.raises(InputError, match=r"prefixes \['l_', 'r_'\]"):
        JointMap(("a", "b"))(s)
    with pytest.raises(InputError, match=r"the prefix 'l_': pass --joint-prefix l_"):
        JointMap(("a", "b"), prefix="x_")(JointSample(1.0, 10**9, ("l_a", "l_b"), np.zeros(2),
                                                       np.zeros(2), np.zeros(2)))
    assert joint_prefixes(("l_a", "l_b", "r_a"), ("a", "b")) == ["l_"]  # r_ lacks r_b
    assert joint_prefixes(("a", "b"), ("a", "b")) == []
    # no prefix fits: a joint the robot does not report may be one to lock (a gripper's)
    with pytest.raises(InputError, match=r"no joint\(s\) \['r_b'\] of the model \(it has "
                       r"\['r_a'\]\); a joint of the URDF that the robot does not report "
                       r"\(a gripper's\) can be left out of the model with --locked-joints$"):
        m(JointSample(1.0, 10**9, ("r_a",), np.zeros(1), np.zeros(1), np.zeros(1)))


def test_a_live_ros2_stream_keeps_the_clock_of_its_first_message(iiwa):
    """Header stamps in sim time, source timestamps in wall time: a message without a header
    stamp in a header-timed stream is dropped and counted (it took the source time, 1.8e9 s
    away); a new publisher chooses again, and a stream without header stamps keeps the
    source clock even when one message has one."""
    bridge = Ros2Bridge(RobotSettings.load(), iiwa)
    names, zeros = iiwa.joint_names, np.zeros(7)

    def sample(stamp_ns, source_ns, gid=1):
        return bridge._sample(humble_joint_state(stamp_ns, names, zeros, zeros, zeros),
                              Attachment(1, source_ns, bytes([gid]) * 16).to_bytes())

    wall = 1_765_650_000_000_000_000
    assert sample(1_000_000, wall)[0] == pytest.approx(1e-3)
    assert sample(0, wall + 1_000_000) is None
    assert sample(3_000_000, wall + 2_000_000)[0] == pytest.approx(3e-3)
    assert bridge.stats.invalid == 1 and "stamp" in bridge.stats.errors
    assert sample(0, wall + 5_000_000, gid=2)[0] == pytest.approx(wall * 1e-9 + 5e-3)
    assert sample(7_000_000, wall + 6_000_000, gid=2)[0] == pytest.approx(wall * 1e-9 + 6e-3)
    assert bridge.stats.restarts == 1 and bridge.stats.invalid == 1


def test_rosbags_joint_state_on_rmw_zenoh_key_is_detected_live(paper_window, iiwa):
    t, q, dq, tau = paper_window
    ros_port, det_port = free_port(), free_port()
    router = zenoh.open(explicit_config(listen=[f"tcp/127.0.0.1:{ros_port}"], mode="router"))
    prefix = f"ros2test{det_port}"
    det_settings = DetectorSettings.load(
        prefix=prefix, zenoh_listen=f"tcp/127.0.0.1:{det_port}", zenoh_connect="")
    bridge_settings = RobotSettings.load(prefix=prefix, zenoh_listen="",
                                         zenoh_connect=f"tcp/127.0.0.1:{det_port}")
    service = DetectorService(det_settings).start()
    own = zenoh.open(explicit_config(connect=[f"tcp/127.0.0.1:{det_port}"]))
    keys = Keys(prefix)
    alerts, index = [], []
    sub_a = own.declare_subscriber(keys.alert("*"), zenoh.handlers.FifoChannel(1024))
    sub_i = own.declare_subscriber(keys.index("*"), zenoh.handlers.FifoChannel(8192))
    stop = threading.Event()
    bridge = Ros2Bridge(bridge_settings, iiwa, "/joint_states",
                        ros2_connect=[f"tcp/127.0.0.1:{ros_port}"], session=own)
    th = threading.Thread(target=bridge.run, args=(stop,), daemon=True)
    # the ROS 2 node: a peer of the router, as rmw_zenoh_cpp's default session is
    node = zenoh.open(explicit_config(connect=[f"tcp/127.0.0.1:{ros_port}"]))
    try:
        th.start()
        assert alive(own, keys.service("detector"), 5.0)
        # BLOCK: this tests decoding and detection, not Zenoh's drop policy under CI load
        pub = node.declare_publisher(KEY_SEEN_LIVE,
                                     congestion_control=zenoh.CongestionControl.BLOCK)
        deadline = time.monotonic() + 10
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.05)
        assert pub.matching_status.matching, "the bridge's subscription never reached the node"
        base_ns = (time.time_ns() // 10**6) * 10**6
        stamps_ns = base_ns + np.round(t * 1e9).astype(np.int64)
        names = [*iiwa.joint_names[::-1], "gripper"]  # another order, one extra joint
        gid = bytes(range(100, 116))
        for k in range(len(t)):
            payload = humble_joint_state(stamps_ns[k], names, [*q[k][::-1], 0.0],
                                         [*dq[k][::-1], 0.0], [*tau[k][::-1], 0.0])
            pub.put(payload, attachment=Attachment(k + 1, int(stamps_ns[k]), gid).to_bytes())
            if k % 20 == 19:
                time.sleep(0.01)
        quiet = time.monotonic()
        while time.monotonic() - quiet < 1.5 and time.monotonic() - deadline < 30:
            got = False
            for sub, out, cls in ((sub_i, index, wire.Index), (sub_a, alerts, wire.Alert)):
                while (s := sub.try_recv()) is not None:
                    out.append(cls.from_json(s.payload.to_bytes()))
                    got = True
            if got:
                quiet = time.monotonic()
            time.sleep(0.02)
    finally:
        stop.set()
        th.join(10)
        for s in (sub_a, sub_i):
            s.undeclare()
        service.stop()
        for sess in (node, own, router):
            sess.close()
    assert bridge.stats.published == len(t) and bridge.stats.invalid == 0
    assert len(index) == len(t) and [m.seq for m in index] == list(range(1, len(t) + 1))
    ref = replay(iiwa, stamps_ns * 1e-9, q, dq, tau, DetectorConfig()).events
    assert any(e.level == "collision" and e.edge == "start" for e in ref)
    assert [(a.level, a.edge) for a in alerts] == [(e.level, e.edge) for e in ref]
    np.testing.assert_allclose([a.stamp for a in alerts], [e.stamp for e in ref], atol=1e-6)
