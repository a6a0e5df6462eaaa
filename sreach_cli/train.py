"""Train an SB3 agent (PPO, SAC or PPO-Lagrangian) on a sreach_gym env, behind a certified shield
or without one.

Writes to --log-dir: model.zip (the model alone), vecnormalize.pkl (observation statistics),
run.json (env id and kwargs, the shield's full settings, algorithm, seed, device: what
sreach-evaluate --policy LOG_DIR reuses), progress.csv and TensorBoard event files
(tensorboard --logdir LOG_DIR: shield/certificate, shield/budget, shield/intervention_rate,
shield/solve_ms, safety/safety_rate, safety/episode_return, ...), episodes.csv (one row per
training episode) and the Monitor files; with --plot also learning_curves.png.

Defaults shared with sreach-evaluate and sreach-demo: env sreach_gym/CwhRendezvous-v0, shield
chance-open (pass --shield none to train unshielded), seed 0. Training acts stochastically
(sampled actions), so the safety rate it reports is that of the stochastic policy;
sreach-evaluate uses deterministic actions unless told --stochastic.

Shield-aware training: --intervention-penalty L (and/or --intervention-cost C) makes the agent
pay for the shield's overrides: it learns from r - L * d - C * [intervened], d the distance
between its proposal (clipped to the input box) and the executed input, normalised by the box's
half-width (0 when the shield accepts). The penalty paid is logged as shield/penalty_per_step
and safety/episode_penalty; the reported return stays the env's.

--algo ppo-lagrangian: the cost-constrained baseline, PPO on r - lambda * c (c = 1 on the step
an episode first violates) with lambda raised by dual ascent while the episode violation rate
exceeds --cost-limit (default 1 - the shield's default alpha = 0.2), logged as
lagrangian/lambda. It trains unshielded unless --shield is given explicitly.

Examples:

    sreach-train --env sreach_gym/CwhRendezvous-v0 --algo ppo --timesteps 20000 --log-dir results/train/ppo
    sreach-train --intervention-penalty 1.0 --intervention-cost 0.1 --log-dir results/train/ppo_aware
    sreach-train --algo ppo-lagrangian --cost-limit 0.2 --log-dir results/train/ppo_lagrangian
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from typing import List, Optional

from .options import (
    DEFAULT_ENV,
    DEFAULT_SEED,
    DEFAULT_SHIELD,
    add_device_argument,
    add_shield_arguments,
    check_env_id,
    check_env_kwargs,
    check_shield_arguments,
    json_object,
    nonnegative_float,
    positive_int,
    shield_from_args,
    unit_interval,
)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="sreach-train", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", default=DEFAULT_ENV, help=f"registered env id (default {DEFAULT_ENV})")
    ap.add_argument("--env-kwargs", type=json_object, default={},
                    help='JSON object of gym.make kwargs, e.g. \'{"variant": "P2"}\'')
    ap.add_argument("--algo", default="ppo", choices=["ppo", "sac", "ppo-lagrangian"],
                    help="ppo (default), sac, or ppo-lagrangian (the cost-constrained baseline; unshielded "
                         "unless --shield is given)")
    add_shield_arguments(ap, note="; ppo-lagrangian: none")
    ap.add_argument("--timesteps", type=positive_int, default=20_000, help="training budget (default 20000)")
    ap.add_argument("--seed", type=int, default=DEFAULT_SEED, help=f"seeds the envs and the algorithm (default {DEFAULT_SEED})")
    ap.add_argument("--n-envs", type=positive_int, default=None, help="parallel envs (default 4 for PPO, 1 for SAC)")
    ap.add_argument("--vec-env", default="dummy", choices=["dummy", "subproc"])
    ap.add_argument("--log-dir", default=None, help="output folder (default results/train/<algo>_<shield>_s<seed>)")
    ap.add_argument("--intervention-penalty", type=nonnegative_float, default=0.0, metavar="L",
                    help="shield-aware training: reward minus L times the normalised distance between the "
                         "proposed and the executed action (default 0)")
    ap.add_argument("--intervention-cost", type=nonnegative_float, default=0.0, metavar="C",
                    help="shield-aware training: reward minus C on every step the shield intervened (default 0)")
    ap.add_argument("--cost-limit", type=unit_interval, default=None, metavar="D",
                    help="ppo-lagrangian: allowed probability of a violating episode (default 1 - alpha, 0.2)")
    ap.add_argument("--lambda-lr", type=nonnegative_float, default=None, metavar="ETA",
                    help="ppo-lagrangian: dual learning rate of lambda per rollout (default 1.0)")
    ap.add_argument("--learn-proposed-action", action="store_true",
                    help="SAC behind a shield: store the proposed instead of the executed action")
    add_device_argument(ap)
    ap.add_argument("--no-tensorboard", action="store_true", help="do not write TensorBoard event files")
    ap.add_argument("--plot", action="store_true", help="write LOG_DIR/learning_curves.png at the end")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    ap.add_argument("--verbose", type=int, default=0, help="SB3 verbosity (1: print the logger's tables)")
    return ap


def resolve_arguments(ap: argparse.ArgumentParser, args: argparse.Namespace) -> Optional[dict]:
    """Check the parsed arguments (``ap.error`` on a bad combination) and return the shield's
    ShieldWrapper kwargs (``None``: unshielded). PPO-Lagrangian runs unshielded unless
    ``--shield`` was given."""
    if args.algo == "ppo-lagrangian" and not args.shield_given:
        args.shield = "none"
    check_shield_arguments(ap, args)
    check_learning_arguments(ap, args)
    check_env_id(ap, args.env)
    check_env_kwargs(ap, args.env, args.env_kwargs)
    return shield_from_args(args.shield, args.alpha, args.reset_budget)


def check_learning_arguments(ap: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """``ap.error`` for a penalty without a shield, or PPO-Lagrangian options with another algo."""
    if args.shield == "none":
        given = [flag for flag, v in (("--intervention-penalty", args.intervention_penalty),
                                      ("--intervention-cost", args.intervention_cost)) if v]
        if given:
            ap.error(f"{' and '.join(given)}: need a shield (nothing intervenes with --shield none); "
                     f"e.g. --shield {DEFAULT_SHIELD}")
    if args.algo != "ppo-lagrangian":
        given = [flag for flag, v in (("--cost-limit", args.cost_limit), ("--lambda-lr", args.lambda_lr)) if v is not None]
        if given:
            ap.error(f"{' and '.join(given)}: only used with --algo ppo-lagrangian")


def lagrangian_kwargs(args: argparse.Namespace) -> dict:
    """``agents.train`` keywords of PPO-Lagrangian given on the command line."""
    kw = {}
    if args.cost_limit is not None:
        kw["cost_limit"] = args.cost_limit
    if args.lambda_lr is not None:
        kw["lambda_lr"] = args.lambda_lr
    return kw


def main(argv: Optional[List[str]] = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    shield = resolve_arguments(ap, args)
    log_dir = args.log_dir or os.path.join("results", "train", f"{args.algo}_{args.shield}_s{args.seed}")

    from agents import resolve_device, train

    try:
        device = resolve_device(args.device)
    except ValueError as exc:
        ap.error(f"--device: {exc}")
    t0 = time.perf_counter()
    model = train(args.env, algo=args.algo, shield=shield, total_timesteps=args.timesteps, seed=args.seed,
                  log_dir=log_dir, n_envs=args.n_envs, vec_env=args.vec_env,
                  learn_executed_action=not args.learn_proposed_action, env_kwargs=args.env_kwargs,
                  progress_bar=not args.no_progress, device=device, tensorboard=not args.no_tensorboard,
                  verbose=args.verbose, intervention_penalty=args.intervention_penalty,
                  intervention_cost=args.intervention_cost, **lagrangian_kwargs(args))
    dt = time.perf_counter() - t0
    eps = model.shield_metrics.episodes
    tail = eps[-100:]
    safe = sum(e["episode_safe"] for e in tail) / max(len(tail), 1)
    ret = sum(e["return"] for e in tail) / max(len(tail), 1)
    print(f"trained {args.algo} on {args.env} {args.env_kwargs or ''}(shield {args.shield}, device {device}) "
          f"for {args.timesteps} steps in {dt:.1f} s; {len(eps)} episodes; last {len(tail)} "
          f"(stochastic actions): return {ret:.3f}, safety rate {safe:.3f}")
    ts = getattr(model, "training_safety", None) or {}
    if ts.get("training_violation_rate") is not None:
        budget = ts.get("training_violation_budget")
        print(f"safety during training: {ts['training_violations']} of {ts['training_episodes']} episodes left the "
              f"tube ({ts['training_violation_rate']:.3f})"
              + ("" if budget is None else
                 f", budget {budget:.3f} (the shield's mean b_0): "
                 + ("EXCEEDED beyond sampling error" if ts.get("training_guarantee_violated") else "within it")))
    if args.intervention_penalty or args.intervention_cost:
        paid = [e["episode_penalty"] for e in tail if e.get("episode_penalty") is not None]
        print(f"intervention penalty {args.intervention_penalty:g} x distance + {args.intervention_cost:g} x "
              f"intervened: last {len(paid)} episodes paid {sum(paid) / max(len(paid), 1):.3f} per episode")
    if getattr(model, "lagrangian", None) is not None:
        lag = model.lagrangian
        print(f"ppo-lagrangian: lambda {lag.lagrange_multiplier:.3f} after {len(lag.history)} updates "
              f"(cost limit {lag.cost_limit:.3f})")
    if args.plot:
        from .plots import plot_learning_curves, read_lambda

        label = f"{args.algo}, shield {args.shield}"
        path = plot_learning_curves([(label, eps)], os.path.join(log_dir, "learning_curves.png"),
                                    window=max(1, min(200, len(eps) // 5 or 1)), title=f"{args.algo} on {args.env}",
                                    lambdas={label: read_lambda(log_dir)})
        print(f"wrote {path}")
    print(f"wrote {log_dir}/model.zip, run.json, progress.csv"
          + ("" if args.no_tensorboard else f", TensorBoard events (tensorboard --logdir {log_dir})"))
    print(f"evaluate it: sreach-evaluate --policy {log_dir}   (env, env kwargs and shield from its run.json; "
          "deterministic actions unless --stochastic)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
