"""The viewer without a browser: camera conversions, output pictures, address checks, the
command's refusals, and that ``train --view`` leaves the training bit for bit as it was.
The browser test is tests/test_viewer_browser.py."""

import math
import socket
import types

import numpy as np
import pytest
from support import TINY_TRAIN, assert_refused, run_cli_captured

from mi_nerf.data import cameras
from mi_nerf.errors import UserError
from mi_nerf.rendering.images import RenderedImage
from mi_nerf.viewer import outputs, serve, viewpoints


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def test_viser_pose_round_trip_and_opencv_axes():
    pose = cameras.look_at(np.array([3.0, -1.0, 2.0]), np.zeros(3), np.array([0.0, 0.0, 1.0]))
    wxyz, position = viewpoints.viser_pose(pose)
    assert np.allclose(viewpoints.camera_to_world_from_viser(wxyz, position), pose, atol=1e-12)
    opencv = pose @ viewpoints.OPENCV_TO_BLENDER
    assert np.allclose(opencv[:3, 2], -pose[:3, 2])  # OpenCV looks down +Z: Blender's -Z
    assert np.allclose(opencv[:3, 1], -pose[:3, 1])  # and its +Y is down


def test_viewpoint_intrinsics_keep_the_vertical_field_of_view():
    view = viewpoints.Viewpoint(np.eye(4), math.radians(50), 900, 600)
    small = view.intrinsics(64)
    assert (small.width, small.height) == (64, 43)
    assert math.isclose(viewpoints.vertical_fov(small), math.radians(50))
    assert (view.intrinsics(900).width, view.intrinsics(900).height) == (900, 600)


def _image(z_depth, opacity):
    shape = np.shape(z_depth)
    return RenderedImage(np.full((*shape, 3), 0.5, np.float32), np.asarray(opacity, np.float32),
                         np.asarray(z_depth, np.float32), np.asarray(z_depth, np.float32))


def test_depth_picture_is_turbo_on_near_far_and_white_without_a_hit():
    image = _image([[0.0, 2.0, 6.0]], [[0.0, 1.0, 1.0]])
    picture = outputs.picture(outputs.DEPTH, image, near=2.0, far=6.0)
    assert picture.dtype == np.uint8 and picture.shape == (1, 3, 3)
    assert (picture[0, 0] == 255).all()
    import matplotlib

    turbo = matplotlib.colormaps["turbo"]
    assert np.array_equal(picture[0, 1], outputs.to_bytes(np.array(turbo(0.0)[:3])))
    assert np.array_equal(picture[0, 2], outputs.to_bytes(np.array(turbo(1.0)[:3])))


def test_error_picture_scores_like_depth_eval():
    from mi_nerf.evaluation import metrics

    rng = np.random.default_rng(0)
    truth_depth = rng.uniform(2, 4, (6, 5)).astype(np.float32)
    truth_alpha = (rng.random((6, 5)) > 0.3).astype(np.float32)
    image = _image(truth_depth * rng.uniform(0.95, 1.05, (6, 5)).astype(np.float32), np.ones((6, 5)))
    picture, values = outputs.error_picture(image, outputs.GroundTruth("test r_0", truth_depth, truth_alpha))
    assert values == metrics.view_metrics(image.z_depth, image.opacity, truth_depth, truth_alpha)
    assert picture.shape == (6, 5, 3)
    grey = outputs.to_bytes(np.array(outputs.plots.OUTSIDE_COLOUR[:3]))
    assert (picture[truth_alpha < 0.5] == grey).all()
    assert "AbsRel" in outputs.format_metrics(values) and "δ<1.01" in outputs.format_metrics(values)


def test_the_address_checks_refuse_a_bad_host_and_a_taken_port():
    with pytest.raises(UserError, match="--host no-such-host.invalid"):
        serve.check_address("no-such-host.invalid", free_port())
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        with pytest.raises(UserError, match="port is in use"):
            serve.check_address("127.0.0.1", port)
    serve.check_address("127.0.0.1", port)  # free again


def test_view_refuses_a_run_it_cannot_load_and_a_taken_port(capsys, tmp_path, trained_run):
    assert_refused(capsys, ["view", tmp_path / "missing", "--port", free_port()], "missing")
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        assert_refused(capsys, ["view", trained_run, "--port", taken.getsockname()[1]], "port is in use")
    assert_refused(capsys, ["view", trained_run, "--host", "300.1.2.3", "--port", free_port()], "--host 300.1.2.3")


class _FakeTab:
    """What Session needs of a browser tab, without a browser: a client whose scene counts frames."""

    def __init__(self, camera):
        self.frames = 0
        self.client = types.SimpleNamespace(client_id=-1, scene=types.SimpleNamespace(
            set_background_image=lambda image, **_: setattr(self, "frames", self.frames + 1)))
        self.camera = camera


def _open_fake_tab(view, camera):
    """A hook that, once the viewer's session exists, adds a tab standing at ``camera``."""
    from mi_nerf.viewer import session

    fake = _FakeTab(camera)

    class Opener:
        def after_step(self, run):
            if view.session is not None and not view.session.tabs:
                panel = {key: types.SimpleNamespace(value=value, content="") for key, value in
                         (("output", outputs.DEPTH), ("depth", "expected"), ("metrics", ""), ("frame", ""))}
                tab = session.Tab(fake.client, panel, viewpoints.Viewpoint(
                    camera.camera_to_world, viewpoints.vertical_fov(camera.intrinsics), 24, 16))
                view.session.tabs[fake.client.client_id] = tab

    return fake, Opener()


@pytest.mark.slow
def test_train_with_the_viewer_ends_bitwise_equal_to_train_without(sphere_dataset, tmp_path):
    from mi_nerf import config as configuration
    from mi_nerf.training import checkpoint, loop
    from mi_nerf.viewer import session, training_view

    config = configuration.resolve("tiny", None, ["deterministic=true", "logging.validate_every=0",
                                                  "optimisation.iterations=12"])
    loop.train_in_folder(sphere_dataset, tmp_path / "plain", config, progress=False)
    view = training_view.TrainingView(tmp_path / "viewed", port=free_port(), share=1.0, refresh_seconds=0.0)
    camera = session.dataset_cameras(sphere_dataset)[0]
    fake, opener = _open_fake_tab(view, camera)
    loop.train_in_folder(sphere_dataset, tmp_path / "viewed", config, progress=False, hooks=[view, opener])
    assert fake.frames >= 8 and view.frames == fake.frames  # it rendered between (nearly) every step
    plain, viewed = (checkpoint.read(tmp_path / name / "checkpoint.npz") for name in ("plain", "viewed"))
    assert sorted(plain) == sorted(viewed)
    for key in set(plain) - {"trained_seconds"}:  # wall time differs; parameters, moments, grid, step must not
        assert np.array_equal(plain[key], viewed[key]), key
    serve.check_address("127.0.0.1", view.server.get_port())  # closed with the training


@pytest.mark.slow
def test_train_view_refuses_a_taken_port_before_training(capsys, sphere_dataset, tmp_path):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        status, _, error = run_cli_captured(["train", sphere_dataset, "--out", tmp_path / "run", *TINY_TRAIN,
                                             "--iters", "2", "--view", "--port", taken.getsockname()[1]], capsys)
    assert status == 2 and "port is in use" in error
    assert not (tmp_path / "run" / "checkpoint.npz").exists()
