"""Shared headless drawing for the environments (matplotlib, Agg canvas).

Every env draws the same kinds of things: 2-D polygons (the tube / safe set slice, the target,
keep-out sets), circles (goal, obstacles, robot) and the trajectory so far. :class:`FrameRenderer`
owns one matplotlib :class:`~matplotlib.figure.Figure` on an Agg canvas (no pyplot, no display,
no global state), draws the static background once and only updates the dynamic artists per
frame, and returns an ``(H, W, 3)`` ``uint8`` array. ``render_mode="human"`` shows the same
frame in a pyplot window when an interactive backend is available.

:func:`polygon_2d` turns a :class:`~sreach_gym.models.Polytope` of any dimension into the
vertices of a 2-D picture of it: the exact projection for axis-aligned boxes (and 2-D sets),
otherwise the slice through a central point of the set (documented per env).
"""

from __future__ import annotations

import warnings
from typing import Iterable, List, Optional, Sequence, Tuple

import numpy as np

from ..models.polytope import order_ccw

__all__ = ["FrameRenderer", "LazyRendererMixin", "polygon_2d", "order_polygon", "overlay_polygons"]

_NON_INTERACTIVE = {"agg", "pdf", "ps", "svg", "pgf", "cairo", "template"}


def order_polygon(V: np.ndarray) -> np.ndarray:
    """Vertices of a convex polygon in counter-clockwise order (duplicates removed)."""
    V = np.asarray(V, dtype=float)
    if V.shape[0] < 3:
        return V
    V = order_ccw(V)
    keep = np.ones(len(V), dtype=bool)
    keep[1:] = np.any(np.abs(np.diff(V, axis=0)) > 1e-12, axis=1)
    return V[keep]


def polygon_2d(P, dims: Sequence[int] = (0, 1)) -> Optional[np.ndarray]:
    """Vertices (k, 2) of a 2-D picture of the polytope ``P`` on coordinates ``dims``.

    - 2-D sets: the set itself.
    - Axis-aligned boxes: the exact projection (a rectangle).
    - Otherwise: the slice with the other coordinates fixed at the midpoint of the set's
      bounding box (at its Chebyshev centre when that slice is empty). For the sets used
      here (e.g. the CWH cone × velocity box) the slice equals the projection.

    Returns ``None`` when there is nothing to draw (empty or unbounded picture).
    """
    d = [int(i) for i in dims]
    if len(d) != 2:
        raise ValueError(f"dims: expected two coordinate indices, got {dims!r}")
    n = P.dim
    if n == 2 and d in ([0, 1], [1, 0]):
        S = P if d == [0, 1] else P.slice(d, None)
    else:
        bb = P.box_bounds()
        if bb is not None:
            lo, hi = bb[0][d], bb[1][d]
            if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))) or np.any(hi < lo):
                return None
            return np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
        rest = [i for i in range(n) if i not in d]
        lo, hi = P.bounding_box()
        mid = 0.5 * (lo + hi)
        if not np.all(np.isfinite(mid[rest])):
            centre, _ = P.chebyshev_center()
            if centre is None:
                return None
            mid = np.asarray(centre, dtype=float)
        S = P.slice(d, {i: float(mid[i]) for i in rest})
        if S.is_empty():
            centre, _ = P.chebyshev_center()
            if centre is None:
                return None
            S = P.slice(d, {i: float(centre[i]) for i in rest})
    if S.is_empty() or not S.is_bounded():
        return None
    V = S.vertices()
    if V.shape[0] < 3:
        return None
    return order_polygon(V)


def _vertex_array(item) -> Optional[np.ndarray]:
    """``item`` as (k, 2) float vertices when it is a numeric array of that shape, else None."""
    if isinstance(item, np.ndarray) and item.dtype.kind not in "fiu":
        return None
    try:
        V = np.asarray(item, dtype=float)
    except (TypeError, ValueError):
        return None
    return V if V.ndim == 2 and V.shape[1] == 2 else None


def overlay_polygons(polygons, dims: Sequence[int] = (0, 1), name: str = "polygons") -> List[np.ndarray]:
    """Vertex arrays (k, 2) to draw for ``polygons`` (see :meth:`ReachEnv.render_overlay`).

    ``polygons`` is a Polytope, a (k, 2) vertex array, ``None``, or a (nested) iterable of
    them. A 2-D polytope is drawn as it is, a higher-dimensional one is projected onto
    ``dims``; empty polytopes are skipped; unbounded ones, vertex arrays with fewer than
    three rows and anything else raise (``ValueError`` / ``TypeError`` naming ``name``).
    """
    d = [int(i) for i in dims]
    out: List[np.ndarray] = []

    def visit(item, path):
        if item is None:
            return
        if hasattr(item, "A") and hasattr(item, "b") and hasattr(item, "dim"):
            if item.dim < 2:
                raise ValueError(f"{name}{path}: expected a polytope of dimension >= 2, got {item.dim}")
            P = item if item.dim == 2 else item.project(d)
            if P.is_empty():
                return
            if not P.is_bounded():
                raise ValueError(f"{name}{path}: the polytope must be bounded")
            V = P.vertices()
            if V.shape[0] >= 3:
                out.append(order_polygon(V))
            return
        if isinstance(item, (str, bytes)) or not hasattr(item, "__iter__"):
            raise TypeError(f"{name}{path}: expected Polytope objects or (k, 2) vertex arrays, got {type(item).__name__}")
        V = _vertex_array(item)
        if V is not None:
            if V.shape[0] < 3 or not np.isfinite(V).all():
                raise ValueError(f"{name}{path}: expected at least 3 finite vertices, got shape {V.shape}")
            out.append(V.copy())
            return
        for i, sub in enumerate(item):
            visit(sub, f"{path}[{i}]")

    visit(polygons, "")
    return out


class FrameRenderer:
    """One Agg figure: a static background plus per-frame dynamic artists.

    Parameters
    ----------
    xlim, ylim : pair of float
        Axis limits.
    xlabel, ylabel, title : str
    size : (width, height) in pixels
    dpi : int
    equal_aspect : bool
        Use equal axis scaling (maps, positions); ``False`` for mixed units.
    """

    def __init__(
        self,
        xlim,
        ylim,
        *,
        xlabel: str = "",
        ylabel: str = "",
        title: str = "",
        size: Tuple[int, int] = (480, 480),
        dpi: int = 80,
        equal_aspect: bool = False,
    ):
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        w, h = int(size[0]), int(size[1])
        if w < 16 or h < 16:
            raise ValueError(f"size: expected at least 16 x 16 pixels, got {size!r}")
        self.fig = Figure(figsize=(w / dpi, h / dpi), dpi=dpi, layout="constrained")
        self.canvas = FigureCanvasAgg(self.fig)
        self.ax = self.fig.add_subplot(1, 1, 1)
        self.ax.set_xlim(*xlim)
        self.ax.set_ylim(*ylim)
        if equal_aspect:
            self.ax.set_aspect("equal", adjustable="box")
        self.ax.set_xlabel(xlabel)
        self.ax.set_ylabel(ylabel)
        self.ax.grid(True, alpha=0.3)
        self._title = title
        self.ax.set_title(title, fontsize=10)
        (self._traj,) = self.ax.plot([], [], "-", color="tab:blue", lw=1.5, marker=".", ms=4)
        (self._head,) = self.ax.plot([], [], "o", color="tab:blue", ms=7, mec="k")
        self._dynamic = []
        self._settled = False
        self._human_fig = None
        self._human_img = None
        self._warned_human = False


    # ------------------------------------------------------------------ static background
    def polygon(self, vertices, **style):
        """Add a static polygon (e.g. a tube slice); ``None`` vertices are ignored."""
        from matplotlib.patches import Polygon

        if vertices is None:
            return None
        opts = dict(closed=True, alpha=0.25, lw=1.0)
        opts.update(style)
        patch = Polygon(np.asarray(vertices, dtype=float), **opts)
        self.ax.add_patch(patch)
        return patch

    def circle(self, centre, radius, **style):
        """Add a static circle (e.g. the goal)."""
        from matplotlib.patches import Circle

        opts = dict(alpha=0.3)
        opts.update(style)
        patch = Circle(tuple(np.asarray(centre, dtype=float)[:2]), float(radius), **opts)
        self.ax.add_patch(patch)
        return patch

    # ------------------------------------------------------------------ frames
    def frame(
        self,
        trajectory,
        *,
        title: Optional[str] = None,
        polygons: Iterable = (),
        circles: Iterable = (),
        head_color: str = "tab:blue",
    ) -> np.ndarray:
        """Draw one frame and return it as an ``(H, W, 3)`` ``uint8`` array.

        Parameters
        ----------
        trajectory : (k, 2) array
            Points visited so far (the last one is marked).
        title : str, optional
        polygons : iterable of (vertices, style dict)
            Per-frame polygons (current tube set, keep-out sets).
        circles : iterable of (centre, radius, style dict)
            Per-frame circles (obstacles, robot).
        """
        from matplotlib.patches import Circle, Polygon

        for art in self._dynamic:
            art.remove()
        self._dynamic = []
        for V, style in polygons:
            if V is None:
                continue
            opts = dict(closed=True, alpha=0.3, lw=1.0)
            opts.update(style)
            p = Polygon(np.asarray(V, dtype=float), **opts)
            self.ax.add_patch(p)
            self._dynamic.append(p)
        for c, r, style in circles:
            opts = dict(alpha=0.8)
            opts.update(style)
            p = Circle((float(c[0]), float(c[1])), float(r), **opts)
            self.ax.add_patch(p)
            self._dynamic.append(p)
        T = np.asarray(trajectory, dtype=float).reshape(-1, 2)
        self._traj.set_data(T[:, 0], T[:, 1])
        if len(T):
            self._head.set_data(T[-1:, 0], T[-1:, 1])
            self._head.set_color(head_color)
        else:
            self._head.set_data([], [])
        self.ax.set_title(self._title if title is None else title, fontsize=10)
        if not self._settled:  # the constrained layout settles on the first draw
            self.canvas.draw()
            self._settled = True
        self.canvas.draw()
        buf = np.asarray(self.canvas.buffer_rgba())
        return np.ascontiguousarray(buf[..., :3], dtype=np.uint8).copy()

    def show(self, frame: np.ndarray, fps: float = 4.0) -> None:
        """Show ``frame`` in a pyplot window (``render_mode="human"``).

        With a non-interactive matplotlib backend (e.g. Agg on a headless machine) a
        warning is issued once and nothing is shown.
        """
        import matplotlib
        import matplotlib.pyplot as plt

        backend = str(matplotlib.get_backend()).lower()
        if backend in _NON_INTERACTIVE or "inline" in backend:
            if not self._warned_human:
                warnings.warn(
                    f"render_mode='human': matplotlib backend {backend!r} cannot open a window; "
                    "use render_mode='rgb_array' on headless machines",
                    stacklevel=3,
                )
                self._warned_human = True
            return
        if self._human_fig is None or not plt.fignum_exists(self._human_fig.number):
            self._human_fig = plt.figure(figsize=(frame.shape[1] / 80, frame.shape[0] / 80))
            ax = self._human_fig.add_axes([0, 0, 1, 1])
            ax.axis("off")
            self._human_img = ax.imshow(frame)
        else:
            self._human_img.set_data(frame)
        self._human_fig.canvas.draw_idle()
        plt.pause(1.0 / max(float(fps), 1e-3))

    def close(self) -> None:
        if self._human_fig is not None:
            import matplotlib.pyplot as plt

            plt.close(self._human_fig)
            self._human_fig = None
        self.fig.clear()


class LazyRendererMixin:
    """What every env shares about its :class:`FrameRenderer` (``self._renderer``, built on the
    first ``render()``): the ``human``/``rgb_array`` return, ``close()``, and pickling without
    the matplotlib figure (it is rebuilt lazily after unpickling)."""

    _renderer = None

    def _deliver(self, frame):
        """``rgb_array``: return the frame; ``human``: show it and return ``None``."""
        if self.render_mode == "human":
            self._renderer.show(frame, self.metadata["render_fps"])
            return None
        return frame

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        super().close()

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_renderer"] = None
        return state
