"""``sreach_point``: point-based certified controller synthesis — one entry point, one module
per method, one result type (like ``scipy.optimize.minimize``).

======================  =============================================  ==================
method                  controller / guarantee                         module
======================  =============================================  ==================
``chance-open``         open loop; lower bound 1 − Σδ_i (LP (5.15))    ``chance_open``
``chance-affine``       affine disturbance feedback; lower bound        ``chance_affine``
                        (DC program (5.8) by penalty CCP, Alg. 1)
``chance-affine-uni``   affine, uniform risk allocation (bisection)     ``chance_affine``
``genzps-open``         open loop; Genz QMC estimate ± error            ``genzps_open``
``particle-open``       open loop; scenario MILP (5.17) estimate        ``particle_open``
``voronoi-open``        open loop; k-means-undersampled MILP,           ``particle_open``
                        estimate minus a Hoeffding error (§5.6.3)
======================  =============================================  ==================

A user's method plugs in as a callable, as ``scipy.optimize.minimize(fun, x0, method=my_min)``
allows::

    def my_method(problem, x0, *, rng=None, verbose=False, my_option=1.0):
        ...                      # any synthesis; x0 is validated and of length n
        return PointResult.solved("my-method", problem, x0, p, controller, is_lower_bound=False)

    r = sreach_point(problem, x0, method=my_method, my_option=2.0)

The options convention is the same for every method: options are keyword arguments of the
method's function; an unknown option raises ``TypeError`` naming the valid ones; ``rng`` and
``verbose`` are accepted by every method (deterministic methods ignore ``rng``).
"""

from __future__ import annotations

import inspect
import time
from typing import Callable, Dict, Union

from sreach_gym.models import ReachProblem
from sreach_gym.models.validation import as_vector

from . import chance_affine, chance_open, genzps_open, particle_open
from .result import PointResult

__all__ = ["sreach_point", "POINT_METHODS", "check_options"]

#: method string → ``solve(problem, x0, *, rng=None, verbose=False, **options) -> PointResult``.
POINT_METHODS: Dict[str, Callable[..., PointResult]] = {
    "chance-open": chance_open.solve,
    "chance-affine": chance_affine.solve,
    "chance-affine-uni": chance_affine.solve_uniform,
    "genzps-open": genzps_open.solve,
    "particle-open": particle_open.solve_particle,
    "voronoi-open": particle_open.solve_voronoi,
}

_FIXED = ("problem", "x0")


def _signature_options(fn):
    params = inspect.signature(fn).parameters
    names = [n for n, p in params.items() if n not in _FIXED
             and p.kind in (p.KEYWORD_ONLY, p.POSITIONAL_OR_KEYWORD)]
    return names, any(p.kind is p.VAR_KEYWORD for p in params.values())


#: (names, takes **kwargs) of the built-in methods, read once from their signatures (a
#: static table like POINT_METHODS; inspect.signature costs ~0.15 ms per call)
_BUILTIN_OPTIONS = {fn: _signature_options(fn) for fn in POINT_METHODS.values()}


def _option_names(fn):
    """(names, takes_var_kwargs) of the keyword options of a method function."""
    opts = _BUILTIN_OPTIONS.get(fn)
    return opts if opts is not None else _signature_options(fn)


def check_options(method: str, fn, options, names=None) -> None:
    """``TypeError`` naming the valid options when ``options`` has a name ``fn`` does not take."""
    names, var_kw = _option_names(fn) if names is None else names
    unknown = sorted(set(options) - set(names))
    if unknown and not var_kw:
        raise TypeError(f"{method}: unknown option(s) {unknown}; valid options: {sorted(names)}")


def sreach_point(problem: ReachProblem, x0, method: Union[str, Callable] = "chance-open", *, rng=None,
                 verbose: bool = False, **options) -> PointResult:
    """Synthesise a controller from ``x0`` that maximises P{x_k ∈ T_k, k = 0..N}.

    Parameters
    ----------
    problem : ReachProblem
    x0 : (n,) array
        Initial state.
    method : str or callable
        One of :data:`POINT_METHODS` (see the module docstring), or a function
        ``f(problem, x0, **options) -> PointResult`` (it receives ``rng``/``verbose`` when
        its signature takes them).
    rng : numpy Generator, int or None
        Randomness of the sampling methods (genzps, particle, voronoi); ignored by the others.
    verbose : bool
        Method progress (e.g. one line per CCP iteration) and a one-line summary.
    **options
        Method options (e.g. ``pwa_accuracy`` for chance-open, ``max_input_viol_prob`` for
        chance-affine, ``accuracy`` for genzps-open, ``n_particles`` for particle-open).

    Returns
    -------
    PointResult
        ``x0 ∉ T_0`` gives probability 0 with status ``"x0-outside-initial-set"`` (options are
        validated first); solver failures give probability 0 with a status saying which —
        never an exception from inside a solver, never a made-up bound.
    """
    if not isinstance(problem, ReachProblem):
        raise TypeError(f"problem: expected a ReachProblem, got {type(problem).__name__}")
    if callable(method):
        fn, name = method, getattr(method, "__name__", repr(method))
    elif isinstance(method, str) and method in POINT_METHODS:
        fn, name = POINT_METHODS[method], method
    else:
        raise ValueError(f"method: expected one of {sorted(POINT_METHODS)} or a callable, got {method!r}")
    x0 = as_vector(x0, "x0", dim=problem.state_dim)
    names, var_kw = _option_names(fn)
    check_options(name, fn, options, (names, var_kw))
    for key, value in (("rng", rng), ("verbose", verbose)):
        if key in names or var_kw:
            options[key] = value
    t0 = time.perf_counter()
    result = fn(problem, x0, **options)
    if not isinstance(result, PointResult):
        raise TypeError(f"method: {name} returned {type(result).__name__}, expected a PointResult")
    if not result.solve_time:
        result.solve_time = time.perf_counter() - t0
    if verbose:
        print(f"sreach_point[{name}]: {result!r}")
    return result
