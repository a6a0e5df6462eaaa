r"""The step path's compiled rows: one time step's chance rows as dense arrays, laid out once.

A shield's plans from time t have a free part d (open-loop inputs, or the bias of an affine
plan with its gain fixed). Every chance row of the remaining horizon — the tube rows, and for
feedback plans the random input rows — is affine in d and in the state x_t:

.. math::

    \text{margin}_i = r_i - X_i x_t - a_i^\top d, \qquad \sigma_i \ge 0,

which is :class:`~safety_filters.reach.chance.ChanceRows` (the one place the chance rows are
formulated: ``open_loop`` (5.15), ``fixed_gain`` (5.6f)–(5.6g) with M fixed) densified, with
the rows' dependence on x made explicit. :class:`StepRows` keeps them per (time, gain) with the
problem's compiled data, so a step is

* ``c = rows.offset(x)`` — one matrix–vector product per observed state (kept for the step);
* ``rows.risk(c, d)`` — the exact Boole risk (5.7) of a plan: one compiled pass over the rows
  (:func:`safety_filters.shields.exact.risk`: exact Gaussian tails, deterministic rows 0/1,
  inputs outside the box counted as violated input rows), the function the budget uses;
* ``rows.project(c, ...)`` / ``rows.min_risk(c, ...)`` — the exact-risk step problems on the
  first ``window`` entries of d (the rest kept), :mod:`.exact`.

The risk equals :func:`~safety_filters.reach.chance.boole_risk` ``.total`` of the plan's
controller (tested to 1e-12): open loop — the tube rows plus the deterministic input rows
(the box, tolerance :data:`~safety_filters.reach.chance.INPUT_TOL`); fixed-gain affine —
tube rows, the random input rows of times ≥ 1 (tolerance INPUT_TOL when one is deterministic)
and u_t's box.
"""

from __future__ import annotations

from typing import Optional

import numpy as np

from safety_filters.reach.chance import DETERMINISTIC_MARGIN, INPUT_TOL, ChanceRows
from safety_filters.reach.risk_models import model_of

__all__ = ["StepRows", "RISK_TIE_BREAK", "SOLVER_ITERATIONS", "SOLVER_STATUS", "kernels"]

#: Status codes of the compiled step problems (:mod:`.exact`).
SOLVER_STATUS = {0: "optimal", 1: "iteration-limit", 2: "line-search", 3: "numerical"}

_KERNELS = None


def kernels():
    """The compiled kernels (:mod:`.exact`), imported on first use: numba and its compilation
    cost nothing to a process that never steps a shield (e.g. ``sreach-verify``)."""
    global _KERNELS
    if _KERNELS is None:
        from . import exact

        _KERNELS = exact
    return _KERNELS

#: Weight ε of the exact risk in the projection's objective, relative to the squared weighted
#: size of the input box: among equally close first inputs the least-risk plan (as the LPs'
#: Σδ tie-break).
RISK_TIE_BREAK = 1e-7

#: Iteration limit of the interior-point projection (measured on CWH: median 10).
SOLVER_ITERATIONS = 40

#: Budgets below this leave nothing to project (the fallback is all there is).
MIN_BUDGET = 1e-12

#: Relative budget margin of a windowed projection (its right-hand sides are c − A_rest d_rest).
WINDOW_MARGIN = 1e-7

#: Random rows whose margin stays above this many standard deviations over the window's box
#: are left out of the window's problem (Φ(−10) ≈ 7.6e-24 each).
SCREEN_SIGMAS = 10.0


def _box_max(M, lo, hi) -> np.ndarray:
    """Per row, the largest m_iᵀ d over the box lo ≤ d ≤ hi (interval arithmetic; +inf where a
    row has weight on an unbounded side)."""
    with np.errstate(invalid="ignore", over="ignore"):
        v = np.where(M > 0, M * hi, 0.0) + np.where(M < 0, M * lo, 0.0)
    return np.where(np.isnan(v), np.inf, v).sum(axis=1)


def _dense(M) -> np.ndarray:
    M = M.toarray() if hasattr(M, "toarray") else np.asarray(M, dtype=float)
    return np.ascontiguousarray(M, dtype=float)


class StepRows:
    """The chance rows of the plans from one time step, as dense arrays (module docstring).

    Parameters
    ----------
    rows : ChanceRows
        The rows in the plan's free part d (``coeffs``) with right-hand sides r.
    x_coeffs : (L, n) array
        X: the rows' dependence on the state x_t (G Ā_t for tube rows, 0 for input rows).
    d_lower, d_upper : (n_d,) arrays
        The box of d (u_t's entries: the input box; ±inf where d is unbounded).
    m : int
        Input dimension (u_t = d[:m]).
    row_tol : (L,) array, optional
        Tolerance of the deterministic (σ = 0) rows: violated when margin < −tol (0 default).
    window : int, optional
        Entries of d the step problems optimise (the rest kept from the start point); all by
        default.
    risk_model : RiskModel, optional
        Whose per-row bound the risks sum (:mod:`safety_filters.reach.risk_models`; default
        Gaussian: exact tails). The distribution-free models are never negligible far out, so
        their window problems keep every row (no screening).
    """

    __slots__ = ("A", "X", "rhs", "sigma", "tol", "lo", "hi", "m", "n_d", "window", "A_w", "A_rest", "lo_w",
                 "hi_w", "_gain", "_pos", "model", "risk_model", "det_margin", "_packed", "_rest_bound",
                 "_n_out", "_n_x")

    def __init__(self, rows: ChanceRows, x_coeffs, d_lower, d_upper, m: int, row_tol=None,
                 window: Optional[int] = None, risk_model=None):
        self._init(_dense(rows.coeffs), x_coeffs, rows.rhs, rows.sigma, d_lower, d_upper, m, row_tol, window,
                   risk_model)

    @classmethod
    def from_arrays(cls, A, X, rhs, sigma, d_lower, d_upper, m: int, row_tol=None, window=None,
                    risk_model=None) -> "StepRows":
        """The rows from dense arrays (coefficients A of d, X of x, right-hand sides, σ's)."""
        self = object.__new__(cls)
        self._init(np.ascontiguousarray(A, dtype=float), X, rhs, sigma, d_lower, d_upper, m, row_tol, window,
                   risk_model)
        return self

    def _init(self, A, x_coeffs, rhs, sigma, d_lower, d_upper, m, row_tol, window, risk_model=None):
        self.risk_model = model_of(risk_model)
        self.model = np.int64(self.risk_model.code)
        self.A = np.array(A, dtype=float, order="C")
        self.X = np.array(_dense(x_coeffs), order="C")
        self.rhs = np.array(rhs, dtype=float)
        self.sigma = np.array(sigma, dtype=float)
        L, n_d = self.A.shape
        if self.X.shape[0] != L:
            raise ValueError(f"x_coeffs: expected {L} rows, got {self.X.shape[0]}")
        self.tol = np.zeros(L) if row_tol is None else np.array(row_tol, dtype=float)
        self.lo = np.array(d_lower, dtype=float)  # copies: writable (see __init__'s note below)
        self.hi = np.array(d_upper, dtype=float)
        self.m, self.n_d = int(m), n_d
        k = n_d if window is None else max(self.m, min(n_d, int(window)))
        self.window = k
        self.A_w = np.array(self.A[:, :k], order="C")
        self.A_rest = np.array(self.A[:, k:], order="C")
        self.lo_w, self.hi_w = np.array(self.lo[:k]), np.array(self.hi[:k])
        self._gain, self._pos, self.det_margin = self._row_parts(self.A_w, self.sigma, self.rhs)
        self._packed = None  # (P, D) of packed(), built on first use
        self._n_out, self._n_x = self.m + n_d + 1, self.X.shape[1]  # accept's and observe's buffers
        self._rest_bound = None  # least_risk_bound's per-row interval bound, built on first use
        # (kept writable: the compiled kernels see one array type — a read-only flag is another
        # numba specialisation — and nothing outside this object holds them)

    def _row_parts(self, A_w, sigma, rhs):
        """(gain, random, dm) per row: the largest a_iᵀ d_w over the window's box (interval
        arithmetic; +inf where a row has weight on an unbounded entry — a row whose margin stays
        large over the whole box cannot matter to the window's problem: screened out of it, never
        out of a risk), whether the row is random (σ > 0), and the margin the step problems'
        candidates keep on deterministic rows, DETERMINISTIC_MARGIN · (1 + |r_i|), as the LPs do
        (hard_row_rhs: at margin 0 the env's own arithmetic violates them). Row by row."""
        pos = sigma > 0
        return (_box_max(A_w, self.lo_w, self.hi_w), pos,
                np.where(pos, 0.0, DETERMINISTIC_MARGIN * (1.0 + np.abs(rhs))))

    def stacked(self, A, X, rhs, sigma) -> "StepRows":
        """These rows followed by the dense rows (A, X, rhs, σ) (tolerance 0) with the same box,
        window and risk model — what :meth:`from_arrays` of the stacked arrays gives, with these
        rows' own per-row arrays reused instead of recomputed (the obstacle shield: its tube rows
        once per time, the avoidance rows of each step's normals)."""
        A = np.ascontiguousarray(A, dtype=float)
        X = np.ascontiguousarray(X, dtype=float)
        rhs, sigma = np.asarray(rhs, dtype=float).reshape(-1), np.asarray(sigma, dtype=float).reshape(-1)
        L = A.shape[0]
        if A.ndim != 2 or A.shape[1] != self.n_d or X.shape != (L, self.X.shape[1]) or rhs.size != L or sigma.size != L:
            raise ValueError(f"stacked: expected A ({L}, {self.n_d}), X ({L}, {self.X.shape[1]}) and {L} right-hand "
                             f"sides and σ's, got {A.shape}, {X.shape}, {rhs.shape}, {sigma.shape}")
        new = object.__new__(StepRows)
        k = self.window
        new.risk_model, new.model, new.m, new.n_d, new.window = self.risk_model, self.model, self.m, self.n_d, k
        new.A, new.X = np.vstack([self.A, A]), np.vstack([self.X, X])
        new.rhs, new.sigma = np.concatenate([self.rhs, rhs]), np.concatenate([self.sigma, sigma])
        new.tol = np.concatenate([self.tol, np.zeros(L)])
        new.lo, new.hi, new.lo_w, new.hi_w = self.lo, self.hi, self.lo_w, self.hi_w  # (never written)
        new.A_w, new.A_rest = np.vstack([self.A_w, A[:, :k]]), np.vstack([self.A_rest, A[:, k:]])
        gain, pos, dm = self._row_parts(A[:, :k], sigma, rhs)
        new._gain, new._pos = np.concatenate([self._gain, gain]), np.concatenate([self._pos, pos])
        new.det_margin = np.concatenate([self.det_margin, dm])
        new._packed = None
        new._rest_bound = None
        new._n_out, new._n_x = self._n_out, self._n_x
        return new

    # ------------------------------------------------------------------ construction
    @classmethod
    def open_loop(cls, data, window=None, risk_model=None) -> "StepRows":
        """The tube rows of open-loop plans from the tail data ``data`` (``problem.compile().tail(t)``)."""
        return cls(ChanceRows.open_loop(data), data.GA, data.input_lower, data.input_upper, data.m, window=window,
                   risk_model=risk_model)

    @classmethod
    def fixed_gain(cls, data, M, window=None, risk_model=None) -> "StepRows":
        """Tube and input rows of affine plans with the gain M fixed (u_t boxed, the rest free)."""
        rows = ChanceRows.fixed_gain(data, M)
        n_u = rows.n_rows - data.L
        X = np.vstack([data.GA, np.zeros((n_u, data.n))])
        tol = np.concatenate([np.zeros(data.L), np.full(n_u, INPUT_TOL)])
        lo, hi = np.full(data.m * data.N, -np.inf), np.full(data.m * data.N, np.inf)
        lo[: data.m], hi[: data.m] = data.input_lower[: data.m], data.input_upper[: data.m]
        return cls(rows, X, lo, hi, data.m, row_tol=tol, window=window, risk_model=risk_model)

    # ------------------------------------------------------------------ the step
    def offset(self, x) -> np.ndarray:
        """c = r − X x: the rows' right-hand sides at the state x (margin = c − A d)."""
        x = np.ascontiguousarray(x, dtype=float)
        return kernels().offset(self.X, self.rhs, x, np.empty(self.rhs.size))

    def packed(self):
        """(P, D): the rows in one float64 buffer (A, X, r, σ, tol, the box of d) and their sizes
        (L, n_d, n_x, m, risk model) — the step path's compiled calls take these two instead of
        seven arrays (:func:`safety_filters.shields.exact.accept`); built on first use."""
        pk = self._packed
        if pk is None:
            L = self.rhs.size
            P = np.concatenate([self.A.ravel(), self.X.ravel(), self.rhs, self.sigma, self.tol, self.lo, self.hi])
            D = np.array([L, self.n_d, self.X.shape[1], self.m, int(self.model)], dtype=np.int64)
            pk = self._packed = (P, D)
        return pk

    def observe(self, x_raw, d):
        """(x, c, R): the state x_raw as the shield's own float64 copy, the offset c at it and
        the exact risk R(d) — the observe step in one compiled call; R is NaN when x_raw has a
        wrong size or a non-finite entry."""
        P, D = self._packed or self.packed()
        x, c = np.empty(self._n_x), np.empty(self.sigma.size)
        return x, c, kernels().offset_risk(P, D, x_raw, d, x, c)

    def accept(self, c, u_raw, d_fb, budget, match_tol):
        """(code, out) of :func:`safety_filters.shields.exact.accept`: the candidates of a step
        that need no solve (out = clipped proposal, the direct candidate's free part, its risk).
        The proposal is clipped to the box of d's first m entries, the input box."""
        P, D = self._packed or self.packed()
        out = np.empty(self._n_out)
        return kernels().accept(P, D, c, u_raw, d_fb, budget, match_tol, out), out

    def least_risk_bound(self, c, u, d) -> float:
        """A lower bound of the least exact risk of the plans whose first input is u, whose
        other window entries range over their box and whose entries beyond the window are d's:
        each row's risk at its largest margin over that box (interval arithmetic), summed —
        Σ_i min ≤ min Σ_i. One risk evaluation; a bound above the budget proves that no such
        plan is admissible, so no solve can find one (the keep-slack override skips its first
        projection there, :meth:`Shield.filter <safety_filters.shields.base.Shield.filter>`)."""
        m, k = self.m, self.window
        shift, v, _ = self._rest()
        dd = np.array(d, dtype=float)
        dd[:m] = u
        dd[m:k] = v
        return self.risk(c + shift, dd)

    def _rest(self):
        """(shift, v, Q) of :meth:`least_risk_bound`, built on first use: v a point of the box of
        the window's entries after the first m (its centre; a finite end or 0 where unbounded),
        and per row the largest −a_iᵀ d_rest over that box plus a_iᵀ v — so that the margin of
        the plan (u, v, d_beyond) at the offset c + shift is the row's largest over the box; Q
        the deterministic rows' margins, shift and v in one buffer (:meth:`decide`'s)."""
        rb = self._rest_bound
        if rb is None:
            m, k = self.m, self.window
            lo, hi = self.lo[m:k], self.hi[m:k]
            Ar = self.A[:, m:k]
            with np.errstate(invalid="ignore", over="ignore"):  # (unbounded entries: ±inf, by design)
                v = np.where(np.isfinite(lo) & np.isfinite(hi), 0.5 * (lo + hi),
                             np.where(np.isfinite(lo), lo, np.where(np.isfinite(hi), hi, 0.0)))
                shift = _box_max(-Ar, lo, hi) + Ar @ v
            rb = self._rest_bound = (shift, v, np.concatenate([self.det_margin, shift, v]))
        return rb

    def decide(self, c, cand, d_fb, budget, keep_budget, keep: bool, weights, eps_scale: float, match_tol: float):
        """(code, d, R, intervened, u_t) of the rest of a step-path decision after
        :meth:`accept`'s code 2 (``cand``: its output) in one compiled call
        (:func:`safety_filters.shields.exact.decide`: with ``keep`` :meth:`least_risk_bound`
        and, where it proves the override, :meth:`step` with the budget ``keep_budget``; else
        :meth:`step` within ``budget``, then the keep-slack solve and choice — the same numbers
        as those calls), for rows whose window is the whole free part; u_t the executed input
        (a new array)."""
        if self.window != self.n_d:
            raise ValueError("decide: the rows' window must be their whole free part")
        P, D = self._packed or self.packed()
        ex = np.empty(self.m)
        code, d, R, intervened = kernels().decide(
            P, D, self._rest()[2], c, cand, d_fb, budget, keep_budget, keep, weights, RISK_TIE_BREAK * eps_scale,
            1e-8 * eps_scale, SOLVER_ITERATIONS, match_tol, ex)
        return code, d, R, intervened, ex

    def risk(self, c, d) -> float:
        """The exact Boole risk of the plan with free part d (module docstring)."""
        return kernels().risk(self.A, c, self.sigma, self.tol, self.lo, self.hi, INPUT_TOL, d, self.model)

    def margins(self, c, d) -> np.ndarray:
        """Per-row margins c − A d."""
        return c - self.A @ d

    def _window(self, c, d):
        """(c for the window's rows, with the kept entries of d moved to the right-hand side)."""
        if self.window == self.n_d:
            return c
        return c - self.A_rest @ d[self.window:]

    def project(self, c, r, budget, d_start, weights, eps_scale: float = 1.0):
        """(status, d): the closest first input to r among plans with exact risk ≤ budget (the
        interior-point projection of :func:`~safety_filters.shields.exact.project` on the
        window, from d_start; the entries beyond the window kept). ``eps_scale``: the squared
        weighted size of the input box (the tie-break ε and the remainder's proximal weight
        ρ are relative to it). A candidate: verify it."""
        cw = self._window(c, d_start)
        # screening (in the kernel): deterministic rows that hold over the whole box with their
        # margin dm, random rows whose margin stays above SCREEN_SIGMAS standard deviations there
        # (tail < 1e-23) — the window's problem without them is the same to within that (its
        # candidate is verified on all rows)
        status, d, _, _ = kernels().project_window(
            self.A_w, cw, self.sigma, self.tol, self.lo_w, self.hi_w, self.m, weights, r, budget,
            np.array(d_start, dtype=float), RISK_TIE_BREAK * eps_scale, 1e-8 * eps_scale,
            SOLVER_ITERATIONS, self.model, self.det_margin, self._gain, self._pos, SCREEN_SIGMAS)
        return status, d

    def step(self, c, u, d_fb, budget, weights, eps_scale: float, solve: bool, direct=None):
        """(code, d, R(d)) of :func:`safety_filters.shields.exact.step` (the direct candidate, then
        the projection), R always the exact risk of the full free part d (window included).
        ``direct``: the direct candidate's (d, R) when the caller has it and R > budget
        (:meth:`accept`'s code 2) — not evaluated again (on Dubins N = 50 one evaluation is
        ~5000 rows)."""
        k = self.window
        solve = solve and budget > MIN_BUDGET
        if k == self.n_d:
            code, d, R, _ = kernels().step(self.A, c, self.sigma, self.tol, self.lo, self.hi, INPUT_TOL, self.m, weights,
                                       u, d_fb, budget, RISK_TIE_BREAK * eps_scale, 1e-8 * eps_scale,
                                       SOLVER_ITERATIONS, solve, self.model, self.det_margin,
                                       -1.0 if direct is None else float(direct[1]))
            return code, d, R
        if direct is None:
            d = d_fb.copy()
            d[: self.m] = u
            R = self.risk(c, d)
        else:
            d, R = direct
        if R <= budget:
            return 1, d, R
        if not solve:
            return 0, d, R
        # the window's offset c − A_rest d_rest carries its own round-off (~1e-9 of the risk on
        # Dubins N = 50): the window is solved for a budget that much smaller
        _, d2 = self.project(c, u, budget * (1.0 - WINDOW_MARGIN), d_fb, weights, eps_scale)
        R2 = self.risk(c, d2)
        return (2 if R2 <= budget else 3), d2, R2

    def min_risk(self, c, d_start, n_fixed: int = 0, maxit: int = 60):
        """(d, its risk): the least exact risk over the box from d_start, the first ``n_fixed``
        entries kept (the window's entries optimised; projected Newton)."""
        k = self.window
        cw = self._window(c, d_start)
        dw, _, _ = kernels().min_risk(self.A_w, cw, self.sigma, self.tol, self.lo_w, self.hi_w,
                                      np.array(d_start[:k], dtype=float), int(n_fixed), 0.0, int(maxit), self.model,
                                      self.det_margin)
        d = dw if k == self.n_d else np.concatenate([dw, d_start[k:]])
        return d, self.risk(c, d)
