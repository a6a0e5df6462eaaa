"""genzps-open, particle-open and voronoi-open (§5.6.1, §5.6.3): approximations within their
stated error of a Monte Carlo estimate of their own controller; option checking.

Approximations are not certificates: each is tested two-sided against Monte Carlo of its own
controller, |estimate − MC| ≤ error + z·SE (z = Z_LEVEL = 3.09, one-sided level 1e-3 per
side; MC_SAMPLES = 100 000; for Gaussian disturbances the independent simulator of
tests/soundness.py — X = Ā x0 + H U + E W from the disturbance's own covariance — else the
shared simulator). Tests marked ``certificate`` also put chance-open's certificate on the same
problem against two independent references: the Boole bound of its plan (two-sided, PWA
slack) and the Genz integral of its plan's exact probability (Boole ≤ exact), and genzps-open
(which starts from that plan) against that integral.
"""

from __future__ import annotations

import numpy as np
import pytest

from sreach_gym.models import (
    Exponential,
    Gaussian,
    LinearSystem,
    Polytope,
    ReachProblem,
    TargetTube,
    Uniform,
    problems,
)
from safety_filters.reach import PointResult, Status, sreach_point
from safety_filters.reach.genz import gaussian_polytope_probability
from safety_filters.reach.particle_open import hoeffding_one_sided_samples
from soundness import (Z_LEVEL, assert_boole_certificate, assert_close_to_reference, independent_boole,
                       independent_mc, mc_se)

CWH_X0 = np.array([-0.75, -0.75, 0.0, 0.0])
MC_SAMPLES = 100_000


def _mc_agrees(res: PointResult, seed: int) -> float:
    """|estimate − MC| ≤ stated error + z·SE, and the conservative value is not above MC + z·SE
    (module docstring); returns the MC probability."""
    assert res.success, res.message
    assert not res.is_lower_bound
    assert res.error is not None and res.error >= 0
    prob = res.problem
    if prob.system.is_gaussian:
        ins, viol = independent_mc(prob, res.x0, res.controller, MC_SAMPLES, seed)
        p_mc = float(np.mean(ins))
    else:
        sim = res.validate(MC_SAMPLES, rng=seed)
        p_mc, viol = sim.probability, sim.input_violation
    sigma = mc_se(p_mc, MC_SAMPLES)
    assert abs(res.probability - p_mc) <= res.error + Z_LEVEL * sigma, (
        res.method, res.probability, res.error, p_mc, sigma)
    assert res.extra["conservative"] <= p_mc + Z_LEVEL * sigma
    assert not np.any(viol)
    return p_mc


def _chance_open_references(prob, x0, seed):
    """chance-open's certificate from x0 (and its ``boole_exact``) against the independent
    Boole bound of its plan (two-sided, PWA slack) and the Genz integral of its plan's exact
    tube probability (a second method: Boole's bound ≤ the exact probability ≤ integral + its
    error); returns (result, integral)."""
    co = sreach_point(prob, x0, "chance-open")
    assert co.is_lower_bound and co.success, co.message
    ref = independent_boole(prob, x0, co.controller, pwa_accuracy=1e-3)
    assert_boole_certificate(co.probability, ref, f"chance-open ({prob.name})")
    assert_close_to_reference(co.extra["boole_exact"], ref.exact, 1e-10 + 1e-6 * ref.risk, "boole_exact")
    mean, cov = prob.open_loop_mean_cov(x0, co.controller.d)
    G, h, _ = prob.tube_constraints()
    exact = gaussian_polytope_probability(G, h, mean, cov, accuracy=1e-3, rng=seed)
    assert ref.exact <= exact.probability + exact.error + 1e-9, (ref.exact, exact)
    return co, exact


def _random_problem(seed: int, disturbance: str = "gaussian") -> ReachProblem:
    """A small random LTI system with a box input, a random viability tube and noise."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(2, 4))
    m = int(rng.integers(1, 3))
    N = int(rng.integers(2, 5))
    A = np.eye(n) + 0.25 * rng.standard_normal((n, n))
    A /= max(1.0, np.max(np.abs(np.linalg.eigvals(A))) / 1.05)
    B = 0.5 * rng.standard_normal((n, m))
    u_max = float(rng.uniform(0.3, 1.0))
    scale = float(rng.uniform(0.15, 0.3))
    if disturbance == "gaussian":
        L = scale * rng.standard_normal((n, n)) / np.sqrt(n)
        dist = Gaussian(np.zeros(n), L @ L.T + scale**2 * 0.3 * np.eye(n))
    elif disturbance == "uniform":
        dist = Uniform(-scale * np.sqrt(3) * np.ones(n), scale * np.sqrt(3) * np.ones(n))
    else:  # centred exponential
        rate = np.full(n, 1.0 / scale)
        dist = Exponential(rate, loc=-scale * np.ones(n))
    system = LinearSystem(A, B, input_set=Polytope.box(-u_max * np.ones(m), u_max * np.ones(m)),
                          disturbance=dist)
    half = rng.uniform(0.6, 1.2, size=n)
    safe = Polytope.box(-half, half)
    return ReachProblem(system, TargetTube.viability(safe, N), name=f"random-{seed}")


def _random_x0(problem: ReachProblem, seed: int) -> np.ndarray:
    lo, hi = problem.tube[0].bounding_box()
    return np.random.default_rng(seed + 1000).uniform(0.5 * lo, 0.5 * hi)


# --------------------------------------------------------------------------------------------
# CWH (SReachTools' cwhSReachPoint example)
# --------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def cwh():
    return problems.cwh()


@pytest.mark.certificate
def test_cwh_genzps_matches_monte_carlo_and_beats_chance_open(cwh):
    """CWH genzps-open (cwhSReachPoint.m): its estimate against MC of its controller (two-sided,
    module docstring) and SReachTools' published MC 0.87 (within its rounding 0.005 + z·SE);
    chance-open's certificate against its plan's independent Boole bound and Genz integral,
    and genzps-open (started from that plan) not below that integral beyond the errors."""
    res = sreach_point(cwh, CWH_X0, "genzps-open", rng=0)
    assert res.status == Status.OPTIMAL
    p_mc = _mc_agrees(res, seed=1)
    assert_close_to_reference(p_mc, 0.87, 0.005 + Z_LEVEL * mc_se(p_mc, MC_SAMPLES), "genzps MC vs published 0.87")
    assert res.extra["evaluations"] >= 1 and res.extra["iterations"] >= 0
    assert res.extra["conservative"] == pytest.approx(max(res.probability - res.error, 0.0))
    assert 0.8 < res.probability < 0.95  # SReachTools: 0.85 (MC 0.87)
    co, exact = _chance_open_references(cwh, CWH_X0, seed=2)
    assert co.probability <= res.probability + res.error + exact.error
    assert res.probability + res.error >= exact.probability - exact.error - 1e-9
    assert res.extra["init"] == "chance-open"


def test_genzps_thresh_and_l1_start(cwh):
    # thresh caps the objective: the chance-open start (≈ 0.87) already reaches 0.5
    r = sreach_point(cwh, CWH_X0, "genzps-open", thresh=0.5, rng=1)
    assert r.success and r.probability >= 0.5 - 5e-2
    # SReachTools' L1-slack start (P ≈ 0.06 there) climbs to the same optimum
    r = sreach_point(cwh, CWH_X0, "genzps-open", init="l1-slack", rng=1)
    assert r.extra["init"] == "l1-slack" and r.extra["initial_estimate"] < 0.5
    assert r.probability > 0.8


def test_cwh_particle_matches_monte_carlo(cwh):
    res = sreach_point(cwh, CWH_X0, "particle-open", n_particles=50, rng=2)
    assert res.status == Status.OPTIMAL
    _mc_agrees(res, seed=3)
    # the computed big-M is sufficient and the scenario value is what SReachTools reports
    assert res.extra["big_m_sufficient"]
    assert 0 <= res.extra["scenario_value"] <= res.extra["in_sample"] <= 1
    # a fixed (SReachTools-style) big-M still runs and says whether it was sufficient
    fixed = sreach_point(cwh, CWH_X0, "particle-open", n_particles=30, big_m=100.0, rng=2)
    assert fixed.success and fixed.extra["big_m_sufficient"] == (100.0 >= fixed.extra["big_m_max"])


def test_cwh_voronoi_matches_monte_carlo(cwh):
    # SReachTools' defaults (β = 1e-4, ε = 1e-2) give 46 052 samples; the test uses ε = 2e-2
    # (11 513 samples) to stay fast on a loaded machine — the benchmark runs the defaults.
    assert hoeffding_one_sided_samples(1e-2, 1e-4) == 46052
    res = sreach_point(cwh, CWH_X0, "voronoi-open", max_overapprox_err=2e-2, rng=4)
    assert res.status == Status.OPTIMAL
    assert res.extra["n_particles"] == 11513 and res.extra["n_kmeans"] == 30
    assert res.extra["cell_sizes"].sum() == 11513
    assert res.error <= 2e-2 + 1e-12
    mc = _mc_agrees(res, seed=5)
    assert res.lower == pytest.approx(res.extra["conservative"])
    assert res.extra["undersampled_value"] <= res.extra["in_sample"] + 1e-12
    assert abs(mc - 0.85) < 0.05  # SReachTools: 0.84 (MC 0.85)


# --------------------------------------------------------------------------------------------
# random problems
# --------------------------------------------------------------------------------------------
RANDOM_SEEDS = [11, 12, 13, 14, 15, 16]


@pytest.mark.certificate
@pytest.mark.parametrize("seed", RANDOM_SEEDS)
def test_random_problems_all_three_within_error(seed):
    """genzps, particle and voronoi on a random problem, each against MC of its controller
    (two-sided with its error); chance-open's certificate against its plan's independent
    Boole bound and Genz integral (module docstring); genzps-open, started from that plan,
    not below the integral beyond the errors, nor below the sampling methods beyond theirs."""
    prob = _random_problem(seed)
    x0 = _random_x0(prob, seed)
    g = sreach_point(prob, x0, "genzps-open", accuracy=1e-2, rng=seed)
    _mc_agrees(g, seed=seed + 1)
    co, exact = _chance_open_references(prob, x0, seed)
    assert co.probability <= g.probability + g.error + exact.error
    if g.extra["init"] == "chance-open":
        assert g.probability + g.error >= exact.probability - exact.error - 1e-9
    p = sreach_point(prob, x0, "particle-open", n_particles=40, rng=seed, eval_samples=10_000)
    _mc_agrees(p, seed=seed + 2)
    v = sreach_point(prob, x0, "voronoi-open", max_overapprox_err=3e-2, n_kmeans=15, rng=seed)
    _mc_agrees(v, seed=seed + 3)
    # genzps optimises the joint probability: not below the sampling methods beyond errors
    mc_g = g.validate(20_000, rng=seed + 4).probability
    assert mc_g >= p.probability - p.error - 0.03
    assert mc_g >= v.probability - v.error - 0.03


@pytest.mark.parametrize("kind", ["uniform", "exponential"])
def test_non_gaussian_disturbance_particle_and_voronoi(kind):
    prob = _random_problem(21, disturbance=kind)
    assert not prob.system.is_gaussian
    x0 = _random_x0(prob, 21)
    p = sreach_point(prob, x0, "particle-open", n_particles=40, rng=7, eval_samples=10_000)
    _mc_agrees(p, seed=8)
    v = sreach_point(prob, x0, "voronoi-open", max_overapprox_err=3e-2, n_kmeans=15, rng=9)
    _mc_agrees(v, seed=10)
    with pytest.raises(ValueError, match="Gaussian"):
        sreach_point(prob, x0, "genzps-open")


def test_non_box_input_set():
    """A diamond input set: SLSQP's general linear constraints, vertex-based big-M; each
    approximation against MC of its controller (two-sided with its error). (chance-open is
    infeasible from this x0: some tube row needs risk > 0.5.)"""
    A = np.array([[1.0, 0.1], [0.0, 1.0]])
    B = np.array([[0.005, 0.0], [0.1, 0.1]])
    diamond = Polytope(np.array([[1.0, 1], [1, -1], [-1, 1], [-1, -1]]), np.ones(4))
    system = LinearSystem(A, B, input_set=diamond, disturbance=Gaussian(np.zeros(2), 0.01 * np.eye(2)))
    prob = ReachProblem(system, TargetTube.reach_avoid(
        Polytope.box([-1, -1], [1, 1]), Polytope.box([-0.5, -0.5], [0.5, 0.5]), 5))
    x0 = np.array([0.6, 0.3])
    for method, opts in (("genzps-open", dict(accuracy=1e-2)), ("particle-open", dict(n_particles=40))):
        res = sreach_point(prob, x0, method, rng=3, **opts)
        U = res.controller.d.reshape(-1, 2)
        assert np.all(U @ diamond.A.T <= diamond.b + 1e-9)
        _mc_agrees(res, seed=4)
    assert sreach_point(prob, x0, "chance-open").status == Status.INFEASIBLE


def test_seeded_runs_are_reproducible(cwh):
    a = sreach_point(cwh, CWH_X0, "particle-open", n_particles=20, rng=5)
    b = sreach_point(cwh, CWH_X0, "particle-open", n_particles=20, rng=5)
    np.testing.assert_array_equal(a.controller.d, b.controller.d)
    assert a.probability == b.probability


# --------------------------------------------------------------------------------------------
# options
# --------------------------------------------------------------------------------------------
def test_bad_options_raise_value_errors_naming_them(cwh):
    with pytest.raises(ValueError, match="n_particles"):
        sreach_point(cwh, CWH_X0, "particle-open", n_particles=300, max_particles=200)
    with pytest.raises(ValueError, match="max_overapprox_err"):
        sreach_point(cwh, CWH_X0, "voronoi-open", max_overapprox_err=1e-3)  # 4.6e6 > 1e5
    with pytest.raises(ValueError, match="failure_risk"):
        sreach_point(cwh, CWH_X0, "voronoi-open", failure_risk=1.5)
    with pytest.raises(ValueError, match="big_m"):
        sreach_point(cwh, CWH_X0, "particle-open", big_m=-1.0)
    with pytest.raises(ValueError, match="accuracy"):
        sreach_point(cwh, CWH_X0, "genzps-open", accuracy=0.0)
    with pytest.raises(ValueError, match="thresh"):
        sreach_point(cwh, CWH_X0, "genzps-open", accuracy=0.1, thresh=0.05)
    with pytest.raises(TypeError, match="bogus"):  # unknown options: TypeError, every method
        sreach_point(cwh, CWH_X0, "genzps-open", bogus=1)
    with pytest.raises(ValueError, match="refine"):
        sreach_point(cwh, CWH_X0, "particle-open", refine="sometimes")


def test_outside_initial_set_gives_zero(cwh):
    for method in ("genzps-open", "particle-open", "voronoi-open"):
        r = sreach_point(cwh, np.array([0.5, -0.1, 0.0, 0.0]), method)
        assert r.status == Status.OUTSIDE_INITIAL_SET and r.probability == 0.0


def test_solver_time_limit_gives_a_status_not_an_exception(cwh):
    r = sreach_point(cwh, CWH_X0, "particle-open", n_particles=150, time_limit=1e-3, rng=0)
    assert r.status in (Status.OPTIMAL, Status.NOT_CONVERGED, Status.SOLVER_FAILED)
    if r.status == Status.SOLVER_FAILED:
        assert r.probability == 0.0 and r.controller is None
