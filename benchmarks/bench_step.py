"""The shield's step path: per-step cost against the bare env step, old code vs new, same run.

Usage::

    python benchmarks/bench_step.py                          # this checkout only
    python benchmarks/bench_step.py --baseline /tmp/old      # + a worktree of an older commit
    git worktree add /tmp/old d87ef54                         # (how to make one)
    python benchmarks/bench_step.py --profile                 # + where a shielded step's time goes

Each case runs in its own subprocess per code version (``PYTHONPATH`` = that checkout), the
versions alternate for ``--rounds`` rounds (``--paired``: a round's two versions run at the same
time, each pinned to its own CPU, swapped every round, and the per-round old/new ratio of the
shielded step is printed — on a shared VM whose speed drifts by ±25 % between runs, a comparison
that drift moves less; the two CPUs may still share a core, so read the per-round spread too) and the table reports medians over all of a case's
steps (first episode of each round discarded: models built, kernels compiled). Columns:
``bare`` the env step without a shield (µs), ``shielded`` the ShieldWrapper step (µs; env +
shield), ``x bare`` their ratio, ``reset`` the ShieldWrapper reset (µs; the env's reset included), ``interv.`` the
interventions per step, ``accepted`` the share of steps whose proposal passed unchanged,
``direct x`` the median cost of the steps accepted without a solve (the plan's own input, or
the proposal with the previous remainder) as a multiple of the bare step, ``viol bare`` /
``viol sh.`` the episodes that left the tube without / behind the shield (the proposals are the
same policy's), ``forced`` (``--explain``, CWH) the share of overrides where *no* plan with the
proposal as its first input fits the step's budget b_t (the least exact risk over the
remainder, u_t fixed, is above b_t): 1.0 means every override was the budget's, none the
solver's.

Cases (issue [M] targets in brackets): CWH with uniformly random proposals [≤ 5× bare], CWH
with the near-plan agent — the certified plan computed once at reset from x0
(``sreach_point(problem, x0, "chance-open")``) plus Gaussian noise of 2 % of the input box's
half-width, proposed open loop [≤ 5 % of steps overridden; accepted steps ≤ 2× bare], and
with 10 % noise [≤ 20 %], the same with the plan the shield itself certified at the reset
(``shield.plan`` right after ``reset``: the default shield's reset plan is the exact max-safety
plan, another point of CWH's flat valley of least risk than the LP's, and an open-loop agent is
overridden least when the shield's fallback is its own plan — module docstring of
:mod:`safety_filters.shields.chance_open`), CWH with a follower of the shield's own current plan (+ 2 %
noise: the accept path without a solve) [accepted steps ≤ 2× bare], Dubins N = 50 with random
proposals (default affine shield) [≤ 20×], the obstacle scene with the agent that chases the
nearest obstacle [≤ 1.5 ms per shielded step].
"""

from __future__ import annotations

import argparse
import os
import subprocess
from pathlib import Path
from typing import Optional

import numpy as np

import _versions  # (this folder: the shared subprocess machinery)

ROOT = Path(__file__).resolve().parents[1]

CASES = {
    "cwh-random": ("sreach_gym/CwhRendezvous-v0", {}, "random", 300),
    "cwh-near-plan-2%": ("sreach_gym/CwhRendezvous-v0", {}, "near-plan:0.02", 300),
    "cwh-near-plan-10%": ("sreach_gym/CwhRendezvous-v0", {}, "near-plan:0.10", 300),
    "cwh-shield-plan-2%": ("sreach_gym/CwhRendezvous-v0", {}, "shield-plan:0.02", 300),
    "cwh-shield-plan-10%": ("sreach_gym/CwhRendezvous-v0", {}, "shield-plan:0.10", 300),
    "cwh-plan-follower-2%": ("sreach_gym/CwhRendezvous-v0", {}, "follower:0.02", 300),
    "dubins50-random": ("sreach_gym/DubinsTube-v0", {}, "random", 12),
    "obstacles-chase": ("sreach_gym/StochasticObstacles-v0", {}, "chase", 4),
}


def _measure(case: str, episodes: int, seed: int, profile: bool, explain: bool = False) -> dict:
    """Run one case in this process (the code on sys.path) and return its raw timings."""
    import time
    import warnings

    warnings.simplefilter("ignore")
    import gymnasium as gym

    import sreach_gym  # noqa: F401
    from safety_filters import ShieldWrapper
    from safety_filters.reach import sreach_point

    env_id, kw, policy, _ = CASES[case]
    rng = np.random.default_rng(seed)

    def propose(env, plan):
        a = env.action_space
        lo, hi = np.asarray(a.low, float), np.asarray(a.high, float)
        if policy == "random":
            return rng.uniform(lo, hi)
        if policy == "chase":
            base = env.unwrapped
            x, X = base.state, np.asarray(base.obstacle_states, float)
            dv = X[np.argmin(np.linalg.norm(X[:, :2] - x[:2], axis=1)), :2] - x[:2]
            return np.clip(hi.min() * dv / max(np.linalg.norm(dv), 1e-9), lo, hi)
        t, m = env.unwrapped.t, lo.size
        noise = float(policy.split(":")[1])
        if policy.startswith("follower"):  # the shield's own current plan (the box centre bare)
            try:
                plan, t = np.asarray(env.get_wrapper_attr("shield").plan.first_input(), float), 0
            except AttributeError:
                plan, t = 0.5 * (lo + hi), 0
        return plan[t * m:(t + 1) * m] + rng.normal(0.0, noise * 0.5 * (hi - lo))

    own = {}  # the bare env's copy of the default shield (its reset plans)

    def inputs(plan):  # an open-loop plan's input sequence (older code: .U)
        return np.array(plan.free if hasattr(plan, "free") else plan.U, dtype=float)

    def reset_plan(env):
        if policy.startswith("shield-plan"):  # the plan the shield certified at this reset
            try:
                return inputs(env.get_wrapper_attr("shield").plan)
            except AttributeError:  # the bare env: the same plan as the shield's default reset
                from safety_filters.shields import ChanceOpenShield

                sh = own.setdefault(id(env), ChanceOpenShield(env.unwrapped.problem))
                sh.reset(env.unwrapped.state)
                return inputs(sh.plan)
        if not policy.startswith("near-plan"):
            return None
        base = env.unwrapped
        return np.asarray(sreach_point(base.problem, base.state, "chance-open").controller.d, float)

    explain = explain and env_id == "sreach_gym/CwhRendezvous-v0"  # the forced-override check (chance-open rows)

    def admissible(env, a):
        """Whether some plan with first input a (clipped to U) fits the step's budget: the least
        exact risk over the remainder (StepRows.min_risk with u_t fixed; the sublevel set is
        convex) against b_t — an override of such a proposal is the shield's, not the budget's."""
        sh = env.get_wrapper_attr("shield")
        rows = sh.step_rows(sh.t, sh.plan)
        d0 = np.array(sh.plan.free, dtype=float)
        d0[: sh.m] = np.clip(a, sh.u_lo, sh.u_hi)
        _, R = rows.min_risk(rows.offset(sh.x), d0, n_fixed=sh.m)
        return R <= sh.budget

    def run(env, shielded, E):
        steps, resets, interv, acc, statuses, direct = [], [], 0, 0, {}, []
        viol, unforced = 0, 0
        for ep in range(E):
            t0 = time.perf_counter()
            env.reset(seed=1000 + ep)
            resets.append(time.perf_counter() - t0)
            plan = reset_plan(env)
            done = False
            while not done:
                a = propose(env, plan)
                adm = explain and shielded and ep > 0 and admissible(env, a)  # (untimed)
                t0 = time.perf_counter()
                _, _, term, trunc, info = env.step(a)
                dt = time.perf_counter() - t0
                done = term or trunc
                if ep == 0:
                    continue  # warm-up episode: models built, kernels compiled
                steps.append(dt)
                if done:
                    viol += int(bool(info.get("violated", not info.get("in_tube", True))))
                if shielded:
                    unforced += int(bool(info["shield/intervened"]) and adm)
                    interv += int(info["shield/intervened"])
                    st = str(info["shield/status"])
                    statuses[st] = statuses.get(st, 0) + 1
                    acc += int(st in ("accepted", "accepted-plan"))
                    if st == "accepted-plan" or (st == "accepted" and str(info["shield/solver"]) == "exact"):
                        direct.append(dt)  # accepted without a solve (own input / old remainder)
        return {"steps": steps, "resets": resets[1:], "interventions": interv, "accepted": acc,
                "statuses": statuses, "direct": direct, "violations": viol, "episodes": E - 1,
                "unforced": unforced if explain else -1}

    bare = run(gym.make(env_id, **kw), False, max(2, episodes // 3))
    env = ShieldWrapper(gym.make(env_id, **kw))
    if profile:
        import cProfile
        import io
        import pstats

        run(env, True, 1)
        pr = cProfile.Profile()
        pr.enable()
        sh = run(env, True, episodes)
        pr.disable()
        buf = io.StringIO()
        pstats.Stats(pr, stream=buf).sort_stats("tottime").print_stats(14)
        sh["profile"] = buf.getvalue()
    else:
        sh = run(env, True, episodes)
    return {"bare": bare["steps"], "shielded": sh["steps"], "resets": sh["resets"],
            "interventions": sh["interventions"], "accepted": sh["accepted"], "statuses": sh["statuses"],
            "direct": sh["direct"], "profile": sh.get("profile", ""),
            "viol_bare": [bare["violations"], bare["episodes"]], "viol_shielded": [sh["violations"], sh["episodes"]],
            "unforced": sh["unforced"]}


def _start(root: Path, case: str, episodes: int, seed: int, profile: bool, explain: bool = False,
           cpu: Optional[int] = None) -> subprocess.Popen:
    """One case in a subprocess with ``PYTHONPATH`` = root (pinned to ``cpu`` when given)."""
    return _versions.start(root, "bench_step", "_measure(%r, %d, %d, %r, %r)" % (case, episodes, seed, profile, explain),
                           cpu)


_collect = _versions.collect


def _run_in(root: Path, case: str, episodes: int, seed: int, profile: bool, explain: bool = False) -> dict:
    return _collect(_start(root, case, episodes, seed, profile, explain), f"{case} in {root}")


def _merge(parts):
    out = {"bare": [], "shielded": [], "resets": [], "direct": [], "interventions": 0, "accepted": 0,
           "statuses": {}, "viol_bare": [0, 0], "viol_shielded": [0, 0], "unforced": 0}
    for p in parts:
        for k in ("bare", "shielded", "resets", "direct"):
            out[k] += p[k]
        out["interventions"] += p["interventions"]
        out["accepted"] += p["accepted"]
        for k in ("viol_bare", "viol_shielded"):
            out[k] = [out[k][0] + p[k][0], out[k][1] + p[k][1]]
        out["unforced"] = -1 if (p["unforced"] < 0 or out["unforced"] < 0) else out["unforced"] + p["unforced"]
        for s, n in p["statuses"].items():
            out["statuses"][s] = out["statuses"].get(s, 0) + n
    return out


def _row(r):
    bare, sh = 1e6 * np.median(r["bare"]), 1e6 * np.median(r["shielded"])
    n = max(len(r["shielded"]), 1)
    direct = 1e6 * np.median(r["direct"]) / bare if r["direct"] else float("nan")
    vb, vs = r["viol_bare"], r["viol_shielded"]
    # forced: the share of overrides for which no plan with the proposal as first input fit b_t
    forced = float("nan") if r["unforced"] < 0 or not r["interventions"] else 1.0 - r["unforced"] / r["interventions"]
    return (bare, sh, sh / bare, 1e6 * np.median(r["resets"]), r["interventions"] / n, r["accepted"] / n, direct,
            vb[0] / max(vb[1], 1), vs[0] / max(vs[1], 1), forced)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--baseline", type=Path, help="a checkout of older code (e.g. a git worktree) to compare with")
    ap.add_argument("--cases", nargs="*", choices=list(CASES), default=list(CASES))
    ap.add_argument("--rounds", type=int, default=2, help="alternating rounds per version")
    ap.add_argument("--scale", type=float, default=1.0, help="multiply every case's episodes")
    ap.add_argument("--profile", action="store_true", help="print a cProfile of the new code's shielded steps")
    ap.add_argument("--paired", action="store_true",
                    help="with --baseline: run each round's old and new subprocesses at the same time, each pinned to "
                         "its own CPU (swapped every round), and print the per-round old/new ratio of the shielded "
                         "step — the machine's load then hits both alike (Linux, 2+ CPUs)")
    ap.add_argument("--explain", action="store_true",
                    help="CWH cases: check before each shielded step whether any plan with the proposal as its "
                         "first input fits the budget (the 'forced' column; the timings then carry that work's "
                         "cache effects)")
    args = ap.parse_args(argv)
    from tqdm import tqdm

    versions = [("new", ROOT)] + ([("old", args.baseline.resolve())] if args.baseline else [])
    paired = args.paired and len(versions) == 2
    if paired and not (hasattr(os, "sched_setaffinity") and len(os.sched_getaffinity(0)) >= 2):
        raise SystemExit("--paired needs Linux and at least 2 CPUs")
    results = {}
    if paired:  # both versions of a round at once, on CPUs of their own (swapped every round)
        cpus = sorted(os.sched_getaffinity(0))[:2]
        jobs = [(case, r) for case in args.cases for r in range(args.rounds)]
        for case, r in tqdm(jobs, desc="bench_step (paired)"):
            E = max(2, int(round(CASES[case][3] * args.scale)))
            procs = [(name, _start(root, case, E, r, False, args.explain, cpu=cpus[(i + r) % 2]))
                     for i, (name, root) in enumerate(versions)]
            for name, proc in procs:
                results.setdefault((case, name), []).append(_collect(proc, f"{case} ({name})"))
    else:
        jobs = [(case, r, name, root) for case in args.cases for r in range(args.rounds) for name, root in versions]
        for case, r, name, root in tqdm(jobs, desc="bench_step"):
            E = max(2, int(round(CASES[case][3] * args.scale)))
            results.setdefault((case, name), []).append(_run_in(root, case, E, seed=r, profile=False,
                                                                explain=args.explain))
    print(f"\n{'case':20s} {'code':4s} {'bare us':>8s} {'shielded us':>12s} {'x bare':>7s} {'reset us':>9s} "
          f"{'interv.':>8s} {'accepted':>9s} {'direct x':>9s} {'viol bare':>9s} {'viol sh.':>8s} {'forced':>7s}")
    for case in args.cases:
        rows = {}
        for name, _ in versions:
            r = _merge(results[(case, name)])
            rows[name] = _row(r)
            b, s, x, rs, iv, acc, dx, vb, vs, fo = rows[name]
            print(f"{case:20s} {name:4s} {b:8.1f} {s:12.1f} {x:7.1f} {rs:9.0f} {iv:8.3f} {acc:9.3f} {dx:9.1f} "
                  f"{vb:9.3f} {vs:8.3f} {fo:7.3f}")
        if "old" in rows:
            print(f"{'':20s} {'old/new':8s} {'':>8s} {rows['old'][1] / rows['new'][1]:12.1f} "
                  f"{rows['old'][2] / rows['new'][2]:7.1f} {rows['old'][3] / rows['new'][3]:9.1f}")
        if paired:  # per round: old/new of the shielded step's median, both measured at the same time
            per = [np.median(o["shielded"]) / np.median(n["shielded"])
                   for o, n in zip(results[(case, "old")], results[(case, "new")])]
            print(f"{'':20s} paired old/new per round: " + " ".join(f"{v:.2f}" for v in per)
                  + f"  (median {np.median(per):.2f})")
        statuses = _merge(results[(case, "new")])["statuses"]
        tot = max(sum(statuses.values()), 1)
        print(f"{'':20s} new statuses: " + ", ".join(f"{k} {v / tot:.2f}" for k, v in sorted(statuses.items())))
    if args.profile:
        for case in args.cases:
            E = max(2, int(round(CASES[case][3] * args.scale)))
            prof = _run_in(ROOT, case, E, seed=0, profile=True)["profile"]
            print(f"\n--- profile of the shielded steps: {case} (new code) ---")
            print("\n".join(prof.splitlines()[:40]))


if __name__ == "__main__":
    main()
