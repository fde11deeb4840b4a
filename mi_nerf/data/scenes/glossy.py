"""Metals and glossy plastics: a gold torus knot, a copper vase, a plastic sphere and a plastic cube."""

from __future__ import annotations

import numpy as np

from mi_nerf.data.scenes import common
from mi_nerf.data.scenes.common import FLOOR



def torus_knot(scale: float, thickness: float, turns: int = 2, twists: int = 3) -> common.MeshData:
    """A (turns, twists) torus knot tube lying in the XY plane, centred at the origin."""
    angle = np.linspace(0.0, 2.0 * np.pi, 240, endpoint=False)
    radius = 2.0 + np.cos(twists * angle)
    around = turns * angle
    path = np.stack([radius * np.cos(around), radius * np.sin(around), -np.sin(twists * angle)], axis=1)
    return common.tube(scale * path, thickness, sides=14, closed=True)


def vase() -> common.MeshData:
    """A bulbous vase with a flared neck standing on z = 0: outside, rim, inside and bottom."""
    heights = np.linspace(0.0, 0.85, 24)
    belly = 0.1 * np.sin(np.pi * heights / 0.6) ** 2 * (heights < 0.6)
    radii = 0.17 + belly + 0.12 * np.clip(heights - 0.6, 0.0, None)
    outside = np.stack([radii, heights], axis=1)
    inside = np.stack([radii - 0.03, heights], axis=1)[:2:-1]
    inner_bottom = [(0.0, heights[2])]
    body = common.lathe(np.concatenate([outside, inside, inner_bottom]), segments=48)
    return common.merge([body, common.lathe([(0.0, 0.0), (radii[0], 0.0)], segments=48)])


def build() -> dict:
    """Four glossy objects standing on a common invisible floor, lit by the shared sky and sun."""
    upright = common.rotation_matrix((1, 0, 0), 90.0)
    knot = torus_knot(0.15, 0.055).transformed(upright, (-0.45, -0.4, FLOOR + 0.5))
    red_plastic = common.rough_plastic((0.6, 0.05, 0.04), 0.25)
    return common.scene({
        "knot": common.mesh_shape("knot", knot, common.rough_conductor("Au", 0.12)),
        "vase": common.mesh_shape(
            "vase", vase().transformed(offset=(0.5, 0.45, FLOOR)), common.rough_conductor("Cu", 0.04)
        ),
        "sphere": common.sphere((0.5, -0.45, FLOOR + 0.38), 0.38, common.rough_plastic((0.05, 0.15, 0.6), 0.05)),
        "cube": common.box((-0.45, 0.5, FLOOR + 0.27), (0.54, 0.54, 0.54), red_plastic, [((0, 0, 1), 30.0)]),
    })


SCENE = common.BuiltinScene(
    name="glossy",
    description=(
        "A gold torus knot and a copper vase (rough conductors) next to a blue and a red rough "
        "plastic: view-dependent highlights and reflections."
    ),
    bounding_box=((-1.0, -1.0, -0.62), (1.0, 1.0, 0.45)),
    max_depth=6,
    build=build,
)
