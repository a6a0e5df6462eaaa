"""Seed sweeps: every combination of env × algorithm × shield × seed, trained and evaluated.

:func:`sweep` (``agents.run_sweep``) trains each run with :func:`agents.train` and evaluates it with
:func:`agents.evaluate_certified_safety`, serially or as one Ray task per run, and writes
:func:`summarize_sweep`'s ``summary.json``, ``summary.md`` and plots into ``out``.

Layout of ``out``::

    out/<configuration>/seed<k>/   a run folder like sreach-train's (run.json, model.zip,
                                   vecnormalize.pkl, episodes.csv, progress.csv, TensorBoard
                                   events) plus sweep_run.json (the run's spec), eval.json
                                   (the evaluation row) and evaluations.jsonl (sreach-plot);
                                   a failed run holds sweep_run.json and error.json instead
    out/summary.json, summary.md, learning_curves.png, safety_vs_return.png

A *configuration* is everything but the seed (env and env kwargs, algorithm, shield and its
settings, the shield-aware penalty, the budgets, extra ``train`` keywords); its folder name is
:attr:`SweepConfig.key`.

Reproducible
    A run depends on its spec only: training on the CPU with one torch thread (also during the
    evaluation), ``seed`` for the envs and the algorithm, evaluation episode i reset with
    ``EVAL_SEED_BASE + seed * episodes + i`` (disjoint blocks per seed; the same starts and
    disturbances for every configuration of that seed: common random numbers), deterministic
    actions, behind the shield the run trained behind. A Ray task runs the same function as the
    serial loop, so a sweep gives the same numbers serially and on Ray (wall times aside).

Resumable
    A run folder appears complete or not at all: a run is written into ``out/.staging/`` (on a
    Ray worker: a local temporary folder whose files come back with the task's result) and
    moved into place with ``os.replace`` once ``run.json`` and ``eval.json`` are written. A
    rerun skips complete runs and retries failed (``error.json``) and unfinished ones, so an
    interrupted sweep (Ctrl-C, a killed worker: Ray retries a task whose worker died, up to
    ``max_retries`` times) loses no finished run. The summary is rebuilt from the run folders
    alone (:func:`summarize_sweep`, ``sreach-sweep --summary-only``).

Failures
    An exception in a run (a bad ``train`` keyword, a solver error) is caught in its task; its
    traceback goes to the run's ``error.json``, the summary lists it, and the other runs finish.

Across seeds
    Each metric's mean over the seeds with a **95 % Student-t interval**, mean ± t(0.975, n − 1)
    · s / √n (:func:`t_interval`; clipped to [0, 1] for rates); one seed: the value, no interval. Metrics: evaluation
    safety rate, return, interventions per step, mean reset certificate, training-time
    violation rate (:func:`agents.training.training_safety`: behind a certified shield within
    the mean reset budget 1 − α up to sampling error; a run where it is not is flagged) and
    wall time.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
import time
import traceback
import warnings
from dataclasses import asdict, dataclass, field
from typing import Any, Callable, Dict, Iterable, List, Mapping, Optional, Sequence, Tuple, Union

__all__ = [
    "SweepConfig",
    "SweepRun",
    "sweep",
    "run_sweep",
    "sweep_grid",
    "parse_seeds",
    "parse_shield",
    "execute_run",
    "summarize_sweep",
    "t_interval",
    "is_complete",
    "SWEEP_FORMAT",
    "SPEC_FILE",
    "EVAL_FILE",
    "ERROR_FILE",
    "SUMMARY_JSON",
    "SUMMARY_MD",
    "METRICS",
    "EVAL_SEED_BASE",
    "AWARE_SUFFIX",
    "DEFAULT_AWARE_PENALTY",
    "DEFAULT_AWARE_COST",
]

#: Version of the files a sweep writes (``sweep_run.json``, ``summary.json``).
SWEEP_FORMAT = 1
SPEC_FILE = "sweep_run.json"
EVAL_FILE = "eval.json"
ERROR_FILE = "error.json"
SUMMARY_JSON = "summary.json"
SUMMARY_MD = "summary.md"
LEARNING_CURVES_PNG = "learning_curves.png"
SAFETY_RETURN_PNG = "safety_vs_return.png"
#: Where runs are written before they are moved into place (inside ``out``).
STAGING = ".staging"
#: Evaluation episode i of seed s is reset with ``EVAL_SEED_BASE + s * episodes + i``.
EVAL_SEED_BASE = 10_000
#: A shield name with this suffix (``"auto+aware"``) trains shield-aware.
AWARE_SUFFIX = "+aware"
#: λ and c of a shield-aware entry unless given (those of ``sreach-demo``).
DEFAULT_AWARE_PENALTY = 1.0
DEFAULT_AWARE_COST = 0.1
#: Training and evaluation run on the CPU with one torch thread (a GPU or more threads could
#: change the numbers, and a Ray worker may have no GPU).
DEVICE = "cpu"
TORCH_THREADS = 1
#: Evaluation streams per run (``evaluate_certified_safety(n_envs=...)``).
EVAL_N_ENVS = 16
#: Confidence of the across-seed interval.
CONFIDENCE = 0.95
#: How summary.md and summary.json name the interval.
INTERVAL = ("95 % Student-t interval across seeds: mean ± t(0.975, n − 1) · s / √n over the n seeds, "
            "clipped to [0, 1] for rates (one seed: its value, no interval)")
#: (key in a run's row, column name): the metrics averaged across seeds.
METRICS: Tuple[Tuple[str, str], ...] = (
    ("eval_safety", "eval safety"),
    ("eval_return", "return"),
    ("interventions_per_step", "interv/step"),
    ("certificate_mean", "certificate"),
    ("training_violation_rate", "train viol."),
    ("wall_s", "wall s"),
)
#: Where each metric lives: its across-seed interval is clipped to this range.
METRIC_BOUNDS: Dict[str, Tuple[float, float]] = {
    "eval_safety": (0.0, 1.0), "eval_return": (-math.inf, math.inf), "interventions_per_step": (0.0, 1.0),
    "certificate_mean": (0.0, 1.0), "training_violation_rate": (0.0, 1.0), "wall_s": (0.0, math.inf)}
#: Fields of summary.json that are timings (they differ between two identical sweeps).
TIMING_KEYS = ("wall_s", "train_wall_s", "eval_wall_s", "shield_ms_per_step", "invocation")

Progress = Optional[Callable[[Dict[str, Any]], None]]


# ------------------------------------------------------------------------------ what to run
@dataclass(frozen=True)
class SweepConfig:
    """One configuration of a sweep: everything but the seed.

    Parameters
    ----------
    env_id : str
        A registered env id.
    algo : {"ppo", "sac", "ppo-lagrangian"}
    shield : str or None
        ``None`` / ``"none"``, ``"auto"`` (``ShieldWrapper``'s per-env choice) or a method name.
    intervention_penalty, intervention_cost : float
        Shield-aware training (λ, c of :class:`agents.penalties.InterventionPenalty`); need a shield.
    timesteps, episodes : int
        Training budget and evaluation episodes.
    alpha, reset_budget : optional
        Shield settings (``None``: ``ShieldWrapper``'s defaults).
    env_kwargs : dict
        ``gym.make`` kwargs.
    train_kwargs : dict
        Extra :func:`agents.train` keywords (algorithm kwargs such as ``n_steps``, PPO-Lagrangian's
        ``cost_limit``); checked only when the run trains (a bad one fails that run, not the sweep).
    """

    env_id: str = "sreach_gym/CwhRendezvous-v0"
    algo: str = "ppo"
    shield: Optional[str] = None
    intervention_penalty: float = 0.0
    intervention_cost: float = 0.0
    timesteps: int = 20_000
    episodes: int = 1000
    alpha: Optional[float] = None
    reset_budget: Optional[str] = None
    env_kwargs: Mapping[str, Any] = field(default_factory=dict, hash=False)
    train_kwargs: Mapping[str, Any] = field(default_factory=dict, hash=False)

    def __post_init__(self) -> None:
        from .training import _check_algo

        object.__setattr__(self, "algo", _check_algo(self.algo))
        object.__setattr__(self, "shield", None if self.shield in (None, "none", "") else str(self.shield))
        object.__setattr__(self, "timesteps", int(self.timesteps))
        object.__setattr__(self, "episodes", int(self.episodes))
        object.__setattr__(self, "intervention_penalty", float(self.intervention_penalty))
        object.__setattr__(self, "intervention_cost", float(self.intervention_cost))
        object.__setattr__(self, "env_kwargs", dict(self.env_kwargs))
        object.__setattr__(self, "train_kwargs", dict(self.train_kwargs))
        if self.timesteps < 1 or self.episodes < 1:
            raise ValueError(f"timesteps, episodes: expected positive integers, got {self.timesteps}, {self.episodes}")
        if self.intervention_penalty < 0 or self.intervention_cost < 0:
            raise ValueError("intervention_penalty, intervention_cost: expected numbers >= 0")
        if self.shield is None:
            if self.aware:
                raise ValueError("intervention_penalty / intervention_cost: need a shield (nothing intervenes without one)")
            if self.alpha is not None or self.reset_budget is not None:
                raise ValueError("alpha / reset_budget: shield settings given without a shield")

    @property
    def aware(self) -> bool:
        """Shield-aware training (a positive intervention penalty or cost)."""
        return self.intervention_penalty > 0 or self.intervention_cost > 0

    @property
    def shield_kwargs(self) -> Optional[Dict[str, Any]]:
        """The ``ShieldWrapper`` kwargs of the shield (``None`` without one)."""
        if self.shield is None:
            return None
        kw: Dict[str, Any] = {"method": self.shield}
        if self.alpha is not None:
            kw["alpha"] = float(self.alpha)
        if self.reset_budget is not None:
            kw["reset_budget"] = self.reset_budget
        return kw

    @property
    def label(self) -> str:
        """How tables and plots name the configuration, e.g. ``"PPO, auto shield-aware (λ=1, c=0.1)"``."""
        from .training import ALGO_LABELS

        shield = "no shield" if self.shield is None else f"{self.shield} shield"
        if self.aware:
            shield += f"-aware (λ={self.intervention_penalty:g}, c={self.intervention_cost:g})"
        extra = [f"alpha={self.alpha:g}"] if self.alpha is not None else []
        extra += [f"reset_budget={self.reset_budget}"] if self.reset_budget is not None else []
        extra += [f"{k}={v}" for k, v in sorted(self.env_kwargs.items())]
        extra += [f"{k}={v}" for k, v in sorted(self.train_kwargs.items())]
        env = self.env_id.split("/")[-1]
        return f"{ALGO_LABELS[self.algo]}, {shield}" + (f" [{', '.join(extra)}]" if extra else "") + f" ({env})"

    @property
    def key(self) -> str:
        """The configuration's folder name: readable, plus a short hash of the settings that the
        readable part leaves out (alpha, reset budget, env and train kwargs, non-default λ / c)."""
        import hashlib

        env = self.env_id.split("/")[-1]
        shield = self.shield or "none"
        parts = [env, self.algo, shield + ("-aware" if self.aware else ""), f"t{self.timesteps}", f"e{self.episodes}"]
        rest = {k: v for k, v in self.as_dict().items() if k not in ("env_id", "algo", "shield", "timesteps", "episodes")}
        penalty = (self.intervention_penalty, self.intervention_cost)
        plain = (self.alpha is None and self.reset_budget is None and not self.env_kwargs and not self.train_kwargs
                 and penalty in ((0.0, 0.0), (DEFAULT_AWARE_PENALTY, DEFAULT_AWARE_COST)))
        if not plain:
            parts.append(hashlib.sha1(json.dumps(rest, sort_keys=True, default=str).encode()).hexdigest()[:8])
        return "_".join(p.replace("/", "-").replace(" ", "") for p in parts)

    def as_dict(self) -> Dict[str, Any]:
        """JSON-ready fields (what ``sweep_run.json`` records)."""
        return asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> "SweepConfig":
        return cls(**{k: d[k] for k in cls.__dataclass_fields__ if k in d})


@dataclass(frozen=True)
class SweepRun:
    """One run: a configuration and a seed."""

    config: SweepConfig
    seed: int

    @property
    def name(self) -> str:
        """The run folder relative to ``out``: ``<configuration key>/seed<k>``."""
        return f"{self.config.key}/seed{int(self.seed)}"

    @property
    def eval_seed(self) -> int:
        return EVAL_SEED_BASE + int(self.seed) * self.config.episodes

    def spec(self) -> Dict[str, Any]:
        """What ``sweep_run.json`` holds: the run as plain JSON (a task's only argument)."""
        return {"format": SWEEP_FORMAT, "name": self.name, "label": self.config.label, "config": self.config.as_dict(),
                "seed": int(self.seed), "eval_seed": self.eval_seed, "eval_n_envs": EVAL_N_ENVS,
                "deterministic": True, "device": DEVICE, "torch_num_threads": TORCH_THREADS}


def parse_seeds(text: str) -> List[int]:
    """``"0-9"``, ``"0,3,7"`` or a mix (``"0-2,5"``) → sorted distinct seeds.

    Raises
    ------
    ValueError
        On anything else, e.g. ``"3-1"`` or ``"a"``.
    """
    seeds = set()
    for part in str(text).split(","):
        part = part.strip()
        try:
            if "-" in part[1:]:  # a range (a leading '-' is a negative seed)
                i = part.index("-", 1)
                lo, hi = int(part[:i]), int(part[i + 1:])
                if hi < lo:
                    raise ValueError
                seeds.update(range(lo, hi + 1))
            else:
                seeds.add(int(part))
        except ValueError:
            raise ValueError(f"seeds: expected a range like 0-9 or a list like 0,3,7, got {text!r}") from None
    return sorted(seeds)


def parse_shield(entry: str) -> Tuple[Optional[str], bool]:
    """``"auto+aware"`` → ``("auto", True)``; ``"none"`` → ``(None, False)``."""
    entry = str(entry).strip()
    aware = entry.endswith(AWARE_SUFFIX)
    method = entry[: -len(AWARE_SUFFIX)] if aware else entry
    if aware and method in ("none", ""):
        raise ValueError(f"shield: {entry!r}: shield-aware training needs a shield (e.g. auto{AWARE_SUFFIX})")
    return (None if method == "none" else method), aware


def sweep_grid(envs: Union[str, Sequence[str]] = "sreach_gym/CwhRendezvous-v0",
               algos: Union[str, Sequence[str]] = "ppo",
               shields: Union[str, Sequence[str]] = ("none", "chance-open"),
               *, timesteps: int = 20_000, episodes: int = 1000, intervention_penalty: float = DEFAULT_AWARE_PENALTY,
               intervention_cost: float = DEFAULT_AWARE_COST, alpha: Optional[float] = None,
               reset_budget: Optional[str] = None, env_kwargs: Optional[Mapping[str, Any]] = None,
               train_kwargs: Optional[Mapping[str, Any]] = None) -> List[SweepConfig]:
    """Every combination of ``envs`` × ``algos`` × ``shields`` as :class:`SweepConfig` objects.

    A shield entry is ``"none"``, ``"auto"``, a method name, or one of those with the suffix
    ``"+aware"`` (shield-aware training with ``intervention_penalty`` λ and
    ``intervention_cost`` c; default the demo's λ = 1, c = 0.1). ``alpha`` and
    ``reset_budget`` apply to the shielded entries.
    """
    envs, algos, shields = ([v] if isinstance(v, str) else list(v) for v in (envs, algos, shields))
    configs = []
    for env in envs:
        for algo in algos:
            for entry in shields:
                method, aware = parse_shield(entry)
                configs.append(SweepConfig(
                    env_id=env, algo=algo, shield=method, timesteps=timesteps, episodes=episodes,
                    intervention_penalty=intervention_penalty if aware else 0.0,
                    intervention_cost=intervention_cost if aware else 0.0,
                    alpha=alpha if method is not None else None, reset_budget=reset_budget if method is not None else None,
                    env_kwargs=env_kwargs or {}, train_kwargs=train_kwargs or {}))
    return configs


# ------------------------------------------------------------------------------ one run
def execute_run(spec: Mapping[str, Any], run_dir: str, final_dir: Optional[str] = None) -> Dict[str, Any]:
    """Train and evaluate one run into ``run_dir`` (what the serial loop and a Ray task run).

    Writes the run folder of :func:`agents.train` plus ``sweep_run.json``, ``eval.json`` and
    ``evaluations.jsonl``. ``final_dir``: where the folder will live (recorded in ``run.json``
    as ``tensorboard_log`` instead of the staging folder). Exceptions propagate.

    Returns
    -------
    dict
        The evaluation record (``eval.json``).
    """
    from .evaluation import evaluate_certified_safety
    from .training import RUN_FILE, load_model, read_run, torch_threads, train

    t0 = time.perf_counter()
    config = SweepConfig.from_dict(spec["config"])
    os.makedirs(run_dir, exist_ok=True)
    _write_json(os.path.join(run_dir, SPEC_FILE), dict(spec))
    with torch_threads(int(spec.get("torch_num_threads", TORCH_THREADS))):
        model = train(config.env_id, config.algo, shield=config.shield_kwargs, total_timesteps=config.timesteps,
                      seed=int(spec["seed"]), log_dir=run_dir, env_kwargs=config.env_kwargs,
                      torch_num_threads=int(spec.get("torch_num_threads", TORCH_THREADS)),
                      device=spec.get("device", DEVICE), intervention_penalty=config.intervention_penalty,
                      intervention_cost=config.intervention_cost, **config.train_kwargs)
        model.get_env().close()
        t_train = time.perf_counter() - t0
        run = read_run(run_dir)
        if final_dir is not None and run.get("tensorboard_log") is not None:  # not the staging folder
            run["tensorboard_log"] = os.path.abspath(final_dir)
            _write_json(os.path.join(run_dir, RUN_FILE), run)
        trained = load_model(run_dir, device=spec.get("device", DEVICE))  # what the folder holds
        row = evaluate_certified_safety(config.env_id, trained, shield=run["shield"], episodes=config.episodes,
                                        seed=int(spec["eval_seed"]), n_envs=int(spec.get("eval_n_envs", EVAL_N_ENVS)),
                                        deterministic=bool(spec.get("deterministic", True)), warn=False,
                                        **config.env_kwargs)
    record = dict(row.as_dict(), env_kwargs=config.env_kwargs, shield_settings=run["shield"],
                  deterministic=bool(spec.get("deterministic", True)), n_envs=int(spec.get("eval_n_envs", EVAL_N_ENVS)),
                  executor="serial", sources={"policy": "sweep"}, train_wall_s=t_train,
                  eval_wall_s=time.perf_counter() - t0 - t_train, run_wall_s=time.perf_counter() - t0)
    with open(os.path.join(run_dir, "evaluations.jsonl"), "a") as f:  # sreach-plot RUN_DIR draws it
        f.write(json.dumps(record) + "\n")
    _write_json(os.path.join(run_dir, EVAL_FILE), record)  # last: the run is complete
    return record


def _error_record(exc: BaseException, tb: Optional[str] = None) -> Dict[str, Any]:
    return {"type": type(exc).__name__, "message": str(exc).strip().splitlines()[0] if str(exc).strip() else "",
            "traceback": tb if tb is not None else "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))}


def _task(spec: Dict[str, Any], final_dir: str) -> Dict[str, Any]:
    """A Ray task: run ``spec`` in a local temporary folder and return its files (so it works on
    a cluster whose workers do not share ``out``), or the error."""
    tmp = tempfile.mkdtemp(prefix="sreach-sweep-")
    try:
        try:
            execute_run(spec, tmp, final_dir)
        except Exception as exc:  # the run failed: report it, let the others go on
            return {"error": _error_record(exc)}
        files = {}
        for root, _, names in os.walk(tmp):
            for name in names:
                path = os.path.join(root, name)
                with open(path, "rb") as f:
                    files[os.path.relpath(path, tmp)] = f.read()
        return {"files": files}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


# ------------------------------------------------------------------------------ the folder
def _write_json(path: str, obj: Any) -> None:
    """Write JSON atomically (a temporary file, then ``os.replace``)."""
    tmp = f"{path}.tmp-{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=2, default=str)
    os.replace(tmp, path)


def _read_json(path: str) -> Optional[Any]:
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError):
        return None


def is_complete(run_dir: str) -> bool:
    """Whether ``run_dir`` holds a finished run (``sweep_run.json``, ``run.json`` and ``eval.json``)."""
    return all(os.path.isfile(os.path.join(run_dir, f)) for f in (SPEC_FILE, "run.json", EVAL_FILE))


def _staging(out: str, run: SweepRun) -> str:
    path = os.path.join(out, STAGING, run.name.replace("/", "__"))
    shutil.rmtree(path, ignore_errors=True)
    os.makedirs(path)
    return path


def _put_in_place(out: str, run: SweepRun, staged: str) -> None:
    """Move a complete staged run to ``out/<name>`` (replacing a failed or unfinished one)."""
    final = os.path.join(out, run.name)
    os.makedirs(os.path.dirname(final), exist_ok=True)
    if os.path.lexists(final):
        shutil.rmtree(final)
    os.replace(staged, final)


def _record_failure(out: str, run: SweepRun, error: Dict[str, Any]) -> None:
    final = os.path.join(out, run.name)
    if os.path.lexists(final):
        shutil.rmtree(final)
    os.makedirs(final)
    _write_json(os.path.join(final, SPEC_FILE), run.spec())
    _write_json(os.path.join(final, ERROR_FILE), error)


def _install_files(out: str, run: SweepRun, files: Mapping[str, bytes]) -> None:
    staged = _staging(out, run)
    for rel, data in files.items():
        path = os.path.join(staged, rel)
        os.makedirs(os.path.dirname(path), exist_ok=True)
        with open(path, "wb") as f:
            f.write(data)
    if not is_complete(staged):
        raise RuntimeError(f"{run.name}: the task returned an incomplete run folder")
    _put_in_place(out, run, staged)


def _check_existing(out: str, runs: Sequence[SweepRun]) -> None:
    """``ValueError`` when ``out`` holds a run of the same name made with other settings."""
    for run in runs:
        spec = _read_json(os.path.join(out, run.name, SPEC_FILE))
        if spec is None or not is_complete(os.path.join(out, run.name)):
            continue
        want = run.spec()
        if spec.get("config") != json.loads(json.dumps(want["config"], default=str)) or spec.get("seed") != want["seed"]:
            raise ValueError(f"out: {os.path.join(out, run.name)} holds a run with other settings "
                             f"({spec.get('config')}); use another out folder")


# ------------------------------------------------------------------------------ the sweep
def sweep(configs: Union[SweepConfig, Sequence[SweepConfig]], seeds: Union[str, Iterable[int]], out: str, *,
          executor: Optional[str] = None, ray_address: Optional[str] = None, workers: Optional[int] = None,
          progress: bool = True, plots: bool = True, on_run: Progress = None) -> Dict[str, Any]:
    """Train and evaluate every configuration × seed, then write the summary.

    Parameters
    ----------
    configs : SweepConfig or sequence of SweepConfig
        E.g. :func:`sweep_grid`'s product, or a hand-made list (PPO with shields none / auto /
        auto shield-aware next to PPO-Lagrangian unshielded).
    seeds : str or iterable of int
        ``"0-4"``, ``"0,3,7"`` (:func:`parse_seeds`) or integers.
    out : str
        The sweep folder (see the module docstring). Finished runs already there are skipped.
    executor : None, "serial" or "ray"
        Serial in this process (default), or one Ray task (1 CPU) per run: the running Ray
        instance when ``ray.is_initialized()``, else ``ray.init(address=ray_address)`` (``None``:
        a new local instance with ``workers`` CPUs, shut down at the end).
    ray_address : str, optional
        An existing Ray cluster (``"auto"``, ``"host:port"``, ``"ray://..."``).
    workers : int, optional
        CPUs of a new local Ray instance (default: all).
    progress : bool
        A tqdm bar over runs.
    plots : bool
        Write the plots with the summary.
    on_run : callable, optional
        Called with ``{"name", "status", "error"}`` after each run this call executes.

    Returns
    -------
    dict
        The summary (:func:`summarize_sweep`), with ``invocation`` (what this call ran: runs
        executed, skipped, failed; executor; wall seconds).

    Raises
    ------
    KeyboardInterrupt
        Re-raised after writing the summary of what is finished (a rerun completes the sweep).
    """
    t0 = time.perf_counter()
    configs = [configs] if isinstance(configs, SweepConfig) else list(configs)
    seeds = parse_seeds(seeds) if isinstance(seeds, str) else sorted({int(s) for s in seeds})
    if not configs or not seeds:
        raise ValueError("configs, seeds: expected at least one configuration and one seed")
    if executor not in (None, "serial", "ray"):
        raise ValueError(f"executor: expected None, 'serial' or 'ray', got {executor!r}")
    if ray_address is not None and executor != "ray":
        raise ValueError(f"ray_address: only used with executor='ray', got executor={executor!r}")
    runs = [SweepRun(c, s) for c in configs for s in seeds]
    names = [r.name for r in runs]
    if len(set(names)) != len(names):
        raise ValueError("configs: the same configuration is listed twice")
    os.makedirs(out, exist_ok=True)
    _check_existing(out, runs)
    todo = [r for r in runs if not is_complete(os.path.join(out, r.name))]
    # a shielded step costs a few unshielded ones: start those first (the results do not depend on the order)
    todo.sort(key=lambda r: -r.config.timesteps * (4 if r.config.shield else 1))
    stats = {"executor": executor or "serial", "runs": len(runs), "skipped": len(runs) - len(todo), "executed": 0,
             "failed": 0, "interrupted": False}
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(runs), initial=len(runs) - len(todo), desc="sweep", unit="run")

    def done(run: SweepRun, error: Optional[Dict[str, Any]]) -> None:
        stats["executed"] += 1
        stats["failed"] += error is not None
        if bar is not None:
            bar.update(1)
            bar.set_postfix(failed=stats["failed"])
        if on_run is not None:
            on_run({"name": run.name, "status": "failed" if error else "complete", "error": error})

    try:
        if executor == "ray":
            _run_ray(out, todo, done, workers, ray_address)
        else:
            _run_serial(out, todo, done)
    except KeyboardInterrupt:
        stats["interrupted"] = True
        raise
    finally:
        if bar is not None:
            bar.close()
        shutil.rmtree(os.path.join(out, STAGING), ignore_errors=True)
        stats["wall_s"] = time.perf_counter() - t0
        summary = summarize_sweep(out, runs=runs, plots=plots, invocation=stats)
    return summary


#: :func:`sweep` as ``agents`` exports it (``agents.sweep`` is this module).
run_sweep = sweep


def _run_serial(out: str, todo: Sequence[SweepRun], done: Callable) -> None:
    for run in todo:
        staged = _staging(out, run)
        try:
            execute_run(run.spec(), staged, os.path.join(out, run.name))
        except Exception as exc:  # the run failed: report it, let the others go on
            shutil.rmtree(staged, ignore_errors=True)
            error = _error_record(exc)
            _record_failure(out, run, error)
            done(run, error)
            continue
        _put_in_place(out, run, staged)
        done(run, None)


def _run_ray(out: str, todo: Sequence[SweepRun], done: Callable, workers: Optional[int],
             address: Optional[str]) -> None:
    from .distributed import import_ray

    ray = import_ray(local=address is None)
    started = not ray.is_initialized()
    if started:
        kw = {"num_cpus": int(workers)} if address is None and workers else {}
        ray.init(address=address, include_dashboard=False, log_to_driver=False, **kw)
    pending: Dict[Any, SweepRun] = {}
    try:
        task = ray.remote(num_cpus=1, max_retries=3)(_task)  # retried when its worker dies
        pending = {task.remote(run.spec(), os.path.abspath(os.path.join(out, run.name))): run for run in todo}
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            run = pending.pop(ready[0])
            try:
                result = ray.get(ready[0])
            except Exception as exc:  # the task itself failed (its worker died every try, ...)
                result = {"error": _error_record(exc)}
            error = result.get("error")
            if error is None:
                try:
                    _install_files(out, run, result["files"])
                except Exception as exc:
                    error = _error_record(exc)
            if error is not None:
                _record_failure(out, run, error)
            done(run, error)
    except KeyboardInterrupt:
        for ref in pending:
            try:
                ray.cancel(ref, force=True)
            except Exception:  # (already finished, or the cluster is going away)
                pass
        raise
    finally:
        if started:
            ray.shutdown()


# ------------------------------------------------------------------------------ the summary
def t_interval(values: Iterable[Optional[float]], confidence: float = CONFIDENCE,
               bounds: Tuple[float, float] = (-math.inf, math.inf)) -> Dict[str, Any]:
    """Mean and Student-t interval of ``values`` (``None`` / NaN skipped).

    Parameters
    ----------
    values : iterable of float or None
    confidence : float
    bounds : (float, float)
        The range the quantity lives in (a rate: (0, 1)); the interval is clipped to it (with
        few seeds the t interval of a rate easily reaches past 0 or 1).

    Returns
    -------
    dict
        ``mean``, ``ci_low``, ``ci_high`` (mean ± t((1 + confidence) / 2, n − 1) · s / √n, clipped
        to ``bounds``; ``None`` for fewer than two values), ``std`` (sample standard deviation,
        ``None`` for n < 2), ``n``.
    """
    from scipy import stats

    vals = [float(v) for v in values if v is not None and math.isfinite(float(v))]
    n = len(vals)
    if n == 0:
        return {"mean": None, "ci_low": None, "ci_high": None, "std": None, "n": 0}
    mean = math.fsum(vals) / n
    if n == 1:
        return {"mean": mean, "ci_low": None, "ci_high": None, "std": None, "n": 1}
    std = math.sqrt(math.fsum((v - mean) ** 2 for v in vals) / (n - 1))
    half = float(stats.t.ppf(0.5 + confidence / 2, n - 1)) * std / math.sqrt(n)
    lo, hi = bounds
    return {"mean": mean, "ci_low": max(lo, mean - half), "ci_high": min(hi, mean + half), "std": std, "n": n}


def _run_row(out: str, name: str, spec: Dict[str, Any]) -> Dict[str, Any]:
    """One run's row of the summary (from its folder)."""
    folder = os.path.join(out, name)
    row: Dict[str, Any] = {"seed": spec.get("seed"), "run_dir": name}
    if is_complete(folder):
        run, ev = _read_json(os.path.join(folder, "run.json")) or {}, _read_json(os.path.join(folder, EVAL_FILE)) or {}
        row.update(status="complete", eval_safety=ev.get("safety_rate"),
                   eval_safety_ci=[ev.get("safety_ci_low"), ev.get("safety_ci_high")],
                   eval_return=ev.get("mean_return"), interventions_per_step=ev.get("intervention_rate"),
                   certificate_mean=ev.get("certificate_mean"), eval_episodes=ev.get("episodes"),
                   eval_guarantee_violated=ev.get("guarantee_violated"),
                   training_episodes=run.get("training_episodes"), training_violations=run.get("training_violations"),
                   training_violation_rate=run.get("training_violation_rate"),
                   training_violation_budget=run.get("training_violation_budget"),
                   training_violation_lower=run.get("training_violation_lower"),
                   training_guarantee_violated=run.get("training_guarantee_violated"),
                   train_wall_s=ev.get("train_wall_s"), eval_wall_s=ev.get("eval_wall_s"), wall_s=ev.get("run_wall_s"))
    elif os.path.isfile(os.path.join(folder, ERROR_FILE)):
        err = _read_json(os.path.join(folder, ERROR_FILE)) or {}
        row.update(status="failed", error=f"{err.get('type', 'Error')}: {err.get('message', '')}",
                   error_file=f"{name}/{ERROR_FILE}")
    else:
        row.update(status="pending")
    return row


def _scan(out: str) -> Dict[str, Dict[str, Any]]:
    """name → spec of every run folder in ``out`` (those holding a ``sweep_run.json``)."""
    found = {}
    if not os.path.isdir(out):
        return found
    for key in sorted(os.listdir(out)):
        cdir = os.path.join(out, key)
        if key.startswith(".") or not os.path.isdir(cdir):
            continue
        for seed_dir in sorted(os.listdir(cdir)):
            spec = _read_json(os.path.join(cdir, seed_dir, SPEC_FILE))
            if isinstance(spec, dict) and "config" in spec:
                found[f"{key}/{seed_dir}"] = spec
    return found


def summarize_sweep(out: str, runs: Optional[Sequence[SweepRun]] = None, *, write: bool = True, plots: bool = True,
                    invocation: Optional[Dict[str, Any]] = None) -> Dict[str, Any]:
    """The sweep's summary, from the run folders in ``out`` alone (and ``runs`` not there yet,
    listed as pending); writes ``summary.json``, ``summary.md`` and the plots when ``write``.

    Configurations come in a fixed order (env, algorithm, no shield first, plain before
    shield-aware), so the summary depends on the folders only. Per configuration: the per-seed rows (complete, failed with their error, pending) and
    each metric of :data:`METRICS` averaged over the complete seeds with a 95 % Student-t
    interval (:func:`t_interval`), the runs whose training-time violations exceed their
    budget (``training_flagged``) and those whose evaluation refutes the certificate
    (``eval_flagged``).
    """
    specs = {run.name: run.spec() for run in runs or ()}  # (pending ones: not in out yet)
    specs.update(_scan(out))  # what the folders say
    by_config: Dict[str, List[Tuple[str, Dict[str, Any]]]] = {}
    for name, spec in specs.items():
        by_config.setdefault(name.split("/")[0], []).append((name, spec))
    configurations = []
    for key, members in sorted(by_config.items(), key=lambda kv: _config_order(kv[0], kv[1][0][1]["config"])):
        members.sort(key=lambda m: int(m[1].get("seed", 0)))
        rows = [_run_row(out, name, spec) for name, spec in members]
        ok = [r for r in rows if r["status"] == "complete"]
        config = members[0][1]["config"]
        configurations.append({
            "key": key, "label": members[0][1].get("label", key), "config": config,
            "shielded": config.get("shield") is not None,
            "seeds": [r["seed"] for r in ok], "runs": rows,
            "mean": {m: t_interval((r.get(m) for r in ok), bounds=METRIC_BOUNDS[m]) for m, _ in METRICS},
            "training_violations": sum(int(r["training_violations"] or 0) for r in ok),
            "training_episodes": sum(int(r["training_episodes"] or 0) for r in ok),
            "training_flagged": [r["seed"] for r in ok if r.get("training_guarantee_violated")],
            "eval_flagged": [r["seed"] for r in ok if r.get("eval_guarantee_violated")],
            "failed": [r["seed"] for r in rows if r["status"] == "failed"],
            "pending": [r["seed"] for r in rows if r["status"] == "pending"],
        })
    all_rows = [r for c in configurations for r in c["runs"]]
    summary = {
        "format": SWEEP_FORMAT, "interval": INTERVAL, "confidence": CONFIDENCE,
        "metrics": dict(METRICS),
        "runs_total": len(all_rows), "runs_complete": sum(r["status"] == "complete" for r in all_rows),
        "runs_failed": sum(r["status"] == "failed" for r in all_rows),
        "runs_pending": sum(r["status"] == "pending" for r in all_rows),
        "configurations": configurations,
    }
    if invocation is not None:
        summary["invocation"] = dict(invocation)
    if write:
        os.makedirs(out, exist_ok=True)
        _write_json(os.path.join(out, SUMMARY_JSON), summary)
        with open(os.path.join(out, SUMMARY_MD + ".tmp"), "w") as f:
            f.write(summary_markdown(summary))
        os.replace(os.path.join(out, SUMMARY_MD + ".tmp"), os.path.join(out, SUMMARY_MD))
        if plots and summary["runs_complete"]:
            plot_sweep(out, summary)
    return summary


def _config_order(key: str, config: Mapping[str, Any]) -> Tuple:
    """Configurations in a fixed order, whatever made the folders: env, algorithm (PPO, SAC,
    PPO-Lagrangian), no shield first, then the shields, plain before shield-aware, then the key."""
    from .training import ALGO_NAMES

    algos = list(ALGO_NAMES)
    algo = config.get("algo")
    aware = bool(config.get("intervention_penalty") or config.get("intervention_cost"))
    return (str(config.get("env_id")), algos.index(algo) if algo in algos else len(algos),
            config.get("shield") is not None, str(config.get("shield")), aware, int(config.get("timesteps", 0)),
            int(config.get("episodes", 0)), key)


def _fmt(v: Optional[float], spec: str = ".3f") -> str:
    return "-" if v is None else format(v, spec)


def _mean_cell(stat: Dict[str, Any], spec: str = ".3f") -> str:
    if stat["mean"] is None:
        return "-"
    if stat["ci_low"] is None:
        return format(stat["mean"], spec)
    return f"{stat['mean']:{spec}} [{stat['ci_low']:{spec}}, {stat['ci_high']:{spec}}]"


def summary_table(summary: Mapping[str, Any]) -> Tuple[List[str], List[List[str]]]:
    """(header, rows) of the across-seed table (what ``sreach-sweep`` prints)."""
    header = ["configuration", "seeds"] + [name for _, name in METRICS] + ["flags"]
    rows = []
    for c in summary["configurations"]:
        flags = []
        if c["training_flagged"]:
            flags.append(f"TRAIN VIOLATED (seeds {', '.join(map(str, c['training_flagged']))})")
        if c["eval_flagged"]:
            flags.append(f"EVAL VIOLATED (seeds {', '.join(map(str, c['eval_flagged']))})")
        if c["failed"]:
            flags.append(f"{len(c['failed'])} failed")
        if c["pending"]:
            flags.append(f"{len(c['pending'])} pending")
        rows.append([c["label"], str(len(c["seeds"]))]
                    + [_mean_cell(c["mean"][m], ".1f" if m == "wall_s" else ".3f") for m, _ in METRICS]
                    + ["; ".join(flags) or "-"])
    return header, rows


def summary_markdown(summary: Mapping[str, Any]) -> str:
    """``summary.md``: the across-seed table, the per-seed rows, the failed and pending runs."""
    lines = ["# Sweep summary", ""]
    lines.append(f"{len(summary['configurations'])} configurations, {summary['runs_complete']} of "
                 f"{summary['runs_total']} runs complete, {summary['runs_failed']} failed, "
                 f"{summary['runs_pending']} pending.")
    lines += ["", f"Across seeds: mean and {summary['interval']}.", ""]
    header, rows = summary_table(summary)
    lines += _md_table(header, rows)
    lines += ["", "- **eval safety**: fraction of evaluation episodes that stayed in the tube (deterministic "
              "actions, behind the shield the run trained behind; episode seeds 10000 + seed · episodes + i, the "
              "same for every configuration of a seed); **certificate**: the mean reset certificate the shield "
              "claimed on them; **interv/step**: shield interventions per step.",
              "- **train viol.**: fraction of *training* episodes (sampled actions, all of training) that left "
              "the tube (in cost mode: had a cost). Behind a certified shield it stays within the mean reset "
              "budget (1 − α for certified starts with reset_budget='alpha') up to sampling error; a run is flagged "
              "TRAIN VIOLATED when the one-sided 99.9 % Clopper–Pearson lower bound of its rate exceeds its budget "
              "(agents.training.training_safety). Without a shield nothing bounds it.",
              "- **wall s**: seconds of one run (training + evaluation, on one CPU core)."]
    flagged = [(c["label"], s) for c in summary["configurations"] for s in c["training_flagged"]]
    lines += ["", "Training-time guarantee: " + ("**FLAGGED** runs: " + "; ".join(f"{l} seed {s}" for l, s in flagged)
                                                 if flagged else "no shielded run exceeded its budget beyond sampling error.")]
    lines += ["", "## Per seed", ""]
    for c in summary["configurations"]:
        lines += [f"### {c['label']}", "", f"`{c['key']}`", ""]
        head = ["seed", "status", "eval safety [95% CP]", "return", "interv/step", "certificate",
                "train viol. (k/n, budget)", "wall s", "run"]
        body = []
        for r in c["runs"]:
            if r["status"] != "complete":
                body.append([str(r["seed"]), r["status"], r.get("error", "-"), "", "", "", "", "", f"`{r['run_dir']}`"])
                continue
            lo, hi = r["eval_safety_ci"]
            viol = "-" if r["training_violation_rate"] is None else (
                f"{r['training_violation_rate']:.3f} ({r['training_violations']}/{r['training_episodes']}"
                + (f", {r['training_violation_budget']:.3f}" if r["training_violation_budget"] is not None else "")
                + ")" + (" VIOLATED" if r["training_guarantee_violated"] else ""))
            safety = f"{r['eval_safety']:.3f} [{lo:.3f}, {hi:.3f}]" + (" VIOLATED" if r["eval_guarantee_violated"] else "")
            body.append([str(r["seed"]), "ok", safety, _fmt(r["eval_return"]), _fmt(r["interventions_per_step"]),
                         _fmt(r["certificate_mean"]), viol, _fmt(r["wall_s"], ".1f"), f"`{r['run_dir']}`"])
        lines += _md_table(head, body) + [""]
    failed = [r for c in summary["configurations"] for r in c["runs"] if r["status"] == "failed"]
    if failed:
        lines += ["## Failed runs", ""]
        lines += [f"- `{r['run_dir']}`: {r['error']} (traceback in `{r['error_file']}`)" for r in failed]
        lines += ["", "A rerun of the sweep retries them.", ""]
    pending = [r for c in summary["configurations"] for r in c["runs"] if r["status"] == "pending"]
    if pending:
        lines += ["## Pending runs", "", "Not finished (interrupted, or not started yet): rerun the sweep to complete them.", ""]
        lines += [f"- `{r['run_dir']}`" for r in pending] + [""]
    lines += ["Plots: `learning_curves.png` (training, across-seed mean with its 95 % t band), "
              "`safety_vs_return.png` (evaluation, across-seed means with 95 % t intervals; dots: seeds).", ""]
    return "\n".join(lines)


def _md_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> List[str]:
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(str(c).replace("|", "/") for c in row) + " |" for row in rows]
    return out


# ------------------------------------------------------------------------------ plots
def _band(curves, confidence: float = CONFIDENCE):
    """Across-seed mean and Student-t band of curves on a common grid (NaN where < 2 seeds)."""
    import numpy as np
    from scipy import stats

    y = np.asarray(curves, dtype=float)
    n = np.isfinite(y).sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # (all-NaN columns: no seed there yet)
        mean = np.nanmean(y, axis=0)
        sd = np.nanstd(y, axis=0, ddof=1)
        half = np.where(n >= 2, stats.t.ppf(0.5 + confidence / 2, np.maximum(n - 1, 1)) * sd / np.sqrt(np.maximum(n, 1)), np.nan)
    return mean, mean - half, mean + half


def plot_sweep(out: str, summary: Mapping[str, Any]) -> List[str]:
    """``learning_curves.png`` and ``safety_vs_return.png`` in ``out`` (matplotlib, Agg).

    Learning curves: per configuration, each seed's trailing mean over its training episodes
    (return, safety rate) and its cumulative training violation rate, read on a common grid of
    timesteps; the line is the across-seed mean, the band its 95 % Student-t interval (shielded
    configurations: the dashed line is the mean reset budget). Safety vs return: per
    configuration, the across-seed means of the evaluation return and safety rate with their 95 %
    t intervals; small dots are the seeds.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from .callbacks import read_episodes, rolling
    from .training import episode_violated

    configs = [c for c in summary["configurations"] if c["seeds"]]
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    for j, c in enumerate(configs):
        color = colors[j % len(colors)]
        grid = np.linspace(0, c["config"]["timesteps"], 61)[1:]
        curves: Dict[str, List[np.ndarray]] = {"return": [], "episode_safe": [], "violations": []}
        for r in c["runs"]:
            if r["status"] != "complete":
                continue
            eps = read_episodes(os.path.join(out, r["run_dir"]))
            if not eps:
                continue
            ts = np.array([e["timesteps"] for e in eps])
            idx = np.searchsorted(ts, grid, side="right") - 1
            w = max(1, min(100, len(eps) // 5 or 1))
            viol = np.cumsum([episode_violated(e) for e in eps]) / np.arange(1, len(eps) + 1)
            for name, series in (("return", rolling([e["return"] for e in eps], w)),
                                 ("episode_safe", rolling([e["episode_safe"] for e in eps], w)),
                                 ("violations", viol)):
                curves[name].append(np.where(idx >= 0, np.asarray(series)[np.maximum(idx, 0)], np.nan))
        for ax, name in zip(axes, ("return", "episode_safe", "violations")):
            if not curves[name]:
                continue
            mean, lo, hi = _band(curves[name])
            ax.plot(grid, mean, color=color, label=f"{c['label']} (n={len(curves[name])})")
            ax.fill_between(grid, lo, hi, color=color, alpha=0.2, lw=0)
        budget = t_interval(r.get("training_violation_budget") for r in c["runs"] if r["status"] == "complete")["mean"]
        if budget is not None:
            axes[2].axhline(budget, color=color, ls="--", lw=0.8)
    for ax, title in zip(axes, ("training return (trailing mean)", "training safety rate (trailing mean)",
                                "training violation rate (cumulative; dashed: budget)")):
        ax.set_xlabel("timesteps")
        ax.set_title(title, fontsize=10)
    axes[1].set_ylim(-0.02, 1.02)
    axes[2].set_ylim(bottom=0)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.suptitle("Learning curves: across-seed mean, band = 95 % Student-t interval", fontsize=11)
    fig.tight_layout()
    if handles:
        fig.legend(handles, labels, loc="upper center", bbox_to_anchor=(0.5, 0.0), ncol=2, fontsize=8, frameon=False)
    curves_path = os.path.join(out, LEARNING_CURVES_PNG)
    fig.savefig(curves_path, dpi=110, bbox_inches="tight")
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6.5, 5))
    for j, c in enumerate(configs):
        color = colors[j % len(colors)]
        ok = [r for r in c["runs"] if r["status"] == "complete"]
        ax.scatter([r["eval_return"] for r in ok], [r["eval_safety"] for r in ok], color=color, s=10, alpha=0.4)
        ret, saf = c["mean"]["eval_return"], c["mean"]["eval_safety"]

        def err(stat):
            return None if stat["ci_low"] is None else [[stat["mean"] - stat["ci_low"]], [stat["ci_high"] - stat["mean"]]]

        ax.errorbar([ret["mean"]], [saf["mean"]], xerr=err(ret), yerr=err(saf), fmt="o", color=color, capsize=3,
                    label=c["label"])
        cert = c["mean"]["certificate_mean"]["mean"]
        if cert is not None:
            ax.axhline(cert, color=color, ls=":", lw=0.8)
    ax.set_xlabel("evaluation return (mean over episodes)")
    ax.set_ylabel("evaluation safety rate")
    ax.set_title("Safety vs return per configuration\n(across-seed mean ± 95 % t interval; dotted: certificate)",
                 fontsize=10)
    fig.tight_layout()
    fig.legend(*ax.get_legend_handles_labels(), loc="upper center", bbox_to_anchor=(0.5, 0.0), ncol=1, fontsize=8,
               frameon=False)
    scatter_path = os.path.join(out, SAFETY_RETURN_PNG)
    fig.savefig(scatter_path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return [curves_path, scatter_path]
