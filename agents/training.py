"""Train SB3 agents (PPO, SAC, PPO-Lagrangian) with or without a shield.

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

Shield-aware training
    ``intervention_penalty=λ`` / ``intervention_cost=c`` (behind a shield) make the learner pay
    for the shield's overrides: the reward it learns from is r − λ·d − c·1[intervened], with d
    the normalised distance between its (box-clipped) proposal and the executed input
    (:class:`agents.penalties.InterventionPenalty`). The Monitor, the learning curves and
    ``rollout/ep_rew_mean`` keep the env's own return; the penalty paid is logged as
    ``shield/penalty_per_step`` and ``safety/episode_penalty``.

The unshielded alternative
    ``algo="ppo-lagrangian"``: PPO on r − λ c with λ updated by dual ascent on the episode cost
    against ``cost_limit`` (default 1 − ShieldWrapper's alpha), :mod:`agents.lagrangian`; logged
    as ``lagrangian/lambda``. Unshielded unless ``shield`` is given. The model is a plain PPO.

Observations are normalised with SB3's ``VecNormalize`` (the CWH observation bounds are
wide); the statistics are saved next to the model and picked up again by :func:`load_model`
and by :func:`agents.evaluation.evaluate_certified_safety`.

A run folder (``log_dir``) holds ``model.zip`` (the model alone: callbacks and training
metrics are not pickled into it), ``vecnormalize.pkl``, ``run.json`` (env id and kwargs,
the shield's full settings, algorithm, seed, device: everything ``sreach-evaluate --policy
RUN_DIR`` needs to evaluate it as trained; and what came out: ``outcome`` (the last 100
training episodes, :func:`training_outcome`), ``wall_s``, the package ``version``,
``git_commit`` / ``git_dirty`` when the code is a git checkout, a UTC ``timestamp``, and the
training-time safety of *all* training episodes, :func:`training_safety`),
``progress.csv`` and TensorBoard event files (``tensorboard --logdir RUN_DIR``),
``episodes.csv`` and the Monitor files.

Training-time safety
    Every training run counts the training episodes that left the tube (``info["violated"]`` at
    their end, or in cost mode ``episode_cost > 0``: :func:`episode_violated`), from the same
    per-episode records as the learning curves (``ShieldMetricsCallback.episodes``):
    ``training_episodes``, ``training_violations``, ``training_violation_rate`` in ``run.json``,
    ``safety/training_violation_rate`` in TensorBoard. Behind a certified shield this rate stays
    within the mean reset budget (1 − α with ``reset_budget="alpha"``) up to sampling error;
    :func:`training_safety` flags a run where it does not (``training_guarantee_violated``, a
    :class:`~agents.evaluation.GuaranteeViolationWarning`).

Devices: ``device="auto"`` (default) trains on the GPU when torch sees one, else on the CPU;
an explicit ``"cuda"`` without CUDA raises a ``ValueError`` saying so.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import pickle
import sys
import time
from typing import TYPE_CHECKING, Any, Dict, Iterator, List, Optional, Sequence, Union

from sreach_gym.envs.base import check_nonnegative

from .envs import EnvSource, ShieldSpec, build_env, env_label, make_env, shield_label, shield_settings

if TYPE_CHECKING:  # torch and stable-baselines3 are imported where they are used (~2-5 s)
    import torch
    from stable_baselines3.common.base_class import BaseAlgorithm
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.logger import KVWriter
    from stable_baselines3.common.vec_env import VecNormalize

__all__ = [
    "ALGOS",
    "ALGO_NAMES",
    "ALGO_LABELS",
    "algo_class",
    "ExecutedActionReplayBuffer",
    "train",
    "load_model",
    "read_run",
    "save_run",
    "training_outcome",
    "training_safety",
    "episode_violated",
    "TRAINING_CHECK_LEVEL",
    "provenance",
    "resolve_device",
    "torch_threads",
    "MODEL_FILE",
    "VECNORM_FILE",
    "RUN_FILE",
]

#: Supported algorithms (name → the name of the SB3 class of the saved model;
#: :func:`algo_class` imports it, ``ALGOS`` is the name → class dict).
ALGO_NAMES = {"ppo": "PPO", "sac": "SAC", "ppo-lagrangian": "PPO"}
#: How tables and plots name a model trained with each algorithm.
ALGO_LABELS = {"ppo": "PPO", "sac": "SAC", "ppo-lagrangian": "PPO-Lagrangian"}
#: Dual learning rate of PPO-Lagrangian's λ (per rollout) unless ``lambda_lr`` is given.
DEFAULT_LAMBDA_LR = 1.0

MODEL_FILE = "model.zip"
VECNORM_FILE = "vecnormalize.pkl"
RUN_FILE = "run.json"
#: Version of the ``run.json`` layout written by :func:`train` (3: ``outcome``, ``wall_s``,
#: ``version``, ``git_commit``, ``git_dirty``, ``timestamp`` and PPO-Lagrangian's
#: ``lambda_history`` added; 4: ``disturbance``, ``risk_model``; 5: ``observation``, ``observation_model``
#: (the env's measurement model: C, the noise's and the prior's standard deviations; None when exact);
#: 6: the training-time safety of all training episodes (:func:`training_safety`): ``training_episodes``,
#: ``training_violations`` (episodes that left the tube / had a cost), ``training_violation_rate``,
#: ``training_violation_budget`` (mean 1 − reset certificate; None unshielded),
#: ``training_violation_lower`` (one-sided Clopper–Pearson lower bound of the rate at level
#: ``training_check_level``), ``training_guarantee_violated`` (lower bound > budget; None unshielded));
#: 7: the shield settings hold ``override`` (:func:`read_run` gives an older run's shield
#: ``override="closest"``, what it trained behind).
RUN_FORMAT = 7
#: One-sided level of the training-time check (:func:`training_safety`): a run behind a sound
#: shield is flagged with probability at most this.
TRAINING_CHECK_LEVEL = 1e-3
#: Training episodes averaged in ``run.json``'s ``outcome`` (SB3's ``stats_window_size``).
OUTCOME_WINDOW = 100
#: Attributes :func:`train` attaches to the model that ``model.zip`` must not carry.
_NOT_SAVED = ["shield_metrics", "lagrangian", "sreach_algo", "training_safety"]


def algo_class(algo: str) -> type:
    """The stable-baselines3 class of a model trained with ``algo`` (imports SB3)."""
    import stable_baselines3

    return getattr(stable_baselines3, ALGO_NAMES[algo])


def __getattr__(name: str) -> Any:
    """``ALGOS`` and ``ExecutedActionReplayBuffer``, imported on first use (they need SB3)."""
    if name == "ALGOS":
        return {algo: algo_class(algo) for algo in ALGO_NAMES}
    if name == "ExecutedActionReplayBuffer":
        from .buffers import ExecutedActionReplayBuffer

        return ExecutedActionReplayBuffer
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def resolve_device(device: Union[str, torch.device] = "auto") -> str:
    """The torch device for an SB3 model: ``"auto"`` → ``"cuda"`` when available, else ``"cpu"``.

    Raises
    ------
    ValueError
        For a CUDA device when torch sees no GPU (a CPU-only build or no visible device),
        or a string torch does not know as a device.
    TypeError
        When ``device`` is neither a string nor a ``torch.device``.
    """
    import torch

    if isinstance(device, torch.device):
        device = str(device)
    if not isinstance(device, str):
        raise TypeError(f"device: expected 'auto', 'cpu', 'cuda' or a torch.device, got {device!r}")
    if device.lower() == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    try:
        dev = torch.device(device)
    except RuntimeError as exc:
        raise ValueError(f"device: expected 'auto', 'cpu', 'cuda' or 'cuda:N', got {device!r}") from exc
    if dev.type == "cuda" and not torch.cuda.is_available():
        why = "this torch is a CPU-only build" if torch.version.cuda is None else "torch sees no CUDA device"
        raise ValueError(f"device: {device!r} requested but CUDA is not available ({why}); "
                         "use device='auto' (the GPU when present, else the CPU) or 'cpu'")
    return str(dev)


@contextlib.contextmanager
def torch_threads(n: Optional[int]) -> Iterator[None]:
    """Run the block with ``torch.set_num_threads(n)`` (``None``: leave torch alone).

    The policies here are small MLPs: on a loaded 2-core machine, torch's intra-op thread
    pool made SAC ~13x slower than one thread (measured: 300 SAC steps 55 s vs 4 s).
    """
    if n is None:
        yield
        return
    import torch

    old = torch.get_num_threads()
    torch.set_num_threads(int(n))
    try:
        yield
    finally:
        torch.set_num_threads(old)


def _default_kwargs(algo: str, total_timesteps: int, n_envs: int, shielded: bool, learn_executed_action: bool) -> Dict[str, Any]:
    if algo in ("ppo", "ppo-lagrangian"):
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
        from .buffers import ExecutedActionReplayBuffer

        kw["replay_buffer_class"] = ExecutedActionReplayBuffer
    return kw


def train(
    env_id: EnvSource,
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
    device: Union[str, torch.device] = "auto",
    tensorboard: bool = True,
    verbose: int = 0,
    intervention_penalty: float = 0.0,
    intervention_cost: float = 0.0,
    cost_limit: Optional[float] = None,
    lambda_lr: float = DEFAULT_LAMBDA_LR,
    lambda_init: float = 0.0,
    **algo_kwargs,
) -> BaseAlgorithm:
    """Train PPO, SAC or PPO-Lagrangian on ``env_id``, optionally behind a shield.

    Parameters
    ----------
    env_id : str, callable or gymnasium.Env
        A registered id, e.g. ``"sreach_gym/CwhRendezvous-v0"``, or an env factory / instance
        (:func:`agents.envs.build_env`; ``run.json`` then has ``env_id: null`` and names the
        env in ``env``, and the run is evaluated in Python, not by ``sreach-evaluate``).
    algo : {"ppo", "sac", "ppo-lagrangian"}
        ``"ppo-lagrangian"``: PPO on the Lagrangian reward r − λ c (:mod:`agents.lagrangian`).
    shield : None, str or dict
        ``None``: no shield; ``"chance-open"`` / ``"chance-affine"`` or a dict of
        :class:`safety_filters.ShieldWrapper` kwargs (see :func:`agents.envs.make_env`).
    total_timesteps, seed : int
        The budget; the seed of the envs (``seed + i``) and of the algorithm.
    log_dir : str, optional
        Where to write ``progress.csv`` and TensorBoard events (SB3 logger),
        ``episodes.csv`` (:class:`~agents.callbacks.ShieldMetricsCallback`), the Monitor
        files, and at the end ``model.zip``, ``vecnormalize.pkl`` and ``run.json``.
        ``None``: nothing is written (except TensorBoard events to ``tensorboard_log``).
    n_envs : int, optional
        Parallel env copies (default 4 for PPO and PPO-Lagrangian, 1 for SAC).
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
    progress_bar, verbose
        A tqdm bar over timesteps (:class:`~agents.callbacks.TqdmProgressCallback`); SB3's verbosity.
    torch_num_threads : int or None
        Torch intra-op threads while training (default 1, much faster for these small
        networks on a few shared cores; ``None`` leaves torch's setting alone).
    device : {"auto", "cpu", "cuda", "cuda:N"} or torch.device
        Where the networks live (:func:`resolve_device`; ``"auto"``: the GPU when torch sees
        one). An explicit CUDA device without CUDA raises ``ValueError``.
    tensorboard : bool
        Write TensorBoard events (default) to ``log_dir``, or to ``tensorboard_log`` when given
        (``False`` with a ``tensorboard_log`` is refused).
    intervention_penalty, intervention_cost : float
        λ ≥ 0 and c ≥ 0: learn from r − λ·d − c·1[intervened], d = ‖(u_prop − u_exec)/h‖₂/√m ∈
        [0, 2] between the box-clipped proposal and the executed input, h the input box's
        half-width (:class:`agents.penalties.InterventionPenalty`). Need a shield.
    cost_limit, lambda_lr, lambda_init : float
        PPO-Lagrangian: the allowed probability d of a violating episode (default 1 − the
        shield's alpha, 0.2 without one), the dual step η of λ ← max(0, λ + η (Ĵ_c − d)) per
        rollout, and λ's initial value ≥ 0.
    **algo_kwargs
        Passed to the algorithm's constructor, overriding the defaults (PPO: ``n_steps``
        sized to the budget, ``batch_size=64``; SAC: ``learning_starts`` ≤ 500).
        ``tensorboard_log=DIR`` is honoured (events go to DIR), not passed on.

    Returns
    -------
    BaseAlgorithm
        The trained model; ``model.get_vec_normalize_env()`` holds the observation
        statistics, ``model.shield_metrics`` the :class:`ShieldMetricsCallback` (its
        ``episodes`` are the learning curve); for PPO-Lagrangian ``model.lagrangian`` the
        :class:`~agents.lagrangian.LagrangeMultiplierCallback` (λ's ``history``).
    """
    from stable_baselines3.common.callbacks import BaseCallback, CallbackList
    from stable_baselines3.common.logger import Logger

    from .callbacks import ShieldMetricsCallback, TqdmProgressCallback

    t_start = time.perf_counter()
    algo, total_timesteps = _check_algo(algo), _check_timesteps(total_timesteps)
    settings = shield_settings(shield)
    lagrangian = _lagrangian_settings(algo, settings, cost_limit, lambda_lr, lambda_init)
    tb_dir = _tensorboard_dir(log_dir, algo_kwargs.pop("tensorboard_log", None), tensorboard)
    device = resolve_device(device)
    n_envs = int(n_envs if n_envs is not None else (1 if algo == "sac" else 4))
    extra = [] if callbacks is None else ([callbacks] if isinstance(callbacks, BaseCallback) else list(callbacks))
    env, dual = _training_env(env_id, settings, n_envs, seed, vec_env, log_dir, intervention_penalty,
                              intervention_cost, env_kwargs, lagrangian, normalize_obs, extra)
    kwargs = _default_kwargs(algo, total_timesteps, n_envs, settings is not None, learn_executed_action)
    kwargs.update(algo_kwargs)
    metrics = ShieldMetricsCallback(log_dir=log_dir)
    if progress_bar:
        extra.append(TqdmProgressCallback(total_timesteps, desc=f"{algo} / shield {shield_label(shield)}"))
    with torch_threads(torch_num_threads):  # the initial weights too, not only the updates
        model = algo_class(algo)("MlpPolicy", env, seed=seed, verbose=verbose, device=device, **kwargs)
        model.set_logger(Logger(log_dir, _output_formats(log_dir, tb_dir, verbose)))
        model.learn(total_timesteps=total_timesteps, callback=CallbackList([metrics] + extra))
    model.shield_metrics = metrics
    model.sreach_algo = algo
    model.training_safety = training_safety(metrics.episodes, warn=True,
                                            what=f"{algo} on {_env_name(env_id)} behind shield {shield_label(shield)}")
    if dual is not None:
        model.lagrangian = dual
        lagrangian.update(lambda_final=dual.lagrange_multiplier, updates=len(dual.history),
                          lambda_history=[[h["timesteps"], h["lambda"]] for h in dual.history])

    if log_dir is not None:
        from .evaluation import noise_models

        probe = build_env(env_id, **((env_kwargs or {}) if isinstance(env_id, str) else {}))
        law, risk_model, observation = noise_models(probe, settings)
        observation_detail = (probe.unwrapped.measurement_model.describe()
                              if getattr(probe.unwrapped, "measurement_model", None) is not None else None)
        probe.close()
        save_run(model, log_dir, dict(
            env_id=_recorded_env_id(env_id), env_kwargs=env_kwargs or {}, shield=settings, algo=algo, seed=seed,
            total_timesteps=total_timesteps, n_envs=n_envs, vec_env=vec_env, normalize_obs=normalize_obs,
            learn_executed_action=bool(learn_executed_action and algo == "sac" and settings is not None),
            intervention_penalty=float(intervention_penalty), intervention_cost=float(intervention_cost),
            lagrangian=lagrangian, torch_num_threads=torch_num_threads, device=device, algo_kwargs=algo_kwargs,
            training_actions="stochastic", tensorboard_log=tb_dir, disturbance=law, risk_model=risk_model,
            observation=observation, observation_model=observation_detail,
            env=env_id if isinstance(env_id, str) else env_label(build_env(env_id)),
            outcome=training_outcome(metrics.episodes), **model.training_safety,
            wall_s=round(time.perf_counter() - t_start, 2), **provenance()))
    return model


def _recorded_env_id(env: EnvSource) -> Optional[str]:
    """``run.json``'s ``env_id``: the registered id, or ``None`` for an env factory or instance
    (``env`` then names it, e.g. ``"CartEnv(my-cart)"``; ``sreach-evaluate --policy`` needs an id)."""
    return env if isinstance(env, str) else None


def training_outcome(episodes: Sequence[Dict[str, Any]], window: int = OUTCOME_WINDOW) -> Dict[str, Any]:
    """What training ended with: means over its last ``window`` episodes (sampled actions, as
    trained), rounded to 6 decimals, and the totals.

    Keys: ``episodes`` (all), ``window`` (averaged), ``timesteps`` (at the last episode),
    ``mean_return``, ``safety_rate``, ``success_rate``, ``mean_reset_certificate`` (1 − b_0,
    None unshielded), ``intervention_rate`` (None unshielded), ``mean_episode_penalty`` (None
    without an intervention penalty); means skip missing values.
    """
    from .evaluation import robust_mean

    tail = list(episodes[-int(window):])

    def mean(key: str) -> Optional[float]:
        vals = [float(e[key]) for e in tail if e.get(key) is not None and math.isfinite(float(e[key]))]
        return round(robust_mean(vals), 6) if vals else None

    return {"episodes": len(episodes), "window": len(tail),
            "timesteps": int(tail[-1]["timesteps"]) if tail else 0, "actions": "stochastic",
            "mean_return": mean("return"), "safety_rate": mean("episode_safe"), "success_rate": mean("is_success"),
            "mean_reset_certificate": mean("reset_certificate"), "intervention_rate": mean("intervention_rate"),
            "mean_episode_penalty": mean("episode_penalty")}


def episode_violated(episode: Dict[str, Any]) -> bool:
    """Whether a training episode's record (a :class:`~agents.callbacks.ShieldMetricsCallback`
    row) left the tube: ``episode_safe`` is 0 (the env's sticky ``info["violated"]`` at the
    episode's end: the tube, or an obstacle contact) or, in cost mode
    (``terminate_on_violation=False``: the episode goes on), its ``episode_cost`` is positive."""
    safe, cost = episode.get("episode_safe"), episode.get("episode_cost")
    unsafe = safe is not None and math.isfinite(float(safe)) and float(safe) < 0.5
    costly = cost is not None and math.isfinite(float(cost)) and float(cost) > 0.0
    return bool(unsafe or costly)


def training_safety(episodes: Sequence[Dict[str, Any]], *, level: float = TRAINING_CHECK_LEVEL, warn: bool = False,
                    what: str = "training") -> Dict[str, Any]:
    """Training-time safety: how many training episodes left the tube, against the shield's budget.

    Parameters
    ----------
    episodes : sequence of dict
        The per-episode training records (:class:`~agents.callbacks.ShieldMetricsCallback`'s
        ``episodes`` or the rows of ``episodes.csv``): ``episode_safe``, ``episode_cost``,
        ``reset_certificate`` (NaN / None unshielded).
    level : float
        One-sided level of the check (default :data:`TRAINING_CHECK_LEVEL` = 1e-3).
    warn : bool
        Emit a :class:`~agents.evaluation.GuaranteeViolationWarning` when the check fails.
    what : str
        How the warning names the run.

    Returns
    -------
    dict
        ``training_episodes`` (n, finished episodes), ``training_violations`` (k, episodes that
        left the tube, :func:`episode_violated`), ``training_violation_rate`` (k / n; None
        without episodes), ``training_violation_budget`` (the mean reset budget b̄ = mean of
        1 − reset certificate; None unshielded), ``training_violation_lower`` (the one-sided
        Clopper–Pearson lower bound of the violation probability at ``level``),
        ``training_check_level`` and ``training_guarantee_violated`` (lower bound > b̄; None
        when nothing was certified).

    Notes
    -----
    Why the check is valid although training episodes are not i.i.d. with one policy (the
    policy changes between episodes and depends on the earlier ones, and PPO's parallel envs
    interleave them): the shield certifies every episode i at its reset,
    P{episode i leaves the tube | everything before it, its start} ≤ b_0,i, *whatever the policy
    proposes* (the guarantee holds for any adapted proposal). Each start is a fresh draw from
    the env's start distribution, so this holds given the realised budgets too, and the violation
    count K is stochastically dominated by a sum of independent Bernoulli(b_0,i) (couple each
    episode's violation with a uniform draw against its conditional probability). By
    Hoeffding (1956) the tail of that Poisson-binomial sum above its mean is at most that of a
    Binomial(n, b̄) with the same mean, and the one-sided Clopper–Pearson lower bound of K / n
    at ``level`` exceeds b̄ only when P{Binomial(n, b̄) ≥ K} ≤ ``level``: a run behind a sound
    shield is flagged with probability at most ``level``. Only finished episodes count (those
    cut off by the end of the budget are left out). Training acts with sampled actions, so
    the rate is that of the learning, stochastic policy, not of the final deterministic one;
    without a shield there is no budget and nothing is checked.
    """
    from sreach_gym.models import binomial_interval

    n = len(episodes)
    k = int(sum(episode_violated(e) for e in episodes))
    budgets = [1.0 - float(e["reset_certificate"]) for e in episodes
               if e.get("reset_certificate") is not None and math.isfinite(float(e["reset_certificate"]))]
    budget = None
    if budgets:
        from .evaluation import robust_mean

        budget = robust_mean(budgets)
    lower = binomial_interval(k, n, 1.0 - 2.0 * float(level), method="clopper-pearson")[0] if n else None
    violated = None if budget is None or lower is None else bool(lower > budget)
    out = {"training_episodes": n, "training_violations": k, "training_violation_rate": k / n if n else None,
           "training_violation_budget": budget, "training_violation_lower": lower,
           "training_check_level": float(level), "training_guarantee_violated": violated}
    if violated and warn:
        import warnings

        from .evaluation import GuaranteeViolationWarning

        warnings.warn(f"TRAINING GUARANTEE VIOLATED: {what}: {k}/{n} training episodes left the tube "
                      f"(rate {k / n:.4f}, one-sided {1 - level:.1%} Clopper-Pearson lower bound {lower:.4f}) "
                      f"against a mean reset budget of {budget:.4f}", GuaranteeViolationWarning, stacklevel=3)
    return out


def _env_name(env: EnvSource) -> str:
    """How a warning names ``env``: the id, else the factory's or instance's repr."""
    return env if isinstance(env, str) else repr(env)


def provenance() -> Dict[str, Any]:
    """Which code made a run: ``version`` (the package), ``git_commit`` and ``git_dirty`` of the
    checkout holding this module (``None`` outside a git checkout or without git: never an
    error), ``timestamp`` (UTC, ISO 8601)."""
    import datetime
    import subprocess

    from . import __version__

    here = os.path.dirname(os.path.abspath(__file__))
    commit = dirty = None
    try:
        commit = subprocess.run(["git", "-C", here, "rev-parse", "HEAD"], capture_output=True, text=True,
                                timeout=10, check=True).stdout.strip() or None
        status = subprocess.run(["git", "-C", here, "status", "--porcelain", "--untracked-files=no"],
                                capture_output=True, text=True, timeout=10, check=True).stdout
        dirty = bool(status.strip())
    except (OSError, subprocess.SubprocessError):
        pass
    return {"version": __version__, "git_commit": commit, "git_dirty": dirty,
            "timestamp": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}


def _check_algo(algo) -> str:
    if not isinstance(algo, str) or algo.lower() not in ALGO_NAMES:
        raise ValueError(f"algo: expected one of {sorted(ALGO_NAMES)}, got {algo!r}")
    return algo.lower()


def _check_timesteps(total_timesteps) -> int:
    n = int(total_timesteps)
    if n < 1:
        raise ValueError(f"total_timesteps: expected a positive integer, got {total_timesteps}")
    return n


def _training_env(env_id, settings, n_envs, seed, vec_env, log_dir, intervention_penalty, intervention_cost,
                  env_kwargs, lagrangian: Optional[Dict[str, Any]], normalize_obs: bool,
                  callbacks: List[BaseCallback]):
    """``(env, dual)``: the training VecEnv (:func:`make_env`; for PPO-Lagrangian under
    :class:`LagrangianCostWrapper`, its :class:`LagrangeMultiplierCallback` ``dual`` put first
    in ``callbacks``, else ``dual = None``), observation-normalised when asked."""
    from stable_baselines3.common.vec_env import VecNormalize

    from .lagrangian import LagrangeMultiplierCallback, LagrangianCostWrapper

    env = make_env(env_id, shield=settings, n_envs=n_envs, seed=seed, vec_env=vec_env, monitor_dir=log_dir,
                   intervention_penalty=intervention_penalty, intervention_cost=intervention_cost,
                   **(env_kwargs or {}))
    dual = None
    if lagrangian is not None:
        env = LagrangianCostWrapper(env, lagrangian["lambda_init"])
        dual = LagrangeMultiplierCallback(lagrangian["cost_limit"], lagrangian["lambda_lr"], wrapper=env)
        callbacks.insert(0, dual)
    if normalize_obs:
        env = VecNormalize(env, norm_obs=True, norm_reward=False)
    return env, dual


def _lagrangian_settings(algo: str, shield: Optional[Dict[str, Any]], cost_limit: Optional[float],
                         lambda_lr: float, lambda_init: float) -> Optional[Dict[str, Any]]:
    """PPO-Lagrangian's settings (``None`` for the other algorithms, which refuse a ``cost_limit``)."""
    if algo != "ppo-lagrangian":
        if cost_limit is not None:
            raise ValueError(f"cost_limit: only used with algo='ppo-lagrangian', got algo={algo!r}")
        return None
    from .lagrangian import episode_cost_limit

    d = episode_cost_limit(cost_limit, None if shield is None else shield.get("alpha"))
    return {"cost_limit": d, "lambda_lr": check_nonnegative(lambda_lr, "lambda_lr"),
            "lambda_init": check_nonnegative(lambda_init, "lambda_init")}


def save_run(model: BaseAlgorithm, log_dir: str, run: Dict[str, Any]) -> None:
    """Write ``model.zip`` (the model alone), ``vecnormalize.pkl`` and ``run.json`` to ``log_dir``."""
    os.makedirs(log_dir, exist_ok=True)
    model.save(os.path.join(log_dir, MODEL_FILE), exclude=_NOT_SAVED)
    vn = model.get_vec_normalize_env()
    if vn is not None:
        vn.save(os.path.join(log_dir, VECNORM_FILE))
    with open(os.path.join(log_dir, RUN_FILE), "w") as f:
        json.dump(dict({"format": RUN_FORMAT}, **run), f, indent=2, default=str)


def _tensorboard_dir(log_dir: Optional[str], tensorboard_log: Optional[str], tensorboard: bool) -> Optional[str]:
    """Where TensorBoard events go: ``tensorboard_log`` if given, else ``log_dir``."""
    if tensorboard_log is not None and not tensorboard:
        raise ValueError("tensorboard_log: given together with tensorboard=False; drop one of them")
    if not tensorboard:
        return None
    from .callbacks import tensorboard_available

    if not tensorboard_available():
        raise ImportError("tensorboard: the tensorboard package is needed for TensorBoard logs "
                          "(pip install tensorboard), or pass tensorboard=False")
    return tensorboard_log if tensorboard_log is not None else log_dir


def _output_formats(log_dir: Optional[str], tb_dir: Optional[str], verbose: int) -> List[KVWriter]:
    """SB3 logger outputs: stdout when verbose, ``progress.csv`` in ``log_dir``, TensorBoard."""
    from stable_baselines3.common.logger import HumanOutputFormat, make_output_format

    formats: List[KVWriter] = [HumanOutputFormat(sys.stdout)] if verbose else []
    if log_dir is not None:
        os.makedirs(log_dir, exist_ok=True)
        formats.append(make_output_format("csv", log_dir))
    if tb_dir is not None:
        os.makedirs(tb_dir, exist_ok=True)
        formats.append(make_output_format("tensorboard", tb_dir))
    return formats


def read_run(path: str) -> Dict[str, Any]:
    """The ``run.json`` of a run folder (or of the folder holding a ``model.zip``); ``{}`` if none.
    A run written before format 7 gets ``override="closest"`` in its shield settings (the shield
    it trained behind; the default changed to ``"keep-slack"`` then)."""
    folder = path if os.path.isdir(path) else os.path.dirname(os.path.abspath(path))
    run_path = os.path.join(folder, RUN_FILE)
    if not os.path.exists(run_path):
        return {}
    with open(run_path) as f:
        run = json.load(f)
    shield = run.get("shield")
    if isinstance(shield, dict) and "override" not in shield and run.get("format", RUN_FORMAT) < 7:
        # trained before the override option existed: behind the closest-admissible override
        run["shield"] = dict(shield, override="closest")
    return run


def _load_vecnormalize(path: str, venv, env_id: str) -> VecNormalize:
    """``VecNormalize.load`` (frozen statistics) with a clear error when ``venv`` does not fit."""
    with open(path, "rb") as f:
        vn = pickle.load(f)  # a VecNormalize (unpickling imports stable-baselines3)
    want, got = vn.observation_space.shape, venv.observation_space.shape
    if want != got:
        venv.close()
        raise ValueError(f"env_id: the model expects observations of shape {want}, but {env_id} gives {got}; "
                         "load it with the env it was trained on")
    vn.set_venv(venv)
    vn.training = False
    return vn


def load_model(path: str, env_id: Optional[str] = None, *, device: Union[str, torch.device] = "auto",
               **env_kwargs) -> BaseAlgorithm:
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
    device : {"auto", "cpu", "cuda", ...}
        Where to load the networks (:func:`resolve_device`).
    **env_kwargs
        ``gym.make`` kwargs for that env (default: those in ``run.json`` when ``env_id`` is the
        run's env).
    """
    folder = path if os.path.isdir(path) else os.path.dirname(os.path.abspath(path))
    model_path = os.path.join(path, MODEL_FILE) if os.path.isdir(path) else path
    if not os.path.exists(model_path):
        raise FileNotFoundError(f"path: no model at {model_path}")
    device = resolve_device(device)
    run = read_run(path)
    vn = None
    vn_path = os.path.join(folder, VECNORM_FILE)
    if os.path.exists(vn_path):
        env_id = env_id or run.get("env_id")
        if env_id is None:
            raise ValueError(f"env_id: needed to restore {vn_path} (no {RUN_FILE} next to the model)")
        # the run's env kwargs go with the run's env only
        kw = env_kwargs or (run.get("env_kwargs", {}) if env_id == run.get("env_id") else {})
        vn = _load_vecnormalize(vn_path, make_env(env_id, shield=None, n_envs=1, seed=0, **kw), env_id)
    if run.get("algo") in ALGO_NAMES:
        model = algo_class(run["algo"]).load(model_path, env=vn, device=device)
        model.sreach_algo = run["algo"]  # how rows and plots name it (PPO-Lagrangian is a PPO)
        return model
    try:
        return algo_class("ppo").load(model_path, env=vn, device=device)
    except (ValueError, KeyError, RuntimeError, AssertionError):
        return algo_class("sac").load(model_path, env=vn, device=device)
