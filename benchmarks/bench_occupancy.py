"""Timings of probabilistic occupancy, occupied sets and target capture (§3.5–3.6).

    python benchmarks/bench_occupancy.py [--repeats 3] [--quick]

Prints medians over repeats (indicative: shared machine). The dissertation's own times
(MATLAB, 2019 hardware, §3.6.4) are the reference bar for target capture: 5.32 s (Gaussian,
T = 20) and 488.55 s (exponential, T = 9; 0.81 s per evaluation of (3.56)).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from safety_filters.reach.occupancy import OccupancyFunction, OccupiedSetPredictor
from safety_filters.reach.target_capture import capture_problem, target_capture
from sreach_gym.models import Gaussian
from sreach_gym.models.obstacle import ConvexShape, RigidBodyObstacle

TS = 0.25
A = np.block([[np.eye(2), TS * np.eye(2)], [np.zeros((2, 2)), np.eye(2)]])
F = np.vstack([TS**2 / 2 * np.eye(2), TS * np.eye(2)])
C = np.hstack([np.eye(2), np.zeros((2, 2))])
COV = np.array([[2.60, 0.09], [0.09, 0.58]])


def obstacle(shape):
    return RigidBodyObstacle(A, F, Gaussian([3, -3], COV), shape, C=C, x0=[10, 25, 0, 0])


def median_time(fn, repeats):
    ts = []
    out = None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts), out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="smaller grids (a smoke run)")
    args = ap.parse_args(argv)
    R = args.repeats
    n_grid = 60 if args.quick else 200
    tau = 8

    print("== occupancy maps: phi on an n x n grid, tau = 8, obstacle of §3.7.3 ==")
    shapes = {
        "ball r=2 (quadrature)": (ConvexShape.ball(2.0), "auto"),
        "box 1x0.5 ⊕ ball 0.5 (quadrature)": (ConvexShape.box([1.0, 0.5]).minkowski_sum(0.5), "auto"),
        "box 1x0.5 (genz, ±1e-3)": (ConvexShape.box([1.0, 0.5]), "genz"),
        "ball r=2 (monte-carlo, ±1e-2)": (ConvexShape.ball(2.0), "monte-carlo"),
    }
    for name, (shape, method) in shapes.items():
        obs = obstacle(shape)
        mu = obs.position_mean(tau)
        n = {"auto": n_grid, "genz": max(n_grid // 5, 10), "monte-carlo": 10}[method]
        xs = np.linspace(mu[0] - 6, mu[0] + 6, n)
        ys = np.linspace(mu[1] - 4, mu[1] + 4, n)
        P = np.array(np.meshgrid(xs, ys)).reshape(2, -1).T
        phi = OccupancyFunction(obs, tau, method=method, accuracy=1e-3 if method == "genz" else 1e-2, rng=0)
        t, _ = median_time(lambda: phi(P), R)
        print(f"  {name:40s} {P.shape[0]:7d} points  {t:8.3f} s  ({1e6 * t / P.shape[0]:7.1f} µs/point)")

    print("== occupied sets (alpha = 0.01): offline template per tau, online translation per step ==")
    for method, dirs in (("minkowski", 32), ("projection", 32), ("projection", 16)):
        obs = obstacle(2.0)
        t_off, pred = median_time(lambda: OccupiedSetPredictor(obs, 0.01, [4, 8, 13], method=method, directions=dirs), R)
        x1 = np.array([20.0, 15.0, 1.0, -1.0])
        n_on = 2000
        t = time.perf_counter()
        for _ in range(n_on):
            pred.halfspaces(x1)
        t_hs = (time.perf_counter() - t) / n_on / 3
        t = time.perf_counter()
        for _ in range(200):
            pred.at(x1)
        t_at = (time.perf_counter() - t) / 200 / 3
        print(f"  {method:10s} K={dirs:2d}: offline {t_off / 3:7.3f} s/tau   online halfspaces {1e6 * t_hs:6.1f} µs/tau"
              f"   online OccupiedSet {1e6 * t_at:7.1f} µs/tau")

    print("== target capture (3.49): all tau, optimisation only (Monte Carlo validation apart) ==")
    ref = {"gaussian": 5.32, "exponential": 488.55}
    for case in ("gaussian", "exponential"):
        prob = capture_problem(case)
        t, res = median_time(lambda: target_capture(prob["target"], prob["robot"], prob["robot_x0"], prob["horizon"],
                                                    mc_samples=0), R)
        print(f"  {case:11s} T={prob['horizon']:2d}: {t:6.2f} s (dissertation {ref[case]:7.2f} s, ratio "
              f"{ref[case] / t:6.1f}x)  tau*={res.tau} x*=[{res.position[0]:.4f}, {res.position[1]:.4f}] "
              f"p={res.probability:.4f}  [{res.method}]")
        phi = OccupancyFunction(prob["target"], res.tau, smooth=True)
        Y = res.position + np.random.default_rng(0).normal(scale=0.05, size=(1000, 2))
        t1, _ = median_time(lambda: phi(Y), R)
        print(f"      one CapturePr evaluation: {1e6 * t1 / 1000:7.1f} µs (batched over 1000; dissertation "
              f"{'1.6 ms' if case == 'gaussian' else '0.81 s'})")


if __name__ == "__main__":
    main()
