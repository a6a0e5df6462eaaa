"""Training throughput behind the shield: steps/s unshielded vs behind the default shield vs
shield-aware (the demo's λ = 1, c = 0.1), PPO and SAC, this checkout vs an older one, same run.

Usage::

    python benchmarks/bench_training.py                         # PPO + SAC, this checkout
    python benchmarks/bench_training.py --baseline /tmp/old      # + a worktree of an older commit
    git worktree add /tmp/old d87ef54                            # (how to make one)
    python benchmarks/bench_training.py --algos ppo --timesteps 20000 --repeats 1
    python benchmarks/bench_training.py --profile                # + where a shielded run's time goes

Each run is ``agents.train`` on ``sreach_gym/CwhRendezvous-v0`` (seed 0, one torch thread,
CPU, no TensorBoard, no files) in its own subprocess (``PYTHONPATH`` = the checkout), after an
untimed warm-up run in the same process (imports, torch's first calls, compiled kernels);
versions and configurations alternate within each repeat. The table shows the median steps/s
over the repeats, the median over repeats of the ratio to the unshielded run of the same
repeat and version, and that ratio's range over the repeats. Target (issue [M]): shielded /
unshielded ≥ 0.75 with PPO — ``ok`` when every repeat clears it, ``~`` when only the median does.
``--paired``: each shielded run goes at the same time as an unshielded one, each pinned to its own
CPU (swapped every pair), and each ratio is taken within its pair: on a VM whose speed drifts by
±25 % between runs, the ratio that drift moves least (the two CPUs may still share a memory bus).

``--profile`` runs one more shielded PPO training under ``cProfile`` (this checkout) and splits
its time into the shield's step, the shield's reset, PPO's gradient updates, the policy's
forward passes while collecting, and the rest (env dynamics, wrappers, SB3 bookkeeping).
Timings depend on the machine's load: compare the ratios.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import time
from pathlib import Path
from typing import Optional

import _versions  # (this folder: the shared subprocess machinery)

ROOT = Path(__file__).resolve().parents[1]
ENV = "sreach_gym/CwhRendezvous-v0"

#: name → agents.train keyword arguments.
CONFIGS = {
    "unshielded": {},
    "shielded (default shield)": {"shield": "auto"},
    "shield-aware (λ 1, c 0.1)": {"shield": "auto", "intervention_penalty": 1.0, "intervention_cost": 0.1},
}


def _run(algo: str, kw: dict, timesteps: int) -> float:
    """Steps per second of one training run (this process's code)."""
    from agents import train

    t0 = time.perf_counter()
    model = train(ENV, algo, total_timesteps=timesteps, seed=0, tensorboard=False, device="cpu",
                  torch_num_threads=1, **kw)
    dt = time.perf_counter() - t0
    model.get_env().close()
    return model.num_timesteps / dt


def _measure(algo: str, config: str, timesteps: int) -> float:
    """A warm-up run of the configuration, then the timed one."""
    import warnings

    warnings.simplefilter("ignore")
    _run(algo, CONFIGS[config], max(256, timesteps // 10))
    return _run(algo, CONFIGS[config], timesteps)


def _start(root: Path, algo: str, config: str, timesteps: int, cpu: Optional[int] = None) -> subprocess.Popen:
    """One measurement in a subprocess with ``PYTHONPATH`` = root (pinned to ``cpu`` when given)."""
    return _versions.start(root, "bench_training", "_measure(%r, %r, %d)" % (algo, config, timesteps), cpu,
                           OMP_NUM_THREADS="1")


_collect = _versions.collect


def _run_in(root: Path, algo: str, config: str, timesteps: int) -> float:
    return _collect(_start(root, algo, config, timesteps), f"{algo} {config} in {root}")


def throughput(algos, timesteps: dict, repeats: int, baseline, paired: bool = False) -> None:
    from tqdm import tqdm

    versions = [("new", ROOT)] + ([("old", baseline.resolve())] if baseline else [])
    rates = {}
    if paired:  # each shielded run at the same time as an unshielded one, on CPUs of their own
        cpus = sorted(os.sched_getaffinity(0))[:2]
        shielded = [cfg for cfg in CONFIGS if cfg != "unshielded"]
        jobs = [(rep, algo, name, root, cfg) for rep in range(repeats) for algo in algos
                for name, root in versions for cfg in shielded]
        for i, (rep, algo, name, root, cfg) in enumerate(tqdm(jobs, desc="bench_training (paired)")):
            procs = [(c, _start(root, algo, c, timesteps[algo], cpu=cpus[(k + i) % 2]))
                     for k, c in enumerate(("unshielded", cfg))]
            got = {c: _collect(p, f"{algo} {c} in {root}") for c, p in procs}
            # the unshielded column of a paired table: one entry per pair (its partner's reference)
            rates.setdefault((algo, name, "unshielded"), []).append(got["unshielded"])
            rates.setdefault((algo, name, cfg), []).append(got[cfg])
            rates.setdefault((algo, name, cfg, "ref"), []).append(got["unshielded"])
    else:
        jobs = [(rep, algo, name, root, cfg) for rep in range(repeats) for algo in algos for name, root in versions
                for cfg in CONFIGS]
        for rep, algo, name, root, cfg in tqdm(jobs, desc="bench_training"):
            rates.setdefault((algo, name, cfg), []).append(_run_in(root, algo, cfg, timesteps[algo]))
    print(f"\nTraining throughput on {ENV} ({repeats} repeat(s){', paired' if paired else ''}; steps per run: "
          + ", ".join(f"{a} {timesteps[a]}" for a in algos) + ")")
    print(f"{'algo':5s} {'code':4s} {'configuration':28s} {'steps/s':>9s} {'ratio':>7s} {'range':>11s} {'target':>7s}")
    for algo in algos:
        for name, _ in versions:
            for cfg in CONFIGS:
                r = rates[(algo, name, cfg)]
                # the reference of each run: its partner (paired), else the same repeat's unshielded run
                base = rates.get((algo, name, cfg, "ref"), rates[(algo, name, "unshielded")])
                ratios = [x / b for x, b in zip(r, base)]
                ratio = statistics.median(ratios)
                # the repeats' spread: on a shared VM one run moves by ±20 %, so a target is met only
                # where the whole range clears it ("ok"), "~" where the median does and the range does not
                spread = "" if cfg == "unshielded" else f"{min(ratios):.2f}-{max(ratios):.2f}"
                target = "" if cfg == "unshielded" or algo != "ppo" else (
                    "ok" if min(ratios) >= 0.75 else ("~" if ratio >= 0.75 else "< 0.75"))
                print(f"{algo:5s} {name:4s} {cfg:28s} {statistics.median(r):9.1f} {ratio:7.2f} {spread:>11s} {target:>7s}")


def profile(timesteps: int) -> None:
    """Where the time of one shielded PPO training goes (cumulative times from cProfile)."""
    import cProfile
    import pstats

    _run("ppo", CONFIGS["shielded (default shield)"], 512)
    prof = cProfile.Profile()
    prof.enable()
    t0 = time.perf_counter()
    _run("ppo", CONFIGS["shielded (default shield)"], timesteps)
    total = time.perf_counter() - t0
    prof.disable()
    stats = pstats.Stats(prof).stats  # (file, line, name) → (cc, nc, tt, ct, callers)

    def cum(suffix, func: str) -> float:
        return sum(v[3] for (file, _, name), v in stats.items() if file.endswith(suffix) and name == func)

    shield_step = cum("safety_filters/wrappers.py", "step")
    shield_reset = cum("safety_filters/wrappers.py", "reset")
    # the envs, their wrappers, auto-resets (SB3's DummyVecEnv, or make_env's own without the
    # per-step deep copy of the infos, agents/envs.py)
    env_steps = cum(("vec_env/dummy_vec_env.py", "agents/envs.py"), "step_wait")
    collect = cum("common/on_policy_algorithm.py", "collect_rollouts")
    updates = cum("stable_baselines3/ppo/ppo.py", "train")
    parts = [
        ("shield step (accept path, projection, observe)", shield_step),
        ("shield reset (each episode's plan synthesis)", shield_reset),
        ("env dynamics and wrappers (rest of the env steps)", env_steps - shield_step - shield_reset),
        ("policy forward and rollout buffer (rest of collecting)", collect - env_steps),
        ("PPO gradient updates", updates),
        ("other", total - collect - updates),
    ]
    print(f"\nProfile of one shielded PPO run ({timesteps} steps, {total:.1f} s under cProfile):")
    for label, sec in parts:
        print(f"  {label:56s} {sec:7.2f} s  {sec / total:6.1%}  {1e3 * sec / timesteps:6.2f} ms/step")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--algos", nargs="*", default=["ppo", "sac"], choices=["ppo", "sac"])
    ap.add_argument("--timesteps", type=int, default=5000, help="PPO steps per run (default 5000)")
    ap.add_argument("--sac-timesteps", type=int, default=1500, help="SAC steps per run (default 1500)")
    ap.add_argument("--repeats", type=int, default=2, help="repeats of every run (default 2)")
    ap.add_argument("--baseline", type=Path, help="a checkout of older code (e.g. a git worktree) to compare with")
    ap.add_argument("--profile", action="store_true", help="also profile one shielded PPO run")
    ap.add_argument("--paired", action="store_true",
                    help="run each shielded training at the same time as an unshielded one, each pinned to its own "
                         "CPU (swapped every pair), and take each ratio within its pair — the machine's drift then "
                         "moves both alike (Linux, 2+ CPUs)")
    args = ap.parse_args()
    if args.paired and not (hasattr(os, "sched_setaffinity") and len(os.sched_getaffinity(0)) >= 2):
        raise SystemExit("--paired needs Linux and at least 2 CPUs")
    throughput(args.algos, {"ppo": args.timesteps, "sac": args.sac_timesteps}, args.repeats, args.baseline,
               args.paired)
    if args.profile:
        profile(args.timesteps)


if __name__ == "__main__":
    main()
