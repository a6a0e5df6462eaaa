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


def test_case1_chance_open_certificate_below_independent_monte_carlo():
    from safety_filters.reach import sreach_point

    prob = _badly_scaled_problem()
    r = sreach_point(prob, np.zeros(2), "chance-open")
    assert r.is_lower_bound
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
