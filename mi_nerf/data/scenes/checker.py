"""High-frequency colour: a finely checkered sphere, a cube of random colour cells and a pinstriped cylinder."""

from __future__ import annotations

import numpy as np

from mi_nerf.data.scenes import common
from mi_nerf.data.scenes.common import FLOOR

SEED = 3


def colour_cells(cells: int, seed: int) -> np.ndarray:
    """A cells x cells image of random saturated colours (sampled with nearest filtering)."""
    rng = np.random.default_rng(seed)
    hue = rng.uniform(0.0, 1.0, (cells, cells, 1))
    channels = np.clip(np.abs((6.0 * hue + np.array([0.0, 4.0, 2.0])) % 6.0 - 3.0) - 1.0, 0.0, 1.0)
    brightness = rng.uniform(0.15, 0.8, (cells, cells, 1))
    return (channels * brightness).astype(np.float32)


def build() -> dict:
    """Checkered sphere (48 x 24 squares), 32 x 32 colour-cell cube and 96-stripe cylinder."""
    sphere_texture = common.checkerboard((0.8, 0.6, 0.05), (0.03, 0.05, 0.35), 48, 24)
    cylinder = common.solid_cylinder(0.22, 0.8, segments=96).transformed(offset=(0.2, -0.7, FLOOR))
    cells = common.textured(colour_cells(32, SEED), nearest=True)
    pinstripes = common.stripes(96, (0.83, 0.83, 0.83), (0.03, 0.03, 0.03))
    return common.scene({
        "checker_sphere": common.sphere((-0.35, 0.15, FLOOR + 0.6), 0.6, common.diffuse(sphere_texture)),
        "cell_cube": common.box((0.55, 0.45, FLOOR + 0.4), (0.8, 0.8, 0.8), cells, [((0, 0, 1), 25.0)]),
        "striped_cylinder": common.mesh_shape(
            "striped_cylinder", cylinder, common.textured(pinstripes, nearest=True)
        ),
    })


SCENE = common.BuiltinScene(
    name="checker",
    description=(
        "A sphere with a 48 x 24 checkerboard, a cube of 32 x 32 random colour cells and a cylinder "
        "with 96 pinstripes: high-frequency colour on simple shapes."
    ),
    bounding_box=((-1.0, -1.0, -0.62), (1.1, 1.1, 0.65)),
    max_depth=4,
    build=build,
)
