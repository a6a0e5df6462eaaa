"""Environment throughput: steps per second for every registered env (single env, no rendering).

Usage::

    python benchmarks/bench_envs.py            # 20 000 steps per env, best of 3 repeats
    python benchmarks/bench_envs.py --steps 5000 --repeats 1

Each run steps ``gym.make(id)`` (with Gymnasium's default wrappers: PassiveEnvChecker,
OrderEnforcing, TimeLimit) and, for comparison, ``env.unwrapped``, with seeded uniformly
random actions drawn up front (so the action sampler is not timed), resetting whenever an
episode ends — resets are included in the time. Targets (issue 6): >= 20 000 steps/s for
the linear envs, >= 5 000 steps/s for the obstacle env. Timings are indicative: they depend on
the machine's load. The best of the repeats is reported (the least disturbed run), with the
median next to it.
"""

from __future__ import annotations

import argparse
import statistics
import time

import gymnasium as gym
import numpy as np

import sreach_gym  # noqa: F401  (registers the envs)
from sreach_gym.envs import ENV_IDS

TARGETS = {env_id: (5_000 if "Obstacles" in env_id else 20_000) for env_id in ENV_IDS}


def steps_per_second(env, n_steps: int, seed: int = 0) -> float:
    rng = np.random.default_rng(seed)
    lo, hi = env.action_space.low, env.action_space.high
    actions = rng.uniform(lo, hi, size=(n_steps, lo.size)).astype(np.float32)
    env.reset(seed=seed)
    step, reset = env.step, env.reset
    t0 = time.perf_counter()
    for a in actions:
        _, _, terminated, truncated, _ = step(a)
        if terminated or truncated:
            reset()
    return n_steps / (time.perf_counter() - t0)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20_000, help="steps per run (default 20000)")
    parser.add_argument("--repeats", type=int, default=3, help="runs per env (default 3)")
    parser.add_argument("--ids", nargs="*", default=list(ENV_IDS), help="env ids (default: all)")
    args = parser.parse_args(argv)
    if args.steps < 1 or args.repeats < 1:
        parser.error("--steps and --repeats must be positive")

    header = f"{'env id':40s} {'gym.make best':>14s} {'median':>9s} {'unwrapped best':>15s} {'target':>8s}  ok"
    print(header)
    print("-" * len(header))
    all_ok = True
    for env_id in args.ids:
        wrapped = gym.make(env_id)
        raw = gym.make(env_id).unwrapped
        w = [steps_per_second(wrapped, args.steps, seed=r) for r in range(args.repeats)]
        u = [steps_per_second(raw, args.steps, seed=r) for r in range(args.repeats)]
        target = TARGETS.get(env_id, 0)
        ok = max(w) >= target
        all_ok &= ok
        print(
            f"{env_id:40s} {max(w):14,.0f} {statistics.median(w):9,.0f} {max(u):15,.0f} "
            f"{target:8,d}  {'yes' if ok else 'NO'}"
        )
    return 0 if all_ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
