"""The multiresolution hash-grid encoding (instant-ngp, Müller et al. 2022), all levels in one pass.

For a point u in [0, 1]^3 and level l = 0 .. L - 1 of scale s_l = base b^l - 1 (r_l = ceil(s_l) + 1
vertices a side), with x = u s_l + 1/2, x0 = floor(x) and w = x - x0, the level's F features are

    f_l(u) = sum over the 8 corners c in {0, 1}^3 of  prod_d (c_d ? w_d : 1 - w_d) T[o_l + i_l(x0 + c)],

    i_l(v) = (v_0 + v_1 r_l + v_2 r_l^2) mod n_l                      dense levels (r_l^3 <= n_l),
    i_l(v) = (v_0 xor v_1 2654435761 xor v_2 805459861) mod n_l      hashed levels (n_l = the table size),

with n_l the level's entries (r_l^3 rounded up to a multiple of F, at most the table size) and
o_l its first entry in the flat table T (F floats an entry). This is ``drjit.nn.HashGridEncoding``'s
function, layout and parameter count (its features bit for bit, tested), written differently.
That class traces every level's 8 corners in Python (128 look-ups, each with its index
arithmetic and gather, at 16 levels), and at a training step's size that tracing and its
autodiff bookkeeping cost more than the kernels. Here one lane per (level, point), L N lanes
in all, reads its level's constants from small arrays, so a call traces the 8 corners once,
and its kernels hold no level constant or batch width as a literal (a new width compiles
nothing). ``scripts/bench/hash_grid_speed.py`` times the two: 1.8-5.8x at 2,048-16,384
points, 1.3-2.1x at 131,072-262,144, forward and backward, in two runs (docs/measurements.md,
"The hash grid in one pass"). The modulo is a subtraction for dense levels (their index is below 2 n_l: every
coordinate is at most r_l) and a mask for hashed ones (n_l a power of two), as an integer
division by a value held in an array costs a scalar division per lane.
"""

from __future__ import annotations

import drjit as dr
import numpy as np

from mi_nerf import backend

PRIMES = (2654435761, 805459861)
"""The hash's multipliers of the second and third coordinate (the first is 1), tiny-cuda-nn's."""
INITIAL_SCALE = 1e-4
"""The table starts uniform in [-INITIAL_SCALE, INITIAL_SCALE] (instant-ngp's)."""


class HashGrid:
    """The levels of a hash grid of L levels and F features an entry over [0, 1]^3 (module docstring).

    Args:
        levels: L.
        features_per_level: F.
        table_size: the most entries a level holds, a power of two.
        base_resolution: base; the coarsest level's scale is base - 1.
        per_level_scale: b.
    """

    def __init__(self, levels: int, features_per_level: int, table_size: int, base_resolution: int,
                 per_level_scale: float):
        if table_size & (table_size - 1) or table_size % features_per_level:
            raise ValueError(f"hash-grid table size {table_size}: must be a power of two and a multiple of the "
                             f"{features_per_level} features an entry")
        self.levels, self.features_per_level = int(levels), int(features_per_level)
        # Dr.Jit's scalar exp2 and log2, as HashGridEncoding's: the last bit of a scale can move
        # its ceiling, and so the level's resolution.
        log2_scale = dr.log2(per_level_scale)
        scales, sizes, offsets, resolutions, dense = [], [], [], [], []
        offset = 0
        for level in range(self.levels):
            scale = dr.exp2(level * log2_scale) * base_resolution - 1.0
            resolution = int(dr.ceil(scale)) + 1
            vertices = resolution**3
            entries = min(-(-vertices // self.features_per_level) * self.features_per_level, table_size)
            scales.append(scale)
            resolutions.append(resolution)
            offsets.append(offset)
            sizes.append(entries)
            dense.append(vertices <= entries)
            offset += entries
        self.entries = offset
        """Entries of the flat table, all levels (F floats each)."""
        self.dense = tuple(dense)
        """Whether each level is indexed densely (True) or hashed."""
        self._scale = backend.Float(scales)
        self._resolution, self._offset, self._size = (backend.UInt32(values)
                                                      for values in (resolutions, offsets, sizes))
        self._dense = backend.Bool(dense)

    @property
    def parameter_count(self) -> int:
        """Floats in the table: entries x F."""
        return self.entries * self.features_per_level

    @property
    def output_features(self) -> int:
        """L x F."""
        return self.levels * self.features_per_level

    def initial_table(self, seed: int) -> np.ndarray:
        """The table's first values, float32 (parameter_count,): U(-1e-4, 1e-4) from ``drjit.rng(seed)``
        (the draw of ``drjit.nn.HashGridEncoding``, so seeded runs start where they always did)."""
        values = dr.rng(seed).random(backend.Float, self.parameter_count) * (2 * INITIAL_SCALE) - INITIAL_SCALE
        return np.asarray(values.numpy(), dtype=np.float32)

    def __call__(self, table, points):
        """TensorXf (L F, N): row l F + k holds feature k of level l at the (3, N) TensorXf ``points``
        in [0, 1]^3 (clamped there), from the flat Float ``table`` (parameter_count,); differentiable
        in both."""
        count = points.shape[1]
        rows = self.output_features
        if count == 0:
            return dr.zeros(backend.TensorXf, (rows, 0))
        lane = dr.arange(backend.UInt32, self.levels * count)  # lane = level * N + point
        width = dr.opaque(backend.UInt32, count)
        # (lane + 1/2) / N in float64 stays 1/(2N) away from an integer, far beyond its rounding.
        level = backend.UInt32((backend.Float64(lane) + 0.5) * dr.opaque(backend.Float64, 1.0 / count))
        point = lane - level * width
        unit = dr.clip(points.array, 0.0, 1.0)
        position = backend.Array3f(*(dr.gather(backend.Float, unit, point + axis * width) for axis in range(3)))
        scaled = dr.fma(position, dr.gather(backend.Float, self._scale, level), 0.5)
        corner = backend.Array3u(dr.floor(scaled))
        upper = scaled - backend.Array3f(corner)
        lower = 1.0 - upper
        resolution, first, size = (dr.gather(backend.UInt32, values, level)
                                   for values in (self._resolution, self._offset, self._size))
        dense = dr.gather(backend.Bool, self._dense, level)
        mask = size - 1
        # Per axis, the terms of both corner coordinates (x0 and x0 + 1), shared by the 8 corners.
        keys = [[corner[axis], corner[axis] + 1] for axis in range(3)]
        square = resolution * resolution
        dense_terms = [keys[0], [key * resolution for key in keys[1]], [key * square for key in keys[2]]]
        hash_terms = [keys[0], *([key * backend.UInt32(prime) for key in keys[axis + 1]]
                                 for axis, prime in enumerate(PRIMES))]
        features = [backend.Float(0.0)] * self.features_per_level
        for vertex in range(8):
            up = [(vertex >> axis) & 1 for axis in range(3)]
            factors = [upper[axis] if up[axis] else lower[axis] for axis in range(3)]
            weight = factors[0] * factors[1] * factors[2]
            dense_index = dense_terms[0][up[0]] + dense_terms[1][up[1]] + dense_terms[2][up[2]]
            dense_index = dr.minimum(dr.select(dense_index >= size, dense_index - size, dense_index), mask)
            hashed_index = (hash_terms[0][up[0]] ^ hash_terms[1][up[1]] ^ hash_terms[2][up[2]]) & mask
            index = first + dr.select(dense, dense_index, hashed_index)
            values = dr.gather(backend.ArrayXf, table, index, shape=(self.features_per_level, dr.width(index)))
            for feature in range(self.features_per_level):
                features[feature] = dr.fma(values[feature], weight, features[feature])
        output = dr.zeros(backend.Float, rows * count)
        for feature in range(self.features_per_level):
            # level * N + point  ->  (level F + feature) N + point
            destination = lane + (level * (self.features_per_level - 1) + feature) * width
            dr.scatter(output, features[feature], destination, mode=dr.ReduceMode.Permute)
        return backend.TensorXf(output, (rows, count))
