"""Zenoh side of the per-robot leases (policy in `detector.lease`): monitor tokens in and out.

    <prefix>/robot/<id>/monitor/<detector_id>   liveliness token, one per robot watched
    <prefix>/robot/<pattern>/monitor/*          liveliness subscriber (history: the current set)
    <prefix>/robot/<pattern>/alert              alerts of the other detectors (latch carry)
    <prefix>/robot/<id>/index                   one sample, when joining a watched robot

A detector that joins a robot another detector already watches first learns what the bus
was told before it came (a collision latched earlier) from the flags of one index sample of
the active detector, and only then declares its token: a lower id would otherwise make the
active one stop publishing before that sample could arrive. The alerts keep it up to date
from there. If no index comes within SYNC_TIMEOUT_S, it declares its token all the same.

`Monitors` only moves events: the worker thread of the detector service calls `poll` between
batches (never from a Zenoh callback: both subscribers use channel handlers), which feeds the
liveliness events to each robot's `Lease` and returns the other detectors' alerts. Publications
carry the detector id as their Zenoh attachment, so an alert of our own is told apart.
"""

from __future__ import annotations

import contextlib
import logging
from typing import Any

from . import wire
from .errors import WireError
from .lease import Lease, Shard
from .transport import Keys

log = logging.getLogger("nullguard.detect")

CHANNEL_CAPACITY = 4096
SYNC_TIMEOUT_S = 1.0


class Monitors:
    """The leases of one detector (`me`) over the robots of its `shard`."""

    def __init__(self, session: Any, keys: Keys, shard: Shard, me: str,
                 handover_s: float = 0.1):
        self.session = session
        self.keys = keys
        self.shard = shard
        self.me = me
        self.attachment = me.encode()
        self.handover_s = handover_s
        self.leases: dict[str, Lease] = {}
        self._tokens: dict[str, Any] = {}
        # robot id → (index subscriber, deadline) until one index sample of another detector
        self._snapshots: dict[str, tuple[Any, float]] = {}
        self._live_sub: Any = None
        self._alert_sub: Any = None

    def start(self) -> Monitors:
        import zenoh

        chunk = self.shard.subscription()
        self._live_sub = self.session.liveliness().declare_subscriber(
            self.keys.monitor(chunk, "*"), zenoh.handlers.FifoChannel(CHANNEL_CAPACITY),
            history=True)
        self._alert_sub = self.session.declare_subscriber(
            self.keys.alert(chunk), zenoh.handlers.FifoChannel(CHANNEL_CAPACITY))
        return self

    def lease(self, robot_id: str) -> Lease:
        lease = self.leases.get(robot_id)
        if lease is None:
            lease = self.leases[robot_id] = Lease(robot_id, self.me, self.handover_s)
        return lease

    def watch(self, robot_id: str, now: float) -> Lease:
        """Join the lease of `robot_id` (its detector is ready): declare our token now, or
        once we know what the bus was told if another detector watches it already."""
        lease = self.lease(robot_id)
        if robot_id in self._tokens or robot_id in self._snapshots:
            return lease
        if lease.alive - {self.me} and self._live_sub is not None:
            import zenoh

            # a ring, not a FIFO: a full FIFO would stall the session's receive path
            # (state included) until the worker drains it
            sub = self.session.declare_subscriber(self.keys.index(robot_id),
                                                  zenoh.handlers.RingChannel(4))
            self._snapshots[robot_id] = (sub, now + SYNC_TIMEOUT_S)
        else:
            self._declare(robot_id, now)
        return lease

    def _declare(self, robot_id: str, now: float) -> None:
        lease = self.lease(robot_id)
        self._tokens[robot_id] = self.session.liveliness().declare_token(
            self.keys.monitor(robot_id, self.me))
        lease.declare(now)
        log.info("robot %s: watching as %s (%s)", robot_id, self.me,
                 "active" if lease.active(now) else f"standby, {lease.holder} is active")

    def poll(self, now: float) -> tuple[list[tuple[str, wire.Index]],
                                        list[tuple[str, wire.Alert]]]:
        """Apply the liveliness events waiting; then ([(robot, first index sample of another
        detector)] for robots joined, [(robot, alert of another detector)]) in that order:
        an alert whose seq is not after its robot's index sample is already in its flags."""
        import zenoh

        if self._live_sub is None:  # not started (the service's in-process tests)
            return [], []
        snapshots = []
        for robot_id, (sub, deadline) in list(self._snapshots.items()):
            index = None
            for sample in iter(sub.try_recv, None):
                try:
                    index = wire.Index.from_json(sample.payload.to_bytes())
                    break
                except WireError as exc:
                    log.warning("robot %s: undecodable index: %s", robot_id, exc)
            if index is None and now < deadline:
                continue
            del self._snapshots[robot_id]
            with contextlib.suppress(Exception):
                sub.undeclare()
            if index is not None:
                snapshots.append((robot_id, index))
            else:
                log.warning("robot %s: no index from the detector(s) watching it within "
                            "%.1f s; joining without knowing what they announced",
                            robot_id, SYNC_TIMEOUT_S)
            self._declare(robot_id, now)
        for sample in iter(self._live_sub.try_recv, None):
            robot_id, topic = self.keys.parse(sample.key_expr)
            detector_id = topic.rpartition("/")[2]
            if not self.shard.matches(robot_id) or detector_id == self.me:
                continue  # our own tokens are declared locally (watch / stop)
            lease = self.lease(robot_id)
            was = lease.holder
            lease.update(detector_id, sample.kind == zenoh.SampleKind.PUT, now)
            if lease.holder != was:
                log.info("robot %s: %s is active (tokens: %s)", robot_id, lease.holder,
                         ", ".join(sorted(lease.alive)) or "none")
        alerts = []
        for sample in iter(self._alert_sub.try_recv, None):
            att = sample.attachment
            if att is not None and att.to_bytes() == self.attachment:
                continue
            robot_id, _ = self.keys.parse(sample.key_expr)
            if not self.shard.matches(robot_id):
                continue
            try:
                alerts.append((robot_id, wire.Alert.from_json(sample.payload.to_bytes())))
            except WireError as exc:
                log.warning("robot %s: undecodable alert from another detector: %s",
                            robot_id, exc)
        return snapshots, alerts

    def stop(self) -> None:
        """Undeclare our tokens first: a standby takes over at once, not at a timeout."""
        for token in self._tokens.values():
            with contextlib.suppress(Exception):  # session already closed
                token.undeclare()
        self._tokens.clear()
        for sub in (self._live_sub, self._alert_sub, *(s for s, _ in self._snapshots.values())):
            if sub is not None:
                with contextlib.suppress(Exception):
                    sub.undeclare()
