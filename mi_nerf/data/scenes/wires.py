"""Wires about one pixel wide: a chain, rings, a spring and taut and sagging wires on a gallows frame."""

from __future__ import annotations

import numpy as np

from mi_nerf.data.scenes import common

WIRE_RADIUS = 0.008  # about one pixel wide at 200 px from 4 units with a 40 degree field of view
BASE_BOTTOM = -0.8
BASE_TOP = -0.68
BAR_HEIGHT = 0.72
POST_X = 0.75
LINK_LENGTH = 0.085
LINK_WIDTH = 0.045
RINGS = [(-0.05, 0.05, 0.16, 20.0), (0.22, 0.2, 0.1, 70.0)]  # (x, centre height, radius, facing) each


def link_path(samples_per_end: int = 10) -> np.ndarray:
    """The centre line of one oval chain link in the XZ plane (two half circles joined by straights)."""
    radius = LINK_WIDTH / 2.0
    straight = LINK_LENGTH / 2.0 - radius
    top = np.linspace(0.0, np.pi, samples_per_end)
    bottom = np.linspace(np.pi, 2.0 * np.pi, samples_per_end)
    upper = np.stack([radius * np.cos(top), np.zeros_like(top), straight + radius * np.sin(top)], axis=1)
    lower = np.stack([radius * np.cos(bottom), np.zeros_like(bottom), -straight + radius * np.sin(bottom)], axis=1)
    return np.concatenate([upper, lower])


def chain(top, links: int) -> common.MeshData:
    """``links`` interlocking links hanging straight down from ``top``, every other one turned 90 degrees."""
    pitch = LINK_LENGTH - 2.0 * WIRE_RADIUS - 0.012
    link = common.tube(link_path(), WIRE_RADIUS, sides=6, closed=True)
    parts = []
    for index in range(links):
        turn = common.rotation_matrix((0, 0, 1), 90.0 * (index % 2))
        centre = np.asarray(top) - (0.0, 0.0, LINK_LENGTH / 2.0 - WIRE_RADIUS + index * pitch)
        parts.append(link.transformed(turn, centre))
    return common.merge(parts)


def ring(centre, radius: float, facing: float) -> common.MeshData:
    """A wire circle in a vertical plane turned ``facing`` degrees about Z."""
    angle = np.linspace(0.0, 2.0 * np.pi, 64, endpoint=False)
    circle = np.stack([radius * np.cos(angle), np.zeros_like(angle), radius * np.sin(angle)], axis=1)
    turn = common.rotation_matrix((0, 0, 1), facing)
    return common.tube(circle, WIRE_RADIUS, closed=True).transformed(turn, centre)


def spring(top, radius: float, length: float, turns: float) -> common.MeshData:
    """A helical spring hanging down from ``top``."""
    angle = np.linspace(0.0, 2.0 * np.pi * turns, int(48 * turns))
    helix = np.stack([radius * np.cos(angle), radius * np.sin(angle), -length * angle / angle[-1]], axis=1)
    return common.tube(helix + np.asarray(top) - (radius, 0.0, 0.0), WIRE_RADIUS)


def sagging_wire(start, end, sag: float) -> common.MeshData:
    """A wire hanging between two points, dipping ``sag`` below the straight line at its middle."""
    t = np.linspace(0.0, 1.0, 64)[:, None]
    path = (1 - t) * np.asarray(start) + t * np.asarray(end) - (0.0, 0.0, sag) * (1.0 - (2.0 * t - 1.0) ** 2)
    return common.tube(path, WIRE_RADIUS)


def frame() -> dict:
    """Wooden base, two posts and the cross bar everything hangs from."""
    wood = common.diffuse((0.35, 0.2, 0.08))
    post = common.solid_cylinder(0.035, BAR_HEIGHT + 0.05 - BASE_TOP)
    posts = common.merge([post.transformed(offset=(x, 0.0, BASE_TOP)) for x in (-POST_X, POST_X)])
    return {
        "base": common.box((0.0, 0.0, (BASE_TOP + BASE_BOTTOM) / 2.0), (1.8, 0.6, BASE_TOP - BASE_BOTTOM), wood),
        "posts": common.mesh_shape("posts", posts, wood),
        "bar": common.cylinder((-POST_X, 0.0, BAR_HEIGHT), (POST_X, 0.0, BAR_HEIGHT), 0.022, wood),
    }


def hanging_wires() -> dict:
    """Chains, rings on threads, a spring, taut straight wires and a sagging wire."""
    hang = BAR_HEIGHT - 0.02
    steel = common.rough_conductor("Al", 0.25)
    chains = common.merge([chain((-0.45, 0.0, hang), 14), chain((-0.3, 0.0, hang), 8)])
    sagging = sagging_wire((-POST_X, 0.04, 0.5), (POST_X, 0.04, 0.5), 0.35)
    rings = common.merge([ring((x, 0.0, height), radius, facing) for x, height, radius, facing in RINGS])
    red = common.diffuse((0.6, 0.05, 0.04))
    threads = {
        f"thread_{index}": common.cylinder((x, 0.0, hang), (x, 0.0, height + radius), WIRE_RADIUS, red)
        for index, (x, height, radius, _) in enumerate(RINGS)
    }
    taut = {
        f"taut_{index}": common.cylinder(start, end, WIRE_RADIUS, common.diffuse((0.05, 0.1, 0.5)))
        for index, (start, end) in enumerate([
            ((0.62, 0.0, hang), (0.85, 0.25, BASE_TOP)),
            ((0.62, 0.0, hang), (0.85, -0.25, BASE_TOP)),
            ((-0.2, 0.0, hang), (-0.6, 0.2, BASE_TOP)),
        ])
    }
    return {
        "chains": common.mesh_shape("chains", chains, steel),
        "rings": common.mesh_shape("rings", rings, common.rough_conductor("Cu", 0.2)),
        "spring": common.mesh_shape("spring", spring((0.48, 0.0, hang), 0.05, 0.6, 9.0), steel),
        "sagging": common.mesh_shape("sagging", sagging, common.diffuse((0.7, 0.55, 0.05))),
        **threads,
        **taut,
    }


def build() -> dict:
    """The frame and its wires, lit by the shared sky and sun."""
    return common.scene({**frame(), **hanging_wires()})


SCENE = common.BuiltinScene(
    name="wires",
    description=(
        "Chains of small links, wire rings, a spring and taut and sagging wires about one pixel wide "
        "(radius 0.008) hanging from a wooden frame: sub-pixel structures."
    ),
    bounding_box=((-0.95, -0.35, -0.82), (0.95, 0.35, 0.8)),
    max_depth=5,
    build=build,
)
