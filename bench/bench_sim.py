"""Simulated seconds per wall second on the paper scenario (KUKA iiwa, 1 kHz, 12 s).

Three loops, each after a warm-up, timed per step in one process:

- `pybullet_only`: the same robot in PyBullet with nothing but the unavoidable per-step calls
  (read the joint states, command torques, stepSimulation): the floor for any PyBullet sim;
- `sim`: `sim.engine.Simulation.step()` on the paper scenario (tracker, F_e, collisions,
  sensors, ground truth);
- `sim_detector`: the same plus `detector.Detector.step` on every sample (what `nullguard
  demo` computes per sample, without the transport).

Reported per loop: real-time factor (simulated s / wall s), per-step p50/p95/p99 [µs], and
the ratios against `pybullet_only`. Target: `sim` ≥ 5× real time.
Run: python -m bench.bench_sim [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

from bench.common import percentiles

WARMUP = 500


def _timed(step, n: int) -> tuple[np.ndarray, float, float]:
    """Per-step wall times [s], total wall [s] and total CPU time of this process [s]."""
    out = np.empty(n)
    clock = time.perf_counter
    cpu0, t_start = time.process_time(), clock()
    for i in range(n):
        t0 = clock()
        step()
        out[i] = clock() - t0
    return out, clock() - t_start, time.process_time() - cpu0


def _summary(timing: tuple[np.ndarray, float, float], sim_s: float) -> dict[str, object]:
    per_step, wall, cpu = timing
    # realtime_factor: simulated s per wall s (what a user sees, hurt by other processes on
    # shared cores); cpu_realtime_factor: per CPU second of this process (machine-load proof)
    return {"realtime_factor": sim_s / wall, "cpu_realtime_factor": sim_s / cpu,
            "p50_realtime_factor": float(sim_s / len(per_step) / np.percentile(per_step, 50)),
            "wall_s": wall, "cpu_s": cpu, "sim_s": sim_s, "step_us": percentiles(per_step)}


def bench_pybullet_only(n: int) -> dict[str, object]:
    import pybullet as pb

    from sim.robot import SimRobot, load_robot

    spec, model = load_robot("iiwa")
    robot = SimRobot(spec, model)
    q0 = np.radians([5.0, 5.0, -5.0, 5.0, -5.0, 5.0, -5.0])
    robot.reset(q0)
    tau = model.gravity(q0).tolist()
    body, client, idx = robot.body, robot.client, robot.joint_index

    def step() -> None:
        pb.getJointStates(body, idx, physicsClientId=client)
        pb.setJointMotorControlArray(body, idx, pb.TORQUE_CONTROL, forces=tau,
                                     physicsClientId=client)
        pb.stepSimulation(physicsClientId=client)

    for _ in range(WARMUP):
        step()
    timing = _timed(step, n)
    robot.close()
    return _summary(timing, n * robot.dt)


def bench_sim(n: int, with_detector: bool) -> dict[str, object]:
    from detector import Detector, DetectorConfig
    from sim.engine import Simulation
    from sim.scenario import load_scenario

    sim = Simulation(load_scenario("paper"), seed=0)
    det = Detector(sim.model, DetectorConfig(auto_reset_s=0.1)) if with_detector else None
    for _ in range(WARMUP):
        s = sim.step()
        if det is not None:
            det.step(s.t, s.q, s.dq, s.tau_m)
    sim.reset()
    if det is not None:
        det.reset()
    alerts: list = []

    def step() -> None:
        s = sim.step()
        if det is not None:
            alerts.extend(det.step(s.t, s.q, s.dq, s.tau_m).events)

    timing = _timed(step, n)
    sim.close()
    out = _summary(timing, n * sim.dt)
    if det is not None:
        out["collision_alerts"] = sum(e.level == "collision" and e.edge == "start"
                                      for e in alerts)
    return out


def run(quick: bool = False) -> dict[str, object]:
    """One full paper scenario (12 000 steps) per loop; the full run repeats the sim loops
    over 3 passes and keeps the median pass."""
    n = 12000
    passes = 1 if quick else 3
    base = bench_pybullet_only(n)
    sims = [bench_sim(n, False) for _ in range(passes)]
    dets = [bench_sim(n, True) for _ in range(passes)]

    def median(runs: list[dict]) -> dict:
        return sorted(runs, key=lambda r: r["realtime_factor"])[len(runs) // 2]

    sim, sd = median(sims), median(dets)
    rb = base["realtime_factor"]
    return {
        "scenario": "paper", "robot": "iiwa", "dt_s": 1e-3, "steps": n, "passes": passes,
        "pybullet_only": base, "sim": sim, "sim_detector": sd,
        "sim_vs_pybullet_slowdown": rb / sim["realtime_factor"],
        "sim_detector_vs_pybullet_slowdown": rb / sd["realtime_factor"],
        "target_sim_realtime_factor": 5.0,
        "meets_target": sim["realtime_factor"] >= 5.0,
        "meets_target_cpu": sim["cpu_realtime_factor"] >= 5.0,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--quick", action="store_true")
    p.add_argument("--json", action="store_true", help="print the whole result as JSON")
    res = run(p.parse_args().quick)
    for key in ("pybullet_only", "sim", "sim_detector"):
        r: dict = res[key]  # type: ignore[assignment]
        st = r["step_us"]
        print(f"{key:14s} {r['realtime_factor']:6.1f}x real time (wall), "
              f"{r['cpu_realtime_factor']:6.1f}x per CPU s | step p50 {st['p50']:6.1f} µs "
              f"p95 {st['p95']:6.1f} µs p99 {st['p99']:6.1f} µs")
    print(f"sim alone meets the 5x target: wall {res['meets_target']}, per CPU s "
          f"{res['meets_target_cpu']} (load average {os.getloadavg()[0]:.1f})")
    if p.parse_known_args()[0].json:
        print(json.dumps(res, indent=2, default=float))


if __name__ == "__main__":
    main()
