"""End-to-end demo on the spacecraft-rendezvous (CWH) problem of §5.8.2 (``make demo``).

What it runs:

1. Forward stochastic reachability of the CWH deputy closed with an LQR gain (Genz QMC vs
   Monte Carlo) and certified controller synthesis from x0 = [−0.75, −0.75, 0, 0] with every
   point method (certificate or estimate vs Monte Carlo) — the tables of
   :mod:`sreach_cli.fwd_check`.
2. Reinforcement learning behind a certified shield: PPO trained for a small budget without
   and with the chance-open shield; then 1000 seeded episodes each (the same starts and
   disturbances for every row) of the unshielded PPO, the unshielded PPO deployed behind the
   shield, the shield-trained PPO behind the shield, the certified controller alone
   (chance-open plan from each x0, open loop) and a uniformly random policy with and without
   the shield. The table shows the empirical safety rate with its 95 % Clopper–Pearson
   interval next to the mean reset certificate; a row behind a shield (or the certified
   controller) whose interval lies below its certificate is a **guarantee violation**.
3. Plots in ``--out``: Monte Carlo trajectories of the chance-open plan; evaluation
   trajectories in the line-of-sight cone; certified vs empirical safety with intervals;
   learning curves; and a video of shielded episodes (``shielded-episode-0.mp4``, Gymnasium's
   ``RecordVideo``).

The trainings and the table rows are lists of specs (:data:`TRAININGS`, :data:`ROWS`): a new
row is one more :class:`RowSpec`.

Exit status: 0 when every check passed; 1 when a guarantee violation was detected or a
probability disagreed with Monte Carlo beyond its stated error; 2 when the shield is missing
from this build.

Usage: ``sreach-demo [--out results/demo] [--timesteps 20000] [--episodes 1000]`` (or
``python scripts/demo.py ...``, what ``make demo`` runs).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import dataclass
from typing import Any, Dict, List, Optional, Tuple

from .options import DEFAULT_ENV, DEFAULT_SEED, DEFAULT_SHIELD, nonnegative_int, positive_int
from .tables import table

ENV_ID = DEFAULT_ENV


@dataclass(frozen=True)
class TrainSpec:
    """One training run of the demo: ``key`` names the model in :class:`RowSpec`."""

    key: str
    label: str  # learning-curve legend
    shield: Optional[str]  # None: unshielded; "shield": the demo's --shield
    train_kwargs: Tuple[Tuple[str, Any], ...] = ()  # extra agents.train kwargs


@dataclass(frozen=True)
class RowSpec:
    """One row of the evaluation table.

    ``policy`` is a :class:`TrainSpec` key, ``"certified"`` or ``"random"``; ``shield`` is
    ``None`` or ``"shield"`` (the demo's --shield); ``panel``: draw its trajectories.
    """

    label: str
    policy: str
    shield: Optional[str]
    panel: bool = False


#: The trainings and the table, in order. Add a row (or a training) by appending a spec.
TRAININGS: List[TrainSpec] = [
    TrainSpec("ppo_unshielded", "PPO, no shield", None),
    TrainSpec("ppo_shielded", "PPO, behind the shield", "shield"),
]
ROWS: List[RowSpec] = [
    RowSpec("PPO (trained unshielded)", "ppo_unshielded", None, panel=True),
    RowSpec("PPO (trained unshielded) + shield", "ppo_unshielded", "shield"),
    RowSpec("PPO (trained shielded) + shield", "ppo_shielded", "shield", panel=True),
    RowSpec("certified controller alone", "certified", None, panel=True),
    RowSpec("random", "random", None),
    RowSpec("random + shield", "random", "shield", panel=True),
]
#: The shielded episode(s) recorded to video: (policy, shield) as in RowSpec.
VIDEO = ("ppo_shielded", "shield")


def _fmt(v, spec=".3f", none="-"):
    return none if v is None else format(v, spec)


def _row_cells(label, row):
    cert = "-" if row.certificate_mean is None else f"{row.certificate_mean:.3f} ({row.certificate_min:.3f})"
    if row.certificate_mean is None:
        check = "-"
    elif row.guarantee_violated:
        check = "VIOLATED"
    elif row.guarantee_vacuous:
        check = "vacuous"
    else:
        check = "ok" + (" (>=)" if row.safety_rate >= row.certificate_mean else " (in CI)")
    return [
        label,
        row.shield,
        f"{row.safety_rate:.3f} [{row.safety_ci_low:.3f}, {row.safety_ci_high:.3f}]",
        cert,
        check,
        f"{row.success_rate:.3f}",
        f"{row.mean_return:.3f}",
        _fmt(row.intervention_rate, ".2f"),
        _fmt(row.shield_ms_per_step, ".2f"),
        f"{row.wall_s:.1f}",
    ]


HEADER = ["policy", "shield", "safety [95% CP]", "certificate mean (min)", "guarantee",
          "success", "return", "interv/step", "shield ms", "eval s"]


def plot_trajectories(prob, panels, path):
    """Evaluation trajectories in the (x, y) plane: the cone, the docking box, safe paths grey,
    unsafe ones red."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 4.2), squeeze=False)
    for ax, (title, row) in zip(axes[0], panels):
        prob.tube[0].plot(ax=ax, dims=(0, 1), fixed=np.zeros(2), alpha=0.15, color="tab:blue", label="line-of-sight cone")
        prob.tube[-1].plot(ax=ax, dims=(0, 1), fixed=np.zeros(2), alpha=0.5, color="tab:green", label="docking box")
        for traj in row.trajectories:
            ok = len(traj) == len(prob.tube) and all(bool(prob.tube[k].contains(x)) for k, x in enumerate(traj))
            ax.plot(traj[:, 0], traj[:, 1], color="tab:gray" if ok else "tab:red", lw=0.6, alpha=0.6)
        ax.set_xlim(-1.3, 1.3)
        ax.set_ylim(-1.4, 0.2)
        ax.set_xlabel("x (km)")
        ax.set_title(f"{title}\nsafety {row.safety_rate:.3f}", fontsize=9)
    axes[0][0].set_ylabel("y (km)")
    axes[0][0].legend(loc="lower right", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _shield_of(spec_shield: Optional[str], shield: str) -> Optional[str]:
    return None if spec_shield is None else shield


def train_all(args) -> Dict[str, Any]:
    """Train every :data:`TRAININGS` spec; returns key → model (timings printed)."""
    from agents import train

    models, times = {}, []
    for spec in TRAININGS:
        t0 = time.perf_counter()
        models[spec.key] = train(ENV_ID, "ppo", shield=_shield_of(spec.shield, args.shield), total_timesteps=args.timesteps,
                                 seed=args.seed, log_dir=os.path.join(args.out, spec.key), progress_bar=True,
                                 **dict(spec.train_kwargs))
        times.append(f"{spec.label} {time.perf_counter() - t0:.1f} s")
    print(f"\nPPO training, {args.timesteps} steps each: " + ", ".join(times))
    return models


def evaluate_rows(args, models: Dict[str, Any]) -> List[Tuple[RowSpec, Any]]:
    """Evaluate every :data:`ROWS` spec on the same seeded episodes."""
    from tqdm import tqdm

    from agents import evaluate_certified_safety

    eval_seed = args.seed + 10_000  # starts and disturbances unseen in training, the same for every row
    results = []
    for spec in tqdm(ROWS, desc="evaluation", leave=False):
        policy = models.get(spec.policy, spec.policy)
        row = evaluate_certified_safety(ENV_ID, policy, shield=_shield_of(spec.shield, args.shield),
                                        episodes=args.episodes, seed=eval_seed,
                                        keep_trajectories=args.plot_trajectories if spec.panel else 0)
        results.append((spec, row))
    print(f"\nCertified safety rate, CWH P1, {args.episodes} episodes per row (seeds {eval_seed}..)")
    table([_row_cells(spec.label, row) for spec, row in results], HEADER)
    print("guarantee: the row's 95% Clopper-Pearson interval must reach its mean certificate "
          "(ok (>=): empirical rate at or above it; ok (in CI): below it, within sampling error)")
    return results


def write_outputs(args, models: Dict[str, Any], results: List[Tuple[RowSpec, Any]]) -> None:
    """table.json, table.md, trajectories.png, safety.png, learning_curves.png and the video."""
    import gymnasium as gym

    from .plots import plot_learning_curves, plot_safety

    out = args.out
    with open(os.path.join(out, "table.json"), "w") as f:
        json.dump([dict(label=spec.label, **row.as_dict()) for spec, row in results], f, indent=2)
    with open(os.path.join(out, "table.md"), "w") as f:
        f.write("| " + " | ".join(HEADER) + " |\n|" + "---|" * len(HEADER) + "\n")
        for spec, row in results:
            f.write("| " + " | ".join(_row_cells(spec.label, row)) + " |\n")
    prob = gym.make(ENV_ID).unwrapped.problem
    plot_trajectories(prob, [(spec.label, row) for spec, row in results if spec.panel], os.path.join(out, "trajectories.png"))
    plot_safety([(spec.label, row) for spec, row in results], os.path.join(out, "safety.png"),
                title="CWH: certified vs empirical safety")
    plot_learning_curves([(spec.label, models[spec.key].shield_metrics.episodes) for spec in TRAININGS],
                         os.path.join(out, "learning_curves.png"), title="PPO on CWH, with and without the shield")
    written = ["trajectories.png", "safety.png", "learning_curves.png", "table.json", "table.md"]
    if args.video_episodes > 0:
        from agents import record_video

        policy, sh = VIDEO
        path = record_video(ENV_ID, models.get(policy, policy), shield=_shield_of(sh, args.shield), video_folder=out,
                            episodes=args.video_episodes, seed=args.seed + 10_000, name_prefix="shielded")
        written.append(os.path.relpath(path, out))
    print(f"wrote {out}/" + ", ".join(written))


def rl_demo(args) -> int:
    """Train, evaluate, print the table, write the plots and the video; return the exit status."""
    import safety_filters

    if not hasattr(safety_filters, "ShieldWrapper"):
        print("\nSHIELD MISSING: safety_filters.ShieldWrapper is not in this build; the shielded rows cannot run.")
        return 2
    os.makedirs(args.out, exist_ok=True)
    models = train_all(args)
    results = evaluate_rows(args, models)
    write_outputs(args, models, results)
    violated = [spec.label for spec, row in results if row.guarantee_violated]
    if violated:
        print("\n" + "!" * 78)
        print(f"GUARANTEE VIOLATED in: {', '.join(violated)}")
        print("!" * 78)
        return 1
    return 0


def main(argv: Optional[List[str]] = None) -> int:
    ap = argparse.ArgumentParser(prog="sreach-demo", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="results/demo", help="folder for plots, logs, table.json and the video")
    ap.add_argument("--samples", type=positive_int, default=100_000, help="Monte Carlo samples per reachability check")
    ap.add_argument("--seed", type=int, default=DEFAULT_SEED)
    ap.add_argument("--timesteps", type=positive_int, default=20_000, help="PPO training budget per run")
    ap.add_argument("--episodes", type=positive_int, default=1000, help="evaluation episodes per row")
    ap.add_argument("--shield", default=DEFAULT_SHIELD, choices=["chance-open", "chance-affine"],
                    help=f"the shield of the shielded rows (default {DEFAULT_SHIELD}, as every command)")
    ap.add_argument("--plot-trajectories", type=nonnegative_int, default=100, help="trajectories drawn per panel")
    ap.add_argument("--video-episodes", type=nonnegative_int, default=4,
                    help="shielded episodes recorded to <out>/shielded-episode-0.mp4 (0: no video)")
    ap.add_argument("--skip-reachability", action="store_true", help="skip part 1 (forward/point checks)")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    ok = True
    if not args.skip_reachability:
        from .fwd_check import forward_reachability, point_methods

        ok &= forward_reachability(args.samples, args.seed)
        ok &= point_methods(args.samples, args.seed, args.out)
    status = rl_demo(args)
    print(f"\ntotal {time.perf_counter() - t0:.1f} s")
    if not ok:
        print("A CHECK FAILED: a probability disagrees with Monte Carlo beyond its stated error.")
        status = status or 1
    return status


if __name__ == "__main__":
    sys.exit(main())
