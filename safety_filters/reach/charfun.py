"""Box probabilities from characteristic functions (Lévy inversion, §2.3.2, (3.6), (3.56)).

For a random vector x with characteristic function Ψ and a box [a, b] ⊂ R^d,

    P{x ∈ [a, b]} = (2π)^{-d} ∫_{R^d} Ψ(t) ∏_i (e^{-j t_i a_i} − e^{-j t_i b_i}) / (j t_i) dt,

the product being the Fourier transform of the box indicator (the sinc form (3.54)).
Coordinates where the box is unbounded are marginalised by setting t_i = 0 (Property P4).

The integral is evaluated with the trapezoid rule on a grid of step h_i and half-width T_i.
By Poisson summation the trapezoid rule computes the probability of the distribution
*periodised* with period 2π/h_i, so h_i is chosen from the mean and standard deviation so
that the periodic copies carry negligible mass; T is doubled until two successive values
agree, and that difference is reported as the error. It is an approximation with an error
estimate, not a bound.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["CharacteristicFunctionProbability", "box_probability_from_cf"]


@dataclass(frozen=True)
class CharacteristicFunctionProbability:
    probability: float
    error: float
    n_points: int


def _box_transform(t: np.ndarray, a: float, b: float) -> np.ndarray:
    """(e^{-j t a} − e^{-j t b}) / (j t), with the limit b − a at t = 0."""
    out = np.empty(t.shape, dtype=complex)
    small = np.abs(t) < 1e-12
    ts = t[~small]
    out[~small] = (np.exp(-1j * ts * a) - np.exp(-1j * ts * b)) / (1j * ts)
    out[small] = b - a
    return out


def box_probability_from_cf(
    cf,
    lower,
    upper,
    mean,
    std,
    *,
    accuracy: float = 1e-3,
    tail_sigmas: float = 12.0,
    max_points: int = 4_000_000,
) -> CharacteristicFunctionProbability:
    """P{lower ≤ x ≤ upper} from the characteristic function ``cf`` of x ∈ R^n.

    Parameters
    ----------
    cf : callable
        ``cf(t)`` for t of shape (k, n) returns Ψ(t), shape (k,), complex.
    lower, upper : (n,) arrays
        Box bounds; ±inf marks unbounded coordinates (marginalised). At most 3 bounded
        coordinates (the grid grows as points^d).
    mean, std : (n,) arrays
        Mean and standard deviation of x (used to place the grid).
    accuracy : float
        Target difference between successive refinements.
    """
    lower = np.asarray(lower, dtype=float)
    upper = np.asarray(upper, dtype=float)
    mean = np.asarray(mean, dtype=float)
    std = np.asarray(std, dtype=float)
    n = lower.size
    if upper.shape != (n,) or mean.shape != (n,) or std.shape != (n,):
        raise ValueError("lower, upper, mean, std: expected vectors of the same length")
    if np.any(lower > upper):
        raise ValueError("lower, upper: expected lower <= upper")
    bounded = np.flatnonzero(np.isfinite(lower) | np.isfinite(upper))
    if bounded.size == 0:
        return CharacteristicFunctionProbability(1.0, 0.0, 0)
    if bounded.size > 3:
        raise ValueError(
            f"lower, upper: at most 3 bounded coordinates are supported by the grid inversion, got {bounded.size}"
        )
    d = bounded.size
    a = lower[bounded].copy()
    b = upper[bounded].copy()
    mu = mean[bounded]
    sd = np.maximum(std[bounded], 1e-12)
    # one-sided boxes: cap the open side far in the tail (mass beyond is below the tail level)
    a = np.where(np.isfinite(a), a, mu - tail_sigmas * sd)
    b = np.where(np.isfinite(b), b, mu + tail_sigmas * sd)
    # period 2π/h must exceed the spread of x plus the box so periodic copies do not overlap
    half_span = np.maximum(np.abs(a - mu), np.abs(b - mu)) + tail_sigmas * sd
    h = 2 * np.pi / (2.0 * half_span + (b - a))
    centre = 0.5 * (a + b)

    def trapezoid(c):
        # half-width T_i = c / σ_i along each bounded axis
        axes = []
        for i in range(d):
            k = int(np.ceil(c / (sd[i] * h[i])))
            axes.append(np.arange(-k, k + 1) * h[i])
        grids = np.meshgrid(*axes, indexing="ij")
        pts = np.stack([g.ravel() for g in grids], axis=1)
        if pts.shape[0] > max_points:
            return None, pts.shape[0]
        t_full = np.zeros((pts.shape[0], n))
        t_full[:, bounded] = pts
        vals = np.asarray(cf(t_full), dtype=complex)
        for i in range(d):
            # shift to the box centre for a well-conditioned oscillation
            vals = vals * _box_transform(pts[:, i], a[i] - centre[i], b[i] - centre[i]) * np.exp(-1j * pts[:, i] * centre[i])
        p = float(np.real(np.sum(vals)) * np.prod(h) / (2 * np.pi) ** d)
        return p, pts.shape[0]

    # c = T σ: start where the CF of a Gaussian would have decayed
    c = 8.0
    prev, npts = trapezoid(c)
    if prev is None:
        raise ValueError("max_points: the inversion grid does not fit; increase max_points")
    err = np.inf
    while True:
        c *= 2.0
        cur, npts2 = trapezoid(c)
        if cur is None:
            break
        err = abs(cur - prev)
        prev, npts = cur, npts2
        if err <= accuracy:
            break
    return CharacteristicFunctionProbability(float(np.clip(prev, 0.0, 1.0)), float(err), int(npts))
