"""sreach-gym: stochastic reachability models and Gymnasium environments.

``import sreach_gym`` registers the environments (``gym.make("sreach_gym/...")``).
"""

from . import models  # noqa: F401
from . import envs  # noqa: F401  (registers the sreach_gym/... ids with Gymnasium)

__version__ = "0.1.0"
