"""Tests for sreach_gym.models.random_vectors.

Statistical checks use fixed seeds and margins of 5 standard errors (5σ): a correct
implementation fails one of them with probability well below 1e-5 per check, so the suite is
deterministic in practice (and fully deterministic given the seeds).
"""

from __future__ import annotations

import pickle

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from hypothesis.extra.numpy import arrays
from scipy import stats

from sreach_gym.models.random_vectors import (
    AffineRandomVector,
    Exponential,
    Gaussian,
    IndependentConcatenation,
    IndependentSum,
    Laplace,
    RandomVector,
    Uniform,
    concatenate,
)

SIGMAS = 5.0  # margin, in standard errors, of every Monte Carlo comparison below


# ----------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------
def assert_moments_match(rv: RandomVector, n: int, seed: int, sigmas: float = SIGMAS):
    """Sample mean and covariance of ``n`` draws within ``sigmas`` standard errors of exact.

    The standard error of the mean of coordinate i is sqrt(cov_ii / n); that of the sample
    covariance entry (i, j) is sqrt(Var[(x_i - mu_i)(x_j - mu_j)] / n), with the variance of the
    product estimated from the same draws (fourth moments).
    """
    x = rv.sample(n, rng=seed)
    assert x.shape == (n, rv.dim)
    mu, cov = rv.mean, rv.cov
    se_mean = np.sqrt(np.diag(cov) / n)
    assert np.all(np.abs(x.mean(axis=0) - mu) <= sigmas * se_mean + 1e-12), (x.mean(axis=0), mu)
    z = x - mu
    prod = z[:, :, None] * z[:, None, :]
    emp_cov = prod.mean(axis=0)
    se_cov = np.sqrt(prod.var(axis=0) / n)
    assert np.all(np.abs(emp_cov - cov) <= sigmas * se_cov + 1e-12), (emp_cov, cov)


def assert_cf_matches(rv: RandomVector, n: int, seed: int, ts: np.ndarray):
    """Empirical CF mean(exp(j t^T x)) vs closed form within 5/sqrt(n).

    E|phî(t) - phi(t)|^2 = (1 - |phi(t)|^2)/n <= 1/n, so 5/sqrt(n) is a >= 5σ margin.
    """
    x = rv.sample(n, rng=seed)
    emp = np.exp(1j * (x @ ts.T)).mean(axis=0)
    exact = rv.characteristic_function(ts)
    assert exact.shape == (ts.shape[0],)
    assert np.all(np.abs(emp - exact) <= SIGMAS / np.sqrt(n)), np.abs(emp - exact)


def random_psd(rng, d, rank=None):
    rank = d if rank is None else rank
    L = rng.standard_normal((d, rank))
    return L @ L.T + (0.1 * np.eye(d) if rank == d else 0.0)


def same_law(a: RandomVector, b: RandomVector, ts, atol=1e-9):
    assert a.dim == b.dim
    np.testing.assert_allclose(a.mean, b.mean, atol=atol, rtol=1e-9)
    np.testing.assert_allclose(a.cov, b.cov, atol=atol, rtol=1e-9)
    np.testing.assert_allclose(
        a.characteristic_function(ts), b.characteristic_function(ts), atol=atol, rtol=1e-9
    )


def non_gaussian_examples():
    return [
        Exponential([0.5, 2.0], loc=[0.0, -1.0]),
        Uniform([-1.0, 0.0, 2.0], [1.0, 0.5, 5.0]),
        Laplace([1.0, -2.0], [0.5, 2.0]),
    ]


# ----------------------------------------------------------------------------------------
# Gaussian validation
# ----------------------------------------------------------------------------------------
class TestGaussianValidation:
    def test_asymmetry_above_tolerance_is_an_error_stating_it(self):
        cov = np.array([[1.0, 0.5 + 1e-6], [0.5, 1.0]])
        with pytest.raises(ValueError, match=r"cov: expected a symmetric matrix.*1e-06"):
            Gaussian([0, 0], cov)

    def test_tiny_asymmetry_is_accepted_and_symmetrised(self):
        cov = np.array([[1.0, 0.5 + 1e-13], [0.5, 1.0]])
        g = Gaussian([0, 0], cov)
        assert np.array_equal(g.cov, g.cov.T)
        assert abs(g.cov[0, 1] - (0.5 + 0.5e-13)) < 1e-15

    def test_indefinite_names_the_offending_entry_or_eigenvalue(self):
        with pytest.raises(ValueError, match=r"cov: expected a positive semidefinite.*cov\[0,0\] = -1 "):
            Gaussian([0, 0], [[-1.0, 0.0], [0.0, 0.0]])
        # indefinite at the scale of the coordinates involved (correlation 1.1)
        with pytest.raises(ValueError, match=r"cov: expected a positive semidefinite.*eigenvalue -0\.1"):
            Gaussian([0, 0], [[1.0, 1.1], [1.1, 1.0]])

    def test_tiny_negative_eigenvalue_is_zeroed(self):
        v = np.array([1.0, 2.0]) / np.sqrt(5)
        w = np.array([-v[1], v[0]])
        cov = 3.0 * np.outer(v, v) - 1e-14 * np.outer(w, w)
        g = Gaussian([0, 0], cov)
        assert g.rank == 1 and g.is_degenerate
        assert np.linalg.eigvalsh(g.cov).min() >= -1e-15
        np.testing.assert_allclose(g.cov, 3.0 * np.outer(v, v), atol=1e-14)

    def test_tiny_variance_next_to_a_large_one_is_kept(self):
        # issue 12 item 1: a cut-off relative to the largest eigenvalue made the second
        # coordinate deterministic; each coordinate keeps its own variance
        g = Gaussian([0, 0], np.diag([1.0, 1e-14]))
        assert g.rank == 2
        assert g.cov[1, 1] == 1e-14
        np.testing.assert_allclose(np.sum(g.sqrt_cov**2, axis=1), [1.0, 1e-14], rtol=1e-12)

    def test_tiny_correlation_direction_is_zeroed(self):
        # a direction whose variance is below 1e-12 of the coordinates it combines is round-off
        v = np.array([1.0, 1.0]) / np.sqrt(2)
        w = np.array([-1.0, 1.0]) / np.sqrt(2)
        g = Gaussian([0, 0], 1e-6 * (np.outer(v, v) + 1e-14 * np.outer(w, w)))
        assert g.rank == 1

    @pytest.mark.parametrize(
        "mean, cov, name",
        [
            ([0.0, np.nan], np.eye(2), "mean"),
            ([0.0, 0.0], [[1.0, np.nan], [np.nan, 1.0]], "cov"),
            ([0.0, 0.0], [[1.0, 0.0], [0.0, np.inf]], "cov"),
        ],
    )
    def test_nan_inf_named(self, mean, cov, name):
        with pytest.raises(ValueError, match=rf"^{name}: expected finite"):
            Gaussian(mean, cov)

    def test_dimension_mismatch(self):
        with pytest.raises(ValueError, match=r"cov: expected shape \(3, 3\) to match mean"):
            Gaussian([0, 0, 0], np.eye(2))

    def test_non_square(self):
        with pytest.raises(ValueError, match=r"cov: expected a square matrix"):
            Gaussian([0, 0], np.ones((2, 3)))

    def test_mean_not_a_vector(self):
        with pytest.raises(ValueError, match=r"mean: expected a vector"):
            Gaussian(np.zeros((2, 2)), np.eye(2))
        with pytest.raises(TypeError, match=r"mean: expected a numeric vector"):
            Gaussian(["a", "b"], np.eye(2))
        with pytest.raises(ValueError, match=r"mean: expected a non-empty"):
            Gaussian([], np.zeros((0, 0)))

    def test_column_mean_and_scalar_forms_accepted(self):
        g = Gaussian(np.array([[1.0], [2.0]]), np.eye(2))
        np.testing.assert_array_equal(g.mean, [1.0, 2.0])
        h = Gaussian(3.0, 4.0)
        assert h.dim == 1 and h.cov.shape == (1, 1) and h.cov[0, 0] == 4.0

    def test_cov_is_read_only_copy(self):
        cov = np.eye(2)
        g = Gaussian([0, 0], cov)
        cov[0, 0] = 99.0
        assert g.cov[0, 0] == 1.0
        with pytest.raises(ValueError):
            g.cov[0, 0] = 5.0

    def test_diagonal_constructor(self):
        g = Gaussian.diagonal([1.0, 2.0], [0.5, 0.0])
        np.testing.assert_array_equal(g.cov, np.diag([0.5, 0.0]))
        assert g.rank == 1
        with pytest.raises(ValueError, match=r"variances: expected non-negative"):
            Gaussian.diagonal([0, 0], [1.0, -1.0])

    def test_standard(self):
        g = Gaussian.standard(3)
        np.testing.assert_array_equal(g.mean, np.zeros(3))
        np.testing.assert_array_equal(g.cov, np.eye(3))
        with pytest.raises(ValueError, match=r"dim: expected an integer >= 1"):
            Gaussian.standard(0)


# ----------------------------------------------------------------------------------------
# Gaussian algebra and sampling
# ----------------------------------------------------------------------------------------
class TestGaussian:
    def setup_method(self):
        rng = np.random.default_rng(11)
        self.mu = np.array([3.0, 4.0, -1.0])
        self.cov = random_psd(rng, 3)
        self.g = Gaussian(self.mu, self.cov)

    def test_sqrt_cov_factor(self):
        C = self.g.sqrt_cov
        assert C.shape == (3, 3) and self.g.rank == 3 and not self.g.is_degenerate
        np.testing.assert_allclose(C @ C.T, self.cov, atol=1e-12)

    def test_affine_exact(self):
        rng = np.random.default_rng(1)
        F = rng.standard_normal((2, 3))
        c = np.array([0.5, -2.0])
        h = self.g.affine(F, c)
        assert isinstance(h, Gaussian)
        np.testing.assert_allclose(h.mean, F @ self.mu + c, atol=1e-12, rtol=0)
        np.testing.assert_allclose(h.cov, F @ self.cov @ F.T, atol=1e-12, rtol=0)
        h2 = F @ self.g + c
        np.testing.assert_allclose(h2.mean, h.mean, atol=1e-12)
        np.testing.assert_allclose(h2.cov, h.cov, atol=1e-12)
        np.testing.assert_allclose(h.sqrt_cov @ h.sqrt_cov.T, h.cov, atol=1e-12)

    def test_affine_to_higher_dimension_is_degenerate(self):
        F = np.vstack([np.eye(3), np.ones((1, 3))])
        h = F @ self.g
        assert h.dim == 4 and h.rank == 3 and h.is_degenerate
        x = h.sample(1000, rng=0)
        np.testing.assert_allclose(x[:, 3], x[:, :3].sum(axis=1), atol=1e-9)

    def test_affine_with_badly_scaled_map_does_not_raise(self):
        F = 1e7 * np.random.default_rng(2).standard_normal((3, 3))
        h = F @ self.g  # round-off asymmetry of F Σ F^T must not trip the 1e-10 check
        np.testing.assert_allclose(h.cov, F @ self.cov @ F.T, rtol=1e-10)
        assert np.array_equal(h.cov, h.cov.T)

    def test_shift_and_scalar(self):
        h = np.ones(3) + self.g
        np.testing.assert_array_equal(h.cov, self.g.cov)
        np.testing.assert_array_equal(h.mean, self.mu + 1.0)
        h = self.g - 2.0
        np.testing.assert_array_equal(h.mean, self.mu - 2.0)
        h = 3 * self.g
        np.testing.assert_allclose(h.cov, 9 * self.cov, atol=1e-12)
        h = -self.g
        np.testing.assert_allclose(h.mean, -self.mu, atol=0)

    def test_concatenate_exact(self):
        g2 = Gaussian([1.0], [[2.0]])
        g3 = Gaussian([0.0, 0.0], [[1.0, 0.3], [0.3, 1.0]])
        joint = concatenate([self.g, g2, g3])
        assert isinstance(joint, Gaussian)
        np.testing.assert_allclose(joint.mean, np.r_[self.mu, 1.0, 0.0, 0.0], atol=1e-12)
        expected = np.zeros((6, 6))
        expected[:3, :3] = self.cov
        expected[3, 3] = 2.0
        expected[4:, 4:] = [[1.0, 0.3], [0.3, 1.0]]
        np.testing.assert_allclose(joint.cov, expected, atol=1e-12, rtol=0)
        C = joint.sqrt_cov
        np.testing.assert_allclose(C @ C.T, expected, atol=1e-12)
        assert RandomVector.concatenate([self.g, g2]).dim == 4

    def test_iid(self):
        w = Gaussian([0.0, 0.0], np.eye(2)).iid(10)
        assert isinstance(w, Gaussian) and w.dim == 20
        np.testing.assert_array_equal(w.mean, np.zeros(20))
        np.testing.assert_array_equal(w.cov, np.eye(20))
        w3 = self.g.iid(3)
        np.testing.assert_allclose(w3.cov, np.kron(np.eye(3), self.cov), atol=1e-12, rtol=0)
        assert self.g.iid(1) is self.g
        with pytest.raises(ValueError, match=r"N: expected an integer >= 1"):
            self.g.iid(0)

    def test_sum_of_independent_gaussians(self):
        g2 = Gaussian([1.0, 1.0, 1.0], np.diag([1.0, 2.0, 3.0]))
        s = self.g + g2
        assert isinstance(s, Gaussian)
        np.testing.assert_allclose(s.mean, self.mu + 1.0, atol=1e-12)
        np.testing.assert_allclose(s.cov, self.cov + np.diag([1.0, 2.0, 3.0]), atol=1e-12)
        # g + g is the sum of two *independent* copies
        np.testing.assert_allclose((self.g + self.g).cov, 2 * self.cov, atol=1e-12)

    def test_sample_moments_1e6(self):
        assert_moments_match(self.g, 1_000_000, seed=3)

    def test_sample_reproducible(self):
        a = self.g.sample(5, rng=42)
        b = self.g.sample(5, rng=42)
        np.testing.assert_array_equal(a, b)
        c = self.g.sample(5, rng=np.random.default_rng(42))
        np.testing.assert_array_equal(a, c)
        assert not np.array_equal(a, self.g.sample(5, rng=43))
        assert self.g.sample(0, rng=0).shape == (0, 3)

    def test_sample_argument_errors(self):
        with pytest.raises(ValueError, match=r"^n: "):
            self.g.sample(-1)
        with pytest.raises(TypeError, match=r"^n: "):
            self.g.sample(2.5)
        with pytest.raises(TypeError, match=r"^rng: "):
            self.g.sample(3, rng="seed")

    def test_singular_sampling_stays_in_range(self):
        v = np.array([1.0, 2.0, 3.0])
        g = Gaussian([1.0, 0.0, -1.0], 2.0 * np.outer(v, v))
        assert g.rank == 1 and g.sqrt_cov.shape == (3, 1)
        x = g.sample(100_000, rng=5) - g.mean
        u = v / np.linalg.norm(v)
        resid = x - np.outer(x @ u, u)
        assert np.max(np.abs(resid)) < 1e-9
        assert_moments_match(g, 200_000, seed=6)

    def test_deterministic_gaussian(self):
        g = Gaussian([1.0, 2.0], np.zeros((2, 2)))
        assert g.rank == 0 and g.sqrt_cov.shape == (2, 0)
        np.testing.assert_array_equal(g.sample(4, rng=0), np.tile([1.0, 2.0], (4, 1)))
        lo, hi = g.support_bounds
        np.testing.assert_array_equal(lo, [1.0, 2.0])
        np.testing.assert_array_equal(hi, [1.0, 2.0])

    def test_characteristic_function(self):
        t = np.array([[0.1, -0.2, 0.3], [0.0, 0.0, 0.0], [1.0, 0.5, -0.5]])
        exact = np.exp(1j * t @ self.mu - 0.5 * np.einsum("ki,ij,kj->k", t, self.cov, t))
        np.testing.assert_allclose(self.g.characteristic_function(t), exact, atol=1e-14)
        val = self.g.characteristic_function(t[0])
        assert isinstance(val, complex)
        assert_cf_matches(self.g, 100_000, seed=7, ts=t)
        with pytest.raises(ValueError, match=r"^t: expected points of dimension 3"):
            self.g.characteristic_function(np.zeros((2, 2)))

    def test_pdf_matches_scipy(self):
        x = self.g.sample(20, rng=8)
        ref = stats.multivariate_normal(self.mu, self.cov)
        np.testing.assert_allclose(self.g.logpdf(x), ref.logpdf(x), rtol=1e-10)
        np.testing.assert_allclose(self.g.pdf(x[0]), ref.pdf(x[0]), rtol=1e-10)
        assert isinstance(self.g.pdf(x[0]), float)

    def test_pdf_singular_raises(self):
        g = Gaussian([0.0, 0.0], [[1.0, 1.0], [1.0, 1.0]])
        with pytest.raises(ValueError, match=r"singular \(rank 1 < dim 2\)"):
            g.pdf([0.0, 0.0])

    def test_marginal(self):
        m = self.g.marginal([2, 0])
        assert isinstance(m, Gaussian)
        np.testing.assert_array_equal(m.mean, self.mu[[2, 0]])
        np.testing.assert_allclose(m.cov, self.cov[np.ix_([2, 0], [2, 0])], atol=1e-14)
        with pytest.raises(ValueError, match=r"^indices: "):
            self.g.marginal([3])

    def test_affine_argument_errors(self):
        with pytest.raises(ValueError, match=r"^F: expected shape \(\*, 3\)"):
            self.g.affine(np.eye(2))
        with pytest.raises(ValueError, match=r"^c: expected a vector of length 2"):
            self.g.affine(np.ones((2, 3)), [1.0, 2.0, 3.0])
        with pytest.raises(ValueError, match=r"^shift: expected a vector of length 3"):
            self.g + np.ones(2)
        with pytest.raises(TypeError):
            self.g * np.eye(3)
        with pytest.raises(TypeError):
            self.g + "ch"

    def test_gaussian_with_non_gaussian(self):
        e = Exponential.from_mean([1.0, 2.0, 3.0])
        s = self.g + e
        assert isinstance(s, IndependentSum) and not s.is_gaussian and s.is_log_concave
        np.testing.assert_allclose(s.mean, self.mu + [1.0, 2.0, 3.0], atol=1e-12)
        np.testing.assert_allclose(s.cov, self.cov + np.diag([1.0, 4.0, 9.0]), atol=1e-12)
        j = concatenate([self.g, e])
        assert isinstance(j, IndependentConcatenation) and j.dim == 6


# ----------------------------------------------------------------------------------------
# non-Gaussian families
# ----------------------------------------------------------------------------------------
class TestNonGaussianValidation:
    @pytest.mark.parametrize("rate", [[1.0, 0.0], [-1.0], [1.0, np.nan]])
    def test_exponential_rate(self, rate):
        with pytest.raises(ValueError, match=r"^rate: expected"):
            Exponential(rate)

    def test_exponential_from_mean(self):
        with pytest.raises(ValueError, match=r"^mean: expected mean > loc"):
            Exponential.from_mean([1.0, -2.0])
        with pytest.raises(ValueError, match=r"^loc: expected a vector of length 2"):
            Exponential([1.0, 2.0], loc=[0.0, 0.0, 0.0])

    @pytest.mark.parametrize("lower, upper", [([0.0, 1.0], [1.0, 1.0]), ([2.0], [1.0])])
    def test_uniform_bounds(self, lower, upper):
        with pytest.raises(ValueError, match=r"^upper: expected lower < upper"):
            Uniform(lower, upper)

    def test_uniform_bounds_finite_and_matching(self):
        with pytest.raises(ValueError, match=r"^upper: expected finite"):
            Uniform([0.0], [np.inf])
        with pytest.raises(ValueError, match=r"^upper: expected a vector of length 2"):
            Uniform([0.0, 0.0], [1.0, 1.0, 1.0])

    def test_laplace_scale(self):
        with pytest.raises(ValueError, match=r"^scale: expected positive"):
            Laplace([0.0, 0.0], [1.0, 0.0])

    def test_scalar_broadcast(self):
        u = Uniform(-1.0, [1.0, 2.0])
        np.testing.assert_array_equal(u.lower, [-1.0, -1.0])
        assert Laplace([0.0, 1.0, 2.0], 0.5).dim == 3
        np.testing.assert_array_equal(Exponential(2.0, loc=[0.0, 1.0]).rate, [2.0, 2.0])

    def test_bad_shift_matrix(self):
        r = Exponential.from_mean([1.0, 2.0])
        with pytest.raises(ValueError, match=r"^shift: expected a vector"):
            np.array([[1.0, 0.0], [1.0, 0.0], [1.0, 0.0]]) + r


@pytest.mark.parametrize("rv", non_gaussian_examples(), ids=lambda r: type(r).__name__)
class TestNonGaussian:
    def test_flags(self, rv):
        assert rv.is_log_concave and not rv.is_gaussian

    def test_sample_moments(self, rv):
        assert_moments_match(rv, 400_000, seed=21)

    def test_empirical_characteristic_function(self, rv):
        rng = np.random.default_rng(22)
        ts = np.vstack([np.zeros(rv.dim), rng.standard_normal((6, rv.dim)), 0.05 * np.ones(rv.dim)])
        assert_cf_matches(rv, 100_000, seed=23, ts=ts)
        assert rv.characteristic_function(np.zeros(rv.dim)) == 1.0

    def test_support(self, rv):
        lo, hi = rv.support_bounds
        x = rv.sample(10_000, rng=24)
        assert np.all(x >= lo) and np.all(x <= hi)

    def test_iid_and_marginal_stay_in_family(self, rv):
        w = rv.iid(4)
        assert type(w) is type(rv) and w.dim == 4 * rv.dim
        np.testing.assert_allclose(w.mean, np.tile(rv.mean, 4), atol=1e-15)
        np.testing.assert_allclose(w.cov, np.kron(np.eye(4), rv.cov), atol=1e-15)
        m = rv.marginal([1, 0])
        assert type(m) is type(rv)
        np.testing.assert_allclose(m.mean, rv.mean[[1, 0]])
        both = concatenate([rv, rv])
        assert type(both) is type(rv) and both.dim == 2 * rv.dim
        dup = rv.marginal([0, 0])  # repeated coordinate: perfectly correlated, not a family member
        assert isinstance(dup, AffineRandomVector)
        np.testing.assert_allclose(dup.cov, rv.cov[0, 0] * np.ones((2, 2)))

    def test_positive_diagonal_map_stays_in_family(self, rv):
        a = np.linspace(0.5, 2.0, rv.dim)
        c = np.arange(rv.dim, dtype=float)
        h = rv.affine(np.diag(a), c)
        assert type(h) is type(rv)
        ts = np.random.default_rng(25).standard_normal((5, rv.dim))
        same_law(h, AffineRandomVector(rv, np.diag(a), c), ts)
        h2 = rv + c
        assert type(h2) is type(rv)
        np.testing.assert_allclose(h2.mean, rv.mean + c)

    def test_pickle_round_trip(self, rv):
        back = pickle.loads(pickle.dumps(rv))
        assert type(back) is type(rv)
        np.testing.assert_array_equal(back.mean, rv.mean)
        np.testing.assert_array_equal(back.sample(10, rng=1), rv.sample(10, rng=1))
        assert repr(back) == repr(rv)


def test_uniform_per_dimension_independence():
    """Coordinates are independent: sample correlation ≈ 0 (5σ = 5/sqrt(n)).

    SReachTools' uniform draws one scalar for every dimension (``ub * rand(1, N) + lb``), which
    gives correlation exactly 1 between coordinates; here each coordinate is uniform on its
    own [l_i, u_i].
    """
    u = Uniform([0.0, -1.0, 10.0], [1.0, 3.0, 10.5])
    n = 200_000
    x = u.sample(n, rng=31)
    corr = np.corrcoef(x.T)
    off = corr[~np.eye(3, dtype=bool)]
    assert np.max(np.abs(off)) < SIGMAS / np.sqrt(n)
    for i in range(3):
        assert x[:, i].min() >= u.lower[i] and x[:, i].max() <= u.upper[i]
        # each coordinate fills its own interval: min/max within 1e-3 of the bounds
        width = u.upper[i] - u.lower[i]
        assert x[:, i].min() - u.lower[i] < 1e-3 * width
        assert u.upper[i] - x[:, i].max() < 1e-3 * width
    np.testing.assert_allclose(u.cov, np.diag([1 / 12, 16 / 12, 0.25 / 12]))


def test_uniform_cf_small_t_limit():
    u = Uniform([-1.0, 2.0], [3.0, 2.5])
    t = np.array([[0.0, 0.0], [1e-12, -1e-12], [1e-3, 0.7], [2.0, -3.0]])
    phi = u.characteristic_function(t)
    a, b = u.lower, u.upper
    with np.errstate(invalid="ignore", divide="ignore"):
        direct = np.prod((np.exp(1j * t * b) - np.exp(1j * t * a)) / (1j * t * (b - a)), axis=1)
    assert phi[0] == 1.0 and abs(phi[1] - 1.0) < 1e-11
    np.testing.assert_allclose(phi[2:], direct[2:], rtol=1e-6)


def test_pdfs_match_scipy():
    rng = np.random.default_rng(41)
    e = Exponential([0.5, 2.0], loc=[0.0, -1.0])
    x = e.sample(10, rng=rng)
    ref = stats.expon(loc=e.loc, scale=1 / e.rate).logpdf(x).sum(axis=1)
    np.testing.assert_allclose(e.logpdf(x), ref, rtol=1e-12)
    assert e.pdf([-1.0, 0.0]) == 0.0

    u = Uniform([-1.0, 0.0], [1.0, 0.5])
    np.testing.assert_allclose(u.pdf([0.0, 0.25]), 1.0)
    assert u.pdf([2.0, 0.25]) == 0.0

    lap = Laplace([1.0, -2.0], [0.5, 2.0])
    x = lap.sample(10, rng=rng)
    ref = stats.laplace(loc=lap.loc, scale=lap.scale).logpdf(x).sum(axis=1)
    np.testing.assert_allclose(lap.logpdf(x), ref, rtol=1e-12)


def test_exponential_from_mean_matches_sreachtools():
    """SReachTools RandomVectorTests: exponential mean [3; 1] ⇒ cov diag(9, 1)."""
    e = Exponential.from_mean([3.0, 1.0])
    np.testing.assert_allclose(e.mean, [3.0, 1.0])
    np.testing.assert_allclose(e.cov, np.diag([9.0, 1.0]))
    assert_moments_match(e, 400_000, seed=42)


# ----------------------------------------------------------------------------------------
# composite laws
# ----------------------------------------------------------------------------------------
def test_affine_of_exponential():
    e = Exponential([0.5, 2.0, 1.0])
    F = np.array([[1.0, -1.0, 0.5], [0.0, 2.0, 1.0]])
    c = np.array([1.0, -3.0])
    h = F @ e + c
    assert isinstance(h, AffineRandomVector) and h.is_log_concave and not h.is_gaussian
    np.testing.assert_allclose(h.mean, F @ e.mean + c, atol=1e-14)
    np.testing.assert_allclose(h.cov, F @ e.cov @ F.T, atol=1e-14)
    ts = np.array([[0.3, -0.1], [1.0, 0.5], [0.0, 0.0]])
    exact = np.exp(1j * ts @ c) * e.characteristic_function(ts @ F)
    np.testing.assert_allclose(h.characteristic_function(ts), exact, atol=1e-14)
    assert_cf_matches(h, 100_000, seed=51, ts=ts)
    assert_moments_match(h, 400_000, seed=52)
    # the composition is flattened onto the exponential base
    assert h.base is e
    np.testing.assert_allclose(h.F, F)
    np.testing.assert_allclose(h.c, c)


def test_affine_of_uniform_support_and_density():
    u = Uniform([0.0, -1.0], [1.0, 1.0])
    F = np.array([[1.0, 1.0], [0.0, -2.0]])
    h = u.affine(F, [0.5, 0.0])
    lo, hi = h.support_bounds
    np.testing.assert_allclose(lo, [-0.5, -2.0])
    np.testing.assert_allclose(hi, [2.5, 2.0])
    x = h.sample(1000, rng=53)
    assert np.all(x >= lo - 1e-12) and np.all(x <= hi + 1e-12)
    # density by change of variables: uniform on a parallelogram of area 2 * |det F| = 4
    np.testing.assert_allclose(h.pdf(x[:5]), 0.25)
    with pytest.raises(NotImplementedError, match=r"square invertible"):
        u.affine(np.ones((1, 2))).pdf([0.0])


def test_scalar_times_exponential_sreachtools_case():
    """SReachTools: |3 * mean - (3 r).mean| < 0.1 with a sample mean; ours is exact."""
    r = Exponential.from_mean([2.0])
    s = 3 * r
    assert isinstance(s, Exponential)
    np.testing.assert_allclose(s.mean, 3 * r.mean)
    neg = -r
    assert isinstance(neg, AffineRandomVector)
    np.testing.assert_allclose(neg.mean, [-2.0])
    lo, hi = neg.support_bounds
    assert lo[0] == -np.inf and hi[0] == 0.0


def test_mixed_concatenation():
    g = Gaussian([0.0, 1.0], [[1.0, 0.5], [0.5, 2.0]])
    e = Exponential([1.0])
    u = Uniform([-1.0, 0.0], [1.0, 2.0])
    j = concatenate([g, e, u, e])
    assert isinstance(j, IndependentConcatenation) and j.dim == 6
    assert j.is_log_concave and not j.is_gaussian
    np.testing.assert_allclose(j.mean, [0.0, 1.0, 1.0, 0.0, 1.0, 1.0])
    expected = np.zeros((6, 6))
    expected[:2, :2] = g.cov
    expected[2, 2] = 1.0
    expected[3:5, 3:5] = u.cov
    expected[5, 5] = 1.0
    np.testing.assert_allclose(j.cov, expected, atol=1e-15)
    ts = np.random.default_rng(61).standard_normal((4, 6))
    prod = (
        g.characteristic_function(ts[:, :2])
        * e.characteristic_function(ts[:, 2:3])
        * u.characteristic_function(ts[:, 3:5])
        * e.characteristic_function(ts[:, 5:6])
    )
    np.testing.assert_allclose(j.characteristic_function(ts), prod, atol=1e-15)
    assert_moments_match(j, 200_000, seed=62)
    assert_cf_matches(j, 100_000, seed=63, ts=ts)
    # nested concatenation is flattened; iid of a mixed vector
    jj = IndependentConcatenation([j, g])
    assert len(jj.blocks) == 5
    w = j.iid(3)
    assert w.dim == 18
    np.testing.assert_allclose(w.cov, np.kron(np.eye(3), expected), atol=1e-15)
    np.testing.assert_allclose(j.logpdf(j.sample(3, rng=0)).shape, (3,))


def test_iid_of_affine_samples_independent_copies():
    e = Exponential([1.0, 2.0])
    h = np.array([[1.0, 1.0]]) @ e  # 1-D affine image
    w = h.iid(5)
    assert w.dim == 5
    np.testing.assert_allclose(w.cov, np.eye(5) * h.cov[0, 0], atol=1e-15)
    assert_moments_match(w, 200_000, seed=64)


def test_independent_sum():
    e = Exponential([1.0, 0.5])
    lap = Laplace([0.0, 1.0], [1.0, 1.0])
    s = e + lap + e  # three independent terms
    assert isinstance(s, IndependentSum) and len(s.terms) == 3 and s.is_log_concave
    np.testing.assert_allclose(s.mean, 2 * e.mean + lap.mean)
    np.testing.assert_allclose(s.cov, 2 * e.cov + lap.cov)
    ts = np.array([[0.2, -0.4], [1.0, 1.0]])
    np.testing.assert_allclose(
        s.characteristic_function(ts),
        e.characteristic_function(ts) ** 2 * lap.characteristic_function(ts),
        atol=1e-15,
    )
    assert_moments_match(s, 200_000, seed=71)
    assert_cf_matches(s, 100_000, seed=72, ts=ts)
    with pytest.raises(NotImplementedError, match=r"no closed-form density"):
        s.pdf([0.0, 0.0])
    with pytest.raises(ValueError, match=r"^other: expected a random vector of dimension 2"):
        e + Exponential([1.0])


def test_gaussian_approximation():
    u = Uniform([0.0, 0.0], [1.0, 2.0])
    g = u.gaussian_approximation()
    assert isinstance(g, Gaussian)
    np.testing.assert_allclose(g.mean, u.mean)
    np.testing.assert_allclose(g.cov, u.cov)


def test_concatenate_argument_errors():
    g = Gaussian([0.0], [[1.0]])
    with pytest.raises(ValueError, match=r"^rvs: expected a non-empty sequence"):
        concatenate([])
    with pytest.raises(TypeError, match=r"^rvs\[1\]: expected a RandomVector"):
        concatenate([g, 3.0])
    with pytest.raises(TypeError, match=r"^rvs: expected a non-empty sequence"):
        concatenate(g)
    assert concatenate([g]) is g


# ----------------------------------------------------------------------------------------
# property tests: affine composition
# ----------------------------------------------------------------------------------------
def _matrix(rows, cols):
    return arrays(np.float64, (rows, cols), elements=st.floats(-3, 3, allow_nan=False))


@st.composite
def _two_maps(draw, d):
    q1 = draw(st.integers(1, 4))
    q2 = draw(st.integers(1, 4))
    F1 = draw(_matrix(q1, d))
    F2 = draw(_matrix(q2, q1))
    c1 = draw(arrays(np.float64, (q1,), elements=st.floats(-3, 3, allow_nan=False)))
    c2 = draw(arrays(np.float64, (q2,), elements=st.floats(-3, 3, allow_nan=False)))
    return F1, c1, F2, c2


_BASES = {
    "gaussian": Gaussian([1.0, -1.0, 0.5], [[2.0, 0.3, 0.0], [0.3, 1.0, 0.2], [0.0, 0.2, 0.5]]),
    "exponential": Exponential([0.5, 1.0, 2.0], loc=[0.0, 1.0, -1.0]),
    "uniform": Uniform([-1.0, 0.0, 2.0], [1.0, 0.5, 3.0]),
    "laplace": Laplace([0.0, 1.0, 2.0], [1.0, 0.5, 0.25]),
}


@pytest.mark.parametrize("name", sorted(_BASES))
@settings(max_examples=40, deadline=None, derandomize=True, database=None)
@given(maps=_two_maps(3), t_seed=st.integers(0, 2**16))
def test_affine_composition_property(name, maps, t_seed):
    """affine(F1, c1).affine(F2, c2) == affine(F2 F1, F2 c1 + c2) (mean, cov, CF, samples)."""
    x = _BASES[name]
    F1, c1, F2, c2 = maps
    two_step = x.affine(F1, c1).affine(F2, c2)
    direct = x.affine(F2 @ F1, F2 @ c1 + c2)
    ts = 0.3 * np.random.default_rng(t_seed).standard_normal((4, F2.shape[0]))
    scale = 1.0 + np.max(np.abs(direct.cov))
    same_law(two_step, direct, ts, atol=1e-9 * scale)
    if not x.is_gaussian:  # same base draws ⇒ same samples
        np.testing.assert_allclose(
            two_step.sample(20, rng=1), direct.sample(20, rng=1), atol=1e-9 * scale
        )


# ----------------------------------------------------------------------------------------
# pickling and repr
# ----------------------------------------------------------------------------------------
def test_pickle_composites_and_gaussian():
    g = Gaussian([0.0, 1.0], [[1.0, 0.5], [0.5, 2.0]])
    e = Exponential([1.0, 2.0])
    objs = [
        g,
        Gaussian([0.0, 0.0], [[1.0, 1.0], [1.0, 1.0]]),
        np.array([[1.0, 2.0]]) @ e,
        concatenate([g, e]),
        g + e,
    ]
    for rv in objs:
        back = pickle.loads(pickle.dumps(rv))
        assert type(back) is type(rv)
        np.testing.assert_array_equal(back.mean, rv.mean)
        np.testing.assert_array_equal(back.cov, rv.cov)
        np.testing.assert_array_equal(back.sample(7, rng=3), rv.sample(7, rng=3))
        assert repr(back) == repr(rv)
    back = pickle.loads(pickle.dumps(g))
    with pytest.raises(ValueError):
        back.mean[0] = 1.0  # still read-only after unpickling


def test_repr_readable():
    assert repr(Gaussian([0.0], [[2.0]])) == "Gaussian(mean=[0], cov=[[2.]])"
    assert "rank=1" in repr(Gaussian([0.0, 0.0], [[1.0, 1.0], [1.0, 1.0]]))
    assert "20 entries" in repr(Gaussian.standard(20))
    assert repr(Uniform([0.0], [1.0])) == "Uniform(lower=[0], upper=[1])"
    assert repr(Exponential([2.0])) == "Exponential(rate=[2], loc=[0])"
    assert repr(Laplace([0.0], [1.5])) == "Laplace(loc=[0], scale=[1.5])"
    r = repr(concatenate([Exponential([1.0]), Gaussian([0.0], [[1.0]])]).iid(3))
    assert r.startswith("IndependentConcatenation([") and "Exponential" in r


def test_support_set_box():
    u = Uniform([0.0, -1.0], [1.0, 2.0])
    P = u.support_set()
    assert P.contains(u.sample(100, rng=0)).all()
    assert not P.contains(np.array([1.5, 0.0]))
    with pytest.raises(ValueError, match=r"support_set: .*unbounded"):
        Exponential([1.0]).support_set()
