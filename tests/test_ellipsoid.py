"""Tests for sreach_gym.models.ellipsoid.Ellipsoid."""

import math

import matplotlib

matplotlib.use("Agg")

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import chi2

from sreach_gym.models.ellipsoid import Ellipsoid
from sreach_gym.models.polytope import Polytope

SETTINGS = settings(max_examples=30, deadline=None, derandomize=True, database=None)


@st.composite
def ellipsoids(draw, min_dim=1, max_dim=5, singular=False):
    n = draw(st.integers(min_dim, max_dim))
    seed = draw(st.integers(0, 2**31 - 1))
    rng = np.random.default_rng(seed)
    r = n - 1 if (singular and n > 1) else n
    G = rng.standard_normal((n, r))
    Q = G @ G.T + (0.0 if singular and n > 1 else 0.1) * np.eye(n)
    return Ellipsoid(rng.uniform(-3, 3, size=n), Q)


def test_sreachtools_support_values():
    E = Ellipsoid([1.0, 1.0], np.diag([11.0, 15.0]))
    th = np.array([3 * np.pi / 4, 3 * np.pi / 4 + 0.6 * np.pi])
    L = np.column_stack([np.cos(th), np.sin(th)])
    np.testing.assert_allclose(E.support(L), [3.605551275, 2.420048860], atol=1e-9)
    assert isinstance(E.support(L[0]), float)


def test_affine_map_diag():
    E = np.diag([1.0, 3.0]) @ Ellipsoid([1.0, 1.0], np.eye(2))
    np.testing.assert_allclose(E.center, [1.0, 3.0])
    np.testing.assert_allclose(np.sort(np.linalg.eigvalsh(E.shape)), [1.0, 9.0])
    E2 = Ellipsoid([1.0, 1.0], np.eye(2)).affine_map([[1.0, 2.0]], [5.0])
    assert E2.dim == 1
    np.testing.assert_allclose(E2.center, [8.0])
    np.testing.assert_allclose(E2.shape, [[5.0]])


def test_properties_and_sqrt_is_matrix_square_root():
    Q = np.array([[4.0, 1.5], [1.5, 2.0]])
    E = Ellipsoid([0.0, 1.0], Q)
    assert E.dim == 2
    S = E.sqrt_shape
    np.testing.assert_allclose(S @ S, Q, atol=1e-12)
    np.testing.assert_allclose(S, S.T)
    assert np.all(np.linalg.eigvalsh(S) >= 0)
    assert not np.allclose(S, np.sqrt(Q))  # not the elementwise square root
    assert not E.center.flags.writeable and not E.shape.flags.writeable
    assert "Ellipsoid(dim=2" in repr(E)


@pytest.mark.parametrize(
    "center, shape, match",
    [
        ([0.0, 0.0], np.ones((2, 3)), "shape"),
        ([0.0, 0.0], np.eye(3), "shape"),
        ([0.0, 0.0], [[1.0, 0.5], [0.0, 1.0]], "symmetric"),
        ([0.0, np.nan], np.eye(2), "center"),
        ([0.0, 0.0], [[1.0, np.inf], [np.inf, 1.0]], "shape"),
        (np.zeros((2, 2)), np.eye(2), "center"),
    ],
)
def test_validation(center, shape, match):
    with pytest.raises(ValueError, match=match):
        Ellipsoid(center, shape)


def test_validation_names_the_indefinite_part():
    with pytest.raises(ValueError, match=r"shape: expected a positive semidefinite.*shape\[1,1\] = -1 "):
        Ellipsoid([0.0, 0.0], np.diag([1.0, -1.0]))
    with pytest.raises(ValueError, match=r"shape: expected a positive semidefinite.*eigenvalue -1"):
        Ellipsoid([0.0, 0.0], [[1.0, 2.0], [2.0, 1.0]])
    Ellipsoid([0.0, 0.0], np.diag([1.0, -1e-14]))  # round-off is clipped
    with pytest.raises(TypeError, match="center"):
        Ellipsoid(["a"], [[1.0]])
    E = Ellipsoid(0.0, 4.0)  # scalars are 1-D
    assert E.dim == 1 and E.support([[1.0]])[0] == pytest.approx(2.0)


def test_support_against_cvxpy():
    import cvxpy as cp  # a dependency of the project (pyproject.toml): missing must fail, not skip

    rng = np.random.default_rng(3)
    G = rng.standard_normal((3, 3))
    E = Ellipsoid(rng.standard_normal(3), G @ G.T + 0.2 * np.eye(3))
    L = rng.standard_normal((3, 3))
    for ell in L:
        u = cp.Variable(3)
        x = E.center + E.sqrt_shape @ u
        prob = cp.Problem(cp.Maximize(ell @ x), [cp.norm(u, 2) <= 1])
        prob.solve(solver=cp.CLARABEL)
        assert E.support(ell) == pytest.approx(prob.value, rel=1e-6, abs=1e-6)


@SETTINGS
@given(st.one_of(ellipsoids(), ellipsoids(min_dim=2, singular=True)))
def test_support_points_on_boundary(E):
    L = np.random.default_rng(0).standard_normal((10, E.dim))
    vals, pts = E.support_points(L)
    np.testing.assert_allclose(np.einsum("kn,kn->k", L, pts), vals, rtol=1e-9, atol=1e-9)
    assert np.all(E.contains(pts, tol=1e-7))
    # samples never beat the support function
    X = E.sample_uniform(300, rng=1)
    assert np.all(X @ L.T <= vals + 1e-9)
    assert np.all(E.contains(X, tol=1e-9))


@SETTINGS
@given(st.one_of(ellipsoids(), ellipsoids(min_dim=2, singular=True)), st.integers(0, 2**31 - 1))
def test_affine_map_support_identity(E, seed):
    rng = np.random.default_rng(seed)
    p = rng.integers(1, 4)
    M = rng.standard_normal((p, E.dim))
    c = rng.standard_normal(p)
    F = E.affine_map(M, c)
    L = rng.standard_normal((5, p))
    np.testing.assert_allclose(F.support(L), E.support(L @ M) + L @ c, rtol=1e-8, atol=1e-8)


def test_contains_regular_and_singular():
    E = Ellipsoid([1.0, 1.0], np.diag([4.0, 1.0]))
    np.testing.assert_array_equal(
        E.contains([[1, 1], [3, 1], [3.01, 1], [1, 2.01]]), [True, True, False, False]
    )
    assert E.contains([1.0, 1.0]) is True
    assert [2.0, 1.0] in E
    # singular: the segment {(t, 0) : |t| <= 2}
    S = Ellipsoid([0.0, 0.0], np.diag([4.0, 0.0]))
    assert S.is_degenerate()
    np.testing.assert_array_equal(
        S.contains([[0, 0], [2, 0], [1.5, 0], [2.1, 0], [0, 1e-3], [1, 1e-3]]),
        [True, True, True, False, False, False],
    )
    # rotated rank-1 ellipsoid
    u = np.array([1.0, 1.0]) / np.sqrt(2)
    R = Ellipsoid([1.0, 0.0], 9.0 * np.outer(u, u))
    assert R.contains([1.0 + 3 * u[0], 3 * u[1]]) and not R.contains([1.0 + 3.1 * u[0], 3.1 * u[1]])
    assert not R.contains([1.0 + u[0], -u[1]])
    with pytest.raises(ValueError, match="x"):
        E.contains([1.0, 2.0, 3.0])


def test_translate_scale_operators():
    E = Ellipsoid([1.0, 2.0], np.diag([1.0, 4.0]))
    for F in (E + [1.0, 1.0], np.array([1.0, 1.0]) + E, E.translate([1.0, 1.0]), E - [-1.0, -1.0]):
        np.testing.assert_allclose(F.center, [2.0, 3.0])
        np.testing.assert_allclose(F.shape, E.shape)
    G = 2 * E
    np.testing.assert_allclose(G.center, [2.0, 4.0])
    np.testing.assert_allclose(G.shape, np.diag([4.0, 16.0]))
    H = E.scale([1.0, -2.0])
    np.testing.assert_allclose(H.center, [1.0, -4.0])
    np.testing.assert_allclose(H.shape, np.diag([1.0, 16.0]))
    with pytest.raises(ValueError, match="s"):
        E.scale(np.inf)


def test_outer_polytope_and_minkowski():
    E = Ellipsoid([1.0, -1.0], np.array([[2.0, 0.5], [0.5, 1.0]]))
    t = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    D = np.column_stack([np.cos(t), np.sin(t)])
    P = E.outer_polytope(D)
    assert isinstance(P, Polytope) and P.is_bounded()
    X = E.sample_uniform(500, rng=2)
    assert np.all(P.contains(X))
    np.testing.assert_allclose(P.support(D), E.support(D), atol=1e-8)  # tight
    assert E.to_polytope(D).equals(P)
    B = Polytope.box([-1, -1], [1, 1])
    S = E.minkowski_sum(B)
    np.testing.assert_allclose(S.support(B.A), E.support(B.A) + B.support(B.A), atol=1e-9)
    S2 = E + B
    assert S2.equals(S)
    T = E.minkowski_sum(Ellipsoid([0.0, 0.0], np.eye(2)), directions=D)
    np.testing.assert_allclose(T.b, E.support(D) + 1.0)
    with pytest.raises(ValueError, match="directions"):
        E.minkowski_sum(Ellipsoid([0.0, 0.0], np.eye(2)))
    with pytest.raises(ValueError, match="directions"):
        E.outer_polytope(np.eye(3))


def test_volume():
    assert Ellipsoid([0, 0], 4 * np.eye(2)).volume() == pytest.approx(4 * math.pi)
    assert Ellipsoid([0, 0, 0], np.diag([1.0, 4.0, 9.0])).volume() == pytest.approx(4 / 3 * math.pi * 6)
    assert Ellipsoid([0.0], [[9.0]]).volume() == pytest.approx(6.0)
    assert Ellipsoid([0, 0], np.diag([1.0, 0.0])).volume() == 0.0
    assert Ellipsoid.ball([1.0, 2.0], 3.0).volume() == pytest.approx(9 * math.pi)


def test_from_chi2():
    mu = np.array([1.0, -2.0])
    cov = np.array([[2.0, 0.3], [0.3, 0.5]])
    E = Ellipsoid.from_chi2(mu, cov, 0.9)
    np.testing.assert_allclose(E.shape, chi2.ppf(0.9, 2) * cov)
    X = np.random.default_rng(0).multivariate_normal(mu, cov, size=20000)
    assert E.contains(X).mean() == pytest.approx(0.9, abs=0.01)
    with pytest.raises(ValueError, match="probability"):
        Ellipsoid.from_chi2(mu, cov, 1.0)


def test_bounding_box_and_plot():
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon

    E = Ellipsoid([0.0, 1.0, 2.0], np.diag([1.0, 4.0, 9.0]))
    lo, hi = E.bounding_box()
    np.testing.assert_allclose(lo, [-1.0, -1.0, -1.0])
    np.testing.assert_allclose(hi, [1.0, 3.0, 5.0])
    fig, ax = plt.subplots()
    patch = E.plot(ax, dims=(2, 0), facecolor="b")
    assert isinstance(patch, Polygon)
    xy = patch.get_xy()
    assert xy[:, 0].max() == pytest.approx(5.0, abs=1e-3)
    with pytest.raises(ValueError, match="dims"):
        E.plot(ax, dims=(0, 0))
    plt.close(fig)


def test_affine_image_of_lower_rank_is_built_from_its_factor():
    """A rank-1 shape mapped into R^3: round-off makes the correlation matrix of M Q Mᵀ
    slightly indefinite (this case: the Ellipsoid constructor refuses M Q Mᵀ); the image is
    built from the factor M S instead, exactly PSD, and keeps the support identity (a
    hypothesis case of test_affine_map_support_identity found it)."""
    rng = np.random.default_rng(634)
    v = rng.standard_normal((2, 1)) * 10 ** rng.uniform(-2, 2)
    Q = v @ v.T
    E = Ellipsoid(rng.standard_normal(2), Q)
    rng.integers(1, 4)
    M = rng.standard_normal((3, 2))
    with pytest.raises(ValueError, match="positive semidefinite"):
        Ellipsoid(M @ E.center, M @ E.shape @ M.T)
    F = E.affine_map(M)
    L = np.random.default_rng(0).standard_normal((5, 3))
    np.testing.assert_allclose(F.support(L), E.support(L @ M), rtol=1e-8, atol=1e-8)
    A = np.array([[1.0, 0.0], [2.0, 3.0]])
    np.testing.assert_allclose(Ellipsoid.from_factor([0.0, 0.0], A).shape, A @ A.T, rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="factor"):
        Ellipsoid.from_factor([0.0, 0.0], np.ones((3, 2)))
