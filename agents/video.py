"""Video of a policy's episodes behind a shield, with Gymnasium's ``RecordVideo``.

>>> record_video("sreach_gym/CwhRendezvous-v0", "random", shield="chance-open", video_folder="out")
'out/shielded-episode-0.mp4'

``RecordVideo`` encodes with moviepy (a dependency of this package). The frames are the env's
``rgb_array`` renders (through :class:`safety_filters.ShieldWrapper`'s ``render``).
"""

from __future__ import annotations

import os
import warnings
from typing import Any

import gymnasium as gym

from .envs import ShieldSpec, resolve_shield, wrap_shield
from .rollout import PolicyActor, PolicyLike

__all__ = ["record_video"]


def record_video(
    env_id: str,
    policy: PolicyLike = "random",
    shield: ShieldSpec = None,
    video_folder: str = "videos",
    *,
    episodes: int = 3,
    seed: int = 0,
    name_prefix: str = "shielded",
    deterministic: bool = True,
    **env_kwargs: Any,
) -> str:
    """Record ``episodes`` consecutive seeded episodes into one MP4; returns its path.

    Parameters
    ----------
    env_id : str
    policy : SB3 model, callable, "certified" or "random"
        As in :func:`agents.evaluate_certified_safety` (episode i is reset with ``seed + i``).
    shield : None, str or dict
        See :func:`agents.envs.resolve_shield`.
    video_folder : str
    episodes : int
    seed : int
    name_prefix : str
        The file is ``<video_folder>/<name_prefix>-episode-0.mp4`` (RecordVideo's naming).
    deterministic : bool
        For SB3 models.
    **env_kwargs
        Passed to ``gym.make`` (``render_mode="rgb_array"`` is set here).
    """
    episodes = int(episodes)
    if episodes < 1:
        raise ValueError(f"episodes: expected a positive integer, got {episodes}")
    from gymnasium.wrappers import RecordVideo

    env = wrap_shield(gym.make(env_id, render_mode="rgb_array", **env_kwargs), resolve_shield(shield))
    actor = PolicyActor(policy, env.action_space, seed, deterministic, {}, batch=1)
    # one file for all episodes: a video_length beyond the run keeps recording across resets
    with warnings.catch_warnings():  # a folder holding other files (plots) is expected here
        warnings.filterwarnings("ignore", message=".*Overwriting existing videos")
        env = RecordVideo(env, video_folder, episode_trigger=lambda e: e == 0, video_length=10**9,
                          name_prefix=name_prefix, disable_logger=True)
    try:
        for ep in range(episodes):
            obs, _ = env.reset(seed=seed + ep)
            state, _ = actor.start(env, ep)
            done = False
            while not done:
                action = actor.act(obs[None], [env], [state])[0]
                obs, _, terminated, truncated, _ = env.step(action.astype(env.action_space.dtype))
                done = terminated or truncated
    finally:
        env.close()
    return os.path.join(video_folder, f"{name_prefix}-episode-0.mp4")
