"""Benchmark: genzps-open, particle-open and voronoi-open on CWH and Dubins (§5.6.1, §5.6.3).

Prints, per problem and method: the probability (the method's estimate), its stated error,
the conservative value (estimate − error), a Monte Carlo value of the returned controller
(10^5 trajectories), the median solve time over ``--repeats`` runs (different seeds) and the
first run's time, next to the published SReachTools / dissertation numbers and the ratio of
published to measured time. chance-open (the LP (5.15)) is shown as the certified reference
when its module exists.

Published numbers (sreachtools.md §5.1, §5.6; seed §5.8.3):

- CWH (``cwhSReachPoint.m``, x0 = [−0.75, −0.75, 0, 0]; prob | MC | time): chance-open
  0.87 | 0.87 | 0.381 s; genzps-open 0.85 | 0.87 | 14.864 s; particle-open (50 particles)
  0.94 | 0.85 | 1.139 s; voronoi-open 0.84 | 0.85 | 3.695 s.
- Dubins (dissertation / HSCC, tube half-width 0.5 exp(−k/100), N = 50): times only —
  chance-open 1.80 s, particle-open 27.28 s, genzps-open 527.85 s (all probabilities ≥ 0.9
  there). SReachTools' own Dubins example uses a different, much wider tube
  (4 exp(−k/25)) and x0 = [−1.5, 1.5], which lies outside this tube's T_0.

Dubins is run from x0 = [0, 0] = c_0, the tube centre (the only natural choice: T_0 is a
0.5-wide box around c_0, and the dissertation does not print its x0 for this tube), and
from the off-centre x0 = [0.2, −0.1] so that the optimum is not the nominal input.

Usage::

    python benchmarks/bench_point_sampling.py [--repeats 3] [--problems cwh dubins]

Times are wall-clock on whatever machine runs this (MATLAB numbers: 2019 laptop, Gurobi /
patternsearch); compare ratios, not absolute seconds.
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import time

import numpy as np

from sreach_gym.models import problems
from safety_filters.reach import sreach_point

HAS_CHANCE_OPEN = importlib.util.find_spec("safety_filters.reach.chance_open") is not None

#: (problem, method) -> (published probability, published MC, published time s, source)
PUBLISHED = {
    ("cwh", "chance-open"): (0.87, 0.87, 0.381, "SReachTools cwhSReachPoint"),
    ("cwh", "genzps-open"): (0.85, 0.87, 14.864, "SReachTools cwhSReachPoint"),
    ("cwh", "particle-open"): (0.94, 0.85, 1.139, "SReachTools cwhSReachPoint (50 particles)"),
    ("cwh", "voronoi-open"): (0.84, 0.85, 3.695, "SReachTools cwhSReachPoint"),
    ("dubins", "chance-open"): (None, None, 1.80, "dissertation §5.8.3"),
    ("dubins", "genzps-open"): (None, None, 527.85, "dissertation §5.8.3"),
    ("dubins", "particle-open"): (None, None, 27.28, "dissertation §5.8.3"),
    ("dubins", "voronoi-open"): (None, None, None, "—"),
}

METHOD_OPTIONS = {
    "chance-open": {},
    "genzps-open": {"accuracy": 5e-2},
    "particle-open": {"n_particles": 50},
    "voronoi-open": {},
}


def _cases(names):
    if "cwh" in names:
        yield "cwh", "cwh", problems.cwh(), np.array([-0.75, -0.75, 0.0, 0.0])
    if "dubins" in names:
        d = problems.dubins()
        yield "dubins", "dubins x0=c0", d, np.zeros(2)
        yield "dubins", "dubins x0=(.2,-.1)", d, np.array([0.2, -0.1])


def _fmt(x, spec=".3f"):
    return "—" if x is None else format(x, spec)


def run(repeats: int, names) -> None:
    methods = (["chance-open"] if HAS_CHANCE_OPEN else []) + ["genzps-open", "particle-open", "voronoi-open"]
    header = (f"{'problem':<19} {'method':<14} {'prob':>6} {'error':>7} {'conserv':>7} {'MC':>6} "
              f"{'t_med s':>8} {'t_first':>8} | {'pub p':>5} {'pub MC':>6} {'pub t s':>8} {'speed-up':>8}  extra")
    print(header)
    print("-" * len(header))
    for key, label, prob, x0 in _cases(names):
        for method in methods:
            times, res = [], None
            for r in range(repeats):
                opts = dict(METHOD_OPTIONS[method])
                if method != "chance-open":
                    opts["rng"] = 100 + r
                t0 = time.perf_counter()
                out = sreach_point(prob, x0, method, **opts)
                times.append(time.perf_counter() - t0)
                if res is None:
                    res = out
            mc = res.validate(100_000, rng=7).probability if res.controller is not None else None
            t_med = statistics.median(times)
            pub_p, pub_mc, pub_t, _src = PUBLISHED[(key, method)]
            speed = None if pub_t is None else pub_t / t_med
            e = res.extra
            if method == "genzps-open":
                note = f"init={e.get('init')} it={e.get('iterations')} evals={e.get('evaluations')} pts={e.get('n_points_opt')}"
            elif method == "particle-open":
                note = f"MILP Σz/n={e.get('scenario_value', float('nan')):.2f} in-sample={e.get('in_sample', float('nan')):.2f}"
            elif method == "voronoi-open":
                note = (f"K={e.get('n_particles')} undersampled={e.get('undersampled_value', float('nan')):.3f} "
                        f"kmeans {e.get('kmeans_time', 0):.1f}s milp {e.get('milp_time', 0):.1f}s")
            else:
                note = "certificate (lower bound)"
            if res.status != "optimal":
                note += f" [{res.status}]"
            err = res.error
            cons = e.get("conservative", res.probability if res.is_lower_bound else None)
            print(f"{label:<19} {method:<14} {res.probability:>6.3f} {_fmt(err, '.1e'):>7} {_fmt(cons):>7} "
                  f"{_fmt(mc):>6} {t_med:>8.3f} {times[0]:>8.3f} | {_fmt(pub_p, '.2f'):>5} {_fmt(pub_mc, '.2f'):>6} "
                  f"{_fmt(pub_t, '.3f'):>8} {_fmt(speed, '.1f'):>8}  {note}")
        print()
    print("prob: the method's value (certificate for chance-open; estimate for the others, whose")
    print("error is Genz's 3 s.e. / Hoeffding); conserv = prob − error (SReachTools' voronoi value);")
    print("particle/voronoi prob are re-evaluations on fresh samples (SReachTools prints the MILP Σz/n).")
    print("speed-up = published time / median measured time (different hardware and software).")


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=3, help="runs per method (median time reported)")
    ap.add_argument("--problems", nargs="+", default=["cwh", "dubins"], choices=["cwh", "dubins"])
    args = ap.parse_args()
    if args.repeats < 1:
        raise SystemExit("--repeats: expected a positive integer")
    run(args.repeats, args.problems)


if __name__ == "__main__":
    main()
