"""Scoring a rule's ratio trace (statistic / threshold, from `detector.replay`) against truth.

Conventions, the same for every rule and every table / figure:

- Alarms are the detector's `collision` level run on the ratio trace: it fires when ρ > 1
  for `debounce` consecutive samples (the detector's default, 2), and, so that one run can
  count several collisions, the latch releases after ρ stays below `release_ratio` (0.8)
  for `HOLD_S` = 0.1 s (`DetectorConfig.auto_reset_s`). `alarm_onsets` reproduces
  `Detector` exactly (tests check it against `replay` with `auto_reset_s = HOLD_S`).
- A collision [start, end] is *detected* when an alarm starts in [start, end + GRACE_S];
  the delay is onset − start. GRACE_S = 50 ms covers the observer's lag (1/K = 1.25 ms at
  K = 800 1/s) and the debounce with a wide margin, and no more.
- A *false alarm* is an alarm that starts outside every [start, end + GRACE_S] window (the
  observer's tail right after a collision is thus not counted). A collision that starts
  while an earlier alarm is still active and raises no alarm of its own is *masked*
  (counted as missed: the rule cannot tell it apart). We also report the share of
  collision-free time spent in alarm (leaving out each window plus `HOLD_S`, during which
  a true alarm is still held).
- For ROC curves the threshold is scaled by c (alarm when ρ > c) and the collision-free
  time is cut into `SEGMENT_S` = 1 s segments (the first `SKIP_S`, the observer's start-up
  as in `detector.calibration`, left out). `onset_scales` (the campaign's ROC since its
  version 3) counts what `outcome` counts: a collision is found at c when the detector's
  alarm starts in its window, a segment is a false alarm when an alarm starts in it; each
  gets the largest c at which that happens. P_D(c) = share of collisions above c, P_FA(c) =
  share of segments above c (≈ false alarms per second at low rates). `peaks` (version 2,
  and `reproduce`) takes the largest debounced ρ (min over `debounce` consecutive samples)
  anywhere in a window or segment instead; it charges a rule with memory (CUSUM, GLR bank)
  a false alarm in the segment after every strong collision, where its alarm, started in
  the window, is still on.
- A CUSUM is capped at `CUSUM_CAP` × its threshold (it re-arms within a bounded time), so
  its trace depends on the threshold and one trace cannot be rescaled: every peak of a
  trace run at scale 1 stops at the cap, and the ROC would rank them as ties. For such
  rules `critical_scales` takes traces run at a grid of threshold scales c_i (the
  detector's own alarm at each, cap included) and gives each window or segment the largest
  scale at which an alarm fires there (between two grid points: the peak, at most the next
  point), which then plays the peak's role.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

GRACE_S = 0.05
HOLD_S = 0.1
SKIP_S = 0.05
SEGMENT_S = 1.0


@njit(cache=True)
def _latch(t, r, debounce, release_ratio, hold_s, active):  # pragma: no cover - compiled
    """The Detector's collision latch over r (T,) (see `alarm_trace`): onset flags, and
    `active` (T,) filled in."""
    onset = np.zeros(len(r), np.bool_)
    latched, above, below_since = False, 0, 0.0
    below = False
    for k in range(len(r)):
        above = above + 1 if r[k] > 1.0 else 0
        if not latched and above >= debounce:
            latched, below = True, False
            onset[k] = True
        elif latched:
            if r[k] < release_ratio:
                if not below:
                    below, below_since = True, t[k]
                if t[k] - below_since >= hold_s:
                    latched, above = False, 0
            else:
                below = False
        active[k] = latched
    return onset


def _alarm(t: np.ndarray, ratio: np.ndarray, scale: float, debounce: int,
           release_ratio: float, hold_s: float) -> tuple[np.ndarray, np.ndarray]:
    """(onset (T,) bool, active (T,) bool) of the detector's collision alarm on ratio / scale;
    t contiguous float."""
    r = np.ascontiguousarray(ratio, dtype=float) / scale
    active = np.zeros(len(r), bool)
    onset = _latch(t, r, int(debounce), float(release_ratio), float(hold_s), active)
    return onset, active


def alarm_trace(t: np.ndarray, ratio: np.ndarray, scale: float = 1.0, debounce: int = 2,
                release_ratio: float = 0.8, hold_s: float = HOLD_S
                ) -> tuple[np.ndarray, np.ndarray]:
    """(onsets [s], active (T,) bool): the detector's collision alarm on ratio / scale."""
    t = np.ascontiguousarray(t, dtype=float)
    onset, active = _alarm(t, ratio, scale, debounce, release_ratio, hold_s)
    return t[onset], active


def alarm_onsets(t: np.ndarray, ratio: np.ndarray, scale: float = 1.0, debounce: int = 2,
                 release_ratio: float = 0.8, hold_s: float = HOLD_S) -> np.ndarray:
    """Stamps [s] where the detector's collision alarm starts for ratio trace (T,) / scale."""
    return alarm_trace(t, ratio, scale, debounce, release_ratio, hold_s)[0]


def windows(intervals: list[tuple[float, float]], grace_s: float = GRACE_S) -> np.ndarray:
    """(C, 2) [start, end + grace] of each collision."""
    return np.array([(a, b + grace_s) for a, b in intervals], dtype=float).reshape(-1, 2)


@dataclass(frozen=True)
class Outcome:
    """A rule on one recording at one threshold scale, per collision: detected, delay [ms]
    (None if missed), masked (missed because an earlier alarm was still active when the
    collision started: the rule cannot tell it apart); the false alarms (stamps [s]) and
    the share of collision-free time spent in alarm."""

    detected: tuple[bool, ...]
    delay_ms: tuple[float | None, ...]
    masked: tuple[bool, ...]
    false_alarms: tuple[float, ...]
    alarm_time_share: float

    def to_dict(self) -> dict:
        return {"detected": list(self.detected), "delay_ms": list(self.delay_ms),
                "masked": list(self.masked), "false_alarms": len(self.false_alarms),
                "false_alarm_stamps": [round(x, 4) for x in self.false_alarms[:50]],
                "alarm_time_share": round(self.alarm_time_share, 4)}


def outcome(t: np.ndarray, ratio: np.ndarray, intervals: list[tuple[float, float]],
            scale: float = 1.0, debounce: int = 2) -> Outcome:
    """Score a ratio trace against the collision `intervals` (see the module docstring)."""
    t = np.asarray(t, dtype=float)
    on, active = alarm_trace(t, ratio, scale, debounce)
    w = windows(intervals)
    det, delay, masked = [], [], []
    inside = np.zeros(on.shape, bool)
    free = np.ones(t.shape, bool)
    for a, b in w:
        hit = on[(on >= a) & (on <= b)]
        det.append(bool(hit.size))
        delay.append(round(float(hit[0] - a) * 1e3, 3) if hit.size else None)
        k = int(np.searchsorted(t, a))
        masked.append(not hit.size and k > 0 and bool(active[k - 1]))
        inside |= (on >= a) & (on <= b)
        free &= ~((t >= a) & (t <= b + HOLD_S))  # an alarm of the collision holds HOLD_S
    fa = on[~inside]
    share = float(active[free].mean()) if free.any() else 0.0
    return Outcome(tuple(det), tuple(delay), tuple(masked), tuple(float(x) for x in fa), share)


def debounced(ratio: np.ndarray, debounce: int = 2) -> np.ndarray:
    """ρ_d[k] = min(ρ[k − debounce + 1 .. k]): an alarm at scale c fires iff ρ_d > c."""
    r = np.asarray(ratio, dtype=float)
    if debounce <= 1:
        return r
    out = r.copy()
    for j in range(1, debounce):
        out[j:] = np.minimum(out[j:], r[:-j])
        out[:j] = -np.inf
    return out


def _segments(t: np.ndarray, w: np.ndarray) -> np.ndarray:
    """(T,) the `SEGMENT_S` segment of each collision-free sample (after `SKIP_S`, outside
    every window), −1 elsewhere and in segments shorter than half of `SEGMENT_S` (as
    `peaks` cuts them)."""
    free = t >= t[0] + SKIP_S
    for a, b in w:
        free &= ~((t >= a) & (t <= b))
    seg = np.where(free, np.floor((t - t[0]) / SEGMENT_S).astype(int), -1)
    ids, counts = np.unique(seg[free], return_counts=True)
    short = ids[counts < 0.5 * SEGMENT_S / max(t[1] - t[0], 1e-9)]
    seg[np.isin(seg, short)] = -1
    return seg


def peaks(t: np.ndarray, ratio: np.ndarray, intervals: list[tuple[float, float]],
          debounce: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """(positives (C,), negatives (S,)): the debounced peak ρ in each collision window and in
    each `SEGMENT_S` segment of collision-free time (see the module docstring)."""
    t = np.asarray(t, dtype=float)
    rd = debounced(ratio, debounce)
    w = windows(intervals)
    pos = np.array([rd[(t >= a) & (t <= b)].max(initial=-np.inf) for a, b in w])
    seg = _segments(t, w)
    neg = [rd[seg == k].max() for k in np.unique(seg[seg >= 0])]
    return pos, np.asarray(neg, dtype=float)


def record_highs(delays_s, values) -> list[list[float]]:
    """[[delay [ms], value], ...]: the entries (in the given order) whose finite value beats
    every earlier one; the delay at threshold scale c is that of the first with value > c."""
    out, best = [], -np.inf
    for d, v in zip(delays_s, values, strict=True):
        if v > best and np.isfinite(v):
            best = v
            out.append([round(float(d) * 1e3, 3), float(f"{v:.5g}")])
    return out


def critical_scales(t: np.ndarray, ratios: np.ndarray, scales: np.ndarray,
                    intervals: list[tuple[float, float]], debounce: int = 2
                    ) -> tuple[np.ndarray, np.ndarray, list[list[list[float]]]]:
    """(positives (C,), negatives (S,), rises) as `peaks` gives them and `rise` lists, for a
    rule whose statistic depends on its threshold (module docstring). ratios (G, T): the
    ratio trace (relative to the unscaled thresholds) of the detector run with every
    threshold × scales[i], scales (G,) ascending. A window's or a segment's value v is the
    largest c_i whose debounced trace exceeds c_i there, as min(its peak, c_{i+1}); below
    the whole grid, the peak at the smallest scale. rises: per collision window, the
    `record_highs` of when the alarm at each scale starts."""
    t = np.asarray(t, dtype=float)
    scales = np.asarray(scales, dtype=float)
    ratios = np.asarray(ratios, dtype=float)
    if ratios.shape != (scales.size, t.size) or np.any(np.diff(scales) <= 0):
        raise ValueError("ratios must be (len(scales), len(t)) with scales ascending")
    upper = np.append(scales[1:], np.inf)
    w = windows(intervals)
    both = [peaks(t, r, intervals, debounce) for r in ratios]
    pos_g = np.array([p for p, _ in both]).reshape(scales.size, -1)  # (G, C)
    neg_g = np.array([n for _, n in both]).reshape(scales.size, -1)  # (G, S)

    def values(g: np.ndarray) -> np.ndarray:
        fired = g > scales[:, None]
        capped = np.minimum(g, upper[:, None])
        top = np.where(fired, capped, -np.inf).max(axis=0, initial=-np.inf)
        return np.where(fired.any(axis=0), top, g[0] if g.shape[0] else -np.inf)

    rds = [debounced(r, debounce) for r in ratios]
    rises: list[list[list[float]]] = []
    for j, (a, b) in enumerate(w):
        m = (t >= a) & (t <= b)
        # (delay, the scale whose alarm starts then), and for the largest such scale also
        # (its delay, v): at a threshold between two grid points the delay is read at the
        # point above (at most one grid step late), between the top one and v at the top one
        events, top = [], None
        for i in range(scales.size):
            above = np.flatnonzero(rds[i][m] > scales[i])
            if above.size:
                events.append((float(t[m][above[0]] - a), float(scales[i])))
                top = (events[-1][0], float(min(pos_g[i, j], upper[i])))
        if top is not None:
            events.append(top)
        events.sort()
        rises.append(record_highs([d for d, _ in events], [v for _, v in events]))
    return values(pos_g), values(neg_g), rises


def onset_scales(t: np.ndarray, ratios: np.ndarray, scales: np.ndarray,
                 intervals: list[tuple[float, float]], debounce: int = 2,
                 release_ratio: float = 0.8, hold_s: float = HOLD_S
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(positives (C,), negatives (S,)) for the ROC, counted as `outcome` counts: at a
    threshold scale c a collision is found when the detector's alarm *starts* in its window
    (not when it is masked by an alarm already on), and a 1-s segment of collision-free time
    is a false alarm when an alarm *starts* in it. Both sides alike: a window and a segment
    of pure noise get the same value distribution (an alarm stuck on at a tiny c counts
    once, as `outcome` counts it; its alarm time share reports it).

    `peaks` instead takes the largest ρ anywhere in a segment, so the tail of a true alarm
    after its window counts as a false alarm there: a statistic with memory (a CUSUM
    decaying from its cap, a 300 ms window of the GLR bank) is charged with a false alarm
    right after every strong collision, which `outcome` never counts.

    ratios: (G, T) the trace run at each scale of `scales` (ascending; `critical_scales`),
    or (T,) for a rule whose trace does not depend on its threshold. A window's or a
    segment's value is the largest c_i at which an alarm starts there, as min(its debounced
    peak, c_{i+1}); one where no alarm starts at any scale gets min(peak, c_0)."""
    t = np.ascontiguousarray(t, dtype=float)
    scales = np.asarray(scales, dtype=float)
    ratios = np.asarray(ratios, dtype=float)
    one = ratios.ndim == 1  # one trace for every scale
    if (ratios.shape != (t.size,) if one else ratios.shape != (scales.size, t.size)) \
            or np.any(np.diff(scales) <= 0):
        raise ValueError("ratios must be (T,) or (len(scales), len(t)) with scales ascending")
    w = windows(intervals)
    seg = _segments(t, w)
    masks = [(t >= a) & (t <= b) for a, b in w] + [seg == s for s in np.unique(seg[seg >= 0])]
    upper = np.append(scales[1:], np.inf)
    out = np.full(len(masks), np.nan)
    peak = np.empty(len(masks))
    for i in range(scales.size):
        trace = ratios if one else ratios[i]
        if i == 0 or not one:
            rd = debounced(trace, debounce)
            peak = np.array([rd[m].max(initial=-np.inf) for m in masks])
        if i == 0:
            out[:] = np.minimum(peak, scales[0])
        onsets = _alarm(t, trace, scales[i], debounce, release_ratio, hold_s)[0]
        for j, m in enumerate(masks):
            if onsets[m].any():
                out[j] = min(peak[j], upper[i])
    return out[:len(w)], out[len(w):]


def roc(pos: np.ndarray, neg: np.ndarray, n: int = 400) -> dict:
    """ROC from positive / negative peaks: threshold scales c (descending), P_FA, P_D, AUC.

    AUC is the Mann-Whitney probability that a collision's peak exceeds a collision-free
    segment's peak (ties count one half)."""
    pos, neg = np.asarray(pos, float), np.asarray(neg, float)
    allv = np.concatenate([pos, neg])
    allv = allv[np.isfinite(allv) & (allv > 0)]
    if allv.size == 0:
        return {"scale": [], "p_fa": [], "p_d": [], "auc": float("nan")}
    c = np.unique(np.concatenate([[np.inf], np.geomspace(allv.min() * 0.99, allv.max() * 1.01,
                                                         n), [0.0]]))[::-1]
    p_d = np.array([(pos > x).mean() if pos.size else np.nan for x in c])
    p_fa = np.array([(neg > x).mean() if neg.size else np.nan for x in c])
    return {"scale": c.tolist(), "p_fa": p_fa.tolist(), "p_d": p_d.tolist(),
            "auc": auc(pos, neg)}


def auc(pos: np.ndarray, neg: np.ndarray) -> float:
    pos, neg = np.asarray(pos, float), np.asarray(neg, float)
    if pos.size == 0 or neg.size == 0:
        return float("nan")
    from scipy.stats import rankdata  # here: SciPy's import costs every command ~1 s

    ranks = rankdata(np.concatenate([pos, neg]))  # ties get their average rank
    r_pos = ranks[: pos.size].sum()
    return float((r_pos - pos.size * (pos.size + 1) / 2) / (pos.size * neg.size))


def auc_interval(pos_groups: list, neg_groups: list, draws: int = 2000, level: float = 0.95,
                 seed: int = 0) -> tuple[float, float]:
    """Percentile bootstrap interval of `auc` over groups (runs): each draw resamples whole
    runs with replacement, their collisions and segments together (a run's calibration is
    shared by both, so the run, not the collision, is the independent unit)."""
    g = len(pos_groups)
    if g == 0 or g != len(neg_groups):
        return (float("nan"), float("nan"))
    rng = np.random.default_rng(seed)
    pos = [np.asarray(x, float) for x in pos_groups]
    neg = [np.asarray(x, float) for x in neg_groups]
    vals = []
    for _ in range(draws):
        idx = rng.integers(0, g, g)
        p, n = np.concatenate([pos[i] for i in idx]), np.concatenate([neg[i] for i in idx])
        if p.size and n.size:
            vals.append(auc(p, n))
    if not vals:
        return (float("nan"), float("nan"))
    lo, hi = np.percentile(vals, [50 * (1 - level), 50 * (1 + level)])
    return (float(lo), float(hi))


def scale_at_fa(neg: np.ndarray, p_fa: float) -> float:
    """The smallest threshold scale c whose P_FA over the negatives is ≤ p_fa."""
    neg = np.sort(np.asarray(neg, float))[::-1]
    if neg.size == 0:
        return 1.0
    k = int(np.floor(p_fa * neg.size))  # at most k negatives may exceed c
    return float(neg[k]) if k < neg.size else 0.0
