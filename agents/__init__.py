"""The learner: stable-baselines3 training with and without a shield, and the evaluation of
certified safety rates.

>>> from agents import make_env, train, evaluate_certified_safety
>>> model = train("sreach_gym/CwhRendezvous-v0", algo="ppo", shield="chance-open", total_timesteps=5000)
>>> row = evaluate_certified_safety("sreach_gym/CwhRendezvous-v0", model, shield="chance-open")
>>> row.safety_rate, (row.safety_ci_low, row.safety_ci_high), row.certificate_mean, row.guarantee_violated

- :mod:`agents.envs` — :func:`make_env` (vectorised, Monitor with safety statistics)
- :mod:`agents.buffers` — :class:`ExecutedActionReplayBuffer` (SAC learns the executed action)
- :mod:`agents.callbacks` — :class:`ShieldMetricsCallback` (CSV and TensorBoard),
  :class:`ExecutedActionCallback`
- :mod:`agents.training` — :func:`train`, :func:`load_model`, :func:`read_run`, :func:`resolve_device`
- :mod:`agents.penalties` — :class:`InterventionPenalty` (shield-aware training: the reward
  pays for the shield's overrides)
- :mod:`agents.lagrangian` — PPO-Lagrangian's :class:`LagrangianCostWrapper` and
  :class:`LagrangeMultiplierCallback` (``train(..., algo="ppo-lagrangian")``)
- :mod:`agents.evaluation` — :func:`evaluate_certified_safety`, :class:`SafetyRow`
- :mod:`agents.rollout`, :mod:`agents.distributed` — the seeded episodes and where they run
  (serial, Ray, any Executor)
- :mod:`agents.video` — :func:`record_video` (an MP4 of shielded episodes)
"""

__version__ = "0.1.0"

from .envs import EPISODE_INFO_KEYS, EXECUTED_ACTION_KEY, AgentActionWrapper, EpisodeStats, make_env, make_single_env
from .buffers import ExecutedActionReplayBuffer
from .penalties import InterventionPenalty
from .lagrangian import LagrangeMultiplierCallback, LagrangianCostWrapper
from .callbacks import ExecutedActionCallback, ShieldMetricsCallback
from .training import load_model, read_run, resolve_device, train
from .video import record_video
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
    "__version__",
    "make_env",
    "make_single_env",
    "EpisodeStats",
    "AgentActionWrapper",
    "EPISODE_INFO_KEYS",
    "EXECUTED_ACTION_KEY",
    "ShieldMetricsCallback",
    "ExecutedActionCallback",
    "train",
    "load_model",
    "read_run",
    "resolve_device",
    "record_video",
    "ExecutedActionReplayBuffer",
    "InterventionPenalty",
    "LagrangianCostWrapper",
    "LagrangeMultiplierCallback",
    "evaluate_certified_safety",
    "summarize_episodes",
    "guarantee_check",
    "SafetyRow",
    "EpisodeRecord",
    "GuaranteeViolationWarning",
    "ROW_FIELDS",
]
