"""The `nullguard` command line: one argparse tree, subcommands registered by each package.

Each module in `_REGISTRARS` exposes `register(subparsers)`, which adds its subcommands and
sets `func` (a callable taking the parsed namespace and returning an exit code) on each.
Heavy imports (PyBullet, Zenoh, FastAPI, Viser) happen inside those functions, so that
`nullguard --help` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Sequence

from detector.errors import NullguardError

_REGISTRARS = (
    "sim.cli",  # sim run / list / serve
    "detector.cli",  # detect, listen
    "server.commands",  # serve, demo
    "evaluation.cli",  # reproduce, evaluate
    "bench.cli",  # bench
    "bridge.cli",  # analyze, record, play, ros2-bridge
)


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("nullguard")
    except PackageNotFoundError:  # running from a source tree that is not installed
        return "0+unknown"


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="nullguard",
        description="Body-collision detection for torque-sensing arms doing contact work.")
    parser.add_argument("-v", "--verbose", action="count", default=0,
                        help="more log output (-vv for debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    p = sub.add_parser("version", help="print the nullguard version")
    p.set_defaults(func=lambda _args: print(_version()) or 0)
    for name in _REGISTRARS:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name is None or not name.startswith(exc.name):
                raise
            continue
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.WARNING - 10 * min(args.verbose, 2) if args.verbose else logging.INFO,
        format="%(asctime)s %(name)s %(levelname)s: %(message)s")
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    try:
        return int(args.func(args) or 0)
    except NullguardError as exc:
        print(f"nullguard: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
