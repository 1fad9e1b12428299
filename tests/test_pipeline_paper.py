"""The real `nullguard sim serve` and `nullguard detect`, as separate processes talking only
through Zenoh on loopback (explicit endpoints, no multicast), play the paper scenario; the
alerts received are exactly those of `detector.replay` run offline on the same received
state samples (same collisions, same sample), and both services exit cleanly."""

from __future__ import annotations

import json

import numpy as np
import pytest
from test_pipeline_support import (
    Service,
    detector_args,
    drain,
    endpoint,
    wait_until,
)

from detector import DetectorConfig, RobotModel, replay, wire
from detector.transport import Keys, alive

zenoh = pytest.importorskip("zenoh")
pytest.importorskip("pybullet")

CONFIG = {"auto_reset_s": 0.3, "rule": "combined"}  # score or CUSUM, both live
STEPS = 9000  # the paper's three collisions are at 6.0, 6.9 and 7.8 s
KEYS = Keys("nullguard")


@pytest.fixture
def services(tmp_path, ports):
    started: list[Service] = []
    yield started, tmp_path
    for svc in reversed(started):
        svc.stop()
        print(f"--- {svc.log_path.name}\n{svc.log()[-3000:]}")


@pytest.mark.slow
def test_paper_scenario_live_alerts_match_offline_replay(session, services, ports):
    started, tmp = services
    subs = {t: session.declare_subscriber(KEYS.robot("arm0", t),
                                          zenoh.handlers.FifoChannel(200_000))
            for t in ("state", "truth", "index", "alert")}
    det = Service(detector_args(ports["detector"], [endpoint(ports["test"])],
                                "--detector-config", json.dumps(CONFIG)),
                  tmp / "detect.log")
    started.append(det)
    wait_until(lambda: alive(session, KEYS.service("detector"), 2.0), 60, 0.1,
               what="detector")
    # the example subscriber for other tools, as a user would run it
    listen = Service(["listen", "--zenoh-connect", endpoint(ports["detector"]),
                      "--no-zenoh-multicast", "--count", "6", "--duration", "120"],
                     tmp / "listen.log")
    started.append(listen)
    sim = Service(["sim", "serve", "--scenario", "paper", "--no-loop", "--robot-id", "arm0",
                   "--zenoh-listen", endpoint(ports["sim"]),
                   "--zenoh-connect", f"{endpoint(ports['detector'])},{endpoint(ports['test'])}",
                   "--no-zenoh-multicast", "--wait-detector", "30",
                   "--max-steps", str(STEPS)], tmp / "sim.log")
    started.append(sim)

    states: dict[int, wire.State] = {}
    index: dict[int, wire.Index] = {}
    alerts: list[wire.Alert] = []
    truth: list[wire.Truth] = []

    def collect():
        for s in drain(subs["state"]):
            m = wire.State.from_json(s.payload.to_bytes())
            states[m.seq] = m
        for s in drain(subs["index"]):
            m = wire.Index.from_json(s.payload.to_bytes())
            index[m.seq] = m
        alerts.extend(wire.Alert.from_json(s.payload.to_bytes()) for s in drain(subs["alert"]))
        truth.extend(wire.Truth.from_json(s.payload.to_bytes()) for s in drain(subs["truth"]))
        return STEPS - 1 in index

    # a command through Zenoh, mapped onto the live simulator: one more collision, at ~2 s
    wait_until(lambda: collect() or max(states, default=0) >= 2000, 60, 0.05,
               what="2 s of the scenario")
    session.put(KEYS.command("arm0", wire.Inject), wire.encode(wire.Inject(
        link="lbr_iiwa_link_4", force=[0.0, 80.0, 0.0], duration=0.2)))
    session.put(KEYS.command("arm0", wire.Inject), b'{"link": "no_such_link", "point": [0, 0, 0], '
                b'"force": [1, 0, 0], "duration": 0.1}')  # rejected by the sim, logged
    wait_until(lambda: not sim.alive(), 200, 0.2, what="the sim to play the scenario")
    assert sim.proc.returncode == 0, sim.log()[-3000:]
    assert "cmd/sim/inject REFUSED by unauthenticated" in sim.log()
    wait_until(collect, 30, 0.1, what="the index of the last sample")
    collect()
    assert det.stop() == 0, "detector did not exit cleanly on SIGTERM"

    # the samples the detector processed, which this test also received
    seqs = sorted(index)
    assert len(seqs) > 0.9 * STEPS, f"detector processed only {len(seqs)} of {STEPS} samples"
    missing = [k for k in seqs if k not in states]
    assert not missing, f"test missed {len(missing)} state samples the detector processed"
    used = [states[k] for k in seqs]
    ref = replay(RobotModel.preset("iiwa"), np.array([s.stamp for s in used]),
                 np.array([s.position for s in used]), np.array([s.velocity for s in used]),
                 np.array([s.effort for s in used]), DetectorConfig(**CONFIG))
    np.testing.assert_allclose([index[k].score for k in seqs], ref.score, rtol=1e-9,
                               atol=1e-12)
    np.testing.assert_allclose([index[k].sequential for k in seqs], ref.sequential, rtol=1e-9,
                               atol=1e-9)
    assert index[seqs[0]].threshold.sequential == ref.config.cusum_threshold
    seq_of = {s.stamp: s.seq for s in used}
    live = [(a.level, a.edge, a.seq, a.rule) for a in alerts]
    offline = [(e.level, e.edge, seq_of[e.stamp], e.rule) for e in ref.events]
    assert live == offline
    assert [a.stamp for a in alerts] == [e.stamp for e in ref.events]

    # and the collisions are the scenario's: each detected start lies in a true collision
    by_id: dict[int, list[int]] = {}  # truth is published with congestion DROP: group by id
    for tr in truth:
        if tr.collision is not None:
            w = by_id.setdefault(tr.collision.id, [tr.seq, tr.seq])
            w[0], w[1] = min(w[0], tr.seq), max(w[1], tr.seq)
    windows = sorted(by_id.values())
    injected = by_id.pop(3, None)  # ids 0-2: the scenario's; 3: the injected one
    assert injected is not None and 2000 < injected[0] < 5000, by_id
    assert {tr.collision.link for tr in truth if tr.collision and tr.collision.id == 3} == \
        {"lbr_iiwa_link_4"}
    windows = sorted(by_id.values())
    assert len(windows) == 3, windows
    starts = [a.seq for a in alerts if a.level == "collision" and a.edge == "start"]
    hits = [w for w in windows if any(w[0] <= s <= w[1] + 50 for s in starts)]
    assert len(hits) >= 2, (windows, starts)
    assert all(any(w[0] <= s <= w[1] + 50 for w in [*windows, injected]) for s in starts), \
        "a collision alert outside every true collision (false alarm)"
    wait_until(lambda: not listen.alive(), 20, 0.1, what="nullguard listen to print 6 alerts")
    printed = [line for line in listen.log().splitlines() if " ALERT " in line]
    assert printed[:6] == [f"arm0 ALERT {a.level} {a.edge} stamp={a.stamp:.3f} seq={a.seq} "
                           f"rule={a.rule} peak_score={a.peak_score:.2f}" for a in alerts[:6]]
    for sub in subs.values():
        sub.undeclare()
