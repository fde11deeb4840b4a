"""The NeRF model: a coarse field, optionally a fine field, and how rays flow through them.

    rays -> clip to the scene box -> Nc stratified intervals -> coarse field -> composite
         -> (if Nf > 0) Nf importance samples from the coarse weights, merged with the
            coarse edges into Nc + Nf intervals -> fine field -> composite

With an occupancy grid (``grid_resolution > 0``) samples in empty cells are removed
before a field runs, and with ``termination_threshold > 0`` the fine field skips samples
behind the point where the coarse pass's transmittance fell below the threshold.
The fields are SingleNeRF MLPs (``field = 'nerf'``) or hash-grid fields (``'hash'``).

With ``samples_fine = 0`` this is the reference's SingleNeRF; with ``samples_fine > 0``
its DoubleNeRF, trained with loss = MSE(coarse) + MSE(fine).
"""

from __future__ import annotations

from typing import NamedTuple

import drjit as dr
import numpy as np

from mi_nerf import backend, culling, render, sampling
from mi_nerf.config import TrainConfig
from mi_nerf.encoding import normalize_to_box
from mi_nerf.field import FieldConfig, ParameterSet, SingleNeRF
from mi_nerf.hash_field import HashFieldConfig, HashNeRF
from mi_nerf.occupancy import OccupancyGrid
from mi_nerf.rays import RayBatch


class ModelOutput(NamedTuple):
    """The rendered rays of each field; ``fine`` is None for a SingleNeRF."""

    coarse: render.RenderedRays
    fine: render.RenderedRays | None
    coarse_samples: int = 0
    """Samples the coarse field was evaluated at (after culling)."""
    fine_samples: int = 0
    """Samples the fine field was evaluated at (after culling)."""

    @property
    def final(self) -> render.RenderedRays:
        """The best estimate: the fine field's when there is one."""
        return self.fine if self.fine is not None else self.coarse


def make_field(config: TrainConfig, seed: int):
    """The field a TrainConfig asks for: a SingleNeRF MLP or a hash-grid field."""
    if config.field == "hash":
        return HashNeRF(HashFieldConfig(levels=config.hash_levels, table_size_log2=config.hash_table_log2,
                                        base_resolution=config.hash_base_resolution,
                                        finest_resolution=config.hash_finest_resolution,
                                        hidden_width=config.width, colour_width=config.width,
                                        direction_frequencies=config.direction_frequencies), seed)
    return SingleNeRF(field_config(config), seed)


def field_config(config: TrainConfig) -> FieldConfig:
    """The FieldConfig that a TrainConfig describes."""
    return FieldConfig(depth=config.depth, width=config.width, skip_layer=None if config.skip_layer < 0 else config.skip_layer,
                       direction_width=config.direction_width,
                       position_frequencies=config.position_frequencies,
                       direction_frequencies=config.direction_frequencies,
                       density_activation=config.density_activation, deterministic=config.deterministic)


class NeRFModel:
    """Coarse (+ fine) fields over a scene box, with near/far limits and an optional grid.

    box_min, box_max: the scene's bounding box (scene units); near, far: the range of t.
    """

    def __init__(self, config: TrainConfig, box_min, box_max, near: float, far: float):
        self.config = config
        self.box_min = [float(value) for value in box_min]
        self.box_max = [float(value) for value in box_max]
        self.near, self.far = float(near), float(far)
        self.coarse = make_field(config, config.seed)
        self.fine = make_field(config, config.seed + 1) if config.samples_fine > 0 else None
        self.grid: OccupancyGrid | None = None
        if config.grid_resolution > 0:
            spacing = float(np.linalg.norm(np.subtract(self.box_max, self.box_min))) / config.samples_coarse
            self.grid = OccupancyGrid(self.box_min, self.box_max, config.grid_resolution, spacing,
                                      config.grid_threshold, config.grid_decay)

    def fields(self) -> dict[str, ParameterSet]:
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

    def density(self, points):
        """Coarse-field density at (3, N) points in scene units: TensorXf (N,) (grid updates)."""
        return self.coarse.density_at(normalize_to_box(points, self.box_min, self.box_max))

    def _field_at(self, field, points, directions):
        return field.evaluate(normalize_to_box(points, self.box_min, self.box_max), directions)

    def _evaluate(self, field: ParameterSet, rays: RayBatch, edges, stop=None) -> tuple[render.RenderedRays, int]:
        """Composite ``field`` over the intervals ``edges``; returns (rays, samples evaluated).

        Without a grid and without ``stop`` every sample is evaluated. Otherwise only the
        samples of non-empty intervals in occupied grid cells (with a grid) whose midpoint
        lies before the ray's ``stop`` distance (Float (R), early termination) are; the
        others count as empty space (density 0).
        """
        _, _, TensorXf, _ = backend.array_types()
        samples = edges.shape[1] - 1
        midpoints = sampling.interval_midpoints(edges)
        points = sampling.sample_positions(rays.origins, rays.directions, midpoints)
        directions = sampling.sample_directions(rays.directions, samples)
        if self.grid is None and stop is None:
            sigma, colour = self._field_at(field, points, directions)
            return render.composite_rays(sigma, colour, edges, rays.z_scale), dr.width(midpoints.array)
        keep = dr.detach(sampling.interval_lengths(edges).array) > 0
        if self.grid is not None:
            keep &= self.grid.query(points)
        if stop is not None:
            keep &= midpoints.array <= dr.repeat(stop, samples)
        index, inverse, kept = culling.compact(keep)
        if kept == 0:
            sigma, colour = dr.zeros(TensorXf, (dr.width(keep),)), dr.zeros(TensorXf, (3, dr.width(keep)))
        else:
            sigma, colour = self._field_at(field, culling.select_columns(points, index),
                                           culling.select_columns(directions, index))
            sigma = culling.expand_columns(dr.reshape(TensorXf, sigma, (1, dr.width(index))), inverse, keep)
            colour = culling.expand_columns(colour, inverse, keep)
        return render.composite_rays(sigma, colour, edges, rays.z_scale), kept

    def __call__(self, rays: RayBatch, rng=None) -> ModelOutput:
        """Render a batch of rays. ``rng``: a ``drjit.rng`` generator (training) or None."""
        t_start, t_end, _ = sampling.clip_to_box(rays.origins, rays.directions, self.box_min, self.box_max,
                                                 self.near, self.far)
        edges = sampling.stratified_edges(t_start, t_end, self.config.samples_coarse, rng)
        coarse, coarse_count = self._evaluate(self.coarse, rays, edges)
        if self.fine is None:
            return ModelOutput(coarse, None, coarse_count, 0)
        fine_t = sampling.importance_samples(edges, coarse.weights, self.config.samples_fine, rng)
        stop = None
        if self.config.termination_threshold > 0:
            stop = culling.stop_distance(edges, coarse.weights, self.config.termination_threshold)
        fine, fine_count = self._evaluate(self.fine, rays, sampling.merge_sorted(edges, fine_t), stop)
        return ModelOutput(coarse, fine, coarse_count, fine_count)


def colour_mse(rendered: render.RenderedRays, target):
    """Mean squared error over the R rays and 3 channels; target: Array3f (R)."""
    _, _, TensorXf, _ = backend.array_types()
    flat_target = TensorXf(dr.ravel(target, order="C"), (3, dr.width(target)))
    return dr.mean(dr.square(rendered.colour - flat_target), axis=None)
