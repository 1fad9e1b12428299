"""Real timestamps for offline analysis: order, duplicates, jitter and gaps (pure NumPy).

A recorded JointState stream is not the simulator's perfect 1 kHz grid: messages arrive
with jitter, some are lost, a driver restarts. What `regularize` does, and reports:

1. Sort by stamp; drop samples whose stamp repeats or is not finite.
2. The nominal period is the median stamp difference. A difference above `max_gap` is a
   gap: the recording is split into segments there, and the detector's observer
   re-initializes at the start of each segment (`Detector.step` does that for any step
   above its `max_gap_s`, so the two must agree: see `DetectorConfig.max_gap_s`).
3. Within a segment, if the stamp differences deviate from the nominal period by more than
   `jitter_tol` (relative; `strategy='auto'`), the segment is resampled onto a uniform grid
   at the nominal period by linear interpolation of q, q̇ and τ_m; otherwise the samples
   pass unchanged (a clean 1 kHz recording is analyzed exactly as recorded).
   `strategy='resample'` always resamples, `strategy='raw'` never does (the observer then
   integrates over each actual step).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from .errors import InputError

STRATEGIES = ("auto", "resample", "raw")


@dataclass(frozen=True)
class Segment:
    """A gap-free stretch [start, end] [s] of `n` output samples; `resampled` says how."""

    start: float
    end: float
    n: int
    resampled: bool
    jitter: float  # max |Δt − nominal| / nominal over the input samples of this segment


@dataclass(frozen=True)
class Regular:
    """The cleaned stream (t (T,) [s], q, dq, tau_m (T, n)) and what was done to it."""

    t: np.ndarray
    q: np.ndarray
    dq: np.ndarray
    tau_m: np.ndarray
    nominal_dt: float
    segments: tuple[Segment, ...]
    dropped: int  # input samples dropped (repeated or non-finite stamps)
    strategy: str

    @property
    def gaps(self) -> list[tuple[float, float]]:
        """(end of the segment before, length [s]) of every gap."""
        return [(a.end, b.start - a.end) for a, b in itertools.pairwise(self.segments)]

    def summary(self) -> dict:
        return {"strategy": self.strategy, "nominal_dt_s": self.nominal_dt,
                "samples": len(self.t), "dropped": self.dropped,
                "segments": len(self.segments),
                "resampled_segments": sum(s.resampled for s in self.segments),
                "max_jitter": max((s.jitter for s in self.segments), default=0.0),
                "gaps": [{"after_s": a, "length_s": b} for a, b in self.gaps],
                "observer": "re-initialized at the start of each segment"}


def regularize(t: np.ndarray, q: np.ndarray, dq: np.ndarray, tau_m: np.ndarray,
               max_gap: float | None = None, jitter_tol: float = 0.05,
               strategy: str = "auto") -> Regular:
    """Clean a recorded stream (see the module docstring). `max_gap` [s] defaults to
    5 nominal periods."""
    if strategy not in STRATEGIES:
        raise InputError(f"timing strategy must be one of {STRATEGIES}, got {strategy!r}")
    t = np.asarray(t, float)
    arrays = [np.asarray(a, float) for a in (q, dq, tau_m)]
    if t.ndim != 1 or any(a.ndim != 2 or a.shape[0] != len(t) for a in arrays):
        raise InputError("t must be (T,) and q, dq, tau_m (T, n)")
    order = np.argsort(t, kind="stable")
    t = t[order]
    arrays = [a[order] for a in arrays]
    keep = np.isfinite(t)
    keep[1:] &= np.diff(t) > 0
    dropped = int(len(t) - keep.sum())
    t, arrays = t[keep], [a[keep] for a in arrays]
    if len(t) < 3:
        raise InputError(f"only {len(t)} samples with distinct stamps: nothing to analyze")
    d = np.diff(t)
    nominal = float(np.median(d))
    max_gap = 5.0 * nominal if max_gap is None else float(max_gap)
    if not max_gap > nominal:
        raise InputError(f"max_gap {max_gap} s must exceed the nominal period {nominal} s")
    cuts = np.flatnonzero(d > max_gap) + 1
    bounds = [0, *cuts.tolist(), len(t)]
    out_t, out = [], [[], [], []]
    segments = []
    for a, b in itertools.pairwise(bounds):
        ts = t[a:b]
        jitter = float(np.max(np.abs(np.diff(ts) - nominal)) / nominal) if b - a > 1 else 0.0
        resample = strategy == "resample" or (strategy == "auto" and jitter > jitter_tol)
        if resample and b - a > 1:
            grid = ts[0] + nominal * np.arange(int(np.floor((ts[-1] - ts[0]) / nominal
                                                             + 1e-9)) + 1)
            out_t.append(grid)
            for k, arr in enumerate(arrays):
                seg = arr[a:b]
                out[k].append(np.column_stack([np.interp(grid, ts, seg[:, j])
                                               for j in range(seg.shape[1])]))
        else:
            resample = False
            out_t.append(ts)
            for k, arr in enumerate(arrays):
                out[k].append(arr[a:b])
        segments.append(Segment(float(out_t[-1][0]), float(out_t[-1][-1]), len(out_t[-1]),
                                resample, jitter))
    return Regular(np.concatenate(out_t), *(np.concatenate(o) for o in out), nominal,
                   tuple(segments), dropped, strategy)
