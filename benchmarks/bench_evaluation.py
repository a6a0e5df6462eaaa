"""Certified-safety evaluation: serial vs Ray workers (``evaluate_certified_safety(executor="ray")``).

Usage::

    python benchmarks/bench_evaluation.py                     # 1000 episodes, 3 repeats, 2 workers
    python benchmarks/bench_evaluation.py --episodes 4000 --workers 2 --repeats 5

What it measures, in one process: the wall time of the same evaluation (CWH, uniformly random
proposals behind the chance-open shield, and the certified controller alone, seeds 0..) run
serially and on a local Ray instance with ``--workers`` CPUs; medians over ``--repeats`` runs
and the speedup serial / Ray. Ray's start-up (``ray.init``) and the first task on each worker
(importing torch, SB3 and the reachability stack there) are timed separately and not in the
medians: a long-lived cluster pays them once. Every Ray row is checked to equal the serial row
(timing fields aside); a mismatch exits 1. Timings are indicative on a shared 2-core machine,
so the script first measures the parallelism the machine offers right now (a pure-Python loop
in 1 process vs ``--workers`` processes, no Ray): the Ray speedup is bounded by it, and their
ratio is Ray's parallel efficiency.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import statistics
import sys
import time

os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")  # a local Ray on 127.0.0.1 only

from agents import evaluate_certified_safety  # noqa: E402

ENV = "sreach_gym/CwhRendezvous-v0"
CASES = [("random + chance-open shield", "random", "chance-open"), ("certified controller", "certified", None)]
TIMING = ("wall_s", "shield_ms_per_step")


def _burn(n: int) -> int:
    s = 0
    for i in range(n):
        s += i * i
    return s


def available_parallelism(workers: int, n: int = 5_000_000) -> float:
    """Speedup of ``workers`` processes over one on the same total pure-Python work (now)."""
    t0 = time.perf_counter()
    _burn(workers * n)
    one = time.perf_counter() - t0
    with mp.get_context("fork").Pool(workers) as pool:
        pool.map(_burn, [1000] * workers)  # workers started
        t0 = time.perf_counter()
        pool.map(_burn, [n] * workers)
        many = time.perf_counter() - t0
    return one / many


def _key(row):
    d = row.as_dict()
    for k in TIMING:
        d.pop(k)
    return d


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--n-envs", type=int, default=16)
    args = ap.parse_args(argv)
    import ray

    par = available_parallelism(args.workers)
    print(f"parallelism available now: {par:.2f}x with {args.workers} processes (pure-Python loop; "
          f"load average {os.getloadavg()[0]:.1f})")
    t0 = time.perf_counter()
    ray.init(num_cpus=args.workers, include_dashboard=False, log_to_driver=False)
    t_init = time.perf_counter() - t0
    ok = True
    try:
        t0 = time.perf_counter()  # warm every worker: imports and first shield models
        evaluate_certified_safety(ENV, "random", shield="chance-open", episodes=4 * args.workers, n_envs=2 * args.workers,
                                  executor="ray", workers=args.workers, warn=False)
        t_warm = time.perf_counter() - t0
        print(f"Ray start-up: ray.init {t_init:.1f} s, first tasks (worker imports) {t_warm:.1f} s (not in the medians)")
        print(f"\n{args.episodes} episodes of {ENV}, n_envs = {args.n_envs}, median of {args.repeats}; "
              f"Ray with {args.workers} workers on {os.cpu_count()} CPUs")
        print(f"{'case':32s} {'serial s':>9s} {'ray s':>9s} {'speedup':>8s} {'efficiency':>10s}  identical")
        for label, policy, shield in CASES:
            kw = dict(shield=shield, episodes=args.episodes, seed=0, n_envs=args.n_envs, warn=False)
            ts, tr, same = [], [], True
            for _ in range(args.repeats):
                t0 = time.perf_counter()
                serial = evaluate_certified_safety(ENV, policy, **kw)
                ts.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                remote = evaluate_certified_safety(ENV, policy, executor="ray", workers=args.workers, **kw)
                tr.append(time.perf_counter() - t0)
                same &= _key(serial) == _key(remote)
            ok &= same
            ms, mr = statistics.median(ts), statistics.median(tr)
            print(f"{label:32s} {ms:9.2f} {mr:9.2f} {ms / mr:7.2f}x {ms / mr / par:10.2f}  {'yes' if same else 'NO'}")
    finally:
        ray.shutdown()
    if not ok:
        print("MISMATCH: a Ray row differs from the serial row for the same seeds")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
