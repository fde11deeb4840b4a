"""A glass sphere and a glass slab in front of photo-textured and patterned diffuse objects."""

from __future__ import annotations

import numpy as np

from mi_nerf.data.scenes import common
from mi_nerf.data.scenes.common import FLOOR

PEDESTAL_HEIGHT = 0.15
PEDESTAL_WIDTH = 1.1
GLASS_RADIUS = 0.38


def around(angle: float, distance: float) -> tuple[float, float]:
    """xy of a point ``distance`` from the centre at ``angle`` degrees about Z."""
    return distance * np.cos(np.radians(angle)), distance * np.sin(np.radians(angle))


def build() -> dict:
    """Glass sphere and slab on a checkered pedestal, with textured objects around them."""
    photo_x, photo_y = around(45.0, 0.9)
    can_x, can_y = around(165.0, 0.85)
    ball_x, ball_y = around(280.0, 0.78)
    slab_x, slab_y = around(210.0, 0.45)
    pedestal_top = FLOOR + PEDESTAL_HEIGHT
    checker = common.checkerboard((0.75, 0.7, 0.1), (0.05, 0.05, 0.4), 8, 8)
    can = common.solid_cylinder(0.18, 0.9, segments=48).transformed(offset=(can_x, can_y, FLOOR))
    can_paint = common.textured(common.stripes(16, (0.7, 0.1, 0.05), (0.8, 0.75, 0.6), stripe_pixels=8))
    turned = [((0, 0, 1), 30.0)]
    return common.scene({
        "glass_sphere": common.sphere((0.0, 0.0, pedestal_top + GLASS_RADIUS), GLASS_RADIUS, common.glass()),
        "glass_slab": common.box((slab_x, slab_y, pedestal_top + 0.25), (0.06, 0.45, 0.5), common.glass(), turned),
        "pedestal": common.box(
            (0.0, 0.0, FLOOR + PEDESTAL_HEIGHT / 2), (PEDESTAL_WIDTH, PEDESTAL_WIDTH, PEDESTAL_HEIGHT),
            common.diffuse(checker),
        ),
        "photo_cube": common.box(
            (photo_x, photo_y, FLOOR + 0.3), (0.6, 0.6, 0.6), common.textured(common.photo("astronaut")),
            [((0, 0, 1), 45.0)],
        ),
        "striped_can": common.mesh_shape("striped_can", can, can_paint),
        "photo_ball": common.sphere((ball_x, ball_y, FLOOR + 0.3), 0.3, common.textured(common.photo("coffee"))),
    })


SCENE = common.BuiltinScene(
    name="glass",
    description=(
        "A clear glass sphere on a checkered pedestal and a glass slab, in front of a photo cube, a "
        "striped can and a photo ball: refraction and transparency of textured backgrounds."
    ),
    bounding_box=((-1.12, -1.12, -0.62), (1.12, 1.12, 0.35)),
    max_depth=10,
    build=build,
)
