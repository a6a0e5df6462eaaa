r"""Obstacle scenes: a robot reach problem among rigid bodies with linear Gaussian models (§3.7.3).

:class:`ObstacleModel` is the model of one translating rigid-body obstacle, (3.58):

.. math::

    x^+ = A x + F a, \qquad a \sim \mathcal{N}(\mu, \Sigma) \ \text{i.i.d.},

with state x = [p_x, p_y, v_x, v_y] and a the obstacle's random acceleration held over a
sampling interval. Its forward prediction (:meth:`ObstacleModel.predict`) is the lifted
mean and covariance (2.27) of :meth:`LinearSystem.lifted` — the same matrices every
certifier uses — so the shield and the env read one model.

:class:`ObstacleScene` is everything the obstacle env is built from and the obstacle shield
certifies: the robot's :class:`ReachProblem` (double integrator, box input, viability tube
"safe region × velocity box"), the obstacle models, their starts, the radii (touching means a
centre distance below ``separations[j] = radius_j + robot_radius`` at a sampling instant),
the safe region and the goal. :meth:`ObstacleScene.default` is the seed's §3.7.3 scene with
the env's defaults.
"""

from __future__ import annotations

import inspect
import math
from dataclasses import dataclass, field
from typing import Optional, Sequence, Tuple

import numpy as np

from .polytope import Polytope, order_ccw
from .problem import ReachProblem
from .random_vectors import Gaussian
from .system import LinearSystem
from .tube import TargetTube
from .validation import check_positive_int

__all__ = [
    "ObstacleModel",
    "ObstacleScene",
    "double_integrator_matrices",
    "SEED_SAFE_REGION",
    "SEED_GOAL",
    "SEED_OBSTACLE_STARTS",
    "SEED_OBSTACLE_MEANS",
    "SEED_OBSTACLE_COV",
    "DEFAULT_OBSTACLE_STARTS",
    "DEFAULT_TIME_SCALE",
    "SCENE_PARAMETERS",
]

#: Vertices of the seed's SafeSet = conv((50, 40), (40, 0), (0, −5), (10, 30)) (§3.7.3).
SEED_SAFE_REGION = np.array([[50.0, 40.0], [40.0, 0.0], [0.0, -5.0], [10.0, 30.0]])
#: GoalSet = Ball([40, 35], 2) (centre, radius).
SEED_GOAL = (np.array([40.0, 35.0]), 2.0)
#: The seed's obstacle data (§3.7.3): initial positions, mean accelerations, covariance.
SEED_OBSTACLE_STARTS = np.array([[10.0, 25.0], [35.0, 5.0], [70.0, 80.0]])
SEED_OBSTACLE_MEANS = np.array([[3.0, -3.0], [-2.0, 3.0], [-3.0, -5.0]])
SEED_OBSTACLE_COV = np.array([[2.60, 0.09], [0.09, 0.58]])
#: The env's default starts (obstacle 3 where the seed's mean path enters the region).
DEFAULT_OBSTACLE_STARTS = np.array([[10.0, 25.0], [35.0, 5.0], [44.0, 36.5]])
#: The env's default slow-motion factor c (a ~ N(μ / c², Σ / c³)).
DEFAULT_TIME_SCALE = 2.0
#: The seed's robot start x_robot[0] (at rest).
SEED_ROBOT_START = np.array([10.0, 0.0, 0.0, 0.0])


def double_integrator_matrices(sampling_time: float = 0.25) -> Tuple[np.ndarray, np.ndarray]:
    """A, B of the planar double integrator of §3.7.3, state [p_x, p_y, v_x, v_y]."""
    T = float(sampling_time)
    A = np.array([[1, 0, T, 0], [0, 1, 0, T], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=float)
    B = np.array([[T * T / 2, 0], [0, T * T / 2], [T, 0], [0, T]], dtype=float)
    return A, B


def positive(value, name: str) -> float:
    """``float(value)``; ``ValueError`` naming ``name`` unless finite and > 0."""
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected a positive number, got {value!r}") from exc
    if not math.isfinite(v) or v <= 0:
        raise ValueError(f"{name}: expected a positive number, got {value!r}")
    return v


def nonnegative(value, name: str) -> float:
    """``float(value)``; ``ValueError`` naming ``name`` unless finite and >= 0."""
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected a finite number >= 0, got {value!r}") from exc
    if not math.isfinite(v) or v < 0:
        raise ValueError(f"{name}: expected a finite number >= 0, got {value!r}")
    return v


def finite_array(value, name: str, shape: Sequence[Optional[int]]) -> np.ndarray:
    """``value`` as a finite float array of ``shape`` (``None``: any length >= 1, rows only).

    A flat array of the right size is reshaped; anything else raises ``ValueError`` naming
    ``name`` and the expected shape.
    """
    want = "(" + ", ".join("k" if s is None else str(s) for s in shape) + ")"
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected an array of numbers of shape {want}") from exc
    if None in shape:
        if arr.ndim != len(shape) or arr.shape[0] < 1 or any(
            s is not None and d != s for d, s in zip(arr.shape, shape)
        ):
            raise ValueError(f"{name}: expected an array of shape {want} with k >= 1, got shape {arr.shape}")
    else:
        if arr.size != int(np.prod(shape)):
            raise ValueError(f"{name}: expected an array of shape {want}, got shape {arr.shape}")
        arr = arr.reshape(shape)
    if not np.isfinite(arr).all():
        raise ValueError(f"{name}: expected finite numbers")
    return arr


@dataclass(eq=False)
class ObstacleModel:
    """Linear Gaussian model of one rigid-body obstacle, (3.58): x⁺ = A x + F a, a ~ N(μ, Σ).

    The state is x = [p_x, p_y, v_x, v_y]; a is the obstacle's (random) acceleration, held
    constant over a sampling interval. In the obstacle env's default scene the obstacle moves
    exactly by this model, so it is the model a shield predicts with (forward reachability:
    :meth:`predict`, or ``sreach_fwd`` on :meth:`as_system`).

    Attributes
    ----------
    A : (4, 4) array
    F : (4, 2) array
    noise : Gaussian
        Law of a (2-D): mean μ, covariance Σ.
    radius : float
        Radius of the obstacle's circular shape (the robot's own radius is not included:
        the safe separation is ``radius + robot_radius``).
    name : str
    """

    A: np.ndarray
    F: np.ndarray
    noise: Gaussian
    radius: float
    name: str = "obstacle"
    _system: Optional[LinearSystem] = field(default=None, init=False, repr=False)
    _moments: Optional[tuple] = field(default=None, init=False, repr=False)

    def __post_init__(self):
        A = np.array(self.A, dtype=float)
        F = np.array(self.F, dtype=float)
        if A.ndim != 2 or A.shape[0] != A.shape[1]:
            raise ValueError(f"A: expected a square matrix, got shape {A.shape}")
        n = A.shape[0]
        if F.ndim != 2 or F.shape[0] != n:
            raise ValueError(f"F: expected shape ({n}, p), got {F.shape}")
        if not isinstance(self.noise, Gaussian):
            raise TypeError(f"noise: expected a Gaussian, got {type(self.noise).__name__}")
        if self.noise.dim != F.shape[1]:
            raise ValueError(f"noise: expected dimension {F.shape[1]} (columns of F), got {self.noise.dim}")
        r = positive(self.radius, "radius")
        for M in (A, F):
            M.setflags(write=False)
        self.A, self.F, self.radius = A, F, r

    @property
    def state_dim(self) -> int:
        return self.A.shape[0]

    @property
    def mean_acceleration(self) -> np.ndarray:
        return self.noise.mean

    @property
    def acceleration_cov(self) -> np.ndarray:
        return self.noise.cov

    def step(self, x, a) -> np.ndarray:
        """x⁺ = A x + F a (batched over rows)."""
        return np.asarray(x, dtype=float) @ self.A.T + np.asarray(a, dtype=float) @ self.F.T

    def as_system(self) -> LinearSystem:
        """The model as an uncontrolled :class:`LinearSystem` (for ``sreach_fwd``); one object
        per model, so its lifted matrices are computed once."""
        if self._system is None:
            self._system = LinearSystem(self.A, disturbance=self.noise, F=self.F)
        return self._system

    def _lifted_moments(self, steps: int):
        """(Φ (S, n, n), mean offsets (S, n), covariances (S, n, n)) for S >= steps, cached.

        From the lifted matrices X = Ā x0 + E W of :meth:`LinearSystem.lifted` (2.26):
        block k of Ā is Φ_k = A^{k+1}, the mean offset is E_k (1 ⊗ μ) and the covariance of
        x_{k+1} is Σ_s E_{k,s} Σ E_{k,s}ᵀ (2.27, the diagonal blocks of E Σ_W Eᵀ). Neither
        depends on x0, and for an LTI model the moments of a shorter horizon are a prefix.
        """
        cached = self._moments
        if cached is not None and cached[0].shape[0] >= steps:
            return cached
        sys_ = self.as_system()
        n, p = self.state_dim, sys_.disturbance_dim
        Abar, _, E = sys_.lifted(steps)
        W = sys_.lifted_disturbance(steps)
        Phi = np.asarray(Abar).reshape(steps, n, n)
        offset = (E @ W.mean).reshape(steps, n)
        E4 = np.asarray(E).reshape(steps, n, steps, p)
        covs = np.einsum("kasp,pq,kbsq->kab", E4, np.asarray(self.noise.cov), E4)
        covs = 0.5 * (covs + covs.transpose(0, 2, 1))
        for M in (Phi, offset, covs):
            M.setflags(write=False)
        self._moments = (Phi, offset, covs)
        return self._moments

    def predict(self, x0, steps: int) -> Tuple[np.ndarray, np.ndarray]:
        """Mean and covariance of x_0..x_steps from a known x_0 (the model's law, (2.27)).

        Returns ``(means, covs)`` of shapes (steps+1, 4) and (steps+1, 4, 4) (fresh arrays).
        """
        steps = check_positive_int(steps, "steps") if steps else 0
        n = self.state_dim
        x = np.array(x0, dtype=float).reshape(n)
        means = np.empty((steps + 1, n))
        covs = np.zeros((steps + 1, n, n))
        means[0] = x
        if steps:
            Phi, offset, cov = self._lifted_moments(steps)
            np.add(Phi[:steps] @ x, offset[:steps], out=means[1:])
            covs[1:] = cov[:steps]
        return means, covs

    def as_rigid_body(self, x0, robot_radius: float = 0.0):
        """This obstacle as a models-layer ``RigidBodyObstacle`` at state ``x0``.

        Position map C = [I 0], shape the ball of radius ``radius + robot_radius`` (with the
        robot's radius: the shape augmented by the robot, §3.7.1, so a *point* robot
        collides with it exactly when the real robot touches the obstacle).
        """
        from .obstacle import RigidBodyObstacle

        rr = nonnegative(robot_radius, "robot_radius")
        C = np.hstack([np.eye(2), np.zeros((2, self.state_dim - 2))])
        return RigidBodyObstacle(
            self.A, self.F, self.noise, shape=self.radius + rr, C=C, x0=np.asarray(x0, dtype=float), name=self.name
        )

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_system"] = None
        state["_moments"] = None
        return state


def _readonly(a) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class ObstacleScene:
    """A robot's reach problem among circular obstacles with linear Gaussian models.

    The model the obstacle env simulates and the obstacle shield certifies: the robot follows
    ``problem`` (state [p_x, p_y, v_x, v_y], box input, tube = safe region × velocity box);
    obstacle j follows ``obstacle_models[j]`` from ``obstacle_starts[j]``; the robot touches
    obstacle j at a sampling instant when the centre distance is below ``separations[j]``
    (the obstacle's radius plus the robot's).

    Parameters
    ----------
    problem : ReachProblem
        The robot alone (its tube does not contain the obstacles).
    obstacle_models : sequence of ObstacleModel
        One per obstacle (4-D states, positions first).
    obstacle_starts : (k, 4) array
        Default obstacle states at t = 0.
    robot_start : (4,) array
        Default robot state at t = 0 (in T_0, touching no obstacle).
    robot_radius : float
    safe_region : Polytope
        The 2-D region of the tube's position rows (drawn, and walled in the contact-rich env).
    goal_center : (2,) array
    goal_radius : float
    sampling_time : float
    name : str
    """

    problem: ReachProblem
    obstacle_models: Tuple[ObstacleModel, ...]
    obstacle_starts: np.ndarray
    robot_start: np.ndarray
    robot_radius: float
    safe_region: Polytope
    goal_center: np.ndarray
    goal_radius: float
    sampling_time: float
    name: str = "stochastic-obstacles"

    def __post_init__(self):
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 (frozen dataclass)
        if not isinstance(self.problem, ReachProblem):
            raise TypeError(f"problem: expected a ReachProblem, got {type(self.problem).__name__}")
        if self.problem.state_dim != 4 or self.problem.input_dim < 1:
            raise ValueError("problem: expected a robot with state [p_x, p_y, v_x, v_y] and an input")
        models = tuple(self.obstacle_models)
        if not models or not all(isinstance(m, ObstacleModel) and m.state_dim == 4 for m in models):
            raise TypeError("obstacle_models: expected one or more ObstacleModel objects with 4-D states")
        set_("obstacle_models", models)
        set_("obstacle_starts", _readonly(finite_array(self.obstacle_starts, "obstacle_starts", (len(models), 4))))
        set_("robot_start", _readonly(finite_array(self.robot_start, "robot_start", (4,))))
        set_("robot_radius", positive(self.robot_radius, "robot_radius"))
        set_("goal_center", _readonly(finite_array(self.goal_center, "goal_center", (2,))))
        set_("goal_radius", positive(self.goal_radius, "goal_radius"))
        set_("sampling_time", positive(self.sampling_time, "sampling_time"))
        if not isinstance(self.safe_region, Polytope) or self.safe_region.dim != 2 or not self.safe_region.is_bounded():
            raise ValueError("safe_region: expected a bounded 2-D Polytope")
        self.check_robot(self.robot_start, self.obstacle_starts, "robot_start")

    # ------------------------------------------------------------------ derived data
    @property
    def n_obstacles(self) -> int:
        return len(self.obstacle_models)

    @property
    def radii(self) -> np.ndarray:
        return np.array([m.radius for m in self.obstacle_models])

    @property
    def separations(self) -> np.ndarray:
        """Centre distances r_j below which the robot touches obstacle j (radius sums)."""
        return self.radii + self.robot_radius

    @property
    def horizon(self) -> int:
        return self.problem.horizon

    def region_vertices(self) -> np.ndarray:
        """Vertices of the safe region, counter-clockwise."""
        return order_ccw(self.safe_region.vertices())

    def touching(self, x, X) -> np.ndarray:
        """(k,) bool: whether the robot at state ``x`` touches obstacle j at state ``X[j]``
        (centre distance < r_j: the event the shield certifies against)."""
        d = np.asarray(X, dtype=float)[:, :2] - np.asarray(x, dtype=float)[:2]
        return (d * d).sum(axis=1) < self.separations**2

    def check_robot(self, x, X, name: str) -> None:
        """``ValueError`` naming ``name`` unless ``x`` is in T_0 and touches no obstacle at ``X``."""
        T0 = self.problem.tube[0]
        if not np.all(T0.A @ x <= T0.b + 1e-9):
            raise ValueError(f"{name}: {np.asarray(x).tolist()} is not in the safe region × velocity box (T_0)")
        if np.any(self.touching(x, X)):
            raise ValueError(f"{name}: the robot at {np.asarray(x)[:2].tolist()} touches an obstacle")

    # ------------------------------------------------------------------ the §3.7.3 scene
    @classmethod
    def default(
        cls,
        horizon: int = 60,
        time_scale: float = DEFAULT_TIME_SCALE,
        noise_scale: float = 1.0,
        obstacle_starts=None,
        obstacle_means=None,
        obstacle_cov=None,
        obstacle_radius: float = 1.0,
        robot_radius: float = 1.0,
        max_speed: float = 10.0,
        robot_noise_std: float = 0.0,
    ) -> "ObstacleScene":
        """The seed's §3.7.3 scene with the env's defaults (see ``StochasticObstaclesEnv``).

        Obstacle accelerations a_j ~ N(μ_j / c², noise_scale² Σ / c³) with c = ``time_scale``
        (re-timing the seed's scene by t → t / c); obstacles start at rest at
        ``obstacle_starts`` ((k, 2) positions, default :data:`DEFAULT_OBSTACLE_STARTS`); the
        robot is the double integrator (T = 0.25 s, U = [−2, 2]², optional isotropic Gaussian
        noise of std ``robot_noise_std``) with the viability tube safe region × [−v_max, v_max]²,
        v_max = ``max_speed``, starting at rest at (10, 0).
        """
        N = check_positive_int(horizon, "horizon")
        c = positive(time_scale, "time_scale")
        s_noise = nonnegative(noise_scale, "noise_scale")
        T = 0.25
        A, B = double_integrator_matrices(T)
        region = Polytope.from_vertices(SEED_SAFE_REGION)
        problem = _robot_problem(region, A, B, N, positive(max_speed, "max_speed"),
                                 nonnegative(robot_noise_std, "robot_noise_std"))
        starts, means, cov = _obstacle_data(obstacle_starts, obstacle_means, obstacle_cov)
        r_obs = positive(obstacle_radius, "obstacle_radius")
        try:  # slow motion by c: means / c², covariances / c³
            laws = [Gaussian(means[j] / c**2, (s_noise**2 / c**3) * cov) for j in range(len(starts))]
        except ValueError as exc:
            raise ValueError(f"obstacle_cov: {exc}") from exc
        models = [ObstacleModel(A=A, F=B, noise=laws[j], radius=r_obs, name=f"obstacle-{j + 1}") for j in range(len(starts))]
        X0 = np.hstack([starts, np.zeros_like(starts)])
        return cls(problem, models, X0, SEED_ROBOT_START.copy(), positive(robot_radius, "robot_radius"), region,
                   SEED_GOAL[0].copy(), float(SEED_GOAL[1]), T)


#: The keywords of :meth:`ObstacleScene.default` (the obstacle env passes them through).
SCENE_PARAMETERS = tuple(inspect.signature(ObstacleScene.default).parameters)


def _robot_problem(region: Polytope, A, B, N: int, vmax: float, noise_std: float) -> ReachProblem:
    """The robot's ReachProblem: double integrator, U = [−2, 2]², viability tube region × velocity box."""
    U = Polytope.box([-2.0, -2.0], [2.0, 2.0])
    sys_ = LinearSystem(A, B, input_set=U, disturbance=Gaussian(np.zeros(4), noise_std**2 * np.eye(4)))
    Z = np.zeros
    safe4 = Polytope(
        np.vstack([np.hstack([region.A, Z((region.A.shape[0], 2))]), np.hstack([Z((4, 2)), np.vstack([np.eye(2), -np.eye(2)])])]),
        np.concatenate([region.b, np.full(4, vmax)]),
    )
    return ReachProblem(sys_, TargetTube.viability(safe4, N), name="stochastic-obstacles-robot")


def _obstacle_data(starts, means, cov):
    """Validated (k, 2) starts, (k, 2) mean accelerations and (2, 2) covariance (seed defaults)."""
    P = DEFAULT_OBSTACLE_STARTS if starts is None else finite_array(starts, "obstacle_starts", (None, 2))
    k = P.shape[0]
    if means is None:
        if k != 3:
            raise ValueError(
                f"obstacle_means: required when obstacle_starts has {k} rows (the seed's means are for 3 obstacles)"
            )
        M = SEED_OBSTACLE_MEANS
    else:
        M = finite_array(means, "obstacle_means", (None, 2))
        if M.shape[0] != k:
            raise ValueError(f"obstacle_means: expected {k} rows (one per obstacle), got {M.shape[0]}")
    C = SEED_OBSTACLE_COV if cov is None else finite_array(cov, "obstacle_cov", (2, 2))
    return np.array(P, dtype=float), np.array(M, dtype=float), np.array(C, dtype=float)
