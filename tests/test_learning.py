"""Shield-aware training and the PPO-Lagrangian baseline (issue [H], items 4–5).

The intervention penalty's reward arithmetic on a real shielded CWH env, PPO-Lagrangian's
dual ascent (direction, projection onto λ ≥ 0, the one-time episode cost), tiny real
trainings with their run.json, the train command's new options and the demo's rows.
"""

from __future__ import annotations

import json
import math

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.vec_env import DummyVecEnv

import safety_filters
import sreach_gym  # noqa: F401
from agents import (InterventionPenalty, LagrangeMultiplierCallback, LagrangianCostWrapper, load_model, make_env,
                    make_single_env, read_run, train)
from agents.lagrangian import COST_KEY, dual_ascent_step, episode_cost_limit
from agents.penalties import DISTANCE_KEY, EPISODE_PENALTY_KEY, PENALTY_KEY, intervention_distance
from sreach_cli import demo as demo_cli
from sreach_cli import train as train_cli

ENV = "sreach_gym/CwhRendezvous-v0"


# ------------------------------------------------------------------------- intervention penalty
def test_intervention_distance_normalises_by_the_half_width_and_ignores_clipping():
    low, high = np.array([-0.1, -2.0]), np.array([0.1, 2.0])
    # one full half-width in each coordinate: ‖(1, 1)‖₂ / √2 = 1
    assert intervention_distance([0.1, 2.0], [0.0, 0.0], low, high) == pytest.approx(1.0)
    # opposite corners: the largest distance, 2
    assert intervention_distance(high, low, low, high) == pytest.approx(2.0)
    # a proposal beyond the box is measured from its clipped value: clipping alone costs nothing
    assert intervention_distance([5.0, -9.0], [0.1, -2.0], low, high) == 0.0
    assert intervention_distance([0.3, 0.0], [0.0, 0.0], low, high) == pytest.approx(1.0 / math.sqrt(2))


def _twins(penalty, cost):
    """The same shielded CWH env twice, the second behind InterventionPenalty."""
    plain = safety_filters.ShieldWrapper(gym.make(ENV), method="chance-open")
    paid = InterventionPenalty(safety_filters.ShieldWrapper(gym.make(ENV), method="chance-open"), penalty, cost)
    return plain, paid


def test_penalty_wrapper_reward_is_reward_minus_the_price_of_the_override():
    lam, c = 0.7, 0.05
    plain, paid = _twins(lam, c)
    box = plain.unwrapped.action_space
    rng = np.random.default_rng(3)
    seen = {True: 0, False: 0}
    for ep in range(4):
        plain.reset(seed=ep)
        paid.reset(seed=ep)
        total, done = 0.0, False
        while not done:
            # alternately the plan's own input (accepted) and a random corner (mostly overridden)
            plan = plain.get_wrapper_attr("shield").plan.first_input()
            a = plan if plain.unwrapped.t % 2 == 0 else np.where(rng.random(2) < 0.5, box.low, box.high)
            _, r0, term0, trunc0, info0 = plain.step(a)
            _, r1, term1, trunc1, info1 = paid.step(a)
            assert (term0, trunc0) == (term1, trunc1)
            intervened = bool(info1["shield/intervened"])
            assert intervened == bool(info0["shield/intervened"])
            d = intervention_distance(info1["shield/proposed_action"], info1["shield/executed_action"], box.low, box.high)
            want = lam * d + c if intervened else 0.0
            assert info1[DISTANCE_KEY] == pytest.approx(d if intervened else 0.0, abs=1e-12)
            assert info1[PENALTY_KEY] == pytest.approx(want, abs=1e-12)
            assert r1 == pytest.approx(r0 - want, abs=1e-12)
            seen[intervened] += 1
            total += info1[PENALTY_KEY]
            done = term1 or trunc1
        assert info1[EPISODE_PENALTY_KEY] == pytest.approx(total, abs=1e-12)
    assert seen[True] and seen[False]  # both branches were exercised


def test_penalty_wrapper_refuses_bad_weights_and_a_missing_shield():
    env = gym.make(ENV)
    with pytest.raises(ValueError, match="intervention_penalty: expected a finite number >= 0"):
        InterventionPenalty(safety_filters.ShieldWrapper(env, method="chance-open"), penalty=-1.0)
    with pytest.raises(ValueError, match="intervention_cost: expected a finite number >= 0"):
        InterventionPenalty(safety_filters.ShieldWrapper(env, method="chance-open"), cost=float("nan"))
    bare = InterventionPenalty(gym.make(ENV), penalty=1.0)
    bare.reset(seed=0)
    with pytest.raises(ValueError, match="needs a ShieldWrapper below it"):
        bare.step(np.zeros(2))
    with pytest.raises(ValueError, match="intervention_penalty / intervention_cost: need a shield"):
        make_env(ENV, shield=None, intervention_penalty=0.5)
    accepted = InterventionPenalty(gym.make(ENV), penalty=1.0)
    info = {"shield/intervened": False, "shield/proposed_action": np.array([9.0, -9.0])}  # clipped, accepted
    assert accepted.step_penalty(info) == {PENALTY_KEY: 0.0, DISTANCE_KEY: 0.0}


def test_shield_aware_training_logs_the_penalty_and_records_it(tmp_path):
    model = train(ENV, "ppo", shield="chance-open", total_timesteps=64, seed=0, log_dir=str(tmp_path), n_envs=2,
                  n_steps=16, batch_size=32, intervention_penalty=0.5, intervention_cost=0.1)
    model.get_env().close()
    header = (tmp_path / "progress.csv").read_text().splitlines()[0].split(",")
    assert "shield/penalty_per_step" in header and "safety/episode_penalty" in header
    eps = model.shield_metrics.episodes
    assert eps and all(e[EPISODE_PENALTY_KEY] >= 0.0 for e in eps)
    assert any(e[EPISODE_PENALTY_KEY] > 0.0 for e in eps)  # an untrained agent is overridden, and pays
    # the Monitor's return is the env's own: an override never lowers it by the penalty
    assert "episode_penalty" in (tmp_path / "episodes.csv").read_text().splitlines()[0]
    run = read_run(str(tmp_path))
    assert run["intervention_penalty"] == 0.5 and run["intervention_cost"] == 0.1 and run["lagrangian"] is None
    assert run["torch_num_threads"] == 1
    assert run["shield"]["override"] == "keep-slack"  # recorded: a later default cannot change the shield
    with pytest.raises(ValueError, match="need a shield"):
        train(ENV, total_timesteps=16, intervention_cost=1.0, tensorboard=False)


# ------------------------------------------------------------------------- PPO-Lagrangian
def test_dual_ascent_rises_above_the_limit_falls_below_and_stays_nonnegative():
    cb = LagrangeMultiplierCallback(cost_limit=0.2, lr=0.5)
    cb.wrapper = LagrangianCostWrapper(make_env(ENV, n_envs=1, seed=0), lagrange_multiplier=0.0)
    lam = [cb.lagrange_multiplier]
    for costs in ([1.0, 1.0, 0.0, 1.0], [1.0] * 5):  # J_c = 0.75, then 1.0 > d
        lam.append(cb.update(costs))
    assert lam[1] == pytest.approx(0.5 * (0.75 - 0.2)) and lam[2] == pytest.approx(lam[1] + 0.5 * 0.8)
    assert cb.update([]) == lam[2] and len(cb.history) == 2  # no episode completed: no update
    for _ in range(8):  # safe rollouts: λ falls back toward 0, never below
        lam.append(cb.update([0.0] * 10))
    assert all(b < a for a, b in zip(lam[2:], lam[3:]) if a > 0) and lam[-1] == 0.0 and min(lam) >= 0.0
    assert cb.wrapper.lagrange_multiplier == 0.0
    assert dual_ascent_step(0.0, 0.0, 0.2, 10.0) == 0.0
    assert episode_cost_limit(None) == pytest.approx(0.2) and episode_cost_limit(None, 0.9) == pytest.approx(0.1)
    with pytest.raises(ValueError, match="cost_limit: expected a probability in \\[0, 1\\]"):
        LagrangeMultiplierCallback(cost_limit=1.5, lr=1.0)
    with pytest.raises(ValueError, match="lambda_lr: expected a finite number >= 0"):
        LagrangeMultiplierCallback(cost_limit=0.2, lr=-1.0)
    cb.wrapper.close()


def _two_envs(terminate):
    """Env 0 behind the shield (mostly safe episodes), env 1 unshielded (mostly violating)."""
    kw = {"terminate_on_violation": terminate}
    venv = DummyVecEnv([lambda: make_single_env(ENV, "chance-open", **kw), lambda: make_single_env(ENV, None, **kw)])
    venv.seed(5)
    return venv


@pytest.mark.parametrize("terminate", [True, False])
def test_cost_wrapper_charges_lambda_once_per_violating_episode(terminate):
    """r − λ c with c = 1 on the first unsafe step only, whatever terminate_on_violation says."""
    lam = 2.5
    plain, priced = _two_envs(terminate), LagrangianCostWrapper(_two_envs(terminate), lam)
    plain.reset()
    priced.reset()
    rng = np.random.default_rng(0)
    ep_cost = np.zeros(2)
    finished = []
    for _ in range(30):
        a = rng.uniform(-1, 1, (2, 2)).astype(np.float32)
        _, r0, d0, i0 = plain.step(a)
        _, r1, d1, i1 = priced.step(a)
        assert np.array_equal(d0, d1)
        c = np.array([info[COST_KEY] for info in i1])
        assert np.allclose(r1, r0 - lam * c, atol=1e-6)
        ep_cost += c
        for k in np.flatnonzero(d1):
            assert ep_cost[k] == float(i1[k]["violated"])  # the episode's cost: 1[episode violated], once
            finished.append(ep_cost[k])
            ep_cost[k] = 0.0
    assert priced.pop_episode_costs() == finished and priced.episode_costs == []
    assert 0.0 in finished and 1.0 in finished  # safe and violating episodes both seen
    plain.close()
    priced.close()


def test_ppo_lagrangian_tiny_training_round_trip(tmp_path):
    model = train(ENV, "ppo-lagrangian", total_timesteps=256, seed=0, log_dir=str(tmp_path), n_steps=32,
                  batch_size=64, lambda_lr=0.3, cost_limit=0.1)
    model.get_env().close()
    hist = model.lagrangian.history
    assert len(hist) == 2 and all(h["lambda"] >= 0.0 for h in hist)
    assert hist[0]["lambda"] == pytest.approx(max(0.0, 0.3 * (hist[0]["episode_cost"] - 0.1)))
    header = (tmp_path / "progress.csv").read_text().splitlines()[0].split(",")
    assert "lagrangian/lambda" in header and "lagrangian/episode_cost" in header
    run = read_run(str(tmp_path))
    assert run["algo"] == "ppo-lagrangian" and run["shield"] is None
    assert run["lagrangian"] == {"cost_limit": 0.1, "lambda_lr": 0.3, "lambda_init": 0.0,
                                 "lambda_final": pytest.approx(hist[-1]["lambda"]), "updates": 2,
                                 "lambda_history": [[h["timesteps"], pytest.approx(h["lambda"])] for h in hist]}
    from sreach_cli.plots import read_lambda  # what sreach-plot draws λ from: λ_init at 0, then each update

    assert read_lambda(str(tmp_path)) == [(0.0, 0.0)] + [(h["timesteps"], pytest.approx(h["lambda"])) for h in hist]
    with open(tmp_path / "run.json") as f:
        assert json.load(f)["intervention_penalty"] == 0.0
    loaded = load_model(str(tmp_path))
    assert type(loaded).__name__ == "PPO" and loaded.get_vec_normalize_env() is not None
    from agents import evaluate_certified_safety  # a PPO underneath, named as trained

    assert evaluate_certified_safety(ENV, loaded, episodes=2).policy == "PPO-Lagrangian"
    with pytest.raises(ValueError, match="cost_limit: only used with algo='ppo-lagrangian'"):
        train(ENV, "ppo", total_timesteps=16, cost_limit=0.2, tensorboard=False)
    with pytest.raises(ValueError, match="algo: expected one of"):
        train(ENV, "trpo", total_timesteps=16)


def test_the_default_cost_limit_is_the_decimal_complement_of_alpha():
    """run.json recorded 1.0 - 0.8 = 0.19999999999999996; the limit is the decimal 1 - alpha."""
    assert 1.0 - 0.8 != 0.2  # the float subtraction the default used to be
    assert episode_cost_limit(None) == 0.2 and episode_cost_limit(None, 0.9) == 0.1
    assert episode_cost_limit(None, 0.95) == 0.05 and episode_cost_limit(0.3, 0.8) == 0.3


def test_lagrange_callback_needs_the_cost_wrapper():
    from stable_baselines3 import PPO

    venv = DummyVecEnv([lambda: gym.make(ENV)])
    model = PPO("MlpPolicy", venv, n_steps=8, batch_size=8, device="cpu")
    with pytest.raises(TypeError, match="no LagrangianCostWrapper"):
        model.learn(8, callback=LagrangeMultiplierCallback(0.2, 1.0))
    venv.close()


# ------------------------------------------------------------------------- command line and demo
@pytest.mark.parametrize("argv, shield", [
    (["--algo", "ppo-lagrangian"], None),  # the baseline runs unshielded by default
    (["--algo", "ppo-lagrangian", "--shield", "chance-open"], {"method": "chance-open"}),
    (["--intervention-penalty", "1.0"], {"method": "chance-open"}),
    ([], {"method": "chance-open"}),
])
def test_train_command_resolves_the_new_options(argv, shield):
    ap = train_cli.build_parser()
    args = ap.parse_args(argv)
    assert train_cli.resolve_arguments(ap, args) == shield


@pytest.mark.parametrize("argv, message", [
    (["--shield", "none", "--intervention-penalty", "1"], "--intervention-penalty: need a shield"),
    (["--algo", "ppo-lagrangian", "--intervention-cost", "0.1"], "--intervention-cost: need a shield"),
    (["--cost-limit", "0.2"], "--cost-limit: only used with --algo ppo-lagrangian"),
    (["--algo", "ppo-lagrangian", "--cost-limit", "1.5"], "--cost-limit: expected a number in [0, 1], got 1.5"),
    (["--intervention-penalty", "-1"], "--intervention-penalty: expected a finite number >= 0, got -1.0"),
])
def test_train_command_refuses_bad_combinations(argv, message, capsys):
    with pytest.raises(SystemExit) as exc:  # a usage error (exit 2) before anything is trained
        train_cli.main(argv + ["--log-dir", "/nonexistent/never-written"])
    err = capsys.readouterr().err
    assert (exc.value.code, message in err) == (2, True), err


def test_demo_has_the_shield_aware_and_lagrangian_rows():
    trainings = {spec.key: spec for spec in demo_cli.selected(demo_cli.TRAININGS, all_rows=False)}
    aware, lag = trainings["ppo_aware"], trainings["ppo_lagrangian"]
    assert aware.shield == "shield" and dict(aware.train_kwargs)["intervention_penalty"] > 0
    assert lag.algo == "ppo-lagrangian" and lag.shield is None
    rows = {(r.policy, r.shield) for r in demo_cli.selected(demo_cli.ROWS, all_rows=False)}
    for want in [("ppo_aware", "shield"), ("ppo_aware", None), ("ppo_lagrangian", None), ("ppo_unshielded", None),
                 ("ppo_unshielded", "shield"), ("certified", None), ("random", None), ("random", "shield")]:
        assert want in rows, want
    assert ("ppo_shielded", "shield") not in rows  # the slow no-penalty run only with --all-rows
    every = {(r.policy, r.shield) for r in demo_cli.selected(demo_cli.ROWS, all_rows=True)}
    assert {("ppo_shielded", "shield"), ("ppo_shielded", None)} <= every
    keys = {spec.key for spec in demo_cli.TRAININGS}
    assert all(r.policy in keys | {"certified", "random"} for r in demo_cli.ROWS)
    assert demo_cli.VIDEO[0] in trainings and demo_cli.DEVICE == "cpu"


def test_read_run_gives_an_older_run_the_override_it_trained_behind(tmp_path):
    """A run.json written before format 7 (no ``override`` in its shield settings) trained behind
    the closest-admissible override: read_run says so, so sreach-evaluate rebuilds that shield;
    a current run's own setting is kept."""
    import json

    (tmp_path / "run.json").write_text(json.dumps({"format": 6, "shield": {"method": "chance-open", "alpha": 0.8}}))
    assert read_run(str(tmp_path))["shield"] == {"method": "chance-open", "alpha": 0.8, "override": "closest"}
    (tmp_path / "run.json").write_text(json.dumps({"format": 7, "shield": {"method": "chance-open", "override": "keep-slack"}}))
    assert read_run(str(tmp_path))["shield"]["override"] == "keep-slack"
    (tmp_path / "run.json").write_text(json.dumps({"format": 6, "shield": None}))
    assert read_run(str(tmp_path))["shield"] is None
