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

* Reset (t = 0): synthesise a plan π_0 from x_0 (chance-open (5.15) / chance-affine (5.8))
  with exact risk r_0 = R_0(π_0; x_0). Default ``reset_budget="alpha"``: b_0 = max(r_0, 1 − α)
  when the start is certified (r_0 ≤ 1 − α), so the certificate is exactly α and the agent
  gets the slack 1 − α − r_0 from the first step; ``"plan"``: b_0 = r_0 (the tightest
  certificate, least freedom). If 1 − r_0 < α, or the synthesis fails,
  ``info["shield/certified"] = False`` and b_0 = r_0 (the plan is still the method's
  max-safety plan, and the bound 1 − r_0 — possibly 0 — still holds).
* Step t (state x_t, proposal u_rl, budget b_t): the *fallback* φ_t is the previous chosen
  plan's remainder (the previous plan shifted by one step; feedback plans fold the observed
  w_{t−1} into their bias); R_t(φ_t; x_t) ≤ b_t always (below). A plan π is *admissible* when
  R_t(π; x_t) ≤ b_t. Cheapest first:

  1. the proposal is φ_t's own first input: π = φ_t (no work);
  2. the proposal followed by φ_t's remainder (exact risk by Gaussian tails, no LP);
  3. one LP (ℓ⁺ risk allocation, budget b_t in the LP's conservative units): the closest
     first input — the proposal itself when the LP admits it (then it is *accepted*, with
     the least-risk remainder) — and the least risk among the closest, then the exact risk;
  4. when the LP's plan π* fails the exact check (its budget is in conservative units, so
     its exact risk can exceed b_t), or the LP has no plan (then π* is the candidate of
     step 2): the plan of the segment (1 − θ)φ_t + θπ* with the
     largest verified θ (Illinois regula falsi on R_t − b_t, :data:`BLEND_STEPS` exact
     risks on the rows' interpolated margins — margins are affine in a plan's free part —
     then the chosen plan's own exact risk; R_t is convex along the segment while the
     margins are ≥ 0, so the chord's root is then admissible) — a partial projection
     instead of a full override;
  5. φ_t.

  *What an override spends* (``override=``). The proposal is *admissible* when some plan
  starting with it fits b_t (steps 2–3 find it; then it is executed unchanged). When it is
  not, the default ``"keep-slack"`` runs steps 3–4 once more with the budget R_t(φ_t; x_t)
  instead of b_t: the executed input is the closest one among plans *no riskier than the
  fallback*, so an override spends none of the carried slack b_t − R_t(φ_t) — it stays for
  the agent's later proposals (at the last step, where nothing later could use it, the
  closest admissible input; where that second solve finds no other plan, e.g. the fallback's
  risk is ~0, φ_t's own input). ``"closest"``: the closest admissible input, spending up to
  all the slack on the override itself. Measured on CWH
  (300 episodes): an open-loop agent following the shield's reset plan with 10 % noise is
  overridden on 20 % of steps instead of 28 %, with 2 % noise 3.7 % instead of 4.7 %, random
  proposals 82 % instead of 85 %; Dubins N = 50 random 54 % instead of 72 %; obstacles (150
  episodes) chase 0.39 instead of 0.57 interventions per step, the goal-seeking PD agent 0.46
  instead of 0.98 — and the mean distance between proposal and executed input is smaller for
  every one of them (an override that spends the slack leaves the next proposals none, so
  they are overridden too); the price is a second projection on overridden steps (the
  first is skipped where a lower bound of the least risk of the plans starting with the
  proposal already exceeds b_t, :meth:`StepRows.least_risk_bound
  <safety_filters.shields.step_rows.StepRows.least_risk_bound>`: most overrides of random
  proposals on CWH and Dubins; the same decisions — where the step problem is the whole plan,
  the bound, the solves and the choice are one compiled call, :meth:`StepRows.decide
  <safety_filters.shields.step_rows.StepRows.decide>`).

  Every candidate is **verified** by its exact risk (no tolerance); a plan that fails is
  rejected, so the chosen π_t satisfies R_t(π_t; x_t) ≤ b_t in every branch.
* Carry the slack: b_{t+1} = b_t − R_t(π_t; x_t) + R_{t+1}(shift(π_t); x_{t+1}). What the
  agent did not spend at t stays available later (instead of being thrown away), and
  b_{t+1} ≥ R_{t+1}(shift(π_t); x_{t+1}), so the fallback at t+1 is admissible.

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

and with the carried slack b_{t+1} = b_t − R_t(π_t; x_t) + R_{t+1}(shift(π_t); x_{t+1}),

.. math::

    \mathbb E[b_{t+1} + c_{t+1} \mid \mathcal F_t] = b_t - R_t(\pi_t; x_t) + R_t(\pi_t; x_t) = b_t .

Hence Y_t = b_t + Σ_{s≤t} c_s is a martingale (a supermartingale for plans whose shift can
only lower the rows' probabilities, e.g. the obstacle shield's re-linearisation), Y_t ≥ 0
(b_t ≥ R_t(φ_t) ≥ 0), and with τ the first time some c_s ≥ 1 (Y_τ ≥ 1 there), optional
stopping at the bounded time N ∧ τ gives

.. math::

    \mathbb P\{\text{the episode leaves the tube}\} \le \mathbb P\{\tau \le N\}
    \le \mathbb E[Y_{N\wedge\tau}] \le Y_0 = b_0 ,

for any (even adversarial, adaptive) proposal sequence: the proposals only select among
admissible plans. Leaving the tube is a counted event, so the bound covers it; for feedback
plans a saturated input can only occur on an event already counted (the plan's input row
was violated), so clipping after such an event never breaks the bound (optional stopping at
τ). The same argument conditioned on F_t gives P{rows after t violated | F_t} ≤ b_t, the
running certificate 1 − b_t reported in ``info["shield/certificate"]``.

Risk models other than the Gaussian (``risk_model=``, :mod:`safety_filters.reach.risk_models`).
(A1) becomes: the w_t are independent with the stated mean and covariance, of any law. R_t
is then a sum of row *bounds* B_i = T(margin_i/σ_i) with T the one-sided Cantelli bound
1/(1 + z²) (continued linearly below z = 1/√3, where it is ≥ the bound): B_i is the supremum
of P{row i violated} over every law of the remaining disturbances with those moments. The
martingale equality becomes an inequality, and it holds: fix π_t and a row i of a later time.
For each value of w_t let Q_w be any law of the rows' remaining disturbance with its moments;
the mixture "draw w_t, then Q_{w_t}" is again a law of the row with mean g_iᵀμ and variance
σ_i² (the conditional mean of the remainder is 0 and its conditional variance is fixed, so
the variances add), hence E_{w_t}[sup_Q P{row i | w_t}] ≤ sup over the mixtures ≤ B_i(t),
i.e. E[B_i(t+1) | F_t] ≤ B_i(t); a row of time t+1 is violated with probability at most its
own bound. So E[b_{t+1} + c_{t+1} | F_t] ≤ b_t, Y_t is a supermartingale and the bound
P{leave the tube} ≤ b_0 follows as above, now for every law with those moments. The
one-sided Vysochanskij–Petunin bound (unimodal laws) is *not* used here: the unimodal laws
are not closed under such mixtures (a mixture of unimodal laws with different modes need not
be unimodal), so the step E[B(t+1)] ≤ B(t) is not proved for it; it certifies fixed
controllers only (``sreach_point(..., risk_model="unimodal")``). The chance-open shield and the
fixed-gain affine shield take the moment model (:attr:`Shield.risk_models`; the affine rows
U = M W + d are linear in W too, so the same step holds for them, and the gain is synthesised
on the Gaussian law of the same moments — any fixed gain is a valid plan family); the obstacle
shield refuses a non-Gaussian law.

What it does not cover: model mismatch (other noise laws than the risk model's, unmodelled
contacts), rows outside the tube (the env's reward), or anything after the horizon N.

Numerics: the conservative risk (PWA ℓ⁺ ≥ Φ⁻¹(1−·), (5.2)–(5.5)) upper-bounds the exact risk
*for the LP's own solution*, but solvers have tolerances; the exact verification makes the
guarantee independent of the solver (a bad solve only costs a fallback). Inputs are clipped
to the input box *before* the exact check, so the plan that is verified is the plan that is
executed.
"""

from __future__ import annotations

import copy
import enum
import math
import time
from typing import Any, Dict, Optional, Tuple

import numpy as np

from sreach_gym.models import ReachProblem
from sreach_gym.models.highs import SolveStatus
from sreach_gym.models.validation import as_real_array, check_probability
from safety_filters.reach.chance import tail_risk
from safety_filters.reach.risk_models import GAUSSIAN, resolve_risk_model

from .step_rows import MIN_BUDGET
from .step_rows import SOLVER_STATUS as _EXACT_STATUS
from .plans import OpenLoopPlan, Plan


def exact_status(code) -> str:
    """The name of an exact-solver status code (:data:`~safety_filters.shields.exact.STATUS`)."""
    return _EXACT_STATUS.get(int(code), str(code))

__all__ = ["Shield", "ShieldStatus", "check_alpha", "default_starts", "finite_vector", "sub_problem", "BLEND_STEPS", "OVERRIDES",
           "STEP_SOLVERS", "WINDOW_ENTRIES"]

#: Exact-risk evaluations of the segment search of step 4 (module docstring).
BLEND_STEPS = 5

#: The step solvers (:class:`Shield`'s ``step_solver``).
STEP_SOLVERS = ("auto", "exact", "lp")

#: Free entries the exact step problem optimises by default: the whole plan when it has at
#: most this many (CWH: 10), else the first WINDOW_ENTRIES // m steps (Dubins N = 50: 10 of 50;
#: measured on 150 captured Dubins projections, 5–10 steps give the LP's full-horizon
#: distance within 3 %: the first steps of the remainder are what compensates a first input).
WINDOW_ENTRIES = 10


class ShieldStatus(str, enum.Enum):
    """Values of ``info["shield/status"]`` (a ``str``: ``status == "accepted"`` works)."""

    RESET = "reset"  # reset: a plan reaching alpha was synthesised
    UNCERTIFIED = "uncertified"  # reset: no plan reaches alpha (max-safety plan used)
    SYNTHESIS_FAILED = "synthesis-failed"  # reset: the synthesis failed (trivial plan used)
    FOLLOWS_PLAN = "accepted-plan"  # the proposal is the previous plan's own input
    ACCEPTED = "accepted"  # the proposal is admissible (a verified plan starts with it)
    PROJECTED = "projected"  # the closest admissible input (verified)
    PROJECTED_BLEND = "projected-blend"  # the LP's plan failed the exact check: the verified
    # plan nearest it on the segment from the fallback (module docstring, step 4)
    FALLBACK_INFEASIBLE = "fallback-infeasible"  # no plan in the conservative budget
    FALLBACK_VERIFY = "fallback-verify"  # the solver's plan failed the exact risk check
    FALLBACK_SOLVER = "fallback-solver-failed"  # solver error / unexpected status
    EXHAUSTED = "budget-counted-event"  # the previous plan's first input left U (counted)

    def __str__(self) -> str:
        return self.value

    __format__ = str.__format__


_FALLBACKS = (ShieldStatus.FALLBACK_INFEASIBLE, ShieldStatus.FALLBACK_VERIFY, ShieldStatus.FALLBACK_SOLVER)
_PROJECTIONS = (ShieldStatus.PROJECTED, ShieldStatus.PROJECTED_BLEND)

#: What an override may spend (:class:`Shield`'s ``override``; module docstring).
OVERRIDES = ("keep-slack", "closest")


def check_alpha(alpha) -> float:
    """α as a float in (0, 1) — the one rule of the project (shields, sets, evaluation)."""
    return check_probability(alpha, "alpha")


def finite_vector(x, n: int, name: str, what: str = "") -> np.ndarray:
    """``x`` as an (n,) float64 copy; ``ValueError`` naming ``name`` on a wrong size or non-finite
    entries, ``TypeError`` on complex input (the states and measurements shields are fed)."""
    if type(x) is np.ndarray and x.dtype == np.float64 and x.shape == (n,):  # the step path
        if not all(map(math.isfinite, x.tolist())):
            raise ValueError(f"{name}: expected {n} finite numbers{what}, got {x.tolist()!r}")
        return x.copy()
    arr = np.asarray(x)
    if np.iscomplexobj(arr):
        raise TypeError(f"{name}: expected {n} real numbers, got a complex array")
    out = np.array(arr, dtype=float).reshape(-1)
    if out.size != n or not np.all(np.isfinite(out)):
        raise ValueError(f"{name}: expected {n} finite numbers{what}, got {np.asarray(arr).tolist()!r}")
    return out


def default_starts(env, n: int = 8) -> np.ndarray:
    """(n, state dim) initial states drawn from the env's own start distribution (resets of a
    copy of ``env.unwrapped`` with seeds 0..n−1; the env itself is not touched)."""
    base = copy.deepcopy(env.unwrapped)
    out = []
    for seed in range(int(n)):
        base.reset(seed=seed)
        out.append(np.array(base.state, dtype=float))
    base.close()
    return np.array(out)


def sub_problem(problem: ReachProblem, t: int) -> ReachProblem:
    """The reach problem of the remaining horizon from time ``t`` (``problem.tail_problem(t)``)."""
    return problem.tail_problem(t)


# ============================================================================================
# the shield base class
# ============================================================================================
class Shield:
    r"""Risk-budget-tracking shield for one :class:`ReachProblem` (module docstring).

    A subclass implements two hooks on :class:`~safety_filters.shields.plans.Plan` objects —
    :meth:`synthesise` (a certified plan from x_t at time t) and :meth:`project` (the closest
    admissible first input, least risk among the closest) — plus :meth:`trivial_plan` when its
    plans are not open loop, and may override :meth:`risk` / :meth:`shift` when its plans
    carry more than the tube (the obstacle shield) and :meth:`sync` to read extra state from
    the env. The base class does the bookkeeping and guarantees the invariant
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
        Per-input weights w of the norm: Σ w_j (u_j − u_rl,j)², Σ w_j ``|·|``, max_j w_j ``|·|``.
    pwa_accuracy : float
        η of Alg. 5 for the reset-time synthesis (default 1e-3, as the certifiers).
    step_pwa_accuracy : float
        η of the per-step LPs (default 3e-2). The certificate never depends on it (the exact
        risk is verified); a coarser η gives smaller LPs (CWH: 550 instead of 2890 columns,
        0.5 ms instead of 2.5–7 ms per solve) but a larger gap between the conservative and
        the exact risk, i.e. a slightly more cautious projection.
    reset_budget : {"alpha", "plan"}
        b_0 at a certified reset. ``"alpha"`` (default): b_0 = 1 − alpha ≥ r_0, certificate
        exactly alpha — the agent may use the whole slack 1 − alpha − r_0 the certificate
        allows (the reset plan is an admissible fallback since r_0 ≤ b_0, and the martingale
        starts at Y_0 = b_0). ``"plan"``: b_0 = r_0, the exact risk of the synthesised
        (max-safety) plan: the tightest certificate 1 − r_0, but the agent then has little
        freedom (it gains some as the budget moves and re-planning from x_t beats the old
        plan's remainder). An uncertified start (1 − r_0 < alpha) uses b_0 = r_0 either way.
    match_tol : float
        A proposal within this distance (∞-norm) of the fallback plan's input *is* that
        input (no solve, no intervention).
    override : {"keep-slack", "closest"}
        What an override spends (module docstring). ``"keep-slack"`` (default): a proposal no
        plan within b_t starts with is replaced by the closest input among plans no riskier
        than the fallback — the carried slack stays for the agent's later proposals (fewer
        overrides and a smaller mean deviation in every case measured; a second projection on
        overridden steps). ``"closest"``: the closest admissible input (up to b_t). Admissible
        proposals are executed unchanged either way.
    step_solver : {"auto", "exact", "lp"}
        How a step finds the closest admissible first input. ``"exact"``: the exact-risk
        program on the shield's compiled rows (:mod:`.step_rows`, :mod:`.exact`: an
        interior-point method with the exact gradient and Hessian of the Boole risk, no PWA
        pieces; weighted L2 only) — the true closest admissible input, in tens of
        microseconds; when its candidate fails the exact check the segment toward it is
        searched, and when the solver raises the LP path is taken. ``"lp"``: the per-step
        PWA LP (HiGHS, :mod:`.step_lp`; every norm). ``"auto"`` (default): exact where the
        shield has compiled rows and the norm is L2, else lp.
    step_window : int, optional
        Steps of the plan (from t) the exact step problem re-optimises; the rest of the
        remainder is kept from the fallback. Default: the whole horizon when it has at most
        :data:`WINDOW_ENTRIES` free entries, else WINDOW_ENTRIES // m steps.

    State (picklable): the problem, the options, the current plan and budget. Solver models
    live with the problem's compiled data (``problem.compile()``), which is rebuilt lazily
    after unpickling.
    """

    method = "base"
    #: The risk models this shield certifies with (:mod:`safety_filters.reach.risk_models`).
    risk_models = ("gaussian",)
    #: Whether the shield certifies from noisy measurements (a Kalman belief,
    #: ``measurement=``); the others need the exact state.
    supports_measurements = False
    #: The Kalman belief (:class:`~sreach_gym.models.measurement.KalmanBelief`) of a shield fed
    #: measurements, else None (it is fed exact states).
    belief = None
    #: What an override spends (``override=``; a shield unpickled from before the option existed
    #: keeps the semantics it had: the closest admissible input).
    override = "closest"

    def __init__(self, problem: ReachProblem, alpha: float = 0.8, *, norm: str = "l2", weights=None,
                 pwa_accuracy: float = 1e-3, step_pwa_accuracy: float = 3e-2, match_tol: float = 1e-9,
                 reset_budget: str = "alpha", step_solver: str = "auto", step_window: Optional[int] = None,
                 risk_model=None, override: str = "keep-slack"):
        if not isinstance(problem, ReachProblem):
            raise TypeError(f"problem: expected a ReachProblem, got {type(problem).__name__}")
        self.risk_model = resolve_risk_model(problem.system.disturbance, risk_model, feedback_safe=True,
                                             what="the shields")
        if self.risk_model.name not in self.risk_models:
            raise ValueError(
                f"risk_model: the {self.method} shield supports {list(self.risk_models)}, got "
                f"{self.risk_model.name!r} (the disturbance is {type(problem.system.disturbance).__name__}; "
                "the chance-open and fixed-gain affine shields certify any law with a finite covariance by the "
                "moment model)")
        self.problem = problem
        self.alpha = check_alpha(alpha)
        if norm not in ("l2", "l1", "linf"):
            raise ValueError(f"norm: expected 'l2', 'l1' or 'linf', got {norm!r}")
        self.norm = norm
        self.m = m = problem.input_dim
        if m < 1:
            raise ValueError("problem: the system has no inputs")
        w = np.ones(m) if weights is None else np.asarray(weights, dtype=float).reshape(-1)
        if w.size != m or not np.all(np.isfinite(w)) or np.any(w <= 0):
            raise ValueError(f"weights: expected {m} positive finite numbers, got {weights!r}")
        self.weights = w
        self._weights_l = w.tolist()
        self.pwa_accuracy = check_probability(pwa_accuracy, "pwa_accuracy")
        self.step_pwa_accuracy = check_probability(step_pwa_accuracy, "step_pwa_accuracy")
        mt = float(match_tol)
        if not (math.isfinite(mt) and mt >= 0):
            raise ValueError(f"match_tol: expected a finite number >= 0, got {match_tol!r}")
        self.match_tol = mt
        if reset_budget not in ("plan", "alpha"):
            raise ValueError(f"reset_budget: expected 'plan' or 'alpha', got {reset_budget!r}")
        self.reset_budget = reset_budget
        if override not in OVERRIDES:
            raise ValueError(f"override: expected one of {OVERRIDES}, got {override!r}")
        self.override = override
        iset = problem.system.input_set
        bb = iset.box_bounds() if iset is not None else None
        if bb is None or not (np.all(np.isfinite(bb[0])) and np.all(np.isfinite(bb[1]))):
            raise ValueError("problem: the shields need a bounded axis-aligned box input set")
        self.u_lo, self.u_hi = np.asarray(bb[0], float), np.asarray(bb[1], float)
        self._lo_l, self._hi_l = self.u_lo.tolist(), self.u_hi.tolist()
        self.N = problem.horizon
        if step_solver not in STEP_SOLVERS:
            raise ValueError(f"step_solver: expected one of {STEP_SOLVERS}, got {step_solver!r}")
        if step_solver == "exact" and norm != "l2":
            raise ValueError(f"step_solver: 'exact' projects in the weighted L2 norm; norm={norm!r} needs 'lp'")
        self.step_solver = step_solver
        if step_window is None:
            steps = self.N if self.m * self.N <= WINDOW_ENTRIES else max(1, WINDOW_ENTRIES // self.m)
        else:
            if isinstance(step_window, bool) or int(step_window) != step_window or int(step_window) < 1:
                raise ValueError(f"step_window: expected a positive integer (steps), got {step_window!r}")
            steps = int(step_window)
        self.step_window = min(steps, self.N)
        #: entries of a plan's free part the exact step problem optimises (m per step)
        self.window = self.m * self.step_window
        #: the squared weighted size of the input box: the scale of the projection's objective
        self._box_scale2 = float(np.sum(self.weights * (self.u_hi - self.u_lo) ** 2))
        self._exact = self._uses_exact()
        #: whether the shield refines candidates (:meth:`refine` overridden)
        self._refines = type(self).refine is not Shield.refine
        #: whether filter/observe may take the compiled step path (:meth:`_direct`): the
        #: base's candidates, shift and risk, not a subclass's own
        self._step_path = not self._refines and type(self).risk is Shield.risk and type(self).shift is Shield.shift
        #: whether filter may decide a step in one compiled call (:meth:`_decide`): the step
        #: path with the exact solver (weighted L2)
        self._decides = self._step_path and self._exact
        self._offsets = (None, None, None)  # (rows, x, c): the rows' offset at the current state
        self._rows_cache = {}  # per-shield index of the compiled rows (they live with the data)
        self._clear_episode()

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_offsets"] = (None, None, None)  # caches: rebuilt on first use
        state["_rows_cache"] = {}
        return state

    def __setstate__(self, state):
        if "reset_certificate" not in state:  # (pickled before it was kept)
            r = state.get("reset_risk")
            state["reset_certificate"] = None if r is None else max(0.0, 1.0 - r)
        self.__dict__.update(state)

    def _clear_episode(self) -> None:
        self.t: Optional[int] = None
        self.x: Optional[np.ndarray] = None
        self.plan: Optional[Plan] = None  # the fallback for the current step (a plan from (t, x))
        self.budget: Optional[float] = None
        self.fb_risk: Optional[float] = None
        self.reset_risk: Optional[float] = None
        self.reset_certificate: Optional[float] = None  # max(0, 1 − reset_risk), each step's info
        self.certified: Optional[bool] = None
        self.reset_status: Optional[ShieldStatus] = None
        self.reset_message = ""
        self.last_u: Optional[np.ndarray] = None
        self.chosen: Optional[Plan] = None
        self.chosen_risk: Optional[float] = None
        self.step_budget: Optional[float] = None

    # ------------------------------------------------------------------ construction from an env
    @classmethod
    def from_env(cls, env, **kwargs) -> "Shield":
        """The shield of ``env.unwrapped`` (its ``problem``, and its measurement model when the env
        observes through noise; subclasses read more)."""
        cls.check_measurements(env)
        mm = getattr(env.unwrapped, "measurement_model", None)
        if mm is not None:
            kwargs.setdefault("measurement", mm)
        return cls(env.unwrapped.problem, **kwargs)

    @classmethod
    def check_measurements(cls, env) -> None:
        """``ValueError`` when ``env`` observes through noise and this shield needs exact states."""
        if getattr(env.unwrapped, "measurement_model", None) is not None and not cls.supports_measurements:
            raise ValueError(
                f"method: the {cls.method} shield ({cls.__name__}) certifies from exact states, and this env "
                "observes through noise (observation_noise=); the chance-open shield certifies from the Kalman "
                "belief (open-loop plans; affine feedback on the innovations is not proved here)")

    def sync(self, env) -> None:
        """Read what the shield needs from the env besides its state (before reset/observe)."""

    def overlays(self, env, alpha: float = 1e-3, steps: int = 13):
        """Polygons (vertex arrays) to draw over the env's frame: none by default (the obstacle
        shield draws its keep-out sets at occupancy level ``alpha`` for ``steps`` steps)."""
        return None

    # ------------------------------------------------------------------ the hooks
    def synthesise(self, t: int, x) -> Tuple[Optional[Plan], str]:
        """A certified plan from x at time t (the method's max-safety plan), and a message."""
        raise NotImplementedError

    def project(self, t: int, x, u, budget: float, fallback: Plan) -> Tuple[SolveStatus, Optional[Plan]]:
        """A plan from (t, x) whose first input is closest to u among the plans the step LP
        admits for the budget (least risk among the closest; the proposal itself when it is
        admitted). The step LPs take the budget in their conservative units
        (:meth:`StepLP.relaxed_budget <safety_filters.shields.step_lp.StepLP.relaxed_budget>`)."""
        raise NotImplementedError

    def trivial_plan(self, t: int, x) -> Plan:
        """The plan used when the synthesis fails: the input box's centre at every step."""
        return OpenLoopPlan(np.tile(0.5 * (self.u_lo + self.u_hi), self.N - t), self.m, t)

    def data(self, t: int):
        """The compiled data of the remaining horizon from t."""
        return self.problem.compile().tail(t)

    def step_rows(self, t: int, plan: Plan):
        """The compiled rows (:class:`~safety_filters.shields.step_rows.StepRows`) of the plans
        of ``plan``'s family from time t, or None (then risks come from
        :meth:`Plan.exact_risk` and steps take the LP path)."""
        return None

    def _row_offset(self, rows, x) -> np.ndarray:
        """``rows.offset(x)``, kept while the rows and the state are the same objects (one
        matrix–vector product per step, however many candidates are checked)."""
        r0, x0, c0 = self._offsets
        if r0 is rows and x0 is x:
            return c0
        c = rows.offset(x)
        self._offsets = (rows, x, c)
        return c

    def risk(self, t: int, x, plan: Plan) -> float:
        """R_t(π; x), the exact Boole risk of a plan: its compiled rows' risk
        (:meth:`StepRows.risk <safety_filters.shields.step_rows.StepRows.risk>`) where the shield
        has them, else :meth:`Plan.exact_risk` (the same number, tested to 1e-12)."""
        rows = self.step_rows(t, plan)
        if rows is None:
            return float(plan.exact_risk(self.data(t), x, self.risk_model))
        return float(rows.risk(self._row_offset(rows, x), plan.free))

    def _uses_exact(self) -> bool:
        return self.step_solver == "exact" or (self.step_solver == "auto" and self.norm == "l2")

    def project_exact(self, t: int, x, u, budget: float, fallback: Plan):
        """(status, plan or None): the closest admissible first input to u by the exact-risk
        program on the compiled rows (:meth:`StepRows.project
        <safety_filters.shields.step_rows.StepRows.project>`), started at the fallback; None
        when the shield has no compiled rows. A candidate: the caller verifies its risk."""
        rows = self.step_rows(t, fallback)
        if rows is None:
            return "no-rows", None
        c = self._row_offset(rows, x)
        code, d = rows.project(c, u, budget, fallback.free, self.weights, self._box_scale2)
        return f"exact:{exact_status(code)}", fallback.with_free(d)

    def risk_blocks(self, t: int, x, plan: Plan):
        """The rows of :meth:`risk` as (margin, σ, tolerance) blocks (:meth:`Plan.risk_blocks`)."""
        return plan.risk_blocks(self.data(t), x)

    def shift(self, t: int, plan: Plan, x, u, x_next) -> Optional[Plan]:
        """The remainder of ``plan`` from t+1 (:meth:`Plan.shift`; the data of time t only for
        plans whose shift reads it, :attr:`Plan.shift_reads_data`)."""
        return plan.shift(self.data(t) if plan.shift_reads_data else None, x, u, x_next)

    def clip(self, plan: Plan) -> Plan:
        return plan.clip(self.u_lo, self.u_hi)

    def present_risk(self, t: int, x) -> float:
        """The risk of the rows of T_t at the reset (the state itself outside the tube): 0 for an
        exactly observed state (the env checks x_0 ∈ T_0); a belief shield's P{x_t ∉ T_t | y}."""
        return 0.0

    def refine(self, t: int, x, plan: Plan) -> Plan:
        """A candidate's free choices that do not change its inputs, made to lower its exact
        risk before it is verified (none by default; the obstacle shield re-linearises its
        avoidance rows about the candidate)."""
        return plan

    # ------------------------------------------------------------------ API
    def reset(self, x0, t: int = 0) -> Dict[str, Any]:
        """Certify a plan from x0 (at time ``t``, 0 for an episode); returns the reset ``info``."""
        t_start = time.perf_counter()
        x0 = self.check_state(x0)
        try:
            plan, msg = self.synthesise(t, x0)
        except Exception as exc:  # synthesis errors are reported, never silent
            plan, msg = None, f"synthesis raised {exc!r}"
        status = ShieldStatus.RESET
        if plan is None:
            plan, status = self.trivial_plan(t, x0), ShieldStatus.SYNTHESIS_FAILED
        plan = self.clip(plan)
        risk = self.risk(t, x0, plan)
        now = self.present_risk(t, x0)  # rows of T_t itself (0 for an exactly observed state)
        self._clear_episode()
        self.t, self.x, self.plan = t, x0, plan
        self.budget = self.fb_risk = risk
        self.certified = bool(status is ShieldStatus.RESET and 1.0 - (risk + now) >= self.alpha)
        if self.certified and self.reset_budget == "alpha":
            self.budget = max(risk, 1.0 - self.alpha - now)
        # b_0 counts T_t's rows too; the plans are chosen within the rest (self.budget)
        self.reset_risk = self.budget + now
        if status is ShieldStatus.RESET and not self.certified:
            status = ShieldStatus.UNCERTIFIED
        self.reset_status, self.reset_message = status, msg
        cert = self.reset_certificate = max(0.0, 1.0 - self.reset_risk)
        return {
            "shield/certificate": cert, "shield/reset_certificate": cert, "shield/budget": self.reset_risk,
            "shield/plan_risk": risk, "shield/certified": self.certified, "shield/status": status,
            "shield/message": msg, "shield/solve_ms": 1e3 * (time.perf_counter() - t_start),
            "shield/method": self.method, "shield/risk_model": self.risk_model.name,
        }

    def check_state(self, x) -> np.ndarray:
        """The state as (n,) float64 (a copy); ``ValueError`` on a wrong size or non-finite
        entries."""
        return finite_vector(x, self.problem.state_dim, "x")

    def check_proposal(self, u_rl) -> np.ndarray:
        """The proposal as (m,) float64; ``ValueError`` on NaN/inf, an overflowing integer or a
        wrong size, ``TypeError`` on complex or non-numeric input (:func:`as_real_array`)."""
        m = self.m
        if type(u_rl) is np.ndarray and u_rl.dtype.kind == "f" and u_rl.shape == (m,):  # the step path
            u = u_rl.astype(np.float64)  # a copy
            if not all(map(math.isfinite, u.tolist())):
                raise ValueError(f"action: expected finite numbers, got {u.tolist()!r}")
            return u
        u = as_real_array(u_rl, "action", "action")
        if u.size != self.m:
            raise ValueError(f"action: expected {self.m} number(s), got shape {np.shape(u_rl)}")
        u = u.reshape(self.m).copy()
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
        t_start = time.perf_counter()
        fb = self.plan
        rows = code = None
        if self._step_path and type(u_rl) is np.ndarray and u_rl.ndim == 1 and u_rl.dtype.char in "fd":
            # the step path: the candidates that need no solve in one compiled call
            # (StepRows.accept) — the same decisions and numbers as the general path below
            rows = self.step_rows(self.t, fb)
            if rows is not None:
                code, out = rows.accept(self._row_offset(rows, self.x), u_rl, fb.free, self.budget, self.match_tol)
                if code == 0 or code == 1:
                    return self._direct(fb, code, out, u_rl, t_start)
                if code == 2 and self._decides and rows.window == rows.n_d:
                    # the rest of the decision in one compiled call (StepRows.decide)
                    decided = self._decide(rows, fb, out, u_rl, t_start)
                    if decided is not None:
                        return decided
        if code == 2:  # a valid proposal, the fallback's input in U, the direct candidate above b_t: solve
            u_prop_raw = u_rl.astype(np.float64)
            u_prop = out[: self.m].copy()  # the proposal clipped to U
            up = u_prop.tolist()
            b_eff, fb_risk, exhausted, fb_first = self.budget, self.fb_risk, False, fb.free[: self.m].tolist()
            direct = (out[self.m:-1].copy(), float(out[-1]))  # its risk is above b_t: not evaluated again
        else:  # the general path (its checks raise on a bad proposal)
            u_prop_raw = self.check_proposal(u_rl)
            up = [lo if v < lo else (hi if v > hi else v) for v, lo, hi in zip(u_prop_raw.tolist(), self._lo_l, self._hi_l)]
            u_prop = np.array(up)
            fb, b_eff, fb_risk, exhausted, fb_first = self._fallback()
            rows = self.step_rows(self.t, fb) if not exhausted else None
            direct = None
        keep = self.override == "keep-slack" and fb_risk < b_eff and self.t < self.N - 1
        if (keep and rows is not None and not self._refines
                and rows.least_risk_bound(self._row_offset(rows, self.x), u_prop, fb.free) > b_eff):
            # no plan starting with the proposal fits b_t (proved by a lower bound of their least
            # risk, StepRows.least_risk_bound): an override, without the first projection
            chosen, status, risk, code = self._keep_slack(rows, u_prop, fb, fb_risk, up, fb_first, direct)
        else:
            if rows is not None:
                chosen, status, risk, code = self._choose_rows(rows, u_prop, fb, b_eff, fb_risk, up, fb_first, direct)
            else:
                chosen, status, risk, code = self._choose(u_prop, fb, b_eff, fb_risk, exhausted)
            if keep and status in _PROJECTIONS:
                # an override (no plan within b_t starts with the proposal): the closest input among
                # plans no riskier than the fallback, the slack kept for later (module docstring)
                chosen, status, risk, code = self._keep_slack(rows, u_prop, fb, fb_risk, up, fb_first, direct)
        if exhausted and status in _FALLBACKS:
            status = ShieldStatus.EXHAUSTED
        if chosen is fb and not exhausted:  # the fallback's own input (in U: its plan was clipped)
            ul = fb_first
        else:
            ul = [lo if v < lo else (hi if v > hi else v)
                  for v, lo, hi in zip(chosen.free[: self.m].tolist(), self._lo_l, self._hi_l)]
        if not all(map(math.isfinite, ul)):
            raise RuntimeError(f"shield: internal error, executed input {ul}")  # pragma: no cover
        u = np.array(ul)  # u_t (clipped: the plan that is verified is the plan that is executed)
        # an intervention: the shield changed the (box-clipped) proposal
        intervened = max(abs(a - b) for a, b in zip(ul, up)) > self.match_tol
        return self._taken(chosen, risk, u, b_eff, intervened, u_prop_raw, status, str(code), t_start)

    def _decide(self, rows, fb, cand, u_rl, t_start):
        """:meth:`filter`'s result, after :meth:`StepRows.accept
        <safety_filters.shields.step_rows.StepRows.accept>`'s code 2 (``cand``: its output), from
        one compiled call (:meth:`StepRows.decide
        <safety_filters.shields.step_rows.StepRows.decide>`) where the step problem is the whole
        plan: the solves and keep-slack choice of the path below, with the same numbers — or
        None where that call leaves the step to it (a segment search, an unsolvable budget,
        solver trouble)."""
        budget, fb_risk = self.budget, self.fb_risk
        keep = self.override == "keep-slack" and fb_risk < budget and self.t < self.N - 1
        if keep and not fb_risk > MIN_BUDGET:  # (the path below: no keep-slack solve to make)
            return None
        try:
            code, d, R, intervened, u = rows.decide(self._row_offset(rows, self.x), cand, fb.free, budget, fb_risk, keep,
                                                    self.weights, self._box_scale2, self.match_tol)
        except Exception:  # solver trouble: the path below (which has its fallbacks)
            return None
        if code == 7:  # the keep-slack solve's input was farther than the fallback's own
            chosen, risk, status = fb, fb_risk, ShieldStatus.PROJECTED
        elif code == 5 or code == 6:
            chosen, risk = fb.with_fresh_free(d), R  # (the kernel's own array, the plan's size)
            status = ShieldStatus.ACCEPTED if code == 5 else ShieldStatus.PROJECTED
        else:
            return None
        return self._taken(chosen, risk, u, budget, intervened, u_rl.astype(np.float64), status, "exact", t_start)

    def _keep_slack(self, rows, u_prop, fb, fb_risk, up, fb_first, direct):
        """(plan, status, exact risk, solver code) of an override with ``override="keep-slack"``:
        the closest input among plans no riskier than the fallback (steps 3–4 of the module
        docstring with the budget R_t(φ_t; x_t)) — or the fallback itself, when that solve
        finds nothing (reported with its status: e.g. ``fallback-infeasible`` where R_t(φ_t)
        is below MIN_BUDGET, ``fallback-verify`` where no step from φ_t lowers the risk) or its
        input is farther from the proposal than the fallback's own. (Spending even 1 % of the
        slack per override instead measured worse: obstacles chase 0.58 interventions per step
        against 0.40, CWH random 0.84 against 0.82.)"""
        if rows is not None:
            out = self._choose_rows(rows, u_prop, fb, fb_risk, fb_risk, up, fb_first, direct)
        else:
            out = self._choose(u_prop, fb, fb_risk, fb_risk, False)
        return self._kept(out, u_prop, fb, fb_risk, fb_first)

    def _kept(self, out, u_prop, fb, fb_risk, fb_first):
        """:meth:`_keep_slack`'s choice from the solve's (plan, status, risk, code) ``out``."""
        plan, status, risk, code = out
        if status in _FALLBACKS:
            return fb, status, fb_risk, code
        if plan is not fb:
            r = u_prop.tolist()
            u = [lo if v < lo else (hi if v > hi else v)
                 for v, lo, hi in zip(plan.free[: self.m].tolist(), self._lo_l, self._hi_l)]
            if self._distance(u, r) > self._distance(fb_first, r):
                return fb, ShieldStatus.PROJECTED, fb_risk, code
        return plan, status, risk, code

    def _distance(self, u, r) -> float:
        """The distance of the projections between two inputs given as lists (``norm``,
        ``weights``; L2 squared)."""
        w = self._weights_l
        if self.norm == "l2":
            return sum(wj * (a - b) ** 2 for wj, a, b in zip(w, u, r))
        v = [wj * abs(a - b) for wj, a, b in zip(w, u, r)]
        return max(v) if self.norm == "linf" else sum(v)

    def _taken(self, chosen, risk, u, budget, intervened, u_prop_raw, status, solver, t_start):
        """(u_t, the step's ``info`` entries) once the plan is chosen — the one place both of
        :meth:`filter`'s paths record the choice (for :meth:`observe`) and report it."""
        self.chosen, self.chosen_risk, self.last_u = chosen, risk, u
        self.step_budget = budget
        return u, {
            "shield/step_budget": budget, "shield/plan_risk": risk, "shield/slack": budget - risk,
            "shield/intervened": intervened,
            "shield/proposed_action": u_prop_raw, "shield/executed_action": u.copy(),
            "shield/status": status, "shield/solver": solver,
            "shield/solve_ms": 1e3 * (time.perf_counter() - t_start), "shield/certified": self.certified,
            "shield/reset_certificate": self.reset_certificate,
        }

    def _direct(self, fb, code, out, u_rl, t_start):
        """:meth:`filter`'s result for the candidates that need no solve (code 0/1 of
        :meth:`StepRows.accept <safety_filters.shields.step_rows.StepRows.accept>`): the fallback's
        own input, or the proposal followed by the fallback's remainder, whose exact risk fits
        the budget — the same decisions, numbers and ``info`` as the general path."""
        m = self.m
        if code == 0:  # the fallback's own input (FOLLOWS_PLAN)
            chosen, risk, status, solver = fb, self.fb_risk, ShieldStatus.FOLLOWS_PLAN, ""
            u = np.array(fb.free[:m])
        else:  # the proposal with the fallback's remainder, verified: R ≤ b_t (ACCEPTED)
            risk = float(out[-1])
            chosen = fb.with_fresh_free(out[m:-1])  # (the kernel wrote it: the plan's size, float64)
            status, solver = ShieldStatus.ACCEPTED, "exact"
            u = out[:m].copy()
        # not an intervention: the box-clipped proposal is what is executed (within match_tol)
        return self._taken(chosen, risk, u, self.budget, False, u_rl.astype(np.float64), status, solver, t_start)

    def _fallback(self):
        """(fallback plan, step budget, its risk, exhausted, its first input as a list).

        Only feedback plans can have a first input outside U: the previous plan's input row at
        this time was violated, an event already counted as a failure (a resolved row of b_t,
        which is then ≥ 1: certificate 0). The fallback is clipped and its exact risk is the
        step budget."""
        fb = self.plan
        first = fb.free[: self.m].tolist()
        if all(lo <= v <= hi for v, lo, hi in zip(first, self._lo_l, self._hi_l)):
            return fb, self.budget, self.fb_risk, False, first
        fb = self.clip(fb)
        r = self.risk(self.t, self.x, fb)
        return fb, r, r, True, fb.free[: self.m].tolist()

    def _choose_rows(self, rows, u_prop, fb, budget, fb_risk, up=None, fb_first=None, direct=None):
        """:meth:`_choose` for shields with compiled rows (the step path): the same candidates
        in the same order — the fallback's own input, the proposal followed by the
        fallback's remainder, the exact-risk projection — in one compiled call
        (:meth:`StepRows.step <safety_filters.shields.step_rows.StepRows.step>`), each checked by
        its exact risk before any plan object is made. With ``step_solver="lp"`` the
        projection is the LP's (:meth:`_choose`). ``direct``: the direct candidate's (d, R) when
        the step path found R above the budget (not evaluated again)."""
        m = self.m
        d_fb = fb.free
        up = u_prop.tolist() if up is None else up
        fb_first = d_fb[:m].tolist() if fb_first is None else fb_first
        if max(abs(a - b) for a, b in zip(up, fb_first)) <= self.match_tol:
            return fb, ShieldStatus.FOLLOWS_PLAN, fb_risk, ""
        c = self._row_offset(rows, self.x)
        exact = self._exact
        refines = self._refines
        if refines:  # the direct candidate with its own free choices (e.g. re-linearised rows)
            d = d_fb.copy()
            d[:m] = u_prop
            cand, R = self._refined(fb.with_free(d, owned=True), rows.risk(c, d))
            if R <= budget:
                return cand, ShieldStatus.ACCEPTED, R, "exact"
        try:
            code, d, R = rows.step(c, u_prop, d_fb, budget, self.weights, self._box_scale2, exact, direct)
        except Exception:  # solver trouble: the LP path (every candidate verified there too)
            return self._choose(u_prop, fb, budget, fb_risk, False, lp_only=True)
        return self._step_outcome(code, d, R, u_prop, fb, budget, fb_risk, up)

    def _step_outcome(self, code, d, R, u_prop, fb, budget, fb_risk, up):
        """(plan, status, exact risk, solver code) of a compiled step's (code, d, R(d))
        (:meth:`StepRows.step <safety_filters.shields.step_rows.StepRows.step>`'s codes): the
        verified candidate as a plan, the segment toward it (code 3), the LP path where nothing
        was solved (code 0)."""
        m = self.m
        refines = self._refines
        if code == 1:
            return fb.with_free(d, owned=True), ShieldStatus.ACCEPTED, R, "exact"
        if code == 0:  # not solved: the LP path (or, with a budget below MIN_BUDGET, the segment)
            if self._exact and budget <= MIN_BUDGET:
                blend = self._blend(self.t, self.x, fb, (fb.with_free(d, owned=True), R), budget, fb_risk)
                if blend is not None:
                    return blend[0], ShieldStatus.PROJECTED_BLEND, blend[1], "segment"
                return fb, ShieldStatus.FALLBACK_INFEASIBLE, fb_risk, "no budget"
            return self._choose(u_prop, fb, budget, fb_risk, False, lp_only=True)
        if code == 2:
            same = max(abs(a - b) for a, b in zip(d[:m].tolist(), up)) <= self.match_tol
            plan = fb.with_free(d, owned=True)
            if refines:
                plan, R = self._refined(plan, R)
            return plan, ShieldStatus.ACCEPTED if same else ShieldStatus.PROJECTED, R, "exact"
        blend = self._blend(self.t, self.x, fb, (fb.with_free(d, owned=True), R), budget, fb_risk)
        if blend is not None:
            return blend[0], ShieldStatus.PROJECTED_BLEND, blend[1], "exact"
        return fb, ShieldStatus.FALLBACK_VERIFY, fb_risk, "exact"

    def _refined(self, plan, risk):
        """(plan, its risk) after :meth:`refine` when that lowers the exact risk, else as given."""
        ref = self.refine(self.t, self.x, plan)
        if ref is plan:
            return plan, risk
        r = self.risk(self.t, self.x, ref)
        return (ref, r) if r < risk else (plan, risk)

    def _choose(self, u_prop, fb, budget, fb_risk, exhausted, lp_only: bool = False):
        """(plan, status, exact risk, solver code): cheapest admissible candidate first
        (``lp_only``: the projection by the LP even where the exact solver would be used)."""
        t, x = self.t, self.x
        direct = None  # (plan, exact risk) of the proposal followed by the fallback's remainder
        if not exhausted:
            if np.max(np.abs(u_prop - fb.first_input())) <= self.match_tol:
                return fb, ShieldStatus.FOLLOWS_PLAN, fb_risk, ""
            # the proposal followed by the fallback's remainder: exact risk, no LP
            cand = self.refine(t, x, self.clip(fb.with_first(u_prop)))
            direct = (cand, self.risk(t, x, cand))
            if direct[1] <= budget:
                return cand, ShieldStatus.ACCEPTED, direct[1], "exact"
        # the closest admissible first input (distance 0 when the proposal is admissible),
        # least risk among the closest: the exact-risk program, else one LP
        if not lp_only and self._uses_exact() and self.step_rows(t, fb) is not None:
            code, plan = self._safe(self.project_exact, t, x, u_prop, budget, fb)
            if plan is not None:
                out = self._verified(t, x, fb, u_prop, plan, code, budget, fb_risk)
                if out is not None:
                    return out
                return fb, ShieldStatus.FALLBACK_VERIFY, fb_risk, code
        code, plan = self._safe(self.project, t, x, u_prop, budget, fb)
        if plan is not None:
            out = self._verified(t, x, fb, u_prop, plan, code, budget, fb_risk)
            if out is not None:
                return out
            status = ShieldStatus.FALLBACK_VERIFY
        else:  # no LP plan: the segment toward the direct candidate still gives authority
            status = ShieldStatus.FALLBACK_INFEASIBLE if code is SolveStatus.INFEASIBLE else ShieldStatus.FALLBACK_SOLVER
            if direct is not None:
                blend = self._blend(t, x, fb, direct, budget, fb_risk)
                if blend is not None:
                    return blend[0], ShieldStatus.PROJECTED_BLEND, blend[1], code
        return fb, status, fb_risk, code

    def _verified(self, t, x, fb, u_prop, plan, code, budget, fb_risk):
        """The solver's candidate, clipped, refined and verified by its exact risk — accepted,
        projected, or (when it fails the check) the largest verified step toward it on the
        segment from the fallback; None when nothing was verified."""
        plan = self.refine(t, x, self.clip(plan))
        risk = self.risk(t, x, plan)
        if risk <= budget:
            same = np.max(np.abs(plan.first_input() - u_prop)) <= self.match_tol
            return plan, (ShieldStatus.ACCEPTED if same else ShieldStatus.PROJECTED), risk, code
        blend = self._blend(t, x, fb, (plan, risk), budget, fb_risk)
        if blend is not None:
            return blend[0], ShieldStatus.PROJECTED_BLEND, blend[1], code
        return None

    def _blend(self, t, x, fb, target, budget, fb_risk):
        """(plan, exact risk) of (1 − θ)·fb + θ·cand with the largest verified θ ∈ (0, 1)
        found by :data:`BLEND_STEPS` Illinois (regula falsi) steps on f(θ) = R_t − b (fb is
        admissible: f(0) ≤ 0; ``target`` = (cand, its exact risk) with f(1) > 0), or None
        when no θ > 0 was verified.

        The plans' margins are affine in their free parts and their σ's are shared, so along
        the segment every row's margin is (1 − θ)·m_fb + θ·m_cand (:meth:`risk_blocks`): the
        search evaluates R_t on those rows without building plans; the plan it returns is
        built and verified by :meth:`risk` like every other candidate (a θ whose plan fails by
        round-off gives way to the next smaller one the search kept)."""
        cand, _ = target
        end = fb.blend(cand, 1.0)  # cand with fb's fixed parts (gain, linearisation normals)
        seg = self._segment(self.risk_blocks(t, x, fb), self.risk_blocks(t, x, end))
        lo, f_lo = 0.0, float(fb_risk) - budget
        hi, f_hi = 1.0, seg(1.0) - budget
        # the segment's end may fit where the candidate's own risk did not (round-off, or a
        # candidate whose fixed parts differ from fb's): then θ = 1 is the first to verify
        kept, side = ([1.0] if f_hi <= 0.0 else []), 0
        for _ in range(BLEND_STEPS):
            if not (f_hi > 0.0 >= f_lo):
                break
            theta = (lo * f_hi - hi * f_lo) / (f_hi - f_lo)
            theta = min(max(theta, lo + 1e-3 * (hi - lo)), hi - 1e-3 * (hi - lo))
            r = seg(theta)
            if r <= budget:
                lo, f_lo = theta, r - budget
                kept.append(theta)
                if side == -1:  # the same end kept twice: halve the other's value (Illinois)
                    f_hi *= 0.5
                side = -1
            else:
                hi, f_hi = theta, r - budget
                if side == 1:
                    f_lo *= 0.5
                side = 1
        for theta in reversed(kept):  # largest first; the exact check decides
            plan = self.clip(fb.blend(cand, theta))
            r = self.risk(t, x, plan)
            if r <= budget:
                return plan, r
        return None

    def _segment(self, blocks_a, blocks_b):
        """θ ↦ R_t on the rows (1 − θ)·a + θ·b (same σ's): the exact tails of
        :func:`~safety_filters.reach.chance.gaussian_tail` (or the risk model's bounds,
        :func:`~safety_filters.reach.chance.tail_risk`), block by block."""
        model = self.risk_model
        parts = []
        for (ma, sa, tol), (mb, sb, _) in zip(blocks_a, blocks_b):
            if ma.shape != mb.shape or not np.array_equal(sa, sb):
                raise ValueError("blend: the plans' rows differ (a segment needs one gain and one set of rows)")
            if ma.size:
                parts.append((ma, mb - ma, sa, tol))

        def risk(theta: float) -> float:
            return float(sum(np.sum(tail_risk(ma + theta * dm, sa, tol, model)) for ma, dm, sa, tol in parts))

        return risk

    @staticmethod
    def _safe(fn, *args):
        try:
            return fn(*args)
        except Exception as exc:  # solver trouble -> fallback, reported in the status
            return f"error: {exc!r}", None

    def observe(self, x_next) -> Dict[str, Any]:
        """Advance to t+1 with the observed state; returns the budget entries for x_{t+1}."""
        if self.chosen is None:
            raise RuntimeError("shield: call filter() before observe()")
        t_start = time.perf_counter()
        t1 = self.t + 1
        slack = self.step_budget - self.chosen_risk  # >= 0 exactly: R_t(π_t) <= b_t is checked
        fast = (self._step_path and t1 < self.N and type(x_next) is np.ndarray and x_next.ndim == 1
                and x_next.dtype.char in "fd" and not self.chosen.shift_reads_data)
        if fast:  # open loop: the remainder does not read x_{t+1}; check, copy, offset and risk in one call
            plan = self.chosen.shift()  # (= self.shift(...): the step path's shift is Shield.shift)
            rows = self.step_rows(t1, plan)
            fast = rows is not None
        if fast:
            x_new, c, risk = rows.observe(x_next, plan.free)
            if risk != risk:  # a wrong size or a non-finite entry: check_state says which
                self.check_state(x_next)
                raise RuntimeError("shield: internal error, the observed state's risk is NaN")  # pragma: no cover
            x_next = x_new
            self._offsets = (rows, x_next, c)
            self.plan, self.fb_risk = plan, float(risk)
        else:
            x_next = self.check_state(x_next)
            if t1 >= self.N:
                self.plan, self.fb_risk = self.chosen, 0.0
            else:
                self.plan = self.shift(self.t, self.chosen, self.x, self.last_u, x_next)
                self.fb_risk = self.risk(t1, x_next, self.plan)
        # carry the slack: b_{t+1} = b_t − R_t(π_t; x_t) + R_{t+1}(shift(π_t); x_{t+1})
        self.budget = slack + self.fb_risk
        self.t, self.x = t1, x_next
        self.chosen = None
        return {
            "shield/budget": self.budget,
            # a lower bound, given everything seen so far, of P{the rest of the episode stays in
            # the tube}: 1 − b_{t+1} (1 at the horizon: no rows are left)
            "shield/certificate": 1.0 if t1 >= self.N else max(0.0, 1.0 - self.budget),
            "shield/observe_ms": 1e3 * (time.perf_counter() - t_start),
        }

    def certify_action(self, state, action, t: Optional[int] = None):
        """One-shot filter (safe-control-gym style): the input the shield would execute for
        ``action`` at ``state`` and its certificate, without touching the running episode.

        A plan is synthesised from ``state`` at time ``t`` (default: the episode's current
        time, 0 outside an episode) with budget b = its own risk (``reset_budget="plan"``) or
        1 − alpha (``"alpha"``, when certified); the proposal is then filtered as in a step.
        Returns ``(u, info)`` with ``info["shield/certificate"]`` = 1 − (exact risk of the chosen
        plan) and the step's entries."""
        saved = {k: getattr(self, k) for k in ("t", "x", "plan", "budget", "fb_risk", "reset_risk", "reset_certificate",
                                               "certified", "reset_status", "reset_message", "last_u", "chosen",
                                               "chosen_risk", "step_budget")}
        t = (self.t if self.t is not None and self.t < self.N else 0) if t is None else int(t)
        try:
            rinfo = self.reset(state, t)
            u, info = self.filter(action)
        finally:
            self.__dict__.update(saved)
        info = dict(info)
        info["shield/certificate"] = max(0.0, 1.0 - info["shield/plan_risk"])
        info["shield/reset_certificate"] = rinfo["shield/reset_certificate"]
        info["shield/certified"] = rinfo["shield/certified"]
        return u, info
