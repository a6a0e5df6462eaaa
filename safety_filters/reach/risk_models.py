r"""Risk models: the bound on one chance row's violation probability that a certificate uses.

A chance row is ``g_iᵀX ≤ h_i`` with X affine in the disturbance; with m_i = h_i − g_iᵀμ_X (its
margin) and σ_i its standard deviation, the row is violated with probability
P{ξ_i ≥ z_i}, ξ_i = (g_iᵀX − g_iᵀμ_X)/σ_i (mean 0, variance 1), z_i = m_i/σ_i. A *risk model*
is a function T with P{ξ_i ≥ z} ≤ T(z) for every law of the family it names; Boole (5.7) then
bounds the failure probability by Σ_i T(z_i), and enforcing a row with risk δ_i means
z_i ≥ T⁻¹(δ_i) — the quantile that replaces Φ⁻¹(1 − δ) in (5.15) and in the PWA
over-approximation (5.2)–(5.5).

``"gaussian"`` — ξ_i ~ N(0, 1): T(z) = Φ(−z) (exact), T⁻¹(δ) = Φ⁻¹(1 − δ). Convex for z ≥ 0,
    quantile convex on (0, 1/2].
``"moment"`` — any law with the given mean and covariance (one-sided Chebyshev, Cantelli):
    P{ξ ≥ z} ≤ 1/(1 + z²) for z ≥ 0, tight (a two-point law attains it); T⁻¹(δ) = √((1 − δ)/δ).
``"unimodal"`` — every gᵀX unimodal (one-sided Vysochanskij–Petunin, Mercadier & Strobel
    2021): P{ξ ≥ z} ≤ 4/(9(1 + z²)) for z² ≥ 5/3 and 4/(3(1 + z²)) − 1/3 for 0 ≤ z² < 5/3;
    T⁻¹(δ) = √(4/(9δ) − 1) for δ ≤ 1/6 and √(3(1 − δ)/(1 + 3δ)) above.
    Condition, checked from the random vector's type
    (:attr:`~sreach_gym.models.RandomVector.unimodal_functionals`): the disturbance is built by
    affine maps, independent concatenations and independent sums from log-concave laws
    (every linear functional of a log-concave law is log-concave, hence unimodal — Prékopa)
    and from vectors of independent symmetric unimodal coordinates (a sum of independent
    symmetric unimodal variables is symmetric unimodal — Wintner); a log-concave law convolved
    with a unimodal one stays unimodal (Ibragimov: log-concave laws are strongly unimodal), so
    every tube row's gᵀX (a sum over the horizon of such functionals) is unimodal.

The risk a certificate or a shield's budget accounts is the bound itself, :meth:`RiskModel.tail`
(1 for z ≤ 0): for the moment model it is exactly the supremum of P{ξ ≥ z} over the laws with
those moments, which is what the shields' carried-slack argument needs
(:mod:`safety_filters.shields.base`). The two distribution-free bounds are convex in z only for
z ≥ 1/√3 (where they are ≤ 3/4 and ≤ 2/3); the step *solvers* work on
:meth:`RiskModel.tail_convex`, the bound's tangent at 1/√3 continued linearly below it — above
the bound there (the bound is concave on [0, 1/√3] and the tangent exceeds 1 below 0), convex
and strictly decreasing everywhere, so a plan the solver finds within budget is within budget
by the bound too, and the solver's gradient never vanishes. The quantiles are convex on
(0, max_delta] with max_delta = 1/2, the PWA domain.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Optional

import numpy as np
from scipy.special import ndtr, ndtri

__all__ = [
    "RiskModel",
    "RISK_MODELS",
    "GAUSSIAN",
    "MOMENT",
    "UNIMODAL",
    "ModelMismatchWarning",
    "get_risk_model",
    "default_risk_model",
    "resolve_risk_model",
]


class ModelMismatchWarning(UserWarning):
    """The Gaussian risk model was asked for on a disturbance that is not Gaussian: its numbers
    are then not certificates of that disturbance."""


_ZC = 1.0 / math.sqrt(3.0)  # the distribution-free bounds are convex for z ≥ 1/√3


@dataclass(frozen=True)
class RiskModel:
    r"""One risk model (module docstring): the per-row bound T(z) and its quantile T⁻¹(δ).

    Attributes
    ----------
    name : {"gaussian", "moment", "unimodal"}
    code : int
        The model's number in the compiled kernels (0, 1, 2).
    max_delta : float
        The quantile is convex on (0, max_delta] (the PWA domain's right end).
    exact : bool
        Whether T is the violation probability itself (Gaussian) rather than a bound over a
        family of laws.
    assumption : str
        The family of laws the bound holds for, in words.
    """

    name: str
    code: int
    max_delta: float
    exact: bool
    assumption: str

    # ------------------------------------------------------------------ T(z) and derivatives
    def _bound(self, z):
        """The distribution-free bound's formula for z ≥ 0 (Cantelli, or VP's two pieces)."""
        with np.errstate(over="ignore", invalid="ignore"):
            u = 1.0 + z * z
            if self.code == 1:
                return 1.0 / u
            return np.where(z * z >= 5.0 / 3.0, 4.0 / (9.0 * u), 4.0 / (3.0 * u) - 1.0 / 3.0)

    def tail(self, z):
        """T(z): the bound on P{ξ ≥ z} for a standardised row ξ (vectorised; 1 for z ≤ 0 for the
        distribution-free models) — the risk that certificates and budgets account."""
        z = np.asarray(z, dtype=float)
        if self.code == 0:
            with np.errstate(over="ignore"):
                return ndtr(-z)
        return np.where(z > 0, self._bound(z), 1.0)

    def tail_convex(self, z):
        """The step solvers' convex surrogate of :meth:`tail` (≥ it; equal for z ≥ 1/√3)."""
        z = np.asarray(z, dtype=float)
        if self.code == 0:
            with np.errstate(over="ignore"):
                return ndtr(-z)
        t0, s0 = self._tangent
        with np.errstate(invalid="ignore"):
            return np.where(z >= _ZC, self._bound(z), t0 + s0 * (z - _ZC))

    def tail_grad(self, z):
        """d/dz of :meth:`tail_convex` (< 0 everywhere)."""
        z = np.asarray(z, dtype=float)
        if self.code == 0:
            return -np.exp(-0.5 * z * z) / math.sqrt(2.0 * math.pi)
        u = 1.0 + z * z
        if self.code == 1:
            core = -2.0 * z / (u * u)
        else:
            core = np.where(z * z >= 5.0 / 3.0, -8.0 * z / (9.0 * u * u), -8.0 * z / (3.0 * u * u))
        return np.where(z >= _ZC, core, self._tangent[1])

    def tail_hessian(self, z):
        """d²/dz² of :meth:`tail_convex` (≥ 0; 0 on the linear continuation)."""
        z = np.asarray(z, dtype=float)
        if self.code == 0:
            return z * np.exp(-0.5 * z * z) / math.sqrt(2.0 * math.pi)
        u = 1.0 + z * z
        core = (6.0 * z * z - 2.0) / u**3
        if self.code == 2:
            core = core * np.where(z * z >= 5.0 / 3.0, 4.0 / 9.0, 4.0 / 3.0)
        return np.where(z >= _ZC, core, 0.0)

    @property
    def _tangent(self):
        """(T(1/√3), T'(1/√3)) of the distribution-free bounds: (3/4, −3√3/8), (2/3, −√3/2)."""
        if self.code == 1:
            return 0.75, -3.0 * math.sqrt(3.0) / 8.0
        return 2.0 / 3.0, -math.sqrt(3.0) / 2.0

    # ------------------------------------------------------------------ T⁻¹(δ)
    def quantile(self, delta):
        """T⁻¹(δ) on (0, max_delta]: the least standardised margin whose bound is ≤ δ."""
        d = np.asarray(delta, dtype=float)
        if self.code == 0:
            return -ndtri(d)
        with np.errstate(divide="ignore", invalid="ignore"):
            if self.code == 1:
                return np.sqrt((1.0 - d) / d)
            return np.where(d <= 1.0 / 6.0, np.sqrt(4.0 / (9.0 * d) - 1.0), np.sqrt(3.0 * (1.0 - d) / (1.0 + 3.0 * d)))

    def quantile_hessian(self, delta):
        r"""d²T⁻¹/dδ² (positive on (0, max_delta]); sets the PWA knots of Alg. 5 (5.5)."""
        d = np.asarray(delta, dtype=float)
        if self.code == 0:
            y = -ndtri(d)
            return 2.0 * math.pi * y * np.exp(y * y)
        # T⁻¹ = √u(δ):  (√u)'' = u''/(2√u) − u'²/(4 u^{3/2})
        if self.code == 1:
            u, u1, u2 = 1.0 / d - 1.0, -1.0 / d**2, 2.0 / d**3
        else:
            low = d <= 1.0 / 6.0
            u = np.where(low, 4.0 / (9.0 * d) - 1.0, 3.0 * (1.0 - d) / (1.0 + 3.0 * d))
            u1 = np.where(low, -4.0 / (9.0 * d**2), -12.0 / (1.0 + 3.0 * d) ** 2)
            u2 = np.where(low, 8.0 / (9.0 * d**3), 72.0 / (1.0 + 3.0 * d) ** 3)
        su = np.sqrt(u)
        return u2 / (2.0 * su) - u1 * u1 / (4.0 * su * u)

    @property
    def kinks(self):
        """Risks where the quantile's second derivative jumps (PWA knots are put there)."""
        return (1.0 / 6.0,) if self.code == 2 else ()

    def __repr__(self) -> str:
        return f"RiskModel({self.name!r})"

    def __reduce__(self):  # the three models are singletons: unpickle to the same object
        return (get_risk_model, (self.name,))


GAUSSIAN = RiskModel("gaussian", 0, 0.5, True, "i.i.d. Gaussian disturbances of the stated mean and covariance")
MOMENT = RiskModel("moment", 1, 0.5, False,
                   "independent disturbances of the stated mean and covariance, any law (one-sided Chebyshev-Cantelli)")
UNIMODAL = RiskModel("unimodal", 2, 0.5, False,
                     "independent disturbances of the stated mean and covariance whose every linear functional is "
                     "unimodal (log-concave laws, independent symmetric unimodal coordinates; one-sided "
                     "Vysochanskij-Petunin)")

#: The risk models by name.
RISK_MODELS = {m.name: m for m in (GAUSSIAN, MOMENT, UNIMODAL)}


def get_risk_model(name) -> RiskModel:
    """The :class:`RiskModel` of a name (or the model itself); ``ValueError`` naming
    ``risk_model`` otherwise."""
    if isinstance(name, RiskModel):
        return name
    if isinstance(name, str) and name in RISK_MODELS:
        return RISK_MODELS[name]
    raise ValueError(f"risk_model: expected one of {sorted(RISK_MODELS)}, got {name!r}")


def _finite_cov(dist) -> bool:
    try:
        return bool(np.all(np.isfinite(np.asarray(dist.cov, dtype=float))))
    except Exception:  # noqa: BLE001 - a law without a covariance
        return False


def default_risk_model(dist, *, feedback_safe: bool = False) -> RiskModel:
    """The tightest valid model for a disturbance: Gaussian for Gaussian (or none), unimodal
    where every linear functional is unimodal (not for shields, ``feedback_safe=True``: see
    :func:`resolve_risk_model`), the moment model otherwise."""
    if dist is None or getattr(dist, "is_gaussian", False):
        return GAUSSIAN
    if not _finite_cov(dist):
        raise ValueError(f"disturbance: {type(dist).__name__} has no finite covariance; no risk model applies")
    if not feedback_safe and getattr(dist, "unimodal_functionals", False):
        return UNIMODAL
    return MOMENT


def resolve_risk_model(dist, risk_model=None, *, feedback_safe: bool = False, what: str = "this method") -> RiskModel:
    """The risk model a method uses for a disturbance: ``risk_model`` (a name, a model or
    None = :func:`default_risk_model`), checked against the law.

    * ``"gaussian"`` on a non-Gaussian law: :class:`ModelMismatchWarning` (its numbers are
      then the Gaussian law's, not a certificate of this disturbance).
    * ``"unimodal"`` needs :attr:`unimodal_functionals` of the law (``ValueError`` otherwise),
      and is refused where ``feedback_safe`` (the shields' carried slack needs a bound that is
      the supremum over a family closed under one-step conditioning and mixing; the unimodal
      family is not closed under mixing, so Vysochanskij–Petunin is used only for fixed
      controllers).
    * ``"moment"`` needs a finite covariance.
    """
    if risk_model is None:
        return default_risk_model(dist, feedback_safe=feedback_safe)
    model = get_risk_model(risk_model)
    gaussian = dist is None or getattr(dist, "is_gaussian", False)
    if model is GAUSSIAN and not gaussian:
        warnings.warn(
            f"risk_model='gaussian' on a {type(dist).__name__} disturbance: the bounds are those of a Gaussian "
            "of the same covariance, not certificates of this law (use 'moment' or 'unimodal')",
            ModelMismatchWarning, stacklevel=3)
    if model is UNIMODAL:
        if feedback_safe:
            raise ValueError(
                f"risk_model: 'unimodal' (Vysochanskij-Petunin) is not valid for {what}: the carried-slack argument "
                "needs a family closed under mixing, which the unimodal laws are not; use 'moment'")
        if not gaussian and not getattr(dist, "unimodal_functionals", False):
            raise ValueError(
                f"risk_model: 'unimodal' needs every linear functional of the disturbance to be unimodal "
                f"(log-concave or independent symmetric unimodal coordinates); {type(dist).__name__} is not known "
                "to be; use 'moment'")
    if model is not GAUSSIAN and dist is not None and not _finite_cov(dist):
        raise ValueError(f"disturbance: {type(dist).__name__} has no finite covariance; no risk model applies")
    return model


def model_of(risk_model) -> RiskModel:
    """``risk_model`` (a model or its name) or the Gaussian model for None (the default of
    every low-level function)."""
    if risk_model is None:
        return GAUSSIAN
    return risk_model if isinstance(risk_model, RiskModel) else get_risk_model(risk_model)
