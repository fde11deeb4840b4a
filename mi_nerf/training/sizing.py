"""Size the model to the scene: the finest detail the pixels can resolve decides the
encoding frequencies, the samples per ray and the hash grid's finest level.

With the scene box of largest side E, and the footprint of one pixel at the box centre
p = d / f (d: mean camera distance to the box centre, f: focal length in pixels):

- Positional encoding. The finest band sin(2^(L-1) pi x_n), x_n = 2 (x - min) / E - 1, has
  a period of E / 2^(L-1) scene units; it is worth learning while that period spans at
  least two pixels (Nyquist): 2^(L-1) <= E / (2 p), so
      L = floor(log2(E / (2 p))) + 1          (clamped to 1..12).
  Directions are smooth functions of the view: 4 frequencies, as in NeRF.
- Samples per ray. One sample per pixel footprint along the longest chord, the box
  diagonal D:  N = ceil(D / p). A coarse + fine model takes N / 4 stratified samples
  (rounded up to a multiple of 8) and twice as many importance samples.
- Hash grid. Its finest level resolves one pixel footprint: R = ceil(E / p) cells per side.
  A surface through an R^3 lattice touches on the order of R^2 vertices per level (the
  box's six faces hold 6 R^2), so the table holds 2^ceil(log2(6 R^2)) entries per level,
  clamped to 2^15..2^19 (instant-ngp's 2^19; more would make the CPU's dense table gradient
  the cost of a step).

Example: the `blocks` box (E = 2.04, D = 3.31) at 100 px, seen from 5.1 units with
f = 139 px, has p = 0.037, so L = 5, N = 90 -> (Nc, Nf) = (24, 48), finest level 56 with a
2^15 table; at 200 px p = 0.018: L = 6, (Nc, Nf) = (48, 96), finest level 111, 2^17; at
800 px: finest level 444, 2^19.
"""

from __future__ import annotations

import math

import numpy as np

from mi_nerf.data.cameras import Intrinsics


def pixel_footprint(box: np.ndarray, camera_to_world: np.ndarray, intrinsics: Intrinsics) -> float:
    """Scene units covered by one pixel at the box centre, averaged over the cameras."""
    centre = box.mean(axis=0)
    distance = float(np.mean(np.linalg.norm(camera_to_world[:, :3, 3] - centre, axis=-1)))
    return distance / intrinsics.fx


def scene_sized_settings(box: np.ndarray, camera_to_world: np.ndarray, intrinsics: Intrinsics,
                         double: bool) -> dict:
    """Config values sized to the scene (see the module docstring): position_frequencies,
    samples_coarse, samples_fine (0 unless ``double``), hash_finest_resolution and
    hash_table_log2."""
    footprint = pixel_footprint(box, camera_to_world, intrinsics)
    extent = float(np.max(box[1] - box[0]))
    diagonal = float(np.linalg.norm(box[1] - box[0]))
    frequencies = int(np.clip(math.floor(math.log2(extent / (2.0 * footprint))) + 1, 1, 12))
    samples = math.ceil(diagonal / footprint)
    if double:
        coarse = 8 * math.ceil(samples / 4 / 8)
        fine = 2 * coarse
    else:
        coarse, fine = 8 * math.ceil(samples / 8), 0
    finest = max(16, math.ceil(extent / footprint))
    table = int(np.clip(math.ceil(math.log2(6 * finest**2)), 15, 19))
    return {"position_frequencies": frequencies, "samples_coarse": coarse, "samples_fine": fine,
            "hash_finest_resolution": finest, "hash_table_log2": table}
