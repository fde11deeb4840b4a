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
    _, _, TensorXf, _ = backend.array_types()
    flat_target = TensorXf(dr.ravel(target, order="C"), (3, dr.width(target)))
    return dr.mean(dr.square(colour - flat_target), axis=None)
