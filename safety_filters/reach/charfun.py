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

Reusable, batched integrators (added for the occupancy and target-capture computations of
§3.5–3.6, where one distribution is integrated over thousands of boxes):

- :class:`CFIntervalIntegrator` — 1-D. The trapezoid sum is rewritten as
  P{a ≤ x ≤ b} = G(b) − G(a) with

      G(x) = (h/2π)(x − X_0) − (h/π) Re Σ_{k=1}^{N} Ψ(kh) e^{−jkh(x − X_0)} / (jkh),

  which one FFT evaluates on a grid of 2N points covering one period; a query is then an
  interpolation (microseconds), and N is doubled until G_N and G_{N/2} agree.
- :class:`CFBoxIntegrator` — 2-D (non-separable) boxes, a stored grid of Ψ values and one
  matrix product per batch of boxes, with the half-grid difference as error estimate.

Both place the period 2π/h over a window [X_0, X_1] that holds all the mass but a tail
(``tail_sigmas`` standard deviations, intersected with the support): for a log-concave law
the mass outside is at most 2 e^{1 − tail_sigmas} (Lovász–Vempala), and boxes are clipped to
the window, so the periodic copies of any box miss the mass.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = [
    "CharacteristicFunctionProbability",
    "box_probability_from_cf",
    "CFIntervalIntegrator",
    "CFBoxIntegrator",
    "mass_window",
]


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


def _tail_level(sigmas: float) -> float:
    """Mass of a log-concave law beyond ``sigmas`` standard deviations on one coordinate
    (at most 2 e^{1 - t}, Lovász–Vempala)."""
    return float(min(1.0, 2.0 * math.exp(1.0 - sigmas)))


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
    log_concave: bool = False,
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
    max_points : int
        Largest grid (frequencies, all bounded coordinates together). The size of every grid
        is computed before it is allocated; when even the first one does not fit, a
        ``ValueError`` states the size and memory it would need.
    log_concave : bool
        The law is log-concave. Then a coordinate whose window ``mean ± t std`` lies inside
        its interval is marginalised (its mass outside is at most 2 e^{1 - t}, added to the
        error, with t chosen so that this is below accuracy / 10) and one whose window misses
        its interval gives probability ≈ 0; a deterministic coordinate (std 0) is always
        decided exactly. This keeps the grid small when one coordinate is far narrower than
        its box (the grid needs about (box width / std) points per coordinate).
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
    if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(std)) and np.all(std >= 0)):
        raise ValueError("mean, std: expected finite numbers (std >= 0)")
    decided, bounded, tail_err = _coordinates_for_the_grid(lower, upper, mean, std, accuracy, tail_sigmas,
                                                           log_concave)
    if decided is not None:
        return decided
    grid = _TrapezoidGrid(cf, n, bounded, lower, upper, mean, std, tail_sigmas, max_points)
    # c = T σ: start where the CF of a Gaussian would have decayed
    c = 8.0
    prev, npts = grid(c)
    if prev is None:
        raise ValueError(grid.too_large_message(npts))
    err = np.inf
    c_first = c
    while True:
        c *= 2.0
        cur, npts2 = grid(c)
        if cur is None:
            break
        err = abs(cur - prev)
        prev, npts = cur, npts2
        if err <= accuracy:
            break
    if not np.isfinite(err):  # not even one refinement fits: compare with a coarser grid
        coarse, _ = grid(c_first / 2.0)
        err = abs(prev - coarse)
    return CharacteristicFunctionProbability(float(np.clip(prev, 0.0, 1.0)), float(err + tail_err), int(npts))


def _coordinates_for_the_grid(lower, upper, mean, std, accuracy, tail_sigmas, log_concave):
    """``(decided, bounded, tail_err)``: the coordinates the grid must integrate over, after
    deciding the others — deterministic ones exactly; with a log-concave law, those whose
    window mean ± t·std is inside (marginalised, error ≤ the tail level each) or misses the
    interval. ``decided`` is the result when no grid is needed (else ``None``)."""
    n = lower.size
    bounded = np.isfinite(lower) | np.isfinite(upper)
    t_marg = max(tail_sigmas, 1.0 + math.log(20.0 * max(n, 1) / accuracy))
    half = np.where(std > 0, t_marg * std, 0.0) if log_concave else np.where(std > 0, np.inf, 0.0)
    with np.errstate(invalid="ignore"):
        inside = bounded & (mean - half >= lower) & (mean + half <= upper)
        outside = bounded & ((mean + half < lower) | (mean - half > upper))
    tail_err = _tail_level(t_marg) * float(np.count_nonzero(inside & (std > 0)))
    if np.any(outside):
        out_err = _tail_level(t_marg) if np.any(outside & (std > 0)) else 0.0
        return CharacteristicFunctionProbability(0.0, out_err, 0), None, 0.0
    bounded = np.flatnonzero(bounded & ~inside)
    if bounded.size == 0:
        return CharacteristicFunctionProbability(1.0, min(tail_err, 1.0), 0), bounded, tail_err
    if bounded.size > 3:
        raise ValueError(
            f"lower, upper: at most 3 bounded coordinates are supported by the grid inversion, got {bounded.size}"
        )
    return None, bounded, tail_err


class _TrapezoidGrid:
    """The trapezoid rule of the CF inversion over the bounded coordinates; ``grid(c)`` (the
    half-width T_i = c / σ_i per axis) returns ``(p, points)``, or ``(None, points)`` when the
    grid would exceed ``max_points`` (its size is computed before anything is allocated)."""

    def __init__(self, cf, n, bounded, lower, upper, mean, std, tail_sigmas, max_points):
        self.cf, self.n, self.bounded, self.max_points = cf, n, bounded, max_points
        self.d = d = bounded.size
        mu = mean[bounded]
        self.sd = sd = np.maximum(std[bounded], 1e-300)
        # one-sided boxes: cap the open side far in the tail (mass beyond is below the tail level)
        a = np.where(np.isfinite(lower[bounded]), lower[bounded], mu - tail_sigmas * sd)
        b = np.where(np.isfinite(upper[bounded]), upper[bounded], mu + tail_sigmas * sd)
        # period 2π/h must exceed the spread of x plus the box so periodic copies do not overlap
        half_span = np.maximum(np.abs(a - mu), np.abs(b - mu)) + tail_sigmas * sd
        self.h = 2 * np.pi / (2.0 * half_span + (b - a))
        self.a, self.b, self.centre = a, b, 0.5 * (a + b)
        self.bytes_per_point = 8 * (d + n) + 16 * 3 + 8 * d  # points, t_full, complex values, axes

    def size(self, c) -> float:
        return float(np.prod(2.0 * np.ceil(c / (self.sd * self.h)) + 1.0))

    def __call__(self, c):
        size = self.size(c)
        if size > self.max_points:
            return None, size
        d, h, a, b, centre = self.d, self.h, self.a, self.b, self.centre
        axes = [np.arange(-k, k + 1) * h[i] for i, k in enumerate(np.ceil(c / (self.sd * h)).astype(int))]
        pts = np.stack([g.ravel() for g in np.meshgrid(*axes, indexing="ij")], axis=1)
        t_full = np.zeros((pts.shape[0], self.n))
        t_full[:, self.bounded] = pts
        vals = np.asarray(self.cf(t_full), dtype=complex)
        for i in range(d):
            # shift to the box centre for a well-conditioned oscillation
            vals = vals * _box_transform(pts[:, i], a[i] - centre[i], b[i] - centre[i]) * np.exp(-1j * pts[:, i] * centre[i])
        return float(np.real(np.sum(vals)) * np.prod(h) / (2 * np.pi) ** d), pts.shape[0]

    def too_large_message(self, npts) -> str:
        return (f"max_points: the characteristic-function grid would need {npts:.3g} points "
                f"(about {npts * self.bytes_per_point / 2**30:.3g} GiB) for {self.d} bounded coordinates with "
                f"box widths {np.array2string(self.b - self.a, precision=3)} and standard deviations "
                f"{np.array2string(self.sd, precision=3)} (about width / std points each), more than "
                f"max_points = {self.max_points}; use method='monte-carlo' (or 'genz' for a Gaussian law)")


# --------------------------------------------------------------------------------------------
# reusable, batched integrators
# --------------------------------------------------------------------------------------------
def mass_window(mean, std, support_lower=None, support_upper=None, tail_sigmas: float = 40.0):
    """Window ``(X0, X1)`` per coordinate holding all mass but a tail: mean ± tail_sigmas·std
    intersected with the support bounds (for log-concave laws the mass outside is at most
    ``2 exp(1 - tail_sigmas)`` per coordinate)."""
    mean = np.atleast_1d(np.asarray(mean, dtype=float))
    std = np.maximum(np.atleast_1d(np.asarray(std, dtype=float)), 1e-300)
    lo = mean - tail_sigmas * std
    hi = mean + tail_sigmas * std
    if support_lower is not None:
        lo = np.maximum(lo, np.asarray(support_lower, dtype=float))
    if support_upper is not None:
        hi = np.minimum(hi, np.asarray(support_upper, dtype=float))
    return lo, hi


class CFIntervalIntegrator:
    r"""P{a ≤ x ≤ b} for a scalar x from its characteristic function, for many intervals.

    Parameters
    ----------
    cf : callable
        ``cf(t)`` with ``t`` of shape (k,) (real frequencies) → complex (k,).
    window : (float, float)
        ``(X0, X1)`` holding the mass (see :func:`mass_window`); intervals are clipped to it.
    accuracy : float
        Target truncation error of every query; the number N of frequencies is doubled
        (lazily, driven by the queries) until the estimate below meets it or N reaches
        ``2**max_log2``.
    min_log2, max_log2 : int
        First and largest N = 2**log2 (memory ~ 48 · 2N bytes).

    Attributes
    ----------
    error : float
        Largest error estimate of the last batch: |G_N − G_{N/2}| at both ends of each
        interval (the difference between the rule and its half-bandwidth version).
    n_points : int
        Current number N of frequencies.

    Notes
    -----
    The truncation error at a point x is the tail Σ_{k>N} Ψ(kh) e^{−jkhx}/(jkh): it is
    oscillatory (about N^{-2}) away from jumps of the density and only O(N^{-1}) at a jump
    (e.g. the support edge of one exponential), which is why the estimate is per query and
    the refinement lazy. Aliasing is excluded by the window (period = X1 − X0).
    """

    _MIN_GRID = 2**13

    def __init__(self, cf, window, *, accuracy: float = 1e-7, max_log2: int = 21, min_log2: int = 12):
        X0, X1 = float(window[0]), float(window[1])
        if not (np.isfinite(X0) and np.isfinite(X1) and X1 > X0):
            raise ValueError(f"window: expected finite X0 < X1, got {window!r}")
        self.X0, self.X1 = X0, X1
        self.accuracy = float(accuracy)
        self.period = (X1 - X0) * (1.0 + 1e-9)
        self.h = 2.0 * np.pi / self.period
        self._cf = cf
        self._max_n = 2 ** int(max_log2)
        N = 2 ** int(min_log2)
        self._psi = np.asarray(cf(self.h * np.arange(1, N + 1)), dtype=complex)
        self._set(N)
        self.error = np.nan

    def _set(self, N: int) -> None:
        M = max(2 * N, self._MIN_GRID)
        self.G = self._grid(N, M)
        self.G_half = self._grid(N // 2, M)
        self.x = self.X0 + np.arange(M) * (self.period / M)
        self._dx = self.period / M
        self.n_points = int(N)

    def _interp(self, G: np.ndarray, xq: np.ndarray) -> np.ndarray:
        """4-point Lagrange interpolation of G on the grid (error O(Δx⁴)); G(x + L) = G(x) + 1
        (the linear part gains (h/2π)L = 1 per period), which extends the grid at both ends."""
        M = G.size
        u = (xq - self.X0) / self._dx
        i = np.clip(np.floor(u).astype(np.int64), 0, M - 1)
        t = u - i
        def at(j):
            jj = np.mod(j, M)
            return G[jj] + np.floor_divide(j, M)
        g0, g1, g2, g3 = at(i - 1), at(i), at(i + 1), at(i + 2)
        return (-t * (t - 1) * (t - 2) / 6 * g0 + (t + 1) * (t - 1) * (t - 2) / 2 * g1
                - (t + 1) * t * (t - 2) / 2 * g2 + (t + 1) * t * (t - 1) / 6 * g3)

    def _grid(self, N: int, M: int) -> np.ndarray:
        h = self.h
        k = np.arange(1, N + 1)
        c = np.zeros(M, dtype=complex)
        c[1 : N + 1] = self._psi[:N] * np.exp(-1j * k * h * self.X0) / (1j * k * h)
        e = np.fft.fft(c)
        xm = np.arange(M) * (self.period / M)
        return (h / (2 * np.pi)) * xm - (h / np.pi) * np.real(e)

    def _refine(self) -> bool:
        N = self.n_points
        if N >= self._max_n:
            return False
        self._psi = np.concatenate(
            [self._psi, np.asarray(self._cf(self.h * np.arange(N + 1, 2 * N + 1)), dtype=complex)]
        )
        self._set(2 * N)
        return True

    def _eval(self, a, b):
        Ga, Gb = self._interp(self.G, a), self._interp(self.G, b)
        Ha, Hb = self._interp(self.G_half, a), self._interp(self.G_half, b)
        return Gb - Ga, np.abs(Ga - Ha) + np.abs(Gb - Hb)

    def probability(self, a, b, return_error: bool = False):
        """P{a ≤ x ≤ b}, elementwise over broadcast arrays (clipped to [0, 1]).

        Refines the frequency grid until every query's error estimate is ≤ ``accuracy``
        (or the largest grid is reached).
        """
        a = np.clip(np.asarray(a, dtype=float), self.X0, self.X1)
        b = np.clip(np.asarray(b, dtype=float), self.X0, self.X1)
        a, b = np.broadcast_arrays(a, b)
        live = b > a
        while True:
            p, err = self._eval(a, b)
            err = np.where(live, err, 0.0)
            if err.size == 0 or float(np.max(err)) <= self.accuracy or not self._refine():
                break
        self.error = float(np.max(err)) if err.size else 0.0
        p = np.clip(np.where(live, p, 0.0), 0.0, 1.0)
        return (p, err) if return_error else p

    cdf_difference = probability


class CFBoxIntegrator:
    r"""P{l ≤ x ≤ u} for x ∈ R^2 from its joint characteristic function, batched over boxes.

    The Ψ values on the trapezoid grid (step h_i = 2π/(X1_i − X0_i)) are computed once; a batch
    of K boxes costs one (K × n1) @ (n1 × n2) product. The grid half-width is doubled until
    the probe boxes (the window's centre boxes of width ``probe_width``) change by at most
    ``accuracy``; :attr:`error` is that change.

    Parameters
    ----------
    cf : callable
        ``cf(t)`` with t (k, 2) → complex (k,).
    window : ((X0_1, X0_2), (X1_1, X1_2))
        Mass window per coordinate (:func:`mass_window`).
    std : (2,) array
        Standard deviations (the starting half-width is 8/σ).
    """

    def __init__(self, cf, window, std, *, accuracy: float = 1e-5, probe_width=None, max_points: int = 4_000_000):
        X0 = np.asarray(window[0], dtype=float).reshape(-1)
        X1 = np.asarray(window[1], dtype=float).reshape(-1)
        if X0.shape != (2,) or X1.shape != (2,) or np.any(~(X1 > X0)):
            raise ValueError("window: expected two 2-vectors X0 < X1")
        self.X0, self.X1 = X0, X1
        L = (X1 - X0) * (1.0 + 1e-9)
        self.h = 2.0 * np.pi / L
        sd = np.maximum(np.asarray(std, dtype=float).reshape(-1), 1e-300)
        if probe_width is None:
            probe_width = sd
        pw = np.asarray(probe_width, dtype=float) * np.ones(2)
        mid = 0.5 * (X0 + X1)
        probes_lo = np.array([mid - pw, X0 + 0.25 * (X1 - X0) - pw])
        probes_hi = np.array([mid + pw, X0 + 0.25 * (X1 - X0) + pw])
        self._cf = cf
        c = 8.0
        prev = None
        err = np.inf
        while True:
            k = np.ceil(c / (sd * self.h)).astype(int)
            if (2 * k[0] + 1) * (k[1] + 1) > max_points:
                break
            self._build(k)
            cur = self.probability(probes_lo, probes_hi)
            if prev is not None:
                err = float(np.max(np.abs(cur - prev)))
                if err <= accuracy:
                    break
            prev = cur
            c *= 2.0
        if prev is None:
            raise ValueError("max_points: the inversion grid does not fit; increase max_points")
        self.error = err
        self.n_points = int(self._psi.size)

    def _build(self, k):
        h = self.h
        self.t1 = np.arange(-k[0], k[0] + 1) * h[0]
        self.t2 = np.arange(0, k[1] + 1) * h[1]
        T1, T2 = np.meshgrid(self.t1, self.t2, indexing="ij")
        vals = np.asarray(self._cf(np.column_stack([T1.ravel(), T2.ravel()])), dtype=complex)
        w2 = np.where(self.t2 == 0, 1.0, 2.0)  # Ψ(−t) = conj Ψ(t): fold t2 < 0 onto t2 > 0
        self._psi = vals.reshape(T1.shape) * w2[None, :]

    def probability(self, lower, upper) -> np.ndarray:
        """P{lower ≤ x ≤ upper} for boxes given as rows of (K, 2) arrays."""
        lo = np.clip(np.atleast_2d(np.asarray(lower, dtype=float)), self.X0, self.X1)
        hi = np.clip(np.atleast_2d(np.asarray(upper, dtype=float)), self.X0, self.X1)
        empty = np.any(hi <= lo, axis=1)
        g1 = _box_transform_batch(self.t1, lo[:, 0], hi[:, 0])  # (K, n1)
        g2 = _box_transform_batch(self.t2, lo[:, 1], hi[:, 1])  # (K, n2)
        p = np.real(np.sum((g1 @ self._psi) * g2, axis=1)) * np.prod(self.h) / (4 * np.pi**2)
        return np.where(empty, 0.0, np.clip(p, 0.0, 1.0))


def _box_transform_batch(t: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(e^{-j t a_k} − e^{-j t b_k}) / (j t) for every box k (rows) and frequency t (columns)."""
    t = t[None, :]
    a = a[:, None]
    b = b[:, None]
    small = np.abs(t) < 1e-300
    ts = np.where(small, 1.0, t)
    out = (np.exp(-1j * ts * a) - np.exp(-1j * ts * b)) / (1j * ts)
    return np.where(small, (b - a) + 0j, out)
