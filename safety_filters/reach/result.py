"""Result type shared by every point-based method (``sreach_point``), like scipy's
``OptimizeResult``: one type, whatever the method.

A ``PointResult`` is a *certificate* when ``is_lower_bound`` is true: ``probability`` is then
a true lower bound of P{X ∈ tube} under the model for the returned controller. The sampling
and QMC methods (genzps, particle, voronoi) return approximations with an ``error``; they are
never flagged as lower bounds.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, Optional

import numpy as np

from sreach_gym.models import AffineController, simulate

__all__ = ["PointResult", "Status"]


class Status:
    """Status strings of a :class:`PointResult`."""

    OPTIMAL = "optimal"  # solved; probability is meaningful
    OUTSIDE_INITIAL_SET = "x0-outside-initial-set"  # x0 ∉ T_0: probability 0
    INFEASIBLE = "infeasible"  # the method's program has no solution (e.g. risk > 0.5 per row)
    SOLVER_FAILED = "solver-failed"  # the solver stopped without a usable solution
    NOT_CONVERGED = "not-converged"  # iterative method hit its iteration limit

    SUCCESSFUL = (OPTIMAL, NOT_CONVERGED)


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
