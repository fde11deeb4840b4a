"""Shared building blocks of the built-in scenes: transforms, materials, lighting and meshes.

Scenes are Z-up. Geometry that Mitsuba has no primitive for (pots, leaves, wires, chain
links) is built here as numpy arrays (:class:`MeshData`) and turned into a Mitsuba mesh by
:func:`mesh_shape`. Everything is deterministic; random layouts take an explicit seed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import skimage.data

from mi_nerf import backend
from mi_nerf.data import files

Colour = tuple[float, float, float]
FLOOR = -0.6  # height of the invisible floor that free-standing objects stand on
Box = tuple[tuple[float, float, float], tuple[float, float, float]]


@dataclass(frozen=True)
class BuiltinScene:
    """A procedural scene that ships with mi_nerf.

    ``build`` returns a Mitsuba scene dict with shapes and emitters but no sensor and no
    integrator; ``bounding_box`` (min xyz, max xyz) conservatively encloses all geometry;
    ``max_depth`` is the path-tracing depth the scene's materials need.
    """

    name: str
    description: str
    bounding_box: Box
    max_depth: int
    build: Callable[[], dict]


# --------------------------------------------------------------------------- transforms


def transform(translate=(0.0, 0.0, 0.0), rotate=(), scale=1.0):
    """A Mitsuba to_world: scale first, then rotations (axis, degrees) in order, then translate."""
    mi = backend.mitsuba()
    result = mi.ScalarTransform4f().translate([float(value) for value in translate])
    for axis, degrees in reversed(list(rotate)):
        result = result.rotate([float(value) for value in axis], float(degrees))
    scales = (scale,) * 3 if np.isscalar(scale) else scale
    return result.scale([float(value) for value in scales])


def rotation_matrix(axis, degrees: float) -> np.ndarray:
    """3x3 rotation about ``axis`` by ``degrees`` (right-handed)."""
    axis = np.asarray(axis, dtype=np.float64)
    x, y, z = axis / np.linalg.norm(axis)
    angle = np.radians(degrees)
    cosine, sine = np.cos(angle), np.sin(angle)
    cross = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return cosine * np.eye(3) + sine * cross + (1.0 - cosine) * np.outer((x, y, z), (x, y, z))


def perpendicular(direction) -> np.ndarray:
    """A unit vector perpendicular to ``direction``."""
    direction = np.asarray(direction, dtype=np.float64)
    helper = np.eye(3)[np.argmin(np.abs(direction))]
    normal = np.cross(direction, helper)
    return normal / np.linalg.norm(normal)


def box(center, size, bsdf: dict, rotate=()) -> dict:
    """Mitsuba ``cube`` with the given centre, edge lengths and rotations; its UVs span each face."""
    return {"type": "cube", "to_world": transform(center, rotate, np.asarray(size) / 2.0), "bsdf": bsdf}


def sphere(center, radius: float, bsdf: dict) -> dict:
    """Mitsuba analytic ``sphere``."""
    return {"type": "sphere", "center": [float(value) for value in center], "radius": float(radius), "bsdf": bsdf}


def cylinder(start, end, radius: float, bsdf: dict) -> dict:
    """Mitsuba analytic open ``cylinder`` from ``start`` to ``end``."""
    return {
        "type": "cylinder",
        "p0": [float(value) for value in start],
        "p1": [float(value) for value in end],
        "radius": float(radius),
        "bsdf": bsdf,
    }


# --------------------------------------------------------------------------- materials


def rgb(colour: Colour) -> dict:
    """A constant RGB texture dict."""
    return {"type": "rgb", "value": [float(value) for value in colour]}


def diffuse(colour) -> dict:
    """Lambertian BSDF with an RGB colour or a texture dict."""
    return {"type": "diffuse", "reflectance": colour if isinstance(colour, dict) else rgb(colour)}


def two_sided(bsdf: dict) -> dict:
    """Make a BSDF reflect on both sides (for open surfaces such as leaves)."""
    return {"type": "twosided", "bsdf": bsdf}


def rough_plastic(colour: Colour, roughness: float) -> dict:
    """Coloured plastic with a GGX-rough clear coat."""
    return {"type": "roughplastic", "distribution": "ggx", "alpha": roughness, "diffuse_reflectance": rgb(colour)}


def rough_conductor(material: str, roughness: float) -> dict:
    """Metal with a measured index of refraction (e.g. 'Au', 'Cu', 'Al', 'Cr') and GGX roughness."""
    return {"type": "roughconductor", "material": material, "distribution": "ggx", "alpha": roughness}


def glass(ior: float = 1.5) -> dict:
    """Smooth dielectric (clear glass by default)."""
    return {"type": "dielectric", "int_ior": ior, "ext_ior": 1.0}


def bitmap(image: np.ndarray, nearest: bool = False) -> dict:
    """Bitmap texture from a linear float image of shape (height, width, 3)."""
    mi = backend.mitsuba()
    texture = {"type": "bitmap", "bitmap": mi.Bitmap(np.ascontiguousarray(image, dtype=np.float32)), "raw": True}
    if nearest:
        texture["filter_type"] = "nearest"
    return texture


def textured(image: np.ndarray, nearest: bool = False) -> dict:
    """Diffuse BSDF whose colour is a bitmap texture of a linear float image."""
    return diffuse(bitmap(image, nearest))


def checkerboard(colour_a: Colour, colour_b: Colour, squares_u: int, squares_v: int) -> dict:
    """Checkerboard texture with ``squares_u`` x ``squares_v`` squares over the UV square."""
    mi = backend.mitsuba()
    return {
        "type": "checkerboard",
        "color0": rgb(colour_a),
        "color1": rgb(colour_b),
        "to_uv": mi.ScalarTransform4f().scale([squares_u / 2.0, squares_v / 2.0, 1.0]),
    }


def stripes(count: int, colour_a: Colour, colour_b: Colour, stripe_pixels: int = 1) -> np.ndarray:
    """A one-row image of ``count`` stripes across U, alternating between two colours."""
    first = (np.arange(count * stripe_pixels) // stripe_pixels) % 2 == 0
    return np.where(first[None, :, None], np.array(colour_a), np.array(colour_b)).astype(np.float32)


def photo(name: str) -> np.ndarray:
    """A bundled scikit-image sample photo (e.g. 'astronaut', 'chelsea') as a linear RGB float image."""
    image = np.asarray(getattr(skimage.data, name)(), dtype=np.float32) / 255.0
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    return files.linear_from_srgb(image[:, :, :3])


# --------------------------------------------------------------------------- lighting

SUN_DIRECTION = (-0.45, -0.35, -0.82)  # the way the light travels: down from +X +Y
SUN_IRRADIANCE = 1.8


def sky_image(height: int = 32, width: int = 64) -> np.ndarray:
    """Latitude-longitude sky: bright above, dimmer below the horizon, slightly warmer towards +Y.

    (+Y in the scene once :func:`lighting` turns the map's up axis to +Z.)
    """
    elevation = np.pi / 2.0 - np.pi * (np.arange(height) + 0.5) / height
    azimuth = 2.0 * np.pi * (np.arange(width) + 0.5) / width
    upward = np.sin(np.clip(elevation, 0.0, None)) ** 0.7
    brightness = np.where(elevation > 0, 0.25 + 0.35 * upward, 0.25 + 0.1 * np.sin(elevation))
    warmth = 0.08 * np.cos(elevation)[:, None] * np.cos(azimuth)[None, :]  # neutral at the poles
    tint = np.stack([1.0 + warmth, np.ones_like(warmth), 1.0 - warmth], axis=-1)
    return (brightness[:, None, None] * tint).astype(np.float32)


def lighting() -> dict:
    """Emitters shared by all scenes: a gentle gradient environment and a directional sun.

    The environment lights every side of the objects; the sun adds shading and highlights.
    Mitsuba's envmap has +Y up, so it is turned to make +Z up.
    """
    mi = backend.mitsuba()
    return {
        "sky": {
            "type": "envmap",
            "bitmap": mi.Bitmap(sky_image()),
            "to_world": transform(rotate=[((1, 0, 0), 90)]),
        },
        "sun": {"type": "directional", "direction": list(SUN_DIRECTION), "irradiance": rgb((SUN_IRRADIANCE,) * 3)},
    }


def scene(shapes: dict) -> dict:
    """A Mitsuba scene dict with ``shapes`` and the shared lighting (no sensor, no integrator)."""
    return {"type": "scene", **shapes, **lighting()}


# --------------------------------------------------------------------------- numpy meshes


@dataclass(frozen=True)
class MeshData:
    """A triangle mesh as numpy arrays: vertices (n, 3), faces (m, 3) and texcoords (n, 2)."""

    vertices: np.ndarray
    faces: np.ndarray
    texcoords: np.ndarray

    def transformed(self, matrix=np.eye(3), offset=(0.0, 0.0, 0.0)) -> "MeshData":
        """The mesh with every vertex mapped to ``matrix @ v + offset``."""
        vertices = self.vertices @ np.asarray(matrix).T + np.asarray(offset)
        return MeshData(vertices, self.faces, self.texcoords)


def merge(parts) -> MeshData:
    """Concatenate meshes into one (vertices are not shared, so seams stay sharp)."""
    parts = list(parts)
    offsets = np.cumsum([0] + [len(part.vertices) for part in parts[:-1]])
    return MeshData(
        np.concatenate([part.vertices for part in parts]),
        np.concatenate([part.faces + offset for part, offset in zip(parts, offsets)]),
        np.concatenate([part.texcoords for part in parts]),
    )


def grid_faces(rows: int, columns: int, wrap_columns: bool = False) -> np.ndarray:
    """Triangles of a rows x columns vertex grid (row-major), optionally closing the columns."""
    last = columns if wrap_columns else columns - 1
    row, column = np.meshgrid(np.arange(rows - 1), np.arange(last), indexing="ij")
    a = row * columns + column
    b = row * columns + (column + 1) % columns
    c, d = a + columns, b + columns
    quads = np.stack([a, b, d, a, d, c], axis=-1).reshape(-1, 3)
    return quads.astype(np.int64)


def drop_degenerate(mesh: MeshData) -> MeshData:
    """Remove zero-area triangles (e.g. at the pole of a surface of revolution)."""
    corners = mesh.vertices[mesh.faces]
    area = np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    return MeshData(mesh.vertices, mesh.faces[area > 1e-12], mesh.texcoords)


def lathe(profile, segments: int = 32) -> MeshData:
    """Surface of revolution about +Z of a (radius, z) profile.

    The normal faces away from the axis where z rises along the profile, and up where the
    radius shrinks. UVs: u goes once around, v follows the profile; the seam column is
    duplicated so the texture wraps without a jump.
    """
    profile = np.asarray(profile, dtype=np.float64)
    angles = np.linspace(0.0, 2.0 * np.pi, segments + 1)
    radius, height = profile[:, 0:1], profile[:, 1:2]
    heights = np.broadcast_to(height, (len(profile), segments + 1))
    vertices = np.stack([radius * np.cos(angles), radius * np.sin(angles), heights], axis=-1).reshape(-1, 3)
    u, v = np.meshgrid(angles / (2.0 * np.pi), np.linspace(0.0, 1.0, len(profile)))
    faces = grid_faces(len(profile), segments + 1)
    return drop_degenerate(MeshData(vertices, faces, np.stack([u, v], axis=-1).reshape(-1, 2)))


def solid_cylinder(radius: float, height: float, segments: int = 24) -> MeshData:
    """Cylinder standing on z = 0 with a sharp-edged top cap (its bottom is never seen from above)."""
    side = lathe([(radius, 0.0), (radius, height)], segments)
    return merge([side, lathe([(radius, height), (0.0, height)], segments)])


def ellipsoid(radii, rings: int = 8, segments: int = 12, lobes: int = 0, lobe_depth: float = 0.0) -> MeshData:
    """Ellipsoid centred at the origin; ``lobes`` ridges of relative height ``lobe_depth`` make a garlic bulb."""
    polar = np.linspace(0.0, np.pi, rings + 1)
    azimuth = np.linspace(0.0, 2.0 * np.pi, segments + 1)
    theta, phi = np.meshgrid(polar, azimuth, indexing="ij")
    bulge = (1.0 + lobe_depth * np.abs(np.cos(0.5 * lobes * phi))) * np.sin(theta)
    vertices = np.stack(
        [radii[0] * bulge * np.cos(phi), radii[1] * bulge * np.sin(phi), radii[2] * np.cos(theta)], axis=-1
    ).reshape(-1, 3)
    texcoords = np.stack([phi / (2.0 * np.pi), theta / np.pi], axis=-1).reshape(-1, 2)
    faces = grid_faces(rings + 1, segments + 1)[:, [0, 2, 1]]
    return drop_degenerate(MeshData(vertices, faces, texcoords))


def tube(path, radius: float, sides: int = 6, closed: bool = False) -> MeshData:
    """A tube of constant radius swept along a polyline (parallel-transport frames).

    For a ``closed`` loop the frame's twist is spread along the loop so the seam matches.
    The ends of an open tube are left open (used for wires far thinner than their length).
    """
    path = np.asarray(path, dtype=np.float64)
    forward = np.roll(path, -1, axis=0) - np.roll(path, 1, axis=0) if closed else np.gradient(path, axis=0)
    tangents = forward / np.linalg.norm(forward, axis=1, keepdims=True)
    normals = [perpendicular(tangents[0])]
    for tangent in tangents[1:]:
        normal = normals[-1] - np.dot(normals[-1], tangent) * tangent
        normals.append(normal / np.linalg.norm(normal))
    normals = np.array(normals)
    binormals = np.cross(tangents, normals)
    if closed:
        end = normals[-1] - np.dot(normals[-1], tangents[0]) * tangents[0]
        twist = np.arctan2(np.dot(np.cross(end, normals[0]), tangents[0]), np.dot(end, normals[0]))
        correction = twist * np.arange(len(path)) / len(path)
        normals, binormals = (
            np.cos(correction)[:, None] * normals + np.sin(correction)[:, None] * binormals,
            np.cos(correction)[:, None] * binormals - np.sin(correction)[:, None] * normals,
        )
    angles = 2.0 * np.pi * np.arange(sides) / sides
    cosines, sines = np.cos(angles)[None, :, None], np.sin(angles)[None, :, None]
    ring = cosines * normals[:, None, :] + sines * binormals[:, None, :]
    vertices = (path[:, None, :] + radius * ring).reshape(-1, 3)
    faces = grid_faces(len(path), sides, wrap_columns=True)
    if closed:
        faces = np.concatenate([faces, grid_faces(2, sides, wrap_columns=True) + (len(path) - 1) * sides])
        faces[faces >= len(path) * sides] -= len(path) * sides
    u, v = np.meshgrid(np.arange(sides) / sides, np.linspace(0.0, 1.0, len(path)))
    return MeshData(vertices, faces, np.stack([u, v], axis=-1).reshape(-1, 2))


def mesh_shape(name: str, mesh: MeshData, bsdf: dict):
    """A Mitsuba mesh object (usable as a scene dict entry) from numpy arrays, with smooth normals."""
    mi = backend.mitsuba()
    properties = mi.Properties()
    properties["bsdf"] = mi.load_dict(bsdf)
    shape = mi.Mesh(
        name, len(mesh.vertices), len(mesh.faces), props=properties,
        has_vertex_normals=True, has_vertex_texcoords=True,
    )
    parameters = mi.traverse(shape)
    parameters["vertex_positions"] = mi.Float(np.ravel(mesh.vertices).astype(np.float32))
    parameters["faces"] = mi.UInt32(np.ravel(mesh.faces).astype(np.uint32))
    parameters["vertex_texcoords"] = mi.Float(np.ravel(mesh.texcoords).astype(np.float32))
    parameters.update()
    shape.recompute_vertex_normals()
    return shape
