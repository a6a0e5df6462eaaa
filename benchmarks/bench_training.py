"""Training throughput behind the shield (issue [H], item 6): PPO steps/s unshielded vs behind the
default shield vs shield-aware (the demo's λ = 1, c = 0.1), same process, same seeds.

Usage::

    python benchmarks/bench_training.py                        # 5000 steps, 3 repeats
    python benchmarks/bench_training.py --timesteps 20000 --repeats 1
    python benchmarks/bench_training.py --profile              # + where a shielded run's time goes

Each repeat trains the three configurations in turn (``agents.train``, PPO on
``sreach_gym/CwhRendezvous-v0``, seed 0, one torch thread, CPU, no TensorBoard, no files)
after one untimed warm-up run; the table shows the median steps/s over the repeats and the
ratio to the unshielded run of the same repeat (median of the per-repeat ratios). Target:
shielded / unshielded ≥ 0.5.

``--profile`` runs one more shielded training under ``cProfile`` and splits its time into the
shield's step (filter + observe: the accept path and the projection LPs), the shield's reset
(the chance-open synthesis of each episode's plan), PPO's gradient updates, the policy's
forward passes while collecting, and the rest (env dynamics, wrappers, SB3 bookkeeping).
Timings depend on the machine's load: compare the ratios.
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import statistics
import time

from agents import train

ENV = "sreach_gym/CwhRendezvous-v0"

#: name → agents.train keyword arguments.
CONFIGS = {
    "unshielded": {},
    "shielded (default shield)": {"shield": "auto"},
    "shield-aware (λ 1, c 0.1)": {"shield": "auto", "intervention_penalty": 1.0, "intervention_cost": 0.1},
    # the shield is the expensive part of an env step: SB3's answer is to step the 4 envs in
    # worker processes (the same numbers for the same seeds, the cores shared). Measured on 2
    # cores at 4096 steps: 0.14× — worker start-up and pipes cost more than the shared cores give
    "shielded, vec_env='subproc'": {"shield": "auto", "vec_env": "subproc"},
}

def run(kw, timesteps: int) -> float:
    """Steps per second of one training run."""
    t0 = time.perf_counter()
    model = train(ENV, "ppo", total_timesteps=timesteps, seed=0, tensorboard=False, device="cpu",
                  torch_num_threads=1, **kw)
    dt = time.perf_counter() - t0
    model.get_env().close()
    return model.num_timesteps / dt


def throughput(timesteps: int, repeats: int) -> None:
    print(f"PPO training throughput on {ENV}, {timesteps} steps per run, {repeats} repeat(s), "
          "median steps/s and ratio to the unshielded run of the same repeat")
    run({}, 512)  # warm-up: imports, torch's first calls
    rates = {name: [] for name in CONFIGS}
    for rep in range(repeats):
        for name, kw in CONFIGS.items():
            rates[name].append(run(kw, timesteps))
            print(f"  repeat {rep + 1}: {name:28s} {rates[name][-1]:8.1f} steps/s", flush=True)
    base = rates["unshielded"]
    print(f"\n{'configuration':28s} {'steps/s':>9s} {'ratio':>7s} {'target':>7s}")
    for name, r in rates.items():
        ratio = statistics.median(x / b for x, b in zip(r, base))
        target = "" if name == "unshielded" else ("ok" if ratio >= 0.5 else "< 0.5")
        print(f"{name:28s} {statistics.median(r):9.1f} {ratio:7.2f} {target:>7s}")


def profile(timesteps: int) -> None:
    """Where the time of one shielded training goes (cumulative times from cProfile)."""
    prof = cProfile.Profile()
    prof.enable()
    t0 = time.perf_counter()
    run(CONFIGS["shielded (default shield)"], timesteps)
    total = time.perf_counter() - t0
    prof.disable()
    stats = pstats.Stats(prof).stats  # (file, line, name) → (cc, nc, tt, ct, callers)

    def cum(suffix: str, func: str) -> float:
        return sum(v[3] for (file, _, name), v in stats.items() if file.endswith(suffix) and name == func)

    shield_step = cum("safety_filters/wrappers.py", "step")
    shield_reset = cum("safety_filters/wrappers.py", "reset")
    env_steps = cum("vec_env/dummy_vec_env.py", "step_wait")  # the envs, their wrappers, auto-resets
    collect = cum("common/on_policy_algorithm.py", "collect_rollouts")
    updates = cum("stable_baselines3/ppo/ppo.py", "train")
    parts = [
        ("shield step (accept path, projection LPs, observe)", shield_step),
        ("shield reset (each episode's plan synthesis)", shield_reset),
        ("env dynamics and wrappers (rest of the env steps)", env_steps - shield_step - shield_reset),
        ("policy forward and rollout buffer (rest of collecting)", collect - env_steps),
        ("PPO gradient updates", updates),
        ("other", total - collect - updates),
    ]
    print(f"\nProfile of one shielded run ({timesteps} steps, {total:.1f} s under cProfile):")
    for label, sec in parts:
        print(f"  {label:56s} {sec:7.2f} s  {sec / total:6.1%}  {1e3 * sec / timesteps:6.2f} ms/step")

    def calls(suffix: str, func: str) -> int:
        return sum(v[1] for (file, _, name), v in stats.items() if file.endswith(suffix) and name == func)

    steps, lps = calls("safety_filters/wrappers.py", "step"), calls("shields/step_lp.py", "project")
    resets = calls("safety_filters/wrappers.py", "reset")
    print(f"  projection LPs on {lps}/{steps} shield steps ({lps / max(steps, 1):.1%}; the rest took the exact "
          f"accept path or followed the plan); {resets} resets, {1e3 * shield_reset / max(resets, 1):.1f} ms each")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--timesteps", type=int, default=5000, help="PPO steps per run (default 5000)")
    ap.add_argument("--repeats", type=int, default=3, help="repeats of the three runs (default 3)")
    ap.add_argument("--profile", action="store_true", help="also profile one shielded run")
    args = ap.parse_args()
    throughput(args.timesteps, args.repeats)
    if args.profile:
        profile(args.timesteps)


if __name__ == "__main__":
    main()
