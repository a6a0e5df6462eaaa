"""Long fuzz run (issue 12): >= 10^4 hypothesis cases per public entry point.

Runs the registry of ``tests/strategies.py`` (the one ``tests/test_fuzz.py`` runs with about
100 cases each) with ``--examples`` cases per entry point (default 10 000) and prints, per
entry point, how many calls were accepted (result checked: finite numbers, probabilities in
[0, 1]) and how many were rejected with a TypeError/ValueError naming the argument — and the
falsifying example of any breach of the contract (another exception, an unnamed error, a
NaN, a leaked numpy warning). Exit status 1 if any entry point failed.

Run ``python benchmarks/fuzz_long.py`` (``--examples 1000``, ``--only sreach_fwd Polytope``,
``--seed 1``).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import traceback
from collections import Counter

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MPLBACKEND", "Agg")

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))

from hypothesis import HealthCheck, Phase, given, seed, settings  # noqa: E402
from tqdm import tqdm  # noqa: E402

from strategies import ENTRY_POINTS, run_call  # noqa: E402


def fuzz(ep, examples: int, rng_seed: int):
    """Run one entry point; returns (counts, seconds, failure text or None)."""
    counts: Counter = Counter()
    bar = tqdm(total=examples, desc=f"{ep.name:15s}", unit="case", leave=False)

    @seed(rng_seed)
    @settings(max_examples=examples, deadline=None, database=None, phases=[Phase.generate, Phase.shrink],
              suppress_health_check=list(HealthCheck))
    @given(ep.calls)
    def prop(call):
        counts[run_call(call, ep.check)] += 1
        bar.update()

    t0 = time.perf_counter()
    failure = None
    try:
        prop()
    except Exception:  # noqa: BLE001 - report any breach with its falsifying example
        failure = "\n".join(traceback.format_exc().splitlines()[-40:])
    bar.close()
    return counts, time.perf_counter() - t0, failure


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--examples", type=int, default=10_000, help="cases per entry point")
    ap.add_argument("--only", nargs="*", help="entry point names (default: all)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    eps = [ep for ep in ENTRY_POINTS if not args.only or ep.name in args.only]
    rows, failed = [], []
    for ep in tqdm(eps, desc="entry points", unit="ep"):
        counts, secs, failure = fuzz(ep, args.examples, args.seed)
        rows.append((ep.name, counts, secs, failure))
        if failure:
            failed.append(ep.name)
    print(f"\nFuzz: {args.examples} cases per entry point (hypothesis seed {args.seed})\n")
    hdr = f"{'entry point':16s} {'cases':>7s} {'accepted':>9s} {'rejected':>9s} {'time':>8s}  status"
    print(hdr)
    print("-" * len(hdr))
    for name, c, secs, failure in rows:
        total = c["accepted"] + c["rejected"]
        print(f"{name:16s} {total:7d} {c['accepted']:9d} {c['rejected']:9d} {secs:7.1f}s  {'FAIL' if failure else 'ok'}")
    for name, _, _, failure in rows:
        if failure:
            print(f"\n--- {name} ---\n{failure}")
    print("\n'accepted': the call returned and its result passed the checks; 'rejected': a TypeError/ValueError")
    print("naming the argument. Any other outcome fails the entry point (the falsifying example is printed).")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
