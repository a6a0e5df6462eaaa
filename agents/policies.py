"""Reference policies for stress-testing shields: ``(env, rng) -> action``.

They are the agents the shield soundness checks use (tests and ``benchmarks/bench_shields.py``,
``benchmarks/bench_authority.py``): a uniformly random policy, a constant policy (the upper
corner of the input box), an adversarial policy that pushes toward the nearest facet of the
next tube set, and the harder adversaries of :data:`ADVERSARIAL_POLICIES` — follow the
shield's own plan and push only in the last steps, hop between input-box corners, bang-bang —
plus :func:`noisy_plan_follower`, the near-certified agent whose authority the shield must
respect.
"""

from __future__ import annotations

from typing import Callable, Dict

import numpy as np

__all__ = ["seen_state", "random_policy", "constant_policy", "adversarial_policy", "follow_then_push_policy",
           "corner_hopping_policy", "bang_bang_policy", "noisy_plan_follower", "chase_obstacle_policy",
           "STRESS_POLICIES", "ADVERSARIAL_POLICIES"]


def random_policy(env, rng: np.random.Generator) -> np.ndarray:
    """Uniform on the env's action box."""
    a = env.action_space
    return rng.uniform(a.low, a.high).astype(float)


def constant_policy(env, rng: np.random.Generator) -> np.ndarray:
    """Always the upper corner of the action box."""
    return np.asarray(env.action_space.high, dtype=float)


def seen_state(base) -> np.ndarray:
    """The state as the agent sees it: ``state`` when the env observes it exactly, else the
    least-squares reading C⁺ y of the measurement (an agent never reads the hidden state)."""
    mm = getattr(base, "measurement_model", None)
    if mm is None:
        return base.state
    return np.linalg.pinv(mm.C) @ base.measurement


def adversarial_policy(env, rng: np.random.Generator) -> np.ndarray:
    """Push toward the nearest facet of T_{t+1}, predicted from the mean next state as seen from
    the observation (:func:`seen_state`: the measurement when the env observes through noise).

    Needs ``env.unwrapped`` to be a linear ``ReachEnv`` (``problem``, ``state``, ``t``).
    """
    base = env.unwrapped
    t, x = base.t, seen_state(base)
    sys_ = base.problem.system
    A, B = sys_.state_matrix(t), sys_.input_matrix(t)
    lo, hi = np.asarray(env.action_space.low, float), np.asarray(env.action_space.high, float)
    T = base.problem.tube[t + 1]
    xhat = A @ x + B @ (0.5 * (lo + hi))
    dist = (T.b - T.A @ xhat) / np.linalg.norm(T.A, axis=1)
    g = T.A[int(np.argmin(dist))]
    return np.where(B.T @ g > 0, hi, lo)


def _shield(env):
    """The shield of a ShieldWrapper somewhere in the wrapper stack (None without one)."""
    try:
        return env.get_wrapper_attr("shield")
    except AttributeError:
        return None


def _plan_input(env) -> np.ndarray:
    """The shield's plan input at this step (the box centre without a shield)."""
    sh = _shield(env)
    if sh is not None and sh.plan is not None:
        return np.asarray(sh.plan.first_input(), dtype=float)
    a = env.action_space
    return 0.5 * (np.asarray(a.low, float) + np.asarray(a.high, float))


def follow_then_push_policy(env, rng: np.random.Generator, last: int = 2) -> np.ndarray:
    """Follow the shield's certified plan, then push toward the nearest facet (at full input)
    in the last ``last`` steps, where no remainder can compensate."""
    base = env.unwrapped
    if base.t >= base.horizon - last:
        return adversarial_policy(env, rng)
    return _plan_input(env)


def corner_hopping_policy(env, rng: np.random.Generator) -> np.ndarray:
    """A random corner of the input box at every step."""
    a = env.action_space
    lo, hi = np.asarray(a.low, float), np.asarray(a.high, float)
    return np.where(rng.random(lo.shape) < 0.5, lo, hi)


def bang_bang_policy(env, rng: np.random.Generator, period: int = 3) -> np.ndarray:
    """All inputs at the upper bound for ``period`` steps, then at the lower bound, and so on."""
    a = env.action_space
    return np.asarray(a.high if (env.unwrapped.t // period) % 2 == 0 else a.low, dtype=float)


def noisy_plan_follower(noise: float) -> Callable:
    """The shield plan's own input plus Gaussian noise of s.d. ``noise`` × the half-width of U
    (a near-certified agent: an authority-respecting shield should rarely override it)."""
    def policy(env, rng: np.random.Generator) -> np.ndarray:
        a = env.action_space
        half = 0.5 * (np.asarray(a.high, float) - np.asarray(a.low, float))
        return _plan_input(env) + rng.normal(0.0, noise * half)

    policy.__name__ = f"noisy_plan_follower({noise:g})"
    return policy


def chase_obstacle_policy(env, rng: np.random.Generator) -> np.ndarray:
    """Obstacle env: full thrust toward the nearest obstacle's observed position (needs
    ``env.unwrapped.obstacle_states``); the input box is taken to be a box around 0."""
    base = env.unwrapped
    x, X = base.state, np.asarray(base.obstacle_states, dtype=float)
    d = X[np.argmin(np.linalg.norm(X[:, :2] - x[:2], axis=1)), :2] - x[:2]
    hi = np.asarray(env.action_space.high, dtype=float)
    return np.clip(float(np.min(hi)) * d / max(float(np.linalg.norm(d)), 1e-9), env.action_space.low, hi)


#: name → policy, the three agents of the shield soundness checks.
STRESS_POLICIES: Dict[str, Callable] = {
    "random": random_policy,
    "constant": constant_policy,
    "adversarial": adversarial_policy,
}


#: the harder adversaries of the authority/soundness benchmarks (issue [H]).
ADVERSARIAL_POLICIES: Dict[str, Callable] = {
    "facet-push": adversarial_policy,
    "follow-then-push": follow_then_push_policy,
    "corner-hopping": corner_hopping_policy,
    "bang-bang": bang_bang_policy,
}
