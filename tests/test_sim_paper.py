"""The paper's scenario end to end: tracking, observer vs truth, detections (detector.replay).

One 12 s run of the paper scenario (≈ 2–3 s wall) is shared by the module.
"""

from __future__ import annotations

import numpy as np
import pytest

from detector import DetectorConfig, RobotModel, replay
from sim.recording import Recording
from sim.runner import run_scenario

pytestmark = pytest.mark.parallel  # offline: scripts/test.sh runs it on every core

SETTLE_S = 0.05  # the observer's lag (≈ a few 1/K) after each collision edge, excluded


@pytest.fixture(scope="module")
def paper() -> Recording:
    return run_scenario("paper", seed=0)


@pytest.fixture(scope="module")
def replayed(paper):
    model = RobotModel.preset("iiwa")
    return model, replay(model, paper.t, paper.q, paper.dq, paper.tau_m,
                         DetectorConfig(auto_reset_s=0.1))


def _quiet(rec: Recording) -> np.ndarray:
    """Samples with no collision active and none that ended or starts within SETTLE_S."""
    quiet = np.ones(rec.n_samples, bool)
    for start, end in rec.collision_intervals():
        quiet &= ~((rec.t >= start - SETTLE_S) & (rec.t < end + SETTLE_S))
    return quiet


def test_paper_tracking_within_two_degrees(paper):
    err_deg = np.degrees(paper.tracking_error()).max(axis=0)
    assert err_deg.max() < 2.0, err_deg  # measured ≈ 0.15° (joint 7)
    assert np.abs(paper.tau_cmd).max() < 300.0  # never saturated (URDF effort 300 Nm)
    assert (paper.active >= 0).sum() == 600 and set(np.unique(paper.active)) == {-1, 0, 1, 2}


def test_observer_reproduces_true_tau_ext_at_zero_error(paper, replayed):
    _model, rp = replayed
    quiet = _quiet(paper)
    err = np.abs(rp.tau_ext - paper.tau_ext)[quiet]
    tol = 0.02 * np.abs(paper.tau_ext).max()  # 2 % of the largest true τ_ext
    assert np.percentile(err, 99) < tol, (np.percentile(err, 99), tol)
    assert err.max() < 0.5  # [Nm]; measured ≈ 0.11 Nm (the lag on the sinusoidal wrench)
    # inside each collision, once the observer has settled, r follows τ_ext as well
    for start, end in paper.collision_intervals():
        inside = (paper.t >= start + SETTLE_S) & (paper.t < end)
        assert np.abs(rp.tau_ext - paper.tau_ext)[inside].max() < 0.5


def test_paper_zero_error_detects_three_of_three_without_false_alarm(paper, replayed):
    _model, rp = replayed
    starts = [e.stamp for e in rp.events if e.level == "collision" and e.edge == "start"]
    intervals = paper.collision_intervals()
    detected = [any(s0 <= s < s1 + SETTLE_S for s in starts) for s0, s1 in intervals]
    false = [s for s in starts if not any(s0 <= s < s1 + SETTLE_S for s0, s1 in intervals)]
    assert detected == [True, True, True], starts
    assert false == [], false
    delays = [min(s for s in starts if s0 <= s) - s0 for s0, _ in intervals]
    assert max(delays) < 0.02, delays  # measured 2 ms each


def test_null_space_index_without_collision_is_below_two_percent(paper, replayed):
    _model, rp = replayed
    quiet = _quiet(paper) & (np.linalg.norm(paper.tau_ext, axis=1) > 1.0)
    n_N = np.linalg.norm(rp.N, axis=1)[quiet]
    n_ext = np.linalg.norm(paper.tau_ext, axis=1)[quiet]
    assert np.percentile(n_N / n_ext, 99) < 0.02  # measured ≈ 1e-4
    assert np.percentile(n_N, 99) < 0.02 * np.percentile(n_ext, 99)


def test_panda_tracks_the_paper_wrench_scaled_to_its_wrist():
    rec = run_scenario(_panda_scenario(), seed=0)
    assert np.degrees(rec.tracking_error()).max() < 2.0
    model = RobotModel.preset("panda")
    rp = replay(model, rec.t, rec.q, rec.dq, rec.tau_m, DetectorConfig(auto_reset_s=0.1))
    quiet = _quiet(rec)
    np.testing.assert_array_less(np.abs(rp.tau_ext - rec.tau_ext)[quiet].max(), 0.3)
    starts = [e.stamp for e in rp.events if e.level == "collision" and e.edge == "start"]
    assert len(starts) == 1 and 1.0 <= starts[0] < 1.25


def _panda_scenario():
    from sim.scenario import parse_scenario

    return parse_scenario({
        "name": "panda_short", "duration_s": 2.0, "robot": {"name": "panda"},
        "trajectory": {"waypoints": [[0, -20, 0, -120, 0, 100, 45], [10, -10, -10, -100, 10,
                                                                     90, 30]],
                       "segment_s": 2.0},
        "wrench": {"kind": "sinusoid", "amplitude": [20, 20, 20, 2, 2, 2],
                   "period": [5, 3, 2, 5, 3, 2]},
        "collisions": [{"link": "panda_link4", "point": [0, 0, 0.05], "force": [0, 0, 40],
                        "start": 1.0, "duration": 0.2}],
    })


def test_unmodelled_friction_shows_up_as_external_torque():
    """Mismatch friction is felt by the arm, not by the torque sensor: the observer sees
    τ_ext − τ_f (the detector's model has no friction)."""
    from sim.scenario import load_scenario

    sc = load_scenario("free_motion").with_changes(
        duration_s=2.0, mismatch={"friction_viscous": 0.2, "friction_coulomb": 0.5})
    rec = run_scenario(sc, seed=0)
    assert np.abs(rec.tau_friction).max() > 0.5
    assert np.degrees(rec.tracking_error()).max() < 2.0
    rp = replay(RobotModel.preset("iiwa"), rec.t, rec.q, rec.dq, rec.tau_m)
    settled = rec.t > 0.05
    np.testing.assert_allclose(rp.tau_ext[settled], (rec.tau_ext - rec.tau_friction)[settled],
                               atol=0.1)


def test_paper_zero_error_with_the_library_defaults(paper):
    """`DetectorConfig()` as shipped: the rule fires in each of the three collision windows
    and nowhere else; the first collision latches the hard level (until reset), and each
    collision still raises its own soft `contact` alert."""
    model = RobotModel.preset("iiwa")
    rp = replay(model, paper.t, paper.q, paper.dq, paper.tau_m)
    fired = rp.ratio > 1.0
    assert not fired[_quiet(paper)].any()
    contact_starts = [e.stamp for e in rp.events if e.level == "contact" and e.edge == "start"]
    collision_starts = [e.stamp for e in rp.events
                        if e.level == "collision" and e.edge == "start"]
    intervals = paper.collision_intervals()
    assert len(contact_starts) == 3 and len(collision_starts) == 1
    for (start, end), stamp in zip(intervals, contact_starts, strict=True):
        assert fired[(paper.t >= start) & (paper.t < end)].any()
        assert start <= stamp <= start + 0.01  # within 10 ms of contact
    assert intervals[0][0] <= collision_starts[0] <= intervals[0][0] + 0.01
