"""Helpers for the pipeline tests and the benchmark: real processes, real Zenoh on loopback.

No test functions here (pytest collects the file and finds none). Everything is bounded:
every wait has a timeout, every process started is killed by its owner's teardown.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from detector import RobotModel, wire
from detector.settings import endpoint
from server.testing import free_port  # noqa: F401

REPO = Path(__file__).resolve().parents[1]


class Service:
    """A `nullguard ...` command in its own process; `stop()` sends SIGTERM then SIGKILL."""

    def __init__(self, args: Sequence[str], log_path: Path, env: dict | None = None):
        self.log_path = log_path
        self._log = open(log_path, "w")  # noqa: SIM115 - closed in stop()
        full_env = dict(os.environ, PYTHONUNBUFFERED="1", **(env or {}))
        full_env = {k: v for k, v in full_env.items() if not k.startswith("NULLGUARD_")}
        self.proc = subprocess.Popen([sys.executable, "-m", "server.cli", *args], cwd=REPO,
                                     stdout=self._log, stderr=subprocess.STDOUT, env=full_env)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, timeout: float = 10.0) -> int:
        """SIGTERM, wait; SIGKILL if it does not exit in `timeout`. Returns the exit code."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self._log.close()
        return self.proc.returncode

    def dump_stacks(self) -> None:
        """Have the process print every thread's Python stack into its log (faulthandler)."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGUSR1)
            time.sleep(1.0)

    def log(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text(errors="replace")


def detector_args(listen_port: int, connect: Sequence[str] = (), *extra: str) -> list[str]:
    return ["detect", "--zenoh-listen", endpoint(listen_port),
            "--zenoh-connect", ",".join(connect), "--no-zenoh-multicast", *extra]


def drain(sub, decode: Callable | None = None) -> list:
    out = []
    while (sample := sub.try_recv()) is not None:
        out.append(decode(sample) if decode else sample)
    return out


def wait_until(pred: Callable[[], object], timeout: float, step: float = 0.02,
               what: str = "condition") -> object:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(step)
    raise TimeoutError(f"timed out after {timeout:g} s waiting for {what}")


class Trajectory:
    """A smooth joint trajectory with exact dynamics: τ_m = M q̈ + C q̇ + g − τ_ext, where
    τ_ext = J_cᵀ F_c during the collision windows (a force ON the robot at a link)."""

    def __init__(self, model: RobotModel, T: int, dt: float = 1e-3,
                 collisions: Sequence[tuple[float, float, str, Sequence[float]]] = (),
                 seed: int = 0):
        rng = np.random.default_rng(seed)
        n = model.n
        t = np.arange(T) * dt
        mid = 0.5 * (model.lower + model.upper)
        amp = 0.15 * (model.upper - model.lower) * rng.uniform(0.3, 1.0, n)
        w = 2 * np.pi * rng.uniform(0.2, 0.6, n)
        ph = rng.uniform(0, 2 * np.pi, n)
        self.t = t
        self.q = mid + amp * np.sin(w * t[:, None] + ph)
        self.dq = amp * w * np.cos(w * t[:, None] + ph)
        ddq = -amp * w**2 * np.sin(w * t[:, None] + ph)
        self.tau = np.empty((T, n))
        for k in range(T):
            tau_ext = np.zeros(n)
            for t0, t1, link, force in collisions:
                if t0 <= t[k] < t1:
                    tau_ext += model.point_jacobian(self.q[k], link, (0, 0, 0)).T @ force
            self.tau[k] = model.inverse_dynamics(self.q[k], self.dq[k], ddq[k]) - tau_ext
        self.names = model.joint_names

    def state(self, k: int, stamp0: float, seq0: int = 0) -> wire.State:
        return wire.State(float(stamp0 + self.t[k]), seq0 + k, self.names, self.q[k].tolist(),
                          self.dq[k].tolist(), self.tau[k].tolist())


def pace(t_start: float, k: int, dt: float = 1e-3) -> None:
    """Sleep until t_start + k·dt (perf_counter clock); never busy-waits."""
    delay = t_start + k * dt - time.perf_counter()
    if delay > 0:
        time.sleep(delay)
