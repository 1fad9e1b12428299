"""A latched collision survives a restart of the detector (`nullguard detect --state-dir`):
real sim and detector processes on loopback Zenoh.

The sim plays free_motion (a collision at 3 s) under a detector with the default config, so
the collision stays latched. The detector is killed (`kill -9`) and started again on the same
state directory: the new process holds the latch (its index says collision, no second start
is announced) until a clear releases it with its end alert. Without the directory, the new
detector began unlatched: no end, no audit, and the next collision a second start.
"""

from __future__ import annotations

import json

import zenoh

from detector import wire
from detector.latches import LatchStore
from detector.transport import Keys, explicit_config
from tests.test_pipeline_support import Service, detector_args, free_port, wait_until

RID = "arm0"
KEYS = Keys()


def test_a_latch_survives_a_restart_of_the_detector(tmp_path):
    zs, zd, zt = free_port(), free_port(), free_port()
    state = tmp_path / "state"
    det_args = detector_args(zd, [f"tcp/127.0.0.1:{zs}", f"tcp/127.0.0.1:{zt}"],
                             "--state-dir", str(state), "--detector-id", "a")
    sim = Service(["sim", "serve", "--scenario", "free_motion", "--zenoh-listen",
                   f"tcp/127.0.0.1:{zs}", "--zenoh-connect", "", "--no-zenoh-multicast"],
                  tmp_path / "sim.log")
    det = Service(det_args, tmp_path / "detect1.log")
    session = zenoh.open(explicit_config(listen=[f"tcp/127.0.0.1:{zt}"],
                                         connect=[f"tcp/127.0.0.1:{zs}"]))
    alerts = session.declare_subscriber(KEYS.alert(RID), zenoh.handlers.FifoChannel(1000))
    index = session.declare_subscriber(KEYS.index(RID), zenoh.handlers.RingChannel(1))
    got: list[wire.Alert] = []

    def collisions() -> list[tuple[str, str]]:
        got.extend(wire.Alert.from_json(s.payload.to_bytes())
                   for s in iter(alerts.try_recv, None))
        return [(a.edge, a.rule) for a in got if a.level == "collision"]

    def newest_index() -> wire.Index | None:
        s = index.try_recv()
        return None if s is None else wire.Index.from_json(s.payload.to_bytes())

    again = None
    try:
        wait_until(lambda: collisions(), 120, step=0.1, what="the collision at 3 s")
        assert collisions()[0][0] == "start"
        path = state / "latches-nullguard.json"
        wait_until(lambda: path.is_file() and RID in json.loads(path.read_text()), 5)
        assert LatchStore(state, "nullguard").get(RID)["rule"] == collisions()[0][1]
        det.proc.kill()
        det.proc.wait(10)
        det.stop()
        again = Service(det_args, tmp_path / "detect2.log")
        wait_until(lambda: "is held until it is cleared" in again.log(), 120, step=0.2,
                   what="the latch read back")
        newest_index()
        seen = wait_until(newest_index, 30, what="the new detector's index")
        assert seen.flags.collision, "the restarted detector dropped the latch"
        assert [e for e, _ in collisions()] == ["start"]  # no end, no second start
        session.put(KEYS.robot(RID, "cmd/detector/clear"), "{}")
        wait_until(lambda: ("end", "clear") in collisions(), 10, what="the clear's end")
        assert RID not in json.loads(path.read_text())
    finally:
        alerts.undeclare()
        index.undeclare()
        session.close()
        for s in (again, det, sim):
            if s is not None:
                s.stop()
