"""`nullguard detect` and `nullguard listen` (registered by server.cli).

`listen` doubles as the example subscriber for other tools: open a session, subscribe to
`<prefix>/robot/*/alert` with a channel handler, decode each payload with `detector.wire`.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

from . import settings as settings_mod


@contextmanager
def stop_on_signals() -> Iterator[threading.Event]:
    """An Event set by SIGINT / SIGTERM (so that services close their sessions and exit)."""
    stop = threading.Event()
    old = {}

    def handler(signum, _frame):
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        old[sig] = signal.signal(sig, handler)
    try:
        yield stop
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)


def _detect(args: argparse.Namespace) -> int:
    from .service import serve
    from .supervision import watch_parent

    watch_parent()  # stop as on SIGTERM when a supervisor (`nullguard demo`) ends
    s = settings_mod.from_args(args)
    with stop_on_signals() as stop:
        serve(s, stop)
    return 0


def _listen(args: argparse.Namespace) -> int:
    import zenoh

    from . import wire
    from .errors import WireError
    from .transport import Keys, open_session

    s = settings_mod.from_args(args)
    keys = Keys(s.prefix)
    robot = args.robot_filter or "*"
    topics = ["alert"] + (["index"] if args.index else []) + (["status"] if args.status else [])
    decoders: dict[str, type[wire.Message]] = {"alert": wire.Alert, "index": wire.Index,
                                               "status": wire.Status}
    deadline = time.monotonic() + args.duration if args.duration else None
    count = 0
    with stop_on_signals() as stop:
        session = open_session(s, None)
        subs = [session.declare_subscriber(keys.robot(robot, t), zenoh.handlers.FifoChannel(4096))
                for t in topics]
        try:
            while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
                got = False
                for sub in subs:
                    sample = sub.try_recv()
                    if sample is None:
                        continue
                    got = True
                    robot_id, topic = keys.parse(sample.key_expr)
                    try:
                        msg = decoders[topic].from_json(sample.payload.to_bytes())
                    except WireError as exc:
                        print(f"{robot_id} {topic} INVALID: {exc}", file=sys.stderr)
                        continue
                    print(_format(robot_id, msg), flush=True)
                    count += topic == "alert"
                    if args.count and count >= args.count:
                        stop.set()
                if not got:
                    time.sleep(0.002)
        finally:
            for sub in subs:
                sub.undeclare()
            session.close()
    return 0


def _format(robot_id: str, msg) -> str:
    from . import wire

    if isinstance(msg, wire.Alert):
        link = f" link={msg.link}" if msg.link else ""
        return (f"{robot_id} ALERT {msg.level} {msg.edge} stamp={msg.stamp:.3f} seq={msg.seq} "
                f"rule={msg.rule} peak_score={msg.peak_score:.2f}{link}")
    if isinstance(msg, wire.Index):
        return (f"{robot_id} index seq={msg.seq} score={msg.score:.2f} "
                f"contact={msg.flags.contact} collision={msg.flags.collision} "
                f"e2e={msg.latency.e2e_s * 1e3:.2f}ms")
    return f"{robot_id} {msg.KIND} {msg.to_json().decode()}"


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "detect", help="run the detector service: robots' state in, index / alert out",
        description="Subscribe to <prefix>/robot/*/state, run one detector per robot, publish "
        "index, alert and status (see docs/wire.md).")
    settings_mod.add_arguments(p)
    p.set_defaults(func=_detect)

    p = subparsers.add_parser(
        "listen", help="print alerts (and optionally index / status samples)",
        description="Example subscriber: prints every alert on <prefix>/robot/*/alert.")
    p.add_argument("--index", action="store_true", help="also print index samples")
    p.add_argument("--status", action="store_true", help="also print status messages")
    p.add_argument("--robot-filter", metavar="ID", help="only this robot id (default: all)")
    p.add_argument("--count", type=int, default=0, help="exit after this many alerts")
    p.add_argument("--duration", type=float, default=0.0, help="exit after this many seconds")
    settings_mod.add_arguments(p)
    p.set_defaults(func=_listen)
