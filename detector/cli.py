"""`nullguard detect` and `nullguard listen` (registered by server.cli).

`listen` doubles as the example subscriber for other tools: open a session, subscribe to
`<prefix>/robot/*/alert` with a channel handler, decode each payload with `detector.wire`.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from . import settings as settings_mod


@contextmanager
def stop_on_signals() -> Iterator[threading.Event]:
    """An Event set by SIGINT / SIGTERM (so that services close their sessions and exit).

    The handler runs in the main thread between two bytecodes, possibly while that thread
    holds the Event's lock (inside `stop.wait()`, or inside the `set()` of a first signal
    when a second one follows, as `timeout` sends it): it never takes that lock itself, a
    thread of its own sets the Event. Once a signal came, later ones are ignored to the end
    (the process is on its way out: a second Ctrl-C must not turn a clean stop into a
    traceback)."""
    stop = threading.Event()
    old = {}
    fired: list[int] = []

    def handler(signum, _frame):
        if not fired:
            fired.append(signum)
            threading.Thread(target=stop.set, name="stop-signal", daemon=True).start()

    for sig in (signal.SIGINT, signal.SIGTERM):
        old[sig] = signal.signal(sig, handler)
    try:
        yield stop
    finally:
        if not fired:  # (an in-process caller's handlers come back)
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
    # status always: a robot a detector refuses (no model, a config that does not fit) has
    # no monitor token to come or go, only its status says so
    topics = ["alert", "event", "audit", "status"] + (["index"] if args.index else [])
    decoders: dict[str, type[wire.Message]] = {"alert": wire.Alert, "index": wire.Index,
                                               "status": wire.Status, "event": wire.Event,
                                               "audit": wire.Audit}
    watching: dict[str, set[str]] = {}  # robot id → detector ids holding its monitor token
    refused: dict[str, str] = {}  # robot id → why a detector could not watch it (printed)
    deadline = time.monotonic() + args.duration if args.duration else None
    count = 0
    with stop_on_signals() as stop:
        session = open_session(s, None)
        subs = [session.declare_subscriber(keys.robot(robot, t), zenoh.handlers.FifoChannel(4096))
                for t in topics]
        tokens = session.liveliness().declare_subscriber(
            keys.monitor(robot, "*"), zenoh.handlers.FifoChannel(256), history=True)
        # a token is not a monitor: its robot's state against its detector's summaries
        flows = {t: session.declare_subscriber(keys.robot(robot, t),
                                               zenoh.handlers.RingChannel(256))
                 for t in ("state", "summary")}
        silence = Silence()
        lonely_at = time.monotonic() + LONELY_S  # when to say that nobody is reachable
        try:
            while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
                now = time.monotonic()
                for topic, sub in flows.items():
                    for sample in iter(sub.try_recv, None):
                        silence.seen(keys.parse(sample.key_expr)[0], topic, now)
                for line in silence.check(watching, now):
                    print(line, flush=True)
                if lonely_at and time.monotonic() > lonely_at:
                    lonely_at = 0.0
                    if not (list(session.info.peers_zid()) or list(session.info.routers_zid())):
                        print(_lonely(s), file=sys.stderr, flush=True)
                got = False
                while (token := tokens.try_recv()) is not None:
                    got = True
                    robot_id, topic = keys.parse(token.key_expr)
                    line = _on_token(watching.setdefault(robot_id, set()), robot_id,
                                     topic.rpartition("/")[2],
                                     token.kind == zenoh.SampleKind.PUT)
                    if line:
                        print(line, flush=True)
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
                    if topic == "status":
                        line = _on_status(refused, watching.get(robot_id), robot_id, msg)
                        if line:
                            print(line, flush=True)
                        if not args.status:
                            continue
                    print(_format(robot_id, msg), flush=True)
                    count += topic == "alert"
                    if args.count and count >= args.count:
                        stop.set()
                if not got:
                    time.sleep(0.002)
        finally:
            for sub in (*subs, tokens, *flows.values()):
                sub.undeclare()
            session.close()
    return 0


def _limit(kind: type) -> Any:
    """An argparse type: a finite number ≥ 0 of `kind` (0: no limit)."""

    def parse(text: str) -> Any:
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
        if not (math.isfinite(v) and v >= 0):
            raise argparse.ArgumentTypeError(f"must be a finite number >= 0 (0: no limit), "
                                             f"got {text!r}")
        return v

    parse.__name__ = kind.__name__  # argparse names the type in its error
    return parse


def _robot_id(text: str) -> str:
    try:
        return settings_mod.robot_id(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _on_token(alive: set[str], robot_id: str, detector_id: str, put: bool) -> str | None:
    """A monitor token came or went: the line to print when the robot's state changed."""
    was = bool(alive)
    (alive.add if put else alive.discard)(detector_id)
    if was and not alive:
        return f"{robot_id} NOT MONITORED: detector {detector_id} is gone (no monitor token)"
    if alive and not was:
        return f"{robot_id} monitored by {', '.join(sorted(alive))}"
    return None


#: `listen` says after this long [s] that no Zenoh peer or router is reachable
LONELY_S = 3.0
#: a robot whose state flows (a sample this recent [s]) and whose detector, though it holds
#: the monitor token, published no summary (40 Hz) for SILENT_S [s] is not monitored
STATE_FRESH_S, SILENT_S = 0.5, 1.0


class Silence:
    """Monitor tokens without monitoring, for `listen`: a detector whose token lives but
    whose worker hangs (or that stands by for a detector that never takes over) publishes
    nothing, and its token alone said "monitored". `seen` records each robot's newest
    `state` and `summary`; `check` returns the lines to print when a watched robot's state
    flows without summaries for SILENT_S, and when they come again."""

    def __init__(self) -> None:
        self.at: dict[tuple[str, str], float] = {}  # (robot, topic) → monotonic [s]
        self.since: dict[str, float] = {}  # robot → when its token(s) came
        self.silent: set[str] = set()  # robots said NOT MONITORED for silence

    def seen(self, robot_id: str, topic: str, now: float) -> None:
        self.at[(robot_id, topic)] = now

    def check(self, watching: dict[str, set[str]], now: float) -> list[str]:
        lines = []
        for robot_id, detectors in watching.items():
            if not detectors:
                self.since.pop(robot_id, None)
                self.silent.discard(robot_id)
                continue
            since = self.since.setdefault(robot_id, now)
            flowing = now - self.at.get((robot_id, "state"), -1e9) < STATE_FRESH_S
            quiet = now - max(self.at.get((robot_id, "summary"), -1e9), since)
            who = ", ".join(sorted(detectors))
            if robot_id not in self.silent and flowing and quiet > SILENT_S:
                self.silent.add(robot_id)
                lines.append(f"{robot_id} NOT MONITORED: its state flows but detector {who} "
                             f"(holding its monitor token) has published nothing for "
                             f"{quiet:.1f} s")
            elif robot_id in self.silent and quiet < SILENT_S:
                self.silent.discard(robot_id)
                lines.append(f"{robot_id} monitored again by {who} (its index flows)")
        return lines


def _lonely(s: Any) -> str:
    """Why `listen` may print nothing: no Zenoh node reached at its endpoints."""
    where = ", ".join(s.connect_endpoints(None)) or "no endpoint"
    tls = "" if s.credentials is not None else (
        "; a bus with credentials (as `nullguard demo` runs one) needs --credentials DIR "
        "and tls/ endpoints")
    return (f"listen: no Zenoh peer or router reached after {LONELY_S:g} s (connecting to "
            f"{where}){tls}")


def _on_status(refused: dict[str, str], watched_by: set[str] | None, robot_id: str,
               msg: Any) -> str | None:
    """A robot's status came: the line to print when a detector started refusing it (no
    model, a config that does not fit it: `Status.refused`), which no monitor token tells;
    nothing while another detector holds its monitor token (it is watched)."""
    why = None if watched_by else msg.refused
    if why is None or why == refused.get(robot_id):
        if why is None:
            refused.pop(robot_id, None)  # watched (its token says so), or no longer refused
        return None
    refused[robot_id] = why
    return f"{robot_id} NOT MONITORED: its detector cannot watch it: {why}"


def _certs(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from .access import Credentials, Policy, router_config
    from .certs import issue
    from .errors import ConfigError

    out = Path(args.dir)
    robots = settings_mod.split_list(args.robots)
    for rid in robots:  # before anything is written: one key chunk each
        try:
            settings_mod.robot_id(rid)
        except ValueError as exc:
            raise ConfigError(f"--robots: {exc}") from None
    if (out / "ca.pem").exists() and not args.force:
        raise ConfigError(f"{out} holds a CA already (ca.pem): a new one would make every "
                          "certificate issued from it useless; choose another directory, or "
                          "give --force to replace them all")
    policy = Policy.for_robots(robots)
    if args.operator is False:
        policy = Policy(commanders=("dashboard",), robots=policy.robots)
    names = issue(out, policy, hosts=settings_mod.split_list(args.hosts), days=args.days,
                  keep_ca_key=args.keep_ca_key)
    router = router_config(Credentials(out, "router"), [args.router_listen], args.prefix,
                           Path(args.router_dir) if args.router_dir else None)
    (out / "router.json5").write_text(json.dumps(router, indent=2) + "\n")
    print(f"wrote {out}/: ca.pem, policy.json, router.json5 and a certificate + key for "
          f"{', '.join(names)}")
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
    if isinstance(msg, wire.Audit):
        from .transport import audit_line

        return f"{robot_id} AUDIT ({msg.service}) {audit_line(msg)}"
    if isinstance(msg, wire.Event):
        if msg.kind == "monitor_lost":
            return f"{robot_id} NOT MONITORED (dashboard): {msg.reason}"
        return f"{robot_id} monitored again (dashboard): {', '.join(msg.monitors)}"
    return f"{robot_id} {msg.KIND} {msg.to_json().decode()}"


def register(subparsers: argparse._SubParsersAction) -> None:
    add_command = settings_mod.add_command
    add_command(subparsers, "detect", _detect,
                "run the detector service: robots' state in, index / alert out",
                "Subscribe to <prefix>/robot/*/state, run one detector per robot, publish "
                "index, alert and status (see docs/wire.md).", settings_mod.DetectorSettings)

    p = add_command(
        subparsers, "certs", _certs, "make a development CA, certificates and the access policy",
        "Write DIR/ca.pem, DIR/policy.json, DIR/router.json5 (a zenohd config with "
        "a TLS listener and the policy) and DIR/<name>.pem/.key for every identity: dashboard, "
        "operator, detector, reader, recorder, router, robot-<id> per --robots (see "
        "detector/access.py, "
        "docs/wire.md). Keys are 0600 in a 0700 directory.")
    p.add_argument("dir", help="output directory")
    p.add_argument("--robots", default="arm0", help="comma-separated robot ids (default arm0)")
    p.add_argument("--hosts", default="", help="extra host names / addresses every "
                   "certificate names (e.g. router), besides localhost, 127.0.0.1, ::1")
    p.add_argument("--operator", action=argparse.BooleanOptionalAction, default=True,
                   help="an operator identity that may command (scripts)")
    p.add_argument("--days", type=settings_mod.whole_number(1), default=30,
                   help="validity [days], at least 1")
    p.add_argument("--force", action="store_true", help="replace the CA and every identity "
                   "of a directory that holds a set already")
    p.add_argument("--keep-ca-key", action="store_true", help="also write ca.key (to issue "
                   "more certificates later)")
    p.add_argument("--router-listen", default="tls/0.0.0.0:7447",
                   help="listen endpoint written into router.json5")
    p.add_argument("--router-dir", default="", help="where the router finds DIR (e.g. a "
                   "container's mount point; default: DIR's absolute path)")
    p.add_argument("--prefix", default="nullguard", help="key-expression prefix of the policy")

    p = add_command(subparsers, "listen", _listen,
                    "print alerts (and optionally index / status samples)",
                    "Example subscriber: prints every alert on <prefix>/robot/*/alert.",
                    settings_mod.Settings)
    p.add_argument("--index", action="store_true", help="also print index samples")
    p.add_argument("--status", action="store_true", help="also print status messages")
    p.add_argument("--robot-filter", metavar="ID", type=_robot_id,
                   help="only this robot id (default: all)")
    p.add_argument("--count", type=_limit(int), default=0,
                   help="exit after this many alerts (default 0: no limit)")
    p.add_argument("--duration", type=_limit(float), default=0.0,
                   help="exit after this many seconds (default 0: no limit)")
