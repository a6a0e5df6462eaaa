#!/usr/bin/env python
"""Certified safety rate of a policy: empirical safety with a 95% Clopper–Pearson interval next
to the certificate the shield claimed (``agents.evaluate_certified_safety``).

``--policy``: ``random`` (uniform on the action box), ``certified`` (the chance-open certified
controller alone, re-planned from each episode's x0) or PATH (a model written by
``scripts/train.py``: its folder or its ``model.zip``).

Prints the row; ``--json`` / ``--csv`` write its fields. Exit status 1 when the guarantee is
violated (the interval lies below the mean certificate), 0 otherwise.

Example::

    python scripts/evaluate.py --env sreach_gym/CwhRendezvous-v0 --policy random \\
        --shield chance-open --episodes 200 --json out.json
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--env", default="sreach_gym/CwhRendezvous-v0", help="registered env id")
    ap.add_argument("--policy", default="random", help="random | certified | PATH to a trained model")
    ap.add_argument("--shield", default="chance-open", choices=["none", "chance-open", "chance-affine"])
    ap.add_argument("--alpha", type=float, default=None, help="shield safety threshold (ShieldWrapper default if omitted)")
    ap.add_argument("--episodes", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0, help="episode i is reset with seed + i")
    ap.add_argument("--n-envs", type=int, default=16, help="envs stepped in lockstep (batched policy calls)")
    ap.add_argument("--confidence", type=float, default=0.95)
    ap.add_argument("--json", default=None, metavar="OUT", help="write the row as JSON")
    ap.add_argument("--csv", default=None, metavar="OUT", help="append the row to a CSV file (header if new)")
    ap.add_argument("--env-kwargs", default="{}", help='JSON dict of gym.make kwargs, e.g. \'{"variant": "P2"}\'')
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(argv)

    from agents import ROW_FIELDS, evaluate_certified_safety, load_model

    env_kwargs = json.loads(args.env_kwargs)
    if args.policy in ("random", "certified"):
        policy = args.policy
    elif os.path.exists(args.policy):
        policy = load_model(args.policy, env_id=args.env, **env_kwargs)
    else:
        ap.error(f"--policy: expected 'random', 'certified' or a model path, got {args.policy!r} (not found)")
    shield = None if args.shield == "none" else {"method": args.shield}
    if shield is not None and args.alpha is not None:
        shield["alpha"] = args.alpha
    row = evaluate_certified_safety(args.env, policy, shield=shield, episodes=args.episodes, seed=args.seed,
                                    n_envs=args.n_envs, confidence=args.confidence,
                                    progress=not args.no_progress, **env_kwargs)
    d = row.as_dict()
    if args.policy not in ("random", "certified"):
        d["policy"] = f"{d['policy']} ({args.policy})"
    width = max(len(k) for k in d)
    for k, v in d.items():
        print(f"{k.ljust(width)}  {v}")
    if args.json:
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w") as f:
            json.dump(d, f, indent=2)
    if args.csv:
        os.makedirs(os.path.dirname(os.path.abspath(args.csv)), exist_ok=True)
        new = not os.path.exists(args.csv) or os.path.getsize(args.csv) == 0
        with open(args.csv, "a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(ROW_FIELDS))
            if new:
                w.writeheader()
            w.writerow({k: ("" if d[k] is None else d[k]) for k in ROW_FIELDS})
    if row.guarantee_violated:
        print(f"GUARANTEE VIOLATED: safety {row.safety_rate:.4f} [{row.safety_ci_low:.4f}, {row.safety_ci_high:.4f}] "
              f"< mean certificate {row.certificate_mean:.4f}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
