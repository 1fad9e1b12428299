"""`nullguard play`: a recording back onto Zenoh as a live robot (`state` + `info`).

Sources: a nullguard MCAP (`nullguard record`: its `state` channel and its recorded
`info`), or any ROS 2 bag / MCAP with JointState (`bridge.bag`; the model comes from
--robot / --urdf and the joints are mapped to it by name).

Fresh stamps: each pass is shifted to start now. The shift is rounded to a multiple of the
spacing of floats at the stamps' magnitude, so every stamp difference, which is what the
detector's observer integrates over, stays bit-for-bit the recorded one. `--rate R` plays
R times as fast while the stamps keep the recorded spacing (so `detect` computes exactly
what it computed live; stamps then run ahead of or behind the wall clock). `--loop`
starts over with `seq` from 0, which the detector takes as a restart (observer
re-initialized, open alerts closed).

A recorded restart (the stamps going back by more than the detector's gap limit, as after
a driver restart) splits the track into parts, played in recorded order: each part gets
fresh stamps of its own, starting now but never before the last stamp sent, and `seq`
from 0 (unless its recorded seq goes back already), so the detector meets the restart as
it met it live. Within a part, a ROS 2 recording's messages are sent in stamp order and
a repeated stamp once, as `nullguard analyze` reads them (a nullguard recording's as recorded).

With a model given (--robot / --urdf), play answers `info` for that model: the recorded
joints must be its joints (any order, its locked joints allowed), else `load_track`
refuses. Non-finite values are refused before anything is published.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from detector import DetectorConfig, RobotModel, timing, wire
from detector.errors import InputError, NullguardError, WireError
from detector.ros2 import JointMap
from detector.settings import Settings
from detector.transport import Keys, alive, open_session

from .bag import iter_mcap, read_joint_states, storage_of
from .producer import RobotPublisher

log = logging.getLogger("nullguard.play")
RESTART_BACK_S = DetectorConfig.max_gap_s  # [s] a longer step back of the stamps: a restart


@dataclass
class Track:
    """What play sends: stamps (T,) [s], seq (T,), joint names and q, dq, tau_m (T, n)."""

    stamp: np.ndarray
    seq: np.ndarray
    names: tuple[str, ...]
    q: np.ndarray
    dq: np.ndarray
    tau_m: np.ndarray
    info: wire.Info | None = None

    def parts(self) -> list[slice]:
        """The samples between recorded restarts (stamps going back > RESTART_BACK_S)."""
        return timing.parts(self.stamp, RESTART_BACK_S)

    @property
    def duration(self) -> float:
        """[s] the recorded time of all parts."""
        return float(sum(self.stamp[p.stop - 1] - self.stamp[p.start] for p in self.parts()))


def exact_shift(stamps: np.ndarray, start: float) -> float:
    """An offset ≈ start − stamps[0] such that stamps + offset is exact in float64: a
    multiple of the float spacing at twice the largest magnitude involved."""
    top = 2.0 * max(float(np.max(np.abs(stamps))), abs(start), 1.0)
    quantum = 2.0 ** (math.frexp(top)[1] - 53)
    return round((start - float(stamps[0])) / quantum) * quantum


def nullguard_track(path: Path, salvage: bool = False) -> Track | None:
    """The `state` channel of a nullguard recording, None if `path` has none."""
    stamps, seqs, rows, names, info = [], [], [], None, None
    messages = 0
    for _schema, channel, msg in iter_mcap(path, salvage):
        messages += 1
        topic = channel.metadata.get("topic") if channel.metadata else None
        if topic == "info" and info is None:
            try:
                info = wire.Info.from_json(msg.data)
            except WireError as exc:
                log.warning("recorded info is invalid (%s): ignored", exc)
        if topic != "state":
            continue
        try:
            s = wire.State.from_json(msg.data)
        except WireError:
            continue  # invalid on the wire then: the detector dropped it too
        if names is None:
            names = tuple(s.name)
        if tuple(s.name) != names:
            raise InputError(f"{path}: the state's joint names change at seq {s.seq}")
        stamps.append(s.stamp)
        seqs.append(s.seq)
        rows.append((s.position, s.velocity, s.effort))
    if not messages:
        raise InputError(f"{path}: the recording holds no messages (nothing was published "
                         "while it was recorded)")
    if names is None:
        return None
    a = np.asarray(rows, float)
    return Track(np.asarray(stamps), np.asarray(seqs, np.int64), names, a[:, 0], a[:, 1],
                 a[:, 2], info)


def recorded_model(path: Path, salvage: bool = False) -> RobotModel | None:
    """The robot model of a nullguard recording's first valid `info` (its URDF by content:
    `detector.resolve`), None if `path` is no MCAP or holds no info; ModelError if the
    recorded description does not load."""
    from detector.resolve import model_of_info

    if storage_of(path) == "npz":  # a `nullguard sim run` recording names its robot
        return _simulated_model(path)
    if storage_of(path) != "mcap" or not path.is_file():
        return None
    for _schema, channel, msg in iter_mcap(path, salvage):
        if (channel.metadata or {}).get("topic") != "info":
            continue
        try:
            info = wire.Info.from_json(msg.data)
        except WireError:
            continue
        return model_of_info(info)
    return None


def _simulated_model(path: Path) -> RobotModel | None:
    """The model of the robot a `nullguard sim run` recording simulated: its preset, or its
    URDF where the recording says it is (None if that file is not on this machine)."""
    from sim.recording import Recording

    meta = Recording.load_metadata(path)
    urdf, ee, robot = meta.get("urdf"), meta.get("ee_frame"), meta.get("robot")
    if urdf and ee and Path(urdf).is_file():
        model = RobotModel.from_urdf(urdf, ee, tuple(meta.get("locked_joints") or ()))
        model.name = str(robot or model.name)
        return model
    try:  # recorded on another machine: the preset of that name, if it is one
        return RobotModel.preset(str(robot))
    except NullguardError:
        return None


def check_joints(path: Path, track: Track, model: RobotModel,
                 locked_joints: tuple[str, ...] = ()) -> None:
    """InputError unless the recorded joint names are `model`'s (any order), plus perhaps
    its `locked_joints`: play answers `info` for `model`, and a detector given another
    robot's info would reject every sample (or, worse, accept a mismatched model)."""
    missing = [j for j in model.joint_names if j not in track.names]
    unknown = sorted(set(track.names) - set(model.joint_names) - set(locked_joints))
    if missing or unknown:
        was = f" (recorded: {track.info.robot})" if track.info is not None else ""
        raise InputError(f"{path}: the recorded joints{was} are not those of {model.name}: "
                         f"missing {missing}, unknown {unknown}; give the recorded robot or "
                         "no --robot / --urdf to play the recorded info")


def load_track(path: str | Path, model: RobotModel | None, topic: str | None = None,
               effort_sign: float = 1.0, salvage: bool = False,
               locked_joints: tuple[str, ...] = (), joint_prefix: str = "") -> Track:
    """The track to play from `path`: a nullguard recording's `state` (checked against
    `model` if one is given, see `check_joints`), else the JointState of a ROS 2 recording
    mapped to `model`'s joints (named with `joint_prefix` there, if one is given)."""
    path = Path(path)
    if storage_of(path) == "mcap" and path.is_file():
        track = nullguard_track(path, salvage)
        if track is not None:
            if model is not None:
                check_joints(path, track, model, locked_joints)
            return track
    if model is None:
        raise InputError(f"{path}: give the robot (--robot / --urdf); only a nullguard MCAP "
                         "names its own")
    js = read_joint_states(path, JointMap(model.joint_names, effort_sign, joint_prefix), topic,
                           salvage)
    # as `analyze` reads it: each part in stamp order, a repeated stamp once (the detector
    # discarded every sample whose stamp was not after the last one's, and integrated
    # over the longer steps that left: 3000 of 8000 samples of a bag whose driver sent
    # neighbours swapped, and a false collision)
    t = js.t_ns * 1e-9
    orders, repeated = timing.stamp_order(t, RESTART_BACK_S)
    idx = np.concatenate(orders) if orders else np.arange(0)
    moved = int(np.count_nonzero(np.diff(idx) < 0))
    if moved or repeated:
        log.warning("%s: its stamps step back %d times within a part: its messages are "
                    "sent in stamp order; %d that repeat a stamp are not sent (as nullguard "
                    "analyze reads them)", path, moved, repeated)
    return Track(t[idx], np.arange(len(idx)), model.joint_names, js.q[idx], js.dq[idx],
                 js.tau_m[idx])


class Player:
    """Publishes a Track as robot `settings.robot_id`, paced by the recorded stamps."""

    def __init__(self, settings: Settings, track: Track, model: RobotModel | None = None,
                 rate: float = 1.0, loop: bool = False, session: Any = None,
                 locked_joints: tuple[str, ...] = ()):
        if not rate > 0:
            raise InputError(f"--rate must be positive, got {rate!r}")
        if model is None and track.info is None:
            raise InputError("no robot model: the recording has no info; give --robot")
        self.settings, self.track, self.model = settings, track, model
        self.locked_joints = tuple(locked_joints)
        self.rate, self.loop = rate, loop
        self._session = session
        self.published = 0
        self.passes = 0

    def run(self, stop: threading.Event, wait_detector: float = 0.0) -> int:
        """Publish the track (again and again with `loop`) until `stop`; first wait up to
        `wait_detector` [s] for a detector on the bus (its `service/detector` token), as
        `sim serve --wait-detector` does: a detector whose link to play came up seconds
        after the start (Zenoh's reconnect back-off) missed them, and no count said so."""
        tr = self.track
        own = self._session is None
        session = open_session(self.settings, None) if own else self._session
        if wait_detector > 0:
            keys = Keys(self.settings.prefix)
            deadline = time.monotonic() + wait_detector
            while not stop.is_set() and time.monotonic() < deadline:
                if alive(session, keys.service("detector"), min(2.0, wait_detector)):
                    break
                stop.wait(0.1)
            else:
                if not stop.is_set():
                    log.warning("no detector seen after %g s (--wait-detector); playing anyway",
                                wait_detector)
        info = tr.info
        if self.model is not None:
            from .producer import info_of

            info = info_of(self.model, self.locked_joints)
        assert info is not None
        robot = RobotPublisher(session, self.settings.prefix, self.settings.robot_id,
                               self.model or _placeholder(info), info=info)
        parts = tr.parts()
        last = -math.inf  # the last stamp sent
        try:
            while not stop.is_set():
                for p, part in enumerate(parts):
                    stamps = tr.stamp[part]
                    step = float(np.median(np.diff(stamps))) if len(stamps) > 1 else 1e-3
                    shift = exact_shift(stamps, max(time.time(), last + step))
                    keep_seq = self.passes == 0 and (
                        p == 0 or tr.seq[part.start] < tr.seq[part.start - 1])
                    seq = tr.seq[part] if keep_seq else np.arange(len(stamps))
                    rel = stamps - stamps[0]
                    t0 = time.monotonic()
                    for k in range(len(stamps)):
                        wait = t0 + rel[k] / self.rate - time.monotonic()
                        if wait > 0.0005 and stop.wait(wait):
                            break
                        i = part.start + k
                        robot.publish(stamps[k] + shift, int(seq[k]), tr.q[i], tr.dq[i],
                                      tr.tau_m[i], tr.names)
                        last = stamps[k] + shift
                        self.published += 1
                    if stop.is_set():
                        break
                self.passes += 1
                if not self.loop:
                    break
                if not stop.is_set():
                    stop.wait(0.1)  # the next pass starts with a fresh stamp anyway
        finally:
            robot.close()
            if own:
                session.close()
        return self.published


def _placeholder(info: wire.Info) -> Any:
    """What RobotPublisher needs of a model when only the recorded info is known."""

    class _Model:
        name = info.robot
        joint_names = tuple(info.joint_names)

    return _Model()
