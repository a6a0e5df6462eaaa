r"""The per-step LPs of the shields, built on the one chance LP family
(:class:`~safety_filters.reach.chance.ChanceLP`).

At step t a shield looks for a plan π from x_t whose conservative risk fits a budget. The
chance rows of π's free part d (open-loop inputs, the bias of a fixed-gain affine plan, …)
are a :class:`~safety_filters.reach.chance.ChanceRows` block whose right-hand sides depend on
x_t through an ``offset``; :class:`StepLP` holds two HiGHS models of the same LP:

1. *admissibility* (:meth:`StepLP.fixed_first`): the first input fixed to the proposal
   (column bounds), minimise Σδ — the least-risk plan that starts with the proposal;
2. *projection* (:meth:`StepLP.project`): minimise ‖u_t − u_rl‖ subject to Σδ ≤ b, then
   (lexicographically) the least risk among the closest plans: a second solve with the
   distance capped at its optimum (+1e-9 relative) and cost Σδ.

The distance is polyhedral (:func:`norm_rows`): L1, L∞, and for m ≥ 2 the weighted L2 norm
as max_k d_kᵀW^{1/2}(u − r) over 32 unit directions (within cos(π/32), 0.5 %, of L2; for
m = 1 every weighted norm has the same minimiser, so L2 is exact). Measured alternatives on
CWH (m = 2): HiGHS' QP solver with a 2×2 Hessian on u_t did not return within 60 s; OSQP
(set up once, warm-started) took 476 ms median and failed to reach "solved" on 193 of 250
steps (the PWA epigraph rows are badly scaled for ADMM).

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
from safety_filters.reach.chance import ChanceLP, ChanceRows, LinearRows, PWAQuantile

__all__ = ["StepLP", "norm_rows", "L2_DIRECTIONS", "RISK_TIE_BREAK"]

#: Directions of the polyhedral L2 norm for m = 2 (distance within cos(π/32) ≈ 0.5 % of L2).
L2_DIRECTIONS = 32

#: Weight of Σδ in the first projection objective (the second solve is lexicographic).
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
    """The admissibility and projection LPs of one step (module docstring).

    Parameters
    ----------
    rows : ChanceRows
        Chance rows of the plan's free part d (first m entries of d are u_t).
    pwa : PWAQuantile
    d_lower, d_upper : column bounds of d (u_t's are the input box)
    norm, weights : the distance of the projection
    form : ChanceLP form ("lambda" for models kept across steps, "epigraph" for one-shot)
    reference_offset : (k,) array, optional
        The chance rows' offset at the reference state; without it every solve is cold.
    """

    def __init__(self, rows: ChanceRows, pwa: PWAQuantile, d_lower, d_upper, m: int, norm: str, weights,
                 form: str = "lambda", reference_offset=None):
        D, s_of_row, n_s = norm_rows(m, norm, weights)
        nr = D.shape[0]
        Dm = np.zeros((nr, rows.n_d))
        Dm[:, :m] = -D
        S = np.zeros((nr, n_s))
        S[np.arange(nr), s_of_row] = 1.0
        # s_k − D_k u_t ≥ −D_k r (lower bounds set per call) and the distance cap Σ s ≤ cap
        dist = LinearRows.make(np.full(nr, -np.inf), np.full(nr, np.inf), d=Dm, extra=S)
        cap = LinearRows.make([-np.inf], [np.inf], extra=np.ones((1, n_s)))
        self.lp = lp = ChanceLP(rows, pwa, d_lower, d_upper, form=form, budget_row=True, extra_cols=n_s,
                                extra_rows=[dist, cap])
        lp.col_lower[lp.cols_extra] = 0.0
        lp.row_upper[lp.row_budget] = np.inf
        self.m, self.D = m, D
        self.rows_chance = np.arange(lp.rows_chance.start, lp.rows_chance.stop)
        self.rows_dist = np.arange(lp.rows_extra[0].start, lp.rows_extra[0].stop)
        self.row_cap = lp.rows_extra[1].start
        self.cols_u = np.arange(lp.cols_d.start, lp.cols_d.start + m)
        self.d_lower, self.d_upper = np.asarray(d_lower, float), np.asarray(d_upper, float)
        proj_cost = RISK_TIE_BREAK * lp.risk_cost
        proj_cost[lp.cols_extra] = 1.0
        self.proj_cost = proj_cost
        self.reference_offset = None if reference_offset is None else np.asarray(reference_offset, float)
        self._fix = self._proj = None  # HiGHS models, built on first use

    @property
    def fix(self):
        """The admissibility model (built on first use, with its reference basis)."""
        if self._fix is None:
            self._fix = self._new_model(self.lp.risk_cost, fixed=True)
        return self._fix

    @property
    def proj(self):
        """The projection model (built on first use, with its reference basis)."""
        if self._proj is None:
            self._proj = self._new_model(self.proj_cost, fixed=False)
        return self._proj

    def _new_model(self, cost, fixed: bool):
        """A model of the LP whose every solve starts from its reference basis: the optimum at
        the reference offset with the input box's centre as u_t / proposal (module docstring),
        or cold when there is no reference offset."""
        model = self.lp.model(cost=cost)
        if self.reference_offset is None:
            model.cold_starts()
            return model
        u = 0.5 * (self.d_lower[: self.m] + self.d_upper[: self.m])
        u = np.where(np.isfinite(u), u, 0.0)
        model.set_row_bounds(self.rows_chance, -np.inf, self.lp.chance_upper(self.reference_offset))
        if fixed:
            model.set_col_bounds(self.cols_u, u, u)
        else:
            model.set_row_bounds(self.rows_dist, -(self.D @ u), np.inf)
        model.set_reference()
        return model

    def _d(self, sol) -> np.ndarray:
        return np.array(sol.x[self.lp.cols_d])

    def fixed_first(self, offset, u) -> Tuple[SolveStatus, Optional[np.ndarray]]:
        """min Σδ with u_t = u (no budget); (status, d or None)."""
        lpm = self.fix
        with lpm.lock:
            lpm.set_row_bounds(self.rows_chance, -np.inf, self.lp.chance_upper(offset))
            lpm.set_col_bounds(self.cols_u, u, u)
            sol = lpm.solve()
        if not sol.ok:
            return sol.status, None
        d = self._d(sol)
        d[: self.m] = u
        return sol.status, d

    def project(self, offset, r, budget) -> Tuple[SolveStatus, Optional[np.ndarray]]:
        """argmin ‖u_t − r‖ s.t. Σδ ≤ budget, then the least Σδ among the closest; (status, d)."""
        lpm, lp = self.proj, self.lp
        with lpm.lock:
            lpm.set_row_bounds(self.rows_chance, -np.inf, lp.chance_upper(offset))
            lpm.set_row_bounds([lp.row_budget], -np.inf, float(budget))
            lpm.set_row_bounds(self.rows_dist, -(self.D @ r), np.inf)
            lpm.set_row_bounds([self.row_cap], -np.inf, np.inf)
            lpm.set_costs(np.arange(lp.n_cols), self.proj_cost)
            sol = lpm.solve()
            if not sol.ok:
                return sol.status, None
            d = self._d(sol)
            dist = float(np.sum(sol.x[lp.cols_extra]))
            # lexicographic second stage: least risk among the (numerically) closest plans
            lpm.set_row_bounds([self.row_cap], -np.inf, dist * (1 + 1e-9) + 1e-12)
            lpm.set_costs(np.arange(lp.n_cols), lp.risk_cost)
            sol2 = lpm.solve(warm=True)  # continues from the (deterministic) first stage
            lpm.set_row_bounds([self.row_cap], -np.inf, np.inf)
            lpm.set_costs(np.arange(lp.n_cols), self.proj_cost)
        return SolveStatus.OPTIMAL, (self._d(sol2) if sol2.ok else d)

    def min_risk(self, offset) -> Tuple[SolveStatus, Optional[np.ndarray]]:
        """min Σδ over every plan (no budget, u_t free); (status, d or None)."""
        lpm = self.fix
        with lpm.lock:
            lpm.set_row_bounds(self.rows_chance, -np.inf, self.lp.chance_upper(offset))
            lpm.set_col_bounds(self.cols_u, self.d_lower[: self.m], self.d_upper[: self.m])
            sol = lpm.solve()
        return sol.status, (self._d(sol) if sol.ok else None)
