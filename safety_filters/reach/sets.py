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
The budget row is Σδ ≤ 1 − α − 1e-6 and the T_0 rows are tightened by 1e-9(1 + |b|), so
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
"""

from __future__ import annotations

import concurrent.futures as cf
import math
import os
import time
import uuid
import warnings
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional

import numpy as np
import scipy.sparse as sp

from sreach_gym.models import AffineController
from sreach_gym.models.polytope import Polytope

from sreach_gym.models.highs import highs_model

from .chance import ChanceOpenLP, chance_data
from .directions import circle_directions, sphere_directions

__all__ = ["sreach_set", "SetResult", "SET_METHODS", "COMPUTE_STYLES"]

SET_METHODS = ("chance-open", "genzps-open", "lag-under", "lag-over")
COMPUTE_STYLES = ("all", "max_safe_init", "cheby", "mve")

#: Tube/T_0 rows of the set LPs are tightened by this (times 1 + |b|) against solver tolerance.
_ROW_MARGIN = 1e-9
#: The α-level budget row is Σδ ≤ 1 − α − _BUDGET_MARGIN (a-posteriori certificates ≥ α).
_BUDGET_MARGIN = 1e-6
#: Backoff factors toward the anchor when a vertex's a-posteriori certificate misses α.
_BACKOFF = (1 - 1e-6, 1 - 1e-4, 1 - 1e-3, 1 - 1e-2, 0.9, 0.5, 0.0)


# ============================================================================================
# result
# ============================================================================================
@dataclass
class SetResult:
    """Outcome of :func:`sreach_set`.

    Attributes
    ----------
    polytope : Polytope
        The set (in R^n; a slice carries its equality rows); ``Polytope.empty(n)`` when empty.
    vertices : (k, n) array
        Its extreme points (rows).
    vertex_controllers : list of AffineController or None
        The open-loop controller certified at each vertex (``None`` for Lagrangian sets,
        whose guarantee is a robust closed-loop policy that is not synthesised here).
    vertex_bounds : (k,) array
        chance-open: the a-posteriori certificate 1 − Σδ ≥ α of each vertex's controller.
        genzps-open: the conservative Genz value (estimate − error), or the chance-open
        certificate for vertices that come from the chance-open bracket
        (``extra["vertex_kind"]``). lag-under: α (the set is inside ℒ(α)); lag-over: NaN.
    most_safe_state : (n,) array or None
        x_max of (5.18) (genzps-open: the anchor of the bisection).
    most_safe_probability : float or None
        Its chance-open certificate (genzps-open: the conservative Genz value there).
    status : str
        ``"ok"``, ``"empty"`` (the method certifies nothing at level α), ``"time-budget"``
        (only the directions finished in time), ``"partial"`` (some directions failed).
    method, alpha, solve_time, message
    directions_done, directions_total : int
    extra : dict
        Method diagnostics (anchors, per-style data, timings, executor used, ...).
    """

    polytope: Polytope
    vertices: np.ndarray
    vertex_controllers: List[Optional[AffineController]]
    vertex_bounds: np.ndarray
    most_safe_state: Optional[np.ndarray]
    most_safe_probability: Optional[float]
    status: str
    method: str
    alpha: float
    solve_time: float
    message: str = ""
    directions_done: int = 0
    directions_total: int = 0
    extra: Dict[str, Any] = field(default_factory=dict)
    problem: Any = field(default=None, repr=False)
    slice_basis: Any = field(default=None, repr=False)

    @property
    def is_empty(self) -> bool:
        return self.vertices.shape[0] == 0

    def volume(self) -> float:
        """Volume of the set inside its slice (r-dimensional Lebesgue measure in the slice
        coordinates y, x0 = c + Z y with Z orthonormal; the plain volume without a slice)."""
        if self.is_empty:
            return 0.0
        if self.slice_basis is None:
            return float(self.polytope.volume())
        c, Z = self.slice_basis
        Y = (self.vertices - c) @ Z
        if Y.shape[1] == 1:
            return float(Y.max() - Y.min())
        try:
            from scipy.spatial import ConvexHull

            return float(ConvexHull(Y).volume)
        except Exception:  # degenerate (lower-dimensional) set
            return 0.0

    def plot(self, ax=None, dims=(0, 1), **kwargs):
        """Draw the projection of the set onto the coordinates ``dims`` (a 2-D slice is drawn
        exactly). Returns the matplotlib patch, or ``None`` when the set is empty."""
        import matplotlib.pyplot as plt
        from matplotlib.patches import Polygon as _MplPolygon

        d = [int(i) for i in dims]
        n = self.polytope.dim
        if len(d) != 2 or d[0] == d[1] or min(d) < 0 or max(d) >= n:
            raise ValueError(f"dims: expected two distinct coordinates in range({n}), got {dims!r}")
        if ax is None:
            ax = plt.gca()
        if self.is_empty:
            return None
        V = np.unique(np.round(self.vertices[:, d], 12), axis=0)
        if V.shape[0] >= 3:
            try:
                from scipy.spatial import ConvexHull

                V = V[ConvexHull(V).vertices]
            except Exception:  # collinear: draw the segment
                pass
        opts = {"alpha": 0.4}
        opts.update(kwargs)
        patch = _MplPolygon(V, closed=True, **opts)
        ax.add_patch(patch)
        ax.update_datalim(V)
        ax.autoscale_view()
        return patch

    def __repr__(self) -> str:
        return (f"SetResult(method={self.method!r}, alpha={self.alpha}, status={self.status!r}, "
                f"vertices={self.vertices.shape[0]}, directions={self.directions_done}/"
                f"{self.directions_total}, solve_time={self.solve_time:.3f} s)")


# ============================================================================================
# validation: alpha, slice, directions
# ============================================================================================
def _check_alpha(alpha) -> float:
    try:
        a = float(alpha)
    except (TypeError, ValueError):
        raise ValueError(f"alpha: expected a probability threshold in (0, 1], got {alpha!r}") from None
    if not (math.isfinite(a) and 0.0 < a <= 1.0):
        raise ValueError(f"alpha: expected a probability threshold in (0, 1], got {alpha!r}")
    return a


class _Slice:
    """x0 = c + Z y: the affine set of ``init_set`` (Z orthonormal, r columns)."""

    def __init__(self, n: int, init_set):
        self.n = n
        self.fixed: Optional[Dict[int, float]] = None
        if init_set is None:
            self.c, self.Z, self.Aeq, self.beq = np.zeros(n), np.eye(n), np.zeros((0, n)), np.zeros(0)
            self.coordinate = True
        elif isinstance(init_set, dict):
            fixed = {}
            for k, v in init_set.items():
                try:
                    i = int(k)
                    val = float(v)
                except (TypeError, ValueError):
                    raise ValueError(f"init_set: expected {{index: value}} with integer indices and numbers, "
                                     f"got {k!r}: {v!r}") from None
                if i != k or not 0 <= i < n:
                    raise ValueError(f"init_set: index {k!r} is not a coordinate of R^{n}")
                if not math.isfinite(val):
                    raise ValueError(f"init_set: value of coordinate {i} is not finite ({v!r})")
                fixed[i] = val
            free = [i for i in range(n) if i not in fixed]
            self.fixed = fixed
            self.c = np.zeros(n)
            for i, val in fixed.items():
                self.c[i] = val
            self.Z = np.eye(n)[:, free]
            idx = sorted(fixed)
            self.Aeq = np.eye(n)[idx]
            self.beq = np.array([fixed[i] for i in idx])
            self.coordinate = True
        else:
            try:
                Aeq, beq = init_set
                Aeq = np.atleast_2d(np.asarray(Aeq, dtype=float))
                beq = np.asarray(beq, dtype=float).reshape(-1)
            except (TypeError, ValueError):
                raise ValueError("init_set: expected None, a dict {index: value} or a pair (Aeq, beq) "
                                 f"of an affine equality Aeq x0 = beq, got {type(init_set).__name__}") from None
            if Aeq.shape[1] != n or Aeq.shape[0] != beq.size:
                raise ValueError(f"init_set: expected Aeq of shape (k, {n}) and beq of shape (k,), got "
                                 f"{Aeq.shape} and {beq.shape}")
            if not (np.all(np.isfinite(Aeq)) and np.all(np.isfinite(beq))):
                raise ValueError("init_set: Aeq and beq must be finite")
            c, *_ = np.linalg.lstsq(Aeq, beq, rcond=None)
            if np.linalg.norm(Aeq @ c - beq) > 1e-9 * (1 + np.linalg.norm(beq)):
                raise ValueError("init_set: the equalities Aeq x0 = beq are inconsistent (no solution)")
            _, s, Vt = np.linalg.svd(Aeq, full_matrices=True)
            rank = int(np.sum(s > 1e-10 * max(1.0, s.max() if s.size else 1.0)))
            self.c, self.Z = c, Vt[rank:].T.copy()
            self.Aeq, self.beq = Aeq, beq
            self.coordinate = False
        self.r = self.Z.shape[1]
        if self.r == 0:
            raise ValueError("init_set: the equalities fix every coordinate of x0 (a point, not a set); "
                             "use sreach_point")

    def to_x(self, y):
        return self.c + self.Z @ np.asarray(y, dtype=float)

    def to_y(self, x):
        return self.Z.T @ (np.asarray(x, dtype=float) - self.c)


def _directions(directions, sl: _Slice, default_k: int = 32) -> np.ndarray:
    """Unit directions in slice coordinates, shape (k, r)."""
    n, r = sl.n, sl.r
    if directions is None:
        if r == 1:
            return np.array([[1.0], [-1.0]])
        if r == 2:
            return circle_directions(default_k)
        return sphere_directions(r, max(2 * r, default_k))
    D = np.asarray(directions, dtype=float)
    if D.ndim == 1:
        D = D.reshape(1, -1)
    if D.ndim != 2 or D.shape[0] == 0:
        raise ValueError(f"directions: expected a (k, {n}) array of direction vectors (rows), got shape {D.shape}")
    if not np.all(np.isfinite(D)):
        raise ValueError("directions: expected finite numbers")
    if D.shape[1] == n:
        Y = D @ sl.Z
        resid = np.linalg.norm(D - Y @ sl.Z.T, axis=1)
        bad = np.flatnonzero(resid > 1e-9 * np.maximum(1.0, np.linalg.norm(D, axis=1)))
        if bad.size:
            raise ValueError(f"directions: row {int(bad[0])} leaves the init_set slice (it must satisfy "
                             "Aeq d = 0, e.g. zero entries in the fixed coordinates)")
    elif r < n and D.shape[1] == r:
        Y = D
    else:
        extra = f" or (k, {r}) in slice coordinates" if r < n else ""
        raise ValueError(f"directions: expected shape (k, {n}){extra}, got {D.shape}")
    nrm = np.linalg.norm(Y, axis=1)
    if np.any(nrm < 1e-12):
        raise ValueError(f"directions: row {int(np.argmin(nrm))} is the zero vector")
    return Y / nrm[:, None]


def _check_problem(problem):
    from sreach_gym.models import ReachProblem

    if not isinstance(problem, ReachProblem):
        raise TypeError(f"problem: expected a ReachProblem, got {type(problem).__name__}")
    for k, T in enumerate(problem.tube):
        if not T.is_bounded():
            raise ValueError(f"problem: tube set T_{k} is unbounded; the set methods need bounded "
                             "tube sets (Assumption 7: compact T_k)")
        if T.is_empty():  # pragma: no cover - TargetTube already refuses empty sets
            raise ValueError(f"problem: tube set T_{k} is empty")


def _t0_in_slice(problem, sl: _Slice):
    """(A, b) of T_0 ∩ slice in y-coordinates, with the constant rows checked and dropped."""
    T0 = problem.tube[0]
    A = T0.A @ sl.Z
    b = T0.b - T0.A @ sl.c
    nrm = np.linalg.norm(A, axis=1)
    const = nrm <= 1e-12 * np.maximum(1.0, np.linalg.norm(T0.A, axis=1))
    if np.any(b[const] < -1e-9 * (1 + np.abs(T0.b[const]))):
        raise ValueError("init_set: the slice does not meet T_0 (a fixed coordinate violates T_0)")
    A, b = A[~const], b[~const]
    P = Polytope(A, b, dim=sl.r)
    if P.is_empty():
        raise ValueError("init_set: T_0 ∩ init_set is empty")
    if not P.is_bounded():  # pragma: no cover - T_0 bounded implies the slice bounded
        raise ValueError("problem: T_0 ∩ init_set is unbounded")
    return A, b


# ============================================================================================
# LP composition from ChanceOpenLP's pieces
# ============================================================================================
def _pass_lp(cost, col_lo, col_hi, A, row_lo, row_hi, strategy=1):
    """A silent HiGHS instance holding min cᵀx s.t. row_lo ≤ A x ≤ row_hi, col bounds
    (simplex; ``strategy`` 1 = dual, 4 = primal)."""
    try:
        return highs_model(A, cost, col_lo, col_hi, row_lo, row_hi, options={
            "presolve": "off", "solver": "simplex", "simplex_strategy": int(strategy),
            "primal_feasibility_tolerance": 1e-9, "dual_feasibility_tolerance": 1e-9})
    except RuntimeError as exc:
        raise RuntimeError("HiGHS rejected a set LP (passModel failed)") from exc


class _Composed:
    r"""ChanceOpenLP (x0 as right-hand side) + slice columns y + caller's extra columns/rows.

    Columns ``[U | δ | z | y (r) | extra]``; rows ``[builder rows | T_0 rows | extra rows]``.
    The tube rows carry G Ā Z y and the upper bound h − G E μ_W − G Ā c (− margins).
    """

    def __init__(self, builder: ChanceOpenLP, sl: _Slice, A0, b0, extra_cols=0, t0_extra=None,
                 extra_rows=None, screen=True):
        data = builder.data
        nb = builder.n_cols
        r = sl.r
        self.builder, self.sl = builder, sl
        self.cols_U = builder.cols_U
        self.cols_y = slice(nb, nb + r)
        self.cols_extra = slice(nb + r, nb + r + extra_cols)
        ncol = nb + r + extra_cols
        GAZ = np.zeros((builder.n_rows, r))
        GAZ[builder.rows_tube] = data.GA @ sl.Z
        top = sp.hstack([builder.A, sp.csr_matrix(GAZ), sp.csr_matrix((builder.n_rows, extra_cols))], format="csr")
        up_b = np.array(builder.row_upper, dtype=float)
        up_b[builder.rows_tube] = builder.tube_row_upper(sl.c)
        M0 = A0.shape[0]
        t0_ext = sp.csr_matrix((M0, extra_cols)) if t0_extra is None else sp.csr_matrix(t0_extra)
        mid = sp.hstack([sp.csr_matrix((M0, nb)), sp.csr_matrix(A0), t0_ext], format="csr")
        up0 = b0 - _ROW_MARGIN * (1.0 + np.abs(b0))
        lo_b = np.array(getattr(builder, "row_lower", np.full(builder.n_rows, -np.inf)), dtype=float)
        blocks, lo, hi = [top, mid], [lo_b, np.full(M0, -np.inf)], [up_b, up0]
        self.rows_t0 = slice(builder.n_rows, builder.n_rows + M0)
        row = builder.n_rows + M0
        if extra_rows is not None:
            Ae, lo_e, hi_e = extra_rows
            blocks.append(sp.csr_matrix(Ae))
            lo.append(np.asarray(lo_e, float))
            hi.append(np.asarray(hi_e, float))
            self.rows_extra = slice(row, row + Ae.shape[0])
        else:
            self.rows_extra = slice(row, row)
        self.A = sp.vstack(blocks, format="csc")
        self.row_lo, self.row_hi = np.concatenate(lo), np.concatenate(hi)
        self.col_lo = np.concatenate([builder.col_lower, np.full(r + extra_cols, -np.inf)])
        self.col_hi = np.concatenate([builder.col_upper, np.full(r + extra_cols, np.inf)])
        self.cost = np.concatenate([builder.cost, np.zeros(r + extra_cols)])
        self.n_cols = ncol
        self.n_screened = 0
        if screen:
            self._screen(A0, b0)

    def _screen(self, A0, b0):
        r"""Drop the tube rows that cannot be active (an exact, sound presolve).

        Row i is dropped when, for every x0 in the bounding box of T_0 ∩ slice and every U
        in the bounding box of 𝒰^N, g_iᵀμ_X + σ_i ℓ⁺(δ_lb) ≤ h_i (interval arithmetic: an
        upper bound of the maximum). Such a row is met at the smallest risk δ_lb whatever
        the LP does, so it is removed with its PWA columns/rows and the budget is lowered by
        δ_lb; the LP value is unchanged and the a-posteriori certificate (all rows) still
        equals it. On the ARCH chains (slice x_3.. = 0) this removes most rows.
        """
        b, data, sl = self.builder, self.builder.data, self.sl
        try:
            ylo, yhi = Polytope(A0, b0, dim=sl.r).bounding_box()
            ulo, uhi = (data.input_box if data.input_box is not None
                        else b.problem_ref().system.input_set.bounding_box())
        except Exception:  # pragma: no cover - screening is optional
            return
        N = data.N
        ulo, uhi = np.tile(ulo, N), np.tile(uhi, N)
        if not (np.all(np.isfinite(ylo)) and np.all(np.isfinite(yhi)) and np.all(np.isfinite(ulo))
                and np.all(np.isfinite(uhi))):
            return
        GAZ = data.GA @ sl.Z
        mx = (data.GA @ sl.c + np.maximum(GAZ * ylo, GAZ * yhi).sum(axis=1)
              + np.maximum(data.GH * ulo, data.GH * uhi).sum(axis=1))
        need = np.zeros(data.L)
        rand = b.random_rows
        need[rand] = data.sigma_open[rand] * (b.knot_values[0] if b.form == "lambda"
                                              else float(b.pwa(b.pwa.delta_lb)))
        slack = b.tube_static - mx - need - 1e-9 * (1.0 + np.abs(data.h))
        drop = slack > 0
        if not np.any(drop):
            return
        keep_rows = np.ones(self.A.shape[0], dtype=bool)
        keep_cols = np.ones(self.A.shape[1], dtype=bool)
        keep_rows[np.flatnonzero(drop)] = False
        pos = {int(i): k for k, i in enumerate(rand)}
        dropped_random = [pos[int(i)] for i in np.flatnonzero(drop) if int(i) in pos]
        if b.form == "lambda":
            K1 = b.pwa.knots.size
            for k in dropped_random:
                keep_rows[b.rows_pwa.start + k] = False
                keep_cols[b.cols_lambda.start + k * K1: b.cols_lambda.start + (k + 1) * K1] = False
        else:
            Lr, Np = rand.size, b.pwa.n_pieces
            for k in dropped_random:
                keep_rows[b.rows_pwa.start + k + Lr * np.arange(Np)] = False
                keep_cols[b.cols_delta.start + k] = False
                keep_cols[b.cols_z.start + k] = False
        if b.row_budget is not None:
            self.row_hi[b.row_budget] -= b.pwa.delta_lb * len(dropped_random)
        rmap = np.cumsum(keep_rows) - 1
        cmap = np.cumsum(keep_cols) - 1

        def sl_map(sl_, m):
            return slice(int(m[sl_.start]) if sl_.stop > sl_.start else 0, int(m[sl_.stop - 1]) + 1) \
                if sl_.stop > sl_.start else slice(0, 0)

        self.cols_y = sl_map(self.cols_y, cmap)
        self.cols_extra = sl_map(self.cols_extra, cmap)
        self.rows_t0 = sl_map(self.rows_t0, rmap)
        self.rows_extra = sl_map(self.rows_extra, rmap)
        self.cols_U = sl_map(b.cols_U, cmap)
        self.A = self.A[keep_rows][:, keep_cols].tocsc()
        self.row_lo, self.row_hi = self.row_lo[keep_rows], self.row_hi[keep_rows]
        self.col_lo, self.col_hi = self.col_lo[keep_cols], self.col_hi[keep_cols]
        self.cost = self.cost[keep_cols]
        self.n_cols = int(keep_cols.sum())
        self.n_screened = int(drop.sum())

    def highs(self, strategy=1):
        return _pass_lp(self.cost, self.col_lo, self.col_hi, self.A, self.row_lo, self.row_hi, strategy)

    def unpack(self, x):
        x = np.asarray(x, dtype=float)
        U = x[self.cols_U]
        box = self.builder.data.input_box
        if box is not None and U.size:
            N = self.builder.data.N
            U = np.clip(U, np.tile(box[0], N), np.tile(box[1], N))
        return U, x[self.cols_y], x[self.cols_extra]


def _run(h):
    """(status, x) of a HiGHS solve; one cold retry on numerical trouble."""
    import highspy

    h.run()
    st = h.getModelStatus()
    if st not in (highspy.HighsModelStatus.kOptimal, highspy.HighsModelStatus.kInfeasible):
        h.clearSolver()
        h.run()
        st = h.getModelStatus()
    if st == highspy.HighsModelStatus.kOptimal:
        return "optimal", np.array(h.getSolution().col_value, dtype=float)
    if st in (highspy.HighsModelStatus.kInfeasible, highspy.HighsModelStatus.kUnboundedOrInfeasible):
        h.clearSolver()
        return "infeasible", None
    h.clearSolver()
    return h.modelStatusToString(st), None


def _alpha_builder(problem, alpha, pwa_accuracy, form="lambda"):
    """ChanceOpenLP at level α: PWA on [δ_lb, 1 − α], Σδ ≤ 1 − α − margin. None if Σδ_lb > 1 − α."""
    data = chance_data(problem)
    L = max(data.L, 1)
    Lr = int(np.sum(data.random_rows))
    delta_lb = max(float(pwa_accuracy) / L / 10.0, 1e-8)
    room = 1.0 - alpha - _BUDGET_MARGIN
    if Lr and (room <= Lr * delta_lb * (1 + 1e-9) or 1.0 - alpha <= delta_lb * (1 + 1e-6)):
        return None
    b = ChanceOpenLP(problem, pwa_accuracy, budget_row=True, max_delta=min(0.5, max(1.0 - alpha, 2 * delta_lb)),
                     form=form)
    b.row_upper[b.row_budget] = room if Lr else max(room, 0.0)
    return b


# ============================================================================================
# the ray-shooting LP (5.19), built once
# ============================================================================================
class _RayLP:
    r"""max θ s.t. y − θ e = ȳ, x0 = c + Z y ∈ T_0, α-level chance rows — built once.

    ``solve(ȳ, e)`` changes the r row bounds (anchor) and the r coefficients of θ's column
    (direction) and re-solves from the previous basis.
    """

    def __init__(self, problem, alpha, pwa_accuracy, sl: _Slice, A0, b0):
        self.builder = _alpha_builder(problem, alpha, pwa_accuracy)
        if self.builder is None:
            raise _EmptyLevel()
        r = sl.r
        self.sl, self.r = sl, r
        nb = self.builder.n_cols
        # extra column θ; rows  y − θ e = ȳ  (θ coefficients start at −e_1)
        Ae = sp.hstack([sp.csr_matrix((r, nb)), sp.identity(r, format="csr"),
                        sp.csr_matrix((-np.eye(r)[:, :1]))], format="csr")
        self.comp = _Composed(self.builder, sl, A0, b0, extra_cols=1, extra_rows=(Ae, np.zeros(r), np.zeros(r)))
        comp = self.comp
        comp.cost[:] = 0.0
        comp.cost[comp.cols_extra] = -1.0  # maximise θ
        comp.col_lo[comp.cols_extra] = 0.0
        # primal simplex: a new direction changes one column, a new anchor r row bounds;
        # measured 4-5x fewer iterations than dual simplex on CWH and the 40-D chain
        self.h = comp.highs(strategy=4)
        self.col_theta = comp.cols_extra.start
        self.rows_eq = np.arange(comp.rows_extra.start, comp.rows_extra.stop, dtype=np.int32)
        self.e = np.eye(r)[0]
        self.ybar = None
        self.n_solves = 0

    def _set(self, ybar, e):
        h = self.h
        if self.ybar is None or np.any(ybar != self.ybar):
            h.changeRowsBounds(self.r, self.rows_eq, np.asarray(ybar, float), np.asarray(ybar, float))
            self.ybar = np.array(ybar, dtype=float)
        for j in np.flatnonzero((e != self.e)):
            h.changeCoeff(int(self.rows_eq[j]), self.col_theta, float(-e[j]))
        self.e = np.array(e, dtype=float)

    def solve(self, ybar, e):
        """(status, θ, U) of (5.19) from anchor ȳ along e (slice coordinates)."""
        self._set(ybar, e)
        st, x = _run(self.h)
        self.n_solves += 1
        if st != "optimal":
            return st, 0.0, None
        U, _, ext = self.comp.unpack(x)
        return st, max(0.0, float(ext[0])), U

    def feasible_input(self, y):
        """An α-level feasible U at the fixed point y (θ fixed to 0), or None."""
        h = self.h
        h.changeColBounds(self.col_theta, 0.0, 0.0)
        try:
            st, th, U = self.solve(y, self.e)
        finally:
            h.changeColBounds(self.col_theta, 0.0, np.inf)
        return U if st == "optimal" else None


class _EmptyLevel(Exception):
    """The α-level chance rows cannot hold (Σ δ_lb > 1 − α)."""


# ============================================================================================
# anchors: (5.18), (5.20), mve
# ============================================================================================
def _most_safe(problem, pwa_accuracy, sl, A0, b0):
    """(5.18): min Σδ over (y, U, δ, z) with PWA on [δ_lb, 0.5]. Returns (x, U, bound) or None."""
    builder = ChanceOpenLP(problem, pwa_accuracy)
    comp = _Composed(builder, sl, A0, b0)
    st, x = _run(comp.highs())
    if st != "optimal":
        return None
    U, y, _ = comp.unpack(x)
    x0 = sl.to_x(y)
    bound, _ = builder.certificate(x0, U)
    return x0, U, bound


def _cheby(ray: _RayLP, sl, A0, b0):
    """(5.20): max R s.t. a_iᵀ x0 + R ‖Zᵀ a_i‖ ≤ b_i, α-level chance rows. Returns (y, R) or None."""
    builder = ray.builder
    col = np.linalg.norm(A0, axis=1).reshape(-1, 1)
    comp = _Composed(builder, sl, A0, b0, extra_cols=1, t0_extra=col)
    comp.cost[:] = 0.0
    comp.cost[comp.cols_extra] = -1.0
    comp.col_lo[comp.cols_extra] = 0.0
    st, x = _run(comp.highs())
    if st != "optimal":
        return None
    _, y, ext = comp.unpack(x)
    return y, float(ext[0])


def _mve(problem, alpha, pwa_accuracy, sl, A0, b0):
    r"""Centre of the maximum-volume ellipsoid {ȳ + E u : ‖u‖ ≤ 1} ⊆ T_0 ∩ slice whose centre
    satisfies the α-level chance rows (log det E, cvxpy + Clarabel). Returns (ȳ, E) or None.

    The chance rows are taken in ChanceOpenLP's ``form="epigraph"`` (same PWA, same knots, so
    the same feasible x0 as the λ-form ray LP): Clarabel fails on the λ-form's many
    equality rows on CWH, and solves the epigraph form reliably."""
    import cvxpy as cp

    builder = _alpha_builder(problem, alpha, pwa_accuracy, form="epigraph")
    comp = _Composed(builder, sl, A0, b0)
    r = sl.r
    xv = cp.Variable(comp.n_cols)
    y = xv[comp.cols_y]
    E = cp.Variable((r, r), PSD=True)
    nb = comp.rows_t0.start  # the (screened) chance rows come first
    A = comp.A.tocsr()[:nb]
    lo_b, hi_b = comp.row_lo[:nb], comp.row_hi[:nb]
    eq = np.isfinite(lo_b) & (lo_b == hi_b)
    cons = [A[~eq] @ xv <= hi_b[~eq]]
    if np.any(eq):
        cons.append(A[eq] @ xv == hi_b[eq])
    low = np.isfinite(lo_b) & ~eq
    if np.any(low):
        cons.append(A[low] @ xv >= lo_b[low])
    lo, hi = comp.col_lo, comp.col_hi  # column bounds (only the finite ones)
    fl, fh = np.flatnonzero(np.isfinite(lo)), np.flatnonzero(np.isfinite(hi))
    if fl.size:
        cons.append(xv[fl] >= lo[fl])
    if fh.size:
        cons.append(xv[fh] <= hi[fh])
    b0m = b0 - _ROW_MARGIN * (1.0 + np.abs(b0))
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
def _certify(problem, builder, x, U):
    if U is None or not problem.tube.contains_initial(x):
        return -np.inf
    bound, _ = builder.certificate(x, U)
    return bound


def _certified_point(problem, builder, alpha, x, U, xa, Ua):
    """(x, U, bound, λ): x itself if certified ≥ α, else a backoff toward the anchor (xa, Ua),
    whose (x, U) mix is α-feasible by convexity of the LP."""
    b = _certify(problem, builder, x, U)
    if b >= alpha:
        return x, U, b, 1.0
    if U is None:
        return xa, Ua, _certify(problem, builder, xa, Ua), 0.0
    for lam in _BACKOFF:
        xl = xa + lam * (x - xa)
        Ul = Ua + lam * (U - Ua)
        b = _certify(problem, builder, xl, Ul)
        if b >= alpha:
            return xl, Ul, b, lam
    return xa, Ua, _certify(problem, builder, xa, Ua), 0.0


# ============================================================================================
# batch workers (picklable; a model is built once per process and reused)
# ============================================================================================
_WORKER: Dict[str, Any] = {}


def _worker_model(spec):
    import threading

    key = (spec["token"], threading.get_ident())  # HiGHS objects are not shared across threads
    m = _WORKER.get(key)
    if m is None:
        if len(_WORKER) > 16:
            _WORKER.clear()
        sl = spec["slice"]
        m = _RayLP(spec["problem"], spec["alpha"], spec["pwa_accuracy"], sl, spec["A0"], spec["b0"])
        _WORKER[key] = m
    return m


def _ray_batch(spec, tasks):
    """Solve (5.19) for tasks [(index, ybar, e)]; returns [(index, status, θ, U)]."""
    model = spec.get("model") or _worker_model(spec)
    out = []
    for idx, ybar, e in tasks:
        st, th, U = model.solve(ybar, e)
        out.append((idx, st, th, U))
    return out


def _genzps_batch(spec, tasks):
    """Bisection (genzps-open) for tasks [(index, xa, d, θ_lb, θ_ub, seed)]."""
    out = []
    for task in tasks:
        out.append(_genzps_direction(spec, *task))
    return out


def _genzps_point(spec, x, seed):
    from .genzps_open import solve as genzps_solve

    res = genzps_solve(spec["problem"], x, accuracy=spec["accuracy"], thresh=spec["thresh"],
                       rng=np.random.default_rng([abs(int(v)) for v in seed]),
                       init=spec.get("init", "auto"))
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


# ============================================================================================
# executor plumbing: serial, adaptive process pool, any Executor / apply_async pool
# ============================================================================================
class _PoolAdapter:
    """Make a ``multiprocessing.Pool``-like object (``apply_async``) look like an Executor."""

    def __init__(self, pool):
        self.pool = pool

    def submit(self, fn, *args):
        fut = cf.Future()
        fut.set_running_or_notify_cancel()
        self.pool.apply_async(fn, args, callback=fut.set_result, error_callback=fut.set_exception)
        return fut


def _as_executor(executor):
    if executor is None:
        return None
    if hasattr(executor, "submit"):
        return executor
    if hasattr(executor, "apply_async"):
        return _PoolAdapter(executor)
    raise TypeError(f"executor: expected a concurrent.futures.Executor or a pool with apply_async, "
                    f"got {type(executor).__name__}")


def _batches(tasks, n_batches):
    n_batches = max(1, min(n_batches, len(tasks)))
    return [list(b) for b in np.array_split(np.arange(len(tasks)), n_batches)], n_batches


def _dispatch(fn, spec_local, spec_remote, tasks, executor, time_budget, t_start, bar, pool_threshold,
              max_workers, first_batch=8):
    """Run ``fn(spec, batch)`` over ``tasks``; returns (results, info). Anytime: stops at the budget."""
    results: List = []
    info = {"executor": "serial", "timed_out": False, "n_tasks": len(tasks)}
    deadline = None if time_budget is None else t_start + float(time_budget)
    remaining = list(tasks)

    def serial(batch_tasks):
        for t in batch_tasks:
            if deadline is not None and time.perf_counter() > deadline:
                info["timed_out"] = True
                return False
            results.extend(fn(spec_local, [t]))
            bar.update(1)
        return True

    ex = _as_executor(executor)
    own_pool = None
    failed: List = []  # batches an executor could not run (solved serially at the end)
    if ex is None:
        head, remaining = remaining[:first_batch], remaining[first_batch:]
        t0 = time.perf_counter()
        if not serial(head):
            return results, info
        per = (time.perf_counter() - t0) / max(len(head), 1)
        est = per * len(remaining)
        info["estimated_remaining_s"] = est
        ncpu = os.cpu_count() or 1
        if remaining and est > pool_threshold and ncpu > 1 and spec_remote is not None:
            import multiprocessing as mp

            workers = max(1, min(ncpu, max_workers or ncpu))
            own_pool = cf.ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"))
            ex = own_pool
            info["executor"] = f"process-pool({workers}, auto)"
        else:
            serial(remaining)
            return results, info
    else:
        info["executor"] = type(executor).__name__
    try:
        workers = max_workers or getattr(ex, "_max_workers", None) or (os.cpu_count() or 2)
        idx_batches, _ = _batches(remaining, 2 * int(workers))
        futs = {}
        for bt in idx_batches:
            batch = [remaining[i] for i in bt]
            try:
                futs[ex.submit(fn, spec_remote, batch)] = batch
            except Exception as exc:  # e.g. a broken pool: solve this batch here
                info.setdefault("batch_errors", []).append(repr(exc))
                failed.append(batch)
        pending = set(futs)
        while pending:
            timeout = None if deadline is None else max(0.0, deadline - time.perf_counter())
            done, pending = cf.wait(pending, timeout=timeout, return_when=cf.FIRST_COMPLETED)
            for f in done:
                try:
                    results.extend(f.result())
                    bar.update(len(futs[f]))
                except Exception as exc:  # a failed batch (worker crash, pickling...): redo it here
                    info.setdefault("batch_errors", []).append(repr(exc))
                    failed.append(futs[f])
            if deadline is not None and time.perf_counter() >= deadline and pending:
                info["timed_out"] = True
                for f in pending:
                    f.cancel()
                break
    finally:
        if own_pool is not None:
            own_pool.shutdown(wait=not info["timed_out"], cancel_futures=True)
    for batch in failed:  # serial fallback for batches the executor could not run
        if not serial(batch):
            break
    return results, info


def _progress(total, enabled, desc):
    try:
        from tqdm.auto import tqdm
    except ImportError:  # pragma: no cover
        enabled = False
    if not enabled:
        class _Null:
            def update(self, k=1):
                pass

            def close(self):
                pass
        return _Null()
    return tqdm(total=total, desc=desc, leave=False)


# ============================================================================================
# assembling the result
# ============================================================================================
def _hull_result(points, controllers, bounds, kinds, n, **kw):
    """SetResult whose polytope is conv(points); vertices = extreme points (with their data)."""
    if len(points) == 0:
        return SetResult(Polytope.empty(n), np.zeros((0, n)), [], np.zeros(0), **kw)
    P = np.asarray(points, dtype=float)
    poly = Polytope.from_vertices(P)
    V = poly.vertices()
    keep = []
    scale = max(1.0, float(np.max(np.abs(P))))
    for v in V:
        j = int(np.argmin(np.linalg.norm(P - v, axis=1)))
        if np.linalg.norm(P[j] - v) <= 1e-7 * scale and j not in keep:
            keep.append(j)
    if len(keep) < V.shape[0]:  # qhull returned points that are not inputs (should not happen)
        keep = list(range(P.shape[0]))
    kw.setdefault("extra", {})["vertex_kind"] = [kinds[j] for j in keep]
    return SetResult(poly, P[keep], [controllers[j] for j in keep], np.asarray([bounds[j] for j in keep]), **kw)


def _controller(problem, U):
    return AffineController.open_loop(U, problem.input_dim, problem.disturbance_dim)


# ============================================================================================
# chance-open
# ============================================================================================
def _chance_open(problem, alpha, D, sl, A0, b0, compute_style, pwa_accuracy, executor, time_budget,
                 progress, t_start, pool_threshold, max_workers):
    n = problem.state_dim
    common = dict(method="chance-open", alpha=alpha, problem=problem,
                  slice_basis=(sl.c, sl.Z) if sl.r < n else None)
    extra: Dict[str, Any] = {"compute_style": compute_style}
    ms = _most_safe(problem, pwa_accuracy, sl, A0, b0)
    if ms is None:
        return _hull_result([], [], [], [], n, most_safe_state=None, most_safe_probability=None, status="empty",
                            solve_time=time.perf_counter() - t_start, directions_total=len(D),
                            message="(5.18) is infeasible: no x0 in T_0 has an open-loop input with every "
                                    "tube row at risk <= 0.5", extra=extra, **common)
    xmax, Umax, beta = ms
    extra["t_most_safe"] = time.perf_counter() - t_start
    if beta < alpha:
        return _hull_result([], [], [], [], n, most_safe_state=xmax, most_safe_probability=beta, status="empty",
                            solve_time=time.perf_counter() - t_start, directions_total=len(D),
                            message=f"the most-safe state (5.18) has bound {beta:.4f} < alpha = {alpha}: the "
                                    "chance-open set is empty (Alg. 6, line 8)", extra=extra, **common)
    try:
        ray = _RayLP(problem, alpha, pwa_accuracy, sl, A0, b0)
    except _EmptyLevel:  # pragma: no cover - beta >= alpha excludes it
        return _hull_result([], [], [], [], n, most_safe_state=xmax, most_safe_probability=beta, status="empty",
                            solve_time=time.perf_counter() - t_start, directions_total=len(D),
                            message="alpha too close to 1 for the PWA domain", extra=extra, **common)
    builder = ray.builder
    anchors = []  # (name, x, U, bound, dirs (k, r))
    if compute_style in ("max_safe_init", "all"):
        anchors.append(("max_safe_init", xmax, Umax, _certify(problem, builder, xmax, Umax), D))
    if compute_style in ("cheby", "all"):
        cb = _cheby(ray, sl, A0, b0)
        if cb is not None:
            y, R = cb
            extra["cheby_radius"] = R
            U = ray.feasible_input(y)
            x, U, b, lam = _certified_point(problem, builder, alpha, sl.to_x(y), U, xmax, Umax)
            anchors.append(("cheby", x, U, b, D))
        else:
            extra["cheby_failed"] = True
            if compute_style == "cheby":
                anchors.append(("max_safe_init", xmax, Umax, _certify(problem, builder, xmax, Umax), D))
        extra["t_cheby"] = time.perf_counter() - t_start
    if compute_style in ("mve", "all"):
        mv = _mve(problem, alpha, pwa_accuracy, sl, A0, b0)
        if mv is not None:
            y, E = mv
            U = ray.feasible_input(y)
            x, U, b, lam = _certified_point(problem, builder, alpha, sl.to_x(y), U, xmax, Umax)
            ED = D @ E.T
            nrm = np.linalg.norm(ED, axis=1)
            Dm = np.where(nrm[:, None] > 1e-12, ED / np.maximum(nrm, 1e-300)[:, None], D)
            anchors.append(("mve", x, U, b, Dm))
            extra["mve_shape"] = E
        else:  # fall back to the most-safe anchor (reported)
            extra["mve_failed"] = getattr(_mve, "last_error", "no optimal solution")
            if compute_style == "mve":
                anchors.append(("max_safe_init", xmax, Umax, _certify(problem, builder, xmax, Umax), D))
        extra["t_mve"] = time.perf_counter() - t_start
    extra["anchors"] = {name: x for name, x, *_ in anchors}
    tasks = []
    for a, (name, x, U, b, Ds) in enumerate(anchors):
        ya = sl.to_y(x)
        for i, e in enumerate(Ds):
            tasks.append((len(tasks), ya, e))
    meta = [(a, i) for a, anc in enumerate(anchors) for i in range(len(anc[4]))]
    bar = _progress(len(tasks), progress, "chance-open directions")
    token = uuid.uuid4().hex
    spec_local = {"model": ray}
    spec_remote = {"token": token, "problem": problem, "alpha": alpha, "pwa_accuracy": pwa_accuracy, "slice": sl,
                   "A0": A0, "b0": b0}
    try:
        res, info = _dispatch(_ray_batch, spec_local, spec_remote, tasks, executor, time_budget, t_start, bar,
                              pool_threshold, max_workers)
    finally:
        bar.close()
    extra.update(info)
    extra["t_directions"] = time.perf_counter() - t_start
    points, ctrls, bounds, kinds = [], [], [], []
    for name, x, U, b, _ in anchors:  # anchors are certified points too
        if b >= alpha:
            points.append(x), ctrls.append(_controller(problem, U)), bounds.append(b), kinds.append(f"anchor:{name}")
    n_fail = 0
    thetas = np.full(len(tasks), np.nan)
    for idx, st, th, U in sorted(res, key=lambda t: t[0]):  # executor-independent order
        a, i = meta[idx]
        name, xa, Ua, ba, Ds = anchors[a]
        if st != "optimal":
            n_fail += 1
            continue
        thetas[idx] = th
        x = xa + th * (sl.Z @ Ds[i])
        x, U, b, lam = _certified_point(problem, builder, alpha, x, U, xa, Ua)
        if b >= alpha:
            points.append(x), ctrls.append(_controller(problem, U)), bounds.append(b), kinds.append(name)
        else:  # pragma: no cover - the anchor itself is certified
            n_fail += 1
    extra["thetas"] = thetas
    extra["n_lp_solves"] = len(res)
    done = len(res)
    status = "time-budget" if info["timed_out"] else ("partial" if n_fail else "ok")
    msg = (f"Alg. 6 chance-open ({compute_style}): {done}/{len(tasks)} line-search LPs"
           + (f", {n_fail} failed" if n_fail else "") + (", stopped by time_budget" if info["timed_out"] else ""))
    return _hull_result(points, ctrls, bounds, kinds, n, most_safe_state=xmax, most_safe_probability=beta,
                        status=status, solve_time=time.perf_counter() - t_start, message=msg,
                        directions_done=done, directions_total=len(tasks), extra=extra, **common)


# ============================================================================================
# genzps-open
# ============================================================================================
def _ray_to_polytope(A, b, x, d):
    """max θ ≥ 0 with A(x + θ d) ≤ b (∞ if unbounded along d)."""
    ad = A @ d
    slack = b - A @ x
    pos = ad > 1e-12
    if not np.any(pos):
        return np.inf
    return max(0.0, float(np.min(slack[pos] / ad[pos])))


def _genzps_open(problem, alpha, D, sl, A0, b0, compute_style, pwa_accuracy, executor, time_budget, progress,
                 t_start, pool_threshold, max_workers, accuracy, tol_bisect, rng):
    n = problem.state_dim
    common = dict(method="genzps-open", alpha=alpha, problem=problem,
                  slice_basis=(sl.c, sl.Z) if sl.r < n else None)
    extra: Dict[str, Any] = {"accuracy": accuracy, "tol_bisect": tol_bisect}
    thresh = min(1.0, alpha + 1.2 * accuracy)
    spec = {"problem": problem, "alpha": alpha, "accuracy": accuracy, "thresh": thresh, "tol_bisect": tol_bisect}
    seed = int(np.random.default_rng(rng).integers(2**31 - 1))
    # lower bracket: the chance-open set (alpha >= 0.5), its anchor = the most-safe state
    lower = None
    if alpha >= 0.5:
        lower = _chance_open(problem, alpha, D, sl, A0, b0, compute_style, pwa_accuracy, None, None, False,
                             time.perf_counter(), pool_threshold, max_workers)
        extra["chance_open"] = lower
    ms = lower.most_safe_state if lower is not None else None
    if ms is None:
        m = _most_safe(problem, pwa_accuracy, sl, A0, b0)
        ms = m[0] if m is not None else sl.to_x(Polytope(A0, b0, dim=sl.r).chebyshev_center()[0])
    xa = np.asarray(ms, dtype=float)
    # the anchor is evaluated without the early stop at thresh: its value is the reported
    # most-safe (conservative) probability
    Ua, pa = _genzps_point(dict(spec, thresh=1.0), xa, [seed, 1 << 20, 0])
    extra["anchor_conservative"] = pa
    if Ua is None or pa < alpha:
        if lower is not None and not lower.is_empty:
            pass  # fall back to the certified chance-open set below
        else:
            return _hull_result([], [], [], [], n, most_safe_state=xa, most_safe_probability=pa, status="empty",
                                solve_time=time.perf_counter() - t_start, directions_total=len(D),
                                message=f"genzps-open: the conservative Genz value at the anchor is {pa:.4f} < "
                                        f"alpha (an approximation: the set may still be non-empty)",
                                extra=extra, **common)
    # brackets
    Zd = D @ sl.Z.T  # (k, n) full-space directions
    T0 = problem.tube[0]
    tasks, lows = [], []
    ray = None
    for i, d in enumerate(Zd):
        hi = _ray_to_polytope(T0.A, T0.b, xa, d)
        lo = 0.0
        if lower is not None and not lower.is_empty and lower.polytope.contains(xa, tol=1e-7):
            lo = min(hi, _ray_to_polytope(lower.polytope.A, lower.polytope.b, xa, d))
        lows.append(lo)
        tasks.append((i, xa, d, lo, hi, seed))
    bar = _progress(len(tasks), progress, "genzps-open directions")
    try:
        res, info = _dispatch(_genzps_batch, spec, spec, tasks, executor, time_budget, t_start, bar,
                              pool_threshold, max_workers, first_batch=2)
    finally:
        bar.close()
    extra.update(info)
    points, ctrls, bounds, kinds = [], [], [], []
    if Ua is not None and pa >= alpha:
        points.append(xa), ctrls.append(_controller(problem, Ua)), bounds.append(pa), kinds.append("anchor:genzps")
    n_evals = 0
    for idx, th, best, k in sorted(res, key=lambda t: t[0]):
        n_evals += k
        d = Zd[idx]
        if best is not None:
            points.append(xa + th * d), ctrls.append(_controller(problem, best[1]))
            bounds.append(best[2]), kinds.append("genzps")
            continue
        lo = lows[idx]
        if lower is None or lower.is_empty:
            continue  # only the anchor along this direction
        # the lower bracket point: certified by the alpha-level chance-open LP
        if ray is None:
            ray = _RayLP(problem, alpha, pwa_accuracy, sl, A0, b0)
        for lam in (1.0, 1 - 1e-6, 1 - 1e-3, 0.99, 0.9, 0.5, 0.0):
            x = xa + lam * lo * d
            U = ray.feasible_input(sl.to_y(x))
            b = _certify(problem, ray.builder, x, U)
            if b >= alpha:
                points.append(x), ctrls.append(_controller(problem, U)), bounds.append(b), kinds.append("chance-open")
                break
    extra["genzps_evaluations"] = n_evals
    status = "time-budget" if info["timed_out"] else "ok"
    msg = (f"genzps-open ray shooting: {len(res)}/{len(tasks)} directions, {n_evals} genzps evaluations; "
           "vertices accepted on the conservative Genz value (estimate - error >= alpha): an approximation, "
           "not a certificate (vertex_kind 'chance-open' vertices are certified)")
    return _hull_result(points, ctrls, bounds, kinds, n, most_safe_state=xa, most_safe_probability=pa, status=status,
                        solve_time=time.perf_counter() - t_start, message=msg, directions_done=len(res),
                        directions_total=len(tasks), extra=extra, **common)


# ============================================================================================
# Lagrangian
# ============================================================================================
def _lagrangian(problem, alpha, method, directions, sl, init_set, options, t_start):
    from .lagrangian import lag_over, lag_under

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
    return SetResult(P if not empty else Polytope.empty(n), V, [None] * V.shape[0], np.full(V.shape[0], b),
                     None, None, "empty" if empty else "ok", method, alpha, time.perf_counter() - t_start,
                     message=f"{method} via lagrangian.py ({res.status})",
                     extra={"lagrangian": res}, problem=problem,
                     slice_basis=(sl.c, sl.Z) if sl.r < n else None)


# ============================================================================================
# entry point
# ============================================================================================
_CHANCE_OPTS = {"pool_threshold", "max_workers", "verbose"}
_GENZPS_OPTS = _CHANCE_OPTS | {"tol_bisect", "accuracy", "desired_accuracy", "rng"}


def sreach_set(problem, alpha, method: str = "chance-open", directions=None, *, compute_style: str = "all",
               init_set=None, pwa_accuracy: float = 1e-3, executor=None, time_budget: Optional[float] = None,
               progress: bool = True, **options) -> SetResult:
    r"""Polytopic approximation of the α-level stochastic reach set (SReachTools' ``SReachSet``).

    Parameters
    ----------
    problem : ReachProblem
        Linear (LTI/LTV) system with a Gaussian disturbance and a bounded target tube.
    alpha : float in (0, 1]
        Probability threshold. ``chance-open`` requires α ≥ 0.5.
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
    **options
        genzps-open: ``tol_bisect`` (1e-2, absolute θ), ``accuracy`` (5e-2; alias
        ``desired_accuracy``), ``rng``. chance-open / genzps-open: ``pool_threshold``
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
        α outside (0, 1], α < 0.5 for chance-open, unknown method/style/options, unbounded
        tube sets, a slice that misses T_0, directions of the wrong dimension.
    """
    t_start = time.perf_counter()
    if method not in SET_METHODS:
        raise ValueError(f"method: expected one of {SET_METHODS}, got {method!r}")
    alpha = _check_alpha(alpha)
    _check_problem(problem)
    if compute_style not in COMPUTE_STYLES:
        raise ValueError(f"compute_style: expected one of {COMPUTE_STYLES}, got {compute_style!r}")
    if time_budget is not None:
        try:
            time_budget = float(time_budget)
        except (TypeError, ValueError):
            raise ValueError(f"time_budget: expected a number of seconds, got {time_budget!r}") from None
        if not time_budget > 0:
            raise ValueError(f"time_budget: expected a positive number of seconds, got {time_budget!r}")
    n = problem.state_dim
    sl = _Slice(n, init_set)
    if method in ("lag-under", "lag-over"):
        return _lagrangian(problem, alpha, method, directions, sl, init_set, options, t_start)
    if method == "chance-open" and alpha < 0.5:
        raise ValueError(f"alpha: chance-open needs alpha >= 0.5 (got {alpha}): the risk allocation is convex "
                         "only where Phi^-1(1 - delta) is convex, delta <= 0.5 (LOE13; OW08); use genzps-open or "
                         "lag-under for alpha < 0.5")
    dist = problem.system.disturbance
    if dist is None or not getattr(dist, "is_gaussian", False):
        raise ValueError(f"problem: {method} needs a Gaussian disturbance")
    known = _CHANCE_OPTS if method == "chance-open" else _GENZPS_OPTS
    unknown = sorted(set(options) - known)
    if unknown:
        raise ValueError(f"options: unknown option(s) {unknown} for {method} (known: {sorted(known)})")
    D = _directions(directions, sl)
    A0, b0 = _t0_in_slice(problem, sl)
    pool_threshold = float(options.get("pool_threshold", 10.0))
    max_workers = options.get("max_workers")
    if method == "chance-open":
        return _chance_open(problem, alpha, D, sl, A0, b0, compute_style, pwa_accuracy, executor, time_budget,
                            progress, t_start, pool_threshold, max_workers)
    accuracy = float(options.get("accuracy", options.get("desired_accuracy", 5e-2)))
    if not 0 < accuracy < 1:
        raise ValueError(f"accuracy: expected a number in (0, 1), got {accuracy!r}")
    tol_bisect = float(options.get("tol_bisect", 1e-2))
    if not tol_bisect > 0:
        raise ValueError(f"tol_bisect: expected a positive number, got {tol_bisect!r}")
    return _genzps_open(problem, alpha, D, sl, A0, b0, compute_style, pwa_accuracy, executor, time_budget,
                        progress, t_start, pool_threshold, max_workers, accuracy, tol_bisect,
                        options.get("rng", 0))
