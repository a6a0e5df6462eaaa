"""``chance-open`` reach sets: ray shooting on the α-level chance-open LP (Alg. 6).

All LPs here are :class:`~safety_filters.reach.chance.ChanceOpenLP` — the one chance LP family —
with the initial state as columns in slice coordinates (x0 = c + Z y), T_0 ∩ slice as extra
rows, and the caller's own columns/rows (θ of the ray, R of the Chebyshev ball). See the
package docstring for the method, the anchors and the soundness argument.
"""

from __future__ import annotations

import threading
import time
import uuid
import warnings
from typing import Any, Dict, Optional

import numpy as np

from sreach_gym.models import AffineController
from sreach_gym.models.highs import SIMPLEX_OPTIONS
from sreach_gym.models.polytope import Polytope

from ..chance import ChanceOpenLP, ChanceRows, LinearRows, as_data, pwa_quantile
from ..executors import dispatch, progress_bar
from .result import hull_result
from .slices import Slice

__all__ = ["set_lp", "alpha_level_lp", "RayLP", "chance_open_set"]

#: Tube/T_0 rows of the set LPs are tightened by this (times 1 + |b|) against solver tolerance.
ROW_MARGIN = 1e-9
#: The α-level budget row is Σδ ≤ 1 − α − BUDGET_MARGIN (a-posteriori certificates ≥ α).
BUDGET_MARGIN = 1e-6
#: Backoff factors toward the anchor when a vertex's a-posteriori certificate misses α.
BACKOFF = (1 - 1e-6, 1 - 1e-4, 1 - 1e-3, 1 - 1e-2, 0.9, 0.5, 0.0)


class EmptyLevel(Exception):
    """The α-level chance rows cannot hold (Σ δ_lb > 1 − α)."""


# ============================================================================================
# the LPs: ChanceOpenLP with x0 = c + Z y as columns and T_0 ∩ slice as rows
# ============================================================================================
def _alpha_domain(data, alpha, pwa_accuracy):
    """(max_delta, budget room) of the α-level rows; ``EmptyLevel`` if Σδ_lb > 1 − α."""
    L = max(data.L, 1)
    Lr = int(np.sum(data.random_rows))
    delta_lb = max(float(pwa_accuracy) / L / 10.0, 1e-8)
    room = 1.0 - alpha - BUDGET_MARGIN
    if Lr and (room <= Lr * delta_lb * (1 + 1e-9) or 1.0 - alpha <= delta_lb * (1 + 1e-6)):
        raise EmptyLevel()
    return min(0.5, max(1.0 - alpha, 2 * delta_lb)), (room if Lr else max(room, 0.0))


def set_lp(problem, sl: Slice, A0, b0, pwa_accuracy: float, *, alpha: Optional[float] = None,
           form: str = "lambda", extra_cols: int = 0, t0_extra=None, extra_rows=(), screen: bool = True,
           risk_model=None):
    r"""The chance-open LP over (y, U, risk, extra) for the slice ``sl``.

    Tube rows g_iᵀ(Ā(c + Z y) + H U) + σ_i ℓ⁺(δ_i) ≤ h_i − g_iᵀE μ_W; rows of T_0 ∩ slice
    A0 y (+ t0_extra · extra) ≤ b0 − margin; the caller's ``extra_rows`` (after the T_0 rows).
    With ``alpha`` the PWA domain is [δ_lb, 1 − α] and the budget row Σδ ≤ 1 − α − 1e-6 is on
    (the α-level LP of (5.19)); without, the domain is [δ_lb, 0.5] and there is no budget
    (the most-safe LP (5.18)). With ``screen``, tube rows that cannot be active anywhere in the
    bounding box of T_0 ∩ slice × 𝒰^N are dropped (:meth:`ChanceRows.screen`: an exact presolve
    — such a row holds at risk δ_lb whatever the LP does, so the budget is lowered by δ_lb per
    dropped row and the LP value is unchanged); the a-posteriori certificate
    (:meth:`ChanceOpenLP.certificate`) always uses every row. ``risk_model``: whose quantile the
    PWA pieces over-approximate (:mod:`~safety_filters.reach.risk_models`; default Gaussian).
    """
    data = as_data(problem)
    max_delta, room = (0.5, None) if alpha is None else _alpha_domain(data, alpha, pwa_accuracy)
    pwa = pwa_quantile(pwa_accuracy, max(data.L, 1), max_delta, risk_model)
    rows = ChanceRows.open_loop(data, x0_variable=True).with_x_map(sl.c, sl.Z)
    n_dropped = 0
    if screen:
        keep = _screen(problem, data, rows, pwa, sl, A0, b0)
        n_dropped = int(np.sum(~keep & (rows.sigma > 0)))
        rows = rows.subset(np.flatnonzero(keep))
    t0_rows = LinearRows.make(np.full(A0.shape[0], -np.inf), b0 - ROW_MARGIN * (1.0 + np.abs(b0)), x=A0,
                              extra=t0_extra if t0_extra is not None else None)
    lp = ChanceOpenLP(data, pwa_accuracy, rows=rows, max_delta=max_delta, form=form, budget_row=alpha is not None,
                      extra_cols=extra_cols, extra_rows=[t0_rows, *extra_rows], risk_model=risk_model)
    if alpha is not None:
        lp.row_upper[lp.row_budget] = room - pwa.delta_lb * n_dropped
    lp.n_screened = int(data.L - rows.n_rows)
    lp.slice = sl
    return lp


def _screen(problem, data, rows: ChanceRows, pwa, sl, A0, b0) -> np.ndarray:
    try:
        ylo, yhi = Polytope(A0, b0, dim=sl.r).bounding_box()
        ulo, uhi = (data.input_box if data.input_box is not None
                    else problem.system.input_set.bounding_box())
    except Exception:  # pragma: no cover - screening is optional
        return np.ones(rows.n_rows, dtype=bool)
    return rows.screen(pwa, np.tile(ulo, data.N), np.tile(uhi, data.N), ylo, yhi)


def alpha_level_lp(problem, alpha: float, pwa_accuracy: float = 1e-3, form: str = "lambda",
                   risk_model=None) -> ChanceOpenLP:
    """The α-level chance-open LP of a problem (no slice): its :meth:`~ChanceOpenLP.certificate`
    is the a-posteriori bound every set vertex is checked with."""
    data = as_data(problem)
    max_delta, room = _alpha_domain(data, alpha, pwa_accuracy)
    lp = ChanceOpenLP(data, pwa_accuracy, budget_row=True, max_delta=max_delta, form=form, risk_model=risk_model)
    lp.row_upper[lp.row_budget] = room
    return lp


def _unpack(lp: ChanceOpenLP, x):
    """(U clipped to the input box, y, extra) of a solution."""
    parts = lp.unpack(x)
    U = np.clip(parts["U"], lp.data.input_lower, lp.data.input_upper)
    return U, parts["x"], parts["extra"]


def _solve(lp: ChanceOpenLP, cost=None, strategy: int = 1):
    model = lp.model(cost=cost, options=dict(SIMPLEX_OPTIONS, simplex_strategy=int(strategy)))
    return model.solve()


# ============================================================================================
# the ray-shooting LP (5.19), built once
# ============================================================================================
class RayLP:
    r"""max θ s.t. y − θ e = ȳ, x0 = c + Z y ∈ T_0, α-level chance rows — built once.

    ``solve(ȳ, e)`` changes the r row bounds (anchor) and the r coefficients of θ's column
    (direction) and re-solves from the previous basis (primal simplex: a new direction
    changes one column, a new anchor r row bounds; measured 4-5x fewer iterations than dual
    simplex on CWH and the 40-D chain).
    """

    def __init__(self, problem, alpha, pwa_accuracy, sl: Slice, A0, b0, risk_model=None):
        r = sl.r
        self.sl, self.r = sl, r
        # extra column θ; rows  y − θ e = ȳ  (θ coefficients start at −e_1)
        ray_rows = LinearRows.make(np.zeros(r), np.zeros(r), x=np.eye(r), extra=-np.eye(r)[:, :1])
        self.lp = lp = set_lp(problem, sl, A0, b0, pwa_accuracy, alpha=alpha, extra_cols=1, extra_rows=[ray_rows],
                              risk_model=risk_model)
        self.problem = problem
        cost = np.zeros(lp.n_cols)
        cost[lp.cols_extra] = -1.0  # maximise θ
        lp.col_lower[lp.cols_extra] = 0.0
        self.model = lp.model(cost=cost, options=dict(SIMPLEX_OPTIONS, simplex_strategy=4))
        self.col_theta = lp.cols_extra.start
        self.rows_eq = np.arange(lp.rows_user[1].start, lp.rows_user[1].stop, dtype=np.int32)
        self.e = np.eye(r)[0]
        self.ybar = None
        self.certify_lp = alpha_level_lp(problem, alpha, pwa_accuracy, risk_model=risk_model)

    @property
    def n_solves(self) -> int:
        return self.model.n_solves

    def _set(self, ybar, e):
        if self.ybar is None or np.any(ybar != self.ybar):
            self.model.set_row_bounds(self.rows_eq, ybar, ybar)
            self.ybar = np.array(ybar, dtype=float)
        for j in np.flatnonzero(e != self.e):
            self.model.highs.changeCoeff(int(self.rows_eq[j]), self.col_theta, float(-e[j]))
        self.e = np.array(e, dtype=float)

    def solve(self, ybar, e):
        """(status, θ, U) of (5.19) from anchor ȳ along e (slice coordinates)."""
        self._set(ybar, e)
        sol = self.model.solve()
        if not sol.ok:
            return str(sol.status), 0.0, None
        U, _, ext = _unpack(self.lp, sol.x)
        return "optimal", max(0.0, float(ext[0])), U

    def feasible_input(self, y):
        """An α-level feasible U at the fixed point y (θ fixed to 0), or None."""
        self.model.set_col_bounds([self.col_theta], 0.0, 0.0)
        try:
            st, _, U = self.solve(y, self.e)
        finally:
            self.model.set_col_bounds([self.col_theta], 0.0, np.inf)
        return U if st == "optimal" else None


# ============================================================================================
# anchors: (5.18), (5.20), mve
# ============================================================================================
def most_safe(problem, pwa_accuracy, sl, A0, b0, risk_model=None):
    """(5.18): min Σδ over (y, U, δ, z) with PWA on [δ_lb, 0.5]. Returns (x, U, bound) or None."""
    lp = set_lp(problem, sl, A0, b0, pwa_accuracy, risk_model=risk_model)
    sol = _solve(lp)
    if not sol.ok:
        return None
    U, y, _ = _unpack(lp, sol.x)
    x0 = sl.to_x(y)
    bound, _ = lp.certificate(x0, U)
    return x0, U, bound


def _cheby(problem, alpha, pwa_accuracy, sl, A0, b0, risk_model=None):
    """(5.20): max R s.t. a_iᵀ x0 + R ‖Zᵀ a_i‖ ≤ b_i, α-level chance rows. Returns (y, R) or None."""
    col = np.linalg.norm(A0, axis=1).reshape(-1, 1)
    lp = set_lp(problem, sl, A0, b0, pwa_accuracy, alpha=alpha, extra_cols=1, t0_extra=col, risk_model=risk_model)
    cost = np.zeros(lp.n_cols)
    cost[lp.cols_extra] = -1.0
    lp.col_lower[lp.cols_extra] = 0.0
    sol = _solve(lp, cost)
    if not sol.ok:
        return None
    _, y, ext = _unpack(lp, sol.x)
    return y, float(ext[0])


def _mve(problem, alpha, pwa_accuracy, sl, A0, b0, risk_model=None):
    r"""Centre of the maximum-volume ellipsoid {ȳ + E u : ‖u‖ ≤ 1} ⊆ T_0 ∩ slice whose centre
    satisfies the α-level chance rows (log det E, cvxpy + Clarabel). Returns (ȳ, E) or None.

    The chance rows are taken in ChanceOpenLP's ``form="epigraph"`` (same PWA, same knots, so
    the same feasible x0 as the λ-form ray LP): Clarabel fails on the λ-form's many
    equality rows on CWH, and solves the epigraph form reliably."""
    import cvxpy as cp

    lp = set_lp(problem, sl, A0, b0, pwa_accuracy, alpha=alpha, form="epigraph", risk_model=risk_model)
    r = sl.r
    xv = cp.Variable(lp.n_cols)
    y = xv[lp.cols_x]
    E = cp.Variable((r, r), PSD=True)
    keep = np.ones(lp.n_rows, dtype=bool)  # every row but T_0's (the ellipsoid replaces them)
    keep[lp.rows_user[0]] = False
    A = lp.A.tocsr()[keep]
    lo_b, hi_b = lp.row_lower[keep], lp.row_upper[keep]
    eq = np.isfinite(lo_b) & (lo_b == hi_b)
    cons = [A[~eq] @ xv <= hi_b[~eq]]
    if np.any(eq):
        cons.append(A[eq] @ xv == hi_b[eq])
    low = np.isfinite(lo_b) & ~eq
    if np.any(low):
        cons.append(A[low] @ xv >= lo_b[low])
    lo, hi = lp.col_lower, lp.col_upper  # column bounds (only the finite ones)
    fl, fh = np.flatnonzero(np.isfinite(lo)), np.flatnonzero(np.isfinite(hi))
    if fl.size:
        cons.append(xv[fl] >= lo[fl])
    if fh.size:
        cons.append(xv[fh] <= hi[fh])
    b0m = b0 - ROW_MARGIN * (1.0 + np.abs(b0))
    cons.append(cp.norm(A0 @ E, 2, axis=1) + A0 @ y <= b0m)
    obj = cp.log_det(E) if r > 1 else cp.log(E[0, 0])
    prob = cp.Problem(cp.Maximize(obj), cons)
    errors = []
    for solver, kw in ((cp.CLARABEL, {}), (cp.SCS, {"eps": 1e-6, "max_iters": 20000})):
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # the centre is re-certified by an LP afterwards
                prob.solve(solver=solver, **kw)
            if prob.status in ("optimal", "optimal_inaccurate") and y.value is not None:
                break
            errors.append(f"{solver}: {prob.status}")
        except Exception as exc:  # Clarabel fails on some badly scaled instances: try SCS
            errors.append(f"{solver}: {exc!r}")
    _mve.last_error = "; ".join(errors) or None
    if prob.status not in ("optimal", "optimal_inaccurate") or y.value is None:
        return None
    Ev = np.asarray(E.value, dtype=float)
    return np.asarray(y.value, dtype=float), 0.5 * (Ev + Ev.T)



# ============================================================================================
# certification of a point
# ============================================================================================
def certify(problem, lp, x, U):
    if U is None or not problem.tube.contains_initial(x):
        return -np.inf
    bound, _ = lp.certificate(x, U)
    return bound


def certified_point(problem, lp, alpha, x, U, xa, Ua):
    """(x, U, bound, λ): x itself if certified ≥ α, else a backoff toward the anchor (xa, Ua),
    whose (x, U) mix is α-feasible by convexity of the LP."""
    b = certify(problem, lp, x, U)
    if b >= alpha:
        return x, U, b, 1.0
    if U is None:
        return xa, Ua, certify(problem, lp, xa, Ua), 0.0
    for lam in BACKOFF:
        xl = xa + lam * (x - xa)
        Ul = Ua + lam * (U - Ua)
        b = certify(problem, lp, xl, Ul)
        if b >= alpha:
            return xl, Ul, b, lam
    return xa, Ua, certify(problem, lp, xa, Ua), 0.0



# ============================================================================================
# batch workers (picklable; a model is built once per process and reused)
# ============================================================================================
#: The per-process cache of ray LPs built by executor workers, keyed by the set call's token
#: and the thread (HiGHS objects are not shared across threads). A worker receives a pickled
#: problem per batch, so the problem's own compiled data cannot carry the model across
#: batches; this cache does. Bounded (16 entries) and locked.
_WORKER_MODELS: Dict[Any, RayLP] = {}
_WORKER_LOCK = threading.Lock()


def _worker_model(spec) -> RayLP:
    key = (spec["token"], threading.get_ident())
    with _WORKER_LOCK:
        m = _WORKER_MODELS.get(key)
    if m is None:
        m = RayLP(spec["problem"], spec["alpha"], spec["pwa_accuracy"], spec["slice"], spec["A0"], spec["b0"],
                  spec.get("risk_model"))
        with _WORKER_LOCK:
            if len(_WORKER_MODELS) > 16:
                _WORKER_MODELS.clear()
            _WORKER_MODELS[key] = m
    return m


def ray_batch(spec, tasks):
    """Solve (5.19) for tasks [(index, ybar, e)]; returns [(index, status, θ, U)]."""
    model = spec.get("model") or _worker_model(spec)
    return [(idx, *model.solve(ybar, e)) for idx, ybar, e in tasks]


# ============================================================================================
# the method
# ============================================================================================
def open_loop_controller(problem, U) -> AffineController:
    return AffineController.open_loop(U, problem.input_dim, problem.disturbance_dim)


def _empty(problem, alpha, D, sl, t_start, extra, message, xmax=None, beta=None):
    n = problem.state_dim
    return hull_result([], [], [], [], n, method="chance-open", alpha=alpha, problem=problem,
                       slice_basis=(sl.c, sl.Z) if sl.r < n else None, most_safe_state=xmax,
                       most_safe_probability=beta, status="empty", solve_time=time.perf_counter() - t_start,
                       directions_total=len(D), message=message, extra=extra)


def _anchors(problem, alpha, pwa_accuracy, ray: RayLP, D, sl, A0, b0, compute_style, ms, extra, t_start,
             risk_model=None):
    """[(name, x, U, bound, directions)]: x_max (5.18), the Chebyshev centre (5.20), the mve
    centre; a failed (5.20)/mve falls back to x_max (reported in ``extra``)."""
    xmax, Umax, _ = ms
    lp = ray.certify_lp
    fallback = ("max_safe_init", xmax, Umax, certify(problem, lp, xmax, Umax), D)
    anchors = []
    if compute_style in ("max_safe_init", "all"):
        anchors.append(fallback)
    if compute_style in ("cheby", "all"):
        cb = _cheby(problem, alpha, pwa_accuracy, sl, A0, b0, risk_model)
        if cb is not None:
            y, extra["cheby_radius"] = cb
            x, U, b, _ = certified_point(problem, lp, alpha, sl.to_x(y), ray.feasible_input(y), xmax, Umax)
            anchors.append(("cheby", x, U, b, D))
        else:
            extra["cheby_failed"] = True
            if compute_style == "cheby":
                anchors.append(fallback)
        extra["t_cheby"] = time.perf_counter() - t_start
    if compute_style in ("mve", "all"):
        mv = _mve(problem, alpha, pwa_accuracy, sl, A0, b0, risk_model)
        if mv is not None:
            y, E = mv
            x, U, b, _ = certified_point(problem, lp, alpha, sl.to_x(y), ray.feasible_input(y), xmax, Umax)
            ED = D @ E.T  # directions mapped by the ellipsoid, normalised per row
            nrm = np.linalg.norm(ED, axis=1)
            anchors.append(("mve", x, U, b, np.where(nrm[:, None] > 1e-12, ED / np.maximum(nrm, 1e-300)[:, None], D)))
            extra["mve_shape"] = E
        else:
            extra["mve_failed"] = getattr(_mve, "last_error", "no optimal solution")
            if compute_style == "mve":
                anchors.append(fallback)
        extra["t_mve"] = time.perf_counter() - t_start
    extra["anchors"] = {name: x for name, x, *_ in anchors}
    return anchors


def _shoot(problem, alpha, pwa_accuracy, ray: RayLP, anchors, sl, A0, b0, run, risk_model=None):
    """Solve (5.19) from every anchor along its directions; returns (tasks, meta, results, info)."""
    tasks, meta = [], []
    for a, (_, x, _, _, Ds) in enumerate(anchors):
        ya = sl.to_y(x)
        for i, e in enumerate(Ds):
            tasks.append((len(tasks), ya, e))
            meta.append((a, i))
    bar = progress_bar(len(tasks), run["progress"], "chance-open directions")
    spec_remote = {"token": uuid.uuid4().hex, "problem": problem, "alpha": alpha, "pwa_accuracy": pwa_accuracy,
                   "slice": sl, "A0": A0, "b0": b0, "risk_model": risk_model}
    try:
        res, info = dispatch(ray_batch, {"model": ray}, spec_remote, tasks, run["executor"], run["time_budget"],
                             run["t_start"], bar, run["pool_threshold"], run["max_workers"])
    finally:
        bar.close()
    return tasks, meta, res, info


def chance_open_set(problem, alpha, D, sl, A0, b0, compute_style, pwa_accuracy, run, risk_model=None):
    """Alg. 6 with the chance-open LP: anchors, rays, the hull of the certified points.

    ``run`` holds the dispatch settings: executor, time_budget, progress, t_start,
    pool_threshold, max_workers. ``risk_model``: the PWA pieces' quantile (every LP here is
    linear in (x0, U, δ) for any model, so the hull of certified points stays certified)."""
    t_start = run["t_start"]
    extra: Dict[str, Any] = {"compute_style": compute_style}
    ms = most_safe(problem, pwa_accuracy, sl, A0, b0, risk_model)
    if ms is None:
        return _empty(problem, alpha, D, sl, t_start, extra,
                      "(5.18) is infeasible: no x0 in T_0 has an open-loop input with every tube row at risk <= 0.5")
    xmax, Umax, beta = ms
    extra["t_most_safe"] = time.perf_counter() - t_start
    if beta < alpha:
        return _empty(problem, alpha, D, sl, t_start, extra,
                      f"the most-safe state (5.18) has bound {beta:.4f} < alpha = {alpha}: the chance-open set is "
                      "empty (Alg. 6, line 8)", xmax, beta)
    try:
        ray = RayLP(problem, alpha, pwa_accuracy, sl, A0, b0, risk_model)
    except EmptyLevel:  # pragma: no cover - beta >= alpha excludes it
        return _empty(problem, alpha, D, sl, t_start, extra, "alpha too close to 1 for the PWA domain", xmax, beta)
    anchors = _anchors(problem, alpha, pwa_accuracy, ray, D, sl, A0, b0, compute_style, ms, extra, t_start,
                       risk_model)
    tasks, meta, res, info = _shoot(problem, alpha, pwa_accuracy, ray, anchors, sl, A0, b0, run, risk_model)
    extra.update(info)
    extra["t_directions"] = time.perf_counter() - t_start
    points, ctrls, bounds, kinds = [], [], [], []
    for name, x, U, b, _ in anchors:  # anchors are certified points too
        if b >= alpha:
            points.append(x), ctrls.append(open_loop_controller(problem, U)), bounds.append(b)
            kinds.append(f"anchor:{name}")
    n_fail = 0
    thetas = np.full(len(tasks), np.nan)
    for idx, st, th, U in sorted(res, key=lambda t: t[0]):  # executor-independent order
        a, i = meta[idx]
        name, xa, Ua, _, Ds = anchors[a]
        if st != "optimal":
            n_fail += 1
            continue
        thetas[idx] = th
        x, U, b, _ = certified_point(problem, ray.certify_lp, alpha, xa + th * (sl.Z @ Ds[i]), U, xa, Ua)
        if b >= alpha:
            points.append(x), ctrls.append(open_loop_controller(problem, U)), bounds.append(b), kinds.append(name)
        else:  # pragma: no cover - the anchor itself is certified
            n_fail += 1
    extra.update(thetas=thetas, n_lp_solves=len(res))
    status = "time-budget" if info["timed_out"] else ("partial" if n_fail else "ok")
    msg = (f"Alg. 6 chance-open ({compute_style}): {len(res)}/{len(tasks)} line-search LPs"
           + (f", {n_fail} failed" if n_fail else "") + (", stopped by time_budget" if info["timed_out"] else ""))
    n = problem.state_dim
    return hull_result(points, ctrls, bounds, kinds, n, method="chance-open", alpha=alpha, problem=problem,
                       slice_basis=(sl.c, sl.Z) if sl.r < n else None, most_safe_state=xmax,
                       most_safe_probability=beta, status=status, solve_time=time.perf_counter() - t_start,
                       message=msg, directions_done=len(res), directions_total=len(tasks), extra=extra)
