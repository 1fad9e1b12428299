"""The machine's own floor for a 1 kHz deadline: how often does a paced loop miss its period
when nothing but the loop runs?

The live sim (sim.live.LiveSim) sleeps until each step's deadline and counts a step late when
it ends after the next one (slack < 0). On a virtual machine the wake-up from that sleep can
come late by itself: the host runs the vCPU when it chooses (steal time), and an idle vCPU
takes a while to wake. No code of ours is involved in that share, so it is the least "late"
any 1 kHz process can show here, whatever the sim, the detector or the dashboard cost. Three
loops, each `--seconds` long, the loop thread at SCHED_FIFO when the OS allows it (as `nullguard
sim serve` runs it, `sim.live.realtime_thread`):

- `sleep`: `time.sleep` of 0.7 ms, repeated: the overshoot of each wake-up (its percentiles,
  and the share above 0.3 / 0.75 ms);
- `bare`: LiveSim's pacing (absolute deadlines every 1 ms, sleep for the slack) around a busy
  wait of `--work-us` (default 250 µs, about the sim's step in `nullguard sim serve` here):
  late steps by LiveSim's rule, with no PyBullet, no Zenoh and no other thread;
- `spin`: the same, busy-waiting for each deadline instead of sleeping (a whole core burnt,
  no wake-up to wait for: what remains is the host taking the vCPU away), at normal priority
  (Linux throttles a busy SCHED_FIFO thread for 50 ms of every second);
- `sim`: `LiveSim` itself (the paper scenario in PyBullet) with no publisher.

With them: the machine's steal time over the run (/proc/stat: time the host ran something
else on our vCPUs) and the load average. `bare` above 1 % means that the issue-16 criterion
"late steps < 1 %" cannot hold on this machine at that moment for any 1 kHz loop that sleeps.

    python -m bench.bench_clock [--seconds 10] [--work-us 250]
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench.common import machine, machine_times, save

RESULTS = Path(__file__).resolve().parent / "results"
PERIOD_S = 1e-3


def _percent(part: int, whole: int) -> float:
    return round(100.0 * part / max(whole, 1), 2)


def sleep_overshoot(seconds: float) -> dict[str, Any]:
    """`time.sleep(0.7 ms)` repeated for `seconds`: how much later than asked each returns."""
    want = 0.7e-3
    clock, over = time.perf_counter, []
    end = clock() + seconds
    while clock() < end:
        t0 = clock()
        time.sleep(want)
        over.append(clock() - t0 - want)
    us = np.asarray(over) * 1e6
    return {"wakeups": int(us.size),
            "overshoot_us": {k: round(float(np.percentile(us, p)), 1)
                             for k, p in (("p50", 50), ("p99", 99), ("p99_9", 99.9))}
            | {"max": round(float(us.max()), 1)},
            "over_300us_percent": _percent(int((us > 300).sum()), us.size),
            "over_750us_percent": _percent(int((us > 750).sum()), us.size)}


def bare_loop(seconds: float, work_us: float, spin: bool = False) -> dict[str, Any]:
    """LiveSim's pacing around `work_us` of busy work: steps that end after the next
    deadline (late), as LiveSim counts them. `spin`: busy-wait for the deadline instead of
    sleeping (a whole core burnt: what is left is the host's preemption alone)."""
    clock = time.perf_counter
    steps = int(seconds / PERIOD_S)
    slack = np.empty(steps)
    work = work_us * 1e-6
    next_t = clock()
    for i in range(steps):
        t0 = clock()
        while clock() - t0 < work:
            pass
        end = clock()
        next_t += PERIOD_S
        slack[i] = next_t - end
        if slack[i] > 0:
            if spin:
                while clock() < next_t:
                    pass
            else:
                time.sleep(slack[i])
        elif slack[i] < -0.1:  # LiveSim's max_lag_s: re-anchor
            next_t = clock()
    late = int((slack < 0).sum())
    return {"steps": steps, "work_us": work_us, "late": late, "late_percent": _percent(late, steps),
            "worst_ms_behind": round(float(-slack.min()) * 1e3, 2)}


def sim_loop(seconds: float) -> dict[str, Any]:
    """LiveSim on the paper scenario, nothing published (its own counters)."""
    from sim.live import LiveSim

    live = LiveSim("paper", seed=0, realtime=False)  # this thread is already set (or not)
    live.run(max_steps=300)  # warm-up: first steps, caches
    before = live.stats()
    live.run(max_steps=int(seconds / PERIOD_S))
    after = live.stats()
    steps, late = after.steps - before.steps, after.late - before.late
    return {"steps": steps, "late": late, "late_percent": _percent(late, steps),
            "step_p50_us": round(after.step_p50_s * 1e6, 1)}


def run(quick: bool = False, seconds: float | None = None, work_us: float = 250.0
        ) -> dict[str, Any]:
    from sim.live import normal_thread, realtime_thread

    seconds = seconds or (3.0 if quick else 10.0)
    why = realtime_thread()
    out: dict[str, Any] = {"machine": machine(), "seconds_per_loop": seconds,
                           "scheduling": f"normal ({why})" if why else "SCHED_FIFO"}
    t0, times0 = time.monotonic(), machine_times()
    try:
        out["sleep"] = sleep_overshoot(seconds)
        out["bare"] = bare_loop(seconds, work_us)
        normal_thread()  # a busy SCHED_FIFO thread is throttled (sched_rt_runtime_us)
        out["spin"] = bare_loop(seconds, work_us, spin=True)
        if not why:
            realtime_thread()
        out["sim"] = sim_loop(seconds)
    finally:
        normal_thread()
    steal = machine_times()[2] - times0[2]
    cpus = os.cpu_count() or 1
    out["steal_percent"] = round(100.0 * steal / ((time.monotonic() - t0) * cpus), 2)
    out["load_avg_after"] = os.getloadavg()
    return out


def summary(res: dict[str, Any]) -> str:
    s, b, sp, m = res["sleep"], res["bare"], res["spin"], res["sim"]
    o = s["overshoot_us"]
    return "\n".join([
        f"scheduling {res['scheduling']}, steal {res['steal_percent']} % of the machine's CPU "
        f"time, load after {tuple(round(x, 2) for x in res['load_avg_after'])}",
        f"sleep 0.7 ms: overshoot p50 / p99 / p99.9 / max {o['p50']} / {o['p99']} / "
        f"{o['p99_9']} / {o['max']} µs; > 0.3 ms {s['over_300us_percent']} %, "
        f"> 0.75 ms {s['over_750us_percent']} % of {s['wakeups']} wake-ups",
        f"bare 1 kHz loop ({b['work_us']:.0f} µs of work): late {b['late']} of {b['steps']} "
        f"({b['late_percent']} %), worst {b['worst_ms_behind']} ms behind",
        f"the same, busy-waiting instead of sleeping: late {sp['late']} ({sp['late_percent']} %), "
        f"worst {sp['worst_ms_behind']} ms behind",
        f"LiveSim, nothing published: late {m['late']} of {m['steps']} ({m['late_percent']} %), "
        f"step p50 {m['step_p50_us']} µs",
    ])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seconds", type=float, default=10.0, help="length of each loop [s]")
    p.add_argument("--work-us", type=float, default=250.0, help="busy work per bare step [µs]")
    p.add_argument("--out", type=Path, default=RESULTS / "bench_clock.json")
    args = p.parse_args()
    res = run(seconds=args.seconds, work_us=args.work_us)
    print(summary(res))
    save(res, args.out)
    print(f"saved {args.out}")


if __name__ == "__main__":
    main()
