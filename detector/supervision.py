"""A supervised service ends when its supervisor ends, however the supervisor ends.

`nullguard demo` starts each service with `Lifeline.popen`; every service entry point calls
`watch_parent()` once at start. Two mechanisms, so that an exit, a crash, `kill -9` or an OOM
kill of the supervisor all stop the children:

- Linux: `prctl(PR_SET_PDEATHSIG, SIGTERM)`, set in the child between fork and exec; the
  kernel sends SIGTERM when the supervisor dies.
- Everywhere (and covering the child's start-up, before its Python code runs): the child
  inherits the read end of a pipe whose only write end the supervisor holds. The supervisor
  never writes; end of file means it is gone, and `watch_parent`'s thread sends SIGTERM to
  the service's main thread.

Either way the service stops exactly as when it is asked to (sessions closed, final counts
logged), then exits without the interpreter's teardown. If it is still running
`ORPHAN_GRACE_S` later, the thread ends the process.
"""

from __future__ import annotations

import atexit
import contextlib
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any, NoReturn

log = logging.getLogger(__name__)

#: environment variable naming the inherited pipe's read end (a file descriptor number)
LIFELINE_ENV = "NULLGUARD_LIFELINE_FD"
#: environment variable naming a directory the supervisor made for this run only (the demo's
#: fresh credentials, private keys included): an orphaned service removes it, since the
#: supervisor that would have is gone (kill -9)
RUN_DIR_ENV = "NULLGUARD_RUN_DIR"
#: how long an orphaned service may take to stop before it is ended [s]
ORPHAN_GRACE_S = 5.0

_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def watch_parent() -> None:
    """Child side: stop this process (SIGTERM to itself) when its supervisor's lifeline closes.

    A no-op unless started by a `Lifeline` (`NULLGUARD_LIFELINE_FD` set). The variable is
    removed from the environment, so that processes this one starts are not tied to it.
    """
    text = os.environ.pop(LIFELINE_ENV, None)
    run_dir = os.environ.pop(RUN_DIR_ENV, None)
    if not text:
        return
    try:
        fd = int(text)
        os.set_inheritable(fd, False)
    except (ValueError, OSError) as exc:
        log.warning("ignoring %s=%r: %s", LIFELINE_ENV, text, exc)
        return
    parent = os.getppid()
    threading.Thread(target=_watch, args=(fd, parent, run_dir), name="lifeline",
                     daemon=True).start()
    atexit.register(_exit_fast_if_orphaned, parent, run_dir)


def _exit_fast_if_orphaned(parent_pid: int, run_dir: str | None = None) -> None:
    """The last exit handler of an orphan: its service has stopped (sessions closed, counts
    logged); remove the supervisor's run directory, and skip the interpreter's teardown,
    which alone can take seconds on a loaded machine, so that its ports are free at once.
    Nobody waits for its exit status."""
    if os.getppid() != parent_pid:
        _remove_run_dir(run_dir)
        exit_now(0)


def _remove_run_dir(run_dir: str | None) -> None:
    if run_dir:
        import shutil

        shutil.rmtree(run_dir, ignore_errors=True)


def exit_now(code: int) -> NoReturn:
    """Flush the logs and standard streams, then exit without the interpreter's teardown
    (for a service that has already closed its sessions and logged its final counts)."""
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    os._exit(code)


def _watch(fd: int, parent_pid: int, run_dir: str | None = None) -> None:
    try:
        while os.read(fd, 512):  # the supervisor never writes: only end of file matters
            pass
    except OSError:
        pass
    log.warning("supervisor (pid %d) gone: stopping as on SIGTERM", parent_pid)
    main = threading.main_thread().ident
    if main is None:
        os.kill(os.getpid(), signal.SIGTERM)
    else:  # to the main thread, so that a blocking call there is interrupted
        signal.pthread_kill(main, signal.SIGTERM)
    time.sleep(ORPHAN_GRACE_S)
    log.error("still running %.0f s after the supervisor's end: exiting", ORPHAN_GRACE_S)
    _remove_run_dir(run_dir)
    logging.shutdown()
    os._exit(1)


class Lifeline:
    """Parent side: one pipe shared by every child, whose write end only this process holds.

    Start the children before this process starts any thread: the parent-death signal is
    tied to the thread that forks, and `preexec_fn` is only safe without threads.
    """

    def __init__(self) -> None:
        # os.pipe() fds are not inheritable: the write end never reaches a child
        self._read, self._write = os.pipe()

    def popen(self, argv: Sequence[str], env: dict[str, str], **kwargs: Any) -> subprocess.Popen:
        """`subprocess.Popen(argv, env=env, **kwargs)` tied to this process's life."""
        return subprocess.Popen(list(argv), env={**env, LIFELINE_ENV: str(self._read)},
                                pass_fds=(self._read,), preexec_fn=_die_with(os.getpid()),
                                **kwargs)

    def close(self) -> None:
        """Cut the lifeline (the children then stop); idempotent."""
        for fd in (self._read, self._write):
            if fd >= 0:
                os.close(fd)
        self._read = self._write = -1


def _die_with(parent_pid: int) -> Callable[[], None] | None:
    """The `preexec_fn` that sets the parent-death signal (Linux), None elsewhere."""
    if not sys.platform.startswith("linux"):
        return None
    import ctypes

    try:
        prctl = ctypes.CDLL(None, use_errno=True).prctl  # loaded here, not after the fork
    except (OSError, AttributeError):
        return None

    def preexec() -> None:
        prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
        if os.getppid() != parent_pid:  # the parent died before prctl took effect
            os._exit(1)

    return preexec
