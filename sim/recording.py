"""A finished simulation run: per-sample arrays plus JSON metadata, saved as one `.npz`.

Arrays (T samples, n joints), see `sim.engine.Sample` for the semantics of each:
t (T,) [s]; q, dq, tau_m (T, n) as the sensors report them (with error); tau_cmd (T, n) the
applied torque; tau_ext, tau_e, tau_c (T, n) [Nm] true; F_e (T, 6); F_c (T, 3); active (T,)
int (collision index or -1); contact_point (T, 3) world [m], NaN when none; q_true, dq_true,
q_des, tau_friction (T, n). `tau_m[k]` is the torque applied over the step k → k+1.

The `.npz` holds the arrays and a `metadata` entry: a JSON string (robot, urdf, ee_frame,
joint_names, scenario, seed, dt, collisions, ...). Loading needs no pickle.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from detector.errors import InputError

ARRAYS = ("t", "q", "dq", "tau_m", "tau_cmd", "tau_ext", "tau_e", "tau_c", "F_e", "F_c",
          "active", "contact_point", "q_true", "dq_true", "q_des", "tau_friction")


@dataclass(frozen=True)
class Recording:
    """Read-only arrays of one run and its metadata (see the module docstring)."""

    t: np.ndarray
    q: np.ndarray
    dq: np.ndarray
    tau_m: np.ndarray
    tau_cmd: np.ndarray
    tau_ext: np.ndarray
    tau_e: np.ndarray
    tau_c: np.ndarray
    F_e: np.ndarray
    F_c: np.ndarray
    active: np.ndarray
    contact_point: np.ndarray
    q_true: np.ndarray
    dq_true: np.ndarray
    q_des: np.ndarray
    tau_friction: np.ndarray
    metadata: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        T = self.t.shape[0]
        for name in ARRAYS:
            a = getattr(self, name)
            if a.shape[0] != T:
                raise InputError(f"recording array {name} has {a.shape[0]} samples, t has {T}")
            a.setflags(write=False)

    # convenience --------------------------------------------------------------------------------
    @property
    def n_samples(self) -> int:
        return int(self.t.shape[0])

    @property
    def dt(self) -> float:
        return float(self.metadata.get("dt", self.t[1] - self.t[0]))

    @property
    def joint_names(self) -> list[str]:
        return list(self.metadata.get("joint_names", []))

    @property
    def collisions(self) -> list[dict]:
        return list(self.metadata.get("collisions", []))

    def collision_intervals(self) -> list[tuple[float, float]]:
        """(start, end) [s] of every collision in the metadata, in list order."""
        return [(c["start"], c["start"] + c["duration"]) for c in self.collisions]

    def tracking_error(self) -> np.ndarray:
        """|q_des − q_true| per sample and joint, (T, n) [rad]."""
        return np.abs(self.q_des - self.q_true)

    # I/O ------------------------------------------------------------------------------------------
    @staticmethod
    def npz_path(path: str | Path) -> Path:
        """Where `save(path)` writes: `path` with `.npz` added unless it ends so. InputError
        for a path with no file name."""
        path = Path(path)
        if not path.name or path.name in (".", ".."):
            raise InputError(f"{str(path)!r} names no file: give one such as run.npz")
        return path if path.suffix == ".npz" else path.with_name(path.name + ".npz")

    def save(self, path: str | Path) -> Path:
        path = self.npz_path(path)
        arrays = {name: getattr(self, name) for name in ARRAYS}
        np.savez_compressed(path, metadata=np.array(json.dumps(self.metadata)), **arrays)
        return path

    @classmethod
    def load(cls, path: str | Path) -> Recording:
        arrays, meta = _read(path, ARRAYS)
        return cls(**arrays, metadata=meta)

    @staticmethod
    def load_metadata(path: str | Path) -> dict:
        """A recording's metadata alone (its arrays are not read)."""
        return _read(path, ())[1]

    @classmethod
    def from_samples(cls, samples: list, metadata: dict) -> Recording:
        """Stack `sim.engine.Sample`s into a recording."""
        arrays = {}
        for name in ARRAYS:
            arrays[name] = np.array([getattr(s, name) for s in samples])
        arrays["active"] = arrays["active"].astype(np.int64)
        return cls(**arrays, metadata=metadata)


def _read(path: str | Path, names: tuple[str, ...]) -> tuple[dict[str, np.ndarray], dict]:
    """The arrays `names` and the metadata of the recording at `path` (an .npz member is
    decompressed only when read); InputError if it is none."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"recording not found: {path}")
    with np.load(path, allow_pickle=False) as z:
        missing = [n for n in (*ARRAYS, "metadata") if n not in z.files]
        if missing:
            raise InputError(f"{path} is not a nullguard recording: missing {missing}")
        return {n: z[n] for n in names}, json.loads(str(z["metadata"]))
