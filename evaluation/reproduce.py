"""`nullguard reproduce`: the paper's scenario, its figures and a side-by-side results table.

Per error level (default 0, 5, 10 % of each torque sensor's range), five simulations:

- ``test``: the paper scenario (seed `seed`), what every rule is scored on;
- ``cal_task``: the same scenario without the collisions (seed `seed` + 1000): calibration
  on the task, F_e present;
- ``cal_free``: the same trajectory without collisions and without F_e (seed + 1000):
  calibration on free motion (the paper's setting for the plain residual);
- ``test_f`` / ``cal_task_f``: the scenario with F_e's moments removed (force-only task),
  where the force-only null space applies.

Every rule is calibrated on both ``cal_task`` and ``cal_free`` (see `evaluation.common`)
and scored with `evaluation.metrics.outcome`. Figures: `evaluation.figures`.

A run cropped with `duration_s` drops the collisions that would start after it ends
(`sim.Scenario.with_changes`); they stay in the results, with ``in_run`` false and None
(n/a) for their outcome, so that the columns are the scenario's collisions at any length.
results.json is strict JSON: a non-finite number (e.g. the peak of an empty window) is null.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from detector.calibration import unobservable_joints
from detector.decision import DetectorConfig
from detector.errors import ConfigError

from .common import (
    CAL_SEED_OFFSET,
    RULE_LABELS,
    RULES,
    calibrated_config,
    check_levels,
    force_only,
    force_only_wrench,
    free_motion,
    intervals,
    map_levels,
    model_for,
    replays_for,
    require_redundant,
    rule_ratio,
    strict_json,
    thresholds,
    without_collisions,
)
from .metrics import GRACE_S, HOLD_S, outcome, peaks

LEVELS = (0.0, 5.0, 10.0)
CALIBRATIONS = ("task", "free")


@dataclass
class LevelResult:
    """Everything one error level produced: JSON-ready results and arrays for the figures."""

    level: float
    results: dict
    traces: dict = field(default_factory=dict)


def _scenario(name_or_sc, duration_s: float | None):
    import sim

    sc = sim.load_scenario(name_or_sc) if isinstance(name_or_sc, str | Path) else name_or_sc
    if duration_s is not None:
        sc = sc.with_changes(duration_s=float(duration_s))
    return sc


def run_level(level: float, scenario: str = "paper", seed: int = 0,
              duration_s: float | None = None, gain: float | None = None) -> LevelResult:
    """Simulate, calibrate, replay and score one error level (runs in a worker process)."""
    import sim

    full = _scenario(scenario, None)
    sc = _scenario(scenario, duration_s)
    in_run = [sc.in_run(c.start) for c in full.collisions]
    cal_seed = seed + CAL_SEED_OFFSET
    recs = {
        "test": sim.run_scenario(sc, seed=seed, error_percent=level),
        "cal_task": sim.run_scenario(without_collisions(sc), seed=cal_seed, error_percent=level),
        "cal_free": sim.run_scenario(free_motion(sc), seed=cal_seed, error_percent=level),
    }
    scf = force_only_wrench(sc)
    recs["test_f"] = sim.run_scenario(scf, seed=seed, error_percent=level)
    recs["cal_task_f"] = sim.run_scenario(without_collisions(scf), seed=cal_seed,
                                          error_percent=level)
    if level == 0.0:  # Fig. 5's dotted line: the same run without collisions, same seed
        s = sc.sensors
        noise_free = s.velocity_noise_std == 0 and not np.any(np.asarray(s.tau_noise_std))
        # the seed only drives sensor noise: a noise-free run is the same for every seed
        recs["nocoll"] = recs["cal_task"] if noise_free else sim.run_scenario(
            without_collisions(sc), seed=seed, error_percent=0.0)
    model = model_for(sc.robot)
    iv = intervals(recs["test"])

    def cfg(rec, task_dims):
        return calibrated_config(model, rec, task_dims, gain)

    # keys: (task_dims, scenario the rule is scored on); force-only on both wrenches
    configs = {
        "task": {None: cfg(recs["cal_task"], None), "force": cfg(recs["cal_task"], "force"),
                 "force_f": cfg(recs["cal_task_f"], "force")},
        "free": {None: cfg(recs["cal_free"], None), "force": cfg(recs["cal_free"], "force")},
    }
    configs["free"]["force_f"] = configs["free"]["force"]
    results: dict = {"error_percent": level, "calibrations": {}, "collisions": [
        {"link": c.link, "point": list(c.point), "force": list(c.force), "start": c.start,
         "duration": c.duration, "in_run": r} for c, r in zip(full.collisions, in_run,
                                                             strict=True)]}
    traces: dict = {"t": recs["test"].t}
    for cal in CALIBRATIONS:
        base = replays_for(model, recs["test"], {None: configs[cal][None]})
        forced = replays_for(model, recs["test_f"], {"force": configs[cal]["force_f"]})
        on_full = replays_for(model, recs["test"], {"force": configs[cal]["force"]})
        per_rule = {}
        for rule in RULES:
            rep = {**base, **forced}
            per_rule[rule] = {**_scored(recs["test"].t, rule_ratio(rule, rep), iv, in_run),
                              "scenario": "force-only F_e" if force_only(rule) else "paper"}
        per_rule["force_on_full_wrench"] = {
            **_scored(recs["test"].t, rule_ratio("force", on_full), iv, in_run),
            "scenario": "paper (F_e has moments: force-only null space does not apply)"}
        results["calibrations"][cal] = {
            "rules": per_rule,
            "thresholds": {"full": thresholds(configs[cal][None]),
                           "force": thresholds(configs[cal]["force"]),
                           "force_f": thresholds(configs[cal]["force_f"])},
            "unobservable_joints": {k: unobservable_joints(model, recs["test"].q, configs[cal][td])
                                    for k, td in (("full", None), ("force", "force"))}}
        if cal == "task":
            rb = base[None]
            traces.update(N=rb.N, tau_ext=rb.tau_ext, score_ratio=rb.ratio_of("score"),
                          row_threshold=np.asarray(configs[cal][None].row_threshold),
                          ratios={k: rule_ratio(k, rep) for k in RULES})
        else:
            traces["residual_threshold_free"] = np.asarray(
                configs[cal][None].residual_threshold)
            traces["residual_ratio_free"] = rule_ratio("residual", base)
    if level == 0.0:
        rn = replays_for(model, recs["nocoll"], {None: configs["task"][None]})[None]
        traces.update(N_nocoll=rn.N, F_e=recs["test"].F_e, F_c=recs["test"].F_c,
                      tau_true=recs["test"].tau_ext, tau_e=recs["test"].tau_e,
                      q=recs["test"].q)
    traces["intervals"] = iv
    traces["robot"] = sc.robot
    traces["scenario"] = sc.name
    traces["collision_links"] = [c["link"] for c in results["collisions"] if c["in_run"]]
    return LevelResult(level, results, traces)


def _scored(t: np.ndarray, ratio: np.ndarray, iv: list[tuple[float, float]],
            in_run: list[bool]) -> dict:
    """`outcome` and peak ρ of a ratio trace scored on the run's collision intervals `iv`,
    one entry per scenario collision: None (n/a) for those `in_run` says are not in it."""
    d = {**outcome(t, ratio, iv).to_dict(),
         "peak_ratio": [round(float(x), 3) for x in peaks(t, ratio, iv)[0]]}
    for key in ("detected", "delay_ms", "masked", "peak_ratio"):
        scored = iter(d[key])
        d[key] = [next(scored) if r else None for r in in_run]
    return d


def _check_options(levels: tuple[float, ...], scenario, duration_s: float | None,
                   gain: float | None) -> None:
    """The options' errors before any simulation (a level takes minutes)."""
    check_levels(levels)
    if duration_s is not None and not (np.isfinite(duration_s) and duration_s > 0):
        raise ConfigError(f"--duration must be a positive number of seconds, got {duration_s:g}")
    if gain is not None:
        try:
            DetectorConfig(gain=float(gain))
        except ConfigError as exc:
            raise ConfigError(f"--gain: {exc}") from None
    sc = _scenario(scenario, duration_s)  # the scenario loads and `duration_s` is a valid crop
    require_redundant(model_for(sc.robot), "reproduce")


def reproduce(out: str | Path = "reproduce_out", levels=LEVELS, scenario: str = "paper",
              seed: int = 0, jobs: int = 2, duration_s: float | None = None,
              gain: float | None = None, progress: bool = True, figures: bool = True) -> dict:
    """Run every level (in `jobs` processes), write figures, results.json and results.md."""
    levels = tuple(float(x) for x in levels)
    _check_options(levels, scenario, duration_s, gain)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    done: dict[float, LevelResult] = map_levels(
        run_level, levels, (scenario, seed, duration_s, gain), jobs=jobs, progress=progress,
        desc="reproduce (error levels)")
    ordered = [done[lv] for lv in levels]
    summary = {
        "scenario": scenario, "seed": seed, "calibration_seed": seed + CAL_SEED_OFFSET,
        "duration_s": duration_s, "observer_gain": gain or "default",
        "conventions": {"grace_s": GRACE_S, "hold_s": HOLD_S, "margin": 1.25,
                        "false_alarm_rate": 0.0,
                        "calibrations": {"task": "same scenario, collisions removed, F_e kept",
                                         "free": "same trajectory, collisions and F_e removed"}},
        "rules": RULE_LABELS,
        "levels": [lr.results for lr in ordered],
    }
    summary = strict_json(summary)
    (out / "results.json").write_text(json.dumps(summary, indent=1, allow_nan=False))
    (out / "results.md").write_text(markdown_table(summary))
    if figures:
        from . import figures as fig

        fig.reproduce_figures(ordered, out)
    arrays: dict[str, np.ndarray] = {
        f"L{lr.level:g}_{k}": v for lr in ordered for k, v in lr.traces.items()
        if isinstance(v, np.ndarray)}
    np.savez_compressed(out / "traces.npz", **arrays)  # type: ignore[arg-type]
    summary["out"] = str(out)
    return summary


def _cell(r: dict, i: int) -> str:
    if r["detected"][i] is None:
        return "n/a"
    if r["detected"][i]:
        return f"✓ {r['delay_ms'][i]:.0f} ms"
    if r["masked"][i]:
        return "✗ masked"
    peak = r["peak_ratio"][i]
    return "✗" if peak is None else f"✗ ({peak:.2f})"


def markdown_table(summary: dict) -> str:
    """The results table: per level, rules × calibration, per collision ✓ delay / ✗ (peak ρ)."""
    lines = [
        f"Scenario `{summary['scenario']}`, test seed {summary['seed']}, calibration seed "
        f"{summary['calibration_seed']}. ✓ = detected (delay from collision start), "
        "✗ = missed (peak statistic / threshold in the window, < 1), ✗ masked = missed because an "
        "earlier alarm (a false one, or an earlier collision's) was still active. Thresholds: maximum over the calibration "
        "run × 1.25. False alarms: alarms starting outside [start, end + "
        f"{GRACE_S * 1e3:.0f} ms] of every collision; in alarm: share of the collision-free "
        "time spent in alarm."]
    if any(not c.get("in_run", True) for lv in summary["levels"] for c in lv["collisions"]):
        lines[0] += (f" n/a = not in the run (cropped to {summary['duration_s']:g} s): the "
                     "collision would start after its end.")
    lines.append("")
    for lv in summary["levels"]:
        cols = [f"C{i + 1} {_axis(c['force'])} @ {c['start']:g} s"
                for i, c in enumerate(lv["collisions"])]
        lines += [f"### Error {lv['error_percent']:g} % of the sensor range", "",
                  "| Rule | calibrated on | " + "".join(f"{c} | " for c in cols)
                  + "false alarms | in alarm |",
                  "|---|---|" + "---|" * len(cols) + "---|---|"]
        for rule in (*RULES, "force_on_full_wrench"):
            for cal in CALIBRATIONS:
                r = lv["calibrations"][cal]["rules"][rule]
                name = RULE_LABELS.get(rule, "force-only score, F_e with moments (n/a)")
                if force_only(rule):
                    name += " (F_e without moments)"
                cal_name = {"task": "task (F_e)", "free": "free motion"}[cal]
                cells = [_cell(r, i) for i in range(len(cols))]
                lines.append(f"| {name} | {cal_name} | " + "".join(f"{c} | " for c in cells)
                             + f"{r['false_alarms']} | {100 * r['alarm_time_share']:.0f} % |")
        lines.append("")
    return "\n".join(lines)


def _axis(force) -> str:
    f = np.asarray(force, float)
    i = int(np.argmax(np.abs(f)))
    return ("x", "y", "z")[i] if np.count_nonzero(np.abs(f) > 1e-9) == 1 else "F"


def default_jobs() -> int:
    return max(1, min(2, os.cpu_count() or 1))
