"""Shared fixtures: robot models (built once per session) and seeded generators."""

from __future__ import annotations

import numpy as np
import pytest

from detector import RobotModel

ROBOTS = ("iiwa", "panda")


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
