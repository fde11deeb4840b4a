"""Rendering a single-field model without gradients, packed: only live rays and kept samples.

The training path (:meth:`mi_nerf.model.NeRFModel.__call__`) keeps every ray's S samples in
a dense (R, S) layout, so compositing and the early-termination masks touch all R x S
candidates in every segment, and it colours every sample it evaluates. Rendering needs
neither (instant-ngp's and nerfacc's marching):

1. one pass over the R x S uniform intervals queries the occupancy grid at their midpoints
   (with a grid) and packs each ray's kept intervals in order: their ids, and per ray their
   count and offset;
2. the rays then march through their kept intervals in segments of ``segment_samples``
   kept intervals, then twice, four times as many (each segment costs a fixed amount of
   tracing and host synchronisation, so they grow). A segment runs only on the rays still
   live, transmittance at least ``sampling.render_threshold`` and kept intervals left,
   compacted: L rays x s candidates (in groups of rays, so that the field's activations
   stay within :func:`mi_nerf.memory.packed_field_bytes`). The field's density (and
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

import drjit as dr

from mi_nerf import backend, memory
from mi_nerf.rendering import culling, compositing, sampling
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


def _columns(values, index, count: int):
    """The entries ``index`` (UInt32 (P)) of an Array3f as a (3, P) TensorXf (the field's input)."""
    return backend.TensorXf(dr.ravel(dr.gather(backend.Array3f, values, index), order="C"), (3, count))


def march(model, rays) -> tuple[compositing.RenderedRays, int]:
    """Render ``rays`` (a :class:`~mi_nerf.data.rays.RayBatch` of width R) with ``model``'s coarse
    field, packed (module docstring); returns (rendered rays, samples the field evaluated).

    ``model`` is a single-field :class:`~mi_nerf.model.NeRFModel` whose field offers
    ``density_and_features`` and ``colour_from``; its sampling settings give S
    (``samples_coarse``), the threshold (``render_threshold``) and the first segment size.
    The result's ``weights`` is None: no per-sample layout exists. Rays that miss the box
    or whose intervals are all culled come out white with opacity and depth 0.
    """
    settings = model.config.sampling
    sample_count = settings.samples_coarse
    threshold = settings.render_threshold
    limit = -math.log(threshold) if threshold > 0 else math.inf
    with dr.suspend_grad():
        origins, directions = dr.detach(rays.origins), dr.detach(rays.directions)
        t_start, t_end, _ = sampling.clip_to_box(origins, directions, model.box_min, model.box_max, model.near, model.far)
        length = t_end - t_start
        ray_count = dr.width(t_start)

        def interval_of(ray, sample):
            """(near edge, midpoint, length) of interval ``sample`` of ``ray`` (the dense path's edges)."""
            start, span = dr.gather(backend.Float, t_start, ray), dr.gather(backend.Float, length, ray)
            near_edge = dr.fma(backend.Float(sample) / sample_count, span, start)
            far_edge = dr.fma(backend.Float(sample + 1) / sample_count, span, start)
            return near_edge, 0.5 * (far_edge + near_edge), far_edge - near_edge

        # Every ray's kept intervals, packed: flat ids ray * S + sample in order, the ray's
        # count and the offset of its first one.
        ray, sample = sampling.sample_indices(ray_count, sample_count)
        _, midpoint, delta = interval_of(ray, sample)
        keep = delta > 0
        if model.grid is not None:
            points = dr.fma(dr.gather(backend.Array3f, directions, ray), midpoint, dr.gather(backend.Array3f, origins, ray))
            keep &= model.grid.query(backend.TensorXf(dr.ravel(points, order="C"), (3, ray_count * sample_count)))
        kept_ids = dr.compress(keep)
        kept_count = dr.block_sum(backend.UInt32(keep), sample_count)
        offset = dr.prefix_sum(kept_count)
        most = int(dr.max(kept_count)[0]) if ray_count else 0
        alive = kept_count > 0

        optical_depth, opacity = dr.zeros(backend.Float, ray_count), dr.zeros(backend.Float, ray_count)
        weighted_colour, weighted_t = dr.zeros(backend.Array3f, ray_count), dr.zeros(backend.Float, ray_count)
        median = dr.zeros(backend.Float, ray_count)

        def march_segment(live, first: int, size: int) -> int:
            """Composite ranks [first, first + size) of the rays ``live`` (backend.UInt32 (L)) into the
            sums; returns the samples the field was evaluated at."""
            live_count = dr.width(live)
            slot = dr.arange(backend.UInt32, live_count * size)
            ray = dr.gather(backend.UInt32, live, slot // size)
            rank = first + slot % size
            valid = rank < dr.gather(backend.UInt32, kept_count, ray)
            flat_id = dr.gather(backend.UInt32, kept_ids, dr.gather(backend.UInt32, offset, ray) + rank, valid)
            sample = dr.select(valid, flat_id - ray * sample_count, 0)
            near_edge, midpoint, delta = interval_of(ray, sample)
            delta = dr.select(valid, delta, 0.0)
            points = dr.fma(dr.gather(backend.Array3f, directions, ray), midpoint, dr.gather(backend.Array3f, origins, ray))
            index, inverse, kept = culling.compact(valid)
            sigma = dr.zeros(backend.Float, live_count * size)
            field_sigma, features = model.coarse.density_and_features(
                normalize_to_box(_columns(points, index, dr.width(index)), model.box_min, model.box_max))
            # The field's outputs are evaluated once here (and the colours below): left lazy,
            # every kernel reading them recomputed their last layers (800 px view: 5.7 -> 4.4 s).
            dr.eval(field_sigma, features)
            # The padding repeats the last kept index with its own value: the scatter is exact.
            dr.scatter(sigma, field_sigma.array, index)
            depth = sigma * delta
            tau = dr.gather(backend.Float, optical_depth, ray) + dr.block_prefix_sum(depth, size, exclusive=True)
            weight = dr.exp(-tau) * (1.0 - dr.exp(-depth))
            colour = dr.zeros(backend.Array3f, live_count * size)
            shown, _, coloured = culling.compact(valid & (weight >= threshold))
            if coloured > 0:
                rgb = model.coarse.colour_from(culling.select_columns(features, dr.gather(backend.UInt32, inverse, shown)),
                                               _columns(directions, dr.gather(backend.UInt32, ray, shown), dr.width(shown)))
                dr.eval(rgb)
                dr.scatter(colour, dr.unravel(backend.Array3f, rgb.array, order="C"), shown)
            # Transmittance as 1 - sum of weights, the form compositing.median_distance crosses 1/2 in.
            before = 1.0 - dr.gather(backend.Float, opacity, ray) - dr.block_prefix_sum(weight, size, exclusive=True)
            after = dr.maximum(before - weight, 0.0)
            crossing = (before >= 0.5) & (after < 0.5)
            fraction = dr.select(after > 0, dr.log(2.0 * before) / dr.log(before / dr.maximum(after, 1e-30)), 0.0)
            dr.scatter_add(median, dr.block_sum(dr.select(crossing, dr.fma(fraction, delta, near_edge), 0.0), size), live)
            dr.scatter_add(opacity, dr.block_sum(weight, size), live)
            dr.scatter_add(weighted_t, dr.block_sum(weight * midpoint, size), live)
            dr.scatter_add(weighted_colour, backend.Array3f(*(dr.block_sum(weight * colour[axis], size) for axis in range(3))),
                           live)
            dr.scatter_add(optical_depth, dr.block_sum(depth, size), live)
            dr.eval(median, opacity, weighted_t, weighted_colour, optical_depth)
            return kept

        # Bounds the field's batch, and so its activations' memory, whatever the chunk.
        most_candidates = memory.packed_segment_samples(model.config)
        evaluated = 0
        for first, end in segment_bounds(most, settings.segment_samples):
            live = dr.compress(alive & (kept_count > first))
            live_count, size = dr.width(live), end - first
            group = max(1, most_candidates // size)
            for group_first in range(0, live_count, group):
                members = min(group, live_count - group_first)
                part = live if members == live_count else dr.gather(backend.UInt32, live, dr.arange(backend.UInt32, members) + group_first)
                evaluated += march_segment(part, first, size)
            alive &= optical_depth < limit
        colour = weighted_colour + (1.0 - opacity)  # on white (compositing.composite_colour)
        distance = dr.select(opacity > compositing.MIN_OPACITY, weighted_t / dr.maximum(opacity, compositing.MIN_OPACITY), 0.0)
        return compositing.RenderedRays(colour=backend.TensorXf(dr.ravel(colour, order="C"), (3, ray_count)), opacity=opacity,
                                   distance=distance, median_distance=median,
                                   z_depth=None if rays.z_scale is None else distance * dr.detach(rays.z_scale),
                                   weights=None), evaluated
