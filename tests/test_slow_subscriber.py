"""A peer that subscribes to the detector's index and never reads it (a hung tool, a stopped
dashboard) must not hold the detector up: every sample still gets its index sample, on time,
for the subscribers that read. Real `nullguard detect` process, real Zenoh on loopback
(explicit endpoints, no multicast). With Zenoh's BLOCK congestion control on the detector's
publishers, such a peer stalled the whole detector for 5 s at a time (Zenoh's
`wait_before_close`) and the test's healthy subscriber missed most of the run."""

from __future__ import annotations

import time

import numpy as np
import pytest
import test_pipeline_support as pipeline

from detector import RobotModel, wire
from detector.transport import Keys, alive, explicit_config

zenoh = pytest.importorskip("zenoh")

KEYS = Keys("nullguard")
T = 12_000  # 12 s at 1 kHz: the hung peer's socket buffers (a few MB) fill after ~5 s


def test_a_subscriber_that_never_reads_does_not_stall_the_detector(tmp_path, ports, session):
    args = pipeline.detector_args(ports["detector"], [pipeline.endpoint(ports["test"])],
                                  "--robot", "iiwa", "--status-period", "0.5")
    svc = pipeline.Service(args, tmp_path / "detect.log")
    hung = None
    try:
        pipeline.wait_until(lambda: alive(session, KEYS.service("detector"), 2.0), 60, 0.1,
                            what="the detector's liveliness token")
        # the hung peer: a channel of one sample that nobody drains, on every index sample
        hung = zenoh.open(explicit_config(connect=[pipeline.endpoint(ports["detector"])]))
        hung_sub = hung.declare_subscriber(KEYS.index("*"), zenoh.handlers.FifoChannel(1))
        index = session.declare_subscriber(KEYS.index("arm"), zenoh.handlers.FifoChannel(20_000))
        time.sleep(1.0)  # the hung peer's subscription reaches the detector
        pub = session.declare_publisher(KEYS.state("arm"))
        traj = pipeline.Trajectory(RobotModel.preset("iiwa"), T)
        t_start = time.perf_counter() + 0.05
        stamp0 = time.time() + 0.05
        for k in range(T):
            pipeline.pace(t_start, k)
            pub.put(traj.state(k, stamp0).to_json())
        got: list[wire.Index] = []

        def all_in() -> bool:
            got.extend(pipeline.drain(index, lambda s: wire.Index.from_json(
                s.payload.to_bytes())))
            return len(got) >= T

        pipeline.wait_until(all_in, 30, 0.1, what=f"{T} index samples (got {len(got)})")
        assert [m.seq for m in got] == list(range(T))
        # on time: the detector did not sit waiting for the hung peer (BLOCK: 5 s stalls)
        e2e = np.array([m.latency.e2e_s for m in got])
        print("state stamp -> index published [ms] p50 / p99 / max:",
              np.round(np.percentile(e2e, [50, 99, 100]) * 1e3, 1))
        stalls = [m.latency.e2e_s for m in got if m.latency.e2e_s > 1.0]
        assert not stalls, f"{len(stalls)} index samples more than 1 s late (max {max(stalls):.1f})"
        assert svc.alive()
        hung_sub.undeclare()
    finally:
        if hung is not None:
            hung.close()
        rc = svc.stop()
        print(svc.log()[-3000:])
    assert rc == 0
