"""Read JointState streams out of recordings: rosbag2 directories (sqlite3 or mcap storage,
read with `rosbags`) and MCAP files (read with the `mcap` library, CDR decoded by rosbags).

Every failure is an `InputError` with one line that names the file and what is wrong; a
truncated MCAP (a recorder killed mid-file) is `Truncated`, which says how many messages
are readable, and `salvage=True` reads those instead.
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from detector.errors import InputError, WireError
from detector.ros2 import JOINT_STATE, JointMap, JointSample, decode_joint_state, from_message

DEFAULT_TOPIC = "/joint_states"
log = logging.getLogger("nullguard.bag")


class Truncated(InputError):
    """A recording that ends inside a record; `readable` messages precede the damage."""

    def __init__(self, msg: str, readable: int):
        super().__init__(msg)
        self.readable = readable


@dataclass
class JointStream:
    """JointState samples of one topic, in the model's joint order. t_ns (T,) int64 [ns]:
    one clock for the whole recording (`one_clock`: the header stamps, or the log time when
    too many messages have none; `notes` says which); q, dq, tau_m (T, n)."""

    path: Path
    storage: str
    topic: str
    names: tuple[str, ...]
    t_ns: np.ndarray
    q: np.ndarray
    dq: np.ndarray
    tau_m: np.ndarray
    message_names: tuple[str, ...] = ()
    log_stamped: int = 0  # messages without a header stamp (a zero one)
    #: messages skipped because they name none of the model's joints: another device on the
    #: same topic (a gripper's own JointState); one with some of them but not all is an error
    other_devices: int = 0
    notes: list[str] = field(default_factory=list)  # how the recording was timed, if not plain


def storage_of(path: Path) -> str:
    """'rosbag2' (a directory or a .db3 file) or 'mcap' (an .mcap file)."""
    if not path.exists():
        raise InputError(f"{path}: no such file or directory")
    if path.is_dir():
        data = sorted(path.glob("*.mcap")) + sorted(path.glob("*.db3"))
        empty = [p.name for p in data if p.stat().st_size == 0]
        if data and len(empty) == len(data):  # a recorder killed before its first write
            raise InputError(f"{path}: its recording files {empty} are empty (0 bytes): "
                             "nothing was recorded in them")
        if not (path / "metadata.yaml").is_file():
            if sum(p.suffix == ".mcap" for p in data) == 1:
                return "mcap"
            raise InputError(f"{path}: not a rosbag2 directory (no metadata.yaml)")
        return "rosbag2"
    if path.suffix in (".db3", ".mcap") and path.stat().st_size == 0:
        raise InputError(f"{path}: an empty file (0 bytes): nothing was recorded in it")
    if path.suffix == ".db3":
        return "rosbag2"
    if path.suffix == ".mcap":
        return "mcap"
    if path.suffix == ".npz":
        return "npz"
    raise InputError(f"{path}: not a recording (expected a rosbag2 directory, .db3, .mcap, or "
                     "a nullguard sim run .npz)")


def _pick_topic(available: dict[str, str], topic: str | None, path: Path) -> str:
    """The JointState topic to read: `topic` if given, else /joint_states, else the only one."""
    js = sorted(t for t, ty in available.items() if ty == JOINT_STATE)
    others = "; its other topics: " + ", ".join(
        f"{t} ({ty or 'no schema'})" for t, ty in sorted(available.items())[:8]
        if ty != JOINT_STATE) if len(js) < len(available) else ""
    if topic is not None:
        if topic not in available:
            raise InputError(f"{path}: no topic {topic!r}; its JointState topics: "
                             f"{js or 'none'}{others}")
        if available[topic] != JOINT_STATE:
            kind = available[topic] or "of no schema"
            raise InputError(f"{path}: topic {topic!r} is {kind}" + (
                "" if kind.endswith("not CDR") else f", not {JOINT_STATE}"))
        return topic
    if DEFAULT_TOPIC in js:
        return DEFAULT_TOPIC
    if len(js) == 1:
        return js[0]
    raise InputError(f"{path}: no {DEFAULT_TOPIC} topic; its JointState topics: "
                     f"{js or 'none'} (choose one with --topic){others}")


def _rosbag2_messages(path: Path, topic: str | None
                      ) -> tuple[str, int, Iterator[tuple[int, JointSample]]]:
    from rosbags.highlevel import AnyReader

    try:
        reader = AnyReader([path])
        reader.open()
    except Exception as exc:  # rosbags: AnyReaderError, ReaderError, apsw / yaml errors
        raise InputError(f"{path}: cannot open rosbag2: {_one_line(exc)}") from None
    try:
        available = {c.topic: c.msgtype for c in reader.connections}
        chosen = _pick_topic(available, topic, path)
    except InputError:
        reader.close()
        raise
    conns = [c for c in reader.connections if c.topic == chosen]
    total = sum(c.msgcount for c in conns)

    def gen() -> Iterator[tuple[int, JointSample]]:
        try:
            for conn, log_ns, raw in reader.messages(connections=conns):
                try:
                    yield log_ns, from_message(reader.deserialize(raw, conn.msgtype))
                except Exception as exc:
                    raise InputError(f"{path}: a {chosen} message at {log_ns} ns does not "
                                     f"decode: {_one_line(exc)}") from None
        except InputError:
            raise
        except Exception as exc:
            raise InputError(f"{path}: cannot read rosbag2 messages: {_one_line(exc)}") from None
        finally:
            reader.close()

    return chosen, total, gen()


def iter_mcap(path: Path, salvage: bool = False):
    """(schema, channel, message) of every message of an MCAP file in file order. A file
    without its summary (cut short) is read record by record; damage raises `Truncated`
    (or ends the iteration with `salvage`)."""
    from mcap.exceptions import InvalidMagic, McapError
    from mcap.reader import make_reader
    from mcap.records import Channel, Message, Schema
    from mcap.stream_reader import StreamReader

    with open(path, "rb") as f:
        try:
            summary = make_reader(f).get_summary()
        except InvalidMagic:
            raise InputError(f"{path}: not an MCAP file (bad magic bytes)") from None
        except Exception:
            summary = None  # no footer: a file cut short; read it as a stream
        if summary is not None and summary.chunk_indexes:
            f.seek(0)
            try:
                yield from make_reader(f).iter_messages(log_time_order=False)
            except Exception as exc:
                raise InputError(f"{path}: damaged MCAP: {_one_line(exc)}") from None
            return
        f.seek(0)
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        count = 0
        try:
            for rec in StreamReader(f, validate_crcs=True).records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Message):
                    ch = channels.get(rec.channel_id)
                    if ch is None:
                        continue
                    count += 1
                    yield schemas.get(ch.schema_id), ch, rec
        except InvalidMagic:
            raise InputError(f"{path}: not an MCAP file (bad magic bytes)") from None
        except (McapError, EOFError, ValueError, OSError, KeyError, IndexError) as exc:
            if salvage:
                return
            raise Truncated(f"{path}: truncated or damaged MCAP after {count} readable "
                            f"messages ({_one_line(exc) or type(exc).__name__}); pass "
                            "--salvage to use them", count) from None


def _channel_type(schema: Any, channel: Any) -> str:
    """A channel's message type as `_pick_topic` matches it: the schema's name for CDR (ROS
    2), else what it is (a JointState in JSON is not one nullguard reads)."""
    name = schema.name if schema is not None else ""
    if channel.message_encoding == "cdr":
        return name
    return f"{name or 'no schema'} in {channel.message_encoding or 'no'} encoding, not CDR"


def _mcap_topics(path: Path, salvage: bool) -> dict[str, str]:
    topics: dict[str, str] = {}
    for schema, channel, _ in iter_mcap(path, salvage):
        if channel.topic not in topics:
            topics[channel.topic] = _channel_type(schema, channel)
    return topics


def _mcap_messages(path: Path, topic: str | None, salvage: bool
                   ) -> tuple[str, int, Iterator[tuple[int, JointSample]]]:
    from mcap.reader import make_reader

    total = 0
    with open(path, "rb") as f, contextlib.suppress(Exception):
        summary = make_reader(f).get_summary()
        if summary is not None and summary.statistics is not None:
            available = {c.topic: _channel_type(summary.schemas.get(c.schema_id), c)
                         for c in summary.channels.values()}
            chosen = _pick_topic(available, topic, path)
            ids = {i for i, c in summary.channels.items() if c.topic == chosen}
            total = sum(n for i, n in summary.statistics.channel_message_counts.items()
                        if i in ids)
    if not total:
        chosen = _pick_topic(_mcap_topics(path, salvage), topic, path)

    def gen() -> Iterator[tuple[int, JointSample]]:
        for _schema, channel, msg in iter_mcap(path, salvage):
            if channel.topic != chosen:
                continue
            try:
                yield msg.log_time, decode_joint_state(msg.data)
            except WireError as exc:
                raise InputError(f"{path}: a {chosen} message at {msg.log_time} ns: "
                                 f"{exc}") from None

    return chosen, total, gen()


def read_joint_states(path: str | Path, joint_map: JointMap, topic: str | None = None,
                      salvage: bool = False,
                      progress: Callable[[int, int], None] | None = None) -> JointStream:
    """Every JointState of `topic` in `path`, mapped to the model's joints by `joint_map`.
    progress(k, total) is called every 1000 messages (total 0 when unknown)."""
    path = Path(path)
    storage = storage_of(path)
    if storage == "npz":
        return _recording_stream(path, joint_map, topic)
    if storage == "mcap" and path.is_dir():
        path = sorted(path.glob("*.mcap"))[0]
    if storage == "rosbag2":
        try:
            chosen, total, messages = _rosbag2_messages(path, topic)
        except InputError:
            mcaps = sorted(path.glob("*.mcap")) if path.is_dir() else []
            if len(mcaps) != 1:
                raise
            # rosbags cannot open its one MCAP file (`ros2 bag record` killed: a file cut
            # short has no summary): the mcap reader says so, and salvages it with `salvage`
            path, storage = mcaps[0], "mcap"
    if storage == "mcap":
        chosen, total, messages = _mcap_messages(path, topic, salvage)
    t_ns, logged, q, dq, tau = [], [], [], [], []
    other = 0
    first_names: tuple[str, ...] = ()
    foreign: tuple[str, ...] = ()  # the joints of the first message skipped
    wanted = set(joint_map.wanted)
    for k, (log_ns, s) in enumerate(messages):
        if wanted.isdisjoint(s.name):
            other, foreign = other + 1, foreign or s.name
            continue
        try:
            qk, dqk, tk = joint_map(s)
        except InputError as exc:
            raise InputError(f"{path}: {chosen} message {k}: {exc}") from None
        if not first_names:
            first_names = s.name
        t_ns.append(s.stamp_ns)
        logged.append(log_ns)
        q.append(qk)
        dq.append(dqk)
        tau.append(tk)
        if progress is not None and k % 1000 == 999:
            progress(k + 1, total)
    if not t_ns:
        raise InputError(f"{path}: topic {chosen!r} has no messages" + (
            f" with the model's joints {list(joint_map.wanted)}: its {other} messages "
            f"name other joints, e.g. {list(foreign)}{joint_map.hint(foreign)}" if other
            else ""))
    if progress is not None:
        progress(len(t_ns), total)
    q, dq, tau = np.array(q), np.array(dq), np.array(tau)
    header, log_ns = np.asarray(t_ns, dtype=np.int64), np.asarray(logged, dtype=np.int64)
    _check_finite(path, chosen, joint_map.model_joints, np.where(header == 0, log_ns, header),
                  q, dq, tau)
    stamps, keep, notes = one_clock(header, log_ns)
    for note in notes:
        log.warning("%s: %s: %s", path, chosen, note)
    kind = "mcap" if storage == "mcap" else _rosbag2_storage(path)
    return JointStream(path, kind, chosen, joint_map.model_joints, stamps, q[keep], dq[keep],
                       tau[keep], first_names, int(np.count_nonzero(header == 0)),
                       other_devices=other, notes=notes)


def _recording_stream(path: Path, joint_map: JointMap, topic: str | None) -> JointStream:
    """The sensor readings of a `nullguard sim run` recording (q, q̇, τ_m, with its sensor
    error), stamped by its simulated time `t` (from 0) and mapped as a JointState of its
    joints would be."""
    from sim.recording import Recording

    if topic is not None:
        raise InputError(f"{path}: a nullguard recording has no topics (--topic {topic})")
    rec = Recording.load(path)
    names = tuple(rec.joint_names)
    perm = joint_map.index(names)  # InputError naming the model's joints it lacks
    t_ns = np.round(rec.t * 1e9).astype(np.int64)
    q, dq, tau = rec.q[:, perm], rec.dq[:, perm], joint_map.effort_sign * rec.tau_m[:, perm]
    _check_finite(path, "recording", joint_map.model_joints, t_ns, q, dq, tau)
    return JointStream(path, "npz", "recording", joint_map.model_joints, t_ns, q, dq, tau,
                       names)


#: at most this share of messages without a header stamp is dropped (the others keep their
#: header clock); more, and the whole recording is timed by its log time
UNSTAMPED_DROP_SHARE = 0.1


def one_clock(header_ns: np.ndarray, log_ns: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """(stamps [ns], kept messages (bool mask), notes) of a recording timed by one clock: the
    header stamps, or the log (receive) time where too many messages have none (a zero
    stamp). The two are different clocks (sim time against wall time, or a driver's clock
    against the recorder's), so they are never mixed message by message."""
    missing = header_ns == 0
    everyone = np.ones(len(header_ns), bool)
    if not missing.any():
        return header_ns, everyone, []
    k, n = int(np.count_nonzero(missing)), len(header_ns)
    if k == n:
        return log_ns, everyone, ["no message has a header stamp: timed by the log "
                                  "(receive) time"]
    if k <= UNSTAMPED_DROP_SHARE * n:
        return header_ns[~missing], ~missing, [
            f"{k} of {n} messages have no header stamp and were dropped (the others keep "
            "their header stamps; the log time is another clock)"]
    return log_ns, everyone, [
        f"{k} of {n} messages have no header stamp: the whole recording is timed by its log "
        "(receive) time, not by the header stamps of the others (another clock)"]


def _check_finite(path: Path, topic: str, joints: tuple[str, ...], t_ns: np.ndarray,
                  q: np.ndarray, dq: np.ndarray, tau: np.ndarray) -> None:
    """InputError naming the first message with a NaN / inf among the model's joints: a
    sensor fault is the user's to see (a value the observer integrates cannot be skipped
    silently, and a gap there would hide it)."""
    finite = np.isfinite(q) & np.isfinite(dq) & np.isfinite(tau)
    if finite.all():
        return
    k = int(np.argmin(finite.all(axis=1)))
    sec, nsec = divmod(int(t_ns[k]), 1_000_000_000)
    bad = [(f, [j for j, ok in zip(joints, np.isfinite(a[k]), strict=True) if not ok])
           for f, a in (("position", q), ("velocity", dq), ("effort", tau))]
    what = "; ".join(f"{f} of {names}" for f, names in bad if names)
    more = int(np.count_nonzero(~finite.all(axis=1))) - 1
    raise InputError(f"{path}: {topic} message {k} (stamp {sec}.{nsec:09d} s) has NaN / inf: "
                     f"{what}" + (f" ({more} later message(s) too)" if more else ""))


def _rosbag2_storage(path: Path) -> str:
    if path.suffix == ".db3" or any(path.glob("*.db3")):
        return "rosbag2/sqlite3"
    return "rosbag2/mcap"


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return text[:300] or type(exc).__name__
