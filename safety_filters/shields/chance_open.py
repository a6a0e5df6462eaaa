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

from sreach_gym.models.measurement import KalmanBelief, MeasurementModel

from safety_filters.reach import chance_open as _co
from safety_filters.reach.chance_open import reference_state
from safety_filters.reach.chance import ChanceRows, pwa_quantile, tail_risk
from safety_filters.reach.risk_models import GAUSSIAN, ModelMismatchWarning

from .base import Shield, finite_vector
from .plans import OpenLoopPlan
from .step_lp import StepLP, norm_rows  # noqa: F401  (norm_rows: kept importable here)
from .step_rows import StepRows

__all__ = ["ChanceOpenShield"]


class ChanceOpenShield(Shield):
    r"""Risk-budget shield with open-loop plans (module docstring; semantics in :mod:`.base`).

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
        own remainder (measured on CWH with the plan plus 2 % noise, ``override="closest"``:
        overridden on 4.3 % of steps instead of 7.5 %; with 10 % noise 33 % either way; the
        default keep-slack override: 5.9 % and 23 % with the exact reset). Why the plan matters although
        CWH's least risk is the same (0.1341) along a whole valley of plans: the budget's
        random part is the *fallback's* conditional risk R_t(φ_t; x_t), and an open-loop agent
        is overridden where its own plan's conditional risk at the realised x_t exceeds it by
        more than the carried slack — least often when φ_t is the agent's own plan. (Choosing,
        at every accepted step, the least-risk remainder instead of the fallback's — the most
        slack carried — does not help: measured 7.9 % instead of 7.5 %.) An agent that follows
        the plan the default shield certified at its reset (``shield.plan.free`` right after
        ``reset``, the exact max-safety plan) is overridden on 3.7 % of steps at 2 % noise and
        20 % at 10 % (4.7 % and 28 % with ``override="closest"``; ``benchmarks/bench_step.py``,
        cases ``cwh-shield-plan-*``).
    measurement : MeasurementModel, optional
        Certify from noisy measurements y = C x + v (:mod:`sreach_gym.models.measurement`): the
        shield keeps the Kalman belief N(x̂_t, P_t) and certifies its plans from it (the *belief
        shield*, below); :meth:`reset` then takes y_0 and the prior mean, :meth:`observe` each
        y_{t+1}. ``ShieldWrapper`` passes the env's model (``observation_noise=``). Needs a
        Gaussian disturbance.
    norm, weights, pwa_accuracy, step_pwa_accuracy, match_tol, reset_budget, override, step_solver, step_window
        See :class:`~safety_filters.shields.base.Shield`.

    The belief shield: why P{the episode leaves the tube} ≤ b_0 from measurements
    ----------------------------------------------------------------------------
    Assumptions: (A1) as in :mod:`.base`, with Gaussian w_t; (A2') instead of the state, the
    shield sees y_t = C x_t + v_t, v_t ~ N(0, R) i.i.d. and independent of the w's, and the start
    is x_0 ~ N(x̄_0, P_0) independent of both, with x̄_0 and P_0 known (the env's ``prior_mean``,
    ``prior_cov``); (A5') the proposals depend on the measurements (and on anything independent
    of the current episode) only — not on the true state, nor on what reveals it within the
    episode (the env's ``state``, ``info["constraint_values"]``, a task reward computed from x_t:
    a learner that updates its policy in mid-episode from that episode's rewards does not meet
    it strictly).

    Let 𝒴_t = σ(y_0..y_t) (the inputs are functions of the measurements by (A5')). Under
    (A1)–(A2'), the law of x_t given 𝒴_t is N(x̂_t, P_t), the Kalman filter, with P_t fixed in
    advance (:class:`~sreach_gym.models.measurement.KalmanBelief`). For an open-loop plan π from
    t, a row of time τ > t is then Gaussian given 𝒴_t with mean g_iᵀ(Φ x̂_t + ...) and
    σ_i² = σ_open,i² + g_iᵀΦ P_t Φᵀ g_i: the plan's risk R_t(π; 𝒴_t) = Σ_i P{row i violated | 𝒴_t}
    is the exact-state risk from x̂_t on the rows of :meth:`ReachProblem.with_initial_uncertainty
    <sreach_gym.models.ReachProblem.with_initial_uncertainty>` (P_t) — the same compiled step
    path, the same kernels. For a *fixed* open-loop plan each P{row i | 𝒴_t} is a martingale in
    (𝒴_t) (tower property), so with c_{t+1} the violated rows at t+1 (not observed — only their
    conditional expectation is used):

    .. math::

        \mathbb E[c_{t+1} + R_{t+1}(\text{shift}(\pi_t); \mathcal Y_{t+1}) \mid \mathcal Y_t]
        = R_t(\pi_t; \mathcal Y_t) \le b_t,

    and the carried slack gives E[b_{t+1} + c_{t+1} | 𝒴_t] = b_t. Summing and taking
    expectations, E[Σ_{s≥1} c_s] ≤ b_0 − E[b_N] ≤ b_0 at t = 0 on the rows of T_1..T_N. The rows
    of T_0 are about x_0 itself: given y_0 they are violated with probability
    r_now = Σ_i P{g_iᵀx_0 > h_i | y_0} (σ_i² = g_iᵀP_0 g_i, :meth:`present_risk`), and the reset
    budget counts them: b_0 = r_now + (the plans' budget). So E[#violated rows] ≤ b_0 and
    P{the episode leaves the tube} ≤ P{#violated ≥ 1} ≤ b_0 (Markov), for any proposals
    satisfying (A5') — the episode's end at the first exit changes nothing: the shield's choices
    before it are the same. (The exact-state argument stops at the first exit; here the exits
    are not observed, so the count itself is bounded in expectation.) The running certificate
    1 − b_t bounds P{rows after t violated | 𝒴_t} likewise. The moment model works the same way
    (the mixture argument of :mod:`.base` holds given 𝒴_t). Open-loop plans only: affine
    feedback on the innovations is not proved here, and the other shields refuse a noisy env.
    """

    method = "chance-open"
    risk_models = ("gaussian", "moment")
    supports_measurements = True

    def __init__(self, problem, alpha: float = 0.8, *, reset_plan: str = "exact", measurement=None, **kwargs):
        super().__init__(problem, alpha, **kwargs)
        if reset_plan not in ("exact", "chance-open"):
            raise ValueError(f"reset_plan: expected 'exact' or 'chance-open', got {reset_plan!r}")
        self.reset_plan = reset_plan
        self.measurement = measurement
        if measurement is not None:
            if not isinstance(measurement, MeasurementModel):
                raise TypeError(f"measurement: expected a MeasurementModel, got {type(measurement).__name__}")
            self.belief = KalmanBelief(problem.system, measurement, self.N)
        self._belief_tails = {}
        self.y = None  # the last measurement fed (belief shield)

    def __getstate__(self):
        state = super().__getstate__()
        state["_belief_tails"] = {}
        return state

    # ------------------------------------------------------------------ the belief
    def tail_problem(self, t: int):
        """The reach problem the plans from time t are certified on: the remaining horizon, seen
        from the belief N(x̂_t, P_t) for a belief shield (class docstring)."""
        if self.belief is None:
            return self.problem.tail_problem(t)
        pb = self._belief_tails.get(t)
        if pb is None:
            pb = self.problem.tail_problem(t).with_initial_uncertainty(self.belief.covariances[t])
            self._belief_tails[t] = pb
        return pb

    def data(self, t: int):
        return super().data(t) if self.belief is None else self.tail_problem(t).compile()

    def present_risk(self, t: int, x) -> float:
        """P{x_t ∉ T_t | y_0..y_t} under the belief (0 for an exact state: the env checks T_0)."""
        if self.belief is None:
            return 0.0
        T = self.problem.tube[t]
        return float(np.sum(tail_risk(T.b - T.A @ x, self.belief.row_sigmas(t, T.A), 0.0, self.risk_model)))

    def _check_measurement(self, y) -> np.ndarray:
        return finite_vector(y, self.measurement.q, "y", " (the measurement)")

    def reset(self, x0, t: int = 0, prior_mean=None):
        """Certify a plan from x0 at time ``t`` (module :mod:`.base`). A belief shield takes the
        measurement y_0 as ``x0`` and the prior mean x̄_0 (``env.unwrapped.prior_mean``) as
        ``prior_mean``, and certifies from x̂_0 (t = 0 only)."""
        if self.belief is None:
            if prior_mean is not None:
                raise ValueError("prior_mean: given to a shield fed exact states (no measurement model)")
            return super().reset(x0, t)
        if t != 0:
            raise ValueError(f"t: a belief shield starts at t = 0 (its P_t is the filter's), got {t}")
        if prior_mean is None:
            raise ValueError("prior_mean: a belief shield starts from the prior N(x̄_0, P_0); pass x̄_0 "
                             "(env.unwrapped.prior_mean)")
        y0 = self._check_measurement(x0)
        xbar = self.check_state(prior_mean)
        info = super().reset(self.belief.start(xbar, y0), 0)
        self.y = y0
        info["shield/belief"] = True
        return info

    def observe(self, x_next):
        """Advance to t+1 with the observed state (a belief shield: with the measurement y_{t+1},
        folded into the belief by the Kalman update)."""
        if self.belief is None:
            return super().observe(x_next)
        if self.chosen is None:
            raise RuntimeError("shield: call filter() before observe()")
        y = self._check_measurement(x_next)
        xhat = self.belief.step(self.t, self.x, self.last_u, y)
        out = super().observe(xhat)
        self.y = y
        return out

    def certify_action(self, state, action, t=None):
        if self.belief is not None:
            raise ValueError("certify_action: a belief shield certifies within an episode (from the filter's "
                             "belief); use a shield without measurement= for a one-shot check from a state")
        return super().certify_action(state, action, t)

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
        res = self._chance_open(self.tail_problem(t), x)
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
            res = self._chance_open(self.tail_problem(0), x0)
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
