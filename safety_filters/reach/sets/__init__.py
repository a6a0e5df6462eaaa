r"""Stochastic reach sets: ``sreach_set`` (SReachTools' ``SReachSet``), Alg. 6 of §5.7.

Methods
-------
``chance-open`` (Alg. 6, ray shooting on the open-loop level set with chance constraints)
    1. the most-safe initial state (5.18) as **one LP** over (x0, U, δ, z):
       maximise 1 − Σδ subject to x0 ∈ T_0 (∩ the slice), U ∈ 𝒰^N and the risk-allocation
       rows of :class:`~safety_filters.reach.chance.ChanceOpenLP` (PWA Φ⁻¹ on [δ_lb, 0.5]);
       if 1 − Σδ* < α the set is empty (Alg. 6, line 2);
    2. anchors: ``max_safe_init`` (x_max of (5.18)), ``cheby`` (the Chebyshev-style centre
       (5.20), one LP: maximise R s.t. a_iᵀx0 + R‖Zᵀa_i‖ ≤ b_i and the α-level chance rows),
       ``mve`` (the centre of the maximum-volume ellipsoid in T_0 whose centre satisfies the
       α-level chance rows — one log-det problem, cvxpy + Clarabel, see below); ``all`` = the
       three, the polytope being the hull of all their boundary points;
    3. one LP per direction (5.19): maximise θ ≥ 0 s.t. x0 = x̄ + θ d ∈ T_0, U ∈ 𝒰^N and the
       α-level chance rows (PWA up to 1 − α, Σδ ≤ 1 − α). Requires **α ≥ 0.5**: Φ⁻¹(1 − δ) is
       convex only for δ ≤ 0.5, which is what makes the risk-allocation rows linear/convex
       (5.3), (LOE13; OW08).

``genzps-open`` (SReachTools' SReachSetGpO)
    The same ray shooting, with a bisection on θ (tolerance ``tol_bisect``) between the
    chance-open set (lower bracket, certified) and the boundary of T_0 (upper bracket); a
    point is accepted iff the genzps-open point optimisation (:mod:`.genzps_open`) from it
    gives a *conservative* value estimate − error ≥ α. This is an approximation (a QMC
    estimate with a 3σ error), not a certificate; points that come from the chance-open
    bracket keep their chance-open certificate. ``SetResult.extra["vertex_kind"]`` says
    which is which. The anchor is the chance-open most-safe state x_max (the Chebyshev
    centre of T_0 when (5.18) is infeasible); the genzps optimiser is stopped early at
    thresh = min(1, α + 1.2·accuracy) (SReachTools uses thresh = α, which cannot reach a
    conservative value ≥ α). ``tol_bisect`` is absolute, in state units along the unit
    direction (as SReachTools). With the default accuracy 5e-2 the conservative test
    needs an estimate ≥ α + ~0.05, so the set often equals the chance-open bracket when
    Boole's inequality is mild; ``accuracy=1e-2`` makes the test sharper (Genz reaches it
    cheaply in low dimension). α < 0.5 is allowed (no chance-open bracket then: θ_lb = 0).

``lag-under`` / ``lag-over``
    Dispatch to :func:`~safety_filters.reach.lagrangian.lag_under` / ``lag_over``.

Why the hull is an underapproximation
-------------------------------------
*Theorem 9c* (§4.6): under Assumption 7 (linear dynamics, convex compact 𝒰 and tube sets,
log-concave disturbance) the open-loop level set 𝒦_0^{ρ*}(α, 𝒯) is convex and compact, and by
*Theorem 10* 𝒦_0^{ρ*}(α) ⊆ ℒ_0^{π*}(α). Here a stronger, solver-level statement holds: the
set of x0 for which the α-level LP (risk allocation + PWA) is feasible is the projection of a
polyhedron onto x0, hence convex. Each returned vertex v_j comes with an open-loop U_j whose
a-posteriori certificate 1 − Σ_i δ_i(v_j, U_j) ≥ α (:meth:`ChanceOpenLP.certificate`,
Boole (5.7) + ℓ⁺ ≥ Φ⁻¹(1 − ·) (5.2)); for x = Σ λ_j v_j in the hull, U = Σ λ_j U_j (with
the δ, z mixed the same way) is feasible for the same LP, so every point of the hull has a
certified open-loop controller with bound ≥ α. Hence hull ⊆ 𝒦_0^{ρ*}(α) ⊆ ℒ_0^{π*}(α).

Anchors (5.18), (5.20) and ``mve`` — choices and deviations
-----------------------------------------------------------
* (5.18) uses the PWA on [δ_lb, 0.5] (SReachTools' Wmax); its value β* is reported as
  ``most_safe_probability``. If β* ≥ α, (x_max, U_max) is feasible for the α-level LP too
  (each δ_i ≤ Σδ ≤ 1 − α, and the PWA on the shorter domain is below the one on [δ_lb, 0.5]).
* (5.20) uses ‖Zᵀa_i‖ (the ball inside the slice) instead of SReachTools' ‖a_i‖; without a
  slice the two agree. With a slice, ‖a_i‖ would shrink the ball by the rows' components
  along the fixed coordinates, which is not a Chebyshev ball of the sliced set.
* ``mve``: SReachTools bisects on a level p ∈ [α, 1] with an SDP per level. Here one
  convex problem: max log det E over (ȳ, E ⪰ 0, U, δ, z) s.t. ‖E Zᵀa_i‖ + a_iᵀ(c + Zȳ) ≤ b_i
  (the ellipsoid inside T_0 ∩ slice) and the α-level chance rows at the centre. The only
  role of the centre is to anchor the rays; the α-level constraint already makes it a
  point of the set, so a bisection on p (which trades centring for a higher level) is not
  needed, and one cvxpy/Clarabel solve replaces ~7 SDPs. The direction vectors are mapped
  by E and normalised per column (SReachTools divides by the matrix 2-norm). The centre is
  then re-certified by the ray LP at θ = 0.
* A failed (5.20)/mve solve falls back to x_max (``extra["cheby_failed"]`` /
  ``extra["mve_failed"]``).

Soundness details
-----------------
The budget row is Σδ ≤ 1 − α − 1e-6 and the T_0 rows are tightened by 1e-9(1 + ``|b|``), so
that the *a-posteriori* certificate of the returned (x0, U) — recomputed from U over all
tube rows by :meth:`ChanceOpenLP.certificate`, never taken from the solver — is ≥ α. If it
is not (solver tolerance), the point is moved toward its anchor along the segment (x, U) →
(x̄, Ū) (feasible by convexity) until it is. Tube rows that cannot be active anywhere in
the bounding box of T_0 ∩ slice × 𝒰^N are removed before solving (``_Composed._screen``:
an exact presolve, the LP value is unchanged).

Slices (``init_set``)
---------------------
x0 = c + Z y with Z an orthonormal basis of the directions of the affine set (for a dict
``{index: value}`` Z is made of the free coordinate vectors, so slice coordinates are the free
coordinates in increasing order). All LPs are written in y (r = dim of the slice) instead of
x0 with equality rows: fewer columns, and only r coefficients change per direction.

Speed
-----
The per-direction LP is assembled **once** (HiGHS, primal simplex, no presolve) from
:class:`ChanceOpenLP`'s sparse pieces (its default λ form) plus r columns y, one column θ
and r rows y − θ e = ȳ; a new direction changes the r coefficients of θ's column
(``changeCoeff``), a new anchor the r row bounds, and HiGHS re-solves from the previous
basis. Primal simplex needed 4–5× fewer iterations than dual simplex for these re-solves
(CWH: 413 vs 2010 iterations for 32 directions; 40-D chain: 492 vs 3046). Tube rows that
cannot be active are screened out first (see *Soundness details*); on the ARCH chains this
is what makes n = 100 cost about the same as n = 10. The mve problem is solved by
Clarabel, with SCS as a fallback when Clarabel reports a failure.

Anytime and parallel
--------------------
Directions are independent. ``executor=`` accepts any :class:`concurrent.futures.Executor`
(``ProcessPoolExecutor``, Dask's ``distributed.Client(...).get_executor()``) and any pool with
``apply_async`` (``multiprocessing.Pool``, Ray's ``ray.util.multiprocessing.Pool``, which
runs on a Ray cluster unchanged); directions are sent in batches (each worker builds the LP
once per batch). With ``executor=None`` the first 8 directions are solved serially and timed;
a spawn process pool is started only if the measured remaining work exceeds
``pool_threshold`` seconds (default 10 s: starting a spawn pool whose workers import this
package measured ≈ 4 s here, so a pool pays only for long genzps runs or very large
problems) and more than one CPU is available. A user-supplied fork pool starts in ≈ 0.2 s.
Plugging in a cluster: ``executor=distributed.Client(addr).get_executor()`` (Dask) or
``executor=ray.util.multiprocessing.Pool()`` (Ray) — the batch function and its arguments
(problem, slice, anchors, directions) are picklable, so nothing else changes. ``time_budget`` returns the hull
of the directions finished in time (status ``"time-budget"``); ``progress`` shows a tqdm bar.
The executor plumbing is :mod:`safety_filters.reach.executors`.

Layout
------
:mod:`.result` (``SetResult``, the hull), :mod:`.slices` (slice, directions, checks),
:mod:`.chance_open` (the LPs — all :class:`~safety_filters.reach.chance.ChanceOpenLP` — anchors,
rays), :mod:`.genzps`, and here the entry point with its static method table.
"""

from __future__ import annotations

import inspect
import math
import time
from typing import Any, Callable, Dict, Optional

import numpy as np

from sreach_gym.models import ReachProblem
from sreach_gym.models.polytope import Polytope
from sreach_gym.models.validation import check_probability

from ..risk_models import resolve_risk_model
from .chance_open import alpha_level_lp, chance_open_set
from .genzps import genzps_open_set
from .result import SetResult, hull_result
from .slices import Slice, check_set_problem, slice_directions, t0_in_slice

__all__ = ["sreach_set", "SetResult", "SET_METHODS", "COMPUTE_STYLES", "alpha_level_lp", "hull_result"]

COMPUTE_STYLES = ("all", "max_safe_init", "cheby", "mve")

_RUN_OPTIONS = {"pool_threshold": 10.0, "max_workers": None}


def _check_options(method: str, options: Dict[str, Any], valid) -> None:
    unknown = sorted(set(options) - set(valid))
    if unknown:
        raise TypeError(f"{method}: unknown option(s) {unknown}; valid options: "
                        f"{sorted(set(valid) | set(_RUN_OPTIONS))}")


def _positive(value, name: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise TypeError(f"{name}: expected a positive number, got {value!r}") from None
    if not (math.isfinite(v) and v > 0):
        raise ValueError(f"{name}: expected a positive number, got {value!r}")
    return v


def _run_settings(options, executor, time_budget, progress, t_start) -> Dict[str, Any]:
    run = dict(_RUN_OPTIONS)
    run.update({k: options.pop(k) for k in list(options) if k in _RUN_OPTIONS})
    run["pool_threshold"] = _positive(run["pool_threshold"], "pool_threshold")
    if run["max_workers"] is not None and (int(run["max_workers"]) != run["max_workers"] or run["max_workers"] < 1):
        raise ValueError(f"max_workers: expected a positive integer, got {run['max_workers']!r}")
    run.update(executor=executor, time_budget=time_budget, progress=bool(progress), t_start=t_start)
    return run


def _chance_open_method(problem, alpha, sl, directions, init_set, compute_style, pwa_accuracy, run, options):
    _check_options("chance-open", options, ("risk_model",))
    if alpha < 0.5:
        raise ValueError(f"alpha: chance-open needs alpha >= 0.5 (got {alpha}): the risk allocation is convex "
                         "only where Phi^-1(1 - delta) is convex, delta <= 0.5 (LOE13; OW08); use genzps-open or "
                         "lag-under for alpha < 0.5")
    # the risk model (default: the tightest valid one for the law; risk_models.resolve_risk_model)
    model = resolve_risk_model(problem.system.disturbance, options.get("risk_model"), what="chance-open sets")
    D = slice_directions(directions, sl)
    A0, b0 = t0_in_slice(problem, sl)
    res = chance_open_set(problem, alpha, D, sl, A0, b0, compute_style, pwa_accuracy, run, model)
    res.extra["risk_model"] = model.name
    return res


def _genzps_open_method(problem, alpha, sl, directions, init_set, compute_style, pwa_accuracy, run, options):
    _check_options("genzps-open", options, ("tol_bisect", "accuracy", "desired_accuracy", "rng"))
    problem.compile().require_gaussian("genzps-open")
    accuracy = float(options.get("accuracy", options.get("desired_accuracy", 5e-2)))
    if not 0 < accuracy < 1:
        raise ValueError(f"accuracy: expected a number in (0, 1), got {accuracy!r}")
    tol_bisect = _positive(options.get("tol_bisect", 1e-2), "tol_bisect")
    D = slice_directions(directions, sl)
    A0, b0 = t0_in_slice(problem, sl)
    return genzps_open_set(problem, alpha, D, sl, A0, b0, compute_style, pwa_accuracy, run, accuracy, tol_bisect,
                           options.get("rng", 0))


def _lagrangian_method(method):
    def run_lagrangian(problem, alpha, sl, directions, init_set, compute_style, pwa_accuracy, run, options):
        from ..lagrangian import lag_over, lag_under

        fn = lag_under if method == "lag-under" else lag_over
        valid = [n for n in inspect.signature(fn).parameters if n not in ("problem", "alpha", "directions")]
        _check_options(method, options, valid)
        return _lagrangian(problem, alpha, method, directions, sl, init_set, options, run["t_start"])

    return run_lagrangian


def _lagrangian(problem, alpha, method, directions, sl, init_set, options, t_start):
    from ..lagrangian import lag_over, lag_under

    n = problem.state_dim
    if method == "lag-under":
        if directions is not None:
            raise ValueError("directions: lag-under does not use direction vectors (lag-over takes support "
                             "directions in R^n)")
        res = lag_under(problem, alpha, **options)
    else:
        if directions is not None:
            options = dict(options, directions=np.asarray(directions, dtype=float))
        res = lag_over(problem, alpha, **options)
    P = res.polytope
    if init_set is not None and not P.is_empty():
        # slice in y-coordinates (r-dim vertex enumeration), then map back: enumerating the
        # vertices of the lower-dimensional polytope in R^n directly took ~40 s on CWH
        Py = Polytope(P.A @ sl.Z, P.b - P.A @ sl.c, dim=sl.r)
        if Py.is_empty():
            P = Polytope.empty(n)
        else:
            P = Polytope.from_vertices(sl.c + Py.vertices() @ sl.Z.T)
    empty = P.is_empty()
    V = np.zeros((0, n)) if empty else P.vertices()
    b = alpha if method == "lag-under" else np.nan
    if res.message:
        message = res.message
    elif empty:  # the recursion's R_0 is non-empty but misses the slice
        message = f"{method}: R_0 is non-empty but does not meet the initial-state slice init_set={init_set!r}"
    else:
        message = f"{method} via lagrangian.py ({res.status})"
    return SetResult(P if not empty else Polytope.empty(n), V, [None] * V.shape[0], np.full(V.shape[0], b),
                     None, None, "empty" if empty else "ok", method, alpha, time.perf_counter() - t_start,
                     message=message,
                     extra={"lagrangian": res}, problem=problem,
                     slice_basis=(sl.c, sl.Z) if sl.r < n else None)



#: method string → ``fn(problem, alpha, slice, directions, init_set, compute_style, pwa_accuracy,
#: run settings, options) -> SetResult`` (the static method table of :func:`sreach_set`).
SET_METHODS: Dict[str, Callable[..., SetResult]] = {
    "chance-open": _chance_open_method,
    "genzps-open": _genzps_open_method,
    "lag-under": _lagrangian_method("lag-under"),
    "lag-over": _lagrangian_method("lag-over"),
}


def sreach_set(problem, alpha, method: str = "chance-open", directions=None, *, compute_style: str = "all",
               init_set=None, pwa_accuracy: float = 1e-3, executor=None, time_budget: Optional[float] = None,
               progress: bool = True, verbose: bool = False, **options) -> SetResult:
    r"""Polytopic approximation of the α-level stochastic reach set (SReachTools' ``SReachSet``).

    Parameters
    ----------
    problem : ReachProblem
        Linear (LTI/LTV) system with a Gaussian disturbance and a bounded target tube.
    alpha : float in (0, 1)
        Probability threshold (the same rule as every other function of the project);
        ``chance-open`` requires α ≥ 0.5.
    method : {"chance-open", "genzps-open", "lag-under", "lag-over"}
    directions : (k, n) array, optional
        Unit (or any non-zero) direction vectors as **rows**, in R^n (they must lie in the
        slice: zero on fixed coordinates) or, for a slice of dimension r < n, (k, r) in slice
        coordinates (the free coordinates for a dict slice). Default: 32 directions equally
        spaced on a circle in the slice plane for 2-D slices (``circle_directions``),
        ``sphere_directions(r, max(2r, 32))`` otherwise. For ``lag-over`` they are the
        support directions of the ellipsoid Minkowski sums; ``lag-under`` takes none.
    compute_style : {"all", "max_safe_init", "cheby", "mve"}
        Anchors of the ray shooting (chance-open; genzps-open uses it for its chance-open
        lower bracket): x_max of (5.18), the Chebyshev-style centre (5.20), the centre of
        the maximum-volume ellipsoid (module docstring), or all three (hull of all points).
    init_set : dict {index: value} or (Aeq, beq), optional
        Affine equality slice of the initial states (e.g. ``{2: 0, 3: 0}`` for CWH with zero
        velocity). The returned polytope lives in R^n and satisfies it.
    pwa_accuracy : float
        η of the PWA over-approximation of Φ⁻¹(1 − ·) (Alg. 5).
    executor : concurrent.futures.Executor or a pool with ``apply_async``, optional
        Where the direction batches run (module docstring; Ray / Dask plug in unchanged).
    time_budget : float, optional
        Seconds from the call (anchors included); the directions finished by then are used
        (status ``"time-budget"``; the anchors are certified points too, so the result is a
        valid, smaller underapproximation). With an executor, batches already running are
        not interrupted; their results are dropped.
    progress : bool
        tqdm progress bar over the directions.
    verbose : bool
        Print a one-line summary of the result.
    **options
        genzps-open: ``tol_bisect`` (1e-2, absolute θ), ``accuracy`` (5e-2; alias
        ``desired_accuracy``), ``rng``. chance-open: ``risk_model`` (``"gaussian"``,
        ``"unimodal"``, ``"moment"``; default the tightest valid one for the disturbance —
        :mod:`~safety_filters.reach.risk_models`; a non-Gaussian law needs a finite
        covariance). chance-open / genzps-open: ``pool_threshold``
        (seconds of estimated remaining work above which the default executor starts a
        process pool, 10.0), ``max_workers``. lag-under / lag-over: passed to
        :func:`~safety_filters.reach.lagrangian.lag_under` / ``lag_over`` (``bounded_set``,
        ``template``, ...).

    Returns
    -------
    SetResult

    Raises
    ------
    ValueError
        α outside (0, 1), α < 0.5 for chance-open, unknown method/style, unbounded tube sets,
        a slice that misses T_0, directions of the wrong dimension.
    TypeError
        Unknown options (the valid ones are named).
    """
    t_start = time.perf_counter()
    if not isinstance(problem, ReachProblem):
        raise TypeError(f"problem: expected a ReachProblem, got {type(problem).__name__}")
    if method not in SET_METHODS:
        raise ValueError(f"method: expected one of {sorted(SET_METHODS)}, got {method!r}")
    alpha = check_probability(alpha, "alpha")
    check_set_problem(problem)
    if compute_style not in COMPUTE_STYLES:
        raise ValueError(f"compute_style: expected one of {COMPUTE_STYLES}, got {compute_style!r}")
    if time_budget is not None:
        time_budget = _positive(time_budget, "time_budget")
    sl = Slice(problem.state_dim, init_set)
    options = dict(options)
    run = _run_settings(options, executor, time_budget, progress, t_start)
    result = SET_METHODS[method](problem, alpha, sl, directions, init_set, compute_style, pwa_accuracy, run, options)
    if verbose:
        print(f"sreach_set[{method}]: {result!r}")
    return result
