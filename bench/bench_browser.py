"""The whole pipeline with a real browser open: is the sim still real-time, and how long from a
state sample's stamp to the frame drawn on the page?

`nullguard sim serve` (the paper scenario, or `--scenario`), `nullguard detect` and
`nullguard serve` run as three processes on loopback (server.testing.LiveStack, started with the same priorities as
`nullguard demo` gives them); headless Chromium (Debian's, driven by Playwright, the flags of
tests/test_e2e_browser.py) opens the dashboard at 1280 × 800. For each variant the run
measures, over `--seconds` after a warm-up:

- the sim's late steps (steps that missed their 1 ms deadline) from its own counters
  (reported every second),
- the page's per-stage latency (sim → detector, detector → dashboard, dashboard decimation,
  dashboard → browser, browser draw; total = oldest sample of a frame → on screen) as the
  page measures and reports it (window.ngStats.latency; also in /api/stream/stats),
- CPU [% of one core] of each process (sim, detector, dashboard, and Chromium's browser, GPU,
  renderer and utility processes) and of everything else on the machine (`others`, and
  `others_niced` for niced work), from /proc,
- `uptime`'s load average before and after.

Variants: `none` (no browser), `full` (the page as it opens, with the 3D view), `dpr` (the 3D
view at a fixed 0.6 device pixel ratio, `?dpr=0.6`, as tests/test_e2e_browser.py opens it),
`no3d` (the page with the 3D view disabled: `?no3d`), `nocharts` (3D view only), `render`
(the page without the 3D view, redrawing once a second, `?no3d&fps=1`; after the window its
chart redraw is timed, each with the charts rasterized, with the threshold rows drawn from
their changes and from every frame in alternate blocks: `RENDER_BLOCKS`), `viser` (no
dashboard page: Viser's own page of the 3D scene at 640 × 500 and a fixed 0.6 device pixel
ratio (`--viser-dpr`); the frames it draws per second, and the GPU process's CPU per
frame). Two more,
without a browser, splits the dashboard's share: `nodash` (the dashboard stopped after the
warm-up: the sim and the detector alone). `--full-rate-robots N` starts the dashboard with
that setting (`NULLGUARD_FULL_RATE_ROBOTS`; 1 or more: it takes the robot's 1 kHz state and
index, as before the page was drawn from the detector's summaries; default: the dashboard's
own default). `--scene-hz HZ` sets the dashboard's 3D redraw rate, `--scene-faces N` its
triangles per arm, `--fps N` the page's redraw cap (`?fps=N`), `--fps3d N` the 3D view's
frame cap (`?fps3d=N`; 0: none; default: the page's own, 5 in software GL). With a page open
the run also counts the frames the 3D view draws (its WebGL clears) per second.

    python -m bench.bench_browser [--seconds 30] [--variants none,full,no3d] [--repeat 3]
                                  [--full-rate-robots N] [--scene-hz HZ] [--fps N]
                                  [--scene-faces N] [--fps3d N]
                                  [--js-profile] [--profile] [--scenario NAME|FILE]
                                  [--viser-dpr R]

`--js-profile` samples the page's main thread with V8's profiler (over CDP) during the window
and prints its largest shares by function. `--profile` also records the dashboard process
with py-spy (if installed) into `bench/results/bench_browser_dashboard.speedscope.json`.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx

from bench.common import CpuWindow, descendants, machine, save
from server.testing import LiveStack

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]
PAGE_QUERY = {"full": "", "dpr": "?dpr=0.6", "render": "?no3d&fps=1", "no3d": "?no3d", "nocharts": "?nocharts"}
WARMUP_S = 8.0
#: the `viser` variant: counts the WebGL clears of Viser's page (one per frame it draws)
COUNT_CLEARS_JS = """window.ngClears = 0;
(() => {
  const proto = WebGL2RenderingContext.prototype, clear = proto.clear;
  proto.clear = function (...args) { window.ngClears++; return clear.apply(this, args); };
})();"""
#: the `render` variant: the page's chart redraw (render(), then one pixel read from each chart
#: canvas, which makes the browser rasterize it), timed in blocks of 20 redraws that alternate
#: between the threshold rows drawn from their changes only (the page's way) and from every
#: frame's value (window.ngFullThresholds, as before), RENDER_BLOCKS blocks each
RENDER_BLOCKS = 12
_PROBE_JS = f"""() => {{
  const times = {{changes: [], every: []}};
  for (let b = 0; b < 2 * {RENDER_BLOCKS}; b++) {{
    const full = b % 2 === 1;
    window.ngFullThresholds = full;
    for (let i = 0; i < 20; i++) {{
      const t0 = performance.now();
      render();
      for (const c of document.querySelectorAll('.chart canvas'))
        c.getContext('2d').getImageData(0, 0, 1, 1);
      times[full ? "every" : "changes"].push(performance.now() - t0);
    }}
  }}
  window.ngFullThresholds = false;
  const stats = (t) => {{
    t.sort((a, b) => a - b);
    return {{median_ms: t[t.length >> 1], p90_ms: t[Math.floor(t.length * 0.9)],
             mean_ms: t.reduce((a, b) => a + b, 0) / t.length, n: t.length}};
  }};
  return {{thresholds_from_changes: stats(times.changes),
           thresholds_every_frame: stats(times.every)}};
}}"""
#: variants that open no page
HEADLESS = ("none", "nodash")
RESULTS = Path(__file__).resolve().parent / "results"
STAGES = ("sim_to_detector", "detector_to_dashboard", "dashboard_hold", "dashboard_to_browser",
          "browser_draw", "total")


def _cmd(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def chromium_kind(cmdline: str) -> str:
    """'browser', 'gpu', 'renderer', 'utility', 'zygote' ... from a Chromium command line."""
    for arg in cmdline.split():
        if arg.startswith("--type="):
            kind = arg[len("--type="):]
            return "gpu" if kind == "gpu-process" else kind
    return "browser"


def process_groups(stack: LiveStack, root: int | None = None) -> dict[str, list[int]]:
    """The stack's services, every Chromium process under `root` (default: this one) by
    kind ('chromium:renderer', ...), and the rest of its descendants ('harness': Playwright's
    driver, ...)."""
    groups = {name: [p.pid] for name, p in stack.procs.items()}
    ours = {pid for g in groups.values() for pid in g}
    for pid in descendants(os.getpid() if root is None else root):
        if pid in ours:
            continue
        cmd = _cmd(pid)
        kind = (f"chromium:{chromium_kind(cmd)}" if "chrom" in cmd.split(" ", 1)[0]
                else "harness")
        groups.setdefault(kind, []).append(pid)
    return groups


def _uptime() -> str:
    return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()


def late_steps(before: tuple[int, int, int], after: tuple[int, int, int]) -> dict[str, Any]:
    """The sim's steps, late steps and overruns between two `LiveStack.sim_steps` reports."""
    steps, late, overruns = (a - b for a, b in zip(after, before, strict=True))
    return {"steps": steps, "late": late, "late_percent": round(100 * late / max(steps, 1), 2),
            "overruns": overruns}


def measure(stack: LiveStack, seconds: float, page: Any = None) -> dict[str, Any]:
    """One measurement window on a running stack (and page, if any)."""
    groups = process_groups(stack)
    steps0 = stack.sim_steps()
    if page is not None:
        page.evaluate("window.ngStats.longestFrameGapMs = 0")
    cpu = CpuWindow(groups)
    time.sleep(seconds)
    out: dict[str, Any] = {"cpu": cpu.stop(), "sim": late_steps(steps0, stack.sim_steps())}
    if "serve" in stack.procs:
        out["stream_stats"] = httpx.get(f"{stack.url}/api/stream/stats").json()
    out["cpu"]["pids"] = {g: p for g, p in groups.items()}
    if page is not None:
        out["page"] = page.evaluate("window.ngStats.latency")
        out["page_frames"] = page.evaluate("window.ngStats.frames")
        out["page_renders"] = page.evaluate("window.ngStats.renders")
        out["page_longest_frame_gap_ms"] = page.evaluate("window.ngStats.longestFrameGapMs")
    return out


def view3d_frame(page: Any, timeout_s: float = 30.0) -> Any:
    """The 3D view's frame in the dashboard page once its page has loaded (None without a
    3D view, e.g. ?no3d, or if it has not loaded within `timeout_s`)."""
    if page.evaluate("document.getElementById('viser-frame')?.hidden ?? true"):
        return None
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for f in page.frames:
            if f.parent_frame is not None and "/3d/" in f.url:
                with contextlib.suppress(Exception):  # still loading
                    if f.evaluate("typeof window.ngClears") == "number":
                        return f
        page.wait_for_timeout(250)  # (Playwright takes in the frame's navigation meanwhile)
    return None


def js_profile_shares(profile: dict[str, Any], top: int = 15) -> dict[str, float]:
    """A CDP `Profiler.stop` profile as % of the sampled time per function (self time, by
    name, file and line; '(idle)', '(program)': the renderer's own work outside JavaScript,
    '(garbage collector)'), the `top` largest."""
    nodes = {n["id"]: n["callFrame"] for n in profile["nodes"]}
    spent: dict[str, float] = {}
    for sample, dt in zip(profile["samples"], profile["timeDeltas"], strict=True):
        cf = nodes[sample]
        where = cf["url"].rsplit("/", 1)[-1]
        key = f"{cf['functionName'] or '(anonymous)'}" + (
            f" {where}:{cf['lineNumber'] + 1}" if where else "")
        spent[key] = spent.get(key, 0.0) + dt
    total = max(sum(spent.values()), 1e-9)
    ranked = sorted(spent.items(), key=lambda kv: -kv[1])[:top]
    return {k: round(100.0 * v / total, 1) for k, v in ranked}


def run_variant(variant: str, seconds: float, tmp: Path, profile: bool,
                settings: dict[str, Any] | None = None,
                page_params: dict[str, Any] | None = None,
                js_profile: bool = False, scenario: str = "paper",
                viser_dpr: float = 0.6) -> dict[str, Any]:
    """One variant; `settings`: the dashboard's, as NULLGUARD_<NAME> (e.g. full_rate_robots,
    scene_hz); `page_params`: added to the page's query (e.g. fps: its redraw cap, fps3d: the
    3D view's frame cap; None values left out); `viser_dpr`: the `viser` variant's
    device pixel ratio."""
    from playwright.sync_api import sync_playwright

    tmp.mkdir(parents=True)
    settings = {k: v for k, v in (settings or {}).items() if v is not None}
    env = {f"NULLGUARD_{k.upper()}": str(v) for k, v in settings.items()}
    with LiveStack(tmp, scenario, serve_env=env or None) as stack:
        result: dict[str, Any] = {"variant": variant, "uptime_before": _uptime(),
                                  "dashboard_settings": settings,
                                  "page_params": page_params}
        spy = None
        with sync_playwright() as pw:
            browser = None
            page = None
            viser_page = None
            if variant == "viser":  # Viser's own page of the scene, no dashboard page
                browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
                viser_page = browser.new_page(viewport={"width": 640, "height": 500})
                viser_page.add_init_script(COUNT_CLEARS_JS)
                viser_page.goto(f"http://localhost:{stack.viser_port}/"
                                f"?hideViserLogo&darkMode&fixedDpr={viser_dpr:g}")
                result["viser_dpr"] = viser_dpr
            elif variant not in HEADLESS:
                browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
                page = browser.new_page(viewport={"width": 1280, "height": 800})
                page.add_init_script(COUNT_CLEARS_JS)  # runs in the 3D view's iframe too
                query = PAGE_QUERY[variant]
                for key, value in (page_params or {}).items():
                    if value is not None:
                        query += ("&" if query else "?") + f"{key}={value}"
                page.goto(stack.url + "/" + query)
            time.sleep(WARMUP_S)
            view = viser_page or (view3d_frame(page) if page is not None else None)
            clears = view.evaluate("window.ngClears") if view else 0
            if variant == "nodash":
                stack.stop("serve")
            if profile and shutil.which("py-spy") and variant == "full":
                spy_out = RESULTS / "bench_browser_dashboard.speedscope.json"
                spy = subprocess.Popen(
                    ["py-spy", "record", "--pid", str(stack.procs["serve"].pid), "--duration",
                     str(int(seconds)), "--rate", "200", "--format", "speedscope",
                     "--output", str(spy_out), "--nonblocking"],
                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            cdp = None
            if js_profile and page is not None:  # the page's main thread, sampled by V8
                cdp = page.context.new_cdp_session(page)
                cdp.send("Profiler.enable")
                cdp.send("Profiler.setSamplingInterval", {"interval": 500})  # [µs]
                cdp.send("Profiler.start")
            result.update(measure(stack, seconds, page))
            if view is not None:  # frames drawn (a WebGL clear starts each)
                result["viser_frames_per_s"] = round(
                    (view.evaluate("window.ngClears") - clears) / seconds, 1)
            if cdp is not None:
                result["js_profile"] = js_profile_shares(cdp.send("Profiler.stop")["profile"])
            if variant == "render":
                result["render_probe"] = page.evaluate(_PROBE_JS)
            if spy is not None:
                spy.wait(timeout=60)
            if browser is not None:
                browser.close()
    result["uptime_after"] = _uptime()
    return result


def summary(res: dict[str, Any]) -> str:
    """One variant's figures as a few lines of text."""
    cpu = res["cpu"]
    lines = [f"[{res['variant']}] {res['uptime_before'].split('load average:')[-1].strip()}"
             f" -> {res['uptime_after'].split('load average:')[-1].strip()} (load)",
             f"  sim: {res['sim']['steps']} steps, late {res['sim']['late']} "
             f"({res['sim']['late_percent']} %), of which overruns (compute > 1 ms) "
             f"{res['sim']['overruns']}",
             "  cpu % of a core: " + ", ".join(f"{g} {v}" for g, v in cpu["groups"].items())
             + f"; others {cpu['others']} (niced {cpu['others_niced']}), host steal "
             f"{cpu.get('steal')}"]
    page = res.get("page")
    if page:
        lines.append("  p50 / p99 [ms]: " + ", ".join(
            f"{s} {page[s]['p50_ms']} / {page[s]['p99_ms']}" for s in STAGES if s in page))
        lines.append(f"  frames {res['page_frames']}, renders {res['page_renders']}, "
                     f"frame gap p99 {page.get('frame_interval', {}).get('p99_ms')} ms, "
                     f"render script p99 {page.get('render_script', {}).get('p99_ms')} ms, "
                     f"longest frame gap {res.get('page_longest_frame_gap_ms')} ms")
    elif "stream_stats" in res:
        lat = next(iter(res["stream_stats"]["latency"].values()), {})
        lines.append("  server p50 / p99 [ms]: " + ", ".join(
            f"{s} {v['p50_ms']} / {v['p99_ms']}" for s, v in lat.items()))
    if "viser_frames_per_s" in res:
        gpu = res["cpu"]["groups"].get("chromium:gpu", 0.0)
        fps = res["viser_frames_per_s"]
        where = (f"Viser's page at dpr {res['viser_dpr']}" if "viser_dpr" in res
                 else "the page's 3D view")
        lines.append(f"  {where}: {fps} frames/s, Chromium's "
                     f"GPU process {gpu} % of a core"
                     + (f" ({10 * gpu / fps:.0f} ms of CPU per frame)" if fps else ""))
    if "js_profile" in res:
        lines.append("  page main thread [% of samples]: " + ", ".join(
            f"{k} {v}" for k, v in list(res["js_profile"].items())[:10]))
    for how, rp in res.get("render_probe", {}).items():
        lines.append(f"  chart redraw, {how.replace('_', ' ')}: median {rp['median_ms']:.2f} "
                     f"ms, p90 {rp['p90_ms']:.2f} ms, mean {rp['mean_ms']:.2f} ms ({rp['n']})")
    return "\n".join(lines)


def run(quick: bool = False, seconds: float | None = None,
        variants: tuple[str, ...] = ("none", "full", "no3d"),
        profile: bool = False, repeat: int = 1, settings: dict[str, Any] | None = None,
        page_params: dict[str, Any] | None = None, js_profile: bool = False,
        scenario: str = "paper",
        viser_dpr: float = 0.6) -> dict[str, Any]:
    if not os.access(CHROMIUM, os.X_OK):
        raise RuntimeError(f"{CHROMIUM} is needed (scripts/install.sh installs it as root)")
    seconds = seconds or (12.0 if quick else 30.0)
    runs: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="nullguard-bench-browser-") as tmp:
        for r in range(repeat):
            for v in variants:
                res = run_variant(v, seconds, Path(tmp) / f"{v}{r}", profile, settings,
                                  page_params,
                                  js_profile, scenario, viser_dpr)
                print(summary(res), flush=True)
                runs.append(res)
    return {"machine": machine(), "seconds": seconds, "scenario": scenario, "runs": runs}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seconds", type=float, default=30.0, help="measured window per variant")
    p.add_argument("--variants", default="none,full,no3d")
    p.add_argument("--repeat", type=int, default=1, help="run every variant this many times")
    p.add_argument("--profile", action="store_true", help="py-spy the dashboard (full)")
    p.add_argument("--full-rate-robots", type=int, default=None,
                   help="the dashboard's --full-rate-robots (default: its own default)")
    p.add_argument("--scene-hz", type=float, default=None,
                   help="the dashboard's --scene-hz: 3D redraws per second (default: its own)")
    p.add_argument("--scene-faces", type=int, default=None,
                   help="the dashboard's --scene-faces: the 3D view's triangles per arm "
                   "(default: its own; 0: all)")
    p.add_argument("--fps", type=int, default=None,
                   help="the page's redraw cap (?fps=N; default: the page's own)")
    p.add_argument("--fps3d", type=float, default=None,
                   help="the 3D view's frame cap (?fps3d=N; 0: none; default: the page's own)")
    p.add_argument("--scenario", default="paper",
                   help="the sim's scenario: a name or a scenario file (default: paper)")
    p.add_argument("--js-profile", action="store_true",
                   help="sample the page's main thread (V8's profiler over CDP) during the "
                   "window and print where its time went")
    p.add_argument("--viser-dpr", type=float, default=0.6,
                   help="the viser variant's device pixel ratio (Viser's ?fixedDpr; default "
                   "0.6): its CPU per frame against the pixels drawn")
    p.add_argument("--out", type=Path, default=RESULTS / "bench_browser.json")
    a = p.parse_args()
    result = run(seconds=a.seconds, variants=tuple(a.variants.split(",")), profile=a.profile,
                 repeat=a.repeat, page_params={"fps": a.fps, "fps3d": a.fps3d},
                 js_profile=a.js_profile, scenario=a.scenario,
                 viser_dpr=a.viser_dpr,
                 settings={"full_rate_robots": a.full_rate_robots, "scene_hz": a.scene_hz,
                           "scene_faces": a.scene_faces})
    save(result, a.out)
    print(f"saved {a.out}")


if __name__ == "__main__":
    main()
