"""Environments: throughput and step medians, the obstacle scene's model = env check, a shielded episode.

Usage::

    python benchmarks/bench_envs.py                      # everything (about a minute or two)
    python benchmarks/bench_envs.py --steps 5000 --repeats 1 --skip-moments --skip-shield

1. Throughput: each env steps ``gym.make(id)`` (with Gymnasium's default wrappers:
   PassiveEnvChecker, OrderEnforcing, TimeLimit) and ``env.unwrapped``, with seeded uniformly
   random actions drawn up front (so the action sampler is not timed), resetting whenever an
   episode ends — resets are included in the steps/s. The median time of one unwrapped
   ``step`` call is reported next to it (µs), and the obstacle env also with
   ``contacts=True`` (the walled scene). Targets (issue 6): >= 20 000 steps/s for the
   linear envs, >= 5 000 steps/s for the obstacle env. Timings depend on the machine's load;
   the best of the repeats is reported with the median next to it.
2. Model = env (:func:`sreach_gym.envs.obstacle_moments`): the default obstacle scene's
   pymunk body positions over ``--moment-episodes`` seeded episodes × 60 steps against
   ``ObstacleModel.predict`` (mean and covariance per obstacle and time, max |z| over all);
   the same with 100 copies of every model (n = episodes/10 × 100 per time); and the
   contact-rich scene (``contacts=True``), which is outside the model.
3. A shielded 60-step episode (``ShieldWrapper(gym.make("sreach_gym/StochasticObstacles-v0"),
   alpha=0.8)``, random proposals): median wall time per episode (target <= 1 s), next to
   the unshielded env's episode.
"""

from __future__ import annotations

import argparse
import statistics
import time

import gymnasium as gym
import numpy as np

import sreach_gym  # noqa: F401  (registers the envs)
from sreach_gym.envs import ENV_IDS, obstacle_moments
from sreach_gym.models import ObstacleScene

OBSTACLES = "sreach_gym/StochasticObstacles-v0"
TARGETS = {env_id: (5_000 if "Obstacles" in env_id else 20_000) for env_id in ENV_IDS}


def steps_per_second(env, n_steps: int, seed: int = 0):
    """(steps/s including resets, median µs of one step call)."""
    rng = np.random.default_rng(seed)
    lo, hi = env.action_space.low, env.action_space.high
    actions = rng.uniform(lo, hi, size=(n_steps, lo.size)).astype(np.float32)
    env.reset(seed=seed)
    step, reset, clock = env.step, env.reset, time.perf_counter
    times = np.empty(n_steps)
    t0 = clock()
    for i, a in enumerate(actions):
        s = clock()
        _, _, terminated, truncated, _ = step(a)
        times[i] = clock() - s
        if terminated or truncated:
            reset()
    return n_steps / (clock() - t0), float(np.median(times)) * 1e6


def throughput(ids, n_steps: int, repeats: int) -> bool:
    header = (f"{'env id':52s} {'gym.make best':>14s} {'median':>9s} {'unwrapped best':>15s} "
              f"{'step µs (median)':>17s} {'target':>8s}  ok")
    print(header)
    print("-" * len(header))
    all_ok = True
    rows = [(i, {}) for i in ids] + ([(OBSTACLES, {"contacts": True})] if OBSTACLES in ids else [])
    for env_id, kw in rows:
        wrapped, raw = gym.make(env_id, **kw), gym.make(env_id, **kw).unwrapped
        w = [steps_per_second(wrapped, n_steps, seed=r)[0] for r in range(repeats)]
        u = [steps_per_second(raw, n_steps, seed=r) for r in range(repeats)]
        target = TARGETS.get(env_id, 0)
        ok = max(w) >= target
        all_ok &= ok
        name = env_id + (" contacts=True" if kw else "")
        print(f"{name:52s} {max(w):14,.0f} {statistics.median(w):9,.0f} {max(s for s, _ in u):15,.0f} "
              f"{statistics.median(m for _, m in u):17.1f} {target:8,d}  {'yes' if ok else 'NO'}")
    return all_ok


def _replicated(copies: int) -> ObstacleScene:
    """The default scene's models, ``copies`` each, on a grid of starts 60 m apart."""
    base = ObstacleScene.default()
    models = [m for m in base.obstacle_models for _ in range(copies)]
    g = np.arange(len(models))
    starts = np.repeat(base.obstacle_starts, copies, axis=0)
    starts[:, :2] += 100.0 + 60.0 * np.stack([g % 30, g // 30], axis=1)
    return ObstacleScene(base.problem, models, starts, base.robot_start, base.robot_radius, base.safe_region,
                         base.goal_center, base.goal_radius, base.sampling_time)


def model_equals_env(episodes: int) -> bool:
    print("\nModel = env: pymunk body positions vs ObstacleModel.predict (robot at rest)")
    env = gym.make(OBSTACLES, terminate_on_violation=False)
    t0 = time.perf_counter()
    c = obstacle_moments(env, episodes, 60, progress=True)
    secs = time.perf_counter() - t0
    print(f"default scene: {episodes} episodes x 60 steps = {episodes * 60:,} scene steps "
          f"({secs:.1f} s), n = {c.n[0]} per obstacle and time")
    print(f"{'obstacle':11s} {'k':>3s} {'pred mean':>17s} {'sim mean':>17s} {'pred sd':>13s} {'sim sd':>13s} "
          f"{'pred corr':>9s} {'sim corr':>8s}")
    for g, name in enumerate(c.names):
        for k in (1, 13, 30, 60):
            pm, sm = c.predicted_mean[g, k - 1], c.simulated_mean[g, k - 1]
            pc, sc = c.predicted_cov[g, k - 1], c.simulated_cov[g, k - 1]
            psd, ssd = np.sqrt(np.diag(pc)), np.sqrt(np.diag(sc))
            print(f"{name:11s} {k:3d} ({pm[0]:7.3f},{pm[1]:7.3f}) ({sm[0]:7.3f},{sm[1]:7.3f}) "
                  f"({psd[0]:5.3f},{psd[1]:5.3f}) ({ssd[0]:5.3f},{ssd[1]:5.3f}) "
                  f"{pc[0, 1] / psd.prod():9.4f} {sc[0, 1] / ssd.prod():8.4f}")
    ok = c.z_mean < 4.5 and c.z_cov < 4.5
    print(f"max |z|: mean {c.z_mean:.2f}, covariance {c.z_cov:.2f} (margin 4.5)  {'PASS' if ok else 'FAIL'}")
    rep_eps = max(2, episodes // 10)
    r = obstacle_moments(gym.make(OBSTACLES, scene=_replicated(100), terminate_on_violation=False), rep_eps, 60)
    rep_ok = r.z_mean < 4.5 and r.z_cov < 4.5
    print(f"100 copies per model, {rep_eps} episodes: {rep_eps * 60 * 300:,} obstacle steps, n = {r.n[0]}; "
          f"max |z|: mean {r.z_mean:.2f}, covariance {r.z_cov:.2f}  {'PASS' if rep_ok else 'FAIL'}")
    w = obstacle_moments(gym.make(OBSTACLES, contacts=True, terminate_on_violation=False), max(2, episodes // 10), 60)
    print(f"contacts=True (walls, outside the model), {max(2, episodes // 10)} episodes: max |z| mean "
          f"{w.z_mean:.1f}, covariance {w.z_cov:.1f} (expected far above 4.5)")
    return ok and rep_ok


def shielded_episode(episodes: int) -> None:
    from safety_filters import ShieldWrapper

    env = ShieldWrapper(gym.make(OBSTACLES), alpha=0.8)
    rng = np.random.default_rng(0)
    walls, env_s = [], []
    for ep in range(episodes):
        env.reset(seed=ep)
        t0 = time.perf_counter()
        while True:
            _, _, term, trunc, _ = env.step(rng.uniform(-2.0, 2.0, 2))
            if term or trunc:
                break
        walls.append(time.perf_counter() - t0)
    raw = gym.make(OBSTACLES).unwrapped
    for ep in range(episodes):
        raw.reset(seed=ep)
        t0 = time.perf_counter()
        for _ in range(raw.horizon):
            _, _, term, _, _ = raw.step(rng.uniform(-2.0, 2.0, 2))
            if term:
                break
        env_s.append(time.perf_counter() - t0)
    med = statistics.median(walls)
    print(f"\nShielded StochasticObstacles-v0 episode (chance-open obstacle shield, random proposals, "
          f"{episodes} episodes): median {med:.3f} s per episode (target <= 1 s: "
          f"{'yes' if med <= 1.0 else 'NO'}); the unshielded env alone: median {statistics.median(env_s) * 1e3:.1f} ms")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20_000, help="steps per throughput run (default 20000)")
    parser.add_argument("--repeats", type=int, default=3, help="throughput runs per env (default 3)")
    parser.add_argument("--ids", nargs="*", default=list(ENV_IDS), help="env ids (default: all)")
    parser.add_argument("--moment-episodes", type=int, default=1000, help="model = env episodes (default 1000)")
    parser.add_argument("--shield-episodes", type=int, default=5, help="shielded episodes timed (default 5)")
    parser.add_argument("--skip-moments", action="store_true")
    parser.add_argument("--skip-shield", action="store_true")
    args = parser.parse_args(argv)
    if args.steps < 1 or args.repeats < 1 or args.moment_episodes < 2 or args.shield_episodes < 1:
        parser.error("--steps, --repeats, --shield-episodes must be positive and --moment-episodes >= 2")
    ok = throughput(args.ids, args.steps, args.repeats)
    if not args.skip_moments:
        ok &= model_equals_env(args.moment_episodes)
    if not args.skip_shield:
        shielded_episode(args.shield_episodes)
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
