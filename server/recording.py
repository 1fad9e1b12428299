"""Recording from the dashboard: start / stop `nullguard record` for a robot, download it.

    POST   /api/robots/{id}/recording   start (token)        → {"name", "started"}
    DELETE /api/robots/{id}/recording   stop (token)         → {"name", "bytes", "messages"}
    GET    /api/robots/{id}/recording   this robot's recording, if any
    GET    /api/recordings              the MCAP files in the recordings folder
    GET    /api/recordings/{name}       download one

The recorder (`bridge.record.Recorder`) runs on the dashboard's own Zenoh session in a
thread of its own; files go to `DashboardOptions.record_dir` (no rosbag2 copy here).
"""

from __future__ import annotations

import re
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fastapi import APIRouter, Depends, HTTPException, Request
from fastapi.responses import FileResponse

from .security import require_token

router = APIRouter(prefix="/api", tags=["recording"])
_NAME = re.compile(r"^[A-Za-z0-9_.-]+\.mcap$")


@dataclass
class _Running:
    recorder: Any
    thread: threading.Thread
    stop: threading.Event
    started: float


class Recordings:
    """At most one running recorder per robot, writing into `folder`."""

    def __init__(self, session: Any, prefix: str, folder: Path):
        self.session, self.prefix, self.folder = session, prefix, Path(folder)
        self._running: dict[str, _Running] = {}
        self._lock = threading.Lock()

    def start(self, robot_id: str) -> dict[str, Any]:
        from bridge.record import Recorder
        from detector.errors import ConfigError
        from detector.settings import RobotSettings

        with self._lock:
            if robot_id in self._running:
                raise HTTPException(409, detail=f"robot {robot_id!r} is being recorded")
            self.folder.mkdir(parents=True, exist_ok=True)
            name = f"{robot_id}-{time.strftime('%Y%m%d-%H%M%S')}.mcap"
            try:
                settings = RobotSettings.load(prefix=self.prefix, robot_id=robot_id)
            except ConfigError as exc:
                raise HTTPException(422, detail=str(exc)) from None
            rec = Recorder(settings, self.folder / name, None, session=self.session)
            stop = threading.Event()
            th = threading.Thread(target=rec.run, args=(stop,), kwargs={"progress": False},
                                  name=f"record-{robot_id}", daemon=True)
            th.start()
            self._running[robot_id] = _Running(rec, th, stop, time.time())
        rec.ready.wait(5.0)
        return {"name": name, "started": True}

    def status(self, robot_id: str) -> dict[str, Any]:
        run = self._running.get(robot_id)
        if run is None:
            return {"recording": False}
        st = run.recorder.stats
        return {"recording": True, "name": run.recorder.out.name,
                "elapsed_s": round(time.time() - run.started, 1), "messages": st.messages,
                "bytes": run.recorder.out.stat().st_size if run.recorder.out.exists() else 0}

    def stop(self, robot_id: str) -> dict[str, Any]:
        with self._lock:
            run = self._running.pop(robot_id, None)
        if run is None:
            raise HTTPException(404, detail=f"robot {robot_id!r} is not being recorded")
        run.stop.set()
        run.thread.join(10)
        st = run.recorder.stats
        return {"name": run.recorder.out.name, "bytes": st.bytes, "messages": st.messages}

    def stop_all(self) -> None:
        for robot_id in list(self._running):
            self.stop(robot_id)

    def files(self) -> list[dict[str, Any]]:
        if not self.folder.is_dir():
            return []
        return [{"name": p.name, "bytes": p.stat().st_size}
                for p in sorted(self.folder.glob("*.mcap"))]


def _recordings(request: Request) -> Recordings:
    return request.app.state.recordings


@router.post("/robots/{robot_id}/recording", dependencies=[Depends(require_token)])
def start_recording(request: Request, robot_id: str) -> dict[str, Any]:
    return _recordings(request).start(robot_id)


@router.delete("/robots/{robot_id}/recording", dependencies=[Depends(require_token)])
def stop_recording(request: Request, robot_id: str) -> dict[str, Any]:
    return _recordings(request).stop(robot_id)


@router.get("/robots/{robot_id}/recording")
def recording_status(request: Request, robot_id: str) -> dict[str, Any]:
    return _recordings(request).status(robot_id)


@router.get("/recordings")
def list_recordings(request: Request) -> list[dict[str, Any]]:
    return _recordings(request).files()


@router.get("/recordings/{name}")
def download_recording(request: Request, name: str) -> FileResponse:
    rec = _recordings(request)
    path = rec.folder / name
    if not _NAME.match(name) or not path.is_file():
        raise HTTPException(404, detail=f"no recording {name!r}")
    return FileResponse(path, media_type="application/octet-stream", filename=name)
