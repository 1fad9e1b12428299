"""`nullguard analyze | record | play | ros2-bridge` (registered by server.cli)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from detector import settings as settings_mod


def add_model_arguments(p: argparse.ArgumentParser, required: bool = True) -> None:
    g = p.add_argument_group("robot model")
    g.add_argument("--robot", help="robot preset (iiwa, panda)")
    g.add_argument("--urdf", type=Path, help="a URDF file (with --ee-frame)")
    g.add_argument("--ee-frame", help="end-effector frame of the URDF")
    g.add_argument("--locked-joints", action="extend", type=settings_mod.split_list,
                   default=[], help="URDF joints to lock (repeat or separate by commas)")
    p.set_defaults(_model_required=required)


def model_from_args(args: argparse.Namespace):
    """(RobotModel, RobotSpec) from --robot / --urdf --ee-frame; None if neither is given
    and the command does not require one."""
    from detector import ConfigError, RobotModel, robot_spec

    if args.robot and args.urdf:
        raise ConfigError("give --robot or --urdf, not both")
    if not args.robot and not args.urdf:
        if args._model_required:
            raise ConfigError("give the robot: --robot iiwa | --urdf FILE --ee-frame NAME")
        return None, None
    spec = robot_spec(args.robot or str(args.urdf), args.ee_frame, tuple(args.locked_joints))
    model = RobotModel.from_urdf(spec.urdf_path(), spec.ee_frame, spec.locked_joints)
    model.name = spec.name
    return model, spec


def add_effort_sign(p: argparse.ArgumentParser) -> None:
    """The options of reading a JointState: its effort's sign and its joints' names."""
    p.add_argument("--effort-sign", type=float, choices=(1.0, -1.0), default=1.0,
                   help="+1 if effort is the torque the drive applies to the link "
                   "(nullguard's convention, ros2_control's), -1 for the opposite sign")
    p.add_argument("--joint-prefix", default="", metavar="PREFIX",
                   help="the JointState names the model's joints with this prefix (e.g. "
                   "left_: left_joint1 is the URDF's joint1; one arm of a multi-arm robot)")


def _span(text: str) -> tuple[float, float]:
    try:
        a, b = (float(x) for x in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected FROM:TO in seconds, got {text!r}") from None
    if not 0 <= a < b:
        raise argparse.ArgumentTypeError(f"need 0 ≤ FROM < TO, got {text!r}")
    return a, b


def _analyze(args: argparse.Namespace) -> int:
    from .analyze import analyze, check_out, events_table, numbers, thresholds_text, write_outputs

    model, _ = model_from_args(args)
    if model is None:  # a nullguard recording names its robot (its info, URDF by content)
        from detector import ConfigError

        from .play import recorded_model

        model = recorded_model(args.bag, args.salvage)
        if model is None:
            raise ConfigError("give the robot: --robot iiwa | --urdf FILE --ee-frame NAME (the "
                              "recording holds no nullguard info to take it from)")
        print(f"robot {model.name} from the recording's info (ee {model.ee_frame})")
    base = settings_mod.given_detector_config(args.detector_config)
    if args.out:
        check_out(Path(args.out))
    an = analyze(args.bag, model, args.topic, args.effort_sign,
                 None if args.no_calibrate else args.calibrate, base, args.timing,
                 args.max_gap, args.salvage, progress=not args.quiet, latch=args.latch,
                 joint_prefix=args.joint_prefix)
    reg = an.regular.summary()
    print(f"{an.stream.path}: {an.stream.storage}, topic {an.stream.topic}, "
          f"{len(an.stream.t_ns)} messages, {an.regular.duration:.3f} s at "
          f"{1 / an.regular.nominal_dt:.1f} Hz" + (
              f"; {an.stream.other_devices} messages of other joints skipped (another "
              "device on the topic)" if an.stream.other_devices else ""))
    print(f"timing ({reg['strategy']}): {reg['segments']} segment(s), "
          f"{reg['resampled_segments']} resampled, {len(reg['gaps'])} gap(s) (observer "
          f"re-initialized after each), {len(reg['restarts'])} restart(s), {reg['dropped']} "
          f"repeated stamps dropped, max jitter {100 * reg['max_jitter']:.1f} % of the period")
    for r in reg["restarts"]:
        print(f"restart at t = {r['at_s']:.3f} s: the stamps went back {r['back_s']:.3f} s "
              f"(to {an.t0 + r['stamp_s']:.6f}); the part after it analyzed next, in order "
              "of arrival, with a fresh detector (open alerts end with rule 'restart')")
    cal = (f"calibrated on {an.calibration[0]:g}–{an.calibration[1]:g} s"
           if an.calibration else "thresholds as configured (no calibration)")
    print(f"{cal}; rule {an.config.rule}, {thresholds_text(an.config)}, "
          f"gain {numbers(an.config.gain)} 1/s, effort sign {args.effort_sign:+g}")
    ns = an.report()["null_space"]
    dims = f"{ns['dim_min']}" if ns["dim_min"] == ns["dim_max"] else \
        f"{ns['dim_min']}–{ns['dim_max']}"
    print(f"null space of the end-effector frame {ns['ee_frame']}: {dims} dimension(s)")
    print(an.release_text())
    print(events_table(an.events()))
    if args.out:
        for p in write_outputs(an, Path(args.out), args.effort_sign):
            print(f"wrote {p}")
    return 0


def _ros2_bridge(args: argparse.Namespace) -> int:
    from detector.cli import stop_on_signals

    from .ros2live import Ros2Bridge

    model, spec = model_from_args(args)
    s = settings_mod.from_args(args)
    bridge = Ros2Bridge(s, model, args.ros2_topic, args.ros2_domain,
                        settings_mod.split_list(args.ros2_connect), args.effort_sign,
                        spec.locked_joints, joint_prefix=args.joint_prefix)
    with stop_on_signals() as stop:
        st = bridge.run(stop, args.count or None)
    print(f"ros2-bridge: {st.received} received, {st.published} published, {st.invalid} "
          f"invalid {st.errors or ''}")
    return 0


def _record(args: argparse.Namespace) -> int:
    from detector.cli import stop_on_signals

    from .record import MIN_FREE_BYTES, Recorder

    out = Path(args.out)
    bag = None if args.no_ros2_bag else out.with_name(out.stem + "_ros2")
    rec = Recorder(settings_mod.from_args(args), out, bag)
    with stop_on_signals() as stop:
        st = rec.run(stop, args.duration, progress=not args.quiet,
                     min_free_bytes=MIN_FREE_BYTES)
    if rec.ended == "disk":
        print(f"nullguard: warning: stopped: less than {MIN_FREE_BYTES / 2**20:.0f} MiB free "
              f"on the disk of {out}", file=sys.stderr)
    print(f"wrote {out} ({st.bytes / 1e6:.2f} MB): {st.messages} messages "
          f"{dict(sorted(st.by_topic.items()))}, {st.joint_states} JointState"
          + (f"; rosbag2 {bag}" if bag else ""))
    if not st.messages:
        print(f"nullguard: warning: {out} holds no messages: nothing was published under "
              f"{rec.keys.robot(rec.robot_id, '**')} while it recorded (is the robot running, "
              "with this --prefix, --robot-id and Zenoh endpoint?)", file=sys.stderr)
    elif not st.by_topic.get("state"):
        print(f"nullguard: warning: {out} holds no `state` of the robot, only "
              f"{sorted(st.by_topic)}: `analyze` and `play` need its state (is the robot's "
              "publisher on this Zenoh bus, or does only its detector reach it?)",
              file=sys.stderr)
    return 0


def _play(args: argparse.Namespace) -> int:
    from detector.cli import stop_on_signals

    from .bag import storage_of
    from .play import Player, load_track, recorded_model

    model, spec = model_from_args(args)
    if model is None and storage_of(Path(args.file)) == "npz":
        model = recorded_model(Path(args.file))  # a sim run names its robot, as analyze reads
    locked = spec.locked_joints if spec is not None else ()
    track = load_track(args.file, model, args.topic, args.effort_sign, args.salvage, locked,
                       args.joint_prefix)
    player = Player(settings_mod.from_args(args), track, model, args.rate, args.loop,
                    locked_joints=locked)
    parts = len(track.parts())
    restarts = (f"; the stamps go back {parts - 1} time(s) (a restart): {parts} parts played "
                "in recorded order, each with fresh stamps after the last one sent and its seq "
                "starting over, which the detector takes as a restart") if parts > 1 else ""
    print(f"playing {args.file}: {len(track.stamp)} samples, {track.duration:.3f} s, rate "
          f"{args.rate:g}" + (", looping" if args.loop else "") + restarts, flush=True)
    with stop_on_signals() as stop:
        n = player.run(stop, args.wait_detector)
    print(f"published {n} state samples in {player.passes} pass(es)")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    import os

    robot = settings_mod.RobotSettings
    p = settings_mod.add_command(
        subparsers, "record", _record, "record one robot's Zenoh traffic to MCAP (+ a rosbag2 "
        "bag)", settings=robot, description="Subscribe to <prefix>/robot/<id>/** and write every message to an MCAP "
        "file (JSON with nullguard's JSON Schemas; state also as sensor_msgs/msg/JointState "
        "CDR), plus the JointState stream as a rosbag2 directory <out stem>_ros2/.")
    p.add_argument("--out", required=True, type=Path, help="the .mcap file to write")
    p.add_argument("--duration", type=float, help="stop after this many seconds")
    p.add_argument("--no-ros2-bag", action="store_true", help="do not write <stem>_ros2/")
    p.add_argument("--quiet", action="store_true", help="no progress line")

    p = settings_mod.add_command(
        subparsers, "play", _play, "replay a recording as a live robot (state + info, fresh "
        "stamps)", settings=robot, description="Publish a nullguard MCAP or a ROS 2 bag / MCAP with JointState as "
        "<prefix>/robot/<id>/state (stamps shifted to now, spacing kept) and answer info.")
    p.add_argument("file", type=Path, help="nullguard .mcap, rosbag2 directory, .mcap or a "
                   "sim run .npz (with --robot)")
    p.add_argument("--rate", type=float, default=1.0, help="playback speed factor")
    p.add_argument("--loop", action="store_true", help="start over at the end")
    p.add_argument("--wait-detector", type=float, default=10.0, metavar="S",
                   help="wait up to S seconds for a detector on the bus before the first "
                   "sample (default 10; 0: start at once)")
    p.add_argument("--topic", help="JointState topic of a ROS 2 recording")
    add_effort_sign(p)
    p.add_argument("--salvage", action="store_true", help="play the readable part of a "
                   "truncated MCAP")
    add_model_arguments(p, required=False)

    p = settings_mod.add_command(
        subparsers, "ros2-bridge", _ros2_bridge, "live ROS 2 JointState (rmw_zenoh) → "
        "nullguard state", settings=robot, description="Subscribe to a ROS 2 sensor_msgs/msg/JointState topic as rmw_zenoh "
        "publishes it (Zenoh client of the ROS 2 router; no ROS 2 needed), decode the CDR "
        "and publish it as <prefix>/robot/<id>/state for `nullguard detect`.")
    p.add_argument("--ros2-topic", default="/joint_states", help="JointState topic "
                   "(fully qualified, e.g. /robot1/joint_states)")
    p.add_argument("--ros2-domain", type=int, default=int(os.environ.get("ROS_DOMAIN_ID", 0)),
                   help="ROS domain id [default: $ROS_DOMAIN_ID or 0]")
    p.add_argument("--ros2-connect", default="tcp/127.0.0.1:7447",
                   help="the ROS 2 Zenoh router's endpoint(s), comma-separated")
    add_effort_sign(p)
    p.add_argument("--count", type=int, default=0, help="exit after this many samples")
    add_model_arguments(p)

    p = settings_mod.add_command(
        subparsers, "analyze", _analyze, "offline detection over a rosbag2 directory, an MCAP "
        "file or a sim run .npz", description="Run the detector over the "
        "sensor_msgs/msg/JointState messages of a recording (rosbag2 with sqlite3 or mcap "
        "storage, or an MCAP file; effort = measured joint torque), or over the sensor readings "
        "of a `nullguard sim run` recording (.npz, timed by its simulated time), and report "
        "every contact / collision event in the recording's time.")
    p.add_argument("bag", type=Path, help="rosbag2 directory, .db3 or .mcap file, or a "
                   "nullguard sim run .npz")
    add_model_arguments(p, required=False)  # a nullguard MCAP's info names it
    p.add_argument("--topic", help="JointState topic (default: /joint_states, or the only "
                   "JointState topic)")
    p.add_argument("--out", type=Path, help="folder for events.csv, analysis.json, "
                   "analysis.png")
    add_effort_sign(p)
    cal = p.add_mutually_exclusive_group()  # a span and no span: one of them was ignored
    cal.add_argument("--calibrate", type=_span, default=(0.0, 3.0), metavar="FROM:TO",
                     help="collision-free span [s after the first stamp] to calibrate the "
                     "noise and the thresholds on (default 0:3, the first three seconds)")
    cal.add_argument("--no-calibrate", action="store_true",
                     help="keep the thresholds of --detector-config (or the defaults)")
    p.add_argument("--detector-config", help="DetectorConfig fields as JSON or a JSON file "
                   "(env NULLGUARD_DETECTOR_CONFIG, or one field per variable: "
                   "NULLGUARD_DETECTOR_CONFIG__<FIELD>)")
    p.add_argument("--latch", action="store_true", help="hold a collision to the end of its "
                   "part, as the live detector holds it until an operator clears it (default: "
                   "release it after the config's auto_reset_s, else 0.3 s, so that every "
                   "episode is reported)")
    p.add_argument("--timing", choices=("auto", "resample", "raw"), default="auto",
                   help="jittery segments: auto = resample those whose jitter exceeds 5 %% "
                   "of the period onto a uniform grid, resample = always, raw = never "
                   "(gaps always split the run and re-initialize the observer)")
    p.add_argument("--max-gap", type=float, help="a stamp step above this [s] is a gap "
                   "(default: the larger of 50 ms and 5 periods)")
    p.add_argument("--salvage", action="store_true",
                   help="analyze the readable part of a truncated MCAP")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
