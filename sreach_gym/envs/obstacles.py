"""Stochastic motion planning among moving rigid-body obstacles (pymunk), §3.7.3 of the seed."""

from __future__ import annotations

import math
import warnings
from typing import Any, Dict, List, Optional

import numpy as np
import pymunk

from ..models.scene import (
    DEFAULT_TIME_SCALE,
    SCENE_PARAMETERS,
    SEED_GOAL,
    SEED_SAFE_REGION,
    ObstacleModel,
    ObstacleScene,
    double_integrator_matrices,
    finite_array,
)
from .base import ReachEnv, check_flag, check_horizon, check_nonnegative
from .rendering import FrameRenderer, overlay_polygons

__all__ = [
    "ObstacleModel",
    "ObstacleScene",
    "StochasticObstaclesEnv",
    "double_integrator_matrices",
    "SEED_SAFE_REGION",
    "SEED_GOAL",
]

# pymunk shape filter categories and collision types
_ROBOT, _OBSTACLE, _WALL = 1, 2, 4
_ROBOT_TYPE, _OBSTACLE_TYPE0 = 1, 100

def _record_touch(arbiter, space, touching: list) -> None:
    """pymunk pre-solve callback of the robot's sensor: note the obstacle it touches."""
    a, b = arbiter.shapes
    touching.append((b if a.collision_type == _ROBOT_TYPE else a).collision_type - _OBSTACLE_TYPE0)


class StochasticObstaclesEnv(ReachEnv):
    r"""Drive a double-integrator robot to a goal among stochastically moving rigid bodies.

    ## Description

    §3.7.3 of the seed. A robot with double-integrator dynamics (T_Δ = 0.25 s, state
    [p_x, p_y, v_x, v_y], acceleration input U = [−2, 2]²) starts at (10, 0) at rest and must
    reach the goal Ball((40, 35), 2) inside the convex safe region
    conv((50, 40), (40, 0), (0, −5), (10, 30)) within N = 60 steps (15 s), avoiding three
    circular obstacles. The env is built from an :class:`ObstacleScene`
    (``env.unwrapped.scene``): the robot's ``ReachProblem`` (``env.unwrapped.problem``: the
    double integrator with U and (by default zero) Gaussian process noise, and the viability
    tube "safe region × [−v_max, v_max]²", v_max = ``max_speed`` = 10 m/s), the obstacle
    models (``env.unwrapped.obstacle_models``, :class:`ObstacleModel`), their starts and
    radii. The robot part (stepping, tube, action clipping, disturbances) is
    :class:`ReachEnv`'s.

    **Default scene = the model the obstacle shield certifies.** Obstacle j is driven by a
    Gaussian acceleration a_j ~ N(μ_j, Σ_j), drawn once per step with ``np_random`` and held
    over the step, and moves exactly by its linear model (3.58) x⁺ = A x + F a (A, F the
    double integrator's): the robot and the obstacles are kinematic pymunk bodies with their
    circle shapes; each step pymunk moves every body along the chord of its model step (one
    pymunk step of T_Δ), and the state at the sampling instant is the model's A x + F a. There
    are no walls and no obstacle–obstacle contacts (shape filters: obstacles only meet the
    robot), so an obstacle may leave the region. The robot's shape is a pymunk sensor: the
    robot–obstacle contact **detected by pymunk** at the sampling instants is the violation —
    a centre distance below ``safe_separation[j]`` = robot radius + obstacle radius, exactly
    the event the shield bounds. ``info["obstacles"]`` holds the obstacle states (3, 4).

    **``contacts=True``: the contact-rich scene, OUTSIDE the certificate.** Obstacles are
    dynamic pymunk bodies inside thick static walls along the region's edges, with elastic
    contacts (restitution ``restitution``, no friction, no rotation) between obstacles and
    with the walls. Between contacts they follow the same linear model; in a step with a
    contact the position is pymunk's and the velocity is the model's plus the contact's
    velocity change (``info["obstacle_contact"]``). The shield's probability statement is
    about the linear models, not about this scene (wall bounces send obstacles back, e.g.
    toward a chasing robot).

    Choices where the seed's numbers make no sensible scene (all are kwargs):

    - μ_j are **accelerations**: the seed's F_obs = B_robot makes w an acceleration, and with
      obstacle 3 at rest at (70, 80) and a = (−3, −5) its mean reaches (43, 35), the goal, at
      t = 4.25 s, just as the seed reports.
    - At the seed's scale the obstacles cross the whole region in about 4 s. The env plays
      the scene in slow motion by ``time_scale`` c = 2: a ~ N(μ_j / c², Σ / c³) (re-timing a
      double integrator driven by white acceleration noise by t → t / c), so the 15 s episode
      shows the seed's first 7.5 s of obstacle motion: every obstacle crosses the region
      about once, σ(a) = (0.57, 0.27) m/s²; a 13-step prediction (the seed's control horizon)
      has position standard deviations (0.96, 0.46) m, the whole episode (9.6, 4.5) m.
      ``time_scale=1`` is the seed's law.
    - Obstacle 3 starts where the seed's mean path of obstacle 3 enters the region,
      (44, 36.5), so it sweeps through the goal area first and then down across the middle,
      as in the seed. Obstacles 1 and 2 start at the seed's (10, 25) and (35, 5); all start
      at rest. ``obstacle_starts`` / ``obstacle_means`` / ``obstacle_cov`` override the scene,
      ``scene=`` replaces it.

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

    | Num          | Observation                        | Min (≈)   | Max (≈)  |
    |--------------|------------------------------------|-----------|----------|
    | 0, 1         | robot position (m)                 | −5, −10   | 55, 45   |
    | 2, 3         | robot velocity (m/s)               | −15.75    | 15.75    |
    | 4+4j, 5+4j   | obstacle j position (j = 0, 1, 2)  | see below | see below|
    | 6+4j, 7+4j   | obstacle j velocity                | −51.06    | 51.06    |
    | 16           | (N − t)/N, normalised time-to-go   | 0         | 1        |

    Robot positions are bounded by the region's bounding box plus 5 m, its velocity by
    1.5 (v_max + 2 T_Δ). Obstacle positions: that box joined with the obstacle's predicted
    mean ± 8 standard deviations over the episode from its default start (the default scene
    has no walls; with ``contacts=True`` just the box); obstacle velocities by
    v_obs = 1.5 (‖μ‖ N T_Δ + 8 σ T_Δ √N) + 5. Observations are clipped to the bounds (states
    never are); clipping bites with negligible probability.

    ## Rewards

    r_t = ``progress_weight`` · (d_t − d_{t+1}) / d_ref − ``effort_weight`` · ‖u_t‖₂ /
    (√2 · 2) + ``success_bonus`` · 1[goal reached] − ``violation_penalty`` · 1[first unsafe
    step], with d the distance from the robot's position to the goal ball and d_ref that
    distance from the default start (≈ 44 m); the effort term is the seed's cost Σ‖u‖₂.
    Defaults: 1, 0.01, 1, 0.

    ## Starting State

    Robot at (10, 0) at rest (the seed's x_robot[0]); obstacles at rest at the starts above.
    All randomness is in the obstacles' accelerations. ``reset(options={"x0": [4 numbers],
    "obstacle_states": (3, 4) array})`` overrides either (the robot must be in the tube and
    touch no obstacle; with ``contacts=True`` the obstacles must also fit inside the walls
    without overlapping each other).

    ## Episode End

    Unsafe: the robot touches an obstacle (pymunk contact at a sampling instant, i.e. centre
    distance < robot radius + obstacle radius; ``info["collision"]`` becomes True) or leaves
    the safe region or the velocity box (``info["in_tube"]`` becomes False); ``info["cost"]``
    is 1.0 on every unsafe step, ``info["violated"]`` is the sticky flag. Termination: the
    first unsafe step (unless ``terminate_on_violation=False``: then the episode goes on and
    ``info["episode_cost"]`` counts the unsafe steps), the goal reached with the path safe so
    far (``info["is_success"]``), or t = N. Truncation: ``TimeLimit`` at
    ``max_episode_steps = N`` (registered for N = 60). ``info["constraint_values"]``: the
    tube's 8 rows G x − h, then r_j − ‖p − p_j‖ per obstacle (≤ 0 satisfied).
    ``continuous_collision=True`` also counts contacts between sampling instants (along the
    straight segments between consecutive positions; outside the certificate).
    ``info["obstacle_touch"]`` (k,) says which obstacles pymunk found touching the robot at
    this sampling instant; ``info["obstacle_contact"]`` which ones had a wall or obstacle
    contact in the step (``contacts=True`` only).

    ## Arguments

    ```python
    import gymnasium as gym, sreach_gym
    env = gym.make("sreach_gym/StochasticObstacles-v0", render_mode="rgb_array")
    frame = env.unwrapped.render_overlay(polytopes)   # the frame with extra polygons (e.g. keep-out sets)
    walled = gym.make("sreach_gym/StochasticObstacles-v0", contacts=True)   # outside the certificate
    ```

    - Scene (keywords of :meth:`ObstacleScene.default`): ``horizon`` (60), ``time_scale`` (2; 1 = the
      seed's law), ``noise_scale`` (extra std multiplier of the obstacle accelerations),
      ``obstacle_starts`` ((k, 2), k ≥ 1 obstacles; with ``obstacle_means`` (k, 2) and
      ``obstacle_cov`` (2, 2)), ``obstacle_radius`` (1), ``robot_radius`` (1), ``max_speed``
      (10), ``robot_noise_std`` (0: the seed's deterministic robot); or ``scene`` (an
      :class:`ObstacleScene`, instead of these).
    - Physics: ``contacts`` (False), ``restitution`` (1), ``substeps`` (minimum pymunk steps
      per env step with contacts, 5; more are taken when a body would move over half its
      radius in one), ``continuous_collision`` (False).
    - Rewards: ``progress_weight``, ``effort_weight``, ``success_bonus``,
      ``violation_penalty``; and ``terminate_on_violation`` (True), ``render_mode``.

    ## Version History

    - v0: initial release. Revised: built on ``ReachEnv`` from an ``ObstacleScene``; the
      default scene follows the linear models exactly (no walls, no obstacle contacts; the
      old walled scene is ``contacts=True``); ``terminate_on_violation``, ``info["violated"]``,
      ``info["episode_cost"]``, ``info["constraint_values"]``; ``render_overlay`` replaces
      ``set_keep_out_sets`` (deprecated).
    """

    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 8}
    axis_labels = ("x (m)", "y (m)")
    equal_aspect = True
    reset_options = ("obstacle_states", "x0")

    def __init__(
        self,
        *,
        contacts: bool = False,
        restitution: float = 1.0,
        substeps: int = 5,
        continuous_collision: bool = False,
        progress_weight: float = 1.0,
        effort_weight: float = 0.01,
        success_bonus: float = 1.0,
        scene: Optional[ObstacleScene] = None,
        **kwargs,
    ):
        self.check_keywords(kwargs, extra=SCENE_PARAMETERS)
        given = {k: kwargs.pop(k) for k in SCENE_PARAMETERS if k in kwargs}
        self.scene = _scene_from(scene, given)
        self.contacts = check_flag(contacts, "contacts")
        self.restitution = check_nonnegative(restitution, "restitution")
        if self.restitution > 1:
            raise ValueError(f"restitution: expected a number in [0, 1], got {restitution!r}")
        self.substeps = check_horizon(substeps, "substeps")
        self.continuous_collision = check_flag(continuous_collision, "continuous_collision")
        self.progress_weight = check_nonnegative(progress_weight, "progress_weight")
        self.effort_weight = check_nonnegative(effort_weight, "effort_weight")
        self.success_bonus = check_nonnegative(success_bonus, "success_bonus")
        self.time_scale = float(given.get("time_scale", DEFAULT_TIME_SCALE)) if scene is None else None
        self.noise_scale = float(given.get("noise_scale", 1.0)) if scene is None else None
        self._init_obstacles()
        kwargs.setdefault("time_in_obs", True)
        if kwargs.get("disturbance") is not None:
            raise ValueError("disturbance: the obstacle env's laws live in its scene (the robot's and every "
                             "obstacle's); pass scene=ObstacleScene(...) with the laws instead")
        for key in ("observation_noise", "observation_matrix", "initial_cov"):
            if kwargs.get(key) is not None:
                raise ValueError(f"{key}: the obstacle env observes the robot and the obstacles exactly (its shield "
                                 "certifies from exact states; noisy measurements are for the linear envs)")
        super().__init__(self.scene.problem, **kwargs)  # the ReachEnv options
        self._check_obstacle_states(self.scene.obstacle_starts, "obstacle_starts")
        g, x0 = self.scene.goal_center, self.scene.robot_start
        d_ref = max(float(np.linalg.norm(x0[:2] - g)) - self.scene.goal_radius, 1e-9)
        self._progress_scale = self.progress_weight / d_ref
        self._effort_scale = self.effort_weight / (2.0 * math.sqrt(2.0))

    # ------------------------------------------------------------------ construction
    @property
    def model_exact(self) -> bool:
        """Whether the scene moves exactly as the linear Gaussian models of ``problem`` and
        ``obstacle_models`` (the default scene); ``False`` with ``contacts=True`` (walls and
        obstacle contacts are outside them). ``ShieldWrapper`` warns on ``False``."""
        return not self.contacts

    def _init_obstacles(self) -> None:
        """Arrays for stepping the obstacles: A and F (shared, or one per obstacle) and the
        factors L_j that turn standard normals into the accelerations a_j = μ_j + L_j z."""
        sc = self.scene
        models = list(sc.obstacle_models)
        self.obstacle_models: List[ObstacleModel] = models
        k, N = sc.n_obstacles, sc.horizon
        self._n_obs = k
        self._radii, self._sep = sc.radii, sc.separations
        self._sep2 = self._sep**2
        self.sampling_time = T = sc.sampling_time
        self._inv_T = 1.0 / T
        self._inv_max_sub_disp = 1.0 / (0.5 * float(np.min(self._radii)))
        A0, F0 = models[0].A, models[0].F
        self._obs_AT = np.ascontiguousarray(A0.T) if all(np.array_equal(m.A, A0) for m in models) else None
        self._obs_FT = np.ascontiguousarray(F0.T) if all(np.array_equal(m.F, F0) for m in models) else None
        self._obs_A = np.stack([m.A for m in models])
        self._obs_F = np.stack([m.F for m in models])
        self._acc_mean = np.stack([m.noise.mean for m in models])  # (k, 2)
        # L_j with L_j L_jᵀ = Σ_j (zero-padded to 2 columns): a_j = μ_j + L_j z_j
        self._acc_factor = np.stack([np.pad(m.noise.sqrt_cov, ((0, 0), (0, 2 - m.noise.sqrt_cov.shape[1]))) for m in models])
        self._X = np.array(sc.obstacle_starts)
        self._acc = np.zeros((N, k, 2))
        self._FA = np.zeros((N, k, 4))
        self._obs_traj = np.zeros((N + 1, k, 4))
        self._contact = np.zeros(k, dtype=bool)
        self._touch = np.zeros(k, dtype=bool)
        self._collision = False
        self._d_goal = self._d_next = 0.0
        self._space: Optional[pymunk.Space] = None
        self._bodies: List[pymunk.Body] = []
        self._robot_body: Optional[pymunk.Body] = None
        self._touching: list = []
        self._keep_out: List[np.ndarray] = []

    def _observation_bounds(self):
        """Robot box, obstacle boxes (see the class docstring), then the time-to-go."""
        sc, N = self.scene, self.scene.horizon
        T = sc.sampling_time
        V = sc.region_vertices()
        p_lo, p_hi = V.min(axis=0) - 5.0, V.max(axis=0) + 5.0
        lo0, hi0 = sc.problem.tube[0].bounding_box()
        v_r = 1.5 * (float(np.max(np.abs(np.concatenate([lo0[2:], hi0[2:]])))) + 2.0 * T)
        lows, highs = [p_lo, [-v_r, -v_r]], [p_hi, [v_r, v_r]]
        models = sc.obstacle_models
        sig = max(float(np.sqrt(np.max(np.linalg.eigvalsh(m.noise.cov)))) for m in models)
        mu = max(float(np.linalg.norm(m.noise.mean)) for m in models)
        v_o = 1.5 * (mu * N * T + 8.0 * sig * T * math.sqrt(N)) + 5.0
        for m, x0 in zip(models, sc.obstacle_starts):
            lo, hi = p_lo, p_hi
            if not self.contacts:  # no walls: wherever the model takes the obstacle (±8σ)
                means, covs = m.predict(x0, N)
                sd = np.sqrt(np.maximum(np.diagonal(covs, axis1=1, axis2=2)[:, :2], 0.0))
                lo = np.minimum(lo, (means[:, :2] - 8.0 * sd).min(axis=0))
                hi = np.maximum(hi, (means[:, :2] + 8.0 * sd).max(axis=0))
            lows.append(np.concatenate([lo, [-v_o, -v_o]]))
            highs.append(np.concatenate([hi, [v_o, v_o]]))
        if self._time_in_obs:
            lows.append([0.0])
            highs.append([1.0])
        return np.concatenate([np.asarray(a, float) for a in lows]), np.concatenate([np.asarray(a, float) for a in highs])

    # ------------------------------------------------------------------ properties
    @property
    def obstacle_states(self) -> np.ndarray:
        """Copy of the obstacles' states, shape (k, 4)."""
        return self._X.copy()

    @property
    def safe_separation(self) -> np.ndarray:
        """Centre distances r_j below which the robot touches obstacle j (radius sums)."""
        return self._sep.copy()

    @property
    def obstacle_trajectories(self) -> np.ndarray:
        """Obstacle states at t = 0..t, shape (t+1, k, 4)."""
        return self._obs_traj[: self._t + 1].copy()

    @property
    def past_obstacle_accelerations(self) -> np.ndarray:
        """Accelerations a_0..a_{t-1} that drove the obstacles so far, shape (t, k, 2).

        Future draws are never exposed.
        """
        return self._acc[: self._t].copy()

    @property
    def body_positions(self) -> np.ndarray:
        """Positions of the obstacles' pymunk bodies, shape (k, 2): where pymunk tests the
        robot's contacts (the model's positions, up to float rounding, in the default scene)."""
        if self._space is None:
            raise RuntimeError("body_positions: call reset() first")
        return np.array([tuple(b.position) for b in self._bodies])

    @property
    def safe_region(self):
        return self.scene.safe_region

    @property
    def goal_center(self) -> np.ndarray:
        return self.scene.goal_center.copy()

    @property
    def goal_radius(self) -> float:
        return self.scene.goal_radius

    @property
    def robot_radius(self) -> float:
        return self.scene.robot_radius

    @property
    def max_speed(self) -> float:
        lo, hi = self.problem.tube[0].bounding_box()
        return float(hi[2])

    @property
    def robot_noise_std(self) -> float:
        return float(np.sqrt(np.max(np.diag(self.problem.system.disturbance.cov))))

    def rigid_body_obstacles(self) -> list:
        """The obstacles at their current states as ``RigidBodyObstacle`` objects (models
        layer), with shapes augmented by the robot's radius: the point-robot keep-out bodies a
        shield predicts with (see :meth:`ObstacleModel.as_rigid_body`)."""
        if self._x is None:
            raise RuntimeError("rigid_body_obstacles: call reset() first")
        return [m.as_rigid_body(self._X[j], self.robot_radius) for j, m in enumerate(self.obstacle_models)]

    # ------------------------------------------------------------------ validation
    def _check_obstacle_states(self, X, name: str) -> None:
        """With walls (``contacts=True``): every obstacle fits inside them, none overlap."""
        if not self.contacts:
            return
        A, b = self.scene.safe_region.A, self.scene.safe_region.b
        for j in range(X.shape[0]):
            if not np.all(A @ X[j, :2] <= b - self._radii[j]):
                raise ValueError(
                    f"{name}: obstacle {j} at {X[j, :2].tolist()} does not fit inside the walled "
                    f"safe region (its radius is {self._radii[j]:g})"
                )
            for i in range(j):
                if np.linalg.norm(X[i, :2] - X[j, :2]) < self._radii[i] + self._radii[j]:
                    raise ValueError(f"{name}: obstacles {i} and {j} overlap")

    # ------------------------------------------------------------------ physics
    def _build_space(self) -> None:
        """The pymunk space: the robot (kinematic sensor), the obstacles (kinematic, meeting
        only the robot; with ``contacts``: dynamic, with walls)."""
        space = pymunk.Space()
        space.gravity = (0.0, 0.0)
        space.damping = 1.0
        self._touching = []
        space.on_collision(_ROBOT_TYPE, None, pre_solve=_record_touch, data=self._touching)
        obstacle_mask = _ROBOT | (_OBSTACLE | _WALL if self.contacts else 0)
        if self.contacts:
            for quad in _wall_slabs(self.scene.region_vertices()):
                wall = pymunk.Poly(space.static_body, quad)
                wall.elasticity, wall.friction = self.restitution, 0.0
                wall.filter = pymunk.ShapeFilter(categories=_WALL, mask=_OBSTACLE)
                space.add(wall)
        self._bodies = []
        for j in range(self._n_obs):
            body = pymunk.Body(1.0, float("inf")) if self.contacts else pymunk.Body(body_type=pymunk.Body.KINEMATIC)
            shape = pymunk.Circle(body, float(self._radii[j]))
            shape.elasticity, shape.friction = 1.0, 0.0
            shape.collision_type = _OBSTACLE_TYPE0 + j
            shape.filter = pymunk.ShapeFilter(categories=_OBSTACLE, mask=obstacle_mask)
            space.add(body, shape)
            self._bodies.append(body)
        robot = pymunk.Body(body_type=pymunk.Body.KINEMATIC)
        shape = pymunk.Circle(robot, self.robot_radius)
        shape.sensor = True  # detects contacts, never pushes or is pushed
        shape.collision_type = _ROBOT_TYPE
        shape.filter = pymunk.ShapeFilter(categories=_ROBOT, mask=_OBSTACLE)
        space.add(robot, shape)
        self._space, self._robot_body = space, robot

    def _start_space(self) -> None:
        """Bodies at the episode's start. With ``contacts`` a fresh space (pymunk keeps
        contact impulses between steps, so a reused one would remember the last episode);
        the default scene's kinematic bodies carry no such state and are just placed."""
        if self.contacts or self._space is None:
            self._build_space()
        for body, (px, py, vx, vy) in zip(self._bodies, self._X.tolist()):
            body.position = (px, py)
            body.velocity = (vx, vy)
        self._robot_body.position = (self._x[0].item(), self._x[1].item())
        self._robot_body.velocity = (0.0, 0.0)

    def _move_model(self, X: np.ndarray, Xn: np.ndarray, x, x_next) -> None:
        """Default scene: every kinematic body moves along the chord of its model step in one
        pymunk step of T_Δ (re-synced to the model's state x_t first: a rounding-level
        correction); pymunk's contact test then runs at the sampling instant t+1."""
        inv_T = self._inv_T
        chord = ((Xn[:, :2] - X[:, :2]) * inv_T).tolist()
        for body, p, v in zip(self._bodies, X[:, :2].tolist(), chord):
            body.position = p
            body.velocity = v
        rb = self._robot_body
        rb.position = (x[0].item(), x[1].item())
        rb.velocity = ((x_next[0] - x[0]).item() * inv_T, (x_next[1] - x[1]).item() * inv_T)
        self._touching.clear()
        self._space.step(self.sampling_time)

    def _move_with_contacts(self, X: np.ndarray, Xn: np.ndarray, x, x_next) -> None:
        """``contacts=True``: move the dynamic bodies from X toward the model's proposal Xn
        (modified in place) in ``substeps`` pymunk steps along the chords. A body whose
        velocity pymunk changed had a contact: its position becomes pymunk's and the
        contact's velocity change is added to the model velocity; otherwise its state is the
        model's. Robot contacts are those of the last substep (the sampling instant)."""
        inv_T = self._inv_T
        chord = ((Xn[:, :2] - X[:, :2]) * inv_T).tolist()
        fastest = 0.0
        for body, (cx, cy) in zip(self._bodies, chord):
            body.velocity = (cx, cy)
            fastest = max(fastest, abs(cx), abs(cy))
        rb = self._robot_body
        rb.position = (x[0].item(), x[1].item())
        rb.velocity = ((x_next[0] - x[0]).item() * inv_T, (x_next[1] - x[1]).item() * inv_T)
        # at least `substeps` pymunk steps, more when a body would move over half its radius
        n_sub = max(self.substeps, int(math.ceil(fastest * self.sampling_time * self._inv_max_sub_disp)))
        dt = self.sampling_time / n_sub
        for i in range(n_sub):
            if i == n_sub - 1:
                self._touching.clear()
            self._space.step(dt)
        for j, body in enumerate(self._bodies):
            vx, vy = body.velocity
            cx, cy = chord[j]
            self._contact[j] = vx != cx or vy != cy
            if self._contact[j]:
                Xn[j, 0], Xn[j, 1] = body.position
                Xn[j, 2] += vx - cx
                Xn[j, 3] += vy - cy
            else:
                body.position = (Xn[j, 0].item(), Xn[j, 1].item())

    def _segment_collision(self, p0, p1, Q0, Q1) -> bool:
        """Whether the robot's segment p0→p1 comes within the separation of an obstacle's Q0→Q1."""
        d0 = Q0 - p0  # relative position at s = 0, (k, 2)
        dv = (Q1 - Q0) - (p1 - p0)  # relative displacement over the step
        vv = np.einsum("ij,ij->i", dv, dv)
        s = np.where(vv > 0, np.clip(-np.einsum("ij,ij->i", d0, dv) / np.where(vv > 0, vv, 1.0), 0.0, 1.0), 0.0)
        closest = d0 + s[:, None] * dv
        return bool(np.any(np.einsum("ij,ij->i", closest, closest) < self._sep2))

    def _goal_distance(self, p) -> float:
        g = self.scene.goal_center
        return max(math.hypot(p[0] - g[0], p[1] - g[1]) - self.scene.goal_radius, 0.0)

    # ------------------------------------------------------------------ ReachEnv hooks
    def _default_initial_state(self) -> np.ndarray:
        return np.array(self.scene.robot_start)

    def _scene_reset(self, options: dict) -> None:
        sc, N, k = self.scene, self._N, self._n_obs
        X0 = np.array(sc.obstacle_starts)
        if "obstacle_states" in options:
            X0 = finite_array(options["obstacle_states"], "options['obstacle_states']", (k, 4))
            self._check_obstacle_states(X0, "options['obstacle_states']")
        if options:
            sc.check_robot(self._x, X0, "options['x0']")
        # a_{t,j} = μ_j + L_j z_{t,j} for every step and obstacle at once, then F_j a_{t,j}
        z = self.np_random.standard_normal((N, k, 2))
        acc = self._acc = self._acc_mean + np.einsum("jcd,tjd->tjc", self._acc_factor, z)
        if self._obs_FT is not None:
            self._FA = acc @ self._obs_FT
        else:
            self._FA = np.einsum("jsc,tjc->tjs", self._obs_F, acc)
        self._X = X0
        self._obs_traj[0] = X0
        self._contact = np.zeros(k, dtype=bool)
        self._touch = np.zeros(k, dtype=bool)
        self._collision = False
        self._d_goal = self._d_next = self._goal_distance(self._x)
        self._start_space()

    def _make_obs(self, x: np.ndarray, t: int) -> np.ndarray:
        obs = np.empty(self._obs_dim, dtype=np.float32)
        obs[:4] = x
        obs[4 : 4 + 4 * self._n_obs] = self._X.reshape(-1)
        if self._time_in_obs:
            obs[-1] = (self._N - t) / self._N
        np.maximum(obs, self._o_lo, out=obs)
        np.minimum(obs, self._o_hi, out=obs)
        return obs

    def _scene_step(self, t: int, x: np.ndarray, x_next: np.ndarray) -> bool:
        X = self._X
        Xn = X @ self._obs_AT if self._obs_AT is not None else np.einsum("kij,kj->ki", self._obs_A, X)
        Xn += self._FA[t]
        if self.contacts:
            self._move_with_contacts(X, Xn, x, x_next)
        else:
            self._move_model(X, Xn, x, x_next)
        touch = self._touch = np.zeros(self._n_obs, dtype=bool)
        if self._touching:
            touch[self._touching] = True
        hit = bool(self._touching)
        if not hit and self.continuous_collision:
            hit = self._segment_collision(x[:2], x_next[:2], X[:, :2], Xn[:, :2])
        self._X = Xn
        self._obs_traj[t + 1] = Xn
        self._collision = self._collision or hit
        self._d_next = self._goal_distance(x_next)
        return hit

    def _constraint_values(self, tube_values: np.ndarray) -> np.ndarray:
        """The tube rows, then r_j − ‖p − p_j‖ per obstacle (≤ 0: not touching)."""
        d = self._X[:, :2] - self._x[:2]
        n = tube_values.shape[0]
        out = np.empty(n + self._n_obs)
        out[:n] = tube_values
        np.subtract(self._sep, np.hypot(d[:, 0], d[:, 1]), out=out[n:])
        return out

    def _scene_info(self, info: Dict[str, Any]) -> None:
        info["collision"] = self._collision
        info["obstacles"] = self._X.copy()
        info["obstacle_contact"] = self._contact.copy()
        info["obstacle_touch"] = self._touch

    def _success_now(self, x_next: np.ndarray, t_next: int) -> bool:
        return not self._violated and self._d_next <= 0.0

    def _task_reward(self, x, u, x_next, t_next, inside, success) -> float:
        d_prev, d_next = self._d_goal, self._d_next
        self._d_goal = d_next
        r = self._progress_scale * (d_prev - d_next) - self._effort_scale * math.hypot(u[0], u[1])
        return r + self.success_bonus if success else r

    # ------------------------------------------------------------------ rendering
    _OBSTACLE_COLOURS = ("tab:red", "hotpink", "black", "tab:purple", "tab:brown", "tab:olive")

    def _build_renderer(self) -> FrameRenderer:
        V = self.scene.region_vertices()
        lo, hi = V.min(axis=0) - 3.0, V.max(axis=0) + 3.0
        R = FrameRenderer((lo[0], hi[0]), (lo[1], hi[1]), xlabel=self.axis_labels[0], ylabel=self.axis_labels[1],
                          equal_aspect=True, size=self._render_size)
        R.polygon(V, facecolor="tab:green", edgecolor="darkgreen", alpha=0.15, lw=2.0)
        R.circle(self.scene.goal_center, self.scene.goal_radius, facecolor="gold", edgecolor="darkorange", alpha=0.7)
        return R

    def _dynamic_polygons(self):
        """Only polygons attached with the deprecated :meth:`set_keep_out_sets`."""
        return [(V, dict(facecolor="grey", edgecolor="dimgrey", alpha=0.25)) for V in self._keep_out]

    def _frame_circles(self):
        if self._x is None:
            return []
        cols = self._OBSTACLE_COLOURS
        circles = [(self._X[j, :2], self._radii[j], dict(facecolor=cols[j % len(cols)], edgecolor="k"))
                   for j in range(self._n_obs)]
        circles.append((self._x[:2], self.robot_radius, dict(facecolor="tab:blue", edgecolor="k", alpha=0.6)))
        return circles

    def _render_title(self) -> str:
        status = "collision" if self._collision else ("left region" if not self._in_tube else ("goal" if self._success else ""))
        return f"stochastic obstacles   t = {self._t}/{self._N}   {status}"

    @property
    def keep_out_sets(self) -> List[np.ndarray]:
        """Deprecated: polygons attached with :meth:`set_keep_out_sets`."""
        return [V.copy() for V in self._keep_out]

    def set_keep_out_sets(self, sets) -> None:
        """Deprecated: use :meth:`render_overlay` (``env.render_overlay(sets)`` draws a frame
        with the polygons without storing them). Attaches polygons that :meth:`render` draws
        until cleared with ``None``."""
        warnings.warn(
            "StochasticObstaclesEnv.set_keep_out_sets is deprecated; call env.render_overlay(polygons), "
            "which draws them on one frame without storing them",
            DeprecationWarning,
            stacklevel=2,
        )
        self._keep_out = overlay_polygons(sets, self.plot_dims, "sets")


def _scene_from(scene: Optional[ObstacleScene], given: Dict[str, Any]) -> ObstacleScene:
    """``scene`` itself (then no scene parameter may be given), or ``ObstacleScene.default(**given)``."""
    if scene is None:
        if "horizon" in given:
            given["horizon"] = check_horizon(given["horizon"])
        return ObstacleScene.default(**given)
    if not isinstance(scene, ObstacleScene):
        raise TypeError(f"scene: expected an ObstacleScene, got {type(scene).__name__}")
    if given:
        raise ValueError(f"scene: given together with scene parameters {sorted(given)}; pass one or the other")
    return scene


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
