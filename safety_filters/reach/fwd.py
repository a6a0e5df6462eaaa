"""Forward stochastic reachability (§3.4, §6.2.3): ``sreach_fwd``.

For the linear system (2.19) with a known open-loop input sequence (or an affine disturbance
feedback U = M W + d), the state at time k is an affine function of x_0 and W (3.2):

    x_k = 𝒜(0, k) x_0 + 𝒞_U(k) U + 𝒞_W(k) W,

so its distribution is known exactly: Gaussian when x_0 and w are Gaussian (Theorem 1,
(2.25)), and otherwise the affine image of the disturbance distribution, whose
characteristic function is (3.6). Probabilities of polytopes are computed by Genz's
quasi-Monte Carlo integration (Gaussian case), by Monte Carlo with a Hoeffding error bound
(any disturbance), or by characteristic-function inversion for box targets (3.6).

Modes (SReachTools' names):

- ``"state-stoch"``  → the distribution of x_k
- ``"concat-stoch"`` → the distribution of [x_0; x_1; ...; x_k]
- ``"state-prob"``   → (P{x_k ∈ target}, distribution of x_k)
- ``"concat-prob"``  → (P{x_j ∈ T_j, j = 0..k}, distribution of [x_0; ...; x_k])

Unlike SReachTools, controlled systems are allowed with ``inputs=`` (a known input
sequence or an ``AffineController``), and non-Gaussian disturbances are supported.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np

from sreach_gym.models import AffineController, Gaussian, LinearSystem, Polytope, ReachProblem, TargetTube
from sreach_gym.models.validation import as_generator, as_vector, check_finite, check_probability, satisfies
from sreach_gym.models.random_vectors import RandomVector, concatenate

from .charfun import box_probability_from_cf
from .genz import gaussian_polytope_probability

__all__ = ["ForwardProbability", "sreach_fwd", "hoeffding_samples"]

MODES = ("state-stoch", "concat-stoch", "state-prob", "concat-prob")
METHODS = ("auto", "genz", "monte-carlo", "char-fn")


@dataclass(frozen=True)
class ForwardProbability:
    """A probability with its error.

    ``error`` is Genz's Student-t error bound (``"genz"``), the Hoeffding half-width at confidence
    1 − ``failure_probability`` (``"monte-carlo"``), or the refinement difference
    (``"char-fn"``). ``lower`` is the conservative value any lower bound may use.
    """

    probability: float
    error: float
    method: str
    n_samples: int = 0

    @property
    def lower(self) -> float:
        return max(self.probability - self.error, 0.0)

    @property
    def upper(self) -> float:
        return min(self.probability + self.error, 1.0)

    def __float__(self) -> float:
        return float(self.probability)


def hoeffding_samples(accuracy: float, failure_probability: float) -> int:
    """n with P{|p̂ − p| ≥ accuracy} ≤ 2 exp(−2 n accuracy²) ≤ failure_probability."""
    return int(math.ceil(math.log(2.0 / failure_probability) / (2.0 * accuracy**2)))



def _check_time(k) -> int:
    """The target time k: an integer >= 0 (a float with an integer value is accepted)."""
    if isinstance(k, bool) or not isinstance(k, (int, np.integer, float, np.floating)):
        raise TypeError(f"k: expected an integer time >= 0, got {k!r}")
    if not (math.isfinite(k) and float(k).is_integer() and k >= 0):
        raise ValueError(f"k: expected an integer time >= 0, got {k!r}")
    return int(k)


def _check_inputs(system, inputs, k: int):
    """Validate ``inputs`` for a horizon k (also when k = 0 and they are not used)."""
    m, p = system.input_dim, system.disturbance_dim
    if not m:
        if inputs is not None:
            raise ValueError("inputs: given for an uncontrolled system")
        return None
    if inputs is None:
        if k > 0:
            raise ValueError(
                "inputs: required for a controlled system (an open-loop input sequence "
                "u_0..u_{k-1} of length m·k, or an AffineController)"
            )
        return None
    if isinstance(inputs, AffineController):
        if inputs.horizon < k or inputs.input_dim != m or inputs.disturbance_dim != p:
            raise ValueError(f"inputs: expected a controller with horizon >= {k}, m = {m}, p = {p}")
        return inputs
    U = as_vector(inputs, "inputs")
    if U.size < m * k:
        raise ValueError(f"inputs: expected at least {m * k} numbers (m·k), got {U.size}")
    return U


def _affine_pieces(system, k: int, inputs):
    """(Φ_k (n×n), c_U (n,), C_W (n×pk)) with x_k = Φ_k x0 + c_U + C_W W_{0:k}, for all j ≤ k
    stacked: returns (Abar (nk×n), offset (nk,), Ew (nk×pk)); ``inputs`` already checked."""
    n, m, p = system.state_dim, system.input_dim, system.disturbance_dim
    Abar, H, E = system.lifted(k)
    offset = np.zeros(n * k)
    Ew = np.array(E)
    with np.errstate(over="ignore", invalid="ignore"):
        if isinstance(inputs, AffineController):
            d = inputs.d[: m * k]
            Mk = inputs.M[: m * k, : p * k]  # causal, so truncation is exact
            offset = H @ d
            Ew = E + H @ Mk
        elif inputs is not None:
            offset = H @ inputs[: m * k]
    check_finite(offset, "inputs", "the input's contribution H U to the state")
    check_finite(Ew, "inputs", "the feedback's disturbance map E + H M")
    return np.asarray(Abar), offset, Ew


def _distribution(system, x0, k: int, inputs, concat: bool):
    """Distribution of x_k (or of [x_0; ...; x_k] when ``concat``) as a RandomVector, plus
    (x0_deterministic, x0_vector_or_None)."""
    n = system.state_dim
    random_x0 = isinstance(x0, RandomVector)
    if random_x0:
        if x0.dim != n:
            raise ValueError(f"x0: expected a random vector of dimension {n}, got {x0.dim}")
        x0_vec = None
    else:
        x0_vec = as_vector(x0, "x0", dim=n)
    if k == 0:
        base = x0 if random_x0 else Gaussian(x0_vec, np.zeros((n, n)))
        return base, x0_vec
    if system.disturbance is None:
        raise ValueError("system: forward stochastic reachability needs a stochastic system (disturbance)")
    Abar, offset, Ew = _affine_pieces(system, k, inputs)
    if concat:
        Abar = np.vstack([np.eye(n), Abar])
        offset = np.concatenate([np.zeros(n), offset])
        Ew = np.vstack([np.zeros((n, Ew.shape[1])), Ew])
    else:
        Abar, offset, Ew = Abar[-n:], offset[-n:], Ew[-n:]
    W = system.lifted_disturbance(k)
    if random_x0:
        joint = concatenate([x0, W])
        return joint.affine(np.hstack([Abar, Ew]), offset), None
    with np.errstate(over="ignore", invalid="ignore"):
        shift = Abar @ x0_vec + offset
    check_finite(shift, "x0", "the mean of the state (Ā x0 + H U)")
    return W.affine(Ew, shift), x0_vec


def _check_target(mode: str, target, n: int, k: int) -> None:
    """The target of a ``*-prob`` mode (``None`` for the ``*-stoch`` modes)."""
    if mode.endswith("stoch"):
        if target is not None:
            raise ValueError(f"target: not used by mode {mode!r} (use {mode[:-5] + 'prob'!r})")
        return
    if mode == "state-prob":
        if not isinstance(target, Polytope):
            raise TypeError(f"target: expected a Polytope for 'state-prob', got {type(target).__name__}")
        if target.dim != n:
            raise ValueError(f"target: expected a set in R^{n}, got dimension {target.dim}")
        if target.is_empty():
            raise ValueError("target: the target set is empty")
        return
    if not isinstance(target, TargetTube):
        raise TypeError(f"target: expected a TargetTube for 'concat-prob', got {type(target).__name__}")
    if target.dim != n:
        raise ValueError(f"target: expected a tube in R^{n}, got dimension {target.dim}")
    if len(target) < k + 1:
        raise ValueError(f"target: expected a tube with at least k + 1 = {k + 1} sets, got {len(target)}")


def _probability(rv, G, h, method, accuracy, rng, failure_probability, box=None):
    """P{G x ≤ h} for x ~ rv."""
    if method == "auto":
        method = "genz" if isinstance(rv, Gaussian) else "monte-carlo"
    if method == "genz":
        if not isinstance(rv, Gaussian):
            raise ValueError("method: 'genz' needs a Gaussian distribution; use 'monte-carlo' or 'char-fn'")
        res = gaussian_polytope_probability(G, h, rv.mean, rv.cov, accuracy=accuracy, rng=rng)
        return ForwardProbability(float(res.probability), float(res.error), "genz", int(res.n_points))
    if method == "monte-carlo":
        n = hoeffding_samples(accuracy, failure_probability)
        gen = as_generator(rng)
        hits = 0
        chunk = 100_000
        for start in range(0, n, chunk):
            kk = min(chunk, n - start)
            x = rv.sample(kk, gen)
            with np.errstate(over="ignore", invalid="ignore"):
                gx = x @ G.T
            # plain products when finite; the overflow-free membership only when they are not
            inside = np.all(gx <= h, axis=1) if np.all(np.isfinite(gx)) else satisfies(x, G, h)
            hits += int(np.count_nonzero(inside))
        return ForwardProbability(hits / n, accuracy, "monte-carlo", n)
    if method == "char-fn":
        if box is None:
            raise ValueError("method: 'char-fn' needs an axis-aligned box target (state-prob)")
        lower, upper = box
        std = np.sqrt(np.maximum(np.diag(rv.cov), 0.0))
        res = box_probability_from_cf(rv.characteristic_function, lower, upper, rv.mean, std, accuracy=accuracy,
                                      log_concave=bool(rv.is_log_concave))
        return ForwardProbability(res.probability, res.error, "char-fn", res.n_points)
    raise ValueError(f"method: expected 'auto', 'genz', 'monte-carlo' or 'char-fn', got {method!r}")


def sreach_fwd(
    mode: str,
    system,
    x0,
    k: int,
    target=None,
    *,
    inputs=None,
    accuracy: Optional[float] = None,
    method: str = "auto",
    rng=None,
    failure_probability: float = 1e-6,
):
    """Forward stochastic reachability of ``system`` from ``x0`` at time ``k``.

    Parameters
    ----------
    mode : {"state-stoch", "concat-stoch", "state-prob", "concat-prob"}
    system : LinearSystem
    x0 : (n,) array or RandomVector
        Deterministic or random initial state.
    k : int
        Target time (≥ 0; within the horizon of a time-varying system).
    target : Polytope (``state-prob``) or TargetTube (``concat-prob``, length ≥ k + 1)
    inputs : (m·k,) array or AffineController, optional
        Known inputs (required when the system is controlled).
    accuracy : float, optional
        Target error: default 1e-3 (``genz``, ``char-fn``), 1e-2 (``monte-carlo``).
    method : {"auto", "genz", "monte-carlo", "char-fn"}
        ``auto``: Genz for Gaussian distributions, Monte Carlo otherwise.
    rng : numpy.random.Generator, int or None
    failure_probability : float
        Hoeffding confidence level for Monte Carlo: P{``|p̂ − p|`` ≥ accuracy} ≤ this.

    Returns
    -------
    RandomVector for the ``*-stoch`` modes; ``(ForwardProbability, RandomVector)`` for the
    ``*-prob`` modes.
    """
    # every argument is validated before any shortcut (k = 0, x_0 outside T_0)
    if not isinstance(mode, str) or mode not in MODES:
        raise ValueError(f"mode: expected one of {MODES}, got {mode!r}")
    if not isinstance(system, LinearSystem):
        hint = (" (pass problem.system, and problem.tube as the target of 'concat-prob')"
                if isinstance(system, ReachProblem) else "")
        raise TypeError(f"system: expected a LinearSystem, got {type(system).__name__}{hint}")
    k = _check_time(k)
    if k > 0:
        system.check_horizon(k, "k")
    if not isinstance(method, str) or method not in METHODS:
        raise ValueError(f"method: expected one of {METHODS}, got {method!r}")
    if accuracy is not None:
        accuracy = check_probability(accuracy, "accuracy")
    failure_probability = check_probability(failure_probability, "failure_probability")
    rng = as_generator(rng)
    inputs = _check_inputs(system, inputs, k)
    _check_target(mode, target, system.state_dim, k)
    concat = mode.startswith("concat")
    rv, x0_vec = _distribution(system, x0, k, inputs, concat)
    if mode.endswith("stoch"):
        return rv
    if accuracy is None:
        accuracy = 1e-2 if method == "monte-carlo" or (method == "auto" and not isinstance(rv, Gaussian)) else 1e-3
    n = system.state_dim

    if mode == "state-prob":
        if k == 0 and x0_vec is not None:
            return ForwardProbability(float(target.contains(x0_vec)), 0.0, "exact"), rv
        return _probability(rv, target.A, target.b, method, accuracy, rng, failure_probability, target.box_bounds()), rv

    # concat-prob: x_j ∈ T_j for j = 0..k
    if x0_vec is not None:
        # x_0 is known: check T_0 directly and integrate x_1..x_k only (no singular block)
        if not target.contains_initial(x0_vec):
            return ForwardProbability(0.0, 0.0, "exact"), rv
        if k == 0:
            return ForwardProbability(1.0, 0.0, "exact"), rv
        G, h, _ = target.stacked(1, k)
        sub = rv.affine(np.eye((k + 1) * n)[n:])  # drop the x_0 block
        return _probability(sub, G, h, method, accuracy, rng, failure_probability), rv
    G, h, _ = target.stacked(0, k)
    return _probability(rv, G, h, method, accuracy, rng, failure_probability), rv
