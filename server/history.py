"""REST reads of a robot's history: min / max envelopes of any span, and its CSV export.

`GET /api/robots/{id}/history?start=&end=&points=` answers with at most `points` bins of
every index column over [start, end] (stamps [s], Unix epoch), computed from the full-rate
ring when it reaches back that far (1 ms resolution) and from the decimated history
(`buffers.BUCKET_S` buckets, `buffers.HISTORY_S` long) before that; with it come the alerts,
threshold changes and ground-truth collision windows of the span. This is what the page asks
for when it zooms, scrolls back or drills into an alert. `history.csv` exports the same span:
full-rate rows where the ring still holds them, else the bucket envelopes.
"""

from __future__ import annotations

import math
from typing import Any

import msgspec
import numpy as np
from fastapi import APIRouter, Query, Request, Response
from fastapi.exceptions import RequestValidationError

from .api import CSV, NOT_YET, _feed, csv_response, not_yet
from .schemas import NO_ROBOT, HistoryWindow, RobotId

#: start < end is a relation of two parameters, which JSON Schema cannot state: said in the
#: description and answered with a documented 422 (a request validation error like the others)
SPAN_RULE = ("The span [start, end] must be non-empty and finite (start < end, after the "
             "defaults are applied); otherwise 422.")

router = APIRouter(prefix="/api", tags=["robots"])


def _span(feed: Any, start: float | None, end: float | None,
          seconds: float) -> tuple[float, float, tuple[float, float]]:
    span = feed.span()
    if span is None:
        raise not_yet(f"no index samples from {feed.robot_id!r} yet")
    end = span[1] if end is None else end
    start = end - seconds if start is None else start
    if not (end > start and math.isfinite(end - start)):
        raise RequestValidationError([{
            "type": "value_error", "loc": ("query", "start"), "input": start,
            "msg": f"need start < end (a finite span), got {start} .. {end}"}])
    return start, end, span


Start = Query(None, allow_inf_nan=False,
              description="first stamp [s] (default: end − seconds)")
End = Query(None, allow_inf_nan=False, description="last stamp [s] (default: newest)")


@router.get("/robots/{robot_id}/history", response_model=HistoryWindow,
            responses={**NO_ROBOT, **NOT_YET}, description=(
                "Min / max envelopes of every index column over a span, with its events. "
                + SPAN_RULE))
def robot_history(request: Request, robot_id: RobotId,
                  start: float | None = Start, end: float | None = End,
                  seconds: float = Query(60.0, gt=0, le=3600, allow_inf_nan=False),
                  points: int = Query(1000, ge=10, le=20_000,
                                      description="at most this many bins")) -> Response:
    feed = _feed(request, robot_id)
    with feed.lock:
        start, end, span = _span(feed, start, end, seconds)
        env = feed.envelopes(start, end, points)
        events = feed.events_in(start, end)
    assert env is not None
    cols = env["columns"][1:]
    lo, hi = env["min"][:, 1:].T.tolist(), env["max"][:, 1:].T.tolist()
    body = {"robot": robot_id, "start": start, "end": end, "span": list(span),
            "source": env["source"], "resolution_s": env["resolution_s"], "t": env["t"].tolist(),
            "min": dict(zip(cols, lo, strict=True)), "max": dict(zip(cols, hi, strict=True)),
            **events}
    # msgspec writes NaN (no value in a bin) as null
    return Response(msgspec.json.encode(body), media_type="application/json")


@router.get("/robots/{robot_id}/history.csv", response_class=Response,
            responses={200: CSV, **NO_ROBOT, **NOT_YET}, description=(
                "The span as CSV: every sample (1 kHz) where the full-rate ring holds it, "
                "otherwise one row per history bucket with each column's `_min` and `_max`; "
                "with `points`, at most that many rows, each the `_min` and `_max` of a bin. "
                + SPAN_RULE))
def robot_history_csv(request: Request, robot_id: RobotId,
                      start: float | None = Start, end: float | None = End,
                      seconds: float = Query(60.0, gt=0, le=3600, allow_inf_nan=False),
                      points: int | None = Query(None, ge=10, le=600_000, description=(
                          "at most this many rows (bins); default: every sample or bucket"))
                      ) -> Response:
    feed = _feed(request, robot_id)
    with feed.lock:
        start, end, _ = _span(feed, start, end, seconds)
        env = feed.envelopes(start, end, points or 10**8)
    assert env is not None
    cols = env["columns"]
    if env["source"] == "raw" and not env["binned"]:
        header, rows = cols, env["min"]
    else:
        header = ["stamp"] + [f"{c}_{m}" for c in cols[1:] for m in ("min", "max")]
        rows = np.empty((env["t"].shape[0], 2 * len(cols) - 1))
        rows[:, 0] = env["t"]
        rows[:, 1::2], rows[:, 2::2] = env["min"][:, 1:], env["max"][:, 1:]
    kind = "samples" if header is cols else f"{1e3 * env['resolution_s']:.4g}ms_envelopes"
    return csv_response(header, rows, f"nullguard_{robot_id}_{start:.3f}-{end:.3f}_{kind}.csv")
