"""Environment construction for the learner: shielded or unshielded, single or vectorised.

One wrapper chain serves training, callbacks and evaluation, so the numbers they report are
computed the same way::

    gym.make(env_id, **kwargs)            # the ReachEnv (+ TimeLimit), what the model describes
      -> ShieldWrapper(**shield)          # optional: safety_filters.ShieldWrapper
      -> EpisodeStats                     # accumulates cost / certificate / interventions
      -> AgentActionWrapper               # [-1, 1] actions for the agent; executed action in
                                          #   agent units in info["agent/executed_action"]
      -> Monitor(info_keywords=...)       # SB3 monitor: episode return/length + the stats
      -> InterventionPenalty              # optional (training): reward minus the price of the
                                          #   shield's overrides (agents.penalties)
    -> DummyVecEnv / SubprocVecEnv

``EpisodeStats`` writes its per-episode summary into the ``info`` of the *last* step of each
episode (SB3's ``Monitor`` only records ``info_keywords`` at episode end, and the reset
``info`` holding the certificate never reaches a ``VecEnv`` user), under the keys of
:data:`EPISODE_INFO_KEYS`.
"""

from __future__ import annotations

import copy
import math
from typing import TYPE_CHECKING, Any, Callable, Dict, Mapping, Optional, Union

import gymnasium as gym
import numpy as np
from gymnasium import spaces

import sreach_gym  # noqa: F401  (registers the sreach_gym/... ids)

if TYPE_CHECKING:  # stable-baselines3 (and torch) load only when a VecEnv is built
    from stable_baselines3.common.vec_env import VecEnv

from .penalties import penalty_wrapper

__all__ = [
    "EnvSource",
    "build_env",
    "env_label",
    "ShieldSpec",
    "EPISODE_INFO_KEYS",
    "EXECUTED_ACTION_KEY",
    "resolve_shield",
    "shield_label",
    "shield_settings",
    "shield_defaults",
    "wrap_shield",
    "EpisodeStats",
    "AgentActionWrapper",
    "make_single_env",
    "make_env",
]

#: What ``env`` arguments accept: a registered id (``gym.make``), a factory (a callable returning
#: a fresh ``gymnasium.Env``) or an env instance (deep-copied for every env built from it).
EnvSource = Union[str, Callable[[], gym.Env], gym.Env]

#: What ``shield`` arguments accept: ``None`` / ``"none"`` (no shield), a method string
#: (``"chance-open"``, ``"chance-affine"``, ``"auto"`` = ShieldWrapper's per-env choice) or a
#: dict of ``ShieldWrapper`` keyword arguments.
ShieldSpec = Union[None, str, Mapping[str, Any]]

#: Keys :class:`EpisodeStats` adds to the info of the last step of every episode.
EPISODE_INFO_KEYS = (
    "episode_cost",  # sum of info["cost"] over the episode (1 per step outside the tube)
    "episode_safe",  # 1.0 if the episode had no violation (info["violated"]; tube or obstacle contact)
    "is_success",  # the env's own success flag at the end of the episode (as 0/1)
    "reset_certificate",  # the shield's episode certificate (NaN without a shield)
    "certified",  # 1.0 if the shield certified the start at its alpha level (NaN without one)
    "interventions",  # number of steps at which the shield changed the proposal
    "intervention_rate",  # interventions / episode length (NaN without a shield)
    "shield_ms",  # mean shield solve time per step in ms (NaN without a shield)
)

#: Info key holding the action actually executed, in the units of the agent's action space.
EXECUTED_ACTION_KEY = "agent/executed_action"

_NO_SHIELD = (None, "none", "None", "")


def build_env(env: EnvSource, **env_kwargs) -> gym.Env:
    """A fresh env from a registered id, a factory or an instance.

    Parameters
    ----------
    env : str, callable or gymnasium.Env
        An id: ``gym.make(env, **env_kwargs)``. A callable: ``env()``, which must return a new
        ``gymnasium.Env`` each call (e.g. ``lambda: ReachEnv(problem)``). An instance: a
        ``copy.deepcopy`` of it (so every stream of an evaluation starts from the same
        object, whatever the instance did before; resets are seeded anyway).
    **env_kwargs
        ``gym.make`` kwargs: only with an id.

    Raises
    ------
    TypeError
        ``env`` of another type, a factory that returns no ``gymnasium.Env``, or
        ``env_kwargs`` with a factory or an instance (build them into the factory).
    """
    if isinstance(env, str):
        return gym.make(env, **env_kwargs)
    if env_kwargs:
        raise TypeError(f"env_kwargs: {sorted(env_kwargs)} are gym.make kwargs and only go with an env id; "
                        "build them into the env factory instead")
    if isinstance(env, gym.Env):
        return copy.deepcopy(env)
    if callable(env):
        made = env()
        if not isinstance(made, gym.Env):
            raise TypeError(f"env: the factory {env!r} returned {type(made).__name__}, expected a gymnasium.Env")
        return made
    raise TypeError("env: expected a registered env id, a callable returning a gymnasium.Env or an env "
                    f"instance, got {env!r}")


def env_label(env: gym.Env) -> str:
    """How rows name an env: its registered id, else its class and problem name
    (``"ReachEnv(my-system)"``)."""
    spec = getattr(env, "spec", None)
    if spec is not None and getattr(spec, "id", None):
        return spec.id
    base = env.unwrapped
    problem = getattr(base, "problem", None)
    name = getattr(problem, "name", None)
    return f"{type(base).__name__}({name})" if name else type(base).__name__


def resolve_shield(shield: ShieldSpec) -> Optional[Dict[str, Any]]:
    """Normalise a ``shield`` argument to ``ShieldWrapper`` keyword arguments (or ``None``).

    Parameters
    ----------
    shield : None, str or mapping
        ``None`` or ``"none"``: no shield. A string: the shield method. A mapping: keyword
        arguments of :class:`safety_filters.ShieldWrapper` (``method`` defaults to
        ``"chance-open"``).

    Returns
    -------
    dict or None
    """
    if isinstance(shield, str) or shield is None:
        if shield in _NO_SHIELD:
            return None
        return {"method": shield}
    if isinstance(shield, Mapping):
        kw = dict(shield)
        kw.setdefault("method", "chance-open")
        return kw
    raise TypeError(f"shield: expected None, a method string or a dict of ShieldWrapper kwargs, got {shield!r}")


_JSON_SCALARS = (str, int, float, bool, type(None))


def shield_settings(shield: ShieldSpec) -> Optional[Dict[str, Any]]:
    """The shield's full settings: the given kwargs plus ``ShieldWrapper``'s defaults.

    What a run records (``run.json``), so that a later evaluation rebuilds the very shield
    the agent trained behind even if a default changes. Only defaults that are plain JSON
    scalars are filled in (``None`` stays ``None``).

    Returns
    -------
    dict or None
        ``None`` without a shield.
    """
    kw = resolve_shield(shield)
    if kw is None:
        return None
    full = shield_defaults()
    full.update(kw)
    return full


def shield_defaults() -> Dict[str, Any]:
    """``ShieldWrapper``'s keyword defaults that are plain JSON scalars (``{}`` without it)."""
    import inspect

    try:
        from safety_filters import ShieldWrapper
    except ImportError:  # pragma: no cover - depends on the build
        return {}
    out: Dict[str, Any] = {}
    for name, p in inspect.signature(ShieldWrapper.__init__).parameters.items():
        if name in ("self", "env") or p.default is inspect.Parameter.empty:
            continue
        if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY) and isinstance(p.default, _JSON_SCALARS):
            out[name] = p.default
    return out


def shield_label(shield: ShieldSpec) -> str:
    """Short human-readable name of a shield argument (``"none"`` without a shield): the
    method and the settings that differ from ``ShieldWrapper``'s defaults."""
    kw = resolve_shield(shield)
    if kw is None:
        return "none"
    defaults = shield_defaults()
    extra = ", ".join(f"{k}={v}" for k, v in kw.items()
                      if k != "method" and not (k in defaults and defaults[k] == v))
    return kw["method"] + (f" ({extra})" if extra else "")


def wrap_shield(env: gym.Env, shield: ShieldSpec) -> gym.Env:
    """Wrap ``env`` in :class:`safety_filters.ShieldWrapper` (unchanged when ``shield`` is None).

    Raises
    ------
    ImportError
        When ``safety_filters.ShieldWrapper`` is not available in this build.
    """
    kw = resolve_shield(shield)
    if kw is None:
        return env
    try:
        from safety_filters import ShieldWrapper
    except ImportError as exc:  # pragma: no cover - depends on the build
        raise ImportError(
            "shield: safety_filters.ShieldWrapper is not available in this build "
            f"(needed for shield={shield!r}); use shield=None"
        ) from exc
    if kw.get("method") == "auto":  # the method that certifies alpha from the env's default starts
        kw["method"] = None
    return ShieldWrapper(env, **kw)


def _nan_if_none(value) -> float:
    return float("nan") if value is None else float(value)


class EpisodeStats(gym.Wrapper):
    """Accumulate the safety statistics of an episode and report them at its end.

    Works with and without a shield beneath it: without one, the shield fields are NaN and
    the intervention count is 0. The summary (keys :data:`EPISODE_INFO_KEYS`) is added to the
    ``info`` of the step that ends the episode (terminated or truncated).

    Attributes
    ----------
    reset_info : dict
        The ``info`` returned by the last ``reset`` (holds ``shield/reset_certificate``).
    """

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.reset_info: Dict[str, Any] = {}
        self._clear()

    def _clear(self) -> None:
        self._cost = 0.0
        self._steps = 0
        self._interventions = 0
        self._ms_sum = 0.0
        self._ms_n = 0

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        self.reset_info = dict(info)
        self._clear()
        return obs, info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        self._steps += 1
        self._cost += float(info.get("cost", 0.0))
        if info.get("shield/intervened", False):
            self._interventions += 1
        ms = info.get("shield/solve_ms")
        if ms is not None and math.isfinite(float(ms)):
            self._ms_sum += float(ms)
            self._ms_n += 1
        if terminated or truncated:
            info = dict(info)
            info.update(self.summary(info))
        return obs, reward, terminated, truncated, info

    def summary(self, last_info: Mapping[str, Any]) -> Dict[str, float]:
        """The episode summary given the info of its last step."""
        shielded = "shield/reset_certificate" in self.reset_info or "shield/certificate" in last_info
        cert = self.reset_info.get("shield/reset_certificate")
        certified = self.reset_info.get("shield/certified", last_info.get("shield/certified"))
        return {
            "episode_cost": self._cost,
            # the first violation (the tube, or an obstacle contact) makes the episode unsafe
            "episode_safe": float(not last_info.get("violated", not last_info.get("in_tube", True))),
            "is_success": float(bool(last_info.get("is_success", False))),
            "reset_certificate": _nan_if_none(cert),
            "certified": float(bool(certified)) if shielded and certified is not None else float("nan"),
            "interventions": float(self._interventions),
            "intervention_rate": self._interventions / max(self._steps, 1) if shielded else float("nan"),
            "shield_ms": self._ms_sum / self._ms_n if self._ms_n else float("nan"),
        }


class AgentActionWrapper(gym.ActionWrapper):
    """The agent's side of the action interface: optional rescaling to [−1, 1] and the
    executed action in the agent's units.

    With ``rescale=True`` the action space becomes ``Box(-1, 1)`` (what SB3 recommends for PPO
    and SAC) and actions are mapped affinely onto the wrapped Box. After each step,
    ``info["agent/executed_action"]`` (:data:`EXECUTED_ACTION_KEY`) holds the input that was
    really applied, in the agent's units: the shield's ``shield/executed_action`` mapped back,
    or without a shield the proposal clipped to the action space. Off-policy learners use it
    to learn from executed actions (:class:`agents.training.ExecutedActionReplayBuffer`).

    Parameters
    ----------
    env : gym.Env
        Must have a bounded ``Box`` action space.
    rescale : bool
        Rescale to [−1, 1] (default) or keep the physical units.
    """

    def __init__(self, env: gym.Env, rescale: bool = True):
        super().__init__(env)
        space = env.action_space
        if not isinstance(space, spaces.Box) or not (np.all(np.isfinite(space.low)) and np.all(np.isfinite(space.high))):
            raise ValueError(f"env: expected a bounded Box action space, got {space}")
        self.rescale = bool(rescale)
        self._lo = space.low.astype(np.float64)
        self._hi = space.high.astype(np.float64)
        self._half = 0.5 * (self._hi - self._lo)
        self._mid = 0.5 * (self._hi + self._lo)
        # to_agent's map per entry (m is small: plain floats, no array temporaries per step)
        self._back = list(zip(self._mid.tolist(), self._half.tolist()))
        if self.rescale:
            self.action_space = spaces.Box(-1.0, 1.0, shape=space.shape, dtype=np.float32)
        self._last = None

    def action(self, action):
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(self._lo.shape), self.action_space.low, self.action_space.high)
        self._last = a
        return self._mid + self._half * a if self.rescale else a

    def to_agent(self, physical) -> np.ndarray:
        """Map an action in the wrapped env's units to the agent's units."""
        u = np.asarray(physical, dtype=np.float64).reshape(self._lo.shape)
        if not self.rescale:
            return u.astype(np.float32)
        # (u − mid)/half clipped to [−1, 1]; 0 on a degenerate axis (half = 0)
        a = [min(max((v - mid) / h, -1.0), 1.0) if h > 0 else 0.0 for v, (mid, h) in zip(u.ravel().tolist(), self._back)]
        return np.array(a, dtype=np.float32).reshape(self._lo.shape)

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(self.action(action))
        executed = info.get("shield/executed_action")
        info = dict(info)
        info[EXECUTED_ACTION_KEY] = self.to_agent(executed) if executed is not None else self._last.astype(np.float32)
        return obs, reward, terminated, truncated, info


def make_single_env(
    env_id: EnvSource,
    shield: ShieldSpec = None,
    *,
    rescale_action: bool = True,
    stats: bool = True,
    **env_kwargs,
) -> gym.Env:
    """One environment with the learner's wrapper chain (no Monitor, no vectorisation).

    Parameters
    ----------
    env_id : str, callable or gymnasium.Env
        A registered id, e.g. ``"sreach_gym/CwhRendezvous-v0"``, a factory returning a fresh
        env, or an env instance (deep-copied): :func:`build_env`.
    shield : None, str or dict
        See :func:`resolve_shield`.
    rescale_action : bool
        Add :class:`AgentActionWrapper` with [−1, 1] actions (``False``: keep physical
        units; the wrapper is still added for the executed-action info).
    stats : bool
        Add :class:`EpisodeStats`.
    **env_kwargs
        Passed to ``gym.make`` (an id only).
    """
    env = build_env(env_id, **env_kwargs)
    env = wrap_shield(env, shield)
    if stats:
        env = EpisodeStats(env)
    return AgentActionWrapper(env, rescale=rescale_action)


_FRESH_INFO_VEC_ENV = None


def fresh_info_dummy_vec_env():
    """SB3's ``DummyVecEnv`` without the deep copy of every step's ``infos``.

    ``DummyVecEnv.step_wait`` deep-copies the list of info dicts at every step; behind a
    shield an info holds ~30 entries (arrays among them) and the copy cost ~60 µs per env
    step — more than the shield's own step on CWH (measured: 300 → 240 µs per env step through
    4 shielded CWH copies). The envs here build a new info dict, with new arrays, at every step
    (``ReachEnv.step``; the wrappers only add keys), so a shallow copy of each dict is as safe:
    nothing the agent keeps is ever written again. The class is made on first use (SB3 is
    imported lazily)."""
    global _FRESH_INFO_VEC_ENV
    if _FRESH_INFO_VEC_ENV is None:
        import numpy as _np
        from stable_baselines3.common.vec_env import DummyVecEnv

        class FreshInfoDummyVecEnv(DummyVecEnv):
            def step_wait(self):
                for i in range(self.num_envs):
                    obs, self.buf_rews[i], terminated, truncated, self.buf_infos[i] = self.envs[i].step(
                        self.actions[i])
                    self.buf_dones[i] = terminated or truncated
                    self.buf_infos[i]["TimeLimit.truncated"] = truncated and not terminated
                    if self.buf_dones[i]:
                        self.buf_infos[i]["terminal_observation"] = obs
                        obs, self.reset_infos[i] = self.envs[i].reset()
                    self._save_obs(i, obs)
                return (self._obs_from_buf(), _np.copy(self.buf_rews), _np.copy(self.buf_dones),
                        [dict(info) for info in self.buf_infos])

        FreshInfoDummyVecEnv.__qualname__ = "FreshInfoDummyVecEnv"
        _FRESH_INFO_VEC_ENV = FreshInfoDummyVecEnv
    return _FRESH_INFO_VEC_ENV


def make_env(
    env_id: EnvSource,
    shield: ShieldSpec = None,
    n_envs: int = 1,
    seed: Optional[int] = 0,
    vec_env: str = "dummy",
    *,
    monitor_dir: Optional[str] = None,
    rescale_action: bool = True,
    intervention_penalty: float = 0.0,
    intervention_cost: float = 0.0,
    **kwargs,
) -> VecEnv:
    """SB3 ``VecEnv`` of ``n_envs`` copies of ``env_id``, optionally behind a shield.

    Each copy is :func:`make_single_env` wrapped in SB3's ``Monitor``, which records episode
    return and length plus :data:`EPISODE_INFO_KEYS` (episode cost, reset certificate,
    interventions, shield ms) — in ``info["episode"]`` and, with ``monitor_dir``, in
    ``monitor_dir/<rank>.monitor.csv``.

    Parameters
    ----------
    env_id : str, callable or gymnasium.Env
        A registered id (``import sreach_gym`` registers the project's envs), or an env
        factory / instance (:func:`build_env`; ``vec_env="subproc"`` pickles it).
    shield : None, str or dict
        ``None``: no shield; ``"chance-open"`` / ``"chance-affine"``: a
        :class:`safety_filters.ShieldWrapper` with that method; a dict: its kwargs.
    n_envs : int
        Number of copies.
    seed : int or None
        Copy ``i`` is seeded with ``seed + i`` (SB3's ``make_vec_env`` convention).
    vec_env : {"dummy", "subproc"}
        ``DummyVecEnv`` (in-process, without its per-step deep copy of the infos:
        :func:`fresh_info_dummy_vec_env`; the right choice for these cheap envs) or
        ``SubprocVecEnv`` (one process per copy; the envs and shields pickle).
    monitor_dir : str, optional
        Folder for the Monitor CSV files.
    rescale_action : bool
        Present a [−1, 1] action space to the agent (default).
    intervention_penalty, intervention_cost : float
        λ and c of :class:`agents.penalties.InterventionPenalty`, added above the Monitor when
        either is > 0 (so the Monitor still records the env's own return). Need a shield.
    **kwargs
        Passed to ``gym.make`` (e.g. ``variant="P2"``).

    Returns
    -------
    VecEnv
    """
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import SubprocVecEnv

    if vec_env not in ("dummy", "subproc"):
        raise ValueError(f"vec_env: expected 'dummy' or 'subproc', got {vec_env!r}")
    if int(n_envs) < 1:
        raise ValueError(f"n_envs: expected a positive integer, got {n_envs!r}")
    penalty = penalty_wrapper(intervention_penalty, intervention_cost)
    if penalty is not None and resolve_shield(shield) is None:
        raise ValueError("intervention_penalty / intervention_cost: need a shield (nothing intervenes without "
                         "one); pass shield=... or leave them at 0")
    resolve_shield(shield)  # validate early, in this process

    def build() -> gym.Env:
        return make_single_env(env_id, shield, rescale_action=rescale_action, **kwargs)

    cls = fresh_info_dummy_vec_env() if vec_env == "dummy" else SubprocVecEnv
    return make_vec_env(
        build,
        n_envs=int(n_envs),
        seed=seed,
        vec_env_cls=cls,
        monitor_dir=monitor_dir,
        monitor_kwargs={"info_keywords": EPISODE_INFO_KEYS},
        **(penalty or {}),
    )

