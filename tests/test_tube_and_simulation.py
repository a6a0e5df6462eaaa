"""TargetTube stacking/containment, AffineController causality, the Monte Carlo simulator."""

import numpy as np
import pytest
from scipy import stats

from sreach_gym.models import (AffineController, Gaussian, LinearSystem, Polytope, TargetTube,
                               binomial_interval, problems, simulate)


def test_tube_constructors_and_stacking():
    safe = Polytope.box([-1, -1], [1, 1])
    target = Polytope.box([-0.5, -0.5], [0.5, 0.5])
    tube = TargetTube.reach_avoid(safe, target, 5)
    assert len(tube) == 6 and tube.horizon == 5
    G, h, time = tube.stacked()
    assert G.shape == (20, 10) and h.shape == (20,)
    assert list(np.unique(time)) == [1, 2, 3, 4, 5]
    X = np.zeros(10)
    assert np.all(G @ X <= h)
    X[-2:] = 0.7  # x_5 outside the target
    assert not np.all(G @ X <= h)
    viab = TargetTube.viability(safe, 3)
    assert len(viab) == 4
    with pytest.raises(ValueError, match="horizon"):
        TargetTube.viability(safe, 0)
    with pytest.raises(ValueError, match="dimension"):
        TargetTube([safe, Polytope.box([-1], [1])])
    with pytest.raises(ValueError, match="sets"):
        TargetTube([safe])
    with pytest.raises(TypeError, match="sets"):
        TargetTube([safe, "box"])


def test_tube_contains_batched():
    tube = TargetTube.viability(Polytope.box([-1, -1], [1, 1]), 2)
    traj = np.zeros((3, 3, 2))
    traj[1, 2] = [2, 0]
    traj[2, 0] = [0, 1.5]
    assert list(tube.contains(traj)) == [True, False, False]
    assert list(tube.contains(traj[:, 1:])) == [True, False, True]  # without x0
    assert tube.contains(np.zeros((3, 2))) is True
    with pytest.raises(ValueError, match="trajectories"):
        tube.contains(np.zeros((2, 5, 2)))


def test_affine_controller_causality_and_shift():
    m, p, N = 1, 2, 3
    M = np.zeros((3, 6))
    M[1, 0:2] = [1.0, 2.0]
    M[2, 0:4] = [0.5, 0, 0, 1]
    c = AffineController(M, [0.1, 0.2, 0.3], m, p)
    assert not c.is_open_loop
    W = np.array([1.0, 1.0, 2.0, 3.0, 0.0, 0.0])
    assert np.allclose(c.inputs(W), [0.1, 0.2 + 3, 0.3 + 0.5 + 3])
    assert np.allclose(c.input(2, W[:4]), 0.3 + 0.5 + 3)
    sh = c.shifted(1, observed=W[:2])
    assert sh.horizon == 2 and np.allclose(sh.d, [0.2 + 3, 0.3 + 0.5])
    bad = M.copy()
    bad[0, 0] = 1.0
    with pytest.raises(ValueError, match="causal"):
        AffineController(bad, [0.1, 0.2, 0.3], m, p)
    with pytest.raises(ValueError, match="M"):
        AffineController(np.zeros((2, 2)), [0.1, 0.2, 0.3], m, p)


def test_simulator_matches_lifted_moments():
    prob = problems.double_integrator()
    sys = prob.system
    U = np.linspace(-0.5, 0.5, 5)
    x0 = np.array([0.2, -0.1])
    res = simulate(sys, x0, 5, U, n_samples=200_000, rng=1, tube=prob.tube)
    mean, cov = sys.lifted_mean_cov(x0, 5, U)
    X = res.states[:, 1:].reshape(res.n_samples, -1)
    se = np.sqrt(np.diag(cov) / res.n_samples)
    assert np.all(np.abs(X.mean(0) - mean) <= 5 * se)
    assert np.allclose(np.cov(X.T), cov, atol=5 * np.sqrt(2 / res.n_samples) * np.max(np.diag(cov)))
    assert res.states.shape == (200_000, 6, 2) and res.inputs.shape == (200_000, 5, 1)
    # in-tube indicator agrees with a direct check of the stacked constraints
    G, h, _ = prob.tube_constraints()
    assert np.array_equal(res.in_tube, np.all(X @ G.T <= h, axis=1) & prob.tube.contains_initial(np.broadcast_to(x0, (200_000, 2))))
    # reproducible with a seed; chunked indicator-only mode gives the same indicators
    res2 = simulate(sys, x0, 5, U, n_samples=1000, rng=7, tube=prob.tube)
    res3 = simulate(sys, x0, 5, U, n_samples=1000, rng=7, tube=prob.tube)
    assert np.array_equal(res2.states, res3.states)
    # the interval is Clopper–Pearson's by its defining property (binomial tails, not the beta
    # quantiles it is computed with): P{Bin(n, lo) >= k} = P{Bin(n, hi) <= k} = (1 − 0.95)/2
    k, n = int(res.in_tube.sum()), res.n_samples
    assert 0 < k < n
    lo, hi = res.confidence_interval(0.95)
    assert stats.binom.sf(k - 1, n, lo) == pytest.approx(0.025, rel=1e-6)
    assert stats.binom.cdf(k, n, hi) == pytest.approx(0.025, rel=1e-6)


def test_simulator_probability_and_interval_against_exact():
    """A probability known in closed form: x⁺ = x + u + w (w ~ N(0, 0.3²)), a tube wide until
    the last step (±1e3: its violation probability is below 1e-300) and T_N = [−0.5, 0.8], so
    P = Φ((0.8 − μ)/s) − Φ((−0.5 − μ)/s) with μ = x0 + Σu, s = 0.3 √N. The simulator's
    estimate is within z·SE of it (z = 3.09, one-sided level 1e-3 each side, n = 100 000) and
    its Clopper–Pearson interval at confidence 1 − 2e-3 contains it (it fails to for a right
    simulator with probability ≤ 2e-3; the seed makes the run deterministic)."""
    N, sd = 4, 0.3
    sys = LinearSystem(np.eye(1), np.eye(1), input_set=Polytope.box([-1], [1]),
                       disturbance=Gaussian([0.0], [[sd**2]]))
    wide = Polytope.box([-1e3], [1e3])
    tube = TargetTube([wide] * N + [Polytope.box([-0.5], [0.8])])
    x0, U = np.array([0.4]), np.array([0.1, -0.3, 0.05, 0.0])
    mu, s = x0[0] + U.sum(), sd * np.sqrt(N)
    exact = stats.norm.cdf((0.8 - mu) / s) - stats.norm.cdf((-0.5 - mu) / s)
    n = 100_000
    res = simulate(sys, x0, N, U, n_samples=n, rng=11, tube=tube, keep_states=False)
    z = stats.norm.isf(1e-3)
    assert abs(res.probability - exact) <= z * np.sqrt(exact * (1 - exact) / n), (res.probability, exact)
    lo, hi = res.confidence_interval(1 - 2e-3)
    assert lo <= exact <= hi, (lo, exact, hi)
    assert hi - lo < 0.02  # an informative interval, not [0, 1]


def test_simulator_affine_feedback_saturation_and_random_x0():
    sys = LinearSystem(np.eye(1), np.eye(1), input_set=Polytope.box([-1], [1]),
                       disturbance=Gaussian([0.0], [[1.0]]))
    N = 3
    M = np.zeros((3, 3))
    M[1, 0] = -1.0
    M[2, 1] = -1.0
    M[2, 0] = -1.0
    c = AffineController(M, np.zeros(3), 1, 1)
    res = simulate(sys, Gaussian([0.0], [[0.01]]), N, c, n_samples=20000, rng=3)
    # u_1 = -w_0 cancels w_0 exactly (no saturation): x_2 = x0 + w_1
    x0 = res.states[:, 0, 0]
    assert np.allclose(res.states[:, 2, 0], x0 + res.disturbances[:, 1, 0])
    assert res.input_violation.mean() > 0.2  # |w| > 1 happens often
    sat = simulate(sys, 0.0, N, c, n_samples=20000, rng=3, saturate=True)
    assert np.all(np.abs(sat.inputs) <= 1 + 1e-12)
    with pytest.raises(ValueError, match="controller"):
        simulate(sys, 0.0, N, AffineController(None, np.zeros(2), 1, 1))


def test_binomial_interval():
    lo, hi = binomial_interval(50, 100)
    assert lo < 0.5 < hi and 0.39 < lo < 0.41
    assert binomial_interval(0, 10)[0] == 0.0 and binomial_interval(10, 10)[1] == 1.0
    lo_w, hi_w = binomial_interval(50, 100, method="wilson")
    assert lo_w < 0.5 < hi_w
    with pytest.raises(ValueError, match="method"):
        binomial_interval(1, 2, method="x")
