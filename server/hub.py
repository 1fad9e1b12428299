"""The dashboard's Zenoh side: subscribe to every robot's telemetry, query `info`, publish commands.

Samples arrive in channel handlers; one ingest thread of ours drains them in batches, decodes
JSON and copies into the robot's `RobotFeed` under its lock. It never calls Zenoh and never
touches the asyncio loop. Queries and publications happen from the event loop or worker
threads.

The 1 kHz topics (`state`, `truth`, `index`; every robot's, the fleet view needs them all)
are taken a batch at a time: grouped by robot, one lock and one ring write per robot and
batch; index samples are validated with `wire.decode` (the schema in C, no Python pass
per number), `state` payloads are only kept (the newest per robot, parsed when
read). Measured: `python -m bench.bench_scale --parts fleet`.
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
from detector.transport import Keys, Poller, undeclare

from .buffers import DEFAULT_CAPACITY, RobotFeed

log = logging.getLogger(__name__)

#: topics the dashboard listens to, per robot
TOPICS = ("state", "truth", "index", "alert", "status", "audit")
#: a robot id is one key-expression chunk: no '/', no wildcards, no '$'
ROBOT_ID = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")


#: 1 kHz topics taken a batch (one ingest turn) at a time, grouped by robot: `state` and
#: `truth` payloads are kept raw and parsed (validated) only when read, `index` samples are
#: validated on arrival; every other message is validated on arrival, one at a time
BATCHED_TOPICS = ("state", "truth", "index")
#: samples buffered per topic between Zenoh and the ingest thread (alerts are never dropped:
#: a full channel makes Zenoh wait), samples taken per topic per turn, nap when all are empty
CHANNEL_CAPACITY = 100_000
DRAIN_MAX = 2_000
POLL_S = 1e-3


class ZenohHub:
    """Owns the subscriptions of one open Zenoh session (the caller owns the session)."""

    def __init__(self, session: zenoh.Session, prefix: str = "nullguard",
                 capacity: int = DEFAULT_CAPACITY, identity: str | None = None) -> None:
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
        self.on_new_robot: Callable[[str], None] | None = None
        self.on_alert: Callable[[str], None] | None = None

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self) -> None:
        # One ingest thread of ours drains every topic's channel in turn, then naps POLL_S
        # when all were empty: one wake-up handles many samples (many robots at 1 kHz), where
        # a Zenoh callback per sample would take the GIL from a Zenoh thread each time.
        self._poller = Poller(idle_s=POLL_S, drain_max=DRAIN_MAX, name="dashboard-ingest")
        for topic in TOPICS:
            sub = self.session.declare_subscriber(self.keys.robot("*", topic),
                                                  zenoh.handlers.FifoChannel(CHANNEL_CAPACITY))
            self._subscribers.append(sub)
            if topic in BATCHED_TOPICS:
                self._poller.on(sub, self._make_batch_handler(topic), batch=True)
            else:
                self._poller.on(sub, self._make_handler(topic))
        self._stop.clear()
        self._thread = self._poller.start(self._stop)
        log.info("subscribed to %s/robot/*/{%s}", self.prefix, ",".join(TOPICS))

    @property
    def decode_errors(self) -> int:
        """Samples dropped: undecodable, or a handler's unexpected error."""
        return self._decode_errors + (self._poller.errors if self._poller else 0)

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None
        undeclare(*self._subscribers)
        self._subscribers.clear()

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
                if topic == "state":  # only the newest is ever shown
                    feed.on_raw(topic, mine[-1].payload.to_bytes(), count=len(mine))
                elif topic == "truth":
                    feed.on_raw(topic, *(s.payload.to_bytes() for s in mine))
                else:
                    msgs = []
                    for s in mine:
                        try:
                            msgs.append(wire.decode(wire.Index, s.payload.to_bytes()))
                        except WireError as exc:
                            self._decode_errors += 1
                            log.debug("dropping %s: %s", s.key_expr, exc)
                    feed.on_indexes(msgs, received)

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
        self.session.put(key, wire.encode(msg), encoding=zenoh.Encoding.APPLICATION_JSON,
                         attachment=client.encode() if client else None)
        return key
