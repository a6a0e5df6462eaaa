"""Plots of runs and evaluations (matplotlib, Agg backend, PNG files).

- :func:`plot_learning_curves`: training episodes vs timesteps — return, and the empirical
  safety rate next to the mean reset certificate the shield claimed (both rolling means), and
  the shield's intervention rate;
- :func:`plot_safety`: evaluation rows — empirical safety with its Clopper–Pearson interval
  next to the mean certificate;
- :func:`read_episodes` / :func:`read_evaluations`: the data behind them in a run folder
  (``episodes.csv`` written by training, ``evaluations.jsonl`` appended by
  ``sreach-evaluate --policy RUN_DIR``).
"""

from __future__ import annotations

import csv
import json
import math
import os
from typing import Any, Dict, List, Optional, Sequence, Tuple

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

__all__ = [
    "EPISODES_FILE",
    "EVALUATIONS_FILE",
    "rolling",
    "read_episodes",
    "read_evaluations",
    "plot_learning_curves",
    "plot_safety",
]

EPISODES_FILE = "episodes.csv"
EVALUATIONS_FILE = "evaluations.jsonl"


def rolling(x: Sequence[float], w: int) -> np.ndarray:
    """Trailing mean over the last ``w`` values (fewer at the start), NaNs skipped."""
    x = np.asarray(x, dtype=float)
    ok = np.isfinite(x)
    c = np.cumsum(np.insert(np.where(ok, x, 0.0), 0, 0.0))
    n = np.cumsum(np.insert(ok.astype(float), 0, 0.0))
    hi = np.arange(1, x.size + 1)
    lo = np.maximum(0, hi - int(w))
    count = n[hi] - n[lo]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, (c[hi] - c[lo]) / count, np.nan)


def _number(v: Any) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return float("nan")


def read_episodes(run_dir: str) -> List[Dict[str, float]]:
    """The rows of ``run_dir/episodes.csv`` as floats (empty cells → NaN); ``[]`` if missing."""
    path = os.path.join(run_dir, EPISODES_FILE)
    if not os.path.exists(path):
        return []
    with open(path, newline="") as f:
        return [{k: _number(v) for k, v in row.items()} for row in csv.DictReader(f)]


def read_evaluations(run_dir: str) -> List[Dict[str, Any]]:
    """The evaluation rows appended to ``run_dir/evaluations.jsonl``; ``[]`` if missing."""
    path = os.path.join(run_dir, EVALUATIONS_FILE)
    if not os.path.exists(path):
        return []
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def plot_learning_curves(curves: Sequence[Tuple[str, Sequence[Dict[str, Any]]]], path: str, window: int = 200,
                         title: str = "training episodes") -> str:
    """Return, safety vs certificate and interventions (rolling over ``window`` episodes)
    against timesteps, one line per ``(label, episode rows)``; writes ``path``."""
    fig, (a1, a2, a3) = plt.subplots(1, 3, figsize=(14, 3.8))
    for i, (label, episodes) in enumerate(curves):
        if not episodes:
            continue
        color = f"C{i}"
        ts = [e["timesteps"] for e in episodes]
        a1.plot(ts, rolling([e["return"] for e in episodes], window), color=color, label=label)
        a2.plot(ts, rolling([e["episode_safe"] for e in episodes], window), color=color, label=f"{label}: safety")
        cert = rolling([_number(e.get("reset_certificate")) for e in episodes], window)
        if np.isfinite(cert).any():
            a2.plot(ts, cert, color=color, ls="--", label=f"{label}: mean certificate")
        rate = rolling([_number(e.get("intervention_rate")) for e in episodes], window)
        if np.isfinite(rate).any():
            a3.plot(ts, rate, color=color, label=label)
    a1.set_ylabel(f"episode return (rolling {window})")
    a2.set_ylabel(f"P(stay in tube) (rolling {window})")
    a2.set_ylim(-0.02, 1.02)
    a3.set_ylabel(f"shield interventions / step (rolling {window})")
    a3.set_ylim(-0.02, 1.02)
    for a in (a1, a2, a3):
        a.set_xlabel("timesteps")
        a.grid(alpha=0.3)
        if a.lines:
            a.legend(fontsize=7)
    fig.suptitle(f"{title} (stochastic training actions)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _get(row: Any, key: str) -> Optional[float]:
    v = row.get(key) if isinstance(row, dict) else getattr(row, key)
    return None if v is None or not math.isfinite(float(v)) else float(v)


def plot_safety(results: Sequence[Tuple[str, Any]], path: str, title: str = "certified vs empirical safety") -> str:
    """Empirical safety (Clopper–Pearson interval) next to the mean certificate, one line per
    ``(label, row)`` (a :class:`agents.SafetyRow` or its ``as_dict()``); writes ``path``."""
    fig, ax = plt.subplots(figsize=(8, 0.55 * len(results) + 1.4))
    labelled = set()
    for i, (label, row) in enumerate(results):
        rate, lo, hi = _get(row, "safety_rate"), _get(row, "safety_ci_low"), _get(row, "safety_ci_high")
        violated = bool(row.get("guarantee_violated") if isinstance(row, dict) else row.guarantee_violated)
        key = "violated" if violated else "empirical"
        ax.errorbar([rate], [i], xerr=[[rate - lo], [hi - rate]], fmt="o", capsize=4,
                    color="tab:red" if violated else "tab:blue",
                    label=None if key in labelled else ("GUARANTEE VIOLATED" if violated else "empirical safety (CP interval)"))
        labelled.add(key)
        cert = _get(row, "certificate_mean")
        if cert is not None:
            ax.plot([cert], [i], "D", color="tab:green", ms=7, label=None if "cert" in labelled else "mean certificate")
            labelled.add("cert")
    ax.set_yticks(range(len(results)))
    ax.set_yticklabels([label for label, _ in results], fontsize=8)
    ax.set_xlim(-0.02, 1.02)
    ax.set_xlabel("P{episode stays in the tube}")
    ax.invert_yaxis()
    ax.grid(axis="x", alpha=0.3)
    ax.legend(loc="lower left", fontsize=8)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
