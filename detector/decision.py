"""Decisions: observer + null-space index per sample, rules, thresholds and two alert levels.

Rules (each reduces a sample to a ratio ρ = statistic / threshold; it fires when ρ > 1):

- ``rows``: the paper's rule, max_i |N_i| / thr_i (thresholds on the rows of N, [Nm]).
- ``score``: the normalized null-space score √(sᵀ Σ_s⁻¹ s) / thr (dimensionless).
- ``residual``: the plain residual rule, max_i |τ_ext,i| / thr_i ([Nm]); blind to the
  difference between a collision and the task wrench (the paper's method for free motion).
- ``cusum``: a two-sided CUSUM per whitened null-space coordinate (see below) / thr.
- ``glr``: a matched-window bank (GLR of a mean shift of `glr_windows_s` lengths) / thr.
- ``combined``: fires when ``score`` or the sequential rule `sequential_rule` fires,
  ρ = max of the two ratios: a strong collision keeps the per-sample rule's delay, a weak
  one is caught by accumulating evidence.
- ``switching``: the paper's suggestion: ``residual`` while no contact task is expected,
  ``score`` while one is (tell the detector with `set_contact_task` or per sample).

Whitening (sequential rules): the observer turns white sensor noise into a residual whose
noise is correlated in time, modelled per joint as AR(1), r_i[k] = a_i r_i[k−1] + w_i[k]
with innovations of standard deviation σ_w,i (`ar_coef`, `innovation_std`, fitted by
`calibrate`). The innovation w = r − a ∘ r_prev is projected on the null space and whitened
with its covariance: z = L⁻¹ Bᵀ w, L Lᵀ = Bᵀ diag(σ_w²) B, one coordinate per null-space
dimension (the basis is kept continuous along the trajectory). Under the noise model z is
white with unit variance, whatever the pose. The CUSUM sums are capped at `CUSUM_CAP` × its
threshold so that it re-arms within a bounded time after an alarm; every sequential
statistic restarts with the observer, when the null-space dimension changes, and when a
latched collision is cleared (`clear_latch`, `reset`).

Two levels, as industrial arms use them: ``contact`` (soft: ρ above `contact_ratio` for
`contact_hold_s`, or above 1 for `debounce` samples, ended once below `contact_ratio ·
release_ratio` for `contact_hold_s`; never latched)
and ``collision`` (hard: ρ > 1 for `debounce` samples; latched until `reset()` /
`clear_latch()`, or released after `auto_reset_s` below threshold).
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import asdict, dataclass
from typing import Any, NamedTuple

import numpy as np

from ._kernels import detector_step
from .errors import ConfigError, InputError, ModelError
from .model import RobotModel
from .nullspace import AXES, task_rows
from .observer import MomentumObserver

log = logging.getLogger("nullguard.detector")

RULES = ("score", "rows", "residual", "switching", "cusum", "glr", "combined")
BASE_RULES = ("score", "rows", "residual", "cusum", "glr", "combined")
SEQUENTIAL_RULES = ("cusum", "glr")
CUSUM_CAP = 1.5  # the CUSUM sums stop at this multiple of the threshold (re-arm time:
# (CUSUM_CAP − release_ratio) · threshold / drift samples after the evidence stops)
# Tuning of the sequential rules from what a body collision is, not from any one scenario:
# contacts last 100–400 ms (DESIGN.md), i.e. D ≈ 100–400 samples at 1 kHz. A mean shift μ
# (whitened units) over D samples is detectable at all only if μ √D reaches ≈ 4 (the
# threshold of a window statistic calibrated on seconds of noise), so the weakest collision
# worth accumulating has μ ≈ 4 / √200 ≈ 0.3, and the CUSUM's reference value is half of it.
# The window bank starts at 50 ms: shorter, strong contacts are the per-sample score's job in
# the combined rule, and every extra short window raises the bank's null maximum.
CUSUM_DRIFT = 0.15
GLR_WINDOWS_S = (0.05, 0.1, 0.2, 0.3)

Scalar = float | tuple[float, ...]
#: [s] slack of a duration measured between two stamps: Unix-time stamps (~1.8e9 s) carry
#: ~2e-7 s of float rounding, so "20 samples later" must not hinge on the last bit
TIME_EPS_S = 1e-6
_F64 = np.dtype(np.float64)  # NumPy's float64 dtype is a singleton; others take the slow path


@dataclass(frozen=True)
class DetectorConfig:
    """Everything that decides what the detector reports. Units: s, 1/s, Nm.

    Thresholds given as one number apply to every joint / row; a tuple gives one per joint.
    `noise_std` is the per-joint standard deviation of the τ_ext estimate's error, used to
    normalize the score; `ar_coef` and `innovation_std` [Nm] its AR(1) time correlation per
    joint, used to whiten the sequential rules' input (`innovation_std` None: that of a
    stationary AR(1), noise_std · √(1 − a²)). `cusum_drift` is the CUSUM's reference value
    (half the mean shift, in whitened units, that it is tuned to), `glr_windows_s` the
    matched-window lengths [s]. `sequential_rule` is the sequential rule that `combined`
    uses. `calibrate()` fits the noise model and every threshold from a recording.
    """

    dt: float = 1e-3
    gain: Scalar = 800.0
    rule: str = "score"
    task_dims: str | tuple[int | str, ...] | None = None
    rcond: float = 1e-6
    noise_std: Scalar = 0.05
    score_threshold: float = 5.0
    row_threshold: Scalar = 0.15
    residual_threshold: Scalar = 2.0
    ar_coef: Scalar = 0.0
    innovation_std: Scalar | None = None
    cusum_threshold: float = 25.0
    cusum_drift: float = CUSUM_DRIFT
    glr_threshold: float = 6.0
    glr_windows_s: tuple[float, ...] = GLR_WINDOWS_S
    sequential_rule: str = "cusum"
    contact_ratio: float = 0.6
    contact_hold_s: float = 0.02
    release_ratio: float = 0.8
    debounce: int = 2
    auto_reset_s: float | None = None
    max_gap_s: float = 0.05
    contact_task: bool = True

    def __post_init__(self) -> None:
        if self.rule not in RULES:
            raise ConfigError(f"rule must be one of {RULES}, got {self.rule!r}")
        if self.sequential_rule not in SEQUENTIAL_RULES:
            raise ConfigError(f"sequential_rule must be one of {SEQUENTIAL_RULES}, got "
                              f"{self.sequential_rule!r}")
        for name in ("dt", "rcond", "score_threshold", "max_gap_s", "cusum_threshold",
                     "glr_threshold"):
            v = getattr(self, name)
            if not (_real(v) and np.isfinite(v) and v > 0):
                raise ConfigError(f"{name} must be a positive number, got {v!r}")
        if self.rcond >= 1:  # every pivot would count as lost rank: no projection at all
            raise ConfigError(f"rcond must be below 1 (a relative singular-value cut-off), got "
                              f"{self.rcond!r}")
        if not (_real(self.cusum_drift) and np.isfinite(self.cusum_drift)
                and self.cusum_drift >= 0):
            raise ConfigError(f"cusum_drift must be a number ≥ 0, got {self.cusum_drift!r}")
        wins = np.asarray(self.glr_windows_s, dtype=float)
        if wins.ndim != 1 or wins.size == 0 or not np.all(np.isfinite(wins)) \
                or np.any(wins <= 0):
            raise ConfigError(f"glr_windows_s must be one or more positive durations [s], got "
                              f"{self.glr_windows_s!r}")
        object.__setattr__(self, "glr_windows_s", tuple(float(x) for x in wins.ravel()))
        a = np.asarray(self.ar_coef, dtype=float)
        if a.ndim > 1 or a.size == 0 or not np.all(np.abs(a) < 1):
            raise ConfigError(f"ar_coef must be in (−1, 1) (one value or one per joint), got "
                              f"{self.ar_coef!r}")
        if a.ndim == 1:
            object.__setattr__(self, "ar_coef", tuple(float(x) for x in a))
        for name in ("gain", "noise_std", "row_threshold", "residual_threshold",
                     "innovation_std"):
            if getattr(self, name) is None:
                continue
            raw = getattr(self, name)
            if not (_real(raw) or (isinstance(raw, list | tuple | np.ndarray)
                    and all(_real(x) for x in np.ravel(np.asarray(raw, dtype=object))))):
                raise ConfigError(f"{name} must be a number or a list of numbers, got {raw!r}")
            v = np.asarray(raw, dtype=float)
            if v.ndim > 1 or v.size == 0 or not np.all(np.isfinite(v)) or np.any(v <= 0):
                raise ConfigError(f"{name} must be positive (one value or one per joint), "
                                  f"got {getattr(self, name)!r}")
            if v.ndim == 1:  # normalize lists to tuples so the config stays hashable
                object.__setattr__(self, name, tuple(float(x) for x in v))
        if not (_real(self.contact_ratio) and 0 < self.contact_ratio <= 1):
            raise ConfigError(f"contact_ratio must be in (0, 1], got {self.contact_ratio!r}")
        if not (_real(self.contact_hold_s) and 0 <= self.contact_hold_s
                < math.inf):
            raise ConfigError(f"contact_hold_s must be a number of seconds ≥ 0, got "
                              f"{self.contact_hold_s!r}")
        if not (_real(self.release_ratio) and 0 < self.release_ratio <= 1):
            raise ConfigError(f"release_ratio must be in (0, 1], got {self.release_ratio!r}")
        if not (isinstance(self.debounce, int) and not isinstance(self.debounce, bool)
                and self.debounce >= 1):
            raise ConfigError(f"debounce must be an integer ≥ 1, got {self.debounce!r}")
        if self.auto_reset_s is not None and not (_real(self.auto_reset_s)
                                                  and self.auto_reset_s > 0):
            raise ConfigError(f"auto_reset_s must be positive or None, got {self.auto_reset_s!r}")
        if np.max(np.asarray(self.gain)) * self.dt >= 1.0:
            raise ConfigError(f"gain × dt must stay below 1 (gain {self.gain!r} 1/s, dt "
                              f"{self.dt} s): the discrete observer would overshoot")
        if not isinstance(self.contact_task, bool | np.bool_):  # "no" would be True
            raise ConfigError(f"contact_task must be true or false, got {self.contact_task!r}")
        if isinstance(self.task_dims, list):
            object.__setattr__(self, "task_dims", tuple(self.task_dims))
        try:
            task_rows(self.task_dims)
        except InputError as exc:
            raise ConfigError(f"task_dims: {exc}") from exc

    @property
    def sequential_threshold_field(self) -> str | None:
        """The field holding the threshold of `rule`'s sequential statistic, or None."""
        seq = self.sequential_rule if self.rule == "combined" else self.rule
        return {"cusum": "cusum_threshold", "glr": "glr_threshold"}.get(seq)

    @property
    def sequential_threshold(self) -> float:
        """The threshold of the sequential statistic of `rule` (NaN for a rule without one)."""
        name = self.sequential_threshold_field
        return math.nan if name is None else float(getattr(self, name))

    def window_samples(self) -> np.ndarray:
        """The matched-window lengths in samples of `dt` (at least 1 each)."""
        return np.maximum(1, np.rint(np.asarray(self.glr_windows_s) / self.dt)).astype(np.int64)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> DetectorConfig:
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise ConfigError(f"unknown detector config fields: {sorted(unknown)}")
        kwargs: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v
                                  for k, v in d.items()}
        return cls(**kwargs)


class Event(NamedTuple):
    """An alert edge: `level` 'contact' | 'collision', `edge` 'start' | 'end', at `stamp` [s];
    `rule` that fired; peak score and peak ratio (statistic / threshold) over the episode."""

    level: str
    edge: str
    stamp: float
    rule: str
    peak_score: float
    peak_ratio: float


class DetectionResult(NamedTuple):
    """One sample's output. tau_ext, N: (n,) [Nm]; s: (k,) [Nm] null-space coordinates;
    score: normalized score; ratios: statistic / threshold per base rule (`BASE_RULES`:
    score, rows, residual, cusum, glr, combined); ratio / rule: those of the rule in charge of
    this sample; sequential: the sequential statistic of that rule (whitened units; NaN for
    a rule without one), whose threshold is `DetectorConfig.sequential_threshold`."""

    stamp: float
    tau_ext: np.ndarray
    N: np.ndarray
    s: np.ndarray
    score: float
    threshold: float
    ratios: tuple[float, float, float, float, float, float]
    ratio: float
    rule: str
    contact: bool
    collision: bool
    cond: float
    null_dim: int
    events: tuple[Event, ...] = ()
    sequential: float = math.nan

    @property
    def fired(self) -> str | None:
        """The rule that fired on this sample, or None."""
        return self.rule if self.ratio > 1.0 else None


def _real(v: Any) -> bool:
    """A real number of the config: int or float (NumPy's too), not a bool or a string."""
    return isinstance(v, int | float | np.integer | np.floating) and not isinstance(v, bool)


def _vec(x: Any) -> np.ndarray:
    return x if isinstance(x, np.ndarray) and x.dtype == np.float64 else np.asarray(x, float)


def _per_joint(v: Scalar, n: int, name: str) -> np.ndarray:
    """One value per joint: a number or a list of one value is every joint's."""
    a = np.asarray(v, dtype=float)
    a = np.broadcast_to(a.ravel(), (n,)) if a.size == 1 else a
    if a.shape != (n,):
        raise ConfigError(f"{name} has {a.size} values for a {n}-joint robot")
    return np.array(a)


class Detector:
    """Observer + null-space index + decision for one robot, one sample at a time."""

    def __init__(self, model: RobotModel, config: DetectorConfig | None = None):
        self.model = model
        self._shape = (model.n,)
        self._out_size = 3 * model.n  # r, N, s (≤ n entries) of one sample
        self._basis = np.zeros((model.n, model.n))  # the last null-space basis (columns)
        self.configure(config or DetectorConfig())
        self.reset()

    def configure(self, config: DetectorConfig) -> None:
        """Apply a new configuration; thresholds change at once, the observer keeps running
        unless its gain or step changed. A config that does not fit the model raises
        ConfigError and changes nothing (everything is checked before anything is set)."""
        if not isinstance(config, DetectorConfig):
            raise ConfigError(f"config must be a DetectorConfig, got a {type(config).__name__}"
                              " (from a dict: DetectorConfig.from_dict(d))")
        n = self.model.n
        old = getattr(self, "config", None)
        rows = list(task_rows(config.task_dims))
        if len(rows) >= n:
            raise ConfigError(f"a {len(rows)}-D task leaves no null space on a {n}-DOF arm: "
                              f"give the task fewer than {n} axes (task_dims: 'force' for a "
                              "point contact, or axis names such as ['fx', 'fy', 'fz', 'mz'])")
        if old is None:
            _warn_massless(self.model)
        if rows != getattr(self, "_rows", None):
            _check_task_rank(self.model, rows)
        observer = getattr(self, "observer", None)
        if old is None or old.gain != config.gain or old.dt != config.dt:
            observer = MomentumObserver(self.model, np.asarray(config.gain), config.dt)
        assert observer is not None
        params = kernel_params(config, observer.K)  # per-joint values of the wrong size raise
        self.config, self.observer, self._params = config, observer, params
        # a longer step makes the observer's update |1 − K h| > 1: it diverges
        self._h_stable = 2.0 / float(np.max(observer.K))
        self._long_steps = 0  # consecutive steps longer than that
        self._rows, self._all_rows = rows, rows == list(range(6))
        self._wins = config.window_samples()
        self._cap = CUSUM_CAP * config.cusum_threshold
        ring = int(self._wins.max()) + 2
        if getattr(self, "_seq", None) is None or self._seq.shape[0] != ring + 2:
            self._seq = np.zeros((ring + 2, n))  # CUSUM sums + the window bank's ring
            self._ctr = np.zeros(2, np.int64)
            self._seq_restart = True
        self._task_expected = getattr(self, "_task_expected", config.contact_task)
        self._resolve_rule()

    def set_contact_task(self, expected: bool) -> None:
        """Tell the `switching` rule whether a contact task is expected now."""
        self._task_expected = bool(expected)
        self._resolve_rule()

    def _resolve_rule(self) -> None:
        """The base rule in charge; it only changes with the config or the task flag, so
        it is resolved there, not per sample."""
        rule = self.config.rule
        if rule == "switching":
            rule = "score" if self._task_expected else "residual"
        self._rule, self._rule_index = rule, BASE_RULES.index(rule)
        seq = self.config.sequential_rule if rule == "combined" else rule
        self._seq_index = {"cusum": 0, "glr": 1}.get(seq, -1)
        self._combined_seq = f"combined:{self.config.sequential_rule}"

    def reset(self) -> None:
        """Restart the observer at the next sample and clear every alert state."""
        self.observer.reset()
        self._last_stamp: float | None = None
        self._contact = False
        self._contact_since: float | None = None  # the contact level's pending change began
        self._collision = False
        self._above = 0
        self._below_since: float | None = None
        self._peak = {"contact": (0.0, 0.0), "collision": (0.0, 0.0)}
        self._basis_k = 0  # columns of self._basis in use (0: no previous basis)
        self._seq_restart = True

    def clear_latch(self, stamp: float | None = None) -> Event | None:
        """Release a latched collision and restart the sequential statistics (the alarm was
        seen); returns its end event (None if none was latched)."""
        if not self._collision:
            return None
        self._seq_restart = True
        return self._release(stamp)

    def _release(self, stamp: float | None) -> Event:
        """The latch's end (also `auto_reset_s`, which leaves the statistics running)."""
        self._collision = False
        self._above = 0
        ps, pr = self._peak["collision"]
        t = self._last_stamp if stamp is None else stamp
        return Event("collision", "end", float(t or 0.0), self._rule, ps, pr)

    def peak(self, level: str) -> tuple[float, float]:
        """(score, ratio) peaks of the `level` ("contact" / "collision") episode now open or
        last closed."""
        return self._peak[level]

    def latch(self, score: float = 0.0, ratio: float = 0.0) -> bool:
        """Hold a collision latched without an event of its own: a standby detector carries
        the latch that the active one announced (detector.lease). True if it was not latched."""
        if self._collision:
            return False
        self._collision = True
        self._below_since = None
        self._peak["collision"] = (float(score), float(ratio))
        return True

    def step(self, stamp: float, q: Any, dq: Any, tau_m: Any,
             contact_task: bool | None = None) -> DetectionResult:
        """Process one sample: stamp [s], q [rad], q̇ [rad/s], τ_m [Nm] (applied from this
        sample to the next). Raises InputError on malformed input without changing state."""
        # The hot path: every line here runs at 1 kHz per robot (see bench/bench_detector.py).
        # NaN / inf are caught by the compiled step, which then changes nothing.
        model, cfg, obs = self.model, self.config, self.observer
        shape = self._shape
        if type(q) is not np.ndarray or type(dq) is not np.ndarray \
                or type(tau_m) is not np.ndarray or q.shape != shape or dq.shape != shape \
                or tau_m.shape != shape or q.dtype is not _F64 or dq.dtype is not _F64 \
                or tau_m.dtype is not _F64 or not math.isfinite(stamp):
            q, dq, tau_m = self._checked(stamp, q, dq, tau_m)
        stamp = float(stamp)
        task = None if contact_task is None else bool(contact_task)  # may raise: do it first
        h, init = 0.0, not obs.initialized
        last = self._last_stamp
        if last is not None:
            h = stamp - last
            if not 0.0 < h <= cfg.max_gap_s:  # time went back or a gap: physics restarts
                init = True
            elif h > self._h_stable:
                self._long_steps += 1
                if self._long_steps == 3:  # three in a row: the rate, not a lost sample
                    log.warning("%s: samples %.3g ms apart, at which gain × step = %.2f "
                                "≥ 2: the observer diverges if the samples keep coming this "
                                "far apart; give a DetectorConfig with dt %.3g and a gain "
                                "below %.0f 1/s (detector.decision.fit_config(config, step))",
                                model.name, h * 1e3, 2.0 * h / self._h_stable, h, 1.0 / h)
            elif self._long_steps:
                self._long_steps = 0
        M, C, g, J = model.terms(q, dq)
        out = np.empty(self._out_size)
        k, score, rows, res, _rank, cond, cu, glr = detector_step(
            M, C, g, J if self._all_rows else J[self._rows], q, dq, tau_m, h, init,
            self._basis, self._basis_k, cfg.rcond, obs.state, self._params, cfg.cusum_drift,
            self._cap, self._wins, self._seq, self._ctr, self._seq_restart, out)
        if k < 0:
            self._checked(stamp, q, dq, tau_m)  # raises on NaN / inf in the input
            raise InputError(f"the dynamics or the observer of {model.name} overflow at "
                             f"q = {q}, q̇ = {dq}, τ_m = {tau_m}; sample ignored")
        self._basis_k = k
        self._last_stamp = stamp
        self._seq_restart = False
        obs.initialized = True
        if task is not None and task != self._task_expected:
            self.set_contact_task(task)
        r_score, r_cu, r_glr = score / cfg.score_threshold, cu / cfg.cusum_threshold, \
            glr / cfg.glr_threshold
        r_seq = r_cu if cfg.sequential_rule == "cusum" else r_glr
        ratios = (r_score, rows, res, r_cu, r_glr, r_score if r_score > r_seq else r_seq)
        rule = self._rule
        ratio = ratios[self._rule_index]
        if rule == "combined":  # alerts name the part that fired
            rule = "combined:score" if r_score >= r_seq else self._combined_seq
        events = self._decide(stamp, ratio, score, rule)
        out.setflags(write=False)
        n = shape[0]
        seq = self._seq_index
        return DetectionResult(stamp, out[:n], out[n:2 * n], out[2 * n:2 * n + k], score,
                               cfg.score_threshold, ratios, ratio, rule, self._contact,
                               self._collision, cond, k, events,
                               math.nan if seq < 0 else (cu, glr)[seq])

    def _checked(self, stamp: float, q: Any, dq: Any, tau_m: Any
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The inputs as float vectors of the model's size, or InputError naming the bad one."""
        q, dq, tau_m = _vec(q), _vec(dq), _vec(tau_m)
        for name, a in (("q", q), ("dq", dq), ("tau_m", tau_m)):
            self.model.check(a, name)
        if not math.isfinite(stamp):
            raise InputError(f"stamp must be finite, got {stamp!r}")
        return q, dq, tau_m

    def _decide(self, stamp: float, ratio: float, score: float, rule: str) -> tuple[Event, ...]:
        cfg = self.config
        if not (self._contact or self._collision or self._above
                or self._contact_since is not None) \
                and ratio <= cfg.contact_ratio and ratio <= 1.0:
            return ()  # the common quiet sample
        events: list[Event] = []
        for level in ("contact", "collision"):
            ps, pr = self._peak[level]
            self._peak[level] = (max(ps, score), max(pr, ratio))
        # the contact level changes once ρ has stayed past its edge for contact_hold_s: noise
        # that crosses it for a sample or two is no contact (it flickered a start and an end
        # per millisecond on collision-free data); ρ > 1 for `debounce` samples is one at once
        on, off = cfg.contact_ratio, cfg.contact_ratio * cfg.release_ratio
        self._above = self._above + 1 if ratio > 1.0 else 0
        if (ratio > on) if not self._contact else (ratio < off):
            if self._contact_since is None:
                self._contact_since = stamp
                if not self._contact:
                    self._peak["contact"] = (score, ratio)
            if stamp - self._contact_since >= cfg.contact_hold_s - TIME_EPS_S or (
                    not self._contact and self._above >= cfg.debounce):
                self._contact_since = None
                self._contact = not self._contact
                ps, pr = self._peak["contact"]
                events.append(Event("contact", "start" if self._contact else "end", stamp,
                                    rule, ps, pr))
        else:
            self._contact_since = None
        if not self._collision and self._above >= cfg.debounce:
            self._collision = True
            self._below_since = None
            self._peak["collision"] = (score, ratio)
            events.append(Event("collision", "start", stamp, rule, score, ratio))
        elif self._collision and cfg.auto_reset_s is not None:
            if ratio < cfg.release_ratio:
                self._below_since = stamp if self._below_since is None else self._below_since
                if stamp - self._below_since >= cfg.auto_reset_s - TIME_EPS_S:
                    events.append(self._release(stamp))
            else:
                self._below_since = None
        return tuple(events)


#: `fit_config` keeps gain × step at most this (below 1, where the observer overshoots, with
#: room for the jitter of a stream's steps)
GAIN_STEP = 0.8


def fit_config(base: DetectorConfig, step: float, max_gap: float | None = None
               ) -> DetectorConfig:
    """`base` for samples `step` [s] apart: dt = step, a stable gain (each joint's at most
    `GAIN_STEP` / step) and the gap limit (`max_gap`; None: base's, raised to 5 steps)."""
    gain, cap = base.gain, GAIN_STEP / step
    if float(np.max(gain)) > cap * (1 + 1e-6):  # (a step of 1.0000001 ms changes nothing)
        low = np.minimum(np.asarray(gain, dtype=float), cap)
        gain = float(low) if low.ndim == 0 else tuple(float(x) for x in low)
    gap = max(base.max_gap_s, 5.0 * step) if max_gap is None else max_gap
    return dataclasses.replace(base, dt=float(step), gain=gain, max_gap_s=float(gap))


def numbers(value: Any, digits: int = 6) -> str:
    """A number or a per-joint list for people: 800 for 799.9999999999993 (0.8 / dt)."""
    if isinstance(value, list | tuple | np.ndarray):
        return "[" + ", ".join(f"{float(v):.{digits}g}" for v in value) + "]"
    return f"{float(value):.{digits}g}"


def kernel_params(config: DetectorConfig, K: np.ndarray) -> np.ndarray:
    """The compiled step's per-joint parameters (6, n): K, σ², row and residual thresholds,
    AR(1) coefficients, innovation variances (see `_kernels.detector_step`)."""
    n = len(K)
    sigma = _per_joint(config.noise_std, n, "noise_std")
    a = _per_joint(config.ar_coef, n, "ar_coef")
    sigw = sigma * np.sqrt(1.0 - a**2) if config.innovation_std is None else \
        _per_joint(config.innovation_std, n, "innovation_std")
    return np.vstack([K, sigma**2, _per_joint(config.row_threshold, n, "row_threshold"),
                      _per_joint(config.residual_threshold, n, "residual_threshold"), a,
                      sigw**2])


_WARNED: set[str] = set()


def _warn_once(fmt: str, *args: Any) -> None:
    """log.warning, once per process for each text: about the model, which every detector of
    one robot model (a campaign's runs, a fleet's robots) would repeat."""
    text = fmt % args
    if text in _WARNED:
        return
    if len(_WARNED) < 1000:
        _WARNED.add(text)
    log.warning("%s", text)


def check_model(model: RobotModel) -> None:
    """What a detector of `model` says of it before its first sample, for a tool that makes
    data for one (`sim run`): massless moving links and joints that do not move the
    end-effector frame are warned about, a frame that does not move is a ModelError. The
    task is the full wrench, or the force for an arm of 6 joints or fewer (the full task
    leaves it no null space)."""
    _warn_massless(model)
    _check_task_rank(model, list(task_rows(None if model.n > 6 else "force")))


def _warn_massless(model: RobotModel) -> None:
    if model.massless_links:
        _warn_once("moving links of %s without mass in its URDF: %s (no <inertial>, a mass of "
                   "0, or one the parser could not read, such as \"4kg\"): the dynamics leave "
                   "out their weight and inertia, so if the real links have them, τ_ext holds "
                   "them and the index reads them as a collision that does not end; give each "
                   "an <inertial> with its mass", model.name, list(model.massless_links))


def _check_task_rank(model: RobotModel, rows: list[int]) -> None:
    """ModelError if the end-effector frame does not move with the joints (its task Jacobian
    is zero at random configurations: the wrench there causes no joint torque, so the null
    space would keep every torque of the real tool's wrench); a warning if the Jacobian's
    rank stays below the task's dimension (a frame on an inner link, or a planar arm)."""
    rng = np.random.default_rng(0)
    jacobians = [model.frame_jacobian(model.random_configuration(rng))[rows] for _ in range(3)]
    rank = max(int(np.linalg.matrix_rank(J)) for J in jacobians)
    axes = ", ".join(AXES[r] for r in rows)
    # a joint that never moves the frame (after it, or on another branch: a gripper's) is a
    # null direction of its own, where only its own torque shows: one that does not support
    # the frame's joint (by the tree, not by a zero column: a force-only task has one for
    # a wrist joint whose axis passes through the frame)
    pm = model.model
    chain = set(pm.supports[pm.frames[model.frame_id(model.ee_frame)].parentJoint])
    idle = [pm.names[j] for j in range(1, pm.njoints) if j not in chain]
    if idle and rank > 0:
        text = (f"joint(s) {idle} of {model.name} do not move the end-effector frame "
                f"{model.ee_frame!r} (they come after it or on another branch): {len(idle)} of "
                f"the null space's {model.n - rank} dimensions hold only their own torques")
        lock = "if they are a gripper's, lock them (locked_joints, --locked-joints)"
        if model.n - len(idle) - rank <= 0:
            text += ", and none is left for a collision on the arm before the frame"
            if rank == len(rows):  # it would look ready and see no arm collision
                raise ConfigError(f"{text}: {lock}")
        # (a frame on an inner link, rank below the task's, is warned about below)
        _warn_once("%s; %s", text, lock)
    if rank == 0:
        raise ModelError(
            f"end-effector frame {model.ee_frame!r} does not move with the joints of "
            f"{model.name} (its Jacobian is zero): give the frame the end-effector wrench acts "
            "at, e.g. the tool flange (--ee-frame)")
    if rank < len(rows):
        _warn_once("end-effector frame %r of %s: its Jacobian for the task (%s) has rank "
                    "%d < %d at random configurations; is it the frame the wrench acts at? "
                    "(the null space then has %d dimensions instead of %d)", model.ee_frame,
                    model.name, axes, rank, len(rows), model.n - rank, model.n - len(rows))


def compile_kernels(model: RobotModel | None = None, config: DetectorConfig | None = None
                    ) -> None:
    """Compile (or load from Numba's cache) the hot path's kernels for `model` and `config`
    (default: the iiwa, default config) and for both kinds of input vectors they meet:
    writable NumPy arrays and the read-only arrays that decoded wire messages carry (each
    kind is its own compiled signature). Services call this before their first sample; the
    install script and the Docker build call it once so that no process starts in the JIT."""
    model = model or RobotModel.preset("iiwa")
    det = Detector(model, config)
    finite = np.isfinite(model.lower) & np.isfinite(model.upper)  # continuous joints: 0
    q0 = np.zeros(model.n)
    q0[finite] = 0.5 * (model.lower[finite] + model.upper[finite])
    tau0 = model.gravity(q0)
    k = 0
    for writable in (True, False):
        q, dq, tau = q0.copy(), np.zeros(model.n), tau0.copy()
        for a in (q, dq, tau):
            a.setflags(write=writable)
        for _ in range(2):
            det.step(k * det.config.dt, q, dq, tau)
            k += 1

