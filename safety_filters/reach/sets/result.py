"""``SetResult``: the one result type of :func:`~safety_filters.reach.sreach_set`, and
:func:`hull_result`, which turns certified points into the polytope conv(points)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional

import numpy as np

from sreach_gym.models import AffineController
from sreach_gym.models.polytope import Polytope

__all__ = ["SetResult", "hull_result"]


@dataclass
class SetResult:
    """Outcome of :func:`sreach_set`.

    Attributes
    ----------
    polytope : Polytope
        The set (in R^n; a slice carries its equality rows); ``Polytope.empty(n)`` when empty.
    vertices : (k, n) array
        Its extreme points (rows).
    vertex_controllers : list of AffineController or None
        The open-loop controller certified at each vertex (``None`` for Lagrangian sets,
        whose guarantee is a robust closed-loop policy that is not synthesised here).
    vertex_bounds : (k,) array
        chance-open: the a-posteriori certificate 1 − Σδ ≥ α of each vertex's controller.
        genzps-open: the conservative Genz value (estimate − error), or the chance-open
        certificate for vertices that come from the chance-open bracket
        (``extra["vertex_kind"]``). lag-under: α (the set is inside ℒ(α)); lag-over: NaN.
    most_safe_state : (n,) array or None
        x_max of (5.18) (genzps-open: the anchor of the bisection).
    most_safe_probability : float or None
        Its chance-open certificate (genzps-open: the conservative Genz value there).
    status : str
        ``"ok"``, ``"empty"`` (the method certifies nothing at level α), ``"time-budget"``
        (only the directions finished in time), ``"partial"`` (some directions failed).
    method, alpha, solve_time, message
    directions_done, directions_total : int
    extra : dict
        Method diagnostics (anchors, per-style data, timings, executor used, ...).
    """

    polytope: Polytope
    vertices: np.ndarray
    vertex_controllers: List[Optional[AffineController]]
    vertex_bounds: np.ndarray
    most_safe_state: Optional[np.ndarray]
    most_safe_probability: Optional[float]
    status: str
    method: str
    alpha: float
    solve_time: float
    message: str = ""
    directions_done: int = 0
    directions_total: int = 0
    extra: Dict[str, Any] = field(default_factory=dict)
    problem: Any = field(default=None, repr=False)
    slice_basis: Any = field(default=None, repr=False)

    @property
    def is_empty(self) -> bool:
        return self.vertices.shape[0] == 0

    def volume(self) -> float:
        """Volume of the set inside its slice (r-dimensional Lebesgue measure in the slice
        coordinates y, x0 = c + Z y with Z orthonormal; the plain volume without a slice)."""
        if self.is_empty:
            return 0.0
        if self.slice_basis is None:
            return float(self.polytope.volume())
        c, Z = self.slice_basis
        Y = (self.vertices - c) @ Z
        if Y.shape[1] == 1:
            return float(Y.max() - Y.min())
        try:
            from scipy.spatial import ConvexHull

            return float(ConvexHull(Y).volume)
        except Exception:  # degenerate (lower-dimensional) set
            return 0.0

    def plot(self, ax=None, dims=(0, 1), **kwargs):
        """Draw the projection of the set onto the coordinates ``dims`` (a 2-D slice is drawn
        exactly). Returns the matplotlib patch, or ``None`` when the set is empty."""
        import matplotlib.pyplot as plt

        from sreach_gym.models.polytope import draw_polygon

        d = [int(i) for i in dims]
        n = self.polytope.dim
        if len(d) != 2 or d[0] == d[1] or min(d) < 0 or max(d) >= n:
            raise ValueError(f"dims: expected two distinct coordinates in range({n}), got {dims!r}")
        if ax is None:
            ax = plt.gca()
        if self.is_empty:
            return None
        V = np.unique(np.round(self.vertices[:, d], 12), axis=0)
        if V.shape[0] >= 3:
            try:
                from scipy.spatial import ConvexHull

                V = V[ConvexHull(V).vertices]
            except Exception:  # collinear: draw the segment
                pass
        return draw_polygon(ax, V, **kwargs)

    def __repr__(self) -> str:
        return (f"SetResult(method={self.method!r}, alpha={self.alpha}, status={self.status!r}, "
                f"vertices={self.vertices.shape[0]}, directions={self.directions_done}/"
                f"{self.directions_total}, solve_time={self.solve_time:.3f} s)")



def hull_result(points, controllers, bounds, kinds, n, **kw):
    """SetResult whose polytope is conv(points); vertices = extreme points (with their data)."""
    if len(points) == 0:
        return SetResult(Polytope.empty(n), np.zeros((0, n)), [], np.zeros(0), **kw)
    P = np.asarray(points, dtype=float)
    poly = Polytope.from_vertices(P)
    V = poly.vertices()
    keep = []
    scale = max(1.0, float(np.max(np.abs(P))))
    for v in V:
        j = int(np.argmin(np.linalg.norm(P - v, axis=1)))
        if np.linalg.norm(P[j] - v) <= 1e-7 * scale and j not in keep:
            keep.append(j)
    if len(keep) < V.shape[0]:  # qhull returned points that are not inputs (should not happen)
        keep = list(range(P.shape[0]))
    kw.setdefault("extra", {})["vertex_kind"] = [kinds[j] for j in keep]
    return SetResult(poly, P[keep], [controllers[j] for j in keep], np.asarray([bounds[j] for j in keep]), **kw)


def _controller(problem, U):
    return AffineController.open_loop(U, problem.input_dim, problem.disturbance_dim)


