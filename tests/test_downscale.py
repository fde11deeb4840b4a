"""--downscale: box filtering in linear light with premultiplied alpha, scaled intrinsics whose
rays pass through block centres, depth kept only on whole-hit blocks, and the CLI round trip."""

import json

import numpy as np
import pytest

from mi_nerf import cli
from mi_nerf.data import cameras, files, splits
from mi_nerf.training import run_folder


def test_colour_is_averaged_in_linear_light_with_premultiplied_alpha():
    # One 2x2 block: opaque white, opaque black, half-transparent red, fully transparent green.
    images = np.zeros((1, 2, 2, 4), dtype=np.float32)
    images[0, 0, 0] = (1, 1, 1, 1)
    images[0, 0, 1] = (0, 0, 0, 1)
    images[0, 1, 0] = (1, 0, 0, 0.5)
    images[0, 1, 1] = (0, 1, 0, 0)
    split = splits.Split("train", images, np.eye(4)[None], cameras.Intrinsics(2, 2, 2.0, 2.0, 1.0, 1.0), ["x"])
    small = splits.downscale_split(split, 2)
    alpha = (1 + 1 + 0.5 + 0) / 4
    linear = np.array([1 * 1 + 0 + 1 * 0.5, 1 * 1 + 0 + 0, 1 * 1 + 0 + 0]) / 4 / alpha  # the green pixel has a = 0
    np.testing.assert_allclose(small.images[0, 0, 0, 3], alpha, atol=1e-6)
    np.testing.assert_allclose(small.images[0, 0, 0, :3], files.srgb_from_linear(linear), atol=1e-6)
    transparent = splits.downscale_split(splits.Split("t", np.zeros((1, 2, 2, 4), np.float32), np.eye(4)[None],
                                                  split.intrinsics, ["x"]), 2)
    assert np.all(transparent.images == 0)


def test_downscaled_rays_pass_through_the_block_centres():
    intrinsics = cameras.Intrinsics(24, 16, 30.0, 31.0, 11.5, 8.5)
    matrix = cameras.look_at([3.0, -2.0, 1.5], [0, 0, 0], [0, 0, 1])
    small = intrinsics.downscaled(2)
    assert (small.width, small.height, small.fx, small.cx) == (12, 8, 15.0, 5.75)
    local_fine = np.stack(np.meshgrid(np.arange(24) + 0.5, np.arange(16) + 0.5), -1)  # (16, 24, 2) pixel centres
    block_centres = local_fine.reshape(8, 2, 12, 2, 2).mean(axis=(1, 3))
    _, directions, _ = cameras.pixel_rays(matrix, small)
    x = (block_centres[..., 0] - intrinsics.cx) / intrinsics.fx
    y = -(block_centres[..., 1] - intrinsics.cy) / intrinsics.fy
    local = np.stack([x, y, -np.ones_like(x)], -1)
    expected = local @ matrix[:3, :3].T
    np.testing.assert_allclose(directions, expected / np.linalg.norm(expected, axis=-1, keepdims=True), atol=1e-12)


def test_depth_counts_only_blocks_that_are_hits_everywhere():
    depth = np.array([[[2.0, 2.2, 5.0, 0.0], [2.4, 2.6, 5.0, 5.0]]], dtype=np.float32)
    mask = (depth > 0).astype(np.float32)
    split = splits.Split("test", np.ones((1, 2, 4, 4), np.float32), np.eye(4)[None],
                       cameras.Intrinsics(4, 2, 4.0, 4.0, 2.0, 1.0), ["x"], depth, mask)
    small = splits.downscale_split(split, 2)
    np.testing.assert_allclose(small.depth[0, 0], [2.3, 0.0])
    np.testing.assert_array_equal(small.depth_mask[0, 0], [1.0, 0.0])


def test_train_render_and_eval_at_a_downscale(sphere_dataset, tmp_path, capsys):
    run = tmp_path / "run"
    assert cli.main(["train", str(sphere_dataset), "--out", str(run), "--preset", "tiny", "--iters", "3",
                     "--set", "logging.validate_every=0", "--downscale", "2"]) == 0
    assert json.loads((run / run_folder.CONFIG).read_text())["downscale"] == 2
    assert run_folder.trained_downscale(run) == 2
    assert cli.main(["eval", str(run), "--split", "test"]) == 0  # the run's own downscale
    assert files.read_exr(run / "test" / "r_0_depth.exr")["Z"].shape == (8, 12)
    assert cli.main(["render", str(run), "--split", "test", "--downscale", "1", "--out", str(tmp_path / "full")]) == 0
    assert files.read_exr(tmp_path / "full" / "r_0_depth.exr")["Z"].shape == (16, 24)
    capsys.readouterr()
    assert cli.main(["train", str(sphere_dataset), "--out", str(run), "--resume", "--downscale", "2"]) == 2
    assert "drop --preset, --config and --downscale" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        cli.main(["train", str(sphere_dataset), "--out", str(tmp_path / "x"), "--downscale", "0"])
    assert cli.main(["train", str(sphere_dataset), "--out", str(tmp_path / "y"), "--downscale", "32"]) == 2
    assert "cannot be downscaled by 32" in capsys.readouterr().err
