"""A stand-in for `zenohd` in tests/test_docker.py: a zenoh-python router with zenohd's flags.

The `eclipse/zenoh` image cannot be pulled where the test runs (no container registry), so
the test's compose override runs this instead, with compose.yaml's own `command:`. It takes
the zenohd 1.x options that a router config needs (-c/--config, -l/--listen, -e/--connect,
--cfg KEY:VALUE, --no-multicast-scouting, --rest-http-port) and applies them in zenohd's
order: the file, mode router unless the file says otherwise, the endpoints, scouting, then
each --cfg. Any other option is an error, so that a flag this stand-in does not know fails
the test rather than being ignored. The REST plugin is not part of zenoh-python: a
--rest-http-port other than `none` is refused for the same reason.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from importlib.metadata import version

import zenoh


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="zenohd", description=__doc__.splitlines()[0])
    p.add_argument("-c", "--config", metavar="FILE", help="JSON5 or YAML configuration file")
    p.add_argument("-l", "--listen", action="append", default=[], metavar="ENDPOINT")
    p.add_argument("-e", "--connect", action="append", default=[], metavar="ENDPOINT")
    p.add_argument("--cfg", action="append", default=[], metavar="KEY:VALUE",
                   help="a configuration change: a config path and a JSON5 value")
    p.add_argument("--no-multicast-scouting", action="store_true")
    p.add_argument("--rest-http-port", metavar="SOCKET")
    return p.parse_args(argv)


def config(args: argparse.Namespace) -> zenoh.Config:
    if args.rest_http_port is not None and args.rest_http_port.lower() != "none":
        sys.exit(f"zenohd stand-in: no REST plugin here (--rest-http-port {args.rest_http_port})")
    if args.rest_http_port is None and args.config is None:
        sys.exit("zenohd stand-in: zenohd would start its REST API on port 8000 by default; "
                 "pass --rest-http-port none")
    conf = zenoh.Config.from_file(args.config) if args.config else zenoh.Config()
    if json.loads(conf.get_json("mode")) is None:
        conf.insert_json5("mode", '"router"')
    if args.listen:
        conf.insert_json5("listen/endpoints", json.dumps(args.listen))
    if args.connect:
        conf.insert_json5("connect/endpoints", json.dumps(args.connect))
    if args.no_multicast_scouting:
        conf.insert_json5("scouting/multicast/enabled", "false")
    for item in args.cfg:
        key, sep, value = item.partition(":")
        if not sep:
            sys.exit(f"zenohd stand-in: --cfg {item!r} is not KEY:VALUE")
        conf.insert_json5(key.strip("/"), value)
    return conf


def main(argv: list[str] | None = None) -> int:
    conf = config(parse_args(argv))
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    session = zenoh.open(conf)
    print(f"zenohd stand-in (eclipse-zenoh {version('eclipse-zenoh')}): router {session.zid()} "
          f"listening on {json.loads(conf.get_json('listen/endpoints'))}", flush=True)
    try:
        stop.wait()
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
