"""Benchmark: grid DP (4.3) and Lagrangian under/over-approximations (prints a table).

Rows
----
* DP, SReachTools ``dIntSReachDyn`` (T = 0.1, U = [-0.1, 0.1], Σ = 0.01 I, viability of
  [-1, 1]², x_inc 0.05 → 41 × 41, u_inc 0.1) — SReachTools 18.50 s.
* DP, §5.8.1 / Table 5.2 2-D integrator (U = [-1, 1], reach-avoid, state and input step
  0.05) — dissertation 47.37 s.
* DP, ``dIntSReachSetLag`` (T = 0.25, U = [-0.1, 0.1], Σ = 1e-3 I, x_inc 0.025, u_inc 0.1)
  — SReachTools 94.86 s.
* lag-under / lag-over (ellipsoid and box template) on ``dIntSReachSetLag`` at α = 0.8 —
  SReachTools (vfmethod) 0.43 / 3.91 / 0.59 / 1.06 s.
* lag-under / lag-over on CWH P1 at α = 0.8, exact and with the sound vertex reduction
  ``max_vertices=300`` — dissertation's Lagrangian CWH 14.5 s.

Times are medians of ``--repeat`` runs in this process (the machine may be shared: treat
them as indicative); published times are MATLAB on 2019 hardware. Run:
``python benchmarks/bench_sets_dp_lag.py [--repeat 3] [--skip-cwh] [--exact-all]``.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from sreach_gym.models import problems
from safety_filters.reach.dynprog import sreach_dynprog
from safety_filters.reach.lagrangian import lag_over, lag_under


def robust_volume(P) -> float:
    """Volume via qhull on coordinates scaled to [-1, 1] (CWH mixes km and km/s)."""
    from scipy.spatial import ConvexHull

    if P.is_empty():
        return 0.0
    V = P.vertices()
    lo, hi = V.min(0), V.max(0)
    sc = 0.5 * (hi - lo)
    if np.any(sc <= 0):
        return 0.0
    Z = (V - 0.5 * (lo + hi)) / sc
    for opts in (None, "Q12", "QJ"):
        try:
            h = ConvexHull(Z) if opts is None else ConvexHull(Z, qhull_options=opts)
            return float(h.volume * np.prod(sc))
        except Exception:
            continue
    return float("nan")


def timed(fn, repeat: int):
    ts, out = [], None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts), out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--skip-cwh", action="store_true")
    ap.add_argument("--exact-all", action="store_true",
                    help="also the slow exact CWH runs (lag-under box template, lag-over ellipsoid)")
    args = ap.parse_args(argv)
    rows = []

    dyn = problems.double_integrator(u_max=0.1, tube="viability")
    t, dp = timed(lambda: sreach_dynprog(dyn, 0.05, 0.1), args.repeat)
    rows.append(("DP dIntSReachDyn 41x41, 3 inputs", t, "18.50 (SReachTools)",
                 f"grid {dp.values.shape[1:]}, V0(0)={dp.value(0, [0, 0]):.4f}"))

    t52 = problems.double_integrator()
    t, dp = timed(lambda: sreach_dynprog(t52, 0.05, 0.05), args.repeat)
    rows.append(("DP Table 5.2 2-D, step 0.05, 41 inputs", t, "47.37 (dissertation)",
                 f"grid {dp.values.shape[1:]}, vol L(0.6)={dp.level_set(0.6).volume():.3f}, "
                 f"L(0.9)={dp.level_set(0.9).volume():.3f}"))

    lagp = problems.double_integrator(sampling_time=0.25, u_max=0.1, noise_var=0.001, tube="viability")
    t, dpl = timed(lambda: sreach_dynprog(lagp, 0.025, 0.1), max(1, args.repeat // 2))
    rows.append(("DP dIntSReachSetLag 81x81, 3 inputs", t, "94.86 (SReachTools)",
                 f"vol DP level set L(0.8)={dpl.level_set(0.8).volume():.3f}"))

    published = {("under", "ellipsoid"): "0.43", ("under", "polytope"): "3.91",
                 ("over", "ellipsoid"): "0.59", ("over", "polytope"): "1.06"}
    for kind, f in (("under", lag_under), ("over", lag_over)):
        for bs in ("ellipsoid", "polytope"):
            t, r = timed(lambda: f(lagp, 0.8, bs), args.repeat)
            P = r.polytope
            rows.append((f"lag-{kind} {bs} DI (dIntSReachSetLag)", t, f"{published[(kind, bs)]} (SReachTools)",
                         f"{r.status}, {P.vertices().shape[0]} vertices, vol {robust_volume(P):.3f}"))

    if not args.skip_cwh:
        cwh = problems.cwh()
        cases = [("under", lag_under, "ellipsoid", None), ("over", lag_over, "polytope", None)]
        if args.exact_all:
            cases += [("under", lag_under, "polytope", None), ("over", lag_over, "ellipsoid", None)]
        cases += [(k, f, bs, 300) for k, f in (("under", lag_under), ("over", lag_over))
                  for bs in ("ellipsoid", "polytope")]
        for kind, f, bs, mv in cases:
            try:
                t, r = timed(lambda: f(cwh, 0.8, bs, max_vertices=mv), 1)
                P = r.polytope
                info = (f"{r.status}{'' if r.empty_at is None else f' at t={r.empty_at}'}, "
                        f"{P.vertices().shape[0]} vertices, vol {robust_volume(P):.3g}")
            except Exception as exc:  # report, do not hide
                t, info = float("nan"), f"FAILED: {type(exc).__name__}: {str(exc)[:80]}"
            tag = "exact" if mv is None else f"max_vertices={mv}"
            rows.append((f"lag-{kind} {bs} CWH P1 ({tag})", t, "14.5 (dissertation)", info))

    w = max(len(r[0]) for r in rows)
    print(f"{'case':<{w}}  {'time [s]':>9}  {'published [s]':<22}  notes")
    print("-" * (w + 80))
    for name, t, pub, info in rows:
        print(f"{name:<{w}}  {t:9.3f}  {pub:<22}  {info}")


if __name__ == "__main__":
    main()
