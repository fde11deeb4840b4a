"""The classic NeRF MLP in Dr.Jit tensor mode (one instance is the reference's SingleNeRF;
coarse + fine are two instances, its DoubleNeRF).

Architecture (Mildenhall et al. 2020, fig. 7), with every size configurable
(:class:`mi_nerf.config.MLPFieldConfig`):

    h_0 = relu(W_0 gamma(x) + b_0)
    h_i = relu(W_i h_(i-1) + b_i)                       i = 1 .. mlp_depth-1
    h_(s+1) = relu(W_(s+1) concat(h_s, gamma(x)) + b_(s+1))   the skip, s = skip_layer
    sigma = relu(w_sigma . h_(mlp_depth-1) + b_sigma)  (or softplus)
    f = W_f h_(mlp_depth-1) + b_f                       width channels, no activation
    g = relu(W_d concat(f, gamma(d)) + b_d)             direction_width channels (W_d f + b_d
                                                        when view_dependent is False)
    rgb = sigmoid(W_c g + b_c)

Every layer is one matrix product over the whole (channels, N) batch
(:func:`mi_nerf.fields.layers.affine`); a concatenated input is never materialised: the layer's
weight is split by columns and the two products are summed.
"""

from __future__ import annotations

import drjit as dr
import numpy as np

from mi_nerf.fields.base_field import DENSITY, ParameterSet
from mi_nerf.config import MLPFieldConfig
from mi_nerf.fields.encoding import encoded_width, positional_encoding
from mi_nerf.fields.layers import affine, check_rows, relu, sigmoid, softplus, uniform_weights


def parameter_shapes(config: MLPFieldConfig) -> dict[str, tuple[int, ...]]:
    """Name -> shape of every parameter; weights are (out, in), biases (out,)."""
    position_channels = encoded_width(config.position_frequencies)
    shapes: dict[str, tuple[int, ...]] = {}
    for layer in range(config.mlp_depth):
        if layer == 0:
            inputs = position_channels
        elif config.skip_layer >= 0 and layer == config.skip_layer + 1:
            inputs = config.width + position_channels
        else:
            inputs = config.width
        shapes[f"trunk.{layer}.weight"] = (config.width, inputs)
        shapes[f"trunk.{layer}.bias"] = (config.width,)
    shapes["density.weight"] = (1, config.width)
    shapes["density.bias"] = (1,)
    shapes["feature.weight"] = (config.width, config.width)
    shapes["feature.bias"] = (config.width,)
    directions = encoded_width(config.direction_frequencies) if config.view_dependent else 0
    shapes["direction.weight"] = (config.direction_width, config.width + directions)
    shapes["direction.bias"] = (config.direction_width,)
    shapes["rgb.weight"] = (3, config.direction_width)
    shapes["rgb.bias"] = (3,)
    return shapes


def initial_parameters(config: MLPFieldConfig, seed: int = 0) -> dict[str, np.ndarray]:
    """Random initial parameters as float32 numpy arrays.

    Layers followed by a ReLU get He (Kaiming) uniform weights, U(-sqrt(6/fan_in),
    sqrt(6/fan_in)), which keeps the mean square of the activations constant with depth;
    the linear outputs (density, feature, rgb) get U(-sqrt(3/fan_in), sqrt(3/fan_in)),
    unit gain. Biases are 0 except the density bias (``config.density_bias``).
    Drjit's own ``Linear`` init (+-1/sqrt(fan_out)) shrinks activations layer by layer.
    """
    generator = np.random.default_rng(seed)
    parameters = {}
    for name, shape in parameter_shapes(config).items():
        if name.endswith(".bias"):
            value = config.density_bias if name == "density.bias" else 0.0
            parameters[name] = np.full(shape, value, dtype=np.float32)
            continue
        gain = 2.0 if name.startswith(("trunk.", "direction.")) else 1.0
        parameters[name] = uniform_weights(shape, gain, generator)
    return parameters


class MLPField(ParameterSet):
    """One NeRF MLP, a :class:`mi_nerf.fields.base_field.RadianceField`. See the module docstring.

    ``deterministic``: add biases as matrix products (bitwise-reproducible gradients).
    """

    hands = DENSITY

    def __init__(self, config: MLPFieldConfig = MLPFieldConfig(), seed: int = 0, deterministic: bool = False):
        self.config = config
        self.deterministic = deterministic
        self._parameters: dict = {}
        self.from_numpy(initial_parameters(config, seed))

    @property
    def position_channels(self) -> int:
        """Rows of the encoded position tensor, 3 + 6 position_frequencies."""
        return encoded_width(self.config.position_frequencies)

    @property
    def direction_channels(self) -> int:
        """Rows of the encoded direction tensor, 3 + 6 direction_frequencies."""
        return encoded_width(self.config.direction_frequencies)

    def parameter_shapes(self) -> dict[str, tuple[int, ...]]:
        """See :func:`parameter_shapes`."""
        return parameter_shapes(self.config)

    def _affine(self, name: str, inputs, extra_inputs=None):
        return affine(self._parameters, name, inputs, extra_inputs, self.deterministic)

    def evaluate(self, points, directions):
        """(sigma (N,), rgb (3, N)) at (3, N) box-normalised points (in [-1, 1] inside the
        scene box) seen along (3, N) unit directions: encodes both, then :meth:`__call__`."""
        encoded_directions = positional_encoding(directions, self.config.direction_frequencies)
        return self(positional_encoding(points, self.config.position_frequencies), encoded_directions)

    def density_at(self, points):
        """sigma (N,) at (3, N) box-normalised points (the colour head is skipped)."""
        return self.density(positional_encoding(points, self.config.position_frequencies))

    def density_and_features(self, points):
        """(sigma (N,), trunk features (width, N)) at (3, N) box-normalised points."""
        hidden = self.trunk(positional_encoding(points, self.config.position_frequencies))
        return self._density_from_hidden(hidden), hidden

    def colour_from(self, features, directions):
        """rgb (3, N) from :meth:`density_and_features`' (width, N) trunk features seen along
        (3, N) unit directions."""
        return self._colour_from_hidden(features, positional_encoding(directions, self.config.direction_frequencies))

    def trunk(self, positions_encoded):
        """Last hidden layer of the position trunk.

        Args:
            positions_encoded: TensorXf (position_channels, N), gamma of normalised points.

        Returns:
            TensorXf (width, N), after the ReLU of trunk layer mlp_depth-1.
        """
        check_rows(positions_encoded, self.position_channels, "positions_encoded")
        hidden = relu(self._affine("trunk.0", positions_encoded))
        for layer in range(1, self.config.mlp_depth):
            skip = positions_encoded if layer - 1 == self.config.skip_layer else None
            hidden = relu(self._affine(f"trunk.{layer}", hidden, skip))
        return hidden

    def _density_from_hidden(self, hidden):
        raw = self._affine("density", hidden)
        activation = relu if self.config.density_activation == "relu" else softplus
        return dr.reshape(activation(raw), (raw.shape[1],))

    def density(self, positions_encoded):
        """Volume density sigma (1 / scene unit), TensorXf (N,), for (position_channels, N)
        encoded positions; the colour head is skipped (occupancy-grid queries)."""
        return self._density_from_hidden(self.trunk(positions_encoded))

    def __call__(self, positions_encoded, directions_encoded):
        """Evaluate the field at N samples.

        Args:
            positions_encoded: TensorXf (position_channels, N).
            directions_encoded: TensorXf (direction_channels, N), gamma of the unit ray
                direction of each sample.

        Returns:
            (sigma, rgb): TensorXf (N,) density >= 0 in 1 / scene unit, and TensorXf (3, N)
            linear colour in (0, 1). Differentiable with respect to the parameters and
            the inputs.
        """
        check_rows(directions_encoded, self.direction_channels, "directions_encoded")
        if directions_encoded.shape[1] != positions_encoded.shape[1]:
            raise ValueError(f"{positions_encoded.shape[1]} positions but {directions_encoded.shape[1]} directions")
        hidden = self.trunk(positions_encoded)
        return self._density_from_hidden(hidden), self._colour_from_hidden(hidden, directions_encoded)

    def _colour_from_hidden(self, hidden, directions_encoded):
        feature = self._affine("feature", hidden)
        view_hidden = relu(self._affine("direction", feature, directions_encoded if self.config.view_dependent else None))
        return sigmoid(self._affine("rgb", view_hidden))

