"""PPO-Lagrangian: the cost-constrained baseline a user would otherwise pick instead of a shield.

The constrained problem is

    max_π E[Σ_t r_t]   subject to   J_c(π) = P_π{the episode violates} ≤ d = 1 − α,

and its Lagrangian relaxation max_π min_{λ ≥ 0} E[Σ_t r_t − λ c_t] + λ d, with c_t = 1 on
the step an episode first becomes unsafe (``info["violated"]`` turns true; so Σ_t c_t is the
episode cost 1[episode violated], one-time whatever ``terminate_on_violation`` says). PPO
maximises the penalised reward r_t − λ c_t for the current λ; λ follows projected dual
ascent on the episode cost,

    λ ← max(0, λ + η (Ĵ_c − d)),

with Ĵ_c the mean cost of the episodes completed in the last rollout (no update when none
completed). λ rises while the policy violates more often than allowed and falls back toward
0 once it is safe enough. (OmniSafe's PPOLag runs the same ascent — with Adam on λ, before the
policy update, and rescales the combined advantage by 1 / (1 + λ); here λ enters through the
reward, so a λ update acts from the next rollout on, and PPO's per-batch advantage
normalisation takes care of the scale.)

The pieces: :class:`LagrangianCostWrapper`, a ``VecEnvWrapper`` holding λ that subtracts
λ c_t from the reward and collects the completed episodes' costs, and
:class:`LagrangeMultiplierCallback`, which updates λ at every rollout end and logs
``lagrangian/lambda``, ``lagrangian/episode_cost`` and ``lagrangian/cost_limit``.
:func:`agents.train` with ``algo="ppo-lagrangian"`` wires them around SB3's PPO (unshielded
unless a shield is given); the saved model is a plain PPO.

Unlike a shield this gives no per-episode guarantee: the constraint holds (at best) on
average over the training distribution, after training has converged.
"""

from __future__ import annotations

from decimal import Decimal
from typing import Any, Dict, List, Optional

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper

from sreach_gym.envs.base import check_nonnegative
from sreach_gym.models.validation import check_probability

__all__ = ["LagrangianCostWrapper", "LagrangeMultiplierCallback", "dual_ascent_step", "episode_cost_limit",
           "COST_KEY"]

#: Info key: c_t, the cost this step charged to the Lagrangian (1 on the first unsafe step).
COST_KEY = "lagrangian/cost"


def dual_ascent_step(lam: float, episode_cost: float, cost_limit: float, lr: float) -> float:
    """One projected dual-ascent step: ``max(0, lam + lr * (episode_cost - cost_limit))``."""
    return max(0.0, float(lam) + float(lr) * (float(episode_cost) - float(cost_limit)))


def episode_cost_limit(cost_limit: Optional[float], alpha: Optional[float] = None) -> float:
    """The limit d on P{episode violates}: ``cost_limit`` when given, else ``1 − alpha`` (``alpha``
    default: ``ShieldWrapper``'s, 0.8 → d = 0.2).

    The complement is taken in decimal on ``alpha``'s shortest representation, so d is the
    float of the decimal 1 − alpha the user means (0.2, not 1.0 − 0.8 = 0.19999999999999996).
    """
    if cost_limit is not None:
        return check_probability(cost_limit, "cost_limit", open_left=False, open_right=False)
    if alpha is None:
        from .envs import shield_defaults

        alpha = shield_defaults().get("alpha", 0.8)
    a = check_probability(alpha, "alpha", open_left=False, open_right=False)
    return float(1 - Decimal(repr(a)))


class LagrangianCostWrapper(VecEnvWrapper):
    """The reward PPO sees is r_t − λ c_t; completed episodes' costs are kept for the λ update.

    Parameters
    ----------
    venv : VecEnv
        Envs whose step ``info`` has ``violated`` (every sreach_gym env; else a step with
        ``info["cost"] > 0`` counts as violating).
    lagrange_multiplier : float
        The initial λ ≥ 0.

    Attributes
    ----------
    lagrange_multiplier : float
        The current λ (set by :class:`LagrangeMultiplierCallback`).
    episode_costs : list of float
        Costs (0 or 1) of the episodes completed since the last :meth:`pop_episode_costs`.
    """

    def __init__(self, venv: VecEnv, lagrange_multiplier: float = 0.0):
        super().__init__(venv)
        self.lagrange_multiplier = check_nonnegative(lagrange_multiplier, "lambda_init")
        self.episode_costs: List[float] = []
        self._violated = np.zeros(self.num_envs, dtype=bool)

    def reset(self):
        self._violated[:] = False
        return self.venv.reset()

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        rewards = np.asarray(rewards, dtype=np.float32).copy()
        for i, info in enumerate(infos):
            now = bool(info.get("violated", float(info.get("cost", 0.0)) > 0.0)) or self._violated[i]
            c = float(now and not self._violated[i])  # 1 on the first unsafe step only
            self._violated[i] = now
            info[COST_KEY] = c
            rewards[i] -= self.lagrange_multiplier * c
            if dones[i]:
                self.episode_costs.append(float(now))
                self._violated[i] = False
        return obs, rewards, dones, infos

    def pop_episode_costs(self) -> List[float]:
        """The completed episodes' costs since the last call (and forget them)."""
        out, self.episode_costs = self.episode_costs, []
        return out


def find_cost_wrapper(venv) -> Optional[LagrangianCostWrapper]:
    """The :class:`LagrangianCostWrapper` in a chain of VecEnv wrappers (``None`` if there is none)."""
    while venv is not None:
        if isinstance(venv, LagrangianCostWrapper):
            return venv
        venv = getattr(venv, "venv", None)
    return None


class LagrangeMultiplierCallback(BaseCallback):
    """Dual ascent on λ at every rollout end (module docstring).

    Parameters
    ----------
    cost_limit : float
        d in [0, 1], the allowed probability of a violating episode.
    lr : float
        η ≥ 0, the dual learning rate (λ changes by at most η per rollout).
    wrapper : LagrangianCostWrapper, optional
        The wrapper holding λ (default: found in the model's env at the start of training).

    Attributes
    ----------
    history : list of dict
        ``{"timesteps", "lambda", "episode_cost", "episodes"}`` after every update.
    """

    def __init__(self, cost_limit: float, lr: float, wrapper: Optional[LagrangianCostWrapper] = None, verbose: int = 0):
        super().__init__(verbose)
        self.cost_limit = check_probability(cost_limit, "cost_limit", open_left=False, open_right=False)
        self.lr = check_nonnegative(lr, "lambda_lr")
        self.wrapper = wrapper
        self.history: List[Dict[str, float]] = []

    _TRANSIENT = ("model", "locals", "globals", "parent", "wrapper")

    def __getstate__(self) -> Dict[str, Any]:
        state = self.__dict__.copy()
        for key in self._TRANSIENT:
            state.pop(key, None)
        return state

    @property
    def lagrange_multiplier(self) -> float:
        return self.wrapper.lagrange_multiplier

    def _on_training_start(self) -> None:
        if self.wrapper is None:
            self.wrapper = find_cost_wrapper(self.training_env)
        if self.wrapper is None:
            raise TypeError("LagrangeMultiplierCallback: the model's env has no LagrangianCostWrapper; "
                            "wrap the VecEnv in agents.lagrangian.LagrangianCostWrapper (or use "
                            "agents.train(..., algo='ppo-lagrangian'))")

    def _on_step(self) -> bool:
        return True

    def update(self, costs: List[float]) -> float:
        """λ after one dual-ascent step on the episode costs ``costs`` (unchanged if empty)."""
        lam = self.wrapper.lagrange_multiplier
        if costs:
            j_c = float(np.mean(costs))
            lam = dual_ascent_step(lam, j_c, self.cost_limit, self.lr)
            self.wrapper.lagrange_multiplier = lam
            self.history.append({"timesteps": int(self.num_timesteps), "lambda": lam, "episode_cost": j_c,
                                 "episodes": len(costs)})
        return lam

    def _on_rollout_end(self) -> None:
        before = len(self.history)
        lam = self.update(self.wrapper.pop_episode_costs())
        if len(self.history) > before:
            self.logger.record("lagrangian/episode_cost", self.history[-1]["episode_cost"])
        self.logger.record("lagrangian/lambda", lam)
        self.logger.record("lagrangian/cost_limit", self.cost_limit)
