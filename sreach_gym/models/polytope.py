r"""Convex polyhedra in H-representation.

A :class:`Polytope` is the set

.. math::

    \mathcal{P} = \{x \in \mathbb{R}^n : A x \le b\},

with :math:`A \in \mathbb{R}^{m \times n}` and :math:`b \in \mathbb{R}^m`. The set may be
empty, unbounded (:math:`m = 0` gives :math:`\mathbb{R}^n`) or lower-dimensional. Objects are
immutable; every operation returns a new polytope. Linear programs are solved with HiGHS.
"""

from __future__ import annotations

from typing import Optional

import numpy as np

from .validation import as_matrix, as_points, as_real_array, as_vector, check_positive_int, row_norms, satisfies

__all__ = ["Polytope"]

_LP_TOL = 1e-9
_LP_INFINITY = 1e20  # HiGHS's infinite_bound: |bounds| beyond it are infinite


# --------------------------------------------------------------------------------------------
# LP helper: one HiGHS model {x : A x <= b} whose objective (and row bounds) can be changed.
# --------------------------------------------------------------------------------------------
from .highs import DEFAULT_TIME_LIMIT, SolveStatus, highs_model, run  # noqa: E402  (shared HiGHS glue)


class _LP:
    """A reusable HiGHS model ``max c^T x s.t. A x <= b`` (x free)."""

    def __init__(self, A: np.ndarray, b: np.ndarray, extra_cols_bounds=None):
        import highspy

        self._hs = highspy
        m, n = A.shape
        self.n = n
        lo, hi = (np.full(n, -np.inf), np.full(n, np.inf)) if extra_cols_bounds is None else extra_cols_bounds
        self.h = highs_model(
            A, np.zeros(n), lo, hi, np.full(m, -np.inf), np.asarray(b, dtype=float), maximize=True,
            options={"presolve": "off", "primal_feasibility_tolerance": 1e-9, "dual_feasibility_tolerance": 1e-9},
        )
        self.m = m

    def set_row_upper(self, i: int, value: float) -> None:
        self.h.changeRowBounds(int(i), -self._hs.kHighsInf, float(value))

    @staticmethod
    def _result(sol):
        """``(status, value, x)`` of a :func:`~sreach_gym.models.highs.run`, or ``None`` for
        an undecided status (failed, or HiGHS' "infeasible or unbounded" is decided below)."""
        if sol.status is SolveStatus.OPTIMAL:
            return "optimal", sol.objective, sol.x
        if sol.status is SolveStatus.UNBOUNDED:
            return "unbounded", np.inf, None
        if sol.status is SolveStatus.INFEASIBLE:
            if "unbounded" in sol.info["highs_status"].lower():
                return "unbounded_or_infeasible", np.nan, None
            return "infeasible", -np.inf, None
        if sol.status is SolveStatus.TIME_LIMIT:
            raise RuntimeError(f"HiGHS reached its time limit ({DEFAULT_TIME_LIMIT:g} s) on a polytope LP "
                               "(an extremely ill-conditioned set?)")
        return None

    def solve(self, c: np.ndarray):
        """Return ``(status, value, x)`` with status in {'optimal', 'unbounded', 'infeasible',
        'unbounded_or_infeasible'}; every run is time-limited (:data:`DEFAULT_TIME_LIMIT`) and
        retried once from scratch on numerical trouble (:func:`~sreach_gym.models.highs.run`)."""
        self.h.changeColsCost(self.n, np.arange(self.n, dtype=np.int32), np.asarray(c, float))
        res = self._result(run(self.h, retry=True))
        # HiGHS' dual simplex may end "Unknown" on unbounded LPs (also with presolve; seen on
        # rows rescaled from ~1e-301): presolve, then the primal simplex decide them
        for fallback in ({"presolve": "on"}, {"simplex_strategy": 4}):
            if res is not None:
                break
            saved = {k: self.h.getOptionValue(k)[1] for k in fallback}
            try:
                for k, v in fallback.items():
                    self.h.setOptionValue(k, v)
                self.h.clearSolver()
                res = self._result(run(self.h, retry=False))
            finally:
                for k, v in saved.items():
                    self.h.setOptionValue(k, v)
        if res is None:
            raise RuntimeError("HiGHS failed on a polytope LP (status undecided by the dual simplex, presolve "
                               "and the primal simplex)")
        return res


def _to_float_array(x, name: str, what: str) -> np.ndarray:
    """An owned float copy of ``x`` (complex, ragged, non-numeric input refused)."""
    return np.array(as_real_array(x, name, what), dtype=float)


#: Rows whose largest coefficient lies outside [2^-16, 2^16] are rescaled by a power of two.
_ROW_SCALE_RANGE = (2.0**-16, 2.0**16)


def _rescale_rows(A: np.ndarray, b: np.ndarray):
    """Scale badly scaled rows of ``A x <= b`` by exact powers of two (the set is unchanged).

    A row whose largest |coefficient| is outside :data:`_ROW_SCALE_RANGE` (e.g. 1e-100 x <= 1e-100)
    is multiplied by ``2**k`` so that it becomes 1 <= max |a_ij| < 2; powers of two are exact in
    floating point, so the inequality is the same one. Every consumer of ``A, b`` (HiGHS LPs,
    chance constraints, tubes, membership with an absolute ``tol``) then sees rows of unit
    scale instead of coefficients HiGHS drops (< 1e-9) or rejects (> 1e15).
    """
    big = np.max(np.abs(A), axis=1) if A.shape[1] else np.zeros(A.shape[0])
    bad = (big > 0) & ((big < _ROW_SCALE_RANGE[0]) | (big > _ROW_SCALE_RANGE[1]))
    if not np.any(bad):
        return A, b
    k = 1 - np.frexp(big[bad])[1]  # big * 2**k in [1, 2)
    A, b = A.copy(), b.copy()
    A[bad] = np.ldexp(A[bad], k[:, None])
    with np.errstate(over="ignore"):
        b[bad] = np.ldexp(b[bad], k)  # may overflow: x <= 1e400 is void, x <= -1e400 empty
    return A, b


def _dedupe_rows(X: np.ndarray, tol: float, metric: Optional[np.ndarray] = None) -> np.ndarray:
    """Merge rows of ``X`` closer than ``tol`` (infinity norm, measured on ``metric`` rows
    when given, e.g. coordinates scaled to their own spread), keeping the first of each."""
    if X.shape[0] <= 1:
        return X
    from scipy.spatial import cKDTree

    tree = cKDTree(X if metric is None else metric)
    keep = np.ones(X.shape[0], dtype=bool)
    for i, j in sorted(tree.query_pairs(tol, p=np.inf)):
        if keep[i] and keep[j]:
            keep[j] = False
    return X[keep]


def order_ccw(V) -> np.ndarray:
    """2-D points (k, 2) in counter-clockwise order around their centroid (the one polygon
    sort of the project: rendering, obstacle shapes, plots)."""
    V = np.asarray(V, dtype=float)
    c = V.mean(axis=0)
    ang = np.arctan2(V[:, 1] - c[1], V[:, 0] - c[0])
    return V[np.argsort(ang)]


def draw_polygon(ax, V, **kwargs):
    """Add the closed polygon ``V`` (k, 2) to the axes ``ax`` (``None``: the current axes) as
    a patch (defaults ``alpha=0.4``; ``kwargs`` go to :class:`matplotlib.patches.Polygon`),
    extend the data limits to it and return the patch (the one plotting path of the sets)."""
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon as MplPolygon

    ax = plt.gca() if ax is None else ax
    patch = MplPolygon(V, closed=True, **{"alpha": 0.4, **kwargs})
    ax.add_patch(patch)
    ax.update_datalim(V)
    ax.autoscale_view()
    return patch


def _check_lp_range(A: np.ndarray, b: np.ndarray) -> None:
    """Refuse a half-space ``a x <= b`` (a != 0) at distance beyond the LP solver's range from
    the origin on the wrong side (``b / ||a|| < -1e20``): HiGHS treats such bounds as infinite
    and rejects the model. (Beyond ``+1e20`` a row is void for HiGHS, which is harmless.)"""
    if not A.shape[0]:
        return
    nrm = row_norms(A)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        dist = np.where(nrm > 0, b / np.where(nrm > 0, nrm, 1.0), 0.0)
    far = np.flatnonzero((dist < -_LP_INFINITY) & (b > -np.inf))
    if far.size:
        i = int(far[0])
        raise ValueError(
            f"b: the half-space of row {i} lies at distance {-float(dist[i]):.3g} from the origin "
            f"(b_i / ||a_i||), beyond the {_LP_INFINITY:g} range of the LP solver; shift or rescale "
            "the coordinates"
        )


class Polytope:
    r"""Convex polyhedron :math:`\{x \in \mathbb{R}^n : A x \le b\}` (H-representation).

    Parameters
    ----------
    A : array_like, shape (m, n)
        Constraint matrix. ``m`` may be 0 (then the set is :math:`\mathbb{R}^n`; pass ``dim``
        when ``A`` carries no column count, e.g. ``[]``).
    b : array_like, shape (m,)
        Right-hand side. Entries equal to ``+inf`` are dropped (the row is void); an entry
        equal to ``-inf`` makes the set empty. NaN is rejected.
    dim : int, optional
        Ambient dimension ``n``; required only when it cannot be read from ``A``.

    Notes
    -----
    Instances are immutable (the arrays are read-only) and results of expensive queries
    (emptiness, vertices, bounding box, a HiGHS model, ...) are cached; the cached HiGHS
    model makes one instance unsafe to query from several threads at once (copies and
    pickles are fine). Set equality is :meth:`equals`; ``==`` is identity.

    Exactness: :meth:`intersect`, :meth:`preimage`, :meth:`translate`, :meth:`slice`,
    :meth:`pontryagin_difference`, :meth:`affine_map`, :meth:`project`,
    :meth:`cartesian_product` and :meth:`minkowski_sum` of two polytopes are exact;
    :meth:`minkowski_sum` with a non-polytope (e.g. an ellipsoid) or with ``directions`` is an
    outer approximation that is tight in the directions used.

    Examples
    --------
    >>> P = Polytope.box([-1, -1], [1, 1])
    >>> P.contains([[0, 0], [2, 0]])
    array([ True, False])
    >>> P.support([[1, 1]])
    array([2.])
    """

    __array_ufunc__ = None  # so that ``M @ P`` and ``v + P`` defer to Polytope

    def __init__(self, A, b, *, dim: Optional[int] = None):
        if dim is not None:
            dim = check_positive_int(dim, "dim")
        A_arr = _to_float_array(A, "A", "matrix")
        if A_arr.size == 0:
            if A_arr.ndim == 2 and A_arr.shape[1] > 0:
                n = A_arr.shape[1]
                if dim is not None and dim != n:
                    raise ValueError(f"dim: expected {n} (the number of columns of A), got {dim}")
            elif dim is not None:
                n = dim
            else:
                raise ValueError(
                    "A: an empty constraint matrix without columns needs the keyword dim= "
                    "(e.g. Polytope(np.zeros((0, n)), np.zeros(0)) or Polytope.full(n))"
                )
            A_arr = np.zeros((0, n))
        else:
            A_arr = as_matrix(A_arr, "A")
            n = A_arr.shape[1]
            if dim is not None and dim != n:
                raise ValueError(f"dim: expected {n} (the number of columns of A), got {dim}")
        m = A_arr.shape[0]
        b_arr = _to_float_array(b, "b", "vector")
        if b_arr.size == 0:
            b_arr = np.zeros(0)
        else:
            b_arr = as_vector(b_arr, "b", finite=False)
        if b_arr.shape[0] != m:
            raise ValueError(
                f"b: expected a vector of length {m} (the number of rows of A), "
                f"got length {b_arr.shape[0]}"
            )
        if np.any(np.isnan(b_arr)):
            raise ValueError("b: expected numbers or +inf, got NaN")
        A_arr, b_arr = _rescale_rows(A_arr, b_arr)
        _check_lp_range(A_arr, b_arr)
        keep = b_arr < np.inf
        A_arr, b_arr = A_arr[keep], b_arr[keep]
        if np.any(b_arr == -np.inf):
            A_arr, b_arr = np.zeros((1, n)), np.array([-1.0])
        A_arr = np.ascontiguousarray(A_arr)
        b_arr = np.ascontiguousarray(b_arr)
        A_arr.setflags(write=False)
        b_arr.setflags(write=False)
        self._A = A_arr
        self._b = b_arr
        self._dim = n
        self._cache: dict = {}

    def __getstate__(self):
        # HiGHS models are not picklable: drop them (they are rebuilt on demand)
        state = self.__dict__.copy()
        state["_cache"] = {k: v for k, v in self._cache.items() if k not in ("lp", "affhull")}
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)

    # ----------------------------------------------------------------------------------------
    # basic properties and constructors
    # ----------------------------------------------------------------------------------------
    @property
    def A(self) -> np.ndarray:
        """Constraint matrix, shape ``(m, n)`` (read-only)."""
        return self._A

    @property
    def b(self) -> np.ndarray:
        """Right-hand side, shape ``(m,)`` (read-only)."""
        return self._b

    @property
    def dim(self) -> int:
        """Ambient dimension ``n``."""
        return self._dim

    @property
    def n_constraints(self) -> int:
        """Number of inequality rows ``m``."""
        return self._A.shape[0]

    @classmethod
    def from_halfspaces(cls, A, b, *, dim: Optional[int] = None) -> "Polytope":
        """Alias of ``Polytope(A, b, dim=dim)``."""
        return cls(A, b, dim=dim)

    @classmethod
    def full(cls, dim: int) -> "Polytope":
        r"""The whole space :math:`\mathbb{R}^{dim}` (no constraints)."""
        dim = check_positive_int(dim, "dim")
        return cls(np.zeros((0, dim)), np.zeros(0))

    @classmethod
    def empty(cls, dim: int) -> "Polytope":
        r"""The empty set in :math:`\mathbb{R}^{dim}` (the single row :math:`0^T x \le -1`)."""
        dim = check_positive_int(dim, "dim")
        return cls(np.zeros((1, dim)), np.array([-1.0]))

    @classmethod
    def box(cls, lower, upper, *, dim: Optional[int] = None) -> "Polytope":
        r"""Axis-aligned box :math:`\{x : l \le x \le u\}`.

        Parameters
        ----------
        lower, upper : array_like, shape (n,) or scalar
            Bounds with ``lower <= upper`` elementwise; entries may be ``-inf`` / ``+inf``
            (the corresponding row is dropped). Scalars broadcast only when ``dim`` is given.
        dim : int, optional
            Dimension used to broadcast scalar bounds.

        Returns
        -------
        Polytope
            Rows ordered :math:`[I; -I]`, i.e. ``x_i <= u_i`` then ``-x_i <= -l_i``.
        """
        lo = _to_float_array(lower, "lower", "vector")
        hi = _to_float_array(upper, "upper", "vector")
        if dim is not None:
            dim = check_positive_int(dim, "dim")
            if lo.ndim == 0:
                lo = np.full(dim, float(lo))
            if hi.ndim == 0:
                hi = np.full(dim, float(hi))
        elif lo.ndim == 0 and hi.ndim == 0:
            raise ValueError(
                "lower, upper: scalar bounds need an explicit dim= to broadcast (got two scalars)"
            )
        elif lo.ndim == 0 or hi.ndim == 0:
            raise ValueError(
                "lower, upper: got one scalar and one vector bound; pass dim= to broadcast a scalar"
            )
        lo = as_vector(lo, "lower", dim=dim, finite=False)
        hi = as_vector(hi, "upper", dim=lo.shape[0], finite=False)
        if np.any(np.isnan(lo)):
            raise ValueError("lower: expected numbers, got NaN")
        if np.any(np.isnan(hi)):
            raise ValueError("upper: expected numbers, got NaN")
        if np.any(lo == np.inf):
            raise ValueError("lower: expected entries < +inf")
        if np.any(hi == -np.inf):
            raise ValueError("upper: expected entries > -inf")
        bad = np.nonzero(lo > hi)[0]
        if bad.size:
            i = int(bad[0])
            raise ValueError(
                f"lower, upper: expected lower <= upper elementwise, got lower[{i}]={lo[i]} > "
                f"upper[{i}]={hi[i]}"
            )
        n = lo.shape[0]
        eye = np.eye(n)
        P = cls(np.vstack([eye, -eye]), np.concatenate([hi, -lo]), dim=n)
        if np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)):
            P._cache["bbox"] = (lo.copy(), hi.copy())
            P._cache["empty"] = False
            P._cache["bounded"] = True
        return P

    @classmethod
    def from_vertices(cls, V, *, tol: float = 1e-10) -> "Polytope":
        r"""Convex hull :math:`\mathrm{conv}\{v_1, \dots, v_k\}` in H-representation.

        Parameters
        ----------
        V : array_like, shape (k, n)
            Points (rows); ``k >= 1``. Repeated and interior points are allowed.
        tol : float
            Relative tolerance used to detect the affine hull, at each coordinate's own
            scale: a coordinate whose spread is below ``tol`` times its largest magnitude is
            constant (round-off); the others are scaled by their spread and singular values
            of the scaled, centred points below ``tol * max(1, sqrt(k))`` are zero. (A
            cut-off relative to the largest coordinate would flatten a coordinate of spread
            1e-5 next to one of 1e8.)

        Notes
        -----
        The full-dimensional case uses :class:`scipy.spatial.ConvexHull` facet equations
        (rows are unit normals, so ``b_i`` is the offset of face i).
        When the points span an affine subspace of dimension ``r < n`` the hull is computed
        in coordinates of that subspace and the subspace is added as pairs of opposite
        inequalities :math:`u_j^T x \le u_j^T c`, :math:`-u_j^T x \le -u_j^T c`.
        """
        V = as_matrix(V, "V")
        k, n = V.shape
        if k == 0:
            raise ValueError("V: expected at least one point (got shape (0, n))")
        if n == 0:
            raise ValueError("V: expected points with at least one coordinate")
        c = V.mean(axis=0)
        D = V - c
        scale = max(1.0, float(np.max(np.abs(V))))
        # each coordinate at its own scale: its spread, unless the spread is round-off of
        # a constant coordinate (below tol times the coordinate's own magnitude)
        spread = np.max(np.abs(D), axis=0)
        colscale = np.where(spread > tol * np.max(np.abs(V), axis=0), spread, 0.0)
        live = colscale > 0
        Dn = np.zeros_like(D)
        Dn[:, live] = D[:, live] / colscale[live]
        unscale = np.where(live, 1.0 / np.where(live, colscale, 1.0), 0.0)
        if k > 1 and np.any(live):
            _, s, Vt = np.linalg.svd(Dn, full_matrices=k < n)  # the k x k factor only when cheap
            r = int(np.sum(s > tol * max(1.0, np.sqrt(k))))
        else:
            Vt = np.eye(n)
            r = 0
        # z = basis_n^T D_s^-1 (x - c) with D_s = diag(colscale): map the rows back to x
        basis_n = Vt[:r].T  # (n, r), in scaled coordinates
        perp_n = Vt[r:].T  # (n, n - r)
        Z = Dn @ basis_n  # (k, r)
        basis = basis_n * unscale[:, None]  # rows act on x - c (flat coordinates: 0)
        perp = perp_n * np.where(live, unscale, 1.0)[:, None]  # flat coordinates: x_j = c_j
        idx = None  # indices of the extreme points, when known exactly
        if r == 0:
            Az, bz = np.zeros((0, 0)), np.zeros(0)
        elif r == 1:
            z = Z[:, 0]
            Az, bz = np.array([[1.0], [-1.0]]), np.array([z.max(), -z.min()])
            idx = np.array([int(np.argmin(z)), int(np.argmax(z))])
        else:
            from scipy.spatial import ConvexHull

            try:
                hull = ConvexHull(Z)
                idx = np.sort(hull.vertices)
            except Exception:  # qhull precision trouble: joggle
                hull = ConvexHull(Z, qhull_options="QJ")
            eq = hull.equations
            eq = _dedupe_rows(eq, 1e-10)
            Az, bz = eq[:, :-1], -eq[:, -1]
        # z = basis^T (x - c)  =>  Az basis^T x <= bz + Az basis^T c
        A_parts = [Az @ basis.T] if r > 0 else []
        b_parts = [bz + (Az @ basis.T) @ c] if r > 0 else []
        if r < n:
            A_parts += [perp.T, -perp.T]
            b_parts += [perp.T @ c, -(perp.T @ c)]
        A_out, b_out = np.vstack(A_parts), np.concatenate(b_parts)
        nrm = row_norms(A_out)
        ok = nrm > 0
        A_out[ok] /= nrm[ok, None]  # unit normals: b_i is the distance of face i (margins)
        b_out[ok] /= nrm[ok]
        P = cls(A_out, b_out, dim=n)
        P._cache["empty"] = False
        P._cache["bounded"] = True
        if r == 0:
            W = c[None, :].copy()
        elif idx is not None:
            W = V[idx] if r == n else c + (Z[idx] @ basis_n.T) * colscale
            W = _dedupe_rows(W, 1e-12 * max(1.0, float(np.max(np.abs(Dn)))), metric=(W - c) * unscale)
        else:
            W = None
        if W is not None:
            W.setflags(write=False)
            P._cache["vertices"] = W
        return P

    @classmethod
    def ball_outer(cls, center, radius: float, directions) -> "Polytope":
        r"""Outer polytope of the Euclidean ball :math:`\{x : \|x - c\| \le r\}`.

        Returns :math:`\{x : \ell_i^T x \le \ell_i^T c + r \|\ell_i\|\}`, exact in the given
        directions (bounded iff the directions positively span :math:`\mathbb{R}^n`).
        """
        c = as_vector(center, "center")
        r = float(radius)
        if not np.isfinite(r) or r < 0:
            raise ValueError(f"radius: expected a finite number >= 0, got {radius!r}")
        L = as_matrix(directions, "directions", shape=(None, c.shape[0]))
        return cls(L, L @ c + r * np.linalg.norm(L, axis=1))

    # ----------------------------------------------------------------------------------------
    # membership
    # ----------------------------------------------------------------------------------------
    def contains(self, x, tol: float = 1e-9):
        r"""Membership test :math:`A x \le b + \mathrm{tol}` (rows checked as given).

        Parameters
        ----------
        x : array_like, shape (n,) or (k, n)
            One point or a batch of points (rows).
        tol : float
            Absolute slack on every inequality.

        Returns
        -------
        bool or ndarray of bool, shape (k,)
        """
        X, single = as_points(x, "x", self._dim)
        out = satisfies(X, self._A, self._b, tol)
        return bool(out[0]) if single else out

    def __contains__(self, x) -> bool:
        X, single = as_points(x, "x", self._dim)
        if not single:
            raise ValueError("x: `in` expects a single point of shape (n,); use contains()")
        return bool(self.contains(X[0]))

    # ----------------------------------------------------------------------------------------
    # LP machinery
    # ----------------------------------------------------------------------------------------
    def _normalized_rows(self):
        """Rows scaled to unit norm; zero rows dropped (their feasibility is checked apart)."""
        if "normrows" not in self._cache:
            nrm = row_norms(self._A)
            nz = nrm > 0
            trivially_empty = bool(np.any(self._b[~nz] < 0))
            An = self._A[nz] / nrm[nz, None]
            bn = self._b[nz] / nrm[nz]
            self._cache["normrows"] = (An, bn, nz, nrm, trivially_empty)
        return self._cache["normrows"]

    def _lp(self) -> _LP:
        if "lp" not in self._cache:
            An, bn, *_ = self._normalized_rows()
            self._cache["lp"] = _LP(An, bn)
        return self._cache["lp"]

    def is_empty(self) -> bool:
        """Whether the set is empty (one feasibility LP; cached)."""
        if "empty" not in self._cache:
            An, bn, _, _, triv = self._normalized_rows()
            if triv:
                empty = True
            elif An.shape[0] == 0:
                empty = False
            else:
                status, _, _ = self._lp().solve(np.zeros(self._dim))
                if status == "unbounded_or_infeasible":  # cannot happen with zero cost
                    status = "infeasible"
                empty = status == "infeasible"
            self._cache["empty"] = empty
        return self._cache["empty"]

    def support_points(self, directions):
        r"""Support function and maximisers: :math:`h(\ell) = \max_{x \in P} \ell^T x`.

        Parameters
        ----------
        directions : array_like, shape (n,) or (k, n)

        Returns
        -------
        values : ndarray, shape (k,) (or float for a single direction)
            ``+inf`` where the set is unbounded in that direction, ``-inf`` for an empty set.
        points : ndarray, shape (k, n) (or (n,))
            A maximiser per direction; NaN rows where no maximiser exists.
        """
        L, single = as_points(directions, "directions", self._dim)
        k = L.shape[0]
        vals = np.empty(k)
        pts = np.full((k, self._dim), np.nan)
        if self.is_empty():
            vals[:] = -np.inf
        elif self._cache.get("vertices") is not None and self._cache["vertices"].shape[0] > 0:
            V = self._cache["vertices"]  # bounded with known vertices: exact and vectorised
            S = L @ V.T
            j = np.argmax(S, axis=1)
            vals[:] = S[np.arange(k), j]
            pts[:] = V[j]
        else:
            An, bn, *_ = self._normalized_rows()
            if An.shape[0] == 0:
                zero = ~np.any(L != 0, axis=1)
                vals[:] = np.where(zero, 0.0, np.inf)
                pts[zero] = 0.0
            else:
                lp = self._lp()
                for i in range(k):
                    status, v, xs = lp.solve(L[i])
                    if not np.any(L[i]):
                        vals[i] = 0.0
                        pts[i] = xs if xs is not None else np.nan
                        continue
                    if status == "optimal":
                        vals[i] = float(L[i] @ xs)
                        pts[i] = xs
                    elif status in ("unbounded", "unbounded_or_infeasible"):
                        vals[i] = np.inf  # the set is known to be non-empty
                    else:  # pragma: no cover - infeasible after a feasible solve
                        raise RuntimeError("HiGHS reported infeasible on a non-empty polytope")
        if single:
            return float(vals[0]), pts[0]
        return vals, pts

    def support(self, directions):
        r"""Support function :math:`h_P(\ell) = \sup_{x \in P} \ell^T x`, batched.

        Parameters
        ----------
        directions : array_like, shape (n,) or (k, n)

        Returns
        -------
        float or ndarray, shape (k,)
            ``+inf`` where unbounded in that direction, ``-inf`` for the empty set.

        Notes
        -----
        One HiGHS model is built per polytope (cached) and only the objective changes
        between directions, so the simplex warm-starts.
        """
        return self.support_points(directions)[0]

    def box_bounds(self, bounded: bool = False):
        r"""``(lower, upper)`` when the H-representation is an axis-aligned box, else ``None``.

        A box here means every row of ``A`` has exactly one nonzero entry (read off the
        rows, no LP). Coordinates without a bound get ``±inf``; with ``bounded=True`` a box
        with an infinite bound is reported as ``None``. The one place in the project where
        "is this set a box?" is decided (input boxes, box targets, box obstacles).
        """
        if "box_bounds" not in self._cache:
            A, b = self._A, self._b
            lower = np.full(self._dim, -np.inf)
            upper = np.full(self._dim, np.inf)
            result = (lower, upper)
            for row, bi in zip(A, b):
                nz = np.flatnonzero(np.abs(row) > 1e-14 * max(1.0, float(np.max(np.abs(row)))))
                if nz.size != 1:
                    result = None
                    break
                j = int(nz[0])
                if row[j] > 0:
                    upper[j] = min(upper[j], bi / row[j])
                else:
                    lower[j] = max(lower[j], bi / row[j])
            self._cache["box_bounds"] = result
        res = self._cache["box_bounds"]
        if res is None:
            return None
        lower, upper = res
        if bounded and not (np.all(np.isfinite(lower)) and np.all(np.isfinite(upper))):
            return None
        return lower.copy(), upper.copy()

    def bounding_box(self):
        r"""Tightest axis-aligned box: ``(lower, upper)`` with
        :math:`u_i = h(e_i)`, :math:`l_i = -h(-e_i)`.

        Entries are infinite where the set is unbounded; for the empty set
        ``lower = +inf`` and ``upper = -inf``.
        """
        if "bbox" not in self._cache:
            n = self._dim
            h = self.support(np.vstack([np.eye(n), -np.eye(n)]))
            self._cache["bbox"] = (-h[n:], h[:n])
        lo, hi = self._cache["bbox"]
        return lo.copy(), hi.copy()

    def is_bounded(self) -> bool:
        """Whether the set is bounded (the empty set is bounded)."""
        if "bounded" not in self._cache:
            if self.is_empty():
                self._cache["bounded"] = True
            else:
                lo, hi = self.bounding_box()
                self._cache["bounded"] = bool(np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)))
        return self._cache["bounded"]

    # ----------------------------------------------------------------------------------------
    # simple set operations
    # ----------------------------------------------------------------------------------------
    def _check_same_dim(self, other: "Polytope", name: str = "other") -> None:
        if not isinstance(other, Polytope):
            raise TypeError(f"{name}: expected a Polytope, got {type(other).__name__}")
        if other.dim != self._dim:
            raise ValueError(f"{name}: expected a polytope of dimension {self._dim}, got {other.dim}")

    def translate(self, v) -> "Polytope":
        r""":math:`P + v = \{x + v : x \in P\} = \{y : A y \le b + A v\}`."""
        v = as_vector(v, "v", dim=self._dim)
        return Polytope(self._A, self._b + self._A @ v, dim=self._dim)

    def intersect(self, other: "Polytope") -> "Polytope":
        r""":math:`P \cap Q`: the rows of both stacked."""
        self._check_same_dim(other)
        return Polytope(np.vstack([self._A, other.A]), np.concatenate([self._b, other.b]), dim=self._dim)

    def __and__(self, other):
        if isinstance(other, Polytope):
            return self.intersect(other)
        return NotImplemented

    def cartesian_product(self, other: "Polytope") -> "Polytope":
        r""":math:`P \times Q = \{(x, y) : A_P x \le b_P,\ A_Q y \le b_Q\}` (block-diagonal rows)."""
        if not isinstance(other, Polytope):
            raise TypeError(f"other: expected a Polytope, got {type(other).__name__}")
        n1, n2 = self._dim, other.dim
        A = np.zeros((self.n_constraints + other.n_constraints, n1 + n2))
        A[: self.n_constraints, :n1] = self._A
        A[self.n_constraints :, n1:] = other.A
        return Polytope(A, np.concatenate([self._b, other.b]), dim=n1 + n2)

    def normalize(self) -> "Polytope":
        r"""Same set with unit-norm rows :math:`a_i / \|a_i\|`; zero rows are dropped
        (or the result is :meth:`empty` when a zero row reads :math:`0 \le b_i < 0`)."""
        An, bn, _, _, triv = self._normalized_rows()
        if triv:
            return Polytope.empty(self._dim)
        return Polytope(An, bn, dim=self._dim)

    # ----------------------------------------------------------------------------------------
    # Chebyshev centre, dimension, affine hull
    # ----------------------------------------------------------------------------------------
    def chebyshev_center(self):
        r"""Centre and radius of the largest Euclidean ball inside the set.

        Solves the LP :math:`\max_{x, r \ge 0} r` s.t. :math:`a_i^T x + r \|a_i\| \le b_i`.

        Returns
        -------
        center : ndarray, shape (n,) or None
            ``None`` when the set is empty. The centre need not be unique (e.g. for a
            non-cubic box); any maximiser is returned.
        radius : float
            ``-inf`` for the empty set, ``0`` for a non-empty lower-dimensional set and
            ``+inf`` when the set contains balls of every radius (then ``center`` is some point
            of the set with a unit ball around it).
        """
        if "cheb" not in self._cache:
            n = self._dim
            An, bn, _, _, triv = self._normalized_rows()
            if triv:
                res = (None, -np.inf)
            elif An.shape[0] == 0:
                res = (np.zeros(n), np.inf)
            else:
                import highspy

                Aext = np.hstack([An, np.ones((An.shape[0], 1))])
                lo = np.concatenate([np.full(n, -highspy.kHighsInf), [0.0]])
                hi = np.concatenate([np.full(n, highspy.kHighsInf), [highspy.kHighsInf]])
                lp = _LP(Aext, bn, extra_cols_bounds=(lo, hi))
                cost = np.zeros(n + 1)
                cost[-1] = 1.0
                status, val, xr = lp.solve(cost)
                if status == "infeasible":
                    res = (None, -np.inf)
                elif status == "optimal":
                    res = (xr[:n], max(float(xr[-1]), 0.0))
                else:  # unbounded radius: cap it to find a point with a unit ball
                    lp.h.changeColBounds(n, 0.0, 1.0)
                    status, val, xr = lp.solve(cost)
                    res = (xr[:n], np.inf)
            self._cache["cheb"] = res
            if "empty" not in self._cache:
                self._cache["empty"] = res[0] is None
        c, r = self._cache["cheb"]
        return (None if c is None else c.copy()), r

    def is_full_dimensional(self, tol: float = 1e-8) -> bool:
        """Whether the set has a non-empty interior (Chebyshev radius > ``tol``)."""
        return bool(self.chebyshev_center()[1] > tol)

    def _affine_hull(self):
        """``(x0, N, Pred)``: the set is ``{x0 + N z : z in Pred}`` with ``N`` orthonormal
        (n, d) spanning the affine hull and ``Pred`` full-dimensional in R^d (None if d = 0)."""
        if "affhull" not in self._cache:
            if self.is_empty():
                raise ValueError("the polytope is empty: it has no affine hull")
            n = self._dim
            c, r = self.chebyshev_center()
            An, bn, *_ = self._normalized_rows()
            if r > 1e-8 or An.shape[0] == 0:
                self._cache["affhull"] = (c, np.eye(n), self)
            else:
                mins = -self.support(-An)
                slack = bn - mins
                eq = slack <= 1e-7 * np.maximum(1.0, np.abs(bn))
                if not np.any(eq):  # thin but no implicit equality: keep as is
                    self._cache["affhull"] = (c, np.eye(n), self)
                else:
                    Aeq, beq = An[eq], bn[eq]
                    _, s, Vt = np.linalg.svd(Aeq, full_matrices=True)
                    rk = int(np.sum(s > 1e-9 * max(1.0, s[0])))
                    N = Vt[rk:].T
                    x0 = c - np.linalg.pinv(Aeq) @ (Aeq @ c - beq)
                    d = n - rk
                    if d == 0:
                        self._cache["affhull"] = (x0, N, None)
                    else:
                        Ared = An[~eq] @ N
                        bred = bn[~eq] - An[~eq] @ x0
                        self._cache["affhull"] = (x0, N, Polytope(Ared, bred, dim=d))
        return self._cache["affhull"]

    def affine_dimension(self) -> int:
        """Dimension of the affine hull (``-1`` for the empty set)."""
        if self.is_empty():
            return -1
        return self._affine_hull()[1].shape[1]

    def interior_point(self) -> np.ndarray:
        """A point of the relative interior (the Chebyshev centre when full-dimensional).

        Raises
        ------
        ValueError
            If the set is empty.
        """
        if self.is_empty():
            raise ValueError("the polytope is empty: it has no interior point")
        x0, N, Pred = self._affine_hull()
        if Pred is self:
            return self.chebyshev_center()[0]
        if Pred is None:
            return x0.copy()
        return x0 + N @ Pred.chebyshev_center()[0]

    # ----------------------------------------------------------------------------------------
    # vertices and volume
    # ----------------------------------------------------------------------------------------
    def vertices(self) -> np.ndarray:
        r"""Vertices of a bounded polytope, shape ``(k, n)`` (``(0, n)`` when empty).

        Uses :class:`scipy.spatial.HalfspaceIntersection` with the Chebyshev centre as
        interior point; lower-dimensional sets are handled in their affine hull, which is
        found from the implicit equalities (rows with :math:`\min_P a_i^T x = b_i`).

        Raises
        ------
        ValueError
            If the set is unbounded.
        """
        if "vertices" not in self._cache:
            n = self._dim
            if self.is_empty():
                V = np.zeros((0, n))
            elif not self.is_bounded():
                raise ValueError(
                    "vertices: the polytope is unbounded (it has rays, not only vertices); "
                    "intersect it with a box first"
                )
            elif n == 1:
                lo, hi = self.bounding_box()
                V = np.array([[lo[0]], [hi[0]]]) if hi[0] - lo[0] > 1e-12 * max(1, abs(lo[0])) \
                    else np.array([[lo[0]]])
            else:
                x0, N, Pred = self._affine_hull()
                if Pred is None:
                    V = x0[None, :].copy()
                elif Pred is not self:
                    V = x0 + Pred.vertices() @ N.T
                else:
                    V = self._vertices_full()
            V.setflags(write=False)
            self._cache["vertices"] = V
        return self._cache["vertices"]

    def _vertices_full(self) -> np.ndarray:
        from scipy.spatial import HalfspaceIntersection

        # in coordinates scaled to the bounding box, y = (x - mid) / half, so that a set of
        # width 1e8 in one coordinate and 1e-5 in another is a well-shaped one for qhull
        An, bn, *_ = self._normalized_rows()
        c, _ = self.chebyshev_center()
        lo, up = self.bounding_box()
        mid, half = 0.5 * (lo + up), 0.5 * (up - lo)
        half = np.where(half > 0, half, 1.0)
        Ay = An * half[None, :]
        by = bn - An @ mid
        nrm = row_norms(Ay)
        Ay, by = Ay / nrm[:, None], by / nrm
        hs = np.hstack([Ay, -by[:, None]])
        cy = (c - mid) / half
        try:
            hi = HalfspaceIntersection(hs, cy)
        except Exception:
            hi = HalfspaceIntersection(hs, cy, qhull_options="QJ")
        Y = hi.intersections
        Y = Y[np.all(np.isfinite(Y), axis=1)]
        Y = _dedupe_rows(Y, 1e-8)
        return mid + Y * half

    def volume(self) -> float:
        r"""Lebesgue measure in :math:`\mathbb{R}^n` (exact via qhull on the vertices).

        Returns ``0`` for empty or lower-dimensional sets.

        Raises
        ------
        ValueError
            If the set is unbounded.
        """
        if self.is_empty():
            return 0.0
        if not self.is_bounded():
            raise ValueError("volume: the polytope is unbounded (infinite volume)")
        if not self.is_full_dimensional():
            return 0.0
        if self._dim == 1:
            lo, hi = self.bounding_box()
            return float(hi[0] - lo[0])
        from scipy.spatial import ConvexHull

        return float(ConvexHull(self.vertices()).volume)

    # ----------------------------------------------------------------------------------------
    # containment and equality
    # ----------------------------------------------------------------------------------------
    def issubset(self, other, tol: float = 1e-7) -> bool:
        r"""Whether :math:`P \subseteq Q`.

        For a polytope ``other`` = :math:`\{x : c_j^T x \le d_j\}` this checks
        :math:`h_P(c_j) \le d_j + \mathrm{tol}` for every row (unit-normalised rows, tolerance
        relative to :math:`\max(1, |d_j|)`). For any other convex set with a ``contains``
        method (e.g. an :class:`~sreach_gym.models.Ellipsoid`) it checks the vertices of this
        (bounded) polytope.
        """
        if self.is_empty():
            return True
        if isinstance(other, Polytope):
            self._check_same_dim(other)
            An, bn, _, _, triv = other._normalized_rows()
            if triv:
                return False
            if An.shape[0] == 0:
                return True
            h = self.support(An)
            return bool(np.all(h <= bn + tol * np.maximum(1.0, np.abs(bn))))
        if hasattr(other, "contains"):
            if not self.is_bounded():
                raise ValueError("issubset: an unbounded polytope can only be tested against a Polytope")
            return bool(np.all(other.contains(self.vertices(), tol=tol)))
        raise TypeError(f"other: expected a Polytope or a set with contains(), got {type(other).__name__}")

    def issuperset(self, other, tol: float = 1e-7) -> bool:
        """Whether ``other`` ⊆ self (``other`` a Polytope)."""
        return other.issubset(self, tol=tol)

    def equals(self, other: "Polytope", tol: float = 1e-7) -> bool:
        """Set equality: ``self.issubset(other) and other.issubset(self)``."""
        self._check_same_dim(other)
        return self.issubset(other, tol) and other.issubset(self, tol)

    # ----------------------------------------------------------------------------------------
    # redundancy
    # ----------------------------------------------------------------------------------------
    def remove_redundancy(self, tol: float = 1e-9) -> "Polytope":
        r"""Same set with redundant rows removed (rows returned unit-normalised).

        Row :math:`i` is redundant when :math:`\max\{a_i^T x : a_j^T x \le b_j\ (j \ne i,
        j \text{ kept}),\ a_i^T x \le b_i + 1\} \le b_i + \mathrm{tol}`; rows are tested in
        order against the rows still kept (so one of two duplicate rows survives). An
        empty set becomes :meth:`empty`. One HiGHS model is reused (only row bounds change).
        """
        n = self._dim
        if self.is_empty():
            return Polytope.empty(n)
        An, bn, *_ = self._normalized_rows()
        if An.shape[0] == 0:
            return Polytope.full(n)
        # merge parallel duplicates: same normal -> keep the smallest b
        key = np.round(An, 12)
        _, inv = np.unique(key, axis=0, return_inverse=True)
        inv = inv.reshape(-1)
        best = {}
        for i, g in enumerate(inv):
            if g not in best or bn[i] < bn[best[g]]:
                best[g] = i
        idx = np.array(sorted(best.values()), dtype=int)
        A1, b1 = An[idx], bn[idx]
        m = A1.shape[0]
        if m == 1:
            return Polytope(A1, b1, dim=n)
        lp = _LP(A1, b1)
        keep = np.ones(m, dtype=bool)
        for i in range(m):
            lp.set_row_upper(i, b1[i] + 1.0)
            status, val, x = lp.solve(A1[i])
            if status == "optimal" and A1[i] @ x <= b1[i] + tol * max(1.0, abs(b1[i])):
                keep[i] = False
                lp.set_row_upper(i, np.inf)
            else:
                lp.set_row_upper(i, b1[i])
        P = Polytope(A1[keep], b1[keep], dim=n)
        P._cache["empty"] = False
        return P

    # ----------------------------------------------------------------------------------------
    # maps
    # ----------------------------------------------------------------------------------------
    def preimage(self, M, c=None) -> "Polytope":
        r"""Inverse image :math:`\{x : M x + c \in P\} = \{x : A M x \le b - A c\}` (exact).

        Parameters
        ----------
        M : array_like, shape (n, q)
        c : array_like, shape (n,), optional
        """
        M = as_matrix(M, "M", shape=(self._dim, None))
        c = np.zeros(self._dim) if c is None else as_vector(c, "c", dim=self._dim)
        return Polytope(self._A @ M, self._b - self._A @ c, dim=M.shape[1])

    def affine_map(self, M, c=None) -> "Polytope":
        r"""Image :math:`M P + c = \{M x + c : x \in P\}`.

        Parameters
        ----------
        M : array_like, shape (p, n)
        c : array_like, shape (p,), optional

        Notes
        -----
        Exact in all cases. Invertible square ``M``: :math:`\{y : A M^{-1} (y - c) \le b\}`.
        Otherwise, with the SVD :math:`M = U_r S_r V_r^T`, the image is
        :math:`\{c + U_r z : z \in Z\}` where :math:`Z` is the projection onto the first
        :math:`r` coordinates of the preimage of P under :math:`(z, w) \mapsto
        V_r S_r^{-1} z + V_\perp w`; the projection uses the vertices when the set is bounded
        and Fourier–Motzkin elimination otherwise, and the range of M is added as equality
        pairs :math:`U_\perp^T (y - c) = 0`.
        """
        M = as_matrix(M, "M", shape=(None, self._dim))
        p = M.shape[0]
        c = np.zeros(p) if c is None else as_vector(c, "c", dim=p)
        if self.is_empty():
            return Polytope.empty(p)
        n = self._dim
        if p == n and np.linalg.cond(M) < 1e10:
            Minv = np.linalg.inv(M)
            A2 = self._A @ Minv
            return Polytope(A2, self._b + A2 @ c, dim=p)
        if self.is_bounded():
            return Polytope.from_vertices(self.vertices() @ M.T + c)
        # rank of M at each output coordinate's own scale: M = D Mt with unit rows Mt
        rn = row_norms(M)
        if np.any(rn == 0) or np.max(rn) > 1e3 * np.min(rn):
            live = rn > 0
            parts_A, parts_b = [], []
            if np.any(live):
                # {Mt x} with unit rows Mt; then y = c + D (Mt x) and y_i = c_i on zero rows
                img = self.affine_map(M[live] / rn[live][:, None])
                A_y = np.zeros((img.A.shape[0], p))
                A_y[:, live] = img.A / rn[live][None, :]
                parts_A.append(A_y)
                parts_b.append(img.b + A_y @ c)
            flat = np.flatnonzero(~live)
            if flat.size:
                E = np.eye(p)[flat]
                parts_A += [E, -E]
                parts_b += [c[flat], -c[flat]]
            return Polytope(np.vstack(parts_A), np.concatenate(parts_b), dim=p)
        U, s, Vt = np.linalg.svd(M, full_matrices=True)
        r = int(np.sum(s > 1e-12 * max(1.0, s[0] if s.size else 0.0)))
        Ur, Uperp = U[:, :r], U[:, r:]
        if r == 0:
            Z = None
        else:
            T = np.hstack([Vt[:r].T / s[:r], Vt[r:].T])  # x = T (z, w)
            Z = self.preimage(T).project(list(range(r)))
        parts_A, parts_b = [], []
        if Z is not None:
            # z = Ur^T (y - c)
            parts_A.append(Z.A @ Ur.T)
            parts_b.append(Z.b + Z.A @ (Ur.T @ c))
        if r < p:
            parts_A += [Uperp.T, -Uperp.T]
            parts_b += [Uperp.T @ c, -(Uperp.T @ c)]
        return Polytope(np.vstack(parts_A), np.concatenate(parts_b), dim=p)

    def scale(self, s) -> "Polytope":
        r"""Scaling about the origin :math:`sP = \{s x : x \in P\}`.

        ``s`` is a scalar (:math:`\{y : A y \le s b\}` for :math:`s > 0`) or a vector of
        per-coordinate factors (:math:`\mathrm{diag}(s) P`).
        """
        arr = np.asarray(s, dtype=float)
        if arr.ndim == 0:
            val = float(arr)
            if not np.isfinite(val):
                raise ValueError(f"s: expected a finite scale factor, got {s!r}")
            if val > 0:
                return Polytope(self._A, val * self._b, dim=self._dim)
            if val < 0:
                return Polytope(-self._A, -val * self._b, dim=self._dim)
            if self.is_empty():
                return Polytope.empty(self._dim)
            return Polytope.from_vertices(np.zeros((1, self._dim)))
        v = as_vector(arr, "s", dim=self._dim)
        return self.affine_map(np.diag(v))

    # ----------------------------------------------------------------------------------------
    # Minkowski operations
    # ----------------------------------------------------------------------------------------
    def minkowski_sum(self, other, directions=None) -> "Polytope":
        r"""Minkowski sum :math:`P \oplus Q = \{x + y : x \in P, y \in Q\}`.

        Parameters
        ----------
        other : Polytope, Ellipsoid or any object with ``support(directions)``
        directions : array_like, shape (k, n), optional
            Extra directions for the outer approximation.

        Returns
        -------
        Polytope

        Notes
        -----
        * ``other`` a Polytope and no ``directions``: **exact**. Bounded operands: convex hull
          of the pairwise vertex sums. Otherwise: Fourier–Motzkin projection of
          :math:`\{(z, x) : A_P x \le b_P,\ A_Q (z - x) \le b_Q\}` onto ``z``.
        * otherwise: **outer approximation** :math:`\{x : \ell_i^T x \le h_P(\ell_i) +
          h_Q(\ell_i)\}` over the facet normals of P (and of Q when it is a polytope) and the
          given ``directions``. It is tight in each of these directions (exact support
          values), and exact when the normals of P contain all facet normals of the sum
          (e.g. boxes, or 2-D polygons with the normals of both operands).
        """
        n = self._dim
        if isinstance(other, Polytope):
            self._check_same_dim(other)
        elif not hasattr(other, "support"):
            raise TypeError(
                f"other: expected a Polytope or a set with support(directions), "
                f"got {type(other).__name__}"
            )
        elif getattr(other, "dim", n) != n:
            raise ValueError(f"other: expected a set of dimension {n}, got {other.dim}")
        if self.is_empty() or (isinstance(other, Polytope) and other.is_empty()):
            return Polytope.empty(n)
        if isinstance(other, Polytope) and directions is None:
            if self.is_bounded() and other.is_bounded():
                V1, V2 = self.vertices(), other.vertices()
                V = (V1[:, None, :] + V2[None, :, :]).reshape(-1, n)
                return Polytope.from_vertices(V)
            # exact lifted projection: variables (z, x)
            m1, m2 = self.n_constraints, other.n_constraints
            A = np.zeros((m1 + m2, 2 * n))
            A[:m1, n:] = self._A
            A[m1:, :n] = other.A
            A[m1:, n:] = -other.A
            return Polytope(A, np.concatenate([self._b, other.b]), dim=2 * n).project(list(range(n)))
        An, bn, _, _, _ = self._normalized_rows()
        Ls = [An]
        if isinstance(other, Polytope):
            Ls.append(other._normalized_rows()[0])
        if directions is not None:
            D = as_matrix(directions, "directions", shape=(None, n))
            nrm = np.linalg.norm(D, axis=1)
            Ls.append(D[nrm > 0] / nrm[nrm > 0, None])
        L = np.vstack(Ls)
        if L.shape[0] == 0:
            return Polytope.full(n)
        L = _dedupe_rows(L, 1e-12)
        h = self.support(L) + np.asarray(other.support(L), dtype=float)
        return Polytope(L, h, dim=n)

    def pontryagin_difference(self, other) -> "Polytope":
        r"""Pontryagin difference :math:`P \ominus Q = \{x : x + Q \subseteq P\}` (exact).

        .. math:: P \ominus Q = \{x : A x \le b - h_Q(A^T)\},

        i.e. each row :math:`a_i^T x \le b_i` becomes :math:`a_i^T x \le b_i - h_Q(a_i)`.
        ``other`` may be a Polytope, an Ellipsoid, any object with ``support(directions)``,
        or a vector (then :math:`P \ominus \{v\} = P - v`). A direction in which Q is
        unbounded gives the empty set; an empty Q gives :math:`\mathbb{R}^n`.
        """
        n = self._dim
        if isinstance(other, Polytope):
            self._check_same_dim(other)
        elif not hasattr(other, "support"):
            try:
                v = as_vector(other, "other", dim=n)
            except (TypeError, ValueError):
                raise TypeError(
                    f"other: expected a Polytope, a vector or a set with support(directions), "
                    f"got {type(other).__name__}"
                ) from None
            return self.translate(-v)
        elif getattr(other, "dim", n) != n:
            raise ValueError(f"other: expected a set of dimension {n}, got {other.dim}")
        if self.n_constraints == 0:
            return Polytope.full(n)
        h = np.asarray(other.support(self._A), dtype=float).reshape(-1)
        return Polytope(self._A, self._b - h, dim=n)

    # ----------------------------------------------------------------------------------------
    # projection and slicing
    # ----------------------------------------------------------------------------------------
    def _check_dims(self, dims, name: str = "dims") -> list:
        try:
            d = [int(i) for i in np.atleast_1d(np.asarray(dims))]
        except (TypeError, ValueError):
            raise TypeError(f"{name}: expected a sequence of coordinate indices, got {dims!r}") from None
        if len(d) == 0:
            raise ValueError(f"{name}: expected at least one coordinate index")
        if len(set(d)) != len(d):
            raise ValueError(f"{name}: expected distinct coordinate indices, got {d}")
        bad = [i for i in d if not 0 <= i < self._dim]
        if bad:
            raise ValueError(f"{name}: indices must lie in [0, {self._dim}), got {bad}")
        return d

    def project(self, dims) -> "Polytope":
        r"""Projection :math:`\{x_{\mathrm{dims}} : x \in P\}` onto the coordinates ``dims``
        (in that order). Exact: via the vertices for bounded sets, by Fourier–Motzkin
        elimination (with LP redundancy removal after each step) otherwise."""
        d = self._check_dims(dims)
        if self.is_empty():
            return Polytope.empty(len(d))
        if len(d) == self._dim:
            return Polytope(self._A[:, d], self._b, dim=self._dim)
        if self.is_bounded():
            return Polytope.from_vertices(self.vertices()[:, d])
        others = [i for i in range(self._dim) if i not in d]
        cur = self.remove_redundancy()
        cols = list(range(self._dim))
        A, b = cur.A, cur.b
        for j in others:
            k = cols.index(j)
            A, b = _fm_eliminate(A, b, k)
            cols.pop(k)
            if A.shape[0] == 0:
                break
            cur = Polytope(A, b, dim=len(cols)).remove_redundancy()
            A, b = cur.A, cur.b
        perm = [cols.index(i) for i in d]
        if A.shape[0] == 0:
            return Polytope.full(len(d))
        return Polytope(A[:, perm], b, dim=len(d))

    def slice(self, dims, fixed) -> "Polytope":
        r"""Section with the coordinates not in ``dims`` fixed (exact in H-representation).

        .. math:: \{z : A_{:, \mathrm{dims}}\, z \le b - A_{:, \mathrm{rest}}\, v\}

        Parameters
        ----------
        dims : sequence of int
            Coordinates that remain free (the result uses them in this order).
        fixed : array_like or dict
            Values ``v`` of the other coordinates: a vector of length ``n - len(dims)`` (the
            remaining coordinates in increasing order), a full point of length ``n`` (its
            entries in ``dims`` are ignored), or a dict ``{index: value}``.
        """
        d = self._check_dims(dims)
        rest = [i for i in range(self._dim) if i not in d]
        if isinstance(fixed, dict):
            if sorted(int(k) for k in fixed) != rest:
                raise ValueError(f"fixed: expected values for the coordinates {rest}, got keys {sorted(fixed)}")
            v = np.array([float(fixed[k]) for k in sorted(fixed, key=int)])
            v = as_vector(v, "fixed")
        elif fixed is None:
            if rest:
                raise ValueError(f"fixed: expected values for the coordinates {rest}, got None")
            v = np.zeros(0)
        else:
            v = np.asarray(fixed, dtype=float).reshape(-1)
            if v.shape[0] == self._dim and len(rest) != self._dim:
                v = v[rest]
            v = as_vector(v, "fixed", dim=len(rest)) if rest else np.zeros(0)
        b = self._b - (self._A[:, rest] @ v if rest else 0.0)
        return Polytope(self._A[:, d], b, dim=len(d))

    # ----------------------------------------------------------------------------------------
    # sampling and plotting
    # ----------------------------------------------------------------------------------------
    def sample_uniform(self, n_samples: int, rng=None) -> np.ndarray:
        r"""Uniform samples from the set, shape ``(n_samples, n)``.

        Vectorised rejection from the bounding box; when the acceptance rate is below 5 %
        (thin or high-dimensional sets) it switches to an exact simplex decomposition
        (Delaunay triangulation of the vertices, simplices drawn with probability
        proportional to volume, Dirichlet(1, ..., 1) barycentric weights).

        Raises
        ------
        ValueError
            If the set is empty, unbounded or lower-dimensional (zero volume).
        """
        from .validation import as_generator

        n_samples = check_positive_int(n_samples, "n_samples", minimum=0)
        rng = as_generator(rng)
        if self.is_empty():
            raise ValueError("sample_uniform: the polytope is empty")
        if not self.is_bounded():
            raise ValueError("sample_uniform: the polytope is unbounded")
        if not self.is_full_dimensional():
            raise ValueError("sample_uniform: the polytope is lower-dimensional (zero volume)")
        n = self._dim
        if n_samples == 0:
            return np.zeros((0, n))
        lo, hi = self.bounding_box()
        out = []
        got = 0
        drawn = 0
        batch = max(256, 2 * n_samples)
        while got < n_samples:
            X = rng.uniform(lo, hi, size=(batch, n))
            drawn += batch
            X = X[self.contains(X, tol=0.0)]
            out.append(X)
            got += X.shape[0]
            if got < n_samples and got < 0.05 * drawn:
                return self._sample_simplices(n_samples, rng)
        return np.vstack(out)[:n_samples]

    def _sample_simplices(self, n_samples: int, rng) -> np.ndarray:
        n = self._dim
        V = self.vertices()
        if n == 1:
            return rng.uniform(V.min(), V.max(), size=(n_samples, 1))
        from math import factorial

        from scipy.spatial import Delaunay

        tri = Delaunay(V)
        S = V[tri.simplices]  # (s, n+1, n)
        vols = np.abs(np.linalg.det(S[:, 1:, :] - S[:, :1, :])) / factorial(n)
        idx = rng.choice(len(vols), size=n_samples, p=vols / vols.sum())
        W = rng.dirichlet(np.ones(n + 1), size=n_samples)
        return np.einsum("kj,kjn->kn", W, S[idx])

    def plot(self, ax=None, dims=(0, 1), fixed=None, **kwargs):
        r"""Draw the 2-D set (``dim == 2``) or its 2-D slice onto ``dims`` at ``fixed``.

        Parameters
        ----------
        ax : matplotlib Axes, optional
            Defaults to ``plt.gca()``.
        dims : pair of int
            The two coordinates to draw (x-axis, y-axis).
        fixed : array_like or dict, optional
            Values of the other coordinates (see :meth:`slice`); required when ``dim > 2``.
        **kwargs
            Passed to :class:`matplotlib.patches.Polygon` (defaults ``alpha=0.4``).

        Returns
        -------
        matplotlib.patches.Polygon or None
            ``None`` (nothing drawn) when the slice is empty. Never calls ``plt.show``.
        """
        import matplotlib.pyplot as plt

        d = self._check_dims(dims)
        if len(d) != 2:
            raise ValueError(f"dims: expected two coordinate indices, got {d}")
        S = self.slice(d, fixed if fixed is not None else ({} if self._dim == 2 else None))
        if ax is None:
            ax = plt.gca()
        if S.is_empty():
            return None
        if not S.is_bounded():
            raise ValueError("plot: the (sliced) polytope is unbounded; intersect it with a box")
        V = S.vertices()
        if V.shape[0] >= 3:
            V = order_ccw(V)
        return draw_polygon(ax, V, **kwargs)

    # ----------------------------------------------------------------------------------------
    # operators
    # ----------------------------------------------------------------------------------------
    def _is_vector_like(self, other) -> bool:
        if isinstance(other, (Polytope,)) or hasattr(other, "support"):
            return False
        try:
            arr = np.asarray(other, dtype=float)
        except (TypeError, ValueError):
            return False
        return arr.ndim <= 1 or (arr.ndim == 2 and 1 in arr.shape)

    def __add__(self, other):
        if isinstance(other, Polytope) or hasattr(other, "support"):
            return self.minkowski_sum(other)
        if self._is_vector_like(other):
            return self.translate(as_vector(other, "other", dim=self._dim) if np.ndim(other) else
                                  np.full(self._dim, float(other)))
        return NotImplemented

    __radd__ = __add__

    def __sub__(self, other):
        if isinstance(other, Polytope) or hasattr(other, "support"):
            return self.pontryagin_difference(other)
        if self._is_vector_like(other):
            v = as_vector(other, "other", dim=self._dim) if np.ndim(other) else np.full(self._dim, float(other))
            return self.translate(-v)
        return NotImplemented

    def __rmatmul__(self, M):
        return self.affine_map(M)

    def __mul__(self, s):
        if np.ndim(s) == 0:
            try:
                return self.scale(float(s))
            except TypeError:
                return NotImplemented
        return NotImplemented

    __rmul__ = __mul__

    def __neg__(self):
        return self.scale(-1.0)

    def __repr__(self) -> str:
        return f"Polytope(dim={self._dim}, n_constraints={self.n_constraints})"


def _fm_eliminate(A: np.ndarray, b: np.ndarray, k: int):
    """One Fourier–Motzkin step: eliminate column ``k`` of ``{x : A x <= b}``."""
    col = A[:, k]
    scale = np.maximum(np.linalg.norm(A, axis=1), 1e-300)
    pos = col > 1e-12 * scale
    neg = col < -1e-12 * scale
    zer = ~(pos | neg)
    Ap, bp = A[pos] / col[pos, None], b[pos] / col[pos]
    Aq, bq = A[neg] / (-col[neg, None]), b[neg] / (-col[neg])
    newA = (Ap[:, None, :] + Aq[None, :, :]).reshape(-1, A.shape[1])
    newb = (bp[:, None] + bq[None, :]).reshape(-1)
    A2 = np.vstack([A[zer], newA])
    b2 = np.concatenate([b[zer], newb])
    return np.delete(A2, k, axis=1), b2
