"""The NeRF model: a coarse field, optionally a fine field, and how rays flow through them.

    rays -> clip to the scene box -> Nc stratified intervals -> coarse field -> composite
         -> (if Nf > 0) Nf importance samples from the coarse weights, merged with the
            coarse edges into Nc + Nf intervals -> fine field -> composite

With an occupancy grid (``sampling.grid_resolution > 0``) samples in empty cells are
removed before a field runs, and with ``sampling.termination_threshold > 0`` rays stop once
they are opaque: the fine field skips samples behind the point where the coarse pass's
transmittance fell below the threshold, and a single-field model marches its samples in
segments, evaluating each segment only on the rays still transparent enough. The fields are :class:`~mi_nerf.fields.mlp_field.MLPField` MLPs (``field.kind =
'mlp'``) or :class:`~mi_nerf.fields.hash_field.HashGridField` (``'hash'``).

Rendering without gradients (:meth:`NeRFModel.render`) takes a packed path for a
single-field model (mi_nerf.rendering.march) and this dense one otherwise.

With ``samples_fine = 0`` this is the reference's SingleNeRF; with ``samples_fine > 0`` its
DoubleNeRF. :meth:`NeRFModel.get_loss_dict` names the loss terms (nerfstudio's
``get_loss_dict``); the training step weighs and sums them.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import drjit as dr
import numpy as np

from mi_nerf import backend, losses
from mi_nerf.rendering import culling, march, compositing, sampling
from mi_nerf.fields.base_field import RadianceField
from mi_nerf.config import HashFieldConfig, LossConfig, TrainConfig
from mi_nerf.data.splits import SceneBounds
from mi_nerf.fields.encoding import normalize_to_box
from mi_nerf.fields.hash_field import HashGridField
from mi_nerf.fields.mlp_field import MLPField
from mi_nerf.rendering.occupancy import OccupancyGrid
from mi_nerf.data.rays import RayBatch


class ModelOutput(NamedTuple):
    """The rendered rays of each pass; ``fine`` is None for a SingleNeRF."""

    coarse: compositing.RenderedRays
    fine: compositing.RenderedRays | None
    coarse_samples: int = 0
    """Samples the coarse field was evaluated at (after culling)."""
    fine_samples: int = 0
    """Samples the fine field was evaluated at (after culling)."""
    final_edges: object = None
    """TensorXf (R, S + 1): the interval edges of the final pass."""

    @property
    def final(self) -> compositing.RenderedRays:
        """The best estimate: the fine pass's when there is one."""
        return self.fine if self.fine is not None else self.coarse


def make_field(config: TrainConfig, seed: int) -> RadianceField:
    """The field ``config.field`` describes, initialised from ``seed``."""
    if isinstance(config.field, HashFieldConfig):
        return HashGridField(config.field, seed)
    return MLPField(config.field, seed, config.deterministic)


class NeRFModel:
    """Coarse (+ fine) fields over a scene box, with near/far limits and an optional grid."""

    def __init__(self, config: TrainConfig, bounds: SceneBounds):
        self.config = config
        self.box_min = [float(value) for value in bounds.box[0]]
        self.box_max = [float(value) for value in bounds.box[1]]
        self.near, self.far = float(bounds.near), float(bounds.far)
        self.coarse = make_field(config, config.seed)
        self.fine = make_field(config, config.seed + 1) if config.double else None
        self.grid: OccupancyGrid | None = None
        sampling_config = config.sampling
        if sampling_config.grid_resolution > 0:
            spacing = self.diagonal / sampling_config.samples_coarse
            self.grid = OccupancyGrid(self.box_min, self.box_max, sampling_config.grid_resolution, spacing,
                                      sampling_config.grid_threshold, sampling_config.grid_decay)

    def fields(self) -> dict[str, RadianceField]:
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

    def _field_at(self, field: RadianceField, points, directions):
        return field.evaluate(normalize_to_box(points, self.box_min, self.box_max), directions)

    def _evaluate(self, field: RadianceField, rays: RayBatch, edges, stop=None, in_segments: bool = False
                  ) -> tuple[compositing.RenderedRays, int]:
        """Composite ``field`` over the intervals ``edges``; returns (rays, samples evaluated).

        Without a grid, ``stop`` or ``in_segments`` every sample is evaluated. Otherwise only
        the samples of non-empty intervals in occupied grid cells (with a grid) whose midpoint
        lies before the ray's ``stop`` distance (Float (R), early termination from an earlier
        pass) are, and with ``in_segments`` only those of rays not yet opaque
        (:meth:`_evaluate_in_segments`); the others count as empty space (density 0).
        """
        samples = edges.shape[1] - 1
        midpoints = sampling.interval_midpoints(edges)
        points = sampling.sample_positions(rays.origins, rays.directions, midpoints)
        directions = sampling.sample_directions(rays.directions, samples)
        if self.grid is None and stop is None and not in_segments:
            sigma, colour = self._field_at(field, points, directions)
            return compositing.composite_rays(sigma, colour, edges, rays.z_scale), dr.width(midpoints.array)
        keep = dr.detach(sampling.interval_lengths(edges).array) > 0
        if self.grid is not None:
            keep &= self.grid.query(points)
        if stop is not None:
            keep &= midpoints.array <= dr.repeat(stop, samples)
        if in_segments:
            sigma, colour, kept = self._evaluate_in_segments(field, points, directions, keep, edges)
        else:
            sigma, colour, kept = self._evaluate_kept(field, points, directions, keep)
        return compositing.composite_rays(sigma, colour, edges, rays.z_scale), kept

    def _evaluate_kept(self, field: RadianceField, points, directions, keep):
        """(sigma (1, N), colour (3, N), kept count): ``field`` run on the columns of
        ``keep`` (Bool (N)) only, zeros elsewhere (mi_nerf.rendering.culling)."""
        index, inverse, kept = culling.compact(keep)
        if kept == 0:
            count = dr.width(keep)
            return dr.zeros(backend.TensorXf, (1, count)), dr.zeros(backend.TensorXf, (3, count)), 0
        sigma, colour = self._field_at(field, culling.select_columns(points, index),
                                       culling.select_columns(directions, index))
        sigma = culling.expand_columns(dr.reshape(backend.TensorXf, sigma, (1, dr.width(index))), inverse, keep)
        return sigma, culling.expand_columns(colour, inverse, keep), kept

    def _evaluate_in_segments(self, field: RadianceField, points, directions, keep, edges):
        """Early termination in a single pass (instant-ngp, nerfacc): evaluate each ray's kept
        samples in order, in segments of ``sampling.segment_samples``, then twice, four times
        as many (each segment costs a fixed amount of tracing, so they grow), each segment only
        on the rays whose transmittance before it, exp(-sum sigma delta) over the samples
        evaluated so far, is still at least ``sampling.termination_threshold``; the live
        rays' samples are compacted, so the field runs only on them. A skipped sample would
        have had weight below the threshold. Returns (sigma (1, N), colour (3, N), kept count)."""
        ray_count, samples = edges.shape[0], edges.shape[1] - 1
        limit = -math.log(self.config.sampling.termination_threshold)
        lengths = dr.detach(sampling.interval_lengths(edges).array)
        # Each sample's rank among its ray's kept samples.
        rank = backend.UInt32(dr.block_prefix_sum(backend.Float(keep), samples, exclusive=True))
        optical_depth = dr.zeros(backend.Float, ray_count)
        sigma = dr.zeros(backend.TensorXf, (1, ray_count * samples))
        colour = dr.zeros(backend.TensorXf, (3, ray_count * samples))
        kept_total = 0
        for first, end in march.segment_bounds(samples, self.config.sampling.segment_samples):
            alive = dr.repeat(optical_depth < limit, samples)
            part_sigma, part_colour, kept = self._evaluate_kept(
                field, points, directions, keep & alive & (rank >= first) & (rank < end))
            if kept == 0:  # every live ray has run out of kept samples (or none is live)
                break
            sigma, colour, kept_total = sigma + part_sigma, colour + part_colour, kept_total + kept
            optical_depth += dr.block_sum(dr.detach(part_sigma.array) * lengths, samples)
        return sigma, colour, kept_total

    def __call__(self, rays: RayBatch, rng=None) -> ModelOutput:
        """Render a batch of rays. ``rng``: a ``drjit.rng`` generator (training) or None."""
        sampling_config = self.config.sampling
        t_start, t_end, _ = sampling.clip_to_box(rays.origins, rays.directions, self.box_min, self.box_max,
                                                 self.near, self.far)
        edges = sampling.stratified_edges(t_start, t_end, sampling_config.samples_coarse, rng)
        terminate = sampling_config.termination_threshold > 0
        coarse, coarse_count = self._evaluate(self.coarse, rays, edges, in_segments=terminate and self.fine is None)
        if self.fine is None:
            return ModelOutput(coarse, None, coarse_count, 0, edges)
        fine_t = sampling.importance_samples(edges, coarse.weights, sampling_config.samples_fine, rng)
        stop = None
        if terminate:
            stop = culling.stop_distance(edges, coarse.weights, sampling_config.termination_threshold)
        fine_edges = sampling.merge_sorted(edges, fine_t)
        fine, fine_count = self._evaluate(self.fine, rays, fine_edges, stop)
        return ModelOutput(coarse, fine, coarse_count, fine_count, fine_edges)

    def render(self, rays: RayBatch, packed: bool = True) -> ModelOutput:
        """Render a batch of rays deterministically and without gradients (evaluation, video):
        a single-field model marches packed (:func:`mi_nerf.rendering.march.march`, no per-sample
        weights), a coarse + fine one, or any with ``packed=False`` (for comparison), takes
        :meth:`__call__`'s dense path."""
        if self.fine is not None or not packed:
            with dr.suspend_grad():
                return self(rays, rng=None)
        rendered, count = march.march(self, rays)
        return ModelOutput(rendered, None, count)

    def get_loss_dict(self, output: ModelOutput, batch: RayBatch) -> dict:
        """The named, unweighted loss terms of a rendered batch (Float, one entry each);
        terms whose weight (:func:`loss_weights`) is 0 are not built.

        - ``colour``: MSE of the final pass's colour against the target, both on the batch's
          background when it has one (random backgrounds), else on white;
        - ``coarse_colour`` (coarse + fine models): the same for the coarse pass;
        - ``opacity``: MSE of the final pass's accumulated opacity against the alpha;
        - ``distortion``: mip-NeRF 360's distortion of the final pass's weights, t in units
          of the box diagonal.
        """
        weights = loss_weights(self.config.loss)
        passes = {"colour": output.final} | ({"coarse_colour": output.coarse} if output.fine is not None else {})
        terms = {}
        for name, rendered in passes.items():
            colour = rendered.colour
            if batch.background is not None:
                colour = compositing.over_background(colour, rendered.opacity, batch.background)
            terms[name] = losses.colour_mse(colour, batch.target)
        if weights["opacity"] > 0:
            terms["opacity"] = losses.opacity_mse(output.final.opacity, batch.alpha)
        if weights["distortion"] > 0:
            terms["distortion"] = losses.distortion(output.final.weights, output.final_edges, self.diagonal)
        return terms

    @property
    def diagonal(self) -> float:
        """Length of the scene box's diagonal (scene units)."""
        return float(np.linalg.norm(np.subtract(self.box_max, self.box_min)))


def loss_weights(config: LossConfig, progress: float = 0.0) -> dict[str, float]:
    """The weight of each term of :meth:`NeRFModel.get_loss_dict` at ``progress`` = step /
    iterations in [0, 1] (a term without a weight here is an error, so a new term cannot be
    silently left out of the loss)."""
    return {"colour": 1.0, "coarse_colour": config.coarse_weight, "opacity": config.opacity_weight,
            "distortion": config.distortion_weight * config.distortion_decay**progress}
