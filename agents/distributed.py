"""Where evaluation episodes run: in this process, on Ray workers, or on any Executor.

:func:`run_job` splits the streams of an :class:`~agents.rollout.EpisodeJob` (``n_envs`` of
them, stream s running episodes s, s + n_envs, ...) into groups, runs
:func:`~agents.rollout.run_streams` on each and returns the records in episode order. Every
episode's outcome depends only on its index and its stream (see :mod:`agents.rollout`), so
the records — and the :class:`~agents.evaluation.SafetyRow` built from them — are identical
whichever executor ran them and however the streams were grouped. Parallelism is at most
``n_envs`` tasks: raise ``n_envs`` for a larger cluster.

Executors
    - ``None`` / ``"serial"``: this process.
    - ``"ray"``: Ray tasks (one CPU each). Uses the running Ray instance when
      ``ray.is_initialized()``; otherwise starts one with ``ray.init(address=ray_address)`` —
      ``None``: a new local instance with ``workers`` CPUs, bound to the loopback interface;
      ``"auto"`` or ``"ray://host:port"`` / ``"host:port"``: an existing cluster — and shuts
      it down at the end. Call ``ray.init()`` yourself to keep one across evaluations.
    - a :class:`concurrent.futures.Executor` (``ProcessPoolExecutor``, Dask's
      ``Client(...).get_executor()``): chunks are submitted to it.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import os
from typing import Callable, List, Optional, Tuple, Union

import numpy as np

from .rollout import EpisodeJob, EpisodeRecord, run_streams

__all__ = ["EXECUTORS", "run_job", "group_streams", "import_ray"]

#: Executor names accepted by :func:`run_job` (besides ``concurrent.futures.Executor`` objects).
EXECUTORS = ("serial", "ray")

ExecutorLike = Union[None, str, cf.Executor]
Progress = Optional[Callable[[int], None]]


def group_streams(n_streams: int, workers: int) -> List[List[int]]:
    """Contiguous groups of ``range(n_streams)``, about two per worker (load balance; a
    stream builds one env wherever it runs, so more groups cost only batching)."""
    n_groups = int(max(1, min(2 * max(1, workers), n_streams)))
    return [g.tolist() for g in np.array_split(np.arange(n_streams), n_groups) if g.size]


def import_ray(local: bool):
    """Import Ray; for a new local instance first ask it to bind to the loopback interface
    (``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``: a single-node instance on 127.0.0.1)."""
    if local:
        os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    try:
        import ray
    except ImportError as exc:
        raise ImportError("executor: 'ray' needs the ray package (pip install 'sreach-gym[distributed]')") from exc
    return ray


def _run_serial(job: EpisodeJob, progress: Progress) -> List[Tuple[int, EpisodeRecord]]:
    return run_streams(job, range(job.n_streams), progress)


def _n_episodes(job: EpisodeJob, streams: List[int]) -> int:
    return sum(len(job.stream(s)) for s in streams)


def _run_ray(job: EpisodeJob, progress: Progress, workers: Optional[int],
             address: Optional[str]) -> List[Tuple[int, EpisodeRecord]]:
    ray = import_ray(local=address is None)
    started = not ray.is_initialized()
    if started:
        kw = {"num_cpus": workers} if address is None and workers else {}
        ray.init(address=address, include_dashboard=False, log_to_driver=False, **kw)
    try:
        n_workers = int(workers or ray.cluster_resources().get("CPU", 1))
        task = ray.remote(num_cpus=1)(run_streams)
        job_ref = ray.put(_for_workers(job))
        pending = {task.remote(job_ref, group): _n_episodes(job, group)
                   for group in group_streams(job.n_streams, n_workers)}
        out: List[Tuple[int, EpisodeRecord]] = []
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            out.extend(ray.get(done[0]))
            n = pending.pop(done[0])
            if progress is not None:
                progress(n)
        return out
    finally:
        if started:
            ray.shutdown()


def _run_executor(executor: cf.Executor, job: EpisodeJob, progress: Progress,
                  workers: Optional[int]) -> List[Tuple[int, EpisodeRecord]]:
    n_workers = int(workers or getattr(executor, "_max_workers", None) or os.cpu_count() or 1)
    remote = _for_workers(job)
    futures = {executor.submit(run_streams, remote, group): _n_episodes(job, group)
               for group in group_streams(job.n_streams, n_workers)}
    out: List[Tuple[int, EpisodeRecord]] = []
    for fut in cf.as_completed(futures):
        out.extend(fut.result())
        if progress is not None:
            progress(futures[fut])
    return out


def _for_workers(job: EpisodeJob) -> EpisodeJob:
    """The job as shipped to workers: the policy on the CPU (workers may have no GPU)."""
    actor = job.actor.on_cpu()
    if actor is job.actor:
        return job
    return dataclasses.replace(job, actor=actor)


def run_job(job: EpisodeJob, executor: ExecutorLike = None, *, workers: Optional[int] = None,
            ray_address: Optional[str] = None, progress: Progress = None) -> List[EpisodeRecord]:
    """Run the episodes of ``job`` on ``executor``; records in episode order.

    Parameters
    ----------
    job : EpisodeJob
    executor : None, "serial", "ray" or concurrent.futures.Executor
        See the module docstring.
    workers : int, optional
        Parallel workers: the CPUs of a new local Ray instance, and about two stream groups
        per worker. Default: the cluster's CPUs (Ray) or the executor's ``max_workers``.
    ray_address : str, optional
        ``ray.init(address=...)`` when Ray is not initialised yet (``None``: a local instance).
    progress : callable, optional
        Called with the number of episodes finished (per episode serially, per group otherwise).
    """
    is_name = isinstance(executor, str)
    if (is_name and executor not in EXECUTORS) or not (executor is None or is_name or hasattr(executor, "submit")):
        raise ValueError(f"executor: expected None, one of {EXECUTORS} or a concurrent.futures.Executor, "
                         f"got {executor!r}")
    if ray_address is not None and executor != "ray":
        raise ValueError(f"ray_address: only used with executor='ray', got executor={executor!r}")
    if workers is not None and int(workers) < 1:
        raise ValueError(f"workers: expected a positive integer, got {workers!r}")
    if executor is None or executor == "serial":
        pairs = _run_serial(job, progress)
    elif executor == "ray":
        pairs = _run_ray(job, progress, workers, ray_address)
    else:
        pairs = _run_executor(executor, job, progress, workers)
    by_index = dict(pairs)
    return [by_index[i] for i in range(job.episodes)]
