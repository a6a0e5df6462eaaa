r"""Probabilistic occupancy and α-probabilistic occupied (keep-out) sets (§3.5).

For a rigid-body obstacle (:class:`~sreach_gym.models.obstacle.RigidBodyObstacle`) with
position :math:`y_\tau` and (augmented) shape :math:`\mathcal{O}(0)`, the *probabilistic
occupancy function* is (3.12)–(3.18)

.. math::

    \phi(y; \tau) = \mathbb{P}\{y \in \mathcal{O}(y_\tau)\}
                 = \mathbb{P}\{y - y_\tau \in \mathcal{O}(0)\}              \quad (3.15)
                 = [\psi_{y_\tau} * 1_{\mathcal{O}(0)}](y),                   \quad (3.18)

and the *α-probabilistic occupied set* is :math:`\{y : \phi(y; \tau) \ge \alpha\}` (3.19),
convex and compact for log-concave disturbances and convex compact shapes (Theorem 3).

Evaluation of φ (vectorised over query points; ``method=``)
-----------------------------------------------------------
``"closed-form"``
    Gaussian position and an interval (1-D) or an axis-aligned box with independent
    coordinates: a product of :math:`\Phi` differences.
``"quadrature"``
    Gaussian position in the plane and any planar shape of the models (polygon, ellipse or
    ball, rounded polygon): with :math:`\Sigma = L L^\top` and :math:`z = L^{-1}(d - m)`,
    :math:`\phi = \int \varphi(z_1)\,[\Phi(u(z_1)) - \Phi(l(z_1))]\,dz_1` where
    :math:`[l, u]` is the exact slice of the whitened shape
    (:meth:`~sreach_gym.models.obstacle.ConvexShape.planar_pieces`). Composite
    Gauss–Legendre on the pieces (with a change of variables that removes the square-root
    behaviour at vertical tangents) gives about 12 digits; the gradient
    :math:`\nabla_y\phi = L^{-\top}\mathbb{E}[z\,1\{\cdot\}]` comes from the same nodes.
``"genz"``
    Gaussian position and a polytopic shape in any dimension: :math:`\phi(y) =
    \mathbb{P}\{H d \le k\}` with :math:`d \sim \mathcal{N}(y - \bar y, \Sigma)` by
    :mod:`safety_filters.reach.genz` (batched over query points; fixed QMC points when a
    smooth function is needed).
``"char-fn"``
    Non-Gaussian position and a box shape: Lévy inversion of the characteristic function
    (3.6) against the box's sinc transform (3.54) (:mod:`safety_filters.reach.charfun`),
    one 1-D FFT integrator per coordinate when the coordinates are independent.
``"monte-carlo"``
    Anything else: common random numbers with a Hoeffding error.

Occupied sets
-------------
``method="projection"`` (Alg. 3): external points on a sphere around the maximiser
(Prop. 3 when the law and the shape are centrally symmetric) are projected onto the level
set by (3.31); the convex hull of level-set points is the inner polytope (3.29) and their
supporting half-spaces the outer polytope (3.30). ``method="minkowski"`` (Alg. 4): the
Gaussian density level-set ellipsoid (3.35) at level α / m(O) Minkowski-added to the shape,
through support functions (3.38)–(3.40). Both are computed once at the origin and translated
by the mean online (Prop. 6, Remark 3): :class:`OccupiedSetPredictor`.

Guarantees
----------
The inner polytope is the hull of points at which φ ≥ α(1 + margin) + error of the
evaluator, and the outer polytope's facets are tangent to the level set at level
α(1 − margin) − error (by quasi-concavity, :math:`\nabla\phi(y_b)^\top (y - y_b) \ge 0` for
every y with :math:`\phi(y) \ge \phi(y_b)`), so inner ⊆ PrOccupySet(α) ⊆ outer whenever the
evaluator's error estimate holds; the tests check both with Monte Carlo. Alg. 4 is an
overapproximation by Prop. 7 (exactly, no numerics involved beyond the shape's volume).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import Dict, Optional, Sequence

import numpy as np
from scipy import optimize, special

from sreach_gym.models import Gaussian, Polytope
from sreach_gym.models.validation import as_generator, as_points, check_positive_int, check_probability
from sreach_gym.models.obstacle import ConvexShape, RigidBodyObstacle
from sreach_gym.models.random_vectors import (
    AffineRandomVector,
    IndependentConcatenation,
    RandomVector,
    _IndependentComponents,
)

from .charfun import CFBoxIntegrator, CFIntervalIntegrator, mass_window

__all__ = [
    "OCCUPANCY_METHODS",
    "OccupancyFunction",
    "occupancy",
    "OccupiedSet",
    "OccupiedSetPredictor",
    "occupied_set",
    "keep_out_sets",
    "default_directions",
    "planar_gaussian_probability",
]

OCCUPANCY_METHODS = ("auto", "closed-form", "quadrature", "genz", "char-fn", "monte-carlo")
SET_METHODS = ("projection", "minkowski")

_GL_N = 10
_GL_X, _GL_W = np.polynomial.legendre.leggauss(_GL_N)
_GL_X = 0.5 * (_GL_X + 1.0)  # nodes on [0, 1]
_GL_W = 0.5 * _GL_W
_CLIP = 9.0  # |z_1| > 9 carries less than 2.3e-19 of a standard normal


def _dphi(l, u):
    """Φ(u) − Φ(l) for l ≤ u without cancellation in the upper tail."""
    return np.where(l > 0, special.ndtr(-l) - special.ndtr(-u), special.ndtr(u) - special.ndtr(l))


def _npdf(x):
    return np.exp(-0.5 * x * x) / math.sqrt(2.0 * math.pi)


# --------------------------------------------------------------------------------------------
# planar Gaussian integration over an exact convex shape
# --------------------------------------------------------------------------------------------
def _piece_eval(piece, zeta):
    _, _, kind, prm = piece
    if kind == "line":
        x0, y0, slope = prm
        return y0 + slope * (zeta - x0)
    c1, c2, M11, M12, M22, sign = prm
    s = zeta - c1
    det = M11 * M22 - M12 * M12
    disc = np.maximum(M22 - det * s * s, 0.0)
    return c2 + (-M12 * s + sign * np.sqrt(disc)) / M22


class _PlanarGaussian:
    r"""P{d ∈ S} and its gradient for d ~ N(m, Σ) in the plane, batched over means m.

    See the module docstring ("quadrature"). The shape's slices in whitened coordinates are
    exact (segments and elliptic arcs); the integral over :math:`z_1 \in [-9, 9]` is split at
    every breakpoint of the two chains, each piece is subdivided so that the slope of the
    slice functions times the sub-interval length stays below one, and 10-point
    Gauss–Legendre is used on each sub-interval.
    """

    def __init__(self, shape: ConvexShape, cov: np.ndarray, *, max_sub: int = 64):
        cov = np.asarray(cov, dtype=float)
        L = np.linalg.cholesky(0.5 * (cov + cov.T))
        self.Linv = np.linalg.inv(L)
        Sz = shape.affine_map(self.Linv)
        pp = Sz.planar_pieces()
        up, lo = pp["upper"], pp["lower"]
        xs = np.array([p[0] for p in up + lo] + [p[1] for p in up + lo] + [pp["x_min"], pp["x_max"]])
        x_min, x_max = pp["x_min"], pp["x_max"]
        scale = max(1.0, x_max - x_min)
        xs = np.sort(xs[(xs >= x_min - 1e-12 * scale) & (xs <= x_max + 1e-12 * scale)])
        bps = [xs[0]]
        for x in xs[1:]:
            if x - bps[-1] > 1e-10 * scale:
                bps.append(x)
        bps[0], bps[-1] = x_min, x_max
        up_starts = np.array([p[0] for p in up])
        lo_starts = np.array([p[0] for p in lo])
        self.intervals = []
        for j in range(len(bps) - 1):
            xa, xb = float(bps[j]), float(bps[j + 1])
            mid = 0.5 * (xa + xb)
            iu = int(np.clip(np.searchsorted(up_starts, mid, side="right") - 1, 0, len(up) - 1))
            il = int(np.clip(np.searchsorted(lo_starts, mid, side="right") - 1, 0, len(lo) - 1))
            pu, pl = up[iu], lo[il]
            curved = pu[2] == "arc" or pl[2] == "arc"
            left = curved and j == 0
            right = curved and j == len(bps) - 2
            mode = "both" if (left and right) else "left" if left else "right" if right else "none"
            # resolution: the slice functions must vary by at most ~1 (in units of the standard
            # normal) per sub-interval of the mapped variable s, and the normal weight in ζ
            # by at most half its width; only min(length, 18) of the interval is integrated
            s = np.linspace(0.02, 0.98, 25)
            zeta, jac = self._map(mode, xa, xb, s)
            dz = 1e-7 * max(1.0, xb - xa)
            rate = 0.0
            for p in (pu, pl):
                if p[2] == "line":
                    d = np.full_like(zeta, abs(p[3][2]))
                else:
                    d = np.abs(_piece_eval(p, zeta + dz) - _piece_eval(p, zeta - dz)) / (2 * dz)
                rate = max(rate, float(np.max(d * jac)))
            frac = min(1.0, 2 * _CLIP / (xb - xa))
            n_sub = int(np.clip(np.ceil(max(2.0 * min(xb - xa, 2 * _CLIP), rate * frac)), 1, max_sub))
            if mode != "none":
                n_sub = max(n_sub, 4)
            self.intervals.append((xa, xb, mode, pu, pl, n_sub))

    @staticmethod
    def _map(mode, xa, xb, s):
        """ζ(s) and dζ/ds for the interval's change of variables."""
        ln = xb - xa
        if mode == "none":
            return xa + ln * s, np.full_like(s, ln)
        if mode == "left":
            return xa + ln * s * s, 2 * ln * s
        if mode == "right":
            return xb - ln * (1 - s) ** 2, 2 * ln * (1 - s)
        return xa + 0.5 * ln * (1 - np.cos(np.pi * s)), 0.5 * ln * np.pi * np.sin(np.pi * s)

    @staticmethod
    def _inv(mode, xa, xb, zeta):
        ln = xb - xa
        r = np.clip((zeta - xa) / ln, 0.0, 1.0)
        if mode == "none":
            return r
        if mode == "left":
            return np.sqrt(r)
        if mode == "right":
            return 1.0 - np.sqrt(1.0 - r)
        return np.arccos(1.0 - 2.0 * r) / np.pi

    def __call__(self, m: np.ndarray, grad: bool = False):
        W = np.asarray(m, dtype=float) @ self.Linv.T  # (K, 2)
        K = W.shape[0]
        val = np.zeros(K)
        g = np.zeros((K, 2)) if grad else None
        for xa, xb, mode, pu, pl, n_sub in self.intervals:
            lo = np.maximum(xa, W[:, 0] - _CLIP)
            hi = np.minimum(xb, W[:, 0] + _CLIP)
            ok = hi > lo
            if not np.any(ok):
                continue
            idx = np.flatnonzero(ok)
            w1, w2 = W[idx, 0:1], W[idx, 1:2]
            s_lo = self._inv(mode, xa, xb, lo[idx])[:, None]
            s_hi = self._inv(mode, xa, xb, hi[idx])[:, None]
            frac = (np.arange(n_sub)[:, None] + _GL_X[None, :]).ravel() / n_sub  # (n_sub·n_gl,)
            wts = np.tile(_GL_W, n_sub) / n_sub
            s = s_lo + (s_hi - s_lo) * frac[None, :]
            zeta, jac = self._map(mode, xa, xb, s)
            wq = (s_hi - s_lo) * wts[None, :] * jac
            z1 = zeta - w1
            u = _piece_eval(pu, zeta) - w2
            lw = _piece_eval(pl, zeta) - w2
            lw = np.minimum(lw, u)
            pz = _npdf(z1)
            f = pz * _dphi(lw, u)
            val[idx] += np.sum(wq * f, axis=1)
            if grad:
                g[idx, 0] += np.sum(wq * z1 * f, axis=1)
                g[idx, 1] += np.sum(wq * pz * (_npdf(lw) - _npdf(u)), axis=1)
        val = np.clip(val, 0.0, 1.0)
        if grad:
            return val, g @ self.Linv
        return val


def planar_gaussian_probability(shape, mean, cov, points=None, grad: bool = False):
    r"""P{x ∈ S} for x ~ N(mean, cov) in the plane and a convex shape S (exact quadrature).

    Parameters
    ----------
    shape : ConvexShape, Polytope, Ellipsoid or vertex array
    mean : array_like (2,) or (K, 2)
        One or many means.
    cov : (2, 2) positive definite
    grad : bool
        Also return the gradient with respect to the mean, (K, 2).
    """
    S = ConvexShape.from_spec(shape, dim=2)
    M, single = as_points(mean, "mean", 2)
    integ = _PlanarGaussian(S, np.asarray(cov, dtype=float))
    # P{x ∈ S} = P{d ∈ S} with d = x ~ N(mean, cov)
    out = integ(M, grad=grad)
    if grad:
        v, gr = out
        return (float(v[0]), gr[0]) if single else (v, gr)
    return float(out[0]) if single else out


# --------------------------------------------------------------------------------------------
# evaluators of φ at relative points m = y − E[y_τ]
# --------------------------------------------------------------------------------------------
def _independent_coordinates(rv: RandomVector) -> bool:
    """Whether the coordinates of ``rv`` are known to be mutually independent."""
    if isinstance(rv, Gaussian):
        C = rv.cov
        return bool(np.allclose(C, np.diag(np.diag(C)), rtol=0, atol=1e-14 * max(1.0, float(np.max(np.abs(C))))))
    if isinstance(rv, _IndependentComponents):
        return True
    if isinstance(rv, AffineRandomVector):
        base = rv.base
        if isinstance(base, _IndependentComponents) or (
            isinstance(base, IndependentConcatenation) and all(b.dim == 1 for b in base.blocks)
        ):
            # every base coordinate feeds at most one output coordinate
            return bool(np.all(np.count_nonzero(rv.F, axis=0) <= 1))
        if isinstance(base, Gaussian):
            return _independent_coordinates(Gaussian(rv.mean, rv.cov))
    return False


class _Evaluator:
    """φ at relative points ``m`` (K, q): returns ``(value, error)`` or with ``grad``,
    ``(value, error, gradient)``."""

    method = ""
    smooth = False  # deterministic and differentiable in m

    def __call__(self, m, grad=False):  # pragma: no cover - interface
        raise NotImplementedError


class _ClosedForm(_Evaluator):
    r"""Gaussian, box (or interval) shape, independent coordinates:
    :math:`\phi = \prod_i [\Phi((u_i - m_i)/\sigma_i) - \Phi((l_i - m_i)/\sigma_i)]`."""

    method = "closed-form"
    smooth = True

    def __init__(self, lower, upper, std):
        self.l, self.u, self.sd = np.asarray(lower), np.asarray(upper), np.asarray(std)

    def __call__(self, m, grad=False):
        a = (self.l[None, :] - m) / self.sd
        b = (self.u[None, :] - m) / self.sd
        f = np.maximum(_dphi(a, b), 0.0)
        val = np.prod(f, axis=1)
        err = np.zeros_like(val)
        if not grad:
            return val, err
        df = (_npdf(a) - _npdf(b)) / self.sd  # d f_i / d m_i
        G = np.empty_like(m)
        for i in range(m.shape[1]):
            G[:, i] = df[:, i] * np.prod(np.delete(f, i, axis=1), axis=1)
        return val, err, G


class _Quadrature(_Evaluator):
    method = "quadrature"
    smooth = True

    def __init__(self, shape, cov):
        self._integ = _PlanarGaussian(shape, cov)

    def __call__(self, m, grad=False):
        out = self._integ(m, grad=grad)
        if grad:
            return out[0], np.full(m.shape[0], 1e-12), out[1]
        return out, np.full(m.shape[0], 1e-12)


class _Genz(_Evaluator):
    r""":math:`\phi(m) = \mathbb{P}\{H d \le k\}`, :math:`d \sim \mathcal{N}(m, \Sigma)` (Genz QMC)."""

    method = "genz"

    def __init__(self, polytope: Polytope, cov, accuracy, rng, fixed_points: bool):
        from .genz import GaussianPolytopeIntegrator

        self._integ = GaussianPolytopeIntegrator(polytope.A, cov, h=polytope.b, rng=rng)
        self._acc = accuracy
        self._fixed = None
        if fixed_points:
            pilot = self._integ.probability(np.zeros(polytope.dim), accuracy=accuracy)
            n = max(int(pilot.n_points), 1024)
            self._fixed = self._integ.fixed_points(n, mean=np.zeros(polytope.dim))
            self.smooth = True

    def __call__(self, m, grad=False):
        if self._fixed is not None:
            if grad:
                res, g = self._fixed.value_and_grad(mean=m)
                return np.asarray(res.probability), np.asarray(res.error), np.asarray(g)
            res = self._fixed(mean=m)
            return np.asarray(res.probability), np.asarray(res.error)
        if grad:
            raise ValueError("genz: gradients need fixed QMC points (smooth=True)")
        res = self._integ.probability(mean=m, accuracy=self._acc)
        return np.atleast_1d(res.probability), np.atleast_1d(res.error)


def _single_component(rv: RandomVector):
    """``(family, params, scale, shift)`` when the scalar ``rv`` is ``shift + scale · b`` for one
    coordinate ``b`` of an exponential / uniform / Laplace vector, else ``None``."""
    from sreach_gym.models import Exponential, Laplace, Uniform

    if rv.dim != 1:
        return None
    if isinstance(rv, (Exponential, Uniform, Laplace)):
        base, f, c = rv, np.ones(1), 0.0
    elif isinstance(rv, AffineRandomVector) and isinstance(rv.base, (Exponential, Uniform, Laplace)):
        base, f, c = rv.base, rv.F[0], float(rv.c[0])
    else:
        return None
    nz = np.flatnonzero(f)
    if nz.size != 1:
        return None
    j = int(nz[0])
    if isinstance(base, Exponential):
        return "exponential", (float(base.rate[j]), float(base.loc[j])), float(f[j]), c
    if isinstance(base, Uniform):
        return "uniform", (float(base.lower[j]), float(base.upper[j])), float(f[j]), c
    return "laplace", (float(base.loc[j]), float(base.scale[j])), float(f[j]), c


class _ScalarCDF:
    """Exact P{a ≤ x ≤ b} for x = shift + scale · b_j (one exponential, uniform or Laplace
    coordinate). Used in place of the Lévy inversion when the density has jumps (a single
    exponential: the inversion converges only like N^{-1} at the jump)."""

    def __init__(self, spec):
        self.family, self.params, self.scale, self.shift = spec
        self.n_points = 0
        self.error = 0.0

    def _cdf(self, z):
        fam, p = self.family, self.params
        if fam == "exponential":
            lam, loc = p
            return -np.expm1(-lam * np.maximum(z - loc, 0.0))
        if fam == "uniform":
            lo, hi = p
            return np.clip((z - lo) / (hi - lo), 0.0, 1.0)
        loc, sc = p
        u = (z - loc) / sc
        return np.where(u < 0, 0.5 * np.exp(np.minimum(u, 0.0)), 1.0 - 0.5 * np.exp(-np.maximum(u, 0.0)))

    def probability(self, a, b, return_error=False):
        a, b = np.broadcast_arrays(np.asarray(a, dtype=float), np.asarray(b, dtype=float))
        za, zb = (a - self.shift) / self.scale, (b - self.shift) / self.scale
        if self.scale > 0:
            p = self._cdf(zb) - self._cdf(za)
        else:
            p = self._cdf(za) - self._cdf(zb)
        p = np.clip(np.where(b > a, p, 0.0), 0.0, 1.0)
        return (p, np.zeros_like(p)) if return_error else p


class _CharFn(_Evaluator):
    r"""Box shape :math:`[l, u]`, any law with a characteristic function:
    :math:`\phi(m) = \mathbb{P}\{\xi \in [m - u, m - l]\}` by Lévy inversion (3.54)–(3.56),
    one 1-D inversion per coordinate when they are independent (a coordinate that is a single
    scaled exponential / uniform / Laplace variable uses its exact CDF instead)."""

    method = "char-fn"
    smooth = True

    def __init__(self, xi: RandomVector, lower, upper, accuracy, tail_sigmas=40.0):
        self.l, self.u = np.asarray(lower, dtype=float), np.asarray(upper, dtype=float)
        q = xi.dim
        sd = xi.std
        self.sd = sd
        lo_s, hi_s = xi.support_bounds
        self.tail = 0.0
        if _independent_coordinates(xi):
            self.separable = True
            self._ints = []
            for i in range(q):
                xi_i = xi.marginal([i])
                single = _single_component(xi_i)
                if single is not None:  # one exponential / uniform / Laplace: exact CDF
                    self._ints.append(_ScalarCDF(single))
                    continue
                lo, hi = mass_window(xi_i.mean, xi_i.std, lo_s[i : i + 1], hi_s[i : i + 1], tail_sigmas)
                cf = (lambda r: (lambda t: r.characteristic_function(np.asarray(t)[:, None])))(xi_i)
                self._ints.append(CFIntervalIntegrator(cf, (lo[0], hi[0]), accuracy=accuracy / (2 * q)))
                self.tail += 2 * math.exp(1.0 - tail_sigmas)
        elif q == 2:
            self.separable = False
            lo, hi = mass_window(xi.mean, sd, lo_s, hi_s, tail_sigmas)
            self._box = CFBoxIntegrator(xi.characteristic_function, (lo, hi), sd, accuracy=accuracy,
                                        probe_width=0.5 * (self.u - self.l))
            self.tail = 4 * math.exp(1.0 - tail_sigmas)
        else:
            raise ValueError("char-fn: non-separable laws are supported in dimension <= 2")

    def _value(self, m):
        a = m - self.u[None, :]
        b = m - self.l[None, :]
        if self.separable:
            val = np.ones(m.shape[0])
            err = np.zeros(m.shape[0])
            for i, I in enumerate(self._ints):
                p, e = I.probability(a[:, i], b[:, i], return_error=True)
                val = val * p
                err = err + e
            return val, err + self.tail
        p = self._box.probability(a, b)
        return p, np.full(m.shape[0], self._box.error + self.tail)

    def __call__(self, m, grad=False):
        val, err = self._value(m)
        if not grad:
            return val, err
        K, q = m.shape
        G = np.empty((K, q))
        for i in range(q):
            e = np.zeros(q)
            e[i] = 1e-5 * self.sd[i]
            G[:, i] = (self._value(m + e)[0] - self._value(m - e)[0]) / (2 * e[i])
        return val, err, G


class _MonteCarlo(_Evaluator):
    r"""Common random numbers: :math:`\hat\phi(m) = \frac1n \sum_s 1\{m - \xi_s \in
    \mathcal{O}(0)\}`; error: the Hoeffding half-width at confidence 1 − 1e-6."""

    method = "monte-carlo"

    def __init__(self, xi: RandomVector, shape: ConvexShape, accuracy, rng, n_samples=None):
        if n_samples is None:
            n_samples = int(math.ceil(math.log(2.0 / 1e-6) / (2.0 * accuracy**2)))
        self.n = check_positive_int(n_samples, "mc_samples")
        self.xi = xi.sample(self.n, as_generator(rng))
        self.shape = shape
        self.half_width = math.sqrt(math.log(2.0 / 1e-6) / (2.0 * self.n))

    def __call__(self, m, grad=False):
        if grad:
            raise ValueError("monte-carlo: φ is piecewise constant; no gradient")
        K = m.shape[0]
        val = np.empty(K)
        chunk = max(1, 2_000_000 // self.n)
        for s in range(0, K, chunk):
            mm = m[s : s + chunk]
            D = (mm[:, None, :] - self.xi[None, :, :]).reshape(-1, m.shape[1])
            val[s : s + chunk] = self.shape.contains(D).reshape(mm.shape[0], self.n).mean(axis=1)
        return val, np.full(K, self.half_width)


def _is_singular(cov) -> bool:
    w = np.linalg.eigvalsh(cov)
    return bool(w[0] <= 1e-12 * max(float(w[-1]), 1e-300))


class OccupancyFunction:
    r"""The probabilistic occupancy function :math:`\phi(\cdot; \tau)` of one obstacle at one
    time, prepared once and evaluated many times (the offline part of Prop. 6).

    Everything is computed for the *centred* position :math:`\xi = y_\tau - \mathbb{E}[y_\tau]`,
    whose law does not depend on the obstacle's state; :meth:`__call__` shifts by the mean
    for the given state, :meth:`relative` evaluates :math:`\phi` at
    :math:`\mathbb{E}[y_\tau] + m`.

    Parameters
    ----------
    obstacle : RigidBodyObstacle
    tau : int
        Prediction time (≥ 1).
    method : {"auto", "closed-form", "quadrature", "genz", "char-fn", "monte-carlo"}
        See the module docstring. ``"auto"`` picks the most accurate available.
    accuracy : float
        Target error for the approximate methods (Genz, characteristic functions, Monte Carlo).
    smooth : bool
        Require a deterministic differentiable evaluator (Alg. 3 needs one): Genz then uses
        fixed QMC points; Monte Carlo is refused.
    rng : Generator, int or None
        Randomness for Genz / Monte Carlo.
    mc_samples : int, optional
        Monte Carlo sample size (default: Hoeffding size for ``accuracy`` at 1 − 1e-6).
    """

    def __init__(self, obstacle: RigidBodyObstacle, tau, *, method: str = "auto", accuracy: float = 1e-3,
                 smooth: bool = False, rng=None, mc_samples=None):
        if not isinstance(obstacle, RigidBodyObstacle):
            raise TypeError(f"obstacle: expected a RigidBodyObstacle, got {type(obstacle).__name__}")
        if method not in OCCUPANCY_METHODS:
            raise ValueError(f"method: expected one of {OCCUPANCY_METHODS}, got {method!r}")
        accuracy = check_probability(accuracy, "accuracy")
        self.obstacle = obstacle
        self.tau = obstacle._check_tau(tau)
        self.xi = obstacle.centred_position_distribution(self.tau)
        self.shape = obstacle.shape
        self.accuracy = accuracy
        self.dim = obstacle.position_dim
        self._ev = self._make(method, accuracy, smooth, rng, mc_samples)
        self.method = self._ev.method
        self.smooth = bool(self._ev.smooth)

    def _make(self, method, accuracy, smooth, rng, mc_samples) -> _Evaluator:
        shape, xi, q = self.shape, self.xi, self.dim
        gauss = isinstance(xi, Gaussian)
        box = shape.box_bounds()
        if gauss:
            cov = xi.cov
            singular = _is_singular(cov)
        if method == "auto":
            if gauss:
                interval = q == 1
                if interval or (box is not None and _independent_coordinates(xi) and not singular):
                    method = "closed-form"
                elif q == 2 and not singular:
                    method = "quadrature"
                elif shape.is_polytope():
                    method = "genz"
                else:
                    method = "monte-carlo"
            elif box is not None and (_independent_coordinates(xi) or q == 2):
                method = "char-fn"
            else:
                method = "monte-carlo"
        if method == "closed-form":
            if not gauss:
                raise ValueError("method: 'closed-form' needs a Gaussian position")
            if q == 1:
                I = np.eye(1)
                lo, hi = -shape.support(-I), shape.support(I)
            elif box is not None and _independent_coordinates(xi):
                lo, hi = box
            else:
                raise ValueError("method: 'closed-form' needs an interval or an axis-aligned box with independent coordinates")
            sd = np.sqrt(np.diag(cov))
            if np.any(sd <= 0):
                raise ValueError("method: 'closed-form' needs positive variances")
            return _ClosedForm(lo, hi, sd)
        if method == "quadrature":
            if not gauss or q != 2:
                raise ValueError("method: 'quadrature' needs a Gaussian position in the plane")
            if singular:
                raise ValueError("method: 'quadrature' needs a non-singular position covariance")
            return _Quadrature(shape, cov)
        if method == "genz":
            if not gauss:
                raise ValueError("method: 'genz' needs a Gaussian position")
            if not shape.is_polytope():
                raise ValueError("method: 'genz' needs a polytopic shape (use 'quadrature' or 'monte-carlo')")
            return _Genz(shape.as_polytope(), cov, min(accuracy, 1e-3), rng if rng is not None else 0, smooth)
        if method == "char-fn":
            if box is None:
                raise ValueError("method: 'char-fn' needs an axis-aligned box shape (3.54)")
            return _CharFn(xi, box[0], box[1], min(accuracy, 1e-6))
        if method == "monte-carlo":
            if smooth:
                raise ValueError(
                    "this computation needs a smooth occupancy function (Alg. 3 solves (3.31) "
                    "with gradients); Monte Carlo gives a piecewise-constant one. A Gaussian "
                    "position (any planar shape, polytopes in any dimension) or a box shape with "
                    "a characteristic function is required"
                )
            return _MonteCarlo(xi, shape, max(accuracy, 1e-3), rng, mc_samples)
        raise ValueError(f"method: unknown {method!r}")  # pragma: no cover

    # ------------------------------------------------------------------------------------
    def mean(self, x0=None, inputs=None) -> np.ndarray:
        """Mean position :math:`\\mathbb{E}[y_\\tau]` for the state ``x0`` (default: the obstacle's)."""
        return self.obstacle.position_mean(self.tau, x0, inputs)

    def relative(self, m, *, grad: bool = False, return_error: bool = False):
        r""":math:`\phi(\mathbb{E}[y_\tau] + m)` (Prop. 6: independent of the state).

        Returns the values ``(K,)`` (a float for one point); with ``return_error`` also the
        error estimates; with ``grad`` also the gradients ``(K, q)`` (smooth evaluators only).
        """
        M, single = as_points(m, "points", self.dim)
        out = self._ev(M, grad=grad)
        val, err = np.asarray(out[0], dtype=float), np.asarray(out[1], dtype=float)
        res = [val[0] if single else val]
        if return_error:
            res.append(err[0] if single else err)
        if grad:
            G = np.asarray(out[2], dtype=float)
            res.append(G[0] if single else G)
        if len(res) == 1:
            return float(res[0]) if single else res[0]
        return tuple(float(r) if (single and np.ndim(r) == 0) else r for r in res)

    def __call__(self, points, x0=None, inputs=None, *, grad: bool = False, return_error: bool = False):
        """:math:`\\phi(y; \\tau)` at ``points`` (``(q,)`` or ``(K, q)``) for the state ``x0``."""
        P, single = as_points(points, "points", self.dim)
        out = self.relative(P - self.mean(x0, inputs), grad=grad, return_error=return_error)
        if single:
            if isinstance(out, tuple):
                return tuple(r[0] if np.ndim(r) >= 1 else r for r in out)
            return float(out[0])
        return out

    def maximiser(self):
        r"""Relative maximiser :math:`\bar y_{\max} - \mathbb{E}[y_\tau]` of φ and the peak value.

        Prop. 3 (zero when the law and the shape are centrally symmetric); otherwise the
        log-concave maximisation (Prop. 2) from the mean.
        """
        q = self.dim
        if self.obstacle.is_symmetric():
            m = np.zeros(q)
            return m, float(self.relative(m))
        if not self.smooth:
            raise ValueError("maximiser: a non-symmetric case needs a smooth evaluator")

        def f(x):
            v, g = self.relative(x, grad=True)
            v = max(float(v), 1e-300)
            return -math.log(v), -np.asarray(g) / v

        # start from the best of a few points around the mean (the mode of a skewed law is
        # away from its mean)
        sd = np.sqrt(np.maximum(np.diag(self.xi.cov), 1e-300))
        grid = np.array(np.meshgrid(*[np.linspace(-2, 2, 9)] * q, indexing="ij")).reshape(q, -1).T * sd
        vals = np.asarray(self.relative(grid))
        x0 = grid[int(np.argmax(vals))]
        res = optimize.minimize(f, x0, jac=True, method="L-BFGS-B", options=dict(maxiter=200, gtol=1e-10, ftol=1e-14))
        m = np.asarray(res.x)
        return m, float(self.relative(m))


def occupancy(obstacle: RigidBodyObstacle, tau, points, *, x0=None, inputs=None, method: str = "auto",
              accuracy: float = 1e-3, rng=None, return_error: bool = False):
    r"""Probabilistic occupancy :math:`\phi(y; \tau)` (3.12)–(3.18) at the query points.

    Parameters
    ----------
    obstacle : RigidBodyObstacle
        Its shape should already be augmented by the robot's (:meth:`RigidBodyObstacle.augmented`).
    tau : int
        Prediction time (≥ 1).
    points : array_like, shape (q,) or (K, q)
    x0, inputs : optional
        Obstacle state / known inputs (default: the obstacle's).
    method : str
        ``"auto"`` (exact where possible) or one of :data:`OCCUPANCY_METHODS`.
    accuracy : float
        Target error of the approximate methods.
    return_error : bool
        Also return the error estimates (≈1e-12 for ``closed-form``/``quadrature``, 3 standard
        errors for ``genz``, truncation estimate plus tail for ``char-fn``, Hoeffding half-width
        at confidence 1 − 1e-6 for ``monte-carlo``).

    Returns
    -------
    float or ndarray (K,) — and the errors if requested.
    """
    phi = OccupancyFunction(obstacle, tau, method=method, accuracy=accuracy, rng=rng)
    return phi(points, x0, inputs, return_error=return_error)


# --------------------------------------------------------------------------------------------
# occupied sets: Alg. 3 (projection) and Alg. 4 (Minkowski sum), with the Prop. 6 split
# --------------------------------------------------------------------------------------------
def default_directions(dim: int, n: Optional[int] = None) -> np.ndarray:
    """Unit directions: ``n`` (default 32) equally spaced angles in the plane; ±1 on the line;
    the ``±e_i`` and ``(±e_i ± e_j)/√2`` in higher dimensions (or ``n`` random ones, seeded)."""
    dim = check_positive_int(dim, "dim")
    if dim == 1:
        return np.array([[1.0], [-1.0]])
    if dim == 2:
        k = 32 if n is None else check_positive_int(n, "n", minimum=3)
        a = 2 * np.pi * np.arange(k) / k
        return np.column_stack([np.cos(a), np.sin(a)])
    if n is not None:
        D = np.random.default_rng(0).standard_normal((check_positive_int(n, "n", minimum=dim + 1), dim))
        D = np.vstack([np.eye(dim), -np.eye(dim), D])
    else:
        rows = [s * e for e in np.eye(dim) for s in (1.0, -1.0)]
        for i in range(dim):
            for j in range(i + 1, dim):
                for si in (1.0, -1.0):
                    for sj in (1.0, -1.0):
                        v = np.zeros(dim)
                        v[i], v[j] = si, sj
                        rows.append(v)
        D = np.array(rows)
    return D / np.linalg.norm(D, axis=1, keepdims=True)


def _unit_directions(directions, dim) -> np.ndarray:
    if directions is None:
        return default_directions(dim)
    if isinstance(directions, (int, np.integer)) and not isinstance(directions, bool):
        return default_directions(dim, int(directions))
    D = np.asarray(directions, dtype=float)
    if D.ndim != 2 or D.shape[1] != dim:
        raise ValueError(f"directions: expected an array (K, {dim}) of directions, got shape {D.shape}")
    nrm = np.linalg.norm(D, axis=1)
    if np.any(nrm <= 0) or not np.all(np.isfinite(D)):
        raise ValueError("directions: expected non-zero finite rows")
    return D / nrm[:, None]


@dataclass(frozen=True)
class OccupiedSet:
    r"""Approximations of :math:`\mathrm{PrOccupySet}(\alpha; \tau)` (3.19).

    Attributes
    ----------
    alpha, tau, method
    outer : Polytope
        Overapproximation (Alg. 3: OvPrOccupySet, (3.30); Alg. 4: OvPrOccupySet⁺, (3.39)).
        :meth:`Polytope.empty` when the set is empty.
    inner : Polytope or None
        Underapproximation UnPrOccupySet (3.29) (projection only; possibly empty).
    center : ndarray (q,)
        Maximiser :math:`\bar y_{\max}` of φ (Prop. 3 or Prop. 2).
    peak : float
        :math:`\phi(\bar y_{\max})`.
    level_points : ndarray (K, q)
        Projection points :math:`P_{\mathcal{L}}(p_i)` of (3.31) on the level set φ = α
        (projection only; empty otherwise).
    inner_points, outer_points : ndarray
        Points at level α(1 + margin) (the inner polytope's vertices, φ ≥ α) and at level
        α(1 − margin) where the outer facets touch.
    normals : ndarray (K, q)
        Unit outward normals of the outer facets.
    ellipsoid : Ellipsoid or None
        Minkowski only: the density level set :math:`\mathcal{E}(\mu, Q(\alpha / m(\mathcal{O})))`
        of (3.35), (3.37).
    offset : ndarray (q,)
        The translation applied to the template computed at the origin (Prop. 6).
    solve_time : float
        Seconds spent computing the template (offline part).
    info : dict
    """

    alpha: float
    tau: int
    method: str
    outer: Polytope
    inner: Optional[Polytope]
    center: np.ndarray
    peak: float
    level_points: np.ndarray
    inner_points: np.ndarray
    outer_points: np.ndarray
    normals: np.ndarray
    ellipsoid: Optional[object] = None
    offset: np.ndarray = field(default_factory=lambda: np.zeros(0))
    solve_time: float = 0.0
    info: dict = field(default_factory=dict)

    @property
    def is_empty(self) -> bool:
        return bool(self.outer.is_empty())

    def translate(self, v) -> "OccupiedSet":
        """The set moved by ``v`` (Prop. 6: the online step, O(facets))."""
        v = np.asarray(v, dtype=float).reshape(-1)
        q = self.center.shape[0]
        if v.shape != (q,):
            raise ValueError(f"v: expected a vector of length {q}, got shape {v.shape}")

        def mv(P):
            if P is None or P.is_empty():
                return P
            return P.translate(v)

        ell = None if self.ellipsoid is None else self.ellipsoid.translate(v)
        off = (self.offset if self.offset.size else np.zeros(q)) + v
        return replace(
            self,
            outer=mv(self.outer),
            inner=mv(self.inner),
            center=self.center + v,
            level_points=self.level_points + v if self.level_points.size else self.level_points,
            inner_points=self.inner_points + v if self.inner_points.size else self.inner_points,
            outer_points=self.outer_points + v if self.outer_points.size else self.outer_points,
            ellipsoid=ell,
            offset=off,
        )

    def contains(self, points):
        """Membership in the outer (keep-out) polytope."""
        return self.outer.contains(points)


def _ray_levels(phi: OccupancyFunction, origin, D, level, t_guess=None, iters: int = 60):
    r"""For each unit direction d_i, the t_i > 0 with φ(origin + t_i d_i) = level (φ is
    non-increasing along rays from its maximiser, by quasi-concavity). Bisection on log φ,
    vectorised over rays."""
    K, q = D.shape
    log_level = math.log(level)

    def g(t):
        v = np.asarray(phi.relative(origin + t[:, None] * D))
        return np.log(np.maximum(v, 1e-300)) - log_level

    sd = float(np.sqrt(np.max(np.diag(np.atleast_2d(phi.xi.cov)))))
    scale = max(sd, phi.shape.bounding_radius(), 1e-12)
    hi = np.full(K, scale) if t_guess is None else np.maximum(np.asarray(t_guess, dtype=float), 1e-12 * scale)
    lo = np.zeros(K)
    for _ in range(200):
        gh = g(hi)
        up = gh >= 0
        if not np.any(up):
            break
        lo = np.where(up, hi, lo)
        hi = np.where(up, 2 * hi, hi)
    else:  # pragma: no cover - bounded sets (Prop. 5) always terminate
        raise RuntimeError("ray shooting: the level set looks unbounded")
    # shrink lo toward the crossing from below when a guess was given
    if t_guess is not None:
        t_lo = 0.5 * hi
        gl = g(t_lo)
        lo = np.where(gl >= 0, np.maximum(lo, t_lo), lo)
    for _ in range(iters):
        mid = 0.5 * (lo + hi)
        gm = g(mid)
        lo = np.where(gm >= 0, mid, lo)
        hi = np.where(gm >= 0, hi, mid)
        if np.all(hi - lo <= 1e-13 * np.maximum(hi, 1e-300)):
            break
    return lo, hi


def _empty_set(alpha, tau, method, q, center, peak, t0, info=None, inner=True) -> OccupiedSet:
    E = Polytope.empty(q)
    z = np.zeros((0, q))
    return OccupiedSet(alpha, tau, method, E, Polytope.empty(q) if inner else None, center, peak, z, z, z, z,
                       None, np.zeros(q), time.perf_counter() - t0, dict(info or {}, empty=True))


def _projection_template(phi: OccupancyFunction, alpha: float, directions, *, margin: float,
                         radius: Optional[float], tau: int) -> OccupiedSet:
    r"""Alg. 3 at the origin (relative coordinates)."""
    t0 = time.perf_counter()
    q = phi.dim
    center, peak = phi.maximiser()
    _, err_c = phi.relative(center, return_error=True)
    err = float(err_c)
    # levels that survive the evaluator's error: φ̂ ≥ a_in ⇒ φ ≥ α ; facets at φ̂ = a_out ≤ α
    # (Genz's error is 3 standard errors over 10 randomisations and is sometimes exceeded:
    # take three times it; the deterministic evaluators report ~1e-12)
    k_err = 3.0 if phi.method == "genz" else 2.0
    a_in = max(alpha * (1.0 + margin), alpha + k_err * err)
    a_out = min(alpha * (1.0 - margin), alpha - k_err * err)
    info = dict(margin=margin, level_inner=a_in, level_outer=a_out, evaluator=phi.method,
                prop3=phi.obstacle.is_symmetric())
    if peak <= alpha:  # (3.20b), Alg. 3 line 2
        return _empty_set(alpha, tau, "projection", q, center, peak, t0, info)
    if a_out <= 0:
        raise ValueError(
            f"alpha: {alpha} is within the evaluator's error ({err:.2e}) of 0; use a more accurate method"
        )
    D = _unit_directions(directions, q)
    lo, hi = _ray_levels(phi, center, D, alpha)
    rho = lo
    r = float(radius) if radius is not None else 4.0 * float(np.max(hi))
    if not np.isfinite(r) or r <= 0:
        raise ValueError(f"radius: expected a positive number, got {radius!r}")
    # external points on ∂Ball(ȳ_max, r) (Alg. 3 line 5), all outside the level set
    for _ in range(30):
        ext = center + r * D
        if np.all(np.asarray(phi.relative(ext)) < alpha):
            break
        r *= 2.0
    else:  # pragma: no cover
        raise RuntimeError("could not place the external points outside the level set")
    # projections (3.31): min ||y - p_i|| s.t. log φ(y) >= log α
    log_a = math.log(alpha)
    Y = np.empty_like(ext)
    n_fail = 0
    kkt = 0.0
    for i in range(D.shape[0]):
        p = ext[i]

        def obj(y, p=p):
            d = y - p
            return 0.5 * float(d @ d) / r, d / r

        def con(y):
            v = max(float(phi.relative(y)), 1e-300)
            return math.log(v) - log_a

        def con_jac(y):
            v, g = phi.relative(y, grad=True)
            return np.asarray(g) / max(float(v), 1e-300)

        y0 = center + rho[i] * D[i]
        try:
            res = optimize.minimize(
                obj, y0, jac=True, method="SLSQP",
                constraints=[{"type": "ineq", "fun": con, "jac": con_jac}],
                options=dict(maxiter=100, ftol=1e-12),
            )
            y = np.asarray(res.x)
            ok = bool(np.all(np.isfinite(y))) and abs(con(y)) < 1e-6
            if ok:
                # KKT of (3.31): p - y is parallel to ∇φ(y) (SLSQP may stop at its precision
                # limit with a "line search" message while already converged)
                gy = con_jac(y)
                d = p - y
                cos = -float(gy @ d) / max(np.linalg.norm(gy) * np.linalg.norm(d), 1e-300)
                ok = cos > 1.0 - 1e-6
                kkt = max(kkt, 1.0 - cos)
        except (ValueError, FloatingPointError):
            ok = False
        if not ok:
            n_fail += 1
            y = y0
        Y[i] = y
    # level-set points and the radial adjustment to the certified levels
    U = Y - center
    dist = np.linalg.norm(U, axis=1)
    if np.any(dist <= 0):
        raise RuntimeError("projection: a level-set point coincides with the maximiser")
    U = U / dist[:, None]
    t_out = _ray_levels(phi, center, U, a_out, t_guess=1.5 * dist)[1]
    P_out = center + t_out[:, None] * U
    _, G = phi.relative(P_out, grad=True)
    G = np.atleast_2d(G)
    gn = np.linalg.norm(G, axis=1)
    if np.any(gn <= 0):
        raise RuntimeError("projection: zero gradient of φ at a level-set point")
    N = -G / gn[:, None]  # outward normals (φ decreases outward)
    outer = Polytope(N, np.sum(N * P_out, axis=1), dim=q)
    if not outer.is_bounded():
        raise ValueError("directions: the outer polytope is unbounded; use directions that positively span R^q")
    if peak >= a_in:
        t_in = _ray_levels(phi, center, U, a_in, t_guess=dist)[0]
        P_in = center + t_in[:, None] * U
        try:
            inner = Polytope.from_vertices(P_in)
        except ValueError:
            inner = Polytope.empty(q)
    else:
        P_in = np.zeros((0, q))
        inner = Polytope.empty(q)
    info.update(radius=r, projection_failures=n_fail, kkt_residual=kkt, n_directions=D.shape[0])
    return OccupiedSet(alpha, tau, "projection", outer, inner, center, peak, Y, P_in, P_out, N, None,
                       np.zeros(q), time.perf_counter() - t0, info)


def _minkowski_template(obstacle: RigidBodyObstacle, phi: Optional[OccupancyFunction], alpha: float,
                        directions, tau: int) -> OccupiedSet:
    r"""Alg. 4 at the origin: (3.35)–(3.40)."""
    from sreach_gym.models import Ellipsoid

    t0 = time.perf_counter()
    q = obstacle.position_dim
    xi = obstacle.centred_position_distribution(tau)
    if not isinstance(xi, Gaussian):
        raise ValueError(
            "method: 'minkowski' (Alg. 4) needs a Gaussian position (closed-form density level "
            "sets (3.35)); use method='projection' for other laws"
        )
    Sigma = xi.cov
    sign, logdet = np.linalg.slogdet(2 * np.pi * Sigma)
    if sign <= 0 or _is_singular(Sigma):
        raise ValueError(
            "method: 'minkowski' needs a bounded density (Prop. 7): the position covariance is singular "
            f"at tau={tau}"
        )
    m_O = obstacle.shape.volume()
    kappa = alpha / m_O
    log_c = math.log(kappa) + 0.5 * logdet  # log(κ sqrt|2πΣ|)
    center = np.zeros(q)
    info = dict(kappa=kappa, shape_volume=m_O)
    peak = np.nan
    if phi is not None:
        center, peak = phi.maximiser()
        _, perr = phi.relative(center, return_error=True)
        if peak + float(perr) <= alpha:  # Alg. 4 line 2
            return _empty_set(alpha, tau, "minkowski", q, center, peak, t0, info, inner=False)
    if log_c >= 0:  # the density never reaches κ: PrOccupySet⁺ is empty (and so is PrOccupySet)
        return _empty_set(alpha, tau, "minkowski", q, center, peak, t0, info, inner=False)
    Q = -2.0 * log_c * Sigma
    D = _unit_directions(directions, q)
    if obstacle.shape.polytope is not None:
        P = obstacle.shape.polytope
        An = P.A / np.linalg.norm(P.A, axis=1, keepdims=True)
        D = np.vstack([D, An])
    b = np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", D, Q, D), 0.0)) + obstacle.shape.support(D)  # (3.38), (3.40)
    outer = Polytope(D, b, dim=q)
    z = np.zeros((0, q))
    ell = Ellipsoid(np.zeros(q), Q)
    info.update(n_directions=D.shape[0])
    return OccupiedSet(alpha, tau, "minkowski", outer, None, center, peak, z, z, z, D, ell, np.zeros(q),
                       time.perf_counter() - t0, info)


def _check_alpha(alpha) -> float:
    try:
        a = float(alpha)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"alpha: expected a number in (0, 1], got {alpha!r}") from exc
    if not (np.isfinite(a) and 0.0 < a <= 1.0):
        raise ValueError(f"alpha: expected a probability threshold in (0, 1], got {alpha!r}")
    return a


class OccupiedSetPredictor:
    r"""Keep-out sets of one obstacle for several prediction times, computed once at the
    origin and translated by the mean position online (Prop. 6, Remark 3).

    Parameters
    ----------
    obstacle : RigidBodyObstacle
        Shape already augmented by the robot's.
    alpha : float in (0, 1]
        Occupancy threshold.
    taus : int or sequence of int
        Prediction times (an int N means 1..N).
    method : {"minkowski", "projection"}
        Alg. 4 (outer only, Gaussian) or Alg. 3 (inner and outer).
    directions : array (K, q) or int, optional
        Facet directions (Alg. 4) / external-point directions (Alg. 3).
    margin : float
        Relative level margin of Alg. 3 (inner points at α(1 + margin), facets at α(1 − margin)).
    accuracy, rng : passed to :class:`OccupancyFunction`.

    Examples
    --------
    >>> pred = OccupiedSetPredictor(obstacle, 0.01, 13)        # offline
    >>> sets = pred.at(x_obs)                                  # online, each step
    >>> A, b = pred.halfspaces(x_obs)[5]                       # keep-out polytope at τ = 5
    """

    def __init__(self, obstacle: RigidBodyObstacle, alpha, taus, *, method: str = "minkowski", directions=None,
                 margin: float = 1e-6, accuracy: float = 1e-3, radius: Optional[float] = None, rng=None):
        if not isinstance(obstacle, RigidBodyObstacle):
            raise TypeError(f"obstacle: expected a RigidBodyObstacle, got {type(obstacle).__name__}")
        if method not in SET_METHODS:
            raise ValueError(f"method: expected 'projection' or 'minkowski', got {method!r}")
        alpha = _check_alpha(alpha)
        margin = float(margin)
        if not (0.0 <= margin < 1.0):
            raise ValueError(f"margin: expected a number in [0, 1), got {margin!r}")
        if isinstance(taus, (int, np.integer)) and not isinstance(taus, bool):
            taus = range(1, check_positive_int(taus, "taus") + 1)
        self.taus = tuple(obstacle._check_tau(t) for t in taus)
        if not self.taus:
            raise ValueError("taus: expected at least one prediction time")
        self.obstacle, self.alpha, self.method = obstacle, alpha, method
        self._templates: Dict[int, OccupiedSet] = {}
        self.functions: Dict[int, OccupancyFunction] = {}
        for tau in self.taus:
            if method == "projection":
                phi = OccupancyFunction(obstacle, tau, accuracy=accuracy, smooth=True, rng=rng)
                tpl = _projection_template(phi, alpha, directions, margin=margin, radius=radius, tau=tau)
            else:
                phi = None
                if isinstance(obstacle.centred_position_distribution(tau), Gaussian):
                    try:
                        phi = OccupancyFunction(obstacle, tau, accuracy=accuracy, rng=rng)
                    except ValueError:
                        phi = None
                tpl = _minkowski_template(obstacle, phi, alpha, directions, tau)
            self.functions[tau] = phi
            self._templates[tau] = tpl

    def template(self, tau) -> OccupiedSet:
        """The set at the origin (relative to the mean position) for ``tau``."""
        return self._templates[int(tau)]

    @property
    def offline_time(self) -> float:
        return float(sum(t.solve_time for t in self._templates.values()))

    def at(self, x0=None, inputs=None, tau=None):
        """Online: the sets for the state ``x0`` (dict τ → :class:`OccupiedSet`, or one set
        when ``tau`` is given)."""
        if tau is not None:
            tau = int(tau)
            return self._templates[tau].translate(self.obstacle.position_mean(tau, x0, inputs))
        return {t: tpl.translate(self.obstacle.position_mean(t, x0, inputs)) for t, tpl in self._templates.items()}

    def halfspaces(self, x0=None, inputs=None) -> Dict[int, tuple]:
        r"""Online, without building polytopes: τ → ``(A, b)`` of the outer polytope
        :math:`\{y : A y \le b\}` (``b = b_0 + A \bar y_\tau``); empty sets give
        ``A = 0, b = -1``."""
        out = {}
        for t, tpl in self._templates.items():
            A, b0 = tpl.outer.A, tpl.outer.b
            out[t] = (A, b0 + A @ self.obstacle.position_mean(t, x0, inputs))
        return out


def occupied_set(obstacle: RigidBodyObstacle, alpha, tau, *, method: str = "projection", directions=None,
                 x0=None, inputs=None, margin: float = 1e-6, accuracy: float = 1e-3,
                 radius: Optional[float] = None, rng=None) -> OccupiedSet:
    r"""Polytopic approximations of the α-probabilistic occupied set (3.19) at time ``tau``.

    Parameters
    ----------
    obstacle : RigidBodyObstacle
    alpha : float in (0, 1]
    tau : int ≥ 1
    method : {"projection", "minkowski"}
        ``"projection"`` — Alg. 3: inner and outer polytopes (``.inner``, ``.outer``);
        ``"minkowski"`` — Alg. 4: the outer polytope (``.outer``) of the Gaussian density
        level set ⊕ shape.
    directions : (K, q) array or int, optional
        Directions of the external points (Alg. 3) / of the facets (Alg. 4); default 32 in
        the plane.
    x0, inputs : optional
        Obstacle state / known inputs (the set is computed at the origin and translated,
        Prop. 6).
    margin : float
        Alg. 3 level margin (relative).
    radius : float, optional
        Alg. 3 bounding radius r (default: 4 × the largest ray-shooting distance).

    Returns
    -------
    OccupiedSet
    """
    pred = OccupiedSetPredictor(obstacle, alpha, [tau], method=method, directions=directions, margin=margin,
                                accuracy=accuracy, radius=radius, rng=rng)
    return pred.at(x0, inputs, tau=tau)


def keep_out_sets(obstacles: Sequence[RigidBodyObstacle], alpha, taus, *, method: str = "minkowski",
                  directions=None, **kwargs) -> Dict[int, list]:
    r"""Keep-out sets of several obstacles with the Boole split (3.62): each obstacle gets
    :math:`\alpha / N_{obs}`, so avoiding every outer polytope at time τ keeps the
    probability of occupying the robot's position below α (union bound over (3.59)).

    Returns a dict τ → list of :class:`OccupiedSet` (one per obstacle, at its current state).
    """
    obstacles = list(obstacles)
    if not obstacles:
        raise ValueError("obstacles: expected at least one obstacle")
    a = _check_alpha(alpha) / len(obstacles)
    preds = [OccupiedSetPredictor(o, a, taus, method=method, directions=directions, **kwargs) for o in obstacles]
    out: Dict[int, list] = {}
    for p in preds:
        for t, s in p.at().items():
            out.setdefault(t, []).append(s)
    return out
