"""Tests of the learner layer: envs, tiny-budget training, certified-safety evaluation, CLI."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import warnings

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
    ExecutedActionReplayBuffer,
    GuaranteeViolationWarning,
    evaluate_certified_safety,
    guarantee_check,
    load_model,
    make_env,
    summarize_episodes,
    train,
)

ENV = "sreach_gym/CwhRendezvous-v0"
ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))
HAS_SHIELD = hasattr(safety_filters, "ShieldWrapper")
needs_shield = pytest.mark.skipif(
    not HAS_SHIELD, reason="safety_filters.ShieldWrapper is not in this build (the shield layer, issue 7)"
)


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
    loaded = load_model(str(tmp_path))
    assert type(loaded) is type(model) and loaded.get_vec_normalize_env() is not None
    row = evaluate_certified_safety(ENV, loaded, episodes=20, seed=1)
    assert row.episodes == 20 and row.certificate_mean is None and not row.guarantee_violated
    model.get_env().close()  # closes the Monitor CSV files


@needs_shield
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


def test_evaluate_row_fields_random_and_certified():
    row = evaluate_certified_safety(ENV, "random", episodes=40, seed=5)
    d = row.as_dict()
    assert tuple(d) == ROW_FIELDS
    for k in ("episodes", "safety_rate", "safety_ci_low", "safety_ci_high", "certificate_mean", "certificate_min",
              "guarantee_violated", "success_rate", "mean_return", "intervention_rate", "shield_ms_per_step"):
        assert k in d
    assert d["episodes"] == 40 and d["certificate_mean"] is None and d["intervention_rate"] is None
    assert d["safety_ci_low"] <= d["safety_rate"] <= d["safety_ci_high"]
    json.dumps(d)  # JSON-ready
    again = evaluate_certified_safety(ENV, "random", episodes=40, seed=5, n_envs=3)  # same seeds, other batching
    assert again.safe_episodes == row.safe_episodes and again.mean_return == pytest.approx(row.mean_return)

    cert = evaluate_certified_safety(ENV, "certified", episodes=150, seed=0, keep_trajectories=3)
    assert 0.5 < cert.certificate_mean <= 1.0 and cert.certificate_min <= cert.certificate_mean
    assert not cert.guarantee_violated and cert.certified_fraction == 1.0
    assert len(cert.trajectories) == 3 and cert.trajectories[0].shape[1] == 4

    zero = evaluate_certified_safety(ENV, lambda obs: np.zeros(2), episodes=10, seed=0)
    assert zero.policy == "<lambda>" and zero.episodes == 10


@needs_shield
def test_evaluate_shielded_random_keeps_certificate():
    row = evaluate_certified_safety(ENV, "random", shield="chance-open", episodes=150, seed=0)
    assert row.certificate_mean is not None and 0.0 < row.certificate_mean <= 1.0
    assert row.intervention_rate is not None and row.intervention_rate > 0.0
    assert row.shield_ms_per_step is not None and row.shield_ms_per_step >= 0.0
    assert not row.guarantee_violated, row.as_dict()


@needs_shield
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
