"""Hard numerical cases of the core: outputs and gradients stay finite and mean what they should.

Every case checks the values (against float64 references where there is one) and the
gradients that ``dr.backward`` leaves on the inputs or parameters.
"""

import math

import drjit as dr
import numpy as np
import pytest

from mi_nerf import config
from mi_nerf.backend import Array3f, Float, TensorXf
from mi_nerf.data.rays import RayBatch
from mi_nerf.data.splits import SceneBounds
from mi_nerf.fields import encoding
from mi_nerf.losses import colour_mse
from mi_nerf.model import NeRFModel
from mi_nerf.rendering import compositing, sampling

BOX_MIN, BOX_MAX = (-1.0, -1.0, -1.0), (1.0, 1.0, 1.0)


def tensor(values):
    return TensorXf(np.asarray(values, dtype=np.float32))


def finite(value) -> bool:
    return bool(np.all(np.isfinite(np.asarray(value.numpy() if hasattr(value, "numpy") else value))))


def reference_weights(sigma: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """NeRF's quadrature in float64: w_i = exp(-sum_(j<i) x_j) (1 - exp(-x_i)), x = sigma delta."""
    optical_depth = sigma.astype(np.float64) * delta.astype(np.float64)
    before = np.cumsum(optical_depth, axis=1) - optical_depth
    return np.exp(-before) * -np.expm1(-optical_depth)


def rays(origins, directions):
    origins = np.asarray(origins, dtype=np.float32)
    directions = np.asarray(directions, dtype=np.float32)
    directions = directions / np.linalg.norm(directions, axis=1, keepdims=True)
    return Array3f(*(Float(column) for column in origins.T)), Array3f(*(Float(column) for column in directions.T))


def backward_all(result: compositing.RenderedRays):
    """Backpropagate a loss that touches colour, opacity and depth of every ray."""
    dr.backward(dr.sum(result.colour, axis=None) + dr.sum(result.opacity) + dr.sum(result.distance))


# ------------------------------------------------------------------ compositing


def test_huge_density_with_intervals_near_zero_matches_float64():
    # sigma up to 1e6 and intervals from 1e-12 to 1e-2 (and exact zeros): optical depths from
    # 0 to 1e4. Weights must equal the float64 quadrature, and gradients be finite.
    generator = np.random.default_rng(0)
    sigma = (10.0 ** generator.uniform(0, 6, (16, 12))).astype(np.float32)
    delta = (10.0 ** generator.uniform(-12, -2, (16, 12))).astype(np.float32)
    delta[:, ::5] = 0.0
    sigma[0], delta[1] = 1e6, 1e-12
    sigma_t, delta_t = tensor(sigma), tensor(delta)
    dr.enable_grad(sigma_t, delta_t)
    weights = compositing.compositing_weights(sigma_t, delta_t)
    opacity = compositing.accumulated_opacity(weights)
    dr.backward(dr.sum(opacity) + dr.sum(weights * tensor(generator.uniform(size=(16, 12))), axis=None))
    np.testing.assert_allclose(weights.numpy(), reference_weights(sigma, delta), rtol=1e-4, atol=1e-6)
    assert np.all(weights.numpy() >= 0) and np.all(opacity.numpy() <= 1 + 1e-6)
    assert finite(sigma_t.grad) and finite(delta_t.grad)
    # d opacity / d sigma_0 = delta_0 exp(-sigma_0 delta_0) on the tiny-interval ray: not lost.
    assert np.abs(sigma_t.grad.numpy()[1]).max() > 0


def test_huge_density_after_empty_space_puts_the_weight_on_the_first_dense_interval():
    # 1e6 after three empty intervals, normal interval lengths: w ~ (0, 0, 0, 1, 0, ...), the
    # colour is the first dense sample's and the depth its midpoint.
    sigma = tensor([[0, 0, 0, 1e6, 1e6, 1e6, 1e6, 1e6]])
    colours = TensorXf(np.random.default_rng(2).uniform(size=(3, 1, 8)).astype(np.float32))
    edges = tensor([np.linspace(2.0, 4.0, 9)])
    dr.enable_grad(sigma, colours, edges)
    result = compositing.composite_rays(sigma, colours, edges, z_scale=Float(0.5))
    backward_all(result)
    np.testing.assert_allclose(result.weights.numpy(), [[0, 0, 0, 1, 0, 0, 0, 0]], atol=1e-6)
    assert result.distance.numpy()[0] == pytest.approx(2.875, abs=1e-5)
    assert result.z_depth.numpy()[0] == pytest.approx(1.4375, abs=1e-5)
    np.testing.assert_allclose(result.colour.numpy()[:, 0], colours.numpy()[:, 0, 3], atol=1e-6)
    assert finite(sigma.grad) and finite(colours.grad) and finite(edges.grad)
    # The colour gradient flows to the dense sample only.
    np.testing.assert_allclose(colours.grad.numpy()[:, 0, 3], 1.0, atol=1e-6)


def test_all_zero_densities_have_the_analytic_gradient():
    # sigma = 0: w = 0, opacity 0, colour = background, depth 0; d opacity / d sigma_i = delta_i.
    delta = np.array([[0.1, 0.2, 0.0, 0.7], [0.0, 0.0, 0.0, 0.0]], dtype=np.float32)
    sigma = TensorXf(np.zeros((2, 4), dtype=np.float32))
    colours = TensorXf(np.full((3, 2, 4), 0.2, dtype=np.float32))
    dr.enable_grad(sigma)
    edges = tensor(np.concatenate([np.full((2, 1), 1.0), 1.0 + np.cumsum(delta, axis=1)], axis=1))
    result = compositing.composite_rays(sigma, colours, edges)
    dr.backward(dr.sum(result.opacity) + dr.sum(result.distance))
    assert np.all(result.weights.numpy() == 0) and np.all(result.distance.numpy() == 0)
    np.testing.assert_array_equal(result.colour.numpy(), 1.0)
    np.testing.assert_allclose(sigma.grad.numpy(), delta, atol=1e-6)


def test_coincident_samples_change_nothing():
    # Zero-length intervals (repeated edges) get zero weight: the ray renders exactly like
    # the same ray with the duplicates removed, and their density gets no gradient.
    unique = np.array([1.0, 1.5, 2.0, 2.5, 3.0], dtype=np.float32)
    repeated = np.array([1.0, 1.0, 1.5, 2.0, 2.0, 2.0, 2.5, 3.0, 3.0], dtype=np.float32)
    sigma_unique = np.array([0.5, 3.0, 1.0, 2.0], dtype=np.float32)
    # The density of each repeated-edge interval: any value, here huge.
    sigma_repeated = np.array([1e6, 0.5, 3.0, 1e6, 1e6, 1.0, 2.0, 1e6], dtype=np.float32)
    colour_unique = np.random.default_rng(3).uniform(size=(3, 1, 4)).astype(np.float32)
    colour_repeated = np.zeros((3, 1, 8), dtype=np.float32)
    colour_repeated[:, :, [1, 2, 5, 6]] = colour_unique
    expected = compositing.composite_rays(tensor([sigma_unique]), tensor(colour_unique), tensor([unique]))
    sigma = tensor([sigma_repeated])
    edges = tensor([repeated])
    dr.enable_grad(sigma, edges)
    result = compositing.composite_rays(sigma, tensor(colour_repeated), edges)
    backward_all(result)
    np.testing.assert_array_equal(result.weights.numpy()[0, [0, 3, 4, 7]], 0.0)
    np.testing.assert_allclose(result.weights.numpy()[0, [1, 2, 5, 6]], expected.weights.numpy()[0], atol=1e-7)
    np.testing.assert_allclose(result.colour.numpy(), expected.colour.numpy(), atol=1e-6)
    np.testing.assert_allclose(result.distance.numpy(), expected.distance.numpy(), atol=1e-6)
    assert finite(sigma.grad) and finite(edges.grad)
    np.testing.assert_array_equal(sigma.grad.numpy()[0, [0, 3, 4, 7]], 0.0)


def test_all_samples_coincident():
    # A ray whose every edge is the same point: nothing to render, no NaN anywhere.
    edges = tensor([[2.0] * 9])
    sigma = tensor([[1e6] * 8])
    dr.enable_grad(sigma, edges)
    result = compositing.composite_rays(sigma, TensorXf(np.full((3, 1, 8), 0.3, dtype=np.float32)), edges)
    backward_all(result)
    assert result.opacity.numpy()[0] == 0 and result.distance.numpy()[0] == 0
    np.testing.assert_array_equal(result.colour.numpy(), 1.0)
    assert finite(sigma.grad) and finite(edges.grad)


def test_transmittance_underflows_to_zero_without_nan_on_long_rays():
    # 1024 samples of density 50 over 10 units: optical depth 500, exp(-500) = 0 in float32.
    count = 1024
    sigma = TensorXf(np.full((2, count), 50.0, dtype=np.float32))
    edges = tensor(np.stack([np.linspace(0.0, 10.0, count + 1), np.linspace(2.0, 12.0, count + 1)]))
    colours = TensorXf(np.full((3, 2, count), 0.25, dtype=np.float32))
    dr.enable_grad(sigma, colours, edges)
    deltas = sampling.interval_lengths(edges)
    transmittance = compositing.transmittance(sigma, deltas).numpy()
    result = compositing.composite_rays(sigma, colours, edges)
    backward_all(result)
    weights = result.weights.numpy()
    assert finite(transmittance) and finite(weights)
    assert np.all(transmittance[:, -1] == 0.0), "exp(-500) underflows to exactly 0"
    assert np.all(np.diff(transmittance, axis=1) <= 0), "transmittance never increases"
    assert np.all(weights >= 0) and np.all(weights.sum(axis=1) <= 1 + 1e-5)
    np.testing.assert_allclose(result.opacity.numpy(), 1.0, atol=1e-6)
    np.testing.assert_allclose(weights, reference_weights(sigma.numpy(), deltas.numpy()), atol=1e-6)
    np.testing.assert_allclose(result.colour.numpy(), 0.25, atol=1e-5)
    assert finite(sigma.grad) and finite(colours.grad) and finite(edges.grad)


@pytest.mark.parametrize("opacity", [0.0, 5e-7])
def test_depth_of_an_empty_ray_is_zero_with_finite_gradient(opacity):
    # Opacity 0 or below MIN_OPACITY: depth 0 (not 0 / 0), gradient finite.
    sigma_value = -math.log1p(-opacity) / 1.0 if opacity else 0.0
    sigma = tensor([[sigma_value, 0.0, 0.0, 0.0]])
    edges = tensor([[1.0, 2.0, 3.0, 4.0, 5.0]])
    dr.enable_grad(sigma)
    result = compositing.composite_rays(sigma, TensorXf(np.zeros((3, 1, 4), dtype=np.float32)), edges, z_scale=Float(0.7))
    dr.backward(dr.sum(result.distance) + dr.sum(result.z_depth))
    # 1 - exp(-x) in float32 is exact to half an ulp of 1 (6e-8) only, not relatively.
    assert result.opacity.numpy()[0] == pytest.approx(opacity, abs=6e-8)
    assert result.distance.numpy()[0] == 0.0 and result.z_depth.numpy()[0] == 0.0
    assert finite(sigma.grad)


def test_depth_just_above_the_empty_threshold_is_within_the_ray():
    # Opacity 3e-6 (just above MIN_OPACITY): the depth is a weighted mean of the midpoints.
    sigma = tensor([[0.0, 1e-6, 2e-6, 0.0]])
    edges = tensor([[1.0, 2.0, 3.0, 4.0, 5.0]])
    dr.enable_grad(sigma)
    result = compositing.composite_rays(sigma, TensorXf(np.zeros((3, 1, 4), dtype=np.float32)), edges)
    dr.backward(dr.sum(result.distance))
    assert result.opacity.numpy()[0] > compositing.MIN_OPACITY
    assert result.distance.numpy()[0] == pytest.approx((2.5 * 1 + 3.5 * 2) / 3, rel=1e-4)
    assert finite(sigma.grad)


# ------------------------------------------------------------------ clipping, sampling


def test_rays_that_miss_or_start_inside_the_box_render_finite():
    # Hit, miss (beside the box, and pointing away), start inside, start on a face, axis
    # aligned (zero direction components), grazing an edge of the box.
    origins, directions = rays(
        [[0, 0, -5], [0, 3, -5], [0, 0, 5], [0.2, -0.3, 0.1], [1, 0, 0], [0, -5, 0], [1, 1, -5]],
        [[0, 0, 1], [0, 0, 1], [0, 0, 1], [0, 0, 1], [1, 0, 0], [0, 1, 0], [0, 0, 1]],
    )
    near, far = 0.5, 20.0
    t_start, t_end, hits = sampling.clip_to_box(origins, directions, BOX_MIN, BOX_MAX, near, far)
    np.testing.assert_array_equal(hits.numpy(), [True, False, False, True, False, True, False])
    np.testing.assert_allclose(t_start.numpy()[[0, 3, 5]], [4.0, near, 4.0], atol=1e-6)
    np.testing.assert_allclose(t_end.numpy()[[0, 3, 5]], [6.0, 0.9, 6.0], atol=1e-6)
    missed = ~hits.numpy()
    np.testing.assert_array_equal(t_start.numpy()[missed], near)
    np.testing.assert_array_equal(t_end.numpy()[missed], near)
    for rng in (None, dr.rng(5)):
        edges = sampling.stratified_edges(t_start, t_end, 16, rng)
        sigma = TensorXf(np.full((7, 16), 3.0, dtype=np.float32))
        colours = TensorXf(np.full((3, 7, 16), 0.5, dtype=np.float32))
        dr.enable_grad(sigma, colours)
        result = compositing.composite_rays(sigma, colours, edges, z_scale=Float(np.ones(7, dtype=np.float32)))
        backward_all(result)
        assert finite(edges) and finite(result.colour) and finite(result.z_depth)
        assert finite(sigma.grad) and finite(colours.grad)
        opacity, distance = result.opacity.numpy(), result.distance.numpy()
        np.testing.assert_array_equal(opacity[missed], 0.0)
        np.testing.assert_array_equal(distance[missed], 0.0)
        np.testing.assert_array_equal(result.colour.numpy()[:, missed], 1.0)
        np.testing.assert_allclose(opacity[hits.numpy()], 1 - np.exp(-3.0 * (t_end - t_start).numpy()[hits.numpy()]),
                                   rtol=1e-5)
        inside = np.flatnonzero(hits.numpy())
        assert np.all((distance[inside] >= t_start.numpy()[inside]) & (distance[inside] <= t_end.numpy()[inside]))


def uniform_edges(ray_count, count, start, end):
    return sampling.stratified_edges(dr.full(Float, start, ray_count), dr.full(Float, end, ray_count), count)


@pytest.mark.parametrize("rng_seed", [None, 11])
def test_importance_sampling_of_degenerate_weights(rng_seed):
    # Rows: all zero, one-hot first, one-hot last, NaN, inf, NaN and inf mixed with normal
    # weights, a sum that overflows float32, negative weights.
    count, fine = 8, 32
    nan, inf = float("nan"), float("inf")
    weights = np.zeros((8, count), dtype=np.float32)
    weights[1, 0] = weights[2, count - 1] = 1.0
    weights[3, 4] = nan
    weights[4, 2] = inf
    weights[5] = [0.1, 0.2, nan, 0.1, inf, 0, 0, 0.3]
    weights[6] = 3e38
    weights[7] = [-1, 0, 0, 0.5, -0.25, 0, 0, 0]
    rows = len(weights)
    edges = uniform_edges(rows, count, 2.0, 6.0)

    def draw(values):
        rng = None if rng_seed is None else dr.rng(rng_seed)
        return sampling.importance_samples(edges, tensor(values), fine, rng).numpy()

    samples = draw(weights)
    assert finite(samples)
    assert np.all(np.diff(samples, axis=1) >= 0), "sorted"
    assert samples.min() >= 2.0 and samples.max() <= 6.0, "within [e_0, e_S]"
    # Contract: a ray with a NaN or inf weight, or whose weights overflow, is sampled like a
    # ray with no weight (uniformly); negative weights count as 0.
    cleaned = weights.copy()
    cleaned[3:7] = 0.0
    cleaned[7] = np.maximum(weights[7], 0.0)
    np.testing.assert_array_equal(samples, draw(cleaned))
    if rng_seed is None:  # (with jitter every ray draws its own levels)
        for row in (3, 4, 5, 6):
            np.testing.assert_array_equal(samples[row], samples[0])
    # One-hot rows: all but the padding share (~1 %) of the samples in the chosen interval.
    assert np.mean((samples[1] >= 2.0) & (samples[1] <= 2.5)) >= 0.9
    assert np.mean((samples[2] >= 5.5) & (samples[2] <= 6.0)) >= 0.9
    assert np.mean((samples[7] >= 3.5) & (samples[7] <= 4.0)) >= 0.9
    if rng_seed is None:
        np.testing.assert_allclose(samples[0], 2.0 + 4.0 * (np.arange(fine) + 0.5) / fine, atol=1e-5)
    else:  # stratified: one uniform sample in each of the K strata of [2, 6]
        strata = np.floor((samples[0] - 2.0) / 4.0 * fine)
        np.testing.assert_array_equal(strata, np.arange(fine))


def test_importance_samples_of_rays_with_coincident_edges_stay_in_range():
    # Repeated edges, and a ray that is a single point, with weights on both kinds of interval.
    edges = tensor([[1, 1, 1, 2, 2, 3], [4, 4, 4, 4, 4, 4]])
    weights = tensor([[0.2, 0.3, 0.1, 0.0, 0.4], [0.2, 0.0, 0.5, 0.0, 0.0]])
    for rng in (None, dr.rng(2)):
        samples = sampling.importance_samples(edges, weights, 16, rng).numpy()
        assert finite(samples) and np.all(np.diff(samples, axis=1) >= 0)
        assert samples[0].min() >= 1 and samples[0].max() <= 3
        np.testing.assert_array_equal(samples[1], 4.0)
        merged = sampling.merge_sorted(edges, TensorXf(samples)).numpy()
        assert np.all(np.diff(merged, axis=1) >= 0)


# ------------------------------------------------------------------ encoding


@pytest.mark.parametrize("magnitude, frequencies", [(1e4, 10), (1e6, 10), (3e8, 4), (1.0, 24)])
def test_positional_encoding_at_large_coordinates_is_bounded_and_accurate(magnitude, frequencies):
    generator = np.random.default_rng(4)
    values = (generator.uniform(-1, 1, (3, 64)) * magnitude).astype(np.float32)
    values[:, 0] = [magnitude, -magnitude, 0.0]
    points = tensor(values)
    dr.enable_grad(points)
    encoded = encoding.positional_encoding(points, frequencies)
    dr.backward(dr.sum(encoded, axis=None))
    result = encoded.numpy()
    assert finite(result) and finite(points.grad)
    np.testing.assert_array_equal(result[:3], values)  # identity channels
    assert np.abs(result[3:]).max() <= 1.0
    # Reference: the float32 input v is exact; sin(2^k pi v) = sin(pi (2^k v mod 2)) in float64.
    exact = values.astype(np.float64)
    reference_gradient = np.ones_like(exact)
    for octave in range(frequencies):
        phase = np.fmod(exact * 2.0**octave, 2.0)
        sines, cosines = result[3 + 6 * octave:6 + 6 * octave], result[6 + 6 * octave:9 + 6 * octave]
        np.testing.assert_allclose(sines, np.sin(np.pi * phase), atol=2e-4)
        np.testing.assert_allclose(cosines, np.cos(np.pi * phase), atol=2e-4)
        reference_gradient += 2.0**octave * np.pi * (np.cos(np.pi * phase) - np.sin(np.pi * phase))
    np.testing.assert_allclose(points.grad.numpy(), reference_gradient, rtol=1e-3, atol=2e-4 * 2.0**frequencies * 4)


# ------------------------------------------------------------------ the whole model


MODEL_RAYS = (
    # origin, direction, what happens
    ([0, 0, -4], [0, 0, 1], "hit"),
    ([0, 5, -4], [0, 0, 1], "miss"),
    ([0.2, 0.1, 0.0], [0, 0, 1], "inside"),
    ([0, 0, 4], [0, 0, 1], "miss"),  # points away from the box
    ([0.9, 0.9, 0.9], [1, 0, 0], "miss"),  # inside, but leaves before near
    ([0.3, -0.2, -3], [0.1, 0.2, 1], "hit"),
    ([1, 1, -4], [0, 0, 1], "miss"),  # grazes an edge
)


@pytest.mark.parametrize("samples_fine", [0, 8])
def test_model_on_rays_that_miss_start_inside_and_hit(samples_fine):
    settings = config.resolve("tiny", None, [f"sampling.samples_fine={samples_fine}", "field.density_activation=softplus"])
    near, far = 0.5, 8.0
    model = NeRFModel(settings, SceneBounds(np.array([BOX_MIN, BOX_MAX], dtype=float), near, far))
    origins, directions = rays([r[0] for r in MODEL_RAYS], [r[1] for r in MODEL_RAYS])
    kinds = np.array([r[2] for r in MODEL_RAYS])
    count = len(MODEL_RAYS)
    target = Array3f(*(Float(np.full(count, 0.5, dtype=np.float32)) for _ in range(3)))
    batch = RayBatch(origins, directions, Float(np.full(count, 0.9, dtype=np.float32)), target,
                     Float(np.zeros(count, dtype=np.float32)))
    t_start, t_end, _ = (value.numpy() for value in sampling.clip_to_box(origins, directions, BOX_MIN, BOX_MAX, near, far))
    parameters = model.parameters()
    for value in parameters.values():
        dr.enable_grad(value)
    for rng in (None, dr.rng(seed=1)):
        output = model(batch, rng=rng)
        loss = colour_mse(output.final.colour, target) + dr.mean(output.final.distance) + dr.mean(output.final.opacity)
        if output.fine is not None:
            loss += colour_mse(output.coarse.colour, target)
        dr.backward(loss)
        for rendered in filter(None, (output.coarse, output.fine)):
            colour, opacity = rendered.colour.numpy(), rendered.opacity.numpy()
            distance, z_depth = rendered.distance.numpy(), rendered.z_depth.numpy()
            assert finite(colour) and finite(opacity) and finite(distance) and finite(z_depth)
            miss = kinds == "miss"
            np.testing.assert_array_equal(colour[:, miss], 1.0)
            np.testing.assert_array_equal(opacity[miss], 0.0)
            np.testing.assert_array_equal(z_depth[miss], 0.0)
            assert np.all(opacity[~miss] > 0), "softplus density: every ray through the box has some opacity"
            assert np.all((distance[~miss] >= t_start[~miss] - 1e-5) & (distance[~miss] <= t_end[~miss] + 1e-5))
            np.testing.assert_allclose(z_depth, 0.9 * distance, rtol=1e-6)
        gradients = {name: value.grad.numpy() for name, value in parameters.items()}
        assert all(finite(gradient) for gradient in gradients.values())
        assert sum(np.abs(gradient).sum() for gradient in gradients.values()) > 0
        for value in parameters.values():
            dr.clear_grad(value)
