"""The `nullguard` command line: one argparse tree, subcommands registered by each package.

Each module in `_REGISTRARS` exposes `register(subparsers)`, which adds its subcommands and
sets `func` (a callable taking the parsed namespace and returning an exit code) on each.
Heavy imports (PyBullet, Zenoh, FastAPI, Viser) happen inside those functions, so that
`nullguard --help` stays fast.
"""

from __future__ import annotations

import argparse
import contextlib
import faulthandler
import importlib
import logging
import os
import signal
import sys
from collections.abc import Sequence
from typing import Any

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
    for name, p in commands(parser).items():
        p.set_defaults(_command=name)
    return parser


def commands(parser: argparse.ArgumentParser, path: str = "nullguard"
             ) -> dict[str, argparse.ArgumentParser]:
    """'nullguard sim serve' → its parser, for every command (nested groups included)."""
    out = {path: parser}
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                out.update(commands(sub, f"{path} {name}"))
    return out


def parse(parser: argparse.ArgumentParser, argv: Sequence[str] | None) -> argparse.Namespace:
    """Parse the command line; a flag the command does not take is an error that names the
    commands which take it (each command has only its own settings)."""
    args, extra = parser.parse_known_args(argv)
    if not extra:
        return args
    every = commands(parser)
    name = getattr(args, "_command", "nullguard")
    flag = extra[0].partition("=")[0]
    owners = [n for n, p in every.items() if n != name and flag in p._option_string_actions]
    where = f"; it is a flag of {', '.join(owners)}" if owners else ""
    every[name].error(f"{flag} is not a flag of {name}{where} (see {name} --help)"
                      if flag.startswith("-") else f"unrecognized arguments: {' '.join(extra)}")
    raise AssertionError("unreachable")  # argparse's error() exits


def _stack_dumps() -> None:
    """A crash prints every thread's Python stack; `kill -USR1 PID` prints them on demand
    (only where stderr is a real file: not under a caller that captured it in memory)."""
    try:
        fd = sys.stderr.fileno()
    except (AttributeError, OSError, ValueError):  # io.UnsupportedOperation is an OSError
        return
    faulthandler.enable(fd)
    if hasattr(signal, "SIGUSR1"):
        faulthandler.register(signal.SIGUSR1, file=fd, all_threads=True)


_INTERRUPTED: list[int] = []  # SIGINTs seen while the command starts (see `main`)


def _on_sigint(signum: int, frame: Any) -> None:
    """Python's own Ctrl-C (KeyboardInterrupt), remembered: inside a C extension's import
    the interrupt can come out as another error (NumPy's "Importing the numpy C-extensions
    failed ... PyCapsule_Import could not import module datetime")."""
    _INTERRUPTED.append(signum)
    signal.default_int_handler(signum, frame)


def main(argv: Sequence[str] | None = None) -> int:
    if argv is None and signal.getsignal(signal.SIGINT) is signal.default_int_handler:
        signal.signal(signal.SIGINT, _on_sigint)  # (a command's own handlers replace it)
    try:
        return _main(argv)
    except KeyboardInterrupt:  # Ctrl-C while the command starts (its imports): no traceback
        return 130
    except ImportError:
        if _INTERRUPTED:  # that Ctrl-C, turned into an ImportError by the module it hit
            return 130
        raise


def _main(argv: Sequence[str] | None) -> int:
    own = argv is None  # a process of its own (not a caller's in-process use)
    if own:
        _stack_dumps()
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv == ["version"]:  # the images' HEALTHCHECK: answered without importing the stack
        print(_version())
        return 0
    parser = build_parser()
    args = parse(parser, argv)
    logging.basicConfig(
        level=logging.WARNING - 10 * min(args.verbose, 2) if args.verbose else logging.INFO,
        format="%(asctime)s %(name)s %(levelname)s: %(message)s")
    if not getattr(args, "func", None):
        parser.print_help()
        return 0
    from detector.errors import NullguardError  # (imports the detector package: after `version`)

    try:
        return int(args.func(args) or 0)
    except BrokenPipeError:  # stdout closed by its reader (`nullguard listen | head`)
        with contextlib.suppress(OSError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
    except (NullguardError, OSError) as exc:  # OSError: e.g. a path it could not use
        if args.verbose and not isinstance(exc, NullguardError):
            import traceback

            traceback.print_exc()
        print(f"nullguard: error: {exc}", file=sys.stderr)
        if own:  # skip the interpreter's teardown (for the dashboard it took 2-10 s on a
            # loaded machine, server/commands.py)
            from detector.supervision import exit_now

            exit_now(2)
        return 2


if __name__ == "__main__":
    sys.exit(main())
