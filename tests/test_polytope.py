"""Tests for sreach_gym.models.polytope.Polytope."""

import math

import matplotlib

matplotlib.use("Agg")

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import Delaunay

from sreach_gym.models.ellipsoid import Ellipsoid
from sreach_gym.models.polytope import Polytope

SETTINGS = settings(max_examples=30, deadline=None, derandomize=True, database=None)


# --------------------------------------------------------------------------------------------
# strategies
# --------------------------------------------------------------------------------------------
@st.composite
def boxes(draw, min_dim=1, max_dim=5):
    n = draw(st.integers(min_dim, max_dim))
    lo = np.array(draw(st.lists(st.floats(-5, 5), min_size=n, max_size=n)))
    w = np.array(draw(st.lists(st.floats(0.1, 5), min_size=n, max_size=n)))
    return lo, lo + w


@st.composite
def random_polytopes(draw, min_dim=2, max_dim=4):
    """Full-dimensional hull of random Gaussian points (seeded from hypothesis)."""
    n = draw(st.integers(min_dim, max_dim))
    k = draw(st.integers(n + 1, n + 8))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    V = rng.standard_normal((k, n)) * rng.uniform(0.5, 3.0, size=n) + rng.uniform(-3, 3, size=n)
    return V


def box_support(lo, hi, L):
    return np.sum(np.maximum(L * hi, L * lo), axis=1)


# --------------------------------------------------------------------------------------------
# construction and validation
# --------------------------------------------------------------------------------------------
def test_basic_properties_and_immutability():
    A = np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, -1.0]])
    b = np.array([1.0, 1.0, 0.0])
    P = Polytope(A, b)
    assert P.dim == 2 and P.n_constraints == 3
    np.testing.assert_array_equal(P.A, A)
    np.testing.assert_array_equal(P.b, b)
    assert not P.A.flags.writeable and not P.b.flags.writeable
    A[0, 0] = 99.0  # the polytope keeps its own copy
    assert P.A[0, 0] == 1.0
    assert "dim=2" in repr(P)


def test_empty_constraints_is_full_space():
    P = Polytope(np.zeros((0, 3)), np.zeros(0))
    assert P.dim == 3 and P.n_constraints == 0
    assert P.contains(np.full(3, 1e9))
    assert not P.is_empty() and not P.is_bounded()
    Q = Polytope([], [], dim=2)
    assert Q.dim == 2
    F = Polytope.full(4)
    np.testing.assert_array_equal(F.support([[1, 0, 0, 0], [0, 0, 0, 0]]), [np.inf, 0.0])
    with pytest.raises(ValueError, match="dim"):
        Polytope([], [])


def test_infinite_rhs_rows_dropped_and_minus_inf_is_empty():
    P = Polytope([[1.0, 0.0], [0.0, 1.0]], [1.0, np.inf])
    assert P.n_constraints == 1
    E = Polytope([[1.0, 0.0], [0.0, 1.0]], [1.0, -np.inf])
    assert E.is_empty()


@pytest.mark.parametrize(
    "A, b, match",
    [
        ([[1.0, np.nan]], [1.0], "A"),
        ([[1.0, np.inf]], [1.0], "A"),
        ([[1.0, 0.0]], [np.nan], "b"),
        ([[1.0, 0.0]], [1.0, 2.0], "b"),
        ([1.0, 0.0, 2.0], [1.0], "A"),
        (np.zeros((2, 2, 2)), [1.0, 1.0], "A"),
    ],
)
def test_constructor_validation(A, b, match):
    with pytest.raises(ValueError, match=match):
        Polytope(A, b)


def test_constructor_type_error_and_dim_mismatch():
    with pytest.raises(TypeError, match="A"):
        Polytope([["a", "b"]], [1.0])
    with pytest.raises(ValueError, match="dim"):
        Polytope(np.eye(2), np.ones(2), dim=3)


def test_box_validation_and_broadcast():
    with pytest.raises(ValueError, match="lower.*upper"):
        Polytope.box([0.0, 2.0], [1.0, 1.0])
    with pytest.raises(ValueError, match="dim"):
        Polytope.box(-1.0, 1.0)
    with pytest.raises(ValueError, match="upper"):
        Polytope.box([0.0, 0.0], [1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match="lower"):
        Polytope.box([np.nan], [1.0])
    B = Polytope.box(-1.0, 2.0, dim=3)
    assert B.dim == 3
    lo, hi = B.bounding_box()
    np.testing.assert_allclose(lo, -1.0)
    np.testing.assert_allclose(hi, 2.0)
    H = Polytope.box([-np.inf, 0.0], [1.0, np.inf])
    assert H.n_constraints == 2 and not H.is_bounded()


# --------------------------------------------------------------------------------------------
# membership
# --------------------------------------------------------------------------------------------
def test_contains_shapes():
    P = Polytope.box([-1, -1], [1, 1])
    assert P.contains([0, 0]) is True
    assert P.contains(np.array([2.0, 0.0])) is False
    out = P.contains([[0, 0], [2, 0], [1, 1]])
    assert out.dtype == bool and out.shape == (3,)
    np.testing.assert_array_equal(out, [True, False, True])
    assert [0.5, 0.5] in P and [1.5, 0.5] not in P
    assert P.contains([1 + 1e-10, 0])  # default tolerance
    assert not P.contains([1 + 1e-10, 0], tol=0.0)
    with pytest.raises(ValueError, match="x"):
        P.contains([1, 2, 3])
    with pytest.raises(ValueError, match="x"):
        P.contains(np.zeros((2, 2, 2)))


@SETTINGS
@given(random_polytopes(min_dim=2, max_dim=4))
def test_contains_agrees_with_hull(V):
    P = Polytope.from_vertices(V)
    rng = np.random.default_rng(0)
    lo, hi = V.min(axis=0), V.max(axis=0)
    X = rng.uniform(lo - 0.5, hi + 0.5, size=(400, V.shape[1]))
    inside_hull = Delaunay(V).find_simplex(X) >= 0
    # ignore points within 1e-7 of the boundary
    margin = np.max((X @ P.A.T - P.b) / np.linalg.norm(P.A, axis=1), axis=1)
    clear = np.abs(margin) > 1e-7
    np.testing.assert_array_equal(P.contains(X)[clear], inside_hull[clear])


# --------------------------------------------------------------------------------------------
# support, bounding box, Chebyshev centre
# --------------------------------------------------------------------------------------------
@SETTINGS
@given(boxes())
def test_support_of_box_is_analytic(bx):
    lo, hi = bx
    P = Polytope.box(lo, hi)
    L = np.random.default_rng(1).standard_normal((20, lo.size))
    np.testing.assert_allclose(P.support(L), box_support(lo, hi, L), rtol=1e-8, atol=1e-8)
    val, pt = P.support_points(L[0])
    assert isinstance(val, float)
    assert P.contains(pt, tol=1e-7)
    assert np.isclose(L[0] @ pt, val)
    blo, bhi = Polytope(P.A, P.b).bounding_box()  # recomputed with LPs
    np.testing.assert_allclose(blo, lo, atol=1e-9)
    np.testing.assert_allclose(bhi, hi, atol=1e-9)


def test_support_unbounded_and_empty():
    H = Polytope([[1.0, 0.0]], [1.0])
    np.testing.assert_array_equal(H.support([[1, 0], [0, 1], [-1, 0]]), [1.0, np.inf, np.inf])
    E = Polytope([[1.0], [-1.0]], [0.0, -1.0])
    assert E.is_empty()
    assert E.support([[1.0]])[0] == -np.inf
    vals, pts = E.support_points([[1.0]])
    assert np.all(np.isnan(pts))
    lo, hi = E.bounding_box()
    assert lo[0] == np.inf and hi[0] == -np.inf
    with pytest.raises(ValueError, match="directions"):
        H.support([[1, 0, 0]])


@SETTINGS
@given(boxes())
def test_chebyshev_center_of_box(bx):
    lo, hi = bx
    P = Polytope(Polytope.box(lo, hi).A, Polytope.box(lo, hi).b)
    c, r = P.chebyshev_center()
    assert np.isclose(r, np.min(hi - lo) / 2, rtol=1e-8)
    # the ball of radius r around c lies in the box
    assert np.all(c - r >= lo - 1e-8) and np.all(c + r <= hi + 1e-8)
    assert P.is_full_dimensional()
    assert P.contains(P.interior_point())


def test_chebyshev_special_cases():
    assert Polytope.empty(2).chebyshev_center() == (None, -np.inf)
    c, r = Polytope([[1.0, 0.0]], [1.0]).chebyshev_center()
    assert r == np.inf and c[0] <= 0.0 + 1e-9
    c, r = Polytope.full(3).chebyshev_center()
    assert r == np.inf and c.shape == (3,)
    seg = Polytope.from_vertices([[0.0, 0.0], [1.0, 1.0]])
    c, r = seg.chebyshev_center()
    assert r == pytest.approx(0.0, abs=1e-9)
    with pytest.raises(ValueError, match="empty"):
        Polytope.empty(2).interior_point()


def test_empty_and_unbounded_detection():
    P = Polytope([[1.0, 1.0], [-1.0, -1.0]], [1.0, -2.0])  # x + y <= 1 and x + y >= 2
    assert P.is_empty() and P.is_bounded()
    assert P.volume() == 0.0
    assert P.vertices().shape == (0, 2)
    strip = Polytope([[1.0, 1.0], [-1.0, -1.0]], [1.0, 1.0])
    assert not strip.is_empty() and not strip.is_bounded()
    with pytest.raises(ValueError, match="unbounded"):
        strip.vertices()
    with pytest.raises(ValueError, match="unbounded"):
        strip.volume()
    assert Polytope.empty(3).is_empty()
    assert Polytope.box([0, 0], [0, 0]).vertices().shape == (1, 2)


# --------------------------------------------------------------------------------------------
# vertices and volume
# --------------------------------------------------------------------------------------------
@SETTINGS
@given(boxes())
def test_box_volume_and_vertices(bx):
    lo, hi = bx
    P = Polytope.box(lo, hi)
    assert np.isclose(P.volume(), np.prod(hi - lo), rtol=1e-9)
    V = P.vertices()
    assert V.shape == (2 ** lo.size, lo.size)
    assert np.all(P.contains(V))


def test_known_volumes_2d_3d():
    tri = Polytope.from_vertices([[0, 0], [1, 0], [0, 1]])
    assert tri.volume() == pytest.approx(0.5)
    t = np.arange(6) * np.pi / 3
    hexagon = Polytope.from_vertices(np.column_stack([np.cos(t), np.sin(t)]))
    assert hexagon.volume() == pytest.approx(3 * math.sqrt(3) / 2)
    assert hexagon.vertices().shape == (6, 2)
    simplex = Polytope(np.vstack([-np.eye(3), np.ones((1, 3))]), [0, 0, 0, 1])
    assert simplex.volume() == pytest.approx(1 / 6)
    signs = np.array(np.meshgrid(*[[-1, 1]] * 3)).reshape(3, -1).T
    octa = Polytope(signs, np.ones(8))  # |x| + |y| + |z| <= 1
    assert octa.volume() == pytest.approx(4 / 3)
    assert octa.vertices().shape == (6, 3)  # degenerate vertices (4 facets each) deduplicated
    assert Polytope.box([2.0], [5.5]).volume() == pytest.approx(3.5)


def test_lower_dimensional_sets():
    tri3 = Polytope.from_vertices([[0, 0, 0], [1, 0, 0], [0, 1, 0]])
    assert tri3.volume() == 0.0
    assert not tri3.is_full_dimensional()
    assert tri3.affine_dimension() == 2
    V = tri3.vertices()
    assert V.shape == (3, 3)
    assert Polytope.from_vertices(V).equals(tri3)
    p = tri3.interior_point()
    assert tri3.contains(p) and p[0] > 1e-3 and p[1] > 1e-3  # relative interior
    seg = Polytope.from_vertices([[0, 0, 0], [1, 1, 1]])
    assert seg.affine_dimension() == 1
    np.testing.assert_allclose(np.sort(seg.vertices()[:, 0]), [0, 1], atol=1e-9)
    pt = Polytope.from_vertices([[1.0, 2.0]])
    assert pt.affine_dimension() == 0
    np.testing.assert_allclose(pt.vertices(), [[1.0, 2.0]], atol=1e-12)
    # lower-dimensional box given by an equality pair in H-representation
    flat = Polytope.box([0, 0, 1], [1, 1, 1])
    assert flat.affine_dimension() == 2 and flat.vertices().shape == (4, 3)
    one_d = Polytope.from_vertices([[3.0], [1.0], [2.0]])
    np.testing.assert_allclose(one_d.bounding_box()[0], [1.0])
    np.testing.assert_allclose(one_d.bounding_box()[1], [3.0])


@SETTINGS
@given(random_polytopes(min_dim=2, max_dim=4))
def test_from_vertices_of_vertices_round_trip(V):
    P = Polytope.from_vertices(V)
    Q = Polytope.from_vertices(P.vertices())
    assert P.equals(Q, tol=1e-7)
    assert Q.volume() == pytest.approx(P.volume(), rel=1e-7)
    # vertices are points of the input set (up to round-off)
    W = P.vertices()
    d = np.min(np.linalg.norm(W[:, None, :] - V[None, :, :], axis=2), axis=1)
    assert np.all(d < 1e-6)


def test_from_vertices_validation():
    with pytest.raises(ValueError, match="V"):
        Polytope.from_vertices(np.zeros((0, 2)))
    with pytest.raises(ValueError, match="V"):
        Polytope.from_vertices([[np.nan, 0.0]])


# --------------------------------------------------------------------------------------------
# maps and Minkowski operations
# --------------------------------------------------------------------------------------------
@SETTINGS
@given(random_polytopes(min_dim=2, max_dim=4), st.integers(0, 2**31 - 1))
def test_affine_map_preimage_round_trip(V, seed):
    P = Polytope.from_vertices(V)
    n = V.shape[1]
    rng = np.random.default_rng(seed)
    M = rng.standard_normal((n, n)) + 3 * np.eye(n)
    c = rng.standard_normal(n)
    img = P.affine_map(M, c)
    assert img.preimage(M, c).equals(P, tol=1e-6)
    X = P.sample_uniform(50, rng)
    assert np.all(img.contains(X @ M.T + c, tol=1e-7))
    assert img.volume() == pytest.approx(abs(np.linalg.det(M)) * P.volume(), rel=1e-6)


def test_affine_map_non_square_and_singular():
    B = Polytope.box([0, 0], [1, 1])
    proj = B.affine_map([[1.0, 1.0]])
    lo, hi = proj.bounding_box()
    np.testing.assert_allclose([lo[0], hi[0]], [0.0, 2.0], atol=1e-9)
    lift = B.affine_map([[1, 0], [0, 1], [1, 1]], [0, 0, 1])
    assert lift.dim == 3 and lift.affine_dimension() == 2
    assert lift.contains([0.5, 0.25, 1.75]) and not lift.contains([0.5, 0.25, 1.5])
    # singular map of an unbounded set (Fourier-Motzkin path)
    H = Polytope([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]], [1.0, 1.0, 1.0])  # y unbounded below
    img = H.affine_map([[1.0, 0.0], [2.0, 0.0]])
    assert img.contains([0.5, 1.0]) and not img.contains([0.5, 1.1]) and not img.contains([2.0, 4.0])
    img2 = H.affine_map([[0.0, 1.0]])
    assert img2.contains([-1e6]) and not img2.contains([1.01])
    assert Polytope.empty(2).affine_map(np.ones((3, 2))).is_empty()
    with pytest.raises(ValueError, match="M"):
        B.affine_map(np.ones((2, 3)))
    with pytest.raises(ValueError, match="c"):
        B.affine_map(np.eye(2), [1.0, 2.0, 3.0])


def test_preimage_exact_any_shape():
    B = Polytope.box([-1.0], [1.0])
    P = B.preimage([[1.0, 1.0]])  # {x : -1 <= x1 + x2 <= 1}
    assert P.dim == 2 and not P.is_bounded()
    assert P.contains([5.0, -5.0]) and not P.contains([1.0, 0.5])


@SETTINGS
@given(boxes(), st.integers(0, 2**31 - 1))
def test_minkowski_and_pontryagin_of_boxes(bx, seed):
    lo, hi = bx
    rng = np.random.default_rng(seed)
    w = rng.uniform(0.0, 1.0, size=lo.size)
    qlo, qhi = -w * rng.uniform(0, 1, size=lo.size), w
    P, Q = Polytope.box(lo, hi), Polytope.box(qlo, qhi)
    S = P + Q
    assert S.equals(Polytope.box(lo + qlo, hi + qhi), tol=1e-7)
    assert (S - Q).equals(P, tol=1e-7)
    # outer approximation with the box normals is exact for boxes
    assert P.minkowski_sum(Q, directions=np.eye(lo.size)).equals(S, tol=1e-7)


@settings(max_examples=15, deadline=None, derandomize=True, database=None)
@given(random_polytopes(min_dim=2, max_dim=3), random_polytopes(min_dim=2, max_dim=3))
def test_minkowski_then_pontryagin_contains_original(V1, V2):
    if V1.shape[1] != V2.shape[1]:
        V2 = V2[:, : V1.shape[1]] if V2.shape[1] > V1.shape[1] else np.hstack(
            [V2, np.zeros((V2.shape[0], V1.shape[1] - V2.shape[1]))]
        )
    P = Polytope.from_vertices(V1)
    Q = Polytope.from_vertices(V2)
    S = P + Q
    # every vertex sum lies in S
    sums = (P.vertices()[:, None, :] + Q.vertices()[None, :, :]).reshape(-1, P.dim)
    assert np.all(S.contains(sums, tol=1e-7))
    assert P.issubset(S - Q, tol=1e-6)
    # support of the sum is the sum of supports
    L = np.random.default_rng(0).standard_normal((10, P.dim))
    np.testing.assert_allclose(S.support(L), P.support(L) + Q.support(L), rtol=1e-6, atol=1e-6)


def test_minkowski_sum_unbounded_exact():
    H = Polytope([[0.0, 1.0]], [0.0])  # y <= 0
    B = Polytope.box([-1, -1], [1, 1])
    S = H + B
    assert S.contains([100.0, 1.0]) and not S.contains([0.0, 1.01])
    assert (H + Polytope.empty(2)).is_empty()


def test_minkowski_and_pontryagin_with_ellipsoid():
    B = Polytope.box([-3, -3], [3, 3])
    ball = Ellipsoid([0.0, 0.0], np.eye(2))
    np.testing.assert_allclose((B - ball).bounding_box()[1], [2.0, 2.0], atol=1e-9)
    S = B + ball
    np.testing.assert_allclose(S.b, 4.0)
    t = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    D = np.column_stack([np.cos(t), np.sin(t)])
    S8 = B.minkowski_sum(ball, directions=D)
    np.testing.assert_allclose(S8.support(D), B.support(D) + 1.0, atol=1e-9)
    # generic object with a support method
    class Seg:
        dim = 2

        def support(self, L):
            return np.abs(np.asarray(L)[:, 0])

    np.testing.assert_allclose((B - Seg()).bounding_box()[1], [2.0, 3.0], atol=1e-9)
    # unbounded Q in a facet direction: empty; empty Q: whole space
    assert B.pontryagin_difference(Polytope([[1.0, 0.0]], [0.0])).is_empty()
    assert not B.pontryagin_difference(Polytope.empty(2)).is_bounded()
    with pytest.raises(TypeError, match="other"):
        B.minkowski_sum("nope")
    with pytest.raises(ValueError, match="other"):
        B + Polytope.box([0], [1])


def test_translate_scale_operators():
    B = Polytope.box([0, 0], [1, 2])
    v = np.array([1.0, -1.0])
    for T in (B + v, v + B, B.translate(v), B - (-v)):
        assert T.equals(Polytope.box([1, -1], [2, 1]))
    assert (2 * B).equals(Polytope.box([0, 0], [2, 4]))
    assert (B * -1).equals(Polytope.box([-1, -2], [0, 0]))
    assert (-B).equals(Polytope.box([-1, -2], [0, 0]))
    assert B.scale([2.0, 0.5]).equals(Polytope.box([0, 0], [2, 1]))
    zero = B.scale(0.0)
    assert zero.affine_dimension() == 0 and zero.contains([0, 0])
    M = np.array([[0.0, 1.0], [1.0, 0.0]])
    assert (M @ B).equals(Polytope.box([0, 0], [2, 1]))
    inter = B & Polytope.box([0.5, 0.5], [3, 3])
    assert inter.equals(Polytope.box([0.5, 0.5], [1, 2]))
    with pytest.raises(ValueError, match="v"):
        B.translate([1, 2, 3])


def test_cartesian_product_and_intersection():
    P = Polytope.box([0], [1]).cartesian_product(Polytope.box([2, 3], [4, 5]))
    assert P.dim == 3 and P.equals(Polytope.box([0, 2, 3], [1, 4, 5]))
    assert P.volume() == pytest.approx(4.0)
    disjoint = Polytope.box([0, 0], [1, 1]).intersect(Polytope.box([2, 2], [3, 3]))
    assert disjoint.is_empty()
    with pytest.raises(ValueError, match="other"):
        Polytope.box([0], [1]).intersect(Polytope.box([0, 0], [1, 1]))
    with pytest.raises(TypeError, match="other"):
        Polytope.box([0], [1]).intersect(np.eye(1))


# --------------------------------------------------------------------------------------------
# redundancy, subset, projection, slicing
# --------------------------------------------------------------------------------------------
@SETTINGS
@given(random_polytopes(min_dim=2, max_dim=4), st.integers(0, 2**31 - 1))
def test_remove_redundancy_keeps_the_set(V, seed):
    P = Polytope.from_vertices(V)
    rng = np.random.default_rng(seed)
    n = P.dim
    # add redundant rows: random directions with a slack, and a duplicate row
    L = rng.standard_normal((10, n))
    A = np.vstack([P.A, L, P.A[:1] * 3.0])
    b = np.concatenate([P.b, P.support(L) + rng.uniform(0, 1, 10), P.b[:1] * 3.0])
    Q = Polytope(A, b)
    R = Q.remove_redundancy()
    assert R.n_constraints <= P.n_constraints
    X = rng.uniform(V.min(0) - 1, V.max(0) + 1, size=(500, n))
    margin = np.max((X @ P.A.T - P.b) / np.linalg.norm(P.A, axis=1), axis=1)
    clear = np.abs(margin) > 1e-7
    np.testing.assert_array_equal(R.contains(X)[clear], P.contains(X)[clear])
    np.testing.assert_allclose(np.linalg.norm(R.A, axis=1), 1.0)


def test_remove_redundancy_special_cases():
    B = Polytope.box([0, 0], [1, 1])
    A = np.vstack([B.A, B.A, [[1.0, 1.0]], [[0.0, 0.0]]])
    b = np.concatenate([B.b, B.b + 0.5, [5.0], [1.0]])
    assert Polytope(A, b).remove_redundancy().n_constraints == 4
    assert Polytope.empty(2).remove_redundancy().is_empty()
    H = Polytope([[1.0, 0.0], [2.0, 0.0]], [1.0, 4.0]).remove_redundancy()
    assert H.n_constraints == 1
    flat = Polytope.box([0, 1], [1, 1]).remove_redundancy()
    assert flat.n_constraints == 4 and flat.affine_dimension() == 1


def test_issubset_equals():
    small, big = Polytope.box([0, 0], [1, 1]), Polytope.box([-1, -1], [2, 2])
    assert small.issubset(big) and not big.issubset(small)
    assert big.issuperset(small)
    assert Polytope.empty(2).issubset(small)
    assert not small.issubset(Polytope.empty(2))
    assert small.issubset(Polytope.full(2))
    assert small.issubset(Ellipsoid([0.5, 0.5], 0.5 * np.eye(2)))
    assert not small.issubset(Ellipsoid([0.5, 0.5], 0.49 * np.eye(2)))
    tri = Polytope.from_vertices([[0, 0], [1, 0], [0, 1]])
    assert tri.equals(Polytope(np.vstack([-np.eye(2), [[1, 1]]]), [0, 0, 1]))
    assert not tri.equals(small)


def test_project_and_slice():
    simplex = Polytope(np.vstack([-np.eye(3), np.ones((1, 3))]), [0, 0, 0, 1])
    pr = simplex.project([2, 0])
    assert pr.dim == 2 and pr.equals(Polytope.from_vertices([[0, 0], [1, 0], [0, 1]]))
    sl = simplex.slice([0, 1], [0.5])
    assert sl.equals(Polytope.from_vertices([[0, 0], [0.5, 0], [0, 0.5]]))
    assert simplex.slice([0, 1], {2: 0.5}).equals(sl)
    assert simplex.slice([0, 1], [9.0, 9.0, 0.5]).equals(sl)  # full point accepted
    assert simplex.slice([0, 1], [2.0]).is_empty()
    with pytest.raises(ValueError, match="fixed"):
        simplex.slice([0], [0.1])
    with pytest.raises(ValueError, match="dims"):
        simplex.project([0, 0])
    with pytest.raises(ValueError, match="dims"):
        simplex.project([3])
    # unbounded projection by Fourier-Motzkin
    H = Polytope([[1, 0, 0], [0, 1, 0], [-1, -1, -1], [0, 0, -1], [1, 1, -1]], [1, 1, 0, 0, 3])
    Pj = H.project([0, 2])
    rng = np.random.default_rng(0)
    X = rng.uniform(-10, 10, (5000, 3))
    assert np.all(Pj.contains(X[H.contains(X)][:, [0, 2]]))
    Z = rng.uniform(-10, 10, (100, 2))
    for z in Z[Pj.contains(Z)][:20]:
        assert not H.slice([1], {0: z[0], 2: z[1]}).is_empty()
    assert Polytope.empty(3).project([0]).is_empty()


def test_normalize_and_ball_outer():
    P = Polytope([[2.0, 0.0], [0.0, 0.0]], [4.0, 1.0]).normalize()
    np.testing.assert_allclose(P.A, [[1.0, 0.0]])
    np.testing.assert_allclose(P.b, [2.0])
    assert Polytope([[0.0, 0.0]], [-1.0]).normalize().is_empty()
    D = np.vstack([np.eye(2), -np.eye(2)])
    ball = Polytope.ball_outer([1.0, 1.0], 2.0, D)
    assert ball.equals(Polytope.box([-1, -1], [3, 3]))
    with pytest.raises(ValueError, match="radius"):
        Polytope.ball_outer([0.0, 0.0], -1.0, D)


# --------------------------------------------------------------------------------------------
# sampling and plotting
# --------------------------------------------------------------------------------------------
def test_sample_uniform():
    tri = Polytope.from_vertices([[0, 0], [1, 0], [0, 1]])
    X = tri.sample_uniform(2000, rng=0)
    assert X.shape == (2000, 2) and np.all(tri.contains(X))
    np.testing.assert_allclose(X.mean(axis=0), [1 / 3, 1 / 3], atol=0.03)
    np.testing.assert_array_equal(X, tri.sample_uniform(2000, rng=0))
    with pytest.raises(ValueError, match="unbounded"):
        Polytope([[1.0, 0.0]], [1.0]).sample_uniform(3)
    with pytest.raises(ValueError, match="empty"):
        Polytope.empty(2).sample_uniform(3)
    with pytest.raises(ValueError, match="lower-dimensional"):
        Polytope.box([0, 0], [0, 1]).sample_uniform(3)
    with pytest.raises(TypeError, match="rng"):
        tri.sample_uniform(3, rng="seed")


def test_plot_smoke():
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon

    fig, ax = plt.subplots()
    patch = Polytope.from_vertices([[0, 0], [2, 0], [1, 1], [0, 1]]).plot(ax=ax, color="r")
    assert isinstance(patch, Polygon) and patch.get_xy().shape[0] >= 4
    cube = Polytope.box([0, 0, 0], [1, 2, 3])
    p2 = cube.plot(ax, dims=(2, 0), fixed=[1.0])
    xy = p2.get_xy()
    assert np.isclose(xy[:, 0].max(), 3.0) and np.isclose(xy[:, 1].max(), 1.0)
    assert cube.plot(ax, dims=(0, 1), fixed=[5.0]) is None  # empty slice
    with pytest.raises(ValueError, match="fixed"):
        cube.plot(ax)
    with pytest.raises(ValueError, match="unbounded"):
        Polytope([[1.0, 0.0]], [1.0]).plot(ax)
    plt.close(fig)


def test_pickle_and_deepcopy_after_lp_use():
    import copy
    import pickle

    P = Polytope([[1.0, 0.0], [0.0, 1.0], [-1.0, -1.0]], [1.0, 1.0, 0.0])
    P.support([[1.0, 1.0]])  # builds the cached HiGHS model
    P.vertices()
    for Q in (pickle.loads(pickle.dumps(P)), copy.deepcopy(P)):
        assert Q.equals(P)
        np.testing.assert_allclose(Q.support([[1.0, 2.0]]), P.support([[1.0, 2.0]]))


def test_support_uses_cached_vertices_consistently():
    rng = np.random.default_rng(5)
    V = rng.standard_normal((30, 3))
    P = Polytope.from_vertices(V)
    Q = Polytope(P.A, P.b)  # same set, no cached vertices: LP path
    L = rng.standard_normal((50, 3))
    np.testing.assert_allclose(P.support(L), Q.support(L), rtol=1e-8, atol=1e-8)
    np.testing.assert_allclose(P.support(L), np.max(L @ V.T, axis=1), rtol=1e-10)


def test_every_planar_shape_plots_through_one_path():
    """Polytope, Ellipsoid, ConvexShape (obstacles) draw through draw_polygon: same defaults,
    the data limits cover the shape, kwargs override the defaults."""
    import matplotlib.pyplot as plt

    from sreach_gym.models import Ellipsoid
    from sreach_gym.models.obstacle import ConvexShape

    fig, ax = plt.subplots()
    shapes = [(Polytope.box([-1, -2], [3, 4]).plot(ax), (3.0, 4.0)),
              (Ellipsoid([1.0, 1.0], np.diag([4.0, 1.0])).plot(ax, facecolor="g"), (3.0, 2.0)),
              (ConvexShape.box([0.5, 0.25]).plot(ax, center=[10.0, 0.0], alpha=0.9), (10.5, 0.25))]
    for patch, (xmax, ymax) in shapes:
        xy = patch.get_xy()
        assert np.isclose(xy[:, 0].max(), xmax, atol=1e-2) and np.isclose(xy[:, 1].max(), ymax, atol=1e-2)
    assert [p.get_alpha() for p, _ in shapes] == [0.4, 0.4, 0.9]
    assert ax.dataLim.x1 >= 10.5 - 1e-9
    plt.close(fig)
