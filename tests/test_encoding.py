"""Positional encoding against a numpy reference, its channel order, and its gradient."""

import math

import drjit as dr
import numpy as np
import pytest

from mi_nerf.backend import TensorXf
from mi_nerf.fields.encoding import (
    encode_directions,
    encode_positions,
    encoded_width,
    normalize_to_box,
    positional_encoding,
)


def numpy_encoding(values: np.ndarray, frequencies: int) -> np.ndarray:
    """Reference gamma with the documented channel order; the argument 2^k pi v is rounded
    to float32 like Dr.Jit's, the sine itself is float64."""
    parts = [values.astype(np.float64)]
    for octave in range(frequencies):
        argument = (values * np.float32(2.0**octave * math.pi)).astype(np.float64)
        parts += [np.sin(argument), np.cos(argument)]
    return np.concatenate(parts, axis=0)


def test_encoded_width():
    assert [encoded_width(L) for L in (0, 1, 4, 10)] == [3, 9, 27, 63]


@pytest.mark.parametrize("frequencies", [1, 4, 10])
def test_matches_numpy_reference(frequencies):
    values = np.random.default_rng(0).uniform(-1, 1, (3, 500)).astype(np.float32)
    encoded = positional_encoding(TensorXf(values), frequencies)
    assert encoded.shape == (encoded_width(frequencies), 500)
    np.testing.assert_allclose(encoded.numpy(), numpy_encoding(values, frequencies), atol=1e-6)


def test_channel_order_worked_example():
    # v = 0.25 in row 0 (others 0), L = 2: rows 3+6k+c hold sin, rows 6+6k+c hold cos.
    values = TensorXf(np.array([[0.25], [0.0], [0.0]], dtype=np.float32))
    encoded = positional_encoding(values, 2).numpy()[:, 0]
    half = math.sqrt(0.5)
    assert encoded[0] == pytest.approx(0.25)
    assert encoded[3] == pytest.approx(half) and encoded[6] == pytest.approx(half)  # sin, cos(pi/4)
    assert encoded[9] == pytest.approx(1.0) and encoded[12] == pytest.approx(0.0, abs=1e-7)  # (pi/2)
    assert encoded[[4, 5, 10, 11]] == pytest.approx([0, 0, 0, 0])  # sin(0) of rows y, z
    assert encoded[[7, 8, 13, 14]] == pytest.approx([1, 1, 1, 1])  # cos(0)


def test_zero_frequencies_is_identity():
    values = np.random.default_rng(1).normal(size=(3, 10)).astype(np.float32)
    np.testing.assert_array_equal(positional_encoding(TensorXf(values), 0).numpy(), values)


def test_rejects_bad_shapes():
    with pytest.raises(ValueError):
        positional_encoding(TensorXf(np.zeros((2, 4), dtype=np.float32)), 2)
    with pytest.raises(ValueError):
        positional_encoding(TensorXf(np.zeros((3, 4), dtype=np.float32)), -1)


def test_normalize_to_box_maps_box_to_unit_cube():
    box_min, box_max = (-1.0, 0.0, 2.0), (3.0, 1.0, 6.0)
    points = np.array([box_min, box_max, [1.0, 0.5, 4.0], [5.0, 1.5, 2.0]], dtype=np.float32).T
    normalized = normalize_to_box(TensorXf(points), box_min, box_max).numpy()
    expected = np.array([[-1, -1, -1], [1, 1, 1], [0, 0, 0], [2, 2, -1]], dtype=np.float32).T
    np.testing.assert_allclose(normalized, expected, atol=1e-6)
    with pytest.raises(ValueError):
        normalize_to_box(TensorXf(points), (0, 0, 0), (1, 0, 1))


def test_encode_positions_and_directions_compose():
    points = TensorXf(np.random.default_rng(2).uniform(-3, 3, (3, 50)).astype(np.float32))
    box_min, box_max = (-3, -3, -3), (3, 3, 3)
    np.testing.assert_array_equal(
        encode_positions(points, box_min, box_max, 3).numpy(),
        positional_encoding(normalize_to_box(points, box_min, box_max), 3).numpy(),
    )
    np.testing.assert_array_equal(encode_directions(points, 2).numpy(), positional_encoding(points, 2).numpy())


def test_gradient_matches_central_differences():
    # Loss = sum_j c_j gamma_j(v) for fixed random c. Float32 central differences with
    # h = 1e-3: truncation error (h 2^(L-1) pi)^2 / 6 ~ 1e-4 relative at L = 3, rounding
    # error ~ 1e-7 * |loss| / h ~ 1e-3 absolute; the gradients are O(1..10).
    generator = np.random.default_rng(3)
    frequencies, count, step = 3, 4, 1e-3
    values = generator.uniform(-1, 1, (3, count)).astype(np.float32)
    coefficients = TensorXf(generator.normal(size=(encoded_width(frequencies), count)).astype(np.float32))

    def loss(array):
        return dr.sum(positional_encoding(array, frequencies) * coefficients, axis=None)

    tensor = TensorXf(values)
    dr.enable_grad(tensor)
    dr.backward(loss(tensor))
    gradient = tensor.grad.numpy()

    numeric = np.zeros_like(values)
    for index in np.ndindex(values.shape):
        plus, minus = values.copy(), values.copy()
        plus[index] += step
        minus[index] -= step
        difference = float(loss(TensorXf(plus)).numpy()) - float(loss(TensorXf(minus)).numpy())
        numeric[index] = difference / (float(plus[index]) - float(minus[index]))
    np.testing.assert_allclose(gradient, numeric, rtol=1e-2, atol=5e-3)
