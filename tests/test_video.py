"""Camera paths around the scene, and videos rendered from them: resume, readability, atomicity."""

import math

import imageio.v2 as imageio
import matplotlib
import numpy as np
import pytest

from mi_nerf.data import cameras
from mi_nerf.errors import UserError
from mi_nerf.geometry import camera_path, video

CENTRE = np.array([0.5, -0.25, 0.1])


def positions(poses):
    return poses[:, :3, 3]


@pytest.mark.parametrize("up_axis", ["z", "y"])
def test_an_orbit_through_generates_test_circle_reproduces_it(up_axis):
    test_views = cameras.orbit_poses(8, CENTRE, 4.0, up_axis)  # what mi-nerf generate writes
    distance, elevation, _ = camera_path.reference_circle(test_views, CENTRE, up_axis)
    np.testing.assert_allclose([distance, elevation], [4.0, math.radians(30.0)])
    np.testing.assert_allclose(camera_path.camera_path("orbit", 8, test_views, CENTRE, up_axis), test_views, atol=1e-9)


def test_orbit_frames_are_evenly_spaced_on_the_circle_and_look_at_the_centre():
    test_views = cameras.orbit_poses(5, CENTRE, 3.0, "z", elevation=math.radians(20.0))
    poses = camera_path.camera_path("orbit", 12, test_views, CENTRE)
    offsets = positions(poses) - CENTRE
    np.testing.assert_allclose(np.linalg.norm(offsets, axis=1), 3.0)
    np.testing.assert_allclose(offsets[:, 2], 3.0 * math.sin(math.radians(20.0)))
    azimuth = np.unwrap(np.arctan2(offsets[:, 1], offsets[:, 0]))
    np.testing.assert_allclose(np.diff(azimuth), 2 * math.pi / 12)  # counter-clockwise about +z
    forward = -poses[:, :3, 2]  # Blender cameras look down their -Z
    np.testing.assert_allclose(forward, -offsets / 3.0, atol=1e-12)
    assert max(cameras.rigidity_error(pose) for pose in poses) < 1e-12


def test_a_spiral_turns_twice_while_its_elevation_swings_15_degrees_and_closes():
    test_views = cameras.orbit_poses(4, CENTRE, 2.0, "z")
    poses = camera_path.camera_path("spiral", 40, test_views, CENTRE)
    offsets = positions(poses) - CENTRE
    np.testing.assert_allclose(np.linalg.norm(offsets, axis=1), 2.0)
    elevation = np.degrees(np.arcsin(offsets[:, 2] / 2.0))
    np.testing.assert_allclose(elevation[[0, 10, 20, 30]], [30.0, 45.0, 30.0, 15.0])
    azimuth = np.unwrap(np.arctan2(offsets[:, 1], offsets[:, 0]))
    np.testing.assert_allclose(np.diff(azimuth), 2 * 2 * math.pi / 40)
    np.testing.assert_allclose(poses[0], test_views[0], atol=1e-9)  # starts where the test views start


def test_a_reference_camera_straight_above_still_gives_a_path():
    above = cameras.look_at(CENTRE + [0.0, 0.0, 3.0], CENTRE, [0.0, 1.0, 0.0])[None]
    poses = camera_path.camera_path("spiral", 6, above, CENTRE)
    assert np.all(np.isfinite(poses)) and max(cameras.rigidity_error(pose) for pose in poses) < 1e-9


# --- videos ------------------------------------------------------------------------------------


class Renderer:
    """A constructed render callable: frame i is a flat colour; it counts its calls."""

    def __init__(self, width=16, height=12, fail_at=None):
        self.width, self.height, self.fail_at = width, height, fail_at
        self.calls = []

    def __call__(self, pose):
        index = int(round(pose[0, 3]))
        if index == self.fail_at:
            raise KeyboardInterrupt
        self.calls.append(index)
        shape = (self.height, self.width)
        rgb = np.zeros((*shape, 3))
        rgb[..., index % 3] = 1.0
        depth = np.full(shape, 2.0 + 0.5 * index)
        opacity = np.zeros(shape)
        opacity[:, : self.width // 2] = 1.0
        return rgb, depth, opacity


def numbered_poses(count):
    poses = np.tile(np.eye(4), (count, 1, 1))
    poses[:, 0, 3] = np.arange(count)
    return poses


def read_video(path):
    with imageio.get_reader(path, format="FFMPEG") as reader:
        return np.stack([frame for frame in reader])  # list(reader) asks len(), which is inf


def test_frames_are_written_then_encoded_and_a_rerun_renders_only_missing_frames(tmp_path):
    out = tmp_path / "orbit.mp4"
    renderer = Renderer()
    first = video.write_video(out, numbered_poses(5), renderer, (2.0, 4.0), fps=10, progress=False)
    assert renderer.calls == [0, 1, 2, 3, 4] and (first.rendered, first.reused) == (5, 0)
    colour, depth = read_video(out), read_video(tmp_path / "orbit_depth.mp4")
    assert colour.shape == depth.shape == (5, 12, 16, 3)
    assert np.all(np.argmax(colour[:, 6, 8], axis=1) == [0, 1, 2, 0, 1])  # red, green, blue, ...
    assert np.all(depth[:, :, 12:] > 245), "no hit: white"
    turbo = matplotlib.colormaps["turbo"]
    np.testing.assert_allclose(depth[0, 6, 2] / 255.0, turbo(0.0)[:3], atol=0.08)  # depth 2 = the low end
    np.testing.assert_allclose(depth[4, 6, 2] / 255.0, turbo(1.0)[:3], atol=0.08)  # depth 4 = the high end
    (tmp_path / "orbit.frames" / "frame_00001.png").unlink()
    (tmp_path / "orbit.frames" / "depth_00003.png").unlink()
    renderer.calls.clear()
    again = video.write_video(out, numbered_poses(5), renderer, (2.0, 4.0), fps=10, progress=False)
    assert renderer.calls == [1, 3] and (again.rendered, again.reused) == (2, 3)
    assert read_video(out).shape == (5, 12, 16, 3)


def test_an_interrupted_render_leaves_no_video_and_resumes(tmp_path):
    out = tmp_path / "spiral.mp4"
    with pytest.raises(KeyboardInterrupt):
        video.write_video(out, numbered_poses(5), Renderer(fail_at=3), (2.0, 4.0), progress=False)
    assert sorted(path.name for path in tmp_path.iterdir()) == ["spiral.frames"]
    assert len(list((tmp_path / "spiral.frames").glob("frame_*.png"))) == 3
    renderer = Renderer()
    video.write_video(out, numbered_poses(5), renderer, (2.0, 4.0), progress=False)
    assert renderer.calls == [3, 4]


def test_a_failing_encoder_leaves_no_half_written_video(tmp_path, monkeypatch):
    out = tmp_path / "orbit.mp4"
    original = video._even
    counted = []

    def failing_after_two(image):
        counted.append(1)
        if len(counted) == 3:
            raise OSError(28, "No space left on device")
        return original(image)

    monkeypatch.setattr(video, "_even", failing_after_two)
    with pytest.raises(OSError):
        video.write_video(out, numbered_poses(4), Renderer(), (2.0, 4.0), progress=False)
    assert sorted(path.name for path in tmp_path.iterdir()) == ["orbit.frames"]


def test_odd_sizes_are_padded_to_even_for_h264(tmp_path):
    video.write_video(tmp_path / "odd.mp4", numbered_poses(2), Renderer(width=15, height=9), (2.0, 4.0),
                      progress=False)
    assert read_video(tmp_path / "odd.mp4").shape == (2, 10, 16, 3)


def test_frames_of_another_path_are_refused_and_bad_requests_are_errors(tmp_path):
    out = tmp_path / "orbit.mp4"
    video.write_video(out, numbered_poses(2), Renderer(), (2.0, 4.0), progress=False)
    with pytest.raises(UserError, match="orbit.frames: holds frames of another camera path"):
        video.write_video(out, numbered_poses(3), Renderer(), (2.0, 4.0), progress=False)
    with pytest.raises(UserError, match="must be an .mp4 file"):
        video.write_video(tmp_path / "orbit.avi", numbered_poses(2), Renderer(), (2.0, 4.0), progress=False)
    with pytest.raises(UserError, match="low < high"):
        video.write_video(tmp_path / "x.mp4", numbered_poses(2), Renderer(), (4.0, 2.0), progress=False)


def test_depth_pictures_map_the_fixed_range_and_blend_over_white():
    turbo = matplotlib.colormaps["turbo"]
    picture = video.depth_picture(np.array([[1.0, 2.0, 3.0, 9.0]]), np.array([[1.0, 1.0, 0.5, 0.0]]), (1.0, 3.0))
    np.testing.assert_allclose(picture[0, 0], turbo(0.0)[:3])
    np.testing.assert_allclose(picture[0, 1], turbo(0.5)[:3])
    np.testing.assert_allclose(picture[0, 2], 0.5 * np.array(turbo(1.0)[:3]) + 0.5)
    np.testing.assert_allclose(picture[0, 3], [1.0, 1.0, 1.0])


@pytest.mark.benchmark
def test_benchmark_a_120_frame_200_pixel_orbit(tmp_path):
    """Writing the frames and encoding both videos for a constructed renderer (-m benchmark -s)."""
    size = 200
    rows, columns = np.mgrid[0:size, 0:size] / size

    def render(pose):
        rgb = np.stack([columns, rows, np.full_like(rows, 0.5 + 0.5 * math.sin(pose[0, 3]))], axis=-1)
        return rgb, 2.0 + 2.0 * columns, ((rows - 0.5) ** 2 + (columns - 0.5) ** 2 < 0.16).astype(float)

    poses = np.tile(np.eye(4), (120, 1, 1))
    poses[:, 0, 3] = np.linspace(0.0, 6.0, 120)
    result = video.write_video(tmp_path / "orbit.mp4", poses, render, (2.0, 4.0), progress=False)
    print(f"\n120 frames at {size} px: {result.render_seconds:.2f} s rendering and writing PNGs, "
          f"{result.encode_seconds:.2f} s encoding both videos")
