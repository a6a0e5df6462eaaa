"""``genzps-open`` reach sets: ray shooting with a bisection on θ between the chance-open set
(lower bracket, certified) and the boundary of T_0 (upper bracket); a point is accepted iff the
genzps-open point optimisation from it gives a conservative value (estimate − error) ≥ α. An
approximation, not a certificate (see the package docstring)."""

from __future__ import annotations

import time
from typing import Any, Dict

import numpy as np

from sreach_gym.models.polytope import Polytope

from ..executors import dispatch, progress_bar
from .chance_open import RayLP, certify, chance_open_set, most_safe, open_loop_controller
from .result import hull_result

__all__ = ["genzps_open_set"]


def _genzps_point(spec, x, seed):
    from ..genzps_open import solve as genzps_solve

    res = genzps_solve(spec["problem"], x, accuracy=spec["accuracy"], thresh=spec["thresh"],
                       rng=np.random.default_rng([abs(int(v)) for v in seed]), init=spec.get("init", "auto"))
    if res.controller is None:
        return None, 0.0
    return np.array(res.controller.d, dtype=float), float(res.lower)


def _genzps_direction(spec, idx, xa, d, th_lo, th_hi, seed):
    alpha, tol = spec["alpha"], spec["tol_bisect"]
    best = None  # (θ, U, conservative)
    k = 0
    while th_hi - th_lo > tol:
        mid = 0.5 * (th_lo + th_hi)
        U, val = _genzps_point(spec, xa + mid * d, [int(seed), int(idx), k])
        k += 1
        if U is not None and val >= alpha:
            th_lo, best = mid, (mid, U, val)
        else:
            th_hi = mid
    return idx, th_lo, best, k


def genzps_batch(spec, tasks):
    """Bisection (genzps-open) for tasks [(index, xa, d, θ_lb, θ_ub, seed)]."""
    return [_genzps_direction(spec, *task) for task in tasks]


def _ray_to_polytope(A, b, x, d):
    """max θ ≥ 0 with A(x + θ d) ≤ b (∞ if unbounded along d)."""
    ad = A @ d
    slack = b - A @ x
    pos = ad > 1e-12
    if not np.any(pos):
        return np.inf
    return max(0.0, float(np.min(slack[pos] / ad[pos])))


def _lower_bracket_point(problem, alpha, pwa_accuracy, sl, A0, b0, ray, xa, d, lo):
    """The chance-open (certified) point xa + λ lo d, backing off toward xa; (ray, point) with
    point = (x, U, bound) or None."""
    if ray is None:
        ray = RayLP(problem, alpha, pwa_accuracy, sl, A0, b0)
    for lam in (1.0, 1 - 1e-6, 1 - 1e-3, 0.99, 0.9, 0.5, 0.0):
        x = xa + lam * lo * d
        U = ray.feasible_input(sl.to_y(x))
        b = certify(problem, ray.certify_lp, x, U)
        if b >= alpha:
            return ray, (x, U, b)
    return ray, None


def genzps_open_set(problem, alpha, D, sl, A0, b0, compute_style, pwa_accuracy, run, accuracy, tol_bisect, rng):
    n = problem.state_dim
    t_start = run["t_start"]
    common = dict(method="genzps-open", alpha=alpha, problem=problem, slice_basis=(sl.c, sl.Z) if sl.r < n else None)
    extra: Dict[str, Any] = {"accuracy": accuracy, "tol_bisect": tol_bisect}
    thresh = min(1.0, alpha + 1.2 * accuracy)
    spec = {"problem": problem, "alpha": alpha, "accuracy": accuracy, "thresh": thresh, "tol_bisect": tol_bisect}
    seed = int(np.random.default_rng(rng).integers(2**31 - 1))
    # lower bracket: the chance-open set (alpha >= 0.5), its anchor = the most-safe state
    lower = None
    if alpha >= 0.5:
        lower = chance_open_set(problem, alpha, D, sl, A0, b0, compute_style, pwa_accuracy,
                                dict(run, executor=None, time_budget=None, progress=False, t_start=time.perf_counter()))
        extra["chance_open"] = lower
    has_lower = lower is not None and not lower.is_empty
    ms = lower.most_safe_state if lower is not None else None
    if ms is None:
        m = most_safe(problem, pwa_accuracy, sl, A0, b0)
        ms = m[0] if m is not None else sl.to_x(Polytope(A0, b0, dim=sl.r).chebyshev_center()[0])
    xa = np.asarray(ms, dtype=float)
    # the anchor is evaluated without the early stop at thresh: its value is the reported
    # most-safe (conservative) probability
    Ua, pa = _genzps_point(dict(spec, thresh=1.0), xa, [seed, 1 << 20, 0])
    extra["anchor_conservative"] = pa
    if (Ua is None or pa < alpha) and not has_lower:
        return hull_result([], [], [], [], n, most_safe_state=xa, most_safe_probability=pa, status="empty",
                           solve_time=time.perf_counter() - t_start, directions_total=len(D),
                           message=f"genzps-open: the conservative Genz value at the anchor is {pa:.4f} < alpha "
                                   "(an approximation: the set may still be non-empty)", extra=extra, **common)
    Zd = D @ sl.Z.T  # (k, n) full-space directions
    T0 = problem.tube[0]
    inside = has_lower and lower.polytope.contains(xa, tol=1e-7)
    lows = [min(_ray_to_polytope(T0.A, T0.b, xa, d), _ray_to_polytope(lower.polytope.A, lower.polytope.b, xa, d))
            if inside else 0.0 for d in Zd]
    tasks = [(i, xa, d, lows[i], _ray_to_polytope(T0.A, T0.b, xa, d), seed) for i, d in enumerate(Zd)]
    bar = progress_bar(len(tasks), run["progress"], "genzps-open directions")
    try:
        res, info = dispatch(genzps_batch, spec, spec, tasks, run["executor"], run["time_budget"], t_start, bar,
                             run["pool_threshold"], run["max_workers"], first_batch=2)
    finally:
        bar.close()
    extra.update(info)
    points, ctrls, bounds, kinds = [], [], [], []
    if Ua is not None and pa >= alpha:
        points.append(xa), ctrls.append(open_loop_controller(problem, Ua)), bounds.append(pa)
        kinds.append("anchor:genzps")
    n_evals, ray = 0, None
    for idx, th, best, k in sorted(res, key=lambda t: t[0]):
        n_evals += k
        if best is not None:
            points.append(xa + th * Zd[idx]), ctrls.append(open_loop_controller(problem, best[1]))
            bounds.append(best[2]), kinds.append("genzps")
        elif has_lower:  # only the certified lower-bracket point along this direction
            ray, pt = _lower_bracket_point(problem, alpha, pwa_accuracy, sl, A0, b0, ray, xa, Zd[idx], lows[idx])
            if pt is not None:
                points.append(pt[0]), ctrls.append(open_loop_controller(problem, pt[1])), bounds.append(pt[2])
                kinds.append("chance-open")
    extra["genzps_evaluations"] = n_evals
    msg = (f"genzps-open ray shooting: {len(res)}/{len(tasks)} directions, {n_evals} genzps evaluations; "
           "vertices accepted on the conservative Genz value (estimate - error >= alpha): an approximation, "
           "not a certificate (vertex_kind 'chance-open' vertices are certified)")
    return hull_result(points, ctrls, bounds, kinds, n, most_safe_state=xa, most_safe_probability=pa,
                       status="time-budget" if info["timed_out"] else "ok", solve_time=time.perf_counter() - t_start,
                       message=msg, directions_done=len(res), directions_total=len(tasks), extra=extra, **common)
