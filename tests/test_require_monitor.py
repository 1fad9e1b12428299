"""`nullguard sim serve --require-monitor`: the arm stands still while no detector watches it.

Real `sim serve` and `detect` processes on loopback. The arm is held from the start (no
detector yet) until the detector's monitor token appears, then moves; `kill -9` of the detector makes the
simulator hold it again (its joint velocities fall to ~0 within the bound below); a new
detector makes it move again. The velocities are the simulator's own `state` samples.
"""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import zenoh

from detector import wire
from detector.settings import endpoint
from detector.transport import Keys, explicit_config
from tests.test_monitoring import _limit_s
from tests.test_pipeline_support import Service, detector_args, free_port, wait_until

RID = "arm0"
STILL = 5e-3  # [rad/s] every joint's |q̇| below this: still (the scenario moves at ~0.3)
MOVING = 0.05  # [rad/s] some joint faster than this: moving
STILL_FOR = 300  # samples (0.3 s) in a row, still


def test_the_arm_is_held_while_no_detector_watches_it(tmp_path):
    zs, zd = free_port(), free_port()
    keys = Keys()
    sim = Service(["sim", "serve", "--scenario", "free_motion", "--require-monitor",
                   "--zenoh-listen", endpoint(zs), "--zenoh-connect", "",
                   "--no-zenoh-multicast"], tmp_path / "sim.log")
    session = zenoh.open(explicit_config(connect=[endpoint(zs)]))
    # (receipt time, max |q̇|) of every state sample, from a Zenoh thread: append only
    speeds: list[tuple[float, float]] = []
    sub = session.declare_subscriber(keys.state(RID), lambda s: speeds.append((
        time.monotonic(), float(np.max(np.abs(wire.State.from_json(
            s.payload.to_bytes()).velocity))))))
    tokens = session.liveliness().declare_subscriber(keys.monitor(RID, "*"),
                                                     zenoh.handlers.FifoChannel(64),
                                                     history=True)
    det = det2 = None

    def token(put: bool, timeout: float) -> float:
        """Monotonic time a monitor token comes (put) / goes."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            s = tokens.try_recv()
            if s is not None and (s.kind == zenoh.SampleKind.PUT) == put:
                return time.monotonic()
            time.sleep(0.005)
        raise TimeoutError(f"no monitor token {'put' if put else 'delete'} in {timeout} s")

    def still_from(t0: float) -> float | None:
        """Receipt time of the first sample after t0 that begins STILL_FOR still ones."""
        run = 0
        for t, v in [x for x in speeds if x[0] >= t0]:
            run = run + 1 if v < STILL else 0
            if run == 1:
                start = t
            if run >= STILL_FOR:
                return start
        return None

    try:
        wait_until(lambda: len(speeds) > 500, 120, what="state samples from the sim")
        # held from the first step: never at the scenario's speed, and still once the
        # hold's PD has settled (a late step on a loaded machine gives a small transient)
        assert max(v for _, v in speeds) < MOVING, "the arm moved while no detector watched"
        assert float(np.median([v for _, v in speeds])) < STILL, "the held arm is not still"
        det = Service(detector_args(zd, [endpoint(zs)]), tmp_path / "detect.log")
        t_watch = token(True, 120)
        wait_until(lambda: any(v > MOVING for t, v in speeds if t > t_watch), 10,
                   what="motion once the detector watches")
        assert "the arm moves again" in sim.log()

        time.sleep(1.0)  # well into the scenario's motion
        t_kill = time.monotonic()
        os.kill(det.proc.pid, signal.SIGKILL)
        wait_until(lambda: still_from(t_kill), 10 + _limit_s(), what="the arm held still")
        t_still = still_from(t_kill)
        assert t_still is not None
        print(f"kill -9 → still (max |q̇| < {STILL} rad/s for {STILL_FOR} samples): "
              f"{(t_still - t_kill) * 1e3:.0f} ms, load {os.getloadavg()[0]:.1f}")
        assert t_still - t_kill < _limit_s()
        assert "HOLDING the arm still" in sim.log()

        det2 = Service(detector_args(free_port(), [endpoint(zs)]), tmp_path / "detect2.log")
        t_back = token(True, 120)
        t_moving = wait_until(lambda: next((t for t, v in speeds if t > t_back and v > MOVING),
                                           None), 10, what="motion again")
        print(f"new detector's token → moving (max |q̇| > {MOVING} rad/s): "
              f"{(t_moving - t_back) * 1e3:.0f} ms")
        assert t_moving - t_back < 2 * _limit_s()  # the return move starts from rest
        assert sim.alive()
    finally:
        sub.undeclare()
        tokens.undeclare()
        session.close()
        for p in (det2, det, sim):
            if p is not None:
                p.stop()
