"""Batched, jitted MJX environments of the LIBERO-like scenes (`stmerge_eval.sim.scenes`).

Action (LIBERO's, 7-D in [-1, 1]): delta end-effector position (x 0.05 m per step), delta
rotation about x, y, z (x 0.5 rad per step, applied to the gantry's roll, pitch and yaw), gripper
(-1 open, +1 closed). As in robosuite's Panda gripper, which LIBERO uses, only the gripper entry's
sign counts: it moves the fingers' command `GRIP_RATE` per step toward closed or open (robosuite:
0.01 per 2-ms substep, so 0.25 per 20-Hz step, a full stroke in 8 steps), so a policy's one-step
wrong sign nudges the fingers instead of dropping what they hold. Control runs at 20 Hz, 10
physics steps per action. The deltas move servo targets, which stay inside the gantry's joint
ranges (the workspace). An action that is not finite or leaves [-1, 1] is not applied: the robot
holds its targets and fingers for that step and the episode's
`invalid_actions` counter goes up (`check_actions` raises on such input outside jit).

Everything is batched over a leading environment axis: `reset(keys)` and `step(state, actions)`
are vmapped and jitted; `rollout` scans a policy over a whole episode. An episode ends (its
`done` latches) at success, checked after every step, or at the suite's step limit.
"""

from __future__ import annotations

import contextlib
import functools
import io

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

with contextlib.redirect_stdout(io.StringIO()):  # MJX prints "Failed to import warp" without its optional GPU backend
    from mujoco import mjx

from stmerge_eval.sim import predicates, scenes
from stmerge_eval.sim.bddl import Task
from stmerge_eval.sim.rotations import yaw_quat

CONTROL_HZ = 20
SUBSTEPS = round(1 / (CONTROL_HZ * scenes.TIMESTEP))
ACTION_DIM = 7
POS_SCALE, ROT_SCALE = 0.05, 0.5
STATE_DIM = 8  # openpi's LIBERO state: eef position, eef axis-angle, the two finger positions
MAX_STEPS = {"libero_spatial": 220, "libero_object": 280, "libero_goal": 300, "libero_10": 520}  # LIBERO's, 20 Hz
GANTRY = 6  # x, y, z, yaw, pitch, roll: the first joints and actuators
GRIP_RATE = 0.25  # change of the fingers' command per step, in [-1, 1] units (robosuite's Panda gripper)
PLACEMENT_TRIES = 16  # draws per body at reset, the first that overlaps nothing taken
PLACEMENT_GAP = 0.01  # the least gap between the footprints of bodies placed on the table, m


@struct.dataclass
class EnvState:
    """The batched state of B environments."""

    data: mjx.Data
    target: jax.Array  # [B, 6] servo targets (x, y, z, yaw, pitch, roll)
    grip: jax.Array  # [B] the fingers' command in [-1, 1] (-1 open), integrated from the actions' signs
    t: jax.Array  # [B] control steps taken
    done: jax.Array  # [B] success reached or step limit
    success: jax.Array  # [B] every goal predicate held at once at some step
    invalid_actions: jax.Array  # [B] actions not applied (non-finite or outside [-1, 1])
    crowded_steps: jax.Array  # [B] control steps where a contact may have been left out: ending with more box pairs
    # near (bounding spheres overlapping) than MJX's broad phase keeps (`scenes.BROAD_PHASE_PAIRS`), or, where the
    # contact slots are capped (`scenes.CONTACT_POINTS`), with every slot active at some physics step
    most_near: jax.Array  # [B] the most box pairs near at once at the end of a control step (to size the broad phase)
    most_contacts: jax.Array  # [B] the most contacts active at once at any physics step (to size the contact slots)


def quat_to_axis_angle(q: jax.Array) -> jax.Array:
    """(w, x, y, z) [..., 4] -> axis * angle [..., 3], angle in [0, pi]."""
    q = q * jnp.where(q[..., :1] < 0, -1.0, 1.0)
    sin = jnp.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    angle = 2 * jnp.arctan2(sin, q[..., :1])
    return q[..., 1:] * jnp.where(sin > 1e-8, angle / jnp.maximum(sin, 1e-8), 2.0)


def _overlap(centre, yaw, half, other_centre, other_yaw, other_half) -> jax.Array:
    """How deep rectangles overlap in x-y (separating axes): centre [..., 2], yaw [...], half extents [2] against
    one other rectangle; <= 0 where they do not."""
    def axes(angle):  # the rectangle's own x and y directions [..., 2, 2]
        c, s = jnp.cos(angle), jnp.sin(angle)
        return jnp.stack([jnp.stack([c, s], -1), jnp.stack([-s, c], -1)], -2)

    mine, theirs = axes(yaw), jnp.broadcast_to(axes(other_yaw), axes(yaw).shape)
    gap = other_centre - centre
    depth = jnp.inf
    for k in range(2):
        for axis in (mine[..., k, :], theirs[..., k, :]):
            reach = (jnp.abs(jnp.einsum("...ij,...j->...i", mine, axis)) @ half
                     + jnp.abs(jnp.einsum("...ij,...j->...i", theirs, axis)) @ other_half)
            depth = jnp.minimum(depth, reach - jnp.abs(jnp.sum(gap * axis, -1)))
    return depth


def check_actions(actions, num_envs: int) -> np.ndarray:
    """Concrete actions [B, 7] checked: shape, finite, inside [-1, 1]; raises ValueError naming the fault."""
    actions = np.asarray(actions, dtype=np.float32)
    if actions.shape != (num_envs, ACTION_DIM):
        raise ValueError(f"actions must have shape ({num_envs}, {ACTION_DIM}), got {actions.shape}")
    if not np.isfinite(actions).all():
        raise ValueError(f"actions must be finite; non-finite in environments "
                         f"{np.flatnonzero(~np.isfinite(actions).all(-1)).tolist()}")
    if np.abs(actions).max() > 1:
        raise ValueError(f"actions must lie in [-1, 1]; got values up to {np.abs(actions).max():.3g}")
    return actions


class Env:
    """One covered task's scene, simulated for a batch of environments.

    Construction compiles nothing; the jitted functions compile on first use for each batch size.
    """

    def __init__(self, task: Task | scenes.Scene):
        self.scene = task if isinstance(task, scenes.Scene) else scenes.build_scene(task)
        self.task = self.scene.task
        self.mj_model = self.scene.mj_model
        self.model = mjx.put_model(self.mj_model)
        self.max_steps = MAX_STEPS[self.task.suite]
        m = self.mj_model
        moving = tuple(f"{f}/{n}" for f, n in self.scene.articulated)  # a moving part's body and joint
        self.body = {name: m.body(name).id for name in (*self.scene.dynamic, *self.scene.props, *moving, "gripper")}
        self.jadr = {name: int(m.jnt_qposadr[m.joint(name).id]) for name in moving}
        self.mocap = {name: int(m.body_mocapid[self.body[name]]) for name in self.scene.props}
        # The props whose moving parts hang from them: MJX places a mocap body's children from the model's body
        # pose, not the mocap pose (MuJoCo's C engine and MuJoCo Warp do), so `model_at` copies the one onto the other.
        carriers = sorted({f for f, _ in self.scene.articulated})
        self._carriers = (np.array([self.body[f] for f in carriers], np.int32),
                          np.array([self.mocap[f] for f in carriers], np.int32))
        self.qadr = {name: int(m.jnt_qposadr[m.joint(f"{name}/free").id]) for name in self.scene.dynamic}
        self.grip_site = m.site("grip").id
        lo, hi = m.jnt_range[:GANTRY, 0], m.jnt_range[:GANTRY, 1]
        self._limits = (jnp.asarray(lo), jnp.asarray(hi))
        self._home = np.asarray(m.key("home").qpos)
        self.goal = predicates.Goal(self.scene, self.body)
        box = mujoco.mjtGeom.mjGEOM_BOX
        self._box_pairs = np.array([(a, b) for a, b in zip(m.pair_geom1, m.pair_geom2)
                                    if m.geom_type[a] == box and m.geom_type[b] == box], np.int32).reshape(-1, 2)

    # Equal for the same task, so jitted functions that take an Env as a static argument compile once.
    def __eq__(self, other):
        return isinstance(other, Env) and (other.task.suite, other.task.name) == (self.task.suite, self.task.name)

    def __hash__(self):
        return hash((self.task.suite, self.task.name))

    # -- reset ---------------------------------------------------------------------------------
    def sample_poses(self, key: jax.Array) -> dict[str, tuple[jax.Array, jax.Array]]:
        """(position of the bottom centre [3], yaw) of every placed body of one scene, sampled inside
        its BDDL region (or on its support) in placement order. Nothing starts inside anything: of
        `PLACEMENT_TRIES` draws in its region, a body takes the first whose footprint keeps `PLACEMENT_GAP`
        from those placed on the table before it (as LIBERO's samplers reject colliding placements), or
        the least overlapping one where none does (the region too small for it)."""
        poses, z0 = {}, self.scene.surface_z
        placed = []  # (centre [2], yaw, footprint half extents [2]) on the table
        for placement, k in zip(self.scene.placements, jax.random.split(key, len(self.scene.placements))):
            kxy, kyaw = jax.random.split(k)
            if placement.kind == "region":
                x0, y0, x1, y1 = placement.box
                xy = jax.random.uniform(kxy, (PLACEMENT_TRIES, 2), minval=jnp.array([x0, y0]),
                                        maxval=jnp.array([x1, y1]))
                yaw = jax.random.uniform(kyaw, (PLACEMENT_TRIES,), minval=placement.yaw[0], maxval=placement.yaw[1])
                half = jnp.asarray(self.scene.footprint(placement.entity)) + PLACEMENT_GAP / 2
                depth = jnp.zeros(PLACEMENT_TRIES)
                for centre, other_yaw, other_half in placed:
                    depth = jnp.maximum(depth, _overlap(xy, yaw, half, centre, other_yaw, other_half))
                best = jnp.argmin(depth)  # the first draw that overlaps nothing, if any
                xy, yaw = xy[best], yaw[best]
                placed.append((xy, yaw, half))
                pos = jnp.array([xy[0], xy[1], z0])
            else:
                spos, syaw = poses[placement.support]
                if placement.kind == "on_entity":
                    offset = jnp.array([0.0, 0.0, self.scene.height(placement.support)])
                else:
                    part = self.scene.part(placement.support, placement.part)
                    offset = jnp.array([part.centre[0], part.centre[1], part.centre[2] - part.half[2]])
                c, s = jnp.cos(syaw), jnp.sin(syaw)
                pos = spos + jnp.array([c * offset[0] - s * offset[1], s * offset[0] + c * offset[1], offset[2]])
                pos = pos + jnp.concatenate([jax.random.uniform(kxy, (2,), minval=-0.005, maxval=0.005), jnp.zeros(1)])
                yaw = syaw + jax.random.uniform(kyaw, (), minval=-scenes.OBJECT_YAW_JITTER,
                                                maxval=scenes.OBJECT_YAW_JITTER)
            poses[placement.entity] = (pos, yaw)
        return poses

    def initial_positions(self, key: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        """qpos [nq], mocap_pos [nmocap, 3], mocap_quat [nmocap, 4] of one freshly placed scene."""
        poses = self.sample_poses(key)
        qpos = jnp.asarray(self._home)
        mocap_pos = jnp.zeros((self.mj_model.nmocap, 3))
        mocap_quat = jnp.zeros((self.mj_model.nmocap, 4)).at[:, 0].set(1.0)
        for name, (pos, yaw) in poses.items():
            lifted = pos + jnp.array([0.0, 0.0, 0.002])  # settle onto the support instead of starting in it
            if name in self.qadr:
                a = self.qadr[name]
                qpos = qpos.at[a:a + 3].set(lifted).at[a + 3:a + 7].set(yaw_quat(yaw))
            else:
                mocap_pos = mocap_pos.at[self.mocap[name]].set(pos)
                mocap_quat = mocap_quat.at[self.mocap[name]].set(yaw_quat(yaw))
        return qpos, mocap_pos, mocap_quat

    def _reset_one(self, key: jax.Array) -> EnvState:
        qpos, mocap_pos, mocap_quat = self.initial_positions(key)
        data = mjx.make_data(self.model).replace(qpos=qpos, mocap_pos=mocap_pos, mocap_quat=mocap_quat,
                                                 ctrl=jnp.asarray(self.mj_model.key("home").ctrl))
        data = mjx.forward(self.model_at(data), data)
        false = jnp.zeros((), bool)
        zero = jnp.zeros((), jnp.int32)
        return EnvState(data=data, target=qpos[:GANTRY], grip=jnp.array(-1.0, jnp.float32), t=zero,
                        done=false, success=false, invalid_actions=zero, crowded_steps=zero, most_near=self.near(data),
                        most_contacts=predicates.active_contacts(data))

    def model_at(self, data):
        """The MJX model with the carriers of moving parts at their mocap poses (the model itself without any)."""
        bodies, mocaps = self._carriers
        if not len(bodies):
            return self.model
        return self.model.replace(body_pos=self.model.body_pos.at[bodies].set(data.mocap_pos[mocaps]),
                                  body_quat=self.model.body_quat.at[bodies].set(data.mocap_quat[mocaps]))

    def near(self, data) -> jax.Array:
        """How many box pairs have overlapping bounding spheres (one env): MJX's broad phase keeps the nearest
        `scenes.BROAD_PHASE_PAIRS`, so beyond that a contact may be left out."""
        a, b = self._box_pairs[:, 0], self._box_pairs[:, 1]
        rbound = self.model.geom_rbound
        gap = jnp.linalg.norm(data.geom_xpos[a] - data.geom_xpos[b], axis=-1) - rbound[a] - rbound[b]
        return jnp.sum(gap <= 0).astype(jnp.int32)

    def reset(self, keys: jax.Array) -> EnvState:
        """keys: typed keys [B] (or raw uint32 [B, 2]) -> EnvState of B freshly placed scenes."""
        raw = not jax.dtypes.issubdtype(keys.dtype, jax.dtypes.prng_key)
        if keys.ndim != (2 if raw else 1) or keys.shape[0] < 1 or (raw and keys.shape[1] != 2):
            raise ValueError(f"keys must be [B] typed PRNG keys or [B, 2] raw keys, got {keys.dtype}{list(keys.shape)}")
        return _reset_batch(self, keys)

    def reset_seed(self, seed: int, num_envs: int) -> EnvState:
        """B scenes placed from one integer seed (environment i from fold_in(seed, i))."""
        if num_envs < 1:
            raise ValueError(f"num_envs must be >= 1, got {num_envs}")
        keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.key(seed), i))(jnp.arange(num_envs))
        return self.reset(keys)

    # -- step ----------------------------------------------------------------------------------
    def _step_one(self, state: EnvState, action: jax.Array) -> EnvState:
        valid = jnp.all(jnp.isfinite(action)) & jnp.all(jnp.abs(action) <= 1)
        a = jnp.where(valid, action, 0.0)
        delta = jnp.concatenate([POS_SCALE * a[:3], ROT_SCALE * a[5:6], ROT_SCALE * a[4:5], ROT_SCALE * a[3:4]])
        target = jnp.clip(state.target + delta, *self._limits)
        grip = jnp.clip(state.grip + GRIP_RATE * jnp.sign(a[6]), -1, 1)  # a[6] is 0 when invalid: held
        finger = scenes.FINGER_OPEN * (1 - grip) / 2
        data = state.data.replace(ctrl=jnp.concatenate([target, jnp.stack([finger, finger])]))
        model = self.model_at(data)  # props stay where reset put them

        def physics(_, carry):
            d, most = carry
            d = mjx.step(model, d)
            return d, jnp.maximum(most, predicates.active_contacts(d))

        data, contacts = jax.lax.fori_loop(0, SUBSTEPS, physics, (data, jnp.zeros((), jnp.int32)))
        near = self.near(data)
        crowded = near > scenes.BROAD_PHASE_PAIRS
        if scenes.CONTACT_POINTS is not None:
            crowded |= contacts >= scenes.CONTACT_POINTS
        live = ~state.done
        success = state.success | (live & self.goal.holds(data))
        t = state.t + live.astype(jnp.int32)
        return EnvState(data=data, target=target, grip=grip, t=t, done=success | (t >= self.max_steps),
                        success=success, invalid_actions=state.invalid_actions + (~valid).astype(jnp.int32),
                        crowded_steps=state.crowded_steps + crowded.astype(jnp.int32),
                        most_near=jnp.maximum(state.most_near, near),
                        most_contacts=jnp.maximum(state.most_contacts, contacts))

    def step(self, state: EnvState, actions: jax.Array) -> EnvState:
        """(EnvState of B, actions [B, 7]) -> EnvState after one 20 Hz control step (jitted, vmapped).
        Environments already done keep stepping physically; their t, success and done stay."""
        batch = state.t.shape[0]
        if actions.shape != (batch, ACTION_DIM):
            raise ValueError(f"actions must have shape ({batch}, {ACTION_DIM}) for {batch} environments, "
                             f"got {tuple(actions.shape)}")
        return _step_batch(self, state, actions)

    # -- observations --------------------------------------------------------------------------
    def robot_state(self, state: EnvState) -> jax.Array:
        """openpi's LIBERO state [B, 8]: eef position, eef axis-angle, finger positions (+left, -right)."""
        d = state.data
        quat = d.xquat[:, self.body["gripper"]]  # the grip site sits at the gripper body's frame
        fingers = jnp.stack([d.qpos[:, GANTRY], -d.qpos[:, GANTRY + 1]], -1)
        return jnp.concatenate([d.site_xpos[:, self.grip_site], quat_to_axis_angle(quat), fingers], -1)

    def rollout(self, policy: Policy, state: EnvState, keys: jax.Array, steps: int | None = None):
        """Scan a policy over `steps` control steps (default: the suite's limit), all jitted.

        keys: one typed PRNG key per environment [B], so an episode's randomness does not depend
        on which batch it runs in. Returns (final EnvState, trajectory): a dict of [steps, B, ...]
        arrays recorded before each step: robot_state, actions (executed), labels (the policy's
        noiseless intent), qpos, mocap_pos, mocap_quat (enough to re-render every frame), success
        and done. An episode's length is its final `t`.
        """
        steps = self.max_steps if steps is None else steps
        if steps < 1:
            raise ValueError(f"steps must be >= 1, got {steps}")
        if keys.shape != state.t.shape:
            raise ValueError(f"expected one key per environment, {state.t.shape}, got {keys.shape}")
        return _rollout(self, policy, steps, state, keys)


def openpi_observation(frames: dict[str, np.ndarray], robot_state, prompt: str) -> list[dict]:
    """The requests openpi's LIBERO client sends, one per environment: `observation/image` (agent
    view) and `observation/wrist_image` uint8 [R, R, 3], `observation/state` float32 [8], `prompt`.

    The scenes render upright, which is what the client sends after turning LIBERO's raw frames
    by 180 degrees; openpi resizes to its model's resolution (224 px) itself.
    """
    state = np.asarray(robot_state, np.float32)
    agent, wrist = frames["agentview"], frames["wrist"]
    if agent.shape != wrist.shape or agent.dtype != np.uint8 or state.shape != (len(agent), STATE_DIM):
        raise ValueError(f"expected two uint8 [B, R, R, 3] cameras and state [B, {STATE_DIM}], got "
                         f"{agent.shape} {agent.dtype}, {wrist.shape}, {state.shape}")
    return [{"observation/image": agent[i], "observation/wrist_image": wrist[i], "observation/state": state[i],
             "prompt": prompt} for i in range(len(agent))]


class Policy:
    """What `Env.rollout` scans: a carry (e.g. an expert's phase, a policy's action queue) and a
    function of the carry, the batched EnvState and one key per environment [B] to the actions it
    executes [B, 7] and the labels a learner should imitate [B, 7] (an expert's action before its
    exploration noise)."""

    def init(self, state: EnvState, keys: jax.Array):
        raise NotImplementedError

    def __call__(self, carry, state: EnvState, keys: jax.Array):
        """-> (carry, actions [B, 7], labels [B, 7])."""
        raise NotImplementedError


# The Env is static and equal for the same task: a new Env of a task compiles nothing again (an evaluation per
# checkpoint, per test) until jax's caches are cleared.
@functools.partial(jax.jit, static_argnums=0)
def _reset_batch(env: Env, keys: jax.Array) -> EnvState:
    return jax.vmap(env._reset_one)(keys)


@functools.partial(jax.jit, static_argnums=0)
def _step_batch(env: Env, state: EnvState, actions: jax.Array) -> EnvState:
    return jax.vmap(env._step_one)(state, actions)


@functools.partial(jax.jit, static_argnums=(0, 1, 2))
def _rollout(env: Env, policy: Policy, steps: int, state: EnvState, keys: jax.Array):
    def body(carry, t):
        state, policy_carry = carry
        policy_carry, actions, labels = policy(policy_carry, state, jax.vmap(jax.random.fold_in, (0, None))(keys, t))
        record = {"robot_state": env.robot_state(state), "actions": actions, "labels": labels,
                  "qpos": state.data.qpos, "mocap_pos": state.data.mocap_pos, "mocap_quat": state.data.mocap_quat,
                  "success": state.success, "done": state.done}
        return (env.step(state, actions), policy_carry), record

    init = policy.init(state, jax.vmap(jax.random.fold_in, (0, None))(keys, steps))
    (state, _), trajectory = jax.lax.scan(body, (state, init), jnp.arange(steps))
    return state, trajectory


def release_compiled() -> None:
    """Drop the reset, step and rollout programs compiled for every task so far; loops over tasks call it after each.

    A task's programs hold about 2000 memory maps on CPU, so a process that meets some 30 tasks passes the kernel's
    limit (vm.max_map_count, 65530 by default) and LLVM fails with "Cannot allocate memory". A task met again
    loads its programs from jax's on-disk cache."""
    for fn in (_reset_batch, _step_batch, _rollout):
        fn.clear_cache()
