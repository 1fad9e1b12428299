"""`nullguard reproduce` and `nullguard evaluate` (registered by server.cli)."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from detector.errors import ConfigError
from detector.settings import whole_number


def _levels(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(x) for x in text.split(","))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"levels must be comma-separated numbers: {text}") \
            from exc


def _reproduce(args: argparse.Namespace) -> int:
    from .reproduce import reproduce

    t0 = time.perf_counter()
    summary = reproduce(args.out, levels=args.levels, scenario=args.scenario, seed=args.seed,
                        jobs=args.jobs, duration_s=args.duration, gain=args.gain)
    print((Path(args.out) / "results.md").read_text())
    print(f"wrote {summary['out']} in {time.perf_counter() - t0:.0f} s")
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    if args.sweep:
        from .sweep import sweep

        if args.robot:
            raise ConfigError("--robot is for the campaign; --sweep runs the paper scenario's "
                              "iiwa")
        summary = sweep(args.out, levels=args.levels, seeds=args.seeds,
                        heldout_min=args.heldout_min, jobs=args.jobs)
        print((Path(args.out) / "sweep.md").read_text())
        print(f"wrote {args.out} in {time.perf_counter() - t0:.0f} s")
        return 0
    from .campaign import ROBOTS, evaluate

    summary = evaluate(args.out, runs=args.runs, seed=args.seed, jobs=args.jobs,
                       resume=args.resume, duration_s=args.duration,
                       robots=tuple(args.robot or ROBOTS))
    print(json.dumps({k: summary[k] for k in ("runs", "collisions", "auc", "p_d_at_fa",
                                               "delay_ms_at_operating_point")}, indent=1))
    print(f"wrote {args.out} in {time.perf_counter() - t0:.0f} s "
          f"(campaign wall time {summary['wall_time_s']:.0f} s)")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    from .reproduce import LEVELS, default_jobs

    p = subparsers.add_parser(
        "reproduce", help="re-run the paper's scenario: Fig. 3-7 and the results table",
        description="Simulate the paper scenario at each error level, calibrate every rule "
        "on collision-free runs and write PNG figures, results.md and results.json.")
    p.add_argument("--out", default="reproduce_out", help="output directory")
    p.add_argument("--levels", type=_levels, default=LEVELS,
                   help="error levels in %% of the sensor range, comma-separated (0,5,10)")
    p.add_argument("--scenario", default="paper", help="scenario name or .toml path")
    p.add_argument("--seed", type=whole_number(0), default=0, help="noise seed of the test runs")
    p.add_argument("--jobs", type=whole_number(1), default=default_jobs(), help="worker processes (1 or more)")
    p.add_argument("--duration", type=float, default=None,
                   help="crop the scenario to this many seconds")
    p.add_argument("--gain", type=float, default=None,
                   help="observer gain K [1/s] (default: the detector's)")
    p.set_defaults(func=_reproduce)

    p = subparsers.add_parser(
        "evaluate", help="seeded campaign of random scenarios: ROC, AUC, delays, P_D vs SNR",
        description="Run randomized scenarios (alternating through the --robot arms) in parallel "
        "processes, one JSON "
        "per run (resumable), then aggregate into campaign.json and PNG figures.")
    p.add_argument("--out", default="evaluate_out", help="output directory")
    p.add_argument("--runs", type=whole_number(1), default=240, help="number of random scenarios")
    p.add_argument("--seed", type=whole_number(0), default=0, help="campaign seed")
    p.add_argument("--jobs", type=whole_number(1), default=default_jobs(), help="worker processes (1 or more)")
    p.add_argument("--duration", type=float, default=4.0, help="seconds per scenario")
    p.add_argument("--robot", action="append", default=None,
                   metavar="PRESET|URDF:EE_FRAME[:LOCKED]",
                   help="a robot of the campaign (repeat for several; the runs alternate "
                        "through them): a preset (iiwa, panda) or a URDF path and its "
                        "end-effector frame, e.g. arm.urdf:tool0, and the joints to hold at "
                        "0 if any, e.g. arm.urdf:tool0:finger_1,finger_2 (default: iiwa and "
                        "panda)")
    p.add_argument("--resume", action="store_true",
                   help="keep the runs already in --out and run only the missing ones")
    p.add_argument("--sweep", action="store_true",
                   help="instead of the campaign: P(detect) per paper collision against the "
                   "error level over many noise seeds, every rule, held-out false alarms/h")
    p.add_argument("--seeds", type=whole_number(1), default=20,
                   help="--sweep: noise seeds per level")
    p.add_argument("--levels", type=_levels, default=(0.0, 0.5, 1.0, 2.0, 5.0, 10.0),
                   help="--sweep: error levels in %% of the sensor range, comma-separated")
    p.add_argument("--heldout-min", type=float, default=30.0,
                   help="--sweep: minutes of held-out collision-free task motion per level")
    p.set_defaults(func=_evaluate)
