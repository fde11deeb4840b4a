"""Compositing against hand-computed values, numpy, finite differences and degenerate rays."""

import drjit as dr
import numpy as np
import pytest

from mi_nerf.backend import Float, TensorXf
from mi_nerf.rendering import compositing


def tensor(values):
    return TensorXf(np.asarray(values, dtype=np.float32))


# One ray, sigma = (1, 2), delta = (0.5, 0.5), midpoints t = (2.25, 2.75):
#   optical depth      (0.5, 1.0)
#   alpha = 1 - e^-x   (0.393469, 0.632121)
#   T = e^-(0, 0.5)    (1, 0.606531)
#   w = T alpha        (0.393469, 0.383400)
#   opacity            0.776870 = 1 - e^-1.5
#   colour (red, blue) on white: (0.393469 + 0.223130, 0.223130, 0.383400 + 0.223130)
#   distance           (0.393469 * 2.25 + 0.383400 * 2.75) / 0.776870 = 2.496761
SIGMA, DELTA, MIDPOINTS = [[1.0, 2.0]], [[0.5, 0.5]], [[2.25, 2.75]]
WEIGHTS = [0.393469, 0.383400]
OPACITY = 1 - np.exp(-1.5)


def test_hand_computed_example():
    sigma, delta = tensor(SIGMA), tensor(DELTA)
    np.testing.assert_allclose(compositing.alphas(sigma, delta).numpy(), [[0.393469, 0.632121]], atol=1e-6)
    np.testing.assert_allclose(compositing.transmittance(sigma, delta).numpy(), [[1.0, 0.606531]], atol=1e-6)
    weights = compositing.compositing_weights(sigma, delta)
    np.testing.assert_allclose(weights.numpy(), [WEIGHTS], atol=1e-6)
    np.testing.assert_allclose(compositing.accumulated_opacity(weights).numpy(), [OPACITY], atol=1e-6)
    colours = tensor([[[1.0, 0.0]], [[0.0, 0.0]], [[0.0, 1.0]]])  # (3, R, S): red then blue
    uncovered = 1 - OPACITY
    np.testing.assert_allclose(
        compositing.composite_colour(weights, colours).numpy(),
        [[WEIGHTS[0] + uncovered], [uncovered], [WEIGHTS[1] + uncovered]],
        atol=1e-6,
    )
    black = TensorXf(np.zeros((3, 1), dtype=np.float32))
    np.testing.assert_allclose(compositing.composite_colour(weights, colours, black).numpy(), [[WEIGHTS[0]], [0], [WEIGHTS[1]]], atol=1e-6)
    distance = compositing.expected_distance(weights, tensor(MIDPOINTS))
    np.testing.assert_allclose(distance.numpy(), [2.496761], atol=1e-5)
    np.testing.assert_allclose((compositing.expected_distance(weights, tensor(MIDPOINTS)) * Float(0.5)).numpy(), [1.248380], atol=1e-5)


def test_composite_rays_wires_the_steps():
    edges = tensor([[2.0, 2.5, 3.0]])
    colours = tensor([[1.0, 0.0], [0.0, 0.0], [0.0, 1.0]])  # (3, R * S)
    result = compositing.composite_rays(tensor([1.0, 2.0]), colours, edges, z_scale=Float(0.5))
    np.testing.assert_allclose(result.weights.numpy(), [WEIGHTS], atol=1e-6)
    np.testing.assert_allclose(result.opacity.numpy(), [OPACITY], atol=1e-6)
    np.testing.assert_allclose(result.distance.numpy(), [2.496761], atol=1e-5)
    np.testing.assert_allclose(result.z_depth.numpy(), [1.248380], atol=1e-5)
    assert result.colour.shape == (3, 1)
    assert compositing.composite_rays(tensor([1.0, 2.0]), colours, edges).z_depth is None


def test_matches_numpy_scan():
    generator = np.random.default_rng(0)
    sigma = generator.exponential(2.0, (5, 7)).astype(np.float32)
    delta = generator.uniform(0.05, 0.3, (5, 7)).astype(np.float32)
    optical_depth = (sigma * delta).astype(np.float64)
    before = np.cumsum(optical_depth, axis=1) - optical_depth
    expected = np.exp(-before) * (1 - np.exp(-optical_depth))
    weights = compositing.compositing_weights(tensor(sigma), tensor(delta))
    np.testing.assert_allclose(weights.numpy(), expected, rtol=1e-5, atol=1e-6)
    # Opacity = sum of weights = 1 - final transmittance.
    np.testing.assert_allclose(compositing.accumulated_opacity(weights).numpy(), 1 - np.exp(-optical_depth.sum(axis=1)), atol=1e-6)


def test_zero_density_gives_empty_white_rays_and_finite_gradients():
    sigma = TensorXf(np.zeros((2, 4), dtype=np.float32))
    colours = TensorXf(np.full((3, 2, 4), 0.3, dtype=np.float32))
    edges = tensor([[1, 2, 3, 4, 5], [1, 1.5, 2, 2.5, 3]])
    dr.enable_grad(sigma, colours)
    result = compositing.composite_rays(sigma, colours, edges, z_scale=Float(0.9, 0.8))
    np.testing.assert_array_equal(result.weights.numpy(), 0)
    np.testing.assert_array_equal(result.opacity.numpy(), 0)
    np.testing.assert_array_equal(result.distance.numpy(), 0)
    np.testing.assert_array_equal(result.z_depth.numpy(), 0)
    np.testing.assert_allclose(result.colour.numpy(), 1.0)
    dr.backward(dr.sum(result.colour, axis=None) + dr.sum(result.distance) + dr.sum(result.opacity))
    assert np.all(np.isfinite(sigma.grad.numpy())) and np.all(np.isfinite(colours.grad.numpy()))


def test_huge_density_puts_all_weight_on_the_first_sample():
    sigma = TensorXf(np.full((1, 6), 1e6, dtype=np.float32))
    colours = TensorXf(np.random.default_rng(1).uniform(size=(3, 1, 6)).astype(np.float32))
    edges = tensor([np.linspace(2, 3, 7)])
    dr.enable_grad(sigma)
    result = compositing.composite_rays(sigma, colours, edges)
    weights = result.weights.numpy()
    assert np.all(np.isfinite(weights))
    assert weights[0, 0] == pytest.approx(1.0, abs=1e-6) and np.all(weights[0, 1:] == 0)
    assert result.opacity.numpy()[0] == pytest.approx(1.0, abs=1e-6)
    assert result.distance.numpy()[0] == pytest.approx(2 + 1 / 12, abs=1e-5)
    np.testing.assert_allclose(result.colour.numpy()[:, 0], colours.numpy()[:, 0, 0], atol=1e-6)
    dr.backward(dr.sum(result.colour, axis=None) + dr.sum(result.distance))
    assert np.all(np.isfinite(sigma.grad.numpy()))


def test_gradients_match_central_differences():
    # Loss mixes colour, opacity and distance of 3 rays x 5 samples. Float32 central
    # differences with h = 1e-3: the loss is O(1), so rounding adds ~1e-4 to gradients
    # of size O(0.01..1); truncation error is O(h^2).
    generator = np.random.default_rng(2)
    ray_count, count, step = 3, 5, 1e-3
    sigma = generator.uniform(0.5, 3.0, (ray_count, count)).astype(np.float32)
    colours = generator.uniform(0, 1, (3, ray_count, count)).astype(np.float32)
    edges = np.sort(generator.uniform(1.0, 3.0, (ray_count, count + 1)), axis=1).astype(np.float32)
    colour_coefficients = tensor(generator.normal(size=(3, ray_count)))
    opacity_coefficients = Float(generator.normal(size=ray_count).astype(np.float32))
    distance_coefficients = Float(generator.normal(size=ray_count).astype(np.float32))

    def loss(sigma_tensor, colour_tensor):
        result = compositing.composite_rays(sigma_tensor, colour_tensor, tensor(edges))
        return (
            dr.sum(result.colour * colour_coefficients, axis=None)
            + dr.sum(result.opacity * opacity_coefficients)
            + dr.sum(result.distance * distance_coefficients)
        )

    sigma_tensor, colour_tensor = tensor(sigma), tensor(colours)
    dr.enable_grad(sigma_tensor, colour_tensor)
    dr.backward(loss(sigma_tensor, colour_tensor))

    def value(sigma_array, colour_array):
        return float(np.asarray(loss(tensor(sigma_array), tensor(colour_array)).numpy()).ravel()[0])

    for array, gradient, is_sigma in ((sigma, sigma_tensor.grad.numpy(), True), (colours, colour_tensor.grad.numpy(), False)):
        numeric = np.zeros_like(array)
        for index in np.ndindex(array.shape):
            plus, minus = array.copy(), array.copy()
            plus[index] += step
            minus[index] -= step
            if is_sigma:
                difference = value(plus, colours) - value(minus, colours)
            else:
                difference = value(sigma, plus) - value(sigma, minus)
            numeric[index] = difference / (float(plus[index]) - float(minus[index]))
        np.testing.assert_allclose(gradient, numeric, rtol=1e-2, atol=1e-3)


def test_shape_errors():
    with pytest.raises(ValueError):
        compositing.alphas(tensor([1.0, 2.0, 3.0]), tensor(DELTA))
    with pytest.raises(ValueError):
        compositing.composite_colour(tensor([WEIGHTS]), tensor([[1.0, 0.0]]))
