r"""Stochastic target capture by forward stochastic reachability (§3.6).

A controlled robot R with deterministic linear dynamics (3.41) must capture a goal robot G
with stochastic linear dynamics ((3.43) or (3.44)): R captures G at time τ when
:math:`x_G[\tau] \in \mathrm{CaptureSet}(\bar x_R[\tau]) = \bar x_R[\tau] \oplus
\mathcal{C}` (e.g. :math:`\mathrm{Box}(\bar x_R, a)`). The problem (3.49)

.. math::

    \max_{\tau \in [1, T],\ \bar x_R[\tau] \in \mathrm{Reach}_R(\tau; \bar x_R[0])}
    \mathrm{CapturePr}(\tau, \bar x_R[\tau]) = \mathbb{P}\{x_G[\tau] \in \bar x_R[\tau] \oplus \mathcal{C}\}

is solved as in the dissertation: for every τ the convex problem (3.51) — minimise
:math:`-\log \mathrm{CapturePr}` over the (convex, polytopic) reach set (3.50); the capture
probability is log-concave in :math:`\bar x_R[\tau]` (Lemma 2, (2.9)) — and then the best τ.

The capture probability is the probabilistic occupancy of the goal robot seen as an obstacle
with shape :math:`-\mathcal{C}` (3.15), so every evaluator of :mod:`.occupancy` applies:

* Gaussian point mass (3.43), §3.6.2: exact planar quadrature of the bivariate normal over
  the box (the dissertation used ``mvncdf``).
* Exponential double integrator (3.44), §3.6.3: the characteristic function of Prop. 8
  (3.52), its position marginal (3.53) and the box's sinc transform (3.54) in the Lévy
  inversion (3.56). The position coordinates are independent, so (3.56) factorises into two
  1-D inversions, each evaluated for all boxes at once by one FFT
  (:class:`~safety_filters.reach.charfun.CFIntervalIntegrator`). This replaces MATLAB's
  ``integral`` (0.81 s per evaluation, 488 s overall) by microseconds per evaluation.

Each optimum is validated by Monte Carlo (default :math:`5 \times 10^5` samples, as in
§3.6.4).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import List

import numpy as np
from scipy import optimize

from sreach_gym.models import Exponential, Gaussian, LinearSystem, Polytope
from sreach_gym.models.validation import as_generator, as_matrix, as_vector, check_positive_int
from sreach_gym.models.obstacle import ConvexShape, RigidBodyObstacle

from .occupancy import OccupancyFunction

__all__ = [
    "CaptureStep",
    "TargetCaptureResult",
    "target_capture",
    "point_mass_robot",
    "robot_reach_set",
    "robot_reach_sets",
    "capture_problem",
    "prop8_characteristic_function",
    "DISSERTATION_OPTIMA",
]

#: The optima printed in §3.6.2–3.6.3 (τ*, x_R*[τ*], CapturePr).
DISSERTATION_OPTIMA = {
    "gaussian": dict(tau=5, position=(-1.8, 0.0), probability=0.219),
    "exponential": dict(tau=2, position=(1.9, 0.55), probability=0.6044),
}


@dataclass(frozen=True)
class CaptureStep:
    """Solution of (3.51) at one capture time τ."""

    tau: int
    position: np.ndarray
    probability: float
    error: float
    mc_probability: float
    mc_standard_error: float
    reach_set: Polytope
    seconds: float


@dataclass(frozen=True)
class TargetCaptureResult:
    r"""Solution of (3.49): the best capture time, position and probability.

    Attributes
    ----------
    tau, position, probability, error
        :math:`\tau^*`, :math:`\bar x_R^*[\tau^*]`, CapturePr and its numerical error estimate.
    mc_probability, mc_standard_error
        Monte Carlo estimate of CapturePr at the optimum (NaN when not validated).
    seconds
        Wall-clock time of the optimisation over all τ (Monte Carlo excluded).
    mc_seconds
        Wall-clock time of the Monte Carlo validation.
    method
        Evaluator of the capture probability (``"quadrature"``, ``"char-fn"``, ...).
    steps
        One :class:`CaptureStep` per τ (Fig. 3.3–3.4).
    """

    tau: int
    position: np.ndarray
    probability: float
    error: float
    mc_probability: float
    mc_standard_error: float
    seconds: float
    mc_seconds: float
    method: str
    steps: List[CaptureStep] = field(default_factory=list)

    def to_dict(self) -> dict:
        """JSON-ready summary ``{"tau", "position", "probability", "mc_probability", "seconds", ...}``."""
        return {
            "tau": int(self.tau),
            "position": [float(v) for v in self.position],
            "probability": float(self.probability),
            "mc_probability": float(self.mc_probability),
            "seconds": float(self.seconds),
            "error": float(self.error),
            "mc_standard_error": float(self.mc_standard_error),
            "mc_seconds": float(self.mc_seconds),
            "method": self.method,
            "steps": [
                {
                    "tau": int(s.tau),
                    "position": [float(v) for v in s.position],
                    "probability": float(s.probability),
                    "mc_probability": float(s.mc_probability),
                }
                for s in self.steps
            ],
        }


# --------------------------------------------------------------------------------------------
def point_mass_robot(sampling_time: float, input_set: Polytope) -> LinearSystem:
    r"""The robot R of (3.41): :math:`x_R[t+1] = x_R[t] + T_s u_R[t]`, :math:`u_R \in \mathcal{U}`."""
    Ts = float(sampling_time)
    if not np.isfinite(Ts) or Ts <= 0:
        raise ValueError(f"sampling_time: expected a positive number, got {sampling_time!r}")
    if not isinstance(input_set, Polytope):
        raise TypeError(f"input_set: expected a Polytope, got {type(input_set).__name__}")
    n = input_set.dim
    return LinearSystem(np.eye(n), Ts * np.eye(n), input_set=input_set)


def _hull_vertices(V: np.ndarray) -> np.ndarray:
    """Extreme points of a point set (qhull; the affine-hull-aware Polytope path when flat)."""
    if V.shape[0] <= V.shape[1] + 1:
        return V
    if V.shape[1] == 1:
        return np.array([[V.min()], [V.max()]])
    from scipy.spatial import ConvexHull, QhullError

    try:
        return V[ConvexHull(V).vertices]
    except (QhullError, ValueError):
        return np.asarray(Polytope.from_vertices(V).vertices())


def robot_reach_sets(robot: LinearSystem, x0, horizon: int, output=None) -> List[Polytope]:
    r"""Reach sets (3.50) for τ = 1..horizon, by the forward recursion
    :math:`\mathcal{R}_{t+1} = A_t \mathcal{R}_t \oplus B_t \mathcal{U}` on vertex sets (exact for a
    bounded polytopic input set), mapped by the position map ``output``."""
    T = check_positive_int(horizon, "horizon")
    if robot.input_set is None:
        raise ValueError("robot: expected a controlled system with an input set")
    n = robot.state_dim
    x0 = as_vector(x0, "robot_x0", dim=n)
    C = np.eye(n) if output is None else as_matrix(output, "robot_output", shape=(None, n))
    U = robot.input_set
    if not U.is_bounded():
        raise ValueError("robot: the input set must be bounded")
    VU = np.asarray(U.vertices())
    V = x0[None, :]
    out = []
    for t in range(T):
        W = (V @ robot.state_matrix(t).T)[:, None, :] + (VU @ robot.input_matrix(t).T)[None, :, :]
        V = _hull_vertices(W.reshape(-1, n))
        out.append(Polytope.from_vertices(_hull_vertices(V @ C.T)))
    return out


def robot_reach_set(robot: LinearSystem, x0, tau: int, output=None) -> Polytope:
    r"""Reach set (3.50) :math:`C_R(A^\tau x_0 \oplus \bigoplus_{t<\tau} A^{\tau-1-t} B\,\mathcal{U})`
    at one τ (see :func:`robot_reach_sets`)."""
    return robot_reach_sets(robot, x0, tau, output)[-1]


def prop8_characteristic_function(beta, tau: int, x0, sampling_time: float, rates) -> np.ndarray:
    r"""The characteristic function (3.52) of :math:`x_G[\tau]` for the double integrator (3.44),
    written out literally:

    .. math::

        \Psi(\beta) = e^{j \beta^\top A^\tau x_0} \prod_{t=0}^{\tau-1}
        \frac{\lambda_x \lambda_y}{(\lambda_x - j\alpha_{2t})(\lambda_y - j\alpha_{2t+1})},
        \qquad \alpha = \mathscr{C}^\top \beta, \quad
        \mathscr{C} = [A^{\tau-1} B \ \cdots\ A B \ \ B].

    ``beta`` is (k, 4) in the state order [p_x, v_x, p_y, v_y]; the position marginal (3.53)
    is ``beta = [γ1, 0, γ2, 0]``.
    """
    beta = np.atleast_2d(np.asarray(beta, dtype=float))
    Ts = float(sampling_time)
    A1 = np.array([[1.0, Ts], [0.0, 1.0]])
    A = np.kron(np.eye(2), A1)
    B = np.kron(np.eye(2), np.array([[Ts**2 / 2.0], [Ts]]))
    lx, ly = (float(r) for r in np.asarray(rates, dtype=float).reshape(2))
    x0 = as_vector(x0, "x0", dim=4)
    cols = [np.linalg.matrix_power(A, tau - 1 - t) @ B for t in range(tau)]
    Cw = np.hstack(cols)  # 4 × 2τ
    alpha = beta @ Cw  # (k, 2τ)
    out = np.exp(1j * beta @ (np.linalg.matrix_power(A, tau) @ x0))
    for t in range(tau):
        out = out * (lx * ly) / ((lx - 1j * alpha[:, 2 * t]) * (ly - 1j * alpha[:, 2 * t + 1]))
    return out


def capture_problem(case: str, **overrides) -> dict:
    r"""The dissertation's target-capture problems with their printed parameters.

    ``case="gaussian"`` (§3.6.2): G is a point mass with Gaussian velocity (3.43),
    :math:`T_s = 0.2, T = 20, \mu_v = [1.3, 0.3], \Sigma_G = [[0.5, 0.8], [0.8, 2]],
    x_G[0] = [-3, 0], x_R[0] = [-3, -2], \mathcal{U} = [1, 2]^2, a = 0.25`.

    ``case="exponential"`` (§3.6.3): G is a double integrator with exponential accelerations
    (3.44), :math:`T_s = 0.2, T = 9, a = 0.25, \lambda = [0.25, 0.45], x_G[0] = [1.5, 0,
    -0.5, 2], x_R[0] = [2.5, 0], \mathcal{U} = [-1.5, 1.5] \times [1, 4]`.

    Keyword overrides: ``sampling_time``, ``horizon``, ``half_width``, ``target_x0``,
    ``robot_x0``, ``u_lower``, ``u_upper`` and ``mu_v``, ``sigma`` (Gaussian) or ``rates``
    (exponential).

    Returns
    -------
    dict with ``target`` (RigidBodyObstacle whose shape is the capture set 𝒞), ``robot``
    (LinearSystem), ``robot_x0``, ``horizon`` and ``params``.
    """
    if case == "gaussian":
        p = dict(sampling_time=0.2, horizon=20, half_width=0.25, mu_v=[1.3, 0.3],
                 sigma=[[0.5, 0.8], [0.8, 2.0]], target_x0=[-3.0, 0.0], robot_x0=[-3.0, -2.0],
                 u_lower=[1.0, 1.0], u_upper=[2.0, 2.0])
    elif case == "exponential":
        p = dict(sampling_time=0.2, horizon=9, half_width=0.25, rates=[0.25, 0.45],
                 target_x0=[1.5, 0.0, -0.5, 2.0], robot_x0=[2.5, 0.0],
                 u_lower=[-1.5, 1.0], u_upper=[1.5, 4.0])
    else:
        raise ValueError(f"case: expected 'gaussian' or 'exponential', got {case!r}")
    unknown = set(overrides) - set(p)
    if unknown:
        raise ValueError(f"unknown parameters for case {case!r}: {sorted(unknown)}")
    p.update({k: v for k, v in overrides.items() if v is not None})
    Ts = float(p["sampling_time"])
    a = float(p["half_width"])
    capture = ConvexShape.box([a, a])
    if case == "gaussian":
        v = Gaussian(np.asarray(p["mu_v"], dtype=float), np.asarray(p["sigma"], dtype=float))
        target = RigidBodyObstacle(np.eye(2), Ts * np.eye(2), v, capture, x0=p["target_x0"], name="G")
    else:
        A = np.kron(np.eye(2), np.array([[1.0, Ts], [0.0, 1.0]]))
        B = np.kron(np.eye(2), np.array([[Ts**2 / 2.0], [Ts]]))
        C = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
        target = RigidBodyObstacle(A, B, Exponential(np.asarray(p["rates"], dtype=float)), capture, C=C,
                                   x0=p["target_x0"], name="G")
    robot = point_mass_robot(Ts, Polytope.box(p["u_lower"], p["u_upper"]))
    return dict(target=target, robot=robot, robot_x0=np.asarray(p["robot_x0"], dtype=float),
                horizon=int(p["horizon"]), params=p, case=case)


# --------------------------------------------------------------------------------------------
def _solve_tau(phi: OccupancyFunction, reach: Polytope, grid: int):
    """(3.51): maximise log CapturePr over the reach polytope; returns (y*, p*, err)."""
    q = reach.dim
    lo, hi = reach.bounding_box()
    axes = [np.linspace(lo[i], hi[i], grid) for i in range(q)]
    G = np.array(np.meshgrid(*axes, indexing="ij")).reshape(q, -1).T
    G = G[reach.contains(G, tol=1e-9)]
    if G.shape[0] == 0:
        G = reach.vertices()
    vals = np.asarray(phi(G))
    k = int(np.argmax(vals))
    y0, v0 = G[k], float(vals[k])
    if v0 <= 0.0 or not phi.smooth:
        p, e = phi(y0, return_error=True)
        return y0, float(p), float(e)

    def f(y):
        v, g = phi(y, grad=True)
        v = max(float(v), 1e-300)
        return -math.log(v), -np.asarray(g) / v

    box = None

    box = reach.box_bounds(bounded=True)
    if box is not None:
        res = optimize.minimize(f, y0, jac=True, method="L-BFGS-B", bounds=list(zip(box[0], box[1])),
                                options=dict(maxiter=200, ftol=1e-15, gtol=1e-12))
        y = np.clip(np.asarray(res.x), box[0], box[1])
    else:
        res = optimize.minimize(f, y0, jac=True, method="SLSQP",
                                constraints=[{"type": "ineq", "fun": lambda y: reach.b - reach.A @ y,
                                              "jac": lambda y: -reach.A}],
                                options=dict(maxiter=200, ftol=1e-14))
        y = np.asarray(res.x)
        if not np.all(reach.contains(y, tol=1e-9)):
            y = y0
    p, e = phi(y, return_error=True)
    if float(p) < v0:  # keep the better of the grid point and the refined point
        y = y0
        p, e = phi(y, return_error=True)
    return y, float(p), float(e)


def target_capture(target: RigidBodyObstacle, robot: LinearSystem, robot_x0, horizon: int, *,
                   robot_output=None, taus=None, method: str = "auto", accuracy: float = 1e-6,
                   mc_samples: int = 500_000, validate: str = "all", grid: int = 21, rng=0) -> TargetCaptureResult:
    r"""Solve the stochastic target-capture problem (3.49) by (3.51) for every τ.

    Parameters
    ----------
    target : RigidBodyObstacle
        The goal robot G; its ``shape`` is the capture set 𝒞 relative to the robot R's
        position (CaptureSet(y) = y ⊕ 𝒞, e.g. ``ConvexShape.box([a, a])``).
    robot : LinearSystem
        The robot R (deterministic; ``input_set`` is 𝒰), e.g. :func:`point_mass_robot`.
    robot_x0 : array_like
        Initial state of R.
    horizon : int
        T: capture times τ = 1..T are considered.
    robot_output : (q, n_R) array, optional
        Position map of R (default identity).
    taus : sequence of int, optional
        Subset of capture times (default 1..T).
    method : str
        Evaluator of CapturePr (see :class:`~safety_filters.reach.occupancy.OccupancyFunction`);
        ``"auto"``: quadrature (Gaussian), characteristic functions (box capture set), ...
    accuracy : float
        Target error of the approximate evaluators.
    mc_samples : int
        Monte Carlo samples per validated τ (0 disables validation).
    validate : {"all", "best", "none"}
        Which optima are checked by Monte Carlo.
    grid : int
        Points per axis of the initial grid search over the reach set (the optimum is then
        refined by L-BFGS-B / SLSQP with the exact gradient).
    rng : Generator, int or None
        Monte Carlo randomness.

    Returns
    -------
    TargetCaptureResult
    """
    if not isinstance(target, RigidBodyObstacle):
        raise TypeError(f"target: expected a RigidBodyObstacle, got {type(target).__name__}")
    if not isinstance(robot, LinearSystem):
        raise TypeError(f"robot: expected a LinearSystem, got {type(robot).__name__}")
    T = check_positive_int(horizon, "horizon")
    taus = list(range(1, T + 1)) if taus is None else [check_positive_int(t, "taus") for t in taus]
    if validate not in ("all", "best", "none"):
        raise ValueError(f"validate: expected 'all', 'best' or 'none', got {validate!r}")
    mc_samples = check_positive_int(mc_samples, "mc_samples", minimum=0)
    q = target.position_dim
    C_R = np.eye(robot.state_dim) if robot_output is None else as_matrix(robot_output, "robot_output")
    if C_R.shape[0] != q:
        raise ValueError(f"robot_output: expected {q} rows (the target's position dimension), got {C_R.shape[0]}")
    # CapturePr(y) = P{x_G ∈ y ⊕ 𝒞} = P{y − x_G ∈ −𝒞} = φ(y) for the shape −𝒞 (3.15)
    goal = target.with_shape(target.shape.reflect())
    gen = as_generator(rng)
    steps = []
    t_all = time.perf_counter()
    methods = set()
    reach_sets = robot_reach_sets(robot, robot_x0, max(taus), C_R)
    for tau in taus:
        t0 = time.perf_counter()
        try:  # a smooth evaluator lets (3.51) be refined with gradients
            phi = OccupancyFunction(goal, tau, method=method, accuracy=accuracy, smooth=True, rng=0)
        except ValueError:  # only Monte Carlo applies: grid search over the reach set
            phi = OccupancyFunction(goal, tau, method=method, accuracy=accuracy, rng=0)
        methods.add(phi.method)
        reach = reach_sets[tau - 1]
        y, p, e = _solve_tau(phi, reach, grid)
        steps.append([tau, y, p, e, reach, time.perf_counter() - t0])
    seconds = time.perf_counter() - t_all
    best = int(np.argmax([s[2] for s in steps]))
    t_mc = time.perf_counter()
    out_steps = []
    for i, (tau, y, p, e, reach, sec) in enumerate(steps):
        pm, se = np.nan, np.nan
        if mc_samples and (validate == "all" or (validate == "best" and i == best)):
            X = target.sample_positions(tau, mc_samples, gen)
            hits = target.shape.contains(X - y)
            pm = float(np.mean(hits))
            se = math.sqrt(max(pm * (1 - pm), 1e-300) / mc_samples)
        out_steps.append(CaptureStep(tau, np.asarray(y, dtype=float), p, e, pm, se, reach, sec))
    mc_seconds = time.perf_counter() - t_mc
    b = out_steps[best]
    return TargetCaptureResult(b.tau, b.position, b.probability, b.error, b.mc_probability, b.mc_standard_error,
                               seconds, mc_seconds, "+".join(sorted(methods)), out_steps)
