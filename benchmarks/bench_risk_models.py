"""Risk models ([N]): how tight each certificate is, and the shields on non-Gaussian noise.

Usage::

    python benchmarks/bench_risk_models.py                    # both tables
    python benchmarks/bench_risk_models.py --episodes 500     # fewer closed-loop episodes
    python benchmarks/bench_risk_models.py --tightness-only

**Tightness.** For each problem (CWH at its standard x0 and at 0.3× the noise, from the
standard x0 and the mean over the env's default starts; the integrator chain, dim 2; the
anesthesia model) and each risk model, the chance-open plan optimised for that model's bound
(``sreach_point(..., "chance-open", risk_model=)``), its certificate, and the Monte Carlo
safety of that same open-loop plan under Gaussian, Laplace, uniform and Student-t(5) noise
of the same mean and covariance (``moment_matched``; 20 000 samples, seeded). Also the bounds
of the Gaussian-optimal plan itself (what the issue measured: "not optimised for the bound").
Every certificate of a distribution-free model must lie at or below every column's Monte
Carlo (up to its sampling error); the Gaussian one only below the Gaussian column.

**Closed loop.** The default shield of each env with a non-Gaussian ``disturbance=``
(chance-open with the moment model), random and facet-pushing proposals: violation rate with
its 95 % Clopper–Pearson interval against the claimed risk (1 − mean reset certificate),
interventions per step, and the shielded step's cost next to the same env with its Gaussian
law and the Gaussian shield (same run).
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np
from tqdm import tqdm

import sreach_gym  # noqa: F401
from agents.policies import adversarial_policy, random_policy
from safety_filters.reach import sreach_point
from safety_filters.reach.chance import boole_risk
from safety_filters.shields.registry import default_starts
from safety_filters.wrappers import ShieldWrapper
from sreach_gym.models import binomial_interval, moment_matched, simulate

LAWS = ("gaussian", "laplace", "uniform", "student-t")
MODELS = ("gaussian", "unimodal", "moment")


def _problem(env_id, **kw):
    env = gym.make(env_id, **kw)
    return env, env.unwrapped.problem


def tightness(n_mc: int, seed: int) -> None:
    cases = [
        ("CWH, standard noise", "sreach_gym/CwhRendezvous-v0", {}),
        ("CWH, 0.3x noise", "sreach_gym/CwhRendezvous-v0", {"noise_scale": 0.3}),
        ("chain dim 2", "sreach_gym/ChainOfIntegrators-v0", {"dim": 2}),
        ("anesthesia", "sreach_gym/Anesthesia-v0", {}),
    ]
    print(f"Tightness: chance-open plans optimised for each bound; Monte Carlo ({n_mc} samples) of the same plan")
    head = f"{'problem':22s} {'start':8s} {'plan for':9s} {'gauss':>7s} {'unimod':>7s} {'moment':>7s}  " + \
        "  ".join(f"{'MC ' + law:>12s}" for law in LAWS)
    print(head)
    for label, env_id, kw in cases:
        env, P = _problem(env_id, **kw)
        g = P.system.disturbance
        laws = {law: P.with_disturbance(moment_matched(law, g.mean, g.cov)) for law in LAWS}
        starts = {"x0": np.asarray(P.tube[0].chebyshev_center()[0])}
        if env_id.endswith("CwhRendezvous-v0"):  # the standard x0 (§5.8.2) and the env's starts
            starts = {"x0": np.array([-0.75, -0.75, 0.0, 0.0]), "default": default_starts(env, 8)}
        for sname, X in starts.items():
            X = np.atleast_2d(X)
            for plan_for in MODELS:
                bounds = {m: [] for m in MODELS}
                mc = {law: [] for law in LAWS}
                for x0 in X:
                    # (planned on the Gaussian problem: the bounds use the moments only)
                    r = sreach_point(P, x0, "chance-open", risk_model=plan_for)
                    for m in MODELS:  # the same plan's bound under each model
                        bounds[m].append(boole_risk(P, x0, r.controller.d, risk_model=m).certificate)
                    for law, Q in laws.items():
                        sim = simulate(Q.system, x0, Q.horizon, r.controller, n_samples=n_mc, rng=seed, tube=Q.tube)
                        mc[law].append(sim.probability)
                row = f"{label:22s} {sname:8s} {plan_for:9s} " + " ".join(f"{np.mean(bounds[m]):7.4f}" for m in MODELS)
                row += "  " + "  ".join(f"{np.mean(mc[law]):12.4f}" for law in LAWS)
                print(row, flush=True)


def closed_loop(episodes: int, seed: int) -> None:
    def cwh(law):
        g = gym.make("sreach_gym/CwhRendezvous-v0", noise_scale=0.3).unwrapped.problem.system.disturbance
        kw = {} if law == "gaussian" else {"disturbance": moment_matched(law, g.mean, g.cov)}
        return gym.make("sreach_gym/CwhRendezvous-v0", noise_scale=0.3, **kw)

    def chain(law):
        g = gym.make("sreach_gym/ChainOfIntegrators-v0", dim=2, noise_scale=0.3).unwrapped.problem.system.disturbance
        kw = {} if law == "gaussian" else {"disturbance": moment_matched(law, g.mean, g.cov)}
        return gym.make("sreach_gym/ChainOfIntegrators-v0", dim=2, noise_scale=0.3, **kw)

    cases = [("CWH 0.3x", cwh, 0.7), ("chain dim 2, 0.3x", chain, 0.5)]
    pols = {"random": random_policy, "facet-push": adversarial_policy}
    print(f"\nClosed loop: the default shield, {episodes} episodes per row (violation = leaving the tube)")
    print(f"{'env':18s} {'law':10s} {'risk model':10s} {'policy':11s} {'viol':>7s} {'95% CP':>17s} {'claim':>7s} "
          f"{'interv.':>8s} {'bare us':>8s} {'shielded us':>11s} {'x bare':>7s} ok")
    for label, make, alpha in cases:
        for law in ("gaussian", "laplace", "student-t"):
            for pname, pol in pols.items():
                env = ShieldWrapper(make(law), alpha=alpha)
                bare = make(law)
                rng = np.random.default_rng(seed)
                viol = steps = ints = 0
                certs, t_sh, t_bare = [], [], []
                model = None
                for ep in tqdm(range(episodes), desc=f"{label} {law} {pname}", leave=False):
                    _, info = env.reset(seed=seed * 100003 + ep)
                    model = info["shield/risk_model"]
                    certs.append(info["shield/reset_certificate"])
                    done = False
                    while not done:
                        a = pol(env, rng)
                        t0 = time.perf_counter()
                        _, _, term, trunc, info = env.step(a)
                        t_sh.append(time.perf_counter() - t0)
                        steps += 1
                        ints += int(info["shield/intervened"])
                        done = term or trunc
                    viol += int(info["violated"])
                    bare.reset(seed=seed * 100003 + ep)
                    done = False
                    while not done:  # the bare env step with the executed-like action, for its cost
                        t0 = time.perf_counter()
                        _, _, term, trunc, _ = bare.step(bare.action_space.sample())
                        t_bare.append(time.perf_counter() - t0)
                        done = term or trunc
                lo, hi = binomial_interval(viol, episodes)
                claim = 1.0 - float(np.mean(certs))
                ok = "PASS" if lo <= claim + 1e-12 else "FAIL"
                mb, ms = 1e6 * np.median(t_bare), 1e6 * np.median(t_sh)
                print(f"{label:18s} {law:10s} {model:10s} {pname:11s} {viol / episodes:7.4f} [{lo:.4f}, {hi:.4f}] "
                      f"{claim:7.4f} {ints / max(steps, 1):8.3f} {mb:8.1f} {ms:11.1f} {ms / mb:7.1f} {ok}", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=2000)
    ap.add_argument("--mc", type=int, default=20000)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--tightness-only", action="store_true")
    ap.add_argument("--closed-loop-only", action="store_true")
    args = ap.parse_args()
    if not args.closed_loop_only:
        tightness(args.mc, args.seed)
    if not args.tightness_only:
        closed_loop(args.episodes, args.seed)


if __name__ == "__main__":
    main()
