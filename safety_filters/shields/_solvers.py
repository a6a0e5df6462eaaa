"""Solver helpers shared by the shields: HiGHS runs with status mapping, and :class:`RiskLP`."""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

from sreach_gym.models.highs import highs_model

__all__ = ["run_highs", "RiskLP", "highs_lp", "INF"]

INF = np.inf


def run_highs(h):
    """Run a HiGHS model; return ("optimal", x) | ("infeasible", None) | ("failed", None).

    On an unexpected status the solve is retried once from scratch; an infeasible or failed
    model is cleared so that the next (warm-started) call does not start from a bad basis.
    """
    import highspy

    S = highspy.HighsModelStatus
    h.run()
    st = h.getModelStatus()
    if st not in (S.kOptimal, S.kInfeasible):
        h.clearSolver()
        h.run()
        st = h.getModelStatus()
    if st == S.kOptimal:
        return "optimal", np.array(h.getSolution().col_value, dtype=float)
    h.clearSolver()
    if st in (S.kInfeasible, S.kUnboundedOrInfeasible):
        return "infeasible", None
    return f"failed: {h.modelStatusToString(st)}", None


# ============================================================================================
# a risk-allocation LP with given σ's (the epigraph form of (5.15), built from chance.py's
# pieces: the same ℓ⁺ chords, the same deterministic-row margin)
# ============================================================================================
class RiskLP:
    r"""min over (d, δ, z):  rows  G_i d + σ_i z_i ≤ rhs_i (σ_i > 0),  G_i d ≤ rhs_i − margin (σ_i = 0),
    z_i ≥ m_k δ_i + c_k (ℓ⁺ chords), δ_lb ≤ δ_i ≤ max_delta, Σδ ≤ budget, d in column bounds.

    This is exactly the chance-open LP (5.15) in its printed (epigraph) form — what
    :class:`~safety_filters.reach.chance.ChanceOpenLP` assembles with the open-loop σ's —
    for rows whose σ and right-hand sides the caller computes (fixed-gain affine plans,
    linearised obstacle rows). Risk of a row: P{G_i d + σ_i ξ > rhs_i}, ξ ~ N(0, 1).
    """

    def __init__(self, G, rhs, sig, pwa, col_lower, col_upper):
        from safety_filters.reach.chance import DETERMINISTIC_MARGIN

        G = sp.csr_matrix(G)
        rhs = np.array(rhs, dtype=float)
        sig = np.asarray(sig, dtype=float)
        nd = G.shape[1]
        rand = np.flatnonzero(sig > 0)
        det = np.flatnonzero(~(sig > 0))
        R = rand.size
        self.nd, self.R = nd, R
        self.cols_d = slice(0, nd)
        self.cols_delta = slice(nd, nd + R)
        self.cols_z = slice(nd + R, nd + 2 * R)
        ncol = nd + 2 * R
        rhs[det] -= DETERMINISTIC_MARGIN * (1.0 + np.abs(rhs[det]))
        top = sp.hstack([G[rand], sp.csr_matrix((R, R)),
                         sp.csr_matrix((sig[rand], (np.arange(R), np.arange(R))), shape=(R, R))], format="csr")
        hard = sp.hstack([G[det], sp.csr_matrix((det.size, 2 * R))], format="csr")
        K = pwa.n_pieces
        rr = np.arange(K * R)
        kk = np.tile(np.arange(R), K)
        jj = np.repeat(np.arange(K), R)
        pw = sp.csr_matrix((np.concatenate([pwa.slopes[jj], -np.ones(K * R)]),
                            (np.concatenate([rr, rr]), np.concatenate([nd + kk, nd + R + kk]))),
                           shape=(K * R, ncol))
        budget = sp.csr_matrix((np.ones(R), (np.zeros(R, int), nd + np.arange(R))), shape=(1, ncol))
        self.A = sp.vstack([top, hard, pw, budget], format="csr")
        self.row_upper = np.concatenate([rhs[rand], rhs[det], -pwa.intercepts[jj], [1.0]])
        self.row_lower = np.full(self.row_upper.size, -np.inf)
        self.row_budget = self.row_upper.size - 1
        self.col_lower = np.concatenate([np.asarray(col_lower, float), np.full(R, pwa.delta_lb), np.full(R, -np.inf)])
        self.col_upper = np.concatenate([np.asarray(col_upper, float), np.full(R, pwa.max_delta), np.full(R, np.inf)])
        self.cost = np.zeros(ncol)
        self.cost[self.cols_delta] = 1.0

    def solve_fixed(self, m, u):
        """min Σδ with d[:m] = u, no budget row; returns (code, d)."""
        cl, cu = self.col_lower.copy(), self.col_upper.copy()
        cl[:m] = cu[:m] = u
        ru = self.row_upper.copy()
        ru[self.row_budget] = np.inf
        code, sol = run_highs(highs_lp(self.A, self.row_lower, ru, cl, cu, self.cost))
        if sol is None:
            return code, None
        d = np.array(sol[self.cols_d])
        d[:m] = u
        return code, d

    def solve_project(self, m, r, budget, D, s_of_row, n_s, tie_break=1e-6):
        """min Σ s + tie_break Σδ, s ≥ D (d[:m] − r), Σδ ≤ budget; returns (code, d)."""
        n0 = self.A.shape[1]
        nr = D.shape[0]
        S = sp.csr_matrix((np.ones(nr), (np.arange(nr), s_of_row)), shape=(nr, n_s))
        Dm = sp.hstack([sp.csr_matrix(-D), sp.csr_matrix((nr, n0 - m)), S], format="csr")
        A = sp.vstack([sp.hstack([self.A, sp.csr_matrix((self.A.shape[0], n_s))]), Dm], format="csr")
        ru = self.row_upper.copy()
        ru[self.row_budget] = float(budget)
        rl = np.concatenate([self.row_lower, -(D @ r)])
        ru = np.concatenate([ru, np.full(nr, np.inf)])
        cl = np.concatenate([self.col_lower, np.zeros(n_s)])
        cu = np.concatenate([self.col_upper, np.full(n_s, np.inf)])
        cost = np.concatenate([tie_break * self.cost, np.ones(n_s)])
        code, sol = run_highs(highs_lp(A, rl, ru, cl, cu, cost))
        if sol is None:
            return code, None
        return code, np.array(sol[self.cols_d])

    def solve_min_risk(self):
        """min Σδ (no budget row); returns (code, d)."""
        ru = self.row_upper.copy()
        ru[self.row_budget] = np.inf
        code, sol = run_highs(highs_lp(self.A, self.row_lower, ru, self.col_lower, self.col_upper, self.cost))
        return code, (None if sol is None else np.array(sol[self.cols_d]))


def highs_lp(A, row_lower, row_upper, col_lower, col_upper, cost):
    """A HiGHS model of min costᵀx s.t. row_lower ≤ A x ≤ row_upper, col bounds (dual simplex)."""
    try:
        return highs_model(A, cost, col_lower, col_upper, row_lower, row_upper, options={
            "presolve": "off", "solver": "simplex", "simplex_strategy": 1,
            "primal_feasibility_tolerance": 1e-9, "dual_feasibility_tolerance": 1e-9})
    except RuntimeError as exc:
        raise RuntimeError("HiGHS rejected the shield's risk LP") from exc
