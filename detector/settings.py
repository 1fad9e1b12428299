"""Configuration: one pydantic-settings class per command, on a shared base.

`Settings` holds what every command on the bus takes (Zenoh transport, prefix, credentials);
each command's class adds its own fields (`SimSettings`, `DetectorSettings`,
`DashboardSettings`, `DemoSettings`, `RobotSettings` for the tools that publish as a robot),
so a command lists and accepts only its own flags. Every field is a flag (`zenoh_mode` →
`--zenoh-mode`) and an environment variable (`NULLGUARD_ZENOH_MODE`); flags override the
environment, which overrides the defaults. A variable of another command's field is ignored
(`nullguard demo` and compose hand one environment to several services); a flag of another
command is an error that says which commands take it (server/cli.py).

- Lists (`zenoh_connect`, `zenoh_listen`, `locked_joints`, `robots`) are lists: on the command
  line repeat the flag or separate the items by commas (`--zenoh-connect tcp/a:7447
  --zenoh-connect tcp/b:7447` = `--zenoh-connect tcp/a:7447,tcp/b:7447`; `''` for none); in
  the environment, comma-separated.
- `detector_config` is a nested model (`DetectorConfig`, validated field by field): a JSON
  object or the path of a JSON file, on the command line or in `NULLGUARD_DETECTOR_CONFIG`;
  or one field per variable, `NULLGUARD_DETECTOR_CONFIG__AUTO_RESET_S=0.3`.

Default transport: Zenoh peer mode on loopback, multicast scouting off, and fixed ports so
that the services of `nullguard demo` find each other without a router: each service listens
on its own port (`SERVICE_PORTS`) and connects to the others'. Tools (listen, bench) only
connect. Point every service at routers instead with `--zenoh-mode client --zenoh-connect
tcp/ROUTER:7447`.
"""

from __future__ import annotations

import argparse
import dataclasses
import difflib
import os
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal, TypeVar

from pydantic import BeforeValidator, Field, ValidationError, field_validator
from pydantic_core import from_json
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from .decision import DetectorConfig
from .errors import ConfigError

#: fixed loopback port per service in the default (router-less peer) setup
SERVICE_PORTS: dict[str, int] = {"sim": 7451, "detector": 7452, "dashboard": 7453}
LOOPBACK = "127.0.0.1"


def endpoint(port: int, host: str = LOOPBACK, scheme: str = "tcp") -> str:
    return f"{scheme}/{host}:{port}"


def split_list(text: str | None) -> list[str]:
    """'tcp/a:1, tcp/b:2' → ['tcp/a:1', 'tcp/b:2'] (empty string → [])."""
    return [e.strip() for e in (text or "").split(",") if e.strip()]


def whole_number(minimum: int) -> Callable[[str], int]:
    """An argparse `type`: a whole number ≥ `minimum` (worker counts, seeds, run counts)."""
    def parse(text: str) -> int:
        try:
            n = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
        if n < minimum:
            raise argparse.ArgumentTypeError(f"must be {minimum} or more, got {n}")
        return n

    parse.__name__ = f"whole number >= {minimum}"  # argparse names the type in its errors
    return parse


def _items(value: Any) -> Any:
    return split_list(value) if isinstance(value, str) else value


def _detector_config(value: Any) -> Any:
    """A JSON object's text or a JSON file's path → the object (pydantic validates it)."""
    if not isinstance(value, str):
        return value
    text = value.strip()
    if not text.startswith("{"):
        try:
            text = Path(text).read_text(encoding="utf-8")
        except OSError as exc:
            raise ValueError(f"not a JSON object and not a readable file: {exc}") from exc
    obj = from_json(text)
    if isinstance(obj, dict):  # a misspelt key would leave its setting at the default
        known = [f.name for f in dataclasses.fields(DetectorConfig)]
        unknown = [k for k in obj if k not in known]
        if unknown:
            near = {k: m[0] for k in unknown if (m := difflib.get_close_matches(k, known, 1))}
            raise ValueError(f"unknown key(s) {unknown}" + "".join(
                f"; {k!r}: did you mean {v!r}?" for k, v in near.items())
                + f" (the keys are {known})")
    return obj


def parse_detector_config(text: str) -> DetectorConfig:
    """A DetectorConfig from a JSON object's text or a JSON file's path; ConfigError."""
    from pydantic import TypeAdapter

    try:
        return TypeAdapter(_DetectorConfig).validate_python(text)
    except ValidationError as exc:
        raise ConfigError(_explain(exc, "detector_config")) from exc


#: a list setting: a list, or (flags, environment) comma-separated text
Items = Annotated[list[str], NoDecode, BeforeValidator(_items)]
_DetectorConfig = Annotated[DetectorConfig, NoDecode, BeforeValidator(_detector_config)]
ChunkText = "one key chunk (no / * $ ? #)"


def _chunk(what: str, v: str) -> str:
    if not v or any(c in v for c in "/*$?#"):
        raise ValueError(f"{what} must be {ChunkText}, got {v!r}")
    return v


def robot_id(v: str) -> str:
    """`v` if it is a valid robot id (one key chunk), else ValueError."""
    return _chunk("robot id", v)


class Settings(BaseSettings):
    """The bus: what every command that opens a Zenoh session takes. Env: `NULLGUARD_<FIELD>`;
    flag: `--<field>`."""

    model_config = SettingsConfigDict(env_prefix="NULLGUARD_", extra="forbid",
                                      env_nested_delimiter="__", validate_assignment=True)
    #: fields that are settings but not flags of this command
    NOT_FLAGS: ClassVar[frozenset[str]] = frozenset()

    zenoh_mode: Literal["peer", "client"] = Field(
        "peer", description="Zenoh mode: peer (default, no router) or client (of routers)")
    zenoh_connect: Items | None = Field(
        None, description="endpoints to connect to, e.g. tcp/127.0.0.1:7447 (default in peer "
        "mode: the other services' fixed loopback ports; '' for none)")
    zenoh_listen: Items | None = Field(
        None, description="endpoints to listen on (default in peer mode: this service's fixed "
        "loopback port; '' for none)")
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
        "robot-<robot_id>, detect detector, serve dashboard, record recorder, tools reader)")

    @field_validator("prefix")
    @classmethod
    def _prefix_ok(cls, v: str) -> str:
        v = v.strip("/")
        if not v or any(c in v for c in "*$?#"):
            raise ValueError(f"prefix must be a plain key expression, got {v!r}")
        return v

    # --- derived -----------------------------------------------------------------------------
    def listen_endpoints(self, service: str | None) -> list[str]:
        if self.zenoh_listen is not None:
            return list(self.zenoh_listen)
        if self.zenoh_mode == "peer" and service in SERVICE_PORTS:
            return [endpoint(SERVICE_PORTS[service], scheme=self.link_scheme)]
        return []

    def connect_endpoints(self, service: str | None) -> list[str]:
        if self.zenoh_connect is not None:
            return list(self.zenoh_connect)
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
            return f"robot-{getattr(self, 'robot_id', 'arm0')}"
        return {"detector": "detector", "dashboard": "dashboard", "recorder": "recorder"}.get(
            service or "", "reader")

    def to_env(self, fields: typing.Iterable[str] | None = None) -> dict[str, str]:
        """`NULLGUARD_*` variables that give another process these settings (those set, by
        default): the inverse of reading them."""
        values = self.model_dump(mode="json")
        env = {}
        for name in self.model_fields_set if fields is None else fields:
            v = values[name]
            if v is None:
                continue
            if isinstance(v, list):
                v = ",".join(v)
            elif isinstance(v, dict):
                v = from_json_text(v)
            elif isinstance(v, bool):
                v = str(v).lower()
            env[f"NULLGUARD_{name.upper()}"] = str(v)
        return env

    @classmethod
    def load(cls: type[S], **overrides: Any) -> S:
        """Settings from the environment with `overrides`; ConfigError on invalid values."""
        try:
            return cls(**overrides)
        except ValidationError as exc:
            raise ConfigError(_explain(exc)) from exc


S = TypeVar("S", bound=Settings)


def from_json_text(obj: Any) -> str:
    from pydantic_core import to_json

    return to_json(obj).decode()


class RobotSettings(Settings):
    """A command that speaks for one robot (sim serve, play, record, ros2-bridge)."""

    robot_id: str = Field("arm0", description="robot id: <prefix>/robot/<robot_id>/...")

    @field_validator("robot_id")
    @classmethod
    def _id_ok(cls, v: str) -> str:
        return robot_id(v)


class ModelSettings(Settings):
    """A command that builds a robot model from a preset or a URDF."""

    robot: str | None = Field(None, description="robot preset (iiwa, panda) or URDF path "
                              "(default iiwa)")
    ee_frame: str | None = Field(None, description="end-effector frame (with a URDF path)")
    locked_joints: Items = Field([], description="URDF joints to lock")


class DetectorConfigSettings(Settings):
    """A command that configures detectors."""

    detector_config: _DetectorConfig = Field(
        default_factory=DetectorConfig, description="DetectorConfig fields: a JSON object or "
        "a JSON file, e.g. '{\"auto_reset_s\": 0.3}' (env also "
        "NULLGUARD_DETECTOR_CONFIG__<FIELD>)")


def given_detector_config(text: str | None) -> DetectorConfig | None:
    """The DetectorConfig of a `--detector-config` flag's `text`, else of the environment
    (NULLGUARD_DETECTOR_CONFIG, NULLGUARD_DETECTOR_CONFIG__<FIELD>), else None (none given);
    ConfigError naming the bad field. For commands whose other flags are no Settings."""
    if text:
        return parse_detector_config(text)
    if any(k.startswith("NULLGUARD_DETECTOR_CONFIG") for k in os.environ):
        return DetectorConfigSettings.load().detector_config
    return None


class SimSettings(RobotSettings, ModelSettings):
    """`nullguard sim serve`."""

    scenario: str | None = Field(None, description="scenario to play: a shipped name, a .toml "
                                 "/ .yaml file, or random:SEED (one that fits any robot; "
                                 "default paper, random:0 for a --robot other than the iiwa)")
    rate: float = Field(1.0, gt=0, description="real-time factor (1.0 = real time)")
    loop: bool = Field(True, description="restart the scenario when it ends (--no-loop: the "
                       "arm stays at its end pose and its state keeps flowing; --max-steps "
                       "ends the run)")


class DetectorSettings(ModelSettings, DetectorConfigSettings):
    """`nullguard detect`."""

    robot: str | None = Field(None, description="robot preset (iiwa, panda) or URDF path: the "
                              "model of robots whose info query gets no answer")
    status_period: float = Field(1.0, gt=0, description="status period [s]")
    info_timeout: float = Field(2.0, gt=0, description="timeout of the info query [s]")
    late_after: float = Field(
        0.01, gt=0, description="a sample published later than this after its stamp [s] "
        "counts as late")
    lag_after: float = Field(
        0.05, gt=0, description="backlog [s] (latency above the lowest seen) that raises the "
        "lagging flag")
    robots: Items = Field(
        ["*"], description="the robots to watch: key expressions on the robot id, e.g. "
        "'cell1-*' or 'arm0,arm1' (a '*' inside an id is Zenoh's '$*')")
    detector_id: str | None = Field(
        None, description="this detector's id in the monitor tokens; of the detectors "
        "watching a robot the lowest id is active (default: <hostname>-<pid>)")
    state_dir: Path | None = Field(
        None, description="a folder where the detector keeps the collisions it latched, so "
        "that a latch survives its restart (default: none kept)")
    joint_prefix: str = Field(
        "", description="states may name the model's joints with this prefix (e.g. left_: "
        "left_joint1 is the model's joint1); names equal to the model's are taken as well")
    handover: float = Field(
        0.1, ge=0, description="a detector with a lower id that joins asks to take over "
        "this far [s of the robot's stream] ahead of its next sample; the active one hands "
        "over at that seq (or at its own next one if it is further)")

    @field_validator("detector_id")
    @classmethod
    def _detector_id_ok(cls, v: str | None) -> str | None:
        return v if v is None else _chunk("detector id", v)

    @field_validator("robots")
    @classmethod
    def _robots_ok(cls, v: list[str]) -> list[str]:
        from .lease import robot_patterns

        robot_patterns(",".join(v))  # ConfigError (a ValueError) says what is wrong
        return v


#: the dashboard takes every robot at full rate while it knows at most this many (server/hub.py);
#: 0: none, every robot is drawn from its detector's 40 Hz summaries (a 1 kHz robot taken at
#: full rate costs the dashboard about a third of a core, and its publishers their puts)
FULL_RATE_ROBOTS = 0
#: the 3D view's redraws per second at most (server/scene.py): each costs the dashboard 4-7 ms
#: (ViserUrdf.update_cfg) and the browser a WebGL frame (Viser renders on demand). Measured
#: with a page open on the 2-core machine (bench_browser --variants dpr --scene-hz 15 / 30,
#: two pairs): the dashboard 38.4 / 36.1 against 42.0 / 44.4 % of a core, the page's
#: stamp → screen p50 257 / 246 against 355 / 331 ms
SCENE_HZ = 15.0
#: the 3D view's triangles per arm (server/scene.py decimates the URDF's meshes towards it;
#: 0: all). A browser without a GPU draws in software (SwiftShader), where every triangle
#: costs the frame (bench_browser --variants viser --scene-faces N: the README's figures);
#: the page also caps the view's frames there (web/viser-fps.js)
SCENE_FACES = 3000


class DashboardSettings(Settings):
    """`nullguard serve`."""

    host: str = Field("127.0.0.1", description="address to bind (anything but loopback "
                      "requires a token)")
    port: int = Field(8000, ge=1, le=65535, description="HTTP port")
    viser_port: int = Field(8081, ge=1, le=65535, description="port of the 3D view (Viser)")
    token: str | None = Field(None, description="token the control endpoints require (no "
                              "default; needed when --host is not loopback)")
    full_rate_robots: int = Field(FULL_RATE_ROBOTS, ge=0, description="take every robot's "
                                  "1 kHz state and index while at most this many robots are "
                                  "known (0: never); the others are drawn from their "
                                  "detector's 40 Hz summaries")
    scene_hz: float = Field(SCENE_HZ, ge=1.0, le=60.0, description="the 3D view's redraws "
                            "per second at most (each costs the dashboard 4-7 ms and the "
                            "browser a WebGL frame)")
    scene_faces: int = Field(SCENE_FACES, ge=0, description="the 3D view's triangles per arm: "
                             "its meshes are simplified towards it, each part keeping 200 or "
                             "more (0: every triangle; a browser without a GPU draws each in "
                             "software)")
    full_rate_views: bool = Field(False, description="also take a robot's 1 kHz state and "
                                  "index while somebody views it (its page, the 3D view)")


#: the demo loops its scenario for a person watching: a collision alert releases itself 1 s
#: after the index falls back, so every collision of every loop shows up (the library's and
#: `nullguard detect`'s default stays latched until reset, as on an industrial arm)
DEMO_DETECTOR_CONFIG = DetectorConfig(auto_reset_s=1.0)


class DemoSettings(DashboardSettings, SimSettings, DetectorConfigSettings):
    """`nullguard demo`: the dashboard's, the simulator's and the detector config; each
    service listens on a port of its own (no --zenoh-listen)."""

    NOT_FLAGS: ClassVar[frozenset[str]] = frozenset({"zenoh_listen"})
    detector_config: _DetectorConfig = Field(
        DEMO_DETECTOR_CONFIG, description="DetectorConfig fields of the demo's detector: a "
        "JSON object or a JSON file (default: auto_reset_s 1.0, alerts release themselves)")


def _explain(exc: ValidationError, where: str = "settings") -> str:
    parts = [f"{'.'.join(map(str, e['loc'])) or where}: {e['msg']} (got {e.get('input')!r})"
             for e in exc.errors()]
    return "invalid settings: " + "; ".join(parts)


def flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def _is_list(annotation: Any) -> bool:
    """list[...], Annotated[list[...], ...] or a union with one of them."""
    origin = typing.get_origin(annotation)
    if origin is list:
        return True
    if origin is Annotated:
        return _is_list(typing.get_args(annotation)[0])
    return origin is not None and any(_is_list(a) for a in typing.get_args(annotation))


def _shown(value: Any) -> str:
    return ",".join(value) if isinstance(value, list) else repr(value)


def add_arguments(parser: argparse.ArgumentParser, cls: type[Settings] = Settings,
                  **defaults: Any) -> None:
    """Add one flag per field of `cls`. Unset flags are left to env/defaults."""
    group = parser.add_argument_group("settings (also NULLGUARD_<FIELD> env vars; lists: "
                                      "repeat the flag or separate by commas)")
    for name, info in cls.model_fields.items():
        if name in cls.NOT_FLAGS:
            continue
        default = defaults.get(name, info.get_default(call_default_factory=True))
        help_ = f"{info.description} [default: {_shown(default)}]"
        if info.annotation is bool:
            group.add_argument(flag(name), dest=name, action=argparse.BooleanOptionalAction,
                               default=argparse.SUPPRESS, help=help_)
        elif _is_list(info.annotation):
            group.add_argument(flag(name), dest=name, action="extend", type=split_list,
                               default=argparse.SUPPRESS, metavar=name.upper(), help=help_)
        else:
            group.add_argument(flag(name), dest=name, default=argparse.SUPPRESS,
                               metavar=name.upper(), help=help_)
    parser.set_defaults(_settings_cls=cls, _settings_defaults=defaults)


def from_args(args: argparse.Namespace) -> Settings:
    """The command's settings from env vars, its defaults, then the flags given."""
    cls: type[Settings] = getattr(args, "_settings_cls", Settings)
    given = {k: v for k, v in vars(args).items() if k in cls.model_fields}
    cmd_defaults = {k: v for k, v in (getattr(args, "_settings_defaults", None) or {}).items()
                    if k not in given and f"NULLGUARD_{k.upper()}" not in os.environ}
    return cls.load(**cmd_defaults, **given)


def add_command(subparsers: Any, name: str, func: Any, help: str, description: str = "",
                settings: type[Settings] | None = None, **kwargs: Any
                ) -> argparse.ArgumentParser:
    """A subcommand running `func(args)`, with the flags of `settings` (a Settings class)."""
    p = subparsers.add_parser(name, help=help, description=description or None, **kwargs)
    if settings is not None:
        add_arguments(p, settings)
    p.set_defaults(func=func)
    return p
