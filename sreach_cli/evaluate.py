"""Certified safety rate of a policy: empirical safety with a Clopper–Pearson interval next to
the certificate the shield claimed (agents.evaluate_certified_safety).

--policy: random (uniform on the action box), certified (the chance-open certified controller
alone, re-planned from each episode's x0, applied open loop; no shield unless --shield is
given) or a run folder / model.zip written by sreach-train.
For a run folder, the env id, env kwargs and shield settings come from its run.json unless
--env / --env-kwargs / --shield (and --alpha, --reset-budget) override them (the run's env
kwargs only go with the run's env); the command says
which it used and appends the row to RUN_DIR/evaluations.jsonl (sreach-plot RUN_DIR draws it).
Without a run: env sreach_gym/CwhRendezvous-v0, shield chance-open (none for --policy
certified), seed 0 (the defaults of every command).

SB3 policies act deterministically (their mean action) unless --stochastic; training used
sampled actions, so the two safety rates differ in what they measure.

--ray [ADDRESS] runs the episodes on Ray workers (a new local instance by default; ADDRESS:
an existing cluster, e.g. auto or ray://host:10001); the row is identical to the serial one.

Prints the row (numbers rounded to 4 decimals; the JSON keeps them in full); --json writes it as JSON (to stdout without a file name; the lines saying what
was used then go to stderr), --csv appends it to a CSV file. Exit status 1 when the guarantee
is violated (the interval lies below the mean certificate), 2 on bad arguments, 0 otherwise.

Example:

    sreach-evaluate --policy results/train/ppo --episodes 1000
    sreach-evaluate --env sreach_gym/CwhRendezvous-v0 --policy random --shield chance-open --json out.json
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
from typing import Any, Dict, List, Optional, Tuple

from .options import (
    DEFAULT_ENV,
    DEFAULT_SEED,
    DEFAULT_SHIELD,
    add_action_mode,
    add_device_argument,
    add_shield_arguments,
    check_env_id,
    check_env_kwargs,
    check_shield_arguments,
    json_object,
    positive_int,
    probability,
    shield_from_args,
)

BUILTIN_POLICIES = ("random", "certified")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="sreach-evaluate", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--policy", default="random",
                    help="random | certified (the certified controller alone: no shield unless --shield) | "
                         "RUN_DIR or model.zip (default random)")
    ap.add_argument("--env", default=None, help=f"registered env id (default: the run's, else {DEFAULT_ENV})")
    ap.add_argument("--env-kwargs", type=json_object, default=None,
                    help='JSON object of gym.make kwargs (default: the run\'s, else {}), e.g. \'{"variant": "P2"}\'')
    add_shield_arguments(ap, default=None)
    ap.add_argument("--episodes", type=positive_int, default=1000, help="evaluation episodes (default 1000)")
    ap.add_argument("--seed", type=int, default=DEFAULT_SEED, help=f"episode i is reset with seed + i (default {DEFAULT_SEED})")
    ap.add_argument("--n-envs", type=positive_int, default=16, help="envs stepped in lockstep per worker (default 16)")
    ap.add_argument("--confidence", type=probability, default=0.95, help="level of the two-sided interval (default 0.95)")
    add_action_mode(ap, deterministic=True)
    add_device_argument(ap)
    ap.add_argument("--ray", nargs="?", const="local", default=None, metavar="ADDRESS",
                    help="run the episodes on Ray workers (no ADDRESS: a new local instance)")
    ap.add_argument("--workers", type=positive_int, default=None, help="Ray workers (default: all CPUs)")
    ap.add_argument("--json", nargs="?", const="-", default=None, metavar="OUT",
                    help="write the row as JSON to OUT (no OUT: to stdout)")
    ap.add_argument("--csv", default=None, metavar="OUT", help="append the row to a CSV file (header if new)")
    ap.add_argument("--plot", default=None, metavar="PNG", nargs="?", const="",
                    help="draw certified vs empirical safety: for a run, its latest evaluation of each kind (default "
                         "file RUN_DIR/safety.png, as sreach-plot); else this row (default file safety.png)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    return ap


def resolve_setup(ap: argparse.ArgumentParser, args: argparse.Namespace) -> Dict[str, Any]:
    """Env id, env kwargs and shield: the command line over the run's run.json over the defaults.

    Returns a dict with ``env_id``, ``env_kwargs``, ``shield`` (ShieldWrapper kwargs or None),
    ``run_dir`` (or None) and ``sources`` (where each came from).
    """
    is_path = args.policy not in BUILTIN_POLICIES
    if is_path and not os.path.exists(args.policy):
        ap.error(f"--policy: expected 'random', 'certified' or a run folder / model.zip, got {args.policy!r} (not found)")
    from agents import read_run

    run = read_run(args.policy) if is_path else {}
    run_dir = (args.policy if os.path.isdir(args.policy) else os.path.dirname(os.path.abspath(args.policy))) if is_path else None
    sources: Dict[str, str] = {}

    def pick(name: str, given: Any, from_run: Any, default: Any) -> Any:
        if given is not None:
            sources[name] = "command line"
            return given
        if from_run is not None:
            sources[name] = "run.json"
            return from_run
        sources[name] = "default"
        return default

    env_id = pick("env_id", args.env, run.get("env_id"), DEFAULT_ENV)
    same_env = env_id == run.get("env_id")  # the run's kwargs belong to the run's env only
    env_kwargs = pick("env_kwargs", args.env_kwargs, run.get("env_kwargs") if same_env else None, {})
    if args.shield is not None:
        shield = shield_from_args(args.shield, args.alpha, args.reset_budget)
        sources["shield"] = "command line"
    elif "shield" in run:
        shield = run["shield"]
        if shield is None and (args.alpha is not None or args.reset_budget is not None):
            ap.error("--alpha / --reset-budget: the run was trained without a shield; add --shield chance-open")
        if shield is not None:
            shield = dict(shield, **shield_from_args(shield["method"], args.alpha, args.reset_budget))
        sources["shield"] = "run.json" + (" + command line" if args.alpha or args.reset_budget else "")
    elif args.policy == "certified":  # the certified controller alone: its own certificate, no shield
        if args.alpha is not None or args.reset_budget is not None:
            ap.error("--alpha / --reset-budget: --policy certified runs without a shield; add --shield chance-open "
                     "to evaluate it behind one")
        shield = None
        sources["shield"] = "default for --policy certified"
    else:
        shield = shield_from_args(DEFAULT_SHIELD, args.alpha, args.reset_budget)
        sources["shield"] = "default"
    return {"env_id": env_id, "env_kwargs": env_kwargs, "shield": shield, "run_dir": run_dir, "sources": sources}


def load_policy(ap: argparse.ArgumentParser, args: argparse.Namespace, setup: Dict[str, Any]):
    """The policy argument: a builtin name, or the trained model (spaces checked against the env)."""
    if args.policy in BUILTIN_POLICIES:
        return args.policy
    import gymnasium as gym

    from agents import load_model

    try:
        model = load_model(args.policy, env_id=setup["env_id"], device=args.device, **setup["env_kwargs"])
        env = gym.make(setup["env_id"], **setup["env_kwargs"])
    except (TypeError, ValueError) as exc:
        ap.error(f"--policy {args.policy}: {str(exc).replace('env_id: ', '')}")
    got, want = env.observation_space.shape, model.observation_space.shape
    env.close()
    if got != want:
        ap.error(f"--env: the model expects observations of shape {want}, but {setup['env_id']} "
                 f"with {setup['env_kwargs']} gives {got}; evaluate it on the env it was trained on")
    return model


def _describe(setup: Dict[str, Any], args: argparse.Namespace) -> List[str]:
    from agents.envs import shield_label

    src = setup["sources"]
    mode = "deterministic" if args.deterministic else "stochastic"
    where = "serial" if args.ray is None else f"ray ({'local' if args.ray == 'local' else args.ray})"
    return [
        f"env        {setup['env_id']}  [{src['env_id']}]",
        f"env kwargs {json.dumps(setup['env_kwargs'])}  [{src['env_kwargs']}]",
        f"shield     {shield_label(setup['shield'])}  [{src['shield']}]",
        f"policy     {args.policy} ({mode} actions), {args.episodes} episodes, seeds {args.seed}.., executor {where}",
    ]


def write_outputs(args: argparse.Namespace, setup: Dict[str, Any], row) -> Tuple[Dict[str, Any], Optional[str]]:
    """The JSON record (row + what was used); writes --json, --csv, evaluations.jsonl, --plot."""
    from agents import ROW_FIELDS

    d = row.as_dict()
    used = {"policy_path": None if args.policy in BUILTIN_POLICIES else args.policy,
            "env_kwargs": setup["env_kwargs"], "shield_settings": setup["shield"], "deterministic": args.deterministic,
            "n_envs": args.n_envs, "sources": setup["sources"], "executor": "serial" if args.ray is None else "ray"}
    record = dict(d, **used)
    if args.json not in (None, "-"):
        os.makedirs(os.path.dirname(os.path.abspath(args.json)), exist_ok=True)
        with open(args.json, "w") as f:
            json.dump(record, f, indent=2)
    if args.csv:
        os.makedirs(os.path.dirname(os.path.abspath(args.csv)), exist_ok=True)
        new = not os.path.exists(args.csv) or os.path.getsize(args.csv) == 0
        with open(args.csv, "a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(ROW_FIELDS))
            if new:
                w.writeheader()
            w.writerow({k: ("" if d[k] is None else d[k]) for k in ROW_FIELDS})
    if setup["run_dir"] is not None:
        from .plots import EVALUATIONS_FILE

        with open(os.path.join(setup["run_dir"], EVALUATIONS_FILE), "a") as f:
            f.write(json.dumps(record) + "\n")
    plot_path = None
    if args.plot is not None:
        plot_path = args.plot or os.path.join(setup["run_dir"] or ".", "safety.png")
        _plot(setup, record, plot_path)
    return record, plot_path


def _plot(setup: Dict[str, Any], record: Dict[str, Any], path: str) -> None:
    """Certified vs empirical safety: of a run, its latest evaluation of each kind (this one
    included; what sreach-plot RUN_DIR draws); of a builtin policy, this row."""
    from .plots import evaluation_label, latest_evaluations, plot_safety, read_evaluations

    if setup["run_dir"] is not None:
        name = os.path.basename(os.path.normpath(setup["run_dir"]))
        rows = [(evaluation_label(name, r), r) for r in latest_evaluations(read_evaluations(setup["run_dir"]))]
    else:
        rows = [(evaluation_label("", record), record)]
    plot_safety(rows, path, title=f"{setup['env_id']}: certified vs empirical safety")


def shown(value: Any) -> Any:
    """A value as printed: floats rounded to 4 decimals (JSON files keep them in full)."""
    if isinstance(value, float):
        return round(value, 4)
    if isinstance(value, dict):
        return {k: shown(v) for k, v in value.items()}
    return value


def main(argv: Optional[List[str]] = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    if args.shield is not None:
        check_shield_arguments(ap, args)
    if args.workers is not None and args.ray is None:
        ap.error("--workers: only used with --ray")
    setup = resolve_setup(ap, args)
    check_env_id(ap, setup["env_id"])
    check_env_kwargs(ap, setup["env_id"], setup["env_kwargs"])
    policy = load_policy(ap, args, setup)
    info = sys.stderr if args.json == "-" else sys.stdout
    for line in _describe(setup, args):
        print(line, file=info)

    from agents import evaluate_certified_safety

    row = evaluate_certified_safety(setup["env_id"], policy, shield=setup["shield"], episodes=args.episodes,
                                    seed=args.seed, n_envs=args.n_envs, confidence=args.confidence,
                                    deterministic=args.deterministic, progress=not args.no_progress,
                                    executor=None if args.ray is None else "ray", workers=args.workers,
                                    ray_address=None if args.ray in (None, "local") else args.ray,
                                    **setup["env_kwargs"])
    record, plot_path = write_outputs(args, setup, row)
    if args.json == "-":
        json.dump(record, sys.stdout, indent=2)
        print()
    else:
        width = max(len(k) for k in record)
        for k, v in record.items():
            print(f"{k.ljust(width)}  {shown(v)}")
    if plot_path:
        print(f"wrote {plot_path}", file=info)
    if row.guarantee_vacuous:
        print(f"guarantee VACUOUS: the mean certificate is {row.certificate_mean:.4f} (< 0.05): the shield "
              "certified (almost) nothing from these starts; try another shield method", file=sys.stderr)
    if row.guarantee_violated:
        print(f"GUARANTEE VIOLATED: safety {row.safety_rate:.4f} [{row.safety_ci_low:.4f}, {row.safety_ci_high:.4f}] "
              f"< mean certificate {row.certificate_mean:.4f}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
