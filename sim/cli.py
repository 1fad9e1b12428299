"""`nullguard sim run` and `nullguard sim list` (registered by server.cli).

The `serve` subcommand (the live loop over Zenoh) belongs to `sim/serve.py`, written by the
pipeline owner: if that module exists and defines `add_serve(sim_sub)`, it is called here with
the `sim` group's subparsers and adds `sim serve` itself. PyBullet is imported only when a
command runs.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path


def _run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from detector.decision import check_model

    from .engine import scenario_robot
    from .runner import prepared, run_scenario

    locked = None if args.locked_joints is None else tuple(args.locked_joints)
    sc = prepared(args.scenario, args.robot, args.error, args.ee_frame, locked)
    # what a detector will say of this robot (idle joints, the end-effector frame, massless
    # links), said before the run rather than when its recording is analyzed
    check_model(scenario_robot(sc)[1])
    _check_out(args.out)  # before the run, not after it
    bar = tqdm(total=sc.n_steps, unit="step", desc=sc.name, mininterval=0.3,
               disable=args.quiet)

    def progress(k: int, _total: int) -> None:
        bar.update(k - bar.n)

    try:
        rec = run_scenario(sc, seed=args.seed, progress=progress)
    finally:
        bar.close()
    path = rec.save(args.out)
    import numpy as np

    # revolute joints' error in degrees, prismatic joints' in millimetres
    err = rec.tracking_error().max(axis=0)
    slide = np.asarray(rec.metadata.get("prismatic", [False] * len(err)), dtype=bool)
    shown = np.where(slide, err * 1e3, np.degrees(err))
    unit = np.where(slide, "mm", "deg")
    text = f"max tracking error {shown[~slide].max(initial=0.0):.3f} deg" + (
        f", {shown[slide].max():.3f} mm (prismatic)" if slide.any() else "")
    print(f"wrote {path}: {rec.n_samples} samples, robot {rec.metadata['robot']}, "
          f"{len(rec.collisions)} collisions, {text}")
    over = shown / np.where(slide, TRACKING_WARN_MM, TRACKING_WARN_DEG)
    if over.max(initial=0.0) > 1.0:
        j = int(over.argmax())
        names = rec.joint_names
        joint = names[j] if j < len(names) else j + 1
        print(f"warning: the arm did not follow the scenario's trajectory (joint {joint} off "
              f"by {shown[j]:.1f} {unit[j]}): the recording is not the motion the scenario asks for. "
              "Do the robot's torque limits (sensors.torque_range) and the controller fit it? "
              "Lock the joints that are not the arm's, e.g. a gripper's (--locked-joints, "
              "or [robot] locked_joints in the scenario).", file=sys.stderr)
    return 0


def _check_out(text: str) -> Path:
    """The file `--out` names (`.npz` added), its folder made and writable, or ConfigError."""
    from detector.errors import ConfigError, InputError

    from .recording import Recording

    if not text.strip():
        raise ConfigError("--out is empty: give a file such as run.npz")
    if Path(text).is_dir():
        raise ConfigError(f"--out {text}: is a folder; give a file in it, e.g. "
                          f"{Path(text) / 'run.npz'}")
    try:
        out = Recording.npz_path(text)
        out.parent.mkdir(parents=True, exist_ok=True)
    except InputError as exc:
        raise ConfigError(f"--out: {exc}") from None
    except OSError as exc:
        raise ConfigError(f"--out {text}: cannot make its folder ({exc.strerror})") from None
    existed = out.exists()
    try:  # opened for appending: an existing file stays as it is until the run is saved
        with out.open("ab"):
            pass
    except OSError as exc:
        raise ConfigError(f"--out {text}: cannot write {out} ({exc.strerror})") from None
    if not existed:
        out.unlink()
    return out


#: `sim run` warns above this tracking error [deg]: collisions push the arm off its path
#: by a degree or two, an unstable or saturated controller by tens
TRACKING_WARN_DEG = 10.0
#: the same for a prismatic joint [mm] (a rail, a lift)
TRACKING_WARN_MM = 20.0


def _list(args: argparse.Namespace) -> int:
    from .scenario import list_scenarios, load_scenario, scenario_dir

    for name in list_scenarios():
        sc = load_scenario(name)
        print(f"{name:14s} {sc.duration_s:6.1f} s  {sc.robot.name:6s} "
              f"{len(sc.collisions)} collisions  {sc.description}")
    print(f"(the files are in {scenario_dir()}: copy one to write your own, docs/scenarios.md "
          "has every field)")
    return 0


def register(subparsers: argparse._SubParsersAction) -> argparse._SubParsersAction:
    """Add the `sim` group (run, list, and serve if sim.serve provides it); return its
    subparsers so that other packages can add more."""
    p = subparsers.add_parser("sim", help="headless PyBullet simulator")
    sim_sub = p.add_subparsers(dest="sim_command", metavar="SIM_COMMAND")
    p.set_defaults(func=lambda _a: p.print_help() or 0)

    from detector.settings import split_list, whole_number

    r = sim_sub.add_parser("run", help="run a scenario offline and save a .npz recording")
    r.add_argument("--scenario", default="paper",
                   help="shipped name, a .toml/.yaml path, or random:SEED (sim.generator)")
    r.add_argument("--out", required=True, help="output .npz path")
    r.add_argument("--seed", type=whole_number(0), default=0,
                   help="seed of the sensor noise (>= 0)")
    r.add_argument("--robot", default=None, help="override the robot (preset or URDF path)")
    r.add_argument("--ee-frame", default=None,
                   help="end-effector frame of a --robot URDF (a preset's is known)")
    r.add_argument("--locked-joints", action="extend", type=split_list, default=None,
                   metavar="JOINTS",
                   help="URDF joints to hold at 0, e.g. a gripper's (repeat or separate by "
                        "commas; replaces the scenario's [robot] locked_joints, and a "
                        "preset's own: the panda's fingers)")
    r.add_argument("--error", type=float, default=None,
                   help="override sensors.error_percent (the paper's X %% of range)")
    r.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    r.set_defaults(func=_run)

    ls = sim_sub.add_parser("list", help="list the shipped scenarios")
    ls.set_defaults(func=_list)

    # Hook for the pipeline owner: `sim serve` lives in sim/serve.py (Zenoh), which defines
    # add_serve(sim_sub). Only a missing module is tolerated; errors inside it propagate.
    try:
        serve = importlib.import_module(f"{__package__}.serve")
    except ModuleNotFoundError as exc:
        if exc.name != f"{__package__}.serve":
            raise
    else:
        serve.add_serve(sim_sub)
    return sim_sub
