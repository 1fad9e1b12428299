"""The whole pipeline with a real browser open: is the sim still real-time, and how long from a
state sample's stamp to the frame drawn on the page?

`nullguard sim serve` (the paper scenario), `nullguard detect` and `nullguard serve` run as
three processes on loopback (server.testing.LiveStack); headless Chromium (Debian's, driven
by Playwright) opens the dashboard at 1280 × 800. For each variant the run measures, over
`--seconds` after a warm-up:

- the sim's late steps (steps that missed their 1 ms deadline) from its own counters,
- the page's per-stage latency (sim → detector, detector → dashboard, dashboard decimation,
  dashboard → browser, browser draw; total = oldest sample of a frame → on screen) as the
  page measures and reports it (window.ngStats.latency; also in /api/stream/stats),
- the server-side stage percentiles of /api/stream/stats,
- CPU [% of one core] of each process group (sim, detector, dashboard, Chromium) from /proc,
- `uptime`'s load average before and after: on a shared machine the figures are only
  comparable between variants of one run.

Variants: `none` (no browser), `full` (the page with the 3D view), `no3d` (the page with the
3D view disabled on the page: `?no3d`), `nocharts` (3D view only: `?nocharts`).

    python -m bench.bench_browser [--seconds 20] [--variants none,full,no3d] [--profile]

`--profile` also records the dashboard process with py-spy (if installed) into
`bench/results/bench_browser_dashboard.speedscope.json`.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx

from bench.common import cpu_seconds, machine, save
from server.testing import LiveStack

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]
PAGE_QUERY = {"full": "?dpr=0.6", "no3d": "?no3d", "nocharts": "?dpr=0.6&nocharts"}
WARMUP_S = 8.0
RESULTS = Path(__file__).resolve().parent / "results"


def _children(pid: int) -> list[int]:
    """Every descendant of `pid` (Linux /proc)."""
    kids: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        kids.setdefault(ppid, []).append(int(d.name))
    out, todo = [], [pid]
    while todo:
        for c in kids.get(todo.pop(), []):
            out.append(c)
            todo.append(c)
    return out


def _cpu(pids: list[int]) -> float:
    total = 0.0
    for pid in pids:
        with contextlib.suppress(OSError, IndexError, ValueError):  # exited
            total += cpu_seconds(pid)
    return total


def _groups(stack: LiveStack) -> dict[str, list[int]]:
    groups = {name: [p.pid] for name, p in stack.procs.items()}
    mine = set(_children(os.getpid())) - {pid for g in groups.values() for pid in g}
    groups["browser"] = [pid for pid in mine if "chrom" in _cmd(pid)]
    return groups


def _cmd(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def _uptime() -> str:
    return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()


def measure(stack: LiveStack, seconds: float, page: Any = None) -> dict[str, Any]:
    """One measurement window on a running stack (and page, if any)."""
    groups = _groups(stack)
    cpu0 = {g: _cpu(p) for g, p in groups.items()}
    steps0 = stack.sim_steps()
    t0 = time.monotonic()
    time.sleep(seconds)
    wall = time.monotonic() - t0
    cpu = {g: round(100 * (_cpu(p) - cpu0[g]) / wall, 1) for g, p in groups.items()}
    out: dict[str, Any] = {"cpu_percent_of_one_core": cpu,
                           "stream_stats": httpx.get(f"{stack.url}/api/stream/stats").json()}
    if page is not None:
        out["page"] = page.evaluate("window.ngStats.latency")
        out["page_frames"] = page.evaluate("window.ngStats.frames")
    out["sim_steps_before"] = list(steps0)
    return out


def run_variant(variant: str, seconds: float, tmp: Path, profile: bool) -> dict[str, Any]:
    from playwright.sync_api import sync_playwright

    (tmp / variant).mkdir()
    with LiveStack(tmp / variant, "paper") as stack:
        result: dict[str, Any] = {"variant": variant, "uptime_before": _uptime()}
        spy = None
        with sync_playwright() as pw:
            browser = None
            page = None
            if variant != "none":
                browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
                page = browser.new_page(viewport={"width": 1280, "height": 800})
                page.goto(stack.url + "/" + PAGE_QUERY[variant])
            time.sleep(WARMUP_S)
            if profile and shutil.which("py-spy") and variant == "full":
                spy_out = RESULTS / "bench_browser_dashboard.speedscope.json"
                spy = subprocess.Popen(
                    ["py-spy", "record", "--pid", str(stack.procs["serve"].pid), "--duration",
                     str(int(seconds)), "--rate", "200", "--format", "speedscope",
                     "--output", str(spy_out), "--nonblocking"],
                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            result.update(measure(stack, seconds, page))
            if spy is not None:
                spy.wait(timeout=60)
            if browser is not None:
                browser.close()
        stack.stop("sim")  # its final counters
        steps = stack.sim_steps()
    before = result.pop("sim_steps_before")
    d_steps, d_late = steps[0] - before[0], steps[1] - before[1]
    result["sim"] = {"steps": d_steps, "late": d_late,
                     "late_percent": round(100 * d_late / max(d_steps, 1), 2),
                     "note": "from the sim's 10 s reports: the window is rounded to them"}
    result["uptime_after"] = _uptime()
    return result


def run(quick: bool = False, seconds: float | None = None,
        variants: tuple[str, ...] = ("none", "full", "no3d"),
        profile: bool = False) -> dict[str, Any]:
    if not os.access(CHROMIUM, os.X_OK):
        raise RuntimeError(f"{CHROMIUM} is needed (scripts/install.sh installs it as root)")
    seconds = seconds or (12.0 if quick else 30.0)
    with tempfile.TemporaryDirectory(prefix="nullguard-bench-browser-") as tmp:
        return {"machine": machine(), "seconds": seconds,
                "variants": {v: run_variant(v, seconds, Path(tmp), profile) for v in variants}}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seconds", type=float, default=30.0, help="measured window per variant")
    p.add_argument("--variants", default="none,full,no3d")
    p.add_argument("--profile", action="store_true", help="py-spy the dashboard (full)")
    p.add_argument("--out", type=Path, default=RESULTS / "bench_browser.json")
    a = p.parse_args()
    result = run(seconds=a.seconds, variants=tuple(a.variants.split(",")), profile=a.profile)
    save(result, a.out)
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
