"""Empty-space skipping: box clipping, the occupancy grid, culled evaluation, early stop."""

import math

import drjit as dr
import numpy as np
import pytest

from mi_nerf import config
from mi_nerf.backend import Array3f, Bool, Float, TensorXf, UInt32
from mi_nerf.data.rays import RayTable
from mi_nerf.rendering import compositing, culling, sampling
from mi_nerf.rendering.occupancy import OccupancyGrid
from mi_nerf.training import loop

from analytic_fields import rays_at_sphere, sphere_model
from support import kernels_compiled


def test_compact_and_expand_round_trip():
    mask = Bool([False, True, True, False, True])
    index, inverse, kept = culling.compact(mask)
    assert index.numpy().tolist() == [1, 2, 4, 4] and kept == 3  # padded to bucket_size(3) = 4
    values = TensorXf(np.arange(10, dtype=np.float32).reshape(2, 5))
    columns = culling.select_columns(values, index)
    np.testing.assert_array_equal(columns.numpy(), [[1, 2, 4, 4], [6, 7, 9, 9]])
    np.testing.assert_array_equal(culling.expand_columns(columns, inverse, mask).numpy(),
                                  [[0, 1, 2, 0, 4], [0, 6, 7, 0, 9]])


def test_pack_in_order_packs_each_lane_s_kept_numbers_by_hand():
    # The docstring's example, then lanes of 0, 1 and 3 kept intervals of S = 3 with bases.
    entries, counts = culling.pack_in_order(lambda sample: sample != 1, 2, 3, UInt32([0, 3]))
    assert entries.numpy().tolist() == [0, 2, 3, 5] and counts.numpy().tolist() == [2, 2]
    lane_kept = UInt32([0b000, 0b010, 0b111])  # bit j: interval j is kept
    entries, counts = culling.pack_in_order(lambda sample: (lane_kept >> sample) & 1 == 1, 3, 3, UInt32([0, 10, 20]))
    assert entries.numpy().tolist() == [11, 20, 21, 22] and counts.numpy().tolist() == [0, 1, 3]
    entries, counts = culling.pack_in_order(lambda sample: sample < 0, 3, 3)  # nothing kept
    assert dr.width(entries) == 0 and counts.numpy().tolist() == [0, 0, 0]
    entries, counts = culling.pack_in_order(lambda sample: sample >= 0, 0, 3)  # no lane
    assert dr.width(entries) == 0 and dr.width(counts) == 0


def test_padded_repeats_the_last_entry_up_to_the_bucket_size():
    assert culling.padded(UInt32([1, 2, 5, 7, 9])).numpy().tolist() == [1, 2, 5, 7, 9, 9]
    assert culling.padded(UInt32([3, 4])).numpy().tolist() == [3, 4]


@pytest.mark.parametrize("count, size", [(0, 0), (1, 1), (2, 2), (3, 4), (100, 108), (128, 128), (129, 153)])
def test_bucket_sizes_hold_the_count_with_bounded_padding(count, size):
    assert culling.bucket_size(count) == size
    assert size <= max(count, 1) * 2 ** 0.25 + 1


def test_expand_columns_passes_gradients_to_kept_values_only():
    mask = Bool([True, False, True])
    _, inverse, _ = culling.compact(mask)
    kept = TensorXf(np.array([[2.0, 3.0]], dtype=np.float32))
    dr.enable_grad(kept)
    full = culling.expand_columns(kept, inverse, mask)
    dr.backward(dr.sum(full * TensorXf(np.array([[10.0, 20.0, 30.0]], dtype=np.float32)), axis=None))
    np.testing.assert_array_equal(kept.grad.numpy(), [[10.0, 30.0]])


def test_place_columns_puts_parts_in_place_and_gathers_their_gradients():
    first = TensorXf(np.array([[1.0, 2.0, 9.0], [10.0, 20.0, 90.0]], dtype=np.float32))  # its 3rd column is padding
    second = TensorXf(np.array([[3.0], [30.0]], dtype=np.float32))
    for part in (first, second):
        dr.enable_grad(part)
    places = [UInt32([4, 0, 0]), UInt32([2])]
    actives = [Bool([True, True, False]), Bool([True])]
    placed = culling.place_columns([first, second], places, actives, 5)
    np.testing.assert_array_equal(placed.numpy(), [[2, 0, 3, 0, 1], [20, 0, 30, 0, 10]])
    dr.backward(dr.sum(placed * TensorXf(np.arange(10, dtype=np.float32).reshape(2, 5))))
    np.testing.assert_array_equal(dr.grad(first).numpy(), [[4, 0, 0], [9, 5, 0]])
    np.testing.assert_array_equal(dr.grad(second).numpy(), [[2], [7]])


def test_place_columns_compiles_once_for_parts_of_any_width():
    def inputs(widths):
        parts = [TensorXf(np.ones((2, width), dtype=np.float32)) for width in widths]
        places = [dr.arange(UInt32, width) * 2 + offset for offset, width in enumerate(widths)]
        actives = [dr.full(Bool, True, width) for width in widths]
        dr.eval(parts, places, actives)
        return parts, places, actives, 2 * sum(widths)

    dr.eval(culling.place_columns(*inputs([3, 5])))  # compiles
    arguments = inputs([7, 2])
    placed, compiled = kernels_compiled(lambda: culling.place_columns(*arguments))
    assert compiled == []
    assert float(dr.sum(placed.array)[0]) == 18.0


def test_stop_distance_is_the_far_edge_where_the_ray_turns_opaque():
    edges = TensorXf(np.array([[0, 1, 2, 3], [0, 1, 2, 3]], dtype=np.float32))
    weights = TensorXf(np.array([[0.0, 0.99999, 0.0], [0.2, 0.2, 0.2]], dtype=np.float32))
    stop = culling.stop_distance(edges, weights, 1e-4).numpy()
    assert stop[0] == 2.0 and math.isinf(stop[1])


def analytic_box_rays(count, seed):
    """Rays from a sphere of radius 5 towards points inside the unit box [-1, 1]^3."""
    generator = np.random.default_rng(seed)
    targets = generator.uniform(-0.9, 0.9, (count, 3))
    origins = generator.normal(size=(count, 3))
    origins = 5.0 * origins / np.linalg.norm(origins, axis=1, keepdims=True)
    directions = targets - origins
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    as_array = lambda values: Array3f(*(Float(column.astype(np.float32)) for column in values.T))
    return as_array(origins), as_array(directions), origins, directions


def box_density(edges, origins, directions, inside_density):
    """Density inside_density in [-1, 1]^3, else 0, at the interval midpoints."""
    points = sampling.sample_positions(origins, directions, sampling.interval_midpoints(edges)).numpy()
    inside = np.all(np.abs(points) <= 1.0, axis=0)
    return TensorXf(np.where(inside, inside_density, 0.0).astype(np.float32))


def test_clipping_matches_unclipped_sampling_on_rays_that_hit_the_box():
    origins, directions, origins_np, directions_np = analytic_box_rays(64, seed=1)
    box = ([-1.0] * 3, [1.0] * 3)
    start, end, hits = sampling.clip_to_box(origins, directions, *box, 0.0, 20.0)
    assert np.all(hits.numpy())
    chord = (end - start).numpy()
    expected = 1.0 - np.exp(-0.7 * chord)
    clipped = sampling.stratified_edges(start, end, 8)
    unclipped = sampling.stratified_edges(Float(np.zeros(64, np.float32)), Float(np.full(64, 20.0, np.float32)), 4000)
    for edges, tolerance in ((clipped, 1e-5), (unclipped, 5e-3)):
        samples = edges.shape[1] - 1
        colours = TensorXf(np.ones((3, 64 * samples), np.float32))
        result = compositing.composite_rays(box_density(edges, origins, directions, 0.7), colours, edges)
        np.testing.assert_allclose(result.opacity.numpy(), expected, atol=tolerance)


def test_rays_that_miss_the_box_get_empty_segments_and_cost_nothing():
    origins = Array3f(Float([0.0, 0.0]), Float([0.0, 0.0]), Float([5.0, 5.0]))
    directions = Array3f(Float([0.0, 1.0]), Float([0.0, 0.0]), Float([-1.0, 0.0]))  # hit, miss
    start, end, hits = sampling.clip_to_box(origins, directions, [-1] * 3, [1] * 3, 0.0, 20.0)
    assert hits.numpy().tolist() == [True, False]
    assert (end - start).numpy().tolist() == [2.0, 0.0]
    lengths = sampling.interval_lengths(sampling.stratified_edges(start, end, 4)).numpy()
    assert np.all(lengths[1] == 0.0) and index_count(lengths) == 4


def index_count(lengths):
    return culling.compact(Bool(lengths.ravel() > 0))[2]


def test_grid_marks_cells_with_density_and_queries_them():
    grid = OccupancyGrid([-1] * 3, [1] * 3, resolution=4, delta=0.1)
    assert grid.occupied_fraction() == 1.0  # nothing measured yet: every cell counts
    grid.update(lambda points: TensorXf(np.where(points.numpy()[0] > 0.5, 50.0, 0.0).astype(np.float32)), None)
    assert grid.occupied_fraction() == pytest.approx(0.25)  # the cells with x in [0.5, 1]
    points = TensorXf(np.array([[0.75, -0.75, 0.75, 3.0], [0, 0, 0.9, 0], [0, 0, -0.9, 0]], dtype=np.float32))
    assert grid.query(points).numpy().tolist() == [True, False, True, False]
    grid.update(lambda points: dr.zeros(TensorXf, (points.shape[1],)), None)
    assert grid.occupied_fraction() == pytest.approx(0.25), "decayed maximum: 50 * 0.95 is still occupied"


@pytest.fixture(scope="module")
def trained(make_dataset, tmp_path_factory):
    """A tiny SingleNeRF trained briefly on a 24 px sphere dataset."""
    dataset = make_dataset("sphere", 24, 24, (16, 1, 1), spp=8)
    settings = config.resolve("tiny", None, ["optimisation.iterations=120", "logging.validate_every=0", "sampling.samples_coarse=32"])
    run, _ = loop.train_in_folder(dataset, tmp_path_factory.mktemp("culling") / "run", settings, progress=False)
    run.sync_model()
    return run


def render_test_view(model, run):
    table = RayTable(run.training.split)
    indices = np.arange(24 * 24, dtype=np.uint32)
    with dr.suspend_grad():
        output = model(table.gather(indices))
    return output.final.colour.numpy(), output.coarse_samples


@pytest.mark.slow
def test_conservative_grid_leaves_the_image_unchanged_and_skips_samples(trained):
    model = trained.model
    reference, all_samples = render_test_view(model, trained)
    grid = OccupancyGrid(model.box_min, model.box_max, 32, delta=0.1, alpha_threshold=1e-4)
    generator = np.random.default_rng(0)
    for _ in range(4):
        grid.update(model.density, generator)
    model.grid = grid
    try:
        culled, kept = render_test_view(model, trained)
    finally:
        model.grid = None
    assert kept < 0.5 * all_samples, f"the grid should skip most samples, kept {kept} of {all_samples}"
    assert np.abs(culled - reference).max() < 0.02
    assert np.abs(culled - reference).mean() < 1e-3


@pytest.mark.slow
def test_a_batch_with_every_sample_culled_is_finite_with_finite_gradients(trained):
    model = trained.model
    grid = OccupancyGrid(model.box_min, model.box_max, 4, delta=0.1)
    grid.update(lambda points: dr.zeros(TensorXf, (points.shape[1],)), None)
    assert grid.occupied_fraction() == 0.0
    model.grid = grid
    try:
        table = RayTable(trained.training.split)
        batch = table.gather(np.arange(64, dtype=np.uint32))
        model.load_parameters(trained.optimizer)
        output = model(batch, rng=dr.rng(seed=3))
        loss = dr.mean(dr.square(output.final.colour - 0.5), axis=None)
        dr.backward(loss, flags=dr.ADFlag.Default | dr.ADFlag.AllowNoGrad)  # as train_step does
    finally:
        model.grid = None
    assert output.coarse_samples == 0
    np.testing.assert_array_equal(output.final.colour.numpy(), 1.0)
    np.testing.assert_array_equal(output.final.opacity.numpy(), 0.0)
    np.testing.assert_array_equal(output.final.z_depth.numpy(), 0.0)
    for value in trained.optimizer.values():
        gradient = value.grad.numpy()
        assert np.all(np.isfinite(gradient)) and np.all(gradient == 0.0)
        dr.clear_grad(value)


def test_single_pass_early_termination_matches_the_full_evaluation():
    # Some rays miss the sphere, most hit it and are opaque after a few samples inside.
    batch = rays_at_sphere()
    outputs = {}
    for threshold in (0.0, 1e-4):
        with dr.suspend_grad():
            outputs[threshold] = sphere_model(f"sampling.termination_threshold={threshold}")(batch)
    full, marched = outputs[0.0], outputs[1e-4]
    np.testing.assert_allclose(marched.final.colour.numpy(), full.final.colour.numpy(), atol=2e-4)
    np.testing.assert_allclose(marched.final.opacity.numpy(), full.final.opacity.numpy(), atol=2e-4)
    np.testing.assert_allclose(marched.final.median_distance.numpy(), full.final.median_distance.numpy(), atol=1e-5)
    np.testing.assert_allclose(marched.final.distance.numpy(), full.final.distance.numpy(), atol=1e-3)
    hits = full.final.opacity.numpy() > 0.99
    assert hits.mean() > 0.4
    # Without a grid the samples in front of the sphere are evaluated too; those behind its
    # front surface are not.
    assert marched.coarse_samples < 0.85 * full.coarse_samples, (marched.coarse_samples, full.coarse_samples)


def test_rays_that_miss_the_box_cost_the_coarse_and_fine_networks_nothing(monkeypatch):
    # The classic coarse + fine model has no grid: only the empty intervals of rays that miss
    # the box are skipped, and everything is as if they had been evaluated.
    model = sphere_model("sampling.samples_coarse=16", "sampling.samples_fine=16")
    model.coarse = type(model.fine)(model.config.field, seed=1)  # two MLP fields, not the analytic sphere
    batch = rays_at_sphere(96, spread=2.5)  # the box's edge is at spread 1.33: about half miss it
    _, _, hits = sampling.clip_to_box(batch.origins, batch.directions, model.box_min, model.box_max, model.near,
                                      model.far)
    hit_count = int(dr.count(hits)[0])
    assert 20 < hit_count < 76
    parameters = model.parameters()

    def render():
        dr.enable_grad(parameters)
        output = model(batch, rng=dr.rng(seed=5))
        loss = sum(dr.mean(dr.square(rendered.colour - 0.3), axis=None) + dr.mean(rendered.distance)
                   for rendered in (output.coarse, output.final))
        dr.backward(loss)
        gradients = {name: value.grad.numpy() for name, value in parameters.items()}
        dr.disable_grad(parameters)
        return output, gradients

    skipped, skipped_gradients = render()
    compact = culling.compact
    monkeypatch.setattr(culling, "compact", lambda mask: compact(dr.full(Bool, True, dr.width(mask))))
    full, full_gradients = render()
    assert (skipped.coarse_samples, skipped.fine_samples) == (hit_count * 16, hit_count * 32)
    assert (full.coarse_samples, full.fine_samples) == (96 * 16, 96 * 32)
    for name in ("colour", "opacity", "distance", "z_depth"):
        for skipped_pass, full_pass in ((skipped.coarse, full.coarse), (skipped.final, full.final)):
            np.testing.assert_allclose(getattr(skipped_pass, name).numpy(), getattr(full_pass, name).numpy(),
                                       rtol=1e-5, atol=1e-6, err_msg=name)
    missed = ~hits.numpy()
    np.testing.assert_array_equal(skipped.final.colour.numpy()[:, missed], 1.0)
    for name, gradient in skipped_gradients.items():
        assert np.any(gradient != 0.0), name
        np.testing.assert_allclose(gradient, full_gradients[name], rtol=1e-4, atol=1e-7, err_msg=name)


def test_training_passes_take_the_warm_up_sample_count_until_the_grid_is_refreshed():
    """sampling.warmup_samples: every ray crosses the box and every cell counts as occupied
    before the first refresh, so a training pass evaluates exactly R x warmup_samples samples;
    a render, and any pass after a refresh (or from a restored measured grid), takes
    samples_coarse."""
    model = sphere_model("sampling.grid_resolution=8", "sampling.warmup_samples=24")
    rays = rays_at_sphere(100, spread=0.6)
    with dr.suspend_grad():
        assert model(rays, rng=dr.rng(seed=1)).coarse_samples == 100 * 24
        assert model(rays).coarse_samples == 100 * 96, "a render is not a warm-up step"
        model.grid.update(lambda points: dr.full(TensorXf, 50.0, (points.shape[1],)), None)
        assert model.grid.refreshed
        assert model(rays, rng=dr.rng(seed=1)).coarse_samples == 100 * 96
        model.grid.load_state(np.full(model.grid.cell_count, np.inf, np.float32))  # a checkpoint from the warm-up
        assert not model.grid.refreshed
        assert model(rays, rng=dr.rng(seed=1)).coarse_samples == 100 * 24
        model.grid.load_state(np.full(model.grid.cell_count, 50.0, np.float32))
        assert model(rays, rng=dr.rng(seed=1)).coarse_samples == 100 * 96
    assert sphere_model("sampling.grid_resolution=8", "sampling.warmup_samples=200").coarse_samples(True) == 96
    assert sphere_model("sampling.warmup_samples=24").coarse_samples(True) == 96, "no grid, no warm-up"
