"""Zenoh side of the per-robot leases (policy in `detector.lease`): tokens, handover requests
and the session's own link, in and out.

    <prefix>/robot/<id>/monitor/<detector_id>   liveliness token, one per robot watched
    <prefix>/robot/<pattern>/monitor/*          liveliness subscriber (history: the current set)
    <prefix>/robot/<pattern>/lease/<me>         queryable: another detector asks for a robot
    <prefix>/robot/<id>/lease/*                 our request (a Zenoh query to every watcher)
    <prefix>/robot/<pattern>/alert              alerts of the other detectors (latch carry)
    <prefix>/robot/<id>/index                   one sample, when joining a watched robot

A request's payload is `{"detector": <id>, "seq": T}`; each watcher answers once (an
`Answer`: standby, keeping it, or handing over at `until` with what the bus was told). The
active detector answers only after it has published `until - 1`, so the answer reaches the
asker after the last sample the incumbent publishes and carries the incumbent's final state.

A detector that joins a robot another detector already watches first learns what the bus
was told before it came (a collision latched earlier) from the flags of one index sample of
the active detector, and only then declares its token. The alerts keep it up to date from
there. If no index comes within SYNC_TIMEOUT_S, it declares its token all the same.

The session's transports (`SessionInfo.declare_transport_events_listener`): when the last
transport to a router closes (our link was cut and its Zenoh lease expired, or the router
went away) every lease is fenced at once (`connected` is read on the sample path too, set
from Zenoh's callback without waiting for the worker); when a router transport opens again
the leases ask like newcomers. In peer mode without a router, nothing is fenced.

`Monitors` only moves events: the worker thread of the detector service calls `poll` between
batches (the subscribers, the queryable and the requests use channel handlers; the transport
callback only appends to a list), which feeds the events to each robot's `Lease` and returns
the other detectors' alerts and the requests answered.
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Callable
from typing import Any

import msgspec

from . import wire
from .errors import WireError
from .lease import PROOF_S, Answer, Lease, Shard
from .transport import Keys

log = logging.getLogger("nullguard.detect")

CHANNEL_CAPACITY = 4096
SYNC_TIMEOUT_S = 1.0
ASK_TIMEOUT_S = 2.0  # a watcher silent this long is asked again (its token still alive)


class _Request(msgspec.Struct):
    detector: str
    seq: int


_encode = msgspec.json.Encoder().encode
_request = msgspec.json.Decoder(_Request).decode
_answer = msgspec.json.Decoder(Answer).decode


class Monitors:
    """The leases of one detector (`me`) over the robots of its `shard`. `told_of(robot_id)`
    gives (contact, collision) as the bus was told, for the answers to handover requests."""

    def __init__(self, session: Any, keys: Keys, shard: Shard, me: str,
                 handover_s: float = 0.1,
                 told_of: Callable[[str], tuple[bool, bool]] = lambda _r: (False, False)):
        self.session = session
        self.keys = keys
        self.shard = shard
        self.me = me
        self.attachment = me.encode()
        self.handover_s = handover_s
        self.told_of = told_of
        self.leases: dict[str, Lease] = {}
        self.connected = True  # False from the moment the last router transport closes
        self._tokens: dict[str, Any] = {}
        # robot id → (index subscriber, deadline) until one index sample of another detector
        self._snapshots: dict[str, tuple[Any, float]] = {}
        self._asks: dict[str, tuple[Any, list[Answer]]] = {}  # our requests in flight
        self._due: dict[str, list[Any]] = {}  # queries we answer once `until - 1` is out
        self._transport: list[tuple[bool, Any]] = []  # (opened, whatami) from the callback
        self._routers = 0
        self._live_sub: Any = None
        self._alert_sub: Any = None
        self._queryable: Any = None
        self._listener: Any = None

    def start(self) -> Monitors:
        import zenoh

        chunk = self.shard.subscription()
        self._live_sub = self.session.liveliness().declare_subscriber(
            self.keys.monitor(chunk, "*"), zenoh.handlers.FifoChannel(CHANNEL_CAPACITY),
            history=True)
        self._alert_sub = self.session.declare_subscriber(
            self.keys.alert(chunk), zenoh.handlers.FifoChannel(CHANNEL_CAPACITY))
        self._queryable = self.session.declare_queryable(
            self.keys.lease(chunk, self.me), zenoh.handlers.FifoChannel(CHANNEL_CAPACITY))
        router = zenoh.WhatAmI.ROUTER
        self._routers = sum(t.whatami == router for t in self.session.info.transports())

        def on_transport(event: Any) -> None:  # a Zenoh callback: no Zenoh call in here
            opened = event.kind == zenoh.SampleKind.PUT
            if event.transport.whatami == router:
                self._routers += 1 if opened else -1
                if self._routers <= 0 and not opened:
                    self.connected = False
                self._transport.append((opened, self._routers))

        self._listener = self.session.info.declare_transport_events_listener(on_transport)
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
            self._declare(robot_id)
        return lease

    def _declare(self, robot_id: str) -> None:
        lease = self.lease(robot_id)
        self._tokens[robot_id] = self.session.liveliness().declare_token(
            self.keys.monitor(robot_id, self.me))
        lease.declare()
        log.info("robot %s: watching as %s (tokens: %s)", robot_id, self.me,
                 ", ".join(sorted(lease.alive)))

    def poll(self, now: float) -> tuple[list[tuple[str, wire.Index]],
                                        list[tuple[str, wire.Alert]],
                                        list[tuple[str, Answer | None]]]:
        """Apply the events waiting; then ([(robot, first index sample of another detector)]
        for robots joined, [(robot, alert of another detector)], [(robot, the answer we start
        after, or None)] for our requests completed). An alert whose seq is not after its
        robot's index sample is already in its flags."""
        if self._live_sub is None:  # not started (the service's in-process tests)
            return [], [], []
        self._on_transport()
        snapshots = self._poll_snapshots(now)
        self._poll_tokens()
        self._poll_requests()
        self.answer_due()
        answered = self._poll_asks()
        for robot_id, lease in self.leases.items():
            for detector_id in lease.expire(now) if lease.claims else ():
                log.warning("robot %s: %s asked for it and shows no monitor token after "
                            "%.0f s: its request is not taken (a detector that died, or a "
                            "peer that is none); %s should be active", robot_id, detector_id,
                            PROOF_S, lease.holder)
            if robot_id in self._tokens and lease.wants():
                self._ask(robot_id, lease)
        return snapshots, self._poll_alerts(), answered

    def _on_transport(self) -> None:
        events, self._transport = self._transport, []
        for opened, routers in events:
            if not opened and routers <= 0:
                log.warning("session to the router lost: every robot on standby until it is "
                            "back and handed over (%d robots)", len(self.leases))
                for lease in self.leases.values():
                    lease.fence()
                self._asks.clear()
                self._drop_due()
            elif opened and routers == 1:
                log.warning("session to the router back: asking for our robots again")
                self.connected = True
                for lease in self.leases.values():
                    lease.reconnect()

    def _poll_snapshots(self, now: float) -> list[tuple[str, wire.Index]]:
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
            self._declare(robot_id)
        return snapshots

    def _poll_tokens(self) -> None:
        import zenoh

        for sample in iter(self._live_sub.try_recv, None):
            robot_id, topic = self.keys.parse(sample.key_expr)
            detector_id = topic.rpartition("/")[2]
            if not self.shard.matches(robot_id) or detector_id == self.me:
                continue  # our own tokens are declared locally (watch / stop)
            lease = self.lease(robot_id)
            was = lease.holder
            lease.update(detector_id, sample.kind == zenoh.SampleKind.PUT)
            if lease.holder != was:
                log.info("robot %s: %s should be active (tokens: %s)", robot_id, lease.holder,
                         ", ".join(sorted(lease.alive)) or "none")

    # requests: theirs (we may hold the robot) and ours ----------------------------------------
    def _poll_requests(self) -> None:
        for query in iter(self._queryable.try_recv, None):
            try:
                robot_id, _ = self.keys.parse(query.key_expr)
                req = _request(query.payload.to_bytes() if query.payload else b"")
            except (ValueError, msgspec.ValidationError, msgspec.DecodeError) as exc:
                log.warning("bad handover request on %s: %s", query.key_expr, exc)
                query.drop()
                continue
            lease = self.leases.get(robot_id) if self.shard.matches(robot_id) else None
            if lease is None or robot_id not in self._tokens or req.detector == self.me:
                query.drop()  # not a robot of ours: no answer
                continue
            answer = lease.on_ask(req.detector, req.seq, time.monotonic())
            log.info("robot %s: %s asks from seq %d; %s", robot_id, req.detector, req.seq,
                     f"handing over at seq {answer.until}" if answer.until is not None
                     else "keeping it" if answer.active else "standby")
            self._due.setdefault(robot_id, []).append(query)

    def answer_due(self) -> None:
        """Answer the requests whose `until - 1` we have published (worker thread, after each
        batch and in `poll`)."""
        for robot_id in list(self._due):
            lease = self.leases[robot_id]
            if lease.until is not None and lease.first is not None and lease.next is not None \
                    and lease.next < lease.until:
                continue  # still ours to publish up to until - 1
            contact, collision = self.told_of(robot_id)
            answer = Answer(self.me, lease.first is not None, lease.until, lease.to,
                            contact, collision)
            for query in self._due.pop(robot_id):
                with contextlib.suppress(Exception):  # the asker gave up meanwhile
                    query.reply(self.keys.lease(robot_id, self.me), _encode(answer))
                with contextlib.suppress(Exception):
                    query.drop()

    def _ask(self, robot_id: str, lease: Lease) -> None:
        import zenoh

        seq = lease.ask()
        handler = self.session.get(
            self.keys.lease(robot_id, "*"), zenoh.handlers.FifoChannel(64),
            payload=_encode(_Request(self.me, seq)), timeout=ASK_TIMEOUT_S,
            consolidation=zenoh.ConsolidationMode.NONE,
            allowed_destination=zenoh.Locality.REMOTE)  # not our own queryable
        self._asks[robot_id] = (handler, [])
        log.info("robot %s: asking to publish from seq %d (tokens: %s)", robot_id, seq,
                 ", ".join(sorted(lease.alive)))

    def _poll_asks(self) -> list[tuple[str, Answer | None]]:
        import zenoh

        done = []
        for robot_id, (handler, answers) in list(self._asks.items()):
            complete = False
            while True:
                try:
                    reply = handler.try_recv()
                except zenoh.ZError:  # closed: every watcher answered, or the timeout
                    complete = True
                    break
                if reply is None:  # more to come
                    break
                if reply.ok is not None:
                    try:
                        answers.append(_answer(reply.ok.payload.to_bytes()))
                    except (msgspec.ValidationError, msgspec.DecodeError) as exc:
                        log.warning("robot %s: bad handover answer: %s", robot_id, exc)
            if not complete:
                continue
            del self._asks[robot_id]
            lease = self.leases[robot_id]
            silent = lease.alive - {a.detector for a in answers} - {self.me}
            best = lease.answered(answers, silent)
            done.append((robot_id, best))
            log.info("robot %s: answers %s -> %s", robot_id,
                     [(a.detector, a.until, a.to) for a in answers] or "none",
                     f"active from seq {lease.first}" if lease.first is not None
                     else f"asking again ({', '.join(sorted(silent))} silent)"
                     if silent & lease.alive else "standby")
        return done

    def _poll_alerts(self) -> list[tuple[str, wire.Alert]]:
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
        return alerts

    def _drop_due(self) -> None:
        """Requests we will not answer (our session is gone, or we stop)."""
        for queries in self._due.values():
            for q in queries:
                with contextlib.suppress(Exception):
                    q.drop()
        self._due.clear()

    def stop(self) -> None:
        """Undeclare our tokens first: a standby takes over at once, not at a timeout."""
        for token in self._tokens.values():
            with contextlib.suppress(Exception):  # session already closed
                token.undeclare()
        self._tokens.clear()
        self._drop_due()
        for sub in (self._live_sub, self._alert_sub, self._queryable, self._listener,
                    *(s for s, _ in self._snapshots.values())):
            if sub is not None:
                with contextlib.suppress(Exception):
                    sub.undeclare()
