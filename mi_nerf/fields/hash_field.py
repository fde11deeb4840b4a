"""A fast radiance field: a multiresolution hash grid (instant-ngp) and two small MLPs.

    f   = hashgrid(u)                        u = (x_n + 1) / 2 in [0, 1]^3, L levels x F features
    h   = relu(W_0 f + b_0)                  hidden_width
    (s, g) = W_1 h + b_1                     1 + geometry_features
    sigma = exp(clip(s, -15, 11))            1 / scene unit (instant-ngp's exponential density)
    c   = relu(W_2 concat(g, gamma(d)) + b_2), relu(W_3 c + b_3), rgb = sigmoid(W_4 c + b_4)
          (W_2 g + b_2 when view_dependent is False: a diffuse-only colour)

The grid's level resolutions grow geometrically from ``base_resolution`` to
``finest_resolution``; tables hold at most 2^table_size_log2 entries per level (coarse
levels are dense). The grid is :mod:`mi_nerf.fields.hash_grid` (``drjit.nn.HashGridEncoding``'s
function, in one pass over the levels); its table is one parameter ('hash.table'), so the
optimizer owns it like every other weight. Sizes: :class:`mi_nerf.config.HashFieldConfig`.
"""

from __future__ import annotations

import drjit as dr
import numpy as np

from mi_nerf.fields.encoding import encoded_width, positional_encoding
from mi_nerf.fields.base_field import DENSITY, ParameterSet
from mi_nerf.fields.hash_grid import HashGrid
from mi_nerf.config import HashFieldConfig
from mi_nerf.fields.layers import affine, relu, sigmoid, uniform_weights

LOG_DENSITY_RANGE = (-15.0, 11.0)


def _density(log_density):
    """sigma = exp(clip(s, -15, 11)) of the density head's first output s, 1 / scene unit."""
    return dr.exp(dr.clip(log_density, *LOG_DENSITY_RANGE))


def hash_grid(config: HashFieldConfig) -> HashGrid:
    """The :class:`~mi_nerf.fields.hash_grid.HashGrid` of ``config``'s levels and sizes."""
    return HashGrid(config.levels, config.features_per_level, 2**config.table_size_log2, config.base_resolution,
                    config.per_level_scale)


class HashGridParameters(ParameterSet):
    """The parameters of a hash grid and small MLPs (the 'hash' and 'sdf' fields): the table
    'hash.table' (flat) and, per layer, '<name>.weight' (out, in) and '<name>.bias' (out,).
    Subclasses implement ``parameter_shapes`` (with :meth:`_shapes_with`) and
    ``_initial_parameters(seed)`` -> name -> numpy array."""

    def __init__(self, config: HashFieldConfig, seed: int):
        self.config = config
        self.grid = hash_grid(config)
        self._parameters: dict = {}
        self.from_numpy(self._initial_parameters(seed))

    def _shapes_with(self, layers: dict, **others: tuple[int, ...]) -> dict[str, tuple[int, ...]]:
        """Name -> shape of the table, ``others`` and each layer's weight and bias, from
        ``layers``: name -> weight shape (out, in)."""
        shapes = {"hash.table": (self.grid.parameter_count,), **others}
        for name, shape in layers.items():
            shapes[f"{name}.weight"] = shape
            shapes[f"{name}.bias"] = (shape[0],)
        return shapes

    def _grid_features(self, points):
        """TensorXf (levels x features, N) of the hash grid at (3, N) box-normalised points
        (clamped to the box): the grid at u = (x_n + 1) / 2."""
        return self.grid(self._parameters["hash.table"].array, 0.5 * (points + 1.0))


class HashGridField(HashGridParameters):
    """Hash-grid radiance field, a :class:`mi_nerf.fields.base_field.RadianceField`; see the module docstring."""

    hands = DENSITY

    def __init__(self, config: HashFieldConfig = HashFieldConfig(), seed: int = 0):
        super().__init__(config, seed)

    def parameter_shapes(self) -> dict[str, tuple[int, ...]]:
        """Name -> shape: the hash table (flat) and the MLP weights (out, in) and biases."""
        config = self.config
        directions = encoded_width(config.direction_frequencies) if config.view_dependent else 0
        layers = {
            "density.0": (config.hidden_width, config.grid_features),
            "density.1": (1 + config.geometry_features, config.hidden_width),
            "colour.0": (config.colour_width, config.geometry_features + directions),
            "colour.1": (config.colour_width, config.colour_width),
            "colour.2": (3, config.colour_width),
        }
        return self._shapes_with(layers)

    def _initial_parameters(self, seed: int) -> dict[str, np.ndarray]:
        generator = np.random.default_rng(seed)
        parameters = {"hash.table": self.grid.initial_table(seed)}
        for name, shape in self.parameter_shapes().items():
            if name.endswith(".bias"):
                parameters[name] = np.zeros(shape, dtype=np.float32)
            elif name != "hash.table":
                gain = 1.0 if name in ("density.1.weight", "colour.2.weight") else 2.0
                parameters[name] = uniform_weights(shape, gain, generator)
        return parameters

    def density_and_features(self, points):
        """(sigma (N,), geometry features g (geometry_features, N)) at (3, N) box-normalised
        points: the density MLP's outputs (s, g), sigma = exp(clip(s, -15, 11))."""
        output = affine(self._parameters, "density.1", self._density_hidden(points))
        return _density(output[0]), output[1:]

    def density_at(self, points):
        """sigma (N,) at (3, N) box-normalised points, from the head's first row alone: the
        occupancy grid's refreshes and meshes need no features (a refresh of 64^3 points took
        106-114 ms against 128-150 ms with the whole head, on 2 cores; docs/measurements.md)."""
        weight, bias = (self._parameters[f"density.1.{kind}"] for kind in ("weight", "bias"))
        head = {"sigma.weight": weight[0:1], "sigma.bias": bias[0:1]}
        return _density(affine(head, "sigma", self._density_hidden(points))[0])

    def _density_hidden(self, points):
        """TensorXf (hidden_width, N): the density MLP's hidden layer at (3, N) box-normalised points."""
        return relu(affine(self._parameters, "density.0", self._grid_features(points)))

    def colour_from(self, features, directions):
        """rgb (3, N) from :meth:`density_and_features`' (geometry_features, N) features seen
        along (3, N) unit directions."""
        encoded = positional_encoding(directions, self.config.direction_frequencies) if self.config.view_dependent else None
        hidden = relu(affine(self._parameters, "colour.0", features, encoded))
        hidden = relu(affine(self._parameters, "colour.1", hidden))
        return sigmoid(affine(self._parameters, "colour.2", hidden))

    def evaluate(self, points, directions):
        """(sigma (N,), rgb (3, N)) at (3, N) box-normalised points seen along unit directions."""
        sigma, geometry = self.density_and_features(points)
        return sigma, self.colour_from(geometry, directions)
