"""Forward stochastic reachability (§3.4) against Monte Carlo, on the CWH model closed with an
LQR gain (SReachTools' cwhSReachFwd example and SReachFwdTest)."""

import numpy as np
import pytest
import scipy.linalg

from safety_filters.reach import sreach_fwd
from sreach_gym.models import (Exponential, Gaussian, LinearSystem, Polytope, TargetTube,
                               problems, simulate)

N_MC = 100_000


@pytest.fixture(scope="module")
def cwh_closed_loop():
    p = problems.cwh()
    A, B = p.system.state_matrix(), p.system.input_matrix()
    Q, R = 0.01 * np.eye(4), np.eye(2)
    S = scipy.linalg.solve_discrete_are(A, B, Q, R)
    K = np.linalg.solve(R + B.T @ S @ B, B.T @ S @ A)
    # SReachTools' tests hard-code dlqr's gain
    assert np.allclose(K, [[0.0779, -0.0062, 6.8297, 0.0680], [0.0062, 0.0771, -0.0657, 6.8007]], atol=1e-3)
    return LinearSystem(A - B @ K, disturbance=p.system.disturbance)


def _mc_margin(p_mc):
    return 3 * np.sqrt(max(p_mc * (1 - p_mc), 1e-4) / N_MC)


@pytest.mark.parametrize("random_x0", [False, True])
def test_state_prob_matches_monte_carlo(cwh_closed_loop, random_x0):
    sys = cwh_closed_loop
    mean0 = np.array([-10.0, 10.0, 0.0, 0.0])
    x0 = Gaussian(mean0, 0.1 * np.eye(4)) if random_x0 else mean0
    k = 23
    target = Polytope.box(-0.05 * np.ones(4), 0.05 * np.ones(4))
    p, rv = sreach_fwd("state-prob", sys, x0, k, target, accuracy=1e-3, rng=0)
    sim = simulate(sys, x0, k, n_samples=N_MC, rng=1)
    xk = sim.states[:, -1]
    p_mc = float(np.mean(target.contains(xk)))
    assert abs(p.probability - p_mc) <= p.error + _mc_margin(p_mc)
    assert p.lower <= p_mc + _mc_margin(p_mc)
    # SReachTools' published values (cwhSReachFwd cases A and B): 0.86 / 0.71
    assert abs(p.probability - (0.71 if random_x0 else 0.86)) < 0.02
    # state-stoch agrees with the simulator's moments
    stoch = sreach_fwd("state-stoch", sys, x0, k)
    assert isinstance(stoch, Gaussian)
    assert np.allclose(stoch.mean, rv.mean) and np.allclose(stoch.cov, rv.cov)
    assert np.max(np.abs(xk.mean(0) - stoch.mean)) <= 5 * np.sqrt(np.max(np.diag(stoch.cov)) / N_MC)
    if not random_x0:
        assert np.allclose(stoch.mean, [-0.0056, 0.0229, -0.0001, 0.0003], atol=2e-4)


@pytest.mark.parametrize("random_x0", [False, True])
def test_concat_prob_matches_monte_carlo(cwh_closed_loop, random_x0):
    sys = cwh_closed_loop
    mean0 = np.array([0.0, -1.0, 0.0, 0.0])
    x0 = Gaussian(mean0, 1e-3 * np.eye(4)) if random_x0 else mean0
    k = 10
    cone = Polytope(np.array([[1, 1, 0, 0], [-1, 1, 0, 0], [0, -1, 0, 0], [0, 0, 1, 0], [0, 0, -1, 0], [0, 0, 0, 1], [0, 0, 0, -1]], float),
                    np.array([0, 0, 10, 0.5, 0.5, 0.5, 0.5]))
    tube = TargetTube.reach_avoid(cone, Polytope.box(-0.05 * np.ones(4), 0.05 * np.ones(4)), k)
    p, rv = sreach_fwd("concat-prob", sys, x0, k, tube, accuracy=1e-3, rng=2)
    sim = simulate(sys, x0, k, n_samples=N_MC, rng=3, tube=tube)
    p_mc = sim.probability
    assert abs(p.probability - p_mc) <= p.error + _mc_margin(p_mc)
    # published: 0.31 (deterministic x0), 0.07 (random x0)
    assert abs(p.probability - (0.07 if random_x0 else 0.31)) < 0.02
    assert rv.dim == 4 * (k + 1)
    cs = sreach_fwd("concat-stoch", sys, x0, k)
    assert np.allclose(cs.mean, rv.mean, atol=1e-8) and np.allclose(cs.cov, rv.cov, atol=1e-8)


def test_controlled_system_with_known_inputs():
    p = problems.double_integrator()
    U = np.array([0.5, -0.2, 0.0, 0.1, -0.3])
    x0 = np.array([0.3, -0.2])
    prob, rv = sreach_fwd("concat-prob", p.system, x0, 5, p.tube, inputs=U, rng=0)
    sim = simulate(p.system, x0, 5, U, n_samples=N_MC, rng=4, tube=p.tube)
    assert abs(prob.probability - sim.probability) <= prob.error + _mc_margin(sim.probability)
    with pytest.raises(ValueError, match="inputs"):
        sreach_fwd("state-stoch", p.system, x0, 3)


def test_non_gaussian_monte_carlo_and_characteristic_function():
    # exponential noise on a 2-D double integrator (Prop. 8 style)
    T = 0.2
    A = np.array([[1, T], [0, 1]])
    sys = LinearSystem(A, disturbance=Exponential(np.array([2.0, 4.0])))
    x0 = np.array([0.0, 0.1])
    target = Polytope.box([0.0, 0.0], [0.8, 1.0])
    k = 3
    sim = simulate(sys, x0, k, n_samples=N_MC, rng=5)
    p_mc = float(np.mean(target.contains(sim.states[:, -1])))
    p_hoef, rv = sreach_fwd("state-prob", sys, x0, k, target, accuracy=1e-2, rng=6)
    assert p_hoef.method == "monte-carlo"
    assert abs(p_hoef.probability - p_mc) <= p_hoef.error + _mc_margin(p_mc)
    p_cf, _ = sreach_fwd("state-prob", sys, x0, k, target, method="char-fn", accuracy=1e-3)
    assert p_cf.method == "char-fn"
    assert abs(p_cf.probability - p_mc) <= max(p_cf.error, 1e-3) + _mc_margin(p_mc)
    # the marginal of one coordinate (unbounded in the other)
    half = Polytope(np.array([[1.0, 0.0], [-1.0, 0.0]]), np.array([0.5, 0.0]))
    p_half, _ = sreach_fwd("state-prob", sys, x0, k, half, method="char-fn", accuracy=1e-3)
    p_half_mc = float(np.mean(half.contains(sim.states[:, -1])))
    assert abs(p_half.probability - p_half_mc) <= max(p_half.error, 1e-3) + _mc_margin(p_half_mc)


def test_bad_input(cwh_closed_loop):
    sys = cwh_closed_loop
    x0 = np.zeros(4)
    box = Polytope.box(-np.ones(4), np.ones(4))
    with pytest.raises(ValueError, match="mode"):
        sreach_fwd("statestoch", sys, x0, 3)
    with pytest.raises(ValueError, match="x0"):
        sreach_fwd("state-stoch", sys, np.zeros(3), 3)
    with pytest.raises(ValueError, match="k"):
        sreach_fwd("state-stoch", sys, x0, -10)
    with pytest.raises(TypeError, match="target"):
        sreach_fwd("state-prob", sys, x0, 3, "box")
    with pytest.raises(ValueError, match="target"):
        sreach_fwd("state-prob", sys, x0, 3, Polytope.box(-np.ones(2), np.ones(2)))
    with pytest.raises(ValueError, match="target"):
        sreach_fwd("concat-prob", sys, x0, 5, TargetTube.viability(box, 3))
    with pytest.raises(ValueError, match="accuracy"):
        sreach_fwd("state-prob", sys, x0, 3, box, accuracy=2.0)
    with pytest.raises(ValueError, match="system"):
        sreach_fwd("state-stoch", LinearSystem(np.eye(4)), x0, 3)
    # k = 0 with a deterministic x0: exact indicator
    p, _ = sreach_fwd("state-prob", sys, x0, 0, box)
    assert p.probability == 1.0 and p.error == 0.0
