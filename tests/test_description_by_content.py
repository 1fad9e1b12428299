"""The robot description travels by content: a robot whose URDF file is gone by the time
anyone asks (no path on the publisher's machine exists anywhere) is still modelled by a
`nullguard detect` process and by the dashboard, from `info` alone. Real processes and real
Zenoh on loopback, no mocks."""

from __future__ import annotations

import re
import shutil
import time

import httpx
import numpy as np
import pytest
from test_pipeline_support import Service, detector_args, endpoint, free_port, wait_until

from bridge.producer import RobotPublisher
from detector import RobotModel, wire
from detector.resolve import info_for
from detector.transport import Keys, alive, explicit_config
from server.testing import fresh_dashboard

zenoh = pytest.importorskip("zenoh")
KEYS = Keys("nullguard")


def test_detector_and_dashboard_build_a_robot_whose_urdf_path_is_gone(tmp_path):
    iiwa = RobotModel.preset("iiwa")
    folder = tmp_path / "publisher_only"
    folder.mkdir()
    urdf = folder / "cell7_arm.urdf"  # not a preset's file: no fallback to a local copy
    # its last joint continuous: no position limits, which `info` sends as null (an
    # infinite limit made every info reply fail: no model, the robot never monitored)
    text, count = re.subn(r'(<joint name="lbr_iiwa_joint_7" type=)"revolute"(.*?)'
                          r'lower="[^"]*" upper="[^"]*" ', r'\1"continuous"\2',
                          iiwa.urdf_path.read_text(), count=1, flags=re.S)
    assert count == 1
    urdf.write_text(text)
    model = RobotModel.from_urdf(urdf, iiwa.ee_frame)
    info = info_for(model, urdf, robot="cell7_arm")
    shutil.rmtree(folder)  # the publisher's path exists nowhere now
    assert info.preset is None and not urdf.exists()
    assert info.lower[6] is None and info.upper[6] is None and info.lower[5] == model.lower[5]
    assert wire.decode(wire.Info, wire.encode(info)) == info

    det_port, dash_port = free_port(), free_port()
    # (--robot is for robots that publish no info: this one's info wins, and the log says so)
    svc = Service(detector_args(det_port, [endpoint(dash_port)], "--info-timeout", "5",
                                "--robot", "iiwa"), tmp_path / "detect.log")
    _, dashboard, _ = fresh_dashboard(dash_port)
    session = robot = None
    try:
        with dashboard as dash:
            session = zenoh.open(explicit_config(connect=[endpoint(det_port),
                                                          endpoint(dash_port)]))
            robot = RobotPublisher(session, "nullguard", "cell7", model, info=info)
            wait_until(lambda: alive(session, KEYS.service("detector"), 1.0), 120, 0.1,
                       what="the detector")
            bounded = np.isfinite(model.lower)
            q = 0.5 * (np.where(bounded, model.lower, 1.0) + np.where(bounded, model.upper, 1.0))
            g = model.gravity(q)
            t0 = time.time()
            for k in range(400):
                robot.publish(t0 + k * 1e-3, k, q, np.zeros(model.n), g)
                time.sleep(1e-3)

            def detector_info():
                replies = session.get(KEYS.detector_info("cell7"), timeout=2.0)
                return next((wire.decode(wire.DetectorInfo, r.ok.payload.to_bytes())
                             for r in replies if r.ok is not None), None)

            got = wait_until(detector_info, 30, 0.2, what="the detector's model")
            assert (got.source, got.robot, got.joint_names) == ("info", "cell7_arm",
                                                                model.joint_names)
            detail = httpx.get(f"{dash.url}/api/robots/cell7", timeout=10).json()
            assert detail["info"]["urdf_sha256"] == info.urdf_sha256
            assert "lbr_iiwa_link_3" in detail["links"]
            # the dashboard's default takes no robot's 1 kHz index: /traces says why it is empty
            tr = httpx.get(f"{dash.url}/api/robots/cell7/traces", timeout=10).json()
            assert tr["rows"] == [] and tr["full_rate"] is False, tr
            assert "--full-rate-robots N" in tr["note"] and "/api/robots/cell7/history" in tr["note"]
            r = wait_until(lambda: (x := httpx.get(
                f"{dash.url}/api/robots/cell7/detectability", timeout=10)).status_code == 200
                and x, 10, 0.2, what="detectability from the dashboard's own model")
            assert len(r.json()["fractions"]) == len(r.json()["links"]) > 0
            assert "robot cell7 answers info with its own model (cell7_arm): --robot iiwa " \
                "is not used" in svc.log(), svc.log()[-3000:]
            # a robot whose info is the --robot given (`nullguard demo --robot panda` gives
            # both): nothing to say (every panda or URDF demo warned)
            same = RobotPublisher(session, "nullguard", "arm9", iiwa,
                                  info=info_for(iiwa, iiwa.urdf_path, robot="iiwa"))
            try:
                q9, t9 = 0.5 * (iiwa.lower + iiwa.upper), time.time()
                for k in range(300):
                    same.publish(t9 + k * 1e-3, k, q9, np.zeros(iiwa.n), iiwa.gravity(q9))
                    time.sleep(1e-3)
                wait_until(lambda: "robot arm9: detector ready (iiwa from info" in svc.log(),
                           30, 0.2, what="arm9's detector")
            finally:
                same.close()
            assert "robot arm9 answers info" not in svc.log(), svc.log()[-3000:]
    finally:
        if robot is not None:
            robot.close()
        if session is not None:
            session.close()
        rc = svc.stop()
        print(svc.log()[-3000:])
    assert rc == 0
