"""What Mitsuba and Dr.Jit refuse of the user's input (a scene that fails to load or render,
an allocation that fails) ends in one ``error:`` line and exit 2, the library's message kept
for ``--debug``; a programming error still shows its traceback."""

import pytest
from support import TINY_TRAIN, assert_refused, run_cli, run_cli_captured

from mi_nerf import memory
from mi_nerf.geometry import field_functions
from mi_nerf.rendering import images
from mi_nerf.training import loop

ALLOCATION_FAILURE = "jit_malloc(): out of memory! Could not allocate 68719476736 bytes"
BROKEN_SCENE = "<scene version='3.0.0'><shape type='no_such_shape'/></scene>"


def failing(error):
    """A function that raises ``error``, whatever it is called with."""
    def fail(*arguments, **options):
        raise error
    return fail


def test_a_scene_mitsuba_cannot_load_is_one_line_and_debug_shows_mitsubas_traceback(tmp_path, capsys):
    scene = tmp_path / "broken.xml"
    scene.write_text(BROKEN_SCENE)
    arguments = ["generate", scene, "--out", tmp_path / "data"]
    assert_refused(capsys, arguments, "broken.xml: Mitsuba could not load this scene", tmp_path)
    status, _, error = run_cli_captured(["--debug", *arguments], capsys)
    assert status == 2 and "Traceback" in error and "no_such_shape" in error
    assert error.splitlines()[-1].startswith("error: ") and "The above exception was the direct cause" in error


def test_an_image_mitsuba_cannot_render_is_one_line(tmp_path, capsys, monkeypatch):
    """70,000 px squared (past the size check, told there is memory): Dr.Jit refuses the tensor."""
    monkeypatch.setattr(memory, "available_memory", lambda: 1e18)
    error = assert_refused(capsys, ["generate", "sphere", "--out", tmp_path / "data", "--res", "70000",
                                    "--views", "1,0,0", "--spp", "1", "--surface-points", "0"],
                           "sphere: Mitsuba could not render 70000x70000 at 1 spp: Tensor(): invalid size", tmp_path)
    assert error.rstrip().endswith("lower --res or --spp, or check the scene")
    assert list(tmp_path.iterdir()) == []


def test_a_failed_allocation_in_training_is_one_line(sphere_dataset, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(loop, "train_step", failing(RuntimeError(ALLOCATION_FAILURE)))
    assert_refused(capsys, ["train", sphere_dataset, "--out", tmp_path / "run", *TINY_TRAIN],
                   f"training step 1 of 256 rays: {ALLOCATION_FAILURE}; lower sampling.rays_per_step", sphere_dataset)


def test_a_programming_error_still_shows_its_traceback(sphere_dataset, tmp_path, monkeypatch):
    monkeypatch.setattr(loop, "train_step", failing(RuntimeError("drjit.gather(): unsupported type")))
    with pytest.raises(RuntimeError, match="unsupported type"):
        run_cli(["train", sphere_dataset, "--out", tmp_path / "run", *TINY_TRAIN])


def test_a_failed_allocation_while_rendering_is_one_line(trained_run, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(images, "render_view", failing(MemoryError()))
    assert_refused(capsys, ["render", trained_run, "--out", tmp_path / "images"], "rendering in chunks of",
                   trained_run)


def test_a_failed_allocation_while_meshing_is_one_line(trained_run, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(field_functions, "normalize_to_box", failing(RuntimeError(ALLOCATION_FAILURE)))
    assert_refused(capsys, ["mesh", trained_run, "--out", tmp_path / "mesh.ply", "--resolution", "8"],
                   f"evaluating the field at 65536 points at once: {ALLOCATION_FAILURE}; lower --chunk", trained_run)
    assert not (tmp_path / "mesh.ply").exists()
