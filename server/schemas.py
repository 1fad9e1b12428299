"""Request bodies of the control endpoints, with physical bounds (violations give a 422).

Each body converts itself to the `cmd/<verb>` wire message of docs/contracts.md with
`to_command()`, so the JSON on Zenoh has exactly the agreed fields.
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

#: largest collision force the dashboard will ask the simulator for [N]
MAX_FORCE_N = 500.0
#: largest end-effector moment [Nm]
MAX_MOMENT_NM = 100.0
#: longest injected collision [s]
MAX_DURATION_S = 5.0
#: contact point offset from the link origin [m]
MAX_POINT_M = 0.5

Finite = Annotated[float, Field(allow_inf_nan=False)]
Vec3 = Annotated[list[Finite], Field(min_length=3, max_length=3)]
Link = Annotated[str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.\-]+$")]


class _Body(BaseModel):
    model_config = ConfigDict(extra="forbid")

    def to_command(self) -> dict[str, Any]:
        return self.model_dump()


class InjectBody(_Body):
    """A simulated body collision: `magnitude` newtons along `direction` (world frame) on
    `link` at `point` (link frame), for `duration` seconds with the given time profile."""

    link: Link = Field(examples=["lbr_iiwa_link_3"])
    point: Vec3 = Field(default=[0.0, 0.0, 0.0], description="contact point, link frame [m]")
    direction: Vec3 = Field(description="force direction, world frame (normalized here)",
                            examples=[[0.0, 1.0, 0.0]])
    magnitude: Finite = Field(gt=0.0, le=MAX_FORCE_N, description="force magnitude [N]")
    duration: Finite = Field(default=0.2, gt=0.0, le=MAX_DURATION_S, description="[s]")
    shape: Literal["rect", "ramp", "half_sine"] = "rect"

    @field_validator("point")
    @classmethod
    def _point_near_link(cls, v: list[float]) -> list[float]:
        if math.sqrt(sum(x * x for x in v)) > MAX_POINT_M:
            raise ValueError(f"contact point must lie within {MAX_POINT_M} m of the link origin")
        return v

    @field_validator("direction")
    @classmethod
    def _direction_nonzero(cls, v: list[float]) -> list[float]:
        norm = math.sqrt(sum(x * x for x in v))
        if norm < 1e-9:
            raise ValueError("direction must be a non-zero vector")
        return [x / norm for x in v]

    def to_command(self) -> dict[str, Any]:
        return {"link": self.link, "point": list(self.point),
                "force": [self.magnitude * x for x in self.direction],
                "duration": self.duration, "shape": self.shape}


class WrenchBody(_Body):
    """Task wrench on the end-effector: force [N] then moment [Nm], world-aligned."""

    wrench: list[Finite] = Field(min_length=6, max_length=6, examples=[[0, 0, -20, 0, 0, 0]])

    @field_validator("wrench")
    @classmethod
    def _bounded(cls, v: list[float]) -> list[float]:
        if any(abs(x) > MAX_FORCE_N for x in v[:3]):
            raise ValueError(f"force components must be within ±{MAX_FORCE_N} N")
        if any(abs(x) > MAX_MOMENT_NM for x in v[3:]):
            raise ValueError(f"moment components must be within ±{MAX_MOMENT_NM} Nm")
        return v


class ErrorBody(_Body):
    """Torque-sensor error level, in percent of the sensor's range."""

    percent: Finite = Field(ge=0.0, le=100.0)


class ScenarioBody(_Body):
    name: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.\-]+$",
                      examples=["paper"])
    loop: bool = False


class PauseBody(_Body):
    paused: bool


class ResetBody(_Body):
    pass


Positive = Annotated[float, Field(gt=0.0, le=1e4, allow_inf_nan=False)]


class ThresholdsBody(_Body):
    """Detector thresholds [Nm]: on the score, per row of N, per joint of the residual."""

    score: Positive | None = None
    rows: list[Positive] | None = Field(default=None, min_length=1, max_length=16)
    residual: list[Positive] | None = Field(default=None, min_length=1, max_length=16)

    @model_validator(mode="after")
    def _something_set(self) -> ThresholdsBody:
        if self.score is None and self.rows is None and self.residual is None:
            raise ValueError("give at least one of 'score', 'rows', 'residual'")
        return self

    def to_command(self) -> dict[str, Any]:
        return self.model_dump(exclude_none=True)


class ClearBody(_Body):
    pass


class SceneBody(_Body):
    robot: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.\-]+$")


class CommandAck(BaseModel):
    """What a control endpoint returns: where the command went and what it said."""

    key: str
    command: dict[str, Any]
