"""YCB objects as MJX-friendly primitives, with real sizes and real masses (FACTS section 2).

Ids are written in the table below by hand: an object's `object_id` and its
category's `category_id` never depend on file order, dict order or hashing, and
are stored with every checkpoint (`catalog_fingerprint`). Append new objects
with new ids; never renumber.

Each object is one primitive of type sphere, capsule, box or cylinder. Ellipsoid
fruit are mapped to the nearest sphere or capsule: an ellipsoid geom would add a
fifth geom (and its contact pairs) to every env's object body. Capsules lie
along the body's x axis.

Mass: an object's nominal density is its real mass over its primitive's volume,
so at scale 1 and density factor 1 the simulated mass equals the real mass
(upstream simulators instead use one density for every object: the cracker box
comes out at 129 g instead of 411 g). Mass = density_factor x real_mass x scale^3;
inertia follows from the primitive's shape at that mass and scale.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass

import numpy as np

PRIMITIVES = ("sphere", "capsule", "box", "cylinder")
# Stable category ids.
CATEGORIES = {
    "can": 0,
    "box": 1,
    "bottle": 2,
    "fruit": 3,
    "container": 4,
    "soft": 5,
    "tool": 6,
    "block": 7,
    "ball": 8,
    "cup": 9,
    "cube": 10,
}


@dataclass(frozen=True)
class YcbObject:
    object_id: int
    name: str
    category: str
    mass_kg: float
    primitive: str
    # MuJoCo geom size at scale 1: sphere (r,), capsule (r, half cylinder length),
    # box (half x, half y, half z), cylinder (r, half height).
    size: tuple

    @property
    def category_id(self) -> int:
        return CATEGORIES[self.category]

    @property
    def primitive_id(self) -> int:
        return PRIMITIVES.index(self.primitive)

    def volume(self) -> float:
        s = self.size
        if self.primitive == "sphere":
            return 4 / 3 * math.pi * s[0] ** 3
        if self.primitive == "capsule":
            return math.pi * s[0] ** 2 * 2 * s[1] + 4 / 3 * math.pi * s[0] ** 3
        if self.primitive == "box":
            return 8 * s[0] * s[1] * s[2]
        return math.pi * s[0] ** 2 * 2 * s[1]

    def unit_inertia(self) -> np.ndarray:
        """Principal inertia per kg at scale 1, in the body frame (capsule axis = x)."""
        s = self.size
        if self.primitive == "sphere":
            return np.full(3, 0.4 * s[0] ** 2)
        if self.primitive == "box":
            a, b, c = (2 * x for x in s)
            return np.array([b * b + c * c, a * a + c * c, a * a + b * b]) / 12
        if self.primitive == "cylinder":
            r, length = s[0], 2 * s[1]
            side = (3 * r * r + length * length) / 12
            return np.array([side, side, r * r / 2])
        r, length = s[0], 2 * s[1]
        m_cyl = math.pi * r * r * length
        m_caps = 4 / 3 * math.pi * r**3
        total = m_cyl + m_caps
        axial = (m_cyl * r * r / 2 + m_caps * 0.4 * r * r) / total
        side = (
            m_cyl * (length**2 / 12 + r * r / 4) + m_caps * (0.4 * r * r + length**2 / 4 + 3 * length * r / 8)
        ) / total
        return np.array([axial, side, side])

    def resting_half_height(self) -> float:
        """Height of the centre above the table when resting (capsules lie on their side)."""
        s = self.size
        if self.primitive in ("sphere", "capsule"):
            return s[0]
        if self.primitive == "box":
            return s[2]
        return s[1]

    def bounding_radius(self) -> float:
        s = self.size
        if self.primitive == "sphere":
            return s[0]
        if self.primitive == "capsule":
            return s[0] + s[1]
        if self.primitive == "box":
            return math.sqrt(sum(x * x for x in s))
        return math.sqrt(s[0] ** 2 + s[1] ** 2)


def _mm(*xs):
    return tuple(x / 1000.0 for x in xs)


def _box(x, y, z):
    return _mm(x / 2, y / 2, z / 2)


def _cyl(r, h):
    return _mm(r, h / 2)


def _capsule(r, total_length):
    return _mm(r, max(total_length / 2 - r, 1.0))


# id, name, category, mass (kg), primitive, size (m). Dimensions: FACTS section 2 (mm).
CATALOG: tuple[YcbObject, ...] = tuple(
    YcbObject(*row)
    for row in [
        (0, "002_master_chef_can", "can", 0.414, "cylinder", _cyl(52, 142)),
        (1, "003_cracker_box", "box", 0.411, "box", _box(72, 164, 217)),
        (2, "004_sugar_box", "box", 0.514, "box", _box(49, 95, 178)),
        (3, "005_tomato_soup_can", "can", 0.349, "cylinder", _cyl(34.5, 103)),
        (4, "006_mustard_bottle", "bottle", 0.603, "box", _box(99, 60, 196)),
        (5, "007_tuna_fish_can", "can", 0.171, "cylinder", _cyl(43.5, 34)),
        (6, "008_pudding_box", "box", 0.187, "box", _box(115, 92, 41)),
        (7, "009_gelatin_box", "box", 0.097, "box", _box(75, 91, 31)),
        (8, "010_potted_meat_can", "can", 0.370, "box", _box(104, 59, 84)),
        (9, "011_banana", "fruit", 0.066, "capsule", _capsule(17, 199)),
        (10, "012_strawberry", "fruit", 0.018, "sphere", _mm(23)),
        (11, "013_apple", "fruit", 0.068, "sphere", _mm(37)),
        (12, "014_lemon", "fruit", 0.029, "sphere", _mm(29)),
        (13, "015_peach", "fruit", 0.033, "sphere", _mm(31)),
        (14, "016_pear", "fruit", 0.049, "capsule", _capsule(33, 96)),
        (15, "017_orange", "fruit", 0.047, "sphere", _mm(36.5)),
        (16, "018_plum", "fruit", 0.025, "sphere", _mm(27)),
        (17, "019_pitcher_base", "container", 0.178, "cylinder", _cyl(60, 249)),
        (18, "021_bleach_cleanser", "bottle", 1.131, "box", _box(104, 72, 257)),
        (19, "024_bowl", "container", 0.147, "cylinder", _cyl(81, 55)),
        (20, "025_mug", "container", 0.118, "cylinder", _cyl(40, 81)),
        (21, "026_sponge", "soft", 0.0062, "box", _box(81, 112, 20)),
        (22, "035_power_drill", "tool", 0.895, "box", _box(188, 190, 60)),
        (23, "036_wood_block", "block", 0.729, "box", _box(94, 93, 210)),
        (24, "037_scissors", "tool", 0.082, "box", _box(89, 200, 16)),
        (25, "040_large_marker", "tool", 0.0158, "capsule", _capsule(10, 122)),
        (26, "043_phillips_screwdriver", "tool", 0.097, "capsule", _capsule(17, 218)),
        (27, "044_flat_screwdriver", "tool", 0.0984, "capsule", _capsule(17, 217)),
        (28, "048_hammer", "tool", 0.665, "capsule", _capsule(16.5, 338)),
        (29, "051_large_clamp", "tool", 0.125, "box", _box(124, 166, 39)),
        (30, "053_mini_soccer_ball", "ball", 0.123, "sphere", _mm(64)),
        (31, "054_softball", "ball", 0.191, "sphere", _mm(48)),
        (32, "055_baseball", "ball", 0.148, "sphere", _mm(37)),
        (33, "056_tennis_ball", "ball", 0.058, "sphere", _mm(34)),
        (34, "057_racquetball", "ball", 0.041, "sphere", _mm(28)),
        (35, "058_golf_ball", "ball", 0.046, "sphere", _mm(21.5)),
        (36, "061_foam_brick", "block", 0.028, "box", _box(53, 78, 52)),
        (37, "065-a_cups", "cup", 0.013, "cylinder", _cyl(30, 63)),
        (38, "077_rubiks_cube", "cube", 0.094, "box", _box(59, 60, 58)),
    ]
)

BY_NAME = {o.name: o for o in CATALOG}
# Round objects (balls, round fruit) for the Lift tasks.
ROUND_OBJECT_IDS = tuple(o.object_id for o in CATALOG if o.primitive == "sphere")


def catalog_fingerprint() -> str:
    """Hash of every (id, name, category id) triple: stored in checkpoints to catch renumbering."""
    text = ";".join(f"{o.object_id}:{o.name}:{o.category_id}" for o in sorted(CATALOG, key=lambda o: o.object_id))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def catalog_arrays(object_ids=None, base_scale=None) -> dict[str, np.ndarray]:
    """Per-object arrays (indexed by position in `object_ids`) for the JAX kernels.

    `base_scale` (one per object) is a task's own resizing (Lift YCB enlarges round
    objects beyond one gripper); it scales sizes, and mass as scale^3 like any scale.
    """
    objs = [CATALOG[i] for i in (object_ids if object_ids is not None else range(len(CATALOG)))]
    base = np.ones(len(objs)) if base_scale is None else np.asarray(base_scale, np.float64)
    size = np.zeros((len(objs), 3), np.float32)
    for k, o in enumerate(objs):
        size[k, : len(o.size)] = np.asarray(o.size) * base[k]
    return dict(
        object_id=np.array([o.object_id for o in objs], np.int32),
        category_id=np.array([o.category_id for o in objs], np.int32),
        primitive=np.array([o.primitive_id for o in objs], np.int32),
        size=size,
        mass=(np.array([o.mass_kg for o in objs]) * base**3).astype(np.float32),
        unit_inertia=(np.stack([o.unit_inertia() for o in objs]) * base[:, None] ** 2).astype(np.float32),
        half_height=(np.array([o.resting_half_height() for o in objs]) * base).astype(np.float32),
        rbound=(np.array([o.bounding_radius() for o in objs]) * base).astype(np.float32),
    )
