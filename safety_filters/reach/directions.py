r"""Default direction sets for support-function and ray-shooting set computations.

- :func:`circle_directions` — ``k`` unit vectors equally spaced on a circle (they subtend the
  same angle ``2π/k`` at the centre, as in §5.8.1 / Fig. 5.5 and SReachTools v1.3.1's 2-D
  branch of ``spreadPointsOnUnitSphere``), optionally embedded in a 2-D coordinate plane of
  :math:`\mathbb{R}^n` (for 2-D slices of higher-dimensional sets).
- :func:`sphere_directions` — ``k`` well-spread unit vectors in :math:`\mathbb{R}^n`.

SReachTools spreads points on the sphere by a penalty convex-concave DC program (§3.10 of
the reference notes). Here the construction is cheaper and always succeeds:

1. the ``2n`` coordinate directions :math:`\pm e_i` come first (the bounding-box directions,
   so a support-function outer approximation built from them is always bounded);
2. the remaining directions come in antipodal pairs :math:`\pm d_j`, so the set is centrally
   symmetric; the :math:`d_j` start from a deterministic low-discrepancy point set (the
   unscrambled Halton sequence mapped through the normal quantile and normalised — a
   rotation-invariant construction of near-uniform points on the sphere);
3. a fixed number of projected-gradient steps on the Riesz 2-energy
   :math:`\sum_{a \ne b} \|x_a - x_b\|^{-2}` over the whole symmetric set (the :math:`\pm e_i`
   kept fixed) spreads them further.

The result is deterministic for ``rng=None``; a generator or seed scrambles the Halton start.
"""

from __future__ import annotations

from typing import Optional, Sequence

import numpy as np

from sreach_gym.models.validation import as_generator, check_positive_int

__all__ = ["circle_directions", "sphere_directions"]


def circle_directions(k: int, dims: Sequence[int] = (0, 1), n: Optional[int] = None) -> np.ndarray:
    r"""``k`` unit vectors equally spaced on a circle.

    Direction ``j`` is :math:`\cos(2\pi j/k)\, e_{d_0} + \sin(2\pi j/k)\, e_{d_1}` with
    :math:`(d_0, d_1)` = ``dims``.

    Parameters
    ----------
    k : int
        Number of directions (>= 2).
    dims : pair of int, default (0, 1)
        The coordinate plane of :math:`\mathbb{R}^n` that holds the circle.
    n : int, optional
        Ambient dimension; default ``max(dims) + 1`` (2 for the default ``dims``).

    Returns
    -------
    ndarray, shape (k, n)

    Raises
    ------
    ValueError
        ``k`` < 2, ``dims`` not two distinct coordinates in ``range(n)``.
    """
    k = check_positive_int(k, "k", minimum=2)
    try:
        d = [int(i) for i in dims]
    except (TypeError, ValueError):
        raise ValueError(f"dims: expected two coordinate indices, got {dims!r}") from None
    if len(d) != 2 or d[0] == d[1] or min(d) < 0:
        raise ValueError(f"dims: expected two distinct non-negative coordinate indices, got {dims!r}")
    n = max(d) + 1 if n is None else check_positive_int(n, "n", minimum=2)
    if max(d) >= n:
        raise ValueError(f"dims: coordinates {d} do not exist in R^{n} (n = {n})")
    t = 2.0 * np.pi * np.arange(k) / k
    out = np.zeros((k, n))
    out[:, d[0]] = np.cos(t)
    out[:, d[1]] = np.sin(t)
    out[np.abs(out) < 1e-15] = 0.0
    return out


def _halton_normal_directions(m: int, n: int, rng) -> np.ndarray:
    from scipy.stats import norm, qmc

    if rng is None:
        pts = qmc.Halton(d=n, scramble=False).random(m + 1)[1:]  # skip the all-zero point
    else:
        pts = qmc.Halton(d=n, scramble=True, seed=as_generator(rng)).random(m)
    pts = np.clip(pts, 1e-6, 1 - 1e-6)
    Z = norm.ppf(pts)
    nrm = np.linalg.norm(Z, axis=1, keepdims=True)
    Z = np.where(nrm > 1e-12, Z / np.maximum(nrm, 1e-300), np.eye(n)[0])
    return Z


def sphere_directions(n: int, k: int, rng=None, n_iter: int = 60) -> np.ndarray:
    r"""``k`` well-spread unit vectors in :math:`\mathbb{R}^n` (see the module docstring).

    Parameters
    ----------
    n : int
        Dimension (>= 1).
    k : int
        Number of directions, >= ``2n``. The first ``2n`` rows are
        :math:`e_1, -e_1, \ldots, e_n, -e_n`; the rest come in antipodal pairs (an odd
        remainder adds one extra unpaired direction).
    rng : numpy.random.Generator, int or None
        ``None`` (default): deterministic Halton start; otherwise a scrambled start.
    n_iter : int, default 60
        Riesz-energy repulsion steps.

    Returns
    -------
    ndarray, shape (k, n)
        Unit rows.

    Raises
    ------
    ValueError
        ``k < 2n``.
    """
    n = check_positive_int(n, "n")
    k = check_positive_int(k, "k")
    if k < 2 * n:
        raise ValueError(f"k: expected at least 2n = {2 * n} directions (the ±e_i), got {k}")
    fixed = np.zeros((2 * n, n))
    fixed[0::2] = np.eye(n)
    fixed[1::2] = -np.eye(n)
    rest = k - 2 * n
    if rest == 0:
        return fixed
    if n == 1:
        raise ValueError(f"k: in R^1 there are only 2 unit directions, got k = {k}")
    n_pairs = (rest + 1) // 2
    D = _halton_normal_directions(n_pairs, n, rng)
    n_iter = check_positive_int(n_iter, "n_iter", minimum=0)
    step = 0.5 / max(1.0, k ** (1.0 / max(n - 1, 1)))
    for _ in range(n_iter):
        allpts = np.vstack([fixed, D, -D])
        diff = D[:, None, :] - allpts[None, :, :]
        d2 = np.sum(diff * diff, axis=2)
        d2[d2 < 1e-14] = np.inf  # self (and exact duplicates)
        force = np.sum(diff / (d2 * d2)[:, :, None], axis=1)  # -grad of sum 1/d^2 (up to 2)
        force -= np.sum(force * D, axis=1, keepdims=True) * D  # tangential part
        fn = np.linalg.norm(force, axis=1, keepdims=True)
        move = step * force / np.maximum(fn.max(), 1e-300)
        D = D + move
        D /= np.linalg.norm(D, axis=1, keepdims=True)
    out = np.vstack([fixed, np.column_stack([D, -D]).reshape(-1, n)])[:k]
    return out
