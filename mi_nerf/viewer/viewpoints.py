"""The browser's camera and the dataset's cameras in one convention.

viser (the web viewer's library) describes a camera as a rotation quaternion ``wxyz`` and a
``position`` in the OpenCV convention (+Z forward, +X right, +Y down), with a vertical field
of view in radians and the canvas's aspect (width / height). mi_nerf's cameras are
Blender/OpenGL camera-to-world matrices (-Z forward, +Y up): the two differ by a half turn
about the camera's X axis, ``OPENCV_TO_BLENDER``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from viser.transforms import SO3

from mi_nerf.data.cameras import Intrinsics

OPENCV_TO_BLENDER = np.diag([1.0, -1.0, -1.0, 1.0])
SMALLEST_SIDE = 8  # pixels: no frame is rendered smaller


@dataclass(frozen=True)
class Viewpoint:
    """One camera as the browser shows it: ``camera_to_world`` (4, 4) Blender/OpenGL, the
    vertical field of view ``fov_y`` (radians) and the canvas size in pixels."""

    camera_to_world: np.ndarray
    fov_y: float
    width: int
    height: int

    def intrinsics(self, long_side: int) -> Intrinsics:
        """Square-pixel, centred intrinsics of this view at ``long_side`` pixels along the
        canvas's longer side (the other side in proportion, at least SMALLEST_SIDE)."""
        scale = long_side / max(self.width, self.height)
        width = max(SMALLEST_SIDE, round(self.width * scale))
        height = max(SMALLEST_SIDE, round(self.height * scale))
        focal = 0.5 * height / math.tan(0.5 * self.fov_y)
        return Intrinsics(width, height, focal, focal, 0.5 * width, 0.5 * height)


def camera_to_world_from_viser(wxyz, position) -> np.ndarray:
    """Blender/OpenGL camera-to-world (4, 4) of a viser camera (OpenCV ``wxyz``, ``position``)."""
    opencv = np.eye(4)
    opencv[:3, :3] = SO3(np.asarray(wxyz, dtype=np.float64)).as_matrix()
    opencv[:3, 3] = np.asarray(position, dtype=np.float64)
    return opencv @ OPENCV_TO_BLENDER


def viser_pose(camera_to_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(wxyz, position) of a Blender/OpenGL camera-to-world (4, 4), for viser; its rotation
    is re-orthonormalised first (a dataset may store a slightly scaled one)."""
    opencv = np.asarray(camera_to_world, dtype=np.float64) @ OPENCV_TO_BLENDER
    u, _, vt = np.linalg.svd(opencv[:3, :3])
    return SO3.from_matrix(u @ vt).wxyz, opencv[:3, 3].copy()


def vertical_fov(intrinsics: Intrinsics) -> float:
    """The vertical field of view (radians) of pinhole ``intrinsics``."""
    return 2.0 * math.atan(0.5 * intrinsics.height / intrinsics.fy)
