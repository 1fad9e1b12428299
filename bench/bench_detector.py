"""µs per `Detector.step` (iiwa and Panda; the default `score` rule and the sequential
`combined` rule, score OR CUSUM) next to the straightforward implementation.

Both run on the same seeded random-walk trajectory in one process, interleaved in blocks
so that machine noise hits both alike; their τ_ext and N are asserted identical.
Run: python -m bench.bench_detector [--quick]
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from bench.baseline import NaiveDetector
from bench.common import percentiles, time_each
from detector import Detector, DetectorConfig, RobotModel


def _trajectory(model: RobotModel, n: int, seed: int = 0) -> tuple[np.ndarray, ...]:
    """A smooth joint trajectory with the torques that drive it (inverse dynamics) plus
    0.05 Nm of sensor noise: the detector's everyday, collision-free path."""
    rng = np.random.default_rng(seed)
    q0 = model.random_configuration(rng, margin=0.3)
    t = np.arange(n) * 1e-3
    w = rng.uniform(0.3, 1.0, model.n)
    q = q0 + 0.2 * np.sin(np.outer(t, w))
    dq = 0.2 * w * np.cos(np.outer(t, w))
    ddq = -0.2 * w**2 * np.sin(np.outer(t, w))
    tau = np.array([model.inverse_dynamics(*x) for x in zip(q, dq, ddq, strict=True)])
    return t, q, dq, tau + rng.normal(0, 0.05, tau.shape)


def bench_robot(name: str, n: int, blocks: int = 5, rule: str = "score") -> dict[str, object]:
    """Time both implementations on robot `name` over n samples in `blocks` alternations."""
    model = RobotModel.preset(name)
    cfg = DetectorConfig(rule=rule)
    t, q, dq, tau = _trajectory(model, n)
    gain = float(np.max(cfg.gain))
    fast, naive = Detector(model, cfg), NaiveDetector(model, gain, cfg.dt)
    # identical outputs on the whole trajectory (fresh instances, same samples)
    for k in range(n):
        a = fast.step(t[k], q[k], dq[k], tau[k])
        r, N = naive.step(q[k], dq[k], tau[k])
        np.testing.assert_allclose(a.tau_ext, r, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(a.N, N, rtol=1e-7, atol=1e-8)
    # samples as they arrive from a robot: a stamp and three vectors each (no 2-D indexing
    # inside the timed call)
    samples = list(zip(t.tolist(), list(q), list(dq), list(tau), strict=True))
    times: dict[str, list[np.ndarray]] = {"detector": [], "baseline": []}
    per = n // blocks
    for b in range(blocks):
        fast.reset()
        naive = NaiveDetector(model, gain, cfg.dt)
        k0 = b * per

        def step_fast(i: int, k0: int = k0) -> None:
            fast.step(*samples[k0 + i])

        def step_naive(i: int, k0: int = k0, naive: NaiveDetector = naive) -> None:
            naive.step(*samples[k0 + i][1:])

        times["detector"].append(time_each(step_fast, per, 200))
        times["baseline"].append(time_each(step_naive, per, 200))
    det = percentiles(np.concatenate(times["detector"]))
    base = percentiles(np.concatenate(times["baseline"]))
    return {"name": name if rule == "score" else f"{name}-{rule}", "robot": name, "rule": rule,
            "samples": n, "detector_us": det, "baseline_us": base,
            "speedup_p50": base["p50"] / det["p50"], "outputs_identical": True}


def run(quick: bool = False) -> dict[str, list[dict[str, object]]]:
    n = 2000 if quick else 20000
    return {"detector_step": [bench_robot(r, n, rule=rule) for r in ("iiwa", "panda")
                              for rule in ("score", "combined")]}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--quick", action="store_true")
    res = run(p.parse_args().quick)
    for r in res["detector_step"]:
        d, b = r["detector_us"], r["baseline_us"]
        assert isinstance(d, dict) and isinstance(b, dict)
        print(f"{r['robot']:6s} {r['rule']:9s} Detector.step p50 {d['p50']:6.1f} µs "
              f"p99 {d['p99']:6.1f} µs | "
              f"baseline p50 {b['p50']:6.1f} µs p99 {b['p99']:6.1f} µs | "
              f"speed-up {r['speedup_p50']:.1f}x")
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
