"""Pinhole cameras in the Blender/OpenGL convention, and the one conversion to Mitsuba.

Conventions (as in NeRF-synthetic datasets):
- ``camera_to_world`` is a 4x4 matrix; the camera looks down its local -Z axis, +Y is
  image-up and +X is image-right.
- Pixel (column i, row j) has its centre at (i + 0.5, j + 0.5); row 0 is the top row.
  The camera-space direction of a pixel centre is
  ((i + 0.5 - cx) / fx, -(j + 0.5 - cy) / fy, -1), normalised to unit length.
- Mitsuba's perspective camera looks down +Z with +X image-left, so
  ``mitsuba_to_world = camera_to_world @ diag(-1, 1, -1, 1)`` (a half turn about Y);
  the same product converts back.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

BLENDER_TO_MITSUBA = np.diag([-1.0, 1.0, -1.0, 1.0])


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels: focal lengths (fx, fy), principal point (cx, cy), size."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @staticmethod
    def from_fov_x(width: int, height: int, camera_angle_x: float) -> "Intrinsics":
        """Square pixels, centred principal point: f = 0.5 * W / tan(0.5 * camera_angle_x)."""
        focal = 0.5 * width / math.tan(0.5 * camera_angle_x)
        return Intrinsics(width, height, focal, focal, 0.5 * width, 0.5 * height)

    @property
    def camera_angle_x(self) -> float:
        """Horizontal field of view in radians."""
        return 2.0 * math.atan(0.5 * self.width / self.fx)

    def downscaled(self, factor: int) -> "Intrinsics":
        """The intrinsics of images whose ``factor`` x ``factor`` pixel blocks became one pixel
        (the right and bottom remainders cropped): sizes floor(W / factor), focal lengths and
        principal point divided by ``factor`` (pixel-centre rays go through block centres)."""
        return Intrinsics(self.width // factor, self.height // factor, self.fx / factor, self.fy / factor,
                          self.cx / factor, self.cy / factor)

    def is_centred_square(self, tolerance: float = 1e-6) -> bool:
        """Whether Mitsuba's perspective sensor (square pixels, centred) can represent these."""
        return (
            abs(self.fx - self.fy) <= tolerance * self.fx
            and abs(self.cx - 0.5 * self.width) <= 1e-3
            and abs(self.cy - 0.5 * self.height) <= 1e-3
        )


def orthonormalize(camera_to_world: np.ndarray) -> np.ndarray:
    """The nearest rigid transform (rotation by SVD, same translation), as float64 4x4."""
    matrix = np.array(camera_to_world, dtype=np.float64)
    u, _, vt = np.linalg.svd(matrix[:3, :3])
    rotation = u @ vt
    if np.linalg.det(rotation) < 0:
        u[:, -1] *= -1
        rotation = u @ vt
    result = np.eye(4)
    result[:3, :3] = rotation
    result[:3, 3] = matrix[:3, 3]
    return result


def rigidity_error(camera_to_world: np.ndarray) -> float:
    """max |R^T R - I| plus |det R - 1| plus the bottom-row error: 0 for a rigid transform."""
    matrix = np.asarray(camera_to_world, dtype=np.float64)
    rotation = matrix[:3, :3]
    error = np.abs(rotation.T @ rotation - np.eye(3)).max()
    error += abs(np.linalg.det(rotation) - 1.0)
    error += np.abs(matrix[3] - np.array([0.0, 0.0, 0.0, 1.0])).max()
    return float(error)


def look_at(eye, target, up) -> np.ndarray:
    """Blender/OpenGL camera-to-world for a camera at ``eye`` looking at ``target``.

    Shapes: eye, target, up are 3-vectors; returns a 4x4 float64 matrix whose columns are
    right, up, back (= -forward) and the position.
    """
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    forward = target - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-9:  # looking straight along `up`: any perpendicular will do
        right = np.cross(forward, np.roll(up, 1))
    right /= np.linalg.norm(right)
    true_up = np.cross(right, forward)
    matrix = np.eye(4)
    matrix[:3, 0], matrix[:3, 1], matrix[:3, 2], matrix[:3, 3] = right, true_up, -forward, eye
    return matrix


def to_mitsuba_matrix(camera_to_world: np.ndarray) -> np.ndarray:
    """Mitsuba sensor ``to_world`` for a Blender camera-to-world (rigid part only)."""
    return orthonormalize(camera_to_world) @ BLENDER_TO_MITSUBA


def from_mitsuba_matrix(mitsuba_to_world: np.ndarray) -> np.ndarray:
    """Blender camera-to-world for a Mitsuba sensor ``to_world`` (inverse of the above)."""
    return np.asarray(mitsuba_to_world, dtype=np.float64) @ BLENDER_TO_MITSUBA


def mitsuba_sensor(camera_to_world: np.ndarray, intrinsics: Intrinsics, spp: int = 1,
                   near_clip: float = 1e-3, far_clip: float = 1e4, rfilter: str = "box") -> dict:
    """A Mitsuba ``perspective`` sensor dict with an RGBA ``hdrfilm`` for one camera."""
    if not intrinsics.is_centred_square():
        raise ValueError("Mitsuba's perspective sensor needs square pixels and a centred principal point")
    return {
        "type": "perspective",
        "fov": math.degrees(intrinsics.camera_angle_x),
        "fov_axis": "x",
        "near_clip": near_clip,
        "far_clip": far_clip,
        "to_world": _mitsuba_transform(to_mitsuba_matrix(camera_to_world)),
        "sampler": {"type": "independent", "sample_count": spp},
        "film": {
            "type": "hdrfilm",
            "width": intrinsics.width,
            "height": intrinsics.height,
            "pixel_format": "rgba",
            "rfilter": {"type": rfilter},
        },
    }


def _mitsuba_transform(matrix: np.ndarray):
    from mi_nerf import backend

    mi = backend.mitsuba()
    return mi.ScalarTransform4f([[float(value) for value in row] for row in matrix])


def pixel_directions_camera(intrinsics: Intrinsics) -> np.ndarray:
    """Unit camera-space directions through every pixel centre, shape (H, W, 3), float64."""
    columns, rows = np.meshgrid(np.arange(intrinsics.width), np.arange(intrinsics.height))
    directions = np.stack(
        [
            (columns + 0.5 - intrinsics.cx) / intrinsics.fx,
            -(rows + 0.5 - intrinsics.cy) / intrinsics.fy,
            -np.ones(columns.shape),
        ],
        axis=-1,
    )
    return directions / np.linalg.norm(directions, axis=-1, keepdims=True)


def pixel_rays(camera_to_world: np.ndarray, intrinsics: Intrinsics):
    """World-space rays through every pixel centre.

    Returns (origins (H, W, 3), unit directions (H, W, 3), z_scale (H, W)), float64, where
    z_scale = dot(direction, camera forward) converts distance along the ray to z-depth.
    """
    camera_to_world = np.asarray(camera_to_world, dtype=np.float64)
    local = pixel_directions_camera(intrinsics)
    directions = local @ camera_to_world[:3, :3].T
    directions /= np.linalg.norm(directions, axis=-1, keepdims=True)
    origins = np.broadcast_to(camera_to_world[:3, 3], directions.shape).copy()
    return origins, directions, -local[..., 2]


UP_AXES = {"z": np.array([0.0, 0.0, 1.0]), "y": np.array([0.0, 1.0, 0.0])}


def _frame_for_up(up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors spanning the plane perpendicular to ``up`` (for z: x and y)."""
    first = np.array([1.0, 0.0, 0.0])
    second = np.cross(up, first)
    return first, second


def hemisphere_poses(count: int, centre, radius: float, up_axis: str, rng: np.random.Generator,
                     min_elevation: float = math.radians(5.0)) -> np.ndarray:
    """``count`` cameras uniformly (by area) on the upper hemisphere, looking at ``centre``.

    The hemisphere points along ``up_axis`` ('z' or 'y'); elevations are kept above
    ``min_elevation`` (radians) so no camera sees the object exactly edge-on from below.
    Returns (count, 4, 4) Blender camera-to-world matrices.
    """
    up = UP_AXES[up_axis]
    first, second = _frame_for_up(up)
    height = rng.uniform(math.sin(min_elevation), 1.0, count)
    azimuth = rng.uniform(0.0, 2.0 * math.pi, count)
    ring = np.sqrt(1.0 - height**2)
    return _poses_on_sphere(height, ring, azimuth, centre, radius, up, first, second)


def orbit_poses(count: int, centre, radius: float, up_axis: str,
                elevation: float = math.radians(30.0)) -> np.ndarray:
    """``count`` cameras evenly spaced on a circle at ``elevation`` (radians) around ``centre``."""
    up = UP_AXES[up_axis]
    first, second = _frame_for_up(up)
    azimuth = np.linspace(0.0, 2.0 * math.pi, count, endpoint=False)
    height = np.full(count, math.sin(elevation))
    ring = np.full(count, math.cos(elevation))
    return _poses_on_sphere(height, ring, azimuth, centre, radius, up, first, second)


def _poses_on_sphere(height, ring, azimuth, centre, radius, up, first, second) -> np.ndarray:
    centre = np.asarray(centre, dtype=np.float64)
    unit = (height[:, None] * up + ring[:, None] * np.cos(azimuth)[:, None] * first
            + ring[:, None] * np.sin(azimuth)[:, None] * second)
    return np.array([look_at(centre + radius * direction, centre, up) for direction in unit]).reshape(-1, 4, 4)
