r"""Executor plumbing of the set methods (and anything else that farms independent tasks out):
serial, an adaptive process pool, or any ``concurrent.futures.Executor`` / pool with
``apply_async`` — ``ProcessPoolExecutor``, Dask's ``distributed.Client(...).get_executor()``,
``multiprocessing.Pool``, Ray's ``ray.util.multiprocessing.Pool``.

:func:`dispatch` runs ``fn(spec, batch)`` over batches of tasks, anytime (a deadline stops it
and returns what is done), with a serial fallback for batches an executor could not run; with
``executor=None`` it times the first tasks serially and starts a spawn process pool only when
the measured remaining work exceeds ``pool_threshold`` seconds and more than one CPU is
available (starting a spawn pool whose workers import this package measured ≈ 4 s here).
:func:`progress_bar` is the tqdm bar (or a silent stand-in).
"""

from __future__ import annotations

import concurrent.futures as cf
import os
import time
from typing import List

import numpy as np

__all__ = ["PoolAdapter", "as_executor", "dispatch", "progress_bar"]


class PoolAdapter:
    """Make a ``multiprocessing.Pool``-like object (``apply_async``) look like an Executor."""

    def __init__(self, pool):
        self.pool = pool

    def submit(self, fn, *args):
        fut = cf.Future()
        fut.set_running_or_notify_cancel()
        self.pool.apply_async(fn, args, callback=fut.set_result, error_callback=fut.set_exception)
        return fut


def as_executor(executor):
    """``None``, an object with ``submit`` (as is), or a pool with ``apply_async`` (adapted)."""
    if executor is None:
        return None
    if hasattr(executor, "submit"):
        return executor
    if hasattr(executor, "apply_async"):
        return PoolAdapter(executor)
    raise TypeError(f"executor: expected a concurrent.futures.Executor or a pool with apply_async, "
                    f"got {type(executor).__name__}")


def _batches(tasks, n_batches):
    n_batches = max(1, min(n_batches, len(tasks)))
    return [list(b) for b in np.array_split(np.arange(len(tasks)), n_batches)]


class _Run:
    """State of one dispatch: results, info, the deadline and the serial runner."""

    def __init__(self, fn, spec_local, tasks, time_budget, t_start, bar):
        self.fn, self.spec_local, self.bar = fn, spec_local, bar
        self.results: List = []
        self.info = {"executor": "serial", "timed_out": False, "n_tasks": len(tasks)}
        self.deadline = None if time_budget is None else t_start + float(time_budget)
        self.failed: List = []  # batches an executor could not run (solved serially at the end)

    def serial(self, batch_tasks) -> bool:
        for t in batch_tasks:
            if self.deadline is not None and time.perf_counter() > self.deadline:
                self.info["timed_out"] = True
                return False
            self.results.extend(self.fn(self.spec_local, [t]))
            self.bar.update(1)
        return True

    def on_executor(self, ex, spec_remote, remaining, max_workers) -> None:
        workers = max_workers or getattr(ex, "_max_workers", None) or (os.cpu_count() or 2)
        futs = {}
        for bt in _batches(remaining, 2 * int(workers)):
            batch = [remaining[i] for i in bt]
            try:
                futs[ex.submit(self.fn, spec_remote, batch)] = batch
            except Exception as exc:  # e.g. a broken pool: solve this batch here
                self.info.setdefault("batch_errors", []).append(repr(exc))
                self.failed.append(batch)
        pending = set(futs)
        while pending:
            timeout = None if self.deadline is None else max(0.0, self.deadline - time.perf_counter())
            done, pending = cf.wait(pending, timeout=timeout, return_when=cf.FIRST_COMPLETED)
            for f in done:
                try:
                    self.results.extend(f.result())
                    self.bar.update(len(futs[f]))
                except Exception as exc:  # a failed batch (worker crash, pickling...): redo it here
                    self.info.setdefault("batch_errors", []).append(repr(exc))
                    self.failed.append(futs[f])
            if self.deadline is not None and time.perf_counter() >= self.deadline and pending:
                self.info["timed_out"] = True
                for f in pending:
                    f.cancel()
                break


def dispatch(fn, spec_local, spec_remote, tasks, executor, time_budget, t_start, bar, pool_threshold,
             max_workers, first_batch=8):
    """Run ``fn(spec, batch)`` over ``tasks``; returns (results, info). Anytime: stops at the budget.

    ``spec_local`` is used in this process, ``spec_remote`` (picklable) on executors;
    ``spec_remote=None`` keeps everything local."""
    run = _Run(fn, spec_local, tasks, time_budget, t_start, bar)
    remaining = list(tasks)
    ex = as_executor(executor)
    own_pool = None
    if ex is None:
        head, remaining = remaining[:first_batch], remaining[first_batch:]
        t0 = time.perf_counter()
        if not run.serial(head):
            return run.results, run.info
        est = (time.perf_counter() - t0) / max(len(head), 1) * len(remaining)
        run.info["estimated_remaining_s"] = est
        ncpu = os.cpu_count() or 1
        if not (remaining and est > pool_threshold and ncpu > 1 and spec_remote is not None):
            run.serial(remaining)
            return run.results, run.info
        import multiprocessing as mp

        workers = max(1, min(ncpu, max_workers or ncpu))
        ex = own_pool = cf.ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"))
        run.info["executor"] = f"process-pool({workers}, auto)"
    else:
        run.info["executor"] = type(executor).__name__
    try:
        run.on_executor(ex, spec_remote, remaining, max_workers)
    finally:
        if own_pool is not None:
            own_pool.shutdown(wait=not run.info["timed_out"], cancel_futures=True)
    for batch in run.failed:  # serial fallback for batches the executor could not run
        if not run.serial(batch):
            break
    return run.results, run.info


def progress_bar(total, enabled, desc):
    """A tqdm bar over ``total`` tasks, or a silent stand-in when ``enabled`` is false."""
    try:
        from tqdm.auto import tqdm
    except ImportError:  # pragma: no cover
        enabled = False
    if not enabled:
        class _Null:
            def update(self, k=1):
                pass

            def close(self):
                pass
        return _Null()
    return tqdm(total=total, desc=desc, leave=False)
