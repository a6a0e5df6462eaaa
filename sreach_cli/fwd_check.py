"""Forward-reachability and certified-synthesis checks on CWH (helpers of :mod:`sreach_cli.demo`).

1. Forward stochastic reachability of the CWH deputy closed with an LQR gain (SReachTools'
   ``cwhSReachFwd`` cases): Genz-QMC probabilities vs Monte Carlo with the shared vectorised
   simulator.
2. Certified controller synthesis from x0 = [−0.75, −0.75, 0, 0] with every point method that
   is available (chance-open, chance-affine, genzps-open, particle-open, voronoi-open):
   certificate or estimate, Monte Carlo value, solve time; a plot of Monte Carlo trajectories
   of the chance-open plan inside the line-of-sight cone.

Each check function prints its table and returns whether every probability agreed with Monte
Carlo within its stated error.
"""

from __future__ import annotations

import os
import time

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import scipy.linalg  # noqa: E402
from tqdm import tqdm  # noqa: E402

from safety_filters.reach import POINT_METHODS, sreach_fwd, sreach_point  # noqa: E402
from sreach_gym.models import Gaussian, LinearSystem, Polytope, TargetTube, problems, simulate  # noqa: E402

from .tables import table  # noqa: E402

__all__ = ["lqr_closed_loop", "table", "forward_reachability", "point_methods"]


def lqr_closed_loop(prob):
    A, B = prob.system.state_matrix(), prob.system.input_matrix()
    S = scipy.linalg.solve_discrete_are(A, B, 0.01 * np.eye(4), np.eye(2))
    K = np.linalg.solve(np.eye(2) + B.T @ S @ B, B.T @ S @ A)
    return LinearSystem(A - B @ K, disturbance=prob.system.disturbance)


def forward_reachability(n_samples, seed):
    prob = problems.cwh()
    sys_cl = lqr_closed_loop(prob)
    box = Polytope.box(-0.05 * np.ones(4), 0.05 * np.ones(4))
    cone = Polytope(prob.tube[0].A, np.array([0, 0, 10, 0.5, 0.5, 0.5, 0.5]))
    tube10 = TargetTube.reach_avoid(cone, box, 10)
    cases = [
        ("A: state-prob, x0 fixed, k=23", "state-prob", np.array([-10.0, 10, 0, 0]), 23, box, 0.86),
        ("B: state-prob, x0 ~ N(., 0.1 I)", "state-prob", Gaussian([-10.0, 10, 0, 0], 0.1 * np.eye(4)), 23, box, 0.71),
        ("C: concat-prob, x0 fixed, k=10", "concat-prob", np.array([0.0, -1, 0, 0]), 10, tube10, 0.31),
        ("D: concat-prob, x0 ~ N(., 1e-3 I)", "concat-prob", Gaussian([0.0, -1, 0, 0], 1e-3 * np.eye(4)), 10, tube10, 0.07),
    ]
    rows = []
    for name, mode, x0, k, target, published in tqdm(cases, desc="forward reachability", leave=False):
        t0 = time.perf_counter()
        p, _ = sreach_fwd(mode, sys_cl, x0, k, target, accuracy=1e-3, rng=seed)
        dt = time.perf_counter() - t0
        if mode == "state-prob":
            sim = simulate(sys_cl, x0, k, n_samples=n_samples, rng=seed + 1)
            p_mc = float(np.mean(target.contains(sim.states[:, -1])))
        else:
            p_mc = simulate(sys_cl, x0, k, n_samples=n_samples, rng=seed + 1, tube=target, keep_states=False).probability
        se = np.sqrt(max(p_mc * (1 - p_mc), 1e-6) / n_samples)
        ok = abs(p.probability - p_mc) <= p.error + 3 * se
        rows.append([name, f"{p.probability:.4f} ± {p.error:.1e}", f"{p_mc:.4f}", f"{published:.2f}",
                     f"{dt * 1e3:.1f}", "yes" if ok else "NO"])
    print("\nForward stochastic reachability, CWH + LQR (Genz QMC vs Monte Carlo)")
    table(rows, ["case", "P (Genz)", f"MC ({n_samples})", "SReachTools", "ms", "agree (3σ)"])
    return all(r[-1] == "yes" for r in rows)


def point_methods(n_samples, seed, out):
    prob = problems.cwh()
    x0 = np.array([-0.75, -0.75, 0.0, 0.0])
    options = {
        "chance-affine": {"max_input_viol_prob": 1e-2},
        "chance-affine-uni": {"max_input_viol_prob": 1e-2},
        "particle-open": {"n_particles": 50, "rng": seed},
        "voronoi-open": {"rng": seed},
        "genzps-open": {"rng": seed},
    }
    rows, sound, best = [], True, None
    for method in tqdm(POINT_METHODS, desc="point methods", leave=False):
        try:
            t0 = time.perf_counter()
            r = sreach_point(prob, x0, method=method, **options.get(method, {}))
            dt = time.perf_counter() - t0
        except ImportError:
            continue  # method not available in this build
        if not r.success:
            rows.append([method, "-", r.status, "-", f"{dt:.3f}", "-"])
            continue
        sim = r.validate(n_samples, rng=seed + 2, saturate=not r.controller.is_open_loop)
        se = sim.standard_error
        if r.is_lower_bound:
            ok = r.probability <= sim.probability + 3 * se
            sound &= ok
            kind, check = "certificate", "yes" if ok else "NO"
        else:
            kind, check = f"estimate ± {r.error:.2g}", "-"
        rows.append([method, f"{r.probability:.4f}", kind, f"{sim.probability:.4f}", f"{dt:.3f}", check])
        if method == "chance-open":
            best, best_mc = r, sim.probability
    print("\nCertified controller synthesis, CWH P1, x0 = [-0.75, -0.75, 0, 0]")
    table(rows, ["method", "probability", "kind", f"MC ({n_samples})", "seconds", "cert <= MC+3σ"])
    if best is not None:
        sim = simulate(prob.system, x0, prob.horizon, best.controller, n_samples=2000, rng=seed + 3, tube=prob.tube)
        fig, ax = plt.subplots(figsize=(5, 5))
        prob.tube[0].plot(ax=ax, dims=(0, 1), fixed=np.zeros(2), alpha=0.15, color="tab:blue", label="line-of-sight cone")
        prob.tube[-1].plot(ax=ax, dims=(0, 1), fixed=np.zeros(2), alpha=0.5, color="tab:green", label="docking box")
        for traj, ok in zip(sim.states[:200], sim.in_tube[:200]):
            ax.plot(traj[:, 0], traj[:, 1], color="tab:gray" if ok else "tab:red", lw=0.5, alpha=0.6)
        ax.set_xlim(-1.2, 1.2)
        ax.set_ylim(-1.2, 0.2)
        ax.set_xlabel("x")
        ax.set_ylabel("y")
        ax.set_title(f"chance-open: certificate {best.probability:.3f}, MC ({n_samples}) {best_mc:.3f}")
        ax.legend(loc="lower right", fontsize=8)
        os.makedirs(out, exist_ok=True)
        path = os.path.join(out, "cwh_chance_open_trajectories.png")
        fig.savefig(path, dpi=120, bbox_inches="tight")
        plt.close(fig)
        print(f"\nwrote {path}")
    return sound
