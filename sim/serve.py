"""`nullguard sim serve`: the live simulator as a Zenoh service (thin adapter on `LiveSim`).

Publishes `state` for every 1 kHz step (from the LiveSim loop thread, which is not a Zenoh
callback) and the ground truth: `truth` for every step while somebody subscribes to it (Zenoh's
matching status of its publisher), and `truth_summary` per 25 ms bucket always
(detector.summary.TruthSummarizer: what the dashboard takes). It serves the `info` queryable
and maps its commands (`cmd/sim/*`) onto the simulator. The queryable, the command subscriber
and the matching listener use channel handlers read by our own thread (`transport.Poller`).

Stamps: `stamp = epoch + t`, with `epoch` the wall clock at the first step and `t` LiveSim's
stamp, which keeps to the wall clock by itself (sim.live: one clock policy): consecutive
stamps are exactly dt apart (the detector integrates over stamp differences), and after a
stall or a pause they jump forward by the time lost, which the detector sees as a gap
(observer re-initialized) rather than as a stream left behind for good. At a rate other
than 1 the stamps follow simulated time and the detector's latency figures do not apply.

Audit: every command received is logged with its sender and published as a `wire.Audit` on
<prefix>/robot/<id>/audit, with what it changed (`LiveSim.checkpoint` before and after).

`--require-monitor`: the arm is held still (`LiveSim.hold`) while no detector holds the
robot's monitor token <prefix>/robot/<id>/monitor/<detector_id> (liveliness: Zenoh drops the
token of a detector that dies), from the start until one appears; it goes on when one does.
"""

from __future__ import annotations

import argparse
import logging
import threading
import time
from typing import Any

import msgspec
import numpy as np

from detector import wire
from detector.errors import NullguardError, WireError
from detector.model import RobotModel
from detector.resolve import info_for
from detector.settings import SimSettings, add_command, from_args
from detector.summary import TruthSummarizer
from detector.transport import Keys, Poller, alive, audit_line, command_of, open_session, undeclare

log = logging.getLogger("nullguard.sim.serve")

CHECKPOINT_S = 10.0  # longest wait for the loop to apply a command (a scenario load)


#: the scenario without --scenario; for a --robot other than its own, random:0 (made for it)
DEFAULT_SCENARIO, OTHER_ROBOT_SCENARIO = "paper", "random:0"


def _scenario(settings: SimSettings):
    from .scenario import load_scenario, robot_section

    # random:SEED is made for the robot given, a preset or a URDF (its links, its limits)
    locked = tuple(settings.locked_joints)
    name = settings.scenario or DEFAULT_SCENARIO
    sc = load_scenario(name, robot=settings.robot or None, ee_frame=settings.ee_frame,
                       locked_joints=locked)
    if settings.robot:
        own = sc.robot
        sc = sc.with_changes(robot=robot_section(settings.robot, settings.ee_frame, locked))
        if (own.name, own.urdf) != (sc.robot.name, sc.robot.urdf):
            if settings.scenario is None and not _fits(sc):  # the paper's are the iiwa's
                log.info("no --scenario: playing %s, made for %s (%s is %s's)",
                         OTHER_ROBOT_SCENARIO, sc.robot.name, name, own.name)
                return _scenario(settings.model_copy(update={"scenario": OTHER_ROBOT_SCENARIO}))
            if sc.collisions:
                log.warning("scenario %s was written for robot %r; --robot %s replaces it "
                            "(its collisions must name links of %s)", sc.name, own.name,
                            settings.robot, sc.robot.name)
    return sc


def _fits(sc: Any) -> bool:
    """Whether the scenario's moves and pushes fit its robot: its trajectory within the
    joint limits, its collisions on links the robot has."""
    from .engine import build_trajectory, scenario_robot

    _spec, model = scenario_robot(sc)
    try:
        build_trajectory(sc, model)
    except NullguardError:
        return False
    return {c.link for c in sc.collisions} <= set(model.link_names)


def check_scenario(settings: SimSettings) -> RobotModel:
    """What `nullguard sim serve` with these settings would play, built as it builds it (the
    robot, the scenario, its trajectory within the joint limits, its links), and closed
    again: ConfigError / ModelError as the sim would give at its start. Returns the robot's
    model."""
    from .engine import Simulation

    sim = Simulation(_scenario(settings))
    sim.robot.close()
    return sim.model


#: what each of the simulator's commands (`wire.COMMANDS` under sim/) does to the LiveSim
SIM_COMMANDS: dict[type, Any] = {
    wire.Inject: lambda live, m: live.inject(m.link, m.point, m.force, m.duration, m.shape),
    wire.Wrench: lambda live, m: live.set_wrench(m.wrench),
    wire.ErrorLevel: lambda live, m: live.set_error(m.percent),
    wire.Scenario: lambda live, m: live.load(m.name, m.loop),
    wire.Pause: lambda live, m: live.pause(m.paused),
    wire.Reset: lambda live, m: live.reset(),
}


class SimServer:
    """A LiveSim publishing on `<prefix>/robot/<robot_id>/...`; `run(stop)` blocks."""

    def __init__(self, settings: SimSettings, seed: int = 0, error_percent: float | None = None,
                 realtime: bool = True):
        import zenoh

        from .live import LiveSim

        self._zenoh = zenoh
        self.settings = settings
        self.keys = Keys(settings.prefix)
        self.robot_id = settings.robot_id
        self.live = LiveSim(_scenario(settings), seed=seed, rate=settings.rate,
                            loop=settings.loop, on_sample=self._on_sample,
                            error_percent=error_percent, realtime=realtime)
        self.session = None
        self._epoch: float | None = None
        self._names: tuple[str, ...] = ()
        self.published = 0
        self._truth_summarizer = TruthSummarizer()
        self._truth_wanted = False
        self.truth_published = 0  # steps whose `truth` went out (a subscriber matched)
        self.monitors: set[str] = set()  # detector ids holding this robot's monitor token
        self._stepping = False  # the live loop runs (it applies commands between steps)

    # per step (LiveSim loop thread) ---------------------------------------------------------
    def _on_sample(self, s: Any) -> None:
        if self._epoch is None:  # the wall clock when the first step began, minus its t
            self._epoch = time.time() - (time.perf_counter() - self.live.step_began) - s.t
        stamp = self._epoch + s.t
        names = self.live.model.joint_names
        state = wire.State(stamp, s.seq, names, s.q.tolist(), s.dq.tolist(), s.tau_m.tolist())
        self._state_pub.put(wire.encode(state))
        collision = None
        if s.active >= 0:
            col = self.live.sim.collisions.get(s.active)
            point = s.contact_point if np.all(np.isfinite(s.contact_point)) else np.zeros(3)
            collision = wire.Collision(int(s.active), col.link if col else "?", point.tolist(),
                                       s.F_c.tolist())
        truth = wire.Truth(stamp, s.seq, s.tau_ext.tolist(), s.tau_e.tolist(),
                           s.tau_c.tolist(), s.F_e.tolist(), s.F_c.tolist(), collision)
        if self._truth_wanted:  # the 1 kHz truth only while somebody subscribes to it
            self._truth_pub.put(wire.encode(truth))
            self.truth_published += 1
        summary = self._truth_summarizer.add(truth)
        if summary is not None:
            self._truth_summary_pub.put(wire.encode(summary))
        self.published += 1

    def _on_truth_matching(self, status: Any) -> None:
        self._truth_wanted = bool(status.matching)

    # info queries and commands (our own thread) ----------------------------------------------
    def _info(self) -> wire.Info:
        d = self.live.info()
        info = info_for(self.live.model, d["urdf"], tuple(d["locked_joints"]), d["robot"])
        return msgspec.structs.replace(info, scenario=d["scenario"])

    def _answer_info(self, query: Any) -> None:
        try:
            query.reply(self.keys.info(self.robot_id), wire.encode(self._info()),
                        encoding=self._zenoh.Encoding.APPLICATION_JSON)
        finally:
            query.drop()

    def _log_stats(self) -> None:
        st = self.live.stats()
        log.info("sim: %d steps, late %d, overruns %d, lag resets %d, step p99 %.2f ms, "
                 "loops %d%s", st.steps, st.late, st.overruns, st.lag_resets,
                 st.step_p99_s * 1e3, st.loops,
                 "; HOLDING the arm: no detector watches it" if st.holding else "")

    def _on_command(self, sample: Any) -> None:
        cmd = command_of(self.keys, sample, self.settings.credentials is not None)
        if cmd is None:
            return
        before, error = self.live.checkpoint(), None
        try:
            msg = cmd.decode()
            SIM_COMMANDS[type(msg)](self.live, msg)
        except (WireError, NullguardError, KeyError) as exc:
            error = str(exc)
        after = self.live.checkpoint()
        # (before the loop runs, e.g. waiting for a detector: applied later, states unknown)
        state1 = after.wait(CHECKPOINT_S if self._stepping else 0.0)
        state0 = before.wait(0.0)
        if error is None and after.errors > before.errors:  # failed in the loop thread
            error = after.last_error
        audit = cmd.audit("sim", state0, state1, error)
        log.log(logging.WARNING if error else logging.INFO, "%s", audit_line(audit))
        self._audit_pub.put(wire.encode(audit))

    def _on_monitor(self, sample: Any) -> None:
        """A monitor token of this robot came or went: hold the arm while there is none."""
        detector_id = str(sample.key_expr).rpartition("/")[2]
        was = bool(self.monitors)
        if sample.kind == self._zenoh.SampleKind.PUT:
            self.monitors.add(detector_id)
        else:
            self.monitors.discard(detector_id)
        if was and not self.monitors:
            log.warning("robot %s: no detector watches it (%s gone): HOLDING the arm still",
                        self.robot_id, detector_id)
            self.live.hold(True)
        elif self.monitors and not was:
            log.warning("robot %s: watched by %s: the arm moves again", self.robot_id,
                        detector_id)
            self.live.hold(False)

    # lifecycle ------------------------------------------------------------------------------
    def run(self, stop: threading.Event, wait_detector: float = 0.0,
            max_steps: int | None = None, stats_every_s: float = 10.0,
            require_monitor: bool = False) -> None:
        zenoh = self._zenoh
        self.session = session = open_session(self.settings, "sim")
        rid = self.robot_id
        self._state_pub = session.declare_publisher(
            self.keys.state(rid), encoding=zenoh.Encoding.APPLICATION_JSON, express=True,
            # BLOCK: with DROP a loaded machine lost states at the tests' subscribers (express:
            # each sample its own batch, few in the queue); a hung subscriber can therefore
            # hold the sim up (docs/wire.md, "QoS")
            congestion_control=zenoh.CongestionControl.BLOCK)
        self._truth_pub = session.declare_publisher(
            self.keys.truth(rid), encoding=zenoh.Encoding.APPLICATION_JSON, express=True,
            congestion_control=zenoh.CongestionControl.DROP)
        # Zenoh's matching status: encode and send the 1 kHz truth only while a subscriber
        # (evaluation, a recorder, a test) wants it; the dashboard takes the 40 Hz summaries
        truth_matching = self._truth_pub.declare_matching_listener(
            zenoh.handlers.FifoChannel(64))
        self._truth_wanted = bool(self._truth_pub.matching_status.matching)
        self._truth_summary_pub = session.declare_publisher(
            self.keys.truth_summary(rid), encoding=zenoh.Encoding.APPLICATION_JSON,
            express=True, congestion_control=zenoh.CongestionControl.DROP)
        self._queryable = session.declare_queryable(self.keys.info(rid),
                                                    zenoh.handlers.FifoChannel(64))
        self._cmd_sub = session.declare_subscriber(self.keys.cmd(rid, "sim", "**"),
                                                   zenoh.handlers.FifoChannel(256))
        self._audit_pub = session.declare_publisher(
            self.keys.robot(rid, "audit"), encoding=zenoh.Encoding.APPLICATION_JSON)
        token = session.liveliness().declare_token(self.keys.sim(rid))
        poller = (Poller(name="sim-requests").on(self._queryable, self._answer_info)
                  .on(self._cmd_sub, self._on_command).on(truth_matching, self._on_truth_matching)
                  .every(stats_every_s, self._log_stats))
        monitor_sub = None
        if require_monitor:
            self.live.hold(True)  # from the first step until a detector watches
            log.warning("robot %s: --require-monitor: the arm is held still while no "
                        "detector holds %s", rid, self.keys.monitor(rid, "*"))
            monitor_sub = session.liveliness().declare_subscriber(
                self.keys.monitor(rid, "*"), zenoh.handlers.FifoChannel(256), history=True)
            poller.on(monitor_sub, self._on_monitor)
        requests = poller.start(stop)
        try:
            if wait_detector > 0:
                deadline = time.monotonic() + wait_detector
                while not stop.is_set() and time.monotonic() < deadline:
                    if alive(session, self.keys.service("detector"), 2.0):
                        break
                    time.sleep(0.1)
                else:
                    log.warning("no detector seen after %.0f s; starting anyway", wait_detector)
            sc = self.live.scenario
            log.info("sim: %s on %s (%d joints) as robot %r, rate %g, loop %s", sc.name,
                     self.live.model.name, self.live.model.n, rid, self.live.rate,
                     self.live.loop)
            if self.live.rate != 1:
                log.warning("rate %g: the stamps follow simulated time, not the wall clock: "
                            "a detector's latency and lagging figures do not apply",
                            self.live.rate)
            self._stepping = True
            self.live.run(max_steps=max_steps, stop=stop)
        finally:
            stop.set()
            requests.join(5)
            last = self._truth_summarizer.flush()
            if last is not None:
                self._truth_summary_pub.put(wire.encode(last))
            undeclare(token, monitor_sub, self._cmd_sub, self._queryable, self._state_pub,
                      truth_matching, self._truth_pub, self._truth_summary_pub,
                      self._audit_pub)
            session.close()
            self.live.close()
            st = self.live.stats()
            log.info("sim stopped: %d steps published (truth of %d: while subscribed), late "
                     "%d, overruns %d, lag resets %d", self.published, self.truth_published,
                     st.late, st.overruns, st.lag_resets)
        if self.live.error is not None:
            raise self.live.error


def _serve(args: argparse.Namespace) -> int:
    from detector.cli import stop_on_signals
    from detector.supervision import watch_parent

    watch_parent()  # stop as on SIGTERM when a supervisor (`nullguard demo`) ends
    settings = from_args(args)
    server = SimServer(settings, seed=args.seed, error_percent=args.error,
                       realtime=not args.no_realtime)
    with stop_on_signals() as stop:
        server.run(stop, wait_detector=args.wait_detector,
                   max_steps=args.max_steps or None, stats_every_s=args.stats_every,
                   require_monitor=args.require_monitor)
    return 0


def add_serve(sim_sub: argparse._SubParsersAction) -> None:
    """Add `sim serve` to the `sim` group (called by sim.cli)."""
    p = add_command(
        sim_sub, "serve", _serve, "run the simulator live at 1 kHz over Zenoh (state, truth, "
        "truth_summary, info, cmd)", "Play a scenario in real time, publish state every step "
        "(truth too while subscribed) and truth_summary every 25 ms on "
        "<prefix>/robot/<robot-id>/, serve info and obey cmd/* (see docs/wire.md).", SimSettings)
    p.add_argument("--seed", type=int, default=0, help="sensor-noise seed")
    p.add_argument("--error", type=float, default=None,
                   help="torque-sensor error level [%% of range] (default: the scenario's)")
    p.add_argument("--wait-detector", type=float, default=0.0, metavar="S",
                   help="wait up to S seconds for a running detector before starting")
    p.add_argument("--max-steps", type=int, default=0, help="stop after this many steps")
    p.add_argument("--no-realtime", action="store_true",
                   help="keep the step loop and the process's other threads at normal "
                   "priority (default: SCHED_FIFO 10 for the loop and 9 for the others when "
                   "the OS allows it, see sim.live)")
    p.add_argument("--stats-every", type=float, default=10.0, metavar="S",
                   help="log the step counters (steps, late, overruns) every S seconds")
    p.add_argument("--require-monitor", action="store_true",
                   help="hold the arm still while no detector holds the robot's monitor "
                   "token (a safety watchdog); it moves again when one does")
