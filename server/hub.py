"""The dashboard's Zenoh side: subscribe to every robot's telemetry, query `info`, publish commands.

Samples arrive in channel handlers; one ingest thread of ours drains them in batches, decodes
JSON and copies into the robot's `RobotFeed` under its lock. It never touches the asyncio
loop, and calls Zenoh only to change the full-rate subscriptions (below). Queries and
publications happen from the event loop or worker threads.

Every robot's `summary` (the detector's 40 Hz buckets: history, fleet view, and the live
traces and 3D arm of a robot not taken at full rate), `truth_summary` (the simulator's
40 Hz ground truth: collision windows to the millisecond, the newest F_e), alerts, status and
audit are taken. Its 1 kHz `state` and `index` are taken **at full rate** only while the dashboard knows
at most `full_rate_robots` robots (one wildcard subscription each; 0: never), for the robots
somebody views (`view` / `unview`: the page's live stream, the 3D scene) when
`full_rate_views` is on, and for the robots monitoring probes (`probe`: for a few seconds):
one subscription per such robot, declared within `SYNC_S` of the first view and undeclared
after the last. A fleet of 20 or 50 arms then costs the dashboard its summaries, not 20 or
50 × 1 kHz of index and state; one robot viewed on a small machine costs its summaries too.

The batched topics are taken a batch (one ingest turn) at a time: grouped by robot, one lock
and one ring write per robot and batch; index and summary samples are validated with
`wire.decode` (the schema in C, no Python pass per number), `state` payloads are only kept
(the newest per robot, parsed when read). Measured: `python -m bench.bench_scale
--parts fleet`.
"""

from __future__ import annotations

import logging
import re
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from detector import wire
from detector.errors import WireError
from detector.settings import FULL_RATE_ROBOTS
from detector.transport import Keys, Poller, alive, undeclare

from .buffers import DEFAULT_CAPACITY, RobotFeed

log = logging.getLogger(__name__)

#: topics taken for every robot
TOPICS = ("summary", "truth_summary", "alert", "status", "audit")
#: 1 kHz topics taken for the robots at full rate only
FULL_RATE_TOPICS = ("state", "index")
#: a robot id is one key-expression chunk: no '/', no wildcards, no '$'
ROBOT_ID = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")

#: topics taken a batch (one ingest turn) at a time, grouped by robot: `state` payloads are
#: kept raw and parsed (validated) only when read, the others are validated on arrival (the
#: message class and the RobotFeed method that takes them); every other message is validated
#: on arrival, one at a time
BATCHED: dict[str, tuple[type[Any], Callable[..., None]]] = {
    "index": (wire.Index, RobotFeed.on_indexes),
    "summary": (wire.Summary, RobotFeed.on_summaries),
    "truth_summary": (wire.TruthSummary, RobotFeed.on_truth_summaries)}
BATCHED_TOPICS = ("state", *BATCHED)
#: samples buffered per topic between Zenoh and the ingest thread (alerts are never dropped:
#: a full channel makes Zenoh wait), samples taken per topic per turn, nap when all are empty
CHANNEL_CAPACITY = 100_000
DRAIN_MAX = 2_000
POLL_S = 1e-3
#: how often the full-rate subscriptions are brought in line with the views [s]
SYNC_S = 0.1


#: how long a command waits for the answer to the liveliness query of its service [s]
TOKEN_QUERY_S = 2.0


class Unheard(RuntimeError):
    """A command whose service has no liveliness token on the bus (the robot's sim or
    detector is not running, or not reachable from here), or sent while the dashboard's
    session is closed (it is stopping): not sent."""


class ZenohHub:
    """Owns the subscriptions of one open Zenoh session (the caller owns the session)."""

    def __init__(self, session: zenoh.Session, prefix: str = "nullguard",
                 capacity: int = DEFAULT_CAPACITY, identity: str | None = None,
                 full_rate_robots: int = FULL_RATE_ROBOTS,
                 full_rate_views: bool = False) -> None:
        self.session = session
        self.identity = identity  # our certificate name (commands say `by/<identity>`)
        self.prefix = prefix.rstrip("/")
        self.keys = Keys(self.prefix)
        self.capacity = capacity
        self._robots: dict[str, RobotFeed] = {}
        self._robots_lock = threading.Lock()
        self._subscribers: list[Any] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._poller: Poller | None = None
        self._decode_errors = 0
        self.full_rate_robots = full_rate_robots
        self.full_rate_views = full_rate_views
        self._views: dict[str, int] = {}  # robot id → viewers (under _robots_lock)
        self._probes: dict[str, float] = {}  # robot id → monotonic end of a timed view
        self._full: dict[str, list[Any]] = {}  # "*" or a robot id → its full-rate subscribers
        self.on_new_robot: Callable[[str], None] | None = None
        self.on_alert: Callable[[str], None] | None = None
        #: called (ingest thread) after a robot's summaries were taken in
        self.on_summary: Callable[[str], None] | None = None

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self) -> None:
        # One ingest thread of ours drains every topic's channel in turn, then naps POLL_S
        # when all were empty: one wake-up handles many samples (many robots at 1 kHz), where
        # a Zenoh callback per sample would take the GIL from a Zenoh thread each time.
        self._poller = Poller(idle_s=POLL_S, drain_max=DRAIN_MAX, name="dashboard-ingest")
        for topic in TOPICS:
            self._subscribe(self.keys.robot("*", topic), topic, self._subscribers)
        self._sync()  # the wildcard full-rate subscriptions, before the first robot is seen
        self._poller.every(SYNC_S, self._sync)
        self._stop.clear()
        self._thread = self._poller.start(self._stop)
        log.info("subscribed to %s/robot/*/{%s}", self.prefix, ",".join(TOPICS))

    def _subscribe(self, key: str, topic: str, into: list[Any]) -> None:
        sub = self.session.declare_subscriber(key, zenoh.handlers.FifoChannel(CHANNEL_CAPACITY))
        into.append(sub)
        assert self._poller is not None
        if topic in BATCHED_TOPICS:
            self._poller.on(sub, self._make_batch_handler(topic), batch=True)
        else:
            self._poller.on(sub, self._make_handler(topic))

    # -- full rate: every robot while there are few, else the viewed ones ----------------------
    def view(self, robot_id: str) -> None:
        """Somebody looks at `robot_id` (its live traces, its 3D arm): take it at full rate
        if `full_rate_views`."""
        with self._robots_lock:
            self._views[robot_id] = self._views.get(robot_id, 0) + 1

    def unview(self, robot_id: str) -> None:
        with self._robots_lock:
            left = self._views.get(robot_id, 0) - 1
            if left > 0:
                self._views[robot_id] = left
            else:
                self._views.pop(robot_id, None)

    def probe(self, robot_id: str, seconds: float) -> None:
        """Take `robot_id` at full rate for `seconds` (monitoring: does its state still flow
        while its detector's summaries stopped?)."""
        with self._robots_lock:
            self._probes[robot_id] = time.monotonic() + seconds

    def full_rate(self) -> list[str]:
        """The robots taken at full rate now: ["*"] (every robot) or robot ids."""
        return sorted(self._full)

    def _wanted(self) -> set[str]:
        with self._robots_lock:
            if self.full_rate_robots > 0 and len(self._robots) <= self.full_rate_robots:
                return {"*"}
            now = time.monotonic()
            self._probes = {r: end for r, end in self._probes.items() if end > now}
            views = self._views if self.full_rate_views else ()
            return {r for r in (*views, *self._probes) if ROBOT_ID.match(r)}

    def _sync(self) -> None:
        """Declare / undeclare full-rate subscriptions to match `_wanted` (ingest thread, or
        before it starts: the poller's sources change only between its turns)."""
        assert self._poller is not None
        wanted = self._wanted()
        for key in set(self._full) - wanted:
            subs = self._full.pop(key)
            for sub in subs:
                self._poller.off(sub)
            undeclare(*subs)
            log.info("full rate off: %s", key)
        for key in sorted(wanted - set(self._full)):
            subs: list[Any] = []
            for topic in FULL_RATE_TOPICS:
                self._subscribe(self.keys.robot(key, topic), topic, subs)
            self._full[key] = subs
            log.info("full rate on: %s", "every robot" if key == "*" else key)

    @property
    def decode_errors(self) -> int:
        """Samples dropped: undecodable, or a handler's unexpected error."""
        return self._decode_errors + (self._poller.errors if self._poller else 0)

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None
        undeclare(*self._subscribers, *(s for subs in self._full.values() for s in subs))
        self._subscribers.clear()
        self._full.clear()

    # -- robots ------------------------------------------------------------------------------
    def robots(self) -> dict[str, RobotFeed]:
        with self._robots_lock:
            return dict(self._robots)

    def feed(self, robot_id: str) -> RobotFeed | None:
        with self._robots_lock:
            return self._robots.get(robot_id)

    def _feed_for(self, robot_id: str) -> RobotFeed:
        with self._robots_lock:
            feed = self._robots.get(robot_id)
            if feed is None:
                feed = self._robots[robot_id] = RobotFeed(robot_id, self.capacity)
                created = True
            else:
                created = False
        if created and self.on_new_robot is not None:
            self.on_new_robot(robot_id)  # must be cheap and must not call Zenoh
        return feed

    def _make_handler(self, topic: str) -> Callable[[zenoh.Sample], None]:
        base = len(self.prefix) + len("/robot/")  # robot ids start here (Keys.robot's layout)

        def handle(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            robot_id = key[base:].split("/", 1)[0]
            if not ROBOT_ID.match(robot_id):
                return
            try:
                msg = wire.decode_obj(topic, sample.payload.to_bytes())
                feed = self._feed_for(robot_id)
                getattr(feed, f"on_{topic}")(msg)
            except (WireError, ValueError, TypeError, KeyError) as exc:
                self._decode_errors += 1
                log.debug("dropping %s: %s", key, exc)
                return
            if topic == "alert" and self.on_alert is not None:
                self.on_alert(robot_id)  # must be thread-safe and must not call Zenoh

        return handle

    def _make_batch_handler(self, topic: str) -> Callable[[list[zenoh.Sample]], None]:
        base = len(self.prefix) + len("/robot/")
        batched = BATCHED.get(topic)

        def handle(samples: list[zenoh.Sample]) -> None:
            by_robot: dict[str, list[zenoh.Sample]] = {}
            for sample in samples:
                robot_id = str(sample.key_expr)[base:].split("/", 1)[0]
                by_robot.setdefault(robot_id, []).append(sample)
            received = time.time()
            for robot_id, mine in by_robot.items():
                if not ROBOT_ID.match(robot_id):
                    continue
                feed = self._feed_for(robot_id)
                if batched is None:  # state: only the newest is ever shown
                    feed.on_raw(topic, mine[-1].payload.to_bytes(), count=len(mine))
                else:
                    cls, ingest = batched
                    msgs: list[Any] = []
                    for s in mine:
                        try:
                            msgs.append(wire.decode(cls, s.payload.to_bytes()))
                        except WireError as exc:
                            self._decode_errors += 1
                            log.debug("dropping %s: %s", s.key_expr, exc)
                    ingest(feed, msgs, received)
                    if topic == "summary" and self.on_summary is not None:
                        self.on_summary(robot_id)  # must be thread-safe, no Zenoh call

        return handle

    # -- queries and commands (never from the ingest thread) --------------------------------
    def query_info(self, robot_id: str, timeout_s: float = 2.0,
                   detector: bool = False) -> dict[str, Any] | None:
        """Ask `<prefix>/robot/<id>/info` (or `info/detector`); blocking: use a worker thread."""
        key = self.keys.detector_info(robot_id) if detector else self.keys.info(robot_id)
        kind = "detector_info" if detector else "info"
        for reply in self.session.get(key, timeout=timeout_s):
            if reply.ok is None:
                continue
            try:
                return wire.decode_obj(kind, reply.ok.payload.to_bytes())
            except WireError as exc:
                log.warning("bad info reply on %s: %s", key, exc)
        return None

    def publish_command(self, robot_id: str, msg: wire.Part, client: str | None = None) -> str:
        """Publish one command message (a `detector.wire` command, e.g. `wire.Inject`) on
        `<prefix>/robot/<id>/cmd/<service>/<verb>[/by/<identity>]`, `client` (whom we act
        for: the REST client) as its attachment, for the audit; returns the key expression."""
        if type(msg) not in wire.COMMANDS.values():
            raise ValueError(f"{type(msg).__name__} is not a command")
        if not ROBOT_ID.match(robot_id):
            raise ValueError(f"bad robot id {robot_id!r}")
        key = self.keys.command(robot_id, msg, by=self.identity)
        # the service the command is for must be on the bus, or the command goes nowhere: its
        # liveliness token (a sim's, a detector's for this robot), which it declares after
        # its command subscriber. (Zenoh's matching status of the key would also count any
        # subscriber of robot/<id>/**, such as a recorder's.)
        service = type(msg).KIND.split("/")[1]  # type: ignore[attr-defined]
        token = self.keys.sim(robot_id) if service == "sim" else self.keys.monitor(robot_id)
        try:
            if not alive(self.session, token, TOKEN_QUERY_S):
                what = "simulator" if service == "sim" else "detector watching it"
                raise Unheard(f"robot {robot_id!r} has no {what} on the bus (no liveliness "
                              f"token {token}): not sent")
            self.session.put(key, wire.encode(msg), encoding=zenoh.Encoding.APPLICATION_JSON,
                             attachment=client.encode() if client else None)
        except zenoh.ZError as exc:
            if not self.session.is_closed():
                raise
            raise Unheard(f"the dashboard's Zenoh session is closed ({exc}; the dashboard is "
                          "stopping): not sent") from exc
        return key
