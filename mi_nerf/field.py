"""The NeRF MLP ("SingleNeRF") in Dr.Jit tensor mode.

Architecture (Mildenhall et al. 2020, fig. 7), with every size configurable:

    h_0 = relu(W_0 gamma(x) + b_0)
    h_i = relu(W_i h_(i-1) + b_i)                       i = 1 .. depth-1
    h_(s+1) = relu(W_(s+1) concat(h_s, gamma(x)) + b_(s+1))   the skip, s = skip_layer
    sigma = relu(w_sigma . h_(depth-1) + b_sigma)      (or softplus)
    f = W_f h_(depth-1) + b_f                           width channels, no activation
    g = relu(W_d concat(f, gamma(d)) + b_d)             direction_width channels
    rgb = sigmoid(W_c g + b_c)

Tensors are feature-major: the MLP maps (channels, N) tensors, N = rays x samples, and
every layer is one matrix product ``W @ h`` over the whole batch (Dr.Jit's tiled GEMM),
which is the fast path on the CPU. A concatenated input is never materialised: the
layer's weight is split by columns and the two products are summed, which is the same
affine map without a (channels, N) copy.

Parameters are plain tensors in a flat dict (name -> TensorXf), so an optimizer owns
them: register ``field.parameters(prefix)`` with ``drjit.opt.Adam`` once, and before
every forward pass hand the optimizer's current values back with
``field.load_parameters(optimizer, prefix)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping

import drjit as dr
import numpy as np

from mi_nerf import backend, blas
from mi_nerf.encoding import encoded_width, positional_encoding

DENSITY_ACTIVATIONS = ("relu", "softplus")


@dataclass(frozen=True)
class FieldConfig:
    """Sizes and choices of one SingleNeRF MLP."""

    depth: int = 8
    """Number of width-sized ReLU layers in the trunk that reads the encoded position."""
    width: int = 256
    """Channels of every trunk layer and of the feature vector handed to the colour head."""
    skip_layer: int | None = 4
    """Index of the trunk layer whose output is concatenated with gamma(x) to form the
    input of the next layer (NeRF: 4, i.e. layer 5 of 0..7 sees it); None: no skip."""
    direction_width: int = 128
    """Channels of the ReLU layer that reads concat(feature, gamma(d)) (NeRF: width // 2)."""
    position_frequencies: int = 10
    """Octaves L of the positional encoding of points (0: the raw normalised point)."""
    direction_frequencies: int = 4
    """Octaves L of the encoding of view directions (0: the raw unit vector)."""
    density_activation: str = "relu"
    """'relu' (NeRF) or 'softplus' (smooth, never has a dead zero-gradient region)."""
    deterministic: bool = False
    """Add biases as a matrix product so gradients are bitwise reproducible (see :func:`affine`)."""
    density_bias: float = 0.1
    """Initial bias of the density output before its activation, in 1 / scene unit; a
    small positive value keeps the ReLU of most samples alive at the start."""

    def __post_init__(self):
        if self.depth < 1 or self.width < 1 or self.direction_width < 1:
            raise ValueError(f"depth, width and direction_width must be positive: {self}")
        if self.skip_layer is not None and not 0 <= self.skip_layer < self.depth - 1:
            raise ValueError(f"skip_layer must be in [0, depth - 2] or None, got {self.skip_layer}")
        if self.position_frequencies < 0 or self.direction_frequencies < 0:
            raise ValueError("encoding frequencies must be >= 0")
        if self.density_activation not in DENSITY_ACTIVATIONS:
            raise ValueError(
                f"density_activation must be one of {DENSITY_ACTIVATIONS}, got {self.density_activation!r}"
            )

    @property
    def position_channels(self) -> int:
        """Rows of the encoded position tensor, 3 + 6 position_frequencies."""
        return encoded_width(self.position_frequencies)

    @property
    def direction_channels(self) -> int:
        """Rows of the encoded direction tensor, 3 + 6 direction_frequencies."""
        return encoded_width(self.direction_frequencies)


def parameter_shapes(config: FieldConfig) -> dict[str, tuple[int, ...]]:
    """Name -> shape of every parameter; weights are (out, in), biases (out,)."""
    shapes: dict[str, tuple[int, ...]] = {}
    for layer in range(config.depth):
        if layer == 0:
            inputs = config.position_channels
        elif config.skip_layer is not None and layer == config.skip_layer + 1:
            inputs = config.width + config.position_channels
        else:
            inputs = config.width
        shapes[f"trunk.{layer}.weight"] = (config.width, inputs)
        shapes[f"trunk.{layer}.bias"] = (config.width,)
    shapes["density.weight"] = (1, config.width)
    shapes["density.bias"] = (1,)
    shapes["feature.weight"] = (config.width, config.width)
    shapes["feature.bias"] = (config.width,)
    shapes["direction.weight"] = (config.direction_width, config.width + config.direction_channels)
    shapes["direction.bias"] = (config.direction_width,)
    shapes["rgb.weight"] = (3, config.direction_width)
    shapes["rgb.bias"] = (3,)
    return shapes


def initial_parameters(config: FieldConfig, seed: int = 0) -> dict[str, np.ndarray]:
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


def relu(values):
    """max(x, 0), element-wise."""
    return dr.maximum(values, 0.0)


def softplus(values):
    """log(1 + e^x), written max(x, 0) + log(1 + e^-|x|) so it never overflows."""
    return dr.maximum(values, 0.0) + dr.log(1.0 + dr.exp(-dr.abs(values)))


def sigmoid(values):
    """1 / (1 + e^-x), written 0.5 tanh(x / 2) + 0.5: its derivative has no inf / inf for x << 0."""
    return dr.fma(dr.tanh(0.5 * values), 0.5, 0.5)


def affine(parameters: Mapping, name: str, inputs, extra_inputs=None, deterministic: bool = False):
    """W @ inputs + b with W = parameters[name + '.weight'] (out, in), b = ...'.bias' (out,).

    With ``extra_inputs`` it computes W @ concat(inputs, extra_inputs) + b with W split by
    columns, which is the same affine map without materialising the (in, N) concatenation.
    The bias is broadcast over the N columns; its gradient then sums N contributions per
    entry with atomic adds, whose order varies between threads. ``deterministic`` adds it as
    the product b @ ones(1, N) instead, whose gradient is a matrix product: bitwise
    reproducible, a few percent slower. The weight products go through :func:`mi_nerf.blas.matmul`
    (the host sgemm on LLVM where that measures faster; Dr.Jit's ``@`` otherwise and on CUDA).
    """
    weight = parameters[f"{name}.weight"]
    bias = dr.reshape(parameters[f"{name}.bias"], (weight.shape[0], 1))
    if extra_inputs is None:
        product = blas.matmul(weight, inputs)
    else:
        split = inputs.shape[0]
        product = blas.matmul(weight[:, :split], inputs) + blas.matmul(weight[:, split:], extra_inputs)
    if deterministic:
        return product + bias @ dr.ones(type(product), (1, product.shape[1]))
    return product + bias


def uniform_weights(shape: tuple[int, ...], gain: float, generator: np.random.Generator) -> np.ndarray:
    """U(-sqrt(3 gain / fan_in), +sqrt(3 gain / fan_in)) of ``shape`` (out, in), float32.

    gain = 2 (He/Kaiming) keeps the mean square of ReLU activations constant with depth;
    gain = 1 gives unit-variance linear outputs.
    """
    bound = np.sqrt(3.0 * gain / shape[1])
    return generator.uniform(-bound, bound, size=shape).astype(np.float32)


class ParameterSet:
    """A flat name -> TensorXf dict of parameters that an optimizer owns.

    Subclasses set ``self._parameters`` and implement ``parameter_shapes()``.
    """

    _parameters: dict

    def parameter_shapes(self) -> dict[str, tuple[int, ...]]:
        """Name -> shape of every parameter."""
        raise NotImplementedError


    def parameters(self, prefix: str = "") -> dict:
        """Name -> TensorXf of every parameter, names prefixed with ``prefix``.

        Register with an optimizer once: ``optimizer.update(field.parameters('coarse.'))``.
        """
        return {prefix + name: value for name, value in self._parameters.items()}

    def load_parameters(self, values: Mapping, prefix: str = "") -> None:
        """Take this field's parameters from ``values[prefix + name]`` (a dict or a
        ``drjit.opt`` optimizer, which may hold other fields' entries too).

        The tensors are used as given (no copy), so the optimizer's grad-enabled values
        receive the gradients of the next forward pass.
        """
        loaded = {}
        for name, shape in self.parameter_shapes().items():
            value = values[prefix + name]
            if tuple(value.shape) != shape:
                raise ValueError(f"parameter {prefix + name}: shape {tuple(value.shape)}, expected {shape}")
            loaded[name] = value
        self._parameters = loaded

    def to_numpy(self) -> dict[str, np.ndarray]:
        """Name -> float32 numpy copy of every parameter (for checkpoints; syncs the host)."""
        return {name: np.array(value.numpy(), dtype=np.float32) for name, value in self._parameters.items()}

    def from_numpy(self, arrays: Mapping[str, np.ndarray]) -> None:
        """Load parameters from numpy arrays (shapes as in :func:`parameter_shapes`)."""
        _, _, TensorXf, _ = backend.array_types()
        self.load_parameters({name: TensorXf(np.ascontiguousarray(array, dtype=np.float32)) for name, array in arrays.items()})



class SingleNeRF(ParameterSet):
    """One NeRF MLP (coarse and fine are two instances). See the module docstring."""

    def __init__(self, config: FieldConfig = FieldConfig(), seed: int = 0):
        self.config = config
        self._parameters: dict = {}
        self.from_numpy(initial_parameters(config, seed))

    def parameter_shapes(self) -> dict[str, tuple[int, ...]]:
        """See :func:`parameter_shapes`."""
        return parameter_shapes(self.config)

    def _affine(self, name: str, inputs, extra_inputs=None):
        return affine(self._parameters, name, inputs, extra_inputs, self.config.deterministic)

    def evaluate(self, points, directions):
        """(sigma (N,), rgb (3, N)) at (3, N) box-normalised points (in [-1, 1] inside the
        scene box) seen along (3, N) unit directions: encodes both, then :meth:`__call__`."""
        return self(positional_encoding(points, self.config.position_frequencies),
                    positional_encoding(directions, self.config.direction_frequencies))

    def density_at(self, points):
        """sigma (N,) at (3, N) box-normalised points (the colour head is skipped)."""
        return self.density(positional_encoding(points, self.config.position_frequencies))

    def trunk(self, positions_encoded):
        """Last hidden layer of the position trunk.

        Args:
            positions_encoded: TensorXf (position_channels, N), gamma of normalised points.

        Returns:
            TensorXf (width, N), after the ReLU of trunk layer depth-1.
        """
        self._check_rows(positions_encoded, self.config.position_channels, "positions_encoded")
        hidden = relu(self._affine("trunk.0", positions_encoded))
        for layer in range(1, self.config.depth):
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
        self._check_rows(directions_encoded, self.config.direction_channels, "directions_encoded")
        if directions_encoded.shape[1] != positions_encoded.shape[1]:
            raise ValueError(f"{positions_encoded.shape[1]} positions but {directions_encoded.shape[1]} directions")
        hidden = self.trunk(positions_encoded)
        sigma = self._density_from_hidden(hidden)
        feature = self._affine("feature", hidden)
        view_hidden = relu(self._affine("direction", feature, directions_encoded))
        rgb = sigmoid(self._affine("rgb", view_hidden))
        return sigma, rgb

    @staticmethod
    def _check_rows(tensor, rows: int, name: str) -> None:
        if len(tensor.shape) != 2 or tensor.shape[0] != rows:
            raise ValueError(f"{name}: expected shape ({rows}, N), got {tuple(tensor.shape)}")
