"""The live loop: the simulation stepped at 1 kHz paced to real time (or `rate` × real time),
with commands applied between steps and a callback per sample.

    sim = LiveSim("paper", seed=0, on_sample=print_it)   # builds PyBullet, does not step
    sim.start()                                          # background thread; or sim.run()
    sim.inject("lbr_iiwa_link_3", [0, 0, 0.1], [0, 50, 0], duration=0.2)
    sim.set_wrench([0, 0, -20, 0, 0, 0]); sim.set_error(5.0); sim.pause(); sim.resume()
    sim.hold(); sim.hold(False)                          # a watchdog's stop, and on again
    before = sim.checkpoint(); sim.set_error(1.0); after = sim.checkpoint()
    before.wait(1.0), after.wait(1.0)                    # what the command changed
    print(sim.stats())
    sim.stop()

Threading: PyBullet is only touched by the thread that runs `run()`. Every command method is
thread-safe: it enqueues the command, which is applied before the next step (so within one
dt, or at once while paused). `on_sample(sample)` runs in the loop thread, must return fast
and must not call back into blocking work; it gets a `sim.engine.Sample` (sensor readings +
ground truth) whose `seq` and `t` are continuous across loops, resets and scenario changes.

Pacing: absolute deadlines t_next += dt / rate, `time.sleep` for the slack (never a
busy-wait: the detector's and Zenoh's threads share the cores). A step that ends after its
deadline is late, one whose compute alone takes longer than dt / rate an overrun; more
than `max_lag_s` behind, the loop drops the backlog and re-anchors (counted in
`LiveStats.lag_resets`). rate = 0 or inf: as fast as possible.

Priority (`realtime=True`, what `nullguard sim serve` asks for): the loop thread moves to
the real-time class (SCHED_FIFO, priority `RT_PRIORITY`) for the run when the OS allows it
(root, CAP_SYS_NICE or an RLIMIT_RTPRIO; otherwise it stays as it is, and says so in the
log). The sim is the robot: its 1 ms deadline must hold while a browser, the dashboard and
other work share the cores. Nice values cannot give that here: the kernel groups processes
by session (autogroup) and shares the CPU between groups, nice only orders the processes
inside one, and Chromium run as root raises its own display threads to nice -8. The thread
sleeps most of each period, so it takes a fraction of a core (`LiveStats.step_p50_s`). The
process's other threads (Zenoh's, a poller's) move to SCHED_FIFO one below it
(`realtime_helpers`): the loop waits on them (a put on a full queue, the GIL), and left at
normal priority they made 1.7-2 % of the steps late with a browser open, against 0.1-0.2 %
(`python -m bench.bench_browser --variants dpr`).

Clock (the one policy, for every paced run): the stamp `t` keeps to the schedule, i.e. to
the wall clock. Consecutive steps are exactly dt apart, and whenever the schedule skips wall
time — a stall longer than `max_lag_s` (an overloaded machine, SIGSTOP), a pause, a command
that took long — the stamps skip the same time (times `rate`): the stream shows a gap, which
a detector handles as one, and the stamps are back on the wall clock at once instead of
staying behind for good. A publisher can therefore stamp `wall clock at start + t`, with
the start taken when the first step began (`step_began`, perf_counter, set before each
`on_sample`): taken at the first publish instead, which comes the first step's compute time
later, every stamp would lie ahead of the wall clock, and a receiver would get samples
before their stamps.

Timeline: the stamp `t` starts at 0 and only grows. With `loop=True` (default) a finished
scenario is followed by a `return_s` [s] quintic return of the arm to its start pose (no F_e,
no collisions), then the scenario starts again; without loop, the arm holds its final pose
(commands still work). `reset()` and `load()` teleport the arm: the stream then pauses for
`RESET_GAP_S` (paced runs sleep it; the stamp jumps by it), longer than the detector's
`max_gap_s`, so a detector restarts its observer.

Hold (`hold()`, a safety watchdog's stop, e.g. while no detector watches the arm): the
reference becomes the pose the arm has when the command is applied, at zero velocity, with
no end-effector wrench, so the stiff tracker stops the arm within tens of milliseconds and
keeps it there; samples keep flowing (stamps on the wall clock). `hold(False)` moves the arm
back to the scenario's start in `return_s` (a quintic, as at the end of a loop) and plays the
scenario again from its beginning.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from detector.errors import ConfigError, InputError, NullguardError

from .engine import Sample, Simulation
from .forces import SHAPES, Collision
from .scenario import Scenario, load_scenario
from .trajectory import QuinticTrajectory

log = logging.getLogger(__name__)

RESET_GAP_S = 0.1  # [s] stamp jump after a teleport (detector max_gap_s default: 0.05 s)
LAG_LOG_PERIOD_S = 5.0  # [s] at most one "behind its schedule" warning per period
#: SCHED_FIFO priority of a real-time loop thread (1..99; low: kernel threads stay above)
RT_PRIORITY = 10


def realtime_thread(priority: int = RT_PRIORITY) -> str | None:
    """Move the calling thread to SCHED_FIFO at `priority`; returns the reason if the OS
    refuses (not permitted, not Linux), None if it worked."""
    if not hasattr(os, "sched_setscheduler"):
        return "no SCHED_FIFO on this OS"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError as exc:
        return exc.strerror or str(exc)
    return None


def normal_thread(tid: int = 0) -> None:
    """Back to the normal time-sharing class (after `realtime_thread`); `tid`: another thread
    of this process (its native id) instead of the calling one."""
    if hasattr(os, "sched_setscheduler"):
        with contextlib.suppress(OSError):
            os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))


def realtime_helpers(priority: int = RT_PRIORITY - 1) -> list[int]:
    """Move every other thread of this process to SCHED_FIFO at `priority` (below the loop's)
    and return their native ids; threads they start later inherit it. The loop waits on them:
    a put that finds the transport's queue full waits for Zenoh's tx thread, and a thread that
    holds the GIL keeps the loop from running; at normal priority a busy machine (a browser
    drawing) descheduled them for milliseconds while the loop waited: priority inversion."""
    if not hasattr(os, "sched_setscheduler"):
        return []
    me, moved = threading.get_native_id(), []
    for name in os.listdir("/proc/self/task"):
        tid = int(name)
        with contextlib.suppress(OSError):  # (the thread may have ended meanwhile)
            # a real-time thread already (another loop of this process) stays as it is
            if tid != me and os.sched_getscheduler(tid) not in (os.SCHED_FIFO, os.SCHED_RR):
                os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
                moved.append(tid)
    return moved


@dataclass(frozen=True)
class LiveStats:
    """Timing of the live loop. Times in [s]; percentiles over the last `window` steps.

    slack = deadline − end of step; `late` counts steps with slack < 0 (behind schedule, e.g.
    after an oversleep or a descheduling: the loop then catches up without sleeping);
    `overruns` counts steps whose own compute time (step + callback) exceeded the period,
    i.e. the loop cannot keep the rate; `lag_resets` counts re-anchorings after falling more
    than `max_lag_s` behind."""

    steps: int
    sim_time_s: float
    wall_time_s: float
    rate: float
    paused: bool
    overruns: int
    late: int
    lag_resets: int
    holding: bool
    slack_p50_s: float
    slack_p1_s: float
    step_p50_s: float
    step_p99_s: float
    scenario: str
    loops: int


class LiveSim:
    """A `Simulation` driven in real time; see the module docstring for the semantics.

    scenario: a Scenario, a shipped name or a file; seed: noise seed; rate: real-time factor
    (1 = real time); loop: restart the scenario when it ends; on_sample: callback per step;
    robot / error_percent: overrides as in `run_scenario`.
    """

    def __init__(self, scenario: Scenario | str | Path = "paper", seed: int = 0,
                 rate: float = 1.0, loop: bool = True,
                 on_sample: Callable[[Sample], Any] | None = None,
                 robot: str | None = None, error_percent: float | None = None,
                 return_s: float = 2.0, max_lag_s: float = 0.1, window: int = 2000,
                 realtime: bool = False):
        self.seed, self.on_sample = int(seed), on_sample
        self.realtime = realtime
        #: the scheduling the loop thread got: 'SCHED_FIFO <p>', 'normal (<why>)', or None
        self.scheduling: str | None = None
        self.return_s, self.max_lag_s = float(return_s), float(max_lag_s)
        self._robot_override, self._error_override = robot, error_percent
        self._commands: queue.SimpleQueue = queue.SimpleQueue()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self.error: BaseException | None = None
        self._slack: deque[float] = deque(maxlen=window)
        self._step_time: deque[float] = deque(maxlen=window)
        self._overruns = self._late = self._lag_resets = self._loops = 0
        self._lag_told = -math.inf  # perf_counter of the last "behind its schedule" warning
        self._seq = 0
        self._stamp_offset = 0.0
        self._last_stamp = -RESET_GAP_S
        self._skipped = 0.0  # stamp time skipped (pause, stall) since the last sample [s]
        self._wall0: float | None = None
        self.step_began = math.nan  # perf_counter when the step now in on_sample began
        self._paused = False
        self._holding = False
        self._returning = False
        self._user_wrench: np.ndarray | None = None
        self._reanchor = False
        self.last_command_error: str | None = None
        self.command_errors = 0  # commands that failed in the loop thread
        self.set_rate(rate)
        self.loop = bool(loop)
        self.sim = Simulation(self._scenario(scenario), seed=self.seed)

    # construction ---------------------------------------------------------------------------------
    def _scenario(self, scenario: Scenario | str | Path) -> Scenario:
        """`scenario` as this simulator runs it: the constructor's `robot` and `error_percent`
        override its own; `random:SEED` is made for the robot running (its URDF, frame and
        locked joints), as at the start."""
        if isinstance(scenario, str) and scenario.startswith("random:") \
                and self._robot_override is None and hasattr(self, "sim"):
            rb = self.sim.scenario.robot
            scenario = load_scenario(scenario, robot=rb.urdf or rb.name,
                                     ee_frame=rb.ee_frame if rb.urdf else None,
                                     locked_joints=tuple(rb.locked_joints))
        sc = scenario if isinstance(scenario, Scenario) else load_scenario(
            scenario, robot=self._robot_override)
        if self._robot_override is not None:
            sc = sc.with_changes(robot={"name": self._robot_override})
        if self._error_override is not None:
            sc = sc.with_changes(sensors=sc.sensors.model_copy(
                update={"error_percent": float(self._error_override)}))
        return sc

    # read-only views (safe from any thread) -------------------------------------------------------
    @property
    def model(self):
        """The detector's RobotModel of the simulated arm."""
        return self.sim.model

    @property
    def scenario(self) -> Scenario:
        return self.sim.scenario

    @property
    def paused(self) -> bool:
        return self._paused

    @property
    def holding(self) -> bool:
        return self._holding

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def info(self) -> dict:
        """Static description of the arm (the wire's `info` fields, without schema_version)."""
        m, spec = self.sim.model, self.sim.spec
        return {"robot": m.name, "joint_names": list(m.joint_names), "lower": m.lower.tolist(),
                "upper": m.upper.tolist(), "effort": m.effort_limit.tolist(),
                "urdf": str(spec.urdf_path()), "ee_frame": m.ee_frame,
                "locked_joints": list(spec.locked_joints),
                "torque_range": self.sim.sensors.torque_range.tolist(), "dt": self.sim.dt,
                "scenario": self.sim.scenario.name, "links": list(m.link_names)}

    def stats(self) -> LiveStats:
        with self._lock:
            slack = np.array(self._slack) if self._slack else np.zeros(1)
            step = np.array(self._step_time) if self._step_time else np.zeros(1)
            wall = 0.0 if self._wall0 is None else time.perf_counter() - self._wall0
            return LiveStats(self._seq, self._last_stamp if self._seq else 0.0, wall,
                             self.rate, self._paused, self._overruns, self._late,
                             self._lag_resets, self._holding,
                             float(np.percentile(slack, 50)), float(np.percentile(slack, 1)),
                             float(np.percentile(step, 50)), float(np.percentile(step, 99)),
                             self.sim.scenario.name, self._loops)

    # commands (thread-safe, applied between steps) --------------------------------------------
    def inject(self, link: str, point: Any = (0.0, 0.0, 0.0), force: Any = (0.0, 0.0, 50.0),
               duration: float = 0.2, shape: str = "rect") -> None:
        """A collision starting at the next step: `force` (3,) [N] world, ON the robot, at
        `point` (3,) [m] in `link`'s frame, for `duration` [s], shape rect | ramp | half_sine.
        Bad arguments raise ConfigError / InputError here, in the caller's thread."""
        p = _vec3(point, "point")
        f = _vec3(force, "force")
        if shape not in SHAPES:
            raise ConfigError(f"inject: shape must be one of {SHAPES}, got {shape!r}")
        if not (isinstance(duration, int | float) and 0 < duration <= 60):
            raise ConfigError(f"inject: duration must be in (0, 60] s, got {duration!r}")
        problem = self.sim.link_problem(link)
        if problem:
            raise ConfigError(f"inject: {problem}")
        self._commands.put(("inject", (link, p, f, float(duration), shape)))

    def set_wrench(self, wrench: Any | None) -> None:
        """Replace F_e by a constant wrench (6,) [N, Nm] (world, at the EE frame origin);
        None returns to the scenario's profile."""
        w = None
        if wrench is not None:
            w = np.asarray(wrench, dtype=float)
            if w.shape != (6,) or not np.all(np.isfinite(w)):
                raise InputError(f"wrench must be 6 finite numbers, got {wrench!r}")
        self._commands.put(("wrench", w))

    def set_error(self, percent: float) -> None:
        """Set the paper's sensor error level X [% of each torque sensor's range]."""
        if not (isinstance(percent, int | float) and 0 <= percent <= 100):
            raise ConfigError(f"error percent must be in [0, 100], got {percent!r}")
        self._commands.put(("error", float(percent)))

    def pause(self, paused: bool = True) -> None:
        """Stop (or, with False, resume) stepping; simulated time stands still meanwhile."""
        self._commands.put(("pause", bool(paused)))

    def resume(self) -> None:
        self.pause(False)

    def hold(self, on: bool = True) -> None:
        """Hold the arm still where it is (True) or go on (False): see the module docstring."""
        self._commands.put(("hold", bool(on)))

    def checkpoint(self) -> Checkpoint:
        """What the commands change (`Checkpoint.state`), taken by the loop thread after the
        commands queued before this call were applied; `wait(timeout)` returns it."""
        cp = Checkpoint()
        self._commands.put(("checkpoint", cp))
        return cp

    def reset(self) -> None:
        """Back to the scenario's start (teleport, noise re-seeded); the stamp jumps forward."""
        self._commands.put(("reset", None))

    def load(self, scenario: Scenario | str | Path, loop: bool = True) -> None:
        """Switch to another scenario of the same robot (validated here; the PyBullet world is
        rebuilt in the loop thread before the next step). A scenario of another robot is
        refused (ConfigError): the robot's description, its detector's model and every view
        of it were made for this one (start a new simulator for another robot)."""
        sc = self._scenario(scenario)
        robot, running = sc.robot, self.sim.scenario.robot
        if robot != running:
            raise ConfigError(f"scenario {sc.name!r} is for robot {robot.name!r}"
                              f"{'' if robot.name != running.name else ' (another URDF)'}; "
                              f"this simulator runs {running.name!r}: start another one for it")
        self._commands.put(("load", (sc, bool(loop))))

    def set_rate(self, rate: float) -> None:
        """Real-time factor: 1 = real time, 2 = twice as fast; 0 or inf = unpaced."""
        if not (isinstance(rate, int | float) and rate >= 0 and not math.isnan(rate)):
            raise ConfigError(f"rate must be >= 0, got {rate!r}")
        self.rate = float(rate)

    # running --------------------------------------------------------------------------------------
    def start(self) -> None:
        """Run the loop in a daemon thread (see `run`); `stop()` ends it."""
        if self.running:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run_guarded, name="nullguard-sim",
                                        daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 5.0) -> None:
        """Stop the loop (thread or `run`) and wait for the thread; PyBullet stays open."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout)
            self._thread = None

    def close(self) -> None:
        self.stop()
        self.sim.close()

    def __enter__(self) -> LiveSim:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _run_guarded(self) -> None:
        try:
            self.run()
        except BaseException as exc:  # stored for the owner of the thread, and logged
            self.error = exc
            log.exception("live simulation stopped")

    def run(self, max_steps: int | None = None, stop: threading.Event | None = None) -> int:
        """Step until `stop()` (or `stop` is set, or `max_steps` steps); returns the number of
        steps taken. Exceptions of `on_sample` propagate and end the loop."""
        stop_ev = stop or self._stop
        period = self._period()
        rt = self.realtime and period > 0  # (an as-fast-as-possible run would hog a core)
        helpers: list[int] = []
        if rt:
            why = realtime_thread()
            if why is None:
                helpers = realtime_helpers()
            self.scheduling = "normal (" + why + ")" if why else \
                f"SCHED_FIFO {RT_PRIORITY} (its process's other threads {RT_PRIORITY - 1})"
            log.log(logging.WARNING if why else logging.INFO,
                    "live simulation loop: %s", self.scheduling)
        try:
            return self._loop(stop_ev, max_steps, period)
        finally:
            if rt and self.scheduling and self.scheduling.startswith("SCHED_FIFO"):
                normal_thread()
                for tid in helpers:
                    normal_thread(tid)

    def _loop(self, stop_ev: threading.Event, max_steps: int | None, period: float) -> int:
        next_t = time.perf_counter()
        if self._wall0 is None:
            self._wall0 = next_t
        steps = 0
        while not (stop_ev.is_set() or self._stop.is_set()):
            if max_steps is not None and steps >= max_steps:
                break
            self._apply_commands()
            if self._reanchor:  # a teleport: the stream pauses for RESET_GAP_S
                self._reanchor = False
                gap_wall = RESET_GAP_S / self.rate if self._period() > 0 else 0.0
                time.sleep(gap_wall)
                next_t = self._resync(next_t, gap_wall)
            if self._paused:
                self._wait_command(0.05)
                next_t = self._resync(next_t)
                continue
            t_begin = self.step_began = time.perf_counter()
            sample = self._step()
            if self.on_sample is not None:
                self.on_sample(sample)
            steps += 1
            period = self._period()
            end = time.perf_counter()
            next_t += period
            slack = next_t - end
            with self._lock:
                self._step_time.append(end - t_begin)
                self._slack.append(slack)
                if period > 0:
                    self._late += slack < 0
                    self._overruns += (end - t_begin) > period
            if period == 0.0:
                next_t = end
            elif slack > 0:
                time.sleep(slack)
            elif slack < -self.max_lag_s:
                with self._lock:
                    self._lag_resets += 1
                if end >= self._lag_told + LAG_LOG_PERIOD_S:  # (a rate the machine cannot
                    # keep resyncs every max_lag_s: say it once in a while, with the count)
                    self._lag_told = end
                    log.warning("live simulation %.0f ms behind its schedule: stamps jump "
                                "forward to the wall clock (%d times so far%s)", -slack * 1e3,
                                self._lag_resets, f"; at rate {self.rate:g} this machine "
                                "cannot keep up" if self.rate != 1 else "")
                next_t = self._resync(next_t)
        return steps

    def _resync(self, next_t: float, accounted_s: float = 0.0) -> float:
        """Restart the schedule now (perf_counter [s]); the wall time it skips beyond
        `accounted_s` (already in the stamp) moves the stamps forward by the same simulated
        time, so that they stay on the wall clock. Returns the new deadline."""
        now = time.perf_counter()
        skipped = now - next_t - accounted_s
        if skipped > 0 and self._period() > 0:
            self._stamp_offset += skipped * self.rate
            self._skipped += skipped * self.rate
        return now

    def _period(self) -> float:
        r = self.rate
        return 0.0 if r == 0 or math.isinf(r) else self.sim.dt / r

    # loop thread internals ----------------------------------------------------------------------
    def _step(self) -> Sample:
        sim = self.sim
        if self._holding:
            pass
        elif not self._returning and sim.t_scenario >= sim.scenario.duration_s and self.loop:
            q_end = sim.trajectory.sample(sim.t_scenario)[0]
            q_start = sim.scenario_trajectory.sample(0.0)[0]
            t_now = sim.t_scenario
            sim.trajectory = QuinticTrajectory([t_now, t_now + self.return_s], [q_end, q_start])
            sim.wrench_override = np.zeros(6) if self._user_wrench is None else self._user_wrench
            self._returning = True
        elif self._returning and sim.t_scenario >= sim.trajectory.duration:
            sim.restart_scenario()
            sim.wrench_override = self._user_wrench
            self._returning = False
            self._loops += 1
        s = sim.step()
        self._seq += 1
        stamp = self._stamp_offset + s.t
        self._last_stamp, self._skipped = stamp, 0.0
        return s._replace(seq=self._seq - 1, t=stamp)

    def _teleported(self) -> None:
        # the wall time skipped since the last sample (a pause) stays in the stamps
        self._stamp_offset = self._last_stamp + self._skipped + RESET_GAP_S
        self._skipped = 0.0
        self._returning = False

    def _wait_command(self, timeout: float) -> None:
        try:
            cmd = self._commands.get(timeout=timeout)
        except queue.Empty:
            return
        self._apply(cmd)

    def _apply_commands(self) -> None:
        while True:
            try:
                cmd = self._commands.get_nowait()
            except queue.Empty:
                return
            self._apply(cmd)

    def _apply(self, cmd: tuple[str, Any]) -> None:
        """Apply one command; a command that fails (e.g. a scenario whose robot cannot be
        loaded) is logged and recorded in `last_command_error`, and the loop goes on."""
        try:
            self._apply_one(cmd)
        except NullguardError as exc:
            self.command_errors += 1
            self.last_command_error = f"{cmd[0]}: {exc}"
            log.error("live simulation: command %s failed: %s", cmd[0], exc)

    def _apply_one(self, cmd: tuple[str, Any]) -> None:
        verb, arg = cmd
        sim = self.sim
        if verb == "inject":
            link, p, f, duration, shape = arg
            sim.add_collision(Collision(link, tuple(p), tuple(f), sim.t, duration, shape))
        elif verb == "wrench":
            self._user_wrench = arg
            if not self._returning:
                sim.wrench_override = arg
        elif verb == "error":
            sim.sensors.error_percent = arg
        elif verb == "pause":
            self._paused = arg
        elif verb == "checkpoint":
            arg.set(self._state(), self.command_errors, self.last_command_error)
        elif verb == "hold":
            if arg and not self._holding:
                self._hold()
            elif self._holding and not arg:
                self._go_on()
            self._holding = arg
        elif verb == "reset":
            sim.reset()
            self._teleported()
            self._reanchor = True
            sim.wrench_override = self._user_wrench
            if self._holding:
                self._hold()
        elif verb == "load":
            sc, loop = arg
            old = self.sim
            self.sim = Simulation(sc, seed=self.seed)
            old.close()
            self.loop = loop
            self._user_wrench = None
            self._teleported()
            self._loops = 0
            self._reanchor = True  # building PyBullet took time: do not catch up on it
            if self._holding:
                self._hold()

    def _hold(self) -> None:
        """Reference: the arm's pose now, at rest; no end-effector wrench."""
        sim = self.sim
        sim.trajectory = QuinticTrajectory([0.0], [sim.robot.state()[0]])
        sim.wrench_override = np.zeros(6)
        self._returning = False

    def _go_on(self) -> None:
        """From the held pose back to the scenario's start, then the scenario again."""
        sim = self.sim
        t_now = sim.t_scenario
        sim.trajectory = QuinticTrajectory([t_now, t_now + self.return_s],
                                           [sim.robot.state()[0],
                                            sim.scenario_trajectory.sample(0.0)[0]])
        sim.wrench_override = np.zeros(6) if self._user_wrench is None else self._user_wrench
        self._returning = True

    def _state(self) -> dict[str, Any]:
        """What the commands change (loop thread)."""
        sim = self.sim
        t = sim.t
        w = self._user_wrench
        return {"scenario": sim.scenario.name, "loop": self.loop, "paused": self._paused,
                "holding": self._holding, "error_percent": float(sim.sensors.error_percent),
                "wrench": None if w is None else w.tolist(),
                "collisions": sorted(i for i, c in sim.collisions.items()
                                     if c.start + c.duration > t)}


class Checkpoint:
    """The state the live loop's commands change, as of one point in its command queue."""

    def __init__(self) -> None:
        self._done = threading.Event()
        self.state: dict[str, Any] | None = None
        self.errors = 0  # LiveSim.command_errors then
        self.last_error: str | None = None

    def set(self, state: dict[str, Any], errors: int, last_error: str | None) -> None:
        self.state, self.errors, self.last_error = state, errors, last_error
        self._done.set()

    def wait(self, timeout: float) -> dict[str, Any] | None:
        """The state, or None if the loop did not get there within `timeout` [s]."""
        return self.state if self._done.wait(timeout) else None


def _vec3(x: Any, name: str) -> np.ndarray:
    a = np.asarray(x, dtype=float)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise InputError(f"inject: {name} must be 3 finite numbers, got {x!r}")
    return a
