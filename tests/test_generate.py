"""Dataset generation: exact depth, straight-alpha PNGs, atomic output, the CLI."""

import json
import math

import numpy as np
import pytest

from mi_nerf import cli
from mi_nerf.data import cameras, files, generate, splits
from mi_nerf.errors import UserError


def analytic_sphere_depth(camera_to_world, intrinsics, radius=1.0):
    """z-depth of the unit sphere at the origin along each pixel-centre ray, and the hit mask.

    Ray o + t d with |d| = 1 meets |p| = r at t = -b - sqrt(b^2 - c), b = o.d, c = |o|^2 - r^2.
    Returns (z-depth (H, W), hit (H, W), discriminant b^2 - c (H, W)).
    """
    origins, directions, z_scale = cameras.pixel_rays(camera_to_world, intrinsics)
    b = np.sum(origins * directions, axis=-1)
    c = np.sum(origins * origins, axis=-1) - radius**2
    discriminant = b * b - c
    t = -b - np.sqrt(np.maximum(discriminant, 0.0))
    hit = (discriminant > 0) & (t > 0)
    return np.where(hit, t * z_scale, 0.0), hit, discriminant


def test_sphere_depth_equals_the_analytic_intersection(sphere_dataset):
    for split_name in splits.SPLITS:
        split = splits.load_split(sphere_dataset, split_name)
        for index in range(len(split)):
            expected, hit, discriminant = analytic_sphere_depth(split.camera_to_world[index], split.intrinsics)
            mask = split.depth_mask[index] > 0.5
            disagree = mask != hit
            assert disagree.sum() <= 3
            assert np.all(np.abs(discriminant[disagree]) < 1e-3), "only grazing rays may disagree"
            both = mask & hit
            assert both.sum() > 20
            relative = np.abs(split.depth[index][both] - expected[both]) / expected[both]
            assert relative.max() < 1e-4
            assert np.all(split.depth[index][~mask] == 0.0)


def test_png_on_white_equals_the_premultiplied_render_on_white(tmp_path):
    loaded = generate.load_scene("sphere")
    intrinsics = cameras.Intrinsics.from_fov_x(32, 20, generate.BLENDER_CAMERA_ANGLE_X)
    renderer = generate.ViewRenderer(loaded, intrinsics, spp=16, near=2.0)
    pose = cameras.look_at([3.0, -3.0, 2.0], [0.0, 0.0, 0.0], [0.0, 0.0, 1.0])
    premultiplied, _, _ = renderer.render(pose, seed=1)
    alpha = premultiplied[..., 3]
    assert 0.05 < (alpha > 0.5).mean() < 0.95 and np.any((alpha > 0.01) & (alpha < 0.99)), "needs edges"
    files.write_png(tmp_path / "view.png", generate.straight_srgb(premultiplied))
    stored = files.read_png(tmp_path / "view.png")
    stored_alpha = stored[..., 3:4]
    from_png = files.linear_from_srgb(stored[..., :3]) * stored_alpha + (1.0 - stored_alpha)
    from_mitsuba = np.clip(premultiplied[..., :3] + (1.0 - premultiplied[..., 3:4]), 0.0, 1.0)
    difference = np.abs(files.srgb_from_linear(from_png) - files.srgb_from_linear(from_mitsuba))
    assert difference.max() <= 1.5 / 255.0


def test_dataset_round_trips_through_write_and_read(sphere_dataset):
    info = json.loads((sphere_dataset / "dataset.json").read_text())
    for key in ("scene", "bounding_box", "near", "far", "resolution", "spp", "seed", "depth_convention",
                "mitsuba_version", "drjit_version"):
        assert key in info
    assert info["scene"] == "sphere" and info["resolution"] == [24, 16]
    assert 0 < info["near"] < info["camera_distance"] < info["far"]
    for split_name, count in zip(splits.SPLITS, (3, 1, 2)):
        transforms = json.loads((sphere_dataset / f"transforms_{split_name}.json").read_text())
        split = splits.load_split(sphere_dataset, split_name)
        assert len(split) == count and split.images.shape == (count, 16, 24, 4)
        assert split.depth.shape == (count, 16, 24) and split.depth.dtype == np.float32
        np.testing.assert_allclose(split.camera_to_world, [f["transform_matrix"] for f in transforms["frames"]])
        assert math.isclose(split.intrinsics.camera_angle_x, transforms["camera_angle_x"], rel_tol=1e-12)
        # z-depth over the visible part of the sphere lies between near and far.
        hits = split.depth[split.depth_mask > 0]
        assert hits.min() > info["near"] and hits.max() < info["far"]
    assert not list(sphere_dataset.parent.glob(".*partial*")), "no staging folder left behind"


def test_nerf_synthetic_layout_without_depth_loads(dataset_copy):
    for path in dataset_copy.glob("*/*_depth.exr"):
        path.unlink()
    (dataset_copy / "dataset.json").unlink()
    split = splits.load_split(dataset_copy, "train")
    assert split.depth is None and splits.read_info(dataset_copy) is None and len(split) == 3


def test_a_run_on_a_dataset_without_dataset_json_reloads_with_the_same_bounds(dataset_copy, tmp_path):
    from mi_nerf import config
    from mi_nerf.training import checkpoint, loop

    (dataset_copy / "dataset.json").unlink()
    run, _ = loop.train_in_folder(dataset_copy, tmp_path / "run", config.resolve("tiny", None, ["optimisation.iterations=2"]),
                                   progress=False)
    model, _, _ = checkpoint.load_trained_model(tmp_path / "run")
    reloaded = splits.scene_bounds(dataset_copy)  # derived from the train cameras, as in training
    np.testing.assert_array_equal(reloaded.box, run.training.bounds.box)
    assert (reloaded.near, reloaded.far) == (run.training.bounds.near, run.training.bounds.far)
    from mi_nerf.data.rays import RayTable
    from mi_nerf.rendering.images import render_view

    split = splits.load_split(dataset_copy, "test")
    images = [render_view(m, RayTable(split), 0, split.intrinsics, 1024) for m in (run.sync_model(), model)]
    np.testing.assert_allclose(images[1].z_depth, images[0].z_depth, atol=1e-6)


def test_transforms_json_with_explicit_intrinsics(dataset_copy):
    frames = []
    for name in splits.SPLITS:
        frames += json.loads((dataset_copy / f"transforms_{name}.json").read_text())["frames"]
        (dataset_copy / f"transforms_{name}.json").unlink()
    for frame in frames:
        frame["file_path"] += ".png"
    files.write_json(dataset_copy / "transforms.json",
                     {"fl_x": 30.0, "fl_y": 31.0, "cx": 12.5, "cy": 7.5, "w": 24, "h": 16, "frames": frames})
    train, test = splits.load_split(dataset_copy, "train"), splits.load_split(dataset_copy, "test")
    assert len(train) == 5 and len(test) == 1  # frame 0 of 6 is held out
    assert (train.intrinsics.fy, train.intrinsics.cx) == (31.0, 12.5)
    assert test.depth is not None


def test_interrupted_generation_leaves_nothing(tmp_path, monkeypatch):
    calls = []

    def failing_render(self, camera_to_world, seed):
        calls.append(seed)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return original(self, camera_to_world, seed)

    original = generate.ViewRenderer.render
    monkeypatch.setattr(generate.ViewRenderer, "render", failing_render)
    options = generate.GenerateOptions(scene="sphere", width=8, height=8, views=(2, 1, 1), spp=1, progress=False)
    with pytest.raises(KeyboardInterrupt):
        generate.generate(options, tmp_path / "out")
    assert list(tmp_path.iterdir()) == []


def test_cli_generate_refuses_a_non_empty_folder_and_overwrites_on_request(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("precious")
    arguments = ["generate", "sphere", "--out", str(out), "--res", "10x6", "--views", "1,0,1", "--spp", "2"]
    assert cli.main(arguments) == 2
    error = capsys.readouterr().err.strip()
    assert error.startswith("error:") and "--overwrite" in error and "\n" not in error
    assert (out / "keep.txt").read_text() == "precious"
    assert cli.main(arguments + ["--overwrite"]) == 0
    assert not (out / "keep.txt").exists()
    split = splits.load_split(out, "test")
    assert split.images.shape == (1, 6, 10, 4)
    with pytest.raises(UserError, match="has no frames"):
        splits.load_split(out, "val")  # zero val views: the split exists but is empty


USER_SCENE_Y_UP = """<scene version="3.0.0">
  <sensor type="perspective"><float name="fov" value="30"/></sensor>
  <shape type="cube">
    <transform name="to_world"><scale value="0.5, 1.0, 0.5"/></transform>
    <bsdf type="diffuse"/>
  </shape>
</scene>
"""


def test_user_xml_scene_gets_default_light_and_y_up_cameras(tmp_path):
    scene_path = tmp_path / "tall_box.xml"
    scene_path.write_text(USER_SCENE_Y_UP)
    out = tmp_path / "out"
    assert cli.main(["generate", str(scene_path), "--out", str(out), "--res", "12", "--views", "2,1,1",
                     "--spp", "4", "--up", "y"]) == 0
    info = splits.read_info(out)
    assert info["scene"] == "tall_box" and info["up_axis"] == "y"
    np.testing.assert_allclose(info["bounding_box"], [[-0.5, -1.0, -0.5], [0.5, 1.0, 0.5]], atol=1e-5)
    split = splits.load_split(out, "train")
    assert np.all(split.camera_to_world[:, 1, 3] > 0.0), "cameras above the y = 0 plane"
    assert split.images[..., :3][split.images[..., 3] > 0.5].mean() > 0.2, "lit by the default environment"


@pytest.mark.parametrize("arguments, message", [
    (["generate", "no_such_scene", "--out", "OUT"], "unknown scene"),
    (["generate", "missing.xml", "--out", "OUT"], "scene file not found"),
])
def test_cli_generate_rejects_bad_scenes(tmp_path, capsys, arguments, message):
    arguments = [str(tmp_path / "OUT") if value == "OUT" else value for value in arguments]
    assert cli.main(arguments) == 2
    error = capsys.readouterr().err
    assert message in error and error.count("\n") == 1
    assert not (tmp_path / "OUT").exists()


@pytest.mark.parametrize("flag, value", [("--res", "0"), ("--res", "12xq"), ("--views", "0,1,1"),
                                         ("--views", "1,2"), ("--spp", "0"), ("--spp", "-4")])
def test_cli_generate_rejects_nonsense_numbers(tmp_path, capsys, flag, value):
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["generate", "sphere", "--out", str(tmp_path / "out"), flag, value])
    assert exit_info.value.code == 2
    assert "Traceback" not in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
