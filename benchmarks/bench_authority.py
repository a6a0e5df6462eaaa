"""Shield authority and coverage benchmark (issues [H] and [I]): how often the default shield
overrides a near-certified agent, at which violation rate, and what the default shield of each
env certifies from its default starts.

Usage::

    python benchmarks/bench_authority.py                 # everything
    python benchmarks/bench_authority.py --episodes 300 --dubins-episodes 100   # quicker

Tables
------
1. *Authority*: the policy proposing the shield plan's own input plus Gaussian noise of s.d.
   2 % / 10 % of the half-width of U (``agents.policies.noisy_plan_follower``), default shield
   (``ShieldWrapper(env)``: method chosen per env, ``reset_budget="alpha"``): fraction of
   steps overridden (``shield/intervened``), violation rate with its 95 % Clopper–Pearson
   interval against the certified risk 1 − mean reset certificate, median shield ms/step.
   Targets: CWH ≤ 5 % at 2 %, ≤ 25 % at 10 %; ChainOfIntegrators ≤ 5 % at 10 %.
2. *Default shields*: per env, the method ``ShieldWrapper`` picks, the certificate of the reset
   plan itself (``1 − shield/plan_risk``, what the start allows) from the tube centre (the
   obstacle env: its first seeded start) and over the default starts (mean, min), the one-time
   synthesis, reset and step times.
3. *Dubins (N = 50) soundness*: the default (fixed-gain affine) shield against facet-push,
   bang-bang and follow-then-push, ``--dubins-episodes`` each: PASS when the violation rate's
   CP lower end is ≤ 1 − mean certificate.
Timings are medians on this (shared, 2-core) machine.
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np
from tqdm.auto import tqdm

import sreach_gym  # noqa: F401
from safety_filters import ShieldWrapper
from sreach_gym.models import binomial_interval

from agents.policies import (adversarial_policy, bang_bang_policy, follow_then_push_policy,
                             noisy_plan_follower)

ENVS = {
    "CwhRendezvous-v0": {},
    "ChainOfIntegrators-v0": {"dim": 2},
    "Anesthesia-v0": {},
    "DubinsTube-v0": {},
}
#: the default-shield table also covers the obstacle env (its plan certificate from the starts)
DEFAULT_TABLE_ENVS = {**ENVS, "StochasticObstacles-v0": {}}


def run(env, policy, episodes, seed, desc):
    rng = np.random.default_rng(seed)
    viol = steps = ints = 0
    certs, ms = [], []
    for ep in tqdm(range(episodes), desc=desc, leave=False):
        _, info = env.reset(seed=seed * 100003 + ep)
        certs.append(info["shield/reset_certificate"])
        done = False
        while not done:
            _, _, term, trunc, info = env.step(policy(env, rng))
            steps += 1
            ints += int(info["shield/intervened"])
            ms.append(info["shield/solve_ms"] + info["shield/observe_ms"])
            done = term or trunc
        viol += int(info.get("violated", not info["in_tube"]))
    lo, hi = binomial_interval(viol, episodes)
    return dict(viol=viol, episodes=episodes, lo=lo, hi=hi, risk=1.0 - float(np.mean(certs)),
                overridden=ints / max(steps, 1), ms=float(np.median(ms)), steps=steps)


def authority(episodes):
    print("\n1. Authority: noisy plan follower, default shield (reset_budget='alpha')")
    print(f"{'env':24s} {'noise':>6s} {'overridden':>10s} {'target':>7s} {'viol':>7s} {'95% CP':>17s} "
          f"{'cert. risk':>10s} {'ms med':>7s}")
    for env_id, noise, target in (("CwhRendezvous-v0", 0.02, 0.05), ("CwhRendezvous-v0", 0.10, 0.25),
                                  ("ChainOfIntegrators-v0", 0.10, 0.05)):
        env = ShieldWrapper(gym.make(f"sreach_gym/{env_id}", **ENVS[env_id]))
        r = run(env, noisy_plan_follower(noise), episodes, 11, f"{env_id} {noise:.0%}")
        print(f"{env_id:24s} {noise:6.0%} {r['overridden']:10.3f} {target:7.2f} {r['viol'] / r['episodes']:7.4f} "
              f"[{r['lo']:.4f}, {r['hi']:.4f}] {r['risk']:10.4f} {r['ms']:7.2f}", flush=True)


def default_shields(n_starts):
    print("\n2. Default shields: method picked per env; certificate of the reset plan (1 - plan risk)")
    print(f"{'env':24s} {'method':14s} {'centre':>7s} {'mean':>7s} {'min':>7s} {'synth s':>8s} {'reset ms':>9s} "
          f"{'step ms':>8s}")
    for env_id, kw in DEFAULT_TABLE_ENVS.items():
        t0 = time.perf_counter()
        env = ShieldWrapper(gym.make(f"sreach_gym/{env_id}", **kw))
        sh = env.shield
        synth = 0.0
        if hasattr(sh, "fixed_gain") and sh.gain == "fixed":
            t1 = time.perf_counter()
            sh.fixed_gain()
            synth = time.perf_counter() - t1
        if hasattr(env.unwrapped, "obstacle_states"):  # the plan also depends on the obstacles
            centre = env.reset(seed=0)[1]  # the default start of the robot, obstacles drawn
        else:
            centre = sh.reset(env.unwrapped.problem.tube[0].chebyshev_center()[0])
        certs, resets, steps = [], [], []
        rng = np.random.default_rng(0)
        for ep in range(n_starts):
            t1 = time.perf_counter()
            _, info = env.reset(seed=ep)
            resets.append(time.perf_counter() - t1)
            certs.append(1.0 - info["shield/plan_risk"])
            done = False
            while not done:
                _, _, term, trunc, info = env.step(adversarial_policy(env, rng))
                steps.append(info["shield/solve_ms"] + info["shield/observe_ms"])
                done = term or trunc
        print(f"{env_id:24s} {sh.method:14s} {1 - centre['shield/plan_risk']:7.4f} {np.mean(certs):7.4f} "
              f"{np.min(certs):7.4f} {synth:8.2f} {1e3 * np.median(resets[1:] or resets):9.1f} "
              f"{np.median(steps):8.2f}   (wrapper built in {time.perf_counter() - t0:.1f} s)", flush=True)


DUBINS_POLICIES = {"facet-push": adversarial_policy, "bang-bang": bang_bang_policy,
                   "follow-then-push": follow_then_push_policy}


def dubins_soundness(episodes, only=None):
    print(f"\n3. DubinsTube-v0 (N = 50), default shield, {episodes} episodes per policy")
    print(f"{'policy':18s} {'viol':>7s} {'95% CP':>17s} {'cert. risk':>10s} {'overridden':>10s} {'ms med':>7s} ok")
    env = ShieldWrapper(gym.make("sreach_gym/DubinsTube-v0"))
    for name, pol in DUBINS_POLICIES.items():
        if only and name not in only:
            continue
        r = run(env, pol, episodes, 23, f"Dubins {name}")
        ok = r["lo"] <= r["risk"] + 1e-12
        print(f"{name:18s} {r['viol'] / episodes:7.4f} [{r['lo']:.4f}, {r['hi']:.4f}] {r['risk']:10.4f} "
              f"{r['overridden']:10.3f} {r['ms']:7.2f} {'PASS' if ok else 'FAIL'}", flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--dubins-episodes", type=int, default=1000)
    ap.add_argument("--starts", type=int, default=20)
    ap.add_argument("--only", nargs="*", choices=["authority", "default", *DUBINS_POLICIES],
                    help="run only these tables / Dubins policies (to split the work over processes)")
    args = ap.parse_args()
    only = set(args.only or [])
    if not only or "authority" in only:
        authority(args.episodes)
    if not only or "default" in only:
        default_shields(args.starts)
    pols = only & set(DUBINS_POLICIES)
    if args.dubins_episodes > 0 and (not only or pols):
        dubins_soundness(args.dubins_episodes, pols or None)


if __name__ == "__main__":
    main()
