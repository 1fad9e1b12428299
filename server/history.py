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

import csv
import io
import math
from typing import Any

import msgspec
import numpy as np
from fastapi import APIRouter, HTTPException, Query, Request, Response

from .api import _feed
from .buffers import BUCKET_S

router = APIRouter(prefix="/api", tags=["robots"])


def _span(feed: Any, start: float | None, end: float | None,
          seconds: float) -> tuple[float, float, tuple[float, float]]:
    span = feed.span()
    if span is None:
        raise HTTPException(503, detail=f"no index samples from {feed.robot_id!r} yet")
    end = span[1] if end is None else end
    start = end - seconds if start is None else start
    if not (math.isfinite(start) and math.isfinite(end) and end > start):
        raise HTTPException(422, detail=f"need start < end, got {start} .. {end}")
    return start, end, span


@router.get("/robots/{robot_id}/history")
def robot_history(request: Request, robot_id: str,
                  start: float | None = Query(None, description="first stamp [s] (default: end − seconds)"),
                  end: float | None = Query(None, description="last stamp [s] (default: newest)"),
                  seconds: float = Query(60.0, gt=0, le=3600),
                  points: int = Query(1000, ge=10, le=20_000,
                                      description="at most this many bins")) -> Response:
    """Min / max envelopes of every index column over a span, with its events."""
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
            responses={200: {"content": {"text/csv": {}}}})
def robot_history_csv(request: Request, robot_id: str,
                      start: float | None = Query(None), end: float | None = Query(None),
                      seconds: float = Query(60.0, gt=0, le=3600)) -> Response:
    """The span as CSV: every sample (1 kHz) where the full-rate ring holds it, otherwise one
    row per history bucket with each column's `_min` and `_max`."""
    feed = _feed(request, robot_id)
    with feed.lock:
        start, end, _ = _span(feed, start, end, seconds)
        env = feed.envelopes(start, end, 10**8)
    assert env is not None
    buf = io.StringIO()
    writer = csv.writer(buf)
    cols = env["columns"]

    def cells(row: np.ndarray) -> list[str]:
        return ["" if math.isnan(x) else repr(x) for x in row.tolist()]

    if env["source"] == "raw":
        writer.writerow(cols)
        for row in env["min"]:
            writer.writerow(cells(row))
    else:
        writer.writerow(["stamp"] + [f"{c}_{m}" for c in cols[1:] for m in ("min", "max")])
        both = np.empty((env["t"].shape[0], 2 * (len(cols) - 1)))
        both[:, 0::2], both[:, 1::2] = env["min"][:, 1:], env["max"][:, 1:]
        for t, row in zip(env["t"], both, strict=True):
            writer.writerow([repr(float(t)), *cells(row)])
    kind = "samples" if env["source"] == "raw" else f"{1e3 * BUCKET_S:g}ms_envelopes"
    name = f"nullguard_{robot_id}_{start:.3f}-{end:.3f}_{kind}.csv"
    return Response(buf.getvalue(), media_type="text/csv",
                    headers={"Content-Disposition": f'attachment; filename="{name}"'})
