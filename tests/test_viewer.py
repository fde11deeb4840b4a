"""The viewer without a browser: camera conversions, output pictures, address checks, the
command's refusals, and that ``train --view`` leaves the training bit for bit as it was.
The browser test is tests/test_viewer_browser.py."""

import contextlib
import math
import re
import signal
import socket
import subprocess
import sys
import time
import types

import numpy as np
import pytest
from support import TINY_TRAIN, assert_refused, run_cli_captured

from mi_nerf.data import cameras
from mi_nerf.errors import UserError
from mi_nerf.rendering.images import RenderedImage
from mi_nerf.viewer import outputs, serve, viewpoints


@contextlib.contextmanager
def reaped(process):
    """``process`` for the block; killed and waited for if it still runs when the block ends."""
    try:
        yield process
    finally:
        if process.poll() is None:
            process.kill()
            process.wait()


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


class _FakeClient:
    """What Session needs of a browser tab's client, without a browser: its scene counts the frames."""

    def __init__(self):
        self.client_id = -1
        self.frames = []
        self.scene = types.SimpleNamespace(set_background_image=lambda image, **_: self.frames.append(image.shape))


def _fake_tab(camera, width=24, height=16, output=outputs.DEPTH):
    """(client, session.Tab) standing at dataset ``camera`` with a ``width`` x ``height`` canvas."""
    from mi_nerf.viewer import session

    client = _FakeClient()
    panel = {key: types.SimpleNamespace(value=value, content="") for key, value in
             (("output", output), ("depth", "expected"), ("camera", session.FREE), ("metrics", ""), ("frame", ""))}
    viewpoint = viewpoints.Viewpoint(camera.camera_to_world, viewpoints.vertical_fov(camera.intrinsics), width, height)
    return client, session.Tab(client, panel, viewpoint, jumped_to=camera)


def _open_fake_tab(view, camera):
    """A hook that, once the viewer's session exists, adds a tab standing at ``camera``."""
    client, tab = _fake_tab(camera)

    class Opener:
        def after_step(self, run):
            if view.session is not None and not view.session.tabs:
                view.session.tabs[client.client_id] = tab

    return client, Opener()


@pytest.fixture
def viewer_session(trained_run):
    """A Session of ``trained_run`` on a real (unvisited) viser server, and its dataset's first test camera."""
    from mi_nerf.viewer import session

    server = serve.open_server("127.0.0.1", free_port())
    try:
        source = serve.run_source(trained_run)
        yield session.Session(server, source), next(c for c in source.cameras if c.split == "test")
    finally:
        server.stop()


def test_frames_refine_level_by_level_once_the_camera_rests(viewer_session):
    from mi_nerf.viewer import session

    viewer, camera = viewer_session
    client, tab = _fake_tab(camera, 200, 100, outputs.COLOUR)
    assert session.Session._sides(tab.viewpoint) == [64, 200]
    assert session.Session._sides(viewpoints.Viewpoint(np.eye(4), 1.0, 800, 500)) == [64, 128, 256, 800]
    tab.changed_at = time.monotonic()
    viewer.tabs[client.client_id] = tab
    assert viewer.render_next() and client.frames == [(32, 64, 3)]  # at once: the smallest level
    tab.changed_at = time.monotonic()
    assert not viewer.pending()  # the camera has not rested yet
    time.sleep(session.REST_SECONDS)
    while viewer.render_next():
        pass
    assert client.frames == [(32, 64, 3), (100, 200, 3)]  # 64 px, then (128 > 0.6 x 200) the canvas; then nothing
    assert tab.panel["frame"].content.startswith("frame: ") and "at 200x100 (level 2/2)" in tab.panel["frame"].content
    tab.generation += 1  # the camera moves: back to the smallest level
    assert viewer.render_next() and client.frames[-1] == (32, 64, 3)


def test_a_tab_whose_first_camera_message_came_before_its_callback_still_gets_frames(viewer_session):
    """viser calls the connect callback on a thread after the tab's first camera message, whose
    camera callbacks it has already run: with no other message (a camera at rest) the tab must
    still get its first frame."""
    from unittest import mock

    viewer, camera = viewer_session
    wxyz, position = viewpoints.viser_pose(camera.camera_to_world)
    callbacks = []
    client = mock.MagicMock(client_id=7)
    client.camera = types.SimpleNamespace(wxyz=wxyz, position=position, fov=viewpoints.vertical_fov(camera.intrinsics),
                                          image_width=200, image_height=100, on_update=callbacks.append)
    assert not viewer.pending()
    viewer._connect(client)
    assert len(callbacks) == 1  # registered, never called: no camera message comes after it
    tab = viewer.tabs[7]
    assert tab.viewpoint is not None and (tab.viewpoint.width, tab.viewpoint.height) == (200, 100)
    np.testing.assert_allclose(tab.viewpoint.camera_to_world, camera.camera_to_world, atol=1e-6)
    assert viewer.pending()


def test_a_tab_hides_the_frustums_near_its_camera_and_shows_them_again_when_it_leaves(viewer_session):
    """At a dataset camera the tab hides that camera's frustum and every one within
    HIDE_WITHIN x the box's diagonal (a camera path's neighbours, whose images would cover the
    view), and shows the rest; far from every camera it shows them all."""
    from mi_nerf.viewer import session

    viewer, camera = viewer_session
    client, tab = _fake_tab(camera, output=outputs.COLOUR)
    tab.frustums = {other.name: types.SimpleNamespace(visible=True) for other in viewer.source.cameras}
    beside = camera.camera_to_world.copy()  # a camera just next to the tab's, on its path
    beside[:3, 3] += 0.5 * session.HIDE_WITHIN * viewer.diagonal * beside[:3, 0]
    viewer.source.cameras.append(session.DatasetCamera("test", 99, beside, camera.intrinsics,
                                                       camera.image.with_name("r_99.png")))
    tab.frustums["test r_99"] = types.SimpleNamespace(visible=True)
    viewer.tabs[client.client_id] = tab

    def shown():
        return {name for name, frustum in tab.frustums.items() if frustum.visible}

    assert viewer.render_next()
    assert {camera.name, "test r_99"} <= tab.hidden and shown() == set(tab.frustums) - tab.hidden
    far = {other.name for other in viewer.source.cameras if np.linalg.norm(
        other.camera_to_world[:3, 3] - camera.camera_to_world[:3, 3]) >= session.HIDE_WITHIN * viewer.diagonal}
    assert far and far <= shown()
    away = camera.camera_to_world.copy()
    away[:3, 3] *= 100.0  # far from every camera
    tab.viewpoint, tab.jumped_to = viewpoints.Viewpoint(away, tab.viewpoint.fov_y, 24, 16), None
    tab.generation += 1
    assert viewer.render_next() and tab.hidden == set() and shown() == set(tab.frustums)
    assert tab.panel["camera"].value == session.FREE


def test_a_frame_the_camera_leaves_is_dropped_between_chunks(viewer_session):
    viewer, camera = viewer_session
    client, tab = _fake_tab(camera, 200, 100, outputs.COLOUR)
    viewer.tabs[client.client_id] = tab
    viewer.source.frame_chunk = 256  # 8 chunks for the 64 x 32 frame
    model, calls = viewer.source.model, []

    class Moving:  # the camera moves while the first chunk renders
        def __getattr__(self, name):
            return getattr(model, name)

        def render(self, rays, packed=True):
            calls.append(1)
            tab.generation += 1
            return model.render(rays, packed)

    viewer.source.model = Moving()
    assert viewer.render_next()
    assert client.frames == [] and len(calls) == 1 and tab.done_generation == -1


def test_depth_error_at_a_dataset_camera_scores_its_view(viewer_session):
    from mi_nerf.data import files
    from mi_nerf.evaluation import metrics
    from mi_nerf.rendering import images

    viewer, camera = viewer_session
    client, tab = _fake_tab(camera, output=outputs.DEPTH_ERROR)
    viewer.tabs[client.client_id] = tab
    assert viewer.render_next()
    image = images.render_camera(viewer.source.model, camera.camera_to_world, camera.intrinsics, viewer.source.chunk)
    truth = files.read_exr(camera.image.with_name(camera.image.stem + "_depth.exr"))
    expected = outputs.format_metrics(metrics.view_metrics(image.z_depth, image.opacity, truth["Z"], truth["A"]))
    assert expected in tab.panel["metrics"].content and camera.name in tab.panel["metrics"].content
    assert client.frames == [(camera.intrinsics.height, camera.intrinsics.width, 3)]
    tab.jumped_to = None  # moved away: no ground truth, colour instead and a hint
    tab.generation += 1
    assert viewer.render_next() and "pick a dataset camera" in tab.panel["metrics"].content


def test_run_source_shows_the_runs_mesh(run_copy, capsys):
    assert serve.run_source(run_copy).mesh is None
    status, _, error = run_cli_captured(["mesh", run_copy, "--out", run_copy / "mesh.ply", "--resolution", "16"], capsys)
    assert status == 0, error
    mesh = serve.run_source(run_copy).mesh
    assert mesh is not None and len(mesh.faces) > 0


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
    client, opener = _open_fake_tab(view, camera)
    loop.train_in_folder(sphere_dataset, tmp_path / "viewed", config, progress=False, hooks=[view, opener])
    assert len(client.frames) >= 8 and view.frames == len(client.frames)  # it rendered between (nearly) every step
    plain, viewed = (checkpoint.read(tmp_path / name / "checkpoint.npz") for name in ("plain", "viewed"))
    assert sorted(plain) == sorted(viewed)
    for key in set(plain) - {"trained_seconds"}:  # wall time differs; parameters, moments, grid, step must not
        assert np.array_equal(plain[key], viewed[key]), key
    serve.check_address("127.0.0.1", view.server.get_port())  # closed with the training


@pytest.mark.slow
def test_the_viewer_renders_within_its_share_of_the_training_time(sphere_dataset, tmp_path):
    from mi_nerf import config as configuration
    from mi_nerf.training import loop
    from mi_nerf.viewer import session, training_view

    config = configuration.resolve("tiny", None, ["logging.validate_every=0", "optimisation.iterations=40"])
    view = training_view.TrainingView(tmp_path / "run", port=free_port(), share=0.2, refresh_seconds=0.0)
    client, opener = _open_fake_tab(view, session.dataset_cameras(sphere_dataset)[0])
    loop.train_in_folder(sphere_dataset, tmp_path / "run", config, progress=False, hooks=[view, opener])
    elapsed = time.perf_counter() - view.started
    frame = view.session.tabs[client.client_id].last.seconds
    assert 0 < view.frames < 39  # it wanted a frame after every step, and skipped some
    assert view.spent <= 0.2 * elapsed + frame  # at most one frame over its share


@pytest.mark.slow
def test_train_view_refuses_a_taken_port_before_training(capsys, sphere_dataset, tmp_path):
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        status, _, error = run_cli_captured(["train", sphere_dataset, "--out", tmp_path / "run", *TINY_TRAIN,
                                             "--iters", "2", "--view", "--port", taken.getsockname()[1]], capsys)
    assert status == 2 and "port is in use" in error
    assert not (tmp_path / "run" / "checkpoint.npz").exists()


@pytest.mark.parametrize("option", [["--port", "8123"], ["--host", "0.0.0.0"], ["--view-share", "0.5"]])
def test_train_refuses_viewer_options_without_view(capsys, sphere_dataset, tmp_path, option):
    assert_refused(capsys, ["train", sphere_dataset, "--out", tmp_path / "run", *TINY_TRAIN, *option],
                   f"{option[0]} sets up the viewer of --view", tmp_path)
    assert not (tmp_path / "run").exists()


@pytest.mark.slow
def test_ctrl_c_during_train_view_writes_the_step_checkpoint_and_frees_the_port(sphere_dataset, tmp_path):
    from mi_nerf.training import checkpoint

    run, port = tmp_path / "run", free_port()
    with reaped(subprocess.Popen([sys.executable, "-m", "mi_nerf.cli", "train", str(sphere_dataset), "--out", str(run),
                                  *TINY_TRAIN, "--iters", "100000", "--set", "logging.checkpoint_every=100000",
                                  "--set", "logging.log_every=5", "--view", "--port", str(port)],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)) as process:
        deadline = time.monotonic() + 60
        while not (run / "metrics.jsonl").exists() or not (run / "metrics.jsonl").read_text().strip():
            assert process.poll() is None and time.monotonic() < deadline, "training did not start"
            time.sleep(0.2)
        process.send_signal(signal.SIGINT)
        _, error = process.communicate(timeout=60)
    assert process.returncode == 130, error
    written = re.search(r"wrote \S+checkpoint\.npz at step (\d+)", error)
    assert written is not None, error
    assert int(checkpoint.read(run / "checkpoint.npz")["step"]) == int(written.group(1)) > 0
    serve.check_address("127.0.0.1", port)


def test_view_stops_on_sigint_even_when_started_with_sigint_ignored(trained_run):
    # A script's background job (`mi-nerf view RUN &`) starts with SIGINT ignored, and Python
    # then installs no KeyboardInterrupt handler: the viewer must install its own.
    port = free_port()
    with reaped(subprocess.Popen([sys.executable, "-m", "mi_nerf.cli", "view", str(trained_run), "--port", str(port)],
                                 stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                 preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN))) as process:
        said = []
        for line in process.stdout:  # viser's banner, then the viewer's own line
            said.append(line)
            if line.startswith("viewer at"):
                break
        assert said and said[-1].startswith("viewer at"), "".join(said)
        process.send_signal(signal.SIGINT)
        output, _ = process.communicate(timeout=30)
    assert process.returncode == 0 and "viewer stopped" in output, output
    serve.check_address("127.0.0.1", port)
