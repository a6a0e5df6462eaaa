"""Gymnasium environments for the dissertation's stochastic reachability problems.

``import sreach_gym`` registers them (ids in :data:`ENV_IDS`)::

    import gymnasium as gym, sreach_gym
    env = gym.make("sreach_gym/CwhRendezvous-v0")
    env.unwrapped.problem            # the ReachProblem the env steps (what a shield certifies)

- :class:`CwhRendezvousEnv` — ``sreach_gym/CwhRendezvous-v0`` (§5.8.2)
- :class:`AnesthesiaEnv` — ``sreach_gym/Anesthesia-v0`` (§5.8.4)
- :class:`DubinsTubeEnv` — ``sreach_gym/DubinsTube-v0`` (§5.8.3)
- :class:`ChainOfIntegratorsEnv` — ``sreach_gym/ChainOfIntegrators-v0`` (§5.8.1)
- :class:`StochasticObstaclesEnv` — ``sreach_gym/StochasticObstacles-v0`` (§3.7.3, pymunk)
- :func:`obstacle_moments` — model = env check of the obstacle scene (moments vs prediction).
- :class:`ReachEnv` — the shared base; ``ReachEnv(problem)`` turns any ``ReachProblem``
  with a box input set into an env (uniform start on T_0, progress-to-target reward).
"""

from .registration import ENV_IDS, register_envs
from .base import ReachEnv
from .cwh import CwhRendezvousEnv
from .anesthesia import AnesthesiaEnv
from .dubins import DubinsTubeEnv
from .integrator import ChainOfIntegratorsEnv
from .obstacles import ObstacleModel, ObstacleScene, StochasticObstaclesEnv
from .checks import ObstacleMoments, obstacle_moments

__all__ = [
    "ENV_IDS",
    "register_envs",
    "ReachEnv",
    "CwhRendezvousEnv",
    "AnesthesiaEnv",
    "DubinsTubeEnv",
    "ChainOfIntegratorsEnv",
    "StochasticObstaclesEnv",
    "ObstacleModel",
    "ObstacleScene",
    "ObstacleMoments",
    "obstacle_moments",
]
