"""Local TCP ports: whether one is free, free ones to use, and which process listens on one.

`holder` reads Linux's /proc (no extra dependency); elsewhere, or when /proc does not tell
(another user's process), it returns None and callers say only that the port is taken.
"""

from __future__ import annotations

import contextlib
import os
import shlex
import socket
from dataclasses import dataclass
from pathlib import Path

PROC = Path("/proc")
_LISTEN = "0A"  # TCP state code in /proc/net/tcp


def port_free(port: int, host: str = "127.0.0.1") -> bool:
    """True if a server could listen on `host`:`port` now (with SO_REUSEADDR, as servers
    bind: connections left in TIME_WAIT by a process that is gone do not count)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


def free_ports(n: int, host: str = "127.0.0.1") -> list[int]:
    """`n` distinct ports that are free on `host` now (the OS's ephemeral range)."""
    with contextlib.ExitStack() as stack:
        socks = [stack.enter_context(socket.socket(socket.AF_INET, socket.SOCK_STREAM))
                 for _ in range(n)]
        for s in socks:  # all bound at once, so the OS hands out n different ports
            s.bind((host, 0))
        return [int(s.getsockname()[1]) for s in socks]


def free_port(host: str = "127.0.0.1") -> int:
    return free_ports(1, host)[0]


@dataclass(frozen=True)
class Holder:
    """A process listening on a port."""

    pid: int
    ppid: int
    argv: tuple[str, ...]

    @property
    def nullguard_args(self) -> tuple[str, ...] | None:
        """The `nullguard` subcommand and flags if this is a nullguard command, else None."""
        for i, arg in enumerate(self.argv):
            if os.path.basename(arg) == "nullguard":
                return self.argv[i + 1:]
            if arg == "-m" and self.argv[i + 1:i + 2] == ("server.cli",):
                return self.argv[i + 2:]
        return None

    def command(self) -> str:
        args = self.nullguard_args
        text = shlex.join(("nullguard", *args) if args is not None else self.argv) or "?"
        text = " ".join(text.split())  # one line
        return text if len(text) <= 100 else text[:99] + "…"


def holder(port: int, proc: Path = PROC) -> Holder | None:
    """The process listening on TCP `port` (any address), if /proc tells."""
    inodes = set()
    for table in ("tcp", "tcp6"):
        try:
            lines = (proc / "net" / table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            f = line.split()
            if len(f) > 9 and f[3] == _LISTEN and int(f[1].rsplit(":", 1)[1], 16) == port:
                inodes.add(f"socket:[{f[9]}]")
    if not inodes:
        return None
    for pid_dir in proc.iterdir():
        if not pid_dir.name.isdigit():
            continue
        try:
            if any(os.readlink(fd) in inodes for fd in (pid_dir / "fd").iterdir()):
                return process(int(pid_dir.name), proc)
        except OSError:  # gone meanwhile, or another user's
            continue
    return None


def describe_holder(port: int, proc: Path = PROC) -> str:
    """Who holds `port` and how to stop it, for an error message."""
    h = holder(port, proc)
    if h is None:
        return "another process (not one this user can see)"
    if h.nullguard_args is None:
        return f"pid {h.pid} ({h.command()})"
    parent = process(h.ppid, proc)
    if parent is not None and parent.nullguard_args is not None \
            and parent.nullguard_args[:1] == ("demo",):
        return (f"`{h.command()}` (pid {h.pid}) of a running `nullguard demo` (pid "
                f"{parent.pid}): stop that demo with Ctrl-C or `kill {parent.pid}`")
    return (f"`{h.command()}` (pid {h.pid}), a nullguard service left running: stop it "
            f"with `kill {h.pid}`")


def process(pid: int, proc: Path = PROC) -> Holder | None:
    """Process `pid`: its parent and command line, None if /proc does not tell."""
    try:
        argv = (proc / str(pid) / "cmdline").read_bytes().split(b"\0")
        ppid = int((proc / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[1])
    except (OSError, ValueError, IndexError):
        return None
    if argv[-1:] == [b""]:  # each argument ends with a NUL; empty ones in between are kept
        argv.pop()
    return Holder(pid, ppid, tuple(a.decode(errors="replace") for a in argv))
