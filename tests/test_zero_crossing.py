"""Surface depth: the first zero crossing of a signed distance along rays, against the
hand-computed example, the analytic sphere, degenerate rays and a model's rendered views."""

import drjit as dr
import numpy as np
import pytest

from analytic_fields import rays_at_sphere, sphere_model
from mi_nerf.backend import Array3f, Float
from mi_nerf.data.rays import RayTable
from mi_nerf.data.splits import Split
from mi_nerf.data import cameras
from mi_nerf.errors import UserError
from mi_nerf.rendering import images, zero_crossing
from test_sdf import AnalyticSphereSDF, sphere_sdf


def unit_sphere(points):
    """f = |x| - 1 at Array3f points."""
    return dr.norm(points) - 1.0


def vectors(rows):
    return Array3f(*(Float(np.ascontiguousarray(column, dtype=np.float32)) for column in np.asarray(rows).T))


def search(origins, directions, t_start, t_end, samples=64, first_segment=8, budget=4096, sdf=unit_sphere):
    count = len(origins)
    distance, hit = zero_crossing.first_zero_crossing(
        sdf, vectors(origins), vectors(directions), Float(np.broadcast_to(t_start, count).astype(np.float32)),
        Float(np.broadcast_to(t_end, count).astype(np.float32)), samples, first_segment, budget)
    return distance.numpy(), hit.numpy()


def test_the_docstrings_example_crosses_at_an_edge():
    distance, hit = search([[0, 0, -3]], [[0, 0, 1]], 1.0, 5.0, samples=4, first_segment=2)
    assert hit.tolist() == [True] and distance[0] == pytest.approx(2.0, abs=1e-6)


def sphere_rays(count, seed=0):
    """Rays from distance 3 around the unit sphere towards points in [-0.9, 0.9]^3; their exact
    first hits (NaN where they miss)."""
    generator = np.random.default_rng(seed)
    origins = generator.normal(size=(count, 3))
    origins *= 3.0 / np.linalg.norm(origins, axis=1, keepdims=True)
    directions = generator.uniform(-0.9, 0.9, (count, 3)) - origins
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    b = np.sum(origins * directions, axis=1)
    discriminant = b * b - (np.sum(origins**2, axis=1) - 1.0)
    return origins, directions, np.where(discriminant > 0, -b - np.sqrt(np.maximum(discriminant, 0.0)), np.nan)


@pytest.mark.parametrize("first_segment", [1, 8, 200])
def test_the_spheres_depth_is_exact_and_its_misses_have_no_hit(first_segment):
    origins, directions, exact = sphere_rays(2000)
    # A grazing ray whose chord is shorter than the spacing of 4 / 64 may be missed; keep them out.
    chord = 2.0 * np.sqrt(np.maximum(1.0 - (np.sum(origins**2, 1) - (np.sum(origins * directions, 1)) ** 2), 0.0))
    clear = np.isnan(exact) | (chord > 0.2)
    distance, hit = search(origins, directions, 1.0, 5.0, first_segment=first_segment, budget=3000)
    assert np.array_equal(hit[clear], ~np.isnan(exact[clear]))
    assert (hit & clear).sum() > 1000 and (~hit & clear).sum() > 100
    np.testing.assert_allclose(distance[hit & clear], exact[hit & clear], atol=1e-4)
    assert np.all(distance[~hit] == 0.0)


def test_a_ray_that_enters_the_solid_at_the_box_hits_at_its_entry():
    # f < 0 everywhere along the segment [0.5, 1.5] of a ray from the origin: inside the sphere.
    distance, hit = search([[0, 0, 0], [0, 0, -3]], [[1, 0, 0], [0, 0, 1]], 0.5, 1.5, samples=8)
    assert hit.tolist() == [True, False]
    assert distance[0] == pytest.approx(0.5) and distance[1] == 0.0


def test_rays_that_miss_the_box_or_meet_nan_get_no_hit():
    distance, hit = search([[0, 0, -3]] * 2, [[0, 0, 1]] * 2, np.array([2.0, 1.0]), np.array([2.0, 5.0]),
                           sdf=lambda points: dr.select(points.z > -1.5, dr.nan, unit_sphere(points)))
    assert not hit.any() and np.all(distance == 0.0)


def test_a_shell_thinner_than_the_spacing_can_be_missed_and_is_found_with_more_samples():
    def shell(points):  # solid only for 0.98 < |x| < 1
        radius = dr.norm(points)
        return dr.maximum(radius - 1.0, 0.98 - radius)

    origins, directions = [[0, 0, -3]], [[0, 0, 1]]
    # 16 edges over [1.1, 5] step over the shell at t in [2, 2.02]; 400 put one inside it.
    coarse, coarse_hit = search(origins, directions, 1.1, 5.0, samples=16, sdf=shell)
    fine, fine_hit = search(origins, directions, 1.1, 5.0, samples=400, sdf=shell)
    assert not coarse_hit[0] and fine_hit[0]
    assert fine[0] == pytest.approx(2.0, abs=1e-4)


def surface_model():
    model = sphere_model("sampling.samples_coarse=64", field=AnalyticSphereSDF())
    model.coarse.sdf_at = sphere_sdf
    return model


def test_a_models_surface_depth_is_the_spheres_z_depth():
    rays = rays_at_sphere(300, spread=0.7)
    model = surface_model()
    assert model.has_surface
    distance = model.surface_distance(rays).numpy()
    directions = np.stack([component.numpy() for component in rays.directions])
    discriminant = 9.0 * directions[2] ** 2 - 8.75  # the camera at (0, 0, -3), radius 0.5
    hits = discriminant > 0.05
    np.testing.assert_allclose(distance[hits], 3.0 * directions[2][hits] - np.sqrt(discriminant[hits]), atol=1e-4)
    assert np.all(distance[discriminant < -0.05] == 0.0)


def test_a_views_surface_depth_is_the_default_of_a_surface_model_and_refused_for_a_density_one():
    intrinsics = cameras.Intrinsics(12, 12, 10.0, 10.0, 6.5, 6.5)
    camera_to_world = np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 3], [0, 0, 0, 1]], np.float64)  # looks along -z
    view = Split("view", np.zeros((1, 12, 12, 4), np.float32), camera_to_world[None], intrinsics, ["view"])
    table = RayTable(view)
    model = surface_model()
    assert images.default_estimator(model) == "surface"
    default = images.render_view(model, table, 0, intrinsics, 64)
    surface = images.render_view(model, table, 0, intrinsics, 64, depth="surface")
    np.testing.assert_array_equal(default.z_depth, surface.z_depth)
    centre = surface.z_depth[6, 6]  # the pixel centre (6.5, 6.5) is on the optical axis
    assert centre == pytest.approx(2.5, abs=1e-4)
    density = sphere_model()
    assert images.default_estimator(density) == "expected" and not density.has_surface
    with pytest.raises(UserError, match="surface depth needs an 'sdf' run"):
        images.render_view(density, table, 0, intrinsics, 64, depth="surface")
