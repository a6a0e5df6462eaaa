"""Benchmark: does Genz's reported error cover the true error? (issue 12, item 9)

For three Gaussian polytope probabilities, ``gaussian_polytope_probability`` is run with
many seeds at each tolerance, and the coverage — the fraction of runs with
``|estimate − truth| <= reported error`` — is counted, with its Clopper–Pearson 95 % interval.
The target is coverage >= 99 % ("3 standard errors" must mean what it says).

Cases
-----
(a) the 40 random half-spaces in R^10 of ``bench_genz.py`` (X ~ N(0, I), h = 1.5);
(b) a CWH tube: ``problems.cwh()`` (N = 5, d = 20, rank 20) from x0 = (-0.75, -0.75, 0, 0)
    with the fixed open-loop U of chance-open, P{X ∈ tube} for X = Ā x0 + H U + E W;
(c) a 2-D polygon (a hexagon, correlated Gaussian): the integral is one-dimensional after
    Genz's reduction, the hardest case for a randomly shifted lattice.

Truth: (c) exactly, by adaptive quadrature of P = ∫ φ(x1) [Φ(u(x1)) − Φ(l(x1))] dx1 between
the vertices (error < 1e-12); (a), (b) the mean of ``--ref-runs`` (40) independent runs at
accuracy 5e-5 with seeds disjoint from the tested ones (each run is unbiased, so their mean is),
whose own standard error is printed: 3.0e-6 for (a), 2.3e-9 for (b), a tenth of the standard
error of a run at the tightest tolerance. ``--ref-cache FILE`` keeps them between runs.

Measured (200 seeds each; coverage at accuracy 1e-3 / 1e-4; median QMC points of (a)):

====================  ===================  ===================
case                  3 s.e. (before)      t(0.9975) + slack
====================  ===================  ===================
(a) 40 half-spaces    97.0 % / 97.5 %      100 % / 99.5 %
(b) CWH tube          95.5 % / 95.5 %      100 % / 100 %
(c) hexagon           97.5 % / 97.5 %      99.5 % / 99.5 %
(a) points            111 880 / 7.44 M     143 175 / 9.18 M
====================  ===================  ===================

Run ``python benchmarks/bench_genz_coverage.py`` (``--quick``: 60 seeds, tolerance 1e-3 only;
``--seeds N``, ``--tols 1e-3 1e-4``, ``--cases a c``, ``--sequence sobol``).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
import warnings

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
from scipy import integrate, special, stats  # noqa: E402
from tqdm import tqdm  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from bench_genz import case_halfspaces  # noqa: E402
from safety_filters.reach.genz import AccuracyWarning, gaussian_polytope_probability  # noqa: E402

REF_ACCURACY = 5e-5


# ----------------------------------------------------------------------------------------
# cases
# ----------------------------------------------------------------------------------------
def case_cwh():
    """(b) problems.cwh() with chance-open's open-loop U from x0 = (-0.75, -0.75, 0, 0)."""
    from safety_filters.reach import sreach_point
    from sreach_gym.models import problems

    prob = problems.cwh()
    x0 = np.array([-0.75, -0.75, 0.0, 0.0])
    U = sreach_point(prob, x0, "chance-open").controller.d
    G, h, _ = prob.tube_constraints()
    mean, cov = prob.open_loop_mean_cov(x0, U)
    return dict(name=f"(b) CWH tube, N={prob.horizon}, d={mean.size}", G=np.asarray(G), h=np.asarray(h),
                mean=mean, cov=cov)


def _hexagon():
    ang = np.arange(6) * np.pi / 3 + 0.3
    G = np.column_stack([np.cos(ang), np.sin(ang)])
    h = np.array([1.0, 0.6, 1.4, 0.8, 1.1, 0.5])
    return G, h


def case_polygon():
    """(c) a hexagon in R^2 and a correlated Gaussian (exact truth by quadrature)."""
    G, h = _hexagon()
    mean = np.array([0.2, -0.1])
    cov = np.array([[0.5, 0.3], [0.3, 0.4]])
    return dict(name="(c) 2-D polygon (hexagon)", G=G, h=h, mean=mean, cov=cov, truth=polygon_truth(G, h, mean, cov))


def polygon_truth(G, h, mean, cov):
    """P{G X <= h} for X ~ N(mean, cov) in R^2: x2 | x1 is normal and the slice of the polygon
    at x1 is an interval [l(x1), u(x1)], piecewise linear with kinks at the vertices' x1."""
    s1 = math.sqrt(cov[0, 0])
    beta = cov[0, 1] / cov[0, 0]
    s2 = math.sqrt(cov[1, 1] - beta * cov[0, 1])
    # vertices (pairwise intersections that satisfy every row)
    verts = []
    for i in range(len(h)):
        for j in range(i + 1, len(h)):
            M = G[[i, j]]
            if abs(np.linalg.det(M)) < 1e-12:
                continue
            v = np.linalg.solve(M, h[[i, j]])
            if np.all(G @ v <= h + 1e-9):
                verts.append(v)
    xs = np.unique(np.round([v[0] for v in verts], 14))

    def slice_bounds(x1):
        lo, up = -np.inf, np.inf
        for g, b in zip(G, h):
            if abs(g[1]) < 1e-15:
                continue
            val = (b - g[0] * x1) / g[1]
            if g[1] > 0:
                up = min(up, val)
            else:
                lo = max(lo, val)
        return lo, up

    def f(x1):
        lo, up = slice_bounds(x1)
        if up <= lo:
            return 0.0
        m = mean[1] + beta * (x1 - mean[0])
        phi = math.exp(-0.5 * ((x1 - mean[0]) / s1) ** 2) / (s1 * math.sqrt(2 * math.pi))
        return phi * (special.ndtr((up - m) / s2) - special.ndtr((lo - m) / s2))

    total = 0.0
    for a, b in zip(xs[:-1], xs[1:]):
        val, _ = integrate.quad(f, a, b, epsabs=1e-15, epsrel=1e-13, limit=200)
        total += val
    return total


# ----------------------------------------------------------------------------------------
# runs
# ----------------------------------------------------------------------------------------
def run(c, accuracy, seed, sequence="lattice"):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", AccuracyWarning)
        return gaussian_polytope_probability(c["G"], c["h"], c["mean"], c["cov"], accuracy=accuracy, rng=seed,
                                             sequence=sequence)


def reference(c, runs, cache=None):
    """Mean of ``runs`` independent runs (seeds 10000+) at REF_ACCURACY and its standard error (read
    from / written to the JSON file ``cache`` when given, keyed by case and run count)."""
    if "truth" in c:
        return c["truth"], 0.0
    key = f"{c['name']}|{runs}|{REF_ACCURACY:g}"
    store = {}
    if cache and os.path.exists(cache):
        with open(cache) as fh:
            store = json.load(fh)
        if key in store:
            return tuple(store[key])
    vals = [run(c, REF_ACCURACY, 10_000 + s).probability for s in tqdm(range(runs), desc="reference", leave=False)]
    out = (float(np.mean(vals)), float(np.std(vals, ddof=1) / math.sqrt(runs)))
    if cache:
        store[key] = out
        with open(cache, "w") as fh:
            json.dump(store, fh, indent=1)
    return out


def coverage(c, truth, accuracy, seeds, sequence):
    hits, errs, ratios, times, pts = 0, [], [], [], []
    for s in tqdm(range(seeds), desc=f"{c['name'][:3]} {accuracy:g}", leave=False):
        t0 = time.perf_counter()
        r = run(c, accuracy, s, sequence)
        times.append(time.perf_counter() - t0)
        pts.append(r.n_points)
        e = abs(r.probability - truth)
        hits += int(e <= r.error)
        errs.append(r.error)
        ratios.append(e / r.error if r.error > 0 else (0.0 if e == 0 else np.inf))
    lo, hi = stats.beta.ppf([0.025, 0.975], [hits, hits + 1], [seeds - hits + 1, seeds - hits])
    return dict(hits=hits, runs=seeds, cov=hits / seeds, lo=0.0 if hits == 0 else float(lo),
                hi=1.0 if hits == seeds else float(hi), err=float(np.median(errs)),
                ratio99=float(np.quantile(ratios, 0.99)), t=float(np.median(times)), n=int(np.median(pts)))


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=200)
    ap.add_argument("--tols", type=float, nargs="+", default=[1e-3, 1e-4])
    ap.add_argument("--cases", nargs="+", default=["a", "b", "c"], choices=["a", "b", "c"])
    ap.add_argument("--ref-runs", type=int, default=40)
    ap.add_argument("--sequence", default="lattice", choices=["lattice", "sobol"])
    ap.add_argument("--ref-cache", default=None, help="JSON file caching the references (a), (b)")
    ap.add_argument("--quick", action="store_true", help="60 seeds, tolerance 1e-3, 10 reference runs")
    args = ap.parse_args(argv)
    if args.quick:
        args.seeds, args.tols, args.ref_runs = 60, [1e-3], 10
    build = {"a": case_halfspaces, "b": case_cwh, "c": case_polygon}
    print(f"\nGenz error coverage ({args.sequence}): fraction of runs with |p - truth| <= reported error\n")
    hdr = (f"{'case':30s} {'truth':>10s} {'ref s.e.':>9s} {'tol':>7s} {'runs':>5s} {'covered':>8s} "
           f"{'coverage [95% CI]':>22s} {'med err':>8s} {'q99 |e|/err':>11s} {'med pts':>9s} {'med time':>9s}")
    print(hdr)
    print("-" * len(hdr), flush=True)
    for key in args.cases:
        c = build[key]()
        truth, ref_se = reference(c, args.ref_runs, args.ref_cache)
        for acc in args.tols:
            r = coverage(c, truth, acc, args.seeds, args.sequence)
            print(f"{c['name']:30s} {truth:10.7f} {ref_se:9.1e} {acc:7.0e} {r['runs']:5d} {r['hits']:8d} "
                  f"{100 * r['cov']:7.2f} % [{100 * r['lo']:5.1f}, {100 * r['hi']:5.1f}] {r['err']:8.1e} "
                  f"{r['ratio99']:11.2f} {r['n']:9d} {r['t'] * 1e3:7.1f} ms", flush=True)
    print("\n'q99 |e|/err': 99th percentile of true error / reported error (<= 1 means >= 99 % coverage).")
    print(f"Reference for (a), (b): mean of {args.ref_runs} runs at accuracy {REF_ACCURACY:g}; (c) exact.")
    print(f"Load average at the end: {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs; BLAS single-threaded.")


if __name__ == "__main__":
    main()
