"""The detector service's staged batches (decode all, step all, publish all) give, robot by
robot, exactly what a Detector stepping the same samples alone gives, whatever the
interleaving of the robots and the batch sizes. Real Zenoh session (no endpoints, no
multicast): the service publishes, a subscriber in the same session receives."""

from __future__ import annotations

import time

import numpy as np
import zenoh
from test_pipeline_support import Trajectory

from detector import Detector, RobotModel, wire
from detector.service import DetectorService
from detector.settings import load
from detector.transport import explicit_config


def test_batches_of_many_robots_match_each_robot_alone() -> None:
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
        svc = DetectorService(load(prefix="tb", info_timeout=0.2), session=session)
        subs = {topic: session.declare_subscriber(f"tb/robot/*/{topic}",
                                                  zenoh.handlers.FifoChannel(100_000))
                for topic in ("index", "alert")}
        cache: dict[str, str] = {}
        rng = np.random.default_rng(0)
        nxt = dict.fromkeys(robots, 0)
        while any(k < T for k in nxt.values()):
            batch = []
            for _ in range(int(rng.integers(1, 12))):  # random interleaving and batch size
                r = str(rng.choice([r for r, k in nxt.items() if k < T] or ["a"]))
                if nxt[r] < T:
                    batch.append((f"tb/robot/{r}/state", payloads[r][nxt[r]]))
                    nxt[r] += 1
            svc._drain_control()  # as the worker does between batches (models get installed)
            svc._on_batch(batch, cache)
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
    assert any(alerts[r] for r in ("a", "b"))  # the collisions were seen
