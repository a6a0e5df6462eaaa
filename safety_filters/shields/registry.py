"""The one table of shields: (method, kind of env) → shield class.

``kind`` is ``"obstacles"`` for an env whose unwrapped env carries obstacle models (the
StochasticObstacles scene) and ``"linear"`` otherwise; every class builds itself from an env
with ``from_env``, so :class:`~safety_filters.ShieldWrapper` has no special cases.
"""

from __future__ import annotations

import warnings
from typing import Dict, Optional, Tuple, Type

import numpy as np

from safety_filters.reach.risk_models import ModelMismatchWarning, resolve_risk_model
from sreach_gym.models.problems import check_keywords, keyword_names

from .base import Shield, check_alpha, default_starts
from .chance_affine import ChanceAffineShield
from .chance_open import ChanceOpenShield
from .obstacles import ObstacleShield

__all__ = ["SHIELDS", "SHIELD_METHODS", "env_kind", "shield_class", "make_shield", "shield_for_env",
           "default_starts", "choose_method", "shield_options", "check_shield_options"]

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
    """The shield of ``method`` for a linear ``problem`` (keyword options are the class's;
    an unknown one is a ``TypeError`` naming the valid ones)."""
    cls = shield_class(method, "linear")
    check_shield_options(cls, kwargs)
    return cls(problem, **kwargs)


def choose_method(env, alpha: float, n_starts: int = 8, risk_model=None) -> Tuple[str, Dict[str, float]]:
    """The method that certifies ``alpha`` from the env's default starts, and why.

    Chance-open (the fastest shield) when the mean exact certificate of its plans from
    :func:`default_starts` reaches alpha, the affine-feedback shield otherwise (e.g. Dubins at
    N = 50, where Boole's inequality over 200 open-loop rows is vacuous). The open-loop
    certificates are computed with the per-step PWA accuracy (3e-2: a small LP) and their
    plans' exact Boole risk, so the test is cheap and never optimistic — both under the
    shield's risk model (``risk_model``; default the moment model for a non-Gaussian law).
    Obstacle envs have one shield family (chance-open). The decision is kept with the
    problem's compiled data.
    """
    alpha = check_alpha(alpha)
    if env_kind(env) == "obstacles":
        return "chance-open", {}
    if getattr(env.unwrapped, "measurement_model", None) is not None:  # only the belief shield certifies it
        return "chance-open", {"observation": "noisy measurements (belief shield)"}
    problem = env.unwrapped.problem
    data = problem.compile()
    with warnings.catch_warnings():  # (a mismatch is the shield's to warn about, once)
        warnings.simplefilter("ignore", ModelMismatchWarning)
        model = resolve_risk_model(problem.system.disturbance, risk_model, feedback_safe=True, what="the shields")
    if model.name not in ChanceAffineShield.risk_models:  # the alternative cannot certify this law
        return "chance-open", {"risk model": model.name}

    def decide():
        from safety_filters.reach import chance_open
        from safety_filters.reach.chance import boole_risk

        certs = []
        for x0 in default_starts(env, n_starts):
            r = chance_open.solve(problem, x0, pwa_accuracy=3e-2, risk_model=model)
            certs.append(boole_risk(data, x0, r.controller.d, risk_model=model).certificate if r.success else 0.0)
        return {"chance-open mean certificate": float(np.mean(certs)),
                "chance-open min certificate": float(np.min(certs))}

    info = data.memo(("shield-choice", int(n_starts), model.name), decide)
    return ("chance-open" if info["chance-open mean certificate"] >= alpha else "chance-affine"), info


def shield_options(cls: Type[Shield]) -> Tuple[str, ...]:
    """The keyword options a shield class takes (its own and every base class's)."""
    names = set()
    for klass in cls.__mro__:
        if klass is object or "__init__" not in vars(klass):
            continue
        names.update(keyword_names(klass.__init__))
    names -= {"self", "problem", "obstacle_models", "separations"}
    return tuple(sorted(names))


def check_shield_options(cls: Type[Shield], options) -> None:
    """Unknown options raise ``TypeError`` naming the valid ones (the rule of ``sreach_point``)."""
    check_keywords(f"{cls.__name__} (method {cls.method!r})", options, shield_options(cls))


def shield_for_env(env, method: Optional[str] = "chance-open", **kwargs) -> Shield:
    """The shield of ``method`` for ``env`` (its kind decides the class; ``method=None``
    chooses with :func:`choose_method`); an unknown option is a ``TypeError`` naming the
    valid ones."""
    if getattr(env.unwrapped, "problem", None) is None:
        raise TypeError("env: the unwrapped env must expose `problem` (a sreach_gym ReachEnv)")
    if method is None:
        method, _ = choose_method(env, kwargs.get("alpha", 0.8), risk_model=kwargs.get("risk_model"))
    cls = shield_class(method, env_kind(env))
    check_shield_options(cls, kwargs)
    return cls.from_env(env, **kwargs)
