r"""Plans: what a shield holds between steps — a controller for the remaining horizon.

A plan from time t is the rest of a certified controller: an open-loop input sequence
(:class:`OpenLoopPlan`, U_t = (u_t, …, u_{N−1})) or an affine disturbance-feedback controller
(:class:`AffinePlan`, U_t = M_t W_t + d_t with causal M_t). Every plan answers the same
questions, so a shield's bookkeeping (:mod:`.base`) never looks inside one:

- :meth:`~Plan.first_input` — u_t (deterministic for both kinds);
- :meth:`~Plan.with_first` — the same plan with another first input (the shield's cheap
  accept path: the agent's proposal followed by the previous plan's remainder);
- :meth:`~Plan.clip` — the plan with its deterministic inputs in the input box (what is
  executed is what is verified);
- :meth:`~Plan.shift` — the remainder from t+1 after u_t was applied and x_{t+1} observed
  (affine plans fold the recovered w_t into their bias, :meth:`AffineController.shifted`);
- :meth:`~Plan.exact_risk` — the exact Boole risk R_t(π; x_t) from x_t: Σ exact Gaussian
  tails of the tube rows (and, for feedback plans, of the input rows at times > t) —
  :func:`~safety_filters.reach.chance.boole_risk`, never the PWA bound.

Plans are immutable values (``numpy`` arrays marked read-only), so they can be shared,
pickled and compared.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Optional

import numpy as np

from sreach_gym.models import AffineController
from safety_filters.reach.chance import INPUT_TOL, affine_moments, affine_sigmas, boole_risk, open_loop_risk

__all__ = ["Plan", "OpenLoopPlan", "AffinePlan"]


def _frozen(a) -> np.ndarray:
    """A read-only float64 array of ``a`` (no copy when it already is one: plans share arrays)."""
    if isinstance(a, np.ndarray) and a.dtype == np.float64 and not a.flags.writeable:
        return a
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


def _moment_blocks(mom):
    """The risk blocks of :func:`~safety_filters.reach.chance.affine_moments`' rows: tube rows
    (σ = 0 rows exact), input rows (σ = 0 rows within :data:`INPUT_TOL`), as in ``boole_risk``."""
    return [(mom["state_margin"], mom["state_sigma"], 0.0), (mom["input_margin"], mom["input_sigma"], INPUT_TOL)]


_FLOAT64 = np.dtype(np.float64)  # numpy's one native float64 dtype object


def _owned(a) -> np.ndarray:
    """A float64 vector the caller just made (no other reference): frozen in place, no copy."""
    if type(a) is np.ndarray and a.ndim == 1 and a.dtype is _FLOAT64:  # (native float64; the step path: ~0.1 µs)
        a.setflags(write=False)
        return a
    return _frozen(a).reshape(-1)


class Plan:
    """Interface of a plan for the remaining horizon from time ``t`` (see the module docstring)."""

    #: whether :meth:`shift` reads the data of time t (feedback plans fold w_t in)
    shift_reads_data = True

    m: int
    t: int

    def _replaced(self, name: str, value) -> "Plan":
        """A copy with the field ``name`` replaced, without re-validation: for the step path,
        where the new field is made by the plan's own methods (shape known, array frozen)."""
        new = object.__new__(type(self))
        state = new.__dict__
        state.update(self.__dict__)
        state[name] = value
        return new

    @property
    def steps(self) -> int:
        """Number of inputs left (N − t)."""
        raise NotImplementedError

    def first_input(self) -> np.ndarray:
        raise NotImplementedError

    def with_first(self, u) -> "Plan":
        raise NotImplementedError

    def clip(self, lo, hi) -> "Plan":
        raise NotImplementedError

    def blend(self, other: "Plan", theta: float) -> "Plan":
        """(1 − θ)·self + θ·other: the plans' free parts interpolated, everything else (a
        feedback gain, linearisation normals) kept from ``self``."""
        return self.with_free((1.0 - theta) * self.free + theta * other.free)

    @property
    def free(self) -> np.ndarray:
        """The plan's free part d: the vector the step problems optimise (open-loop inputs U,
        or an affine plan's bias); its first m entries are u_t."""
        raise NotImplementedError

    def with_free(self, d) -> "Plan":
        """The same kind of plan with the free part ``d`` (gain, normals … kept)."""
        raise NotImplementedError

    #: the field that holds :attr:`free` (the step path's :meth:`with_fresh_free` replaces it)
    _free_field = ""

    def with_fresh_free(self, d: np.ndarray) -> "Plan":
        """:meth:`with_free` for the step path's compiled kernels' output: ``d`` a float64 vector
        of :attr:`free`'s size that nothing else will write (frozen in place; not re-checked)."""
        d.setflags(write=False)
        return self._replaced(self._free_field, d)

    def shift(self, data_t, x, u, x_next) -> Optional["Plan"]:
        raise NotImplementedError

    def controller(self, p: int):
        raise NotImplementedError

    def exact_risk(self, data_t, x, risk_model=None) -> float:
        """R_t(π; x): exact Boole risk from x under the tail data ``data_t`` (states + inputs),
        or the bound of another risk model (:mod:`safety_filters.reach.risk_models`)."""
        return boole_risk(data_t, x, self.controller(data_t.p), risk_model=risk_model).total

    def risk_blocks(self, data_t, x):
        """The rows behind :meth:`exact_risk` as blocks (margin, σ, tolerance of the σ = 0 rows):
        R_t = Σ over blocks of Σ :func:`~safety_filters.reach.chance.gaussian_tail`. The margins
        are affine in the plan's free part (U, or d with the gain kept) and the σ's do not
        depend on it, so along a segment of plans they interpolate linearly (the shields'
        segment search, :meth:`Shield._blend <safety_filters.shields.base.Shield._blend>`)."""
        return _moment_blocks(affine_moments(data_t, x, self.controller(data_t.p)))


@dataclass(frozen=True)
class OpenLoopPlan(Plan):
    """U = (u_t, …, u_{N−1}) as one vector of length m (N − t)."""

    shift_reads_data = False  # the remainder is U[m:]
    _free_field = "U"

    U: np.ndarray
    m: int
    t: int = 0

    def __post_init__(self):
        object.__setattr__(self, "U", _frozen(self.U).reshape(-1))
        if self.U.size % self.m:
            raise ValueError(f"plan: {self.U.size} inputs is not a multiple of m = {self.m}")

    @property
    def steps(self) -> int:
        return self.U.size // self.m

    def first_input(self) -> np.ndarray:
        return self.U[: self.m].copy()

    def with_first(self, u) -> "OpenLoopPlan":
        U = np.array(self.U)
        U[: self.m] = u
        return self.with_free(U, owned=True)

    def clip(self, lo, hi) -> "OpenLoopPlan":
        V = self.U.reshape(-1, self.m)
        W = np.minimum(np.maximum(V, lo), hi)
        if np.array_equal(W, V):
            return self
        return self.with_free(W.reshape(-1), owned=True)

    def blend(self, other: "OpenLoopPlan", theta: float) -> "OpenLoopPlan":
        if other.U.shape != self.U.shape:
            raise ValueError(f"blend: plans of {self.U.size} and {other.U.size} inputs")
        return self.with_free((1.0 - theta) * self.U + theta * other.U)

    @property
    def free(self) -> np.ndarray:
        return self.U

    def with_free(self, d, owned: bool = False) -> "OpenLoopPlan":
        """The plan with inputs ``d`` (``owned``: d is a fresh array nobody else holds — frozen
        in place, no copy); a subclass keeps its own fields (ObstaclePlan's normals)."""
        d = _owned(d) if owned else _frozen(d).reshape(-1)
        if d.shape != self.U.shape:
            raise ValueError(f"plan: expected {self.U.size} inputs, got shape {d.shape}")
        return self._replaced("U", d)

    def shift(self, data_t=None, x=None, u=None, x_next=None) -> Optional["OpenLoopPlan"]:
        U, m = self.U, self.m
        if U.size <= m:  # (one step left)
            return None
        if type(self) is not OpenLoopPlan:  # a subclass's fields (ObstaclePlan's normals) belong to time t
            return OpenLoopPlan(U[m:], m, self.t + 1)
        new = object.__new__(OpenLoopPlan)
        state = new.__dict__
        state.update(self.__dict__)
        state["U"], state["t"] = U[m:], self.t + 1  # (a view of a read-only array is read-only)
        return new

    def controller(self, p: int) -> AffineController:
        return AffineController.open_loop(self.U, self.m, p)

    def exact_risk(self, data_t, x, risk_model=None) -> float:
        return open_loop_risk(data_t, x, self.U, risk_model)  # open loop: input rows are deterministic

    def risk_blocks(self, data_t, x):
        return [(data_t.open_loop_margins(x, self.U), data_t.sigma_open, 0.0),
                (data_t.q - data_t.P @ self.U, np.zeros(data_t.P.shape[0]), INPUT_TOL)]


@dataclass(frozen=True)
class AffinePlan(Plan):
    """U = M W + d over the remaining horizon (M causal, (2.23)); u_t = d[:m] is deterministic."""

    _free_field = "d"

    M: np.ndarray
    d: np.ndarray
    m: int
    p: int
    t: int = 0
    #: (σ_X, σ_U) of M on the tail data it was computed for (``affine_sigmas``); they do not
    #: depend on d, so plans that keep M (``with_first``, ``clip``, ``with_bias``) share them
    _sigmas: Optional[tuple] = field(default=None, compare=False, repr=False)
    #: a hashable name of the gain (e.g. the shield's fixed gain and this plan's time), kept by
    #: the plans that keep M and advanced by ``shift``: the shields key their per-step rows by it
    gain_key: Optional[tuple] = field(default=None, compare=False, repr=False)

    def __post_init__(self):
        object.__setattr__(self, "M", _frozen(self.M))
        object.__setattr__(self, "d", _frozen(self.d).reshape(-1))
        k = self.d.size // self.m
        if self.M.shape != (self.m * k, self.p * k):
            raise ValueError(f"plan: expected M of shape {(self.m * k, self.p * k)}, got {self.M.shape}")

    @classmethod
    def open_loop(cls, U, m: int, p: int, t: int = 0) -> "AffinePlan":
        U = np.asarray(U, dtype=float).reshape(-1)
        k = U.size // m
        return cls(np.zeros((m * k, p * k)), U, m, p, t)

    @property
    def steps(self) -> int:
        return self.d.size // self.m

    def first_input(self) -> np.ndarray:
        return self.d[: self.m].copy()

    def with_first(self, u) -> "AffinePlan":
        d = np.array(self.d)
        d[: self.m] = u
        return self.with_bias(d, owned=True)

    def with_bias(self, d, owned: bool = False) -> "AffinePlan":
        """The plan with the same gain M (and its σ's) and the bias ``d`` (``owned``: see
        :meth:`OpenLoopPlan.with_free`)."""
        d = _owned(d) if owned else _frozen(d).reshape(-1)
        if d.shape != self.d.shape:
            raise ValueError(f"plan: expected a bias of {self.d.size} entries, got shape {d.shape}")
        return self._replaced("d", d)

    @property
    def free(self) -> np.ndarray:
        return self.d

    def with_free(self, d, owned: bool = False) -> "AffinePlan":
        return self.with_bias(d, owned)

    def blend(self, other: "AffinePlan", theta: float) -> "AffinePlan":
        """Biases interpolated; the gain (and its σ's) is self's — the shields blend plans of
        one fixed gain, where the result is exactly the segment between them."""
        if other.d.shape != self.d.shape:
            raise ValueError(f"blend: plans of {self.d.size} and {other.d.size} inputs")
        return self.with_bias((1.0 - theta) * self.d + theta * other.d)

    def clip(self, lo, hi) -> "AffinePlan":
        u = np.minimum(np.maximum(self.d[: self.m], lo), hi)
        return self if np.array_equal(u, self.d[: self.m]) else self.with_first(u)

    def shift(self, data_t, x, u, x_next) -> Optional["AffinePlan"]:
        """The remainder from t+1: w_t = F_t⁺(x_{t+1} − A_t x_t − B_t u_t) (exact for F_t of full
        column rank) folded into the bias: d' = d[m:] + M[m:, :p] w_t."""
        if self.steps <= 1:
            return None
        m, p = self.m, self.p
        Fpinv = data_t.memo("F0-pinv", lambda: np.linalg.pinv(data_t.disturbance_matrices[0]))
        w = Fpinv @ (np.asarray(x_next, float) - data_t.state_matrices[0] @ x - data_t.input_matrices[0] @ u)
        key = None if self.gain_key is None else self.gain_key[:-1] + (self.gain_key[-1] + 1,)
        return AffinePlan(self.M[m:, p:], self.d[m:] + self.M[m:, :p] @ w, m, p, self.t + 1, None, key)

    def controller(self, p: Optional[int] = None) -> AffineController:
        return AffineController(self.M, self.d, self.m, self.p)

    def __getstate__(self):  # the σ's are recomputed after unpickling (they reference tail data)
        state = dict(self.__dict__)
        state["_sigmas"] = None
        return state

    def __setstate__(self, state):
        for k, v in state.items():
            object.__setattr__(self, k, v)

    def _gain_sigmas(self, data_t):
        sig = self._sigmas
        if sig is None or sig[0] is not data_t:  # σ's belong to one tail data (one time t)
            sig = (data_t, affine_sigmas(data_t, self.M))
            object.__setattr__(self, "_sigmas", sig)
        return sig[1]

    def exact_risk(self, data_t, x, risk_model=None) -> float:
        return boole_risk(data_t, x, self, self._gain_sigmas(data_t), risk_model).total

    def risk_blocks(self, data_t, x):
        return _moment_blocks(affine_moments(data_t, x, self, self._gain_sigmas(data_t)))
