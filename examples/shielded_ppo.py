"""Train PPO behind a certified shield with plain Gymnasium + stable-baselines3, then check
the shield's certificate against the empirical safety rate.

    python examples/shielded_ppo.py            # 20 000 steps, 1000 evaluation episodes (~1.5 min on 2 cores)
    python examples/shielded_ppo.py --quick    # 256 steps, 20 episodes: a few seconds (the test suite)

``SREACH_EXAMPLES_QUICK=1`` in the environment does the same as ``--quick``.
"""

import argparse
import os

# arguments first: --help answers before the heavy imports
ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
ap.add_argument("--quick", action="store_true", help="tiny budgets, a few seconds (the test suite's setting)")
QUICK = ap.parse_args().quick or os.environ.get("SREACH_EXAMPLES_QUICK") == "1"

import gymnasium as gym  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from gymnasium.wrappers import RescaleAction  # noqa: E402
from stable_baselines3 import PPO  # noqa: E402

import sreach_gym  # noqa: E402,F401  (registers the sreach_gym/... envs)
from agents import evaluate_certified_safety  # noqa: E402
from safety_filters import ShieldWrapper  # noqa: E402

ENV_ID = "sreach_gym/CwhRendezvous-v0"
torch.set_num_threads(1)  # small MLPs: one thread is fastest (agents.train does the same)

# The shield sits right on the env (it steps with the env's exact state); rescaling for the
# agent goes above it.
shielded = ShieldWrapper(gym.make(ENV_ID), method="chance-open", alpha=0.8)
ones = np.ones(shielded.action_space.shape, dtype=np.float32)
env = RescaleAction(shielded, -ones, ones)
obs, info = env.reset(seed=0)
print(f"certificate at reset: P(stay in the tube) >= {info['shield/reset_certificate']:.3f}, whatever the agent does")

model = PPO("MlpPolicy", env, n_steps=64 if QUICK else 1024, batch_size=64, seed=0, device="auto", verbose=0)
model.learn(total_timesteps=256 if QUICK else 20_000)

row = evaluate_certified_safety(ENV_ID, model, shield={"method": "chance-open", "alpha": 0.8},
                                episodes=20 if QUICK else 1000, seed=10_000)
print(f"PPO behind the shield: safety {row.safety_rate:.3f} [{row.safety_ci_low:.3f}, {row.safety_ci_high:.3f}] "
      f"(95% Clopper-Pearson), mean certificate {row.certificate_mean:.3f}, "
      f"interventions/step {row.intervention_rate:.2f}, guarantee violated: {row.guarantee_violated}")
