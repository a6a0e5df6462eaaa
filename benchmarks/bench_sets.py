"""Benchmarks of ``sreach_set`` against the dissertation's Tables 5.2 / 5.3, §5.8.3–5.8.4 and the
ARCH-COMP 2020 integrator-chain runs of SReachTools (sreachtools.md §5.8).

Run: ``python benchmarks/bench_sets.py [--quick]``. Prints one table; no asserts.

Columns: ``cold`` = first call (includes the per-problem ``problem.compile()`` and, for the first
problem, imports), ``warm`` = a second identical call, ``#V`` = vertices, ``volume`` = the
area/volume of the set in its slice coordinates, ``sound`` = the vertex-soundness figure
(min vertex certificate; for the 2-D chain also the min grid-DP value at the vertices; for
CWH the Monte Carlo estimate from one vertex with its controller, 10^5 samples), ``ref`` =
the dissertation's / SReachTools' time (s), ``mem`` = peak Python allocation of the warm call
(tracemalloc; HiGHS' C++ memory is not seen by it, so the process peak RSS is printed at the
end as well).

Times are wall-clock on a shared 2-core machine: indicative only.
"""

from __future__ import annotations

import math
import resource
import sys
import time
import tracemalloc

import numpy as np
from scipy.spatial import ConvexHull

from sreach_gym.models import problems, simulate
from safety_filters.reach import interpolate_set, sreach_dynprog, sreach_set
from safety_filters.reach.directions import circle_directions, sphere_directions

ROWS = []


def run(label, prob, alpha, method, directions=None, ref="", sound=None, repeat=True, mem=False, **kw):
    kw.setdefault("progress", False)
    t = time.perf_counter()
    try:
        r = sreach_set(prob, alpha, method, directions, **kw)
    except Exception as exc:  # keep benchmarking the rest (other modules may be mid-edit)
        print(f"  {label:28s} {method:12s} FAILED: {type(exc).__name__}: {exc}", flush=True)
        ROWS.append((label, method, "", alpha, f"error {type(exc).__name__}", float("nan"), float("nan"), 0,
                     float("nan"), str(exc)[:60], ref, float("nan")))
        return None
    cold = time.perf_counter() - t
    warm, peak = float("nan"), float("nan")
    if repeat:
        t = time.perf_counter()
        r = sreach_set(prob, alpha, method, directions, **kw)
        warm = time.perf_counter() - t
    if mem:  # a third call under tracemalloc (it slows Python code, so not timed)
        tracemalloc.start()
        sreach_set(prob, alpha, method, directions, **kw)
        peak = tracemalloc.get_traced_memory()[1] / 2**20
        tracemalloc.stop()
    s = sound(r) if (sound is not None and not r.is_empty) else (
        f"min bound {r.vertex_bounds.min():.4f}" if not r.is_empty and np.all(np.isfinite(r.vertex_bounds)) else "")
    ROWS.append((label, method, kw.get("compute_style", "all") if method in ("chance-open", "genzps-open") else "",
                 alpha, r.status, cold, warm, r.vertices.shape[0], r.volume(), s, ref, peak))
    print(f"  {label:28s} {method:12s} {ROWS[-1][2]:13s} α={alpha:<5} {r.status:11s} cold {cold:7.3f}s "
          f"warm {warm:7.3f}s #V {r.vertices.shape[0]:3d} vol {r.volume():10.5g} {s}  ref {ref}", flush=True)
    return r


def mc_sound(prob, n=100_000):
    def f(r):
        j = int(np.argmin(r.vertex_bounds))
        s = simulate(prob.system, r.vertices[j], prob.horizon, r.vertex_controllers[j], n_samples=n, rng=0,
                     tube=prob.tube, keep_states=False)
        return f"vertex bound {r.vertex_bounds[j]:.4f}, MC {s.probability:.4f}"
    return f


def main(quick=False):
    print("== Table 5.2: chain of integrators (reach-avoid, N = 5) ==")
    di = problems.double_integrator()
    t = time.perf_counter()
    dp = sreach_dynprog(di, 0.05, 0.05)
    t_dp = time.perf_counter() - t
    print(f"  grid DP 2-D at step 0.05 (x and u): {t_dp:.3f}s (dissertation 47.37 s)")
    ROWS.append(("2-D chain DP (step 0.05)", "dynprog", "", "", "ok", t_dp, float("nan"), 0, float("nan"), "",
                 "47.37", float("nan")))
    dp_sound = lambda r: f"min bound {r.vertex_bounds.min():.4f}, min DP {dp.value(0, r.vertices).min():.4f}"  # noqa
    ref2 = {0.6: "19.36", 0.85: "19.28", 0.9: "18.94"}
    sets2 = {}
    for a in (0.6, 0.85, 0.9):
        sets2[a] = run("2-D chain |D|=32", di, a, "chance-open", circle_directions(32), ref=ref2[a], sound=dp_sound)
    t = time.perf_counter()
    P = interpolate_set(sets2[0.6].polytope, 0.6, sets2[0.9].polytope, 0.9, 0.85)
    t_int = time.perf_counter() - t
    print(f"  interpolate K(0.85) from K(0.6), K(0.9): {t_int:.4f}s, area {P.volume():.4f} vs computed "
          f"{sets2[0.85].volume():.4f}, min DP at its vertices {dp.value(0, P.vertices()).min():.4f} (ref 0.037 s)")
    ROWS.append(("2-D interpolate 0.85", "interpolate", "", 0.85, "ok", t_int, float("nan"), P.vertices().shape[0],
                 P.volume(), f"min DP {dp.value(0, P.vertices()).min():.4f}", "0.037", float("nan")))
    c40 = problems.chain_of_integrators(40)
    sl40 = {i: 0.0 for i in range(3, 40)}
    ref40 = {0.6: "6138.7", 0.85: "6101.2", 0.9: "6101.2"}
    sets40 = {}
    for a in (0.6, 0.85, 0.9):
        sets40[a] = run("40-D chain |D|=6 (x1..x3)", c40, a, "chance-open", sphere_directions(3, 6),
                        init_set=sl40, ref=ref40[a], mem=True)
    t = time.perf_counter()
    P = interpolate_set(sets40[0.6].polytope, 0.6, sets40[0.9].polytope, 0.9, 0.85)
    print(f"  interpolate 40-D K(0.85): {time.perf_counter() - t:.4f}s (ref 0.06 s); slice volume "
          f"{ConvexHull(P.vertices()[:, :3]).volume:.2f} vs computed {sets40[0.85].volume():.2f}")

    print("== Table 5.3: CWH rendezvous, alpha = 0.8 (slice of the initial velocity) ==")
    for var, vel, refs in (("P1", 0.0, ("16.87", "940.45", "14.5")), ("P2", 0.01, ("18.24", "2029.51", "fails"))):
        prob = problems.cwh(variant=var)
        init = {2: vel, 3: vel}
        for style in ("max_safe_init", "cheby", "all"):
            run(f"CWH {var} |D|=32", prob, 0.8, "chance-open", circle_directions(32), init_set=init,
                compute_style=style, ref=refs[0], sound=mc_sound(prob))
        run(f"CWH {var} |D|=8", prob, 0.8, "genzps-open", circle_directions(8), init_set=init,
            compute_style="max_safe_init", ref=refs[1], repeat=False, sound=mc_sound(prob))
        if not quick:
            run(f"CWH {var}", prob, 0.8, "lag-under", init_set=init, ref=refs[2], repeat=False)

    print("== §5.8.3 Dubins vehicle, alpha = 0.8, |D| = 16 ==")
    N, Ts = 25, 0.1
    om = math.pi / (N * Ts)
    dub = problems.dubins(horizon=N, turn_rate=[om] * 13 + [-om] * 12, theta0=math.pi / 10,
                          half_width=lambda k: 4.0 * math.exp(-k / 12.5))
    for style in ("max_safe_init", "cheby", "all"):
        run("Dubins (SReachTools ex.)", dub, 0.8, "chance-open", circle_directions(16), compute_style=style,
            ref="137.43 / 25.7", sound=mc_sound(dub, 20_000))
    run("Dubins (seed: N=50, 0.5e^-k/100)", problems.dubins(), 0.8, "chance-open", circle_directions(16),
        compute_style="max_safe_init", ref="137.43", repeat=False)

    print("== §5.8.4 anesthesia, alpha = 0.99, x3 = 5, 64 directions ==")
    an = problems.anesthesia()
    for style in ("max_safe_init", "cheby", "all"):
        run("anesthesia |D|=64", an, 0.99, "chance-open", circle_directions(64), init_set={2: 5.0},
            compute_style=style, ref="16.57", sound=mc_sound(an, 20_000))

    print("== ARCH-COMP 2020 chains: reach-avoid ±10 / ±8, N = 5, alpha = 0.8, 32 dirs in (x1, x2) ==")
    arch_ref = {2: "5.12 (ratio 0.629)", 10: "16.43 (0.5858)", 40: "51.24 (0.5858)", 100: "228.83 (0.5858)"}
    for n in (2, 10, 40, 100):
        prob = problems.chain_of_integrators(n, safe_bound=10.0, target_bound=8.0)
        init = {i: 0.0 for i in range(2, n)} or None
        for style in ("cheby", "max_safe_init", "all"):
            r = run(f"ARCH chain n={n}", prob, 0.8, "chance-open", circle_directions(32), init_set=init,
                    compute_style=style, ref=arch_ref[n], mem=True)
            if r is not None:
                print(f"      volume ratio (area / 400) = {r.volume() / 400:.4f}")

    print()
    hdr = ("problem", "method", "style", "alpha", "status", "cold s", "warm s", "#V", "volume", "soundness",
           "ref s", "peak MiB")
    print(" | ".join(hdr))
    print("|".join("---" for _ in hdr))
    for row in ROWS:
        cells = []
        for v in row:
            if isinstance(v, float):
                cells.append("" if math.isnan(v) else f"{v:.4g}")
            else:
                cells.append(str(v))
        print(" | ".join(cells))
    print(f"\nprocess peak RSS: {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")


if __name__ == "__main__":
    main(quick="--quick" in sys.argv)
