"""`nullguard record`: one robot's Zenoh traffic into an MCAP file (and a rosbag2 bag).

Every sample under `<prefix>/robot/<id>/**` (state, truth, index, alert, status, commands,
whatever else a service publishes there) becomes an MCAP message on the channel
`/<key expression>`, JSON-encoded, with the JSON Schema of `detector/schemas/` as its MCAP
schema (`jsonschema`), so Foxglove shows typed fields; keys without a schema are recorded
schema-less. The robot's `info` and the detector's `info/detector` are queried once at
the start (and again while unanswered). Each `state` is also written as
`sensor_msgs/msg/JointState` in CDR (`ros2msg` schema) on `/<id>/joint_states`, for
JointState panels and ROS 2 tools.

log_time is the receive time, publish_time the message's own stamp [ns].

Crash safety: the writer closes its chunk and flushes the file every `flush_s` (1 s): a
recorder killed with `kill -9` leaves an MCAP whose complete chunks any MCAP reader reads
record by record (it lacks only the summary). `nullguard analyze --salvage` and
`nullguard play` read such a file.

rosbags 0.11 cannot open an MCAP that contains `jsonschema` schemas, so the JointState
stream also goes into a rosbag2 directory (`<out stem>_ros2/`, mcap storage, written by
rosbags' own Writer) that rosbags and `ros2 bag` read; it is complete only after a clean
stop (its metadata.yaml is written at the end).
"""

from __future__ import annotations

import contextlib
import json
import logging
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from detector import schema, wire
from detector.errors import ConfigError, WireError
from detector.ros2 import JOINT_STATE, encode_joint_state, message_definition, typestore
from detector.settings import Settings
from detector.transport import Keys, open_session

log = logging.getLogger("nullguard.record")
QUERIED = ("info", "info/detector")


def kind_of(topic: str) -> str | None:
    """The wire message kind of a robot topic ('cmd/sim/inject/by/dashboard' →
    'cmd/sim/inject', 'info/detector' → 'detector_info'), None when nullguard defines no
    message for it."""
    if topic == "info/detector":
        return "detector_info"
    topic = topic.partition("/by/")[0]
    return topic if topic in wire.MESSAGES else None


#: a recorder stops while its disk still has this much free [bytes]: room for the MCAP's
#: summary, so the file stays complete, and for the rest of the machine
MIN_FREE_BYTES = 200 * 2**20


@dataclass
class RecordStats:
    messages: int = 0
    by_topic: dict[str, int] = field(default_factory=dict)
    joint_states: int = 0
    bytes: int = 0


class Recorder:
    """Writes one robot's traffic to `out` (MCAP) until stopped; see the module docstring."""

    def __init__(self, settings: Settings, out: Path, ros2_bag: Path | None = None,
                 flush_s: float = 1.0, session: Any = None):
        self.settings = settings
        self.keys = Keys(settings.prefix)
        self.robot_id = settings.robot_id
        self.out = Path(out)
        self.ros2_bag = ros2_bag
        self.flush_s = flush_s
        self.stats = RecordStats()
        self._session = session
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self.ready = threading.Event()  # set once subscribed (its liveliness token is, too)
        #: why `run` ended: stopped, duration, size (max_bytes) or disk (min_free_bytes)
        self.ended: str | None = None

    # MCAP ---------------------------------------------------------------------------------
    def _channel(self, topic: str) -> int:
        ch = self._channels.get(topic)
        if ch is None:
            kind = kind_of(topic)
            schema_id = 0
            if kind is not None:
                schema_id = self._schemas.get(kind, 0)
                if not schema_id:
                    data = (schema.SCHEMA_DIR / schema.schema_filename(kind)).read_bytes()
                    schema_id = self._writer.register_schema(
                        name=f"nullguard.{kind.replace('/', '_')}", encoding="jsonschema",
                        data=data)
                    self._schemas[kind] = schema_id
            ch = self._writer.register_channel(
                topic=f"/{self.keys.robot(self.robot_id, topic)}", message_encoding="json",
                schema_id=schema_id, metadata={"robot_id": self.robot_id, "topic": topic})
            self._channels[topic] = ch
        return ch

    def _write(self, topic: str, payload: bytes, recv_ns: int) -> None:
        stamp_ns = recv_ns
        state = None
        if topic == "state":
            with contextlib.suppress(WireError):
                state = wire.State.from_json(payload)
                stamp_ns = round(state.stamp * 1e9)
        else:
            with contextlib.suppress(Exception):
                stamp = json.loads(payload).get("stamp")
                if isinstance(stamp, int | float) and stamp > 0:
                    stamp_ns = round(stamp * 1e9)
        n = self.stats.by_topic.get(topic, 0)
        self._writer.add_message(self._channel(topic), log_time=recv_ns, data=payload,
                                 publish_time=stamp_ns, sequence=n)
        self.stats.by_topic[topic] = n + 1
        self.stats.messages += 1
        if state is not None:
            cdr = encode_joint_state(stamp_ns, state.name, state.position, state.velocity,
                                     state.effort)
            self._writer.add_message(self._js_channel, log_time=recv_ns, data=cdr,
                                     publish_time=stamp_ns, sequence=self.stats.joint_states)
            if self._bag is not None:
                self._bag.write(self._bag_conn, stamp_ns, cdr)
            self.stats.joint_states += 1

    def _query(self, session: Any, topic: str) -> bool:
        """Record the reply of one queryable (info, info/detector); True if one came."""
        try:
            replies = list(session.get(self.keys.robot(self.robot_id, topic), timeout=1.0))
        except Exception as exc:
            log.debug("query %s failed: %s", topic, exc)
            return False
        for r in replies:
            if r.ok is not None:
                self._write(topic, r.ok.payload.to_bytes(), time.time_ns())
                return True
        return False

    # lifecycle ------------------------------------------------------------------------------
    def run(self, stop: threading.Event, duration: float | None = None,
            progress: bool = True, max_bytes: int | None = None,
            min_free_bytes: int | None = None) -> RecordStats:
        """Record until `stop` is set, `duration` [s] has passed, the file has reached
        `max_bytes`, or its disk has less than `min_free_bytes` free (checked at each flush,
        about once a second); `self.ended` says which. The file is a complete MCAP in every
        case."""
        import shutil

        import zenoh
        from mcap.writer import CompressionType, Writer

        if self.out.suffix != ".mcap":
            raise ConfigError(f"--out must end in .mcap, got {self.out}")
        if duration is not None and not duration > 0:  # NaN too
            raise ConfigError(f"--duration must be a positive number of seconds, got "
                              f"{duration:g}")
        if self.ros2_bag is not None and self.ros2_bag.exists():
            raise ConfigError(f"{self.ros2_bag} exists already; remove it or pass --no-ros2-bag")
        self.out.parent.mkdir(parents=True, exist_ok=True)
        f = open(self.out, "wb")  # noqa: SIM115 - closed in the finally below
        self._writer = w = Writer(f, chunk_size=4 * 2**20, compression=CompressionType.ZSTD)
        w.start(profile="", library="nullguard record")
        js_schema = w.register_schema(name=JOINT_STATE, encoding="ros2msg",
                                      data=message_definition().encode())
        self._js_channel = w.register_channel(topic=f"/{self.robot_id}/joint_states",
                                              message_encoding="cdr", schema_id=js_schema)
        self._bag = None
        if self.ros2_bag is not None:
            from rosbags.rosbag2 import StoragePlugin
            from rosbags.rosbag2 import Writer as BagWriter

            self._bag = BagWriter(self.ros2_bag, version=9, storage_plugin=StoragePlugin.MCAP)
            self._bag.open()
            self._bag_conn = self._bag.add_connection(f"/{self.robot_id}/joint_states",
                                                      JOINT_STATE, typestore=typestore())
        own = self._session is None
        session = open_session(self.settings, "recorder") if own else self._session
        sub = session.declare_subscriber(self.keys.robot(self.robot_id, "**"),
                                         zenoh.handlers.FifoChannel(1 << 16))
        token = session.liveliness().declare_token(
            self.keys.service(f"recorder/{self.robot_id}"))
        self.ready.set()
        t0 = time.monotonic()
        next_flush = next_show = t0 + self.flush_s
        pending = set(QUERIED)
        head = len(self.keys.robot(self.robot_id, ""))
        self.ended = "stopped"
        try:
            while not stop.is_set():
                now = time.monotonic()
                if duration is not None and now - t0 >= duration:
                    self.ended = "duration"
                    break
                if pending:
                    pending = {q for q in pending if not self._query(session, q)}
                batch = 0
                while batch < 2000 and (s := sub.try_recv()) is not None:
                    self._write(str(s.key_expr)[head:], s.payload.to_bytes(), time.time_ns())
                    batch += 1
                if now >= next_flush:
                    w.flush()  # close the chunk, flush the file: a crash loses ≤ flush_s
                    next_flush = now + self.flush_s
                    self.stats.bytes = f.tell()
                    if max_bytes is not None and self.stats.bytes >= max_bytes:
                        self.ended = "size"
                        break
                    if min_free_bytes is not None and \
                            shutil.disk_usage(self.out.parent).free < min_free_bytes:
                        self.ended = "disk"  # stopped while the summary still fits
                        break
                if progress and now >= next_show:
                    next_show = now + 1.0
                    self._show(now - t0, end="\r" if sys.stderr.isatty() else "\n")
                if not batch:
                    stop.wait(0.002)
            while (s := sub.try_recv()) is not None:  # what arrived before the stop
                self._write(str(s.key_expr)[head:], s.payload.to_bytes(), time.time_ns())
        finally:
            for ent in (token, sub):
                with contextlib.suppress(Exception):
                    ent.undeclare()
            if own:
                session.close()
            w.finish()
            self.stats.bytes = f.tell()
            f.close()
            if self._bag is not None:
                self._bag.close()
            if progress:
                self._show(time.monotonic() - t0, end="\n")
        return self.stats

    def _show(self, elapsed: float, end: str) -> None:
        st = self.stats
        size = max(st.bytes, self.out.stat().st_size if self.out.exists() else 0)
        print(f"recording {self.out}: {elapsed:6.1f} s, {st.messages} messages "
              f"({st.by_topic.get('state', 0)} state), {size / 1e6:.2f} MB", end=end,
              file=sys.stderr, flush=True)
