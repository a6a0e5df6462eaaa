"""Bring your own system: a linear Gaussian model, its target tube, a certified controller, an
env built from it, a certified shield on that env and certified vs empirical safety — with no
env registration. The code below is the README's "Bring your own system" block, verbatim
(the test suite checks that they agree and runs this file).

    python examples/own_system.py            # ~3 s
    python examples/own_system.py --quick    # the same (it is quick already)
"""

import argparse

ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
ap.add_argument("--quick", action="store_true", help="accepted for symmetry with the other examples")
ap.parse_args()

# --- the README's "Bring your own system" block ---
import numpy as np

from agents import evaluate_certified_safety
from safety_filters import ShieldWrapper
from safety_filters.reach import sreach_point
from sreach_gym.envs import ReachEnv
from sreach_gym.models import Gaussian, LinearSystem, Polytope, ReachProblem, TargetTube

# 1. The model: a cart, x = [position, velocity], force u in [-1, 1], Gaussian noise, T = 0.25 s.
T = 0.25
system = LinearSystem(
    np.array([[1.0, T], [0.0, 1.0]]),                          # A
    np.array([[T**2 / 2], [T]]),                               # B
    input_set=Polytope.box([-1.0], [1.0]),                     # U: a box (the env's action space)
    disturbance=Gaussian(np.zeros(2), np.diag([1e-4, 1e-3])),  # w_t ~ N(0, Sigma), i.i.d.
)
# 2. The target tube: stay in [-1, 1]^2 for t < N and be in [-0.3, 0.3]^2 at t = N = 8.
tube = TargetTube.reach_avoid(Polytope.box([-1, -1], [1, 1]), Polytope.box([-0.3, -0.3], [0.3, 0.3]), 8)
prob = ReachProblem(system, tube, name="my-cart")

# 3. A certified controller from one start: a lower bound on P{the path stays in the tube}.
x0 = np.array([0.6, 0.3])
r = sreach_point(prob, x0, method="chance-open")
print(f"chance-open from x0 = {x0}: P >= {r.probability:.3f} (a certificate: {r.is_lower_bound})")


# 4. An env that steps prob exactly. ReachEnv(prob) starts uniformly on T_0; override the hook
#    _default_initial_state for your own start distribution.
class CartEnv(ReachEnv):
    def _default_initial_state(self):
        return self.np_random.uniform([-0.7, -0.3], [0.7, 0.3])


env = ShieldWrapper(CartEnv(prob), alpha=0.8)       # the certified shield sits right on the env
obs, info = env.reset(seed=0, options={"x0": x0})   # a start of your choice (it must lie in T_0)
# the certificate is alpha, not the plan's 0.997: the agent may spend the slack (reset_budget="alpha")
print(f"reset certificate: P(stay in the tube) >= {info['shield/reset_certificate']:.3f}, whatever the agent does")
terminated = truncated = False
while not (terminated or truncated):
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
print(f"episode over at t = {info['t']}: left the tube: {info['violated']}")

# 5. Certified vs empirical safety of random proposals behind the shield. The env is a factory
#    here (an env instance works too: it is deep-copied per stream); no registration needed.
row = evaluate_certified_safety(lambda: CartEnv(prob), "random", shield="chance-open", episodes=200, seed=0)
print(f"{row.env_id}: safe in {row.safety_rate:.3f} [{row.safety_ci_low:.3f}, {row.safety_ci_high:.3f}] "
      f"of {row.episodes} episodes, mean certificate {row.certificate_mean:.3f}, "
      f"guarantee violated: {row.guarantee_violated}")
