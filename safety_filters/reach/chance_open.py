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
faster re-solves on Dubins) — and handed to HiGHS once; the model is
cached (weakly, per problem). A new x0 changes only the upper bounds of the L tube rows, and
HiGHS re-solves from the previous optimal basis (dual simplex warm start).
"""

from __future__ import annotations

import threading
import time
import weakref
from typing import Optional

import numpy as np

from sreach_gym.models import AffineController
from sreach_gym.models.validation import as_vector

from .chance import ChanceOpenLP, boole_risk, chance_data
from .result import PointResult, Status

__all__ = ["solve", "ChanceOpenModel", "get_model", "clear_cache"]

_OPTIONS = ("time_limit", "verbose")


class ChanceOpenModel:
    """A cached HiGHS model of (5.15) for one problem and PWA accuracy.

    Attributes
    ----------
    builder : ChanceOpenLP
    highs : highspy.Highs
    n_solves : int
        Number of solves done with this model (a value > 0 before a call is a cache hit).
    build_time : float
        Seconds spent assembling the LP and passing it to HiGHS.
    """

    def __init__(self, problem, pwa_accuracy: float, form: str = "lambda"):
        t0 = time.perf_counter()
        self.builder = ChanceOpenLP(problem, pwa_accuracy, form=form)
        self.highs = self.builder.to_highs(x0=np.zeros(problem.state_dim))
        self.lock = threading.Lock()
        self.n_solves = 0
        self.build_time = time.perf_counter() - t0
        self._rows = np.arange(self.builder.rows_tube.start, self.builder.rows_tube.stop, dtype=np.int32)
        self._lower = np.full(self._rows.size, -np.inf)

    def solve(self, x0, time_limit: Optional[float] = None):
        """Set the tube-row bounds for ``x0``, run HiGHS; return (status, x, info dict)."""
        import highspy

        h = self.highs
        upper = self.builder.tube_row_upper(x0)
        with self.lock:
            h.changeRowsBounds(self._rows.size, self._rows, self._lower, upper)
            if time_limit is not None:
                h.setOptionValue("time_limit", float(time_limit))
            h.run()
            st = h.getModelStatus()
            if st not in (highspy.HighsModelStatus.kOptimal, highspy.HighsModelStatus.kInfeasible):
                # numerical trouble after many warm starts: retry once from scratch
                h.clearSolver()
                h.run()
                st = h.getModelStatus()
            info = h.getInfo()
            out = {
                "simplex_iterations": int(info.simplex_iteration_count),
                "highs_status": h.modelStatusToString(st),
            }
            self.n_solves += 1
            if st == highspy.HighsModelStatus.kOptimal:
                x = np.array(h.getSolution().col_value, dtype=float)
                out["objective"] = float(info.objective_function_value)
                return "optimal", x, out
            if st in (highspy.HighsModelStatus.kInfeasible, highspy.HighsModelStatus.kUnboundedOrInfeasible):
                h.clearSolver()  # do not warm-start the next x0 from an infeasible basis
                return "infeasible", None, out
            h.clearSolver()
            return "failed", None, out


_MODELS: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()
_MODELS_LOCK = threading.Lock()


def get_model(problem, pwa_accuracy: float = 1e-3):
    """(model, cache_hit): the cached :class:`ChanceOpenModel` of ``problem``."""
    key = (float(pwa_accuracy),)
    with _MODELS_LOCK:
        per = _MODELS.get(problem)
        if per is None:
            per = _MODELS[problem] = {}
        model = per.get(key)
    if model is not None:
        return model, True
    model = ChanceOpenModel(problem, pwa_accuracy)
    with _MODELS_LOCK:
        per[key] = model
    return model, False


def clear_cache(problem=None) -> None:
    """Drop cached chance-open models (of one problem, or all)."""
    with _MODELS_LOCK:
        if problem is None:
            _MODELS.clear()
        else:
            _MODELS.pop(problem, None)


def _failure(problem, x0, status, message, t0, extra):
    return PointResult(
        probability=0.0,
        is_lower_bound=True,
        controller=None,
        status=status,
        solve_time=time.perf_counter() - t0,
        method="chance-open",
        x0=x0,
        problem=problem,
        message=message,
        extra=extra,
    )


def solve(problem, x0, pwa_accuracy: float = 1e-3, **opts) -> PointResult:
    r"""Chance-open point synthesis: the LP (5.15) solved with HiGHS.

    Parameters
    ----------
    problem : ReachProblem
        Gaussian disturbance required (any disturbance matrix F; W enters through E).
    x0 : (n,) array
        Initial state.
    pwa_accuracy : float
        Over-approximation error η of Φ⁻¹(1 − ·) (Alg. 5); default 1e-3.
    **opts
        ``time_limit`` (seconds, HiGHS), ``verbose`` (ignored; kept for API symmetry).

    Returns
    -------
    PointResult
        ``probability`` = 1 − Σ_i δ_i(U*), the LP bound of the returned U*, recomputed a
        posteriori (:meth:`ChanceOpenLP.certificate`; equals 1 − Σδ* up to solver
        tolerance), a true lower bound of P{X ∈ tube} by (5.7) and (5.2); ``controller`` =
        the open loop U* (M = 0); ``risk_allocation`` = those δ_i. ``extra``:
        ``lp_bound`` (1 − the LP objective), ``boole_exact`` (1 − Σ exact Gaussian tails of
        U*, ≥ the bound), ``cache_hit``, ``build_time``, ``simplex_iterations``,
        ``n_pwa_pieces``, ``delta_lb``. An infeasible LP (some row cannot be met with risk
        ≤ 0.5) gives status ``infeasible`` and probability 0 (SReachTools: −1 → 0); solver
        errors give ``solver-failed`` and probability 0 — never an exception from the solver.
    """
    t0 = time.perf_counter()
    unknown = sorted(set(opts) - set(_OPTIONS))
    if unknown:
        raise ValueError(f"options: unknown option(s) {unknown} for chance-open (known: pwa_accuracy, {', '.join(_OPTIONS)})")
    x0 = as_vector(x0, "x0", dim=problem.state_dim)
    try:
        pwa_accuracy = float(pwa_accuracy)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"pwa_accuracy: expected a positive number, got {pwa_accuracy!r}") from exc
    if not (np.isfinite(pwa_accuracy) and 0 < pwa_accuracy < 1):
        raise ValueError(f"pwa_accuracy: expected a number in (0, 1), got {pwa_accuracy!r}")
    if not problem.tube.contains_initial(x0):
        return _failure(problem, x0, Status.OUTSIDE_INITIAL_SET,
                        "x0 is not in T_0, so the tube is violated at k = 0", t0, {})
    chance_data(problem)  # validates the disturbance (Gaussian) with a clear error
    time_limit = opts.get("time_limit")
    extra = {}
    try:
        model, hit = get_model(problem, pwa_accuracy)
        extra.update(cache_hit=hit, build_time=0.0 if hit else model.build_time,
                     n_pwa_pieces=model.builder.pwa.n_pieces, delta_lb=model.builder.pwa.delta_lb)
        status, x, info = model.solve(x0, time_limit)
        extra.update(info)
    except Exception as exc:  # never let a solver error escape
        return _failure(problem, x0, Status.SOLVER_FAILED, f"HiGHS failed: {exc!r}", t0, extra)
    if status == "infeasible":
        return _failure(
            problem, x0, Status.INFEASIBLE,
            "the LP (5.15) is infeasible: some tube row cannot be satisfied with risk <= 0.5 "
            "by any admissible open-loop input", t0, extra)
    if status != "optimal":
        return _failure(problem, x0, Status.SOLVER_FAILED,
                        f"HiGHS stopped with status {info.get('highs_status')}", t0, extra)
    builder = model.builder
    U = builder.unpack(x)["U"]
    data = builder.data
    if data.input_box is not None and U.size:
        # basic variables may sit 1e-9 outside their bounds: clip, then certify what is returned
        U = np.clip(U, np.tile(data.input_box[0], data.N), np.tile(data.input_box[1], data.N))
    bound, risk = builder.certificate(x0, U)
    exact = boole_risk(problem, x0, U)
    extra.update(lp_bound=1.0 - info["objective"], boole_exact=exact.certificate)
    controller = (AffineController.open_loop(U, data.m, data.p) if data.m
                  else AffineController(None, np.zeros(0), 0, data.p))
    return PointResult(
        probability=bound,
        is_lower_bound=True,
        controller=controller,
        status=Status.OPTIMAL,
        solve_time=time.perf_counter() - t0,
        method="chance-open",
        x0=x0,
        problem=problem,
        risk_allocation=risk,
        message=("LP (5.15) solved by HiGHS" if info["objective"] <= 1 else
                 f"LP (5.15) solved by HiGHS; the Boole bound is trivial (optimal risk sum "
                 f"{info['objective']:.3g} > 1)"),
        extra=extra,
    )
