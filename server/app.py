"""The dashboard's FastAPI application: lifespan wiring of Zenoh, the stream, the 3D view, the page.

`create_app(options)` builds an app whose lifespan opens the Zenoh session, subscribes to
every robot under `<prefix>/robot/*/...`, starts the WebSocket ticker and (optionally) the
Viser scene, and closes all of it at shutdown (unclosed sessions hang the process at exit).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import tempfile
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fastapi import FastAPI, Request, WebSocket
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import HTMLResponse, JSONResponse
from fastapi.staticfiles import StaticFiles
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import BaseRoute, Match, Mount
from starlette.types import Scope

from detector.settings import SCENE_FACES, SCENE_HZ

from .api import controls, ensure_info, router
from .detectability import LiveDetectability
from .fleet import MonitorTokens, fleet_router
from .history import router as history
from .hub import FULL_RATE_ROBOTS, ZenohHub
from .monitoring import MonitorWatch
from .recording import Recordings
from .recording import router as recordings_router
from .security import BodyGuard, check_bind, is_loopback
from .stream import Broadcaster

log = logging.getLogger(__name__)

WEB_DIR = Path(__file__).resolve().parent.parent / "web"


@dataclass(frozen=True)
class DashboardOptions:
    """Everything the app needs; `open_session` returns an open `zenoh.Session`."""

    open_session: Callable[[], Any]
    prefix: str = "nullguard"
    #: the session's certificate name (None: no credentials); commands carry it in their key
    identity: str | None = None
    host: str = "127.0.0.1"
    token: str | None = None
    viser_port: int | None = 8081  # None: no 3D view
    scene_hz: float = SCENE_HZ  # the 3D view's redraws per second at most (server/scene.py)
    scene_faces: int = SCENE_FACES  # the 3D view's triangles per arm, about (0: all)
    stream_rate_hz: float = 40.0
    #: every robot's 1 kHz state and index while at most this many robots are known (0:
    #: never); the others are drawn from their detector's summaries (server/hub.py)
    full_rate_robots: int = FULL_RATE_ROBOTS
    #: also the robots somebody views (their page's live stream, the 3D view)
    full_rate_views: bool = False
    web_dir: Path = WEB_DIR
    #: inject a push when a link is clicked in the 3D view (only without a token)
    click_to_push: bool = True
    #: where the Record button's MCAP files go (server/recording.py)
    record_dir: Path = Path(tempfile.gettempdir()) / "nullguard-recordings"
    #: a recording started from the page ends by itself after this long [s] or this size
    #: [bytes] (and when its disk is nearly full: bridge.record.MIN_FREE_BYTES)
    record_max_s: float = 3600.0
    record_max_bytes: int = 2 * 2**30


async def _fetch_infos(app: FastAPI) -> None:
    """Ask each newly seen robot for its `info` until it answers (worker threads)."""
    hub: ZenohHub = app.state.hub
    while True:
        for feed in list(hub.robots().values()):
            if feed.info is None or feed.detector_info is None:
                try:
                    await ensure_info(hub, feed, timeout_s=1.0)
                except Exception:
                    log.exception("info query for %s failed", feed.robot_id)
            scene = app.state.scene
            if scene is not None and feed.info is not None:
                await asyncio.to_thread(scene.offer, feed.robot_id, feed.info)
        await asyncio.sleep(1.0)


def _finite(value: Any) -> Any:
    """Replace NaN / inf (which JSON cannot carry) by their names, recursively."""
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    return value


async def _validation_error(_request: Request, exc: Exception) -> JSONResponse:
    """FastAPI's 422, but one that can echo a NaN the client sent."""
    assert isinstance(exc, RequestValidationError)
    return JSONResponse(status_code=422,
                        content={"detail": _finite(jsonable_encoder(exc.errors()))})


class _Site(Mount):
    """The page's static files at `/`, behind the API: a path that a route of the app knows
    is that route's, whatever the method (so a wrong method gets the route's 405 with its
    `Allow`, not the static files' 405 or 404)."""

    def __init__(self, directory: Path, routes: list[BaseRoute]) -> None:
        super().__init__("/", app=StaticFiles(directory=directory, html=True), name="web")
        self._routes = routes

    def matches(self, scope: Scope) -> tuple[Match, Scope]:
        if any(r is not self and r.matches(scope)[0] != Match.NONE for r in self._routes):
            return Match.NONE, {}
        return super().matches(scope)


_METHODS = ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS")


async def _method_not_allowed(request: Request, exc: Exception) -> JSONResponse:
    """405 with an `Allow` that lists every method of the path: Starlette's lists only those
    of the first route that matched (a path with GET, POST and DELETE has three routes)."""
    assert isinstance(exc, StarletteHTTPException)
    scope = request.scope
    allow = [m for m in _METHODS if any(
        not isinstance(r, Mount) and r.matches({**scope, "method": m})[0] == Match.FULL
        for r in request.app.routes)]
    return JSONResponse({"detail": exc.detail}, status_code=405,
                        headers={"Allow": ", ".join(allow) or (exc.headers or {}).get("Allow", "")})


def _without_auth(schema: dict[str, Any]) -> dict[str, Any]:
    """The document of a dashboard without a token: no endpoint needs one, none answers 401."""
    schema.get("components", {}).pop("securitySchemes", None)
    for item in schema.get("paths", {}).values():
        for operation in item.values():
            operation.pop("security", None)
            operation.get("responses", {}).pop("401", None)
    return schema


def create_app(options: DashboardOptions) -> FastAPI:
    check_bind(options.host, options.token)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        session = await asyncio.to_thread(options.open_session)
        hub = ZenohHub(session, options.prefix, identity=options.identity,
                       full_rate_robots=options.full_rate_robots,
                       full_rate_views=options.full_rate_views)
        app.state.hub = hub
        app.state.broadcaster = Broadcaster(hub, options.stream_rate_hz)
        app.state.scene = None
        app.state.detectability = LiveDetectability(hub)
        app.state.monitor_tokens = MonitorTokens(session, options.prefix)
        app.state.recordings = Recordings(session, options.prefix, options.record_dir,
                                          options.record_max_s, options.record_max_bytes)
        app.state.monitor_watch = MonitorWatch(hub, app.state.monitor_tokens, session,
                                               options.prefix)
        scene = None
        infos: asyncio.Task[None] | None = None
        try:
            if options.viser_port is not None:
                from .scene import ArmScene  # viser is heavy: import only when used

                scene = ArmScene(hub, host=options.host, port=options.viser_port,
                                 click_to_push=options.click_to_push and not options.token,
                                 detectability=app.state.detectability,
                                 display_hz=options.scene_hz,
                                 max_faces=options.scene_faces)
                await asyncio.to_thread(scene.start)
                app.state.scene = scene
                app.state.viser_port = scene.port  # the one it got: embed no other's view
            hub.start()
            app.state.monitor_tokens.start()
            app.state.monitor_watch.start()
            app.state.broadcaster.start()
            infos = asyncio.get_running_loop().create_task(_fetch_infos(app))
            yield
        finally:
            if infos is not None:
                infos.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await infos
            await asyncio.to_thread(app.state.recordings.stop_all)
            await app.state.broadcaster.stop()
            if scene is not None:
                await asyncio.to_thread(scene.stop)
            app.state.monitor_watch.stop()
            app.state.monitor_tokens.stop()
            hub.stop()
            await asyncio.to_thread(session.close)
            log.info("dashboard stopped; Zenoh session closed")

    app = FastAPI(title="nullguard dashboard", lifespan=lifespan,
                  description="Live body-collision detection: robots, traces, alerts and "
                              "simulator controls over Zenoh. Not in this document: the "
                              "WebSocket `/ws` (the live stream; its messages are described "
                              "in server/stream.py) and the page's static files.")
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(405, _method_not_allowed)
    app.state.token = options.token
    app.add_middleware(BodyGuard, token=options.token, loopback=is_loopback(options.host))
    app.state.viser_port = options.viser_port
    app.include_router(router)
    app.include_router(history)
    app.include_router(controls)
    app.include_router(fleet_router)
    app.include_router(recordings_router)

    @app.websocket("/ws")
    async def ws_endpoint(websocket: WebSocket) -> None:
        await app.state.broadcaster.serve(websocket)

    if options.viser_port is not None:
        @app.get("/3d/", include_in_schema=False)
        async def view3d() -> HTMLResponse:
            """The 3D view's page: Viser's client with its frame cap (server/scene.py)."""
            from .scene import client_page
            return HTMLResponse(client_page())

    if options.web_dir.is_dir():
        app.router.routes.append(_Site(options.web_dir, app.router.routes))
    if not options.token:
        document = app.openapi
        app.openapi = lambda: app.openapi_schema or _without_auth(document())  # type: ignore[method-assign]
    return app
