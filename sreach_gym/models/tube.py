"""Target tubes 𝒯 = {T_0, T_1, ..., T_N} (§4.3) and their stacked constraints.

Stochastic reachability of a target tube asks for P{x_k ∈ T_k for all k = 0..N}. T_0 is a
condition on the known initial state and is checked separately; the random part is
x_1..x_N, stacked as X ∈ R^{nN}, so the tube becomes one polyhedral constraint

    G X ≤ h,   G = blkdiag(A_{T_1}, ..., A_{T_N}),   h = [b_{T_1}; ...; b_{T_N}].

Every certifier (chance constraints, Genz, particles, Monte Carlo) consumes this one stack.
"""

from __future__ import annotations

from typing import List, Sequence, Tuple

import numpy as np

from .validation import as_points, as_real_array, check_positive_int, satisfies

__all__ = ["TargetTube"]


def _looks_like_polytope(P) -> bool:
    return hasattr(P, "A") and hasattr(P, "b") and hasattr(P, "dim") and hasattr(P, "contains")


def _check_polytope(P, name: str):
    if not _looks_like_polytope(P):
        raise TypeError(f"{name}: expected a Polytope, got {type(P).__name__}")
    return P


class TargetTube:
    """A sequence of polytopes T_0, ..., T_N (all in the same R^n).

    Parameters
    ----------
    sets : sequence of Polytope
        T_0 .. T_N; the horizon is ``len(sets) - 1`` (at least 1).

    Use :meth:`reach_avoid` (safe × N, then target) and :meth:`viability` (safe × (N+1))
    for the two classical problems.
    """

    def __init__(self, sets: Sequence):
        if _looks_like_polytope(sets) or isinstance(sets, (str, bytes)):
            raise TypeError(f"sets: expected a sequence of Polytopes T_0..T_N, got {type(sets).__name__}")
        try:
            sets = list(sets)
        except TypeError as exc:
            raise TypeError(f"sets: expected a sequence of Polytopes T_0..T_N, got {type(sets).__name__}") from exc
        if len(sets) < 2:
            raise ValueError(
                f"sets: a target tube needs at least two sets T_0, T_1 (horizon >= 1), got {len(sets)}"
            )
        for k, P in enumerate(sets):
            _check_polytope(P, f"sets[{k}]")
        dims = {P.dim for P in sets}
        if len(dims) != 1:
            raise ValueError(f"sets: all sets must have the same dimension, got {sorted(dims)}")
        for k, P in enumerate(sets):
            if P.is_empty():
                raise ValueError(f"sets[{k}]: T_{k} is empty")
        self._sets: List = sets
        self.dim: int = dims.pop()
        self._stack_cache = {}

    @classmethod
    def reach_avoid(cls, safe_set, target_set, horizon: int) -> "TargetTube":
        """Stay in ``safe_set`` for k = 0..N-1 and be in ``target_set`` at k = N."""
        _check_polytope(safe_set, "safe_set")
        _check_polytope(target_set, "target_set")
        N = check_positive_int(horizon, "horizon")
        if safe_set.dim != target_set.dim:
            raise ValueError(
                f"target_set: expected dimension {safe_set.dim} (as safe_set), got {target_set.dim}"
            )
        return cls([safe_set] * N + [target_set])

    @classmethod
    def viability(cls, safe_set, horizon: int) -> "TargetTube":
        """Stay in ``safe_set`` for k = 0..N."""
        _check_polytope(safe_set, "safe_set")
        N = check_positive_int(horizon, "horizon")
        return cls([safe_set] * (N + 1))

    # ----------------------------------------------------------------- sequence protocol
    @property
    def horizon(self) -> int:
        return len(self._sets) - 1

    def __len__(self) -> int:
        return len(self._sets)

    def __getitem__(self, k):
        return self._sets[k]

    def __iter__(self):
        return iter(self._sets)

    @property
    def sets(self) -> Tuple:
        return tuple(self._sets)

    def intersect(self, P) -> "TargetTube":
        """Tube with every T_k replaced by T_k ∩ P."""
        _check_polytope(P, "P")
        return TargetTube([T.intersect(P) for T in self._sets])

    def truncated(self, start: int) -> "TargetTube":
        """The tube T_start, ..., T_N (used by receding-horizon shields)."""
        if not 0 <= start < self.horizon:
            raise ValueError(f"start: expected 0 <= start < {self.horizon}, got {start}")
        return TargetTube(self._sets[start:])

    # ----------------------------------------------------------------- stacked constraints
    def stacked(self, start: int = 1, stop: int | None = None) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(G, h, time) for the sets T_start..T_stop (default T_1..T_N), block-diagonal.

        ``time[i]`` is the time index k of row i, so risk allocations can be grouped by step.
        For the default range G acts on X = [x_1; ...; x_N].
        """
        stop = self.horizon if stop is None else stop
        if not (0 <= start <= stop <= self.horizon):
            raise ValueError(f"start, stop: expected 0 <= start <= stop <= {self.horizon}")
        key = (start, stop)
        if key not in self._stack_cache:
            n = self.dim
            ks = range(start, stop + 1)
            L = sum(self._sets[k].A.shape[0] for k in ks)
            G = np.zeros((L, n * len(ks)))
            h = np.zeros(L)
            time = np.zeros(L, dtype=int)
            r = 0
            for j, k in enumerate(ks):
                A, b = self._sets[k].A, self._sets[k].b
                G[r : r + A.shape[0], n * j : n * (j + 1)] = A
                h[r : r + A.shape[0]] = b
                time[r : r + A.shape[0]] = k
                r += A.shape[0]
            for M in (G, h, time):
                M.setflags(write=False)
            self._stack_cache[key] = (G, h, time)
        return self._stack_cache[key]

    def contains(self, trajectories, tol: float = 0.0) -> np.ndarray | bool:
        """Whether trajectories stay in the tube.

        ``trajectories``: (N+1, n) or (k, N+1, n) including x_0 — checked against T_0..T_N;
        or (N, n) / (k, N, n) without x_0 — checked against T_1..T_N.
        Returns a bool, or a (k,) bool array.
        """
        X = as_real_array(trajectories, "trajectories")
        single = X.ndim == 2
        if single:
            X = X[None]
        if X.ndim != 3 or X.shape[2] != self.dim or X.shape[1] not in (self.horizon, self.horizon + 1):
            raise ValueError(
                f"trajectories: expected shape (k, {self.horizon + 1}, {self.dim}) with x_0 "
                f"or (k, {self.horizon}, {self.dim}) without, got {np.shape(trajectories)}"
            )
        offset = 0 if X.shape[1] == self.horizon + 1 else 1
        ok = np.ones(X.shape[0], dtype=bool)
        for j in range(X.shape[1]):
            T = self._sets[j + offset]
            ok &= satisfies(X[:, j], T.A, T.b, tol)
        return bool(ok[0]) if single else ok

    def contains_initial(self, x0, tol: float = 0.0):
        """x_0 ∈ T_0, batched."""
        pts, single = as_points(x0, "x0", self.dim)
        T0 = self._sets[0]
        ok = satisfies(pts, T0.A, T0.b, tol)
        return bool(ok[0]) if single else ok

    def __repr__(self) -> str:
        return f"TargetTube(horizon={self.horizon}, dim={self.dim})"

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_stack_cache"] = {}
        return state
