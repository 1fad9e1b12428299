"""`python -m bench --quick --out DIR`: every benchmark module runs, JSON with every figure the
issues name, a table and the generated "Performance" section; failures are recorded, not fatal.

The quick run takes about a minute on an idle 2-core machine (each module measures for a
fixed wall-clock time); the < 2 min budget is asserted only when the machine was not
overloaded at the start (1-min load average at most the core count).
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from bench import cli

ROOT = Path(__file__).resolve().parent.parent


def _num(v) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)


def _ordered(d: dict, suffix: str = "") -> None:
    p50, p95, p99 = (d[f"p{q}{suffix}"] for q in (50, 95, 99))
    assert all(_num(x) and x >= 0 for x in (p50, p95, p99)), d
    assert p50 <= p95 <= p99, d
    if f"max{suffix}" in d and d[f"max{suffix}"] is not None:
        assert p99 <= d[f"max{suffix}"], d


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("bench")
    proc = subprocess.run([sys.executable, "-m", "bench", "--quick", "--out", str(out)],
                          cwd=ROOT, capture_output=True, text=True, timeout=280)
    return proc, out


def test_quick_run_writes_every_file_and_figure(quick_run):
    proc, out = quick_run
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    for name in cli.MODULES:
        assert (out / f"bench_{name}.json").is_file(), name
    combined = json.loads((out / "bench.json").read_text())
    assert combined["quick"] is True and combined["ok"] is True
    m = combined["machine"]
    assert m["cpus"] >= 1 and m["python"].startswith("3.") and len(m["load_avg"]) == 3
    assert set(combined["benchmarks"]) == set(cli.MODULES)
    for name, rec in combined["benchmarks"].items():
        assert rec["ok"], (name, rec.get("error"))
        assert rec["figures_missing"] == [], (name, rec["figures_missing"])
        one = json.loads((out / f"bench_{name}.json").read_text())
        assert one["result"] == rec["result"] and one["machine"]["cpus"] == m["cpus"]
    if m["load_avg"][0] <= m["cpus"]:
        assert combined["wall_s"] < 120, combined["wall_s"]
    # the table and the Performance section carry the headline figures
    assert "headline figures" in proc.stdout
    md = (out / "PERFORMANCE.md").read_text()
    assert md.startswith("## Performance")
    assert f"Python {m['python']}" in md and str(m.get("cpu", "")) in md
    for name in cli.MODULES:
        assert f"### {name}" in md
    # the capacity levels as a plot, linked from the Markdown
    assert (out / cli.CAPACITY_PNG).stat().st_size > 10_000
    assert f"]({cli.CAPACITY_PNG})" in md


def test_quick_run_figures_are_sane(quick_run):
    _, out = quick_run
    res = {n: r["result"] for n, r in
           json.loads((out / "bench.json").read_text())["benchmarks"].items()}
    for row in res["detector"]["detector_step"]:
        _ordered(row["detector_us"])
        _ordered(row["baseline_us"])
        assert row["outputs_identical"] is True
        assert row["speedup_p50"] == pytest.approx(
            row["baseline_us"]["p50"] / row["detector_us"]["p50"])
    sim = res["sim"]
    for case in ("pybullet_only", "sim", "sim_detector"):
        assert sim[case]["realtime_factor"] > 0
        assert sim[case]["sim_s"] == pytest.approx(sim["steps"] * sim["dt_s"])
        _ordered(sim[case]["step_us"])
    assert sim["sim_vs_pybullet_slowdown"] == pytest.approx(
        sim["pybullet_only"]["realtime_factor"] / sim["sim"]["realtime_factor"])
    pipe = res["pipeline"]
    _ordered(pipe["e2e_state_to_index"], "_ms")
    _ordered(pipe["baseline_zenoh_round_trip"], "_ms")
    assert pipe["e2e_state_to_index"]["n"] > 0 and pipe["baseline_zenoh_round_trip"]["n"] > 0
    assert isinstance(pipe["robots_sustained"], int) and pipe["robots_sustained"] >= 0
    dash = res["dashboard"]
    assert dash["clients"] >= 1 and dash["delivered_update_hz"]["mean"] > 0
    assert 0 <= dash["alerts_lost_total"] <= dash["alerts_published"] * dash["clients"]
    assert dash["server_cpu_percent_of_one_core"] >= 0
    _ordered(dash["alert_latency_ms"])


def test_missing_or_failing_module_is_recorded_not_fatal(tmp_path):
    rec = cli.run_module("no_such_benchmark", quick=True)
    assert rec["ok"] is False and "bench_no_such_benchmark.py does not exist" in rec["error"]
    rec = cli.run_isolated("detector", quick=True, timeout_s=0.5)  # killed with its group
    assert rec["ok"] is False and "timed out" in rec["error"]
    combined = {"started": "now", "quick": True, "wall_s": 1.0, "command": "python -m bench",
                "machine": {"cpu": "x", "cpus": 2, "python": "3.11", "load_avg": [0, 0, 0]},
                "ok": False, "benchmarks": {"detector": {**rec, "benchmark": "detector"}}}
    assert "FAILED: timed out" in cli.table(combined)
    assert "Not measured: timed out" in cli.markdown(combined)


def test_figure_extraction_handles_unit_suffixed_percentiles():
    result = {"machine": {"cpus": 2}, "lat": {"p50_ms": 1.0, "p95_ms": 2.0, "p99_ms": 3.0,
                                              "max_ms": 4.0, "n": 10},
              "rows": [{"robot": "iiwa", "t_us": {"p50": 1, "p95": 2, "p99": 3, "max": 4}}],
              "ratio": 2.5}
    pct, scalars = cli.figures(result)
    assert [(p, d["unit"], d["p99"]) for p, d in pct] == [("lat", "ms", 3.0),
                                                          ("rows[iiwa].t_us", "µs", 3)]
    assert ("ratio", 2.5) in scalars and not any(p.startswith("machine") for p, _ in scalars)


def test_stage_costs_replace_each_stage_and_restore_it():
    """`bench_pipeline.stage_costs`: every stage is measured, the step (Pinocchio and the
    kernel) is the largest part, and the service's stages are back in place afterwards."""
    from bench.bench_pipeline import STAGES, stage_costs
    from detector import wire
    from detector.decision import Detector
    from detector.service import DetectorService

    step, index, encode = Detector.step, DetectorService._index, wire.encode
    res = stage_costs(robots=2, ticks=300, blocks=1)
    assert set(res["stage_us"]) == set(STAGES)
    assert all(math.isfinite(v) for v in res["stage_us"].values())
    assert res["stage_us"]["step"] > 0.2 * res["per_sample_us"] > 0
    assert Detector.step is step and DetectorService._index is index and wire.encode is encode


def test_revisions_are_measured_in_turns_each_in_its_own_checkout():
    from bench import bench_revisions

    root = subprocess.run(["git", "-C", str(ROOT), "rev-list", "--max-parents=0", "HEAD"],
                          capture_output=True, text=True, check=True).stdout.split()[0]
    shallow = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--is-shallow-repository"],
                             capture_output=True, text=True, check=True).stdout.strip()
    if shallow == "true":  # a clone without the history: its root is no old revision
        pytest.skip("a shallow clone has no first commit to compare with")
    res = bench_revisions.run(revisions=["HEAD", root], rounds=1, robots=2, ticks=30)
    rev, old = res["revisions"]
    assert rev["revision"] == "HEAD" and len(rev["commit"]) == 40
    assert rev["failed"] == [], rev
    assert _num(rev["median_us"]) and rev["median_us"] > 0 and rev["ratio_to_first"] == 1.0
    # the first commit has no detector service: reported with the reason, no figure
    assert old["commit"] == root and old["median_us"] is None and old["ratio_to_first"] is None
    assert len(old["failed"]) == 1 and "exit 1" in old["failed"][0], old
    out = subprocess.run(["git", "-C", str(ROOT), "worktree", "list"], capture_output=True,
                         text=True, check=True).stdout
    assert "nullguard-revs-" not in out  # its checkouts are removed


def test_revisions_refuse_what_is_no_revision():
    from bench import bench_revisions

    with pytest.raises(ValueError, match="no-such-rev"):
        bench_revisions.run(revisions=["HEAD", "no-such-rev"])
