"""A detector whose worker gets stuck does not stay up looking ready: it prints its threads'
stacks, withdraws its liveliness token and stops. Real Zenoh session on loopback."""

from __future__ import annotations

import threading
import time

import zenoh
from test_pipeline_support import Trajectory

from detector import RobotModel
from detector.errors import NullguardError
from detector.service import DetectorService
from detector.settings import DetectorSettings
from detector.transport import Keys, alive, explicit_config


def test_a_stuck_worker_stops_the_detector_and_its_token_goes(capfd) -> None:
    session = zenoh.open(explicit_config())
    release = threading.Event()
    try:
        svc = DetectorService(DetectorSettings.load(prefix="wd", info_timeout=0.2, robot="iiwa"),
                              session=session)
        svc.stall_s = 1.0
        process = svc._process

        def blocking(st, msg, t_recv):  # what a call that never returns looks like
            release.wait(30)
            return process(st, msg, t_recv)

        svc._process = blocking
        stop, raised = threading.Event(), []

        def run() -> None:
            try:
                svc.run(stop)
            except NullguardError as exc:
                raised.append(exc)

        runner = threading.Thread(target=run, daemon=True)
        runner.start()
        keys = Keys("wd")
        deadline = time.monotonic() + 30
        while not alive(session, keys.service("detector"), 1.0):
            assert time.monotonic() < deadline, "no liveliness token"
        pub = session.declare_publisher(keys.state("arm"))
        traj = Trajectory(RobotModel.preset("iiwa"), 30_000)
        for k in range(30_000):  # 1 kHz until the detector gives up (its model comes meanwhile)
            pub.put(traj.state(k, time.time()).to_json())
            if not runner.is_alive():
                break
            time.sleep(1e-3)
        assert not runner.is_alive() and raised, "the stuck detector kept running"
        assert "stuck" in str(raised[0])
        assert not alive(session, keys.service("detector"), 1.0)  # seen as gone
        err = capfd.readouterr().err
        assert "in _work" in err and "in blocking" in err  # the stacks, with the stuck frame
        release.set()
    finally:
        release.set()
        session.close()
