"""Probabilistic occupancy, occupied sets (Alg. 3, Alg. 4, Prop. 6) and target capture (§3.5–3.6).

Monte Carlo checks use a fixed seed and a stated margin: an estimate p̂ from n samples is
compared with α through ``MARGIN_SE`` standard errors sqrt(α(1 − α)/n) (4.5 standard
errors: with ~100 comparisons per run, a correct set fails with probability < 1e-3).
"""

import math

import numpy as np
import pytest
from scipy.stats import multivariate_normal, ncx2

from safety_filters.reach.charfun import CFIntervalIntegrator, mass_window
from safety_filters.reach.occupancy import (
    OccupancyFunction,
    OccupiedSetPredictor,
    keep_out_sets,
    occupancy,
    occupied_set,
    planar_gaussian_probability,
)
from safety_filters.reach.target_capture import (
    DISSERTATION_OPTIMA,
    capture_problem,
    prop8_characteristic_function,
    robot_reach_set,
    target_capture,
)
from sreach_gym.models import Ellipsoid, Exponential, Gaussian, Polytope
from sreach_gym.models.obstacle import ConvexShape, RigidBodyObstacle

MARGIN_SE = 4.5
N_MC = 200_000

TS = 0.25
A_DI = np.block([[np.eye(2), TS * np.eye(2)], [np.zeros((2, 2)), np.eye(2)]])
F_DI = np.vstack([TS**2 / 2 * np.eye(2), TS * np.eye(2)])
C_DI = np.hstack([np.eye(2), np.zeros((2, 2))])
COV_373 = np.array([[2.60, 0.09], [0.09, 0.58]])


def obstacle_373(shape, x0=(10, 25, 0, 0), mean=(3, -3)):
    """Obstacle 1 of §3.7.3 (double integrator, Gaussian accelerations)."""
    return RigidBodyObstacle(A_DI, F_DI, Gaussian(mean, COV_373), shape, C=C_DI, x0=list(x0))


def exponential_goal(shape=None):
    """Goal robot of §3.6.3 (double integrator, exponential accelerations) as an obstacle."""
    Ts = 0.2
    A = np.kron(np.eye(2), np.array([[1, Ts], [0, 1.0]]))
    B = np.kron(np.eye(2), np.array([[Ts**2 / 2], [Ts]]))
    C = np.array([[1.0, 0, 0, 0], [0, 0, 1.0, 0]])
    shape = ConvexShape.box([0.25, 0.25]) if shape is None else shape
    return RigidBodyObstacle(A, B, Exponential([0.25, 0.45]), shape, C=C, x0=[1.5, 0, -0.5, 2])


def mc_occupancy(obstacle, tau, points, n=N_MC, seed=0):
    """Monte Carlo φ(y) = P{y − y_τ ∈ O} (3.16), common samples for all points."""
    X = obstacle.sample_positions(tau, n, np.random.default_rng(seed))
    S = obstacle.shape
    if S.is_polytope():  # y − x ∈ {A z ≤ b}  ⇔  A y − A x ≤ b (A x computed once)
        A, b = S.polytope.A, S.polytope.b
        AX = X @ A.T
        return np.array([np.mean(np.all(A @ y - AX <= b + 1e-9, axis=1)) for y in np.atleast_2d(points)])
    return np.array([np.mean(S.contains(y - X)) for y in np.atleast_2d(points)])


def se(alpha, n=N_MC):
    return math.sqrt(alpha * (1 - alpha) / n)


def hypoexponential_cdf(x, scales, rate):
    """CDF of Σ_i scales_i E_i / rate (E_i standard exponential, distinct scales)."""
    r = rate / np.asarray(scales, dtype=float)
    x = np.asarray(x, dtype=float)
    out = np.ones_like(x)
    for i in range(r.size):
        c = np.prod([r[j] / (r[j] - r[i]) for j in range(r.size) if j != i])
        out = out - c * np.exp(-r[i] * np.maximum(x, 0.0))
    return np.where(x > 0, out, 0.0)


# --------------------------------------------------------------------------------------------
# obstacle model
# --------------------------------------------------------------------------------------------
def test_position_distribution_matches_simulation():
    obs = obstacle_373(2.0)
    d = obs.position_distribution(6)
    assert isinstance(d, Gaussian)
    X = obs.sample_trajectories(6, 40_000, rng=1)[:, -1]
    np.testing.assert_allclose(X.mean(axis=0), d.mean, atol=0.02)
    np.testing.assert_allclose(np.cov(X.T), d.cov, rtol=0.05, atol=0.01)  # ~5 standard errors
    # mean of §3.7.3: x0 + μ_a T² τ² / 2
    np.testing.assert_allclose(d.mean, [10 + 3 * TS**2 * 36 / 2, 25 - 3 * TS**2 * 36 / 2])
    # Prop. 6: the centred law does not depend on the state
    o2 = obs.with_state([0, 0, 1, 1])
    np.testing.assert_allclose(o2.position_covariance(6), obs.position_covariance(6))
    np.testing.assert_allclose(o2.position_mean(6), [6 * TS + 3 * TS**2 * 18, 6 * TS - 3 * TS**2 * 18])


def test_known_input_and_exponential_law():
    obs = RigidBodyObstacle(np.eye(2), np.eye(2), Exponential([2.0, 1.0]), ConvexShape.box([0.5, 0.5]),
                            B=np.eye(2), inputs=[[1.0, 0.0], [0.0, 2.0]], x0=[0.0, 0.0])
    # u_0 = (1, 0), then u_1 = (0, 2) held; mean of Exp(rate) = 1/rate
    np.testing.assert_allclose(obs.position_mean(3), [1 + 3 * 0.5, 4 + 3 * 1.0])
    np.testing.assert_allclose(obs.nominal_position(3), [1.0, 4.0])
    assert not obs.is_symmetric()


def test_augmented_shapes():
    obs = obstacle_373(ConvexShape.box([1.0, 0.5]))
    aug = obs.augmented(0.5)  # robot: ball of radius 0.5
    S = aug.shape
    assert S.kind == "sum"
    assert S.volume() == pytest.approx(2.0 + (4 + 2) * 0.5 + math.pi * 0.25, rel=1e-12)
    # membership = definition of O ⊕ (−R): distance to the box ≤ 0.5
    rng = np.random.default_rng(3)
    Z = rng.uniform(-2, 2, size=(20_000, 2))
    d = np.linalg.norm(np.maximum(np.abs(Z) - [1.0, 0.5], 0.0), axis=1)
    np.testing.assert_array_equal(S.contains(Z), d <= 0.5)
    # ball ⊕ ball = ball; box ⊕ box = box; non-symmetric robot is reflected
    assert obstacle_373(1.0).augmented(2.0).shape.kind == "ball"
    assert obstacle_373(1.0).augmented(2.0).shape.bounding_radius() == pytest.approx(3.0)
    tri = ConvexShape.from_spec([[0, 0], [1, 0], [0, 1]])
    A = obstacle_373(ConvexShape.box([1, 1])).augmented(tri).shape
    assert A.contains([-1.9, -1.0]) and not A.contains([1.5, 0.0])  # O ⊕ (−R), not O ⊕ R


# --------------------------------------------------------------------------------------------
# evaluation of φ
# --------------------------------------------------------------------------------------------
def test_planar_quadrature_is_exact():
    cov = np.array([[0.1, 0.16], [0.16, 0.4]])
    rng = np.random.default_rng(1)
    M = rng.normal(size=(8, 2)) * 0.5
    p = planar_gaussian_probability(ConvexShape.box([0.25, 0.25]), M, cov)
    ref = [multivariate_normal(m, cov, abseps=1e-12, releps=1e-12, maxpts=10**7).cdf([0.25, 0.25], lower_limit=[-0.25, -0.25])
           for m in M]
    np.testing.assert_allclose(p, ref, atol=1e-9)
    # ball, isotropic covariance: non-central chi-square
    m = np.array([[1.9, 0.1], [0.3, -0.2], [2.05, 0.0]])
    p = planar_gaussian_probability(ConvexShape.ball(2.0), m, 1e-3 * np.eye(2))
    np.testing.assert_allclose(p, ncx2.cdf(4 / 1e-3, 2, np.sum(m**2, axis=1) / 1e-3), atol=1e-10)
    # gradient = finite differences
    S = ConvexShape.box([0.4, 0.2]).minkowski_sum(0.3)
    y = np.array([0.5, 0.4])
    v, g = planar_gaussian_probability(S, y, cov, grad=True)
    e = 1e-6
    fd = [(planar_gaussian_probability(S, y + e * u, cov) - planar_gaussian_probability(S, y - e * u, cov)) / (2 * e)
          for u in np.eye(2)]
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("shape", [
    ConvexShape.ball(1.5),
    ConvexShape(ellipsoid=Ellipsoid([0.2, 0.0], [[1.0, 0.3], [0.3, 0.4]])),
    ConvexShape.box([1.0, 0.5]).minkowski_sum(0.5),
    ConvexShape.from_spec([[0, 0], [1.5, 0.2], [1, 1.3], [-0.2, 0.8]]),
])
def test_occupancy_matches_monte_carlo(shape):
    obs = obstacle_373(shape)
    tau = 5
    mu = obs.position_mean(tau)
    pts = mu + np.array([[0.0, 0.0], [1.0, 0.5], [-1.5, 0.2], [0.5, -1.0]])
    phi, err = occupancy(obs, tau, pts, return_error=True)
    assert np.all(err < 1e-9)
    mc = mc_occupancy(obs, tau, pts)
    for p, q in zip(phi, mc):
        assert abs(p - q) <= MARGIN_SE * se(max(p, 1e-4)) + 1e-12


def test_methods_agree():
    obs = obstacle_373(ConvexShape.from_spec([[0, 0], [1.5, 0.2], [1, 1.3], [-0.2, 0.8]]))
    tau = 4
    pts = obs.position_mean(tau) + np.array([[0.0, 0.0], [0.7, 0.3]])
    q = occupancy(obs, tau, pts, method="quadrature")
    g, ge = occupancy(obs, tau, pts, method="genz", accuracy=1e-4, return_error=True)
    # Genz reports 3 standard errors over 10 randomisations; in this planar case the reported
    # error is exceeded often (see the report), so allow three times it
    assert np.all(np.abs(q - g) <= 3 * ge + 1e-6)
    m, me = occupancy(obs, tau, pts, method="monte-carlo", accuracy=0.01, rng=2, return_error=True)
    assert np.all(np.abs(q - m) <= me)
    # independent coordinates + box: closed form = quadrature
    obs2 = RigidBodyObstacle(np.eye(2), np.eye(2), Gaussian([0, 0], np.diag([0.2, 0.5])), ConvexShape.box([0.3, 0.6]))
    phi = OccupancyFunction(obs2, 3)
    assert phi.method == "closed-form"
    y = np.array([[0.1, -0.4], [1.0, 1.0]])
    np.testing.assert_allclose(phi(y), occupancy(obs2, 3, y, method="quadrature"), atol=1e-12)


def test_characteristic_function_integrator_is_exact():
    # the position of the §3.6.3 goal robot along x at τ: 1.5 + Σ c_t a_t, a_t ~ Exp(0.25)
    Ts = 0.2
    for tau in (2, 5):
        c = np.array([(tau - 1 - t) * Ts**2 + Ts**2 / 2 for t in range(tau)])
        rv = Exponential(np.full(tau, 0.25)).affine(c[None, :], [1.5])
        lo, hi = mass_window(rv.mean, rv.std, *rv.support_bounds)
        I = CFIntervalIntegrator(lambda t: rv.characteristic_function(t[:, None]), (lo[0], hi[0]), accuracy=1e-9)
        a = np.linspace(1.5, rv.mean[0] + 3 * rv.std[0], 40)
        p, e = I.probability(a, a + 0.5, return_error=True)
        exact = hypoexponential_cdf(a + 0.5 - 1.5, c, 0.25) - hypoexponential_cdf(a - 1.5, c, 0.25)
        np.testing.assert_allclose(p, exact, atol=1e-8)
        assert np.all(e <= 1e-9)


def test_prop8_characteristic_function():
    goal = exponential_goal()
    g = np.random.default_rng(0).normal(size=(6, 2))
    for tau in (1, 3, 7):
        lit = prop8_characteristic_function(np.column_stack([g[:, 0], 0 * g[:, 0], g[:, 1], 0 * g[:, 0]]),
                                            tau, goal.x0, 0.2, [0.25, 0.45])
        np.testing.assert_allclose(lit, goal.position_distribution(tau).characteristic_function(g), atol=1e-14)


# --------------------------------------------------------------------------------------------
# occupied sets: inner ⊆ PrOccupySet ⊆ outer
# --------------------------------------------------------------------------------------------
CASES = {
    "box-gauss": (lambda: obstacle_373(ConvexShape.box([1.0, 0.5])), 4, 0.1),
    "rounded-gauss": (lambda: obstacle_373(ConvexShape.box([1.0, 0.5])).augmented(0.5), 8, 0.05),
    "ball-gauss": (lambda: obstacle_373(2.0), 12, 0.01),
    "box-exponential": (lambda: exponential_goal(), 3, 0.2),
}


@pytest.fixture(scope="module", params=list(CASES))
def projection_case(request):
    make, tau, alpha = CASES[request.param]
    obs = make()
    S = occupied_set(obs, alpha, tau, method="projection", directions=16)
    return request.param, obs, tau, alpha, S


def test_projection_sets_exact_evaluator(projection_case):
    name, obs, tau, alpha, S = projection_case
    phi = OccupancyFunction(obs, tau, smooth=True)
    assert S.info["evaluator"] == ("char-fn" if "exponential" in name else "quadrature")
    assert S.info["prop3"] == ("exponential" not in name)
    assert not S.inner.is_empty() and S.inner.issubset(S.outer)
    # every inner vertex has φ ≥ α
    V = S.inner.vertices()
    assert np.all(phi(V) >= alpha)
    # φ < α just outside every outer facet: at the tangency point and at points along the facet
    n = S.normals
    scale = obs.shape.bounding_radius()
    assert np.all(phi(S.outer_points + 1e-7 * scale * n) < alpha)
    rng = np.random.default_rng(0)
    Vo = S.outer.vertices()
    for i in range(n.shape[0]):
        on = Vo[np.abs(Vo @ n[i] - n[i] @ S.outer_points[i]) <= 1e-8 * max(1.0, np.abs(Vo).max())]
        if on.shape[0] == 2:
            t = rng.uniform(size=(8, 1))
            pts = on[0] + t * (on[1] - on[0]) + 1e-7 * scale * n[i]
            assert np.all(phi(pts) < alpha)
    # the level-set points of (3.31) are on the level set
    np.testing.assert_allclose(phi(S.level_points), alpha, rtol=1e-5)


def test_projection_sets_monte_carlo(projection_case):
    name, obs, tau, alpha, S = projection_case
    margin = MARGIN_SE * se(alpha)
    inner = mc_occupancy(obs, tau, S.inner.vertices(), seed=11)
    assert np.all(inner >= alpha - margin), (name, inner.min(), alpha - margin)
    delta = 0.01 * math.sqrt(np.max(np.diag(np.atleast_2d(obs.position_covariance(tau)))))
    outside = mc_occupancy(obs, tau, S.outer_points + delta * S.normals, seed=12)
    assert np.all(outside <= alpha + margin), (name, outside.max(), alpha + margin)


@pytest.mark.parametrize("name", ["box-gauss", "rounded-gauss", "ball-gauss"])
def test_minkowski_contains_projection_level_points(name):
    make, tau, alpha = CASES[name]
    obs = make()
    P = occupied_set(obs, alpha, tau, method="projection", directions=16)
    M = occupied_set(obs, alpha, tau, method="minkowski")
    assert M.inner is None and M.ellipsoid is not None
    assert np.all(M.outer.contains(P.level_points))
    assert np.all(M.outer.contains(P.inner_points))
    assert P.inner.issubset(M.outer)
    # Alg. 4 is an overapproximation: φ < α just outside its facets (support points)
    phi = OccupancyFunction(obs, tau)
    D = M.normals
    sup = np.array([M.ellipsoid.support_points(d)[1] for d in D]) + obs.shape.boundary(720)[
        np.argmax(D @ obs.shape.boundary(720).T, axis=1)]
    assert np.all(phi(sup + 1e-6 * D) < alpha)


def test_prop6_offline_online():
    obs = obstacle_373(2.0)
    pred = OccupiedSetPredictor(obs, 0.02, 5, method="minkowski")
    x1 = np.array([30.0, 10.0, 1.0, -2.0])
    online = pred.at(x1)
    direct = occupied_set(obs.with_state(x1), 0.02, 3, method="minkowski")
    assert online[3].outer.equals(direct.outer)
    A, b = pred.halfspaces(x1)[3]
    np.testing.assert_allclose(A, direct.outer.A)
    np.testing.assert_allclose(b, direct.outer.b)
    # projection templates translate the same way (Remark 3)
    predp = OccupiedSetPredictor(obs, 0.02, [2], method="projection", directions=8)
    S = predp.at(x1, tau=2)
    np.testing.assert_allclose(S.center, obs.position_mean(2, x1))
    assert np.all(OccupancyFunction(obs, 2)(S.inner_points, x0=x1) >= 0.02)
    # Boole split (3.62) across obstacles
    sets = keep_out_sets([obs, obs.with_state(x1)], 0.02, 2)
    assert len(sets[1]) == 2 and sets[1][0].alpha == pytest.approx(0.01)


def test_empty_sets():
    obs = obstacle_373(1.0)
    for method in ("projection", "minkowski"):
        S = occupied_set(obs, 1.0, 3, method=method)
        assert S.is_empty and S.peak < 1.0
        S = occupied_set(obs, 0.999, 12, method=method)  # beyond φ(ȳ_max) (3.20b)
        assert S.is_empty


# --------------------------------------------------------------------------------------------
# target capture (§3.6.2, §3.6.3)
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("case", ["gaussian", "exponential"])
def test_target_capture_reproduces_dissertation(case):
    prob = capture_problem(case)
    res = target_capture(prob["target"], prob["robot"], prob["robot_x0"], prob["horizon"],
                         mc_samples=500_000, validate="best", rng=5)
    ref = DISSERTATION_OPTIMA[case]
    assert res.tau == ref["tau"]
    # positions printed with 1–2 decimals, probabilities with 3–4
    np.testing.assert_allclose(res.position, ref["position"], atol=0.02)
    decimals = len(str(ref["probability"]).split(".")[1])
    assert abs(res.probability - ref["probability"]) <= 0.5 * 10.0**-decimals
    assert abs(res.mc_probability - res.probability) <= MARGIN_SE * res.mc_standard_error
    # what the grid search + gradient refinement of (3.51) must find (instead of a time bound):
    # the best τ, and at τ* no point of the reach set (its vertices and 400 uniform points,
    # evaluated by an OccupancyFunction of its own) with a higher CapturePr
    assert res.probability == max(s.probability for s in res.steps)
    step = next(s for s in res.steps if s.tau == res.tau)
    goal = prob["target"].with_shape(prob["target"].shape.reflect())
    phi = OccupancyFunction(goal, res.tau)
    Y = np.vstack([step.reach_set.vertices(), step.reach_set.sample_uniform(400, rng=0)])
    assert np.max(phi(Y)) <= res.probability + 1e-6
    # the capture position is feasible
    assert robot_reach_set(prob["robot"], prob["robot_x0"], res.tau).contains(res.position, tol=1e-9)
    if case == "exponential":
        # (3.56) by characteristic functions equals the exact (hypoexponential) probability
        y = res.position
        cx = [0.06, 0.02]
        px = hypoexponential_cdf(y[0] + 0.25 - 1.5, cx, 0.25) - hypoexponential_cdf(y[0] - 0.25 - 1.5, cx, 0.25)
        py = hypoexponential_cdf(y[1] + 0.25 - 0.3, cx, 0.45) - hypoexponential_cdf(y[1] - 0.25 - 0.3, cx, 0.45)
        assert res.probability == pytest.approx(px * py, abs=1e-7)
        assert res.method == "char-fn"


# --------------------------------------------------------------------------------------------
# bad input
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("alpha", [0.0, -0.1, 1.5, float("nan"), float("inf")])
def test_alpha_out_of_range(alpha):
    obs = obstacle_373(1.0)
    for method in ("projection", "minkowski"):
        with pytest.raises(ValueError, match="alpha"):
            occupied_set(obs, alpha, 2, method=method)
    with pytest.raises(ValueError, match="alpha"):
        OccupiedSetPredictor(obs, alpha, 3)


def test_bad_shapes():
    # wrong dimension
    with pytest.raises(ValueError, match="dimension"):
        obstacle_373(Polytope.box([-1, -1, -1], [1, 1, 1]))
    with pytest.raises(ValueError, match="dimension"):
        obstacle_373(1.0).augmented(Ellipsoid.ball([0, 0, 0], 1.0))
    with pytest.raises(ValueError):
        RigidBodyObstacle(np.eye(2), np.eye(2), Gaussian([0, 0], np.eye(2)), ConvexShape.box([1.0]))
    # non-convex: a vertex list with a reflex (interior) point, a self-intersecting order
    with pytest.raises(ValueError, match="non-convex"):
        obstacle_373([[0, 0], [2, 0], [1, 0.3], [2, 2], [0, 2]])
    with pytest.raises(ValueError, match="non-convex|self-intersecting"):
        obstacle_373([[0, 0], [2, 2], [2, 0], [0, 2]])
    with pytest.raises(ValueError, match="non-convex|convex"):
        obstacle_373([Polytope.box([0, 0], [1, 1]), Polytope.box([2, 2], [3, 3])])
    # balls with non-positive radius, degenerate / unbounded polytopes
    for r in (-1.0, 0.0):
        with pytest.raises(ValueError, match="radius"):
            obstacle_373(r)
    with pytest.raises(ValueError, match="full-dimensional|volume"):
        obstacle_373(Polytope.box([0, 0], [1, 0]))
    with pytest.raises(ValueError, match="unbounded"):
        obstacle_373(Polytope(np.array([[1.0, 0.0]]), np.array([1.0])))
    with pytest.raises(ValueError, match="degenerate"):
        obstacle_373(Ellipsoid([0, 0], np.diag([1.0, 0.0])))
    # two non-similar ellipsoids: no exact Minkowski sum
    with pytest.raises(ValueError, match="ellipsoid"):
        obstacle_373(Ellipsoid([0, 0], np.diag([1.0, 2.0]))).augmented(Ellipsoid([0, 0], np.diag([2.0, 1.0])))


def test_bad_requests():
    obs = obstacle_373(1.0)
    with pytest.raises(ValueError, match="tau"):
        occupancy(obs, 0, [0, 0])
    with pytest.raises(ValueError, match="dimension"):
        occupancy(obs, 2, [0, 0, 0])
    with pytest.raises(ValueError, match="method"):
        occupancy(obs, 2, [0, 0], method="bogus")
    # Alg. 4 needs a Gaussian; Alg. 3 needs a smooth φ (no Monte-Carlo-only combination)
    with pytest.raises(ValueError, match="Gaussian"):
        occupied_set(exponential_goal(), 0.1, 2, method="minkowski")
    with pytest.raises(ValueError, match="smooth"):
        occupied_set(exponential_goal(1.0), 0.1, 2, method="projection")
    with pytest.raises(ValueError, match="directions"):
        occupied_set(obs, 0.1, 2, directions=np.ones((4, 3)))
