"""`nullguard evaluate`: a seeded, resumable campaign of randomized scenarios.

Run i of a campaign with seed S draws everything from `numpy.random.default_rng([S, i])`:
the robot alternates through `robots` (default iiwa / panda; `--robot`, any preset or URDF
with its end-effector frame); the error level is one of `LEVELS` [% of each torque
sensor's range: the iiwa's real ratings, every other robot's URDF effort limits]; half of the runs
have a force-only task wrench (moments zero), half a full 6-D wrench; the scenario is
`sim.random_scenario` (random waypoints, sinusoid wrench up to 50 N / 10 Nm, 2 collisions on
random links / points / directions, 30-80 N, 0.1-0.4 s, random shapes).

Per run: the scenario, plus the same scenario without collisions (F_e kept, another noise
seed) for calibration (`evaluation.common`, the ``task`` calibration, the same for every
rule). Each rule's trace is scored with `evaluation.metrics` (peaks for the ROC, outcome at
the calibrated threshold, and the rise of the debounced statistic in each collision window
for delays at any threshold). Each collision's predicted null-space SNR comes from
`detector.detectability.snr` with the true F_c and the calibrated noise σ.

Runs are written one JSON per run to ``OUT/runs/`` as they finish; ``--resume`` skips
those present. `aggregate` pools them into ``campaign.json`` and figures.
"""

from __future__ import annotations

import itertools
import json
import multiprocessing as mp
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np

from detector import TrajectoryTerms
from detector.errors import ConfigError

from .common import (
    CAL_SEED_OFFSET,
    ROC_SCALES,
    RULE_LABELS,
    RULES,
    TASK_DIMS,
    calibrated_config,
    capped,
    force_only,
    intervals,
    model_for,
    replays_for,
    require_redundant,
    rule_ratio,
    scaled_ratios,
    strict_json,
    without_collisions,
)
from .metrics import (
    GRACE_S,
    auc,
    auc_interval,
    critical_scales,
    debounced,
    onset_scales,
    outcome,
    peaks,
    record_highs,
    roc,
    scale_at_fa,
    windows,
)

ROBOTS = ("iiwa", "panda")
LEVELS = (0.0, 0.5, 1.0, 2.0, 5.0, 10.0)
TORQUE_RANGE = {"iiwa": [176.0, 176.0, 110.0, 110.0, 110.0, 40.0, 40.0], "panda": None}
FA_RATES = (0.001, 0.01, 0.1)  # per 1-s collision-free segment
OPERATING_FA = 0.01
SNR_BINS = (0.0, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0, np.inf)
SNR_BOUNDS = (0.2, 0.5, 1.0)  # auc_bound: every collision of SNR ≥ x found, the rest as scored
# 2: the capped rules scored at a grid of threshold scales (critical_scales); 3: the ROC
# counts alarm starts (onset_scales), the version-2 peaks are kept beside (peak_pos / _neg)
VERSION = 3


def robot_arg(text: str, check: bool = True) -> tuple[str, str | None, tuple[str, ...]]:
    """(preset or URDF path, end-effector frame, locked joints) of one `--robot`: a preset
    name, or `PATH:FRAME` (a URDF and its end-effector frame), or `PATH.urdf:FRAME:J1,J2`
    (and the joints to hold at 0, e.g. a gripper's: for a file named *.urdf or *.xml);
    ConfigError / ModelError if it names no robot (`check`: also load the URDF and find the
    frame and the joints in it)."""
    from detector.robots import PRESETS, robot_spec
    from sim.generator import check_ratings
    from sim.robot import load_robot

    text = text.strip()
    if text in PRESETS:
        return text, None, ()
    low = text.lower()
    cut = max(low.rfind(".urdf:"), low.rfind(".xml:"))
    if cut >= 0:  # PATH.urdf:FRAME[:JOINTS]: the frame may hold a '/', the path a ':'
        end = low.index(":", cut)
        path, (frame, sep, joints) = text[:end], text[end + 1:].partition(":")
    else:  # another file name: PATH:FRAME
        (path, _, frame), sep, joints = text.rpartition(":"), "", ""
    locked = tuple(j.strip() for j in joints.split(",") if j.strip())
    if not path or not frame or (sep and not locked):
        raise ConfigError(f"--robot {text!r}: give a preset ({', '.join(PRESETS)}) or "
                          "URDF:EE_FRAME (a URDF path and its end-effector frame), or "
                          "URDF:EE_FRAME:JOINT,JOINT (and the joints to lock, e.g. a "
                          "gripper's)")
    if not check:
        return path, frame, locked
    urdf = robot_spec(path, frame).urdf_path()
    if not urdf.is_file():
        raise ConfigError(f"--robot {text!r}: no URDF at {urdf}")
    model = load_robot(path, frame, locked)[1]  # ModelError now if the frame is not in it
    try:
        require_redundant(model, "evaluate")
        check_ratings(model)  # its random scenarios are scaled to them
    except ConfigError as exc:
        raise ConfigError(f"--robot {text!r}: {exc}") from None
    return path, frame, locked


def robot_labels(robots: tuple[str, ...]) -> dict[str, str]:
    """The name each `--robot` goes by in a campaign's runs and tables: a preset's name, a
    URDF's file stem, or, where two robots would share one (kuka/model.urdf and
    ur/model.urdf, one URDF with two end-effector frames), `stem:FRAME`, else the text as
    given. Never two robots under one name: their runs would be pooled as one robot's."""
    def stem(text: str, frame: bool) -> str:
        path, ee, _locked = robot_arg(text, check=False)
        return path if ee is None else Path(path).stem + (f":{ee}" if frame else "")

    texts = list(dict.fromkeys(t.strip() for t in robots))
    labels = {t: stem(t, False) for t in texts}
    for level in (lambda t: stem(t, True), lambda t: t):
        clash = {v for v in labels.values() if list(labels.values()).count(v) > 1}
        labels = {t: level(t) if v in clash else v for t, v in labels.items()}
    return labels


def draw(index: int, seed: int, duration_s: float, robots: tuple[str, ...] = ROBOTS):
    """(scenario, sim seed, description) of run `index` (see the module docstring)."""
    import sim

    rng = np.random.default_rng([seed, index])
    text = robots[index % len(robots)].strip()
    robot, ee_frame, locked = robot_arg(text, check=False)
    level = float(rng.choice(LEVELS))
    force_task = bool(rng.random() < 0.5)
    sc = sim.random_scenario(int(rng.integers(2**31)), robot=robot, duration_s=duration_s,
                             n_collisions=2, max_moment=0.0 if force_task else 10.0,
                             error_percent=level, torque_range=TORQUE_RANGE.get(robot),
                             ee_frame=ee_frame, locked_joints=locked)
    info = {"index": index, "robot": robot_labels(robots)[text], "error_percent": level,
            "force_task": force_task}
    return sc, int(rng.integers(2**31)), info


def _rise(t, rd, a, b) -> list[list[float]]:
    """[[delay_ms, value], ...]: the record highs of the debounced ratio rd in [a, b]: the
    delay at threshold c is the first entry with value > c."""
    m = (t >= a) & (t <= b)
    return record_highs(t[m] - a, rd[m])


def _snr(model, rec, coll: dict, a: float, b: float, noise, task_dims) -> float:
    from detector.detectability import snr

    ks = np.flatnonzero((rec.t >= a) & (rec.t < b))[::5]
    vals = [snr(model, rec.q[k], coll["link"], coll["point"], rec.F_c[k], noise, task_dims)
            for k in ks if np.any(rec.F_c[k] != 0)]
    return float(max(vals)) if vals else 0.0


def _g5(values) -> list[float]:
    """Floats to 5 significant digits (the run JSONs)."""
    return [float(f"{v:.5g}") for v in values]


def run_one(index: int, seed: int, duration_s: float, robots: tuple[str, ...] = ROBOTS) -> dict:
    """Simulate, calibrate, replay and score run `index` (in a worker process)."""
    import sim

    t0 = time.perf_counter()
    sc, sim_seed, info = draw(index, seed, duration_s, robots)
    rec = sim.run_scenario(sc, seed=sim_seed)
    cal = sim.run_scenario(without_collisions(sc), seed=sim_seed + CAL_SEED_OFFSET)
    model = model_for(sc.robot)
    # the force-only rule is scored on force-only-task runs only: skip it elsewhere
    dims = (None, "force") if info["force_task"] else (None,)
    configs = {td: calibrated_config(model, cal, td) for td in dims}
    reps = replays_for(model, rec, configs)
    iv = intervals(rec)
    w = windows(iv)
    colls = []
    for c, (a, b) in zip(rec.collisions, iv, strict=True):
        colls.append({"link": c["link"], "point": c["point"], "force": c["force"],
                      "magnitude_n": float(np.linalg.norm(c["force"])), "start": c["start"],
                      "duration": c["duration"], "shape": c.get("shape", "rect"),
                      "snr": {td or "full": _snr(model, rec, c, a, b, configs[td].noise_std, td)
                              for td in dims}})
    rules = {}
    terms = {}
    for rule in RULES:
        if force_only(rule) and not info["force_task"]:
            continue
        r = rule_ratio(rule, reps)
        td = TASK_DIMS[rule]
        if capped(rule, configs[td]):  # its trace depends on the threshold (metrics)
            if td not in terms:
                terms[td] = TrajectoryTerms(model, rec.q, rec.dq, td)
            at = scaled_ratios(model, rec, configs[td], rule, ROC_SCALES, terms[td])
            peak_pos, peak_neg, rise = critical_scales(rec.t, at, ROC_SCALES, iv)
        else:
            at = r
            peak_pos, peak_neg = peaks(rec.t, r, iv)
            rd = debounced(r)
            rise = [_rise(rec.t, rd, a, b) for a, b in w]
        pos, neg = onset_scales(rec.t, at, ROC_SCALES, iv)  # the ROC counts alarm starts
        rules[rule] = {"pos": _g5(pos), "neg": _g5(neg), "peak_pos": _g5(peak_pos),
                       "peak_neg": _g5(peak_neg), "outcome": outcome(rec.t, r, iv).to_dict(),
                       "rise": rise}
    return {**info, "seed": seed, "sim_seed": sim_seed, "duration_s": duration_s,
            "scenario": sc.model_dump(mode="json"), "collisions": colls, "rules": rules,
            "noise_std": {td or "full": np.atleast_1d(configs[td].noise_std).tolist()
                          for td in dims},
            # the scores above are in units of these (per run): what a pooled ROC rescales
            "thresholds": {td or "full": {k: float(getattr(configs[td], k)) for k in (
                "score_threshold", "cusum_threshold", "glr_threshold")} for td in dims},
            "wall_s": round(time.perf_counter() - t0, 3), "version": VERSION}


def _urdf_sha256(robot: str) -> str:
    """SHA-256 of the URDF text of one `--robot` (a preset's too)."""
    from detector.robots import robot_spec
    from detector.wire import sha256_hex

    path, frame, _ = robot_arg(robot, check=False)
    return sha256_hex(robot_spec(path, frame).urdf_path().read_text(encoding="utf-8"))


def _write_json(path: Path, data: dict) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data))
    tmp.replace(path)


def evaluate(out: str | Path = "evaluate_out", runs: int = 240, seed: int = 0, jobs: int = 2,
             resume: bool = False, duration_s: float = 4.0, progress: bool = True,
             figures: bool = True, robots: tuple[str, ...] = ROBOTS) -> dict:
    """Run the missing runs of the campaign in `jobs` processes, then `aggregate`; run i is
    on `robots[i % len(robots)]` (presets, or URDF:EE_FRAME[:LOCKED,JOINTS])."""
    robots = tuple(robots)
    if not robots:
        raise ConfigError("--robot: give at least one robot")
    for text in robots:  # a wrong one fails here, not in every worker
        robot_arg(text)
    if runs < 1:
        raise ConfigError(f"--runs must be at least 1, got {runs}")
    if not (np.isfinite(duration_s) and duration_s > 0):
        raise ConfigError(f"--duration must be a positive number of seconds, got {duration_s}")
    out = Path(out)
    rdir = out / "runs"
    rdir.mkdir(parents=True, exist_ok=True)
    manifest = {"seed": seed, "duration_s": duration_s, "version": VERSION,
                "robots": list(robots), "urdf_sha256": {r: _urdf_sha256(r) for r in robots}}
    mpath = out / "manifest.json"
    existing = sorted(rdir.glob("run_*.json"))
    if existing and not resume:
        raise ConfigError(f"{rdir} already holds {len(existing)} runs: pass --resume to "
                          "continue that campaign or choose another --out")
    if mpath.exists():
        # (older manifests: no "robots", no "urdf_sha256")
        old = {"robots": list(ROBOTS), "urdf_sha256": manifest["urdf_sha256"],
               **json.loads(mpath.read_text())}
        changed = [r for r in robots if old["urdf_sha256"].get(r, manifest["urdf_sha256"][r])
                   != manifest["urdf_sha256"][r]]
        if resume and changed:
            raise ConfigError(f"cannot resume: the URDF of --robot {changed[0]} changed since "
                              f"{mpath} was written (its runs would mix two robots); choose "
                              "another --out")
        if resume and old != manifest:
            raise ConfigError(f"cannot resume: {mpath} was written for {old}, now {manifest}")
    _write_json(mpath, manifest)
    done = {int(p.stem.split("_")[1]) for p in existing}
    todo = [i for i in range(runs) if i not in done]
    t0 = time.perf_counter()
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=runs, initial=runs - len(todo), desc="evaluate (runs)", unit="run")

    def save(res: dict) -> None:
        _write_json(rdir / f"run_{res['index']:05d}.json", res)
        if bar is not None:
            bar.update()

    if jobs <= 1:
        for i in todo:
            save(run_one(i, seed, duration_s, robots))
    elif todo:
        with ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn")) as ex:
            futs = [ex.submit(run_one, i, seed, duration_s, robots) for i in todo]
            for f in as_completed(futs):
                save(f.result())
    if bar is not None:
        bar.close()
    wall = time.perf_counter() - t0
    summary = aggregate(out, runs=runs, figures=figures)
    summary["wall_time_s"] = round(wall, 1)
    summary["runs_this_call"] = len(todo)
    summary["jobs"] = jobs
    _write_json(out / "campaign.json", strict_json(summary))
    (out / "campaign.md").write_text(markdown_summary(summary))
    return summary


def _delay(rise: list, c: float) -> float | None:
    for d, v in rise:
        if v > c:
            return d
    return None


def _pool(results: list[dict], rule: str, robot: str | None = None,
          error: float | None = None, peak: bool = False):
    """(positives, negatives, SNR per collision, rises) of `rule` over the runs selected;
    `peak`: the version-2 values (`peak_pos`, `peak_neg`) instead of the ROC's."""
    pos, neg, snr, rises = [], [], [], []
    key = "force" if force_only(rule) else "full"
    for r in results:
        if force_only(rule) and not r["force_task"]:
            continue  # the force-only null space is immune to forces only
        if robot is not None and r["robot"] != robot:
            continue
        if error is not None and r["error_percent"] != error:
            continue
        rr = r["rules"][rule]
        pos += rr["peak_pos" if peak else "pos"]
        neg += rr["peak_neg" if peak else "neg"]
        rises += rr["rise"]
        snr += [c["snr"][key] for c in r["collisions"]]
    return np.array(pos), np.array(neg), np.array(snr), rises


def aggregate(out: str | Path, runs: int | None = None, figures: bool = True) -> dict:
    """Pool the per-run JSONs of `out` into per-rule statistics (and figures)."""
    out = Path(out)
    paths = sorted((out / "runs").glob("run_*.json"))
    results = [json.loads(p.read_text()) for p in paths]
    if runs is not None:
        results = [r for r in results if r["index"] < runs]
    if not results:
        raise ConfigError(f"no runs in {out / 'runs'}")
    robots = list(dict.fromkeys(r["robot"] for r in results))  # in the order of the runs
    summary: dict = {
        "runs": len(results), "collisions": int(sum(len(r["collisions"]) for r in results)),
        "collision_free_segments_s": int(sum(len(r["rules"]["score"]["neg"])
                                             for r in results)),
        "robots": {rb: sum(r["robot"] == rb for r in results) for rb in robots},
        "force_task_runs": sum(r["force_task"] for r in results),
        "conventions": {
            "grace_s": GRACE_S, "false_alarm_unit": "share of 1-s collision-free segments "
            "with an alarm", "operating_point_fa": OPERATING_FA,
            "force_rule": "scored on the force-only-task runs only",
            "calibration": "per run: same scenario, collisions removed, F_e kept, other "
                           "noise seed; max × 1.25"},
        "rules": RULE_LABELS, "auc": {}, "auc_by_robot": {}, "auc_force_task_runs": {},
        "p_d_at_fa": {}, "delay_ms_at_operating_point": {}, "p_d_vs_snr": {},
        "as_calibrated": {}, "roc": {}, "run_wall_s": {}, "auc_by_error_percent": {}}
    levels = sorted({r["error_percent"] for r in results})
    walls = np.array([r["wall_s"] for r in results])
    summary["run_wall_s"] = {"median": float(np.median(walls)), "sum": float(walls.sum())}
    force_runs = [r for r in results if r["force_task"]]
    for rule in RULES:
        pos, neg, snr, rises = _pool(results, rule)
        cur = roc(pos, neg)
        summary["roc"][rule] = {k: cur[k] for k in ("p_fa", "p_d")}
        summary["auc"][rule] = cur["auc"]
        sel = [r for r in results if rule in r["rules"]]
        summary.setdefault("auc_ci95", {})[rule] = auc_interval(
            [r["rules"][rule]["pos"] for r in sel], [r["rules"][rule]["neg"] for r in sel])
        if all("peak_pos" in r["rules"][rule] for r in sel):
            # version 2's ROC (the largest ρ anywhere in a segment), from the same runs
            summary.setdefault("auc_peaks", {})[rule] = auc(*_pool(results, rule, peak=True)[:2])
        # where the physics lets a rule see the collision, and this rule's AUC if every
        # collision of predicted SNR ≥ x were found above every segment (the rest as scored)
        seen = snr >= 1.0
        summary.setdefault("auc_by_snr", {})[rule] = {
            "below 1": auc(pos[~seen], neg) if (~seen).any() else None,
            "1 and above": auc(pos[seen], neg) if seen.any() else None}
        summary.setdefault("auc_bound", {})[rule] = {
            str(x): auc(np.where(snr >= x, np.inf, pos), neg) for x in SNR_BOUNDS}
        summary["auc_by_robot"][rule] = {rb: auc(*_pool(results, rule, rb)[:2]) for rb in robots}
        summary["auc_by_error_percent"][rule] = {
            str(e): auc(*_pool(results, rule, error=e)[:2]) for e in levels}
        summary["auc_force_task_runs"][rule] = auc(*_pool(force_runs, rule)[:2])
        summary["p_d_at_fa"][rule] = {
            str(fa): float(np.mean(pos > scale_at_fa(neg, fa))) if pos.size else None
            for fa in FA_RATES}
        c = scale_at_fa(neg, OPERATING_FA)
        delays = [d for d in (_delay(x, c) for x in rises) if d is not None]
        summary["delay_ms_at_operating_point"][rule] = {
            "threshold_scale": c, "detected": len(delays), "of": len(rises),
            **({f"p{p}": float(np.percentile(delays, p)) for p in (50, 90, 99)} if delays
               else {})}
        hit = pos > c
        bins = []
        for lo, hi in itertools.pairwise(SNR_BINS):
            m = (snr >= lo) & (snr < hi)
            bins.append({"snr_lo": lo, "snr_hi": None if np.isinf(hi) else hi,
                         "n": int(m.sum()), "p_d": float(hit[m].mean()) if m.any() else None})
        summary["p_d_vs_snr"][rule] = bins
        det = fa = segs = 0
        for r in results:
            if force_only(rule) and not r["force_task"]:
                continue
            o = r["rules"][rule]["outcome"]
            det += sum(o["detected"])
            fa += o["false_alarms"]
            segs += len(r["rules"][rule]["neg"])
        summary["as_calibrated"][rule] = {"p_d": det / max(len(rises), 1),
                                          "false_alarms_per_s": fa / max(segs, 1)}
    if figures:
        from . import figures as fig

        fig.campaign_figures(summary, out)
    return summary


def markdown_summary(summary: dict) -> str:
    """The campaign's per-rule numbers as a Markdown table."""
    fas = [str(x) for x in FA_RATES]
    robots = list(summary["robots"])
    head = ("| rule | AUC | " + "".join(f"AUC {rb} | " for rb in robots)
            + "AUC force-task runs | " + " | ".join(f"P_D @ P_FA {fa}" for fa in fas)
            + " | delay p50 / p90 [ms] | as calibrated: P_D, FA/s |")
    lines = [head, "|---" * (5 + len(robots) + len(fas)) + "|"]

    def f(x) -> str:
        return "–" if x is None or (isinstance(x, float) and np.isnan(x)) else f"{x:.3f}"

    for rule in RULES:
        d = summary["delay_ms_at_operating_point"][rule]
        ac = summary["as_calibrated"][rule]
        cells = [RULE_LABELS[rule], f(summary["auc"][rule]),
                 *(f(summary["auc_by_robot"][rule][rb]) for rb in robots),
                 f(summary["auc_force_task_runs"][rule]),
                 *(f(summary["p_d_at_fa"][rule][fa]) for fa in fas),
                 " / ".join(f"{d[p]:.0f}" if p in d else "–" for p in ("p50", "p90")),
                 f"{ac['p_d']:.2f}, {ac['false_alarms_per_s']:.3f}"]
        lines.append("| " + " | ".join(cells) + " |")
    if summary.get("auc_ci95"):
        lines += ["", "AUC with a 95 % bootstrap interval (2 000 draws of whole runs, "
                  "`metrics.auc_interval`):", "", "| rule | AUC | 95 % interval |",
                  "|---|---|---|"]
        for rule in RULES:
            lo, hi = summary["auc_ci95"][rule]
            lines.append(f"| {RULE_LABELS[rule]} | {f(summary['auc'][rule])} | "
                         f"{f(lo)} – {f(hi)} |")
    by_error = summary.get("auc_by_error_percent") or {}
    levels = list(next(iter(by_error.values()), {}))
    if levels:
        lines += ["", "AUC per error level [% of the sensor range] (runs at that level):", "",
                  "| rule | " + " | ".join(f"{e} %" for e in levels) + " |",
                  "|---" * (1 + len(levels)) + "|"]
        for rule in RULES:
            lines.append(f"| {RULE_LABELS[rule]} | "
                         + " | ".join(f(by_error[rule][e]) for e in levels) + " |")
    if summary.get("auc_bound"):
        xs = list(next(iter(summary["auc_bound"].values())))
        lines += ["", "AUC against the collisions' predicted null-space SNR (per sample, "
                  "`detector.detectability.snr`), and the AUC each rule would reach if it "
                  "found every collision of SNR ≥ x above every segment (the others as "
                  "scored): what is left to gain above that SNR:", "",
                  "| rule | SNR < 1 | SNR ≥ 1 | "
                  + " | ".join(f"all of SNR ≥ {x} found" for x in xs) + " |",
                  "|---" * (3 + len(xs)) + "|"]
        for rule in RULES:
            b, by = summary["auc_bound"][rule], summary["auc_by_snr"][rule]
            lines.append(f"| {RULE_LABELS[rule]} | {f(by['below 1'])} | {f(by['1 and above'])} | "
                         + " | ".join(f(b[x]) for x in xs) + " |")
    if summary.get("auc_peaks"):
        lines += ["", "AUC by how the ROC counts, from the same runs: an alarm that starts in "
                  "a window or segment (`metrics.onset_scales`, the tables above) against the "
                  "largest ρ anywhere in it (`metrics.peaks`, campaign version 2):", "",
                  "| rule | alarm starts | largest ρ |", "|---|---|---|"]
        for rule in RULES:
            lines.append(f"| {RULE_LABELS[rule]} | {f(summary['auc'][rule])} | "
                         f"{f(summary['auc_peaks'].get(rule))} |")
    lines += ["", few_runs_note(summary)]
    return "\n".join(lines) + "\n"


#: below this many runs a campaign's figures are a smoke test, and its tables say so
FEW_RUNS = 40


def few_runs_note(summary: dict) -> str:
    """What the tables rest on: runs, collisions, collision-free seconds, force-task runs;
    with fewer than FEW_RUNS runs, that they are no statistics yet."""
    runs, colls = summary["runs"], summary["collisions"]
    text = (f"From {runs} runs: {colls} collisions, {summary['collision_free_segments_s']} "
            f"collision-free 1-s segments, {summary['force_task_runs']} force-task runs (the "
            "force-only rule is scored on those alone).")
    if runs < FEW_RUNS:
        text += (f" **Too few runs for statistics:** a P_D moves by 1/{max(colls, 1)} per "
                 "collision and a false-alarm rate by one segment, so the operating point and "
                 "the as-calibrated figures may disagree; run the default 240 (`--runs`).")
    return text
