"""What reproduce and evaluate share: the rules compared, scenario variants, calibration.

Rules (each is a ratio trace statistic / threshold from `detector.replay`):

- ``rows``: the paper's per-row rule on N (full 6-D task wrench);
- ``score``: nullguard's normalized null-space score (full 6-D task wrench);
- ``residual``: the plain residual threshold on τ_ext (the method for free motion);
- ``cusum``, ``glr``, ``combined``: the sequential rules on the whitened null-space
  coordinates and the combined rule (score or CUSUM), see `detector.decision`;
- ``force``, ``force_combined``: the normalized score and the combined rule in the null
  space of a force-only task (`task_dims='force'`, 4-D on a 7-DOF arm); it is immune only
  to end-effector *forces*, so it applies where the task wrench has no moments.

Calibration, the same for every rule (`detector.calibrate`, documented there): on a
collision-free recording, per-joint noise σ is fitted from N and each rule's threshold is
the maximum of its statistic over that recording (`false_alarm_rate` = 0, after the first
50 ms) times `MARGIN` = 1.25. Which collision-free recording is a choice we always state:
``task`` = the same scenario with the collisions removed (same F_e), another noise seed;
``free`` = the same trajectory with the collisions AND the end-effector wrench removed
(free motion), another noise seed, same error level.
"""

from __future__ import annotations

import dataclasses
from functools import cache
from typing import Any

import numpy as np

from detector import (
    BASE_RULES,
    DetectorConfig,
    Replay,
    RobotModel,
    TrajectoryTerms,
    calibrate,
    replay,
    replay_stats,
)
from detector.errors import ConfigError

RULES = ("rows", "score", "residual", "cusum", "glr", "combined", "force", "force_combined")
RULE_LABELS = {
    "rows": "paper per-row rule on N",
    "score": "normalized null-space score",
    "residual": "plain residual on τ_ext",
    "cusum": "CUSUM (whitened s)",
    "glr": "matched-window GLR bank",
    "combined": "combined: score or CUSUM",
    "force": "force-only null-space score",
    "force_combined": "force-only combined",
}
RULE_COLORS = {"rows": "tab:blue", "score": "tab:green", "residual": "tab:red",
               "cusum": "tab:olive", "glr": "tab:cyan", "combined": "k",
               "force": "tab:purple", "force_combined": "tab:pink"}
TASK_DIMS = {"rows": None, "score": None, "residual": None, "cusum": None, "glr": None,
             "combined": None, "force": "force", "force_combined": "force"}
BASE_RULE = {"rows": "rows", "score": "score", "residual": "residual", "cusum": "cusum",
             "glr": "glr", "combined": "combined", "force": "score",
             "force_combined": "combined"}
#: threshold scales at which the rules that depend on their threshold (`capped`) are run
#: for `evaluation.metrics.critical_scales`
ROC_SCALES = np.geomspace(0.05, 2000.0, 48)
MARGIN = 1.25
FALSE_ALARM_RATE = 0.0
CAL_SEED_OFFSET = 1000


def strict_json(x: Any) -> Any:
    """`x` with every non-finite float replaced by None: JSON has no inf or NaN (Python
    writes bare NaN, which JavaScript and strict parsers refuse); here NaN means "no value"
    (an AUC without collisions, a delay without detections)."""
    if isinstance(x, dict):
        return {k: strict_json(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [strict_json(v) for v in x]
    if isinstance(x, float | np.floating) and not np.isfinite(x):
        return None
    return x


def require_redundant(model: RobotModel, what: str) -> None:
    """ConfigError unless `model` has more joints than a full wrench has axes: `what`
    (reproduce, evaluate) scores the full-task rules beside the force-only ones, and a 6-D
    task leaves no null space on a 6-joint arm."""
    if model.n <= 6:
        raise ConfigError(
            f"{what}: {model.name} has {model.n} joints, and the method's full 6-D task leaves "
            f"no null space on it; {what} scores the full-task rules beside the force-only "
            "ones, so it needs a redundant arm (7 joints or more). A 6-joint arm can be "
            "watched with a task of fewer axes: nullguard detect / analyze with "
            "--detector-config '{\"task_dims\": \"force\"}'")


@cache
def model_for(robot: Any) -> RobotModel:
    """The detector's model of a robot (cached per process): a preset by name, or a
    scenario's `[robot]` (`sim.scenario.RobotConfig`: a preset or a URDF with its
    end-effector frame, and the joints it locks), the robot the simulator ran."""
    if isinstance(robot, str):
        return RobotModel.preset(robot)
    from sim.robot import load_robot  # the simulator's own way from a [robot] to its model

    model = load_robot(robot.urdf or robot.name, robot.ee_frame, tuple(robot.locked_joints))[1]
    model.name = robot.name
    return model


def arrays(rec) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(t, q, dq, tau_m) of a `sim.Recording`: what the detector sees."""
    return rec.t, rec.q, rec.dq, rec.tau_m


def intervals(rec) -> list[tuple[float, float]]:
    return [(float(a), float(b)) for a, b in rec.collision_intervals()]


def without_collisions(sc):
    """The same `sim.Scenario` with every collision removed."""
    return sc.with_changes(collisions=[])


def free_motion(sc):
    """The same trajectory with no collisions and no end-effector wrench."""
    return sc.with_changes(collisions=[], wrench={"kind": "none"})


def force_only_wrench(sc):
    """The same scenario with the end-effector moments of a sinusoid wrench set to zero."""
    w = sc.wrench.model_dump()
    amp = np.broadcast_to(np.asarray(w["amplitude"], float), (6,)).copy()
    off = np.broadcast_to(np.asarray(w["offset"], float), (6,)).copy()
    amp[3:], off[3:] = 0.0, 0.0
    w.update(amplitude=amp.tolist(), offset=off.tolist())
    if w["kind"] == "constant" and w["wrench"] is not None:
        w["wrench"] = [*w["wrench"][:3], 0.0, 0.0, 0.0]
    return sc.with_changes(wrench=w, name=f"{sc.name}_force_only")


def calibrated_config(model: RobotModel, cal_rec, task_dims=None,
                      gain: float | None = None) -> DetectorConfig:
    """Thresholds of every base rule calibrated on `cal_rec` (see the module docstring);
    `gain`: observer gain [1/s] (default: DetectorConfig's)."""
    base = DetectorConfig(task_dims=task_dims) if gain is None else \
        DetectorConfig(task_dims=task_dims, gain=float(gain))
    return calibrate(model, *arrays(cal_rec), config=base, false_alarm_rate=FALSE_ALARM_RATE,
                     margin=MARGIN)


def thresholds(cfg: DetectorConfig) -> dict:
    """The calibrated thresholds and noise model of a config, JSON-ready (DetectorConfig
    fields: `DetectorConfig.from_dict` takes them back)."""
    d = dataclasses.asdict(cfg)
    return {k: d[k] for k in ("noise_std", "score_threshold", "row_threshold",
                              "residual_threshold", "task_dims", "gain", "ar_coef",
                              "innovation_std", "cusum_threshold", "glr_threshold")}


def force_only(rule: str) -> bool:
    """True for the rules of the force-only null space (scored where F_e has no moments)."""
    return TASK_DIMS.get(rule) == "force"


def rule_ratio(rule: str, replays: dict[str | None, Replay]) -> np.ndarray:
    """The ratio trace of an evaluation rule from replays keyed by task_dims."""
    return replays[TASK_DIMS[rule]].ratio_of(BASE_RULE[rule])


def capped(rule: str, config: DetectorConfig) -> bool:
    """True when the rule's ratio trace depends on its threshold: the CUSUM (capped at a
    multiple of it), alone or in the combined rule."""
    base = BASE_RULE[rule]
    return base == "cusum" or (base == "combined" and config.sequential_rule == "cusum")


def scaled_ratios(model: RobotModel, rec, config: DetectorConfig, rule: str,
                  scales: np.ndarray = ROC_SCALES, terms: TrajectoryTerms | None = None
                  ) -> np.ndarray:
    """(G, T): the rule's ratio trace of `rec`, relative to `config`'s thresholds, with every
    threshold of `config` × scales[i] (the CUSUM's cap with it), for
    `evaluation.metrics.critical_scales`."""
    col = BASE_RULES.index(BASE_RULE[rule])
    t, q, dq, tau_m = arrays(rec)
    terms = terms or TrajectoryTerms(model, q, dq, config.task_dims)
    out = np.empty((len(scales), len(t)))
    for i, c in enumerate(scales):
        cfg = dataclasses.replace(config, score_threshold=config.score_threshold * c,
                                  cusum_threshold=config.cusum_threshold * c,
                                  glr_threshold=config.glr_threshold * c)
        out[i] = replay_stats(model, t, q, dq, tau_m, cfg, terms)[:, col] * c
    return out


def replays_for(model: RobotModel, rec, configs: dict[str | None, DetectorConfig]
                ) -> dict[str | None, Replay]:
    """One replay of `rec` per task_dims config."""
    return {k: replay(model, *arrays(rec), config=c) for k, c in configs.items()}


def map_levels(fn, levels: tuple[float, ...], args: tuple, *, jobs: int, progress: bool,
               desc: str, on_result=None) -> dict:
    """`fn(level, *args)` for every error level, in `jobs` spawned processes (one level per
    task, started in the order given) or in this one, with a progress bar; {level: result}.
    `on_result(done)` is called with the results so far after each level (partial output)."""
    from concurrent.futures import ProcessPoolExecutor, as_completed

    done: dict = {}
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(levels), desc=desc, unit="level")
    try:
        if jobs <= 1 or len(levels) == 1:
            for lv in levels:
                done[lv] = fn(lv, *args)
                if on_result is not None:
                    on_result(done)
                if bar is not None:
                    bar.update()
        else:
            import multiprocessing as mp

            with ProcessPoolExecutor(max_workers=min(jobs, len(levels)),
                                     mp_context=mp.get_context("spawn")) as ex:
                futs = {ex.submit(fn, lv, *args): lv for lv in levels}
                for f in as_completed(futs):
                    done[futs[f]] = f.result()
                    if on_result is not None:
                        on_result(done)
                    if bar is not None:
                        bar.update()
    finally:
        if bar is not None:
            bar.close()
    return done


def check_levels(levels: tuple[float, ...]) -> None:
    """--levels: one or more distinct error levels >= 0, or ConfigError."""
    if not levels or not all(np.isfinite(lv) and lv >= 0 for lv in levels):
        raise ConfigError(f"--levels must be one or more error levels >= 0 [% of the sensor "
                          f"range], got {list(levels)}")
    if len(set(levels)) != len(levels):
        raise ConfigError(f"--levels lists a level twice: {list(levels)}")
