"""Certified safety filters: the stochastic-reachability engine (:mod:`safety_filters.reach`)
and shields built on it."""

from . import reach  # noqa: F401
