"""Recording from the dashboard: start / stop `nullguard record` for a robot, download it.

    POST   /api/robots/{id}/recording   start (token)        → {"name", "started"}
    DELETE /api/robots/{id}/recording   stop (token)         → {"name", "bytes", "messages"}
    GET    /api/robots/{id}/recording   this robot's running recording, or the last one if
                                        it ended by itself
    GET    /api/recordings              the MCAP files in the recordings folder
    GET    /api/recordings/{name}       download one (409 while it is being written)
    DELETE /api/recordings/{name}       delete one (token; 409 while it is being written)

The recorder (`bridge.record.Recorder`) runs on the dashboard's own Zenoh session in a
thread of its own; files go to `DashboardOptions.record_dir` (no rosbag2 copy here). A
recording ends by itself after `record_max_s` or at `record_max_bytes`, and when its disk
has less than `bridge.record.MIN_FREE_BYTES` free: a forgotten Record button does not fill
the disk, and the file stays a complete MCAP.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fastapi import APIRouter, Depends, HTTPException, Request
from fastapi import Path as PathParam
from fastapi.responses import FileResponse

from .api import _feed
from .schemas import (
    NO_ROBOT,
    TOO_BIG,
    UNAUTHORIZED,
    RecordingDeleted,
    RecordingFile,
    RecordingStarted,
    RecordingStatus,
    RecordingStopped,
    RobotId,
    error,
)
from .security import require_token

log = logging.getLogger("nullguard.recording")
router = APIRouter(prefix="/api", tags=["recording"])
_NAME = r"^[A-Za-z0-9_.-]+\.mcap$"
STOP_WAIT_S = 5.0


@dataclass
class _Running:
    recorder: Any
    thread: threading.Thread
    stop: threading.Event
    started: float


class Recordings:
    """At most one running recorder per robot, writing into `folder`."""

    def __init__(self, session: Any, prefix: str, folder: Path, max_s: float = 3600.0,
                 max_bytes: int = 2 * 2**30):
        self.session, self.prefix, self.folder = session, prefix, Path(folder)
        self.max_s, self.max_bytes = float(max_s), int(max_bytes)
        self._running: dict[str, _Running] = {}
        self._ended: dict[str, dict[str, Any]] = {}  # robot → its last self-ended recording
        #: file name → its recorder's thread, alive until the file is complete (a stopped
        #: recorder still writes what it had received, then the MCAP summary)
        self._writers: dict[str, threading.Thread] = {}
        self._lock = threading.Lock()

    def start(self, robot_id: str) -> dict[str, Any]:
        from bridge.record import MIN_FREE_BYTES, Recorder
        from detector.settings import RobotSettings

        with self._lock:
            if robot_id in self._running:
                raise HTTPException(409, detail=f"robot {robot_id!r} is being recorded")
            self.folder.mkdir(parents=True, exist_ok=True)
            stem = f"{robot_id}-{time.strftime('%Y%m%d-%H%M%S')}"
            name, k = f"{stem}.mcap", 1
            while (self.folder / name).exists() or name in self._writers:  # same second
                name, k = f"{stem}-{k}.mcap", k + 1
            # the id matched the API's RobotId pattern, which Settings accepts
            settings = RobotSettings.load(prefix=self.prefix, robot_id=robot_id)
            rec = Recorder(settings, self.folder / name, None, session=self.session)
            stop = threading.Event()
            th = threading.Thread(target=rec.run, args=(stop, self.max_s), kwargs={
                "progress": False, "max_bytes": self.max_bytes,
                "min_free_bytes": MIN_FREE_BYTES}, name=f"record-{robot_id}", daemon=True)
            th.start()
            self._running[robot_id] = _Running(rec, th, stop, time.time())
            self._writers[name] = th
            self._ended.pop(robot_id, None)
        rec.ready.wait(5.0)
        log.info("robot %s: recording to %s (ends by itself after %g s or %.0f MB)", robot_id,
                 self.folder / name, self.max_s, self.max_bytes / 1e6)
        return {"name": name, "started": True}

    def status(self, robot_id: str) -> dict[str, Any]:
        with self._lock:
            run = self._running.get(robot_id)
            if run is not None and not run.thread.is_alive():  # it ended by itself
                del self._running[robot_id]
                st = run.recorder.stats
                reason = run.recorder.ended  # "stopped" here: its thread failed
                self._ended[robot_id] = {"name": run.recorder.out.name, "bytes": st.bytes,
                                         "messages": st.messages, "reason": reason if reason
                                         in ("duration", "size", "disk") else "error"}
                log.info("robot %s: recording %s ended by itself (%s)", robot_id,
                         run.recorder.out.name, self._ended[robot_id]["reason"])
                run = None
        if run is None:
            return {"recording": False, "ended": self._ended.get(robot_id)}
        st = run.recorder.stats
        return {"recording": True, "name": run.recorder.out.name,
                "elapsed_s": round(time.time() - run.started, 1), "messages": st.messages,
                "bytes": run.recorder.out.stat().st_size if run.recorder.out.exists() else 0,
                "max_s": self.max_s, "max_bytes": self.max_bytes}

    def stop(self, robot_id: str) -> dict[str, Any]:
        with self._lock:
            run = self._running.pop(robot_id, None)
        if run is None:
            raise HTTPException(404, detail=f"robot {robot_id!r} is not being recorded")
        run.stop.set()
        # it writes what it still holds, then the summary: on a loaded machine that can take
        # seconds; the answer does not wait past STOP_WAIT_S (the download is 409 until done)
        run.thread.join(STOP_WAIT_S)
        st = run.recorder.stats
        return {"name": run.recorder.out.name, "bytes": st.bytes, "messages": st.messages}

    def writing(self, name: str) -> bool:
        th = self._writers.get(name)
        return th is not None and th.is_alive()

    def stop_all(self) -> None:
        for robot_id in list(self._running):
            self.stop(robot_id)

    def delete(self, name: str) -> dict[str, Any]:
        path = self.folder / name
        with self._lock:
            if not path.is_file():
                raise HTTPException(404, detail=f"no recording {name!r}")
            if self.writing(name):
                raise HTTPException(409, detail=f"{name!r} is still being recorded: stop it "
                                                "first")
            size = path.stat().st_size
            path.unlink()
        log.info("deleted recording %s (%d bytes)", path, size)
        return {"name": name, "bytes": size}

    def files(self) -> list[dict[str, Any]]:
        if not self.folder.is_dir():
            return []
        return [{"name": p.name, "bytes": p.stat().st_size}
                for p in sorted(self.folder.glob("*.mcap"))]


def _recordings(request: Request) -> Recordings:
    return request.app.state.recordings


@router.post("/robots/{robot_id}/recording", dependencies=[Depends(require_token)],
             response_model=RecordingStarted, responses={
                 **TOO_BIG, **UNAUTHORIZED, **NO_ROBOT, 409: error("this robot is being recorded")})
def start_recording(request: Request, robot_id: RobotId) -> dict[str, Any]:
    """Start recording a robot the dashboard has seen (its state, index, alerts, ...)."""
    _feed(request, robot_id)
    return _recordings(request).start(robot_id)


@router.delete("/robots/{robot_id}/recording", dependencies=[Depends(require_token)],
               response_model=RecordingStopped, responses={
                   **UNAUTHORIZED, 404: error("this robot is not being recorded")})
def stop_recording(request: Request, robot_id: RobotId) -> dict[str, Any]:
    """Stop the recording; `bytes` and `messages` are those written when it answers (within
    5 s): the file is complete once GET /api/recordings/{name} no longer answers 409."""
    return _recordings(request).stop(robot_id)


@router.get("/robots/{robot_id}/recording", response_model=RecordingStatus)
def recording_status(request: Request, robot_id: RobotId) -> dict[str, Any]:
    """This robot's running recording, or `recording: false` (the page polls this: a 404
    for the common case logged an error in the browser's console every time)."""
    return _recordings(request).status(robot_id)


@router.get("/recordings", response_model=list[RecordingFile])
def list_recordings(request: Request) -> list[dict[str, Any]]:
    return _recordings(request).files()


@router.get("/recordings/{name}", response_class=FileResponse, responses={
    200: {"description": "the MCAP file",
          "content": {"application/octet-stream": {"schema": {"type": "string",
                                                              "format": "binary"}}}},
    404: error("no such recording"),
    409: error("this recording is still being written (stop it first)")})
def download_recording(request: Request,
                       name: str = PathParam(pattern=_NAME, examples=["arm0-20260101-120000.mcap"])
                       ) -> FileResponse:
    rec = _recordings(request)
    path = rec.folder / name
    if not path.is_file():
        raise HTTPException(404, detail=f"no recording {name!r}")
    if rec.writing(name):  # its size changes while it is sent
        raise HTTPException(409, detail=f"{name!r} is still being recorded")
    return FileResponse(path, media_type="application/octet-stream", filename=name)


@router.delete("/recordings/{name}", dependencies=[Depends(require_token)],
               response_model=RecordingDeleted, responses={
                   **UNAUTHORIZED, 404: error("no such recording"),
                   409: error("this recording is still being written (stop it first)")})
def delete_recording(request: Request, name: str = PathParam(
        pattern=_NAME, examples=["arm0-20260101-120000.mcap"])) -> dict[str, Any]:
    """Delete a finished recording from the recordings folder."""
    return _recordings(request).delete(name)
