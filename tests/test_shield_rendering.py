"""The obstacle shield attaches its keep-out polytopes (Alg. 4) to the env when rendering."""

import gymnasium as gym
import numpy as np
import pytest

import sreach_gym  # noqa: F401
from safety_filters import ShieldWrapper


def test_render_attaches_keep_out_sets_only_when_rendering():
    env = ShieldWrapper(gym.make("sreach_gym/StochasticObstacles-v0", render_mode="rgb_array"),
                        method="chance-open", alpha=0.8, keep_out_steps=3)
    env.reset(seed=1)
    env.step(np.zeros(2))
    base = env.unwrapped
    assert base._keep_out == []  # nothing computed on the step path
    img = env.render()
    assert img.shape[2] == 3 and img.dtype == np.uint8
    # 3 obstacles x 3 future steps, each a polygon around the obstacle's predicted mean
    assert len(base._keep_out) == 9
    centres = np.array([P.mean(axis=0) for P in base._keep_out[:3]])
    assert np.all(np.isfinite(centres))
    with pytest.raises(ValueError, match="keep_out_alpha"):
        ShieldWrapper(gym.make("sreach_gym/StochasticObstacles-v0"), keep_out_alpha=0.0)
