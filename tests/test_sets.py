"""Stochastic reach sets: ``sreach_set`` (Alg. 6 chance-open, genzps-open, Lagrangian dispatch).

Soundness checks on the §5.8.1 / Fig. 5.4 double integrator (reach-avoid, T = 0.1,
U = [-1, 1], Σ = 0.01 I, T_i = [-1, 1]², T_N = [-0.5, 0.5]², N = 5):

* every vertex's DP value (grid DP (4.3) at x-step 0.05, u-step 0.1) is ≥ α − GRID_ERR. The
  DP is a feedback value V_0* ≥ the open-loop W_0* ≥ the chance-open certificate, up to the
  grid error; measured: at the chance-open vertices the DPs at steps 0.05 and 0.025 differ
  by ≤ 0.0064 (first-order quadrature, so err(0.05) ≈ that difference), GRID_ERR = 0.02;
* Monte Carlo from each vertex with its certified open-loop controller (the shared
  simulator, 10⁴ seeded samples) is ≥ α − 3σ_MC.

The most-safe chance-open bound of this problem is 0.9447, so α ∈ {0.6, 0.8, 0.9} give
non-empty chance-open sets and α = 0.95 an empty one.
"""

import concurrent.futures as cf
import math

import numpy as np
import pytest

from sreach_gym.models import Polytope, ReachProblem, TargetTube, problems, simulate
from safety_filters.reach import SetResult, interpolate_set, sreach_dynprog, sreach_set
from safety_filters.reach.directions import circle_directions
from safety_filters.reach.interpolate import interpolation_weight

GRID_ERR = 0.02
N_MC = 10_000


@pytest.fixture(scope="module")
def di():
    return problems.double_integrator()


@pytest.fixture(scope="module")
def dp(di):
    return sreach_dynprog(di, 0.05, 0.1)


@pytest.fixture(scope="module")
def sets(di):
    out = {}
    for a in (0.6, 0.8, 0.9):
        out[a] = sreach_set(di, a, "chance-open", circle_directions(16), compute_style="all", progress=False)
    return out


def _mc(problem, x0, controller, seed=0, n=N_MC):
    s = simulate(problem.system, x0, problem.horizon, controller, n_samples=n, rng=seed, tube=problem.tube,
                 keep_states=False)
    return s.probability, s.standard_error


def _check_vertices(problem, res, level, dp, n_mc_vertices=None):
    assert res.vertices.shape[0] == len(res.vertex_controllers) == res.vertex_bounds.size
    vals = dp.value(0, res.vertices)
    assert np.all(vals >= level - GRID_ERR), (vals.min(), level)
    idx = range(res.vertices.shape[0]) if n_mc_vertices is None else np.linspace(
        0, res.vertices.shape[0] - 1, n_mc_vertices).astype(int)
    for j in idx:
        p, se = _mc(problem, res.vertices[j], res.vertex_controllers[j], seed=int(j))
        assert p >= level - 3 * se, (j, p, se, level)


# ----------------------------------------------------------------------------- chance-open
@pytest.mark.parametrize("alpha", [0.6, 0.8, 0.9])
def test_chance_open_vertices_certified_dp_and_mc(di, dp, sets, alpha):
    res = sets[alpha]
    assert isinstance(res, SetResult) and res.status == "ok" and not res.is_empty
    assert res.method == "chance-open" and res.alpha == alpha
    # certificates: every vertex bound >= alpha, the most-safe state is the best bound
    assert np.all(res.vertex_bounds >= alpha)
    assert res.most_safe_probability == pytest.approx(0.9447, abs=2e-3)
    assert np.all(res.vertex_bounds <= res.most_safe_probability + 1e-9)
    # the polytope is the hull of the vertices and lies in T_0
    assert np.all(res.polytope.contains(res.vertices, tol=1e-7))
    assert np.all(di.tube.contains_initial(res.vertices, tol=1e-9))
    _check_vertices(di, res, alpha, dp, n_mc_vertices=None if alpha == 0.8 else 12)


def test_chance_open_sets_nested_and_styles(di, sets):
    # higher threshold -> smaller set (same directions, 'all')
    v = [sets[a].volume() for a in (0.6, 0.8, 0.9)]
    assert v[0] > v[1] > v[2] > 0
    # 'all' contains each single style (it is the hull of their points)
    for style in ("max_safe_init", "cheby", "mve"):
        r = sreach_set(di, 0.8, "chance-open", circle_directions(16), compute_style=style, progress=False)
        assert r.status == "ok" and np.all(r.vertex_bounds >= 0.8)
        assert np.all(sets[0.8].polytope.contains(r.vertices, tol=1e-7))


def test_chance_open_empty_above_most_safe(di):
    r = sreach_set(di, 0.95, "chance-open", circle_directions(8), progress=False)
    assert r.status == "empty" and r.is_empty and r.polytope.is_empty()
    assert r.most_safe_probability < 0.95
    with pytest.raises(ValueError, match="alpha"):  # one rule for alpha everywhere: (0, 1)
        sreach_set(di, 1.0, "chance-open", circle_directions(8), progress=False)


def test_hull_points_have_certified_mixed_controllers(di, sets):
    """Any point of the hull, with the convex combination of the vertex controllers, keeps a
    certificate >= alpha (the LP feasible set is convex) -- checked a posteriori."""
    from safety_filters.reach.sets import alpha_level_lp

    res = sets[0.8]
    b = alpha_level_lp(di, 0.8, 1e-3)
    rng = np.random.default_rng(3)
    Us = np.array([c.d for c in res.vertex_controllers])
    for _ in range(20):
        lam = rng.dirichlet(np.ones(res.vertices.shape[0]) * 0.3)
        x, U = lam @ res.vertices, lam @ Us
        bound, _ = b.certificate(x, U)
        assert bound >= 0.8 - 1e-6


# ----------------------------------------------------------------------------- genzps-open
def test_genzps_open_vertices_dp_and_mc(di, dp, sets):
    res = sreach_set(di, 0.8, "genzps-open", circle_directions(8), compute_style="max_safe_init",
                     progress=False, tol_bisect=3e-3, accuracy=1e-2, rng=0)
    assert res.method == "genzps-open" and res.status == "ok" and not res.is_empty
    kinds = res.extra["vertex_kind"]
    assert len(kinds) == res.vertices.shape[0]
    assert set(kinds) <= {"genzps", "chance-open", "anchor:genzps"} and "genzps" in kinds
    assert np.all(res.vertex_bounds >= 0.8)
    # bracketed by the chance-open set (lower) and T_0 (upper)
    lower = res.extra["chance_open"]
    assert np.all(di.tube.contains_initial(res.vertices, tol=1e-9))
    # same anchor and directions: the genzps set contains the chance-open bracket
    assert np.all(res.polytope.contains(lower.vertices, tol=1e-6))
    assert res.volume() >= lower.volume() * (1 - 1e-6)
    _check_vertices(di, res, 0.8, dp)


def test_genzps_open_below_half(di, dp):
    """genzps-open has no alpha >= 0.5 restriction (no chance-open bracket then)."""
    res = sreach_set(di, 0.45, "genzps-open", circle_directions(4), progress=False, tol_bisect=5e-2,
                     accuracy=1e-2, rng=1)
    assert res.status == "ok" and not res.is_empty and "chance_open" not in res.extra
    assert np.all(res.vertex_bounds >= 0.45)
    _check_vertices(di, res, 0.45, dp)


# ----------------------------------------------------------------------------- interpolation
def test_interpolated_set_vertices_certified(di, dp, sets):
    """Thm. 8 / 9d: θ K(0.6) ⊕ (1 − θ) K(0.9) ⊆ K(0.85); each interpolated vertex
    θ a + (1 − θ) b is checked with the mixed open-loop controller θ U_a + (1 − θ) U_b
    (W_0 is log-concave in (x0, U), Thm. 9b, so its value is ≥ 0.6^θ 0.9^(1−θ) = 0.85)."""
    A, B = sets[0.6], sets[0.9]
    beta = 0.85
    P = interpolate_set(A.polytope, 0.6, B.polytope, 0.9, beta)
    th = interpolation_weight(0.6, 0.9, beta)
    V = P.vertices()
    assert V.shape[0] >= 3
    assert np.all(dp.value(0, V) >= beta - GRID_ERR)
    UA = np.array([c.d for c in A.vertex_controllers])
    UB = np.array([c.d for c in B.vertex_controllers])
    pairs = th * A.vertices[:, None, :] + (1 - th) * B.vertices[None, :, :]
    for j, v in enumerate(V):
        dist = np.linalg.norm(pairs - v, axis=2)
        ia, ib = np.unravel_index(np.argmin(dist), dist.shape)
        assert dist[ia, ib] < 1e-6
        U = th * UA[ia] + (1 - th) * UB[ib]
        p, se = _mc(di, v, U, seed=100 + j)
        assert p >= beta - 3 * se, (j, p, se)


# ----------------------------------------------------------------------------- slices
def test_cwh_zero_velocity_slice():
    prob = problems.cwh(variant="P1")
    r = sreach_set(prob, 0.8, "chance-open", circle_directions(16), compute_style="cheby",
                   init_set={2: 0.0, 3: 0.0}, progress=False)
    assert r.status == "ok" and r.vertices.shape[1] == 4 and r.vertices.shape[0] >= 8
    assert np.allclose(r.vertices[:, 2:], 0.0, atol=1e-12)
    assert np.all(r.vertex_bounds >= 0.8)
    assert 1.0 < r.volume() < 2.5  # the slice area (the 4-D volume is 0)
    for j in (0, r.vertices.shape[0] // 2):
        p, se = _mc(prob, r.vertices[j], r.vertex_controllers[j], seed=j)
        assert p >= 0.8 - 3 * se
    # the same slice given as equalities (Aeq, beq), and directions in slice coordinates
    Aeq = np.array([[0, 0, 1.0, 0], [0, 0, 0, 1.0]])
    r2 = sreach_set(prob, 0.8, "chance-open", circle_directions(16, n=4), compute_style="cheby",
                    init_set=(Aeq, np.zeros(2)), progress=False)
    assert r2.volume() == pytest.approx(r.volume(), rel=1e-6)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots()
    assert r.plot(ax, dims=(0, 1)) is not None
    plt.close(fig)


def test_anesthesia_slice_default_directions():
    prob = problems.anesthesia()
    r = sreach_set(prob, 0.99, "chance-open", compute_style="max_safe_init", init_set={2: 5.0},
                   progress=False)
    assert r.status == "ok" and r.directions_total == 32
    assert np.allclose(r.vertices[:, 2], 5.0) and np.all(r.vertex_bounds >= 0.99)


# ----------------------------------------------------------------------------- anytime / executors
def test_time_budget_and_executor(di, sets):
    r = sreach_set(di, 0.8, "chance-open", circle_directions(256), compute_style="max_safe_init",
                   progress=False, time_budget=0.05)
    assert r.status == "time-budget" and r.directions_done < r.directions_total
    assert np.all(r.vertex_bounds >= 0.8)
    ref = sreach_set(di, 0.8, "chance-open", circle_directions(16), compute_style="cheby", progress=False)
    with cf.ThreadPoolExecutor(2) as ex:
        r2 = sreach_set(di, 0.8, "chance-open", circle_directions(16), compute_style="cheby",
                        progress=False, executor=ex)
    assert r2.status == "ok" and r2.extra["executor"] == "ThreadPoolExecutor"
    assert r2.volume() == pytest.approx(ref.volume(), rel=1e-6)


def test_process_pool_and_failing_executor(di):
    """A spawn process pool (the batch function and its data pickle) and an executor whose
    batches fail (they are re-solved serially) give the serial answer."""
    import multiprocessing as mp

    D = circle_directions(8)
    ref = sreach_set(di, 0.8, "chance-open", D, compute_style="cheby", progress=False)
    with cf.ProcessPoolExecutor(1, mp_context=mp.get_context("spawn")) as ex:
        r = sreach_set(di, 0.8, "chance-open", D, compute_style="cheby", progress=False, executor=ex)
    assert r.status == "ok" and r.directions_done == 8
    assert np.allclose(r.vertices, ref.vertices, atol=1e-9)

    class Broken(cf.Executor):
        def submit(self, fn, *args, **kwargs):
            f = cf.Future()
            f.set_exception(RuntimeError("worker died"))
            return f

    r = sreach_set(di, 0.8, "chance-open", D, compute_style="cheby", progress=False, executor=Broken())
    assert r.status == "ok" and r.extra["batch_errors"] and np.allclose(r.vertices, ref.vertices, atol=1e-9)


# ----------------------------------------------------------------------------- Lagrangian
def test_lagrangian_dispatch(dp):
    prob = problems.double_integrator(sampling_time=0.25, u_max=0.1, noise_var=0.001, tube="viability")
    under = sreach_set(prob, 0.8, "lag-under", progress=False)
    over = sreach_set(prob, 0.8, "lag-over", progress=False)
    assert under.method == "lag-under" and over.method == "lag-over"
    assert not under.is_empty and not over.is_empty
    assert "lagrangian" in under.extra
    assert np.all(over.polytope.contains(under.vertices, tol=1e-7))
    assert np.all(under.vertex_bounds == 0.8) and np.all(np.isnan(over.vertex_bounds))


# ----------------------------------------------------------------------------- bad input
@pytest.mark.parametrize("alpha", [0.0, -0.1, 1.0, 1.5, float("nan"), "high"])
def test_bad_alpha(di, alpha):
    with pytest.raises(TypeError if isinstance(alpha, str) else ValueError, match="alpha"):
        sreach_set(di, alpha, "chance-open", progress=False)


def test_chance_open_needs_alpha_half(di):
    with pytest.raises(ValueError, match="alpha >= 0.5"):
        sreach_set(di, 0.4, "chance-open", progress=False)


def test_bad_directions(di):
    with pytest.raises(ValueError, match="directions"):
        sreach_set(di, 0.8, "chance-open", np.ones((4, 3)), progress=False)
    with pytest.raises(ValueError, match="zero vector"):
        sreach_set(di, 0.8, "chance-open", np.zeros((2, 2)), progress=False)
    prob = problems.cwh(variant="P1")
    with pytest.raises(ValueError, match="slice"):  # has a velocity component
        sreach_set(prob, 0.8, "chance-open", np.array([[1.0, 0, 0.5, 0]]), init_set={2: 0.0, 3: 0.0},
                   progress=False)
    with pytest.raises(ValueError, match="directions"):
        sreach_set(prob, 0.8, "chance-open", np.ones((4, 3)), init_set={2: 0.0, 3: 0.0}, progress=False)


def test_bad_tubes_and_slices(di):
    # unbounded T_0
    half = Polytope(np.array([[1.0, 0.0]]), np.array([1.0]))
    T = di.tube
    tube = TargetTube([half] + [T[k] for k in range(1, len(T))])
    prob = ReachProblem(di.system, tube)
    with pytest.raises(ValueError, match="unbounded"):
        sreach_set(prob, 0.8, "chance-open", progress=False)
    # a slice that misses T_0, and a slice that fixes everything
    with pytest.raises(ValueError, match="init_set"):
        sreach_set(di, 0.8, "chance-open", init_set={1: 5.0}, progress=False)
    with pytest.raises(ValueError, match="init_set"):
        sreach_set(di, 0.8, "chance-open", init_set={0: 0.0, 1: 0.0}, progress=False)
    with pytest.raises(ValueError, match="init_set"):
        sreach_set(di, 0.8, "chance-open", init_set=(np.array([[1.0, 0.0], [2.0, 0.0]]), np.array([0.0, 1.0])),
                   progress=False)


def test_bad_options(di):
    with pytest.raises(ValueError, match="method"):
        sreach_set(di, 0.8, "chance-closed", progress=False)
    with pytest.raises(ValueError, match="compute_style"):
        sreach_set(di, 0.8, "chance-open", compute_style="best", progress=False)
    with pytest.raises(TypeError, match=r"unknown option\(s\) \['tol_bisect'\]; valid options"):
        sreach_set(di, 0.8, "chance-open", tol_bisect=0.1, progress=False)
    with pytest.raises(ValueError, match="time_budget"):
        sreach_set(di, 0.8, "chance-open", time_budget=-1, progress=False)
    with pytest.raises(ValueError, match="directions"):
        sreach_set(di, 0.8, "lag-under", circle_directions(4), progress=False)
