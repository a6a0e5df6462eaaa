#!/usr/bin/env python
"""Train an SB3 agent (PPO or SAC) on a sreach_gym env, with or without a certified shield.

Writes to ``--log-dir``: ``model.zip``, ``vecnormalize.pkl`` (observation statistics),
``run.json``, ``progress.csv`` (SB3 logger, including the ``shield/...`` and ``safety/...``
keys; TensorBoard events too when tensorboard is installed), ``episodes.csv`` (one row per
training episode: return, cost, reset certificate, interventions, shield ms) and the Monitor
files. Evaluate the result with ``python scripts/evaluate.py --policy LOG_DIR``.

Example::

    python scripts/train.py --env sreach_gym/CwhRendezvous-v0 --algo ppo --shield chance-open \\
        --timesteps 20000 --log-dir results/train/ppo_chance-open
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", default="sreach_gym/CwhRendezvous-v0", help="registered env id")
    ap.add_argument("--algo", default="ppo", choices=["ppo", "sac"])
    ap.add_argument("--shield", default="none", choices=["none", "chance-open", "chance-affine"])
    ap.add_argument("--alpha", type=float, default=None, help="shield safety threshold (ShieldWrapper default if omitted)")
    ap.add_argument("--timesteps", type=int, default=20_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--n-envs", type=int, default=None, help="parallel envs (default 4 for PPO, 1 for SAC)")
    ap.add_argument("--vec-env", default="dummy", choices=["dummy", "subproc"])
    ap.add_argument("--log-dir", default=None, help="output folder (default results/train/<algo>_<shield>_s<seed>)")
    ap.add_argument("--learn-proposed-action", action="store_true",
                    help="SAC behind a shield: store the proposed instead of the executed action")
    ap.add_argument("--env-kwargs", default="{}", help='JSON dict of gym.make kwargs, e.g. \'{"variant": "P2"}\'')
    ap.add_argument("--verbose", type=int, default=0)
    args = ap.parse_args(argv)

    from agents import train

    shield = None if args.shield == "none" else {"method": args.shield}
    if shield is not None and args.alpha is not None:
        shield["alpha"] = args.alpha
    log_dir = args.log_dir or os.path.join("results", "train", f"{args.algo}_{args.shield}_s{args.seed}")
    t0 = time.perf_counter()
    model = train(args.env, algo=args.algo, shield=shield, total_timesteps=args.timesteps, seed=args.seed,
                  log_dir=log_dir, n_envs=args.n_envs, vec_env=args.vec_env,
                  learn_executed_action=not args.learn_proposed_action,
                  env_kwargs=json.loads(args.env_kwargs), progress_bar=True, verbose=args.verbose)
    dt = time.perf_counter() - t0
    eps = model.shield_metrics.episodes
    tail = eps[-100:]
    safe = sum(e["episode_safe"] for e in tail) / max(len(tail), 1)
    ret = sum(e["return"] for e in tail) / max(len(tail), 1)
    print(f"trained {args.algo} on {args.env} (shield {args.shield}) for {args.timesteps} steps in {dt:.1f} s; "
          f"{len(eps)} episodes; last {len(tail)}: return {ret:.3f}, safety rate {safe:.3f}")
    print(f"wrote {log_dir}/model.zip (evaluate: python scripts/evaluate.py --env {args.env} --policy {log_dir})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
