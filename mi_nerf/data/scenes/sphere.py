"""The analytic reference: a diffuse unit sphere at the origin."""

from __future__ import annotations

from mi_nerf.data.scenes import common

RADIUS = 1.0


def build() -> dict:
    """Mitsuba's analytic sphere of radius 1 centred at the origin, light blue-grey diffuse."""
    return common.scene({"sphere": common.sphere((0.0, 0.0, 0.0), RADIUS, common.diffuse((0.62, 0.66, 0.72)))})


SCENE = common.BuiltinScene(
    name="sphere",
    description=(
        "A diffuse sphere of radius 1 at the origin and nothing else: the analytic reference "
        "for depth (exact ray-sphere intersection) and for smooth, untextured shading."
    ),
    bounding_box=((-1.05, -1.05, -1.05), (1.05, 1.05, 1.05)),
    max_depth=4,
    build=build,
)
