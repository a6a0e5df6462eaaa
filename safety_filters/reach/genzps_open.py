r"""``genzps-open``: open-loop synthesis by maximising Genz's estimate of P{X ∈ 𝒯} (§5.6.1).

For a Gaussian disturbance and an open-loop input U, the concatenated state
X = Ā x0 + H U + E W is Gaussian with mean μ_X(U) = Ā x0 + E μ_W + H U and a covariance
C_X = E C_W Eᵀ that does not depend on U (5.13). The objective (5.14a)

.. math::

    \max_{U \in \mathcal U^N}\ \mathbb P\{G X \le h\}
    = \mathbb P\{G E W \le h - G(\bar A x_0 + H U)\}

is a Gaussian integral over a polytope, computed by Genz's quasi-Monte Carlo method
(:mod:`safety_filters.reach.genz`), and U ↦ P is log-concave (Theorem 9b), so
−log P is minimised.

Improvement over SReachTools (``SReachPointGpO``)
--------------------------------------------------
SReachTools hands the *noisy* estimate (fresh QMC points at every call) to MATLAB's
derivative-free ``patternsearch``. Here the QMC points and the variable ordering are frozen
during the optimisation (common random numbers,
:meth:`~safety_filters.reach.genz.GaussianPolytopeIntegrator.fixed_points`): the estimate
p̂(μ) is then a deterministic, piecewise-smooth function of the mean, its exact gradient
∇_μ p̂ is available by reverse-mode differentiation, and by the chain rule
∇_U(−log p̂) = −Hᵀ∇_μ p̂ / p̂. A quasi-Newton SQP method (``scipy.optimize.minimize``,
SLSQP by default; ``trust-constr`` on request) with the linear constraints U ∈ 𝒰^N (as
bounds when 𝒰 is a box) then needs tens of evaluations instead of thousands. The final U is
re-evaluated with **fresh** points at the requested accuracy, so the reported estimate is not
biased by the optimisation over the frozen points.

Steps
-----
1. Initial U: chance-open's solution (the LP (5.15)) when :mod:`.chance_open` is available and
   succeeds; otherwise the L1-slack LP of SReachTools (min Σ s s.t. G μ_X(U) ≤ h + s, s ≥ 0,
   U ∈ 𝒰^N), solved with HiGHS.
2. Fixed-points estimator with as many points as the adaptive integrator needs at the
   initial U to reach ``opt_accuracy`` (at least ``min_points``).
3. Minimise f(U) = −log(min(thresh, p̂(U))) (SReachTools also floors p̂ at the accuracy,
   which flattens the objective; here the exact log is kept, floored only at 1e-300).
4. Fresh-point evaluation at ``accuracy``.

The result is an **approximation** (``is_lower_bound=False``): ``probability`` is the
estimate, ``error`` its 3-standard-error estimate, ``extra['conservative']`` = estimate −
error.
"""

from __future__ import annotations

import time
import warnings
import weakref
from typing import Optional

import numpy as np
from scipy import optimize

from sreach_gym.models import AffineController
from sreach_gym.models.validation import as_generator, as_vector, check_positive_int

from .genz import AccuracyWarning, GaussianPolytopeIntegrator
from .particle_open import _highs_lp, _restore_input_feasibility
from .result import PointResult, Status

__all__ = ["solve", "l1_slack_input"]

_LOG_FLOOR = 1e-300
_CACHE: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()


class _Data:
    """Everything that does not depend on x0 (cached per problem)."""

    def __init__(self, problem):
        Abar, H, E = problem.lifted()
        G, h, _ = problem.tube_constraints()
        Wrv = problem.disturbance_W()
        self.Abar, self.H, self.E = np.asarray(Abar), np.asarray(H), np.asarray(E)
        self.G, self.h = np.asarray(G, dtype=float), np.asarray(h, dtype=float)
        self.mu_EW = self.E @ np.asarray(Wrv.mean)
        cov = self.E @ np.asarray(Wrv.cov) @ self.E.T
        self.cov = 0.5 * (cov + cov.T)
        self.P, self.q = problem.input_constraints()
        self.integrator = GaussianPolytopeIntegrator(self.G, self.cov)
        m, N = problem.input_dim, problem.horizon
        box = problem.system.input_set.box_bounds()
        self.box = box
        if box is not None:
            lo, hi = np.tile(box[0], N), np.tile(box[1], N)
        else:
            blo, bhi = problem.system.input_set.bounding_box()
            lo, hi = np.tile(blo, N), np.tile(bhi, N)
        self.lo, self.hi = lo, hi
        finite = np.isfinite(lo) & np.isfinite(hi) & (hi > lo)
        self.centre = np.where(finite, 0.5 * (lo + hi), 0.0)
        self.scale = np.where(finite, 0.5 * (hi - lo), 1.0)


def _data(problem) -> _Data:
    d = _CACHE.get(problem)
    if d is None:
        d = _Data(problem)
        try:
            _CACHE[problem] = d
        except TypeError:  # pragma: no cover
            pass
    return d


# --------------------------------------------------------------------------------------------
# initial input: chance-open, else the L1-slack LP
# --------------------------------------------------------------------------------------------
def l1_slack_input(problem, x0) -> Optional[np.ndarray]:
    r"""SReachTools' fallback start (§3.5 step 1): argmin Σ_i s_i s.t. G μ_X(U) ≤ h + s, s ≥ 0,
    P U ≤ q, by HiGHS. Returns ``None`` if HiGHS fails."""
    d = _data(problem)
    x0 = np.asarray(x0, dtype=float)
    GH = d.G @ d.H
    L, mN = GH.shape
    nin = d.P.shape[0]
    A = np.zeros((L + nin, mN + L))
    A[:L, :mN] = GH
    A[:L, mN:] = -np.eye(L)
    if nin:
        A[L:, :mN] = d.P
    ub = np.concatenate([d.h - d.G @ (d.Abar @ x0 + d.mu_EW), np.asarray(d.q, dtype=float)])
    c = np.concatenate([np.zeros(mN), np.ones(L)])
    lo = np.concatenate([np.full(mN, -np.inf), np.zeros(L)])
    x = _highs_lp(c, A, ub, lo, np.full(mN + L, np.inf))
    return None if x is None else x[:mN]


def _chance_open_input(problem, x0):
    """(U, certificate) from chance-open, or (None, reason)."""
    try:
        from .chance_open import solve as chance_open_solve
    except ImportError as exc:
        return None, f"chance-open unavailable ({exc})"
    try:
        res = chance_open_solve(problem, x0)
    except Exception as exc:  # a failing initialiser must not stop genzps
        return None, f"chance-open raised {type(exc).__name__}: {exc}"
    if res is None or not res.success or res.controller is None:
        return None, f"chance-open did not succeed ({getattr(res, 'status', '?')})"
    return np.array(res.controller.d, dtype=float), float(res.probability)


# --------------------------------------------------------------------------------------------
# the solver
# --------------------------------------------------------------------------------------------
def _check_float(x, name, lo, hi, lo_open=True, hi_open=True):
    try:
        v = float(x)
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name}: expected a number, got {x!r}") from exc
    ok = np.isfinite(v) and (v > lo if lo_open else v >= lo) and (v < hi if hi_open else v <= hi)
    if not ok:
        interval = f"{'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
        raise ValueError(f"{name}: expected a number in {interval}, got {x!r}")
    return v


def solve(
    problem,
    x0,
    accuracy: float = 5e-2,
    thresh: float = 1.0,
    rng=None,
    max_iter: int = 100,
    *,
    init="auto",
    optimizer: str = "SLSQP",
    opt_accuracy: Optional[float] = None,
    min_points: int = 2560,
    max_points: int = 1 << 17,
    tol: Optional[float] = None,
    **opts,
) -> PointResult:
    r"""Maximise Genz's estimate of P{X ∈ 𝒯} over open-loop U ∈ 𝒰^N (5.14), Gaussian only.

    Parameters
    ----------
    problem : ReachProblem
        Must have a Gaussian disturbance.
    x0 : (n,) array
        Initial state (``sreach_point`` has already checked x0 ∈ T_0).
    accuracy : float in (0, 1)
        Target error (3 standard errors) of the final, fresh-point estimate (SReachTools'
        ``desired_accuracy``, default 5e-2; ``desired_accuracy=`` is accepted as an alias).
    thresh : float in (0, 1]
        The objective is −log min(thresh, p̂): the search stops improving once p̂ ≥ thresh
        (SReachTools' option; must be ≥ accuracy).
    rng : numpy.random.Generator, int or None
        Source of the QMC randomisations (frozen points and fresh points).
    max_iter : int
        Iteration limit of the optimiser.
    init : {"auto", "chance-open", "l1-slack"} or (mN,) array
        Initial U: ``"auto"`` tries chance-open and falls back to the L1-slack LP.
    optimizer : {"SLSQP", "trust-constr"}
        ``scipy.optimize.minimize`` method.
    opt_accuracy : float, optional
        Accuracy at the initial U that fixes the number of frozen points (default
        ``min(accuracy / 2, 1e-2)``).
    min_points, max_points : int
        Bounds on the number of frozen points (all randomisations together).
    tol : float, optional
        Optimiser tolerance on the objective −log p̂ (default ``1e-3 * accuracy``: changes
        far below the estimate's own error are not worth iterations).

    Returns
    -------
    PointResult
        ``probability``: fresh-point estimate at the optimal U; ``error``: its error;
        ``is_lower_bound=False``; ``extra``: ``conservative`` (estimate − error),
        ``iterations``, ``evaluations`` (value-and-gradient calls), ``n_points_opt``,
        ``n_points_final``, ``init`` (which start), ``initial_estimate`` (frozen-point p̂ at
        the start), ``optimised_estimate`` (frozen-point p̂ at the optimum),
        ``optimizer_message``, ``chance_open_bound`` (when chance-open gave the start).

    Raises
    ------
    ValueError
        For a non-Gaussian disturbance (use ``particle-open`` / ``voronoi-open``), bad
        option values, or unknown options (named).
    """
    t0 = time.perf_counter()
    if "desired_accuracy" in opts:
        accuracy = opts.pop("desired_accuracy")
    opts.pop("PSoptions", None)  # SReachTools' pattern-search options have no meaning here
    opts.pop("verbose", None)
    if opts:
        raise ValueError(
            f"{', '.join(sorted(opts))}: unknown option(s) for genzps-open (known: accuracy, "
            "thresh, rng, max_iter, init, optimizer, opt_accuracy, min_points, max_points, tol, "
            "desired_accuracy)"
        )
    dist = problem.system.disturbance
    if dist is None or not getattr(dist, "is_gaussian", False):
        kind = "none" if dist is None else type(dist).__name__
        raise ValueError(
            f"problem: genzps-open needs a Gaussian disturbance (got {kind}); use particle-open "
            "or voronoi-open for other disturbances"
        )
    if not problem.input_dim:
        raise ValueError("problem: the system has no inputs; use sreach_fwd for uncontrolled systems")
    accuracy = _check_float(accuracy, "accuracy", 0.0, 1.0)
    thresh = _check_float(thresh, "thresh", 0.0, 1.0, hi_open=False)
    if thresh < accuracy:
        raise ValueError(f"thresh: expected thresh >= accuracy ({accuracy:g}), got {thresh!r}")
    max_iter = check_positive_int(max_iter, "max_iter")
    opt_accuracy = min(accuracy / 2, 1e-2) if opt_accuracy is None else _check_float(
        opt_accuracy, "opt_accuracy", 0.0, 1.0)
    min_points = check_positive_int(min_points, "min_points")
    max_points = check_positive_int(max_points, "max_points")
    if max_points < min_points:
        raise ValueError(f"max_points: expected >= min_points ({min_points}), got {max_points}")
    tol = 1e-3 * accuracy if tol is None else _check_float(tol, "tol", 0.0, np.inf)
    if optimizer not in ("SLSQP", "trust-constr"):
        raise ValueError(f"optimizer: expected 'SLSQP' or 'trust-constr', got {optimizer!r}")
    x0 = problem.check_initial_state(x0)
    gen = as_generator(rng)
    d = _data(problem)
    mN = d.H.shape[1]
    mu_free = d.Abar @ x0 + d.mu_EW
    extra = {}

    # ---- 1. initial U -----------------------------------------------------------------
    U0, init_used = None, None
    if isinstance(init, str):
        if init not in ("auto", "chance-open", "l1-slack"):
            raise ValueError(f"init: expected 'auto', 'chance-open', 'l1-slack' or an array, got {init!r}")
        if init in ("auto", "chance-open"):
            U0, info = _chance_open_input(problem, x0)
            if U0 is not None:
                init_used = "chance-open"
                extra["chance_open_bound"] = info
            else:
                extra["chance_open_unavailable"] = info
                if init == "chance-open":
                    warnings.warn(f"init: {info}; using the L1-slack LP", RuntimeWarning, stacklevel=2)
        if U0 is None:
            U0 = l1_slack_input(problem, x0)
            init_used = "l1-slack"
    else:
        U0 = as_vector(init, "init", dim=mN)
        if np.any(d.P @ U0 > d.q + 1e-9):
            raise ValueError("init: the given U violates the input constraints P U <= q")
        init_used = "given"
    extra["init"] = init_used
    if U0 is None:
        return _fail(problem, x0, Status.SOLVER_FAILED, "HiGHS failed on the L1-slack LP (initial U)", t0, extra)
    U0 = _restore_input_feasibility(np.clip(U0, d.lo, d.hi) if d.box is not None else U0, problem)

    # ---- 2. frozen points ----------------------------------------------------------------
    integ = d.integrator
    mean0 = mu_free + d.H @ U0
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", AccuracyWarning)
            r0 = integ.probability(mean0, d.h, accuracy=opt_accuracy, min_points=min_points,
                                   max_points=max_points, rng=gen)
        n_opt = int(min(max(r0.n_points, min_points), max_points))
        fixed = integ.fixed_points(n_opt, rng=gen, mean=mean0, h=d.h)
    except Exception as exc:  # never raise from inside the integrator
        return _fail(problem, x0, Status.SOLVER_FAILED,
                     f"Genz integration failed at the initial U: {type(exc).__name__}: {exc}", t0, extra)

    n_eval = [0]
    cache = {}

    def value_grad(v):
        U = d.centre + d.scale * v
        key = v.tobytes()
        if key in cache:
            return cache[key]
        n_eval[0] += 1
        out, g_mu = fixed.value_and_grad(mu_free + d.H @ U, d.h, wrt="mean")
        p = float(out.probability)
        if p >= thresh:
            val, grad = -np.log(thresh), np.zeros(mN)
        elif p <= _LOG_FLOOR:
            val, grad = -np.log(_LOG_FLOOR), np.zeros(mN)
        else:
            val = -np.log(p)
            grad = -(d.H.T @ np.asarray(g_mu)) / p * d.scale
        cache.clear()
        cache[key] = (val, grad, p)
        return cache[key]

    v0 = (U0 - d.centre) / d.scale
    try:
        f0, _, p_init = value_grad(v0)
    except Exception as exc:  # never raise from inside the integrator
        return _fail(problem, x0, Status.SOLVER_FAILED,
                     f"Genz gradient failed at the initial U: {type(exc).__name__}: {exc}", t0, extra)
    extra["initial_estimate"] = p_init

    # ---- 3. optimise -------------------------------------------------------------------
    fun = lambda v: value_grad(v)[0]  # noqa: E731
    jac = lambda v: value_grad(v)[1]  # noqa: E731
    bounds = None
    constraints = []
    if d.box is not None:
        lo_v = np.where(np.isfinite(d.lo), (d.lo - d.centre) / d.scale, -np.inf)
        hi_v = np.where(np.isfinite(d.hi), (d.hi - d.centre) / d.scale, np.inf)
        bounds = optimize.Bounds(lo_v, hi_v)
    else:
        # P (c + s v) <= q  <=>  (P diag(s)) v <= q - P c
        Pv = d.P * d.scale[None, :]
        qv = d.q - d.P @ d.centre
        constraints = [optimize.LinearConstraint(Pv, -np.inf, qv)]
    iterations, message, status = 0, "", Status.OPTIMAL
    v_best = v0
    if p_init >= thresh:
        message = "the initial U already reaches thresh"
    elif p_init <= _LOG_FLOOR:
        status = Status.NOT_CONVERGED
        message = "the estimate is 0 at the initial U, so there is no gradient to follow"
    else:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                if optimizer == "SLSQP":
                    res = optimize.minimize(
                        fun, v0, jac=jac, method="SLSQP", bounds=bounds,
                        constraints=[{"type": "ineq", "fun": (lambda v, c=c: c.ub - c.A @ v),
                                      "jac": (lambda v, c=c: -c.A)} for c in constraints],
                        options=dict(maxiter=max_iter, ftol=tol),
                    )
                else:
                    res = optimize.minimize(
                        fun, v0, jac=jac, method="trust-constr", bounds=bounds,
                        constraints=constraints, hess=optimize.BFGS(),
                        options=dict(maxiter=max_iter, gtol=tol, xtol=1e-10),
                    )
            iterations = int(getattr(res, "nit", 0) or 0)
            message = str(res.message)
            if res.success:
                status = Status.OPTIMAL
            else:
                status = Status.NOT_CONVERGED
            if np.all(np.isfinite(res.x)) and value_grad(res.x)[0] <= f0:
                v_best = np.asarray(res.x, dtype=float)
        except Exception as exc:  # never raise from inside the solver; keep the start
            status = Status.NOT_CONVERGED
            message = f"optimiser raised {type(exc).__name__}: {exc}; the initial U is returned"
    U = _restore_input_feasibility(d.centre + d.scale * v_best, problem, anchor=U0)

    # ---- 4. fresh evaluation -----------------------------------------------------------
    try:
        p_opt = value_grad((U - d.centre) / d.scale)[2]
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", AccuracyWarning)
            final = integ.probability(mu_free + d.H @ U, d.h, accuracy=accuracy, rng=gen)
    except Exception as exc:  # never raise from inside the integrator
        return _fail(problem, x0, Status.SOLVER_FAILED,
                     f"Genz integration failed at the optimised U: {type(exc).__name__}: {exc}", t0, extra)
    est, err = float(final.probability), float(final.error)
    if any(issubclass(w.category, AccuracyWarning) for w in caught):
        message += f"; final accuracy {accuracy:g} not reached (error {err:.3g})"
    extra.update(
        conservative=max(est - err, 0.0),
        iterations=iterations,
        evaluations=n_eval[0],
        n_points_opt=fixed.n_points,
        n_points_final=int(final.n_points),
        optimised_estimate=p_opt,
        optimizer=optimizer,
        optimizer_message=message,
    )
    ctrl = AffineController.open_loop(U, problem.input_dim, problem.disturbance_dim)
    return PointResult(
        probability=est,
        is_lower_bound=False,
        controller=ctrl,
        status=status,
        solve_time=time.perf_counter() - t0,
        method="genzps-open",
        x0=x0,
        problem=problem,
        error=err,
        message=f"Genz estimate {est:.4f} ± {err:.2g} (fresh points); {message}",
        extra=extra,
    )


def _fail(problem, x0, status, message, t0, extra):
    return PointResult(
        probability=0.0,
        is_lower_bound=False,
        controller=None,
        status=status,
        solve_time=time.perf_counter() - t0,
        method="genzps-open",
        x0=x0,
        problem=problem,
        error=None,
        message=message,
        extra=extra,
    )
