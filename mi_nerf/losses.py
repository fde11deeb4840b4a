"""Loss terms on rendered rays (each a Float of width 1, differentiable)."""

from __future__ import annotations

import drjit as dr

from mi_nerf import backend


def colour_mse(colour, target):
    """Mean squared error over R rays and 3 channels, (1 / 3R) sum (c - t)^2.

    Args:
        colour: TensorXf (3, R), e.g. ``RenderedRays.colour``.
        target: Array3f (R).
    """
    return dr.mean(dr.square(colour - backend.as_columns(target)), axis=None)


def opacity_mse(opacity, alpha):
    """Mean squared error of the accumulated opacity against the target alpha over R rays,
    (1 / R) sum (a - alpha)^2. opacity, alpha: Float (R)."""
    return dr.mean(dr.square(opacity - alpha))


def distortion(weights, edges, scale: float):
    """mip-NeRF 360's distortion loss (Barron et al. 2022, eq. 15), averaged over R rays:

        L = sum_(i,j) w_i w_j |m_i - m_j| + 1/3 sum_i w_i^2 (s_(i+1) - s_i)

    with s = edges / ``scale`` and m_i = (s_i + s_(i+1)) / 2. It is smallest when a ray's
    weight sits in one short interval: it pulls translucent fog into a surface. The double
    sum is computed in O(S) per ray from exclusive prefix sums, W_i = sum_(j < i) w_j and
    V_i = sum_(j < i) w_j m_j (the midpoints are sorted along the ray):

        sum_(i,j) w_i w_j |m_i - m_j| = 2 sum_i w_i (m_i W_i - V_i).

    Args:
        weights: TensorXf (R, S), differentiable.
        edges: TensorXf (R, S + 1), sorted (detached here).
        scale: length that normalises t, e.g. the scene box's diagonal.

    Returns:
        Float (1). Example: one ray, w = (0.5, 0.5), edges (0, 1, 2), scale 1: m = (0.5, 1.5),
        2 (0.5 (1.5 x 0.5 - 0.25)) + (0.25 + 0.25) / 3 = 0.5 + 0.166667 = 0.666667.
    """
    ray_count, count = weights.shape
    inverse = 1.0 / scale
    near = dr.detach(edges[:, :-1].array) * inverse
    far = dr.detach(edges[:, 1:].array) * inverse
    midpoint = 0.5 * (near + far)
    values = weights.array
    before = dr.block_prefix_sum(values, count, exclusive=True)
    weighted_before = dr.block_prefix_sum(values * midpoint, count, exclusive=True)
    pairs = 2.0 * values * (midpoint * before - weighted_before)
    own = (1.0 / 3.0) * dr.square(values) * (far - near)
    return dr.sum(pairs + own) / ray_count


def eikonal_residuals(gradient):
    """Per sample, the eikonal residual (|grad f| - 1)^2 of an SDF (IGR, Gropp et al. 2020;
    NeuS eq. 14): 0 where f is a distance.

    Args: gradient TensorXf (3, N), grad f (numerical, mi_nerf.fields.sdf_field).
    Returns: TensorXf (N,). Example: grad (0, 0, 2) -> 1; (0.6, 0.8, 0) -> 0.
    """
    return dr.square(dr.sqrt(dr.sum(dr.square(gradient), axis=0)) - 1.0)


def curvature_residuals(laplacian):
    """Per sample, Neuralangelo's curvature residual |laplacian f| (Li et al. 2023, eq. 10),
    which favours smooth surfaces. laplacian TensorXf (N,); returns TensorXf (N,)."""
    return dr.abs(laplacian)
