"""Regenerate the dissertation's Fig. 3.2–3.4 (target capture) and a keep-out-set picture
like Fig. 3.7 (α-probabilistic occupied sets of three stochastic obstacles, §3.7.3).

    python scripts/figures.py --out results/figures

Writes fig3_2_capture_snapshots.png, fig3_3_capture_gaussian.png,
fig3_4_capture_exponential.png, fig3_7_keep_out_sets.png and fig_occupied_set_algorithms.png
(Alg. 3 inner/outer against Alg. 4 and the exact level set).
"""

from __future__ import annotations

import argparse
import os
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Circle, Polygon as MplPolygon, Rectangle  # noqa: E402

from safety_filters.reach.occupancy import OccupancyFunction, keep_out_sets, occupied_set  # noqa: E402
from safety_filters.reach.target_capture import capture_problem, target_capture  # noqa: E402
from sreach_gym.models import Gaussian, Polytope  # noqa: E402
from sreach_gym.models.obstacle import ConvexShape, RigidBodyObstacle  # noqa: E402
from sreach_gym.models.polytope import order_ccw  # noqa: E402


def _poly(ax, P, **kw):
    if P is None or P.is_empty():
        return
    V = order_ccw(P.vertices())
    ax.add_patch(MplPolygon(V, closed=True, **kw))


def _box(ax, P, **kw):
    lo, hi = P.bounding_box()
    ax.add_patch(Rectangle(lo, *(hi - lo), **kw))


def capture_snapshots(ax, case, res, prob, taus, rng):
    target = prob["target"]
    T = prob["horizon"]
    means = np.array([target.x0 @ target.C.T] + [target.position_mean(t) for t in range(1, T + 1)])
    ax.plot(means[:, 0], means[:, 1], "b.-", lw=1, ms=3, label=r"mean $\mu_G[\tau]$")
    steps = {s.tau: s for s in res.steps}
    a = prob["params"]["half_width"]
    for tau in taus:
        s = steps[tau]
        d = target.position_distribution(tau)
        if isinstance(d, Gaussian):
            sd = np.sqrt(np.diag(d.cov))
            xs = np.linspace(d.mean[0] - 3 * sd[0], d.mean[0] + 3 * sd[0], 120)
            ys = np.linspace(d.mean[1] - 3 * sd[1], d.mean[1] + 3 * sd[1], 120)
            X, Y = np.meshgrid(xs, ys)
            Z = d.pdf(np.column_stack([X.ravel(), Y.ravel()])).reshape(X.shape)
        else:  # as in the dissertation: the density estimated from Monte Carlo samples
            from scipy.ndimage import gaussian_filter

            S = d.sample(400_000, rng)
            lo = np.percentile(S, 0.5, axis=0)
            hi = np.percentile(S, 97, axis=0)
            H, xe, ye = np.histogram2d(S[:, 0], S[:, 1], bins=60, range=[[lo[0], hi[0]], [lo[1], hi[1]]], density=True)
            X, Y = np.meshgrid(0.5 * (xe[1:] + xe[:-1]), 0.5 * (ye[1:] + ye[:-1]), indexing="ij")
            Z = gaussian_filter(H, 1.2)
        ax.contour(X, Y, Z, levels=5, cmap="viridis", linewidths=0.8)
        _box(ax, s.reach_set, fill=False, ec="tab:blue", lw=1.2)
        ax.add_patch(Rectangle(s.position - a, 2 * a, 2 * a, fill=False, ec="tab:red", lw=1.5))
        ax.annotate(rf"$\tau={tau}$", s.position + [a, a], fontsize=7, color="tab:red")
    ax.set_title(f"{case}: optimal capture (tau* = {res.tau}, p = {res.probability:.4f})", fontsize=9)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("position x")
    ax.set_ylabel("position y")
    ax.plot([], [], color="tab:blue", lw=1.2, label=r"robot's reach set at $\tau$")  # legend keys of the boxes
    ax.plot([], [], color="tab:red", lw=1.5, label=r"optimal capture box at $\tau$")
    ax.legend(fontsize=7, loc="upper left")


def capture_curve(path, case, res, dissertation):
    fig, ax = plt.subplots(figsize=(5, 3.4))
    t = [s.tau for s in res.steps]
    ax.plot(t, [s.probability for s in res.steps], "b-o", ms=4, label="(3.51) optimum")
    mc = [s.mc_probability for s in res.steps]
    ax.plot(t, mc, "rx", ms=6, label="Monte Carlo")
    ax.axvline(dissertation["tau"], color="gray", ls=":", lw=1)
    ax.set_xlabel(r"capture time $\tau$")
    ax.set_ylabel(r"CapturePr$(\tau, \bar x_R^*[\tau])$")
    ax.set_title(f"{case}: tau* = {res.tau}, CapturePr = {res.probability:.4f} "
                 f"(dissertation {dissertation['probability']})", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=150)
    plt.close(fig)


def section_373_obstacles():
    """The three obstacles of §3.7.3 (double integrator, T = 0.25 s, Gaussian accelerations),
    augmented to the safe separation r = 2 (a ball)."""
    Ts = 0.25
    A = np.block([[np.eye(2), Ts * np.eye(2)], [np.zeros((2, 2)), np.eye(2)]])
    F = np.vstack([Ts**2 / 2 * np.eye(2), Ts * np.eye(2)])
    C = np.hstack([np.eye(2), np.zeros((2, 2))])
    cov = np.array([[2.60, 0.09], [0.09, 0.58]])
    starts = [[10, 25], [35, 5], [70, 80]]
    means = [[3, -3], [-2, 3], [-3, -5]]
    return [RigidBodyObstacle(A, F, Gaussian(m, cov), ConvexShape.ball(2.0), C=C, x0=[*s, 0, 0], name=f"obs{j + 1}")
            for j, (s, m) in enumerate(zip(starts, means))]


def keep_out_figure(path, horizon=13, alpha=1e-3):
    obstacles = section_373_obstacles()
    sets = keep_out_sets(obstacles, alpha, horizon, method="minkowski")
    fig, ax = plt.subplots(figsize=(6.2, 6))
    safe = Polytope.from_vertices([[50, 40], [40, 0], [0, -5], [10, 30]])
    _poly(ax, safe, fill=False, ec="k", lw=1.5)
    ax.add_patch(Circle((40, 35), 2, color="tab:green", alpha=0.6, label="GoalSet"))
    ax.plot(10, 0, "bs", label="robot start")
    colors = ["tab:red", "tab:pink", "k"]
    for tau in range(1, horizon + 1):
        for j, s in enumerate(sets[tau]):
            _poly(ax, s.outer, fill=False, ec=colors[j], lw=0.8, alpha=0.25 + 0.75 * tau / horizon)
    for j, o in enumerate(obstacles):
        ax.plot(*o.x0[:2], "o", color=colors[j], label=o.name)
    ax.set_xlim(-5, 75)
    ax.set_ylim(-10, 82)
    ax.set_aspect("equal")
    ax.set_title(rf"keep-out sets (Alg. 4), $\alpha = {alpha}/3$ per obstacle, $\tau = 1..{horizon}$", fontsize=9)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=150)
    plt.close(fig)


def algorithms_figure(path, alpha=0.01, taus=(4, 8, 13), directions=8):
    obs = section_373_obstacles()[0]
    fig, axes = plt.subplots(1, len(taus), figsize=(4 * len(taus), 4))
    for ax, tau in zip(axes, taus):
        P = occupied_set(obs, alpha, tau, method="projection", directions=directions)
        M = occupied_set(obs, alpha, tau, method="minkowski")
        phi = OccupancyFunction(obs, tau)
        lo, hi = M.outer.bounding_box()
        pad = 0.1 * (hi - lo)
        xs = np.linspace(lo[0] - pad[0], hi[0] + pad[0], 90)
        ys = np.linspace(lo[1] - pad[1], hi[1] + pad[1], 90)
        X, Y = np.meshgrid(xs, ys)
        Z = phi(np.column_stack([X.ravel(), Y.ravel()])).reshape(X.shape)
        ax.contour(X, Y, Z, levels=[alpha], colors="g", linewidths=1.5)
        ax.contourf(X, Y, Z, levels=12, cmap="Greys", alpha=0.5)
        _poly(ax, M.outer, fill=False, ec="tab:orange", lw=1.2, label="Alg. 4 outer")
        _poly(ax, P.outer, fill=False, ec="tab:red", lw=1.2, ls="--", label="Alg. 3 outer")
        _poly(ax, P.inner, fill=False, ec="tab:blue", lw=1.2, label="Alg. 3 inner")
        ax.plot(*P.level_points.T, "k.", ms=3)
        ax.set_title(rf"$\tau = {tau}$: level set $\phi = {alpha}$ (green), {directions} directions", fontsize=9)
        ax.set_aspect("equal")
        ax.legend(fontsize=7, loc="lower center", bbox_to_anchor=(0.5, -0.32), ncol=3)
    fig.tight_layout()
    fig.savefig(path, dpi=150)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="results/figures", help="output directory")
    ap.add_argument("--mc-samples", type=int, default=200_000, help="Monte Carlo samples per capture time")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    rng = np.random.default_rng(args.seed)
    from safety_filters.reach.target_capture import DISSERTATION_OPTIMA

    results = {}
    for case in ("gaussian", "exponential"):
        prob = capture_problem(case)
        results[case] = (prob, target_capture(prob["target"], prob["robot"], prob["robot_x0"], prob["horizon"],
                                              mc_samples=args.mc_samples, rng=rng))
    fig, axes = plt.subplots(1, 2, figsize=(11, 5))
    capture_snapshots(axes[0], "gaussian", results["gaussian"][1], results["gaussian"][0], (4, 5, 8, 14, 20), rng)
    capture_snapshots(axes[1], "exponential", results["exponential"][1], results["exponential"][0], (1, 2, 3, 6, 9), rng)
    fig.tight_layout()
    out = {}
    out["fig3_2"] = os.path.join(args.out, "fig3_2_capture_snapshots.png")
    fig.savefig(out["fig3_2"], dpi=150)
    plt.close(fig)
    out["fig3_3"] = os.path.join(args.out, "fig3_3_capture_gaussian.png")
    capture_curve(out["fig3_3"], "gaussian", results["gaussian"][1], DISSERTATION_OPTIMA["gaussian"])
    out["fig3_4"] = os.path.join(args.out, "fig3_4_capture_exponential.png")
    capture_curve(out["fig3_4"], "exponential", results["exponential"][1], DISSERTATION_OPTIMA["exponential"])
    out["fig3_7"] = os.path.join(args.out, "fig3_7_keep_out_sets.png")
    keep_out_figure(out["fig3_7"])
    out["algorithms"] = os.path.join(args.out, "fig_occupied_set_algorithms.png")
    algorithms_figure(out["algorithms"])
    for k, v in out.items():
        print(f"{k}: {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
