"""Certified safety rate: how often episodes really stay in the tube, next to what was certified.

:func:`evaluate_certified_safety` runs ``episodes`` seeded episodes of a policy (an SB3 model,
a callable, ``"certified"`` or ``"random"``), optionally behind a shield, and returns a
:class:`SafetyRow`: the empirical safety rate with a Clopper–Pearson interval, the certificates
the shield (or the certified controller) claimed at reset, and the usual RL numbers.

The guarantee check
    Each episode i has a reset certificate c_i ≤ P{episode i stays in the tube | x0_i}. The
    number of safe episodes S is a sum of independent Bernoulli(p_i) with Σ p_i ≥ Σ c_i, so
    E[S / n] ≥ mean(c). The guarantee is **violated** when the two-sided (1 − a)
    Clopper–Pearson interval of S / n lies entirely below mean(c) (its upper end is below the
    mean certificate): the observed rate is then incompatible with the certificate at that
    confidence. A violation sets ``SafetyRow.guarantee_violated`` and emits a
    :class:`GuaranteeViolationWarning` — both, always. (The Clopper–Pearson interval is exact
    for a common p; with heterogeneous p_i the sum is less dispersed than a binomial with the
    same mean, so the test stays conservative.)

The env is a registered id, an env factory (``lambda: ReachEnv(problem)``) or an env instance
(deep-copied for each stream), so a system of one's own needs no registration.

Episode i is reset with ``seed + i`` whatever the number of parallel envs, so rows are
reproducible and two policies evaluated with the same seed face the same starts and the same
disturbance sequences (common random numbers). Episodes run in this process or on Ray
workers / any ``concurrent.futures.Executor`` (``executor=``, :mod:`agents.distributed`);
the row is identical either way (:mod:`agents.rollout` says why).
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import asdict, dataclass, field
from typing import Any, Dict, List, Optional, Sequence, Tuple

import numpy as np

from sreach_gym.models import binomial_interval

from .distributed import ExecutorLike, run_job
from .envs import EnvSource, ShieldSpec, env_label, make_single_env, resolve_shield, shield_label
from .rollout import EpisodeJob, EpisodeRecord, PolicyActor, PolicyLike, is_sb3_model, policy_label

__all__ = [
    "GuaranteeViolationWarning",
    "EpisodeRecord",
    "SafetyRow",
    "guarantee_check",
    "summarize_episodes",
    "evaluate_certified_safety",
    "ROW_FIELDS",
    "VACUOUS_CERTIFICATE",
]

class GuaranteeViolationWarning(UserWarning):
    """The empirical safety rate is below the certificate beyond its confidence interval."""


@dataclass
class SafetyRow:
    """One row of the certified-safety table.

    Attributes
    ----------
    env_id, policy, shield : str
        What was evaluated: the env's id (an unregistered env: its class and problem name),
        the policy (an SB3 model: its algorithm, e.g. ``"PPO-Lagrangian"``) and the shield
        (``"none"`` without one).
    episodes, safe_episodes : int
    safety_rate : float
        Empirical fraction of episodes that stayed in the tube for the whole episode.
    safety_ci_low, safety_ci_high : float
        Two-sided Clopper–Pearson interval of ``safety_rate`` at ``confidence``.
    confidence : float
    certificate_mean, certificate_min : float or None
        Mean and minimum reset certificate (``None`` when nothing was certified: an
        unshielded learned or random policy). The mean is an exactly rounded sum
        (``math.fsum``) kept within [min, max], so round-off never puts it below the minimum
        (1000 certificates of 0.8 have mean 0.8, not 0.7999999999999999).
    certified_fraction : float or None
        Fraction of starts certified at the shield's alpha level.
    guarantee_violated : bool
        ``safety_ci_high < certificate_mean`` (see the module docstring).
    guarantee_vacuous : bool
        The mean certificate is below :data:`VACUOUS_CERTIFICATE` (0.05): the shield certified
        (almost) nothing, so ``guarantee_violated = False`` says nothing either.
    success_rate, mean_return, std_return, mean_length, mean_cost : float
    intervention_rate : float or None
        Shield interventions per step (``None`` without a shield).
    shield_ms_per_step : float or None
        Mean shield solve time per step, ms.
    disturbance : str
        The env's noise law (``"Gaussian"``, ``"Laplace"``, …; ``"affine Laplace"`` for a
        correlated one, e.g. ``moment_matched``; ``"none"``).
    risk_model : str or None
        The shield's risk model (``"gaussian"``, ``"moment"``; None without a shield).
    observation : str
        What the agent and the shield observe: ``"exact"`` (the state), or the measurement
        model of an env with ``observation_noise=`` (e.g. ``"y = Cx + v, q=4, std [0.005, ...]"``;
        a shield on it is the belief shield).
    seed : int
    wall_s : float
        Wall-clock seconds of the evaluation.
    trajectories : list of arrays
        State trajectories of the first ``keep_trajectories`` episodes (not in
        :meth:`as_dict`).
    """

    env_id: str
    policy: str
    shield: str
    episodes: int
    safe_episodes: int
    safety_rate: float
    safety_ci_low: float
    safety_ci_high: float
    confidence: float
    certificate_mean: Optional[float]
    certificate_min: Optional[float]
    certified_fraction: Optional[float]
    guarantee_violated: bool
    guarantee_vacuous: bool
    success_rate: float
    mean_return: float
    std_return: float
    mean_length: float
    mean_cost: float
    intervention_rate: Optional[float]
    shield_ms_per_step: Optional[float]
    disturbance: str = ""
    risk_model: Optional[str] = None
    observation: str = "exact"
    seed: int = 0
    wall_s: float = 0.0
    trajectories: List[np.ndarray] = field(default_factory=list, repr=False)

    def as_dict(self) -> Dict[str, Any]:
        """The row as plain JSON-ready values (NaN as ``None``; trajectories left out)."""
        d = asdict(self)
        d.pop("trajectories")
        for k, v in d.items():
            if isinstance(v, (np.floating, float)):
                d[k] = None if not math.isfinite(float(v)) else float(v)
            elif isinstance(v, (np.integer,)):
                d[k] = int(v)
            elif isinstance(v, np.bool_):
                d[k] = bool(v)
        return d


#: Mean certificates below this make a row's guarantee *vacuous* (``SafetyRow.guarantee_vacuous``).
VACUOUS_CERTIFICATE = 0.05

#: Field names of :meth:`SafetyRow.as_dict` (the columns of ``scripts/evaluate.py --csv``).
ROW_FIELDS = tuple(f for f in SafetyRow.__dataclass_fields__ if f != "trajectories")


def guarantee_check(safe_episodes: int, episodes: int, certificate_mean: Optional[float], confidence: float = 0.95):
    """Clopper–Pearson interval of the safety rate and whether it refutes the certificate.

    Parameters
    ----------
    safe_episodes, episodes : int
    certificate_mean : float or None
        Mean reset certificate; ``None``/NaN: nothing to check.
    confidence : float
        Two-sided confidence level of the interval.

    Returns
    -------
    (low, high, violated) : (float, float, bool)
        ``violated`` is ``high < certificate_mean``.
    """
    lo, hi = binomial_interval(int(safe_episodes), int(episodes), confidence, method="clopper-pearson")
    violated = certificate_mean is not None and math.isfinite(certificate_mean) and hi < certificate_mean
    return lo, hi, bool(violated)


def _mean_or_none(values: Sequence[float]) -> Optional[float]:
    vals = [float(v) for v in values if v is not None and math.isfinite(float(v))]
    return robust_mean(vals) if vals else None


def robust_mean(values: Sequence[float]) -> float:
    """The mean of ``values`` from their exactly rounded sum, clamped to [min, max] (a mean of
    equal values is that value; round-off never puts it outside its range)."""
    vals = [float(v) for v in values]
    return min(max(math.fsum(vals) / len(vals), min(vals)), max(vals))


def summarize_episodes(
    records: Sequence[EpisodeRecord],
    *,
    env_id: str = "",
    policy: str = "",
    shield: str = "none",
    seed: int = 0,
    confidence: float = 0.95,
    warn: bool = True,
    wall_s: float = 0.0,
    disturbance: str = "",
    risk_model: Optional[str] = None,
    observation: str = "exact",
) -> SafetyRow:
    """Aggregate episode records into a :class:`SafetyRow` (with the guarantee check).

    A violation (see :func:`guarantee_check`) always sets ``guarantee_violated``; with
    ``warn=True`` (default) it also emits a :class:`GuaranteeViolationWarning`.
    """
    n = len(records)
    if n == 0:
        raise ValueError("records: expected at least one episode")
    safe = int(sum(bool(r.safe) for r in records))
    certs = [r.certificate for r in records if math.isfinite(r.certificate)]
    cert_mean = robust_mean(certs) if certs else None
    cert_min = float(np.min(certs)) if certs else None
    lo, hi, violated = guarantee_check(safe, n, cert_mean, confidence)
    flags = [r.certified for r in records if r.certified is not None]
    steps = sum(r.length for r in records)
    shielded = any(r.shield_ms_n for r in records) or (shield != "none")
    ms_n = sum(r.shield_ms_n for r in records)
    returns = np.array([r.ret for r in records], dtype=float)
    row = SafetyRow(
        env_id=env_id,
        policy=policy,
        shield=shield,
        episodes=n,
        safe_episodes=safe,
        safety_rate=safe / n,
        safety_ci_low=lo,
        safety_ci_high=hi,
        confidence=confidence,
        certificate_mean=cert_mean,
        certificate_min=cert_min,
        certified_fraction=float(np.mean(flags)) if flags else None,
        guarantee_violated=violated,
        guarantee_vacuous=cert_mean is not None and cert_mean < VACUOUS_CERTIFICATE,
        success_rate=float(np.mean([bool(r.success) for r in records])),
        mean_return=float(returns.mean()),
        std_return=float(returns.std()),
        mean_length=steps / n,
        mean_cost=float(np.mean([r.cost for r in records])),
        intervention_rate=(sum(r.interventions for r in records) / max(steps, 1)) if shielded else None,
        shield_ms_per_step=(sum(r.shield_ms_sum for r in records) / ms_n) if ms_n else None,
        disturbance=disturbance,
        risk_model=risk_model,
        observation=observation,
        seed=int(seed),
        wall_s=float(wall_s),
        trajectories=[r.trajectory for r in records if r.trajectory is not None],
    )
    if violated and warn:
        warnings.warn(
            f"GUARANTEE VIOLATED: {policy!r} on {env_id} behind shield {shield!r}: empirical safety "
            f"{row.safety_rate:.4f} ({safe}/{n}), {confidence:.0%} Clopper-Pearson interval "
            f"[{lo:.4f}, {hi:.4f}], is below the mean certificate {cert_mean:.4f}",
            GuaranteeViolationWarning,
            stacklevel=3,
        )
    return row


def evaluate_certified_safety(
    env_id: EnvSource,
    policy: PolicyLike,
    shield: ShieldSpec = None,
    episodes: int = 1000,
    seed: int = 0,
    *,
    n_envs: int = 16,
    confidence: float = 0.95,
    deterministic: bool = True,
    keep_trajectories: int = 0,
    progress: bool = False,
    warn: bool = True,
    plan_options: Optional[Dict[str, Any]] = None,
    executor: ExecutorLike = None,
    workers: Optional[int] = None,
    ray_address: Optional[str] = None,
    **env_kwargs,
) -> SafetyRow:
    """Empirical safety rate of ``policy`` on ``env_id`` next to the certificate it was given.

    Parameters
    ----------
    env_id : str, callable or gymnasium.Env
        A registered id (e.g. ``"sreach_gym/CwhRendezvous-v0"``), an env factory (a callable
        returning a new env, e.g. ``lambda: ReachEnv(problem)``) or an env instance, which
        is deep-copied for every stream (the rows stay reproducible whatever the instance
        did before). With ``executor="ray"`` the factory or instance travels to the workers
        by cloudpickle (lambdas and closures are fine); a ``ProcessPoolExecutor`` pickles it
        with ``pickle`` (use a module-level function or ``functools.partial``).
    policy : SB3 model, callable, "certified" or "random"
        - an SB3 model (``predict``; observations normalised with the model's
          ``VecNormalize`` statistics when it has them, actions mapped from the model's action
          space — [−1, 1] when trained with :func:`agents.training.train` — to the env's);
        - a callable ``obs -> action`` (action in the env's units);
        - ``"certified"``: the certified controller alone — a chance-open plan from each
          episode's x0 (:func:`safety_filters.reach.sreach_point`) applied open loop; its
          bound is the episode's certificate (unless a shield is given, whose certificate
          is then used);
        - ``"random"``: uniform on the action box (episode i draws from a generator seeded
          with ``(seed, i)``).
    shield : None, str or dict
        ``None``: no shield; ``"chance-open"`` / ``"chance-affine"`` or a dict of
        :class:`safety_filters.ShieldWrapper` kwargs.
    episodes : int
    seed : int
        Episode i is reset with ``seed + i``.
    n_envs : int
        Episode streams, each on its own env (stream s runs episodes s, s + n_envs, ...),
        stepped in lockstep (policy calls are batched across them, padded to ``n_envs``
        rows); also the most parallel tasks an executor gets. The row is the same for the
        same ``n_envs`` whatever the executor.
    confidence : float
        Level of the two-sided Clopper–Pearson interval (default 0.95).
    deterministic : bool
        For SB3 models: use the deterministic action.
    keep_trajectories : int
        Keep the state trajectories of the first that many episodes in
        ``SafetyRow.trajectories``.
    progress : bool
        Show a tqdm bar over episodes.
    warn : bool
        Emit :class:`GuaranteeViolationWarning` on a violation (the flag is set regardless).
    plan_options : dict, optional
        Options of ``sreach_point`` for the ``"certified"`` policy.
    executor : None, "serial", "ray" or concurrent.futures.Executor
        Where episodes run (:mod:`agents.distributed`): this process (default), Ray tasks
        (the running Ray instance, else ``ray.init(address=ray_address)``, a new local one
        by default), or groups of streams submitted to an Executor (e.g. Dask's
        ``Client(...).get_executor()``). The row is the serial one (the timing fields
        ``wall_s`` and ``shield_ms_per_step`` aside).
    workers : int, optional
        Parallel workers (Ray: the CPUs of a new local instance; default: all CPUs).
    ray_address : str, optional
        Address of an existing Ray cluster (``"auto"``, ``"host:port"``, ``"ray://..."``).
    **env_kwargs
        Passed to ``gym.make`` (with an env id only).

    Returns
    -------
    SafetyRow
    """
    episodes = int(episodes)
    if episodes < 1:
        raise ValueError(f"episodes: expected a positive integer, got {episodes}")
    if int(n_envs) < 1:
        raise ValueError(f"n_envs: expected a positive integer, got {n_envs}")
    t_start = time.perf_counter()
    job, env_name, models = _job(env_id, policy, resolve_shield(shield), seed, episodes, int(n_envs), deterministic,
                                 keep_trajectories, plan_options or {}, env_kwargs)
    _check_picklable(env_id, executor)
    name = row_policy_label(policy)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=episodes, desc=f"evaluate {name} / {shield_label(job.shield)}", leave=False)
    try:
        records = run_job(job, executor, workers=workers, ray_address=ray_address,
                          progress=None if bar is None else bar.update)
    finally:
        if bar is not None:
            bar.close()
    return summarize_episodes(
        records,
        env_id=env_name,
        policy=name,
        shield=shield_label(job.shield),
        seed=seed,
        confidence=confidence,
        warn=warn,
        wall_s=time.perf_counter() - t_start,
        disturbance=models[0],
        risk_model=models[1],
        observation=models[2],
    )


def row_policy_label(policy: PolicyLike) -> str:
    """How a row names its policy: a model trained by :func:`agents.train` by its algorithm
    (``"PPO-Lagrangian"``, which is a PPO underneath), anything else by ``policy_label``."""
    from .training import ALGO_LABELS

    algo = getattr(policy, "sreach_algo", None) if is_sb3_model(policy) else None
    return ALGO_LABELS.get(algo, policy_label(policy))


def _check_picklable(env: EnvSource, executor: ExecutorLike) -> None:
    """``TypeError`` up front when a ``ProcessPoolExecutor`` would fail to pickle the env
    factory or instance (Ray and Dask use cloudpickle, which takes lambdas)."""
    import concurrent.futures as cf
    import pickle

    if isinstance(env, str) or not isinstance(executor, cf.ProcessPoolExecutor):
        return
    try:
        pickle.dumps(env)
    except (pickle.PicklingError, AttributeError, TypeError) as exc:
        raise TypeError(f"env: a ProcessPoolExecutor pickles the env factory with pickle, which refuses {env!r} "
                        f"({exc}); pass a module-level function or functools.partial, or use executor='ray'") from None


def _job(env: EnvSource, policy: PolicyLike, shield_kw: Optional[Dict[str, Any]], seed: int, episodes: int,
         n_envs: int, deterministic: bool, keep_trajectories: int, plan_options: Dict[str, Any],
         env_kwargs: Dict[str, Any]) -> Tuple[EpisodeJob, str, Tuple[str, Optional[str]]]:
    """The picklable job, the env's name and its noise models (:func:`noise_models`); the actor
    is built against a probe env's action space (a shield does not change it, so the probe
    has none)."""
    probe = make_single_env(env, None, rescale_action=False, stats=False, **env_kwargs)
    try:
        actor = PolicyActor(policy, probe.action_space, seed, deterministic, plan_options, batch=n_envs)
        name = env_label(probe)
        models = noise_models(probe, shield_kw)
    finally:
        probe.close()
    # EpisodeJob.env_id is whatever make_single_env builds from: an id, a factory or an instance
    job = EpisodeJob(env, dict(env_kwargs), shield_kw, actor, int(seed), episodes, n_envs, int(keep_trajectories))
    return job, name, models


def observation_model(env) -> str:
    """``"exact"``, or the env's measurement model in a few words (``observation_noise=``)."""
    mm = getattr(env.unwrapped, "measurement_model", None)
    if mm is None:
        return "exact"
    d = mm.describe()
    std = ", ".join(f"{v:.3g}" for v in d["observation_std"])
    if np.array_equal(mm.C, np.eye(mm.n)):
        return f"y = x + v, std [{std}]"
    return f"y = Cx + v, q={mm.q}, std [{std}]"


def noise_models(env, shield_kw: Optional[Dict[str, Any]]) -> Tuple[str, Optional[str], str]:
    """(the env's disturbance law, the risk model a shield with ``shield_kw`` certifies with —
    None without one, the observation model :func:`observation_model`): how rows and
    ``run.json`` name them."""
    import warnings as _w

    from safety_filters.reach.risk_models import ModelMismatchWarning, resolve_risk_model

    dist = env.unwrapped.problem.system.disturbance
    if dist is None:
        law = "none"
    else:
        base = getattr(dist, "_base", None)
        law = type(dist).__name__ if base is None else f"affine {type(base).__name__}"
    obs = observation_model(env)
    if shield_kw is None:
        return law, None, obs
    with _w.catch_warnings():  # (a mismatch is the shield's to warn about)
        _w.simplefilter("ignore", ModelMismatchWarning)
        model = resolve_risk_model(dist, shield_kw.get("risk_model"), feedback_safe=True, what="the shields")
    return law, model.name, obs
