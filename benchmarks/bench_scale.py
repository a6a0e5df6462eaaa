"""Scale benchmark (issue [J] 10): chance-open on a 2-D double integrator with long horizons.

Usage: ``python benchmarks/bench_scale.py [--horizons 100 200 500]``. Each case runs in a fresh
process so that its peak memory (``ru_maxrss``) is its own. Columns: compile = ``problem.compile()``
(lifted matrices and every product of them), solve = ``sreach_point(..., "chance-open")`` (the
LP build, its reference solve and the solve), certificate, peak RSS. Target: N = 500 in ≤ 10 s
and ≤ 1 GB. Two tubes: the seed's (T_i = [−1, 1]², σ² = 0.01: the open-loop Boole bound is
trivial for long horizons, which an exact risk lower bound detects without the LP) and a wide
one (T_i = [−10, 10]², σ² = 1e-6: a meaningful certificate, so the LP is solved).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

CASE = r'''
import json, resource, sys, time
import numpy as np
from sreach_gym.models import problems
from safety_filters.reach import sreach_point
N, wide = int(sys.argv[1]), sys.argv[2] == "wide"
kw = dict(noise_var=1e-6, safe_bound=10.0, target_bound=10.0) if wide else {}
p = problems.double_integrator(horizon=N, **kw)
t = time.perf_counter(); p.compile(); tc = time.perf_counter() - t
t = time.perf_counter(); r = sreach_point(p, np.zeros(2), "chance-open"); ts = time.perf_counter() - t
print(json.dumps(dict(N=N, tube="wide" if wide else "seed", compile=tc, solve=ts, status=str(r.status),
                      certificate=r.probability, rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024)))
'''


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--horizons", type=int, nargs="+", default=[100, 200, 500])
    args = ap.parse_args()
    print(f"{'N':>5s} {'tube':>5s} {'compile s':>10s} {'solve s':>8s} {'status':>10s} {'certificate':>11s} {'peak MB':>8s}")
    for tube in ("seed", "wide"):
        for N in args.horizons:
            out = subprocess.run([sys.executable, "-c", CASE, str(N), tube], capture_output=True, text=True, check=True)
            r = json.loads(out.stdout.strip().splitlines()[-1])
            print(f"{r['N']:5d} {r['tube']:>5s} {r['compile']:10.2f} {r['solve']:8.2f} {r['status']:>10s} "
                  f"{r['certificate']:11.4f} {r['rss_mb']:8.0f}", flush=True)


if __name__ == "__main__":
    main()
