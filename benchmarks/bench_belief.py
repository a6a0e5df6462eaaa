"""The belief shield ([N] item 3): noisy measurements y = C x + v, certified from the Kalman belief.

Usage::

    python benchmarks/bench_belief.py                  # 2000 episodes per row
    python benchmarks/bench_belief.py --episodes 500

For CWH (position s.d. 5 m, velocity 5 cm/s, i.e. half and a quarter of one step's process
noise) and the integrator chain (dim 2, s.d. 0.05 per coordinate, half its process noise) with
``observation_noise=``, random proposals and proposals pushing toward the nearest facet *as
seen from the measurement* (``agents.policies.adversarial_policy``), three shields:

* **belief** — the default ``ShieldWrapper`` of the noisy env (chance-open with the env's
  measurement model: fed y_t and the prior, certifies from N(x̂_t, P_t));
* **naive** — the exact-state chance-open shield fed y_t as if it were x_t (what one would do
  without the belief): its claim is not a guarantee, and the table shows by how much it misses;
* **exact state** — the exact-state shield on the same env without observation noise (same
  seeds): the reference for cost and authority.

Columns: violation rate with its 95 % Clopper–Pearson interval, the claimed risk (mean b_0),
PASS when the CP lower end is ≤ the claim, interventions per step, the reset's and a step's
(filter + observe) median time. Episodes end at the first exit (the env's default).
"""

from __future__ import annotations

import argparse
import time
import warnings

import gymnasium as gym
import numpy as np
from tqdm import tqdm

import sreach_gym  # noqa: F401
from agents.policies import adversarial_policy, random_policy
from safety_filters.shields import ChanceOpenShield
from safety_filters.wrappers import ShieldWrapper
from sreach_gym.models import binomial_interval

CASES = [  # (label, env id, env kwargs, observation noise, alpha)
    ("CWH", "sreach_gym/CwhRendezvous-v0", {}, [0.005, 0.005, 5e-5, 5e-5], 0.8),
    ("chain dim 2", "sreach_gym/ChainOfIntegrators-v0", {"dim": 2}, 0.05, 0.8),
]
POLICIES = {"random": random_policy, "facet-push (seen from y)": adversarial_policy}


class _Naive:
    """The exact-state shield fed the measurement as the state, with ShieldWrapper's interface
    for the policies (``get_wrapper_attr("shield")``)."""

    def __init__(self, env, alpha):
        self.env, self.unwrapped, self.action_space = env, env.unwrapped, env.action_space
        self.shield = ChanceOpenShield(env.unwrapped.problem, alpha)

    def get_wrapper_attr(self, name):
        return getattr(self, name)

    def reset(self, seed):
        self.env.reset(seed=seed)
        return self.shield.reset(self.unwrapped.measurement)

    def step(self, a):
        u, info = self.shield.filter(a)
        _, _, term, trunc, env_info = self.env.step(u)
        info.update(env_info)
        info.update(self.shield.observe(self.unwrapped.measurement))
        return term or trunc, info


class _Wrapped:
    def __init__(self, env, alpha):
        self.w = ShieldWrapper(env, alpha=alpha)
        self.unwrapped, self.action_space = self.w.unwrapped, self.w.action_space

    def get_wrapper_attr(self, name):
        return self.w.get_wrapper_attr(name)

    def reset(self, seed):
        return self.w.reset(seed=seed)[1]

    def step(self, a):
        _, _, term, trunc, info = self.w.step(a)
        return term or trunc, info


def run(driver, policy, episodes: int, seed: int = 7):
    rng = np.random.default_rng(seed)
    viol, claims, interv, steps, reset_ms, step_ms = 0, [], 0, 0, [], []
    for ep in range(episodes):
        info = driver.reset(seed * 100003 + ep)
        claims.append(info["shield/budget"])
        if ep:  # the first episode builds the models
            reset_ms.append(info["shield/solve_ms"])
        done = False
        while not done:
            done, info = driver.step(policy(driver, rng))
            interv += int(info["shield/intervened"])
            steps += 1
            if ep:
                step_ms.append(info["shield/solve_ms"] + info["shield/observe_ms"])
        viol += int(info["violated"])
    lo, hi = binomial_interval(viol, episodes, confidence=0.95)
    claim = float(np.mean(claims))
    return dict(rate=viol / episodes, lo=lo, hi=hi, claim=claim, ok=lo <= claim, interv=interv / steps,
                reset_ms=float(np.median(reset_ms)), step_us=1e3 * float(np.median(step_ms)))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=2000)
    args = ap.parse_args(argv)
    warnings.simplefilter("ignore")
    head = (f"{'env':12s} {'policy':25s} {'shield':12s} {'violation [95% CP]':>24s} {'claim':>6s} {'':5s} "
            f"{'interv/step':>11s} {'reset ms':>8s} {'step us':>8s}")
    print(head + "\n" + "-" * len(head))
    todo = [(c, p, s) for c in CASES for p in POLICIES for s in ("belief", "naive", "exact state")]
    for (label, env_id, kw, noise, alpha), pname, sname in tqdm(todo, desc="rows", leave=False):
        if sname == "exact state":
            driver = _Wrapped(gym.make(env_id, **kw), alpha)
        else:
            env = gym.make(env_id, observation_noise=noise, **kw)
            driver = _Wrapped(env, alpha) if sname == "belief" else _Naive(env, alpha)
        t0 = time.perf_counter()
        r = run(driver, POLICIES[pname], args.episodes)
        tqdm.write(f"{label:12s} {pname:25s} {sname:12s} {r['rate']:8.4f} [{r['lo']:.4f}, {r['hi']:.4f}] "
                   f"{r['claim']:6.3f} {'PASS' if r['ok'] else 'FAIL':5s} {r['interv']:11.2f} {r['reset_ms']:8.3f} "
                   f"{r['step_us']:8.1f}   ({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
