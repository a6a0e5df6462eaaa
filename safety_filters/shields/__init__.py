"""Shields: certified safety filters with risk-budget tracking (see :mod:`.base`).

- :class:`ChanceOpenShield` — open-loop plans (chance-open (5.15))
- :class:`ChanceAffineShield` — affine disturbance-feedback plans (chance-affine (5.8)),
  per-step re-optimisation of the bias with the feedback gain kept
- :class:`ObstacleShield` — open-loop plans among linear-Gaussian moving obstacles
  (StochasticObstacles-v0), linearised avoidance rows (§3.7)

Plans are :mod:`.plans` objects; the per-step LPs are :mod:`.step_lp`; :mod:`.registry` is
the one table of shields.
"""

from .base import Shield, ShieldStatus, check_alpha, sub_problem
from .plans import AffinePlan, OpenLoopPlan, Plan
from .chance_open import ChanceOpenShield
from .chance_affine import ChanceAffineShield
from .obstacles import ObstacleShield
from .registry import SHIELD_METHODS, SHIELDS, env_kind, make_shield, shield_class, shield_for_env

__all__ = [
    "Shield", "ShieldStatus", "check_alpha", "sub_problem", "Plan", "OpenLoopPlan", "AffinePlan",
    "ChanceOpenShield", "ChanceAffineShield", "ObstacleShield",
    "SHIELDS", "SHIELD_METHODS", "env_kind", "shield_class", "make_shield", "shield_for_env",
]
