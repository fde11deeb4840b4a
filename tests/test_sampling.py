"""Ray/box clipping, stratified edges, importance sampling and the sorted merge."""

import drjit as dr
import numpy as np
import pytest

from mi_nerf.backend import Array3f, Float, TensorXf
from mi_nerf.rendering import sampling

BOX_MIN, BOX_MAX = (-1.0, -1.0, -1.0), (1.0, 1.0, 1.0)


def rays(origins, directions):
    """Array3f origins and directions of R rays from (R, 3) lists."""
    origins, directions = np.asarray(origins, dtype=np.float32), np.asarray(directions, dtype=np.float32)
    return Array3f(*(Float(column) for column in origins.T)), Array3f(*(Float(column) for column in directions.T))


def ks_distance_to_uniform(samples: np.ndarray, low: float, high: float) -> float:
    """Kolmogorov-Smirnov statistic of the samples against U(low, high)."""
    ordered = np.sort((samples - low) / (high - low))
    count = len(ordered)
    above = np.arange(1, count + 1) / count - ordered
    below = ordered - np.arange(count) / count
    return float(max(above.max(), below.max()))


# ------------------------------------------------------------------ clip_to_box


def test_clip_to_box_hit_miss_and_inside():
    origins, directions = rays(
        [[0, 0, -5], [0, 5, -5], [0.5, 0, 0], [3, 0, 0], [0, 0, 5], [0.5, 0.5, -3]],
        [[0, 0, 1], [0, 0, 1], [1, 0, 0], [1, 0, 0], [0, 0, 1], [0, 0, -1]],
    )
    # hit from outside (t 4..6); miss (parallel to z slab, outside y); start inside (near);
    # box behind the ray; pointing away; box behind along -z.
    t_start, t_end, hits = sampling.clip_to_box(origins, directions, BOX_MIN, BOX_MAX, 0.0, 100.0)
    np.testing.assert_allclose(t_start.numpy(), [4, 0, 0, 0, 0, 0], atol=1e-6)
    np.testing.assert_allclose(t_end.numpy(), [6, 0, 0.5, 0, 0, 0], atol=1e-6)
    assert hits.numpy().tolist() == [True, False, True, False, False, False]


def test_clip_to_box_near_far_and_oblique():
    origins, directions = rays([[0, 0, -5], [-3, -3, 0]], [[0, 0, 1], [np.sqrt(0.5), np.sqrt(0.5), 0]])
    t_start, t_end, hits = sampling.clip_to_box(origins, directions, BOX_MIN, BOX_MAX, Float(4.5, 0.0), Float(5.5, 10.0))
    np.testing.assert_allclose(t_start.numpy(), [4.5, 2 * np.sqrt(2)], rtol=1e-6)
    np.testing.assert_allclose(t_end.numpy(), [5.5, 4 * np.sqrt(2)], rtol=1e-6)
    assert hits.numpy().all()
    # far before the box: a miss with a zero-length segment at near.
    t_start, t_end, hits = sampling.clip_to_box(origins, directions, BOX_MIN, BOX_MAX, 1.0, 2.0)
    assert not hits.numpy().any()
    np.testing.assert_array_equal(t_start.numpy(), t_end.numpy())


# ------------------------------------------------------------------ stratified edges


def test_stratified_edges_deterministic():
    edges = sampling.stratified_edges(Float(2.0, 0.0, 1.0), Float(4.0, 1.0, 1.0), 4)
    assert edges.shape == (3, 5)
    np.testing.assert_allclose(
        edges.numpy(), [[2, 2.5, 3, 3.5, 4], [0, 0.25, 0.5, 0.75, 1], [1, 1, 1, 1, 1]], atol=1e-6
    )
    np.testing.assert_allclose(sampling.interval_midpoints(edges).numpy()[0], [2.25, 2.75, 3.25, 3.75])
    np.testing.assert_allclose(sampling.interval_lengths(edges).numpy()[0], [0.5] * 4)


def test_stratified_edges_jittered():
    ray_count, count = 500, 8
    t_start = Float(np.linspace(0, 2, ray_count, dtype=np.float32))
    t_end = t_start + 3.0
    edges = sampling.stratified_edges(t_start, t_end, count, dr.rng(1)).numpy()
    starts = t_start.numpy()[:, None]
    position = (edges - starts) / 3.0 * count  # edge position in strata units
    np.testing.assert_allclose(position[:, 0], 0, atol=1e-4)
    np.testing.assert_allclose(position[:, -1], count, atol=1e-4)
    offsets = position[:, 1:-1] - np.arange(1, count)
    assert np.all(np.abs(offsets) <= 0.5 + 1e-4)
    assert offsets.std() == pytest.approx(np.sqrt(1 / 12), rel=0.05)  # uniform within +-1/2
    assert np.all(np.diff(edges, axis=1) >= 0)
    midpoints = (0.5 * (position[:, 1:] + position[:, :-1]))
    assert np.all((midpoints >= np.arange(count) - 1e-4) & (midpoints <= np.arange(1, count + 1) + 1e-4))
    again = sampling.stratified_edges(t_start, t_end, count, dr.rng(1)).numpy()
    np.testing.assert_array_equal(edges, again)
    different = sampling.stratified_edges(t_start, t_end, count, dr.rng(2)).numpy()
    assert not np.array_equal(edges, different)


# ------------------------------------------------------------------ importance sampling


def uniform_edges(ray_count, count, start=0.0, end=1.0):
    return sampling.stratified_edges(dr.full(Float, start, ray_count), dr.full(Float, end, ray_count), count)


def test_importance_one_hot_weights():
    ray_count, count, fine = 3, 8, 64
    edges = uniform_edges(ray_count, count, 2.0, 6.0)
    weights = np.zeros((ray_count, count), dtype=np.float32)
    weights[[0, 1, 2], [0, 3, 7]] = 1.0
    for rng in (None, dr.rng(4)):
        samples = sampling.importance_samples(edges, TensorXf(weights), fine, rng, padding=0.0).numpy()
        assert samples.shape == (ray_count, fine)
        for ray, interval in enumerate([0, 3, 7]):
            low, high = 2.0 + 0.5 * interval, 2.5 + 0.5 * interval
            assert np.all((samples[ray] >= low - 1e-5) & (samples[ray] <= high + 1e-5))
    # With the default padding (mass 0.01 spread uniformly), about 99 % still land there.
    samples = sampling.importance_samples(edges, TensorXf(weights), 1000).numpy()
    inside = (samples[1] >= 3.5) & (samples[1] <= 4.0)
    assert inside.mean() == pytest.approx(1.0 - 0.01 * 7 / 8 / 1.01, abs=2e-3)


def test_importance_deterministic_example_and_proportions():
    # Docstring example: edges (0, 1, 2), weights (0, 1), K = 2 -> (1.25, 1.75).
    edges = TensorXf(np.array([[0, 1, 2]], dtype=np.float32))
    samples = sampling.importance_samples(edges, TensorXf(np.array([[0, 1]], dtype=np.float32)), 2, padding=0.0)
    np.testing.assert_allclose(samples.numpy(), [[1.25, 1.75]], atol=1e-6)
    # Weights (1, 3): a quarter of the samples in the first interval.
    samples = sampling.importance_samples(edges, TensorXf(np.array([[1, 3]], dtype=np.float32)), 400, padding=0.0)
    assert (samples.numpy() < 1).sum() == 100


def test_importance_flat_weights_are_uniform():
    ray_count, count, fine = 2000, 16, 8
    edges = uniform_edges(ray_count, count, 1.0, 3.0)
    weights = TensorXf(np.full((ray_count, count), 0.05, dtype=np.float32))
    deterministic = sampling.importance_samples(edges, weights, fine).numpy()
    np.testing.assert_allclose(deterministic, np.broadcast_to(1 + 2 * (np.arange(fine) + 0.5) / fine, deterministic.shape), atol=1e-5)
    random = sampling.importance_samples(edges, weights, fine, dr.rng(7)).numpy()
    # 16,000 pooled samples; KS critical value at the 1 % level is 1.63 / sqrt(n) = 0.013.
    assert ks_distance_to_uniform(random.ravel(), 1.0, 3.0) < 1.63 / np.sqrt(random.size)
    assert np.all(np.diff(random, axis=1) >= 0)


def test_importance_zero_weights_fall_back_to_uniform():
    # Jittered (unequal) coarse intervals and all-zero weights: samples are uniform in t,
    # with and without padding, and never NaN.
    ray_count, count, fine = 4, 16, 32
    t_start = Float(0.0, 1.0, 2.0, 3.0)
    edges = sampling.stratified_edges(t_start, t_start + 2.0, count, dr.rng(3))
    zeros = TensorXf(np.zeros((ray_count, count), dtype=np.float32))
    for padding in (0.0, 0.01):
        samples = sampling.importance_samples(edges, zeros, fine, padding=padding).numpy()
        assert np.all(np.isfinite(samples))
        expected = t_start.numpy()[:, None] + 2.0 * (np.arange(fine) + 0.5) / fine
        np.testing.assert_allclose(samples, expected, atol=1e-4)


def test_importance_zero_length_rays():
    edges = uniform_edges(2, 8, 1.5, 1.5)
    weights = TensorXf(np.zeros((2, 8), dtype=np.float32))
    samples = sampling.importance_samples(edges, weights, 16, dr.rng(0)).numpy()
    np.testing.assert_array_equal(samples, np.full((2, 16), 1.5, dtype=np.float32))


def test_importance_random_weights_sorted_and_in_range():
    ray_count, count, fine = 64, 32, 48
    edges = sampling.stratified_edges(dr.full(Float, 2.0, ray_count), dr.full(Float, 6.0, ray_count), count, dr.rng(5))
    weights = TensorXf(np.random.default_rng(0).exponential(size=(ray_count, count)).astype(np.float32) / count)
    samples = sampling.importance_samples(edges, weights, fine, dr.rng(6)).numpy()
    assert np.all(np.diff(samples, axis=1) >= 0)
    assert samples.min() >= 2.0 and samples.max() <= 6.0


# ------------------------------------------------------------------ merge and positions


def test_merge_sorted_matches_numpy_sort():
    generator = np.random.default_rng(0)
    ray_count = 50
    first = np.sort(generator.integers(0, 20, (ray_count, 9)).astype(np.float32), axis=1)  # with ties
    second = np.sort(generator.uniform(0, 20, (ray_count, 13)).astype(np.float32), axis=1)
    second[:, 4] = first[:, 2]  # ties across the two sets
    second = np.sort(second, axis=1)
    merged = sampling.merge_sorted(TensorXf(first), TensorXf(second)).numpy()
    np.testing.assert_array_equal(merged, np.sort(np.concatenate([first, second], axis=1), axis=1))


def test_sample_positions_and_directions():
    origins, directions = rays([[0, 0, 0], [1, 2, 3]], [[1, 0, 0], [0, 0, -1]])
    t = TensorXf(np.array([[1, 2], [3, 4]], dtype=np.float32))
    positions = sampling.sample_positions(origins, directions, t).numpy()
    np.testing.assert_allclose(positions, np.array([[1, 0, 0], [2, 0, 0], [1, 2, 0], [1, 2, -1]]).T)
    repeated = sampling.sample_directions(directions, 2).numpy()
    np.testing.assert_allclose(repeated, np.array([[1, 0, 0], [1, 0, 0], [0, 0, -1], [0, 0, -1]]).T)


def test_merge_of_coarse_edges_and_importance_samples():
    # The fine-network layout: S + 1 jittered coarse edges and K importance samples of
    # random weights merge into S + 1 + K sorted edges over the same segment.
    ray_count, count, fine = 256, 16, 32
    t_start = Float(np.random.default_rng(3).uniform(1, 2, ray_count).astype(np.float32))
    edges = sampling.stratified_edges(t_start, t_start + 1.5, count, dr.rng(8))
    weights = TensorXf(np.random.default_rng(4).dirichlet(np.ones(count) * 0.3, ray_count).astype(np.float32))
    samples = sampling.importance_samples(edges, weights, fine, dr.rng(9))
    merged = sampling.merge_sorted(edges, samples).numpy()
    assert merged.shape == (ray_count, count + 1 + fine)
    expected = np.sort(np.concatenate([edges.numpy(), samples.numpy()], axis=1), axis=1)
    np.testing.assert_array_equal(merged, expected)
    np.testing.assert_array_equal(merged[:, 0], edges.numpy()[:, 0])
    np.testing.assert_array_equal(merged[:, -1], edges.numpy()[:, -1])
