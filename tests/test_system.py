"""LinearSystem: lifted matrices, LTV ordering, c2d, validation."""

import numpy as np
import pytest
import scipy.linalg

from sreach_gym.models import Gaussian, LinearSystem, Polytope, c2d


def _random_ltv(rng, n=3, m=2, p=2, N=6):
    As = [np.eye(n) + 0.3 * rng.standard_normal((n, n)) for _ in range(N)]
    Bs = [rng.standard_normal((n, m)) for _ in range(N)]
    Fs = [rng.standard_normal((n, p)) for _ in range(N)]
    U = Polytope.box(-np.ones(m), np.ones(m))
    return LinearSystem(As, Bs, input_set=U, disturbance=Gaussian(np.zeros(p), np.eye(p)), F=Fs)


def test_lifted_matches_step_by_step_for_noncommuting_ltv():
    rng = np.random.default_rng(0)
    N = 6
    sys = _random_ltv(rng, N=N)
    # the A_k genuinely do not commute (SReachTools' product order would be wrong here)
    A0, A1 = sys.state_matrix(0), sys.state_matrix(1)
    assert np.linalg.norm(A0 @ A1 - A1 @ A0) > 1e-2
    Abar, H, E = sys.lifted(N)
    k = 20
    x0 = rng.standard_normal((k, 3))
    U = rng.standard_normal((k, 2 * N))
    W = rng.standard_normal((k, 2 * N))
    lifted = (x0 @ Abar.T + U @ H.T + W @ E.T).reshape(k, N, 3)
    stepped = sys.simulate_steps(x0, U, W, N)[:, 1:]
    assert np.max(np.abs(lifted - stepped)) <= 1e-10 * max(1.0, np.max(np.abs(stepped)))
    # block (t, s) of H is A_t ... A_{s+1} B_s — later matrices on the left (3.3)
    t, s = 4, 1
    blk = H[3 * t : 3 * t + 3, 2 * s : 2 * s + 2]
    want = sys.state_matrix(4) @ sys.state_matrix(3) @ sys.state_matrix(2) @ sys.input_matrix(1)
    assert np.allclose(blk, want, atol=1e-12)
    assert np.allclose(sys.transition(0, 3), sys.state_matrix(2) @ sys.state_matrix(1) @ sys.state_matrix(0))


def test_lifted_matches_sreachtools_getconcatmats_data():
    # SReachTools tests/data/getConcatMatsData.mat: T = 0.25, A = [1 T; 0 1], B = F = [T^2; T]
    T = 0.25
    A = np.array([[1, T], [0, 1]])
    B = np.array([[T**2], [T]])
    sys = LinearSystem(A, B, input_set=Polytope.box([-1], [1]), disturbance=Gaussian([0.0], [[4.0]]), F=B)
    Abar, H, E = sys.lifted(10)
    assert Abar.shape == (20, 2) and H.shape == (20, 10) and E.shape == (20, 10)
    expected = np.array(
        [
            [0.0625, 0, 0, 0],
            [0.25, 0, 0, 0],
            [0.125, 0.0625, 0, 0],
            [0.25, 0.25, 0, 0],
            [0.1875, 0.125, 0.0625, 0],
            [0.25, 0.25, 0.25, 0],
        ]
    )
    assert np.allclose(H[:6, :4], expected, atol=1e-12)
    assert np.allclose(E, H)
    assert np.allclose(Abar, np.vstack([np.linalg.matrix_power(A, k) for k in range(1, 11)]))
    assert sys.lifted(10)[0] is Abar  # cached


def test_lifted_input_constraints_and_mean_cov():
    sys = LinearSystem(np.eye(2), np.eye(2), input_set=Polytope.box([-1, -2], [1, 2]),
                       disturbance=Gaussian(np.array([0.1, 0.0]), np.diag([1.0, 2.0])))
    P, q = sys.lifted_input_constraints(3)
    assert P.shape == (12, 6) and q.shape == (12,)
    U = np.array([1, 2, -1, -2, 0.5, 0])
    assert np.all(P @ U <= q + 1e-12)
    assert not np.all(P @ (U * 1.1) <= q)
    mean, cov = sys.lifted_mean_cov(np.zeros(2), 3, U)
    assert np.allclose(mean[-2:], U.reshape(3, 2).sum(0) + 3 * np.array([0.1, 0]))
    assert np.allclose(cov[-2:, -2:], 3 * np.diag([1.0, 2.0]))


def test_c2d_matches_matrix_exponential_and_integral():
    Ac = np.array([[0.0, 1.0], [-2.0, -0.3]])
    Bc = np.array([[0.0], [1.0]])
    A, B, _ = c2d(Ac, Bc, 0.5)
    assert np.allclose(A, scipy.linalg.expm(0.5 * Ac), rtol=1e-12)
    # B = A_c^{-1} (A - I) B_c for invertible A_c
    assert np.allclose(B, np.linalg.solve(Ac, (A - np.eye(2)) @ Bc), rtol=1e-10)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(A=np.ones((2, 3))), "A"),
        (dict(A=np.eye(2), B=np.ones((3, 1)), input_set=Polytope.box([-1], [1])), "B"),
        (dict(A=np.eye(2), B=np.ones((2, 1))), "input_set"),
        (dict(A=np.eye(2), B=np.ones((2, 1)), input_set=Polytope.box([-1, -1], [1, 1])), "input_set"),
        (dict(A=np.eye(2), disturbance=Gaussian(np.zeros(3), np.eye(3))), "F"),
        (dict(A=[np.eye(2), np.eye(2)], B=[np.ones((2, 1))] * 3, input_set=Polytope.box([-1], [1])), "lengths"),
        (dict(A=np.array([[1.0, np.nan], [0, 1]])), "A"),
    ],
)
def test_bad_systems_raise_naming_the_argument(kwargs, match):
    with pytest.raises((ValueError, TypeError), match=match):
        LinearSystem(**kwargs)


def test_horizon_validation():
    sys = LinearSystem([np.eye(2)] * 3)
    with pytest.raises(ValueError, match="horizon"):
        sys.lifted(4)
    with pytest.raises(ValueError, match="horizon"):
        sys.lifted(0)
    with pytest.raises(ValueError, match="k"):
        sys.state_matrix(3)
