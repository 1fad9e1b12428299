"""The REST API's bodies and responses.

Control bodies carry the dashboard's physical bounds (violations give a 422) and build their
wire command (`COMMAND`, a `detector.wire` struct) with `to_wire()`: what goes on Zenoh is
that struct, encoded by detector.wire. Every bound is a JSON Schema constraint of the body
(pydantic `Field` constraints, so the schema in /openapi.json and the validation are one
thing); the two that pydantic cannot check by itself (a non-zero direction, at least one
threshold) are stated in the schema too (`contains`, `minProperties`) and checked by a
validator next to them. tests/test_openapi_contract.py holds the server to that schema.
Responses are pydantic models (OpenAPI documents them); a wire message inside a response is
its JSON object (docs/wire.md).
"""

from __future__ import annotations

import math
from typing import Annotated, Any, ClassVar, Literal

from fastapi import Path
from pydantic import BaseModel, ConfigDict, Field, StrictBool, field_validator, model_validator

from detector import wire

from .hub import ROBOT_ID

#: largest collision force the dashboard will ask the simulator for [N]
MAX_FORCE_N = 500.0
#: largest end-effector moment [Nm]
MAX_MOMENT_NM = 100.0
#: longest injected collision [s]
MAX_DURATION_S = 5.0
MIN_DURATION_S = 1e-3  # [s] one 1 kHz step: a shorter push is at most one step, unseen
#: largest contact point offset from the link origin, per link-frame axis [m]
MAX_POINT_M = 0.5

#: a JSON number (strict: no `false` or "1" read as one), finite (json.loads reads NaN too)
Finite = Annotated[float, Field(strict=True, allow_inf_nan=False)]
Vec3 = Annotated[list[Finite], Field(min_length=3, max_length=3)]
#: a name that is one Zenoh key chunk and a file name (links, scenarios, robot ids)
NAME_PATTERN = r"^[A-Za-z0-9_.\-]+$"
Name = Annotated[str, Field(min_length=1, max_length=64, pattern=NAME_PATTERN)]
Link = Name
#: the `{robot_id}` of every robot path: what the hub accepts as one (else 422)
RobotId = Annotated[str, Path(pattern=ROBOT_ID.pattern, examples=["arm0"],
                              description="robot id, one Zenoh key chunk: <prefix>/robot/<id>/...")]
Offset = Annotated[Finite, Field(ge=-MAX_POINT_M, le=MAX_POINT_M)]
Force = Annotated[Finite, Field(ge=-MAX_FORCE_N, le=MAX_FORCE_N)]
Moment = Annotated[Finite, Field(ge=-MAX_MOMENT_NM, le=MAX_MOMENT_NM)]


def _no_default(schema: dict[str, Any]) -> None:
    """A field that may be left out but not be null: no `default: null` in its schema."""
    schema.pop("default", None)


def omittable(**kw: Any) -> Any:
    """`Field` of an optional body member: absent means "unchanged", null is refused."""
    return Field(default=None, json_schema_extra=_no_default, **kw)


class _Body(BaseModel):
    model_config = ConfigDict(extra="forbid")
    #: the wire command this body builds (its verb is the endpoint's path)
    COMMAND: ClassVar[type[wire.Part]]
    #: how long the endpoint waits for the audit of its command [s]: the service that acts on
    #: it (a nullguard sim, a detector) answers within a step of its loop
    AUDIT_WAIT_S: ClassVar[float] = 2.0

    def to_wire(self) -> wire.Part:
        return self.COMMAND(**self.model_dump(exclude_none=True))

    def misfits(self, joints: list[str], links: list[str], in_force: Any = None
                ) -> list[tuple[str, str]]:
        """(field, why) for each field that does not fit this robot (its joint names, its
        movable links, each empty while unknown, and the detector's thresholds in force, a
        wire.Threshold or None): the endpoint answers 409 for them instead of sending a
        command that its service would refuse."""
        return []


class InjectBody(_Body):
    """A simulated body collision: `magnitude` newtons along `direction` (world frame) on
    `link` at `point` (link frame), for `duration` seconds with the given time profile."""

    COMMAND = wire.Inject

    link: Link = Field(examples=["lbr_iiwa_link_3"])
    point: tuple[Offset, Offset, Offset] = Field(
        default=(0.0, 0.0, 0.0),
        description=f"contact point, link frame [m], each coordinate within ±{MAX_POINT_M} m")
    direction: Vec3 = Field(
        description="force direction, world frame: any vector with a non-zero component "
        "(normalized here)", examples=[[0.0, 1.0, 0.0]],
        json_schema_extra={"contains": {"not": {"const": 0}}})
    magnitude: Finite = Field(gt=0.0, le=MAX_FORCE_N, description="force magnitude [N]")
    duration: Finite = Field(default=0.2, ge=MIN_DURATION_S, le=MAX_DURATION_S,
                             description="[s], at least one step of the 1 kHz simulator")
    shape: Literal["rect", "ramp", "half_sine"] = "rect"

    @field_validator("direction")
    @classmethod
    def _direction_nonzero(cls, v: list[float]) -> list[float]:
        """The schema's `contains: {not: {const: 0}}`; any such vector normalizes (scaled
        first: no underflow for 1e-300, no overflow for 1e308)."""
        scale = max(abs(x) for x in v)
        if scale == 0.0:
            raise ValueError("direction must have a non-zero component")
        u = [x / scale for x in v]
        norm = math.hypot(*u)
        return [x / norm for x in u]

    def misfits(self, joints: list[str], links: list[str], in_force: Any = None
                ) -> list[tuple[str, str]]:
        if links and self.link not in links:
            return [("link", f"no movable link {self.link!r} on this robot; links: {links}")]
        return []

    def to_wire(self) -> wire.Inject:
        return wire.Inject(link=self.link, point=list(self.point),
                           force=[self.magnitude * x for x in self.direction],
                           duration=self.duration, shape=self.shape)


class WrenchBody(_Body):
    """Task wrench on the end-effector: force [N] then moment [Nm], world-aligned."""

    COMMAND = wire.Wrench

    wrench: tuple[Force, Force, Force, Moment, Moment, Moment] = Field(
        description=f"fx, fy, fz within ±{MAX_FORCE_N:g} N, then mx, my, mz within "
        f"±{MAX_MOMENT_NM:g} Nm", examples=[[0, 0, -20, 0, 0, 0]])

    @field_validator("wrench", mode="before")
    @classmethod
    def _six(cls, v: Any) -> Any:
        # one error for a list of another length (pydantic gave one per missing item)
        if isinstance(v, list | tuple) and len(v) != 6:
            raise ValueError(f"give 6 values, fx, fy, fz [N] then mx, my, mz [Nm], got {len(v)}"
                             + (" (a force alone: add three zeros)" if len(v) == 3 else ""))
        return v

    def to_wire(self) -> wire.Wrench:
        return wire.Wrench(wrench=list(self.wrench))


class ErrorBody(_Body):
    """Torque-sensor error level, in percent of the sensor's range."""

    COMMAND = wire.ErrorLevel

    percent: Finite = Field(ge=0.0, le=100.0)


class ScenarioBody(_Body):
    """Load and play a scenario (`nullguard sim list`)."""

    COMMAND = wire.Scenario
    AUDIT_WAIT_S = 11.0  # the sim answers once it has loaded it (it waits up to 10 s)
    name: Annotated[str, Field(min_length=1, max_length=64,
                               pattern=r"^(?:[A-Za-z0-9_.\-]+|random:[0-9]{1,9})$")] = Field(
        examples=["paper", "random:4"],
        description="a shipped scenario, a scenario file the simulator can read (.toml, "
                    ".yaml), or random:SEED (one made for the simulated robot)")
    loop: StrictBool = Field(True, description="restart the scenario when it ends (the wire "
                                               "command's default)")

    def misfits(self, joints: list[str], links: list[str], in_force: Any = None
                ) -> list[tuple[str, str]]:
        """A name that is no shipped scenario, no random:SEED and no scenario file, or a shipped
        scenario written for another robot (links it pushes that this robot has not, or
        another number of joints). A file only the simulator can read, or random:SEED (made
        for the robot), it judges: its refusal comes back in its audit (a 409 too)."""
        from sim.scenario import list_scenarios, load_scenario

        shipped = list_scenarios()
        if self.name not in shipped and not self.name.startswith("random:") and \
                not self.name.lower().endswith((".toml", ".yaml", ".yml")):
            return [("name", f"unknown scenario {self.name!r}: give a shipped one {shipped}, "
                     "random:SEED, or a .toml / .yaml file the simulator can read")]
        if not links or self.name not in shipped:
            return []
        sc = load_scenario(self.name)
        pushed = sorted({c.link for c in sc.collisions} - set(links))
        waypoints = len(sc.trajectory.waypoints[0]) if sc.trajectory.kind == "joint" else None
        if pushed or (joints and waypoints is not None and waypoints != len(joints)):
            what = f"pushes {pushed}" if pushed else f"moves {waypoints} joints"
            return [("name", f"scenario {self.name!r} is {sc.robot.name}'s: it {what}, which "
                     f"this robot has not; random:SEED makes one for this robot")]
        return []


class PauseBody(_Body):
    """Pause or resume the simulation."""

    COMMAND = wire.Pause
    paused: StrictBool


class ResetBody(_Body):
    """Restart the scenario at t = 0."""

    COMMAND = wire.Reset


Positive = Annotated[Finite, Field(gt=0.0, le=1e4)]


class ThresholdsBody(_Body):
    """Detector thresholds: on the score, per row of N [Nm], per joint of the residual [Nm],
    on the sequential statistic (omitted: unchanged; one value applies to every joint). At
    least one of them."""

    # at least one member, none null: JSON Schema's minProperties (the validator below)
    model_config = ConfigDict(extra="forbid", json_schema_extra={"minProperties": 1})
    COMMAND = wire.Thresholds

    score: Positive = omittable()
    rows: list[Positive] = omittable(min_length=1, max_length=16)
    residual: list[Positive] = omittable(min_length=1, max_length=16)
    sequential: Positive = omittable()

    @model_validator(mode="after")
    def _something_set(self) -> ThresholdsBody:
        if not self.model_fields_set:
            raise ValueError("give at least one of 'score', 'rows', 'residual', 'sequential'")
        return self

    def misfits(self, joints: list[str], links: list[str], in_force: Any = None
                ) -> list[tuple[str, str]]:
        n = len(joints)
        out = [(name, f"{len(v)} values for a {n}-joint robot: give 1 (every joint) or {n}")
               for name, v in (("rows", self.rows), ("residual", self.residual))
               if n and v is not None and len(v) not in (1, n)]
        if self.sequential is not None and in_force is not None and in_force.sequential is None:
            out.append(("sequential", "the detector's rule has no sequential statistic (its "
                        "thresholds in force have none): set its rule to cusum, glr or combined"))
        return out


class ClearBody(_Body):
    """Release a latched collision (the detector then publishes its end)."""

    COMMAND = wire.Clear


#: every control endpoint's body, one per wire command the dashboard sends
CONTROL_BODIES: tuple[type[_Body], ...] = (InjectBody, WrenchBody, ErrorBody, ScenarioBody,
                                           PauseBody, ResetBody, ThresholdsBody, ClearBody)


class SceneBody(_Body):
    robot: Name


class Error(BaseModel):
    """An error other than a request validation error (those are 422 HTTPValidationError)."""

    detail: str


class CommandAck(BaseModel):
    """What a control endpoint returns: where the command went and what it said."""

    key: str = Field(description="<prefix>/robot/<id>/cmd/<service>/<verb>")
    command: dict[str, Any] = Field(description="the wire command as sent (docs/wire.md)")
    applied: bool | None = Field(description="true: the service that acts on it (the "
                                 "simulator, the robot's active detector) applied it, as its "
                                 "audit says; null: no audit came back in time (a refusal is "
                                 "a 409)")
    audit: dict[str, Any] | None = Field(description="that audit (docs/wire.md, \"audit\"), "
                                         "or null")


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
    cleared_by: WireObject | None = Field(
        None, description="the `audit` of the command that last released a latched collision "
        "(who: `identity`, `client`; when: `stamp`)")
    collision_truth: WireObject | None
    received: dict[str, int]


class Traces(BaseModel):
    robot: str
    columns: list[str]
    rows: list[list[float | None]]
    full_rate: bool = Field(description="whether the dashboard takes this robot's 1 kHz index "
                                        "now: without it the rows hold only what it took "
                                        "before (none, by default)")
    note: str | None = Field(None, description="why there are no rows, when that is known")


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


class HistoryWindow(BaseModel):
    """Min / max envelopes of every index column over [start, end] (null: no sample in the
    bin), with the alerts, threshold changes and ground-truth windows of the span."""

    robot: str
    start: float
    end: float
    span: list[float] = Field(min_length=2, max_length=2,
                              description="oldest and newest stamp held [s]")
    source: Literal["raw", "history"] = Field(
        description="raw: the full-rate ring; history: the decimated buckets")
    resolution_s: float
    t: list[float] = Field(description="first stamp of each bin [s]")
    min: dict[str, list[float | None]] = Field(description="per column, per bin")
    max: dict[str, list[float | None]] = Field(description="per column, per bin")
    alerts: list[WireObject]
    # pairs as lists, not tuples: schemathesis 4.32 misreads prefixItems in a response schema
    thresholds: list[Annotated[list[float | WireObject], Field(min_length=2, max_length=2)]] = (
        Field(description="[stamp, thresholds] each time those in force changed"))
    truth_windows: list[WireObject] = Field(description="ground-truth collision windows")


class FleetRow(BaseModel):
    id: str
    name: str | None
    monitored_by: str | None = Field(description="the active detector (null: none holds a "
                                     "token)")
    monitors: list[str]
    monitored: bool = Field(description="a detector is watching it now (false: NOT MONITORED, "
                            "as in /api/robots/{id}/status)")
    monitor_reason: str | None = Field(description="why it is not monitored (null: it is)")
    contact: bool | None = Field(description="the newest index's contact flag (null: no index "
                                 "for 1 s)")
    collision: bool | None = Field(description="a collision alert without its end, or the "
                                   "newest index's collision flag")
    score: float | None = Field(description="the newest index's score (null: no index for "
                                "1 s: a dead detector's last value is not shown)")
    threshold: float | None
    latency_s: float | None = Field(description="the newest index's stamp → index latency [s] "
                                    "(null as score)")
    latency_p99_s: float | None
    alerts: int
    age_s: float | None = Field(description="since the newest sample of any kind [s]")
    index_age_s: float | None = Field(description="since the newest index or summary [s]")


class Fleet(BaseModel):
    stamp: float
    robots: list[FleetRow]
    full_rate: list[str] = Field(description="the robots whose 1 kHz state and index the "
                                 "dashboard takes now (\"*\": every robot); the others are "
                                 "followed by their detector's 40 Hz summaries")


class RecordingStarted(BaseModel):
    name: str = Field(description="the MCAP file being written (GET /api/recordings/{name})")
    started: bool


class RecordingStopped(BaseModel):
    name: str
    bytes: int
    messages: int


class RecordingEnded(BaseModel):
    name: str
    reason: Literal["duration", "size", "disk", "error"] = Field(
        description="it ran for the dashboard's longest recording, reached its largest size, "
        "its disk was nearly full, or it failed (the dashboard's log says why)")
    bytes: int
    messages: int


class RecordingStatus(BaseModel):
    recording: bool = Field(description="whether a recording of this robot runs; the other "
                            "fields are those of the running one (null when none runs)")
    name: str | None = None
    elapsed_s: float | None = None
    messages: int | None = None
    bytes: int | None = None
    max_s: float | None = Field(None, description="when it will end by itself [s of elapsed_s]")
    max_bytes: int | None = Field(None, description="the size at which it will end by itself")
    ended: RecordingEnded | None = Field(None, description="the last recording of this robot, "
                                         "if it ended by itself (complete, downloadable)")


class RecordingDeleted(BaseModel):
    name: str
    bytes: int


class RecordingFile(BaseModel):
    name: str
    bytes: int


# -- documented error responses (OpenAPI `responses=`) ----------------------------------------
def error(description: str) -> dict[str, Any]:
    return {"model": Error, "description": description}


NO_ROBOT = {404: error("no robot with this id has been seen on Zenoh")}
TOO_BIG = {413: error("the body is over 64 KiB (a command is well under 1 KiB): refused "
                      "before it is read (server.security.BodyGuard)")}
BAD_JSON = {400: error("the body is not JSON text (e.g. not UTF-8)"), **TOO_BIG}
#: a control whose body is valid but does not fit the robot (its schema is every robot's)
MISFIT = {409: error("the command does not fit this robot (a link it does not have, a "
                     "per-joint list of neither 1 nor as many values as it has joints), or the "
                     "service that acts on it refused it, as its audit says (a scenario file "
                     "the simulator cannot read)")}
UNAUTHORIZED = {401: error("the dashboard was started with a token and the request does "
                           "not carry it (Authorization: Bearer, or X-Nullguard-Token)")}
