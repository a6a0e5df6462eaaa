r"""The per-step LPs of the shields, built on the one chance LP family
(:class:`~safety_filters.reach.chance.ChanceLP`).

At step t a shield looks for a plan π from x_t whose conservative risk fits a budget. The
chance rows of π's free part d (open-loop inputs, the bias of a fixed-gain affine plan, …)
are a :class:`~safety_filters.reach.chance.ChanceRows` block whose right-hand sides depend on
x_t through an ``offset``; :class:`StepLP` holds one HiGHS model of the LP and solves it in
two modes:

1. *admissibility* (:meth:`StepLP.fixed_first`): the first input fixed to the proposal
   (column bounds), minimise Σδ — the least-risk plan that starts with the proposal;
   :meth:`StepLP.min_risk` is the same with u_t free;
2. *projection* (:meth:`StepLP.project`): minimise ‖u_t − u_rl‖ + ε·s_U·Σδ subject to
   Σδ ≤ b — one solve: distance first, then the least risk among the closest plans, with
   ε = :data:`RISK_TIE_BREAK` and s_U the norm of the input box's half-width (so the tie-break
   trades at most a fraction ε of the box's scale of distance for a unit of risk). The
   shields pass the budget in the LP's conservative units (:meth:`StepLP.relaxed_budget`: b
   plus the fallback's PWA−exact gap), so the fallback itself is feasible; a proposal the LP
   keeps at distance 0 is accepted unchanged. (A lexicographic second solve — least Σδ with
   the distance capped at its optimum — cost 25–40 % of a shield step and changed no
   measured authority number, so it was dropped.)

The distance is polyhedral (:func:`norm_rows`): L1, L∞, and for m ≥ 2 the weighted L2 norm
as max_k d_kᵀW^{1/2}(u − r) over 32 unit directions (within cos(π/32), 0.5 %, of L2; for
m = 1 every weighted norm has the same minimiser, so L2 is exact). Measured alternatives on
CWH (m = 2): HiGHS' QP solver with a 2×2 Hessian on u_t did not return within 60 s; OSQP
(set up once, warm-started) took 476 ms median and failed to reach "solved" on 193 of 250
steps (the PWA epigraph rows are badly scaled for ADMM).

The LP is :class:`~safety_filters.reach.chance.ChanceLP`'s ``form="incremental"`` (the PWA
epigraph by boxed increments, no convexity rows): half the rows of the λ form, half the dual
simplex iterations on Dubins N = 50 (measured there: 3.3–4.2 ms per projection instead of
6.4–9.8 ms), the same feasible set in (d, δ).

Every solve starts from a *reference basis* — the optimum at a reference state (the
Chebyshev centre of T_t, the input box's centre as proposal, no budget), or a cold start
when that reference LP has no optimum — never from the previous solve: a shield's choices
then do not depend on what it solved before (same seed and proposals → same actions,
whatever ran earlier, and a pickled copy continues identically).
"""

from __future__ import annotations

import itertools
from typing import Optional, Tuple

import numpy as np

from sreach_gym.models.highs import SolveStatus
from safety_filters.reach.chance import ChanceLP, ChanceRows, LinearRows, PWAQuantile, pwa_risk, tail_risk

__all__ = ["StepLP", "norm_rows", "L2_DIRECTIONS", "RISK_TIE_BREAK"]

#: Directions of the polyhedral L2 norm for m = 2 (distance within cos(π/32) ≈ 0.5 % of L2).
L2_DIRECTIONS = 32

#: Weight ε of Σδ in the projection objective, relative to the input box's scale (docstring).
RISK_TIE_BREAK = 1e-6


def _directions(m: int) -> np.ndarray:
    """Unit directions whose polar polytope approximates the L2 ball in R^m."""
    if m == 2:
        a = 2 * np.pi * np.arange(L2_DIRECTIONS) / L2_DIRECTIONS
        return np.column_stack([np.cos(a), np.sin(a)])
    dirs = [np.eye(m), -np.eye(m)]
    if m <= 4:
        signs = np.array(list(itertools.product([-1.0, 1.0], repeat=m)))
        dirs.append(signs / np.sqrt(m))
    return np.vstack(dirs)


def norm_rows(m: int, norm: str, w):
    """(D, s_of_row, n_s): the distance ‖u − r‖ as min Σ s subject to s_{k} ≥ D_k (u − r).

    L1 (and every weighted norm when m = 1, where they share the minimiser): s_j ≥ ±w_j (u_j −
    r_j), n_s = m. L∞: one s ≥ ±w_j (u_j − r_j). L2 (m ≥ 2): one s ≥ d_kᵀ W^{1/2}(u − r) over
    unit directions d_k — a polyhedral norm within a factor cos(π/32) (0.5 %) of the weighted
    L2 norm for m = 2.
    """
    w = np.asarray(w, dtype=float)
    if norm == "l1" or m == 1:
        D = np.repeat(np.diag(w), 2, axis=0) * np.tile([-1.0, 1.0], m)[:, None]
        return D, np.repeat(np.arange(m), 2), m
    dirs = _directions(m) if norm == "l2" else np.vstack([np.eye(m), -np.eye(m)])
    scale = np.sqrt(w) if norm == "l2" else w
    return dirs * scale[None, :], np.zeros(dirs.shape[0], dtype=int), 1




class StepLP:
    """The admissibility and projection LPs of one step (module docstring), as one HiGHS model
    whose costs and bounds are set per call (one model to build per step, not two).

    Parameters
    ----------
    rows : ChanceRows
        Chance rows of the plan's free part d (first m entries of d are u_t).
    pwa : PWAQuantile
    d_lower, d_upper : column bounds of d (u_t's are the input box)
    norm, weights : the distance of the projection
    form : ChanceLP form (default ``"incremental"``, module docstring)
    reference_offset : (k,) array, optional
        The chance rows' offset at the reference state; without it every solve is cold.
    references : sequence of (offset, u_t) pairs, optional
        Reference candidates tried in order (the first with an optimum gives the reference
        basis); ``reference_offset`` alone is the pair (offset, the input box's centre).
    """

    def __init__(self, rows: ChanceRows, pwa: PWAQuantile, d_lower, d_upper, m: int, norm: str, weights,
                 form: str = "incremental", reference_offset=None, references=()):
        D, s_of_row, n_s = norm_rows(m, norm, weights)
        nr = D.shape[0]
        Dm = np.zeros((nr, rows.n_d))
        Dm[:, :m] = -D
        S = np.zeros((nr, n_s))
        S[np.arange(nr), s_of_row] = 1.0
        # s_k − D_k u_t ≥ −D_k r (lower bounds set per call)
        dist = LinearRows.make(np.full(nr, -np.inf), np.full(nr, np.inf), d=Dm, extra=S)
        self.lp = lp = ChanceLP(rows, pwa, d_lower, d_upper, form=form, budget_row=True, extra_cols=n_s,
                                extra_rows=[dist])
        lp.col_lower[lp.cols_extra] = 0.0
        lp.row_upper[lp.row_budget] = np.inf
        self.m, self.D = m, D
        self.rows_chance = np.arange(lp.rows_chance.start, lp.rows_chance.stop)
        self.rows_dist = np.arange(lp.rows_extra[0].start, lp.rows_extra[0].stop)
        # the rows whose bounds change per solve, set in one call: chance rows, budget, distance
        self._rows_data = np.concatenate([self.rows_chance, [lp.row_budget], self.rows_dist]).astype(np.int32)
        self._lower_free = np.full(self._rows_data.size, -np.inf)
        self._upper_free = np.full(self._rows_data.size, np.inf)
        self.cols_u = np.arange(lp.cols_d.start, lp.cols_d.start + m, dtype=np.int32)
        self.all_cols = np.arange(lp.n_cols, dtype=np.int32)
        self.d_lower, self.d_upper = np.asarray(d_lower, float), np.asarray(d_upper, float)
        # s_U: the weighted norm of the input box's half-width (the scale of the distance)
        half = 0.5 * (self.d_upper[:m] - self.d_lower[:m])
        half = np.where(np.isfinite(half) & (half > 0), half, 1.0)
        w = np.asarray(weights, float)
        scale = {"l1": np.sum(w * half), "linf": np.max(w * half)}.get(norm, np.sqrt(np.sum(w * half ** 2)))
        proj_cost = RISK_TIE_BREAK * float(scale) * lp.risk_cost
        proj_cost[lp.cols_extra] = 1.0
        self.proj_cost = proj_cost
        self._costs = None  # which cost vector the model holds ("risk" / "projection")
        centre = 0.5 * (self.d_lower[:m] + self.d_upper[:m])
        centre = np.where(np.isfinite(centre), centre, 0.0)
        refs = [(np.asarray(o, float), np.asarray(u, float)) for o, u in references]
        if reference_offset is not None:
            refs.append((np.asarray(reference_offset, float), centre))
        self.references = refs
        self._model = None  # the HiGHS model, built on first use

    @property
    def model(self):
        """The HiGHS model (built on first use; every solve starts from its reference basis:
        the least-risk optimum at the first reference (offset, u_t) that has one, or cold when
        none has)."""
        if self._model is None:
            model = self.lp.model()
            model.cold_starts()
            for offset, u in self.references:
                model.set_row_bounds(self.rows_chance, -np.inf, self.lp.chance_upper(offset))
                model.set_col_bounds(self.cols_u, u, u)
                if model.set_reference():
                    break
            self._model = model
            self._costs = "risk"
        return self._model

    def _mode(self, model, offset, *, u_lower, u_upper, budget=np.inf, r=None, cost="risk"):
        """Set the data of one solve: tube offset, u_t's bounds, budget, proposal, costs."""
        lp, k = self.lp, self.rows_chance.size
        lower, upper = self._lower_free.copy(), self._upper_free.copy()
        upper[:k] = lp.chance_upper(offset)
        upper[k] = float(budget) - lp.risk_offset  # Σδ ≤ b (the incremental form's constant Σ z_0 aside)
        if r is not None:
            lower[k + 1:] = -(self.D @ r)
        model.set_row_bounds(self._rows_data, lower, upper)
        model.set_col_bounds(self.cols_u, u_lower, u_upper)
        if cost != self._costs:
            model.set_costs(self.all_cols, lp.risk_cost if cost == "risk" else self.proj_cost)
            self._costs = cost

    def _d(self, sol) -> np.ndarray:
        return np.array(sol.x[self.lp.cols_d])

    def fixed_first(self, offset, u) -> Tuple[SolveStatus, Optional[np.ndarray]]:
        """min Σδ with u_t = u (no budget); (status, d or None)."""
        model = self.model
        with model.lock:
            self._mode(model, offset, u_lower=u, u_upper=u)
            sol = model.solve()
        if not sol.ok:
            return sol.status, None
        d = self._d(sol)
        d[: self.m] = u
        return sol.status, d

    def risks(self, offset, d):
        """(conservative, exact) risk of the LP's rows for the vector d: Σ of the smallest
        PWA-consistent allocations (what the LP's Σδ is at least for d) and Σ of the exact tails."""
        rows = self.lp.rows
        margin = rows.rhs - (0.0 if offset is None else np.asarray(offset, float)) - rows.coeffs @ np.asarray(d, float)
        return (float(np.sum(pwa_risk(margin, rows.sigma, self.lp.pwa))),
                float(np.sum(tail_risk(margin, rows.sigma, risk_model=self.lp.pwa.model))))

    def relaxed_budget(self, offset, budget, fallback_d) -> float:
        """b + (conservative − exact risk of the fallback on these rows): the budget in the LP's
        own (conservative) units, so the fallback is LP-feasible and the projection always has
        a candidate; every candidate is still verified against b by its exact risk."""
        cons, exact = self.risks(offset, fallback_d)
        return float(budget) + max(0.0, cons - exact)

    def project(self, offset, r, budget) -> Tuple[SolveStatus, Optional[np.ndarray]]:
        """argmin ‖u_t − r‖ + ε·s_U·Σδ s.t. Σδ ≤ budget (module docstring); (status, d or None)."""
        model = self.model
        with model.lock:
            self._mode(model, offset, u_lower=self.d_lower[: self.m], u_upper=self.d_upper[: self.m],
                       budget=budget, r=r, cost="projection")
            sol = model.solve()
        return sol.status, (self._d(sol) if sol.ok else None)

    def min_risk(self, offset) -> Tuple[SolveStatus, Optional[np.ndarray]]:
        """min Σδ over every plan (no budget, u_t free); (status, d or None)."""
        model = self.model
        with model.lock:
            self._mode(model, offset, u_lower=self.d_lower[: self.m], u_upper=self.d_upper[: self.m])
            sol = model.solve()
        return sol.status, (self._d(sol) if sol.ok else None)
