r"""Ellipsoids :math:`\{x : (x - c)^T Q^{-1} (x - c) \le 1\}` with PSD (possibly singular) shape.

For a singular shape matrix the set is the image of the unit ball under the symmetric PSD
square root, :math:`\mathcal{E} = \{c + Q^{1/2} u : \|u\| \le 1\}`, which coincides with the
formula above on the range of :math:`Q` (with the pseudo-inverse) and is flat elsewhere.
"""

from __future__ import annotations

import numpy as np

from .validation import as_matrix, as_points, as_vector, check_finite, check_probability, psd_factor, row_norms

__all__ = ["Ellipsoid"]


class Ellipsoid:
    r"""Ellipsoid :math:`\mathcal{E}(c, Q) = \{c + Q^{1/2} u : \|u\|_2 \le 1\}`.

    Equivalently :math:`\{x : (x - c)^T Q^{-1} (x - c) \le 1\}` when :math:`Q \succ 0`.

    Parameters
    ----------
    center : array_like, shape (n,)
        Centre :math:`c`.
    shape : array_like, shape (n, n)
        Symmetric positive semidefinite shape matrix :math:`Q`, validated and factored by
        :func:`~sreach_gym.models.validation.psd_factor` at each coordinate's own scale:
        :math:`Q = D R D` with :math:`D = \operatorname{diag}(Q)^{1/2}`; symmetric within
        ``1e-10 sqrt(Q_ii Q_jj)`` (then symmetrised), the correlation matrix :math:`R` PSD
        within ``1e-12``, and directions whose eigenvalue of :math:`R` is at most ``1e-12``
        are flat. An axis of half-length 1e-3 next to one of 1e4 is kept (a cut-off
        relative to the largest eigenvalue would flatten it, and a Pontryagin difference
        by the flattened set would be too large). A scalar is accepted for ``n == 1``.

    Notes
    -----
    :attr:`sqrt_shape` is the symmetric PSD square root :math:`Q^{1/2} = U \Sigma U^T`
    (not the elementwise square root), from the SVD of the equilibrated factor
    :math:`S = D V_+ \Lambda_+^{1/2}` (:math:`S S^T = Q`); support values, membership and
    the volume use :math:`S` directly.

    Examples
    --------
    >>> E = Ellipsoid([1.0, 1.0], np.diag([11.0, 15.0]))
    >>> E.support([[1.0, 0.0]])
    array([4.31662479])
    """

    __array_ufunc__ = None  # so that ``M @ E`` and ``v + E`` defer to Ellipsoid

    def __init__(self, center, shape):
        c = as_vector(center, "center")
        n = c.shape[0]
        if n == 0:
            raise ValueError("center: expected a non-empty vector (an ellipsoid in R^n, n >= 1)")
        Q = as_matrix(shape, "shape", shape=(n, n))
        Q, S, _ = psd_factor(Q, "shape")
        self._setup(c, Q, S)

    @classmethod
    def from_factor(cls, center, factor) -> "Ellipsoid":
        r""":math:`\mathcal{E}(c, L L^T)` from a factor L (n × k): PSD by construction, so the
        round-off of :math:`L L^T` is never mistaken for an indefinite shape (the images of
        :meth:`affine_map` are built this way)."""
        c = as_vector(center, "center")
        n = c.shape[0]
        if n == 0:
            raise ValueError("center: expected a non-empty vector (an ellipsoid in R^n, n >= 1)")
        L = as_matrix(factor, "factor", shape=(n, None))
        Q, S, _ = psd_factor(L, "factor", factor=True)
        E = cls.__new__(cls)
        E._setup(c, Q, S)
        return E

    def _setup(self, c, Q, S) -> None:
        """The derived data of E(c, Q) from its factor S (S Sᵀ = Q)."""
        n = c.shape[0]
        # S = D Vt Λ^(1/2) with orthonormal columns Vt on the non-deterministic coordinates
        sd = row_norms(S)
        live = sd > 0
        St = S[live] / sd[live, None]
        lam = np.sum(St * St, axis=0)  # eigenvalues of the correlation matrix (kept ones)
        Vt = St / np.sqrt(lam)[None, :] if lam.size else St
        U, sig, _ = np.linalg.svd(S, full_matrices=True)
        w = np.zeros(n)
        w[: sig.size] = sig * sig
        order = np.argsort(w, kind="stable")
        w, V = w[order], U[:, order]
        r = S.shape[1]
        sqrtQ = (U[:, :r] * sig[:r]) @ U[:, :r].T
        sqrtQ = 0.5 * (sqrtQ + sqrtQ.T)
        for arr in (c, Q, S, sqrtQ, w, V, sd, Vt, lam):
            arr.setflags(write=False)
        self._c = c
        self._Q = Q
        self._S = S
        self._sqrt = sqrtQ
        self._eig = (w, V)
        self._equil = (sd, live, Vt, lam)
        self._dim = n

    # ----------------------------------------------------------------------------------------
    @property
    def dim(self) -> int:
        """Ambient dimension ``n``."""
        return self._dim

    @property
    def center(self) -> np.ndarray:
        """Centre ``c``, shape ``(n,)`` (read-only)."""
        return self._c

    @property
    def shape(self) -> np.ndarray:
        """Shape matrix ``Q``, shape ``(n, n)`` (read-only, symmetrised)."""
        return self._Q

    @property
    def sqrt_shape(self) -> np.ndarray:
        r"""Symmetric PSD square root :math:`Q^{1/2}` (eigendecomposition)."""
        return self._sqrt

    @property
    def eigenvalues(self) -> np.ndarray:
        """Eigenvalues of ``Q`` in increasing order (the flat directions of the rank rule
        in the class docstring are 0)."""
        return self._eig[0]

    @property
    def rank(self) -> int:
        """Number of non-flat directions (columns of the equilibrated factor)."""
        return int(self._S.shape[1])

    def is_degenerate(self) -> bool:
        """Whether ``Q`` is singular (a flat direction, see the class docstring)."""
        return self.rank < self._dim

    # ----------------------------------------------------------------------------------------
    @classmethod
    def ball(cls, center, radius: float) -> "Ellipsoid":
        r"""Euclidean ball :math:`\{x : \|x - c\| \le r\}` (shape :math:`r^2 I`)."""
        c = as_vector(center, "center")
        r = float(radius)
        if not np.isfinite(r) or r < 0:
            raise ValueError(f"radius: expected a finite number >= 0, got {radius!r}")
        return cls(c, r * r * np.eye(c.shape[0]))

    @classmethod
    def from_chi2(cls, mean, cov, probability: float) -> "Ellipsoid":
        r"""Smallest Gaussian confidence ellipsoid of mass ``probability``.

        For :math:`X \sim \mathcal{N}(\mu, \Sigma)`, :math:`(X - \mu)^T \Sigma^{-1} (X - \mu)
        \sim \chi^2_n`, so :math:`\mathcal{E}(\mu, F^{-1}_{\chi^2_n}(p)\, \Sigma)` has
        probability ``p``.
        """
        from scipy.stats import chi2

        mu = as_vector(mean, "mean")
        S = as_matrix(cov, "cov", shape=(mu.shape[0], mu.shape[0]))
        p = check_probability(probability, "probability")
        return cls(mu, chi2.ppf(p, mu.shape[0]) * S)

    # ----------------------------------------------------------------------------------------
    def support(self, directions):
        r"""Support function :math:`h(\ell) = \ell^T c + \|Q^{1/2} \ell\|_2`, batched.

        Parameters
        ----------
        directions : array_like, shape (n,) or (k, n)

        Returns
        -------
        float or ndarray, shape (k,)
        """
        L, single = as_points(directions, "directions", self._dim)
        vals = L @ self._c + row_norms(L @ self._S)
        return float(vals[0]) if single else vals

    def support_points(self, directions):
        r"""Support values and maximisers :math:`c + Q \ell / \|Q^{1/2} \ell\|` (``c`` when
        :math:`Q^{1/2}\ell = 0`)."""
        L, single = as_points(directions, "directions", self._dim)
        S = L @ self._S
        nrm = row_norms(S)
        vals = L @ self._c + nrm
        safe = np.where(nrm > 0, nrm, 1.0)
        pts = self._c + np.where(nrm[:, None] > 0, (S / safe[:, None]) @ self._S.T, 0.0)
        return (float(vals[0]), pts[0]) if single else (vals, pts)

    def contains(self, x, tol: float = 1e-9):
        r"""Membership, batched.

        A point is inside when :math:`(x - c)^T Q^{+} (x - c) \le 1 + \mathrm{tol}` and it
        lies on the flat directions of a singular Q: with :math:`y = D^{-1}(x - c)` (the
        coordinates scaled by their own :math:`\sqrt{Q_{ii}}`), the part of :math:`y` outside
        the range of the correlation matrix has norm :math:`\le \mathrm{tol} \cdot
        \max(1, \|y\|)`, and deterministic coordinates (:math:`Q_{ii} = 0`) have
        :math:`|x_i - c_i| \le \mathrm{tol} \cdot \max(1, \|x - c\|)`.

        Parameters
        ----------
        x : array_like, shape (n,) or (k, n)
        tol : float

        Returns
        -------
        bool or ndarray of bool, shape (k,)
        """
        X, single = as_points(x, "x", self._dim)
        D = X - self._c
        sd, live, Vt, lam = self._equil
        Y = D[:, live] / sd[live]
        C = Y @ Vt  # coordinates on the correlation eigenvectors
        q = np.sum(C * C / lam, axis=1)
        off = row_norms(Y - C @ Vt.T) if Y.shape[1] else np.zeros(X.shape[0])
        out = (q <= 1.0 + tol) & (off <= tol * np.maximum(1.0, row_norms(Y) if Y.shape[1] else 0.0))
        if not np.all(live):
            scale = np.maximum(1.0, row_norms(D))
            out &= np.all(np.abs(D[:, ~live]) <= tol * scale[:, None], axis=1)
        return bool(out[0]) if single else out

    def __contains__(self, x) -> bool:
        X, single = as_points(x, "x", self._dim)
        if not single:
            raise ValueError("x: `in` expects a single point of shape (n,); use contains()")
        return bool(self.contains(X[0]))

    # ----------------------------------------------------------------------------------------
    def affine_map(self, M, c=None) -> "Ellipsoid":
        r"""Image :math:`M \mathcal{E} + c = \mathcal{E}(M c_0 + c,\ M Q M^T)` (exact, any shape)."""
        M = as_matrix(M, "M", shape=(None, self._dim))
        p = M.shape[0]
        c = np.zeros(p) if c is None else as_vector(c, "c", dim=p)
        return Ellipsoid.from_factor(M @ self._c + c, M @ self._S)  # M Q Mᵀ = (M S)(M S)ᵀ

    def translate(self, v) -> "Ellipsoid":
        r""":math:`\mathcal{E} + v = \mathcal{E}(c + v, Q)`."""
        v = as_vector(v, "v", dim=self._dim)
        return Ellipsoid(self._c + v, self._Q)

    def scale(self, s) -> "Ellipsoid":
        r"""Scaling about the origin :math:`s\mathcal{E} = \mathcal{E}(s c, s^2 Q)`; a vector
        ``s`` scales per coordinate (:math:`\mathrm{diag}(s)\mathcal{E}`)."""
        arr = np.asarray(s, dtype=float)
        if arr.ndim == 0:
            val = float(arr)
            if not np.isfinite(val):
                raise ValueError(f"s: expected a finite scale factor, got {s!r}")
            return Ellipsoid(val * self._c, val * val * self._Q)
        return self.affine_map(np.diag(as_vector(arr, "s", dim=self._dim)))

    def outer_polytope(self, directions):
        r"""Circumscribing polytope :math:`\{x : \ell_i^T x \le h(\ell_i)\}` (tight in each
        direction; bounded iff the directions positively span :math:`\mathbb{R}^n`)."""
        from .polytope import Polytope

        L = as_matrix(directions, "directions", shape=(None, self._dim))
        if L.shape[0] == 0:
            raise ValueError("directions: expected at least one direction")
        return Polytope(L, self.support(L), dim=self._dim)

    to_polytope = outer_polytope

    def minkowski_sum(self, other, directions=None):
        r"""Outer polytope of :math:`\mathcal{E} \oplus P` for a Polytope ``P``:
        :math:`\{x : a_i^T x \le h_P(a_i) + h_{\mathcal{E}}(a_i)\}` over the facet normals of P
        (plus ``directions``); tight in every such direction.

        With another Ellipsoid the sum is not an ellipsoid; ``directions`` is then required
        and the outer polytope :math:`\{x : \ell_i^T x \le h_1(\ell_i) + h_2(\ell_i)\}`
        is returned.
        """
        from .polytope import Polytope

        if isinstance(other, Polytope):
            return other.minkowski_sum(self, directions=directions)
        if isinstance(other, Ellipsoid):
            if directions is None:
                raise ValueError(
                    "directions: the sum of two ellipsoids is not an ellipsoid; pass the "
                    "directions of an outer polytope"
                )
            if other.dim != self._dim:
                raise ValueError(f"other: expected dimension {self._dim}, got {other.dim}")
            L = as_matrix(directions, "directions", shape=(None, self._dim))
            return Polytope(L, self.support(L) + other.support(L), dim=self._dim)
        raise TypeError(f"other: expected a Polytope or an Ellipsoid, got {type(other).__name__}")

    def volume(self) -> float:
        r"""Volume :math:`\frac{\pi^{n/2}}{\Gamma(n/2 + 1)} \sqrt{\det Q}` (0 when singular)."""
        from scipy.special import gammaln

        n = self._dim
        if self.is_degenerate():
            return 0.0
        sd, _, _, lam = self._equil
        log_sqrt_det = float(np.sum(np.log(sd)) + 0.5 * np.sum(np.log(lam)))  # det Q = det(D)^2 det R
        return float(np.exp(0.5 * n * np.log(np.pi) - gammaln(0.5 * n + 1) + log_sqrt_det))

    def bounding_box(self):
        r"""``(lower, upper)`` with :math:`c_i \mp \sqrt{Q_{ii}}`."""
        r = np.sqrt(np.clip(np.diag(self._Q), 0.0, None))
        return self._c - r, self._c + r

    def sample_uniform(self, n_samples: int, rng=None) -> np.ndarray:
        """Uniform samples ``c + Q^{1/2} u`` with ``u`` uniform in the unit ball, ``(n_samples, n)``."""
        from .validation import as_generator, check_positive_int

        n_samples = check_positive_int(n_samples, "n_samples", minimum=0)
        rng = as_generator(rng)
        n = self._dim
        G = rng.standard_normal((n_samples, n))
        G /= np.maximum(np.linalg.norm(G, axis=1, keepdims=True), 1e-300)
        U = G * rng.uniform(size=(n_samples, 1)) ** (1.0 / n)
        return self._c + U @ self._sqrt

    def plot(self, ax=None, dims=(0, 1), n_points: int = 200, **kwargs):
        """Draw the 2-D projection onto ``dims`` as a polygon patch; returns the artist."""
        from .polytope import draw_polygon

        d = [int(i) for i in dims]
        if len(d) != 2 or not all(0 <= i < self._dim for i in d) or d[0] == d[1]:
            raise ValueError(f"dims: expected two distinct indices in [0, {self._dim}), got {dims!r}")
        proj = self.affine_map(np.eye(self._dim)[d])
        t = np.linspace(0, 2 * np.pi, n_points, endpoint=False)
        P = proj.center + np.column_stack([np.cos(t), np.sin(t)]) @ proj.sqrt_shape
        return draw_polygon(ax, P, **kwargs)

    # ----------------------------------------------------------------------------------------
    def __add__(self, other):
        from .polytope import Polytope

        if isinstance(other, Polytope):
            return other.minkowski_sum(self)
        if isinstance(other, Ellipsoid) or hasattr(other, "support"):
            return NotImplemented
        try:
            v = np.asarray(other, dtype=float)
        except (TypeError, ValueError):
            return NotImplemented
        if v.ndim == 0:
            v = np.full(self._dim, float(v))
        return self.translate(v)

    __radd__ = __add__

    def __sub__(self, other):
        try:
            v = np.asarray(other, dtype=float)
        except (TypeError, ValueError):
            return NotImplemented
        if v.dtype == object:
            return NotImplemented
        if v.ndim == 0:
            v = np.full(self._dim, float(v))
        return self.translate(-v)

    def __rmatmul__(self, M):
        return self.affine_map(M)

    def __mul__(self, s):
        if np.ndim(s) == 0:
            return self.scale(s)
        return NotImplemented

    __rmul__ = __mul__

    def __repr__(self) -> str:
        return f"Ellipsoid(dim={self._dim}, center={np.array2string(self._c, precision=4)})"
