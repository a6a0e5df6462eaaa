r"""``chance-open``: open-loop controller synthesis by risk allocation, the LP (5.15).

.. math::

    \min_{U,\,\delta,\,z}\ \sum_i \delta_i \quad\text{s.t.}\quad
    g_i^\top(\mu_X^{x_0} + H U) + \sigma_i z_i \le h_i,\quad
    z_i \ge m_j \delta_i + c_j\ \ \forall j,\quad
    \delta_{lb} \le \delta_i \le 0.5,\quad P U \le q,

with μ_X^{x0} = Ā x0 + E μ_W, σ_i = ‖(E S_W)ᵀ g_i‖ and (m_j, c_j) the chords of Alg. 5. By
Boole's inequality (5.7) and ℓ⁺ ≥ Φ⁻¹(1 − ·) (5.2), 1 − Σδ* lower-bounds P{X ∈ tube} for the
returned open-loop U* (5.16).

Speed: the LP is assembled once per (problem, options) by
:class:`~safety_filters.reach.chance.ChanceOpenLP` — in its exact "λ" form, where the PWA
epigraph is the convex hull of the knots of ℓ⁺ (L + L_r rows instead of L + N_Φ L_r; 2×
faster re-solves on Dubins) — and handed to HiGHS once; the model is kept with the problem's
compiled data (:meth:`ProblemData.memo <sreach_gym.models.ProblemData.memo>`). A new x0
changes only the upper bounds of the L tube rows, and HiGHS re-solves from the previous
optimal basis (dual simplex warm start).
"""

from __future__ import annotations

import time
from typing import Optional

import numpy as np

from sreach_gym.models import AffineController
from sreach_gym.models.highs import SolveStatus, check_time_limit
from sreach_gym.models.validation import as_vector, check_probability

from .chance import ChanceOpenLP, as_data, boole_risk, open_loop_risk_lower_bound
from .risk_models import GAUSSIAN, resolve_risk_model
from .result import PointResult, Status, outside_initial_set

__all__ = ["solve", "ChanceOpenModel", "get_model", "clear_cache", "check_pwa_accuracy", "reference_state"]

METHOD = "chance-open"


def check_pwa_accuracy(value, name: str = "pwa_accuracy") -> float:
    """η of Alg. 5 as a float in (0, 1)."""
    return check_probability(value, name)


class ChanceOpenModel:
    """A HiGHS model of (5.15) for one problem and PWA accuracy, re-solved per x0.

    Attributes
    ----------
    builder : ChanceOpenLP
    lp : sreach_gym.models.highs.LPModel
    n_solves : int
    build_time : float
        Seconds spent assembling the LP and passing it to HiGHS.
    """

    def __init__(self, problem, pwa_accuracy: float, form: str = "lambda", time_limit: Optional[float] = None,
                 risk_model=None):
        t0 = time.perf_counter()
        self.builder = ChanceOpenLP(problem, pwa_accuracy, form=form, risk_model=risk_model)
        self.lp = self.builder.model(time_limit=time_limit)
        self._rows = np.arange(self.builder.rows_tube.start, self.builder.rows_tube.stop)
        # every solve starts from the optimal basis at a reference state (the Chebyshev centre
        # of T_0): results do not depend on which x0 were solved before (reproducibility)
        self.lp.set_row_bounds(self._rows, -np.inf, self.builder.tube_row_upper(reference_state(problem)))
        self.lp.set_reference()
        self.build_time = time.perf_counter() - t0

    @property
    def n_solves(self) -> int:
        return self.lp.n_solves

    def solve(self, x0, time_limit: Optional[float] = None):
        """Set the tube-row bounds for ``x0`` and run HiGHS; returns an ``LPSolution``."""
        with self.lp.lock:
            self.lp.set_row_bounds(self._rows, -np.inf, self.builder.tube_row_upper(x0))
            return self.lp.solve(time_limit)


def reference_state(problem) -> np.ndarray:
    """A fixed state of T_0 (its Chebyshev centre; the origin if that fails)."""
    data = as_data(problem)
    try:
        c = data.problem.tube[0].chebyshev_center()[0]
        if c is not None and np.all(np.isfinite(c)):
            return np.asarray(c, dtype=float)
    except Exception:  # pragma: no cover - unbounded or degenerate T_0
        pass
    return np.zeros(data.n)


def get_model(problem, pwa_accuracy: float = 1e-3, form: str = "lambda", time_limit: Optional[float] = None,
              risk_model=None):
    """(model, cache_hit): the :class:`ChanceOpenModel` kept with ``problem.compile()``
    (``time_limit`` bounds its reference solve when it is built), one per risk model."""
    data = as_data(problem)
    model = GAUSSIAN if risk_model is None else risk_model
    key = ("chance-open-model", float(pwa_accuracy), form) + (() if model is GAUSSIAN else (model.name,))
    hit = data.has(key)
    return data.memo(key, lambda: ChanceOpenModel(data, pwa_accuracy, form, time_limit, model)), hit


def clear_cache(problem) -> None:
    """Drop the chance-open models kept with ``problem`` (they are rebuilt on next use)."""
    as_data(problem).forget("chance-open-model")


def solve(problem, x0, *, pwa_accuracy: float = 1e-3, time_limit: Optional[float] = None,
          risk_model=None, rng=None, verbose: bool = False) -> PointResult:
    r"""Chance-open point synthesis: the LP (5.15) solved with HiGHS.

    Parameters
    ----------
    problem : ReachProblem
        A disturbance with a finite covariance (any disturbance matrix F; W enters through E).
        Gaussian: the certificate is the Gaussian one. Any other law: a distribution-free
        risk model (below).
    x0 : (n,) array
        Initial state.
    pwa_accuracy : float
        Over-approximation error η of Φ⁻¹(1 − ·) (Alg. 5); default 1e-3.
    risk_model : {"gaussian", "moment", "unimodal"}, optional
        The bound on each row's tail (:mod:`~safety_filters.reach.risk_models`): default the
        tightest valid one for the disturbance (Gaussian for a Gaussian, unimodal
        (Vysochanskij–Petunin) when every linear functional of the law is unimodal, moment
        (Cantelli) otherwise). The LP (5.15) then uses that model's quantile T⁻¹(δ) in place
        of Φ⁻¹(1 − δ); ``"gaussian"`` on a non-Gaussian law warns
        (:class:`~safety_filters.reach.risk_models.ModelMismatchWarning`).
    time_limit : float, optional
        Seconds for HiGHS (default :data:`~sreach_gym.models.highs.DEFAULT_TIME_LIMIT`);
        reaching it gives status ``time-limit`` and probability 0.
    rng, verbose
        Unused (a deterministic LP); accepted like every method (``sreach_point``).

    Returns
    -------
    PointResult
        ``probability`` = 1 − Σ_i δ_i(U*), the LP bound of the returned U*, recomputed a
        posteriori (:meth:`ChanceOpenLP.certificate`; equals 1 − Σδ* up to solver
        tolerance), a true lower bound of P{X ∈ tube} by (5.7) and (5.2); ``controller`` =
        the open loop U* (M = 0); ``risk_allocation`` = those δ_i. ``extra``:
        ``lp_bound`` (1 − the LP objective), ``boole_exact`` (1 − Σ exact Gaussian tails of
        U*, ≥ the bound), ``cache_hit``, ``build_time``, ``simplex_iterations``,
        ``n_pwa_pieces``, ``delta_lb``, ``risk_model`` (its name). An infeasible LP (some row cannot be met with risk
        ≤ 0.5) gives status ``infeasible`` and probability 0 (SReachTools: −1 → 0); solver
        errors give ``solver-failed`` and probability 0 — never an exception from the solver.
    """
    t0 = time.perf_counter()
    x0 = as_vector(x0, "x0", dim=problem.state_dim)
    pwa_accuracy = check_pwa_accuracy(pwa_accuracy)
    time_limit = check_time_limit(time_limit)
    data = as_data(problem)
    rmodel = resolve_risk_model(data.problem.system.disturbance, risk_model, what=METHOD)
    out = outside_initial_set(METHOD, problem, x0, t0)
    if out is not None:
        return out
    extra = {"risk_model": rmodel.name}
    lower = open_loop_risk_lower_bound(data, x0, rmodel)
    if lower > 1.0:  # every open-loop U has a Boole risk sum > 1: certificate 0, no LP needed
        mid = 0.5 * (data.input_lower + data.input_upper)
        U = np.where(np.isfinite(mid), mid, 0.0)
        ctrl = AffineController.open_loop(U, data.m, data.p) if data.m else AffineController(None, np.zeros(0), 0, data.p)
        return PointResult.solved(
            METHOD, problem, x0, 0.0, ctrl, t0, is_lower_bound=True,
            extra={**extra, "risk_lower_bound": lower, "boole_exact": boole_risk(data, x0, U, risk_model=rmodel).certificate},
            message=f"the Boole bound is trivial for every open-loop input: the risks of the tube rows sum "
                    f"to at least {lower:.3g} > 1 (paired faces / best margins), so (5.15) is not solved")
    try:
        model, hit = get_model(data, pwa_accuracy, time_limit=time_limit, risk_model=rmodel)
        extra.update(cache_hit=hit, build_time=0.0 if hit else model.build_time,
                     n_pwa_pieces=model.builder.pwa.n_pieces, delta_lb=model.builder.pwa.delta_lb)
        sol = model.solve(x0, time_limit)
        extra.update(sol.info)
    except Exception as exc:  # never let a solver error escape
        return PointResult.failed(METHOD, problem, x0, Status.SOLVER_FAILED, f"HiGHS failed: {exc!r}", t0,
                                  extra=extra)
    if sol.status is SolveStatus.INFEASIBLE:
        return PointResult.failed(
            METHOD, problem, x0, Status.INFEASIBLE,
            "the LP (5.15) is infeasible: some tube row cannot be satisfied with risk <= 0.5 by any "
            "admissible open-loop input", t0, extra=extra)
    if sol.status is not SolveStatus.OPTIMAL:
        status = Status.TIME_LIMIT if sol.status is SolveStatus.TIME_LIMIT else Status.SOLVER_FAILED
        return PointResult.failed(METHOD, problem, x0, status,
                                  f"HiGHS stopped with status {sol.info.get('highs_status')}", t0, extra=extra)
    builder = model.builder
    # basic variables may sit 1e-9 outside their bounds: clip, then certify what is returned
    U = np.clip(builder.unpack(sol.x)["U"], data.input_lower, data.input_upper)
    bound, risk = builder.certificate(x0, U)
    extra.update(lp_bound=1.0 - sol.objective, boole_exact=boole_risk(data, x0, U, risk_model=rmodel).certificate,
                 objective=sol.objective)
    controller = (AffineController.open_loop(U, data.m, data.p) if data.m
                  else AffineController(None, np.zeros(0), 0, data.p))
    message = ("LP (5.15) solved by HiGHS" if sol.objective <= 1 else
               f"LP (5.15) solved by HiGHS; the Boole bound is trivial (optimal risk sum {sol.objective:.3g} > 1)")
    return PointResult.solved(METHOD, problem, x0, bound, controller, t0, is_lower_bound=True,
                              risk_allocation=risk, message=message, extra=extra)
