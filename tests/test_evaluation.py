"""A reduced `reproduce` / `evaluate`: outputs exist and agree with `detector.replay`; at zero
error the null-space rules catch the paper's 3 collisions with no false alarm while the plain
residual (calibrated on free motion) false-alarms on F_e."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from detector import DetectorConfig, replay
from detector.errors import ConfigError, ModelError
from evaluation import metrics
from evaluation.common import model_for

pytestmark = [pytest.mark.parallel,
              pytest.mark.timeout(900)]  # the shared 2-core machine can be slow

DURATION_S = 9.0  # the paper scenario cropped after its last collision (7.8-8.0 s)


@pytest.fixture(scope="module")
def reproduced(tmp_path_factory):
    from evaluation.reproduce import reproduce

    out = tmp_path_factory.mktemp("reproduce")
    summary = reproduce(out, levels=(0.0,), jobs=1, duration_s=DURATION_S, progress=False)
    return out, summary


@pytest.fixture(scope="module")
def paper_run():
    import sim

    sc = sim.load_scenario("paper").with_changes(duration_s=DURATION_S)
    return sim.run_scenario(sc, seed=0, error_percent=0.0)


def test_reproduce_writes_figures_and_tables(reproduced) -> None:
    out, summary = reproduced
    for name in ("fig3_forces.png", "fig4_tau_ext.png", "fig5_N_0pct.png",
                 "fig_detectability.png", "fig_ratios.png", "results.md", "results.json"):
        assert (out / name).stat().st_size > 1000, name
    data = json.loads((out / "results.json").read_text())
    assert data["levels"] == json.loads(json.dumps(summary["levels"]))
    md = (out / "results.md").read_text()
    assert "paper per-row rule on N" in md and "plain residual" in md


def test_zero_error_null_space_rules_catch_all_residual_false_alarms(reproduced) -> None:
    _, summary = reproduced
    lv = summary["levels"][0]
    assert lv["error_percent"] == 0.0
    task = lv["calibrations"]["task"]["rules"]
    for rule in ("rows", "score", "force"):
        assert task[rule]["detected"] == [True, True, True], rule
        assert task[rule]["false_alarms"] == 0, rule
        assert all(0 <= d <= 1e3 * metrics.GRACE_S for d in task[rule]["delay_ms"])
    free_residual = lv["calibrations"]["free"]["rules"]["residual"]
    assert free_residual["false_alarms"] >= 1  # F_e alone trips it
    assert free_residual["alarm_time_share"] > 0.5


def test_reproduce_agrees_with_detector_replay(reproduced, paper_run) -> None:
    out, summary = reproduced
    thr = summary["levels"][0]["calibrations"]["task"]["thresholds"]["full"]
    cfg = DetectorConfig.from_dict(thr)
    model = model_for("iiwa")
    rep = replay(model, paper_run.t, paper_run.q, paper_run.dq, paper_run.tau_m, cfg)
    with np.load(out / "traces.npz") as z:
        np.testing.assert_allclose(z["L0_N"], rep.N, atol=1e-9)
        np.testing.assert_allclose(z["L0_score_ratio"], rep.ratio_of("score"), rtol=1e-9)
    iv = [(float(a), float(b)) for a, b in paper_run.collision_intervals()]
    for rule in ("rows", "score", "residual"):
        o = metrics.outcome(paper_run.t, rep.ratio_of(rule), iv).to_dict()
        got = summary["levels"][0]["calibrations"]["task"]["rules"][rule]
        assert o["detected"] == got["detected"] and o["delay_ms"] == got["delay_ms"], rule


def test_alarm_emulation_matches_the_detector(paper_run) -> None:
    """`metrics.alarm_onsets` is the Detector's collision latch with auto-reset."""
    model = model_for("iiwa")
    arrays = (paper_run.t, paper_run.q, paper_run.dq, paper_run.tau_m)
    for rule, thr in (("rows", {"row_threshold": 0.05}), ("score", {"score_threshold": 3.0}),
                      ("residual", {"residual_threshold": 20.0})):
        cfg = DetectorConfig(rule=rule, auto_reset_s=metrics.HOLD_S, **thr)
        rep = replay(model, *arrays, cfg)
        starts = [e.stamp for e in rep.events if e.level == "collision" and e.edge == "start"]
        assert starts, rule
        np.testing.assert_allclose(metrics.alarm_onsets(paper_run.t, rep.ratio_of(rule)),
                                   starts, atol=1e-12)


def test_reproduce_reports_collisions_outside_a_cropped_run_as_not_in_it(tmp_path) -> None:
    """Cropped to 0.5 s, the paper's collisions (6 / 6.9 / 7.8 s) are n/a, not missed, and
    results.json is strict JSON (it held -Infinity peaks)."""
    from evaluation.reproduce import reproduce

    def no_constant(name):
        raise ValueError(f"not strict JSON: {name}")

    summary = reproduce(tmp_path, levels=(0.0,), jobs=1, duration_s=0.5, progress=False,
                        figures=False)
    data = json.loads((tmp_path / "results.json").read_text(), parse_constant=no_constant)
    assert data["levels"] == summary["levels"]
    lv = data["levels"][0]
    assert [(c["start"], c["in_run"]) for c in lv["collisions"]] == [
        (6.0, False), (6.9, False), (7.8, False)]
    for cal in ("task", "free"):
        for rule, r in lv["calibrations"][cal]["rules"].items():
            for key in ("detected", "delay_ms", "masked", "peak_ratio"):
                assert r[key] == [None, None, None], (cal, rule, key)
    md = (tmp_path / "results.md").read_text()
    assert "| n/a | n/a | n/a |" in md and "✗" not in md.split("### ")[1]
    assert "n/a = not in the run (cropped to 0.5 s)" in md


def test_reproduce_scores_in_run_collisions_and_marks_the_rest() -> None:
    """One collision of two in the (cropped) run: its outcome in its column, n/a beside."""
    from evaluation.common import RULES
    from evaluation.reproduce import _scored, markdown_table

    t = np.arange(0.0, 1.0, 1e-3)
    ratio = np.where((t >= 0.3) & (t < 0.4), 5.0, 0.1)
    r = _scored(t, ratio, [(0.3, 0.4)], [True, False])
    assert r["detected"] == [True, None] and r["masked"] == [False, None]
    assert r["delay_ms"][1] is None and r["peak_ratio"] == [5.0, None]
    assert r["delay_ms"][0] == pytest.approx(1.0)  # debounced over 2 samples
    rules = {rule: r for rule in (*RULES, "force_on_full_wrench")}
    summary = {"scenario": "s", "seed": 0, "calibration_seed": 1000, "duration_s": 1.0,
               "levels": [{"error_percent": 0.0, "collisions": [
                   {"force": [50, 0, 0], "start": 0.3, "in_run": True},
                   {"force": [0, 50, 0], "start": 2.0, "in_run": False}],
                   "calibrations": {c: {"rules": rules} for c in ("task", "free")}}]}
    md = markdown_table(summary)
    assert "| ✓ 1 ms | n/a |" in md and "n/a = not in the run (cropped to 1 s)" in md
    # every row has the header's cells, with collisions and without (a scenario with none
    # gave a 5-cell header over a 4-cell separator)
    for collisions in (summary["levels"][0]["collisions"], []):
        rows = [line for line in markdown_table({**summary, "levels": [
            {**summary["levels"][0], "collisions": collisions}]}).splitlines()
            if line.startswith("|")]
        assert len({line.count("|") for line in rows}) == 1, rows


def test_reproduce_and_evaluate_reject_bad_options_before_simulating(tmp_path) -> None:
    import importlib

    from evaluation.campaign import evaluate
    from evaluation.reproduce import reproduce

    for kw, msg in (({"gain": 0.0}, r"--gain: gain must be positive"),
                    ({"levels": (0.0, float("nan"))}, r"--levels must be"),
                    ({"levels": ()}, r"--levels must be"),
                    ({"levels": (0.0, 5.0, 0.0)}, r"--levels lists a level twice"),
                    ({"duration_s": 0.0}, r"--duration must be a positive number of seconds"),
                    ({"duration_s": float("inf")}, r"--duration must be a positive number")):
        with pytest.raises(ConfigError, match=msg):
            reproduce(tmp_path / "r", **{"levels": (0.0,), "jobs": 1, "progress": False, **kw})
    for kw, msg in (({"runs": 0}, r"--runs must be at least 1, got 0"),
                    ({"duration_s": 0.0}, r"--duration must be a positive number"),
                    ({"duration_s": float("nan")}, r"--duration must be a positive number")):
        with pytest.raises(ConfigError, match=msg):
            evaluate(tmp_path / "e", **{"runs": 1, "jobs": 1, "progress": False, **kw})
    from evaluation.sweep import sweep  # its levels were not checked: -1 ran for minutes

    for kw, msg in (({"levels": (-1.0,)}, r"--levels must be"),
                    ({"seeds": 0}, r"--seeds must be a whole number >= 1, got 0"),
                    ({"heldout_min": 0.0}, r"--heldout-min must be a positive number")):
        with pytest.raises(ConfigError, match=msg):
            sweep(tmp_path / "s", **{"levels": (0.0,), "jobs": 1, "progress": False, **kw})
    assert not any((tmp_path / d).exists() for d in ("r", "e", "s"))
    cli = importlib.import_module("server.cli")
    assert cli.main(["evaluate", "--runs", "1", "--duration", "0", "--out",
                     str(tmp_path / "e3")]) == 2


def test_roc_and_auc_basics() -> None:
    pos, neg = np.array([3.0, 4.0, 0.5]), np.array([0.1, 0.2, 1.0, 0.3])
    assert metrics.auc(pos, neg) == pytest.approx((4 + 4 + 3) / 12)
    r = metrics.roc(pos, neg)
    assert r["p_d"][0] == 0.0 and r["p_d"][-1] == 1.0 and r["p_fa"][-1] == 1.0
    c = metrics.scale_at_fa(neg, 0.25)
    assert np.mean(neg > c) <= 0.25 and np.mean(pos > c) == 1.0
    assert metrics.scale_at_fa(neg, 0.0) == 1.0 and np.mean(pos > 1.0) == pytest.approx(2 / 3)


def test_evaluate_small_campaign_resumes_and_agrees(tmp_path) -> None:
    import sim
    from evaluation.campaign import aggregate, draw, evaluate
    from evaluation.common import ROC_SCALES, calibrated_config, without_collisions

    s = evaluate(tmp_path, runs=1, seed=3, jobs=1, duration_s=2.5, progress=False)
    assert s["runs"] == 1 and s["runs_this_call"] == 1
    for name in ("campaign.json", "campaign_roc.png", "campaign_pd_vs_snr.png",
                 "campaign_delays.png", "runs/run_00000.json"):
        assert (tmp_path / name).exists(), name
    assert set(s["auc"]) == {"rows", "score", "residual", "cusum", "glr", "combined", "force",
                             "force_combined"}
    with pytest.raises(ConfigError):
        evaluate(tmp_path, runs=1, seed=3, jobs=1, duration_s=2.5, progress=False)
    s = evaluate(tmp_path, runs=2, seed=3, jobs=1, duration_s=2.5, progress=False,
                 resume=True, figures=False)
    assert s["runs"] == 2 and s["runs_this_call"] == 1
    assert aggregate(tmp_path, figures=False)["collisions"] == s["collisions"]
    for rule, a in s["auc"].items():  # finding more collisions can only raise the AUC
        if a == a:
            assert all(b >= a - 1e-12 for b in s["auc_bound"][rule].values()), rule
            assert set(s["auc_by_snr"][rule]) == {"below 1", "1 and above"}
            lo, hi = s["auc_ci95"][rule]
            assert lo <= a <= hi, rule
    assert set(s["auc_peaks"]) == set(s["auc"])  # version 2's ROC, from the same runs
    # campaign.json is strict JSON: null, not NaN, for a value a campaign does not have (an
    # AUC of an error level without force-task runs, a delay without detections)
    from evaluation.common import strict_json

    nan, inf = float("nan"), float("inf")
    assert strict_json({"auc": {"2.0": nan, "5.0": 0.5}, "d": [inf, (1.0, -inf)], "n": 3}) == \
        {"auc": {"2.0": None, "5.0": 0.5}, "d": [None, [1.0, None]], "n": 3}
    json.loads((tmp_path / "campaign.json").read_text(),
               parse_constant=lambda c: pytest.fail(f"{c} in campaign.json"))
    assert "nan" not in (tmp_path / "campaign.md").read_text()

    # run 0 re-done by hand with detector.calibrate + detector.replay gives the same peaks
    stored = json.loads((tmp_path / "runs" / "run_00000.json").read_text())
    sc, sim_seed, _ = draw(0, 3, 2.5)
    rec = sim.run_scenario(sc, seed=sim_seed)
    cal = sim.run_scenario(without_collisions(sc), seed=sim_seed + 1000)
    model = model_for(sc.robot.name)
    cfg = calibrated_config(model, cal)
    rep = replay(model, rec.t, rec.q, rec.dq, rec.tau_m, cfg)
    iv = [(float(a), float(b)) for a, b in rec.collision_intervals()]
    pos, neg = metrics.onset_scales(rec.t, rep.ratio_of("score"), ROC_SCALES, iv)
    np.testing.assert_allclose(stored["rules"]["score"]["pos"], pos, rtol=1e-4)
    np.testing.assert_allclose(stored["rules"]["score"]["neg"], neg, rtol=1e-4)
    pos, neg = metrics.peaks(rec.t, rep.ratio_of("score"), iv)  # version 2's, kept beside
    np.testing.assert_allclose(stored["rules"]["score"]["peak_pos"], pos, rtol=1e-4)
    np.testing.assert_allclose(stored["rules"]["score"]["peak_neg"], neg, rtol=1e-4)
    # the run's thresholds, in whose units its peaks are
    assert stored["thresholds"]["full"] == pytest.approx(
        {k: getattr(cfg, k) for k in ("score_threshold", "cusum_threshold", "glr_threshold")})


def _cell_urdf(tmp_path):
    """The iiwa under other link and joint names, in a file that is no preset."""
    from conftest import iiwa_urdf_text

    path = tmp_path / "cell.urdf"
    path.write_text(iiwa_urdf_text().replace("lbr_iiwa_", "cell_"))
    return path


def test_evaluate_runs_a_campaign_on_any_urdf_robot(tmp_path) -> None:
    """--robot: the runs alternate through the robots given (a preset, or URDF:EE_FRAME), the
    detector's model is the robot simulated, and the per-robot AUCs follow the robots."""
    import importlib

    from evaluation.campaign import draw, evaluate, markdown_summary, robot_arg

    urdf = _cell_urdf(tmp_path)
    robots = (f"{urdf}:cell_link_7", "iiwa")
    s = evaluate(tmp_path / "e", runs=2, seed=5, jobs=1, duration_s=1.5, progress=False,
                 figures=False, robots=robots)
    runs = [json.loads(p.read_text()) for p in sorted((tmp_path / "e" / "runs").glob("*.json"))]
    assert [r["robot"] for r in runs] == ["cell", "iiwa"]
    assert runs[0]["scenario"]["robot"]["urdf"] == str(urdf.resolve())
    assert {c["link"] for c in runs[0]["collisions"]} <= {f"cell_link_{i}" for i in range(8)}
    assert s["robots"] == {"cell": 1, "iiwa": 1}
    assert set(s["auc_by_robot"]["score"]) == {"cell", "iiwa"}
    md = markdown_summary(s)
    head = md.splitlines()[0]
    assert "AUC cell" in head and "AUC iiwa" in head and "panda" not in head
    # what the figures rest on, and that two runs are no statistics
    assert f"From 2 runs: {s['collisions']} collisions" in md
    assert "Too few runs for statistics" in md
    assert "Too few runs" not in markdown_summary({**s, "runs": 240})
    # a run's draw depends on its robot, seed and index only: run 1 is the iiwa's either way
    assert draw(1, 5, 1.5, robots)[0] == draw(1, 5, 1.5, ("panda", "iiwa"))[0]
    # resuming with other robots would mix two campaigns
    with pytest.raises(ConfigError, match="cannot resume"):
        evaluate(tmp_path / "e", runs=3, seed=5, jobs=1, duration_s=1.5, progress=False,
                 figures=False, robots=("iiwa",), resume=True)
    # and so would resuming after the URDF was edited (the same path, another robot)
    original = urdf.read_text()
    urdf.write_text(re.sub(r'effort="[^"]*"', 'effort="1"', original, count=1))
    with pytest.raises(ConfigError, match=rf"the URDF of --robot {urdf}:cell_link_7 changed"):
        evaluate(tmp_path / "e", runs=3, seed=5, jobs=1, duration_s=1.5, progress=False,
                 figures=False, robots=robots, resume=True)
    urdf.write_text(original)
    arm6 = tmp_path / "arm6.urdf"  # the cell with its last joint made fixed: 6 joints
    text = urdf.read_text()
    i = text.index('name="cell_joint_7"')
    arm6.write_text(text[:i] + text[i:].replace('type="revolute"', 'type="fixed"', 1))
    bare = tmp_path / "bare.urdf"  # no effort limits: nothing to scale its forces to
    bare.write_text(re.sub(r'effort="[^"]*"', 'effort="0"', text))
    for bad, msg in ((str(urdf), "URDF:EE_FRAME"), ("ur5", "URDF:EE_FRAME"),
                     (f"{arm6}:cell_link_7", r"has 6 joints.*needs a redundant arm.*"
                      r"task_dims"),
                     (f"{bare}:cell_link_7", r"gives no effort limit for \['cell_joint_1',"),
                     (f"{urdf}:no_such_frame", "no_such_frame"),
                     (f"{tmp_path}/missing.urdf:tool0", "missing.urdf")):
        with pytest.raises((ConfigError, ModelError), match=msg):
            robot_arg(bad)
    cli = importlib.import_module("server.cli")
    assert cli.main(["evaluate", "--runs", "1", "--robot", "ur5", "--out",
                     str(tmp_path / "e2")]) == 2
    assert cli.main(["evaluate", "--sweep", "--robot", "panda", "--out",
                     str(tmp_path / "e3")]) == 2
    assert not (tmp_path / "e2" / "runs").exists()


def test_campaign_robots_never_share_a_name(tmp_path) -> None:
    """Two URDFs with one file stem, or one URDF with two end-effector frames, are two robots
    in a campaign's runs and tables, not one pooled robot; unique stems stay as they are."""
    from evaluation.campaign import draw, robot_labels

    a, b = tmp_path / "a", tmp_path / "b"
    for d in (a, b):
        d.mkdir()
        (d / "cell.urdf").write_text(_cell_urdf(tmp_path).read_text())
    robots = (f"{a}/cell.urdf:cell_link_7", f"{b}/cell.urdf:cell_link_7",
              f"{a}/cell.urdf:cell_link_6", "iiwa")
    labels = robot_labels(robots)
    assert len(set(labels.values())) == 4
    assert labels == {robots[0]: robots[0], robots[1]: robots[1],
                      robots[2]: "cell:cell_link_6", "iiwa": "iiwa"}
    assert [draw(i, 1, 1.0, robots)[2]["robot"] for i in range(4)] == list(labels.values())
    assert robot_labels((f"{a}/cell.urdf:cell_link_7", "panda")) == {
        f"{a}/cell.urdf:cell_link_7": "cell", "panda": "panda"}


def test_reproduce_a_scenario_of_a_urdf_robot(tmp_path, reproduced) -> None:
    """A scenario file whose [robot] is a URDF (no preset): the detector models that robot.
    The iiwa under other names is the same physics: the preset's results, name for name."""
    import tomllib

    import yaml

    from evaluation.reproduce import reproduce
    from sim.scenario import scenario_dir

    _cell_urdf(tmp_path)
    data = tomllib.loads((scenario_dir() / "paper.toml").read_text())
    data["robot"] = {"urdf": "cell.urdf", "ee_frame": "cell_link_7"}
    text = yaml.safe_dump(data).replace("lbr_iiwa_", "cell_")  # its collisions' links
    assert "cell_link_" in text
    path = tmp_path / "cell.yaml"
    path.write_text(text)
    s = reproduce(tmp_path / "r", levels=(0.0,), jobs=1, duration_s=DURATION_S, progress=False,
                  scenario=str(path), figures=False)
    _, preset = reproduced
    for cal in ("task", "free"):
        got = s["levels"][0]["calibrations"][cal]["rules"]
        want = preset["levels"][0]["calibrations"][cal]["rules"]
        assert set(got) == set(want)
        for rule in want:
            assert got[rule]["detected"] == want[rule]["detected"], (cal, rule)
            assert got[rule]["false_alarms"] == want[rule]["false_alarms"], (cal, rule)
            g, w = got[rule]["delay_ms"], want[rule]["delay_ms"]
            assert [d is None for d in g] == [d is None for d in w], (cal, rule)
            assert [d for d in g if d is not None] == pytest.approx(
                [d for d in w if d is not None], abs=1.0), (cal, rule)

    # a 6-joint arm (the cell's last joint locked): refused before any simulation, saying
    # what watches such an arm (the error named a task_dims that reproduce does not take)
    data["robot"]["locked_joints"] = ["cell_joint_7"]
    data["trajectory"]["waypoints"] = [w[:6] for w in data["trajectory"]["waypoints"]]
    path.write_text(yaml.safe_dump(data).replace("lbr_iiwa_", "cell_"))
    with pytest.raises(ConfigError, match=r"reproduce: cell has 6 joints.*--detector-config"):
        reproduce(tmp_path / "r6", levels=(0.0,), jobs=1, progress=False, scenario=str(path))
    assert not (tmp_path / "r6").exists()

def _bumpy(rng, T=4000, dt=1e-3):
    """A stamp axis, two collision intervals and a positive trace with a bump in each."""
    t = np.arange(T) * dt
    iv = [(1.0, 1.2), (2.5, 2.7)]
    u = np.abs(rng.normal(0.0, 0.3, T))
    for (a, b), height in zip(iv, rng.uniform(2.0, 50.0, 2), strict=True):
        u[(t >= a) & (t <= b)] += height * np.hanning(np.count_nonzero((t >= a) & (t <= b)))
    return t, iv, u


def test_critical_scales_of_a_trace_that_ignores_its_threshold_are_its_peaks() -> None:
    rng = np.random.default_rng(4)
    scales = np.geomspace(0.05, 2000.0, 48)
    for _ in range(5):
        t, iv, u = _bumpy(rng)
        pos, neg, rises = metrics.critical_scales(t, np.tile(u, (scales.size, 1)), scales, iv)
        p, n = metrics.peaks(t, u, iv)
        np.testing.assert_allclose(pos, p)
        np.testing.assert_allclose(neg, n)
        assert [r[-1][1] for r in rises] == pytest.approx(list(p), rel=1e-4)


def test_onset_scales_count_alarm_starts_as_outcome_does() -> None:
    """The ROC's values (campaign version 3): a collision counts at scale c when the alarm
    starts in its window, a segment when one starts in it, as `outcome` counts them; the
    tail of a true alarm after its window is no false alarm (it was one with `peaks`)."""
    rng = np.random.default_rng(6)
    scales = np.geomspace(0.05, 2000.0, 48)
    for _ in range(5):
        t, iv, u = _bumpy(rng)
        u = 0.3 * u  # noise ≈ 0.1: at most scales the alarm releases between events
        (a, b), tail = iv[0], (t > iv[0][1]) & (t < iv[0][1] + 0.4)
        u[tail] += u[(t >= a) & (t <= b)].max() * np.exp(-(t[tail] - b) / 0.1)  # memory
        iso = (t >= 3.4) & (t <= 3.42)
        u[iso] += 3.0  # a false alarm of its own, alone in its segment
        pos, neg = metrics.onset_scales(t, u, scales, iv)
        p, n = metrics.peaks(t, u, iv)
        np.testing.assert_allclose(pos, p)  # isolated bumps: their peaks, as before
        seg_tail, seg_iso = 1, 3  # [1, 2) s holds the tail, [3, 4) s the lone bump
        assert n[seg_tail] > 0.5 * pos[0] and neg[seg_tail] < 1.0  # the tail: not any more
        assert neg[seg_iso] == pytest.approx(n[seg_iso])  # a real one keeps its peak
        for c in scales[::4]:  # every alarm that starts at c is where `outcome` says
            o = metrics.outcome(t, u, iv, scale=c)
            assert all(v > c for v, d in zip(pos, o.detected, strict=True) if d)
            starts = {int((x - t[0]) // metrics.SEGMENT_S) for x in o.false_alarms}
            ids = np.unique(np.floor((t - t[0]) / metrics.SEGMENT_S).astype(int))
            assert all(neg[k] > c for k, s in enumerate(ids) if s in starts)
        capped_pos, capped_neg = metrics.onset_scales(t, np.tile(u, (scales.size, 1)), scales, iv)
        np.testing.assert_allclose(capped_pos, pos)  # a (G, T) stack of one trace: the same
        np.testing.assert_allclose(capped_neg, neg)


def test_critical_scales_undo_a_cap_that_moves_with_the_threshold() -> None:
    """A statistic capped at 1.5 × its threshold (the CUSUM): run at scale 1 every peak above
    the cap ties at 1.5; on the grid, each window gets back its uncapped peak."""
    from detector.decision import CUSUM_CAP

    rng = np.random.default_rng(5)
    scales = np.geomspace(0.05, 2000.0, 48)
    assert np.all(scales[1:] / scales[:-1] <= CUSUM_CAP)  # the grid is finer than the cap
    for _ in range(5):
        t, iv, u = _bumpy(rng)
        capped = np.minimum(u[None, :], CUSUM_CAP * scales[:, None])
        pos, _, rises = metrics.critical_scales(t, capped, scales, iv)
        p, _ = metrics.peaks(t, u, iv)
        at_one, _ = metrics.peaks(t, np.minimum(u, CUSUM_CAP), iv)
        assert np.all(at_one == CUSUM_CAP)  # the ties the ROC would see
        np.testing.assert_allclose(pos, p)
        for r, (a, b) in zip(rises, metrics.windows(iv), strict=True):
            # the delay at a threshold c: the first crossing of c by the uncapped trace
            c = 0.5 * r[-1][1]
            d = next(d for d, v in r if v > c)
            m = (t >= a) & (t <= b)
            rd, tw = metrics.debounced(u)[m], t[m] - a

            def crossing(x, rd=rd, tw=tw):
                return tw[np.flatnonzero(rd > x)[0]] * 1e3

            lo, hi = scales[scales <= c][-1], scales[scales > c][0]  # the grid around c
            assert crossing(lo) - 1e-6 <= d <= crossing(hi) + 1e-6
            assert crossing(lo) <= crossing(c) <= crossing(hi)


def test_scaled_ratios_are_the_detector_run_with_scaled_thresholds(paper_run) -> None:
    from evaluation.common import capped, scaled_ratios

    model = model_for("iiwa")
    arrays = (paper_run.t, paper_run.q, paper_run.dq, paper_run.tau_m)
    cfg = DetectorConfig(rule="combined", score_threshold=3.0, cusum_threshold=20.0,
                         glr_threshold=8.0)
    assert capped("combined", cfg) and capped("cusum", cfg) and not capped("score", cfg)
    at = scaled_ratios(model, paper_run, cfg, "combined", np.array([1.0, 4.0]))
    np.testing.assert_allclose(at[0], replay(model, *arrays, cfg).ratio_of("combined"))
    big = DetectorConfig(rule="combined", score_threshold=12.0, cusum_threshold=80.0,
                         glr_threshold=32.0)
    np.testing.assert_allclose(at[1], 4.0 * replay(model, *arrays, big).ratio_of("combined"))


def test_auc_interval_resamples_whole_runs(rng) -> None:
    # every run separates perfectly: every resample does too
    assert metrics.auc_interval([[2.0, 3.0]] * 5, [[1.0]] * 5) == (1.0, 1.0)
    # runs of overlapping scores: the interval holds the pooled AUC and narrows with runs
    def runs(g):
        return ([rng.normal(1.0, 1.0, 2) for _ in range(g)],
                [rng.normal(0.0, 1.0, 4) for _ in range(g)])
    widths = []
    for g in (20, 320):
        pos, neg = runs(g)
        point = metrics.auc(np.concatenate(pos), np.concatenate(neg))
        lo, hi = metrics.auc_interval(pos, neg, draws=400)
        assert lo <= point <= hi
        widths.append(hi - lo)
    assert widths[1] < widths[0] / 2
    # the same seed gives the same interval; no runs give NaN
    pos, neg = runs(30)
    assert metrics.auc_interval(pos, neg, seed=3) == metrics.auc_interval(pos, neg, seed=3)
    assert all(np.isnan(metrics.auc_interval([], [])))


def test_a_campaign_robot_may_lock_joints(tmp_path) -> None:
    """`URDF:FRAME:J1,J2` holds those joints at 0 in the runs (a gripper's): the scenario's
    robot locks them, its trajectory moves the other seven, and a run goes through; locking
    an arm joint of a 7-joint arm leaves six, which a campaign refuses."""
    from evaluation.campaign import draw, robot_arg, robot_labels, run_one

    urdf = _cell_urdf(tmp_path)
    grip = tmp_path / "cell_grip.urdf"  # the cell with a gripper's joint after its last link
    grip.write_text(urdf.read_text().replace("</robot>", """
  <joint name="grip" type="revolute"><parent link="cell_link_7"/><child link="grip_link"/>
    <origin xyz="0 0 0.05"/><axis xyz="0 0 1"/>
    <limit lower="-1" upper="1" effort="10" velocity="1"/></joint>
  <link name="grip_link"><inertial><mass value="0.1"/><origin xyz="0 0 0"/>
    <inertia ixx="1e-4" ixy="0" ixz="0" iyy="1e-4" iyz="0" izz="1e-4"/></inertial></link>
</robot>"""))
    text = f"{grip}:cell_link_7:grip"
    assert robot_arg(text) == (str(grip), "cell_link_7", ("grip",))
    assert robot_labels((text, "iiwa"))[text] == "cell_grip"
    sc, _seed, _info = draw(0, 3, 1.0, (text,))
    assert sc.robot.locked_joints == ("grip",) and sc.robot.urdf == str(grip.resolve())
    assert {len(w) for w in sc.trajectory.waypoints} == {7}
    run = run_one(0, 3, 1.0, (text,))
    assert run["robot"] == "cell_grip" and run["scenario"]["robot"]["locked_joints"] == ["grip"]
    assert len(run["noise_std"]["full"]) == 7  # the detector's model: the seven arm joints
    with pytest.raises(ConfigError, match="has 6 joints"):
        robot_arg(f"{urdf}:cell_link_6:cell_joint_7")
    for bad in (f"{urdf}:cell_link_7:,", f"{urdf}:cell_link_7:"):
        with pytest.raises(ConfigError, match="URDF:EE_FRAME:JOINT,JOINT"):
            robot_arg(bad)
    # the path may hold a ':' (a drive letter), the frame a '/' (a prefixed link)
    assert robot_arg("C:\\robots\\arm.urdf:tool0", check=False) == (
        "C:\\robots\\arm.urdf", "tool0", ())
    assert robot_arg("a/arm.URDF:ns/tool0:grip, grip_2", check=False) == (
        "a/arm.URDF", "ns/tool0", ("grip", "grip_2"))
    assert robot_arg("a/arm.model:tool0", check=False) == ("a/arm.model", "tool0", ())
