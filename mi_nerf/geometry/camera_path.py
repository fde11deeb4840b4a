"""Camera paths for videos: an orbit and a spiral around the scene, in the Blender convention.

Both paths are derived from a set of reference cameras (the test split, which
``mi-nerf generate`` places on a circle at 30 degrees elevation) and the scene centre c:

- distance  d = mean_k |e_k - c| over the reference camera positions e_k;
- elevation phi = mean_k asin(((e_k - c) / |e_k - c|) . up), radians;
- azimuth 0 is the direction of the first reference camera, and the azimuth grows
  counter-clockwise about ``up`` (as ``cameras.orbit_poses`` does), so the first frame of an
  orbit sees what the first reference view sees.

A camera at azimuth a and elevation e sits at c + d (cos e cos a u + cos e sin a v + sin e up)
(u: the first camera's horizontal direction, v = up x u) and looks at c with
``cameras.look_at``. Frame i of F uses s = i / F, so the paths close on themselves:

- orbit:  a = 2 pi s, e = phi;
- spiral: a = 2 pi turns s, e = phi + amplitude sin(2 pi s), clipped to +-85 degrees.
"""

from __future__ import annotations

import math

import numpy as np

from mi_nerf.data import cameras

PATHS = ("orbit", "spiral")
MAX_ELEVATION = math.radians(85.0)


def reference_circle(camera_to_world: np.ndarray, centre, up_axis: str) -> tuple[float, float, np.ndarray]:
    """(distance d, elevation phi in radians, unit azimuth-0 direction u) of the reference
    cameras (K, 4, 4) around ``centre`` (see the module docstring)."""
    up = cameras.UP_AXES[up_axis]
    offsets = np.asarray(camera_to_world, dtype=np.float64)[:, :3, 3] - np.asarray(centre, dtype=np.float64)
    lengths = np.linalg.norm(offsets, axis=1)
    elevation = float(np.mean(np.arcsin(np.clip(offsets @ up / lengths, -1.0, 1.0))))
    horizontal = offsets[0] - (offsets[0] @ up) * up
    if np.linalg.norm(horizontal) < 1e-9 * lengths[0]:  # the first camera looks straight down
        horizontal = np.roll(up, 1)
    return float(np.mean(lengths)), elevation, horizontal / np.linalg.norm(horizontal)


def poses_on_sphere(azimuth: np.ndarray, elevation: np.ndarray, centre, distance: float, up_axis: str,
                    azimuth_zero: np.ndarray) -> np.ndarray:
    """(F, 4, 4) camera-to-world matrices at the given azimuths and elevations (radians, (F,))."""
    up = cameras.UP_AXES[up_axis]
    second = np.cross(up, azimuth_zero)
    centre = np.asarray(centre, dtype=np.float64)
    directions = (np.cos(elevation)[:, None] * (np.cos(azimuth)[:, None] * azimuth_zero
                                               + np.sin(azimuth)[:, None] * second)
                  + np.sin(elevation)[:, None] * up)
    return np.array([cameras.look_at(centre + distance * direction, centre, up)
                     for direction in directions]).reshape(-1, 4, 4)


def camera_path(kind: str, frames: int, reference: np.ndarray, centre, up_axis: str = "z", turns: float = 2.0,
                amplitude: float = math.radians(15.0)) -> np.ndarray:
    """(frames, 4, 4) poses of an ``'orbit'`` or a ``'spiral'`` (module docstring) around
    ``centre`` at the distance and elevation of the ``reference`` cameras (K, 4, 4)."""
    if kind not in PATHS:
        raise ValueError(f"unknown camera path {kind!r}; choose one of {', '.join(PATHS)}")
    distance, elevation, azimuth_zero = reference_circle(reference, centre, up_axis)
    phase = np.arange(frames) / frames
    if kind == "orbit":
        azimuth, elevations = 2.0 * math.pi * phase, np.full(frames, elevation)
    else:
        azimuth = 2.0 * math.pi * turns * phase
        elevations = np.clip(elevation + amplitude * np.sin(2.0 * math.pi * phase), -MAX_ELEVATION, MAX_ELEVATION)
    return poses_on_sphere(azimuth, elevations, centre, distance, up_axis, azimuth_zero)
