"""Stochastic motion planning among moving rigid-body obstacles (pymunk), §3.7.3 of the seed."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Dict, List, Optional, Tuple

import gymnasium as gym
import numpy as np
import pymunk
from gymnasium import spaces

from ..models import Gaussian, LinearSystem, Polytope, ReachProblem, TargetTube
from .base import ActionBox, check_horizon, check_nonnegative, input_box
from .rendering import FrameRenderer, LazyRendererMixin, order_polygon

__all__ = [
    "ObstacleModel",
    "StochasticObstaclesEnv",
    "double_integrator_matrices",
    "SEED_SAFE_REGION",
    "SEED_GOAL",
]

#: Vertices of the seed's SafeSet = conv((50, 40), (40, 0), (0, −5), (10, 30)) (§3.7.3).
SEED_SAFE_REGION = np.array([[50.0, 40.0], [40.0, 0.0], [0.0, -5.0], [10.0, 30.0]])
#: GoalSet = Ball([40, 35], 2) (centre, radius).
SEED_GOAL = (np.array([40.0, 35.0]), 2.0)
#: The seed's obstacle data (§3.7.3): initial positions, mean accelerations, covariance.
SEED_OBSTACLE_STARTS = np.array([[10.0, 25.0], [35.0, 5.0], [70.0, 80.0]])
SEED_OBSTACLE_MEANS = np.array([[3.0, -3.0], [-2.0, 3.0], [-3.0, -5.0]])
SEED_OBSTACLE_COV = np.array([[2.60, 0.09], [0.09, 0.58]])

#: Defaults used by the env (see the class docstring for why they differ from the seed).
DEFAULT_OBSTACLE_STARTS = np.array([[10.0, 25.0], [35.0, 5.0], [44.0, 36.5]])
DEFAULT_TIME_SCALE = 2.0


def double_integrator_matrices(sampling_time: float = 0.25) -> Tuple[np.ndarray, np.ndarray]:
    """A, B of the planar double integrator of §3.7.3, state [p_x, p_y, v_x, v_y]."""
    T = float(sampling_time)
    A = np.array([[1, 0, T, 0], [0, 1, 0, T], [0, 0, 1, 0], [0, 0, 0, 1]], dtype=float)
    B = np.array([[T * T / 2, 0], [0, T * T / 2], [T, 0], [0, T]], dtype=float)
    return A, B


@dataclass(eq=False)
class ObstacleModel:
    """Linear Gaussian model of one rigid-body obstacle, (3.58): x⁺ = A x + F a, a ~ N(μ, Σ).

    The state is x = [p_x, p_y, v_x, v_y]; a is the obstacle's (random) acceleration, held
    constant over a sampling interval. Between contacts the env moves the obstacle exactly by
    this model, so it is the model a shield should predict with (forward reachability:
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
        r = float(self.radius)
        if not math.isfinite(r) or r <= 0:
            raise ValueError(f"radius: expected a positive number, got {self.radius!r}")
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

    def predict(self, x0, steps: int) -> Tuple[np.ndarray, np.ndarray]:
        """Mean and covariance of x_0..x_steps from a known x_0 (no contacts).

        Returns ``(means, covs)`` of shapes (steps+1, 4) and (steps+1, 4, 4).
        """
        steps = check_horizon(steps, "steps") if steps else 0
        x = np.array(x0, dtype=float).reshape(self.state_dim)
        n = self.state_dim
        means = np.empty((steps + 1, n))
        covs = np.empty((steps + 1, n, n))
        means[0] = x
        covs[0] = 0.0
        Fm = self.F @ self.noise.mean
        Q = self.F @ self.noise.cov @ self.F.T
        for k in range(steps):
            means[k + 1] = self.A @ means[k] + Fm
            covs[k + 1] = self.A @ covs[k] @ self.A.T + Q
        return means, covs

    def as_system(self) -> LinearSystem:
        """The model as an uncontrolled :class:`LinearSystem` (for ``sreach_fwd``)."""
        return LinearSystem(self.A, disturbance=self.noise, F=self.F)

    def as_rigid_body(self, x0, robot_radius: float = 0.0):
        """This obstacle as a models-layer ``RigidBodyObstacle`` at state ``x0``.

        Position map C = [I 0], shape the ball of radius ``radius + robot_radius`` (with the
        robot's radius: the shape augmented by the robot, §3.7.1, so a *point* robot
        collides with it exactly when the real robot touches the obstacle).
        """
        from ..models.obstacle import RigidBodyObstacle

        rr = check_nonnegative(robot_radius, "robot_radius")
        C = np.hstack([np.eye(2), np.zeros((2, self.state_dim - 2))])
        return RigidBodyObstacle(
            self.A, self.F, self.noise, shape=self.radius + rr, C=C, x0=np.asarray(x0, dtype=float), name=self.name
        )


class StochasticObstaclesEnv(LazyRendererMixin, gym.Env):
    r"""Drive a double-integrator robot to a goal among stochastically moving rigid bodies.

    ## Description

    §3.7.3 of the seed. A point robot with double-integrator dynamics (T_Δ = 0.25 s,
    state [p_x, p_y, v_x, v_y], acceleration input U = [−2, 2]²) starts at (10, 0) at rest
    and must reach the goal Ball((40, 35), 2) inside the convex safe region
    conv((50, 40), (40, 0), (0, −5), (10, 30)) within N = 60 steps (15 s), avoiding three
    circular obstacles.

    The obstacles are rigid bodies **simulated with pymunk**: circles of radius 1 (the robot
    has radius 1, so touching means a centre distance below the seed's safe separation 2),
    inside walls along the safe region's four edges (thick static slabs), with elastic
    contacts (restitution 1, no friction, no rotation) between obstacles and with the walls.
    Each obstacle j is driven by a Gaussian acceleration a_j ~ N(μ_j, Σ_j), drawn once per
    step with ``np_random`` and held over the step, so **between contacts it follows the
    linear model (3.58)** x⁺ = A x + F a with A, F the double integrator's matrices —
    exactly: during a step without contact the body moves along the chord from p to
    p⁺ = (A x + F a)_p and its state is then set to A x + F a. In a step with a contact
    pymunk resolves the contact on the chord motion; the position is pymunk's and the
    velocity is the model's A x + F a plus the velocity change of the contact impulse.
    The models are ``env.unwrapped.obstacle_models`` (:class:`ObstacleModel`: A, F, the
    acceleration Gaussian, the radius); the current obstacle states are in
    ``info["obstacles"]`` (shape (3, 4)).

    The robot is not a pymunk body: it follows its linear model exactly (it neither pushes
    nor is pushed; touching an obstacle ends the episode). Its model is
    ``env.unwrapped.problem``, a ``ReachProblem`` of the robot alone: the double integrator
    with U = [−2, 2]² and (by default zero) Gaussian process noise, and the viability tube
    "SafeSet × [−v_max, v_max]² for t = 0..N" (the velocity box, v_max = ``max_speed`` =
    10 m/s, makes the seed's compact safe set a compact set of *states*). Obstacle avoidance
    is not part of that tube; a shield adds it from the obstacle models.

    Choices where the seed's numbers make no sensible walled scene (all are kwargs):

    - μ_j are **accelerations**: the seed's F_obs = B_robot makes w an acceleration, and with
      obstacle 3 at rest at (70, 80) and a = (−3, −5) its mean reaches (43, 35), the goal, at
      t = 4.25 s, just as the seed reports.
    - At the seed's scale the obstacles cross the whole region in about 4 s and then bounce
      between the walls at up to ~20 m/s for the rest of the 15 s episode (the seed had no
      walls: its obstacles simply left). The env plays the scene in slow motion by
      ``time_scale`` c = 2: a ~ N(μ_j / c², Σ / c³) (re-timing a double integrator driven by
      white acceleration noise by t → t / c), so the 15 s episode shows the seed's first 7.5 s
      of obstacle motion: every obstacle crosses the region about once, at speeds up to
      ~10 m/s (95th percentile), σ(a) = (0.57, 0.27) m/s²; a 13-step prediction (the seed's
      control horizon) has position standard deviations (0.96, 0.46) m, the whole episode
      (9.6, 4.5) m. ``time_scale=1`` is the seed's law.
    - The seed's third start (70, 80) lies far outside the walled region; obstacle 3 starts
      where the seed's mean path of obstacle 3 enters the region, (44, 36.5), so it sweeps
      through the goal area first and then down across the middle, as in the seed. Obstacles
      1 and 2 start at the seed's (10, 25) and (35, 5); all start at rest.
      ``obstacle_starts`` / ``obstacle_means`` / ``obstacle_cov`` override the scene.
    - A robot flying straight to the goal (a PD law ignoring the obstacles) collides in
      about 70–75 % of the episodes (mostly with obstacle 1 around t = 21), so avoiding the
      obstacles matters.

    ## Action Space

    ``Box(-2, 2, (2,), float32)``: the robot's acceleration (m/s²).

    | Num | Action | Min | Max |
    |-----|--------|-----|-----|
    | 0   | a_x    | −2  | 2   |
    | 1   | a_y    | −2  | 2   |

    Out-of-range actions are clipped (``info["action_clipped"]``); NaN/inf raise
    ``ValueError``. ``gymnasium.wrappers.RescaleAction(env, -1.0, 1.0)`` gives [−1, 1].

    ## Observation Space

    ``Box(low, high, (17,), float32)``:

    | Num    | Observation                               | Min (≈) | Max (≈) |
    |--------|-------------------------------------------|---------|---------|
    | Num          | Observation                        | Min       | Max      |
    |--------------|------------------------------------|-----------|----------|
    | 0, 1         | robot position (m)                 | −5, −10   | 55, 45   |
    | 2, 3         | robot velocity (m/s)               | −15.75    | 15.75    |
    | 4+4j, 5+4j   | obstacle j position (j = 0, 1, 2)  | −5, −10   | 55, 45   |
    | 6+4j, 7+4j   | obstacle j velocity                | −51.06    | 51.06    |
    | 16           | (N − t)/N, normalised time-to-go   | 0         | 1        |

    Positions are bounded by the region's bounding box plus 5 m; the robot's velocity by
    1.5 (v_max + 2 T_Δ); obstacle velocities by v_obs = 1.5 (‖μ‖ N T_Δ + 8 σ T_Δ √N) + 5
    (a bound the drift and noise exceed with negligible probability; walls only reflect).
    Observations are clipped to the bounds (states never are); clipping can only bite
    after the episode has ended unsafely.

    ## Rewards

    r_t = ``progress_weight`` · (d_t − d_{t+1}) / d_ref − ``effort_weight`` · ‖u_t‖₂ /
    (√2 · 2) + ``success_bonus`` · 1[goal reached] − ``violation_penalty`` · 1[collision or
    left the safe region], with d the distance from the robot's position to the goal ball
    and d_ref that distance from the default start (≈ 44 m); the effort term is the seed's
    cost Σ‖u‖₂. Defaults: 1, 0.01, 1, 0.

    ## Starting State

    Robot at (10, 0) at rest (the seed's x_robot[0]); obstacles at rest at the starts above.
    All randomness is in the obstacles' accelerations. ``reset(options={"x0": [4 numbers],
    "obstacle_states": (3, 4) array})`` overrides either (the robot must be in the tube, the
    obstacles inside the walls and not overlapping each other or the robot).

    ## Episode End

    Termination: the robot touches an obstacle (centre distance < robot radius + obstacle
    radius at a sampling instant; ``info["collision"] = True``, ``info["cost"] = 1.0``), the
    robot leaves the safe region or the velocity box (``info["in_tube"] = False``,
    ``info["cost"] = 1.0``), the robot reaches the goal (``info["is_success"] = True``), or
    t = N. Truncation: ``TimeLimit`` at ``max_episode_steps = N`` (registered for N = 60).
    ``continuous_collision=True`` also counts contacts between sampling instants (along the
    straight segments between consecutive positions).

    ## Arguments

    ```python
    import gymnasium as gym, sreach_gym
    env = gym.make("sreach_gym/StochasticObstacles-v0", render_mode="rgb_array")
    env.unwrapped.set_keep_out_sets(polytopes)   # drawn by render(); e.g. from a shield
    ```

    - ``horizon`` (60), ``time_scale`` (2; 1 = the seed's law), ``noise_scale``
      (extra std multiplier of the obstacle accelerations), ``obstacle_starts`` ((k, 2),
      k ≥ 1 obstacles; with ``obstacle_means`` (k, 2) and ``obstacle_cov`` (2, 2)),
      ``obstacle_radius`` (1), ``robot_radius`` (1), ``max_speed`` (10), ``robot_noise_std``
      (0: the seed's deterministic robot), ``restitution`` (1), ``substeps`` (minimum pymunk
      steps per env step, 5; more are taken when a body would move over half its radius in
      one), ``continuous_collision`` (False), ``progress_weight``,
      ``effort_weight``, ``success_bonus``, ``violation_penalty``, ``render_mode``.

    ## Version History

    - v0: initial release.
    """

    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 8}

    def __init__(
        self,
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
        restitution: float = 1.0,
        substeps: int = 5,
        continuous_collision: bool = False,
        progress_weight: float = 1.0,
        effort_weight: float = 0.01,
        success_bonus: float = 1.0,
        violation_penalty: float = 0.0,
        render_mode: Optional[str] = None,
    ):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode: expected None or one of {self.metadata['render_modes']}, got {render_mode!r}"
            )
        self.render_mode = render_mode
        N = check_horizon(horizon)
        self._N = N
        self.sampling_time = T = 0.25
        c = _positive(time_scale, "time_scale")
        s_noise = check_nonnegative(noise_scale, "noise_scale")
        self.time_scale, self.noise_scale = c, s_noise
        # slow motion by c: means / c², covariances / c³ (see the class docstring)
        s_mean, s_cov = 1.0 / c**2, s_noise**2 / c**3
        self.robot_radius = _positive(robot_radius, "robot_radius")
        self.max_speed = _positive(max_speed, "max_speed")
        self.restitution = check_nonnegative(restitution, "restitution")
        if self.restitution > 1:
            raise ValueError(f"restitution: expected a number in [0, 1], got {restitution!r}")
        self.substeps = check_horizon(substeps, "substeps")
        self.continuous_collision = bool(continuous_collision)
        self.progress_weight = check_nonnegative(progress_weight, "progress_weight")
        self.effort_weight = check_nonnegative(effort_weight, "effort_weight")
        self.success_bonus = check_nonnegative(success_bonus, "success_bonus")
        self.violation_penalty = check_nonnegative(violation_penalty, "violation_penalty")

        # ---- geometry
        self.safe_region = Polytope.from_vertices(SEED_SAFE_REGION)
        self._region_vertices = order_polygon(SEED_SAFE_REGION)
        self._region_A = np.ascontiguousarray(self.safe_region.A)
        self._region_b = np.ascontiguousarray(self.safe_region.b)
        self._wall_quads = _wall_slabs(self._region_vertices)
        self.goal_center = SEED_GOAL[0].copy()
        self.goal_radius = float(SEED_GOAL[1])

        # ---- robot model and its ReachProblem
        A, B = double_integrator_matrices(T)
        self._Ar, self._Br = A, B
        rn = check_nonnegative(robot_noise_std, "robot_noise_std")
        self.robot_noise_std = rn
        U = Polytope.box([-2.0, -2.0], [2.0, 2.0])
        robot_sys = LinearSystem(A, B, input_set=U, disturbance=Gaussian(np.zeros(4), rn**2 * np.eye(4)))
        vmax = self.max_speed
        safe4 = Polytope(
            np.vstack([np.hstack([self._region_A, np.zeros((4, 2))]), np.hstack([np.zeros((4, 2)), np.vstack([np.eye(2), -np.eye(2)])])]),
            np.concatenate([self._region_b, np.full(4, vmax)]),
        )
        self.problem = ReachProblem(robot_sys, TargetTube.viability(safe4, N), name="stochastic-obstacles-robot")
        self._tube_G = np.ascontiguousarray(safe4.A)
        self._tube_h = np.ascontiguousarray(safe4.b)
        lo, hi = input_box(U)
        self._u_lo, self._u_hi = lo, hi
        self._action_box = ActionBox(lo, hi)
        self.action_space = spaces.Box(lo.astype(np.float32), hi.astype(np.float32), dtype=np.float32)

        # ---- obstacles
        starts = DEFAULT_OBSTACLE_STARTS if obstacle_starts is None else _points(obstacle_starts, "obstacle_starts")
        k = starts.shape[0]
        if obstacle_means is None:
            if k != 3:
                raise ValueError(
                    f"obstacle_means: required when obstacle_starts has {k} rows (the seed's means are for 3 obstacles)"
                )
            means = SEED_OBSTACLE_MEANS
        else:
            means = _points(obstacle_means, "obstacle_means")
            if means.shape[0] != k:
                raise ValueError(f"obstacle_means: expected {k} rows (one per obstacle), got {means.shape[0]}")
        cov = SEED_OBSTACLE_COV if obstacle_cov is None else np.asarray(obstacle_cov, dtype=float)
        if cov.shape != (2, 2):
            raise ValueError(f"obstacle_cov: expected a (2, 2) covariance, got shape {cov.shape}")
        r_obs = _positive(obstacle_radius, "obstacle_radius")
        try:
            laws = [Gaussian(s_mean * means[j], s_cov * cov) for j in range(k)]
        except ValueError as exc:
            raise ValueError(f"obstacle_cov: {exc}") from exc
        self.obstacle_models: List[ObstacleModel] = [
            ObstacleModel(A=A, F=B, noise=laws[j], radius=r_obs, name=f"obstacle-{j + 1}") for j in range(k)
        ]
        self._n_obs = k
        self._obstacle_starts = np.array(starts, dtype=float)
        self._acc_mean = np.array([m.noise.mean for m in self.obstacle_models])  # (k, 2)
        self._acc_factor = np.array(
            [np.pad(m.noise.sqrt_cov, ((0, 0), (0, 2 - m.noise.sqrt_cov.shape[1]))) for m in self.obstacle_models]
        )  # (k, 2, 2), L L^T = Σ
        self._acc_mean_flat = self._acc_mean.reshape(-1)
        self._acc_factor_bd = np.zeros((2 * k, 2 * k))  # z_flat @ this = (L_j z_j)_j, flattened
        self._F_bd = np.zeros((2 * k, 4 * k))  # a_flat @ this = (F a_j)_j, flattened
        for j in range(k):
            self._acc_factor_bd[2 * j : 2 * j + 2, 2 * j : 2 * j + 2] = self._acc_factor[j].T
            self._F_bd[2 * j : 2 * j + 2, 4 * j : 4 * j + 4] = B.T
        self._radii = np.full(k, r_obs)
        self._sep = self._radii + self.robot_radius
        self._sep2 = self._sep**2
        default_obs = np.zeros((k, 4))
        default_obs[:, :2] = self._obstacle_starts
        self._check_obstacle_states(default_obs, "obstacle_starts")
        self._default_robot = np.array([10.0, 0.0, 0.0, 0.0])
        self._check_robot(self._default_robot, "robot start", default_obs)
        g = self.goal_center
        self._d_ref = max(float(np.linalg.norm(self._default_robot[:2] - g)) - self.goal_radius, 1e-9)
        self._progress_scale = self.progress_weight / self._d_ref
        self._effort_scale = self.effort_weight / (2.0 * math.sqrt(2.0))
        self._AT = np.ascontiguousarray(A.T)
        self._inv_T = 1.0 / T
        self._inv_max_sub_disp = 1.0 / (0.5 * float(np.min(self._radii)))

        # ---- observation space
        rlo, rhi = SEED_SAFE_REGION.min(axis=0), SEED_SAFE_REGION.max(axis=0)
        p_lo, p_hi = rlo - 5.0, rhi + 5.0
        v_r = 1.5 * (vmax + 2.0 * T)
        sig = float(np.sqrt(np.max(np.linalg.eigvalsh(s_cov * cov)))) if k else 0.0
        v_o = 1.5 * (float(np.max(np.linalg.norm(self._acc_mean, axis=1))) * N * T + 8.0 * sig * T * math.sqrt(N)) + 5.0
        lows = [p_lo, [-v_r, -v_r]] + [np.concatenate([p_lo, [-v_o, -v_o]])] * k + [[0.0]]
        highs = [p_hi, [v_r, v_r]] + [np.concatenate([p_hi, [v_o, v_o]])] * k + [[1.0]]
        self._o_lo = np.concatenate([np.asarray(x, dtype=float) for x in lows]).astype(np.float32)
        self._o_hi = np.concatenate([np.asarray(x, dtype=float) for x in highs]).astype(np.float32)
        self.observation_space = spaces.Box(self._o_lo, self._o_hi, dtype=np.float32)
        self._obs_dim = self._o_lo.shape[0]

        # ---- episode state
        self._S = np.zeros((k + 1, 4))  # row 0: robot, rows 1..k: obstacles
        self._x: Optional[np.ndarray] = None
        self._X = self._S[1:]
        self._d_goal = 0.0
        self._robot_w = None
        self._FA = np.zeros((N, k, 4))
        self._t = 0
        self._in_tube = True
        self._collision = False
        self._success = False
        self._acc = np.zeros((N, k, 2))
        self._traj = np.zeros((N + 1, 4))
        self._inputs = np.zeros((N, 2))
        self._obs_traj = np.zeros((N + 1, k, 4))
        self._space: Optional[pymunk.Space] = None
        self._bodies: List[pymunk.Body] = []
        self._keep_out: List[np.ndarray] = []
        self._renderer: Optional[FrameRenderer] = None

    # ------------------------------------------------------------------ properties
    @property
    def state(self) -> Optional[np.ndarray]:
        """Copy of the robot's state x_t = [p_x, p_y, v_x, v_y]."""
        return None if self._x is None else self._x.copy()

    @property
    def obstacle_states(self) -> np.ndarray:
        """Copy of the obstacles' states, shape (k, 4)."""
        return self._X.copy()

    @property
    def t(self) -> int:
        return self._t

    @property
    def horizon(self) -> int:
        return self._N

    def rigid_body_obstacles(self) -> list:
        """The obstacles at their current states as ``RigidBodyObstacle`` objects (models
        layer), with shapes augmented by the robot's radius: the point-robot keep-out bodies a
        shield predicts with (see :meth:`ObstacleModel.as_rigid_body`)."""
        if self._x is None:
            raise RuntimeError("rigid_body_obstacles: call reset() first")
        return [m.as_rigid_body(self._X[j], self.robot_radius) for j, m in enumerate(self.obstacle_models)]

    @property
    def safe_separation(self) -> np.ndarray:
        """Centre distances r_j below which the robot touches obstacle j (radius sums)."""
        return self._sep.copy()

    @property
    def trajectory(self) -> np.ndarray:
        """Robot states x_0..x_t, shape (t+1, 4)."""
        return self._traj[: self._t + 1].copy()

    @property
    def obstacle_trajectories(self) -> np.ndarray:
        """Obstacle states at t = 0..t, shape (t+1, k, 4)."""
        return self._obs_traj[: self._t + 1].copy()

    @property
    def applied_inputs(self) -> np.ndarray:
        """Robot inputs u_0..u_{t-1} actually applied (after clipping), shape (t, 2)."""
        return self._inputs[: self._t].copy()

    @property
    def past_obstacle_accelerations(self) -> np.ndarray:
        """Accelerations a_0..a_{t-1} that drove the obstacles so far, shape (t, k, 2).

        Future draws are never exposed.
        """
        return self._acc[: self._t].copy()

    @property
    def keep_out_sets(self) -> List[np.ndarray]:
        """Polygons (vertex arrays) attached with :meth:`set_keep_out_sets`."""
        return [V.copy() for V in self._keep_out]

    def set_keep_out_sets(self, sets) -> None:
        """Attach keep-out sets to draw (e.g. a shield's current probabilistic occupied sets).

        Parameters
        ----------
        sets : iterable of Polytope (or nested iterables of them), or None
            Polytopes in the position plane (dimension 2), or in the 4-D state space (then
            projected onto the positions). ``None`` or ``[]`` clears them. Only rendering
            uses them; they do not change the dynamics or the episode's end.
        """
        out: List[np.ndarray] = []

        def visit(item, path):
            if item is None:
                return
            if hasattr(item, "A") and hasattr(item, "b") and hasattr(item, "dim"):
                if item.dim < 2:
                    raise ValueError(f"sets{path}: expected a polytope of dimension >= 2, got {item.dim}")
                P = item if item.dim == 2 else item.project([0, 1])
                if P.is_empty():
                    return
                if not P.is_bounded():
                    raise ValueError(f"sets{path}: the keep-out polytope must be bounded")
                V = P.vertices()
                if V.shape[0] >= 3:
                    out.append(order_polygon(V))
                return
            if isinstance(item, (str, bytes)) or not hasattr(item, "__iter__"):
                raise TypeError(f"sets{path}: expected Polytope objects, got {type(item).__name__}")
            for i, sub in enumerate(item):
                visit(sub, f"{path}[{i}]")

        visit(sets, "")
        self._keep_out = out

    # ------------------------------------------------------------------ validation helpers
    def _inside_region(self, p, margin: float = 0.0) -> bool:
        return bool(np.all(self._region_A @ p <= self._region_b - margin))

    def _check_obstacle_states(self, X, name: str) -> None:
        for j in range(X.shape[0]):
            if not self._inside_region(X[j, :2], margin=self._radii[j]):
                raise ValueError(
                    f"{name}: obstacle {j} at {X[j, :2].tolist()} does not fit inside the walled "
                    f"safe region (its radius is {self._radii[j]:g})"
                )
            for i in range(j):
                if np.linalg.norm(X[i, :2] - X[j, :2]) < self._radii[i] + self._radii[j]:
                    raise ValueError(f"{name}: obstacles {i} and {j} overlap")

    def _check_robot(self, x, name: str, X) -> None:
        if not np.all(self._tube_G @ x <= self._tube_h + 1e-9):
            raise ValueError(f"{name}: {x.tolist()} is not in the safe region × velocity box (T_0)")
        d2 = np.sum((X[:, :2] - x[:2]) ** 2, axis=1)
        if np.any(d2 < self._sep2):
            raise ValueError(f"{name}: the robot at {x[:2].tolist()} touches an obstacle")

    # ------------------------------------------------------------------ physics
    def _build_space(self) -> None:
        space = pymunk.Space()
        space.gravity = (0.0, 0.0)
        space.damping = 1.0
        for quad in self._wall_quads:
            wall = pymunk.Poly(space.static_body, quad)
            wall.elasticity = self.restitution
            wall.friction = 0.0
            space.add(wall)
        bodies = []
        for j in range(self._n_obs):
            body = pymunk.Body(1.0, float("inf"))
            body.position = (float(self._X[j, 0]), float(self._X[j, 1]))
            body.velocity = (float(self._X[j, 2]), float(self._X[j, 3]))
            shape = pymunk.Circle(body, float(self._radii[j]))
            shape.elasticity = 1.0
            shape.friction = 0.0
            space.add(body, shape)
            bodies.append(body)
        self._space = space
        self._bodies = bodies

    def _move_obstacles(self, X: np.ndarray, Xn: np.ndarray) -> np.ndarray:
        """Move the pymunk bodies from X to the model's proposal Xn (modified in place).

        Each body moves along the chord p → p⁺ for the step (``substeps`` pymunk steps). A
        body whose velocity pymunk changed had a contact: its position becomes pymunk's and
        the contact's velocity change is added to the model velocity. Otherwise its state is
        exactly the model's. Returns a (k,) bool array of contacts.
        """
        chord = ((Xn[:, :2] - X[:, :2]) * self._inv_T).tolist()
        bodies = self._bodies
        fastest = 0.0
        for body, (cx, cy) in zip(bodies, chord):
            body.velocity = (cx, cy)
            fastest = max(fastest, abs(cx), abs(cy))
        # at least `substeps` pymunk steps, more when a body would move over half its radius
        n_sub = self.substeps
        far = fastest * self.sampling_time * self._inv_max_sub_disp
        if far > n_sub:
            n_sub = int(math.ceil(far))
        dt = self.sampling_time / n_sub
        step = self._space.step
        for _ in range(n_sub):
            step(dt)
        contact = [False] * self._n_obs
        for j, body in enumerate(bodies):
            vx, vy = body.velocity
            cx, cy = chord[j]
            if vx != cx or vy != cy:
                contact[j] = True
                px, py = body.position
                Xn[j, 0] = px
                Xn[j, 1] = py
                Xn[j, 2] += vx - cx
                Xn[j, 3] += vy - cy
            else:
                body.position = (Xn[j, 0].item(), Xn[j, 1].item())
        return np.array(contact)

    # ------------------------------------------------------------------ gymnasium API
    def _make_obs(self) -> np.ndarray:
        obs = np.empty(self._obs_dim, dtype=np.float32)
        obs[:-1] = self._S.reshape(-1)
        obs[-1] = (self._N - self._t) / self._N
        np.maximum(obs, self._o_lo, out=obs)
        np.minimum(obs, self._o_hi, out=obs)
        return obs

    def _info(self, clipped: bool, cost: float, contact=None) -> Dict[str, Any]:
        return {
            "t": self._t,
            "in_tube": self._in_tube,
            "collision": self._collision,
            "cost": cost,
            "is_success": self._success,
            "action_clipped": clipped,
            "obstacles": self._X.copy(),
            "obstacle_contact": np.zeros(self._n_obs, dtype=bool) if contact is None else contact,
        }

    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None):
        """Start an episode (see Starting State); ``options``: ``"x0"``, ``"obstacle_states"``."""
        super().reset(seed=seed)
        x0 = self._default_robot.copy()
        X0 = np.zeros((self._n_obs, 4))
        X0[:, :2] = self._obstacle_starts
        if options:
            unknown = set(options) - {"x0", "obstacle_states"}
            if unknown:
                raise ValueError(f"options: unknown keys {sorted(unknown)}; accepted: ['obstacle_states', 'x0']")
            if options.get("obstacle_states") is not None:
                X0 = _array(options["obstacle_states"], "options['obstacle_states']", (self._n_obs, 4))
                self._check_obstacle_states(X0, "options['obstacle_states']")
            if options.get("x0") is not None:
                x0 = _array(options["x0"], "options['x0']", (4,))
        if options and (options.get("x0") is not None or options.get("obstacle_states") is not None):
            self._check_robot(x0, "options['x0']", X0)
        # a_t = μ + L z_t for every obstacle at once (block-diagonal factor), then F a_t
        z = self.np_random.standard_normal((self._N, 2 * self._n_obs))
        acc = self._acc_mean_flat + z @ self._acc_factor_bd
        self._acc = acc.reshape(self._N, self._n_obs, 2)
        self._FA = (acc @ self._F_bd).reshape(self._N, self._n_obs, 4)
        if self.robot_noise_std > 0:
            self._robot_w = self.robot_noise_std * self.np_random.standard_normal((self._N, 4))
        else:
            self._robot_w = None
        self._S = np.vstack([x0[None, :], X0])
        self._x, self._X = self._S[0], self._S[1:]
        self._d_goal = self._goal_distance(x0)
        self._t = 0
        self._in_tube = True
        self._collision = False
        self._success = False
        self._traj = np.zeros((self._N + 1, 4))
        self._traj[0] = x0
        self._inputs = np.zeros((self._N, 2))
        self._obs_traj = np.zeros((self._N + 1, self._n_obs, 4))
        self._obs_traj[0] = X0
        self._build_space()
        if self.render_mode == "human":
            self.render()
        return self._make_obs(), self._info(False, 0.0)

    def _goal_distance(self, p) -> float:
        return max(math.hypot(p[0] - self.goal_center[0], p[1] - self.goal_center[1]) - self.goal_radius, 0.0)

    def step(self, action):
        if self._x is None:
            raise RuntimeError("step: call reset() before step()")
        t = self._t
        if t >= self._N:
            raise RuntimeError(f"step: the horizon N={self._N} has been reached; call reset()")
        u, clipped = self._action_box.clip(action)
        S = self._S
        Sn = S @ self._AT  # robot (row 0) and obstacles share A
        x_next = Sn[0]
        x_next += self._Br @ u
        if self._robot_w is not None:
            x_next += self._robot_w[t]
        Xn = Sn[1:]
        Xn += self._FA[t]
        contact = self._move_obstacles(S[1:], Xn)
        t1 = t + 1
        self._S, self._x, self._X = Sn, x_next, Xn
        self._t = t1
        self._traj[t1] = x_next
        self._inputs[t] = u
        self._obs_traj[t1] = Xn

        inside = bool((self._tube_G @ x_next <= self._tube_h).all())
        diff = Xn[:, :2] - x_next[:2]
        hit = bool(((diff * diff).sum(axis=1) < self._sep2).any())
        if not hit and self.continuous_collision:
            hit = self._segment_collision(S[0, :2], x_next[:2], S[1:, :2], Xn[:, :2])
        was_safe = self._in_tube and not self._collision
        self._in_tube = self._in_tube and inside
        self._collision = self._collision or hit
        safe_now = self._in_tube and not self._collision
        d_prev, d_next = self._d_goal, self._goal_distance(x_next)
        self._d_goal = d_next
        reached = safe_now and d_next <= 0.0
        self._success = self._success or reached

        reward = self._progress_scale * (d_prev - d_next) - self._effort_scale * math.hypot(u[0], u[1])
        if reached:
            reward += self.success_bonus
        if was_safe and not safe_now:
            reward -= self.violation_penalty
        terminated = (not safe_now) or self._success or t1 == self._N
        obs = self._make_obs()
        info = {
            "t": t1,
            "in_tube": self._in_tube,
            "collision": self._collision,
            "cost": 0.0 if (inside and not hit) else 1.0,
            "is_success": self._success,
            "action_clipped": clipped,
            "obstacles": Xn.copy(),
            "obstacle_contact": contact,
        }
        if self.render_mode == "human":
            self.render()
        return obs, float(reward), bool(terminated), False, info

    def _segment_collision(self, p0, p1, Q0, Q1) -> bool:
        """Whether the robot's segment p0→p1 comes within the separation of an obstacle's Q0→Q1."""
        d0 = Q0 - p0  # relative position at s = 0, (k, 2)
        dv = (Q1 - Q0) - (p1 - p0)  # relative displacement over the step
        vv = np.einsum("ij,ij->i", dv, dv)
        s = np.where(vv > 0, np.clip(-np.einsum("ij,ij->i", d0, dv) / np.where(vv > 0, vv, 1.0), 0.0, 1.0), 0.0)
        closest = d0 + s[:, None] * dv
        return bool(np.any(np.einsum("ij,ij->i", closest, closest) < self._sep2))

    # ------------------------------------------------------------------ rendering
    _OBSTACLE_COLOURS = ("tab:red", "hotpink", "black", "tab:purple", "tab:brown", "tab:olive")

    def render(self):
        """``rgb_array``: (H, W, 3) uint8 frame of the scene; ``human``: show it."""
        if self.render_mode is None:
            gym.logger.warn(
                "render() called without a render_mode; create the env with "
                'gym.make(id, render_mode="rgb_array")'
            )
            return None
        if self._renderer is None:
            lo, hi = SEED_SAFE_REGION.min(axis=0) - 3.0, SEED_SAFE_REGION.max(axis=0) + 3.0
            R = FrameRenderer(
                (lo[0], hi[0]), (lo[1], hi[1]), xlabel="x (m)", ylabel="y (m)", equal_aspect=True, size=(480, 480)
            )
            R.polygon(self._region_vertices, facecolor="tab:green", edgecolor="darkgreen", alpha=0.15, lw=2.0)
            R.circle(self.goal_center, self.goal_radius, facecolor="gold", edgecolor="darkorange", alpha=0.7)
            self._renderer = R
        polys = [(V, dict(facecolor="grey", edgecolor="dimgrey", alpha=0.25)) for V in self._keep_out]
        circles = []
        if self._x is not None:
            for j in range(self._n_obs):
                col = self._OBSTACLE_COLOURS[j % len(self._OBSTACLE_COLOURS)]
                circles.append((self._X[j, :2], self._radii[j], dict(facecolor=col, edgecolor="k")))
            circles.append((self._x[:2], self.robot_radius, dict(facecolor="tab:blue", edgecolor="k", alpha=0.6)))
        traj = self._traj[: self._t + 1, :2] if self._x is not None else np.zeros((0, 2))
        status = "collision" if self._collision else ("left region" if not self._in_tube else ("goal" if self._success else ""))
        frame = self._renderer.frame(
            traj,
            title=f"stochastic obstacles   t = {self._t}/{self._N}   {status}",
            polygons=polys,
            circles=circles,
            head_color="tab:red" if (self._collision or not self._in_tube) else "tab:blue",
        )
        return self._deliver(frame)

    # Pickling (LazyRendererMixin): pymunk spaces pickle natively, with their cached contact
    # impulses, so a restored env continues bit-for-bit; only the matplotlib figure is dropped.

    def __setstate__(self, state):
        self.__dict__.update(state)


def _wall_slabs(vertices: np.ndarray, thickness: float = 10.0, overhang: float = 10.0):
    """Thick static walls: for each edge of the convex polygon, a slab outside it.

    The slab's inner face is the edge itself (extended by ``overhang`` at both ends so the
    corners are closed); its thickness makes tunnelling through a wall impossible at the
    speeds of the scene (thin segments let fast bodies squeeze out at corners).
    """
    V = np.asarray(vertices, dtype=float)
    centre = V.mean(axis=0)
    quads = []
    for i in range(len(V)):
        a, b = V[i], V[(i + 1) % len(V)]
        e = (b - a) / np.linalg.norm(b - a)
        n = np.array([e[1], -e[0]])
        if n @ (a - centre) < 0:  # outward normal
            n = -n
        a0, b0 = a - overhang * e, b + overhang * e
        quads.append([tuple(a0), tuple(b0), tuple(b0 + thickness * n), tuple(a0 + thickness * n)])
    return quads


def _positive(value, name: str) -> float:
    v = check_nonnegative(value, name)
    if v <= 0:
        raise ValueError(f"{name}: expected a positive number, got {value!r}")
    return v


def _points(value, name: str) -> np.ndarray:
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected a (k, 2) array of numbers") from exc
    if arr.ndim != 2 or arr.shape[1] != 2 or arr.shape[0] < 1:
        raise ValueError(f"{name}: expected a (k, 2) array with k >= 1, got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name}: expected finite numbers")
    return arr


def _array(value, name: str, shape) -> np.ndarray:
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name}: expected an array of shape {shape}") from exc
    if arr.size != int(np.prod(shape)):
        raise ValueError(f"{name}: expected an array of shape {shape}, got shape {arr.shape}")
    arr = arr.reshape(shape)
    if not np.isfinite(arr).all():
        raise ValueError(f"{name}: expected finite numbers")
    return arr
