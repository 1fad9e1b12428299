"""The detector service's staged batches (decode all, step all, publish all) give, robot by
robot, exactly what a Detector stepping the same samples alone gives, whatever the
interleaving of the robots and the batch sizes, and in order: a batch's messages are put at
its end, OUTBOX_MAX at a time (5 here, so that batches of up to 11 samples also put some in
the middle). Real Zenoh session (no endpoints, no multicast): the service publishes, a
subscriber in the same session receives."""

from __future__ import annotations

import contextlib
import math
import time

import numpy as np
import pytest
import zenoh
from test_pipeline_support import Trajectory, drain, wait_until

from detector import Detector, RobotModel, service, wire
from detector.service import SUMMARY_IDLE_S, DetectorService
from detector.settings import DetectorSettings
from detector.summary import BUCKET_S
from detector.transport import explicit_config


def test_batches_of_many_robots_match_each_robot_alone(monkeypatch) -> None:
    monkeypatch.setattr(service, "OUTBOX_MAX", 5)
    T = 1200
    robots = {
        "a": (RobotModel.preset("iiwa"),
              Trajectory(RobotModel.preset("iiwa"), T, seed=1,
                         collisions=[(0.4, 0.6, "lbr_iiwa_link_4", (0, 60, 0))])),
        "b": (RobotModel.preset("panda"),
              Trajectory(RobotModel.preset("panda"), T, seed=2,
                         collisions=[(0.7, 0.9, "panda_link3", (40, 0, 30))])),
        "c": (RobotModel.preset("iiwa"), Trajectory(RobotModel.preset("iiwa"), T, seed=3)),
    }
    stamp0 = 1.7e9
    payloads = {r: [tr.state(k, stamp0).to_json() for k in range(T)]
                for r, (_, tr) in robots.items()}
    session = zenoh.open(explicit_config())
    try:
        svc = DetectorService(DetectorSettings.load(prefix="tb", info_timeout=0.2), session=session)
        subs = {topic: session.declare_subscriber(f"tb/robot/*/{topic}",
                                                  zenoh.handlers.FifoChannel(100_000))
                for topic in ("index", "alert", "summary")}
        rng = np.random.default_rng(0)
        nxt = dict.fromkeys(robots, 0)
        # the first half as it comes (models resolved meanwhile: samples held, then all at
        # once), the second half once every robot's detector is installed (the batches)
        half = T // 2
        while any(k < half for k in nxt.values()):
            r = min(nxt, key=nxt.get)
            svc._drain_control()
            svc._on_batch([(f"tb/robot/{r}/state", payloads[r][nxt[r]])], time.time())
            nxt[r] += 1
        deadline = time.monotonic() + 60
        while any(st.detector is None for st in svc.streams.values()):
            assert time.monotonic() < deadline, "models not resolved"
            time.sleep(0.05)
            svc._drain_control()
        while any(k < T for k in nxt.values()):
            batch = []
            for _ in range(int(rng.integers(1, 12))):  # random interleaving and batch size
                r = str(rng.choice([r for r, k in nxt.items() if k < T] or ["a"]))
                if nxt[r] < T:
                    batch.append((f"tb/robot/{r}/state", payloads[r][nxt[r]]))
                    nxt[r] += 1
            svc._drain_control()  # as the worker does between batches (models get installed)
            svc._on_batch(batch, time.time())
        deadline = time.monotonic() + 60  # models resolved meanwhile or not: wait, install
        while len(svc.streams) < len(robots) or any(
                st.detector is None for st in svc.streams.values()):
            assert time.monotonic() < deadline, "models not resolved"
            time.sleep(0.05)
            svc._drain_control()
        deadline = time.monotonic() + 10
        got: dict[str, list] = {r: [] for r in robots}
        alerts: dict[str, list] = {r: [] for r in robots}
        while sum(map(len, got.values())) < len(robots) * T and time.monotonic() < deadline:
            for s in iter(subs["index"].try_recv, None):
                got[str(s.key_expr).split("/")[2]].append(wire.Index.from_json(
                    s.payload.to_bytes()))
            time.sleep(0.01)
        for s in iter(subs["alert"].try_recv, None):
            alerts[str(s.key_expr).split("/")[2]].append(wire.Alert.from_json(
                s.payload.to_bytes()))
        time.sleep(SUMMARY_IDLE_S)
        svc.publish_status()  # the stream stopped: each robot's open bucket goes out
        summaries: dict[str, list] = {r: [] for r in robots}
        deadline = time.monotonic() + 10
        while sum(s.seq for v in summaries.values() for s in v[-1:]) < len(robots) * (T - 1):
            assert time.monotonic() < deadline, "summaries missing"
            for s in iter(subs["summary"].try_recv, None):
                summaries[str(s.key_expr).split("/")[2]].append(wire.Summary.from_json(
                    s.payload.to_bytes()))
            time.sleep(0.01)
        for sub in subs.values():
            sub.undeclare()
        svc.stop()
    finally:
        session.close()
    for r, (model, _tr) in robots.items():
        assert [m.seq for m in got[r]] == list(range(T)), r
        det = Detector(model, svc.config)
        expected_alerts = []
        for k, m in enumerate(got[r]):
            msg = wire.State.from_json(payloads[r][k])
            res = det.step(msg.stamp, msg.position, msg.velocity, msg.effort)
            np.testing.assert_array_equal(m.tau_ext, res.tau_ext)
            np.testing.assert_array_equal(m.N, res.N)
            np.testing.assert_array_equal(m.s, res.s)
            assert m.score == res.score and m.flags.collision == res.collision
            expected_alerts += [(e.level, e.edge, e.stamp) for e in res.events]
        assert [(a.level, a.edge, a.stamp) for a in alerts[r]] == expected_alerts, r
        # the summaries: consecutive buckets of the published samples, their extremes exact
        assert [s.first_seq for s in summaries[r]] == [0] + [s.seq + 1 for s in
                                                             summaries[r][:-1]], r
        assert summaries[r][-1].seq == T - 1
        for s in summaries[r]:
            part = got[r][s.first_seq:s.seq + 1]
            assert s.count == len(part) and s.last == part[-1]
            assert len({math.floor(m.stamp / BUCKET_S) for m in part}) == 1
            assert (s.min.score, s.max.score) == (min(m.score for m in part),
                                                  max(m.score for m in part))
            np.testing.assert_array_equal(s.max.N, np.max([m.N for m in part], axis=0))
            np.testing.assert_array_equal(s.min.tau_ext, np.min([m.tau_ext for m in part], axis=0))
    assert any(alerts[r] for r in ("a", "b"))  # the collisions were seen


def _first_sample_resolved(svc: DetectorService, key: str, payload: bytes,
                           robot_id: str) -> None:
    """Feed one robot's first sample and drain control until its model is installed."""
    svc._on_batch([(key, payload)], time.time())
    deadline = time.monotonic() + 60
    while svc.streams[robot_id].detector is None:
        assert time.monotonic() < deadline, "model not resolved"
        time.sleep(0.05)
        svc._drain_control()


def test_a_restart_in_the_same_batch_ends_what_the_sample_before_started() -> None:
    model = RobotModel.preset("iiwa")
    tr = Trajectory(model, 600, seed=4, collisions=[(0.2, 0.5, "lbr_iiwa_link_4", (0, 80, 0))])
    stamp0 = 1.7e9
    payloads = [tr.state(k, stamp0).to_json() for k in range(600)]
    session = zenoh.open(explicit_config())
    try:
        svc = DetectorService(DetectorSettings.load(prefix="tr", info_timeout=0.2), session=session)
        det = Detector(model, svc.config)  # offline: where the collision starts
        onset = next(k for k in range(600) if any(
            e.level == "collision" and e.edge == "start"
            for e in det.step(*(lambda m: (m.stamp, m.position, m.velocity, m.effort))(
                wire.State.from_json(payloads[k]))).events))
        active = {"contact": det._contact, "collision": det._collision}
        peaks = {level: det.peak(level)[0] for level in active}
        sub = session.declare_subscriber("tr/robot/*/alert", zenoh.handlers.FifoChannel(1000))
        key = "tr/robot/a/state"
        _first_sample_resolved(svc, key, payloads[0], "a")
        for k in range(1, onset):
            svc._on_batch([(key, payloads[k])], time.time())
        restart = tr.state(0, stamp0 + 10.0)  # seq 0 again, later: the robot restarted
        svc._on_batch([(key, payloads[onset]), (key, restart.to_json())], time.time())
        time.sleep(0.2)
        alerts = [wire.Alert.from_json(s.payload.to_bytes()) for s in iter(sub.try_recv, None)]
        sub.undeclare()
        svc.stop()
    finally:
        session.close()
    ends = {a.level for a in alerts if a.edge == "end" and a.rule == "restart"}
    assert active["collision"] and ends == {lvl for lvl, on in active.items() if on}
    assert all(a.stamp == restart.stamp for a in alerts if a.rule == "restart")
    # with the episode's peak score, as the detector stepping the same samples saw it (0
    # before, whatever the episode reached)
    for a in alerts:
        if a.rule == "restart":
            assert a.peak_score == pytest.approx(peaks[a.level], rel=1e-9) and a.peak_score > 0


def test_reordered_joints_reach_the_kernel_in_the_warmed_up_signature() -> None:
    """A robot that sends its joints in another order, with extra (locked) ones, is stepped
    with the signatures `compile_kernels` made: the worker never compiles live (it did, for
    seconds, with non-contiguous rows from fancy indexing)."""
    from detector import DetectorConfig, compile_kernels
    from detector._kernels import detector_step

    panda = RobotModel.preset("panda")
    compile_kernels(panda, DetectorConfig())
    before = len(detector_step.signatures)
    session = zenoh.open(explicit_config())
    try:
        svc = DetectorService(DetectorSettings.load(prefix="to", info_timeout=0.2,
                                                    robot="panda"), session=session)
        names = ("panda_finger_joint1", *reversed(panda.joint_names), "panda_finger_joint2")
        q = 0.5 * (panda.lower + panda.upper)
        deadline = time.monotonic() + 60
        k = 0
        while svc.streams.get("arm") is None or svc.streams["arm"].detector is None or k < 50:
            assert time.monotonic() < deadline, "no detector for the robot"
            state = wire.State(1.7e9 + k * 1e-3, k, names, [0.02, *q[::-1].tolist(), 0.02],
                               [0.0] * 9, [0.0, *panda.gravity(q)[::-1].tolist(), 0.0])
            svc._drain_control()
            svc._on_state("arm", state.to_json(), time.time())
            k += 1
            time.sleep(0.01 if svc.streams["arm"].detector is None else 0.0)
        assert svc.streams["arm"].health.samples >= 10
        assert len(detector_step.signatures) == before, detector_step.signatures
        svc.stop()
    finally:
        session.close()


def test_an_alert_after_our_handed_over_range_is_mirrored_once_we_step_down() -> None:
    """A detector that handed a robot over at seq U still publishes up to U - 1; an alert of
    the new active one for a seq ≥ U that reaches it before its own sample U is kept and
    mirrored at the step-down (it was dropped, so a later takeover did not carry the latch:
    the CI failure of test_scale's kill -9 test)."""
    from detector.lease import Lease

    model = RobotModel.preset("iiwa")
    tr = Trajectory(model, 400, seed=5)
    stamp0 = 1.7e9
    payloads = [tr.state(k, stamp0).to_json() for k in range(400)]
    session = zenoh.open(explicit_config())
    try:
        svc = DetectorService(DetectorSettings.load(prefix="th", info_timeout=0.2,
                                                    detector_id="b"), session=session)
        key = "th/robot/arm0/state"
        _first_sample_resolved(svc, key, payloads[0], "arm0")
        st = svc.streams["arm0"]
        st.lease = lease = Lease("arm0", "b")
        lease.declare()  # alone: b publishes from its next sample
        for k in range(1, 100):
            svc._on_batch([(key, payloads[k])], time.time())
        assert st.active and not st.collision
        lease.update("a", True)
        U = lease.on_ask("a", 150).until  # a (the lower id) takes over at 150
        assert U == 150
        for k in range(100, 140):
            svc._on_batch([(key, payloads[k])], time.time())
        svc._mirror("arm0", wire.Alert(stamp=tr.state(U + 3, stamp0).stamp, seq=U + 3,
                                       level="collision", edge="start", rule="score",
                                       peak_score=4.0))
        assert st.active and not st.told.collision  # still ours up to U - 1: not yet
        for k in range(140, U):
            svc._on_batch([(key, payloads[k])], time.time())
        assert st.active and not st.collision
        svc._on_batch([(key, payloads[U])], time.time())  # a's range: b steps down
        assert not st.active and st.told.collision and st.collision
        assert st.detector is not None and st.detector.step(
            *(lambda m: (m.stamp, m.position, m.velocity, m.effort))(
                wire.State.from_json(payloads[U + 1]))).collision  # the latch is followed
        svc.stop()
    finally:
        session.close()


def _resolved_alone(prefix: str, me: str, tr: Trajectory, stamp0: float, n: int,
                    others: tuple[str, ...] = ()):
    """A service `me` on an isolated session, robot arm0's model installed, its lease
    declared (alone: active from its next sample; else beside the tokens of `others`) and
    `n` samples processed. Returns (session, service, stream, feed(k))."""
    from detector.lease import Lease

    session = zenoh.open(explicit_config())
    svc = DetectorService(DetectorSettings.load(prefix=prefix, info_timeout=0.2,
                                                detector_id=me), session=session)
    key = f"{prefix}/robot/arm0/state"
    payloads = [tr.state(k, stamp0).to_json() for k in range(len(tr.t))]
    _first_sample_resolved(svc, key, payloads[0], "arm0")
    st = svc.streams["arm0"]
    st.lease = Lease("arm0", me)
    for other in others:
        st.lease.update(other, True)
    st.lease.declare()
    for k in range(1, n):
        svc._on_batch([(key, payloads[k])], time.time())
    assert st.active != bool(others)
    return session, svc, st, lambda k: svc._on_batch([(key, payloads[k])], time.time())


def test_an_alert_of_a_detector_active_at_the_same_time_is_carried() -> None:
    """Two detectors that declare their tokens at the same moment both go active alone
    until the lower id asks. An alert that the other one announced meanwhile was dropped
    (we were active, not standby), so a later takeover did not carry its latch: the CI
    failure of test_scale's kill -9 test. Now it is what the bus was told: answered to the
    asker, latched at our step-down, carried at takeover."""
    model = RobotModel.preset("iiwa")
    tr = Trajectory(model, 400, seed=6)
    stamp0 = 1.7e9
    session, svc, st, feed = _resolved_alone("tw", "b", tr, stamp0, 100)
    try:
        lease = st.lease
        assert not st.collision
        svc._mirror("arm0", wire.Alert(stamp=tr.state(90, stamp0).stamp, seq=90,
                                       level="collision", edge="start", rule="score",
                                       peak_score=4.0))  # a, active alone too, saw one
        assert st.active and st.told.collision and svc._told_of("arm0") == (False, True)
        assert not st.collision  # our own decision, ours to publish up to the handover
        lease.update("a", True)
        U = lease.on_ask("a", 150).until
        for k in range(100, U + 1):
            feed(k)
        assert not st.active and st.collision  # stepped down at U, the latch followed
        lease.update("a", False)  # a is killed: b takes over at once, alone
        assert not lease.wants() and lease.first is not None
        sub = session.declare_subscriber("tw/robot/arm0/index", zenoh.handlers.FifoChannel(99))
        for k in range(U + 1, U + 20):
            feed(k)
        published = _received(sub, 19, wire.Index.from_json)
        assert [x.seq for x in published] == list(range(U + 1, U + 20))
        assert all(x.flags.collision for x in published)  # the latch, carried
        sub.undeclare()
        svc.stop()
    finally:
        session.close()


def test_a_collision_in_the_answer_of_a_detector_active_at_the_same_time_latches() -> None:
    """The lower id, active alone, asks the other one that went active at the same moment:
    a collision in its answer (announced while both published) is latched and kept."""
    from detector.lease import Answer

    model = RobotModel.preset("iiwa")
    tr = Trajectory(model, 300, seed=7)
    session, svc, st, feed = _resolved_alone("tx", "a", tr, 1.7e9, 100)
    try:
        lease = st.lease
        lease.update("b", True)  # its token arrives: maybe active alone as well
        assert lease.wants()
        T = lease.ask()
        best = lease.answered([Answer("b", True, T, "a", contact=False, collision=True)], set())
        svc._answered("arm0", best)
        assert st.active and st.told.collision and st.collision
        for k in range(100, 140):
            feed(k)
        assert st.collision and st.detector.step(
            *(lambda m: (m.stamp, m.position, m.velocity, m.effort))(tr.state(150, 1.7e9))
        ).collision
        svc.stop()
    finally:
        session.close()


def _received(sub, n: int, decode) -> list:
    """What `sub` received, decoded, once it holds `n` samples (at most 5 s)."""
    out: list = []

    def enough() -> bool:
        out.extend(drain(sub, lambda s: decode(s.payload.to_bytes())))
        return len(out) >= n

    with contextlib.suppress(TimeoutError):  # the caller's asserts tell what came
        wait_until(enough, 5, 0.01, what=f"{n} samples")
    return out


def test_a_collision_older_than_the_incumbents_word_yields_at_a_planned_handover() -> None:
    """`a` (lower id) was cut off or behind: its own collision is still latched while the
    active `b` told the bus it ended. At the handover `a` takes the robot without announcing
    that collision again (CI: a push announced twice after a network cut), and its index says
    what the bus was told."""
    from detector.lease import Answer

    model = RobotModel.preset("iiwa")
    tr = Trajectory(model, 500, seed=8, collisions=[(0.05, 0.12, "lbr_iiwa_link_4", (0, 80, 0))])
    session, svc, st, feed = _resolved_alone("ty", "a", tr, 1.7e9, 200, others=("b",))
    try:
        lease = st.lease
        assert st.collision and not st.told.collision  # ours, as standby: never published
        assert lease.wants()
        T = lease.ask()
        isub = session.declare_subscriber("ty/robot/arm0/index", zenoh.handlers.FifoChannel(999))
        asub = session.declare_subscriber("ty/robot/arm0/alert", zenoh.handlers.FifoChannel(99))
        for k in range(200, T + 30):
            feed(k)  # held: our request is out
        assert len(st.held) == 30
        best = lease.answered([Answer("b", True, T + 10, "a")], set())  # b: no collision
        svc._answered("arm0", best)
        for k in range(T + 30, T + 60):
            feed(k)
        index = _received(isub, 50, wire.Index.from_json)
        assert [x.seq for x in index] == list(range(T + 10, T + 60))
        assert not any(x.flags.collision for x in index)
        assert not st.collision and not st.detector.step(
            *(lambda m: (m.stamp, m.position, m.velocity, m.effort))(tr.state(T + 60, 1.7e9))
        ).collision
        alerts = _received(asub, 1, wire.Alert.from_json)
        assert not [a for a in alerts if a.level == "collision"], alerts
        svc.stop()
    finally:
        session.close()


def test_joint_names_under_a_prefix_are_named_in_the_error() -> None:
    """A state whose names are the model's under a prefix (left_lbr_iiwa_joint_1...) is
    counted as unknown joints, and the error says which prefix would map it."""
    iiwa = RobotModel.preset("iiwa")
    tr = Trajectory(iiwa, 50, seed=4)
    session = zenoh.open(explicit_config())
    try:
        svc = DetectorService(DetectorSettings.load(prefix="tj", robot="iiwa"), session=session)
        good = [tr.state(k, 1.7e9) for k in range(50)]
        for msg in good[:5]:  # the model resolves on the first sample
            svc._on_batch([("tj/robot/r/state", msg.to_json())], time.time())
        wait_until(lambda: svc._drain_control() or svc.streams["r"].detector is not None, 60)
        renamed = [wire.State(m.stamp, m.seq, tuple(f"left_{n}" for n in m.name), m.position,
                              m.velocity, m.effort).to_json() for m in good[5:10]]
        svc._on_batch([("tj/robot/r/state", p) for p in renamed], time.time())
        h = svc.streams["r"].health
        assert h.errors.get("unknown_joints") == 5, h.errors
        assert "under the prefix(es) ['left_']: run the detector with --joint-prefix left_" \
            in h.last_error, h.last_error
        svc.stop()
    finally:
        session.close()


def test_a_detector_with_a_joint_prefix_takes_the_model_joints_under_it() -> None:
    """`detect --joint-prefix left_`: states naming the model's joints left_<joint>, in any
    order, give the index a Detector stepping the same samples gives; the model's own names
    are still taken, and a state under another prefix is still refused."""
    iiwa = RobotModel.preset("iiwa")
    T = 200
    tr = Trajectory(iiwa, T + 1, seed=5,
                    collisions=[(0.08, 0.16, "lbr_iiwa_link_5", (0, 50, 0))])
    good = [tr.state(k, 1.7e9) for k in range(T)]
    order = np.random.default_rng(5).permutation(iiwa.n)

    def renamed(m: wire.State, prefix: str) -> bytes:
        return wire.State(m.stamp, m.seq, tuple(prefix + m.name[i] for i in order),
                          [m.position[i] for i in order], [m.velocity[i] for i in order],
                          [m.effort[i] for i in order]).to_json()

    session = zenoh.open(explicit_config())
    try:
        svc = DetectorService(DetectorSettings.load(prefix="tk", robot="iiwa",
                                                    joint_prefix="left_"), session=session)
        sub = session.declare_subscriber("tk/robot/r/index", zenoh.handlers.FifoChannel(1000))
        svc._on_batch([("tk/robot/r/state", renamed(good[0], "left_"))], time.time())
        wait_until(lambda: svc._drain_control() or svc.streams["r"].detector is not None, 60)
        for m in good[1:150]:
            svc._on_batch([("tk/robot/r/state", renamed(m, "left_"))], time.time())
        for m in good[150:]:  # the model's own names, in its order
            svc._on_batch([("tk/robot/r/state", m.to_json())], time.time())
        svc._on_batch([("tk/robot/r/state", renamed(tr.state(T, 1.7e9), "right_"))],
                      time.time())
        h = svc.streams["r"].health
        assert h.errors.get("unknown_joints") == 1, h.errors
        assert "under the prefix(es) ['right_']" in h.last_error, h.last_error
        got = _received(sub, T, wire.Index.from_json)
        det = Detector(iiwa, svc.config)
        want = [det.step(m.stamp, np.array(m.position), np.array(m.velocity),
                         np.array(m.effort)) for m in good]
        assert [x.seq for x in got] == list(range(T))
        np.testing.assert_allclose([x.tau_ext for x in got], [w.tau_ext for w in want],
                                   rtol=1e-9, atol=1e-9)
        assert [x.flags.collision for x in got] == [w.collision for w in want]
        assert any(x.flags.collision for x in got)  # the push on link 5 was seen
        svc.stop()
    finally:
        session.close()


def test_a_stream_slower_than_the_config_gets_a_config_fitted_to_its_step(caplog) -> None:
    """A 250 Hz robot under the default config (dt 1 ms, gain 800 1/s: gain × step 3.2):
    the observer diverged, a collision was raised at the third sample and stayed latched,
    samples were refused as overflow and the real collision was never announced. The
    service fits the config to the stream's step as `nullguard analyze` does (dt 4 ms, gain
    0.8 / step), says so, and finds the one collision, in its window."""
    model = RobotModel.preset("iiwa")
    T, dt = 1500, 4e-3  # 6 s
    tr = Trajectory(model, T, dt=dt, seed=4, collisions=[(3.0, 3.3, "lbr_iiwa_link_4",
                                                          (0, 80, 0))])
    stamp0 = 1.7e9
    session = zenoh.open(explicit_config())
    try:
        svc = DetectorService(DetectorSettings.load(prefix="tr", info_timeout=0.2),
                              session=session)
        alerts = session.declare_subscriber("tr/robot/*/alert", zenoh.handlers.FifoChannel(100))
        key = "tr/robot/slow/state"
        with caplog.at_level("WARNING", logger="nullguard.detect"):
            _first_sample_resolved(svc, key, tr.state(0, stamp0).to_json(), "slow")
            for k in range(1, T):
                svc._on_batch([(key, tr.state(k, stamp0).to_json())], time.time())
        st = svc.streams["slow"]
        got = wait_until(lambda: list(iter(alerts.try_recv, None)), 5, what="alerts")
        time.sleep(0.2)
        got += list(iter(alerts.try_recv, None))
        alerts.undeclare()
        svc.stop()
    finally:
        session.close()
    cfg = st.detector.config
    assert cfg.dt == pytest.approx(dt, rel=1e-4) and cfg.gain == pytest.approx(0.8 / dt, rel=1e-4)
    assert "samples 4 ms apart (250 Hz): the detector config is for dt 1 ms, at which its " \
        "gain overshoots (gain × step 3.20); using dt 4 ms, gain 200 1/s" in caplog.text
    assert st.health.invalid == 0  # no sample refused (they overflowed)
    starts = [wire.Alert.from_json(s.payload.to_bytes()) for s in got]
    collisions = [a for a in starts if a.level == "collision" and a.edge == "start"]
    assert len(collisions) == 1 and stamp0 + 3.0 <= collisions[0].stamp < stamp0 + 3.3, starts


def test_the_library_says_when_the_samples_come_too_far_apart_for_its_gain(caplog) -> None:
    """`Detector.step` at 250 Hz under a 1 kHz config diverged without a word before its
    overflow errors: it says once why, and what to give."""
    model = RobotModel.preset("iiwa")
    tr = Trajectory(model, 20, dt=4e-3, seed=4)
    det = Detector(model)
    with caplog.at_level("WARNING", logger="nullguard.detector"):
        for k in range(8):  # three long steps in a row: said once
            det.step(tr.t[k], tr.q[k], tr.dq[k], tr.tau[k])
    assert caplog.text.count("samples 4 ms apart, at which gain × step = 3.20 ≥ 2: the "
                             "observer diverges") == 1
    assert "a gain below 250 1/s" in caplog.text
