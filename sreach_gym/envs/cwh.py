"""Spacecraft rendezvous in a line-of-sight cone (CWH dynamics), §5.8.2 of the seed."""

from __future__ import annotations

import math
from typing import Optional

import numpy as np

from ..models import problems
from .base import ReachEnv, check_horizon, check_nonnegative

__all__ = ["CwhRendezvousEnv"]


class CwhRendezvousEnv(ReachEnv):
    r"""Deputy spacecraft docking with a chief while staying in a line-of-sight cone.

    ## Description

    The relative motion of a deputy spacecraft with respect to a chief (at the origin) is given
    by the Clohessy–Wiltshire–Hill equations (5.22), discretised exactly (zero-order hold,
    T_s = 20 s) with SReachTools' constants (orbital radius 850 + 6378.1 km, deputy mass
    300 kg): z_{t+1} = A z_t + B u_t + w_t with z = [x, y, ẋ, ẏ] and
    w_t ~ N(0, diag(1e-4, 1e-4, 5e-8, 5e-8)). The deputy must stay in the line-of-sight cone
    {|x| ≤ −y, y ≥ −2, |ẋ|, |ẏ| ≤ 5 u_M} for t = 0..N−1 and be in the docking box
    {|x| ≤ 0.1, −0.1 ≤ y ≤ 0, |ẋ|, |ẏ| ≤ 0.01} at t = N (a reach-avoid tube,
    ``problems.cwh``). ``env.unwrapped.problem`` is that ``ReachProblem``; each step applies
    it exactly, with w_t drawn from ``env.np_random``.

    ## Action Space

    ``Box(-u_M, u_M, (2,), float32)``, the input set U = [−u_M, u_M]² (P1: u_M = 0.1, P2:
    u_M = 0.01):

    | Num | Action           | Min   | Max  |
    |-----|------------------|-------|------|
    | 0   | thrust F_x       | −u_M  | u_M  |
    | 1   | thrust F_y       | −u_M  | u_M  |

    Actions outside U are clipped to U (``info["action_clipped"] = True``); NaN/inf raise
    ``ValueError``. For agents that want [−1, 1]:
    ``gymnasium.wrappers.RescaleAction(env, min_action=-1.0, max_action=1.0)``.

    ## Observation Space

    ``Box(low, high, (5,), float32)``: the state plus the normalised time-to-go (the tube is
    time-varying: the target replaces the cone at t = N).

    | Num | Observation               | Min (P1 / P2)   | Max (P1 / P2)  |
    |-----|---------------------------|-----------------|----------------|
    | 0   | x (radial position, km)   | −13.59 / −3.42  | 13.59 / 3.42   |
    | 1   | y (along-track, km)       | −13.48 / −3.32  | 11.48 / 1.32   |
    | 2   | ẋ (km/s)                  | −0.582 / −0.060 | 0.582 / 0.060  |
    | 3   | ẏ (km/s)                  | −0.582 / −0.060 | 0.582 / 0.060  |
    | 4   | (N − t) / N               | 0               | 1              |

    The bounds (``env.observation_space``) are the tube's bounding boxes joined with their
    one-step image (any admissible input, ±8σ of noise), widened by 5 %: the cone allows
    speeds up to 5 u_M, which move the deputy up to 10 km (P1) in one 20 s step, hence the
    wide position bounds (normalise observations, e.g. with SB3's ``VecNormalize``, for
    learning). Observations are clipped to these bounds (the state never is); this can only
    bite after the state has left the tube.

    ## Rewards

    r_t = φ(z_t) − φ(z_{t+1}) − ``fuel_weight`` · ‖u_t‖₁ / (2 u_M) + ``success_bonus`` ·
    1[docked at t = N] − ``violation_penalty`` · 1[first step outside the tube], where φ is
    the Euclidean distance (km) from the position (x, y) to the docking rectangle
    [−0.1, 0.1] × [−0.1, 0]. Safety is reported in ``info``, not hidden in the reward
    (``violation_penalty`` defaults to 0).

    ## Starting State

    Default (P1): velocity zero and position uniform on the trapezoid
    {−1.2 ≤ y ≤ −0.3, |x| ≤ 0.8 |y|} inside the cone, a region from which docking in N = 5
    steps succeeds with probability ≈ 0.7–0.9 under a simple open-loop plan.
    Default (P2): velocity ẋ = ẏ = 0.01 (the seed's P2) and position uniform on the box
    [−0.95, −0.85] × [−1.05, −0.95] (P2's small feasible region). The seed's standard test
    point is ``env.reset(options={"x0": [-0.75, -0.75, 0, 0]})``; ``options["x0"]`` must lie
    in T_0.

    ## Episode End

    Termination: the state leaves the tube (``info["in_tube"] = False``,
    ``info["cost"] = 1.0``; at t = N this means missing the docking box) or the horizon ends
    (t = N). ``info["is_success"]`` is True when z_N is in the docking box with the whole
    path in the cone. Truncation: the ``TimeLimit`` wrapper at ``max_episode_steps = N``
    (registered for the default N = 5; pass ``max_episode_steps=horizon`` with a longer
    horizon). ``info`` always has ``t``, ``in_tube``, ``violated``, ``cost``,
    ``episode_cost``, ``is_success``, ``action_clipped`` and ``constraint_values``
    (G_t z_t − h_t of the current tube set, ≤ 0 satisfied; the cone's 7 rows are padded with
    one −inf to the docking box's 8).

    ## Arguments

    ```python
    import gymnasium as gym, sreach_gym
    env = gym.make("sreach_gym/CwhRendezvous-v0", variant="P1", render_mode="rgb_array")
    env = gym.make("sreach_gym/CwhRendezvous-v0", horizon=8, max_episode_steps=8, u_max=0.05)
    ```

    - ``variant``: ``"P1"`` (u_M = 0.1, zero initial velocity) or ``"P2"`` (u_M = 0.01,
      initial velocity 0.01).
    - ``u_max``: overrides u_M (the cone's velocity bounds are 5 u_M, as in SReachTools).
    - ``horizon``: N (default 5); the same cone and docking box.
    - ``noise_scale``: multiplies the noise standard deviation (covariance × noise_scale²).
    - ``fuel_weight`` (default 0.05), ``success_bonus`` (default 1.0).
    - ``render_mode``: ``"rgb_array"`` or ``"human"``; the picture is the (x, y) plane: cone,
      docking box, trajectory.
    - ``terminate_on_violation``, ``violation_penalty``, ``time_in_obs``, ``disturbance`` (another
      noise law), ``observation_noise`` (noisy measurements: the belief shield): :class:`ReachEnv`'s.

    ## Version History

    - v0: initial release (SReachTools conventions, N = 5); later the cost conventions of
      :class:`ReachEnv`, ``disturbance=`` and ``observation_noise=``.
    """

    axis_labels = ("x (km)", "y (km)")
    equal_aspect = True

    def __init__(
        self,
        variant: str = "P1",
        u_max: Optional[float] = None,
        horizon: int = 5,
        noise_scale: float = 1.0,
        fuel_weight: float = 0.05,
        success_bonus: float = 1.0,
        **options,
    ):
        self.check_keywords(options)
        ns = check_nonnegative(noise_scale, "noise_scale")
        self.variant = variant
        cov = np.diag([1e-4, 1e-4, 5e-8, 5e-8]) * ns**2
        problem = problems.cwh(dim=4, variant=variant, u_max=u_max, horizon=check_horizon(horizon), noise_cov=cov)
        self.fuel_weight = check_nonnegative(fuel_weight, "fuel_weight")
        self.success_bonus = check_nonnegative(success_bonus, "success_bonus")
        super().__init__(problem, **options)
        self.u_max = float(self._u_hi[0])
        if variant == "P2" and 0.01 > 5.0 * self.u_max:
            raise ValueError(
                f"u_max: P2 starts with speed 0.01, above the cone's speed bound 5 u_max = {5 * self.u_max:g}"
            )
        self._fuel_scale = self.fuel_weight / (self._m * self.u_max)

    def _default_initial_state(self) -> np.ndarray:
        rng = self.np_random
        if self.variant == "P1":
            while True:  # uniform on the trapezoid by rejection from its bounding box (~62 %)
                y = rng.uniform(-1.2, -0.3)
                x = rng.uniform(-0.96, 0.96)
                if abs(x) <= 0.8 * -y:
                    return np.array([x, y, 0.0, 0.0])
        x = rng.uniform(-0.95, -0.85)
        y = rng.uniform(-1.05, -0.95)
        return np.array([x, y, 0.01, 0.01])

    @staticmethod
    def _dock_distance(px: float, py: float) -> float:
        """Distance from (px, py) to the docking rectangle [−0.1, 0.1] × [−0.1, 0]."""
        dx = -0.1 - px if px < -0.1 else (px - 0.1 if px > 0.1 else 0.0)
        dy = -0.1 - py if py < -0.1 else (py if py > 0.0 else 0.0)
        return math.hypot(dx, dy)

    def _task_reward(self, x, u, x_next, t_next, inside, success) -> float:
        ux, uy = u.tolist()
        r = self._dock_distance(x[0].item(), x[1].item()) - self._dock_distance(x_next[0].item(), x_next[1].item())
        r -= self._fuel_scale * (abs(ux) + abs(uy))
        if success:
            r += self.success_bonus
        return r


