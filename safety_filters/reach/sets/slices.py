"""Validation shared by the set methods: the initial-state slice x0 = c + Z y (``init_set``),
direction vectors in slice coordinates, bounded tube sets, T_0 ∩ slice."""

from __future__ import annotations

import math
from typing import Dict, Optional

import numpy as np

from sreach_gym.models.polytope import Polytope

from ..directions import circle_directions, sphere_directions

__all__ = ["Slice", "slice_directions", "check_set_problem", "t0_in_slice"]


class Slice:
    """x0 = c + Z y: the affine set of ``init_set`` (Z orthonormal, r columns)."""

    def __init__(self, n: int, init_set):
        self.n = n
        self.fixed: Optional[Dict[int, float]] = None
        if init_set is None:
            self.c, self.Z, self.Aeq, self.beq = np.zeros(n), np.eye(n), np.zeros((0, n)), np.zeros(0)
            self.coordinate = True
        elif isinstance(init_set, dict):
            fixed = {}
            for k, v in init_set.items():
                try:
                    i = int(k)
                    val = float(v)
                except (TypeError, ValueError):
                    raise ValueError(f"init_set: expected {{index: value}} with integer indices and numbers, "
                                     f"got {k!r}: {v!r}") from None
                if i != k or not 0 <= i < n:
                    raise ValueError(f"init_set: index {k!r} is not a coordinate of R^{n}")
                if not math.isfinite(val):
                    raise ValueError(f"init_set: value of coordinate {i} is not finite ({v!r})")
                fixed[i] = val
            free = [i for i in range(n) if i not in fixed]
            self.fixed = fixed
            self.c = np.zeros(n)
            for i, val in fixed.items():
                self.c[i] = val
            self.Z = np.eye(n)[:, free]
            idx = sorted(fixed)
            self.Aeq = np.eye(n)[idx]
            self.beq = np.array([fixed[i] for i in idx])
            self.coordinate = True
        else:
            try:
                Aeq, beq = init_set
                Aeq = np.atleast_2d(np.asarray(Aeq, dtype=float))
                beq = np.asarray(beq, dtype=float).reshape(-1)
            except (TypeError, ValueError):
                raise ValueError("init_set: expected None, a dict {index: value} or a pair (Aeq, beq) "
                                 f"of an affine equality Aeq x0 = beq, got {type(init_set).__name__}") from None
            if Aeq.shape[1] != n or Aeq.shape[0] != beq.size:
                raise ValueError(f"init_set: expected Aeq of shape (k, {n}) and beq of shape (k,), got "
                                 f"{Aeq.shape} and {beq.shape}")
            if not (np.all(np.isfinite(Aeq)) and np.all(np.isfinite(beq))):
                raise ValueError("init_set: Aeq and beq must be finite")
            c, *_ = np.linalg.lstsq(Aeq, beq, rcond=None)
            if np.linalg.norm(Aeq @ c - beq) > 1e-9 * (1 + np.linalg.norm(beq)):
                raise ValueError("init_set: the equalities Aeq x0 = beq are inconsistent (no solution)")
            _, s, Vt = np.linalg.svd(Aeq, full_matrices=True)
            rank = int(np.sum(s > 1e-10 * max(1.0, s.max() if s.size else 1.0)))
            self.c, self.Z = c, Vt[rank:].T.copy()
            self.Aeq, self.beq = Aeq, beq
            self.coordinate = False
        self.r = self.Z.shape[1]
        if self.r == 0:
            raise ValueError("init_set: the equalities fix every coordinate of x0 (a point, not a set); "
                             "use sreach_point")

    def to_x(self, y):
        return self.c + self.Z @ np.asarray(y, dtype=float)

    def to_y(self, x):
        return self.Z.T @ (np.asarray(x, dtype=float) - self.c)


def slice_directions(directions, sl: Slice, default_k: int = 32) -> np.ndarray:
    """Unit directions in slice coordinates, shape (k, r)."""
    n, r = sl.n, sl.r
    if directions is None:
        if r == 1:
            return np.array([[1.0], [-1.0]])
        if r == 2:
            return circle_directions(default_k)
        return sphere_directions(r, max(2 * r, default_k))
    D = np.asarray(directions, dtype=float)
    if D.ndim == 1:
        D = D.reshape(1, -1)
    if D.ndim != 2 or D.shape[0] == 0:
        raise ValueError(f"directions: expected a (k, {n}) array of direction vectors (rows), got shape {D.shape}")
    if not np.all(np.isfinite(D)):
        raise ValueError("directions: expected finite numbers")
    if D.shape[1] == n:
        Y = D @ sl.Z
        resid = np.linalg.norm(D - Y @ sl.Z.T, axis=1)
        bad = np.flatnonzero(resid > 1e-9 * np.maximum(1.0, np.linalg.norm(D, axis=1)))
        if bad.size:
            raise ValueError(f"directions: row {int(bad[0])} leaves the init_set slice (it must satisfy "
                             "Aeq d = 0, e.g. zero entries in the fixed coordinates)")
    elif r < n and D.shape[1] == r:
        Y = D
    else:
        extra = f" or (k, {r}) in slice coordinates" if r < n else ""
        raise ValueError(f"directions: expected shape (k, {n}){extra}, got {D.shape}")
    nrm = np.linalg.norm(Y, axis=1)
    if np.any(nrm < 1e-12):
        raise ValueError(f"directions: row {int(np.argmin(nrm))} is the zero vector")
    return Y / nrm[:, None]


def check_set_problem(problem):
    from sreach_gym.models import ReachProblem

    if not isinstance(problem, ReachProblem):
        raise TypeError(f"problem: expected a ReachProblem, got {type(problem).__name__}")
    for k, T in enumerate(problem.tube):
        if not T.is_bounded():
            raise ValueError(f"problem: tube set T_{k} is unbounded; the set methods need bounded "
                             "tube sets (Assumption 7: compact T_k)")
        if T.is_empty():  # pragma: no cover - TargetTube already refuses empty sets
            raise ValueError(f"problem: tube set T_{k} is empty")


def t0_in_slice(problem, sl: Slice):
    """(A, b) of T_0 ∩ slice in y-coordinates, with the constant rows checked and dropped."""
    T0 = problem.tube[0]
    A = T0.A @ sl.Z
    b = T0.b - T0.A @ sl.c
    nrm = np.linalg.norm(A, axis=1)
    const = nrm <= 1e-12 * np.maximum(1.0, np.linalg.norm(T0.A, axis=1))
    if np.any(b[const] < -1e-9 * (1 + np.abs(T0.b[const]))):
        raise ValueError("init_set: the slice does not meet T_0 (a fixed coordinate violates T_0)")
    A, b = A[~const], b[~const]
    P = Polytope(A, b, dim=sl.r)
    if P.is_empty():
        raise ValueError("init_set: T_0 ∩ init_set is empty")
    if not P.is_bounded():  # pragma: no cover - T_0 bounded implies the slice bounded
        raise ValueError("problem: T_0 ∩ init_set is unbounded")
    return A, b


