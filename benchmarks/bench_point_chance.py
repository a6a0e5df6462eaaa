"""Benchmark: chance-constrained point methods on CWH (§5.8.2) and Dubins (§5.8.3, N = 50).

Prints, per problem and method, the certified probability, its Monte Carlo value (10^5
trajectories; saturated inputs for affine feedback) and the time, next to the published
numbers (SReachTools' ``cwhSReachPoint.m`` output, MATLAB + CVX + Gurobi; the dissertation's
Dubins point times). For chance-open it also compares the cached-HiGHS re-solve with a
straightforward cvxpy formulation of the same LP (5.15), solved with HiGHS through cvxpy,
(a) rebuilt per call and (b) compiled once with x0 as a DPP parameter.

Run: ``python benchmarks/bench_point_chance.py [--quick]``. Timings are medians on whatever
machine runs this (a loaded 2-core box in development), so read the ratios, not the
absolute numbers. No assertions.

Dubins initial state: the tube centre c_0 = [0, 0] (our tube Box(c_k, 0.5 e^{-k/100}) is
centred on the nominal trajectory from c_0; SReachTools' example x0 = [-1.5, 1.5] belongs to
its differently sized tube and lies outside ours).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sreach_gym.models import problems  # noqa: E402
from safety_filters.reach import chance_affine, chance_open  # noqa: E402
from safety_filters.reach.chance import pwa_quantile  # noqa: E402

PUBLISHED = {
    # (problem, method): (probability, MC, time s, source)
    ("cwh", "chance-open"): ("0.87", "0.87", "0.381", "SReachTools cwhSReachPoint"),
    ("cwh", "chance-affine"): ("1.00", "1.00", "15.865", "SReachTools cwhSReachPoint"),
    ("cwh", "chance-affine-uni"): ("1.00", "1.00", "2.125", "SReachTools cwhSReachPoint"),
    ("dubins", "chance-open"): ("≥0.9", "-", "1.80", "dissertation / HSCC"),
    ("dubins", "chance-affine"): ("≥0.9", "-", "279.11", "dissertation / HSCC"),
    ("dubins", "chance-affine-uni"): ("-", "-", "-", "-"),
}


def perturbations(problem, x0, scale, count, rng, mask=None):
    """``count`` initial states x0 + scale·N(0, I) (on the ``mask`` coordinates) inside T_0."""
    out = []
    mask = np.ones_like(x0) if mask is None else np.asarray(mask, dtype=float)
    while len(out) < count:
        x = x0 + scale * mask * rng.standard_normal(x0.size)
        if problem.tube.contains_initial(x):
            out.append(x)
    return out


def cvxpy_lp(problem, pwa_accuracy, x0=None):
    """The LP (5.15) written plainly in cvxpy (x0 a Parameter when ``x0`` is None)."""
    import cvxpy as cp

    d = problem.compile()
    pwa = pwa_quantile(pwa_accuracy, d.L)
    rnd = np.flatnonzero(d.random_rows)
    det = np.flatnonzero(~d.random_rows)
    U = cp.Variable(d.m * d.N)
    dl = cp.Variable(rnd.size)
    z = cp.Variable(rnd.size)
    x0p = cp.Parameter(d.n) if x0 is None else None
    xv = x0p if x0 is None else np.asarray(x0, dtype=float)
    rhs = d.h - d.Gc
    cons = [d.GH[rnd] @ U + cp.multiply(d.sigma_open[rnd], z) <= rhs[rnd] - d.GA[rnd] @ xv]
    if det.size:
        cons.append(d.GH[det] @ U <= rhs[det] - d.GA[det] @ xv)
    for j in range(pwa.n_pieces):
        cons.append(z >= pwa.slopes[j] * dl + pwa.intercepts[j])
    cons += [dl >= pwa.delta_lb, dl <= 0.5]
    lo, hi = d.input_box
    cons += [U >= np.tile(lo, d.N), U <= np.tile(hi, d.N)]
    prob = cp.Problem(cp.Minimize(cp.sum(dl)), cons)
    return prob, x0p, U, dl


def median_time(fn, args_list):
    times = []
    out = None
    for a in args_list:
        t = time.perf_counter()
        out = fn(a)
        times.append(time.perf_counter() - t)
    return statistics.median(times), out


def mc(result, n, seed, saturate):
    if result.controller is None:
        return float("nan"), float("nan")
    sim = result.validate(n, rng=seed, saturate=saturate)
    return sim.probability, 3 * sim.standard_error


def run(name, problem, x0, perturb_scale, mask, n_resolve, n_cvx, n_mc, rows):
    import cvxpy as cp

    rng = np.random.default_rng(0)
    print(f"\n== {name}: {problem!r}, x0 = {np.array2string(x0, precision=3)}")
    # ---------------- chance-open
    chance_open.clear_cache(problem)
    t = time.perf_counter()
    first = chance_open.solve(problem, x0)
    t_first = time.perf_counter() - t
    xs = perturbations(problem, x0, perturb_scale, n_resolve, rng, mask)
    iters = []

    def ours(x):
        r = chance_open.solve(problem, x)
        iters.append(r.extra.get("simplex_iterations", -1))
        return r

    t_re, _ = median_time(ours, xs)
    # cvxpy, rebuilt per call
    xs_c = xs[:n_cvx]

    def cvx_rebuild(x):
        prob, _, _, dl = cvxpy_lp(problem, 1e-3, x)
        prob.solve(solver=cp.HIGHS)
        return prob.value

    t_rebuild, _ = median_time(cvx_rebuild, xs_c)
    # cvxpy, DPP parameter
    prob, x0p, _, _ = cvxpy_lp(problem, 1e-3)
    x0p.value = x0
    t = time.perf_counter()
    prob.solve(solver=cp.HIGHS)
    t_dpp_first = time.perf_counter() - t
    cvx_value = 1 - prob.value

    def cvx_dpp(x):
        x0p.value = x
        prob.solve(solver=cp.HIGHS)
        return prob.value

    t_dpp, _ = median_time(cvx_dpp, xs)
    # agreement on the perturbed states
    diffs = []
    for x in xs_c:
        x0p.value = x
        prob.solve(solver=cp.HIGHS)
        diffs.append(abs((1 - prob.value) - chance_open.solve(problem, x).extra["lp_bound"]))
    p_mc, e_mc = mc(first, n_mc, 1, False)
    print(f"chance-open: bound {first.probability:.4f} (cvxpy LP optimum {cvx_value:.4f}, "
          f"max |Δ| over re-solves {max(diffs):.1e}), exact Boole {first.extra['boole_exact']:.4f}, "
          f"{first.extra['n_pwa_pieces']} PWA pieces")
    print(f"  first solve (build + solve)      {t_first * 1e3:9.2f} ms")
    print(f"  re-solve, new x0 (median of {len(xs)})  {t_re * 1e3:9.3f} ms   "
          f"(median simplex iterations {statistics.median(iters):.0f})")
    print(f"  cvxpy+HiGHS rebuilt per call     {t_rebuild * 1e3:9.2f} ms   ratio {t_rebuild / t_re:7.1f}x")
    print(f"  cvxpy+HiGHS DPP first / re-solve {t_dpp_first * 1e3:9.2f} / {t_dpp * 1e3:.2f} ms   "
          f"ratio {t_dpp / t_re:7.1f}x")
    rows.append((name, "chance-open", first.probability, p_mc, e_mc, t_re, f"first {t_first:.3f} s"))
    # ---------------- chance-affine
    chance_affine.clear_cache(problem)
    t = time.perf_counter()
    ca = chance_affine.solve(problem, x0, max_input_viol_prob=0.01)
    t_ca = time.perf_counter() - t
    p_mc, e_mc = mc(ca, n_mc, 2, True)
    print(f"chance-affine: bound {ca.probability:.4f} [{ca.status}, {ca.extra.get('iterations')} CCP "
          f"iterations, best = {ca.extra.get('origin')}], Thm.11 value {ca.extra.get('thm11_bound', 0):.4f}, "
          f"exact Boole {ca.extra.get('boole_exact', 0):.4f}, time {t_ca:.3f} s "
          f"(model build {ca.extra.get('build_time', 0):.3f} s)")
    rows.append((name, "chance-affine", ca.probability, p_mc, e_mc, t_ca, f"thm11 {ca.extra.get('thm11_bound', 0):.4f}"))
    # ---------------- chance-affine-uni
    chance_affine.clear_cache(problem)
    t = time.perf_counter()
    cu = chance_affine.solve_uniform(problem, x0, max_input_viol_prob=0.01)
    t_cu = time.perf_counter() - t
    p_mc, e_mc = mc(cu, n_mc, 3, True)
    print(f"chance-affine-uni: bound {cu.probability:.4f} [{cu.status}, {cu.extra.get('socp_solves')} SOCPs, "
          f"p = {cu.extra.get('safety_level', float('nan')):.4f}, Δ = {cu.extra.get('input_violation_level', float('nan')):.4g}], "
          f"Thm.11 value {cu.extra.get('thm11_bound', 0):.4f}, time {t_cu:.3f} s")
    rows.append((name, "chance-affine-uni", cu.probability, p_mc, e_mc, t_cu, f"thm11 {cu.extra.get('thm11_bound', 0):.4f}"))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer re-solves and MC samples")
    args = ap.parse_args(argv)
    n_mc = 20_000 if args.quick else 100_000
    rows = []
    cwh = problems.cwh()
    run("cwh", cwh, np.array([-0.75, -0.75, 0.0, 0.0]), 0.03, [1, 1, 0, 0],
        20 if args.quick else 50, 5 if args.quick else 10, n_mc, rows)
    dub = problems.dubins()
    run("dubins", dub, np.zeros(2), 0.05, None, 20, 3 if args.quick else 5, n_mc, rows)
    print("\nprobability = certified lower bound (affine: saturated closed loop, 1 − Σα − Σβ); "
          "MC = Monte Carlo ± 3σ (affine inputs saturated)")
    hdr = f"{'problem':8} {'method':18} {'bound':>7} {'MC':>16} {'time s':>9}   {'published prob|MC|time s':28} source"
    print(hdr)
    print("-" * len(hdr))
    for name, meth, p, m, e, t, note in rows:
        pub = PUBLISHED[(name, meth)]
        tm = f"{t * 1e3:.2f} ms" if meth == "chance-open" else f"{t:.3f}"
        print(f"{name:8} {meth:18} {p:7.4f} {m:9.4f}±{e:.4f} {tm:>9}   {pub[0]}|{pub[1]}|{pub[2]:<18} {pub[3]}  ({note})")
    print("chance-open time = median re-solve with a new x0 (cached HiGHS model); others = one cold call "
          "(model build included).")


if __name__ == "__main__":
    main()
