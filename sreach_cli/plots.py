"""Plots of runs and evaluations (matplotlib, Agg backend, PNG files).

- :func:`plot_learning_curves`: training episodes vs timesteps — return; the empirical safety
  rate next to the mean reset certificate the shield claimed (both rolling means); the
  shield's intervention rate (only when some run was shielded); PPO-Lagrangian's multiplier
  λ (only when some run has one);
- :func:`plot_safety`: evaluation rows — empirical safety with its Clopper–Pearson interval
  next to the mean certificate (legend below the axes, so a point at 0 or 1 stays visible);
- :func:`read_episodes` / :func:`read_evaluations` / :func:`read_lambda`: the data behind them
  in a run folder (``episodes.csv`` written by training, ``evaluations.jsonl`` appended by
  ``sreach-evaluate --policy RUN_DIR``, λ's history in ``run.json``);
  :func:`latest_evaluations` keeps one row per distinct evaluation (the latest), so
  re-evaluating a run replaces its row instead of adding one; :func:`evaluation_label` names
  a row by run folder, algorithm, shield and action mode (never an absolute path).
"""

from __future__ import annotations

import csv
import json
import math
import os
import re
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from agents.callbacks import EPISODES_FILE, read_episodes, rolling  # noqa: E402,F401  (re-exported here)

__all__ = [
    "EPISODES_FILE",
    "EVALUATIONS_FILE",
    "rolling",
    "read_episodes",
    "read_evaluations",
    "read_lambda",
    "latest_evaluations",
    "evaluation_label",
    "plot_learning_curves",
    "plot_safety",
]

EVALUATIONS_FILE = "evaluations.jsonl"


def _number(v: Any) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return float("nan")


def read_evaluations(run_dir: str) -> List[Dict[str, Any]]:
    """The evaluation rows appended to ``run_dir/evaluations.jsonl``; ``[]`` if missing."""
    path = os.path.join(run_dir, EVALUATIONS_FILE)
    if not os.path.exists(path):
        return []
    with open(path) as f:
        return [json.loads(line) for line in f if line.strip()]


def read_lambda(run_dir: str) -> List[Tuple[float, float]]:
    """PPO-Lagrangian's ``(timesteps, λ)``: the initial λ at 0, then λ after every dual update
    (``run_dir/run.json``); ``[]`` for other runs."""
    path = os.path.join(run_dir, "run.json")
    if not os.path.exists(path):
        return []
    with open(path) as f:
        lag = json.load(f).get("lagrangian") or {}
    history = [(float(t), float(lam)) for t, lam in lag.get("lambda_history", [])]
    return [(0.0, float(lag.get("lambda_init", 0.0)))] + history if history else []


#: What identifies an evaluation: the same values mean a re-run of the same evaluation.
_EVALUATION_KEY = ("env_id", "env_kwargs", "policy", "policy_path", "shield_settings", "shield", "deterministic",
                   "episodes", "seed", "confidence", "n_envs")


def _evaluation_key(record: Mapping[str, Any]) -> str:
    return json.dumps([record.get(k) for k in _EVALUATION_KEY], sort_keys=True, default=str)


def latest_evaluations(records: Sequence[Mapping[str, Any]]) -> List[Mapping[str, Any]]:
    """One record per distinct evaluation (same env, policy, shield, action mode, episodes,
    seed, confidence): the latest, in the order the evaluations first appeared."""
    first: Dict[str, int] = {}
    latest: Dict[str, Mapping[str, Any]] = {}
    for i, record in enumerate(records):
        key = _evaluation_key(record)
        first.setdefault(key, i)
        latest[key] = record
    return [latest[k] for k in sorted(latest, key=first.__getitem__)]


_PATH_SUFFIX = re.compile(r"^(.*?) \((?:[^()]*[/\\][^()]*)\)$")


def evaluation_label(run_name: str, record: Mapping[str, Any]) -> str:
    """``"<run folder>: <policy> / <shield> (det.|stoch.)"`` (``run_name`` empty: without the
    prefix; the action mode only for learned policies: ``random`` and ``certified`` have none).
    A policy recorded with its path in parentheses (older ``evaluations.jsonl`` files) is shown
    without it."""
    policy = str(record.get("policy", ""))
    match = _PATH_SUFFIX.match(policy)
    policy = match.group(1) if match else policy
    mode = "" if policy in ("random", "certified") else \
        (" (det.)" if record.get("deterministic", True) else " (stoch.)")
    return f"{run_name + ': ' if run_name else ''}{policy} / {record.get('shield', '')}{mode}"


def _has_data(curves: Sequence[Tuple[str, Sequence[Mapping[str, Any]]]], key: str) -> bool:
    return any(np.isfinite([_number(e.get(key)) for e in eps]).any() for _, eps in curves if eps)


def plot_learning_curves(curves: Sequence[Tuple[str, Sequence[Dict[str, Any]]]], path: str, window: int = 200,
                         title: str = "training episodes",
                         lambdas: Optional[Mapping[str, Sequence[Tuple[float, float]]]] = None) -> str:
    """Learning curves against timesteps, one line per ``(label, episode rows)``; writes ``path``.

    Panels: return and safety vs certificate (rolling over ``window`` episodes); shield
    interventions per step when some run was shielded; λ when ``lambdas`` (label → ``(timesteps,
    λ)`` pairs, e.g. :func:`read_lambda`) has a non-empty history.
    """
    lambdas = {k: v for k, v in (lambdas or {}).items() if v}
    panels = ["return", "safety"] + (["interventions"] if _has_data(curves, "intervention_rate") else []) \
        + (["lambda"] if lambdas else [])
    fig, axes = plt.subplots(1, len(panels), figsize=(4.7 * len(panels), 3.9), squeeze=False)
    ax = dict(zip(panels, axes[0]))
    certified = False
    for i, (label, episodes) in enumerate(curves):
        color = f"C{i}"
        if episodes:
            ts = [e["timesteps"] for e in episodes]
            ax["return"].plot(ts, rolling([e["return"] for e in episodes], window), color=color)
            ax["safety"].plot(ts, rolling([e["episode_safe"] for e in episodes], window), color=color)
            cert = rolling([_number(e.get("reset_certificate")) for e in episodes], window)
            if np.isfinite(cert).any():
                ax["safety"].plot(ts, cert, color=color, ls="--")
                certified = True
            rate = rolling([_number(e.get("intervention_rate")) for e in episodes], window)
            if "interventions" in ax and np.isfinite(rate).any():
                ax["interventions"].plot(ts, rate, color=color)
        if label in lambdas:
            t, lam = zip(*lambdas[label])
            ax["lambda"].step(t, lam, where="post", color=color)
    ax["return"].set_ylabel(f"episode return (rolling {window})")
    ax["safety"].set_ylabel(f"P(stay in tube) (rolling {window})")
    ax["safety"].set_ylim(-0.02, 1.02)
    if "interventions" in ax:
        ax["interventions"].set_ylabel(f"shield interventions / step (rolling {window})")
        ax["interventions"].set_ylim(-0.02, 1.02)
    if "lambda" in ax:
        ax["lambda"].set_ylabel("Lagrange multiplier λ (PPO-Lagrangian)")
        ax["lambda"].set_ylim(bottom=0.0)
    for a in ax.values():
        a.set_xlabel("timesteps")
        a.grid(alpha=0.3)
    # one legend below the panels (a legend inside would hide curves): a colour per run, and
    # the safety panel's line styles
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], color=f"C{i}") for i in range(len(curves))]
    names = [label for label, _ in curves]
    if certified:
        handles += [Line2D([], [], color="k"), Line2D([], [], color="k", ls="--")]
        names += ["safety rate (solid)", "mean reset certificate 1 - b_0 (dashed)"]
    fig.suptitle(f"{title} (stochastic training actions)", fontsize=10)
    fig.tight_layout()
    fig.legend(handles, names, loc="upper center", bbox_to_anchor=(0.5, 0.0), ncol=min(len(names), 3),
               fontsize=8, frameon=False)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def _get(row: Any, key: str) -> Optional[float]:
    v = row.get(key) if isinstance(row, dict) else getattr(row, key)
    return None if v is None or not math.isfinite(float(v)) else float(v)


def plot_safety(results: Sequence[Tuple[str, Any]], path: str, title: str = "certified vs empirical safety") -> str:
    """Empirical safety (Clopper–Pearson interval) next to the mean certificate, one line per
    ``(label, row)`` (a :class:`agents.SafetyRow` or its ``as_dict()``); writes ``path``.

    The legend sits below the axes, so no point is hidden (a safety rate of 0 included)."""
    fig, ax = plt.subplots(figsize=(8, 0.55 * len(results) + 1.9))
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
    ax.set_xlim(-0.03, 1.03)
    ax.set_ylim(len(results) - 0.5, -0.5)
    ax.set_xlabel("P{episode stays in the tube}")
    ax.grid(axis="x", alpha=0.3)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    below = 0.5 / (ax.get_position().height * fig.get_figheight())  # 0.5 inch under the axes
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -below), ncol=3, fontsize=8, frameon=False)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path
