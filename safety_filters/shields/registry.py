"""The one table of shields: (method, kind of env) → shield class.

``kind`` is ``"obstacles"`` for an env whose unwrapped env carries obstacle models (the
StochasticObstacles scene) and ``"linear"`` otherwise; every class builds itself from an env
with ``from_env``, so :class:`~safety_filters.ShieldWrapper` has no special cases.
"""

from __future__ import annotations

from typing import Dict, Tuple, Type

from .base import Shield
from .chance_affine import ChanceAffineShield
from .chance_open import ChanceOpenShield
from .obstacles import ObstacleShield

__all__ = ["SHIELDS", "SHIELD_METHODS", "env_kind", "shield_class", "make_shield", "shield_for_env"]

#: (method, env kind) → shield class.
SHIELDS: Dict[Tuple[str, str], Type[Shield]] = {
    ("chance-open", "linear"): ChanceOpenShield,
    ("chance-affine", "linear"): ChanceAffineShield,
    ("chance-open", "obstacles"): ObstacleShield,
}

#: The method names a user passes (``ShieldWrapper(env, method=...)``).
SHIELD_METHODS = tuple(sorted({method for method, _ in SHIELDS}))


def env_kind(env) -> str:
    """``"obstacles"`` when ``env.unwrapped`` has obstacle models, else ``"linear"``."""
    return "obstacles" if getattr(env.unwrapped, "obstacle_models", None) is not None else "linear"


def shield_class(method: str, kind: str = "linear") -> Type[Shield]:
    if method not in SHIELD_METHODS:
        raise ValueError(f"method: expected one of {SHIELD_METHODS}, got {method!r}")
    try:
        return SHIELDS[(method, kind)]
    except KeyError:
        valid = sorted(m for m, k in SHIELDS if k == kind)
        raise ValueError(f"method: {method!r} is not available for this env (kind {kind!r}); "
                         f"expected one of {valid}") from None


def make_shield(problem, method: str = "chance-open", **kwargs) -> Shield:
    """The shield of ``method`` for a linear ``problem`` (keyword options are the class's)."""
    return shield_class(method, "linear")(problem, **kwargs)


def shield_for_env(env, method: str = "chance-open", **kwargs) -> Shield:
    """The shield of ``method`` for ``env`` (its kind decides the class)."""
    if getattr(env.unwrapped, "problem", None) is None:
        raise TypeError("env: the unwrapped env must expose `problem` (a sreach_gym ReachEnv)")
    return shield_class(method, env_kind(env)).from_env(env, **kwargs)
