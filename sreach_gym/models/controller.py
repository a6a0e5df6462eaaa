"""Affine disturbance-feedback controllers U = M W + d (2.23), open loop as the M = 0 case.

One type serves every point method: chance-open, genzps-open, particle and voronoi return
``M = 0``; chance-affine returns a causal M (strictly block lower triangular, so u_t depends
on w_0..w_{t-1} only, (2.24)). Shields, the simulator and the envs all consume this type.
"""

from __future__ import annotations

from typing import Optional

import numpy as np

from .validation import as_matrix, as_points, as_real_array, as_vector, check_positive_int

__all__ = ["AffineController"]


class AffineController:
    """U = M W + d over a horizon N.

    Parameters
    ----------
    M : (mN, pN) array
        Disturbance-feedback gain; must be strictly block lower triangular (causal).
    d : (mN,) array
        Bias (the open-loop input sequence when M = 0).
    input_dim, disturbance_dim : int
        m and p.
    """

    def __init__(self, M, d, input_dim: int, disturbance_dim: int, *, causality_tol: float = 1e-9):
        self.input_dim = check_positive_int(input_dim, "input_dim", minimum=0)
        self.disturbance_dim = check_positive_int(disturbance_dim, "disturbance_dim", minimum=0)
        d = as_real_array(d, "d", "vector")
        d = as_vector(d, "d") if d.size else np.zeros(0)
        m, p = self.input_dim, self.disturbance_dim
        if m == 0:
            N = 0 if d.size == 0 else None
            if N is None:
                raise ValueError("d: expected an empty vector for input_dim = 0")
        else:
            if d.size % m:
                raise ValueError(f"d: length {d.size} is not a multiple of input_dim = {m}")
            N = d.size // m
        self.horizon = N
        M = np.zeros((m * N, p * N)) if M is None else np.array(as_matrix(M, "M", shape=(m * N, p * N)))
        for t in range(N):
            blk = M[m * t : m * (t + 1), p * t :]
            if blk.size and np.max(np.abs(blk)) > causality_tol * max(1.0, np.max(np.abs(M))):
                raise ValueError(
                    f"M: not causal — block row {t} has nonzero gains on w_{t}..w_{N - 1} "
                    "(M must be strictly block lower triangular, (2.23b))"
                )
            blk[...] = 0.0
        self.M = M
        self.d = d
        for arr in (self.M, self.d):
            arr.setflags(write=False)

    @classmethod
    def open_loop(cls, U, input_dim: int, disturbance_dim: int) -> "AffineController":
        """The open-loop controller U (M = 0)."""
        U = as_vector(U, "U")
        return cls(None, U, input_dim, disturbance_dim)

    @property
    def is_open_loop(self) -> bool:
        return not np.any(self.M)

    def input(self, t: int, disturbances_so_far=None) -> np.ndarray:
        """u_t = d_t + Σ_{s<t} M_{t,s} w_s (2.24).

        ``disturbances_so_far``: w_0..w_{t-1} as (t, p) or flat (t·p,); ignored for open loop.
        """
        if not 0 <= t < self.horizon:
            raise ValueError(f"t: expected 0 <= t < {self.horizon}, got {t}")
        m, p = self.input_dim, self.disturbance_dim
        u = np.array(self.d[m * t : m * (t + 1)])
        if t > 0 and not self.is_open_loop:
            if disturbances_so_far is None:
                raise ValueError(f"disturbances_so_far: required for a feedback controller at t={t}")
            w = as_vector(as_real_array(disturbances_so_far, "disturbances_so_far").reshape(-1), "disturbances_so_far")
            if w.size != p * t:
                raise ValueError(
                    f"disturbances_so_far: expected {t} disturbances of dimension {p} "
                    f"({p * t} numbers), got {w.size}"
                )
            u = u + self.M[m * t : m * (t + 1), : p * t] @ w
        return u

    def inputs(self, W) -> np.ndarray:
        """U = M W + d for a batch of disturbance sequences W (k, pN) → (k, mN)."""
        W, single = as_points(W, "W", self.disturbance_dim * self.horizon)
        U = np.broadcast_to(self.d, (W.shape[0], self.d.size)).copy()
        if not self.is_open_loop:
            U += W @ self.M.T
        return U[0] if single else U

    def input_mean_cov(self, disturbance_W) -> tuple:
        """Mean and covariance of U for a random W (2.28)."""
        mu = self.M @ disturbance_W.mean + self.d
        cov = self.M @ disturbance_W.cov @ self.M.T
        return mu, cov

    def shifted(self, steps: int = 1, observed=None) -> "AffineController":
        """The remainder of the plan after ``steps`` steps (receding horizon).

        With the observed disturbances w_0..w_{steps-1} the feedback on them is folded into
        the bias, so the remaining controller acts on w_steps..w_{N-1} only.
        """
        m, p, N = self.input_dim, self.disturbance_dim, self.horizon
        if not 0 < steps < N:
            raise ValueError(f"steps: expected 0 < steps < {N}, got {steps}")
        d = np.array(self.d[m * steps :])
        if not self.is_open_loop:
            if observed is None:
                raise ValueError("observed: the disturbances seen so far are needed to shift a feedback plan")
            w = as_vector(as_real_array(observed, "observed").reshape(-1), "observed")
            if w.size != p * steps:
                raise ValueError(f"observed: expected {p * steps} numbers, got {w.size}")
            d += self.M[m * steps :, : p * steps] @ w
        M = self.M[m * steps :, p * steps :]
        return AffineController(M, d, m, p)

    def __repr__(self) -> str:
        kind = "open-loop" if self.is_open_loop else "affine feedback"
        return f"AffineController({kind}, horizon={self.horizon}, m={self.input_dim}, p={self.disturbance_dim})"
