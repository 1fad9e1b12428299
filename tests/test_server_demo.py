"""`nullguard demo`: real sim + detector + dashboard processes, one URL, clean stop on SIGTERM.

The demo uses the embedded default (Zenoh peers on the fixed loopback ports of
`detector.settings.SERVICE_PORTS`, no router), so the test is skipped when one of those ports
is taken by something else.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from detector.settings import SERVICE_PORTS
from server.testing import free_port, wait_until


def _port_free(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def _children(pid: int) -> list[int]:
    out = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True).stdout
    return [int(x) for x in out.split()]


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state != "Z"


def test_demo_prints_one_url_and_stops_its_children():
    busy = [p for p in SERVICE_PORTS.values() if not _port_free(p)]
    if busy:
        pytest.skip(f"demo's fixed Zenoh ports in use: {busy}")
    port = free_port()
    children: list[int] = []
    env = {k: v for k, v in os.environ.items() if not k.startswith("NULLGUARD_")}
    demo = subprocess.Popen(
        [sys.executable, "-m", "server.cli", "demo", "--no-3d", "--port", str(port)],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        assert demo.stdout is not None
        url = demo.stdout.readline().strip()  # blocks until the dashboard answers
        assert url == f"http://127.0.0.1:{port}/"
        children = _children(demo.pid)
        assert len(children) == 3

        def flowing() -> bool:
            robots = httpx.get(f"{url}api/robots", timeout=2).json()
            return bool(robots) and robots[0]["received"].get("index", 0) > 200

        wait_until(flowing, 60, 0.5)  # sim -> detector -> dashboard over peer-to-peer Zenoh
        t0 = time.monotonic()
        demo.send_signal(signal.SIGTERM)
        time.sleep(0.2)
        demo.send_signal(signal.SIGINT)  # a second, impatient signal during the shutdown
        assert demo.wait(timeout=20) == 0
        assert time.monotonic() - t0 < 15
        rest = demo.stdout.read()
        assert "http" not in rest  # one URL, printed once
        wait_until(lambda: not any(_alive(c) for c in children), 5)
    finally:
        if demo.poll() is None:
            demo.kill()
            demo.wait()
        for pid in children:  # only if the demo failed to stop them itself
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)
