"""A fast radiance field: a multiresolution hash grid (instant-ngp) and two small MLPs.

    f   = hashgrid(u)                        u = (x_n + 1) / 2 in [0, 1]^3, L levels x F features
    h   = relu(W_0 f + b_0)                  hidden_width
    (s, g) = W_1 h + b_1                     1 + geometry_features
    sigma = exp(clip(s, -15, 11))            1 / scene unit (instant-ngp's exponential density)
    c   = relu(W_2 concat(g, gamma(d)) + b_2), relu(W_3 c + b_3), rgb = sigmoid(W_4 c + b_4)

The grid's level resolutions grow geometrically from ``base_resolution`` to
``finest_resolution``; tables hold at most 2^table_size_log2 entries per level (coarse
levels are dense). It uses ``drjit.nn.HashGridEncoding``; the table is one parameter
('hash.table') so the optimizer owns it like every other weight. Same interface as
:class:`mi_nerf.field.SingleNeRF` (``evaluate``, ``density_at``, parameter methods).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import drjit as dr
import numpy as np

from mi_nerf import backend
from mi_nerf.encoding import encoded_width, positional_encoding
from mi_nerf.field import ParameterSet, affine, relu, sigmoid, uniform_weights

LOG_DENSITY_RANGE = (-15.0, 11.0)


@dataclass(frozen=True)
class HashFieldConfig:
    """Sizes of a hash-grid field."""

    levels: int = 16
    """Resolution levels of the hash grid."""
    features_per_level: int = 2
    """Features stored per grid vertex and level."""
    table_size_log2: int = 15
    """log2 of the entries per level (2^15-2^17 keep the CPU gradient buffer cheap)."""
    base_resolution: int = 16
    """Cells per side of the coarsest level."""
    finest_resolution: int = 256
    """Cells per side of the finest level."""
    hidden_width: int = 64
    """Units of the density MLP's hidden layer."""
    geometry_features: int = 15
    """Features handed from the density MLP to the colour MLP."""
    colour_width: int = 64
    """Units of the colour MLP's two hidden layers."""
    direction_frequencies: int = 4
    """Positional-encoding frequencies of the view direction."""

    @property
    def grid_features(self) -> int:
        """levels x features_per_level."""
        return self.levels * self.features_per_level

    @property
    def per_level_scale(self) -> float:
        """Growth factor b of the resolution per level: finest = base * b^(levels - 1)."""
        if self.levels == 1:
            return 1.0
        return math.exp(math.log(self.finest_resolution / self.base_resolution) / (self.levels - 1))


class HashNeRF(ParameterSet):
    """Hash-grid radiance field; see the module docstring."""

    def __init__(self, config: HashFieldConfig = HashFieldConfig(), seed: int = 0):
        Float, _, _, _ = backend.array_types()
        self.config = config
        self.encoding = dr.nn.HashGridEncoding(
            Float, 3, n_levels=config.levels, n_features_per_level=config.features_per_level,
            hashmap_size=2**config.table_size_log2, base_resolution=config.base_resolution,
            per_level_scale=config.per_level_scale, init_scale=1e-4, rng=dr.rng(seed))
        self._table_size = self.encoding.n_params
        self._parameters: dict = {}
        self.from_numpy(self._initial_parameters(seed))

    def parameter_shapes(self) -> dict[str, tuple[int, ...]]:
        """Name -> shape: the hash table (flat) and the MLP weights (out, in) and biases."""
        config = self.config
        directions = encoded_width(config.direction_frequencies)
        layers = {
            "density.0": (config.hidden_width, config.grid_features),
            "density.1": (1 + config.geometry_features, config.hidden_width),
            "colour.0": (config.colour_width, config.geometry_features + directions),
            "colour.1": (config.colour_width, config.colour_width),
            "colour.2": (3, config.colour_width),
        }
        shapes = {"hash.table": (self._table_size,)}
        for name, shape in layers.items():
            shapes[f"{name}.weight"] = shape
            shapes[f"{name}.bias"] = (shape[0],)
        return shapes

    def _initial_parameters(self, seed: int) -> dict[str, np.ndarray]:
        generator = np.random.default_rng(seed)
        parameters = {"hash.table": np.asarray(self.encoding.data.numpy(), dtype=np.float32)}
        for name, shape in self.parameter_shapes().items():
            if name.endswith(".bias"):
                parameters[name] = np.zeros(shape, dtype=np.float32)
            elif name != "hash.table":
                gain = 1.0 if name in ("density.1.weight", "colour.2.weight") else 2.0
                parameters[name] = uniform_weights(shape, gain, generator)
        return parameters

    def _grid_features(self, points):
        """TensorXf (levels x features, N) of the hash grid at (3, N) box-normalised points."""
        Float, UInt32, TensorXf, _ = backend.array_types()
        count = points.shape[1]
        self.encoding.data = self._parameters["hash.table"].array
        unit = dr.clip(0.5 * (points.array + 1.0), 0.0, 1.0)
        rows = [dr.gather(Float, unit, dr.arange(UInt32, count) + axis * count) for axis in range(3)]
        features = self.encoding(rows)
        return TensorXf(dr.ravel(features, order="C"), (self.config.grid_features, count))

    def _density_and_geometry(self, points):
        hidden = relu(affine(self._parameters, "density.0", self._grid_features(points)))
        output = affine(self._parameters, "density.1", hidden)
        sigma = dr.exp(dr.clip(output[0], *LOG_DENSITY_RANGE))
        return sigma, output[1:]

    def density_at(self, points):
        """sigma (N,) at (3, N) box-normalised points."""
        return self._density_and_geometry(points)[0]

    def evaluate(self, points, directions):
        """(sigma (N,), rgb (3, N)) at (3, N) box-normalised points seen along unit directions."""
        sigma, geometry = self._density_and_geometry(points)
        encoded = positional_encoding(directions, self.config.direction_frequencies)
        hidden = relu(affine(self._parameters, "colour.0", geometry, encoded))
        hidden = relu(affine(self._parameters, "colour.1", hidden))
        return sigma, sigmoid(affine(self._parameters, "colour.2", hidden))
