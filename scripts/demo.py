#!/usr/bin/env python
"""End-to-end demo on the spacecraft-rendezvous (CWH) problem of §5.8.2 (``make demo``).

What it runs:

1. Forward stochastic reachability of the CWH deputy closed with an LQR gain (Genz QMC vs
   Monte Carlo) and certified controller synthesis from x0 = [−0.75, −0.75, 0, 0] with every
   point method (certificate or estimate vs Monte Carlo) — the tables of
   ``scripts/_fwd_check.py``.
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
   learning curves.

Exit status: 0 when every check passed; 1 when a guarantee violation was detected or a
probability disagreed with Monte Carlo beyond its stated error; 2 when the shield is missing
from this build.

Usage: ``python scripts/demo.py [--out results/demo] [--timesteps 20000] [--episodes 1000]``
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from _fwd_check import forward_reachability, point_methods, table  # noqa: E402

ENV_ID = "sreach_gym/CwhRendezvous-v0"


def _fmt(v, spec=".3f", none="-"):
    return none if v is None else format(v, spec)


def _row_cells(label, row):
    cert = "-" if row.certificate_mean is None else f"{row.certificate_mean:.3f} ({row.certificate_min:.3f})"
    if row.certificate_mean is None:
        check = "-"
    elif row.guarantee_violated:
        check = "VIOLATED"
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


def plot_safety(results, path):
    """Empirical safety (95 % Clopper–Pearson interval) next to the mean certificate."""
    fig, ax = plt.subplots(figsize=(8, 0.55 * len(results) + 1.2))
    for i, (label, row) in enumerate(results):
        lo, hi = row.safety_ci_low, row.safety_ci_high
        ax.errorbar([row.safety_rate], [i], xerr=[[row.safety_rate - lo], [hi - row.safety_rate]], fmt="o",
                    color="tab:red" if row.guarantee_violated else "tab:blue", capsize=4,
                    label="empirical safety (95% CP)" if i == 0 else None)
        if row.certificate_mean is not None:
            ax.plot([row.certificate_mean], [i], "D", color="tab:green", ms=7,
                    label="mean certificate" if not any(r.certificate_mean is not None for _, r in results[:i]) else None)
    ax.set_yticks(range(len(results)))
    ax.set_yticklabels([label for label, _ in results], fontsize=8)
    ax.set_xlim(-0.02, 1.02)
    ax.set_xlabel("P{episode stays in the tube}")
    ax.invert_yaxis()
    ax.grid(axis="x", alpha=0.3)
    ax.legend(loc="lower left", fontsize=8)
    ax.set_title("CWH: certified vs empirical safety", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _rolling(x, w):
    x = np.asarray(x, dtype=float)
    if x.size == 0:
        return x
    c = np.cumsum(np.insert(x, 0, 0.0))
    out = np.empty_like(x)
    for i in range(x.size):
        j = max(0, i + 1 - w)
        out[i] = (c[i + 1] - c[j]) / (i + 1 - j)
    return out


def plot_learning_curves(curves, path, window=200):
    """Episode return and safety rate (rolling means over ``window`` episodes) vs timesteps."""
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 3.6))
    for label, episodes in curves:
        if not episodes:
            continue
        ts = [e["timesteps"] for e in episodes]
        a1.plot(ts, _rolling([e["return"] for e in episodes], window), label=label)
        a2.plot(ts, _rolling([e["episode_safe"] for e in episodes], window), label=label)
    a1.set_xlabel("timesteps")
    a1.set_ylabel(f"episode return (rolling {window})")
    a2.set_xlabel("timesteps")
    a2.set_ylabel(f"safety rate (rolling {window})")
    a2.set_ylim(-0.02, 1.02)
    for a in (a1, a2):
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
    fig.suptitle("PPO on CWH, with and without the shield (training episodes)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def rl_demo(args) -> int:
    """Train, evaluate, print the table, write the plots; return the exit status."""
    import gymnasium as gym

    import safety_filters
    from agents import evaluate_certified_safety, train

    if not hasattr(safety_filters, "ShieldWrapper"):
        print("\nSHIELD MISSING: safety_filters.ShieldWrapper is not in this build; the shielded rows cannot run.")
        return 2
    shield = args.shield
    out = args.out
    os.makedirs(out, exist_ok=True)

    t0 = time.perf_counter()
    ppo_plain = train(ENV_ID, "ppo", shield=None, total_timesteps=args.timesteps, seed=args.seed,
                      log_dir=os.path.join(out, "ppo_unshielded"), progress_bar=True)
    t_plain = time.perf_counter() - t0
    t0 = time.perf_counter()
    ppo_shield = train(ENV_ID, "ppo", shield=shield, total_timesteps=args.timesteps, seed=args.seed,
                       log_dir=os.path.join(out, "ppo_shielded"), progress_bar=True)
    t_shield = time.perf_counter() - t0
    print(f"\nPPO training, {args.timesteps} steps each: unshielded {t_plain:.1f} s, shielded ({shield}) {t_shield:.1f} s")

    cases = [
        ("PPO (trained unshielded)", ppo_plain, None),
        ("PPO (trained unshielded) + shield", ppo_plain, shield),
        ("PPO (trained shielded) + shield", ppo_shield, shield),
        ("certified controller alone", "certified", None),
        ("random", "random", None),
        ("random + shield", "random", shield),
    ]
    eval_seed = args.seed + 10_000  # starts and disturbances unseen in training, the same for every row
    results = []
    for label, policy, sh in tqdm(cases, desc="evaluation", leave=False):
        row = evaluate_certified_safety(ENV_ID, policy, shield=sh, episodes=args.episodes, seed=eval_seed,
                                        keep_trajectories=args.plot_trajectories)
        results.append((label, row))

    print(f"\nCertified safety rate, CWH P1, {args.episodes} episodes per row (seeds {eval_seed}..)")
    table([_row_cells(label, row) for label, row in results], HEADER)
    print("guarantee: the row's 95% Clopper-Pearson interval must reach its mean certificate "
          "(ok (>=): empirical rate at or above it; ok (in CI): below it, within sampling error)")

    with open(os.path.join(out, "table.json"), "w") as f:
        json.dump([dict(label=label, **row.as_dict()) for label, row in results], f, indent=2)
    with open(os.path.join(out, "table.md"), "w") as f:
        f.write("| " + " | ".join(HEADER) + " |\n|" + "---|" * len(HEADER) + "\n")
        for label, row in results:
            f.write("| " + " | ".join(_row_cells(label, row)) + " |\n")
    prob = gym.make(ENV_ID).unwrapped.problem
    by_label = dict(results)
    plot_trajectories(prob, [
        ("PPO (trained unshielded)", by_label["PPO (trained unshielded)"]),
        ("PPO (trained shielded) + shield", by_label["PPO (trained shielded) + shield"]),
        ("certified controller alone", by_label["certified controller alone"]),
        ("random + shield", by_label["random + shield"]),
    ], os.path.join(out, "trajectories.png"))
    plot_safety(results, os.path.join(out, "safety.png"))
    plot_learning_curves([
        ("PPO, no shield", ppo_plain.shield_metrics.episodes),
        (f"PPO, {shield} shield", ppo_shield.shield_metrics.episodes),
    ], os.path.join(out, "learning_curves.png"))
    print(f"wrote {out}/trajectories.png, safety.png, learning_curves.png, table.json, table.md")

    violated = [label for label, row in results if row.guarantee_violated]
    if violated:
        print("\n" + "!" * 78)
        print(f"GUARANTEE VIOLATED in: {', '.join(violated)}")
        print("!" * 78)
        return 1
    return 0


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="results/demo", help="folder for plots, logs and table.json")
    ap.add_argument("--samples", type=int, default=100_000, help="Monte Carlo samples per reachability check")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--timesteps", type=int, default=20_000, help="PPO training budget per run")
    ap.add_argument("--episodes", type=int, default=1000, help="evaluation episodes per row")
    ap.add_argument("--shield", default="chance-open", choices=["chance-open", "chance-affine"])
    ap.add_argument("--plot-trajectories", type=int, default=100, help="trajectories drawn per panel")
    ap.add_argument("--skip-reachability", action="store_true", help="skip part 1 (forward/point checks)")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    ok = True
    if not args.skip_reachability:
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
