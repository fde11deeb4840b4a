"""A potted plant with thin branches and many small leaves, pebbles and garlic around it (the hardest case)."""

from __future__ import annotations

import numpy as np

from mi_nerf.data.scenes import common

SEED = 7
GROUND = -0.8
POT_TOP = -0.28
SOIL = -0.35
STEMS = 6
WALL_POINTS = 8  # profile points on the pot's outer wall
LEAF_GREENS = [(0.05, 0.3, 0.04), (0.12, 0.42, 0.06), (0.03, 0.2, 0.05)]
TERRACOTTA = (0.5, 0.17, 0.07)
CREAM = (0.75, 0.62, 0.42)


def pot_profile() -> np.ndarray:
    """(radius, z) of the tapered outer wall, the lip and the inner wall, bottom to soil."""
    wall_heights = np.linspace(GROUND, -0.37, WALL_POINTS)
    outer = np.stack([np.interp(wall_heights, [GROUND, -0.37], [0.27, 0.37]), wall_heights], axis=1)
    lip = [(0.41, -0.36), (0.42, -0.32), (0.41, POT_TOP), (0.36, POT_TOP), (0.35, SOIL - 0.02)]
    return np.concatenate([outer, lip])


def pot_texture(profile_points: int) -> np.ndarray:
    """Terracotta with a cream wavy band round the middle of the outer wall (v follows the profile)."""
    height, width = 128, 256
    v = (np.arange(height)[:, None] + 0.5) / height
    u = (np.arange(width)[None, :] + 0.5) / width
    band_centre = 0.55 * (WALL_POINTS - 1) / (profile_points - 1)
    band = np.abs(v - band_centre - 0.02 * np.sin(2.0 * np.pi * 10.0 * u)) < 0.025
    return np.where(band[:, :, None], np.array(CREAM), np.array(TERRACOTTA)).astype(np.float32)


def pot() -> dict:
    """The pot (textured surface of revolution with a bottom) and the soil inside it."""
    profile = pot_profile()
    walls = common.lathe(profile, segments=48)
    bottom = common.lathe([(0.0, GROUND), (profile[0, 0], GROUND)], segments=48)
    soil = common.lathe([(0.35, SOIL - 0.02), (0.2, SOIL), (0.0, SOIL + 0.02)], segments=32)
    painted = common.textured(pot_texture(len(profile)))
    return {
        "pot": common.mesh_shape("pot", common.merge([walls, bottom]), painted),
        "soil": common.mesh_shape("soil", soil, common.diffuse((0.09, 0.05, 0.03))),
    }


def bezier(start, control, end, samples: int = 14) -> np.ndarray:
    """Points on the quadratic Bezier curve from ``start`` to ``end`` pulled towards ``control``."""
    t = np.linspace(0.0, 1.0, samples)[:, None]
    return (1 - t) ** 2 * np.asarray(start) + 2 * (1 - t) * t * np.asarray(control) + t**2 * np.asarray(end)


def leaf(length: float, width: float) -> common.MeshData:
    """A slightly folded, drooping leaf along +X with its base at the origin, facing +Z."""
    t = np.linspace(0.0, 1.0, 7)
    half_width = width / 2.0 * np.sin(np.pi * t) ** 0.7
    across = np.array([-1.0, 0.0, 1.0])
    x = np.repeat(t * length, 3)
    y = (half_width[:, None] * across[None, :]).ravel()
    z = 0.25 * np.abs(y) - 0.25 * length * np.repeat(t**2, 3)
    texcoords = np.stack([np.repeat(t, 3), np.tile(across * 0.5 + 0.5, len(t))], axis=1)
    faces = common.grid_faces(len(t), 3)[:, [0, 2, 1]]
    mesh = common.MeshData(np.stack([x, y, z], axis=1), faces, texcoords)
    return common.drop_degenerate(mesh)


def leaf_at(base, direction, rng: np.random.Generator) -> common.MeshData:
    """A leaf of random size whose midrib points along ``direction``, rolled randomly about it."""
    along = np.asarray(direction) / np.linalg.norm(direction)
    side = common.rotation_matrix(along, rng.uniform(0.0, 360.0)) @ common.perpendicular(along)
    normal = np.cross(along, side)
    if normal[2] < 0:
        side, normal = -side, -normal
    length = rng.uniform(0.09, 0.15)
    return leaf(length, length * rng.uniform(0.35, 0.5)).transformed(np.stack([along, side, normal], axis=1), base)


class Plant:
    """Grows stems, twigs and leaves from a seeded random generator."""

    def __init__(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)
        self.stems: list[common.MeshData] = []
        self.twigs: list[common.MeshData] = []
        self.leaves: list[list[common.MeshData]] = [[] for _ in LEAF_GREENS]

    def add_leaf(self, base, direction) -> None:
        """One leaf in a random green."""
        self.leaves[self.rng.integers(len(LEAF_GREENS))].append(leaf_at(base, direction, self.rng))

    def add_tip_cluster(self, tip, direction, count: int) -> None:
        """Leaves fanning out from a branch tip."""
        for _ in range(count):
            spread = self.rng.normal(0.0, 0.6, 3)
            self.add_leaf(tip, np.asarray(direction) + spread + (0.0, 0.0, 0.3))

    def grow_twig(self, path: np.ndarray) -> None:
        """A short side branch from a random point on a stem, ending in a cluster."""
        index = self.rng.integers(len(path) // 3, len(path) - 3)
        start, tangent = path[index], path[index + 1] - path[index - 1]
        outward = np.array([start[0], start[1], 0.0]) / max(np.hypot(start[0], start[1]), 1e-6)
        direction = tangent / np.linalg.norm(tangent) + outward * 0.8 + self.rng.normal(0.0, 0.3, 3)
        end = start + 0.2 * direction / np.linalg.norm(direction)
        twig = bezier(start, start + 0.12 * tangent / np.linalg.norm(tangent), end, samples=8)
        self.twigs.append(common.tube(twig, 0.007, sides=5))
        self.add_tip_cluster(end, end - twig[-3], count=4)

    def grow_stem(self, azimuth: float) -> None:
        """A stem curving up and out of the soil, with twigs, leaves along it and a tip cluster."""
        start = np.array([0.1 * np.cos(azimuth + 2.0), 0.1 * np.sin(azimuth + 2.0), SOIL])
        reach, height = self.rng.uniform(0.4, 0.7), self.rng.uniform(0.55, 1.2)
        end = np.array([reach * np.cos(azimuth), reach * np.sin(azimuth), SOIL + height])
        control = np.array([start[0], start[1], SOIL + 0.7 * height])
        path = bezier(start, control, end)
        self.stems.append(common.tube(path, 0.012, sides=6))
        for index in range(3, len(path) - 2, 2):
            tangent = path[index + 1] - path[index - 1]
            side = np.cross(tangent, (0.0, 0.0, 1.0)) * (1 if index % 2 else -1)
            direction = side / max(np.linalg.norm(side), 1e-6) + 0.5 * tangent / np.linalg.norm(tangent)
            self.add_leaf(path[index], direction)
        for _ in range(3):
            self.grow_twig(path)
        self.add_tip_cluster(end, end - path[-3], count=5)

    def grow(self, stems: int) -> None:
        """``stems`` stems spread evenly (with jitter) around the pot."""
        for index in range(stems):
            self.grow_stem(2.0 * np.pi * index / stems + self.rng.uniform(-0.3, 0.3))

    def shapes(self) -> dict:
        """Stems, twigs and one leaf mesh per green."""
        wood = common.diffuse((0.16, 0.12, 0.04))
        shapes = {"stems": common.mesh_shape("stems", common.merge(self.stems + self.twigs), wood)}
        for index, (colour, leaves) in enumerate(zip(LEAF_GREENS, self.leaves)):
            leaf_bsdf = common.two_sided(common.diffuse(colour))
            shapes[f"leaves_{index}"] = common.mesh_shape(f"leaves_{index}", common.merge(leaves), leaf_bsdf)
        return shapes


def ground_spots(rng: np.random.Generator, count: int, minimum_distance: float) -> np.ndarray:
    """``count`` xy positions in a ring around the pot, at least ``minimum_distance`` apart."""
    spots: list[np.ndarray] = []
    while len(spots) < count:
        radius, azimuth = rng.uniform(0.55, 0.95), rng.uniform(0.0, 2.0 * np.pi)
        spot = radius * np.array([np.cos(azimuth), np.sin(azimuth)])
        if all(np.linalg.norm(spot - other) >= minimum_distance for other in spots):
            spots.append(spot)
    return np.array(spots)


def scattered_objects(rng: np.random.Generator) -> dict:
    """Garlic bulbs, pebbles, small dice and marbles lying on the ground around the pot."""
    spots = iter(ground_spots(rng, 18, 0.16))
    garlic, pebbles = [], []
    for _ in range(3):
        x, y = next(spots)
        bulb = common.ellipsoid((0.07, 0.07, 0.06), rings=10, segments=24, lobes=8, lobe_depth=0.12)
        garlic.append(bulb.transformed(offset=(x, y, GROUND + 0.06)))
    for _ in range(9):
        x, y = next(spots)
        radii = rng.uniform(0.025, 0.06, 3) * (1.0, 1.0, 0.6)
        turn = common.rotation_matrix((0, 0, 1), rng.uniform(0.0, 180.0))
        pebbles.append(common.ellipsoid(radii).transformed(turn, (x, y, GROUND + radii[2])))
    shapes = {
        "garlic": common.mesh_shape("garlic", common.merge(garlic), common.diffuse((0.75, 0.7, 0.6))),
        "pebbles": common.mesh_shape("pebbles", common.merge(pebbles), common.diffuse((0.3, 0.29, 0.27))),
    }
    for index, colour in enumerate([(0.6, 0.05, 0.05), (0.05, 0.1, 0.6), (0.7, 0.55, 0.05)]):
        x, y = next(spots)
        turn = [((0, 0, 1), 25.0 * index + 10.0)]
        shapes[f"die_{index}"] = common.box((x, y, GROUND + 0.03), (0.06,) * 3, common.diffuse(colour), turn)
    for index, colour in enumerate([(0.05, 0.4, 0.5), (0.6, 0.25, 0.5), (0.8, 0.8, 0.8)]):
        x, y = next(spots)
        shapes[f"marble_{index}"] = common.sphere((x, y, GROUND + 0.035), 0.035, common.diffuse(colour))
    return shapes


def build() -> dict:
    """Pot, soil, plant and the scattered ground objects, lit by the shared sky and sun."""
    plant = Plant(SEED)
    plant.grow(STEMS)
    return common.scene({**pot(), **plant.shapes(), **scattered_objects(np.random.default_rng(SEED + 1))})


SCENE = common.BuiltinScene(
    name="plant",
    description=(
        "A patterned pot with thin curved branches and about 130 small leaves, with garlic, "
        "pebbles, dice and marbles scattered on the ground: small, slim and scattered parts."
    ),
    bounding_box=((-1.05, -1.05, -0.82), (1.05, 1.05, 1.05)),
    max_depth=5,
    build=build,
)
