r"""Lagrangian (set-recursion) approximations of stochastic reach sets (§5.8.2; Gleason,
Vinod, Oishi, CDC 2017 / arXiv 1810.07118; SReachTools' ``lag-under`` / ``lag-over``).

Both methods replace the stochastic disturbance by a **bounded disturbance set** E with
:math:`\mathbb{P}\{w \in E\} \ge p` and run a robust backward recursion over the target tube
:math:`\mathcal{T}_0, \ldots, \mathcal{T}_N` of the system
:math:`x_{t+1} = A_t x_t + B_t u_t + F_t w_t`, :math:`u_t \in \mathcal{U}`.

**Under-approximation** (``lag_under``, :math:`p = \alpha^{1/N}`): :math:`R_N = \mathcal{T}_N`,

.. math::

    R_t = \mathcal{T}_t \cap A_t^{-1}\big((R_{t+1} \ominus F_t E) \oplus (-B_t\,\mathcal{U})\big),

the states from which some input keeps *every* disturbance in E inside :math:`R_{t+1}`. From
:math:`x_0 \in R_0` the robust feedback keeps the state in the tube whenever
:math:`w_0, \ldots, w_{N-1} \in E`, an event of probability :math:`\ge p^N = \alpha`, so
:math:`R_0 \subseteq \mathcal{L}_0^{\pi^*}(\alpha, \mathscr{T})`.

**Over-approximation** (``lag_over``, :math:`p = (1-\alpha)^{1/N}`, nudged up by a relative
1e-9 so that the inequality below is strict):

.. math::

    R_t = \mathcal{T}_t \cap A_t^{-1}\big((R_{t+1} \oplus (-F_t E)) \oplus (-B_t\,\mathcal{U})\big),

the states from which *some* disturbance in E and some input reach :math:`R_{t+1}`. From
:math:`x_0 \notin R_0` every policy fails for every disturbance sequence in :math:`E^N`, so
:math:`V_0^*(x_0) \le 1 - p^N < \alpha` and :math:`\mathcal{L}_0^{\pi^*}(\alpha) \subseteq R_0`.

Bounded disturbance sets (SReachTools' ``SReachSetLagBset``)
------------------------------------------------------------
* ``"ellipsoid"``: the χ² confidence ellipsoid :math:`\mathcal{E}(\mu,
  F^{-1}_{\chi^2_p}(p)\,\Sigma)` (probability exactly p).
* ``"polytope"``: :math:`E = \mu + \theta\,P` for a template P containing the origin in its
  interior (default: the box of half-widths :math:`\sqrt{\Sigma_{ii}}`), with the smallest θ (bisection, relative tolerance
  ``bisect_tol``) whose probability is certified :math:`\ge p`: exact products of normal
  cdf differences when P is an axis-aligned box and Σ is diagonal, otherwise the
  conservative Genz value ``gaussian_polytope_probability(...).lower``. (SReachTools scales
  the template about the origin; centring it at the mean is equivalent for zero-mean noise
  and tighter otherwise.) The returned θ is always the upper end of the bracket, whose
  probability was checked.

Set operations and why qhull
----------------------------
* :math:`R \ominus F E` (exact): :math:`\{x : a_i^T x \le b_i - h_{FE}(a_i)\}` with
  :math:`h_{FE}(a) = h_E(F^T a)` — closed form for an ellipsoid
  (:math:`a^T F \mu + \|(F^T a)^T Q^{1/2}\|`), vertex maxima for a polytope.
* :math:`S \oplus (-B\,\mathcal{U})` and :math:`R \oplus (-F E)` for a polytopic E (exact):
  the convex hull of the pairwise vertex sums (``Polytope.from_vertices``, i.e. qhull).
* :math:`R \oplus (-F E)` for an ellipsoid E: the sum is not a polytope, so the support
  function outer bound :math:`\{x : \ell^T x \le h_R(\ell) + h_{-FE}(\ell)\}` over the facet
  normals of R and spread ``directions`` is used — an *outer* bound of an
  over-approximation, so still an over-approximation.
* :math:`A_t^{-1}(S) = \{x : A_S A_t x \le b_S\}` (``Polytope.preimage``, exact), then
  :math:`\cap\, \mathcal{T}_t` and ``remove_redundancy`` (one LP per row) every step.

Vertex and facet enumeration goes through qhull (``scipy.spatial.HalfspaceIntersection`` and
``ConvexHull`` inside :class:`~sreach_gym.models.Polytope`) instead of pycddlib: scipy is
already a dependency, qhull is robust and fast in low dimension (a 4-D CWH step takes
milliseconds), and it keeps the install pure-wheel. Its cost grows like the number of
vertices of a Minkowski sum, which explodes with the dimension: beyond n ≈ 6 (the
dissertation reports the Lagrangian methods are practically limited to m <= 7) qhull becomes
slow, memory-hungry or fails on degenerate input. This module therefore refuses state
dimension > ``max_dim`` (default 6) with a ``ValueError`` naming ``problem`` and converts a
qhull failure into a ``RuntimeError`` that says which step failed, rather than returning a
wrong set.

Requirements: a Gaussian disturbance (mean, cov), bounded tube sets, a bounded input set and
invertible :math:`A_t` (as SReachTools; ``allow_singular=True`` lifts this, since the H-rep
preimage is exact for any :math:`A_t`). An empty intermediate set returns an empty polytope
with ``status="empty"`` (not an exception).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import List, Optional

import numpy as np

from sreach_gym.models.validation import as_generator, check_level
from sreach_gym.models.ellipsoid import Ellipsoid
from sreach_gym.models.polytope import Polytope

__all__ = ["lag_under", "lag_over", "LagrangianResult", "bounded_disturbance_set"]


@dataclass
class LagrangianResult:
    """Result of :func:`lag_under` / :func:`lag_over`.

    Attributes
    ----------
    polytope : Polytope
        The approximation of the α-level stochastic reach set (R_0); empty when the
        recursion emptied out.
    tube : list of Polytope
        The recursion sets R_0, ..., R_N (``None`` for the steps not reached when the
        recursion stopped on an empty set).
    bounded_set : Ellipsoid or Polytope
        The bounded disturbance set E (in the disturbance space).
    step_probability : float
        The probability p that E was built for.
    status : str
        ``"ok"``, or ``"empty"`` (with ``empty_at`` the step whose set was empty).
    empty_at : int or None
    method : str
        ``"lag-under"`` or ``"lag-over"``.
    solve_time : float
        Seconds.
    message : str
        Why the set is empty (which step, which operation, the disturbance set's
        probability); ``""`` when it is not.

    Unpacking ``P, tube = result`` gives the polytope and the tube (SReachTools' outputs).
    """

    polytope: Polytope
    tube: List[Optional[Polytope]]
    bounded_set: object
    step_probability: float
    status: str
    empty_at: Optional[int]
    method: str
    solve_time: float
    message: str = ""

    def __iter__(self):
        yield self.polytope
        yield self.tube

    @property
    def is_empty(self) -> bool:
        return self.status == "empty" or self.polytope.is_empty()


# -------------------------------------------------------------------------------------------
# validation
# -------------------------------------------------------------------------------------------
def _check_problem(problem, max_dim: int, allow_singular: bool):
    for attr in ("system", "tube", "horizon"):
        if not hasattr(problem, attr):
            raise TypeError(f"problem: expected a ReachProblem, got {type(problem).__name__}")
    sys_ = problem.system
    n, N = sys_.state_dim, problem.horizon
    if n > max_dim:
        raise ValueError(
            f"problem: Lagrangian methods need vertex/facet enumeration (qhull), limited here to "
            f"state dimension <= max_dim = {max_dim}; got n = {n} (use the ray-shooting methods)"
        )
    dist = sys_.disturbance
    if dist is None or not (hasattr(dist, "mean") and hasattr(dist, "cov")):
        raise ValueError("problem: Lagrangian methods need a disturbance with a mean and covariance (Gaussian)")
    if not getattr(dist, "is_gaussian", False):
        raise ValueError("problem: lag_under/lag_over support Gaussian disturbances only")
    for k, T in enumerate(problem.tube):
        if T.is_empty():
            raise ValueError(f"problem: tube set T_{k} is empty")
        if not T.is_bounded():
            raise ValueError(f"problem: tube set T_{k} is unbounded; Lagrangian methods need bounded tube sets")
    if sys_.input_dim and not sys_.input_set.is_bounded():
        raise ValueError("problem: the input set is unbounded")
    for t in range(N):
        A = sys_.state_matrix(t)
        if not allow_singular and np.linalg.cond(A) > 1e12:
            raise ValueError(
                f"problem: the state matrix A_{t} is singular (or nearly, cond = {np.linalg.cond(A):.3g}); "
                "the Lagrangian recursion as in SReachTools requires invertible A_t "
                "(pass allow_singular=True to use the exact H-representation preimage)"
            )
    return sys_


# -------------------------------------------------------------------------------------------
# bounded disturbance sets
# -------------------------------------------------------------------------------------------
def _box_of(P: Polytope):
    A = P.A
    if A.shape[0] == 0 or not np.all(np.sum(np.abs(A) > 1e-14, axis=1) == 1):
        return None
    return P.bounding_box()


def bounded_disturbance_set(disturbance, probability: float, method: str = "ellipsoid", template=None,
                            *, bisect_tol: float = 1e-3, genz_accuracy: float = 1e-3, rng=0):
    r"""A bounded set E with :math:`\mathbb{P}\{w \in E\} \ge` ``probability`` (SReachSetLagBset).

    Parameters
    ----------
    disturbance : Gaussian
    probability : float in [0, 1)
        ``0`` gives the point :math:`\{\mu\}`.
    method : {"ellipsoid", "polytope"}
    template : Polytope, optional
        For ``"polytope"``: a bounded template with the origin in its interior (default the
        box with half-widths the standard deviations :math:`\sqrt{\Sigma_{ii}}` — SReachTools'
        examples pass the unit box, which for anisotropic noise such as CWH's wastes the
        whole probability budget on the small coordinates). The result is
        :math:`\mu + \theta\,\mathrm{template}`.
    bisect_tol : float
        Relative bracket width at which the bisection on θ stops.
    genz_accuracy : float
        Accuracy passed to the Genz integrator (non-box template or correlated noise).
    rng : seed for the Genz integrator (fixed by default: reproducible sets).

    Returns
    -------
    Ellipsoid or Polytope
    """
    mu = np.asarray(disturbance.mean, dtype=float)
    S = np.asarray(disturbance.cov, dtype=float)
    p_dim = mu.shape[0]
    prob = float(probability)
    if not (0.0 <= prob < 1.0):
        raise ValueError(
            f"probability: a bounded set of a Gaussian has probability < 1; expected [0, 1), got {probability!r}"
        )
    if method == "ellipsoid":
        if prob == 0.0:
            return Ellipsoid(mu, np.zeros((p_dim, p_dim)))
        return Ellipsoid.from_chi2(mu, S, prob)
    if method != "polytope":
        raise ValueError(f"bounded_set: expected 'ellipsoid' or 'polytope', got {method!r}")
    if template is None:  # the standard-deviation box (the unit box, up to scale, for isotropic noise)
        sd = np.sqrt(np.maximum(np.diag(S), 0.0))
        sd = np.where(sd > 0, sd, max(1e-12, float(sd.max()) if sd.size else 1.0))
        template = Polytope.box(-sd, sd)
    if not isinstance(template, Polytope):
        raise TypeError(f"template: expected a Polytope, got {type(template).__name__}")
    if template.dim != p_dim:
        raise ValueError(f"template: expected a polytope in R^{p_dim} (the disturbance space), got dimension {template.dim}")
    if template.is_empty() or not template.is_bounded():
        raise ValueError("template: expected a non-empty bounded polytope")
    if not np.all(template.b > 1e-12):
        raise ValueError("template: the origin must lie in the interior of the template (all b > 0)")
    if prob == 0.0:
        return Polytope.from_vertices(mu[None, :])
    box = _box_of(template)
    diag = np.max(np.abs(S - np.diag(np.diag(S)))) <= 1e-14 * max(1.0, float(np.max(np.abs(S))))
    if box is not None and diag:
        from scipy.special import ndtr

        lo, hi = box
        sd = np.sqrt(np.diag(S))

        def prob_lower(theta):
            with np.errstate(divide="ignore", invalid="ignore"):
                up = np.where(sd > 0, ndtr(theta * hi / np.where(sd > 0, sd, 1.0)), 1.0)
                dn = np.where(sd > 0, ndtr(theta * lo / np.where(sd > 0, sd, 1.0)), 0.0)
            return float(np.prod(up - dn))
    else:
        from .genz import gaussian_polytope_probability

        G, h = template.A, template.b
        gen = as_generator(rng)

        def prob_lower(theta):
            res = gaussian_polytope_probability(G, theta * h, np.zeros(p_dim), S, accuracy=genz_accuracy, rng=gen)
            return float(res.lower)

    hi_t = 1.0
    for _ in range(200):
        if prob_lower(hi_t) >= prob:
            break
        hi_t *= 2.0
    else:  # pragma: no cover - needs a probability indistinguishable from 1
        raise ValueError(f"probability: no scaled template reaches probability {prob} (too close to 1)")
    lo_t = 0.0
    while hi_t - lo_t > bisect_tol * hi_t:
        mid = 0.5 * (lo_t + hi_t)
        if prob_lower(mid) >= prob:
            hi_t = mid
        else:
            lo_t = mid
    return template.scale(hi_t).translate(mu)


# -------------------------------------------------------------------------------------------
# set operations
# -------------------------------------------------------------------------------------------
def _support_mapped(E, F: np.ndarray, L: np.ndarray) -> np.ndarray:
    r""":math:`h_{FE}(\ell) = h_E(F^T \ell)` for the rows of L."""
    return np.asarray(E.support(L @ F), dtype=float).reshape(-1)


def _vertices_of_mapped(E: Polytope, M: np.ndarray) -> np.ndarray:
    return E.vertices() @ M.T


def _hull(V: np.ndarray, step: int) -> Polytope:
    """Convex hull of points as an irredundant H-rep (qhull), vertices cached.

    The points are first mapped affinely onto [-1, 1] per coordinate (the hull commutes
    with affine maps; CWH mixes km and km/s, and qhull's precision is absolute) and
    de-duplicated at 1e-7 there (clusters of near-identical vertices from degenerate
    half-space intersections; this moves the set by at most 1e-7 of its extent). Full-dimensional sets go through
    ``scipy.spatial.ConvexHull`` (facet equations de-duplicated over the triangulated
    facets, hence irredundant), retried with ``Q12`` (allow wide merges) on a precision
    error; lower-dimensional ones through ``Polytope.from_vertices`` on the extreme points.
    """
    from scipy.spatial import ConvexHull

    n = V.shape[1]
    try:
        lo, hi = V.min(axis=0), V.max(axis=0)
        c = 0.5 * (lo + hi)
        sc = 0.5 * (hi - lo)
        if V.shape[0] > n and n >= 2 and np.all(sc > 1e-12 * max(1.0, float(np.max(np.abs(V))))):
            Z = (V - c) / sc
            _, keep = np.unique(np.round(Z, 7), axis=0, return_index=True)
            keep = np.sort(keep)
            Z, V = Z[keep], V[keep]
            hull = None
            for opts in (None, "Q12", "QJ"):
                try:
                    hull = ConvexHull(Z) if opts is None else ConvexHull(Z, qhull_options=opts)
                    break
                except Exception:
                    continue
            if hull is not None:
                eq = hull.equations
                key = np.round(eq, 9)
                _, first = np.unique(key, axis=0, return_index=True)
                eq = eq[np.sort(first)]
                # a'^T (x - c)/sc <= -d  <=>  (a'/sc)^T x <= -d + (a'/sc)^T c
                A = eq[:, :-1] / sc
                b = -eq[:, -1] + A @ c
                nrm = np.linalg.norm(A, axis=1)
                P = Polytope(A / nrm[:, None], b / nrm, dim=n)
                W = np.array(V[np.sort(hull.vertices)], dtype=float)
                W.setflags(write=False)
                # the hull's own vertices: saves a half-space intersection later
                P._cache.update(vertices=W, empty=False, bounded=True)
                return P
            # all qhull attempts failed: fall through
        if V.shape[0] > 4 * n + 4:
            raise RuntimeError("qhull could not build the hull of a (nearly) lower-dimensional point set")
        return Polytope.from_vertices(V)
    except Exception as exc:  # qhull failure: explicit, never a silently wrong set
        raise RuntimeError(f"lagrangian: qhull failed at step t = {step}: {exc}") from exc


def _hull_of_sum(V1: np.ndarray, V2: np.ndarray, step: int) -> Polytope:
    """Exact Minkowski sum of two V-polytopes: the hull of the pairwise vertex sums."""
    n = V1.shape[1]
    return _hull((V1[:, None, :] + V2[None, :, :]).reshape(-1, n), step)


def _reduce(R: Polytope, under: bool, T: Polytope, D: np.ndarray, step: int) -> Polytope:
    r"""Sound complexity reduction of a recursion set (``max_vertices``).

    Under-approximation: the hull of the support maximisers of R in the directions D, a
    subset of R's vertices, hence *inside* R (still an inner set). Over-approximation: the
    support-function outer bound :math:`\{x : d^T x \le h_R(d)\} \cap \mathcal{T}_t`,
    which *contains* R (still an outer set). The directions are spread in coordinates
    scaled to R's bounding box.
    """
    V = R.vertices()
    # spread the directions in coordinates scaled to R's bounding box (CWH mixes km, km/s)
    sc = np.maximum(0.5 * (V.max(axis=0) - V.min(axis=0)), 1e-12)
    D = D / sc
    D = D / np.linalg.norm(D, axis=1, keepdims=True)
    S = D @ V.T
    if under:
        idx = np.unique(np.argmax(S, axis=1))
        return _hull(V[idx], step)
    outer = Polytope(D, S.max(axis=1), dim=V.shape[1]).intersect(T)
    return _hull(outer.vertices(), step)


def _empty_message(method: str, t: int, operation: str, bounded_set: str, p: float, N: int) -> str:
    """Why a Lagrangian recursion emptied out at step ``t``: the operation and the bounded set."""
    rule = "alpha^(1/N)" if method == "lag-under" else "(1 - alpha)^(1/N)"
    return (f"{method}: empty at step t = {t} of N = {N}: {operation} (E: {bounded_set} with "
            f"P{{w in E}} = {rule} = {p:.4f})")


def _input_vertices(sys_, t: int) -> np.ndarray:
    n = sys_.state_dim
    if sys_.input_dim == 0:
        return np.zeros((1, n))
    return -(sys_.input_set.vertices() @ sys_.input_matrix(t).T)


def _run(problem, alpha, under: bool, bounded_set, template, n_directions, allow_singular, max_dim,
         bisect_tol, genz_accuracy, rng, max_vertices=None):
    t0 = time.perf_counter()
    alpha = check_level(alpha, "alpha")
    if bounded_set not in ("ellipsoid", "polytope"):
        raise ValueError(f"bounded_set: expected 'ellipsoid' or 'polytope', got {bounded_set!r}")
    sys_ = _check_problem(problem, max_dim, allow_singular)
    n, N = sys_.state_dim, problem.horizon
    tube = list(problem.tube)
    method = "lag-under" if under else "lag-over"
    if under:
        p = alpha ** (1.0 / N)
    else:
        p = min((1.0 - alpha) ** (1.0 / N) * (1.0 + 1e-9) + (1e-12 if alpha == 1.0 else 0.0), 1.0 - 1e-15)
    if under and p >= 1.0:
        # alpha = 1: no bounded set of a Gaussian has probability 1, and L(1) is empty for a
        # bounded tube under unbounded noise.
        R = [None] * (N + 1)
        return LagrangianResult(Polytope.empty(n), R, None, p, "empty", N, method, time.perf_counter() - t0,
                                f"{method}: alpha = 1 needs a bounded disturbance set of probability 1, which a "
                                "Gaussian has not: the under-approximation is empty")
    E = bounded_disturbance_set(sys_.disturbance, p, bounded_set, template, bisect_tol=bisect_tol,
                                genz_accuracy=genz_accuracy, rng=rng)
    extra = None
    if not under:  # support directions (validated always, used with an ellipsoid E)
        from .directions import circle_directions, sphere_directions

        if n_directions is None:
            k = 32 if n == 2 else 2 ** n * 4 + 2 * n
            extra = circle_directions(k) if n == 2 else sphere_directions(n, k)
        elif np.ndim(n_directions) == 0:
            k = int(n_directions)
            if k < 2 * n:
                raise ValueError(f"directions: expected at least 2n = {2 * n} directions, got {n_directions!r}")
            extra = circle_directions(k) if n == 2 else sphere_directions(n, k)
        else:
            extra = np.asarray(n_directions, dtype=float)
            if extra.ndim != 2 or extra.shape[1] != n:
                raise ValueError(f"directions: expected an array of shape (k, {n}), got shape {extra.shape}")
            nrm = np.linalg.norm(extra, axis=1)
            if not np.all(np.isfinite(extra)) or np.any(nrm == 0):
                raise ValueError("directions: expected finite, non-zero direction vectors")
            extra = extra / nrm[:, None]

    red_dirs = None
    if max_vertices is not None:
        mv = int(max_vertices)
        if mv < 2 * n + 1:
            raise ValueError(f"max_vertices: expected an integer > 2n = {2 * n}, got {max_vertices!r}")
        from .directions import circle_directions, sphere_directions

        red_dirs = circle_directions(mv) if n == 2 else sphere_directions(n, mv)
    R: List[Optional[Polytope]] = [None] * (N + 1)
    R[N] = _hull(tube[N].vertices(), N)
    for t in range(N - 1, -1, -1):
        F = sys_.disturbance_matrix(t)
        A = sys_.state_matrix(t)
        Rn = R[t + 1]
        if under:
            # R ⊖ F E via support functions (exact)
            S = Polytope(Rn.A, Rn.b - _support_mapped(E, F, Rn.A), dim=n)
        elif bounded_set == "polytope":
            S = _hull_of_sum(Rn.vertices(), -_vertices_of_mapped(E, F), t)
        else:
            An = Rn.A / np.linalg.norm(Rn.A, axis=1, keepdims=True)
            L = np.vstack([An, extra])
            hR = np.max(L @ Rn.vertices().T, axis=1)  # exact support of the bounded R_{t+1}
            S = Polytope(L, hR + _support_mapped(E, -F, L), dim=n)
        if S.is_empty():
            what = (f"the Pontryagin difference R_{t + 1} - F_{t} E is empty: the disturbance set does not fit "
                    f"inside R_{t + 1}" if under else f"R_{t + 1} + (-F_{t} E) is empty")
            return LagrangianResult(Polytope.empty(n), R, E, p, "empty", t, method, time.perf_counter() - t0,
                                    _empty_message(method, t, what, bounded_set, p, N))
        S = _hull_of_sum(S.vertices(), _input_vertices(sys_, t), t)  # ⊕ (−B U), exact
        Rt = S.preimage(A).intersect(tube[t])
        if Rt.is_empty():
            what = (f"no state of T_{t} has an input that keeps x_{t + 1} in R_{t + 1} "
                    + ("for every w in E" if under else "for some w in E"))
            return LagrangianResult(Polytope.empty(n), R, E, p, "empty", t, method, time.perf_counter() - t0,
                                    _empty_message(method, t, what, bounded_set, p, N))
        R[t] = _hull(Rt.vertices(), t)  # irredundant H-rep + vertices for the next step
        if max_vertices is not None and R[t].vertices().shape[0] > max_vertices:
            R[t] = _reduce(R[t], under, tube[t], red_dirs, t)
    return LagrangianResult(R[0], R, E, p, "ok", None, method, time.perf_counter() - t0)


_COMMON_DOC = r"""
    Parameters
    ----------
    problem : ReachProblem
        Gaussian disturbance, bounded tube sets and input set, invertible :math:`A_t`,
        state dimension <= ``max_dim``.
    alpha : float in (0, 1]
        Probability threshold.
    bounded_set : {"ellipsoid", "polytope"}, default "ellipsoid"
        How the bounded disturbance set E is built (module docstring).
    template : Polytope, optional
        Template for ``bounded_set="polytope"`` (default the unit box in the disturbance
        space); must contain the origin in its interior.
    directions : int or array_like, shape (k, n), optional
        ``lag_over`` with an ellipsoid only: support directions (or their number) for the
        outer bound of :math:`R \oplus (-FE)`, used next to the facet normals of R (default
        32 equally spaced in 2-D, ``sphere_directions(n, 4 * 2**n + 2n)`` otherwise).
    allow_singular : bool, default False
        Accept singular :math:`A_t` (exact H-rep preimage) instead of raising.
    max_dim : int, default 6
        Largest state dimension attempted (qhull's practical limit).
    max_vertices : int, optional
        Sound complexity control (default ``None``: exact recursion). When a recursion set
        has more vertices, it is replaced by a simpler one in ``max_vertices`` spread
        directions: for ``lag_under`` the hull of its support maximisers (a subset of its
        vertices, so an inner set), for ``lag_over`` its support-function outer bound
        intersected with :math:`\mathcal{T}_t` (an outer set). The guarantee is kept; only
        tightness is traded for time.
    bisect_tol, genz_accuracy, rng
        Polytope template scaling (see :func:`bounded_disturbance_set`).

    Returns
    -------
    LagrangianResult
        ``.polytope`` (R_0), ``.tube`` (R_0..R_N), ``.bounded_set``, ``.status``.

    Raises
    ------
    ValueError
        ``alpha`` outside (0, 1]; ``bounded_set`` unknown; ``directions`` of the wrong
        dimension; ``max_vertices`` <= 2n; ``template`` of the wrong
        dimension or not containing 0; ``problem`` with empty/unbounded tube sets, singular
        :math:`A_t`, a non-Gaussian disturbance, or n > ``max_dim``.
    RuntimeError
        qhull failed (the failing step is named).
"""


def lag_under(problem, alpha, bounded_set: str = "ellipsoid", template=None, *, allow_singular: bool = False,
              max_dim: int = 6, max_vertices: Optional[int] = None, bisect_tol: float = 1e-3,
              genz_accuracy: float = 1e-3, rng=0) -> LagrangianResult:
    return _run(problem, alpha, True, bounded_set, template, None, allow_singular, max_dim, bisect_tol,
                genz_accuracy, rng, max_vertices)


def lag_over(problem, alpha, bounded_set: str = "ellipsoid", template=None, *, directions=None,
             allow_singular: bool = False, max_dim: int = 6, max_vertices: Optional[int] = None,
             bisect_tol: float = 1e-3, genz_accuracy: float = 1e-3, rng=0) -> LagrangianResult:
    return _run(problem, alpha, False, bounded_set, template, directions, allow_singular, max_dim, bisect_tol,
                genz_accuracy, rng, max_vertices)


lag_under.__doc__ = r"""Lagrangian under-approximation of :math:`\mathcal{L}_0^{\pi^*}(\alpha, \mathscr{T})`
    (SReachTools ``lag-under``, vfmethod): per-step probability :math:`\alpha^{1/N}`,
    :math:`R_t = \mathcal{T}_t \cap A_t^{-1}((R_{t+1} \ominus F_t E) \oplus (-B_t\mathcal{U}))`.

    The result is a guaranteed inner set: every :math:`x_0 \in R_0` has
    :math:`V_0^*(x_0) \ge \alpha`. ``alpha = 1`` returns the empty set (no bounded set
    carries all of a Gaussian's mass).
""" + _COMMON_DOC

lag_over.__doc__ = r"""Lagrangian over-approximation of :math:`\mathcal{L}_0^{\pi^*}(\alpha, \mathscr{T})`
    (SReachTools ``lag-over``, vfmethod): per-step probability :math:`(1-\alpha)^{1/N}`,
    :math:`R_t = \mathcal{T}_t \cap A_t^{-1}((R_{t+1} \oplus (-F_t E)) \oplus (-B_t\mathcal{U}))`.

    The result is a guaranteed outer set: :math:`V_0^*(x_0) < \alpha` outside it.
""" + _COMMON_DOC
