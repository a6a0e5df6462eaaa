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
1. Initial U: chance-open's solution (the LP (5.15)) when
   :mod:`~safety_filters.reach.chance_open` is available and succeeds; otherwise the L1-slack
   LP of SReachTools (min Σ s s.t. G μ_X(U) ≤ h + s, s ≥ 0, U ∈ 𝒰^N), solved with HiGHS.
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
from dataclasses import dataclass
from typing import Optional

import numpy as np
from scipy import optimize

from sreach_gym.models import AffineController
from sreach_gym.models.highs import solve_lp
from sreach_gym.models.validation import as_generator, as_vector, check_positive_int

from .chance import as_data
from .genz import AccuracyWarning, GaussianPolytopeIntegrator
from .inputs import restore_input_feasibility
from .result import PointResult, Status, outside_initial_set

__all__ = ["solve", "l1_slack_input"]

METHOD = "genzps-open"
_LOG_FLOOR = 1e-300


def _integrator(data) -> GaussianPolytopeIntegrator:
    """Genz's integrator of P{G X ≤ h} for cov X = E S_W (E S_W)ᵀ (kept with the data)."""
    return data.memo("genz-integrator", lambda: GaussianPolytopeIntegrator(data.G, data.cov_X))


@dataclass(frozen=True)
class _Scaling:
    """U = centre + scale · v: the optimiser works in the input box's unit coordinates."""

    lo: np.ndarray
    hi: np.ndarray
    centre: np.ndarray
    scale: np.ndarray

    @classmethod
    def of(cls, problem, data):
        if data.input_box is not None:
            lo, hi = data.input_lower, data.input_upper
        else:
            blo, bhi = problem.system.input_set.bounding_box()
            lo, hi = np.tile(blo, data.N), np.tile(bhi, data.N)
        finite = np.isfinite(lo) & np.isfinite(hi) & (hi > lo)
        return cls(lo, hi, np.where(finite, 0.5 * (lo + hi), 0.0), np.where(finite, 0.5 * (hi - lo), 1.0))


# --------------------------------------------------------------------------------------------
# initial input: chance-open, else the L1-slack LP
# --------------------------------------------------------------------------------------------
def l1_slack_input(problem, x0) -> Optional[np.ndarray]:
    r"""SReachTools' fallback start (§3.5 step 1): argmin Σ_i s_i s.t. G μ_X(U) ≤ h + s, s ≥ 0,
    P U ≤ q, by HiGHS. Returns ``None`` if HiGHS fails."""
    d = as_data(problem)
    x0 = np.asarray(x0, dtype=float)
    L, mN = d.GH.shape
    nin = d.P.shape[0]
    A = np.zeros((L + nin, mN + L))
    A[:L, :mN] = d.GH
    A[:L, mN:] = -np.eye(L)
    if nin:
        A[L:, :mN] = d.P
    ub = np.concatenate([d.h - d.x0_offset(x0), np.asarray(d.q, dtype=float)])
    c = np.concatenate([np.zeros(mN), np.ones(L)])
    lo = np.concatenate([np.full(mN, -np.inf), np.zeros(L)])
    sol = solve_lp(A, c, lo, np.full(mN + L, np.inf), np.full(L + nin, -np.inf), ub,
                   options={"primal_feasibility_tolerance": 1e-9})
    return sol.x[:mN] if sol.ok else None


def _chance_open_input(problem, x0):
    """(U, certificate) from chance-open, or (None, reason)."""
    from .chance_open import solve as chance_open_solve

    try:
        res = chance_open_solve(problem, x0)
    except Exception as exc:  # a failing initialiser must not stop genzps
        return None, f"chance-open raised {type(exc).__name__}: {exc}"
    if not res.success:
        return None, f"chance-open did not succeed ({res.status})"
    return np.array(res.controller.d, dtype=float), float(res.probability)


def _initial_input(problem, data, x0, init, extra):
    """U0 (or None) for ``init`` ("auto", "chance-open", "l1-slack" or an array)."""
    if not isinstance(init, str):
        U0 = as_vector(init, "init", dim=data.m * data.N)
        if np.any(data.P @ U0 > data.q + 1e-9):
            raise ValueError("init: the given U violates the input constraints P U <= q")
        extra["init"] = "given"
        return U0
    U0 = None
    if init in ("auto", "chance-open"):
        U0, info = _chance_open_input(problem, x0)
        if U0 is not None:
            extra["init"], extra["chance_open_bound"] = "chance-open", info
            return U0
        extra["chance_open_unavailable"] = info
        if init == "chance-open":
            warnings.warn(f"init: {info}; using the L1-slack LP", RuntimeWarning, stacklevel=3)
    extra["init"] = "l1-slack"
    return l1_slack_input(problem, x0)


# --------------------------------------------------------------------------------------------
# options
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


@dataclass(frozen=True)
class _Options:
    accuracy: float
    thresh: float
    max_iter: int
    opt_accuracy: float
    min_points: int
    max_points: int
    tol: float
    optimizer: str


def _options(accuracy, thresh, max_iter, opt_accuracy, min_points, max_points, tol, optimizer, init) -> _Options:
    accuracy = _check_float(accuracy, "accuracy", 0.0, 1.0)
    thresh = _check_float(thresh, "thresh", 0.0, 1.0, hi_open=False)
    if thresh < accuracy:
        raise ValueError(f"thresh: expected thresh >= accuracy ({accuracy:g}), got {thresh!r}")
    min_points = check_positive_int(min_points, "min_points")
    max_points = check_positive_int(max_points, "max_points")
    if max_points < min_points:
        raise ValueError(f"max_points: expected >= min_points ({min_points}), got {max_points}")
    if optimizer not in ("SLSQP", "trust-constr"):
        raise ValueError(f"optimizer: expected 'SLSQP' or 'trust-constr', got {optimizer!r}")
    if isinstance(init, str) and init not in ("auto", "chance-open", "l1-slack"):
        raise ValueError(f"init: expected 'auto', 'chance-open', 'l1-slack' or an array, got {init!r}")
    return _Options(
        accuracy=accuracy, thresh=thresh, max_iter=check_positive_int(max_iter, "max_iter"),
        opt_accuracy=(min(accuracy / 2, 1e-2) if opt_accuracy is None
                      else _check_float(opt_accuracy, "opt_accuracy", 0.0, 1.0)),
        min_points=min_points, max_points=max_points,
        tol=1e-3 * accuracy if tol is None else _check_float(tol, "tol", 0.0, np.inf), optimizer=optimizer)


# --------------------------------------------------------------------------------------------
# the solver
# --------------------------------------------------------------------------------------------
def solve(
    problem,
    x0,
    *,
    accuracy: float = 5e-2,
    thresh: float = 1.0,
    max_iter: int = 100,
    init="auto",
    optimizer: str = "SLSQP",
    opt_accuracy: Optional[float] = None,
    min_points: int = 2560,
    max_points: int = 1 << 17,
    tol: Optional[float] = None,
    desired_accuracy: Optional[float] = None,
    rng=None,
    verbose: bool = False,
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
    verbose : bool
        Print the start, the optimiser's outcome and the final estimate.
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
        For a non-Gaussian disturbance (use ``particle-open`` / ``voronoi-open``) or bad
        option values (``sreach_point`` raises ``TypeError`` for unknown options).
    """
    t0 = time.perf_counter()
    if desired_accuracy is not None:
        accuracy = desired_accuracy
    opts = _options(accuracy, thresh, max_iter, opt_accuracy, min_points, max_points, tol, optimizer, init)
    x0 = problem.check_initial_state(x0)
    if problem.system.disturbance is None:
        raise ValueError("problem: genzps-open needs a Gaussian disturbance (got none); use sreach_fwd "
                         "for deterministic systems")
    data = as_data(problem).require_gaussian("genzps-open")
    if not problem.input_dim:
        raise ValueError("problem: the system has no inputs; use sreach_fwd for uncontrolled systems")
    out = outside_initial_set(METHOD, problem, x0, t0)
    if out is not None:
        out.is_lower_bound = False
        return out
    gen = as_generator(rng)
    extra = {}
    U0 = _initial_input(problem, data, x0, init, extra)
    if U0 is None:
        return _fail(problem, x0, "HiGHS failed on the L1-slack LP (initial U)", t0, extra)
    sc = _Scaling.of(problem, data)
    U0 = restore_input_feasibility(np.clip(U0, sc.lo, sc.hi) if data.input_box is not None else U0, problem)
    try:
        obj = _Objective(data, x0, U0, sc, opts, gen)
    except Exception as exc:  # never raise from inside the integrator
        return _fail(problem, x0, f"Genz integration failed at the initial U: {type(exc).__name__}: {exc}",
                     t0, extra)
    extra["initial_estimate"] = obj.p_init
    if verbose:
        print(f"genzps-open: start {extra['init']}, frozen-point estimate {obj.p_init:.6f} "
              f"({obj.fixed.n_points} points)")
    v_best, status, iterations, message = _optimise(obj, data, sc, opts)
    U = restore_input_feasibility(sc.centre + sc.scale * v_best, problem, anchor=U0)
    try:
        p_opt = obj((U - sc.centre) / sc.scale)[2]
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", AccuracyWarning)
            final = obj.integ.probability(obj.mu_free + data.H @ U, data.h, accuracy=opts.accuracy, rng=gen)
    except Exception as exc:  # never raise from inside the integrator
        return _fail(problem, x0, f"Genz integration failed at the optimised U: {type(exc).__name__}: {exc}",
                     t0, extra)
    est, err = float(final.probability), float(final.error)
    if any(issubclass(w.category, AccuracyWarning) for w in caught):
        message += f"; final accuracy {opts.accuracy:g} not reached (error {err:.3g})"
    extra.update(conservative=max(est - err, 0.0), iterations=iterations, evaluations=obj.n_eval,
                 n_points_opt=obj.fixed.n_points, n_points_final=int(final.n_points), optimised_estimate=p_opt,
                 optimizer=opts.optimizer, optimizer_message=message)
    if verbose:
        print(f"genzps-open: {message}; fresh estimate {est:.6f} ± {err:.2g}")
    ctrl = AffineController.open_loop(U, problem.input_dim, problem.disturbance_dim)
    return PointResult.solved(METHOD, problem, x0, est, ctrl, t0, is_lower_bound=False, status=status, error=err,
                              message=f"Genz estimate {est:.4f} ± {err:.2g} (fresh points); {message}",
                              extra=extra)


class _Objective:
    r"""f(v) = −log min(thresh, p̂(centre + scale v)) with frozen QMC points, and its gradient
    ∇ = −Hᵀ∇_μ p̂ / p̂ · scale (reverse mode through the fixed points); the last value is kept."""

    def __init__(self, data, x0, U0, sc: _Scaling, opts: _Options, gen):
        self.data, self.sc, self.thresh = data, sc, opts.thresh
        self.integ = _integrator(data)
        self.mu_free = data.Abar @ x0 + data.E @ data.mu_W
        mean0 = self.mu_free + data.H @ U0
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", AccuracyWarning)
            r0 = self.integ.probability(mean0, data.h, accuracy=opts.opt_accuracy, min_points=opts.min_points,
                                        max_points=opts.max_points, rng=gen)
        n_opt = int(min(max(r0.n_points, opts.min_points), opts.max_points))
        self.fixed = self.integ.fixed_points(n_opt, rng=gen, mean=mean0, h=data.h)
        self.n_eval = 0
        self._last = (None, None)
        self.v0 = (U0 - sc.centre) / sc.scale
        self.f0, _, self.p_init = self(self.v0)

    def __call__(self, v):
        key = v.tobytes()
        if self._last[0] == key:
            return self._last[1]
        self.n_eval += 1
        d, sc = self.data, self.sc
        out, g_mu = self.fixed.value_and_grad(self.mu_free + d.H @ (sc.centre + sc.scale * v), d.h, wrt="mean")
        p = float(out.probability)
        if p >= self.thresh:
            val, grad = -np.log(self.thresh), np.zeros(v.size)
        elif p <= _LOG_FLOOR:
            val, grad = -np.log(_LOG_FLOOR), np.zeros(v.size)
        else:
            val, grad = -np.log(p), -(d.H.T @ np.asarray(g_mu)) / p * sc.scale
        self._last = (key, (val, grad, p))
        return self._last[1]


def _optimise(obj: _Objective, data, sc: _Scaling, opts: _Options):
    """(v_best, status, iterations, message): SLSQP / trust-constr from v0; never worse than v0."""
    if obj.p_init >= opts.thresh:
        return obj.v0, Status.OPTIMAL, 0, "the initial U already reaches thresh"
    if obj.p_init <= _LOG_FLOOR:
        return obj.v0, Status.NOT_CONVERGED, 0, "the estimate is 0 at the initial U, so there is no gradient to follow"
    fun = lambda v: obj(v)[0]  # noqa: E731
    jac = lambda v: obj(v)[1]  # noqa: E731
    bounds, constraints = None, []
    if data.input_box is not None:
        lo_v = np.where(np.isfinite(sc.lo), (sc.lo - sc.centre) / sc.scale, -np.inf)
        hi_v = np.where(np.isfinite(sc.hi), (sc.hi - sc.centre) / sc.scale, np.inf)
        bounds = optimize.Bounds(lo_v, hi_v)
    else:  # P (c + s v) <= q  <=>  (P diag(s)) v <= q - P c
        constraints = [optimize.LinearConstraint(data.P * sc.scale[None, :], -np.inf, data.q - data.P @ sc.centre)]
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            if opts.optimizer == "SLSQP":
                res = optimize.minimize(
                    fun, obj.v0, jac=jac, method="SLSQP", bounds=bounds,
                    constraints=[{"type": "ineq", "fun": (lambda v, c=c: c.ub - c.A @ v),
                                  "jac": (lambda v, c=c: -c.A)} for c in constraints],
                    options=dict(maxiter=opts.max_iter, ftol=opts.tol))
            else:
                res = optimize.minimize(fun, obj.v0, jac=jac, method="trust-constr", bounds=bounds,
                                        constraints=constraints, hess=optimize.BFGS(),
                                        options=dict(maxiter=opts.max_iter, gtol=opts.tol, xtol=1e-10))
    except Exception as exc:  # never raise from inside the solver; keep the start
        return (obj.v0, Status.NOT_CONVERGED, 0,
                f"optimiser raised {type(exc).__name__}: {exc}; the initial U is returned")
    status = Status.OPTIMAL if res.success else Status.NOT_CONVERGED
    v_best = obj.v0
    if np.all(np.isfinite(res.x)) and obj(res.x)[0] <= obj.f0:
        v_best = np.asarray(res.x, dtype=float)
    return v_best, status, int(getattr(res, "nit", 0) or 0), str(res.message)


def _fail(problem, x0, message, t0, extra):
    return PointResult.failed(METHOD, problem, x0, Status.SOLVER_FAILED, message, t0, is_lower_bound=False,
                              extra=extra)
