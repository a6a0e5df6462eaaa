r"""Random vectors: Gaussian and non-Gaussian disturbances and their exact algebra.

This module is the Python counterpart of the SReachTools class ``RandomVector``. Every
distribution here knows its exact first two moments, draws vectorised samples from a
``numpy.random.Generator`` and evaluates its characteristic function in closed form

.. math::

    \varphi_x(t) = \mathbb{E}\left[e^{\, j\, t^\top x}\right], \qquad t \in \mathbb{R}^{d},

which is what the Fourier-based forward reachability of the dissertation (§3.4.2, Prop. 8)
needs for non-Gaussian disturbances.

Classes
-------
RandomVector
    Abstract base class (the interface every other module relies on).
Gaussian
    :math:`\mathcal{N}(\mu, \Sigma)` with possibly singular :math:`\Sigma`; closed under affine
    maps, independent concatenation and independent sums.
Exponential, Uniform, Laplace
    Vectors of independent one-dimensional components (all log-concave).
StudentT
    Independent Student-t coordinates (heavy tails; symmetric unimodal, not log-concave).
AffineRandomVector
    The exact law of :math:`F y + c` for any random vector :math:`y`.
IndependentConcatenation
    The exact law of :math:`(y_1, \dots, y_m)` for independent blocks :math:`y_i`.
IndependentSum
    The exact law of :math:`y_1 + \dots + y_m` for independent :math:`y_i` of one dimension.

Operators
---------
``F @ x`` and ``x.affine(F, c)`` give the law of :math:`F x + c`; ``x + v`` / ``v + x`` with a
numeric vector (or a scalar, broadcast) shift; ``a * x`` with a scalar scales; ``-x`` negates.
``x + y`` with two random vectors is the law of the sum of **independent** copies, even when
``x`` and ``y`` are the same Python object: ``g + g`` has covariance :math:`2\Sigma`, not
:math:`4\Sigma` (use ``2 * g`` for the latter). ``x.iid(N)`` and ``concatenate([...])`` stack
independent vectors.

Improvements over SReachTools
-----------------------------
* ``Uniform`` is a product of independent uniforms on :math:`[l_i, u_i]`. SReachTools'
  ``RandomVector.uniform(lb, ub)`` draws ``ub * rand(1, N) + lb``, one scalar shared by every
  dimension and scaled by ``ub`` instead of ``ub - lb`` (reference §4 bug 3).
* Non-Gaussian moments are exact (SReachTools estimates them from :math:`10^6` samples).
* Affine images, concatenations and sums of non-Gaussian vectors keep exact moments and an
  exact characteristic function instead of becoming opaque sample generators.
* Singular Gaussian covariances are factored by an eigen-decomposition (never by an
  element-wise square root, reference §4 bug 2), so sampling stays in the range of
  :math:`\Sigma`. The decomposition is of the correlation matrix (the covariance
  equilibrated by its diagonal, :func:`~sreach_gym.models.validation.psd_factor`), so a
  coordinate whose variance is tiny next to another's keeps it: ``diag(1e8, 1e-5)`` is
  factored exactly, where a cut-off relative to the largest eigenvalue would make the second
  coordinate deterministic and certify constraints on it that do not hold.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Iterable
from typing import List, Optional, Sequence, Tuple

import numpy as np

from .validation import (
    EIGENVALUE_TOL,
    SYMMETRY_TOL,
    as_generator,
    as_matrix,
    as_points,
    as_real_array,
    as_vector,
    check_allocation,
    check_finite,
    check_positive_int,
    psd_factor,
)

__all__ = [
    "RandomVector",
    "Gaussian",
    "Exponential",
    "Uniform",
    "Laplace",
    "StudentT",
    "moment_matched",
    "AffineRandomVector",
    "IndependentConcatenation",
    "IndependentSum",
    "concatenate",
    "SYMMETRY_TOL",
    "EIGENVALUE_TOL",
]

_LOG_2PI = math.log(2.0 * math.pi)


# --------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------
def _readonly(arr: np.ndarray) -> np.ndarray:
    arr = np.array(arr, dtype=float)  # own copy
    arr.setflags(write=False)
    return arr


def _fmt(arr: np.ndarray, limit: int = 6) -> str:
    """Short printable form of a vector for ``__repr__``."""
    arr = np.asarray(arr, dtype=float).reshape(-1)
    body = ", ".join(f"{v:.4g}" for v in arr[:limit])
    if arr.size > limit:
        body += f", ... ({arr.size} entries)"
    return f"[{body}]"


def _block_diag(blocks: Sequence[np.ndarray]) -> np.ndarray:
    rows = sum(b.shape[0] for b in blocks)
    cols = sum(b.shape[1] for b in blocks)
    out = np.zeros((rows, cols))
    r = c = 0
    for b in blocks:
        out[r : r + b.shape[0], c : c + b.shape[1]] = b
        r += b.shape[0]
        c += b.shape[1]
    return out


def _compress_factor(L: np.ndarray, name: str = "cov") -> Tuple[np.ndarray, bool]:
    r"""Return a full-column-rank factor ``C`` with ``C C^T = L L^T`` (negligible directions
    dropped, relative to each coordinate's own variance: :func:`psd_factor` with
    ``factor=True``). The second output tells whether a non-zero direction was dropped (then
    the covariance should be rebuilt from ``C``)."""
    d = L.shape[0]
    if L.shape[1] == 0 or d == 0:
        return np.zeros((d, 0)), False
    _, C, dropped = psd_factor(L, name, factor=True)
    return C, dropped


def _selection(indices, dim: int) -> np.ndarray:
    """Validate marginal ``indices`` and return them as an int array."""
    try:
        idx = np.asarray(indices)
    except Exception as exc:  # pragma: no cover - asarray rarely fails
        raise TypeError(f"indices: expected a sequence of integers, got {indices!r}") from exc
    if idx.ndim == 0:
        idx = idx.reshape(1)
    if idx.ndim != 1 or idx.size == 0:
        raise ValueError(f"indices: expected a non-empty 1-D sequence of integers, got shape {idx.shape}")
    if idx.dtype == bool:
        raise TypeError("indices: expected integers, got booleans (use np.flatnonzero(mask))")
    if not np.issubdtype(idx.dtype, np.integer):
        if np.issubdtype(idx.dtype, np.floating) and np.all(np.mod(idx, 1) == 0):
            idx = idx.astype(int)
        else:
            raise TypeError(f"indices: expected integers, got {idx.dtype}")
    if np.any(idx < -dim) or np.any(idx >= dim):
        raise ValueError(f"indices: expected integers in [-{dim}, {dim - 1}], got {idx.tolist()}")
    return np.mod(idx, dim).astype(int)


def _vector(x, name: str, dim: Optional[int] = None) -> np.ndarray:
    """``as_vector`` that rejects empty vectors and broadcasts a scalar to ``dim`` when given."""
    if dim is not None and np.ndim(x) == 0:
        x = np.full(dim, as_vector(x, name)[0])
    vec = as_vector(x, name, dim=dim)
    if vec.shape[0] == 0:
        raise ValueError(f"{name}: expected a non-empty vector, got length 0")
    return vec


def _pair(x, y, xname: str, yname: str) -> Tuple[np.ndarray, np.ndarray]:
    """Two parameter vectors of one length (a scalar is broadcast to the other's length)."""
    if np.ndim(x) == 0 and np.ndim(y) != 0:
        y = _vector(y, yname)
        return _vector(x, xname, dim=y.shape[0]), y
    x = _vector(x, xname)
    return x, _vector(y, yname, dim=x.shape[0])


def _positive(vec: np.ndarray, name: str) -> np.ndarray:
    bad = np.flatnonzero(~(vec > 0))
    if bad.size:
        i = int(bad[0])
        raise ValueError(f"{name}: expected positive entries, got {vec[i]!r} at index {i}")
    return vec


# --------------------------------------------------------------------------------------------
# abstract base
# --------------------------------------------------------------------------------------------
class RandomVector(ABC):
    r"""Abstract random vector :math:`x \in \mathbb{R}^d`.

    Subclasses implement :attr:`dim`, :attr:`mean`, :attr:`cov`, ``_sample(n, gen)`` and
    ``_cf(t)``; everything else (validation, operators, affine maps, concatenation) is shared.

    Attributes
    ----------
    is_log_concave : bool
        Whether the law is log-concave (densities of the form :math:`e^{-V}` with convex
        :math:`V`, or limits such as degenerate Gaussians). Log-concavity is preserved by affine
        maps, products (concatenation) and convolutions (sums) — Prékopa's theorem.
    is_gaussian : bool
        Whether the law is Gaussian (then the object is a :class:`Gaussian`).
    unimodal_functionals : bool
        Whether every linear functional gᵀx is unimodal, by construction: the law is built by
        affine maps, independent concatenations and independent sums from log-concave laws
        (their linear functionals are log-concave, hence unimodal — Prékopa) and vectors of
        independent symmetric unimodal coordinates (their sums stay symmetric unimodal —
        Wintner; a log-concave law convolved with a unimodal one stays unimodal — Ibragimov).
        What the ``"unimodal"`` risk model (one-sided Vysochanskij–Petunin) relies on.
    """

    is_log_concave: bool = False
    is_gaussian: bool = False
    unimodal_functionals: bool = False

    # numpy must leave ``ndarray @ rv``, ``ndarray + rv``, ``ndarray * rv`` to our reflected
    # operators instead of broadcasting element-wise over an object array.
    __array_ufunc__ = None

    # ---- abstract interface ------------------------------------------------------------
    @property
    @abstractmethod
    def dim(self) -> int:
        """Dimension :math:`d` of the vector."""

    @property
    @abstractmethod
    def mean(self) -> np.ndarray:
        r"""Exact mean :math:`\mathbb{E}[x]`, shape ``(dim,)`` (read-only)."""

    @property
    @abstractmethod
    def cov(self) -> np.ndarray:
        r"""Exact covariance :math:`\mathbb{E}[(x-\mu)(x-\mu)^\top]`, shape ``(dim, dim)``."""

    @abstractmethod
    def _sample(self, n: int, gen: np.random.Generator) -> np.ndarray:
        """Draw ``n`` samples as an ``(n, dim)`` array (arguments already validated)."""

    @abstractmethod
    def _cf(self, t: np.ndarray) -> np.ndarray:
        """Characteristic function at the rows of ``t`` (``(k, dim)``) → complex ``(k,)``."""

    # ---- public API ---------------------------------------------------------------------
    def sample(self, n, rng=None) -> np.ndarray:
        """Draw independent samples.

        Parameters
        ----------
        n : int
            Number of samples (``0`` gives an empty ``(0, dim)`` array).
        rng : numpy.random.Generator, int or None
            Source of randomness; an int is a seed (the same seed gives the same draws),
            ``None`` uses fresh OS entropy.

        Returns
        -------
        numpy.ndarray
            Float array of shape ``(n, dim)``, one sample per row.
        """
        n = check_positive_int(n, "n", minimum=0)
        gen = as_generator(rng)
        out = np.asarray(self._sample(n, gen), dtype=float)
        return out.reshape(n, self.dim)

    def characteristic_function(self, t):
        r"""Characteristic function :math:`\varphi(t) = \mathbb{E}[\exp(j\, t^\top x)]`.

        Parameters
        ----------
        t : array_like
            One frequency ``(dim,)`` or a batch ``(k, dim)`` (for ``dim == 1`` pass a batch
            as ``(k, 1)``).

        Returns
        -------
        complex or numpy.ndarray
            A complex scalar for a single ``t``, else a complex array of shape ``(k,)``.
        """
        pts, single = as_points(t, "t", self.dim)
        val = np.asarray(self._cf(pts), dtype=complex).reshape(-1)
        return complex(val[0]) if single else val

    def logpdf(self, x):
        """Log density at ``x`` (``(dim,)`` or ``(k, dim)``), where the class provides one.

        Raises
        ------
        NotImplementedError
            When the law has no closed-form density (e.g. sums of non-Gaussian vectors).
        """
        raise NotImplementedError(
            f"{type(self).__name__} has no closed-form density; use sample() or "
            "characteristic_function()"
        )

    def pdf(self, x):
        """Density at ``x`` (``(dim,)`` or ``(k, dim)``): ``exp(logpdf(x))``."""
        val = self.logpdf(x)
        return np.exp(val) if isinstance(val, np.ndarray) else float(np.exp(val))

    @property
    def std(self) -> np.ndarray:
        """Per-coordinate standard deviation ``sqrt(diag(cov))``."""
        return np.sqrt(np.clip(np.diag(self.cov), 0.0, None))

    @property
    def support_bounds(self) -> Tuple[np.ndarray, np.ndarray]:
        """Componentwise bounds ``(lower, upper)`` of the support (``±inf`` when unbounded)."""
        return np.full(self.dim, -np.inf), np.full(self.dim, np.inf)

    def support_set(self):
        """The bounding box of the support as a ``Polytope`` (``Polytope.box(lower, upper)``).

        Raises
        ------
        ValueError
            If some coordinate is unbounded.
        """
        lower, upper = self.support_bounds
        if not (np.all(np.isfinite(lower)) and np.all(np.isfinite(upper))):
            raise ValueError(
                f"support_set: the support of {type(self).__name__} is unbounded "
                f"(bounds {_fmt(lower)} .. {_fmt(upper)}); use support_bounds"
            )
        from sreach_gym.models import Polytope  # lazy: avoids an import cycle

        return Polytope.box(lower, upper)

    def affine(self, F, c=None) -> "RandomVector":
        r"""The law of :math:`F x + c`.

        Parameters
        ----------
        F : array_like, shape ``(q, dim)``
            Linear map (a scalar is read as a ``1 x 1`` matrix and needs ``dim == 1``).
        c : array_like, shape ``(q,)``, optional
            Offset (default zero).

        Returns
        -------
        RandomVector
            Exact: a :class:`Gaussian` for a Gaussian ``x``; the same family when the family is
            closed under the map (e.g. positive diagonal scaling of an :class:`Exponential`);
            otherwise an :class:`AffineRandomVector`, with mean :math:`F\mu + c`, covariance
            :math:`F \Sigma F^\top` and :math:`\varphi(t) = e^{j t^\top c}\varphi_x(F^\top t)`.
        """
        F = as_matrix(F, "F", shape=(None, self.dim))
        c = np.zeros(F.shape[0]) if c is None else as_vector(c, "c", dim=F.shape[0])
        return self._affine(F, c)

    def _affine(self, F: np.ndarray, c: np.ndarray) -> "RandomVector":
        return AffineRandomVector(self, F, c)

    def _shift(self, c: np.ndarray) -> "RandomVector":
        return self._affine(np.eye(self.dim), c)

    def marginal(self, indices) -> "RandomVector":
        """The joint law of the coordinates ``indices`` (in that order)."""
        idx = _selection(indices, self.dim)
        return self._marginal(idx)

    def _marginal(self, idx: np.ndarray) -> "RandomVector":
        return self._affine(np.eye(self.dim)[idx], np.zeros(idx.size))

    def iid(self, N) -> "RandomVector":
        r"""The concatenation :math:`(x_1, \dots, x_N)` of ``N`` independent copies.

        Returns a vector of dimension ``N * dim`` with mean ``tile(mean, N)`` and covariance
        :math:`I_N \otimes \Sigma`.
        """
        N = check_positive_int(N, "N")
        if N == 1:
            return self
        return self._iid(N)

    def _iid(self, N: int) -> "RandomVector":
        return IndependentConcatenation([self] * N)

    @staticmethod
    def concatenate(rvs) -> "RandomVector":
        """Concatenation of independent random vectors; see :func:`concatenate`."""
        return concatenate(rvs)

    def gaussian_approximation(self) -> "Gaussian":
        r"""The moment-matched Gaussian :math:`\mathcal{N}(\mathbb{E}[x], \operatorname{cov}(x))`."""
        return Gaussian._from_moments(self.mean, self.cov)

    # ---- operators ----------------------------------------------------------------------
    def _as_shift(self, other) -> Optional[np.ndarray]:
        try:
            arr = np.asarray(other, dtype=float)
        except (TypeError, ValueError):
            return None
        if arr.ndim == 0:
            if not np.isfinite(arr):
                raise ValueError("shift: expected finite numbers, got NaN or inf")
            return np.full(self.dim, float(arr))
        return as_vector(arr, "shift", dim=self.dim)

    def __add__(self, other):
        if isinstance(other, RandomVector):
            if other.dim != self.dim:
                raise ValueError(
                    f"other: expected a random vector of dimension {self.dim}, got {other.dim}"
                )
            return self._add_independent(other)
        c = self._as_shift(other)
        if c is None:
            return NotImplemented
        return self._shift(c)

    def __radd__(self, other):
        if isinstance(other, RandomVector):  # pragma: no cover - __add__ handles it
            return other.__add__(self)
        c = self._as_shift(other)
        if c is None:
            return NotImplemented
        return self._shift(c)

    def __sub__(self, other):
        if isinstance(other, RandomVector):
            return self + (-other)
        c = self._as_shift(other)
        if c is None:
            return NotImplemented
        return self._shift(-c)

    def __rsub__(self, other):
        c = self._as_shift(other)
        if c is None:
            return NotImplemented
        return (-self)._shift(c)

    def __neg__(self):
        return self._affine(-np.eye(self.dim), np.zeros(self.dim))

    def __pos__(self):
        return self

    def __mul__(self, other):
        arr = np.asarray(other) if isinstance(other, (int, float, np.number, np.ndarray)) else None
        if arr is None or arr.ndim != 0:
            if arr is not None:
                raise TypeError(
                    "only a scalar may multiply a random vector with '*'; use F @ x (or "
                    "x.affine(F)) for a matrix"
                )
            return NotImplemented
        a = float(arr)
        if not np.isfinite(a):
            raise ValueError("scalar: expected a finite number")
        return self._affine(a * np.eye(self.dim), np.zeros(self.dim))

    __rmul__ = __mul__

    def __rmatmul__(self, F):
        return self.affine(F)

    def _add_independent(self, other: "RandomVector") -> "RandomVector":
        return IndependentSum([self, other])

    # ---- pickling -----------------------------------------------------------------------
    def __setstate__(self, state):
        self.__dict__.update(state)
        for value in self.__dict__.values():
            if isinstance(value, np.ndarray):
                value.setflags(write=False)


# --------------------------------------------------------------------------------------------
# Gaussian
# --------------------------------------------------------------------------------------------
class Gaussian(RandomVector):
    r"""Multivariate normal :math:`\mathcal{N}(\mu, \Sigma)`, possibly degenerate.

    .. math::

        p(x) = (2\pi)^{-d/2} \det(\Sigma)^{-1/2}
               \exp\!\left(-\tfrac12 (x-\mu)^\top \Sigma^{-1} (x-\mu)\right), \qquad
        \varphi(t) = \exp\!\left(j\, t^\top \mu - \tfrac12 t^\top \Sigma t\right).

    Parameters
    ----------
    mean : array_like, shape ``(d,)``
        Mean :math:`\mu` (a scalar gives ``d = 1``; a column ``(d, 1)`` is accepted).
    cov : array_like, shape ``(d, d)``
        Covariance :math:`\Sigma` (a scalar for ``d = 1``). It is validated as follows:

        * it must be square, finite and match ``mean``;
        * it is equilibrated by its diagonal, :math:`\Sigma = D R D` with
          :math:`D = \operatorname{diag}(\Sigma)^{1/2}` and :math:`R` the correlation matrix,
          and every test is made at each coordinate's own scale
          (:func:`~sreach_gym.models.validation.psd_factor`):
          ``|cov_ij - cov_ji| <= SYMMETRY_TOL * sqrt(cov_ii cov_jj)`` (``1e-10``; the matrix
          is then symmetrised), the smallest eigenvalue of :math:`R` must be at least
          ``-EIGENVALUE_TOL`` (``-1e-12``) times ``max(1, λ_max(R))``, else ``ValueError``;
        * eigenvalues of :math:`R` at most ``1e-12`` are set to zero (and the covariance is
          rebuilt). A coordinate with a positive variance is therefore never made
          deterministic, however small its variance next to the others' (``diag(1e8, 1e-5)``
          keeps both); only directions whose variance is below ``1e-12`` times the variances
          of the coordinates they combine are dropped;
        * a covariance (or a result of the algebra below) that overflows float64 raises
          ``ValueError``.

    Attributes
    ----------
    sqrt_cov : numpy.ndarray, shape ``(d, r)``
        Factor :math:`S` with :math:`S S^\top = \Sigma` and full column rank
        ``r = rank``: :math:`S = D V_+ \Lambda_+^{1/2}` from the eigen-decomposition
        :math:`R = V \Lambda V^\top` of the correlation matrix. Its columns are orthogonal
        for the weight :math:`D^{-2}` (:math:`S^\top D^{-2} S` is diagonal), so they are
        orthogonal when all coordinates have the same variance. Samples are
        :math:`\mu + S z`, :math:`z \sim \mathcal{N}(0, I_r)`, so they stay in
        :math:`\mu + \operatorname{range}\Sigma`.
    rank : int
        Numerical rank :math:`r` of :math:`\Sigma` (after zeroing negligible eigenvalues).
    is_degenerate : bool
        ``rank < dim``: no density on :math:`\mathbb{R}^d` (``pdf`` then raises).

    Notes
    -----
    Gaussians are closed under :meth:`affine` maps (:math:`F\mu + c`, :math:`F\Sigma F^\top`),
    under :func:`concatenate` with Gaussians (block-diagonal covariance), :meth:`iid` and the sum
    of independent Gaussians ``g1 + g2`` (:math:`\mu_1+\mu_2`, :math:`\Sigma_1+\Sigma_2`). These
    operations propagate the factor exactly (``F C``, ``blkdiag(C_i)``, ``[C_1, C_2]``) instead
    of re-checking a numerically computed covariance, so round-off asymmetry never raises.

    Examples
    --------
    >>> g = Gaussian([0.0, 1.0], [[1.0, 0.5], [0.5, 2.0]])
    >>> (2 * g + 1.0).mean
    array([1., 3.])
    >>> g.sample(3, rng=0).shape
    (3, 2)
    """

    is_log_concave = True
    is_gaussian = True
    unimodal_functionals = True

    def __init__(self, mean, cov):
        mean = _vector(mean, "mean")
        d = mean.shape[0]
        cov = as_real_array(cov, "cov", "matrix")
        if cov.ndim == 1 and cov.size == 1:
            cov = cov.reshape(1, 1)
        cov = as_matrix(cov, "cov")
        if cov.shape[0] != cov.shape[1]:
            raise ValueError(f"cov: expected a square matrix, got shape {cov.shape}")
        if cov.shape[0] != d:
            raise ValueError(
                f"cov: expected shape ({d}, {d}) to match mean of length {d}, got {cov.shape}"
            )
        cov, factor, _ = psd_factor(cov, "cov")
        self._set(mean, cov, factor)

    # ---- internal constructors ------------------------------------------------------------
    def _set(self, mean: np.ndarray, cov: np.ndarray, factor: np.ndarray) -> None:
        check_finite(mean, "mean", "the mean")
        self._mean = _readonly(mean)
        self._cov = _readonly(cov)
        self._sqrt_cov = _readonly(factor)

    @classmethod
    def _from_factor(cls, mean, factor, cov=None, compress=True, name="cov") -> "Gaussian":
        """Build from an exact factor ``L`` (``cov = L L^T``) without re-validating
        (``name``: the argument blamed when the result overflows float64)."""
        factor = np.asarray(factor, dtype=float)
        check_finite(factor, name, "the covariance")
        check_finite(np.asarray(mean, dtype=float), name, "the mean")
        if compress:
            factor, dropped = _compress_factor(factor, name)
            if dropped:
                cov = None
        if cov is None:
            with np.errstate(over="ignore"):
                cov = factor @ factor.T
        cov = 0.5 * cov + 0.5 * cov.T
        check_finite(cov, name, "the covariance")
        obj = cls.__new__(cls)
        obj._set(np.asarray(mean, dtype=float), cov, factor)
        return obj

    @classmethod
    def _from_moments(cls, mean, cov) -> "Gaussian":
        """Build from a covariance known to be PSD up to round-off (repaired, not checked)."""
        cov = np.asarray(cov, dtype=float)
        check_finite(cov, "cov", "the covariance")
        d = cov.shape[0]
        if d == 0:
            return cls._from_factor(mean, np.zeros((0, 0)), cov, compress=False)
        cov, factor, _ = psd_factor(cov, "cov", strict=False)
        return cls._from_factor(mean, factor, cov, compress=False)

    @classmethod
    def standard(cls, dim) -> "Gaussian":
        r"""Standard normal :math:`\mathcal{N}(0, I_d)` of dimension ``dim``."""
        dim = check_positive_int(dim, "dim")
        return cls._from_factor(np.zeros(dim), np.eye(dim), np.eye(dim), compress=False)

    @classmethod
    def diagonal(cls, mean, variances) -> "Gaussian":
        r"""Independent coordinates :math:`\mathcal{N}(\mu, \operatorname{diag}(\sigma^2))`.

        ``variances`` must be non-negative (zero gives a deterministic coordinate).
        """
        mean = as_vector(mean, "mean")
        var = as_vector(variances, "variances", dim=mean.shape[0])
        if np.any(var < 0):
            i = int(np.flatnonzero(var < 0)[0])
            raise ValueError(f"variances: expected non-negative entries, got {var[i]!r} at index {i}")
        return cls(mean, np.diag(var))

    # ---- properties ------------------------------------------------------------------------
    @property
    def dim(self) -> int:
        return int(self._mean.shape[0])

    @property
    def mean(self) -> np.ndarray:
        return self._mean

    @property
    def cov(self) -> np.ndarray:
        return self._cov

    @property
    def sqrt_cov(self) -> np.ndarray:
        return self._sqrt_cov

    @property
    def rank(self) -> int:
        return int(self._sqrt_cov.shape[1])

    @property
    def is_degenerate(self) -> bool:
        return self.rank < self.dim

    @property
    def support_bounds(self) -> Tuple[np.ndarray, np.ndarray]:
        deterministic = np.all(self._sqrt_cov == 0, axis=1)
        lower = np.where(deterministic, self._mean, -np.inf)
        upper = np.where(deterministic, self._mean, np.inf)
        return lower, upper

    # ---- distribution ---------------------------------------------------------------------
    def _sample(self, n, gen):
        z = gen.standard_normal((n, self.rank))
        return self._mean + z @ self._sqrt_cov.T

    def _cf(self, t):
        with np.errstate(over="ignore"):
            quad = np.sum((t @ self._sqrt_cov) ** 2, axis=1)
        return np.exp(1j * (t @ self._mean) - 0.5 * quad)

    def _whitening(self):
        """``(sd, U, s)`` with Σ = D U s² Uᵀ D, D = diag(sd): the SVD of the equilibrated
        factor D⁻¹ S (well conditioned whatever the coordinates' scales), cached."""
        cache = self.__dict__.get("_white")
        if cache is None:
            sd = np.sqrt(np.diag(self._cov))
            U, s, _ = np.linalg.svd(self._sqrt_cov / sd[:, None], full_matrices=False)
            cache = (sd, U, s)
            self.__dict__["_white"] = cache
        return cache

    def logpdf(self, x):
        r"""Log density :math:`-\tfrac12\big(d\log 2\pi + \log\det\Sigma + (x-\mu)^\top\Sigma^{-1}(x-\mu)\big)`.

        Evaluated on the equilibrated covariance (``Σ = D R D``), so that coordinates of very
        different scales keep their accuracy.

        Raises
        ------
        ValueError
            If the covariance is singular (``is_degenerate``): the law has no density.
        """
        if self.is_degenerate:
            raise ValueError(
                f"pdf/logpdf: the covariance is singular (rank {self.rank} < dim {self.dim}), "
                "so the Gaussian has no density on R^dim"
            )
        pts, single = as_points(x, "x", self.dim)
        sd, U, s = self._whitening()
        z = ((pts - self._mean) / sd) @ U / s  # s^-1 U^T D^-1 (x - mu)
        maha = np.sum(z * z, axis=1)
        logdet = 2.0 * float(np.sum(np.log(sd)) + np.sum(np.log(s)))
        val = -0.5 * (self.dim * _LOG_2PI + logdet + maha)
        return float(val[0]) if single else val

    # ---- algebra ---------------------------------------------------------------------------
    def _affine(self, F, c):
        with np.errstate(over="ignore", invalid="ignore"):
            mean = F @ self._mean + c
            factor = F @ self._sqrt_cov
            cov = F @ self._cov @ F.T
        return Gaussian._from_factor(mean, factor, cov, name="F")

    def _shift(self, c):
        with np.errstate(over="ignore"):
            mean = self._mean + c
        return Gaussian._from_factor(mean, self._sqrt_cov, self._cov, compress=False, name="shift")

    def _marginal(self, idx):
        return Gaussian._from_factor(
            self._mean[idx], self._sqrt_cov[idx], self._cov[np.ix_(idx, idx)]
        )

    def _iid(self, N):
        d, r = self._sqrt_cov.shape
        check_allocation(float(N * d) * N * (d + r), "N", f"the covariance of {N} i.i.d. copies (dense)")
        eye = np.eye(N)
        return Gaussian._from_factor(
            np.tile(self._mean, N), np.kron(eye, self._sqrt_cov), np.kron(eye, self._cov),
            compress=False,
        )

    def _add_independent(self, other):
        if isinstance(other, Gaussian):
            with np.errstate(over="ignore"):
                mean, cov = self._mean + other._mean, self._cov + other._cov
            return Gaussian._from_factor(
                mean, np.hstack([self._sqrt_cov, other._sqrt_cov]), cov, name="other"
            )
        return IndependentSum([self, other])

    def gaussian_approximation(self) -> "Gaussian":
        return self

    def __repr__(self):
        if self.dim <= 4:
            cov = np.array2string(self._cov, precision=4, separator=", ").replace("\n", "")
        else:
            cov = f"<{self.dim}x{self.dim}, diag={_fmt(np.diag(self._cov))}>"
        rank = f", rank={self.rank}" if self.is_degenerate else ""
        return f"Gaussian(mean={_fmt(self._mean)}, cov={cov}{rank})"


# --------------------------------------------------------------------------------------------
# independent one-dimensional components
# --------------------------------------------------------------------------------------------
class _IndependentComponents(RandomVector):
    """Base for vectors of independent 1-D components with per-coordinate parameters.

    Subclasses list their parameter attribute names in ``_params``; concatenation, ``iid``
    and marginals of such a vector stay in the same family (parameters are stacked/selected).
    """

    _params: Tuple[str, ...] = ()
    is_log_concave = True
    unimodal_functionals = True

    @classmethod
    def _from_params(cls, **params):
        obj = cls.__new__(cls)
        for name, value in params.items():
            setattr(obj, "_" + name, _readonly(value))
        return obj

    def _param_values(self):
        return {name: getattr(self, "_" + name) for name in self._params}

    def _check_moments(self) -> None:
        """Mean and variance must be finite float64 numbers (e.g. a rate of 1e-200 has a
        variance that overflows): ``ValueError`` naming the parameters."""
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            ok = np.all(np.isfinite(self.mean)) and np.all(np.isfinite(self._variance()))
        if not ok:
            names = " / ".join(self._params)
            raise ValueError(f"{names}: the mean or variance overflows float64; rescale the model")

    @property
    def dim(self) -> int:
        return int(getattr(self, "_" + self._params[0]).shape[0])

    @property
    def cov(self) -> np.ndarray:
        return np.diag(self._variance())

    @abstractmethod
    def _variance(self) -> np.ndarray:
        """Per-coordinate variances."""

    @abstractmethod
    def _cf_1d(self, t: np.ndarray) -> np.ndarray:
        """Per-coordinate characteristic functions at ``t`` (``(k, dim)``) → complex ``(k, dim)``."""

    def _cf(self, t):
        return np.prod(self._cf_1d(t), axis=1)

    def _scale_shift(self, a: np.ndarray, c: np.ndarray):
        """Law of ``a * x + c`` (``a`` per-coordinate, non-zero) in the same family, or None."""
        return None

    def _affine(self, F, c):
        d = self.dim
        if F.shape == (d, d) and not np.any(F - np.diag(np.diag(F))):
            a = np.diag(F).copy()
            if np.all(a != 0):
                with np.errstate(over="ignore", invalid="ignore"):
                    out = self._scale_shift(a, c)
                if out is not None:
                    try:
                        out._check_moments()
                    except ValueError:
                        raise ValueError("F: the law of F x + c overflows float64; rescale the model") from None
                    return out
        return AffineRandomVector(self, F, c)

    def _marginal(self, idx):
        if np.unique(idx).size != idx.size:  # repeated coordinates are not independent
            return super()._marginal(idx)
        return type(self)._from_params(**{k: v[idx] for k, v in self._param_values().items()})

    def _iid(self, N):
        return type(self)._from_params(**{k: np.tile(v, N) for k, v in self._param_values().items()})

    def __repr__(self):
        body = ", ".join(f"{k}={_fmt(v)}" for k, v in self._param_values().items())
        return f"{type(self).__name__}({body})"


class Exponential(_IndependentComponents):
    r"""Independent (shifted) exponential coordinates.

    Coordinate :math:`i` is :math:`x_i = \ell_i + E_i/\lambda_i` with :math:`E_i` standard
    exponential, so on its support :math:`[\ell_i, \infty)`

    .. math::

        p(x) = \prod_i \lambda_i e^{-\lambda_i (x_i - \ell_i)}, \quad
        \mathbb{E}[x_i] = \ell_i + \frac{1}{\lambda_i}, \quad
        \operatorname{Var}(x_i) = \frac{1}{\lambda_i^2}, \quad
        \varphi(t) = \prod_i \frac{\lambda_i\, e^{j t_i \ell_i}}{\lambda_i - j t_i}.

    The density is log-concave (its logarithm is linear on a convex support).

    Parameters
    ----------
    rate : array_like, shape ``(d,)``
        Rates :math:`\lambda_i > 0` (a scalar gives ``d = 1``, or is broadcast to the length
        of ``loc``).
    loc : array_like, shape ``(d,)``, optional
        Shifts :math:`\ell_i` (default 0; a scalar is broadcast).

    See Also
    --------
    Exponential.from_mean : SReachTools' parametrisation ``RandomVector.exponential(mu)``.
    """

    _params = ("rate", "loc")

    def __init__(self, rate, loc=None):
        if loc is None:
            rate = _vector(rate, "rate")
            loc = np.zeros_like(rate)
        else:
            rate, loc = _pair(rate, loc, "rate", "loc")
        rate = _positive(rate, "rate")
        self._rate = _readonly(rate)
        self._loc = _readonly(loc)
        self._check_moments()

    @classmethod
    def from_mean(cls, mean, loc=None) -> "Exponential":
        r"""Exponential with the given mean: :math:`\lambda_i = 1 / (\text{mean}_i - \ell_i)`.

        ``mean - loc`` must be positive.
        """
        if loc is None:
            mean = _vector(mean, "mean")
            loc_v = np.zeros_like(mean)
        else:
            mean, loc_v = _pair(mean, loc, "mean", "loc")
        gap = mean - loc_v
        bad = np.flatnonzero(~(gap > 0))
        if bad.size:
            i = int(bad[0])
            raise ValueError(
                f"mean: expected mean > loc in every coordinate (mean of an exponential), got "
                f"mean {mean[i]!r} with loc {loc_v[i]!r} at index {i}"
            )
        return cls(1.0 / gap, loc_v)

    @property
    def rate(self) -> np.ndarray:
        return self._rate

    @property
    def loc(self) -> np.ndarray:
        return self._loc

    @property
    def mean(self) -> np.ndarray:
        return self._loc + 1.0 / self._rate

    def _variance(self):
        return (1.0 / self._rate) ** 2

    @property
    def support_bounds(self):
        return self._loc.copy(), np.full(self.dim, np.inf)

    def _sample(self, n, gen):
        return self._loc + gen.standard_exponential((n, self.dim)) / self._rate

    def _cf_1d(self, t):
        return self._rate / (self._rate - 1j * t) * np.exp(1j * t * self._loc)

    def logpdf(self, x):
        r"""Log density :math:`\sum_i \log\lambda_i - \lambda_i (x_i - \ell_i)` (``-inf`` off support)."""
        pts, single = as_points(x, "x", self.dim)
        z = pts - self._loc
        val = np.sum(np.log(self._rate) - self._rate * z, axis=1)
        val = np.where(np.all(z >= 0, axis=1), val, -np.inf)
        return float(val[0]) if single else val

    def _scale_shift(self, a, c):
        if np.all(a > 0):
            return Exponential._from_params(rate=self._rate / a, loc=a * self._loc + c)
        return None


class Uniform(_IndependentComponents):
    r"""Independent uniform coordinates on the box :math:`\prod_i [a_i, b_i]`.

    .. math::

        p(x) = \prod_i \frac{\mathbb{1}[a_i \le x_i \le b_i]}{b_i - a_i}, \quad
        \mathbb{E}[x_i] = \frac{a_i + b_i}{2}, \quad
        \operatorname{Var}(x_i) = \frac{(b_i - a_i)^2}{12},

    .. math::

        \varphi(t) = \prod_i \frac{e^{j t_i b_i} - e^{j t_i a_i}}{j t_i (b_i - a_i)}
                   = \prod_i e^{j t_i m_i}\, \frac{\sin(t_i h_i)}{t_i h_i},
        \qquad m_i = \tfrac{a_i + b_i}{2},\; h_i = \tfrac{b_i - a_i}{2},

    evaluated with ``numpy.sinc`` so that :math:`t_i \to 0` gives 1. The density is
    log-concave (constant on a convex set).

    Unlike SReachTools' ``RandomVector.uniform`` (one scalar uniform shared by all dimensions,
    scaled by ``ub``), the coordinates here are independent and uniform on their own
    :math:`[a_i, b_i]`.

    Parameters
    ----------
    lower, upper : array_like, shape ``(d,)``
        Finite bounds with ``lower < upper`` componentwise (a scalar is broadcast to the
        other's length; two scalars give ``d = 1``).
    """

    _params = ("lower", "upper")

    def __init__(self, lower, upper):
        lower, upper = _pair(lower, upper, "lower", "upper")
        bad = np.flatnonzero(~(lower < upper))
        if bad.size:
            i = int(bad[0])
            raise ValueError(
                f"upper: expected lower < upper in every coordinate, got lower {lower[i]!r} and "
                f"upper {upper[i]!r} at index {i}"
            )
        self._lower = _readonly(lower)
        self._upper = _readonly(upper)
        self._check_moments()

    @property
    def lower(self) -> np.ndarray:
        return self._lower

    @property
    def upper(self) -> np.ndarray:
        return self._upper

    @property
    def mean(self) -> np.ndarray:
        return 0.5 * (self._lower + self._upper)

    def _variance(self):
        return (self._upper - self._lower) ** 2 / 12.0

    @property
    def support_bounds(self):
        return self._lower.copy(), self._upper.copy()

    def _sample(self, n, gen):
        return self._lower + (self._upper - self._lower) * gen.random((n, self.dim))

    def _cf_1d(self, t):
        mid = 0.5 * (self._lower + self._upper)
        half = 0.5 * (self._upper - self._lower)
        return np.exp(1j * t * mid) * np.sinc(t * half / np.pi)

    def logpdf(self, x):
        r"""Log density :math:`-\sum_i \log(b_i - a_i)` inside the closed box, ``-inf`` outside."""
        pts, single = as_points(x, "x", self.dim)
        inside = np.all((pts >= self._lower) & (pts <= self._upper), axis=1)
        val = np.where(inside, -float(np.sum(np.log(self._upper - self._lower))), -np.inf)
        return float(val[0]) if single else val

    def _scale_shift(self, a, c):
        lo, hi = a * self._lower + c, a * self._upper + c
        return Uniform._from_params(lower=np.minimum(lo, hi), upper=np.maximum(lo, hi))


class _LocationScale(_IndependentComponents):
    """Independent coordinates μ_i + s_i T_i of a symmetric law with finite variance: the
    location is the mean (Laplace, Student-t)."""

    @property
    def loc(self) -> np.ndarray:
        return self._loc

    @property
    def scale(self) -> np.ndarray:
        return self._scale

    @property
    def mean(self) -> np.ndarray:
        return self._loc.copy()



class Laplace(_LocationScale):
    r"""Independent Laplace coordinates with location :math:`\mu_i` and scale :math:`b_i > 0`.

    .. math::

        p(x) = \prod_i \frac{1}{2 b_i} e^{-|x_i - \mu_i| / b_i}, \quad
        \mathbb{E}[x_i] = \mu_i, \quad \operatorname{Var}(x_i) = 2 b_i^2, \quad
        \varphi(t) = \prod_i \frac{e^{j t_i \mu_i}}{1 + b_i^2 t_i^2}.

    The density is log-concave (:math:`|x - \mu|` is convex).

    Parameters
    ----------
    loc : array_like, shape ``(d,)``
        Locations :math:`\mu_i` (a scalar is broadcast to the length of ``scale``).
    scale : array_like, shape ``(d,)`` or scalar
        Scales :math:`b_i > 0` (default 1; a scalar is broadcast to every coordinate).
    """

    _params = ("loc", "scale")

    def __init__(self, loc, scale=1.0):
        loc, scale = _pair(loc, scale, "loc", "scale")
        scale = _positive(scale, "scale")
        self._loc = _readonly(loc)
        self._scale = _readonly(scale)
        self._check_moments()

    def _variance(self):
        return 2.0 * self._scale**2

    def _sample(self, n, gen):
        return gen.laplace(self._loc, self._scale, size=(n, self.dim))

    def _cf_1d(self, t):
        return np.exp(1j * t * self._loc) / (1.0 + (self._scale * t) ** 2)

    def logpdf(self, x):
        r"""Log density :math:`-\sum_i \big(\log(2 b_i) + |x_i - \mu_i| / b_i\big)`."""
        pts, single = as_points(x, "x", self.dim)
        val = -np.sum(np.log(2.0 * self._scale) + np.abs(pts - self._loc) / self._scale, axis=1)
        return float(val[0]) if single else val

    def _scale_shift(self, a, c):
        return Laplace._from_params(loc=a * self._loc + c, scale=np.abs(a) * self._scale)


class StudentT(_LocationScale):
    r"""Independent Student-t coordinates: :math:`x_i = \mu_i + s_i T_i`, :math:`T_i \sim t_{\nu_i}`.

    .. math::

        \mathbb{E}[x_i] = \mu_i, \quad \operatorname{Var}(x_i) = s_i^2 \frac{\nu_i}{\nu_i - 2}, \quad
        \varphi(t) = \prod_i e^{j t_i \mu_i}\,
            \frac{K_{\nu_i/2}(\sqrt{\nu_i}\,|s_i t_i|)\,(\sqrt{\nu_i}\,|s_i t_i|)^{\nu_i/2}}
                 {\Gamma(\nu_i/2)\, 2^{\nu_i/2 - 1}}

    (:math:`K` the modified Bessel function of the second kind; 1 at :math:`t_i = 0`). The
    degrees of freedom must exceed 2 (a finite covariance, which every risk model needs).
    The law is symmetric and unimodal but not log-concave (its tails are polynomial).

    Parameters
    ----------
    df : array_like, shape ``(d,)`` or scalar
        Degrees of freedom :math:`\nu_i > 2` (a scalar is broadcast to the length of ``loc``).
    loc : array_like, shape ``(d,)``, optional
        Locations (default 0; a scalar is broadcast).
    scale : array_like, shape ``(d,)`` or scalar, optional
        Scales :math:`s_i > 0` (default 1).

    See Also
    --------
    StudentT.from_std : the law with given standard deviations.
    """

    _params = ("df", "loc", "scale")
    is_log_concave = False

    def __init__(self, df, loc=0.0, scale=1.0):
        df_v = np.atleast_1d(np.asarray(df, dtype=float))
        loc_v = np.atleast_1d(np.asarray(loc, dtype=float))
        scale_v = np.atleast_1d(np.asarray(scale, dtype=float))
        d = max(df_v.size, loc_v.size, scale_v.size)
        arrs = {}
        for name, v in (("df", df_v), ("loc", loc_v), ("scale", scale_v)):
            if v.ndim != 1 or v.size not in (1, d):
                raise ValueError(f"{name}: expected a scalar or a vector of length {d}, got shape {np.shape(v)}")
            arrs[name] = np.broadcast_to(v, (d,)).astype(float)
        bad = np.flatnonzero(~(arrs["df"] > 2.0))
        if bad.size:
            i = int(bad[0])
            raise ValueError(f"df: expected degrees of freedom > 2 (a finite variance), got {arrs['df'][i]!r} at index {i}")
        if not np.all(np.isfinite(arrs["loc"])):
            raise ValueError("loc: expected finite locations")
        scale_v = _positive(arrs["scale"], "scale")
        self._df = _readonly(arrs["df"])
        self._loc = _readonly(arrs["loc"])
        self._scale = _readonly(scale_v)
        self._check_moments()

    @classmethod
    def from_std(cls, df, std, loc=0.0) -> "StudentT":
        r"""The Student-t law with standard deviations ``std``: :math:`s_i = \mathrm{std}_i \sqrt{(\nu_i - 2)/\nu_i}`."""
        df_v = np.asarray(df, dtype=float)
        std_v = np.asarray(std, dtype=float)
        if np.any(~(df_v > 2.0)):
            raise ValueError(f"df: expected degrees of freedom > 2 (a finite variance), got {df!r}")
        return cls(df, loc, std_v * np.sqrt((df_v - 2.0) / df_v))

    @property
    def df(self) -> np.ndarray:
        return self._df

    def _variance(self):
        return self._scale**2 * self._df / (self._df - 2.0)

    def _sample(self, n, gen):
        return self._loc + self._scale * gen.standard_t(self._df, size=(n, self.dim))

    def _cf_1d(self, t):
        from scipy.special import gammaln, kv

        nu = self._df
        a = np.sqrt(nu) * np.abs(self._scale * t)
        with np.errstate(invalid="ignore", over="ignore", under="ignore", divide="ignore"):
            logc = (nu / 2.0) * np.log(np.where(a > 0, a, 1.0)) - gammaln(nu / 2.0) - (nu / 2.0 - 1.0) * math.log(2.0)
            val = kv(nu / 2.0, a) * np.exp(logc)
        val = np.where(a > 0, np.nan_to_num(val, nan=0.0, posinf=0.0), 1.0)
        return np.exp(1j * t * self._loc) * val

    def logpdf(self, x):
        r"""Log density :math:`\sum_i \log \frac{\Gamma((\nu+1)/2)}{\Gamma(\nu/2)\sqrt{\nu\pi}\,s}
        - \frac{\nu+1}{2}\log(1 + ((x-\mu)/s)^2/\nu)`."""
        from scipy.special import gammaln

        pts, single = as_points(x, "x", self.dim)
        nu, s = self._df, self._scale
        z = (pts - self._loc) / s
        val = np.sum(gammaln((nu + 1) / 2) - gammaln(nu / 2) - 0.5 * np.log(nu * math.pi) - np.log(s)
                     - (nu + 1) / 2 * np.log1p(z * z / nu), axis=1)
        return float(val[0]) if single else val

    def _scale_shift(self, a, c):
        return StudentT._from_params(df=self._df.copy(), loc=a * self._loc + c, scale=np.abs(a) * self._scale)


def moment_matched(kind: str, mean, cov, df: float = 5.0) -> "RandomVector":
    r"""A non-Gaussian law with the given mean and covariance: μ + S z, S Sᵀ = cov (the PSD factor
    of :func:`~sreach_gym.models.validation.psd_factor`) and z of independent standardised
    coordinates of ``kind``:

    * ``"laplace"`` — Laplace(0, 1/√2); ``"uniform"`` — uniform on [−√3, √3];
    * ``"student-t"`` — Student-t with ``df`` > 2 degrees of freedom, scaled to variance 1;
    * ``"gaussian"`` — N(0, 1) (the :class:`Gaussian` itself).

    A diagonal covariance keeps the family (independent coordinates of that law); any other
    becomes an :class:`AffineRandomVector` of it. Every linear functional of the result is
    unimodal (:attr:`RandomVector.unimodal_functionals`), so the ``"unimodal"`` risk model
    applies to all four.
    """
    from .validation import psd_factor

    mean = np.asarray(mean, dtype=float).reshape(-1)
    cov = np.asarray(cov, dtype=float)
    if cov.shape != (mean.size, mean.size):
        raise ValueError(f"cov: expected shape ({mean.size}, {mean.size}), got {cov.shape}")
    if kind == "gaussian":
        return Gaussian(mean, cov)
    _, S, _ = psd_factor(cov, "cov")
    r = S.shape[1]
    if kind == "laplace":
        z = Laplace(np.zeros(r), np.full(r, 1.0 / math.sqrt(2.0)))
    elif kind == "uniform":
        z = Uniform(np.full(r, -math.sqrt(3.0)), np.full(r, math.sqrt(3.0)))
    elif kind == "student-t":
        z = StudentT.from_std(np.full(r, float(df)), np.ones(r))
    else:
        raise ValueError(f"kind: expected 'laplace', 'uniform', 'student-t' or 'gaussian', got {kind!r}")
    diag = r == mean.size and not np.any(cov - np.diag(np.diag(cov))) and np.all(np.diag(cov) > 0)
    F = np.diag(np.sqrt(np.diag(cov))) if diag else S
    return z.affine(F, mean)


# --------------------------------------------------------------------------------------------
# composite laws
# --------------------------------------------------------------------------------------------
class AffineRandomVector(RandomVector):
    r"""The exact law of :math:`x = F y + c` for a random vector :math:`y \in \mathbb{R}^p`.

    .. math::

        \mathbb{E}[x] = F\mu_y + c, \qquad \operatorname{cov}(x) = F \Sigma_y F^\top, \qquad
        \varphi_x(t) = e^{j t^\top c}\, \varphi_y(F^\top t),

    samples are ``F y_i + c``. When :math:`F` is square and invertible the density is
    :math:`p_x(x) = p_y(F^{-1}(x - c)) / |\det F|`. Log-concavity is inherited from :math:`y`
    (affine images of log-concave laws are log-concave).

    Parameters
    ----------
    base : RandomVector
        The vector :math:`y`. If it is itself an ``AffineRandomVector``
        :math:`F_0 z + c_0`, the maps are composed: the result wraps :math:`z` with
        :math:`F F_0` and :math:`F c_0 + c`.
    F : array_like, shape ``(q, p)``
    c : array_like, shape ``(q,)``, optional

    Notes
    -----
    ``y.affine(F, c)`` is usually the better entry point: it returns a :class:`Gaussian` for
    a Gaussian ``y`` and stays in a parametric family where possible.
    """

    def __init__(self, base: RandomVector, F, c=None):
        if not isinstance(base, RandomVector):
            raise TypeError(f"base: expected a RandomVector, got {type(base).__name__}")
        F = as_matrix(F, "F", shape=(None, base.dim))
        c = np.zeros(F.shape[0]) if c is None else as_vector(c, "c", dim=F.shape[0])
        if isinstance(base, AffineRandomVector):
            with np.errstate(over="ignore", invalid="ignore"):
                F, c = F @ base._F, F @ base._c + c
            check_finite(F, "F", "the composed map")
            check_finite(c, "c", "the composed offset")
            base = base._base
        # moments of F y + c stay finite: |F| std(y) bounds every standard deviation
        with np.errstate(over="ignore", invalid="ignore"):
            spread = np.abs(F) @ base.std
            spread2 = spread * spread
            centre = np.abs(F) @ np.abs(base.mean) + np.abs(c)
        check_finite(spread2, "F", "the covariance of F x + c")
        check_finite(centre, "F", "the mean of F x + c")
        self._base = base
        self._F = _readonly(F)
        self._c = _readonly(c)
        self.is_log_concave = bool(base.is_log_concave)
        self.is_gaussian = bool(base.is_gaussian)
        self.unimodal_functionals = bool(base.unimodal_functionals)

    @property
    def base(self) -> RandomVector:
        return self._base

    @property
    def F(self) -> np.ndarray:
        return self._F

    @property
    def c(self) -> np.ndarray:
        return self._c

    @property
    def dim(self) -> int:
        return int(self._F.shape[0])

    @property
    def mean(self) -> np.ndarray:
        return self._F @ self._base.mean + self._c

    @property
    def cov(self) -> np.ndarray:
        cov = self._F @ self._base.cov @ self._F.T
        return 0.5 * (cov + cov.T)

    @property
    def support_bounds(self):
        lo, hi = self._base.support_bounds
        F = self._F
        with np.errstate(invalid="ignore"):
            a = F * lo  # (q, p); 0 * inf -> nan, replaced by 0 below (F_ij = 0 contributes 0)
            b = F * hi
        a = np.where(F == 0, 0.0, a)
        b = np.where(F == 0, 0.0, b)
        with np.errstate(invalid="ignore"):
            lower = np.sum(np.minimum(a, b), axis=1) + self._c
            upper = np.sum(np.maximum(a, b), axis=1) + self._c
        return lower, upper

    def _sample(self, n, gen):
        return self._base._sample(n, gen) @ self._F.T + self._c

    def _cf(self, t):
        return np.exp(1j * (t @ self._c)) * self._base._cf(t @ self._F)

    def logpdf(self, x):
        r"""Log density by change of variables (square invertible ``F`` and a base density only)."""
        F = self._F
        if F.shape[0] != F.shape[1]:
            raise NotImplementedError(
                f"pdf/logpdf: F has shape {F.shape}; a density by change of variables needs a "
                "square invertible F"
            )
        sign, logabsdet = np.linalg.slogdet(F)
        if sign == 0:
            raise ValueError("pdf/logpdf: F is singular, so F y + c has no density on R^dim")
        pts, single = as_points(x, "x", self.dim)
        y = np.linalg.solve(F, (pts - self._c).T).T
        val = np.asarray(self._base.logpdf(y), dtype=float).reshape(-1) - logabsdet
        return float(val[0]) if single else val

    def _affine(self, F, c):
        return AffineRandomVector(self, F, c)

    def _iid(self, N):
        check_allocation(float(N * self._F.shape[0]) * N * self._F.shape[1], "N",
                         f"the map of {N} i.i.d. copies (dense)")
        eye = np.eye(N)
        return AffineRandomVector(self._base.iid(N), np.kron(eye, self._F), np.tile(self._c, N))

    def __repr__(self):
        return f"AffineRandomVector(F=<{self._F.shape[0]}x{self._F.shape[1]}>, c={_fmt(self._c)}, base={self._base!r})"


class IndependentConcatenation(RandomVector):
    r"""The joint law of independent blocks :math:`x = (y_1, \dots, y_m)`.

    .. math::

        \mathbb{E}[x] = (\mu_1, \dots, \mu_m), \quad
        \operatorname{cov}(x) = \operatorname{blkdiag}(\Sigma_1, \dots, \Sigma_m), \quad
        \varphi_x(t) = \prod_i \varphi_{y_i}(t_i),

    where :math:`t_i` is the slice of :math:`t` of block :math:`i`; samples stack independent
    samples of the blocks (a block repeated ``k`` times, e.g. from :meth:`iid`, is drawn
    ``k * n`` times in one call). Log-concave when every block is. Nested concatenations are
    flattened. The density is the product of the block densities when they all have one.

    Parameters
    ----------
    blocks : sequence of RandomVector
        The independent blocks (the same object may appear several times: each occurrence is
        an independent copy).

    Notes
    -----
    :func:`concatenate` is the better entry point: it keeps Gaussians Gaussian and
    same-family independent-component vectors in their family.
    """

    def __init__(self, blocks: Sequence[RandomVector]):
        blocks = _check_rv_sequence(blocks, "blocks")
        flat: List[RandomVector] = []
        for b in blocks:
            flat.extend(b._blocks if isinstance(b, IndependentConcatenation) else [b])
        self._blocks = tuple(flat)
        self.is_log_concave = all(b.is_log_concave for b in flat)
        self.is_gaussian = all(b.is_gaussian for b in flat)
        self.unimodal_functionals = all(b.unimodal_functionals for b in flat)

    @property
    def blocks(self) -> Tuple[RandomVector, ...]:
        return self._blocks

    def _slices(self):
        out, start = [], 0
        for b in self._blocks:
            out.append(slice(start, start + b.dim))
            start += b.dim
        return out

    @property
    def dim(self) -> int:
        return int(sum(b.dim for b in self._blocks))

    @property
    def mean(self) -> np.ndarray:
        return np.concatenate([b.mean for b in self._blocks])

    @property
    def cov(self) -> np.ndarray:
        return _block_diag([np.asarray(b.cov) for b in self._blocks])

    @property
    def support_bounds(self):
        bounds = [b.support_bounds for b in self._blocks]
        return (np.concatenate([lo for lo, _ in bounds]), np.concatenate([hi for _, hi in bounds]))

    def _runs(self):
        """Group consecutive identical blocks: list of (block, count)."""
        runs: List[list] = []
        for b in self._blocks:
            if runs and runs[-1][0] is b:
                runs[-1][1] += 1
            else:
                runs.append([b, 1])
        return runs

    def _sample(self, n, gen):
        parts = []
        for block, k in self._runs():
            draws = block._sample(n * k, gen)
            parts.append(np.asarray(draws, dtype=float).reshape(n, k * block.dim))
        return np.hstack(parts) if parts else np.zeros((n, 0))

    def _cf(self, t):
        out = np.ones(t.shape[0], dtype=complex)
        for b, sl in zip(self._blocks, self._slices()):
            out *= b._cf(t[:, sl])
        return out

    def logpdf(self, x):
        """Sum of the block log densities (every block must have a density)."""
        pts, single = as_points(x, "x", self.dim)
        val = np.zeros(pts.shape[0])
        for b, sl in zip(self._blocks, self._slices()):
            val = val + np.asarray(b.logpdf(pts[:, sl]), dtype=float).reshape(-1)
        return float(val[0]) if single else val

    def _iid(self, N):
        return concatenate(list(self._blocks) * N)

    def __repr__(self):
        runs = ", ".join(f"{b!r}" + (f" x{k}" if k > 1 else "") for b, k in self._runs())
        return f"IndependentConcatenation([{runs}])"


class IndependentSum(RandomVector):
    r"""The law of :math:`x = y_1 + \dots + y_m` for independent :math:`y_i` of equal dimension.

    .. math::

        \mathbb{E}[x] = \sum_i \mu_i, \qquad \operatorname{cov}(x) = \sum_i \Sigma_i, \qquad
        \varphi_x(t) = \prod_i \varphi_{y_i}(t);

    samples add independent samples of the terms. Log-concave when every term is
    (convolutions of log-concave densities are log-concave). Gaussian terms are merged into one
    :class:`Gaussian` term and nested sums are flattened. No closed-form density.

    Parameters
    ----------
    terms : sequence of RandomVector
        Independent terms (the same object appearing twice means two independent copies).
    """

    def __init__(self, terms: Sequence[RandomVector]):
        terms = _check_rv_sequence(terms, "terms")
        dims = {t.dim for t in terms}
        if len(dims) != 1:
            raise ValueError(f"terms: expected random vectors of one dimension, got dimensions {sorted(dims)}")
        flat: List[RandomVector] = []
        for t in terms:
            flat.extend(t._terms if isinstance(t, IndependentSum) else [t])
        gauss = [t for t in flat if isinstance(t, Gaussian)]
        others = [t for t in flat if not isinstance(t, Gaussian)]
        if len(gauss) > 1:
            g = gauss[0]
            for h in gauss[1:]:
                g = g._add_independent(h)
            gauss = [g]
        self._terms = tuple(others + gauss)
        with np.errstate(over="ignore", invalid="ignore"):
            spread = np.sum([t.std for t in self._terms], axis=0)
            spread2 = spread * spread
            centre = np.sum([np.abs(t.mean) for t in self._terms], axis=0)
        check_finite(spread2, "terms", "the covariance of the sum")
        check_finite(centre, "terms", "the mean of the sum")
        self.is_log_concave = all(t.is_log_concave for t in self._terms)
        self.is_gaussian = all(t.is_gaussian for t in self._terms)
        self.unimodal_functionals = all(t.unimodal_functionals for t in self._terms)

    @property
    def terms(self) -> Tuple[RandomVector, ...]:
        return self._terms

    @property
    def dim(self) -> int:
        return int(self._terms[0].dim)

    @property
    def mean(self) -> np.ndarray:
        return np.sum([t.mean for t in self._terms], axis=0)

    @property
    def cov(self) -> np.ndarray:
        return np.sum([t.cov for t in self._terms], axis=0)

    @property
    def support_bounds(self):
        bounds = [t.support_bounds for t in self._terms]
        with np.errstate(invalid="ignore"):
            return (np.sum([lo for lo, _ in bounds], axis=0), np.sum([hi for _, hi in bounds], axis=0))

    def _sample(self, n, gen):
        out = np.zeros((n, self.dim))
        for t in self._terms:
            out += t._sample(n, gen)
        return out

    def _cf(self, t):
        out = np.ones(t.shape[0], dtype=complex)
        for term in self._terms:
            out *= term._cf(t)
        return out

    def _add_independent(self, other):
        return IndependentSum([self, other])

    def __repr__(self):
        return "IndependentSum([" + ", ".join(repr(t) for t in self._terms) + "])"


# --------------------------------------------------------------------------------------------
# concatenation
# --------------------------------------------------------------------------------------------
def _check_rv_sequence(rvs, name: str) -> List[RandomVector]:
    if isinstance(rvs, RandomVector) or not isinstance(rvs, Iterable):
        raise TypeError(f"{name}: expected a non-empty sequence of RandomVector, got {type(rvs).__name__}")
    rvs = list(rvs)
    if not rvs:
        raise ValueError(f"{name}: expected a non-empty sequence of RandomVector, got an empty one")
    for i, rv in enumerate(rvs):
        if not isinstance(rv, RandomVector):
            raise TypeError(f"{name}[{i}]: expected a RandomVector, got {type(rv).__name__}")
    return rvs


def concatenate(rvs: Sequence[RandomVector]) -> RandomVector:
    r"""The joint law of independent random vectors stacked as :math:`(x_1, \dots, x_m)`.

    Parameters
    ----------
    rvs : sequence of RandomVector
        Independent vectors, possibly of different types and dimensions (the same object may
        appear several times: each occurrence is an independent copy).

    Returns
    -------
    RandomVector
        * a :class:`Gaussian` if every block is Gaussian (mean stacked, block-diagonal
          covariance);
        * the same family if every block is of one independent-component family
          (:class:`Exponential`, :class:`Uniform`, :class:`Laplace`), parameters stacked;
        * the single block itself if there is only one;
        * otherwise an :class:`IndependentConcatenation`.
    """
    rvs = _check_rv_sequence(rvs, "rvs")
    if len(rvs) == 1:
        return rvs[0]
    if all(isinstance(rv, Gaussian) for rv in rvs):
        return Gaussian._from_factor(
            np.concatenate([rv.mean for rv in rvs]),
            _block_diag([rv.sqrt_cov for rv in rvs]),
            _block_diag([rv.cov for rv in rvs]),
            compress=False,
        )
    kinds = {type(rv) for rv in rvs}
    if len(kinds) == 1:
        (kind,) = kinds
        if issubclass(kind, _IndependentComponents):
            return kind._from_params(
                **{p: np.concatenate([getattr(rv, "_" + p) for rv in rvs]) for p in kind._params}
            )
    return IndependentConcatenation(rvs)
