"""The MLP field (SingleNeRF): numpy reference forward, gradients, init scale, parameter handling."""

import dataclasses
import time

import drjit as dr
import numpy as np
import pytest
from drjit.opt import Adam

from mi_nerf.backend import TensorXf
from mi_nerf.config import MLPFieldConfig
from mi_nerf.errors import UserError
from mi_nerf.fields.encoding import encoded_width, positional_encoding
from mi_nerf.fields.mlp_field import MLPField, initial_parameters, parameter_shapes

SMALL = MLPFieldConfig(mlp_depth=4, width=32, skip_layer=1, direction_width=16, position_frequencies=2, direction_frequencies=1)


def numpy_forward(parameters, config, positions, directions):
    """Float64 reference of the documented architecture, with explicit concatenation."""
    p = {name: value.astype(np.float64) for name, value in parameters.items()}

    def affine(name, inputs):
        return p[f"{name}.weight"] @ inputs + p[f"{name}.bias"][:, None]

    relu = lambda x: np.maximum(x, 0.0)  # noqa: E731
    hidden = relu(affine("trunk.0", positions))
    for layer in range(1, config.mlp_depth):
        inputs = np.concatenate([hidden, positions]) if layer - 1 == config.skip_layer else hidden
        hidden = relu(affine(f"trunk.{layer}", inputs))
    raw_density = affine("density", hidden)[0]
    sigma = relu(raw_density) if config.density_activation == "relu" else np.logaddexp(0.0, raw_density)
    feature = affine("feature", hidden)
    view_hidden = relu(affine("direction", np.concatenate([feature, directions])))
    rgb = 1.0 / (1.0 + np.exp(-affine("rgb", view_hidden)))
    return sigma, rgb


def random_inputs(config, count, seed=0):
    generator = np.random.default_rng(seed)
    positions = generator.uniform(-1, 1, (encoded_width(config.position_frequencies), count)).astype(np.float32)
    directions = generator.uniform(-1, 1, (encoded_width(config.direction_frequencies), count)).astype(np.float32)
    return positions, directions


def test_parameter_shapes_follow_the_architecture():
    shapes = parameter_shapes(MLPFieldConfig())
    assert shapes["trunk.0.weight"] == (256, 63)
    assert shapes["trunk.4.weight"] == (256, 256)
    assert shapes["trunk.5.weight"] == (256, 256 + 63)  # after layer 4: concat(h, gamma(x))
    assert shapes["trunk.7.weight"] == (256, 256) and "trunk.8.weight" not in shapes
    assert shapes["density.weight"] == (1, 256)
    assert shapes["feature.weight"] == (256, 256)
    assert shapes["direction.weight"] == (128, 256 + 27)
    assert shapes["rgb.weight"] == (3, 128)
    no_skip = parameter_shapes(MLPFieldConfig(mlp_depth=3, skip_layer=-1, width=8))
    assert all(no_skip[f"trunk.{i}.weight"][1] == 8 for i in (1, 2))


def test_config_validation():
    with pytest.raises(UserError, match="field.skip_layer must be -1"):
        MLPFieldConfig(mlp_depth=4, skip_layer=3)
    with pytest.raises(UserError, match="field.density_activation must be relu or softplus"):
        MLPFieldConfig(density_activation="exp")


@pytest.mark.parametrize("activation", ["relu", "softplus"])
def test_forward_matches_numpy_reference(activation):
    config = dataclasses.replace(SMALL, density_activation=activation)
    field = MLPField(config, seed=3)
    positions, directions = random_inputs(config, 200)
    sigma, rgb = field(TensorXf(positions), TensorXf(directions))
    assert sigma.shape == (200,) and rgb.shape == (3, 200)
    sigma_ref, rgb_ref = numpy_forward(field.to_numpy(), config, positions, directions)
    np.testing.assert_allclose(sigma.numpy(), sigma_ref, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(rgb.numpy(), rgb_ref, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(field.density(TensorXf(positions)).numpy(), sigma_ref, rtol=1e-5, atol=1e-6)


def test_default_size_forward():
    config = MLPFieldConfig()
    field = MLPField(config)
    positions, directions = random_inputs(config, 64)
    sigma, rgb = field(TensorXf(positions), TensorXf(directions))
    sigma, rgb = sigma.numpy(), rgb.numpy()
    assert sigma.shape == (64,) and rgb.shape == (3, 64)
    assert np.all(np.isfinite(sigma)) and np.all(sigma >= 0)
    assert np.all((rgb > 0) & (rgb < 1))


def test_activation_scale_at_init():
    # Points in the box, encoded with L = 10 like in training. He init keeps the mean
    # square of the activations, so the last hidden layer neither collapses (Dr.Jit's
    # default Linear init does) nor explodes after 8 layers.
    config = MLPFieldConfig()
    generator = np.random.default_rng(0)
    positions = positional_encoding(TensorXf(generator.uniform(-1, 1, (3, 2048)).astype(np.float32)), 10)
    for seed in range(3):
        hidden = MLPField(config, seed=seed).trunk(positions).numpy()
        ratio = hidden.std() / positions.numpy().std()
        assert 0.1 < ratio < 10, f"seed {seed}: hidden/input std ratio {ratio}"
        assert (hidden.max(axis=1) > 0).mean() > 0.8, "most units must be alive at init"


def test_gradients_match_finite_differences_of_the_reference():
    # Central differences of the float64 reference with h = 1e-5: float32 differences
    # of a deep ReLU net are dominated by rounding and by samples crossing a ReLU kink.
    config = SMALL
    field = MLPField(config, seed=5)
    positions, directions = random_inputs(config, 16, seed=1)
    generator = np.random.default_rng(2)
    sigma_coefficients = generator.normal(size=16)
    rgb_coefficients = generator.normal(size=(3, 16))

    parameters = field.parameters()
    positions_tensor = TensorXf(positions)
    dr.enable_grad(parameters, positions_tensor)
    sigma, rgb = field(positions_tensor, TensorXf(directions))
    loss = dr.sum(sigma * TensorXf(sigma_coefficients.astype(np.float32)), axis=None) + dr.sum(
        rgb * TensorXf(rgb_coefficients.astype(np.float32)), axis=None
    )
    dr.backward(loss)

    reference = field.to_numpy()

    def reference_loss(arrays, points):
        sigma_ref, rgb_ref = numpy_forward(arrays, config, points, directions)
        return (sigma_ref * sigma_coefficients).sum() + (rgb_ref * rgb_coefficients).sum()

    step = 1e-5
    for name, index in [("trunk.0.weight", (3, 2)), ("trunk.2.weight", (7, 40)), ("direction.weight", (5, 1)), ("density.bias", (0,))]:
        plus = {**reference, name: reference[name].astype(np.float64).copy()}
        minus = {**reference, name: reference[name].astype(np.float64).copy()}
        plus[name][index] += step
        minus[name][index] -= step
        numeric = (reference_loss(plus, positions) - reference_loss(minus, positions)) / (2 * step)
        analytic = parameters[name].grad.numpy()[index]
        assert analytic == pytest.approx(numeric, rel=1e-3, abs=1e-4), name

    for index in [(0, 0), (4, 9), (14, 3)]:
        plus, minus = positions.astype(np.float64), positions.astype(np.float64)
        plus[index] += step
        minus[index] -= step
        numeric = (reference_loss(reference, plus) - reference_loss(reference, minus)) / (2 * step)
        assert positions_tensor.grad.numpy()[index] == pytest.approx(numeric, rel=1e-3, abs=1e-4)


def test_numpy_round_trip_and_prefixed_loading():
    field = MLPField(SMALL, seed=1)
    other = MLPField(SMALL, seed=2)
    other.from_numpy(field.to_numpy())
    for name, value in field.to_numpy().items():
        np.testing.assert_array_equal(other.to_numpy()[name], value)

    mixed = {**field.parameters("coarse."), **other.parameters("fine."), "unrelated": TensorXf([1.0])}
    third = MLPField(SMALL, seed=3)
    third.load_parameters(mixed, prefix="coarse.")
    assert third.parameters()["trunk.0.weight"] is mixed["coarse.trunk.0.weight"]

    with pytest.raises(ValueError):
        third.load_parameters({**mixed, "coarse.rgb.bias": TensorXf([0.0, 0.0])}, prefix="coarse.")
    with pytest.raises(KeyError):
        third.load_parameters(field.parameters(), prefix="fine.")


def test_initial_parameters_are_reproducible():
    first, second = initial_parameters(SMALL, seed=7), initial_parameters(SMALL, seed=7)
    assert all(np.array_equal(first[name], second[name]) for name in first)
    assert float(first["density.bias"][0]) == pytest.approx(SMALL.density_bias)


def test_two_fields_train_with_one_adam():
    # The training-loop pattern: register both fields once under prefixes, then before
    # every step hand the optimizer's current tensors back to each field.
    coarse, fine = MLPField(SMALL, seed=1), MLPField(SMALL, seed=2)
    optimizer = Adam(lr=1e-2)
    optimizer.update(coarse.parameters("coarse."))
    optimizer.update(fine.parameters("fine."))
    positions, directions = (TensorXf(array) for array in random_inputs(SMALL, 64))
    target = 0.25

    def step():
        coarse.load_parameters(optimizer, "coarse.")
        fine.load_parameters(optimizer, "fine.")
        _, rgb_coarse = coarse(positions, directions)
        _, rgb_fine = fine(positions, directions)
        loss = dr.mean(dr.square(rgb_coarse - target), axis=None) + dr.mean(dr.square(rgb_fine - target), axis=None)
        dr.backward(loss)
        optimizer.step()
        return float(loss.numpy())

    losses = [step() for _ in range(20)]
    assert losses[-1] < 0.5 * losses[0]
    assert not np.array_equal(coarse.to_numpy()["rgb.bias"], initial_parameters(SMALL, seed=1)["rgb.bias"])


@pytest.mark.benchmark
def test_benchmark_default_field_forward_backward():
    """Forward + backward of the default 8 x 256 field at 65,536 samples (run with -m benchmark)."""
    config = MLPFieldConfig()
    field = MLPField(config)
    parameters = field.parameters()
    dr.enable_grad(parameters)
    positions, directions = (TensorXf(array) for array in random_inputs(config, 65536))
    timings = []
    for _ in range(4):
        start = time.perf_counter()
        sigma, rgb = field(positions, directions)
        loss = dr.sum(sigma, axis=None) + dr.sum(rgb, axis=None)
        dr.backward(loss)
        dr.eval([value.grad for value in parameters.values()])
        dr.sync_thread()
        timings.append(time.perf_counter() - start)
    print(f"\nfield 8x256, 65536 samples, forward+backward: {[round(t, 3) for t in timings]} s")
