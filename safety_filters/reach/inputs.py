"""Input-set helpers shared by the sampling and QMC point methods (particle, voronoi, genzps):
support functions of 𝒰^N and the repair of solver round-off in U ∈ 𝒰^N."""

from __future__ import annotations

from typing import Optional

import numpy as np

__all__ = ["lifted_input_support", "restore_input_feasibility"]


def lifted_input_support(input_set, C: np.ndarray) -> np.ndarray:
    r"""σ_{𝒰^N}(c) = Σ_t σ_𝒰(c_t) for the rows c of ``C`` (k, mN), c_t the t-th m-block.

    Closed form for boxes, vertex maximum for small bounded sets, HiGHS otherwise. Returns
    ``+inf`` where 𝒰 is unbounded in a needed direction.
    """
    k, mN = C.shape
    m = input_set.dim
    blocks = C.reshape(k * (mN // m), m)
    box = input_set.box_bounds()
    if box is not None:
        lo, hi = box
        with np.errstate(invalid="ignore"):
            vals = np.where(blocks > 0, blocks * hi, np.where(blocks < 0, blocks * lo, 0.0))
        vals = np.where(np.isnan(vals), np.inf, vals).sum(axis=1)
    else:
        vals = None
        if m <= 6 and input_set.is_bounded():
            V = np.asarray(input_set.vertices(), dtype=float)
            if V.ndim == 2 and V.shape[0] > 0:
                vals = np.max(blocks @ V.T, axis=1)
        if vals is None:
            vals = np.asarray(input_set.support(blocks), dtype=float)
    return vals.reshape(k, mN // m).sum(axis=1)


def restore_input_feasibility(U: np.ndarray, problem, anchor: Optional[np.ndarray] = None) -> np.ndarray:
    """Undo solver round-off in P U ≤ q: clip for boxes, else pull back toward a feasible
    ``anchor`` (exact, since 𝒰^N is convex). Returns the corrected U."""
    data = problem.compile()
    if problem.system.input_set is None or U.size == 0:
        return U
    if data.input_box is not None:
        return np.clip(U, data.input_lower, data.input_upper)
    P, q = data.P, data.q
    viol = P @ U - q
    if np.max(viol, initial=-np.inf) <= 1e-12 or anchor is None:
        return U
    d = U - anchor
    Pd = P @ d
    slack = q - P @ anchor
    pos = Pd > 1e-15
    t = 1.0 if not np.any(pos) else float(min(1.0, np.min(np.maximum(slack[pos], 0.0) / Pd[pos])))
    return anchor + t * d
