"""Scripted experts for the covered tasks: privileged state machines that emit LIBERO actions.

Pick and place (every goal but pushing): approach above the object with the fingers turned across
its narrower side (by the smallest turn that does so: at most an eighth of a turn for a square one,
a quarter for an oblong one; for a round one, to the nearest quarter turn of the hand's home yaw),
descend, close (half way up the object, or high enough that the palm clears a tall one's top), lift,
carry the object (not the gripper) over the place point, lower it onto the target, release, retreat.
Everything is solid: the open fingers go to the object, and the object to its place, over whatever
lies near the way (`_highest_near`). If the object slips out on the way, start again.
Pushing (an object too wide to grasp, the plate): go behind it on the line to the goal, lower the
closed fingers with the palm along the line, push while re-aiming at the goal every step, retreat;
where something stands behind it on that line (a cabinet), push it first toward the point, of rings
around it, from which the hand can get behind it, by the shortest way there and on to the goal.
Operating a moving part (a drawer, the stove's knob): come down over its handle with the fingers
across it, opened only part way (`HANDLE_GRIP`: wide open, the inner one would land on the front or
the slab behind the handle; a drawer's bar by its two ends, as across it the palm would land on the
cabinet), close, pull along the slide or turn the hand with the hinge until the joint sits at the
state the goal asks for, let go, rise. A drawer or a door is shut by pushing: the closed fingers come
down just outside its handle and push it home, along the slide or about the hinge. A part under a roof
(the microwave's cavity) is entered from its front: the object is carried in low, let go, and the
open fingers withdrawn the way they came. A goal that puts something into a closed drawer is done in
two steps, open, then pick and place; if a later step undoes an earlier one (the drawer shuts), the
expert goes back to it.

Diversity: each episode draws its own speed, carry height and grasp offset, and every executed
action gets Gaussian noise on position (the expert's feedback corrects it). Besides the
executed action the expert returns its intent, the same action before the noise: the label a
learner imitates (DART, Laskey et al. 2017: states from the noisy execution, targets without the
noise that a learner could not predict anyway). Both stay inside [-1, 1]. The hand turns only where
the object's shape asks for it: roll and pitch stay 0 (the hand is level), yaw gets no noise, and
the hand keeps its yaw from the grasp on, but for turning the object to fit a part narrower than it
(a book into a caddy's slot) on the way there. With noise on roll and pitch, their labels were the
corrections of a tilt of a fraction of a degree, which no camera shows and which pi05_libero's
policy (no state input) cannot know, yet the per-dimension normalisation stretched them to the
full action range, where they dominated the training loss. Turning toward a yaw of the object
itself (a can's, invisible) and following the held object's yaw while carrying (which turns with
the hand, so the expert spun it: up to 22 rad per episode) made the wrist camera's view turn in
ways the cameras could not predict either.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import zlib
from collections.abc import Callable, Iterator

import jax
import jax.numpy as jnp
from flax import struct

from stmerge_eval.sim import scenes
from stmerge_eval.sim.env import GANTRY, GRIP_RATE, POS_SCALE, ROT_SCALE, Env, EnvState, Policy
from stmerge_eval.sim.rotations import yaw_of

APPROACH, DESCEND, CLOSE, LIFT, CARRY, LOWER, RELEASE, RETREAT, INSERT, WITHDRAW = range(10)
PUSH_ABOVE, PUSH_DOWN, PUSH, PUSH_RETREAT = range(4)
GRASP_ABOVE, GRASP_DOWN, GRASP_CLOSE, OPERATE, LET_GO, LEAVE, OPERATED = range(7)
TURN_STEP = 0.1  # the most the hand turns a knob per control step, rad
ENTRY_CLEARANCE = 0.02  # how high over a roofed part's floor an object is carried in, m
ENTRY_MARGIN = 0.03  # how far in front of a roofed part's opening the object lines up, m
HAND_YAW = 3  # the gantry's yaw joint in qpos (x, y, z, yaw, pitch, roll)
FIT_YAW = 0.05  # how far off a narrow part's yaw a held object may be lowered into it, rad
DOOR_RADIUS = 0.05  # a hinge whose handle is farther than this from its axis is a door, m
DOOR_STEP = 0.12  # the most the hand swings a door per control step, rad
PUSH_GAP = 0.03  # how far outside a drawer's handle the closed fingers come down to push it shut, m
PUSH_OVER = 0.01  # how far past the shut position the push aims (the contact gives a little), m
SIDE_BY_SIDE = 0.09  # how far apart objects put into one container are placed, m
GRASPABLE_WIDTH = 2 * scenes.FINGER_OPEN - 0.015  # the widest side the open fingers straddle with margin
PAD_BELOW = 0.025  # how far the finger pads reach below the grip point
PALM_ABOVE = 0.03  # how far above the grip point the palm's underside is (it collides: tall objects are taken high)
FINGER_REACH = 0.075  # how far from the grip point the open fingers reach across, with a margin
OVER = 0.02  # how far over what it passes the gripper or what it carries goes
HANDLE_GRIP = 0.5  # the fingers' command coming down on a handle: 2.75 cm apart, clear of the front behind it
PUSHER_REACH = 0.02  # how far around the point the closed fingers come down at must be free to push from there, m
PUSH_CLEARANCE = 0.005  # how high above the surface something there may stand (nothing: a free spot), m
DETOUR, DETOURS = (0.08, 0.12, 0.16), 16  # a push that cannot start straight goes first toward one of these rings
DETOUR_REACHED = 0.02  # how near its detour point a pushed object is when the point is given up, m
TOP_MARGIN = 0.03  # how far below the gantry's highest reach the carry stays
WAIT = round(2 / GRIP_RATE)  # control steps to let the fingers close or open: a full stroke


@dataclasses.dataclass(frozen=True, eq=False)
class Move:
    """A step of a plan: pick (or push) one object and place it as the goal's predicate `goal` (its index) asks."""

    obj: str
    half: tuple[float, float, float]
    push: bool  # too wide for the open fingers
    yaw_period: float | None  # turns of the object that look the same to the fingers (None: any, a round one)
    place: Callable  # data -> (x-y of the place point [2], height of the surface to put the object on)
    goal: int
    align: Callable | None = None  # data -> the yaw (modulo yaw_period) a part narrower than the object needs
    entry: Callable | None = None  # data -> x-y in front of the way into a part under a roof (a microwave's)


@dataclasses.dataclass(frozen=True)
class Operation:
    """A step of a plan: set a moving part's state (`Open`, `Turnon`, ...); goal: the predicate's index, if any;
    serves: the goal predicates of what is put into the part (a drawer opened for them), which need it no longer
    once they hold (a later step may shut it)."""

    part: tuple[str, str]
    state: str
    goal: int | None
    serves: tuple[int, ...] = ()

    @property
    def name(self) -> str:
        return "/".join(self.part)


@struct.dataclass
class ExpertCarry:
    phase: jax.Array  # [B]
    timer: jax.Array  # [B] steps spent in the phase
    speed: jax.Array  # [B] fraction of the full action per step
    lift: jax.Array  # [B] carry height above the higher of grasp and place
    offset: jax.Array  # [B, 2] grasp point offset in the object's frame
    top: jax.Array  # [B] carry height of the grip point, fixed once the object leaves its support
    skill: jax.Array  # [B] which step of the expert's plan is under way
    detour: jax.Array  # [B, 2] the point a push heads for while its straight way is blocked; NaN: none chosen


class Expert(Policy):
    """The scripted expert of one scene. noise: std of the Gaussian noise added to each action."""

    def __init__(self, env: Env, noise: float = 0.1):
        if not 0 <= noise <= 1:
            raise ValueError(f"noise must be in [0, 1], got {noise}")
        self.env, self.noise = env, noise
        self.steps = self._plan()
        self._single = len(self.steps) == 1 and isinstance(self.steps[0], Move)
        m = env.mj_model
        self._handles = {f"{f}/{n}": m.geom(f"{f}/{n}/g{env.scene.articulation(f, n).grip}").id
                         for f, n in env.scene.articulated}
        # What the gripper, or what it carries, must go over: every colliding geom of the objects and fixtures.
        solid = sorted({int(g) for g in (*m.pair_geom1, *m.pair_geom2)} - {m.geom(n).id for n in
                                                                          (*scenes.GRIPPER_GEOMS, "surface")})
        self._solid = jnp.asarray(solid, jnp.int32)
        self._owner = {name: jnp.asarray([m.geom_bodyid[g] == env.body[name] for g in solid])
                       for name in env.scene.dynamic}
        self._highest = float(m.jnt_range[2, 1]) - TOP_MARGIN  # the gantry's z reach
        self._palm_half = float(m.geom("palm").size[1])  # the palm's half length, across the fingers' travel

    def __eq__(self, other):
        return isinstance(other, Expert) and (other.env, other.noise) == (self.env, self.noise)

    def __hash__(self):
        return hash((self.env, self.noise))

    def _plan(self) -> list:
        """The goal's conjunction as steps done in turn: the moving parts to open for what goes into them, the
        parts to open or turn on, the objects to move (in the goal's order), the parts to close or turn off."""
        env, goal = self.env, self.env.task.goal
        opening, moves, closing = [], [], []
        shared = {}  # target -> the moves into it, so that several objects into one container sit side by side
        into = {}  # moving part -> the moves into it: open it first
        for i, pred in enumerate(goal):
            if pred[0] in ("On", "In"):
                target = scenes.moving_part(env.task, pred[2])
                if target in env.scene.articulated:
                    into.setdefault(target, []).append(i)
                shared.setdefault(pred[2], []).append(i)
        opening += [Operation(part, env.scene.articulation(*part).states[0], None, tuple(serves))
                    for part, serves in into.items()]
        for i, pred in enumerate(goal):
            if pred[0] not in ("On", "In"):
                part = scenes.moving_part(env.task, pred[1])
                active = pred[0] == env.scene.articulation(*part).states[0]
                (opening if active else closing).append(Operation(part, pred[0], i))
        for i, pred in enumerate(goal):
            if pred[0] in ("On", "In"):
                others = shared[pred[2]]
                slot = (others.index(i) - (len(others) - 1) / 2) * SIDE_BY_SIDE if len(others) > 1 else 0.0
                moves.append(self._move(pred, i, slot))
        return list(dict.fromkeys(opening)) + moves + closing

    def _move(self, pred, index: int, slot: float) -> Move:
        obj = pred[1]
        hx, hy, hz = self.env.scene.half(obj)
        # Turns of the object that look the same to the fingers (None: any, a round object).
        round_ = scenes.OBJECTS[self.env.scene.entity_category(obj)].kind in ("can", "disc")
        entry = self._entry_fn(pred)
        if entry is not None and not round_:
            raise scenes.SceneError(f"{self.env.task.name}: {obj} into {pred[2]} from the side: only a round object "
                                    "is put in from the side (the fingers must slide out past it)")
        return Move(obj=obj, half=(hx, hy, hz), push=2 * min(hx, hy) > GRASPABLE_WIDTH,
                    yaw_period=None if round_ else math.pi / 2 if hx == hy else math.pi,
                    place=self._place_fn(pred, slot), goal=index, align=None if round_ else self._align_fn(pred),
                    entry=entry)

    def _target_part(self, pred) -> tuple[str, str] | None:
        """(owner, part) of the part an On / In predicate puts its object into or onto (a basket's inside, a
        drawer, a caddy's compartment), or None for an object, a fixture or a table region."""
        kind, owner, part = self.env.task.resolve(pred[2])
        if part is None or (kind == "region" and self.env.task.regions[part].ranges):
            return None
        return owner, part

    def _entry_fn(self, pred):
        """data -> the x-y in front of the way into a part entered from its side (`scenes.Part.entry`), as far
        out as the part's half depth and the object's half width and a margin; None for a part entered from above."""
        scene, obj, target = self.env.scene, pred[1], self._target_part(pred)
        if target is None or scene.part(*target).entry is None:
            return None
        owner, part = target
        box = scene.part(owner, part)
        ex, ey = box.entry
        depth = abs(ex) * box.half[0] + abs(ey) * box.half[1]
        reach = jnp.array([box.centre[0] + ex * (depth + max(scene.half(obj)[:2]) + ENTRY_MARGIN),
                           box.centre[1] + ey * (depth + max(scene.half(obj)[:2]) + ENTRY_MARGIN)])
        body = self.env.body[scene.part_body(owner, part)]
        return lambda data: _in_world(data, body, reach)

    def _align_fn(self, pred):
        """data -> the yaw the object needs to go into a part narrower than it (a caddy's slot: its longer side
        along the part's), or None where it fits as it is held."""
        scene, obj, target = self.env.scene, pred[1], self._target_part(pred)
        if target is None:
            return None
        owner, part = target
        box, (hx, hy, _) = scene.part(owner, part), scene.half(obj)
        if max(hx, hy) <= min(box.half[:2]):
            return None
        body = self.env.body[scene.part_body(owner, part)]
        turn = 0.0 if (hx >= hy) == (box.half[0] >= box.half[1]) else math.pi / 2
        return lambda data: yaw_of(data.xquat[body]) + turn

    def _place_fn(self, pred, slot: float = 0.0):
        """data -> (x-y of the place point [2], height of the surface to put the object on). slot: how far along
        a part's longer side from its centre (objects that share it)."""
        env, (_, _, where) = self.env, pred
        kind, owner, part = env.task.resolve(where)
        if slot and (kind in ("object", "fixture") or (kind == "region" and env.task.regions[part].ranges)):
            raise scenes.SceneError(f"{env.task.name}: several objects onto {where}: only a part (a basket's inside, "
                                    "a burner) is shared side by side")
        if kind == "region" and env.task.regions[part].ranges:
            x0, y0, x1, y1 = env.task.regions[part].ranges[0]
            return lambda data: (jnp.array([(x0 + x1) / 2, (y0 + y1) / 2]), jnp.asarray(env.scene.surface_z))
        body = env.body[owner]
        if kind in ("object", "fixture"):
            category = env.scene.entity_category(owner)
            shape = scenes.OBJECTS.get(category)
            top = shape.wall if shape is not None and shape.kind == "container" else env.scene.height(owner)
            return lambda data: (data.xpos[body, :2], data.xpos[body, 2] + top)
        p = env.scene.part(owner, part)
        body = env.body[env.scene.part_body(owner, part)]  # a drawer's inside moves with the drawer
        centre = (p.centre[0] + slot, p.centre[1]) if p.half[0] > p.half[1] else (p.centre[0], p.centre[1] + slot)

        return lambda data: (_in_world(data, body, centre), data.xpos[body, 2] + p.centre[2] - p.half[2])

    def init(self, state: EnvState, keys: jax.Array) -> ExpertCarry:
        return jax.vmap(self._init_one)(keys)

    @staticmethod
    def _init_one(key: jax.Array) -> ExpertCarry:
        k1, k2, k3 = jax.random.split(key, 3)
        return ExpertCarry(phase=jnp.zeros((), jnp.int32), timer=jnp.zeros((), jnp.int32),
                           speed=jax.random.uniform(k1, (), minval=0.45, maxval=0.8),
                           lift=jax.random.uniform(k2, (), minval=0.08, maxval=0.14),
                           offset=jax.random.uniform(k3, (2,), minval=-0.004, maxval=0.004),
                           top=jnp.zeros(()), skill=jnp.zeros((), jnp.int32), detour=jnp.full((2,), jnp.nan))

    def __call__(self, carry: ExpertCarry, state: EnvState, keys: jax.Array):
        if self._single:
            move = self.steps[0]
            one = functools.partial(self._push_one if move.push else self._pick_one, move=move)
        else:
            one = self._plan_one
        carry, (actions, labels) = jax.vmap(one)(carry, state, keys)
        return carry, actions, labels

    def _holds(self, step, data) -> jax.Array:
        """Whether a step's aim holds: its part's state (or what it was opened for, in), or its goal predicate."""
        if isinstance(step, Operation):
            state = self.env.scene.articulation(*step.part).holds(step.state, data.qpos[self.env.jadr[step.name]])
            served = [self.env.goal.terms[i](data) for i in step.serves]
            return state | jnp.all(jnp.stack(served)) if served else state
        return self.env.goal.terms[step.goal](data)

    def _plan_one(self, carry: ExpertCarry, state: EnvState, key: jax.Array):
        """The plan's steps in turn; back to the first earlier step whose aim no longer holds."""
        data = state.data
        held = [self._holds(step, data) for step in self.steps]
        for i in reversed(range(len(self.steps) - 1)):
            back = (carry.skill > i) & ~held[i]
            carry = carry.replace(skill=jnp.where(back, i, carry.skill), phase=jnp.where(back, 0, carry.phase),
                                  timer=jnp.where(back, 0, carry.timer),
                                  detour=jnp.where(back, jnp.nan, carry.detour))
        branches = [functools.partial(self._operate_one, part=step.part, goal=step.state) if isinstance(step, Operation)
                    else functools.partial(self._push_one if step.push else self._pick_one, move=step)
                    for step in self.steps]
        start = carry.phase == 0
        holds_now = jnp.stack(held)[carry.skill]
        carry, out = jax.lax.switch(carry.skill, branches, carry, state, key)
        # A step is done when its machine has let go and risen with its aim met (or found it met before starting).
        risen = data.site_xpos[self.env.grip_site][2] > carry.top + 0.04
        done = jnp.stack([carry.phase == OPERATED if isinstance(step, Operation) else
                          (carry.phase == (PUSH_RETREAT if step.push else RETREAT)) & risen for step in self.steps])
        finished = (done[carry.skill] | start) & holds_now & (carry.skill < len(self.steps) - 1)
        return carry.replace(skill=carry.skill + finished, phase=jnp.where(finished, 0, carry.phase),
                             timer=jnp.where(finished, 0, carry.timer),
                             detour=jnp.where(finished, jnp.nan, carry.detour)), out

    # -- helpers -------------------------------------------------------------------------------
    def _highest_near(self, data, start, end, reach: float, held: str | None = None):
        """The highest top of a colliding geom (but the `held` object's) whose x-y extent (its world-aligned bounding
        box) comes within `reach` of the x-y segment start -> end; the surface's height where none does."""
        ids = self._solid
        rot = jnp.abs(data.geom_xmat[ids])  # [G, 3, 3]
        extent = jnp.einsum("gij,gj->gi", rot, self.env.model.geom_size[ids])  # world half extents of each box
        xy = data.geom_xpos[ids, :2]
        near = _segment_box_distance(start - xy, end - xy, extent[:, :2]) < reach
        if held is not None:
            near = near & ~self._owner[held]
        return jnp.max(jnp.where(near, data.geom_xpos[ids, 2] + extent[:, 2], self.env.scene.surface_z))

    def _act(self, state, goal_pos, goal_yaw, grip, speed, key, fine):
        """(executed, intended) actions that move the servo targets toward a goal: the intended one
        plus noise on position (a third of it when `fine`: near contact), both inside [-1, 1]."""
        target = state.target
        move = jnp.clip((goal_pos - target[:3]) / POS_SCALE, -1, 1) * speed
        turn = jnp.clip(_wrap(goal_yaw - target[3]) / ROT_SCALE, -1, 1)
        level = jnp.zeros(2)  # roll, pitch: the hand starts level and nothing tilts it
        action = jnp.clip(jnp.concatenate([move, level, turn[None], jnp.array([grip])]), -1, 1)
        noise = self.noise * jnp.where(fine, 0.3, 1.0) * jax.random.normal(key, (7,)) * jnp.array([1, 1, 1, 0, 0, 0, 0])
        return jnp.clip(action + noise, -1, 1), action

    def _next(self, carry, advance, to=None):
        phase = jnp.where(advance, carry.phase + 1 if to is None else to, carry.phase)
        return carry.replace(phase=phase, timer=jnp.where(phase == carry.phase, carry.timer + 1, 0))

    # -- pick and place ------------------------------------------------------------------------
    def _pick_one(self, carry: ExpertCarry, state: EnvState, key: jax.Array, move: Move):
        data, env = state.data, self.env
        hx, hy, hz = move.half
        grip_pos = data.site_xpos[env.grip_site]
        obj = data.xpos[env.body[move.obj]]
        yaw = yaw_of(data.xquat[env.body[move.obj]])
        hand_yaw = state.target[3]
        # Close across the narrower side (the gripper's finger axis, its y, along that side's normal), by the
        # smallest turn of the hand. A round object (which collides as its upright box, turned by up to
        # OBJECT_YAW_JITTER, invisibly) is taken with the hand square to the table, its yaw a multiple of a quarter
        # turn: held turned by an eighth of a turn or more (after turning the stove's knob), the fingers met the
        # box's edges and a moka pot slipped out.
        grasp_yaw = hand_yaw + _wrap_period(-hand_yaw, math.pi / 2) if move.yaw_period is None else (
            hand_yaw + _wrap_period((yaw - math.pi / 2 if hx <= hy else yaw) - hand_yaw, move.yaw_period))
        place_xy, place_floor = move.place(data)
        front_xy = None if move.entry is None else move.entry(data)  # where a side entry lines up
        if move.entry is not None:  # a round object put in from the side: the fingers across the way in, so that
            way = front_xy - place_xy  # they slide out past it when they let go
            grasp_yaw = hand_yaw + _wrap_half(jnp.arctan2(way[1], way[0]) - hand_yaw)
        c, s = jnp.cos(yaw), jnp.sin(yaw)
        grasp_xy = obj[:2] + jnp.array([c * carry.offset[0] - s * carry.offset[1],
                                        s * carry.offset[0] + c * carry.offset[1]])
        # Half way up, or high enough that the palm clears the top of a tall object.
        hold = max(min(max(hz, PAD_BELOW + 0.003), 0.06), 2 * hz - PALM_ABOVE + 0.005)
        grasp_z = obj[2] + hold
        resting = carry.phase <= CLOSE
        carry_xy = place_xy if move.entry is None else front_xy  # where CARRY takes the object
        # High enough that the open pads clear the object's top and the held object clears the target and
        # whatever it passes on its way there.
        clear = jnp.maximum(obj[2] + 2 * hz + PAD_BELOW, place_floor + hold + OVER)
        reach = math.hypot(hx, hy) + 0.01
        if move.entry is None:
            clear = jnp.maximum(clear, self._highest_near(data, obj[:2], carry_xy, reach, move.obj) + hold + OVER)
            top = jnp.where(resting, jnp.minimum(clear + carry.lift, self._highest), carry.top)
            approach_z = top
        else:  # under a roof: carried in low, from the front
            top = jnp.where(resting, place_floor + ENTRY_CLEARANCE + hold, carry.top)
            approach_z = jnp.maximum(top, obj[2] + 2 * hz + PAD_BELOW) + carry.lift
        # The open fingers go over whatever lies on their way to the object.
        approach_z = jnp.maximum(approach_z, self._highest_near(data, grip_pos[:2], obj[:2], FINGER_REACH)
                                 + PAD_BELOW + OVER)
        carry = carry.replace(top=top)
        held_offset = obj - grip_pos  # where the object hangs relative to the grip point
        # Held: the object's point at the grasp height still at the fingers (its base swings out further than that
        # on a tall one, a wine bottle taken near its top, tilted by a few degrees in a fast carry).
        grasped = obj + data.xmat[env.body[move.obj]][:, 2] * hold - grip_pos
        holding = (jnp.linalg.norm(grasped[:2]) < 0.03) & (jnp.abs(grasped[2]) < 0.03)
        xy_err = jnp.linalg.norm(grip_pos[:2] - grasp_xy)
        yaw_err = jnp.abs(grasp_yaw - hand_yaw)
        fingers = data.qpos[GANTRY:GANTRY + 2]
        # The pads have reached the object's sides (a thin one, a book, takes longer than a full stroke's wait).
        closed_on = jnp.max(fingers) < min(hx, hy) + 0.004
        # A machine at its first step (phase APPROACH, timer 0) where another driver left the hand (the expert taking
        # over from an agent, `loops.dagger`) goes on from the phase the state is in: from the lift with the object
        # between closed fingers, from the descent with the open fingers over its grasp point and turned to it; not
        # from opening the fingers and rising to the approach height. A demonstration's start, with the hand at home,
        # meets neither, nor does a restart after a drop (the fingers are still shut then).
        starting = (carry.phase == APPROACH) & (carry.timer == 0)
        over = ((xy_err < 0.008) & (yaw_err < 0.08) & (jnp.min(fingers) > min(hx, hy) + 0.01)
                & (grip_pos[2] > grasp_z) & (grip_pos[2] < approach_z + 0.03))
        carry = carry.replace(phase=jnp.select([starting & holding & closed_on, starting & over], [LIFT, DESCEND],
                                               carry.phase))
        p = carry.phase
        goal = jnp.select(
            [p == APPROACH, p == DESCEND, p == CLOSE, p == LIFT, p == CARRY, p == LOWER, p == RELEASE,
             p == INSERT, p == WITHDRAW],
            [jnp.array([grasp_xy[0], grasp_xy[1], approach_z]), jnp.array([grasp_xy[0], grasp_xy[1], grasp_z]),
             grip_pos, jnp.array([grip_pos[0], grip_pos[1], top]),
             jnp.concatenate([carry_xy - held_offset[:2], top[None]]),
             jnp.concatenate([place_xy - held_offset[:2], (grip_pos[2] + place_floor + 0.008 - obj[2])[None]]),
             grip_pos, jnp.concatenate([place_xy - held_offset[:2], top[None]]),
             jnp.concatenate([carry_xy, grip_pos[2:]])],
            jnp.array([grip_pos[0], grip_pos[1], top + 0.05]))
        close = ((p >= CLOSE) & (p <= LOWER)) | (p == INSERT)
        # From the grasp on the hand keeps its yaw (the held object turns with it), but for turning what it holds
        # to fit a narrow part on the way there (from the hand's own yaw: its servo target runs ahead of it).
        if move.align is None:
            fit, carried_yaw = 0.0, hand_yaw
        else:
            fit = _wrap_period(move.align(data) - yaw, move.yaw_period)
            carried_yaw = jnp.where((p == CARRY) | (p == LOWER), data.qpos[HAND_YAW] + fit, hand_yaw)
        goal_yaw = jnp.where(p <= DESCEND, grasp_yaw, carried_yaw)
        executed_and_intended = self._act(state, goal, goal_yaw, jnp.where(close, 1.0, -1.0),
                                          jnp.where((p == LOWER) | (p == INSERT), 0.35, carry.speed), key,
                                          fine=(p == DESCEND) | (p == CLOSE) | (p == LOWER) | (p == RELEASE)
                                          | (p == INSERT) | (p == WITHDRAW))
        dropped = (((p >= LIFT) & (p <= LOWER)) | (p == INSERT)) & ~holding & (carry.timer > 2)
        advance = jnp.select(
            [p == APPROACH, p == DESCEND, p == CLOSE, p == LIFT, p == CARRY, p == LOWER, p == RELEASE],
            [(xy_err < 0.008) & (yaw_err < 0.08) & (jnp.abs(grip_pos[2] - approach_z) < 0.03),
             (jnp.abs(grip_pos[2] - grasp_z) < 0.006) & (xy_err < 0.01),
             (carry.timer >= WAIT) & (closed_on | (carry.timer >= 2 * WAIT)), jnp.abs(grip_pos[2] - top) < 0.02,
             (jnp.linalg.norm(obj[:2] - carry_xy) < (0.006 if move.entry is None else 0.012))
             & (jnp.abs(fit) < FIT_YAW),
             (obj[2] - place_floor < 0.012) | (carry.timer > 40), carry.timer >= WAIT], False)
        if move.entry is None:
            carry = self._next(carry, advance)
        else:  # CARRY -> INSERT -> LOWER, RELEASE -> WITHDRAW -> RETREAT
            inserted = jnp.linalg.norm(obj[:2] - place_xy) < 0.006
            withdrawn = jnp.linalg.norm(grip_pos[:2] - front_xy) < 0.01
            to = jnp.select([p == CARRY, p == INSERT, p == RELEASE, p == WITHDRAW], [INSERT, LOWER, WITHDRAW, RETREAT],
                            p + 1)
            carry = self._next(carry, jnp.where(p == INSERT, inserted, jnp.where(p == WITHDRAW, withdrawn, advance)),
                               to=to)
        carry = self._next(carry, dropped, to=APPROACH)
        return carry, executed_and_intended

    # -- push ----------------------------------------------------------------------------------
    def _push_one(self, carry: ExpertCarry, state: EnvState, key: jax.Array, move: Move):
        data, env = state.data, self.env
        grip_pos = data.site_xpos[env.grip_site]
        obj = data.xpos[env.body[move.obj]]
        goal_xy, floor = move.place(data)
        dist = jnp.linalg.norm(goal_xy - obj[:2])
        reach = max(move.half[:2]) + 0.02

        def free(at, toward):  # nothing but the pushed object stands where the hand would go down to push from
            way = toward - at  # `at` toward `toward`: under the fingers or under the palm, which lies along the way
            way = way / jnp.maximum(jnp.linalg.norm(way), 1e-6)
            xy, along = at - way * (reach + 0.02), way * self._palm_half
            return self._highest_near(data, xy - along, xy + along, PUSHER_REACH, move.obj) < floor + PUSH_CLEARANCE

        # Straight at the goal where the hand can get behind the object; else toward a detour point (of rings
        # around it) from which it can, by the shortest way there and on (a cabinet right behind the plate). The
        # point chosen is kept until the object is near it or it stops being usable: chosen afresh every step, it
        # jumps from side to side as the object moves, and the hand pushes the object back and forth.
        def usable(w):
            return free(obj[:2], w) & free(w, goal_xy)

        angles = jnp.arange(DETOURS) * (2 * math.pi / DETOURS)
        ring = jnp.stack([jnp.cos(angles), jnp.sin(angles)], -1)
        detours = obj[:2] + (jnp.asarray(DETOUR)[:, None, None] * ring).reshape(-1, 2)
        fits = jax.vmap(usable)(detours)
        cost = (jnp.linalg.norm(detours - obj[:2], axis=-1) + jnp.linalg.norm(goal_xy - detours, axis=-1)
                + jnp.where(fits, 0.0, jnp.inf))
        kept = (jnp.isfinite(carry.detour).all() & usable(jnp.nan_to_num(carry.detour))
                & (jnp.linalg.norm(carry.detour - obj[:2]) > DETOUR_REACHED))
        straight = free(obj[:2], goal_xy) | ~(jnp.any(fits) | kept)
        detour = jnp.where(kept, carry.detour, detours[jnp.argmin(cost)])
        aim = jnp.where(straight, goal_xy, detour)
        carry = carry.replace(detour=jnp.where(straight, jnp.nan, detour))
        direction = (aim - obj[:2]) / jnp.maximum(jnp.linalg.norm(aim - obj[:2]), 1e-6)
        behind = obj[:2] - direction * (reach + 0.02)
        push_z = floor + PAD_BELOW + 0.004
        pusher_yaw = _wrap_half(jnp.arctan2(direction[1], direction[0]) - math.pi / 2)  # the palm along the push
        p = carry.phase
        above = jnp.maximum(push_z + carry.lift, self._highest_near(data, grip_pos[:2], behind, FINGER_REACH)
                            + PAD_BELOW + OVER)  # over whatever lies on the way there
        # Leaving the pushed object (lost it, or done): straight up, unturned, until the pads clear its top; a hand
        # that moves or turns on the way up drags it along.
        rising = (p != PUSH_DOWN) & (p != PUSH) & (grip_pos[2] < floor + 2 * move.half[2] + PAD_BELOW + OVER)
        up = jnp.concatenate([grip_pos[:2], (push_z + 0.15)[None]])
        goal = jnp.select(
            [rising, p == PUSH_ABOVE, p == PUSH_DOWN, p == PUSH],
            [up, jnp.concatenate([behind, above[None]]), jnp.concatenate([behind, push_z[None]]),
             jnp.concatenate([obj[:2] - direction * reach + direction * 0.03, push_z[None]])], up)
        executed_and_intended = self._act(state, goal, jnp.where(rising, state.target[3], pusher_yaw), 1.0,
                                          jnp.where(p == PUSH, 0.3, carry.speed), key, fine=p != PUSH_ABOVE)
        xy_err = jnp.linalg.norm(grip_pos[:2] - behind)
        advance = jnp.select(
            [p == PUSH_ABOVE, p == PUSH_DOWN, p == PUSH],
            [(xy_err < 0.01) & (jnp.abs(grip_pos[2] - above) < 0.03),
             jnp.abs(grip_pos[2] - push_z) < 0.006, dist < 0.012], False)
        carry = self._next(carry, advance)
        # Lost contact (the object turned away from the pads): go behind it again.
        astray = (p == PUSH) & (jnp.linalg.norm(grip_pos[:2] - (obj[:2] - direction * reach)) > 0.04)
        carry = self._next(carry, astray, to=PUSH_ABOVE)
        return carry, executed_and_intended


    # -- operate a moving part ---------------------------------------------------------------------
    def _operate_one(self, carry: ExpertCarry, state: EnvState, key: jax.Array, part: tuple[str, str], goal: str):
        data, env = state.data, self.env
        art, name = env.scene.articulation(*part), "/".join(part)
        q = data.qpos[env.jadr[name]]
        q_goal = art.active_q if goal == art.states[0] else art.inactive_q
        handle = data.geom_xpos[self._handles[name]]
        grip_pos = data.site_xpos[env.grip_site]
        hand_yaw = state.target[3]
        # A knob's or a door's handle is taken across its narrow side (its x: the hand's y along the moving body's
        # x); a drawer's bar by its two ends (the hand's y along the bar), as across it the palm, as wide as the
        # open fingers, would come down on the cabinet above the drawer.
        across = art.kind != "slide"
        grasp_yaw = hand_yaw + _wrap_period(yaw_of(data.xquat[env.body[name]]) - (math.pi / 2 if across else 0.0)
                                            - hand_yaw, math.pi)
        grasp_z = handle[2] + 0.004  # the pads' bottoms clear what the handle stands on
        above = grasp_z + 0.06 + carry.lift / 2
        joint = env.mj_model.joint(name).id
        axis = data.xaxis[joint]  # the slide's world direction in which q grows, or the hinge's axis
        # A door: a hinge whose handle is off its axis (a knob's is on it).
        radius = math.hypot(*art.boxes[art.grip][0][:2])
        door = art.kind == "hinge" and radius > DOOR_RADIUS
        # A drawer or a door is shut by pushing its handle with the closed fingers: the open fingers around it would
        # come down on what it holds (a bowl in the bottom drawer stands higher than the handle).
        push = (art.kind == "slide" or door) and goal == art.states[1]
        sign = math.copysign(1.0, art.inactive_q - art.active_q)  # which way q goes to shut it
        pivot = data.xanchor[joint]
        if art.kind == "slide":
            way = axis[:2]  # where the handle goes as q grows
        else:
            arm = handle[:2] - pivot[:2]
            way = axis[2] * jnp.array([-arm[1], arm[0]]) / jnp.maximum(jnp.linalg.norm(arm), 1e-6)
        start_xy = handle[:2] - sign * way * PUSH_GAP if push else handle[:2]
        # Over whatever lies on the way there (the fixture itself: a cabinet's top above its middle drawer).
        above = jnp.maximum(above, self._highest_near(data, grip_pos[:2], start_xy, FINGER_REACH) + PAD_BELOW + OVER)
        p = carry.phase
        if art.kind == "slide":  # the handle moves with the joint along its world axis
            move_pos, move_yaw = grip_pos + axis * (q_goal - q + (sign * PUSH_OVER if push else 0.0)), hand_yaw
        elif door:  # the hand swings with the door about its hinge, a little at a time
            turn = axis[2] * jnp.clip(q_goal - q + (sign * PUSH_OVER / radius if push else 0.0), -DOOR_STEP, DOOR_STEP)
            c, s = jnp.cos(turn), jnp.sin(turn)
            arm = grip_pos[:2] - pivot[:2]
            move_pos = jnp.concatenate([pivot[:2] + jnp.array([c * arm[0] - s * arm[1], s * arm[0] + c * arm[1]]),
                                        grasp_z[None]])
            move_yaw = hand_yaw
        else:  # the hand turns with the knob (about the vertical), held over the handle
            move_pos = jnp.concatenate([handle[:2], grasp_z[None]])
            move_yaw = hand_yaw + jnp.clip((q_goal - q) * axis[2], -TURN_STEP, TURN_STEP)
        goal_pos = jnp.select(
            [p == GRASP_ABOVE, p == GRASP_DOWN, p == GRASP_CLOSE, p == OPERATE, p == LET_GO],
            [jnp.concatenate([start_xy, above[None]]), jnp.concatenate([start_xy, grasp_z[None]]), grip_pos,
             move_pos, grip_pos],
            jnp.concatenate([grip_pos[:2], (above + 0.05)[None]]))
        goal_yaw = jnp.where(p <= GRASP_DOWN, grasp_yaw, jnp.where(p == OPERATE, move_yaw, hand_yaw))
        closed = push | (p == GRASP_CLOSE) | (p == OPERATE)
        # Across a handle the fingers open only part way (wide open, the inner one would come down on the front or
        # the slab behind the handle, or push the part when letting go): the command held at HANDLE_GRIP. A drawer's
        # bar, taken by its ends, needs them wide open.
        ajar = jnp.sign(HANDLE_GRIP - state.grip) if across else -1.0
        executed_and_intended = self._act(state, goal_pos, goal_yaw, jnp.where(closed, 1.0, ajar),
                                          jnp.where(p == OPERATE, 0.3, carry.speed), key, fine=p != GRASP_ABOVE)
        xy_err = jnp.linalg.norm(grip_pos[:2] - start_xy)
        reached = art.holds(goal, q) & (jnp.abs(q - q_goal) < 0.02)
        advance = jnp.select(
            [p == GRASP_ABOVE, p == GRASP_DOWN, p == GRASP_CLOSE, p == OPERATE, p == LET_GO, p == LEAVE],
            [(xy_err < 0.008) & (jnp.abs(grasp_yaw - hand_yaw) < 0.08) & (jnp.abs(grip_pos[2] - above) < 0.03),
             (jnp.abs(grip_pos[2] - grasp_z) < 0.006) & (xy_err < 0.01), carry.timer >= WAIT, reached,
             carry.timer >= WAIT, grip_pos[2] > above], False)
        carry = self._next(carry, advance & (p < OPERATED))
        # Lost the handle: take it again (a push has let go of nothing: it goes on pushing).
        slipped = (p == OPERATE) & (jnp.linalg.norm(grip_pos - handle) > 0.03) & (carry.timer > 2) & ~push
        carry = self._next(carry, slipped, to=GRASP_ABOVE)
        return carry, executed_and_intended


def episode_keys(task_name: str, seeds) -> tuple[jax.Array, jax.Array]:
    """(reset keys, rollout keys) [B] of a task's episodes: each from the task's name and its seed alone."""
    base = jax.random.fold_in(jax.random.key(20261214), zlib.crc32(task_name.encode()))
    keys = jax.vmap(lambda s: jax.random.fold_in(base, s))(jnp.asarray(seeds))
    return tuple(jax.vmap(jax.random.split, out_axes=1)(keys))


def run_episodes(env: Env, seeds: list[int], batch: int, noise: float = 0.1) -> Iterator[tuple[list[int], EnvState, dict]]:
    """Expert episodes of the given seeds, `batch` at a time: (seeds, final EnvState, trajectory) per
    batch, the trajectory as host numpy arrays [steps, b, ...] (see `Env.rollout`)."""
    if batch < 1:
        raise ValueError(f"batch must be >= 1, got {batch}")
    expert = Expert(env, noise=noise)
    for start in range(0, len(seeds), batch):
        chunk = list(seeds[start:start + batch])
        reset_keys, run_keys = episode_keys(env.task.name, chunk)
        final, traj = env.rollout(expert, env.reset(reset_keys), run_keys)
        yield chunk, jax.device_get(final), jax.device_get(traj)


def _in_world(data, body: int, xy) -> jax.Array:
    """World x-y [2] of a point given in a body's frame (its yaw alone: the bodies stand upright)."""
    yaw = yaw_of(data.xquat[body])
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    return data.xpos[body, :2] + jnp.array([c * xy[0] - s * xy[1], s * xy[0] + c * xy[1]])


def _segment_box_distance(p0, p1, half) -> jax.Array:
    """Distance [G] in x-y from the segments p0 -> p1 [G, 2] to the boxes centred at the origin with half extents
    `half` [G, 2] (0 where a segment crosses its box): the least of the ends' distances to the box and the box's
    corners' distances to the segment, unless the segment enters the box (slab clipping)."""
    def to_box(p):
        return jnp.linalg.norm(jnp.maximum(jnp.abs(p) - half, 0.0), axis=-1)

    seg = p1 - p0
    corners = half[:, None, :] * jnp.array([[1, 1], [1, -1], [-1, 1], [-1, -1]])  # [G, 4, 2]
    t = jnp.clip(jnp.einsum("gcd,gd->gc", corners - p0[:, None], seg) / jnp.maximum(
        jnp.sum(seg * seg, -1, keepdims=True), 1e-12), 0.0, 1.0)
    to_corner = jnp.linalg.norm(corners - (p0[:, None] + t[..., None] * seg[:, None]), axis=-1).min(-1)
    safe = jnp.where(jnp.abs(seg) < 1e-12, 1e-12, seg)
    lo, hi = (-half - p0) / safe, (half - p0) / safe
    # A coordinate that does not change along the segment must lie inside the slab throughout.
    flat_inside = jnp.abs(p0) <= half
    enter = jnp.where(jnp.abs(seg) < 1e-12, jnp.where(flat_inside, -jnp.inf, jnp.inf), jnp.minimum(lo, hi)).max(-1)
    leave = jnp.where(jnp.abs(seg) < 1e-12, jnp.where(flat_inside, jnp.inf, -jnp.inf), jnp.maximum(lo, hi)).min(-1)
    crosses = (enter <= leave) & (leave >= 0) & (enter <= 1)
    return jnp.where(crosses, 0.0, jnp.minimum(jnp.minimum(to_box(p0), to_box(p1)), to_corner))


def _wrap(angle):
    """Angle in (-pi, pi]."""
    return jnp.arctan2(jnp.sin(angle), jnp.cos(angle))


def _wrap_half(angle):
    """Angle modulo pi in (-pi/2, pi/2]: the two finger orientations that grasp the same way."""
    return _wrap(2 * angle) / 2


def _wrap_period(angle, period: float):
    """Angle modulo `period`, in [-period/2, period/2]: the smallest turn to an equivalent yaw."""
    return angle - period * jnp.round(angle / period)
