"""Argument checking shared by every model class.

Every public constructor and entry point validates its input with these helpers so that bad
input fails early with a message that names the argument and says what was expected:

* complex numbers, strings and other non-numeric objects → ``TypeError``;
* ragged nested sequences, wrong shapes, NaN/inf and numbers that overflow ``float64``
  → ``ValueError``.

:func:`psd_factor` is the one factorisation of a symmetric positive semidefinite matrix
(covariances, ellipsoid shapes): every rank and symmetry decision is made relative to each
coordinate's own scale, never relative to the largest eigenvalue alone (see its docstring).
"""

from __future__ import annotations

import math
from typing import Optional, Sequence, Tuple

import numpy as np

__all__ = [
    "as_real_array",
    "as_vector",
    "as_matrix",
    "as_points",
    "check_probability",
    "check_positive_int",
    "as_generator",
    "check_finite",
    "check_allocation",
    "MAX_DENSE_BYTES",
    "row_norms",
    "satisfies",
    "psd_factor",
    "SYMMETRY_TOL",
    "EIGENVALUE_TOL",
]

#: Relative asymmetry allowed in a symmetric PSD matrix: ``|M_ij - M_ji| <= SYMMETRY_TOL *
#: sqrt(M_ii M_jj)`` (the matrix is then symmetrised).
SYMMETRY_TOL = 1e-10

#: Rank tolerance of :func:`psd_factor`, relative to each coordinate's own variance: an
#: eigenvalue of the correlation matrix ``D^-1 M D^-1`` (unit diagonal) at most this is zero.
EIGENVALUE_TOL = 1e-12


def _finite(arr: np.ndarray, name: str) -> np.ndarray:
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: expected finite numbers, got NaN or inf")
    return arr


def as_real_array(x, name: str, what: str = "array") -> np.ndarray:
    """``x`` as a float ndarray of any shape, refusing what a silent cast would corrupt.

    Raises ``TypeError`` for complex numbers (numpy would drop the imaginary part), strings,
    ``None`` and other non-numeric objects; ``ValueError`` for ragged nested sequences and
    integers too large for ``float64``. Booleans and integers are accepted as numbers.
    """
    if type(x) is np.ndarray and x.dtype == np.float64:  # fast path (hot loops)
        return x
    if isinstance(x, (str, bytes)):
        raise TypeError(f"{name}: expected a numeric {what}, got {type(x).__name__}")
    try:
        arr = np.asarray(x)
    except ValueError as exc:
        raise ValueError(
            f"{name}: expected a rectangular numeric {what}, got a ragged nested sequence"
        ) from exc
    except TypeError as exc:
        raise TypeError(f"{name}: expected a numeric {what}, got {type(x).__name__}") from exc
    kind = arr.dtype.kind
    if kind == "c" or (kind == "O" and any(isinstance(v, (complex, np.complexfloating)) for v in arr.flat)):
        raise TypeError(f"{name}: expected real numbers, got complex values (take .real explicitly)")
    if kind not in "biuf":
        if kind != "O" or any(v is None for v in arr.flat):  # numpy would turn None into NaN
            raise TypeError(f"{name}: expected a numeric {what}, got dtype {arr.dtype}")
        try:
            return arr.astype(float)
        except OverflowError as exc:
            raise ValueError(f"{name}: a number does not fit in float64 (overflow)") from exc
        except (TypeError, ValueError) as exc:
            raise TypeError(f"{name}: expected a numeric {what}, got {type(x).__name__} of non-numbers") from exc
    return arr.astype(float, copy=False)


#: Largest dense float64 allocation a model method makes before refusing (bytes); a module
#: attribute, so a user with more memory may raise it.
MAX_DENSE_BYTES = 4 * 2**30


def check_allocation(n_floats: float, name: str, what: str) -> None:
    """Refuse (``ValueError`` naming ``name``) a dense allocation of ``n_floats`` float64
    numbers above :data:`MAX_DENSE_BYTES`, before it is attempted."""
    need = 8.0 * float(n_floats)
    if need > MAX_DENSE_BYTES:
        raise ValueError(
            f"{name}: {what} would need {need / 2**30:.3g} GiB (more than "
            f"sreach_gym.models.validation.MAX_DENSE_BYTES = {MAX_DENSE_BYTES / 2**30:.3g} GiB)"
        )


def check_finite(arr: np.ndarray, name: str, what: str) -> np.ndarray:
    """Raise ``ValueError`` when a computed ``arr`` overflowed float64 (inf) or is NaN."""
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: {what} overflows float64 (inf or NaN); rescale the model")
    return arr


def as_vector(x, name: str, dim: Optional[int] = None, finite: bool = True) -> np.ndarray:
    """Return ``x`` as a float 1-D array (a scalar becomes length 1).

    Raises ``TypeError`` for non-real input (see :func:`as_real_array`) and ``ValueError``
    naming ``name`` when ``x`` is ragged, not 1-D (a column or row matrix is accepted and
    flattened), has the wrong length, or contains NaN/inf.
    """
    arr = as_real_array(x, name, "vector")
    if arr.ndim == 0:
        arr = arr.reshape(1)
    elif arr.ndim == 2 and 1 in arr.shape:
        arr = arr.reshape(-1)
    elif arr.ndim != 1:
        raise ValueError(f"{name}: expected a vector, got an array of shape {arr.shape}")
    if dim is not None and arr.shape[0] != dim:
        raise ValueError(f"{name}: expected a vector of length {dim}, got length {arr.shape[0]}")
    return _finite(arr, name) if finite else arr


def as_matrix(
    M, name: str, shape: Optional[Sequence[Optional[int]]] = None, finite: bool = True
) -> np.ndarray:
    """Return ``M`` as a float 2-D array, checking ``shape`` (``None`` entries are free)."""
    arr = as_real_array(M, name, "matrix")
    if arr.ndim == 0:
        arr = arr.reshape(1, 1)
    if arr.ndim != 2:
        raise ValueError(f"{name}: expected a 2-D matrix, got an array of shape {arr.shape}")
    if shape is not None:
        for axis, (want, got) in enumerate(zip(shape, arr.shape)):
            if want is not None and want != got:
                raise ValueError(
                    f"{name}: expected shape "
                    f"({', '.join('*' if s is None else str(s) for s in shape)}), "
                    f"got {arr.shape} (axis {axis} should be {want})"
                )
    return _finite(arr, name) if finite else arr


def as_points(x, name: str, dim: int, finite: bool = True):
    """Return ``(points (k, dim), was_single)`` for a point ``(dim,)`` or a batch ``(k, dim)``."""
    arr = as_real_array(x, name, "array of points")
    if arr.ndim == 1 or arr.ndim == 0:
        arr = arr.reshape(1, -1)
        single = True
    elif arr.ndim == 2:
        single = False
    else:
        raise ValueError(f"{name}: expected shape ({dim},) or (k, {dim}), got {arr.shape}")
    if arr.shape[1] != dim:
        raise ValueError(f"{name}: expected points of dimension {dim}, got shape {arr.shape}")
    if finite:
        _finite(arr, name)
    return arr, single


def check_probability(p, name: str, *, open_left: bool = True, open_right: bool = True) -> float:
    """Check ``p`` lies in (0, 1) (ends closed on request) and return it as a float."""
    if isinstance(p, (complex, np.complexfloating, str, bytes)):
        raise TypeError(f"{name}: expected a probability (a real number), got {p!r}")
    try:
        val = float(p)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name}: expected a probability (a float), got {p!r}") from exc
    lo_ok = val > 0 if open_left else val >= 0
    hi_ok = val < 1 if open_right else val <= 1
    if not (np.isfinite(val) and lo_ok and hi_ok):
        interval = f"{'(' if open_left else '['}0, 1{')' if open_right else ']'}"
        raise ValueError(f"{name}: expected a probability in {interval}, got {p!r}")
    return val


def check_level(a, name: str) -> float:
    """A probability threshold in (0, 1] (a set's level α; α = 1 allowed) as a float;
    ``ValueError`` naming ``name`` otherwise."""
    try:
        v = float(a)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a probability threshold in (0, 1], got {a!r}") from None
    if not (np.isfinite(v) and 0.0 < v <= 1.0):
        raise ValueError(f"{name}: expected a probability threshold in (0, 1], got {a!r}")
    return v


def check_positive_int(k, name: str, minimum: int = 1) -> int:
    """Check ``k`` is an integer ≥ ``minimum`` and return it."""
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)):
        if isinstance(k, (float, np.floating)) and float(k).is_integer():
            k = int(k)
        else:
            raise TypeError(f"{name}: expected an integer, got {k!r}")
    if k < minimum:
        raise ValueError(f"{name}: expected an integer >= {minimum}, got {k}")
    return int(k)


def as_generator(rng) -> np.random.Generator:
    """Accept a ``numpy.random.Generator``, an int seed or ``None``."""
    if isinstance(rng, np.random.Generator):
        return rng
    if rng is None or (isinstance(rng, (int, np.integer)) and not isinstance(rng, bool)):
        if rng is not None and rng < 0:
            raise ValueError(f"rng: a seed must be non-negative, got {rng}")
        return np.random.default_rng(rng)
    raise TypeError(f"rng: expected a numpy.random.Generator, an int seed or None, got {type(rng).__name__}")


# --------------------------------------------------------------------------------------------
# scale-aware linear algebra
# --------------------------------------------------------------------------------------------
def row_norms(X: np.ndarray) -> np.ndarray:
    """Euclidean norms of the rows of ``X`` without overflow or underflow (each row is
    scaled by its largest entry first), so rows of 1e-200 or 1e200 keep their norm."""
    X = np.asarray(X, dtype=float)
    if X.shape[1] == 0:
        return np.zeros(X.shape[0])
    big = np.max(np.abs(X), axis=1)
    safe = np.where(big > 0, big, 1.0)
    with np.errstate(over="ignore"):
        return big * np.sqrt(np.einsum("ij,ij->i", X / safe[:, None], X / safe[:, None]))


def satisfies(X: np.ndarray, A: np.ndarray, b: np.ndarray, tol: float = 0.0) -> np.ndarray:
    """``A x <= b + tol`` for every row x of ``X``, shape (k,), without overflow: each point
    is scaled by a power of two (exact) so that its largest entry is at most 1, and the
    inequality is tested as ``A (x / s) <= (b + tol) / s``."""
    X = np.asarray(X, dtype=float)
    if A.shape[0] == 0:
        return np.ones(X.shape[0], dtype=bool)
    big = np.max(np.abs(X), axis=1) if X.shape[1] else np.zeros(X.shape[0])
    k = np.where(big > 1.0, np.frexp(big)[1], 0)
    with np.errstate(over="ignore"):
        rhs = b + tol
        return np.all(np.ldexp(X, -k[:, None]) @ A.T <= np.ldexp(rhs[None, :], -k[:, None]), axis=1)


def _equilibrated(Lt: np.ndarray, sd: np.ndarray, live: np.ndarray, eigenvalue_tol: float):
    """Factor from the unit-row factor ``Lt`` of a correlation matrix: (S, dropped)."""
    U, s, _ = np.linalg.svd(Lt, full_matrices=False)
    keep = s * s > eigenvalue_tol
    S = np.zeros((sd.shape[0], int(np.count_nonzero(keep))))
    S[live] = sd[live, None] * (U[:, keep] * s[keep])
    return S, bool(np.any(~keep & (s > 0)))


def psd_factor(
    M,
    name: str,
    *,
    strict: bool = True,
    symmetry_tol: float = SYMMETRY_TOL,
    eigenvalue_tol: float = EIGENVALUE_TOL,
    factor: bool = False,
) -> Tuple[np.ndarray, np.ndarray, bool]:
    r"""A factor ``S`` (n × r, full column rank) with ``S Sᵀ = M`` for a symmetric PSD ``M``.

    The matrix is *equilibrated by its diagonal*, :math:`M = D R D` with
    :math:`D = \operatorname{diag}(M)^{1/2}` and :math:`R` the correlation matrix (unit
    diagonal); :math:`R = V \Lambda V^\top` gives :math:`S = D V_+ \Lambda_+^{1/2}`. Every
    decision is relative to each coordinate's own scale:

    * symmetry: ``|M_ij - M_ji| <= symmetry_tol * sqrt(M_ii M_jj)``;
    * a coordinate is deterministic when ``M_ii <= 0`` (a negative variance is allowed down
      to ``-eigenvalue_tol * max(1, max_i M_ii)`` as round-off of 0, and its off-diagonal
      entries down to the matching Cauchy–Schwarz bound);
    * positive semidefinite: the smallest eigenvalue of :math:`R` is at least
      ``-eigenvalue_tol * max(1, λ_max(R))``;
    * rank: eigenvalues of :math:`R` at most ``eigenvalue_tol`` are zero. A dropped direction
      :math:`v` of :math:`R` changes the variance of any :math:`g^\top x` by at most
      ``eigenvalue_tol * ||D g||²``, so every coordinate keeps its variance however small it
      is next to the others (``diag(1e8, 1e-5)`` keeps both).

    Parameters
    ----------
    M : array_like (n, n)
        The matrix, or with ``factor=True`` a factor ``L`` (n × k) with ``M = L Lᵀ`` (then
        symmetry and definiteness hold by construction and only the rank is decided).
    name : str
        Argument name used in error messages.
    strict : bool
        ``False`` repairs instead of raising (round-off of a matrix known to be PSD).

    Returns
    -------
    (M_sym, S, changed)
        The symmetrised matrix (rebuilt as ``S Sᵀ`` when ``changed``), the factor, and
        whether a non-zero part was dropped. Raises ``ValueError`` when the matrix is not
        symmetric or not PSD (``strict``) or when a result overflows float64.
    """
    if factor:
        return _psd_from_factor(as_matrix(M, name), name, eigenvalue_tol)
    M = as_matrix(M, name)
    n = M.shape[0]
    if M.shape != (n, n):
        raise ValueError(f"{name}: expected a square matrix, got shape {M.shape}")
    if n == 0:
        return np.zeros((0, 0)), np.zeros((0, 0)), False
    diag = np.diag(M).copy()
    sd = np.sqrt(np.abs(diag))
    with np.errstate(over="ignore", invalid="ignore"):
        if strict:
            _check_symmetric(M, sd, name, symmetry_tol)
        M = 0.5 * M + 0.5 * M.T
    live = diag > 0
    M, changed = _zero_variance_rows(M, diag, live, eigenvalue_tol * max(1.0, float(np.max(diag))), strict, name)
    if not np.any(live):
        return M, np.zeros((n, 0)), changed
    idx = np.flatnonzero(live)
    s = sd[idx]
    R = M[np.ix_(idx, idx)] / s[:, None] / s[None, :]
    R = 0.5 * (R + R.T)
    np.fill_diagonal(R, 1.0)
    w, V = np.linalg.eigh(R)
    if strict and w[0] < -eigenvalue_tol * max(1.0, float(w[-1])):
        raise ValueError(
            f"{name}: expected a positive semidefinite matrix, but its correlation matrix "
            f"D^-1 {name} D^-1 (D = sqrt(diag {name}), i.e. at each coordinate's own scale) has the "
            f"eigenvalue {w[0]:.6g} (below -{eigenvalue_tol:g})"
        )
    keep = w > eigenvalue_tol
    S = np.zeros((n, int(np.count_nonzero(keep))))
    S[idx] = s[:, None] * (V[:, keep] * np.sqrt(w[keep]))
    if np.any(~keep & (w != 0)):
        changed = True
        Rk = (V[:, keep] * w[keep]) @ V[:, keep].T
        with np.errstate(over="ignore"):
            sub = (Rk * s[:, None]) * s[None, :]
        M = np.zeros((n, n))
        M[np.ix_(idx, idx)] = 0.5 * (sub + sub.T)
    check_finite(M, name, "the matrix")
    check_finite(S, name, "its factor")
    return M, S, changed


def _psd_from_factor(L, name: str, eigenvalue_tol: float):
    """:func:`psd_factor` of ``L Lᵀ`` from ``L`` (symmetric and PSD by construction; only the
    rank is decided, on the rows scaled to unit norm)."""
    n = L.shape[0]
    sd = row_norms(L)
    check_finite(sd, name, "the covariance")
    live = sd > 0
    if not np.any(live):
        return np.zeros((n, n)), np.zeros((n, 0)), False
    S, dropped = _equilibrated(L[live] / sd[live, None], sd, live, eigenvalue_tol)
    with np.errstate(over="ignore"):
        out = S @ S.T
    check_finite(out, name, "the covariance")
    return 0.5 * (out + out.T), S, dropped


def _check_symmetric(M, sd, name: str, symmetry_tol: float) -> None:
    """Refuse ``|M_ij - M_ji| > symmetry_tol * sqrt(M_ii M_jj)`` (each pair at its own scale)."""
    asym = np.abs(M - M.T)
    bad = asym > symmetry_tol * np.outer(sd, sd)
    if np.any(bad):
        i, j = (int(v) for v in np.argwhere(bad)[0])
        raise ValueError(
            f"{name}: expected a symmetric matrix, but |{name}[{i},{j}] - {name}[{j},{i}]| = "
            f"{asym[i, j]:.3g} exceeds {symmetry_tol:g} * sqrt({name}[{i},{i}] {name}[{j},{j}])"
        )


def _zero_variance_rows(M, diag, live, neg_tol: float, strict: bool, name: str):
    """``(M, changed)`` with the rows and columns of zero variance set to 0; refuses (when
    ``strict``) a negative variance below ``-neg_tol`` or a non-zero entry in such a row beyond
    the Cauchy–Schwarz bound M_ij² ≤ M_ii M_jj (with M_ii ≤ neg_tol)."""
    zero = ~live
    if not np.any(zero):
        return M, False
    if strict and np.any(diag[zero] < -neg_tol):
        i = int(np.flatnonzero(zero & (diag < -neg_tol))[0])
        raise ValueError(
            f"{name}: expected a positive semidefinite matrix, but {name}[{i},{i}] = "
            f"{diag[i]:.6g} is a negative variance"
        )
    off = np.abs(M[zero])
    limit = (math.sqrt(neg_tol) * np.sqrt(np.where(live, diag, neg_tol)))[None, :]
    if strict and np.any(off > limit):
        i, j = (int(v) for v in np.argwhere(off > limit)[0])
        i = int(np.flatnonzero(zero)[i])
        raise ValueError(
            f"{name}: expected a positive semidefinite matrix, but {name}[{i},{i}] = {diag[i]:.3g} "
            f"(zero variance) while {name}[{i},{j}] = {M[i, j]:.3g} is not 0"
        )
    changed = bool(np.any(M[zero] != 0))
    M = M.copy()
    M[zero] = 0.0
    M[:, zero] = 0.0
    return M, changed
