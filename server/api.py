"""REST API under `/api/`: robots, status, alerts, trace windows (JSON / CSV) and controls.

Reads take a robot's lock only to copy; Zenoh queries run in worker threads; control
endpoints (one per wire command, made by `_control`) validate their body (422 on
violation), check the token and publish exactly one `<prefix>/robot/<id>/cmd/<service>/<verb>`
message to a robot the dashboard has already seen. Each route documents every status it
can answer with (`responses=`), tests/test_openapi_contract.py checks that against the
running server.
"""

from __future__ import annotations

import asyncio
import csv
import functools
import io
import math
import time
from typing import Any
from xml.etree import ElementTree

import msgspec
import numpy as np
from fastapi import APIRouter, Depends, HTTPException, Query, Request, Response
from pydantic import ValidationError

from detector import wire

from .buffers import RobotFeed
from .hub import Unheard, ZenohHub
from .schemas import (
    BAD_JSON,
    CONTROL_BODIES,
    MISFIT,
    NO_ROBOT,
    UNAUTHORIZED,
    CommandAck,
    DashboardConfig,
    Detectability,
    Health,
    RobotDetail,
    RobotId,
    RobotStatus,
    RobotSummary,
    SceneBody,
    SceneSelection,
    SceneStats,
    StreamStats,
    Traces,
    WireObject,
    _Body,
    error,
)
from .security import require_token, rest_client

router = APIRouter(prefix="/api")
#: 503 of a command whose service is not on the bus (its liveliness token: server.hub)
UNHEARD = {503: error("no service of this robot takes this command on the bus (its simulator "
                      "or detector is not running, or not reachable), or the dashboard is "
                      "stopping: not sent")}
controls = APIRouter(prefix="/api/robots/{robot_id}/cmd", tags=["controls"],
                     dependencies=[Depends(require_token)],
                     responses={**BAD_JSON, **UNAUTHORIZED, **NO_ROBOT, **MISFIT, **UNHEARD})
#: 503 of a read whose data has not arrived yet (it comes within a second or so of a robot)
NOT_YET = {503: {**error("the robot has not sent what this needs yet; try again"),
                 "headers": {"Retry-After": {"schema": {"type": "integer"},
                                             "description": "seconds"}}}}


def not_yet(detail: str) -> HTTPException:
    return HTTPException(503, detail=detail, headers={"Retry-After": "1"})


def _hub(request: Request) -> ZenohHub:
    return request.app.state.hub


def _feed(request: Request, robot_id: str) -> RobotFeed:
    feed = _hub(request).feed(robot_id)
    if feed is None:
        raise HTTPException(404, detail=f"no robot {robot_id!r} seen on Zenoh; known: "
                                        f"{sorted(_hub(request).robots())}")
    return feed


def _json_safe(rows: np.ndarray) -> list[list[float | None]]:
    return [[None if math.isnan(x) else float(x) for x in row] for row in rows.tolist()]


def _summary(feed: RobotFeed) -> dict[str, Any]:
    with feed.lock:
        return {"id": feed.robot_id, "joint_names": list(feed.joint_names),
                "seconds_since_last_sample": (round(time.monotonic() - feed.last_seen, 3)
                                              if feed.last_seen else None),
                "received": dict(feed.received), "alerts": feed.alert_count,
                "has_info": feed.info is not None}


async def ensure_info(hub: ZenohHub, feed: RobotFeed, timeout_s: float = 2.0) -> None:
    """Fill `feed.info` (and `detector_info`) from the robot's queryables if still missing."""
    if feed.info is None:
        info = await asyncio.to_thread(hub.query_info, feed.robot_id, timeout_s)
        with feed.lock:
            feed.info = feed.info or info
    if feed.detector_info is None:
        det = await asyncio.to_thread(hub.query_info, feed.robot_id, timeout_s, True)
        with feed.lock:
            feed.detector_info = feed.detector_info or det


# -- reads -----------------------------------------------------------------------------------
#: the 200 of a CSV export
CSV = {"description": "CSV, one header row (NaN: empty cell). Columns and units: stamp [s, "
                      "Unix epoch], score (dimensionless), threshold (on the score), cond (of "
                      "the task Jacobian), null_dim, contact and collision (0 / 1), sequential "
                      "(dimensionless), latency_e2e_s [s], received [s, Unix epoch: when the "
                      "dashboard got it], then tau_ext_1.. and N_1.. [Nm] per joint in model "
                      "order and s_1.. [Nm] per null-space dimension; /history.csv gives each "
                      "column's _min and _max over its bucket",
       "content": {"text/csv": {"schema": {"type": "string"}}}}


@router.head("/health", include_in_schema=False)
def health_head() -> Response:
    """GET's answer without a body, for load balancers and `curl -I`."""
    return Response(media_type="application/json")


@router.get("/health", tags=["meta"], response_model=Health)
def health(request: Request) -> dict[str, Any]:
    hub = _hub(request)
    robots = hub.robots()
    errors = hub.decode_errors + sum(f.decode_errors for f in robots.values())
    return {"ok": True, "robots": sorted(robots), "decode_errors": errors}


@router.get("/config", tags=["meta"], response_model=DashboardConfig)
def config(request: Request) -> dict[str, Any]:
    """What the page needs to know: where Viser listens, whether controls need a token."""
    st = request.app.state
    return {"prefix": st.hub.prefix, "viser_port": st.viser_port,
            "auth_required": bool(st.token), "stream_rate_hz": st.broadcaster.rate_hz,
            "scene_robot": st.scene.robot_id if st.scene is not None else None,
            "click_to_push": bool(st.scene is not None and st.scene.click_to_push)}


@router.get("/robots", tags=["robots"], response_model=list[RobotSummary])
def list_robots(request: Request) -> list[dict[str, Any]]:
    return [_summary(feed) for _, feed in sorted(_hub(request).robots().items())]


@router.get("/robots/{robot_id}", tags=["robots"], response_model=RobotDetail,
            responses=NO_ROBOT)
async def robot_info(request: Request, robot_id: RobotId) -> dict[str, Any]:
    """The robot's `info` (from its queryable) and the detector's configuration."""
    feed = _feed(request, robot_id)
    await ensure_info(_hub(request), feed)
    with feed.lock:
        info, det = feed.info, feed.detector_info
    return {**_summary(feed), "info": info, "detector": det,
            "links": urdf_links((info or {}).get("urdf") or "")}


@functools.lru_cache(maxsize=16)
def urdf_links(urdf: str) -> list[str]:
    """Links a joint moves (its own, or one above it: a tool fixed to the last link too), in
    URDF order: where a collision can be injected. From the URDF's text (`info.urdf`)."""
    try:
        root = ElementTree.fromstring(urdf)
    except ElementTree.ParseError:
        return []
    parent: dict[str | None, tuple[str | None, bool]] = {}  # link → (parent link, moved)
    for joint in root.iter("joint"):
        child, up = joint.find("child"), joint.find("parent")
        if child is not None:
            parent[child.get("link")] = (None if up is None else up.get("link"),
                                         joint.get("type") != "fixed")

    def moves(link: str | None) -> bool:  # its joint, or one above it
        seen = set()
        while link in parent and link not in seen:  # (a malformed URDF may loop)
            seen.add(link)
            link, moved = parent[link]
            if moved:
                return True
        return False

    return [name for link in root.iter("link")
            if (name := link.get("name")) is not None and moves(name)]


@router.get("/robots/{robot_id}/detectability", tags=["robots"], response_model=Detectability,
            responses={**NO_ROBOT, **NOT_YET})
async def robot_detectability(request: Request, robot_id: RobotId) -> dict[str, Any]:
    """Per moving link and world axis x, y, z at the newest state: the share of a collision's
    joint torque that survives the null-space projection (`fractions`, 0..1), the null-space
    signal per newton (`gains_nm_per_n`) and the most visible direction."""
    _feed(request, robot_id)
    out = await asyncio.to_thread(request.app.state.detectability.current, robot_id)
    if out is None:
        raise not_yet(f"no model or no state for {robot_id!r} yet")
    return out


@router.get("/robots/{robot_id}/status", tags=["robots"], response_model=RobotStatus,
            responses=NO_ROBOT)
def robot_status(request: Request, robot_id: RobotId) -> dict[str, Any]:
    """Detector health (its `status` message) and the newest index flags and thresholds."""
    feed = _feed(request, robot_id)
    mon = request.app.state.monitor_watch.state(robot_id)
    with feed.lock:
        last = feed.last_index or {}
        return {"id": robot_id, "monitored": mon.monitored, "monitor_reason": mon.reason,
                "monitors": list(mon.monitors), "detector": feed.status,
                "stamp": last.get("stamp"),
                "score": last.get("score"), "threshold": last.get("threshold"),
                "flags": last.get("flags"), "latency": last.get("latency"),
                "active_alert": feed.active_alert, "cleared_by": feed.cleared_by,
                "collision_truth": (feed.last_truth or {}).get("collision"),
                "received": dict(feed.received)}


@router.get("/robots/{robot_id}/alerts", tags=["robots"], response_model=list[WireObject],
            responses=NO_ROBOT)
def robot_alerts(request: Request, robot_id: RobotId,
                 after: int = Query(0, ge=0, description="only alerts with ordinal > after"),
                 limit: int = Query(200, ge=1, le=2000)) -> list[dict[str, Any]]:
    feed = _feed(request, robot_id)
    with feed.lock:
        return feed.alerts_after(after)[-limit:]


@router.get("/robots/{robot_id}/audit", tags=["robots"], response_model=list[WireObject],
            responses=NO_ROBOT)
def robot_audit(request: Request, robot_id: RobotId,
                after: int = Query(0, ge=0, description="only entries with ordinal > after"),
                limit: int = Query(200, ge=1, le=2000)) -> list[dict[str, Any]]:
    """The `audit` messages of this robot's services: every command they received, who sent
    it, what it changed (each with its ordinal `n`)."""
    feed = _feed(request, robot_id)
    with feed.lock:
        return [a for a in feed.audits if a["n"] > after][-limit:]


def _window(feed: RobotFeed, seconds: float, max_points: int) -> tuple[list[str], np.ndarray]:
    with feed.lock:
        if feed.index is None or feed.layout is None:
            return [], np.empty((0, 0))
        rows = feed.index.window(seconds)
        columns = feed.layout.columns()
    if rows.shape[0] > max_points:
        rows = rows[np.linspace(0, rows.shape[0] - 1, max_points).astype(int)]
    return columns, rows


@router.get("/robots/{robot_id}/traces", tags=["robots"], response_model=Traces,
            responses=NO_ROBOT)
def robot_traces(request: Request, robot_id: RobotId,
                 seconds: float = Query(10.0, gt=0, le=600, allow_inf_nan=False),
                 max_points: int = Query(20_000, ge=2, le=600_000)) -> dict[str, Any]:
    """The last `seconds` of index samples at full rate (uniformly thinned past max_points),
    while the dashboard takes the robot's 1 kHz index (`nullguard serve --full-rate-robots`,
    `--full-rate-views`); its history at any rate is /history."""
    columns, rows = _window(_feed(request, robot_id), seconds, max_points)
    wanted = _hub(request).full_rate()
    full = "*" in wanted or robot_id in wanted
    note = None if len(rows) or full else (
        "the dashboard does not take this robot's 1 kHz index (nullguard serve "
        "--full-rate-robots N, or --full-rate-views while it is viewed); its history is "
        f"GET /api/robots/{robot_id}/history")
    return {"robot": robot_id, "columns": columns, "rows": _json_safe(rows), "full_rate": full,
            "note": note}


@router.get("/robots/{robot_id}/traces.csv", tags=["robots"], response_class=Response,
            responses={200: CSV, **NO_ROBOT})
def robot_traces_csv(request: Request, robot_id: RobotId,
                     seconds: float = Query(60.0, gt=0, le=600, allow_inf_nan=False)) -> Response:
    columns, rows = _window(_feed(request, robot_id), seconds, 10**7)
    return csv_response(columns, rows, f"nullguard_{robot_id}_traces.csv")


def csv_response(header: list[str], rows: np.ndarray, filename: str) -> Response:
    """A CSV download: the header, then each row's floats (shortest text that reads back to
    the same float), NaN as an empty cell. The rows are written by msgspec's JSON encoder
    (NaN → null), 5x faster than csv.writer with repr for 60 000 rows x 25 columns; JSON has
    no infinity, so rows holding one take the slow path."""
    buf = io.StringIO()
    csv.writer(buf).writerow(header)
    if rows.size and np.isinf(rows).any():
        text = "".join(",".join(["" if x != x else repr(x) for x in row]) + "\r\n"
                       for row in rows.tolist())
    elif rows.size:
        encoded = msgspec.json.encode(rows.tolist())[2:-2]  # b"[[a,b],[c,d]]" → b"a,b],[c,d"
        text = encoded.replace(b"],[", b"\r\n").replace(b"null", b"").decode() + "\r\n"
    else:
        text = ""
    return Response(buf.getvalue() + text, media_type="text/csv",
                    headers={"Content-Disposition": f'attachment; filename="{filename}"'})


@router.get("/stream/stats", tags=["meta"], response_model=StreamStats)
def stream_stats(request: Request) -> dict[str, Any]:
    return request.app.state.broadcaster.stats()


@router.get("/scene", tags=["meta"], response_model=SceneStats)
def scene_stats(request: Request) -> dict[str, Any]:
    """What the 3D view shows and how much its redraws cost."""
    scene = request.app.state.scene
    if scene is None:
        return {"enabled": False}
    return {"enabled": True, "robot": scene.robot_id, "frames": scene.frames,
            "viewers": len(scene.server.get_clients()) if scene.server else 0,
            "update_ms_mean": round(1e3 * scene.update_seconds / max(scene.frames, 1), 3)}


@router.put("/scene", tags=["meta"], response_model=SceneSelection, responses={
    **BAD_JSON, **NO_ROBOT, 409: error("the 3D view is disabled (nullguard serve --no-3d)")})
def select_scene_robot(request: Request, body: SceneBody) -> dict[str, Any]:
    """Show this robot in the 3D view."""
    _feed(request, body.robot)
    scene = request.app.state.scene
    if scene is None:
        raise HTTPException(409, detail="the 3D view is disabled")
    scene.select(body.robot)
    return {"robot": body.robot}


# -- controls: one endpoint per wire command, all made the same way -------------------------
def _send(request: Request, robot_id: str, body: _Body) -> CommandAck:
    feed = _feed(request, robot_id)
    with feed.lock:
        joints, urdf = feed.model_joint_names(), (feed.info or {}).get("urdf") or ""
        newest = feed.newest_index()
    misfits = body.misfits(joints, urdf_links(urdf),
                           None if newest is None else newest.threshold)
    if misfits:  # valid for some robot (its schema's), not for this one: a conflict
        raise HTTPException(409, detail="; ".join(f"{name}: {why}" for name, why in misfits))
    command, client = body.to_wire(), rest_client(request)
    with feed.lock:
        after = feed.audit_count
    try:
        key = _hub(request).publish_command(robot_id, command, client=client)
    except Unheard as exc:
        raise HTTPException(503, detail=str(exc)) from exc
    if isinstance(command, wire.Scenario):
        with feed.lock:
            feed.info = None  # names the old scenario: asked again within a second
    sent = msgspec.json.decode(wire.encode(command))
    # the service that acts on it answers with its audit: refused (a scenario file it cannot
    # read, ...) is a 409 with its reason, not a 200 the page would take for done
    name = type(command).KIND.removeprefix("cmd/")  # type: ignore[attr-defined]
    audit = feed.wait_audit(after, name, client, sent, body.AUDIT_WAIT_S)
    if audit is not None and audit.get("error"):
        raise HTTPException(409, detail=f"{audit.get('service')} refused it: {audit['error']}")
    return CommandAck(key=key, command=sent, applied=None if audit is None else True,
                      audit=audit)


def _control(body_cls: type[_Body]) -> None:
    """POST /api/robots/{robot_id}/cmd/<verb> for the wire command `body_cls.COMMAND`; a body
    that may be empty (`{}` is valid) may also be omitted or null."""
    verb = body_cls.COMMAND.KIND.rpartition("/")[2]  # type: ignore[attr-defined]
    try:
        body_cls.model_validate({})
        optional = True
    except ValidationError:
        optional = False

    def endpoint(request: Request, robot_id: str, body: Any = None) -> CommandAck:
        return _send(request, robot_id, body if body is not None else body_cls())

    endpoint.__annotations__ = {"request": Request, "robot_id": RobotId,
                                "body": (body_cls | None) if optional else body_cls,
                                "return": CommandAck}
    if not optional:
        endpoint.__defaults__ = ()
        endpoint.__kwdefaults__ = None
    endpoint.__name__ = verb
    controls.post(f"/{verb}", response_model=CommandAck, description=(
        f"{body_cls.__doc__}\n\nPublishes `<prefix>/robot/<id>/{body_cls.COMMAND.KIND}` "
        "(docs/wire.md)."))(endpoint)


for _body in CONTROL_BODIES:
    _control(_body)
