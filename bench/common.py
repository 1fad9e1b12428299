"""Shared helpers for the benchmarks: timing with warm-up, percentiles, ratios, JSON."""

from __future__ import annotations

import contextlib
import json
import os
import platform
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np


def percentiles(samples_s: np.ndarray | list[float], scale: float = 1e6) -> dict[str, float]:
    """p50 / p95 / p99 / max / mean of durations in seconds, scaled (default to µs)."""
    a = np.asarray(samples_s, dtype=float) * scale
    return {"p50": float(np.percentile(a, 50)), "p95": float(np.percentile(a, 95)),
            "p99": float(np.percentile(a, 99)), "max": float(a.max()),
            "mean": float(a.mean()), "n": int(a.size)}


def time_each(fn: Callable[[int], Any], n: int, warmup: int) -> np.ndarray:
    """Per-call wall time [s] of fn(i) for i in range(n), after `warmup` untimed calls."""
    for i in range(warmup):
        fn(i)
    out = np.empty(n)
    clock = time.perf_counter
    for i in range(n):
        t0 = clock()
        fn(i)
        out[i] = clock() - t0
    return out


def cpu_seconds(pid: int | None = None) -> float:
    """CPU time [s] (user + system, all threads) of process `pid` (None: this one; Linux)."""
    if pid is None:
        return time.process_time()
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def proc_stat(pid: int) -> tuple[float, float, int] | None:
    """(CPU time, user time [s], nice) of process `pid`, None once it is gone (Linux)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    tck = os.sysconf("SC_CLK_TCK")
    return (int(fields[11]) + int(fields[12])) / tck, int(fields[11]) / tck, int(fields[16])


def thread_times(pid: int) -> dict[str, tuple[float, int]]:
    """CPU time [s] and context switches (voluntary + involuntary: how often it slept or was
    preempted) of each thread of process `pid`, by name: a named thread (Zenoh's runtime
    threads rx-0, tx-0, app-0, ...) by its name, others as `<name>:<tid>` (Linux /proc)."""
    out: dict[str, tuple[float, int]] = {}
    tck = os.sysconf("SC_CLK_TCK")
    main = Path(f"/proc/{pid}/comm").read_text().strip()
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            name = (task / "comm").read_text().strip()
            fields = (task / "stat").read_text().rsplit(")", 1)[1].split()
            status = (task / "status").read_text()
        except OSError:  # the thread ended meanwhile
            continue
        switches = sum(int(line.split()[1]) for line in status.splitlines()
                       if line.endswith("ctxt_switches", 0, line.find(":")))
        key = f"{name}:{task.name}" if name == main else name
        out[key] = ((int(fields[11]) + int(fields[12])) / tck, switches)
    return out


def thread_load(before: dict[str, tuple[float, int]], after: dict[str, tuple[float, int]],
                wall: float) -> dict[str, dict[str, float]]:
    """Per thread of `thread_times` snapshots `wall` seconds apart: its CPU [cores] and its
    context switches per second, busiest first (threads idle over the span left out)."""
    rows = {}
    for name, (cpu, sw) in after.items():
        cpu0, sw0 = before.get(name, (0.0, 0))
        if cpu - cpu0 > 0 or sw - sw0 > 0:
            rows[name] = {"cores": (cpu - cpu0) / wall, "switches_per_s": (sw - sw0) / wall}
    return dict(sorted(rows.items(), key=lambda kv: -kv[1]["cores"]))


def descendants(pid: int) -> list[int]:
    """Every live descendant of `pid` (Linux /proc)."""
    kids: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        kids.setdefault(ppid, []).append(int(d.name))
    out, todo = [], [pid]
    while todo:
        for c in kids.get(todo.pop(), []):
            out.append(c)
            todo.append(c)
    return out


def machine_times() -> tuple[float, float, float]:
    """(busy, user time of niced processes, steal) CPU seconds of the whole machine since
    boot (/proc/stat). Steal is time the host ran something else on our vCPUs: it is not in
    busy."""
    fields = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:9]]
    user, nice, system, _idle, _iowait, irq, softirq, steal = fields
    tck = os.sysconf("SC_CLK_TCK")
    return (user + nice + system + irq + softirq) / tck, nice / tck, steal / tck


class CpuWindow:
    """CPU used over a window by named groups of our processes and by everything else.

        w = CpuWindow({"sim": [pid], "browser": pids})   # starts the window
        ...
        w.stop()  # {"groups": {"sim": 34.1, ...}, "others": 12.0, "others_niced": 80.5, ...}

    Figures are % of one core. `others` is the machine's busy time (/proc/stat) minus our
    groups' and this process's, less the user time of niced processes that are not ours
    (`others_niced`: at nice > 0 they yield to normal-priority work, so they disturb the
    measured stack much less; their system time is counted in `others`). `steal` is the time
    the host took our vCPUs away (a virtual machine's neighbours), apart from `others`. A
    process that exits inside the window loses its share (it moves to `others`)."""

    def __init__(self, groups: dict[str, list[int]]) -> None:
        self.groups = {g: list(p) for g, p in groups.items()}
        self._t0 = time.monotonic()
        self._mine0 = cpu_seconds()
        self._busy0 = machine_times()
        self._cpu0 = {pid: proc_stat(pid) for pids in self.groups.values() for pid in pids}

    def stop(self) -> dict[str, Any]:
        wall = time.monotonic() - self._t0
        busy, niced, steal = (b - a for a, b in zip(self._busy0, machine_times(), strict=True))
        ours = ours_niced = 0.0
        groups: dict[str, float] = {}
        per_pid: dict[int, float] = {}
        for g, pids in self.groups.items():
            total = 0.0
            for pid in pids:
                a, b = self._cpu0.get(pid), proc_stat(pid)
                if a is None or b is None:
                    continue
                used = b[0] - a[0]
                per_pid[pid] = round(100 * used / wall, 1)
                total += used
                if b[2] > 0:
                    ours_niced += b[1] - a[1]
            groups[g] = round(100 * total / wall, 1)
            ours += total
        ours += cpu_seconds() - self._mine0
        others_niced = max(niced - ours_niced, 0.0)
        others = max(busy - ours - others_niced, 0.0)
        return {"seconds": round(wall, 2), "groups": groups, "per_pid": per_pid,
                "others": round(100 * others / wall, 1),
                "others_niced": round(100 * others_niced / wall, 1),
                "steal": round(100 * steal / wall, 1),
                "machine_busy": round(100 * busy / wall, 1), "cpus": os.cpu_count()}


def machine() -> dict[str, Any]:
    """What the figures were measured on."""
    info: dict[str, Any] = {"python": platform.python_version(), "cpus": os.cpu_count(),
                            "machine": platform.machine(), "system": platform.system()}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                info["cpu"] = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    with contextlib.suppress(OSError):
        info["load_avg"] = os.getloadavg()
    return info


def save(result: dict[str, Any], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2, default=float) + "\n")
