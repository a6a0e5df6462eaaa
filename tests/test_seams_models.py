"""Issue 12 [J], model layer and reachability engine: no false certificate through scaling,
overflow, complex/ragged/empty input, huge grids or shortcut paths.

Each test reproduces one numbered case of the issue and failed on the main branch before
the fix (the case number is in the test name).
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from scipy import stats

from sreach_gym.models import (
    AffineController,
    Ellipsoid,
    Exponential,
    Gaussian,
    Laplace,
    LinearSystem,
    Polytope,
    ReachProblem,
    TargetTube,
    Uniform,
)
from sreach_gym.models.simulation import simulate


# ----------------------------------------------------------------------------------------
# case 1: a badly scaled covariance must not give a false certificate
# ----------------------------------------------------------------------------------------
COV_BAD = np.diag([1e8, 1e-5])
HORIZON = 3


def _badly_scaled_problem():
    system = LinearSystem(
        np.eye(2), 1e-3 * np.eye(2), input_set=Polytope.box([-1, -1], [1, 1]),
        disturbance=Gaussian(np.zeros(2), COV_BAD),
    )
    safe = Polytope.box([-1e5, -5e-3], [1e5, 5e-3])  # wide in x1 (10 σ), ±1.6 σ in x2
    return ReachProblem(system, TargetTube.viability(safe, HORIZON))


def _independent_mc(U, n, seed):
    """P{x_k ∈ safe, k = 1..N} by sampling w with numpy's own Cholesky factor."""
    rng = np.random.default_rng(seed)
    W = rng.multivariate_normal(np.zeros(2), COV_BAD, size=(n, HORIZON), method="cholesky")
    X = np.cumsum(W + 1e-3 * np.asarray(U).reshape(HORIZON, 2)[None], axis=1)
    ok = np.all((np.abs(X[..., 0]) <= 1e5) & (np.abs(X[..., 1]) <= 5e-3), axis=1)
    return int(ok.sum())


def test_case1_badly_scaled_covariance_keeps_every_variance():
    g = Gaussian(np.zeros(2), COV_BAD)
    assert g.rank == 2
    np.testing.assert_allclose(g.sqrt_cov @ g.sqrt_cov.T, COV_BAD, rtol=1e-12, atol=0)
    x = g.sample(200_000, rng=0)
    # the narrow coordinate's sample std within 1 % of sqrt(1e-5) (n = 2e5: std error 0.16 %)
    assert abs(x[:, 1].std() / np.sqrt(1e-5) - 1.0) < 0.01
    # affine images keep it too (the factor is re-compressed there)
    h = g.affine(np.array([[1.0, 0.0], [0.0, 1.0], [1e-4, 1.0]]))
    assert h.rank == 2 and abs(h.cov[1, 1] - 1e-5) < 1e-17


@pytest.mark.certificate
def test_case1_chance_open_certificate_below_independent_monte_carlo():
    """A badly scaled covariance: the chance-open certificate against an independent MC (its
    one-sided Clopper–Pearson upper end at 1 − 1e-6, n = 40 000), and — two-sided — against the
    independent Boole bound of its own plan (tests/soundness.py: scipy tails of the lifted
    moments from the disturbance's covariance; between that bound minus the PWA slack and the
    bound), with ``extra["boole_exact"]`` equal to it."""
    from safety_filters.reach import sreach_point
    from soundness import assert_boole_certificate, assert_close_to_reference, independent_boole

    prob = _badly_scaled_problem()
    r = sreach_point(prob, np.zeros(2), "chance-open")
    assert r.is_lower_bound
    ref = independent_boole(prob, np.zeros(2), r.controller, pwa_accuracy=1e-3)
    assert_boole_certificate(r.probability, ref, "badly scaled chance-open")
    assert_close_to_reference(r.extra["boole_exact"], ref.exact, 1e-10 + 1e-6 * ref.risk, "boole_exact")
    assert 0.2 < r.probability < 0.4  # not a trivial bound (measured 0.2605)
    n = 40_000
    hits = _independent_mc(r.controller.d, n, seed=12)
    # one-sided Clopper-Pearson upper bound at confidence 1 - 1e-6: a sound certificate is
    # below it except with probability 1e-6 (main certified 0.99995 against 0.478)
    upper = stats.beta.ppf(1 - 1e-6, hits + 1, n - hits)
    assert r.probability <= upper, (r.probability, hits / n)
    # the project's simulator (validate) agrees with the independent sampler
    sim = r.validate(n_samples=n, rng=3)
    lo, hi = stats.beta.ppf([1e-6, 1 - 1e-6], [hits, hits + 1], [n - hits + 1, n - hits])
    assert lo - 0.02 <= sim.probability <= hi + 0.02


# ----------------------------------------------------------------------------------------
# case 4: overflow, non-finite and complex input
# ----------------------------------------------------------------------------------------
def test_case4_huge_variance_is_kept_or_refused_never_zeroed():
    g = Gaussian([0.5], [[1e308]])
    assert g.cov[0, 0] == 1e308 and g.sqrt_cov[0, 0] == pytest.approx(1e154)
    with pytest.raises(ValueError, match=r"overflows float64"):
        g + g  # 2e308 does not exist
    with pytest.raises(ValueError, match=r"^F: .*overflows"):
        g.affine([[1e10]])


def test_case4_lifted_matrices_that_overflow_raise():
    sys_ = LinearSystem(np.array([[1e199]]))
    with pytest.raises(ValueError, match=r"^A: the lifted state matrix.*overflows float64"):
        sys_.lifted(3)
    sys_.lifted(1)  # 1e199 itself is fine


@pytest.mark.parametrize(
    "build, name",
    [
        (lambda: Polytope(np.array([[1.0 + 1e-3j]]), [1.0]), "A"),
        (lambda: Polytope([[1.0]], [1.0 + 2j]), "b"),
        (lambda: Polytope.box([0.0], [1 + 1j]), "upper"),
        (lambda: Gaussian([1 + 1j], [[1.0]]), "mean"),
        (lambda: Gaussian([0.0], [[1 + 1j]]), "cov"),
        (lambda: LinearSystem(np.array([[1 + 1j]])), "A"),
        (lambda: LinearSystem(np.eye(1), [[1j]], input_set=Polytope.box([-1], [1])), "B"),
        (lambda: Ellipsoid([1j], [[1.0]]), "center"),
        (lambda: Uniform([0.0], [np.complex128(1 + 0j)]), "upper"),
        (lambda: Exponential([1 + 0j]), "rate"),
        (lambda: AffineController(None, [1j], 1, 1), "d"),
    ],
)
def test_case4_complex_input_is_a_type_error_naming_the_argument(build, name):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no ComplexWarning: the cast must not happen
        with pytest.raises(TypeError, match=rf"^{name}: .*complex"):
            build()


@pytest.mark.parametrize(
    "build, name",
    [
        (lambda: Uniform([-1e308], [1e308]), "lower / upper"),
        (lambda: Exponential([1e-200]), "rate / loc"),
        (lambda: Laplace([0.0], [1e200]), "loc / scale"),
        (lambda: Polytope([[10**400]], [1.0]), "A"),
    ],
)
def test_case4_moments_that_overflow_raise(build, name):
    with pytest.raises(ValueError, match=rf"^{name}: "):
        build()


# ----------------------------------------------------------------------------------------
# case 6: crashes → clear errors (char-fn grids, wrong argument types, ragged/empty input,
# badly scaled polytopes)
# ----------------------------------------------------------------------------------------
def _box3():
    return Polytope.box([-1.0] * 3, [1.0] * 3)


def test_case6_char_fn_on_a_3d_box_with_a_deterministic_coordinate():
    from safety_filters.reach import sreach_fwd

    # x3 never moves: main tried to allocate a 74 TiB grid (std floored at 1e-12)
    sys_ = LinearSystem(np.eye(3), disturbance=Gaussian(np.zeros(2), np.eye(2)),
                        F=np.array([[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]]))
    p, _ = sreach_fwd("state-prob", sys_, np.zeros(3), 2, _box3(), method="char-fn")
    exact = (2 * stats.norm.cdf(1 / np.sqrt(2)) - 1) ** 2
    assert abs(p.probability - exact) <= max(p.error, 1e-6) + 1e-6


def test_case6_char_fn_on_a_3d_box_with_badly_scaled_coordinates():
    from safety_filters.reach import sreach_fwd

    # std 1, 1e-2, 1e-4 against unit boxes: main allocated a 30 GiB grid (MemoryError)
    sys_ = LinearSystem(np.eye(3), disturbance=Gaussian(np.zeros(3), np.diag([1.0, 1e-4, 1e-8])))
    p, _ = sreach_fwd("state-prob", sys_, np.zeros(3), 2, _box3(), method="char-fn")
    assert abs(p.probability - (2 * stats.norm.cdf(1 / np.sqrt(2)) - 1)) <= p.error + 1e-6


def test_case6_char_fn_grid_too_large_is_refused_before_allocating():
    from safety_filters.reach.charfun import box_probability_from_cf

    g = Gaussian(np.zeros(3), np.diag([1.0, 1e-6, 1e-6]))
    # not log-concave-marginalisable (log_concave=False): the grid would need ~1e13 points
    with pytest.raises(ValueError, match=r"max_points: .*would need .* GiB.*method='monte-carlo'"):
        box_probability_from_cf(g.characteristic_function, -np.ones(3), np.ones(3), g.mean, g.std)


def test_case6_reach_problem_passed_as_system_is_a_type_error():
    from safety_filters.reach import sreach_fwd

    prob = _badly_scaled_problem()
    with pytest.raises(TypeError, match=r"^system: expected a LinearSystem, got ReachProblem.*problem\.system"):
        sreach_fwd("state-stoch", prob, np.zeros(2), 2)


@pytest.mark.parametrize(
    "build, exc, name",
    [
        (lambda: Gaussian([0, 0], [[1, 0], [0]]), ValueError, "cov"),
        (lambda: Gaussian([0, [0, 1]], np.eye(2)), ValueError, "mean"),
        (lambda: Polytope([[1, 0], [1]], [1, 1]), ValueError, "A"),
        (lambda: Polytope.box([0, [1]], [1, 2]), ValueError, "lower"),
        (lambda: AffineController(None, [[1], [2, 3]], 1, 1), ValueError, "d"),
        (lambda: Ellipsoid([], []), ValueError, "center"),
        (lambda: Ellipsoid(np.zeros(0), np.zeros((0, 0))), ValueError, "center"),
        (lambda: TargetTube(Polytope.box([0], [1])), TypeError, "sets"),
        (lambda: TargetTube(3), TypeError, "sets"),
        (lambda: Gaussian("01", np.eye(2)), TypeError, "mean"),
        (lambda: Polytope([[None]], [1.0]), TypeError, "A"),
    ],
)
def test_case6_ragged_empty_and_non_numeric_input_named(build, exc, name):
    with pytest.raises(exc, match=rf"^{name}: "):
        build()


@pytest.mark.parametrize("scale", [1e-100, 1e-170, 1e20, 1e250])
def test_case6_badly_scaled_polytope_rows(scale):
    from safety_filters.reach import sreach_point

    A = scale * np.vstack([np.eye(2), -np.eye(2)])
    P = Polytope(A, scale * np.ones(4))  # the box [-1, 1]^2 at any scale
    assert P.equals(Polytope.box([-1, -1], [1, 1]))
    np.testing.assert_allclose(P.support([[1.0, 0.0], [0.0, -1.0]]), [1.0, 1.0])
    assert P.is_bounded() and P.volume() == pytest.approx(4.0)
    system = LinearSystem(np.eye(2), np.eye(2), input_set=Polytope.box([-1, -1], [1, 1]),
                          disturbance=Gaussian(np.zeros(2), 0.01 * np.eye(2)))
    r = sreach_point(ReachProblem(system, TargetTube.viability(P, 3)), np.zeros(2), "chance-open")
    # same tube as the unit box: P{|w| stays small} ≈ 1 (main: 0.0 or a HiGHS passModel error)
    assert r.probability > 0.99


# ----------------------------------------------------------------------------------------
# case 7 (sreach_fwd part): options validated before any shortcut
# ----------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kwargs, exc, name",
    [
        (dict(accuracy=np.nan), ValueError, "accuracy"),
        (dict(failure_probability=np.nan), ValueError, "failure_probability"),
        (dict(method="bogus"), ValueError, "method"),
        (dict(inputs=[np.nan, 0.0]), ValueError, "inputs"),
        (dict(rng="seed"), TypeError, "rng"),
    ],
)
@pytest.mark.parametrize("mode", ["state-prob", "concat-prob", "state-stoch"])
def test_case7_fwd_options_checked_at_k0(kwargs, exc, name, mode):
    from safety_filters.reach import sreach_fwd

    system = LinearSystem(np.eye(2), np.eye(2), input_set=Polytope.box([-1, -1], [1, 1]),
                          disturbance=Gaussian(np.zeros(2), np.eye(2)))
    target = {"state-prob": Polytope.box([-1, -1], [1, 1]),
              "concat-prob": TargetTube.viability(Polytope.box([-1, -1], [1, 1]), 1),
              "state-stoch": None}[mode]
    with pytest.raises(exc, match=rf"^{name}: "):
        sreach_fwd(mode, system, np.zeros(2), 0, target, **kwargs)
    # x_0 outside T_0 is a shortcut too
    if mode == "concat-prob":
        with pytest.raises(exc, match=rf"^{name}: "):
            sreach_fwd(mode, system, np.full(2, 5.0), 1, target, **kwargs)


@pytest.mark.parametrize("k", [np.nan, -1, 1.5, "2", True])
def test_case7_fwd_time_checked(k):
    from safety_filters.reach import sreach_fwd

    system = LinearSystem(np.eye(1), disturbance=Gaussian([0.0], [[1.0]]))
    with pytest.raises((TypeError, ValueError), match=r"^k: expected an integer time"):
        sreach_fwd("state-stoch", system, [0.0], k)


# ----------------------------------------------------------------------------------------
# case 1, geometry: rank decisions of sets at each coordinate's own scale
# ----------------------------------------------------------------------------------------
NARROW = np.diag([1e8, 1e-5])


def test_case1_polytope_maps_and_hulls_keep_a_narrow_coordinate():
    box = Polytope.box([-1, -1], [1, 1])
    Q = box.affine_map(NARROW)  # bounded: through the vertices and from_vertices
    lo, hi = Q.bounding_box()
    np.testing.assert_allclose(np.c_[lo, hi], [[-1e8, 1e8], [-1e-5, 1e-5]], rtol=1e-9)
    assert Q.affine_dimension() == 2
    V = np.array([[1e8, 1e-5], [-1e8, 1e-5], [1e8, -1e-5], [-1e8, -1e-5]])
    H = Polytope.from_vertices(V)
    np.testing.assert_allclose(H.support([[0, 1], [0, -1]]), [1e-5, 1e-5], rtol=1e-9)
    fresh = Polytope(H.A, H.b)  # vertices recomputed by halfspace intersection
    assert len(fresh.vertices()) == 4 and fresh.volume() == pytest.approx(4e3, rel=1e-6)
    # unbounded: the SVD rank of M decided on its equilibrated rows
    U = Polytope(np.array([[1.0, 0.0], [-1.0, 0.0], [1.0, 1.0]]), [1.0, 1.0, 5.0])
    img = U.affine_map(NARROW)
    assert list(img.contains([[1e8, -1e9], [0.0, 4e-5], [0.0, 6e-5]])) == [True, True, False]


def test_case1_ellipsoid_keeps_a_narrow_axis():
    E = Ellipsoid([0.0, 0.0], NARROW)
    assert not E.is_degenerate() and E.rank == 2
    np.testing.assert_allclose(E.support([[1, 0], [0, 1]]), [1e4, np.sqrt(1e-5)], rtol=1e-12)
    assert E.contains([0.0, 0.9 * np.sqrt(1e-5)]) and not E.contains([0.0, 1.1 * np.sqrt(1e-5)])
    assert E.volume() == pytest.approx(np.pi * 1e4 * np.sqrt(1e-5), rel=1e-12)


# ----------------------------------------------------------------------------------------
# found by benchmarks/fuzz_long.py (10^4 cases per entry point)
# ----------------------------------------------------------------------------------------
def test_fuzz_found_polytope_of_tiny_rows_decides_its_unbounded_support():
    """Rows of ~1e-301 (rescaled by powers of two) once left HiGHS' dual simplex "Unknown" on an
    unbounded support LP, with and without presolve; the primal simplex decides it."""
    A = np.array([[3.14288112e-301, 9.18694846e-301], [7.85715245e-301, -5.36872275e-301],
                  [7.02881977e-301, -2.92654640e-301], [1.74424658e-301, 6.61816680e-302],
                  [-7.34917122e-301, 8.54288976e-301], [-5.62564968e-301, 8.21711350e-301]])
    b = np.array([7.12615550e-301, 9.22194519e-301, 5.62917050e-301, -4.90467784e-301,
                  4.87763005e-301, -2.93686922e-301])
    lo, hi = Polytope(A, b).bounding_box()
    assert np.all(np.isneginf(lo)) and np.all(np.isfinite(hi))
    np.testing.assert_allclose(hi, [-1.38891124, -1.81186021], rtol=1e-6)


def test_fuzz_found_tube_row_sigmas_do_not_overflow():
    """σ_i of a row with several entries ~1e200 (their squares overflow) is computed at the
    row's own scale; one beyond float64 is refused by name."""
    big = LinearSystem(np.eye(1), np.eye(1), disturbance=Gaussian(np.zeros(3), np.eye(3)),
                       F=np.full((1, 3), 1e200), input_set=Polytope.box([-1.0], [1.0]))
    tube = TargetTube.viability(Polytope.box([-1e201], [1e201]), 2)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        data = ReachProblem(big, tube).compile()
    np.testing.assert_allclose(data.sigma_open[:2], np.sqrt(3.0) * 1e200, rtol=1e-12)
    huge = LinearSystem(np.eye(1), np.eye(1), disturbance=Gaussian(np.zeros(3), np.eye(3)),
                        F=np.full((1, 3), 1.5e308), input_set=Polytope.box([-1.0], [1.0]))
    with pytest.raises(ValueError, match="^problem: the tube rows' standard deviations overflow"):
        ReachProblem(huge, TargetTube.viability(Polytope.box([-1.0], [1.0]), 2)).compile()


def test_fuzz_found_shield_refuses_an_overflowing_integer_action():
    import gymnasium as gym

    import sreach_gym  # noqa: F401
    from safety_filters import ShieldWrapper

    env = ShieldWrapper(gym.make("sreach_gym/ChainOfIntegrators-v0", dim=2), method="chance-open")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="^action: a number does not fit in float64"):
        env.step([10**400])
    with pytest.raises(TypeError, match="^action: "):
        env.step([None])
