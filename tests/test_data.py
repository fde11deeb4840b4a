"""Dataset validation: every bad input gives a one-line error through the CLI, no traceback."""

import json

import numpy as np
import pytest

from mi_nerf import cli
from mi_nerf.data import files

from support import run_cli_process


def edit_transforms(dataset, split, change):
    path = dataset / f"transforms_{split}.json"
    transforms = json.loads(path.read_text())
    change(transforms)
    path.write_text(json.dumps(transforms))


def set_matrix(value):
    def change(transforms):
        transforms["frames"][1]["transform_matrix"] = value
    return change


def drop_key(key, frame=None):
    def change(transforms):
        del (transforms if frame is None else transforms["frames"][frame])[key]
    return change


def shrink_image(dataset):
    files.write_png(dataset / "train" / "r_2.png", np.zeros((8, 8, 4), dtype=np.uint8))


def drop_depth_channel(dataset):
    depth = files.read_exr(dataset / "train" / "r_0_depth.exr")
    files.write_exr(dataset / "train" / "r_0_depth.exr", {"Z": depth["Z"]})


def corrupt_json(dataset):
    (dataset / "transforms_train.json").write_text('{"camera_angle_x": 0.69, "frames": [')


SCALED = [[2.0, 0.0, 0.0, 0.0], [0.0, 2.0, 0.0, 0.0], [0.0, 0.0, 2.0, 4.0], [0.0, 0.0, 0.0, 1.0]]
NAN = [[float("nan")] * 4] * 4
SINGULAR = [[0.0] * 4] * 3 + [[0.0, 0.0, 0.0, 1.0]]

BAD_INPUTS = {
    "missing transforms": (lambda d: (d / "transforms_val.json").unlink(), "no transforms_val.json"),
    "corrupt json": (corrupt_json, "transforms_train.json: not valid JSON"),
    "missing frames": (lambda d: edit_transforms(d, "train", drop_key("frames")), "missing key 'frames'"),
    "missing angle": (lambda d: edit_transforms(d, "test", drop_key("camera_angle_x")),
                      "missing key 'camera_angle_x'"),
    "missing file_path": (lambda d: edit_transforms(d, "train", drop_key("file_path", 2)),
                          "frame 2: missing key 'file_path'"),
    "missing matrix": (lambda d: edit_transforms(d, "train", drop_key("transform_matrix", 0)),
                       "frame 0: missing key 'transform_matrix'"),
    "nan matrix": (lambda d: edit_transforms(d, "train", set_matrix(NAN)), "frame 1: transform_matrix has non-finite"),
    "singular matrix": (lambda d: edit_transforms(d, "train", set_matrix(SINGULAR)), "not a rigid transform"),
    "scaled matrix": (lambda d: edit_transforms(d, "train", set_matrix(SCALED)), "not a rigid transform"),
    "3x3 matrix": (lambda d: edit_transforms(d, "train", set_matrix([[1, 0, 0]] * 3)), "must be 4x4"),
    "missing image": (lambda d: (d / "train" / "r_1.png").unlink(), "r_1.png: image file not found"),
    "corrupt image": (lambda d: (d / "train" / "r_1.png").write_bytes(b"not a png"), "r_1.png: cannot read image"),
    "image size": (shrink_image, "frame 2 (r_2.png) is 8x8 but frame 0 is 24x16"),
    "empty split": (lambda d: edit_transforms(d, "test", lambda t: t.update(frames=[])), "has no frames"),
    "missing depth": (lambda d: (d / "val" / "r_0_depth.exr").unlink(), "r_0_depth.exr: EXR file not found"),
    "depth channel": (drop_depth_channel, "r_0_depth.exr: EXR lacks channel(s) A"),
    "bad box": (lambda d: (d / "dataset.json").write_text('{"bounding_box": [[1, 1, 1], [0, 0, 0]]}'),
                "bounding_box must be"),
}


@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_bad_dataset_gives_a_one_line_error(dataset_copy, capsys, case):
    damage, message = BAD_INPUTS[case]
    damage(dataset_copy)
    assert cli.main(["inspect", str(dataset_copy)]) == 2
    captured = capsys.readouterr()
    assert captured.err.startswith("error: ") and captured.err.count("\n") == 1
    assert message in captured.err, captured.err


def test_valid_dataset_inspects_cleanly(sphere_dataset, capsys):
    assert cli.main(["inspect", str(sphere_dataset)]) == 0
    output = capsys.readouterr().out
    assert "train: 3 views, 24x16" in output and "with depth" in output


def test_missing_folder_through_a_real_process_has_no_traceback(tmp_path):
    result = run_cli_process(["inspect", tmp_path / "absent"], PYTHONWARNINGS="ignore")
    assert result.returncode == 2
    assert result.stderr.strip() == f"error: {tmp_path / 'absent'}: dataset folder not found"


def test_cameras_without_images_equal_the_loaded_split(sphere_dataset):
    from mi_nerf.data import splits

    camera_to_world, intrinsics = splits.load_cameras(sphere_dataset, "train")
    split = splits.load_split(sphere_dataset, "train", with_depth=False)
    np.testing.assert_array_equal(camera_to_world, split.camera_to_world)
    assert intrinsics == split.intrinsics and (intrinsics.width, intrinsics.height) == (24, 16)


def test_a_split_is_loaded_into_one_array_without_a_second_copy(make_dataset):
    """The images (and depth) are read straight into the split's arrays: the load's peak
    allocation is the arrays themselves plus one image's decoding, not the arrays twice."""
    import tracemalloc

    from mi_nerf.data import splits

    dataset = make_dataset("sphere", 48, 48, (12, 0, 1), spp=2)
    tracemalloc.start()
    try:
        split = splits.load_split(dataset, "train")
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    arrays = split.images.nbytes + split.depth.nbytes + split.depth_mask.nbytes
    assert split.images.shape == (12, 48, 48, 4) and split.images.dtype == np.float32
    assert peak < arrays + split.images.nbytes / 2, (peak, arrays)
