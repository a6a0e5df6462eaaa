"""n-dimensional chain of integrators (5.21), §5.8.1 of the seed."""

from __future__ import annotations

import math
from typing import Optional

import numpy as np

from ..models import problems
from .base import ReachEnv, check_horizon, check_nonnegative, check_positive

__all__ = ["ChainOfIntegratorsEnv"]


class ChainOfIntegratorsEnv(ReachEnv):
    r"""Steer an n-dimensional chain of integrators into a target box.

    ## Description

    x_{t+1} = A x_t + B u_t + w_t with the chain-of-integrators matrices (5.21)
    (A_ij = T^{j−i}/(j−i)!, B_i = T^{n−i}/(n−i)!, sampling time T = 0.1), scalar input
    u ∈ [−1, 1], w_t ~ N(0, 0.01 I_n), horizon N = 5 — ``problems.chain_of_integrators``.
    Reach-avoid tube of §5.8.1: for n = 2, T_t = [−1, 1]² (t < N) and T_N = [−0.5, 0.5]²;
    for n ≥ 3 (the 40-D study), T_t = [−10, 10]^n and T_N = [−8, 8]^n.
    ``tube="viability"`` keeps the safe box at every step. ``env.unwrapped.problem`` is the
    ``ReachProblem`` each step applies exactly.

    ## Action Space

    ``Box(-1, 1, (1,), float32)``:

    | Num | Action                       | Min | Max |
    |-----|------------------------------|-----|-----|
    | 0   | u (drives the last state)    | −1  | 1   |

    Out-of-range actions are clipped (``info["action_clipped"]``); NaN/inf raise
    ``ValueError``.

    ## Observation Space

    ``Box(low, high, (n + 1,), float32)`` for the reach-avoid tube (time-varying: the
    normalised time-to-go (N − t)/N is appended), ``(n,)`` for ``tube="viability"``:

    | Num    | Observation                        | Min (≈, n = 2 / 40) | Max (≈, n = 2 / 40) |
    |--------|------------------------------------|---------------------|---------------------|
    | 0..n−1 | x_1 … x_n (position, velocity, …)  | −2.10 / −13.04      | 2.10 / 13.04        |
    | n      | (N − t)/N (reach-avoid only)       | 0                   | 1                   |

    Exact bounds: ``env.observation_space`` (tube bounding boxes joined with their one-step
    image, ±8σ noise, widened by 5 %); observations are clipped to them.

    ## Rewards

    r_t = φ(x_t) − φ(x_{t+1}) − ``effort_weight`` · |u_t| + ``success_bonus`` ·
    1[x_N ∈ T_N, path in tube] − ``violation_penalty`` · 1[first step outside the tube],
    φ(x) = ‖x − c‖₂ / (√n · h) the distance to the target's centre c = 0 relative to its
    half-width h. Defaults: ``effort_weight = 0.01``, ``success_bonus = 1``,
    ``violation_penalty = 0``.

    ## Starting State

    Uniform on the box [−s, s]^n with s = ``start_bound`` (default half the target's
    half-width: 0.25 for n = 2, 4 for n ≥ 3), well inside T_0.
    ``reset(options={"x0": [...]})`` starts from a given point of T_0.

    ## Episode End

    Termination: leaving the tube (``info["in_tube"] = False``, ``info["cost"] = 1.0``; at
    t = N this means missing the target) or t = N. ``info["is_success"]``: x_N ∈ T_N with the
    whole path in the tube. Truncation: ``TimeLimit`` at ``max_episode_steps = N``
    (registered for N = 5).

    ## Arguments

    ```python
    import gymnasium as gym, sreach_gym
    env = gym.make("sreach_gym/ChainOfIntegrators-v0", dim=40)
    ```

    - ``dim`` (n, default 2; 40 works), ``horizon`` (5), ``sampling_time`` (0.1),
      ``u_max`` (1), ``noise_scale`` (std multiplier of the 0.1 per-coordinate std),
      ``tube`` (``"reach-avoid"`` | ``"viability"``), ``safe_bound``/``target_bound``
      (override the boxes' half-widths), ``start_bound``, ``effort_weight``,
      ``success_bonus``, ``render_mode`` (picture: the (x_1, x_2) projection of the boxes
      and the trajectory).
    - ``terminate_on_violation``, ``violation_penalty``, ``time_in_obs``, ``disturbance`` (another
      noise law), ``observation_noise`` (noisy measurements: the belief shield): :class:`ReachEnv`'s.

    ## Version History

    - v0: initial release; later the cost conventions of :class:`ReachEnv` (``info["violated"]``,
      ``"episode_cost"``, ``"constraint_values"``, ``terminate_on_violation``), ``disturbance=``,
      ``observation_noise=``.
    """

    axis_labels = ("x1", "x2")

    def __init__(
        self,
        dim: int = 2,
        horizon: int = 5,
        sampling_time: float = 0.1,
        u_max: float = 1.0,
        noise_scale: float = 1.0,
        tube: str = "reach-avoid",
        safe_bound: Optional[float] = None,
        target_bound: Optional[float] = None,
        start_bound: Optional[float] = None,
        effort_weight: float = 0.01,
        success_bonus: float = 1.0,
        **options,
    ):
        self.check_keywords(options)
        n = check_horizon(dim, "dim")
        if n < 2:
            raise ValueError(f"dim: expected an integer >= 2, got {dim!r}")
        if tube not in ("reach-avoid", "viability"):
            raise ValueError(f"tube: expected 'reach-avoid' or 'viability', got {tube!r}")
        ns = check_nonnegative(noise_scale, "noise_scale")
        ts = check_positive(sampling_time, "sampling_time")
        um = check_positive(u_max, "u_max")
        sb = None if safe_bound is None else check_nonnegative(safe_bound, "safe_bound")
        tb = None if target_bound is None else check_nonnegative(target_bound, "target_bound")
        problem = problems.chain_of_integrators(
            n,
            horizon=check_horizon(horizon),
            sampling_time=ts,
            u_max=um,
            noise_var=0.01 * ns**2,
            safe_bound=sb,
            target_bound=tb,
            tube=tube,
        )
        self.dim = n
        self.tube_type = tube
        self.effort_weight = check_nonnegative(effort_weight, "effort_weight")
        self.success_bonus = check_nonnegative(success_bonus, "success_bonus")
        super().__init__(problem, **options)
        lo, hi = problem.tube[problem.horizon].bounding_box()
        self._target_centre = 0.5 * (lo + hi)
        h = float(np.min(0.5 * (hi - lo)))
        self._phi_scale = 1.0 / (math.sqrt(n) * max(h, 1e-12))
        s = 0.5 * h if start_bound is None else check_nonnegative(start_bound, "start_bound")
        s0_lo, s0_hi = problem.tube[0].bounding_box()
        if np.any(-s < s0_lo) or np.any(s > s0_hi):
            raise ValueError(f"start_bound: the box [-s, s]^n must lie in T_0, got s = {start_bound!r}")
        self.start_bound = s
        self._effort_scale = self.effort_weight / um

    def _default_initial_state(self) -> np.ndarray:
        s = self.start_bound
        return self.np_random.uniform(-s, s, size=self.dim)

    def _task_reward(self, x, u, x_next, t_next, inside, success) -> float:
        d0 = x - self._target_centre
        d1 = x_next - self._target_centre
        r = (math.sqrt(float(d0 @ d0)) - math.sqrt(float(d1 @ d1))) * self._phi_scale
        r -= self._effort_scale * abs(float(u[0]))
        if success:
            r += self.success_bonus
        return r
