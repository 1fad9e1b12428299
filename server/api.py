"""REST API under `/api/`: robots, status, alerts, trace windows (JSON / CSV) and controls.

Reads take a robot's lock only to copy; Zenoh queries run in worker threads; control
endpoints validate their body (422 on violation), check the token and publish exactly one
`<prefix>/robot/<id>/cmd/<verb>` message to a robot the dashboard has already seen.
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

import numpy as np
from fastapi import APIRouter, Depends, HTTPException, Query, Request, Response

from .buffers import RobotFeed
from .hub import ZenohHub
from .schemas import (
    ClearBody,
    CommandAck,
    ErrorBody,
    InjectBody,
    PauseBody,
    ResetBody,
    ScenarioBody,
    SceneBody,
    ThresholdsBody,
    WrenchBody,
    _Body,
)
from .security import require_token

router = APIRouter(prefix="/api")
controls = APIRouter(prefix="/api/robots/{robot_id}/cmd", tags=["controls"],
                     dependencies=[Depends(require_token)])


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
@router.get("/health", tags=["meta"])
def health(request: Request) -> dict[str, Any]:
    hub = _hub(request)
    robots = hub.robots()
    errors = hub.decode_errors + sum(f.decode_errors for f in robots.values())
    return {"ok": True, "robots": sorted(robots), "decode_errors": errors}


@router.get("/config", tags=["meta"])
def config(request: Request) -> dict[str, Any]:
    """What the page needs to know: where Viser listens, whether controls need a token."""
    st = request.app.state
    return {"prefix": st.hub.prefix, "viser_port": st.viser_port,
            "auth_required": bool(st.token), "stream_rate_hz": st.broadcaster.rate_hz,
            "scene_robot": st.scene.robot_id if st.scene is not None else None,
            "click_to_push": bool(st.scene is not None and st.scene.click_to_push)}


@router.get("/robots", tags=["robots"])
def list_robots(request: Request) -> list[dict[str, Any]]:
    return [_summary(feed) for _, feed in sorted(_hub(request).robots().items())]


@router.get("/robots/{robot_id}", tags=["robots"])
async def robot_info(request: Request, robot_id: str) -> dict[str, Any]:
    """The robot's `info` (from its queryable) and the detector's configuration."""
    feed = _feed(request, robot_id)
    await ensure_info(_hub(request), feed)
    with feed.lock:
        info, det = feed.info, feed.detector_info
    return {**_summary(feed), "info": info, "detector": det,
            "links": urdf_links((info or {}).get("urdf") or "")}


@functools.lru_cache(maxsize=16)
def urdf_links(path: str) -> list[str]:
    """Links moved by a joint, in URDF order (where a collision can be injected)."""
    try:
        root = ElementTree.parse(path).getroot()
    except (OSError, ElementTree.ParseError):
        return []
    moving = set()
    for joint in root.iter("joint"):
        child = joint.find("child")
        if child is not None and joint.get("type") != "fixed":
            moving.add(child.get("link"))
    return [name for link in root.iter("link")
            if (name := link.get("name")) is not None and name in moving]


@router.get("/robots/{robot_id}/detectability", tags=["robots"])
async def robot_detectability(request: Request, robot_id: str) -> dict[str, Any]:
    """Per moving link and world axis x, y, z at the newest state: the share of a collision's
    joint torque that survives the null-space projection (`fractions`, 0..1), the null-space
    signal per newton (`gains_nm_per_n`) and the most visible direction."""
    _feed(request, robot_id)
    out = await asyncio.to_thread(request.app.state.detectability.current, robot_id)
    if out is None:
        raise HTTPException(503, detail=f"no model or no state for {robot_id!r} yet")
    return out


@router.get("/robots/{robot_id}/status", tags=["robots"])
def robot_status(request: Request, robot_id: str) -> dict[str, Any]:
    """Detector health (its `status` message) and the newest index flags and thresholds."""
    feed = _feed(request, robot_id)
    with feed.lock:
        last = feed.last_index or {}
        return {"id": robot_id, "detector": feed.status, "stamp": last.get("stamp"),
                "score": last.get("score"), "threshold": last.get("threshold"),
                "flags": last.get("flags"), "latency": last.get("latency"),
                "active_alert": feed.active_alert,
                "collision_truth": (feed.last_truth or {}).get("collision"),
                "received": dict(feed.received)}


@router.get("/robots/{robot_id}/alerts", tags=["robots"])
def robot_alerts(request: Request, robot_id: str,
                 after: int = Query(0, ge=0, description="only alerts with ordinal > after"),
                 limit: int = Query(200, ge=1, le=2000)) -> list[dict[str, Any]]:
    feed = _feed(request, robot_id)
    with feed.lock:
        return feed.alerts_after(after)[-limit:]


def _window(feed: RobotFeed, seconds: float, max_points: int) -> tuple[list[str], np.ndarray]:
    with feed.lock:
        if feed.index is None or feed.layout is None:
            return [], np.empty((0, 0))
        rows = feed.index.window(seconds)
        columns = feed.layout.columns()
    if rows.shape[0] > max_points:
        rows = rows[np.linspace(0, rows.shape[0] - 1, max_points).astype(int)]
    return columns, rows


@router.get("/robots/{robot_id}/traces", tags=["robots"])
def robot_traces(request: Request, robot_id: str,
                 seconds: float = Query(10.0, gt=0, le=600),
                 max_points: int = Query(20_000, ge=2, le=600_000)) -> dict[str, Any]:
    """The last `seconds` of index samples at full rate (uniformly thinned past max_points)."""
    columns, rows = _window(_feed(request, robot_id), seconds, max_points)
    return {"robot": robot_id, "columns": columns, "rows": _json_safe(rows)}


@router.get("/robots/{robot_id}/traces.csv", tags=["robots"],
            response_class=Response, responses={200: {"content": {"text/csv": {}}}})
def robot_traces_csv(request: Request, robot_id: str,
                     seconds: float = Query(60.0, gt=0, le=600)) -> Response:
    columns, rows = _window(_feed(request, robot_id), seconds, 10**7)
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(columns)
    for row in rows.tolist():
        writer.writerow(["" if math.isnan(x) else repr(x) for x in row])
    return Response(buf.getvalue(), media_type="text/csv", headers={
        "Content-Disposition": f'attachment; filename="nullguard_{robot_id}_traces.csv"'})


@router.get("/stream/stats", tags=["meta"])
def stream_stats(request: Request) -> dict[str, Any]:
    return request.app.state.broadcaster.stats()


@router.get("/scene", tags=["meta"])
def scene_stats(request: Request) -> dict[str, Any]:
    """What the 3D view shows and how much its redraws cost."""
    scene = request.app.state.scene
    if scene is None:
        return {"enabled": False}
    return {"enabled": True, "robot": scene.robot_id, "frames": scene.frames,
            "viewers": len(scene.server.get_clients()) if scene.server else 0,
            "update_ms_mean": round(1e3 * scene.update_seconds / max(scene.frames, 1), 3)}


@router.put("/scene", tags=["meta"])
def select_scene_robot(request: Request, body: SceneBody) -> dict[str, Any]:
    """Show this robot in the 3D view."""
    _feed(request, body.robot)
    scene = request.app.state.scene
    if scene is None:
        raise HTTPException(503, detail="the 3D view is disabled")
    scene.select(body.robot)
    return {"robot": body.robot}


# -- controls --------------------------------------------------------------------------------
def _send(request: Request, robot_id: str, verb: str, body: _Body) -> CommandAck:
    _feed(request, robot_id)
    command = body.to_command()
    key = _hub(request).publish_command(robot_id, verb, command)
    return CommandAck(key=key, command=command)


@controls.post("/inject", response_model=CommandAck)
def inject(request: Request, robot_id: str, body: InjectBody) -> CommandAck:
    """Simulate a body collision (force = magnitude · direction / |direction|)."""
    return _send(request, robot_id, "inject", body)


@controls.post("/wrench", response_model=CommandAck)
def wrench(request: Request, robot_id: str, body: WrenchBody) -> CommandAck:
    """Set the end-effector task wrench."""
    return _send(request, robot_id, "wrench", body)


@controls.post("/error", response_model=CommandAck)
def error_level(request: Request, robot_id: str, body: ErrorBody) -> CommandAck:
    """Set the torque-sensor error level [% of range]."""
    return _send(request, robot_id, "error", body)


@controls.post("/scenario", response_model=CommandAck)
def scenario(request: Request, robot_id: str, body: ScenarioBody) -> CommandAck:
    return _send(request, robot_id, "scenario", body)


@controls.post("/pause", response_model=CommandAck)
def pause(request: Request, robot_id: str, body: PauseBody) -> CommandAck:
    return _send(request, robot_id, "pause", body)


@controls.post("/reset", response_model=CommandAck)
def reset(request: Request, robot_id: str, body: ResetBody | None = None) -> CommandAck:
    return _send(request, robot_id, "reset", body or ResetBody())


@controls.post("/thresholds", response_model=CommandAck)
def thresholds(request: Request, robot_id: str, body: ThresholdsBody) -> CommandAck:
    """Set the detector's thresholds [Nm] (the detector listens to this robot's cmd/)."""
    return _send(request, robot_id, "thresholds", body)


@controls.post("/clear", response_model=CommandAck)
def clear(request: Request, robot_id: str, body: ClearBody | None = None) -> CommandAck:
    """Release a latched collision alert (the detector then publishes its end)."""
    return _send(request, robot_id, "clear", body or ClearBody())
