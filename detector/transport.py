"""Zenoh sessions from the settings, and the key expressions of the wire protocol.

    <prefix>/robot/<id>/state | truth | index | alert | status | info | info/detector | cmd/<verb>
    <prefix>/robot/<id>/monitor/<detector_id>   (liveliness token)

Zenoh is imported here and in the service modules only; the wire format (detector.wire) does
not need it.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from .errors import ConfigError
from .settings import Settings

log = logging.getLogger(__name__)

@dataclass(frozen=True)
class Keys:
    """Key-expression helpers under one prefix."""

    prefix: str = "nullguard"

    def robot(self, robot_id: str, topic: str) -> str:
        """`<prefix>/robot/<id>/<topic>`; `robot_id` may be `*` (one chunk, any robot)."""
        return f"{self.prefix}/robot/{robot_id}/{topic}"

    def state(self, robot_id: str = "*") -> str:
        return self.robot(robot_id, "state")

    def truth(self, robot_id: str = "*") -> str:
        return self.robot(robot_id, "truth")

    def index(self, robot_id: str = "*") -> str:
        return self.robot(robot_id, "index")

    def alert(self, robot_id: str = "*") -> str:
        return self.robot(robot_id, "alert")

    def status(self, robot_id: str = "*") -> str:
        return self.robot(robot_id, "status")

    def info(self, robot_id: str = "*") -> str:
        return self.robot(robot_id, "info")

    def detector_info(self, robot_id: str = "*") -> str:
        return self.robot(robot_id, "info/detector")

    def cmd(self, robot_id: str = "*", verb: str = "*") -> str:
        return self.robot(robot_id, f"cmd/{verb}")

    def monitor(self, robot_id: str = "*", detector_id: str = "*") -> str:
        """Liveliness token of a detector watching a robot (detector.lease)."""
        return self.robot(robot_id, f"monitor/{detector_id}")

    def service(self, name: str) -> str:
        """Liveliness token of a running service: `<prefix>/service/<name>` (detector, sim)."""
        return f"{self.prefix}/service/{name}"

    def parse(self, key_expr: object) -> tuple[str, str]:
        """(robot_id, topic) of a concrete key `<prefix>/robot/<id>/<topic...>`."""
        key = str(key_expr)
        head = f"{self.prefix}/robot/"
        if not key.startswith(head):
            raise ValueError(f"{key!r} is not under {head!r}")
        robot_id, _, topic = key[len(head):].partition("/")
        return robot_id, topic


def zenoh_config(settings: Settings, service: str | None = None):
    """A `zenoh.Config` for `service` ('sim', 'detector', 'dashboard' or None for a tool).

    Starts from `settings.zenoh_config` (a JSON5 file) if given, else from Zenoh's defaults;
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
