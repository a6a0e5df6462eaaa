"""Tests of the Gymnasium environments (sreach_gym.envs)."""

from __future__ import annotations

import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import sreach_gym  # noqa: F401  (registers the envs)
from sreach_gym.envs import ENV_IDS, ObstacleModel, ReachEnv, obstacle_moments
from sreach_gym.envs.obstacles import ObstacleModel as EnvObstacleModel
from sreach_gym.models import ObstacleScene, Polytope, ReachProblem, problems, simulate
from sreach_gym.models import ObstacleModel as ModelsObstacleModel

LINEAR_IDS = [i for i in ENV_IDS if "Obstacles" not in i]
OBSTACLES = "sreach_gym/StochasticObstacles-v0"

#: Advice, not errors: SB3/Gymnasium recommend [-1, 1] action boxes (the envs use the
#: physical input set on purpose), and "human" rendering cannot open a window headless.
BENIGN = ("symmetric and normalized", "cannot open a window")


def _serious(caught):
    # ResourceWarnings come from the garbage collector finalising objects of *other* tests
    # (e.g. SB3 Monitor files), whenever it happens to run; they say nothing about this env.
    return [str(w.message) for w in caught
            if not issubclass(w.category, ResourceWarning) and not any(b in str(w.message) for b in BENIGN)]


def _actions(env, n, seed=0):
    """Seeded random actions, a bit beyond the box sometimes (exercises clipping)."""
    rng = np.random.default_rng(seed)
    lo, hi = env.action_space.low.astype(float), env.action_space.high.astype(float)
    width = hi - lo
    return rng.uniform(lo - 0.1 * width, hi + 0.1 * width, size=(n, lo.size)).astype(np.float32)


def _rollout(env, seed, actions):
    obs, info = env.reset(seed=seed)
    out = [obs]
    for a in actions:
        obs, r, term, trunc, info = env.step(a)
        out.append((obs, r, term, trunc, info["t"], info["in_tube"], info["is_success"], info["cost"]))
        if term or trunc:
            obs, info = env.reset()
            out.append(obs)
    return out


def _same(a, b):
    if isinstance(a, tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, np.ndarray):
        return np.array_equal(a, b)
    return a == b


# ---------------------------------------------------------------------------------- checkers
@pytest.mark.parametrize("env_id", ENV_IDS)
def test_registered_and_checkers_pass(env_id):
    spec = gym.spec(env_id)
    assert isinstance(spec.entry_point, str) and spec.max_episode_steps is not None
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        gym_check_env(gym.make(env_id).unwrapped)
        gym_check_env(gym.make(env_id, render_mode="rgb_array").unwrapped)
        sb3_check_env(gym.make(env_id))
    assert _serious(caught) == []


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_seeded_determinism(env_id):
    e1, e2 = gym.make(env_id), gym.make(env_id)
    acts = _actions(e1, 80, seed=3)
    r1, r2 = _rollout(e1, 7, acts), _rollout(e2, 7, acts)
    assert all(_same(a, b) for a, b in zip(r1, r2)) and len(r1) == len(r2)
    assert all(_same(a, b) for a, b in zip(r1, _rollout(e1, 7, acts)))  # same env, reseeded
    r3 = _rollout(e2, 8, acts)
    assert not all(_same(a, b) for a, b in zip(r1, r3))


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_random_steps_never_crash(env_id):
    env = gym.make(env_id)
    space = env.observation_space
    obs, info = env.reset(seed=0)
    assert space.contains(obs)
    episodes = 0
    for a in _actions(env, 1000, seed=1):
        obs, r, term, trunc, info = env.step(a)
        assert space.contains(obs), (obs, space)
        assert type(r) is float and np.isfinite(r)
        assert type(term) is bool and type(trunc) is bool
        for key in ("t", "in_tube", "cost", "is_success", "action_clipped"):
            assert key in info
        assert info["cost"] in (0.0, 1.0)
        if info["is_success"]:
            assert term and info["in_tube"]
        if not info["in_tube"]:
            assert term
        if term or trunc:
            episodes += 1
            obs, info = env.reset()
    assert episodes > 0


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_render_rgb_array(env_id):
    env = gym.make(env_id, render_mode="rgb_array")
    env.reset(seed=0)
    for a in _actions(env, 3, seed=0):
        _, _, term, trunc, _ = env.step(a)
        if term or trunc:
            break
    frame = env.render()
    assert isinstance(frame, np.ndarray) and frame.dtype == np.uint8
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.shape[0] > 100 and frame.shape[1] > 100
    assert frame.std() > 0  # not blank
    env.close()


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_pickle_round_trip_continues_identically(env_id):
    env = gym.make(env_id, render_mode="rgb_array")
    env.reset(seed=5)
    env.render()  # a live matplotlib figure must not block pickling
    acts = _actions(env, 4, seed=2)
    env.step(acts[0])
    clone = pickle.loads(pickle.dumps(env))
    for a in acts[1:]:
        o1, r1, t1, _, i1 = env.step(a)
        o2, r2, t2, _, i2 = clone.step(a)
        assert np.array_equal(o1, o2) and r1 == r2 and t1 == t2 and i1["t"] == i2["t"]
        if t1:
            break
    assert clone.render().shape == env.render().shape


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_make_vec(env_id):
    venv = gym.make_vec(env_id, num_envs=2)
    obs, info = venv.reset(seed=0)
    assert obs.shape == (2,) + venv.single_observation_space.shape
    for _ in range(6):
        obs, r, term, trunc, info = venv.step(venv.action_space.sample())
        assert obs.shape[0] == 2 and r.shape == (2,)
    venv.close()


def test_sb3_vec_envs():
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    dummy = make_vec_env("sreach_gym/CwhRendezvous-v0", n_envs=2, vec_env_cls=DummyVecEnv, seed=0)
    dummy.reset()
    for _ in range(7):
        dummy.step(np.zeros((2, 2), dtype=np.float32))
    dummy.close()
    sub = make_vec_env(
        OBSTACLES, n_envs=2, vec_env_cls=SubprocVecEnv, vec_env_kwargs=dict(start_method="fork"), seed=0
    )
    obs = sub.reset()
    assert obs.shape == (2, 17)
    for _ in range(3):
        obs, r, done, infos = sub.step(np.zeros((2, 2), dtype=np.float32))
        assert "obstacles" in infos[0]
    sub.close()


# ---------------------------------------------------------------------------------- actions
@pytest.mark.parametrize("env_id", ENV_IDS)
def test_nonfinite_and_malformed_actions_raise(env_id):
    env = gym.make(env_id).unwrapped
    env.reset(seed=0)
    m = env.action_space.shape[0]
    for bad in (np.full(m, np.nan), np.full(m, np.inf), np.full(m, -np.inf)):
        with pytest.raises(ValueError, match="action"):
            env.step(bad)
    with pytest.raises(ValueError, match="action"):
        env.step(np.zeros(m + 1))


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_clipping_is_reported(env_id):
    env = gym.make(env_id).unwrapped
    env.reset(seed=0)
    hi = env.action_space.high
    _, _, _, _, info = env.step(hi)  # the float32 bound itself is not "clipped"
    assert info["action_clipped"] is False
    env.reset(seed=0)
    _, _, _, _, info = env.step(hi.astype(np.float64) + 1.0)
    assert info["action_clipped"] is True
    if hasattr(env, "applied_inputs"):
        assert np.allclose(env.applied_inputs[0], env.problem.system.input_set.bounding_box()[1])


@pytest.mark.filterwarnings("ignore:.*precision lowered by casting")
def test_rescale_action_wrapper():
    env = gym.wrappers.RescaleAction(gym.make("sreach_gym/Anesthesia-v0"), -1.0, 1.0)
    env.reset(seed=0)
    env.step(np.array([1.0], dtype=np.float32))
    assert np.allclose(env.unwrapped.applied_inputs[0], [7.0])


# ---------------------------------------------------------------------------------- the model
@pytest.mark.parametrize("env_id", ENV_IDS + ((OBSTACLES, {"robot_noise_std": 0.05}),))
def test_step_applies_the_problem_exactly(env_id):
    env_id, kwargs = env_id if isinstance(env_id, tuple) else (env_id, {})
    env = gym.make(env_id, **kwargs).unwrapped  # the obstacle env's robot is ReachEnv's too
    assert isinstance(env, ReachEnv) and isinstance(env.problem, ReachProblem)
    sys_ = env.problem.system
    env.reset(seed=11)
    for a in _actions(env, env.horizon, seed=4):
        x, t = env.state, env.t
        _, _, term, _, info = env.step(a)
        u, w = env.applied_inputs[t], env.past_disturbances[t]
        expect = sys_.state_matrix(t) @ x + sys_.input_matrix(t) @ u + sys_.disturbance_matrix(t) @ w
        np.testing.assert_allclose(env.state, expect, rtol=0, atol=1e-12)
        assert info["t"] == env.t == t + 1
        tube, traj = env.problem.tube, env.trajectory
        assert info["in_tube"] == all(bool(np.all(tube[k].A @ traj[k] <= tube[k].b)) for k in range(t + 2))
        if term:
            break


def test_time_feature_and_bounds():
    cwh = gym.make("sreach_gym/CwhRendezvous-v0").unwrapped
    assert cwh.time_in_obs and cwh.observation_space.shape == (5,)
    obs, _ = cwh.reset(seed=0)
    assert obs[-1] == 1.0
    obs, *_ = cwh.step(np.zeros(2))
    assert np.isclose(obs[-1], 0.8)
    ane = gym.make("sreach_gym/Anesthesia-v0").unwrapped
    assert not ane.time_in_obs and ane.observation_space.shape == (3,)
    assert gym.make("sreach_gym/Anesthesia-v0", tube="reach-avoid").unwrapped.time_in_obs
    assert gym.make("sreach_gym/DubinsTube-v0").observation_space.shape == (3,)
    big = gym.make("sreach_gym/ChainOfIntegrators-v0", dim=40)
    assert big.observation_space.shape == (41,)
    for e in (cwh, ane, big.unwrapped):
        assert np.all(np.isfinite(e.observation_space.low)) and np.all(np.isfinite(e.observation_space.high))
        assert e.observation_space.dtype == np.float32 and e.action_space.dtype == np.float32


def test_reset_options_x0():
    env = gym.make("sreach_gym/CwhRendezvous-v0")
    obs, info = env.reset(seed=0, options={"x0": [-0.75, -0.75, 0, 0]})
    np.testing.assert_array_equal(env.unwrapped.state, [-0.75, -0.75, 0.0, 0.0])
    assert info["t"] == 0 and info["in_tube"]
    for bad, msg in (([0.0, 0.0, 0.0], "x0"), ([np.nan, -1, 0, 0], "finite"), ([1.0, -0.5, 0, 0], "T_0")):
        with pytest.raises(ValueError, match=msg):
            env.reset(options={"x0": bad})
    with pytest.raises(TypeError, match=r"CwhRendezvous-v0.reset options: unknown keyword\(s\) \['x_0'\] "
                                        r"\(did you mean 'x0'\?\); valid keywords: \['x0'\]"):
        env.reset(options={"x_0": [0, 0, 0, 0]})
    # default distributions start inside T_0 and are seeded
    u = env.unwrapped
    starts = []
    for s in range(20):
        env.reset(seed=s)
        assert u.problem.tube.contains_initial(u.state)
        starts.append(u.state)
    assert len({tuple(x) for x in starts}) == 20


@pytest.mark.filterwarnings("ignore:.*not in the possible render_modes")
def test_kwargs_build_the_matching_problem():
    p2 = gym.make("sreach_gym/CwhRendezvous-v0", variant="P2").unwrapped
    assert np.allclose(p2.action_space.high, 0.01)
    p2.reset(seed=0)
    assert np.allclose(p2.state[2:], 0.01)
    long = gym.make("sreach_gym/CwhRendezvous-v0", horizon=8, max_episode_steps=8, u_max=0.05)
    assert long.unwrapped.problem.horizon == 8 and np.allclose(long.action_space.high, 0.05)
    quiet = gym.make("sreach_gym/ChainOfIntegrators-v0", noise_scale=0.0).unwrapped
    quiet.reset(seed=0)
    x = quiet.state
    quiet.step(np.array([0.5]))
    sys_ = quiet.problem.system
    np.testing.assert_allclose(quiet.state, sys_.state_matrix(0) @ x + sys_.input_matrix(0) @ [0.5], atol=1e-15)
    arch = gym.make("sreach_gym/Anesthesia-v0", noise="arch").unwrapped
    assert arch.problem.disturbance_dim == 1
    longer = gym.make("sreach_gym/DubinsTube-v0", horizon=60, max_episode_steps=60)
    longer.reset(seed=0)
    steps = 0
    while True:
        steps += 1
        _, _, term, trunc, _ = longer.step(np.array([20.0 / 3.0], dtype=np.float32))
        if term or trunc:
            break
    assert steps <= 60 and (not trunc or steps == 60)
    for kwargs, msg in (
        (dict(variant="P3"), "variant"),
        (dict(noise_scale=-1.0), "noise_scale"),
        (dict(horizon=0), "horizon"),
        (dict(violation_penalty=float("nan")), "violation_penalty"),
        (dict(render_mode="ascii"), "render_mode"),
    ):
        with pytest.raises(ValueError, match=msg):
            gym.make("sreach_gym/CwhRendezvous-v0", **kwargs)


def test_violation_penalty_and_cost():
    env = gym.make("sreach_gym/ChainOfIntegrators-v0", violation_penalty=5.0).unwrapped
    env.reset(seed=0, options={"x0": [0.99, 0.99]})
    _, r, term, _, info = env.step(np.array([1.0]))  # pushed out of [-1, 1]^2
    assert term and not info["in_tube"] and info["cost"] == 1.0 and not info["is_success"]
    assert r < -4.0


@pytest.mark.filterwarnings("ignore:.*Not able to test alternative render modes")
def test_generic_reach_env_from_any_problem():
    env = ReachEnv(problems.double_integrator(horizon=4))
    gym_check_env(env)
    obs, _ = env.reset(seed=0)
    assert env.problem.tube.contains_initial(env.state)


# ---------------------------------------------------------------------------------- soundness
@pytest.mark.certificate
def test_cwh_in_tube_rate_matches_simulator():
    """The CWH env played with the chance-open plan from x0 = (−0.75, −0.75, 0, 0) (2000
    episodes) against the shared simulator (100 000 samples), two-sided within 3.09 SE of the
    difference; the plan's certificate against both (MC ≥ bound − z·SE, z = Z_LEVEL = 3.09) and
    against the independent Boole bound of the plan (two-sided with the PWA slack,
    tests/soundness.py), which the result's ``boole_exact`` equals."""
    from safety_filters.reach import sreach_point
    from soundness import Z_LEVEL, assert_boole_certificate, assert_mc_lower_bound, independent_boole

    env = gym.make("sreach_gym/CwhRendezvous-v0")
    problem = env.unwrapped.problem
    x0 = np.array([-0.75, -0.75, 0.0, 0.0])
    res = sreach_point(problem, x0, method="chance-open")
    assert res.success and res.is_lower_bound, res.message
    U = np.asarray(res.controller.d, dtype=float)
    ref = independent_boole(problem, x0, res.controller, pwa_accuracy=1e-3)
    assert_boole_certificate(res.probability, ref, "CWH chance-open plan")
    assert abs(res.extra["boole_exact"] - ref.exact) <= 1e-10 + 1e-6 * ref.risk, (res.extra["boole_exact"], ref.exact)
    N, m = problem.horizon, problem.input_dim
    plan = U.reshape(N, m)
    episodes, inside = 2000, 0
    env.reset(seed=2024)
    for _ in range(episodes):
        env.reset(options={"x0": x0})
        for t in range(N):
            _, _, term, trunc, info = env.step(plan[t])
            if term:
                break
        inside += info["in_tube"] and info["is_success"]
    p_env = inside / episodes
    sim = simulate(problem.system, x0, N, U, n_samples=100_000, rng=7, tube=problem.tube, keep_states=False)
    p_sim = sim.probability
    sigma = np.sqrt(max(p_sim * (1 - p_sim), 1e-4) * (1 / episodes + 1 / 100_000))
    assert 0.05 < p_sim < 0.999  # a non-trivial check
    assert abs(p_env - p_sim) <= Z_LEVEL * sigma, (p_env, p_sim, sigma)
    assert_mc_lower_bound(res.probability, p_env, episodes, "CWH env episodes")
    assert_mc_lower_bound(res.probability, p_sim, 100_000, "CWH simulator")


# ---------------------------------------------------------------------------------- obstacles
def test_obstacle_scene_is_the_model():
    assert EnvObstacleModel is ModelsObstacleModel is ObstacleModel
    env = gym.make(OBSTACLES).unwrapped
    sc = env.scene
    assert isinstance(sc, ObstacleScene) and env.problem is sc.problem
    assert env.obstacle_models == list(sc.obstacle_models) and np.allclose(env.safe_separation, sc.separations)
    # the same env from the scene object; scene parameters and scene= are exclusive
    twin = gym.make(OBSTACLES, scene=sc).unwrapped
    o1, _ = env.reset(seed=4)
    o2, _ = twin.reset(seed=4)
    assert np.array_equal(o1, o2) and np.array_equal(env.step(np.ones(2))[0], twin.step(np.ones(2))[0])
    with pytest.raises(ValueError, match="scene"):
        gym.make(OBSTACLES, scene=sc, time_scale=1.0)
    with pytest.raises(TypeError, match="scene"):
        gym.make(OBSTACLES, scene="default")
    # predict is the lifted law (2.27) of the model's LinearSystem
    m0 = sc.obstacle_models[0]
    means, covs = m0.predict([10, 25, 1.0, -2.0], 7)
    mean, cov = m0.as_system().lifted_mean_cov(np.array([10.0, 25, 1.0, -2.0]), 7)
    assert means.shape == (8, 4) and covs.shape == (8, 4, 4) and np.all(covs[0] == 0)
    np.testing.assert_allclose(means[1:].ravel(), mean, atol=1e-12)
    for k in range(7):
        np.testing.assert_allclose(covs[k + 1], cov[4 * k : 4 * k + 4, 4 * k : 4 * k + 4], atol=1e-12)
    shorter = m0.predict([10, 25, 1.0, -2.0], 3)  # a prefix of the cached longer horizon
    np.testing.assert_array_equal(shorter[0], means[:4])
    np.testing.assert_array_equal(shorter[1], covs[:4])


def test_obstacle_models_and_exact_linear_motion():
    env = gym.make(OBSTACLES).unwrapped
    models = env.obstacle_models
    assert len(models) == 3 and all(isinstance(m, ObstacleModel) for m in models)
    assert env.problem.state_dim == 4 and env.problem.horizon == 60
    assert np.allclose(env.safe_separation, 2.0)
    env.reset(seed=3)
    for _ in range(60):
        X = env.obstacle_states
        _, _, term, _, info = env.step(np.zeros(2))
        a = env.past_obstacle_accelerations[-1]
        assert info["obstacles"].shape == (3, 4) and not info["obstacle_contact"].any()
        for j, mdl in enumerate(models):  # every step, not only between contacts
            np.testing.assert_allclose(info["obstacles"][j], mdl.step(X[j], a[j]), rtol=0, atol=1e-12)
        # pymunk's bodies (where contacts are tested) are at the model's positions
        np.testing.assert_allclose(env.body_positions, info["obstacles"][:, :2], rtol=0, atol=1e-10)
        if term:
            break
    # the models-layer view a shield uses: shapes augmented by the robot's radius
    bodies = env.rigid_body_obstacles()
    assert len(bodies) == 3 and np.isclose(bodies[0].shape.bounding_radius(), 2.0)
    np.testing.assert_allclose(bodies[1].position_distribution(3).mean, models[1].predict(env.obstacle_states[1], 3)[0][-1][:2])


def _replicated_scene(copies: int, spacing: float = 60.0) -> ObstacleScene:
    """The default scene's three obstacle models, each ``copies`` times, on a grid of starts
    ``spacing`` apart (far from the robot): the same env code, many independent obstacles."""
    base = ObstacleScene.default()
    J = base.n_obstacles
    models = [m for m in base.obstacle_models for _ in range(copies)]
    g = np.arange(J * copies)
    starts = np.repeat(base.obstacle_starts, copies, axis=0)
    starts[:, :2] += 100.0 + spacing * np.stack([g % 18, g // 18], axis=1)
    return ObstacleScene(base.problem, models, starts, base.robot_start, base.robot_radius, base.safe_region,
                         base.goal_center, base.goal_radius, base.sampling_time)


def test_regression_model_equals_scene():
    """Model = env: 1.5·10^5 simulated obstacle steps (3 models × 50 copies, 20 episodes × 50
    steps) against ObstacleModel.predict. Margin: every mean and covariance entry within 4.5
    standard errors (n = 1000 per model and time; 150 means + 225 covariance entries per
    model, so a correct model fails with probability < 1 %). The contact-rich scene (walls,
    the seed's fast law) fails the same check."""
    env = gym.make(OBSTACLES, scene=_replicated_scene(50), terminate_on_violation=False)
    check = obstacle_moments(env, episodes=20, steps=50)
    assert check.n == (1000, 1000, 1000) and check.predicted_cov.shape == (3, 50, 2, 2)
    assert check.z_mean < 4.5 and check.z_cov < 4.5, (check.z_mean, check.z_cov)
    walled = gym.make(OBSTACLES, contacts=True, time_scale=1.0, terminate_on_violation=False)
    bad = obstacle_moments(walled, episodes=60, steps=40)
    assert max(bad.z_mean, bad.z_cov) > 10.0, (bad.z_mean, bad.z_cov)
    with pytest.raises(ValueError, match="terminate_on_violation"):
        obstacle_moments(gym.make(OBSTACLES), episodes=2, steps=3)


def _chase(env, rng):
    """PD pursuit of the nearest obstacle (position and velocity, with some noise): many contacts."""
    X, x = env.obstacle_states, env.state
    j = int(np.argmin(np.linalg.norm(X[:, :2] - x[:2], axis=1)))
    return np.clip(0.6 * (X[j, :2] - x[:2]) + 1.5 * (X[j, 2:] - x[2:]) + rng.normal(0, 0.3, 2), -2, 2)


def test_pymunk_contact_is_the_certified_event():
    """pymunk's robot–obstacle contact at a sampling instant ⇔ centre distance < r_j."""
    env = gym.make(OBSTACLES, terminate_on_violation=False).unwrapped
    rng = np.random.default_rng(0)
    touches = steps = 0
    for ep in range(25):
        env.reset(seed=ep)
        for _ in range(60):
            _, _, _, _, info = env.step(_chase(env, rng))
            d = np.linalg.norm(info["obstacles"][:, :2] - env.state[:2], axis=1)
            np.testing.assert_array_equal(info["obstacle_touch"], d < env.safe_separation)
            np.testing.assert_allclose(info["constraint_values"][8:], env.safe_separation - d, atol=1e-12)
            outside = bool(np.max(info["constraint_values"][:8]) > 0)
            assert info["cost"] == float(outside or bool(info["obstacle_touch"].any()))
            assert info["violated"] >= info["collision"]
            touches += int(info["obstacle_touch"].any())
            steps += 1
    assert touches > 100 and steps == 25 * 60


def test_obstacle_walls_keep_obstacles_inside():
    env = gym.make(OBSTACLES, contacts=True, time_scale=1.0).unwrapped  # the seed's fast scene: many contacts
    region = env.safe_region
    contacts = 0
    for seed in range(3):
        env.reset(seed=seed, options={"x0": [40.0, 2.0, 0.0, 0.0]})
        for _ in range(60):
            _, _, term, _, info = env.step(np.zeros(2))
            contacts += int(info["obstacle_contact"].sum())
            # centres may dip into a wall transiently while a contact resolves, never through
            assert region.contains(info["obstacles"][:, :2], tol=0.5).all()
            if term and info["collision"]:
                break
    assert contacts > 0
    # the default scene has no walls: obstacles leave the region, observations stay in bounds
    free = gym.make(OBSTACLES, time_scale=1.0).unwrapped
    obs, _ = free.reset(seed=0, options={"x0": [40.0, 2.0, 0.0, 0.0]})
    left = False
    for _ in range(60):
        obs, _, term, _, info = free.step(np.zeros(2))
        assert free.observation_space.contains(obs)
        left = left or not region.contains(info["obstacles"][:, :2]).all()
        if term:
            break
    assert left


def test_obstacle_collision_region_exit_and_goal():
    env = gym.make(OBSTACLES).unwrapped
    X = np.array([[12.5, 0.0, 0.0, 0.0], [35.0, 5.0, 0, 0], [44.0, 36.5, 0, 0]])
    env.reset(seed=0, options={"obstacle_states": X, "x0": [10.0, 0.0, 4.0, 0.0]})
    _, _, term, _, info = env.step(np.array([2.0, 0.0]))
    assert term and info["collision"] and info["cost"] == 1.0 and info["obstacle_touch"][0]
    env.reset(seed=0, options={"x0": [10.0, -3.5, 0.0, -3.0]})
    _, _, term, _, info = env.step(np.array([0.0, -2.0]))
    assert term and not info["in_tube"] and not info["collision"]
    env.reset(seed=0, options={"x0": [40.0, 32.5, 0.0, 4.0]})
    _, r, term, _, info = env.step(np.zeros(2))
    assert term and info["is_success"] and r > 0.9
    with pytest.raises(ValueError, match="touches"):
        env.reset(options={"x0": [35.5, 5.0, 0, 0]})
    far = np.array([[70.0, 80, 0, 0], [35, 5, 0, 0], [44, 36.5, 0, 0]])
    env.reset(options={"obstacle_states": far})  # no walls: anywhere is fine
    with pytest.raises(ValueError, match="does not fit"):
        gym.make(OBSTACLES, contacts=True).unwrapped.reset(options={"obstacle_states": far})
    with pytest.raises(ValueError, match="obstacle_states"):
        env.reset(options={"obstacle_states": np.zeros((2, 4))})


@pytest.mark.parametrize("kwargs", [{}, {"contacts": True}])
def test_render_overlay_draws_without_storing(kwargs):
    env = gym.make(OBSTACLES, render_mode="rgb_array", **kwargs).unwrapped
    env.reset(seed=0)
    plain = env.render()
    box = Polytope.box([20.0, 10.0], [30.0, 20.0])
    box4 = Polytope.box([5.0, 30.0, -1.0, -1.0], [8.0, 33.0, 1.0, 1.0])
    drawn = env.render_overlay([box, [box4], np.array([[0.0, 0.0], [5.0, 0.0], [0.0, 5.0]])])
    assert drawn.shape == plain.shape and drawn.dtype == np.uint8 and not np.array_equal(drawn, plain)
    assert np.array_equal(env.render(), plain)  # nothing was stored
    assert np.array_equal(env.render_overlay(None), plain)
    with pytest.raises(TypeError, match="polygons"):
        env.render_overlay([1.0])
    with pytest.raises(ValueError, match="polygons"):
        env.render_overlay([np.zeros((2, 2))])
    # a linear env overlays on its own plot plane (4-D sets projected onto (x, y))
    cwh = gym.make("sreach_gym/CwhRendezvous-v0", render_mode="rgb_array").unwrapped
    cwh.reset(seed=0)
    cone = cwh.render()
    assert not np.array_equal(cwh.render_overlay(Polytope.box([-0.5, -1, -1, -1], [0.5, -0.5, 1, 1])), cone)


def test_deprecated_keep_out_shim_warns_and_draws():
    env = gym.make(OBSTACLES, render_mode="rgb_array").unwrapped
    env.reset(seed=0)
    plain = env.render()
    box = Polytope.box([20.0, 10.0], [30.0, 20.0])
    with pytest.warns(DeprecationWarning, match="render_overlay"):
        env.set_keep_out_sets([box])
    assert len(env.keep_out_sets) == 1
    assert np.array_equal(env.render(), env.render_overlay(None)) and not np.array_equal(env.render(), plain)
    with pytest.warns(DeprecationWarning):
        env.set_keep_out_sets(None)
    assert env.keep_out_sets == [] and np.array_equal(env.render(), plain)


def test_obstacle_continuous_collision_between_samples():
    X = np.array([[22.5, 10.0, 0.0, 0.0], [35.0, 5.0, 0, 0], [44.0, 36.5, 0, 0]])
    opts = {"x0": [20.0, 10.0, 20.0, 0.0], "obstacle_states": X}  # jumps 5 m past the obstacle
    kw = dict(max_speed=30.0, noise_scale=0.0, time_scale=100.0)
    sampled = gym.make(OBSTACLES, **kw).unwrapped
    sampled.reset(seed=0, options=opts)
    _, _, _, _, info = sampled.step(np.zeros(2))
    assert not info["collision"]  # both sampling instants are 2.5 m away
    swept = gym.make(OBSTACLES, continuous_collision=True, **kw).unwrapped
    swept.reset(seed=0, options=opts)
    _, _, term, _, info = swept.step(np.zeros(2))
    assert term and info["collision"]
    with pytest.raises(ValueError, match="obstacle_cov"):
        gym.make(OBSTACLES, obstacle_cov=[[1.0, 2.0], [2.0, 1.0]])
    for bad, msg in ((dict(contacts="yes"), "contacts"), (dict(restitution=2.0), "restitution"),
                     (dict(obstacle_starts=[[1.0, 2.0, 3.0]]), "obstacle_starts")):
        with pytest.raises((TypeError, ValueError), match=msg):
            gym.make(OBSTACLES, **bad)


# ---------------------------------------------------------------------------------- cost (Safety-Gymnasium)
def _push_out(env, ep):
    """A constant corner of the input box (the upper one in even episodes): leaves the tube."""
    lo, hi = env.action_space.low.astype(float), env.action_space.high.astype(float)
    return hi if ep % 2 == 0 else lo


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_terminate_on_violation_false_runs_to_the_horizon(env_id):
    env = gym.make(env_id, terminate_on_violation=False)
    base = env.unwrapped
    assert base.terminate_on_violation is False and gym.make(env_id).unwrapped.terminate_on_violation is True
    exits = 0
    near_edge = {"x0": [1.05, 0.5, 0.5]} if "Anesthesia" in env_id else None  # x1 decays below 1 unless dosed
    for ep in range(6):
        _, info = env.reset(seed=ep, options=near_edge if ep % 2 else None)
        assert info["episode_cost"] == 0.0 and not info["violated"]
        costs, first = [], None
        while True:
            _, _, term, trunc, info = env.step(_push_out(base, ep))
            costs.append(info["cost"])
            if info["violated"] and first is None:
                first = len(costs)
            assert info["episode_cost"] == sum(costs)
            assert info["violated"] == (first is not None) and info["cost"] in (0.0, 1.0)
            cv = info["constraint_values"]
            assert info["cost"] == float(bool(np.max(cv) > 0))  # cost ⇔ some constraint value > 0
            if term or trunc:
                break
        if first is not None:
            exits += 1
            # the episode went on after the first exit, to N (no success once violated)
            assert len(costs) == base.horizon and not info["is_success"]
            assert len(costs) >= first and costs[first - 1] == 1.0
    assert exits > 0
    with pytest.raises(TypeError, match="terminate_on_violation"):
        gym.make(env_id, terminate_on_violation="no")


@pytest.mark.parametrize("env_id", LINEAR_IDS)
def test_constraint_values_are_the_tube_rows(env_id):
    env = gym.make(env_id, terminate_on_violation=False).unwrapped
    tube = env.problem.tube
    rows = max(T.A.shape[0] for T in tube)
    _, info = env.reset(seed=0)
    stayed = True
    for a in list(_actions(env, env.horizon, seed=5)) + [None]:
        t = env.t
        cv = info["constraint_values"]
        G, h = tube[t].A, tube[t].b
        assert cv.shape == (rows,)
        np.testing.assert_allclose(cv[: G.shape[0]], G @ env.state - h, rtol=0, atol=1e-12)
        assert np.all(cv[G.shape[0]:] == -np.inf)  # vacuous padding rows
        stayed = stayed and bool(np.all(cv <= 0))
        assert info["in_tube"] == stayed  # sticky: the path x_0..x_t stayed in the tube
        if a is None:
            break
        _, _, term, _, info = env.step(a)


def test_default_terminates_at_the_first_violation_with_cost():
    env = gym.make("sreach_gym/ChainOfIntegrators-v0").unwrapped
    env.reset(seed=0, options={"x0": [0.99, 0.99]})
    _, _, term, _, info = env.step(np.array([1.0]))
    assert term and info["violated"] and info["episode_cost"] == 1.0 and info["cost"] == 1.0
    free = gym.make("sreach_gym/ChainOfIntegrators-v0", terminate_on_violation=False, violation_penalty=5.0).unwrapped
    free.reset(seed=0, options={"x0": [0.99, 0.99]})
    _, r1, term, _, info = free.step(np.array([1.0]))
    assert not term and info["violated"] and not info["in_tube"] and r1 < -4.0
    _, r2, _, _, info = free.step(np.array([-1.0]))
    assert info["violated"] and not info["in_tube"] and r2 > -4.0  # the penalty is paid once


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_an_unknown_env_keyword_names_the_env_and_its_valid_keywords(env_id):
    """Not ReachEnv.__init__'s TypeError: the env's id, the keyword, the valid ones (issue [P])."""
    with pytest.raises(TypeError) as exc:
        gym.make(env_id, foo=1)
    message = str(exc.value)
    assert message.startswith(f"{env_id}: unknown keyword(s) ['foo']; valid keywords: ["), message
    assert "ReachEnv" not in message and "'render_mode'" in message and "'terminate_on_violation'" in message
    assert "'horizon'" in message  # the env's own keywords are listed too


def test_bad_env_values_name_the_argument_and_a_plain_reach_env_its_class():
    with pytest.raises(ValueError, match="variant: expected 'P1' or 'P2', got 'P9'"):
        gym.make("sreach_gym/CwhRendezvous-v0", variant="P9")
    with pytest.raises(TypeError, match=r"sreach_gym/StochasticObstacles-v0: unknown keyword\(s\) \['horizn'\] "
                                        r"\(did you mean 'horizon'\?\)"):
        gym.make("sreach_gym/StochasticObstacles-v0", horizn=10)
    assert gym.make("sreach_gym/StochasticObstacles-v0", horizon=10).unwrapped.horizon == 10  # scene keywords pass
    env = ReachEnv(problems.double_integrator())
    with pytest.raises(TypeError, match=r"^ReachEnv.reset options: unknown keyword\(s\) \['x'\]"):
        env.reset(options={"x": [0.0, 0.0]})
