r"""Chance constraints for Gaussian reach problems — the one place where they are assembled.

Every chance-constrained method (chance-open (5.15), chance-affine (5.8)/(5.11),
chance-affine-uni, the chance-open ray shooting of Alg. 6 and the shields) enforces the tube
``G X ≤ h`` (times 1..N, L rows) row by row with risk allocation and Boole's inequality (5.7):

.. math::

    \mathbb P\{X \notin \mathscr T\} \le \sum_{i=1}^{L} \mathbb P\{g_i^\top X > h_i\}
    = \sum_{i=1}^{L} \Big(1 - \Phi\big((h_i - g_i^\top \mu_X)/\sigma_i\big)\Big),
    \qquad \sigma_i = \lVert C_X^\top g_i \rVert_2,

where :math:`C_X` is a factor of the covariance of X (``C_X C_X^T = cov X``). A row is
enforced with risk :math:`\delta_i` by :math:`g_i^\top\mu_X + \sigma_i\,\Phi^{-1}(1-\delta_i)
\le h_i`; the quantile is replaced by the piecewise-affine over-approximation
:math:`\ell^+_\Phi \ge \Phi^{-1}(1-\cdot)` of Alg. 5 ((5.2)–(5.5)), so the constraint becomes
linear (open loop) or a difference of convex functions (feedback).

Contents
--------
:func:`quantile`, :func:`pwa_quantile` / :class:`PWAQuantile`
    Φ⁻¹(1−δ) and its PWA over-approximation (Alg. 5).
:func:`chance_data` / :class:`ChanceData`
    The per-problem constants (lifted matrices times G, the factor of cov W, open-loop
    standard deviations), built once and cached per problem.
:func:`gaussian_tail`, :func:`pwa_risk`, :func:`boole_risk` / :class:`BooleRisk`
    Exact per-row Gaussian tails and the exact Boole risk of an open-loop or affine plan
    (the function a shield calls every step), and the a-posteriori PWA-consistent risk
    allocation that turns a solver's output into a rigorous certificate.
:class:`ChanceOpenLP`
    A sparse LP "builder" for (5.15) in which x0 (and an optional risk budget) enters only
    right-hand sides; x0 may also be made a decision variable (set methods, Alg. 6).

Improvements over SReachTools
-----------------------------
* The covariance factor is a proper PSD square root (the eigen-factor of the disturbance,
  ``Gaussian.sqrt_cov``, lifted block-diagonally), never SReachTools' element-wise ``sqrt``
  fallback (reference §4 bug 2). Rows with σ_i = 0 are deterministic: risk 0 or 1.
* Φ⁻¹(1−δ) is evaluated as −Φ⁻¹(δ) (no cancellation in 1 − δ for small δ), and the PWA
  intercepts carry a 1e-12 safety margin against round-off, so ℓ⁺ ≥ Φ⁻¹(1−·) holds in floating
  point too.
* Certificates are recomputed *a posteriori* from the returned controller (:func:`pwa_risk`):
  a solver's tolerance can never make the reported bound larger than the PWA bound of the
  controller that is actually returned.
"""

from __future__ import annotations

import functools
import math
import threading
import weakref
from dataclasses import dataclass
from typing import Optional

import numpy as np
import scipy.sparse as sp
from scipy.special import ndtr, ndtri

from sreach_gym.models.highs import highs_model
from sreach_gym.models.highs import new_highs as _new_highs

__all__ = [
    "quantile",
    "quantile_hessian",
    "PWAQuantile",
    "pwa_quantile",
    "ChanceData",
    "chance_data",
    "gaussian_tail",
    "pwa_risk",
    "BooleRisk",
    "boole_risk",
    "affine_moments",
    "ChanceOpenLP",
    "new_highs",
    "DETERMINISTIC_MARGIN",
    "INPUT_TOL",
]

#: Deterministic tube rows (σ_i = 0) are tightened by ``DETERMINISTIC_MARGIN * (1 + |h_i|)``
#: in the LPs, so that a solver's feasibility tolerance cannot leave them violated (a violated
#: deterministic row has risk 1).
DETERMINISTIC_MARGIN = 1e-9

#: Tolerance on deterministic *input* rows when counting input violations (the same 1e-9 the
#: simulator uses for ``input_violation``). Input rows never affect the tube directly.
INPUT_TOL = 1e-9

#: Absolute safety margin added to every PWA intercept (ℓ⁺ stays above Φ⁻¹(1−·) in floats).
_PWA_MARGIN = 1e-12


# ============================================================================================
# Φ⁻¹(1 − δ) and its piecewise-affine over-approximation (Alg. 5)
# ============================================================================================
def quantile(delta):
    r"""Φ⁻¹(1 − δ), computed as −Φ⁻¹(δ) (exact symmetry; no cancellation for small δ)."""
    return -ndtri(np.asarray(delta, dtype=float))


def quantile_hessian(delta):
    r"""Second derivative of δ ↦ Φ⁻¹(1 − δ): :math:`2\pi\,y\,e^{y^2}`, y = Φ⁻¹(1 − δ).

    It is positive and decreasing on (0, 0.5] (so Φ⁻¹(1 − δ) is convex there), which is what
    makes the left knot the maximiser in the error bound (5.5). (SReachTools writes the same
    function as 2√2 π erfcinv(2δ) exp(2 erfcinv(2δ)²).)
    """
    y = quantile(delta)
    return 2.0 * math.pi * y * np.exp(y * y)


@dataclass(frozen=True)
class PWAQuantile:
    r"""ℓ⁺(δ) = max_j (m_j δ + c_j) ≥ Φ⁻¹(1 − δ) on [δ_lb, max_delta] with error ≤ accuracy (5.3).

    Attributes
    ----------
    slopes, intercepts : (N_Φ,) arrays
        m_j < 0 and c_j of the chords (intercepts include a 1e-12 safety margin).
    knots : (N_Φ + 1,) array
        δ_lb = z_0 < z_1 < ... < z_{N_Φ} = max_delta.
    accuracy, delta_lb, max_delta : float
    """

    slopes: np.ndarray
    intercepts: np.ndarray
    knots: np.ndarray
    accuracy: float
    delta_lb: float
    max_delta: float

    @property
    def n_pieces(self) -> int:
        return int(self.slopes.size)

    def __call__(self, delta):
        """ℓ⁺(δ) (vectorised; meaningful on [δ_lb, max_delta])."""
        d = np.asarray(delta, dtype=float)
        val = np.max(np.multiply.outer(d, self.slopes) + self.intercepts, axis=-1)
        return float(val) if np.ndim(val) == 0 else val

    def inverse(self, z):
        r"""Smallest δ ∈ [δ_lb, max_delta] with ℓ⁺(δ) ≤ z; ``inf`` where there is none.

        Because ℓ⁺ is convex and decreasing, ℓ⁺(δ) ≤ z ⇔ δ ≥ (c_j − z)/(−m_j) for every j.
        Any δ returned satisfies Φ⁻¹(1 − δ) ≤ ℓ⁺(δ) ≤ z, i.e. 1 − Φ(z) ≤ δ: it is a valid
        upper bound on the tail of a standardised margin z.
        """
        z = np.asarray(z, dtype=float)
        # need_j = (c_j − z) / (−m_j): the smallest δ satisfying piece j
        need = np.max((self.intercepts - z[..., None]) / (-self.slopes), axis=-1)
        delta = np.maximum(need, self.delta_lb)
        # tiny tolerance for round-off at the right end of the domain
        ok = delta <= self.max_delta * (1.0 + 1e-12)
        delta = np.where(ok, np.minimum(delta, self.max_delta), np.inf)
        return float(delta) if np.ndim(delta) == 0 else delta


@functools.lru_cache(maxsize=64)
def _pwa_cached(accuracy: float, n_rows: int, max_delta: float) -> PWAQuantile:
    delta_lb = max(accuracy / n_rows / 10.0, 1e-8)
    if not delta_lb < max_delta:
        raise ValueError(
            f"max_delta: expected a value above the domain lower bound {delta_lb:.3g}, got {max_delta!r}"
        )
    knots = [delta_lb]
    # Alg. 5: h = min(sqrt(8 η / ∇²Φ⁻¹(1 − z_j)), max_delta − z_j)              (5.5)
    while knots[-1] < max_delta:
        zj = knots[-1]
        h = math.sqrt(8.0 * accuracy / float(quantile_hessian(zj)))
        nxt = zj + h
        if nxt >= max_delta or max_delta - nxt <= 1e-15:
            nxt = max_delta
        knots.append(nxt)
    z = np.array(knots)
    f = quantile(z)
    slopes = np.diff(f) / np.diff(z)
    intercepts = f[:-1] - slopes * z[:-1] + _PWA_MARGIN
    for arr in (slopes, intercepts, z):
        arr.setflags(write=False)
    return PWAQuantile(slopes, intercepts, z, float(accuracy), float(delta_lb), float(max_delta))


def pwa_quantile(accuracy: float = 1e-3, n_rows: int = 1, max_delta: float = 0.5) -> PWAQuantile:
    r"""Piecewise-affine over-approximation of Φ⁻¹(1 − δ) (Alg. 5, sreachtools.md §3.1).

    Parameters
    ----------
    accuracy : float
        Maximum over-approximation error η > 0 (5.3).
    n_rows : int
        Number of chance constraints L; sets the domain lower bound
        δ_lb = max(accuracy / L / 10, 1e-8), so that the best achievable bound 1 − L δ_lb is
        1 − accuracy / 10 (SReachTools' convention).
    max_delta : float
        Right end of the domain, in (δ_lb, 0.5] (convexity of Φ⁻¹(1 − ·) needs ≤ 0.5).

    Returns
    -------
    PWAQuantile
        Chords through the knots z_{j+1} = z_j + sqrt(8 η / ∇²Φ⁻¹(1 − z_j)) (5.5), cached.
    """
    try:
        accuracy = float(accuracy)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"pwa_accuracy: expected a positive number, got {accuracy!r}") from exc
    if not (math.isfinite(accuracy) and accuracy > 0):
        raise ValueError(f"pwa_accuracy: expected a positive finite number, got {accuracy!r}")
    if accuracy < 1e-8:
        raise ValueError(
            f"pwa_accuracy: {accuracy!r} is too small (below 1e-8 the number of PWA pieces explodes)"
        )
    if int(n_rows) != n_rows or n_rows < 1:
        raise ValueError(f"n_rows: expected a positive integer, got {n_rows!r}")
    max_delta = float(max_delta)
    if not 0 < max_delta <= 0.5:
        raise ValueError(f"max_delta: expected a value in (0, 0.5], got {max_delta!r}")
    return _pwa_cached(accuracy, int(n_rows), max_delta)


# ============================================================================================
# per-problem constants
# ============================================================================================
class ChanceData:
    r"""Constants of the chance-constrained formulations of one :class:`ReachProblem`.

    With X = Ā x0 + H U + E W (2.26), W ~ N(μ_W, S_W S_Wᵀ), S_W = I_N ⊗ S_w (S_w the PSD
    factor of one step's covariance, p × r, orthogonal columns), and the tube G X ≤ h:

    Attributes
    ----------
    G, h, time : tube rows (times 1..N), as ``problem.tube_constraints()``
    GA : (L, n) = G Ā;  GH : (L, mN) = G H;  Gc : (L,) = G E μ_W
    XS : (nN, rN) = E S_W, a factor of cov X for open-loop inputs
    sigma_open : (L,) open-loop σ_i = ‖(E S_W)ᵀ g_i‖ = ‖S_Wᵀ Eᵀ g_i‖
    S_w, S_w_pinv : (p, r), (r, p) one step's factor and its pseudo-inverse
    mu_W, S_W
    P, q : lifted input constraints; ``input_time[j]`` is the step of input row j
    input_box : (lower, upper) of one step's input set when it is a box, else None
    row_block : (L,) block row t = time − 1 of each tube row;  row_coeffs : (L, n) its a_i
    """

    def __init__(self, problem):
        system = problem.system
        dist = system.disturbance
        if dist is not None and not getattr(dist, "is_gaussian", False):
            raise ValueError(
                "problem: chance-constrained methods need a Gaussian disturbance, got "
                f"{type(dist).__name__} (use particle-open / voronoi-open for other laws)"
            )
        N, n, m, p = problem.horizon, problem.state_dim, problem.input_dim, problem.disturbance_dim
        self.N, self.n, self.m, self.p = N, n, m, p
        Abar, H, E = problem.lifted()
        G, h, time = problem.tube_constraints()
        self.Abar, self.H, self.E = Abar, H, E
        self.G, self.h, self.time = G, h, time
        self.L = G.shape[0]
        if dist is None:
            S_w = np.zeros((p, 0))
            mu_w = np.zeros(p)
        else:
            S_w = np.asarray(dist.sqrt_cov, dtype=float)
            mu_w = np.asarray(dist.mean, dtype=float)
        self.r = S_w.shape[1]
        self.S_w = S_w
        self.S_w_pinv = np.linalg.pinv(S_w) if self.r else np.zeros((0, p))
        self.mu_W = np.tile(mu_w, N)
        self.S_W = np.kron(np.eye(N), S_w)
        self.GA = G @ Abar
        self.GH = G @ H
        self.Gc = G @ (E @ self.mu_W)
        self.XS = E @ self.S_W
        self.GXS = G @ self.XS
        self.sigma_open = np.linalg.norm(self.GXS, axis=1)
        self.random_rows = self.sigma_open > 0
        # time blocks of the tube rows (G is block diagonal by construction)
        self.row_block = np.asarray(time, dtype=int) - 1
        self.row_coeffs = np.zeros((self.L, n))
        for i in range(self.L):
            t = self.row_block[i]
            self.row_coeffs[i] = G[i, n * t : n * (t + 1)]
        if system.input_set is not None and m:
            P, q = problem.input_constraints()
            n_u = system.input_set.A.shape[0]
            self.input_box = system.input_set.box_bounds()
        else:
            P, q, n_u = np.zeros((0, m * N)), np.zeros(0), 0
            self.input_box = None
        self.P, self.q = P, q
        self.n_u_rows = n_u
        self.input_time = np.repeat(np.arange(N), n_u)
        self.input_coeffs = np.tile(system.input_set.A, (N, 1)) if n_u else np.zeros((0, m))
        self.state_matrices = [system.state_matrix(t) for t in range(N)]
        self.input_matrices = [system.input_matrix(t) for t in range(N)]
        for arr in (self.GA, self.GH, self.Gc, self.XS, self.GXS, self.sigma_open, self.mu_W, self.S_W):
            arr.setflags(write=False)

    # ---------------------------------------------------------------- open-loop quantities
    def x0_offset(self, x0) -> np.ndarray:
        """G(Ā x0 + E μ_W): the part of G μ_X that does not depend on the inputs."""
        return self.GA @ np.asarray(x0, dtype=float) + self.Gc

    def open_loop_margins(self, x0, U) -> np.ndarray:
        """h − G μ_X for the open-loop input sequence U."""
        return self.h - self.x0_offset(x0) - self.GH @ np.asarray(U, dtype=float)


_DATA: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()
_DATA_LOCK = threading.Lock()


def chance_data(problem) -> ChanceData:
    """The cached :class:`ChanceData` of ``problem`` (built on first use)."""
    with _DATA_LOCK:
        data = _DATA.get(problem)
    if data is None:
        data = ChanceData(problem)
        with _DATA_LOCK:
            _DATA[problem] = data
    return data


# ============================================================================================
# risks: exact Gaussian tails, PWA-consistent a-posteriori allocations, Boole
# ============================================================================================
def gaussian_tail(margin, sigma, det_tol: float = 0.0):
    r"""Exact P{g_iᵀX > h_i} = 1 − Φ(margin_i / σ_i) per row, margin = h − gᵀμ.

    Rows with σ_i = 0 are deterministic: 0 when margin ≥ −det_tol, else 1.
    """
    margin = np.asarray(margin, dtype=float)
    sigma = np.asarray(sigma, dtype=float)
    out = np.where(margin >= -det_tol, 0.0, 1.0)
    pos = sigma > 0
    if np.any(pos):
        out = np.array(out, dtype=float)
        out[pos] = ndtr(-margin[pos] / sigma[pos])
    return out


def pwa_risk(margin, sigma, pwa: PWAQuantile, det_tol: float = 0.0):
    r"""The smallest PWA-consistent risk of each row: δ_i = min{δ : gᵀμ + σ_i ℓ⁺(δ) ≤ h_i}.

    This is the value the LPs/SOCPs would allocate to row i for the given mean and σ, so
    ``1 − Σ pwa_risk`` equals the LP/SOCP bound of the returned controller up to solver
    tolerance — but computed from the controller itself, so it is rigorous. Where no δ ≤
    max_delta works (standardised margin below ℓ⁺(max_delta)), the exact tail is used
    (still a valid bound). Deterministic rows get 0 or 1. Always ≥ :func:`gaussian_tail`.
    """
    margin = np.asarray(margin, dtype=float)
    sigma = np.asarray(sigma, dtype=float)
    out = np.where(margin >= -det_tol, 0.0, 1.0)
    pos = sigma > 0
    if np.any(pos):
        out = np.array(out, dtype=float)
        z = margin[pos] / sigma[pos]
        d = np.atleast_1d(pwa.inverse(z))
        exact = ndtr(-z)
        out[pos] = np.where(np.isfinite(d), np.maximum(d, exact), exact)
    return out


@dataclass(frozen=True)
class BooleRisk:
    r"""Boole's bound on the failure probability of a plan (5.7).

    Attributes
    ----------
    state_rows : (L,) per-row P{g_iᵀX > h_i} (exact Gaussian tails)
    input_rows : (L_u,) per-row P{p_jᵀU > q_j} of the *unsaturated* inputs (0 for open loop
        inside 𝒰)
    state, input : sums of the above
    total : state + input — for affine feedback, 1 − total lower-bounds the safety of the
        *saturated* closed loop (an input violation is counted as a failure)
    """

    state_rows: np.ndarray
    input_rows: np.ndarray
    state_margin: np.ndarray
    state_sigma: np.ndarray

    @property
    def state(self) -> float:
        return float(np.sum(self.state_rows))

    @property
    def input(self) -> float:
        return float(np.sum(self.input_rows))

    @property
    def total(self) -> float:
        return self.state + self.input

    @property
    def certificate(self) -> float:
        """max(0, 1 − total): a lower bound of P{X ∈ tube} (saturated closed loop)."""
        return max(0.0, 1.0 - self.total)


def affine_moments(problem, x0, controller):
    r"""Moments of X and U under U = M W + d (2.27)–(2.28), as the chance rows need them.

    Returns
    -------
    dict with ``state_margin`` (h − G μ_X), ``state_sigma`` (‖((H M + E) S_W)ᵀ g_i‖),
    ``input_margin`` (q − P μ_U), ``input_sigma`` (‖(M S_W)ᵀ p_j‖), ``mu_U``.
    Accepts an :class:`AffineController` or an open-loop vector U.
    """
    data = chance_data(problem)
    x0 = np.asarray(x0, dtype=float)
    if hasattr(controller, "M") and hasattr(controller, "d"):
        M = np.asarray(controller.M, dtype=float)
        d = np.asarray(controller.d, dtype=float)
    else:
        d = np.asarray(controller, dtype=float).reshape(-1)
        M = None
    if d.size != data.m * data.N:
        raise ValueError(f"controller: expected {data.m * data.N} inputs, got {d.size}")
    open_loop = M is None or not np.any(M)
    if open_loop:
        mu_U = d
        sig_X = data.sigma_open
        sig_U = np.zeros(data.P.shape[0])
    else:
        mu_U = M @ data.mu_W + d
        MS = M @ data.S_W
        sig_X = np.linalg.norm(data.G @ (data.H @ MS + data.XS), axis=1)
        sig_U = np.linalg.norm(data.P @ MS, axis=1)
    return {
        "state_margin": data.h - data.x0_offset(x0) - data.GH @ mu_U,
        "state_sigma": sig_X,
        "input_margin": data.q - data.P @ mu_U,
        "input_sigma": sig_U,
        "mu_U": mu_U,
    }


def boole_risk(problem, x0, controller) -> BooleRisk:
    r"""Exact Boole risk of a plan from x0: Σ_i (1 − Φ((h_i − g_iᵀμ_X)/σ_i)) (+ input rows).

    This is the function the shields call every step (risk-budget tracking): for an open-loop
    plan it costs two small matrix–vector products (σ_i are cached per problem).

    Parameters
    ----------
    problem : ReachProblem
    x0 : (n,) array
    controller : AffineController or (mN,) open-loop input sequence

    Returns
    -------
    BooleRisk
        ``1 − .state`` bounds P{X ∈ tube} for the unsaturated plan; ``1 − .total`` bounds it
        for the saturated closed loop (input violations counted as failures).
    """
    mom = affine_moments(problem, x0, controller)
    state = gaussian_tail(mom["state_margin"], mom["state_sigma"])
    inp = gaussian_tail(mom["input_margin"], mom["input_sigma"], det_tol=INPUT_TOL)
    return BooleRisk(state, inp, mom["state_margin"], mom["state_sigma"])


# ============================================================================================
# HiGHS helpers and the chance-open LP builder (5.15)
# ============================================================================================
def new_highs():
    """A silent ``highspy.Highs`` (see :func:`sreach_gym.models.highs.new_highs`)."""
    return _new_highs()


class ChanceOpenLP:
    r"""Sparse data of the chance-open LP (5.15) with x0 only in right-hand sides.

    The L_r "random" tube rows (σ_i > 0) carry a risk; the others are deterministic: hard
    linear rows tightened by :data:`DETERMINISTIC_MARGIN`. Two exact forms of the PWA
    epigraph z_i ≥ ℓ⁺(δ_i) (5.10a) are available:

    ``form="lambda"`` (default, fastest with HiGHS: 2–3× faster re-solves, measured on CWH
    and Dubins). ℓ⁺ interpolates the convex Φ⁻¹(1 − ·) at the knots z_0..z_K, so its
    epigraph over [δ_lb, max_delta] is the convex hull of the knot points plus the upward
    ray: δ_i = Σ_j λ_ij z_j, z_i ≥ Σ_j λ_ij ℓ⁺(z_j), λ_i ≥ 0, Σ_j λ_ij = 1. Substituting δ
    and z leaves only L + L_r rows::

        columns  [ x0 (n, when x0_variable) | U (mN) | λ (L_r × (K+1)), row-major ]
        tube rows   (L)    g_iᵀ H U + σ_i Σ_j ℓ⁺(z_j) λ_ij [+ g_iᵀĀ x0] ≤ h_i − g_iᵀE μ_W [− g_iᵀĀ x0]
        convexity   (L_r)  Σ_j λ_ij = 1
        cost               Σ_ij z_j λ_ij  (= Σ δ_i)

    ``form="epigraph"`` — (5.15) as printed::

        columns  [ x0 | U | δ (L_r) | z (L_r) ],  δ_lb ≤ δ ≤ max_delta
        tube rows   (L)        g_iᵀ H U + σ_i z_i [+ g_iᵀĀ x0] ≤ ...
        PWA rows    (K L_r)    m_j δ_i − z_i ≤ −c_j
        cost                   Σ δ_i

    Both forms then have (in this order) input rows P U ≤ q (only when 𝒰 is not a box; a box
    becomes column bounds) and, when ``budget_row``, the row Σδ ≤ budget (upper bound 1 by
    default, as in (5.15)). x0 columns are free. The bound of a solution is 1 − Σδ (Boole
    (5.7) + (5.2)); :meth:`unpack` returns U, δ and z in either form.

    With ``x0_variable=False`` only the tube rows' upper bounds depend on x0
    (:meth:`tube_row_upper`), so a cached solver changes only those bounds. With
    ``x0_variable=True`` (set methods, Alg. 6 / (5.18)–(5.20)) the same rows carry G Ā in the
    x0 columns and constant bounds; the caller adds x0 ∈ T_0 and its own objective/rows.

    Parameters
    ----------
    problem : ReachProblem
    pwa_accuracy : float
        η of Alg. 5 (domain lower bound max(η / L / 10, 1e-8), L = all tube rows).
    x0_variable : bool
    budget_row : bool
        Add the row Σδ ≤ budget; set its bound on a solver with ``row_budget``.
    max_delta : float
        Upper end of each δ_i's domain (≤ 0.5).
    form : {"lambda", "epigraph"}
    """

    def __init__(self, problem, pwa_accuracy: float = 1e-3, *, x0_variable: bool = False,
                 budget_row: bool = False, max_delta: float = 0.5, form: str = "lambda"):
        if form not in ("lambda", "epigraph"):
            raise ValueError(f"form: expected 'lambda' or 'epigraph', got {form!r}")
        self.form = form
        data = chance_data(problem)
        self.data = data
        self.problem_ref = weakref.ref(problem)
        L, n, m, N = data.L, data.n, data.m, data.N
        self.pwa = pwa = pwa_quantile(pwa_accuracy, max(L, 1), max_delta)
        rand = np.flatnonzero(data.random_rows)
        det = np.flatnonzero(~data.random_rows)
        self.random_rows, self.det_rows = rand, det
        Lr = rand.size
        n0 = n if x0_variable else 0
        self.x0_variable = bool(x0_variable)
        mN = m * N
        self.cols_x0 = slice(0, n0)
        self.cols_U = slice(n0, n0 + mN)
        K1 = pwa.knots.size
        self.knot_values = np.asarray(pwa(pwa.knots), dtype=float)  # ℓ⁺(z_j) (margin included)
        if form == "lambda":
            self.cols_lambda = slice(n0 + mN, n0 + mN + Lr * K1)
            self.cols_delta = self.cols_z = None
            ncol = n0 + mN + Lr * K1
        else:
            self.cols_lambda = None
            self.cols_delta = slice(n0 + mN, n0 + mN + Lr)
            self.cols_z = slice(n0 + mN + Lr, n0 + mN + 2 * Lr)
            ncol = n0 + mN + 2 * Lr
        self.n_cols = ncol
        x0_block = sp.csr_matrix(data.GA) if n0 else sp.csr_matrix((L, 0))
        col_lower = np.full(ncol, -np.inf)
        col_upper = np.full(ncol, np.inf)
        cost = np.zeros(ncol)
        blocks, ub_parts, lb_parts = [], [], []
        if form == "lambda":
            # σ_i ℓ⁺(z_j) on λ_ij of random row k = position of i in rand
            rr = np.repeat(rand, K1)
            cc = self.cols_lambda.start + np.arange(Lr * K1)
            vv = np.repeat(data.sigma_open[rand], K1) * np.tile(self.knot_values, Lr)
            lam_tube = sp.csr_matrix((vv, (rr, cc - self.cols_lambda.start)), shape=(L, Lr * K1))
            blocks.append(sp.hstack([x0_block, sp.csr_matrix(data.GH), lam_tube], format="csr"))
            conv = sp.csr_matrix((np.ones(Lr * K1), (np.repeat(np.arange(Lr), K1), cc)), shape=(Lr, ncol))
            blocks.append(conv)
            ub_parts += [np.zeros(L), np.ones(Lr)]
            lb_parts += [np.full(L, -np.inf), np.ones(Lr)]
            self.rows_pwa = slice(L, L + Lr)
            col_lower[self.cols_lambda] = 0.0
            cost[self.cols_lambda] = np.tile(pwa.knots, Lr)
        else:
            sig = sp.csr_matrix((data.sigma_open[rand], (rand, np.arange(Lr))), shape=(L, Lr))
            blocks.append(sp.hstack([x0_block, sp.csr_matrix(data.GH), sp.csr_matrix((L, Lr)), sig], format="csr"))
            Np = pwa.n_pieces
            rr = np.arange(Np * Lr)
            kk = np.tile(np.arange(Lr), Np)
            jj = np.repeat(np.arange(Np), Lr)
            blocks.append(sp.csr_matrix(
                (np.concatenate([pwa.slopes[jj], -np.ones(Np * Lr)]),
                 (np.concatenate([rr, rr]), np.concatenate([self.cols_delta.start + kk, self.cols_z.start + kk]))),
                shape=(Np * Lr, ncol)))
            ub_parts += [np.zeros(L), -pwa.intercepts[jj]]
            lb_parts += [np.full(L, -np.inf), np.full(Np * Lr, -np.inf)]
            self.rows_pwa = slice(L, L + Np * Lr)
            col_lower[self.cols_delta] = pwa.delta_lb
            col_upper[self.cols_delta] = pwa.max_delta
            cost[self.cols_delta] = 1.0
        self.rows_tube = slice(0, L)
        row = self.rows_pwa.stop
        if data.input_box is not None:
            lo, hi = data.input_box
            col_lower[self.cols_U] = np.tile(lo, N)
            col_upper[self.cols_U] = np.tile(hi, N)
            self.rows_input = slice(row, row)
        elif data.P.shape[0]:
            Lu = data.P.shape[0]
            blocks.append(sp.hstack([sp.csr_matrix((Lu, n0)), sp.csr_matrix(data.P),
                                     sp.csr_matrix((Lu, ncol - n0 - mN))], format="csr"))
            ub_parts.append(np.array(data.q, dtype=float))
            lb_parts.append(np.full(Lu, -np.inf))
            self.rows_input = slice(row, row + Lu)
            row += Lu
        else:
            self.rows_input = slice(row, row)
        if budget_row:
            brow = np.zeros((1, ncol))
            brow[0] = cost  # Σδ in either form
            blocks.append(sp.csr_matrix(brow))
            ub_parts.append(np.array([1.0]))
            lb_parts.append(np.array([-np.inf]))
            self.row_budget: Optional[int] = row
            row += 1
        else:
            self.row_budget = None
        self.n_rows = row
        self.A = sp.vstack(blocks, format="csc")
        self.row_upper = np.concatenate(ub_parts)
        self.row_lower = np.concatenate(lb_parts)
        self.col_lower, self.col_upper = col_lower, col_upper
        self.cost = cost
        # static part of the tube-row bounds: h − G E μ_W (− margin on deterministic rows)
        static = np.array(data.h - data.Gc, dtype=float)
        static[det] -= DETERMINISTIC_MARGIN * (1.0 + np.abs(data.h[det]))
        self.tube_static = static
        if x0_variable:
            self.row_upper[self.rows_tube] = static

    # ------------------------------------------------------------------ right-hand sides
    def tube_row_upper(self, x0) -> np.ndarray:
        """Upper bounds of the tube rows for a fixed x0: h − G(Ā x0 + E μ_W) (− margin)."""
        if self.x0_variable:
            return self.tube_static
        return self.tube_static - self.data.GA @ np.asarray(x0, dtype=float)

    # ------------------------------------------------------------------ HiGHS
    def to_highs(self, x0=None, **options):
        """A ``highspy.Highs`` holding this LP (minimise), with tube bounds for ``x0``.

        ``options`` are HiGHS options (defaults: dual simplex, no presolve, feasibility
        tolerances 1e-9).
        """
        h = new_highs()
        opts = {
            "presolve": "off",
            "solver": "simplex",
            "simplex_strategy": 1,
            "primal_feasibility_tolerance": 1e-9,
            "dual_feasibility_tolerance": 1e-9,
        }
        opts.update(options)
        for k, v in opts.items():
            h.setOptionValue(k, v)
        upper = np.array(self.row_upper)
        if x0 is not None:
            upper[self.rows_tube] = self.tube_row_upper(x0)
        try:
            return highs_model(self.A, self.cost, self.col_lower, self.col_upper, self.row_lower, upper, highs=h)
        except RuntimeError as exc:
            raise RuntimeError("HiGHS rejected the chance-open LP (passModel failed)") from exc

    def unpack(self, col_value):
        """Split a solution vector into ``x0`` (or None), ``U``, ``delta``, ``z`` (per random row)."""
        x = np.asarray(col_value, dtype=float)
        if self.form == "lambda":
            lam = x[self.cols_lambda].reshape(self.random_rows.size, self.pwa.knots.size)
            delta, z = lam @ self.pwa.knots, lam @ self.knot_values
        else:
            delta, z = x[self.cols_delta], x[self.cols_z]
        return {"x0": x[self.cols_x0] if self.x0_variable else None, "U": x[self.cols_U],
                "delta": delta, "z": z}

    def certificate(self, x0, U):
        """(bound, per-row risks) of an open-loop U from x0, recomputed a posteriori.

        The per-row risks are the smallest PWA-consistent allocations (:func:`pwa_risk`), so
        the bound equals the LP value of the returned U (no solver tolerance in it).
        """
        data = self.data
        margin = data.open_loop_margins(x0, U)
        risk = pwa_risk(margin, data.sigma_open, self.pwa)
        return max(0.0, 1.0 - float(np.sum(risk))), risk
