"""Seeded evaluation episodes stepped in lockstep: the unit of work of
:func:`agents.evaluation.evaluate_certified_safety`, whichever executor runs it.

An :class:`EpisodeJob` is picklable (env id and kwargs, shield kwargs, a
:class:`PolicyActor`, seeds), so a worker process, a Ray task or a Dask worker runs
:func:`run_episodes` on any subset of *streams* and returns the same :class:`EpisodeRecord`
for episode i as the serial run:

- the episodes are dealt to ``S = n_envs`` streams, stream s running episodes
  s, s + S, s + 2S, ... in that order on one env of its own. The shields and the certified
  controller re-solve warm-started LPs whose models are cached per env (per
  ``env.unwrapped.problem``), so an episode's numbers may depend on the episodes its env ran
  before (an LP with several optimal vertices); with a fixed stream they do not depend on
  which worker runs the stream or what else ran there;
- episode i is reset with ``seed + i``; the ``"random"`` policy draws from a generator seeded
  with ``(seed, i)``; the ``"certified"`` policy plans from episode i's own x0;
- an SB3 policy is always called on a batch of exactly ``n_envs`` rows (inactive rows are
  zero padding). A torch MLP's output for one row depends on the batch *shape* (the BLAS
  kernel chosen) but not on the other rows' contents or the row's position, so padding to a
  fixed shape makes each episode's actions independent of which streams share its batch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from .envs import make_single_env

__all__ = ["EpisodeRecord", "PolicyActor", "EpisodeJob", "run_streams", "policy_label", "is_sb3_model"]

PolicyLike = Union[str, Callable[[np.ndarray], Any], Any]


@dataclass
class EpisodeRecord:
    """What one evaluation episode contributes to a :class:`~agents.evaluation.SafetyRow`."""

    safe: bool
    success: bool
    ret: float
    length: int
    cost: float
    certificate: float = float("nan")  # reset certificate (NaN: none claimed)
    certified: Optional[bool] = None  # start certified at the shield's alpha level
    interventions: int = 0
    shield_ms_sum: float = 0.0
    shield_ms_n: int = 0
    trajectory: Optional[np.ndarray] = field(default=None, repr=False)


def is_sb3_model(policy) -> bool:
    """Whether ``policy`` looks like a stable-baselines3 model (``predict``, ``policy``, spaces)."""
    return hasattr(policy, "predict") and hasattr(policy, "policy") and hasattr(policy, "action_space")


def policy_label(policy) -> str:
    """Short name of a policy argument (the string itself, the SB3 class or the callable's name)."""
    if isinstance(policy, str):
        return policy
    if is_sb3_model(policy):
        return type(policy).__name__
    return getattr(policy, "__name__", type(policy).__name__)


class PolicyActor:
    """Batched actions in the env's (physical) units for the supported policy kinds.

    An SB3 model is reduced to what acting needs — its torch policy and its ``VecNormalize``
    statistics (which pickle without their env) — so the actor travels to worker processes.

    Parameters
    ----------
    policy : SB3 model, callable, "certified" or "random"
    action_space : gymnasium.spaces.Box
        The env's action space (physical units).
    seed : int
    deterministic : bool
        For SB3 models: the deterministic action.
    plan_options : dict
        Options of ``sreach_point`` for ``"certified"``.
    batch : int
        Rows of every SB3 policy call (see the module docstring).
    """

    def __init__(self, policy: PolicyLike, action_space, seed: int, deterministic: bool,
                 plan_options: Dict[str, Any], batch: int):
        self.kind = "callable"
        self.policy = policy
        self.low = action_space.low.astype(np.float64)
        self.high = action_space.high.astype(np.float64)
        self.seed = int(seed)
        self.deterministic = bool(deterministic)
        self.plan_options = dict(plan_options)
        self.batch = int(batch)
        self.vecnorm = None
        self.map_from = None
        if isinstance(policy, str):
            if policy not in ("random", "certified"):
                raise ValueError(f"policy: expected an SB3 model, a callable, 'random' or 'certified', got {policy!r}")
            self.kind = policy
        elif is_sb3_model(policy):
            self.kind = "sb3"
            self.policy = policy.policy  # the torch policy: predict() without the algorithm around it
            self.vecnorm = policy.get_vec_normalize_env()
            ms = policy.action_space
            if not (np.allclose(ms.low, self.low) and np.allclose(ms.high, self.high)):
                self.map_from = (ms.low.astype(np.float64), ms.high.astype(np.float64))
        elif not callable(policy):
            raise TypeError(f"policy: expected an SB3 model, a callable, 'random' or 'certified', got {policy!r}")

    def on_cpu(self) -> "PolicyActor":
        """This actor with its torch policy on the CPU (a copy if it lives elsewhere)."""
        if self.kind != "sb3" or self.policy.device.type == "cpu":
            return self
        import copy

        out = copy.copy(self)
        out.policy = copy.deepcopy(self.policy).to("cpu")
        return out

    def start(self, env, episode: int) -> Tuple[Any, float]:
        """Per-episode state and bound: a generator for ``"random"`` (seeded with
        (seed, episode)), the certified plan and its certificate for ``"certified"``, else
        ``(None, nan)``."""
        if self.kind == "random":
            return np.random.default_rng([self.seed, episode]), float("nan")
        if self.kind != "certified":
            return None, float("nan")
        from safety_filters.reach import sreach_point

        u = env.unwrapped
        if getattr(u, "measurement_model", None) is not None:
            raise ValueError("policy: 'certified' is the controller certified from the exact start (it reads the "
                             "state and the past disturbances); this env observes through noise "
                             "(observation_noise=): evaluate a policy behind the belief shield instead")
        r = sreach_point(u.problem, u.state, method="chance-open", **self.plan_options)
        if not r.success:
            return None, 0.0
        return r.controller, float(r.probability) if r.is_lower_bound else float("nan")

    def act(self, obs: np.ndarray, envs: Sequence, states: Sequence) -> np.ndarray:
        """Actions (k, m) for the k observations of the active envs."""
        k = obs.shape[0]
        if self.kind == "random":
            return np.stack([rng.uniform(self.low, self.high) for rng in states])
        if self.kind == "certified":
            out = np.empty((k, self.low.size))
            mid = 0.5 * (self.low + self.high)
            for i, (env, plan) in enumerate(zip(envs, states)):
                u = env.unwrapped
                out[i] = mid if plan is None else plan.input(u.t, u.past_disturbances)
            return out
        if self.kind == "sb3":
            return self._act_sb3(obs)
        return np.stack([np.asarray(self.policy(o), dtype=np.float64).reshape(-1) for o in obs])

    def _act_sb3(self, obs: np.ndarray) -> np.ndarray:
        k = obs.shape[0]
        o = self.vecnorm.normalize_obs(obs) if self.vecnorm is not None else obs
        padded = np.zeros((max(self.batch, k),) + o.shape[1:], dtype=o.dtype)
        padded[:k] = o
        a, _ = self.policy.predict(padded, deterministic=self.deterministic)
        a = np.asarray(a, dtype=np.float64).reshape(padded.shape[0], -1)[:k]
        if self.map_from is not None:
            lo, hi = self.map_from
            a = np.clip(a, lo, hi)
            a = self.low + (a - lo) / np.where(hi > lo, hi - lo, 1.0) * (self.high - self.low)
        return a


@dataclass
class EpisodeJob:
    """Everything needed to run evaluation episodes anywhere (picklable).

    Attributes
    ----------
    env_id : str
    env_kwargs : dict
        ``gym.make`` kwargs.
    shield : dict or None
        ``ShieldWrapper`` kwargs.
    actor : PolicyActor
    seed : int
        Episode i is reset with ``seed + i``.
    episodes : int
        Episodes ``0 .. episodes-1``.
    n_envs : int
        Number of streams (see the module docstring; at most ``episodes`` are used), envs
        stepped in lockstep, and the batch of every SB3 policy call.
    keep_trajectories : int
        Episodes with index below this keep their state trajectory.
    """

    env_id: str
    env_kwargs: Dict[str, Any]
    shield: Optional[Dict[str, Any]]
    actor: PolicyActor
    seed: int
    episodes: int
    n_envs: int
    keep_trajectories: int = 0

    @property
    def n_streams(self) -> int:
        return max(1, min(self.n_envs, self.episodes))

    def stream(self, s: int) -> range:
        """The episode indices of stream ``s``, in the order they run."""
        return range(s, self.episodes, self.n_streams)


def _certified_flag(job: EpisodeJob, info: Dict[str, Any], plan) -> Optional[bool]:
    if job.shield is not None:
        flag = info.get("certified")
        return None if flag is None or not math.isfinite(float(flag)) else bool(flag)
    if job.actor.kind == "certified":
        return plan is not None
    return None


class _Lockstep:
    """One env per stream, stepped together; each env runs its stream's episodes in order."""

    def __init__(self, job: EpisodeJob, streams: Sequence[int], on_done: Optional[Callable[[int], None]]):
        self.job = job
        self.queues = [list(job.stream(s))[::-1] for s in streams]
        self.on_done = on_done
        k = len(self.queues)
        self.envs = [make_single_env(job.env_id, job.shield, rescale_action=False, **job.env_kwargs) for _ in range(k)]
        self.ep: List[Optional[int]] = [None] * k
        self.obs: List[Optional[np.ndarray]] = [None] * k
        self.ret = [0.0] * k
        self.plan: List[Any] = [None] * k
        self.cert = [float("nan")] * k
        self.records: List[Tuple[int, EpisodeRecord]] = []

    def start(self, j: int) -> None:
        """Reset env j for its stream's next episode (or mark it idle)."""
        if not self.queues[j]:
            self.ep[j] = None
            return
        ep = self.queues[j].pop()
        env = self.envs[j]
        self.obs[j], info = env.reset(seed=self.job.seed + ep)
        self.ep[j], self.ret[j] = ep, 0.0
        self.cert[j] = float(info.get("shield/reset_certificate", float("nan")))
        self.plan[j], bound = self.job.actor.start(env, ep)
        if self.job.actor.kind == "certified" and self.job.shield is None:
            self.cert[j] = bound

    def finish(self, j: int, info: Dict[str, Any]) -> None:
        """Record the episode that just ended in env j."""
        env_u = self.envs[j].unwrapped
        steps = int(env_u.t)
        ms = float(info.get("shield_ms", float("nan")))
        timed = math.isfinite(ms)
        rec = EpisodeRecord(
            safe=bool(info.get("episode_safe", info.get("in_tube", True))),
            success=bool(info.get("is_success", False)),
            ret=self.ret[j],
            length=steps,
            cost=float(info.get("episode_cost", info.get("cost", 0.0))),
            certificate=self.cert[j],
            certified=_certified_flag(self.job, info, self.plan[j]),
            interventions=int(info.get("interventions", 0)),
            shield_ms_sum=ms * steps if timed else 0.0,
            shield_ms_n=steps if timed else 0,
            trajectory=env_u.trajectory if self.ep[j] < self.job.keep_trajectories else None,
        )
        self.records.append((self.ep[j], rec))
        if self.on_done is not None:
            self.on_done(1)

    def step(self) -> None:
        """One step of every active env (one batched policy call)."""
        active = [j for j, e in enumerate(self.ep) if e is not None]
        obs = np.stack([self.obs[j] for j in active])
        actions = self.job.actor.act(obs, [self.envs[j] for j in active], [self.plan[j] for j in active])
        for a, j in zip(actions, active):
            self.obs[j], r, terminated, truncated, info = self.envs[j].step(a.astype(np.float32))
            self.ret[j] += float(r)
            if terminated or truncated:
                self.finish(j, info)
                self.start(j)

    def run(self) -> List[Tuple[int, EpisodeRecord]]:
        try:
            for j in range(len(self.envs)):
                self.start(j)
            while any(e is not None for e in self.ep):
                self.step()
        finally:
            for env in self.envs:
                env.close()
        return self.records


def run_streams(job: EpisodeJob, streams: Sequence[int],
                on_done: Optional[Callable[[int], None]] = None) -> List[Tuple[int, EpisodeRecord]]:
    """Run every episode of the given streams of ``job``; returns ``[(index, record), ...]``.

    ``on_done(1)`` is called after each finished episode (a progress bar's ``update``). Torch
    runs on one thread for SB3 policies (small MLPs: one thread is fastest).
    """
    from .training import torch_threads

    with torch_threads(1 if job.actor.kind == "sb3" else None):
        return _Lockstep(job, streams, on_done).run()
