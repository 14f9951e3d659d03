"""stmerge_eval.sim.scenes / stmerge_eval.sim.env / stmerge_eval.sim.predicates: every covered task builds and steps; predicates on
hand-placed states; actions are checked; the openpi observation convention."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest
from mujoco import mjx

from stmerge_eval.sim import bddl, scenes
from stmerge_eval.sim.env import Env, check_actions, openpi_observation


def test_covered_tasks():
    tasks = scenes.covered_tasks()
    by_suite = {s: [t.name for t in tasks if t.suite == s] for s in scenes.COVERED_SUITES}
    for suite in scenes.COVERED_SUITES:  # all 40, the drawers, the knob and the microwave's door included
        assert by_suite[suite] == [t.name for t in bddl.load_suite(suite)]
    articulated = {t.name: scenes.build_scene(t).articulated for t in tasks if scenes.build_scene(t).articulated}
    assert articulated == {"open_the_middle_drawer_of_the_cabinet": (("wooden_cabinet_1", "middle_region"),),
                           "open_the_top_drawer_and_put_the_bowl_inside": (("wooden_cabinet_1", "top_region"),),
                           "turn_on_the_stove": (("flat_stove_1", "button"),),
                           "KITCHEN_SCENE3_turn_on_the_stove_and_put_the_moka_pot_on_it": (("flat_stove_1", "button"),),
                           "KITCHEN_SCENE8_put_both_moka_pots_on_the_stove": (("flat_stove_1", "button"),),
                           "KITCHEN_SCENE4_put_the_black_bowl_in_the_bottom_drawer_of_the_cabinet_and_close_it":
                               (("white_cabinet_1", "bottom_region"),),
                           "KITCHEN_SCENE6_put_the_yellow_and_white_mug_in_the_microwave_and_close_it":
                               (("microwave_1", "door"),)}
    with pytest.raises(scenes.SceneError, match="not covered"):
        scenes.build_scene(bddl.load_suite("libero_90")[0])
    # What is not modelled is refused by name, never simplified: an object without an approximation; a moving part
    # that no fixture has (the wine rack), a drawer other than the top one open at the start with no goal acting on it.
    book = scenes.get_task("libero_10", "STUDY_SCENE1_pick_up_the_book_and_place_it_in_the_back_compartment_of_the_caddy")
    with pytest.raises(scenes.SceneError, match="no approximation for 'yellow_book'"):
        scenes.build_scene(dataclasses.replace(book, objects={**book.objects, "black_book_1": "yellow_book"}))
    middle = scenes.get_task("libero_goal", "open_the_middle_drawer_of_the_cabinet")
    with pytest.raises(scenes.SceneError, match="names a moving part that the scenes do not model"):
        scenes.build_scene(dataclasses.replace(middle, goal=(("Open", "wine_rack_1_top_region"),)))
    with pytest.raises(scenes.SceneError, match="only the top drawer can start open"):
        scenes.build_scene(dataclasses.replace(scenes.get_task("libero_goal", "put_the_bowl_on_the_plate"),
                                               init=middle.init + (("Open", "wooden_cabinet_1_bottom_region"),)))
    with pytest.raises(ValueError, match="unknown or uncovered suite 'libero_100'"):
        scenes.get_task("libero_100", "0")
    with pytest.raises(ValueError, match="no covered task 'open_the_microwave'"):
        scenes.get_task("libero_goal", "open_the_microwave")


@pytest.mark.parametrize("task", scenes.covered_tasks(), ids=lambda t: f"{t.suite}-{t.name[:40]}")
def test_every_scene_builds_places_and_settles(task):
    """The placement sampled inside the BDDL regions, then 2 s of physics (MuJoCo's C engine on
    the same model, to keep this fast): nothing NaN, every object (all are free bodies) still resting where it was
    put, within the 2 mm it is dropped from: nothing starts inside anything."""
    env = Env(task)
    assert env.mj_model.npair > 0 and env.mj_model.ngeom > 10
    qpos, mocap_pos, mocap_quat = (np.asarray(a) for a in env.initial_positions(jax.random.key(3)))
    for p in env.scene.placements:
        if p.kind == "region":
            pos = mocap_pos[env.mocap[p.entity]] if p.entity in env.mocap else qpos[env.qadr[p.entity]:][:3]
            x0, y0, x1, y1 = p.box
            assert x0 - 1e-6 <= pos[0] <= x1 + 1e-6 and y0 - 1e-6 <= pos[1] <= y1 + 1e-6, p
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:], d.mocap_pos[:], d.mocap_quat[:] = qpos, mocap_pos, mocap_quat
    d.ctrl[:] = m.key("home").ctrl
    mujoco.mj_forward(m, d)
    start = {n: d.xpos[env.body[n]].copy() for n in env.scene.dynamic}
    for _ in range(400):
        mujoco.mj_step(m, d)
    assert np.isfinite(d.qpos).all()
    for name, pos in start.items():
        assert np.linalg.norm(d.xpos[env.body[name]] - pos) < 0.004, name


SOLID_CASES = [("libero_spatial", "pick_up_the_black_bowl_from_table_center_and_place_it_on_the_plate",
                ("cookies_1", "plate_1", "wooden_cabinet_1")),
               ("libero_10", "KITCHEN_SCENE6_put_the_yellow_and_white_mug_in_the_microwave_and_close_it",
                ("porcelain_mug_1", "microwave_1"))]


@pytest.mark.parametrize("suite,name,entities", SOLID_CASES)
def test_nothing_passes_through(suite, name, entities):
    """Every object meets everything, the gripper's pads and palm meet every object and fixture (pairs), and the
    closed fingers driven down onto the top of an object or a fixture that the goal does not move stop on it
    (MuJoCo's C engine on the same model): before, all but the moved objects were props the gripper passed through."""
    env = Env(scenes.get_task(suite, name))
    m = env.mj_model
    pairs = {frozenset((m.geom(int(a)).name, m.geom(int(b)).name)) for a, b in zip(m.pair_geom1, m.pair_geom2)}
    colliding = {m.geom(int(g)).name for g in (*m.pair_geom1, *m.pair_geom2)}

    def geoms(entity):
        return [n for n in colliding if n.startswith(f"{entity}/")]
    for entity in (*env.scene.dynamic, *env.scene.props):
        for g in geoms(entity):
            assert all(frozenset((h, g)) in pairs for h in scenes.GRIPPER_GEOMS), g
    for i, a in enumerate(env.scene.dynamic):
        assert frozenset(("surface", geoms(a)[0])) in pairs
        for b in (*env.scene.dynamic[i + 1:], *env.scene.props):
            assert all(frozenset((g, h)) in pairs for g in geoms(a) for h in geoms(b)), (a, b)
    qpos, mocap_pos, mocap_quat = (np.asarray(a) for a in env.initial_positions(jax.random.key(0)))
    for entity in entities:
        d = mujoco.MjData(m)
        d.qpos[:], d.mocap_pos[:], d.mocap_quat[:] = qpos, mocap_pos, mocap_quat
        mujoco.mj_forward(m, d)
        x, y, z = d.xpos[env.body[entity]]
        top = max(d.geom_xpos[m.geom(g).id][2] + m.geom_size[m.geom(g).id][2] for g in geoms(entity)
                  if g.count("/") == 1)  # the entity's own boxes, not a moving part's
        d.qpos[:3] = d.ctrl[:3] = (x, y, top + 0.1)
        d.ctrl[3:6], d.ctrl[6:8] = 0.0, 0.0  # level, fingers closed
        d.ctrl[2] = z - 0.05  # down through it, were it not solid
        for _ in range(300):
            mujoco.mj_step(m, d)
        lowest = min(d.geom_xpos[m.geom(p).id][2] - m.geom_size[m.geom(p).id][2] for p in scenes.GRIPPER_GEOMS[:2])
        assert lowest > top - 0.006, (entity, lowest, top)


@pytest.fixture(scope="module")
def bowl_env():
    return Env(scenes.get_task("libero_spatial", "pick_up_the_black_bowl_from_table_center_and_place_it_on_the_plate"))


SINK = 5e-4  # hand-placed objects overlap their support a little, as resting ones do


@functools.cache
def _physics(env, steps):
    def run(d):
        model = env.model_at(d)
        return jax.lax.fori_loop(0, steps, lambda _, x: mjx.step(model, x), mjx.forward(model, d))
    return jax.jit(run)


def _settled(env, qpos, mocap_pos, mocap_quat, steps=0):
    """The state after `steps` physics steps from hand-placed positions (0: positions only)."""
    data = mjx.make_data(env.model).replace(qpos=qpos, mocap_pos=mocap_pos, mocap_quat=mocap_quat,
                                            ctrl=jnp.asarray(env.mj_model.key("home").ctrl))
    return _physics(env, steps)(data)


def test_on_predicate_on_hand_placed_states(bowl_env):
    env = bowl_env
    qpos, mpos, mquat = env.initial_positions(jax.random.key(0))
    plate = qpos[env.qadr["plate_1"]:][:3]  # a free body too, resting 2 mm above the table at reset
    a = env.qadr["akita_black_bowl_1"]
    top = plate + jnp.array([0, 0, env.scene.height("plate_1") - SINK])
    cases = {"on the plate": (top, True), "2 cm off centre": (top + jnp.array([0.02, 0, 0]), True),
             "4 cm off centre": (top + jnp.array([0.04, 0, 0]), False),
             "held 5 cm above": (top + jnp.array([0, 0, 0.05]), False),
             "on the table beside": (jnp.array([plate[0] + 0.16, plate[1], env.scene.surface_z - SINK]), False)}
    check = jax.jit(env.goal.values)
    for name, (pos, expected) in cases.items():
        data = _settled(env, qpos.at[a:a + 3].set(pos), mpos, mquat)
        assert bool(check(data)[0]) == expected, name
    # And after physics has settled the bowl placed on the plate.
    settled = _settled(env, qpos.at[a:a + 3].set(top + jnp.array([0, 0, 0.003])), mpos, mquat, steps=40)
    assert bool(check(settled)[0])


def test_in_and_region_predicates():
    env = Env(scenes.get_task("libero_object", "pick_up_the_butter_and_place_it_in_the_basket"))
    qpos, mpos, mquat = env.initial_positions(jax.random.key(0))
    basket = qpos[env.qadr["basket_1"]:][:3]
    a = env.qadr["butter_1"]
    floor = scenes.OBJECTS["basket"].wall
    inside = _settled(env, qpos.at[a:a + 3].set(basket + jnp.array([0.02, -0.03, floor - SINK])), mpos, mquat)
    outside = _settled(env, qpos, mpos, mquat)
    assert bool(env.goal.holds(inside)) and not bool(env.goal.holds(outside))

    env = Env(scenes.get_task("libero_goal", "push_the_plate_to_the_front_of_the_stove"))
    qpos, mpos, mquat = env.initial_positions(jax.random.key(0))
    a = env.qadr["plate_1"]
    x0, y0, x1, y1 = env.task.regions["stove_front_region"].ranges[0]
    z = env.scene.surface_z - SINK
    there = _settled(env, qpos.at[a:a + 3].set(jnp.array([(x0 + x1) / 2, (y0 + y1) / 2, z])), mpos, mquat)
    short = _settled(env, qpos.at[a:a + 3].set(jnp.array([(x0 + x1) / 2, y0 - 0.03, z])), mpos, mquat)
    assert bool(env.goal.holds(there)) and not bool(env.goal.holds(short))


def test_moving_parts_hang_from_their_fixture_and_read_as_libero_does():
    """MJX places a drawer from its cabinet's mocap pose as MuJoCo's C engine does (`Env.model_at`); Open / Close /
    Turnon / Turnoff are LIBERO's tests of the joint; what is put into a drawer is In it only while the drawer
    carries it."""
    env = Env(scenes.get_task("libero_goal", "open_the_top_drawer_and_put_the_bowl_inside"))
    qpos, mpos, mquat = env.initial_positions(jax.random.key(1))
    j, a = env.jadr["wooden_cabinet_1/top_region"], env.qadr["akita_black_bowl_1"]
    drawer = env.body["wooden_cabinet_1/top_region"]
    assert float(qpos[j]) == pytest.approx(0.005)  # starts closed: LIBERO's Close holds
    opened = qpos.at[j].set(-0.155)
    m = env.mj_model
    d = mujoco.MjData(m)
    d.qpos[:], d.mocap_pos[:], d.mocap_quat[:] = np.asarray(opened), np.asarray(mpos), np.asarray(mquat)
    mujoco.mj_forward(m, d)
    data = _settled(env, opened, mpos, mquat)
    np.testing.assert_allclose(data.xpos[drawer], d.xpos[drawer], atol=1e-5)
    assert np.linalg.norm(d.xpos[drawer] - d.xpos[env.body["wooden_cabinet_1"]]) == pytest.approx(0.155, abs=1e-4)
    part = env.scene.part("wooden_cabinet_1", "top_region")
    floor = d.xpos[drawer] + d.xmat[drawer].reshape(3, 3) @ np.array(
        [part.centre[0], part.centre[1], part.centre[2] - part.half[2] - SINK])
    check = jax.jit(env.goal.values)
    assert bool(check(_settled(env, opened.at[a:a + 3].set(floor), mpos, mquat))[0])
    # the same place with the drawer shut: nothing carries the bowl there
    assert not bool(check(_settled(env, qpos.at[a:a + 3].set(floor), mpos, mquat))[0])

    drawer_states = env.scene.articulation("wooden_cabinet_1", "top_region")
    assert [bool(drawer_states.holds("Open", q)) for q in (-0.15, -0.14, -0.13)] == [True, False, False]
    assert [bool(drawer_states.holds("Close", q)) for q in (0.005, 0.0, -0.01)] == [True, False, False]
    knob = scenes.FIXTURES["flat_stove"].moving["button"]
    assert [bool(knob.holds("Turnon", q)) for q in (0.9, 0.5, 0.49)] == [True, True, False]
    assert [bool(knob.holds("Turnoff", q)) for q in (-0.003, 0.0)] == [True, False]
    with pytest.raises(ValueError, match="a hinge joint has the states \\('Turnon', 'Turnoff'\\), not 'Open'"):
        knob.holds("Open", 0.0)
    stove = Env(scenes.get_task("libero_goal", "turn_on_the_stove"))
    qpos, mpos, mquat = stove.initial_positions(jax.random.key(1))
    k = stove.jadr["flat_stove_1/button"]
    values = jax.jit(stove.goal.values)
    assert [bool(values(_settled(stove, qpos.at[k].set(q), mpos, mquat))[0]) for q in (-0.003, 0.4, 0.6)] == [
        False, False, True]


def test_actions_checked_and_invalid_ones_not_applied(bowl_env):
    env = bowl_env
    with pytest.raises(ValueError, match=r"actions must have shape \(2, 7\)"):
        check_actions(np.zeros((2, 6)), 2)
    with pytest.raises(ValueError, match=r"non-finite in environments \[1\]"):
        check_actions(np.array([[0.0] * 7, [np.nan] * 7]), 2)
    with pytest.raises(ValueError, match=r"lie in \[-1, 1\]"):
        check_actions(np.full((2, 7), 1.5), 2)
    state = env.reset_seed(0, 2)
    with pytest.raises(ValueError, match=r"actions must have shape \(2, 7\) for 2 environments, got \(2, 6\)"):
        env.step(state, jnp.zeros((2, 6)))
    with pytest.raises(ValueError, match="keys must be"):
        env.reset(jnp.zeros((2, 3), jnp.uint32))
    actions = jnp.array([[1.0, 0, 0, 0, 0, 0, 1], [jnp.nan, 0, 0, 0, 0, 0, 1]])
    after = env.step(state, actions)
    np.testing.assert_allclose(after.target[0, 0], state.target[0, 0] + 0.05, atol=1e-6)
    np.testing.assert_array_equal(after.target[1], state.target[1])  # held, not NaN
    assert np.asarray(after.invalid_actions).tolist() == [0, 1] and np.isfinite(np.asarray(after.data.qpos)).all()
    assert float(after.grip[1]) == float(state.grip[1]) == -1.0
    out_of_range = env.step(after, jnp.array([[0.0] * 7, [0, 0, 2.0, 0, 0, 0, 0]]))
    assert np.asarray(out_of_range.invalid_actions).tolist() == [0, 2]
    # objects start 2 mm up (no contact); a step later each rests on something (an active contact each)
    slots = getattr(after.data, "_impl", after.data).contact.dist.shape[-1]
    most = [np.asarray(s.most_contacts) for s in (state, after, out_of_range)]
    assert (most[0] == 0).all() and (most[1] >= len(env.scene.dynamic)).all() and (most[1] <= most[2]).all()
    assert (most[2] < slots).all() and (np.asarray(out_of_range.crowded_steps) == 0).all()


def test_gripper_follows_the_sign_at_robosuites_rate(bowl_env):
    """As robosuite's Panda gripper: the entry's sign moves the fingers' command 0.25 per step, its size
    does not count, 0 holds; a full stroke takes 8 steps."""
    env, state = bowl_env, bowl_env.reset_seed(0, 2)  # the other tests' batch: the step compiles once
    commands = []
    for grip in ([0.3, 1.0], [0.01, 1.0], [-0.5, 1.0], [0.0, 0.0], [0.0, -1.0]):
        state = env.step(state, jnp.array([[0.0] * 6 + [g] for g in grip]))
        commands.append(np.asarray(state.grip).tolist())
    assert commands == [[-0.75, -0.75], [-0.5, -0.5], [-0.75, -0.25], [-0.75, -0.25], [-0.75, -0.5]]
    for _ in range(8):
        state = env.step(state, jnp.array([[0.0] * 6 + [1.0]] * 2))
    assert np.asarray(state.grip).tolist() == [1.0, 1.0]
    fingers = np.asarray(env.robot_state(state))[:, 6:]
    assert (np.abs(fingers) < 0.01).all()  # closed on nothing


def test_openpi_observation_convention(bowl_env):
    state = bowl_env.reset_seed(0, 2)
    frames = {"agentview": np.zeros((2, 32, 32, 3), np.uint8), "wrist": np.ones((2, 32, 32, 3), np.uint8)}
    requests = openpi_observation(frames, bowl_env.robot_state(state), bowl_env.task.language)
    assert len(requests) == 2 and set(requests[0]) == {"observation/image", "observation/wrist_image",
                                                       "observation/state", "prompt"}
    assert requests[1]["observation/state"].shape == (8,) and requests[1]["observation/state"].dtype == np.float32
    np.testing.assert_allclose(requests[0]["observation/state"][:3], [-0.2, 0.0, 1.25], atol=1e-5)  # home pose
    assert requests[0]["prompt"].startswith("Pick the akita black bowl")
    with pytest.raises(ValueError, match="expected two uint8"):
        openpi_observation({"agentview": frames["agentview"], "wrist": frames["wrist"][:1]}, np.zeros((2, 8)), "x")


def test_docs_list_the_catalogue():
    import pathlib

    from stmerge_eval.report import files as report

    start, end = report.markers("scene_catalogue")
    page = (pathlib.Path(__file__).parents[2] / "docs" / "scenes.md").read_text()
    assert page.split(start)[1].split(end)[0].strip() == scenes.catalogue_markdown().strip()


def test_release_compiled_drops_every_tasks_programs(bowl_env):
    """Loops over tasks call it after each: a task's programs hold ~2000 memory maps, and 30 tasks pass the limit."""
    from stmerge_eval.sim import env as env_module

    bowl_env.step(bowl_env.reset_seed(0, 2), jnp.zeros((2, 7)))
    compiled = (env_module._reset_batch, env_module._step_batch)
    assert all(fn._cache_size() >= 1 for fn in compiled)
    env_module.release_compiled()
    assert all(fn._cache_size() == 0 for fn in compiled + (env_module._rollout,))
