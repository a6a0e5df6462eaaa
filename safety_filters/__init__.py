"""Certified safety filters: the stochastic-reachability engine (:mod:`safety_filters.reach`)
and shields built on it (:mod:`safety_filters.shields`, :class:`ShieldWrapper`)."""

__version__ = "0.1.0"

from . import reach  # noqa: F401
from .wrappers import ModelMismatchWarning, ShieldWrapper, UncertifiedStartWarning  # noqa: F401

__all__ = ["reach", "ShieldWrapper", "UncertifiedStartWarning", "ModelMismatchWarning"]
