"""The collisions a detector latched, kept in a file so that a latch survives a restart of
the detector (a crash and its supervisor, systemd, `kill -9`): `nullguard detect
--state-dir DIR`.

A latched collision is held until someone releases it (`cmd/detector/clear`): that is what
a latch is for, somebody looks before the arm resumes. It lived in the detector's memory
only, so a detector restarted on its own (nobody to hand the robot over to) began with no
latch, no `end` alert and no audit: the collision was gone. With a state directory, the
active detector writes `latches-<prefix>.json` there (atomically, on each collision edge it
publishes: rare), and a detector that starts on a robot named there holds its collision as
one the bus was told of (`lease.Told`): at its takeover it carries the latch
(`lease.takeover_edges`), without announcing it again; a detector already active on the
robot tells the joining one what holds instead (its index snapshot).
"""

from __future__ import annotations

import json
import logging
import os
import tempfile
import threading
from pathlib import Path
from typing import Any

log = logging.getLogger("nullguard.detect")


class LatchStore:
    """robot id → the collision start it latched ({"seq", "stamp", "rule", "peak_score"})."""

    def __init__(self, directory: Path | str, prefix: str) -> None:
        self.path = Path(directory) / f"latches-{prefix}.json"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        self._latched = self._read()

    def _read(self) -> dict[str, dict[str, Any]]:
        try:
            data = json.loads(self.path.read_text())
        except FileNotFoundError:
            return {}
        except (OSError, ValueError) as exc:
            log.warning("latches: cannot read %s (%s): starting without its latches",
                        self.path, exc)
            return {}
        return {str(k): v for k, v in data.items() if isinstance(v, dict)} \
            if isinstance(data, dict) else {}

    def get(self, robot_id: str) -> dict[str, Any] | None:
        with self._lock:
            return self._latched.get(robot_id)

    def latched(self, robot_id: str, entry: dict[str, Any] | None) -> None:
        """The robot's collision latched (`entry`) or released (None); written at once."""
        with self._lock:
            if entry is None and robot_id not in self._latched:
                return
            if entry is None:
                del self._latched[robot_id]
            else:
                self._latched[robot_id] = entry
            text = json.dumps(self._latched, indent=1, sort_keys=True)
            try:
                fd, tmp = tempfile.mkstemp(dir=self.path.parent, prefix=".latches.")
                with os.fdopen(fd, "w") as f:
                    f.write(text)
                os.replace(tmp, self.path)
            except OSError as exc:
                log.warning("latches: cannot write %s (%s): a restart will not know the "
                            "latch of robot %s", self.path, exc, robot_id)
