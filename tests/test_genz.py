"""Tests for safety_filters.reach.genz (Gaussian probabilities of polytopes)."""

import math

import numpy as np
import pytest
from scipy import integrate, stats

from safety_filters.reach import genz
from safety_filters.reach.genz import (
    AccuracyWarning,
    GaussianPolytopeIntegrator,
    PolytopeProbability,
    gaussian_polytope_probability,
    lattice_generating_vector,
)

# ----------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------


def mc_probability(G, h, mean, cov, n=10**6, seed=0, chunk=1 << 17):
    """Plain Monte Carlo estimate and its standard deviation (vectorised, in chunks)."""
    lam, V = np.linalg.eigh(cov)
    keep = lam > 1e-12 * max(lam[-1], 1e-300)
    C = V[:, keep] * np.sqrt(lam[keep])
    A, b = G @ C, h - G @ mean
    rng = np.random.default_rng(seed)
    hits = 0
    for s in range(0, n, chunk):
        k = min(chunk, n - s)
        Z = rng.standard_normal((k, C.shape[1]))
        hits += np.count_nonzero(np.all(Z @ A.T <= b, axis=1))
    p = hits / n
    return p, math.sqrt(max(p * (1 - p), 1.0 / n) / n)


def halfspaces40():
    G = np.random.default_rng(1).standard_normal((40, 10))
    G /= np.linalg.norm(G, axis=1, keepdims=True)
    return G, np.full(40, 1.5), np.zeros(10), np.eye(10)


def box(d):
    return np.vstack([np.eye(d), -np.eye(d)])


# ----------------------------------------------------------------------------------------
# exact cases
# ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("g, h, mu, var", [(1.0, 0.3, 0.0, 1.0), (-2.0, 1.0, 0.5, 4.0), (3.0, -9.0, 1.0, 0.25)])
def test_one_dimensional_exact(g, h, mu, var):
    res = gaussian_polytope_probability([[g]], [h], [mu], [[var]])
    # g x <= h  <=>  x <= h/g (g > 0) or x >= h/g (g < 0)
    t = (h / g - mu) / math.sqrt(var)
    exact = stats.norm.cdf(t) if g > 0 else stats.norm.sf(t)
    assert isinstance(res.probability, float)
    assert res.error == 0.0 and res.n_points == 0
    assert res.probability == pytest.approx(exact, rel=1e-12, abs=1e-300)


def test_two_sided_1d_far_tail_relative_accuracy():
    # P(8 <= X <= 9): evaluated on the complementary tail, no cancellation
    res = gaussian_polytope_probability([[1.0], [-1.0]], [9.0, -8.0], [0.0], [[1.0]])
    exact = stats.norm.sf(8.0) - stats.norm.sf(9.0)
    assert res.probability == pytest.approx(exact, rel=1e-10)


@pytest.mark.parametrize("sequence", ["lattice", "sobol"])
def test_far_tail_conditional_interval_relative_accuracy(sequence):
    # 8 <= x1 <= 9 and x2 <= x1 - 8: p ~ 3.4e-16, both steps on the complementary tail
    G = np.array([[1.0, 0.0], [-1.0, 0.0], [-1.0, 1.0]])
    ref = integrate.quad(lambda x: stats.norm.pdf(x) * stats.norm.cdf(x - 8), 8, 9, epsabs=0, epsrel=1e-12)[0]
    res = gaussian_polytope_probability(G, [9.0, -8.0, -8.0], np.zeros(2), np.eye(2), rng=0, sequence=sequence)
    assert abs(res.probability - ref) <= 2 * res.error
    assert res.probability == pytest.approx(ref, rel=1e-3)


def test_box_with_diagonal_covariance_is_product_of_cdfs():
    rng = np.random.default_rng(0)
    d = 6
    sd = rng.uniform(0.3, 2.0, d)
    mu = rng.normal(size=d)
    lo, up = -rng.uniform(0.5, 2, d), rng.uniform(0.5, 2, d)
    res = gaussian_polytope_probability(box(d), np.r_[up, -lo], mu, np.diag(sd**2), rng=1)
    exact = np.prod(stats.norm.cdf((up - mu) / sd) - stats.norm.cdf((lo - mu) / sd))
    assert abs(res.probability - exact) <= 1e-12
    assert res.error <= 1e-12


def test_correlated_2d_box_matches_scipy():
    cov = np.array([[1.0, 0.6], [0.6, 2.0]])
    mu = np.array([0.2, -0.3])
    lo, up = np.array([-1.0, -1.5]), np.array([1.2, 0.8])
    res = gaussian_polytope_probability(box(2), np.r_[up, -lo], mu, cov, accuracy=1e-5, rng=3)
    ref = stats.multivariate_normal.cdf(up, mean=mu, cov=cov, lower_limit=lo)
    assert abs(res.probability - ref) <= res.error + 1e-4
    assert res.error <= 1e-5


def test_polygon_against_quadrature():
    """Three half-planes in R^2: a precise reference by 1-D quadrature of the slice."""
    rng = np.random.default_rng(0)
    rng.standard_normal((2, 2)), rng.uniform(0, 1.5, 2), rng.standard_normal((10**6, 2))
    A, h = rng.standard_normal((3, 2)), rng.uniform(0, 1.5, 3)

    def slice_prob(x1):
        lo, up = -np.inf, np.inf
        for a, b in zip(A, h):
            if a[1] > 0:
                up = min(up, (b - a[0] * x1) / a[1])
            else:
                lo = max(lo, (b - a[0] * x1) / a[1])
        return stats.norm.pdf(x1) * max(stats.norm.cdf(up) - stats.norm.cdf(lo), 0.0)

    ref = integrate.quad(slice_prob, -12, 12, limit=500, epsabs=1e-13, points=list(h))[0]
    res = gaussian_polytope_probability(A, h, np.zeros(2), np.eye(2), accuracy=1e-6, rng=5)
    assert res.error <= 1e-6
    # the error is 3 standard errors estimated from 10 randomisations (heavy-tailed for a
    # 1-D lattice); see test_error_estimate_is_honest_over_seeds for the coverage
    assert abs(res.probability - ref) <= 2 * res.error + 1e-9


# ----------------------------------------------------------------------------------------
# random polytopes vs Monte Carlo
# ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("d, L, seed", [(4, 9, 0), (8, 20, 1), (12, 30, 2), (20, 40, 3)])
def test_random_polytopes_singular_cov_vs_monte_carlo(d, L, seed):
    rng = np.random.default_rng(seed)
    G = rng.standard_normal((L, d))
    C = rng.standard_normal((d, d - 2)) / math.sqrt(d)
    cov = C @ C.T  # rank d - 2
    mu = 0.1 * rng.standard_normal(d)
    h = G @ mu + rng.uniform(0.5, 2.5, L) * np.sqrt(np.einsum("ij,jk,ik->i", G, cov, G))
    res = gaussian_polytope_probability(G, h, mu, cov, accuracy=1e-3, rng=seed)
    p_mc, s_mc = mc_probability(G, h, mu, cov, seed=seed + 100)
    assert 0.01 < p_mc < 0.99  # a non-trivial case
    assert res.error <= 1e-3
    assert abs(res.probability - p_mc) <= res.error + 3 * s_mc


def test_forty_halfspaces_in_r10():
    G, h, mu, cov = halfspaces40()
    res = gaussian_polytope_probability(G, h, mu, cov, accuracy=1e-3, rng=0)
    p_mc, s_mc = mc_probability(G, h, mu, cov, seed=11)
    assert abs(p_mc - 0.2276) < 3e-3  # the published reference
    assert res.error <= 1e-3
    assert abs(res.probability - p_mc) <= res.error + 3 * s_mc


def test_deterministic_components_and_tube_like_covariance():
    """Lifted double-integrator covariance (noise on the velocity only) plus x_0 fixed."""
    A = np.array([[1.0, 1.0], [0.0, 1.0]])
    N = 4
    Phi = np.zeros((2 * N, 2 * N))
    for i in range(N):
        for j in range(i + 1):
            Phi[2 * i : 2 * i + 2, 2 * j : 2 * j + 2] = np.linalg.matrix_power(A, i - j)
    cov = np.zeros((2 * N + 2, 2 * N + 2))
    cov[2:, 2:] = Phi @ np.kron(np.eye(N), np.diag([0.0, 0.04])) @ Phi.T
    mean = np.zeros(2 * N + 2)
    mean[:2] = [0.3, -0.1]  # x_0, deterministic
    G = box(2 * N + 2)
    h = np.full(2 * (2 * N + 2), 1.0)
    integ = GaussianPolytopeIntegrator(G, cov, rng=0)
    assert integ.rank == N
    res = integ.probability(mean, h, accuracy=1e-3)
    p_mc, s_mc = mc_probability(G, h, mean, cov, n=4 * 10**5, seed=4)
    assert abs(res.probability - p_mc) <= res.error + 3 * s_mc
    # x_0 outside the tube: exactly 0
    bad = mean.copy()
    bad[0] = 1.0 + 1e-6
    out = integ.probability(bad, h)
    assert out.probability == 0.0 and out.error == 0.0
    # on the boundary (up to rounding): feasible
    edge = mean.copy()
    edge[0] = 1.0
    assert integ.probability(edge, h).probability > 0


# ----------------------------------------------------------------------------------------
# edge cases
# ----------------------------------------------------------------------------------------


def test_zero_covariance_is_exact_indicator():
    G = box(3)
    h = np.ones(6)
    inside = gaussian_polytope_probability(G, h, [0.5, 0.0, -0.9], np.zeros((3, 3)))
    outside = gaussian_polytope_probability(G, h, [0.5, 1.1, 0.0], np.zeros((3, 3)))
    assert (inside.probability, inside.error) == (1.0, 0.0)
    assert (outside.probability, outside.error) == (0.0, 0.0)


def test_no_constraints_is_one():
    res = gaussian_polytope_probability(np.zeros((0, 3)), np.zeros(0), np.zeros(3), np.eye(3))
    assert res.probability == 1.0 and res.error == 0.0


def test_zero_row_constraints():
    G = np.array([[0.0, 0.0], [1.0, 0.0]])
    assert gaussian_polytope_probability(G, [0.0, 0.0], [0, 0], np.eye(2)).probability == 0.5
    assert gaussian_polytope_probability(G, [-1.0, 0.0], [0, 0], np.eye(2)).probability == 0.0


def test_contradictory_constraints_give_zero():
    rng = np.random.default_rng(2)
    d = 5
    a = rng.standard_normal(d)
    G = np.vstack([a, -a, rng.standard_normal((4, d))])
    h = np.r_[-1.0, -1.0, np.ones(4)]  # a.x <= -1 and a.x >= 1
    res = gaussian_polytope_probability(G, h, np.zeros(d), np.eye(d), rng=0)
    assert res.probability == 0.0 and res.error == 0.0
    # an empty polytope that no single variable detects: x1 + x2 <= -1, x1 >= 0, x2 >= 0
    G2 = np.array([[1.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]])
    res2 = gaussian_polytope_probability(G2, [-1.0, 0.0, 0.0, 1.0], np.zeros(3), np.eye(3), rng=0)
    assert res2.probability == 0.0


def test_mean_far_outside_and_tiny_probabilities():
    G, h, mu, cov = halfspaces40()
    far = gaussian_polytope_probability(G, h, mu + 50 * G[0], cov, rng=0)
    assert far.probability == pytest.approx(0.0, abs=1e-300)
    # a tiny probability in 3-D (orthant shifted by 6 sigma in every coordinate)
    d = 3
    tiny = gaussian_polytope_probability(np.eye(d), np.full(d, -6.0), np.zeros(d), np.eye(d), accuracy=1e-3, rng=0)
    assert tiny.probability == pytest.approx(stats.norm.cdf(-6.0) ** 3, rel=1e-8)


def test_infinite_right_hand_sides():
    G = box(2)
    cov = np.array([[1.0, 0.3], [0.3, 1.0]])
    res = gaussian_polytope_probability(G, [np.inf, np.inf, np.inf, np.inf], [0, 0], cov)
    assert res.probability == 1.0
    res = gaussian_polytope_probability(G, [1.0, np.inf, np.inf, -np.inf], [0, 0], cov)
    assert res.probability == 0.0
    res = gaussian_polytope_probability(G, [0.5, np.inf, np.inf, np.inf], [0, 0], cov)
    assert res.probability == pytest.approx(stats.norm.cdf(0.5), abs=1e-12)


# ----------------------------------------------------------------------------------------
# batches, reproducibility, fixed points, gradients
# ----------------------------------------------------------------------------------------


def test_batched_means_and_shifts_match_single_calls():
    rng = np.random.default_rng(7)
    d, L = 6, 14
    G = rng.standard_normal((L, d))
    C = rng.standard_normal((d, d - 1))
    cov = C @ C.T / d
    h0 = np.abs(rng.standard_normal(L)) + 1.0
    M = 0.3 * rng.standard_normal((6, d))
    H = h0 + 0.2 * rng.standard_normal((6, L))
    integ = GaussianPolytopeIntegrator(G, cov, rng=0)
    for mean, h in [(M, h0), (np.zeros(d), H), (M, H)]:
        batch = integ.probability(mean, h, accuracy=2e-3)
        assert batch.probability.shape == (6,) and batch.error.shape == (6,)
        for i in range(6):
            one = integ.probability(mean[i] if mean.ndim == 2 else mean, h[i] if h.ndim == 2 else h,
                                    accuracy=2e-3)
            assert abs(one.probability - batch.probability[i]) <= one.error + batch.error[i] + 1e-12
    with pytest.raises(ValueError, match="batch sizes"):
        integ.probability(M, H[:3])


def test_seed_reproducibility_and_sequences():
    G, h, mu, cov = halfspaces40()
    a = gaussian_polytope_probability(G, h, mu, cov, accuracy=5e-3, rng=123)
    b = gaussian_polytope_probability(G, h, mu, cov, accuracy=5e-3, rng=123)
    assert a == b
    s = gaussian_polytope_probability(G, h, mu, cov, accuracy=5e-3, rng=123, sequence="sobol")
    assert abs(s.probability - a.probability) <= s.error + a.error
    gen = np.random.default_rng(5)
    c = gaussian_polytope_probability(G, h, mu, cov, accuracy=5e-3, rng=gen)
    assert abs(c.probability - a.probability) <= c.error + a.error


def test_result_bounds_properties():
    r = PolytopeProbability(0.9995, 0.001, 10)
    assert r.lower == pytest.approx(0.9985) and r.upper == 1.0
    r = PolytopeProbability(np.array([0.0005, 0.5]), np.array([0.001, 0.01]), 10)
    np.testing.assert_allclose(r.lower, [0.0, 0.49])
    np.testing.assert_allclose(r.upper, [0.0015, 0.51])


def _fd_problem():
    rng = np.random.default_rng(3)
    d, L = 6, 12
    G = rng.standard_normal((L, d))
    C = rng.standard_normal((d, d - 2))
    cov = C @ C.T / 2
    h = rng.uniform(1.0, 3.0, L)
    mu = 0.2 * rng.standard_normal(d)
    return G, h, mu, cov


def test_fixed_points_deterministic_smooth_and_gradient():
    G, h, mu, cov = _fd_problem()
    integ = GaussianPolytopeIntegrator(G, cov, h=h, rng=0)
    F = integ.fixed_points(2048, rng=1, mean=mu)
    assert F.n_points == 2560  # 10 randomisations x 256 (a power of two)
    p0 = F(mu)
    assert F(mu) == p0  # deterministic
    res, grad = F.value_and_grad(mu)
    assert res.probability == p0.probability
    eps = 1e-6
    fd = np.array([(F(mu + eps * e).probability - F(mu - eps * e).probability) / (2 * eps) for e in np.eye(6)])
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-9)
    # smooth: a tiny step changes the estimate by about grad . step
    step = 1e-4 * np.random.default_rng(0).standard_normal(6)
    assert abs(F(mu + step).probability - p0.probability - grad @ step) <= 1e-6
    # gradient w.r.t. h
    _, gh = F.value_and_grad(mu, wrt="h")
    fdh = np.array([(F(mu, h + eps * e).probability - F(mu, h - eps * e).probability) / (2 * eps)
                    for e in np.eye(12)])
    np.testing.assert_allclose(gh, fdh, rtol=1e-5, atol=1e-9)
    # the fixed-points estimate is a valid estimate
    ref = integ.probability(mu, accuracy=2e-3)
    assert abs(p0.probability - ref.probability) <= p0.error + ref.error
    # batched gradient equals one-by-one
    M = mu + 0.1 * np.random.default_rng(1).standard_normal((4, 6))
    rb, gb = F.value_and_grad(M)
    for i in range(4):
        ri, gi = F.value_and_grad(M[i])
        assert rb.probability[i] == pytest.approx(ri.probability, rel=1e-12, abs=1e-15)
        np.testing.assert_allclose(gb[i], gi, rtol=1e-10, atol=1e-14)


def test_fixed_points_closed_form_gradient():
    # one variable after reduction: the estimate is exact, and so is the gradient
    G = np.array([[1.0, 1.0], [-1.0, -1.0]])
    cov = np.eye(2)
    F = GaussianPolytopeIntegrator(G, cov, h=[1.0, 1.0]).fixed_points(100)
    mu = np.array([0.2, 0.1])
    res, g = F.value_and_grad(mu)
    s = math.sqrt(2.0)
    assert res.probability == pytest.approx(stats.norm.cdf((1 - 0.3) / s) - stats.norm.cdf((-1 - 0.3) / s), rel=1e-12)
    dg = -(stats.norm.pdf((1 - 0.3) / s) - stats.norm.pdf((-1 - 0.3) / s)) / s
    np.testing.assert_allclose(g, [dg, dg], rtol=1e-10)


# ----------------------------------------------------------------------------------------
# honesty of the error estimate
# ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("sequence", ["lattice", "sobol"])
def test_error_estimate_is_honest_over_seeds(sequence):
    """Equicorrelated (rho = 1/2) orthant in R^5: P = 1/(d + 1) exactly."""
    d = 5
    cov = 0.5 * (np.eye(d) + np.ones((d, d)))
    # one integrator: the Sobol' engines are reused, with fresh digital shifts per call
    integ = GaussianPolytopeIntegrator(np.eye(d), cov, h=np.zeros(d), sequence=sequence)
    misses, estimates = 0, set()
    for seed in range(30):
        res = integ.probability(accuracy=1e-3, rng=seed)
        assert res.error <= 1e-3
        misses += abs(res.probability - 1.0 / (d + 1)) > res.error
        estimates.add(res.probability)
    assert misses <= 3
    assert len(estimates) == 30  # independent randomisations in every call


def test_max_points_reports_achieved_error_and_warns():
    G, h, mu, cov = halfspaces40()
    with pytest.warns(AccuracyWarning):
        res = gaussian_polytope_probability(G, h, mu, cov, accuracy=1e-6, rng=0, max_points=5120)
    assert res.n_points <= 5120 and res.error > 1e-6


# ----------------------------------------------------------------------------------------
# lattice construction
# ----------------------------------------------------------------------------------------


def test_lattice_table_matches_cbc_construction():
    cbc = genz.EmbeddedLatticeCBC()
    np.testing.assert_array_equal(cbc.extend(3), lattice_generating_vector(3))


def test_fast_cbc_matches_brute_force_small():
    M, m0 = 8, 3
    cbc = genz.EmbeddedLatticeCBC(log2_n=M, log2_min=m0)
    z = cbc.extend(3)
    w = genz.EmbeddedLatticeCBC.weight

    def P2(zs, m):
        N = 1 << m
        k = np.arange(N)
        prod = np.ones(N)
        for j, zj in enumerate(zs, 1):
            prod *= 1 + w(j) * genz.korobov_kernel(((k * zj) % N) / N)
        return prod.mean() - 1

    cands = np.arange(1, 1 << M, 2)
    for j in (2, 3):
        Ps = np.array([[P2(list(z[: j - 1]) + [c], m) for c in cands] for m in range(m0, M + 1)])
        crit = (Ps / Ps.min(axis=1, keepdims=True)).max(axis=0)
        assert crit[(z[j - 1] - 1) // 2] == pytest.approx(crit.min(), rel=1e-12)


# ----------------------------------------------------------------------------------------
# validation
# ----------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "kwargs, exc, name",
    [
        (dict(G=np.ones(3)), ValueError, "G"),
        (dict(G=[[1.0, np.nan]]), ValueError, "G"),
        (dict(G=[["a", "b"]]), TypeError, "G"),
        (dict(h=[1.0, 2.0, 3.0]), ValueError, "h"),
        (dict(h=[np.nan, 1.0]), ValueError, "h"),
        (dict(mean=[0.0, 0.0, 0.0]), ValueError, "mean"),
        (dict(mean=[np.inf, 0.0]), ValueError, "mean"),
        (dict(cov=np.eye(3)), ValueError, "cov"),
        (dict(cov=[[1.0, 0.5], [0.0, 1.0]]), ValueError, "cov"),
        (dict(cov=[[1.0, 2.0], [2.0, 1.0]]), ValueError, "cov: expected a positive semidefinite.*eigenvalue -1"),
        (dict(cov=[[1.0, np.nan], [np.nan, 1.0]]), ValueError, "cov"),
        (dict(accuracy=0.0), ValueError, "accuracy"),
        (dict(accuracy=1.5), ValueError, "accuracy"),
        (dict(accuracy="0.1"), TypeError, "accuracy"),
        (dict(rng="seed"), TypeError, "rng"),
        (dict(n_randomizations=1), ValueError, "n_randomizations"),
        (dict(sequence="halton"), ValueError, "sequence"),
        (dict(min_points=0), ValueError, "min_points"),
        (dict(max_points=100, min_points=10**4), ValueError, "max_points"),
    ],
)
def test_bad_input_raises_naming_argument(kwargs, exc, name):
    args = dict(G=[[1.0, 0.0], [0.0, 1.0]], h=[1.0, 1.0], mean=[0.0, 0.0], cov=np.eye(2))
    args.update(kwargs)
    G, h, mean, cov = (args.pop(k) for k in ("G", "h", "mean", "cov"))
    with pytest.raises(exc, match=name):
        gaussian_polytope_probability(G, h, mean, cov, **args)


def test_integrator_validation():
    integ = GaussianPolytopeIntegrator(np.eye(2), np.eye(2))
    with pytest.raises(ValueError, match="h"):
        integ.probability(np.zeros(2))
    with pytest.raises(ValueError, match="reorder"):
        GaussianPolytopeIntegrator(np.eye(2), np.eye(2), reorder="sometimes")
    with pytest.raises(ValueError, match="wrt"):
        integ.fixed_points(64, h=np.ones(2)).value_and_grad(np.zeros(2), wrt="cov")
    with pytest.raises(TypeError, match="n_points"):
        integ.fixed_points(64.0)


def test_fixed_reordering_option():
    G, h, mu, cov = halfspaces40()
    a = GaussianPolytopeIntegrator(G, cov, h=h, rng=0, reorder="fixed").probability(accuracy=2e-3)
    b = GaussianPolytopeIntegrator(G, cov, h=h, rng=0).probability(accuracy=2e-3)
    assert abs(a.probability - b.probability) <= a.error + b.error


def test_reported_error_covers_the_truth_in_99_percent_of_runs():
    """Issue 12 item 9: |estimate - truth| <= error in >= 99 % of runs.

    A correlated 2-D box (a one-dimensional integral after the reduction, where randomly
    shifted lattice errors are far from normal); truth by adaptive quadrature of
    ∫ φ(x1) [Φ((u2 - ρ x1)/s) - Φ((l2 - ρ x1)/s)] dx1. Binomial margin: with coverage exactly
    99 %, 600 runs miss 12 times or more with probability 0.0195, so ``misses <= 11`` accepts
    any coverage >= 99 % except with that probability (main missed 17 times: 97.2 %)."""
    from scipy import special

    rho = 0.6
    s = math.sqrt(1 - rho**2)
    lo, up = np.array([-0.8, -1.2]), np.array([1.0, 0.5])

    def f(x):
        return math.exp(-0.5 * x * x) / math.sqrt(2 * math.pi) * (
            special.ndtr((up[1] - rho * x) / s) - special.ndtr((lo[1] - rho * x) / s))

    truth = integrate.quad(f, lo[0], up[0], epsabs=1e-14, epsrel=1e-13)[0]
    G = np.vstack([np.eye(2), -np.eye(2)])
    h = np.concatenate([up, -lo])
    cov = np.array([[1.0, rho], [rho, 1.0]])
    misses = 0
    for seed in range(600):
        r = gaussian_polytope_probability(G, h, np.zeros(2), cov, accuracy=1e-3, rng=seed)
        assert r.error <= 1e-3
        misses += abs(r.probability - truth) > r.error
    assert misses <= 11, misses
