"""Reference problems: constants and exact discretisations (DESIGN.md "Reference problems")."""

import math

import numpy as np
import pytest
from scipy.integrate import quad_vec

from sreach_gym.models import Polytope, ReachProblem, TargetTube, problems


def _cwh_closed_form_stm(n, t):
    """Closed-form CWH state-transition matrix for [x, y, z, ẋ, ẏ, ż] (Hill's equations)."""
    c, s = math.cos(n * t), math.sin(n * t)
    return np.array(
        [
            [4 - 3 * c, 0, 0, s / n, 2 * (1 - c) / n, 0],
            [6 * (s - n * t), 1, 0, 2 * (c - 1) / n, (4 * s - 3 * n * t) / n, 0],
            [0, 0, c, 0, 0, s / n],
            [3 * n * s, 0, 0, c, 2 * s, 0],
            [6 * n * (c - 1), 0, 0, -2 * s, 4 * c - 3, 0],
            [0, 0, -n * s, 0, 0, c],
        ]
    )


def test_cwh_equals_exact_discretisation_with_design_constants():
    mu = 6.673e-11 * 5.9472e24 / 1000.0**3
    R = 850 + 6378.1
    omega = math.sqrt(mu / R**3)
    assert abs(mu - 396856.656) < 1e-3  # SReachTools' grav_body
    assert abs(omega - 1.025133924555e-3) < 1e-14
    Ts, mass = 20.0, 300.0
    A6 = _cwh_closed_form_stm(omega, Ts)
    # B = ∫_0^Ts Φ(σ) dσ [0; I/m]  (zero-order hold), by adaptive quadrature
    B6 = quad_vec(lambda s: _cwh_closed_form_stm(omega, s)[:, 3:] / mass, 0.0, Ts, epsrel=1e-13, epsabs=0)[0]
    for dim, idx, inp in ((4, [0, 1, 3, 4], [0, 1]), (6, list(range(6)), [0, 1, 2])):
        prob = problems.cwh(dim=dim)
        A = prob.system.state_matrix()
        B = prob.system.input_matrix()
        A_ref = A6[np.ix_(idx, idx)]
        B_ref = B6[np.ix_(idx, inp)]
        assert np.max(np.abs(A - A_ref)) <= 1e-9 * np.max(np.abs(A_ref))
        assert np.max(np.abs(B - B_ref)) <= 1e-9 * np.max(np.abs(B_ref))


def test_cwh_sets_and_noise():
    p1 = problems.cwh()
    assert p1.horizon == 5 and p1.state_dim == 4 and p1.input_dim == 2
    assert np.allclose(p1.system.disturbance.cov, np.diag([1e-4, 1e-4, 5e-8, 5e-8]))
    lo, hi = p1.system.input_set.bounding_box()
    assert np.allclose(hi, 0.1) and np.allclose(lo, -0.1)
    safe, target = p1.tube[0], p1.tube[5]
    assert safe.contains([-0.75, -0.75, 0, 0])
    assert not safe.contains([0.5, -0.4, 0, 0])  # outside the cone |x| <= -y
    assert not safe.contains([0, -2.1, 0, 0])
    assert not safe.contains([0, -1, 0.6, 0])  # |ẋ| <= 5 u_M = 0.5
    assert target.contains([0.05, -0.05, 0.005, -0.005])
    assert not target.contains([0.05, 0.01, 0, 0])
    p2 = problems.cwh(variant="P2")
    assert np.allclose(p2.system.input_set.bounding_box()[1], 0.01)
    assert not p2.tube[0].contains([-0.75, -0.75, 0.06, 0])  # 5 u_M = 0.05
    with pytest.raises(ValueError, match="dim"):
        problems.cwh(dim=5)
    with pytest.raises(ValueError, match="variant"):
        problems.cwh(variant="P3")


def test_anesthesia_matches_seed():
    p = problems.anesthesia()
    assert np.allclose(p.system.state_matrix(), [[0.8192, 0.03412, 0.01265], [0.01646, 0.9822, 0.0001], [0.0009, 0.00002, 0.9989]])
    assert np.allclose(p.system.input_matrix().ravel(), [0.01883, 0.0002, 0.00001])
    assert np.allclose(p.system.disturbance.cov, 1e-3 * np.eye(3))
    assert p.horizon == 5
    assert p.tube[0].contains([3, 5, 5]) and not p.tube[0].contains([0.5, 5, 5])
    ra = problems.anesthesia(tube="reach-avoid")
    assert ra.tube[5].contains([5, 9, 9]) and not ra.tube[5].contains([3, 9, 9])
    arch = problems.anesthesia(noise="arch")
    assert arch.disturbance_dim == 1
    assert np.allclose(arch.system.disturbance_matrix(), p.system.input_matrix())
    assert np.allclose(arch.system.disturbance.cov, [[5.0]])


def test_dubins_is_ltv_with_shrinking_tube_around_nominal():
    p = problems.dubins()
    assert p.horizon == 50 and p.system.is_time_varying
    Ts, theta0, w = 0.1, math.pi / 4, 0.5
    for k in (0, 1, 17, 49):
        theta = theta0 + Ts * w * k
        assert np.allclose(p.system.input_matrix(k).ravel(), [Ts * math.cos(theta), Ts * math.sin(theta)])
        assert np.allclose(p.system.state_matrix(k), np.eye(2))
    centres = problems.dubins_nominal_trajectory()
    # the nominal trajectory is the noise-free system at the nominal speed
    Abar, H, _ = p.lifted()
    X = (Abar @ centres[0] + H @ np.full(50, 20.0 / 3.0)).reshape(50, 2)
    assert np.allclose(X, centres[1:], atol=1e-12)
    for k in (0, 10, 50):
        lo, hi = p.tube[k].bounding_box()
        assert np.allclose(hi - lo, 2 * 0.5 * math.exp(-k / 100))
        assert np.allclose((hi + lo) / 2, centres[k])


def test_chain_of_integrators_matrices():
    A, B = problems.chain_of_integrators_matrices(3, 0.1)
    assert np.allclose(A, [[1, 0.1, 0.005], [0, 1, 0.1], [0, 0, 1]])
    assert np.allclose(B.ravel(), [0.1**3 / 6, 0.005, 0.1])
    p2 = problems.chain_of_integrators(2)
    assert p2.tube[0].contains([0.9, -0.9]) and not p2.tube[5].contains([0.6, 0])
    p40 = problems.chain_of_integrators(40)
    assert p40.state_dim == 40 and p40.tube[0].contains(9.9 * np.ones(40)) and not p40.tube[5].contains(8.1 * np.ones(40))
    di = problems.double_integrator()
    assert np.allclose(di.system.state_matrix(), [[1, 0.1], [0, 1]])
    assert np.allclose(di.system.input_matrix().ravel(), [0.005, 0.1])


def test_reach_problem_validation():
    p = problems.double_integrator()
    bad_tube = TargetTube.viability(Polytope.box(-np.ones(3), np.ones(3)), 5)
    with pytest.raises(ValueError, match="tube"):
        ReachProblem(p.system, bad_tube)
    with pytest.raises(TypeError, match="system"):
        ReachProblem("not a system", p.tube)
    dub = problems.dubins(horizon=10)
    long_tube = TargetTube.viability(Polytope.box(-np.ones(2), np.ones(2)), 11)
    with pytest.raises(ValueError, match="tube"):
        ReachProblem(dub.system, long_tube)
    with pytest.raises(ValueError, match="x0"):
        p.check_initial_state([0, 0, 0])


# ----------------------------------------------------------------- strict keywords (issue [P])
FACTORIES = ("cwh", "cwh_continuous", "anesthesia", "dubins", "dubins_nominal_trajectory", "chain_of_integrators",
             "chain_of_integrators_matrices", "double_integrator")


@pytest.mark.parametrize("name", FACTORIES)
def test_every_factory_refuses_an_unknown_keyword_naming_the_valid_ones(name):
    import inspect

    factory = getattr(problems, name)
    valid = [p for p in inspect.signature(factory).parameters]  # the wrapper keeps the signature
    args = (2,) if name == "chain_of_integrators_matrices" else ()
    with pytest.raises(TypeError) as exc:
        factory(*args, no_such_keyword=1)
    message = str(exc.value)
    assert message.startswith(f"{name}: unknown keyword(s) ['no_such_keyword']"), message
    assert f"valid keywords: {sorted(valid)}" in message


def test_a_misspelt_keyword_is_refused_with_the_close_match_never_silently_ignored():
    with pytest.raises(TypeError, match=r"\['horizn'\] \(did you mean 'horizon'\?\)"):
        problems.cwh(horizn=10)
    with pytest.raises(TypeError, match=r"cwh: unknown keyword\(s\) \['n'\]"):
        problems.cwh(n=2)  # the chain's keyword on cwh: refused, not swallowed as a constant
    # the CWH constants are explicit keywords now, and they still act
    slow = problems.cwh(sampling_time=10.0)
    assert not np.allclose(slow.system.state_matrix(), problems.cwh().system.state_matrix())
    Ac, _, omega = problems.cwh_continuous(orbital_radius=7000.0)
    assert omega > problems.cwh_continuous()[2] and Ac[3, 0] == pytest.approx(3 * omega**2)
    assert problems.cwh(horizon=10).horizon == 10
