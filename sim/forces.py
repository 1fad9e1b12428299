"""External forces on the simulated arm: the end-effector wrench profile and body collisions.

Semantics (the same in the simulator, the ground truth and the tests):

- F_e(t) (6,) = (force [N], moment [Nm]), world-aligned, applied ON the robot at the origin
  of the end-effector frame: τ_e = J_e(q)ᵀ F_e with J_e = `RobotModel.frame_jacobian`.
- A collision applies the force `force` [N] (world axes) ON the robot at `point` [m], a point
  fixed in `link`'s URDF frame (not its centre of mass), during [start, start + duration):
  τ_c = J_c(q)ᵀ F_c with J_c = `RobotModel.point_jacobian(q, link, point)`.
- The value at sample time t_k is applied over the step t_k → t_k + dt.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from detector.errors import ConfigError

SHAPES = ("rect", "ramp", "half_sine")
_EPS = 1e-9  # [s]


class WrenchProfile:
    """F_e(t): a callable t [s] -> (6,) [N, Nm]; build with the classmethods."""

    def __init__(self, kind: str, fn):
        self.kind = kind
        self._fn = fn

    def __call__(self, t: float) -> np.ndarray:
        return self._fn(t)

    @classmethod
    def zero(cls) -> WrenchProfile:
        z = np.zeros(6)
        return cls("none", lambda _t: z.copy())

    @classmethod
    def constant(cls, wrench: object) -> WrenchProfile:
        w = _six(wrench, "wrench")
        return cls("constant", lambda _t: w.copy())

    @classmethod
    def sinusoid(cls, amplitude: object, period: object, phase: object = 0.0,
                 offset: object = 0.0) -> WrenchProfile:
        """Per axis: offset + amplitude · sin(2π t / period + phase); period 0 = constant 0."""
        A, P = _six(amplitude, "amplitude"), _six(period, "period")
        ph, off = _six(phase, "phase"), _six(offset, "offset")
        if np.any(P < 0):
            raise ConfigError(f"wrench.period must be >= 0, got {P.tolist()}")
        on = P > 0
        w = np.where(on, 2 * np.pi / np.where(on, P, 1.0), 0.0)
        A = np.where(on, A, 0.0)
        return cls("sinusoid", lambda t: off + A * np.sin(w * t + ph))

    @classmethod
    def piecewise(cls, times: object, values: object, interp: str = "linear") -> WrenchProfile:
        """Knots `times` (K,) [s] and `values` (K, 6); 'linear' or 'hold' (zero-order) between
        knots, the end values held outside."""
        t = np.asarray(times, dtype=float)
        V = np.asarray(values, dtype=float)
        if t.ndim != 1 or V.shape != (t.size, 6) or t.size < 1:
            raise ConfigError(f"wrench.times (K,) and wrench.values (K, 6) expected, got "
                              f"{t.shape} and {V.shape}")
        if np.any(np.diff(t) <= 0):
            raise ConfigError("wrench.times must increase strictly")
        if interp == "linear":
            return cls("piecewise", lambda tt: np.array([np.interp(tt, t, V[:, i])
                                                         for i in range(6)]))
        if interp == "hold":
            return cls("piecewise", lambda tt: V[max(int(np.searchsorted(t, tt, "right")) - 1,
                                                     0)].copy())
        raise ConfigError(f"wrench.interp must be 'linear' or 'hold', got {interp!r}")

    @classmethod
    def table(cls, path: str | Path, interp: str = "linear") -> WrenchProfile:
        """A CSV file of columns t, fx, fy, fz, mx, my, mz (SI units), one row per time; a
        first row that is not all numbers is its header (names are not checked)."""
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"wrench.file not found: {path}")
        with path.open(newline="") as f:
            rows = [r for r in csv.reader(f) if r and not r[0].startswith("#")]
        if rows and not all(_is_number(x) for x in rows[0]):
            rows = rows[1:]  # the header
        try:
            data = np.array([[float(x) for x in r] for r in rows])
        except ValueError as exc:
            raise ConfigError(f"wrench.file {path}: {exc}") from exc
        if data.ndim != 2 or data.shape[1] != 7:
            raise ConfigError(f"wrench.file {path}: need 7 columns t,fx,fy,fz,mx,my,mz")
        bad = np.argwhere(~np.isfinite(data))
        if bad.size:
            row, col = bad[0]
            name = ("t", "fx", "fy", "fz", "mx", "my", "mz")[col]
            raise ConfigError(f"wrench.file {path}: data row {row + 1}, column {name}: "
                              f"{data[row, col]} is not a finite number")
        prof = cls.piecewise(data[:, 0], data[:, 1:], interp)
        prof.kind = "table"
        return prof


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _six(x: Any, name: str) -> np.ndarray:
    a = np.broadcast_to(np.asarray(x, dtype=float), (6,)).copy() if np.ndim(x) == 0 else \
        np.asarray(x, dtype=float)
    if a.shape != (6,) or not np.all(np.isfinite(a)):
        raise ConfigError(f"wrench.{name} must be 6 finite numbers (fx fy fz mx my mz), got {x!r}")
    return a


@dataclass(frozen=True)
class Collision:
    """A body collision: `force` (3,) [N] world, ON the robot, at `point` (3,) [m] in `link`'s
    frame, from `start` [s] for `duration` [s].

    shape: 'rect' full force throughout; 'ramp' rises linearly from 0 to full force over the
    duration, then stops; 'half_sine' sin(π (t − start) / duration).
    """

    link: str
    point: tuple[float, float, float]
    force: tuple[float, float, float]
    start: float
    duration: float
    shape: str = "rect"

    def __post_init__(self) -> None:
        if self.shape not in SHAPES:
            raise ConfigError(f"collision.shape must be one of {SHAPES}, got {self.shape!r}")
        if not self.duration > 0:
            raise ConfigError(f"collision.duration must be > 0, got {self.duration}")

    def factor(self, t: float) -> float:
        """Shape factor in [0, 1] at time t [s]; 0 outside [start, start + duration)."""
        if not self.active(t):
            return 0.0
        s = max((t - self.start) / self.duration, 0.0)
        if self.shape == "rect":
            return 1.0
        if self.shape == "ramp":
            return s
        return float(np.sin(np.pi * s))

    def active(self, t: float) -> bool:
        """True during [start, start + duration); the edges are compared with a 1 ns margin
        so that sample times k·dt land on the intended side despite rounding."""
        return self.start - _EPS <= t < self.start + self.duration - _EPS

    def to_dict(self) -> dict:
        return {"link": self.link, "point": list(self.point), "force": list(self.force),
                "start": self.start, "duration": self.duration, "shape": self.shape}
