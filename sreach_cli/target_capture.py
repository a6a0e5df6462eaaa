"""Stochastic target capture (§3.6 of the dissertation) from the command line.

    python scripts/target_capture.py --case exponential --json results/capture_exp.json
    python scripts/target_capture.py --case gaussian --horizon 10 --mc-samples 100000

Solves (3.51) for every capture time τ = 1..T and takes the best (3.49), with the
dissertation's parameters unless overridden, validates the optimum by Monte Carlo, prints a
table and (with --json) writes {"tau", "position", "probability", "mc_probability",
"seconds", ...}.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np

from safety_filters.reach.target_capture import DISSERTATION_OPTIMA, capture_problem, target_capture


def _floats(n):
    def parse(s):
        vals = [float(v) for v in s.replace(",", " ").split()]
        if len(vals) != n:
            raise argparse.ArgumentTypeError(f"expected {n} numbers, got {s!r}")
        return vals

    return parse


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--case", choices=["gaussian", "exponential"], required=True)
    ap.add_argument("--json", metavar="OUT", help="write the result as JSON to OUT")
    ap.add_argument("--sampling-time", type=float, help="T_s (default 0.2)")
    ap.add_argument("--horizon", type=int, help="T (default 20 gaussian, 9 exponential)")
    ap.add_argument("--half-width", type=float, help="a: CaptureSet = Box(x_R, a) (default 0.25)")
    ap.add_argument("--target-x0", type=str, help="initial state of G (2 numbers gaussian, 4 exponential)")
    ap.add_argument("--robot-x0", type=_floats(2), help="initial position of R")
    ap.add_argument("--u-lower", type=_floats(2), help="lower corner of the input box U")
    ap.add_argument("--u-upper", type=_floats(2), help="upper corner of the input box U")
    ap.add_argument("--mu-v", type=_floats(2), help="gaussian: mean velocity of G")
    ap.add_argument("--sigma", type=_floats(4), help="gaussian: velocity covariance (row-major 2x2)")
    ap.add_argument("--rates", type=_floats(2), help="exponential: rates (lambda_ax, lambda_ay)")
    ap.add_argument("--mc-samples", type=int, default=500_000, help="Monte Carlo samples per tau (0: none)")
    ap.add_argument("--validate", choices=["all", "best", "none"], default="all")
    ap.add_argument("--accuracy", type=float, default=1e-6)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)

    over = dict(sampling_time=args.sampling_time, horizon=args.horizon, half_width=args.half_width,
                robot_x0=args.robot_x0, u_lower=args.u_lower, u_upper=args.u_upper)
    if args.target_x0 is not None:
        over["target_x0"] = _floats(2 if args.case == "gaussian" else 4)(args.target_x0)
    if args.case == "gaussian":
        if args.rates is not None:
            ap.error("--rates applies to --case exponential")
        over.update(mu_v=args.mu_v, sigma=None if args.sigma is None else np.reshape(args.sigma, (2, 2)).tolist())
    else:
        if args.mu_v is not None or args.sigma is not None:
            ap.error("--mu-v / --sigma apply to --case gaussian")
        over.update(rates=args.rates)
    prob = capture_problem(args.case, **over)
    res = target_capture(prob["target"], prob["robot"], prob["robot_x0"], prob["horizon"],
                         accuracy=args.accuracy, mc_samples=args.mc_samples, validate=args.validate,
                         rng=args.seed)
    print(f"target capture, case {args.case} ({res.method}), T = {prob['horizon']}")
    print(f"{'tau':>4} {'x_R*[tau]':>22} {'CapturePr':>10} {'Monte Carlo':>12}")
    for s in res.steps:
        mc = "" if np.isnan(s.mc_probability) else f"{s.mc_probability:.4f}"
        print(f"{s.tau:>4} [{s.position[0]:9.4f} {s.position[1]:9.4f}] {s.probability:10.4f} {mc:>12}")
    print(f"optimum: tau* = {res.tau}, x_R* = [{res.position[0]:.4f}, {res.position[1]:.4f}], "
          f"CapturePr = {res.probability:.4f} (Monte Carlo {res.mc_probability:.4f} "
          f"± {res.mc_standard_error:.4f}), {res.seconds:.2f} s (+{res.mc_seconds:.2f} s Monte Carlo)")
    ref = DISSERTATION_OPTIMA[args.case]
    if all(v is None for v in over.values()):
        print(f"dissertation: tau* = {ref['tau']}, x_R* = {list(ref['position'])}, CapturePr = {ref['probability']}")
    if args.json:
        d = os.path.dirname(os.path.abspath(args.json))
        os.makedirs(d, exist_ok=True)
        with open(args.json, "w") as fh:
            json.dump(res.to_dict(), fh, indent=2)
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
