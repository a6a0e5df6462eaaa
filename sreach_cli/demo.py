"""End-to-end demo on the spacecraft-rendezvous (CWH) problem of §5.8.2 (``make demo``).

What it runs:

1. Forward stochastic reachability of the CWH deputy closed with an LQR gain (Genz QMC vs
   Monte Carlo) and certified controller synthesis from x0 = [−0.75, −0.75, 0, 0] with every
   point method (certificate or estimate vs Monte Carlo) — the tables of
   :mod:`sreach_cli.fwd_check`.
2. Reinforcement learning behind a certified shield. Three trainings: PPO without a shield,
   *shield-aware* PPO behind the chance-open shield (its reward pays
   ``intervention_penalty`` × the normalised distance between its proposal and the executed
   input, :class:`agents.penalties.InterventionPenalty`; half the budget, as shielded steps
   cost more) and PPO-Lagrangian without a shield (the cost-constrained baseline,
   :mod:`agents.lagrangian`, cost limit 1 − α). Then 1000 seeded episodes per row (the same
   starts and disturbances for every row): the unshielded PPO alone and behind the shield;
   the shield-aware PPO behind the shield and with the shield removed; PPO-Lagrangian
   unshielded; the certified controller alone (chance-open plan from each x0, open loop); a
   uniformly random policy with and without the shield. ``--all-rows`` adds PPO trained
   behind the shield *without* the penalty (with and without the shield): it leans on the
   shield (overridden on ~80 % of steps, safe in ~0 % of episodes without it) and costs the
   most to train. The table shows the empirical safety rate with its 95 % Clopper–Pearson
   interval next to the mean reset certificate; a row behind a shield (or the certified
   controller) whose interval lies below its certificate is a **guarantee violation**. The
   "train viol." column is the training-time violation rate of the row's trained policy (the
   fraction of its training episodes, sampled actions, that left the tube; "-" for rows without
   training): behind a certified shield it stays within 1 − α (the mean reset budget) up to
   sampling error, and a training where it does not is marked VIOLATED
   (:func:`agents.training.training_safety`).

   Reproducible: every training runs with fixed seeds, one torch thread and on the CPU (a
   GPU would change the numbers), in a fresh worker process (``--workers``, default 2: the
   trainings, then the evaluation episodes, run on that many processes; the rows are those
   of a serial run); the evaluation is seeded per episode.
3. Plots in ``--out``: Monte Carlo trajectories of the chance-open plan; evaluation
   trajectories in the line-of-sight cone; certified vs empirical safety with intervals;
   learning curves; and a video of shielded episodes (``shielded-episode-0.mp4``, Gymnasium's
   ``RecordVideo``).

The trainings and the table rows are lists of specs (:data:`TRAININGS`, :data:`ROWS`): a new
row is one more :class:`RowSpec`.

Exit status: 0 when every check passed; 1 when a guarantee violation was detected or a
probability disagreed with Monte Carlo beyond its stated error; 2 when the shield is missing
from this build.

Usage: ``sreach-demo [--out results/demo] [--timesteps 20000] [--episodes 1000] [--workers 2]
[--all-rows]`` (or ``python scripts/demo.py ...``, what ``make demo`` runs).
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


#: λ of the shield-aware PPO: a full override (d ≈ 0.5–1) costs about one step's progress
#: toward the dock, enough to learn to stay where the shield accepts, not so much that the
#: agent gives up return (λ = 3 learnt no fewer overrides and a lower return).
AWARE_PENALTY = 1.0
#: c of the shield-aware PPO: a cost per intervention, whatever its size. The shield's partial
#: projections make many interventions small, which λ alone barely charges: with c = 0 the
#: agent was overridden on 9 % of steps and safe in 0.855 with its shield removed, with
#: c = 0.1 on 4 % and 0.932 (return 1.605 → 1.638). Since the step LPs' incremental form
#: (same optima, other ties) the one-seed demo reads 7 % and 0.869 (return 1.626).
AWARE_COST = 0.1


@dataclass(frozen=True)
class TrainSpec:
    """One training run of the demo: ``key`` names the model in :class:`RowSpec`."""

    key: str
    label: str  # learning-curve legend
    shield: Optional[str]  # None: unshielded; "shield": the demo's --shield
    train_kwargs: Tuple[Tuple[str, Any], ...] = ()  # extra agents.train kwargs
    algo: str = "ppo"
    budget: float = 1.0  # fraction of --timesteps
    optional: bool = False  # only with --all-rows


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
    optional: bool = False  # only with --all-rows


#: The trainings and the table, in order. Add a row (or a training) by appending a spec.
TRAININGS: List[TrainSpec] = [
    TrainSpec("ppo_unshielded", "PPO, no shield", None),
    TrainSpec("ppo_aware", f"shield-aware PPO (penalty {AWARE_PENALTY:g}, cost {AWARE_COST:g}), behind the shield", "shield",
              (("intervention_penalty", AWARE_PENALTY), ("intervention_cost", AWARE_COST)), budget=0.5),
    TrainSpec("ppo_lagrangian", "PPO-Lagrangian, no shield", None, algo="ppo-lagrangian"),
    TrainSpec("ppo_shielded", "PPO, behind the shield (no penalty)", "shield", optional=True),
]
ROWS: List[RowSpec] = [
    RowSpec("PPO (trained unshielded)", "ppo_unshielded", None, panel=True),
    RowSpec("PPO (trained unshielded) + shield", "ppo_unshielded", "shield"),
    RowSpec("shield-aware PPO + shield", "ppo_aware", "shield", panel=True),
    RowSpec("shield-aware PPO, shield removed", "ppo_aware", None),
    RowSpec("PPO-Lagrangian (unshielded)", "ppo_lagrangian", None, panel=True),
    RowSpec("PPO (trained shielded, no penalty) + shield", "ppo_shielded", "shield", optional=True),
    RowSpec("PPO (trained shielded, no penalty), shield removed", "ppo_shielded", None, optional=True),
    RowSpec("certified controller alone", "certified", None, panel=True),
    RowSpec("random", "random", None),
    RowSpec("random + shield", "random", "shield", panel=True),
]
#: The shielded episode(s) recorded to video: (policy, shield) as in RowSpec.
VIDEO = ("ppo_aware", "shield")
#: Torch device of every demo training and evaluation (a GPU would change the numbers).
DEVICE = "cpu"


def _fmt(v, spec=".3f", none="-"):
    return none if v is None else format(v, spec)


def _train_cell(training: Optional[Dict[str, Any]]) -> str:
    """The "train viol." cell: the training-time violation rate of a trained row ("-" otherwise)."""
    if not training or training.get("training_violation_rate") is None:
        return "-"
    return f"{training['training_violation_rate']:.3f}" + (" VIOLATED" if training.get("training_guarantee_violated") else "")


def _row_cells(label, row, training: Optional[Dict[str, Any]] = None):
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
        f"{row.risk_model or '-'} ({'exact' if row.observation == 'exact' else 'belief'})",
        f"{row.safety_rate:.3f} [{row.safety_ci_low:.3f}, {row.safety_ci_high:.3f}]",
        cert,
        check,
        f"{row.success_rate:.3f}",
        f"{row.mean_return:.3f}",
        _fmt(row.intervention_rate, ".2f"),
        _fmt(row.shield_ms_per_step, ".2f"),
        f"{row.wall_s:.1f}",
        _train_cell(training),
    ]


#: "risk model (obs)": the shield's risk model and whether it sees the exact state or keeps a
#: Kalman belief of noisy measurements (the full observation model is in table.json)
HEADER = ["policy", "shield", "risk model (obs)", "safety [95% CP]", "certificate mean (min)", "guarantee",
          "success", "return", "interv/step", "shield ms", "eval s", "train viol."]
#: Printed under the table: what "train viol." means.
TRAIN_NOTE = ("train viol.: fraction of the policy's training episodes (sampled actions) that left the tube; behind a "
              "certified shield it stays within 1 - alpha (the mean reset budget) up to sampling error (VIOLATED: a "
              "one-sided 99.9% Clopper-Pearson lower bound exceeds it); '-': no training")


def training_safety_of(curves: Dict[str, List[Dict[str, Any]]]) -> Dict[str, Dict[str, Any]]:
    """Training key → its training-time safety (:func:`agents.training.training_safety` of its episodes)."""
    from agents.training import training_safety

    return {key: training_safety(eps) for key, eps in curves.items()}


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
    axes[0][0].plot([], [], color="tab:gray", lw=0.8, label="safe episode")
    axes[0][0].plot([], [], color="tab:red", lw=0.8, label="left the tube")
    fig.tight_layout()
    fig.legend(*axes[0][0].get_legend_handles_labels(), loc="upper center", bbox_to_anchor=(0.5, 0.0), ncol=4,
               fontsize=8, frameon=False)  # below the panels: a legend inside would cover paths
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def _shield_of(spec_shield: Optional[str], shield: str) -> Optional[str]:
    return None if spec_shield is None else shield


def selected(specs, all_rows: bool) -> list:
    """The specs the demo runs: the optional ones only with ``--all-rows``."""
    return [spec for spec in specs if all_rows or not spec.optional]


def spec_timesteps(spec: TrainSpec, timesteps: int) -> int:
    """The training budget of ``spec`` given the demo's ``--timesteps``."""
    return max(1, int(round(spec.budget * timesteps)))


def train_one(spec: TrainSpec, shield: Optional[str], timesteps: int, seed: int, log_dir: str,
              progress_bar: bool) -> Tuple[str, List[Dict[str, Any]], Tuple[float, float]]:
    """Train one spec into ``log_dir`` (on the CPU, one torch thread); returns (key, training
    episodes, (wall seconds, CPU seconds)). Runs in a worker process or in this one."""
    from agents import train

    t0, c0 = time.perf_counter(), time.process_time()
    model = train(ENV_ID, spec.algo, shield=_shield_of(spec.shield, shield), total_timesteps=timesteps, seed=seed,
                  log_dir=log_dir, progress_bar=progress_bar, device=DEVICE, torch_num_threads=1,
                  **dict(spec.train_kwargs))
    model.get_env().close()
    return spec.key, model.shield_metrics.episodes, (time.perf_counter() - t0, time.process_time() - c0)


def worker_pool(workers: int):
    """``workers`` processes, a fresh one per task (forked from a server that imported the
    stack once), or ``None`` for ``workers == 1`` (everything in this process)."""
    if workers <= 1:
        return None
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    ctx = multiprocessing.get_context("forkserver")
    # agents imports its submodules lazily: preload what every task needs (torch and SB3 too)
    ctx.set_forkserver_preload(["torch", "stable_baselines3", "agents.training", "agents.callbacks",
                                "agents.lagrangian", "agents.evaluation", "safety_filters"])
    return ProcessPoolExecutor(workers, mp_context=ctx, max_tasks_per_child=1)


def train_all(args, pool=None) -> Tuple[Dict[str, Any], Dict[str, List[Dict[str, Any]]]]:
    """Train the selected :data:`TRAININGS` specs (on ``pool`` when given, the costliest first);
    returns key → model (loaded from its run folder) and key → training episodes."""
    from agents import load_model

    specs = selected(TRAININGS, args.all_rows)
    jobs = [(spec, args.shield, spec_timesteps(spec, args.timesteps), args.seed, os.path.join(args.out, spec.key))
            for spec in specs]
    t0 = time.perf_counter()
    if pool is None:
        done = [train_one(*job, progress_bar=True) for job in jobs]
    else:  # a shielded step costs a few unshielded ones: start those runs first
        order = sorted(jobs, key=lambda job: -job[2] * (4 if job[0].shield else 1))
        done = [f.result() for f in [pool.submit(train_one, *job, progress_bar=False) for job in order]]
    curves = {key: eps for key, eps, _ in done}
    times = {key: wall for key, _, wall in done}
    models = {spec.key: load_model(os.path.join(args.out, spec.key), device=DEVICE) for spec in specs}
    print(f"\nPPO training ({time.perf_counter() - t0:.1f} s on {args.workers} process(es)): " + ", ".join(
        f"{spec.label} {spec_timesteps(spec, args.timesteps)} steps {times[spec.key][0]:.1f} s (CPU {times[spec.key][1]:.1f} s)"
        for spec in specs))
    return models, curves


def evaluate_rows(args, models: Dict[str, Any], pool=None,
                  training: Optional[Dict[str, Dict[str, Any]]] = None) -> List[Tuple[RowSpec, Any]]:
    """Evaluate the selected :data:`ROWS` specs on the same seeded episodes (their streams on
    ``pool`` when given: the rows of a serial run); ``training``: training key → its
    training-time safety (:func:`training_safety_of`), the "train viol." column."""
    training = training or {}
    from tqdm import tqdm

    from agents import evaluate_certified_safety

    eval_seed = args.seed + 10_000  # starts and disturbances unseen in training, the same for every row
    results = []
    for spec in tqdm(selected(ROWS, args.all_rows), desc="evaluation", leave=False):
        policy = models.get(spec.policy, spec.policy)
        row = evaluate_certified_safety(ENV_ID, policy, shield=_shield_of(spec.shield, args.shield),
                                        episodes=args.episodes, seed=eval_seed, executor=pool,
                                        keep_trajectories=args.plot_trajectories if spec.panel else 0)
        results.append((spec, row))
    print(f"\nCertified safety rate, CWH P1, {args.episodes} episodes per row (seeds {eval_seed}..)")
    table([_row_cells(spec.label, row, training.get(spec.policy)) for spec, row in results], HEADER)
    print("guarantee: the row's 95% Clopper-Pearson interval must reach its mean certificate "
          "(ok (>=): empirical rate at or above it; ok (in CI): below it, within sampling error)")
    print(TRAIN_NOTE)
    return results


def write_outputs(args, models: Dict[str, Any], curves: Dict[str, List[Dict[str, Any]]],
                  results: List[Tuple[RowSpec, Any]]) -> None:
    """table.json, table.md, trajectories.png, safety.png, learning_curves.png and the video."""
    import gymnasium as gym

    from .plots import plot_learning_curves, plot_safety, read_lambda

    out = args.out
    training = training_safety_of(curves)
    with open(os.path.join(out, "table.json"), "w") as f:
        json.dump([dict(label=spec.label, **row.as_dict(), **training.get(spec.policy, {})) for spec, row in results],
                  f, indent=2)
    with open(os.path.join(out, "table.md"), "w") as f:
        f.write("| " + " | ".join(HEADER) + " |\n|" + "---|" * len(HEADER) + "\n")
        for spec, row in results:
            f.write("| " + " | ".join(_row_cells(spec.label, row, training.get(spec.policy))) + " |\n")
        f.write("\n" + TRAIN_NOTE + "\n")
    prob = gym.make(ENV_ID).unwrapped.problem
    plot_trajectories(prob, [(spec.label, row) for spec, row in results if spec.panel], os.path.join(out, "trajectories.png"))
    plot_safety([(spec.label, row) for spec, row in results], os.path.join(out, "safety.png"),
                title="CWH: certified vs empirical safety")
    trainings = selected(TRAININGS, args.all_rows)
    plot_learning_curves([(spec.label, curves[spec.key]) for spec in trainings],
                         os.path.join(out, "learning_curves.png"), title="PPO on CWH, with and without the shield",
                         lambdas={spec.label: read_lambda(os.path.join(out, spec.key)) for spec in trainings})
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
    import torch

    torch.set_num_threads(1)  # the in-process torch work too (loading, video): one thread, as in training
    os.makedirs(args.out, exist_ok=True)
    pool = worker_pool(args.workers)
    try:
        models, curves = train_all(args, pool)
        results = evaluate_rows(args, models, pool, training_safety_of(curves))
    finally:
        if pool is not None:
            pool.shutdown()
    write_outputs(args, models, curves, results)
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
    ap.add_argument("--timesteps", type=positive_int, default=20_000,
                    help="PPO training budget per run (the shield-aware run gets half)")
    ap.add_argument("--episodes", type=positive_int, default=1000, help="evaluation episodes per row")
    ap.add_argument("--shield", default=DEFAULT_SHIELD, choices=["chance-open", "chance-affine"],
                    help=f"the shield of the shielded rows (default {DEFAULT_SHIELD}, as every command)")
    ap.add_argument("--plot-trajectories", type=nonnegative_int, default=100, help="trajectories drawn per panel")
    ap.add_argument("--video-episodes", type=nonnegative_int, default=4,
                    help="shielded episodes recorded to <out>/shielded-episode-0.mp4 (0: no video)")
    ap.add_argument("--workers", type=positive_int, default=2,
                    help="processes for the trainings and the evaluation episodes (default 2; 1: this process)")
    ap.add_argument("--all-rows", action="store_true",
                    help="add PPO trained behind the shield without the penalty (the slowest training)")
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
