"""Shield-aware training: the learner pays for every step the shield takes the wheel.

Behind a shield an agent that proposes unsafe inputs loses nothing — the shield fixes them —
so it learns to lean on the shield (issue [H]: overridden on 91 % of steps, safe in 0 % of
episodes once the shield is removed). :class:`InterventionPenalty` makes the override cost
reward::

    r'_t = r_t − λ · d_t − c · 1[intervened_t],
    d_t  = ‖(clip_U(u_prop) − u_exec) / h‖₂ / √m   ∈ [0, 2],

with h the half-width of the input box U (the base env's action space), m its dimension,
u_prop the proposal and u_exec the executed input (the shield's ``info["shield/proposed_action"]``
and ``info["shield/executed_action"]``, physical units) and ``intervened`` the shield's
``info["shield/intervened"]``. d_t is 0 on every step the shield accepted.

Clipping is not an intervention. ``shield/proposed_action`` is the raw proposal, before the
box clip that the env applies anyway; the distance is measured from the *clipped* proposal,
exactly as ``shield/intervened`` is decided, so a proposal outside U that the shield accepts
(after clipping) costs nothing. Penalising the clip would be an action-magnitude regulariser
that an unshielded agent does not pay either, it would charge the shield for overrides it
never made, and it would disagree with the intervention rate the row reports. (Through
:class:`agents.envs.AgentActionWrapper` proposals are clipped to the box before the shield
anyway; the choice matters for an agent acting on a ``ShieldWrapper`` directly.)

Where the wrapper sits: above the ``ShieldWrapper`` and above SB3's ``Monitor``
(``make_vec_env(wrapper_class=...)``, see :func:`agents.envs.make_env`), so the Monitor's
episode return, the learning curves and ``rollout/ep_rew_mean`` stay the env's own return
and the penalty paid is reported on its own: per step in ``info["agent/intervention_penalty"]``
(:data:`PENALTY_KEY`) with the distance in ``info["agent/intervention_distance"]``
(:data:`DISTANCE_KEY`), per episode in ``info["episode_penalty"]`` (:data:`EPISODE_PENALTY_KEY`)
on the last step; :class:`agents.callbacks.ShieldMetricsCallback` logs both
(``shield/penalty_per_step``, ``safety/episode_penalty``). Evaluation never adds the penalty.
"""

from __future__ import annotations

import math
from typing import Any, Dict, Mapping, Optional

import gymnasium as gym
import numpy as np

from sreach_gym.envs.base import check_nonnegative

__all__ = [
    "InterventionPenalty",
    "intervention_distance",
    "PENALTY_KEY",
    "DISTANCE_KEY",
    "EPISODE_PENALTY_KEY",
]

#: Info key: the penalty subtracted from this step's reward (λ·d_t + c·1[intervened]).
PENALTY_KEY = "agent/intervention_penalty"
#: Info key: the normalised distance d_t between the (clipped) proposal and the executed input.
DISTANCE_KEY = "agent/intervention_distance"
#: Info key on the last step of an episode: the penalty paid over the episode.
EPISODE_PENALTY_KEY = "episode_penalty"


def intervention_distance(proposed, executed, low, high) -> float:
    """d = ‖(clip(proposed) − executed) / h‖₂ / √m with h = (high − low) / 2 (0 for h = 0)."""
    lo = np.asarray(low, dtype=np.float64).reshape(-1)
    hi = np.asarray(high, dtype=np.float64).reshape(-1)
    u_prop = np.clip(np.asarray(proposed, dtype=np.float64).reshape(-1), lo, hi)
    u_exec = np.asarray(executed, dtype=np.float64).reshape(-1)
    half = 0.5 * (hi - lo)
    z = np.where(half > 0, (u_prop - u_exec) / np.where(half > 0, half, 1.0), 0.0)
    return float(np.linalg.norm(z) / math.sqrt(z.size))


class InterventionPenalty(gym.Wrapper):
    """Subtract a penalty for the shield's interventions from the reward (module docstring).

    Parameters
    ----------
    env : gym.Env
        An env with a :class:`safety_filters.ShieldWrapper` somewhere below (its step ``info``
        carries ``shield/intervened``, ``shield/proposed_action`` and
        ``shield/executed_action``). The input box is ``env.unwrapped.action_space``.
    penalty : float
        λ ≥ 0, the weight of the normalised distance d_t.
    cost : float
        c ≥ 0, charged on every step the shield intervened.

    Raises
    ------
    ValueError
        At construction for a weight that is not a finite number ≥ 0, or a base env without a bounded
        Box action space; at a step whose ``info`` has no shield keys (no shield below), or
        no ``shield/executed_action`` while ``penalty > 0``
        (``ShieldWrapper(executed_action_in_info=False)``).
    """

    def __init__(self, env: gym.Env, penalty: float = 0.0, cost: float = 0.0):
        super().__init__(env)
        self.penalty = check_nonnegative(penalty, "intervention_penalty")
        self.cost = check_nonnegative(cost, "intervention_cost")
        box = env.unwrapped.action_space
        if not isinstance(box, gym.spaces.Box) or not (np.all(np.isfinite(box.low)) and np.all(np.isfinite(box.high))):
            raise ValueError(f"env: expected a base env with a bounded Box action space, got {box}")
        self._low = box.low.astype(np.float64)
        self._high = box.high.astype(np.float64)
        self.episode_penalty = 0.0

    def reset(self, **kwargs):
        self.episode_penalty = 0.0
        return self.env.reset(**kwargs)

    def step_penalty(self, info: Mapping[str, Any]) -> Dict[str, float]:
        """The penalty entries of one step's ``info``: :data:`PENALTY_KEY` and :data:`DISTANCE_KEY`."""
        if "shield/intervened" not in info:
            raise ValueError("env: InterventionPenalty needs a ShieldWrapper below it (no 'shield/intervened' "
                             "in the step info); train without intervention_penalty / intervention_cost")
        intervened = bool(info["shield/intervened"])
        dist = 0.0
        if intervened and self.penalty > 0.0:
            executed = info.get("shield/executed_action")
            if executed is None:
                raise ValueError("env: the shield does not report 'shield/executed_action' "
                                 "(ShieldWrapper(executed_action_in_info=False)); intervention_penalty needs it")
            dist = intervention_distance(info["shield/proposed_action"], executed, self._low, self._high)
        return {PENALTY_KEY: self.penalty * dist + (self.cost if intervened else 0.0), DISTANCE_KEY: dist}

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        info = dict(info)
        info.update(self.step_penalty(info))
        self.episode_penalty += info[PENALTY_KEY]
        if terminated or truncated:
            info[EPISODE_PENALTY_KEY] = self.episode_penalty
        return obs, float(reward) - info[PENALTY_KEY], terminated, truncated, info


def penalty_wrapper(intervention_penalty: float, intervention_cost: float) -> Optional[Dict[str, Any]]:
    """``make_vec_env`` arguments ``{"wrapper_class", "wrapper_kwargs"}`` (``None`` when both are 0)."""
    lam = check_nonnegative(intervention_penalty, "intervention_penalty")
    c = check_nonnegative(intervention_cost, "intervention_cost")
    if lam == 0.0 and c == 0.0:
        return None
    return {"wrapper_class": InterventionPenalty, "wrapper_kwargs": {"penalty": lam, "cost": c}}
