"""Issue [J]: no false certificate through any door — the shield/solver seams (each case
fails on the code before the fix and passes after)."""

import warnings

import gymnasium as gym
import numpy as np
import pytest

import sreach_gym  # noqa: F401
from safety_filters import ShieldWrapper
from safety_filters.reach import Status, sreach_point, sreach_set
from sreach_gym.models import problems

CWH = "sreach_gym/CwhRendezvous-v0"


def test_action_wrapper_below_the_shield_is_refused():
    """Case 2: RescaleAction below the shield made the env apply other inputs than certified
    (safety 0.000 against a certificate of 0.866)."""
    with pytest.raises(ValueError, match="RescaleAction.*above the ShieldWrapper"):
        ShieldWrapper(gym.wrappers.RescaleAction(gym.make(CWH), -1.0, 1.0), method="chance-open")
    # above the shield it is fine, and the env applies exactly the shield's input
    env = gym.wrappers.RescaleAction(ShieldWrapper(gym.make(CWH), method="chance-open"), -1.0, 1.0)
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([0.3, -0.2], dtype=np.float32))
    assert np.array_equal(env.unwrapped.applied_inputs[-1], info["shield/executed_action"])


def test_action_changed_behind_the_shield_is_detected():
    """The runtime check: an input other than the shield's reaching the base env raises."""

    class Sneaky(gym.Wrapper):  # not an ActionWrapper: passes the construction check
        def step(self, action):
            return self.env.step(np.asarray(action) * 0.5)

    env = ShieldWrapper(Sneaky(gym.make(CWH)), method="chance-open")
    env.reset(seed=0)
    with pytest.raises(RuntimeError, match="instead of the shield's input"):
        env.step(np.array([0.1, 0.1]))


def test_reset_behind_the_wrapper_is_detected():
    """Case 3: env.unwrapped.reset(options={"x0": ...}) after the wrapper's reset went
    unnoticed (300 of 300 episodes left the tube against an allowed 0.134)."""
    env = ShieldWrapper(gym.make(CWH), method="chance-open")
    env.reset(seed=0)
    env.unwrapped.reset(options={"x0": [-0.9, -1.5, 0.0, 0.0]})
    with pytest.raises(RuntimeError, match="reset or stepped behind the wrapper's back"):
        env.step(np.zeros(2))
    env.reset(seed=1)  # a reset through the wrapper recovers
    env.step(np.zeros(2))


def test_solver_time_limit_returns_a_status():
    """Case 5: HiGHS had no time limit (a badly scaled LP could run forever); every solve now
    has one and reaching it is a status, not a hang."""
    prob = problems.cwh()
    r = sreach_point(prob, [-0.75, -0.75, 0.0, 0.0], "chance-open", pwa_accuracy=1e-6, time_limit=1e-3)
    assert r.status in (Status.TIME_LIMIT, Status.OPTIMAL)
    if r.status == Status.TIME_LIMIT:
        assert r.probability == 0.0 and r.controller is None
    with pytest.raises(ValueError, match="time_limit"):
        sreach_point(prob, [-0.75, -0.75, 0.0, 0.0], "chance-open", time_limit=-1.0)


def test_one_rule_for_alpha_and_options_before_shortcuts():
    """Case 7: alpha = 1 was refused by the shield but accepted by sreach_set; match_tol=nan
    was accepted; options were ignored on the x0-outside-T0 shortcut."""
    for alpha in (1.0, 0.0):
        with pytest.raises(ValueError, match="alpha"):
            ShieldWrapper(gym.make(CWH), alpha=alpha)
        with pytest.raises(ValueError, match="alpha"):
            sreach_set(problems.double_integrator(), alpha, progress=False)
    with pytest.raises(ValueError, match="match_tol"):
        ShieldWrapper(gym.make(CWH), method="chance-open", match_tol=float("nan"))
    outside = [0.5, -0.1, 0.0, 0.0]
    with pytest.raises(ValueError, match="pwa_accuracy"):
        sreach_point(problems.cwh(), outside, "chance-open", pwa_accuracy=float("nan"))
    with pytest.raises(TypeError, match="bogus"):
        sreach_point(problems.cwh(), outside, "chance-open", bogus=1)


def test_complex_and_nan_actions_are_refused():
    env = ShieldWrapper(gym.make(CWH), method="chance-open")
    env.reset(seed=0)
    with pytest.raises(TypeError, match="complex"):
        env.step(np.array([0.1 + 1j, 0.0]))
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan, 0.0]))


def test_an_env_outside_the_model_is_flagged():
    """The obstacle env's contact-rich scene is not the shield's model: the wrapper warns and
    every reset says so; the default scene is model-exact."""
    from safety_filters import ModelMismatchWarning

    with warnings.catch_warnings():
        warnings.simplefilter("error", ModelMismatchWarning)
        exact = ShieldWrapper(gym.make("sreach_gym/StochasticObstacles-v0"), method="chance-open")
    assert exact.env.unwrapped.model_exact and exact.reset(seed=0)[1]["shield/model_exact"] is True
    with pytest.warns(ModelMismatchWarning, match="not about this env"):
        walled = ShieldWrapper(gym.make("sreach_gym/StochasticObstacles-v0", contacts=True), method="chance-open")
    assert walled.reset(seed=0)[1]["shield/model_exact"] is False
