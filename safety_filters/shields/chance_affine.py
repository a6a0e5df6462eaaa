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

with u_t = d_0 ∈ 𝒰 a hard constraint (it is deterministic). These rows are
:meth:`ChanceRows.fixed_gain <safety_filters.reach.chance.ChanceRows.fixed_gain>` — the one
chance LP family, the same ℓ⁺ chords, deterministic-row margin and exact tails — in the shared
:class:`~safety_filters.shields.step_lp.StepLP`. The fallback (the previous plan's remainder)
is a point of this LP family, so re-optimising d can only keep or lower the risk of the
feedback part; the gains themselves are those of the reset CCP.

w_t is recovered from the observed state, w_t = F_t⁺ (x_{t+1} − A_t x_t − B_t u_t), exact
when F_t has full column rank (checked at construction: a clear error otherwise), and folded
into the remainder's bias (:meth:`AffinePlan.shift <safety_filters.shields.plans.AffinePlan.shift>`).

Solves: the LP of step t depends on the episode's gain M_t only, so it is built once per
(t, gain) and re-solved with new right-hand sides, in two modes like the chance-open shield
(admissibility with u_t fixed, then the projection).
"""

from __future__ import annotations

import hashlib

import numpy as np

from safety_filters.reach import chance_affine as _ca
from safety_filters.reach.chance import ChanceRows, pwa_quantile

from .base import Shield
from .plans import AffinePlan
from .step_lp import StepLP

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
        try:
            dui = float(max_input_viol_prob)
        except (TypeError, ValueError) as exc:
            raise TypeError(f"max_input_viol_prob: expected a value in (0, 1), got {max_input_viol_prob!r}") from exc
        if not 0 < dui < 1:
            raise ValueError(f"max_input_viol_prob: expected a value in (0, 1), got {max_input_viol_prob!r}")
        self.max_input_viol_prob = dui
        self.ccp_options = dict(ccp_options or {})
        self.p = problem.disturbance_dim
        for t, F in enumerate(problem.compile().disturbance_matrices):
            rank = np.linalg.matrix_rank(F)
            if rank < F.shape[1]:
                raise ValueError(
                    f"problem: F_{t} has rank {rank} < {F.shape[1]} columns; the chance-affine shield "
                    "recovers w_t from x_(t+1) - A_t x_t - B_t u_t and needs F_t of full column rank")
        self._lps = {}

    def synthesise(self, t, x):
        res = _ca.solve(self.problem.tail_problem(t), x, max_input_viol_prob=self.max_input_viol_prob,
                        pwa_accuracy=self.pwa_accuracy, **self.ccp_options)
        if not res.success:
            return None, f"chance-affine: {res.status}: {res.message}"
        c = res.controller
        return AffinePlan(c.M, c.d, self.m, self.p, t), f"chance-affine bound {res.probability:.6g}"

    def trivial_plan(self, t, x):
        return AffinePlan.open_loop(np.tile(0.5 * (self.u_lo + self.u_hi), self.N - t), self.m, self.p, t)

    # -------------------------------------------------------------- the fixed-gain LP
    def step_lp(self, t: int, M) -> StepLP:
        """The fixed-gain LP from time t for the gain M (module docstring), built once per (t, M)."""
        key = (t, hashlib.blake2b(np.ascontiguousarray(M).tobytes(), digest_size=16).digest())
        lp = self._lps.get(key)
        if lp is None:
            if len(self._lps) > 4 * self.N:
                self._lps.clear()
            data = self.data(t)
            pwa = pwa_quantile(self.step_pwa_accuracy, max(data.L, 1), 0.5)
            lo, hi = np.full(self.m * data.N, -np.inf), np.full(self.m * data.N, np.inf)
            lo[: self.m], hi[: self.m] = self.u_lo, self.u_hi
            lp = self._lps[key] = StepLP(ChanceRows.fixed_gain(data, M), pwa, lo, hi, self.m, self.norm,
                                         self.weights, form="epigraph")
        return lp

    def _offset(self, t, x):
        data = self.data(t)
        return np.concatenate([data.GA @ x, np.zeros(int(np.sum(data.input_time >= 1)))])

    def plan_with_first(self, t, x, u, fallback):
        code, d = self.step_lp(t, fallback.M).fixed_first(self._offset(t, x), u)
        return code, (None if d is None else AffinePlan(fallback.M, d, self.m, self.p, t))

    def project(self, t, x, u, budget, fallback):
        code, d = self.step_lp(t, fallback.M).project(self._offset(t, x), u, budget)
        return code, (None if d is None else AffinePlan(fallback.M, d, self.m, self.p, t))

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_lps"] = {}  # HiGHS models: rebuilt on first use
        return state
