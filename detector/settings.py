"""Configuration: ONE pydantic-settings class, read from `NULLGUARD_*` env vars and CLI flags.

Every field is also a command-line flag (`zenoh_mode` → `--zenoh-mode`); flags override the
environment, which overrides the defaults. `add_arguments` / `from_args` do the mapping, so
a field added here (e.g. by the dashboard) is a flag of every command at once.

Default transport: Zenoh peer mode on loopback, multicast scouting off, and fixed ports so
that the services of `nullguard demo` find each other without a router: each service listens
on its own port (`SERVICE_PORTS`) and connects to the others'. Tools (listen, bench) only
connect. Point every service at routers instead with `--zenoh-mode client --zenoh-connect
tcp/ROUTER:7447`.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, ValidationError, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from .errors import ConfigError

#: fixed loopback port per service in the default (router-less peer) setup
SERVICE_PORTS: dict[str, int] = {"sim": 7451, "detector": 7452, "dashboard": 7453}
LOOPBACK = "127.0.0.1"


def endpoint(port: int, host: str = LOOPBACK, scheme: str = "tcp") -> str:
    return f"{scheme}/{host}:{port}"


def split_endpoints(text: str | None) -> list[str]:
    """'tcp/a:1, tcp/b:2' → ['tcp/a:1', 'tcp/b:2'] (empty string → [])."""
    return [e.strip() for e in (text or "").split(",") if e.strip()]


class Settings(BaseSettings):
    """All settings of the nullguard services. Env: `NULLGUARD_<FIELD>`; flag: `--<field>`."""

    model_config = SettingsConfigDict(env_prefix="NULLGUARD_", extra="ignore",
                                      validate_assignment=True)

    # --- Zenoh ---------------------------------------------------------------------------
    zenoh_mode: Literal["peer", "client"] = Field(
        "peer", description="Zenoh mode: peer (default, no router) or client (of routers)")
    zenoh_connect: str | None = Field(
        None, description="comma-separated endpoints to connect to, e.g. tcp/127.0.0.1:7447 "
        "(default in peer mode: the other services' fixed loopback ports; '' for none)")
    zenoh_listen: str | None = Field(
        None, description="comma-separated endpoints to listen on (default in peer mode: this "
        "service's fixed loopback port; '' for none)")
    zenoh_config: Path | None = Field(
        None, description="Zenoh JSON5 config file; mode/connect/listen flags still override")
    zenoh_multicast: bool = Field(
        False, description="enable Zenoh multicast scouting (off by default)")
    prefix: str = Field("nullguard", description="key-expression prefix")
    credentials: Path | None = Field(
        None, description="directory of Zenoh credentials (ca.pem, policy.json, <identity>"
        ".pem/.key; `nullguard certs DIR`): mutual TLS and the access policy (detector/access.py"
        "); unset: plain TCP, no authentication")
    identity: str | None = Field(
        None, description="certificate name to use from --credentials (default: sim "
        "robot-<robot_id>, detect detector, serve dashboard, tools reader)")

    # --- robot / simulator -----------------------------------------------------------------
    robot_id: str = Field("arm0", description="robot id: <prefix>/robot/<robot_id>/...")
    robot: str | None = Field(
        None, description="robot preset (iiwa, panda) or URDF path; sim: the robot to simulate "
        "(default iiwa); detect: the model for robots whose info query gets no answer")
    ee_frame: str | None = Field(None, description="end-effector frame (with a URDF path)")
    locked_joints: str = Field("", description="comma-separated URDF joints to lock")
    scenario: str | None = Field(None, description="sim: scenario to play")
    rate: float = Field(1.0, gt=0, description="sim: real-time factor (1.0 = real time)")
    loop: bool = Field(True, description="sim: restart the scenario when it ends")

    # --- detector service ------------------------------------------------------------------
    detector_config: str | None = Field(
        None, description="detect: DetectorConfig fields as a JSON object, or a path to a "
        "JSON file, e.g. '{\"auto_reset_s\": 0.3}'")
    status_period: float = Field(1.0, gt=0, description="detect: status period [s]")
    info_timeout: float = Field(2.0, gt=0, description="detect: timeout of the info query [s]")
    late_after: float = Field(
        0.01, gt=0, description="detect: a sample published later than this after its "
        "stamp [s] counts as late")
    lag_after: float = Field(
        0.05, gt=0, description="detect: backlog [s] (latency above the lowest seen) that "
        "raises the lagging flag")

    robots: str = Field(
        "*", description="detect: the robots to watch, a key expression on the robot id or a "
        "comma-separated list, e.g. 'cell1-*' or 'arm0,arm1' (a '*' inside an id is Zenoh's "
        "'$*')")
    detector_id: str | None = Field(
        None, description="detect: this detector's id in the monitor tokens; of the detectors "
        "watching a robot the lowest id is active (default: <hostname>-<pid>)")
    handover: float = Field(
        0.1, ge=0, description="detect: a detector with a lower id that joins waits this long "
        "[s] before it takes over from the active one")

    # --- dashboard (serve, demo) ------------------------------------------------------------
    host: str = Field("127.0.0.1", description="dashboard: address to bind (anything but "
                      "loopback requires a token)")
    port: int = Field(8000, ge=1, le=65535, description="dashboard: HTTP port")
    viser_port: int = Field(8081, ge=1, le=65535, description="dashboard: port of the 3D view "
                            "(Viser)")
    token: str | None = Field(None, description="dashboard: token the control endpoints "
                              "require (no default; needed when --host is not loopback)")

    @field_validator("prefix")
    @classmethod
    def _prefix_ok(cls, v: str) -> str:
        v = v.strip("/")
        if not v or any(c in v for c in "*$?#"):
            raise ValueError(f"prefix must be a plain key expression, got {v!r}")
        return v

    @field_validator("robot_id")
    @classmethod
    def _id_ok(cls, v: str) -> str:
        if not v or any(c in v for c in "/*$?#"):
            raise ValueError(f"robot id must be one key chunk (no / * $ ? #), got {v!r}")
        return v

    @field_validator("detector_id")
    @classmethod
    def _detector_id_ok(cls, v: str | None) -> str | None:
        if v is not None and (not v or any(c in v for c in "/*$?#")):
            raise ValueError(f"detector id must be one key chunk (no / * $ ? #), got {v!r}")
        return v

    @field_validator("robots")
    @classmethod
    def _robots_ok(cls, v: str) -> str:
        from .lease import robot_patterns

        robot_patterns(v)  # ConfigError (a ValueError) says what is wrong
        return v

    # --- derived -----------------------------------------------------------------------------
    def listen_endpoints(self, service: str | None) -> list[str]:
        if self.zenoh_listen is not None:
            return split_endpoints(self.zenoh_listen)
        if self.zenoh_mode == "peer" and service in SERVICE_PORTS:
            return [endpoint(SERVICE_PORTS[service], scheme=self.link_scheme)]
        return []

    def connect_endpoints(self, service: str | None) -> list[str]:
        if self.zenoh_connect is not None:
            return split_endpoints(self.zenoh_connect)
        scheme = self.link_scheme
        if self.zenoh_mode == "peer":
            return [endpoint(p, scheme=scheme) for s, p in SERVICE_PORTS.items() if s != service]
        return [endpoint(7447, scheme=scheme)]

    @property
    def link_scheme(self) -> str:
        """Zenoh link of the default endpoints: `tls` with credentials, else `tcp`."""
        return "tls" if self.credentials is not None else "tcp"

    def identity_for(self, service: str | None) -> str:
        """The certificate name this process uses (see `identity`)."""
        if self.identity:
            return self.identity
        if service == "sim":
            return f"robot-{self.robot_id}"
        return {"detector": "detector", "dashboard": "dashboard"}.get(service or "", "reader")

    def detector_config_dict(self) -> dict[str, Any]:
        """`detector_config` parsed (a JSON object or a JSON file), {} when unset."""
        import json

        text = (self.detector_config or "").strip()
        if not text:
            return {}
        if not text.startswith("{"):
            try:
                text = Path(text).read_text(encoding="utf-8")
            except OSError as exc:
                raise ConfigError(f"detector_config: cannot read {text!r}: {exc}") from exc
        try:
            d = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ConfigError(f"detector_config is not valid JSON: {exc}") from exc
        if not isinstance(d, dict):
            raise ConfigError("detector_config must be a JSON object of DetectorConfig fields")
        return d

    def locked_joint_tuple(self) -> tuple[str, ...]:
        return tuple(split_endpoints(self.locked_joints))


def load(**overrides: Any) -> Settings:
    """Settings from the environment with `overrides`; ConfigError on invalid values."""
    try:
        return Settings(**overrides)
    except ValidationError as exc:
        raise ConfigError(_explain(exc)) from exc


def _explain(exc: ValidationError) -> str:
    parts = [f"{'.'.join(map(str, e['loc'])) or 'settings'}: {e['msg']} (got {e.get('input')!r})"
             for e in exc.errors()]
    return "invalid settings: " + "; ".join(parts)


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def add_arguments(parser: argparse.ArgumentParser, fields: tuple[str, ...] | None = None,
                  **defaults: Any) -> None:
    """Add one flag per settings field (all by default). Unset flags are left to env/defaults."""
    group = parser.add_argument_group("settings (also NULLGUARD_<FIELD> env vars)")
    for name, info in Settings.model_fields.items():
        if fields is not None and name not in fields:
            continue
        default = defaults.get(name, info.default)
        help_ = f"{info.description} [default: {default!r}]"
        if info.annotation is bool:
            group.add_argument(_flag(name), dest=name, action=argparse.BooleanOptionalAction,
                               default=argparse.SUPPRESS, help=help_)
        else:
            group.add_argument(_flag(name), dest=name, default=argparse.SUPPRESS,
                               metavar=name.upper(), help=help_)
    parser.set_defaults(_settings_defaults=defaults)


def from_args(args: argparse.Namespace) -> Settings:
    """Settings from env vars, the command's defaults, then the flags given on the line."""
    import os

    given = {k: v for k, v in vars(args).items() if k in Settings.model_fields}
    cmd_defaults = {k: v for k, v in (getattr(args, "_settings_defaults", None) or {}).items()
                    if k not in given and f"NULLGUARD_{k.upper()}" not in os.environ}
    return load(**cmd_defaults, **given)
