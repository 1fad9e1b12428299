"""The REST API's bodies and responses.

Control bodies carry the dashboard's physical bounds (violations give a 422) and build their
wire command (`COMMAND`, a `detector.wire` struct) with `to_wire()`: what goes on Zenoh is
that struct, encoded by detector.wire. Responses are pydantic models (OpenAPI documents
them); a wire message inside a response is its JSON object (docs/wire.md).
"""

from __future__ import annotations

import math
from typing import Annotated, Any, ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from detector import wire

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
    #: the wire command this body builds (its verb is the endpoint's path)
    COMMAND: ClassVar[type[wire.Part]]

    def to_wire(self) -> wire.Part:
        return self.COMMAND(**self.model_dump(exclude_none=True))


class InjectBody(_Body):
    """A simulated body collision: `magnitude` newtons along `direction` (world frame) on
    `link` at `point` (link frame), for `duration` seconds with the given time profile."""

    COMMAND = wire.Inject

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

    def to_wire(self) -> wire.Inject:
        return wire.Inject(link=self.link, point=list(self.point),
                           force=[self.magnitude * x for x in self.direction],
                           duration=self.duration, shape=self.shape)


class WrenchBody(_Body):
    """Task wrench on the end-effector: force [N] then moment [Nm], world-aligned."""

    COMMAND = wire.Wrench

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

    COMMAND = wire.ErrorLevel

    percent: Finite = Field(ge=0.0, le=100.0)


class ScenarioBody(_Body):
    """Load and play a scenario (`nullguard sim list`)."""

    COMMAND = wire.Scenario
    name: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.\-]+$",
                      examples=["paper"])
    loop: bool = False


class PauseBody(_Body):
    """Pause or resume the simulation."""

    COMMAND = wire.Pause
    paused: bool


class ResetBody(_Body):
    """Restart the scenario at t = 0."""

    COMMAND = wire.Reset


Positive = Annotated[float, Field(gt=0.0, le=1e4, allow_inf_nan=False)]


class ThresholdsBody(_Body):
    """Detector thresholds: on the score, per row of N [Nm], per joint of the residual [Nm],
    on the sequential statistic (omitted: unchanged; one value applies to every joint)."""

    COMMAND = wire.Thresholds

    score: Positive | None = None
    rows: list[Positive] | None = Field(default=None, min_length=1, max_length=16)
    residual: list[Positive] | None = Field(default=None, min_length=1, max_length=16)
    sequential: Positive | None = None

    @model_validator(mode="after")
    def _something_set(self) -> ThresholdsBody:
        if all(v is None for v in self.model_dump().values()):
            raise ValueError("give at least one of 'score', 'rows', 'residual', 'sequential'")
        return self


class ClearBody(_Body):
    """Release a latched collision (the detector then publishes its end)."""

    COMMAND = wire.Clear


#: every control endpoint's body, one per wire command the dashboard sends
CONTROL_BODIES: tuple[type[_Body], ...] = (InjectBody, WrenchBody, ErrorBody, ScenarioBody,
                                           PauseBody, ResetBody, ThresholdsBody, ClearBody)


class SceneBody(_Body):
    robot: str = Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.\-]+$")


class CommandAck(BaseModel):
    """What a control endpoint returns: where the command went and what it said."""

    key: str = Field(description="<prefix>/robot/<id>/cmd/<service>/<verb>")
    command: dict[str, Any] = Field(description="the wire command as sent (docs/wire.md)")


# -- responses of the reads ------------------------------------------------------------------
WireObject = dict[str, Any]  # a detector.wire message as its JSON object


class Health(BaseModel):
    ok: bool
    robots: list[str]
    decode_errors: int = Field(description="samples dropped as undecodable")


class DashboardConfig(BaseModel):
    prefix: str
    viser_port: int | None = Field(description="port of the 3D view (null: disabled)")
    auth_required: bool
    stream_rate_hz: float
    scene_robot: str | None
    click_to_push: bool


class RobotSummary(BaseModel):
    id: str
    joint_names: list[str]
    seconds_since_last_sample: float | None
    received: dict[str, int] = Field(description="messages received per topic")
    alerts: int
    has_info: bool


class RobotDetail(RobotSummary):
    info: WireObject | None = Field(description="the robot's `info` message")
    detector: WireObject | None = Field(description="the detector's `detector_info` message")
    links: list[str] = Field(description="links moved by a joint (where pushes can go)")


class RobotStatus(BaseModel):
    id: str
    monitored: bool = Field(description="a detector holds this robot's monitor token and, "
                            "while its state flows, its index flows too (false: NOT MONITORED)")
    monitor_reason: str | None = Field(description="why it is not monitored (null: it is)")
    monitors: list[str] = Field(description="ids of the detectors holding its monitor token")
    detector: WireObject | None = Field(description="the detector's newest `status` message")
    stamp: float | None
    score: float | None
    threshold: WireObject | None
    flags: WireObject | None
    latency: WireObject | None
    active_alert: WireObject | None
    collision_truth: WireObject | None
    received: dict[str, int]


class Traces(BaseModel):
    robot: str
    columns: list[str]
    rows: list[list[float | None]]


class SceneStats(BaseModel):
    enabled: bool
    robot: str | None = None
    frames: int | None = None
    viewers: int | None = None
    update_ms_mean: float | None = None


class SceneSelection(BaseModel):
    robot: str


class Detectability(BaseModel):
    """Per moving link and world axis x, y, z at the newest state (detector.detectability_map):
    the share of a collision's joint torque that survives the null-space projection."""

    links: list[str]
    point: list[float] = Field(description="contact point in each link's frame [m]")
    axes: list[str]
    fractions: list[list[float]] = Field(description="per link, per axis: 0..1")
    gains_nm_per_n: list[list[float]] = Field(description="null-space signal per newton")
    best_directions: list[list[float]] = Field(description="most visible unit direction")
    best_gains_nm_per_n: list[float]
    null_dim: int
    task_dims: str | list[int] | None
    stamp: float | None = Field(description="stamp of the state it was computed at [s]")
    link_origins_world: list[list[float]] = Field(description="link origins, world [m]")


class StreamStats(BaseModel):
    clients: int
    rate_hz: float
    ticks: int
    tick_ms_mean: float
    frames_sent: int
    frames_skipped: int
    frames_held_for_ack: int = Field(0, description="frames that waited for a page's ack")
    alerts_sent: int
    latency: dict[str, dict[str, dict[str, Any]]] = Field(
        default_factory=dict, description="per watched robot, per stage (sim_to_detector, "
        "detector_to_dashboard, dashboard_hold): p50_ms, p99_ms, max_ms, n over ~10 s")
    pages: list[dict[str, Any]] = Field(
        default_factory=list, description="what each page measured: robot, stages "
        "(dashboard_to_browser, browser_draw, total = stamp → on screen, ...), frames, at")
