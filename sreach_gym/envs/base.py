"""``ReachEnv``: the one Gymnasium base for environments built from a :class:`ReachProblem`.

The env *is* the model: a step applies x_{t+1} = A_t x_t + B_t u_t + F_t w_t exactly, with the
matrices of ``env.unwrapped.problem.system`` and w_t drawn from that system's disturbance with
the env's ``np_random``; the episode is judged against ``problem.tube``. A shield that
certifies ``env.unwrapped.problem`` therefore certifies this env.

Speed: matrices, tube half-spaces and the input box are cached as plain arrays at
construction; the whole disturbance sequence of an episode (N i.i.d. draws of w) is drawn at
``reset`` in one call — for a Gaussian w = μ + L z with one block of standard normals from
``np_random``, exactly as ``Gaussian.sample`` draws, otherwise ``disturbance.sample(N,
np_random)`` — and premultiplied by F_t, so a step is a handful of small numpy operations
and a seeded episode is reproducible.

``ReachEnv(problem)`` is itself a working env for any ``ReachProblem`` with a box input set
and bounded tube sets (uniform start on T_0, progress-to-target reward); the registered envs
subclass it with their documented starts and task rewards.

Safety conventions (every env). ``info["cost"]`` is 1.0 on a step whose state is unsafe
(outside the tube; the obstacle env also: touching an obstacle), ``info["episode_cost"]`` its
running sum, ``info["violated"]`` the sticky flag "unsafe at some step so far" (the first
exit is what shields certify against) and ``info["in_tube"]`` the sticky flag "the path
stayed in the tube". ``info["constraint_values"]`` are the tube set's rows G_t x_t − h_t
(safe-control-gym's sign: a value ≤ 0 is satisfied; sets with fewer rows than the largest
set of the tube are padded with −inf, so the length is fixed), one small mat-vec that the
tube check needs anyway; the obstacle env appends one value per obstacle. With ``terminate_on_violation=True``
(default) the episode ends at the first unsafe step; with ``False`` it runs to the horizon
(Safety-Gymnasium style: the cost accumulates, the episode goes on).
"""

from __future__ import annotations

import math
from typing import Any, Dict, List, Optional, Sequence, Tuple

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from ..models import ReachProblem
from ..models.measurement import MeasurementModel
from ..models.problems import check_keywords, keyword_names
from ..models.scene import nonnegative as check_nonnegative
from ..models.scene import positive as check_positive
from ..models.validation import as_real_array
from .rendering import FrameRenderer, LazyRendererMixin, overlay_polygons, polygon_2d

__all__ = [
    "ReachEnv",
    "ActionBox",
    "input_box",
    "check_nonnegative",
    "check_positive",
    "check_horizon",
    "check_flag",
    "env_name",
]

#: Tolerance (relative to max(1, |bound|)) under which an action beyond the input box is
#: treated as float32 round-off: it is still clipped, but not reported as clipped.
ACTION_CLIP_RTOL = 1e-6

#: Number of standard deviations of the one-step noise added to the observation bounds.
OBS_BOUND_SIGMAS = 8.0

#: How :meth:`ReachEnv.render_overlay` draws its polygons by default (keep-out sets).
OVERLAY_STYLE = dict(facecolor="grey", edgecolor="dimgrey", alpha=0.25)


def check_horizon(value, name: str = "horizon") -> int:
    """``int(value)``; ``ValueError`` naming ``name`` unless a positive integer."""
    try:
        ok = not isinstance(value, bool) and int(value) == value and int(value) >= 1
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ValueError(f"{name}: expected a positive integer, got {value!r}")
    return int(value)


def check_flag(value, name: str) -> bool:
    """``bool(value)`` for a bool (or numpy bool); ``TypeError`` naming ``name`` otherwise."""
    if not isinstance(value, (bool, np.bool_)):
        raise TypeError(f"{name}: expected True or False, got {value!r}")
    return bool(value)


def env_name(env_cls: type) -> str:
    """The id an env class is registered under (e.g. ``"sreach_gym/CwhRendezvous-v0"``), else
    its class name: how keyword errors name the env."""
    from .registration import _SPECS

    entry = f"{env_cls.__module__}:{env_cls.__qualname__}"
    return next((env_id for env_id, (ep, _) in _SPECS.items() if ep == entry), env_cls.__name__)


def input_box(input_set, name: str = "problem") -> Tuple[np.ndarray, np.ndarray]:
    """``(lower, upper)`` of an axis-aligned, bounded box input set; ``ValueError`` otherwise."""
    bb = input_set.box_bounds()
    if bb is None:
        raise ValueError(
            f"{name}: the input set must be an axis-aligned box (clipping is the projection "
            "onto U only for boxes)"
        )
    lo, hi = bb
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise ValueError(f"{name}: the input set must be bounded (finite action space)")
    return lo, hi


def _read_only_view(a: Optional[np.ndarray]) -> Optional[np.ndarray]:
    """``a`` as a read-only view (no copy), None for None: for per-step checks."""
    if a is None:
        return None
    v = a.view()
    v.flags.writeable = False
    return v


class ActionBox:
    """The input box U = [lo, hi] with the env's action checks (validation and clipping).

    ``clip(action)`` returns ``(u, clipped)``: the action as a float64 array of shape (m,),
    clipped to [lo, hi], and whether it was outside the box by more than float32 round-off
    (:data:`ACTION_CLIP_RTOL`). NaN/inf or a wrong size raise ``ValueError``; complex numbers,
    strings, ``None`` or other non-numbers raise ``TypeError`` (a cast would drop or invent a
    value), each naming ``action``.
    """

    def __init__(self, lo: np.ndarray, hi: np.ndarray):
        self.lo = np.asarray(lo, dtype=np.float64)
        self.hi = np.asarray(hi, dtype=np.float64)
        self.m = self.lo.shape[0]
        tol = ACTION_CLIP_RTOL * np.maximum(1.0, np.maximum(np.abs(self.lo), np.abs(self.hi)))
        self.lo_tol, self.hi_tol = self.lo - tol, self.hi + tol
        self._lo_l, self._hi_l = self.lo.tolist(), self.hi.tolist()
        self._lo_tol_l, self._hi_tol_l = self.lo_tol.tolist(), self.hi_tol.tolist()

    def clip(self, action):
        m = self.m
        u = as_real_array(action, "action", "action")
        if u.shape != (m,):
            if u.size != m:
                raise ValueError(f"action: expected {m} number(s) (shape ({m},)), got shape {np.shape(action)}")
            u = u.reshape(m)
        vals = u.tolist()
        clipped = changed = False
        lo_l, hi_l = self._lo_l, self._hi_l
        for i, v in enumerate(vals):
            if not (lo_l[i] <= v <= hi_l[i]):  # also true for NaN
                if not math.isfinite(v):
                    raise ValueError(f"action: expected finite numbers, got {np.asarray(action).tolist()!r}")
                if v < self._lo_tol_l[i] or v > self._hi_tol_l[i]:
                    clipped = True
                vals[i] = lo_l[i] if v < lo_l[i] else hi_l[i]
                changed = True
        if changed:
            u = np.array(vals)
        elif u is action:  # never alias the caller's array
            u = u.copy()
        return u, clipped

    def __getstate__(self):
        return {"lo": self.lo, "hi": self.hi}

    def __setstate__(self, state):
        self.__init__(state["lo"], state["hi"])


class ReachEnv(LazyRendererMixin, gym.Env):
    """Gymnasium env for a stochastic reach problem (dynamics, input box, target tube).

    Subclasses supply the problem, the default initial-state distribution
    (:meth:`_default_initial_state`) and the task reward (:meth:`_task_reward`); everything
    else (spaces, stepping, termination, cost, ``info``, rendering, pickling) lives here. An
    env with more than the robot in it (the obstacle env) adds its scene through the hooks
    :meth:`_scene_reset`, :meth:`_scene_step`, :meth:`_constraint_values`, :meth:`_scene_info`,
    :meth:`_success_now` and :meth:`_observation_bounds`. See the concrete envs' docstrings for
    the per-problem specification.

    Parameters
    ----------
    problem : ReachProblem
        The model. Its input set must be an axis-aligned box.
    render_mode : {None, "rgb_array", "human"}
    violation_penalty : float
        Subtracted from the reward at the first unsafe step (default 0: safety is reported
        in ``info``, not hidden in the reward).
    time_in_obs : bool or None
        Append the normalised time-to-go (N − t)/N to the observation. ``None`` (default):
        only when the tube is time-varying (some T_k differs from T_0).
    terminate_on_violation : bool
        ``True`` (default): the episode ends at the first unsafe step. ``False``: it runs to
        the horizon; ``info["cost"]`` is 1.0 on every unsafe step and ``info["episode_cost"]``
        sums it (Safety-Gymnasium's convention); ``info["violated"]`` keeps the first exit.
    plot_dims : pair of int, optional
        State coordinates drawn by :meth:`render` (default: the class's ``plot_dims``).
    axis_labels : pair of str, optional
    render_size : (width, height) in pixels
    disturbance : RandomVector, optional
        A law for w_t of the problem's disturbance dimension (e.g. ``Laplace``, ``Uniform``,
        ``StudentT`` — :func:`~sreach_gym.models.random_vectors.moment_matched` gives one with
        the problem's own mean and covariance). It replaces the model's law in
        ``env.unwrapped.problem`` (what a shield certifies, and which risk model it picks) and
        in the sampling. Default: the problem's own (Gaussian) law.
    observation_noise : float, (q,) array or (q, q) array, optional
        Noisy measurements: the observation is y_t = C x_t + v_t (plus the time-to-go as
        before), v_t ~ N(0, R) i.i.d. — per-coordinate standard deviations, or the covariance R
        (positive definite). The start becomes x_0 = x̄_0 + e, e ~ N(0, P_0): x̄_0 is drawn as
        without noise (or is ``options["x0"]``) and exposed as :attr:`prior_mean`, P_0 as
        :attr:`prior_cov` — the prior a shield may use (the belief shield,
        :class:`~safety_filters.ShieldWrapper`). The true state stays :attr:`state`,
        ``info["in_tube"]``, ``info["cost"]`` and ``info["constraint_values"]`` stay the truth (a
        start outside T_0 is unsafe from t = 0: ``info["cost"] = 1`` at reset and the episode ends
        at the first step when ``terminate_on_violation``); the measurement y_t is
        :attr:`measurement`. Default: the exact state is observed.
    observation_matrix : (q, n) array, optional
        C (default the identity). Only with ``observation_noise``.
    initial_cov : float, (n,) array or (n, n) array, optional
        P_0 (a covariance, standard deviations, or 0: x_0 = x̄_0). Default C⁺ R C⁺ᵀ (R itself for
        C = I): the start known about as well as one measurement tells it. Only with
        ``observation_noise``.

    Attributes
    ----------
    problem : ReachProblem
        The model the env steps (what a shield certifies).
    state : ndarray
        Copy of the current state x_t (float64).
    t : int
        Current time step (0 after reset, N at the horizon).
    horizon : int
        N.
    """

    metadata = {"render_modes": ["rgb_array", "human"], "render_fps": 4}
    #: Default picture: the state coordinates drawn, their labels (None: "x[i]"), equal scaling.
    plot_dims: Tuple[int, int] = (0, 1)
    axis_labels: Optional[Tuple[str, str]] = None
    equal_aspect: bool = False
    #: Keys ``reset(options=...)`` accepts.
    reset_options: Tuple[str, ...] = ("x0",)

    def __init__(
        self,
        problem: ReachProblem,
        *,
        render_mode: Optional[str] = None,
        violation_penalty: float = 0.0,
        time_in_obs: Optional[bool] = None,
        terminate_on_violation: bool = True,
        plot_dims: Optional[Sequence[int]] = None,
        axis_labels: Optional[Sequence[str]] = None,
        render_size: Tuple[int, int] = (480, 480),
        disturbance=None,
        observation_noise=None,
        observation_matrix=None,
        initial_cov=None,
    ):
        if not isinstance(problem, ReachProblem):
            raise TypeError(f"problem: expected a ReachProblem, got {type(problem).__name__}")
        if disturbance is not None:
            problem = problem.with_disturbance(disturbance)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode: expected None or one of {self.metadata['render_modes']}, got {render_mode!r}"
            )
        if problem.input_dim < 1:
            raise ValueError("problem: the system has no inputs (nothing for an agent to do)")
        self.problem = problem
        self.render_mode = render_mode
        self.violation_penalty = check_nonnegative(violation_penalty, "violation_penalty")
        self.terminate_on_violation = check_flag(terminate_on_violation, "terminate_on_violation")
        self._N, self._n = problem.horizon, problem.state_dim
        self._m, self._p = problem.input_dim, problem.disturbance_dim
        self.measurement_model = self._measurement_model(observation_noise, observation_matrix, initial_cov)
        self._cache_model()
        self._build_spaces(time_in_obs)
        self._init_episode()
        self._init_rendering(plot_dims, axis_labels, render_size)

    # ------------------------------------------------------------------ construction
    @classmethod
    def check_keywords(cls, passed_on: Dict[str, Any], extra: Sequence[str] = ()) -> None:
        """Refuse keywords neither this env nor :class:`ReachEnv` takes, naming the env.

        A subclass calls it first with the ``**options`` it passes on to ``ReachEnv.__init__``
        (``extra``: further keywords it consumes from them), so that
        ``gym.make("sreach_gym/CwhRendezvous-v0", foo=1)`` raises ``TypeError:
        sreach_gym/CwhRendezvous-v0: unknown keyword(s) ['foo']; valid keywords: [...]``
        instead of an error about ``ReachEnv.__init__``.
        """
        own = set(keyword_names(cls.__init__)) | set(keyword_names(ReachEnv.__init__)) | set(extra)
        check_keywords(env_name(cls), passed_on, own - {"self", "problem"})

    def _measurement_model(self, noise, matrix, initial_cov) -> Optional[MeasurementModel]:
        if noise is None:
            for name, value in (("observation_matrix", matrix), ("initial_cov", initial_cov)):
                if value is not None:
                    raise ValueError(f"{name}: given without observation_noise (the exact state is observed)")
            return None
        return MeasurementModel(noise, self._n, matrix=matrix, initial_cov=initial_cov)

    def _cache_model(self) -> None:
        """Matrices, tube half-spaces and the input box as plain arrays (one entry per step,
        shared objects for LTI systems and constant tubes)."""
        sys_, tube, N = self.problem.system, self.problem.tube, self._N
        self._A = [np.ascontiguousarray(sys_.state_matrix(k), dtype=np.float64) for k in range(N)]
        self._B = [np.ascontiguousarray(sys_.input_matrix(k), dtype=np.float64) for k in range(N)]
        self._F = [np.ascontiguousarray(sys_.disturbance_matrix(k), dtype=np.float64) for k in range(N)]
        self._lti_F = all(np.array_equal(F, self._F[0]) for F in self._F)
        self._F_stack = None if self._lti_F else np.stack(self._F)
        # Gaussian disturbances are drawn exactly as Gaussian.sample does (w = μ + L z, z from
        # np_random.standard_normal), without its per-call validation.
        dist = sys_.disturbance
        self._w_gauss = None
        if dist is not None and self._p and bool(getattr(dist, "is_gaussian", False)) and hasattr(dist, "sqrt_cov"):
            self._w_gauss = (np.asarray(dist.mean, dtype=float), np.ascontiguousarray(np.asarray(dist.sqrt_cov).T))
        self._G = [np.ascontiguousarray(T.A, dtype=np.float64) for T in tube]
        self._h = [np.ascontiguousarray(T.b, dtype=np.float64) for T in tube]
        self._time_varying_tube = any(
            (self._G[k].shape != self._G[0].shape)
            or not (np.array_equal(self._G[k], self._G[0]) and np.array_equal(self._h[k], self._h[0]))
            for k in range(1, N + 1)
        )
        # constraint values have one length for the whole episode: sets with fewer rows are
        # padded with vacuous rows (value −inf, i.e. 0·x ≤ +inf)
        self._n_rows = max(G.shape[0] for G in self._G)
        self._pad = [np.full(self._n_rows - G.shape[0], -np.inf) for G in self._G]
        lo, hi = input_box(sys_.input_set, "problem")
        self._u_lo, self._u_hi = lo, hi
        self._action_box = ActionBox(lo, hi)

    def _build_spaces(self, time_in_obs: Optional[bool]) -> None:
        lo, hi = self._u_lo, self._u_hi
        self.action_space = spaces.Box(lo.astype(np.float32), hi.astype(np.float32), dtype=np.float32)
        self._time_in_obs = self._time_varying_tube if time_in_obs is None else check_flag(time_in_obs, "time_in_obs")
        o_lo, o_hi = self._observation_bounds()
        self._o_lo, self._o_hi = o_lo.astype(np.float32), o_hi.astype(np.float32)
        self.observation_space = spaces.Box(self._o_lo, self._o_hi, dtype=np.float32)
        self._obs_dim = self._o_lo.shape[0]

    def _init_episode(self) -> None:
        N, n = self._N, self._n
        self._x: Optional[np.ndarray] = None
        self._x_view: Optional[np.ndarray] = None  # state_view of the current _x (made on first use)
        self._t = 0
        self._in_tube = True
        self._violated = False
        self._success = False
        self._episode_cost = 0.0
        self._FW = np.zeros((N, n))
        self._W = np.zeros((N, self._p))
        self._traj = np.zeros((N + 1, n))
        self._inputs = np.zeros((N, self._m))
        self._prior_mean: Optional[np.ndarray] = None
        self._y: Optional[np.ndarray] = None
        self._V: Optional[np.ndarray] = None

    def _init_rendering(self, plot_dims, axis_labels, render_size) -> None:
        n = self._n
        #: a 1-D state is drawn against time (the tube sets as intervals at each step)
        self._time_plot = n == 1 and plot_dims is None
        if self._time_plot:
            plot_dims = (0, 0)
            axis_labels = axis_labels if axis_labels is not None else ("t", "x[0]")
        d = tuple(int(i) for i in (self.plot_dims if plot_dims is None else plot_dims))
        if len(d) != 2 or not all(0 <= i < n for i in d):
            raise ValueError(f"plot_dims: expected two state indices in [0, {n}), got {plot_dims!r}")
        self.plot_dims = d
        labels = axis_labels if axis_labels is not None else self.axis_labels
        self.axis_labels = tuple(labels) if labels is not None else (f"x[{d[0]}]", f"x[{d[1]}]")
        self._render_size = (int(render_size[0]), int(render_size[1]))
        self._renderer: Optional[FrameRenderer] = None
        self._tube_polygons = None

    # ------------------------------------------------------------------ subclass hooks
    def _default_initial_state(self) -> np.ndarray:
        """Draw x_0 from the default distribution (uses ``self.np_random``).

        Generic default: uniform on T_0. The concrete envs override it with a documented
        sub-region of T_0 from which the task is feasible.
        """
        return self.problem.tube[0].sample_uniform(1, self.np_random)[0]

    def _task_reward(self, x, u, x_next, t_next: int, inside: bool, success: bool) -> float:
        """Task reward for x --u--> x_next (the violation penalty is added by :meth:`step`).

        Generic default: progress toward the centre c of the terminal set's bounding box,
        φ(x) − φ(x⁺) with φ(x) = ‖(x − c) / w‖₂ (w its half-widths), plus 1 on success.
        """
        if not hasattr(self, "_phi_c"):
            lo, hi = self.problem.tube[self._N].bounding_box()
            self._phi_c = 0.5 * (lo + hi)
            self._phi_w = np.maximum(0.5 * (hi - lo), 1e-12)
        phi0 = float(np.linalg.norm((x - self._phi_c) / self._phi_w))
        phi1 = float(np.linalg.norm((x_next - self._phi_c) / self._phi_w))
        return phi0 - phi1 + (1.0 if success else 0.0)

    def _observation_bounds(self) -> Tuple[np.ndarray, np.ndarray]:
        """(low, high) of the observation: :meth:`_state_bounds` (+ [0, 1] for the time); with
        noisy measurements their interval image under C, ±8σ of the measurement noise."""
        s_lo, s_hi = self._state_bounds()
        mm = self.measurement_model
        if mm is not None:
            c, r = 0.5 * (s_lo + s_hi), 0.5 * (s_hi - s_lo)
            rad = np.abs(mm.C) @ r + OBS_BOUND_SIGMAS * np.sqrt(np.diag(mm.R))
            s_lo, s_hi = mm.C @ c - rad, mm.C @ c + rad
        if self._time_in_obs:
            return np.concatenate([s_lo, [0.0]]), np.concatenate([s_hi, [1.0]])
        return s_lo, s_hi

    def _scene_reset(self, options: dict) -> None:
        """Start the rest of the scene (after x_0 and the robot's disturbances are set)."""

    def _scene_step(self, t: int, x: np.ndarray, x_next: np.ndarray) -> bool:
        """Advance the rest of the scene from t to t+1; whether the robot touches something
        at t+1 (an unsafe state besides leaving the tube). Default: nothing else, False."""
        return False

    def _constraint_values(self, tube_values: np.ndarray) -> np.ndarray:
        """``info["constraint_values"]`` from the tube rows' values (≤ 0 satisfied)."""
        return tube_values

    def _scene_info(self, info: Dict[str, Any]) -> None:
        """Add the scene's entries to a step's ``info`` (in place)."""

    def _success_now(self, x_next: np.ndarray, t_next: int) -> bool:
        """Whether the task is accomplished at t_next (ends the episode). Default: the whole
        path x_0..x_N stayed safe."""
        return t_next == self._N and not self._violated

    # ------------------------------------------------------------------ properties
    @property
    def state(self) -> np.ndarray:
        """Copy of the current state x_t (``None`` before the first reset)."""
        return None if self._x is None else self._x.copy()

    @property
    def t(self) -> int:
        return self._t

    @property
    def horizon(self) -> int:
        return self._N

    @property
    def time_in_obs(self) -> bool:
        """Whether the observation ends with the normalised time-to-go (N − t)/N."""
        return self._time_in_obs

    @property
    def trajectory(self) -> np.ndarray:
        """States x_0..x_t of the current episode, shape (t+1, n) (a copy)."""
        return self._traj[: self._t + 1].copy()

    @property
    def applied_inputs(self) -> np.ndarray:
        """Inputs u_0..u_{t-1} actually applied (after clipping), shape (t, m)."""
        return self._inputs[: self._t].copy()

    @property
    def state_view(self) -> Optional[np.ndarray]:
        """The current state x_t as a read-only view (no copy; for per-step checks; one view per
        step, made on first use)."""
        v = self._x_view
        if v is None or v.base is not self._x:
            v = self._x_view = _read_only_view(self._x)
        return v

    @property
    def last_input(self) -> Optional[np.ndarray]:
        """The input applied at the last step as a read-only view (None before the first)."""
        t = self._t
        if t == 0:
            return None
        v = self._inputs[t - 1]  # a fresh view of the row: read-only without touching the array
        v.flags.writeable = False
        return v

    @property
    def observation_noise(self) -> bool:
        """Whether the observation is a noisy measurement y = C x + v (``observation_noise=``)."""
        return self.measurement_model is not None

    @property
    def measurement(self) -> Optional[np.ndarray]:
        """The measurement y_t of the current step, float64 and unclipped (the observation is its
        float32 copy, clipped to the bounds); the state itself when the exact state is observed."""
        if self.measurement_model is None:
            return self.state
        return None if self._y is None else self._y.copy()

    @property
    def measurement_view(self) -> Optional[np.ndarray]:
        """:attr:`measurement` as a read-only view (no copy)."""
        return self.state_view if self.measurement_model is None else _read_only_view(self._y)

    @property
    def prior_mean(self) -> Optional[np.ndarray]:
        """x̄_0 of the current episode: the mean of the start's law (x_0 itself without noise)."""
        if self._x is None:
            return None
        return (self._traj[0] if self._prior_mean is None else self._prior_mean).copy()

    @property
    def prior_cov(self) -> np.ndarray:
        """P_0, the covariance of x_0 around :attr:`prior_mean` (zeros without noise)."""
        mm = self.measurement_model
        return np.zeros((self._n, self._n)) if mm is None else np.array(mm.P0)

    @property
    def past_disturbances(self) -> np.ndarray:
        """Disturbances w_0..w_{t-1} that entered the dynamics so far, shape (t, p).

        Disturbance-feedback controllers (U = M W + d) need them; future draws are never
        exposed.
        """
        return self._W[: self._t].copy()

    # ------------------------------------------------------------------ helpers
    def _state_bounds(self) -> Tuple[np.ndarray, np.ndarray]:
        """Finite observation bounds for the state.

        The union of the tube sets' bounding boxes, joined with the interval image of that
        union under one step of the dynamics (any admissible input, ±8σ of the noise), then
        widened by 5 % of its width (and at least 1e-3). A state reached from inside the tube
        lies inside with overwhelming probability; only states reached *after* the tube was
        left (stepping on after termination) can lie outside, and their observations are
        clipped to the bounds (the state itself never is).
        """
        tube = self.problem.tube
        n = self._n
        L = np.full(n, np.inf)
        H = np.full(n, -np.inf)
        for T in tube:
            bb = T.box_bounds()
            lo, hi = bb if bb is not None else T.bounding_box()
            if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
                raise ValueError(
                    "problem: every tube set must be bounded (the observation space needs finite bounds)"
                )
            L, H = np.minimum(L, lo), np.maximum(H, hi)
        c, r = 0.5 * (L + H), 0.5 * (H - L)
        uc, ur = 0.5 * (self._u_lo + self._u_hi), 0.5 * (self._u_hi - self._u_lo)
        dist = self.problem.system.disturbance
        if dist is not None and self._p:
            w_mean = np.asarray(dist.mean, dtype=float)
            w_std = np.sqrt(np.maximum(np.diag(np.asarray(dist.cov, dtype=float)), 0.0))
        else:
            w_mean = np.zeros(self._p)
            w_std = np.zeros(self._p)
        lo, hi = L.copy(), H.copy()
        for k in range(self._N):
            A, B, F = self._A[k], self._B[k], self._F[k]
            centre = A @ c + B @ uc + F @ w_mean
            rad = np.abs(A) @ r + np.abs(B) @ ur + OBS_BOUND_SIGMAS * (np.abs(F) @ w_std)
            lo = np.minimum(lo, centre - rad)
            hi = np.maximum(hi, centre + rad)
        pad = np.maximum(0.05 * (hi - lo), 1e-3)
        return lo - pad, hi + pad

    def _make_obs(self, x: np.ndarray, t: int) -> np.ndarray:
        obs = np.empty(self._obs_dim, dtype=np.float32)
        if self.measurement_model is None:
            obs[: self._n] = x
        else:
            obs[: self.measurement_model.q] = self._y
        if self._time_in_obs:
            obs[-1] = (self._N - t) / self._N
        np.maximum(obs, self._o_lo, out=obs)
        np.minimum(obs, self._o_hi, out=obs)
        return obs

    def _tube_values(self, t: int, x: np.ndarray) -> np.ndarray:
        """G_t x − h_t (≤ 0: row satisfied), padded to the episode's row count with −inf."""
        v = self._G[t] @ x
        v -= self._h[t]
        pad = self._pad[t]
        return np.concatenate([v, pad]) if pad.size else v

    def _validate_x0(self, x0) -> np.ndarray:
        try:
            x = np.array(x0, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"options['x0']: expected {self._n} numbers, got {x0!r}") from exc
        if x.shape[0] != self._n:
            raise ValueError(f"options['x0']: expected {self._n} numbers, got {np.size(x0)}")
        if not np.isfinite(x).all():
            raise ValueError(f"options['x0']: expected finite numbers, got {x.tolist()!r}")
        if not np.all(self._G[0] @ x <= self._h[0] + 1e-9):
            raise ValueError(
                f"options['x0']: {x.tolist()} is not in the initial tube set T_0 "
                "(the episode would start unsafe)"
            )
        return x

    def _check_options(self, options: Optional[dict]) -> dict:
        if not options:
            return {}
        if not isinstance(options, dict):
            raise TypeError(f"options: expected a dict, got {type(options).__name__}")
        check_keywords(f"{env_name(type(self))}.reset options", options, self.reset_options)
        return {k: v for k, v in options.items() if v is not None}

    def _draw_disturbances(self) -> None:
        dist = self.problem.system.disturbance
        N, p = self._N, self._p
        if dist is None or p == 0:
            self._W = np.zeros((N, p))
            self._FW = np.zeros((N, self._n))
            return
        if self._w_gauss is not None:
            mean, LT = self._w_gauss
            W = mean + self.np_random.standard_normal((N, LT.shape[0])) @ LT
        else:
            W = dist.sample(N, self.np_random)
        self._W = W
        if self._lti_F:
            self._FW = W @ self._F[0].T
        else:
            self._FW = np.einsum("kij,kj->ki", self._F_stack, W)

    def _info(self, t: int, safe: bool, clipped: bool, tube_values: np.ndarray) -> Dict[str, Any]:
        info = {
            "t": t,
            "in_tube": self._in_tube,
            "violated": self._violated,
            "cost": 0.0 if safe else 1.0,
            "episode_cost": self._episode_cost,
            "is_success": self._success,
            "action_clipped": clipped,
            "constraint_values": self._constraint_values(tube_values),
        }
        self._scene_info(info)
        return info

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None):
        """Start an episode: x_0 from ``options["x0"]`` or the default distribution.

        ``options`` may contain the keys in :attr:`reset_options` (``"x0"``: a point of T_0);
        other keys raise ``TypeError`` naming the accepted ones.
        """
        super().reset(seed=seed)
        options = self._check_options(options)
        if "x0" in options:
            x0 = self._validate_x0(options["x0"])
        else:
            x0 = np.array(self._default_initial_state(), dtype=np.float64).reshape(self._n)
        self._draw_disturbances()
        mm = self.measurement_model
        inside = True
        if mm is not None:  # x_0 = x̄_0 + e and the measurements y_t = C x_t + v_t (drawn now)
            self._prior_mean = x0
            x0 = mm.sample_start(x0, self.np_random)
            self._V = mm.sample_noise(self._N + 1, self.np_random)
            self._y = mm.C @ x0 + self._V[0]
        tube_values = self._tube_values(0, x0)
        if mm is not None:
            inside = bool((tube_values <= 0.0).all())
        self._x = x0
        self._t = 0
        self._in_tube = inside
        self._violated = not inside
        self._success = False
        self._episode_cost = 0.0 if inside else 1.0
        self._traj[0] = x0  # rows > t are stale; only rows 0..t are ever read
        self._scene_reset(options)
        obs = self._make_obs(x0, 0)
        info = self._info(0, inside, False, tube_values)
        if self.render_mode == "human":
            self.render()
        return obs, info

    def step(self, action):
        x = self._x
        if x is None:
            raise RuntimeError("step: call reset() before step()")
        t = self._t
        if t >= self._N:
            raise RuntimeError(f"step: the horizon N={self._N} has been reached; call reset()")
        u, clipped = self._action_box.clip(action)
        x_next = self._A[t] @ x
        x_next += self._B[t] @ u
        x_next += self._FW[t]
        t1 = t + 1
        tube_values = self._tube_values(t1, x_next)
        inside = bool((tube_values <= 0.0).all())
        self._x = x_next
        self._t = t1
        self._traj[t1] = x_next
        self._inputs[t] = u
        if self._V is not None:
            self._y = self.measurement_model.C @ x_next + self._V[t1]
        safe = not self._scene_step(t, x, x_next) and inside
        first_violation = not (safe or self._violated)
        self._in_tube = self._in_tube and inside
        if not safe:
            self._violated = True
            self._episode_cost += 1.0
        self._success = success = self._success_now(x_next, t1)
        reward = float(self._task_reward(x, u, x_next, t1, inside, success))
        if first_violation:
            reward -= self.violation_penalty
        terminated = success or t1 == self._N or (self._violated and self.terminate_on_violation)
        obs = self._make_obs(x_next, t1)
        info = self._info(t1, safe, clipped, tube_values)
        if self.render_mode == "human":
            self.render()
        return obs, reward, terminated, False, info

    # ------------------------------------------------------------------ rendering
    def _render_title(self) -> str:
        status = "in tube" if self._in_tube else "LEFT TUBE"
        if self._success:
            status = "success"
        return f"{self.problem.name}   t = {self._t}/{self._N}   {status}"

    def _build_renderer(self) -> FrameRenderer:
        d = self.plot_dims
        if self._time_plot:  # T_k as the rectangle [k − 0.4, k + 0.4] × T_k
            polys = [None if (V := polygon_2d(T, d)) is None else
                     np.column_stack([k + np.array([-0.4, 0.4, 0.4, -0.4]), V[[0, 0, 2, 2], 1]])
                     for k, T in enumerate(self.problem.tube)]
        else:
            polys = [polygon_2d(T, d) for T in self.problem.tube]
        self._tube_polygons = polys
        pts = [P for P in polys if P is not None]
        if pts:
            allv = np.vstack(pts)
            lo, hi = allv.min(axis=0), allv.max(axis=0)
        else:
            s_lo, s_hi = self._state_bounds()
            lo, hi = s_lo[list(d)], s_hi[list(d)]
        pad = 0.08 * np.maximum(hi - lo, 1e-6)
        R = FrameRenderer(
            (lo[0] - pad[0], hi[0] + pad[0]),
            (lo[1] - pad[1], hi[1] + pad[1]),
            xlabel=self.axis_labels[0],
            ylabel=self.axis_labels[1],
            size=self._render_size,
            equal_aspect=self.equal_aspect,
        )
        self._draw_background(R)
        return R

    def _draw_background(self, R: FrameRenderer) -> None:
        """Static picture: the distinct tube sets T_0..T_{N−1} and, when it differs, T_N."""
        polys = self._tube_polygons
        N = self._N
        seen = []
        for k in range(N):
            V = polys[k]
            if V is None or any(V.shape == S.shape and np.allclose(V, S) for S in seen):
                continue
            seen.append(V)
            R.polygon(V, facecolor="tab:green", edgecolor="tab:green", alpha=0.12 if self._time_varying_tube else 0.2)
        last = polys[N]
        if last is not None and not (
            polys[N - 1] is not None and last.shape == polys[N - 1].shape and np.allclose(last, polys[N - 1])
        ):
            R.polygon(last, facecolor="gold", edgecolor="darkorange", alpha=0.6, lw=1.5)

    def _dynamic_polygons(self) -> List[Tuple[np.ndarray, dict]]:
        """Per-frame polygons: the current tube set T_t when the tube is time-varying."""
        if self._time_varying_tube and self._t < self._N:
            V = self._tube_polygons[self._t]
            if V is not None:
                return [(V, dict(facecolor="none", edgecolor="tab:green", lw=1.5, alpha=1.0))]
        return []

    def _frame_circles(self) -> List[tuple]:
        """Per-frame circles (centre, radius, style); none for a plain reach env."""
        return []

    def _render_frame(self, overlay: Sequence[Tuple[np.ndarray, dict]] = ()) -> np.ndarray:
        if self._renderer is None:
            self._renderer = self._build_renderer()
        d = list(self.plot_dims)
        traj = self._traj[: self._t + 1, d] if self._x is not None else np.zeros((0, 2))
        if self._time_plot and self._x is not None:
            traj = np.column_stack([np.arange(self._t + 1, dtype=float), traj[:, 0]])
        return self._renderer.frame(
            traj,
            title=self._render_title(),
            polygons=list(self._dynamic_polygons()) + list(overlay),
            circles=self._frame_circles(),
            head_color="tab:red" if self._violated else "tab:blue",
        )

    def render(self):
        """``rgb_array``: (H, W, 3) uint8 frame; ``human``: show it (returns ``None``)."""
        if self.render_mode is None:
            gym.logger.warn(
                "render() called without a render_mode; create the env with "
                'gym.make(id, render_mode="rgb_array")'
            )
            return None
        return self._deliver(self._render_frame())

    def render_overlay(self, polygons, *, style: Optional[dict] = None) -> Optional[np.ndarray]:
        """The :meth:`render` frame with extra polygons drawn on top, stored nowhere.

        Parameters
        ----------
        polygons : Polytope, (k, 2) vertex array, or (nested) iterables of them, or None
            Polytopes of dimension 2 are drawn as they are; higher-dimensional ones are
            projected onto :attr:`plot_dims` (e.g. a shield's 4-D keep-out sets onto the
            position plane). Vertex arrays are drawn in the given order.
        style : dict, optional
            Matplotlib patch options (default: translucent grey, the keep-out look).

        Returns
        -------
        ndarray or None
            The (H, W, 3) uint8 frame (``render_mode`` ``"rgb_array"`` or ``None``); with
            ``"human"`` the frame is shown and ``None`` returned, as :meth:`render` does.
            Nothing is kept: the next :meth:`render` draws no overlay.
        """
        opts = dict(OVERLAY_STYLE if style is None else style)
        verts = overlay_polygons(polygons, self.plot_dims, "polygons")
        frame = self._render_frame([(V, opts) for V in verts])
        return self._deliver(frame) if self.render_mode == "human" else frame

    def __setstate__(self, state):
        self.__dict__.update(state)
