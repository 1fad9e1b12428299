"""Offline replay: run a Detector over recorded arrays, exactly as the live service would.

`replay` steps a `Detector` sample by sample (events, latches and all). `replay_stats` is
its fast twin for evaluations over many noise draws of one trajectory: the dynamics terms
are computed once and the compiled per-sample kernel runs over every draw in one call; it
returns the rules' ratio traces, which `tests/test_sequential.py` checks equal `replay`'s.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from ._kernels import detector_run
from .decision import BASE_RULES, CUSUM_CAP, Detector, DetectorConfig, Event, kernel_params
from .errors import ConfigError, InputError
from .model import RobotModel
from .nullspace import task_rows
from .observer import MomentumObserver

log = logging.getLogger("nullguard.replay")


@dataclass(frozen=True)
class Replay:
    """Per-sample outputs, arrays of length T. tau_ext, N: (T, n) [Nm]; s: (T, n) null-space
    coordinates, NaN-padded beyond `null_dim`; score, cond: (T,); ratios: (T, 6) statistic /
    threshold for the rules in `BASE_RULES`; sequential: (T,) the sequential statistic of the
    rule in charge (NaN without one); contact, collision: (T,) bool; events: every alert
    edge in order."""

    t: np.ndarray
    tau_ext: np.ndarray
    N: np.ndarray
    s: np.ndarray
    score: np.ndarray
    ratios: np.ndarray
    ratio: np.ndarray
    contact: np.ndarray
    collision: np.ndarray
    cond: np.ndarray
    null_dim: np.ndarray
    events: tuple[Event, ...]
    config: DetectorConfig
    sequential: np.ndarray | None = None

    def ratio_of(self, rule: str) -> np.ndarray:
        """(T,) statistic / threshold of one base rule (`BASE_RULES`)."""
        return self.ratios[:, BASE_RULES.index(rule)]


def _arrays(model: RobotModel, t, q, dq, tau_m) -> tuple[np.ndarray, ...]:
    t = np.asarray(t, dtype=float)
    q, dq, tau_m = (np.asarray(a, dtype=float) for a in (q, dq, tau_m))
    T, n = len(t), model.n
    for name, a in (("q", q), ("dq", dq), ("tau_m", tau_m)):
        if a.shape[-2:] != (T, n) or (name != "tau_m" and a.ndim != 2):
            raise InputError(f"{name} must have shape ({T}, {n}), got {a.shape}")
    return t, q, dq, tau_m


def check_times(t: np.ndarray, config: DetectorConfig) -> None:
    """InputError if most steps of `t` would restart the observer (not in (0, max_gap_s]:
    times in ms, sample numbers, reversed); ConfigError if the median step makes `config`'s
    gain overshoot. A warning if `config.dt` is not that step (the GLR windows and the noise
    model assume dt)."""
    if t.ndim != 1 or not np.all(np.isfinite(t)):
        raise InputError(f"t must be a vector of finite stamps [s], got shape {t.shape}"
                         + ("" if t.ndim != 1 else " with NaN / inf"))
    if len(t) < 3:
        return
    steps = np.diff(t)
    h = float(np.median(steps))
    bad = int(np.count_nonzero((steps <= 0) | (steps > config.max_gap_s)))
    if bad > 0.5 * len(steps):
        raise InputError(f"t: {bad} of its {len(steps)} steps are not in (0, max_gap_s = "
                         f"{config.max_gap_s:g} s] (median step {h:g}): the observer would "
                         "restart at nearly every sample. t must be the stamps in seconds, "
                         "increasing")
    gain = float(np.max(np.asarray(config.gain)))
    if gain * h >= 1.0:
        raise ConfigError(f"the samples are {h * 1e3:.3g} ms apart (median), at which gain "
                          f"{gain:g} 1/s overshoots (gain × step = {gain * h:.2f} ≥ 1): give a "
                          f"DetectorConfig with dt = {h:g} and a gain below {1 / h:.0f} 1/s")
    if abs(h / config.dt - 1.0) > 0.25:
        log.warning("the samples are %.3g ms apart (median), the config's dt is %.3g ms: the "
                    "GLR windows and the noise model assume dt", h * 1e3, config.dt * 1e3)


def replay(model: RobotModel, t: np.ndarray, q: np.ndarray, dq: np.ndarray, tau_m: np.ndarray,
           config: DetectorConfig | None = None, contact_task: np.ndarray | None = None,
           progress: bool = False) -> Replay:
    """Run a fresh Detector over t (T,) [s], q, q̇, τ_m (T, n); `contact_task` (T,) bool
    tells the switching rule when a contact task is expected."""
    t, q, dq, tau_m = _arrays(model, t, q, dq, tau_m)
    if tau_m.ndim != 2:
        raise InputError(f"tau_m must have shape ({len(t)}, {model.n}), got {tau_m.shape}")
    T, n = len(t), model.n
    det = Detector(model, config)
    check_times(t, det.config)
    out = {k: np.zeros((T, n)) for k in ("tau_ext", "N")}
    s = np.full((T, n), np.nan)
    score, cond, ratio, seq = np.zeros(T), np.zeros(T), np.zeros(T), np.zeros(T)
    ratios = np.zeros((T, len(BASE_RULES)))
    contact, collision = np.zeros(T, bool), np.zeros(T, bool)
    null_dim = np.zeros(T, int)
    events: list[Event] = []
    it: Iterable[int] = range(T)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc="replay", unit="sample", mininterval=0.5)
    for k in it:
        res = det.step(t[k], q[k], dq[k], tau_m[k],
                       None if contact_task is None else bool(contact_task[k]))
        out["tau_ext"][k], out["N"][k] = res.tau_ext, res.N
        s[k, : res.null_dim] = res.s
        score[k], cond[k], ratio[k], seq[k] = res.score, res.cond, res.ratio, res.sequential
        ratios[k] = res.ratios
        contact[k], collision[k], null_dim[k] = res.contact, res.collision, res.null_dim
        events.extend(res.events)
    return Replay(t, out["tau_ext"], out["N"], s, score, ratios, ratio, contact, collision,
                  cond, null_dim, tuple(events), det.config, seq)


class TrajectoryTerms:
    """The dynamics terms of one trajectory q, q̇ (T, n), computed once: M, C (T, n, n),
    g (T, n) and the task rows of J (T, m, n) for `task_dims`."""

    def __init__(self, model: RobotModel, q: np.ndarray, dq: np.ndarray, task_dims=None):
        rows = list(task_rows(task_dims))
        T, n = q.shape
        self.M, self.C = np.empty((T, n, n)), np.empty((T, n, n))
        self.g, self.J = np.empty((T, n)), np.empty((T, len(rows), n))
        for k in range(T):
            M, C, g, J = model.terms(q[k], dq[k])
            self.M[k], self.C[k], self.g[k], self.J[k] = M, C, g, J[rows]
        self.task_dims = task_dims


def replay_stats(model: RobotModel, t: np.ndarray, q: np.ndarray, dq: np.ndarray,
                 tau_m: np.ndarray, config: DetectorConfig | None = None,
                 terms: TrajectoryTerms | None = None) -> np.ndarray:
    """The ratio traces (…, T, 6) of the rules in `BASE_RULES` for one trajectory t (T,),
    q, q̇ (T, n) and one or more torque recordings τ_m (…, T, n) along it (e.g. many noise
    draws), as `replay(...).ratios` gives them for each. `terms` (`TrajectoryTerms` of q, q̇ with the
    config's task_dims) saves computing the dynamics again."""
    config = config or DetectorConfig()
    t, q, dq, tau_m = _arrays(model, t, q, dq, tau_m)
    check_times(t, config)
    if terms is None:
        terms = TrajectoryTerms(model, q, dq, config.task_dims)
    elif terms.task_dims != config.task_dims or terms.M.shape[0] != len(t):
        raise InputError("terms were computed for another trajectory or task_dims")
    K = MomentumObserver(model, np.asarray(config.gain), config.dt).K
    params = kernel_params(config, K)
    wins = config.window_samples()
    lead = tau_m.shape[:-2]
    taus = tau_m.reshape(-1, len(t), model.n)
    stats = np.empty((taus.shape[0], len(t), 5))
    for i, tau in enumerate(taus):
        detector_run(terms.M, terms.C, terms.g, terms.J, q, dq, np.ascontiguousarray(tau), t,
                     config.max_gap_s, config.rcond, params, config.cusum_drift,
                     CUSUM_CAP * config.cusum_threshold, wins, int(wins.max()) + 2, stats[i])
    r_score = stats[..., 0] / config.score_threshold
    r_cu = stats[..., 3] / config.cusum_threshold
    r_glr = stats[..., 4] / config.glr_threshold
    r_seq = r_cu if config.sequential_rule == "cusum" else r_glr
    out = np.stack([r_score, stats[..., 1], stats[..., 2], r_cu, r_glr,
                    np.where(r_score > r_seq, r_score, r_seq)], axis=-1)
    return out.reshape(*lead, len(t), len(BASE_RULES))
