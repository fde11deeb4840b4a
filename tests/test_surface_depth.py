"""Depth that is the surface: median depth, the distortion loss, random backgrounds and the
opacity term, against hand-computed values, brute force, numpy and finite differences."""

import drjit as dr
import numpy as np
import pytest

from mi_nerf import losses
from mi_nerf.backend import Array3f, Float, TensorXf
from mi_nerf.data.rays import RayBatch
from mi_nerf.rendering import compositing


def tensor(values):
    return TensorXf(np.asarray(values, dtype=np.float32))


def median_reference(weights, edges):
    """Float64 numpy median of the transmittance along each ray (the documented formula)."""
    result = []
    for w, e in zip(weights, edges):
        before = 1.0 - np.concatenate([[0.0], np.cumsum(w)[:-1]])
        after = np.maximum(before - w, 0.0)
        value = 0.0
        for k in range(len(w)):
            if before[k] >= 0.5 > after[k]:
                fraction = 0.0 if after[k] == 0 else np.log(2 * before[k]) / np.log(before[k] / after[k])
                value = e[k] + fraction * (e[k + 1] - e[k])
        result.append(value)
    return np.array(result)


# --------------------------------------------------------------------------- median depth

MEDIAN_CASES = {
    # one-hot: an opaque interval [3, 4): the transmittance drops to 0 at its near edge
    "one-hot": ([0, 0, 0, 1.0, 0], [0, 1, 2, 3, 4, 5], 3.0),
    # the worked example of compositing.median_distance
    "example": ([0.393469, 0.383400], [2.0, 2.5, 3.0], 2.596574),
    # uniform 1/4 each over [0, 4): T = (1, .75, .5, .25); crosses 1/2 at the start of interval 2
    "uniform": ([0.25, 0.25, 0.25, 0.25], [0, 1, 2, 3, 4], 2.0),
    # two peaks of 0.4 and 0.5: the first leaves T = 0.6, the second crosses in interval 3
    "two peaks": ([0, 0.4, 0, 0.5, 0], [0, 1, 2, 3, 4, 5], 3.0 + np.log(1.2) / np.log(0.6 / 0.1)),
    # never opaque beyond 1/2: 0
    "translucent": ([0.1, 0.2, 0.15, 0.0], [0, 1, 2, 3, 4], 0.0),
    # exactly 1/2 in total: T ends at 1/2, which is not below it
    "half": ([0.25, 0.25, 0.0, 0.0], [0, 1, 2, 3, 4], 0.0),
}


@pytest.mark.parametrize("case", sorted(MEDIAN_CASES))
def test_median_depth_of_hand_made_weights(case):
    weights, edges, expected = MEDIAN_CASES[case]
    result = compositing.median_distance(tensor([weights]), tensor([edges])).numpy()
    assert result[0] == pytest.approx(expected, abs=1e-5)
    assert result[0] == pytest.approx(median_reference([np.array(weights)], [np.array(edges)])[0], abs=1e-5)


def test_median_depth_of_random_rays_matches_numpy():
    generator = np.random.default_rng(4)
    rays, samples = 300, 24
    sigma = generator.exponential(0.4, (rays, samples)) * (generator.random((rays, samples)) < 0.6)
    edges = np.sort(generator.uniform(2, 6, (rays, samples + 1)), axis=1)
    weights = compositing.compositing_weights(tensor(sigma), tensor(np.diff(edges, axis=1)))
    result = compositing.median_distance(weights, tensor(edges)).numpy()
    reference = median_reference(weights.numpy().astype(np.float64), edges)
    np.testing.assert_allclose(result, reference, atol=2e-4)
    opaque = weights.numpy().sum(axis=1) > 0.5
    assert opaque.any() and (~opaque).any()
    assert np.all(result[~opaque] == 0) and np.all((result[opaque] >= edges[opaque, 0]) & (result[opaque] <= edges[opaque, -1]))


def test_median_depth_of_a_sharp_surface_is_its_front_edge():
    # Density 0 until t = 3.2, then 1e4: the transmittance halves 7e-5 behind the surface.
    edges = np.linspace(2.0, 5.0, 61)[None]
    midpoints = 0.5 * (edges[:, 1:] + edges[:, :-1])
    sigma = np.where(midpoints > 3.2, 1e4, 0.0)
    weights = compositing.compositing_weights(tensor(sigma), tensor(np.diff(edges, axis=1)))
    assert compositing.median_distance(weights, tensor(edges)).numpy()[0] == pytest.approx(3.2, abs=1e-3)


@pytest.mark.parametrize("case", sorted(MEDIAN_CASES))
def test_median_crossing_of_a_ray_in_two_runs_is_its_median(case):
    """Packed marching finds the crossing segment by segment: each run starts at the
    transmittance the earlier runs left, and exactly one run (or none) has the crossing."""
    weights, edges, expected = MEDIAN_CASES[case]
    weights, edges = np.asarray(weights, np.float32), np.asarray(edges, np.float32)
    total, split = 0.0, len(weights) // 2
    for part in (slice(0, split), slice(split, len(weights))):
        count = len(weights[part])
        start = Float(np.full(count, 1.0 - weights[:part.start].sum(), np.float32))
        total += compositing.median_crossing(Float(weights[part]), Float(edges[:-1][part]),
                                             Float(np.diff(edges)[part]), count, start).numpy()[0]
    assert total == pytest.approx(expected, abs=1e-5)


# --------------------------------------------------------------------------- distortion


def distortion_reference(weights, edges, scale):
    """The O(S^2) definition of mip-NeRF 360's distortion loss, float64, mean over rays."""
    total = 0.0
    for w, e in zip(weights, edges):
        s = e / scale
        m = 0.5 * (s[1:] + s[:-1])
        total += np.sum(w[:, None] * w[None, :] * np.abs(m[:, None] - m[None, :])) + np.sum(w**2 * np.diff(s)) / 3
    return total / len(weights)


def test_distortion_of_the_worked_example():
    value = losses.distortion(tensor([[0.5, 0.5]]), tensor([[0.0, 1.0, 2.0]]), 1.0)
    assert float(value.numpy()[0]) == pytest.approx(2 / 3, abs=1e-6)


def test_distortion_matches_the_double_sum_and_is_smallest_for_a_point():
    generator = np.random.default_rng(0)
    rays, samples = 50, 16
    weights = generator.dirichlet(np.ones(samples), rays) * generator.uniform(0.2, 1, (rays, 1))
    edges = np.sort(generator.uniform(1, 5, (rays, samples + 1)), axis=1)
    value = float(losses.distortion(tensor(weights), tensor(edges), 3.5).numpy()[0])
    assert value == pytest.approx(distortion_reference(weights, edges, 3.5), rel=1e-5)
    # All weight in one interval costs only its own third; spread-out weight costs more.
    edges = np.linspace(0, 1, samples + 1)[None]
    point = np.zeros((1, samples))
    point[0, 5] = 1.0
    spread = np.full((1, samples), 1 / samples)
    assert float(losses.distortion(tensor(point), tensor(edges), 1).numpy()[0]) == pytest.approx(1 / 3 / samples, rel=1e-5)
    assert float(losses.distortion(tensor(spread), tensor(edges), 1).numpy()[0]) > 5 * (1 / 3 / samples)


def test_distortion_gradient_matches_finite_differences_through_compositing():
    generator = np.random.default_rng(1)
    rays, samples = 4, 12
    sigma = generator.uniform(0, 3, (rays, samples))
    edges = np.sort(generator.uniform(2, 4, (rays, samples + 1)), axis=1)
    sigma_tensor = tensor(sigma)
    dr.enable_grad(sigma_tensor)
    weights = compositing.compositing_weights(sigma_tensor, tensor(np.diff(edges, axis=1)))
    dr.backward(losses.distortion(weights, tensor(edges), 2.0))
    analytic = sigma_tensor.grad.numpy()

    def reference(values):
        delta = np.diff(edges, axis=1)
        optical = values * delta
        transmittance = np.exp(-np.concatenate([np.zeros((rays, 1)), np.cumsum(optical, axis=1)[:, :-1]], axis=1))
        return distortion_reference(transmittance * (1 - np.exp(-optical)), edges, 2.0)

    step = 1e-5
    for index in [(0, 0), (1, 5), (2, 11), (3, 7)]:
        plus, minus = sigma.copy(), sigma.copy()
        plus[index] += step
        minus[index] -= step
        numeric = (reference(plus) - reference(minus)) / (2 * step)
        assert analytic[index] == pytest.approx(numeric, rel=2e-3, abs=1e-6), index


def test_distortion_of_rays_without_weight_is_zero_with_zero_gradient():
    weights = tensor(np.zeros((3, 8)))
    dr.enable_grad(weights)
    value = losses.distortion(weights, tensor(np.tile(np.linspace(0, 1, 9), (3, 1))), 1.0)
    dr.backward(value)
    assert float(value.numpy()[0]) == 0.0 and np.all(weights.grad.numpy() == 0)


# --------------------------------------------------------------------------- backgrounds, opacity


def test_random_background_targets_and_predictions_match_numpy():
    generator = np.random.default_rng(2)
    rays = 64
    colour, alpha = generator.random((rays, 3)), generator.random(rays)
    alpha[:8], alpha[8:16] = 0.0, 1.0
    on_white = colour * alpha[:, None] + (1 - alpha[:, None])
    background = generator.random((rays, 3))
    zeros = Array3f(*(Float(np.zeros(rays, np.float32)) for _ in range(3)))
    batch = RayBatch(zeros, zeros, Float(np.ones(rays, np.float32)),
                     Array3f(*(Float(column.astype(np.float32)) for column in on_white.T)), Float(alpha.astype(np.float32)))
    moved = batch.with_background(background)
    target = np.stack([component.numpy() for component in moved.target], axis=1)
    np.testing.assert_allclose(target, colour * alpha[:, None] + (1 - alpha[:, None]) * background, atol=1e-6)
    np.testing.assert_array_equal(target[16:32] >= 0, True)
    # A prediction rendered on white, moved onto the same background: C + (1 - A)(b - 1).
    predicted, opacity = generator.random((3, rays)), generator.random(rays)
    over = compositing.over_background(tensor(predicted), Float(opacity.astype(np.float32)), moved.background).numpy()
    np.testing.assert_allclose(over, predicted + (1 - opacity)[None] * (background.T - 1), atol=1e-6)
    # ... which is the renderer's own compositing on that background.
    weights = tensor(generator.dirichlet(np.ones(5), rays) * 0.7)
    colours = tensor(generator.random((3, rays * 5)))
    white = compositing.composite_colour(weights, colours)
    direct = compositing.composite_colour(weights, colours, tensor(background.T))
    np.testing.assert_allclose(compositing.over_background(white, compositing.accumulated_opacity(weights),
                                                      moved.background).numpy(), direct.numpy(), atol=1e-6)
    selected = moved.select(8, 16)
    np.testing.assert_allclose(selected.background[0].numpy(), background[8:24, 0], atol=1e-7)


def test_opacity_term_by_hand():
    value = losses.opacity_mse(Float([1.0, 0.25, 0.0]), Float([1.0, 0.75, 1.0]))
    assert float(value.numpy()[0]) == pytest.approx((0 + 0.25 + 1) / 3)


# --------------------------------------------------------------------------- a pale sphere


@pytest.fixture(scope="module")
def pale_sphere(make_dataset):
    """The built-in sphere (light grey-blue, untextured, on white) at 20 px: 16 train views."""
    return make_dataset("sphere", 20, 20, (16, 1, 2), spp=4)


def opacity_and_depth_error(dataset, seed: int, random_background: bool):
    from mi_nerf import config
    from mi_nerf.data import splits
    from mi_nerf.data.rays import RayTable
    from mi_nerf.evaluation import metrics
    from mi_nerf.rendering import images
    from mi_nerf.training import loop

    settings = config.resolve("tiny", None, ["optimisation.iterations=200", "logging.validate_every=0", f"seed={seed}",
                                             f"loss.random_background={str(random_background).lower()}"])
    run = loop.start(loop.load_training_data(dataset), settings)
    loop.fit(run)
    split = splits.load_split(dataset, "test")
    table, model = RayTable(split), run.sync_model()
    scores = []
    for index in range(len(split)):
        image = images.render_view(model, table, index, split.intrinsics, 4096)
        scores.append(metrics.view_metrics(image.z_depth, image.opacity, split.depth[index], split.depth_mask[index]))
    return np.mean([s["opacity_in_mask"] for s in scores]), np.mean([s["abs_rel"] for s in scores])


@pytest.mark.slow
def test_random_backgrounds_make_a_pale_sphere_opaque(pale_sphere):
    # On white, a pale object does not have to be opaque to match its pixels: without random
    # backgrounds the tiny field leaves the sphere a translucent fog. Measured over seeds
    # 0, 1, 2 (200 steps): opacity in the mask 0.80 / 0.87 / 0.83 without, 0.92 / 0.93 / 0.92
    # with; AbsRel 9.2 / 7.4 / 8.3% without, 6.3 / 5.6 / 6.0% with.
    for seed in (0, 1, 2):
        without_opacity, without_error = opacity_and_depth_error(pale_sphere, seed, False)
        with_opacity, with_error = opacity_and_depth_error(pale_sphere, seed, True)
        assert with_opacity > without_opacity + 0.03, (seed, without_opacity, with_opacity)
        assert with_opacity > 0.9 and with_error < without_error, (seed, without_error, with_error)


def test_the_distortion_weight_decays_exponentially_over_the_run():
    from mi_nerf import config
    from mi_nerf.model import loss_weights

    settings = config.resolve("fast", None, ["loss.distortion_weight=0.1", "loss.distortion_decay=0.01"]).loss
    assert loss_weights(settings, 0.0)["distortion"] == pytest.approx(0.1)
    assert loss_weights(settings, 0.5)["distortion"] == pytest.approx(0.01)
    assert loss_weights(settings, 1.0)["distortion"] == pytest.approx(0.001)
    assert loss_weights(config.resolve("tiny").loss, 0.7)["distortion"] == 0.0
