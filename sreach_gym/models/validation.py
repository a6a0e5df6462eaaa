"""Argument checking shared by every model class.

Every public constructor and entry point validates its input with these helpers so that bad
input fails early with a message that names the argument and says what was expected.
"""

from __future__ import annotations

from typing import Optional, Sequence

import numpy as np

__all__ = [
    "as_vector",
    "as_matrix",
    "as_points",
    "check_probability",
    "check_positive_int",
    "as_generator",
]


def _finite(arr: np.ndarray, name: str) -> np.ndarray:
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: expected finite numbers, got NaN or inf")
    return arr


def as_vector(x, name: str, dim: Optional[int] = None, finite: bool = True) -> np.ndarray:
    """Return ``x`` as a float 1-D array (a scalar becomes length 1).

    Raises ``ValueError`` naming ``name`` when ``x`` is not 1-D (a column or row matrix is
    accepted and flattened), has the wrong length, or contains NaN/inf.
    """
    try:
        arr = np.asarray(x, dtype=float)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name}: expected a numeric vector, got {type(x).__name__}") from exc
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
    try:
        arr = np.asarray(M, dtype=float)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name}: expected a numeric matrix, got {type(M).__name__}") from exc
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
    arr = np.asarray(x, dtype=float)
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
    if rng is None or isinstance(rng, (int, np.integer)):
        return np.random.default_rng(rng)
    raise TypeError(f"rng: expected a numpy.random.Generator, an int seed or None, got {type(rng).__name__}")
