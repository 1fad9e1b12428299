"""`nullguard analyze`: what the detector would have said about a recorded run.

    recording ──bridge.bag──▶ JointStream ──detector.timing──▶ uniform segments
        ──detector.calibrate (collision-free span)──▶ DetectorConfig ──detector.replay──▶ events

The observer's step follows the recording: `dt` is the nominal sample period and the gain
is lowered to 0.8 / dt when the default would make K·dt ≥ 0.8 (a 100 Hz stream).

Every episode is reported: the live detector latches a collision until an operator clears
it, but a recording has no operator, so a latched collision would hide every later one.
Offline, a collision is released after `AUTO_RESET_S` below its release level unless the
configuration sets its own `auto_reset_s`; `latch=True` (`--latch`) keeps the live
behaviour. A driver restart (stamps jumping back, `detector.timing`) is met as the live
detector meets a restarted robot: open alerts end there with rule "restart" and a fresh
detector goes on.

Outputs (written only once the analysis has succeeded, each file replaced atomically, so
a failed run never damages an earlier one): `events.csv`, `analysis.json`, `analysis.png`;
`check_out` refuses an unusable folder before the analysis starts.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import logging
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from detector import DetectorConfig, Event, Replay, RobotModel, calibrate, replay
from detector.calibration import (
    SIGMA_FLOOR,
    TRANSIENT_FACTOR,
    TRANSIENT_MIN_S,
    TRANSIENT_QUANTILE,
    transients,
)
from detector.decision import GAIN_STEP, fit_config, numbers
from detector.errors import ConfigError, InputError
from detector.ros2 import JointMap
from detector.timing import Regular, regularize, stamp_order

from .bag import JointStream, read_joint_states

log = logging.getLogger("nullguard.analyze")

DEFAULT_CALIBRATION_S = 3.0
# [s] offline release of a collision latch: longer than a collision's own dips below the
# release level, shorter than the spacing of distinct episodes (DESIGN.md: collisions last
# 100–400 ms; the paper scenario's three are 0.7 s apart)
AUTO_RESET_S = 0.3


@dataclass(frozen=True)
class Analysis:
    """The result of one analysis: the stream read, its cleaned timebase, the configuration
    used, the replay and every event (stamps in the bag's time [s])."""

    stream: JointStream
    regular: Regular
    config: DetectorConfig
    calibration: tuple[float, float] | None
    result: Replay
    t0: float  # bag time [s] of relative time 0 (the first stamp)
    release: str = "config"  # whence auto_reset_s: 'config', 'default' or 'latch'
    ee_frame: str = ""  # the model's end-effector frame (the wrench the null space removes)

    def events(self) -> list[dict]:
        """Every event; `t` [s] on the analysis axis (after the first stamp, parts after a
        restart laid end to end), `stamp` [s] in the bag's time."""
        ev = self.result.events
        stamps = self.regular.stamps(np.array([e.stamp for e in ev]))
        return [{"level": e.level, "edge": e.edge, "stamp": self.t0 + float(s),
                 "t": e.stamp, "rule": e.rule, "peak": e.peak_score,
                 "peak_ratio": e.peak_ratio} for e, s in zip(ev, stamps, strict=True)]

    def release_text(self) -> str:
        """How collisions end, in one line for the terminal."""
        if self.release == "latch":
            return "collisions latched to the end of their part (--latch, as the live detector)"
        how = ("as configured" if self.release == "config" else
               "offline default; the live detector holds them until cleared, --latch does too")
        return (f"a collision ends {self.config.auto_reset_s:g} s below its release level "
                f"({how})")

    def report(self) -> dict:
        s = self.stream
        return {
            "recording": str(s.path), "storage": s.storage, "topic": s.topic,
            "messages": len(s.t_ns), "joints": list(s.names),
            "message_joints": list(s.message_names),
            "effort_sign": None, "start_stamp": self.t0,
            "duration_s": self.regular.duration,
            "header_stamps_missing": s.log_stamped, "notes": s.notes,
            "messages_of_other_joints_skipped": s.other_devices,
            "timing": self.regular.summary(),
            "calibration": None if self.calibration is None else
            {"from_s": self.calibration[0], "to_s": self.calibration[1]},
            "null_space": {"ee_frame": self.ee_frame,
                           "dim_min": int(self.result.null_dim.min()),
                           "dim_max": int(self.result.null_dim.max())},
            "config": self.config.to_dict(),
            "collision_release": {"auto_reset_s": self.config.auto_reset_s,
                                  "source": self.release},
            "events": self.events(),
        }


#: a recorded position beyond its URDF limit by more than this [rad or m] is reported
LIMIT_SLACK = 0.05
#: plausibility: a step of the positions between two messages that their velocities miss by
#: more than this [rad, m] is a jump; more than JUMP_SHARE of the steps jumping is pointed out
JUMP_RAD, JUMP_SHARE = 0.05, 0.05


def plausibility(model: RobotModel, stream: JointStream, effort_sign: float = 1.0,
                 span: tuple[float, float] = (0.0, 3.0),
                 config: DetectorConfig | None = None) -> list[str]:
    """What looks wrong about a recording for this model, as notes (the analysis goes on:
    these are hints, not proofs): positions beyond the URDF limits (degrees for radians, the
    recording of another robot), and an effort whose sign flipped explains the motion far
    better (a driver that reports the torque with the other sign: --effort-sign), and
    positions that jump between messages as their velocities do not say (two arms with the
    same joint names on one topic, their stamps interleaved). The sign is judged on `span`
    [s after the first stamp] (the calibration span: collision-free). `config`: the
    analysis's detector settings (its task axes: a 6-DOF arm has a null space only for
    fewer than 6)."""
    notes = []
    q = stream.q
    jump = _jumps(model, stream)
    if jump is not None:
        notes.append(jump)
    over = np.maximum(q - model.upper, model.lower - q)  # > 0: outside (inf limits: -inf)
    worst = np.max(over, axis=0)
    for j in np.flatnonzero(worst > LIMIT_SLACK):
        k = int(np.argmax(over[:, j]))
        unit = "m" if model.prismatic[j] else "rad"
        notes.append(f"{model.joint_names[j]} reaches {q[k, j]:.3f} {unit}, outside its URDF "
                     f"limits [{model.lower[j]:.3f}, {model.upper[j]:.3f}]: are the positions "
                     f"in {'metres' if unit == 'm' else 'radians'}, and of this robot?")
    # the null-space index over the (collision-free) span, with the effort as given and
    # with its sign flipped: the right sign leaves noise, the wrong one −2 P τ. Over the
    # first 1000 messages both signs looked alike on an arm that starts in a pose where
    # gravity is nearly in the range of Jᵀ; over 3 s they differed 10×
    t_all = (stream.t_ns - stream.t_ns[0]) * 1e-9
    first = stamp_order(t_all, DetectorConfig.max_gap_s)[0]
    idx = first[0] if first else np.arange(0)
    idx = idx[(t_all[idx] >= span[0]) & (t_all[idx] < span[1])]
    m, t = len(idx), t_all[idx]
    if m >= 100:
        steps = np.diff(t)
        cfg = fit_config(config or DetectorConfig(), float(np.median(steps)),
                         float(steps.max()) + 1.0)
        size = [float(np.median(np.abs(replay(model, t, q[idx], stream.dq[idx],
                                              sign * stream.tau_m[idx], cfg).N[m // 10:])
                                .max(axis=1))) for sign in (1.0, -1.0)]
        if size[1] < 0.25 * size[0]:
            notes.append(f"the effort looks sign-flipped: the null-space index over "
                         f"{t[0]:.3g}–{t[-1]:.3g} s is {size[0]:.2f} Nm as recorded, "
                         f"{size[1]:.2f} Nm with the other sign: does the driver report the "
                         "joint torque with the other sign? "
                         f"(--effort-sign {-effort_sign:+g})")
    return notes


def _jumps(model: RobotModel, stream: JointStream) -> str | None:
    """A note if more than JUMP_SHARE of the steps between consecutive messages (in order of
    arrival, stamps going forward) move a joint by more than JUMP_RAD beyond what the mean of
    the two velocities times the stamp step explains; else None."""
    t = stream.t_ns * 1e-9
    dt = np.diff(t)
    ok = dt > 0
    if np.count_nonzero(ok) < 100:
        return None
    step = np.diff(stream.q, axis=0)
    step[:, model.continuous] = np.angle(np.exp(1j * step[:, model.continuous]))  # wraps
    miss = np.abs(step - 0.5 * (stream.dq[1:] + stream.dq[:-1]) * dt[:, None])[ok].max(axis=1)
    share = float(np.mean(miss > JUMP_RAD))
    if share <= JUMP_SHARE:
        return None
    return (f"{100 * share:.0f} % of the steps between consecutive messages move a joint by "
            f"more than {JUMP_RAD:g} rad beyond what their velocities explain (up to "
            f"{float(miss.max()):.3f}): do two publishers share the topic with the same "
            "joint names (two arms, their stamps interleaved), or do the positions and "
            "velocities come from different sources?")


def thresholds_text(cfg: DetectorConfig) -> str:
    """The thresholds of the rule in charge of `cfg` (the summary line of an analysis)."""
    parts = {"score": f"score threshold {cfg.score_threshold:.3f}",
             "rows": f"row thresholds {numbers(cfg.row_threshold)} Nm",
             "residual": f"residual thresholds {numbers(cfg.residual_threshold)} Nm",
             "cusum": f"cusum threshold {cfg.cusum_threshold:.3f}",
             "glr": f"glr threshold {cfg.glr_threshold:.3f}"}
    uses = {"switching": ("score", "residual"), "combined": ("score", cfg.sequential_rule)}
    return ", ".join(parts[r] for r in uses.get(cfg.rule, (cfg.rule,)))


def gain_note(asked: DetectorConfig, used: DetectorConfig) -> str | None:
    """What `fit_config` did to the gain, if anything."""
    if np.array_equal(np.asarray(asked.gain, float), np.asarray(used.gain, float)):
        return None
    return (f"gain {numbers(asked.gain)} 1/s lowered to {numbers(used.gain)} 1/s: at the "
            f"recording's step of {used.dt * 1e3:.3g} ms, gain × step stays at most "
            f"{GAIN_STEP:g} (the observer overshoots at 1)")


def _open_peak(rep: Replay, level: str) -> tuple[float, float]:
    """(score, ratio) peaks of the `level` alert open at the end of `rep`, since its start."""
    start = max((e.stamp for e in rep.events if e.level == level and e.edge == "start"),
                default=float(rep.t[0]))
    since = rep.t >= start
    return float(rep.score[since].max()), float(rep.ratio[since].max())


PROGRESS_MIN = 10_000  # samples: a segment this long gets a progress bar
CALIBRATION_MIN_S = 1.0  # [s] a shorter calibration span is said to be one


def replay_parts(model: RobotModel, reg: Regular, config: DetectorConfig,
                 progress: bool = False) -> Replay:
    """`replay` of `reg`, a fresh detector for each gap-free segment: alerts open when the
    stamps go back end at the next part's first sample with rule "restart" (with their
    episode's peaks, as the live detector sends on a restarted robot), and those open at a
    gap end at its first sample after it with rule "gap": the observer restarts there, and
    what happened in the gap is not known (one detector over the gap would release a
    collision that ended in it only 0.3 s after the gap, and stamp that as its end)."""
    parts: list[Replay] = []
    events: list[Event] = []
    for seg, run in reg.pieces:
        if seg.n == 0:
            continue
        rep = replay(model, reg.t[run], reg.q[run], reg.dq[run], reg.tau_m[run], config,
                     progress=progress and seg.n >= PROGRESS_MIN)
        if parts:
            events += [Event(level, "end", float(reg.t[run.start]),
                             "restart" if seg.restart else "gap",
                             *_open_peak(parts[-1], level))
                       for level, on in (("contact", parts[-1].contact[-1]),
                                         ("collision", parts[-1].collision[-1])) if on]
        parts.append(rep)
        events += rep.events
    if len(parts) == 1:
        return parts[0]
    arrays = {f.name: np.concatenate([getattr(p, f.name) for p in parts])
              for f in dataclasses.fields(Replay)
              if isinstance(getattr(parts[0], f.name), np.ndarray)}
    return dataclasses.replace(parts[0], **arrays, events=tuple(events))


def analyze(path: str | Path, model: RobotModel, topic: str | None = None,
            effort_sign: float = 1.0, calibration: tuple[float, float] | None = (
                0.0, DEFAULT_CALIBRATION_S), config: DetectorConfig | None = None,
            timing: str = "auto", max_gap: float | None = None, salvage: bool = False,
            progress: bool = False, latch: bool = False, joint_prefix: str = "") -> Analysis:
    """Read, clean, calibrate (on `calibration` = (from, to) [s] after the first stamp;
    None keeps `config`'s thresholds) and replay one recording. Collisions are released
    after `config.auto_reset_s`, else `AUTO_RESET_S`; `latch` holds them (see the module
    docstring). `joint_prefix`: the JointState names the model's joints with it
    (`detector.ros2.JointMap`)."""
    bars = []

    def tick(k: int, total: int) -> None:  # the bar starts with the first messages read
        if not progress:
            return
        if not bars:
            from tqdm import tqdm

            bars.append(tqdm(desc="read", unit="msg", mininterval=0.5, total=total or None))
        bars[0].n = k
        bars[0].refresh()

    try:
        stream = read_joint_states(path, JointMap(model.joint_names, effort_sign, joint_prefix),
                                   topic,
                                   salvage, tick)
    finally:
        for b in bars:
            b.close()
    def note(text: str) -> None:  # in analysis.json, and on stderr now
        log.warning("%s: %s", path, text)
        stream.notes.append(text)

    for text in plausibility(model, stream, effort_sign, calibration or (0.0, 3.0),
                             config=config):
        note(text)
    t_rel = (stream.t_ns - stream.t_ns[0]) * 1e-9
    base = config or DetectorConfig()
    release = "config"
    if latch:
        if base.auto_reset_s is not None:
            note(f"--latch: the config's auto_reset_s = {base.auto_reset_s:g} s is not used "
                 "(a collision stays until the recording ends)")
        base, release = dataclasses.replace(base, auto_reset_s=None), "latch"
    elif base.auto_reset_s is None:
        base, release = dataclasses.replace(base, auto_reset_s=AUTO_RESET_S), "default"
    d = np.diff(t_rel)  # in order of arrival: a restart's interleaved stamps would mislead
    nominal = float(np.median(d[d > 0])) if np.any(d > 0) else base.dt
    gap = float(max_gap) if max_gap is not None else max(base.max_gap_s, 5.0 * nominal)
    if config is not None and max_gap is None and gap > config.max_gap_s:
        note(f"the config's max_gap_s = {config.max_gap_s:g} s is under 5 of the recording's "
             f"steps ({nominal * 1e3:.3g} ms): {gap:g} s is used (--max-gap sets it)")
    reg = regularize(t_rel, stream.q, stream.dq, stream.tau_m, max_gap=gap, strategy=timing,
                     angles=model.continuous)
    if reg.dropped > 0.1 * len(stream.t_ns):
        note(f"{reg.dropped} of {len(stream.t_ns)} messages repeat a stamp already seen and "
             "were dropped: do two publishers share the topic (two arms with the same joint "
             "names)?")
    cfg = fit_config(base, reg.nominal_dt, gap)
    if (said := gain_note(base, cfg)) is not None and config is not None:
        note(said)  # (the default gain lowered for a slow stream is the summary's to say)
    if calibration is not None:
        a, b = calibration
        span = (reg.t >= a) & (reg.t < b)
        if np.count_nonzero(span) < 20:
            raise InputError(f"calibration span {a:g}–{b:g} s has {np.count_nonzero(span)} "
                             f"samples (the recording lasts {reg.t[-1]:.3f} s)")
        try:
            cfg = calibrate(model, reg.t[span], reg.q[span], reg.dq[span], reg.tau_m[span],
                            config=cfg)
        except InputError as exc:
            raise InputError(f"calibration on {a:g}–{b:g} s of {path} ({reg.duration:.3f} s "
                             f"long): {exc}; calibrate on another span (--calibrate FROM:TO) "
                             "or keep the configured thresholds (--no-calibrate)") from None
        calibration = (a, min(b, float(reg.t[-1])))  # the span used, on the analysis axis
        if b > reg.t[-1]:
            note(f"the calibration span {a:g}–{b:g} s runs past the recording's end: "
                 f"calibrated on {a:g}–{reg.t[-1]:.3f} s")
        floored = sum(1 for sigma in np.broadcast_to(cfg.noise_std, (model.n,))
                      if sigma <= SIGMA_FLOOR)
        if 2 * floored > model.n:
            note(f"the torque readings look noise-free: the noise σ of {floored} of {model.n} "
                 f"joints is at its {SIGMA_FLOOR * 1e3:g} mNm floor (a simulation at 0 % "
                 "sensor error?). The score then measures the model's error, which changes "
                 f"with the motion: thresholds set on {calibration[0]:g}–{calibration[1]:g} s "
                 "may not hold for the other motions. Calibrate on a span that covers them "
                 "(--calibrate FROM:TO), or give thresholds (--no-calibrate "
                 "--detector-config)")
        covered = float(reg.t[span][-1] - reg.t[span][0])
        if covered < CALIBRATION_MIN_S:
            note(f"the calibration span {a:g}–{b:g} s covers only {covered:.3f} s "
                 f"({np.count_nonzero(span)} samples): thresholds set by so short a span's "
                 "maximum sit low, and false alarms follow; calibrate on a few seconds of the "
                 "robot's usual motion (--calibrate FROM:TO)")
    rep = replay_parts(model, reg, cfg, progress=progress)
    if release != "latch" and len(rep.collision) and rep.collision[-1]:
        since = next((e for e in reversed(rep.events)
                      if e.level == "collision" and e.edge == "start"), None)
        note("a collision alarm is still on at the end of the recording" + (
            f" (since {since.stamp:.3f} s, rule {since.rule})" if since else "") + ": its "
             f"ratio never stayed below {cfg.release_ratio:g} of its threshold for "
             f"auto_reset_s = {cfg.auto_reset_s:g} s, so a later collision in it is not "
             "reported apart; if that is noise near the threshold, calibrate on a longer "
             "span of the usual motion (--calibrate FROM:TO) or raise the rule's threshold")
    if len(rep.contact) and rep.contact[-1] and not rep.collision[-1]:
        since = next((e for e in reversed(rep.events)
                      if e.level == "contact" and e.edge == "start"), None)
        note("a contact is still on at the end of the recording" + (
            f" (since {since.stamp:.3f} s)" if since else "") + ": its start has no end "
             "edge in events.csv")
    if calibration is not None:
        found = transients(reg.t[span], rep.score[span], (a, b))  # the samples calibrated on
        if found:
            where = ", ".join(f"{tr.start:.3f}–{tr.end:.3f} s ({tr.peak:.0f}×)" for tr in sorted(
                found, key=lambda tr: -tr.peak)[:5]) + (" ..." if len(found) > 5 else "")
            note(f"the calibration span {calibration[0]:g}–{calibration[1]:g} s holds "
                 f"{len(found)} transient(s) of the null-space score that sensor noise does "
                 f"not make (above {TRANSIENT_FACTOR:g}× its "
                 f"{100 * TRANSIENT_QUANTILE:.0f}th percentile there for "
                 f"≥ {1e3 * TRANSIENT_MIN_S:.0f} ms; the largest first): {where}. If that was a collision or "
                 "another contact, the thresholds were raised to it and collisions like it "
                 "go unseen: calibrate on a span without it (--calibrate FROM:TO)")
    return Analysis(stream, reg, cfg, calibration, rep, int(stream.t_ns[0]) * 1e-9, release,
                    model.ee_frame)


# --- outputs -----------------------------------------------------------------------------
def _atomic_write(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def check_out(out: Path) -> None:
    """ConfigError unless `out` is a folder or can be made one: checked before a long
    analysis, not found out when it writes."""
    p = out
    while not p.exists() and p.parent != p:
        p = p.parent
    if not p.is_dir():
        what = "is a file" if p == out else f"is inside {p}, a file"
        raise ConfigError(f"--out {out} {what}, not a folder (for events.csv, analysis.json "
                          "and analysis.png)")
    if not os.access(p, os.W_OK | os.X_OK):
        raise ConfigError(f"--out {out}: cannot write into {p}")


def events_table(events: list[dict]) -> str:
    """A fixed-width table of the events, for the terminal."""
    lines = [f"{'stamp [s]':>18} {'t [s]':>9} {'level':9} {'edge':5} {'rule':9} {'peak':>8}"]
    lines += [f"{e['stamp']:18.6f} {e['t']:9.3f} {e['level']:9} {e['edge']:5} {e['rule']:9} "
              f"{e['peak']:8.2f}" for e in events]
    return "\n".join(lines)


def write_outputs(an: Analysis, out: Path, effort_sign: float) -> list[Path]:
    """events.csv, analysis.json and analysis.png in `out` (created if needed)."""
    check_out(out)
    out.mkdir(parents=True, exist_ok=True)
    events = an.events()
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(events[0]) if events else
                       ["level", "edge", "stamp", "t", "rule", "peak", "peak_ratio"])
    w.writeheader()
    w.writerows(events)
    report = an.report()
    report["effort_sign"] = effort_sign
    png = out / "analysis.png"
    _atomic_write(png, figure_png(an))
    _atomic_write(out / "events.csv", buf.getvalue().encode())
    _atomic_write(out / "analysis.json", json.dumps(report, indent=1).encode())
    return [out / "events.csv", out / "analysis.json", png]


def figure_png(an: Analysis) -> bytes:
    """τ_ext, N, score with its thresholds and the alerts over time, as PNG bytes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    r, cfg = an.result, an.config
    step = max(1, len(r.t) // 20000)
    t = r.t[::step]
    fig, ax = plt.subplots(4, 1, figsize=(11, 9), sharex=True)
    for j, name in enumerate(an.stream.names):
        ax[0].plot(t, r.tau_ext[::step, j], lw=0.7, label=name)
        ax[1].plot(t, r.N[::step, j], lw=0.7)
    ax[0].set_ylabel("τ_ext [Nm]")
    ax[0].legend(fontsize=6, ncol=4, loc="upper right")
    ax[1].set_ylabel("N [Nm]")
    ax[2].plot(t, r.score[::step], lw=0.7, color="k", label="score")
    ax[2].axhline(cfg.score_threshold, color="tab:red", ls="--", lw=0.8,
                  label=f"collision threshold {cfg.score_threshold:.2f}")
    ax[2].axhline(cfg.score_threshold * cfg.contact_ratio, color="tab:orange", ls=":", lw=0.8,
                  label="contact level")
    ax[2].set_ylabel("score")
    ax[2].legend(fontsize=7, loc="upper right")
    ax[2].set_yscale("symlog", linthresh=max(cfg.score_threshold, 1e-3))
    ax[2].set_ylim(bottom=0)
    ax[3].plot(t, r.ratio[::step], lw=0.7, color="tab:blue", label=f"ratio ({cfg.rule})")
    ax[3].axhline(1.0, color="tab:red", ls="--", lw=0.8)
    ax[3].set_yscale("symlog", linthresh=1.0)
    band = ax[3].get_xaxis_transform()  # x in data, y in axes fraction: full-height bands
    ax[3].fill_between(t, 0.5, 1, where=r.collision[::step], step="post", transform=band,
                       color="tab:red", alpha=0.25, label="collision alert")
    ax[3].fill_between(t, 0, 0.5, where=r.contact[::step], step="post", transform=band,
                       color="tab:orange", alpha=0.3, label="contact alert")
    ax[3].set_ylabel("statistic / threshold")
    ax[3].set_xlabel(f"time [s] after {an.t0:.3f} (bag time)")
    ax[3].legend(fontsize=7, loc="upper right")
    for seg in an.regular.segments[1:]:  # a gap grey, a restart red
        for a in ax:
            a.axvline(seg.start, color="tab:red" if seg.restart else "grey", lw=0.6, ls="-.")
    if an.regular.restarts:
        ax[3].set_xlabel(f"time [s] after {an.t0:.3f} (bag time), in order of arrival: "
                         f"{len(an.regular.restarts)} restart(s) (red) laid end to end")
    fig.suptitle(f"{an.stream.path.name} {an.stream.topic}: {len(an.result.events)} events")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return buf.getvalue()
