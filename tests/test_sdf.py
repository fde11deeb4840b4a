"""The surface field: NeuS's logistic alphas on an analytic sphere SDF, the finite
differences, the eikonal term, the geometric initialisation, the config checks and a tiny
training run."""

import dataclasses

import drjit as dr
import numpy as np
import pytest

from analytic_fields import rays_at_sphere, sphere_model
from support import TINY_SURFACE
from mi_nerf import config, losses
from mi_nerf.backend import TensorXf
from mi_nerf.config import SDFFieldConfig
from mi_nerf.errors import UserError
from mi_nerf.fields import sdf_field
from mi_nerf.fields.base_field import INTERVAL_OPACITY
from mi_nerf.rendering import compositing, march, sampling

RADIUS = 0.5
SMALL = SDFFieldConfig(levels=4, table_size_log2=10, base_resolution=4, finest_resolution=32, hidden_width=64,
                       geometry_features=7, colour_width=16, direction_frequencies=2)


def sphere_sdf(points):
    """f = |x| - 0.5, TensorXf (N,) at (3, N) points."""
    return dr.sqrt(dr.sum(dr.square(points), axis=0)) - RADIUS


def random_points(count, low=0.2, seed=0):
    """(3, count) float32 points of the box [-1, 1]^3 at least ``low`` from the origin."""
    generator = np.random.default_rng(seed)
    points = generator.uniform(-1, 1, (3, 4 * count))
    points = points[:, np.linalg.norm(points, axis=0) > low][:, :count]
    return points.astype(np.float32)


class AnalyticSphereSDF:
    """An SDF 'field' of the sphere of radius 0.5 that hands NeuS alphas of sharpness s."""

    hands = INTERVAL_OPACITY

    def __init__(self, sharpness=400.0):
        self.sharpness = sharpness

    def evaluate_intervals(self, points, directions, lengths, step):
        sdf, gradient, laplacian = sdf_field.numerical_gradient(sphere_sdf, points, 1e-3)
        normals = gradient / dr.reshape(TensorXf, dr.sqrt(dr.sum(dr.square(gradient), axis=0)), (1, points.shape[1]))
        cosine = dr.sum(normals * directions, axis=0)
        alpha = sdf_field.logistic_alphas(sdf, cosine, lengths, self.sharpness)
        return sdf_field.SurfaceSamples(alpha, 0.5 + 0.4 * normals, gradient, laplacian)


def test_logistic_alphas_give_the_spheres_transmittance_along_a_ray():
    # A ray from z = -3 through the centre: f(t) = 2.5 - t for t < 3, cos = -1, 400 intervals
    # of 0.005 over [1.5, 3.5], s = 400 (the logistic's width 1 / s = 0.0025).
    edges = np.linspace(1.5, 3.5, 401, dtype=np.float32)
    midpoints = 0.5 * (edges[1:] + edges[:-1])
    sdf = TensorXf(np.abs(midpoints - 3.0) - RADIUS)
    cosine = TensorXf(np.where(midpoints < 3.0, -1.0, 1.0).astype(np.float32))
    alpha = sdf_field.logistic_alphas(sdf, cosine, TensorXf(np.diff(edges)), 400.0)
    thickness = compositing.thickness_from_opacity(alpha)
    rendered = compositing.composite_thickness(thickness, TensorXf(np.ones((3, 400), np.float32)),
                                               TensorXf(edges[None, :]))
    transmittance = compositing.transmittance_of_thickness(dr.reshape(TensorXf, thickness, (1, 400))).numpy()[0]
    weights = rendered.weights.numpy()[0]
    assert transmittance[midpoints < 2.48].min() > 0.99
    assert transmittance[midpoints > 2.52].max() < 0.01
    assert abs(midpoints[np.argmax(weights)] - 2.5) <= 0.005
    assert rendered.opacity.numpy()[0] == pytest.approx(1.0, abs=1e-3)
    assert rendered.distance.numpy()[0] == pytest.approx(2.5, abs=0.005)  # NeuS is unbiased


def test_the_model_renders_an_analytic_sdf_as_the_sphere():
    rays = rays_at_sphere(200, spread=0.6)
    model = sphere_model("sampling.samples_coarse=256", field=AnalyticSphereSDF())
    rendered = model(rays).coarse
    directions = np.stack([component.numpy() for component in rays.directions])
    # The camera at (0, 0, -3): |o + t d| = 0.5 at t = 3 d_z - sqrt(9 d_z^2 - 8.75).
    discriminant = 9.0 * directions[2] ** 2 - 8.75
    hits = discriminant > 0.05
    expected = 3.0 * directions[2] - np.sqrt(np.maximum(discriminant, 0.0))
    opacity, distance = rendered.opacity.numpy(), rendered.distance.numpy()
    assert hits.sum() > 50 and (~hits).sum() > 20
    np.testing.assert_allclose(opacity[hits], 1.0, atol=1e-3)
    np.testing.assert_allclose(distance[hits], expected[hits], atol=0.01)
    # A missing ray keeps NeuS's floor alpha = 1e-5 / (1 + 1e-5) per interval, 256 of them.
    assert opacity[discriminant < -0.05].max() < 256 * 1.01e-5
    assert model.render(rays).coarse.opacity.numpy() == pytest.approx(opacity)  # the dense path


def test_compositing_from_thickness_is_the_density_compositing():
    sigma, delta = TensorXf(np.array([[1.0, 2.0]], np.float32)), TensorXf(np.array([[0.5, 0.5]], np.float32))
    thickness = compositing.optical_thickness(sigma, delta)
    np.testing.assert_allclose(compositing.weights_of_thickness(thickness).numpy(), [[0.393469, 0.383400]], atol=1e-6)
    from_alphas = compositing.thickness_from_opacity(compositing.alphas(sigma, delta))
    np.testing.assert_allclose(from_alphas.numpy(), thickness.numpy(), atol=1e-6)
    opaque = compositing.thickness_from_opacity(TensorXf(np.array([1.0, 1.5, -0.5], np.float32))).numpy()
    largest = -np.log(np.float32(1.0) - np.float32(compositing.MAX_INTERVAL_OPACITY))  # 13.80 in float32
    np.testing.assert_allclose(opaque, [largest, largest, 0.0], rtol=1e-5)


def test_central_differences_match_the_analytic_gradient_and_laplacian():
    points = random_points(500, low=0.0, seed=1)

    def function(p):  # f = sin(x) y^2 + z^3 / 3 + x^2 - z^2
        return dr.sin(p[0]) * dr.square(p[1]) + p[2] * p[2] * p[2] / 3.0 + dr.square(p[0]) - dr.square(p[2])

    x, y, z = points.astype(np.float64)
    gradient = np.stack([np.cos(x) * y**2 + 2 * x, 2 * np.sin(x) * y, z**2 - 2 * z])
    laplacian = -np.sin(x) * y**2 + 2 * np.sin(x) + 2 * z + 2 - 2
    values, numerical, numerical_laplacian = sdf_field.numerical_gradient(function, TensorXf(points), 0.01)
    np.testing.assert_allclose(values.numpy(), np.sin(x) * y**2 + z**3 / 3 + x**2 - z**2, atol=1e-6)
    np.testing.assert_allclose(numerical.numpy(), gradient, atol=2e-4)
    _, _, coarse_laplacian = sdf_field.numerical_gradient(function, TensorXf(points), 0.05)
    np.testing.assert_allclose(coarse_laplacian.numpy(), laplacian, atol=2e-3)
    assert np.abs(numerical_laplacian.numpy() - laplacian).max() < 0.05  # float32 rounding / h^2


def test_the_eikonal_term_is_zero_on_an_exact_sdf_and_positive_on_a_scaled_one():
    points = TensorXf(random_points(500))
    _, gradient, _ = sdf_field.numerical_gradient(sphere_sdf, points, 0.01)
    assert dr.mean(losses.eikonal_residuals(gradient)).numpy() < 1e-6
    _, doubled, _ = sdf_field.numerical_gradient(lambda p: 2.0 * sphere_sdf(p), points, 0.01)
    assert dr.mean(losses.eikonal_residuals(doubled)).numpy() == pytest.approx(1.0, abs=1e-3)
    np.testing.assert_allclose(losses.eikonal_residuals(TensorXf(np.array([[0, 0.6], [0, 0.8], [2, 0]], np.float32))).numpy(),
                               [1.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(losses.curvature_residuals(TensorXf(np.array([-2.0, 0.5], np.float32))).numpy(), [2.0, 0.5])


@pytest.mark.parametrize("seed", [0, 3])
def test_the_geometric_initialisation_is_the_sphere(seed):
    field = sdf_field.SDFField(SMALL, seed)
    points = random_points(2000, low=0.0, seed=seed)
    sdf = field.sdf_at(TensorXf(points)).numpy()
    expected = np.linalg.norm(points, axis=0) - SMALL.sphere_radius
    assert np.abs(sdf - expected).max() < 0.05
    away = np.linalg.norm(points, axis=0) > 0.6
    samples = field.evaluate_intervals(TensorXf(points[:, away]), TensorXf(points[:, away] / np.linalg.norm(points[:, away], axis=0)),
                                       TensorXf(np.full(away.sum(), 0.02, np.float32)))
    assert dr.mean(losses.eikonal_residuals(samples.gradient)).numpy() < 1e-3
    assert samples.alpha.numpy().max() < 1e-3  # outside, going outwards: transparent
    assert field.sharpness.numpy() == pytest.approx(np.exp(3.0), rel=1e-6)


def test_the_sdf_fields_parameters_round_trip():
    field = sdf_field.SDFField(SMALL, 0)
    arrays = field.to_numpy()
    arrays["sharpness"] = np.array([0.5], np.float32)
    other = sdf_field.SDFField(SMALL, 1)
    other.from_numpy(arrays)
    assert other.sharpness.numpy() == pytest.approx(np.exp(5.0), rel=1e-6)
    points = TensorXf(random_points(64))
    np.testing.assert_array_equal(other.sdf_at(points).numpy(), field.sdf_at(points).numpy())


@pytest.mark.parametrize("setting, key", [
    ("loss.eikonal_weight=-1", "loss.eikonal_weight"),
    ("loss.curvature_weight=-0.5", "loss.curvature_weight"),
    ("field.sphere_radius=1.5", "field.sphere_radius"),
    ("field.gradient_step=0", "field.gradient_step"),
    ("field.cos_anneal_steps=-1", "field.cos_anneal_steps"),
    ("field.initial_sharpness=nan", "field.initial_sharpness"),
    ("field.initial_levels=9", "field.initial_levels"),  # the surface preset has 8 levels
    ("field.initial_levels=-1", "field.initial_levels"),
    ("field.level_every=0", "field.level_every"),
])
def test_bad_surface_values_are_one_line_config_errors(setting, key):
    with pytest.raises(UserError, match=key) as error:
        config.resolve("surface", None, [setting])
    assert "\n" not in str(error.value)


def test_surface_keys_do_not_apply_to_other_fields():
    with pytest.raises(UserError, match="does not apply to the 'hash' field"):
        config.resolve("fast", None, ["field.sphere_radius=0.4"])
    resolved = config.resolve("fast", None, ["field.kind=sdf", "field.sphere_radius=0.4"])
    assert resolved.field.kind == "sdf" and resolved.field.sphere_radius == 0.4


def test_the_cos_annealing_ratio_grows_over_its_steps():
    field = sdf_field.SDFField(dataclasses.replace(SMALL, cos_anneal_steps=100), 0)
    assert [field.anneal_ratio(step) for step in (0, 50, 100, 400, None)] == [0.0, 0.5, 1.0, 1.0, 1.0]
    assert sdf_field.SDFField(dataclasses.replace(SMALL, cos_anneal_steps=0), 0).anneal_ratio(0) == 1.0
    cosine = TensorXf(np.array([-1.0, 0.0, 1.0], np.float32))
    np.testing.assert_allclose(sdf_field.cos_annealed(cosine, 0.0).numpy(), [-1.0, -0.5, 0.0])
    np.testing.assert_allclose(sdf_field.cos_annealed(cosine, 1.0).numpy(), [-1.0, 0.0, 0.0])


@pytest.mark.slow
def test_a_tiny_surface_run_trains_resumes_and_evaluates(sphere_dataset, tmp_path):
    import json

    from mi_nerf import cli

    whole, parts = tmp_path / "whole", tmp_path / "parts"
    assert cli.main(["train", str(sphere_dataset), "--out", str(whole), "--iters", "12", *TINY_SURFACE]) == 0
    assert cli.main(["train", str(sphere_dataset), "--out", str(parts), "--iters", "6", *TINY_SURFACE]) == 0
    assert cli.main(["train", str(sphere_dataset), "--out", str(parts), "--resume", "--iters", "12"]) == 0
    records = [json.loads(line) for line in (whole / "metrics.jsonl").read_text().splitlines()]
    resumed = [json.loads(line) for line in (parts / "metrics.jsonl").read_text().splitlines()]
    colour = [record["terms"]["colour"] for record in records]
    assert colour[-1] < 0.5 * colour[0], colour
    assert "eikonal" in records[-1]["terms"]
    assert [r["step"] for r in resumed] == [r["step"] for r in records]
    # The hash table's gradient is an atomic scatter-add: equal up to rounding.
    np.testing.assert_allclose([r["loss"] for r in resumed], [r["loss"] for r in records], rtol=2e-3)
    assert cli.main(["eval", str(whole), "--split", "test", "--views", "1"]) == 0
    metrics = json.loads((whole / "test" / "metrics.json").read_text())
    assert np.isfinite(metrics["mean"]["psnr"])


def analytic_surface_model(*overrides, sharpness=100.0):
    field = AnalyticSphereSDF(sharpness)
    field.sdf_at = sphere_sdf
    return sphere_model("sampling.render_threshold=0", *overrides, field=field)


@pytest.mark.parametrize("grid", [0, 16])
def test_an_sdf_field_renders_packed_as_it_does_dense(grid):
    batch = rays_at_sphere(spread=2.0)  # some rays miss the box, some the sphere
    model = analytic_surface_model(f"sampling.grid_resolution={grid}")
    if grid:
        model.grid.update(model.density, None)
        assert 0.05 < model.grid.occupied_fraction() < 0.9
    packed, evaluated = march.march(model, batch)
    with dr.suspend_grad():
        full = model(batch)
    for name in ("colour", "opacity", "distance", "median_distance", "z_depth"):
        np.testing.assert_allclose(getattr(packed, name).numpy(), getattr(full.final, name).numpy(), atol=2e-5,
                                   err_msg=name)
    # Without a grid the dense path evaluates the empty intervals of rays that miss the box too.
    _, _, hits = sampling.clip_to_box(batch.origins, batch.directions, model.box_min, model.box_max, model.near,
                                      model.far)
    assert evaluated == (full.coarse_samples if grid else 96 * dr.count(hits)[0])


@pytest.mark.parametrize("sharpness", [20.0, 400.0, 1e5])
def test_the_grid_of_an_sdf_keeps_every_cell_the_surface_crosses_however_sharp(sharpness):
    model = analytic_surface_model("sampling.grid_resolution=16", sharpness=sharpness)
    model.grid.update(model.density, np.random.default_rng(0))  # one random point in each cell
    centres = model.grid.cell_points(None).numpy()
    distance = np.abs(np.linalg.norm(centres, axis=0) - RADIUS)  # to the surface, box units = scene units here
    occupied = model.grid.occupied.numpy()
    half_diagonal = np.sqrt(3.0) / 16  # a cell is 2 / 16 wide
    assert occupied[distance < half_diagonal].all()
    if sharpness >= 400:
        far_outside = np.linalg.norm(centres, axis=0) - RADIUS > 6 * half_diagonal
        assert not occupied[far_outside].any()


def test_tetrahedral_differences_match_the_analytic_gradient():
    points = random_points(500, low=0.3)

    def function(p):  # f = sin(x) y^2 + z^3 / 3 + x^2 - z^2
        return dr.sin(p[0]) * dr.square(p[1]) + p[2] ** 3 / 3.0 + dr.square(p[0]) - dr.square(p[2])

    step = 1e-2
    gradient = sdf_field.tetrahedral_gradient(function(sdf_field.tetrahedron_points(TensorXf(points), step)), step)
    x, y, z = points
    exact = np.stack([np.cos(x) * y**2 + 2 * x, 2 * np.sin(x) * y, z**2 - 2 * z])
    # sum_k v_k (v_k^T H v_k) = 8 (H_yz, H_xz, H_xy), as v_x v_y v_z = 1 at every corner: the
    # scheme is first order, off by h (H_yz, H_xz, H_xy) = h (0, 0, 2 y cos x), plus O(h^2).
    bias = np.stack([np.zeros_like(x), np.zeros_like(x), 2 * y * np.cos(x)]) * step
    np.testing.assert_allclose(gradient.numpy(), exact + bias, atol=3 * step**2)
    assert np.abs(gradient.numpy() - exact).max() > 0.5 * step  # the bias is there


def test_the_tetrahedral_field_starts_as_the_sphere_and_its_gradient_is_the_central_one():
    central = sdf_field.SDFField(SMALL, 0)
    tetrahedral = sdf_field.SDFField(dataclasses.replace(SMALL, differences="tetrahedral"), 0)
    points = TensorXf(random_points(1000, low=0.6))
    directions = TensorXf(random_points(1000, low=0.6) / np.linalg.norm(random_points(1000, low=0.6), axis=0))
    lengths = TensorXf(np.full(1000, 0.02, np.float32))
    first, second = (field.evaluate_intervals(points, directions, lengths) for field in (central, tetrahedral))
    # First order: off by h (f_yz, f_xz, f_xy), h = 2 / 32 here, f_ij up to 1 / (2 |x|) for |x|.
    difference = np.abs(second.gradient.numpy() - first.gradient.numpy())
    assert np.median(difference) < 0.02 and difference.max() < 0.0625 / (2 * 0.6) + 0.03, difference.max()
    assert second.laplacian is None
    np.testing.assert_allclose(tetrahedral.sdf_at(points).numpy(), central.sdf_at(points).numpy())
    assert dr.mean(losses.eikonal_residuals(second.gradient)).numpy() < 1e-3


def test_the_curvature_term_needs_central_differences():
    with pytest.raises(UserError, match="curvature_weight = 0.1 needs the Laplacian of central differences"):
        config.resolve("surface", None, ["field.differences=tetrahedral", "loss.curvature_weight=0.1"])
    with pytest.raises(UserError, match="field.differences must be central or tetrahedral"):
        config.resolve("surface", None, ["field.differences=forward"])


def test_coarse_to_fine_levels_activate_on_schedule_and_masked_levels_stay_untrained():
    staged = dataclasses.replace(SMALL, initial_levels=2, level_every=10)
    field = sdf_field.SDFField(staged, 0)
    assert [field.active_levels(step) for step in (0, 9, 10, 25, 1000, None)] == [2, 2, 3, 4, 4, 4]
    assert field.gradient_step_at(0) == pytest.approx(2.0 / (SMALL.base_resolution * SMALL.per_level_scale))
    assert field.gradient_step_at(None) == pytest.approx(2.0 / SMALL.finest_resolution)
    # One gradient step at step 0: the columns of geometry.0 that read levels 2 and 3 get none.
    parameters = field.parameters()
    for value in parameters.values():
        dr.enable_grad(value)
    field.load_parameters(parameters)
    points = TensorXf(random_points(256, low=0.3))
    samples = field.evaluate_intervals(points, points * 0.0 + TensorXf([0.0, 0.0, 1.0], shape=(3, 1)),
                                       TensorXf(np.full(256, 0.05, np.float32)), step=0)
    dr.backward(dr.sum(samples.alpha) + dr.sum(samples.rgb))
    gradient = dr.grad(parameters["geometry.0.weight"]).numpy()
    grid_columns = gradient[:, 3:]  # after the 3 position columns: level-major features
    width = SMALL.features_per_level
    assert np.abs(grid_columns[:, :2 * width]).max() > 0
    np.testing.assert_array_equal(grid_columns[:, 2 * width:], 0.0)


@pytest.mark.slow
def test_an_sdf_run_resumes_bitwise_in_deterministic_mode_on_one_thread(sphere_dataset, tmp_path):
    # One thread: the hash table's gradient is a scatter-add whose order varies between threads.
    from support import run_cli

    previous = dr.thread_count()
    deterministic = [*TINY_SURFACE, "--set", "deterministic=true", "--set", "sampling.grid_resolution=8",
                     "--set", "sampling.grid_warmup=2", "--set", "sampling.grid_update_every=2", "--threads", "1"]
    try:
        whole, parts = tmp_path / "whole", tmp_path / "parts"
        assert run_cli(["train", sphere_dataset, "--out", whole, "--iters", "8", *deterministic]) == 0
        assert run_cli(["train", sphere_dataset, "--out", parts, "--iters", "4", *deterministic]) == 0
        assert run_cli(["train", sphere_dataset, "--out", parts, "--resume", "--iters", "8", "--threads", "1"]) == 0
    finally:
        dr.set_thread_count(previous)
    with np.load(whole / "checkpoint.npz") as first, np.load(parts / "checkpoint.npz") as second:
        assert sorted(first.files) == sorted(second.files)
        compared = [key for key in first.files if key != "trained_seconds"]
        assert any(key.startswith("parameter/") for key in compared) and any("grid" in key for key in compared)
        for key in compared:
            np.testing.assert_array_equal(first[key], second[key], err_msg=key)
