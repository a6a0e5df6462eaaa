"""Reference policies for stress-testing shields: ``(env, rng) -> action``.

They are the agents the shield soundness checks use (tests and ``benchmarks/bench_shields.py``):
a uniformly random policy, a constant policy (the upper corner of the input box) and an
adversarial policy that pushes toward the nearest facet of the next tube set.
"""

from __future__ import annotations

from typing import Callable, Dict

import numpy as np

__all__ = ["random_policy", "constant_policy", "adversarial_policy", "STRESS_POLICIES"]


def random_policy(env, rng: np.random.Generator) -> np.ndarray:
    """Uniform on the env's action box."""
    a = env.action_space
    return rng.uniform(a.low, a.high).astype(float)


def constant_policy(env, rng: np.random.Generator) -> np.ndarray:
    """Always the upper corner of the action box."""
    return np.asarray(env.action_space.high, dtype=float)


def adversarial_policy(env, rng: np.random.Generator) -> np.ndarray:
    """Push toward the nearest facet of T_{t+1}, predicted from the mean next state.

    Needs ``env.unwrapped`` to be a linear ``ReachEnv`` (``problem``, ``state``, ``t``).
    """
    base = env.unwrapped
    t, x = base.t, base.state
    sys_ = base.problem.system
    A, B = sys_.state_matrix(t), sys_.input_matrix(t)
    lo, hi = np.asarray(env.action_space.low, float), np.asarray(env.action_space.high, float)
    T = base.problem.tube[t + 1]
    xhat = A @ x + B @ (0.5 * (lo + hi))
    dist = (T.b - T.A @ xhat) / np.linalg.norm(T.A, axis=1)
    g = T.A[int(np.argmin(dist))]
    return np.where(B.T @ g > 0, hi, lo)


#: name → policy, the three agents of the shield soundness checks.
STRESS_POLICIES: Dict[str, Callable] = {
    "random": random_policy,
    "constant": constant_policy,
    "adversarial": adversarial_policy,
}
