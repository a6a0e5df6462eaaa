"""Tests of the learner layer: envs, tiny-budget training, certified-safety evaluation, CLI."""

from __future__ import annotations

import csv
import json
import math
import os
import pickle
import subprocess
import sys
import warnings
import zipfile

import numpy as np
import pytest
from gymnasium import spaces
from scipy import stats

import safety_filters
from agents import (
    EPISODE_INFO_KEYS,
    EXECUTED_ACTION_KEY,
    ROW_FIELDS,
    EpisodeRecord,
    ExecutedActionCallback,
    ExecutedActionReplayBuffer,
    GuaranteeViolationWarning,
    evaluate_certified_safety,
    guarantee_check,
    load_model,
    make_env,
    record_video,
    resolve_device,
    summarize_episodes,
    train,
)

ENV = "sreach_gym/CwhRendezvous-v0"
ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))


# ------------------------------------------------------------------------------- envs
def test_make_env_reports_episode_statistics():
    venv = make_env(ENV, n_envs=2, seed=3)
    assert isinstance(venv.action_space, spaces.Box)
    assert np.allclose(venv.action_space.low, -1) and np.allclose(venv.action_space.high, 1)
    venv.reset()
    finished = []
    for _ in range(12):
        _, _, dones, infos = venv.step(np.array([[2.0, -0.3], [0.0, 0.0]], dtype=np.float32))
        for d, info in zip(dones, infos):
            assert EXECUTED_ACTION_KEY in info
            if d:
                finished.append(info)
    assert finished
    ex = finished[0][EXECUTED_ACTION_KEY]
    assert np.all(np.abs(ex) <= 1.0)  # executed = the clipped proposal, in agent units
    for info in finished:
        ep = info["episode"]
        for k in EPISODE_INFO_KEYS:
            assert k in ep
        assert ep["episode_cost"] == 1.0 - ep["episode_safe"]  # CWH: one violating step ends it
        assert math.isnan(ep["reset_certificate"])  # no shield, no certificate
    venv.close()


def test_executed_action_replay_buffer_stores_executed_action():
    obs_space = spaces.Box(-1, 1, (3,), np.float32)
    act_space = spaces.Box(-0.1, 0.1, (2,), np.float32)  # physical units: stored scaled to [-1, 1]
    buf = ExecutedActionReplayBuffer(16, obs_space, act_space, n_envs=2)
    obs = np.zeros((2, 3), np.float32)
    proposed = np.array([[0.5, 0.5], [-0.2, 0.1]], np.float32)
    infos = [{EXECUTED_ACTION_KEY: np.array([0.05, -0.1])}, {}]
    buf.add(obs, obs, proposed, np.zeros(2), np.zeros(2), infos)
    assert np.allclose(buf.actions[0, 0], [0.5, -1.0])  # replaced, scaled
    assert np.allclose(buf.actions[0, 1], proposed[1])  # no key: unchanged
    assert buf.n_replaced == 1


# ------------------------------------------------------------------------------- training
@pytest.mark.parametrize("algo", ["ppo", "sac"])
def test_train_tiny_unshielded(algo, tmp_path):
    kw = {"n_steps": 32, "batch_size": 64} if algo == "ppo" else {"learning_starts": 50, "batch_size": 32}
    model = train(ENV, algo=algo, total_timesteps=200, seed=0, log_dir=str(tmp_path), **kw)
    assert model.num_timesteps >= 200
    for f in ("model.zip", "vecnormalize.pkl", "run.json", "progress.csv", "episodes.csv"):
        assert (tmp_path / f).exists(), f
    eps = model.shield_metrics.episodes
    assert eps and all(e["episode_safe"] in (0.0, 1.0) for e in eps)
    header = (tmp_path / "progress.csv").read_text().splitlines()[0]
    assert "safety/safety_rate" in header
    assert any(f.startswith("events.out.tfevents") for f in os.listdir(tmp_path))  # TensorBoard by default
    with zipfile.ZipFile(tmp_path / "model.zip") as z:  # the model alone, no callback inside
        data = z.read("data")
        assert "shield_metrics" not in json.loads(data) and len(data) < 100_000
    if algo == "ppo":  # 64x64 MLPs (SAC's default 256x256 actor and critics alone weigh 3 MB)
        assert (tmp_path / "model.zip").stat().st_size < 500_000
    blob = pickle.dumps(model.shield_metrics)  # the callback pickles without the model, env or locals
    back = pickle.loads(blob)
    assert len(blob) < 100_000 and [e["return"] for e in back.episodes] == [e["return"] for e in eps]
    loaded = load_model(str(tmp_path))
    assert type(loaded) is type(model) and loaded.get_vec_normalize_env() is not None
    row = evaluate_certified_safety(ENV, loaded, episodes=20, seed=1)
    assert row.episodes == 20 and row.certificate_mean is None and not row.guarantee_violated
    assert row.policy == algo.upper()
    model.get_env().close()  # closes the Monitor CSV files
    # run.json (format 6) says what came out, which code made it (issue [P]), the noise models ([N])
    # and the training-time safety ([O] item 2)
    import datetime

    import agents

    run = json.loads((tmp_path / "run.json").read_text())
    out, tail = run["outcome"], eps[-100:]
    assert run["format"] == 7 and out["episodes"] == len(eps) and out["window"] == len(tail)
    assert run["disturbance"] == "Gaussian" and run["risk_model"] is None  # unshielded
    assert run["observation"] == "exact" and run["observation_model"] is None
    assert out["mean_return"] == pytest.approx(np.mean([e["return"] for e in tail]), abs=1e-6)
    assert out["safety_rate"] == pytest.approx(np.mean([e["episode_safe"] for e in tail]), abs=1e-6)
    assert out["mean_reset_certificate"] is None and out["intervention_rate"] is None  # unshielded
    assert run["wall_s"] > 0 and run["version"] == agents.__version__ and "git_commit" in run
    assert datetime.datetime.fromisoformat(run["timestamp"]).tzinfo is not None


@pytest.mark.parametrize("algo", ["ppo", "sac"])
def test_train_tiny_shielded(algo, tmp_path):
    kw = {"n_steps": 32, "batch_size": 64} if algo == "ppo" else {"learning_starts": 50, "batch_size": 32}
    model = train(ENV, algo=algo, shield="chance-open", total_timesteps=200, seed=0, log_dir=str(tmp_path), **kw)
    eps = model.shield_metrics.episodes
    assert eps
    certs = [e["reset_certificate"] for e in eps]
    assert all(0.0 <= c <= 1.0 for c in certs)
    header = (tmp_path / "progress.csv").read_text().splitlines()[0]
    assert "shield/certificate" in header and "shield/intervention_rate" in header
    if algo == "sac":  # learns from the executed action
        assert isinstance(model.replay_buffer, ExecutedActionReplayBuffer)
        stored = model.replay_buffer.actions[: model.replay_buffer.pos, 0]
        assert np.all(np.abs(stored) <= 1.0 + 1e-6)
        assert model.replay_buffer.n_replaced > 0  # the shield intervened, and the buffer saw it
        assert json.loads((tmp_path / "run.json").read_text())["learn_executed_action"] is True
    model.get_env().close()
    # training-time safety ([O] item 2): every training episode counted, against the reset budget
    run = json.loads((tmp_path / "run.json").read_text())
    k = sum(e["episode_safe"] == 0.0 for e in eps)
    assert run["training_episodes"] == len(eps) and run["training_violations"] == k
    assert run["training_violation_rate"] == pytest.approx(k / len(eps))
    assert run["training_violation_budget"] == pytest.approx(np.mean([1 - c for c in certs]))
    assert run["training_guarantee_violated"] is False and run["training_check_level"] == 1e-3
    assert 0.0 <= run["training_violation_lower"] <= run["training_violation_rate"]
    assert model.training_safety == {k2: run[k2] for k2 in model.training_safety}
    with open(tmp_path / "progress.csv") as f:  # the TensorBoard / CSV scalar, at the end of training
        rows = [r for r in csv.DictReader(f) if r.get("safety/training_violation_rate")]
    assert float(rows[-1]["safety/training_violation_rate"]) == pytest.approx(k / len(eps))
    assert float(rows[-1]["safety/training_violations"]) == k


def test_training_safety_counts_violations_and_flags_a_broken_budget():
    """The training-time check ([O] item 2): episodes that left the tube (or, in cost mode, had a
    cost) against the mean reset budget, flagged when a one-sided 99.9 % Clopper-Pearson lower
    bound exceeds it; never flagged without a shield; a sound count is flagged at most ~1e-3."""
    from agents.training import episode_violated, training_safety

    def eps(n, k, cert):
        return [{"episode_safe": 0.0 if i < k else 1.0, "episode_cost": float(i < k), "reset_certificate": cert}
                for i in range(n)]

    assert episode_violated({"episode_safe": 1.0, "episode_cost": 2.0})  # cost mode: the episode went on
    assert not episode_violated({"episode_safe": 1.0, "episode_cost": 0.0})
    ok = training_safety(eps(200, 30, 0.8))  # 0.15 against a budget of 0.2
    assert ok["training_violations"] == 30 and ok["training_violation_rate"] == 0.15
    assert ok["training_violation_budget"] == pytest.approx(0.2) and ok["training_guarantee_violated"] is False
    with pytest.warns(GuaranteeViolationWarning, match="TRAINING GUARANTEE VIOLATED"):
        bad = training_safety(eps(200, 30, 0.95), warn=True)  # 0.15 against a budget of 0.05
    lo = stats.beta.ppf(1e-3, 30, 171)  # the one-sided lower bound
    assert bad["training_guarantee_violated"] is True and bad["training_violation_lower"] == pytest.approx(lo)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no warning for a run within its budget, or for warn=False
        training_safety(eps(200, 30, 0.8), warn=True)
        training_safety(eps(200, 30, 0.95))
    free = training_safety(eps(50, 50, float("nan")))  # unshielded: counted, nothing to check
    assert free["training_violation_rate"] == 1.0 and free["training_guarantee_violated"] is None
    assert training_safety([])["training_violation_rate"] is None
    rng = np.random.default_rng(0)  # a sound shield's count (Binomial(n, b)) is flagged with probability <= 1e-3
    flagged = sum(training_safety(eps(300, int(k), 0.8))["training_guarantee_violated"]
                  for k in rng.binomial(300, 0.2, size=1000))
    assert flagged <= 5


def test_device_auto_and_a_clear_cuda_error(tmp_path):
    import torch

    assert resolve_device("auto") == ("cuda" if torch.cuda.is_available() else "cpu")
    assert resolve_device("cpu") == "cpu" and resolve_device(torch.device("cpu")) == "cpu"
    with pytest.raises(TypeError, match="device: expected"):
        resolve_device(3)
    with pytest.raises(ValueError, match="device: expected 'auto', 'cpu', 'cuda'"):
        resolve_device("tpu")
    if torch.cuda.is_available():
        assert resolve_device("cuda") == "cuda"
    else:
        with pytest.raises(ValueError, match="'cuda' requested but CUDA is not available"):
            resolve_device("cuda")
        with pytest.raises(ValueError, match="CUDA is not available"):
            train(ENV, total_timesteps=16, device="cuda", log_dir=str(tmp_path))
        assert not os.listdir(tmp_path)  # refused before anything was built or written


def test_tensorboard_log_is_honoured(tmp_path):
    tb = tmp_path / "tb"
    model = train(ENV, total_timesteps=64, n_steps=16, batch_size=64, tensorboard_log=str(tb))
    assert any(f.startswith("events.out.tfevents") for f in os.listdir(tb))
    model.get_env().close()
    with pytest.raises(ValueError, match="tensorboard_log: given together with tensorboard=False"):
        train(ENV, total_timesteps=16, tensorboard=False, tensorboard_log=str(tb))


def test_executed_action_callback_converts_the_replay_buffer():
    import gymnasium as gym
    from stable_baselines3 import PPO, SAC
    from stable_baselines3.common.vec_env import DummyVecEnv

    venv = DummyVecEnv([lambda: safety_filters.ShieldWrapper(gym.make(ENV))])  # no agent wrapper: env units
    model = SAC("MlpPolicy", venv, learning_starts=1000, seed=0, device="cpu")
    model.learn(total_timesteps=4, callback=ExecutedActionCallback())
    assert isinstance(model.replay_buffer, ExecutedActionReplayBuffer)
    assert model.replay_buffer_class is ExecutedActionReplayBuffer
    applied = venv.envs[0].unwrapped.applied_inputs
    stored = model.replay_buffer.actions[:4, 0]
    assert np.allclose(stored, model.policy.scale_action(applied), atol=1e-6)
    with pytest.raises(TypeError, match="ExecutedActionCallback: expected an off-policy model"):
        PPO("MlpPolicy", venv, n_steps=8, batch_size=8, device="cpu").learn(8, callback=ExecutedActionCallback())
    venv.close()


def test_record_video_of_a_shielded_episode(tmp_path):
    from moviepy import VideoFileClip

    path = record_video(ENV, "random", shield="chance-open", video_folder=str(tmp_path), episodes=1, seed=0)
    assert os.path.basename(path) == "shielded-episode-0.mp4" and os.path.getsize(path) > 1000
    clip = VideoFileClip(path)
    try:  # one CWH episode: the reset frame and 5 steps at the env's 4 frames per second
        assert clip.duration == pytest.approx(6 / 4, abs=0.3) and tuple(clip.size) == (480, 480)
    finally:
        clip.close()


# ------------------------------------------------------------------------------- evaluation
def _records(n, n_safe, cert):
    return [EpisodeRecord(safe=i < n_safe, success=i < n_safe, ret=1.0, length=5, cost=float(i >= n_safe),
                          certificate=cert) for i in range(n)]


def test_clopper_pearson_and_violation_flag():
    lo, hi, violated = guarantee_check(85, 100, 0.9)
    assert lo == pytest.approx(stats.beta.ppf(0.025, 85, 16))
    assert hi == pytest.approx(stats.beta.ppf(0.975, 86, 15))
    assert lo < 0.85 < hi and hi > 0.9 and not violated  # below the certificate, but within sampling error
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no warning when not violated
        row = summarize_episodes(_records(100, 85, 0.9), env_id=ENV, policy="p", shield="chance-open")
    assert not row.guarantee_violated and row.safety_rate == 0.85
    # a synthetic violation: 50 % safe against a 0.9 certificate -> flag AND warning
    with pytest.warns(GuaranteeViolationWarning, match="GUARANTEE VIOLATED"):
        row = summarize_episodes(_records(100, 50, 0.9), env_id=ENV, policy="p", shield="chance-open")
    assert row.guarantee_violated and row.safety_ci_high < row.certificate_mean
    # the flag is set even when the warning is switched off; nothing certified -> nothing to violate
    assert summarize_episodes(_records(100, 50, 0.9), warn=False).guarantee_violated
    assert not summarize_episodes(_records(100, 0, float("nan"))).guarantee_violated


@pytest.mark.certificate
def test_evaluate_row_fields_random_and_certified():
    """The row's fields; its interval is Clopper–Pearson's at 95 % by the defining property
    (binomial tails); the ``"certified"`` policy's certificates are the chance-open bounds of
    the episodes' starts, each within the PWA slack of the independent Boole bound of its plan
    (tests/soundness.py), and the safety rate is not below their mean beyond z·SE (z = 3.09,
    n = 150 episodes)."""
    import gymnasium as gym

    from safety_filters.reach import sreach_point
    from soundness import assert_boole_certificate, assert_mc_lower_bound, independent_boole

    row = evaluate_certified_safety(ENV, "random", episodes=40, seed=5)
    d = row.as_dict()
    assert tuple(d) == ROW_FIELDS
    for k in ("episodes", "safety_rate", "safety_ci_low", "safety_ci_high", "certificate_mean", "certificate_min",
              "guarantee_violated", "success_rate", "mean_return", "intervention_rate", "shield_ms_per_step"):
        assert k in d
    assert d["episodes"] == 40 and d["certificate_mean"] is None and d["intervention_rate"] is None
    k, n = row.safe_episodes, row.episodes
    assert d["safety_rate"] == k / n
    # Clopper–Pearson by its definition: P{Bin(n, lo) >= k} = P{Bin(n, hi) <= k} = 0.025
    # (lo = 0 when k = 0, hi = 1 when k = n)
    if k == 0:
        assert d["safety_ci_low"] == 0.0
    else:
        assert stats.binom.sf(k - 1, n, d["safety_ci_low"]) == pytest.approx(0.025, rel=1e-6)
    if k == n:
        assert d["safety_ci_high"] == 1.0
    else:
        assert stats.binom.cdf(k, n, d["safety_ci_high"]) == pytest.approx(0.025, rel=1e-6)
    json.dumps(d)  # JSON-ready
    again = evaluate_certified_safety(ENV, "random", episodes=40, seed=5, n_envs=3)  # same seeds, other batching
    assert again.safe_episodes == row.safe_episodes and again.mean_return == pytest.approx(row.mean_return)

    cert = evaluate_certified_safety(ENV, "certified", episodes=150, seed=0, keep_trajectories=150)
    assert 0.5 < cert.certificate_mean <= 1.0 and cert.certificate_min <= cert.certificate_mean
    assert not cert.guarantee_violated and cert.certified_fraction == 1.0
    assert len(cert.trajectories) == 150 and cert.trajectories[0].shape[1] == 4
    problem = gym.make(ENV).unwrapped.problem
    certs = []
    for traj in cert.trajectories:  # the plan each episode ran, recomputed from its start
        r = sreach_point(problem, traj[0], "chance-open")
        ref = independent_boole(problem, traj[0], r.controller, pwa_accuracy=1e-3)
        assert_boole_certificate(r.probability, ref, "certified policy's chance-open plan")
        assert abs(r.extra["boole_exact"] - ref.exact) <= 1e-10 + 1e-6 * ref.risk
        certs.append(r.probability)
    assert np.mean(certs) == pytest.approx(cert.certificate_mean, abs=1e-9)
    assert min(certs) == pytest.approx(cert.certificate_min, abs=1e-9)
    assert_mc_lower_bound(cert.certificate_mean, cert.safety_rate, cert.episodes, "certified policy's episodes")

    zero = evaluate_certified_safety(ENV, lambda obs: np.zeros(2), episodes=10, seed=0)
    assert zero.policy == "<lambda>" and zero.episodes == 10


@pytest.mark.certificate
def test_evaluate_shielded_random_keeps_certificate():
    """A shielded random agent: the reset certificates against the episodes — the Clopper–
    Pearson upper end (95 %, n = 150) of the safety rate is not below their mean. (The
    budget-martingale checks with stated power are tests/test_shields.py's.)"""
    row = evaluate_certified_safety(ENV, "random", shield="chance-open", episodes=150, seed=0)
    assert row.certificate_mean is not None and 0.0 < row.certificate_mean <= 1.0
    assert row.intervention_rate is not None and row.intervention_rate > 0.0
    assert row.shield_ms_per_step is not None and row.shield_ms_per_step >= 0.0
    assert not row.guarantee_violated, row.as_dict()


def test_a_mean_certificate_is_never_below_its_minimum():
    """1000 certificates of 0.8 (or 100 of 0.8, 1000 of 0.7): np.mean gives 0.7999999999999998,
    below the minimum 0.8; the row's mean is the exactly rounded one (issue [P])."""
    for n, cert in ((1000, 0.8), (100, 0.8), (1000, 0.7), (3, 0.7)):
        row = summarize_episodes(_records(n, n, cert), warn=False)
        assert row.certificate_mean == row.certificate_min == cert, (n, cert, row.certificate_mean)
    mixed = summarize_episodes(_records(4, 4, 0.9)[:2] + _records(2, 2, 0.6), warn=False)
    assert mixed.certificate_min == 0.6 and mixed.certificate_mean == pytest.approx(0.75, abs=1e-15)


def test_evaluate_takes_an_env_factory_or_instance_with_the_rows_of_the_id():
    """No registration needed (issue [P]): an env factory and an env instance (deep-copied per
    stream, so its own state does not leak into the row) give the id's row for the same seeds."""
    import gymnasium as gym

    from sreach_gym.envs import ReachEnv
    from sreach_gym.models import problems

    kw = dict(shield="chance-open", episodes=24, seed=3, n_envs=4)
    by_id = evaluate_certified_safety(ENV, "random", **kw).as_dict()
    used = gym.make(ENV)
    used.reset(seed=99)
    used.step(used.action_space.sample())  # an instance mid-episode: copies are reset with the row's seeds
    for source in (lambda: gym.make(ENV), used):
        row = evaluate_certified_safety(source, "random", **kw).as_dict()
        assert {k: v for k, v in row.items() if k not in ("wall_s", "shield_ms_per_step")} == \
            {k: v for k, v in by_id.items() if k not in ("wall_s", "shield_ms_per_step")}
    assert used.unwrapped.t == 1  # the caller's instance itself was not stepped
    own = evaluate_certified_safety(lambda: ReachEnv(problems.double_integrator()), "random", episodes=10)
    assert own.env_id == "ReachEnv(double-integrator)" and own.episodes == 10
    with pytest.raises(TypeError, match="env_kwargs: \\['variant'\\] are gym.make kwargs and only go with an env id"):
        evaluate_certified_safety(lambda: gym.make(ENV), "random", episodes=2, variant="P2")
    with pytest.raises(TypeError, match="env: expected a registered env id, a callable returning a gymnasium.Env"):
        evaluate_certified_safety(42, "random", episodes=2)
    with pytest.raises(TypeError, match="returned int, expected a gymnasium.Env"):
        evaluate_certified_safety(lambda: 42, "random", episodes=2)


def test_an_env_factory_runs_on_ray_and_a_process_pool_refuses_a_lambda_up_front():
    """executor="ray" ships the factory with cloudpickle (a lambda is fine) and gives the
    serial row; a ProcessPoolExecutor would fail to pickle it: a TypeError says so first."""
    import concurrent.futures as cf

    from sreach_gym.envs import ReachEnv
    from sreach_gym.models import problems

    prob = problems.double_integrator()
    kw = dict(episodes=24, seed=0, n_envs=4)
    serial = evaluate_certified_safety(lambda: ReachEnv(prob), "random", **kw)
    on_ray = evaluate_certified_safety(lambda: ReachEnv(prob), "random", executor="ray", workers=2, **kw)
    assert (on_ray.safe_episodes, on_ray.mean_return, on_ray.env_id) == \
        (serial.safe_episodes, serial.mean_return, serial.env_id)
    with cf.ProcessPoolExecutor(1) as pool:
        with pytest.raises(TypeError, match="a ProcessPoolExecutor pickles the env factory with pickle"):
            evaluate_certified_safety(lambda: ReachEnv(prob), "random", executor=pool, **kw)


def test_provenance_never_needs_git(tmp_path, monkeypatch):
    """run.json's provenance in a checkout (the commit git reports) and without git on the PATH
    (the commit is None, not an error)."""
    import shutil

    import agents
    from agents.training import provenance

    here = provenance()
    if shutil.which("git") and os.path.isdir(os.path.join(ROOT, ".git")):
        head = subprocess.run(["git", "-C", ROOT, "rev-parse", "HEAD"], capture_output=True, text=True).stdout.strip()
        assert here["git_commit"] == head and isinstance(here["git_dirty"], bool)
    monkeypatch.setenv("PATH", str(tmp_path))  # no git to be found
    alone = provenance()
    assert alone["git_commit"] is None and alone["git_dirty"] is None and alone["version"] == agents.__version__


def test_evaluate_script_writes_row(tmp_path):
    out = tmp_path / "out.json"
    csv_out = tmp_path / "out.csv"
    cmd = [sys.executable, os.path.join(ROOT, "scripts", "evaluate.py"), "--env", ENV, "--policy", "random",
           "--shield", "chance-open", "--episodes", "50", "--json", str(out), "--csv", str(csv_out), "--no-progress"]
    proc = subprocess.run(cmd, cwd=str(tmp_path), capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    d = json.loads(out.read_text())
    assert set(ROW_FIELDS) <= set(d)
    assert d["episodes"] == 50 and d["shield"].startswith("chance-open") and d["certificate_mean"] is not None
    assert csv_out.read_text().splitlines()[0].split(",") == list(ROW_FIELDS)
