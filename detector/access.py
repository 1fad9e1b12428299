"""Who may do what on the bus: Zenoh's own mTLS authentication and `access_control` policy.

Every nullguard process with credentials talks TLS only, presents a certificate and accepts
only peers whose certificate its CA signed (mutual TLS, both directions: unlike Zenoh's
user-password scheme, which identifies only the side that opened a link, each side knows
the other's name). The certificate's common name is the identity; the policy below, the same
in every process and on every router, says what each identity may send (ingress rules; a
process sends anything to anyone, but its peers drop what the policy refuses):

    identity         may put / declare (everything else under the prefix: refused)
    ---------------  -----------------------------------------------------------------------
    commanders       <prefix>/robot/*/cmd/<service>/<verb>/by/<own name> (the dashboard;
                     `operator` for scripts): the key names the sender, Zenoh checks it
    robot-<id>       <prefix>/robot/<id>/state, truth, truth_summary, audit; queryable
                     <id>/info; token <prefix>/service/sim/<id>
    detectors        <prefix>/robot/*/index, alert, status, audit; queryables */info/detector,
                     */lease/* (handover requests), and queries of them (only a detector
                     may ask another for a robot); tokens <prefix>/service/detector,
                     <prefix>/robot/*/monitor/*
    dashboards       <prefix>/robot/*/event (monitor_lost / monitor_restored)
    recorders        token <prefix>/service/recorder/<id> (`nullguard record`, the dashboard)
    routers          everything (a router enforces this same policy on its own ingress)
    anyone else      subscribe, liveliness queries, queries of */info and */info/detector:
                     read only (`reader` for tools)

Credentials live in one directory (`nullguard certs DIR` makes a development set):
`ca.pem`, `policy.json` (the roles above: which names are commanders, detectors, ...,
which name publishes which robot) and `<name>.pem` / `<name>.key` per identity.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Any

import msgspec

from .errors import ConfigError

log = logging.getLogger("nullguard.access")

#: every Zenoh message kind an access rule can name (zenoh 1.x)
ALL_MESSAGES = ("put", "delete", "declare_subscriber", "declare_queryable", "query", "reply",
                "liveliness_token", "liveliness_query", "declare_liveliness_subscriber")
READ_MESSAGES = ("declare_subscriber", "liveliness_query", "declare_liveliness_subscriber")
POLICY_FILE = "policy.json"
CA_FILE = "ca.pem"


class Policy(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Roles by certificate common name. `robots`: robot id → the names that publish it."""

    commanders: tuple[str, ...] = ("dashboard", "operator")
    detectors: tuple[str, ...] = ("detector",)
    dashboards: tuple[str, ...] = ("dashboard",)
    routers: tuple[str, ...] = ("router",)
    readers: tuple[str, ...] = ("reader",)
    recorders: tuple[str, ...] = ("recorder", "dashboard")
    robots: dict[str, tuple[str, ...]] = msgspec.field(default_factory=dict)
    schema_version: int = 1

    @staticmethod
    def for_robots(robot_ids: list[str] | tuple[str, ...]) -> Policy:
        """The default roles, with robot `<id>` published by identity `robot-<id>`."""
        return Policy(robots={rid: (robot_identity(rid),) for rid in robot_ids})

    def names(self) -> list[str]:
        """Every identity the policy names (each needs a certificate)."""
        out: list[str] = []
        for group in (self.commanders, self.detectors, self.dashboards, self.routers,
                      self.readers, self.recorders, *self.robots.values()):
            out.extend(n for n in group if n not in out)
        return out


def robot_identity(robot_id: str) -> str:
    return f"robot-{robot_id}"


def command_key(prefix: str, robot_id: str = "*", command: str = "*/*", by: str = "*") -> str:
    """`<prefix>/robot/<id>/cmd/<service>/<verb>/by/<identity>`: a command that names its
    sender. With credentials, the policy lets identity N put only keys ending in by/N, so
    a service reads who sent a command from its key."""
    return f"{prefix}/robot/{robot_id}/cmd/{command}/by/{by}"


def _check_chunk(name: str) -> None:
    if not name or any(c in name for c in "/*$?#@"):
        raise ConfigError(f"policy: identity {name!r} must be one key chunk (no / * $ ? # @)")


def access_control(policy: Policy, prefix: str) -> dict[str, Any]:
    """Zenoh's `access_control` section for `policy` under `prefix` (default deny)."""
    p = f"{prefix}/robot"
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = [{"id": "anyone"}]
    policies: list[dict[str, Any]] = []

    def rule(rid: str, messages: tuple[str, ...], keys: list[str],
             flows: tuple[str, ...] = ("ingress",)) -> str:
        rules.append({"id": rid, "permission": "allow", "flows": list(flows),
                      "messages": list(messages), "key_exprs": keys})
        return rid

    def grant(sid: str, names: tuple[str, ...], *rule_ids: str) -> None:
        if not names:
            return
        subjects.append({"id": sid, "cert_common_names": list(names)})
        policies.append({"id": f"{sid} may", "subjects": [sid], "rules": list(rule_ids)})

    # queries only of the robots' descriptions: a query is a request a queryable acts on,
    # and the detectors' handover queryable (`*/lease/*`) hands a robot over to whoever asks
    everyone = [rule("read", READ_MESSAGES, ["**"]),
                rule("ask", ("query",), [f"{p}/*/info", f"{p}/*/info/detector"]),
                rule("send", ALL_MESSAGES, ["**"], ("egress",))]
    policies.append({"id": "anyone may", "subjects": ["anyone"], "rules": everyone})
    for name in policy.commanders:  # each one under its own name only: the key says who
        _check_chunk(name)
        grant(f"commander {name}", (name,),
              rule(f"command by {name}", ("put",), [command_key(prefix, by=name)]))
    grant("detectors", policy.detectors,
          rule("detector puts", ("put",), [f"{p}/*/{t}" for t in
                                           ("index", "summary", "alert", "status", "audit")]),
          rule("detector serves", ("declare_queryable", "reply"),
               [f"{p}/*/info/detector", f"{p}/*/lease/*"]),
          rule("detector asks", ("query",), [f"{p}/*/lease/*"]),
          rule("detector tokens", ("liveliness_token",),
               [f"{prefix}/service/detector", f"{p}/*/monitor/*"]))
    grant("dashboards", policy.dashboards, rule("dashboard puts", ("put",), [f"{p}/*/event"]))
    grant("recorders", policy.recorders, rule("recorder token", ("liveliness_token",),
                                              [f"{prefix}/service/recorder/*"]))
    grant("routers", policy.routers, rule("router relays", ALL_MESSAGES, ["**"]))
    for i, (robot_id, names) in enumerate(sorted(policy.robots.items())):
        grant(f"robot {i}", names,
              rule(f"robot {i} puts", ("put",),
                   [f"{p}/{robot_id}/{t}" for t in ("state", "truth", "truth_summary",
                                                     "audit")]),
              rule(f"robot {i} serves", ("declare_queryable", "reply"), [f"{p}/{robot_id}/info"]),
              rule(f"robot {i} token", ("liveliness_token",),
                   [f"{prefix}/service/sim/{robot_id}"]))
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


class Credentials:
    """A credentials directory (see the module docstring) and one identity in it."""

    def __init__(self, directory: Path | str, identity: str):
        self.dir = Path(directory)
        self.identity = identity
        try:
            self.policy = msgspec.json.decode((self.dir / POLICY_FILE).read_bytes(), type=Policy)
        except OSError as exc:
            raise ConfigError(f"credentials: cannot read {self.dir / POLICY_FILE}: {exc}") from exc
        except msgspec.ValidationError as exc:
            raise ConfigError(f"credentials: {self.dir / POLICY_FILE}: {exc}") from exc
        for path in (self.ca, self.cert, self.key):
            if not path.is_file():
                raise ConfigError(f"credentials: {path} missing (identity {identity!r}; "
                                  f"`nullguard certs {self.dir}` makes a development set)")
        mode = self.key.stat().st_mode & 0o777
        if mode & 0o077 and os.name == "posix":  # as ssh says of a key others can read
            log.warning("credentials: %s can be read by others (mode %03o): anyone who can "
                        "read it can act as %r on the bus; chmod 600 it", self.key, mode,
                        identity)

    @property
    def ca(self) -> Path:
        return self.dir / CA_FILE

    @property
    def cert(self) -> Path:
        return self.dir / f"{self.identity}.pem"

    @property
    def key(self) -> Path:
        return self.dir / f"{self.identity}.key"

    def tls(self, seen_as: Path | None = None) -> dict[str, Any]:
        """Zenoh's `transport/link/tls` section: mutual TLS with this identity. `seen_as`:
        where the process that reads it finds this directory (a container's mount)."""
        base = seen_as if seen_as is not None else self.dir.resolve()
        cert, key = str(base / self.cert.name), str(base / self.key.name)
        return {"root_ca_certificate": str(base / CA_FILE), "enable_mtls": True,
                "listen_certificate": cert, "listen_private_key": key,
                "connect_certificate": cert, "connect_private_key": key,
                "verify_name_on_connect": True}

    def apply(self, conf: Any, prefix: str) -> None:
        """Put TLS-only links, this identity and the access policy into a `zenoh.Config`."""
        try:
            conf.insert_json5("transport/link/protocols", json.dumps(["tls"]))
            conf.insert_json5("transport/link/tls", json.dumps(self.tls()))
            conf.insert_json5("access_control",
                              json.dumps(access_control(self.policy, prefix)))
        except Exception as exc:  # zenoh raises ZError on a section it refuses
            raise ConfigError(f"credentials: Zenoh refused the access configuration: {exc}"
                              ) from exc


def write_policy(directory: Path, policy: Policy) -> Path:
    path = directory / POLICY_FILE
    path.write_bytes(msgspec.json.format(msgspec.json.encode(policy)) + b"\n")
    return path


def router_config(credentials: Credentials, listen: list[str], prefix: str,
                  seen_as: Path | None = None) -> dict[str, Any]:
    """A complete `zenohd` configuration: router mode, TLS listener, the same policy;
    `seen_as`: the credentials directory as the router sees it (see `Credentials.tls`)."""
    return {"mode": "router", "listen": {"endpoints": listen},
            "scouting": {"multicast": {"enabled": False}},
            "transport": {"link": {"protocols": ["tls"], "tls": credentials.tls(seen_as)}},
            "access_control": access_control(credentials.policy, prefix)}
