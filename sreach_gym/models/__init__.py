"""Models: sets, random vectors, linear stochastic systems, target tubes, reach problems.

>>> from sreach_gym.models import Polytope, Gaussian, LinearSystem, TargetTube, ReachProblem, problems
"""

from .polytope import Polytope
from .ellipsoid import Ellipsoid
from .random_vectors import (
    RandomVector,
    Gaussian,
    Exponential,
    Uniform,
    Laplace,
    StudentT,
    moment_matched,
)
from .system import LinearSystem, c2d
from .tube import TargetTube
from .problem import ProblemData, ReachProblem
from .measurement import KalmanBelief, MeasurementModel
from .controller import AffineController
from .simulation import SimulationResult, simulate, binomial_interval
from .obstacle import ConvexShape, RigidBodyObstacle
from .scene import ObstacleModel, ObstacleScene
from . import problems

__all__ = [
    "Polytope",
    "Ellipsoid",
    "RandomVector",
    "Gaussian",
    "Exponential",
    "Uniform",
    "Laplace",
    "StudentT",
    "moment_matched",
    "LinearSystem",
    "c2d",
    "TargetTube",
    "ReachProblem",
    "ProblemData",
    "MeasurementModel",
    "KalmanBelief",
    "AffineController",
    "SimulationResult",
    "simulate",
    "binomial_interval",
    "ConvexShape",
    "RigidBodyObstacle",
    "ObstacleModel",
    "ObstacleScene",
    "problems",
]
