"""Grid DP (4.3), Lagrangian under/over-approximations, Thm. 8 interpolation, direction sets.

Grid-error budget (GRID_ERR below). The DP takes V_{k+1} constant on each node's cell and
weights it by the fraction of the cell inside T_{k+1}; the quadrature error is first order
in the step h, largest where V is steep (near the tube boundary and the level-set edges),
and linear interpolation between nodes adds an error of the same order there. First order
means err(h/2) ≈ |V_h − V_{h/2}|: for SReachTools' dIntSReachSetLag problem (σ ≈ 0.03, so
h = 0.05 is coarse) the DPs at h = 0.05 and 0.025 differ by at most ~0.035
at the coarse nodes (``test_dp_refinement_is_small`` asserts <= GRID_ERR), so the h = 0.025 DP used for the
set comparisons is within ~0.035 of V*. For the §5.8.1 DI (σ = 0.1) at h = 0.05 the DP is
within ~0.007 of Monte Carlo of its own greedy policy. GRID_ERR = 0.05 covers both, and the
same margin is used for level-set containment (compare with the DP level set at α ± ε).

Tighter, measured references where the guarantee itself is far from the values (tests
marked ``certificate``: a Lagrangian set's claim against the DP, a second method, and Monte
Carlo):

* DP_DI_ERR = 0.01: the §5.8.1 DP (h = 0.05) at the four test points differs from the
  h = 0.025 DP by ≤ 0.0046, so its first-order error is ≤ 2 × 0.0046 ≈ 0.009; the measured
  |DP − MC of its greedy policy| is 0.002–0.006.
* DP_LAG_ERR = 1e-3: on the lag-under sets the h = 0.025 and h = 0.05 DPs differ by
  ≤ 3.5e-4 (V is flat there), so the h = 0.025 DP is within 1e-3 of V*.
* LAG_UNDER_DP_FLOOR: lag-under(0.8) is conservative on this problem — the DP's minimum over
  its vertices and 300 uniform points is 0.9938 (ellipsoid) / 0.9988 (polytope). The guarantee
  (≥ α) cannot tell a wrong bounded set from a right one here (even α = 0.05's far smaller set
  has DP ≥ 0.865 > 0.8), so the sets are also held to floors 0.99 / 0.995 a little below the
  measured minima, which lag-under with the bounded set of α = 0.5 (0.9746 / 0.9902) misses.

Monte Carlo margins: z = Z_LEVEL = 3.09 (one-sided level 1e-3 per check) standard errors
sqrt(max(p(1 − p), 1/n)/n), n stated per test.
"""

import math

import numpy as np
import pytest

from sreach_gym.models import Gaussian, LinearSystem, Polytope, ReachProblem, TargetTube, problems
from safety_filters.reach.directions import circle_directions, sphere_directions
from safety_filters.reach.dynprog import dynprog_memory_estimate, sreach_dynprog
from safety_filters.reach.interpolate import interpolate_set, interpolation_weight
from safety_filters.reach.lagrangian import bounded_disturbance_set, lag_over, lag_under

from soundness import Z_LEVEL, assert_close_to_reference, assert_mc_lower_bound, mc_se

GRID_ERR = 0.05
ALPHA = 0.8
DP_DI_ERR = 0.01
DP_LAG_ERR = 1e-3
LAG_UNDER_DP_FLOOR = {"ellipsoid": 0.99, "polytope": 0.995}


@pytest.fixture(scope="module")
def di():
    """§5.8.1 / Fig. 5.4 double integrator (reach-avoid, T = 0.1, U = [-1, 1], Σ = 0.01 I)."""
    return problems.double_integrator()


@pytest.fixture(scope="module")
def di_lag():
    """SReachTools' dIntSReachSetLag: T = 0.25, U = [-0.1, 0.1], Σ = 1e-3 I, viability [-1, 1]², N = 5."""
    return problems.double_integrator(sampling_time=0.25, u_max=0.1, noise_var=0.001, tube="viability")


@pytest.fixture(scope="module")
def dp_di(di):
    return sreach_dynprog(di, 0.05, 0.1)


@pytest.fixture(scope="module")
def dp_lag(di_lag):
    return sreach_dynprog(di_lag, 0.025, 0.05)  # x_inc of SReachTools' dIntSReachSetLag


@pytest.fixture(scope="module")
def lag_sets(di_lag):
    return {
        (kind, bs): f(di_lag, ALPHA, bs)
        for kind, f in (("under", lag_under), ("over", lag_over))
        for bs in ("ellipsoid", "polytope")
    }


# ------------------------------------------------------------------------------- DP
def test_dp_grid_and_values(dp_di, di):
    assert [a.shape[0] for a in dp_di.axes] == [41, 41]
    assert np.allclose(dp_di.axes[0][[0, -1]], [-1, 1])
    assert dp_di.values.shape == (6, 41, 41)
    assert np.all(dp_di.values >= 0) and np.all(dp_di.values <= 1)
    G = dp_di.grid_points
    assert np.array_equal(dp_di.values[-1].reshape(-1), di.tube[-1].contains(G).astype(float))
    # value() interpolates the grid exactly at the nodes, and is 0 outside the box
    assert np.allclose(dp_di.value(0, G), dp_di.values[0].reshape(-1))
    assert dp_di.value(0, [1.5, 0.0]) == 0.0
    assert dp_di.value(0, [0.0, 0.0]) > 0.95


def test_dp_monotone_for_viability(dp_lag):
    # viability: V_k has N - k steps to go, so V_0 <= V_1 <= ... <= V_N (exact for the grid DP too)
    d = np.diff(dp_lag.values, axis=0)
    assert np.all(d >= -1e-12)


def test_dp_value_vs_monte_carlo_of_greedy_policy(dp_di):
    """The DP value (an approximation of V*, not a certificate) against MC of its own greedy
    policy, two-sided: |V_h − p̂| ≤ DP_DI_ERR + z·SE (n = 20 000, z = 3.09). The greedy policy
    is feasible (p ≤ V*) and nearly optimal for V_h (p ≈ V_h), so the gap is the grid error."""
    pts = [[0.0, 0.0], [0.3, 0.2], [-0.5, 0.5], [0.6, -0.6]]
    n = 20_000
    for i, x0 in enumerate(pts):
        v = dp_di.value(0, x0)
        p, _ = dp_di.simulate_greedy(x0, n, rng=100 + i)
        assert_close_to_reference(v, p, DP_DI_ERR + Z_LEVEL * mc_se(p, n), f"DP value at {x0} vs greedy MC")


def test_dp_refinement_is_small(di_lag, dp_lag):
    # first-order error: err(h/2) ≈ |V_h - V_{h/2}|, so this bounds the error of dp_lag
    # (compared at the coarse nodes: off the nodes, linear interpolation of the coarse grid
    # adds its own error where V is steep, e.g. ~0.07 next to the box face x1 = -1)
    coarse = sreach_dynprog(di_lag, 0.05, 0.05)
    G = coarse.grid_points
    assert np.max(np.abs(coarse.values[0].reshape(-1) - dp_lag.value(0, G))) <= GRID_ERR


def test_dp_level_set(dp_lag):
    """``level_set(a)`` is the hull of the grid nodes with V0 ≥ a (its definition): its
    vertices are such nodes, it contains all of them, and it is empty exactly when there are
    none (a = 1.0 here: cells whose transition mass rounds to 1 reach it)."""
    G = dp_lag.grid_points
    V0 = dp_lag.values[0].reshape(-1)
    for a in (ALPHA, 0.999, 1.0):
        L = dp_lag.level_set(a)
        nodes = G[V0 >= a]
        assert L.is_empty() == (nodes.shape[0] == 0), a
        if nodes.shape[0]:
            V = L.vertices()
            dist = np.min(np.linalg.norm(V[:, None, :] - nodes[None, :, :], axis=2), axis=1)
            assert np.all(dist <= 1e-9), a  # every vertex is a node with V0 >= a
            assert np.all(dp_lag.value(0, V) >= a - 1e-9)
            assert np.all(L.contains(nodes, tol=1e-9))
    assert dp_lag.level_set(0.999).issubset(dp_lag.level_set(ALPHA))


# ------------------------------------------------------------------------------- Lagrangian
@pytest.mark.certificate
@pytest.mark.parametrize("bs", ["ellipsoid", "polytope"])
def test_lag_under_inside_dp_level_set(lag_sets, dp_lag, bs):
    """lag-under(0.8) ⊆ ℒ(0.8) against the DP (a second method): the DP at its vertices and
    300 uniform points is ≥ α − DP_LAG_ERR and ≥ LAG_UNDER_DP_FLOOR (module docstring); the
    set lies in the DP level set at α − GRID_ERR and its recursion sets in the tube."""
    r = lag_sets[("under", bs)]
    assert r.status == "ok" and not r.polytope.is_empty()
    P = r.polytope
    X = np.vstack([P.vertices(), P.sample_uniform(300, rng=1)])
    vals = dp_lag.value(0, X)
    assert np.all(vals >= ALPHA - DP_LAG_ERR)
    assert vals.min() >= LAG_UNDER_DP_FLOOR[bs], (bs, vals.min())
    # ... and inside the DP level set at alpha - eps (the hull of nodes)
    assert np.all(dp_lag.level_set(ALPHA - GRID_ERR).contains(X, tol=1e-9))
    # the recursion sets lie in the target tube
    for R, T in zip(r.tube, dp_lag.problem.tube):
        assert R.issubset(T)
    P_, tube = r
    assert P_ is P and len(tube) == 6


@pytest.mark.parametrize("bs", ["ellipsoid", "polytope"])
def test_dp_level_set_inside_lag_over(lag_sets, dp_lag, bs):
    """lag-over(0.8) ⊇ ℒ(0.8) against the DP (a second method): every node with V0 ≥ α + GRID_ERR
    (and the DP level set there) is inside; lag-under ⊆ lag-over. (lag-over reports no
    certified value — its vertex bounds are NaN — so this is not marked ``certificate``.)"""
    r = lag_sets[("over", bs)]
    assert r.status == "ok"
    G = dp_lag.grid_points
    strong = G[dp_lag.values[0].reshape(-1) >= ALPHA + GRID_ERR]
    assert strong.shape[0] > 50
    assert np.all(r.polytope.contains(strong, tol=1e-9))
    assert dp_lag.level_set(ALPHA + GRID_ERR).issubset(r.polytope)
    # under ⊆ over
    assert lag_sets[("under", bs)].polytope.issubset(r.polytope)


@pytest.mark.certificate
def test_lag_under_sound_by_monte_carlo(lag_sets, dp_lag):
    """From lag-under vertices the DP's greedy policy (MC, n = 20 000, z = 3.09) reaches ≥ α and
    ≥ the conservatism floor, and its MC agrees with the DP value there two-sided within
    DP_LAG_ERR + z·SE (the MC estimates the policy's value, which the DP computes)."""
    n = 20_000
    V = lag_sets[("under", "ellipsoid")].polytope.vertices()
    for i, x0 in enumerate(V[:4]):
        p, _ = dp_lag.simulate_greedy(x0, n, rng=i)
        assert_mc_lower_bound(LAG_UNDER_DP_FLOOR["ellipsoid"], p, n, f"greedy MC from lag-under vertex {x0}")
        assert_close_to_reference(p, dp_lag.value(0, x0), DP_LAG_ERR + Z_LEVEL * mc_se(p, n),
                                  f"greedy MC vs DP at lag-under vertex {x0}")


def test_lag_empty_intermediate_set_is_a_status(di):
    r = lag_under(di, 0.8)  # §5.8.1 DI: too noisy for the robust recursion at 0.8
    assert r.status == "empty" and r.polytope.is_empty() and r.empty_at is not None
    r1 = lag_under(di, 1.0)  # no bounded set has all the Gaussian mass
    assert r1.status == "empty" and r1.polytope.is_empty()
    assert lag_over(di, 1.0).status == "ok"


def test_an_empty_lagrangian_set_says_where_and_why(di):
    """The reason of an empty set is recorded (issue [P]): the step, the operation that emptied
    out and the bounded set's probability p = alpha^(1/N); a non-empty set has no reason."""
    r = lag_under(di, 0.8)
    t, N = r.empty_at, di.horizon
    assert r.tube[t + 1] is not None and r.tube[t] is None  # R_{t+1} was built, R_t was not
    assert r.message.startswith(f"lag-under: empty at step t = {t} of N = {N}: "), r.message
    assert f"P{{w in E}} = alpha^(1/N) = {0.8 ** (1 / N):.4f}" in r.message
    assert "does not fit inside" in r.message or "no state of" in r.message
    assert "alpha = 1" in lag_under(di, 1.0).message
    quiet = problems.chain_of_integrators(2, noise_var=0.001)  # the same chain, 10x less noise
    ok = lag_under(quiet, 0.8)
    assert ok.status == "ok" and not ok.polytope.is_empty() and ok.message == ""


@pytest.mark.certificate
def test_bounded_sets_have_their_probability():
    """The bounded disturbance sets of the Lagrangian methods carry their probability: the
    box's exact Gaussian mass (scipy, independent coordinates) is in [0.9, 0.905] (the
    bisection's slack), the ellipsoid's shape is χ²₂⁻¹(0.9) Σ (exact mass 0.9), and an
    independent MC of it (numpy, n = 100 000) is within z·SE = 3.09 SE of 0.9."""
    from scipy.stats import chi2, norm

    cov = np.diag([1e-3, 4e-3])
    g = Gaussian(np.zeros(2), cov)
    box = bounded_disturbance_set(g, 0.9, "polytope")
    lo, hi = box.bounding_box()
    sd = np.sqrt(np.diag(cov))
    prob = np.prod(norm.cdf(hi / sd) - norm.cdf(lo / sd))
    assert prob >= 0.9 and prob <= 0.9 + 5e-3
    E = bounded_disturbance_set(g, 0.9, "ellipsoid")
    np.testing.assert_allclose(E.center, 0.0, atol=1e-15)
    np.testing.assert_allclose(E.shape, chi2.ppf(0.9, 2) * cov, rtol=1e-9)
    n = 100_000
    W = np.random.default_rng(3).multivariate_normal(np.zeros(2), cov, size=n)
    p = float(np.mean(E.contains(W)))
    assert_close_to_reference(p, 0.9, Z_LEVEL * mc_se(0.9, n), "MC mass of the chi-square ellipsoid")


# ------------------------------------------------------------------------------- interpolation
@pytest.mark.certificate
def test_interpolation_is_underapproximative(di_lag, dp_lag):
    """Thm. 8 interpolation of lag-under(0.6) and lag-under(0.95) at β = 0.8 against the DP:
    its vertices have DP ≥ β − DP_LAG_ERR, and — since it lies inside K(0.6) and V* is
    log-concave (so quasi-concave: its minimum over a polytope is at a vertex) — ≥ the DP
    minimum over K(0.6)'s vertices − DP_LAG_ERR; it is inside lag-over(β)."""
    a1, a2, beta = 0.6, 0.95, ALPHA
    K1, K2 = lag_under(di_lag, a1).polytope, lag_under(di_lag, a2).polytope
    Kb = interpolate_set(K1, a1, K2, a2, beta)
    th = interpolation_weight(a1, a2, beta)
    assert math.isclose(a1**th * a2 ** (1 - th), beta)
    V = Kb.vertices()
    vals = dp_lag.value(0, V)
    assert np.all(vals >= beta - DP_LAG_ERR)
    assert vals.min() >= dp_lag.value(0, K1.vertices()).min() - DP_LAG_ERR
    assert Kb.issubset(lag_over(di_lag, beta).polytope)
    # contains the hull of Thm. 8 for a pairing of the vertices, and K(a2) ⊆ ... ⊆ K(a1) here
    assert K2.issubset(Kb) and Kb.issubset(K1)
    # order of the arguments does not matter; endpoints give the sets themselves
    assert interpolate_set(K2, a2, K1, a1, beta).equals(Kb)
    assert interpolate_set(K1, a1, K2, a2, a1) is K1
    P = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    Q = np.array([[0.0, 0.0], [0.5, 0.0], [0.0, 0.5]])
    T = interpolate_set(P, 0.5, Q, 0.9, 0.7, pairing="vertexwise")
    t = interpolation_weight(0.5, 0.9, 0.7)
    assert T.equals(Polytope.from_vertices(t * P + (1 - t) * Q))


# ------------------------------------------------------------------------------- directions
def test_directions():
    D = circle_directions(8)
    assert D.shape == (8, 2) and np.allclose(np.linalg.norm(D, axis=1), 1)
    D3 = circle_directions(6, dims=(1, 3), n=5)
    assert D3.shape == (6, 5) and np.all(D3[:, [0, 2, 4]] == 0)
    S = sphere_directions(4, 40)
    assert S.shape == (40, 4) and np.allclose(np.linalg.norm(S, axis=1), 1)
    assert np.allclose(S[:8:2], np.eye(4)) and np.allclose(S[1:8:2], -np.eye(4))
    G = S @ S.T
    np.fill_diagonal(G, -1)
    assert G.max() < 0.95  # no two directions nearly equal
    assert np.array_equal(S, sphere_directions(4, 40))  # deterministic


# ------------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("alpha", [0.0, -0.1, 1.5, float("nan")])
def test_bad_alpha(di_lag, alpha):
    for f in (lag_under, lag_over):
        with pytest.raises(ValueError, match="alpha"):
            f(di_lag, alpha)
    with pytest.raises(ValueError, match="alpha"):
        interpolate_set(Polytope.box([0, 0], [1, 1]), alpha, Polytope.box([0, 0], [1, 1]), 0.9, 0.9)


def test_bad_tubes(di_lag):
    sys_ = di_lag.system
    half = Polytope(np.array([[1.0, 0.0]]), np.array([1.0]))  # unbounded
    box = Polytope.box([-1, -1], [1, 1])
    prob = ReachProblem(sys_, TargetTube([box, half, box]))
    with pytest.raises(ValueError, match="problem.*unbounded"):
        lag_under(prob, 0.8)
    with pytest.raises(ValueError, match="problem.*unbounded"):
        sreach_dynprog(prob, 0.1, 0.1)
    with pytest.raises(ValueError, match="T_1"):
        TargetTube([box, Polytope(np.array([[1.0, 0.0], [-1.0, 0.0]]), np.array([-1.0, -1.0])), box])
    with pytest.raises(ValueError, match="problem"):
        lag_over(prob, 0.8)
    with pytest.raises(ValueError, match="set_b"):
        interpolate_set(box, 0.6, half, 0.9, 0.8)


def test_bad_directions(di_lag):
    with pytest.raises(ValueError, match="directions"):
        lag_over(di_lag, 0.8, directions=np.ones((5, 3)))
    with pytest.raises(ValueError, match="dims"):
        circle_directions(4, dims=(0, 3), n=2)
    with pytest.raises(ValueError, match="k"):
        sphere_directions(3, 4)
    with pytest.raises(ValueError, match="set_b"):
        interpolate_set(Polytope.box([0, 0], [1, 1]), 0.6, Polytope.box([0, 0, 0], [1, 1, 1]), 0.9, 0.8)
    with pytest.raises(ValueError, match="beta"):
        interpolate_set(Polytope.box([0, 0], [1, 1]), 0.6, Polytope.box([0, 0], [1, 1]), 0.9, 0.95)


def test_dp_memory_and_scope_errors(di):
    with pytest.raises(ValueError, match="x_step.*memory_limit_bytes"):
        sreach_dynprog(problems.chain_of_integrators(4), 0.1, 0.1)
    with pytest.raises(ValueError, match="x_step.*memory_limit_bytes"):
        sreach_dynprog(di, 0.01, 0.1, memory_limit_bytes=1e6)
    est = dynprog_memory_estimate(di, 0.05, 0.1)
    assert est["grid_shape"] == (41, 41) and est["total"] < 2e9
    with pytest.raises(ValueError, match="problem.*dimension"):
        sreach_dynprog(problems.chain_of_integrators(5), 1.0, 0.5)
    with pytest.raises(ValueError, match="x_step"):
        sreach_dynprog(di, -0.1, 0.1)
    with pytest.raises(ValueError, match="u_step"):
        sreach_dynprog(di, 0.1)
    corr = LinearSystem(
        di.system.state_matrix(0),
        di.system.input_matrix(0),
        input_set=di.system.input_set,
        disturbance=Gaussian(np.zeros(2), [[0.01, 0.005], [0.005, 0.01]]),
    )
    with pytest.raises(ValueError, match="problem.*diagonal"):
        sreach_dynprog(ReachProblem(corr, di.tube), 0.1, 0.5)
    sing = LinearSystem(
        np.array([[1.0, 1.0], [0.0, 0.0]]),
        di.system.input_matrix(0),
        input_set=di.system.input_set,
        disturbance=di.system.disturbance,
    )
    with pytest.raises(ValueError, match="problem.*singular"):
        lag_under(ReachProblem(sing, di.tube), 0.5)
    r = lag_over(ReachProblem(sing, di.tube), 0.5, allow_singular=True)
    assert r.status in ("ok", "empty")


def test_vertex_reduction_keeps_the_guarantee(di_lag, lag_sets):
    for bs in ("ellipsoid", "polytope"):
        u = lag_under(di_lag, ALPHA, bs, max_vertices=5)
        assert u.polytope.issubset(lag_sets[("under", bs)].polytope)  # inner of an inner set
        o = lag_over(di_lag, ALPHA, bs, max_vertices=8)
        assert lag_sets[("over", bs)].polytope.issubset(o.polytope)  # outer of an outer set
    with pytest.raises(ValueError, match="max_vertices"):
        lag_under(di_lag, ALPHA, max_vertices=3)
