"""Train SB3 agents (PPO, SAC) with or without a shield.

Which action does the learner learn from?
    The shield is part of the environment as seen from the agent: the agent proposes u_rl,
    the shield executes u_t. **PPO** (on-policy) must learn from what it *sampled* — its
    policy gradient uses log π(u_rl | x) — so it keeps SB3's default (the rollout buffer
    stores the proposal); the shield then acts like environment dynamics. **SAC**
    (off-policy) learns Q(x, u) from stored transitions, and the transition that really
    happened is (x, u_t, r, x'), so by default behind a shield it stores the *executed*
    action: :class:`ExecutedActionReplayBuffer` (used as ``replay_buffer_class``) replaces
    each stored action with ``info["agent/executed_action"]``, which
    :class:`agents.envs.AgentActionWrapper` fills from the shield's
    ``info["shield/executed_action"]`` mapped into the agent's action units. Pass
    ``learn_executed_action=False`` to train SAC on proposals instead.

Observations are normalised with SB3's ``VecNormalize`` (the CWH observation bounds are
wide); the statistics are saved next to the model and picked up again by :func:`load_model`
and by :func:`agents.evaluation.evaluate_certified_safety`.
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
from typing import Any, Dict, Iterator, List, Optional, Sequence, Union

import numpy as np
import torch
from stable_baselines3 import PPO, SAC
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback, CallbackList
from stable_baselines3.common.logger import HumanOutputFormat, Logger, make_output_format
from stable_baselines3.common.vec_env import VecNormalize

from .callbacks import ShieldMetricsCallback, TqdmProgressCallback, tensorboard_available
from .envs import EXECUTED_ACTION_KEY, ShieldSpec, make_env, resolve_shield, shield_label

__all__ = [
    "ALGOS",
    "ExecutedActionReplayBuffer",
    "train",
    "load_model",
    "torch_threads",
    "MODEL_FILE",
    "VECNORM_FILE",
    "RUN_FILE",
]

#: Supported algorithms.
ALGOS = {"ppo": PPO, "sac": SAC}

MODEL_FILE = "model.zip"
VECNORM_FILE = "vecnormalize.pkl"
RUN_FILE = "run.json"


@contextlib.contextmanager
def torch_threads(n: Optional[int]) -> Iterator[None]:
    """Run the block with ``torch.set_num_threads(n)`` (``None``: leave torch alone).

    The policies here are small MLPs: on a loaded 2-core machine, torch's intra-op thread
    pool made SAC ~13x slower than one thread (measured: 300 SAC steps 55 s vs 4 s).
    """
    if n is None:
        yield
        return
    old = torch.get_num_threads()
    torch.set_num_threads(int(n))
    try:
        yield
    finally:
        torch.set_num_threads(old)


class ExecutedActionReplayBuffer(ReplayBuffer):
    """A ``ReplayBuffer`` that stores the action the environment executed.

    For every transition whose ``info`` has ``"agent/executed_action"``
    (:data:`agents.envs.EXECUTED_ACTION_KEY`, in the units of the agent's action space),
    the stored action is that one, scaled to [−1, 1] exactly as SB3's off-policy algorithms
    scale the actions they store (``policy.scale_action``). Transitions without the key are
    stored unchanged. Use as ``SAC(..., replay_buffer_class=ExecutedActionReplayBuffer)``.

    Attributes
    ----------
    n_replaced : int
        How many stored actions differed from the proposal by more than 1e-6.
    """

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.n_replaced = 0
        low = np.asarray(self.action_space.low, dtype=np.float64)
        high = np.asarray(self.action_space.high, dtype=np.float64)
        self._low, self._span = low, np.where(high > low, high - low, 1.0)

    def _scale(self, a: np.ndarray) -> np.ndarray:
        return 2.0 * (np.asarray(a, dtype=np.float64) - self._low) / self._span - 1.0

    def add(self, obs, next_obs, action, reward, done, infos: List[Dict[str, Any]]) -> None:
        action = np.array(action, dtype=np.float32, copy=True)
        for i, info in enumerate(infos):
            executed = info.get(EXECUTED_ACTION_KEY)
            if executed is None:
                continue
            scaled = self._scale(executed).reshape(action[i].shape).astype(np.float32)
            if np.max(np.abs(scaled - action[i])) > 1e-6:
                self.n_replaced += 1
            action[i] = scaled
        super().add(obs, next_obs, action, reward, done, infos)


def _default_kwargs(algo: str, total_timesteps: int, n_envs: int, shielded: bool, learn_executed_action: bool) -> Dict[str, Any]:
    if algo == "ppo":
        n_steps = int(min(256, max(16, 16 * (total_timesteps // (64 * n_envs)))))
        rollout = n_steps * n_envs
        batch = max(b for b in range(1, min(64, rollout) + 1) if rollout % b == 0)
        return {
            "n_steps": n_steps,
            "batch_size": batch,
            "n_epochs": 10,
            "gamma": 0.99,
            "ent_coef": 0.0,
            "learning_rate": 3e-4,
        }
    kw: Dict[str, Any] = {
        "learning_starts": int(min(500, max(10, total_timesteps // 10))),
        "batch_size": 64,
        "buffer_size": int(max(1000, min(1_000_000, total_timesteps))),
        "gamma": 0.99,
    }
    if shielded and learn_executed_action:
        kw["replay_buffer_class"] = ExecutedActionReplayBuffer
    return kw


def train(
    env_id: str,
    algo: str = "ppo",
    shield: ShieldSpec = None,
    total_timesteps: int = 20_000,
    seed: int = 0,
    log_dir: Optional[str] = None,
    *,
    n_envs: Optional[int] = None,
    vec_env: str = "dummy",
    normalize_obs: bool = True,
    learn_executed_action: bool = True,
    env_kwargs: Optional[Dict[str, Any]] = None,
    callbacks: Union[None, BaseCallback, Sequence[BaseCallback]] = None,
    progress_bar: bool = False,
    torch_num_threads: Optional[int] = 1,
    verbose: int = 0,
    **algo_kwargs,
) -> BaseAlgorithm:
    """Train PPO or SAC on ``env_id``, optionally behind a shield.

    Parameters
    ----------
    env_id : str
        A registered id, e.g. ``"sreach_gym/CwhRendezvous-v0"``.
    algo : {"ppo", "sac"}
    shield : None, str or dict
        ``None``: no shield; ``"chance-open"`` / ``"chance-affine"`` or a dict of
        :class:`safety_filters.ShieldWrapper` kwargs (see :func:`agents.envs.make_env`).
    total_timesteps : int
    seed : int
        Seeds the envs (``seed + i``) and the algorithm.
    log_dir : str, optional
        Where to write ``progress.csv`` (SB3 logger; plus TensorBoard events when tensorboard
        is installed), ``episodes.csv`` (:class:`~agents.callbacks.ShieldMetricsCallback`),
        the Monitor files, and at the end ``model.zip``, ``vecnormalize.pkl`` and
        ``run.json``. ``None``: nothing is written.
    n_envs : int, optional
        Parallel env copies (default 4 for PPO, 1 for SAC).
    vec_env : {"dummy", "subproc"}
    normalize_obs : bool
        Wrap the VecEnv in ``VecNormalize(norm_obs=True, norm_reward=False)``.
    learn_executed_action : bool
        For SAC behind a shield, store the executed action in the replay buffer (default;
        see the module docstring). Ignored for PPO.
    env_kwargs : dict, optional
        Passed to ``gym.make``.
    callbacks : BaseCallback or list, optional
        Extra callbacks, run after the built-in :class:`ShieldMetricsCallback`.
    progress_bar : bool
        Show a tqdm bar over timesteps (:class:`~agents.callbacks.TqdmProgressCallback`;
        SB3's own bar would also need ``rich``).
    torch_num_threads : int or None
        Torch intra-op threads while training (default 1, much faster for these small
        networks on a few shared cores; ``None`` leaves torch's setting alone).
    verbose : int
    **algo_kwargs
        Passed to the algorithm's constructor, overriding the defaults (PPO: ``n_steps``
        sized to the budget, ``batch_size=64``; SAC: ``learning_starts`` ≤ 500).

    Returns
    -------
    BaseAlgorithm
        The trained model; ``model.get_vec_normalize_env()`` holds the observation
        statistics, ``model.shield_metrics`` the :class:`ShieldMetricsCallback` (its
        ``episodes`` are the learning curve).
    """
    algo = algo.lower()
    if algo not in ALGOS:
        raise ValueError(f"algo: expected one of {sorted(ALGOS)}, got {algo!r}")
    total_timesteps = int(total_timesteps)
    if total_timesteps < 1:
        raise ValueError(f"total_timesteps: expected a positive integer, got {total_timesteps}")
    shielded = resolve_shield(shield) is not None
    n_envs = int(n_envs if n_envs is not None else (4 if algo == "ppo" else 1))
    env = make_env(env_id, shield=shield, n_envs=n_envs, seed=seed, vec_env=vec_env,
                   monitor_dir=log_dir, **(env_kwargs or {}))
    if normalize_obs:
        env = VecNormalize(env, norm_obs=True, norm_reward=False)

    kwargs = _default_kwargs(algo, total_timesteps, n_envs, shielded, learn_executed_action)
    kwargs.update(algo_kwargs)
    model = ALGOS[algo]("MlpPolicy", env, seed=seed, verbose=verbose, device="cpu", **kwargs)

    formats = [HumanOutputFormat(sys.stdout)] if verbose else []
    if log_dir is not None:
        os.makedirs(log_dir, exist_ok=True)
        formats.append(make_output_format("csv", log_dir))
        if tensorboard_available():
            formats.append(make_output_format("tensorboard", log_dir))
    model.set_logger(Logger(log_dir, formats))

    metrics = ShieldMetricsCallback(log_dir=log_dir)
    extra = [] if callbacks is None else ([callbacks] if isinstance(callbacks, BaseCallback) else list(callbacks))
    if progress_bar:
        extra.append(TqdmProgressCallback(total_timesteps, desc=f"{algo} / shield {shield_label(shield)}"))
    with torch_threads(torch_num_threads):
        model.learn(total_timesteps=total_timesteps, callback=CallbackList([metrics] + extra))
    model.shield_metrics = metrics

    if log_dir is not None:
        model.save(os.path.join(log_dir, MODEL_FILE))
        vn = model.get_vec_normalize_env()
        if vn is not None:
            vn.save(os.path.join(log_dir, VECNORM_FILE))
        run = {
            "env_id": env_id,
            "algo": algo,
            "shield": resolve_shield(shield),
            "total_timesteps": total_timesteps,
            "seed": seed,
            "n_envs": n_envs,
            "normalize_obs": normalize_obs,
            "learn_executed_action": bool(learn_executed_action and algo == "sac" and shielded),
            "env_kwargs": env_kwargs or {},
        }
        with open(os.path.join(log_dir, RUN_FILE), "w") as f:
            json.dump(run, f, indent=2, default=str)
    return model


def load_model(path: str, env_id: Optional[str] = None, **env_kwargs) -> BaseAlgorithm:
    """Load a model written by :func:`train` (a ``model.zip`` or the folder holding it).

    The algorithm is read from ``run.json`` next to the model (else tried as PPO, then SAC);
    when ``vecnormalize.pkl`` is there too, the model is attached to a ``VecNormalize``
    with those statistics (``training=False``), so ``model.get_vec_normalize_env()`` and
    :func:`agents.evaluation.evaluate_certified_safety` normalise observations as in
    training.

    Parameters
    ----------
    path : str
    env_id : str, optional
        Needed only when there is no ``run.json`` but there is a ``vecnormalize.pkl``.
    **env_kwargs
        ``gym.make`` kwargs for that env (default: those in ``run.json``).
    """
    folder = path if os.path.isdir(path) else os.path.dirname(os.path.abspath(path))
    model_path = os.path.join(path, MODEL_FILE) if os.path.isdir(path) else path
    run: Dict[str, Any] = {}
    if os.path.exists(os.path.join(folder, RUN_FILE)):
        with open(os.path.join(folder, RUN_FILE)) as f:
            run = json.load(f)
    vn = None
    vn_path = os.path.join(folder, VECNORM_FILE)
    if os.path.exists(vn_path):
        env_id = env_id or run.get("env_id")
        if env_id is None:
            raise ValueError(f"env_id: needed to restore {vn_path} (no {RUN_FILE} next to the model)")
        kw = env_kwargs or run.get("env_kwargs", {})
        vn = VecNormalize.load(vn_path, make_env(env_id, shield=None, n_envs=1, seed=0, **kw))
        vn.training = False
    if run.get("algo") in ALGOS:
        return ALGOS[run["algo"]].load(model_path, env=vn, device="cpu")
    try:
        return PPO.load(model_path, env=vn, device="cpu")
    except (ValueError, KeyError, RuntimeError, AssertionError):
        return SAC.load(model_path, env=vn, device="cpu")
