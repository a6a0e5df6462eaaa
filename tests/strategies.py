"""Hypothesis strategies and drivers for the property-based fuzz suite (issue 12).

The suite asks of every public entry point: whatever the input, it either returns a result
whose numbers are finite (probabilities in [0, 1]) or raises ``TypeError`` / ``ValueError``
(or a documented library error subclassing them) whose message names the argument
(``"name: ..."``); never another exception, a NaN or a numpy warning leaking out.

Layout (so that new entry points are one function each):

* value strategies: :func:`scales`, :func:`real_arrays`, :func:`corrupt`, :func:`maybe_corrupt`,
  :func:`psd_matrices`, :func:`polytopes`, :func:`random_vectors`, :func:`systems`,
  :func:`tubes`, :func:`problems_and_states`;
* :class:`EntryPoint` — a name, a strategy of ``Call`` objects and an invariant check on
  the result; :data:`ENTRY_POINTS` is the registry that ``tests/test_fuzz.py`` (about 100
  examples each) and ``benchmarks/fuzz_long.py`` (>= 10^4 each) both run;
* :func:`run_call` — runs one call under the contract and returns ``"accepted"`` or
  ``"rejected"`` (raising ``AssertionError`` on a breach).

To add an entry point (e.g. ``sreach_point``, ``env.step``): write a ``@st.composite``
strategy returning ``Call(fn, args, kwargs)`` (``problems_and_states`` gives small, often
badly scaled problems and initial states), a check of the result, and append
``EntryPoint(name, strategy, check)`` to ``ENTRY_POINTS``.
"""

from __future__ import annotations

import re
import warnings
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, Tuple

import numpy as np
from hypothesis import strategies as st

from sreach_gym.models import (
    Ellipsoid,
    Exponential,
    Gaussian,
    Laplace,
    LinearSystem,
    Polytope,
    ReachProblem,
    TargetTube,
    Uniform,
)

#: Exceptions the contract allows (documented library errors subclass these).
ALLOWED_ERRORS = (TypeError, ValueError)

#: An allowed error must name the argument: "name: message" (name may index, e.g. "sets[2]").
_NAMED = re.compile(r"^[A-Za-z_][\w\[\]\.\-, /'|]*: ")

_SCALES = [1e-300, 1e-150, 1e-100, 1e-20, 1e-8, 1e-3, 1.0, 1.0, 1.0, 1e3, 1e8, 1e20, 1e100, 1e150, 1e300]


# ----------------------------------------------------------------------------------------
# values
# ----------------------------------------------------------------------------------------
_SCALE_ST = st.sampled_from(_SCALES)
_SEED_ST = st.integers(0, 2**32 - 1)
_PATTERN_ST = st.sampled_from(["uniform", "uniform", "uniform", "zeros", "integers", "sparse"])


def scales():
    """Magnitudes from 1e-300 to 1e300 (1 is the most likely)."""
    return _SCALE_ST


@st.composite
def real_arrays(draw, shape, scale=None, positive=False):
    """A float array of ``shape``: entries in [-1, 1] (or (0, 1]; uniform, zeros, small
    integers or sparse) times a scale. The entries come from numpy with a drawn seed, which
    keeps a case cheap to generate (hypothesis still explores the seeds and patterns)."""
    rng = np.random.default_rng(draw(_SEED_ST))
    pattern = draw(_PATTERN_ST)
    if pattern == "zeros":
        vals = np.zeros(shape)
    elif pattern == "integers":
        vals = rng.integers(-2, 3, size=shape).astype(float) / 2.0
    else:
        vals = rng.uniform(-1.0, 1.0, size=shape)
        if pattern == "sparse":
            vals *= rng.random(shape) < 0.3
    if positive:
        vals = np.abs(vals) + 1e-3
    return vals * (draw(_SCALE_ST) if scale is None else scale)


_BAD_ENTRIES = [np.nan, np.inf, -np.inf, 1 + 1j, np.complex128(2.0), None, "x", 10**400, 1e308, -1e308, 5e-324]


@st.composite
def corrupt(draw, value):
    """``value`` (an array) broken in one way: a bad entry, a wrong or ragged shape, empty,
    another type."""
    arr = np.asarray(value, dtype=float)
    kind = draw(st.sampled_from(["entry", "shape", "ragged", "empty", "type", "scalar", "transpose"]))
    if kind == "entry" and arr.size:
        lst = arr.astype(object)
        idx = tuple(draw(st.integers(0, s - 1)) for s in arr.shape)
        lst[idx] = draw(st.sampled_from(_BAD_ENTRIES))
        return lst.tolist()
    if kind == "shape" and arr.ndim:
        return arr[:-1] if draw(st.booleans()) else np.concatenate([arr, arr[:1]])
    if kind == "ragged" and arr.ndim == 2 and arr.shape[0] > 1 and arr.shape[1] > 0:
        rows = arr.tolist()
        rows[draw(st.integers(0, len(rows) - 1))] = rows[0][:-1]
        return rows
    if kind == "empty":
        return []
    if kind == "type":
        return draw(st.sampled_from(["abc", None, object(), {"a": 1}, b"12", 1 + 2j]))
    if kind == "scalar":
        return draw(st.sampled_from([0.0, 1.0, -1.0, np.nan]))
    if kind == "transpose" and arr.ndim == 2:
        return arr.T
    return arr.tolist()


@st.composite
def maybe_corrupt(draw, value, p_bad=0.15):
    """``value`` as an ndarray, a nested list or a tuple — or, with probability about
    ``p_bad``, corrupted by :func:`corrupt`."""
    if draw(st.floats(0, 1)) < p_bad:
        return draw(corrupt(value))
    form = draw(st.sampled_from(["array", "array", "list"]))
    return value if form == "array" else np.asarray(value).tolist()


@st.composite
def psd_matrices(draw, d):
    """PSD d × d matrices D B Bᵀ D with rank 0..d and badly scaled coordinates (D spans
    1e-150..1e150)."""
    k = draw(st.integers(0, d))
    B = draw(real_arrays((d, k), scale=1.0)) if k else np.zeros((d, 0))
    D = np.array([draw(st.sampled_from(_SCALES[1:-1])) for _ in range(d)])
    with np.errstate(all="ignore"):
        return (D[:, None] * B) @ (D[:, None] * B).T


@st.composite
def polytope_args(draw, n=None):
    """(A, b) of a polytope in R^n (a box, a random H-polytope or a degenerate one)."""
    n = draw(st.integers(1, 3)) if n is None else n
    kind = draw(st.sampled_from(["box", "random", "random"]))
    s = draw(scales())
    if kind == "box":
        A = np.vstack([np.eye(n), -np.eye(n)]) * s
        b = np.abs(draw(real_arrays((2 * n,), scale=1.0))) * s + s * 1e-3
    else:
        m = draw(st.integers(0, 6))
        A = draw(real_arrays((m, n), scale=s))
        b = draw(real_arrays((m,), scale=s))
    return A, b


_HALF_ST = st.sampled_from([1e-3, 1.0, 10.0, 1e3])
_ROW_SCALES = np.array(_SCALES[2:-2])


@st.composite
def polytopes(draw, n=None, bounded=False):
    """A non-empty Polytope in R^n, non-empty by construction (no LP): random rows (each
    with its own scale, 1e-100..1e100) through a random point ``xc`` with non-negative
    slack; bounded by a box when ``bounded`` (or at random)."""
    n = draw(st.integers(1, 3)) if n is None else n
    half = draw(_HALF_ST)
    m = draw(st.integers(0, 5))
    rng = np.random.default_rng(draw(_SEED_ST))
    xc = rng.uniform(-0.5, 0.5, n) * half
    A = rng.uniform(-1.0, 1.0, (m, n)) * rng.choice(_ROW_SCALES, size=(m, 1))
    slack = rng.uniform(0.0, 1.0, m) * half * (rng.random(m) < 0.8)  # some rows through xc
    with np.errstate(all="ignore"):
        b = A @ xc + slack * (np.abs(A).max(axis=1) if m else 1.0)
    if bounded or draw(st.booleans()):
        A = np.vstack([A, np.eye(n), -np.eye(n)])
        b = np.concatenate([b, xc + half, half - xc])
    try:
        return Polytope(A, b, dim=n)
    except ValueError:  # e.g. a row beyond the LP range
        return Polytope.box(-half * np.ones(n), half * np.ones(n))


@st.composite
def random_vector_args(draw, d):
    """(class, args) of a random vector of dimension d (valid apart from corruption)."""
    kind = draw(st.sampled_from(["gaussian", "gaussian", "exponential", "uniform", "laplace"]))
    if kind == "gaussian":
        return Gaussian, (draw(maybe_corrupt(draw(real_arrays((d,))))), draw(maybe_corrupt(draw(psd_matrices(d)))))
    if kind == "exponential":
        return Exponential, (draw(maybe_corrupt(draw(real_arrays((d,), positive=True)))),
                             draw(maybe_corrupt(draw(real_arrays((d,))))))
    if kind == "uniform":
        lo = draw(real_arrays((d,)))
        width = draw(real_arrays((d,), positive=True))
        with np.errstate(all="ignore"):
            hi = lo + width
        return Uniform, (draw(maybe_corrupt(lo)), draw(maybe_corrupt(hi)))
    return Laplace, (draw(maybe_corrupt(draw(real_arrays((d,))))), draw(maybe_corrupt(draw(real_arrays((d,), positive=True)))))


@st.composite
def random_vectors(draw, d):
    """A valid random vector of dimension d (strategies that fail validation are redrawn
    as a well-scaled Gaussian)."""
    cls, args = draw(random_vector_args(d))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return cls(*args)
    except ALLOWED_ERRORS:
        return Gaussian(np.zeros(d), np.eye(d) * draw(st.sampled_from([1e-4, 1e-2, 1.0])))


@st.composite
def system_args(draw, n=None):
    """Keyword arguments of a LinearSystem (n ≤ 3, m ≤ 2), some corrupted."""
    n = draw(st.integers(1, 3)) if n is None else n
    m = draw(st.integers(0, 2))
    s = draw(st.sampled_from([1e-3, 1.0, 1.0, 1e3] + _SCALES))
    A = np.eye(n) + draw(real_arrays((n, n), scale=s))
    kwargs: Dict[str, Any] = {"A": draw(maybe_corrupt(A, 0.1))}
    if m:
        kwargs["B"] = draw(maybe_corrupt(draw(real_arrays((n, m))), 0.1))
        kwargs["input_set"] = draw(polytopes(m, bounded=True))
    if draw(st.integers(0, 4)):
        p = draw(st.integers(1, 3))
        kwargs["disturbance"] = draw(random_vectors(p))
        if p != n or draw(st.booleans()):
            kwargs["F"] = draw(maybe_corrupt(draw(real_arrays((n, p))), 0.1))
    return kwargs


@st.composite
def systems(draw, n=None):
    """A valid (stochastic) LinearSystem; invalid draws are replaced by a small integrator."""
    n = draw(st.integers(1, 3)) if n is None else n
    kwargs = draw(system_args(n))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sys_ = LinearSystem(**kwargs)
        if sys_.disturbance is not None:
            return sys_
    except ALLOWED_ERRORS:
        pass
    return LinearSystem(np.eye(n), disturbance=Gaussian(np.zeros(n), 1e-2 * np.eye(n)))


@st.composite
def tubes(draw, n, horizon=None):
    """A TargetTube of non-empty polytopes in R^n with horizon 1..4."""
    N = draw(st.integers(1, 4)) if horizon is None else horizon
    kind = draw(st.sampled_from(["viability", "reach_avoid", "list"]))
    if kind == "viability":
        return TargetTube.viability(draw(polytopes(n)), N)
    if kind == "reach_avoid":
        return TargetTube.reach_avoid(draw(polytopes(n)), draw(polytopes(n)), N)
    return TargetTube([draw(polytopes(n)) for _ in range(N + 1)])


@st.composite
def problems_and_states(draw):
    """``(ReachProblem, x0)``: a small, often badly scaled problem and an initial state (a
    vector, sometimes corrupted) — for entry points taking a problem and a state."""
    system = draw(systems())
    tube = draw(tubes(system.state_dim, draw(st.integers(1, 4))))
    x0 = draw(maybe_corrupt(draw(real_arrays((system.state_dim,))), 0.1))
    return ReachProblem(system, tube), x0


# ----------------------------------------------------------------------------------------
# the contract
# ----------------------------------------------------------------------------------------
@dataclass
class Call:
    fn: Callable
    args: Tuple = ()
    kwargs: Dict[str, Any] = field(default_factory=dict)

    def __repr__(self):  # hypothesis prints falsifying examples with this
        name = getattr(self.fn, "__qualname__", repr(self.fn))
        return f"{name}(*{self.args!r}, **{self.kwargs!r})"


def _warning_types():
    types = [RuntimeWarning]
    exc = getattr(np, "exceptions", np)
    if hasattr(exc, "ComplexWarning"):
        types.append(exc.ComplexWarning)
    return tuple(types)


def run_call(call: Call, check: Callable[[Any], None]) -> str:
    """Run ``call`` under the contract; ``"accepted"`` (result checked) or ``"rejected"``."""
    with warnings.catch_warnings():
        for w in _warning_types():
            warnings.simplefilter("error", w)
        try:
            out = call.fn(*call.args, **call.kwargs)
        except ALLOWED_ERRORS as exc:
            if isinstance(exc, Warning):
                raise AssertionError(f"a numpy warning leaked out: {exc!r}") from exc
            msg = str(exc)
            assert _NAMED.match(msg), f"{type(exc).__name__} does not name the argument: {msg!r}"
            return "rejected"
        check(out)
    return "accepted"


def refused_or(fn: Callable[[], Any]):
    """``fn()``, or ``None`` when it refuses with a named TypeError/ValueError (a query of a
    valid object may refuse what the float range cannot hold, e.g. lifted matrices)."""
    try:
        return fn()
    except ALLOWED_ERRORS as exc:
        assert _NAMED.match(str(exc)), f"{type(exc).__name__} does not name the argument: {exc}"
        return None


def assert_finite(x, what: str) -> None:
    arr = np.asarray(x, dtype=float)
    assert np.all(np.isfinite(arr)), f"{what} is not finite: {arr!r}"


def assert_probability(p, what: str = "probability") -> None:
    arr = np.asarray(p, dtype=float)
    assert np.all(np.isfinite(arr)) and np.all((arr >= 0) & (arr <= 1)), f"{what} outside [0, 1]: {arr!r}"


# ----------------------------------------------------------------------------------------
# entry points
# ----------------------------------------------------------------------------------------
@st.composite
def polytope_calls(draw):
    n = draw(st.integers(1, 3))
    A, b = draw(polytope_args(n))
    if draw(st.booleans()):
        return Call(Polytope.box, (draw(maybe_corrupt(-np.abs(b[:n]) if b.size >= n else -np.ones(n))),
                                   draw(maybe_corrupt(np.abs(b[:n]) if b.size >= n else np.ones(n)))))
    return Call(Polytope, (draw(maybe_corrupt(A)), draw(maybe_corrupt(b))))


def check_polytope(P):
    assert_finite(P.A, "A")
    assert not np.any(np.isnan(P.b)), "b has NaN"
    if P.is_empty():
        return
    lo, hi = P.bounding_box()
    assert np.all(lo <= hi) and not np.any(np.isnan(lo) | np.isnan(hi))
    x, r = P.chebyshev_center()
    if np.all(np.isfinite(x)) and np.isfinite(r):
        assert P.contains(x, tol=1e-6 * max(1.0, float(np.max(np.abs(x)))))
    s = P.support(np.eye(P.dim))
    assert not np.any(np.isnan(s))


@st.composite
def ellipsoid_calls(draw):
    d = draw(st.integers(1, 3))
    return Call(Ellipsoid, (draw(maybe_corrupt(draw(real_arrays((d,))))), draw(maybe_corrupt(draw(psd_matrices(d))))))


def check_ellipsoid(E):
    for name in ("center", "shape", "sqrt_shape", "eigenvalues"):
        assert_finite(getattr(E, name), name)
    assert np.all(E.eigenvalues >= 0)
    assert E.contains(E.center)
    assert not np.any(np.isnan(E.support(np.eye(E.dim))))


@st.composite
def random_vector_calls(draw):
    cls, args = draw(random_vector_args(draw(st.integers(1, 3))))
    return Call(cls, args)


def check_random_vector(rv):
    assert_finite(rv.mean, "mean")
    cov = np.asarray(rv.cov)
    assert_finite(cov, "cov")
    assert_finite(rv.sample(4, rng=0), "samples")
    if isinstance(rv, Gaussian):
        S = rv.sqrt_cov
        assert_finite(S, "sqrt_cov")
        with np.errstate(all="ignore"):
            SS = S @ S.T
        sd = np.sqrt(np.diag(cov))
        # every coordinate keeps its own variance and S Sᵀ = cov at each entry's own scale
        assert np.all(np.abs(SS - cov) <= 1e-8 * np.outer(sd, sd) + 1e-300)


@st.composite
def system_calls(draw):
    return Call(LinearSystem, (), draw(system_args()))


def check_system(sys_):
    for k in range(2):
        for M in (sys_.state_matrix(k), sys_.input_matrix(k), sys_.disturbance_matrix(k)):
            assert_finite(M, "system matrix")
    lifted = refused_or(lambda: sys_.lifted(3))  # overflow of A^k is refused, by name
    for M in lifted or ():
        assert_finite(M, "lifted matrix")


@st.composite
def tube_calls(draw):
    n = draw(st.integers(1, 3))
    kind = draw(st.sampled_from(["list", "viability", "reach_avoid", "bad"]))
    P = draw(polytopes(n))
    if kind == "list":
        return Call(TargetTube, ([draw(polytopes(n)) for _ in range(draw(st.integers(0, 4)))],))
    if kind == "viability":
        return Call(TargetTube.viability, (P, draw(st.sampled_from([0, 1, 3, 2.0, 2.5, -1, "3", None]))))
    if kind == "reach_avoid":
        return Call(TargetTube.reach_avoid, (P, draw(polytopes(draw(st.sampled_from([n, n, n + 1])))), 2))
    return Call(TargetTube, (draw(st.sampled_from([P, 3, "abc", None, [P, "x"], [P, P.A]])),))


def check_tube(tube):
    G, h, time = tube.stacked()
    assert_finite(G, "G")
    assert not np.any(np.isnan(h))
    X = np.zeros((2, tube.horizon + 1, tube.dim))
    assert tube.contains(X).shape == (2,)


@st.composite
def problem_calls(draw):
    system = draw(systems())
    n = system.state_dim
    tube = draw(tubes(draw(st.sampled_from([n, n, n + 1]))))
    args = [system, tube]
    if draw(st.floats(0, 1)) < 0.1:
        args[draw(st.integers(0, 1))] = draw(st.sampled_from([None, 3, "x", Polytope.box([0], [1])]))
    return Call(ReachProblem, tuple(args))


def check_problem(prob):
    for M in refused_or(prob.lifted) or ():
        assert_finite(M, "lifted matrix")
    G, h, _ = prob.tube_constraints()
    assert_finite(G, "G")


@st.composite
def fwd_calls(draw):
    from safety_filters.reach import sreach_fwd

    system = draw(systems())
    n, m = system.state_dim, system.input_dim
    bad = draw(st.integers(0, 9)) == 0  # one argument in ten cases is out of its domain
    mode = draw(st.sampled_from(["state-stoch", "concat-stoch", "state-prob", "concat-prob", "state-prob"]))
    k = draw(st.sampled_from([0, 1, 1, 2, 2, 3, 2.0]))
    which = draw(st.sampled_from(["mode", "k", "method", "accuracy", "rng"])) if bad else None
    if which == "mode":
        mode = draw(st.sampled_from(["bogus", None, 3]))
    if which == "k":
        k = draw(st.sampled_from([-1, 2.5, np.nan, "1", None, True, 10**6]))
    kk = min(k, 4) if isinstance(k, int) and not isinstance(k, bool) and k >= 0 else 2
    x0 = draw(maybe_corrupt(draw(real_arrays((n,))), 0.1))
    if draw(st.integers(0, 4)) == 0:
        x0 = draw(random_vectors(n))
    kwargs: Dict[str, Any] = {}
    if m and draw(st.integers(0, 5)):
        kwargs["inputs"] = draw(maybe_corrupt(draw(real_arrays((m * max(kk, 1),), scale=1.0)), 0.1))
    if draw(st.booleans()) or which == "method":
        kwargs["method"] = draw(st.sampled_from(["auto", "genz", "monte-carlo", "char-fn"]))
        if which == "method":
            kwargs["method"] = draw(st.sampled_from(["bogus", None, 1]))
    if True:  # an explicit, coarse accuracy keeps a case cheap (the default is 1e-3)
        kwargs["accuracy"] = draw(st.sampled_from([3e-2, 5e-2, 1e-2]))
        if which == "accuracy":
            kwargs["accuracy"] = draw(st.sampled_from([np.nan, 0.0, 2.0, "0.1", 1j]))
    kwargs["rng"] = draw(st.sampled_from([0, 1, np.random.default_rng(2), None]))
    if which == "rng":
        kwargs["rng"] = draw(st.sampled_from([-1, "seed", 1.5]))
    target = None
    if mode == "state-prob":
        target = draw(polytopes(n))
    elif mode == "concat-prob":
        target = draw(tubes(n, max(kk, 1)))
    if bad and draw(st.booleans()):  # a target of the wrong kind
        target = draw(st.sampled_from([None, 1.0, "box", Polytope.box([0.0], [1.0])]))
    return Call(sreach_fwd, (mode, system, x0, k, target), kwargs)


def check_fwd(out):
    if isinstance(out, tuple):
        p, rv = out
        assert_probability(p.probability)
        assert np.isfinite(p.error) and p.error >= 0, p
        assert_probability([p.lower, p.upper], "lower/upper")
    else:
        rv = out
    assert_finite(rv.mean, "mean")
    assert_finite(rv.cov, "cov")


@st.composite
def point_calls(draw):
    """``sreach_point(problem, x0, "chance-open", pwa_accuracy=…)`` on a small, often badly
    scaled problem; one case in ten has an option out of its domain or an unknown option."""
    from safety_filters.reach import sreach_point

    problem, x0 = draw(problems_and_states())
    kwargs: Dict[str, Any] = {"pwa_accuracy": draw(st.sampled_from([1e-2, 5e-2, 1e-3]))}
    which = draw(st.sampled_from(["pwa_accuracy", "bogus", "method"])) if draw(st.integers(0, 9)) == 0 else None
    method = "chance-open"
    if which == "pwa_accuracy":
        kwargs["pwa_accuracy"] = draw(st.sampled_from([np.nan, 0.0, 1.5, -1e-3, "0.01"]))
    elif which == "bogus":
        kwargs["bogus"] = 1
    elif which == "method":
        method = draw(st.sampled_from(["chance-bogus", "", 3]))
    return Call(sreach_point, (problem, x0, method), kwargs)


def check_point(res):
    assert_probability(res.probability)
    if res.controller is None:
        assert res.probability == 0.0 or not res.is_lower_bound, res
        return
    problem = res.problem
    U = np.asarray(res.controller.d, dtype=float)
    assert_finite(U, "open-loop input")
    m, N = problem.system.input_dim, problem.horizon
    if m and problem.system.input_set is not None:
        P = problem.system.input_set
        for k in range(N):  # every input in U (up to the LP's tolerance, at the set's own scale)
            u = U[k * m:(k + 1) * m]
            assert P.contains(u, tol=1e-6 * max(1.0, float(np.max(np.abs(u))))), (k, u)


#: one instance per env id, reused across examples (an env is cheap to reset, slow to build)
_ENVS: Dict[str, Any] = {}
_ENV_IDS = ["sreach_gym/CwhRendezvous-v0", "sreach_gym/Anesthesia-v0", "sreach_gym/ChainOfIntegrators-v0",
            "sreach_gym/DubinsTube-v0", "sreach_gym/StochasticObstacles-v0"]


def _env(env_id: str, shielded: bool):
    key = f"{env_id}|{shielded}"
    if key not in _ENVS:
        import gymnasium as gym

        import sreach_gym  # noqa: F401  (registers the ids)

        env = gym.make(env_id)
        if shielded:
            from safety_filters import ShieldWrapper

            env = ShieldWrapper(env, method="chance-open", reset_budget="alpha")
        _ENVS[key] = env
    return _ENVS[key]


def _action(draw, m: int):
    """An action of length m: in the box, far outside it (up to 1e300), or corrupted (NaN,
    inf, complex, wrong shape, another type)."""
    return draw(maybe_corrupt(draw(real_arrays((m,))), 0.3))


class _Stepper:
    """Reset (seeded), take ``k`` well-formed steps, then the drawn action; returns the step's
    5-tuple. A callable so that a refusal of the drawn action is the call's outcome."""

    def __init__(self, env, seed: int, k: int, action):
        self.env, self.seed, self.k, self.action = env, seed, k, action
        self.__qualname__ = f"{type(env).__name__}.step"

    def __call__(self):
        env = self.env
        env.reset(seed=self.seed)
        space = env.action_space
        for _ in range(self.k):
            env.step(np.zeros(space.shape, dtype=space.dtype))
        return env.step(self.action)


def _step_calls(shielded: bool):
    env_ids = _ENV_IDS[:3] if shielded else _ENV_IDS  # the shielded N = 50 / obstacle envs are slow to build

    @st.composite
    def calls(draw):
        env = _env(draw(st.sampled_from(env_ids)), shielded)
        return Call(_Stepper(env, draw(st.integers(0, 2**16)), draw(st.integers(0, 3)),
                             _action(draw, int(env.action_space.shape[0]))))

    return calls()


def check_step(out):
    obs, reward, terminated, truncated, info = out
    assert_finite(obs, "observation")
    assert np.isfinite(reward), reward
    assert isinstance(terminated, bool) and isinstance(truncated, bool)
    for key in ("shield/executed_action", "shield/proposed_action"):
        if key in info:
            assert_finite(info[key], key)


@dataclass(frozen=True)
class EntryPoint:
    name: str
    calls: Any  # a strategy of Call
    check: Callable[[Any], None]


ENTRY_POINTS = [
    EntryPoint("Polytope", polytope_calls(), check_polytope),
    EntryPoint("Ellipsoid", ellipsoid_calls(), check_ellipsoid),
    EntryPoint("random vectors", random_vector_calls(), check_random_vector),
    EntryPoint("LinearSystem", system_calls(), check_system),
    EntryPoint("TargetTube", tube_calls(), check_tube),
    EntryPoint("ReachProblem", problem_calls(), check_problem),
    EntryPoint("sreach_fwd", fwd_calls(), check_fwd),
    EntryPoint("sreach_point", point_calls(), check_point),
    EntryPoint("env.step", _step_calls(shielded=False), check_step),
    EntryPoint("ShieldWrapper.step", _step_calls(shielded=True), check_step),
]


def entry_point(name: str) -> EntryPoint:
    for ep in ENTRY_POINTS:
        if ep.name == name:
            return ep
    raise KeyError(name)


__all__ = [
    "ALLOWED_ERRORS", "Call", "EntryPoint", "ENTRY_POINTS", "entry_point", "run_call", "refused_or", "assert_finite",
    "assert_probability", "scales", "real_arrays", "corrupt", "maybe_corrupt", "psd_matrices", "polytope_args",
    "polytopes", "random_vector_args", "random_vectors", "system_args", "systems", "tubes", "problems_and_states",
]
