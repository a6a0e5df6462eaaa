"""Shield benchmark: ms/step, steps/s, cvxpy re-solve ratio, and the Monte Carlo soundness table.

Usage::

    python benchmarks/bench_shields.py                       # everything (long: Dubins N = 50)
    python benchmarks/bench_shields.py --timing-only
    python benchmarks/bench_shields.py --episodes 2000 --dubins-episodes 300 --skip-affine-soundness

Timing: ``info["shield/solve_ms"] + info["shield/observe_ms"]`` per step (the whole shield:
solves, exact risk checks, bookkeeping; the env step itself excluded), uniformly random
proposals, models already built (first episode discarded). steps/s counts the shielded env
step (env + shield). The cvxpy column re-solves the *same* projection step (same x_t, budget,
proposal, same LP data) with a freshly built ``cvxpy.Problem`` (true weighted L2 norm,
Clarabel; the ratio is cvxpy time / shield step time). Targets (issue 7): chance-open CWH
≤ 1 ms median and ≥ 5× faster than cvxpy; chance-affine CWH ≤ 20 ms; chance-open Dubins
(N = 50) ≤ 10 ms. Timings are indicative (shared 2-core machine).

Soundness: for each env and policy (random, constant = upper corner of U, adversarial =
push toward the nearest facet of T_{t+1}), the empirical violation rate with its 95 %
Clopper–Pearson interval against 1 − mean reset certificate; PASS when the interval's lower
end is ≤ the certified risk.
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np
from tqdm import tqdm

import sreach_gym  # noqa: F401
from safety_filters import ShieldWrapper
from sreach_gym.models import binomial_interval

from agents.policies import ADVERSARIAL_POLICIES, STRESS_POLICIES
from agents.policies import random_policy

#: every reference agent: random, constant, facet-push, follow-then-push, corner-hopping, bang-bang
POLICIES = {**{k: v for k, v in STRESS_POLICIES.items() if k != "adversarial"}, **ADVERSARIAL_POLICIES}


def run(env, policy, episodes, seed, record=None):
    rng = np.random.default_rng(seed)
    lo, hi = env.action_space.low.astype(float), env.action_space.high.astype(float)
    viol, certs, ms, n_int, steps, bad = 0, [], [], 0, 0, 0
    t_env = 0.0
    for ep in range(episodes):
        _, info = env.reset(seed=seed * 100003 + ep)
        certs.append(info["shield/reset_certificate"])
        done = False
        while not done:
            a = policy(env, rng)
            x_before, t_before = env.unwrapped.state, env.unwrapped.t
            t0 = time.perf_counter()
            _, _, term, trunc, info = env.step(a)
            t_env += time.perf_counter() - t0
            u = info["shield/executed_action"]
            bad += int(not (np.all(np.isfinite(u)) and np.all(u >= lo) and np.all(u <= hi)))
            ms.append(info["shield/solve_ms"] + info["shield/observe_ms"])
            n_int += info["shield/intervened"]
            steps += 1
            if record is not None and info["shield/status"] == "projected" and len(record) < 30:
                record.append((t_before, x_before, np.clip(info["shield/proposed_action"], lo, hi),
                               info["shield/step_budget"]))
            done = term or trunc
        viol += int(info.get("violated", not info["in_tube"]))
    return dict(viol=viol, episodes=episodes, cert=float(np.mean(certs)), ms=np.array(ms), steps=steps,
                interventions=n_int, out_of_U=bad, steps_per_s=steps / max(t_env, 1e-12))


def cvxpy_resolve_ms(problem, shield, samples):
    """Median ms of re-solving recorded projection steps with freshly built cvxpy problems."""
    import cvxpy as cp

    ts = []
    for t, x, r, b in samples:
        t0 = time.perf_counter()
        B = shield.step_lp(t).lp  # the shield's own ChanceLP of step t
        v = cp.Variable(B.n_cols)
        ub = np.array(B.row_upper)
        ub[B.rows_chance] = B.chance_upper(shield.data(t).GA @ x)
        ub[B.row_budget] = b
        cons = []
        fin = np.isfinite(ub)
        cons.append(B.A[fin] @ v <= ub[fin])
        eq = np.isfinite(B.row_lower) & (B.row_lower == ub)
        if np.any(eq):
            cons.append(B.A[eq] @ v >= B.row_lower[eq])
        lo_c, hi_c = B.col_lower, B.col_upper
        il, iu = np.flatnonzero(np.isfinite(lo_c)), np.flatnonzero(np.isfinite(hi_c))
        cons += [v[il] >= lo_c[il], v[iu] <= hi_c[iu]]
        u0 = v[B.cols_d.start:B.cols_d.start + shield.m]
        obj = cp.norm(cp.multiply(np.sqrt(shield.weights), u0 - r), 2) + 1e-6 * (B.risk_cost @ v)
        prob = cp.Problem(cp.Minimize(obj), cons)
        try:
            prob.solve(solver=cp.CLARABEL)
        except Exception:
            pass
        ts.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(ts)) if ts else float("nan")


def timing(env_id, method, episodes, kw=None, cvx=False, reset_budget="alpha"):
    env = ShieldWrapper(gym.make(env_id, **(kw or {})), method=method, reset_budget=reset_budget)
    run(env, random_policy, 1, seed=99)  # build the per-step models
    rec = []
    res = run(env, random_policy, episodes, seed=5, record=rec)
    ms = res["ms"]
    row = dict(env=env_id.split("/")[1] + (f" N={kw['horizon']}" if kw and "horizon" in kw else ""),
               method=method, median=float(np.median(ms)), p95=float(np.percentile(ms, 95)),
               sps=res["steps_per_s"], steps=res["steps"], cvx=float("nan"))
    if cvx and rec:
        row["cvx"] = cvxpy_resolve_ms(env.unwrapped.problem, env.shield, rec)
    return row


def _pd(x, X, t, rng):
    return np.clip(0.5 * (np.array([40.0, 35.0]) - x[:2]) - 1.0 * x[2:], -2.0, 2.0)


def _chase(x, X, t, rng):
    d = X[np.argmin(np.linalg.norm(X[:, :2] - x[:2], axis=1)), :2] - x[:2]
    return 2.0 * d / max(np.linalg.norm(d), 1e-9)


def _rand(x, X, t, rng):
    return rng.uniform(-2.0, 2.0, 2)


OBSTACLE_POLICIES = {"pd-to-goal": _pd, "chase": _chase, "random": _rand}


def timing_obstacles(episodes):
    env = ShieldWrapper(gym.make("sreach_gym/StochasticObstacles-v0"), reset_budget="alpha")
    base = env.unwrapped
    rng = np.random.default_rng(0)
    ms, t_env, steps = [], 0.0, 0
    for ep in range(episodes):
        env.reset(seed=ep)
        done = False
        while not done:
            a = _pd(base.state, base.obstacle_states, base.t, rng)
            t0 = time.perf_counter()
            _, _, term, trunc, info = env.step(a)
            t_env += time.perf_counter() - t0
            ms.append(info["shield/solve_ms"] + info["shield/observe_ms"])
            steps += 1
            done = term or trunc
    ms = np.array(ms)
    return dict(median=float(np.median(ms)), p95=float(np.percentile(ms, 95)), sps=steps / t_env)


def obstacle_soundness(episodes, reset_budget, contact_episodes=None, model_episodes=None, policies=None):
    """The default scene (model = env: the certificate is about it), the contact-rich scene
    (``contacts=True``: outside the model) and the linear-model MC, side by side."""
    from safety_filters.shields.obstacles import ObstacleShield, simulate_model_exact

    print(f"\nObstacles (N = 60, reset_budget={reset_budget!r}): violation = leaving the tube or touching an obstacle")
    print(f"{'world':16s} {'policy':11s} {'episodes':>8s} {'viol':>7s} {'95% CP':>17s} {'cert. risk':>10s} "
          f"{'contact eps':>11s} {'interv.':>8s} {'ep s':>6s} ok")
    base = gym.make("sreach_gym/StochasticObstacles-v0").unwrapped
    base.reset(seed=0)
    for pname in policies or OBSTACLE_POLICIES:
        pol = OBSTACLE_POLICIES[pname]
        M = episodes if model_episodes is None else model_episodes
        if M > 0:
            sh = ObstacleShield(base.problem, base.obstacle_models, base.safe_separation, 0.8, reset_budget=reset_budget)
            viol, cert, _ = simulate_model_exact(sh, base.state, base.obstacle_states, pol,
                                                 np.random.default_rng(3), episodes=M)
            lo, hi = binomial_interval(viol, M)
            ok = lo <= 1 - cert + 1e-12
            print(f"{'linear model':16s} {pname:11s} {M:8d} {viol / M:7.4f} [{lo:.4f}, {hi:.4f}] "
                  f"{1 - cert:10.4f} {'-':>11s} {'-':>8s} {'-':>6s} {'PASS' if ok else 'FAIL'}", flush=True)
        for world, kw, E in (("pymunk default", {}, episodes),
                             ("pymunk contacts", {"contacts": True}, episodes if contact_episodes is None else contact_episodes)):
            if E <= 0:
                continue
            env = ShieldWrapper(gym.make("sreach_gym/StochasticObstacles-v0", **kw), reset_budget=reset_budget)
            b = env.unwrapped
            rng = np.random.default_rng(4)
            viol = n_c = steps = ints = 0
            certs, secs = [], []
            for ep in tqdm(range(E), desc=f"{world} {pname}", leave=False):
                t0 = time.perf_counter()
                _, info = env.reset(seed=1000 + ep)
                certs.append(info["shield/reset_certificate"])
                done, had = False, False
                while not done:
                    _, _, term, trunc, info = env.step(pol(b.state, b.obstacle_states, b.t, rng))
                    had = had or bool(np.any(info["obstacle_contact"]))
                    steps += 1
                    ints += int(info["shield/intervened"])
                    done = term or trunc
                secs.append(time.perf_counter() - t0)
                viol += int(info["violated"])
                n_c += had
            lo, hi = binomial_interval(viol, E)
            cert = float(np.mean(certs))
            verdict = ("PASS" if lo <= 1 - cert + 1e-12 else "FAIL") if not kw else \
                ("(outside the model)" if lo > 1 - cert else "within")
            print(f"{world:16s} {pname:11s} {E:8d} {viol / E:7.4f} [{lo:.4f}, {hi:.4f}] "
                  f"{1 - cert:10.4f} {n_c:11d} {ints / max(steps, 1):8.3f} {np.median(secs):6.2f} {verdict}",
                  flush=True)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--episodes", type=int, default=2000)
    ap.add_argument("--dubins-episodes", type=int, default=2000)
    ap.add_argument("--affine-episodes", type=int, default=2000)
    ap.add_argument("--timing-episodes", type=int, default=200)
    ap.add_argument("--timing-only", action="store_true")
    ap.add_argument("--soundness-only", action="store_true")
    ap.add_argument("--skip-affine-soundness", action="store_true")
    ap.add_argument("--reset-budget", default="both", choices=["plan", "alpha", "both"])
    ap.add_argument("--obstacle-episodes", type=int, default=300)
    ap.add_argument("--obstacle-contact-episodes", type=int, default=None,
                    help="episodes on the contact-rich scene (default: --obstacle-episodes)")
    ap.add_argument("--obstacle-policies", nargs="*", choices=list(OBSTACLE_POLICIES),
                    help="obstacle policies, in this order (default: all)")
    ap.add_argument("--obstacle-model-episodes", type=int, default=None,
                    help="episodes of the linear-model simulation (default: --obstacle-episodes; 0 skips it)")
    args = ap.parse_args()

    if not args.soundness_only:
        rows = [
            timing("sreach_gym/CwhRendezvous-v0", "chance-open", args.timing_episodes, cvx=True),
            timing("sreach_gym/CwhRendezvous-v0", "chance-affine", max(20, args.timing_episodes // 10)),
            timing("sreach_gym/DubinsTube-v0", "chance-open", max(5, args.timing_episodes // 20)),
        ]
        print("\nTiming (random proposals, reset_budget='alpha' so the shield has slack to project;")
        print("ms/step = shield solve + observe; steps/s = shielded env steps)")
        print(f"{'env':22s} {'method':14s} {'median ms':>10s} {'p95 ms':>8s} {'steps/s':>9s} {'cvxpy ms':>9s} {'ratio':>6s}")
        for r in rows:
            ratio = r["cvx"] / r["median"] if np.isfinite(r["cvx"]) else float("nan")
            print(f"{r['env']:22s} {r['method']:14s} {r['median']:10.3f} {r['p95']:8.3f} {r['sps']:9.0f} "
                  f"{r['cvx']:9.2f} {ratio:6.1f}")
        r = timing_obstacles(max(3, args.timing_episodes // 20))
        print(f"{'StochasticObstacles-v0':22s} {'chance-open':14s} {r['median']:10.3f} {r['p95']:8.3f} {r['sps']:9.0f} "
              f"{'nan':>9s} {'nan':>6s}")
    if args.timing_only:
        return
    if args.obstacle_episodes > 0:
        obstacle_soundness(args.obstacle_episodes, "alpha", args.obstacle_contact_episodes,
                           args.obstacle_model_episodes, args.obstacle_policies)
    cases = [
        ("sreach_gym/CwhRendezvous-v0", {}, "chance-open", args.episodes),
        ("sreach_gym/Anesthesia-v0", {}, "chance-open", args.episodes),
        ("sreach_gym/ChainOfIntegrators-v0", {"dim": 2}, "chance-open", args.episodes),
        ("sreach_gym/DubinsTube-v0", {"horizon": 8, "max_episode_steps": 8}, "chance-open", args.dubins_episodes),
    ]
    if not args.skip_affine_soundness:
        cases += [
            ("sreach_gym/ChainOfIntegrators-v0", {"dim": 2}, "chance-affine", args.affine_episodes),
            ("sreach_gym/CwhRendezvous-v0", {}, "chance-affine", args.affine_episodes),
        ]
    budgets = ("alpha", "plan") if args.reset_budget == "both" else (args.reset_budget,)
    for budget in budgets:
        print(f"\nSoundness (reset_budget={budget!r}): violation rate vs certified risk 1 - mean reset certificate")
        print(f"{'env':22s} {'method':14s} {'policy':16s} {'episodes':>8s} {'viol':>7s} {'95% CP':>17s} "
              f"{'cert. risk':>10s} {'interv.':>8s} {'ms med':>7s} {'outU':>4s} ok")
        for env_id, kw, method, E in cases:
            for pname, pol in POLICIES.items():
                if E <= 0:
                    continue
                env = ShieldWrapper(gym.make(env_id, **kw), method=method, reset_budget=budget)
                res = run(env, pol, E, seed=17)
                lo, hi = binomial_interval(res["viol"], E)
                risk = 1.0 - res["cert"]
                ok = lo <= risk + 1e-12 and res["out_of_U"] == 0
                print(f"{env_id.split('/')[1]:22s} {method:14s} {pname:16s} {E:8d} {res['viol'] / E:7.4f} "
                      f"[{lo:.4f}, {hi:.4f}] {risk:10.4f} {res['interventions'] / res['steps']:8.3f} "
                      f"{np.median(res['ms']):7.2f} {res['out_of_U']:4d} {'PASS' if ok else 'FAIL'}", flush=True)


if __name__ == "__main__":
    main()
