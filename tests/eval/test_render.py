"""stmerge_eval.sim.render: shapes, dtype, resolution checks, and pixels that change where an object moved."""

import jax
import numpy as np
import pytest

from stmerge_eval.sim import render, scenes
from stmerge_eval.sim.env import Env


@pytest.fixture(scope="module")
def env():
    return Env(scenes.get_task("libero_object", "pick_up_the_milk_and_place_it_in_the_basket"))


def test_frames_shape_dtype_and_content(env):
    qpos, mpos, mquat = (np.asarray(a)[None] for a in env.initial_positions(jax.random.key(0)))
    with render.Renderer(env.mj_model, 96) as r:
        frames = r.render(np.repeat(qpos, 2, 0), np.repeat(mpos, 2, 0), np.repeat(mquat, 2, 0))
        assert set(frames) == set(render.CAMERAS)
        for img in frames.values():
            assert img.shape == (2, 96, 96, 3) and img.dtype == np.uint8 and img.std() > 5
        np.testing.assert_array_equal(frames["agentview"][0], frames["agentview"][1])  # deterministic
        # Move the milk carton 12 cm along y: the agent view changes, and only in a region of the image.
        moved = qpos.copy()
        a = env.qadr["milk_1"]
        moved[0, a + 1] += 0.12
        after = r.render(moved, mpos, mquat)["agentview"][0]
    changed = np.abs(after.astype(int) - frames["agentview"][0].astype(int)).sum(-1) > 30
    assert 20 < changed.sum() < 0.2 * changed.size
    rows, cols = np.nonzero(changed)
    assert np.ptp(rows) < 60 and np.ptp(cols) < 70  # one local region, not a global shift


def test_bodies_say_which_body_each_pixel_shows(env):
    qpos, mpos, mquat = (np.asarray(a)[None] for a in env.initial_positions(jax.random.key(0)))
    m = env.mj_model
    with render.Renderer(m, 96, cameras=("agentview",)) as r:
        rgb = r.render(qpos, mpos, mquat)["agentview"][0]
        bodies = r.bodies(qpos, mpos, mquat)["agentview"][0]
        again = r.render(qpos, mpos, mquat)["agentview"][0]
    np.testing.assert_array_equal(rgb, again)  # segmentation is switched off again after
    assert bodies.shape == (96, 96) and bodies.dtype == np.int32 and bodies.min() >= -1 and bodies.max() < m.nbody
    milk = bodies == m.body("milk_1").id
    assert 10 < milk.sum() < 0.1 * milk.size
    # the carton's pixels are the carton's colour: white, brighter than the table around it
    assert rgb[milk].mean() > rgb[bodies == 0].mean()


def test_bad_requests(env):
    for res in (8, 2048, 12.5):
        with pytest.raises(ValueError, match=r"resolution must be an integer number of pixels in \[16, 1024\]"):
            render.Renderer(env.mj_model, res)
    with pytest.raises(ValueError, match="unknown cameras"):
        render.Renderer(env.mj_model, 32, ("frontview",))
    with render.Renderer(env.mj_model, 32) as r, pytest.raises(ValueError, match="expected qpos"):
        r.render(np.zeros((1, 3)), np.zeros((1, env.mj_model.nmocap, 3)), np.zeros((1, env.mj_model.nmocap, 4)))
