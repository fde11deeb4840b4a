"""The scene-sized model rule: frequencies and samples from the box and the pixel footprint."""

import numpy as np

from mi_nerf import config
from mi_nerf.data import cameras
from mi_nerf.training import loop, sizing


def blocks_like(width):
    box = np.array([[-1.02, -1.02, -0.77], [1.02, 1.02, 0.83]])
    intrinsics = cameras.Intrinsics.from_fov_x(width, width, 0.6911112070083618)
    poses = cameras.orbit_poses(8, box.mean(axis=0), 5.1157, "z")
    return box, poses, intrinsics


def test_the_documented_example():
    box, poses, intrinsics = blocks_like(100)
    assert abs(sizing.pixel_footprint(box, poses, intrinsics) - 5.1157 / intrinsics.fx) < 1e-9
    assert sizing.scene_sized_settings(box, poses, intrinsics, double=True) == {
        "position_frequencies": 5, "samples_coarse": 24, "samples_fine": 48, "hash_finest_resolution": 56,
        "hash_table_log2": 15}
    assert sizing.scene_sized_settings(*blocks_like(200), double=True) == {
        "position_frequencies": 6, "samples_coarse": 48, "samples_fine": 96, "hash_finest_resolution": 111,
        "hash_table_log2": 17}
    at_800 = sizing.scene_sized_settings(*blocks_like(800), double=False)
    assert (at_800["hash_finest_resolution"], at_800["hash_table_log2"]) == (444, 19)


def test_finest_band_spans_at_least_two_pixels_and_the_next_would_not():
    for width in (32, 100, 200, 400, 800):
        box, poses, intrinsics = blocks_like(width)
        footprint = sizing.pixel_footprint(box, poses, intrinsics)
        settings = sizing.scene_sized_settings(box, poses, intrinsics, double=False)
        period = 2.04 / 2 ** (settings["position_frequencies"] - 1)
        assert period >= 2 * footprint and period / 2 < 2 * footprint
        assert settings["samples_fine"] == 0 and settings["samples_coarse"] * footprint >= 3.31


def test_training_applies_the_rule(sphere_dataset, tmp_path):
    settings = config.resolve("tiny", None, ["sampling.size_to_scene=true"])
    run = loop.start(loop.load_training_data(sphere_dataset), settings)
    split = run.training.split
    expected = sizing.scene_sized_settings(run.training.bounds.box, split.camera_to_world, split.intrinsics, False)
    assert run.config.field.position_frequencies == expected["position_frequencies"]
    assert run.config.sampling.samples_coarse == expected["samples_coarse"]
