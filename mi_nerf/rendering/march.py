"""Rendering a single-field model without gradients, packed: only live rays and kept samples.

The training path (:meth:`mi_nerf.model.NeRFModel.__call__`) keeps every ray's S samples in
a dense (R, S) layout, so compositing and the early-termination masks touch all R x S
candidates in every segment, and it colours every sample it evaluates. Rendering needs
neither (instant-ngp's and nerfacc's marching):

1. one pass over the S uniform intervals of the rays that cross the box queries the
   occupancy grid at their midpoints (with a grid) and packs each ray's kept intervals in
   order: their sample numbers, and per ray their count and offset (rays that miss the box,
   more than half of an 800 px view of `blocks` or `plant`, keep none and cost no pass). It
   runs one lane a ray, looping over the ray's intervals twice: to count, then to write;
2. the rays then march through their kept intervals in segments of ``segment_samples``
   kept intervals, then twice, four times as many (each segment costs a fixed amount of
   tracing and host synchronisation, so they grow). A segment runs only on the rays still
   live, transmittance at least ``sampling.render_threshold`` and kept intervals left,
   compacted: L rays x s candidates (in groups of rays, :func:`ray_groups`, so that the
   field's activations stay within :func:`mi_nerf.memory.packed_field_bytes`). The field's density (and
   features) is evaluated at every kept candidate, the weights follow, and the colour head
   runs only on samples of weight >= the threshold;
3. each segment is composited in its (L, s) layout, continuing each ray's sums:

       tau_k = tau_prev + sum_(j < k) sigma_j delta_j        (optical depth before interval k)
       w_k   = exp(-tau_k) (1 - exp(-sigma_k delta_k))
       C += sum w_k c_k,   a += sum w_k,   D += sum w_k t_k,

   and the median crossing (where 1 - a passes 1/2, as :func:`mi_nerf.rendering.compositing.median_distance`)
   is found in the segment that contains it.

With the threshold 0 no ray stops early and every sample is coloured: the result is the
dense path's full evaluation up to float rounding (the segments then only bound memory).
With a threshold e > 0 a ray stops after the segment in which its transmittance fell below
e, and a sample of weight below e adds its weight to the opacity but no colour, so per ray
the colour differs from the full evaluation by at most e plus the sum of the weights below
e, and opacity and depth by about e (tested). Nothing here is differentiable; training keeps the dense path,
whose (R, S) weights the distortion loss needs.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import drjit as dr

from mi_nerf import backend, memory
from mi_nerf.rendering import culling, compositing, sampling
from mi_nerf.fields.base_field import DENSITY, field_hands
from mi_nerf.fields.encoding import normalize_to_box


def segment_bounds(count: int, first_segment: int) -> list[tuple[int, int]]:
    """The (first, end) ranges of kept-sample ranks of the segments for rays of at most
    ``count`` kept samples: sizes first_segment, 2x, 4x, ... (the last cut short).
    Example: (128, 16) -> [(0, 16), (16, 48), (48, 112), (112, 128)]."""
    bounds, first, size = [], 0, first_segment
    while first < count:
        bounds.append((first, min(first + size, count)))
        first, size = first + size, 2 * size
    return bounds


def ray_groups(live, size: int, budget: int):
    """``live`` (UInt32 (L), ray ids) in groups of rays whose ``size`` candidates each come to at
    most ``budget`` points (at least one ray a group): this bounds a field's batch, and so its
    activations' memory, whatever the chunk. Yields UInt32 arrays."""
    group = max(1, budget // size)
    live_count = dr.width(live)
    for group_first in range(0, live_count, group):
        members = min(group, live_count - group_first)
        yield live if members == live_count else dr.gather(backend.UInt32, live,
                                                           dr.arange(backend.UInt32, members) + group_first)


def march(model, rays) -> tuple[compositing.RenderedRays, int]:
    """Render ``rays`` (a :class:`~mi_nerf.data.rays.RayBatch` of width R) with ``model``'s coarse
    field, packed (module docstring); returns (rendered rays, samples the field evaluated).

    ``model`` is a single-field :class:`~mi_nerf.model.NeRFModel` whose field offers
    ``density_and_features`` and ``colour_from`` (a density field), or hands interval
    opacities (an SDF field: ``model.field_samples`` gives its tau and colour, and every
    evaluated sample is coloured); its sampling settings give S
    (``samples_coarse``), the threshold (``render_threshold``) and the first segment size.
    The result's ``weights`` is None: no per-sample layout exists. Rays that miss the box
    or whose intervals are all culled come out white with opacity and depth 0.
    """
    with dr.suspend_grad():
        marching = _PackedMarch(model, rays)
        evaluated = marching.run()
        return marching.rendered(rays.z_scale), evaluated


class _Candidates(NamedTuple):
    """The s candidate intervals (ranks first .. first + s - 1) of each of L live rays in a
    segment: flat arrays of width L s, the candidates of a ray contiguous."""

    ray: backend.UInt32
    """The ray of each candidate."""
    valid: backend.Bool
    """The candidate is one of its ray's kept intervals (the ray has that many)."""
    near_edge: backend.Float
    """Near edge e_k, scene units."""
    midpoint: backend.Float
    """Midpoint t_k, where the field is evaluated, scene units."""
    delta: backend.Float
    """Length delta_k, scene units (0 where not valid)."""


class _PackedMarch:
    """One packed render of R rays: their box segments, their kept intervals, packed (their
    sample numbers in 0 .. S - 1, ray by ray in order; per ray their count and the offset of the
    first), and the running per-ray sums of the compositing (module docstring, step 3), Float or
    Array3f (R)."""

    def __init__(self, model, rays):
        self.model = model
        settings = model.config.sampling
        self.sample_count, self.threshold = settings.samples_coarse, settings.render_threshold
        self.hands_density = field_hands(model.coarse) == DENSITY
        self.origins, self.directions = dr.detach(rays.origins), dr.detach(rays.directions)
        self.t_start, t_end, _ = sampling.clip_to_box(self.origins, self.directions, model.box_min, model.box_max,
                                                      model.near, model.far)
        self.length = t_end - self.t_start
        self.ray_count = dr.width(self.t_start)
        self.kept_samples, self.kept_count, self.offset = self._pack_kept_intervals()
        self.optical_depth, self.opacity, self.weighted_t, self.median = (
            dr.zeros(backend.Float, self.ray_count) for _ in range(4))
        self.weighted_colour = dr.zeros(backend.Array3f, self.ray_count)

    def _interval(self, ray, sample):
        """(near edge, midpoint, length) of uniform interval ``sample`` (UInt32) of ``ray``
        (UInt32), as the dense path's edges (:func:`mi_nerf.rendering.sampling.uniform_edge`)."""
        start, span = dr.gather(backend.Float, self.t_start, ray), dr.gather(backend.Float, self.length, ray)
        return self._interval_of(start, span, sample)

    def _interval_of(self, start, span, sample):
        """(near edge, midpoint, length) of uniform interval ``sample`` (UInt32) of a box segment
        [start, start + span] (Float, scene units)."""
        near_edge = sampling.uniform_edge(start, span, backend.Float(sample), self.sample_count)
        far_edge = sampling.uniform_edge(start, span, backend.Float(sample + 1), self.sample_count)
        return near_edge, 0.5 * (far_edge + near_edge), far_edge - near_edge

    def _points(self, ray, t):
        """Array3f o + t d of ``ray`` (UInt32) at distances ``t`` (Float), scene units."""
        origin, direction = (dr.gather(backend.Array3f, vectors, ray) for vectors in (self.origins, self.directions))
        return dr.fma(direction, t, origin)

    def _pack_kept_intervals(self):
        """(kept sample numbers UInt32 (K), kept count UInt32 (R), offset UInt32 (R)) of the
        non-empty intervals in occupied grid cells (module docstring, step 1), found on the
        rays that cross the box only, one lane a ray (:func:`~mi_nerf.rendering.culling.pack_in_order`)."""
        kept_count = dr.zeros(backend.UInt32, self.ray_count)
        crossing = dr.compress(self.length > 0)
        if dr.width(crossing) == 0:
            return dr.zeros(backend.UInt32, 0), kept_count, kept_count
        start, span = (dr.gather(backend.Float, values, crossing) for values in (self.t_start, self.length))
        origin, direction = (dr.gather(backend.Array3f, vectors, crossing)
                             for vectors in (self.origins, self.directions))
        dr.eval(start, span, origin, direction)  # a symbolic loop may read no pending result
        grid = self.model.grid

        def kept(sample):
            _, midpoint, delta = self._interval_of(start, span, sample)
            keep = delta > 0
            return keep if grid is None else keep & grid.occupied_at(dr.fma(direction, midpoint, origin))

        samples, counts = culling.pack_in_order(kept, dr.width(crossing), self.sample_count)
        dr.scatter(kept_count, counts, crossing)
        return samples, kept_count, dr.prefix_sum(kept_count)

    def run(self) -> int:
        """March the rays through their kept intervals in growing segments, each on the rays
        still live (module docstring, step 2); returns the samples the field was evaluated at."""
        settings = self.model.config.sampling
        limit = -math.log(self.threshold) if self.threshold > 0 else math.inf
        most = int(dr.max(self.kept_count)[0]) if self.ray_count else 0
        alive = self.kept_count > 0
        evaluated = 0
        for first, end in segment_bounds(most, settings.segment_samples):
            live = dr.compress(alive & (self.kept_count > first))
            for group in ray_groups(live, end - first, memory.packed_segment_samples(self.model.config)):
                evaluated += self._segment(group, first, end - first)
            alive &= self.optical_depth < limit
        return evaluated

    def _segment(self, live, first: int, size: int) -> int:
        """Composite ranks [first, first + size) of the rays ``live`` (UInt32 (L)) into the
        sums; returns the samples the field was evaluated at."""
        candidates = self._candidates(live, first, size)
        if self.hands_density:
            sigma, features, inverse, kept = self._densities(candidates)
            depth = sigma * candidates.delta
        else:
            depth, colour, kept = self._surface(candidates)
        before = dr.gather(backend.Float, self.optical_depth, candidates.ray)
        tau = before + dr.block_prefix_sum(depth, size, exclusive=True)
        weight = dr.exp(-tau) * (1.0 - dr.exp(-depth))
        if self.hands_density:
            colour = self._colours(candidates, weight, features, inverse)
        self._accumulate(live, candidates, depth, weight, colour, size)
        return kept

    def _surface(self, candidates: _Candidates):
        """An interval-opacity (SDF) field at the valid candidates, through the model's
        :meth:`~mi_nerf.model.NeRFModel.field_samples`: (thickness tau Float (L s) and colour
        Array3f (L s), 0 at the others; their count). Every evaluated sample is coloured: its
        normal, which the colour head takes, already cost the geometry's six neighbours."""
        index, _, kept = culling.compact(candidates.valid)
        model = self.model
        points = backend.as_columns(dr.gather(backend.Array3f, self._points(candidates.ray, candidates.midpoint), index))
        ray = dr.gather(backend.UInt32, candidates.ray, index)
        directions = backend.as_columns(dr.gather(backend.Array3f, self.directions, ray))
        lengths = dr.reshape(backend.TensorXf, dr.gather(backend.Float, candidates.delta, index), (1, dr.width(index)))
        found = model.field_samples(model.coarse, points, directions, lengths, None)
        dr.eval(found.values, found.colour)
        thickness, colour = dr.zeros(backend.Float, dr.width(candidates.valid)), dr.zeros(backend.Array3f,
                                                                                          dr.width(candidates.valid))
        # The padding repeats the last kept index with its own value: the scatters are exact.
        dr.scatter(thickness, found.values.array, index)
        dr.scatter(colour, backend.as_array3f(found.colour), index)
        return thickness, colour, kept

    def _candidates(self, live, first: int, size: int) -> _Candidates:
        """The intervals of ranks [first, first + size) among the kept ones of the rays ``live``."""
        slot = dr.arange(backend.UInt32, dr.width(live) * size)
        ray = dr.gather(backend.UInt32, live, slot // size)
        rank = first + slot % size
        valid = rank < dr.gather(backend.UInt32, self.kept_count, ray)
        sample = dr.gather(backend.UInt32, self.kept_samples, dr.gather(backend.UInt32, self.offset, ray) + rank, valid)
        near_edge, midpoint, delta = self._interval(ray, sample)
        return _Candidates(ray, valid, near_edge, midpoint, dr.select(valid, delta, 0.0))

    def _densities(self, candidates: _Candidates):
        """The field at the valid candidates: (sigma Float (L s), 0 at the others; features
        TensorXf (C, P) of the P compacted ones; inverse UInt32 (L s) into them; their count)."""
        index, inverse, kept = culling.compact(candidates.valid)
        points = dr.gather(backend.Array3f, self._points(candidates.ray, candidates.midpoint), index)
        model = self.model
        field_sigma, features = model.coarse.density_and_features(
            normalize_to_box(backend.as_columns(points), model.box_min, model.box_max))
        # The field's outputs are evaluated once here (and the colours below): left lazy,
        # every kernel reading them recomputed their last layers (800 px view: 5.7 -> 4.4 s).
        dr.eval(field_sigma, features)
        sigma = dr.zeros(backend.Float, dr.width(candidates.valid))
        # The padding repeats the last kept index with its own value: the scatter is exact.
        dr.scatter(sigma, field_sigma.array, index)
        return sigma, features, inverse, kept

    def _colours(self, candidates: _Candidates, weight, features, inverse):
        """Array3f (L s): the colour head's rgb at the valid candidates of weight >= the
        threshold, from their ``features`` (see :meth:`_densities`); 0 at the others."""
        colour = dr.zeros(backend.Array3f, dr.width(weight))
        shown, _, coloured = culling.compact(candidates.valid & (weight >= self.threshold))
        if coloured > 0:
            directions = dr.gather(backend.Array3f, self.directions, dr.gather(backend.UInt32, candidates.ray, shown))
            shown_features = culling.select_columns(features, dr.gather(backend.UInt32, inverse, shown))
            rgb = self.model.coarse.colour_from(shown_features, backend.as_columns(directions))
            dr.eval(rgb)
            dr.scatter(colour, backend.as_array3f(rgb), shown)
        return colour

    def _accumulate(self, live, candidates: _Candidates, depth, weight, colour, size: int) -> None:
        """Add a segment's optical depths, weights and colours (Float / Array3f (L s)) to the
        sums of the rays ``live`` (UInt32 (L)), and its median crossing where it has one."""
        start_transmittance = 1.0 - dr.gather(backend.Float, self.opacity, candidates.ray)
        median = compositing.median_crossing(weight, candidates.near_edge, candidates.delta, size, start_transmittance)
        dr.scatter_add(self.median, median, live)
        dr.scatter_add(self.opacity, dr.block_sum(weight, size), live)
        dr.scatter_add(self.weighted_t, dr.block_sum(weight * candidates.midpoint, size), live)
        weighted_colour = backend.Array3f(*(dr.block_sum(weight * colour[axis], size) for axis in range(3)))
        dr.scatter_add(self.weighted_colour, weighted_colour, live)
        dr.scatter_add(self.optical_depth, dr.block_sum(depth, size), live)
        dr.eval(self.median, self.opacity, self.weighted_t, self.weighted_colour, self.optical_depth)

    def rendered(self, z_scale) -> compositing.RenderedRays:
        """The rays' colour on white (:func:`~mi_nerf.rendering.compositing.composite_colour`),
        opacity and depths from the sums; ``z_scale``: Float (R) or None."""
        colour = self.weighted_colour + (1.0 - self.opacity)
        distance = compositing.mean_distance(self.weighted_t, self.opacity)
        z_depth = None if z_scale is None else distance * dr.detach(z_scale)
        return compositing.RenderedRays(colour=backend.as_columns(colour), opacity=self.opacity, distance=distance,
                                        median_distance=self.median, z_depth=z_depth, weights=None)
