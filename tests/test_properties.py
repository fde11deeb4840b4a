"""Property-based tests of the compositing and importance-sampling invariants (hypothesis).

Random densities (including 0 and up to 1e6) on random sorted interval edges (including
coincident edges, i.e. zero-length intervals). Example counts are small: every example
traces and compiles Dr.Jit kernels.
"""

import drjit as dr
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from mi_nerf.backend import TensorXf
from mi_nerf.rendering import compositing, sampling

SETTINGS = settings(max_examples=30, deadline=None, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])

# The sampled values are float32 numbers (hypothesis refuses a float64 like 1e-6 that float32 rounds).
DENSITY = st.one_of(st.just(0.0), st.sampled_from([float(np.float32(value)) for value in (1e-6, 1.0, 1e3, 1e6)]),
                    st.floats(0.0, 1e6, width=32, allow_nan=False, allow_infinity=False))
# Distances are 0 or normal floats: Dr.Jit's LLVM kernels flush subnormals (< 1.2e-38) to 0.
INCREMENT = st.one_of(st.just(0.0), st.floats(2.0**-20, 2.0, width=32))
START = st.one_of(st.just(0.0), st.floats(2.0**-20, 10.0))


@st.composite
def rays_with_densities(draw):
    """(sigma (R, S), edges (R, S + 1)) as float32 numpy arrays, edges sorted per ray."""
    ray_count = draw(st.integers(1, 4))
    sample_count = draw(st.integers(1, 12))
    sigma = draw(hnp.arrays(np.float32, (ray_count, sample_count), elements=DENSITY))
    start = draw(hnp.arrays(np.float64, (ray_count, 1), elements=START))
    steps = draw(hnp.arrays(np.float64, (ray_count, sample_count), elements=INCREMENT))
    # Rounding to float32 is monotonic, so the edges stay sorted (and repeats stay repeats).
    edges = np.concatenate([start, start + np.cumsum(steps, axis=1)], axis=1).astype(np.float32)
    return sigma, edges


@SETTINGS
@given(rays_with_densities())
def test_compositing_invariants(case):
    sigma, edges = case
    sigma_tensor, edge_tensor = TensorXf(sigma), TensorXf(edges)
    colours = TensorXf(np.full((3,) + sigma.shape, 0.5, dtype=np.float32))
    dr.enable_grad(sigma_tensor, colours)
    result = compositing.composite_rays(sigma_tensor, colours, edge_tensor)
    dr.backward(dr.sum(result.colour, axis=None) + dr.sum(result.distance))
    weights, opacity, distance = result.weights.numpy(), result.opacity.numpy(), result.distance.numpy()

    assert np.all(np.isfinite(weights)) and np.all(np.isfinite(distance))
    assert np.all(weights >= 0)
    assert np.all(weights.sum(axis=1) <= 1 + 1e-5)
    # opacity = 1 - final transmittance, the latter in float64 from the float32 inputs.
    deltas = np.diff(edges.astype(np.float64), axis=1)
    final_transmittance = np.exp(-np.sum(sigma.astype(np.float64) * deltas, axis=1))
    np.testing.assert_allclose(opacity, 1 - final_transmittance, atol=1e-5)
    # Zero-length intervals contribute nothing.
    assert np.all(weights[deltas == 0] == 0)
    # Depth lies within the ray wherever the ray is not empty; 0 where it is.
    low, high = edges[:, 0], edges[:, -1]
    tolerance = 1e-5 * np.maximum(1.0, np.abs(high))
    visible = opacity > 1e-4
    assert np.all(distance[visible] >= low[visible] - tolerance[visible])
    assert np.all(distance[visible] <= high[visible] + tolerance[visible])
    assert np.all(distance[opacity <= compositing.MIN_OPACITY] == 0)
    assert np.all(np.isfinite(sigma_tensor.grad.numpy())) and np.all(np.isfinite(colours.grad.numpy()))


WEIGHT = st.one_of(st.just(0.0), st.just(1.0), st.floats(0.0, 1.0, width=32, allow_nan=False))


@st.composite
def weighted_rays(draw):
    """(edges (R, S + 1), weights (R, S), K, rng seed or None)."""
    _, edges = draw(rays_with_densities())
    weights = draw(hnp.arrays(np.float32, (edges.shape[0], edges.shape[1] - 1), elements=WEIGHT))
    return edges, weights, draw(st.integers(1, 16)), draw(st.one_of(st.none(), st.integers(0, 2**31 - 1)))


@SETTINGS
@given(weighted_rays())
def test_importance_samples_are_sorted_and_within_the_ray(case):
    edges, weights, count, seed = case
    rng = None if seed is None else dr.rng(seed)
    samples = sampling.importance_samples(TensorXf(edges), TensorXf(weights), count, rng).numpy()
    assert samples.shape == (edges.shape[0], count)
    assert np.all(np.isfinite(samples))
    assert np.all(np.diff(samples, axis=1) >= 0)
    assert np.all(samples >= edges[:, :1]) and np.all(samples <= edges[:, -1:])
    # The merged set (the fine network's edges) stays sorted too.
    merged = sampling.merge_sorted(TensorXf(edges), TensorXf(samples)).numpy()
    assert np.all(np.diff(merged, axis=1) >= 0)
    np.testing.assert_array_equal(np.sort(merged, axis=1), np.sort(np.concatenate([edges, samples], axis=1), axis=1))
