"""``sreach_point``: point-based certified controller synthesis — one entry point, one module
per method, one result type (like ``scipy.optimize.minimize``).

======================  =============================================  ==================
method                  controller / guarantee                         module
======================  =============================================  ==================
``chance-open``         open loop; lower bound 1 − Σδ_i (LP (5.15))    ``chance_open``
``chance-affine``       affine disturbance feedback; lower bound        ``chance_affine``
                        (DC program (5.8) by penalty CCP, Alg. 1)
``chance-affine-uni``   affine, uniform risk allocation (bisection)     ``chance_affine``
``genzps-open``         open loop; Genz QMC estimate ± error            ``genzps_open``
``particle-open``       open loop; scenario MILP (5.17) estimate        ``particle_open``
``voronoi-open``        open loop; k-means-undersampled MILP, estimate  ``particle_open``
                        minus a Hoeffding error (§5.6.3)
======================  =============================================  ==================
"""

from __future__ import annotations

import importlib
import time

import numpy as np

from sreach_gym.models import ReachProblem
from sreach_gym.models.validation import as_vector

from .result import PointResult, Status

__all__ = ["sreach_point", "POINT_METHODS"]

#: method string → (module, function). Each function has the signature
#: ``solve(problem, x0, **options) -> PointResult`` and may assume x0 ∈ T_0.
POINT_METHODS = {
    "chance-open": ("chance_open", "solve"),
    "chance-affine": ("chance_affine", "solve"),
    "chance-affine-uni": ("chance_affine", "solve_uniform"),
    "genzps-open": ("genzps_open", "solve"),
    "particle-open": ("particle_open", "solve_particle"),
    "voronoi-open": ("particle_open", "solve_voronoi"),
}


def sreach_point(problem: ReachProblem, x0, method: str = "chance-open", **options) -> PointResult:
    """Synthesise a controller from ``x0`` that maximises P{x_k ∈ T_k, k = 0..N}.

    Parameters
    ----------
    problem : ReachProblem
    x0 : (n,) array
        Initial state.
    method : str
        One of :data:`POINT_METHODS` (see the module docstring).
    **options
        Method options (e.g. ``pwa_accuracy`` for chance-open, ``max_input_viol_prob`` for
        chance-affine, ``accuracy`` for genzps-open, ``n_particles`` for particle-open).

    Returns
    -------
    PointResult
        ``x0 ∉ T_0`` gives probability 0 with status ``"x0-outside-initial-set"``; solver
        failures give probability 0 with a status saying which — never an exception from
        inside a solver, never a made-up bound.
    """
    if not isinstance(problem, ReachProblem):
        raise TypeError(f"problem: expected a ReachProblem, got {type(problem).__name__}")
    if method not in POINT_METHODS:
        raise ValueError(f"method: expected one of {sorted(POINT_METHODS)}, got {method!r}")
    x0 = as_vector(x0, "x0", dim=problem.state_dim)
    if not problem.tube.contains_initial(x0):
        return PointResult(
            probability=0.0,
            is_lower_bound=True,
            controller=None,
            status=Status.OUTSIDE_INITIAL_SET,
            solve_time=0.0,
            method=method,
            x0=x0,
            problem=problem,
            message="x0 is not in T_0, so the tube is violated at k = 0",
        )
    module_name, func_name = POINT_METHODS[method]
    module = importlib.import_module(f"{__package__}.{module_name}")
    solve = getattr(module, func_name)
    t0 = time.perf_counter()
    result = solve(problem, x0, **options)
    if not result.solve_time:
        result.solve_time = time.perf_counter() - t0
    return result
