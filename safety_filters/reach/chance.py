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
:func:`as_data`
    The per-problem constants are :class:`~sreach_gym.models.ProblemData`
    (``problem.compile()``: lifted matrices times G, the factor of cov W, open-loop standard
    deviations), built once and cached on the problem.
:func:`gaussian_tail`, :func:`pwa_risk`, :func:`boole_risk` / :class:`BooleRisk`
    Exact per-row Gaussian tails and the exact Boole risk of an open-loop or affine plan
    (the function a shield calls every step), and the a-posteriori PWA-consistent risk
    allocation that turns a solver's output into a rigorous certificate.
:class:`ChanceRows`, :class:`LinearRows`, :class:`ChanceLP`, :class:`ChanceOpenLP`
    The one chance-constraint LP family (5.15): blocks of Gaussian chance rows (open-loop
    tube rows, fixed-gain affine tube and input rows, linearised obstacle rows) turned into
    sparse LP rows by risk allocation and the PWA quantile, with x0 in the right-hand sides
    or as columns, an optional budget row and the caller's extra columns and rows. Point
    methods, set methods and shields all build their LPs here.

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

import math
from dataclasses import dataclass
from typing import Optional, Tuple

import numpy as np
import scipy.sparse as sp
from scipy.special import ndtr

from sreach_gym.models.highs import highs_model, new_highs

from .risk_models import GAUSSIAN, RiskModel, get_risk_model, model_of

__all__ = [
    "quantile",
    "quantile_hessian",
    "PWAQuantile",
    "pwa_quantile",
    "as_data",
    "chance_data",
    "gaussian_tail",
    "tail_risk",
    "pwa_risk",
    "BooleRisk",
    "boole_risk",
    "open_loop_risk",
    "affine_moments",
    "affine_sigmas",
    "open_loop_risk_lower_bound",
    "ChanceRows",
    "LinearRows",
    "hard_row_rhs",
    "pwa_epigraph_rows",
    "ChanceLP",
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
    r"""Φ⁻¹(1 − δ), computed as −Φ⁻¹(δ) (exact symmetry; no cancellation for small δ): the
    Gaussian risk model's quantile (:data:`~.risk_models.GAUSSIAN`)."""
    return GAUSSIAN.quantile(delta)


def quantile_hessian(delta):
    r"""Second derivative of δ ↦ Φ⁻¹(1 − δ): :math:`2\pi\,y\,e^{y^2}`, y = Φ⁻¹(1 − δ).

    It is positive and decreasing on (0, 0.5] (so Φ⁻¹(1 − δ) is convex there), which is what
    makes the left knot the maximiser in the error bound (5.5). (SReachTools writes the same
    function as 2√2 π erfcinv(2δ) exp(2 erfcinv(2δ)²).)
    """
    return GAUSSIAN.quantile_hessian(delta)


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
    model : RiskModel
        The risk model whose quantile T⁻¹ is over-approximated (Φ⁻¹(1 − ·) for the Gaussian
        model; :mod:`.risk_models`): ℓ⁺ ≥ T⁻¹ on the domain.
    """

    slopes: np.ndarray
    intercepts: np.ndarray
    knots: np.ndarray
    accuracy: float
    delta_lb: float
    max_delta: float
    model: RiskModel = GAUSSIAN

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
        Any δ returned satisfies T⁻¹(δ) ≤ ℓ⁺(δ) ≤ z, i.e. T(z) ≤ δ (T(z) = 1 − Φ(z) for the
        Gaussian model): it is a valid upper bound on the tail of a standardised margin z.
        """
        z = np.asarray(z, dtype=float)
        # need_j = (c_j − z) / (−m_j): the smallest δ satisfying piece j
        need = np.max((self.intercepts - z[..., None]) / (-self.slopes), axis=-1)
        delta = np.maximum(need, self.delta_lb)
        # tiny tolerance for round-off at the right end of the domain
        ok = delta <= self.max_delta * (1.0 + 1e-12)
        delta = np.where(ok, np.minimum(delta, self.max_delta), np.inf)
        return float(delta) if np.ndim(delta) == 0 else delta


def _pwa_knots(accuracy: float, n_rows: int, max_delta: float, model: RiskModel = GAUSSIAN) -> PWAQuantile:
    delta_lb = max(accuracy / n_rows / 10.0, 1e-8)
    if not delta_lb < max_delta:
        raise ValueError(
            f"max_delta: expected a value above the domain lower bound {delta_lb:.3g}, got {max_delta!r}"
        )
    knots = [delta_lb]
    kinks = [k for k in model.kinks if delta_lb < k < max_delta]  # a knot where T⁻¹'' jumps
    # Alg. 5: h = min(sqrt(8 η_j / ∇²T⁻¹(z_j)), max_delta − z_j)                  (5.5)
    # η_j = η for the Gaussian model; for the distribution-free models η_j = η max(1, T⁻¹(z_j))
    # (a relative error in the margin: their quantiles reach hundreds of σ at small risks, where
    # an absolute η would need ~10× the pieces for a risk error below 1e-9; relative, the
    # error in risk units stays ≤ η/2, since |T'(z)| z ≤ 1/2 for both)
    relative = model is not GAUSSIAN
    while knots[-1] < max_delta:
        zj = knots[-1]
        eta = accuracy * max(1.0, float(model.quantile(zj))) if relative else accuracy
        h = math.sqrt(8.0 * eta / float(model.quantile_hessian(zj)))
        nxt = zj + h
        if nxt >= max_delta or max_delta - nxt <= 1e-15:
            nxt = max_delta
        if kinks and zj < kinks[0] <= nxt:
            nxt = kinks.pop(0)
        knots.append(nxt)
    z = np.array(knots)
    f = model.quantile(z)
    slopes = np.diff(f) / np.diff(z)
    intercepts = f[:-1] - slopes * z[:-1] + _PWA_MARGIN
    for arr in (slopes, intercepts, z):
        arr.setflags(write=False)
    return PWAQuantile(slopes, intercepts, z, float(accuracy), float(delta_lb), float(max_delta), model)


def pwa_quantile(accuracy: float = 1e-3, n_rows: int = 1, max_delta: float = 0.5,
                 risk_model=None) -> PWAQuantile:
    r"""Piecewise-affine over-approximation of Φ⁻¹(1 − δ) (Alg. 5, sreachtools.md §3.1), or of
    the quantile T⁻¹ of another risk model (:mod:`.risk_models`; convex on the same domain).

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
    risk_model : {"gaussian", "moment", "unimodal"} or RiskModel, optional
        Whose quantile (default Gaussian). The knots of the unimodal model include its kink
        δ = 1/6.

    Returns
    -------
    PWAQuantile
        Chords through the knots z_{j+1} = z_j + sqrt(8 η / ∇²Φ⁻¹(1 − z_j)) (5.5) (a loop of
        a few dozen steps, ~0.1 ms; every LP that uses it keeps its own).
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
    return _pwa_knots(accuracy, int(n_rows), max_delta, GAUSSIAN if risk_model is None else get_risk_model(risk_model))



# ============================================================================================
# risks: exact Gaussian tails, PWA-consistent a-posteriori allocations, Boole
# ============================================================================================
def tail_risk(margin, sigma, det_tol: float = 0.0, risk_model: Optional[RiskModel] = None):
    r"""Per-row risks T(margin_i/σ_i) of a risk model (:mod:`.risk_models`; default Gaussian:
    the exact 1 − Φ(margin_i/σ_i)). Rows with σ_i = 0 are deterministic: 0 when
    margin ≥ −det_tol, else 1."""
    tail = model_of(risk_model).tail
    margin = np.asarray(margin, dtype=float)
    sigma = np.asarray(sigma, dtype=float)
    pos = sigma > 0
    if pos.all():  # the common case (every row random): no masks
        with np.errstate(over="ignore"):  # a z-score beyond float64 is ±inf: its tail is exact
            return tail(margin / sigma)
    out = np.where(margin >= -det_tol, 0.0, 1.0)
    if pos.any():
        with np.errstate(over="ignore"):
            out[pos] = tail(margin[pos] / sigma[pos])
    return out


def gaussian_tail(margin, sigma, det_tol: float = 0.0):
    r"""Exact P{g_iᵀX > h_i} = 1 − Φ(margin_i / σ_i) per row, margin = h − gᵀμ
    (:func:`tail_risk` of the Gaussian model).

    Rows with σ_i = 0 are deterministic: 0 when margin ≥ −det_tol, else 1.
    """
    return tail_risk(margin, sigma, det_tol)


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
        with np.errstate(over="ignore"):  # a z-score beyond float64 is ±inf (see below)
            z = margin[pos] / sigma[pos]
        d = np.atleast_1d(pwa.inverse(z))
        exact = pwa.model.tail(z)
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


def affine_sigmas(problem, M) -> Tuple[np.ndarray, np.ndarray]:
    r"""Standard deviations of the chance rows under U = M W + d (they do not depend on d):
    σ_X,i = ‖((H M + E) S_W)ᵀ g_i‖ and σ_U,j = ‖(M S_W)ᵀ p_j‖ ((2.27)–(2.28)); ``M = None`` (or
    zero) is the open loop (σ_U = 0). A plan that keeps its gain computes them once and
    passes them to :func:`affine_moments` / :func:`boole_risk` as ``sigmas``."""
    data = as_data(problem)
    if M is None or not np.any(M):
        return data.sigma_open, np.zeros(data.P.shape[0])
    MS = np.asarray(M, dtype=float) @ data.S_W
    return np.linalg.norm(data.GH @ MS + data.GXS, axis=1), np.linalg.norm(data.P @ MS, axis=1)


def affine_moments(problem, x0, controller, sigmas=None):
    r"""Moments of X and U under U = M W + d (2.27)–(2.28), as the chance rows need them.

    Returns
    -------
    dict with ``state_margin`` (h − G μ_X), ``state_sigma`` (‖((H M + E) S_W)ᵀ g_i‖),
    ``input_margin`` (q − P μ_U), ``input_sigma`` (‖(M S_W)ᵀ p_j‖), ``mu_U``.
    Accepts an :class:`AffineController` (or any object with ``M`` and ``d``) or an open-loop
    vector U; ``sigmas`` = :func:`affine_sigmas` ``(problem, M)`` when already known.
    """
    data = as_data(problem)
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
    mu_U = d if open_loop else M @ data.mu_W + d
    sig_X, sig_U = affine_sigmas(data, None if open_loop else M) if sigmas is None else sigmas
    return {
        "state_margin": data.h - data.x0_offset(x0) - data.GH @ mu_U,
        "state_sigma": sig_X,
        "input_margin": data.q - data.P @ mu_U,
        "input_sigma": sig_U,
        "mu_U": mu_U,
    }


def boole_risk(problem, x0, controller, sigmas=None, risk_model=None) -> BooleRisk:
    r"""Exact Boole risk of a plan from x0: Σ_i (1 − Φ((h_i − g_iᵀμ_X)/σ_i)) (+ input rows), or
    Σ_i T(z_i) of another risk model (``risk_model``, :mod:`.risk_models`).

    This is the function the shields call every step (risk-budget tracking): for an open-loop
    plan it costs two small matrix–vector products (σ_i are cached per problem).

    Parameters
    ----------
    problem : ReachProblem
    x0 : (n,) array
    controller : AffineController or (mN,) open-loop input sequence
    sigmas : (σ_X, σ_U), optional
        :func:`affine_sigmas` of the controller's gain, when the caller keeps them.

    Returns
    -------
    BooleRisk
        ``1 − .state`` bounds P{X ∈ tube} for the unsaturated plan; ``1 − .total`` bounds it
        for the saturated closed loop (input violations counted as failures).
    """
    mom = affine_moments(problem, x0, controller, sigmas)
    state = tail_risk(mom["state_margin"], mom["state_sigma"], risk_model=risk_model)
    inp = tail_risk(mom["input_margin"], mom["input_sigma"], det_tol=INPUT_TOL, risk_model=risk_model)
    return BooleRisk(state, inp, mom["state_margin"], mom["state_sigma"])



def open_loop_risk(problem, x0, U, risk_model=None) -> float:
    r"""``boole_risk(problem, x0, U).total`` for an open-loop U, without the intermediate
    objects (the shields evaluate it several times per step): Σ_i (1 − Φ(margin_i/σ_i)) over
    the tube rows plus the number of input rows with p_jᵀU > q_j + tolerance (deterministic)."""
    data = as_data(problem)
    U = np.asarray(U, dtype=float).reshape(-1)
    if U.size != data.m * data.N:
        raise ValueError(f"controller: expected {data.m * data.N} inputs, got {U.size}")
    state = float(np.sum(tail_risk(data.open_loop_margins(x0, U), data.sigma_open, risk_model=risk_model)))
    if data.P.shape[0] == 0:
        return state
    return state + float(np.count_nonzero(data.q - data.P @ U < -INPUT_TOL))


def _opposite_pairs(data):
    """Index pairs (i, j) of tube rows at the same time with g_j = −c g_i (c > 0), kept with
    the data; and the mask of rows in no pair."""
    def build():
        A = data.row_coeffs
        nrm = np.linalg.norm(A, axis=1)
        used = np.zeros(data.L, dtype=bool)
        pairs = []
        for t in np.unique(data.row_block):
            rows = np.flatnonzero((data.row_block == t) & (nrm > 0))
            U = A[rows] / nrm[rows, None]
            for a, i in enumerate(rows):
                if used[i]:
                    continue
                for b in range(a + 1, rows.size):
                    j = rows[b]
                    if not used[j] and np.allclose(U[a], -U[b], atol=1e-12):
                        pairs.append((i, j))
                        used[i] = used[j] = True
                        break
        return np.array(pairs, dtype=int).reshape(-1, 2), ~used
    return data.memo("opposite-row-pairs", build)


def open_loop_risk_lower_bound(problem, x0, risk_model=None) -> float:
    r"""A lower bound of Σ_i P{row i violated} over every open-loop U ∈ 𝒰^N from x0 (exact
    tails), computed without an LP — used to skip the LP (5.15) when its Boole bound must be
    trivial (Σ > 1, certificate 0 whatever U).

    Rows g_i and g_j = −c g_i (c > 0) of the same time (the faces of a box) have margins with
    W = margin_i + margin_j / c independent of U (the width of the slab) and σ_j = c σ_i, so
    their risks sum to at least 2(1 − Φ(W / 2σ_i)) (the sum of two Gaussian tails with a fixed
    total standardised margin is least at equal margins; the same holds for every risk model
    of :mod:`.risk_models` — but their bounds are not convex below z = 1/√3, so for them the
    pairs are left out, which keeps the result a lower bound). A row in no pair contributes 1 − Φ(M_i/σ_i) with M_i its largest margin
    over the input box (interval arithmetic; 0 when 𝒰 is not a bounded box).
    """
    data = as_data(problem)
    parts = data.memo("open-loop-risk-lower-bound", lambda: _risk_lower_bound_parts(data))
    if parts is None:
        return 0.0
    i, j, c, s_pair, rows, box_gain, s_single = parts
    base = data.h - data.x0_offset(x0)  # margin at U = 0
    total = 0.0
    if i.size:
        W = base[i] + base[j] / c  # g_j = −c g_i: margin_i + margin_j / c is independent of U
        ok = s_pair > 0
        if model_of(risk_model) is GAUSSIAN:
            total += float(np.sum(2.0 * ndtr(-W[ok] / (2.0 * s_pair[ok]))))
        total += float(np.sum(W[~ok] < 0))  # deterministic pairs: both hold only if W >= 0
    if rows.size:
        total += float(np.sum(tail_risk(base[rows] + box_gain, s_single, risk_model=risk_model)))
    return total


def _risk_lower_bound_parts(data):
    """The x0-independent parts of :func:`open_loop_risk_lower_bound` (kept with the data):
    paired rows (i, j), their ratio c and σ_i; unpaired rows, their largest input gain over
    the box max_U −(G H U)_i and σ_i. ``None`` when 𝒰 is not a bounded box."""
    if data.input_box is None or not (np.all(np.isfinite(data.input_lower)) and np.all(np.isfinite(data.input_upper))):
        return None
    sig = data.sigma_open
    pairs, single = _opposite_pairs(data)
    i, j = pairs[:, 0], pairs[:, 1]
    c = np.linalg.norm(data.row_coeffs[j], axis=1) / np.linalg.norm(data.row_coeffs[i], axis=1) if i.size else np.zeros(0)
    rows = np.flatnonzero(single)
    GH = data.GH[rows]
    box_gain = np.maximum(-GH * data.input_lower, -GH * data.input_upper).sum(axis=1)
    return i, j, c, sig[i], rows, box_gain, sig[rows]


# ============================================================================================
# the one chance-constraint LP family (5.15)
# ============================================================================================
def as_data(problem):
    """The :class:`~sreach_gym.models.ProblemData` of a problem (or the data itself)."""
    from sreach_gym.models import ProblemData, ReachProblem

    if isinstance(problem, ProblemData):
        return problem
    if isinstance(problem, ReachProblem):
        return problem.compile()
    raise TypeError(f"problem: expected a ReachProblem, got {type(problem).__name__}")


def chance_data(problem):
    """``problem.compile()`` (kept for callers of the former per-module data class)."""
    return as_data(problem)


def hard_row_rhs(rhs):
    """Right-hand sides of deterministic rows (σ = 0), tightened by
    :data:`DETERMINISTIC_MARGIN` · (1 + |rhs|) so a solver's tolerance cannot leave them
    violated (a violated deterministic row has risk 1)."""
    rhs = np.asarray(rhs, dtype=float)
    return rhs - DETERMINISTIC_MARGIN * (1.0 + np.abs(rhs))


def pwa_epigraph_rows(pwa: "PWAQuantile", delta_cols, z_cols, row0: int = 0):
    r"""COO triplets and right-hand sides of the PWA epigraph z_k ≥ ℓ⁺(δ_k) (5.10):
    m_j δ_k − z_k ≤ −c_j for every chord j and row k (rows ordered chord-major).

    Returns (rows, cols, vals, rhs); used by :class:`ChanceLP` (epigraph form) and by the
    conic chance-affine models, so the chords enter every program the same way."""
    delta_cols, z_cols = np.asarray(delta_cols, dtype=np.int64), np.asarray(z_cols, dtype=np.int64)
    Lr, Np = delta_cols.size, pwa.n_pieces
    rr = row0 + np.arange(Np * Lr)
    kk = np.tile(np.arange(Lr), Np)
    jj = np.repeat(np.arange(Np), Lr)
    rows = np.concatenate([rr, rr])
    cols = np.concatenate([delta_cols[kk], z_cols[kk]])
    vals = np.concatenate([pwa.slopes[jj], -np.ones(Np * Lr)])
    return rows, cols, vals, -pwa.intercepts[jj]


def _csr(M, shape=None):
    if M is None:
        return sp.csr_matrix(shape if shape is not None else (0, 0))
    return sp.csr_matrix(M, dtype=float)


@dataclass(frozen=True)
class ChanceRows:
    r"""A block of Gaussian chance rows over decision columns d (and optional x columns):

    .. math::  c_i^\top d + a_i^\top x + \sigma_i\,\xi \le r_i,\qquad \xi\sim\mathcal N(0,1),

    i.e. P{row i violated} = 1 − Φ((r_i − c_iᵀd − a_iᵀx)/σ_i). With risk allocation and the
    PWA quantile (5.2) a row becomes c_iᵀd + a_iᵀx + σ_i ℓ⁺(δ_i) ≤ r_i; σ_i = 0 rows are hard
    (tightened by :data:`DETERMINISTIC_MARGIN`). ``x_coeffs`` is None when there are no x
    columns (x then enters only right-hand sides, e.g. a fixed x0).

    Constructors: :meth:`open_loop` (the tube rows of (5.15)), :meth:`fixed_gain` (tube and
    input rows of an affine plan with a fixed gain M), :meth:`stack`, :meth:`subset`.
    """

    coeffs: sp.csr_matrix
    rhs: np.ndarray
    sigma: np.ndarray
    x_coeffs: Optional[sp.csr_matrix] = None

    def __post_init__(self):
        k = self.coeffs.shape[0]
        if self.rhs.shape != (k,) or self.sigma.shape != (k,):
            raise ValueError(f"rows: expected rhs and sigma of shape ({k},), got {self.rhs.shape} and {self.sigma.shape}")
        if self.x_coeffs is not None and self.x_coeffs.shape[0] != k:
            raise ValueError(f"rows: expected x_coeffs with {k} rows, got {self.x_coeffs.shape[0]}")

    @property
    def n_rows(self) -> int:
        return int(self.coeffs.shape[0])

    @property
    def n_d(self) -> int:
        return int(self.coeffs.shape[1])

    @property
    def n_x(self) -> int:
        return 0 if self.x_coeffs is None else int(self.x_coeffs.shape[1])

    @classmethod
    def make(cls, coeffs, rhs, sigma, x_coeffs=None) -> "ChanceRows":
        return cls(_csr(coeffs), np.array(rhs, dtype=float).reshape(-1), np.array(sigma, dtype=float).reshape(-1),
                   None if x_coeffs is None else _csr(x_coeffs))

    @classmethod
    def open_loop(cls, problem, *, x0_variable: bool = False) -> "ChanceRows":
        r"""The tube rows of (5.15): g_iᵀ H U + σ_i z_i ≤ h_i − g_iᵀE μ_W − g_iᵀĀ x0, σ the
        open-loop σ_i. With ``x0_variable`` x0 is a column block (coefficients G Ā)."""
        data = as_data(problem)
        return data.memo(("open-loop-rows", bool(x0_variable)), lambda: cls.make(
            data.GH, data.h - data.Gc, data.sigma_open, data.GA if x0_variable else None))

    @classmethod
    def fixed_gain(cls, problem, M, *, first_inputs_hard: bool = True) -> "ChanceRows":
        r"""Rows of an affine plan U = M W + d with the gain M fixed, linear in the bias d.

        State rows: g_iᵀ H d + σ_i z ≤ h_i − g_iᵀ(H M + E) μ_W (− g_iᵀĀ x0 in the right-hand
        side), σ_i = ‖S_Wᵀ(H M + E)ᵀ g_i‖; input rows p_jᵀ d + σ^u_j z ≤ q_j − p_jᵀ M μ_W,
        σ^u_j = ‖S_Wᵀ Mᵀ p_j‖ ((5.6f)–(5.6g) with M fixed). With ``first_inputs_hard`` the
        input rows of time 0 are left out (u_0 = d_0 is deterministic: the caller bounds its
        columns). Rows are ordered [tube rows | input rows].
        """
        data = as_data(problem)
        M = np.asarray(M, dtype=float)
        MS = M @ data.S_W
        sig_x = np.linalg.norm(data.GH @ MS + data.GXS, axis=1)
        mean_U = M @ data.mu_W
        u_rows = np.flatnonzero(data.input_time >= (1 if first_inputs_hard else 0))
        Pu = data.P[u_rows]
        sig_u = np.linalg.norm(Pu @ MS, axis=1)
        coeffs = np.vstack([data.GH, Pu])
        rhs = np.concatenate([data.h - data.Gc - data.GH @ mean_U, data.q[u_rows] - Pu @ mean_U])
        return cls.make(coeffs, rhs, np.concatenate([sig_x, sig_u]))

    @staticmethod
    def stack(*blocks: "ChanceRows") -> "ChanceRows":
        xs = [b.x_coeffs for b in blocks]
        if any(x is None for x in xs) and not all(x is None for x in xs):
            raise ValueError("rows: cannot stack blocks with and without x columns")
        return ChanceRows(sp.vstack([b.coeffs for b in blocks], format="csr"),
                          np.concatenate([b.rhs for b in blocks]), np.concatenate([b.sigma for b in blocks]),
                          None if xs[0] is None else sp.vstack(xs, format="csr"))

    def subset(self, idx) -> "ChanceRows":
        idx = np.asarray(idx)
        return ChanceRows(self.coeffs[idx], self.rhs[idx], self.sigma[idx],
                          None if self.x_coeffs is None else self.x_coeffs[idx])

    def with_x_map(self, c, Z) -> "ChanceRows":
        """The same rows with x = c + Z y: columns y, right-hand sides minus a_iᵀ c."""
        if self.x_coeffs is None:
            raise ValueError("rows: no x columns to map")
        X = self.x_coeffs
        return ChanceRows(self.coeffs, self.rhs - X @ np.asarray(c, float), self.sigma,
                          _csr(X @ np.asarray(Z, float)))

    def with_offset(self, offset) -> "ChanceRows":
        """The same rows with right-hand sides r − offset (e.g. offset = G Ā x0 for a fixed x0)."""
        return ChanceRows(self.coeffs, self.rhs - np.asarray(offset, float), self.sigma, self.x_coeffs)

    def screen(self, pwa: PWAQuantile, d_lower, d_upper, x_lower=None, x_upper=None) -> np.ndarray:
        r"""Rows that can be active somewhere in the box of (d, x): a sound presolve.

        Row i is inactive (False) when max over the box of c_iᵀd + a_iᵀx, plus σ_i ℓ⁺(δ_lb),
        stays below r_i (interval arithmetic): it then holds at the smallest risk δ_lb
        whatever the LP does. Returns the mask of rows to keep (all True when a bound is
        infinite).
        """
        bounds = [(self.coeffs, d_lower, d_upper)]
        if self.x_coeffs is not None:
            bounds.append((self.x_coeffs, x_lower, x_upper))
        mx = np.zeros(self.n_rows)
        for C, lo, hi in bounds:
            if C.shape[1] == 0:
                continue
            lo, hi = np.asarray(lo, float), np.asarray(hi, float)
            if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
                return np.ones(self.n_rows, dtype=bool)
            Cd = C.toarray()
            mx += np.maximum(Cd * lo, Cd * hi).sum(axis=1)
        need = np.where(self.sigma > 0, self.sigma * float(pwa(pwa.delta_lb)), 0.0)
        slack = self.rhs - mx - need - 1e-9 * (1.0 + np.abs(self.rhs))
        return ~(slack > 0)


@dataclass(frozen=True)
class LinearRows:
    """Hard rows  lower ≤ A_x x + A_d d + A_e e ≤ upper  on the x, d and extra columns (never
    on the risk columns) that a caller adds to a :class:`ChanceLP`."""

    lower: np.ndarray
    upper: np.ndarray
    x: Optional[sp.csr_matrix] = None
    d: Optional[sp.csr_matrix] = None
    extra: Optional[sp.csr_matrix] = None

    @classmethod
    def make(cls, lower, upper, *, x=None, d=None, extra=None) -> "LinearRows":
        lower = np.array(lower, dtype=float).reshape(-1)
        upper = np.array(upper, dtype=float).reshape(-1)
        return cls(lower, upper, None if x is None else _csr(x), None if d is None else _csr(d),
                   None if extra is None else _csr(extra))

    @property
    def n_rows(self) -> int:
        return int(self.lower.size)


def _triplets(M, r0: int, c0: int):
    """(rows, columns, values) of the nonzeros of ``M`` (dense or scipy-sparse), shifted by
    (r0, c0)."""
    if sp.issparse(M):
        C = M.tocoo()
        return C.row.astype(np.int64) + r0, C.col.astype(np.int64) + c0, np.asarray(C.data, dtype=float)
    M = np.asarray(M, dtype=float)
    r, c = np.nonzero(M)
    return r + r0, c + c0, M[r, c]


def _assemble(placed, shape) -> sp.csc_matrix:
    """The CSC matrix of ``shape`` holding each ``(M, r0, c0)`` of ``placed`` at (r0, c0)."""
    trip = [_triplets(M, r0, c0) for M, r0, c0 in placed]
    if not trip:
        return sp.csc_matrix(shape)
    r, c, v = (np.concatenate(t) for t in zip(*trip))
    return sp.csc_matrix((v, (r, c)), shape=shape)


class ChanceLP:
    r"""The chance-constraint LP family: risk allocation with the PWA quantile (5.15).

    Columns ``[x (n_x) | d (n_d) | risk columns | extra (n_e)]``; rows ``[chance rows (k) |
    PWA rows | extra linear rows | budget row]``. Minimising :attr:`risk_cost` (Σδ) gives
    the bound 1 − Σδ of Boole (5.7) with ℓ⁺ ≥ Φ⁻¹(1 − ·) (5.2). This is the one place where
    chance rows become LP rows: point methods (open loop), sets (x as columns, Alg. 6) and
    shields (open loop, fixed-gain affine, linearised obstacle rows) all build this class
    from :class:`ChanceRows`.

    Two exact forms of the PWA epigraph z_i ≥ ℓ⁺(δ_i) (5.10a):

    ``form="lambda"`` (default; 2–3× faster warm re-solves with HiGHS, measured on CWH and
    Dubins). ℓ⁺ interpolates the convex Φ⁻¹(1 − ·) at the knots z_0..z_K, so its epigraph
    over [δ_lb, max_delta] is the convex hull of the knot points plus the upward ray:
    δ_i = Σ_j λ_ij z_j, z_i ≥ Σ_j λ_ij ℓ⁺(z_j), λ_i ≥ 0, Σ_j λ_ij = 1 — substituted, this
    leaves one convexity row per random row; the risk columns are λ (row-major).

    ``form="epigraph"`` — (5.15) as printed: columns δ (in [δ_lb, max_delta]) and z, rows
    m_j δ_i − z_i ≤ −c_j per chord.

    ``form="incremental"`` — the same interpolant by increments: δ_i = z_0 + Σ_j y_ij with
    0 ≤ y_ij ≤ z_j − z_{j−1} and ℓ⁺ replaced by ℓ⁺(z_0) + Σ_j s_j y_ij (s_j the chords'
    slopes). Because ℓ⁺ is convex, any y gives a value ≥ ℓ⁺(δ_i) (equality when the pieces
    fill in order, which an optimum can always do), so the feasible (d, δ) are those of the
    λ form — without its convexity rows: about half the rows, boxed risk columns (the dual
    simplex flips their bounds in bulk). The constant Σ z_0 of Σδ is :attr:`risk_offset`
    (the budget row's bound is b − risk_offset). The shields' step LPs use it: measured on
    Dubins N = 50 (599 → 301 rows) the projection LP's median dual-simplex iterations fell
    from 79–93 to 41–47 and its run from 6.4–9.8 ms to 3.3–4.2 ms; on CWH 33 → 13
    iterations, 25–30 % less time; the same optimal values (measured to 1e-12, tested to 1e-9).

    Parameters
    ----------
    rows : ChanceRows
    pwa : PWAQuantile
    d_lower, d_upper : (n_d,) column bounds of d (±inf allowed)
    x_lower, x_upper : (n_x,) column bounds of x (default free)
    form : {"lambda", "epigraph"}
    budget_row : bool
        Add the row Σδ ≤ budget (upper bound 1 until set).
    extra_cols : int
        Extra columns (free, cost 0) for the caller's own rows/objective.
    extra_rows : sequence of LinearRows
    """

    def __init__(self, rows: ChanceRows, pwa: PWAQuantile, d_lower, d_upper, *, x_lower=None, x_upper=None,
                 form: str = "lambda", budget_row: bool = False, extra_cols: int = 0, extra_rows=()):
        if form not in ("lambda", "epigraph", "incremental"):
            raise ValueError(f"form: expected 'lambda', 'epigraph' or 'incremental', got {form!r}")
        self.rows, self.pwa, self.form = rows, pwa, form
        k, nd, nx = rows.n_rows, rows.n_d, rows.n_x
        rand = np.flatnonzero(rows.sigma > 0)
        self.random_rows, self.det_rows = rand, np.flatnonzero(~(rows.sigma > 0))
        Lr, K1 = rand.size, pwa.knots.size
        self.knot_values = np.asarray(pwa(pwa.knots), dtype=float)  # ℓ⁺(z_j) (margin included)
        self.chord_slopes = np.diff(self.knot_values) / np.diff(pwa.knots)  # s_j of the interpolant
        self.cols_x = slice(0, nx)
        self.cols_d = slice(nx, nx + nd)
        r0 = nx + nd
        n_risk = {"lambda": Lr * K1, "incremental": Lr * (K1 - 1)}.get(form, 2 * Lr)
        self.cols_risk = slice(r0, r0 + n_risk)
        #: Σδ minus the objective (and the budget row's activity): Σ z_0 in the incremental form
        self.risk_offset = float(Lr * pwa.knots[0]) if form == "incremental" else 0.0
        if form in ("lambda", "incremental"):
            self.cols_lambda, self.cols_delta, self.cols_z = slice(r0, r0 + n_risk), None, None
        else:
            self.cols_lambda = None
            self.cols_delta, self.cols_z = slice(r0, r0 + Lr), slice(r0 + Lr, r0 + 2 * Lr)
        e0 = r0 + n_risk
        self.cols_extra = slice(e0, e0 + int(extra_cols))
        ncol = self.n_cols = e0 + int(extra_cols)
        self.n_x, self.n_d, self.n_extra = nx, nd, int(extra_cols)
        # every block is placed as (matrix, first row, first column) and assembled in one COO
        # pass (scipy's hstack/vstack cost ~5 ms per LP; the obstacle shield builds one per step)
        placed, lo, hi = self._chance_block(k, nx)
        self.rows_chance = slice(0, k)
        A_risk, plo, phi, cost, col_lo, col_hi = self._risk_block(k, ncol)
        self.rows_pwa = slice(k, k + phi.size)
        placed.append((A_risk, k, 0))
        lo.append(plo)
        hi.append(phi)
        row = self.rows_pwa.stop
        self.rows_extra = []
        for er in extra_rows:
            placed += [(M, row, c0) for M, c0 in ((er.x, 0), (er.d, nx), (er.extra, e0)) if M is not None]
            lo.append(er.lower)
            hi.append(er.upper)
            self.rows_extra.append(slice(row, row + er.n_rows))
            row += er.n_rows
        self.risk_cost = cost
        if budget_row:
            placed.append((cost.reshape(1, -1), row, 0))
            lo.append(np.array([-np.inf]))
            hi.append(np.array([1.0 - self.risk_offset]))
            self.row_budget: Optional[int] = row
            row += 1
        else:
            self.row_budget = None
        self.n_rows = row
        self.A = _assemble(placed, (row, ncol))
        self.row_lower, self.row_upper = np.concatenate(lo), np.concatenate(hi)
        col_lo[self.cols_x] = -np.inf if x_lower is None else np.asarray(x_lower, float)
        col_hi[self.cols_x] = np.inf if x_upper is None else np.asarray(x_upper, float)
        col_lo[self.cols_d] = np.asarray(d_lower, float)
        col_hi[self.cols_d] = np.asarray(d_upper, float)
        self.col_lower, self.col_upper = col_lo, col_hi
        self.cost = cost.copy()

    # ---------------------------------------------------------------- assembly
    def _chance_block(self, k, nx):
        """Chance rows: c_iᵀd + a_iᵀx + σ_i (ℓ⁺ part on the risk columns) ≤ r_i (− margin);
        returns the placed blocks and the row bounds."""
        rows, rand, K1 = self.rows, self.random_rows, self.pwa.knots.size
        r0 = self.cols_risk.start
        if self.form == "lambda":  # σ_i ℓ⁺(z_j) on λ_ij                            (5.10a)
            rr = np.repeat(rand, K1)
            cc = np.arange(rand.size * K1)
            vv = np.repeat(rows.sigma[rand], K1) * np.tile(self.knot_values, rand.size)
            risk = sp.coo_matrix((vv, (rr, cc)), shape=(k, rand.size * K1))
        elif self.form == "incremental":  # σ_i s_j on y_ij (σ_i ℓ⁺(z_0) moves to the bound)
            K = K1 - 1
            rr = np.repeat(rand, K)
            cc = np.arange(rand.size * K)
            vv = np.repeat(rows.sigma[rand], K) * np.tile(self.chord_slopes, rand.size)
            risk = sp.coo_matrix((vv, (rr, cc)), shape=(k, rand.size * K))
        else:  # σ_i z_i
            risk = sp.coo_matrix((rows.sigma[rand], (rand, rand.size + np.arange(rand.size))),
                                 shape=(k, 2 * rand.size))
        placed = [(rows.x_coeffs, 0, 0)] if nx else []
        placed += [(rows.coeffs, 0, nx), (risk, 0, r0)]
        static = np.array(rows.rhs, dtype=float)
        static[self.det_rows] = hard_row_rhs(rows.rhs[self.det_rows])
        if self.form == "incremental":
            static[rand] -= rows.sigma[rand] * self.knot_values[0]
        self.chance_static = static
        return placed, [np.full(k, -np.inf)], [static.copy()]

    def _risk_block(self, k, ncol):
        """Convexity rows (λ form) or chord rows (epigraph form), cost Σδ, risk column bounds."""
        pwa, Lr, K1 = self.pwa, self.random_rows.size, self.pwa.knots.size
        r0 = self.cols_risk.start
        cost = np.zeros(ncol)
        col_lo, col_hi = np.full(ncol, -np.inf), np.full(ncol, np.inf)
        if self.form == "lambda":
            cc = r0 + np.arange(Lr * K1)
            A = sp.coo_matrix((np.ones(Lr * K1), (np.repeat(np.arange(Lr), K1), cc)), shape=(Lr, ncol))
            lo = hi = np.ones(Lr)
            col_lo[self.cols_lambda] = 0.0
            cost[self.cols_lambda] = np.tile(pwa.knots, Lr)
        elif self.form == "incremental":
            A = sp.coo_matrix((0, ncol))
            lo = hi = np.zeros(0)
            col_lo[self.cols_lambda] = 0.0
            col_hi[self.cols_lambda] = np.tile(np.diff(pwa.knots), Lr)
            cost[self.cols_lambda] = 1.0
        else:  # m_j δ_i − z_i ≤ −c_j                                                  (5.10)
            cols_d = self.cols_delta.start + np.arange(Lr)
            rr, cc, vv, hi = pwa_epigraph_rows(pwa, cols_d, self.cols_z.start + np.arange(Lr))
            A = sp.coo_matrix((vv, (rr, cc)), shape=(hi.size, ncol))
            lo = np.full(hi.size, -np.inf)
            col_lo[self.cols_delta], col_hi[self.cols_delta] = pwa.delta_lb, pwa.max_delta
            cost[self.cols_delta] = 1.0
        return A, np.array(lo, float), np.array(hi, float), cost, col_lo, col_hi

    # ---------------------------------------------------------------- data of a solve
    def chance_upper(self, offset=None) -> np.ndarray:
        """Upper bounds of the chance rows: r_i (− margin) − offset_i (e.g. offset = G Ā x0)."""
        if offset is None:
            return self.chance_static.copy()
        return self.chance_static - np.asarray(offset, dtype=float)

    def model(self, *, cost=None, options=None, time_limit=None):
        """A :class:`~sreach_gym.models.highs.LPModel` of this LP (minimise ``cost``, default Σδ)."""
        from sreach_gym.models.highs import LPModel

        return LPModel(self.A, self.cost if cost is None else cost, self.col_lower, self.col_upper,
                       self.row_lower, self.row_upper, options=options, time_limit=time_limit)

    def unpack(self, col_value):
        """``x``, ``d``, ``delta``, ``z`` (per random row) and ``extra`` of a solution vector."""
        v = np.asarray(col_value, dtype=float)
        if self.form == "lambda":
            lam = v[self.cols_lambda].reshape(self.random_rows.size, self.pwa.knots.size)
            delta, z = lam @ self.pwa.knots, lam @ self.knot_values
        elif self.form == "incremental":
            y = v[self.cols_lambda].reshape(self.random_rows.size, self.pwa.knots.size - 1)
            delta, z = self.pwa.knots[0] + y.sum(axis=1), self.knot_values[0] + y @ self.chord_slopes
        else:
            delta, z = v[self.cols_delta], v[self.cols_z]
        return {"x": v[self.cols_x], "d": v[self.cols_d], "delta": delta, "z": z, "extra": v[self.cols_extra]}


class ChanceOpenLP(ChanceLP):
    r"""The chance-open LP (5.15) of a problem: :class:`ChanceLP` with the open-loop tube rows.

    Columns ``[x0 (n, when x0_variable) | U (mN) | risk]``; U is bounded by the input box
    (column bounds) or by the input rows P U ≤ q (extra rows) when 𝒰 is not a box. With
    ``x0_variable=False`` only the tube rows' upper bounds depend on x0
    (:meth:`tube_row_upper`), so a cached solver changes only those bounds; with
    ``x0_variable=True`` (set methods, Alg. 6 / (5.18)–(5.20)) the rows carry G Ā in the x0
    columns and constant bounds.

    Parameters
    ----------
    problem : ReachProblem or ProblemData
    pwa_accuracy : float
        η of Alg. 5 (domain lower bound max(η / L / 10, 1e-8), L = all tube rows).
    x0_variable, budget_row, form : see :class:`ChanceLP`
    max_delta : float
        Upper end of each δ_i's domain (≤ 0.5).
    risk_model : {"gaussian", "moment", "unimodal"} or RiskModel, optional
        Whose quantile the PWA pieces over-approximate (default Gaussian, :mod:`.risk_models`).
    rows : ChanceRows, optional
        A (screened or mapped) version of the open-loop rows to use instead.
    extra_cols, extra_rows : see :class:`ChanceLP`
    """

    def __init__(self, problem, pwa_accuracy: float = 1e-3, *, x0_variable: bool = False,
                 budget_row: bool = False, max_delta: float = 0.5, form: str = "lambda", rows=None,
                 extra_cols: int = 0, extra_rows=(), risk_model=None):
        data = as_data(problem)
        self.data = data
        pwa = pwa_quantile(pwa_accuracy, max(data.L, 1), max_delta, risk_model)
        if rows is None:
            rows = ChanceRows.open_loop(data, x0_variable=x0_variable)
        extra_rows = list(extra_rows)
        has_input_rows = data.input_box is None and data.P.shape[0] > 0
        if has_input_rows:
            extra_rows.insert(0, LinearRows.make(np.full(data.P.shape[0], -np.inf), data.q, d=data.P))
        super().__init__(rows, pwa, data.input_lower, data.input_upper, form=form, budget_row=budget_row,
                         extra_cols=extra_cols, extra_rows=extra_rows)
        self.x0_variable = rows.n_x > 0
        self.cols_x0, self.cols_U, self.rows_tube = self.cols_x, self.cols_d, self.rows_chance
        k = self.rows_pwa.stop
        #: input rows P U ≤ q (empty when 𝒰 is a box: column bounds), and the caller's row blocks
        self.rows_input = self.rows_extra[0] if has_input_rows else slice(k, k)
        self.rows_user = self.rows_extra[1:] if has_input_rows else list(self.rows_extra)

    def tube_row_upper(self, x0) -> np.ndarray:
        """Upper bounds of the tube rows for a fixed x0: h − G(Ā x0 + E μ_W) (− margin)."""
        if self.x0_variable:
            return self.chance_upper()
        return self.chance_upper(self.data.GA @ np.asarray(x0, dtype=float))

    def to_highs(self, x0=None, **options):
        """A ``highspy.Highs`` holding this LP (minimise Σδ), with tube bounds for ``x0``.
        ``options`` are HiGHS options (defaults: :data:`~sreach_gym.models.highs.SIMPLEX_OPTIONS`)."""
        from sreach_gym.models.highs import SIMPLEX_OPTIONS

        opts = dict(SIMPLEX_OPTIONS)
        opts.update(options)
        upper = np.array(self.row_upper)
        if x0 is not None:
            upper[self.rows_tube] = self.tube_row_upper(x0)
        try:
            return highs_model(self.A, self.cost, self.col_lower, self.col_upper, self.row_lower, upper,
                               options=opts)
        except RuntimeError as exc:
            raise RuntimeError("HiGHS rejected the chance-open LP (passModel failed)") from exc

    def unpack(self, col_value):
        out = super().unpack(col_value)
        out["x0"] = out["x"] if self.x0_variable else None
        out["U"] = out["d"]
        return out

    def certificate(self, x0, U):
        """(bound, per-row risks) of an open-loop U from x0, recomputed a posteriori over ALL
        tube rows of the problem (:func:`pwa_risk`), never taken from the solver."""
        data = self.data
        risk = pwa_risk(data.open_loop_margins(x0, U), data.sigma_open, self.pwa)
        return max(0.0, 1.0 - float(np.sum(risk))), risk
