"""Per-env object identity in one compiled model (docs/objects.md).

The scene's object body holds one geom per primitive type. An env's object is
a draw (catalog index, scale, density factor, friction) turned into per-env
values of a few model fields: the four object geoms' sizes and bounding radii,
the margins and frictions of their contact pairs, and the body's mass and
inertia. `apply` writes them into the shared MJX model inside the vmapped step,
so a new object at every reset costs no recompilation and no reload.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from mjx_scenes.two_panda import OBJECT_GEOMS
from mjx_scenes.ycb import PRIMITIVES, catalog_arrays

PARKED_SIZE = 1e-3
DISABLED_MARGIN = -1000.0


@struct.dataclass
class ObjectDraw:
    index: jax.Array  # position in the task's object list
    object_id: jax.Array
    category_id: jax.Array
    scale: jax.Array
    density: jax.Array
    friction: jax.Array
    active_geom: jax.Array  # model geom id of the active primitive
    half_height: jax.Array  # resting centre height at this scale
    geom_size: jax.Array  # (4, 3) sizes of the object geoms
    geom_rbound: jax.Array  # (4,)
    pair_margin: jax.Array  # (npair,)
    pair_friction: jax.Array  # (npair, 5)
    mass: jax.Array
    inertia: jax.Array  # (3,)


def ramp(default: float, low: float, high: float, beta):
    """Algorithm 1's range at ramp factor beta in [0, 1]: default at 0, [low, high] at 1."""
    return default + beta * (low - default), default + beta * (high - default)


class ObjectTable:
    """Static arrays of a task's object list plus the model indices they write to."""

    def __init__(
        self,
        model,
        object_ids,
        scale=(1.0, 0.7, 1.2),
        density=(1.0, 0.5, 5.0),
        friction=(1.0, 0.5, 1.1),
        base_scale=None,
    ):
        m = model.mj_model
        self.arrays = {k: jnp.asarray(v) for k, v in catalog_arrays(object_ids, base_scale).items()}
        self.num_objects = len(object_ids)
        self.geom_ids = np.array([m.geom(g).id for g in OBJECT_GEOMS])
        assert tuple(OBJECT_GEOMS) == tuple(f"object_{p}" for p in PRIMITIVES)
        self.body_id = m.body("object").id
        # For each pair: which object geom (0..3) it involves, or -1.
        pair_obj = np.full(m.npair, -1)
        for p in range(m.npair):
            for k, g in enumerate(self.geom_ids):
                if g in (m.pair_geom1[p], m.pair_geom2[p]):
                    pair_obj[p] = k
        self.pair_object_geom = jnp.asarray(pair_obj)
        self.base_pair_margin = jnp.asarray(m.pair_margin, jnp.float32)
        self.base_pair_friction = jnp.asarray(m.pair_friction, jnp.float32)
        self.ranges = dict(scale=scale, density=density, friction=friction)

    def draw(self, key, beta, index=None) -> ObjectDraw:
        """A random object (or the one at `index` of the task's list) with ramped parameters."""
        k_obj, k_s, k_d, k_f = jax.random.split(key, 4)
        i = jax.random.randint(k_obj, (), 0, self.num_objects) if index is None else jnp.asarray(index)

        def sample(k, name):
            lo, hi = ramp(*self.ranges[name], beta)
            return jax.random.uniform(k, (), minval=lo, maxval=hi)

        scale, density, friction = sample(k_s, "scale"), sample(k_d, "density"), sample(k_f, "friction")
        a = self.arrays
        prim = a["primitive"][i]
        active = jnp.arange(len(PRIMITIVES)) == prim
        size = jnp.where(active[:, None], a["size"][i] * scale, PARKED_SIZE)
        rbound = jnp.where(active, a["rbound"][i] * scale, PARKED_SIZE)
        pair_geom = self.pair_object_geom
        on_object = pair_geom >= 0
        pair_active = on_object & (pair_geom == prim)
        margin = jnp.where(on_object & ~pair_active, DISABLED_MARGIN, self.base_pair_margin)
        fric = jnp.where(on_object[:, None], self.base_pair_friction * friction, self.base_pair_friction)
        mass = a["mass"][i] * density * scale**3
        return ObjectDraw(
            index=i,
            object_id=a["object_id"][i],
            category_id=a["category_id"][i],
            scale=scale,
            density=density,
            friction=friction,
            active_geom=jnp.asarray(self.geom_ids)[prim],
            half_height=a["half_height"][i] * scale,
            geom_size=size,
            geom_rbound=rbound,
            pair_margin=margin,
            pair_friction=fric,
            mass=mass,
            inertia=a["unit_inertia"][i] * mass * scale**2,
        )

    def apply(self, mjx_model, obj: ObjectDraw):
        g, b = self.geom_ids, self.body_id
        return mjx_model.replace(
            geom_size=mjx_model.geom_size.at[g].set(obj.geom_size),
            geom_rbound=mjx_model.geom_rbound.at[g].set(obj.geom_rbound),
            pair_margin=obj.pair_margin,
            pair_friction=obj.pair_friction,
            body_mass=mjx_model.body_mass.at[b].set(obj.mass),
            body_inertia=mjx_model.body_inertia.at[b].set(obj.inertia),
        )
