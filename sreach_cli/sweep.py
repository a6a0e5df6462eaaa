"""Seed sweep: train and evaluate every combination of env, algorithm, shield and seed.

Every combination of --env, --algo, --shield (comma lists) and --seeds is one run: trained with
--timesteps steps (agents.train) and evaluated on --episodes episodes (agents.evaluate_certified_safety,
deterministic actions, behind the shield it trained behind). Serially in this process, or one
Ray task per run with --ray (a new local instance) or --ray ADDRESS (a cluster: auto,
host:port, ray://host:10001); the numbers are the same either way.

Each run is a folder like sreach-train's, OUT/<configuration>/seed<k>/ (run.json, model.zip,
episodes.csv, TensorBoard events; plus eval.json), so sreach-evaluate --policy and sreach-plot
take it. A rerun skips finished runs and retries failed or unfinished ones: an interrupted sweep
(Ctrl-C, a killed worker) loses no finished run, and the same command completes it. A run that
fails is reported with its error (traceback in its error.json); the others still finish.

OUT/summary.json and OUT/summary.md: per configuration the per-seed rows and the across-seed
mean with a 95 % Student-t interval (mean +- t(0.975, n-1) s / sqrt(n), clipped to [0, 1] for
rates; one seed: the value alone) of evaluation safety, return, interventions per step, mean
certificate, training-time violation rate and wall time; OUT/learning_curves.png (across-seed
bands) and OUT/safety_vs_return.png. --summary-only rebuilds them from the run folders alone.

Training-time violations: the fraction of training episodes that left the tube (cost mode: had
a cost). Behind a certified shield it stays within the mean reset budget, 1 - alpha, up to
sampling error; a run where a one-sided 99.9 % Clopper-Pearson lower bound exceeds it is
flagged TRAIN VIOLATED.

--shield entries: none, auto (the method that certifies alpha on the env), a method name, or one
of those with +aware (shield-aware training: the reward pays --intervention-penalty L times the
distance between proposal and executed input and --intervention-cost C per override; default
L = 1, C = 0.1 as in sreach-demo). --algo ppo-lagrangian trains behind whatever --shield says
(none: the unshielded cost-constrained baseline).

Exit status: 0 when every run finished and nothing was flagged; 1 when a run failed or a
guarantee was flagged (training or evaluation); 2 on bad arguments; 130 when interrupted.

Examples:

    sreach-sweep --algo ppo --shield none,auto,auto+aware --seeds 0-4 --timesteps 20000 --out results/sweep
    sreach-sweep --algo ppo-lagrangian --shield none --seeds 0-4 --out results/sweep   # adds to the same summary
    sreach-sweep --shield none,auto --seeds 0,3,7 --ray --workers 2 --out results/sweep_ray
    sreach-sweep --out results/sweep --summary-only
"""

from __future__ import annotations

import argparse
import sys
from typing import List, Optional

from .options import (
    DEFAULT_ENV,
    SHIELD_CHOICES,
    json_object,
    nonnegative_float,
    positive_int,
    probability,
)

ALGO_CHOICES = ("ppo", "sac", "ppo-lagrangian")
AWARE = "+aware"
DEFAULT_SHIELDS = "none,chance-open"


def _comma_list(choices, what: str, suffix: Optional[str] = None):
    """argparse type: a comma list of ``choices`` (each optionally with ``suffix``)."""
    shown = ", ".join(choices) + (f" (each but none also with {suffix})" if suffix else "")

    def parse(text: str) -> List[str]:
        items = [t.strip() for t in text.split(",") if t.strip()]
        if not items:
            raise argparse.ArgumentTypeError(f"expected a comma list of {what}: {shown}")
        for item in items:
            base = item[: -len(suffix)] if suffix and item.endswith(suffix) else item
            if base not in choices or (base != item and base == "none"):
                raise argparse.ArgumentTypeError(f"unknown {what} {item!r}; valid: {shown}")
        if len(set(items)) != len(items):
            raise argparse.ArgumentTypeError(f"{what} listed twice in {text!r}")
        return items

    return parse


def _envs(text: str) -> List[str]:
    items = [t.strip() for t in text.split(",") if t.strip()]
    if not items:
        raise argparse.ArgumentTypeError("expected a comma list of registered env ids")
    return items


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="sreach-sweep", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", type=_envs, default=[DEFAULT_ENV], help=f"registered env id(s), comma list (default {DEFAULT_ENV})")
    ap.add_argument("--env-kwargs", type=json_object, default={},
                    help="JSON object of gym.make kwargs (with a single --env)")
    ap.add_argument("--algo", type=_comma_list(ALGO_CHOICES, "algorithm"), default=["ppo"],
                    help=f"comma list of {', '.join(ALGO_CHOICES)} (default ppo)")
    ap.add_argument("--shield", type=_comma_list(SHIELD_CHOICES, "shield", AWARE), default=DEFAULT_SHIELDS.split(","),
                    help=f"comma list of {', '.join(SHIELD_CHOICES)}, each but none also with {AWARE} "
                         f"(shield-aware) (default {DEFAULT_SHIELDS})")
    ap.add_argument("--alpha", type=probability, default=None, help="shield safety threshold (default: ShieldWrapper's)")
    ap.add_argument("--reset-budget", default=None, choices=["plan", "alpha"],
                    help="shield risk budget at reset (default: ShieldWrapper's)")
    ap.add_argument("--intervention-penalty", type=nonnegative_float, default=None, metavar="L",
                    help="λ of the +aware entries (default 1.0)")
    ap.add_argument("--intervention-cost", type=nonnegative_float, default=None, metavar="C",
                    help="c of the +aware entries (default 0.1)")
    ap.add_argument("--train-kwargs", type=json_object, default={},
                    help='JSON object of extra agents.train keywords, e.g. \'{"n_steps": 64}\' (every run)')
    ap.add_argument("--seeds", default="0-4", help="seeds: 0-9, 0,3,7 or a mix (default 0-4)")
    ap.add_argument("--timesteps", type=positive_int, default=20_000, help="training budget per run (default 20000)")
    ap.add_argument("--episodes", type=positive_int, default=1000, help="evaluation episodes per run (default 1000)")
    ap.add_argument("--out", default="results/sweep", help="sweep folder (default results/sweep)")
    ap.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
                    help="one Ray task per run (no ADDRESS: a new local instance)")
    ap.add_argument("--workers", type=positive_int, default=None, help="CPUs of a new local Ray instance (default: all)")
    ap.add_argument("--summary-only", action="store_true", help="run nothing: rebuild the summary from the run folders in --out")
    ap.add_argument("--no-plots", action="store_true", help="no learning_curves.png / safety_vs_return.png")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    return ap


def check_arguments(ap: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """``ap.error`` (exit 2, one line) on a bad combination; checks the env ids and kwargs."""
    from .options import check_env_id, check_env_kwargs

    aware = any(s.endswith(AWARE) for s in args.shield)
    if not aware:
        given = [f for f, v in (("--intervention-penalty", args.intervention_penalty),
                                ("--intervention-cost", args.intervention_cost)) if v is not None]
        if given:
            ap.error(f"{' and '.join(given)}: only used by shield-aware entries (e.g. --shield auto{AWARE})")
    if args.shield == ["none"]:
        given = [f for f, v in (("--alpha", args.alpha), ("--reset-budget", args.reset_budget)) if v is not None]
        if given:
            ap.error(f"{' and '.join(given)}: shield settings given with --shield none")
    if args.workers is not None and args.ray not in (None, "local"):
        ap.error("--workers: only for a new local Ray instance (--ray without ADDRESS)")
    if args.workers is not None and args.ray is None:
        ap.error("--workers: only used with --ray")
    if args.env_kwargs and len(args.env) > 1:
        ap.error("--env-kwargs: given with several --env ids; sweep one env at a time")
    for env in args.env:
        check_env_id(ap, env)
        check_env_kwargs(ap, env, args.env_kwargs)


def main(argv: Optional[List[str]] = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    if not args.summary_only:
        check_arguments(ap, args)

    from agents.sweep import (DEFAULT_AWARE_COST, DEFAULT_AWARE_PENALTY, SUMMARY_JSON, SUMMARY_MD, parse_seeds,
                              summarize_sweep, summary_table, sweep, sweep_grid)

    try:
        args.seeds = parse_seeds(args.seeds)
    except ValueError as exc:
        ap.error(f"argument --seeds: {exc}")

    from .tables import table

    if args.summary_only:
        summary = summarize_sweep(args.out, write=False)
        if not summary["configurations"]:
            ap.error(f"--summary-only: no sweep runs in {args.out!r} (folders <configuration>/seed<k>/ with a sweep_run.json)")
        summary = summarize_sweep(args.out, plots=not args.no_plots)
    else:
        try:
            configs = sweep_grid(args.env, args.algo, args.shield, timesteps=args.timesteps, episodes=args.episodes,
                                 intervention_penalty=(DEFAULT_AWARE_PENALTY if args.intervention_penalty is None
                                                       else args.intervention_penalty),
                                 intervention_cost=DEFAULT_AWARE_COST if args.intervention_cost is None else args.intervention_cost,
                                 alpha=args.alpha, reset_budget=args.reset_budget, env_kwargs=args.env_kwargs,
                                 train_kwargs=args.train_kwargs)
        except ValueError as exc:
            ap.error(str(exc))
        try:
            summary = sweep(configs, args.seeds, args.out, executor=None if args.ray is None else "ray",
                            ray_address=None if args.ray in (None, "local") else args.ray, workers=args.workers,
                            progress=not args.no_progress, plots=not args.no_plots)
        except ValueError as exc:
            ap.error(str(exc))
        except KeyboardInterrupt:
            from agents.sweep import summarize_sweep as rebuild

            s = rebuild(args.out, write=False)
            print(f"\ninterrupted: {s['runs_complete']} of {s['runs_total']} runs finished and kept in {args.out} "
                  f"(summary written); rerun the same command to complete the sweep", file=sys.stderr)
            return 130
    header, rows = summary_table(summary)
    print(f"\nSweep {args.out}: {summary['runs_complete']} of {summary['runs_total']} runs complete, "
          f"{summary['runs_failed']} failed, {summary['runs_pending']} pending")
    if rows:
        table(rows, header)
    print(f"across seeds: mean [{summary['interval']}]")
    print("train viol.: training episodes that left the tube; behind a certified shield within 1 - alpha (the mean "
          "reset budget) up to sampling error (TRAIN VIOLATED: a one-sided 99.9 % Clopper-Pearson lower bound exceeds it)")
    inv = summary.get("invocation")
    if inv:
        print(f"ran {inv['executed']} run(s) ({inv['failed']} failed), skipped {inv['skipped']} finished, "
              f"{inv['executor']}, {inv['wall_s']:.1f} s")
    for c in summary["configurations"]:
        for r in c["runs"]:
            if r["status"] == "failed":
                print(f"FAILED {r['run_dir']}: {r['error']} (traceback in {args.out}/{r['error_file']})")
    print(f"wrote {args.out}/{SUMMARY_JSON}, {SUMMARY_MD}"
          + ("" if args.no_plots or not summary["runs_complete"] else ", learning_curves.png, safety_vs_return.png"))
    flagged = any(c["training_flagged"] or c["eval_flagged"] for c in summary["configurations"])
    return 1 if summary["runs_failed"] or flagged else 0


if __name__ == "__main__":
    sys.exit(main())
