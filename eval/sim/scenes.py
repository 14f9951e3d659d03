"""MuJoCo scenes for LIBERO tasks, built from their BDDL definitions (`stmerge_eval.sim.bddl`).

Every object and fixture is approximated by primitive geoms (the catalogue below says how);
collisions are boxes against boxes or a plane, the pairs that MJX on CPU does quickly. The robot
is a floating parallel-jaw gripper on a 6-DoF gantry (3 slide + 3 hinge joints servoed by
position actuators, LIBERO's robot base drawn as a pedestal): a Panda arm needs robosuite's
meshes and an operational-space controller, and the gantry gives the same end-effector action
space at a fraction of the cost (see the speed table in docs/scenes.md).

Nothing passes through anything: every object is a free body, and fixtures (cabinets, the stove, the
rack, the caddy, the microwave's body) are static but solid (mocap bodies placed at reset). Every
object collides with the surface, with every other object and with every fixture, moving parts
included; the gripper's finger pads and palm collide with all of them. Two geoms stand for what is
empty space and are left out: a cabinet is one solid box around its drawers, so what goes into a
modelled drawer (or starts in it) does not meet that box, into which the drawer carries it; and the
gripper's wrist above the palm collides with nothing (it reaches into the microwave). Contact pairs
are listed explicitly, and MJX's broad phase (`BROAD_PHASE_PAIRS`) keeps only the box pairs whose
bounding spheres are nearest at each step, so that the cost grows with what is close, not with every
candidate pair (`Env` counts the steps where more pairs overlapped than it keeps). A fixture's moving
part (a cabinet's drawer on a slide joint, the stove's knob or the microwave's door on a hinge:
`Articulation`) is modelled in the tasks whose goal acts on it, or puts something into it while it
starts closed; LIBERO's `Open` / `Close` / `Turnon` / `Turnoff` read its joint. Elsewhere the drawers
are drawn shut on the cabinet and the stove has no knob.

Frames follow LIBERO: the table's centre is the world origin in x-y, its top at z = 0.90 (the floor
scenes of libero_object at z = 0), regions' ranges are x-y boxes in the table frame, the robot
stands at x = -0.66 and the agent-view camera looks back at it from x = +0.66.
"""

from __future__ import annotations

import dataclasses
import functools
import math

from stmerge_eval.sim import bddl


@dataclasses.dataclass(frozen=True)
class Surface:
    """What a task's objects stand on (its BDDL's first fixture), from LIBERO's problem classes, in the surface's
    frame (LIBERO's table offset in x-y removed, so regions' ranges are coordinates): the top's height, its half
    extents (None: the floor), the agentview camera (pos, quat wxyz) and the x where the robot stands."""

    z: float
    half: tuple[float, float] | None
    camera: tuple[tuple[float, float, float], tuple[float, float, float, float]]
    robot_x: float = -0.66


_TABLE_VIEW = ((0.6586131746834771, 0.0, 1.6103500240372423),
               (0.6380177736282349, 0.3048497438430786, 0.30484986305236816, 0.6380177736282349))
_LOW_VIEW = (0.6182166934013367, 0.3432307541370392, 0.3432314395904541, 0.6182177066802979)
SURFACES = {
    "table": Surface(0.90, (0.5, 0.6), _TABLE_VIEW),
    "kitchen_table": Surface(0.90, (0.5, 0.6), _TABLE_VIEW),
    "living_room_table": Surface(0.41, (0.35, 0.8), ((0.6065773716836134, 0.0, 0.96), _LOW_VIEW)),
    # LIBERO's study table stands 0.2 m nearer the robot than the others (offset x -0.2): here the robot moves
    "study_table": Surface(0.867, (0.5, 0.6), _TABLE_VIEW, robot_x=-0.46),
    "floor": Surface(0.0, None, ((0.8965773716836134, 5.216182733499864e-07, 0.65), _LOW_VIEW)),
}
COVERED_SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10")
FINGER_OPEN = 0.055  # each finger's travel: a 0.11 m opening, closed faces touch
TIMESTEP = 0.005  # physics step; LIBERO's 20 Hz control is 10 of them
OBJECT_YAW_JITTER = math.pi / 8  # objects without a yaw range start turned by up to this much
# Box pairs that MJX's broad phase hands to the narrow phase each step: those whose bounding spheres are nearest.
# Chosen from the most pairs whose spheres overlap at once in the experts' episodes (docs/scenes.md): 60 on
# development seeds 0-7, in a scene whose open drawer holds a bowl beside the cabinet's other boxes.
BROAD_PHASE_PAIRS = 64
# Contact slots the solver gets (MJX's max_contact_points: the deepest contacts of the narrow phase), None: every
# contact the narrow phase can make. Chosen on development seeds 0-7 of all 40 tasks (docs/scenes.md): at most 46
# contacts were active at once (`most_contacts`), so 64 slots never all filled and no contact was dropped.
CONTACT_POINTS: int | None = 64
GRIPPER_GEOMS = ("finger_l/pad", "finger_r/pad", "palm")  # what of the gripper collides


@dataclasses.dataclass(frozen=True)
class Shape:
    """A primitive approximation of a LIBERO object. The body origin is the bottom centre.

    kind: "box" (a box), "can" (a cylinder drawn, its bounding box colliding), "disc" (a thin
    cylinder drawn, an inscribed square plate colliding) or "container" (an open box: floor and
    four walls of thickness `wall`). half: half extents (x, y, z) of the bounding box.
    """

    kind: str
    half: tuple[float, float, float]
    rgba: tuple[float, float, float, float]
    mass: float
    approximates: str
    wall: float = 0.0


@dataclasses.dataclass(frozen=True)
class Part:
    """A named region of an object or fixture (`basket_1_contain_region`, `wooden_cabinet_1_top_side`):
    an axis-aligned box in the owner's frame, centre and half extents, its floor at centre z - half z."""

    centre: tuple[float, float, float]
    half: tuple[float, float, float]
    entry: tuple[float, float] | None = None  # the horizontal way in (owner's frame) under a roof; None: from above


Box = tuple[tuple[float, float, float], tuple[float, float, float]]  # centre, half extents


@dataclasses.dataclass(frozen=True)
class Articulation:
    """A fixture's moving part, as LIBERO models it: a drawer on a slide joint or a knob on a hinge.

    Frames: `pivot` is the joint's place in the fixture's frame; `boxes` (they collide: the gripper takes
    `boxes[grip]`, what is put into the part rests on the others) and `part` (the region it carries, None
    if it carries none) are in the moving body's frame, which is the fixture's shifted to `pivot` at q = 0;
    `mount` are static boxes of the fixture drawn with it (a knob's post), in the fixture's frame. The
    fingers hold a handle only as hard as their servos (tens of newtons at most, far less across a thin
    bar), so `damping` is what this gripper can move smoothly, lighter than LIBERO's for its Panda.
    States over the joint position q, literally LIBERO's (`articulated_objects.py`): `states` names the
    predicates (active, inactive), `active` and `inactive` their tests (comparison, threshold). A part
    starts at `inactive_q`, or at `active_q` where the task's init names the active state; the experts
    drive it to `active_q`.
    """

    kind: str  # "slide" | "hinge"
    axis: tuple[float, float, float]
    pivot: tuple[float, float, float]
    range: tuple[float, float]
    boxes: tuple[Box, ...]
    grip: int
    rgba: tuple[float, float, float, float]
    states: tuple[str, str]
    active: tuple[str, float]
    inactive: tuple[str, float]
    active_q: float
    inactive_q: float
    damping: float
    approximates: str
    part: Part | None = None
    mount: tuple[Box, ...] = ()

    def holds(self, state: str, q):
        """Whether LIBERO's predicate `state` (one of `states`) holds at joint position q (array or float)."""
        if state not in self.states:
            raise ValueError(f"a {self.kind} joint has the states {self.states}, not {state!r}")
        op, threshold = self.active if state == self.states[0] else self.inactive
        return {"<": q < threshold, ">": q > threshold, ">=": q >= threshold}[op]


def _drawer(z: float, rgba: tuple[float, float, float, float]) -> Articulation:
    """A cabinet's drawer whose front's centre is `z` above the cabinet's bottom: a tray inside the cabinet
    that slides out of its front (+x) by up to 16 cm; q < 0 is out, as in LIBERO."""
    floor = z - 0.023
    return Articulation(
        kind="slide", axis=(-1.0, 0.0, 0.0), pivot=(0.0, 0.0, 0.0), range=(-0.16, 0.01),
        boxes=(((0.124, 0.0, z), (0.006, 0.045, 0.006)),  # the handle bar, 2.2 cm off the front
               ((0.0915, 0.0, z), (0.0025, 0.11, 0.028)),  # the front
               ((0.0, 0.0, floor), (0.085, 0.105, 0.004)),  # the tray's floor and walls
               ((0.0, 0.101, z), (0.085, 0.004, 0.02)), ((0.0, -0.101, z), (0.085, 0.004, 0.02)),
               ((-0.083, 0.0, z), (0.004, 0.105, 0.02))),
        grip=0, rgba=rgba, states=("Open", "Close"), active=("<", -0.14), inactive=(">", 0.0),
        active_q=-0.155, inactive_q=0.005, damping=4.0,
        approximates="drawer: a tray on a 16-cm slide with a bar handle (LIBERO: Open at q < -0.14, Close at q > 0)",
        part=Part((0.0, 0.0, floor + 0.004 + 0.03), (0.08, 0.1, 0.03)))


@dataclasses.dataclass(frozen=True)
class FixtureShape:
    """A fixture: static boxes (centre, half extents) in its frame, origin at its bottom centre; its moving
    parts by the name LIBERO's predicates give them (a cabinet's drawers by their regions)."""

    boxes: tuple[Box, ...]
    rgba: tuple[float, float, float, float]
    parts: dict[str, Part]
    approximates: str
    accents: tuple = ()  # drawn-only boxes (centre, half, rgba): burners, handles
    moving: dict[str, Articulation] = dataclasses.field(default_factory=dict)


def _cabinet(rgba, drawer_rgba, approximates: str) -> FixtureShape:
    """A cabinet of three drawers (LIBERO's wooden and white ones): a box with the drawer fronts drawn on its
    front (+x), each drawer a moving part by its region's name where a task needs it."""
    fronts = (0.185, 0.11, 0.035)  # the drawers' fronts' centres above the bottom: top, middle, bottom
    return FixtureShape(
        boxes=(((0.0, 0.0, 0.11), (0.09, 0.13, 0.11)),), rgba=rgba,
        parts={"top_side": Part((0.0, 0.0, 0.24), (0.08, 0.12, 0.02)),
               "top_region": Part((0.17, 0.0, 0.17), (0.075, 0.1, 0.035)),
               "middle_region": Part((0.0, 0.0, 0.1), (0.07, 0.11, 0.03)),
               "bottom_region": Part((0.0, 0.0, 0.035), (0.07, 0.11, 0.03))},
        approximates=f"{approximates}; drawer fronts drawn; an open top drawer is a tray 12 cm out",
        accents=tuple(((0.091, 0.0, z), (0.002, 0.11, 0.028), drawer_rgba) for z in fronts),
        moving={name: _drawer(z, drawer_rgba) for name, z in zip(("top_region", "middle_region", "bottom_region"),
                                                                fronts)})


_WOOD = (0.55, 0.38, 0.22, 1.0)
OBJECTS: dict[str, Shape] = {
    "akita_black_bowl": Shape("container", (0.04, 0.04, 0.022), (0.08, 0.08, 0.09, 1), 0.15,
                              "square open bowl, 8 cm wide, 4.4 cm tall", wall=0.006),
    "glazed_rim_porcelain_ramekin": Shape("box", (0.035, 0.035, 0.02), (0.93, 0.9, 0.8, 1), 0.12,
                                          "solid square dish, 7 cm wide, 4 cm tall"),
    "plate": Shape("disc", (0.075, 0.075, 0.006), (0.85, 0.85, 0.92, 1), 0.2, "disc 15 cm across, 1.2 cm thick"),
    "cookies": Shape("box", (0.04, 0.07, 0.025), (0.8, 0.15, 0.12, 1), 0.1, "box 8 x 14 x 5 cm"),
    "basket": Shape("container", (0.09, 0.12, 0.04), (0.62, 0.45, 0.25, 1), 0.5,
                    "open box 18 x 24 x 8 cm", wall=0.008),
    # Light: at 0.4 kg it crept about 3 cm down through the fingers (soft contacts) in a second's carry and the
    # expert dropped it in 32 of the 100 episodes of its two tasks; at 0.2 kg, taken by its top (the palm clears
    # it), it slipped out of them in 2 of 8 development episodes of "on top of the cabinet".
    "wine_bottle": Shape("can", (0.032, 0.032, 0.13), (0.1, 0.35, 0.15, 1), 0.1, "cylinder r 3.2 cm, 26 cm tall"),
    "cream_cheese": Shape("box", (0.02, 0.03, 0.018), (0.75, 0.85, 0.95, 1), 0.08, "box 4 x 6 x 3.6 cm"),
    "tomato_sauce": Shape("can", (0.03, 0.03, 0.06), (0.85, 0.1, 0.05, 1), 0.2, "cylinder r 3 cm, 12 cm tall"),
    "milk": Shape("box", (0.03, 0.03, 0.075), (0.95, 0.95, 0.98, 1), 0.2, "carton 6 x 6 x 15 cm"),
    "butter": Shape("box", (0.025, 0.045, 0.018), (0.98, 0.9, 0.35, 1), 0.1, "box 5 x 9 x 3.6 cm"),
    "salad_dressing": Shape("can", (0.028, 0.028, 0.07), (0.55, 0.8, 0.3, 1), 0.2, "cylinder r 2.8 cm, 14 cm tall"),
    "alphabet_soup": Shape("can", (0.033, 0.033, 0.05), (0.95, 0.5, 0.1, 1), 0.2, "cylinder r 3.3 cm, 10 cm tall"),
    "bbq_sauce": Shape("can", (0.028, 0.028, 0.07), (0.35, 0.18, 0.08, 1), 0.2, "cylinder r 2.8 cm, 14 cm tall"),
    "chocolate_pudding": Shape("box", (0.03, 0.04, 0.022), (0.45, 0.25, 0.15, 1), 0.1, "box 6 x 8 x 4.4 cm"),
    "ketchup": Shape("can", (0.026, 0.026, 0.075), (1.0, 0.0, 0.2, 1), 0.2, "cylinder r 2.6 cm, 15 cm tall"),
    "orange_juice": Shape("box", (0.03, 0.03, 0.075), (1.0, 0.65, 0.0, 1), 0.2, "carton 6 x 6 x 15 cm"),
    # libero_10's; a mug's handle is left out (the fingers take its body)
    "porcelain_mug": Shape("can", (0.038, 0.038, 0.045), (0.96, 0.96, 0.96, 1), 0.2, "cylinder r 3.8 cm, 9 cm tall"),
    "white_yellow_mug": Shape("can", (0.038, 0.038, 0.045), (0.98, 0.86, 0.3, 1), 0.2,
                              "cylinder r 3.8 cm, 9 cm tall (yellow)"),
    "red_coffee_mug": Shape("can", (0.038, 0.038, 0.045), (0.7, 0.08, 0.08, 1), 0.2, "cylinder r 3.8 cm, 9 cm tall"),
    "moka_pot": Shape("can", (0.035, 0.035, 0.065), (0.62, 0.62, 0.66, 1), 0.25, "cylinder r 3.5 cm, 13 cm tall"),
    "chefmate_8_frypan": Shape("disc", (0.1, 0.1, 0.02), (0.15, 0.15, 0.16, 1), 0.5, "disc 20 cm across, 4 cm thick"),
    # LIBERO's collision box, standing as there. Light: the fingers' servos squeeze a 2.9-cm book with ~2 N each
    # (a can with twice that), and at 0.2 kg it slid 3 cm down through them in a carry.
    "black_book": Shape("box", (0.0145, 0.055, 0.067), (0.12, 0.12, 0.16, 1), 0.08, "book 2.9 x 11 x 13.4 cm, upright"),
}
OBJECT_PARTS = {"basket": {"contain_region": Part((0.0, 0.0, 0.045), (0.082, 0.112, 0.045))}}

FIXTURES: dict[str, FixtureShape] = {
    "wooden_cabinet": _cabinet(_WOOD, (0.45, 0.3, 0.17, 1), "box 18 x 26 x 22 cm"),
    # LIBERO's white cabinet is 24 x 19 x 22 cm with the same three drawers: here the wooden one's shape
    "white_cabinet": _cabinet((0.93, 0.93, 0.91, 1), (0.8, 0.8, 0.82, 1), "white box 18 x 26 x 22 cm"),
    "flat_stove": FixtureShape(
        boxes=(((0.0, 0.0, 0.015), (0.1, 0.1, 0.015)),), rgba=(0.25, 0.25, 0.27, 1),
        parts={"cook_region": Part((0.0, 0.0, 0.06), (0.075, 0.075, 0.03))},  # LIBERO's site: 15 x 15 cm
        approximates="slab 20 x 20 x 3 cm with a burner drawn",
        accents=(((0.0, 0.0, 0.031), (0.05, 0.05, 0.001), (0.7, 0.15, 0.1, 1)),),
        moving={"button": Articulation(
            kind="hinge", axis=(0.0, 0.0, 1.0), pivot=(0.13, 0.0, 0.02), range=(-0.005, 2.1),
            boxes=(((0.0, 0.0, 0.013), (0.007, 0.022, 0.012)),), grip=0, rgba=(0.85, 0.85, 0.88, 1),
            states=("Turnon", "Turnoff"), active=(">=", 0.5), inactive=("<", 0.0), active_q=0.9, inactive_q=-0.003,
            damping=0.005, mount=(((0.13, 0.0, 0.01), (0.01, 0.01, 0.01)),),
            approximates="knob: a bar 1.4 x 4.4 cm on a post beside the slab (away from the robot), turning about "
                         "the vertical (LIBERO: Turnon at q >= 0.5, Turnoff at q < 0)")}),
    # LIBERO's desk caddy (collision boxes of desk_caddy.xml, rounded): a tray 13 x 42 cm of three bays, the middle
    # one split by a low wall into a back and a front compartment; its front wall is low
    "desk_caddy": FixtureShape(
        boxes=(((0.0, 0.0, 0.006), (0.067, 0.21, 0.006)),  # floor
               ((0.064, 0.0, 0.085), (0.004, 0.21, 0.08)), ((-0.064, 0.0, 0.04), (0.004, 0.21, 0.035)),  # back, front
               ((0.0, 0.206, 0.085), (0.06, 0.004, 0.08)), ((0.0, -0.206, 0.085), (0.06, 0.004, 0.08)),  # sides
               ((0.0, 0.068, 0.085), (0.06, 0.003, 0.08)), ((0.0, -0.068, 0.085), (0.06, 0.003, 0.08)),  # bays
               ((0.0, 0.0, 0.055), (0.003, 0.065, 0.043))),  # the middle bay's back / front wall
        rgba=(0.3, 0.42, 0.55, 1),
        parts={"back_contain_region": Part((0.032, 0.0, 0.072), (0.026, 0.062, 0.06)),
               "front_contain_region": Part((-0.032, 0.0, 0.048), (0.026, 0.062, 0.036)),
               "right_contain_region": Part((0.0, -0.137, 0.072), (0.056, 0.062, 0.06)),
               "left_contain_region": Part((0.0, 0.137, 0.072), (0.056, 0.062, 0.06))},
        approximates="tray 13 x 42 x 16.5 cm of three bays, the middle one split into back and front (5 cm each)"),
    # LIBERO's microwave (microwave.xml's collision boxes): its door on the front (-y), hinged at the left
    "microwave": FixtureShape(
        boxes=(((-0.158, 0.0115, 0.0935), (0.0145, 0.0995, 0.0935)), ((0.118, 0.0115, 0.0935), (0.0545, 0.0995, 0.0935)),
               ((-0.0405, 0.0955, 0.0935), (0.1035, 0.015, 0.0935)), ((-0.04, -0.0035, 0.1775), (0.1035, 0.0845, 0.0095)),
               ((-0.04, -0.004, 0.012), (0.1035, 0.084, 0.012)), ((0.13, -0.0985, 0.0935), (0.0425, 0.012, 0.0935))),
        rgba=(0.82, 0.82, 0.85, 1),
        parts={"heating_region": Part((-0.04, -0.004, 0.084), (0.095, 0.078, 0.06), entry=(0.0, -1.0)),
               "top_side": Part((-0.02, 0.01, 0.197), (0.1, 0.08, 0.01))},
        approximates="box 35 x 20 x 19 cm, open at the front: a cavity 21 x 17 x 14 cm beside a control panel",
        moving={"door": Articulation(
            kind="hinge", axis=(0.0, 0.0, 1.0), pivot=(-0.1725, -0.088, 0.096), range=(-2.094, 0.0),
            boxes=(((0.2375, -0.054, 0.0), (0.01, 0.01, 0.065)),  # the handle, a vertical bar
                   ((0.1295, -0.013, 0.0), (0.1295, 0.012, 0.0925)),  # the door
                   ((0.2375, -0.0375, 0.055), (0.008, 0.0165, 0.008)), ((0.2375, -0.0375, -0.055), (0.008, 0.0165, 0.008))),
            grip=0, rgba=(0.25, 0.25, 0.28, 1), states=("Open", "Close"), active=("<", -1.3), inactive=(">", -0.005),
            active_q=-1.75, inactive_q=-0.001, damping=0.05,
            approximates="door: a panel 26 x 18.5 cm on a vertical hinge with a bar handle (LIBERO: Open at q < -1.3, "
                         "Close at q > -0.005)")}),
    "wine_rack": FixtureShape(
        # Lower than the cabinet's middle drawer: libero_goal's layout puts the rack 29 cm in front of the
        # cabinet, in the way of that drawer pulled open (16 cm) and of the fingers pulling it, which pass over it.
        boxes=(((0.0, 0.0, 0.0375), (0.07, 0.1, 0.0375)),), rgba=(0.4, 0.26, 0.14, 1),
        parts={"top_region": Part((0.0, 0.0, 0.105), (0.05, 0.08, 0.03))},
        approximates="block 14 x 20 x 7.5 cm, below the cabinet's middle drawer; the bottle stands on its top"),
}
_DRAWER_TRAY = (((0.17, 0.0, 0.13), (0.08, 0.11, 0.005)), ((0.25, 0.0, 0.15), (0.005, 0.11, 0.02)),
                ((0.17, 0.105, 0.15), (0.08, 0.005, 0.02)), ((0.17, -0.105, 0.15), (0.08, 0.005, 0.02)))


class SceneError(ValueError):
    """A task this scene builder does not cover, with the reason."""


@dataclasses.dataclass(frozen=True)
class Placement:
    """How one body is placed at reset: on a table region (x-y box and yaw range), on top of another
    entity, or in/on a part of one. Resolved in order, so supports are placed before what they hold."""

    entity: str
    kind: str  # "region" | "on_entity" | "in_part"
    box: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    yaw: tuple[float, float] = (0.0, 0.0)
    support: str = ""
    part: str = ""


def _shape_geoms(shape: Shape) -> list[tuple[str, tuple, tuple, bool]]:
    """(type, size, pos, collides) of the geoms of an object, in its bottom-centre frame."""
    hx, hy, hz = shape.half
    if shape.kind == "box":
        return [("box", (hx, hy, hz), (0, 0, hz), True)]
    if shape.kind == "can":
        return [("box", (hx, hy, hz), (0, 0, hz), True), ("cylinder", (hx, hz), (0, 0, hz), False)]
    if shape.kind == "disc":
        side = hx / math.sqrt(2) * 1.2
        return [("box", (side, side, hz), (0, 0, hz), True), ("cylinder", (hx, hz), (0, 0, hz), False)]
    # the walls stand on the floor, so that only the floor touches what the container rests on (4 contacts, not 20)
    w, up = shape.wall / 2, hz - shape.wall / 2
    z = shape.wall + up
    return [("box", (hx, hy, w), (0, 0, w), True),
            ("box", (w, hy, up), (hx - w, 0, z), True), ("box", (w, hy, up), (-hx + w, 0, z), True),
            ("box", (hx - 2 * w, w, up), (0, hy - w, z), True), ("box", (hx - 2 * w, w, up), (0, -hy + w, z), True)]


def _fmt(values) -> str:
    return " ".join(f"{v:.6g}" for v in values)


@dataclasses.dataclass(frozen=True)
class Scene:
    """A task's scene: the MJCF text and what the simulation, predicates and experts need from it."""

    task: bddl.Task
    surface: str  # a `SURFACES` name
    xml: str
    placements: tuple[Placement, ...]
    dynamic: tuple[str, ...]  # every object (free joints): the moved ones first, in qpos order after the gripper's 8
    props: tuple[str, ...]  # the fixtures (mocap bodies), in mocap order
    open_drawer: bool
    articulated: tuple[tuple[str, str], ...] = ()  # (fixture, moving part) with a joint, in qpos order

    @property
    def moved(self) -> tuple[str, ...]:
        """The objects the goal moves (its On / In predicates' first arguments), in its order: `dynamic`'s first."""
        return tuple(dict.fromkeys(p[1] for p in self.task.goal if p[0] in ("On", "In")))

    @property
    def surface_z(self) -> float:
        return SURFACES[self.surface].z

    @functools.cached_property
    def mj_model(self):
        import mujoco

        return mujoco.MjModel.from_xml_string(self.xml)

    def entity_category(self, name: str) -> str:
        return self.task.objects.get(name) or self.task.fixtures[name]

    def half(self, name: str) -> tuple[float, float, float]:
        """Half extents of an object's bounding box."""
        return OBJECTS[self.task.objects[name]].half

    def footprint(self, name: str) -> tuple[float, float]:
        """Half extents in x-y of an entity's bounding box about its origin, in its own frame (fixtures: their
        boxes and moving parts at q = 0)."""
        category = self.entity_category(name)
        if category in OBJECTS:
            return OBJECTS[category].half[:2]
        fixture = FIXTURES[category]
        boxes = list(fixture.boxes) + [((a.pivot[0] + c[0], a.pivot[1] + c[1], 0.0), h)
                                       for a in fixture.moving.values() for c, h in a.boxes]
        return (max(abs(c[0]) + h[0] for c, h in boxes), max(abs(c[1]) + h[1] for c, h in boxes))

    def height(self, name: str) -> float:
        """Height of an entity's top above its origin (for placing things on it)."""
        category = self.entity_category(name)
        if category in OBJECTS:
            return 2 * OBJECTS[category].half[2]
        return max(c[2] + h[2] for c, h in FIXTURES[category].boxes)

    def part(self, owner: str, part: str) -> Part:
        """A named region of an entity, in the frame of the body that carries it (`part_body`)."""
        category = self.entity_category(owner)
        if (owner, part) in self.articulated and FIXTURES[category].moving[part].part is not None:
            return FIXTURES[category].moving[part].part
        parts = FIXTURES[category].parts if category in FIXTURES else OBJECT_PARTS.get(category, {})
        if part not in parts:
            raise SceneError(f"{self.task.name}: {category} has no part {part!r} (known: {sorted(parts)})")
        return parts[part]

    def part_body(self, owner: str, part: str) -> str:
        """The body that carries a part: a moving part's own (`<fixture>/<part>`, e.g. a drawer) or its owner."""
        return f"{owner}/{part}" if (owner, part) in self.articulated else owner

    def articulation(self, fixture: str, name: str) -> Articulation:
        return FIXTURES[self.entity_category(fixture)].moving[name]

    def initial_q(self, fixture: str, name: str) -> float:
        """A moving part's joint position at reset: active where the task's init says so, else inactive."""
        art = self.articulation(fixture, name)
        active = any(p[0] == art.states[0] and moving_part(self.task, p[1]) == (fixture, name) for p in self.task.init)
        return art.active_q if active else art.inactive_q


def moving_part(task: bddl.Task, arg: str) -> tuple[str, str] | None:
    """(fixture, moving part) that a predicate's argument names, if its fixture models one: a part by its
    region (wooden_cabinet_1_top_region) or the fixture itself when it has exactly one (flat_stove_1)."""
    kind, owner, part = task.resolve(arg)
    fixture = FIXTURES.get(task.fixtures.get(owner, ""))
    if fixture is None:
        return None
    if kind == "fixture":
        return (owner, next(iter(fixture.moving))) if len(fixture.moving) == 1 else None
    return (owner, part) if part in fixture.moving else None


def _articulated(task: bddl.Task) -> tuple[tuple[str, str], ...]:
    """The moving parts a task needs: those its goal sets a state of, and those it puts something into while
    they start closed (the expert opens them first)."""
    opened = {moving_part(task, p[1]) for p in task.init if p[0] == "Open"}
    out = []
    for pred in task.goal:
        target = moving_part(task, pred[1] if pred[0] not in ("On", "In") else pred[2])
        if target is not None and (pred[0] not in ("On", "In") or target not in opened):
            out.append(target)
    return tuple(dict.fromkeys(out))


def _check_covered(task: bddl.Task) -> None:
    if task.suite not in COVERED_SUITES:
        raise SceneError(f"{task.name}: suite {task.suite!r} is not covered; covered: {COVERED_SUITES}")
    for pred in (*task.init, *task.goal):
        if pred[0] in ("On", "In"):
            continue
        target = moving_part(task, pred[1])
        if target is None or pred[0] not in FIXTURES[task.fixtures[target[0]]].moving[target[1]].states:
            raise SceneError(f"{task.name}: {pred} names a moving part that the scenes do not model")
    for category in (*task.objects.values(), *task.fixtures.values()):
        if category not in OBJECTS and category not in FIXTURES and category not in SURFACES:
            raise SceneError(f"{task.name}: no approximation for {category!r}")


def _placements(task: bddl.Task, surface: str) -> tuple[Placement, ...]:
    pending = {}
    for pred in task.init:
        if pred[0] not in ("On", "In"):
            continue
        _, name, where = pred
        kind, owner, part = task.resolve(where)
        if kind == "region" and owner == next(iter(task.fixtures)) and task.fixtures[owner] == surface:
            region = task.regions[part]
            yaw = region.yaw_rotation[0] if region.yaw_rotation else (
                (-OBJECT_YAW_JITTER, OBJECT_YAW_JITTER) if name in task.objects else (0.0, 0.0))
            pending[name] = Placement(name, "region", box=region.ranges[0], yaw=yaw)
        elif kind in ("object", "fixture"):
            pending[name] = Placement(name, "on_entity", support=owner)
        else:  # a part of a fixture or object: a declared region without ranges, or a model part
            pending[name] = Placement(name, "in_part", support=owner, part=part)
    missing = [n for n in (*task.objects, *(f for f, c in task.fixtures.items() if c not in SURFACES))
               if n not in pending]
    if missing:
        raise SceneError(f"{task.name}: no initial placement for {missing}")
    ordered, placed = [], {n for n, c in task.fixtures.items() if c in SURFACES}
    while pending:
        ready = [p for p in pending.values() if p.kind == "region" or p.support in placed]
        if not ready:
            raise SceneError(f"{task.name}: circular placement among {sorted(pending)}")
        for p in ready:
            ordered.append(p)
            placed.add(p.entity)
            del pending[p.entity]
    return tuple(ordered)


def build_scene(task: bddl.Task) -> Scene:
    """The scene of a covered task; raises SceneError for one that is not covered."""
    _check_covered(task)
    surfaces = [c for c in task.fixtures.values() if c in SURFACES]
    if len(surfaces) != 1 or task.fixtures[next(iter(task.fixtures))] not in SURFACES:
        raise SceneError(f"{task.name}: expected the table or the floor as first fixture, got {task.fixtures}")
    surface = surfaces[0]
    placements = _placements(task, surface)
    moved = tuple(dict.fromkeys(p[1] for p in task.goal if p[0] in ("On", "In")))
    dynamic = moved + tuple(p.entity for p in placements if p.entity in task.objects and p.entity not in moved)
    props = tuple(p.entity for p in placements if p.entity not in task.objects)
    articulated = _articulated(task)
    # A drawer that starts open and that no goal acts on is a static tray in front of the cabinet.
    open_drawer = any(p[0] == "Open" and p[1].endswith("_top_region") and moving_part(task, p[1]) not in articulated
                      for p in task.init)
    if any(p[0] == "Open" and moving_part(task, p[1]) not in articulated and not p[1].endswith("_top_region")
           for p in task.init):
        raise SceneError(f"{task.name}: only the top drawer can start open without a goal that acts on it")
    # Joints are numbered in body order: the gripper's, then the props' moving parts, then the free joints.
    articulated = tuple(a for prop in props for a in articulated if a[0] == prop)
    scene = Scene(task, surface, "", placements, dynamic, props, open_drawer, articulated)
    return dataclasses.replace(scene, xml=_mjcf(scene))


def _mjcf(scene: Scene) -> str:
    task, z0 = scene.task, scene.surface_z
    geoms_of: dict[str, list[str]] = {}  # entity -> names of its colliding geoms (its moving parts' included)
    boxes_of: dict[str, list[str]] = {}  # fixture -> the geoms of its body's boxes (not an open drawer's tray)

    def body_geoms(entity: str, lines: list[str]) -> None:
        category = scene.entity_category(entity)
        names = geoms_of.setdefault(entity, [])
        if category in OBJECTS:
            shape = OBJECTS[category]
            drawn_apart = shape.kind in ("can", "disc")  # a cylinder is drawn, its box collides unseen
            for i, (gtype, size, pos, collides) in enumerate(_shape_geoms(shape)):
                name = f"{entity}/g{i}"
                role = f'name="{name}"' if collides else 'contype="0" conaffinity="0" group="1"'
                rgba = shape.rgba[:3] + (0.0,) if collides and drawn_apart else shape.rgba
                mass = shape.mass / 5 if shape.kind == "container" else (0 if not collides else shape.mass)
                lines.append(f'<geom {role} type="{gtype}" size="{_fmt(size)}" pos="{_fmt(pos)}" '
                             f'rgba="{_fmt(rgba)}" mass="{mass:.4g}"/>')
                if collides:
                    names.append(name)
            return
        fixture = FIXTURES[category]
        boxes = fixture.boxes + (_DRAWER_TRAY if category.endswith("_cabinet") and scene.open_drawer else ())
        for i, (pos, size) in enumerate(boxes):
            name = f"{entity}/g{i}"
            lines.append(f'<geom name="{name}" type="box" size="{_fmt(size)}" pos="{_fmt(pos)}" '
                         f'rgba="{_fmt(fixture.rgba)}"/>')
            names.append(name)
        boxes_of[entity] = names[:len(fixture.boxes)]
        for pos, size, rgba in fixture.accents:
            lines.append(f'<geom type="box" size="{_fmt(size)}" pos="{_fmt(pos)}" rgba="{_fmt(rgba)}" '
                         f'contype="0" conaffinity="0" group="1"/>')
        for owner, name in scene.articulated:
            if owner != entity:
                continue
            art = fixture.moving[name]
            for pos, size in art.mount:
                lines.append(f'<geom type="box" size="{_fmt(size)}" pos="{_fmt(pos)}" rgba="{_fmt(art.rgba)}" '
                             f'contype="0" conaffinity="0" group="1"/>')
            lines.append(f'<body name="{entity}/{name}" pos="{_fmt(art.pivot)}">')
            lines.append(f'<joint name="{entity}/{name}" type="{art.kind}" axis="{_fmt(art.axis)}" '
                         f'range="{_fmt(art.range)}" damping="{art.damping:g}" armature="0.0001"/>')
            for i, (pos, size) in enumerate(art.boxes):
                gname = f"{entity}/{name}/g{i}"
                lines.append(f'<geom name="{gname}" type="box" size="{_fmt(size)}" pos="{_fmt(pos)}" '
                             f'rgba="{_fmt(art.rgba)}" mass="0.05"/>')
                names.append(gname)
            lines.append("</body>")

    world: list[str] = []
    for entity in scene.props:
        world.append(f'<body name="{entity}" mocap="true" pos="0 0 -1">')
        body_geoms(entity, world)
        world.append("</body>")
    for entity in scene.dynamic:
        world.append(f'<body name="{entity}" pos="0 0 -1"><freejoint name="{entity}/free"/>')
        body_geoms(entity, world)
        world.append("</body>")

    # Everything that moves meets everything: objects, the gripper's pads and palm, the surface, the fixtures and
    # their moving parts (fixtures do not meet each other: they do not move). What goes into a modelled drawer, or
    # starts in one, does not meet its cabinet's box, which stands for the drawers' space too.
    drawered = {}  # object -> the cabinets whose box it does not meet
    for pred in (*task.init, *task.goal):
        target = moving_part(task, pred[2]) if pred[0] in ("On", "In") else None
        if target in scene.articulated and scene.articulation(*target).kind == "slide":
            drawered.setdefault(pred[1], set()).add(target[0])
    object_geoms = [g for o in scene.dynamic for g in geoms_of[o]]
    pairs = [("surface", g) for g in (*GRIPPER_GEOMS, *object_geoms)]
    pairs += [(h, g) for h in GRIPPER_GEOMS for g in (*object_geoms, *(g for f in scene.props for g in geoms_of[f]))]
    for i, a in enumerate(scene.dynamic):
        pairs += [(g, h) for b in scene.dynamic[i + 1:] for g in geoms_of[a] for h in geoms_of[b]]
        for f in scene.props:
            solid = [g for g in geoms_of[f] if not (f in drawered.get(a, ()) and g in boxes_of[f])]
            pairs += [(g, h) for g in geoms_of[a] for h in solid]
    pair_xml = "\n".join(f'<pair geom1="{a}" geom2="{b}"/>' for a, b in dict.fromkeys(pairs))

    surface = SURFACES[scene.surface]
    cam_pos, cam_quat = surface.camera
    table = top = ""
    if surface.half is not None:
        hx, hy = surface.half
        top = (f'<geom name="surface" type="plane" size="{hx:g} {hy:g} 0.01" pos="0 0 {z0:g}" '
               f'rgba="0.72 0.6 0.45 1"/>')
        table = (f'<geom type="box" size="{hx:g} {hy:g} 0.025" pos="0 0 {z0 - 0.026}" rgba="0.72 0.6 0.45 1" '
                 f'contype="0" conaffinity="0"/>'
                 + "".join(f'<geom type="box" size="0.025 0.025 {(z0 - 0.05) / 2:.4f}" '
                           f'pos="{sx * (hx - 0.05):g} {sy * (hy - 0.05):g} {(z0 - 0.05) / 2:.4f}" '
                           f'rgba="0.45 0.35 0.25 1" contype="0" conaffinity="0"/>' for sx in (-1, 1) for sy in (-1, 1)))
    contact_cap = "" if CONTACT_POINTS is None else f'<numeric name="max_contact_points" data="{CONTACT_POINTS}"/>'
    home_z = z0 + 0.35  # above the tallest object (the wine bottle, 26 cm)
    home_x, robot_x = surface.robot_x + 0.46, surface.robot_x  # the gantry reaches 0.21 to 1.11 m from its base
    return f"""<mujoco model="{task.name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{TIMESTEP}" iterations="6" ls_iterations="8" integrator="implicitfast" cone="pyramidal">
    <flag warmstart="enable"/>
  </option>
  <visual><global offwidth="1024" offheight="1024"/><quality shadowsize="0"/>
    <headlight ambient="0.45 0.45 0.45" diffuse="0.5 0.5 0.5" specular="0.05 0.05 0.05"/></visual>
  <custom><numeric name="max_geom_pairs" data="{BROAD_PHASE_PAIRS}"/>{contact_cap}</custom>
  <default><geom contype="0" conaffinity="0" friction="1.2 0.01 0.001" solref="0.01 1"/>
    <pair friction="1.2 1.2 0.01 0.001 0.001" solref="0.01 1"/></default>
  <worldbody>
    <light pos="0 0 3" dir="0 0 -1" castshadow="false" diffuse="0.4 0.4 0.4"/>
    <geom name="{'floor' if surface.half is not None else 'surface'}" type="plane" size="3 3 0.1" rgba="0.55 0.55 0.58 1"/>
    {top}
    {table}
    <geom type="cylinder" size="0.09 {(z0 + 0.35) / 2:.4f}" pos="{robot_x:g} 0 {(z0 + 0.35) / 2:.4f}"
          rgba="0.9 0.9 0.92 1" contype="0" conaffinity="0"/>
    <camera name="agentview" pos="{_fmt(cam_pos)}" quat="{_fmt(cam_quat)}" fovy="45"/>
    <body name="gripper" pos="0 0 0" gravcomp="1">
      <joint name="x" type="slide" axis="1 0 0" range="{robot_x + 0.21:g} {robot_x + 1.11:g}" damping="90" armature="0.5"/>
      <joint name="y" type="slide" axis="0 1 0" range="-0.5 0.5" damping="90" armature="0.5"/>
      <joint name="z" type="slide" axis="0 0 1" range="{z0 - 0.02:.3f} {z0 + 0.6:.3f}" damping="90" armature="0.5"/>
      <joint name="yaw" type="hinge" axis="0 0 1" range="-3.2 3.2" damping="3" armature="0.02"/>
      <joint name="pitch" type="hinge" axis="0 1 0" range="-0.8 0.8" damping="3" armature="0.02"/>
      <joint name="roll" type="hinge" axis="1 0 0" range="-0.8 0.8" damping="3" armature="0.02"/>
      <site name="grip" pos="0 0 0" size="0.004" rgba="1 0 0 0"/>
      <geom name="palm" type="box" size="0.02 0.07 0.012" pos="0 0 0.042" rgba="0.2 0.2 0.22 1" mass="0.3"/>
      <geom type="cylinder" size="0.03 0.2" pos="0 0 0.25" rgba="0.9 0.9 0.92 1" mass="0.2"/>
      <camera name="wrist" pos="0.04 0 0.065" xyaxes="0 -1 0 1 0 0.3" fovy="75"/>
      <body name="finger_l" gravcomp="1">
        <joint name="finger_l" type="slide" axis="0 1 0" range="0 {FINGER_OPEN}" damping="4" armature="0.01"/>
        <geom name="finger_l/pad" type="box" size="0.012 0.006 0.03" pos="0 0.006 0.005" rgba="0.3 0.3 0.32 1"
              mass="0.05"/>
      </body>
      <body name="finger_r" gravcomp="1">
        <joint name="finger_r" type="slide" axis="0 -1 0" range="0 {FINGER_OPEN}" damping="4" armature="0.01"/>
        <geom name="finger_r/pad" type="box" size="0.012 0.006 0.03" pos="0 -0.006 0.005" rgba="0.3 0.3 0.32 1"
              mass="0.05"/>
      </body>
    </body>
    {chr(10).join(world)}
  </worldbody>
  <contact>
{pair_xml}
  </contact>
  <actuator>
    <position joint="x" kp="3000" forcerange="-60 60"/>
    <position joint="y" kp="3000" forcerange="-60 60"/>
    <position joint="z" kp="3000" forcerange="-60 60"/>
    <position joint="yaw" kp="40" forcerange="-8 8"/>
    <position joint="pitch" kp="40" forcerange="-8 8"/>
    <position joint="roll" kp="40" forcerange="-8 8"/>
    <position joint="finger_l" kp="150" forcerange="-12 12"/>
    <position joint="finger_r" kp="150" forcerange="-12 12"/>
  </actuator>
  <keyframe><key name="home" qpos="{_fmt((home_x, 0.0, home_z, 0, 0, 0, FINGER_OPEN, FINGER_OPEN)
                                            + tuple(scene.initial_q(*a) for a in scene.articulated)
                                            + (0, 0, -1, 1, 0, 0, 0) * len(scene.dynamic))}"
    ctrl="{_fmt((home_x, 0.0, home_z, 0, 0, 0, FINGER_OPEN, FINGER_OPEN))}"/></keyframe>
</mujoco>
"""



@functools.cache
def covered_tasks() -> tuple[bddl.Task, ...]:
    """Every task of the covered suites that the scenes model, in suite and file order."""
    out = []
    for suite in COVERED_SUITES:
        for task in bddl.load_suite(suite):
            try:
                _check_covered(task)
            except SceneError:
                continue
            out.append(task)
    return tuple(out)


def get_task(suite: str, name: str) -> bddl.Task:
    """A covered task by suite and file name (or its index in the suite's covered list)."""
    if suite not in COVERED_SUITES:
        raise ValueError(f"unknown or uncovered suite {suite!r}: covered suites are {COVERED_SUITES}")
    tasks = [t for t in covered_tasks() if t.suite == suite]
    for i, task in enumerate(tasks):
        if name in (task.name, str(i)):
            return task
    raise ValueError(f"{suite} has no covered task {name!r}; covered: {[t.name for t in tasks]}")



def catalogue_markdown() -> str:
    """The docs' table of how each LIBERO object and fixture of the covered tasks is drawn."""
    kinds = {"box": "box", "can": "cylinder (box collision)", "disc": "disc (square collision)",
             "container": "open box (floor + 4 walls)"}
    lines = ["| LIBERO category | approximation | colour (RGB) | mass |", "|---|---|---|---|"]
    for name, shape in OBJECTS.items():
        rgb = ", ".join(f"{c:.2f}" for c in shape.rgba[:3])
        lines.append(f"| {name} | {kinds[shape.kind]}: {shape.approximates} | {rgb} | {shape.mass:g} kg |")
    for name, fixture in FIXTURES.items():
        rgb = ", ".join(f"{c:.2f}" for c in fixture.rgba[:3])
        lines.append(f"| {name} (fixture) | static: {fixture.approximates} | {rgb} | - |")
        for part, art in fixture.moving.items():
            rgb = ", ".join(f"{c:.2f}" for c in art.rgba[:3])
            lines.append(f"| {name}: {part} (moving part) | {art.kind} joint, {art.approximates} | {rgb} | - |")
    return "\n".join(lines) + "\n"
