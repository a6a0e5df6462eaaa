"""Stochastic reach sets: ``sreach_set`` (Alg. 6 chance-open, genzps-open, Lagrangian dispatch).

Soundness checks (tests marked ``certificate``) on the §5.8.1 / Fig. 5.4 double integrator
(reach-avoid, T = 0.1, U = [-1, 1], Σ = 0.01 I, T_i = [-1, 1]², T_N = [-0.5, 0.5]², N = 5):

* every certified vertex's bound against the independent Boole bound of its own open-loop
  controller (tests/soundness.py: numpy/scipy from the lifted matrices and the disturbance's
  covariance, never ``safety_filters.reach.chance``), two-sided: between that exact bound
  minus the PWA slack of η = 1e-3 and the exact bound (above it is a false certificate);
* every vertex's DP value (grid DP (4.3) at x-step 0.05, u-step 0.1) is ≥ α − GRID_ERR. The
  DP is a feedback value V_0* ≥ the open-loop W_0* ≥ the chance-open certificate, up to the
  grid error; measured: at the chance-open vertices the DPs at steps 0.05 and 0.025 differ
  by ≤ 0.0064 (first-order quadrature, so err(0.05) ≈ that difference), GRID_ERR = 0.02;
* an independent Monte Carlo from each vertex with its certified open-loop controller
  (X = Ā x0 + H U + E W, N_MC = 10⁴ seeded samples) is ≥ its bound − z·SE, z = Z_LEVEL = 3.09
  (one-sided level 1e-3 per check).

The most-safe chance-open bound of this problem is 0.9447, so α ∈ {0.6, 0.8, 0.9} give
non-empty chance-open sets and α = 0.95 an empty one.
"""

import concurrent.futures as cf
import math

import numpy as np
import pytest

from sreach_gym.models import Polytope, ReachProblem, TargetTube, problems
from safety_filters.reach import SetResult, interpolate_set, sreach_dynprog, sreach_point, sreach_set
from safety_filters.reach.directions import circle_directions
from safety_filters.reach.interpolate import interpolation_weight
from soundness import (
    assert_boole_certificate,
    assert_close_to_reference,
    assert_mc_lower_bound,
    independent_boole,
    independent_mc,
)

GRID_ERR = 0.02
N_MC = 10_000
PWA_ACCURACY = 1e-3  # sreach_set's default η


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
    """Independent MC probability of the tube (tests/soundness.py)."""
    ins, viol = independent_mc(problem, x0, controller, n, seed)
    assert not np.any(viol)
    return float(np.mean(ins))


def _certified(res):
    """Indices of the vertices that carry a chance-open certificate (genzps vertices are
    approximations: ``vertex_kind`` 'genzps')."""
    kinds = res.extra.get("vertex_kind", ["chance-open"] * res.vertices.shape[0])
    return [j for j, k in enumerate(kinds) if "genzps" not in k]


def _check_boole(problem, res, level):
    """Every certified vertex: level ≤ bound, and the bound against the independent Boole
    bound of its controller (two-sided with the PWA slack)."""
    idx = _certified(res)
    for j in idx:
        ref = independent_boole(problem, res.vertices[j], res.vertex_controllers[j], pwa_accuracy=PWA_ACCURACY)
        assert res.vertex_bounds[j] >= level
        assert_boole_certificate(res.vertex_bounds[j], ref, f"{res.method} set vertex {j} (alpha {res.alpha})")
    return idx


def _check_vertices(problem, res, level, dp, n_mc_vertices=None):
    assert res.vertices.shape[0] == len(res.vertex_controllers) == res.vertex_bounds.size
    certified = set(_check_boole(problem, res, level))
    vals = dp.value(0, res.vertices)
    assert np.all(vals >= level - GRID_ERR), (vals.min(), level)
    idx = range(res.vertices.shape[0]) if n_mc_vertices is None else np.linspace(
        0, res.vertices.shape[0] - 1, n_mc_vertices).astype(int)
    for j in idx:
        p = _mc(problem, res.vertices[j], res.vertex_controllers[j], seed=int(j))
        bound = res.vertex_bounds[j] if j in certified else level  # an approximation: its level
        assert_mc_lower_bound(bound, p, N_MC, f"{res.method} set vertex {j}")


def _check_most_safe(problem, res):
    """The most-safe bound (5.18) equals the chance-open point certificate at x_max (a second
    method: the same LP with x0 fixed), checked against its independent Boole bound (and the
    point result's ``boole_exact`` equals that bound)."""
    pt = sreach_point(problem, res.most_safe_state, "chance-open")
    assert_close_to_reference(res.most_safe_probability, pt.probability, 1e-6, "most-safe bound vs chance-open point")
    ref = independent_boole(problem, res.most_safe_state, pt.controller, pwa_accuracy=PWA_ACCURACY)
    assert_boole_certificate(pt.probability, ref, "chance-open at the most-safe state")
    assert_close_to_reference(pt.extra["boole_exact"], ref.exact, 1e-10 + 1e-6 * ref.risk, "boole_exact at x_max")
    return ref


# ----------------------------------------------------------------------------- chance-open
@pytest.mark.certificate
@pytest.mark.parametrize("alpha", [0.6, 0.8, 0.9])
def test_chance_open_vertices_certified_dp_and_mc(di, dp, sets, alpha):
    """Alg. 6 chance-open sets: every vertex bound against the independent Boole bound of its
    controller, the DP value and an independent MC (module docstring); the most-safe bound
    against the chance-open point method at x_max (second method) and its Boole bound."""
    res = sets[alpha]
    assert isinstance(res, SetResult) and res.status == "ok" and not res.is_empty
    assert res.method == "chance-open" and res.alpha == alpha
    # certificates: every vertex bound >= alpha, the most-safe state is the best bound
    assert np.all(res.vertex_bounds >= alpha)
    assert res.most_safe_probability == pytest.approx(0.9447, abs=2e-3)  # measured (regression)
    assert np.all(res.vertex_bounds <= res.most_safe_probability + 1e-9)
    _check_most_safe(di, res)
    # the polytope is the hull of the vertices and lies in T_0
    assert np.all(res.polytope.contains(res.vertices, tol=1e-7))
    assert np.all(di.tube.contains_initial(res.vertices, tol=1e-9))
    _check_vertices(di, res, alpha, dp, n_mc_vertices=None if alpha == 0.8 else 12)


@pytest.mark.certificate
def test_chance_open_sets_nested_and_styles(di, sets):
    """Higher α, smaller set; 'all' contains every single style's points; each style's vertex
    bounds against the independent Boole bounds of their controllers (two-sided)."""
    # higher threshold -> smaller set (same directions, 'all')
    v = [sets[a].volume() for a in (0.6, 0.8, 0.9)]
    assert v[0] > v[1] > v[2] > 0
    # 'all' contains each single style (it is the hull of their points)
    for style in ("max_safe_init", "cheby", "mve"):
        r = sreach_set(di, 0.8, "chance-open", circle_directions(16), compute_style=style, progress=False)
        assert r.status == "ok" and np.all(r.vertex_bounds >= 0.8)
        assert len(_check_boole(di, r, 0.8)) == r.vertices.shape[0]
        assert np.all(sets[0.8].polytope.contains(r.vertices, tol=1e-7))


@pytest.mark.certificate
def test_chance_open_empty_above_most_safe(di):
    """α = 0.95 is above the most-safe bound: an empty set, and the most-safe bound is the
    chance-open point certificate at x_max (second method), within the PWA slack of its
    independent Boole bound — so the exact Boole bound there is below 0.95 too."""
    r = sreach_set(di, 0.95, "chance-open", circle_directions(8), progress=False)
    assert r.status == "empty" and r.is_empty and r.polytope.is_empty()
    assert r.most_safe_probability < 0.95
    ref = _check_most_safe(di, r)
    assert ref.exact < 0.95
    with pytest.raises(ValueError, match="alpha"):  # one rule for alpha everywhere: (0, 1)
        sreach_set(di, 1.0, "chance-open", circle_directions(8), progress=False)


@pytest.mark.certificate
def test_hull_points_have_certified_mixed_controllers(di, sets):
    """Any point of the hull, with the convex combination of the vertex controllers, keeps a
    certificate >= alpha (the LP feasible set is convex) -- checked a posteriori, and each
    mixed certificate against the independent Boole bound of the mixed controller (two-sided,
    PWA slack) and an independent MC (n = 10⁴, z = 3.09) for 5 of the 20 points."""
    from safety_filters.reach.sets import alpha_level_lp

    res = sets[0.8]
    b = alpha_level_lp(di, 0.8, 1e-3)
    rng = np.random.default_rng(3)
    Us = np.array([c.d for c in res.vertex_controllers])
    for k in range(20):
        lam = rng.dirichlet(np.ones(res.vertices.shape[0]) * 0.3)
        x, U = lam @ res.vertices, lam @ Us
        bound, _ = b.certificate(x, U)
        assert bound >= 0.8 - 1e-6
        ref = independent_boole(di, x, U, pwa_accuracy=PWA_ACCURACY)
        assert_boole_certificate(bound, ref, f"hull point {k}")
        assert ref.exact >= 0.8 - 1e-6
        if k % 4 == 0:
            assert_mc_lower_bound(bound, _mc(di, x, U, seed=200 + k), N_MC, f"hull point {k}")


# ----------------------------------------------------------------------------- genzps-open
@pytest.mark.certificate
def test_genzps_open_vertices_dp_and_mc(di, dp, sets):
    """genzps-open set (an approximation) bracketed by its chance-open set: the bracket's and
    the certified vertices' bounds against their independent Boole bounds (two-sided), every
    vertex's DP value ≥ α − GRID_ERR and independent MC ≥ α (or its bound) − z·SE."""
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
    assert len(_check_boole(di, lower, 0.8)) == lower.vertices.shape[0]
    _check_vertices(di, res, 0.8, dp)


def test_genzps_open_below_half(di, dp):
    """genzps-open has no alpha >= 0.5 restriction (no chance-open bracket then)."""
    res = sreach_set(di, 0.45, "genzps-open", circle_directions(4), progress=False, tol_bisect=5e-2,
                     accuracy=1e-2, rng=1)
    assert res.status == "ok" and not res.is_empty and "chance_open" not in res.extra
    assert np.all(res.vertex_bounds >= 0.45)
    _check_vertices(di, res, 0.45, dp)


# ----------------------------------------------------------------------------- interpolation
@pytest.mark.certificate
def test_interpolated_set_vertices_certified(di, dp, sets):
    """Thm. 8 / 9d: θ K(0.6) ⊕ (1 − θ) K(0.9) ⊆ K(0.85); each interpolated vertex
    θ a + (1 − θ) b is checked with the mixed open-loop controller θ U_a + (1 − θ) U_b
    (W_0 is log-concave in (x0, U), Thm. 9b, so its value is ≥ 0.6^θ 0.9^(1−θ) = 0.85) by an
    independent MC (N_MC = 10⁴, z = 3.09); the two sets it is built from have their vertex
    bounds checked against the independent Boole bounds of their controllers (two-sided)."""
    A, B = sets[0.6], sets[0.9]
    for S in (A, B):
        assert len(_check_boole(di, S, S.alpha)) == S.vertices.shape[0]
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
        assert_mc_lower_bound(beta, _mc(di, v, U, seed=100 + j), N_MC, f"interpolated vertex {j}")


# ----------------------------------------------------------------------------- slices
@pytest.mark.certificate
def test_cwh_zero_velocity_slice():
    """The CWH zero-velocity slice at α = 0.8 (cwhSReachSet.m): vertex bounds against the
    independent Boole bounds of their controllers (two-sided) and an independent MC (N_MC,
    z = 3.09) at two vertices; the most-safe bound against SReachTools' published 0.87 and
    the chance-open point method at x_max; the same slice as equalities gives the same area."""
    prob = problems.cwh(variant="P1")
    r = sreach_set(prob, 0.8, "chance-open", circle_directions(16), compute_style="cheby",
                   init_set={2: 0.0, 3: 0.0}, progress=False)
    assert r.status == "ok" and r.vertices.shape[1] == 4 and r.vertices.shape[0] >= 8
    assert np.allclose(r.vertices[:, 2:], 0.0, atol=1e-12)
    assert np.all(r.vertex_bounds >= 0.8)
    assert len(_check_boole(prob, r, 0.8)) == r.vertices.shape[0]
    # SReachTools' published "max reach probability 0.87" (sreachtools.md §5.2), to its rounding
    assert_close_to_reference(r.most_safe_probability, 0.87, 0.005, "CWH slice most-safe bound vs published 0.87")
    _check_most_safe(prob, r)
    assert 1.0 < r.volume() < 2.5  # the slice area (the 4-D volume is 0)
    for j in (0, r.vertices.shape[0] // 2):
        assert_mc_lower_bound(r.vertex_bounds[j], _mc(prob, r.vertices[j], r.vertex_controllers[j], seed=j), N_MC,
                              f"CWH slice vertex {j}")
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


@pytest.mark.certificate
def test_anesthesia_slice_default_directions():
    """The anesthesia slice x3 = 5 at α = 0.99: vertex bounds against the independent Boole
    bounds of their controllers (two-sided with the PWA slack)."""
    prob = problems.anesthesia()
    r = sreach_set(prob, 0.99, "chance-open", compute_style="max_safe_init", init_set={2: 5.0},
                   progress=False)
    assert r.status == "ok" and r.directions_total == 32
    assert np.allclose(r.vertices[:, 2], 5.0) and np.all(r.vertex_bounds >= 0.99)
    assert len(_check_boole(prob, r, 0.99)) == r.vertices.shape[0]


# ----------------------------------------------------------------------------- anytime / executors
@pytest.mark.certificate
def test_time_budget_and_executor(di, sets):
    """Anytime: what a run stopped by ``time_budget`` computed is what the full run computes
    for the same directions (the same line-search θ, a subset of its hull), and its vertex
    bounds are certified (against the independent Boole bounds of their controllers). Which
    directions finish within the budget depends on the machine, so nothing here asserts
    how many do — only that the status says whether all did."""
    D = circle_directions(256)
    r = sreach_set(di, 0.8, "chance-open", D, compute_style="max_safe_init", progress=False, time_budget=0.05)
    full = sreach_set(di, 0.8, "chance-open", D, compute_style="max_safe_init", progress=False)
    assert full.status == "ok" and full.directions_done == full.directions_total == 256
    done = ~np.isnan(r.extra["thetas"])
    assert r.directions_done == int(done.sum()) <= r.directions_total == 256
    assert (r.status == "time-budget") == (r.directions_done < r.directions_total)
    assert r.status in ("time-budget", "ok")
    np.testing.assert_allclose(r.extra["thetas"][done], full.extra["thetas"][done], rtol=0, atol=1e-9)
    assert np.all(full.polytope.contains(r.vertices, tol=1e-7))
    assert np.all(r.vertex_bounds >= 0.8)
    assert len(_check_boole(di, r, 0.8)) == r.vertices.shape[0]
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


def test_an_empty_set_carries_its_reason(di):
    """SetResult.message says why a set is empty (issue [P]): the Lagrangian recursion's step
    (the LagrangianResult's own message), the most-safe bound for chance-open, and a slice
    that misses a non-empty R_0."""
    lag = sreach_set(di, 0.8, "lag-under", progress=False)
    assert lag.status == "empty" and lag.is_empty
    assert lag.message == lag.extra["lagrangian"].message and "empty at step t = " in lag.message
    co = sreach_set(di, 0.95, "chance-open", circle_directions(8), progress=False)
    assert co.status == "empty" and f"bound {co.most_safe_probability:.4f} < alpha = 0.95" in co.message
    prob = problems.double_integrator(sampling_time=0.25, u_max=0.1, noise_var=0.001, tube="viability")
    missed = sreach_set(prob, 0.8, "lag-under", init_set={1: 0.9}, progress=False)  # outside R_0, inside T_0
    assert missed.status == "empty" and "does not meet the initial-state slice" in missed.message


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
