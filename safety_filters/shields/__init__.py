"""Shields: certified safety filters with risk-budget tracking (see :mod:`.base`).

- :class:`ChanceOpenShield` — open-loop plans (chance-open (5.15))
- :class:`ChanceAffineShield` — affine disturbance-feedback plans (chance-affine (5.8)),
  per-step re-optimisation of the bias with the feedback gain kept
- :class:`ObstacleShield` — open-loop plans among linear-Gaussian moving obstacles
  (StochasticObstacles-v0), linearised avoidance rows (§3.7)
"""

from .base import Shield, ShieldStatus, sub_problem
from .chance_open import ChanceOpenShield
from .chance_affine import ChanceAffineShield
from .obstacles import ObstacleShield

__all__ = [
    "Shield", "ShieldStatus", "sub_problem", "ChanceOpenShield", "ChanceAffineShield", "ObstacleShield",
    "make_shield", "SHIELD_METHODS",
]

SHIELD_METHODS = ("chance-open", "chance-affine")


def make_shield(problem, method: str = "chance-open", **kwargs):
    """The shield of ``method`` for ``problem`` (keyword options are the class's)."""
    if method == "chance-open":
        return ChanceOpenShield(problem, **kwargs)
    if method == "chance-affine":
        return ChanceAffineShield(problem, **kwargs)
    raise ValueError(f"method: expected one of {SHIELD_METHODS}, got {method!r}")
