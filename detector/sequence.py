"""The rules that judge one sample of a robot's stream by its `seq` and `stamp` (no I/O).

    seq == last                      duplicate     discarded
    seq <  last, and seq == 0 or     restart       the robot restarted: observer re-initialized,
        stamp later than the last                  open alerts end with rule "restart"
    seq <  last otherwise            out of order  discarded
    seq >  last, stamp not later     stamp         discarded (counted invalid, reason "stamp")
    seq >  last + 1                  next          with `dropped` = the seqs never received
                                                   (a discarded or refused sample was received)
    stamp − last stamp > max_gap_s   next          with `gap`: the observer re-initializes

`StreamGuard.check` gives the verdict; the caller commits a processed sample with `accept`,
and tells a new seq it did not process (its stamp, or the detector refused it) with `refused`:
the guard's time stays, and the seq is not counted as dropped.
"""

from __future__ import annotations

import enum
from typing import NamedTuple


class Verdict(enum.Enum):
    NEXT = "next"
    DUPLICATE = "duplicate"
    OUT_OF_ORDER = "out_of_order"
    RESTART = "restart"
    STAMP = "stamp"


class Check(NamedTuple):
    """A verdict, the seqs skipped before a `NEXT` sample, and whether time jumped."""

    verdict: Verdict
    dropped: int = 0
    gap: bool = False


_NEXT = Check(Verdict.NEXT)  # the usual case, allocated once
_BY_VERDICT = {v: Check(v) for v in Verdict}


class StreamGuard:
    """Sequence and time checks of one robot's samples."""

    __slots__ = ("last_seq", "last_stamp", "top")

    def __init__(self) -> None:
        self.last_seq: int | None = None
        self.last_stamp: float | None = None
        self.top = -1  # the highest seq received and refused (not processed)

    def check(self, seq: int, stamp: float, max_gap_s: float) -> Check:
        last_seq, last_stamp = self.last_seq, self.last_stamp
        if last_seq is None or last_stamp is None:
            return _NEXT
        if seq == last_seq:
            return _BY_VERDICT[Verdict.DUPLICATE]
        if seq < last_seq:
            restart = seq == 0 or stamp > last_stamp
            return _BY_VERDICT[Verdict.RESTART if restart else Verdict.OUT_OF_ORDER]
        if stamp <= last_stamp:
            return _BY_VERDICT[Verdict.STAMP]
        top = self.top
        dropped = seq - (last_seq if last_seq >= top else top) - 1
        if dropped < 0:  # a seq below one refused: it came late, none is missing
            dropped = 0
        gap = stamp - last_stamp > max_gap_s
        return Check(Verdict.NEXT, dropped, gap) if dropped or gap else _NEXT

    def accept(self, seq: int, stamp: float) -> None:
        """The sample was processed: later samples are judged against it."""
        self.last_seq, self.last_stamp = seq, stamp

    def refused(self, seq: int) -> None:
        """A sample of a new seq was received and not processed (a stamp not after the last
        one's, a sample the detector refused): not a dropped seq."""
        if seq > self.top:
            self.top = seq
