"""The simulation loop shared by the offline runner and the live loop: one `Simulation.step()`
reads the state, commands the tracker's torque, applies F_e and the collisions, steps PyBullet
and returns the sample (sensor readings + ground truth).

Timing convention: sample k has stamp t_k = k·dt and the state (q_k, q̇_k) at t_k; `tau_cmd[k]`,
`tau_m[k]`, the forces and τ_ext of sample k are those applied over the step t_k → t_{k+1}
(the momentum observer integrates τ_m[k] with the state at k to predict the momentum at k+1).

The tracker is fed the true state (a noise-free inner loop, as a joint controller at a much
higher rate would be); the sensor error models change only what is reported (q, dq, tau_m).
"""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

import numpy as np

from detector.errors import ConfigError, ModelError
from detector.model import RobotModel
from detector.robots import RobotSpec

from .controller import JointTracker, TrackerGains
from .forces import Collision, WrenchProfile
from .robot import Mismatch, SimRobot, load_robot
from .scenario import Scenario
from .sensors import SensorModel
from .trajectory import QuinticTrajectory, cartesian_waypoints

NAN3 = np.full(3, np.nan)
NAN3.setflags(write=False)
TABLE_MAX_S = 120.0  # [s]
ZERO3 = np.zeros(3)
ZERO3.setflags(write=False)


class Sample(NamedTuple):
    """One simulated step. Sensor readings: q [rad], dq [rad/s], tau_m [Nm] (n,).

    Truth: tau_cmd (applied), tau_ext = tau_e + tau_c [Nm] (n,); F_e (6,) [N, Nm];
    F_c (3,) [N] of the `active` collision (its id in `Simulation.collisions`, -1 = none;
    if several overlap, the lowest id; tau_c sums all of them); contact_point (3,)
    world [m] (NaN when none); q_true, dq_true, q_des (n,); tau_friction (n,) mismatch.
    """

    seq: int
    t: float
    q: np.ndarray
    dq: np.ndarray
    tau_m: np.ndarray
    tau_cmd: np.ndarray
    tau_ext: np.ndarray
    tau_e: np.ndarray
    tau_c: np.ndarray
    F_e: np.ndarray
    F_c: np.ndarray
    active: int
    contact_point: np.ndarray
    q_true: np.ndarray
    dq_true: np.ndarray
    q_des: np.ndarray
    tau_friction: np.ndarray


def build_wrench(cfg, base_dir: str | None) -> WrenchProfile:
    if cfg.kind == "none":
        return WrenchProfile.zero()
    if cfg.kind == "constant":
        return WrenchProfile.constant(cfg.wrench)
    if cfg.kind == "sinusoid":
        return WrenchProfile.sinusoid(cfg.amplitude, cfg.period, cfg.phase, cfg.offset)
    if cfg.kind == "piecewise":
        return WrenchProfile.piecewise(cfg.times, cfg.values, cfg.interp)
    path = Path(cfg.file)
    if not path.is_absolute() and base_dir:
        path = Path(base_dir) / path
    return WrenchProfile.table(path, cfg.interp)


def build_trajectory(sc: Scenario, model: RobotModel) -> QuinticTrajectory:
    tr = sc.trajectory

    def joint_values(x: object, field: str) -> np.ndarray:
        a = np.asarray(x, dtype=float)
        if a.shape[-1] != model.n:
            more = a.shape[-1] < model.n
            raise ConfigError(f"scenario {sc.name}: trajectory.{field} have {a.shape[-1]} "
                              f"joints, robot {model.name} has {model.n} "
                              f"({list(model.joint_names)})" + (
                                  "; a joint the scenario does not move (a gripper's) can be "
                                  "locked: [robot] locked_joints" if more else ""))
        if tr.units == "deg":  # the angles: a prismatic joint's coordinate is in metres
            a = a * np.where(model.prismatic, 1.0, np.pi / 180.0)
        return a

    if tr.kind == "joint":
        W = joint_values(tr.waypoints, "waypoints")
    else:
        q_start = joint_values(tr.start, "start")
        P = np.asarray(tr.waypoints, dtype=float)
        if tr.relative:
            P = P + model.frame_pose(q_start)[:3, 3]
        W = cartesian_waypoints(model, q_start, P, tr.orientation)
    lo, hi = model.lower - 1e-9, model.upper + 1e-9
    bad = np.argwhere((lo > W) | (hi < W))
    if bad.size:
        k, j = bad[0]
        unit = "m" if model.prismatic[j] else "rad"
        raise ConfigError(f"scenario {sc.name}: trajectory.waypoints[{k}][{j}] = {W[k, j]:.3f} {unit} "
                          f"is outside the limits of {model.joint_names[j]} (a scenario of "
                          f"another robot? random:SEED makes one that fits {model.name})")
    if tr.times is not None:
        times = np.asarray(tr.times, float)
    else:
        assert tr.segment_s is not None  # guaranteed by TrajectoryConfig
        times = tr.segment_s * np.arange(W.shape[0])
    return QuinticTrajectory(times, W, tr.via)


def scenario_robot(scenario: Scenario) -> tuple[RobotSpec, RobotModel]:
    """The spec and the model of the robot `scenario` names (a URDF path relative to the
    scenario's file)."""
    rc = scenario.robot
    urdf = rc.urdf
    if urdf is not None and not Path(urdf).is_absolute() and scenario.base_dir:
        urdf = str(Path(scenario.base_dir) / urdf)  # relative to the scenario file
    return load_robot(urdf or rc.name, rc.ee_frame, rc.locked_joints)


class Simulation:
    """A scenario instantiated on a PyBullet arm; `step()` advances it by one dt."""

    def __init__(self, scenario: Scenario, seed: int = 0):
        self.scenario = scenario
        self.seed = int(seed)
        self.spec, self.model = scenario_robot(scenario)
        self.dt = scenario.dt
        mm = scenario.mismatch
        self.mismatch = Mismatch(mm.mass_scale, mm.inertia_scale, _tup(mm.friction_viscous),
                                 _tup(mm.friction_coulomb))
        self.robot = SimRobot(self.spec, self.model, self.dt, self.mismatch)
        if self.model.ee_frame not in self.robot.link_index:
            raise ModelError(f"end-effector frame {self.model.ee_frame!r} is not a PyBullet link "
                             f"of {self.spec.urdf_path().name} (a joint's name?); its links "
                             f"are {sorted(self.robot.link_index)}")
        self.scenario_trajectory = build_trajectory(scenario, self.model)
        self.trajectory = self.scenario_trajectory
        self.wrench = build_wrench(scenario.wrench, scenario.base_dir)
        self._scenario_collisions: list[Collision] = []
        for i, c in enumerate(scenario.collisions):
            self.check_link(c.link, f"collisions.{i}.link", in_scenario=True)
            self._scenario_collisions.append(Collision(c.link, c.point, c.force, c.start,
                                                       c.duration, c.shape))
        s = scenario.sensors
        rng_range = self.model.effort_limit if s.torque_range is None else s.torque_range
        if s.torque_range is None and not np.all(np.isfinite(rng_range) & (rng_range > 0)):
            unlimited = [j for j, e in zip(self.model.joint_names, rng_range, strict=True)
                         if not (np.isfinite(e) and e > 0)]
            raise ConfigError(f"scenario {scenario.name}: the URDF gives joint(s) {unlimited} "
                              "no effort limit, the torque sensors' range by default (their "
                              "error is a percentage of it): set sensors.torque_range [Nm], "
                              "one value or one per joint")
        if len(rng_range) != self.model.n:
            raise ConfigError(f"scenario {scenario.name}: sensors.torque_range needs "
                              f"{self.model.n} values, got {len(rng_range)}")
        self.sensors = SensorModel(np.asarray(rng_range, float), s.error_percent, s.error_dist,
                                   s.error_bandwidth_hz, self.dt,
                                   np.asarray(s.tau_bias, float),
                                   np.asarray(s.tau_noise_std, float), s.tau_quantum,
                                   s.encoder_quantum, s.velocity_noise_std)
        cc = scenario.controller
        q0 = self.trajectory.sample(0.0)[0]
        visc = np.broadcast_to(np.asarray(mm.friction_viscous, float), (self.model.n,))
        inertia = 1.0 / np.diag(np.linalg.inv(self.model.mass_matrix(q0)))
        bad = np.flatnonzero(visc * self.dt / inertia > 0.5)
        if bad.size:
            j = int(bad[0])
            raise ConfigError(
                f"scenario {scenario.name}: mismatch.friction_viscous = {visc[j]} on "
                f"{self.model.joint_names[j]} is too large for an explicit step of {self.dt} s "
                f"(inertia {inertia[j]:.2e} kg m²; keep it below {0.5 * inertia[j] / self.dt:.2f})")
        self.tracker = JointTracker(self.model, self.dt,
                                    TrackerGains(_tup(cc.omega), cc.integral))
        self.wrench_override: np.ndarray | None = None
        self._ee_id = self.model.frame_id(self.model.ee_frame)
        self._frame_ids: dict[str, int] = {}
        self._zeros = np.zeros(self.model.n)
        self._zeros.setflags(write=False)
        # Per-step lookup tables of the scenario's trajectory and wrench (the first
        # TABLE_MAX_S of each pass; beyond, both are evaluated directly).
        self._n_table = round(min(scenario.duration_s, TABLE_MAX_S) / self.dt) + 1
        self._tab_q, self._tab_dq, self._tab_ddq = self.scenario_trajectory.tabulate(
            self.dt, self._n_table)
        self._tab_F = np.array([self.wrench(i * self.dt) for i in range(self._n_table)])
        self._tab_F.setflags(write=False)
        self._tab_has_F: list[bool] = np.asarray(self._tab_F.any(axis=1)).tolist()
        self.reset()

    def check_link(self, link: str, field: str = "link", in_scenario: bool = False) -> None:
        """ConfigError (naming the scenario's `field`) unless `link_problem` finds none;
        `in_scenario`: a link the scenario file names (a file of another robot, likely)."""
        problem = self.link_problem(link)
        if problem:
            hint = (f" (a scenario of another robot? random:SEED makes one that fits "
                    f"{self.model.name})") if in_scenario and problem.startswith(
                        "unknown link") else ""
            raise ConfigError(f"scenario {self.scenario.name}: {field}: {problem}{hint}")

    def link_problem(self, link: str) -> str | None:
        """Why a collision cannot be applied to `link`, None if it can: a link of the robot
        that a joint moves (a force on the base, or on a link fixed to it, causes no joint
        torque: no detector could see it, and an evaluation would count it missed). Reads
        the model only: safe from any thread."""
        m = self.model
        if link not in self.robot.link_index or link not in m.link_names:
            return f"unknown link {link!r}; links are {list(m.link_names)}"
        if m.model.frames[m.frame_id(link)].parentJoint == 0:
            moving = [n for n in m.link_names if m.model.frames[m.frame_id(n)].parentJoint]
            return (f"link {link!r} does not move with any joint (the base, or fixed to it): "
                    f"a force there causes no joint torque; links that move: {moving}")
        return None

    def reset(self) -> None:
        """Back to t = 0 at the trajectory's start, at rest, with the noise re-seeded and the
        scenario's collisions scheduled again (ids 0, 1, ... in file order)."""
        self.k = 0
        self.rngs = tuple(np.random.default_rng(s)
                          for s in np.random.SeedSequence(self.seed).spawn(3))
        self.tracker.reset()
        self.sensors.reset()
        self.robot.reset(self.trajectory.sample(0.0)[0])
        self.collisions: dict[int, Collision] = {}
        self._next_id = 0
        self.restart_scenario()

    def restart_scenario(self) -> None:
        """Start the scenario's timeline (trajectory, wrench, collisions) again at the current
        time t, without moving the arm (the live loop first brings it back to the start)."""
        self.k0 = self.k
        self.t0 = self.k0 * self.dt
        self.trajectory = self.scenario_trajectory
        for cid in [i for i, c in self.collisions.items() if c.start + c.duration <= self.t]:
            del self.collisions[cid]
        for c in self._scenario_collisions:
            self.add_collision(Collision(c.link, c.point, c.force, c.start + self.t0,
                                         c.duration, c.shape))

    def add_collision(self, collision: Collision) -> int:
        """Schedule a collision (its `start` on this simulation's clock t); returns its id."""
        self.check_link(collision.link)
        cid = self._next_id
        self._next_id += 1
        self.collisions[cid] = collision
        return cid

    @property
    def t(self) -> float:
        """Simulation time [s] of the next sample: k · dt."""
        return self.k * self.dt

    @property
    def t_scenario(self) -> float:
        """Time on the scenario's timeline [s] (t minus the start of the current pass)."""
        return (self.k - self.k0) * self.dt

    def wrench_at(self, t_scenario: float) -> np.ndarray:
        return self.wrench_override.copy() if self.wrench_override is not None \
            else self.wrench(t_scenario)

    def step(self) -> Sample:
        """Advance one dt and return the sample of the step just taken."""
        model, robot = self.model, self.robot
        t = self.t
        i = self.k - self.k0
        tt = i * self.dt
        q, dq = robot.state()
        if i < self._n_table and self.trajectory is self.scenario_trajectory:
            q_d, dq_d, ddq_d = self._tab_q[i], self._tab_dq[i], self._tab_ddq[i]
        else:
            q_d, dq_d, ddq_d = self.trajectory.sample(tt)
        tau_cmd = self.tracker(q, dq, q_d, dq_d, ddq_d)
        # Forces ON the robot over the step t -> t + dt (re-applied every step).
        if self.wrench_override is None and i < self._n_table:
            F_e, has_F = self._tab_F[i], self._tab_has_F[i]
        else:
            F_e = self.wrench_at(tt)
            has_F = bool(F_e.any())
        tau_e = self._zeros
        if has_F:
            J_e = model.frame_jacobian_at(q, self._ee_id)
            # the EE frame origin from the model's kinematics (the same as PyBullet's link
            # frame to ~1e-8 m, see tests; saves a getLinkState per step)
            pos = model.data.oMf[self._ee_id].translation
            robot.apply_force(model.ee_frame, pos, F_e[:3])
            robot.apply_torque(model.ee_frame, F_e[3:])
            tau_e = J_e.T @ F_e
        tau_c = self._zeros
        F_c, point, active = ZERO3, NAN3, -1
        for cid, col in self.collisions.items():
            if not col.active(t):
                continue
            f = col.factor(t)
            force = f * np.asarray(col.force)
            p_link = np.asarray(col.point)
            pos, R = robot.link_pose(col.link)
            p_world = pos + R @ p_link
            if f > 0.0:
                robot.apply_force(col.link, p_world, force)
                tau_c = tau_c + self._point_jacobian(q, col.link, p_link).T @ force
            if active < 0:
                active, F_c, point = cid, force, p_world
        q_m, dq_m, tau_m = self.sensors.measure(self.rngs, q, dq, tau_cmd)
        if robot.has_friction:
            tau_v = robot.viscous_friction(dq)
            robot.step(tau_cmd - tau_v)
            tau_f = tau_v + robot.coulomb_friction()
        else:
            robot.step(tau_cmd)
            tau_f = self._zeros
        sample = Sample(self.k, t, q_m, dq_m, tau_m, tau_cmd, tau_e + tau_c, tau_e, tau_c, F_e,
                        F_c, active, point, q, dq, q_d, tau_f)
        self.k += 1
        return sample

    def _point_jacobian(self, q: np.ndarray, link: str, p_link: np.ndarray) -> np.ndarray:
        """`RobotModel.point_jacobian` without its input checks (hot path, inputs known)."""
        fid = self._frame_ids.get(link)
        if fid is None:
            fid = self._frame_ids[link] = self.model.frame_id(link)
        return self.model.point_jacobian_at(q, fid, p_link)

    def metadata(self) -> dict:
        m = self.model
        return {
            "robot": m.name, "urdf": str(self.spec.urdf_path()), "ee_frame": m.ee_frame,
            "joint_names": list(m.joint_names), "locked_joints": list(self.spec.locked_joints),
            "lower": m.lower.tolist(), "upper": m.upper.tolist(),
            "prismatic": m.prismatic.tolist(),
            "effort": m.effort_limit.tolist(), "torque_range": self.sensors.torque_range.tolist(),
            "scenario": self.scenario.model_dump(mode="json"), "seed": self.seed, "dt": self.dt,
            "collisions": [{"id": i, **c.to_dict()} for i, c in self.collisions.items()],
            "links_without_inertial": list(self.robot.links_without_inertial),
            "controller_omega": self.tracker.omega.tolist(),
        }

    def close(self) -> None:
        self.robot.close()


def _tup(x):
    return tuple(x) if isinstance(x, list | tuple) else x
