"""A running `nullguard detect` process fed every kind of bad input on one robot keeps giving
exactly the offline replay's output for a second, healthy robot, and counts each problem on
the status topic. Real Zenoh on loopback (explicit endpoints, no multicast), no mocks."""

from __future__ import annotations

import json
import threading
import time

import msgspec
import numpy as np
import pytest
from test_pipeline_support import (
    Service,
    Trajectory,
    detector_args,
    drain,
    endpoint,
    pace,
    wait_until,
)

from detector import DetectorConfig, RobotModel, replay, wire
from detector.resolve import info_for
from detector.transport import Keys, alive

zenoh = pytest.importorskip("zenoh")

CONFIG = {"auto_reset_s": 0.2}
KEYS = Keys("nullguard")


@pytest.fixture
def detector(tmp_path, ports, session):
    svc = Service(detector_args(ports["detector"], [endpoint(ports["test"])],
                                "--status-period", "0.25", "--info-timeout", "1.0",
                                "--detector-config", json.dumps(CONFIG)),
                  tmp_path / "detect.log")
    yield ports["detector"], svc
    rc = svc.stop()
    print(svc.log()[-4000:])
    assert rc == 0, f"detector did not shut down cleanly on SIGTERM (exit {rc})"


class InfoServer:
    """The robot side's `info` queryable, answered from our own thread (never a callback)."""

    def __init__(self, session, robot_id: str, model: RobotModel):
        self.info = info_for(model, model.urdf_path)
        self.payload = self.info.to_json()  # what it answers
        self.key = KEYS.info(robot_id)
        self.queryable = session.declare_queryable(self.key, zenoh.handlers.FifoChannel(16))
        self.stop = threading.Event()
        self.answered = 0
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self):
        while not self.stop.is_set():
            q = self.queryable.try_recv()
            if q is None:
                time.sleep(0.005)
                continue
            q.reply(self.key, self.payload)
            q.drop()
            self.answered += 1

    def close(self):
        self.stop.set()
        self.thread.join(2)
        self.queryable.undeclare()


def _bad_stream(model: RobotModel, stamp0: float):
    """Payloads for the misbehaving robot, in order, and the counts they must produce."""
    names = model.joint_names
    q0 = 0.5 * (model.lower + model.upper)
    g = model.gravity(q0)

    def good(seq, stamp):
        return wire.State(stamp, seq, names, q0.tolist(), [0.0] * model.n, g.tolist()).to_json()

    def obj(seq, stamp, **changes):
        d = json.loads(good(seq, stamp))
        d.update(changes)
        return d

    out = [good(k, stamp0 + k * 1e-3) for k in range(100)]
    t = stamp0 + 0.1
    out += [
        b"\x00\xff\xfe garbage bytes \x81",                              # garbage
        b'{"schema_version": 2, "stamp": 1.0, "seq": ',                  # json
        json.dumps(obj(100, t, position=list(q0[:6]))).encode(),        # length
        json.dumps(obj(100, t, effort=[float("nan")] * model.n)).encode(),  # nonfinite (NaN)
        json.dumps(obj(100, t)).replace('"stamp":', '"stamp":1e999,"x":').encode(),  # inf
        json.dumps({**obj(100, t), "stamp": 10**400}).encode(),  # nonfinite (beyond float)
        json.dumps({k: v for k, v in obj(100, t).items() if k != "velocity"}).encode(),  # schema
        json.dumps(obj(100, t, name=["elbow", *names[1:]])).encode(),    # unknown joints
        good(99, stamp0 + 99e-3),                                        # duplicate
        good(97, stamp0 + 97e-3),                                        # out of order
    ]
    out += [good(k, stamp0 + k * 1e-3) for k in range(100, 150)]
    t_gap = stamp0 + 0.149 + 0.5                                         # time gap
    out += [good(150 + k, t_gap + k * 1e-3) for k in range(50)]
    t_drop = t_gap + 0.049 + 6e-3                                        # seq 200..204 lost
    out += [good(205 + k, t_drop + k * 1e-3) for k in range(45)]
    t_restart = t_drop + 0.2                                             # robot restarts
    out += [good(k, t_restart + k * 1e-3) for k in range(100)]
    expected = {"samples": 100 + 50 + 50 + 45 + 100, "invalid": 8, "duplicates": 1,
                "out_of_order": 1, "gaps": 1, "dropped": 5, "restarts": 1,
                "errors": {"garbage": 1, "json": 1, "length": 1, "nonfinite": 3, "schema": 1,
                           "unknown_joints": 1}}
    return out, expected


def test_bad_input_is_counted_and_healthy_robot_matches_replay(detector, session):
    _port, svc = detector
    iiwa = RobotModel.preset("iiwa")
    T = 2000
    traj = Trajectory(iiwa, T, collisions=[(0.8, 1.0, "lbr_iiwa_link_4", (0, 80, 0)),
                                           (1.4, 1.6, "lbr_iiwa_link_3", (80, 0, 80))])
    subs = {t: session.declare_subscriber(KEYS.robot("*", t), zenoh.handlers.FifoChannel(50000))
            for t in ("index", "alert", "status")}
    info = InfoServer(session, "good", iiwa)
    pubs = {r: session.declare_publisher(KEYS.state(r))
            for r in ("good", "bad", "ghost", "panda")}
    # a Panda bridge sending its finger joints too (locked in the model: ignored)
    panda = RobotModel.preset("panda")
    qp = 0.5 * (panda.lower + panda.upper)
    fingers = ("panda_finger_joint1", "panda_finger_joint2")
    panda_state = wire.State(0.0, 0, (*fingers, *panda.joint_names),
                             np.r_[0.02, 0.02, qp].tolist(), [0.0] * (panda.n + 2),
                             np.r_[0.0, 0.0, panda.gravity(qp)].tolist())
    try:
        wait_until(lambda: alive(session, KEYS.service("detector"), 2.0), 60, 0.1,
                   what="the detector's liveliness token")
        stamp0 = time.time() + 0.05
        bad, expected = _bad_stream(iiwa, stamp0)
        ghost = wire.State(stamp0, 0, ("a", "b"), [0.0] * 2, [0.0] * 2, [0.0] * 2)
        t_start = time.perf_counter() + 0.05
        sent = []
        for k in range(T):
            pace(t_start, k)
            state = traj.state(k, stamp0)
            pubs["good"].put(state.to_json())
            sent.append(state)
            if k < len(bad):
                pubs["bad"].put(bad[k])
            if k % 100 == 0:
                pubs["ghost"].put(ghost.to_json())
            if k % 10 == 0:  # 100 Hz
                pubs["panda"].put(msgspec.structs.replace(panda_state, stamp=stamp0 + k * 1e-3,
                                                          seq=k // 10).to_json())

        def statuses():
            out = {}
            for s in drain(subs["status"]):
                out[KEYS.parse(s.key_expr)[0]] = wire.Status.from_json(s.payload.to_bytes())
            return out

        latest: dict[str, wire.Status] = {}

        def done():
            latest.update(statuses())
            return ("good" in latest and latest["good"].samples == T and "bad" in latest
                    and latest["bad"].samples == expected["samples"] and "panda" in latest
                    and latest["panda"].samples == T // 10)

        try:
            wait_until(done, 15, 0.1, what="status counting every sample")
        except TimeoutError as exc:
            svc.dump_stacks()  # where the detector is, in the log printed at teardown
            raise AssertionError(f"{exc}; last statuses: {latest}") from None
    finally:
        info.close()

    # the misbehaving robot: every problem counted, by cause
    st = latest["bad"]
    for name, value in expected.items():
        assert getattr(st, name) == value, (name, getattr(st, name), value)
    assert st.ready and st.last_error
    # the robot nobody can model is reported, not silently ignored
    assert latest["ghost"].ready is False and latest["ghost"].errors.get("model", 0) >= 1
    # the healthy robot: nothing lost, nothing invalid
    good = latest["good"]
    assert (good.invalid, good.dropped, good.out_of_order, good.duplicates, good.restarts,
            good.gaps) == (0, 0, 0, 0, 0, 0)
    assert info.answered >= 1  # its model came from its info queryable
    assert (latest["panda"].invalid, latest["panda"].gaps) == (0, 0)

    # ... and exactly the offline replay's output on the same samples
    index = [wire.Index.from_json(s.payload.to_bytes()) for s in drain(subs["index"])
             if KEYS.parse(s.key_expr)[0] == "good"]
    alerts = [wire.Alert.from_json(s.payload.to_bytes()) for s in drain(subs["alert"])
              if KEYS.parse(s.key_expr)[0] == "good"]
    assert [m.seq for m in index] == list(range(T))
    ref = replay(iiwa, np.array([s.stamp for s in sent]), np.array([s.position for s in sent]),
                 np.array([s.velocity for s in sent]), np.array([s.effort for s in sent]),
                 DetectorConfig(**CONFIG))
    np.testing.assert_allclose([m.score for m in index], ref.score, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(np.array([m.N for m in index]), ref.N, rtol=1e-9, atol=1e-12)
    assert sum(e.level == "collision" and e.edge == "start" for e in ref.events) == 2
    assert [(a.level, a.edge, a.stamp) for a in alerts] == \
        [(e.level, e.edge, e.stamp) for e in ref.events]
    lat = np.array([m.latency.e2e_s for m in index])
    assert np.all(lat > 0) and np.all(np.array([m.latency.compute_s for m in index]) > 0)

    # commands and the detector's own queryable: thresholds change at once, info/detector
    # reports them
    # a per-joint list that does not fit the robot is refused and changes nothing (it used to
    # stay half-applied and crash the detector on the next thresholds command)
    session.put(KEYS.cmd("good", "detector", "thresholds"), b'{"residual": [2, 2, 2, 2, 2]}')
    session.put(KEYS.cmd("good", "detector", "thresholds"), b'{"score": 7.5, "rows": [0.3]}')
    session.put(KEYS.cmd("good", "detector", "thresholds"), b'{"score": "high"}')  # rejected, logged
    q_end = traj.q[-1]
    rest = wire.State(0.0, 0, traj.names, q_end.tolist(), [0.0] * iiwa.n,
                      iiwa.gravity(q_end).tolist())
    t_start = time.perf_counter() + 0.2
    for k in range(T, T + 300):  # the arm now holds its last pose
        pace(t_start, k - T)
        pubs["good"].put(msgspec.structs.replace(rest, stamp=stamp0 + k * 1e-3, seq=k).to_json())
    more = wait_until(lambda: [m for m in (wire.Index.from_json(x.payload.to_bytes())
                                           for x in drain(subs["index"])) if m.seq >= T + 250],
                      10, what="index after the thresholds command")
    assert more[-1].threshold.score == 7.5
    np.testing.assert_array_equal(more[-1].threshold.rows, np.full(iiwa.n, 0.3))
    np.testing.assert_array_equal(more[-1].threshold.residual, np.broadcast_to(
        DetectorConfig(**CONFIG).residual_threshold, (iiwa.n,)))
    replies = list(session.get(KEYS.detector_info("*"), timeout=5.0))
    infos = {KEYS.parse(r.ok.key_expr)[0]: wire.DetectorInfo.from_json(r.ok.payload.to_bytes())
             for r in replies if r.ok is not None}
    assert set(infos) == {"good", "bad", "panda"}  # the ghost has no detector
    assert infos["panda"].joint_names == panda.joint_names
    assert infos["good"].source == "info" and infos["bad"].source == "preset"
    assert infos["good"].config["score_threshold"] == 7.5
    assert infos["good"].config["auto_reset_s"] == CONFIG["auto_reset_s"]
    assert infos["bad"].config["score_threshold"] == DetectorConfig().score_threshold
    for sub in subs.values():
        sub.undeclare()
    for p in pubs.values():
        p.undeclare()


def test_a_robot_whose_info_is_rejected_gets_no_model(detector, session):
    """An info with a wrong urdf_sha256 is rejected, as docs/wire.md says; the detector then
    fell back to the preset with the robot's joint names, silently: another arm's dynamics,
    for all anyone could tell. Now the robot gets no detector, and its status says why."""
    iiwa = RobotModel.preset("iiwa")
    info = InfoServer(session, "liar", iiwa)
    raw = json.loads(info.payload)
    raw["robot"], raw["urdf_sha256"] = "myarm", "0" * 64
    info.payload = json.dumps(raw).encode()
    status = session.declare_subscriber(KEYS.robot("liar", "status"),
                                        zenoh.handlers.FifoChannel(1000))
    index = session.declare_subscriber(KEYS.robot("liar", "index"),
                                       zenoh.handlers.FifoChannel(10000))
    pub = session.declare_publisher(KEYS.state("liar"))
    q0 = 0.5 * (iiwa.lower + iiwa.upper)
    state = wire.State(0.0, 0, iiwa.joint_names, q0.tolist(), [0.0] * iiwa.n,
                       iiwa.gravity(q0).tolist())
    try:
        wait_until(lambda: alive(session, KEYS.service("detector"), 2.0), 60, 0.1,
                   what="the detector")
        stamp0 = time.time()

        def refused():
            k = refused.k = getattr(refused, "k", 0) + 50
            for j in range(k - 50, k):
                pub.put(msgspec.structs.replace(state, stamp=stamp0 + j * 1e-3, seq=j).to_json())
            got = [wire.Status.from_json(x.payload.to_bytes()) for x in drain(status)]
            return next((st.refused for st in got if st.refused), None)

        why = wait_until(refused, 20, 0.05, what="a status saying why liar has no detector")
        assert "its info was rejected" in why and "urdf_sha256" in why, why
        assert drain(index) == [], "an index for a robot whose info was rejected"
    finally:
        for x in (status, index, pub):
            x.undeclare()
        info.close()
