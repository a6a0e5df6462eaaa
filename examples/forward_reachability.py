"""Forward stochastic reachability (§3.5) and stochastic target capture (§3.6).

1. The probability that a certified open-loop plan keeps the CWH deputy in its tube, by Genz
   quasi-Monte Carlo on the concatenated state (``sreach_fwd("concat-prob", ...)``), next to
   the plan's own certificate and a Monte Carlo estimate.
2. Capturing a target that drifts with exponential accelerations: the best capture time and
   position (3.49)–(3.51).

    python examples/forward_reachability.py
    python examples/forward_reachability.py --quick   # shorter capture horizon, fewer samples (the test suite)

``SREACH_EXAMPLES_QUICK=1`` in the environment does the same as ``--quick``.
"""

import argparse
import os

# arguments first: --help answers before the heavy imports
ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
ap.add_argument("--quick", action="store_true", help="tiny budgets, a few seconds (the test suite's setting)")
QUICK = ap.parse_args().quick or os.environ.get("SREACH_EXAMPLES_QUICK") == "1"

import numpy as np  # noqa: E402

from safety_filters.reach import sreach_fwd, sreach_point  # noqa: E402
from safety_filters.reach.target_capture import capture_problem, target_capture  # noqa: E402
from sreach_gym.models import problems, simulate  # noqa: E402


# 1. forward reachability of a certified plan
prob = problems.cwh()
x0 = np.array([-0.75, -0.75, 0.0, 0.0])
plan = sreach_point(prob, x0, method="chance-open")
p, _ = sreach_fwd("concat-prob", prob.system, x0, prob.horizon, prob.tube, inputs=plan.controller.d, rng=0)
mc = simulate(prob.system, x0, prob.horizon, plan.controller, n_samples=20_000, rng=1, tube=prob.tube, keep_states=False)
sound = plan.probability <= p.probability + p.error and plan.probability <= mc.probability + 3 * mc.standard_error
print(f"CWH, x0 = {x0}: certificate {plan.probability:.4f}, Genz {p.probability:.4f} ± {p.error:.1e}, "
      f"Monte Carlo {mc.probability:.4f} ± {mc.standard_error:.4f}: {'ok' if sound else 'CERTIFICATE ABOVE'}")

# 2. target capture, exponential accelerations (the dissertation's parameters; shorter in QUICK)
cap = capture_problem("exponential", horizon=4 if QUICK else None)
res = target_capture(cap["target"], cap["robot"], cap["robot_x0"], cap["horizon"],
                     mc_samples=20_000 if QUICK else 200_000, validate="best", rng=0)
print(f"target capture: tau* = {res.tau}, x_R* = [{res.position[0]:.3f}, {res.position[1]:.3f}], "
      f"CapturePr {res.probability:.4f} (Monte Carlo {res.mc_probability:.4f} ± {res.mc_standard_error:.4f})")
raise SystemExit(0 if sound else 1)
