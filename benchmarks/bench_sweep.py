"""A seed sweep on CWH, serially and on Ray: the summary table and the wall times (``agents.sweep``).

Usage::

    python benchmarks/bench_sweep.py                                  # 5 seeds, 20k steps, 1000 episodes (long)
    python benchmarks/bench_sweep.py --seeds 0-1 --timesteps 2000 --episodes 100 --workers 2
    python benchmarks/bench_sweep.py --skip-ray                       # the serial sweep only

What it runs: four configurations on sreach_gym/CwhRendezvous-v0 — PPO without a shield, PPO
behind the ``auto`` shield, shield-aware PPO behind it (λ = 1, c = 0.1, as sreach-demo), and
PPO-Lagrangian without a shield — each with every seed of ``--seeds``, trained for
``--timesteps`` steps and evaluated on ``--episodes`` episodes. Once serially into
``OUT/serial`` and once on a new local Ray instance with ``--workers`` CPUs into ``OUT/ray``
(each from scratch: the folders are emptied first), then it prints the serial summary table
(across-seed means with 95 % Student-t intervals), both wall times and the speedup, and checks
that the two summaries agree (timing fields aside; a mismatch exits 1). Ray's wall time
includes starting the instance and each worker's first import of torch, SB3 and the shield's
compiled kernels, which a serial sweep pays once. On a shared 2-core machine the timings are
indicative: the script measures the parallelism the machine offers (a pure-Python loop in 1
vs ``--workers`` processes) before and after, which bounds Ray's speedup. The summary.md, summary.json and plots stay in ``OUT/serial`` and ``OUT/ray``.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time

os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")  # a local Ray on 127.0.0.1 only

ENV = "sreach_gym/CwhRendezvous-v0"


def available_parallelism(workers: int) -> float:
    """Speedup of ``workers`` processes over one on the same pure-Python work, now
    (benchmarks/bench_evaluation.py's measure): the most Ray can gain on this machine."""
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    from bench_evaluation import available_parallelism as measure

    return measure(workers)


def configurations(timesteps: int, episodes: int):
    """PPO none / auto / auto shield-aware, PPO-Lagrangian none."""
    from agents.sweep import DEFAULT_AWARE_COST, DEFAULT_AWARE_PENALTY, SweepConfig

    kw = dict(env_id=ENV, timesteps=timesteps, episodes=episodes)
    return [SweepConfig(algo="ppo", shield=None, **kw),
            SweepConfig(algo="ppo", shield="auto", **kw),
            SweepConfig(algo="ppo", shield="auto", intervention_penalty=DEFAULT_AWARE_PENALTY,
                        intervention_cost=DEFAULT_AWARE_COST, **kw),
            SweepConfig(algo="ppo-lagrangian", shield=None, **kw)]


def _strip(obj, timing):
    if isinstance(obj, dict):
        return {k: _strip(v, timing) for k, v in obj.items() if k not in timing}
    if isinstance(obj, list):
        return [_strip(v, timing) for v in obj]
    return obj


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="0-4", help="seeds (default 0-4)")
    ap.add_argument("--timesteps", type=int, default=20_000, help="training steps per run (default 20000)")
    ap.add_argument("--episodes", type=int, default=1000, help="evaluation episodes per run (default 1000)")
    ap.add_argument("--workers", type=int, default=2, help="CPUs of the local Ray instance (default 2)")
    ap.add_argument("--out", default="results/bench_sweep", help="output folder (default results/bench_sweep)")
    ap.add_argument("--skip-ray", action="store_true", help="the serial sweep only")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)

    from agents.sweep import TIMING_KEYS, parse_seeds, summary_table, sweep
    from sreach_cli.tables import table

    seeds = parse_seeds(args.seeds)
    configs = configurations(args.timesteps, args.episodes)
    print(f"sweep: {ENV}, {len(configs)} configurations x {len(seeds)} seeds ({args.seeds}), "
          f"{args.timesteps} steps, {args.episodes} evaluation episodes per run; {os.cpu_count()} CPUs here")
    if not args.skip_ray:
        print(f"available parallelism now ({args.workers} processes vs 1, pure Python): "
              f"{available_parallelism(args.workers):.2f}x", flush=True)
    results = {}
    for executor in ["serial"] + ([] if args.skip_ray else ["ray"]):
        out = os.path.join(args.out, executor)
        shutil.rmtree(out, ignore_errors=True)
        t0 = time.perf_counter()
        results[executor] = sweep(configs, seeds, out, executor=None if executor == "serial" else "ray",
                                  workers=None if executor == "serial" else args.workers,
                                  progress=not args.no_progress)
        results[executor]["bench_wall_s"] = time.perf_counter() - t0
        print(f"{executor}: {results[executor]['bench_wall_s']:.1f} s "
              f"({results[executor]['runs_complete']}/{results[executor]['runs_total']} runs) -> {out}/summary.md",
              flush=True)
    summary = results["serial"]
    header, rows = summary_table(summary)
    print(f"\nSummary (serial; across seeds: {summary['interval']})")
    table(rows, header)
    per_run = [r["wall_s"] for c in summary["configurations"] for r in c["runs"] if r.get("wall_s") is not None]
    print(f"\nwall time: serial {summary['bench_wall_s']:.1f} s (sum of runs {sum(per_run):.1f} s)", end="")
    status = 0
    if "ray" in results:
        ray_s = results["ray"]["bench_wall_s"]
        print(f", Ray with {args.workers} workers {ray_s:.1f} s: speedup {summary['bench_wall_s'] / ray_s:.2f}x "
              f"(available parallelism after the sweeps: {available_parallelism(args.workers):.2f}x)")
        timing = tuple(TIMING_KEYS) + ("bench_wall_s",)
        same = _strip(summary, timing) == _strip(results["ray"], timing)
        print("Ray summary == serial summary (timing aside):", same)
        if not same:
            status = 1
    else:
        print()
    flagged = [(c["label"], c["training_flagged"]) for c in summary["configurations"] if c["training_flagged"]]
    print("training-time violations within the budget behind the shield (up to sampling error): "
          + ("yes" if not flagged else f"NO: {json.dumps(flagged)}"))
    return status


if __name__ == "__main__":
    sys.exit(main())
