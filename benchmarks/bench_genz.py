"""Benchmark: Gaussian probability of polytopes at ±1e-3 (3 standard errors).

Compares, for a few SReachTools-type integrals,

* ``gaussian_polytope_probability`` (this package: Genz's reduction for linear constraints
  with a singular covariance, batched randomised QMC), one-shot and with a reused
  ``GaussianPolytopeIntegrator``;
* ``scipy.stats.multivariate_normal.cdf`` on the box form ``Y = G X`` (``allow_singular=True``,
  ``abseps=1e-3``; for box tubes the box of ``X`` itself, with ``lower_limit``);
* plain Monte Carlo with the same standard error, ``n = p (1 - p) / (1e-3 / 3)**2`` samples;
* the time per query when 1000 means are evaluated in one batched call.

Every time is the median of at least 3 runs (fast ones are repeated for 0.5 s, up to 30
runs).  Run ``python benchmarks/bench_genz.py`` (``--quick`` for fewer repetitions,
``--profile`` to print a cProfile of case (a)).
"""

from __future__ import annotations

import argparse
import cProfile
import math
import os
import pstats
import sys
import time
import warnings

# Single-threaded BLAS for every method (scipy's cdf is single-threaded Cython).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
from scipy import linalg, stats  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from safety_filters.reach.genz import GaussianPolytopeIntegrator, gaussian_polytope_probability  # noqa: E402

ACC = 1e-3


# ----------------------------------------------------------------------------------------
# Cases
# ----------------------------------------------------------------------------------------


def lifted(A, Sigma_w, N):
    """Covariance of [x_1; ...; x_N] for x_{k+1} = A x_k + w_k, x_0 deterministic."""
    n = A.shape[0]
    Phi = np.zeros((n * N, n * N))
    for i in range(N):
        for j in range(i + 1):
            Phi[i * n : (i + 1) * n, j * n : (j + 1) * n] = np.linalg.matrix_power(A, i - j)
    return Phi @ np.kron(np.eye(N), Sigma_w) @ Phi.T


def mean_traj(A, x0, N):
    out, x = [], x0
    for _ in range(N):
        x = A @ x
        out.append(x)
    return np.concatenate(out)


def case_halfspaces():
    """(a) 40 random unit half-spaces in R^10, X ~ N(0, I), h = 1.5 (p ~ 0.2276)."""
    G = np.random.default_rng(1).standard_normal((40, 10))
    G /= np.linalg.norm(G, axis=1, keepdims=True)
    return dict(name="(a) 40 half-spaces, R^10", G=G, h=np.full(40, 1.5), mean=np.zeros(10), cov=np.eye(10),
                box=None)


def case_cwh():
    """(b) CWH-like: in-plane Clohessy-Wiltshire-Hill dynamics (4 states), N = 5 steps,
    noise on the velocities only (rank 10 in d = 20); line-of-sight cone and velocity box."""
    n_orb, T, N = 0.05, 1.0, 5
    Ac = np.array([[0, 0, 1, 0], [0, 0, 0, 1], [3 * n_orb**2, 0, 0, 2 * n_orb], [0, 0, -2 * n_orb, 0]])
    A = linalg.expm(Ac * T)
    Sw = np.diag([0.0, 0.0, 0.05**2, 0.05**2])
    x0 = np.array([0.0, 1.0, 0.0, -0.05])
    # per step: x - y <= 0.1, -x - y <= 0.1 (cone), y <= 1.2, |vx| <= 0.15, |vy| <= 0.15
    Gk = np.array([[1, -1, 0, 0], [-1, -1, 0, 0], [0, 1, 0, 0],
                   [0, 0, 1, 0], [0, 0, -1, 0], [0, 0, 0, 1], [0, 0, 0, -1]], dtype=float)
    hk = np.array([0.1, 0.1, 1.2, 0.15, 0.15, 0.15, 0.15])
    G = np.kron(np.eye(N), Gk)
    return dict(name="(b) CWH tube, d=20, rank 10", G=G, h=np.tile(hk, N), mean=mean_traj(A, x0, N),
                cov=lifted(A, Sw, N), box=None)


def case_chain(n_int, bound, sigma, N=5, full_noise=False):
    """Integrator chain of order ``n_int``, box tube; noise on the last state only
    (singular lifted covariance, rank N) or on every state (``full_noise``)."""
    T = 1.0
    A = np.zeros((n_int, n_int))
    for i in range(n_int):
        for j in range(i, n_int):
            A[i, j] = T ** (j - i) / math.factorial(j - i)
    Sw = sigma**2 * np.eye(n_int) if full_noise else np.diag([0.0] * (n_int - 1) + [sigma**2])
    d = n_int * N
    G = np.vstack([np.eye(d), -np.eye(d)])
    rank = d if full_noise else N
    return dict(name=f"({'c' if n_int == 2 else 'd'}) integrator chain n={n_int}, N={N}: d={d}, rank {rank}",
                G=G, h=np.full(2 * d, bound), mean=np.zeros(d), cov=lifted(A, Sw, N),
                box=(-np.full(d, bound), np.full(d, bound)))


# ----------------------------------------------------------------------------------------
# Methods
# ----------------------------------------------------------------------------------------


def median_time(fn, reps, budget=None, min_total=0.5, max_reps=30):
    """Median wall time of at least ``reps`` runs.

    Fast functions are repeated until ``min_total`` seconds (at most ``max_reps`` runs), so
    that scheduling noise on a shared machine does not dominate; a run longer than
    ``budget`` seconds stops the repetitions (at least one run).
    """
    ts, out = [], None
    while len(ts) < reps or (sum(ts) < min_total and len(ts) < max_reps):
        t0 = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t0)
        if budget is not None and ts[-1] > budget:
            break
    return float(np.median(ts)), out, len(ts)


def ours(c, seed):
    return gaussian_polytope_probability(c["G"], c["h"], c["mean"], c["cov"], accuracy=ACC, rng=seed)


def scipy_cdf(c, seed):
    if c["box"] is not None:
        lo, up = c["box"]
        return stats.multivariate_normal.cdf(up, mean=c["mean"], cov=c["cov"], allow_singular=True,
                                             lower_limit=lo, abseps=ACC, rng=seed)
    G = c["G"]
    return stats.multivariate_normal.cdf(c["h"], mean=G @ c["mean"], cov=G @ c["cov"] @ G.T,
                                         allow_singular=True, lower_limit=np.full(G.shape[0], -np.inf),
                                         abseps=ACC, rng=seed)


def monte_carlo(c, n, seed):
    """Plain Monte Carlo with the rank-r factor of cov (vectorised, in chunks)."""
    lam, V = np.linalg.eigh(c["cov"])
    keep = lam > 1e-10 * lam[-1]
    Cf = V[:, keep] * np.sqrt(lam[keep])
    A, b = c["G"] @ Cf, c["h"] - c["G"] @ c["mean"]
    rng = np.random.default_rng(seed)
    hits, chunk = 0, 1 << 16
    for s in range(0, n, chunk):
        k = min(chunk, n - s)
        Z = rng.standard_normal((k, A.shape[1]))
        hits += int(np.count_nonzero(np.all(Z @ A.T <= b, axis=1)))
    return hits / n


def run_case(c, reps, batch=1000):
    row = {"name": c["name"]}
    ours(c, 0)  # warm-up (imports, lattice table)
    t, res, _ = median_time(lambda: ours(c, int(time.time_ns() % 2**31)), reps)
    row.update(p=res.probability, err=res.error, n=res.n_points, t_ours=t)
    integ = GaussianPolytopeIntegrator(c["G"], c["cov"], rng=1)
    integ.probability(c["mean"], c["h"], accuracy=ACC)
    row["t_warm"], _, _ = median_time(lambda: integ.probability(c["mean"], c["h"], accuracy=ACC), max(reps, 5))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        t, p_sp, _ = median_time(lambda: scipy_cdf(c, 1), reps)
    row.update(t_scipy=t, p_scipy=float(p_sp))
    p = row["p"]
    n_mc = int(math.ceil(p * (1 - p) / (ACC / 3) ** 2))
    t, p_mc, _ = median_time(lambda: monte_carlo(c, n_mc, 2), reps)
    row.update(t_mc=t, p_mc=p_mc, n_mc=n_mc)
    # batch of means around the nominal one (perturbation ~ 0.3 marginal std)
    sd = np.sqrt(np.diag(c["cov"]))
    M = c["mean"] + 0.3 * sd * np.random.default_rng(3).standard_normal((batch, c["mean"].size))
    integ.probability(M[:10], c["h"], accuracy=ACC)
    t, rb, runs = median_time(lambda: integ.probability(M, c["h"], accuracy=ACC), 3, budget=15.0)
    row.update(t_batch=t / batch, batch_err=float(np.max(rb.error)), batch_n=rb.n_points, batch_runs=runs)
    return row


def fmt_t(t):
    return f"{t * 1e3:9.2f} ms" if t >= 1e-3 else f"{t * 1e6:9.1f} us"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="3 repetitions everywhere")
    ap.add_argument("--profile", action="store_true", help="cProfile case (a)")
    args = ap.parse_args(argv)
    reps = 3 if args.quick else 5
    cases = [case_halfspaces(), case_cwh(), case_chain(2, 1.0, 0.2), case_chain(10, 1.0, 0.1, full_noise=True)]
    if args.profile:
        c = cases[0]
        ours(c, 0)
        cProfile.runctx("for s in range(5): ours(c, s)", globals(), {"c": c, "ours": ours}, "/tmp/bench_genz.prof")
        pstats.Stats("/tmp/bench_genz.prof").sort_stats("tottime").print_stats(12)
        return
    rows = [run_case(c, reps) for c in cases]
    print(f"\nGaussian polytope probability at ±{ACC:g} (3 s.e.); medians of >= {reps} runs\n")
    hdr = (f"{'case':40s} {'p (ours)':>9s} {'err':>8s} {'QMC pts':>8s} {'ours':>12s} {'ours warm':>12s} "
           f"{'scipy cdf':>12s} {'p scipy':>8s} {'MC':>12s} {'MC n':>9s} {'scipy/ours':>10s} {'MC/ours':>8s} "
           f"{'batch/query':>12s}")
    print(hdr)
    print("-" * len(hdr))
    for r in rows:
        print(f"{r['name']:40s} {r['p']:9.5f} {r['err']:8.1e} {r['n']:8d} {fmt_t(r['t_ours']):>12s} "
              f"{fmt_t(r['t_warm']):>12s} {fmt_t(r['t_scipy']):>12s} {r['p_scipy']:8.4f} {fmt_t(r['t_mc']):>12s} "
              f"{r['n_mc']:9d} {r['t_scipy'] / r['t_ours']:10.1f} {r['t_mc'] / r['t_ours']:8.1f} "
              f"{fmt_t(r['t_batch']):>12s}")
    print("\n'ours' = one-shot gaussian_polytope_probability (includes the factorisation); 'ours warm' = a")
    print("reused GaussianPolytopeIntegrator; 'batch/query' = time per query when 1000 means are evaluated")
    print("in one call (each query to ±1e-3; median of 3 runs, or 1 run when a run takes > 15 s:")
    print("runs " + ", ".join(str(r["batch_runs"]) for r in rows) + ").  MC: p(1-p)/(1e-3/3)^2 samples, same")
    print("standard error.  scipy: Y = G X box form, or the box of X itself for box tubes (c), (d).")
    print(f"Load average at the end: {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs; BLAS single-threaded.")


if __name__ == "__main__":
    main()
