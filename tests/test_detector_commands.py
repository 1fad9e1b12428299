"""Commands reach a detector whose robot has stopped sending samples (a paused simulator, a
robot stopped by its operator): the worker applied them at its next batch only, so a paused
arm's latch could not be released and new thresholds waited for the robot to move again.
A real detector service and real Zenoh on loopback."""

from __future__ import annotations

import time

import numpy as np
import pytest

from bridge.producer import RobotPublisher
from detector import RobotModel, wire
from detector.service import DetectorService
from detector.settings import DetectorSettings
from detector.transport import Keys, explicit_config
from server.testing import free_port

zenoh = pytest.importorskip("zenoh")


def test_commands_apply_while_the_robot_sends_no_samples():
    iiwa = RobotModel.preset("iiwa")
    port = free_port()
    prefix = f"cmdtest{port}"
    keys = Keys(prefix)
    service = DetectorService(DetectorSettings.load(
        prefix=prefix, zenoh_listen=f"tcp/127.0.0.1:{port}", zenoh_connect="")).start()
    session = zenoh.open(explicit_config(connect=[f"tcp/127.0.0.1:{port}"]))
    audits = session.declare_subscriber(keys.robot("arm", "audit"),
                                        zenoh.handlers.FifoChannel(64))
    robot = RobotPublisher(session, prefix, "arm", iiwa)
    try:
        q = np.zeros(7)
        t0 = time.time()
        for k in range(300):
            robot.publish(t0 + k * 1e-3, k, q, np.zeros(7), iiwa.gravity(q))
            time.sleep(1e-3)
        deadline = time.monotonic() + 30
        while (st := service.streams.get("arm")) is None or st.detector is None \
                or st.health.samples < 250:
            assert time.monotonic() < deadline, "the detector never took the samples"
            time.sleep(0.05)
        time.sleep(0.5)  # the robot has stopped: no sample comes any more
        session.put(keys.cmd("arm", "detector", "thresholds"),
                    wire.Thresholds(score=42.0).to_json())
        sample, deadline = None, time.monotonic() + 5
        while sample is None and time.monotonic() < deadline:
            sample = audits.try_recv()
            time.sleep(0.02)
        assert sample is not None, "no audit: the command waits for the next sample"
        audit = wire.decode(wire.Audit, sample.payload.to_bytes())
        assert audit.command == "detector/thresholds" and audit.error is None
        assert st.detector.config.score_threshold == 42.0
    finally:
        robot.close()
        audits.undeclare()
        session.close()
        service.stop()
