"""Volume rendering of samples along rays (quadrature of Max 1995 / NeRF eq. 3).

Per-sample inputs are TensorXf of shape (R, S) (R rays, S samples each, samples of one
ray contiguous in the flat array); a density of shape (R * S,) as the field returns it
is accepted too. Colours are (3, R, S) or (3, R * S). Per-ray outputs are Float (R), a
per-ray colour is TensorXf (3, R). Everything is differentiable with Dr.Jit AD and runs
without host synchronisation; ray sums are ``dr.block_sum`` / ``dr.block_prefix_sum``
over the S samples of each ray.

Every ray is composited from the optical thickness tau_i of its intervals: tau_i =
sigma_i delta_i for a density field, tau_i = -log(1 - alpha_i) for a field that hands
interval opacities alpha_i (the SDF field, mi_nerf.fields.sdf_field); transmittance is
exp(-exclusive scan of tau) and w_i = T_i (1 - exp(-tau_i)) either way, so one renderer
serves both (:func:`composite_rays` for densities, :func:`composite_thickness` for tau).

Worked example used throughout: one ray, S = 2, sigma = (1, 2) per unit length,
delta = (0.5, 0.5):
    optical depth sigma * delta = (0.5, 1.0)
    alpha = 1 - exp(-(0.5, 1.0))          = (0.393469, 0.632121)
    T     = exp(-(0, 0.5))                = (1, 0.606531)
    w     = T * alpha                     = (0.393469, 0.383400)
    opacity = 0.776869 = 1 - exp(-1.5)
"""

from __future__ import annotations

from typing import NamedTuple

import drjit as dr

from mi_nerf import backend
from mi_nerf.rendering.sampling import interval_lengths, interval_midpoints

# Accumulated opacity below which a ray is treated as empty (depth 0, not 0 / 0).
MIN_OPACITY = 1e-6
# The largest interval opacity turned into a thickness (tau <= -log(1e-6) = 13.8).
MAX_INTERVAL_OPACITY = 1.0 - 1e-6


def _per_sample(values, shape):
    """``values`` as a (R, S) tensor (accepts (R, S) or flat (R * S,))."""
    if tuple(values.shape) == tuple(shape):
        return values
    if dr.width(values) != shape[0] * shape[1]:
        raise ValueError(f"per-sample values of shape {tuple(values.shape)} do not fit {tuple(shape)}")
    return dr.reshape(backend.TensorXf, values, tuple(shape))


def _flat_colours(values, shape):
    """Flat (3 * R * S) array of a (3, R, S) or (3, R * S) colour tensor."""
    ray_count, sample_count = shape
    if values.shape[0] != 3 or dr.width(values) != 3 * ray_count * sample_count:
        raise ValueError(f"colours of shape {tuple(values.shape)} do not fit (3, {ray_count}, {sample_count})")
    return values.array


def optical_thickness(sigmas, deltas):
    """Optical thickness of each interval of a density field, tau_i = sigma_i delta_i.

    Args:
        sigmas: TensorXf (R, S) or (R * S,), density >= 0 in 1 / scene unit.
        deltas: TensorXf (R, S), interval lengths in scene units.

    Returns:
        TensorXf (R, S), unitless, >= 0. Example: sigma (1, 2), delta 0.5 -> (0.5, 1.0).
    """
    return _per_sample(sigmas, deltas.shape) * deltas


def thickness_from_opacity(interval_alphas):
    """Optical thickness of intervals whose opacity a field hands directly (an SDF field's
    NeuS alphas), tau_i = -log(1 - alpha_i), alpha clamped to [0, MAX_INTERVAL_OPACITY] so
    tau stays finite (at most 13.8) and so does its gradient.

    Args: interval_alphas TensorXf (N,) or (R, S) in [0, 1]. Returns the same shape.
    Example: alpha 0.393469 -> 0.5; alpha 1 -> 13.80 (1 - 1e-6 rounds to 1 - 1.01e-6 in float32).
    """
    return -dr.log(1.0 - dr.clip(interval_alphas, 0.0, MAX_INTERVAL_OPACITY))


def alphas_of_thickness(thickness):
    """Opacity of each interval, alpha_i = 1 - exp(-tau_i). thickness TensorXf (R, S)."""
    return 1.0 - dr.exp(-thickness)


def transmittance_of_thickness(thickness):
    """Transmittance up to the start of each interval, T_i = exp(-sum_(j < i) tau_j).

    Computed from an exclusive scan of the optical thickness, never as a running product
    of (1 - alpha), so it stays exact and differentiable for opaque rays.
    thickness TensorXf (R, S); returns TensorXf (R, S) in (0, 1], T_0 = 1.
    """
    before = dr.block_prefix_sum(thickness.array, thickness.shape[1], exclusive=True)
    return backend.TensorXf(dr.exp(-before), thickness.shape)


def weights_of_thickness(thickness):
    """Contribution of each interval to the pixel, w_i = T_i alpha_i, from tau (R, S)."""
    return transmittance_of_thickness(thickness) * alphas_of_thickness(thickness)


def alphas(sigmas, deltas):
    """Opacity of each interval of a density field, alpha_i = 1 - exp(-sigma_i delta_i).

    Args / shapes as :func:`optical_thickness`.
    Returns TensorXf (R, S) in [0, 1]. Example: sigma (1, 2), delta 0.5 -> (0.393469, 0.632121).
    """
    return alphas_of_thickness(optical_thickness(sigmas, deltas))


def transmittance(sigmas, deltas):
    """Transmittance of a density field, T_i = exp(-sum_(j < i) sigma_j delta_j)
    (:func:`transmittance_of_thickness`). Args / shapes as :func:`optical_thickness`.
    Example: sigma (1, 2), delta 0.5 -> (1, exp(-0.5)) = (1, 0.606531).
    """
    return transmittance_of_thickness(optical_thickness(sigmas, deltas))


def compositing_weights(sigmas, deltas):
    """Contribution of each interval of a density field to the pixel, w_i = T_i alpha_i.

    Args / shapes as :func:`optical_thickness`. Returns TensorXf (R, S), w_i >= 0 and
    sum_i w_i = 1 - T_(S) <= 1. Example: sigma (1, 2), delta 0.5 -> (0.393469, 0.383400).
    """
    # tau is built twice, once for T and once for alpha, as before tau was shared: the
    # density's gradient is then delta g_T + delta g_alpha, bitwise the sum that trained
    # the runs of tests/data/before-layers (one shared tau gives delta (g_T + g_alpha)).
    return transmittance(sigmas, deltas) * alphas(sigmas, deltas)


def accumulated_opacity(weights):
    """Opacity of each ray, a = sum_i w_i = 1 - final transmittance.

    Args: weights TensorXf (R, S). Returns Float (R) in [0, 1]. Example: 0.776869.
    """
    return dr.block_sum(weights.array, weights.shape[1])


def composite_colour(weights, colours, background=1.0):
    """Pixel colour over a background, C = sum_i w_i c_i + (1 - a) background.

    Args:
        weights: TensorXf (R, S).
        colours: TensorXf (3, R, S) or (3, R * S), linear RGB of each sample.
        background: float (1.0 = white, the Blender datasets' convention) or TensorXf
            (3, R), e.g. a random background per ray.

    Returns:
        TensorXf (3, R). Example: w = (0.393469, 0.383400), c = (red, blue) on white gives
        (0.393469 + 0.223131, 0.223131, 0.383400 + 0.223131).
    """
    ray_count, sample_count = weights.shape
    # dr.concat, not dr.tile: the adjoint of dr.tile is a scatter-add whose order of atomic
    # adds between threads varies, which made the density gradients, and so whole trainings,
    # differ from run to run (by up to 6e-4 in the loss after 40 tiny steps); concat's
    # adjoint is three slices.
    weighted = _flat_colours(colours, weights.shape) * dr.concat([weights.array] * 3)
    summed = backend.TensorXf(dr.block_sum(weighted, sample_count), (3, ray_count))
    uncovered = backend.TensorXf(dr.concat([1.0 - accumulated_opacity(weights)] * 3), (3, ray_count))
    return dr.fma(uncovered, background, summed)


def expected_distance(weights, t, min_opacity: float = MIN_OPACITY):
    """Expected termination distance given that the ray terminates, sum_i w_i t_i / a.

    Args:
        weights: TensorXf (R, S).
        t: TensorXf (R, S), distance of each sample along the unit ray (interval
            midpoints).
        min_opacity: rays with a <= min_opacity get 0 (no NaN, no inf gradient).

    Returns:
        Float (R), scene units. Example: w = (0.393469, 0.383400), t = (2.25, 2.75) ->
        (0.885305 + 1.054350) / 0.776869 = 2.496759.
    """
    weighted_sum = dr.block_sum((weights * t).array, weights.shape[1])
    return mean_distance(weighted_sum, accumulated_opacity(weights), min_opacity)


def mean_distance(weighted_sum, opacity, min_opacity: float = MIN_OPACITY):
    """The expected distance from a ray's sums: sum_i w_i t_i / a, 0 where a <= min_opacity.

    Args:
        weighted_sum: Float (R), sum_i w_i t_i in scene units.
        opacity: Float (R), a = sum_i w_i.
        min_opacity: see :func:`expected_distance`.

    Returns:
        Float (R), scene units. Example: 1.939655 / 0.776869 = 2.496759.
    """
    return dr.select(opacity > min_opacity, weighted_sum / dr.maximum(opacity, min_opacity), 0.0)


def median_distance(weights, edges):
    """Distance at which the transmittance crosses 1/2 (the median of the ray's termination
    distribution); 0 for rays whose opacity never exceeds 1/2.

    With T_k = 1 - sum_(j < k) w_j the transmittance at the near edge e_k of interval k,
    the crossing is in the interval with T_k >= 1/2 > T_(k+1). The density is constant
    inside an interval (the quadrature's own assumption), so T decays exponentially there,
    T(t) = T_k (T_(k+1) / T_k)^((t - e_k) / delta_k), and

        t_median = e_k + delta_k ln(2 T_k) / ln(T_k / T_(k+1))

    (= e_k for an opaque interval, T_(k+1) = 0). Not differentiable (weights detached).

    Args:
        weights: TensorXf (R, S).
        edges: TensorXf (R, S + 1).

    Returns:
        Float (R), scene units. Example: w = (0.393469, 0.383400) over edges (2, 2.5, 3):
        T = (1, 0.606531, 0.223131), the crossing is in interval 1:
        2.5 + 0.5 ln(1.213061) / ln(2.718282) = 2.596574.
    """
    near = dr.detach(edges[:, :-1].array)
    length = dr.detach(interval_lengths(edges).array)
    return median_crossing(dr.detach(weights.array), near, length, weights.shape[1])


def median_crossing(weights, near_edges, lengths, count: int, start_transmittance=1.0):
    """Per ray, where the transmittance crosses 1/2 within a run of ``count`` consecutive
    intervals of each ray (all of them, or a segment of packed marching), 0 where it does not:
    :func:`median_distance`'s formula, with T_k = T_start - sum_(j < k) w_j over the run.

    Args:
        weights: Float (R * count), w_k of each interval, the intervals of a ray contiguous.
        near_edges, lengths: Float (R * count), e_k and delta_k in scene units.
        count: intervals per ray in the run.
        start_transmittance: 1.0, or Float (R * count) the ray's transmittance before the run
            (1 - its opacity so far), repeated for its intervals.

    Returns:
        Float (R), scene units; 0 for a ray whose crossing is not in the run.
    """
    before = start_transmittance - dr.block_prefix_sum(weights, count, exclusive=True)
    return dr.block_sum(crossing_distances(before, weights, near_edges, lengths), count)


def crossing_distances(before, weights, near_edges, lengths):
    """Per interval, where the transmittance crosses 1/2 inside it (:func:`median_distance`'s
    formula), 0 for an interval it does not cross in; a ray's sum over its intervals is its median.

    Args: Float (N) each: ``before`` the transmittance T_k at the near edge, ``weights`` w_k,
    ``near_edges`` e_k and ``lengths`` delta_k in scene units. Returns Float (N).
    """
    after = dr.maximum(before - weights, 0.0)
    crossing = (before >= 0.5) & (after < 0.5)
    fraction = dr.select(after > 0, dr.log(2.0 * before) / dr.log(before / dr.maximum(after, 1e-30)), 0.0)
    return dr.select(crossing, dr.fma(fraction, lengths, near_edges), 0.0)


def over_background(colour, opacity, background):
    """The colour composited on white, moved onto another background:
    C_b = C_white + (1 - a)(b - 1), since C_white = sum_i w_i c_i + (1 - a).

    Args:
        colour: TensorXf (3, R), composited on white (``RenderedRays.colour``).
        opacity: Float (R).
        background: Array3f (R), RGB in [0, 1].

    Returns:
        TensorXf (3, R). Differentiable in ``colour`` and ``opacity``.
    """
    ray_count = dr.width(opacity)
    shift = backend.as_columns(background - 1.0)
    uncovered = backend.TensorXf(dr.concat([1.0 - opacity] * 3), (3, ray_count))
    return dr.fma(uncovered, shift, colour)


class RenderedRays(NamedTuple):
    """Everything :func:`composite_rays` computes for R rays."""

    colour: backend.TensorXf
    """TensorXf (3, R), composited over the background."""
    opacity: backend.Float
    """Float (R), accumulated opacity a."""
    distance: backend.Float
    """Float (R), expected distance along the ray (0 where a ~ 0)."""
    median_distance: backend.Float
    """Float (R), where the transmittance crosses 1/2 (0 where a <= 1/2), :func:`median_distance`."""
    z_depth: backend.Float | None
    """Float (R), expected z-depth, or None when no z_scale was given."""
    weights: backend.TensorXf | None
    """TensorXf (R, S), the compositing weights (input of importance sampling); None from
    packed rendering (mi_nerf.rendering.march), which keeps no per-sample layout."""


def composite_rays(sigmas, colours, edges, z_scale=None, background=1.0) -> RenderedRays:
    """Render R rays from a density field's output at the midpoints of their intervals:
    :func:`composite_thickness` of tau = sigma delta.

    Args:
        sigmas: TensorXf (R * S,) or (R, S), density at the interval midpoints.
        colours, edges, z_scale, background: see :func:`composite_thickness`.

    Only the weights' formula differs from :func:`composite_thickness` (:func:`compositing_weights`).
    """
    weights = compositing_weights(sigmas, interval_lengths(edges))
    return rendered_from_weights(weights, colours, edges, z_scale, background)


def composite_thickness(thickness, colours, edges, z_scale=None, background=1.0) -> RenderedRays:
    """Render R rays from the optical thickness tau of their intervals, whatever the field
    (tau = sigma delta for a density field, -log(1 - alpha) for an SDF field's opacities).

    Args:
        thickness: TensorXf (R * S,) or (R, S), tau_i >= 0 of each interval.
        colours: TensorXf (3, R * S) or (3, R, S).
        edges: TensorXf (R, S + 1), the intervals' edges (from ``mi_nerf.rendering.sampling``).
        z_scale: Float (R), cos of the angle between each unit ray direction and the camera's
            forward axis (z-depth = distance * z_scale), or None.
        background: see :func:`composite_colour`.
    """
    ray_count, edge_count = edges.shape
    weights = weights_of_thickness(_per_sample(thickness, (ray_count, edge_count - 1)))
    return rendered_from_weights(weights, colours, edges, z_scale, background)


def rendered_from_weights(weights, colours, edges, z_scale=None, background=1.0) -> RenderedRays:
    """Everything :class:`RenderedRays` holds from the weights w (R, S) of the intervals
    ``edges`` (R, S + 1); ``colours``, ``z_scale``, ``background`` as :func:`composite_thickness`."""
    distance = expected_distance(weights, interval_midpoints(edges))
    return RenderedRays(
        colour=composite_colour(weights, colours, background),
        opacity=accumulated_opacity(weights),
        distance=distance,
        median_distance=median_distance(weights, edges),
        z_depth=None if z_scale is None else distance * z_scale,
        weights=weights,
    )
