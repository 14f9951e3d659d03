"""LIBERO's goal predicates evaluated on MJX state, as LIBERO defines them.

- `On(a, b)`, b an object: b's origin no higher than a's, a and b in contact, their origins
  closer than 0.03 m horizontally (LIBERO's `check_ontop`).
- `On(a, region)`: a's origin inside the region's x-y box (a table region, or a part of a fixture
  such as a cabinet's top side, above the part's floor), and a touching the region's owner.
- `In(a, part)`: a touching the part's owner and a's origin inside the part's box (LIBERO's
  `check_contain`); a part of a moving body (a drawer's inside) moves with it.
- `Open`, `Close`, `Turnon`, `Turnoff` of a moving part: LIBERO's test of its joint position
  (`scenes.Articulation.holds`).
Origins are bottom centres. A task succeeds when every goal predicate holds at once.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from stmerge_eval.sim.rotations import yaw_of
from stmerge_eval.sim.scenes import Scene, moving_part

# Active contacts: MJX reports a pair's penetration depth as a negative distance once the geoms
# overlap (soft contacts make resting objects sink by about 1e-4 m) and no distance otherwise.
CONTACT_DIST = 0.0
ON_RADIUS = 0.03
FLOOR_TOLERANCE = 0.01  # how far below a part's floor an origin may sit (soft contacts sink a little)


def _contacts(data):
    return getattr(data, "_impl", data).contact  # newer MJX keeps it behind _impl


def active_contacts(data) -> jax.Array:
    """How many of MJX's contact slots hold an active contact (what the solver acts on), one env."""
    return jnp.sum(_contacts(data).dist < CONTACT_DIST).astype(jnp.int32)


def touching(data, a: np.ndarray, b: np.ndarray) -> jax.Array:
    """Whether a geom in `a` and one in `b` are in contact. MJX's contact slots are fixed by the
    model, so the mask folds to a constant under jit."""
    contact = _contacts(data)
    g1, g2 = contact.geom1, contact.geom2
    mask = (jnp.isin(g1, a) & jnp.isin(g2, b)) | (jnp.isin(g1, b) & jnp.isin(g2, a))
    return jnp.any(mask & (contact.dist < CONTACT_DIST))


def in_box(point: jax.Array, origin: jax.Array, yaw: jax.Array, centre, half, floor_only: bool) -> jax.Array:
    """Whether `point` lies in a box (centre, half) of a frame at `origin` turned by `yaw`; with
    `floor_only`, the box has no ceiling."""
    c, s = jnp.cos(yaw), jnp.sin(yaw)
    d = point - origin
    local = jnp.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]]) - jnp.asarray(centre)
    half = jnp.asarray(half)
    inside_xy = jnp.all(jnp.abs(local[:2]) <= half[:2])
    above = local[2] >= -half[2] - FLOOR_TOLERANCE
    return inside_xy & above & (True if floor_only else local[2] <= half[2])


class Goal:
    """The conjunction of a task's goal predicates, as one function of mjx.Data (unbatched).

    body: the id of each simulated object's and prop's body in the scene's model (`Env.body`).
    """

    def __init__(self, scene: Scene, body: dict[str, int]):
        self.scene, self.task, self.mj_model, self.body = scene, scene.task, scene.mj_model, body
        self.terms = [self._compile(p) for p in self.task.goal]

    def _geoms(self, entity: str) -> np.ndarray:
        m = self.mj_model
        if entity == "surface":
            return np.array([m.geom("surface").id])
        return np.array([g for g in range(m.ngeom) if m.geom(g).name.startswith(f"{entity}/")])

    def _pose(self, data, entity: str) -> tuple[jax.Array, jax.Array]:
        body = self.body[entity] if entity in self.body else self.mj_model.body(entity).id
        return data.xpos[body], yaw_of(data.xquat[body])

    def _compile(self, pred: tuple[str, ...]) -> Callable:
        if pred[0] not in ("On", "In"):
            fixture, part = moving_part(self.task, pred[1])
            art = self.scene.articulation(fixture, part)
            adr = int(self.mj_model.jnt_qposadr[self.mj_model.joint(f"{fixture}/{part}").id])
            return lambda data: art.holds(pred[0], data.qpos[adr])
        name, a, where = pred
        kind, owner, part = self.task.resolve(where)
        geoms_a = self._geoms(a)
        if kind == "region" and owner in self.task.fixtures and self.scene.surface in (
                self.task.fixtures[owner],) and self.task.regions[part].ranges:
            x0, y0, x1, y1 = self.task.regions[part].ranges[0]
            box = ((x0 + x1) / 2, (y0 + y1) / 2, self.scene.surface_z), ((x1 - x0) / 2, (y1 - y0) / 2, 0.0)
            geoms_b = self._geoms("surface")

            def term(data):
                pos, _ = self._pose(data, a)
                inside = in_box(pos, jnp.zeros(3), jnp.zeros(()), *box, floor_only=True)
                return inside & touching(data, geoms_a, geoms_b)
            return term
        geoms_b = self._geoms(owner)
        if kind in ("object", "fixture"):
            if name != "On":
                raise ValueError(f"{self.task.name}: {pred} is not a predicate LIBERO defines on two bodies")

            def term(data):
                pa, _ = self._pose(data, a)
                pb, _ = self._pose(data, owner)
                near = jnp.linalg.norm(pa[:2] - pb[:2]) < ON_RADIUS
                return (pb[2] <= pa[2]) & near & touching(data, geoms_a, geoms_b)
            return term
        box, carrier = self.scene.part(owner, part), self.scene.part_body(owner, part)

        def term(data):
            pa, _ = self._pose(data, a)
            pb, yaw = self._pose(data, carrier)
            inside = in_box(pa, pb, yaw, box.centre, box.half, floor_only=name == "On")
            return inside & touching(data, geoms_a, geoms_b)
        return term

    def values(self, data) -> jax.Array:
        """Each goal predicate's truth [n_goal] for one environment's mjx.Data."""
        return jnp.stack([term(data) for term in self.terms])

    def holds(self, data) -> jax.Array:
        return jnp.all(self.values(data))
