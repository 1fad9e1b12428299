"""Figures (PNG, matplotlib Agg): the paper's Fig. 3-7, detectability maps, campaign plots."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from .common import RULE_COLORS, RULE_LABELS, RULES, force_only, model_for

DPI = 110


def _shade(ax, intervals, label: bool = True) -> None:
    for i, (a, b) in enumerate(intervals):
        ax.axvspan(a, b, color="orange", alpha=0.25, lw=0,
                   label="collision" if (label and i == 0) else None)


def _save(fig, path: Path) -> Path:
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def fig3_forces(t, F_e, F_c, intervals, path: Path, scenario: str = "paper",
                links: list[str] | None = None) -> Path:
    """The paper's Fig. 3 for `scenario`, whose collisions push on `links` (in order)."""
    fig, axs = plt.subplots(3, 1, figsize=(9, 7), sharex=True, constrained_layout=True)
    for i, ax_name in enumerate("xyz"):
        axs[0].plot(t, F_e[:, i], label=f"$F_{{e{ax_name}}}$")
        axs[1].plot(t, F_e[:, 3 + i], label=f"$M_{{e{ax_name}}}$")
        axs[2].plot(t, F_c[:, i], label=f"$F_{{c{ax_name}}}$")
    axs[0].set_ylabel("force [N]")
    axs[0].set_title("(a) end-effector wrench $F_e$: forces (on the robot, world axes)")
    axs[1].set_ylabel("moment [Nm]")
    axs[1].set_title("(a) end-effector wrench $F_e$: moments")
    axs[2].set_ylabel("force [N]")
    where = ", ".join(dict.fromkeys(links or ())) or "no link"
    axs[2].set_title(f"(b) collision force $F_c$ on {where}")
    for ax in axs:
        _shade(ax, intervals)
        ax.legend(loc="upper left", ncol=4, fontsize=8)
        ax.grid(alpha=0.3)
    axs[-1].set_xlabel("time [s]")
    fig.suptitle(f"Fig. 3 — applied forces versus time ({scenario} scenario)")
    return _save(fig, path)


def _joint_panels(path: Path, title: str, ylabel: str, intervals, legend_cols: int,
                  draw) -> Path:
    """Joints 1–3 as stacked panels over time: `draw(ax, j)` plots joint j's curves; the
    collision windows are shaded. `ylabel` is formatted with the joint number."""
    fig, axs = plt.subplots(3, 1, figsize=(9, 7), sharex=True, constrained_layout=True)
    for j, ax in enumerate(axs):
        draw(ax, j)
        _shade(ax, intervals)
        ax.set_ylabel(ylabel.format(j + 1))
        ax.grid(alpha=0.3)
    axs[0].legend(loc="upper left", ncol=legend_cols, fontsize=8)
    axs[-1].set_xlabel("time [s]")
    fig.suptitle(title)
    return _save(fig, path)


def _band(ax, value: float, label: str, lw: float) -> None:
    """A symmetric threshold ±value, labelled once."""
    ax.axhline(value, color="tab:red", ls="--", lw=lw, label=label)
    ax.axhline(-value, color="tab:red", ls="--", lw=lw)


def fig4_tau_ext(t, tau_hat, tau_true, tau_e, thr_free, intervals, path: Path) -> Path:
    def draw(ax, j):
        ax.plot(t, tau_hat[:, j], color="tab:blue", lw=1.0, label="observer $r$ (estimate)")
        ax.plot(t, tau_true[:, j], color="k", lw=0.8, ls="--", label="true $τ_{ext}$")
        ax.plot(t, tau_e[:, j], color="gray", lw=0.8, ls=":", label="true $τ_e = J^T F_e$")
        _band(ax, thr_free[j], "residual threshold (calibrated on free motion)", 1)

    return _joint_panels(path, "Fig. 4 — external torque $τ_{ext}$, joints 1–3, 0 % error: "
                         "$F_e$ dominates, the collisions are not separable",
                         "joint {} [Nm]", intervals, 2, draw)


def fig_N(t, N, intervals, path: Path, title: str, N_nocoll=None, thr=None) -> Path:
    def draw(ax, j):
        ax.plot(t, N[:, j], color="tab:blue", lw=0.8, label="with collisions")
        if N_nocoll is not None:
            ax.plot(t, N_nocoll[:, j], color="k", lw=1.2, ls=":", label="without collisions")
        if thr is not None:
            _band(ax, thr[j], "row threshold (calibrated on the task)", 1.2)

    return _joint_panels(path, title, "$N_{}$ [Nm]", intervals, 3, draw)


def fig_ratios(levels, path: Path) -> Path:
    """Statistic / threshold of every rule, per error level (1 = threshold)."""
    fig, axs = plt.subplots(len(levels), 1, figsize=(9, 2.6 * len(levels)), sharex=True,
                            constrained_layout=True, squeeze=False)
    for ax, lr in zip(axs[:, 0], levels, strict=True):
        t = lr.traces["t"]
        for rule in RULES:
            r = lr.traces["ratios"][rule]
            ax.plot(t, r, lw=0.8, color=RULE_COLORS[rule], label=RULE_LABELS[rule]
                    + (" (F_e without moments)" if force_only(rule) else ""))
        ax.plot(t, lr.traces["residual_ratio_free"], lw=0.8, color="tab:orange",
                label="plain residual, calibrated on free motion")
        ax.axhline(1.0, color="k", ls="--", lw=1, label="threshold")
        _shade(ax, lr.traces["intervals"], label=False)
        top = max(float(np.nanmax(lr.traces["residual_ratio_free"])), 10.0)
        ax.set_yscale("log")
        ax.set_ylim(1e-2, 10 ** np.ceil(np.log10(top) + 0.3))
        ax.set_ylabel("statistic / threshold")
        ax.set_title(f"{lr.level:g} % error (thresholds calibrated on the task unless noted)")
        ax.grid(alpha=0.3, which="both")
    axs[0, 0].legend(loc="upper left", ncol=2, fontsize=7)
    axs[-1, 0].set_xlabel("time [s]")
    fig.suptitle("Every rule's statistic over its threshold (> 1 fires); collisions shaded")
    return _save(fig, path)


def fig_detectability(robot: Any, t, q, intervals, path: Path, link: str | None = None,
                      point=(0.0, 0.0, 0.1), at_s: float | None = None) -> Path:
    """(a, b) gains per link and world axis at one pose, full and force-only task;
    (c) the gains of `link` along the trajectory."""
    from detector import detectability_along, detectability_map

    model = model_for(robot)
    at_s = intervals[0][0] if (at_s is None and intervals) else (at_s or 0.0)
    k = int(np.clip(np.searchsorted(t, at_s), 0, len(t) - 1))
    maps = {td: detectability_map(model, q[k], point=point, task_dims=td)
            for td in (None, "force")}
    link = link or maps[None].links[min(2, len(maps[None].links) - 1)]
    stride = max(1, len(t) // 600)
    _, _fractions, gains = detectability_along(model, q[::stride], [link], point)
    fig = plt.figure(figsize=(10, 7.5), constrained_layout=True)
    gs = fig.add_gridspec(2, 2)
    vmax = max(float(m.gains.max()) for m in maps.values()) or 1.0
    for i, (td, m) in enumerate(maps.items()):
        ax = fig.add_subplot(gs[0, i])
        im = ax.imshow(m.gains, cmap="viridis", vmin=0, vmax=vmax, aspect="auto")
        for (r, c), v in np.ndenumerate(m.gains):
            ax.text(c, r, f"{v:.3f}\n{100 * m.fractions[r, c]:.0f} %", ha="center",
                    va="center", fontsize=7, color="w" if v < 0.6 * vmax else "k")
        ax.set_xticks(range(3), ["x", "y", "z"])
        ax.set_yticks(range(len(m.links)), m.links, fontsize=7)
        ax.set_xlabel("world force direction")
        task = "6-D wrench task" if td is None else "force-only task"
        ax.set_title(f"({'ab'[i]}) {task}, null dim {m.null_dim}: gain [Nm/N], "
                     "surviving %", fontsize=9)
        fig.colorbar(im, ax=ax, label="null-space signal per newton [Nm/N]")
    ax = fig.add_subplot(gs[1, :])
    for i, ax_name in enumerate("xyz"):
        ax.plot(t[::stride], gains[:, 0, i], label=f"force along world {ax_name}")
    _shade(ax, intervals)
    ax.axvline(t[k], color="k", lw=0.8, ls=":", label=f"pose of (a, b): t = {t[k]:.2f} s")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("gain [Nm/N]")
    ax.set_title(f"(c) {link}, point {tuple(point)} m in the link frame, 6-D task, along "
                 "the trajectory", fontsize=9)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.suptitle(f"Detectability map ({model.name}): how much of a collision force survives the "
                 "null-space projection")
    return _save(fig, path)


def reproduce_figures(levels, out: Path) -> list[Path]:
    """Every reproduce figure from the per-level results (`reproduce.LevelResult`)."""
    out = Path(out)
    by = {lr.level: lr for lr in levels}
    paths = []
    if 0.0 in by:
        tr = by[0.0].traces
        t, iv = tr["t"], tr["intervals"]
        paths.append(fig3_forces(t, tr["F_e"], tr["F_c"], iv, out / "fig3_forces.png",
                                 tr["scenario"], tr["collision_links"]))
        paths.append(fig4_tau_ext(t, tr["tau_ext"], tr["tau_true"], tr["tau_e"],
                                  tr["residual_threshold_free"], iv, out / "fig4_tau_ext.png"))
        paths.append(fig_N(t, tr["N"], iv, out / "fig5_N_0pct.png",
                           "Fig. 5 — rows 1–3 of N, 0 % error: with and without collisions",
                           N_nocoll=tr["N_nocoll"]))
        paths.append(fig_detectability(tr["robot"], t, tr["q"], iv,
                                       out / "fig_detectability.png"))
    for lv, name in ((5.0, "fig6_N_5pct.png"), (10.0, "fig7_N_10pct.png")):
        if lv in by:
            tr = by[lv].traces
            n = "6" if lv == 5.0 else "7"
            paths.append(fig_N(tr["t"], tr["N"], tr["intervals"], out / name,
                               f"Fig. {n} — rows 1–3 of N, {lv:g} % error of the sensor "
                               "range, with the paper rule's thresholds",
                               thr=tr["row_threshold"]))
    for lv, lr in by.items():
        if lv not in (0.0, 5.0, 10.0):
            tr = lr.traces
            paths.append(fig_N(tr["t"], tr["N"], tr["intervals"],
                               out / f"fig_N_{lv:g}pct.png",
                               f"rows 1–3 of N, {lv:g} % error", thr=tr["row_threshold"]))
    paths.append(fig_ratios(levels, out / "fig_ratios.png"))
    return paths


def campaign_figures(summary: dict, out: Path) -> list[Path]:
    """ROC curves, P_D versus predicted SNR, and delays, from `campaign.aggregate`."""
    out = Path(out)
    paths = []
    fig, ax = plt.subplots(figsize=(7, 5.5), constrained_layout=True)
    for rule in RULES:
        r = summary["roc"][rule]
        fa, pd = np.asarray(r["p_fa"], float), np.asarray(r["p_d"], float)
        ax.plot(np.maximum(fa, 1e-4), pd, color=RULE_COLORS[rule], drawstyle="steps-post",
                label=f"{RULE_LABELS[rule]} (AUC {summary['auc'][rule]:.3f})")
    ax.axvline(0.01, color="gray", ls=":", lw=1, label="operating point, P_FA = 0.01")
    ax.set_xscale("log")
    ax.set_xlim(1e-4, 1.0)
    ax.set_ylim(0, 1.02)
    ax.set_xlabel("P_FA: share of 1-s collision-free segments with an alarm (1e-4 = none)")
    ax.set_ylabel("P_D: share of collisions detected")
    ax.set_title(f"ROC, {summary['runs']} random runs (iiwa + panda), "
                 f"{summary['collisions']} collisions\n(force-only rule: the "
                 f"{summary['force_task_runs']} runs with a force-only task)", fontsize=10)
    ax.legend(fontsize=8, loc="lower right")
    ax.grid(alpha=0.3, which="both")
    paths.append(_save(fig, out / "campaign_roc.png"))

    fig, ax = plt.subplots(figsize=(7, 5), constrained_layout=True)
    for rule in RULES:
        bins = summary["p_d_vs_snr"][rule]
        x = [np.sqrt(max(b["snr_lo"], 0.25) * (b["snr_hi"] or b["snr_lo"] * 4)) for b in bins]
        y = [np.nan if b["p_d"] is None else b["p_d"] for b in bins]
        ax.plot(x, y, "o-", color=RULE_COLORS[rule], label=RULE_LABELS[rule])
    for b, xi in zip(summary["p_d_vs_snr"]["score"], x, strict=True):
        ax.annotate(f"n={b['n']}", (xi, 0.02), ha="center", fontsize=7, color="gray")
    ax.set_xscale("log")
    ax.set_ylim(-0.02, 1.05)
    ax.set_xlabel("predicted null-space SNR of the collision (gain × |F| / noise σ of s)")
    ax.set_ylabel("P_D at P_FA = 0.01 per s")
    ax.set_title("P_D versus the collision's predicted null-space SNR (n = collisions per "
                 "bin)\nlow SNR: the miss is the physics' (projection + noise); high SNR: "
                 "the rule's", fontsize=9)
    ax.legend(fontsize=8, loc="upper left")
    ax.grid(alpha=0.3, which="both")
    paths.append(_save(fig, out / "campaign_pd_vs_snr.png"))

    fig, ax = plt.subplots(figsize=(7, 4), constrained_layout=True)
    labels, p50, p90 = [], [], []
    for rule in RULES:
        d = summary["delay_ms_at_operating_point"][rule]
        labels.append(f"{RULE_LABELS[rule]}\n{d['detected']}/{d['of']} detected")
        p50.append(d.get("p50", np.nan))
        p90.append(d.get("p90", np.nan))
    xs = np.arange(len(labels))
    ax.bar(xs - 0.2, p50, 0.4, label="median", color="tab:blue")
    ax.bar(xs + 0.2, p90, 0.4, label="90th percentile", color="tab:orange")
    ax.set_xticks(xs, labels, fontsize=7)
    ax.set_ylabel("detection delay [ms]")
    ax.set_title("Detection delay at the operating point P_FA = 0.01 per s", fontsize=10)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, axis="y")
    paths.append(_save(fig, out / "campaign_delays.png"))
    return paths


SWEEP_STYLE = {"rows": ("tab:blue", ":"), "score": ("tab:green", ":"),
               "residual": ("tab:red", ":"), "cusum": ("tab:orange", "--"),
               "glr": ("tab:brown", "--"), "combined": ("k", "-"),
               "combined_glr": ("tab:gray", "-"), "combined_fa": ("tab:cyan", "-"),
               "force": ("tab:purple", ":"), "force_combined": ("tab:pink", "-"),
               "oracle": ("0.35", "-.")}


def sweep_figure(summary: dict, path: Path) -> Path:
    """P(detect) of each collision against the error level, one line per rule, with the
    Wilson 95 % band (the sweep of `evaluation.sweep`)."""
    levels = [lv["error_percent"] for lv in summary["levels"]]
    x = np.arange(len(levels))
    n_coll = len(summary["levels"][0]["rules"]["score"]["p_detect"])
    fig, axs = plt.subplots(1, n_coll, figsize=(4.2 * n_coll, 4.2), sharey=True,
                            constrained_layout=True)
    for c, ax in enumerate(np.atleast_1d(axs)):
        for rule, label in summary["rules"].items():
            p = [lv["rules"][rule]["p_detect"][c] for lv in summary["levels"]]
            lo = [lv["rules"][rule]["ci95"][c][0] for lv in summary["levels"]]
            hi = [lv["rules"][rule]["ci95"][c][1] for lv in summary["levels"]]
            color, ls = SWEEP_STYLE.get(rule, (None, "-"))
            ax.plot(x, p, color=color, ls=ls, marker="o", ms=3, label=label)
            if rule != "oracle":  # a reference, drawn as a line only
                ax.fill_between(x, lo, hi, color=color, alpha=0.08, lw=0)
        bound = [lv["oracle"]["gaussian_bound"][c] if "oracle" in lv else np.nan
                 for lv in summary["levels"]]
        ax.plot(x, bound, "x", color="0.35", label="Φ(d − u): the reference told the time too")
        ax.set_xticks(x, [f"{v:g}" for v in levels])
        ax.set_xlabel("sensor error [% of range]")
        ax.set_title(f"C{c + 1}")
        ax.grid(alpha=0.3)
    np.atleast_1d(axs)[0].set_ylabel(f"P(detect), {summary['seeds']} seeds per level")
    np.atleast_1d(axs)[-1].legend(fontsize=7, loc="lower left")
    fig.suptitle("Paper scenario: P(detect) against the sensor error (bands: Wilson 95 %)")
    return _save(fig, path)
