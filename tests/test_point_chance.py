"""Chance-constrained point methods: chance-open (5.15), chance-affine (5.8)/(5.11), -uni.

Every certificate (tests marked ``certificate``) is checked against references that do not
go through ``safety_filters.reach.chance`` (tests/soundness.py):

* the independent Boole bound of the returned controller (5.7), recomputed with numpy and
  ``scipy.stats.norm`` from the lifted matrices (2.26), the stacked tube and the
  disturbance's own mean and covariance: a PWA certificate lies between that exact bound
  minus the PWA slack (per random row at most max(δ_lb, Φ̄(z_i − η)) − Φ̄(z_i), η the PWA
  accuracy, δ_lb = max(η/(10 L), 1e-8)) and the exact bound itself (two-sided; above it is
  a false certificate); ``extra["boole_exact"]`` equals it (to 1e-10 + 1e-6 × its risk);
* an independent Monte Carlo (X = Ā x0 + H U + E W for n seeded draws, one matrix product):
  MC ≥ certificate − z·SE, z = Z_LEVEL = 3.09 (one-sided level 1e-3 per check),
  SE = sqrt(max(p(1 − p), 1/n)/n);
* SReachTools' published CWH numbers (sreachtools.md §5.1), two-sided to their rounding.

Affine controllers: the certificate 1 − Σα − Σβ bounds the probability of the event
{X ∈ tube and U ∈ 𝒰^N} of the *unsaturated* affine controller, because on that event the
saturated and unsaturated loops coincide (disturbance feedback); so it must be ≤ both the MC
estimate of that joint event (``in_tube & ~input_violation``) and the MC safety of the
saturated (clipped) loop. Both are checked. The SReachTools/Thm. 11 value 1 − Σα/(1 − Δ_U)
bounds the conditional probability P{X ∈ tube | U ∈ 𝒰^N}; it is checked against that
conditional MC estimate.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from sreach_gym.models import Gaussian, LinearSystem, Polytope, ReachProblem, TargetTube, problems
from safety_filters.reach import Status, sreach_point
from safety_filters.reach import chance_affine, chance_open
from soundness import (
    Z_LEVEL,
    assert_boole_certificate,
    assert_close_to_reference,
    assert_mc_lower_bound,
    independent_boole,
    independent_mc,
    mc_se,
)
from safety_filters.reach.chance import (
    ChanceOpenLP,
    boole_risk,
    chance_data,
    gaussian_tail,
    pwa_quantile,
    pwa_risk,
    quantile,
)

CWH_X0 = np.array([-0.75, -0.75, 0.0, 0.0])


PWA_ACCURACY = 1e-3  # every method's default η


def _check_certificate(result, n, seed):
    """Assert a chance certificate against its independent references (module docstring);
    return the independent Monte Carlo safety (saturated loop for affine feedback)."""
    if result.controller is None:
        assert result.probability == 0.0
        return None
    what = f"{result.method} ({result.problem.name})"
    prob, x0 = result.problem, result.x0
    ref = independent_boole(prob, x0, result.controller, pwa_accuracy=PWA_ACCURACY)
    if result.method == "chance-affine-uni":
        # min(p − Δ, exact Boole of the returned controller): at most the exact bound, at least
        # the bisection's level p − Δ (its exact Boole value was checked ≥ p − Δ − 1e-6)
        assert result.probability <= ref.exact + 1e-9, (what, result.probability, ref.exact)
        level = result.extra["safety_level"] - result.extra["input_violation_level"]
        assert result.probability >= min(level, ref.exact) - 1e-6, (what, result.probability, level)
    else:
        assert_boole_certificate(result.probability, ref, what)
    assert_close_to_reference(result.extra["boole_exact"], ref.exact, 1e-10 + 1e-6 * ref.risk,
                              f"{what}: extra['boole_exact']")
    if result.controller.is_open_loop:
        ins, viol = independent_mc(prob, x0, result.controller, n, seed)
        assert not np.any(viol)
        mc = float(np.mean(ins))
        assert_mc_lower_bound(result.probability, mc, n, what)
        return mc
    raw_in, raw_viol = independent_mc(prob, x0, result.controller, n, seed)
    joint = float(np.mean(raw_in & ~raw_viol))
    assert_mc_lower_bound(result.probability, joint, n, f"{what}, joint event X in tube and U in U^N")
    mc = None
    if np.all(np.count_nonzero(prob.system.input_set.A, axis=1) == 1):  # a box: clipping saturates
        sat_in, _ = independent_mc(prob, x0, result.controller, n, seed, saturate=True)
        mc = float(np.mean(sat_in))
        assert_mc_lower_bound(result.probability, mc, n, f"{what}, saturated loop")
    ok = ~raw_viol
    if "thm11_bound" in result.extra and ok.sum() > 1000:
        cond = float(np.mean(raw_in[ok]))
        assert_mc_lower_bound(result.extra["thm11_bound"], cond, int(ok.sum()), f"{what}, Thm. 11 (conditional)")
    return mc


@pytest.fixture(scope="module")
def cwh():
    return problems.cwh()


# ------------------------------------------------------------------------------------------
# building blocks
# ------------------------------------------------------------------------------------------
@pytest.mark.certificate
@pytest.mark.parametrize("acc", [1e-5, 1e-4, 1e-3, 1e-2])
def test_pwa_overapproximates_quantile(acc):
    """ℓ⁺ ≥ Φ⁻¹(1 − ·) with error ≤ η (5.2)–(5.5), against scipy's quantile, and its inverse
    (the per-row risk every a-posteriori certificate is made of) ≥ scipy's exact tail.

    SReachTools' computeNormCdfInvOverApproxTest (n_lin = 10, max_delta = 0.2, 100 points per
    knot interval). The references are ``scipy.stats.norm.isf`` / ``.sf``, not the module's
    own ``quantile`` / ``gaussian_tail``. Deterministic (no sampling)."""
    pwa = pwa_quantile(acc, 10, 0.2)
    k = 100 if pwa.n_pieces < 300 else 20  # SReachTools uses 100 points per knot interval
    pts = np.concatenate([[pwa.delta_lb]] + [np.linspace(a, b, k) for a, b in zip(pwa.knots[:-1], pwa.knots[1:])])
    err = pwa(pts) - stats.norm.isf(pts)
    assert err.min() >= 0.0  # a true over-approximation (the intercepts carry a 1e-12 margin)
    assert err.max() <= acc
    assert err.max() >= 0.5 * acc  # the knots are spaced for η (5.5): not a needlessly fine PWA
    assert pwa.delta_lb == max(acc / 10 / 10, 1e-8)
    assert np.allclose(quantile(pts), stats.norm.isf(pts), rtol=1e-12)
    # inverse: the smallest δ with ℓ⁺(δ) ≤ z bounds the exact tail, and by at most η in z
    z = np.linspace(0.0, 6.0, 50)
    d = pwa.inverse(z)
    fin = np.isfinite(d)
    assert np.all(pwa(d[fin]) <= z[fin] + 1e-9)
    assert np.all(d[fin] >= stats.norm.sf(z[fin]) - 1e-15)
    assert np.all(d[fin] <= np.maximum(pwa.delta_lb, stats.norm.sf(z[fin] - acc - 1e-12)) + 1e-15)
    assert np.allclose(gaussian_tail(z, np.ones(z.size)), stats.norm.sf(z), rtol=1e-12, atol=0)


def test_pwa_validation():
    with pytest.raises(ValueError, match="pwa_accuracy"):
        pwa_quantile(0.0)
    with pytest.raises(ValueError, match="max_delta"):
        pwa_quantile(1e-3, 1, 0.7)


def test_row_std_uses_psd_factor_with_singular_covariance():
    rng = np.random.default_rng(3)
    C = rng.normal(size=(3, 1))
    cov = C @ C.T  # rank 1, not diagonal: an element-wise sqrt would be wrong
    F = rng.normal(size=(2, 3))
    sys = LinearSystem(np.eye(2) * 0.9, np.eye(2), input_set=Polytope.box([-1, -1], [1, 1]),
                       disturbance=Gaussian(np.zeros(3), cov), F=F)
    prob = ReachProblem(sys, TargetTube.viability(Polytope.box([-1, -1], [1, 1]), 3))
    data = chance_data(prob)
    _, _, E = prob.lifted()
    covX = E @ np.kron(np.eye(3), cov) @ E.T
    expected = np.sqrt(np.einsum("ij,jk,ik->i", data.G, covX, data.G))
    assert np.allclose(data.sigma_open, expected, atol=1e-12)


@pytest.mark.certificate
def test_boole_risk_bounds_monte_carlo(cwh):
    """The exact Boole risk of the CWH chance-open plan (the function every shield calls),
    row by row against the independent Boole computation (scipy tails of the lifted moments,
    to 1e-12), and 1 − risk against an independent Monte Carlo (n = 50 000, z = 3.09)."""
    r = chance_open.solve(cwh, CWH_X0)
    risk = boole_risk(cwh, CWH_X0, r.controller)
    ref = independent_boole(cwh, CWH_X0, r.controller, pwa_accuracy=PWA_ACCURACY)
    assert risk.input == 0.0
    np.testing.assert_allclose(risk.state_rows, ref.state_tails, rtol=1e-9, atol=1e-14)
    assert_close_to_reference(risk.certificate, ref.exact, 1e-12, "boole_risk certificate")
    assert np.isclose(risk.certificate, r.extra["boole_exact"])
    assert risk.certificate >= r.probability  # exact tails ≤ PWA allocations
    assert 0.05 < risk.state < 0.5  # a case where the tails matter
    n = 50_000
    ins, _ = independent_mc(cwh, CWH_X0, r.controller, n, seed=7)
    assert_mc_lower_bound(1 - risk.state, float(np.mean(ins)), n, "CWH exact Boole bound")
    # the PWA risks of the same rows: ≥ the exact tails, ≤ max(δ_lb, Φ̄(z − η))
    mean, cov = cwh.open_loop_mean_cov(CWH_X0, r.controller.d)
    G, h, _ = cwh.tube_constraints()
    sig = np.sqrt(np.einsum("ij,jk,ik->i", G, cov, G))
    pr = pwa_risk(h - G @ mean, sig, pwa_quantile(PWA_ACCURACY, G.shape[0]))
    assert np.all(pr >= ref.state_tails - 1e-15)
    assert_close_to_reference(1 - pr.sum(), r.probability, 1e-9, "chance-open a-posteriori bound")


def test_lp_forms_agree(cwh):
    """The λ (convex-hull), the printed epigraph and the incremental forms of (5.15) have one
    optimum (the incremental form's objective is Σδ minus its constant ``risk_offset``)."""
    vals = []
    for form in ("lambda", "epigraph", "incremental"):
        model = chance_open.ChanceOpenModel(cwh, 1e-3, form)
        sol = model.solve(CWH_X0)
        assert sol.status == "optimal"
        parts = model.builder.unpack(sol.x)
        total = sol.objective + model.builder.risk_offset
        assert np.isclose(np.sum(parts["delta"]), total, atol=1e-9)
        assert np.all(parts["z"] >= quantile(parts["delta"]) - 1e-9)  # z ≥ ℓ⁺(δ) ≥ Φ⁻¹(1−δ)
        vals.append(total)
    assert model.builder.risk_offset > 0 and model.builder.n_rows < chance_open.ChanceOpenModel(cwh, 1e-3).builder.n_rows
    assert max(vals) - min(vals) < 1e-9


def test_lp_builder_with_x0_as_variable(cwh):
    """The same rows with x0 as a column reproduce the fixed-x0 LP (issue [C] reuse)."""
    import highspy

    lp = ChanceOpenLP(cwh, 1e-3, x0_variable=True, budget_row=True)
    h = lp.to_highs()
    assert lp.row_budget is not None and lp.cols_x0.stop == 4
    for j, v in enumerate(CWH_X0):  # pin x0 by its column bounds
        h.changeColBounds(lp.cols_x0.start + j, float(v), float(v))
    h.run()
    assert h.getModelStatus() == highspy.HighsModelStatus.kOptimal
    fixed = chance_open.solve(cwh, CWH_X0)
    assert np.isclose(1 - h.getInfo().objective_function_value, fixed.extra["lp_bound"], atol=1e-7)
    # a budget below the optimum makes the LP infeasible
    h.changeRowBounds(lp.row_budget, -highspy.kHighsInf, 0.5 * (1 - fixed.extra["lp_bound"]))
    h.run()
    assert h.getModelStatus() == highspy.HighsModelStatus.kInfeasible


# ------------------------------------------------------------------------------------------
# CWH (§5.8.2, cwhSReachPoint.m)
# ------------------------------------------------------------------------------------------
@pytest.mark.certificate
def test_cwh_chance_open_matches_lp_optimum_and_mc(cwh):
    """CWH chance-open (cwhSReachPoint.m): the certificate against the independent Boole
    bound of its plan (two-sided, PWA slack), an independent MC (n = 100 000, z = 3.09) and
    SReachTools' published 0.87 | MC 0.87 (two-sided within the 0.005 of their rounding; the
    MC also within z·SE of that)."""
    r = sreach_point(cwh, CWH_X0, "chance-open")
    assert r.status == Status.OPTIMAL and r.is_lower_bound
    assert_close_to_reference(r.probability, 0.87, 0.005, "CWH chance-open vs SReachTools' 0.87")
    assert abs(r.probability - r.extra["lp_bound"]) < 1e-7  # a-posteriori = LP optimum
    assert r.extra["boole_exact"] >= r.probability
    assert r.controller.is_open_loop
    n = 100_000
    mc = _check_certificate(r, n, seed=11)
    assert_close_to_reference(mc, 0.87, 0.005 + Z_LEVEL * mc_se(mc, n), "CWH chance-open MC vs published 0.87")


@pytest.mark.certificate
def test_cwh_chance_affine_at_least_chance_open(cwh):
    """CWH chance-affine and chance-affine-uni (Δ_U = 0.01): each certificate against the
    independent Boole bound of its controller and an independent MC of the saturated loop
    and of the joint event (n = 50 000, z = 3.09), and SReachTools' published 1.00 (≥ 0.995,
    its rounding); chance-affine ≥ chance-open (a second method: M = 0 is feasible)."""
    co = sreach_point(cwh, CWH_X0, "chance-open")
    ca = sreach_point(cwh, CWH_X0, "chance-affine", max_input_viol_prob=0.01)
    assert ca.status == Status.OPTIMAL, ca.message
    assert ca.probability >= co.probability
    assert ca.probability >= 0.995  # SReachTools: 1.00
    assert not ca.controller.is_open_loop
    assert ca.extra["sum_input_risk"] <= 0.01 + 1e-12
    # both slacks were checked: the returned iterate is slack-free
    best = [h for h in ca.extra["history"] if "bound" in h]
    assert all(h["state_slack"] <= 1e-8 and h["input_slack"] <= 1e-8 for h in best)
    _check_certificate(ca, 50_000, seed=12)
    # warm start from the previous result converges at once and is never worse
    ws = chance_affine.solve(cwh, CWH_X0, max_input_viol_prob=0.01, warm_start=ca)
    assert ws.probability >= ca.probability - 1e-12
    uni = sreach_point(cwh, CWH_X0, "chance-affine-uni", max_input_viol_prob=0.01)
    assert uni.status == Status.OPTIMAL
    assert uni.probability >= 0.995  # SReachTools: 1.00
    assert np.isclose(uni.extra["thm11_bound"],
                      (uni.extra["safety_level"] - uni.extra["input_violation_level"])
                      / (1 - uni.extra["input_violation_level"]))
    _check_certificate(uni, 50_000, seed=13)


def test_cwh_second_call_reuses_cached_model():
    """Models are kept with the problem's compiled data: a fresh problem builds them once,
    later calls reuse them (no order dependence: this test makes its own problem)."""
    cwh = problems.cwh()
    first = chance_open.solve(cwh, CWH_X0)
    assert first.extra["cache_hit"] is False and first.extra["build_time"] > 0
    for dx in np.linspace(0.0, 0.1, 6):
        x0 = CWH_X0 + np.array([-dx, -2 * dx, 0.0, 0.0])  # stays in the cone
        r = chance_open.solve(cwh, x0)
        assert r.extra["cache_hit"] is True and r.extra["build_time"] == 0.0
        assert r.status == Status.OPTIMAL
        again = chance_open.solve(problems.cwh(), x0)  # a new problem object: its own model
        assert again.extra["cache_hit"] is False and np.isclose(again.probability, r.probability, atol=1e-9)
    a1 = chance_affine.solve(cwh, CWH_X0, max_input_viol_prob=0.01, iter_max=2)
    a2 = chance_affine.solve(cwh, CWH_X0 + [-0.05, -0.1, 0, 0], max_input_viol_prob=0.01, iter_max=2)
    assert a1.extra["cache_hit"] is False and a2.extra["cache_hit"] is True
    chance_open.clear_cache(cwh)
    assert chance_open.solve(cwh, CWH_X0).extra["cache_hit"] is False


# ------------------------------------------------------------------------------------------
# statuses and argument checks
# ------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def unreachable():
    """1-D integrator that cannot reach [5, 6] in one step: every method is infeasible."""
    sys = LinearSystem(np.eye(1), np.eye(1), input_set=Polytope.box([-0.1], [0.1]),
                       disturbance=Gaussian([0.0], [[0.01]]))
    tube = TargetTube([Polytope.box([-10], [10]), Polytope.box([-10], [10]), Polytope.box([5], [6])])
    return ReachProblem(sys, tube)


@pytest.mark.parametrize("method", ["chance-open", "chance-affine", "chance-affine-uni"])
def test_infeasible_and_outside(unreachable, method, cwh):
    opts = {} if method == "chance-open" else {"max_input_viol_prob": 0.1}
    r = sreach_point(unreachable, [0.0], method, **opts)
    assert r.status == Status.INFEASIBLE and r.probability == 0.0 and r.controller is None
    out = sreach_point(cwh, [0.5, -0.1, 0, 0], method, **({} if method == "chance-open" else {"max_input_viol_prob": 0.01}))
    assert out.status == Status.OUTSIDE_INITIAL_SET and out.probability == 0.0
    # the module functions check T_0 themselves as well
    mod = chance_open.solve if method == "chance-open" else (
        chance_affine.solve if method == "chance-affine" else chance_affine.solve_uniform)
    assert mod(cwh, [0.5, -0.1, 0, 0], **opts).status == Status.OUTSIDE_INITIAL_SET


def test_argument_errors(cwh):
    for method in ("chance-affine", "chance-affine-uni"):
        with pytest.raises(ValueError, match="max_input_viol_prob"):
            sreach_point(cwh, CWH_X0, method)
        with pytest.raises(ValueError, match="max_input_viol_prob"):
            sreach_point(cwh, CWH_X0, method, max_input_viol_prob=1.5)
    with pytest.raises(ValueError, match="pwa_accuracy"):
        chance_open.solve(cwh, CWH_X0, pwa_accuracy=-1)
    # one options convention for every method: TypeError naming the valid options
    for method, opts in (("chance-open", {}), ("chance-affine", {"max_input_viol_prob": 0.01}),
                         ("chance-affine-uni", {"max_input_viol_prob": 0.01}), ("genzps-open", {}),
                         ("particle-open", {}), ("voronoi-open", {})):
        with pytest.raises(TypeError, match=r"unknown option\(s\) \['pwa_acuracy'\]; valid options"):
            sreach_point(cwh, CWH_X0, method, pwa_acuracy=1e-3, **opts)
    # options are validated before the x0 ∉ T_0 shortcut
    with pytest.raises(ValueError, match="pwa_accuracy"):
        sreach_point(cwh, [0.5, -0.1, 0, 0], "chance-open", pwa_accuracy=float("nan"))
    with pytest.raises(TypeError, match="bogus"):
        sreach_point(cwh, [0.5, -0.1, 0, 0], "chance-open", bogus=1)
    with pytest.raises(ValueError, match="dc_scaling"):
        chance_affine.solve(cwh, CWH_X0, max_input_viol_prob=0.01, dc_scaling="foo")
    with pytest.raises(ValueError, match="x0"):
        chance_open.solve(cwh, [0.0, 0.0])


# ------------------------------------------------------------------------------------------
# random problems: every certificate against its independent Boole bound and MC
# ------------------------------------------------------------------------------------------
#: Seeds whose chance-affine-uni problem is feasible (measured: uniform allocation fails on
#: 1, 2, 4, 7, 9, 10 at Δ_U = 0.05). Required feasible, so that a -uni that always gave up
#: could not pass by returning nothing to check; every feasible case (these, and any other
#: that becomes feasible) is checked.
UNI_FEASIBLE = {0, 3, 5, 6, 8, 11}

def _random_problem(seed):
    """Random stable-ish LTI (2–4 states), random input box and tube, x0 inside T_0.

    Three disturbance shapes: F = I with a full covariance; F ∈ R^{n×(n+1)} with a singular
    non-diagonal covariance; a scalar disturbance through a random column F.
    """
    rng = np.random.default_rng(1000 + seed)
    n = int(rng.integers(2, 5))
    m = int(rng.integers(1, 3))
    N = int(rng.integers(3, 6))
    Q, _ = np.linalg.qr(rng.normal(size=(n, n)))
    A = Q @ np.diag(rng.uniform(0.85, 1.05, n)) @ Q.T + 0.1 * rng.normal(size=(n, n))
    B = 0.5 * rng.normal(size=(n, m))
    u = rng.uniform(0.3, 1.0)
    U = Polytope.box(-u * np.ones(m), u * np.ones(m))
    kind = seed % 3
    if kind == 0:
        F, p = None, n
        C = 0.1 * rng.normal(size=(n, n))
        cov = C @ C.T + 1e-3 * np.eye(n)
    elif kind == 1:
        p = n + 1
        F = rng.normal(size=(n, p))
        C = 0.08 * rng.normal(size=(p, p - 2))
        cov = C @ C.T
    else:
        p = 1
        F = rng.normal(size=(n, 1))
        cov = np.array([[rng.uniform(0.005, 0.03)]])
    sys = LinearSystem(A, B, input_set=U, disturbance=Gaussian(0.01 * rng.normal(size=p), cov), F=F)
    lo = -rng.uniform(0.8, 1.2, n)
    hi = rng.uniform(0.8, 1.2, n)
    safe = Polytope.box(lo, hi)
    if seed % 2:
        tube = TargetTube.reach_avoid(safe, Polytope.box(0.6 * lo, 0.6 * hi), N)
    else:
        tube = TargetTube.viability(safe, N)
    x0 = rng.uniform(0.6 * lo, 0.6 * hi)
    return ReachProblem(sys, tube, name=f"random-{seed}"), x0


@pytest.mark.certificate
@pytest.mark.parametrize("seed", range(12))
def test_random_problem_certificates_hold(seed):
    """chance-open, chance-affine and chance-affine-uni (Δ_U = 0.05) on a random problem:
    every returned controller's certificate against its independent Boole bound (two-sided
    with the PWA slack; ``boole_exact`` to 1e-10 + 1e-6 × risk) and an independent MC
    (n = 20 000 per event, z = 3.09). chance-open and chance-affine always return a
    controller; -uni must on the seeds of :data:`UNI_FEASIBLE` (6 of the 12)."""
    prob, x0 = _random_problem(seed)
    n_mc = 20_000
    co = sreach_point(prob, x0, "chance-open")
    ca = sreach_point(prob, x0, "chance-affine", max_input_viol_prob=0.05)
    uni = sreach_point(prob, x0, "chance-affine-uni", max_input_viol_prob=0.05)
    assert co.controller is not None and ca.controller is not None, (co.message, ca.message)
    if seed in UNI_FEASIBLE:
        assert uni.controller is not None, (seed, uni.status, uni.message)
    for r in (co, ca, uni):
        assert r.is_lower_bound
        assert r.status in (Status.OPTIMAL, Status.NOT_CONVERGED, Status.INFEASIBLE), r.message
        assert 0.0 <= r.probability <= 1.0
        if r.controller is not None:
            assert r.extra["boole_exact"] >= r.probability - 1e-12
        _check_certificate(r, n_mc, seed)
    # chance-affine starts from chance-open's (M = 0, U*) and keeps the best iterate
    assert ca.probability >= co.probability - 1e-12


@pytest.mark.certificate
def test_non_box_input_set():
    """A polytopic (non-box) input set: input rows instead of column bounds / clipping. Both
    certificates against their independent Boole bounds and an independent MC (n = 20 000,
    z = 3.09; for chance-affine the joint event X ∈ tube, U ∈ 𝒰^N: a diamond is not clipped)."""
    T = 0.5
    A = np.array([[1, T, 0, 0], [0, 1, 0, 0], [0, 0, 1, T], [0, 0, 0, 1.0]])
    B = np.array([[T**2 / 2, 0], [T, 0], [0, T**2 / 2], [0, T]])
    diamond = Polytope(np.array([[1, 1], [1, -1], [-1, 1], [-1, -1.0]]), 0.5 * np.ones(4))
    sys = LinearSystem(A, B, input_set=diamond, disturbance=Gaussian(np.zeros(4), 0.002 * np.eye(4)))
    tube = TargetTube.reach_avoid(Polytope.box(-np.ones(4), np.ones(4)),
                                  Polytope.box(-0.5 * np.ones(4), 0.5 * np.ones(4)), 4)
    prob = ReachProblem(sys, tube)
    x0 = np.array([0.6, 0.0, -0.5, 0.1])
    co = sreach_point(prob, x0, "chance-open")
    assert co.status == Status.OPTIMAL and co.probability > 0.5
    U = co.controller.d.reshape(4, 2)
    assert np.all(U @ diamond.A.T <= diamond.b + 1e-7)
    _check_certificate(co, 20_000, seed=5)
    ca = sreach_point(prob, x0, "chance-affine", max_input_viol_prob=0.05)
    assert ca.probability >= co.probability - 1e-12
    assert not ca.controller.is_open_loop
    _check_certificate(ca, 20_000, seed=6)  # no clipping for a diamond: the joint event


def test_risk_lower_bound_is_below_every_plan_and_skips_hopeless_lps():
    """open_loop_risk_lower_bound <= the exact Boole risk of any U in the box and <= the LP optimum;
    when it exceeds 1 chance-open returns the (exact) trivial bound 0 without an LP ([J] 10)."""
    from safety_filters.reach.chance import open_loop_risk_lower_bound

    rng = np.random.default_rng(4)
    for prob in (problems.cwh(), problems.double_integrator(horizon=12), problems.dubins(horizon=10)):
        d = prob.compile()
        for _ in range(5):
            x0 = prob.tube[0].chebyshev_center()[0] + 0.01 * rng.normal(size=d.n)
            if not prob.tube.contains_initial(x0):
                continue
            lb = open_loop_risk_lower_bound(prob, x0)
            assert lb >= 0
            for _ in range(50):
                U = rng.uniform(d.input_lower, d.input_upper)
                assert lb <= boole_risk(prob, x0, U).state + 1e-12
            r = chance_open.solve(prob, x0)
            if "objective" in r.extra:
                assert lb <= r.extra["objective"] + 1e-9
    long = problems.double_integrator(horizon=300)
    r = sreach_point(long, np.zeros(2), "chance-open")
    assert r.status == Status.OPTIMAL and r.probability == 0.0 and r.extra["risk_lower_bound"] > 1
    assert r.validate(2000, rng=0).probability <= 0.05  # the trivial bound is right: almost surely unsafe


def test_user_callable_method(cwh):
    """[L] 4: method= may be a callable (as scipy.optimize.minimize allows); rng/verbose are
    passed when its signature takes them; its options follow the same convention."""
    from safety_filters.reach import PointResult
    from sreach_gym.models import AffineController

    seen = {}

    def centre_input(problem, x0, *, rng=None, verbose=False, scale=1.0):
        seen.update(rng=rng, verbose=verbose, scale=scale)
        d = problem.compile()
        U = scale * 0.5 * (d.input_lower + d.input_upper)
        sim = AffineController.open_loop(U, d.m, d.p)
        return PointResult.solved("centre-input", problem, x0, 0.0, sim, is_lower_bound=True)

    r = sreach_point(cwh, CWH_X0, method=centre_input, rng=3, scale=0.5)
    assert r.method == "centre-input" and r.is_lower_bound and seen == {"rng": 3, "verbose": False, "scale": 0.5}
    assert r.solve_time > 0
    with pytest.raises(TypeError, match=r"unknown option\(s\) \['speed'\]; valid options: \['rng', 'scale', 'verbose'\]"):
        sreach_point(cwh, CWH_X0, method=centre_input, speed=2)
    with pytest.raises(TypeError, match="returned dict"):
        sreach_point(cwh, CWH_X0, method=lambda problem, x0: {})
