"""An occupancy grid over the scene box (as in instant-ngp and nerfacc): skip empty space.

The grid keeps, per cell of a G x G x G lattice over the box, a decayed running maximum of
the field's density, refreshed every few training steps:

    density_cell <- max(decay * density_cell, sigma(random point in the cell))

and a cell is *occupied* when its density exceeds the threshold

    sigma_threshold = -ln(1 - alpha_threshold) / delta,

i.e. when an interval of the typical sample spacing ``delta`` there would be more than
``alpha_threshold`` opaque. Samples in unoccupied cells are removed before the MLP runs
(their density counts as 0). Until ``warmup`` steps have passed every cell counts as
occupied, so the grid first sees a field that has learnt something.

A grid with ``alpha_threshold = 0`` and every cell occupied culls nothing, which the tests
use as the reference.
"""

from __future__ import annotations

import math

import drjit as dr
import numpy as np

from mi_nerf import backend


class OccupancyGrid:
    """Occupancy of a G^3 lattice of cells over the box [box_min, box_max] (scene units).

    Cell (i, j, k) covers box_min + ((i, j, k) + [0, 1)) * cell_size; its flat index is
    (i * G + j) * G + k.
    """

    def __init__(self, box_min, box_max, resolution: int, delta: float, alpha_threshold: float = 0.01,
                 decay: float = 0.95):
        self.box_min = np.asarray(box_min, dtype=np.float64)
        self.box_max = np.asarray(box_max, dtype=np.float64)
        self.resolution = int(resolution)
        self.decay = float(decay)
        self.threshold = -math.log(1.0 - alpha_threshold) / delta
        cells = self.resolution**3
        index = np.arange(cells)
        resolution = self.resolution
        self._lattice = np.stack([index // (resolution * resolution), (index // resolution) % resolution,
                                  index % resolution]).astype(np.float64)  # (3, G^3) cell coordinates
        self.density = dr.full(backend.Float, math.inf, cells)  # unknown: occupied until measured
        self.occupied = dr.full(dr.mask_t(backend.Float), True, cells)
        self.refreshed = False
        """Whether any cell has been measured (by :meth:`update` or a restored state)."""

    @property
    def cell_count(self) -> int:
        """G^3."""
        return self.resolution**3

    def occupied_fraction(self) -> float:
        """Share of occupied cells (synchronises with the device)."""
        return float(dr.count(self.occupied)[0]) / self.cell_count

    def cell_points(self, generator: np.random.Generator | None):
        """One point per cell, TensorXf (3, G^3) in scene units: uniform in the cell with a
        generator, else the cell centre."""
        offset = 0.5 if generator is None else generator.random(self._lattice.shape)
        size = (self.box_max - self.box_min) / self.resolution
        points = self.box_min[:, None] + (self._lattice + offset) * size[:, None]
        return backend.TensorXf(points.astype(np.float32))

    def update(self, density_function, generator: np.random.Generator | None) -> None:
        """Refresh every cell from ``density_function(points (3, N)) -> TensorXf (N,)``."""
        with dr.suspend_grad():
            sigma = backend.Float(density_function(self.cell_points(generator)).array)
        measured = dr.select(dr.isinf(self.density), sigma, dr.maximum(self.decay * self.density, sigma))
        self.density = dr.select(dr.isfinite(measured), measured, 0.0)
        self.occupied = self.density > self.threshold
        self.refreshed = True
        dr.eval(self.density, self.occupied)

    def _cell_of(self, point):
        """(flat cell index UInt32, inside Bool) of an Array3f ``point`` (scene units)."""
        resolution = self.resolution
        inside = backend.Bool(True)
        coordinates = []
        for axis in range(3):
            scale = resolution / float(self.box_max[axis] - self.box_min[axis])
            value = (point[axis] - float(self.box_min[axis])) * scale
            inside &= (value >= 0) & (value < resolution)
            coordinates.append(backend.UInt32(dr.clip(value, 0, resolution - 1)))
        return (coordinates[0] * resolution + coordinates[1]) * resolution + coordinates[2], inside

    def query(self, points):
        """Bool (N): the cells of (3, N) ``points`` are occupied (False outside the box)."""
        return self.occupied_at(backend.as_array3f(dr.detach(points)))

    def occupied_at(self, point):
        """Bool: the cell of the Array3f ``point`` (scene units) is occupied (False outside the
        box). It builds no tensor, so it can run inside a symbolic loop."""
        index, inside = self._cell_of(point)
        return dr.gather(backend.Bool, self.occupied, index, inside) & inside

    def state(self) -> np.ndarray:
        """The cell densities as float32 numpy (inf = not yet measured), for checkpoints."""
        return np.asarray(self.density.numpy(), dtype=np.float32)

    def load_state(self, density: np.ndarray) -> None:
        """Restore :meth:`state`."""
        if density.shape != (self.cell_count,):
            raise ValueError(f"occupancy grid of {density.shape} cells, expected {self.cell_count}")
        self.density = backend.Float(density)
        self.occupied = self.density > self.threshold
        self.refreshed = bool(np.isfinite(density).any())
        dr.eval(self.density, self.occupied)
