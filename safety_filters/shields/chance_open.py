r"""``chance-open`` shield: open-loop plans, risk-budget tracking (see :mod:`.base`).

Plans are open-loop input sequences U_t = (u_t, ..., u_{N−1}) ∈ 𝒰^{N−t} for the remaining
horizon (:class:`~safety_filters.shields.plans.OpenLoopPlan`). The chance constraints are
exactly those of chance-open (5.15) — :meth:`ChanceRows.open_loop
<safety_filters.reach.chance.ChanceRows.open_loop>` of the compiled data of the remaining
horizon (``problem.compile().tail(t)``: dynamics from t, tube T_t..T_N, x_t only in the tube
rows' right-hand sides) in the shared :class:`~safety_filters.shields.step_lp.StepLP`, with
its budget row Σδ ≤ b — no second formulation of the chance constraints:

.. math::

    g_i^\top(\mu^{x_t}_X + H_t U) + \sigma_i z_i \le h_i,\quad
    z_i \ge m_j\delta_i + c_j,\quad \delta_{lb}\le\delta_i\le 0.5,\quad
    \textstyle\sum_i \delta_i \le b_t,\quad U \in \mathcal U^{N-t},

(Boole (5.7), ℓ⁺ ≥ Φ⁻¹(1−·) (5.2)). Per step at most one solve, on models built once per
(env, start time) (the order of :mod:`.base`):

1. a proposal equal to the fallback's first input, or one whose exact risk with the
   fallback's remainder fits b_t, is applied unchanged with no LP;
2. otherwise *projection*: minimise ‖u_t − u_rl‖ (+ a tie-break on Σδ) subject to the LP
   above (:mod:`.step_lp`: polyhedral L1, L∞ and L2 norms) — distance 0, i.e. accepted,
   when some re-optimised remainder admits the proposal;
3. a projection whose exact risk exceeds b_t is pulled back along the segment toward the
   fallback (``projected-blend``).

Every candidate is verified with the exact risk (:mod:`.base`); a solver's tolerance can
therefore never weaken the certificate, only cost a fallback.

Size: the per-step LPs use ``step_pwa_accuracy`` (default 3e-2, 14 PWA pieces) instead of
the certifiers' 1e-3 (76–88 pieces), in the incremental form of the PWA epigraph (no
convexity rows, :mod:`.step_lp`): on CWH a solve drops from 2.5–7 ms to ~0.5 ms. The reset
plan is still synthesised with ``pwa_accuracy`` (1e-3).
"""

from __future__ import annotations

import warnings

import numpy as np

from safety_filters.reach import chance_open as _co
from safety_filters.reach.chance_open import reference_state
from safety_filters.reach.chance import ChanceRows, pwa_quantile
from safety_filters.reach.risk_models import GAUSSIAN, ModelMismatchWarning

from .base import Shield
from .plans import OpenLoopPlan
from .step_lp import StepLP, norm_rows  # noqa: F401  (norm_rows: kept importable here)
from .step_rows import StepRows

__all__ = ["ChanceOpenShield"]


class ChanceOpenShield(Shield):
    """Risk-budget shield with open-loop plans (module docstring; semantics in :mod:`.base`).

    Parameters
    ----------
    problem : ReachProblem
    alpha : float
        Certification threshold at reset (default 0.8).
    reset_plan : {"exact", "chance-open"}
        The episode's first plan: ``"exact"`` (default) the max-safety plan of the exact Boole
        risk (~0.2 ms on CWH); ``"chance-open"`` the chance-open LP's plan (5.15) at
        ``pwa_accuracy`` — the plan ``sreach_point(problem, x0, "chance-open")`` returns, ~2 ms —
        for agents that follow that certified plan: their proposals then pass as the plan's
        own remainder (measured on CWH with the plan plus 2 % noise: overridden on 4.3 % of
        steps instead of 7.5 %; with 10 % noise 33 % either way).
    norm, weights, pwa_accuracy, step_pwa_accuracy, match_tol, reset_budget, step_solver, step_window
        See :class:`~safety_filters.shields.base.Shield`.
    """

    method = "chance-open"
    risk_models = ("gaussian", "moment")

    def __init__(self, problem, alpha: float = 0.8, *, reset_plan: str = "exact", **kwargs):
        super().__init__(problem, alpha, **kwargs)
        if reset_plan not in ("exact", "chance-open"):
            raise ValueError(f"reset_plan: expected 'exact' or 'chance-open', got {reset_plan!r}")
        self.reset_plan = reset_plan

    def synthesise(self, t, x):
        """The max-safety plan from x at time t: the least *exact* Boole risk over 𝒰^{N−t}
        (:meth:`StepRows.min_risk <safety_filters.shields.step_rows.StepRows.min_risk>`: log-safety
        Newton, then the interior-point method on R, from the nominal plan's inputs — no PWA
        pieces, ~0.1 ms on CWH), or the chance-open LP (5.15) at ``pwa_accuracy`` when that
        plan does not certify alpha (a start far from the nominal one); the lower risk wins."""
        start = self._reset_start(t) if self.reset_plan == "exact" else None
        if start is not None and self._uses_exact():
            rows = self.step_rows(t)
            U, risk = rows.min_risk(rows.offset(x), start)
            if 1.0 - risk >= self.alpha:
                return OpenLoopPlan(U, self.m, t), f"exact max-safety plan, Boole risk {risk:.6g}"
        else:
            U, risk = None, np.inf
        res = self._chance_open(self.problem.tail_problem(t), x)
        if not res.success:
            if U is not None:
                return OpenLoopPlan(U, self.m, t), f"exact max-safety plan, Boole risk {risk:.6g} (LP: {res.status})"
            return None, f"chance-open: {res.status}: {res.message}"
        plan = OpenLoopPlan(res.controller.d, self.m, t)
        if U is not None and risk <= self.risk(t, x, self.clip(plan)):
            return OpenLoopPlan(U, self.m, t), f"exact max-safety plan, Boole risk {risk:.6g}"
        return plan, f"chance-open LP bound {res.probability:.6g}"

    def _reset_start(self, t):
        """The nominal plan's inputs from time t (the exact synthesis' start), or None."""
        nominal = self.nominal()
        return None if nominal is None else np.ascontiguousarray(nominal[1][t * self.m:])

    def step_rows(self, t: int, plan=None) -> StepRows:
        """The compiled tube rows of the open-loop plans from time t (kept with the tail data)."""
        rows = self._rows_cache.get(t)
        if rows is None:
            data = self.data(t)
            model = self.risk_model
            key = ("shield-step-rows-open", self.window) + (() if model is GAUSSIAN else (model.name,))
            rows = data.memo(key, lambda: StepRows.open_loop(data, self.window, model))
            self._rows_cache[t] = rows
        return rows

    def step_lp(self, t: int) -> StepLP:
        """The per-step LPs from time t, kept with the compiled data of the remaining horizon."""
        data = self.data(t)
        key = ("shield-step-open", self.step_pwa_accuracy, self.norm, tuple(self.weights.tolist()),
               self.risk_model.name)

        def build():
            pwa = pwa_quantile(self.step_pwa_accuracy, max(data.L, 1), 0.5, self.risk_model)
            refs = []
            nominal = self.nominal()
            if nominal is not None:  # x̄_t and ū_t of the nominal plan: a reference at every t
                X, U = nominal
                refs.append((data.GA @ X[t], U[t * self.m:(t + 1) * self.m]))
            return StepLP(ChanceRows.open_loop(data), pwa, data.input_lower, data.input_upper, self.m, self.norm,
                          self.weights, reference_offset=data.GA @ reference_state(data), references=refs)

        return data.memo(key, build)

    def nominal(self):
        """(x̄_0..x̄_N, Ū): mean states and inputs of the max-safety plan from the reference
        state (T_0's Chebyshev centre) at time 0, or None when it has none — kept with the
        data. The per-step LPs start from their optimum at (x̄_t, ū_t): T_t's own centre is
        often too far from the target for any plan (CWH, t ≥ 2), x̄_t is where episodes go."""
        data = self.data(0)

        def build():
            x0 = reference_state(data)
            res = self._chance_open(self.problem, x0)
            if not res.success:
                return None
            U = np.asarray(res.controller.d, dtype=float)
            mean = data.Abar @ x0 + data.H @ U + data.E @ data.mu_W  # (2.27)
            return np.vstack([x0, mean.reshape(data.N, data.n)]), U

        return data.memo(("shield-nominal", self.pwa_accuracy, self.risk_model.name), build)

    def _chance_open(self, problem, x):
        """The chance-open point method (5.15) with this shield's risk model (a mismatch of the
        model and the law was warned about when the shield was built, not at every reset)."""
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", ModelMismatchWarning)
            return _co.solve(problem, x, pwa_accuracy=self.pwa_accuracy, risk_model=self.risk_model)

    def project(self, t, x, u, budget, fallback):
        lp, offset = self.step_lp(t), self.data(t).GA @ x
        b = lp.relaxed_budget(offset, budget, fallback.U)
        code, U = lp.project(offset, u, b)
        return code, (None if U is None else OpenLoopPlan(U, self.m, t))

    def prepare(self):
        """Build every per-step model now (otherwise they are built on first use)."""
        for t in range(self.N):
            self.step_lp(t)
        return self
