"""Ground-truth surface samples: on the surface, uniform by area, seen flags, surface.npz."""

import time

import numpy as np
import pytest
from scipy import stats

from mi_nerf import backend, cli
from mi_nerf.data import cameras, generate, surface
from mi_nerf.errors import UserError

WIDE = cameras.Intrinsics.from_fov_x(64, 64, generate.BLENDER_CAMERA_ANGLE_X)


def load(shapes: dict):
    mi = backend.mitsuba()
    return mi.load_dict({"type": "scene", **shapes})


def camera_at(eye):
    return cameras.look_at(eye, [0.0, 0.0, 0.0], [0.0, 1.0, 0.0])[None]


def test_sphere_points_lie_on_the_unit_sphere_with_normals_equal_to_the_points():
    points, normals = surface.sample_surface(generate.load_scene("sphere").scene, 20_000, np.random.default_rng(0))
    assert points.shape == normals.shape == (20_000, 3) and points.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(points, axis=1), 1.0, atol=1e-5)
    np.testing.assert_allclose(normals, points, atol=1e-5)


def test_sphere_points_are_uniform_by_area():
    """Archimedes: for points uniform on a sphere, z is uniform on [-1, 1]."""
    count = 20_000
    points, _ = surface.sample_surface(generate.load_scene("sphere").scene, count, np.random.default_rng(1))
    assert stats.kstest(points[:, 2], "uniform", args=(-1.0, 2.0)).pvalue > 0.01
    # The test can fail: points uniform in the polar angle crowd the poles and are rejected.
    polar = np.random.default_rng(1).uniform(0.0, np.pi, count)
    assert stats.kstest(np.cos(polar), "uniform", args=(-1.0, 2.0)).pvalue < 1e-6


def box_and_sphere():
    """A box of edges 4 x 2 x 1 (faces of area 2, 4 and 8, twice each: 28) and a sphere of
    radius 1 (4 pi) far from it."""
    mi = backend.mitsuba()
    return load({"box": {"type": "cube", "to_world": mi.ScalarTransform4f().scale([2.0, 1.0, 0.5])},
                 "ball": {"type": "sphere", "center": [10.0, 0.0, 0.0], "radius": 1.0}})


def area_categories(points: np.ndarray) -> np.ndarray:
    """Counts of points on the box's x, y and z faces (both signs) and on the ball."""
    on_ball = points[:, 0] > 5.0
    box = points[~on_ball] / np.array([2.0, 1.0, 0.5])
    face = np.argmax(np.abs(box), axis=1)
    return np.array([*np.bincount(face, minlength=3), on_ball.sum()])


EXPECTED_FRACTIONS = np.array([4.0, 8.0, 16.0, 4.0 * np.pi]) / (28.0 + 4.0 * np.pi)


def test_shapes_and_triangles_are_chosen_in_proportion_to_their_area():
    count = 20_000
    points, _ = surface.sample_surface(box_and_sphere(), count, np.random.default_rng(2))
    observed = area_categories(points)
    assert stats.chisquare(observed, EXPECTED_FRACTIONS * count).pvalue > 0.01
    # Equal shares per shape (not per area) are rejected by the same check.
    scene = box_and_sphere()
    mi = backend.mitsuba()
    equal = []
    for shape in scene.shapes():
        u, v = np.random.default_rng(3).random((2, count // 2), dtype=np.float32)
        equal.append(np.array(shape.sample_position(0.0, mi.Point2f(mi.Float(u), mi.Float(v))).p).T)
    assert stats.chisquare(area_categories(np.concatenate(equal)), EXPECTED_FRACTIONS * count).pvalue < 1e-6


@pytest.mark.slow
def test_two_loads_of_a_scene_give_the_same_samples():
    """Mitsuba lists the shapes of `blocks` in a different order from one load to the next."""
    first, second = (surface.sample_surface(generate.load_scene("blocks").scene, 2000, np.random.default_rng(8))
                     for _ in range(2))
    np.testing.assert_array_equal(first[0], second[0])
    np.testing.assert_array_equal(first[1], second[1])


def test_a_user_xml_scene_is_sampled_on_all_its_shapes():
    loaded = generate.load_scene("scenes/example_scene.xml")
    points, _ = surface.sample_surface(loaded.scene, 10_000, np.random.default_rng(4))
    on_ball = np.abs(np.linalg.norm(points - [-0.5, 0.0, 0.0], axis=1) - 0.5) < 1e-5
    # sphere pi 0.5^2 * 4 = pi, open cylinder 2 pi 0.2 * 1.1, cube of edge 0.7: 6 * 0.49
    expected = np.pi / (np.pi + 2 * np.pi * 0.2 * 1.1 + 6 * 0.49)
    assert abs(on_ball.mean() - expected) < 4 * np.sqrt(expected * (1 - expected) / 10_000)
    assert np.all(points >= loaded.bounding_box[0] - 1e-5) and np.all(points <= loaded.bounding_box[1] + 1e-5)


def test_an_instance_cannot_be_sampled_and_the_error_says_how_to_skip_it():
    scene = load({"group": {"type": "shapegroup", "s": {"type": "sphere"}},
                  "copy": {"type": "instance", "shapegroup": {"type": "ref", "id": "group"}}})
    with pytest.raises(UserError, match="'copy'.*--surface-points 0"):
        surface.sample_surface(scene, 10, np.random.default_rng(0))


def test_the_far_side_of_a_sphere_is_not_seen():
    """From (0, 0, 4) the unit sphere is seen where p . c > 1, i.e. z > 1/4."""
    scene = generate.load_scene("sphere").scene
    points, _ = surface.sample_surface(scene, 20_000, np.random.default_rng(5))
    seen = surface.seen_by_cameras(scene, points, camera_at([0.0, 0.0, 4.0]), WIDE)
    z = points[:, 2]
    assert np.all(seen[z > 0.25 + 1e-3]) and not np.any(seen[z < 0.25 - 1e-3])
    # Seen by at least one of two cameras: from (0, 0, -4) too, all but the band |z| <= 1/4.
    both = np.concatenate([camera_at([0.0, 0.0, 4.0]), camera_at([0.0, 0.0, -4.0])])
    seen = surface.seen_by_cameras(scene, points, both, WIDE)
    assert np.all(seen[np.abs(z) > 0.25 + 1e-3]) and not np.any(seen[np.abs(z) < 0.25 - 1e-3])


def test_points_outside_the_image_are_not_seen():
    """A 20 x 10 image with f = 100 sees |x / depth| < 0.1 and |y / depth| < 0.05."""
    scene = generate.load_scene("sphere").scene
    narrow = cameras.Intrinsics(20, 10, 100.0, 100.0, 10.0, 5.0)
    points, _ = surface.sample_surface(scene, 50_000, np.random.default_rng(6))
    seen = surface.seen_by_cameras(scene, points, camera_at([0.0, 0.0, 4.0]), narrow)
    x, y, z = points.T
    depth = 4.0 - z
    margins = np.stack([z - 0.25, 0.1 - np.abs(x / depth), 0.05 - np.abs(y / depth)])
    expected = np.all(margins > 0, axis=0)
    clear = np.all(np.abs(margins) > 1e-3, axis=0)
    assert expected.sum() > 100 and (~expected).sum() > 100
    np.testing.assert_array_equal(seen[clear], expected[clear])


def test_an_object_in_front_hides_what_is_behind_it():
    scene = load({"big": {"type": "sphere", "radius": 1.0},
                  "small": {"type": "sphere", "center": [0.0, 0.0, 2.2], "radius": 0.3}})
    eye = np.array([0.0, 0.0, 5.0])
    points, _ = surface.sample_surface(scene, 40_000, np.random.default_rng(7))
    points = points[np.abs(np.linalg.norm(points, axis=1) - 1.0) < 1e-4]  # on the big sphere
    seen = surface.seen_by_cameras(scene, points, camera_at(eye), WIDE)
    segment = points - eye
    along = np.clip((np.array([0.0, 0.0, 2.2]) - eye) @ segment.T / np.sum(segment**2, axis=1), 0.0, 1.0)
    miss = np.linalg.norm(eye + along[:, None] * segment - [0.0, 0.0, 2.2], axis=1) - 0.3
    front = points[:, 2] - 0.2  # from distance 5 the cap z > 1/5 faces the camera
    expected = (front > 0) & (miss > 0)
    clear = (np.abs(front) > 2e-3) & (np.abs(miss) > 2e-3)
    assert ((front > 0) & (miss < 0)).sum() > 100, "some of the cap is hidden"
    np.testing.assert_array_equal(seen[clear], expected[clear])


def test_generate_writes_the_surface_samples(sphere_dataset, capsys):
    samples = surface.read(sphere_dataset / surface.SURFACE_FILE)
    assert len(samples) == 4000
    np.testing.assert_allclose(np.linalg.norm(samples.points, axis=1), 1.0, atol=1e-5)
    from mi_nerf.data import splits

    train = splits.load_split(sphere_dataset, "train")
    again = surface.seen_by_cameras(generate.load_scene("sphere").scene, samples.points, train.camera_to_world,
                                    train.intrinsics)
    np.testing.assert_array_equal(samples.seen, again)
    assert 0.2 < samples.seen.mean() < 0.95
    assert cli.main(["inspect", str(sphere_dataset)]) == 0
    assert f"surface: 4000 points, {100 * samples.seen.mean():.1f}% seen" in capsys.readouterr().out


def test_no_surface_points_writes_no_file_and_negative_counts_are_refused(tmp_path, capsys):
    out = tmp_path / "none"
    arguments = ["generate", "sphere", "--res", "8", "--views", "1,0,1", "--spp", "1"]
    assert cli.main([*arguments, "--out", str(out), "--surface-points", "0"]) == 0
    assert not (out / surface.SURFACE_FILE).exists()
    capsys.readouterr()
    assert cli.main([*arguments, "--out", str(tmp_path / "bad"), "--surface-points", "-1"]) == 2
    error = capsys.readouterr().err
    assert "surface points must be 0" in error and error.count("\n") == 1
    assert not (tmp_path / "bad").exists()


def test_surface_file_round_trip_and_damaged_files(tmp_path):
    samples = surface.SurfaceSamples(np.arange(6, dtype=np.float32).reshape(2, 3),
                                     np.eye(3, dtype=np.float32)[:2], np.array([True, False]))
    path = tmp_path / surface.SURFACE_FILE
    surface.write(path, samples)
    back = surface.read(path)
    for key in surface.KEYS:
        np.testing.assert_array_equal(getattr(back, key), getattr(samples, key))
    with pytest.raises(UserError, match="file not found; regenerate the dataset with mi-nerf generate"):
        surface.read(tmp_path / "absent.npz")
    path.write_bytes(b"not a zip file")
    with pytest.raises(UserError, match="cannot read surface samples"):
        surface.read(path)
    np.savez(path, points=samples.points, normals=samples.normals)
    with pytest.raises(UserError, match="lacks seen"):
        surface.read(path)
    np.savez(path, points=samples.points, normals=samples.normals[:1], seen=samples.seen)
    with pytest.raises(UserError, match=r"normals \(N, 3\)"):
        surface.read(path)


@pytest.mark.benchmark
def test_benchmark_a_million_points_and_a_hundred_cameras():
    """Sampling 1e6 points and flagging those 100 hemisphere cameras see (-m benchmark -s)."""
    for name in ("sphere", "blocks", "plant"):
        loaded = generate.load_scene(name)
        distance, _, _ = generate.camera_distance(loaded.bounding_box, generate.BLENDER_CAMERA_ANGLE_X, 1.0)
        poses = cameras.hemisphere_poses(100, loaded.bounding_box.mean(axis=0), distance, "z",
                                         np.random.default_rng(0))
        intrinsics = cameras.Intrinsics.from_fov_x(24, 24, generate.BLENDER_CAMERA_ANGLE_X)
        for _ in range(2):  # the second time without compilation
            start = time.perf_counter()
            points, _ = surface.sample_surface(loaded.scene, 1_000_000, np.random.default_rng(0))
            sampled = time.perf_counter()
            seen = surface.seen_by_cameras(loaded.scene, points, poses, intrinsics)
            done = time.perf_counter()
        print(f"\n{name}: 1e6 points sampled in {sampled - start:.2f} s, seen by 100 cameras in "
              f"{done - sampled:.2f} s ({100 * seen.mean():.1f}% seen)")
