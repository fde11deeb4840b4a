"""The NeRF model: a coarse field, optionally a fine field, and how rays flow through them.

    rays -> clip to the scene box -> Nc stratified intervals -> coarse field -> composite
         -> (if Nf > 0) Nf importance samples from the coarse weights, merged with the
            coarse edges into Nc + Nf intervals -> fine field -> composite

With an occupancy grid (``sampling.grid_resolution > 0``) samples in empty cells are
removed before a field runs, and with ``sampling.termination_threshold > 0`` rays stop once
they are opaque: the fine field skips samples behind the point where the coarse pass's
transmittance fell below the threshold, and a single-field model marches its samples in
segments, evaluating each segment only on the rays still transparent enough. The fields are :class:`~mi_nerf.fields.mlp_field.MLPField` MLPs (``field.kind =
'mlp'``), :class:`~mi_nerf.fields.hash_field.HashGridField` (``'hash'``) or the surface field
:class:`~mi_nerf.fields.sdf_field.SDFField` (``'sdf'``).

The field/renderer boundary: every pass is composited from the optical thickness tau of its
intervals (mi_nerf.rendering.compositing). A density field (``hands = DENSITY``) hands
sigma at the midpoints and tau = sigma delta; the SDF field (``INTERVAL_OPACITY``) hands
NeuS's interval opacities alpha, from box-normalised midpoints, directions and lengths,
and tau = -log(1 - alpha). A culled sample has sigma = 0 or alpha = 0, i.e. tau = 0, either
way. The SDF field's gradients at the evaluated samples also give the eikonal and
curvature terms (``ModelOutput.surface_terms``); its occupancy grid keeps the cells the
surface may cross (:meth:`NeRFModel.density`).

Layouts: a coarse + fine model composites every pass in a dense (R, S) layout, zeros at the
culled samples (the fine pass's importance sampling needs the coarse pass's (R, S) weights).
A single-field model trains packed (``sampling.packed``, mi_nerf.rendering.packed): only its
kept samples, in flat per-ray runs, enter the field, the compositing and the distortion
loss, with the same loss and gradients to float rounding. Rendering without gradients
(:meth:`NeRFModel.render`) takes the packed march (mi_nerf.rendering.march) for a
single-field model and the dense path otherwise; an SDF model's depth can also be its
surface itself (:meth:`NeRFModel.surface_distance`).

With ``samples_fine = 0`` this is the reference's SingleNeRF; with ``samples_fine > 0`` its
DoubleNeRF. :meth:`NeRFModel.get_loss_dict` names the loss terms (nerfstudio's
``get_loss_dict``); the training step weighs and sums them.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import drjit as dr
import numpy as np

from mi_nerf import backend, losses, memory
from mi_nerf.rendering import culling, march, compositing, packed, sampling, zero_crossing
from mi_nerf.fields.base_field import DENSITY, INTERVAL_OPACITY, RadianceField, field_hands
from mi_nerf.config import HashFieldConfig, LossConfig, SDFFieldConfig, TrainConfig
from mi_nerf.data.splits import SceneBounds
from mi_nerf.fields.encoding import normalize_to_box
from mi_nerf.fields.hash_field import HashGridField
from mi_nerf.fields.mlp_field import MLPField
from mi_nerf.fields import sdf_field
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
    surface_terms: dict | None = None
    """SDF fields: 'eikonal' and 'curvature', Float (1) each, the mean of
    mi_nerf.losses' residuals over every sample the fields were evaluated at; None for
    density fields."""
    packed: packed.PackedIntervals | None = None
    """A packed pass (a single-field model's training, ``sampling.packed``): its intervals and
    weights, for the distortion loss; None on the dense path (``final_edges`` and the
    weights of ``final`` hold them there)."""

    @property
    def final(self) -> compositing.RenderedRays:
        """The best estimate: the fine pass's when there is one."""
        return self.fine if self.fine is not None else self.coarse


class FieldSamples(NamedTuple):
    """A field's outputs at N samples, as the renderer takes them (module docstring)."""

    values: object
    """TensorXf (N,) or (1, N): sigma (1 / scene unit) of a density field, tau of an SDF field's intervals."""
    colour: object
    """TensorXf (3, N)."""
    residuals: object
    """TensorXf (2, N), the eikonal and curvature residuals of an SDF field (0 at samples not
    evaluated); None for a density field."""



def make_field(config: TrainConfig, seed: int) -> RadianceField:
    """The field ``config.field`` describes, initialised from ``seed``."""
    if isinstance(config.field, SDFFieldConfig):
        return sdf_field.SDFField(config.field, seed)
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
        """Coarse-field density at (3, N) points in scene units, TensorXf (N,) (1 / scene unit), for
        the occupancy grid's updates. An SDF field's is the density that makes an interval of
        the grid's spacing delta = diagonal / samples_coarse as opaque as
        :func:`mi_nerf.fields.sdf_field.cell_opacity` says one in the point's cell may be:
        -log(1 - alpha) / delta, so the grid's alpha threshold means the same for both."""
        normalised = normalize_to_box(points, self.box_min, self.box_max)
        if field_hands(self.coarse) == DENSITY:
            return self.coarse.density_at(normalised)
        settings = self.config.sampling
        # Box-normalised units: the box's diagonal is 2 sqrt(3), a cell's 2 sqrt(3) / G.
        alpha = sdf_field.cell_opacity(self.coarse.sdf_at(normalised), 2.0 * math.sqrt(3.0) / settings.grid_resolution,
                                       2.0 * math.sqrt(3.0) / settings.samples_coarse, self.coarse.sharpness)
        return compositing.thickness_from_opacity(alpha) * (settings.samples_coarse / self.diagonal)

    def field_samples(self, field: RadianceField, points, directions, lengths, step: int | None) -> FieldSamples:
        """``field`` at the (3, N) midpoints ``points`` (scene units) of intervals of
        ``lengths`` (1, N) along unit ``directions`` (3, N), as :class:`FieldSamples`: a density
        field's sigma; an SDF field's tau = -log(1 - alpha), in box-normalised space (the
        directions scaled by the box and renormalised, the lengths scaled alike), and its
        eikonal and curvature residuals."""
        normalised = normalize_to_box(points, self.box_min, self.box_max)
        if field_hands(field) == DENSITY:
            sigma, colour = field.evaluate(normalised, directions)
            return FieldSamples(sigma, colour, None)
        count = points.shape[1]
        scale = backend.TensorXf([2.0 / (high - low) for low, high in zip(self.box_min, self.box_max)], shape=(3, 1))
        scaled = directions * scale
        stretch = dr.sqrt(dr.sum(dr.square(scaled), axis=0))
        unit = scaled / dr.reshape(backend.TensorXf, stretch, (1, count))
        surface = field.evaluate_intervals(normalised, unit, dr.reshape(backend.TensorXf, lengths, (count,)) * stretch,
                                           step)
        curvature = (dr.zeros(backend.TensorXf, (count,)) if surface.laplacian is None  # tetrahedral: no term
                     else losses.curvature_residuals(surface.laplacian))
        residuals = dr.concat([dr.reshape(backend.TensorXf, values, (1, count)) for values in (
            losses.eikonal_residuals(surface.gradient), curvature)], axis=0)
        thickness = compositing.thickness_from_opacity(surface.alpha)
        return FieldSamples(thickness, surface.rgb, residuals)

    def _composite(self, field: RadianceField, samples: FieldSamples, edges, rays: RayBatch):
        """The rendered rays of ``samples`` over ``edges``: one renderer, fed densities or tau."""
        if field_hands(field) == DENSITY:
            return compositing.composite_rays(samples.values, samples.colour, edges, rays.z_scale)
        return compositing.composite_thickness(samples.values, samples.colour, edges, rays.z_scale)

    def _candidates(self, rays: RayBatch, edges, stop=None):
        """The R S candidate samples of the intervals ``edges`` (R, S + 1): ((points (3, R S),
        directions (3, R S), lengths (1, R S)) TensorXf, scene units; midpoints TensorXf (R, S);
        Bool (R S) keep: the non-empty intervals in occupied grid cells (with a grid) whose
        midpoint lies before the ray's ``stop`` distance (Float (R), early termination from an
        earlier pass, or None))."""
        samples = edges.shape[1] - 1
        midpoints = sampling.interval_midpoints(edges)
        points = sampling.sample_positions(rays.origins, rays.directions, midpoints)
        directions = sampling.sample_directions(rays.directions, samples)
        lengths = dr.reshape(backend.TensorXf, dr.detach(sampling.interval_lengths(edges).array),
                             (1, dr.width(midpoints.array)))
        keep = lengths.array > 0
        if self.grid is not None:
            keep &= self.grid.query(points)
        if stop is not None:
            keep &= midpoints.array <= dr.repeat(stop, samples)
        return (points, directions, lengths), midpoints, keep

    def _evaluate(self, field: RadianceField, rays: RayBatch, edges, stop=None, in_segments: bool = False,
                  step: int | None = None) -> tuple[compositing.RenderedRays, int, object]:
        """Composite ``field`` over the intervals ``edges`` in the dense (R, S) layout; returns
        (rays, samples evaluated, residual sums: TensorXf (2,) of the eikonal and curvature
        residuals over them, or None).

        Only the kept samples of :meth:`_candidates` are evaluated (without a grid or
        ``stop``, the non-empty intervals: a ray that misses the box costs no field sample),
        and with ``in_segments`` only those of rays not yet opaque (:meth:`_in_segments`); the
        others count as empty space (tau 0), which is what they would composite to anyway.
        ``step``: the training step (the SDF field's cos-annealing), None when rendering.
        """
        columns, _, keep = self._candidates(rays, edges, stop)
        if in_segments:
            counts = dr.block_sum(backend.UInt32(keep), edges.shape[1] - 1)
            index, kept, found, _ = self._in_segments(field, rays, edges, dr.compress(keep), counts, step)
            field_samples = self._expand(field, found, _flags(index, kept, dr.width(keep)))
        else:
            index, inverse, kept = culling.compact(keep)
            if kept == dr.width(keep):  # nothing to skip: no gathers
                field_samples = self.field_samples(field, *columns, step)
            else:
                found = None if kept == 0 else self.field_samples(field, *_selected(columns, index), step)
                field_samples = self._expand(field, found, keep, inverse)
        residual_sums = None if field_samples.residuals is None else dr.sum(field_samples.residuals, axis=1)
        return self._composite(field, field_samples, edges, rays), kept, residual_sums

    @staticmethod
    def _expand(field: RadianceField, found: FieldSamples | None, keep, inverse=None) -> FieldSamples:
        """:class:`FieldSamples` of N columns from those of the samples ``keep`` (Bool (N)) in
        order (None: there are none), zeros elsewhere (mi_nerf.rendering.culling); ``inverse``:
        :func:`~mi_nerf.rendering.culling.compact`'s of ``keep``, when it was compacted."""
        count = dr.width(keep)
        if found is None:
            residuals = None if field_hands(field) == DENSITY else dr.zeros(backend.TensorXf, (2, count))
            return FieldSamples(dr.zeros(backend.TensorXf, (1, count)), dr.zeros(backend.TensorXf, (3, count)),
                                residuals)
        if inverse is None:
            inverse = dr.prefix_sum(backend.UInt32(keep))
        values = dr.reshape(backend.TensorXf, found.values, (1, dr.width(found.values.array)))
        return FieldSamples(*(None if tensor is None else culling.expand_columns(tensor, inverse, keep)
                              for tensor in (values, found.colour, found.residuals)))

    def _evaluate_packed(self, field: RadianceField, rays: RayBatch, edges, in_segments: bool, step: int | None):
        """Composite ``field`` over the kept samples of ``edges`` (R, S + 1), packed
        (mi_nerf.rendering.packed): :meth:`_kept_intervals`, with ``in_segments`` only those of
        rays not yet opaque (:meth:`_in_segments`). Returns (rendered rays, packed intervals,
        samples evaluated, residual sums as :meth:`_evaluate`)."""
        samples = edges.shape[1] - 1
        ids, counts = self._kept_intervals(rays, edges)
        if in_segments:
            index, kept, found, counts = self._in_segments(field, rays, edges, ids, counts, step)
        else:
            index, kept = culling.padded(ids), dr.width(ids)
            found = None if kept == 0 else self.field_samples(field, *self._interval_columns(rays, edges, index), step)
        if kept == 0:  # no sample anywhere: one padding entry, every ray empty
            index = dr.zeros(backend.UInt32, 1)
            found = FieldSamples(dr.zeros(backend.TensorXf, (1, 1)), dr.zeros(backend.TensorXf, (3, 1)),
                                 None if field_hands(field) == DENSITY else dr.zeros(backend.TensorXf, (2, 1)))
        segments = packed.segments_of(index, kept, counts, samples)
        near, far = _edges_at(edges, index)
        thickness = _thickness(field, found.values, far - near)
        colour = backend.as_array3f(found.colour)
        # Evaluated once here: left lazy, each of the compositing's scans recomputed the
        # field's last layers (an sdf field's opacity from its seven points: a `surface`
        # step took 270 ms packed against 159 ms dense).
        dr.eval(thickness, colour, found.residuals)
        rendered, intervals = packed.composite(thickness, colour, near, far, segments, rays.z_scale)
        residual_sums = None
        if found.residuals is not None:
            valid = backend.TensorXf(dr.concat([dr.select(segments.valid, 1.0, 0.0)] * 2), (2, segments.size))
            residual_sums = dr.sum(found.residuals * valid, axis=1)
        return rendered, intervals, kept, residual_sums

    def _kept_intervals(self, rays: RayBatch, edges):
        """(ids UInt32 (K), counts UInt32 (R)): the flat ids r S + j, increasing, of the
        intervals of ``edges`` (R, S + 1) that :meth:`_candidates` keeps without a ``stop``
        (non-empty, and in occupied grid cells with a grid), and each ray's count; found one
        lane a ray that crosses the box (:func:`~mi_nerf.rendering.culling.pack_in_order`),
        so no (R, S) layout is built."""
        ray_count, samples = edges.shape[0], edges.shape[1] - 1
        values = dr.detach(edges.array)
        counts = dr.zeros(backend.UInt32, ray_count)
        first_edge = dr.arange(backend.UInt32, ray_count) * (samples + 1)
        crossing = dr.compress(dr.gather(backend.Float, values, first_edge + samples)
                               > dr.gather(backend.Float, values, first_edge))
        if dr.width(crossing) == 0:
            return dr.zeros(backend.UInt32, 0), counts
        first_edge = crossing * (samples + 1)
        origin, direction = (dr.gather(backend.Array3f, dr.detach(vectors), crossing)
                             for vectors in (rays.origins, rays.directions))
        dr.eval(values, first_edge, origin, direction)  # a symbolic loop may read no pending result
        grid = self.grid

        def kept(sample):
            near = dr.gather(backend.Float, values, first_edge + sample)
            far = dr.gather(backend.Float, values, first_edge + sample + 1)
            keep = far - near > 0
            return keep if grid is None else keep & grid.occupied_at(dr.fma(direction, 0.5 * (far + near), origin))

        ids, crossing_counts = culling.pack_in_order(kept, dr.width(crossing), samples, crossing * samples)
        dr.scatter(counts, crossing_counts, crossing)
        return ids, counts

    @staticmethod
    def _interval_columns(rays: RayBatch, edges, index):
        """(points (3, P), directions (3, P), lengths (1, P)) TensorXf, scene units, of the
        intervals of flat ids ``index`` (UInt32 (P), r S + j) of ``edges`` (R, S + 1): the
        midpoints o + t d, t = (e_j + e_(j+1)) / 2, :meth:`_candidates`' columns at those ids."""
        near, far = _edges_at(edges, index)
        ray = index // (edges.shape[1] - 1)
        origin, direction = (dr.gather(backend.Array3f, dr.detach(vectors), ray)
                             for vectors in (rays.origins, rays.directions))
        return (backend.as_columns(dr.fma(direction, 0.5 * (far + near), origin)), backend.as_columns(direction),
                backend.TensorXf(far - near, (1, dr.width(index))))

    def _in_segments(self, field: RadianceField, rays: RayBatch, edges, ids, counts, step: int | None):
        """Early termination in a single pass (instant-ngp, nerfacc): evaluate each ray's kept
        samples in order, in segments of ``sampling.segment_samples``, then twice, four times
        as many (each segment costs a fixed amount of tracing, so they grow), each segment
        only on the rays whose transmittance before it, exp(-sum tau) over the samples
        evaluated so far, is still at least ``sampling.termination_threshold``; the live rays'
        samples are compacted, so the field runs only on them. A skipped sample would have
        had weight below the threshold. The segments' outputs are then put in ray order
        (:func:`~mi_nerf.rendering.culling.place_columns`, a permuting scatter whose adjoint is
        a gather). ``ids``: UInt32 (K), the kept samples' flat ids r S + j of ``edges`` (R, S +
        1) in increasing order; ``counts``: UInt32 (R), each ray's. Returns (index UInt32 (P):
        the evaluated samples' flat ids in order, padded; their count; their
        :class:`FieldSamples` (P columns), None if there are none; UInt32 (R): each ray's
        evaluated samples)."""
        samples = edges.shape[1] - 1
        evaluated = dr.zeros(backend.UInt32, dr.width(counts))
        if dr.width(ids) == 0:
            return None, 0, None, evaluated
        limit = -math.log(self.config.sampling.termination_threshold)
        ray = ids // samples
        rank = dr.arange(backend.UInt32, dr.width(ids)) - dr.gather(backend.UInt32, dr.prefix_sum(counts), ray)
        optical_depth = dr.zeros(backend.Float, dr.width(counts))
        parts = []
        for first, end in march.segment_bounds(samples, self.config.sampling.segment_samples):
            alive = optical_depth < limit
            chosen_counts = dr.select(alive, dr.clip(counts, first, end) - first, 0)
            selected, _, kept = culling.compact(dr.gather(backend.Bool, alive, ray) & (rank >= first) & (rank < end))
            if kept == 0:  # every live ray has run out of kept samples (or none is live)
                break
            index = dr.gather(backend.UInt32, ids, selected)
            columns = self._interval_columns(rays, edges, index)
            found = self.field_samples(field, *columns, step)
            parts.append((index, kept, found, dr.gather(backend.UInt32, rank, selected)))
            evaluated += chosen_counts
            segments = packed.segments_of(index, kept, chosen_counts, samples)
            thickness = _thickness(field, dr.detach(found.values), columns[2].array)
            optical_depth += packed.ray_sums([dr.select(segments.valid, thickness, 0.0)], segments)[0]
        if len(parts) <= 1:
            return (None, 0, None, evaluated) if not parts else (*parts[0][:3], evaluated)
        # Each evaluated sample's column in ray order: its ray's offset plus its rank.
        selected, _, kept = culling.compact(rank < dr.gather(backend.UInt32, evaluated, ray))
        index = dr.gather(backend.UInt32, ids, selected)
        offsets = dr.prefix_sum(evaluated)
        places = [dr.gather(backend.UInt32, offsets, part_index // samples) + part_rank
                  for part_index, _, _, part_rank in parts]
        actives = [dr.arange(backend.UInt32, dr.width(part_index)) < dr.opaque(backend.UInt32, part_kept)
                   for part_index, part_kept, _, _ in parts]
        channels = ([dr.reshape(backend.TensorXf, part.values, (1, dr.width(part_index)))
                     for part_index, _, part, _ in parts],
                    [part.colour for _, _, part, _ in parts], [part.residuals for _, _, part, _ in parts])
        found = FieldSamples(*(None if tensors[0] is None else culling.place_columns(tensors, places, actives,
                                                                                     dr.width(index))
                               for tensors in channels))
        return index, kept, found, evaluated

    def __call__(self, rays: RayBatch, rng=None, step: int | None = None) -> ModelOutput:
        """Render a batch of rays. ``rng``: a ``drjit.rng`` generator (training: jittered
        strata, and :meth:`coarse_samples`' count in the grid's warm-up) or None; ``step``:
        the training step (an SDF field's cos-annealing), None when rendering."""
        sampling_config = self.config.sampling
        t_start, t_end, _ = sampling.clip_to_box(rays.origins, rays.directions, self.box_min, self.box_max,
                                                 self.near, self.far)
        edges = sampling.stratified_edges(t_start, t_end, self.coarse_samples(training=rng is not None), rng)
        terminate = sampling_config.termination_threshold > 0
        if memory.trains_packed(self.config):
            coarse, intervals, coarse_count, coarse_sums = self._evaluate_packed(self.coarse, rays, edges, terminate,
                                                                                 step)
            return ModelOutput(coarse, None, coarse_count, 0, None, surface_terms(coarse_sums, None, coarse_count),
                               intervals)
        coarse, coarse_count, coarse_sums = self._evaluate(self.coarse, rays, edges,
                                                           in_segments=terminate and self.fine is None, step=step)
        if self.fine is None:
            return ModelOutput(coarse, None, coarse_count, 0, edges, surface_terms(coarse_sums, None, coarse_count))
        fine_t = sampling.importance_samples(edges, coarse.weights, sampling_config.samples_fine, rng)
        stop = None
        if terminate:
            stop = culling.stop_distance(edges, coarse.weights, sampling_config.termination_threshold)
        fine_edges = sampling.merge_sorted(edges, fine_t)
        fine, fine_count, fine_sums = self._evaluate(self.fine, rays, fine_edges, stop, step=step)
        return ModelOutput(coarse, fine, coarse_count, fine_count, fine_edges,
                           surface_terms(coarse_sums, fine_sums, coarse_count + fine_count))

    def coarse_samples(self, training: bool) -> int:
        """S, the coarse field's stratified samples per ray: ``sampling.warmup_samples`` (when
        set, and at most samples_coarse) for a training pass while the occupancy grid has not
        been refreshed yet, else ``sampling.samples_coarse``."""
        settings = self.config.sampling
        if training and settings.warmup_samples and self.grid is not None and not self.grid.refreshed:
            return min(settings.warmup_samples, settings.samples_coarse)
        return settings.samples_coarse

    def render(self, rays: RayBatch, packed: bool = True) -> ModelOutput:
        """Render a batch of rays deterministically and without gradients (evaluation, video):
        a single-field model marches packed (:func:`mi_nerf.rendering.march.march`, no
        per-sample weights); a coarse + fine one, or any with ``packed=False`` (for comparison),
        takes :meth:`__call__`'s dense path."""
        if self.fine is not None or not packed:
            with dr.suspend_grad():
                return self(rays, rng=None)
        rendered, count = march.march(self, rays)
        return ModelOutput(rendered, None, count)

    @property
    def final_field(self) -> RadianceField:
        """The field the final renders use: the fine one of a coarse + fine model, else the coarse one."""
        return self.fine if self.fine is not None else self.coarse

    @property
    def has_surface(self) -> bool:
        """Whether the final field is a signed distance (an 'sdf' run), so surface depth exists."""
        return field_hands(self.final_field) == INTERVAL_OPACITY

    def surface_distance(self, rays: RayBatch):
        """Float (R): the distance along each ray (scene units) of the final field's first zero
        crossing of f in the scene box, 0 where there is none
        (:func:`mi_nerf.rendering.zero_crossing.first_zero_crossing`, on the uniform edges of
        ``sampling.samples_coarse`` intervals). Only for :attr:`has_surface` models."""
        if not self.has_surface:
            raise ValueError("surface depth needs a signed-distance field (field.kind = 'sdf')")
        field = self.final_field
        settings = self.config.sampling

        def sdf(points):
            return field.sdf_at(normalize_to_box(backend.as_columns(points), self.box_min, self.box_max)).array

        t_start, t_end, _ = sampling.clip_to_box(rays.origins, rays.directions, self.box_min, self.box_max,
                                                 self.near, self.far)
        distance, _ = zero_crossing.first_zero_crossing(sdf, rays.origins, rays.directions, t_start, t_end,
                                                        settings.samples_coarse, settings.segment_samples,
                                                        memory.packed_segment_samples(self.config))
        return distance

    def get_loss_dict(self, output: ModelOutput, batch: RayBatch) -> dict:
        """The named, unweighted loss terms of a rendered batch (Float, one entry each);
        terms whose weight (:func:`loss_weights`) is 0 are not built.

        - ``colour``: MSE of the final pass's colour against the target, both on the batch's
          background when it has one (random backgrounds), else on white;
        - ``coarse_colour`` (coarse + fine models): the same for the coarse pass;
        - ``opacity``: MSE of the final pass's accumulated opacity against the alpha;
        - ``distortion``: mip-NeRF 360's distortion of the final pass's weights, t in units
          of the box diagonal;
        - ``eikonal``, ``curvature`` (SDF fields): the means of ``output.surface_terms``.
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
            terms["distortion"] = (packed.distortion(output.packed, self.diagonal) if output.packed is not None
                                   else losses.distortion(output.final.weights, output.final_edges, self.diagonal))
        for name, value in (output.surface_terms or {}).items():
            if weights[name] > 0:
                terms[name] = value
        return terms

    @property
    def diagonal(self) -> float:
        """Length of the scene box's diagonal (scene units)."""
        return float(np.linalg.norm(np.subtract(self.box_max, self.box_min)))


def _thickness(field: RadianceField, values, lengths):
    """Float (P): tau of P compacted samples from the field's ``values`` at them: sigma delta
    for a density field, with delta their ``lengths`` (Float (P)); an SDF field's values are
    tau already."""
    if field_hands(field) == DENSITY:
        return values.array * lengths
    return values.array


def _edges_at(edges, index):
    """(near, far) Float (P), scene units: the edges e_j, e_(j+1) of the intervals of flat
    ids ``index`` (UInt32 (P), r S + j) of ``edges`` (R, S + 1), detached."""
    edge = index + index // (edges.shape[1] - 1)
    values = dr.detach(edges.array)
    return dr.gather(backend.Float, values, edge), dr.gather(backend.Float, values, edge + 1)


def _flags(index, kept: int, width: int):
    """Bool (``width``): True at the first ``kept`` entries of ``index`` (UInt32 (P))."""
    flags = dr.zeros(backend.Bool, width)
    if kept:
        dr.scatter(flags, True, index, dr.arange(backend.UInt32, dr.width(index)) < dr.opaque(backend.UInt32, kept))
    return flags


def _selected(columns, index) -> list:
    """The columns ``index`` (UInt32 (P)) of each (C, N) tensor of ``columns``."""
    return [culling.select_columns(tensor, index) for tensor in columns]


def loss_weights(config: LossConfig, progress: float = 0.0) -> dict[str, float]:
    """The weight of each term of :meth:`NeRFModel.get_loss_dict` at ``progress`` = step /
    iterations in [0, 1] (a term without a weight here is an error, so a new term cannot be
    silently left out of the loss)."""
    return {"colour": 1.0, "coarse_colour": config.coarse_weight, "opacity": config.opacity_weight,
            "distortion": config.distortion_weight * config.distortion_decay**progress,
            "eikonal": config.eikonal_weight, "curvature": config.curvature_weight}


def surface_terms(coarse_sums, fine_sums, count: int) -> dict | None:
    """{'eikonal', 'curvature'} -> Float (1), the residuals' sums (TensorXf (2,) per pass, or
    None for a density field) over the ``count`` samples evaluated, averaged; None when no
    pass has them."""
    sums = [values for values in (coarse_sums, fine_sums) if values is not None]
    if not sums:
        return None
    total = sum(sums[1:], sums[0]) * (1.0 / max(count, 1))
    return {name: dr.gather(backend.Float, total.array, row) for row, name in enumerate(("eikonal", "curvature"))}
