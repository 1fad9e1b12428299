"""The detector service's per-sample cost at other git revisions, on this machine, now.

A figure measured on another day or another machine cannot be compared with one of today: on
the 2-core VMs here the same in-process bench moves by up to 2x between hours. This bench
checks out each revision given (`git worktree`, in a temporary folder), and measures them in
turns, round by round, so that a slow spell of the machine falls on every revision alike:

- per round and revision, one fresh process runs `service_throughput`'s batched loop (10
  robots, one batch of one sample each per tick, `DetectorService._on_batch`: decode, checks,
  `Detector.step`, index, summary, Zenoh put) with that revision's code and its own payloads,
  and prints the mean per-sample time [µs];
- the result is each revision's median over the rounds, and its ratio to the first revision.

The harness uses the service's in-process entry points as they have been since 2026-12-16
(revision 84f3b34 on); an older revision, or one whose dependencies this environment lacks, is
reported as failed with the reason. `--path DIR` puts DIR on the revisions' import path (e.g. a
`pip install --target DIR orjson` for revisions before the msgspec wire layer, 60e1d63).

Run: python -m bench.bench_revisions [REV ...] [--quick] [--rounds 5] [--out results.json]
(no revision: HEAD^ against HEAD, what the last commit cost)
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
_MARK = "per-sample-us "
DEFAULT_REVISIONS = ("HEAD^", "HEAD")
RUN_TIMEOUT_S = 600.0  # one harness process (its Numba kernels compile in a fresh checkout)


def _harness(robots: int, ticks: int) -> None:
    """The batched loop of the revision on the import path (run in its worktree)."""
    if sys.path and Path(sys.path[0]).resolve() == Path(__file__).resolve().parent:
        del sys.path[0]  # this file's folder: the revision's modules come from PYTHONPATH
    import zenoh

    from bench import bench_pipeline as bp
    from detector.service import DetectorService

    try:
        from detector.settings import DetectorSettings
        settings = DetectorSettings.load(robot="iiwa", lag_after=1e9, prefix="rv")
    except ImportError:  # before settings per command
        from detector.settings import load
        settings = load(robot="iiwa", lag_after=1e9, prefix="rv")
    payloads = bp._Payloads()
    session = zenoh.open(bp._config())
    ids = [f"rv{i}" for i in range(robots)]
    keys = [f"rv/robot/{r}/state" for r in ids]
    svc = DetectorService(settings, session=session)
    try:
        stamp0 = time.time()
        for r in ids:
            svc._on_state(r, payloads.state(stamp0, 0), time.time())
        deadline = time.monotonic() + 60
        while any(svc.streams[r].detector is None for r in ids):
            if time.monotonic() > deadline:
                raise SystemExit("no model resolved in 60 s")
            time.sleep(0.05)
            svc._drain_control()
        data = [payloads.state(stamp0 + k * 1e-3, k) for k in range(1, ticks + 1)]
        warm = ticks // 5
        for k in range(warm):
            svc._on_batch([(key, data[k]) for key in keys], time.time())
        t0 = time.perf_counter()
        for k in range(warm, ticks):
            svc._on_batch([(key, data[k]) for key in keys], time.time())
        per = (time.perf_counter() - t0) / ((ticks - warm) * robots)
        print(f"{_MARK}{per * 1e6:.3f}", flush=True)
    finally:
        svc.stop()
        session.close()


def _run_one(tree: Path, robots: int, ticks: int, path: list[str]) -> float | str:
    """One fresh process of the harness in `tree`: µs per sample, or why it failed."""
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tree), *path]))
    try:
        proc = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--harness",
                               "--robots", str(robots), "--ticks", str(ticks)], cwd=tree,
                              env=env, capture_output=True, text=True, timeout=RUN_TIMEOUT_S)
    except subprocess.TimeoutExpired:
        return f"no result within {RUN_TIMEOUT_S:.0f} s"
    for line in proc.stdout.splitlines():
        if line.startswith(_MARK):
            return float(line[len(_MARK):])
    tail = (proc.stderr.strip().splitlines() or ["no output"])[-1]
    return f"exit {proc.returncode}: {tail}"


def run(quick: bool = False, revisions: list[str] | None = None, rounds: int | None = None,
        robots: int = 10, ticks: int | None = None, path: list[str] | None = None) -> dict:
    """`revisions` (default: what the last commit changed, HEAD^ against HEAD) in turns,
    `rounds` rounds (default 5; quick: 2) of `ticks` batches (default 3000; quick: 1000)."""
    from bench.common import machine

    revisions = list(revisions or DEFAULT_REVISIONS)
    rounds = rounds or (2 if quick else 5)
    ticks = ticks or (1000 if quick else 3000)
    commits = []
    for rev in revisions:
        out = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--verify", f"{rev}^{{commit}}"],
                             capture_output=True, text=True)
        if out.returncode:
            raise ValueError(f"not a revision of this repository: {rev!r}")
        commits.append(out.stdout.strip())
    result: dict = {"machine": machine(), "robots": robots, "ticks": ticks, "rounds": rounds,
                    "revisions": []}
    # checkouts of an earlier run that was killed are gone with its temporary folder
    subprocess.run(["git", "-C", str(ROOT), "worktree", "prune"], capture_output=True)
    with tempfile.TemporaryDirectory(prefix="nullguard-revs-") as tmp:
        trees = []
        try:
            for i, commit in enumerate(commits):
                tree = Path(tmp) / str(i)
                subprocess.run(["git", "-C", str(ROOT), "worktree", "add", "--detach", "-f",
                                str(tree), commit], check=True, capture_output=True)
                trees.append(tree)
            runs: list[list[float | str]] = [[] for _ in commits]
            for r in range(rounds):
                for i, tree in enumerate(trees):
                    runs[i].append(_run_one(tree, robots, ticks, path or []))
                print(f"  round {r + 1}/{rounds}: " + ", ".join(
                    f"{revisions[i]} {v[-1]:.1f} µs" if isinstance(v[-1], float)
                    else f"{revisions[i]} failed" for i, v in enumerate(runs)), flush=True)
        finally:
            for tree in trees:
                subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force",
                                str(tree)], capture_output=True)
    medians = [statistics.median(ok) if (ok := [v for v in values if isinstance(v, float)])
               else None for values in runs]
    base = medians[0]  # None if the reference failed: no ratios then
    for rev, commit, values, median in zip(revisions, commits, runs, medians, strict=True):
        result["revisions"].append({
            "revision": rev, "commit": commit, "per_sample_us": values,
            "median_us": median, "failed": [v for v in values if isinstance(v, str)],
            "ratio_to_first": median / base if median is not None and base else None})
    return result


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("revisions", nargs="*", help="git revisions, the first one the reference "
                   "(default: HEAD^ HEAD)")
    p.add_argument("--quick", action="store_true", help="2 rounds of 1000 batches")
    p.add_argument("--rounds", type=int, default=None, help="default 5")
    p.add_argument("--robots", type=int, default=10)
    p.add_argument("--ticks", type=int, default=None,
                   help="batches per run (a fifth warm-up; default 3000)")
    p.add_argument("--path", action="append", default=[], metavar="DIR",
                   help="also on the revisions' import path (their extra dependencies)")
    p.add_argument("--out", type=Path, default=None, help="save the result as JSON here")
    p.add_argument("--harness", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.harness:
        _harness(args.robots, args.ticks)
        return
    if (args.rounds is not None and args.rounds < 1) or args.robots < 1 \
            or (args.ticks is not None and args.ticks < 10):
        p.error("--rounds and --robots must be ≥ 1, --ticks ≥ 10")
    try:
        res = run(args.quick, args.revisions, args.rounds, args.robots, args.ticks, args.path)
    except ValueError as exc:
        p.error(str(exc))
    for r in res["revisions"]:
        med = "failed" if r["median_us"] is None else f"{r['median_us']:.1f} µs"
        ratio = "" if r["ratio_to_first"] is None else f"  × {r['ratio_to_first']:.2f}"
        why = f"  ({r['failed'][0]})" if r["failed"] else ""
        runs = len(r["per_sample_us"])
        print(f"{r['revision']:>12} {r['commit'][:9]}: per sample, median of {runs} runs, "
              f"{med}{ratio}{why}")
    if args.out:
        from bench.common import save

        save(res, args.out)


if __name__ == "__main__":
    main()
