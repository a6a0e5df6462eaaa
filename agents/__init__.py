"""The learner: stable-baselines3 training with and without a shield, and the evaluation of
certified safety rates.

>>> from agents import make_env, train, evaluate_certified_safety
>>> model = train("sreach_gym/CwhRendezvous-v0", algo="ppo", shield="chance-open", total_timesteps=5000)
>>> row = evaluate_certified_safety("sreach_gym/CwhRendezvous-v0", model, shield="chance-open")
>>> row.safety_rate, (row.safety_ci_low, row.safety_ci_high), row.certificate_mean, row.guarantee_violated

- :mod:`agents.envs` — :func:`make_env` (vectorised, Monitor with safety statistics)
- :mod:`agents.callbacks` — :class:`ShieldMetricsCallback` (CSV always, TensorBoard if installed)
- :mod:`agents.training` — :func:`train`, :func:`load_model`, :class:`ExecutedActionReplayBuffer`
- :mod:`agents.evaluation` — :func:`evaluate_certified_safety`, :class:`SafetyRow`
"""

from .envs import EPISODE_INFO_KEYS, EXECUTED_ACTION_KEY, AgentActionWrapper, EpisodeStats, make_env, make_single_env
from .callbacks import ShieldMetricsCallback
from .training import ExecutedActionReplayBuffer, load_model, train
from .evaluation import (
    ROW_FIELDS,
    EpisodeRecord,
    GuaranteeViolationWarning,
    SafetyRow,
    evaluate_certified_safety,
    guarantee_check,
    summarize_episodes,
)

__all__ = [
    "make_env",
    "make_single_env",
    "EpisodeStats",
    "AgentActionWrapper",
    "EPISODE_INFO_KEYS",
    "EXECUTED_ACTION_KEY",
    "ShieldMetricsCallback",
    "train",
    "load_model",
    "ExecutedActionReplayBuffer",
    "evaluate_certified_safety",
    "summarize_episodes",
    "guarantee_check",
    "SafetyRow",
    "EpisodeRecord",
    "GuaranteeViolationWarning",
    "ROW_FIELDS",
]
