"""Offline replay: run a Detector over recorded arrays, exactly as the live service would."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from .decision import BASE_RULES, Detector, DetectorConfig, Event
from .errors import InputError
from .model import RobotModel


@dataclass(frozen=True)
class Replay:
    """Per-sample outputs, arrays of length T. tau_ext, N: (T, n) [Nm]; s: (T, n) null-space
    coordinates, NaN-padded beyond `null_dim`; score, cond: (T,); ratios: (T, 3) statistic /
    threshold for the rules in `BASE_RULES` (score, rows, residual); contact, collision:
    (T,) bool; events: every alert edge in order."""

    t: np.ndarray
    tau_ext: np.ndarray
    N: np.ndarray
    s: np.ndarray
    score: np.ndarray
    ratios: np.ndarray
    ratio: np.ndarray
    contact: np.ndarray
    collision: np.ndarray
    cond: np.ndarray
    null_dim: np.ndarray
    events: tuple[Event, ...]
    config: DetectorConfig

    def ratio_of(self, rule: str) -> np.ndarray:
        """(T,) statistic / threshold of one base rule ('score', 'rows', 'residual')."""
        return self.ratios[:, BASE_RULES.index(rule)]


def replay(model: RobotModel, t: np.ndarray, q: np.ndarray, dq: np.ndarray, tau_m: np.ndarray,
           config: DetectorConfig | None = None, contact_task: np.ndarray | None = None,
           progress: bool = False) -> Replay:
    """Run a fresh Detector over t (T,) [s], q, q̇, τ_m (T, n); `contact_task` (T,) bool
    tells the switching rule when a contact task is expected."""
    t = np.asarray(t, dtype=float)
    q, dq, tau_m = (np.asarray(a, dtype=float) for a in (q, dq, tau_m))
    T, n = len(t), model.n
    for name, a in (("q", q), ("dq", dq), ("tau_m", tau_m)):
        if a.shape != (T, n):
            raise InputError(f"{name} must have shape ({T}, {n}), got {a.shape}")
    det = Detector(model, config)
    out = {k: np.zeros((T, n)) for k in ("tau_ext", "N")}
    s = np.full((T, n), np.nan)
    score, cond, ratio = np.zeros(T), np.zeros(T), np.zeros(T)
    ratios = np.zeros((T, len(BASE_RULES)))
    contact, collision = np.zeros(T, bool), np.zeros(T, bool)
    null_dim = np.zeros(T, int)
    events: list[Event] = []
    it: Iterable[int] = range(T)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc="replay", unit="sample", mininterval=0.5)
    for k in it:
        res = det.step(t[k], q[k], dq[k], tau_m[k],
                       None if contact_task is None else bool(contact_task[k]))
        out["tau_ext"][k], out["N"][k] = res.tau_ext, res.N
        s[k, : res.null_dim] = res.s
        score[k], cond[k], ratio[k] = res.score, res.cond, res.ratio
        ratios[k] = res.ratios
        contact[k], collision[k], null_dim[k] = res.contact, res.collision, res.null_dim
        events.extend(res.events)
    return Replay(t, out["tau_ext"], out["N"], s, score, ratios, ratio, contact, collision,
                  cond, null_dim, tuple(events), det.config)
