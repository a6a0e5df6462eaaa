"""Noisy measurements: the env's measurement model, the Kalman belief, and the belief shield
(issue [N] item 3). Every certificate is checked by Monte Carlo (tests/soundness.py)."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest

import sreach_gym  # noqa: F401  (registers the envs)
from sreach_gym.envs.base import ReachEnv
from sreach_gym.models import Laplace, moment_matched, problems
from sreach_gym.models.measurement import KalmanBelief, MeasurementModel

CWH_NOISE = [0.005, 0.005, 5e-5, 5e-5]  # position s.d. 5 m, velocity 5 cm/s (km, km/s)
CHAIN_NOISE = 0.05  # half the chain's process noise s.d. (0.1)


def _cwh(**kw):
    return gym.make("sreach_gym/CwhRendezvous-v0", observation_noise=CWH_NOISE, **kw)


def _chain(**kw):
    return gym.make("sreach_gym/ChainOfIntegrators-v0", dim=2, observation_noise=CHAIN_NOISE, **kw)


def _ceiling(**kw):
    from soundness import terminal_ceiling_problem

    return ReachEnv(terminal_ceiling_problem(horizon=5), observation_noise=0.3, initial_cov=0.0, **kw)


# ------------------------------------------------------------------------------- the env
def test_noisy_env_observes_y_and_keeps_the_truth():
    from gymnasium.utils.env_checker import check_env
    from stable_baselines3.common.env_checker import check_env as sb3_check_env

    env = _cwh()
    base = env.unwrapped
    obs, info = env.reset(seed=3)
    assert base.observation_noise and base.measurement_model.q == 4
    y, x = base.measurement, base.state
    assert np.allclose(obs[:4], y.astype(np.float32)) and not np.allclose(y, x)
    T0 = base.problem.tube[0]
    assert np.allclose(info["constraint_values"][: T0.A.shape[0]], T0.A @ x - T0.b)  # the truth
    assert np.allclose(base.prior_cov, np.diag(np.square(CWH_NOISE)))  # default P_0 = C⁺RC⁺ᵀ = R
    assert not np.allclose(base.prior_mean, x)  # x_0 = x̄_0 + e
    for _ in range(3):
        obs, _, _, _, info = env.step(env.action_space.sample())
        assert np.allclose(obs[:4], base.measurement.astype(np.float32))
    # reproducible: the same seed, the same start, noises and measurements
    e2 = _cwh()
    o2, _ = e2.reset(seed=3)
    e1 = _cwh()
    o1, _ = e1.reset(seed=3)
    assert np.array_equal(o1, o2) and np.array_equal(e1.unwrapped.state, e2.unwrapped.state)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        check_env(_cwh().unwrapped)
        sb3_check_env(_cwh().unwrapped)


def test_partial_observation_matrix_and_the_measured_law():
    """y = C x + v with C measuring positions only (q = 2): the observation has q (+1) entries and
    y − C x has the stated covariance (Monte Carlo over resets)."""
    C = np.array([[1.0, 0, 0, 0], [0, 1.0, 0, 0]])
    env = gym.make("sreach_gym/CwhRendezvous-v0", observation_noise=[0.01, 0.02], observation_matrix=C,
                   initial_cov=0.0)
    assert env.observation_space.shape == (3,)
    base = env.unwrapped
    res = []
    for s in range(3000):
        env.reset(seed=s)
        assert np.array_equal(base.prior_mean, base.state)  # initial_cov = 0: x_0 = x̄_0
        res.append(base.measurement - C @ base.state)
    res = np.array(res)
    sd = res.std(axis=0)
    assert np.allclose(sd, [0.01, 0.02], rtol=0.06), sd  # 3000 draws: s.e. of an s.d. ≈ 1.3 %
    assert abs(np.corrcoef(res.T)[0, 1]) < 0.07


def test_measurement_arguments_are_checked():
    with pytest.raises(ValueError, match="observation_matrix: given without observation_noise"):
        gym.make("sreach_gym/CwhRendezvous-v0", observation_matrix=np.eye(4))
    with pytest.raises(ValueError, match="initial_cov: given without observation_noise"):
        gym.make("sreach_gym/CwhRendezvous-v0", initial_cov=0.0)
    with pytest.raises(ValueError, match="observation_noise: expected 4 standard deviations"):
        gym.make("sreach_gym/CwhRendezvous-v0", observation_noise=[1.0, 1.0])
    with pytest.raises(ValueError, match="observation_noise: expected positive finite"):
        gym.make("sreach_gym/CwhRendezvous-v0", observation_noise=[1.0, 0.0, 1.0, 1.0])
    with pytest.raises(ValueError, match="observation_noise: expected a positive definite"):
        MeasurementModel(np.ones((2, 2)), 2)
    with pytest.raises(ValueError, match=r"observation_matrix: expected a \(q, 4\) matrix"):
        gym.make("sreach_gym/CwhRendezvous-v0", observation_noise=1.0, observation_matrix=np.eye(3))
    with pytest.raises(ValueError, match="observation_noise: the obstacle env observes"):
        gym.make("sreach_gym/StochasticObstacles-v0", observation_noise=0.1)


def test_a_start_outside_t0_is_unsafe_from_the_reset():
    """x_0 = x̄_0 + e may leave T_0: that episode is unsafe at t = 0 (cost 1 at reset) and ends at
    the first step — never resampled (a truncated e would not be the Gaussian the belief uses)."""
    env = ReachEnv(problems.chain_of_integrators(n=2), observation_noise=0.05, initial_cov=4.0)
    outside = 0
    for s in range(50):
        _, info = env.reset(seed=s)
        if info["cost"] == 1.0:
            outside += 1
            assert info["violated"] and not info["in_tube"]
            _, _, term, _, info = env.step(env.action_space.sample())
            assert term and info["violated"]
    assert outside > 10


# ------------------------------------------------------------------------------- the belief
def test_kalman_belief_is_the_conditional_law():
    """The filter's error x_t − x̂_t is N(0, P_t) with the precomputed P_t: whitened by P_t it has
    mean 0 and identity covariance (Monte Carlo over 3000 episodes of the env, inputs from the
    measurements only; tolerances ~4 standard errors)."""
    env = _chain(initial_cov=[0.2, 0.1])
    base = env.unwrapped
    kb = KalmanBelief(base.problem.system, base.measurement_model, base.horizon)
    N, E = base.horizon, 3000
    errs = np.zeros((E, N + 1, 2))
    rng = np.random.default_rng(0)
    for ep in range(E):
        env.reset(seed=ep)
        xh = kb.start(base.prior_mean, base.measurement)
        errs[ep, 0] = base.state - xh
        for t in range(N):
            u = np.clip(-0.5 * xh[:1] + 0.2 * rng.standard_normal(1), -1, 1)
            env.step(u)
            xh = kb.step(t, xh, u, base.measurement)
            errs[ep, t + 1] = base.state - xh
    for t in range(N + 1):
        L = np.linalg.cholesky(kb.covariances[t])
        z = np.linalg.solve(L, errs[:, t].T).T
        assert np.all(np.abs(z.mean(axis=0)) < 4 / np.sqrt(E)), (t, z.mean(axis=0))
        cov = np.cov(z.T)
        assert np.allclose(cov, np.eye(2), atol=4 * np.sqrt(2 / E)), (t, cov)
    assert np.trace(kb.covariances[N]) < np.trace(kb.covariances[0])  # measurements shrink the belief


def test_belief_shield_is_fed_measurements_never_the_state():
    """The wrapped shield's x̂_t is the Kalman filter of the env's measurements (recomputed here
    from y_0..y_t and the applied inputs): it would differ if the state leaked in."""
    from safety_filters import ShieldWrapper

    env = ShieldWrapper(_cwh(), alpha=0.8)
    sh, base = env.shield, env.unwrapped
    assert sh.belief is not None and sh.method == "chance-open"
    _, info = env.reset(seed=5)
    assert info["shield/belief"] is True
    kb = KalmanBelief(base.problem.system, base.measurement_model, base.horizon)
    xh = kb.start(base.prior_mean, base.measurement)
    assert np.allclose(sh.x, xh, rtol=0, atol=1e-15)
    for t in range(base.horizon):
        _, _, term, _, info = env.step(env.action_space.sample())
        xh = kb.step(t, xh, info["shield/executed_action"], base.measurement)
        assert np.allclose(sh.x, xh, rtol=1e-12, atol=1e-15)
        assert not np.allclose(sh.x, base.state)
        if term:
            break
    # a step behind the wrapper's back is caught (the measurement moved)
    env.reset(seed=6)
    env.unwrapped.step(env.action_space.sample())
    with pytest.raises(RuntimeError, match="behind the wrapper's back"):
        env.step(env.action_space.sample())


def test_belief_shield_combinations_that_are_not_certified_are_refused():
    from safety_filters import ShieldWrapper
    from safety_filters.shields import ChanceOpenShield

    with pytest.raises(ValueError, match="certifies from exact states.*observes through noise"):
        ShieldWrapper(_chain(), method="chance-affine", alpha=0.5)
    law = moment_matched("laplace", np.zeros(2), 0.01 * np.eye(2))
    env = gym.make("sreach_gym/ChainOfIntegrators-v0", dim=2, disturbance=law, observation_noise=0.05)
    with pytest.raises(ValueError, match="belief needs a Gaussian disturbance"):
        ShieldWrapper(env, alpha=0.5)
    env = _cwh()
    sh = ChanceOpenShield.from_env(env, alpha=0.8)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="prior_mean: a belief shield starts from the prior"):
        sh.reset(env.unwrapped.measurement)
    with pytest.raises(ValueError, match=r"y: expected 4 finite numbers \(the measurement\)"):
        sh.reset([1.0, 2.0], prior_mean=env.unwrapped.prior_mean)
    with pytest.raises(ValueError, match="certify_action: a belief shield"):
        sh.certify_action(env.unwrapped.measurement, np.zeros(2))
    with pytest.raises(TypeError, match="measurement: expected a MeasurementModel"):
        ChanceOpenShield(env.unwrapped.problem, measurement=np.eye(4))
    with pytest.raises(ValueError, match="prior_mean: given to a shield fed exact states"):
        ChanceOpenShield(env.unwrapped.problem).reset(env.unwrapped.state, prior_mean=np.zeros(4))


def test_with_initial_uncertainty_adds_the_start_covariance_to_every_row():
    """σ_i² = σ_open,i² + g_iᵀ Φ P Φᵀ g_i, against an independent computation from the lifted
    matrices; the means (G Ā, G H, G E μ) are unchanged."""
    pb = problems.cwh()
    P = np.diag(np.square(CWH_NOISE))
    d0, d1 = pb.compile(), pb.with_initial_uncertainty(P).compile()
    Abar, H, E = pb.lifted()
    G, _, _ = pb.tube_constraints()
    cov_w = np.asarray(pb.system.disturbance.cov)
    GE = G @ E
    ref = np.sqrt(np.einsum("ij,jk,ik->i", GE, np.kron(np.eye(pb.horizon), cov_w), GE)
                  + np.einsum("ij,jk,ik->i", G @ Abar, P, G @ Abar))
    assert np.allclose(d1.sigma_open, ref, rtol=1e-12, atol=0)
    assert np.allclose(d1.GA, d0.GA) and np.allclose(d1.GH, d0.GH) and np.allclose(d1.Gc, d0.Gc)
    assert pb.with_initial_uncertainty(np.zeros((4, 4))) is pb
    with pytest.raises(ValueError, match="Gaussian disturbance only"):
        pb.with_disturbance(Laplace(np.zeros(4), 0.01 * np.ones(4))).with_initial_uncertainty(P)


# ------------------------------------------------------------------------------- soundness
_BELIEF_CASES = [  # (id, bare env factory (runs to the horizon), alpha, episodes)
    ("cwh-obs-noise-facet-push", lambda: _cwh(terminate_on_violation=False), 0.8, 2000),
    ("chain2-obs-noise-facet-push", lambda: _chain(terminate_on_violation=False), 0.8, 1500),
    # only the position measured (q = 1 < n = 2: the filter estimates the velocity)
    ("chain2-position-only-facet-push",
     lambda: gym.make("sreach_gym/ChainOfIntegrators-v0", dim=2, observation_noise=[CHAIN_NOISE],
                      observation_matrix=[[1.0, 0.0]], initial_cov=[0.05, 0.05], terminate_on_violation=False),
     0.8, 1500),
]


@pytest.mark.shield_soundness
@pytest.mark.parametrize("case", _BELIEF_CASES, ids=[c[0] for c in _BELIEF_CASES])
def test_belief_shield_is_sound_with_noisy_measurements(case):
    """The default shield of a noisy env is the belief shield; against proposals pushing toward
    the nearest facet *as seen from the measurement*, the episode guarantee holds and the count
    martingale E[b_N + Σ_s c_s] ≤ b_0 (tests/soundness.py ``run_counted``) holds with power
    against a 25 % overspend; the unshielded twin violates beyond the claim."""
    from agents.policies import adversarial_policy
    from safety_filters import ShieldWrapper
    from soundness import assert_can_fail, assert_shield_sound, run_counted, run_unshielded

    name, make, alpha, E = case
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # an uncertified start is reported in the claim
        env = ShieldWrapper(make(), alpha=alpha)
        run = run_counted(env, adversarial_policy, E, seed=7, label=name)
    assert run.claimed_risk > 0.15
    assert_shield_sound(run)
    assert_can_fail(run_unshielded(make(), adversarial_policy, E, seed=7), E, run.claimed_risk)


def _run_naive(env, policy, episodes, seed, alpha):
    """The exact-state shield fed y_t as if it were x_t (what a user without the belief would do):
    (violations, mean claimed risk)."""
    from safety_filters.shields import ChanceOpenShield

    base = env.unwrapped
    sh = ChanceOpenShield(base.problem, alpha)
    rng = np.random.default_rng(seed)
    viol, claims = 0, []
    for ep in range(episodes):
        env.reset(seed=seed * 100003 + ep)
        claims.append(sh.reset(base.measurement)["shield/budget"])
        done = False
        while not done:
            u, _ = sh.filter(policy(env, rng))
            _, _, term, trunc, info = env.step(u)
            sh.observe(base.measurement)
            done = term or trunc
        viol += int(info["violated"])
    return viol, float(np.mean(claims))


@pytest.mark.shield_soundness
def test_exact_state_shield_fed_measurements_breaks_its_claim_and_the_belief_shield_keeps_it():
    """Five steps to a ceiling, full thrust up, measurements as noisy as the process (s.d. 0.3):
    the exact-state shield fed y_t as x_t spends its budget b_0 = 0.01 on rows whose true
    standard deviation is √2 times what it assumes (its violation rate's CP lower end is above
    its claim); the belief shield on the same env keeps its claim."""
    from agents.policies import constant_policy
    from safety_filters import ShieldWrapper
    from soundness import cp_lower, run_counted, shield_failures

    E = 3000
    viol, claim = _run_naive(_ceiling(), constant_policy, E, seed=7, alpha=0.99)
    assert claim == pytest.approx(0.01)
    assert cp_lower(viol, E) > claim, (viol, E, claim)
    env = ShieldWrapper(_ceiling(terminate_on_violation=False), alpha=0.99)
    run = run_counted(env, constant_policy, E, seed=7, label="belief-ceiling")
    assert run.claimed_risk == pytest.approx(0.01)
    assert not shield_failures(run), run.summary()


# ------------------------------------------------------------------------------- evaluation and training
def test_evaluation_and_training_run_unchanged_on_a_noisy_env(tmp_path):
    """``evaluate_certified_safety`` and ``train`` on an env with observation noise: the row and
    run.json name the observation model; the belief shield's certificate holds on the row."""
    import json

    from agents import evaluate_certified_safety, train

    kw = dict(dim=2, observation_noise=CHAIN_NOISE)
    env_id = "sreach_gym/ChainOfIntegrators-v0"
    row = evaluate_certified_safety(env_id, "random", shield={"alpha": 0.8}, episodes=200, seed=0, progress=False,
                                    **kw)
    assert row.observation == "y = x + v, std [0.05, 0.05]" and row.risk_model == "gaussian"
    assert 0.79 < row.certificate_mean <= 0.8 and not row.guarantee_violated  # a few starts uncertified
    assert row.as_dict()["observation"] == row.observation
    bare = evaluate_certified_safety(env_id, "random", shield=None, episodes=5, seed=0, progress=False)
    assert bare.observation == "exact"
    with pytest.raises(ValueError, match="'certified' is the controller certified from the exact start"):
        evaluate_certified_safety(env_id, "certified", shield=None, episodes=2, seed=0, progress=False, **kw)
    train(env_id, algo="ppo", total_timesteps=64, shield={"alpha": 0.8}, env_kwargs=kw, log_dir=str(tmp_path),
          seed=0, n_steps=32, batch_size=32)
    run = json.loads((tmp_path / "run.json").read_text())
    assert run["observation"] == "y = x + v, std [0.05, 0.05]"
    assert run["observation_model"]["observation_std"] == [0.05, 0.05]
