"""`nullguard bench` / `python -m bench`: every benchmark module, one JSON each, a table, the
README's "Performance" section.

Each module `bench.bench_<name>` exposes `run(quick: bool) -> dict`. Modules run one after the
other, each in its own process (a fresh interpreter: no Zenoh session, PyBullet client or
thread left over from the previous one, and a hung benchmark can be killed with everything it
started). A module that is missing, fails or times out is recorded with its error in the JSON
and printed; the others still run.

Output in DIR (default `bench/results/`): `bench_<name>.json` per module, `bench.json`
(all of them plus the machine), `PERFORMANCE.md` (Markdown generated from the figures).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
import traceback
from collections.abc import Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

#: benchmark modules in run order: bench.bench_<name>
MODULES = ("detector", "sim", "pipeline", "dashboard")
DEFAULT_OUT = Path(__file__).resolve().parent / "results"
#: per-module wall-clock limit [s] (a hung benchmark is killed; the quick run as a whole
#: takes about a minute on an idle machine)
TIMEOUT_S = {True: 100.0, False: 900.0}
PCT_KEYS = ("p50", "p95", "p99")

#: the figures the issues name, per benchmark: (path in the result, what it is). A run checks
#: that each is present and finite and lists the missing ones in the JSON ("figures_missing").
REQUIRED: dict[str, tuple[tuple[str, str], ...]] = {
    "detector": tuple(
        pair for robot in ("iiwa", "panda") for pair in (
            (f"detector_step[{robot}].detector_us.p50", f"{robot}: Detector.step p50 [µs]"),
            (f"detector_step[{robot}].detector_us.p99", f"{robot}: Detector.step p99 [µs]"),
            (f"detector_step[{robot}].baseline_us.p50", f"{robot}: textbook baseline p50 [µs]"),
            (f"detector_step[{robot}].baseline_us.p99", f"{robot}: textbook baseline p99 [µs]"),
            (f"detector_step[{robot}].speedup_p50", f"{robot}: speed-up over the baseline (p50)"),
            (f"detector_step[{robot}].outputs_identical", f"{robot}: outputs identical"),
            (f"detector_step[{robot}-combined].detector_us.p50",
             f"{robot}: Detector.step p50 with the sequential rule (combined) [µs]"))),
    "sim": (
        ("sim.realtime_factor", "sim alone: simulated s per wall s"),
        ("sim_detector.realtime_factor", "sim + detector: simulated s per wall s"),
        ("pybullet_only.realtime_factor", "PyBullet-only baseline: simulated s per wall s"),
        ("sim_vs_pybullet_slowdown", "sim alone vs PyBullet-only (slow-down)"),
        ("sim_detector_vs_pybullet_slowdown", "sim + detector vs PyBullet-only (slow-down)"),
        ("sim.step_us.p50", "sim step p50 [µs]"),
        ("sim.step_us.p99", "sim step p99 [µs]"),
    ),
    "pipeline": (
        ("e2e_state_to_index.p50_ms", "state → index latency p50 [ms]"),
        ("e2e_state_to_index.p99_ms", "state → index latency p99 [ms]"),
        ("e2e_state_to_index.max_ms", "state → index latency max [ms]"),
        ("baseline_zenoh_round_trip.p50_ms", "raw Zenoh round trip p50 [ms]"),
        ("baseline_zenoh_round_trip.p99_ms", "raw Zenoh round trip p99 [ms]"),
        ("e2e_over_baseline_p50", "pipeline vs raw Zenoh round trip (p50 ratio)"),
        ("robots_sustained", "robots at 1 kHz one detector sustains"),
        ("echo_robots_sustained",
         "robots at 1 kHz the echo peer sustains (receive + publish only: the floor)"),
        ("service_throughput.per_sample_us.p50",
         "detector service per sample, one at a time, p50 [µs]"),
        ("service_throughput.batched_per_sample_us.p50",
         "detector service per sample, batches of 10 robots, p50 [µs]"),
        ("service_throughput.cpu_after_idle.one.ratio_p50",
         "CPU of one sample after a 1 ms idle gap vs back to back (p50 ratio)"),
    ),
    "dashboard": (
        ("clients", "WebSocket clients"),
        ("server_cpu_percent_of_one_core", "server CPU [% of one core]"),
        ("delivered_update_hz.mean", "delivered update rate per client [Hz]"),
        ("delivered_samples_hz_mean", "delivered samples per client [Hz]"),
        ("alerts_lost_total", "dropped alerts (all clients)"),
        ("alert_latency_ms.p99", "alert latency publish → client p99 [ms]"),
    ),
}


# --- running -----------------------------------------------------------------------------------

def run_module(name: str, quick: bool) -> dict[str, Any]:
    """Import `bench.bench_<name>` and call its run(quick); the error instead when it fails."""
    import importlib

    t0 = time.perf_counter()
    try:
        module = importlib.import_module(f"bench.bench_{name}")
        result = module.run(quick=quick)
        if not isinstance(result, dict):
            raise TypeError(f"bench_{name}.run() returned {type(result).__name__}, not a dict")
        return {"ok": True, "wall_s": time.perf_counter() - t0, "result": result}
    except ModuleNotFoundError as exc:
        missing = exc.name == f"bench.bench_{name}"
        return {"ok": False, "wall_s": time.perf_counter() - t0, "result": None,
                "error": (f"bench/bench_{name}.py does not exist" if missing
                          else f"{type(exc).__name__}: {exc}"),
                "traceback": None if missing else traceback.format_exc()}
    except Exception as exc:
        return {"ok": False, "wall_s": time.perf_counter() - t0, "result": None,
                "error": f"{type(exc).__name__}: {exc}", "traceback": traceback.format_exc()}


def run_isolated(name: str, quick: bool, timeout_s: float) -> dict[str, Any]:
    """run_module in a child interpreter (own process group, killed as a whole on timeout)."""
    with tempfile.TemporaryDirectory(prefix="nullguard-bench-") as tmp:
        out = Path(tmp) / "result.json"
        argv = [sys.executable, "-m", "bench", "--child", name, "--child-out", str(out)]
        argv += ["--quick"] if quick else []
        t0 = time.perf_counter()
        proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                start_new_session=True, cwd=Path(__file__).resolve().parent.parent)
        try:
            log, _ = proc.communicate(timeout=timeout_s)
            timed_out = False
        except subprocess.TimeoutExpired:
            kill_group(proc)
            log, _ = proc.communicate()
            timed_out = True
        wall = time.perf_counter() - t0
        text = log.decode(errors="replace")
        if out.is_file() and not timed_out:
            rec = json.loads(out.read_text())
        else:
            why = (f"timed out after {timeout_s:.0f} s" if timed_out
                   else f"child process exited with {proc.returncode} without a result")
            rec = {"ok": False, "result": None, "error": why, "traceback": None}
        rec["wall_s"] = wall
        if not rec["ok"]:
            rec["log_tail"] = text.splitlines()[-40:]
        return rec


def kill_group(proc: subprocess.Popen, grace_s: float = 5.0) -> None:
    """SIGTERM the child's process group (it and whatever it started), SIGKILL after
    `grace_s` (the child must lead its group: start_new_session=True)."""
    for sig, wait in ((signal.SIGTERM, grace_s), (signal.SIGKILL, 5.0)):
        if proc.poll() is not None:
            return
        try:
            os.killpg(proc.pid, sig)
        except ProcessLookupError:
            return
        try:
            proc.wait(timeout=wait)
            return
        except subprocess.TimeoutExpired:
            continue


def run_all(names: tuple[str, ...], quick: bool, out_dir: Path, isolate: bool = True,
            timeout_s: float | None = None) -> dict[str, Any]:
    """Run the benchmarks, save one JSON each plus bench.json and PERFORMANCE.md into out_dir."""
    from bench.common import machine, save

    timeout = timeout_s if timeout_s is not None else TIMEOUT_S[quick]
    started = datetime.now(UTC).isoformat(timespec="seconds")
    mach = machine()
    t0 = time.perf_counter()
    benchmarks: dict[str, Any] = {}
    for name in names:
        print(f"[bench] {name} ({'quick' if quick else 'full'}) ...", flush=True)
        rec = run_isolated(name, quick, timeout) if isolate else run_module(name, quick)
        rec = {"benchmark": name, "quick": quick, **rec,
               "load_avg_after": _loadavg()}
        if rec["ok"]:
            rec["figures_missing"] = missing_figures(name, rec["result"])
        benchmarks[name] = rec
        if rec["ok"]:
            print(f"[bench] {name}: done in {rec['wall_s']:.1f} s", flush=True)
        else:
            print(f"[bench] {name}: FAILED after {rec['wall_s']:.1f} s: {rec['error']}",
                  file=sys.stderr, flush=True)
            for line in (rec.get("traceback") or "").splitlines()[-6:]:
                print(f"[bench]   {line}", file=sys.stderr)
        if rec.get("figures_missing"):
            print(f"[bench] {name}: figures missing from its result: {rec['figures_missing']}",
                  file=sys.stderr, flush=True)
        save({"machine": mach, **rec}, out_dir / f"bench_{name}.json")
    combined = {"started": started, "quick": quick, "wall_s": time.perf_counter() - t0,
                "command": "python -m bench" + (" --quick" if quick else ""),
                "machine": {**mach, "load_avg_end": _loadavg()},
                "ok": all(b["ok"] for b in benchmarks.values()), "benchmarks": benchmarks}
    pipeline = benchmarks.get("pipeline", {})
    if pipeline.get("ok") and pipeline["result"].get("capacity"):
        plot_capacity(pipeline["result"], out_dir / CAPACITY_PNG)
        combined["figures"] = {"pipeline_capacity": CAPACITY_PNG}
    save(combined, out_dir / "bench.json")
    (out_dir / "PERFORMANCE.md").write_text(markdown(combined))
    return combined


CAPACITY_PNG = "pipeline_capacity.png"


def plot_capacity(result: dict[str, Any], path: Path) -> None:
    """Latency and CPU against the number of 1 kHz robots (the pipeline's capacity levels)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    levels = result["capacity"]
    n = [c["robots"] for c in levels]
    ok = [c.get("sustained", False) for c in levels]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.6), constrained_layout=True)
    for key, style in (("p50_ms", "o-"), ("p99_ms", "s-"), ("max_ms", "^:")):
        ax1.plot(n, [c.get(key, float("nan")) for c in levels], style, label=key[:-3])
    ax1.axhline(result.get("sustain_p99_ms", 20.0), color="red", ls="--", lw=1,
                label="p99 limit")
    for x, good in zip(n, ok, strict=True):
        if not good:
            ax1.axvspan(x - 0.5, x + 0.5, color="red", alpha=0.12, lw=0)
    ax1.set(yscale="log", xlabel="robots at 1 kHz", ylabel="state → index latency [ms]",
            title="one detector process (red band: not sustained)")
    ax1.legend(fontsize=8)
    ax2.plot(n, [c.get("detector_cores", float("nan")) for c in levels], "o-",
             label="detector process")
    ax2.plot(n, [c.get("bench_cores", float("nan")) for c in levels], "s-",
             label="load generator (robots + subscriber)")
    ax2.set(xlabel="robots at 1 kHz", ylabel="CPU [cores]", ylim=(0, None),
            title="CPU (both share the machine)")
    ax2.legend(fontsize=8)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _loadavg() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


# --- reading the figures back ------------------------------------------------------------------

def _label(item: Any, i: int) -> str:
    if isinstance(item, dict):
        for key in ("name", "robot", "case", "label", "clients", "robots"):
            if key in item and isinstance(item[key], str | int):
                return f"{key}={item[key]}" if key in ("clients", "robots") else str(item[key])
    return str(i)


def flatten(obj: Any, path: str = "") -> Iterator[tuple[str, Any]]:
    """(dotted path, scalar) of every leaf; list items labelled as in `walk`."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from flatten(v, f"{path}.{k}" if path else str(k))
    elif isinstance(obj, list | tuple):
        for i, v in enumerate(obj):
            yield from flatten(v, f"{path}[{_label(v, i)}]")
    else:
        yield path, obj


def missing_figures(name: str, result: dict[str, Any]) -> list[str]:
    """The REQUIRED figures of benchmark `name` that are absent or not finite in result."""
    import math

    leaves = dict(flatten(result))
    missing = []
    for path, _what in REQUIRED.get(name, ()):
        v = leaves.get(path)
        if isinstance(v, bool) or (isinstance(v, int | float) and math.isfinite(v)):
            continue
        missing.append(path)
    return missing


#: targets the issues set: path → (comparison, bound, issue); shown next to the figure
TARGETS: dict[str, tuple[str, float, str]] = {
    "detector_step[iiwa].detector_us.p50": ("<", 30.0, "issue 2"),
    "detector_step[iiwa].speedup_p50": (">=", 4.0, "issue 2"),
    "detector_step[iiwa-combined].detector_us.p50": ("<=", 30.0, "issue 11"),
    "sim.realtime_factor": (">=", 5.0, "issue 3"),
    "e2e_state_to_index.p99_ms": ("<", 2.0, "issue 4"),
    "robots_sustained": (">=", 10, "issue 4"),
    "clients": (">=", 20, "issue 5"),
    "alerts_lost_total": ("<=", 0, "issue 5"),
}


def percentile_dict(obj: Any) -> tuple[dict[str, Any], str] | None:
    """{p50, p95, p99, max} and the unit suffix when obj holds percentiles (`p50` or
    `p50_<unit>` keys), else None."""
    if not isinstance(obj, dict):
        return None
    if all(k in obj for k in PCT_KEYS):
        return {k: obj.get(k) for k in (*PCT_KEYS, "max")}, ""
    for key in obj:
        if key.startswith("p50_"):
            suffix = key[3:]
            if all(f"{k}{suffix}" in obj for k in PCT_KEYS):
                return {k: obj.get(f"{k}{suffix}") for k in (*PCT_KEYS, "max")}, suffix
    return None


def walk(obj: Any, path: str = "") -> Iterator[tuple[str, Any]]:
    """(path, leaf) of every percentile dict (normalized, see `percentile_dict`) and every
    other scalar in obj (the machine description is left out: it is reported once)."""
    if isinstance(obj, dict):
        pct = percentile_dict(obj)
        if pct is not None:
            values, suffix = pct
            values["unit"] = unit_of(path + suffix)
            yield path, values
            return
        for k, v in obj.items():
            if k == "machine":
                continue
            yield from walk(v, f"{path}.{k}" if path else str(k))
    elif isinstance(obj, list | tuple):
        if all(isinstance(v, int | float) and not isinstance(v, bool) for v in obj):
            return  # raw samples / vectors are not figures
        for i, v in enumerate(obj):
            yield from walk(v, f"{path}[{_label(v, i)}]")
    else:
        yield path, obj


def unit_of(path: str) -> str:
    import re

    leaf = re.sub(r"\[[^\]]*\]", "", path).rsplit(".", 1)[-1]
    for suffix, unit in (("_us", "µs"), ("_ms", "ms"), ("_ns", "ns"), ("_hz", "Hz"),
                         ("_s", "s"), ("_pct", "%"), ("_percent", "%")):
        if leaf.endswith(suffix):
            return unit
    return ""


def figures(result: dict[str, Any]) -> tuple[list[tuple[str, dict]], list[tuple[str, Any]]]:
    """(percentile rows, scalar figures) of one benchmark result."""
    pct, scalars = [], []
    for path, leaf in walk(result):
        if isinstance(leaf, dict):
            pct.append((path, leaf))
        elif isinstance(leaf, int | float | bool | str) or leaf is None:
            scalars.append((path, leaf))
    return pct, scalars


def _fmt(v: Any) -> str:
    if isinstance(v, bool) or v is None:
        return str(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if v != v:  # NaN
            return "nan"
        a = abs(v)
        if a == 0 or 0.01 <= a < 1e5:
            return f"{v:.3g}" if a < 10 else f"{v:.1f}"
        return f"{v:.3e}"
    return str(v)


def table(combined: dict[str, Any]) -> str:
    """Plain-text table of every benchmark's percentiles and other figures."""
    lines = []
    for name, rec in combined["benchmarks"].items():
        lines.append(f"== {name}: " + (f"ok ({rec['wall_s']:.1f} s)" if rec["ok"]
                                        else f"FAILED: {rec['error']}"))
        if not rec["ok"]:
            continue
        pct, scalars = figures(rec["result"])
        if pct:
            w = max(len(p) for p, _ in pct)
            lines.append(f"  {'':{w}s} {'p50':>10s} {'p95':>10s} {'p99':>10s} {'max':>10s}")
            for path, d in pct:
                u = d['unit']
                lines.append(f"  {path:{w}s} " + " ".join(
                    f"{_fmt(d.get(k)):>10s}" for k in ("p50", "p95", "p99", "max")) + f"  {u}")
        for path, v in scalars:
            lines.append(f"  {path} = {_fmt(v)} {unit_of(path)}".rstrip())
    lines.append("== headline figures (named in the issues)")
    for name, path, what, value in headline(combined):
        lines.append(f"  {name:10s} {what:50s} {_fmt(value):>10s}  {target_text(path, value)}")
    m = combined["machine"]
    lines.append(f"machine: {m.get('cpu', '?')}, {m.get('cpus')} cores, Python {m.get('python')}, "
                 f"load average {_fmt_load(m.get('load_avg') or [])} -> "
                 f"{_fmt_load(m.get('load_avg_end') or [])}")
    return "\n".join(lines)


def markdown(combined: dict[str, Any]) -> str:
    """The README's "Performance" section, generated from bench.json."""
    m = combined["machine"]
    la = m.get("load_avg") or []
    le = m.get("load_avg_end") or []
    out = ["## Performance", "",
           f"Generated by `{combined['command']}` on {combined['started']} "
           f"({combined['wall_s']:.0f} s). Every ratio compares against a baseline measured "
           "in the same run.", "",
           f"Machine: {m.get('cpu', 'unknown CPU')}, {m.get('cpus')} logical cores "
           f"({m.get('machine')}, {m.get('system')}), Python {m.get('python')}; "
           f"load average (1/5/15 min) {_fmt_load(la)} at start, {_fmt_load(le)} at the end "
           "(the machine was shared: absolute figures are noisy, ratios less so).", ""]
    if combined.get("quick"):
        out += ["*Quick run (`--quick`): short measurements, for CI; not the reference "
                "figures.*", ""]
    heads = headline(combined)
    if heads:
        out += ["| benchmark | figure | value | target |", "|---|---|---:|---|"]
        out += [f"| {name} | {what} | {_fmt(value)} | {target_text(p, value)} |"
                for name, p, what, value in heads]
        out.append("")
    pipeline = combined["benchmarks"].get("pipeline", {})
    if pipeline.get("ok") and pipeline["result"].get("capacity"):
        out += capacity_table(pipeline["result"]["capacity"],
                              pipeline["result"].get("sustain_p99_ms", 20.0))
        png = combined.get("figures", {}).get("pipeline_capacity")
        if png:
            out += [f"![latency and CPU against the number of robots]({png})", ""]
    if heads:
        out += ["All figures, per benchmark:", ""]
    for name, rec in combined["benchmarks"].items():
        out += [f"### {name}", ""]
        if not rec["ok"]:
            out += [f"Not measured: {rec['error']}", ""]
            continue
        pct, scalars = figures(rec["result"])
        if pct:
            out += ["| measurement | p50 | p95 | p99 | max | unit |",
                    "|---|---:|---:|---:|---:|---|"]
            out += [f"| `{p}` | {_fmt(d.get('p50'))} | {_fmt(d.get('p95'))} | "
                    f"{_fmt(d.get('p99'))} | {_fmt(d.get('max'))} | {d['unit']} |"
                    for p, d in pct]
            out.append("")
        if scalars:
            out += ["| figure | value | unit |", "|---|---:|---|"]
            out += [f"| `{p}` | {_fmt(v)} | {unit_of(p)} |" for p, v in scalars]
            out.append("")
    return "\n".join(out).rstrip() + "\n"


def capacity_table(levels: list[dict[str, Any]], p99_limit_ms: float) -> list[str]:
    """Markdown lines: one row per capacity level of the pipeline benchmark."""
    out = ["One detector process, N robots at 1 kHz each: state → index latency over the "
           "level, index messages lost, CPU in cores of the detector process and of the "
           "benchmark process that plays the robots and the subscriber (they share the "
           "machine). Sustained: every index arrives, the detector never reports `lagging` "
           f"or `dropped`, and p99 < {p99_limit_ms:g} ms.", "",
           "| robots | sustained | p50 [ms] | p99 [ms] | max [ms] | lost | detector CPU | "
           "load generator CPU |", "|---:|---|---:|---:|---:|---:|---:|---:|"]
    for c in levels:
        why = [w for w, bad in (("lost", c.get("lost")), ("lagging", c.get("lagging")),
                                ("dropped", c.get("dropped_total")),
                                (f"p99 ≥ {p99_limit_ms:g} ms",
                                 (c.get("p99_ms") or 0) >= p99_limit_ms),
                                ("publisher below 1 kHz", c.get("publisher_limited"))) if bad]
        verdict = "yes" if c.get("sustained") else "no: " + ", ".join(why or ["see JSON"])
        out.append(f"| {c['robots']} | {verdict} | {_fmt(c.get('p50_ms'))} | "
                   f"{_fmt(c.get('p99_ms'))} | {_fmt(c.get('max_ms'))} | {c.get('lost')} | "
                   f"{_fmt(c.get('detector_cores'))} | {_fmt(c.get('bench_cores'))} |")
    return [*out, ""]


def headline(combined: dict[str, Any]) -> list[tuple[str, str, str, Any]]:
    """(benchmark, path, description, value) of the REQUIRED figures that were measured."""
    rows = []
    for name, rec in combined["benchmarks"].items():
        if not rec["ok"]:
            continue
        leaves = dict(flatten(rec["result"]))
        rows += [(name, p, what, leaves[p]) for p, what in REQUIRED.get(name, ()) if p in leaves]
    return rows


def target_text(path: str, value: Any) -> str:
    """'≥ 4 (issue 2): met' for a figure with a target in TARGETS, else ''."""
    if path not in TARGETS or isinstance(value, bool) or not isinstance(value, int | float):
        return ""
    op, bound, issue = TARGETS[path]
    ok = {">=": value >= bound, "<": value < bound, "<=": value <= bound}[op]
    sym = {">=": "≥", "<": "<", "<=": "≤"}[op]
    return f"{sym} {_fmt(bound)} ({issue}): {'met' if ok else 'NOT met'}"


def _fmt_load(la: list[float] | tuple[float, ...]) -> str:
    return " / ".join(f"{x:.2f}" for x in la) if la else "n/a"


# --- command line ------------------------------------------------------------------------------

def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--quick", action="store_true",
                   help="short measurements (the whole run < 2 min; for CI)")
    p.add_argument("--out", type=Path, default=DEFAULT_OUT,
                   help=f"output directory [default: {DEFAULT_OUT}]")
    p.add_argument("--only", default=",".join(MODULES),
                   help=f"comma-separated subset of {','.join(MODULES)}")
    p.add_argument("--timeout", type=float, default=None,
                   help="wall-clock limit per benchmark [s] (default: 100 quick, 900 full)")
    p.add_argument("--in-process", action="store_true",
                   help="run the modules in this process instead of one child each")
    p.add_argument("--child", help=argparse.SUPPRESS)
    p.add_argument("--child-out", type=Path, help=argparse.SUPPRESS)


def run_command(args: argparse.Namespace) -> int:
    if args.child:  # inside run_isolated's child process
        from bench.common import save

        save(run_module(args.child, args.quick), args.child_out)
        return 0
    names = tuple(n.strip() for n in args.only.split(",") if n.strip())
    unknown = [n for n in names if n not in MODULES]
    if unknown:
        print(f"nullguard bench: unknown benchmark(s) {unknown}; choose from {MODULES}",
              file=sys.stderr)
        return 2
    combined = run_all(names, args.quick, args.out, isolate=not args.in_process,
                       timeout_s=args.timeout)
    print(table(combined))
    print(f"[bench] wrote {args.out}/bench.json, bench_<name>.json, PERFORMANCE.md")
    return 0 if combined["ok"] else 1


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("bench", help="run the benchmarks, save JSON, print a table",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    p.set_defaults(func=run_command)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_arguments(p)
    return run_command(p.parse_args(argv))
