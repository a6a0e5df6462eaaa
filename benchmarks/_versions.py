"""Shared machinery of the benchmarks that compare code versions (``bench_step.py``,
``bench_training.py``): one measurement in a subprocess whose ``PYTHONPATH`` is a checkout,
optionally pinned to one CPU, its result passed back as one JSON line."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any, Optional

BENCHMARKS = Path(__file__).resolve().parent


def start(root: Path, module: str, call: str, cpu: Optional[int] = None, **env_extra: str) -> subprocess.Popen:
    """``module.call`` (a Python expression, e.g. ``_measure('cwh', 3)``) evaluated in a subprocess
    with ``PYTHONPATH`` = root and this folder importable, pinned to ``cpu`` when given."""
    code = ("import json, sys; sys.path.insert(0, %r); sys.path.insert(0, %r); import %s; "
            "print('@@' + json.dumps(%s.%s))" % (str(root), str(BENCHMARKS), module, module, call))
    env = dict(os.environ, PYTHONPATH=str(root), MPLBACKEND="Agg", **env_extra)
    pin = None if cpu is None else (lambda: os.sched_setaffinity(0, {cpu}))
    return subprocess.Popen([sys.executable, "-c", code], cwd=root, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, preexec_fn=pin)


def collect(proc: subprocess.Popen, what: str) -> Any:
    """The JSON result of a :func:`start`\\ ed measurement; ``RuntimeError`` with its stderr when it failed."""
    out, err = proc.communicate()
    line = [ln for ln in out.splitlines() if ln.startswith("@@")]
    if not line:
        raise RuntimeError(f"{what} failed:\n{err[-2000:]}")
    return json.loads(line[-1][2:])
