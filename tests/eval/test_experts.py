"""stmerge_eval.sim.experts: the scripted experts solve a few seeds of one task per suite (the full success
table over every task comes from `stmerge-bench-experts`, see docs/scenes.md); seeds make
episodes reproducible, whatever their batch companions."""

import dataclasses

import jax
import numpy as np
import pytest

from stmerge_eval.sim import experts, scenes
from stmerge_eval.sim.env import ROT_SCALE, Env

# (suite, task, control steps: the longest of the three episodes here plus a margin)
CASES = [("libero_spatial", "pick_up_the_black_bowl_on_the_cookie_box_and_place_it_on_the_plate", 160),
         ("libero_object", "pick_up_the_bbq_sauce_and_place_it_in_the_basket", 160),
         ("libero_goal", "push_the_plate_to_the_front_of_the_stove", 220),  # first away from the cabinet
         ("libero_goal", "turn_on_the_stove", 160),  # a hinge: the hand turns with the knob
         ("libero_10", "LIVING_ROOM_SCENE1_put_both_the_alphabet_soup_and_the_cream_cheese_box_in_the_basket", 180),
         # into a drawer that starts open, then pushed shut (the opening step is not undone by the closing one)
         ("libero_10", "KITCHEN_SCENE4_put_the_black_bowl_in_the_bottom_drawer_of_the_cabinet_and_close_it", 180),
         ("libero_10", "STUDY_SCENE1_pick_up_the_book_and_place_it_in_the_back_compartment_of_the_caddy", 120),
         # in from the front under the roof, then the door swung shut by its handle
         ("libero_10", "KITCHEN_SCENE6_put_the_yellow_and_white_mug_in_the_microwave_and_close_it", 220)]


@pytest.mark.parametrize("suite,name,steps", CASES)
def test_expert_solves_its_task(suite, name, steps):
    env = Env(scenes.get_task(suite, name))
    keys = jax.random.split(jax.random.key(7), 3)
    final, traj = env.rollout(experts.Expert(env), env.reset_seed(5, 3), keys, steps=steps)
    assert np.asarray(final.success).all(), np.asarray(final.t)
    assert np.isfinite(np.asarray(traj["qpos"])).all() and not np.asarray(final.invalid_actions).any()
    actions = np.asarray(traj["actions"])
    assert np.abs(actions).max() <= 1 and actions.shape == (steps, 3, 7)
    # The labels are the same actions before the noise: equal gripper, position off by about the noise's std.
    labels = np.asarray(traj["labels"])
    assert np.abs(labels).max() <= 1 and labels.shape == actions.shape
    np.testing.assert_array_equal(labels[..., 6], actions[..., 6])
    np.testing.assert_array_equal(actions[..., 3:5], 0)  # the hand stays level: no roll or pitch
    np.testing.assert_array_equal(labels[..., 3:5], 0)
    np.testing.assert_array_equal(actions[..., 5], labels[..., 5])  # no yaw noise
    if "drawer_of_the_cabinet_and_close_it" in name:  # pushed home past LIBERO's Close threshold, from open
        q = np.asarray(traj["qpos"])[:, :, env.jadr["white_cabinet_1/bottom_region"]]
        assert (q[0] < -0.14).all() and (q[-1] > 0).all()
    if "microwave" in name:  # the mug never above the roof: it went in from the front; the door from open to shut
        mug = np.asarray(traj["qpos"])[:, :, env.qadr["white_yellow_mug_1"] + 2]
        assert mug.max() < env.scene.surface_z + 0.168 - 0.09  # under the cavity's ceiling, less its height
        q = np.asarray(traj["qpos"])[:, :, env.jadr["microwave_1/door"]]
        assert (q[0] < -1.3).all() and (q.max(0) > -0.005).all()
    if "book" in name:  # the book (turned by up to a quarter turn at reset) stands along the slot
        book, caddy = (np.asarray(final.data.xquat[:, env.body[n]]) for n in ("black_book_1", "desk_caddy_1"))
        yaw = [2 * np.arctan2(q[:, 3], q[:, 0]) for q in (book, caddy)]
        np.testing.assert_allclose(np.sin(yaw[0] - yaw[1]), 0, atol=0.1)
    if suite in ("libero_spatial", "libero_object"):
        # The smallest turn across the narrower side, none for a round object (bbq sauce), and none after the grasp
        # (the held object turns with the hand): no yaw beyond half the shape's symmetry period.
        period = experts.Expert(env).steps[0].yaw_period
        turned = np.abs(labels[..., 5]).sum(0) * ROT_SCALE
        assert (turned <= (0 if period is None else period / 2) + 1e-5).all(), turned
        assert (period is None) == (suite == "libero_object")
    assert 0.02 < np.std(actions[..., :3] - labels[..., :3]) < 0.1
    # Episodes differ (placement and noise), and an episode does not depend on its batch companions.
    assert not np.allclose(actions[:, 0], actions[:, 1])
    if suite == "libero_spatial":
        order = np.array([2, 0, 1])
        shuffled, traj2 = env.rollout(experts.Expert(env), jax.tree.map(lambda x: x[order], env.reset_seed(5, 3)),
                                      keys[order], steps=160)
        np.testing.assert_allclose(np.asarray(traj2["actions"])[:, 2], actions[:, 1], atol=1e-4)
        assert int(shuffled.t[2]) == int(final.t[1])


def test_expert_keeps_hold_of_the_tallest_object():
    """The wine bottle (26 cm, lifted the highest): at 0.4 kg it crept down through the fingers and the
    expert dropped it in each of these episodes of `stmerge_eval.bench.experts`; taken by its top (the palm is
    solid), its base swung 3.5 cm off the fingers in seed 0's carry, which the expert took for a drop and let go."""
    env = Env(scenes.get_task("libero_goal", "put_the_wine_bottle_on_the_rack"))
    (_, final, _), = experts.run_episodes(env, [0, 1, 3], batch=3)
    assert np.asarray(final.success).all(), np.asarray(final.t)


def test_expert_opens_the_drawer_again_when_it_shuts():
    """A plan done in turn goes back to a step that a later one undid: the drawer shut while the bowl is carried.
    (Getting to the carry needs the drawer pulled open by its handle: the plan moves on only once it is Open.)"""
    env = Env(scenes.get_task("libero_goal", "open_the_top_drawer_and_put_the_bowl_inside"))
    expert = experts.Expert(env)
    reset_keys, keys = experts.episode_keys(env.task.name, [2])
    state = env.reset(reset_keys)
    carry = expert.init(state, keys)
    act = jax.jit(lambda c, s, k: expert(c, s, k))
    for t in range(120):
        carry, actions, _ = act(carry, state, jax.vmap(jax.random.fold_in, (0, None))(keys, t))
        state = env.step(state, actions)
        if int(carry.skill[0]) == 1 and int(carry.phase[0]) >= experts.LIFT:
            break
    assert int(carry.skill[0]) == 1 and int(carry.phase[0]) >= experts.LIFT, (int(carry.skill[0]), int(carry.phase[0]))
    j = env.jadr["wooden_cabinet_1/top_region"]
    assert float(state.data.qpos[0, j]) < -0.14  # pulled open by its handle
    shut = state.replace(data=state.data.replace(qpos=state.data.qpos.at[:, j].set(0.005)))
    carry, _, _ = act(carry, shut, keys)
    assert int(carry.skill[0]) == 0 and int(carry.phase[0]) == experts.GRASP_ABOVE


def test_expert_refuses_a_square_object_in_from_the_side():
    """A part under a roof is entered from its front, and only a round object can be let go of there (the fingers
    across the way in slide out past it); anything else is refused by name."""
    task = scenes.get_task("libero_10", "KITCHEN_SCENE6_put_the_yellow_and_white_mug_in_the_microwave_and_close_it")
    boxed = dataclasses.replace(task, objects={**task.objects, "white_yellow_mug_1": "butter"})
    with pytest.raises(scenes.SceneError, match="only a round object is put in from the side"):
        experts.Expert(Env(boxed))


def test_expert_refuses_two_objects_onto_one_object():
    """Objects that share a target are put side by side only in a part (a basket's inside); onto one plate is refused."""
    task = scenes.get_task("libero_10", "LIVING_ROOM_SCENE5_put_the_white_mug_on_the_left_plate_and_put_the_yellow_and_"
                                        "white_mug_on_the_right_plate")
    both = dataclasses.replace(task, goal=(("On", "porcelain_mug_1", "plate_1"), ("On", "white_yellow_mug_1", "plate_1")))
    with pytest.raises(scenes.SceneError, match="several objects onto plate_1"):
        experts.Expert(Env(both))


def test_segment_box_distance_matches_dense_sampling():
    """The experts' clearance test (what lies near a path): exact x-y distance from a segment to a box, against the
    least distance over 20001 points along the segment; crossing, degenerate (a point) and axis-parallel ones too."""
    rng = np.random.default_rng(0)
    p0, p1 = rng.uniform(-0.3, 0.3, (2, 200, 2))
    p1[:20] = p0[:20]  # points
    p1[20:40, 0] = p0[20:40, 0]  # along y only
    half = rng.uniform(0.01, 0.15, (200, 2))
    got = np.asarray(experts._segment_box_distance(p0, p1, half))
    pts = p0[:, None] + np.linspace(0, 1, 20001)[None, :, None] * (p1 - p0)[:, None]
    want = np.linalg.norm(np.maximum(np.abs(pts) - half[:, None], 0), axis=-1).min(-1)
    np.testing.assert_allclose(got, want, atol=1e-4)
    assert (want == 0).sum() > 20  # some cross their box


def test_an_expert_taking_over_mid_task_goes_on_from_the_states_phase():
    """A fresh machine started where another driver left the hand (`loops.dagger`'s takeover) goes on from the
    state's phase: with the object between closed fingers, from the lift (the fingers stay shut: started afresh
    from its approach it would open them and drop the object); with the open fingers over the grasp point, from the
    descent; from the reset, from the approach as ever. From the held state it still finishes the task."""
    env = Env(scenes.get_task("libero_spatial", "3"))
    expert = experts.Expert(env, noise=0.0)
    keys = jax.random.split(jax.random.key(7), 1)
    act, step = jax.jit(expert.__call__), jax.jit(env.step)
    state = env.reset_seed(5, 1)
    fresh = carry = expert.init(state, keys)
    entered = {}  # phase -> the state at the first step of that phase
    for _ in range(200):
        phase = int(carry.phase[0])
        entered.setdefault(phase, state)
        if experts.CARRY in entered:
            break
        carry, executed, _ = act(carry, state, keys)
        state = step(state, executed)
    for phase, goes_on, down, grip in ((experts.APPROACH, experts.APPROACH, None, -1.0),
                                       (experts.DESCEND, experts.DESCEND, True, -1.0),
                                       (experts.CARRY, experts.LIFT, False, 1.0)):
        started, _, intent = act(fresh, entered[phase], keys)
        assert int(started.phase[0]) == goes_on, phase
        assert float(intent[0, 6]) == grip and down in (None, float(intent[0, 2]) < -0.05), (phase, intent)
    carry, state = fresh, entered[experts.CARRY]
    for _ in range(200):
        carry, executed, _ = act(carry, state, keys)
        state = step(state, executed)
    assert bool(state.success[0])
