r"""Grid dynamic programming for stochastic reachability of a target tube (the baseline).

The optimal value functions of the target-tube problem satisfy the recursion (4.3)

.. math::

    V_N^*(x) = 1_{\mathcal{T}_N}(x), \qquad
    V_k^*(x) = 1_{\mathcal{T}_k}(x)\, \max_{u \in \mathcal{U}}
        \int V_{k+1}^*(y)\, \psi(y \mid x, u)\, dy ,

and :math:`V_0^*(x)` is the maximal probability of staying in the tube from ``x``
(:math:`\mathcal{L}_0^{\pi^*}(\alpha, \mathscr{T}) = \{x : V_0^*(x) \ge \alpha\}`).
:func:`sreach_dynprog` approximates it on a grid, as SReachTools' ``SReachDynProg`` does
(§1.6, §3.12 of the reference notes), with two changes:

**Cells instead of density × weight.** The grid is the bounding box of the union of the
tube sets, with nodes ``lo, lo + h, ..., hi`` per axis (SReachTools' ``xmin:x_inc:xmax``;
the step is shrunk to ``(hi - lo) / ceil((hi - lo) / x_step)`` when it does not divide the
box). Node ``j`` owns the cell between the midpoints to its neighbours (half cells at the
box faces), so the cells partition the box exactly. :math:`V_{k+1}` is taken constant on
each cell, and the expectation uses exact cell probabilities

.. math::

    \mathbb{E}[V_{k+1}(x')] \approx \sum_{c} V_{k+1}(x_c)\,
        \mathbb{P}\{x' \in \mathrm{cell}_c \mid x, u\},

instead of SReachTools' unnormalised :math:`\psi(x_c \mid x, u)\,\Delta_c` (which can sum
to more than 1). On a cell cut by the boundary of :math:`\mathcal{T}_{k+1}` the value is
:math:`(|\mathrm{cell}_c \cap \mathcal{T}_{k+1}| / |\mathrm{cell}_c|)\, C_{k+1}(x_c)`, with
:math:`C_{k+1}` the maximised expectation at the node (so :math:`V_{k+1} = 1_{\mathcal{T}_{k+1}}
C_{k+1}`): the fraction is exact for axis-aligned box tube sets and a 3-points-per-axis
midpoint rule otherwise. Without it, a target face lying on a node (e.g. ±0.5 on the 0.05
grid) gives the whole boundary cell value 1 and the DP over-estimates by a first-order
amount (~0.03 at [0.3, 0.2] on the §5.8.1 double integrator). Mass leaving the grid box counts as leaving the tube; since the box
contains every tube set and :math:`V_{k+1} = 0` outside :math:`\mathcal{T}_{k+1}`, this is
exact, not a truncation.

**Separable, vectorised kernels.** With :math:`x' = A x + B u + F w`,
:math:`w \sim \mathcal{N}(\mu, \Sigma)`, the next state is Gaussian with mean
:math:`m = A x + B u + F\mu` and covariance :math:`F \Sigma F^T`. When that covariance is
**diagonal** (:math:`\sigma_d^2` on the diagonal) the cell probabilities factor,

.. math::

    \mathbb{P}\{x' \in \mathrm{cell}_{j_1 \ldots j_n}\} = \prod_{d=1}^n
    \left[\Phi\!\left(\tfrac{e^{(d)}_{j_d+1} - m_d}{\sigma_d}\right)
         - \Phi\!\left(\tfrac{e^{(d)}_{j_d} - m_d}{\sigma_d}\right)\right],

so for every (grid node, input) pair the expectation is a tensor contraction of
:math:`V_{k+1}` with ``n`` one-dimensional kernel vectors, computed axis by axis as matrix
products (BLAS) over all pairs at once — no per-cell loop. A non-diagonal
:math:`F\Sigma F^T` is refused: a rotation would make the cells non-rectangular, so a
rotated kernel would not be exact. (:math:`\sigma_d = 0` is allowed; the kernel is then the
indicator of the cell holding :math:`m_d`.)

Scope: LTI systems with a Gaussian disturbance, state dimension ``n <= 4``, an input set
equal to its bounding box (as in SReachTools). The cost is ``O(N · G · |U_grid| · G)`` flops
for ``G`` grid nodes, and the memory is estimated (and checked against
``memory_limit_bytes``) before anything large is allocated.

Grid error. The result is an approximation of :math:`V_k^*`, not a bound: the
piecewise-constant representation of :math:`V_{k+1}` errs mostly in the cells cut by the
boundary of a tube set, and the input grid restricts the maximisation (an under-estimate
of the max). The error shrinks with the step; compare two steps to estimate it.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import List, Tuple

import numpy as np

from sreach_gym.models.validation import as_generator, as_points, check_positive_int
from sreach_gym.models.polytope import Polytope

__all__ = ["sreach_dynprog", "DynProgResult", "dynprog_memory_estimate"]

_MAX_DIM = 4


def _axis_nodes(lo: float, hi: float, step: float) -> np.ndarray:
    if hi - lo <= 1e-12 * max(1.0, abs(lo), abs(hi)):
        return np.array([0.5 * (lo + hi)])
    n_int = max(1, int(math.ceil((hi - lo) / step - 1e-9)))
    return np.linspace(lo, hi, n_int + 1)


def _cell_edges(nodes: np.ndarray, lo: float, hi: float) -> np.ndarray:
    if nodes.shape[0] == 1:
        return np.array([lo, hi])
    mid = 0.5 * (nodes[1:] + nodes[:-1])
    return np.concatenate([[lo], mid, [hi]])


def _steps(step, dim: int, name: str) -> np.ndarray:
    arr = np.atleast_1d(np.asarray(step, dtype=float)).reshape(-1)
    if arr.shape[0] == 1:
        arr = np.repeat(arr, dim)
    if arr.shape[0] != dim:
        raise ValueError(f"{name}: expected a positive scalar or {dim} positive steps, got {step!r}")
    if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise ValueError(f"{name}: expected positive finite step(s), got {step!r}")
    return arr


def _normal_cdf(z: np.ndarray) -> np.ndarray:
    from scipy.special import ndtr

    return ndtr(z)


def _kernel(means: np.ndarray, edges: np.ndarray, sigma: float) -> np.ndarray:
    """Cell probabilities P{m + sigma Z in [e_j, e_{j+1})} for a batch of means, (M, J)."""
    if sigma > 0:
        C = _normal_cdf((edges[None, :] - means[:, None]) / sigma)
        return np.diff(C, axis=1)
    # deterministic coordinate: indicator of the cell containing the mean
    idx = np.searchsorted(edges, means, side="right") - 1
    J = edges.shape[0] - 1
    inside = (means >= edges[0]) & (means <= edges[-1])
    idx = np.clip(idx, 0, J - 1)
    K = np.zeros((means.shape[0], J))
    K[np.flatnonzero(inside), idx[inside]] = 1.0
    return K


def _cell_fractions(T, edges, Xg, n_sub: int = 3) -> np.ndarray:
    """Fraction of each node's cell lying in the tube set ``T``, shape (G,).

    Exact (product of 1-D overlaps) when ``T`` is an axis-aligned box; otherwise the
    midpoint rule with ``n_sub`` sub-points per axis. A cell of zero width on some axis
    (a degenerate axis) uses the node itself on that axis.
    """
    n = len(edges)
    lo_e = [e[:-1] for e in edges]
    hi_e = [e[1:] for e in edges]
    if T.n_constraints > 0 and T.box_bounds() is not None:
        lo, hi = T.bounding_box()
        fr = None
        for d in range(n):
            w = hi_e[d] - lo_e[d]
            ov = np.clip(np.minimum(hi_e[d], hi[d]) - np.maximum(lo_e[d], lo[d]), 0.0, None)
            node = 0.5 * (lo_e[d] + hi_e[d])  # only used on a zero-width (degenerate) axis
            inside_node = ((node >= lo[d] - 1e-9) & (node <= hi[d] + 1e-9)).astype(float)
            f = np.where(w > 0, ov / np.where(w > 0, w, 1.0), inside_node)
            fr = f if fr is None else np.multiply.outer(fr, f)
        return np.asarray(fr, dtype=float).reshape(-1)
    t = (np.arange(n_sub) + 0.5) / n_sub
    mesh = np.meshgrid(*[t] * n, indexing="ij")
    offs = np.stack([g.reshape(-1) for g in mesh], axis=1)  # (S, n) in [0,1]^n
    sizes = [e.shape[0] - 1 for e in edges]
    idx = np.stack([g.reshape(-1) for g in np.meshgrid(*[np.arange(s) for s in sizes], indexing="ij")], axis=1)
    lo_c = np.stack([lo_e[d][idx[:, d]] for d in range(n)], axis=1)
    w_c = np.stack([hi_e[d][idx[:, d]] - lo_e[d][idx[:, d]] for d in range(n)], axis=1)
    acc = np.zeros(Xg.shape[0])
    for o in offs:
        pts = np.where(w_c > 0, lo_c + o * w_c, Xg)
        acc += T.contains(pts, tol=1e-9)
    return acc / offs.shape[0]


@dataclass
class _Plan:
    axes: List[np.ndarray]
    edges: List[np.ndarray]
    u_axes: List[np.ndarray]
    n_grid: int
    n_u: int
    bytes_values: int
    bytes_kernels: int
    bytes_buffer: int
    chunk: int
    store_kernels: bool

    @property
    def total(self) -> int:
        return self.bytes_values + (self.bytes_kernels if self.store_kernels else 0) + self.bytes_buffer


def _check_problem(problem):
    for attr in ("system", "tube", "horizon"):
        if not hasattr(problem, attr):
            raise TypeError(f"problem: expected a ReachProblem, got {type(problem).__name__}")
    sys_ = problem.system
    n = sys_.state_dim
    if n > _MAX_DIM:
        raise ValueError(
            f"problem: grid dynamic programming is limited to state dimension <= {_MAX_DIM} "
            f"(curse of dimensionality), got n = {n}"
        )
    if sys_.is_time_varying:
        raise ValueError("problem: sreach_dynprog needs a time-invariant (LTI) system")
    if not sys_.is_gaussian:
        raise ValueError("problem: sreach_dynprog needs a Gaussian disturbance")
    if sys_.input_dim > _MAX_DIM:
        raise ValueError(f"problem: input dimension must be <= {_MAX_DIM}, got {sys_.input_dim}")
    return sys_


def _tube_box(tube) -> Tuple[np.ndarray, np.ndarray]:
    los, his = [], []
    for k, T in enumerate(tube):
        if T.is_empty():
            raise ValueError(f"problem: tube set T_{k} is empty")
        lo, hi = T.bounding_box()
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise ValueError(
                f"problem: tube set T_{k} is unbounded; the grid needs bounded tube sets"
            )
        los.append(lo)
        his.append(hi)
    return np.min(los, axis=0), np.max(his, axis=0)


def _input_box(sys_):
    m = sys_.input_dim
    if m == 0:
        return np.zeros(0), np.zeros(0)
    U = sys_.input_set
    lo, hi = U.bounding_box()
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise ValueError("problem: the input set is unbounded; sreach_dynprog needs a box")
    if not U.equals(Polytope.box(lo, hi), tol=1e-7):
        raise ValueError(
            "problem: sreach_dynprog needs an input set equal to its bounding box (as SReachTools)"
        )
    return lo, hi


def _plan(problem, x_step, u_step, memory_limit_bytes) -> _Plan:
    sys_ = problem.system
    n, m, N = sys_.state_dim, sys_.input_dim, problem.horizon
    lo, hi = _tube_box(problem.tube)
    xs = _steps(x_step, n, "x_step")
    axes = [_axis_nodes(lo[d], hi[d], xs[d]) for d in range(n)]
    edges = [_cell_edges(axes[d], lo[d], hi[d]) for d in range(n)]
    ulo, uhi = _input_box(sys_)
    if m:
        us = _steps(u_step, m, "u_step")
        u_axes = [_axis_nodes(ulo[d], uhi[d], us[d]) for d in range(m)]
    else:
        u_axes = []
    sizes = [a.shape[0] for a in axes]
    n_grid = int(np.prod(sizes))
    n_u = int(np.prod([a.shape[0] for a in u_axes])) if m else 1
    bytes_values = (N + 1) * n_grid * 8 + N * n_grid * 4  # values + argmax indices
    bytes_kernels = n_grid * n_u * int(sum(sizes)) * 8
    rest = int(np.prod(sizes[1:])) if n > 1 else 1
    budget = float(memory_limit_bytes)
    # working buffer of one chunk of (node, input) pairs: the partial contraction and kernels
    per_pair = (rest + sum(sizes) + n + 4) * 8
    chunk_budget = min(256e6, max(budget / 4.0, per_pair))
    chunk = int(max(1, min(n_grid * n_u, chunk_budget // per_pair)))
    bytes_buffer = chunk * per_pair
    store = bytes_values + bytes_kernels + bytes_buffer <= budget / 2.0
    plan = _Plan(axes, edges, u_axes, n_grid, n_u, bytes_values, bytes_kernels, bytes_buffer, chunk, store)
    if plan.total > budget:
        raise ValueError(
            f"x_step: the grid ({' x '.join(map(str, sizes))} = {n_grid} nodes, {n_u} inputs, "
            f"horizon {N}) needs about {plan.total / 1e9:.3g} GB, more than "
            f"memory_limit_bytes = {budget / 1e9:.3g} GB; use a larger x_step or u_step"
        )
    return plan


def dynprog_memory_estimate(problem, x_step, u_step, *, memory_limit_bytes=2e9) -> dict:
    """Grid sizes and the memory :func:`sreach_dynprog` would use (bytes), without running it.

    Raises the same ``ValueError`` as :func:`sreach_dynprog` when it would not fit.
    """
    _check_problem(problem)
    p = _plan(problem, x_step, u_step, memory_limit_bytes)
    return dict(
        grid_shape=tuple(a.shape[0] for a in p.axes),
        n_inputs=p.n_u,
        bytes_values=p.bytes_values,
        bytes_kernels=p.bytes_kernels if p.store_kernels else 0,
        bytes_buffer=p.bytes_buffer,
        total=p.total,
    )


@dataclass
class DynProgResult:
    r"""Value functions of the grid dynamic program (4.3).

    Attributes
    ----------
    axes : list of ndarray
        One 1-D array of grid nodes per state coordinate.
    values : ndarray, shape (N + 1, n_1, ..., n_n)
        ``values[k]`` is the grid approximation of :math:`V_k^*` at the nodes
        (``values[N]`` = :math:`1_{\mathcal{T}_N}`).
    inputs : ndarray, shape (n_u, m)
        The input grid (all combinations of the per-axis input nodes).
    policy_index : ndarray of int, shape (N, n_1, ..., n_n)
        Index into ``inputs`` of the maximising input at each node and time (-1 outside
        :math:`\mathcal{T}_k`).
    problem : ReachProblem
    solve_time : float
        Seconds spent in the recursion.
    x_step, u_step : ndarray
        Steps actually used (possibly shrunk to divide the box).
    """

    axes: List[np.ndarray]
    values: np.ndarray
    inputs: np.ndarray
    policy_index: np.ndarray
    problem: object
    solve_time: float
    x_step: np.ndarray
    u_step: np.ndarray
    _interp: dict = field(default_factory=dict, repr=False)

    @property
    def horizon(self) -> int:
        return self.values.shape[0] - 1

    @property
    def grid_points(self) -> np.ndarray:
        """All grid nodes, shape ``(G, n)``, first coordinate varying slowest."""
        mesh = np.meshgrid(*self.axes, indexing="ij")
        return np.stack([g.reshape(-1) for g in mesh], axis=1)

    def _check_k(self, k) -> int:
        k = check_positive_int(k, "k", minimum=0)
        if k > self.horizon:
            raise ValueError(f"k: expected a time index in [0, {self.horizon}], got {k}")
        return k

    def value(self, k: int, points) -> np.ndarray:
        r"""Linear interpolation of the grid value :math:`V_k` at ``points``.

        Parameters
        ----------
        k : int in [0, N]
        points : array_like, shape (n,) or (q, n)

        Returns
        -------
        float or ndarray, shape (q,)
            0 outside the grid box (which contains every tube set); points within
            round-off (1e-9 relative) of the box are projected onto it.
        """
        from scipy.interpolate import RegularGridInterpolator

        k = self._check_k(k)
        n = len(self.axes)
        X, single = as_points(points, "points", n)
        if k not in self._interp:
            axes = list(self.axes)
            vals = self.values[k]
            for d, a in enumerate(axes):  # a degenerate axis: duplicate it so interpolation works
                if a.shape[0] == 1:
                    axes[d] = np.array([a[0] - 1e-12, a[0] + 1e-12])
                    vals = np.repeat(vals, 2, axis=d)
            self._interp[k] = RegularGridInterpolator(axes, vals, bounds_error=False, fill_value=0.0)
        # points within round-off (1e-9 of the box size) of the grid box count as on it
        lo = np.array([a[0] for a in self.axes])
        hi = np.array([a[-1] for a in self.axes])
        tol = 1e-9 * np.maximum(1.0, hi - lo)
        near = (X >= lo - tol) & (X <= hi + tol)
        Xc = np.where(near, np.clip(X, lo, hi), X)
        out = np.clip(self._interp[k](Xc), 0.0, 1.0)
        return float(out[0]) if single else out

    def _nearest_index(self, X: np.ndarray) -> np.ndarray:
        idx = []
        for d, a in enumerate(self.axes):
            if a.shape[0] == 1:
                idx.append(np.zeros(X.shape[0], dtype=int))
                continue
            h = a[1] - a[0]
            idx.append(np.clip(np.rint((X[:, d] - a[0]) / h).astype(int), 0, a.shape[0] - 1))
        return tuple(idx)

    def policy(self, k: int, points) -> np.ndarray:
        r"""Greedy input at time ``k``: the DP maximiser at the nearest grid node.

        Returns an array of shape ``(q, m)`` (``(m,)`` for one point). Outside
        :math:`\mathcal{T}_k` the node has no maximiser and the input grid's middle input is
        returned (the trajectory has already failed there).
        """
        k = self._check_k(k)
        if k >= self.horizon:
            raise ValueError(f"k: the policy is defined for k in [0, {self.horizon - 1}], got {k}")
        X, single = as_points(points, "points", len(self.axes))
        j = self.policy_index[k][self._nearest_index(X)]
        j = np.where(j < 0, self.inputs.shape[0] // 2, j)
        U = self.inputs[j]
        return U[0] if single else U

    def simulate_greedy(self, x0, n_samples: int = 10000, rng=None) -> Tuple[float, float]:
        r"""Monte Carlo estimate of the tube probability of the greedy grid policy
        (:meth:`policy`) from ``x0``.

        Returns
        -------
        (probability, standard_error)
            A feasible (sub-optimal) policy, so the estimate targets a lower bound of
            :math:`V_0^*(x_0)`.
        """
        sys_ = self.problem.system
        tube = self.problem.tube
        n_samples = check_positive_int(n_samples, "n_samples")
        rng = as_generator(rng)
        n = sys_.state_dim
        x0 = as_points(x0, "x0", n)[0][0]
        X = np.repeat(x0[None, :], n_samples, axis=0)
        ok = tube[0].contains(X)
        A, B, F = sys_.state_matrix(0), sys_.input_matrix(0), sys_.disturbance_matrix(0)
        for k in range(self.horizon):
            W = sys_.disturbance.sample(n_samples, rng)
            Xn = X @ A.T + W @ F.T
            if sys_.input_dim:
                Xn = Xn + self.policy(k, X) @ B.T
            X = Xn
            ok &= tube[k + 1].contains(X)
        p = float(np.mean(ok))
        return p, math.sqrt(max(p * (1 - p), 1e-300) / n_samples)

    def level_set(self, alpha: float) -> Polytope:
        r"""Polytope from the grid superlevel set :math:`\{x : V_0(x) \ge \alpha\}`.

        It is the convex hull of the grid nodes whose computed value is at least
        ``alpha``. Since :math:`V_0^*` is log-concave and :math:`\mathcal{L}_0^{\pi^*}(\alpha)`
        convex (Thms. 6–7), the hull of points of the true level set lies inside it; with
        computed (approximate) values it is an approximation of
        :math:`\mathcal{L}_0^{\pi^*}(\alpha)` up to the grid error — neither a certified
        inner nor outer set. It is empty when no node reaches ``alpha``.

        Parameters
        ----------
        alpha : float in (0, 1]
        """
        from sreach_gym.models.validation import check_probability

        alpha = check_probability(alpha, "alpha", open_right=False)
        V0 = self.values[0].reshape(-1)
        pts = self.grid_points[V0 >= alpha]
        if pts.shape[0] == 0:
            return Polytope.empty(len(self.axes))
        return Polytope.from_vertices(pts)


def _diagonal_sigma(sys_) -> np.ndarray:
    """Per-coordinate standard deviations of F w; ``ValueError`` unless F Σ Fᵀ is diagonal."""
    F = sys_.disturbance_matrix(0)
    S = F @ np.asarray(sys_.disturbance.cov) @ F.T
    off = S - np.diag(np.diag(S))
    if np.max(np.abs(off)) > 1e-12 * max(1.0, float(np.max(np.abs(S)))):
        raise ValueError(
            "problem: sreach_dynprog needs a diagonal F Σ Fᵀ (separable cell probabilities); "
            "a rotated kernel would not be exact on rectangular cells"
        )
    return np.sqrt(np.maximum(np.diag(S), 0.0))


class _Recursion:
    """The backward recursion (4.3) on the grid of a :func:`_plan`."""

    def __init__(self, problem, sys_, plan, sigma):
        self.problem, self.plan, self.sigma = problem, plan, sigma
        n, m = sys_.state_dim, sys_.input_dim
        self.n, self.N = n, problem.horizon
        A, B, F = sys_.state_matrix(0), sys_.input_matrix(0), sys_.disturbance_matrix(0)
        self.sizes = [a.shape[0] for a in plan.axes]
        mesh = np.meshgrid(*plan.axes, indexing="ij")
        self.Xg = np.stack([g.reshape(-1) for g in mesh], axis=1)  # (G, n)
        if m:
            umesh = np.meshgrid(*plan.u_axes, indexing="ij")
            self.Ug = np.stack([g.reshape(-1) for g in umesh], axis=1)  # (n_u, m)
        else:
            self.Ug = np.zeros((1, 0))
        self.G, self.n_u = self.Xg.shape[0], self.Ug.shape[0]
        self.base = self.Xg @ A.T + F @ np.asarray(sys_.disturbance.mean)  # (G, n)
        self.uoff = self.Ug @ B.T if m else np.zeros((1, n))  # (n_u, n)
        self.K_all = self._kernel_table() if plan.store_kernels else None

    def _kernel_table(self):
        """Kernel of axis d depends on the mean's d-th coordinate only; structured dynamics
        (e.g. the integrator's m_2 = x_2 + T u) repeat these values, so compute the kernel
        once per distinct value and gather once (sliced per step)."""
        out = []
        for d in range(self.n):
            md = (self.base[:, d][:, None] + self.uoff[:, d][None, :]).reshape(-1)
            uniq, inv = np.unique(np.round(md, 12), return_inverse=True)
            out.append(_kernel(uniq, self.plan.edges[d], self.sigma[d])[inv.reshape(-1).astype(np.int64)])
        return out

    def _kernels(self, rows: np.ndarray):
        """Kernels for the (node, input) pairs ``rows`` (flat index node * n_u + input)."""
        if self.K_all is not None:
            return [Kd[rows] for Kd in self.K_all]
        mean = self.base[rows // self.n_u] + self.uoff[rows % self.n_u]
        return [_kernel(mean[:, d], self.plan.edges[d], self.sigma[d]) for d in range(self.n)]

    def _expected(self, Wn, nodes):
        """E[V_{k+1}(x⁺) | node, input] for every input at the given nodes, shape (nodes, n_u)."""
        sizes, n_u, chunk = self.sizes, self.n_u, self.plan.chunk
        full = nodes.size == self.G
        n_rows = self.G * n_u if full else nodes.size * n_u
        rows_all = None if full else (nodes[:, None] * n_u + np.arange(n_u)[None, :]).reshape(-1)
        EV = np.empty(n_rows)
        V1 = Wn.reshape(sizes[0], -1)
        for s in range(0, n_rows, chunk):
            e = min(n_rows, s + chunk)
            if full and self.K_all is not None:
                Ks = [Kd[s:e] for Kd in self.K_all]
            else:
                Ks = self._kernels(np.arange(s, e) if full else rows_all[s:e])
            T = Ks[0] @ V1  # (c, n_2 ... n_n)
            for d in range(1, self.n):
                rest = T.shape[1] // sizes[d]
                if rest == 1:
                    T = np.einsum("cj,cj->c", T, Ks[d])[:, None]
                else:
                    T = np.einsum("cjr,cj->cr", T.reshape(-1, sizes[d], rest), Ks[d])
            EV[s:e] = T.reshape(-1)
        return EV.reshape(nodes.shape[0], n_u)

    def run(self):
        """(values (N+1, G), policy indices (N, G)) of V_k = 1_{T_k} max_u E[V_{k+1}] (4.3)."""
        problem, N, G, edges = self.problem, self.N, self.G, self.plan.edges
        inside = [problem.tube[k].contains(self.Xg, tol=1e-9) for k in range(N + 1)]
        frac = [_cell_fractions(problem.tube[k], edges, self.Xg) for k in range(N + 1)]
        values = np.zeros((N + 1, G))
        values[N] = inside[N].astype(float)
        cont = np.ones(G)  # continuation value C_{k+1} at the nodes (C_N = 1)
        pol = np.full((N, G), -1, dtype=np.int32)
        for k in range(N - 1, -1, -1):
            # V_{k+1} on the cells: (fraction of the cell in T_{k+1}) x C_{k+1}(node)
            Wn = (frac[k + 1] * cont).reshape(self.sizes)
            cont = np.zeros(G)
            nodes = np.flatnonzero(frac[k] > 0)
            if nodes.size == 0 or not np.any(Wn):
                values[k] = 0.0
                continue
            EV = self._expected(Wn, nodes)
            j = np.argmax(EV, axis=1)
            cont[nodes] = np.clip(EV[np.arange(nodes.shape[0]), j], 0.0, 1.0)
            values[k] = cont * inside[k]
            pol[k, nodes] = np.where(inside[k][nodes], j, -1)
        return values, pol


def sreach_dynprog(problem, x_step, u_step=None, *, memory_limit_bytes: float = 2e9) -> DynProgResult:
    r"""Grid dynamic programming (4.3) for the stochastic reachability of a target tube.

    Parameters
    ----------
    problem : ReachProblem
        LTI system, Gaussian disturbance with diagonal :math:`F\Sigma F^T`, box input set,
        bounded tube sets, state dimension <= 4.
    x_step : float or array_like, shape (n,)
        Grid step per state coordinate (shrunk to divide the tube's bounding box).
    u_step : float or array_like, shape (m,)
        Grid step per input coordinate over the input box (required when m > 0).
    memory_limit_bytes : float, default 2e9
        The recursion refuses to start when its estimated memory exceeds this.

    Returns
    -------
    DynProgResult

    Raises
    ------
    ValueError
        Naming the argument: ``problem`` (n > 4, LTV, non-Gaussian, non-diagonal
        :math:`F\Sigma F^T`, non-box input set, unbounded or empty tube set), ``x_step`` /
        ``u_step`` (non-positive, wrong length, or a grid that would exceed
        ``memory_limit_bytes``).

    Examples
    --------
    >>> from sreach_gym.models import problems
    >>> dp = sreach_dynprog(problems.double_integrator(), 0.05, 0.1)
    >>> dp.values.shape
    (6, 41, 41)
    """
    sys_ = _check_problem(problem)
    if sys_.input_dim and u_step is None:
        raise ValueError("u_step: required for a controlled system")
    try:
        limit = float(memory_limit_bytes)
    except (TypeError, ValueError):
        raise ValueError(f"memory_limit_bytes: expected a positive number, got {memory_limit_bytes!r}") from None
    if not (limit > 0):
        raise ValueError(f"memory_limit_bytes: expected a positive number, got {memory_limit_bytes!r}")
    sigma = _diagonal_sigma(sys_)
    plan = _plan(problem, x_step, u_step, limit)
    t0 = time.perf_counter()
    rec = _Recursion(problem, sys_, plan, sigma)
    values, pol = rec.run()
    axes, sizes, Ug, N = plan.axes, rec.sizes, rec.Ug, problem.horizon
    elapsed = time.perf_counter() - t0
    xs = np.array([a[1] - a[0] if a.shape[0] > 1 else 0.0 for a in axes])
    us = np.array([a[1] - a[0] if a.shape[0] > 1 else 0.0 for a in plan.u_axes])
    return DynProgResult(
        axes=axes,
        values=values.reshape((N + 1, *sizes)),
        inputs=Ug,
        policy_index=pol.reshape((N, *sizes)),
        problem=problem,
        solve_time=elapsed,
        x_step=xs,
        u_step=us,
    )
