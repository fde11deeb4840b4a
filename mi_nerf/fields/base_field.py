"""What every radiance field offers the model (nerfstudio's ``fields/base_field.py``).

A field maps box-normalised points (in [-1, 1]^3 inside the scene box) and unit view
directions to a density sigma >= 0 (1 / scene unit) and a linear colour in (0, 1). Its
parameters are plain tensors in a flat name -> TensorXf dict that an optimizer owns:
register ``field.parameters(prefix)`` with ``drjit.opt.Adam`` once, and before every
forward pass hand the optimizer's current values back with
``field.load_parameters(optimizer, prefix)``.
"""

from __future__ import annotations

from typing import Mapping, Protocol

import numpy as np

from mi_nerf import backend

# What a field hands the renderer (its ``hands`` attribute): a density sigma at each sample
# (``evaluate``, composited with tau = sigma delta), or each interval's opacity alpha
# (``evaluate_intervals``, the SDF field, composited with tau = -log(1 - alpha)).
DENSITY = "density"
INTERVAL_OPACITY = "interval opacity"


def field_hands(field) -> str:
    """DENSITY or INTERVAL_OPACITY: ``field.hands``; DENSITY for a field that does not say
    (the analytic fields of the tests)."""
    return getattr(field, "hands", DENSITY)


class RadianceField(Protocol):
    """The interface of :class:`mi_nerf.fields.mlp_field.MLPField` and
    :class:`mi_nerf.fields.hash_field.HashGridField`, which hand densities.
    :class:`mi_nerf.fields.sdf_field.SDFField` hands interval opacities instead: it has
    ``evaluate_intervals(points, directions, lengths, step)`` in place of
    ``density_and_features`` and this ``colour_from``, and ``sdf_at`` (its ``evaluate`` and
    ``density_at`` give a density stand-in, for meshes' colours)."""

    hands: str
    """DENSITY or INTERVAL_OPACITY (:func:`field_hands`)."""

    def evaluate(self, points, directions):
        """(sigma TensorXf (N,), rgb TensorXf (3, N)) at (3, N) box-normalised points seen
        along (3, N) unit directions; differentiable in the parameters."""

    def density_at(self, points):
        """sigma TensorXf (N,) at (3, N) box-normalised points (no colour; grid updates, meshes)."""

    def density_and_features(self, points):
        """(sigma TensorXf (N,), features TensorXf (C, N)) at (3, N) box-normalised points: the
        first half of :meth:`evaluate`, so a renderer can colour only the samples that matter."""

    def colour_from(self, features, directions):
        """rgb TensorXf (3, N) from (C, N) :meth:`density_and_features` features of points seen
        along (3, N) unit directions: the second half of :meth:`evaluate`."""

    def parameters(self, prefix: str = "") -> dict:
        """Name -> TensorXf of every parameter, names prefixed with ``prefix``."""

    def load_parameters(self, values: Mapping, prefix: str = "") -> None:
        """Take the parameters from ``values[prefix + name]`` (a dict or an optimizer)."""

    def to_numpy(self) -> dict[str, np.ndarray]:
        """Name -> float32 numpy copy of every parameter."""

    def from_numpy(self, arrays: Mapping[str, np.ndarray]) -> None:
        """Load parameters from numpy arrays."""


class ParameterSet:
    """The parameter half of :class:`RadianceField`: a flat name -> TensorXf dict.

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
        """Load parameters from numpy arrays (shapes as in :meth:`parameter_shapes`)."""
        self.load_parameters({name: backend.TensorXf(np.ascontiguousarray(array, dtype=np.float32))
                              for name, array in arrays.items()})
