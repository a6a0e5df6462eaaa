"""Registration of the environments (runs on ``import sreach_gym``).

Entry points are strings, so registering imports nothing heavy and ``sreach_gym`` never
imports the certifier layer. ``max_episode_steps`` equals each env's default horizon N; the
envs themselves terminate at t = N, so with a longer ``horizon`` pass
``max_episode_steps=horizon`` to ``gym.make`` as well: the ``TimeLimit`` wrapper is added by
``gym.make`` outside the env, which cannot see it (the unwrapped env's spec has no
``max_episode_steps``), so a longer horizon without it is silently cut at the default N.
"""

from __future__ import annotations

import gymnasium as gym

__all__ = ["ENV_IDS", "register_envs"]

#: id -> (entry point, max_episode_steps)
_SPECS = {
    "sreach_gym/CwhRendezvous-v0": ("sreach_gym.envs.cwh:CwhRendezvousEnv", 5),
    "sreach_gym/Anesthesia-v0": ("sreach_gym.envs.anesthesia:AnesthesiaEnv", 5),
    "sreach_gym/DubinsTube-v0": ("sreach_gym.envs.dubins:DubinsTubeEnv", 50),
    "sreach_gym/ChainOfIntegrators-v0": ("sreach_gym.envs.integrator:ChainOfIntegratorsEnv", 5),
    "sreach_gym/StochasticObstacles-v0": ("sreach_gym.envs.obstacles:StochasticObstaclesEnv", 60),
}

#: The registered ids, in a stable order.
ENV_IDS = tuple(_SPECS)


def register_envs() -> None:
    """Register every id with Gymnasium (idempotent: ids already registered are skipped)."""
    for env_id, (entry_point, steps) in _SPECS.items():
        if env_id in gym.registry:
            continue
        gym.register(id=env_id, entry_point=entry_point, max_episode_steps=steps)


register_envs()
