"""Stochastic reach sets for a named problem and method, with plots and a Monte Carlo check.

Methods: ``chance-open``, ``genzps-open``, ``lag-under``, ``lag-over`` (through
``safety_filters.reach.sreach_set`` when this build has it; otherwise the Lagrangian methods
through ``lag_under`` / ``lag_over``) and ``dynprog`` (the grid dynamic program
``sreach_dynprog``, state dimension ≤ 4; its level set is an approximation, not a certified
set).

For ray-shooting sets the open-loop controller certified at each vertex is simulated
(``--mc`` trajectories) and its certificate compared with the Monte Carlo rate: a certificate
above MC + 3 standard errors is reported as a failure (exit status 1).

Writes ``<out>/<problem>_<method>.png`` (the set's 2-D projection or slice on ``--dims``
over the initial tube set T_0) and ``<out>/<problem>_<method>.json`` (a summary). An empty
set is reported with the reason the method gives (``message``: e.g. the step at which the
Lagrangian recursion emptied out, or the most-safe bound below alpha).

Bad ``--problem-kwargs`` (an unknown keyword, a bad value) and ``--init-set`` (an index
outside the state) are usage errors (exit status 2) that name the valid choices.

Examples::

    sreach-verify --problem cwh --method chance-open
    sreach-verify --problem double-integrator --method dynprog --x-step 0.05 --u-step 0.1
    sreach-verify --problem chain --problem-kwargs '{"n": 2, "noise_var": 0.001}' --method lag-under --alpha 0.8
    sreach-verify --problem chain --problem-kwargs '{"n": 2}' --method lag-under   # empty: says why
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

from typing import Any, Dict

from .options import json_object, nonnegative_int, positive_int, probability

#: name → (factory in sreach_gym.models.problems, default alpha, default initial-state slice)
PROBLEMS = {
    "cwh": ("cwh", 0.8, {2: 0.0, 3: 0.0}),  # zero initial velocity (P1)
    "anesthesia": ("anesthesia", 0.99, None),
    "dubins": ("dubins", 0.8, None),
    "chain": ("chain_of_integrators", 0.8, None),
    "double-integrator": ("double_integrator", 0.8, None),
}
METHODS = ("chance-open", "genzps-open", "lag-under", "lag-over", "dynprog")


def _sreach_set():
    """``sreach_set`` when this build has it, else ``None``."""
    try:
        from safety_filters.reach import sreach_set

        return sreach_set
    except ImportError:
        pass
    try:
        from safety_filters.reach.sets import sreach_set

        return sreach_set
    except ImportError:
        return None


def _directions(k, free_dim):
    from safety_filters.reach import circle_directions, sphere_directions

    return circle_directions(k) if free_dim == 2 else sphere_directions(free_dim, k)


def compute(prob, method, alpha, args, init_set):
    """Run the method; return (result, kind, summary dict)."""
    n = prob.state_dim
    t0 = time.perf_counter()
    if method == "dynprog":
        from safety_filters.reach import sreach_dynprog

        res = sreach_dynprog(prob, args.x_step, args.u_step)
        level = res.level_set(alpha)
        vmax = float(res.values[0].max())
        summary = {"grid": [len(a) for a in res.axes], "level_set_vertices": int(0 if level.is_empty() else len(level.vertices())),
                   "max_value": vmax}
        if level.is_empty():
            summary["message"] = f"dynprog: no grid state has V_0 >= alpha = {alpha} (max V_0 = {vmax:.4f})"
        return (res, level), "dynprog", summary, time.perf_counter() - t0
    sreach_set = _sreach_set()
    if sreach_set is not None:
        kw = {"progress": True}
        if init_set and method in ("chance-open", "genzps-open"):
            kw["init_set"] = init_set
        if args.directions is not None and method != "lag-under":
            free = n - (len(init_set) if init_set and "init_set" in kw else 0)
            kw["directions"] = _directions(args.directions, free)
        if args.time_budget is not None and method in ("chance-open", "genzps-open"):
            kw["time_budget"] = args.time_budget
        res = sreach_set(prob, alpha, method=method, **kw)
        summary = {"status": res.status, "message": res.message, "vertices": int(res.vertices.shape[0]),
                   "directions": f"{res.directions_done}/{res.directions_total}", "volume": res.volume(),
                   "most_safe_probability": res.most_safe_probability}
        return res, "set", summary, time.perf_counter() - t0
    if method not in ("lag-under", "lag-over"):
        raise SystemExit(f"--method {method}: needs safety_filters.reach.sreach_set, which this build lacks "
                         "(available: lag-under, lag-over, dynprog)")
    from safety_filters.reach import lag_over, lag_under

    res = (lag_under if method == "lag-under" else lag_over)(prob, alpha)
    P = res.polytope
    summary = {"status": res.status, "message": res.message, "vertices": int(0 if res.is_empty else len(P.vertices()))}
    return res, "lagrangian", summary, time.perf_counter() - t0


def build_problem(ap: argparse.ArgumentParser, name: str, kwargs: Dict[str, Any]):
    """The named problem built with ``kwargs``; ``ap.error`` (exit 2) when the factory refuses them
    (the factories name the unknown keyword and the valid ones)."""
    from sreach_gym.models import problems

    factory = PROBLEMS[name][0]
    try:
        return getattr(problems, factory)(**kwargs)
    except (TypeError, ValueError) as exc:
        message = str(exc)
        ap.error(f"--problem-kwargs: {message if message.startswith(factory + ':') else f'{factory}: {message}'}")


def parse_init_set(ap: argparse.ArgumentParser, raw: Dict[str, Any], prob) -> Dict[int, float]:
    """``--init-set`` as ``{state index: value}``; ``ap.error`` for an index outside the state or
    a value that is not a finite number."""
    n = prob.state_dim
    valid = f"state indices 0..{n - 1} of {prob.name} (state dimension {n})"
    out: Dict[int, float] = {}
    for key, value in raw.items():
        try:
            i = int(key)
        except ValueError:
            ap.error(f"--init-set: key {key!r} is not a state index; expected {valid}")
        if not 0 <= i < n:
            ap.error(f"--init-set: index {i} is outside the state; expected {valid}")
        if isinstance(value, bool) or not isinstance(value, (int, float)) or value != value or abs(value) == float("inf"):
            ap.error(f"--init-set: the value of index {i} must be a finite number, got {value!r}")
        out[i] = float(value)
    return out


def monte_carlo_check(prob, res, n_samples, max_vertices, seed):
    """Simulate the controllers certified at (up to ``max_vertices``) vertices."""
    import numpy as np

    from sreach_gym.models import simulate

    rows, ok = [], True
    ctrls = getattr(res, "vertex_controllers", None) or []
    idx = [i for i, c in enumerate(ctrls) if c is not None][:max_vertices]
    for i in idx:
        x0 = res.vertices[i]
        sim = simulate(prob.system, x0, prob.horizon, ctrls[i], n_samples=n_samples, rng=seed + i,
                       tube=prob.tube, keep_states=False)
        bound = float(res.vertex_bounds[i])
        good = not np.isfinite(bound) or bound <= sim.probability + 3 * sim.standard_error
        ok &= good
        rows.append({"vertex": i, "bound": bound, "mc": float(sim.probability), "ok": bool(good)})
    return rows, ok


def plot(prob, method, res, kind, dims, init_set, alpha, path, empty_reason: str = ""):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(figsize=(5.5, 5))
    n = prob.state_dim
    fixed = None
    if n > 2:
        others = [i for i in range(n) if i not in dims]
        fixed = np.array([(init_set or {}).get(i, 0.0) for i in others])
    prob.tube[0].plot(ax=ax, dims=dims, fixed=fixed, alpha=0.12, color="tab:blue", label="T_0")
    if kind == "set":
        res.plot(ax=ax, dims=dims, color="tab:orange", alpha=0.6, label=f"{method}, alpha={alpha}")
    elif kind == "lagrangian":
        if not res.is_empty:
            res.polytope.plot(ax=ax, dims=dims, fixed=fixed, color="tab:orange", alpha=0.6, label=f"{method}, alpha={alpha}")
    else:
        dp, level = res
        if n == 2:
            X, Y = np.meshgrid(dp.axes[0], dp.axes[1], indexing="ij")
            cs = ax.contourf(X, Y, dp.values[0], levels=np.linspace(0, 1, 11), cmap="viridis", alpha=0.8)
            fig.colorbar(cs, ax=ax, label="V_0 (grid DP)")
            ax.contour(X, Y, dp.values[0], levels=[alpha], colors="red")
        elif not level.is_empty():
            V = level.vertices()[:, list(dims)]
            ax.scatter(V[:, 0], V[:, 1], s=4, color="tab:orange", label=f"level set {alpha} (vertices)")
    ax.set_xlabel(f"x[{dims[0]}]")
    ax.set_ylabel(f"x[{dims[1]}]")
    ax.set_title(f"{prob.name}: {method}, alpha = {alpha}", fontsize=10)
    if empty_reason:  # the picture of an empty set says why it is empty
        import textwrap

        ax.text(0.5, 0.5, "EMPTY SET\n" + textwrap.fill(empty_reason, 48), transform=ax.transAxes, ha="center",
                va="center", fontsize=8, color="tab:red", bbox=dict(facecolor="white", alpha=0.85, edgecolor="tab:red"))
    ax.legend(fontsize=8, loc="best")
    ax.autoscale_view()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _shown(value: Any) -> Any:
    """A summary value as printed: floats to 4 significant digits after the point (the JSON file
    keeps them in full)."""
    if isinstance(value, float):
        return f"{value:.4g}" if abs(value) >= 1e-3 or value == 0 else f"{value:.3e}"
    return value


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="sreach-verify", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--problem", default="cwh", choices=sorted(PROBLEMS))
    ap.add_argument("--problem-kwargs", type=json_object, default={},
                    help='JSON kwargs of the problem factory, e.g. \'{"n": 2}\'')
    ap.add_argument("--method", default="chance-open", choices=METHODS)
    ap.add_argument("--alpha", type=probability, default=None, help="probability level in (0, 1) (default: the problem's)")
    ap.add_argument("--directions", type=positive_int, default=None, help="number of ray-shooting / support directions")
    ap.add_argument("--init-set", type=json_object, default=None,
                    help='JSON {index: value} slice of initial states (default for cwh: {"2": 0, "3": 0})')
    ap.add_argument("--time-budget", type=float, default=None, help="seconds (ray shooting is anytime)")
    ap.add_argument("--x-step", type=float, default=0.05, help="dynprog state grid step")
    ap.add_argument("--u-step", type=float, default=0.1, help="dynprog input grid step")
    ap.add_argument("--dims", type=int, nargs=2, default=(0, 1), help="coordinates to plot")
    ap.add_argument("--mc", type=nonnegative_int, default=20_000, help="Monte Carlo samples per vertex check (0: skip)")
    ap.add_argument("--mc-vertices", type=nonnegative_int, default=8, help="vertices checked by Monte Carlo")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="results/verify")
    args = ap.parse_args(argv)

    _, default_alpha, default_slice = PROBLEMS[args.problem]
    prob = build_problem(ap, args.problem, args.problem_kwargs)
    alpha = default_alpha if args.alpha is None else args.alpha
    init_set = default_slice if args.init_set is None else parse_init_set(ap, args.init_set, prob)
    dims = tuple(args.dims)
    if not all(0 <= d < prob.state_dim for d in dims) or dims[0] == dims[1]:
        ap.error(f"--dims: expected two distinct state indices 0..{prob.state_dim - 1} of {prob.name}, got {list(dims)}")

    try:
        res, kind, summary, dt = compute(prob, args.method, alpha, args, init_set)
    except (TypeError, ValueError) as exc:  # the method refuses this problem / alpha / slice
        ap.error(f"--method {args.method}: {exc}")
    summary = {"problem": prob.name, "method": args.method, "alpha": alpha, "seconds": dt, **summary}
    ok = True
    if args.mc > 0 and kind == "set":
        summary["monte_carlo"], ok = monte_carlo_check(prob, res, args.mc, args.mc_vertices, args.seed)
    os.makedirs(args.out, exist_ok=True)
    stem = os.path.join(args.out, f"{args.problem}_{args.method}")
    empty = summary.get("status") == "empty" or summary.get("level_set_vertices") == 0
    reason = (summary.get("message") or "the method certified no state at this alpha") if empty else ""
    plot(prob, args.method, res, kind, dims, init_set, alpha, stem + ".png", reason)
    with open(stem + ".json", "w") as f:
        json.dump(summary, f, indent=2, default=float)
    for k, v in summary.items():
        if k not in ("monte_carlo", "message"):
            print(f"{k:24s} {_shown(v)}")
    if empty:
        print(f"EMPTY SET: {reason}")
    elif summary.get("message"):
        print(f"{'message':24s} {summary['message']}")
    for r in summary.get("monte_carlo", []):
        print(f"  vertex {r['vertex']:3d}: certificate {r['bound']:.4f}  MC ({args.mc}) {r['mc']:.4f}  "
              f"{'ok' if r['ok'] else 'CERTIFICATE ABOVE MONTE CARLO'}")
    print(f"wrote {stem}.png, {stem}.json")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
