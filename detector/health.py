"""What the detector reports about one robot's stream: counters, latency windows, the lag
rule, rendered as the wire's `status` message (no I/O).

Counters are totals since the detector started; the latency and compute windows cover the
samples since the previous `status()`. Lag: a robot is `lagging` once its latency is more
than `lag_after` [s] above the lowest latency seen (a constant clock offset between robot
and detector does not count), and catches up below half of that. A latency more than
`lag_after` below the lowest seen becomes the new lowest only after `ADOPT_AFTER` such
samples in a row (the robot's clock stepped): one sample stamped ahead of the stream would
otherwise leave every later one "lagging" for good. `dropped` counts the seqs never
received: rejected samples (bad payloads, stamps going back) were received.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from . import wire
from .sequence import Check, Verdict

#: samples in a row far below the lowest latency seen that make it the new lowest
ADOPT_AFTER = 10


@dataclass
class Rejects:
    """Samples rejected, in total and by reason, and the last problem seen."""

    invalid: int = 0
    errors: dict[str, int] = field(default_factory=dict)
    last_error: str | None = None
    unaccepted: int = 0  # rejected since the last sample that went through

    def count_invalid(self, reason: str, msg: str, n: int = 1) -> int:
        """`n` samples rejected for `reason` (a wire.REASONS entry, unknown_joints, stamp,
        model, ...); `msg` says what was wrong. Returns how many so far for `reason`."""
        self.invalid += n
        self.unaccepted += n
        self.errors[reason] = so_far = self.errors.get(reason, 0) + n
        self.last_error = msg
        return so_far


@dataclass
class StreamHealth(Rejects):
    """Counters and windows of one robot's stream. Units: seconds."""

    lag_after: float = 0.05
    late_after: float = 0.01
    samples: int = 0
    dropped: int = 0
    late: int = 0
    out_of_order: int = 0
    duplicates: int = 0
    restarts: int = 0
    gaps: int = 0
    lagging: bool = False
    #: why no detector runs for this robot (no model, a config that does not fit; kept while
    #: it retries); None while one runs or its first model is being resolved
    refused: str | None = None
    min_e2e: float = math.inf
    e2e: list[float] = field(default_factory=list)
    compute: list[float] = field(default_factory=list)
    _below: int = 0  # latencies far below min_e2e, in a row
    _below_min: float = math.inf  # the lowest of them

    def count(self, check: Check) -> None:
        """Count what the stream guard said about a sample."""
        v = check.verdict
        if v is Verdict.NEXT:
            # the seqs skipped, less the samples rejected since the last one that went
            # through (received: most likely those seqs; a payload too broken to name its
            # seq cannot say)
            self.dropped += max(0, check.dropped - self.unaccepted)
            self.gaps += check.gap
        elif v is Verdict.DUPLICATE:
            self.duplicates += 1
        elif v is Verdict.OUT_OF_ORDER:
            self.out_of_order += 1
        elif v is Verdict.RESTART:
            self.restarts += 1
            self.min_e2e = math.inf  # the robot's clock may differ now: measured afresh
            self._below, self._below_min = 0, math.inf

    def processed(self, received_after_s: float, e2e: float, compute: float) -> str | None:
        """One sample went through: `received_after_s` receipt − stamp, `e2e` publish −
        stamp, `compute` the step time. Returns "lagging" / "caught up" on a change."""
        self.samples += 1
        self.unaccepted = 0
        if received_after_s > self.late_after:
            self.late += 1
        self.e2e.append(e2e)
        self.compute.append(compute)
        if e2e < self.min_e2e - self.lag_after and self.min_e2e < math.inf:
            # stamped ahead of the stream, or the robot's clock stepped
            self._below, self._below_min = self._below + 1, min(self._below_min, e2e)
            if self._below >= ADOPT_AFTER:
                self.min_e2e, self._below, self._below_min = self._below_min, 0, math.inf
        else:
            if self._below:
                self._below, self._below_min = 0, math.inf
            if e2e < self.min_e2e:
                self.min_e2e = e2e
        lag = e2e - self.min_e2e
        if not self.lagging and lag > self.lag_after:
            self.lagging = True
            self.last_error = f"lagging: {lag * 1e3:.0f} ms behind the stream"
            return "lagging"
        if self.lagging and lag < 0.5 * self.lag_after:
            self.lagging = False
            return "caught up"
        return None

    def status(self, stamp: float, ready: bool) -> wire.Status:
        """The `status` message, and a fresh window. Swap first (the worker appends to the
        new lists), then one percentile call per window: this runs beside the worker."""
        e2e, self.e2e = self.e2e, []
        compute, self.compute = self.compute, []
        e50 = e99 = emax = c50 = c99 = None
        if e2e:
            e50, e99, emax = map(float, np.percentile(e2e, (50, 99, 100)))
        if compute:
            c50, c99 = map(float, np.percentile(compute, (50, 99)))
        return wire.Status(
            stamp=stamp, samples=self.samples, invalid=self.invalid, dropped=self.dropped,
            late=self.late, out_of_order=self.out_of_order, duplicates=self.duplicates,
            restarts=self.restarts, gaps=self.gaps, lagging=self.lagging, latency_p50_s=e50,
            latency_p99_s=e99, latency_max_s=emax, compute_p50_s=c50, compute_p99_s=c99,
            ready=ready, errors=dict(self.errors), last_error=self.last_error,
            refused=self.refused)
