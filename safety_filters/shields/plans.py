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
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


def _moment_blocks(mom):
    """The risk blocks of :func:`~safety_filters.reach.chance.affine_moments`' rows: tube rows
    (σ = 0 rows exact), input rows (σ = 0 rows within :data:`INPUT_TOL`), as in ``boole_risk``."""
    return [(mom["state_margin"], mom["state_sigma"], 0.0), (mom["input_margin"], mom["input_sigma"], INPUT_TOL)]


class Plan:
    """Interface of a plan for the remaining horizon from time ``t`` (see the module docstring)."""

    m: int
    t: int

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
        raise NotImplementedError

    def shift(self, data_t, x, u, x_next) -> Optional["Plan"]:
        raise NotImplementedError

    def controller(self, p: int):
        raise NotImplementedError

    def exact_risk(self, data_t, x) -> float:
        """R_t(π; x): exact Boole risk from x under the tail data ``data_t`` (states + inputs)."""
        return boole_risk(data_t, x, self.controller(data_t.p)).total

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
        return replace(self, U=U)  # a subclass keeps its own fields (ObstaclePlan's normals)

    def clip(self, lo, hi) -> "OpenLoopPlan":
        V = self.U.reshape(-1, self.m)
        if np.all(V >= lo) and np.all(V <= hi):
            return self
        return replace(self, U=np.minimum(np.maximum(V, lo), hi).reshape(-1))

    def blend(self, other: "OpenLoopPlan", theta: float) -> "OpenLoopPlan":
        if other.U.shape != self.U.shape:
            raise ValueError(f"blend: plans of {self.U.size} and {other.U.size} inputs")
        return replace(self, U=(1.0 - theta) * self.U + theta * other.U)

    def shift(self, data_t=None, x=None, u=None, x_next=None) -> Optional["OpenLoopPlan"]:
        if self.steps <= 1:
            return None
        return OpenLoopPlan(self.U[self.m:], self.m, self.t + 1)

    def controller(self, p: int) -> AffineController:
        return AffineController.open_loop(self.U, self.m, p)

    def exact_risk(self, data_t, x) -> float:
        return open_loop_risk(data_t, x, self.U)  # open loop: input rows are deterministic

    def risk_blocks(self, data_t, x):
        return [(data_t.open_loop_margins(x, self.U), data_t.sigma_open, 0.0),
                (data_t.q - data_t.P @ self.U, np.zeros(data_t.P.shape[0]), INPUT_TOL)]


@dataclass(frozen=True)
class AffinePlan(Plan):
    """U = M W + d over the remaining horizon (M causal, (2.23)); u_t = d[:m] is deterministic."""

    M: np.ndarray
    d: np.ndarray
    m: int
    p: int
    t: int = 0
    #: (σ_X, σ_U) of M on the tail data it was computed for (``affine_sigmas``); they do not
    #: depend on d, so plans that keep M (``with_first``, ``clip``, ``with_bias``) share them
    _sigmas: Optional[tuple] = field(default=None, compare=False, repr=False)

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
        return self.with_bias(d)

    def with_bias(self, d) -> "AffinePlan":
        """The plan with the same gain M (and its σ's) and the bias ``d``."""
        return AffinePlan(self.M, d, self.m, self.p, self.t, self._sigmas)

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
        return AffinePlan(self.M[m:, p:], self.d[m:] + self.M[m:, :p] @ w, m, p, self.t + 1)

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

    def exact_risk(self, data_t, x) -> float:
        return boole_risk(data_t, x, self, self._gain_sigmas(data_t)).total

    def risk_blocks(self, data_t, x):
        return _moment_blocks(affine_moments(data_t, x, self, self._gain_sigmas(data_t)))
