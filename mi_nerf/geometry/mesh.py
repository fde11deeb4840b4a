"""Triangle meshes from a density field: a lattice, marching cubes, vertex colours, a threshold.

Everything here takes plain callables on numpy arrays, so any field can be meshed:

- ``density_function(points (N, 3) float32, scene units) -> (N,)`` density >= 0 in 1 / scene
  unit;
- ``occupied_function(points (N, 3) float32) -> (N,) bool``, optional: False where the
  density is known to be 0 (an occupancy grid's empty cells);
- ``colour_function(points (N, 3), view_directions (N, 3) unit) -> (N, 3)`` linear RGB in
  [0, 1].

The lattice has ``resolution`` points per axis with the box's corners as its first and last
points: x_i = box_min + i (box_max - box_min) / (resolution - 1), i = 0 .. resolution - 1,
in both other axes likewise; marching cubes (``skimage.measure.marching_cubes``, Lewiner)
places the surface {density = threshold} by linear interpolation between lattice points.
Cavities, regions below the threshold that no path through below-threshold lattice points
connects to the box's boundary, are filled first (they take the lattice's largest density):
no camera outside the object can see them. Interior surfaces that a gap in the outer
surface connects to the outside stay.
A field whose lattice never crosses the threshold has no surface: that is a UserError naming
the density range, never an empty mesh.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Callable, NamedTuple

import numpy as np

from mi_nerf.data import files
from mi_nerf.errors import UserError

DEFAULT_RESOLUTION = 256
DEFAULT_CHUNK = 1 << 16  # lattice points per call of the density function (2^16 ran 15-20% faster than 2^18)
HALF = math.log(2.0)  # optical depth at which the transmittance is 1/2

DensityFunction = Callable[[np.ndarray], np.ndarray]


@dataclass
class Mesh:
    """vertices (V, 3) float32 scene units; faces (F, 3) int32 vertex indices, counter-clockwise
    seen from outside; normals (V, 3) float32 unit, outward; colours (V, 3) uint8 sRGB or None."""

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    colours: np.ndarray | None = None


class Extraction(NamedTuple):
    """A mesh and what making it cost: seconds evaluating the lattice (occupancy and
    density) and running marching cubes, and how many lattice points were evaluated."""

    mesh: Mesh
    lattice_seconds: float
    marching_seconds: float
    evaluated_points: int


def lattice_points(box: np.ndarray, resolution: int, start: int, stop: int) -> np.ndarray:
    """Points ``start`` .. ``stop`` - 1 of the lattice in flat C order (index = (i R + j) R + k
    for point (x_i, y_j, z_k)), as (stop - start, 3) float32 scene units."""
    box = np.asarray(box, dtype=np.float64)
    index = np.arange(start, stop)
    ijk = np.stack([index // (resolution * resolution), (index // resolution) % resolution, index % resolution], 1)
    return (box[0] + ijk * ((box[1] - box[0]) / (resolution - 1))).astype(np.float32)


def _evaluate_lattice(density_function, box, resolution, occupied_function, chunk) -> tuple[np.ndarray, int]:
    """The (R, R, R) float32 density lattice and the number of points evaluated."""
    total = resolution**3
    density = np.zeros(total, dtype=np.float32)
    evaluated = 0
    for start in range(0, total, chunk):
        stop = min(start + chunk, total)
        points = lattice_points(box, resolution, start, stop)
        if occupied_function is not None:
            keep = np.asarray(occupied_function(points), dtype=bool).reshape(-1)
            points, where = points[keep], start + np.flatnonzero(keep)
        else:
            where = slice(start, stop)
        if len(points):
            density[where] = np.asarray(density_function(points), dtype=np.float32).reshape(-1)
            evaluated += len(points)
    return density.reshape(resolution, resolution, resolution), evaluated


def fill_cavities(density: np.ndarray, threshold: float) -> np.ndarray:
    """``density`` (R, R, R) with every below-``threshold`` lattice point that is not connected
    to the lattice's faces through below-threshold points (6-neighbours) raised to the
    lattice's largest density; a copy when anything changes."""
    from scipy import ndimage

    inside = density > threshold
    cavities = ndimage.binary_fill_holes(inside) & ~inside
    if not cavities.any():
        return density
    filled = density.copy()
    filled[cavities] = density.max()
    return filled


def extract_mesh(density_function: DensityFunction, box, threshold: float, resolution: int = DEFAULT_RESOLUTION,
                 occupied_function=None, chunk: int = DEFAULT_CHUNK, quantity: str = "density") -> Extraction:
    """The surface {density = threshold} of a field over ``box`` ((2, 3): min and max corner);
    ``quantity`` names what ``density_function`` returns in the error messages (a signed
    distance is meshed as the density -f at threshold 0).

    Densities are evaluated ``chunk`` lattice points at a time (memory: the R^3 float32
    lattice plus one chunk); lattice points where ``occupied_function`` is False count as
    density 0 and are never passed to ``density_function``. Vertices are in scene units,
    normals point towards decreasing density (outward for a solid object) and faces wind
    counter-clockwise seen from that side. Enclosed cavities are filled (:func:`fill_cavities`),
    so the mesh is the surface seen from outside. Vertices lie within one lattice spacing
    (box size / (R - 1)) of the true surface for a smooth field.

    Raises UserError if the density is not finite somewhere, or never crosses ``threshold``.
    """
    from skimage import measure

    box = np.asarray(box, dtype=np.float64)
    if box.shape != (2, 3) or not np.all(box[1] > box[0]):
        raise ValueError(f"box must be [[xmin, ymin, zmin], [xmax, ymax, zmax]] with min < max, got {box.tolist()}")
    if resolution < 2:
        raise UserError(f"mesh resolution must be at least 2, got {resolution}")
    start = time.perf_counter()
    density, evaluated = _evaluate_lattice(density_function, box, resolution, occupied_function, chunk)
    lattice_seconds = time.perf_counter() - start
    if not np.all(np.isfinite(density)):
        raise UserError(f"the {quantity} is not finite at {np.count_nonzero(~np.isfinite(density))} lattice points")
    low, high = float(density.min()), float(density.max())
    if not low < threshold < high:
        raise UserError(f"no surface at threshold {threshold:g}: the {quantity} over the box lies in "
                        f"[{low:g}, {high:g}]; " + ("choose a threshold inside that range" if quantity == "density"
                                                    else "the field has no surface in the box"))
    start = time.perf_counter()
    density = fill_cavities(density, threshold)
    spacing = tuple((box[1] - box[0]) / (resolution - 1))
    vertices, faces, normals, _ = measure.marching_cubes(density, level=threshold, spacing=spacing)
    marching_seconds = time.perf_counter() - start
    mesh = Mesh((vertices + box[0]).astype(np.float32), faces[:, ::-1].astype(np.int32),  # skimage winds inwards
                normals.astype(np.float32))
    return Extraction(mesh, lattice_seconds, marching_seconds, evaluated)


def vertex_colours(colour_function, vertices: np.ndarray, normals: np.ndarray,
                   chunk: int = DEFAULT_CHUNK) -> np.ndarray:
    """(V, 3) uint8 sRGB colours: the linear colour at each vertex seen along its normal
    (view direction = -normal, a camera outside looking at the surface), encoded with the
    sRGB transfer function and rounded to 8 bits."""
    colours = np.zeros((len(vertices), 3), dtype=np.uint8)
    for start in range(0, len(vertices), chunk):
        stop = min(start + chunk, len(vertices))
        linear = np.asarray(colour_function(vertices[start:stop], -normals[start:stop]), dtype=np.float64)
        colours[start:stop] = np.round(files.srgb_from_linear(linear) * 255.0).astype(np.uint8)
    return colours


def half_transmittance_distance(edges: np.ndarray, sigmas: np.ndarray) -> np.ndarray:
    """Distance along each ray at which the transmittance falls to 1/2, NaN if it never does.

    With the density constant on each interval (sigma_i on [t_i, t_(i+1)]), the optical
    depth tau(t) is piecewise linear and T(t) = exp(-tau(t)) = 1/2 where tau = ln 2:
    t* = t_i + (ln 2 - tau_i) / sigma_i in the first interval i whose end has tau >= ln 2.

    Args: edges (R, S + 1) increasing, scene units; sigmas (R, S) >= 0.
    Returns: (R,) float64. Example: edges (0, 1, 2, 3), sigmas (0, 1, 1): tau at the edges
    (0, 0, 1, 2), crossing in interval 1 at t* = 1 + ln 2 = 1.6931.
    """
    edges, sigmas = np.asarray(edges, dtype=np.float64), np.asarray(sigmas, dtype=np.float64)
    tau = np.concatenate([np.zeros((len(edges), 1)), np.cumsum(sigmas * np.diff(edges, axis=1), axis=1)], axis=1)
    crosses = tau[:, 1:] >= HALF
    interval = np.argmax(crosses, axis=1)
    rows = np.arange(len(edges))
    sigma = sigmas[rows, interval]
    t = edges[rows, interval] + (HALF - tau[rows, interval]) / np.where(sigma > 0, sigma, 1.0)
    return np.where(crosses.any(axis=1), t, np.nan)


def half_transmittance_points(density_function: DensityFunction, origins: np.ndarray, directions: np.ndarray,
                              t_start: np.ndarray, t_end: np.ndarray, samples: int = 256,
                              chunk: int = DEFAULT_CHUNK) -> np.ndarray:
    """Points where rays' transmittance crosses 1/2, by marching the density.

    Each ray o + t d (unit d) gets ``samples`` equal intervals on [t_start, t_end] with the
    density taken at their midpoints (see :func:`half_transmittance_distance`). Rays whose
    transmittance stays above 1/2 are left out. Returns (M, 3) float32, M <= R.
    """
    origins, directions = np.asarray(origins, dtype=np.float64), np.asarray(directions, dtype=np.float64)
    fractions = np.linspace(0.0, 1.0, samples + 1)
    edges = t_start[:, None] + (t_end - t_start)[:, None] * fractions
    midpoints = 0.5 * (edges[:, 1:] + edges[:, :-1])
    points = (origins[:, None, :] + midpoints[..., None] * directions[:, None, :]).reshape(-1, 3).astype(np.float32)
    sigmas = np.concatenate([np.asarray(density_function(points[start:start + chunk]), dtype=np.float64).reshape(-1)
                             for start in range(0, len(points), chunk)])
    t = half_transmittance_distance(edges, sigmas.reshape(len(origins), samples))
    hit = np.isfinite(t)
    return (origins[hit] + t[hit, None] * directions[hit]).astype(np.float32)


def auto_threshold(density_function: DensityFunction, surface_points: np.ndarray) -> float:
    """The automatic iso-level: the median density at points where trained rays'
    transmittance crosses 1/2 (e.g. from :func:`half_transmittance_points` on training rays).

    Half transmittance is where a ray's expected termination sits for an opaque surface, so
    the median density there is the level the field has learnt at its surfaces; the median
    ignores the few rays that cross through semi-transparent fog or grazing edges.
    """
    points = np.asarray(surface_points, dtype=np.float32).reshape(-1, 3)
    if not len(points):
        raise UserError("no ray's transmittance falls to 1/2: the field is empty; give a --threshold number")
    return float(np.median(np.asarray(density_function(points), dtype=np.float64)))
