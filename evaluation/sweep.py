"""`nullguard evaluate --sweep`: P(detect) of each paper collision against the sensor error,
over many noise seeds, every rule side by side, with false alarms per hour on held-out data.

Why one simulation per scenario is enough: in `sim` the joint controller is fed the true
state and the sensor error models change only what is reported (`sim.engine`); with the
paper's sensors (error on τ_m only, no encoder or velocity noise) the measured torque of a
run at X % error with seed s is exactly τ_cmd + (X / 100) · R · u_s, u_s drawn from the
same generator stream as `sim.sensors` uses, along a trajectory that does not depend on X
or s. So each scenario is simulated once at 0 % error and every (level, seed) is that
trajectory with its own noise (`tests/test_sweep.py` checks it bit for bit against
`sim.run_scenario`). Held-out collision-free data is likewise the collision-free task run
(F_e kept) replayed with many independent noise seeds.

Per error level:
- calibration: `detector.calibrate(model, …, config=DetectorConfig(rule=R), margin=1.25)` on
  the collision-free task run with noise seed `CAL_SEED` (every seed of this list is
  offset per level by `level_seed`, so that the levels are independent draws), as `evaluation` does everywhere
  (full 6-D null space, and force-only on the force-only wrench); plus the combined rule
  calibrated for `FA_TARGET` false alarms per hour (`false_alarms_per_hour`);
- scored: the paper scenario with noise seeds 0 … seeds − 1; per rule the Detector's own
  collision alarm (debounce 2, released after 0.1 s below 0.8; `metrics.alarm_trace`,
  which is the Detector's latch, on the rule's ratio trace from `detector.replay_stats`,
  which is `replay`'s), P(detect) per collision with a Wilson 95 % interval, delays p50 / p90,
  and the false alarms outside the collision windows;
- held-out: the collision-free task run with noise seeds `HELDOUT_SEED` + i until
  `heldout_min` minutes, false collision alarms per hour;
- a reference that no rule can be: matched filters told each collision's shape in advance
  (`evaluation.oracle`), calibrated and scored the same way, and the deflection d of each
  collision with Φ(d − u): what the data allow under this protocol.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np

from detector import BASE_RULES, DetectorConfig, calibrate, replay_stats
from detector.calibration import unobservable_joints
from detector.errors import ConfigError
from detector.replay import TrajectoryTerms, replay

from .common import (
    MARGIN,
    check_levels,
    force_only_wrench,
    map_levels,
    model_for,
    thresholds,
    without_collisions,
)
from .metrics import GRACE_S, HOLD_S, SKIP_S, alarm_trace, outcome
from .oracle import Oracle

LEVELS = (0.0, 0.5, 1.0, 2.0, 5.0, 10.0)
CAL_SEED = 1000
HELDOUT_SEED = 100_000
LEVEL_SEED_STRIDE = 10_000_000  # every level draws its own noise (see `level_seed`)
FA_TARGET = 1.0  # [1/h] for the rate-calibrated combined rule
CHUNK = 25  # noise draws replayed per call (memory: CHUNK × T × n doubles)
# rule: (calibration key, column of BASE_RULES, label); "full" = 6-D task on the paper F_e,
# "force" = force-only null space on the force-only F_e, "fa" = full, rate-calibrated
SWEEP_RULES = {
    "rows": ("full", "rows", "paper per-row rule on N"),
    "score": ("full", "score", "normalized null-space score"),
    "residual": ("full", "residual", "plain residual on τ_ext"),
    "cusum": ("full", "cusum", "CUSUM (whitened s)"),
    "glr": ("full", "glr", "matched-window GLR bank"),
    "combined": ("full", "combined", "combined: score or CUSUM"),
    "combined_glr": ("full", "combined_glr", "combined: score or GLR"),
    "combined_fa": ("fa", "combined", f"combined, calibrated for {FA_TARGET:g} FA/h"),
    "force": ("force", "score", "force-only score (F_e without moments)"),
    "force_combined": ("force", "combined", "force-only combined (F_e without moments)"),
    "oracle": ("oracle", "oracle", "reference: matched filters told each collision's shape"),
}


def _check_sensors(sc) -> None:
    s = sc.sensors
    extra = (np.any(np.asarray(s.tau_bias)) or np.any(np.asarray(s.tau_noise_std))
             or s.tau_quantum or s.encoder_quantum or s.velocity_noise_std
             or s.error_bandwidth_hz)
    if extra:
        raise ConfigError(f"the sweep replays one trajectory with many noise draws: scenario "
                          f"{sc.name} must have white error on τ_m only (see evaluation.sweep)")


def noise_torques(tau_cmd: np.ndarray, torque_range: np.ndarray, error_dist: str,
                  level: float, seeds) -> np.ndarray:
    """τ_m (S, T, n) of a run simulated at 0 % error (τ_cmd (T, n)) at `level` % error for
    each seed: the error stream of `sim.sensors` (the first of the run's three spawned
    generators), the same expression, so the same numbers."""
    out = np.empty((len(seeds), *tau_cmd.shape))
    for i, seed in enumerate(seeds):
        if level <= 0:
            out[i] = tau_cmd
            continue
        rng = np.random.default_rng(np.random.SeedSequence(int(seed)).spawn(3)[0])
        u = rng.uniform(-1.0, 1.0, tau_cmd.shape) if error_dist == "uniform" \
            else rng.standard_normal(tau_cmd.shape)
        out[i] = tau_cmd + (level / 100.0) * torque_range * u
    return out


def level_seed(level: float, seed: int) -> int:
    """The noise seed of draw `seed` at `level` %. Each level gets its own seeds: with the
    same seed the draws of two levels differ only by a scale, and the whitened statistics
    are scale-invariant, so every level would repeat the same calibration draw and the same
    held-out alarms (the sweep showed one identical held-out alarm at every level)."""
    return round(level * 100) * LEVEL_SEED_STRIDE + int(seed)


def _torque_range(model, sc) -> np.ndarray:
    r = sc.sensors.torque_range
    return np.asarray(model.effort_limit if r is None else r, float)


def _ratio(stats: np.ndarray, col: str) -> np.ndarray:
    if col == "oracle":
        return stats[..., 0]
    if col == "combined_glr":
        return np.maximum(stats[..., BASE_RULES.index("score")],
                          stats[..., BASE_RULES.index("glr")])
    return stats[..., BASE_RULES.index(col)]


def _wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    if n == 0:
        return (math.nan, math.nan)
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (max(0.0, c - h), min(1.0, c + h))


class _Run:
    """One scenario's 0 % recording with its dynamics terms (computed once)."""

    def __init__(self, model, rec, task_dims):
        self.rec = rec
        self.terms = TrajectoryTerms(model, rec.q, rec.dq, task_dims)

    def stats(self, model, cfg, taus) -> np.ndarray:
        return replay_stats(model, self.rec.t, self.rec.q, self.rec.dq, taus, cfg, self.terms)

    def null_coords(self, model, cfg, taus) -> np.ndarray:
        """(S, T, k) null-space coordinates s of each τ_m draw (`replay`)."""
        r = self.rec
        reps = [replay(model, r.t, r.q, r.dq, tau, cfg) for tau in taus]
        k = int(np.median(reps[0].null_dim))
        return np.stack([rep.s[:, :k] for rep in reps])

    def oracle_stats(self, model, oracle: Oracle, cfg, taus) -> np.ndarray:
        """(S, T, 1): the oracle's ratio trace per draw, in `_ratio`'s layout."""
        return np.stack([oracle.ratio(s) for s in self.null_coords(model, cfg, taus)])[..., None]


def run_level(level: float, recs_path: str, seeds: int, heldout_min: float,
              fa_per_hour: float = FA_TARGET) -> dict:
    """Calibrate, score and count held-out false alarms at one error level (a worker)."""
    import sim

    t0 = time.perf_counter()
    recs = {k: sim.Recording.load(Path(recs_path) / f"{k}.npz")
            for k in ("test", "cal", "test_f", "cal_f")}
    sc = sim.load_scenario("paper")
    model = model_for(sc.robot)
    R = _torque_range(model, sc)

    def taus(rec, sds):
        return noise_torques(rec.tau_cmd, R, sc.sensors.error_dist, level,
                             [level_seed(level, s) for s in sds])

    def cal(rec, task_dims, **kw):
        tau = taus(rec, [CAL_SEED])[0]
        return calibrate(model, rec.t, rec.q, rec.dq, tau,
                         config=DetectorConfig(rule="combined", task_dims=task_dims),
                         margin=MARGIN, **kw)

    cfgs = {"full": cal(recs["cal"], None), "force": cal(recs["cal_f"], "force"),
            "fa": cal(recs["cal"], None, false_alarms_per_hour=fa_per_hour)}
    # (scored run, held-out run) per calibration key
    runs = {"full": (_Run(model, recs["test"], None), _Run(model, recs["cal"], None)),
            "force": (_Run(model, recs["test_f"], "force"), _Run(model, recs["cal_f"], "force"))}
    runs["fa"] = runs["full"]
    iv = recs["test"].collision_intervals()
    t = recs["test"].t
    # the reference: matched filters told each collision's shape (evaluation.oracle), with
    # the full calibration's AR(1) coefficient and the same calibration draw
    full = cfgs["full"]
    s0 = runs["full"][0].null_coords(model, full, [recs["test"].tau_cmd])[0]
    s_cal = runs["full"][1].null_coords(model, full, taus(recs["cal"], [CAL_SEED]))[0]
    oracle = Oracle(t, s0, iv, recs["cal"].t, s_cal, float(np.atleast_1d(full.ar_coef)[0]),
                    MARGIN)

    def level_stats(key, run, draws):
        if key == "oracle":
            return run.oracle_stats(model, oracle, full, draws)
        return run.stats(model, cfgs[key], draws)

    keys = (*cfgs, "oracle")
    runs["oracle"] = runs["full"]
    per_rule: dict = {r: {"detected": np.zeros(len(iv), int), "delays": [[] for _ in iv],
                          "false_alarms_scored": 0, "heldout_false_alarms": 0}
                      for r in SWEEP_RULES}
    for key in keys:
        rules = [r for r, (k, _, _) in SWEEP_RULES.items() if k == key]
        stats = level_stats(key, runs[key][0], taus(runs[key][0].rec, range(seeds)))
        for rule in rules:
            col = SWEEP_RULES[rule][1]
            for s in range(seeds):
                o = outcome(t, _ratio(stats[s], col), iv)
                d = per_rule[rule]
                d["detected"] += np.asarray(o.detected, int)
                for c, ms in enumerate(o.delay_ms):
                    if ms is not None:
                        d["delays"][c].append(ms)
                d["false_alarms_scored"] += len(o.false_alarms)
    n_held = max(1, math.ceil(heldout_min * 60.0 / (t[-1] - t[0] - SKIP_S)))
    held_s = 0.0
    for start in range(0, n_held, CHUNK):
        sds = [HELDOUT_SEED + i for i in range(start, min(n_held, start + CHUNK))]
        for key in keys:
            rules = [r for r, (k, _, _) in SWEEP_RULES.items() if k == key]
            run = runs[key][1]
            stats = level_stats(key, run, taus(run.rec, sds))
            th = run.rec.t
            keep = th - th[0] >= SKIP_S
            for rule in rules:
                col = SWEEP_RULES[rule][1]
                for s in range(len(sds)):
                    r = np.where(keep, _ratio(stats[s], col), 0.0)
                    per_rule[rule]["heldout_false_alarms"] += len(alarm_trace(th, r)[0])
        held_s += len(sds) * float(np.count_nonzero(keep)) * (th[1] - th[0])
    out_rules = {}
    for rule, d in per_rule.items():
        out_rules[rule] = {
            "p_detect": [k / seeds for k in d["detected"].tolist()],
            "ci95": [_wilson(k, seeds) for k in d["detected"].tolist()],
            "delay_ms_p50": [float(np.percentile(x, 50)) if x else None for x in d["delays"]],
            "delay_ms_p90": [float(np.percentile(x, 90)) if x else None for x in d["delays"]],
            "false_alarms_scored": d["false_alarms_scored"],
            "heldout_false_alarms": d["heldout_false_alarms"],
            "heldout_false_alarms_per_hour": d["heldout_false_alarms"] / (held_s / 3600.0),
        }
    return {"error_percent": level, "seeds": seeds, "heldout_min": held_s / 60.0,
            "heldout_runs": n_held, "rules": out_rules,
            "thresholds": {k: thresholds(c) for k, c in cfgs.items()},
            "oracle": {"deflection": oracle.deflection, "threshold": oracle.threshold,
                       "gaussian_bound": oracle.gaussian_bound()},
            "unobservable_joints": {k: unobservable_joints(model, recs["test"].q, c)
                                    for k, c in cfgs.items()},
            "wall_s": round(time.perf_counter() - t0, 1)}


def simulate(out: Path, sc=None) -> Path:
    """The four 0 % recordings the sweep replays (the paper scenario, or `sc`, a variant of
    it such as a cropped one; without collisions; and both with a force-only F_e), saved
    under out/recordings."""
    import sim

    sc = sc or sim.load_scenario("paper")
    _check_sensors(sc)
    d = out / "recordings"
    d.mkdir(parents=True, exist_ok=True)
    scf = force_only_wrench(sc)
    for name, s in (("test", sc), ("cal", without_collisions(sc)), ("test_f", scf),
                    ("cal_f", without_collisions(scf))):
        path = d / f"{name}.npz"
        if not path.exists():
            sim.run_scenario(s, seed=0, error_percent=0.0).save(path)
    return d


def sweep(out: str | Path = "sweep_out", levels=LEVELS, seeds: int = 20,
          heldout_min: float = 30.0, jobs: int = 2, progress: bool = True,
          figures: bool = True, fa_per_hour: float = FA_TARGET) -> dict:
    """Run every level in `jobs` processes; write sweep.json, sweep.md and the figure."""
    levels = tuple(float(x) for x in levels)
    check_levels(levels)  # before any simulation (a level takes minutes)
    if int(seeds) != seeds or seeds < 1:
        raise ConfigError(f"--seeds must be a whole number >= 1, got {seeds}")
    if not (np.isfinite(heldout_min) and heldout_min > 0):
        raise ConfigError(f"--heldout-min must be a positive number of minutes, got "
                          f"{heldout_min:g}")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    rdir = simulate(out)
    args = (str(rdir), int(seeds), float(heldout_min), float(fa_per_hour))

    def write(done: dict) -> dict:
        """sweep.json / sweep.md with the levels done so far, in ascending order (a long
        sweep that is stopped keeps its finished levels)."""
        summary = {
            "scenario": "paper", "seeds": seeds, "heldout_min_per_level": heldout_min,
            "calibration_seed": CAL_SEED, "margin": MARGIN, "fa_target_per_hour": fa_per_hour,
            "conventions": {"grace_s": GRACE_S, "hold_s": HOLD_S, "debounce": 2,
                            "noise": "one 0 % simulation per scenario, independent noise "
                                     "draws on τ_m, own seeds per level (see evaluation.sweep)"},
            "rules": {r: v[2].replace(f"{FA_TARGET:g} FA/h", f"{fa_per_hour:g} FA/h")
                      for r, v in SWEEP_RULES.items()},
            "levels": [done[lv] for lv in sorted(done)],
            "levels_requested": sorted(levels),
            "wall_time_s": round(time.perf_counter() - t0, 1)}
        (out / "sweep.json").write_text(json.dumps(summary, indent=1))
        (out / "sweep.md").write_text(markdown(summary))
        return summary

    done = map_levels(run_level, levels, args, jobs=jobs, progress=progress,
                      desc="sweep (error levels)", on_result=write)
    summary = write(done)
    if figures:
        from .figures import sweep_figure

        sweep_figure(summary, out / "sweep_pd_vs_error.png")
    return summary


def markdown(summary: dict) -> str:
    """Per level and rule: P(detect) of C1 / C2 / C3, delays p50 / p90, false alarms."""
    lines = [f"Paper scenario, {summary['seeds']} noise seeds per level; thresholds from "
             f"`calibrate(..., margin={summary['margin']})` on a collision-free task run "
             f"(noise seed {summary['calibration_seed']}) unless the rule says otherwise. "
             "P(detect) per collision [Wilson 95 % interval]; delays over the detections "
             "[ms]; FA scored = false alarms in all scored runs; FA/h = false collision "
             "alarms per hour on held-out collision-free task motion.", "",
             "| error | rule | C1 | C2 | C3 | delay p50 / p90 C1, C2, C3 [ms] | FA scored | "
             "FA/h held-out (min) |", "|---|---|---|---|---|---|---|---|"]

    def fmt(x):
        return "–" if x is None else f"{x:.0f}"

    for lv in summary["levels"]:
        for rule, r in lv["rules"].items():
            cells = [f"{p:.2f} [{lo:.2f}, {hi:.2f}]" for p, (lo, hi) in
                     zip(r["p_detect"], r["ci95"], strict=True)]
            delays = ", ".join(f"{fmt(a)}/{fmt(b)}" for a, b in
                               zip(r["delay_ms_p50"], r["delay_ms_p90"], strict=True))
            lines.append(f"| {lv['error_percent']:g} % | {summary['rules'][rule]} | "
                         + " | ".join(cells) + f" | {delays} | {r['false_alarms_scored']} | "
                         f"{r['heldout_false_alarms_per_hour']:.2f} ({lv['heldout_min']:.0f}) |")
    lines += ["", "The reference (`evaluation.oracle`): matched filters told each collision's "
              "shape in advance, thresholds max × margin on the same calibration run. d = "
              "deflection (whitened SNR of the whole collision, the Neyman-Pearson SNR), u = "
              "threshold, Φ(d − u) = P(detect) of a test told the collision's time too.", "",
              "| error | d C1, C2, C3 | u C1, C2, C3 | Φ(d − u) C1, C2, C3 |", "|---|---|---|---|"]
    for lv in summary["levels"]:
        o = lv.get("oracle")
        if o:
            lines.append(f"| {lv['error_percent']:g} % | "
                         + " | ".join(", ".join(f"{x:.2f}" if x < 1e4 else f"{x:.3g}"
                                                for x in o[key])
                                      for key in ("deflection", "threshold", "gaussian_bound"))
                         + " |")
    return "\n".join(lines) + "\n"
