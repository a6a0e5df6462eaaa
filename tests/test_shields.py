"""Shields: soundness (Monte Carlo vs. the reset certificate), outputs in U, no NaN, fast path,
SB3 VecEnvs, pickling. The full >= 2000-episode runs are in ``benchmarks/bench_shields.py``."""

import dataclasses
import pickle

import gymnasium as gym
import numpy as np
import pytest

import sreach_gym  # noqa: F401
from safety_filters import ShieldWrapper
from safety_filters.reach.chance import boole_risk
from safety_filters.shields import ChanceOpenShield, sub_problem

from agents.policies import ADVERSARIAL_POLICIES
from agents.policies import STRESS_POLICIES as POLICIES
from agents.policies import chase_obstacle_policy, random_policy
from soundness import (assert_can_fail, assert_shield_sound, run_shielded, run_unshielded, shield_failures,
                       terminal_ceiling_problem)
from sreach_gym.envs.base import ReachEnv
from safety_filters.shields.step_rows import MIN_BUDGET


def run_episodes(env, policy, episodes, seed):
    rng = np.random.default_rng(seed)
    lo, hi = env.action_space.low.astype(float), env.action_space.high.astype(float)
    viol, certs, steps = 0, [], 0
    for ep in range(episodes):
        _, info = env.reset(seed=seed * 100003 + ep)
        certs.append(info["shield/reset_certificate"])
        done = False
        while not done:
            _, _, term, trunc, info = env.step(policy(env, rng))
            u = info["shield/executed_action"]
            assert np.all(np.isfinite(u)) and np.all(u >= lo) and np.all(u <= hi)
            assert info["shield/plan_risk"] <= info["shield/step_budget"]
            steps += 1
            done = term or trunc
        viol += int(not info["in_tube"])
    return viol, float(np.mean(certs)), steps


# ----------------------------------------------------------------------------- soundness
#: (id, env id, env kwargs, method, policy, episodes, alpha). alpha = 0.5: the larger the
#: budget, the fewer episodes a given power needs (the effect of a 25 % overspend is 0.25 b_0
#: against a standard deviation of about sqrt(b_0 (1 - b_0))). Episodes are sized so that the
#: budget-martingale check catches a 25 % overspend with probability >= 0.9 (asserted per run
#: from its own standard error; measured at seed 7: the power column of the summary, printed
#: on failure). Measured with main's shields (E[Y_tau] vs b_0 = 0.5, violation rate, power):
#:   cwh random 0.49 / 0.44 / 0.99, cwh facet-push 0.51 / 0.40 / 0.99, anesthesia
#:   reach-avoid random 0.53 / 0.49 / 1.00 (episode check power 0.95), chain facet-push
#:   0.52 / 0.41 / 1.00, dubins-8 random 0.55 / 0.48 / 1.00 (episode check 0.87), dubins-8
#:   affine follow-then-push 0.53 / 0.51 / 0.99 (episode check 1.00), chain affine facet-push
#:   0.48 / 0.37 / 1.00.
def _gym(env_id, **kw):
    return lambda: gym.make(env_id, **kw)


def _terminal_ceiling():
    return ReachEnv(terminal_ceiling_problem())


SOUNDNESS = [  # (id, bare env factory, method, policy, episodes)
    ("terminal-ceiling-open-constant", _terminal_ceiling, "chance-open", "constant", 1500),
    ("cwh-open-random", _gym("sreach_gym/CwhRendezvous-v0"), "chance-open", "random", 700),
    ("cwh-open-facet-push", _gym("sreach_gym/CwhRendezvous-v0"), "chance-open", "adversarial", 800),
    ("anesthesia-reach-avoid-open-random", _gym("sreach_gym/Anesthesia-v0", tube="reach-avoid"), "chance-open",
     "random", 500),
    ("chain2-open-facet-push", _gym("sreach_gym/ChainOfIntegrators-v0", dim=2), "chance-open", "adversarial", 700),
    ("dubins8-open-random", _gym("sreach_gym/DubinsTube-v0", horizon=8, max_episode_steps=8), "chance-open",
     "random", 500),
    ("dubins8-affine-follow-then-push", _gym("sreach_gym/DubinsTube-v0", horizon=8, max_episode_steps=8),
     "chance-affine", "follow-then-push", 500),
    ("chain2-affine-facet-push", _gym("sreach_gym/ChainOfIntegrators-v0", dim=2), "chance-affine", "adversarial",
     700),
]
_ALL_POLICIES = {**POLICIES, **ADVERSARIAL_POLICIES}
_FAST_CCP = {"ccp_options": {"iter_max": 10}}  # soundness never depends on the CCP's quality


#: alpha per case (default 0.5): the terminal-ceiling case at 0.8, where a wrong σ moves the
#: risk of a row at its budget (at a row risk of 0.5 the margin is 0 and σ does not matter)
_ALPHA = {"terminal-ceiling-open-constant": 0.8}


def _shielded(make, method, alpha=0.5, **options):
    extra = _FAST_CCP if method == "chance-affine" else {}
    return ShieldWrapper(make(), method=method, alpha=alpha, **extra, **options)


@pytest.mark.shield_soundness
@pytest.mark.parametrize("case", SOUNDNESS, ids=[c[0] for c in SOUNDNESS])
def test_shield_soundness(case):
    """P{episode leaves the tube} <= 1 - certificate, and the budget martingale E[Y_tau] <= b_0
    (tests/soundness.py), for an agent that violates beyond the claim without the shield; the
    run must have power >= 0.9 against a shield overspending its budget by 25 %."""
    name, make, method, policy, E = case
    run = run_shielded(_shielded(make, method, _ALPHA.get(name, 0.5)), _ALL_POLICIES[policy], E, seed=7, label=name)
    assert_shield_sound(run)
    twin = run_unshielded(make(), _ALL_POLICIES[policy], E, seed=7)
    assert_can_fail(twin, E, run.claimed_risk)


#: A robot among three obstacles placed around its start (pymunk, default scene: model = env).
_NEAR_OBSTACLES = {"horizon": 10, "max_episode_steps": 10, "obstacle_starts": [[15, 2], [13, -4], [6, 5]]}


@pytest.mark.shield_soundness
def test_obstacle_shield_soundness():
    """The obstacle shield against an agent that chases the nearest obstacle at full thrust
    (unshielded: every episode touches one). Its budget is a supermartingale (the
    re-linearisation only lowers row risks), so E[Y_tau] <= b_0 holds with slack; measured:
    rate 0.43 vs 0.5, E[Y_tau] 0.55 ± 0.07 at 100 episodes (Y's spread is large here: a
    touching step carries the risk of the remaining rows) — 600 episodes give power >= 0.9."""
    env = ShieldWrapper(gym.make("sreach_gym/StochasticObstacles-v0", **_NEAR_OBSTACLES), alpha=0.5)
    run = run_shielded(env, chase_obstacle_policy, 600, seed=7, label="obstacles-chase")
    assert_shield_sound(run)
    twin = run_unshielded(gym.make("sreach_gym/StochasticObstacles-v0", **_NEAR_OBSTACLES), chase_obstacle_policy,
                          200, seed=7)
    assert_can_fail(twin, 200, run.claimed_risk)


def test_chosen_plans_keep_deterministic_rows_inside_their_margin():
    """The robot of the obstacle env is deterministic (its tube rows have σ = 0): every plan the
    step path executes keeps those rows DETERMINISTIC_MARGIN · (1 + |r_i|) inside (or as far
    inside as the previous plan was) — a plan at margin 0 is violated by pymunk's own
    arithmetic (1e-10..2e-9), the budget then counts a failure to come and hands it out as
    slack (measured before the fix: 92 of 100 chase episodes at N = 60 left the tube, claim 0.2)."""
    env = ShieldWrapper(gym.make("sreach_gym/StochasticObstacles-v0"), alpha=0.8)
    sh = env.shield
    rng = np.random.default_rng(4)
    checked = 0
    env.reset(seed=1001)
    for _ in range(60):  # the compiled step on the rows of real steps, then the shielded step
        rows = sh.step_rows(sh.t, sh.plan)
        c = rows.offset(sh.x)
        u = chase_obstacle_policy(env, rng)
        code, d, R = rows.step(c, np.clip(u, sh.u_lo, sh.u_hi), sh.plan.free, sh.budget, sh.weights,
                               sh._box_scale2, True)
        det = rows.sigma == 0
        need = np.minimum(rows.det_margin, c - rows.A @ sh.plan.free)[det]
        if code == 2:  # a verified projection
            assert np.all((c - rows.A @ d)[det] >= need - 1e-12), (code, np.min((c - rows.A @ d)[det] - need))
            checked += 1
        _, _, term, trunc, _ = env.step(u)
        if term or trunc:
            break
    assert checked >= 5


@pytest.mark.shield_soundness
def test_obstacle_shield_soundness_at_the_full_horizon():
    """The default obstacle env (N = 60) against the chase policy: within the claim (the step
    path once leaked deterministic-row margins here: 0.92 violations against a claim of 0.2).
    80 episodes detect a rate of 0.4 against 0.2 with power > 0.99, not a 25 % overspend — the
    powered obstacle case is the near-obstacle one above."""
    env = ShieldWrapper(gym.make("sreach_gym/StochasticObstacles-v0"), alpha=0.8)
    run = run_shielded(env, chase_obstacle_policy, 80, seed=7, label="obstacles-chase-N60")
    assert not shield_failures(run), run.summary()
    twin = run_unshielded(gym.make("sreach_gym/StochasticObstacles-v0"), chase_obstacle_policy, 40, seed=7)
    assert_can_fail(twin, 40, run.claimed_risk)


class _OverspendingShield(ChanceOpenShield):
    """A broken shield: it reports the certificate 1 - b_0 but gives itself 1.25 b_0."""

    def reset(self, x0, t=0):
        info = super().reset(x0, t)
        self.budget *= 1.25
        return info


class _UncarriedShield(ChanceOpenShield):
    """A broken shield: every step gets the whole reset budget again (slack not carried)."""

    def observe(self, x_next):
        info = super().observe(x_next)
        self.budget = max(self.budget, self.reset_risk)
        info["shield/budget"] = self.budget
        return info


@pytest.mark.parametrize("broken", [_OverspendingShield, _UncarriedShield], ids=["overspend-25pct", "uncarried"])
def test_a_broken_shield_fails_the_soundness_checks(broken):
    """The soundness checks can fail: shields that overspend (1.25 b_0 at reset; the whole
    reset budget at every step) claiming the same certificate fail them, and the same run
    with the real shield passes."""
    env = _shielded(_gym("sreach_gym/ChainOfIntegrators-v0", dim=2), "chance-open")
    good = run_shielded(env, random_policy, 300, seed=3, label="chain2 random")
    assert_shield_sound(good)
    env.shield = broken(env.unwrapped.problem, 0.5)
    bad = run_shielded(env, random_policy, 300, seed=3, label=f"chain2 random, {broken.__name__}")
    assert bad.claimed_risk == pytest.approx(good.claimed_risk)
    assert shield_failures(bad), bad.summary()


def test_own_plan_is_never_changed():
    env = ShieldWrapper(gym.make("sreach_gym/CwhRendezvous-v0"), alpha=0.5)
    sh = env.shield
    n_int = n = 0
    for ep in range(30):
        env.reset(seed=ep)
        done = False
        while not done:
            _, _, term, trunc, info = env.step(sh.plan.first_input())
            n_int += info["shield/intervened"]
            n += 1
            done = term or trunc
    assert n_int == 0 and n > 0


def test_budget_is_exact_risk_and_admissible_proposals_pass():
    env = gym.make("sreach_gym/CwhRendezvous-v0")
    P = env.unwrapped.problem
    sh = ChanceOpenShield(P, 0.5, reset_budget="plan")
    env.reset(seed=1)
    info = sh.reset(env.unwrapped.state)
    assert info["shield/budget"] == pytest.approx(boole_risk(P, env.unwrapped.state, sh.plan.U).total)
    u, inf = sh.filter(sh.plan.first_input())
    assert not inf["shield/intervened"] and inf["shield/status"] == "accepted-plan"
    assert inf["shield/slack"] == 0.0  # the plan's own risk is the whole budget
    env.step(u)
    sh.observe(env.unwrapped.state)
    sub = P.tail_problem(1)
    assert sub is sub_problem(P, 1)  # the deprecated name is the same cached tail
    assert sh.budget == pytest.approx(boole_risk(sub, env.unwrapped.state, sh.plan.U).total)
    # the default budget is 1 - alpha; the unspent part is carried to the next step
    sh2 = ChanceOpenShield(P, 0.5)
    info = sh2.reset(np.array([-0.75, -0.75, 0.0, 0.0]))
    assert info["shield/budget"] == pytest.approx(0.5) and info["shield/reset_certificate"] == pytest.approx(0.5)
    u, inf = sh2.filter(sh2.plan.first_input())
    assert inf["shield/slack"] == pytest.approx(0.5 - inf["shield/plan_risk"])
    x1 = P.system.state_matrix(0) @ sh2.x + P.system.input_matrix(0) @ u
    sh2.observe(x1)
    assert sh2.budget == pytest.approx(inf["shield/slack"] + boole_risk(sub, x1, sh2.plan.U).total)
    # a proposal that is the first input of a plan the LP finds admissible passes unchanged
    u1 = sh.plan.first_input() * 0.999
    code, plan = sh.project(1, sh.x, u1, sh.budget, sh.plan)
    if plan is not None and np.allclose(plan.first_input(), u1) and sh.risk(1, sh.x, sh.clip(plan)) <= sh.budget:
        _, inf = sh.filter(u1)
        assert not inf["shield/intervened"]


def test_nan_and_shape_errors():
    env = ShieldWrapper(gym.make("sreach_gym/CwhRendezvous-v0"))
    env.reset(seed=0)
    with pytest.raises(ValueError):
        env.step(np.array([np.nan, 0.0]))
    with pytest.raises(ValueError):
        env.step(np.zeros(3))
    with pytest.raises(ValueError):
        ShieldWrapper(gym.make("sreach_gym/CwhRendezvous-v0"), alpha=1.5)
    with pytest.raises(ValueError):
        ShieldWrapper(gym.make("sreach_gym/CwhRendezvous-v0"), method="nope")
    with pytest.raises(ValueError):
        ShieldWrapper(gym.make("sreach_gym/CwhRendezvous-v0"), norm="l3")


@pytest.mark.parametrize("norm", ["l2", "l1", "linf"])
def test_norms_project_into_box(norm):
    """Every norm's projection stays in U, verified, and is no farther (in that norm and its
    weights) from the proposal than the fallback's own input — which is admissible."""
    env = ShieldWrapper(gym.make("sreach_gym/CwhRendezvous-v0"), norm=norm, weights=[1.0, 2.0])
    sh = env.shield
    w = np.array([1.0, 2.0])
    dist = {"l1": lambda v: float(np.sum(w * np.abs(v))), "linf": lambda v: float(np.max(w * np.abs(v))),
            "l2": lambda v: float(np.sqrt(np.sum(w * v * v)))}[norm]
    rng = np.random.default_rng(11)
    projected = 0
    for ep in range(20):
        env.reset(seed=ep)
        done = False
        while not done:
            a = random_policy(env, rng)
            r, u_fb = np.clip(a, sh.u_lo, sh.u_hi), sh.plan.first_input()
            _, _, term, trunc, info = env.step(a)
            u = info["shield/executed_action"]
            assert np.all(u >= sh.u_lo) and np.all(u <= sh.u_hi)
            assert info["shield/plan_risk"] <= info["shield/step_budget"]
            assert dist(u - r) <= dist(u_fb - r) + 1e-9, (norm, u, u_fb, r)
            projected += info["shield/status"] in ("projected", "projected-blend")
            done = term or trunc
    assert projected > 10


def test_exact_projection_is_optimal_in_its_weighted_norm():
    """The exact-risk projection is the closest admissible input in its own weighted L2 norm:
    three shields with other weights, run on the same states, budgets and fallbacks, never
    find an admissible input closer in that norm (to 1e-6 of the box), and the weights change
    the answer."""
    weights = ([1.0, 1.0], [1.0, 4.0], [4.0, 1.0])
    # override="closest": every override is the closest admissible input (keep-slack's second
    # projection, to the fallback's risk, has its own tests below)
    env = ShieldWrapper(gym.make("sreach_gym/CwhRendezvous-v0"), weights=weights[0], override="closest")
    P = env.unwrapped.problem
    others = [ChanceOpenShield(P, 0.8, weights=w, override="closest") for w in weights[1:]]
    sh = env.shield
    rng = np.random.default_rng(3)
    differ, checked = 0, 0
    for ep in range(25):
        env.reset(seed=ep)
        done = False
        while not done:
            a = random_policy(env, rng)
            r = np.clip(a, sh.u_lo, sh.u_hi)
            outs = []
            for o in others:  # the same state, plan and budget as the wrapper's shield
                for k in ("t", "x", "plan", "budget", "fb_risk", "reset_risk", "certified"):
                    setattr(o, k, getattr(sh, k))
                outs.append(o.filter(a))
            _, _, term, trunc, info = env.step(a)
            outs.insert(0, (info["shield/executed_action"], info))
            for i, (u_i, inf_i) in enumerate(outs):
                assert inf_i["shield/plan_risk"] <= inf_i["shield/step_budget"]
                w = np.array(weights[i])
                d_i = np.sum(w * (u_i - r) ** 2)
                for u_j, _ in outs:
                    assert d_i <= np.sum(w * (u_j - r) ** 2) + 1e-6 * np.sum(w * (sh.u_hi - sh.u_lo) ** 2)
            differ += not np.allclose(outs[1][0], outs[2][0], atol=1e-6)
            checked += 1
            done = term or trunc
    assert checked > 50 and differ > 10


def test_uncertified_start_is_reported():
    from safety_filters import UncertifiedStartWarning

    env = ShieldWrapper(gym.make("sreach_gym/CwhRendezvous-v0"), method="chance-open", alpha=0.999)
    with pytest.warns(UncertifiedStartWarning, match="not certified"):
        _, info = env.reset(seed=0)
    assert info["shield/certified"] is False and info["shield/status"] == "uncertified"
    assert "shield/uncertified" in info
    _, _, _, _, info = env.step(np.zeros(2))
    assert info["shield/certified"] is False
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error", UncertifiedStartWarning)  # warned once per wrapper
        _, info = env.reset(seed=1)
    assert info["shield/certified"] is False


def test_method_is_chosen_per_env():
    """method=None: chance-open where it certifies alpha from the default starts, else affine."""
    cwh = ShieldWrapper(gym.make("sreach_gym/CwhRendezvous-v0"), alpha=0.8)
    assert cwh.method == "chance-open" and cwh.method_choice["chance-open mean certificate"] >= 0.8
    _, info = cwh.reset(seed=0)
    assert info["shield/method"] == "chance-open"
    strict = ShieldWrapper(gym.make("sreach_gym/CwhRendezvous-v0"), alpha=0.999)
    assert strict.method == "chance-affine"  # open loop reaches ~0.87, feedback ~1.00


def test_pickle_and_dummy_vec_env():
    from stable_baselines3.common.vec_env import DummyVecEnv

    env = ShieldWrapper(gym.make("sreach_gym/CwhRendezvous-v0"))
    env.reset(seed=0)
    env.step(np.zeros(2))
    env2 = pickle.loads(pickle.dumps(env))
    _, _, _, _, info = env2.step(np.zeros(2))
    assert "shield/status" in info
    # a shield pickled mid-episode before it kept its reset certificate steps on with the same one
    state = env.shield.__getstate__()
    del state["reset_certificate"]
    old = object.__new__(type(env.shield))
    old.__setstate__(state)
    assert old.reset_certificate == info["shield/reset_certificate"] == max(0.0, 1.0 - old.reset_risk)
    venv = DummyVecEnv([lambda: ShieldWrapper(gym.make("sreach_gym/CwhRendezvous-v0")) for _ in range(2)])
    venv.seed(0)
    venv.reset()
    for _ in range(12):
        _, _, _, infos = venv.step(np.zeros((2, 2), dtype=np.float32))
        assert all("shield/executed_action" in i for i in infos)


# ----------------------------------------------------------------------------- chance-affine
def test_chance_affine_own_plan_and_budget():
    from safety_filters.shields import ChanceAffineShield
    from sreach_gym.models import AffineController

    env = gym.make("sreach_gym/CwhRendezvous-v0")
    base = env.unwrapped
    sh = ChanceAffineShield(base.problem, 0.8, reset_budget="plan")
    for ep in range(3):
        env.reset(seed=ep)
        info = sh.reset(base.state)
        assert info["shield/certified"]
        M, d = sh.plan.M, sh.plan.d
        assert info["shield/budget"] == pytest.approx(
            boole_risk(base.problem, base.state, AffineController(M, d, 2, 4)).total)
        done = False
        while not done:
            u, inf = sh.filter(sh.plan.first_input())
            assert not inf["shield/intervened"]
            chosen = sh.chosen
            _, _, term, trunc, _ = env.step(u)
            sh.observe(base.state)
            done = term or trunc
            if sh.t < sh.N:
                # the w_t the plan folded into its bias is the env's own draw:
                # d' = d[m:] + M[m:, :p] w_t  (AffinePlan.shift)
                w_env = base.past_disturbances[-1]
                np.testing.assert_allclose(sh.plan.d, chosen.d[2:] + chosen.M[2:, :4] @ w_env, rtol=0, atol=1e-12)


def test_affine_plan_risk_with_shared_sigmas_equals_a_fresh_computation():
    """A plan keeps its gain's σ's (they do not depend on d): the risk of a plan derived by
    with_first / with_bias / clip / shift / pickling equals boole_risk of its controller."""
    from safety_filters.shields.plans import AffinePlan
    from sreach_gym.models import AffineController

    env = gym.make("sreach_gym/CwhRendezvous-v0")
    base = env.unwrapped
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    data = base.problem.compile()
    m, p, N = 2, 4, base.problem.horizon
    M = np.tril(rng.normal(scale=1e-3, size=(m * N, p * N)), k=-1)
    M[:, :] *= np.kron(np.tri(N, k=-1), np.ones((m, p)))  # causal
    plan = AffinePlan(M, rng.uniform(-0.01, 0.01, m * N), m, p)
    x = base.state

    def fresh(pl, dat, xx):
        return boole_risk(dat, xx, AffineController(pl.M, pl.d, m, p)).total

    assert plan.exact_risk(data, x) == pytest.approx(fresh(plan, data, x), rel=1e-12, abs=1e-15)
    derived = [plan.with_first([0.005, -0.005]), plan.with_bias(rng.uniform(-0.01, 0.01, m * N)),
               plan.clip(np.array([-1e-3, -1e-3]), np.array([1e-3, 1e-3])), pickle.loads(pickle.dumps(plan))]
    for q in derived:
        assert q.exact_risk(data, x) == pytest.approx(fresh(q, data, x), rel=1e-12, abs=1e-15)
    assert derived[0]._sigmas is plan._sigmas and derived[3]._sigmas is not plan._sigmas
    # the σ's belong to one time's tail data: the shifted plan and other data recompute them
    x1 = base.problem.system.state_matrix(0) @ x
    nxt = plan.shift(data, x, plan.first_input(), x1)
    d1 = data.tail(1)
    assert nxt.exact_risk(d1, x1) == pytest.approx(fresh(nxt, d1, x1), rel=1e-12, abs=1e-15)


def test_chance_affine_needs_full_rank_F():
    from safety_filters.shields import ChanceAffineShield
    from sreach_gym.models import Gaussian, LinearSystem, Polytope, ReachProblem, TargetTube

    sys_ = LinearSystem(np.eye(2), np.eye(2)[:, :1], input_set=Polytope.box([-1], [1]),
                        disturbance=Gaussian(np.zeros(3), 0.01 * np.eye(3)), F=np.ones((2, 3)))
    tube = TargetTube([Polytope.box([-1, -1], [1, 1])] * 4)
    with pytest.raises(ValueError, match="full column rank"):
        ChanceAffineShield(ReachProblem(sys_, tube), 0.8)


def test_executed_action_callback_sac():
    from stable_baselines3 import SAC
    from stable_baselines3.common.vec_env import DummyVecEnv

    from agents import ExecutedActionCallback

    venv = DummyVecEnv([lambda: ShieldWrapper(gym.make("sreach_gym/CwhRendezvous-v0"))])
    model = SAC("MlpPolicy", venv, learning_starts=1000, seed=0, device="cpu")
    model.learn(total_timesteps=4, callback=ExecutedActionCallback())
    base = venv.envs[0].unwrapped
    applied = base.applied_inputs
    stored = model.replay_buffer.actions[:4, 0]
    assert np.allclose(stored, model.policy.scale_action(applied), atol=1e-6)


# ----------------------------------------------------------------------------- obstacles
def test_obstacle_wrapper_outputs():
    env = ShieldWrapper(gym.make("sreach_gym/StochasticObstacles-v0", horizon=12, max_episode_steps=12),
                        reset_budget="alpha")
    _, info = env.reset(seed=0)
    assert info["shield/method"] == "chance-open-obstacles" and info["shield/certified"]
    rng = np.random.default_rng(0)
    done = False
    while not done:
        _, _, term, trunc, info = env.step(rng.uniform(-2, 2, 2))
        u = info["shield/executed_action"]
        assert np.all(np.abs(u) <= 2.0) and info["shield/plan_risk"] <= info["shield/step_budget"]
        done = term or trunc
    pickle.loads(pickle.dumps(env))


def _make_cwh_shielded():
    return ShieldWrapper(gym.make("sreach_gym/CwhRendezvous-v0"))


def test_subproc_vec_env():
    from stable_baselines3.common.vec_env import SubprocVecEnv

    venv = SubprocVecEnv([_make_cwh_shielded, _make_cwh_shielded], start_method="spawn")
    try:
        venv.seed(0)
        venv.reset()
        for _ in range(6):
            _, _, _, infos = venv.step(np.zeros((2, 2), dtype=np.float32))
            assert all(0.0 <= i["shield/certificate"] <= 1.0 for i in infos)
    finally:
        venv.close()


# ----------------------------------------------------------------------------- reproducibility
def _episode_actions(env, seed, prop_seed):
    rng = np.random.default_rng(prop_seed)
    env.reset(seed=seed)
    out, done = [], False
    while not done:
        _, _, term, trunc, info = env.step(random_policy(env, rng))
        out.append(info["shield/executed_action"])
        done = term or trunc
    return np.array(out)


@pytest.mark.parametrize("env_id,method", [("sreach_gym/CwhRendezvous-v0", "chance-open"),
                                           ("sreach_gym/ChainOfIntegrators-v0", "chance-affine")])
def test_same_seed_same_actions_whatever_ran_before(env_id, method):
    """Issue [J] 8: solver warm starts made two shields with the same seed and proposals
    execute different actions when one had run earlier episodes; a pickled copy diverged."""
    kw = {"ccp_options": {"iter_max": 5}} if method == "chance-affine" else {}
    fresh = ShieldWrapper(gym.make(env_id), method=method, **kw)
    used = ShieldWrapper(gym.make(env_id), method=method, **kw)
    for ep in range(4):  # history: other starts, other proposals
        _episode_actions(used, 1000 + ep, ep)
    a = _episode_actions(fresh, 7, 42)
    b = _episode_actions(used, 7, 42)
    assert np.array_equal(a, b)
    # a pickled copy continues exactly like the original
    rng = np.random.default_rng(5)
    used.reset(seed=3)
    used.step(random_policy(used, rng))
    copy = pickle.loads(pickle.dumps(used))
    for _ in range(3):
        prop = random_policy(used, rng)
        u1 = used.step(prop)[4]["shield/executed_action"]
        u2 = copy.step(prop)[4]["shield/executed_action"]
        assert np.array_equal(u1, u2)


def test_fixed_gain_once_per_problem_and_saved_with_a_fingerprint(tmp_path):
    """[I] 1: the affine gain is synthesised once per problem (any env instance of the same
    problem reuses it), the reset only solves the bias LP, and the gain can be saved/loaded."""
    from safety_filters.shields import ChanceAffineShield

    kw = {"horizon": 8, "max_episode_steps": 8}
    env = ShieldWrapper(gym.make("sreach_gym/DubinsTube-v0", **kw), method="chance-affine",
                        ccp_options={"iter_max": 10})
    sh = env.shield
    M, info = sh.fixed_gain()
    assert M.shape == (8, 16) and info["status"] in ("optimal", "not-converged")
    env2 = ShieldWrapper(gym.make("sreach_gym/DubinsTube-v0", **kw), method="chance-affine",
                         ccp_options={"iter_max": 10})
    assert env2.shield.fixed_gain()[0] is M  # same fingerprint: no second synthesis
    _, inf = env.reset(seed=0)
    assert inf["shield/certified"] and np.array_equal(sh.plan.M, M)
    path = tmp_path / "gain.npz"
    sh.save_gain(path)
    other = ChanceAffineShield(gym.make("sreach_gym/DubinsTube-v0", **kw).unwrapped.problem, 0.8,
                               gain_file=path, gain_state=sh.gain_state, ccp_options={"iter_max": 10})
    assert np.array_equal(other.fixed_gain()[0], M)
    wrong = gym.make("sreach_gym/DubinsTube-v0", horizon=8, max_episode_steps=8, noise_scale=2.0).unwrapped.problem
    with pytest.raises(ValueError, match="another problem"):
        ChanceAffineShield(wrong, 0.8, gain_file=path)


def test_certify_action_one_shot_does_not_touch_the_episode():
    """[K] 3: safe-control-gym style certify_action(state, action) -> (executed input, info)."""
    env = ShieldWrapper(gym.make("sreach_gym/CwhRendezvous-v0"), method="chance-open")
    env.reset(seed=0)
    env.step(np.zeros(2))
    sh = env.shield
    before = (sh.t, sh.x.copy(), sh.plan, sh.budget)
    u, info = sh.certify_action(np.array([-0.75, -0.75, 0.0, 0.0]), np.array([0.1, -0.1]))
    assert np.all(u >= sh.u_lo) and np.all(u <= sh.u_hi)
    assert 0.0 <= info["shield/certificate"] <= 1.0
    assert info["shield/certificate"] == pytest.approx(1.0 - info["shield/plan_risk"])
    assert info["shield/plan_risk"] <= info["shield/step_budget"]
    after = (sh.t, sh.x, sh.plan, sh.budget)
    assert before[0] == after[0] and np.array_equal(before[1], after[1]) and before[2] is after[2]
    assert before[3] == after[3]
    env.step(np.zeros(2))  # the episode goes on
    # the plan's own input at a certified state is executed unchanged
    u2, info2 = sh.certify_action(np.array([-0.75, -0.75, 0.0, 0.0]), np.zeros(2), t=0)
    assert info2["shield/certified"]


def test_plan_blend_keeps_kind_and_fields():
    from safety_filters.shields.obstacles import ObstaclePlan
    from safety_filters.shields.plans import AffinePlan, OpenLoopPlan

    a, b = OpenLoopPlan([0.0, 1.0, 2.0, 3.0], 2), OpenLoopPlan([1.0, 1.0, 0.0, 3.0], 2)
    np.testing.assert_allclose(a.blend(b, 0.25).U, [0.25, 1.0, 1.5, 3.0])
    normals = np.ones((2, 1, 2))
    o = ObstaclePlan([0.0, 0.0, 0.0, 0.0], 2, 0, normals).blend(b, 0.5)
    assert isinstance(o, ObstaclePlan) and o.normals is normals
    M = np.zeros((2, 2))
    M[1, 0] = 0.3
    f = AffinePlan(M, [0.0, 2.0], 1, 1).blend(AffinePlan(M, [4.0, 0.0], 1, 1), 0.5)
    np.testing.assert_allclose(f.d, [2.0, 1.0])
    assert f.M is not None and np.array_equal(f.M, M)
    with pytest.raises(ValueError, match="blend"):
        a.blend(OpenLoopPlan([0.0, 1.0], 2), 0.5)


def test_blend_step_turns_a_failed_lp_plan_into_a_verified_partial_projection():
    """Step 4 of the semantics: the segment from the fallback toward a plan whose exact risk
    exceeds the budget yields a plan of exact risk ≤ b strictly away from the fallback."""
    env = gym.make("sreach_gym/CwhRendezvous-v0")
    # the LP path (the exact-risk projection's candidates verify, so they need no blend)
    sh = ChanceOpenShield(env.unwrapped.problem, 0.8, step_solver="lp")
    env.reset(seed=2)
    sh.reset(env.unwrapped.state)
    t, x, fb = sh.t, sh.x, sh.plan
    far = type(fb)(np.tile(sh.u_hi, sh.N), sh.m, 0)  # full input: far outside the budget
    b = sh.budget
    assert sh.risk(t, x, far) > b >= sh.fb_risk
    plan, risk = sh._blend(t, x, fb, (far, sh.risk(t, x, far)), b, sh.fb_risk)
    assert risk <= b and risk == pytest.approx(sh.risk(t, x, plan))
    theta = np.max(np.abs(plan.U - fb.U)) / np.max(np.abs(far.U - fb.U))
    lo, hi = 0.0, 1.0  # the largest admissible θ by bisection (40 exact risks)
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if sh.risk(t, x, fb.blend(far, mid)) <= b else (lo, mid)
    assert 0.0 < lo and 0.95 * lo <= theta <= lo  # within 5 % of the best point of the segment
    # a segment end that fits with fb's fixed parts is taken whole (θ = 1), whatever risk the
    # candidate was reported with (an obstacle candidate's own rows can differ from fb's)
    near = fb.blend(far, 0.5 * lo)
    plan1, risk1 = sh._blend(t, x, fb, (near, b + 1.0), b, sh.fb_risk)
    np.testing.assert_array_equal(plan1.U, near.U)
    assert risk1 <= b
    # the executed step reports the partial projection
    hits = 0
    for ep in range(20):
        env.reset(seed=ep)
        sh.reset(env.unwrapped.state)
        for _ in range(sh.N):
            u, info = sh.filter(sh.u_hi)
            hits += info["shield/status"] == "projected-blend"
            assert info["shield/plan_risk"] <= info["shield/step_budget"]
            env.step(u)
            sh.observe(env.unwrapped.state)
    assert hits > 0


@pytest.mark.parametrize("env_id,kw,method", [
    ("sreach_gym/CwhRendezvous-v0", {}, "chance-open"),
    ("sreach_gym/DubinsTube-v0", {"horizon": 8, "max_episode_steps": 8}, "chance-affine"),
    ("sreach_gym/StochasticObstacles-v0", {}, None),
], ids=["cwh-open", "dubins8-affine", "obstacles"])
def test_segment_risk_is_the_exact_risk_of_the_blended_plan(env_id, kw, method):
    """The segment search evaluates R_t on interpolated rows (risk_blocks); at every θ that is
    the exact risk of the blended plan, and at θ = 0, 1 the exact risks of the two ends —
    including input rows outside U (counted as failures) and the obstacle rows."""
    env = ShieldWrapper(gym.make(env_id, **kw), alpha=0.8, **({} if method is None else {"method": method}))
    env.reset(seed=3)
    sh = env.shield
    t, x, fb = sh.t, sh.x, sh.plan
    # open-loop plans: every input at twice the box's upper end (input rows violated too)
    far = dataclasses.replace(fb, U=np.tile(2.0 * sh.u_hi, sh.N)) if hasattr(fb, "U") else fb.with_first(sh.u_hi)
    seg = sh._segment(sh.risk_blocks(t, x, fb), sh.risk_blocks(t, x, far))
    for theta in (0.0, 0.3, 0.7, 1.0):
        exact = sh.risk(t, x, fb.blend(far, theta))
        assert seg(theta) == pytest.approx(exact, rel=1e-10, abs=1e-14)
    assert seg(0.0) == pytest.approx(sh.fb_risk, rel=1e-10, abs=1e-14)
    assert seg(1.0) > seg(0.0)


def test_open_loop_risk_equals_boole_risk():
    from safety_filters.reach.chance import open_loop_risk

    P = gym.make("sreach_gym/CwhRendezvous-v0").unwrapped.problem
    rng = np.random.default_rng(0)
    lo, hi = P.compile().input_lower, P.compile().input_upper
    for _ in range(20):
        x0 = rng.uniform(-1.0, 1.0, P.state_dim)
        U = rng.uniform(1.5 * lo, 1.5 * hi)  # some inputs outside U: deterministic input rows count
        assert open_loop_risk(P, x0, U) == pytest.approx(boole_risk(P, x0, U).total, rel=1e-12, abs=1e-15)
    with pytest.raises(ValueError, match="controller"):
        open_loop_risk(P, np.zeros(P.state_dim), np.zeros(3))


def test_every_step_lp_starts_from_a_reference_basis():
    """T_t's Chebyshev centre is too far from the CWH target for any plan at t >= 2; the
    nominal trajectory gives every per-step LP a reference basis (no cold starts)."""
    env = gym.make("sreach_gym/CwhRendezvous-v0")
    sh = ChanceOpenShield(env.unwrapped.problem, 0.8)
    X, U = sh.nominal()
    assert X.shape == (sh.N + 1, env.unwrapped.problem.state_dim) and U.shape == (sh.N * sh.m,)
    assert all(sh.step_lp(t).model.reference is not None for t in range(sh.N))


def test_step_lp_modes_agree_with_their_definitions():
    """fixed_first keeps u_t and is no riskier (in the LP's units) than the reset plan that
    starts with the same input; min_risk is no riskier than fixed_first; project at a huge
    budget returns the proposal itself (distance 0)."""
    env = gym.make("sreach_gym/CwhRendezvous-v0")
    sh = ChanceOpenShield(env.unwrapped.problem, 0.8)
    env.reset(seed=4)
    sh.reset(env.unwrapped.state)
    lp, off = sh.step_lp(0), sh.data(0).GA @ sh.x
    u0 = sh.plan.first_input()
    _, d = lp.fixed_first(off, u0)
    np.testing.assert_allclose(d[: sh.m], u0)
    cons_d, _ = lp.risks(off, d)
    cons_plan, _ = lp.risks(off, sh.plan.U)
    assert cons_d <= cons_plan + 1e-7
    _, d_min = lp.min_risk(off)
    assert lp.risks(off, d_min)[0] <= cons_d + 1e-7
    r = 0.5 * (sh.u_lo + sh.u_hi) + 0.1 * (sh.u_hi - sh.u_lo)
    _, d_proj = lp.project(off, r, 10.0)
    np.testing.assert_allclose(d_proj[: sh.m], r, atol=1e-7)


@pytest.mark.parametrize("env_id,kw,method", [
    ("sreach_gym/CwhRendezvous-v0", {}, "chance-open"),
    ("sreach_gym/DubinsTube-v0", {"horizon": 8, "max_episode_steps": 8}, "chance-affine"),
], ids=["cwh-open", "dubins8-affine"])
def test_step_lp_forms_project_to_the_same_distance(env_id, kw, method):
    """The shields' incremental-form step LPs (the default: half the rows) and the λ form
    admit the same proposals at the same distance and the same least risk — the two are one
    feasible set in (d, δ); only ties may pick different optima."""
    from safety_filters.shields.step_lp import StepLP

    env = ShieldWrapper(gym.make(env_id, **kw), method=method, alpha=0.8)
    env.reset(seed=2)
    sh = env.shield
    t, x = 1, None
    env.step(sh.plan.first_input())
    x = sh.x
    lp = sh.step_lp(t) if method == "chance-open" else sh.step_lp(t, sh.plan.M)
    offset = sh.data(t).GA @ x if method == "chance-open" else sh._offset(t, x)
    assert lp.lp.form == "incremental"
    lam = StepLP(lp.lp.rows, lp.lp.pwa, lp.d_lower, lp.d_upper, sh.m, sh.norm, sh.weights, form="lambda")
    assert lp.lp.n_rows < lam.lp.n_rows
    rng = np.random.default_rng(0)
    fb_d = sh.plan.U if method == "chance-open" else sh.plan.d
    budget = lp.relaxed_budget(offset, sh.budget, fb_d)
    checked = 0
    for _ in range(12):
        r = rng.uniform(sh.u_lo, sh.u_hi)
        (c1, d1), (c2, d2) = lp.project(offset, r, budget), lam.project(offset, r, budget)
        assert (d1 is None) == (d2 is None), (c1, c2)
        if d1 is None:
            continue
        dist = [float(np.max(lp.D @ (d[: sh.m] - r))) for d in (d1, d2)]
        assert dist[0] == pytest.approx(dist[1], abs=1e-7)
        assert lp.risks(offset, d1)[0] <= budget + 1e-7
        checked += 1
    assert checked >= 6
    (_, a), (_, b) = lp.min_risk(offset), lam.min_risk(offset)
    assert lp.risks(offset, a)[0] == pytest.approx(lam.risks(offset, b)[0], abs=1e-7)


# ----------------------------------------------------------------------------- the step solvers
def _captured_steps(env, policy, episodes, seed):
    """(shield state, proposal) of every step of ``episodes`` episodes (the state as the
    wrapper's shield had it before choosing)."""
    sh, rng, out = env.shield, np.random.default_rng(seed), []
    keys = ("t", "x", "plan", "budget", "fb_risk", "reset_risk", "certified")
    for ep in range(episodes):
        env.reset(seed=ep)
        done = False
        while not done:
            a = policy(env, rng)
            out.append(({k: getattr(sh, k) for k in keys}, a))
            _, _, term, trunc, _ = env.step(a)
            done = term or trunc
    return out


@pytest.mark.parametrize("env_id,kw,method", [
    ("sreach_gym/CwhRendezvous-v0", {}, "chance-open"),
    ("sreach_gym/DubinsTube-v0", {"horizon": 8, "max_episode_steps": 8}, "chance-affine"),
], ids=["cwh-open", "dubins8-affine"])
def test_exact_step_solver_agrees_with_highs(env_id, kw, method):
    """On captured step problems of every shield kind the exact-risk solver and the HiGHS LP
    path agree: both verified; a proposal the LP admits unchanged the exact solver admits
    unchanged; the exact solver's input is never farther from the proposal (its admissible
    set is the exact one, the LP's a PWA-conservative part of it; 1e-6 of the box); and where
    both accept, the exact remainder's risk is no larger (it minimises the exact risk, the LP
    its PWA bound) up to the tie-break's 1e-6 of the budget. (Budgets below MIN_BUDGET, where
    both paths only search a segment from the fallback, are not compared; both shields take
    ``override="closest"``, the projection itself.)"""
    extra = _FAST_CCP if method == "chance-affine" else {}
    env = ShieldWrapper(gym.make(env_id, **kw), alpha=0.8, method=method, override="closest", **extra)
    ex = env.shield
    lp = type(ex).from_env(env, alpha=0.8, step_solver="lp", override="closest", **extra)
    scale = float(np.sum((ex.u_hi - ex.u_lo) ** 2))
    n_lp_acc = 0
    for state, a in _captured_steps(env, random_policy, 25, seed=1)[:150]:
        out = {}
        for name, sh in (("exact", ex), ("lp", lp)):
            for k, v in state.items():
                setattr(sh, k, v)
            out[name] = sh.filter(a)
        (u_e, i_e), (u_l, i_l) = out["exact"], out["lp"]
        r = np.clip(a, ex.u_lo, ex.u_hi)
        for inf in (i_e, i_l):
            assert inf["shield/plan_risk"] <= inf["shield/step_budget"]
        if state["budget"] <= MIN_BUDGET:
            continue  # a budget of dust: both take a segment from the fallback, toward other ends
        assert np.sum((u_e - r) ** 2) <= np.sum((u_l - r) ** 2) + 1e-6 * scale
        if not i_l["shield/intervened"]:
            n_lp_acc += 1
            assert not i_e["shield/intervened"], (i_e["shield/status"], i_l["shield/status"])
            assert i_e["shield/plan_risk"] <= i_l["shield/plan_risk"] + 1e-6 * i_e["shield/step_budget"]
    assert n_lp_acc > 5


def test_obstacle_exact_step_agrees_with_highs():
    """The obstacle shield (deterministic tube rows as the interior-point method's linear
    constraints, avoidance rows random): exact and LP steps on the same states and obstacles
    are both verified and the exact input is never farther from the proposal."""
    env = ShieldWrapper(gym.make("sreach_gym/StochasticObstacles-v0", horizon=12, max_episode_steps=12), alpha=0.8,
                        override="closest")
    ex = env.shield
    lp = type(ex).from_env(env, alpha=0.8, step_solver="lp", override="closest")
    rng = np.random.default_rng(2)
    scale = float(np.sum((ex.u_hi - ex.u_lo) ** 2))
    checked = 0
    for ep in range(6):
        env.reset(seed=ep)
        done = False
        while not done:
            a = chase_obstacle_policy(env, rng)
            lp.set_obstacles(env.unwrapped.obstacle_states)
            for k in ("t", "x", "plan", "budget", "fb_risk", "reset_risk", "certified"):
                setattr(lp, k, getattr(ex, k))
            u_l, i_l = lp.filter(a)
            _, _, term, trunc, i_e = env.step(a)
            r = np.clip(a, ex.u_lo, ex.u_hi)
            assert i_l["shield/plan_risk"] <= i_l["shield/step_budget"]
            assert i_e["shield/plan_risk"] <= i_e["shield/step_budget"]
            u_e = i_e["shield/executed_action"]
            assert np.sum((u_e - r) ** 2) <= np.sum((u_l - r) ** 2) + 1e-6 * scale
            checked += 1
            done = term or trunc
    assert checked > 20


# ----------------------------------------------------------------------------- what an override spends
_OVERRIDE_CASES = [
    ("sreach_gym/CwhRendezvous-v0", {}, "chance-open", {}),
    ("sreach_gym/DubinsTube-v0", {"horizon": 8, "max_episode_steps": 8}, "chance-affine", _FAST_CCP),
    ("sreach_gym/StochasticObstacles-v0", {"horizon": 30, "max_episode_steps": 30}, "chance-open", {}),  # (chase: overridden from ~t = 15)
]


@pytest.mark.parametrize("env_id,kw,method,extra", _OVERRIDE_CASES, ids=["cwh-open", "dubins8-affine", "obstacles"])
def test_keep_slack_overrides_what_closest_overrides_and_spends_no_slack(env_id, kw, method, extra):
    """override="keep-slack" (the default) on the same states, budgets and proposals as
    override="closest": a proposal closest admits passes unchanged (the same first solve; the
    second, at the fallback's risk, may even admit one the first's inexact projection did
    not), an override before the last step executes a plan no riskier than the fallback (the
    slack b_t − R_t(φ_t) is carried whole) and never farther from the proposal than the
    fallback's own input; the last step's overrides are the closest admissible input."""
    env = ShieldWrapper(gym.make(env_id, **kw), alpha=0.8, method=method, override="closest", **extra)
    close = env.shield
    keep = type(close).from_env(env, alpha=0.8, **extra)
    assert keep.override == "keep-slack"
    policy = chase_obstacle_policy if "Obstacles" in env_id else random_policy
    scale = float(np.sum((close.u_hi - close.u_lo) ** 2))
    rng = np.random.default_rng(5)
    overrides = kept = 0
    for ep in range(4 if "Obstacles" in env_id else 25):
        env.reset(seed=ep)
        done = False
        while not done:
            a = policy(env, rng)
            if hasattr(keep, "set_obstacles"):
                keep.set_obstacles(env.unwrapped.obstacle_states)
            for k in ("t", "x", "plan", "budget", "fb_risk", "reset_risk", "certified"):
                setattr(keep, k, getattr(close, k))
            t, fb_risk, b = close.t, close.fb_risk, close.budget
            r, u_fb = np.clip(a, close.u_lo, close.u_hi), np.asarray(close.plan.first_input(), float)
            u_k, i_k = keep.filter(a)
            _, _, term, trunc, i_c = env.step(a)
            u_c = i_c["shield/executed_action"]
            assert i_k["shield/plan_risk"] <= i_k["shield/step_budget"] == i_c["shield/step_budget"]
            if not i_c["shield/intervened"]:  # the same first solve: an admissible proposal passes either way
                assert not i_k["shield/intervened"], (i_k["shield/status"], i_c["shield/status"])
            if i_k["shield/intervened"] and b > MIN_BUDGET:
                overrides += 1
                assert float(np.sum((u_k - r) ** 2)) <= float(np.sum((u_fb - r) ** 2)) + 1e-12 * scale
                if t < close.N - 1:
                    assert i_k["shield/plan_risk"] <= fb_risk, (t, i_k["shield/status"])
                    assert i_k["shield/slack"] >= b - fb_risk
                    kept += fb_risk < b - 1e-9
                else:
                    np.testing.assert_allclose(u_k, u_c, atol=1e-9)
            done = term or trunc
    assert overrides > 10 and kept > 5


def test_keep_slack_overrides_fewer_steps_of_a_plan_follower():
    """An open-loop agent following the plan the shield certified at reset, with 10 % noise
    (CWH, 60 episodes): keeping the slack at overrides leaves it for the agent's later
    proposals — fewer steps overridden than with override="closest", the episodes' mean
    distance between proposal and executed input no larger (measured over 300 episodes:
    20 % against 28 %)."""
    rates = {}
    for override in ("closest", "keep-slack"):
        env = ShieldWrapper(gym.make("sreach_gym/CwhRendezvous-v0"), override=override)
        sh = env.shield
        rng = np.random.default_rng(0)
        lo, hi = sh.u_lo, sh.u_hi
        n = over = 0
        dist = []
        for ep in range(60):
            env.reset(seed=1000 + ep)
            plan = np.array(sh.plan.free)
            done = False
            while not done:
                t = env.unwrapped.t
                a = plan[t * sh.m:(t + 1) * sh.m] + rng.normal(0.0, 0.1 * 0.5 * (hi - lo))
                _, _, term, trunc, info = env.step(a)
                n += 1
                over += bool(info["shield/intervened"])
                dist.append(np.linalg.norm(np.clip(a, lo, hi) - info["shield/executed_action"]))
                done = term or trunc
        rates[override] = (over / n, float(np.mean(dist)))
    assert rates["keep-slack"][0] <= 0.85 * rates["closest"][0], rates
    assert rates["keep-slack"][1] <= rates["closest"][1], rates


def _random_proposal_and_rows(env, rng):
    """A random proposal at the shield's current step, with that step's compiled rows, their
    offset c at x_t, the fallback's free part and the proposal clipped to U."""
    sh = env.shield
    a = random_policy(env, rng)
    rows = sh.step_rows(sh.t, sh.plan)
    return a, rows, rows.offset(sh.x), np.array(sh.plan.free), np.clip(a, sh.u_lo, sh.u_hi)


@pytest.mark.parametrize("env_id,kw,method,extra", _OVERRIDE_CASES[:2], ids=["cwh-open", "dubins8-affine"])
def test_least_risk_bound_is_a_lower_bound_that_proves_overrides(env_id, kw, method, extra):
    """StepRows.least_risk_bound (the keep-slack override's proof that a proposal is not
    admissible) is below the exact risk of every plan with that first input — 200 remainders
    drawn in the window's box (around the fallback where the box is unbounded) and the least
    risk min_risk finds (on the affine rows too, whose biases are unbounded: min_risk used to
    divide by zero there) — and proves a good part of the overrides of random proposals (an
    always-zero bound would prove none)."""
    env = ShieldWrapper(gym.make(env_id, **kw), alpha=0.8, method=method, **extra)
    sh = env.shield
    rng = np.random.default_rng(9)
    checked = proved = overridden = 0
    for ep in range(12):
        env.reset(seed=ep)
        done = False
        while not done:
            a, rows, c, d_fb, u = _random_proposal_and_rows(env, rng)
            m, k = sh.m, rows.window
            lb = rows.least_risk_bound(c, u, d_fb)
            lo, hi = rows.lo[m:k], rows.hi[m:k]
            finite = np.isfinite(lo) & np.isfinite(hi)
            centre = np.where(finite, 0.5 * (np.where(finite, lo, 0.0) + np.where(finite, hi, 0.0)), d_fb[m:k])
            half = np.where(finite, 0.5 * (np.where(finite, hi, 0.0) - np.where(finite, lo, 0.0)), 1.0 + np.abs(d_fb[m:k]))
            for _ in range(200):
                d = d_fb.copy()
                d[:m] = u
                d[m:k] = np.clip(centre + half * rng.uniform(-1.0, 1.0, k - m), lo, hi)
                assert lb <= rows.risk(c, d) + 1e-12
            d0 = d_fb.copy()
            d0[:m] = u
            assert lb <= rows.min_risk(c, d0, n_fixed=m)[1] + 1e-12  # (affine rows: unbounded biases too)
            checked += 1
            b = sh.budget
            _, _, term, trunc, info = env.step(a)
            if info["shield/intervened"] and sh.t < sh.N:
                overridden += 1
                proved += lb > b
            done = term or trunc
    assert checked > 50 and overridden > 20 and proved >= 0.3 * overridden, (proved, overridden)


@pytest.mark.parametrize("env_id,override", [("sreach_gym/CwhRendezvous-v0", "keep-slack"),
                                              ("sreach_gym/CwhRendezvous-v0", "closest"),
                                              ("sreach_gym/ChainOfIntegrators-v0", "keep-slack")])
def test_one_call_decision_makes_the_composed_paths_decisions(env_id, override):
    """Shield._decide (after StepRows.accept's code 2: the keep-slack bound and solve or the
    projection within b_t, the keep-slack solve and choice — StepRows.decide, one compiled call)
    decides every step exactly as the composed path (StepRows.least_risk_bound, step and the
    Python choices between them): bit-identical executed inputs, statuses, solvers, risks, budgets,
    interventions and plans on proposals that follow the plan, stay near it, leave the box or
    need a solve — with every outcome of the call seen (accepted after a solve, projected, the
    fallback kept)."""
    from safety_filters.shields import step_rows

    seen = {}
    orig = step_rows.StepRows.decide

    def counted(self, *args):
        out = orig(self, *args)
        seen[int(out[0])] = seen.get(int(out[0]), 0) + 1
        return out

    def run(one_call):
        env = ShieldWrapper(gym.make(env_id), override=override)
        sh = env.shield
        sh._decides = sh._decides and one_call
        lo, hi = env.action_space.low.astype(float), env.action_space.high.astype(float)
        rng = np.random.default_rng(7)
        rec = []
        for ep in range(100):
            env.reset(seed=ep)
            done = False
            while not done:
                k = int(rng.integers(4))
                first = np.asarray(sh.plan.first_input(), float)
                a = {0: first, 1: first + rng.normal(0.0, 0.05 * (hi - lo)), 2: rng.uniform(1.3 * lo, 1.3 * hi),
                     3: rng.uniform(lo, hi)}[k]
                _, _, term, trunc, info = env.step(a.astype(np.float32 if k % 2 else np.float64))
                done = term or trunc
                rec.append((info["shield/executed_action"].tobytes(), str(info["shield/status"]),
                            info["shield/solver"], info["shield/plan_risk"], info["shield/step_budget"],
                            info["shield/budget"], bool(info["shield/intervened"]), sh.plan.free.tobytes()))
        return rec

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(step_rows.StepRows, "decide", counted)
        on = run(True)
    off = run(False)
    assert len(on) == len(off) and on == off
    assert seen.get(5, 0) > 0 and seen.get(6, 0) > 0, seen
    if env_id.startswith("sreach_gym/Cwh") and override == "keep-slack":
        assert seen.get(7, 0) > 0, seen
    sh = ShieldWrapper(gym.make(env_id)).shield
    windowed = step_rows.StepRows.open_loop(sh.data(0), window=sh.m)
    with pytest.raises(ValueError, match="window"):
        windowed.decide(np.zeros(windowed.rhs.size), np.zeros(sh.m + windowed.n_d + 1), np.zeros(windowed.n_d), 0.1,
                        0.05, True, sh.weights, 1.0, 1e-9)


def test_one_call_decision_hands_back_a_solve_whose_risk_is_nan():
    """A projection whose exact risk is NaN (an offset with a NaN entry here; on CWH's affine
    shield the interior point itself returned one in 1 of 2000 random steps) fails the budget
    check inside StepRows.decide as it does in StepRows.step: code 9 (the Python path, which
    verifies and searches the segment), never an accepted or projected plan."""
    env = ShieldWrapper(gym.make("sreach_gym/CwhRendezvous-v0"))
    env.reset(seed=0)
    sh = env.shield
    rows = sh.step_rows(0)
    c = rows.offset(sh.x)
    c[0] = np.nan
    u = env.action_space.high.astype(float)
    code, cand = rows.accept(c, u, sh.plan.free, sh.budget, sh.match_tol)
    assert code == 2
    for keep in (False, True):
        got = rows.decide(c, cand, sh.plan.free, sh.budget, sh.fb_risk, keep, sh.weights, sh._box_scale2, sh.match_tol)
        assert got[0] == 9, got


def test_override_option_is_checked():
    with pytest.raises(ValueError, match="override"):
        ShieldWrapper(gym.make("sreach_gym/CwhRendezvous-v0"), override="spend")


def test_exact_solver_failure_falls_back_to_highs(monkeypatch):
    """When the exact step solver raises, the step takes the HiGHS LP path (every candidate
    still verified) instead of failing or trusting anything unverified."""
    from safety_filters.shields import step_rows

    def broken(self, *args, **kwargs):
        raise FloatingPointError("injected solver failure")

    env = ShieldWrapper(gym.make("sreach_gym/CwhRendezvous-v0"))
    monkeypatch.setattr(step_rows.StepRows, "step", broken)
    monkeypatch.setattr(step_rows.StepRows, "decide", broken)  # (the whole decision's one-call path)
    rng = np.random.default_rng(0)
    solvers = set()
    for ep in range(5):
        env.reset(seed=ep)
        done = False
        while not done:
            _, _, term, trunc, info = env.step(random_policy(env, rng))
            assert info["shield/plan_risk"] <= info["shield/step_budget"]
            solvers.add(info["shield/solver"])
            done = term or trunc
    assert not any(s.startswith("exact:") for s in solvers) and any("optimal" in s.lower() for s in solvers), solvers


def test_fixed_gain_disk_cache(tmp_path, monkeypatch):
    """The fixed affine gain is kept on disk (plain arrays, keyed by problem, options and
    version): a new process-less lookup loads it bit for bit; a corrupt or foreign file is
    ignored with a warning and the gain synthesised again; gain_file= still wins."""
    from safety_filters.shields import chance_affine as ca

    monkeypatch.setenv("SREACH_GYM_CACHE_DIR", str(tmp_path))
    kw = {"horizon": 6, "max_episode_steps": 6}

    def shield(**extra):
        ca._GAINS.clear()
        return ShieldWrapper(gym.make("sreach_gym/DubinsTube-v0", **kw), method="chance-affine",
                             ccp_options={"iter_max": 5}, **extra).shield

    M1, info1 = shield().fixed_gain()
    files = list(tmp_path.glob("*.npz"))
    assert len(files) == 1 and info1["status"] != "cached"
    M2, info2 = shield().fixed_gain()
    assert info2["status"] == "cached" and np.array_equal(M1, M2)
    files[0].write_bytes(b"not an npz")
    with pytest.warns(ca.GainCacheWarning, match="ignoring"):
        M3, info3 = shield().fixed_gain()
    assert info3["status"] != "cached" and np.array_equal(M1, M3)
    # a file with another identity at the same name (a planted or stale file) is refused too
    np.savez(files[0], M=M1 + 1.0, identity=np.array(["other", "problem", "x", "0"]), bound=0.5, seconds=0.0,
             gain_state=np.zeros(3))
    with pytest.warns(ca.GainCacheWarning, match="another problem"):
        M4, _ = shield().fixed_gain()
    assert np.array_equal(M1, M4)
    off = shield(gain_cache=False)
    assert off._cache_path() is None


def test_unknown_shield_option_names_the_valid_ones():
    """The options rule of sreach_point for shields too: a misspelt option is a TypeError that
    names it, the close match and every valid option (Python's own error names none)."""
    with pytest.raises(TypeError, match=r"reset_budjet.*did you mean 'reset_budget'.*step_solver"):
        ShieldWrapper(gym.make("sreach_gym/CwhRendezvous-v0"), reset_budjet="plan")
    with pytest.raises(TypeError, match="max_input_viol_prob"):  # affine-only option on chance-open
        ShieldWrapper(gym.make("sreach_gym/CwhRendezvous-v0"), method="chance-open", max_input_viol_prob=0.1)
    sh = ShieldWrapper(gym.make("sreach_gym/CwhRendezvous-v0"), reset_plan="chance-open").shield
    assert sh.reset_plan == "chance-open"
    with pytest.raises(ValueError, match="reset_plan"):
        ShieldWrapper(gym.make("sreach_gym/CwhRendezvous-v0"), reset_plan="lp")


def test_reset_plan_chance_open_is_sreach_points_plan():
    """reset_plan="chance-open": the episode's first plan is the open-loop controller
    sreach_point(problem, x0, "chance-open") returns (same PWA accuracy), and the reset
    certificate is that plan's exact Boole bound, ≥ α; the default plan is at least as safe."""
    from safety_filters.reach import sreach_point

    env = ShieldWrapper(gym.make("sreach_gym/CwhRendezvous-v0"), reset_plan="chance-open")
    obs, info = env.reset(seed=3)
    sh = env.shield
    x0 = np.asarray(sh.x, dtype=float)
    res = sreach_point(sh.problem, x0, "chance-open", pwa_accuracy=sh.pwa_accuracy)
    assert res.success
    from safety_filters.shields.plans import OpenLoopPlan

    expected = sh.clip(OpenLoopPlan(res.controller.d, sh.m, 0)).U
    np.testing.assert_allclose(sh.plan.U, expected, atol=1e-9)
    lp_risk = sh.risk(0, x0, sh.plan)
    assert 1.0 - lp_risk >= sh.alpha
    default = ShieldWrapper(gym.make("sreach_gym/CwhRendezvous-v0")).shield
    default.reset(x0)
    assert default.risk(0, x0, default.plan) <= lp_risk + 1e-9


# ----------------------------------------------------------------------------- the compiled step path
@pytest.mark.parametrize("env_id,kw,method", [
    ("sreach_gym/CwhRendezvous-v0", {}, "chance-open"),
    ("sreach_gym/CwhRendezvous-v0", {}, "chance-affine"),
    ("sreach_gym/DubinsTube-v0", {"horizon": 8, "max_episode_steps": 8}, "chance-affine"),
])
def test_step_path_makes_the_general_paths_decisions(env_id, kw, method):
    """The step path (Shield.filter's no-solve candidates and the open-loop observe, one
    compiled call each: StepRows.accept / StepRows.observe) is the general path made cheaper, not
    another rule: the same proposals give bit-identical executed inputs, statuses, risks and
    budgets with the step path switched off — on proposals that follow the plan, stay near it
    (direct accepts), leave the box, or need a solve."""
    def run(step_path):
        env = ShieldWrapper(gym.make(env_id, **kw), method=method)
        sh = env.shield
        sh._step_path = sh._step_path and step_path
        lo, hi = env.action_space.low.astype(float), env.action_space.high.astype(float)
        rng = np.random.default_rng(5)
        rec, fast = [], 0
        for ep in range(6):
            env.reset(seed=ep)
            done = False
            while not done:
                k = rng.integers(4)
                first = np.asarray(sh.plan.first_input(), float)
                a = {0: first, 1: first + rng.normal(0.0, 0.01 * (hi - lo)), 2: rng.uniform(1.3 * lo, 1.3 * hi),
                     3: rng.uniform(lo, hi)}[int(k)]
                a = a.astype(np.float32 if k % 2 else np.float64)
                _, _, term, trunc, info = env.step(a)
                done = term or trunc
                fast += info["shield/status"] in ("accepted-plan", "accepted") and info["shield/solver"] in ("", "exact")
                rec.append((info["shield/executed_action"].tolist(), str(info["shield/status"]),
                            info["shield/plan_risk"], info["shield/step_budget"], info["shield/budget"],
                            bool(info["shield/intervened"]), info["shield/proposed_action"].tolist()))
        return rec, fast

    on, fast_on = run(True)
    off, _ = run(False)
    assert fast_on > 0 and len(on) == len(off)
    for a, b in zip(on, off):
        assert a == b


@pytest.mark.parametrize("method", ["chance-open", "chance-affine", "obstacle"])
def test_step_rows_box_is_the_shields_input_box(method):
    """StepRows.accept clips a proposal to the box of d's first m entries: that box must be the
    shield's input box U (the general path clips to U) for every shield kind."""
    env_id = "sreach_gym/StochasticObstacles-v0" if method == "obstacle" else "sreach_gym/CwhRendezvous-v0"
    env = ShieldWrapper(gym.make(env_id), **({} if method == "obstacle" else {"method": method}))
    env.reset(seed=0)
    sh = env.shield
    rows = sh.step_rows(sh.t, sh.plan)
    assert rows is not None
    assert np.array_equal(rows.lo[: sh.m], sh.u_lo) and np.array_equal(rows.hi[: sh.m], sh.u_hi)


def test_step_path_refuses_bad_input_like_the_general_path():
    """Non-finite or mis-sized proposals and states are refused with the general path's errors
    (the step path hands them over; a (1, m) proposal is reshaped as before)."""
    env = ShieldWrapper(gym.make("sreach_gym/CwhRendezvous-v0"))
    env.reset(seed=0)
    sh = env.shield
    for bad, err in [(np.array([np.nan, 0.0], np.float32), "finite"), (np.array([0.0, np.inf]), "finite"),
                     (np.zeros(3), "2 number"), (np.zeros(1, np.float32), "2 number")]:
        with pytest.raises(ValueError, match=err):
            sh.filter(bad)
    u, info = sh.filter(np.asarray(sh.plan.first_input(), float).reshape(1, 2))
    assert info["shield/status"] == "accepted-plan"
    with pytest.raises(ValueError, match="x"):
        sh.observe(np.full(sh.problem.state_dim, np.nan))
    with pytest.raises(ValueError, match="x"):
        sh.observe(np.zeros(sh.problem.state_dim + 1))
    info = sh.observe(np.asarray(env.unwrapped.state, float))  # the shield is still usable
    assert sh.t == 1 and np.isfinite(info["shield/budget"])


def test_window_projection_screens_the_rows_numpy_would():
    """exact.project_window (the windowed projection with its row screening in the kernel) gives
    bit for bit what the screening in numpy and exact.project on the kept rows give: the same
    kept rows, the same iterates (Dubins N = 50: a window of 10 of 50 inputs, most rows screened)."""
    from safety_filters.shields import exact
    from safety_filters.shields.step_rows import RISK_TIE_BREAK, SCREEN_SIGMAS, SOLVER_ITERATIONS

    env = ShieldWrapper(gym.make("sreach_gym/DubinsTube-v0"))
    sh = env.shield
    rng = np.random.default_rng(3)
    lo, hi = env.action_space.low.astype(float), env.action_space.high.astype(float)
    env.reset(seed=0)
    screened = 0
    for _ in range(12):
        rows = sh.step_rows(sh.t, sh.plan)
        assert rows.window < rows.n_d
        c, d0, u = rows.offset(sh.x), np.array(sh.plan.free), rng.uniform(lo, hi)
        eps = RISK_TIE_BREAK * sh._box_scale2
        for b in (0.5 * sh.budget, sh.budget):
            cw = rows._window(c, d0)
            worst = cw - rows._gain
            keep = np.where(rows._pos, (worst < SCREEN_SIGMAS * rows.sigma) | (rows.model != 0), worst < rows.det_margin)
            screened += int((~keep).sum())
            st1, dw, R1, it1 = exact.project(
                np.ascontiguousarray(rows.A_w[keep]), cw[keep], rows.sigma[keep], rows.tol[keep], rows.lo_w, rows.hi_w,
                sh.m, sh.weights, u, b, d0[: rows.window].copy(), eps, 1e-8 * sh._box_scale2, SOLVER_ITERATIONS,
                rows.model, rows.det_margin[keep])
            st2, d2, R2, it2 = exact.project_window(
                rows.A_w, cw, rows.sigma, rows.tol, rows.lo_w, rows.hi_w, sh.m, sh.weights, u, b, d0.copy(), eps,
                1e-8 * sh._box_scale2, SOLVER_ITERATIONS, rows.model, rows.det_margin, rows._gain, rows._pos,
                SCREEN_SIGMAS)
            assert (st1, R1, it1) == (st2, R2, it2)
            assert np.array_equal(np.concatenate([dw, d0[rows.window:]]), d2)
        env.step(rng.uniform(lo, hi))
    assert screened > 0  # the screening was exercised


def test_obstacle_kernels_are_numpys_formulas_bit_for_bit():
    """The obstacle shield's compiled avoidance rows (exact.avoidance_rows for the two
    linearisations of _best_normals, exact.avoidance_arrays for the step rows) equal the numpy
    formulas they replaced, bit for bit, along a shielded chase episode."""
    from safety_filters.reach.chance import gaussian_tail
    from safety_filters.shields import exact

    env = ShieldWrapper(gym.make("sreach_gym/StochasticObstacles-v0"))
    sh = env.shield
    env.reset(seed=2)
    rng = np.random.default_rng(0)
    for _ in range(8):
        t, x, plan = sh.t, sh.x, sh.plan
        data = sh.data(t)
        n, K, m = data.n, data.N, sh.m
        means, covs = sh._predictions(t)
        pr, Sr = sh._robot(t, x, plan.U)
        normals = plan.normals
        # _best_normals: the given normals or the ones re-linearised about U, per row
        diff = pr[:, None, :] - means
        nrm = np.linalg.norm(diff, axis=2, keepdims=True)
        n_new = np.where(nrm > 1e-12, diff / np.maximum(nrm, 1e-300), np.array([1.0, 0.0]))
        S = covs + Sr[:, None]
        p, mgs, sgs = [], [], []
        for nv in (normals, n_new):
            n0, n1 = nv[..., 0], nv[..., 1]
            mg = n0 * diff[..., 0] + n1 * diff[..., 1] - sh.sep[None, :]
            sg = np.sqrt(np.maximum(n0 * n0 * S[..., 0, 0] + 2.0 * n0 * n1 * S[..., 0, 1] + n1 * n1 * S[..., 1, 1], 0.0))
            p.append(gaussian_tail(mg.ravel(), sg.ravel()).reshape(mg.shape))
            mgs.append(mg)
            sgs.append(sg)
        J = sh.J
        kn, kmg, ksg = np.empty((K, J, 2)), np.empty((2, K, J)), np.empty((2, K, J))
        exact.avoidance_rows(np.ascontiguousarray(pr), means, covs, Sr, np.ascontiguousarray(normals), sh.sep,
                             kn, kmg, ksg)
        assert np.array_equal(kn, n_new) and np.array_equal(kmg, np.stack(mgs)) and np.array_equal(ksg, np.stack(sgs))
        better = p[1] < p[0]
        best, risk = sh._best_normals(t, x, plan.U, normals, with_risk=True)
        assert np.array_equal(best, np.where(better[..., None], n_new, normals))
        assert risk == float(np.sum(np.where(better, p[1], p[0])))
        # _avoidance_arrays: the avoidance rows as step rows
        A, X, r, sig = sh._avoidance_arrays(t, normals)
        Hpos = data.H.reshape(K, n, m * K)[:, :2, :]
        Epos = (data.E @ data.mu_W).reshape(K, n)[:, :2]
        assert np.array_equal(A, -np.einsum("kjd,kdc->kjc", normals, Hpos).reshape(K * sh.J, m * K))
        assert np.array_equal(X, -np.einsum("kjd,kdc->kjc", normals, data.Abar.reshape(K, n, n)[:, :2, :])
                              .reshape(K * sh.J, n))
        assert np.array_equal(r, (-sh.sep[None, :] - np.einsum("kjd,kjd->kj", normals, means)
                                  + np.einsum("kjd,kd->kj", normals, Epos)).ravel())
        assert np.array_equal(sig, np.sqrt(np.maximum(np.einsum("kjd,kjde,kje->kj", normals, S, normals), 0.0)).ravel())
        env.step(chase_obstacle_policy(env, rng))


def test_stacked_step_rows_are_the_rows_from_the_stacked_arrays():
    """StepRows.stacked (the obstacle shield's tube rows + a step's avoidance rows, the tube
    part's per-row arrays reused) holds the arrays from_arrays builds from the stacked arrays,
    bit for bit, and refuses rows of the wrong width."""
    from safety_filters.shields.step_rows import StepRows

    env = ShieldWrapper(gym.make("sreach_gym/StochasticObstacles-v0"))
    sh = env.shield
    env.reset(seed=1)
    t, data = sh.t, sh.data(sh.t)
    At, Xt, rt, st = sh._tube_arrays(t)
    Ao, Xo, ro, so = sh._avoidance_arrays(t, sh.plan.normals)
    ref = StepRows.from_arrays(np.vstack([At, Ao]), np.vstack([Xt, Xo]), np.concatenate([rt, ro]),
                               np.concatenate([st, so]), data.input_lower, data.input_upper, sh.m, window=sh.window)
    new = sh._tube_rows(t).stacked(Ao, Xo, ro, so)
    assert ref.window == new.window < ref.n_d and (ref.m, ref.n_d) == (new.m, new.n_d)
    for name in ("A", "X", "rhs", "sigma", "tol", "lo", "hi", "A_w", "A_rest", "lo_w", "hi_w", "_gain", "_pos",
                 "det_margin"):
        assert np.array_equal(getattr(ref, name), getattr(new, name)), name
    assert np.isinf(new._gain).sum() == np.isinf(ref._gain).sum()
    with pytest.raises(ValueError, match="stacked"):
        sh._tube_rows(t).stacked(Ao[:, 1:], Xo, ro, so)
