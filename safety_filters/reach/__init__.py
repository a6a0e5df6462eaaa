"""The certifier: a Python SReachTools.

- :func:`sreach_fwd` — forward stochastic reachability (§3.4)
- :func:`sreach_point` — point-based certified controller synthesis (ch. 5)
- :func:`sreach_dynprog` — the grid dynamic program (4.3), the low-dimensional baseline
- :func:`lag_under`, :func:`lag_over` — Lagrangian under/over approximations (§5.8.2)
- :func:`interpolate_set` — underapproximative interpolation (Thm. 8)
- :func:`occupancy`, :func:`occupied_set` — probabilistic occupancy and keep-out sets (§3.5)
- :func:`target_capture` — stochastic target capture (§3.6)
- :func:`gaussian_polytope_probability` — Genz QMC for P{G X ≤ h}, X Gaussian
"""

from .genz import GaussianPolytopeIntegrator, PolytopeProbability, gaussian_polytope_probability
from .fwd import ForwardProbability, sreach_fwd
from .point import POINT_METHODS, sreach_point
from .result import PointResult, Status
from .dynprog import DynProgResult, sreach_dynprog
from .lagrangian import LagrangianResult, lag_over, lag_under
from .interpolate import interpolate_set
from .directions import circle_directions, sphere_directions
from .occupancy import (OccupancyFunction, OccupiedSet, OccupiedSetPredictor, keep_out_sets,
                        occupancy, occupied_set)
from .target_capture import TargetCaptureResult, target_capture
from .sets import SetResult, sreach_set

__all__ = [
    "sreach_set",
    "SetResult",
    "sreach_fwd",
    "ForwardProbability",
    "sreach_point",
    "POINT_METHODS",
    "PointResult",
    "Status",
    "sreach_dynprog",
    "DynProgResult",
    "lag_under",
    "lag_over",
    "LagrangianResult",
    "interpolate_set",
    "circle_directions",
    "sphere_directions",
    "occupancy",
    "OccupancyFunction",
    "occupied_set",
    "OccupiedSet",
    "OccupiedSetPredictor",
    "keep_out_sets",
    "target_capture",
    "TargetCaptureResult",
    "gaussian_polytope_probability",
    "GaussianPolytopeIntegrator",
    "PolytopeProbability",
]
