"""SIGKILL at named points of every command (mi_nerf.errors.fault_point: ``MI_NERF_KILL_AT=NAME[:N]``
makes the process kill itself there), then the same command again: the kill leaves the state
before or a complete result, never a file that looks complete but is not, and the rerun
works and leaves no temporary behind. A full disk or a read-only folder while training keeps
the last good checkpoint and ends in one error line."""

import errno
import json
import signal

import numpy as np
import pytest
from support import TINY_TRAIN, run_cli, run_cli_captured, run_cli_process, snapshot, without_progress_bars

from mi_nerf.data import files
from mi_nerf.geometry import mesh, ply
from mi_nerf.training import checkpoint, run_folder

TINY_GENERATE = ["--res", "8", "--views", "2,1,1", "--spp", "1", "--surface-points", "100"]
SHORT_TRAIN = [*TINY_TRAIN, "--iters", "8", "--set", "logging.checkpoint_every=4", "--set", "logging.log_every=1"]


def killed(arguments, at):
    """Run ``mi-nerf arguments`` in a fresh process that SIGKILLs itself at point ``at``."""
    completed = run_cli_process(arguments, MI_NERF_KILL_AT=at)
    assert completed.returncode == -signal.SIGKILL, completed.stderr[-2000:]


def hidden(folder):
    """The hidden entries (temporaries, staging folders) of ``folder``."""
    return sorted(path.name for path in folder.iterdir() if path.name.startswith("."))


def everything_hidden(root):
    return sorted(str(path.relative_to(root)) for path in root.rglob(".*"))


@pytest.mark.parametrize("at", ["view:1", "write:3", "write:8"])
@pytest.mark.slow  # a killed process of its own: 1-4 s
def test_generate_killed_leaves_no_dataset_and_the_rerun_works(tmp_path, at):
    out = tmp_path / "data"
    arguments = ["generate", "sphere", "--out", out, *TINY_GENERATE]
    killed(arguments, at)
    assert not out.exists()
    assert run_cli(arguments) == 0
    assert (out / "dataset.json").exists() and everything_hidden(tmp_path) == []


@pytest.mark.slow  # a killed process of its own: 1-4 s
def test_generate_killed_between_the_renames_of_an_overwrite_gets_the_old_dataset_back(tmp_path):
    out = tmp_path / "data"
    arguments = ["generate", "sphere", "--out", out, *TINY_GENERATE]
    assert run_cli(arguments) == 0
    before = snapshot(out)
    killed([*arguments, "--overwrite", "--seed", "1"], "swap")
    assert not out.exists() and len(hidden(tmp_path)) == 2  # the old folder moved aside, the new one staged
    files.recover_directory(out)  # what the next generate does first
    assert snapshot(out) == before and hidden(tmp_path) == []
    assert run_cli([*arguments, "--overwrite", "--seed", "1"]) == 0
    assert everything_hidden(tmp_path) == []


def metrics_steps(run):
    return [record["step"] for record in run_folder.read_metrics(run) if "loss" in record]


@pytest.mark.parametrize("at", ["step:2", "write:2"])
@pytest.mark.slow  # a killed process of its own: 1-4 s
def test_train_killed_before_its_first_checkpoint_starts_again(sphere_dataset, tmp_path, at):
    run = tmp_path / "run"
    arguments = ["train", sphere_dataset, "--out", run, *SHORT_TRAIN]
    killed(arguments, at)
    assert not (run / run_folder.CHECKPOINT).exists()
    assert run_cli(arguments) == 0
    assert metrics_steps(run) == list(range(1, 9)) and hidden(run) == []


@pytest.mark.slow  # a killed process of its own: 1-4 s
def test_train_killed_writing_its_second_checkpoint_resumes_from_the_first(sphere_dataset, tmp_path):
    run = tmp_path / "run"
    arguments = ["train", sphere_dataset, "--out", run, *SHORT_TRAIN]
    killed(arguments, "write:3")  # config.json, the step-4 checkpoint, then the step-8 one
    assert int(checkpoint.read(run / run_folder.CHECKPOINT)["step"]) == 4 and len(hidden(run)) == 1
    assert run_cli(["train", sphere_dataset, "--out", run, "--resume"]) == 0
    assert int(checkpoint.read(run / run_folder.CHECKPOINT)["step"]) == 8
    assert metrics_steps(run) == list(range(1, 9)) and hidden(run) == []


@pytest.mark.slow  # a killed process of its own: 1-4 s
def test_train_killed_after_a_checkpoint_continues_when_the_same_command_is_rerun(sphere_dataset, tmp_path, capsys):
    run = tmp_path / "run"
    arguments = ["train", sphere_dataset, "--out", run, *SHORT_TRAIN]
    killed(arguments, "step:6")  # after the step-4 checkpoint
    assert int(checkpoint.read(run / run_folder.CHECKPOINT)["step"]) == 4
    status, out, _ = run_cli_captured(arguments, capsys)
    assert status == 0 and "continuing the run this same command started" in out
    assert int(checkpoint.read(run / run_folder.CHECKPOINT)["step"]) == 8
    assert metrics_steps(run) == list(range(1, 9)) and hidden(run) == []


def test_train_into_a_run_of_another_configuration_is_refused_and_changes_nothing(run_copy, sphere_dataset, capsys):
    before = snapshot(run_copy)
    status, _, error = run_cli_captured(["train", sphere_dataset, "--out", run_copy, *TINY_TRAIN, "--iters", "9"],
                                        capsys)
    assert status == 2 and "already holds a training run of another dataset or configuration" in error
    assert snapshot(run_copy) == before


@pytest.mark.parametrize("command, at", [("render", "view:1"), ("render", "write:2"), ("eval", "view:1"),
                                         ("eval", "write:1")])
@pytest.mark.slow  # a killed process of its own: 1-4 s
def test_render_and_eval_killed_leave_no_completion_file_and_the_rerun_works(trained_run, tmp_path, command, at):
    out = tmp_path / "out"
    arguments = [command, trained_run, "--out", out]
    killed(arguments, at)
    finished = "render.json" if command == "render" else "metrics.json"
    assert not (out / finished).exists()
    assert run_cli(arguments) == 0
    assert (out / finished).exists() and (out / "r_1.png").exists() and hidden(out) == []


@pytest.mark.slow  # a killed process of its own: 1-4 s
def test_mesh_and_mesh_eval_killed_while_writing_leave_nothing_and_the_rerun_works(trained_run, sphere_dataset,
                                                                                    tmp_path):
    mesh_path, report = tmp_path / "mesh.ply", tmp_path / "mesh.json"
    make_mesh = ["mesh", trained_run, "--out", mesh_path, "--resolution", "16"]
    killed(make_mesh, "write:1")
    assert not mesh_path.exists() and len(hidden(tmp_path)) == 1
    assert run_cli(make_mesh) == 0 and hidden(tmp_path) == []
    sphere = mesh.extract_mesh(lambda points: 1.0 - np.linalg.norm(points, axis=1),
                               np.array([[-1.2] * 3, [1.2] * 3]), 0.0, 24).mesh
    ply.write(mesh_path, sphere)
    score = ["mesh-eval", mesh_path, sphere_dataset, "--json", report]
    killed(score, "write:1")
    assert not report.exists()
    assert run_cli(score) == 0
    assert json.loads(report.read_text())["mesh_faces"] == len(sphere.faces) and hidden(tmp_path) == []


@pytest.mark.parametrize("at", ["frame:2", "write:8"])
@pytest.mark.slow  # a killed process of its own: 1-4 s
def test_render_path_killed_resumes_its_frames(trained_run, tmp_path, capsys, at):
    video = tmp_path / "orbit.mp4"
    arguments = ["render", trained_run, "--path", "orbit", "--frames", "3", "--out", video]
    killed(arguments, at)  # write:8: path.json and 3 x 2 frame pictures, then the video's temporary
    assert not video.exists()
    status, out, _ = run_cli_captured(arguments, capsys)
    assert status == 0 and video.exists() and "reused" in out
    assert everything_hidden(tmp_path) == []


@pytest.mark.parametrize("code", [errno.ENOSPC, errno.EROFS])
def test_a_full_disk_or_read_only_folder_while_training_keeps_the_last_good_checkpoint(
        sphere_dataset, tmp_path, capsys, monkeypatch, code):
    run = tmp_path / "run"
    arguments = ["train", sphere_dataset, "--out", run, *SHORT_TRAIN]
    saves = []
    original = np.savez

    def fail_the_second_save(handle, **arrays):
        saves.append(int(arrays["step"]))
        if len(saves) == 2:
            handle.write(b"half a checkpoint")
            raise OSError(code, "simulated", str(handle.name))
        return original(handle, **arrays)

    monkeypatch.setattr(np, "savez", fail_the_second_save)
    status, _, error = run_cli_captured(arguments, capsys)
    error = without_progress_bars(error)
    assert status == 2 and error.count("\n") == 1 and "Traceback" not in error, error
    assert error.startswith("error: ") and f"the last good checkpoint ({run / run_folder.CHECKPOINT}, step 4)" in error
    assert int(checkpoint.read(run / run_folder.CHECKPOINT)["step"]) == 4 and hidden(run) == []
    monkeypatch.setattr(np, "savez", original)
    assert run_cli(["train", sphere_dataset, "--out", run, "--resume"]) == 0
