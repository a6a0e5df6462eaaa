r"""Underapproximative interpolation of stochastic reach sets (Theorem 8, §4.5.5; Thm. 9d).

Under Assumption 7 (linear dynamics, convex compact :math:`\mathcal{U}` and tube sets,
log-concave disturbance density) the value function :math:`V_k^*` is log-concave (Thm. 6).
Given :math:`\alpha_1 < \alpha_2` in (0, 1] and :math:`\beta \in [\alpha_1, \alpha_2]`, put

.. math::

    \theta = \frac{\log \alpha_2 - \log \beta}{\log \alpha_2 - \log \alpha_1} \in [0, 1]
    \qquad\text{(4.12)}, \qquad \beta = \alpha_1^{\theta} \alpha_2^{1-\theta}.

For :math:`a \in \mathcal{L}_k^{\pi^*}(\alpha_1)` and :math:`b \in \mathcal{L}_k^{\pi^*}(\alpha_2)`
log-concavity gives :math:`V_k^*(\theta a + (1-\theta) b) \ge V_k^*(a)^\theta V_k^*(b)^{1-\theta}
\ge \beta`. Theorem 8 states this for K paired points and takes their convex hull (4.11).
:func:`interpolate_set` uses the same inequality for *every* pair, i.e. the Minkowski
combination

.. math::

    \theta\, K_1 \oplus (1 - \theta)\, K_2
    = \mathrm{conv}\{\theta v_i + (1-\theta) w_j\} \subseteq \mathcal{L}_k^{\pi^*}(\beta),

which contains the hull of Thm. 8 for any pairing of the vertices (so it is at least as
large) and carries the same guarantee: **if** :math:`K_1 \subseteq \mathcal{L}(\alpha_1)` and
:math:`K_2 \subseteq \mathcal{L}(\alpha_2)` (true under-approximations, e.g. ``lag_under`` or
the ray-shooting sets), the result is an under-approximation of :math:`\mathcal{L}(\beta)`.
By Thm. 9d the same holds for the open-loop sets :math:`\mathcal{K}_0^{\rho^*}` (``W_0^*`` is
log-concave too). ``pairing="vertexwise"`` gives the literal (4.11) hull for sets given as
equally long vertex arrays.
"""

from __future__ import annotations

import math

import numpy as np

from sreach_gym.models.polytope import Polytope
from sreach_gym.models.validation import check_level

__all__ = ["interpolate_set", "interpolation_weight"]


def interpolation_weight(alpha_1: float, alpha_2: float, beta: float) -> float:
    r"""θ of (4.12): the weight of the set at ``alpha_1`` (``alpha_1 != alpha_2``)."""
    a1 = check_level(alpha_1, "alpha_1")
    a2 = check_level(alpha_2, "alpha_2")
    b = check_level(beta, "beta")
    if a1 == a2:
        raise ValueError("alpha_2: expected a threshold different from alpha_1")
    lo, hi = min(a1, a2), max(a1, a2)
    if not (lo - 1e-15 <= b <= hi + 1e-15):
        raise ValueError(f"beta: expected a threshold between {lo} and {hi}, got {beta!r}")
    th = (math.log(a2) - math.log(b)) / (math.log(a2) - math.log(a1))
    return min(1.0, max(0.0, th))


def interpolate_set(set_a, alpha_a: float, set_b, alpha_b: float, beta: float, *, pairing: str = "minkowski"):
    r"""Underapproximative interpolation (Thm. 8): a polytope inside :math:`\mathcal{L}(\beta)`
    from under-approximations of :math:`\mathcal{L}(\alpha_a)` and :math:`\mathcal{L}(\alpha_b)`.

    Parameters
    ----------
    set_a, set_b : Polytope (or, for ``pairing="vertexwise"``, arrays of K points (K, n))
        Under-approximations of the level sets at ``alpha_a`` and ``alpha_b``.
    alpha_a, alpha_b : float in (0, 1]
        Their thresholds (either order).
    beta : float
        Target threshold, between ``alpha_a`` and ``alpha_b`` (inclusive).
    pairing : {"minkowski", "vertexwise"}
        ``"minkowski"`` (default): :math:`\theta K_a \oplus (1-\theta) K_b` with θ of (4.12)
        taken for the set at the smaller threshold (module docstring).
        ``"vertexwise"``: :math:`\mathrm{conv}_i(\theta x_a^{(i)} + (1-\theta) x_b^{(i)})`
        exactly as (4.11), for equally long point arrays.

    Returns
    -------
    Polytope
        Empty when a set that carries positive weight is empty. With
        ``alpha_a == alpha_b == beta`` the convex hull of both sets (inside the convex
        :math:`\mathcal{L}(\beta)`, Thm. 7).

    Raises
    ------
    ValueError
        Thresholds outside (0, 1], ``beta`` not between them, sets of different dimension,
        unbounded sets, unknown ``pairing``.
    """
    a = check_level(alpha_a, "alpha_a")
    b = check_level(alpha_b, "alpha_b")
    bt = check_level(beta, "beta")
    if pairing not in ("minkowski", "vertexwise"):
        raise ValueError(f"pairing: expected 'minkowski' or 'vertexwise', got {pairing!r}")
    if pairing == "vertexwise":
        Xa = np.asarray(set_a.vertices() if isinstance(set_a, Polytope) else set_a, dtype=float)
        Xb = np.asarray(set_b.vertices() if isinstance(set_b, Polytope) else set_b, dtype=float)
        if Xa.ndim != 2 or Xb.ndim != 2 or Xa.shape != Xb.shape:
            raise ValueError(
                f"set_b: vertexwise pairing needs two point arrays of equal shape (K, n), got "
                f"{Xa.shape} and {Xb.shape}"
            )
        if Xa.shape[0] == 0:
            return Polytope.empty(Xa.shape[1])
    else:
        for name, S in (("set_a", set_a), ("set_b", set_b)):
            if not isinstance(S, Polytope):
                raise TypeError(f"{name}: expected a Polytope, got {type(S).__name__}")
        if set_a.dim != set_b.dim:
            raise ValueError(f"set_b: expected dimension {set_a.dim} (as set_a), got {set_b.dim}")
        for name, S in (("set_a", set_a), ("set_b", set_b)):
            if not S.is_bounded():
                raise ValueError(f"{name}: expected a bounded polytope")
    n = set_a.dim if isinstance(set_a, Polytope) else Xa.shape[1]
    if a == b:
        if abs(bt - a) > 1e-15:
            raise ValueError(f"beta: with alpha_a == alpha_b = {a}, beta must equal it, got {beta!r}")
        if pairing == "vertexwise":
            return Polytope.from_vertices(np.vstack([Xa, Xb]))
        parts = [S.vertices() for S in (set_a, set_b) if not S.is_empty()]
        return Polytope.from_vertices(np.vstack(parts)) if parts else Polytope.empty(n)
    th_a = interpolation_weight(a, b, bt)  # weight on the set at alpha_a (4.12 with alpha_1 = a)
    if pairing == "vertexwise":
        return Polytope.from_vertices(th_a * Xa + (1.0 - th_a) * Xb)
    if th_a >= 1.0:
        return set_a
    if th_a <= 0.0:
        return set_b
    if set_a.is_empty() or set_b.is_empty():
        return Polytope.empty(n)
    Va, Vb = set_a.vertices(), set_b.vertices()
    V = (th_a * Va[:, None, :] + (1.0 - th_a) * Vb[None, :, :]).reshape(-1, n)
    return Polytope.from_vertices(V)
