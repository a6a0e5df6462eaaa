"""The obstacle shield draws its keep-out polytopes (Alg. 4) over the env's frame when
rendering, without writing anything into the env."""

import gymnasium as gym
import numpy as np
import pytest

import sreach_gym  # noqa: F401
from safety_filters import ShieldWrapper


def test_render_draws_keep_out_sets_over_the_frame_only_when_rendering():
    env = ShieldWrapper(gym.make("sreach_gym/StochasticObstacles-v0", render_mode="rgb_array"),
                        method="chance-open", alpha=0.8, keep_out_steps=3)
    env.reset(seed=1)
    env.step(np.zeros(2))
    base = env.unwrapped
    plain = base.render()
    img = env.render()
    assert img.shape == plain.shape and img.shape[2] == 3 and img.dtype == np.uint8
    assert not np.array_equal(img, plain)  # the overlay is drawn on top of the frame
    assert base.keep_out_sets == []  # nothing was written into the env
    polys = env.shield.overlays(env, alpha=1e-3, steps=3)
    assert len(polys) == 9  # 3 obstacles x 3 future steps
    centres = np.array([np.asarray(P.vertices()).mean(axis=0) if hasattr(P, "vertices") else np.mean(P, axis=0)
                        for P in polys[:3]])
    assert np.all(np.isfinite(centres))
    with pytest.raises(ValueError, match="keep_out_alpha"):
        ShieldWrapper(gym.make("sreach_gym/StochasticObstacles-v0"), keep_out_alpha=0.0)
