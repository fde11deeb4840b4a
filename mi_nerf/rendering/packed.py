"""Volume rendering of packed samples: only the kept samples, in flat arrays with per-ray offsets.

The layout is nerfacc's: the K kept samples of R rays sit in one flat array, ray by ray and in
order along each ray (ray r's at positions offset_r .. offset_r + count_r - 1), followed by
padding up to P = :func:`mi_nerf.rendering.culling.bucket_size` (K) entries so that kernels
compile for few widths. Every per-ray quantity is a sum over a ray's entries, and the
transmittance an exclusive sum of the thickness before an entry, so compositing needs two
operations, both differentiable and both built from one global prefix sum in float64:

    ray sum:        S_r = sum_(j in r) x_j                 = X[end_r] - X[offset_r]
    exclusive scan: E_j = sum_(k in r(j), k < j) x_k      = X[j] - X[offset_r(j)]

with X the exclusive prefix sum of x over the whole array (X[j] = sum_(k < j) x_k). Float64
keeps the difference of two large prefix sums exact to ~1e-9 for the K <= 10^7 samples of a
step. Their adjoints are gathers too (dx_j = g_r(j) for the sum; the suffix sum of g over the
entries after j in its ray for the scan), so no scatter-add is involved: gradients are
bitwise reproducible. Compositing (:func:`composite`) is then the dense path's formulas
(mi_nerf.rendering.compositing) on these sums:

    T_j = exp(-E_j(tau)),  w_j = T_j (1 - exp(-tau_j)),
    C_r = sum w c + (1 - a_r),  a_r = sum w,  D_r = sum w t / a_r,

and mip-NeRF 360's distortion loss (:func:`distortion`) in its O(K) form.
"""

from __future__ import annotations

from typing import NamedTuple

import drjit as dr

from mi_nerf import backend
from mi_nerf.rendering import compositing


class RaySegments(NamedTuple):
    """Where each ray's entries are in a packed array of P entries (K of them real)."""

    ray: backend.UInt32
    """UInt32 (P): the ray of each entry (padding: any ray; never read)."""
    valid: backend.Bool
    """Bool (P): the entry is one of the K real ones."""
    offset: backend.UInt32
    """UInt32 (R): position of each ray's first entry."""
    count: backend.UInt32
    """UInt32 (R): entries of each ray (0 for a ray with none)."""

    @property
    def size(self) -> int:
        """P, the packed array's width."""
        return dr.width(self.ray)

    @property
    def stride(self):
        """P as an opaque UInt32, the offset of one channel's entries from the last's in
        :func:`_prefix`: P changes from step to step, and as a literal it would compile the
        scans' kernels anew for each value."""
        return dr.opaque(backend.UInt32, self.size)


def segments_of(index, kept: int, counts, samples: int) -> RaySegments:
    """The :class:`RaySegments` of samples of a dense (R, S) layout packed in order: ``index``
    (UInt32 (P)) their flat ids ray S + sample in increasing order, padded after the ``kept``
    real ones (:func:`mi_nerf.rendering.culling.compact`), ``counts`` (UInt32 (R)) each ray's
    number of them. Example: S = 2, index (0, 2, 3, 3), kept 3, counts (1, 2) -> ray (0, 1, 1, 1),
    valid (T, T, T, F), offset (0, 1), count (1, 2)."""
    valid = dr.arange(backend.UInt32, dr.width(index)) < dr.opaque(backend.UInt32, kept)
    return RaySegments(index // samples, valid, dr.prefix_sum(counts), counts)


def _prefix(channels):
    """Float64 (C P + 1): the exclusive prefix sum X of the C Float (P) ``channels`` laid end
    to end, with the total last. A difference X[c P + b] - X[c P + a] (a <= b <= P) is the sum
    of channel c's entries a .. b - 1: one scan serves every channel."""
    wide = [backend.Float64(values) for values in channels]
    return dr.prefix_sum(dr.concat([*wide, dr.zeros(backend.Float64, 1)]))


def _ray_sums(channels, segments: RaySegments) -> list:
    """Per channel (Float (P)), Float (R): the sum of each ray's entries; not differentiated."""
    total, size = _prefix(channels), segments.stride
    end = segments.offset + segments.count
    return [backend.Float(dr.gather(backend.Float64, total, end + channel * size)
                          - dr.gather(backend.Float64, total, segments.offset + channel * size))
            for channel in range(len(channels))]


def _exclusive_scans(channels, segments: RaySegments) -> list:
    """Per channel (Float (P)), Float (P): per entry the sum of the earlier entries of its ray
    (0 at padding)."""
    total, size = _prefix(channels), segments.stride
    position = dr.arange(backend.UInt32, segments.size)
    start = dr.gather(backend.UInt32, segments.offset, segments.ray, segments.valid)
    return [dr.select(segments.valid, backend.Float(dr.gather(backend.Float64, total, position + channel * size)
                                                    - dr.gather(backend.Float64, total, start + channel * size)), 0.0)
            for channel in range(len(channels))]


def _suffix_scans(channels, segments: RaySegments) -> list:
    """Per channel (Float (P)), Float (P): per entry the sum of the later entries of its ray (0
    at padding): the adjoint of :func:`_exclusive_scans`."""
    total, size = _prefix(channels), segments.stride
    after = dr.arange(backend.UInt32, segments.size) + 1
    end = dr.gather(backend.UInt32, segments.offset + segments.count, segments.ray, segments.valid)
    return [dr.select(segments.valid, backend.Float(dr.gather(backend.Float64, total, end + channel * size)
                                                    - dr.gather(backend.Float64, total, after + channel * size)), 0.0)
            for channel in range(len(channels))]


class _RaySums(dr.CustomOp):
    """Per-ray sums of several channels; adjoint: each entry gets its ray's gradient."""

    def eval(self, channels, segments):
        self.segments = segments
        return _ray_sums(channels, segments)

    def backward(self):
        segments = self.segments
        self.set_grad_in("channels", [dr.gather(backend.Float, gradient, segments.ray, segments.valid)
                                      for gradient in self.grad_out()])

    def forward(self):
        self.set_grad_out(_ray_sums(self.grad_in("channels"), self.segments))

    def name(self):
        return "packed.ray_sums"


class _ExclusiveScans(dr.CustomOp):
    """Per-entry sums of the earlier entries of its ray; adjoint: the sums of the later ones."""

    def eval(self, channels, segments):
        self.segments = segments
        return _exclusive_scans(channels, segments)

    def backward(self):
        self.set_grad_in("channels", _suffix_scans(self.grad_out(), self.segments))

    def forward(self):
        self.set_grad_out(_exclusive_scans(self.grad_in("channels"), self.segments))

    def name(self):
        return "packed.exclusive_scans"


def ray_sums(channels, segments: RaySegments) -> list:
    """Per channel of ``channels`` (a list of Float (P)), Float (R): S_r = the sum of ray r's
    entries, 0 for a ray without entries; differentiable; one prefix sum for all channels.
    Example: [(1, 2, 4, 8)] with :func:`segments_of`'s example -> [(1, 6)]."""
    channels = list(channels)
    if not any(dr.grad_enabled(values) for values in channels):
        return _ray_sums(channels, segments)
    return dr.custom(_RaySums, channels, segments)


def exclusive_scans(channels, segments: RaySegments) -> list:
    """Per channel of ``channels`` (a list of Float (P)), Float (P): E_j = the sum of the
    entries of j's ray before j (0 at each ray's first entry and at padding); differentiable.
    Example: [(1, 2, 4, 8)] with :func:`segments_of`'s example -> [(0, 0, 2, 0)]."""
    channels = list(channels)
    if not any(dr.grad_enabled(values) for values in channels):
        return _exclusive_scans(channels, segments)
    return dr.custom(_ExclusiveScans, channels, segments)


class PackedIntervals(NamedTuple):
    """The P packed intervals of a pass (training) and their compositing weights."""

    segments: RaySegments
    near: backend.Float
    """Float (P): near edge of each interval, scene units."""
    far: backend.Float
    """Float (P): far edge, scene units."""
    weights: backend.Float
    """Float (P): w_j, differentiable (0 at padding)."""


def composite(thickness, colour, near, far, segments: RaySegments, z_scale=None):
    """Render R rays from P packed intervals: (:class:`~mi_nerf.rendering.compositing.RenderedRays`
    on white, with ``weights`` None, and the :class:`PackedIntervals`).

    Args:
        thickness: Float (P), tau_j >= 0 of each interval (sigma delta of a density field).
        colour: Array3f (P), linear RGB of each sample.
        near, far: Float (P), the interval edges, scene units (detached here).
        segments: the packing (:func:`segments_of`).
        z_scale: Float (R) or None, as :func:`mi_nerf.rendering.compositing.composite_thickness`.

    The result equals the dense path's on the same intervals to float rounding (tested).
    """
    near, far = dr.detach(near), dr.detach(far)
    thickness = dr.select(segments.valid, thickness, 0.0)
    weights = dr.exp(-exclusive_scans([thickness], segments)[0]) * (1.0 - dr.exp(-thickness))
    midpoint = 0.5 * (near + far)
    opacity, weighted_t, *weighted = ray_sums([weights, weights * midpoint, *(weights * colour[axis]
                                                                             for axis in range(3))], segments)
    distance = compositing.mean_distance(weighted_t, opacity)
    uncovered = 1.0 - opacity
    colours = backend.as_columns(backend.Array3f(*(channel + uncovered for channel in weighted)))
    rendered = compositing.RenderedRays(
        colour=colours, opacity=opacity, distance=distance,
        median_distance=_median_distance(dr.detach(weights), near, far, segments),
        z_depth=None if z_scale is None else distance * z_scale, weights=None)
    return rendered, PackedIntervals(segments, near, far, weights)


def _median_distance(weights, near, far, segments: RaySegments):
    """Float (R): where each ray's transmittance crosses 1/2
    (:func:`mi_nerf.rendering.compositing.crossing_distances`), 0 where it does not."""
    before = 1.0 - exclusive_scans([weights], segments)[0]
    return ray_sums([compositing.crossing_distances(before, weights, near, far - near)], segments)[0]


def distortion(intervals: PackedIntervals, scale: float):
    """mip-NeRF 360's distortion loss of packed intervals, averaged over the R rays
    (:func:`mi_nerf.losses.distortion`'s formula, its prefix sums the per-ray exclusive scans):

        L = (1 / R) sum_r [2 sum_i w_i (m_i W_i - V_i) + 1/3 sum_i w_i^2 (s_(i+1) - s_i)],
        W_i = sum_(j < i) w_j,  V_i = sum_(j < i) w_j m_j  (j, i in ray r),

    with s = edges / ``scale``. Returns Float (1)."""
    segments = intervals.segments
    inverse = 1.0 / scale
    near, far = intervals.near * inverse, intervals.far * inverse
    midpoint = 0.5 * (near + far)
    weights = intervals.weights
    before, weighted_before = exclusive_scans([weights, weights * midpoint], segments)
    pairs = 2.0 * weights * (midpoint * before - weighted_before)
    own = (1.0 / 3.0) * dr.square(weights) * (far - near)
    return dr.sum(dr.select(segments.valid, pairs + own, 0.0)) / dr.width(segments.offset)
