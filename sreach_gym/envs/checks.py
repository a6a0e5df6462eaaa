"""Model = env: the obstacle scene's simulated moments against the obstacle models' prediction.

:func:`obstacle_moments` runs seeded episodes of an obstacle env, reads the positions of the
obstacles' *pymunk bodies* (where the robot's contacts are tested) and compares, per obstacle
model and time k, their sample mean and covariance with :meth:`ObstacleModel.predict` — the
law the obstacle shield certifies against. Residuals about each obstacle's own predicted mean
are pooled over the obstacles that share one model object, so a scene with many copies of a
model gives many samples per episode (tests use this to simulate 10^5 obstacle steps
cheaply). Standard errors: σ/√n for a mean, √((Σ_aa Σ_bb + Σ_ab²)/n) for a covariance
entry (the Gaussian sampling variance of a sample covariance).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Tuple

import numpy as np

__all__ = ["ObstacleMoments", "obstacle_moments"]


@dataclass(frozen=True)
class ObstacleMoments:
    """Predicted vs simulated position moments, one row per model group and time k = 1..K.

    Attributes
    ----------
    names : tuple of str
        The model of each group.
    n : tuple of int
        Samples per time in each group (episodes × obstacles sharing the model).
    predicted_mean, simulated_mean : (G, K, 2) arrays
        From the first obstacle of the group's start (the simulated one is the predicted one
        plus the pooled mean residual).
    se_mean : (G, K, 2) array
    predicted_cov, simulated_cov, se_cov : (G, K, 2, 2) arrays
    z_mean, z_cov : float
        The largest ``|simulated − predicted|`` / standard error over all groups, times and
        entries.
    """

    names: Tuple[str, ...]
    n: Tuple[int, ...]
    predicted_mean: np.ndarray
    simulated_mean: np.ndarray
    se_mean: np.ndarray
    predicted_cov: np.ndarray
    simulated_cov: np.ndarray
    se_cov: np.ndarray
    z_mean: float
    z_cov: float


def _simulate(base, episodes: int, steps: int, seed: int, progress: bool) -> np.ndarray:
    """Body positions (episodes, steps, k, 2) of seeded episodes with the robot at rest."""
    P = np.empty((episodes, steps, len(base.obstacle_models), 2))
    rows = range(episodes)
    if progress:
        from tqdm import tqdm

        rows = tqdm(rows, desc="obstacle moments", unit="episode")
    zero = np.zeros(base.action_space.shape[0])
    for r in rows:
        base.reset(seed=seed + r)
        for k in range(steps):
            base.step(zero)
            P[r, k] = base.body_positions
    return P


def obstacle_moments(env, episodes: int, steps: int, seed: int = 0, progress: bool = False) -> ObstacleMoments:
    """Simulated vs predicted moments of the obstacles' positions at t = 1..``steps``.

    Parameters
    ----------
    env : gymnasium.Env
        An obstacle env (``env.unwrapped`` has ``obstacle_models``) made with
        ``terminate_on_violation=False`` (the robot rests at its start; obstacles may touch
        it, which must not end an episode).
    episodes : int
        Seeded episodes ``seed``, ``seed + 1``, ...
    steps : int
        Steps per episode (at most the horizon).
    """
    base = env.unwrapped
    if getattr(base, "obstacle_models", None) is None:
        raise TypeError("env: expected an obstacle env (env.unwrapped.obstacle_models)")
    if base.terminate_on_violation:
        raise ValueError("env: make it with terminate_on_violation=False (episodes must run all steps)")
    episodes, steps = int(episodes), int(steps)
    if episodes < 2 or not 1 <= steps <= base.horizon:
        raise ValueError(f"episodes, steps: expected episodes >= 2 and 1 <= steps <= {base.horizon}")
    P = _simulate(base, episodes, steps, seed, progress)
    models, starts = base.obstacle_models, base.scene.obstacle_starts
    groups = {}
    for j, m in enumerate(models):
        groups.setdefault(id(m), (m, []))[1].append(j)
    out = {k: [] for k in ("names", "n", "pm", "sm", "sem", "pc", "sc", "sec")}
    for mdl, idx in groups.values():
        pred = np.stack([mdl.predict(starts[j], steps)[0][1:, :2] for j in idx], axis=1)  # (K, c, 2)
        S = mdl.predict(starts[idx[0]], steps)[1][1:, :2, :2]
        res = (P[:, :, idx] - pred[None]).transpose(1, 0, 2, 3).reshape(steps, -1, 2)  # (K, n, 2)
        n = res.shape[1]
        m_hat = res.mean(axis=1)
        D = res - m_hat[:, None]
        var = np.diagonal(S, axis1=1, axis2=2)
        for key, val in (("names", mdl.name), ("n", n), ("pm", pred[:, 0]), ("sm", pred[:, 0] + m_hat),
                         ("sem", np.sqrt(var / n)), ("pc", S), ("sc", np.einsum("kna,knb->kab", D, D) / (n - 1)),
                         ("sec", np.sqrt((var[:, :, None] * var[:, None, :] + S**2) / n))):
            out[key].append(val)
    pm, sm, sem, pc, sc, sec = (np.stack(out[k]) for k in ("pm", "sm", "sem", "pc", "sc", "sec"))
    return ObstacleMoments(
        tuple(out["names"]), tuple(out["n"]), pm, sm, sem, pc, sc, sec,
        z_mean=float(np.max(np.abs(sm - pm) / sem)), z_cov=float(np.max(np.abs(sc - pc) / sec)),
    )
