r"""``ShieldWrapper``: a Gymnasium wrapper that puts a risk-budget shield in front of an env.

>>> import gymnasium as gym, sreach_gym
>>> from safety_filters import ShieldWrapper
>>> env = ShieldWrapper(gym.make("sreach_gym/CwhRendezvous-v0"), method="chance-open", alpha=0.8)
>>> obs, info = env.reset(seed=0)
>>> info["shield/reset_certificate"]      # P{episode stays in the tube} >= this, any agent

The shield is built from ``env.unwrapped.problem`` alone and steps with the env's exact
state ``env.unwrapped.state``; the guarantee and its assumptions are in
:mod:`safety_filters.shields.base`: **P{the episode leaves the tube} ≤ 1 −
info["shield/reset_certificate"] whatever actions the agent proposes**, under the env's model.

``info`` keys
-------------
reset: ``shield/reset_certificate`` (1 − b_0), ``shield/certificate``, ``shield/budget`` (b_0),
``shield/certified`` (1 − b_0 ≥ alpha and the synthesis succeeded), ``shield/status``,
``shield/solve_ms``, ``shield/method``.
step: ``shield/certificate`` (1 − b_{t+1}: a lower bound, given everything seen so far, of
the probability that the rest of the episode stays in the tube), ``shield/budget``
(b_{t+1}), ``shield/step_budget`` (b_t, the budget this step's choice had to respect),
``shield/plan_risk`` (exact risk of the chosen plan, ≤ b_t), ``shield/intervened``,
``shield/proposed_action``, ``shield/executed_action`` (when ``executed_action_in_info``),
``shield/solve_ms`` (the whole shield step: solves, exact checks, bookkeeping),
``shield/status``, ``shield/solver``, ``shield/certified``, ``shield/reset_certificate``.

Off-policy learning from the executed action
--------------------------------------------
The env executes ``info["shield/executed_action"]``, not the agent's proposal. For SB3's
off-policy algorithms (SAC, TD3, DDPG, DQN-free continuous ones) pass
:class:`ExecutedActionCallback` to ``learn``: it overwrites the action about to be stored
in the replay buffer with the executed one (scaled to the policy's [−1, 1] range when the
policy squashes its output), so the critic learns Q(s, executed a). On-policy algorithms
(PPO/A2C) must keep the proposal (their log-probabilities are of the proposal); treat the
shield as part of the environment there.

Vectorised envs: the wrapper is picklable (the shield state is plain arrays and the
problem; solver models live in per-process caches and are rebuilt on first use), so
``DummyVecEnv`` and ``SubprocVecEnv`` both work.
"""

from __future__ import annotations

from typing import Any, Optional

import gymnasium as gym
import numpy as np

from .shields import SHIELD_METHODS, make_shield

__all__ = ["ShieldWrapper", "ExecutedActionCallback", "executed_actions"]


class ShieldWrapper(gym.Wrapper):
    """Shield an :class:`~sreach_gym.envs.base.ReachEnv` (or a wrapper of one).

    Parameters
    ----------
    env : gymnasium.Env
        ``env.unwrapped`` must expose ``problem`` (a :class:`ReachProblem` with a Gaussian
        disturbance and a box input set), ``state`` and ``t``. Wrappers between this one
        and the base env must not change the action (no ``RescaleAction`` below the shield;
        put it above).
    method : {"chance-open", "chance-affine"}
        On ``StochasticObstacles-v0`` (an env with ``obstacle_models``), "chance-open" gives
        the :class:`~safety_filters.shields.ObstacleShield`.
    alpha : float
        Required reset certificate (``info["shield/certified"]``).
    norm : {"l2", "l1", "linf"}
    weights : (m,) array, optional
        Per-input weights of the norm.
    executed_action_in_info : bool
        Put ``shield/executed_action`` in ``info`` (default True).
    keep_out_alpha : float
        Obstacle env only: the occupancy level of the keep-out polytopes attached to the env
        for rendering (Alg. 4, Boole-split over the obstacles (3.62); default 1e-3 as in
        §3.7.3). Rendering only — the shield's own avoidance rows are what it certifies.
    keep_out_steps : int
        Obstacle env only: how many future steps of keep-out sets to draw (default 13, the
        seed's control horizon).
    **shield_kwargs
        Passed to the shield class (``pwa_accuracy``, ``step_pwa_accuracy``, ``match_tol``;
        chance-affine: ``max_input_viol_prob``, ...).
    """

    def __init__(self, env: gym.Env, method: str = "chance-open", alpha: float = 0.8, norm: str = "l2",
                 weights=None, executed_action_in_info: bool = True, keep_out_alpha: float = 1e-3,
                 keep_out_steps: int = 13, **shield_kwargs):
        super().__init__(env)
        base = env.unwrapped
        problem = getattr(base, "problem", None)
        if problem is None:
            raise TypeError("env: the unwrapped env must expose `problem` (a sreach_gym ReachEnv)")
        if method not in SHIELD_METHODS:
            raise ValueError(f"method: expected one of {SHIELD_METHODS}, got {method!r}")
        self.method = method
        if getattr(base, "obstacle_models", None) is not None:
            # StochasticObstaclesEnv: the obstacle shield (open-loop plans + avoidance rows)
            if method != "chance-open":
                raise ValueError("method: the obstacle env is shielded with method='chance-open' "
                                 "(open-loop plans with linearised avoidance rows)")
            from .shields import ObstacleShield

            self.shield = ObstacleShield(problem, base.obstacle_models, base.safe_separation, alpha=alpha,
                                         norm=norm, weights=weights, **shield_kwargs)
        else:
            self.shield = make_shield(problem, method, alpha=alpha, norm=norm, weights=weights, **shield_kwargs)
        self._obstacles = hasattr(self.shield, "set_obstacles")
        self.executed_action_in_info = bool(executed_action_in_info)
        self.keep_out_alpha = float(keep_out_alpha)
        self.keep_out_steps = int(keep_out_steps)
        if self._obstacles and not (0.0 < self.keep_out_alpha <= 1.0):
            raise ValueError(f"keep_out_alpha: expected a probability in (0, 1], got {keep_out_alpha!r}")
        if self._obstacles and self.keep_out_steps < 1:
            raise ValueError(f"keep_out_steps: expected a positive integer, got {keep_out_steps!r}")

    @property
    def problem(self):
        return self.env.unwrapped.problem

    def reset(self, *, seed: Optional[int] = None, options: Optional[dict] = None):
        obs, info = self.env.reset(seed=seed, options=options)
        base = self.env.unwrapped
        info = dict(info)
        if self._obstacles:
            self.shield.set_obstacles(base.obstacle_states)
        info.update(self.shield.reset(base.state))
        return obs, info

    def step(self, action: Any):
        base = self.env.unwrapped
        if self.shield.t is None:
            raise RuntimeError("step: call reset() before step()")
        if base.t != self.shield.t:
            raise RuntimeError(
                f"ShieldWrapper: the env is at t={base.t} but the shield at t={self.shield.t} "
                "(was the env stepped or reset behind the wrapper's back?)")
        u, sinfo = self.shield.filter(action)
        obs, reward, terminated, truncated, info = self.env.step(u)
        info = dict(info)
        info.update(sinfo)
        if self._obstacles:
            self.shield.set_obstacles(base.obstacle_states)
        info.update(self.shield.observe(base.state))
        if not self.executed_action_in_info:
            info.pop("shield/executed_action", None)
        return obs, reward, terminated, truncated, info

    def render(self):
        """Render the env; on the obstacle env first attach the current keep-out polytopes
        (Alg. 4 outer sets of every obstacle for the next ``keep_out_steps`` steps, computed
        from the obstacles' current states — only when rendering, never on the step path)."""
        base = self.env.unwrapped
        if self._obstacles and getattr(base, "render_mode", None) is not None and base.t is not None:
            from .reach.occupancy import keep_out_sets

            steps = max(1, min(self.keep_out_steps, base.horizon - base.t))
            sets = keep_out_sets(base.rigid_body_obstacles(), self.keep_out_alpha, range(1, steps + 1),
                                 method="minkowski")
            base.set_keep_out_sets([s.outer for per_tau in sets.values() for s in per_tau])
        return self.env.render()


def executed_actions(infos, proposed) -> np.ndarray:
    """Executed actions of a VecEnv step: ``infos[i]["shield/executed_action"]`` or the proposal."""
    out = np.array(proposed, dtype=float, copy=True)
    for i, inf in enumerate(infos):
        if "shield/executed_action" in inf:
            out[i] = inf["shield/executed_action"]
    return out


def ExecutedActionCallback(*args, **kwargs):
    """SB3 callback: store the shield's executed action in the replay buffer.

    SB3's off-policy ``collect_rollouts`` calls the callback after ``env.step`` and before
    ``_store_transition(replay_buffer, buffer_actions, ...)``; this callback overwrites
    ``buffer_actions`` in place with the executed actions (scaled with
    ``policy.scale_action`` when the policy squashes its output, as SAC/TD3 do).
    """
    from stable_baselines3.common.callbacks import BaseCallback

    class _ExecutedActionCallback(BaseCallback):
        def _on_step(self) -> bool:
            infos = self.locals.get("infos")
            buf = self.locals.get("buffer_actions")
            if infos is None or buf is None:
                return True
            exe = executed_actions(infos, buf)
            for i, inf in enumerate(infos):
                if "shield/executed_action" not in inf:
                    continue
                a = np.asarray(exe[i], dtype=float)
                pol = self.model.policy
                if getattr(pol, "squash_output", False):
                    a = pol.scale_action(a)
                buf[i] = np.asarray(a, dtype=buf.dtype).reshape(buf[i].shape)
            return True

    return _ExecutedActionCallback(*args, **kwargs)
