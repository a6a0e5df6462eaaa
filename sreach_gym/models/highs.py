"""HiGHS glue shared by every LP/MILP in the project (polytope support functions, the chance
LPs, particle MILPs, set ray shooting, shields): a silent instance, one way to pass a model,
one run-and-retry, one status vocabulary and a finite default time limit.

>>> model = LPModel(A, cost, col_lower, col_upper, row_lower, row_upper)
>>> sol = model.solve()              # LPSolution(status=SolveStatus.OPTIMAL, x=..., ...)
>>> model.set_row_bounds(rows, lower, upper); sol = model.solve()   # warm-started re-solve
"""

from __future__ import annotations

import enum
import math
import os
import sys
from dataclasses import dataclass, field
from typing import Any, Dict, Mapping, Optional

import numpy as np
import scipy.sparse as sp

__all__ = [
    "new_highs",
    "highs_model",
    "SolveStatus",
    "LPSolution",
    "LPModel",
    "run",
    "solve_lp",
    "DEFAULT_TIME_LIMIT",
    "SIMPLEX_OPTIONS",
]

#: Default wall-clock limit (seconds) of every HiGHS solve; a solve that reaches it returns
#: ``SolveStatus.TIME_LIMIT`` instead of hanging. Pass ``time_limit=`` to change it.
DEFAULT_TIME_LIMIT = 60.0

#: The options of the warm-started chance LPs: dual simplex, no presolve, tight tolerances.
SIMPLEX_OPTIONS: Dict[str, Any] = {
    "presolve": "off",
    "solver": "simplex",
    "simplex_strategy": 1,
    "primal_feasibility_tolerance": 1e-9,
    "dual_feasibility_tolerance": 1e-9,
}

_BANNER_DONE = False


class SolveStatus(str, enum.Enum):
    """Outcome of a solve (a ``str``, so ``status == "optimal"`` works)."""

    OPTIMAL = "optimal"
    INFEASIBLE = "infeasible"
    UNBOUNDED = "unbounded"
    TIME_LIMIT = "time-limit"
    FAILED = "failed"

    def __str__(self) -> str:  # pragma: no cover - cosmetic
        return self.value


@dataclass
class LPSolution:
    """``status``; ``x`` (column values, ``None`` unless optimal); ``objective``; HiGHS'
    own status string and the simplex iteration count in ``info``."""

    status: SolveStatus
    x: Optional[np.ndarray] = None
    objective: float = math.nan
    info: Dict[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.status is SolveStatus.OPTIMAL


def check_time_limit(time_limit, name: str = "time_limit") -> float:
    """``time_limit`` as a positive float (``None`` → :data:`DEFAULT_TIME_LIMIT`)."""
    if time_limit is None:
        return DEFAULT_TIME_LIMIT
    try:
        v = float(time_limit)
    except (TypeError, ValueError):
        raise TypeError(f"{name}: expected a positive number of seconds, got {time_limit!r}") from None
    if not (v > 0) or math.isnan(v):
        raise ValueError(f"{name}: expected a positive number of seconds, got {time_limit!r}")
    return v


def new_highs(options: Optional[Mapping] = None):
    """A silent ``highspy.Highs`` (``output_flag`` off); the one-time licence banner printed by
    the first instance of a process goes to /dev/null. ``options`` are set on it. Solve with
    :func:`run`, which sets the time limit of each run (HiGHS' own ``time_limit`` option is
    measured on the instance's cumulative clock)."""
    global _BANNER_DONE
    import highspy

    if _BANNER_DONE:
        h = highspy.Highs()
    else:
        _BANNER_DONE = True
        h = None
        try:
            sys.stdout.flush()
            fd = sys.__stdout__.fileno() if sys.__stdout__ is not None else 1
            saved = os.dup(fd)
        except (OSError, ValueError, AttributeError):
            h = highspy.Highs()
        if h is None:
            try:
                with open(os.devnull, "w") as devnull:
                    os.dup2(devnull.fileno(), fd)
                    try:
                        h = highspy.Highs()
                    finally:
                        os.dup2(saved, fd)
            finally:
                os.close(saved)
    h.setOptionValue("output_flag", False)
    for key, value in (options or {}).items():
        h.setOptionValue(key, value)
    return h


def highs_model(A, cost, col_lower, col_upper, row_lower, row_upper, *, maximize: bool = False,
                integrality=None, options: Optional[Mapping] = None, highs=None):
    """A HiGHS instance holding  min/max costᵀx  s.t.  row_lower ≤ A x ≤ row_upper,
    col_lower ≤ x ≤ col_upper  (±inf allowed anywhere; ``integrality``: a bool mask of
    integer columns for a MILP). ``A`` may be dense or scipy-sparse. Raises ``RuntimeError``
    when HiGHS rejects the model; solving is the caller's (:func:`run`)."""
    import highspy

    inf = highspy.kHighsInf
    A = A.tocsc(copy=True) if sp.issparse(A) else sp.csc_matrix(np.asarray(A, dtype=float))
    A = A.astype(float, copy=False)
    A.eliminate_zeros()
    A.sort_indices()
    n_rows, n_cols = A.shape

    def vec(v, n, fill):
        v = np.broadcast_to(np.asarray(v, dtype=float), (n,))
        return np.ascontiguousarray(np.where(np.isfinite(v), v, fill * inf), dtype=np.float64)

    h = new_highs(options) if highs is None else highs
    args = (int(n_cols), int(n_rows), int(A.nnz), int(highspy.MatrixFormat.kColwise),
            int(highspy.ObjSense.kMaximize if maximize else highspy.ObjSense.kMinimize), 0.0,
            np.ascontiguousarray(np.broadcast_to(np.asarray(cost, dtype=float), (n_cols,))),
            vec(col_lower, n_cols, -1), vec(col_upper, n_cols, 1), vec(row_lower, n_rows, -1),
            vec(row_upper, n_rows, 1), A.indptr.astype(np.int32), A.indices.astype(np.int32),
            np.ascontiguousarray(A.data, dtype=np.float64))
    mask = np.zeros(n_cols, dtype=bool) if integrality is None else np.asarray(integrality, dtype=bool)
    args = args + (np.where(mask, int(highspy.HighsVarType.kInteger), int(highspy.HighsVarType.kContinuous))
                   .astype(np.int32),)
    if h.passModel(*args) == highspy.HighsStatus.kError:
        raise RuntimeError("HiGHS rejected the model (passModel failed)")
    return h


def _status(h) -> SolveStatus:
    import highspy

    S = highspy.HighsModelStatus
    st = h.getModelStatus()
    if st == S.kOptimal:
        return SolveStatus.OPTIMAL
    if st in (S.kInfeasible, S.kUnboundedOrInfeasible):
        return SolveStatus.INFEASIBLE
    if st == S.kUnbounded:
        return SolveStatus.UNBOUNDED
    if st == S.kTimeLimit:
        return SolveStatus.TIME_LIMIT
    return SolveStatus.FAILED


def _is_mip(h) -> bool:
    try:
        return any(int(v) != 0 for v in h.getLp().integrality_)
    except Exception:  # pragma: no cover - older highspy
        return False


def run(h, *, retry: bool = True, time_limit: Optional[float] = None) -> LPSolution:
    """Run a HiGHS model: the one run-and-retry of the project.

    ``time_limit`` (seconds, default :data:`DEFAULT_TIME_LIMIT`) bounds this run's wall time.

    On a status other than optimal/infeasible/unbounded/time-limit (numerical trouble after
    many warm starts) the solve is retried once from scratch. A model that did not end
    optimal is cleared, so the next warm-started call does not start from a bad basis.
    A MILP reports ``x`` also at the time limit (or another limit) when HiGHS has a feasible
    point (``info["has_solution"]``).
    """
    # HiGHS' time_limit is measured on the instance's cumulative run clock, so a model that is
    # re-solved many times would hit a fixed limit after its first minute of total work: the
    # limit is set relative to the clock before every run.
    limit = check_time_limit(time_limit)
    h.setOptionValue("time_limit", h.getRunTime() + limit)
    h.run()
    status = _status(h)
    if retry and status is SolveStatus.FAILED and not _is_mip(h):
        h.clearSolver()
        h.setOptionValue("time_limit", h.getRunTime() + limit)
        h.run()
        status = _status(h)
    info_h = h.getInfo()
    info = {"highs_status": h.modelStatusToString(h.getModelStatus()),
            "simplex_iterations": int(getattr(info_h, "simplex_iteration_count", 0) or 0),
            "mip_gap": float(getattr(info_h, "mip_gap", math.nan)),
            "mip_dual_bound": float(getattr(info_h, "mip_dual_bound", math.nan))}
    x = None
    objective = math.nan
    has_point = int(getattr(info_h, "primal_solution_status", 0) or 0) == 2  # kSolutionStatusFeasible
    if status is SolveStatus.OPTIMAL or (status in (SolveStatus.TIME_LIMIT, SolveStatus.FAILED) and has_point):
        x = np.array(h.getSolution().col_value, dtype=float)
        objective = float(info_h.objective_function_value)
        info["has_solution"] = True
    if status is not SolveStatus.OPTIMAL:
        h.clearSolver()
    return LPSolution(status, x, objective, info)


class LPModel:
    """A HiGHS LP kept between solves: change bounds or costs, re-solve warm.

    Parameters are those of :func:`highs_model`; ``options`` default to
    :data:`SIMPLEX_OPTIONS`. Not thread-safe: callers that share a model hold ``lock``.
    """

    def __init__(self, A, cost, col_lower, col_upper, row_lower, row_upper, *, maximize: bool = False,
                 integrality=None, options: Optional[Mapping] = None, time_limit: Optional[float] = None):
        import threading

        opts = dict(SIMPLEX_OPTIONS if options is None else options)
        self.time_limit = check_time_limit(opts.pop("time_limit", time_limit))
        self.highs = highs_model(A, cost, col_lower, col_upper, row_lower, row_upper, maximize=maximize,
                                 integrality=integrality, options=opts)
        self.n_rows, self.n_cols = np.shape(A)
        self.lock = threading.Lock()
        self.n_solves = 0
        self.reference = None  # the basis every solve starts from (set_reference)
        self.from_reference = False

    @staticmethod
    def _inf(v):
        import highspy

        v = np.ascontiguousarray(v, dtype=float)
        if highspy.kHighsInf == math.inf:  # HiGHS' infinity is IEEE's: nothing to map
            return v
        return np.where(np.isposinf(v), highspy.kHighsInf, np.where(np.isneginf(v), -highspy.kHighsInf, v))

    def set_row_bounds(self, rows, lower, upper) -> None:
        rows = np.asarray(rows, dtype=np.int32)
        lo = self._inf(np.broadcast_to(lower, rows.shape))
        hi = self._inf(np.broadcast_to(upper, rows.shape))
        self.highs.changeRowsBounds(rows.size, rows, lo, hi)

    def set_col_bounds(self, cols, lower, upper) -> None:
        cols = np.asarray(cols, dtype=np.int32)
        lo = self._inf(np.broadcast_to(lower, cols.shape))
        hi = self._inf(np.broadcast_to(upper, cols.shape))
        self.highs.changeColsBounds(cols.size, cols, lo, hi)

    def set_costs(self, cols, costs) -> None:
        cols = np.asarray(cols, dtype=np.int32)
        self.highs.changeColsCost(cols.size, cols, np.asarray(np.broadcast_to(costs, cols.shape), dtype=float))

    def set_reference(self) -> bool:
        """Solve at the current data and keep the optimal basis as the start of every later
        solve (the model then answers a query the same way whatever it solved before: a
        warm start that does not depend on history). Without an optimum every later solve
        starts cold. Returns whether a reference basis was kept."""
        self.highs.clearSolver()
        sol = run(self.highs, retry=False, time_limit=self.time_limit)
        self.reference = self.highs.getBasis() if sol.ok else None
        self.from_reference = True
        return self.reference is not None

    def cold_starts(self) -> None:
        """Start every later solve cold (history-independent, like :meth:`set_reference`)."""
        self.reference, self.from_reference = None, True

    def solve(self, time_limit: Optional[float] = None, *, warm: bool = False) -> LPSolution:
        """Solve with the current data: warm from the previous solve, or — after
        :meth:`set_reference` / :meth:`cold_starts` — from the reference basis (cold when
        there is none); ``warm=True`` continues from the previous solve regardless."""
        if self.from_reference and not warm:
            self.highs.clearSolver()  # no state of earlier solves survives (scaling, edge weights)
            if self.reference is not None:
                self.highs.setBasis(self.reference)
        sol = run(self.highs, time_limit=self.time_limit if time_limit is None else time_limit)
        self.n_solves += 1
        return sol


def solve_lp(A, cost, col_lower, col_upper, row_lower, row_upper, *, maximize: bool = False,
             integrality=None, options: Optional[Mapping] = None, time_limit: Optional[float] = None) -> LPSolution:
    """One-shot solve of the LP/MILP of :func:`highs_model`; never raises from the solver
    (a rejected model gives ``SolveStatus.FAILED`` with the reason in ``info["error"]``)."""
    try:
        model = LPModel(A, cost, col_lower, col_upper, row_lower, row_upper, maximize=maximize,
                        integrality=integrality, options=options, time_limit=time_limit)
    except RuntimeError as exc:
        return LPSolution(SolveStatus.FAILED, info={"error": str(exc)})
    return model.solve()
