"""Scenarios as data: a TOML (or YAML) file validated by the pydantic schema below.

Shipped scenarios live in `sim/scenarios/<name>.toml` (`list_scenarios()`); any other file is
loaded by path. Unknown or malformed fields raise ConfigError naming the field, e.g.
``scenario paper.toml: trajectory.segment_s: Input should be greater than 0``. Every number
must be finite (TOML's `inf` and `nan` are rejected); a run has at least one step of `dt`,
and every collision starts at or before its last step and lasts at least one step (so that
it applies). Per-joint values take one number or one per joint (checked against the robot's
joint count when the simulation is built).

The file format, with an example and every field: docs/scenarios.md (its example is tested).
"""

from __future__ import annotations

import tomllib
from importlib import resources
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from detector.errors import ConfigError

PosFloat = Annotated[float, Field(gt=0)]
NonNeg = Annotated[float, Field(ge=0)]
Vec3 = tuple[float, float, float]
Vec6 = tuple[float, float, float, float, float, float]
Scalar6 = float | Vec6
_EPS = 1e-9  # [s], the margin with which sim.forces compares collision edges to sample times


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class RobotConfig(_Strict):
    name: str = "iiwa"
    urdf: str | None = None
    ee_frame: str | None = None
    locked_joints: tuple[str, ...] = ()


class TrajectoryConfig(_Strict):
    kind: Literal["joint", "cartesian"] = "joint"
    units: Literal["deg", "rad"] = "deg"
    waypoints: list[list[float]] = Field(min_length=1)
    start: list[float] | None = None
    orientation: Literal["keep", "free"] = "keep"
    relative: bool = False
    segment_s: PosFloat | None = 2.0
    times: list[float] | None = None
    via: Literal["stop", "smooth"] = "stop"

    @model_validator(mode="after")
    def _check(self) -> TrajectoryConfig:
        if self.kind == "cartesian":
            if self.start is None:
                raise ValueError("a cartesian trajectory needs `start` (joint configuration)")
            if any(len(w) != 3 for w in self.waypoints):
                raise ValueError("cartesian waypoints are [x, y, z] positions")
        elif len({len(w) for w in self.waypoints}) != 1:
            raise ValueError("joint waypoints must all have the same length")
        if self.times is None and self.segment_s is None:
            raise ValueError("give `segment_s` or `times`")
        if self.times is not None:
            expected = len(self.waypoints) + (self.kind == "cartesian")
            if len(self.times) != expected:
                raise ValueError(f"times needs {expected} entries, one per waypoint")
            if any(b <= a for a, b in zip(self.times, self.times[1:], strict=False)):
                raise ValueError(f"times must increase strictly, got {self.times}")
        return self


class WrenchConfig(_Strict):
    kind: Literal["none", "constant", "sinusoid", "piecewise", "table"] = "none"
    wrench: Vec6 | None = None
    amplitude: Scalar6 = 0.0
    period: Scalar6 = 0.0
    phase: Scalar6 = 0.0
    offset: Scalar6 = 0.0
    times: list[float] | None = None
    values: list[Vec6] | None = None
    interp: Literal["linear", "hold"] = "linear"
    file: str | None = None

    @model_validator(mode="after")
    def _check(self) -> WrenchConfig:
        need = {"constant": ("wrench",), "piecewise": ("times", "values"), "table": ("file",)}
        for name in need.get(self.kind, ()):
            if getattr(self, name) is None:
                raise ValueError(f"kind = {self.kind!r} needs `{name}`")
        if self.kind == "sinusoid":
            # sim.forces treats period 0 as "no sinusoid": an amplitude there would vanish
            amp = np.broadcast_to(np.asarray(self.amplitude, float), (6,))
            per = np.broadcast_to(np.asarray(self.period, float), (6,))
            if np.any(per < 0):
                raise ValueError(f"period must be >= 0 s, got {self.period}")
            bad = np.flatnonzero((per == 0) & (amp != 0))
            if bad.size:
                i = int(bad[0])
                raise ValueError(f"period must be > 0 s on every axis with an amplitude: axis "
                                 f"{i} has amplitude {amp[i]:g} and period 0")
        return self


class CollisionConfig(_Strict):
    link: str
    point: Vec3 = (0.0, 0.0, 0.0)
    force: Vec3
    start: NonNeg
    duration: PosFloat
    shape: Literal["rect", "ramp", "half_sine"] = "rect"


class SensorConfig(_Strict):
    error_percent: NonNeg = 0.0
    error_dist: Literal["uniform", "gaussian"] = "uniform"
    error_bandwidth_hz: NonNeg = 0.0
    torque_range: list[PosFloat] | None = None
    tau_bias: float | list[float] = 0.0
    tau_noise_std: NonNeg | list[NonNeg] = 0.0
    tau_quantum: NonNeg = 0.0
    encoder_quantum: NonNeg = 0.0
    velocity_noise_std: NonNeg = 0.0


class MismatchConfig(_Strict):
    mass_scale: Annotated[float, Field(gt=-1)] = 0.0
    inertia_scale: Annotated[float, Field(gt=-1)] = 0.0
    friction_viscous: NonNeg | list[NonNeg] = 0.0
    friction_coulomb: NonNeg | list[NonNeg] = 0.0


class ControllerConfig(_Strict):
    omega: PosFloat | list[PosFloat] = 250.0
    integral: bool = True


class Scenario(_Strict):
    """A complete, validated simulation scenario (see the module docstring for the format)."""

    name: str = "custom"
    description: str = ""
    duration_s: PosFloat
    dt: Annotated[float, Field(gt=0, le=0.01)] = 0.001
    robot: RobotConfig = RobotConfig()
    trajectory: TrajectoryConfig
    wrench: WrenchConfig = WrenchConfig()
    collisions: list[CollisionConfig] = []
    sensors: SensorConfig = SensorConfig()
    mismatch: MismatchConfig = MismatchConfig()
    controller: ControllerConfig = ControllerConfig()
    base_dir: str | None = Field(default=None, exclude=True)  # for relative `wrench.file`

    @model_validator(mode="after")
    def _check(self) -> Scenario:
        if self.duration_s < self.dt:
            raise ValueError(f"duration_s = {self.duration_s:g} s is shorter than one step "
                             f"(dt = {self.dt:g} s)")
        for i, c in enumerate(self.collisions):
            if c.duration < self.dt:
                raise ValueError(f"collisions.{i}.duration = {c.duration:g} s is shorter than "
                                 f"one step (dt = {self.dt:g} s): it would never apply")
            if c.shape != "rect" and c.duration < 2 * self.dt:
                raise ValueError(f"collisions.{i}.duration = {c.duration:g} s is shorter than "
                                 f"two steps (dt = {self.dt:g} s): a {c.shape!r} starts at 0 "
                                 "and would never apply")
            if not self.in_run(c.start):
                raise ValueError(f"collisions.{i}.start = {c.start:g} s is after the run's last "
                                 f"step at {self.last_step_s:g} s (duration_s = "
                                 f"{self.duration_s:g} s): it would never apply")
        return self

    @property
    def n_steps(self) -> int:
        """Samples in a run: at t = 0, dt, ..., (n_steps − 1)·dt."""
        return round(self.duration_s / self.dt)

    @property
    def last_step_s(self) -> float:
        """Time [s] of the run's last sample."""
        return (self.n_steps - 1) * self.dt

    def in_run(self, t: float) -> bool:
        """True if a collision starting at t [s] starts within the run (at or before its last
        sample, with sim.forces' 1 ns margin)."""
        return t <= self.last_step_s + _EPS

    def with_changes(self, **fields: object) -> Scenario:
        """A validated copy with top-level fields replaced (nested: pass whole dicts/models).

        A new `duration_s` without new `collisions` crops the scenario: the collisions that
        would start after the cropped run's last step are dropped (the others are kept,
        even if they end after it)."""
        data = self.model_dump()
        data.update({k: (v.model_dump() if isinstance(v, BaseModel) else v)
                     for k, v in fields.items()})
        if "duration_s" in fields and "collisions" not in fields:
            cropped = parse_scenario({**data, "collisions": []}, source=self.name)
            data["collisions"] = [c for c in data["collisions"] if cropped.in_run(c["start"])]
        return parse_scenario(data, source=self.name, base_dir=self.base_dir)


_TYPE_PARTS = ("float", "int", "str", "bool", "list", "tuple", "function-after", "literal",
               "constrained-")


def _format(exc: ValidationError, source: str) -> str:
    """One `field.path: message` per wrong field; pydantic's union-member parts
    (e.g. `float`, `tuple[float, ...]`) are dropped from the path. The checks of the
    scenario as a whole name their fields themselves."""
    lines: dict[str, str] = {}
    for err in exc.errors():
        parts = [str(x) for x in err["loc"]
                 if not (isinstance(x, str) and (x.startswith(_TYPE_PARTS) or "[" in x))]
        loc = ".".join(parts)
        if err["type"] == "extra_forbidden":
            msg = "unknown field"
        elif err["type"] == "value_error":  # our validators' own message, without "Value error, "
            msg = str(err.get("ctx", {}).get("error", err["msg"]))
        else:
            msg = err["msg"]
        lines.setdefault(loc, msg)
    return f"scenario {source}: " + "; ".join(f"{k}: {v}" if k else v for k, v in lines.items())


def _unique_keys_loader():
    """PyYAML's safe loader, refusing a key given twice in one mapping (it keeps the last one
    silently; TOML refuses them)."""
    import yaml

    class Loader(yaml.SafeLoader):
        def construct_mapping(self, node, deep=False):
            seen = set()
            for key_node, _ in node.value:
                key = self.construct_object(key_node, deep=True)
                if key in seen:
                    raise yaml.constructor.ConstructorError(
                        None, None, f"the key {key!r} is given twice", key_node.start_mark)
                seen.add(key)
            return super().construct_mapping(node, deep)

    return Loader


def parse_scenario(data: dict, source: str = "<dict>", base_dir: str | None = None) -> Scenario:
    """Validate a scenario dict; ConfigError names every wrong field."""
    if not isinstance(data, dict):
        raise ConfigError(f"scenario {source}: expected a table of fields, got {type(data)}")
    data = dict(data)
    data.pop("base_dir", None)
    try:
        sc = Scenario.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_format(exc, source)) from None
    rc = sc.robot
    if rc.urdf is not None:  # one robot, however the file names it: an absolute path (a
        # relative one is relative to the scenario file), named after it unless named
        path = Path(rc.urdf)
        if not path.is_absolute() and base_dir:
            path = Path(base_dir) / path
        rc = rc.model_copy(update={"urdf": str(path.resolve()), "name": rc.name if "name" in
                                   rc.model_fields_set else path.stem})
    return sc.model_copy(update={"base_dir": base_dir, "robot": rc})


def scenario_dir() -> Path:
    return Path(str(resources.files("sim") / "scenarios"))


def list_scenarios() -> list[str]:
    """Names of the scenarios shipped in sim/scenarios/."""
    return sorted(p.stem for p in scenario_dir().glob("*.toml"))


def robot_section(robot: str, ee_frame: str | None = None,
                  locked_joints: tuple[str, ...] | list[str] = ()) -> dict:
    """A scenario's [robot] table for a preset name or a URDF path (made absolute; its
    end-effector frame is then needed: ModelError without)."""
    from detector.robots import PRESETS, robot_spec

    if robot in PRESETS:
        return {"name": robot, "ee_frame": ee_frame, "locked_joints": list(locked_joints)}
    spec = robot_spec(robot, ee_frame, tuple(locked_joints))
    return {"name": spec.name, "urdf": spec.urdf, "ee_frame": spec.ee_frame,
            "locked_joints": list(spec.locked_joints)}


def load_scenario(name_or_path: str | Path, robot: str | None = None,
                  ee_frame: str | None = None,
                  locked_joints: tuple[str, ...] | list[str] = ()) -> Scenario:
    """A shipped scenario by name ('paper', 'free_motion'), a .toml / .yaml file by path, or
    `random:SEED`: `sim.generator.random_scenario(SEED)` for `robot` (a preset, default the
    iiwa, or a URDF path with its `ee_frame`), the one way to a scenario that fits any robot
    (the shipped ones are the iiwa's)."""
    if isinstance(name_or_path, str) and name_or_path.startswith("random:"):
        from .generator import random_scenario

        seed = name_or_path.partition(":")[2]
        if not seed.isdigit():
            raise ConfigError(f"scenario random:SEED needs an integer seed >= 0, got "
                              f"{name_or_path!r}")
        return random_scenario(int(seed), robot=robot or "iiwa", ee_frame=ee_frame,
                               locked_joints=tuple(locked_joints))
    path = Path(name_or_path)
    if not path.suffix and not path.exists():
        path = scenario_dir() / f"{name_or_path}.toml"
        if not path.is_file():
            raise ConfigError(f"unknown scenario {name_or_path!r}; shipped: {list_scenarios()}")
    if not path.is_file():
        raise ConfigError(f"scenario file not found: {path}")
    if path.suffix.lower() not in (".toml", ".yaml", ".yml"):
        raise ConfigError(f"scenario {path.name}: a scenario file is TOML (.toml) or YAML "
                          f"(.yaml, .yml), not {path.suffix or 'a file without an extension'}")
    text = path.read_text()
    try:
        if path.suffix.lower() in (".yaml", ".yml"):
            import yaml

            data = yaml.load(text, Loader=_unique_keys_loader())
        else:
            data = tomllib.loads(text)
    except (tomllib.TOMLDecodeError, ValueError) as exc:
        raise ConfigError(f"scenario {path.name}: cannot parse: {exc}") from exc
    except Exception as exc:  # yaml.YAMLError: several lines (what, where, the line itself)
        raise ConfigError(f"scenario {path.name}: cannot parse: {' '.join(str(exc).split())}"
                          ) from exc
    return parse_scenario(data, source=path.name, base_dir=str(path.parent.resolve()))
