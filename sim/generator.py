"""Randomized scenarios for evaluation campaigns: `random_scenario(seed, ...) -> Scenario`.

Everything is drawn from `numpy.random.default_rng(seed)`, so a seed gives the same scenario:

- waypoints: a start uniform within the joint limits shrunk by `margin`, then each next
  waypoint a uniform step of at most `max_step` [rad] per joint, clipped to the limits;
  one segment every `segment_s` [s], rest at each waypoint;
- wrench: per-axis sinusoids with amplitudes uniform in [0, max_force] N / [0, max_moment]
  Nm, periods uniform in [1.5, 6] s, random phases; forces only on an arm of 6 joints or
  fewer (its detector runs a force-only task, which moments would pass);
- collisions: `n_collisions` that do not overlap (at least `gap_s` apart), each on a random
  link that moves and is not carried by the end-effector's joint (a push on the hand or the
  fingers is an end-effector contact, invisible to the null-space index by construction), at
  a random point within `point_radius` [m] of the link frame origin, with a force of
  magnitude uniform in `force_range` [N] along a uniformly random direction, duration uniform
  in `duration_range` [s] and a random shape.

Feasibility (so that the arm can keep tracking, e.g. the Panda's wrist is rated 12 Nm): along
the planned trajectory the wrench amplitudes are scaled down until Σ_j |J_eᵀ|_ij A_j stays
within `wrench_effort_fraction` of each joint's effort limit, and each collision force until
|J_cᵀ F_c| stays within `collision_effort_fraction` of it at the collision's start and end.
"""

from __future__ import annotations

import numpy as np

from detector.errors import ConfigError
from detector.model import RobotModel

from .robot import load_robot
from .scenario import Scenario, parse_scenario, robot_section
from .trajectory import QuinticTrajectory


def check_ratings(model: RobotModel) -> None:
    """ConfigError unless every joint of `model` has an effort limit: a random scenario
    scales its wrench and collision forces to the joints' ratings."""
    none = [j for j, e in zip(model.joint_names, model.effort_limit, strict=True)
            if not (np.isfinite(e) and e > 0)]
    if none:
        raise ConfigError(
            f"random_scenario: {model.name} gives no effort limit for {none} (<limit "
            "effort=...> in its URDF); a random scenario scales its wrench and collision forces "
            "to the joints' ratings: add them to the URDF, or write a scenario file")


def random_scenario(seed: int, robot: str = "iiwa", duration_s: float = 12.0,
                    segment_s: float = 2.0, n_collisions: int = 3,
                    max_force: float = 50.0, max_moment: float = 10.0,
                    force_range: tuple[float, float] = (30.0, 80.0),
                    duration_range: tuple[float, float] = (0.1, 0.4), gap_s: float = 0.5,
                    point_radius: float = 0.05, max_step: float = 0.5, margin: float = 0.15,
                    error_percent: float = 0.0, torque_range: list[float] | None = None,
                    wrench_effort_fraction: float = 0.3, collision_effort_fraction: float = 0.4,
                    ee_frame: str | None = None, locked_joints: tuple[str, ...] = (),
                    ) -> Scenario:
    """A valid random scenario (see the module docstring); `seed` reproduces it. `robot`: a
    preset, or a URDF path with its `ee_frame` (and `locked_joints`)."""
    for name, value in (("duration_s", duration_s), ("segment_s", segment_s)):
        if not (np.isfinite(value) and value > 0):
            raise ConfigError(f"random_scenario: {name} must be a positive number of seconds, "
                              f"got {value!r}")
    rng = np.random.default_rng(seed)
    _spec, model = load_robot(robot, ee_frame, tuple(locked_joints))
    check_ratings(model)
    effort = np.asarray(model.effort_limit)
    lo = np.where(model.continuous, -np.pi, model.lower)  # a continuous joint: within ±π
    hi = np.where(model.continuous, np.pi, model.upper)
    span = hi - lo
    lo_m, hi_m = lo + margin * span, hi - margin * span
    K = max(int(duration_s // segment_s), 1)
    W = [rng.uniform(lo_m, hi_m)]
    for _ in range(K):
        W.append(np.clip(W[-1] + rng.uniform(-max_step, max_step, model.n), lo_m, hi_m))
    traj = QuinticTrajectory(segment_s * np.arange(len(W)), np.array(W))
    # a 6-joint arm is watched with a force-only task (no null space is left for a 6-D one),
    # whose null space end-effector moments reach: they would read as a contact all along
    amp = np.concatenate([rng.uniform(0, max_force, 3), rng.uniform(0, max_moment, 3)])
    if model.n <= 6:
        amp[3:] = 0.0
    worst = max(float(np.max(np.abs(model.frame_jacobian(traj.sample(t)[0]).T) @ amp / effort))
                for t in np.arange(0.0, duration_s, 0.1))
    if worst > wrench_effort_fraction:
        amp *= wrench_effort_fraction / worst
    wrench = {"kind": "sinusoid", "amplitude": amp.tolist(),
              "period": rng.uniform(1.5, 6.0, 6).tolist(),
              "phase": rng.uniform(0, 2 * np.pi, 6).tolist()}
    # Links that move with the arm and are not carried by the end-effector's joint.
    frames = model.model.frames
    ee_joint = frames[model.frame_id(model.ee_frame)].parentJoint
    links = [name for name in model.link_names
             if frames[model.frame_id(name)].parentJoint not in (0, ee_joint)]
    collisions = []
    t = 0.5 + rng.uniform(0, 1.0)
    for _ in range(n_collisions):
        dur = float(rng.uniform(*duration_range))
        if t + dur > duration_s - 0.2:
            break
        d = rng.standard_normal(3)
        d /= np.linalg.norm(d)
        p = rng.standard_normal(3)
        p *= point_radius * rng.uniform() ** (1 / 3) / np.linalg.norm(p)
        link = links[int(rng.integers(len(links)))]
        force = d * rng.uniform(*force_range)
        worst = max(float(np.max(np.abs(model.point_jacobian(traj.sample(tc)[0], link, p).T
                                        @ force) / effort)) for tc in (t, t + dur))
        if worst > collision_effort_fraction:
            force *= collision_effort_fraction / worst
        collisions.append({
            "link": link, "point": p.tolist(), "force": force.tolist(),
            "start": round(float(t), 3), "duration": round(dur, 3),
            "shape": ("rect", "ramp", "half_sine")[int(rng.integers(3))]})
        t += dur + gap_s + rng.uniform(0, (duration_s - t) / max(n_collisions, 1))
    data = {
        "name": f"random_{seed}", "description": f"random_scenario(seed={seed}, robot={robot!r})",
        "duration_s": duration_s, "robot": robot_section(robot, ee_frame, locked_joints),
        "trajectory": {"kind": "joint", "units": "rad", "segment_s": segment_s,
                       "waypoints": [w.tolist() for w in W]},
        "wrench": wrench, "collisions": collisions,
        "sensors": {"error_percent": error_percent, "torque_range": torque_range},
    }
    return parse_scenario(data, source=f"random_{seed}")
