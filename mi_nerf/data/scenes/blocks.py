"""A toy-brick house, round tower, tree and loose bricks on a studded base plate (the everyday case)."""

from __future__ import annotations

import functools
from collections import defaultdict

import numpy as np

from mi_nerf.data.scenes import common

PITCH = 0.2  # stud spacing
PLATE = 0.08  # height of a plate; a brick is three plates
BRICK_PLATES = 3
GAP = 0.004  # bricks are this much smaller than their footprint, so seams show
STUD_RADIUS = 0.06
STUD_HEIGHT = 0.036
PLATE_STUDS = 10
BASE_BOTTOM = -0.75
BASE_TOP = BASE_BOTTOM + PLATE

COLOURS = {
    "red": (0.55, 0.03, 0.03),
    "white": (0.78, 0.78, 0.75),
    "yellow": (0.85, 0.58, 0.02),
    "blue": (0.02, 0.14, 0.55),
    "green": (0.04, 0.32, 0.07),
    "base": (0.03, 0.2, 0.05),
    "brown": (0.22, 0.09, 0.03),
    "orange": (0.8, 0.22, 0.02),
    "grey": (0.33, 0.34, 0.36),
}


def grid_point(column: float, row: float) -> np.ndarray:
    """World xy of a point given in stud units from the base plate's corner."""
    return np.array([-PLATE_STUDS * PITCH / 2.0 + column * PITCH, -PLATE_STUDS * PITCH / 2.0 + row * PITCH])


def level_height(level: int) -> float:
    """World z of the bottom of a part standing ``level`` plates above the base plate."""
    return BASE_TOP + level * PLATE


@functools.cache
def stud() -> common.MeshData:
    """One stud standing on z = 0."""
    return common.solid_cylinder(STUD_RADIUS, STUD_HEIGHT, segments=14)


def printed_picture() -> np.ndarray:
    """The cat's eyes cropped to a 4 x 1 brick's side (about 3.3:1), upright on the cube's -Y face.

    On that face Mitsuba's cube has u along +Z and v along +X, so the photo is flipped
    vertically and transposed.
    """
    eyes = common.photo("chelsea")[70:185, 60:440]
    return np.transpose(eyes[::-1], (1, 0, 2))


class BrickModel:
    """Collects bricks: boxes become Mitsuba cubes, studs and round parts one mesh per colour."""

    def __init__(self) -> None:
        self.shapes: dict = {}
        self.meshes: dict[str, list[common.MeshData]] = defaultdict(list)

    def add_studs(self, colour: str, centre, columns: int, rows: int, top: float, angle: float) -> None:
        """Studs on a columns x rows top face centred at ``centre`` and turned by ``angle`` about Z."""
        rotation = common.rotation_matrix((0, 0, 1), angle)
        for column in range(columns):
            for row in range(rows):
                local = np.array([(column - (columns - 1) / 2.0) * PITCH, (row - (rows - 1) / 2.0) * PITCH, 0.0])
                offset = rotation @ local + np.array([centre[0], centre[1], top])
                self.meshes[colour].append(stud().transformed(offset=offset))

    def brick(self, colour: str, column: float, row: float, level: int, columns: int, rows: int,
              plates: int = BRICK_PLATES, angle: float = 0.0, texture: np.ndarray | None = None) -> None:
        """A rectangular brick (or plate) whose footprint starts at grid (column, row), with studs."""
        centre = grid_point(column + columns / 2.0, row + rows / 2.0)
        bottom, height = level_height(level), plates * PLATE
        size = (columns * PITCH - GAP, rows * PITCH - GAP, height)
        bsdf = common.textured(texture) if texture is not None else common.diffuse(COLOURS[colour])
        middle = (centre[0], centre[1], bottom + height / 2.0)
        self.shapes[f"brick_{len(self.shapes)}"] = common.box(middle, size, bsdf, [((0, 0, 1), angle)])
        self.add_studs(colour, centre, columns, rows, bottom + height, angle)

    def round_brick(self, colour: str, column: float, row: float, level: int, across: int, studs: bool) -> None:
        """A round brick (a cylinder) covering across x across cells from grid (column, row)."""
        centre = grid_point(column + across / 2.0, row + across / 2.0)
        height = BRICK_PLATES * PLATE - GAP
        body = common.solid_cylinder(across * PITCH / 2.0 - GAP, height, segments=32)
        self.meshes[colour].append(body.transformed(offset=(centre[0], centre[1], level_height(level))))
        if studs:
            self.add_studs(colour, centre, across, across, level_height(level) + height, 0.0)

    def scene_shapes(self) -> dict:
        """All parts as scene-dict entries."""
        meshes = {
            f"{colour}_parts": common.mesh_shape(
                f"{colour}_parts", common.merge(parts), common.diffuse(COLOURS[colour])
            )
            for colour, parts in self.meshes.items()
        }
        return {**self.shapes, **meshes}


WALL_COURSES = [
    ("red", [(1, 1, 4), (5, 1, 2), (1, 4, 2), (3, 4, 4)]),
    ("white", [(1, 1, 2), (3, 1, 4), (1, 4, 4), (5, 4, 2)]),
    ("red", [(1, 1, 4), (5, 1, 2), (1, 4, 2), (3, 4, 4)]),
]
PRINTED_BRICK = (1, 3, 1)  # (course, column, row) of the photo-printed brick


def add_house(model: BrickModel) -> None:
    """Three courses of walls in running bond (one brick printed with a photo), a roof plate and a chimney."""
    picture = printed_picture()
    for course, (colour, front_and_back) in enumerate(WALL_COURSES):
        level = course * BRICK_PLATES
        for column, row, columns in front_and_back:
            printed = (course, column, row) == PRINTED_BRICK
            model.brick(colour, column, row, level, columns, 1, texture=picture if printed else None)
        model.brick(colour, 1, 2, level, 1, 2)
        model.brick(colour, 6, 2, level, 1, 2)
    roof_level = len(WALL_COURSES) * BRICK_PLATES
    model.brick("yellow", 1, 1, roof_level, 6, 4, plates=1)
    model.brick("blue", 2, 2, roof_level + 1, 2, 2)


def add_tower(model: BrickModel) -> None:
    """Six round 2x2 bricks, alternating blue and white."""
    courses = 6
    for course in range(courses):
        colour = "blue" if course % 2 == 0 else "white"
        model.round_brick(colour, 7, 6, course * BRICK_PLATES, 2, studs=course == courses - 1)


def add_tree(model: BrickModel) -> None:
    """A trunk of round 1x1 bricks under two tiers of green foliage."""
    for course in range(2):
        model.round_brick("brown", 2, 7, course * BRICK_PLATES, 1, studs=False)
    model.brick("green", 1, 6, 2 * BRICK_PLATES, 3, 3)
    model.round_brick("green", 2, 7, 3 * BRICK_PLATES, 1, studs=True)


def add_loose_bricks(model: BrickModel) -> None:
    """A few bricks lying around, two of them turned."""
    model.brick("orange", 5, 7, 0, 2, 2)
    model.brick("yellow", 7.2, 1.5, 0, 2, 4, angle=20.0)
    model.brick("grey", 7.5, 2.5, BRICK_PLATES, 1, 2, angle=-15.0)
    model.brick("white", 4.2, 8.0, 0, 1, 2, plates=1, angle=70.0)


def build() -> dict:
    """Base plate, house, tower, tree and loose bricks, lit by the shared sky and sun."""
    model = BrickModel()
    model.brick("base", 0, 0, -1, PLATE_STUDS, PLATE_STUDS, plates=1)
    add_house(model)
    add_tower(model)
    add_tree(model)
    add_loose_bricks(model)
    return common.scene(model.scene_shapes())


SCENE = common.BuiltinScene(
    name="blocks",
    description=(
        "A toy-brick house with a photo-printed brick, a round tower, a tree and loose bricks on a "
        "studded base plate: boxes, cylinders, many small studs, several colours and a texture."
    ),
    bounding_box=((-1.02, -1.02, -0.77), (1.02, 1.02, 0.83)),
    max_depth=5,
    build=build,
)
