"""Result type shared by every point-based method (``sreach_point``), like scipy's
``OptimizeResult``: one type, whatever the method.

A ``PointResult`` is a *certificate* when ``is_lower_bound`` is true: ``probability`` is then
a true lower bound of P{X ∈ tube} under the model for the returned controller. The sampling
and QMC methods (genzps, particle, voronoi) return approximations with an ``error``; they are
never flagged as lower bounds.
"""

from __future__ import annotations

import enum
import time
from dataclasses import dataclass, field
from typing import Any, Dict, Optional

import numpy as np

from sreach_gym.models import AffineController, simulate

__all__ = ["PointResult", "Status", "outside_initial_set"]


class Status(str, enum.Enum):
    """Status of a :class:`PointResult` (a ``str``: ``r.status == "optimal"`` works)."""

    OPTIMAL = "optimal"  # solved; probability is meaningful
    OUTSIDE_INITIAL_SET = "x0-outside-initial-set"  # x0 ∉ T_0: probability 0
    INFEASIBLE = "infeasible"  # the method's program has no solution (e.g. risk > 0.5 per row)
    SOLVER_FAILED = "solver-failed"  # the solver stopped without a usable solution
    TIME_LIMIT = "time-limit"  # the solver reached its time limit without a usable solution
    NOT_CONVERGED = "not-converged"  # iterative method hit its iteration limit

    def __str__(self) -> str:
        return self.value

    __format__ = str.__format__


#: Statuses whose controller is usable.
Status.SUCCESSFUL = (Status.OPTIMAL, Status.NOT_CONVERGED)


@dataclass
class PointResult:
    """Outcome of a point-based synthesis from one initial state.

    Attributes
    ----------
    probability : float
        The certified lower bound (chance methods) or the estimate (approximations); 0 when
        the synthesis failed or x0 ∉ T_0.
    is_lower_bound : bool
        Whether ``probability`` is a certificate (a true lower bound under the model).
    controller : AffineController or None
        U = M W + d; M = 0 for open-loop methods. ``None`` when nothing was synthesised.
    status : str
        One of :class:`Status`.
    solve_time : float
        Wall-clock seconds spent in the method (assembly excluded when cached).
    method : str
    error : float or None
        Error estimate of an approximation (None for certificates).
    risk_allocation : (L,) array or None
        Per-row state-constraint risks δ_i (chance methods).
    input_risk_allocation : (L_u,) array or None
        Per-row input-constraint risks γ_j (chance-affine).
    message : str
    extra : dict
        Method-specific diagnostics (iterations, undersampled values, ...).
    """

    probability: float
    is_lower_bound: bool
    controller: Optional[AffineController]
    status: str
    solve_time: float
    method: str
    x0: np.ndarray
    problem: Any = field(repr=False, default=None)
    error: Optional[float] = None
    risk_allocation: Optional[np.ndarray] = None
    input_risk_allocation: Optional[np.ndarray] = None
    message: str = ""
    extra: Dict[str, Any] = field(default_factory=dict)

    # ------------------------------------------------------------ the two result helpers
    @classmethod
    def failed(cls, method: str, problem, x0, status, message: str, t0: Optional[float] = None, *,
               is_lower_bound: bool = True, extra: Optional[Dict[str, Any]] = None, **fields) -> "PointResult":
        """Probability 0, no controller (a failure is never a made-up bound)."""
        return cls(probability=0.0, is_lower_bound=is_lower_bound, controller=None, status=Status(status),
                   solve_time=_elapsed(t0), method=method, x0=x0, problem=problem, message=message,
                   extra=dict(extra or {}), **fields)

    @classmethod
    def solved(cls, method: str, problem, x0, probability: float, controller, t0: Optional[float] = None, *,
               is_lower_bound: bool, status=Status.OPTIMAL, message: str = "",
               extra: Optional[Dict[str, Any]] = None, **fields) -> "PointResult":
        """A synthesised controller with its bound (``is_lower_bound``) or estimate."""
        return cls(probability=float(probability), is_lower_bound=bool(is_lower_bound), controller=controller,
                   status=Status(status), solve_time=_elapsed(t0), method=method, x0=x0, problem=problem,
                   message=message, extra=dict(extra or {}), **fields)

    @property
    def success(self) -> bool:
        return self.status in Status.SUCCESSFUL and self.controller is not None

    @property
    def lower(self) -> float:
        """The conservative value: the bound itself, or estimate − error for approximations."""
        if self.is_lower_bound or self.error is None:
            return float(self.probability)
        return max(float(self.probability) - float(self.error), 0.0)

    def validate(self, n_samples: int = 100_000, rng=None, saturate: bool = False):
        """Monte Carlo check of the controller with the shared simulator.

        Returns the :class:`~sreach_gym.models.SimulationResult` (``.probability``,
        ``.standard_error``, ``.input_violation``). For affine feedback, ``saturate=True``
        clips inputs to the input box (what a real actuator does).
        """
        if self.controller is None or self.problem is None:
            raise ValueError("controller: nothing to validate (the synthesis did not succeed)")
        prob = self.problem
        return simulate(
            prob.system,
            self.x0,
            prob.horizon,
            self.controller,
            n_samples=n_samples,
            rng=rng,
            tube=prob.tube,
            saturate=saturate,
            keep_states=False,
        )

    def __repr__(self) -> str:
        kind = "lower bound" if self.is_lower_bound else (
            f"estimate ± {self.error:.2g}" if self.error is not None else "estimate")
        return (
            f"PointResult(method={self.method!r}, probability={self.probability:.4f} ({kind}), "
            f"status={self.status!r}, solve_time={self.solve_time * 1e3:.1f} ms)"
        )


def _elapsed(t0: Optional[float]) -> float:
    return 0.0 if t0 is None else time.perf_counter() - t0


def outside_initial_set(method: str, problem, x0, t0: Optional[float] = None) -> Optional[PointResult]:
    """The result for x0 ∉ T_0 (probability 0: the tube is violated at k = 0), else None.

    Every point method calls this *after* validating its options, so bad options raise
    whatever x0 is."""
    if problem.tube.contains_initial(x0):
        return None
    return PointResult.failed(method, problem, x0, Status.OUTSIDE_INITIAL_SET,
                              "x0 is not in T_0, so the tube is violated at k = 0", t0)
