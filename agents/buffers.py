"""Learning from the action the shield executed: one replay buffer, the single mechanism.

An off-policy learner (SAC, TD3) learns Q(x, u) from stored transitions; behind a shield the
transition that really happened is (x, u_t, r, x') with u_t the *executed* input, not the
agent's proposal. :class:`ExecutedActionReplayBuffer` stores u_t. It is used through SB3's
supported ``replay_buffer_class`` argument (what :func:`agents.train` does for SAC behind a
shield) or installed into an existing model by :class:`agents.callbacks.ExecutedActionCallback`.
"""

from __future__ import annotations

from typing import Any, Dict, List, Mapping, Optional

import numpy as np
from stable_baselines3.common.buffers import ReplayBuffer

from .envs import EXECUTED_ACTION_KEY

__all__ = ["ExecutedActionReplayBuffer", "SHIELD_EXECUTED_KEY", "executed_action"]

#: Info key of :class:`safety_filters.ShieldWrapper` holding the executed input (env units).
SHIELD_EXECUTED_KEY = "shield/executed_action"


def executed_action(info: Mapping[str, Any]) -> Optional[np.ndarray]:
    """The executed action of one step, in the units of the agent's action space, or ``None``.

    ``info["agent/executed_action"]`` (:data:`agents.envs.EXECUTED_ACTION_KEY`, written by
    :class:`agents.envs.AgentActionWrapper` in the agent's units) when present; otherwise the
    shield's own ``info["shield/executed_action"]``, which is in the env's units — the agent's
    units when no wrapper rescales actions between the shield and the agent (a model trained
    directly on a ``ShieldWrapper``).
    """
    for key in (EXECUTED_ACTION_KEY, SHIELD_EXECUTED_KEY):
        value = info.get(key)
        if value is not None:
            return np.asarray(value, dtype=np.float64)
    return None


class ExecutedActionReplayBuffer(ReplayBuffer):
    """A ``ReplayBuffer`` that stores the action the environment executed.

    For every transition whose ``info`` names an executed action (:func:`executed_action`),
    the stored action is that one, scaled to [−1, 1] exactly as SB3's off-policy algorithms
    scale the actions they store (``policy.scale_action``: 2 (u − low) / (high − low) − 1).
    Transitions without one are stored unchanged. Use as
    ``SAC(..., replay_buffer_class=ExecutedActionReplayBuffer)``, or convert a model's
    existing buffer with :meth:`from_buffer`.

    Attributes
    ----------
    n_replaced : int
        How many stored actions differed from the proposal by more than 1e-6.
    """

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._init_scaling()

    def _init_scaling(self) -> None:
        self.n_replaced = 0
        low = np.asarray(self.action_space.low, dtype=np.float64)
        high = np.asarray(self.action_space.high, dtype=np.float64)
        self._low, self._span = low, np.where(high > low, high - low, 1.0)

    @classmethod
    def from_buffer(cls, buffer: ReplayBuffer) -> "ExecutedActionReplayBuffer":
        """The same buffer (its arrays shared, its contents kept) storing executed actions.

        Raises
        ------
        TypeError
            When ``buffer`` is not a plain ``ReplayBuffer`` (dict, n-step and HER buffers
            store transitions differently).
        """
        if isinstance(buffer, cls):
            return buffer
        if type(buffer) is not ReplayBuffer:
            raise TypeError(f"buffer: expected a stable_baselines3 ReplayBuffer, got {type(buffer).__name__}")
        new = cls.__new__(cls)
        new.__dict__.update(buffer.__dict__)
        new._init_scaling()
        return new

    def _scale(self, a: np.ndarray) -> np.ndarray:
        return 2.0 * (np.asarray(a, dtype=np.float64) - self._low) / self._span - 1.0

    def add(self, obs, next_obs, action, reward, done, infos: List[Dict[str, Any]]) -> None:
        action = np.array(action, dtype=np.float32, copy=True)
        for i, info in enumerate(infos):
            executed = executed_action(info)
            if executed is None:
                continue
            scaled = self._scale(executed).reshape(action[i].shape).astype(np.float32)
            if np.max(np.abs(scaled - action[i])) > 1e-6:
                self.n_replaced += 1
            action[i] = scaled
        super().add(obs, next_obs, action, reward, done, infos)
