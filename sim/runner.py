"""Offline runs: `run_scenario(scenario, seed=...) -> Recording`, as fast as PyBullet goes."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from .engine import Simulation
from .recording import Recording
from .scenario import Scenario, load_scenario, robot_section


def prepared(scenario: Scenario | str | Path, robot: str | None = None,
             error_percent: float | None = None, ee_frame: str | None = None,
             locked_joints: tuple[str, ...] | None = None) -> Scenario:
    """`scenario` as `run_scenario` runs it, with its robot, locked joints and error level
    replaced by those given (see there)."""
    sc = scenario if isinstance(scenario, Scenario) else load_scenario(
        scenario, robot=robot, ee_frame=ee_frame, locked_joints=locked_joints or ())  # random:SEED
    if robot is not None:
        sc = sc.with_changes(robot=robot_section(robot, ee_frame, locked_joints or ()))
    elif locked_joints is not None or ee_frame is not None:  # the scenario's robot, changed
        rc = sc.robot
        sc = sc.with_changes(robot=robot_section(
            rc.urdf or rc.name, ee_frame or rc.ee_frame,
            rc.locked_joints if locked_joints is None else locked_joints))
    if error_percent is not None:
        sc = sc.with_changes(sensors=sc.sensors.model_copy(update={"error_percent":
                                                                     float(error_percent)}))
    return sc


def run_scenario(scenario: Scenario | str | Path, seed: int = 0, robot: str | None = None,
                 error_percent: float | None = None,
                 progress: Callable[[int, int], None] | None = None,
                 ee_frame: str | None = None,
                 locked_joints: tuple[str, ...] | None = None) -> Recording:
    """Simulate `scenario` (a Scenario, a shipped name, a file or `random:SEED`, made for
    `robot`) from t = 0 to its duration.

    robot: replace the scenario's robot by a preset name or a URDF path with its `ee_frame`
    (a preset's comes from the preset; collisions must name links of that robot).
    error_percent: override `sensors.error_percent`.
    locked_joints: the joints held at 0 (replacing the scenario's), e.g. a gripper's.
    progress(k, total) is called every 100 samples (for a progress bar).
    The same scenario and seed give the same recording, bit for bit.
    """
    sc = prepared(scenario, robot, error_percent, ee_frame, locked_joints)
    sim = Simulation(sc, seed=seed)
    try:
        total = round(sc.duration_s / sc.dt)
        samples = []
        for k in range(total):
            samples.append(sim.step())
            if progress is not None and (k % 100 == 99 or k == total - 1):
                progress(k + 1, total)
        return Recording.from_samples(samples, sim.metadata())
    finally:
        sim.close()
