"""Plot runs written by sreach-train: learning curves, and certified vs empirical safety.

For each RUN_DIR: the training episodes (episodes.csv) give the learning curves — return,
safety rate next to the mean reset certificate the shield claimed, shield interventions per
step (for shielded runs), PPO-Lagrangian's multiplier lambda (from run.json; rolling means,
training actions are sampled) — and the evaluation rows that sreach-evaluate --policy RUN_DIR
appended (evaluations.jsonl) give the certified vs empirical safety plot (Clopper–Pearson
intervals next to mean certificates): one row per distinct evaluation (re-running the same
evaluation replaces its row), labelled "<run folder>: <algorithm> / <shield> (det.|stoch.)".

Writes OUT/learning_curves.png and, when there are evaluations, OUT/safety.png (OUT defaults
to the single RUN_DIR, or the current folder for several).

Example:

    sreach-plot results/train/ppo
    sreach-plot results/train/ppo results/train/ppo_none --out results/compare
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import List, Optional

from .options import positive_int


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="sreach-plot", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", metavar="RUN_DIR", help="folders written by sreach-train")
    ap.add_argument("--out", default=None, help="folder for the PNG files (default: RUN_DIR, or . for several)")
    ap.add_argument("--window", type=positive_int, default=None,
                    help="episodes per rolling mean (default: a fifth of the episodes, at most 200)")
    return ap


def main(argv: Optional[List[str]] = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    for run in args.runs:
        if not os.path.isfile(os.path.join(run, "episodes.csv")):
            ap.error(f"RUN_DIR: {run!r} has no episodes.csv (expected a folder written by sreach-train)")
    out = args.out or (args.runs[0] if len(args.runs) == 1 else ".")
    os.makedirs(out, exist_ok=True)

    from .plots import (evaluation_label, latest_evaluations, plot_learning_curves, plot_safety, read_episodes,
                        read_evaluations, read_lambda)

    names = [os.path.basename(os.path.normpath(os.path.abspath(run))) for run in args.runs]
    curves = [(name, read_episodes(run)) for name, run in zip(names, args.runs)]
    n = min(len(eps) for _, eps in curves)
    window = args.window or max(1, min(200, n // 5))
    lambdas = {name: read_lambda(run) for name, run in zip(names, args.runs)}
    written = [plot_learning_curves(curves, os.path.join(out, "learning_curves.png"), window=window, lambdas=lambdas)]
    rows = [(evaluation_label(name, r), r)
            for name, run in zip(names, args.runs) for r in latest_evaluations(read_evaluations(run))]
    if rows:
        written.append(plot_safety(rows, os.path.join(out, "safety.png")))
    for path in written:
        print(f"wrote {path}")
    if not rows:
        print("no evaluations yet: sreach-evaluate --policy RUN_DIR appends them, then run sreach-plot again")
    return 0


if __name__ == "__main__":
    sys.exit(main())
