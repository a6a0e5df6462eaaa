"""Dubins vehicle with a known turn-rate sequence in a shrinking tube (LTV), §5.8.3 of the seed."""

from __future__ import annotations

import math
import numpy as np

from ..models import problems
from .base import ReachEnv, check_horizon, check_nonnegative, check_positive

__all__ = ["DubinsTubeEnv"]


class DubinsTubeEnv(ReachEnv):
    r"""Drive a Dubins car along a nominal path while staying in a shrinking tube.

    ## Description

    With a known turn-rate sequence (ω_k = 0.5 rad/s) and initial heading θ₀ = π/4 the
    headings θ_k are known in advance and the car's position follows the linear
    time-varying model (5.24): x_{k+1} = x_k + T_s [cos θ_k, sin θ_k]ᵀ u_k + η_k,
    T_s = 0.1 s, u_k ∈ [0, u_max] the speed, η_k ~ N(0, 1e-3 I_2). The target tube is
    T_k = Box(c_k, 0.5 e^{−k/100}) around the nominal trajectory c_k driven at the constant
    speed 2 u_max / 3 (u_max = 10: the feasible reading of the seed, see
    ``problems.dubins``). ``env.unwrapped.problem`` is that ``ReachProblem`` (N = 50).

    ## Action Space

    ``Box(0, u_max, (1,), float32)``:

    | Num | Action          | Min | Max          |
    |-----|-----------------|-----|--------------|
    | 0   | speed u (m/s)   | 0   | u_max (= 10) |

    Out-of-range actions are clipped (``info["action_clipped"]``); NaN/inf raise
    ``ValueError``. ``gymnasium.wrappers.RescaleAction(env, -1.0, 1.0)`` gives [−1, 1].

    ## Observation Space

    ``Box(low, high, (3,), float32)`` — the tube is time-varying, so the normalised
    time-to-go is part of the state (it also fixes the heading θ_t):

    | Num | Observation      | Min (≈, default) | Max (≈, default) |
    |-----|------------------|------------------|------------------|
    | 0   | position x       | −13.22           | 6.42             |
    | 1   | position y       | −2.12            | 25.83            |
    | 2   | (N − t)/N        | 0                | 1                |

    Exact bounds: ``env.observation_space`` (the union of the tube boxes joined with their
    one-step image, ±8σ noise, widened by 5 %); observations are clipped to them.

    ## Rewards

    r_t = −‖x_{t+1} − c_{t+1}‖₂ / h_{t+1} (tracking error relative to the tube's half-width
    h_k = 0.5 e^{−k/100}) − ``violation_penalty`` · 1[first step outside the tube].

    ## Starting State

    Uniform on Box(c_0, ``start_width``) (default half-width 0.1, a fifth of T_0's) around
    the nominal start c_0 = 0. ``reset(options={"x0": [x, y]})`` starts from a point of T_0.

    ## Episode End

    Termination: leaving the tube (``info["in_tube"] = False``, ``info["cost"] = 1.0``) or
    t = N. ``info["is_success"]``: the whole path x_0..x_N stayed in T_0..T_N. Truncation:
    ``TimeLimit`` at ``max_episode_steps = N`` (registered for N = 50).

    ## Arguments

    ```python
    import gymnasium as gym, sreach_gym
    env = gym.make("sreach_gym/DubinsTube-v0")
    env = gym.make("sreach_gym/DubinsTube-v0", horizon=30, max_episode_steps=30, render_mode="rgb_array")
    ```

    - ``horizon`` (default 50), ``turn_rate`` (0.5 rad/s), ``u_max`` (10),
      ``noise_scale`` (std multiplier), ``start_width`` (0.1), ``render_mode`` (picture: the
      tube boxes, the current box, the trajectory).
    - ``terminate_on_violation``, ``violation_penalty``, ``time_in_obs``, ``disturbance`` (another
      noise law), ``observation_noise`` (noisy measurements: the belief shield): :class:`ReachEnv`'s.

    ## Version History

    - v0: initial release; later the cost conventions of :class:`ReachEnv` (``info["violated"]``,
      ``"episode_cost"``, ``"constraint_values"``, ``terminate_on_violation``), ``disturbance=``,
      ``observation_noise=``.
    """

    axis_labels = ("x (m)", "y (m)")
    equal_aspect = True

    def __init__(
        self,
        horizon: int = 50,
        turn_rate: float = 0.5,
        u_max: float = 10.0,
        noise_scale: float = 1.0,
        start_width: float = 0.1,
        **options,
    ):
        self.check_keywords(options)
        ns = check_nonnegative(noise_scale, "noise_scale")
        um = check_positive(u_max, "u_max")
        tr = float(turn_rate)
        if not math.isfinite(tr):
            raise ValueError(f"turn_rate: expected a finite number, got {turn_rate!r}")
        problem = problems.dubins(
            horizon=check_horizon(horizon), turn_rate=tr, u_max=um, noise_cov=1e-3 * ns**2 * np.eye(2)
        )
        super().__init__(problem, **options)
        boxes = [T.box_bounds() for T in problem.tube]
        self._centres = np.array([0.5 * (lo + hi) for lo, hi in boxes])
        self._half_widths = np.array([0.5 * float(hi[0] - lo[0]) for lo, hi in boxes])
        self._centres_l, self._half_widths_l = self._centres.tolist(), self._half_widths.tolist()
        sw = check_nonnegative(start_width, "start_width")
        if sw > self._half_widths[0]:
            raise ValueError(
                f"start_width: expected at most the half-width of T_0 ({self._half_widths[0]:g}), got {start_width!r}"
            )
        self.start_width = sw

    @property
    def nominal_trajectory(self) -> np.ndarray:
        """Tube centres c_0..c_N, shape (N+1, 2)."""
        return self._centres.copy()

    def _default_initial_state(self) -> np.ndarray:
        return self._centres[0] + self.np_random.uniform(-self.start_width, self.start_width, size=2)

    def _task_reward(self, x, u, x_next, t_next, inside, success) -> float:
        cx, cy = self._centres_l[t_next]
        px, py = x_next.tolist()
        return -math.hypot(px - cx, py - cy) / self._half_widths_l[t_next]
