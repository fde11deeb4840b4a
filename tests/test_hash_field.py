"""The hash-grid field (the `fast` preset's): parameters, a numpy reference of its MLPs with
finite-difference gradients, the density range, and culled evaluation only at kept samples."""

import dataclasses

import drjit as dr
import numpy as np
import pytest

from mi_nerf import config
from mi_nerf.backend import Array3f, Float, TensorXf
from mi_nerf.config import HashFieldConfig
from mi_nerf.data import splits
from mi_nerf.data.rays import RayBatch
from mi_nerf.fields.encoding import encoded_width
from mi_nerf.fields.hash_field import LOG_DENSITY_RANGE, HashGridField
from mi_nerf.model import NeRFModel
from mi_nerf.rendering.occupancy import OccupancyGrid

SMALL = HashFieldConfig(levels=4, table_size_log2=10, base_resolution=4, finest_resolution=32, hidden_width=16,
                        geometry_features=7, colour_width=16, direction_frequencies=2)


def random_points(count, seed=0):
    generator = np.random.default_rng(seed)
    points = generator.uniform(-0.95, 0.95, (3, count)).astype(np.float32)
    directions = generator.normal(size=(3, count))
    return points, (directions / np.linalg.norm(directions, axis=0)).astype(np.float32)


def numpy_mlps(parameters, features, directions_encoded, view_dependent=True):
    """Float64 reference of the field's two MLPs on given grid features (module docstring of
    mi_nerf.fields.hash_field), with explicit concatenation."""
    p = {name: value.astype(np.float64) for name, value in parameters.items()}

    def affine(name, inputs):
        return p[f"{name}.weight"] @ inputs + p[f"{name}.bias"][:, None]

    relu = lambda x: np.maximum(x, 0.0)  # noqa: E731
    output = affine("density.1", relu(affine("density.0", features)))
    sigma = np.exp(np.clip(output[0], *LOG_DENSITY_RANGE))
    colour_input = np.concatenate([output[1:], directions_encoded]) if view_dependent else output[1:]
    hidden = relu(affine("colour.1", relu(affine("colour.0", colour_input))))
    return sigma, 1.0 / (1.0 + np.exp(-affine("colour.2", hidden)))


def test_parameter_shapes_and_round_trip():
    field = HashGridField(SMALL, seed=1)
    shapes = field.parameter_shapes()
    assert shapes["density.0.weight"] == (16, 4 * 2)
    assert shapes["density.1.weight"] == (1 + 7, 16)
    assert shapes["colour.0.weight"] == (16, 7 + encoded_width(2))
    assert shapes["colour.2.weight"] == (3, 16) and shapes["colour.2.bias"] == (3,)
    # Coarse levels are dense: (4+1)^3 and (8+1)^3 vertices, finer ones hashed into 2^10.
    assert shapes["hash.table"][0] == field.grid.parameter_count and shapes["hash.table"][0] <= 4 * 2**10 * 2
    diffuse = HashGridField(dataclasses.replace(SMALL, view_dependent=False), seed=1)
    assert diffuse.parameter_shapes()["colour.0.weight"] == (16, 7)
    other = HashGridField(SMALL, seed=2)
    assert not np.array_equal(other.to_numpy()["density.0.weight"], field.to_numpy()["density.0.weight"])
    other.from_numpy(field.to_numpy())
    for name, value in field.to_numpy().items():
        np.testing.assert_array_equal(other.to_numpy()[name], value, err_msg=name)
    points, directions = (TensorXf(array) for array in random_points(64))
    np.testing.assert_array_equal(other.evaluate(points, directions)[1].numpy(), field.evaluate(points, directions)[1].numpy())
    with pytest.raises(ValueError, match="hash.table"):
        other.load_parameters({**field.parameters(), "hash.table": TensorXf(np.zeros(7, np.float32))})


@pytest.mark.parametrize("view_dependent", [True, False])
def test_mlps_match_numpy_and_finite_differences(view_dependent):
    from mi_nerf.fields.encoding import positional_encoding

    field = HashGridField(dataclasses.replace(SMALL, view_dependent=view_dependent), seed=3)
    generator = np.random.default_rng(4)
    arrays = field.to_numpy()
    arrays["hash.table"] = generator.uniform(-1, 1, arrays["hash.table"].shape).astype(np.float32)  # not ~0
    field.from_numpy(arrays)
    points, directions = random_points(32, seed=5)
    features = field._grid_features(TensorXf(points)).numpy().astype(np.float64)
    encoded = positional_encoding(TensorXf(directions), 2).numpy().astype(np.float64)
    parameters = field.parameters()
    dr.enable_grad(parameters)
    sigma, rgb = field.evaluate(TensorXf(points), TensorXf(directions))
    sigma_reference, rgb_reference = numpy_mlps(arrays, features, encoded, view_dependent)
    np.testing.assert_allclose(sigma.numpy(), sigma_reference, rtol=1e-4)
    np.testing.assert_allclose(rgb.numpy(), rgb_reference, rtol=1e-4, atol=1e-6)
    sigma_weight, rgb_weight = generator.normal(size=32) * 1e-2, generator.normal(size=(3, 32))
    dr.backward(dr.sum(sigma * TensorXf(sigma_weight.astype(np.float32)), axis=None)
                + dr.sum(rgb * TensorXf(rgb_weight.astype(np.float32)), axis=None))

    def loss(values):
        s, c = numpy_mlps(values, features, encoded, view_dependent)
        return (s * sigma_weight).sum() + (c * rgb_weight).sum()

    step = 1e-5
    for name, index in [("density.0.weight", (3, 5)), ("density.1.weight", (0, 2)), ("density.1.bias", (0,)),
                        ("colour.0.weight", (2, 1)), ("colour.1.weight", (5, 9)), ("colour.2.bias", (1,))]:
        plus = {**arrays, name: arrays[name].astype(np.float64).copy()}
        minus = {**arrays, name: arrays[name].astype(np.float64).copy()}
        plus[name][index] += step
        minus[name][index] -= step
        numeric = (loss(plus) - loss(minus)) / (2 * step)
        assert parameters[name].grad.numpy()[index] == pytest.approx(numeric, rel=2e-3, abs=1e-6), name
    table_gradient = parameters["hash.table"].grad.numpy()
    assert np.any(table_gradient != 0) and np.all(np.isfinite(table_gradient))


def test_density_range_is_the_clipped_exponential():
    field = HashGridField(SMALL, seed=0)
    points, _ = (TensorXf(array) for array in random_points(16))
    for bias, expected in ((100.0, np.exp(LOG_DENSITY_RANGE[1])), (-100.0, np.exp(LOG_DENSITY_RANGE[0]))):
        arrays = field.to_numpy()
        arrays["density.1.bias"][0] = bias
        field.from_numpy(arrays)
        parameters = field.parameters()
        dr.enable_grad(parameters)
        sigma = field.density_at(points)
        dr.backward(dr.sum(sigma, axis=None))
        np.testing.assert_allclose(sigma.numpy(), expected, rtol=1e-5)
        # Saturated: no gradient flows back through the clip, and nothing is inf or NaN.
        assert parameters["density.1.bias"].grad.numpy()[0] == 0.0
        assert all(np.all(np.isfinite(value.grad.numpy())) for value in parameters.values())


@pytest.mark.parametrize("host", [True, False])
def test_the_density_alone_is_the_heads_first_output(host):
    """density_at computes only the head's density row (the grid refresh, meshes): the sigma of
    density_and_features and of the float64 reference, on either route of the products."""
    from mi_nerf.fields import blas
    from mi_nerf.fields.encoding import positional_encoding

    field = HashGridField(SMALL, seed=6)
    generator = np.random.default_rng(7)
    arrays = field.to_numpy()
    arrays["hash.table"] = generator.uniform(-1, 1, arrays["hash.table"].shape).astype(np.float32)
    arrays["density.1.bias"] = generator.normal(size=arrays["density.1.bias"].shape).astype(np.float32)
    field.from_numpy(arrays)
    points, directions = random_points(4096, seed=8)
    features = field._grid_features(TensorXf(points)).numpy().astype(np.float64)
    reference, _ = numpy_mlps(arrays, features, positional_encoding(TensorXf(directions), 2).numpy().astype(np.float64))
    with blas.force(host):
        alone = field.density_at(TensorXf(points)).numpy()
        together = field.density_and_features(TensorXf(points))[0].numpy()
    np.testing.assert_allclose(alone, reference, rtol=1e-4)
    np.testing.assert_allclose(alone, together, rtol=1e-5)


def test_culled_evaluation_runs_the_field_only_at_kept_samples():
    settings = config.resolve("fast", None, ["field.levels=4", "field.table_size_log2=10", "sampling.samples_coarse=32"])
    model = NeRFModel(settings, splits.SceneBounds(np.array([[-1.0] * 3, [1.0] * 3]), 0.5, 8.0))
    grid = OccupancyGrid(model.box_min, model.box_max, 8, delta=0.1)
    grid.update(lambda points: TensorXf(np.where(points.numpy()[0] > 0, 50.0, 0.0).astype(np.float32)), None)
    model.grid = grid
    evaluated = []
    original = model.coarse.evaluate

    def counting(points, directions):
        evaluated.append(points.numpy())
        return original(points, directions)

    model.coarse.evaluate = counting
    generator = np.random.default_rng(6)
    rays = 40
    origins = np.column_stack([generator.uniform(-0.5, 0.5, rays), generator.uniform(-0.5, 0.5, rays), np.full(rays, -3.0)])
    direction = Array3f(*(Float(np.full(rays, value, np.float32)) for value in (0.0, 0.0, 1.0)))
    batch = RayBatch(Array3f(*(Float(column.astype(np.float32)) for column in origins.T)), direction,
                     Float(np.ones(rays, np.float32)), direction, Float(np.ones(rays, np.float32)))
    with dr.suspend_grad():
        output = model(batch)
    # Every ray crosses the box along z; the samples with x > 0 lie in occupied cells.
    kept = int(np.count_nonzero(origins[:, 0] > 0)) * 32
    assert output.coarse_samples == kept
    (points,) = evaluated
    from mi_nerf.rendering.culling import bucket_size

    assert points.shape[1] == bucket_size(kept)  # padded to a bucket, the padding repeats the last kept sample
    assert np.all(points[0] > 0)  # box-normalised x of every evaluated sample is in the occupied half
    colour = output.coarse.colour.numpy()
    np.testing.assert_array_equal(colour[:, origins[:, 0] < 0], 1.0)  # empty space: white, untouched
