"""Discrete-time linear (time-varying) stochastic systems and their lifted matrices.

The model is (2.19) with a disturbance matrix,

    x_{k+1} = A_k x_k + B_k u_k + F_k w_k,      w_k i.i.d. (the system's ``disturbance``),

and, for a horizon N, the concatenated ("lifted") prediction (2.26)

    X = [x_1; ...; x_N] = Ā x_0 + H U + E W,     U = [u_0; ...; u_{N-1}],  W = [w_0; ...; w_{N-1}],

with the state-transition products of (3.3): block (t, s) of H is 𝒜(s+1, t+1) B_s where
𝒜(i, j) = A_{j-1} A_{j-2} ... A_i (the *later* matrix on the left). SReachTools accumulates
this product in the reverse order, which is only right when the A_k commute; the recursion
below (block row t = A_t · block row t-1, plus the new column B_t) cannot get it wrong.
"""

from __future__ import annotations

import copy
from typing import Optional, Sequence, Tuple, Union

import numpy as np
import scipy.linalg

from .validation import as_matrix, as_points, as_real_array, check_allocation, check_finite, check_positive_int

__all__ = ["LinearSystem", "c2d"]

MatrixSpec = Union[np.ndarray, Sequence[np.ndarray]]


def c2d(
    Ac, Bc=None, sampling_time: float = 1.0, Fc=None
) -> Tuple[np.ndarray, Optional[np.ndarray], Optional[np.ndarray]]:
    """Exact zero-order-hold discretisation of ẋ = A_c x + B_c u (+ F_c v).

    Uses the block matrix exponential (Van Loan):
    expm([[A_c, [B_c F_c]], [0, 0]] T) = [[A, [B F]], [0, I]], i.e. A = e^{A_c T} and
    B = ∫_0^T e^{A_c τ} dτ B_c. Returns ``(A, B, F)`` (``None`` for absent inputs).
    """
    Ac = as_matrix(Ac, "Ac")
    n = Ac.shape[0]
    if Ac.shape != (n, n):
        raise ValueError(f"Ac: expected a square matrix, got shape {Ac.shape}")
    T = float(sampling_time)
    if not np.isfinite(T) or T <= 0:
        raise ValueError(f"sampling_time: expected a positive number, got {sampling_time!r}")
    blocks = []
    if Bc is not None:
        blocks.append(as_matrix(Bc, "Bc", shape=(n, None)))
    if Fc is not None:
        blocks.append(as_matrix(Fc, "Fc", shape=(n, None)))
    G = np.hstack(blocks) if blocks else np.zeros((n, 0))
    q = G.shape[1]
    aug = np.zeros((n + q, n + q))
    aug[:n, :n] = Ac
    aug[:n, n:] = G
    Phi = scipy.linalg.expm(aug * T)
    A = Phi[:n, :n]
    Gd = Phi[:n, n:]
    B = F = None
    col = 0
    if Bc is not None:
        mB = blocks[0].shape[1]
        B = Gd[:, col : col + mB]
        col += mB
    if Fc is not None:
        F = Gd[:, col:]
    return A, B, F


def _matrix_sequence(spec, name: str, rows: Optional[int], cols: Optional[int]):
    """Return (list_of_matrices, is_time_varying). A 2-D array is time-invariant; a 3-D
    array or a list of 2-D arrays is one matrix per time step."""
    if callable(spec):
        raise TypeError(
            f"{name}: callables are not accepted; pass a list with one matrix per time step"
        )
    try:
        arr = np.asarray(spec)
        ragged = arr.dtype == object and arr.ndim == 1
    except ValueError:  # matrices of different shapes: checked one by one below
        arr, ragged = None, True
    if not ragged:
        arr = as_real_array(arr, name, "matrix")
    if ragged or arr.ndim == 3:
        mats = [as_matrix(M, f"{name}[{k}]", shape=(rows, cols)) for k, M in enumerate(spec)]
        if len(mats) == 0:
            raise ValueError(f"{name}: expected at least one matrix")
        first = mats[0].shape
        for k, M in enumerate(mats):
            if M.shape != first:
                raise ValueError(
                    f"{name}[{k}]: expected shape {first} like {name}[0], got {M.shape}"
                )
        return mats, True
    return [as_matrix(arr, name, shape=(rows, cols))], False


class LinearSystem:
    """Linear (time-varying) stochastic system x_{k+1} = A_k x_k + B_k u_k + F_k w_k.

    Parameters
    ----------
    A : (n, n) array or sequence of (n, n) arrays
        State matrix; a sequence makes the system time-varying (one matrix per step k).
    B : (n, m) array or sequence, optional
        Input matrix (``None``: an uncontrolled system, m = 0).
    input_set : Polytope, optional
        The input constraint set 𝒰 ⊂ R^m. Required when ``B`` is given.
    disturbance : RandomVector, optional
        Distribution of each w_k (i.i.d. over k). ``None``: a deterministic system.
    F : (n, p) array or sequence, optional
        Disturbance matrix; defaults to the identity when p = n.

    Examples
    --------
    >>> sys = LinearSystem(A, B, input_set=Polytope.box([-1], [1]),
    ...                    disturbance=Gaussian(np.zeros(2), 0.01 * np.eye(2)))
    >>> Abar, H, E = sys.lifted(5)      # X = Abar x0 + H U + E W
    """

    def __init__(
        self,
        A: MatrixSpec,
        B: Optional[MatrixSpec] = None,
        input_set=None,
        disturbance=None,
        F: Optional[MatrixSpec] = None,
    ):
        self._A, ltv_a = _matrix_sequence(A, "A", None, None)
        n = self._A[0].shape[0]
        if self._A[0].shape != (n, n):
            raise ValueError(f"A: expected square matrices, got shape {self._A[0].shape}")
        self.state_dim = n

        if B is None:
            if input_set is not None:
                raise ValueError("input_set: given without an input matrix B")
            self._B, ltv_b = [np.zeros((n, 0))], False
        else:
            self._B, ltv_b = _matrix_sequence(B, "B", n, None)
            if input_set is None:
                raise ValueError(
                    "input_set: required when an input matrix B is given (a Polytope in R^m)"
                )
        self.input_dim = self._B[0].shape[1]
        if input_set is not None:
            if not (hasattr(input_set, "A") and hasattr(input_set, "b") and hasattr(input_set, "dim")):
                raise TypeError(f"input_set: expected a Polytope, got {type(input_set).__name__}")
            if input_set.dim != self.input_dim:
                raise ValueError(
                    f"input_set: expected a set in R^{self.input_dim} (columns of B), "
                    f"got dimension {input_set.dim}"
                )
            if input_set.is_empty():
                raise ValueError("input_set: the input set is empty")
        self.input_set = input_set

        if disturbance is not None:
            for attr in ("mean", "cov", "sample", "dim"):
                if not hasattr(disturbance, attr):
                    raise TypeError(
                        f"disturbance: expected a RandomVector, got {type(disturbance).__name__}"
                    )
        self.disturbance = disturbance
        if disturbance is None:
            if F is not None:
                raise ValueError("F: given without a disturbance")
            self._F, ltv_f = [np.zeros((n, 0))], False
        elif F is None:
            if disturbance.dim != n:
                raise ValueError(
                    f"F: required because the disturbance has dimension {disturbance.dim} "
                    f"but the state has dimension {n}"
                )
            self._F, ltv_f = [np.eye(n)], False
        else:
            self._F, ltv_f = _matrix_sequence(F, "F", n, disturbance.dim)
        self.disturbance_dim = self._F[0].shape[1]

        lengths = {len(seq) for seq, tv in ((self._A, ltv_a), (self._B, ltv_b), (self._F, ltv_f)) if tv}
        if len(lengths) > 1:
            raise ValueError(
                f"A, B, F: time-varying sequences must have equal lengths, got {sorted(lengths)}"
            )
        self.max_horizon: Optional[int] = lengths.pop() if lengths else None
        self.is_time_varying = self.max_horizon is not None
        self._lift_cache = {}

    # ----------------------------------------------------------------- per-step matrices
    def _check_k(self, k: int) -> int:
        k = int(k)
        if k < 0:
            raise ValueError(f"k: expected a time index >= 0, got {k}")
        if self.max_horizon is not None and k >= self.max_horizon:
            raise ValueError(
                f"k: this time-varying system is defined for k < {self.max_horizon}, got {k}"
            )
        return k

    @staticmethod
    def _pick(seq, k):
        return seq[k] if len(seq) > 1 else seq[0]

    def state_matrix(self, k: int = 0) -> np.ndarray:
        """A_k."""
        return self._pick(self._A, self._check_k(k))

    def input_matrix(self, k: int = 0) -> np.ndarray:
        """B_k (n × m; m = 0 for an uncontrolled system)."""
        return self._pick(self._B, self._check_k(k))

    def disturbance_matrix(self, k: int = 0) -> np.ndarray:
        """F_k (n × p)."""
        return self._pick(self._F, self._check_k(k))

    @property
    def is_controlled(self) -> bool:
        return self.input_dim > 0

    @property
    def is_stochastic(self) -> bool:
        return self.disturbance is not None

    @property
    def is_gaussian(self) -> bool:
        return self.disturbance is not None and bool(getattr(self.disturbance, "is_gaussian", False))

    def check_horizon(self, N: int, name: str = "horizon") -> int:
        N = check_positive_int(N, name)
        if self.max_horizon is not None and N > self.max_horizon:
            raise ValueError(
                f"{name}: this time-varying system has {self.max_horizon} steps, got {N}"
            )
        return N

    # ----------------------------------------------------------------- dynamics
    def step(self, x, u=None, w=None, k: int = 0) -> np.ndarray:
        """x_{k+1} = A_k x + B_k u + F_k w, batched over rows of ``x`` (and ``u``, ``w``)."""
        x = as_real_array(x, "x")
        out = x @ self.state_matrix(k).T
        if self.input_dim:
            if u is None:
                raise ValueError("u: required for a controlled system")
            out = out + as_real_array(u, "u") @ self.input_matrix(k).T
        if self.disturbance_dim and w is not None:
            out = out + as_real_array(w, "w") @ self.disturbance_matrix(k).T
        return out

    def transition(self, i: int, j: int) -> np.ndarray:
        """𝒜(i, j) = A_{j-1} ⋯ A_i (3.3a); the identity when i = j."""
        if j < i:
            raise ValueError(f"transition: expected i <= j, got i={i}, j={j}")
        Phi = np.eye(self.state_dim)
        for k in range(i, j):
            Phi = self.state_matrix(k) @ Phi
        return Phi

    # ----------------------------------------------------------------- lifted matrices
    def lifted(self, N: int) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Lifted matrices (Ā, H, E) of (2.26) for horizon N, cached per N.

        Ā is (nN × n), H is (nN × mN), E is (nN × pN); block row t (0-based) predicts
        x_{t+1}: x_{t+1} = 𝒜(0, t+1) x_0 + Σ_{s≤t} 𝒜(s+1, t+1) (B_s u_s + F_s w_s).
        The returned arrays are read-only views shared by all callers.
        """
        N = self.check_horizon(N)
        if N in self._lift_cache:
            return self._lift_cache[N]
        n, m, p = self.state_dim, self.input_dim, self.disturbance_dim
        check_allocation(n * N * (n + m * N + p * N), "N",
                         f"the dense lifted matrices (Ā, H, E) of horizon {N} ({n * N} rows)")
        Abar = np.zeros((n * N, n))
        H = np.zeros((n * N, m * N))
        E = np.zeros((n * N, p * N))
        prev_A = np.eye(n)
        with np.errstate(over="ignore", invalid="ignore"):
            for t in range(N):
                At = self.state_matrix(t)
                r = slice(n * t, n * (t + 1))
                Abar[r] = At @ prev_A
                prev_A = Abar[r]
                if t > 0:
                    rp = slice(n * (t - 1), n * t)
                    # block row t = A_t · block row t-1 (columns s < t)   (3.3b)-(3.3c)
                    H[r, : m * t] = At @ H[rp, : m * t]
                    E[r, : p * t] = At @ E[rp, : p * t]
                H[r, m * t : m * (t + 1)] = self.input_matrix(t)
                E[r, p * t : p * (t + 1)] = self.disturbance_matrix(t)
        for M, name, what in ((Abar, "A", "the lifted state matrix (products A_t ... A_0)"),
                              (H, "B", "the lifted input matrix H"),
                              (E, "F", "the lifted disturbance matrix E")):
            check_finite(M, name, f"{what} for horizon {N}")
            M.setflags(write=False)
        self._lift_cache[N] = (Abar, H, E)
        return Abar, H, E

    def lifted_input_constraints(self, N: int) -> Tuple[np.ndarray, np.ndarray]:
        """(P, q) with U ∈ 𝒰^N ⇔ P U ≤ q (block-diagonal copies of the input set)."""
        N = self.check_horizon(N)
        if self.input_set is None:
            return np.zeros((0, 0)), np.zeros(0)
        q_rows = self.input_set.A.shape[0]
        check_allocation(q_rows * N * (self.input_dim * N + 1), "N",
                         f"the dense lifted input constraints of horizon {N}")
        P = np.kron(np.eye(N), self.input_set.A)
        q = np.tile(self.input_set.b, N)
        return P, q

    def lifted_disturbance(self, N: int):
        """Distribution of W = [w_0; ...; w_{N-1}] (N independent copies)."""
        N = self.check_horizon(N)
        if self.disturbance is None:
            raise ValueError("disturbance: this system is deterministic")
        return self.disturbance.iid(N)

    def lifted_mean_cov(self, x0, N: int, U=None) -> Tuple[np.ndarray, np.ndarray]:
        """Mean and covariance of X for a deterministic x0 and open-loop U (2.27)."""
        Abar, H, E = self.lifted(N)
        x0 = np.asarray(x0, dtype=float)
        mean = Abar @ x0
        if U is not None and self.input_dim:
            mean = mean + H @ np.asarray(U, dtype=float)
        if self.disturbance is None:
            return mean, np.zeros((mean.size, mean.size))
        W = self.lifted_disturbance(N)
        mean = mean + E @ W.mean
        cov = E @ W.cov @ E.T
        return mean, 0.5 * (cov + cov.T)

    def simulate_steps(self, x0, U, W, N: int) -> np.ndarray:
        """Step-by-step simulation (reference implementation, used to test ``lifted``).

        x0 (k, n), U (k, mN), W (k, pN) → states (k, N+1, n) including x0.
        """
        x0, _ = as_points(x0, "x0", self.state_dim)
        k = x0.shape[0]
        U = np.asarray(U, dtype=float).reshape(k, N, self.input_dim)
        W = np.asarray(W, dtype=float).reshape(k, N, self.disturbance_dim)
        out = np.empty((k, N + 1, self.state_dim))
        out[:, 0] = x0
        for t in range(N):
            out[:, t + 1] = self.step(out[:, t], U[:, t], W[:, t], k=t)
        return out

    def __repr__(self) -> str:
        kind = "LTV" if self.is_time_varying else "LTI"
        dist = type(self.disturbance).__name__ if self.disturbance is not None else "none"
        return (
            f"LinearSystem({kind}, n={self.state_dim}, m={self.input_dim}, "
            f"p={self.disturbance_dim}, disturbance={dist})"
        )

    def with_disturbance(self, disturbance) -> "LinearSystem":
        """The same system with another disturbance law of the same dimension (the lifted
        matrices are shared; the lifted disturbance is rebuilt)."""
        for attr in ("mean", "cov", "sample", "dim"):
            if not hasattr(disturbance, attr):
                raise TypeError(f"disturbance: expected a RandomVector, got {type(disturbance).__name__}")
        if self.disturbance_dim == 0:
            raise ValueError("disturbance: the system has no disturbance input (F has no columns)")
        if disturbance.dim != self.disturbance_dim:
            raise ValueError(f"disturbance: expected dimension {self.disturbance_dim} (the columns of F), "
                             f"got {disturbance.dim}")
        out = copy.copy(self)
        out.disturbance = disturbance
        out._lift_cache = dict(self._lift_cache)  # (Ā, H, E) only: they do not depend on the law
        return out

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_lift_cache"] = {}
        return state
