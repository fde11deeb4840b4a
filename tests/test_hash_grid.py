"""The hash-grid encoding in one pass over its levels (mi_nerf.fields.hash_grid): a float64
reference of its formula, Dr.Jit's HashGridEncoding bit for bit, gradients against finite
differences and Dr.Jit's, clamping, an empty batch, and kernels that compile once for any width."""

import drjit as dr
import numpy as np
import pytest

from mi_nerf.backend import Array3f, Float, TensorXf
from mi_nerf.config import HashFieldConfig
from mi_nerf.fields.hash_field import hash_grid
from mi_nerf.fields.hash_grid import PRIMES, HashGrid
from support import kernels_compiled

CONFIGS = [HashFieldConfig(levels=4, table_size_log2=10, base_resolution=4, finest_resolution=32),
           HashFieldConfig(levels=8, table_size_log2=12, finest_resolution=128),
           HashFieldConfig(levels=3, features_per_level=4, table_size_log2=10, base_resolution=3, finest_resolution=40)]


def drjit_encoding(config, seed=0):
    return dr.nn.HashGridEncoding(Float, 3, n_levels=config.levels, n_features_per_level=config.features_per_level,
                                  hashmap_size=2**config.table_size_log2, base_resolution=config.base_resolution,
                                  per_level_scale=config.per_level_scale, init_scale=1e-4, rng=dr.rng(seed))


def sample_points(count, seed=1):
    """Points in and slightly outside [0, 1]^3, with corners and faces of the cube among them."""
    points = np.random.default_rng(seed).uniform(-0.05, 1.05, (3, count)).astype(np.float32)
    points[:, :8] = np.array([[(corner >> axis) & 1 for corner in range(8)] for axis in range(3)], np.float32)
    points[:, 8] = (1.0, 0.5, 0.0)
    return points


def reference_features(grid: HashGrid, table: np.ndarray, points: np.ndarray) -> np.ndarray:
    """The module docstring's formula in float64 numpy, level by level: (L F, N)."""
    features = grid.features_per_level
    scales, resolutions, offsets, sizes = (np.asarray(values.numpy()) for values in
                                           (grid._scale, grid._resolution, grid._offset, grid._size))
    unit = np.clip(points.astype(np.float64), 0.0, 1.0)
    rows = []
    for level in range(grid.levels):
        scaled = unit * np.float64(np.float32(scales[level])) + 0.5
        corner = np.floor(scaled).astype(np.uint64)
        upper = scaled - corner
        total = np.zeros((features, points.shape[1]))
        for vertex in range(8):
            up = [(vertex >> axis) & 1 for axis in range(3)]
            key = [corner[axis] + up[axis] for axis in range(3)]
            weight = np.prod([upper[axis] if up[axis] else 1.0 - upper[axis] for axis in range(3)], axis=0)
            if grid.dense[level]:
                index = (key[0] + key[1] * resolutions[level] + key[2] * resolutions[level] ** 2) % sizes[level]
            else:
                hashed = key[0] ^ ((key[1] * PRIMES[0]) % 2**32) ^ ((key[2] * PRIMES[1]) % 2**32)
                index = hashed % sizes[level]
            entries = table.reshape(-1, features)[offsets[level] + index.astype(np.int64)]
            total += weight * entries.T
        rows.append(total)
    return np.concatenate(rows)


@pytest.mark.parametrize("config", CONFIGS, ids=["4 levels", "8 levels", "4 features"])
def test_features_follow_the_formula_and_match_drjits_encoding_bit_for_bit(config):
    grid, encoding = hash_grid(config), drjit_encoding(config, seed=3)
    assert grid.parameter_count == encoding.n_params
    np.testing.assert_array_equal(grid.initial_table(3), encoding.data.numpy())
    assert grid.dense[0] and not grid.dense[-1]  # both kinds of level are exercised
    table = np.random.default_rng(2).uniform(-1, 1, grid.parameter_count).astype(np.float32)
    points = sample_points(3000)
    features = grid(Float(table), TensorXf(points)).numpy()
    assert features.shape == (grid.output_features, 3000)
    np.testing.assert_allclose(features, reference_features(grid, table, points), rtol=1e-5, atol=1e-5)
    encoding.data = Float(table)
    theirs = encoding(Array3f(*(Float(row) for row in np.clip(points, 0.0, 1.0))))
    np.testing.assert_array_equal(features, np.stack([np.asarray(row) for row in theirs]))


def test_table_gradients_match_drjits_and_point_gradients_finite_differences():
    config = CONFIGS[1]
    grid, encoding = hash_grid(config), drjit_encoding(config)
    generator = np.random.default_rng(4)
    table = generator.uniform(-1, 1, grid.parameter_count).astype(np.float32)
    points = generator.uniform(0.05, 0.95, (3, 200)).astype(np.float32)
    output_weight = generator.normal(size=(grid.output_features, 200)).astype(np.float32)

    mine_table, point_tensor = Float(table), TensorXf(points)
    dr.enable_grad(mine_table, point_tensor)
    dr.backward(dr.sum(grid(mine_table, point_tensor) * TensorXf(output_weight), axis=None))
    theirs_table = Float(table)
    dr.enable_grad(theirs_table)
    encoding.data = theirs_table
    theirs = encoding(Array3f(*(Float(row) for row in points)))
    dr.backward(sum(dr.sum(theirs[row] * Float(output_weight[row])) for row in range(grid.output_features)))
    np.testing.assert_allclose(dr.grad(mine_table).numpy(), dr.grad(theirs_table).numpy(), rtol=1e-5, atol=1e-6)
    assert np.count_nonzero(dr.grad(mine_table).numpy()) > 0

    def loss(shifted):
        return float((reference_features(grid, table, shifted) * output_weight).sum())

    step = 1e-4
    analytic = dr.grad(point_tensor).numpy()
    for axis, column in [(0, 3), (1, 50), (2, 199)]:
        plus, minus = points.astype(np.float64).copy(), points.astype(np.float64).copy()
        plus[axis, column] += step
        minus[axis, column] -= step
        numeric = (loss(plus) - loss(minus)) / (2 * step)
        assert analytic[axis, column] == pytest.approx(numeric, rel=2e-2, abs=1e-3), (axis, column)


def test_points_outside_the_cube_take_the_features_of_its_surface_and_an_empty_batch_has_none():
    grid = hash_grid(CONFIGS[0])
    table = Float(np.random.default_rng(5).uniform(-1, 1, grid.parameter_count).astype(np.float32))
    outside = np.array([[-3.0, 0.5, 7.0], [0.2, 1.5, -0.1], [0.3, 0.4, 2.0]], np.float32)
    np.testing.assert_array_equal(grid(table, TensorXf(outside)).numpy(),
                                  grid(table, TensorXf(np.clip(outside, 0.0, 1.0))).numpy())
    empty = grid(table, TensorXf(np.zeros((3, 0), np.float32)))
    assert empty.shape == (grid.output_features, 0)


def test_a_new_batch_width_compiles_nothing():
    grid = hash_grid(CONFIGS[0])
    table = Float(np.random.default_rng(6).uniform(-1, 1, grid.parameter_count).astype(np.float32))

    def features(width):
        points = TensorXf(np.random.default_rng(width).uniform(0, 1, (3, width)).astype(np.float32))
        dr.eval(points)
        return lambda: grid(table, points)

    dr.eval(features(37)())  # compiles
    _, compiled = kernels_compiled(features(101))
    assert compiled == []


def test_a_table_size_that_is_not_a_power_of_two_is_refused():
    with pytest.raises(ValueError, match="power of two"):
        HashGrid(2, 2, 3000, 4, 2.0)
