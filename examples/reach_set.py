"""A stochastic reach set (Alg. 6 of the dissertation, chance-constrained ray shooting) of the
double integrator, with its plot and a Monte Carlo check of one vertex's certificate.

    python examples/reach_set.py               # 32 directions
    python examples/reach_set.py --quick       # 8 directions (the test suite)

``SREACH_EXAMPLES_QUICK=1`` in the environment does the same as ``--quick``; the plot goes to
``$SREACH_EXAMPLES_OUT`` (default ``results/examples``).
"""

import argparse
import os

# arguments first: --help answers before the heavy imports
ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
ap.add_argument("--quick", action="store_true", help="tiny budgets, a few seconds (the test suite's setting)")
QUICK = ap.parse_args().quick or os.environ.get("SREACH_EXAMPLES_QUICK") == "1"

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from safety_filters.reach import circle_directions, sreach_set  # noqa: E402
from sreach_gym.models import problems, simulate  # noqa: E402

OUT = os.environ.get("SREACH_EXAMPLES_OUT", os.path.join("results", "examples"))

prob = problems.double_integrator()
alpha = 0.8
res = sreach_set(prob, alpha, method="chance-open", directions=circle_directions(8 if QUICK else 32))
print(f"{prob.name}: {res.vertices.shape[0]} vertices, area {res.volume():.4f}, status {res.status}")

# every vertex comes with the open-loop controller it was certified with: simulate one
i = next(i for i, c in enumerate(res.vertex_controllers) if c is not None)
sim = simulate(prob.system, res.vertices[i], prob.horizon, res.vertex_controllers[i], n_samples=20_000, rng=0,
               tube=prob.tube, keep_states=False)
sound = res.vertex_bounds[i] <= sim.probability + 3 * sim.standard_error  # a lower bound, up to 3 s.e.
print(f"vertex {i}: certificate {res.vertex_bounds[i]:.4f}, Monte Carlo {sim.probability:.4f} "
      f"(± {sim.standard_error:.4f}): {'ok' if sound else 'CERTIFICATE ABOVE MONTE CARLO'}")

fig, ax = plt.subplots(figsize=(5, 5))
prob.tube[0].plot(ax=ax, dims=(0, 1), alpha=0.15, color="tab:blue", label="safe set T_0")
res.plot(ax=ax, dims=(0, 1), color="tab:orange", alpha=0.6, label=f"stochastic reach set, alpha = {alpha}")
ax.legend(fontsize=8)
ax.set_xlabel("position")
ax.set_ylabel("velocity")
os.makedirs(OUT, exist_ok=True)
path = os.path.join(OUT, "reach_set.png")
fig.savefig(path, dpi=110, bbox_inches="tight")
print(f"wrote {path}")
raise SystemExit(0 if sound else 1)
