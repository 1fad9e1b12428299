""""Not monitored" is a state: per robot, whether a detector is watching it right now.

A robot is monitored when some detector holds its liveliness token

    <prefix>/robot/<id>/monitor/<detector_id>

(Zenoh drops the token within about a lease when the detector dies, `kill -9` included) and,
while the robot's `state` flows, its `index` (or `summary`) flows too (a detector that hangs,
or lost its subscription, keeps its token but computes nothing). For a robot whose state the
hub does not take (a large fleet, nobody viewing it), stale summaries make it take the state
for a few seconds (`PROBE_S`) to tell a stopped robot from a hung detector. `monitor_state` is that rule, pure;
`MonitorWatch` applies it every `period_s` on the dashboard's own thread, keeps each robot's
state for `GET /api/robots/<id>/status` and the page (`monitored: false` → a red NOT
MONITORED banner) and publishes a `monitor_lost` / `monitor_restored` event
(`<prefix>/robot/<id>/event`, detector.wire.Event) on every change, also logged.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from typing import Any

from detector import wire
from detector.transport import Keys, Poller

log = logging.getLogger("nullguard.monitoring")

#: an index older than this while state is newer than this: the detector computes nothing
STALE_S = 0.5
#: a robot the hub does not take at full rate (server/hub.py) has no state here: when its
#: detector's summaries stop while its token lives, its state is taken for PROBE_S to see
#: whether it still flows (again every REPROBE_S while the summaries stay away)
PROBE_S = 3.0
REPROBE_S = 10.0
#: summaries come every 25 ms: after this long without one the probe starts, so that the
#: state flows here by the time the index is STALE_S old
PROBE_AFTER_S = 0.15
#: a robot never seen with an index is probed only once it is known for this long [s], and
#: one first seen without a token is not judged before (its detector is resolving its model)
STARTUP_S = 2.0
#: a robot's samples that arrive this long [s] after its simulator's token went still come
#: from it (the detector's last summaries); later ones come from another source
SIM_END_GRACE_S = 0.3


@dataclass(frozen=True)
class MonitorState:
    monitored: bool
    reason: str | None
    monitors: tuple[str, ...]
    since: float  # wall clock [s] of the last change


def monitor_state(monitors: tuple[str, ...] | list[str], state_age_s: float | None,
                  index_age_s: float | None, stale_s: float = STALE_S
                  ) -> tuple[bool, str | None]:
    """(monitored, reason if not). Ages [s] of the newest state / index sample, None: never."""
    if not monitors:
        return False, "no detector holds this robot's monitor token"
    state_flows = state_age_s is not None and state_age_s < stale_s
    if state_flows and (index_age_s is None or index_age_s > stale_s):
        return False, (f"state flows but no index for {index_age_s:.1f} s"
                       if index_age_s is not None else "state flows but no index yet")
    return True, None


class MonitorWatch:
    """Applies `monitor_state` to every robot the hub or the tokens know, every `period_s`."""

    def __init__(self, hub: Any, tokens: Any, session: Any, prefix: str = "nullguard",
                 period_s: float = 0.1) -> None:
        self.hub, self.tokens, self.session = hub, tokens, session
        self.keys = Keys(prefix)
        self.period_s = period_s
        self.states: dict[str, MonitorState] = {}
        self._probed: dict[str, float] = {}  # robot id → monotonic time of its last probe
        self._known: dict[str, float] = {}  # robot id → when it was first judged
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> MonitorWatch:
        self._thread = Poller(name="monitor-watch").every(self.period_s, self.check).start(
            self._stop)
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def state(self, robot_id: str) -> MonitorState:
        st = self.states.get(robot_id)
        if st is None:  # not checked yet: judge now
            monitors = tuple(self.tokens.monitors().get(robot_id, ()))
            ok, why = monitor_state(monitors, *self._ages(robot_id))
            st = MonitorState(ok, why, monitors, time.time())
        return st

    def _ages(self, robot_id: str) -> tuple[float | None, float | None]:
        feed = self.hub.robots().get(robot_id)
        if feed is None:
            return None, None
        now = time.monotonic()
        with feed.lock:
            seen = dict(feed.seen_at)
        # a robot taken by its summaries only (server/hub.py: a large fleet, nobody viewing
        # it) has no state here: then only its token says whether it is monitored
        index = max((seen[k] for k in ("index", "summary") if k in seen), default=None)
        return (now - seen["state"] if "state" in seen else None,
                None if index is None else now - index)

    def _known_for(self, robot_id: str) -> float:
        """Seconds since this watch first judged `robot_id` (0 the first time)."""
        now = time.monotonic()
        return now - self._known.setdefault(robot_id, now)

    def _probe(self, robot_id: str, ids: tuple[str, ...], ages: tuple[float | None, ...]
               ) -> None:
        """A token but no fresh index, and no state to judge by: take the state a while."""
        state_age, index_age = ages
        if not ids or (index_age is not None and index_age <= PROBE_AFTER_S):
            return  # the tokens say it all, or the detector computes
        if state_age is not None and state_age < STALE_S:
            self.hub.probe(robot_id, PROBE_S)  # state flows, no index: keep watching it
            return
        if index_age is None and self._known_for(robot_id) < STARTUP_S:
            return  # just appeared (a fleet starting up): its summaries are on their way
        now = time.monotonic()
        if now - self._probed.get(robot_id, -REPROBE_S) >= REPROBE_S:
            self._probed[robot_id] = now
            self.hub.probe(robot_id, PROBE_S)

    def _running(self, robot_id: str, ages: tuple[float | None, float | None]) -> bool:
        """Whether the robot may still be running: its state is not known to have stopped
        (STALE_S), and if its simulator's token (`Keys.sim`) went, something of the robot
        (state, index, summary) arrived here after that (another source feeds the id)."""
        if ages[0] is not None and ages[0] > STALE_S:
            return False
        ended = self.tokens.sim_ended(robot_id)
        if ended is None:
            return True
        known = [a for a in ages if a is not None]
        return bool(known) and time.monotonic() - min(known) > ended + SIM_END_GRACE_S

    def check(self) -> None:
        monitors = self.tokens.monitors()
        for robot_id in set(self.hub.robots()) | set(monitors):
            ids = tuple(monitors.get(robot_id, ()))
            ages = self._ages(robot_id)
            self._probe(robot_id, ids, ages)
            ok, why = monitor_state(ids, *ages)
            old = self.states.get(robot_id)
            if old is None and not ok and self._known_for(robot_id) < STARTUP_S:
                continue  # just appeared: its detector's token (or its history) is on its way
            if old is not None and old.monitored == ok:
                if old.monitors != ids or old.reason != why:
                    self.states[robot_id] = MonitorState(ok, why, ids, old.since)
                continue
            now = time.time()
            self.states[robot_id] = MonitorState(ok, why, ids, now)
            if old is None and ok:
                continue  # first sight of a monitored robot: nothing was lost
            kind = "monitor_restored" if ok else "monitor_lost"
            if ok:
                log.info("robot %s: monitored again (by %s)", robot_id, ", ".join(ids))
            elif self._running(robot_id, ages):
                log.warning("robot %s: NOT MONITORED: %s", robot_id, why)
            else:  # the robot itself had stopped first (a demo ending): no alarm
                log.info("robot %s: NOT MONITORED: %s (the robot had stopped first: its "
                         "state or its simulator had ended)", robot_id, why)
            event = wire.Event(stamp=now, kind=kind, reason=why, monitors=ids)
            self.session.put(self.keys.robot(robot_id, "event"), event.to_json())
