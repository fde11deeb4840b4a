"""Cameras: the Blender <-> Mitsuba conversion and pixel-centre rays."""

import math

import numpy as np
import pytest

from mi_nerf import backend
from mi_nerf.data import cameras


def random_pose(rng):
    eye = rng.normal(size=3)
    eye = 4.0 * eye / np.linalg.norm(eye)
    target = rng.uniform(-0.3, 0.3, 3)
    return cameras.look_at(eye, target, [0.0, 0.0, 1.0])


def project(directions_world, camera_to_world, intrinsics):
    """Pixel coordinates (x right, y down, in pixels) of world directions seen from the camera."""
    local = directions_world @ camera_to_world[:3, :3]
    x = intrinsics.fx * local[..., 0] / -local[..., 2] + intrinsics.cx
    y = -intrinsics.fy * local[..., 1] / -local[..., 2] + intrinsics.cy
    return np.stack([x, y], axis=-1)


def test_mitsuba_sensor_rays_match_pinhole_pixel_centres():
    mi = backend.mitsuba()
    rng = np.random.default_rng(7)
    intrinsics = cameras.Intrinsics.from_fov_x(37, 23, math.radians(50.0))  # non-square, odd sizes
    columns, rows = np.meshgrid(np.arange(intrinsics.width), np.arange(intrinsics.height))
    film_position = mi.Point2f(((columns + 0.5) / intrinsics.width).ravel().astype(np.float32),
                               ((rows + 0.5) / intrinsics.height).ravel().astype(np.float32))
    worst = 0.0
    for _ in range(8):
        pose = random_pose(rng)
        sensor = mi.load_dict(cameras.mitsuba_sensor(pose, intrinsics))
        ray, _ = sensor.sample_ray(0.0, 0.5, film_position, mi.Point2f(0.5, 0.5))
        mitsuba_directions = np.array(ray.d, dtype=np.float64).T
        mitsuba_origins = np.array(ray.o, dtype=np.float64).T
        origins, directions, _ = cameras.pixel_rays(pose, intrinsics)
        pixels = project(mitsuba_directions, pose, intrinsics)
        expected = np.stack([columns + 0.5, rows + 0.5], axis=-1).reshape(-1, 2)
        worst = max(worst, np.abs(pixels - expected).max())
        # Mitsuba starts rays on the near plane: its origins lie on our rays.
        offsets = mitsuba_origins - origins.reshape(-1, 3)
        along = np.sum(offsets * directions.reshape(-1, 3), axis=-1, keepdims=True)
        assert np.abs(offsets - along * directions.reshape(-1, 3)).max() < 1e-4
        assert np.abs(project(directions.reshape(-1, 3), pose, intrinsics) - expected).max() < 1e-9
    assert worst < 1e-3


def test_mitsuba_matrix_round_trip_and_half_turn():
    rng = np.random.default_rng(3)
    for _ in range(5):
        pose = random_pose(rng)
        mitsuba_matrix = cameras.to_mitsuba_matrix(pose)
        np.testing.assert_allclose(cameras.from_mitsuba_matrix(mitsuba_matrix), pose, atol=1e-12)
        # Mitsuba looks down its +Z, Blender down -Z: the same world direction.
        np.testing.assert_allclose(mitsuba_matrix[:3, 2], -pose[:3, 2], atol=1e-12)


def test_look_at_points_the_camera_at_the_target():
    pose = cameras.look_at([0.0, -4.0, 1.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.0])
    np.testing.assert_allclose(-pose[:3, 2], [0.0, 1.0, 0.0], atol=1e-12)  # forward
    np.testing.assert_allclose(pose[:3, 1], [0.0, 0.0, 1.0], atol=1e-12)  # up
    np.testing.assert_allclose(pose[:3, 0], [1.0, 0.0, 0.0], atol=1e-12)  # right
    straight_down = cameras.look_at([0.0, 0.0, 4.0], [0.0, 0.0, 0.0], [0.0, 0.0, 1.0])
    assert cameras.rigidity_error(straight_down) < 1e-12


def test_pixel_rays_are_unit_and_z_scale_is_cosine():
    intrinsics = cameras.Intrinsics(20, 10, 15.0, 15.0, 10.0, 5.0)
    origins, directions, z_scale = cameras.pixel_rays(np.eye(4), intrinsics)
    np.testing.assert_allclose(np.linalg.norm(directions, axis=-1), 1.0, atol=1e-12)
    np.testing.assert_allclose(z_scale, -directions[..., 2], atol=1e-12)
    assert np.all(origins == 0.0)
    # The pixel right of the centre on the centre row: direction (0.5 / 15, -0.5 / 15, -1).
    expected = np.array([0.5, -0.5, -15.0]) / np.linalg.norm([0.5, -0.5, -15.0])
    np.testing.assert_allclose(directions[5, 10], expected, atol=1e-12)


def test_orthonormalize_removes_scale_and_rigidity_error_detects_it():
    pose = cameras.look_at([1.0, 2.0, 3.0], [0.0, 0.0, 0.0], [0.0, 0.0, 1.0])
    scaled = pose.copy()
    scaled[:3, :3] *= 1.5
    assert cameras.rigidity_error(scaled) > 0.1
    np.testing.assert_allclose(cameras.orthonormalize(scaled), pose, atol=1e-12)


@pytest.mark.parametrize("up_axis", ["z", "y"])
def test_camera_poses_lie_on_the_upper_hemisphere_and_look_at_the_centre(up_axis):
    centre = np.array([0.1, -0.2, 0.3])
    up = cameras.UP_AXES[up_axis]
    poses = cameras.hemisphere_poses(200, centre, 4.0, up_axis, np.random.default_rng(0))
    orbit = cameras.orbit_poses(12, centre, 4.0, up_axis)
    for matrices in (poses, orbit):
        offsets = matrices[:, :3, 3] - centre
        np.testing.assert_allclose(np.linalg.norm(offsets, axis=-1), 4.0, atol=1e-9)
        assert np.all(offsets @ up > 0.0)
        forward = -matrices[:, :3, 2]
        np.testing.assert_allclose(np.sum(forward * -offsets / 4.0, axis=-1), 1.0, atol=1e-9)
    # Uniform by area: the height along `up` is uniform, so its mean is near the midpoint.
    heights = (poses[:, :3, 3] - centre) @ up / 4.0
    assert abs(heights.mean() - 0.5 * (1 + math.sin(math.radians(5)))) < 0.06
    np.testing.assert_allclose((orbit[:, :3, 3] - centre) @ up / 4.0, 0.5, atol=1e-9)


def test_the_ray_table_computes_the_pinhole_rays_of_any_pixel():
    # The table stores no rays: those of a batch are computed on demand and must equal
    # cameras.pixel_rays on every view, on a non-square image with an off-centre principal point.
    from mi_nerf.data.rays import RayTable
    from mi_nerf.data.splits import Split

    generator = np.random.default_rng(3)
    intrinsics = cameras.Intrinsics(24, 16, 30.0, 31.0, 11.5, 8.5)
    matrices = np.stack([cameras.look_at(generator.normal(size=3) * 4, [0, 0, 0], [0, 0, 1]) for _ in range(3)])
    images = generator.random((3, 16, 24, 4)).astype(np.float32)
    table = RayTable(Split("test", images, matrices, intrinsics, ["a", "b", "c"]))
    assert len(table) == 3 * 16 * 24
    indices = generator.integers(0, len(table), 200)
    origins, directions, z_scale = table.rays(indices)
    expected = [cameras.pixel_rays(matrix, intrinsics) for matrix in matrices]
    view, pixel = np.divmod(indices, 16 * 24)
    row, column = np.divmod(pixel, 24)
    for got, position in ((origins, 0), (directions, 1)):
        reference = np.stack([expected[v][position][r, c] for v, r, c in zip(view, row, column)])
        np.testing.assert_allclose(got, reference, atol=2e-6)
    np.testing.assert_allclose(z_scale, [expected[v][2][r, c] for v, r, c in zip(view, row, column)], atol=1e-6)
    target, alpha = table.targets(indices)
    rgba = images.reshape(-1, 4)[indices]
    np.testing.assert_allclose(target, rgba[:, :3] * rgba[:, 3:] + 1 - rgba[:, 3:], atol=1e-6)
    np.testing.assert_array_equal(alpha, rgba[:, 3])
    pixel = images[2, 5, 7]
    np.testing.assert_allclose(table.target_image(2, intrinsics)[5, 7], pixel[:3] * pixel[3] + 1 - pixel[3], atol=1e-6)
