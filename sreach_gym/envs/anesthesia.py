"""Automated anesthesia delivery: three-compartment Propofol model, §5.8.4 of the seed."""

from __future__ import annotations

import math
import numpy as np

from ..models import problems
from .base import ReachEnv, check_horizon, check_nonnegative

__all__ = ["AnesthesiaEnv"]

_TARGET_LO = np.array([4.0, 8.0, 8.0])
_TARGET_HI = np.array([6.0, 10.0, 10.0])
_TARGET_LO_L, _TARGET_HI_L = _TARGET_LO.tolist(), _TARGET_HI.tolist()


class AnesthesiaEnv(ReachEnv):
    r"""Keep a patient's Propofol concentrations safe while approaching a target with little drug.

    ## Description

    The discretised (T_s = 20 s) three-compartment pharmacokinetic model (5.26) of a
    35 kg child (Paedfusor data): x_{t+1} = A x_t + B u_t + ω_t, x = concentrations in the
    central, fast and slow peripheral compartments, u the Propofol infusion rate (mg/min),
    ω_t ~ N(0, 1e-3 I_3) (``noise="seed"``) or, the ARCH-COMP variant (``noise="arch"``),
    a scalar N(0, 5) disturbance entering through B. Safe set 1 ≤ x₁ ≤ 6, 0 ≤ x₂ ≤ 10,
    0 ≤ x₃ ≤ 10; target set 4 ≤ x₁ ≤ 6, 8 ≤ x₂ ≤ 10, 8 ≤ x₃ ≤ 10. ``tube="viability"``
    (the seed's verification problem: stay safe for t = 0..N) or ``"reach-avoid"`` (safe for
    t < N, in the target at t = N). ``env.unwrapped.problem`` is ``problems.anesthesia(...)``
    and each step applies it exactly.

    ## Action Space

    ``Box(0, 7, (1,), float32)``:

    | Num | Action                     | Min | Max |
    |-----|----------------------------|-----|-----|
    | 0   | infusion rate u (mg/min)   | 0   | 7   |

    Out-of-range actions are clipped (``info["action_clipped"]``); NaN/inf raise
    ``ValueError``. ``gymnasium.wrappers.RescaleAction(env, -1.0, 1.0)`` gives [−1, 1].

    ## Observation Space

    ``Box(low, high, (3,), float32)`` for the viability tube (time-invariant) and
    ``(4,)`` with the normalised time-to-go (N − t)/N appended for the reach-avoid tube:

    | Num | Observation                 | Min (≈) | Max (≈) |
    |-----|-----------------------------|---------|---------|
    | 0   | x₁ central compartment      | 0.29    | 6.27    |
    | 1   | x₂ fast peripheral          | −0.76   | 10.70   |
    | 2   | x₃ slow peripheral          | −0.78   | 10.77   |
    | 3   | (N − t)/N (reach-avoid only)| 0       | 1       |

    Exact bounds: ``env.observation_space`` (tube bounding boxes joined with their one-step
    image, ±8σ noise, widened by 5 %); observations are clipped to them (never the state).

    ## Rewards

    r_t = −d(x_{t+1}, Target) − ``drug_weight`` · u_t / 7 − ``violation_penalty`` ·
    1[first step outside the tube], with d the Euclidean distance to the target box (zero
    inside). Defaults: ``drug_weight = 0.1``, ``violation_penalty = 0``.

    ## Starting State

    Uniform on a box inside T_0 from which the tube is feasible:
    viability — [2, 5.5] × [1, 9] × [1, 9] (safe for all N = 5 steps with high probability);
    reach-avoid — [5.7, 6] × [9, 9.8] × [9, 9.8] (the target is reachable in 5 steps only
    from near it: x₁ decays at rate 0.82 per step and x₂, x₃ move slowly).
    ``reset(options={"x0": [...]})`` starts from a given point of T_0.

    ## Episode End

    Termination: leaving the tube (``info["in_tube"] = False``, ``info["cost"] = 1.0``) or
    t = N. ``info["is_success"]``: x_N ∈ T_N with the whole path in the tube (viability:
    safe throughout). Truncation: ``TimeLimit`` at ``max_episode_steps = N`` (registered for
    N = 5).

    ## Arguments

    ```python
    import gymnasium as gym, sreach_gym
    env = gym.make("sreach_gym/Anesthesia-v0", tube="reach-avoid", noise="seed")
    ```

    - ``horizon`` (default 5), ``tube`` (``"viability"`` | ``"reach-avoid"``),
      ``noise`` (``"seed"`` | ``"arch"``), ``noise_scale`` (std multiplier),
      ``drug_weight`` (0.1), ``render_mode`` (picture: the (x₁, x₂) projection of the safe
      and target boxes).
    - ``terminate_on_violation``, ``violation_penalty``, ``time_in_obs``, ``disturbance`` (another
      noise law), ``observation_noise`` (noisy measurements: the belief shield): :class:`ReachEnv`'s.

    ## Version History

    - v0: initial release; later the cost conventions of :class:`ReachEnv` (``info["violated"]``,
      ``"episode_cost"``, ``"constraint_values"``, ``terminate_on_violation``), ``disturbance=``,
      ``observation_noise=``.
    """

    axis_labels = ("x1 central", "x2 fast peripheral")

    def __init__(
        self,
        horizon: int = 5,
        tube: str = "viability",
        noise: str = "seed",
        noise_scale: float = 1.0,
        drug_weight: float = 0.1,
        **options,
    ):
        self.check_keywords(options)
        ns = check_nonnegative(noise_scale, "noise_scale")
        if noise not in ("seed", "arch"):
            raise ValueError(f"noise: expected 'seed' or 'arch', got {noise!r}")
        if tube not in ("viability", "reach-avoid"):
            raise ValueError(f"tube: expected 'viability' or 'reach-avoid', got {tube!r}")
        cov = (1e-3 * np.eye(3) if noise == "seed" else np.array([[5.0]])) * ns**2
        problem = problems.anesthesia(horizon=check_horizon(horizon), tube=tube, noise=noise, noise_cov=cov)
        self.tube_type = tube
        self.noise = noise
        self.drug_weight = check_nonnegative(drug_weight, "drug_weight")
        super().__init__(problem, **options)
        self._drug_scale = self.drug_weight / float(self._u_hi[0])
        if tube == "viability":
            self._start_lo, self._start_hi = np.array([2.0, 1.0, 1.0]), np.array([5.5, 9.0, 9.0])
        else:
            self._start_lo, self._start_hi = np.array([5.7, 9.0, 9.0]), np.array([6.0, 9.8, 9.8])

    def _default_initial_state(self) -> np.ndarray:
        return self.np_random.uniform(self._start_lo, self._start_hi)

    def _task_reward(self, x, u, x_next, t_next, inside, success) -> float:
        s = 0.0
        for v, lo, hi in zip(x_next.tolist(), _TARGET_LO_L, _TARGET_HI_L):
            d = lo - v if v < lo else (v - hi if v > hi else 0.0)
            s += d * d
        return -math.sqrt(s) - self._drug_scale * u[0].item()

    def _draw_background(self, R) -> None:
        super()._draw_background(R)
        if self.tube_type == "viability":  # the target is not in the tube: draw it anyway
            lo, hi = _TARGET_LO, _TARGET_HI
            R.polygon(
                np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]]),
                facecolor="gold",
                edgecolor="darkorange",
                alpha=0.5,
            )
