r"""Shared machinery of the shields: risk-budget tracking, fallback, ``info``, timing.

A shield sits between an agent and a :class:`~sreach_gym.envs.base.ReachEnv`. It holds a
*plan* (an open-loop input sequence or an affine disturbance-feedback controller for the
remaining horizon) and a *risk budget* b_t, and at each step returns the input closest to the
agent's proposal among plans whose risk fits in the budget.

The semantics: risk-budget tracking (DESIGN.md, "Shields")
----------------------------------------------------------
Notation. Rows of the tube are the half-spaces g_iᵀ x_{τ_i} ≤ h_i of T_1..T_N (time τ_i).
For a plan π from state x_t at time t, its *exact Boole risk* is

.. math::

    R_t(\pi; x_t) = \sum_{i:\ \tau_i > t} \mathbb P\{g_i^\top x_{\tau_i} > h_i \mid x_t, \pi\}
                 \;[+ \sum_{j:\ \text{input rows at times} > t} \mathbb P\{p_j^\top u > q_j \mid x_t, \pi\}]

(exact Gaussian tails, :func:`~safety_filters.reach.chance.boole_risk` /
:func:`~safety_filters.reach.chance.gaussian_tail`, i.e. the right-hand side of Boole's
inequality (5.7) with Φ, not the PWA bound ℓ⁺ of (5.2)). The input rows are present only for
feedback plans (chance-affine), whose future inputs are random.

* Reset (t = 0): synthesise a plan π_0 from x_0 (chance-open (5.15) / chance-affine (5.8)).
  The budget is b_0 = R_0(π_0; x_0) and the certificate is 1 − b_0. If 1 − b_0 < α, or the
  synthesis fails, ``info["shield/certified"] = False`` (the plan is still the method's
  max-safety plan, and the bound 1 − b_0 — possibly 0 — still holds).
* Step t (state x_t, proposal u_rl): the *fallback* φ_t is the previous chosen plan's
  remainder (the previous plan shifted by one step; feedback plans fold the observed w_{t−1}
  into their bias, :meth:`AffineController.shifted`); the budget is b_t = R_t(φ_t; x_t).
  The shield looks for a plan π from x_t with first input close to u_rl whose *conservative*
  risk (the LP variables δ with ℓ⁺, Σδ ≤ b_t) fits the budget, then **verifies** the exact
  risk, R_t(π; x_t) ≤ b_t (no tolerance). A plan that fails the check is rejected and the
  fallback is used; its exact risk is b_t by definition, so an admissible plan always exists.
  The chosen plan π_t satisfies R_t(π_t; x_t) ≤ b_t in every branch.

Why P{episode leaves the tube} ≤ b_0 whatever the agent does
------------------------------------------------------------
Assumptions: (A1) the model is exact — x_{t+1} = A_t x_t + B_t u_t + F_t w_t with the env's
matrices, w_t i.i.d. Gaussian with the model's law, independent of the past and of the
agent; (A2) x_t is observed exactly (the env's ``state``); (A3) the tube and horizon are the
env's ``problem.tube`` (T_0..T_N; x_0 ∈ T_0 is checked by the env); (A4) failures are
counted row by row (Boole), and for feedback plans an input-row violation of the plan is
counted as a failure as well; (A5) the proposals are non-anticipative: u_rl at time t may
depend on anything observed up to t (adaptively, adversarially), but not on future
disturbances (the env pre-draws w_0..w_{N−1} at reset and never exposes them).

Let c_{t+1} be the number of violated rows at time t+1 (state rows of T_{t+1}, plus, for
feedback plans, the plan π_t's input rows at time t+1 evaluated at the realised w_t). Fix
π_t (it is F_t-measurable: it depends on x_0..x_t and the agent's proposals only). Under a
*fixed* plan, each row's conditional violation probability is a martingale in the
filtration of the disturbances (tower property), so

.. math::

    \mathbb E[c_{t+1} + R_{t+1}(\text{shift}(\pi_t); x_{t+1}) \mid \mathcal F_t]
    = R_t(\pi_t; x_t) \le b_t,

and b_{t+1} = R_{t+1}(shift(π_t); x_{t+1}) is exactly the next budget. Hence
Y_t = b_t + Σ_{s≤t} c_s is a supermartingale, and with τ the first time some c_s ≥ 1,

.. math::

    \mathbb P\{\text{the episode leaves the tube}\} \le \mathbb P\{\tau \le N\}
    \le \mathbb E[Y_{N\wedge\tau}] \le Y_0 = b_0 ,

for any (even adversarial, adaptive) proposal sequence: the proposals only select among
admissible plans. Leaving the tube is a counted event, so the bound covers it; for feedback
plans a saturated input can only occur on an event already counted (the plan's input row
was violated), so clipping after such an event never breaks the bound (optional stopping at
τ). The same argument conditioned on F_t gives P{rows after t violated | F_t} ≤ b_t, the
running certificate 1 − b_t reported in ``info["shield/certificate"]``.

What it does not cover: model mismatch (other noise laws, unmodelled contacts), rows outside
the tube (the env's reward), or anything after the horizon N.

Numerics: the conservative risk (PWA ℓ⁺ ≥ Φ⁻¹(1−·), (5.2)–(5.5)) upper-bounds the exact risk
*for the LP's own solution*, but solvers have tolerances; the exact verification makes the
guarantee independent of the solver (a bad solve only costs a fallback). Inputs are clipped
to the input box *before* the exact check, so the plan that is verified is the plan that is
executed.
"""

from __future__ import annotations

import math
import threading
import time
import weakref
from typing import Any, Dict

import numpy as np

from sreach_gym.models import LinearSystem, ReachProblem

__all__ = ["Shield", "sub_problem", "ShieldStatus", "check_alpha"]


class ShieldStatus:
    """Values of ``info["shield/status"]``."""

    RESET = "reset"  # reset: a plan reaching alpha was synthesised
    UNCERTIFIED = "uncertified"  # reset: no plan reaches alpha (max-safety plan used)
    SYNTHESIS_FAILED = "synthesis-failed"  # reset: the synthesis failed (trivial plan used)
    FOLLOWS_PLAN = "accepted-plan"  # the proposal is the previous plan's own input
    ACCEPTED = "accepted"  # the proposal is admissible (a verified plan starts with it)
    PROJECTED = "projected"  # the closest admissible input (verified)
    FALLBACK_INFEASIBLE = "fallback-infeasible"  # no plan in the conservative budget
    FALLBACK_VERIFY = "fallback-verify"  # the solver's plan failed the exact risk check
    FALLBACK_SOLVER = "fallback-solver-failed"  # solver error / unexpected status
    EXHAUSTED = "budget-counted-event"  # the previous plan's first input left U (counted)


def check_alpha(alpha) -> float:
    try:
        a = float(alpha)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"alpha: expected a probability in (0, 1), got {alpha!r}") from exc
    if not (math.isfinite(a) and 0.0 < a < 1.0):
        raise ValueError(f"alpha: expected a probability in (0, 1), got {alpha!r}")
    return a


# ============================================================================================
# sub-problems: the remaining horizon from time t (cached per problem)
# ============================================================================================
_SUBS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()
_SUBS_LOCK = threading.Lock()


def _shifted_system(system: LinearSystem, t: int, N: int) -> LinearSystem:
    if t == 0 or not system.is_time_varying:
        return system
    ks = range(t, N)
    A = np.stack([system.state_matrix(k) for k in ks])
    B = np.stack([system.input_matrix(k) for k in ks])
    if system.disturbance is None:
        return LinearSystem(A, B, input_set=system.input_set)
    F = np.stack([system.disturbance_matrix(k) for k in ks])
    return LinearSystem(A, B, input_set=system.input_set, disturbance=system.disturbance, F=F)


def sub_problem(problem: ReachProblem, t: int) -> ReachProblem:
    """The reach problem of the remaining horizon from time ``t``: dynamics from t, T_t..T_N.

    ``sub_problem(p, 0) is p``. Cached per problem, so the lifted matrices and every solver
    model built on a sub-problem are built once per env (per process).
    """
    N = problem.horizon
    if not 0 <= t < N:
        raise ValueError(f"t: expected 0 <= t < {N}, got {t}")
    if t == 0:
        return problem
    with _SUBS_LOCK:
        per = _SUBS.get(problem)
        if per is None:
            per = _SUBS[problem] = {}
        sp = per.get(t)
    if sp is None:
        sp = ReachProblem(_shifted_system(problem.system, t, N), problem.tube.truncated(t),
                          name=f"{problem.name}[{t}:]")
        with _SUBS_LOCK:
            per[t] = sp
    return sp


# ============================================================================================
# the shield base class
# ============================================================================================
class Shield:
    r"""Risk-budget-tracking shield for one :class:`ReachProblem` (module docstring).

    Subclasses implement the plan type: :meth:`_synthesise`, :meth:`_exact_risk`,
    :meth:`_first_input`, :meth:`_clip_plan`, :meth:`_shift`, :meth:`_fixed_first` and
    :meth:`_project`. The base class does the bookkeeping and guarantees the invariant
    R_t(chosen plan) ≤ b_t.

    Parameters
    ----------
    problem : ReachProblem
        Gaussian disturbance, box input set.
    alpha : float
        Required certificate at reset: the start is *certified* when 1 − b_0 ≥ alpha.
    norm : {"l2", "l1", "linf"}
        Distance to the proposal (weighted by ``weights``).
    weights : (m,) array of positive numbers, optional
        Per-input weights w of the norm: Σ w_j (u_j − u_rl,j)², Σ w_j |·|, max_j w_j |·|.
    pwa_accuracy : float
        η of Alg. 5 for the reset-time synthesis (default 1e-3, as the certifiers).
    step_pwa_accuracy : float
        η of the per-step LPs (default 3e-2). The certificate never depends on it (the exact
        risk is verified); a coarser η gives smaller LPs (CWH: 550 instead of 2890 columns,
        0.5 ms instead of 2.5–7 ms per solve) but a larger gap between the conservative and
        the exact risk, i.e. a slightly more cautious projection.
    reset_budget : {"plan", "alpha"}
        b_0 at a certified reset. ``"plan"`` (default, DESIGN.md): the exact risk r_0 of the
        synthesised (max-safety) plan, certificate 1 − r_0 — the agent then has almost no
        freedom at t = 0 (the conservative risk of any plan exceeds r_0) and gains it as the
        budget martingale moves and re-planning from x_t beats the old plan's remainder.
        ``"alpha"``: b_0 = 1 − alpha ≥ r_0, certificate alpha. Equally sound (the plan is an
        admissible fallback at t = 0 since r_0 ≤ b_0, and the supermartingale starts at
        Y_0 = b_0); it hands the agent the slack 1 − alpha − r_0 from the first step.
    match_tol : float
        A proposal within this distance (∞-norm) of the fallback plan's input *is* that
        input (no solve, no intervention).

    State (picklable): the problem, the options, the current plan and budget. Solver models
    live in per-process caches keyed by the problem and are rebuilt lazily after unpickling.
    """

    method = "base"

    def __init__(self, problem: ReachProblem, alpha: float = 0.8, *, norm: str = "l2", weights=None,
                 pwa_accuracy: float = 1e-3, step_pwa_accuracy: float = 3e-2, match_tol: float = 1e-9,
                 reset_budget: str = "plan"):
        if not isinstance(problem, ReachProblem):
            raise TypeError(f"problem: expected a ReachProblem, got {type(problem).__name__}")
        dist = problem.system.disturbance
        if dist is not None and not getattr(dist, "is_gaussian", False):
            raise ValueError("problem: the shields need a Gaussian disturbance (chance constraints)")
        self.problem = problem
        self.alpha = check_alpha(alpha)
        if norm not in ("l2", "l1", "linf"):
            raise ValueError(f"norm: expected 'l2', 'l1' or 'linf', got {norm!r}")
        self.norm = norm
        m = problem.input_dim
        if m < 1:
            raise ValueError("problem: the system has no inputs")
        if weights is None:
            w = np.ones(m)
        else:
            w = np.asarray(weights, dtype=float).reshape(-1)
            if w.size != m or not np.all(np.isfinite(w)) or np.any(w <= 0):
                raise ValueError(f"weights: expected {m} positive finite numbers, got {weights!r}")
        self.weights = w
        pa = float(pwa_accuracy)
        if not (math.isfinite(pa) and 0 < pa < 1):
            raise ValueError(f"pwa_accuracy: expected a number in (0, 1), got {pwa_accuracy!r}")
        self.pwa_accuracy = pa
        spa = float(step_pwa_accuracy)
        if not (math.isfinite(spa) and 0 < spa < 1):
            raise ValueError(f"step_pwa_accuracy: expected a number in (0, 1), got {step_pwa_accuracy!r}")
        self.step_pwa_accuracy = spa
        self.match_tol = float(match_tol)
        if reset_budget not in ("plan", "alpha"):
            raise ValueError(f"reset_budget: expected 'plan' or 'alpha', got {reset_budget!r}")
        self.reset_budget = reset_budget
        iset = problem.system.input_set
        bb = iset.box_bounds() if iset is not None else None
        if bb is None or not (np.all(np.isfinite(bb[0])) and np.all(np.isfinite(bb[1]))):
            raise ValueError("problem: the shields need a bounded axis-aligned box input set")
        self.u_lo, self.u_hi = np.asarray(bb[0], float), np.asarray(bb[1], float)
        self.N = problem.horizon
        self.m = m
        # episode state
        self.t = None
        self.x = None
        self.plan = None  # the fallback for the current step (a plan from (t, x))
        self.budget = None
        self.reset_risk = None
        self.certified = None
        self.last_u = None

    # ------------------------------------------------------------------ subclass hooks
    def _synthesise(self, x0):  # -> (plan or None, status message)
        raise NotImplementedError

    def _exact_risk(self, t: int, x, plan) -> float:
        raise NotImplementedError

    def _first_input(self, plan) -> np.ndarray:
        raise NotImplementedError

    def _clip_plan(self, plan):
        raise NotImplementedError

    def _shift(self, t: int, plan, x, u, x_next):
        raise NotImplementedError

    def _fixed_first(self, t: int, x, u, plan):  # -> (code, plan or None)
        raise NotImplementedError

    def _project(self, t: int, x, u, budget, plan):  # -> (code, plan or None)
        raise NotImplementedError

    def _trivial_plan(self, t: int, x):
        raise NotImplementedError

    # ------------------------------------------------------------------ API
    def reset(self, x0) -> Dict[str, Any]:
        """Certify a plan from x0; returns the reset ``info`` entries."""
        t0 = time.perf_counter()
        x0 = np.array(x0, dtype=float).reshape(-1)
        if x0.size != self.problem.state_dim or not np.all(np.isfinite(x0)):
            raise ValueError(f"x0: expected {self.problem.state_dim} finite numbers, got {x0!r}")
        try:
            plan, msg = self._synthesise(x0)
        except Exception as exc:  # synthesis errors are reported, never silent
            plan, msg = None, f"synthesis raised {exc!r}"
        status = ShieldStatus.RESET
        if plan is None:
            plan = self._trivial_plan(0, x0)
            status = ShieldStatus.SYNTHESIS_FAILED
        plan = self._clip_plan(plan)
        risk = float(self._exact_risk(0, x0, plan))
        self.t, self.x, self.plan = 0, x0, plan
        self.budget = self.reset_risk = self.fb_risk = risk
        self.certified = bool(status == ShieldStatus.RESET and 1.0 - risk >= self.alpha)
        if self.certified and self.reset_budget == "alpha":
            self.budget = self.reset_risk = max(risk, 1.0 - self.alpha)
        if status == ShieldStatus.RESET and not self.certified:
            status = ShieldStatus.UNCERTIFIED
        self.reset_status, self.reset_message = status, msg
        self.last_u = None
        cert = max(0.0, 1.0 - self.budget)
        return {
            "shield/certificate": cert,
            "shield/reset_certificate": cert,
            "shield/budget": self.budget,
            "shield/plan_risk": risk,
            "shield/certified": self.certified,
            "shield/status": status,
            "shield/message": msg,
            "shield/solve_ms": 1e3 * (time.perf_counter() - t0),
            "shield/method": self.method,
        }

    def check_proposal(self, u_rl) -> np.ndarray:
        """The proposal as (m,) float64; ``ValueError`` on NaN/inf or a wrong size."""
        u = np.asarray(u_rl, dtype=np.float64)
        if u.size != self.m:
            raise ValueError(f"action: expected {self.m} number(s), got shape {np.shape(u_rl)}")
        u = u.reshape(self.m)
        if not np.all(np.isfinite(u)):
            raise ValueError(f"action: expected finite numbers, got {u.tolist()!r}")
        return u

    def filter(self, u_rl):
        """Choose u_t for the current (t, x_t); returns (u_t, info entries).

        Call :meth:`observe` with the next state after the env step.
        """
        if self.plan is None or self.t is None:
            raise RuntimeError("shield: call reset() first")
        if self.t >= self.N:
            raise RuntimeError(f"shield: the horizon N={self.N} has been reached; call reset()")
        t0 = time.perf_counter()
        u_prop_raw = self.check_proposal(u_rl)
        u_prop = np.minimum(np.maximum(u_prop_raw, self.u_lo), self.u_hi)  # the env clips too
        t, x, b, fb = self.t, self.x, self.budget, self.plan
        u_fb = self._first_input(fb)
        chosen, status, risk = None, None, None
        code = ""
        fb_in_box = bool(np.all(u_fb >= self.u_lo) and np.all(u_fb <= self.u_hi))
        if not fb_in_box:
            # only feedback plans: the previous plan's input row at this time was violated,
            # an event already counted as a failure (it is a resolved row of b_t, which is
            # then >= 1: certificate 0). Clip, and continue with the clipped fallback's exact
            # risk as the step budget (reported as shield/step_budget).
            fb = self._clip_plan(fb)
            b_eff = float(self._exact_risk(t, x, fb))
            status_fb = ShieldStatus.EXHAUSTED
        else:
            b_eff = b
            status_fb = None
        fb_risk = b_eff if not fb_in_box else self.fb_risk
        if fb_in_box and np.max(np.abs(u_prop - u_fb)) <= self.match_tol:
            chosen, status, risk = fb, ShieldStatus.FOLLOWS_PLAN, fb_risk
        else:
            code, plan = self._safe_call(self._fixed_first, t, x, u_prop, fb)
            if plan is not None:
                plan = self._clip_plan(plan)
                r = float(self._exact_risk(t, x, plan))
                if r <= b_eff:
                    chosen, status, risk = plan, ShieldStatus.ACCEPTED, r
            if chosen is None:
                code, plan = self._safe_call(self._project, t, x, u_prop, b_eff, fb)
                if plan is not None:
                    plan = self._clip_plan(plan)
                    r = float(self._exact_risk(t, x, plan))
                    if r <= b_eff:
                        chosen, status, risk = plan, ShieldStatus.PROJECTED, r
                    else:
                        code = "verify"
                if chosen is None:
                    chosen, risk = fb, fb_risk
                    status = {"infeasible": ShieldStatus.FALLBACK_INFEASIBLE,
                              "verify": ShieldStatus.FALLBACK_VERIFY}.get(code, ShieldStatus.FALLBACK_SOLVER)
        if status_fb is not None and status in (ShieldStatus.FALLBACK_INFEASIBLE, ShieldStatus.FALLBACK_VERIFY,
                                                ShieldStatus.FALLBACK_SOLVER):
            status = status_fb
        u = np.array(self._first_input(chosen), dtype=np.float64)
        u = np.minimum(np.maximum(u, self.u_lo), self.u_hi)
        if not (np.all(np.isfinite(u)) and np.all(u >= self.u_lo) and np.all(u <= self.u_hi)):
            raise RuntimeError(f"shield: internal error, executed input {u} outside U")  # pragma: no cover
        self._chosen, self._chosen_risk = chosen, risk
        self.last_u = u
        # an intervention: the shield changed the (box-clipped) proposal
        intervened = bool(np.max(np.abs(u - u_prop)) > self.match_tol)
        info = {
            "shield/step_budget": b_eff,
            "shield/plan_risk": risk,
            "shield/intervened": intervened,
            "shield/proposed_action": u_prop_raw.copy(),
            "shield/executed_action": u.copy(),
            "shield/status": status,
            "shield/solver": code,
            "shield/solve_ms": 1e3 * (time.perf_counter() - t0),
            "shield/certified": self.certified,
            "shield/reset_certificate": max(0.0, 1.0 - self.reset_risk),
        }
        return u, info

    def observe(self, x_next) -> Dict[str, Any]:
        """Advance to t+1 with the observed state; returns the budget entries for x_{t+1}."""
        t0 = time.perf_counter()
        x_next = np.array(x_next, dtype=float).reshape(-1)
        t = self.t
        t1 = t + 1
        if t1 >= self.N:
            self.plan, self.budget = self._chosen, 0.0
        else:
            nxt = self._shift(t, self._chosen, self.x, self.last_u, x_next)
            self.plan = nxt
            self.budget = float(self._exact_risk(t1, x_next, nxt))
        self.fb_risk = self.budget
        self.t, self.x = t1, x_next
        return {
            "shield/budget": self.budget,
            "shield/certificate": max(0.0, 1.0 - self.budget),
            "shield/observe_ms": 1e3 * (time.perf_counter() - t0),
        }

    # ------------------------------------------------------------------ helpers
    @staticmethod
    def _safe_call(fn, *args):
        try:
            return fn(*args)
        except Exception as exc:  # solver trouble -> fallback, reported in the status
            return f"error: {exc!r}", None

    def __getstate__(self):
        state = self.__dict__.copy()
        for k in list(state):
            if k.startswith("_cache"):
                state[k] = None
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
