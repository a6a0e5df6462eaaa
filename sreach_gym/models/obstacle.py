r"""Rigid-body obstacles with linear stochastic dynamics (§3.5.1, §3.7.1, (3.58)).

An obstacle is a rigid body that only translates (Assumption 2). Its *state* follows the
linear stochastic dynamics (3.58)

.. math::

    x_{t+1} = A x_t + B u_t + F a_t, \qquad a_t \sim \mathbb{P}_a \ \text{i.i.d.},

with a known input sequence :math:`u_t` (zero when absent), its *position* is
:math:`y_t = C x_t`, and the set it occupies is :math:`\mathcal{O}(y_t) = \{y_t\} \oplus
\mathcal{O}(0)` (Lemma 4a) for a compact convex shape :math:`\mathcal{O}(0)` of non-zero
measure (Assumption 1). A robot of shape :math:`\mathcal{R}(0)` collides with the obstacle
exactly when the robot's reference point lies in the *augmented* shape
:math:`\mathcal{O}^+(0) = \mathcal{O}(0) \oplus (-\mathcal{R}(0))` (§3.7.1).

The position at time :math:`\tau` is an affine function of the disturbances (3.2),

.. math::

    y_\tau = C\big(A^\tau x_0 + \mathscr{C}_U(\tau) U + \mathscr{C}_W(\tau) W\big),

so its law is computed exactly with the lifted matrices of :class:`LinearSystem` and the
random-vector algebra (a :class:`Gaussian` for Gaussian disturbances; an affine image with an
exact characteristic function (3.6) otherwise). This layer does no probability computation:
the probabilistic occupancy function and occupied sets live in
``safety_filters.reach.occupancy``.

Classes
-------
ConvexShape
    A compact convex body :math:`\mathcal{O}(0) \subset \mathbb{R}^q`: a polytope, an
    ellipsoid (a ball), or the Minkowski sum of one of each (a rounded polytope), with exact
    support function, membership, volume and, in the plane, an exact boundary description.
RigidBodyObstacle
    Dynamics + output map + shape, with the predicted position distribution.
"""

from __future__ import annotations

from typing import Optional

import numpy as np

from .validation import as_generator, as_matrix, as_points, as_vector, check_positive_int
from .ellipsoid import Ellipsoid
from .polytope import Polytope, order_ccw
from .random_vectors import (
    AffineRandomVector,
    Gaussian,
    IndependentConcatenation,
    Laplace,
    RandomVector,
    Uniform,
)
from .system import LinearSystem

__all__ = ["ConvexShape", "RigidBodyObstacle", "is_centrally_symmetric_law"]

_TOL = 1e-9



class ConvexShape:
    r"""Compact convex body :math:`\mathcal{O}(0) = P \oplus E` with :math:`P` a polytope and
    :math:`E` an ellipsoid (either may be absent, not both).

    The shape is expressed relative to the body's reference point (its "position"); it need
    not be centred at the origin, but Propositions 1 and 3 use central symmetry about the
    origin (:meth:`is_centrally_symmetric`).

    Parameters
    ----------
    polytope : Polytope, optional
        Bounded, full-dimensional polytope part.
    ellipsoid : Ellipsoid, optional
        Non-degenerate ellipsoid part (a ball is ``Ellipsoid.ball(center, r)``).

    Notes
    -----
    Use :meth:`from_spec` to build a shape from user input: it accepts a ``Polytope``, an
    ``Ellipsoid``, a positive number (the radius of a Euclidean ball, with ``dim=``), an array of
    vertices of a *convex* polygon/polytope (rejected when some point is not a vertex of the
    hull, i.e. the point set describes a non-convex body), or another ``ConvexShape``.
    """

    __array_ufunc__ = None

    def __init__(self, polytope: Optional[Polytope] = None, ellipsoid: Optional[Ellipsoid] = None):
        if polytope is None and ellipsoid is None:
            raise ValueError("ConvexShape: expected a polytope part, an ellipsoid part, or both")
        dims = set()
        if polytope is not None:
            if not isinstance(polytope, Polytope):
                raise TypeError(f"polytope: expected a Polytope, got {type(polytope).__name__}")
            if polytope.is_empty():
                raise ValueError("shape: the polytope is empty (a rigid body needs non-zero volume)")
            if not polytope.is_bounded():
                raise ValueError("shape: the polytope is unbounded (a rigid body must be compact)")
            if not polytope.is_full_dimensional():
                raise ValueError(
                    "shape: the polytope is not full-dimensional (Assumption 1: a rigid body has "
                    "non-zero Lebesgue measure)"
                )
            dims.add(polytope.dim)
        if ellipsoid is not None:
            if not isinstance(ellipsoid, Ellipsoid):
                raise TypeError(f"ellipsoid: expected an Ellipsoid, got {type(ellipsoid).__name__}")
            if ellipsoid.is_degenerate():
                raise ValueError(
                    "shape: the ellipsoid is degenerate (singular shape matrix); a rigid body "
                    "needs non-zero volume (Assumption 1)"
                )
            dims.add(ellipsoid.dim)
        if len(dims) != 1:
            raise ValueError(f"shape: the polytope and ellipsoid parts have different dimensions {sorted(dims)}")
        self._dim = dims.pop()
        self._P = polytope
        self._E = ellipsoid
        self._V = None
        if polytope is not None:
            V = np.asarray(polytope.vertices(), dtype=float)
            if self._dim == 2:
                V = order_ccw(V)
            V = np.array(V)
            V.setflags(write=False)
            self._V = V

    # ------------------------------------------------------------------------------------
    @classmethod
    def from_spec(cls, shape, dim: Optional[int] = None) -> "ConvexShape":
        """Build a shape from a Polytope, Ellipsoid, ConvexShape, a ball radius or vertices.

        Parameters
        ----------
        shape : Polytope, Ellipsoid, ConvexShape, float or array_like (k, q)
            A number is the radius of a Euclidean ball centred at the origin (``dim`` needed);
            an array lists the vertices of a convex body (every point must be a vertex of the
            convex hull; in the plane they must also be listed in cyclic order, so that the
            polygon they describe is the hull).
        dim : int, optional
            Expected dimension; a mismatch raises ``ValueError``.
        """
        if isinstance(shape, ConvexShape):
            out = shape
        elif isinstance(shape, Polytope):
            out = cls(polytope=shape)
        elif isinstance(shape, Ellipsoid):
            out = cls(ellipsoid=shape)
        elif isinstance(shape, (int, float, np.integer, np.floating)) and not isinstance(shape, bool):
            r = float(shape)
            if not np.isfinite(r) or r <= 0:
                raise ValueError(
                    f"shape: a ball radius must be a finite number > 0 (Assumption 1), got {shape!r}"
                )
            if dim is None:
                raise ValueError("shape: a ball given by its radius needs the dimension (dim=)")
            out = cls(ellipsoid=Ellipsoid.ball(np.zeros(dim), r))
        elif isinstance(shape, (list, tuple)) and len(shape) > 0 and all(
            isinstance(s, (Polytope, Ellipsoid, ConvexShape)) for s in shape
        ):
            raise ValueError(
                "shape: a list of sets describes their union, which is not convex in general; "
                "pass one convex set (e.g. Polytope.from_vertices of all points for the hull)"
            )
        else:
            try:
                V = np.asarray(shape, dtype=float)
            except (TypeError, ValueError) as exc:
                raise TypeError(
                    "shape: expected a Polytope, Ellipsoid, ConvexShape, a ball radius or an array "
                    f"of vertices, got {type(shape).__name__}"
                ) from exc
            out = cls.from_vertices(V)
        if dim is not None and out.dim != dim:
            raise ValueError(f"shape: expected a set in R^{dim} (the position space), got dimension {out.dim}")
        return out

    @classmethod
    def from_vertices(cls, V, tol: float = 1e-9) -> "ConvexShape":
        """Convex body with the given vertices; non-convex point sets are rejected.

        Raises
        ------
        ValueError
            If some point lies strictly inside the convex hull of the others (the point set
            does not describe a convex body), or, in the plane, if the points are not listed in
            the cyclic order of the hull (a self-intersecting or non-convex polygon), or the
            hull has no interior.
        """
        V = as_matrix(V, "shape (vertices)")
        k, q = V.shape
        if k < q + 1:
            raise ValueError(f"shape: {k} vertices in R^{q} cannot bound a body of non-zero volume")
        P = Polytope.from_vertices(V)
        if not P.is_full_dimensional():
            raise ValueError("shape: the vertices span a lower-dimensional set (zero volume, Assumption 1)")
        # every given point must lie on the boundary of the hull (interior points mean the
        # polygon / point set the user had in mind is not convex)
        An, bn = P.A / np.linalg.norm(P.A, axis=1, keepdims=True), P.b / np.linalg.norm(P.A, axis=1)
        slack = bn[None, :] - V @ An.T  # >= 0
        scale = max(1.0, float(np.max(np.abs(V))))
        on_boundary = np.min(slack, axis=1) <= tol * scale
        if not np.all(on_boundary):
            bad = np.flatnonzero(~on_boundary)
            raise ValueError(
                f"shape: the points {bad.tolist()} lie strictly inside the convex hull of the others, "
                "so the vertex list describes a non-convex body; a rigid-body shape must be convex "
                "(pass Polytope.from_vertices(V) explicitly to use the convex hull)"
            )
        if q == 2:
            hull = np.asarray(P.vertices())
            # cyclic order: walking the given list must turn consistently (all cross products of
            # consecutive edges of one sign, ignoring collinear points)
            W = V
            d1 = np.roll(W, -1, axis=0) - W
            d2 = np.roll(W, -2, axis=0) - np.roll(W, -1, axis=0)
            cross = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
            big = np.abs(cross) > tol * scale**2
            # total turning must be exactly one revolution for a simple convex polygon
            ang = np.arctan2(d1[:, 1], d1[:, 0])
            turn = np.diff(np.concatenate([ang, ang[:1]]))
            turn = (turn + np.pi) % (2 * np.pi) - np.pi
            if not (np.all(cross[big] > 0) or np.all(cross[big] < 0)) or abs(abs(turn.sum()) - 2 * np.pi) > 1e-6:
                raise ValueError(
                    "shape: the vertices are not listed in the cyclic order of their convex hull, so "
                    "the polygon they describe is self-intersecting or non-convex; a rigid-body "
                    "shape must be convex"
                )
            del hull
        return cls(polytope=P)

    @classmethod
    def ball(cls, radius: float, dim: int = 2) -> "ConvexShape":
        """Euclidean ball of the given radius centred at the origin."""
        return cls.from_spec(float(radius), dim=check_positive_int(dim, "dim"))

    @classmethod
    def box(cls, half_widths) -> "ConvexShape":
        """Axis-aligned box ``[-h, h]`` centred at the origin (``Box(0, a)`` of §3.6)."""
        h = as_vector(half_widths, "half_widths")
        if np.any(h <= 0):
            raise ValueError(f"half_widths: expected positive numbers, got {h!r}")
        return cls(polytope=Polytope.box(-h, h))

    # ------------------------------------------------------------------------------------
    @property
    def dim(self) -> int:
        """Dimension :math:`q` of the position space."""
        return self._dim

    @property
    def polytope(self) -> Optional[Polytope]:
        """The polytope summand (``None`` when absent)."""
        return self._P

    @property
    def ellipsoid(self) -> Optional[Ellipsoid]:
        """The ellipsoid summand (``None`` when absent)."""
        return self._E

    @property
    def vertices(self) -> Optional[np.ndarray]:
        """Vertices of the polytope summand (counter-clockwise in the plane), or ``None``."""
        return self._V

    @property
    def kind(self) -> str:
        """``"box"``, ``"polytope"``, ``"ball"``, ``"ellipsoid"`` or ``"sum"``."""
        if self._P is not None and self._E is not None:
            return "sum"
        if self._P is not None:
            return "box" if self._P.box_bounds(bounded=True) is not None else "polytope"
        Q = self._E.shape
        return "ball" if np.allclose(Q, Q[0, 0] * np.eye(self._dim), rtol=1e-12, atol=0) else "ellipsoid"

    def box_bounds(self):
        """``(lower, upper)`` if the shape is an axis-aligned box, else ``None``."""
        if self._E is not None:
            return None
        return self._P.box_bounds(bounded=True)

    def is_polytope(self) -> bool:
        return self._E is None

    def as_polytope(self) -> Polytope:
        """The shape as a Polytope (only when it has no ellipsoid part)."""
        if self._E is not None:
            raise ValueError("shape: this shape has a curved (ellipsoidal) part; it is not a polytope")
        return self._P

    # ------------------------------------------------------------------------------------
    def support(self, directions):
        r"""Support function :math:`\rho(\ell; P \oplus E) = \rho(\ell; P) + \rho(\ell; E)` (3.34)."""
        L, single = as_points(directions, "directions", self._dim)
        h = np.zeros(L.shape[0])
        if self._P is not None:
            h = h + (L @ self._V.T).max(axis=1)
        if self._E is not None:
            h = h + np.asarray(self._E.support(L), dtype=float)
        return float(h[0]) if single else h

    def contains(self, x, tol: float = 1e-9):
        r"""Exact membership :math:`x \in P \oplus E`, batched.

        A rounded polytope is tested through :math:`x \in P \oplus \mathcal{E}(c, Q) \iff
        \operatorname{dist}(Q^{-1/2}(x - c),\, Q^{-1/2} P) \le 1` (exact in dimensions 1 and 2).

        Raises
        ------
        NotImplementedError
            For a rounded polytope in dimension 3 or more.
        """
        X, single = as_points(x, "x", self._dim)
        if self._E is None:
            out = self._P.contains(X, tol=tol)
        elif self._P is None:
            out = self._E.contains(X, tol=tol)
        else:
            out = self._sum_contains(X, tol)
        out = np.asarray(out, dtype=bool)
        return bool(out[0]) if single else out

    def _sum_contains(self, X: np.ndarray, tol: float) -> np.ndarray:
        E = self._E
        w, V = np.linalg.eigh(E.shape)
        Qmh = (V / np.sqrt(w)) @ V.T  # Q^{-1/2}
        Wp = (X - E.center) @ Qmh.T
        Vp = self._V @ Qmh.T
        if self._dim == 1:
            lo, hi = Vp.min(), Vp.max()
            d = np.maximum(np.maximum(lo - Wp[:, 0], Wp[:, 0] - hi), 0.0)
            return d <= 1.0 + tol
        if self._dim != 2:
            raise NotImplementedError(
                "contains: exact membership of a rounded polytope (polytope ⊕ ellipsoid) is "
                "implemented in dimensions 1 and 2; use an outer polytope "
                "(ConvexShape.outer_polytope) in higher dimensions"
            )
        Vp = order_ccw(Vp)
        x, y = np.ascontiguousarray(Wp[:, 0]), np.ascontiguousarray(Wp[:, 1])
        inside = np.ones(x.shape[0], dtype=bool)
        d2 = np.full(x.shape[0], np.inf)
        for (ax, ay), (bx, by) in zip(Vp, np.roll(Vp, -1, axis=0)):
            dx, dy = bx - ax, by - ay
            rx, ry = x - ax, y - ay
            inside &= dx * ry - dy * rx >= -tol  # left of every CCW edge
            t = np.minimum(np.maximum((rx * dx + ry * dy) * (1.0 / (dx * dx + dy * dy)), 0.0), 1.0)
            ex, ey = rx - t * dx, ry - t * dy
            np.minimum(d2, ex * ex + ey * ey, out=d2)
        return inside | (d2 <= (1.0 + tol) ** 2)

    def volume(self) -> float:
        r"""Lebesgue measure :math:`m(\mathcal{O}(0))` (used by Alg. 4, (3.32)).

        Exact for polytopes and ellipsoids in any dimension and for rounded polygons in the
        plane (Steiner / mixed-area formula :math:`m(P \oplus E) = m(P) + \sum_i |e_i|
        \rho(n_i; E - c) + m(E)` over the edges :math:`e_i` with outward normals
        :math:`n_i`). In dimension 3 or more a rounded polytope returns an *upper bound* (the
        volume of an outer polytope), which keeps Alg. 4 an overapproximation.
        """
        if self._E is None:
            return float(self._P.volume())
        if self._P is None:
            return float(self._E.volume())
        if self._dim == 1:
            return float(self._V.max() - self._V.min() + 2 * np.sqrt(self._E.shape[0, 0]))
        if self._dim == 2:
            V = self._V
            D = np.roll(V, -1, axis=0) - V
            lengths = np.linalg.norm(D, axis=1)
            normals = np.column_stack([D[:, 1], -D[:, 0]]) / lengths[:, None]
            hE = np.linalg.norm(normals @ self._E.sqrt_shape, axis=1)
            return float(self._P.volume() + np.sum(lengths * hE) + self._E.volume())
        rng = np.random.default_rng(0)
        L = rng.standard_normal((64 * self._dim, self._dim))
        L /= np.linalg.norm(L, axis=1, keepdims=True)
        L = np.vstack([np.eye(self._dim), -np.eye(self._dim), L])
        return float(self.outer_polytope(L).volume())

    def is_centrally_symmetric(self, tol: float = 1e-9) -> bool:
        r"""Whether :math:`\mathcal{O}(0) = -\mathcal{O}(0)` (central symmetry about the origin)."""
        ok = True
        if self._P is not None:
            An = self._P.A / np.linalg.norm(self._P.A, axis=1, keepdims=True)
            bn = self._P.b / np.linalg.norm(self._P.A, axis=1)
            h_neg = (-An @ self._V.T).max(axis=1)
            scale = max(1.0, float(np.max(np.abs(self._V))))
            ok = ok and bool(np.all(h_neg <= bn + tol * scale))
        if self._E is not None:
            ok = ok and bool(np.linalg.norm(self._E.center) <= tol * max(1.0, np.sqrt(self._E.eigenvalues[-1])))
        return ok

    def bounding_radius(self) -> float:
        r"""An upper bound on :math:`\max_{z \in \mathcal{O}(0)} \|z\|` (exact for one summand)."""
        r = 0.0
        if self._P is not None:
            r += float(np.max(np.linalg.norm(self._V, axis=1)))
        if self._E is not None:
            r += float(np.linalg.norm(self._E.center) + np.sqrt(self._E.eigenvalues[-1]))
        return r

    def interior_point(self) -> np.ndarray:
        """A point of the interior (vertex centroid plus the ellipsoid centre)."""
        c = np.zeros(self._dim)
        if self._P is not None:
            c = c + self._V.mean(axis=0)
        if self._E is not None:
            c = c + self._E.center
        return c

    # ------------------------------------------------------------------------------------
    def affine_map(self, M) -> "ConvexShape":
        """Image under an invertible square linear map (exact for both summands)."""
        M = as_matrix(M, "M", shape=(self._dim, self._dim))
        if abs(np.linalg.det(M)) < 1e-300 or np.linalg.cond(M) > 1e12:
            raise ValueError("M: expected an invertible matrix (the image must keep non-zero volume)")
        P = None if self._P is None else Polytope.from_vertices(self._V @ M.T)
        E = None if self._E is None else self._E.affine_map(M)
        return ConvexShape(P, E)

    def reflect(self) -> "ConvexShape":
        r""":math:`-\mathcal{O}(0)` (3.11)."""
        return self.affine_map(-np.eye(self._dim))

    def translate(self, v) -> "ConvexShape":
        """The shape shifted by ``v`` (moves the reference point)."""
        v = as_vector(v, "v", dim=self._dim)
        if self._P is not None:
            return ConvexShape(self._P.translate(v), self._E)
        return ConvexShape(None, self._E.translate(v))

    def minkowski_sum(self, other) -> "ConvexShape":
        r"""Exact Minkowski sum :math:`\mathcal{O}_1 \oplus \mathcal{O}_2`.

        Polytope parts are summed exactly (vertex sums); ellipsoid parts are summed exactly
        when one shape matrix is a positive multiple of the other
        (:math:`\mathcal{E}(c_1, Q) \oplus \mathcal{E}(c_2, sQ) = \mathcal{E}(c_1 + c_2,
        (1 + \sqrt{s})^2 Q)`, e.g. two balls).

        Raises
        ------
        ValueError
            When both shapes have ellipsoid parts that are not similar: that sum is neither a
            polytope nor an ellipsoid; use :meth:`outer_polytope` on one of them.
        """
        other = ConvexShape.from_spec(other, dim=self._dim)
        if self._P is None:
            P = other._P
        elif other._P is None:
            P = self._P
        else:
            S = (self._V[:, None, :] + other._V[None, :, :]).reshape(-1, self._dim)
            P = Polytope.from_vertices(S)
        E1, E2 = self._E, other._E
        if E1 is None or E2 is None:
            E = E1 if E2 is None else E2
        else:
            Q1, Q2 = E1.shape, E2.shape
            s = float(np.trace(Q2) / np.trace(Q1))
            if not np.allclose(Q2, s * Q1, rtol=1e-10, atol=1e-14 * np.max(np.abs(Q1))):
                raise ValueError(
                    "shape: the Minkowski sum of two non-similar ellipsoids is neither an ellipsoid "
                    "nor a polytope; replace one of them by an outer polytope "
                    "(ConvexShape.outer_polytope(directions)) for a conservative augmentation"
                )
            E = Ellipsoid(E1.center + E2.center, (1.0 + np.sqrt(s)) ** 2 * Q1)
        return ConvexShape(P, E)

    __add__ = minkowski_sum

    def outer_polytope(self, directions) -> "ConvexShape":
        r"""Circumscribing polytope :math:`\{z : \ell_i^\top z \le \rho(\ell_i)\}` (tight in each
        direction, a superset of the shape)."""
        L = as_matrix(directions, "directions", shape=(None, self._dim))
        return ConvexShape(polytope=Polytope(L, self.support(L), dim=self._dim))

    def sample_uniform(self, n: int, rng=None) -> np.ndarray:
        """Uniform samples of the shape (rejection from the bounding box)."""
        n = check_positive_int(n, "n", minimum=0)
        gen = as_generator(rng)
        I = np.eye(self._dim)
        hi = self.support(I)
        lo = -self.support(-I)
        out = []
        count = 0
        while count < n:
            Z = gen.uniform(lo, hi, size=(max(2 * (n - count), 64), self._dim))
            Z = Z[self.contains(Z)]
            out.append(Z)
            count += Z.shape[0]
        return np.vstack(out)[:n]

    def boundary(self, n_points: int = 200) -> np.ndarray:
        """Points on the boundary (planar shapes), counter-clockwise, for plotting."""
        if self._dim != 2:
            raise ValueError("boundary: only planar shapes can be drawn")
        ang = np.linspace(0, 2 * np.pi, n_points, endpoint=False)
        L = np.column_stack([np.cos(ang), np.sin(ang)])
        pts = np.zeros((n_points, 2))
        if self._P is not None:
            pts = pts + self._V[np.argmax(L @ self._V.T, axis=1)]
        if self._E is not None:
            pts = pts + np.asarray(self._E.support_points(L)[1])
        if self._E is None:
            return self._V.copy()
        return pts

    def plot(self, ax=None, center=None, **kwargs):
        """Draw the planar shape (translated to ``center``) as a patch; returns the artist."""
        from .polytope import draw_polygon

        pts = self.boundary()
        if center is not None:
            pts = pts + as_vector(center, "center", dim=2)
        return draw_polygon(ax, pts, **kwargs)

    # ------------------------------------------------------------------------------------
    def planar_pieces(self):
        r"""Exact boundary of a planar shape as upper and lower chains over :math:`z_1`.

        Walking the boundary of :math:`P \oplus E` counter-clockwise by outward-normal angle
        :math:`\psi`, each edge :math:`[v_i, v_{i+1}]` of :math:`P` (normal :math:`\psi_i`)
        becomes the segment translated by the support point :math:`s_E(\psi_i)`, and each
        vertex :math:`v` of :math:`P` becomes the arc :math:`v + s_E(\psi)` between the normals
        of its two edges. Pieces with :math:`\sin\psi > 0` form the upper chain
        :math:`z_2 = u(z_1)`, those with :math:`\sin\psi < 0` the lower chain
        :math:`z_2 = l(z_1)`; the slice of the shape at :math:`z_1` is :math:`[l(z_1),
        u(z_1)]`.

        Returns
        -------
        dict
            ``upper`` and ``lower``: lists of pieces ``(x_start, x_end, kind, params)`` sorted
            by ``x_start``, where ``kind`` is ``"line"`` (params ``(x0, y0, slope)``) or
            ``"arc"`` (params ``(c1, c2, M11, M12, M22, sign)`` for the branch
            :math:`z_2 = c_2 + (-M_{12} s + \text{sign}\sqrt{M_{22} - \det M\, s^2})/M_{22}`,
            :math:`s = z_1 - c_1`, of the ellipse :math:`(z-c)^\top M (z-c) = 1`); ``x_min``,
            ``x_max``; and ``curved`` (whether the shape has an ellipsoid part).
        """
        if self._dim != 2:
            raise ValueError("planar_pieces: only for shapes in the plane")
        E = self._E
        if E is not None:
            M = np.linalg.inv(E.shape)
            sqrtQ = E.sqrt_shape
            Qm = E.shape

        def s_E(psi):
            if E is None:
                return np.zeros((np.size(psi), 2))
            n = np.column_stack([np.cos(psi), np.sin(psi)])
            nrm = np.linalg.norm(n @ sqrtQ, axis=1)
            return E.center + (n @ Qm) / nrm[:, None]

        upper, lower = [], []

        def add_arc(v, pa, pb):
            """Arc v + s_E(psi), psi in [pa, pb] (pb > pa), split at multiples of pi."""
            if pb - pa <= 1e-15:
                return
            k0 = int(np.floor(pa / np.pi))
            k1 = int(np.ceil(pb / np.pi))
            for k in range(k0, k1):
                lo_, hi_ = max(pa, k * np.pi), min(pb, (k + 1) * np.pi)
                if hi_ - lo_ <= 1e-15:
                    continue
                pts = v + s_E(np.array([lo_, hi_]))
                c = v + E.center
                if k % 2 == 0:  # normals in (0, pi): upper branch, z1 decreasing in psi
                    upper.append((pts[1, 0], pts[0, 0], "arc", (c[0], c[1], M[0, 0], M[0, 1], M[1, 1], 1.0)))
                else:
                    lower.append((pts[0, 0], pts[1, 0], "arc", (c[0], c[1], M[0, 0], M[0, 1], M[1, 1], -1.0)))

        if self._P is None:
            add_arc(np.zeros(2), 0.0, 2 * np.pi)
        else:
            V = self._V
            D = np.roll(V, -1, axis=0) - V
            normals = np.column_stack([D[:, 1], -D[:, 0]])
            normals /= np.linalg.norm(normals, axis=1, keepdims=True)
            psi = np.mod(np.arctan2(normals[:, 1], normals[:, 0]), 2 * np.pi)
            order = np.argsort(psi)
            k = V.shape[0]
            # CCW vertex order gives increasing normal angles cyclically; start at the smallest
            start = int(order[0])
            idx = [(start + i) % k for i in range(k)]
            psis = psi[idx]
            psis = psis[0] + np.mod(psis - psis[0], 2 * np.pi)
            for j, i in enumerate(idx):
                a, b = V[i], V[(i + 1) % k]
                shift = s_E(np.array([psis[j]]))[0] if E is not None else np.zeros(2)
                pa, pb = a + shift, b + shift
                ps = np.mod(psis[j], 2 * np.pi)
                sn = np.sin(ps)
                if abs(sn) > 1e-12 and abs(pb[0] - pa[0]) > 1e-15 * max(1.0, abs(pa[0])):
                    slope = (pb[1] - pa[1]) / (pb[0] - pa[0])
                    piece = (min(pa[0], pb[0]), max(pa[0], pb[0]), "line", (pa[0], pa[1], slope))
                    (upper if sn > 0 else lower).append(piece)
                if E is not None:
                    nxt = psis[j + 1] if j + 1 < k else psis[0] + 2 * np.pi
                    add_arc(b, psis[j], nxt)
        upper.sort(key=lambda p: p[0])
        lower.sort(key=lambda p: p[0])
        I2 = np.eye(2)
        x_max = float(self.support(I2[0]))
        x_min = -float(self.support(-I2[0]))
        return {"upper": upper, "lower": lower, "x_min": x_min, "x_max": x_max, "curved": E is not None}

    def __repr__(self) -> str:
        return f"ConvexShape(kind={self.kind!r}, dim={self._dim})"


# --------------------------------------------------------------------------------------------
def is_centrally_symmetric_law(rv: RandomVector) -> bool:
    r"""Whether ``rv`` is known to be centrally symmetric about its mean (used by Prop. 3).

    True for Gaussians, independent uniform / Laplace coordinates, their affine images and
    independent concatenations; False otherwise (e.g. exponential), meaning "not known".
    """
    if isinstance(rv, (Gaussian, Uniform, Laplace)):
        return True
    if isinstance(rv, AffineRandomVector):
        return is_centrally_symmetric_law(rv.base)
    if isinstance(rv, IndependentConcatenation):
        return all(is_centrally_symmetric_law(b) for b in rv.blocks)
    return False


class RigidBodyObstacle:
    r"""A translating rigid body with linear stochastic dynamics (3.58) and a convex shape.

    Parameters
    ----------
    A : array_like, shape (n, n)
        State matrix.
    F : array_like, shape (n, p), optional
        Disturbance matrix (default :math:`I_n`, which needs ``p == n``).
    disturbance : RandomVector
        Law of each :math:`a_t` (i.i.d.), e.g. ``Gaussian`` or ``Exponential``.
    shape : Polytope, Ellipsoid, ConvexShape, float or vertex array
        The body :math:`\mathcal{O}(0)` relative to the position (see
        :meth:`ConvexShape.from_spec`); a number is a ball radius. Must be convex, compact and
        of the position's dimension.
    C : array_like, shape (q, n), optional
        Output map from state to position, :math:`y = C x` (default :math:`I_n`).
    B : array_like, shape (n, m), optional
        Input matrix of a *known* input (e.g. a feedback reference the obstacle follows).
    inputs : array_like, shape (m,) or (T, m), optional
        The known inputs :math:`u_0, u_1, \dots` (a single vector is held constant).
    x0 : array_like, shape (n,), optional
        Current state (default zero). Methods accept ``x0=`` to override it.
    name : str, optional

    Examples
    --------
    >>> Ts = 0.25
    >>> A = np.block([[np.eye(2), Ts * np.eye(2)], [np.zeros((2, 2)), np.eye(2)]])
    >>> F = np.vstack([Ts**2 / 2 * np.eye(2), Ts * np.eye(2)])
    >>> obs = RigidBodyObstacle(A, F, Gaussian([3, -3], [[2.6, .09], [.09, .58]]), shape=2.0,
    ...                         C=np.hstack([np.eye(2), np.zeros((2, 2))]), x0=[10, 25, 0, 0])
    >>> obs.position_distribution(4).mean  # x0 + μ_a T² τ² / 2
    array([11.5, 23.5])
    """

    def __init__(
        self,
        A,
        F=None,
        disturbance: Optional[RandomVector] = None,
        shape=None,
        *,
        C=None,
        B=None,
        inputs=None,
        x0=None,
        name: str = "",
    ):
        A = as_matrix(A, "A")
        n = A.shape[0]
        if A.shape != (n, n):
            raise ValueError(f"A: expected a square matrix, got shape {A.shape}")
        if disturbance is None or not isinstance(disturbance, RandomVector):
            raise TypeError(
                "disturbance: expected a RandomVector (e.g. Gaussian or Exponential), got "
                f"{type(disturbance).__name__}"
            )
        p = disturbance.dim
        if F is None:
            if p != n:
                raise ValueError(f"F: required because the disturbance has dimension {p} and the state {n}")
            F = np.eye(n)
        F = as_matrix(F, "F", shape=(n, p))
        if C is None:
            C = np.eye(n)
        C = as_matrix(C, "C", shape=(None, n))
        q = C.shape[0]
        if np.linalg.matrix_rank(C) < q:
            raise ValueError("C: the output map to position must have full row rank")
        if shape is None:
            raise ValueError("shape: required (a Polytope, Ellipsoid, ball radius or convex vertex list)")
        self._shape = ConvexShape.from_spec(shape, dim=q)
        if B is not None:
            B = as_matrix(B, "B", shape=(n, None))
            m = B.shape[1]
            if inputs is None:
                raise ValueError("inputs: required when B is given (the known input sequence)")
            U = np.asarray(inputs, dtype=float)
            if U.ndim == 1:
                U = as_vector(U, "inputs", dim=m)[None, :]
            elif U.ndim != 2 or U.shape[1] != m:
                raise ValueError(f"inputs: expected shape (m,) or (T, m) with m = {m}, got {U.shape}")
            if not np.all(np.isfinite(U)):
                raise ValueError("inputs: expected finite numbers")
            self._U = U
        else:
            if inputs is not None:
                raise ValueError("inputs: given without an input matrix B")
            m = 0
            self._U = None
        self._A, self._F, self._C, self._B = A, F, C, B
        for arr in (A, F, C):
            arr.setflags(write=False)
        self._x0 = np.zeros(n) if x0 is None else as_vector(x0, "x0", dim=n)
        self._x0.setflags(write=False)
        self._disturbance = disturbance
        self._system = LinearSystem(A, disturbance=disturbance, F=F)
        self.name = str(name)
        self.state_dim, self.position_dim, self.input_dim, self.disturbance_dim = n, q, m, p
        self._cache = {}

    # ------------------------------------------------------------------------------------
    @property
    def shape(self) -> ConvexShape:
        r"""The (augmented, if built by :meth:`augmented`) shape :math:`\mathcal{O}(0)`."""
        return self._shape

    @property
    def A(self) -> np.ndarray:
        return self._A

    @property
    def F(self) -> np.ndarray:
        return self._F

    @property
    def C(self) -> np.ndarray:
        return self._C

    @property
    def B(self):
        return self._B

    @property
    def x0(self) -> np.ndarray:
        """Current state."""
        return self._x0

    @property
    def disturbance(self) -> RandomVector:
        return self._disturbance

    @property
    def system(self) -> LinearSystem:
        """The uncontrolled stochastic part as a :class:`LinearSystem` (known inputs apart)."""
        return self._system

    @property
    def is_gaussian(self) -> bool:
        return isinstance(self._disturbance, Gaussian)

    def _replace(self, **kw) -> "RigidBodyObstacle":
        args = dict(
            A=self._A, F=self._F, disturbance=self._disturbance, shape=self._shape, C=self._C,
            B=self._B, inputs=self._U, x0=self._x0, name=self.name,
        )
        args.update(kw)
        out = RigidBodyObstacle(
            args.pop("A"), args.pop("F"), args.pop("disturbance"), args.pop("shape"), **args
        )
        # the stochastic part is unchanged when only the state / shape / name change
        if set(kw) <= {"x0", "shape", "name"}:
            out._cache = self._cache
            out._system = self._system
        return out

    def with_state(self, x0) -> "RigidBodyObstacle":
        """The same obstacle at another current state (shares the cached prediction matrices)."""
        return self._replace(x0=as_vector(x0, "x0", dim=self.state_dim))

    def with_shape(self, shape) -> "RigidBodyObstacle":
        """The same obstacle with another shape of the position's dimension."""
        return self._replace(shape=ConvexShape.from_spec(shape, dim=self.position_dim))

    def augmented(self, robot_shape) -> "RigidBodyObstacle":
        r"""The obstacle with the augmented shape :math:`\mathcal{O}(0) \oplus (-\mathcal{R}(0))`
        (§3.5.2, §3.7.1): a point robot collides with it exactly when the robot of shape
        :math:`\mathcal{R}(0)` collides with the original obstacle.

        Parameters
        ----------
        robot_shape : Polytope, Ellipsoid, ConvexShape, float (ball radius) or vertex array
            The robot's shape relative to its reference point, in the position space.

        Raises
        ------
        ValueError
            For a robot shape of the wrong dimension, a non-convex one, or when the exact sum
            is not representable (two non-similar ellipsoids; see
            :meth:`ConvexShape.minkowski_sum`).
        """
        R = ConvexShape.from_spec(robot_shape, dim=self.position_dim)
        return self._replace(shape=self._shape.minkowski_sum(R.reflect()))

    # ------------------------------------------------------------------------------------
    def _check_tau(self, tau) -> int:
        if isinstance(tau, bool) or not isinstance(tau, (int, np.integer)):
            if isinstance(tau, (float, np.floating)) and float(tau).is_integer():
                tau = int(tau)
            else:
                raise TypeError(f"tau: expected an integer time >= 1, got {tau!r}")
        tau = int(tau)
        if tau < 1:
            raise ValueError(f"tau: expected an integer time >= 1, got {tau}")
        return tau

    def _input_offset(self, tau: int, inputs=None) -> np.ndarray:
        r""":math:`\sum_{t<\tau} A^{\tau-1-t} B u_t` for the known inputs."""
        if self._B is None:
            if inputs is not None:
                raise ValueError("inputs: this obstacle has no known input (B is None)")
            return np.zeros(self.state_dim)
        U = self._U if inputs is None else np.atleast_2d(np.asarray(inputs, dtype=float))
        if U.shape[1] != self.input_dim:
            raise ValueError(f"inputs: expected rows of length {self.input_dim}, got shape {U.shape}")
        off = np.zeros(self.state_dim)
        for t in range(tau):
            u = U[min(t, U.shape[0] - 1)]
            off = self._A @ off + self._B @ u
        return off

    def _noise_map(self, tau: int) -> np.ndarray:
        r""":math:`C\,\mathscr{C}_W(\tau)` (q × pτ), cached."""
        key = ("noise", tau)
        if key not in self._cache:
            _, _, E = self._system.lifted(tau)
            n = self.state_dim
            M = self._C @ np.asarray(E[(tau - 1) * n : tau * n])
            M.setflags(write=False)
            self._cache[key] = M
        return self._cache[key]

    def _state_map(self, tau: int) -> np.ndarray:
        key = ("state", tau)
        if key not in self._cache:
            Abar, _, _ = self._system.lifted(tau)
            n = self.state_dim
            M = np.asarray(Abar[(tau - 1) * n : tau * n])
            M.setflags(write=False)
            self._cache[key] = M
        return self._cache[key]

    def nominal_state(self, tau, x0=None, inputs=None) -> np.ndarray:
        r"""Disturbance-free state :math:`\bar{x}_{\mathrm{nodist}}(\tau)` of (3.2)."""
        tau = self._check_tau(tau)
        x = self._x0 if x0 is None else as_vector(x0, "x0", dim=self.state_dim)
        return self._state_map(tau) @ x + self._input_offset(tau, inputs)

    def nominal_position(self, tau, x0=None, inputs=None) -> np.ndarray:
        r""":math:`C \bar{x}_{\mathrm{nodist}}(\tau)` (the maximiser of Prop. 3 for a zero-mean
        symmetric disturbance)."""
        return self._C @ self.nominal_state(tau, x0, inputs)

    def position_mean(self, tau, x0=None, inputs=None) -> np.ndarray:
        r""":math:`\mathbb{E}[y_\tau] = C(\bar{x}_{\mathrm{nodist}}(\tau) + \mathscr{C}_W(\tau)
        \mathbb{1}_\tau \otimes \mu_a)`."""
        tau = self._check_tau(tau)
        return self.nominal_position(tau, x0, inputs) + self._noise_map(tau) @ np.tile(self._disturbance.mean, tau)

    def centred_position_distribution(self, tau) -> RandomVector:
        r"""Law of :math:`y_\tau - \mathbb{E}[y_\tau]`: independent of the state and the known
        inputs (Prop. 6), the "offline" part of the occupancy computations."""
        tau = self._check_tau(tau)
        key = ("centred", tau)
        if key not in self._cache:
            M = self._noise_map(tau)
            W = self._disturbance.iid(tau)
            self._cache[key] = W.affine(M, -M @ W.mean)
        return self._cache[key]

    def position_distribution(self, tau, x0=None, inputs=None) -> RandomVector:
        r"""Law of the position :math:`y_\tau = C x_\tau` (Theorem 1): exact, a
        :class:`Gaussian` for Gaussian disturbances."""
        return self.centred_position_distribution(tau) + self.position_mean(tau, x0, inputs)

    def position_covariance(self, tau) -> np.ndarray:
        """Covariance of the position at ``tau`` (independent of the state)."""
        tau = self._check_tau(tau)
        M = self._noise_map(tau)
        cov = M @ self._disturbance.iid(tau).cov @ M.T
        return 0.5 * (cov + cov.T)

    def is_symmetric(self) -> bool:
        r"""Whether Prop. 3 applies: the position law is centrally symmetric about its mean and
        log-concave, and the shape is centrally symmetric — then :math:`\phi` is maximised at
        the mean position."""
        return (
            is_centrally_symmetric_law(self._disturbance)
            and bool(getattr(self._disturbance, "is_log_concave", False) or self.is_gaussian)
            and self._shape.is_centrally_symmetric()
        )

    # ------------------------------------------------------------------------------------
    def sample_positions(self, tau, n: int, rng=None, x0=None, inputs=None) -> np.ndarray:
        """``n`` independent draws of :math:`y_\\tau`, shape ``(n, q)``."""
        return self.position_distribution(tau, x0, inputs).sample(n, rng)

    def sample_trajectories(self, horizon: int, n: int, rng=None, x0=None, inputs=None) -> np.ndarray:
        """Joint draws of the positions :math:`y_0, \\dots, y_N`, shape ``(n, N + 1, q)``."""
        N = check_positive_int(horizon, "horizon")
        n = check_positive_int(n, "n")
        gen = as_generator(rng)
        x = np.tile(self._x0 if x0 is None else as_vector(x0, "x0", dim=self.state_dim), (n, 1))
        out = np.empty((n, N + 1, self.position_dim))
        out[:, 0] = x @ self._C.T
        U = self._U if inputs is None else np.atleast_2d(np.asarray(inputs, dtype=float))
        for t in range(N):
            a = self._disturbance.sample(n, gen)
            x = x @ self._A.T + a @ self._F.T
            if self._B is not None:
                x = x + U[min(t, U.shape[0] - 1)] @ self._B.T
            out[:, t + 1] = x @ self._C.T
        return out

    def step(self, rng=None, x0=None, inputs=None) -> "RigidBodyObstacle":
        """One random transition: the obstacle at its sampled next state."""
        gen = as_generator(rng)
        x = self._x0 if x0 is None else as_vector(x0, "x0", dim=self.state_dim)
        a = self._disturbance.sample(1, gen)[0]
        xn = self._A @ x + self._F @ a
        if self._B is not None:
            U = self._U if inputs is None else np.atleast_2d(np.asarray(inputs, dtype=float))
            xn = xn + self._B @ U[0]
        return self.with_state(xn)

    def __repr__(self) -> str:
        nm = f" {self.name!r}" if self.name else ""
        return (
            f"RigidBodyObstacle{nm}(n={self.state_dim}, q={self.position_dim}, "
            f"disturbance={type(self._disturbance).__name__}, shape={self._shape.kind})"
        )
