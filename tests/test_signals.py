"""A service's stop on signals (`detector.cli.stop_on_signals`, used by `detect`, `sim
serve`, `listen` and the bridges): a burst of SIGINT / SIGTERM, as `timeout` or an impatient
user sends it, stops it as one signal does. The handler set the Event from inside the main
thread, which may hold the Event's lock at that moment (inside `wait`, or inside a first
signal's `set`): `nullguard detect` hung for good in one stop of five; and a signal after
the stop raised KeyboardInterrupt in the exit path."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CHILD = """
import time
from detector.cli import stop_on_signals
with stop_on_signals() as stop:
    print("ready", flush=True)
    while not stop.wait(0.0005):  # the main thread takes and drops the Event's lock
        pass
time.sleep(0.3)  # on the way out: a late signal lands here
print("stopped", flush=True)
"""


def _finish(proc: subprocess.Popen, timeout: float) -> tuple[str, str]:
    """(stdout, stderr) of `proc` once it has exited; killed if it has not within `timeout`."""
    try:
        return proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_a_burst_of_signals_stops_a_service_as_one_does():
    for _ in range(3):
        proc = subprocess.Popen([sys.executable, "-c", CHILD], stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True, cwd=ROOT)
        if proc.stdout.readline().strip() == "ready":
            for _ in range(30):
                proc.send_signal(signal.SIGINT)
            proc.send_signal(signal.SIGTERM)
            time.sleep(0.1)
            proc.send_signal(signal.SIGINT)
        out, err = _finish(proc, 10)
        assert proc.returncode == 0, err
        assert out.strip() == "stopped" and "Traceback" not in err, err


def test_ctrl_c_while_a_command_starts_gives_no_traceback(tmp_path):
    """Ctrl-C in the first second of a command, while it imports its stack (NumPy, Numba,
    Pinocchio, PyBullet...), printed a 40-line KeyboardInterrupt traceback."""
    proc = subprocess.Popen([sys.executable, "-m", "server.cli", "sim", "run", "--scenario",
                             "paper", "--out", str(tmp_path / "r.npz"), "-q"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    maps = Path(f"/proc/{proc.pid}/maps")
    deadline = time.monotonic() + 60
    # until it loads a compiled extension of the stack: inside `main`'s imports
    while proc.poll() is None and time.monotonic() < deadline and not any(
            lib in maps.read_text() for lib in ("numpy", "pinocchio", "pybullet")):
        time.sleep(0.005)
    proc.send_signal(signal.SIGINT)
    _out, err = _finish(proc, 30)
    assert proc.returncode == 130, err
    assert "Traceback" not in err, err
