"""Packed training (mi_nerf.rendering.packed): per-ray sums and scans by hand, their gradients,
and a packed step against the dense (R, S) one on analytic and learnt fields."""

import drjit as dr
import numpy as np
import pytest

from analytic_fields import SolidSphere, rays_at_sphere, sphere_model
from mi_nerf import config
from mi_nerf.backend import Array3f, Float, TensorXf, UInt32
from mi_nerf.data.splits import SceneBounds
from mi_nerf.model import NeRFModel, loss_weights
from mi_nerf.rendering import compositing, packed, sampling


def hand_segments():
    """Two rays of S = 2 samples, mask (T, F, T, T), packed into 4 entries (one padding)."""
    return packed.segments_of(UInt32([0, 2, 3, 3]), 3, UInt32([1, 2]), 2)


def test_segments_sums_and_scans_by_hand():
    segments = hand_segments()
    assert segments.ray.numpy().tolist()[:3] == [0, 1, 1]
    assert segments.valid.numpy().tolist() == [True, True, True, False]
    assert segments.offset.numpy().tolist() == [0, 1] and segments.count.numpy().tolist() == [1, 2]
    values = Float([1.0, 2.0, 4.0, 8.0])  # 8 is padding: never counted
    dr.enable_grad(values)
    (sums,), (scans,) = packed.ray_sums([values], segments), packed.exclusive_scans([values], segments)
    assert sums.numpy().tolist() == [1.0, 6.0]
    assert scans.numpy().tolist() == [0.0, 0.0, 2.0, 0.0]
    # d/dx of 3 S_0 + 5 S_1 + sum_j c_j E_j with c = (1, 2, 3, 4): E_2 = x_1, so x_1 gets 5 + 3.
    dr.backward(dr.sum(sums * Float([3.0, 5.0])) + dr.sum(scans * Float([1.0, 2.0, 3.0, 4.0])))
    assert values.grad.numpy().tolist() == [3.0, 8.0, 5.0, 0.0]


def random_packing(seed, rays=37, samples=11):
    """Segments of a random (rays, samples) mask, some rays empty, padded by 5, and the mask."""
    generator = np.random.default_rng(seed)
    mask = generator.random((rays, samples)) < 0.4
    mask[::7] = False  # rays without a kept sample
    index = np.flatnonzero(mask).astype(np.uint32)
    padded = np.concatenate([index, np.full(5, index[-1], np.uint32)])
    return packed.segments_of(UInt32(padded), len(index), UInt32(mask.sum(axis=1)), samples), mask


def test_sums_and_scans_and_their_gradients_match_numpy_on_random_packings():
    segments, mask = random_packing(1)
    kept = int(mask.sum())
    generator = np.random.default_rng(2)
    values_np = generator.normal(size=kept + 5).astype(np.float32)
    weights_sum = generator.normal(size=mask.shape[0]).astype(np.float32)
    weights_scan = generator.normal(size=kept + 5).astype(np.float32)
    values, second = Float(values_np), Float(3.0 * values_np)
    dr.enable_grad(values, second)
    sums, sums_second = packed.ray_sums([values, second], segments)  # two channels, one scan
    scans, scans_second = packed.exclusive_scans([values, second], segments)
    loss = dr.sum(sums * Float(weights_sum)) + dr.sum(scans * Float(weights_scan))
    np.testing.assert_allclose(sums_second.numpy(), 3.0 * sums.numpy(), rtol=1e-6, atol=1e-5)
    np.testing.assert_allclose(scans_second.numpy(), 3.0 * scans.numpy(), rtol=1e-6, atol=1e-5)
    dr.backward(loss + dr.sum(sums_second) + dr.sum(scans_second))
    ray = np.repeat(np.arange(mask.shape[0]), mask.sum(axis=1))
    expected_loss, expected_grad = 0.0, np.zeros(kept + 5)
    for j in range(kept):
        earlier = np.flatnonzero((ray == ray[j]) & (np.arange(kept) < j))
        later = np.flatnonzero((ray == ray[j]) & (np.arange(kept) > j))
        expected_loss += weights_sum[ray[j]] * values_np[j] + weights_scan[j] * values_np[earlier].sum()
        expected_grad[j] = weights_sum[ray[j]] + weights_scan[later].sum()
    assert loss.numpy()[0] == pytest.approx(expected_loss, rel=1e-5, abs=1e-4)
    later_count = [((ray == ray[j]) & (np.arange(kept) > j)).sum() for j in range(kept)]
    np.testing.assert_allclose(second.grad.numpy()[:kept], 1.0 + np.array(later_count), rtol=1e-6)
    np.testing.assert_allclose(values.grad.numpy(), expected_grad, rtol=1e-5, atol=1e-5)


def packed_loss(thickness_np, colour_np, edges_np, segments):
    """Colour (on a grey background), opacity and distortion of a packed composite, summed."""
    thickness = Float(thickness_np)
    dr.enable_grad(thickness)
    near, far = Float(edges_np[0]), Float(edges_np[1])
    rendered, intervals = packed.composite(thickness, Array3f(*(Float(row) for row in colour_np)), near, far, segments)
    colour = compositing.over_background(rendered.colour, rendered.opacity, Array3f(0.3, 0.5, 0.7))
    loss = dr.mean(dr.square(colour - 0.4), axis=None) + dr.mean(dr.square(rendered.opacity - 0.8)) + packed.distortion(
        intervals, 2.0)
    return loss, thickness


def test_packed_composite_gradients_match_finite_differences():
    segments, mask = random_packing(3, rays=9, samples=6)
    kept = int(mask.sum())
    generator = np.random.default_rng(4)
    thickness_np = generator.uniform(0.0, 1.5, kept + 5).astype(np.float32)
    colour_np = generator.uniform(0.0, 1.0, (3, kept + 5)).astype(np.float32)
    start = generator.uniform(0.0, 1.0, kept + 5).astype(np.float32)
    edges_np = np.stack([start, start + 0.3]).astype(np.float32)
    loss, thickness = packed_loss(thickness_np, colour_np, edges_np, segments)
    dr.backward(loss)
    gradient = thickness.grad.numpy()
    step = 1e-2
    for j in range(0, kept, 3):
        shifted = [thickness_np.copy(), thickness_np.copy()]
        shifted[0][j] += step
        shifted[1][j] -= step
        plus, minus = (packed_loss(values, colour_np, edges_np, segments)[0].numpy()[0] for values in shifted)
        assert gradient[j] == pytest.approx((plus - minus) / (2 * step), rel=2e-2, abs=2e-4), j
    assert np.all(gradient[kept:] == 0.0), "padding has no gradient"


def hash_model(*overrides):
    """A small randomly initialised hash-grid single-field model over [-1, 1]^3 (a learnt field)."""
    settings = config.resolve("fast", None, ["field.levels=4", "field.table_size_log2=10", "field.finest_resolution=32",
                                             "field.hidden_width=16", "field.colour_width=16", "sampling.samples_coarse=24",
                                             "loss.distortion_weight=0.05", "loss.opacity_weight=0.1", *overrides])
    return NeRFModel(settings, SceneBounds(np.array([[-1.0] * 3, [1.0] * 3]), 0.5, 8.0))


def surface_model(*overrides):
    """A small randomly initialised sdf model (the surface preset shrunk)."""
    settings = config.resolve("surface", None, ["field.levels=4", "field.table_size_log2=10", "field.finest_resolution=32",
                                                "field.hidden_width=16", "field.colour_width=16",
                                                "sampling.samples_coarse=24", "field.cos_anneal_steps=0",
                                                "field.initial_sharpness=0.6", "loss.distortion_weight=0.05",
                                                *overrides])
    return NeRFModel(settings, SceneBounds(np.array([[-1.0] * 3, [1.0] * 3]), 0.5, 8.0))


def loss_and_gradients(model, batch, seed=5):
    """(total loss, its terms, every parameter's gradient) of one rendered batch with jittered
    samples from ``seed``; the grid (if any) marks the analytic sphere's cells."""
    if model.grid is not None:
        model.grid.update(SolidSphere(fog=5.0).density_at, None)
    parameters = model.parameters()
    for value in parameters.values():
        dr.enable_grad(value)
    model.load_parameters(parameters)
    output = model(batch, rng=dr.rng(seed), step=3)
    terms = model.get_loss_dict(output, batch)
    weights = loss_weights(model.config.loss)
    loss = sum(weights[name] * value for name, value in terms.items())
    dr.backward(loss, flags=dr.ADFlag.Default | dr.ADFlag.AllowNoGrad)
    gradients = {name: value.grad.numpy() for name, value in parameters.items()}
    return float(loss.numpy().ravel()[0]), {name: float(value.numpy().ravel()[0]) for name, value in terms.items()}, gradients, output


def with_background(batch):
    """The batch with a random background per ray."""
    generator = np.random.default_rng(6)
    colours = generator.uniform(0, 1, (3, len(batch))).astype(np.float32)
    return type(batch)(batch.origins, batch.directions, batch.z_scale, batch.target, batch.alpha,
                       Array3f(*(Float(row) for row in colours)))


@pytest.mark.parametrize("make_model, overrides", [
    (hash_model, ()), (hash_model, ("sampling.grid_resolution=16",)),
    (hash_model, ("sampling.grid_resolution=16", "sampling.termination_threshold=0.01")),
    (surface_model, ("sampling.termination_threshold=1e-3",)),
], ids=["hash", "hash-grid", "hash-grid-terminate", "sdf-grid-terminate"])
def test_a_packed_step_gives_the_dense_steps_loss_and_gradients(make_model, overrides):
    # Wide rays: some miss the box, some have no kept sample, most cross the grid's sphere.
    batch = with_background(rays_at_sphere(count=300, spread=1.3, seed=7))
    results = {}
    for layout in ("false", "true"):
        results[layout] = loss_and_gradients(make_model(*overrides, f"sampling.packed={layout}"), batch)
    (dense_loss, dense_terms, dense_grads, dense), (packed_loss_, packed_terms, packed_grads, pack) = (
        results["false"], results["true"])
    assert pack.packed is not None and dense.packed is None
    assert pack.coarse_samples == dense.coarse_samples
    if "sampling.grid_resolution=16" in overrides or make_model is surface_model:
        assert pack.coarse_samples < 0.8 * len(batch) * 24, "the grid culls samples"
    assert packed_loss_ == pytest.approx(dense_loss, rel=1e-5)
    assert packed_terms.keys() == dense_terms.keys() and "distortion" in packed_terms
    for name in dense_terms:
        assert packed_terms[name] == pytest.approx(dense_terms[name], rel=1e-4, abs=1e-7), name
    for name, gradient in dense_grads.items():
        scale = max(np.abs(gradient).max(), 1e-8)
        np.testing.assert_allclose(packed_grads[name], gradient, atol=2e-4 * scale, err_msg=name)
    for quantity in ("colour", "opacity", "distance", "median_distance", "z_depth"):
        np.testing.assert_allclose(getattr(pack.final, quantity).numpy(), getattr(dense.final, quantity).numpy(),
                                   atol=2e-5, err_msg=quantity)


def test_the_training_interval_pass_keeps_what_the_dense_candidates_keep():
    # Jittered edges, rays that miss the box and rays whose intervals all lie in empty cells.
    model = hash_model("sampling.grid_resolution=16")
    model.grid.update(SolidSphere(fog=5.0).density_at, None)
    batch = rays_at_sphere(count=300, spread=1.3, seed=7)
    t_start, t_end, _ = sampling.clip_to_box(batch.origins, batch.directions, model.box_min, model.box_max,
                                             model.near, model.far)
    edges = sampling.stratified_edges(t_start, t_end, 24, dr.rng(3))
    columns, _, keep = model._candidates(batch, edges)
    ids, counts = model._kept_intervals(batch, edges)
    mask = keep.numpy().reshape(300, 24)
    assert 0 < mask.sum() < 0.5 * mask.size and (mask.sum(axis=1) == 0).sum() > 30
    assert ids.numpy().tolist() == np.flatnonzero(mask).tolist()
    assert counts.numpy().tolist() == mask.sum(axis=1).tolist()
    # The intervals' columns at those ids are the dense layout's, bit for bit.
    for gathered, dense in zip(model._interval_columns(batch, edges, ids), columns):
        np.testing.assert_array_equal(gathered.numpy(), dense.numpy()[:, np.flatnonzero(mask)])


def test_packed_rays_with_no_kept_sample_are_empty_and_a_batch_of_them_has_no_gradient():
    # Every ray points away from the box: nothing is kept anywhere.
    batch = rays_at_sphere(count=50)
    away = type(batch)(batch.origins, -batch.directions, batch.z_scale, batch.target, batch.alpha)
    loss, terms, gradients, output = loss_and_gradients(hash_model(), with_background(away))
    assert output.coarse_samples == 0
    assert np.all(output.final.opacity.numpy() == 0.0) and np.all(output.final.colour.numpy() == 1.0)
    assert np.all(output.final.distance.numpy() == 0.0)
    assert np.isfinite(loss) and all(np.isfinite(value) for value in terms.values())
    assert all(np.all(gradient == 0.0) for gradient in gradients.values())


def test_packed_compositing_of_huge_densities_and_opaque_rays_stays_finite():
    model = sphere_model("sampling.packed=true", field=SolidSphere(density=1e8))
    batch = rays_at_sphere(count=64)
    with dr.suspend_grad():
        output = model(batch)
    opacity = output.final.opacity.numpy()
    assert np.all(np.isfinite(output.final.colour.numpy())) and np.all(np.isfinite(output.final.distance.numpy()))
    hits = opacity > 0.5
    assert hits.any() and np.allclose(opacity[hits], 1.0, atol=1e-6)


def mlp_model(*overrides):
    """A small randomly initialised MLP single-field model over [-1, 1]^3 (the tiny preset's)."""
    settings = config.resolve("tiny", None, ["loss.distortion_weight=0.05", "sampling.grid_resolution=16",
                                             "sampling.samples_coarse=24", *overrides])
    return NeRFModel(settings, SceneBounds(np.array([[-1.0] * 3, [1.0] * 3]), 0.5, 8.0))


@pytest.mark.parametrize("termination", ["0", "0.01"])
def test_packed_gradients_are_bitwise_reproducible(termination):
    # The hash grid's table gradient is a scatter-add of many samples into one entry, whose
    # order varies between threads in either layout; an MLP with deterministic biases has none.
    batch = with_background(rays_at_sphere(count=300, spread=1.3, seed=7))
    first, second = (loss_and_gradients(mlp_model("deterministic=true", f"sampling.termination_threshold={termination}"),
                                        batch) for _ in range(2))
    assert first[3].packed is not None and first[3].coarse_samples < 300 * 24
    assert first[0] == second[0]
    for name, gradient in first[2].items():
        assert np.array_equal(gradient, second[2][name]), name


def test_an_empty_tensor_layout_is_never_built_for_a_packed_pass():
    output = hash_model()(rays_at_sphere(count=16), rng=None)
    assert output.final.weights is None and output.final_edges is None
    assert isinstance(output.packed.weights, Float) and isinstance(output.final.colour, TensorXf)


def test_packed_speed_script_times_both_layouts_side_by_side(sphere_dataset):
    """scripts/bench/packed_speed.py end to end on a tiny run: one record per layout, the
    warm-up and the rest timed apart."""
    import json

    from support import run_script

    completed = run_script("bench/packed_speed.py", sphere_dataset, "--steps", "6", "--threads", "1",
                           "--set", "field.levels=4", "--set", "field.table_size_log2=10",
                           "--set", "sampling.samples_coarse=16", "--set", "sampling.rays_per_step=64",
                           "--set", "sampling.grid_warmup=4")
    record = json.loads(completed.stdout.splitlines()[-1])
    assert record["warmup_steps"] == 4
    for layout in ("dense", "packed"):
        phases = record[layout]
        assert phases["warm-up"]["seconds"] > 0 and phases["after"]["seconds"] > 0
        assert phases["total_seconds"] == pytest.approx(phases["warm-up"]["seconds"] + phases["after"]["seconds"],
                                                        abs=0.02)
