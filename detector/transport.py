"""Zenoh sessions from the settings, and the key expressions of the wire protocol.

    <prefix>/robot/<id>/state | truth | truth_summary | index | summary | alert | status | info |
        info/detector
    <prefix>/robot/<id>/cmd/<service>/<verb>[/by/<identity>]   (service: sim or detector)
    <prefix>/robot/<id>/audit                   (what a service did with a command)
    <prefix>/robot/<id>/monitor/<detector_id>   (liveliness token)
    <prefix>/robot/<id>/lease/<detector_id>     (queryable: handover requests)

Zenoh is imported here and in the service modules only; the wire format (detector.wire) does
not need it.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from . import wire
from .errors import ConfigError
from .settings import Settings

log = logging.getLogger(__name__)


def _topic(topic: str) -> Callable[[Keys, str], str]:
    """A `Keys` method giving the key of `topic` for one robot id (default "*")."""

    def key(self: Keys, robot_id: str = "*") -> str:
        return self.robot(robot_id, topic)

    key.__name__ = key.__qualname__ = topic.replace("/", "_")
    key.__doc__ = f"`<prefix>/robot/<id>/{topic}`"
    return key


@dataclass(frozen=True)
class Keys:
    """Key-expression helpers under one prefix."""

    prefix: str = "nullguard"

    def robot(self, robot_id: str, topic: str) -> str:
        """`<prefix>/robot/<id>/<topic>`; `robot_id` may be `*` (one chunk, any robot)."""
        return f"{self.prefix}/robot/{robot_id}/{topic}"

    # `<prefix>/robot/<id>/<topic>` of each topic (`robot_id` "*": every robot)
    state = _topic("state")
    truth = _topic("truth")
    truth_summary = _topic("truth_summary")
    index = _topic("index")
    alert = _topic("alert")
    status = _topic("status")
    info = _topic("info")
    detector_info = _topic("info/detector")

    def cmd(self, robot_id: str = "*", service: str = "*", verb: str = "*") -> str:
        """`<prefix>/robot/<id>/cmd/<service>/<verb>`: the commands of one service (sim,
        detector), so that each subscribes to its own only."""
        return self.robot(robot_id, f"cmd/{service}/{verb}")

    def command(self, robot_id: str, msg: object, by: str | None = None) -> str:
        """The key of a command message (a `detector.wire` command instance or class);
        `by`: the sender's identity, which the access policy checks (detector.access)."""
        kind: str = msg.KIND  # type: ignore[attr-defined]
        if by is None:
            return self.robot(robot_id, kind)
        from .access import command_key

        return command_key(self.prefix, robot_id, kind.removeprefix("cmd/"), by)

    def monitor(self, robot_id: str = "*", detector_id: str = "*") -> str:
        """Liveliness token of a detector watching a robot (detector.lease)."""
        return self.robot(robot_id, f"monitor/{detector_id}")

    def lease(self, robot_id: str = "*", detector_id: str = "*") -> str:
        """Queryable of a detector for handover requests on a robot (detector.lease)."""
        return self.robot(robot_id, f"lease/{detector_id}")

    def service(self, name: str) -> str:
        """Liveliness token of a running service: `<prefix>/service/<name>` (detector, sim)."""
        return f"{self.prefix}/service/{name}"

    def sim(self, robot_id: str) -> str:
        """Liveliness token of the simulator of one robot (declared after its command
        subscriber: while it lives, the robot's sim commands are received)."""
        return self.service(f"sim/{robot_id}")

    def parse(self, key_expr: object) -> tuple[str, str]:
        """(robot_id, topic) of a concrete key `<prefix>/robot/<id>/<topic...>`."""
        key = str(key_expr)
        head = f"{self.prefix}/robot/"
        if not key.startswith(head):
            raise ValueError(f"{key!r} is not under {head!r}")
        robot_id, _, topic = key[len(head):].partition("/")
        return robot_id, topic


#: the Zenoh link lease a detector announces [ms] (Zenoh's default: 10 000): the router ends
#: the session of a detector it has heard nothing from (not even a keep-alive, sent every
#: lease / 4) for this long, with its monitor tokens, and a standby takes over. It bounds the
#: takeover after a network cut or a frozen process; `kill -9` closes the socket at once.
DETECTOR_LEASE_MS = 1000


def zenoh_config(settings: Settings, service: str | None = None):
    """A `zenoh.Config` for `service` ('sim', 'detector', 'dashboard' or None for a tool).

    Starts from `settings.zenoh_config` (a JSON5 file) if given, else from Zenoh's defaults (a
    detector's link lease: DETECTOR_LEASE_MS);
    then mode, listen and connect endpoints and multicast scouting are set from the settings.
    With a config file, only the endpoints given explicitly (flags / env) are applied.
    """
    import zenoh

    if settings.zenoh_config is not None:
        try:
            conf = zenoh.Config.from_file(str(settings.zenoh_config))
        except Exception as exc:  # zenoh raises ZError for unreadable / invalid files
            raise ConfigError(f"cannot load Zenoh config {settings.zenoh_config}: {exc}") from exc
        listen = settings.listen_endpoints(None) if settings.zenoh_listen is not None else None
        connect = (settings.connect_endpoints(None) if settings.zenoh_connect is not None
                   else None)
        if "zenoh_mode" in settings.model_fields_set:
            conf.insert_json5("mode", json.dumps(settings.zenoh_mode))
    else:
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(settings.zenoh_mode))
        if service == "detector":  # a router drops a silent detector's tokens after this
            conf.insert_json5("transport/link/tx/lease", str(DETECTOR_LEASE_MS))
        listen = settings.listen_endpoints(service)
        connect = settings.connect_endpoints(service)
    _apply(conf, listen, connect, settings.zenoh_multicast if settings.zenoh_config is None
           or "zenoh_multicast" in settings.model_fields_set else None)
    if settings.credentials is not None:
        from .access import Credentials

        Credentials(settings.credentials, settings.identity_for(service)).apply(
            conf, settings.prefix)
    return conf


def _apply(conf, listen: Sequence[str] | None, connect: Sequence[str] | None,
           multicast: bool | None) -> None:
    try:
        if listen is not None:
            conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
        if connect is not None:
            conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
        if multicast is not None:
            conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast)))
    except Exception as exc:
        raise ConfigError(f"invalid Zenoh endpoints listen={listen} connect={connect}: "
                          f"{exc}") from exc


def explicit_config(listen: Sequence[str] = (), connect: Sequence[str] = (),
                    mode: str = "peer", credentials: Any = None, prefix: str = "nullguard"):
    """A hermetic `zenoh.Config` (tests, benchmarks): given endpoints only, no multicast;
    with `credentials` (a `detector.access.Credentials`), its identity and access policy."""
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    _apply(conf, listen, connect, False)
    if credentials is not None:
        credentials.apply(conf, prefix)
    return conf


def alive(session, key: str, timeout: float = 0.5) -> bool:
    """Whether a liveliness token matching `key` exists (e.g. `Keys().service("detector")`).
    A service declares its token after its subscribers, so once it is seen the service's
    subscriptions are known to this session too."""
    replies = session.liveliness().get(key, timeout=timeout)
    return any(r.ok is not None for r in replies)


def open_session(settings: Settings, service: str | None = None):
    """Open a Zenoh session for `service`; close it (`session.close()`) before exiting."""
    import zenoh

    if os.environ.get("RUST_LOG"):  # Zenoh's own log (what its access control refused)
        zenoh.try_init_log_from_env()
    conf = zenoh_config(settings, service)
    log.info("zenoh %s mode, listen %s, connect %s", settings.zenoh_mode,
             settings.listen_endpoints(service) or "-", settings.connect_endpoints(service) or "-")
    if settings.credentials is None:
        log.warning("zenoh without credentials: anyone who reaches these endpoints can "
                    "command and feed this service (see --credentials, `nullguard certs`)")
    else:
        log.info("zenoh identity %r (mutual TLS, access policy from %s)",
                 settings.identity_for(service), settings.credentials)
    try:
        return zenoh.open(conf)
    except Exception as exc:  # e.g. the listen port is taken
        raise ConfigError(f"cannot open Zenoh session ({exc}); is another nullguard service "
                          "already listening on the same port? see --zenoh-listen") from exc


UNAUTHENTICATED = "unauthenticated"
CLIENT_MAX = 200  # characters of a sender's attachment kept in the audit


@dataclass(frozen=True)
class Command:
    """A command sample: robot, `<service>/<verb>`, who sent it, its payload.

    `identity` is the certificate name in the key's `by/<name>` chunk, which the access policy
    of a service with credentials lets only that identity write (Zenoh checks the key on
    every hop's ingress against the link's mTLS name); a service without credentials cannot
    tell: UNAUTHENTICATED, with the name the key claims in `claimed`. `client` is the
    sender's attachment (whom it acts for, as it says: the dashboard's REST client)."""

    robot_id: str
    name: str
    identity: str
    claimed: str | None
    client: str | None
    payload: bytes

    def decode(self) -> wire.Part:
        """The command message, or WireError."""
        return wire.decode_command(self.name, self.payload)

    def audit(self, service: str, before: dict | None, after: dict | None,
              error: str | None = None) -> wire.Audit:
        """The audit message of this command, acted on by `service`."""
        try:
            body = json.loads(self.payload)
        except ValueError:
            body = None
        if not isinstance(body, dict):
            body = {"payload": self.payload[:CLIENT_MAX].decode("utf-8", "replace")}
        return wire.Audit(stamp=time.time(), service=service, command=self.name, body=body,
                          identity=self.identity, claimed=self.claimed, client=self.client,
                          before=before, after=after, error=error)


def command_of(keys: Keys, sample: Any, authenticated: bool) -> Command | None:
    """The command of a sample on `<prefix>/robot/<id>/cmd/<service>/<verb>[/by/<name>]`;
    `authenticated`: this service runs with credentials (its access policy checked the
    name). None, with a warning in the log, for a key outside the prefix, or one without
    `by/<name>` when authenticated (the policy lets no identity send those: a misconfigured
    router)."""
    try:
        robot_id, topic = keys.parse(sample.key_expr)
    except ValueError as exc:
        log.warning("command refused: %s", exc)
        return None
    name, _, by = topic.removeprefix("cmd/").partition("/by/")
    if authenticated and not by:
        log.warning("command refused: %s: no by/<identity> chunk (is the router running the "
                    "policy of `nullguard certs`?)", sample.key_expr)
        return None
    att = sample.attachment
    client = att.to_bytes()[:CLIENT_MAX].decode("utf-8", "replace") if att is not None else None
    return Command(robot_id, name, by if authenticated else UNAUTHENTICATED,
                   None if authenticated else by or None, client, sample.payload.to_bytes())


def audit_line(a: wire.Audit) -> str:
    """One log line of an audit message."""
    claim = f" (claims {a.claimed})" if a.claimed else ""
    client = f" for {a.client}" if a.client else ""
    before = a.before or {}
    what = a.error or ", ".join(f"{k} {before.get(k)} -> {v}" for k, v in (a.after or {}).items()
                                if before.get(k) != v) or "no change"
    return (f"cmd/{a.command} {'REFUSED' if a.error else 'applied'} by {a.identity}{claim}"
            f"{client}: {json.dumps(a.body)}: {what}")


def undeclare(*entities: Any) -> None:
    """Undeclare Zenoh subscribers, queryables, publishers and tokens; those already gone
    (or whose session is closed) are skipped: shutdown must get through all of them."""
    for ent in entities:
        if ent is not None:
            with contextlib.suppress(Exception):
                ent.undeclare()


class Poller:
    """Drains channel handlers (subscribers, queryables) from one thread of ours and runs
    periodic jobs there: Zenoh's callbacks never run our code, so our code may call Zenoh.

        Poller().on(sub, handle).on(queryable, answer).every(1.0, publish_status).run(stop)

    Each turn takes up to `drain_max` items per handler, naps `idle_s` when all were empty;
    a handler's exception is logged and counted (`errors`), never fatal. The loop ends when
    `stop` is set or a handler is undeclared.
    """

    def __init__(self, idle_s: float = 0.01, drain_max: int = 64, name: str = "poller"):
        self.idle_s, self.drain_max, self.name = idle_s, drain_max, name
        self._sources: list[tuple[Any, Callable[[Any], None], bool]] = []
        self._jobs: list[list[Any]] = []  # [period_s, next_due, fn]
        self.errors = 0

    def on(self, handler: Any, fn: Callable[[Any], None], batch: bool = False) -> Poller:
        """Call `fn(item)` per item of `handler`; with `batch`, `fn(items)` once per turn
        with the (up to `drain_max`) items taken, oldest first."""
        self._sources.append((handler, fn, batch))
        return self

    def off(self, handler: Any) -> Poller:
        """Stop draining `handler` (before undeclaring it); from the poller's own thread (a
        job or a handler) or while it is not running."""
        self._sources = [s for s in self._sources if s[0] is not handler]
        return self

    def every(self, period_s: float, fn: Callable[[], None]) -> Poller:
        self._jobs.append([period_s, time.monotonic() + period_s, fn])
        return self

    def poll(self) -> bool | None:
        """One turn: True if anything was handled, None once a handler is undeclared."""
        busy = False
        for handler, fn, batch in self._sources:
            items = []
            for _ in range(self.drain_max):
                try:
                    item = handler.try_recv()
                except Exception:  # zenoh.ZError: undeclared while stopping
                    return None
                if item is None:
                    break
                busy = True
                if batch:
                    items.append(item)
                else:
                    self._call(fn, item)
            if items:
                self._call(fn, items)
        now = time.monotonic()
        for job in self._jobs:
            if now >= job[1]:
                job[1] = now + job[0]
                self._call(job[2])
        return busy

    def _call(self, fn: Callable[..., None], *args: Any) -> None:
        try:
            fn(*args)
        except Exception:  # a bug in one handler must not stop the others
            self.errors += 1
            log.exception("%s: handler failed", self.name)

    def run(self, stop: threading.Event) -> None:
        while not stop.is_set():
            busy = self.poll()
            if busy is None:
                return
            if not busy:
                stop.wait(self.idle_s)

    def start(self, stop: threading.Event) -> threading.Thread:
        """`run(stop)` on a daemon thread named after this poller."""
        t = threading.Thread(target=self.run, args=(stop,), name=self.name, daemon=True)
        t.start()
        return t
