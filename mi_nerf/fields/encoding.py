"""Positional encoding of points and directions (NeRF, Mildenhall et al. 2020, eq. 4).

Tensors are feature-major: a batch of N points is a ``TensorXf`` of shape (3, N), row c
holding coordinate c of every point, so the encoding appends rows and the MLP sees
(channels, N) tensors.
"""

from __future__ import annotations

import math
from typing import Sequence

import drjit as dr

from mi_nerf import backend

# |2^k v| from which the phase is reduced modulo 2 before sincos; below it the float32
# argument 2^k pi v is used as is (its rounding costs at most ~1.2e-4).
LARGE_PHASE = 2.0**10


def encoded_width(frequencies: int) -> int:
    """Number of channels that :func:`positional_encoding` makes from 3 coordinates."""
    return 3 + 6 * frequencies


def positional_encoding(values, frequencies: int):
    """Encode each coordinate with sines and cosines of octave frequencies.

    gamma(p) = (p, sin(2^0 pi p), cos(2^0 pi p), ..., sin(2^(L-1) pi p), cos(2^(L-1) pi p)),
    applied to every coordinate, with L = ``frequencies``. L = 0 is the identity (the
    no-encoding ablation).

    Channel order of the output, for input rows (x, y, z):
    ``[x, y, z, sin(pi x), sin(pi y), sin(pi z), cos(pi x), cos(pi y), cos(pi z),
    sin(2 pi x), sin(2 pi y), sin(2 pi z), cos(2 pi x), ...]``, i.e. row ``3 + 6 k + c`` is
    sin(2^k pi v_c) and row ``6 + 6 k + c`` is cos(2^k pi v_c).

    Example: v = 0.25 (one coordinate), L = 2 gives
    (0.25, sin(pi/4), cos(pi/4), sin(pi/2), cos(pi/2)) = (0.25, 0.7071, 0.7071, 1, 0).

    Args:
        values: TensorXf of shape (3, N); unitless (normalised points or unit directions).
        frequencies: L >= 0, the number of octaves.

    Returns:
        TensorXf of shape (encoded_width(L), N) = (3 + 6 L, N). Differentiable.
    """
    if frequencies < 0:
        raise ValueError(f"frequencies must be >= 0, got {frequencies}")
    if len(values.shape) != 2 or values.shape[0] != 3:
        raise ValueError(f"expected a (3, N) tensor, got shape {values.shape}")
    parts = [values]
    for octave in range(frequencies):
        # Dr.Jit's float32 sincos loses accuracy beyond |x| ~ 1e5 and leaves [-1, 1] beyond
        # ~4e7, so large phases 2^k v are first reduced modulo 2 (exact in float32: the
        # scaling by 2^k, the halving, the rounding and the difference are all exact).
        phase = values * (2.0**octave)
        large = dr.abs(dr.detach(phase)) >= LARGE_PHASE
        phase = dr.select(large, phase - 2.0 * dr.round(0.5 * dr.detach(phase)), phase)
        sines, cosines = dr.sincos(phase * math.pi)
        parts += [sines, cosines]
    return dr.concat(parts, axis=0)


def normalize_to_box(points, box_min: Sequence[float], box_max: Sequence[float]):
    """Map points of the scene box affinely to [-1, 1]^3.

    x_n = 2 (x - box_min) / (box_max - box_min) - 1, per coordinate, so that the lowest
    encoding frequency (sin(pi x_n)) spans the box once.

    Args:
        points: TensorXf (3, N), scene units.
        box_min, box_max: three floats each, the scene's axis-aligned bounding box.

    Returns:
        TensorXf (3, N), unitless; points inside the box land in [-1, 1].
    """
    low = [float(value) for value in box_min]
    high = [float(value) for value in box_max]
    if len(low) != 3 or len(high) != 3 or any(h <= l for l, h in zip(low, high)):
        raise ValueError(f"invalid scene box {box_min} .. {box_max}")
    scale = [2.0 / (h - l) for l, h in zip(low, high)]
    offset = [-1.0 - l * s for l, s in zip(low, scale)]
    return dr.fma(points, backend.TensorXf(scale, shape=(3, 1)), backend.TensorXf(offset, shape=(3, 1)))


def encode_positions(points, box_min: Sequence[float], box_max: Sequence[float], frequencies: int):
    """gamma(normalize_to_box(points)): TensorXf (3, N) in scene units -> (3 + 6 L, N)."""
    return positional_encoding(normalize_to_box(points, box_min, box_max), frequencies)


def encode_directions(directions, frequencies: int):
    """gamma(d) of unit view directions used as is: TensorXf (3, N) -> (3 + 6 L, N)."""
    return positional_encoding(directions, frequencies)
