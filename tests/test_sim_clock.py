"""One clock policy for the live simulator, tested on real processes and real Zenoh.

`nullguard sim serve` and `nullguard detect` run as processes (peers on free loopback ports);
the test stops the simulator with SIGSTOP for 300 ms and continues it. Within 1 s the stamps
are back within 5 ms of the wall clock (measured at receipt, so Zenoh's delivery is
included), never ahead of it, the detector counted the jump as a gap and no longer reports `lagging`.
"""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import zenoh

from detector import wire
from detector.settings import endpoint
from detector.transport import explicit_config
from tests.test_pipeline_support import Service, detector_args, free_port, wait_until

STALL_S = 0.3


def test_stamps_return_to_the_wall_clock_after_a_stall(tmp_path):
    det_port, sim_port = free_port(), free_port()
    det = Service(detector_args(det_port, [endpoint(sim_port)], "--status-period", "0.25"),
                  tmp_path / "detect.log")
    sim = Service(["sim", "serve", "--scenario", "free_motion", "--zenoh-listen",
                   endpoint(sim_port), "--zenoh-connect", endpoint(det_port),
                   "--no-zenoh-multicast", "--wait-detector", "20"], tmp_path / "sim.log")
    session = zenoh.open(explicit_config(connect=[endpoint(det_port), endpoint(sim_port)]))
    try:
        raw: list[tuple[float, bytes]] = []  # (receipt, payload), stamped in the callback
        states = session.declare_subscriber(
            "nullguard/robot/arm0/state",
            lambda s: raw.append((time.time(), s.payload.to_bytes())))
        status = session.declare_subscriber("nullguard/robot/arm0/status",
                                            zenoh.handlers.FifoChannel(1000))

        def ready_status():
            while (s := status.try_recv()) is not None:
                st = wire.Status.from_json(s.payload.to_bytes())
                if st.ready and st.samples > 500:
                    return st
            return None

        wait_until(ready_status, 90, what="the detector's first ready status")
        wait_until(lambda: len(raw) > 200, 10, what="state samples")
        raw.clear()
        time.sleep(0.5)
        os.kill(sim.proc.pid, signal.SIGSTOP)
        time.sleep(STALL_S)
        os.kill(sim.proc.pid, signal.SIGCONT)
        t_cont = time.time()
        time.sleep(1.5)
        got = [(t, wire.State.from_json(p).stamp) for t, p in list(raw)]
        assert sim.alive() and det.alive(), sim.log()[-2000:] + det.log()[-2000:]
        recv, stamp = np.array(got).T
        delay = recv - stamp
        steps = np.diff(stamp)
        # the stream jumps over the stall (other gaps are the sim's own stalls on a loaded
        # machine, each one jump forward of the same kind)
        jump = np.flatnonzero((steps > 0.8 * STALL_S) & (np.abs(recv[1:] - t_cont) < 0.1))
        assert len(jump) == 1, steps[steps > 0.05]
        assert np.all(steps > 1e-3 - 1e-6)  # never back, never closer than dt (float ulp)
        after = recv > t_cont + 1.0
        assert after.sum() > 200, after.sum()
        # receipt − stamp = stamp's offset from the wall clock + Zenoh's delivery (≥ 0): its
        # low percentile is the offset, its median includes the delivery of a typical sample
        lo, p50 = np.percentile(delay[after], [5, 50])
        # stamps left behind would be STALL_S (300 ms) off; a starved machine delivers even
        # the quickest samples late (a CI run: 9.9 ms), hence a bound well between the two
        assert lo < 0.1 * STALL_S, (lo, p50)
        # and never ahead of it: a sample is stamped when its step began, and gets here
        # after that step's compute and Zenoh's delivery (stamps taken at the first publish
        # lay about 0.2 ms ahead, and 99 % of the samples came before their stamps)
        assert np.percentile(delay, 1) >= 0.0, np.percentile(delay, [0, 1, 50])
        if os.getloadavg()[0] < (os.cpu_count() or 1):
            assert p50 < 5e-3, (lo, p50)
        # the detector saw a gap and is not lagging once the stamps are back (stamps left
        # behind would keep it 300 ms behind for good; on a starved machine it may lag by
        # tens of ms a while: a CI run saw 56 ms, so one status within 5 s says it)
        seen: list[wire.Status] = []

        def caught_up() -> bool:
            while (s := status.try_recv()) is not None:
                seen.append(wire.Status.from_json(s.payload.to_bytes()))
            return bool(seen) and seen[-1].gaps >= 1 and not seen[-1].lagging

        try:
            wait_until(caught_up, 5, step=0.05, what="a status with a gap, not lagging")
        except TimeoutError:
            raise AssertionError(seen[-1:]) from None
    finally:
        states.undeclare()
        session.close()
        sim.stop()
        det.stop()
