"""The NeRF model: a coarse field, optionally a fine field, and how rays flow through them.

    rays -> clip to the scene box -> Nc stratified intervals -> coarse field -> composite
         -> (if Nf > 0) Nf importance samples from the coarse weights, merged with the
            coarse edges into Nc + Nf intervals -> fine field -> composite

With ``samples_fine = 0`` this is the reference's SingleNeRF; with ``samples_fine > 0``
its DoubleNeRF, trained with loss = MSE(coarse) + MSE(fine).
"""

from __future__ import annotations

from typing import NamedTuple

import drjit as dr
import numpy as np

from mi_nerf import backend, render, sampling
from mi_nerf.config import TrainConfig
from mi_nerf.encoding import encode_directions, encode_positions
from mi_nerf.field import FieldConfig, SingleNeRF
from mi_nerf.rays import RayBatch


class ModelOutput(NamedTuple):
    """The rendered rays of each field; ``fine`` is None for a SingleNeRF."""

    coarse: render.RenderedRays
    fine: render.RenderedRays | None

    @property
    def final(self) -> render.RenderedRays:
        """The best estimate: the fine field's when there is one."""
        return self.fine if self.fine is not None else self.coarse


def field_config(config: TrainConfig) -> FieldConfig:
    """The FieldConfig that a TrainConfig describes."""
    return FieldConfig(depth=config.depth, width=config.width, skip_layer=None if config.skip_layer < 0 else config.skip_layer,
                       direction_width=config.direction_width,
                       position_frequencies=config.position_frequencies,
                       direction_frequencies=config.direction_frequencies,
                       density_activation=config.density_activation)


class NeRFModel:
    """Coarse (+ fine) SingleNeRF fields over a scene box, with near/far limits.

    box_min, box_max: the scene's bounding box (scene units); near, far: the range of t.
    """

    def __init__(self, config: TrainConfig, box_min, box_max, near: float, far: float):
        self.config = config
        self.box_min = [float(value) for value in box_min]
        self.box_max = [float(value) for value in box_max]
        self.near, self.far = float(near), float(far)
        shape = field_config(config)
        self.coarse = SingleNeRF(shape, seed=config.seed)
        self.fine = SingleNeRF(shape, seed=config.seed + 1) if config.samples_fine > 0 else None

    def fields(self) -> dict[str, SingleNeRF]:
        """Prefix -> field, e.g. {'coarse.': ..., 'fine.': ...}."""
        fields = {"coarse.": self.coarse}
        if self.fine is not None:
            fields["fine."] = self.fine
        return fields

    def parameters(self) -> dict:
        """Every parameter, names prefixed by field ('coarse.trunk.0.weight', ...)."""
        return {name: value for prefix, field in self.fields().items() for name, value in field.parameters(prefix).items()}

    def load_parameters(self, values) -> None:
        """Use the (optimizer's) current values for every field."""
        for prefix, field in self.fields().items():
            field.load_parameters(values, prefix)

    def to_numpy(self) -> dict[str, np.ndarray]:
        """All parameters as numpy arrays (prefixed names)."""
        return {prefix + name: value for prefix, field in self.fields().items() for name, value in field.to_numpy().items()}

    def from_numpy(self, arrays: dict[str, np.ndarray]) -> None:
        """Load prefixed numpy parameters (as written by :meth:`to_numpy`)."""
        for prefix, field in self.fields().items():
            field.from_numpy({name[len(prefix):]: value for name, value in arrays.items() if name.startswith(prefix)})

    def _evaluate(self, field: SingleNeRF, rays: RayBatch, edges) -> render.RenderedRays:
        samples = edges.shape[1] - 1
        points = sampling.sample_positions(rays.origins, rays.directions, sampling.interval_midpoints(edges))
        positions = encode_positions(points, self.box_min, self.box_max, field.config.position_frequencies)
        directions = encode_directions(sampling.sample_directions(rays.directions, samples),
                                       field.config.direction_frequencies)
        sigma, colour = field(positions, directions)
        return render.composite_rays(sigma, colour, edges, rays.z_scale)

    def __call__(self, rays: RayBatch, rng=None) -> ModelOutput:
        """Render a batch of rays. ``rng``: a ``drjit.rng`` generator (training) or None."""
        t_start, t_end, _ = sampling.clip_to_box(rays.origins, rays.directions, self.box_min, self.box_max,
                                                 self.near, self.far)
        edges = sampling.stratified_edges(t_start, t_end, self.config.samples_coarse, rng)
        coarse = self._evaluate(self.coarse, rays, edges)
        if self.fine is None:
            return ModelOutput(coarse, None)
        fine_t = sampling.importance_samples(edges, coarse.weights, self.config.samples_fine, rng)
        fine = self._evaluate(self.fine, rays, sampling.merge_sorted(edges, fine_t))
        return ModelOutput(coarse, fine)


def colour_mse(rendered: render.RenderedRays, target):
    """Mean squared error over the R rays and 3 channels; target: Array3f (R)."""
    _, _, TensorXf, _ = backend.array_types()
    flat_target = TensorXf(dr.ravel(target, order="C"), (3, dr.width(target)))
    return dr.mean(dr.square(rendered.colour - flat_target), axis=None)
