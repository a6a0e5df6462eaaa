r"""``chance-affine`` shield: affine disturbance-feedback plans, risk-budget tracking.

Plans are U = M W + d over the remaining horizon (causal M, (2.23)); the semantics and the
soundness argument are those of :mod:`.base`, with the plan's *input rows* p_jᵀu ≤ q_j at
future times counted in the same Boole budget as the tube rows (a saturated input can
only occur on an event already counted, so clipping never breaks the bound; this is the
saturated-closed-loop bound of :mod:`safety_filters.reach.chance_affine`'s docstring).

Reset: :func:`safety_filters.reach.chance_affine.solve` (the penalty CCP on (5.8)/(5.11))
from x_0 with ``max_input_viol_prob`` Δ_U; b_0 = its exact Boole risk, states + inputs
(:func:`~safety_filters.reach.chance.boole_risk` ``.total``).

Per-step re-solve (the cheap variant). Re-running the CCP every step costs ~100 ms on CWH.
Instead the feedback gain of the current plan is kept — shifted, M_t = M[m t:, p t:] — and
only the bias d is re-optimised. With M fixed every standard deviation is a constant,

.. math::

    \sigma_i = \lVert S_W^\top (H_t M_t + E_t)^\top g_i \rVert,\qquad
    \sigma^u_j = \lVert S_W^\top M_t^\top p_j \rVert,

so the chance constraints (5.6f)–(5.6g) with the PWA quantile ℓ⁺ (5.2) become *linear* in
(d, δ, z) — the epigraph form of (5.15) with these σ's:

.. math::

    g_i^\top\big(\bar A_t x_t + H_t d + (H_t M_t + E_t)\mu_W\big) + \sigma_i z_i \le h_i,\quad
    p_j^\top (d + M_t\mu_W) + \sigma^u_j z^u_j \le q_j,\quad
    z \ge m_k\delta + c_k,\quad \textstyle\sum\delta \le b_t,

with u_t = d_0 ∈ 𝒰 a hard constraint (it is deterministic). This is built from
:mod:`safety_filters.reach.chance`'s pieces (the same :func:`pwa_quantile` chords, the same
deterministic-row margin, the same exact tails for the verification), as a variant of
:class:`~safety_filters.reach.chance.ChanceOpenLP` (which fixes σ to the open-loop values):
the only change is the σ column and the added input rows. The fallback (the previous
plan's remainder) is a point of this LP family, so re-optimising d can only keep or lower
the risk of the feedback part; the gains themselves are those of the reset CCP.

w_t is recovered from the observed state, w_t = F_t⁺ (x_{t+1} − A_t x_t − B_t u_t), exact
when F_t has full column rank (checked at construction: a clear error otherwise), and folded
into the remainder's bias (:meth:`AffineController.shifted`).

Solves: one HiGHS LP per step (rebuilt per step: σ depends on the episode's M; the LP has
O(L + L_u) rows × pieces and takes a few ms), in two modes like the chance-open shield
(admissibility with u_t fixed, then the projection).
"""

from __future__ import annotations

import numpy as np

from sreach_gym.models import AffineController
from safety_filters.reach import chance_affine as _ca
from safety_filters.reach.chance import boole_risk, chance_data, pwa_quantile

from ._solvers import RiskLP
from .base import Shield, sub_problem
from .chance_open import norm_rows

__all__ = ["ChanceAffineShield"]


class ChanceAffineShield(Shield):
    """Risk-budget shield with affine disturbance-feedback plans (module docstring).

    Parameters
    ----------
    problem : ReachProblem
        F_t must have full column rank (w_t is recovered from the observed states).
    alpha : float
    max_input_viol_prob : float
        Δ_U of the reset synthesis (default 0.05).
    ccp_options : dict, optional
        Extra keyword arguments of :func:`safety_filters.reach.chance_affine.solve`.
    norm, weights, pwa_accuracy, step_pwa_accuracy, match_tol, reset_budget
        See :class:`~safety_filters.shields.base.Shield`.
    """

    method = "chance-affine"

    def __init__(self, problem, alpha: float = 0.8, *, max_input_viol_prob: float = 0.05,
                 ccp_options=None, **kwargs):
        super().__init__(problem, alpha, **kwargs)
        dui = float(max_input_viol_prob)
        if not 0 < dui < 1:
            raise ValueError(f"max_input_viol_prob: expected a value in (0, 1), got {max_input_viol_prob!r}")
        self.max_input_viol_prob = dui
        self.ccp_options = dict(ccp_options or {})
        sys_ = problem.system
        self.p = problem.disturbance_dim
        self._Fpinv = []
        for t in range(self.N):
            F = sys_.disturbance_matrix(t)
            if np.linalg.matrix_rank(F) < F.shape[1]:
                raise ValueError(
                    f"problem: F_{t} has rank {np.linalg.matrix_rank(F)} < {F.shape[1]} columns; the "
                    "chance-affine shield recovers w_t from x_(t+1) - A_t x_t - B_t u_t and needs F_t "
                    "of full column rank")
            self._Fpinv.append(np.linalg.pinv(F))
        self._cache_lp = None

    # -------------------------------------------------------------- plan type: (M_t, d_t)
    def _synthesise(self, x0):
        res = _ca.solve(self.problem, x0, max_input_viol_prob=self.max_input_viol_prob,
                        pwa_accuracy=self.pwa_accuracy, **self.ccp_options)
        if not res.success:
            return None, f"chance-affine: {res.status}: {res.message}"
        c = res.controller
        return (np.array(c.M, float), np.array(c.d, float)), f"chance-affine bound {res.probability:.6g}"

    def _trivial_plan(self, t, x):
        k = self.N - t
        return (np.zeros((self.m * k, self.p * k)), np.tile(0.5 * (self.u_lo + self.u_hi), k))

    def _controller(self, plan):
        M, d = plan
        return AffineController(M, d, self.m, self.p)

    def _exact_risk(self, t, x, plan):
        return boole_risk(sub_problem(self.problem, t), x, self._controller(plan)).total

    def _first_input(self, plan):
        return plan[1][: self.m]

    def _clip_plan(self, plan):
        M, d = plan
        d = np.array(d)
        d[: self.m] = np.minimum(np.maximum(d[: self.m], self.u_lo), self.u_hi)
        return (M, d)

    def _shift(self, t, plan, x, u, x_next):
        sys_ = self.problem.system
        w = self._Fpinv[t] @ (np.asarray(x_next) - sys_.state_matrix(t) @ x - sys_.input_matrix(t) @ u)
        M, d = plan
        m, p = self.m, self.p
        return (np.array(M[m:, p:]), np.array(d[m:]) + M[m:, :p] @ w)

    # -------------------------------------------------------------- the fixed-gain LP
    def _lp(self, t, x, M) -> RiskLP:
        """The fixed-gain LP at time t for state x (module docstring), as a :class:`RiskLP`."""
        sub = sub_problem(self.problem, t)
        data = chance_data(sub)
        m, N = self.m, data.N
        pwa = pwa_quantile(self.step_pwa_accuracy, max(data.L, 1), 0.5)
        MS = M @ data.S_W
        sig_x = np.linalg.norm(data.G @ (data.H @ MS + data.XS), axis=1)
        u_rows = np.flatnonzero(data.input_time >= 1)  # time-0 inputs: box column bounds
        Pu = data.P[u_rows]
        sig_u = np.linalg.norm(Pu @ MS, axis=1)
        mean_W = data.mu_W
        rhs_x = data.h - data.GA @ x - data.G @ (data.H @ (M @ mean_W) + data.E @ mean_W)
        rhs_u = data.q[u_rows] - Pu @ (M @ mean_W)
        cl, cu = np.full(m * N, -np.inf), np.full(m * N, np.inf)
        cl[:m], cu[:m] = self.u_lo, self.u_hi
        return RiskLP(np.vstack([data.GH, Pu]), np.concatenate([rhs_x, rhs_u]),
                      np.concatenate([sig_x, sig_u]), pwa, cl, cu)

    def _fixed_first(self, t, x, u, plan):
        code, d = self._lp(t, x, plan[0]).solve_fixed(self.m, u)
        return code, (None if d is None else (plan[0], d))

    def _project(self, t, x, u, budget, plan):
        D, s_of_row, n_s = norm_rows(self.m, self.norm, self.weights)
        code, d = self._lp(t, x, plan[0]).solve_project(self.m, u, budget, D, s_of_row, n_s)
        return code, (None if d is None else (plan[0], d))
