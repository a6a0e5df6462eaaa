"""The certifier: a Python SReachTools.

- :func:`sreach_fwd` — forward stochastic reachability (§3.4)
- :func:`sreach_point` — point-based certified controller synthesis (ch. 5)
- :func:`gaussian_polytope_probability` — Genz QMC for P{G X ≤ h}, X Gaussian
"""

from .genz import GaussianPolytopeIntegrator, PolytopeProbability, gaussian_polytope_probability
from .fwd import ForwardProbability, sreach_fwd
from .point import POINT_METHODS, sreach_point
from .result import PointResult, Status

__all__ = [
    "sreach_fwd",
    "ForwardProbability",
    "sreach_point",
    "POINT_METHODS",
    "PointResult",
    "Status",
    "gaussian_polytope_probability",
    "GaussianPolytopeIntegrator",
    "PolytopeProbability",
]
