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
- :mod:`agents.sweep` — :func:`run_sweep` (every env × algorithm × shield × seed, trained and
  evaluated serially or on Ray, resumable; ``summary.json`` / ``summary.md`` with across-seed
  Student-t intervals and plots), :class:`SweepConfig`, :func:`sweep_grid`, :func:`summarize_sweep`
"""

__version__ = "0.1.0"

import importlib
from typing import Any, Dict, List

#: Public name → the submodule defining it. Nothing is imported until a name is used
#: (module-level ``__getattr__``, PEP 562): ``from agents import read_run`` or
#: ``evaluate_certified_safety`` with a random or certified policy never loads torch or
#: stable-baselines3 (a few seconds); ``train``, ``load_model`` and the SB3 callbacks do.
_LAZY: Dict[str, str] = {
    "make_env": "envs", "make_single_env": "envs", "EpisodeStats": "envs", "AgentActionWrapper": "envs",
    "EPISODE_INFO_KEYS": "envs", "EXECUTED_ACTION_KEY": "envs",
    "ShieldMetricsCallback": "callbacks", "ExecutedActionCallback": "callbacks",
    "train": "training", "load_model": "training", "read_run": "training", "resolve_device": "training",
    "training_safety": "training",
    # the function is run_sweep: ``agents.sweep`` is the submodule
    "run_sweep": "sweep", "SweepConfig": "sweep", "sweep_grid": "sweep", "summarize_sweep": "sweep",
    "record_video": "video",
    "ExecutedActionReplayBuffer": "buffers",
    "InterventionPenalty": "penalties",
    "LagrangianCostWrapper": "lagrangian", "LagrangeMultiplierCallback": "lagrangian",
    "evaluate_certified_safety": "evaluation", "summarize_episodes": "evaluation", "guarantee_check": "evaluation",
    "SafetyRow": "evaluation", "EpisodeRecord": "evaluation", "GuaranteeViolationWarning": "evaluation",
    "ROW_FIELDS": "evaluation",
}


def __getattr__(name: str) -> Any:
    """Import a public name's submodule on first use (and cache the name here)."""
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module 'agents' has no attribute {name!r}")
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__() -> List[str]:
    return sorted(set(globals()) | set(_LAZY))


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
    "training_safety",
    "run_sweep",
    "SweepConfig",
    "sweep_grid",
    "summarize_sweep",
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
