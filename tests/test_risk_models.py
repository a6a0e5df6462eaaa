"""Risk models beyond the Gaussian ([N] item 1): the per-row bounds, their quantiles and PWA
pieces, the choice from the disturbance's type, chance-open certificates of non-Gaussian laws
checked by Monte Carlo, and the envs' ``disturbance=``."""

from __future__ import annotations

import math
import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
from scipy import stats

import sreach_gym  # noqa: F401  (registers the envs)
from safety_filters.reach import sreach_point
from safety_filters.reach.chance import pwa_quantile
from safety_filters.reach.risk_models import (GAUSSIAN, MOMENT, RISK_MODELS, UNIMODAL, ModelMismatchWarning,
                                              default_risk_model, get_risk_model, resolve_risk_model)
from sreach_gym.models import (Exponential, Gaussian, Laplace, LinearSystem, Polytope, ReachProblem, StudentT,
                               TargetTube, Uniform, moment_matched, problems, simulate)

from soundness import assert_mc_lower_bound

Z = np.linspace(0.0, 12.0, 1201)


# ---------------------------------------------------------------------------------------------
# the bounds themselves, against exact tails of laws in (and outside) each family
# ---------------------------------------------------------------------------------------------
def _standardised_tails(z):
    """Exact P{ξ ≥ z} of standardised (mean 0, variance 1) laws: name → (tail, unimodal?)."""
    t5 = stats.t(5, scale=math.sqrt(3.0 / 5.0))
    t3 = stats.t(3, scale=math.sqrt(1.0 / 3.0))
    return {
        "laplace": (0.5 * np.exp(-math.sqrt(2.0) * z), True),
        "uniform": (np.clip((math.sqrt(3.0) - z) / (2 * math.sqrt(3.0)), 0.0, 1.0), True),
        "student-t(5)": (t5.sf(z), True),
        "student-t(3)": (t3.sf(z), True),
        "exponential": (np.where(z >= -1.0, np.exp(-(z + 1.0)), 1.0), True),  # log-concave, skewed
        "gaussian": (stats.norm.sf(z), True),
    }


def test_distribution_free_bounds_hold_for_laws_of_their_family():
    for name, (tail, unimodal) in _standardised_tails(Z).items():
        assert np.all(tail <= MOMENT.tail(Z) + 1e-15), f"Cantelli fails for {name}"
        if unimodal:
            assert np.all(tail <= UNIMODAL.tail(Z) + 1e-15), f"Vysochanskij-Petunin fails for {name}"


def test_cantelli_is_attained_and_the_gaussian_model_is_not_a_bound_for_heavier_tails():
    # the two-point law {z w.p. 1/(1+z²), −1/z otherwise} has mean 0, variance 1 and
    # P{ξ ≥ z} = 1/(1+z²): Cantelli cannot be lowered
    for z in (0.8, 1.5, 3.0, 10.0):
        p = 1.0 / (1.0 + z * z)
        mean = p * z + (1 - p) * (-1.0 / z)
        var = p * z * z + (1 - p) / (z * z) - mean**2
        assert abs(mean) < 1e-12 and abs(var - 1.0) < 1e-12
        assert MOMENT.tail(z) == pytest.approx(p, rel=1e-12)
        # the two-point law is not unimodal: it breaks the VP bound (so VP needs its condition)
        assert p > UNIMODAL.tail(z)
    lap = _standardised_tails(Z)["laplace"][0]
    assert np.any(lap > GAUSSIAN.tail(Z) * 2), "the Gaussian tail must be too small for Laplace far out"


def test_tails_quantiles_and_derivatives_are_consistent():
    d = np.geomspace(1e-8, 0.5, 4000)
    for model in RISK_MODELS.values():
        q = model.quantile(d)
        np.testing.assert_allclose(model.tail(q), d, rtol=1e-9, atol=1e-15)
        assert np.all(np.diff(q) < 0)
        assert np.all(model.quantile_hessian(d[:-1]) > 0), f"{model.name}: quantile not convex on (0, 1/2)"
        zz = np.linspace(-3.0, 30.0, 6601)
        T = model.tail(zz)
        pos = zz > 0
        assert np.all(np.diff(T[pos]) < 0), f"{model.name}: tail not decreasing"
        h = zz[1] - zz[0]
        smooth = np.abs(zz * zz - 5.0 / 3.0) > 1e-3  # the VP kink
        if model is GAUSSIAN:
            fd = (model.tail(zz + 1e-6) - model.tail(zz - 1e-6)) / 2e-6
            np.testing.assert_allclose(model.tail_grad(zz)[smooth], fd[smooth], rtol=1e-5, atol=1e-9)
        if model is not GAUSSIAN:  # the solvers' surrogate: convex everywhere, above the bound
            Tc = model.tail_convex(zz)
            assert np.all(np.diff(Tc, 2) >= -1e-12 * h), f"{model.name}: surrogate not convex"
            assert np.all(Tc >= T - 1e-15) and np.all(Tc[zz >= 1 / math.sqrt(3)] == T[zz >= 1 / math.sqrt(3)])
            assert np.all(model.tail(zz[zz <= 0]) == 1.0)
            np.testing.assert_allclose(model.tail_grad(zz)[smooth],
                                       ((model.tail_convex(zz + 1e-6) - model.tail_convex(zz - 1e-6)) / 2e-6)[smooth],
                                       rtol=1e-5, atol=1e-9)
    assert pickle.loads(pickle.dumps(MOMENT)) is MOMENT


@pytest.mark.parametrize("name", sorted(RISK_MODELS))
def test_pwa_quantile_over_approximates_each_models_quantile(name):
    model = RISK_MODELS[name]
    pwa = pwa_quantile(1e-3, 40, 0.5, name)
    assert pwa.model is model
    d = np.linspace(pwa.delta_lb, 0.5, 50001)
    gap = pwa(d) - model.quantile(d)
    assert gap.min() >= 0.0
    # the accuracy in risk units: the chord's margin costs at most ~η/2 of risk per row
    risk_gap = model.tail(model.quantile(d)) - model.tail(pwa(d))
    assert risk_gap.max() <= 1e-3
    if name == "unimodal":
        assert np.any(np.isclose(pwa.knots, 1.0 / 6.0, rtol=0, atol=1e-15))
    assert pwa.n_pieces < 200


# ---------------------------------------------------------------------------------------------
# which model applies
# ---------------------------------------------------------------------------------------------
def test_default_and_requested_models_follow_the_disturbance():
    g = Gaussian(np.zeros(2), np.eye(2))
    lap, t5 = Laplace(np.zeros(2), 1.0), StudentT(5.0, np.zeros(2))
    assert default_risk_model(g) is GAUSSIAN and default_risk_model(None) is GAUSSIAN
    assert default_risk_model(lap) is UNIMODAL and default_risk_model(t5) is UNIMODAL
    assert default_risk_model(lap, feedback_safe=True) is MOMENT
    mixed = Exponential(np.ones(2)).affine(np.array([[1.0, -1.0], [0.5, 2.0]]), np.zeros(2))
    assert mixed.unimodal_functionals  # log-concave through an affine map
    # a t-vector mixed by a non-diagonal map stays symmetric unimodal in every functional
    assert t5.affine(np.array([[1.0, 2.0], [0.0, 1.0]]), np.zeros(2)).unimodal_functionals
    with pytest.warns(ModelMismatchWarning):
        assert resolve_risk_model(lap, "gaussian") is GAUSSIAN
    with pytest.raises(ValueError, match="risk_model: 'unimodal'.*mixing"):
        resolve_risk_model(lap, "unimodal", feedback_safe=True)
    with pytest.raises(ValueError, match="risk_model: expected one of"):
        get_risk_model("chebyshev")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert resolve_risk_model(g, "moment") is MOMENT  # valid (if loose) for a Gaussian


def test_student_t_and_moment_matched_laws_have_the_stated_moments():
    with pytest.raises(ValueError, match="df: expected degrees of freedom > 2"):
        StudentT(2.0)
    cov = np.array([[2.0, 0.6], [0.6, 1.0]])
    mean = np.array([0.5, -1.0])
    rng = np.random.default_rng(3)
    for kind in ("laplace", "uniform", "student-t", "gaussian"):
        law = moment_matched(kind, mean, cov)
        np.testing.assert_allclose(law.mean, mean, atol=1e-12)
        np.testing.assert_allclose(law.cov, cov, atol=1e-12)
        x = law.sample(200_000, rng)
        np.testing.assert_allclose(x.mean(axis=0), mean, atol=0.02)
        np.testing.assert_allclose(np.cov(x.T), cov, rtol=0.06 if kind == "student-t" else 0.02)
        assert law.unimodal_functionals
    t = StudentT(5.0, 1.0, 2.0)
    xs = np.linspace(-6, 8, 9)
    np.testing.assert_allclose(t.logpdf(xs[:, None]), stats.t(5, 1.0, 2.0).logpdf(xs), rtol=1e-12)
    tt = np.array([[0.0], [0.3], [1.7]])
    emp = np.mean(np.exp(1j * tt[:, 0][None, :] * t.sample(400_000, rng)), axis=0)
    np.testing.assert_allclose(t.characteristic_function(tt), emp, atol=0.01)


# ---------------------------------------------------------------------------------------------
# chance-open certificates under non-Gaussian laws, by Monte Carlo
# ---------------------------------------------------------------------------------------------
def _one_step_ceiling(law):
    """x⁺ = x + u + w, u ∈ [−1, 1], x_0 ∈ [−0.1, 0.1], T_1 = [−20, 1]: one random row with
    margin ≈ 2 at the best input, z ≈ 2.9 — far enough out that the law's tail decides."""
    sys_ = LinearSystem(np.eye(1), np.eye(1), input_set=Polytope.box([-1.0], [1.0]), disturbance=law)
    tube = TargetTube([Polytope.box([-0.1], [0.1]), Polytope.box([-20.0], [1.0])])
    return ReachProblem(sys_, tube, name="one-step-ceiling")


@pytest.mark.certificate
def test_distribution_free_certificates_hold_where_the_gaussian_one_fails():
    sd = 0.7
    lap = Laplace(np.zeros(1), sd / math.sqrt(2.0))
    P = _one_step_ceiling(lap)
    x0 = np.zeros(1)
    n = 60_000
    with pytest.warns(ModelMismatchWarning):
        gauss = sreach_point(P, x0, "chance-open", risk_model="gaussian")
    sims = {}
    for rm in ("moment", "unimodal"):
        r = sreach_point(P, x0, "chance-open", risk_model=rm)
        assert r.extra["risk_model"] == rm
        sim = simulate(P.system, x0, 1, r.controller, n_samples=n, rng=11, tube=P.tube)
        assert_mc_lower_bound(r.probability, sim.probability, n, f"chance-open {rm} under Laplace")
        sims[rm] = (r.probability, sim.probability)
    # the Gaussian number is not a certificate of Laplace noise: Monte Carlo is far below it
    sim = simulate(P.system, x0, 1, gauss.controller, n_samples=n, rng=11, tube=P.tube)
    se = math.sqrt(sim.probability * (1 - sim.probability) / n)
    assert gauss.probability - sim.probability > 6 * se, (gauss.probability, sim.probability)
    # and the exact tail of the best plan (u = −1, margin 2) sits between them
    exact = 1.0 - 0.5 * math.exp(-math.sqrt(2.0) * 2.0 / sd)
    assert sims["moment"][0] < sims["unimodal"][0] < exact < gauss.probability


@pytest.mark.certificate
@pytest.mark.parametrize("kind", ["laplace", "student-t", "uniform"])
def test_chance_open_certificate_of_cwh_under_non_gaussian_noise(kind):
    P = problems.cwh()
    g = P.system.disturbance
    law = moment_matched(kind, g.mean, g.cov * 0.3**2)
    Q = P.with_disturbance(law)
    x0 = np.asarray(P.tube[0].chebyshev_center()[0])
    n = 40_000
    for rm, lo in (("unimodal", 0.95), ("moment", 0.89)):
        r = sreach_point(Q, x0, "chance-open", risk_model=rm)
        assert r.probability >= lo, (rm, r.probability)  # a useful certificate, not only a valid one
        sim = simulate(Q.system, x0, Q.horizon, r.controller, n_samples=n, rng=5, tube=Q.tube)
        assert_mc_lower_bound(r.probability, sim.probability, n, f"cwh {kind} {rm}")
    assert sreach_point(Q, x0, "chance-open").extra["risk_model"] == "unimodal"  # the default


# ---------------------------------------------------------------------------------------------
# envs with any disturbance
# ---------------------------------------------------------------------------------------------
def test_envs_take_a_disturbance_law():
    from gymnasium.utils.env_checker import check_env

    env0 = gym.make("sreach_gym/ChainOfIntegrators-v0")
    g = env0.unwrapped.problem.system.disturbance
    law = moment_matched("student-t", g.mean, g.cov)
    env = gym.make("sreach_gym/ChainOfIntegrators-v0", disturbance=law)
    assert env.unwrapped.problem.system.disturbance is law
    assert env0.unwrapped.problem.system.disturbance is g  # the registered model is untouched
    check_env(env.unwrapped, skip_render_check=True)
    W = []
    for s in range(1000):
        env.reset(seed=s)
        W.append(env.unwrapped._W)
    W = np.concatenate(W)
    # (Student-t(5) has excess kurtosis 6: the variance estimate of 5000 draws has ~4 % s.e.)
    np.testing.assert_allclose(np.cov(W.T), g.cov, rtol=0.15, atol=0.1 * np.max(np.diag(g.cov)))
    kurt = stats.kurtosis(W[:, 0])
    assert kurt > 1.0  # Student-t(5) has excess kurtosis 6; the Gaussian 0
    with pytest.raises(ValueError, match="disturbance: expected dimension"):
        gym.make("sreach_gym/ChainOfIntegrators-v0", disturbance=Laplace(np.zeros(7)))
    with pytest.raises(ValueError, match="disturbance: the obstacle env"):
        gym.make("sreach_gym/StochasticObstacles-v0", disturbance=law)


# ---------------------------------------------------------------------------------------------
# the chance-open shield with the moment model, in closed loop
# ---------------------------------------------------------------------------------------------
def _policies():
    from agents.policies import ADVERSARIAL_POLICIES, STRESS_POLICIES

    return {**STRESS_POLICIES, **ADVERSARIAL_POLICIES}


def _ceiling_env(law, horizon: int = 1):
    from soundness import terminal_ceiling_problem

    from sreach_gym.envs.base import ReachEnv

    return ReachEnv(terminal_ceiling_problem(horizon=horizon), disturbance=law)


_MOMENT_CASES = [  # (id, bare env factory, policy, alpha, episodes)
    ("ceiling5-student-t-constant",
     lambda: _ceiling_env(StudentT.from_std(5.0, 0.3), horizon=5), "constant", 0.8, 800),
    ("cwh-laplace-0.3-random",
     lambda: gym.make("sreach_gym/CwhRendezvous-v0", disturbance=_scaled_cwh_law("laplace", 0.3)), "random", 0.7, 400),
    ("chain2-student-t-facet-push",
     lambda: gym.make("sreach_gym/ChainOfIntegrators-v0", dim=2, noise_scale=0.3,
                      disturbance=_chain_law("student-t", 0.3)), "adversarial", 0.5, 400),
]


def _scaled_cwh_law(kind, scale):
    g = problems.cwh().system.disturbance
    return moment_matched(kind, g.mean, g.cov * scale**2)


def _chain_law(kind, noise_scale):
    g = gym.make("sreach_gym/ChainOfIntegrators-v0", dim=2, noise_scale=noise_scale).unwrapped.problem.system.disturbance
    return moment_matched(kind, g.mean, g.cov)


@pytest.mark.shield_soundness
@pytest.mark.parametrize("case", _MOMENT_CASES, ids=[c[0] for c in _MOMENT_CASES])
def test_moment_shield_is_sound_under_non_gaussian_noise(case):
    """The default shield of a non-Gaussian env is chance-open with the moment (Cantelli) model;
    its episode guarantee and budget (super)martingale hold for agents that violate beyond the
    claim without it (tests/soundness.py's checks; Cantelli's slack leaves little power against
    an overspend, so this is the soundness half — the Gaussian-model test below has the power)."""
    from safety_filters.wrappers import ShieldWrapper
    from soundness import assert_can_fail, run_shielded, run_unshielded, shield_failures

    name, make, policy, alpha, E = case
    env = ShieldWrapper(make(), alpha=alpha)
    _, info = env.reset(seed=0)
    assert info["shield/risk_model"] == "moment" and info["shield/method"] == "chance-open"
    run = run_shielded(env, _policies()[policy], E, seed=7, label=name)
    assert not shield_failures(run), run.summary()
    assert run.claimed_risk > 0.05  # a real budget was given out (certified starts at alpha)
    twin = run_unshielded(make(), _policies()[policy], E, seed=7)
    assert_can_fail(twin, E, run.claimed_risk)


@pytest.mark.shield_soundness
def test_gaussian_shield_on_laplace_noise_breaks_its_claim_and_the_moment_shield_keeps_it():
    """One step to a ceiling, an agent pushing up at full thrust: the Gaussian-model shield lets
    it spend its whole budget b_0 = 0.01 on the one row (Boole is tight), but under Laplace
    noise of the same variance that row fails with probability 0.5 e^{−√2·2.33} ≈ 0.019 — its
    claim does not hold. The moment-model shield on the same env keeps its (looser) claim."""
    from safety_filters.wrappers import ShieldWrapper
    from soundness import cp_lower, run_shielded, shield_failures

    law = Laplace(np.zeros(1), 0.3 / math.sqrt(2.0))
    with pytest.warns(ModelMismatchWarning):
        naive = ShieldWrapper(_ceiling_env(law), alpha=0.99, risk_model="gaussian")
    run = run_shielded(naive, _policies()["constant"], 4000, seed=7, label="gaussian-on-laplace")
    assert run.claimed_risk == pytest.approx(0.01)
    assert cp_lower(run.violations, run.episodes) > run.claimed_risk, run.summary()
    sound = ShieldWrapper(_ceiling_env(law), alpha=0.9)
    run2 = run_shielded(sound, _policies()["constant"], 2000, seed=7, label="moment-on-laplace")
    assert not shield_failures(run2), run2.summary()
    assert run2.claimed_risk == pytest.approx(0.1)


def test_shield_options_that_need_a_gaussian_law_are_refused():
    from safety_filters.wrappers import ShieldWrapper

    env = gym.make("sreach_gym/ChainOfIntegrators-v0", dim=2, disturbance=_chain_law("laplace", 1.0))
    with pytest.raises(ValueError, match="gain: 'per-reset'.*'moment' risk model"):
        ShieldWrapper(env, method="chance-affine", alpha=0.5, gain="per-reset")
    with pytest.raises(ValueError, match="risk_model: 'unimodal'"):
        ShieldWrapper(env, method="chance-open", alpha=0.5, risk_model="unimodal")


@pytest.mark.shield_soundness
def test_affine_shield_with_the_moment_model_is_sound():
    """The fixed-gain affine shield on Laplace noise: the gain is synthesised on the Gaussian
    law of the same covariance, every risk is Cantelli's (rows of U = M W + d are linear in W,
    so the carried-slack argument of the open-loop case holds); facet-pushing proposals."""
    from safety_filters.wrappers import ShieldWrapper
    from soundness import assert_can_fail, run_shielded, run_unshielded, shield_failures

    def make():
        return gym.make("sreach_gym/ChainOfIntegrators-v0", dim=2, noise_scale=0.3,
                        disturbance=_chain_law("laplace", 0.3))

    env = ShieldWrapper(make(), method="chance-affine", alpha=0.5, ccp_options={"iter_max": 10}, gain_cache=False)
    _, info = env.reset(seed=0)
    assert info["shield/risk_model"] == "moment" and info["shield/method"] == "chance-affine"
    run = run_shielded(env, _policies()["adversarial"], 300, seed=7, label="chain2-affine-moment")
    assert not shield_failures(run), run.summary()
    assert run.claimed_risk > 0.05
    twin = run_unshielded(make(), _policies()["adversarial"], 300, seed=7)
    assert_can_fail(twin, 300, run.claimed_risk)


@pytest.mark.parametrize("name", ["gaussian", "moment", "unimodal"])
def test_compiled_risk_equals_the_python_risk_of_each_model(name):
    """The kernels' risk (what a shield's budget accounts) is open_loop_risk's, for plans with
    rows on every side of the bound's pieces (z < 0, 0 < z < 1/√3, z² ≷ 5/3)."""
    from safety_filters.reach.chance import open_loop_risk
    from safety_filters.shields.step_rows import StepRows

    P = problems.cwh().with_disturbance(_scaled_cwh_law("laplace", 3.0))
    data = P.compile()
    rows = StepRows.open_loop(data, risk_model=RISK_MODELS[name])
    rng = np.random.default_rng(2)
    x = np.asarray(P.tube[0].chebyshev_center()[0])
    zs = []
    for _ in range(20):
        U = rng.uniform(data.input_lower, data.input_upper)
        ref = open_loop_risk(data, x, U, RISK_MODELS[name])
        assert rows.risk(rows.offset(x), U) == pytest.approx(ref, rel=1e-12, abs=1e-14)
        zs.append(data.open_loop_margins(x, U) / data.sigma_open)
    zs = np.concatenate(zs)
    assert (zs < 0).any() and ((zs > 0) & (zs < 1 / math.sqrt(3))).any() and (zs > 1.3).any()


@pytest.mark.certificate
def test_chance_open_set_under_laplace_noise_is_certified_by_monte_carlo():
    """sreach_set(..., "chance-open") on a non-Gaussian law: the default (unimodal) and the
    moment model; every vertex's own controller is checked by Monte Carlo under the law, and
    the moment set lies inside the unimodal one (a looser bound certifies fewer states)."""
    from safety_filters.reach import sreach_set
    from safety_filters.reach.chance import boole_risk

    di = problems.double_integrator()
    g = di.system.disturbance
    P = di.with_disturbance(moment_matched("laplace", g.mean, g.cov * 0.3**2))  # (at 1x: empty at 0.8)
    th = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    D = np.c_[np.cos(th), np.sin(th)]
    res = {}
    for rm in ("unimodal", "moment"):
        r = sreach_set(P, 0.8, "chance-open", D, progress=False, risk_model=rm)
        assert r.extra["risk_model"] == rm and r.vertices.shape[0] >= 3, (rm, r.status, r.message)
        for j in range(r.vertices.shape[0]):
            x, c = r.vertices[j], r.vertex_controllers[j]
            assert boole_risk(P, x, c.d, risk_model=rm).certificate >= 0.8 - 1e-9
            sim = simulate(P.system, x, P.horizon, c, n_samples=20_000, rng=j, tube=P.tube)
            assert_mc_lower_bound(0.8, sim.probability, 20_000, f"{rm} set vertex {j}")
        res[rm] = r
    assert np.all(res["unimodal"].polytope.contains(res["moment"].vertices, tol=1e-6))
    assert res["moment"].polytope.volume() < res["unimodal"].polytope.volume()


def test_evaluation_rows_name_the_noise_law_and_the_risk_model():
    from agents import evaluate_certified_safety

    g = gym.make("sreach_gym/CwhRendezvous-v0", noise_scale=0.3).unwrapped.problem.system.disturbance
    law = moment_matched("laplace", g.mean, g.cov)
    row = evaluate_certified_safety("sreach_gym/CwhRendezvous-v0", "random", shield={"alpha": 0.7},
                                    episodes=40, seed=0, progress=False, noise_scale=0.3, disturbance=law)
    assert (row.disturbance, row.risk_model) == ("Laplace", "moment")
    assert row.certificate_mean == pytest.approx(0.7) and not row.guarantee_violated
    bare = evaluate_certified_safety("sreach_gym/CwhRendezvous-v0", "random", shield=None, episodes=5, seed=0,
                                     progress=False)
    assert (bare.disturbance, bare.risk_model) == ("Gaussian", None)
    assert set(row.as_dict()) >= {"disturbance", "risk_model"}
