"""Shared fixtures: robot models (built once per session) and seeded generators."""

from __future__ import annotations

import numpy as np
import pytest

from detector import RobotModel

ROBOTS = ("iiwa", "panda")


@pytest.fixture(autouse=True)
def _model_warnings_said_again():
    """Each test sees the model warnings that a process says once (detector.decision)."""
    from detector import decision

    decision._WARNED.clear()


@pytest.fixture(scope="session", params=ROBOTS)
def robot(request: pytest.FixtureRequest) -> RobotModel:
    """Each preset robot in turn (the iiwa and the Panda with its fingers locked)."""
    return RobotModel.preset(request.param)


@pytest.fixture(scope="session")
def iiwa() -> RobotModel:
    return RobotModel.preset("iiwa")


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


@pytest.fixture(scope="module")
def paper_window():
    """(t, q, dq, tau_m) of 5.0–7.3 s of the paper run, seed 0 (its first two collisions),
    t from 0: what a robot would stream (tests of the bridges)."""
    from sim import run_scenario

    rec = run_scenario("paper", seed=0)
    sl = slice(5000, 7300)
    return rec.t[sl] - rec.t[sl][0], rec.q[sl], rec.dq[sl], rec.tau_m[sl]


@pytest.fixture
def ports() -> dict[str, int]:
    """Free loopback ports of a pipeline test: the detector's, the simulator's, the test's."""
    from server.testing import free_port

    return {"detector": free_port(), "sim": free_port(), "test": free_port()}


@pytest.fixture
def session(ports):
    """The test's Zenoh session: it listens and the detector connects to it, so the link
    exists as soon as the detector's session is open (no waiting for a connect retry)."""
    import zenoh

    from detector.settings import endpoint
    from detector.transport import explicit_config

    s = zenoh.open(explicit_config(listen=[endpoint(ports["test"])],
                                   connect=[endpoint(ports["detector"])]))
    yield s
    s.close()


def iiwa_urdf_text() -> str:
    """The iiwa preset's URDF text with its mesh paths made absolute: a copy written
    anywhere loads in PyBullet with its meshes (tests that edit the robot)."""
    src = RobotModel.preset("iiwa").urdf_path
    return src.read_text().replace('filename="meshes/', f'filename="{src.parent}/meshes/')
