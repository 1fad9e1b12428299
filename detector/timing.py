"""Real timestamps for offline analysis: order, duplicates, jitter, gaps and restarts (pure
NumPy).

A recorded JointState stream is not the simulator's perfect 1 kHz grid: messages arrive
with jitter, some are lost, a driver restarts. What `regularize` does, and reports:

1. Drop samples whose stamp is not finite. Cut the stream, in order of arrival, into parts
   at every step back of more than `max_gap`: a driver restart (its stamps start again near
   the first one) begins a new part. Parts are analyzed one after the other in the order
   they arrived, never merged by stamp (merging would drop one of two samples with the same
   stamp and interleave the rest). Within a part the samples are sorted by stamp (a shorter
   step back is reordering) and repeated stamps are dropped.
2. The nominal period is the median stamp difference within the parts. A difference above
   `max_gap` is a gap: the part is split into segments there, and the detector's observer
   re-initializes at the start of each segment (`Detector.step` does that for any step
   above its `max_gap_s`, so the two must agree: see `DetectorConfig.max_gap_s`).
3. Within a segment, if the stamp differences deviate from the nominal period by more than
   `jitter_tol` (relative; `strategy='auto'`), the segment is resampled onto a uniform grid
   at the nominal period by linear interpolation of q, q̇ and τ_m; otherwise the samples
   pass unchanged (a clean 1 kHz recording is analyzed exactly as recorded).
   `strategy='resample'` always resamples, `strategy='raw'` never does (the observer then
   integrates over each actual step).
4. One increasing time axis `t` [s] in order of arrival: the first part keeps its stamps;
   each later part is shifted to start `max_gap` + one period after the previous part ends,
   so that a detector run over `t` re-initializes there as after a gap. `Segment.offset`
   is that shift (stamp = t − offset; `Regular.stamps` maps back).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from .errors import InputError

STRATEGIES = ("auto", "resample", "raw")


@dataclass(frozen=True)
class Segment:
    """A gap-free stretch [start, end] [s] of `t` holding `n` output samples; `resampled`
    says how; `restart`: the stamps went back before it (a new part); its stamps are
    t − `offset`."""

    start: float
    end: float
    n: int
    resampled: bool
    jitter: float  # max |Δt − nominal| / nominal over the input samples of this segment
    restart: bool = False
    offset: float = 0.0  # [s] t − stamp, the same for every segment of a part


@dataclass(frozen=True)
class Regular:
    """The cleaned stream (t (T,) [s], increasing; q, dq, tau_m (T, n)) and what was done."""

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
        """(end of the segment before, length [s]) of every gap (not restarts)."""
        return [(a.end, b.start - a.end) for a, b in itertools.pairwise(self.segments)
                if not b.restart]

    @property
    def restarts(self) -> list[tuple[float, float, float]]:
        """(t [s] of the part's first sample, its stamp [s], how far the stamps went back
        [s]) of every restart."""
        return [(b.start, b.start - b.offset, (a.end - a.offset) - (b.start - b.offset))
                for a, b in itertools.pairwise(self.segments) if b.restart]

    @property
    def pieces(self) -> list[tuple[Segment, slice]]:
        """Each gap-free segment with its samples, in order of arrival."""
        out, k = [], 0
        for s in self.segments:
            out.append((s, slice(k, k + s.n)))
            k += s.n
        return out

    @property
    def runs(self) -> list[slice]:
        """The samples of each part (between restarts), in order of arrival."""
        pieces = self.pieces
        starts = [0] + [run.start for seg, run in pieces if seg.restart]
        end = pieces[-1][1].stop if pieces else 0
        return [slice(a, b) for a, b in itertools.pairwise([*starts, end])]

    @property
    def duration(self) -> float:
        """[s] the time the parts cover (gaps included, the shifts at restarts not)."""
        return float(sum(self.t[r.stop - 1] - self.t[r.start] for r in self.runs))

    def stamps(self, t: np.ndarray) -> np.ndarray:
        """The stamps [s] (the input's time) of times `t` on the analysis axis."""
        t = np.asarray(t, float)
        firsts = [s for s in self.segments if s.restart]
        starts = np.array([s.start for s in firsts])
        offsets = np.array([0.0, *(s.offset for s in firsts)])
        return t - offsets[np.searchsorted(starts, t, side="right")]

    def summary(self) -> dict:
        return {"strategy": self.strategy, "nominal_dt_s": self.nominal_dt,
                "samples": len(self.t), "dropped": self.dropped,
                "segments": len(self.segments),
                "resampled_segments": sum(s.resampled for s in self.segments),
                "max_jitter": max((s.jitter for s in self.segments), default=0.0),
                "gaps": [{"after_s": a, "length_s": b} for a, b in self.gaps],
                "restarts": [{"at_s": a, "stamp_s": s, "back_s": b}
                             for a, s, b in self.restarts],
                "observer": "re-initialized at the start of each segment",
                "order": "by stamp within each part, parts in order of arrival"}


def parts(t: np.ndarray, back_s: float) -> list[slice]:
    """The runs of stamps `t` (in order of arrival) between steps back of more than
    `back_s` [s]: a recording's parts, each after a driver restart but the first."""
    cuts = (np.flatnonzero(np.diff(t) < -back_s) + 1).tolist()
    return [slice(a, b) for a, b in itertools.pairwise([0, *cuts, len(t)])]


def stamp_order(t: np.ndarray, back_s: float) -> tuple[list[np.ndarray], int]:
    """Each part of `t` (`parts`) as the indices of its samples in stamp order (a stable
    sort: a driver that stamps in one thread and publishes in another sends some out of
    order), a repeated stamp's later samples left out; and how many were left out."""
    orders, dropped = [], 0
    for part in parts(t, back_s):
        idx = part.start + np.argsort(t[part], kind="stable")
        keep = np.ones(len(idx), bool)
        keep[1:] = np.diff(t[idx]) > 0
        dropped += int(len(idx) - keep.sum())
        orders.append(idx[keep])
    return orders, dropped


def regularize(t: np.ndarray, q: np.ndarray, dq: np.ndarray, tau_m: np.ndarray,
               max_gap: float | None = None, jitter_tol: float = 0.05,
               strategy: str = "auto", angles: np.ndarray | None = None) -> Regular:
    """Clean a recorded stream t (T,) [s] in order of arrival, q, dq, tau_m (T, n) (see the
    module docstring). `max_gap` [s] defaults to 5 times the median positive step.
    `angles` (n,) bool: joints whose position is an angle modulo 2π (continuous joints, which
    drivers often wrap to (−π, π]); they are unwrapped before a resampling interpolates them,
    which would otherwise draw a spin of the joint back across the jump."""
    if strategy not in STRATEGIES:
        raise InputError(f"timing strategy must be one of {STRATEGIES}, got {strategy!r}")
    t = np.asarray(t, float)
    arrays = [np.asarray(a, float) for a in (q, dq, tau_m)]
    if t.ndim != 1 or any(a.ndim != 2 or a.shape[0] != len(t) for a in arrays):
        raise InputError("t must be (T,) and q, dq, tau_m (T, n)")
    finite = np.isfinite(t)
    t, arrays = t[finite], [a[finite] for a in arrays]
    dropped = int(np.count_nonzero(~finite))
    if max_gap is None:
        steps = np.diff(t)
        steps = steps[steps > 0]
        max_gap = 5.0 * float(np.median(steps)) if steps.size else np.inf
    max_gap = float(max_gap)
    if not max_gap > 0:
        raise InputError(f"max_gap must be a positive number of seconds, got {max_gap:g}")
    orders, repeated = stamp_order(t, max_gap)
    dropped += repeated
    # (stamps, [q, dq, tau_m]) of each part, sorted, without repeated stamps
    runs = [(t[idx], [arr[idx] for arr in arrays]) for idx in orders]
    if sum(len(ts) for ts, _ in runs) < 3:
        raise InputError(f"only {sum(len(ts) for ts, _ in runs)} samples with distinct "
                         "stamps: nothing to analyze")
    d_all = np.concatenate([np.diff(ts) for ts, _ in runs])
    if not d_all.size:
        raise InputError(f"no two samples in a row have increasing stamps ({len(runs)} "
                         "parts): nothing to analyze")
    nominal = float(np.median(d_all))
    if not max_gap > nominal:
        raise InputError(f"max_gap {max_gap:g} s must exceed the nominal period {nominal:.6g} s")
    out_t, out = [], [[], [], []]
    segments = []
    for p, (stamps, part) in enumerate(runs):
        offset = 0.0 if p == 0 else out_t[-1][-1] + max_gap + nominal - stamps[0]
        cuts = np.flatnonzero(np.diff(stamps) > max_gap) + 1
        for a, b in itertools.pairwise([0, *cuts.tolist(), len(stamps)]):
            ts = stamps[a:b]
            jitter = float(np.max(np.abs(np.diff(ts) - nominal)) / nominal) if b - a > 1 \
                else 0.0
            resample = strategy == "resample" or (strategy == "auto" and jitter > jitter_tol)
            if resample and b - a > 1:
                grid = ts[0] + nominal * np.arange(int(np.floor((ts[-1] - ts[0]) / nominal
                                                                 + 1e-9)) + 1)
                out_t.append(grid + offset)
                for k, arr in enumerate(part):
                    seg = arr[a:b]
                    if k == 0 and angles is not None and np.any(angles):
                        seg = seg.copy()
                        seg[:, angles] = np.unwrap(seg[:, angles], axis=0)
                    out[k].append(np.column_stack([np.interp(grid, ts, seg[:, j])
                                                   for j in range(seg.shape[1])]))
            else:
                resample = False
                out_t.append(ts + offset)
                for k, arr in enumerate(part):
                    out[k].append(arr[a:b])
            segments.append(Segment(float(out_t[-1][0]), float(out_t[-1][-1]),
                                    len(out_t[-1]), resample, jitter, p > 0 and a == 0,
                                    float(offset)))
    return Regular(np.concatenate(out_t), *(np.concatenate(o) for o in out), nominal,
                   tuple(segments), dropped, strategy)
