"""The fleet view's server side: every robot in one low-rate summary, `GET /api/fleet`.

The page (web/fleet.html, web/fleet.js) polls it about twice a second; it never receives a
robot's 1 kHz traces (only the single-robot page streams those, for the one robot open).
A row is read from what the hub already keeps per robot (its newest index, status, alerts,
info) plus the detectors' monitor tokens:

    <prefix>/robot/<id>/monitor/<detector_id>     liveliness, one per detector watching

`monitored_by` is the active detector, elected from the alive tokens by the same rule the
detectors use (`detector.lease.elect`; null: no token); `monitored` is the monitoring verdict
(server/monitoring.py: a token, and an index while the state flows).
"""

from __future__ import annotations

import contextlib
import re
import threading
import time
from typing import Any

import zenoh
from fastapi import APIRouter, Request

from detector.lease import elect
from detector.transport import Keys

from .buffers import RobotFeed
from .schemas import Fleet

fleet_router = APIRouter(prefix="/api", tags=["fleet"])
#: a robot's newest index older than this [s] (its summaries come at 40 Hz) shows no score,
#: contact or latency: the last values of a detector that died are not its robot's now
INDEX_STALE_S = 1.0


class MonitorTokens:
    """The alive monitor tokens, per robot, and when each robot's simulator's token
    (`Keys.sim`) went, from liveliness subscribers with history."""

    def __init__(self, session: zenoh.Session, prefix: str = "nullguard") -> None:
        self.session = session
        self.keys = Keys(prefix)
        self._by_robot: dict[str, set[str]] = {}
        self._sim_ended: dict[str, float] = {}  # robot id → monotonic time its sim's token went
        self._lock = threading.Lock()
        self._subs: list[Any] = []

    def start(self) -> MonitorTokens:
        # callbacks that only update a dict (no Zenoh call in them): token events are rare
        live = self.session.liveliness()
        self._subs = [live.declare_subscriber(self.keys.monitor("*", "*"), self._on_token,
                                              history=True),
                      live.declare_subscriber(self.keys.sim("*"), self._on_sim, history=True)]
        return self

    def _on_sim(self, sample: zenoh.Sample) -> None:
        robot_id = str(sample.key_expr).rpartition("/")[2]
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._sim_ended.pop(robot_id, None)
            else:
                self._sim_ended[robot_id] = time.monotonic()

    def sim_ended(self, robot_id: str) -> float | None:
        """When (monotonic [s]) the robot's simulator's token went; None while it lives, or
        if the robot never had one here."""
        with self._lock:
            return self._sim_ended.get(robot_id)

    def _on_token(self, sample: zenoh.Sample) -> None:
        try:
            robot_id, topic = self.keys.parse(sample.key_expr)
        except ValueError:
            return
        detector_id = topic.rpartition("/")[2]
        with self._lock:
            alive = self._by_robot.setdefault(robot_id, set())
            if sample.kind == zenoh.SampleKind.PUT:
                alive.add(detector_id)
            else:
                alive.discard(detector_id)

    def monitors(self) -> dict[str, list[str]]:
        """robot id → the detector ids watching it (sorted; the first is the active one)."""
        with self._lock:
            return {r: sorted(d) for r, d in self._by_robot.items()}

    def stop(self) -> None:
        subs, self._subs = self._subs, []
        for sub in subs:
            with contextlib.suppress(zenoh.ZError):  # session already closed
                sub.undeclare()


def fleet_row(robot_id: str, feed: RobotFeed | None, monitors: list[str], now: float,
              monitored: tuple[bool, str | None]) -> dict[str, Any]:
    """One robot's row of the fleet view (no trace data); `monitored`: the monitoring
    verdict (server/monitoring.py) and its reason."""
    row: dict[str, Any] = {"id": robot_id, "name": None, "monitored_by": elect(monitors),
                           "monitors": monitors, "monitored": monitored[0],
                           "monitor_reason": monitored[1], "contact": None, "collision": None,
                           "score": None, "threshold": None, "latency_s": None,
                           "latency_p99_s": None, "alerts": 0, "age_s": None,
                           "index_age_s": None}
    if feed is None:
        return row
    with feed.lock:
        last = feed.last_index or {}
        info = feed.info or {}
        status = feed.status or {}
        seen = max(feed.seen_at.get("index", 0.0), feed.seen_at.get("summary", 0.0))
        index_age = now - seen if seen else None
        if index_age is None or index_age > INDEX_STALE_S:
            last = {"threshold": last.get("threshold")}  # a dead detector's score is no score
        flags = last.get("flags") or {}
        row.update(
            name=info.get("robot") or (feed.detector_info or {}).get("robot"),
            contact=flags.get("contact"),
            collision=(feed.active_alert is not None) or bool(flags.get("collision")),
            score=last.get("score"), threshold=(last.get("threshold") or {}).get("score"),
            latency_s=(last.get("latency") or {}).get("e2e_s"),
            latency_p99_s=status.get("latency_p99_s"), alerts=feed.alert_count,
            age_s=round(now - feed.last_seen, 3) if feed.last_seen else None,
            index_age_s=None if index_age is None else round(index_age, 3))
    return row


def _natural(robot_id: str) -> list:
    """arm2 before arm10."""
    return [(0, int(t), "") if t.isdigit() else (1, 0, t)
            for t in re.split(r"(\d+)", robot_id) if t]


@fleet_router.get("/fleet", response_model=Fleet)
def fleet(request: Request) -> dict[str, Any]:
    """Every robot seen on Zenoh or watched by a detector: name, monitored-by (null: NOT
    MONITORED), contact / collision, newest score and latency. A few kB for 50 robots."""
    hub = request.app.state.hub
    tokens: MonitorTokens = request.app.state.monitor_tokens
    feeds = hub.robots()
    monitors = tokens.monitors()
    now = time.monotonic()
    ids = sorted(set(feeds) | {r for r, d in monitors.items() if d}, key=_natural)
    watch = request.app.state.monitor_watch
    rows = []
    for r in ids:
        mon = watch.state(r)
        rows.append(fleet_row(r, feeds.get(r), monitors.get(r, []), now,
                              (mon.monitored, mon.reason)))
    return {"stamp": time.time(), "full_rate": hub.full_rate(), "robots": rows}
