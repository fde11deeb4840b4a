"""Packed rendering (mi_nerf.rendering.march) against the dense path's full evaluation on analytic fields."""

import copy
import dataclasses
import json

import drjit as dr
import numpy as np
import pytest

from mi_nerf import backend, config, memory
from mi_nerf.data import splits
from mi_nerf.data.rays import RayTable
from mi_nerf.rendering import images, march, sampling
from mi_nerf.training import checkpoint

from analytic_fields import SolidSphere, rays_at_sphere, sphere_model
from support import run_script

SAMPLES = 96  # analytic_fields.sphere_model's samples per ray
OUTPUTS = ("colour", "opacity", "distance", "median_distance", "z_depth")


def dense(model, batch):
    """The dense (R, S) path's rendering of ``batch`` by ``model``, per-sample weights included."""
    model = copy.copy(model)
    model.config = dataclasses.replace(model.config, sampling=dataclasses.replace(model.config.sampling, packed=False))
    with dr.suspend_grad():
        return model(batch, rng=None)


def assert_close(packed, full, atol):
    for name in OUTPUTS:
        np.testing.assert_allclose(getattr(packed, name).numpy(), getattr(full, name).numpy(), atol=atol, err_msg=name)


def test_segments_double_and_cover_every_sample_once():
    assert march.segment_bounds(128, 16) == [(0, 16), (16, 48), (48, 112), (112, 128)]
    assert march.segment_bounds(0, 8) == []
    for count, first in ((1, 1), (7, 2), (96, 8), (100, 200)):
        bounds = march.segment_bounds(count, first)
        assert bounds[0][0] == 0 and bounds[-1][1] == count
        assert all(previous[1] == following[0] for previous, following in zip(bounds, bounds[1:]))


@pytest.mark.parametrize("field", [SolidSphere(), SolidSphere(density=8.0, fog=1.5), SolidSphere(density=1e30),
                                   SolidSphere(density=0.0)], ids=["opaque", "fog", "huge-density", "empty"])
def test_packed_rendering_is_the_full_evaluation_without_a_threshold(field):
    # Spread 2: some rays miss the box, some the sphere (and its fog), most hit it.
    batch = rays_at_sphere(spread=2.0)
    model = sphere_model("sampling.render_threshold=0", field=field)
    packed, evaluated = march.march(model, batch)
    full = dense(model, batch).final
    assert_close(packed, full, atol=2e-6)
    for name in OUTPUTS:
        assert np.all(np.isfinite(getattr(packed, name).numpy())), name
    _, _, hits = sampling.clip_to_box(batch.origins, batch.directions, model.box_min, model.box_max, model.near,
                                      model.far)
    assert 0 < dr.count(hits)[0] < len(batch)
    assert evaluated == SAMPLES * dr.count(hits)[0], "every interval of a ray that hits the box, none of the others"
    again, _ = march.march(model, batch)
    for name in OUTPUTS:
        np.testing.assert_array_equal(getattr(again, name).numpy(), getattr(packed, name).numpy(), err_msg=name)


def test_missed_and_empty_rays_are_white_with_zero_depth():
    batch = rays_at_sphere(spread=2.0)
    packed, _ = march.march(sphere_model(field=SolidSphere(density=0.0)), batch)
    np.testing.assert_array_equal(packed.colour.numpy(), 1.0)
    for name in ("opacity", "distance", "median_distance", "z_depth"):
        np.testing.assert_array_equal(getattr(packed, name).numpy(), 0.0, err_msg=name)


def test_packed_rendering_skips_the_grids_empty_cells_like_the_dense_path():
    batch = rays_at_sphere(spread=2.0)
    model = sphere_model("sampling.grid_resolution=16", "sampling.render_threshold=0",
                         field=SolidSphere(density=8.0, fog=1.5))
    model.grid.update(model.density, None)
    assert 0.2 < model.grid.occupied_fraction() < 0.8
    packed, evaluated = march.march(model, batch)
    full = dense(model, batch)
    assert_close(packed, full.final, atol=2e-6)
    assert evaluated == full.coarse_samples
    model.grid.load_state(np.zeros(model.grid.cell_count, np.float32))  # every cell empty
    empty, evaluated = march.march(model, batch)
    assert evaluated == 0
    np.testing.assert_array_equal(empty.colour.numpy(), 1.0)
    np.testing.assert_array_equal(empty.z_depth.numpy(), 0.0)


def test_the_interval_pass_packs_every_ray_s_kept_intervals_in_order():
    """The pass loops over each ray's intervals; against the grid queried at all R x S midpoints
    at once and packed in numpy: the same sample numbers, counts and offsets."""
    batch = rays_at_sphere(spread=2.0)
    model = sphere_model("sampling.grid_resolution=16", field=SolidSphere(density=8.0, fog=1.5))
    model.grid.update(model.density, None)
    with dr.suspend_grad():
        marching = march._PackedMarch(model, batch)
    ray_count = dr.width(marching.t_start)
    ray, sample = sampling.sample_indices(ray_count, SAMPLES)
    near, midpoint, delta = marching._interval(ray, sample)
    keep = (delta > 0) & model.grid.query(backend.as_columns(marching._points(ray, midpoint)))
    keep = keep.numpy().reshape(ray_count, SAMPLES)
    counts = keep.sum(axis=1)
    assert 0 < counts.sum() < keep.size / 2 and (counts == 0).any() and (counts == SAMPLES).sum() < ray_count
    np.testing.assert_array_equal(marching.kept_count.numpy(), counts)
    np.testing.assert_array_equal(marching.offset.numpy(), np.concatenate([[0], np.cumsum(counts)[:-1]]))
    np.testing.assert_array_equal(marching.kept_samples.numpy(), np.nonzero(keep)[1])


def stopped_against_full(field, threshold: float = 1e-4):
    """Render with the threshold and without; check the bounds the threshold promises, and
    return (sum per ray of the full evaluation's weights below the threshold, samples with,
    samples without).

    A ray stops once its transmittance is below e (what it leaves out weighs less than e) and
    a sample of weight below e is not coloured, so per ray |C - C_full| <= e + the sum of the
    full evaluation's weights below e (colours in [0, 1]); opacity and depth move by about e.
    """
    batch = rays_at_sphere()
    model = sphere_model("sampling.render_threshold=0", field=field)
    full, full_count = march.march(model, batch)
    weights = dense(model, batch).final.weights.numpy()
    uncoloured = np.where(weights < 1.01 * threshold, weights, 0.0).sum(axis=1)
    stopped, stopped_count = march.march(sphere_model(f"sampling.render_threshold={threshold}", field=field), batch)
    colour_error = np.abs(stopped.colour.numpy() - full.colour.numpy()).max(axis=0)
    assert np.all(colour_error <= threshold + uncoloured + 1e-6), (colour_error - uncoloured).max()
    for name in ("opacity", "distance", "median_distance", "z_depth"):
        np.testing.assert_allclose(getattr(stopped, name).numpy(), getattr(full, name).numpy(), atol=2e-4, err_msg=name)
    return uncoloured, stopped_count, full_count


def test_a_segment_split_into_groups_of_rays_renders_the_same(monkeypatch):
    # The field's batch is bounded by splitting a segment's live rays into groups.
    batch = rays_at_sphere(spread=2.0)
    model = sphere_model("sampling.grid_resolution=16", field=SolidSphere(density=8.0, fog=1.5))
    model.grid.update(model.density, None)
    whole, whole_count = march.march(model, batch)
    monkeypatch.setattr(memory, "packed_segment_samples", lambda config: 100)
    grouped, grouped_count = march.march(model, batch)
    assert_close(grouped, whole, atol=1e-6)
    assert grouped_count == whole_count


def test_packed_early_termination_stops_opaque_rays_within_the_threshold():
    _, stopped_count, full_count = stopped_against_full(SolidSphere())
    assert stopped_count < 0.85 * full_count, (stopped_count, full_count)


def test_samples_below_the_threshold_go_uncoloured_within_the_bound():
    # In the fog behind the solid core many samples weigh less than the threshold: their
    # colours are left out, and the colour bound is looser than the termination's alone.
    uncoloured, _, _ = stopped_against_full(SolidSphere(density=30.0, fog=1.5))
    assert uncoloured.max() > 5e-4, uncoloured.max()


def test_a_coarse_and_fine_model_renders_with_the_dense_path():
    batch = rays_at_sphere(count=64)
    model = sphere_model("sampling.samples_fine=16")
    model.fine = SolidSphere(density=30.0)
    rendered, full = model.render(batch), dense(model, batch)
    assert rendered.fine is not None and rendered.fine_samples == full.fine_samples
    assert_close(rendered.final, full.final, atol=0.0)


@pytest.fixture(scope="module")
def hash_run(sphere_dataset, tmp_path_factory):
    """A small hash-grid SingleNeRF with an occupancy grid, trained briefly on the 24x16 sphere."""
    from mi_nerf.training import loop

    settings = config.resolve("fast", None, ["optimisation.iterations=60", "sampling.rays_per_step=256",
                                             "sampling.samples_coarse=32", "sampling.grid_warmup=20",
                                             "sampling.grid_update_every=16",
                                             "field.levels=4", "field.table_size_log2=12", "logging.validate_every=0",
                                             "logging.checkpoint_every=60"])
    folder = tmp_path_factory.mktemp("march") / "run"
    loop.train_in_folder(sphere_dataset, folder, settings, progress=False)
    return folder


def test_a_trained_field_renders_packed_as_it_does_dense(hash_run):
    model, stored, dataset = checkpoint.load_trained_model(hash_run)
    assert model.grid is not None and model.grid.occupied_fraction() < 1.0
    split = splits.load_split(dataset, "test", with_depth=False)
    table = RayTable(split)
    model.config = config.replace(stored, sampling={"render_threshold": 0.0, "termination_threshold": 0.0})
    rendered = {packed: images.render_view(model, table, 0, split.intrinsics, 100, packed=packed)
              for packed in (True, False)}
    for name in ("colour", "opacity", "z_depth", "distance"):
        np.testing.assert_allclose(getattr(rendered[True], name), getattr(rendered[False], name), atol=2e-5, err_msg=name)
    assert rendered[True].samples_per_ray == pytest.approx(rendered[False].samples_per_ray)


@pytest.mark.slow
def test_the_render_benchmark_compares_both_paths(hash_run):
    """scripts/bench/render_speed.py end to end: one JSON record per (path, threshold, chunk), the
    packed full evaluation matching the dense one and early termination within its bound."""
    completed = run_script("bench/render_speed.py", hash_run, "--views", "1", "--repeats", "1", "--thresholds", "0,1e-3",
                           "--chunks", "128", "--threads", "1", timeout=300)
    results = json.loads(completed.stdout.strip().splitlines()[-1])
    assert [(result["path"], result["threshold"]) for result in results] == [
        ("packed", 0.0), ("packed", 1e-3), ("dense", 0.0), ("dense", 1e-3)]
    assert all(result["seconds_per_view"] > 0 and result["peak_memory_gb"] > 0 for result in results)
    assert results[2]["colour_difference"] < 2e-5 and results[2]["depth_difference"] < 1e-4
    assert results[1]["colour_difference"] < 0.02 and results[1]["samples_per_ray"] <= results[0]["samples_per_ray"]


def test_the_step_benchmark_times_a_trained_run_from_its_checkpoint(hash_run):
    """scripts/bench/step_speed.py --resume: the trained run's own steps from its checkpoint,
    culled by its grid, with --set applied over its config."""
    completed = run_script("bench/step_speed.py", "--resume", str(hash_run), "--steps", "3", "--threads", "1",
                           "--set", "sampling.rays_per_step=64", timeout=300)
    result = json.loads(completed.stdout.strip().splitlines()[-1])
    assert result["run"] == str(hash_run) and result["preset"] is None and result["rays_per_step"] == 64
    assert result["step_ms"] > 0 and 0 < result["samples_per_step"] < 0.5 * 64 * 32, "the grid culls"


def test_eval_renders_with_the_threshold_it_is_given(hash_run, tmp_path):
    from mi_nerf import cli

    for threshold in ("0", "0.01"):
        assert cli.main(["eval", str(hash_run), "--out", str(tmp_path / threshold), "--render-threshold", threshold,
                         "--views", "1"]) == 0
    scores = {threshold: json.loads((tmp_path / threshold / "metrics.json").read_text())["mean"]
              for threshold in ("0", "0.01")}
    assert scores["0"]["psnr"] != scores["0.01"]["psnr"], "the threshold reached the renderer"
    assert abs(scores["0"]["psnr"] - scores["0.01"]["psnr"]) < 1.0


def test_a_batch_whose_rays_all_miss_the_box_evaluates_nothing():
    """The pass over the intervals runs only on rays that cross the box: with none, no sample."""
    batch = rays_at_sphere(count=50)
    away = dataclasses.replace(batch, directions=-batch.directions)  # from z = -3 towards -z
    packed, evaluated = march.march(sphere_model(field=SolidSphere()), away)
    assert evaluated == 0
    np.testing.assert_array_equal(packed.colour.numpy(), 1.0)
    for name in ("opacity", "distance", "median_distance", "z_depth"):
        np.testing.assert_array_equal(getattr(packed, name).numpy(), 0.0, err_msg=name)
