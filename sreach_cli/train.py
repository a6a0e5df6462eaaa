"""Train an SB3 agent (PPO or SAC) on a sreach_gym env, behind a certified shield or without one.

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

Example:

    sreach-train --env sreach_gym/CwhRendezvous-v0 --algo ppo --timesteps 20000 --log-dir results/train/ppo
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
    add_device_argument,
    add_shield_arguments,
    check_env_id,
    check_shield_arguments,
    json_object,
    positive_int,
    shield_from_args,
)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="sreach-train", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", default=DEFAULT_ENV, help=f"registered env id (default {DEFAULT_ENV})")
    ap.add_argument("--env-kwargs", type=json_object, default={},
                    help='JSON object of gym.make kwargs, e.g. \'{"variant": "P2"}\'')
    ap.add_argument("--algo", default="ppo", choices=["ppo", "sac"])
    add_shield_arguments(ap)
    ap.add_argument("--timesteps", type=positive_int, default=20_000, help="training budget (default 20000)")
    ap.add_argument("--seed", type=int, default=DEFAULT_SEED, help=f"seeds the envs and the algorithm (default {DEFAULT_SEED})")
    ap.add_argument("--n-envs", type=positive_int, default=None, help="parallel envs (default 4 for PPO, 1 for SAC)")
    ap.add_argument("--vec-env", default="dummy", choices=["dummy", "subproc"])
    ap.add_argument("--log-dir", default=None, help="output folder (default results/train/<algo>_<shield>_s<seed>)")
    ap.add_argument("--learn-proposed-action", action="store_true",
                    help="SAC behind a shield: store the proposed instead of the executed action")
    add_device_argument(ap)
    ap.add_argument("--no-tensorboard", action="store_true", help="do not write TensorBoard event files")
    ap.add_argument("--plot", action="store_true", help="write LOG_DIR/learning_curves.png at the end")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    ap.add_argument("--verbose", type=int, default=0, help="SB3 verbosity (1: print the logger's tables)")
    return ap


def main(argv: Optional[List[str]] = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    check_shield_arguments(ap, args)
    check_env_id(ap, args.env)
    shield = shield_from_args(args.shield, args.alpha, args.reset_budget)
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
                  verbose=args.verbose)
    dt = time.perf_counter() - t0
    eps = model.shield_metrics.episodes
    tail = eps[-100:]
    safe = sum(e["episode_safe"] for e in tail) / max(len(tail), 1)
    ret = sum(e["return"] for e in tail) / max(len(tail), 1)
    print(f"trained {args.algo} on {args.env} {args.env_kwargs or ''}(shield {args.shield}, device {device}) "
          f"for {args.timesteps} steps in {dt:.1f} s; {len(eps)} episodes; last {len(tail)} "
          f"(stochastic actions): return {ret:.3f}, safety rate {safe:.3f}")
    if args.plot:
        from .plots import plot_learning_curves

        path = plot_learning_curves([(f"{args.algo}, shield {args.shield}", eps)], os.path.join(log_dir, "learning_curves.png"),
                                    window=max(1, min(200, len(eps) // 5 or 1)), title=f"{args.algo} on {args.env}")
        print(f"wrote {path}")
    print(f"wrote {log_dir}/model.zip, run.json, progress.csv"
          + ("" if args.no_tensorboard else f", TensorBoard events (tensorboard --logdir {log_dir})"))
    print(f"evaluate it: sreach-evaluate --policy {log_dir}   (env, env kwargs and shield from its run.json; "
          "deterministic actions unless --stochastic)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
