"""Bad input at every entry point (through the CLI), faults, determinism and hard scenes.

Bad input: `train`, `render` and `eval` must exit with status 2 and one stderr line
starting ``error:`` that names the problem, without a traceback and without writing or
overwriting anything. (Dataset validation itself is tested through `inspect` in
test_data.py and generate's numbers in test_generate.py.)

Faults: a training run killed with SIGKILL resumes to the same losses; checkpoints are
written atomically; a non-finite loss or parameter stops training with a message naming
the step and keeps the last good checkpoint.
"""

import hashlib
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import drjit as dr
import numpy as np
import pytest
from support import TINY_TRAIN, assert_refused, run_cli

from mi_nerf import config, losses
from mi_nerf.backend import TensorXf
from mi_nerf.data import generate
from mi_nerf.training import checkpoint, loop, run_folder

# ------------------------------------------------------------------ helpers


def read_metrics(run):
    return [json.loads(line) for line in (run / run_folder.METRICS).read_text().splitlines()]


def temporaries(folder):
    return [path.name for path in Path(folder).iterdir() if path.name.startswith(".")]


# ------------------------------------------------------------------ bad input: train


def _corrupt_transforms(dataset):
    (dataset / "transforms_train.json").write_text('{"frames": [')


def _corrupt_image(dataset):
    (dataset / "train" / "r_1.png").write_bytes(b"\x89PNG truncated")


@pytest.mark.parametrize("damage, message", [
    (_corrupt_transforms, "transforms_train.json: not valid JSON"),
    (_corrupt_image, "r_1.png: cannot read image"),
])
def test_train_on_a_corrupt_dataset(dataset_copy, tmp_path, capsys, damage, message):
    damage(dataset_copy)
    assert_refused(capsys, ["train", dataset_copy, "--out", tmp_path / "out", *TINY_TRAIN], message, tmp_path)
    assert not (tmp_path / "out").exists()


BAD_TRAIN_OPTIONS = {
    "zero iters": (["--iters", "0"], "argument --iters: expected a positive integer, got 0"),
    "negative iters": (["--iters", "-5"], "argument --iters: expected a positive integer"),
    "negative iterations": (["--set", "optimisation.iterations=-1"], "iterations must be positive, got -1"),
    "zero samples": (["--set", "sampling.samples_coarse=0"], "samples_coarse must be positive, got 0"),
    "zero rays": (["--set", "sampling.rays_per_step=0"], "rays_per_step must be positive"),
    "negative fine samples": (["--set", "sampling.samples_fine=-2"], "samples_fine must be zero or positive"),
    "not a number": (["--set", "optimisation.learning_rate=fast"], "learning_rate must be float"),
    "unknown key": (["--set", "colour=red"], "unknown config key 'colour'"),
    "no value": (["--set", "iterations"], "expected group.key=value"),
    "unknown preset": (["--preset", "huge"], "unknown preset 'huge'"),
    "unknown backend": (["--backend", "metal"], "argument --backend: invalid choice: 'metal'"),
}


@pytest.mark.parametrize("case", sorted(BAD_TRAIN_OPTIONS))
def test_train_refuses_bad_options(sphere_dataset, tmp_path, capsys, case):
    options, message = BAD_TRAIN_OPTIONS[case]
    preset = [] if "--preset" in options else ["--preset", "tiny"]
    assert_refused(capsys, ["train", sphere_dataset, "--out", tmp_path / "out", *preset, *options], message,
                   tmp_path, sphere_dataset)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("text, message", [
    ("width = [\n", "not valid TOML"),
    ("widht = 3\n", "unknown config key 'widht'"),
    ("[field]\nwidth = 'wide'\n", "field.width must be int, got 'wide'"),
    ("[optimisation]\niterations = 0\n", "optimisation.iterations must be positive"),
    ("width = 32\n", "unknown config key 'width'; did you mean field.width?"),
])
def test_train_refuses_a_bad_config_file(sphere_dataset, tmp_path, capsys, text, message):
    path = tmp_path / "run.toml"
    path.write_text(text)
    arguments = ["train", sphere_dataset, "--out", tmp_path / "out", "--preset", "tiny", "--config", path]
    assert_refused(capsys, arguments, message, tmp_path)
    assert not (tmp_path / "out").exists()


def test_train_refuses_a_missing_dataset_or_config_file(tmp_path, sphere_dataset, capsys):
    assert_refused(capsys, ["train", tmp_path / "absent", "--out", tmp_path / "out", *TINY_TRAIN],
                   "absent: dataset folder not found", tmp_path)
    assert_refused(capsys, ["train", sphere_dataset, "--out", tmp_path / "out", "--config", tmp_path / "no.toml"],
                   "no.toml: config file not found", tmp_path)
    assert not (tmp_path / "out").exists()


def test_train_refuses_a_config_path_that_is_a_folder(sphere_dataset, tmp_path, capsys):
    assert_refused(capsys, ["train", sphere_dataset, "--out", tmp_path / "out", "--config", tmp_path],
                   str(tmp_path), tmp_path)


def test_train_refuses_an_output_folder_that_cannot_be_written(sphere_dataset, tmp_path, capsys):
    # Tests run as root, where a read-only folder is still writable: use a path under a file.
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    assert_refused(capsys, ["train", sphere_dataset, "--out", blocker / "run", *TINY_TRAIN, "--iters", "2"],
                   "cannot create the output folder", tmp_path)
    assert_refused(capsys, ["train", sphere_dataset, "--out", blocker, *TINY_TRAIN, "--iters", "2"],
                   "exists and is not a folder", tmp_path)
    assert blocker.read_text() == "not a folder"


def test_a_second_training_of_a_run_folder_is_refused_while_the_first_holds_it(sphere_dataset, run_copy, capsys):
    import fcntl

    held = os.open(run_copy, os.O_RDONLY)  # what a training in progress holds
    try:
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        assert_refused(capsys, ["train", sphere_dataset, "--out", run_copy, "--resume", "--iters", "6"],
                       "another process is training this run folder", run_copy)
    finally:
        os.close(held)
    assert run_cli(["train", sphere_dataset, "--out", run_copy, "--resume", "--iters", "6"]) == 0  # released


def test_resume_needs_a_run(sphere_dataset, tmp_path, capsys, trained_run):
    empty = tmp_path / "empty"
    empty.mkdir()
    for folder in (empty, tmp_path / "absent"):
        assert_refused(capsys, ["train", sphere_dataset, "--out", folder, "--resume"], "not a training run", tmp_path)
    assert not (tmp_path / "absent").exists()
    assert_refused(capsys, ["train", sphere_dataset, "--out", trained_run, "--resume", "--preset", "tiny"],
                   "drop --preset", trained_run)


def _truncate(path):
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def _empty(path):
    path.write_bytes(b"")


def _garbage(path):
    path.write_bytes(b"this is not a checkpoint" * 10)


def _drop(key):
    def damage(path):
        with np.load(path) as stored:
            arrays = {name: stored[name] for name in stored.files if name != key}
        with open(path, "wb") as handle:
            np.savez(handle, **arrays)
    return damage


CORRUPT_CHECKPOINTS = {
    "truncated": (_truncate, "cannot read checkpoint"),
    "empty": (_empty, "cannot read checkpoint"),
    "garbage": (_garbage, "cannot read checkpoint"),
    "no step": (_drop("step"), "checkpoint is incomplete (no 'step')"),
    "no moments": (_drop("adam_first/coarse.rgb.bias"), "checkpoint is incomplete (no 'adam_first/coarse.rgb.bias')"),
    "no parameter": (_drop("parameter/coarse.rgb.bias"), "checkpoint parameters do not match"),
}


@pytest.mark.parametrize("case", sorted(CORRUPT_CHECKPOINTS))
def test_resume_render_and_eval_refuse_a_corrupt_checkpoint(sphere_dataset, run_copy, tmp_path, capsys, case):
    damage, message = CORRUPT_CHECKPOINTS[case]
    damage(run_copy / run_folder.CHECKPOINT)
    entry_points = [["train", sphere_dataset, "--out", run_copy, "--resume", "--iters", "8"]]
    if case not in ("no step", "no moments"):  # render and eval need the parameters only
        entry_points += [["render", run_copy, "--split", "val"], ["eval", run_copy, "--split", "val"]]
    for arguments in entry_points:
        assert_refused(capsys, arguments, message, tmp_path)
    assert sorted(path.name for path in run_copy.iterdir()) == ["checkpoint.npz", "config.json", "metrics.jsonl"]


def test_resume_refuses_a_checkpoint_of_another_configuration(sphere_dataset, run_copy, tmp_path, capsys):
    stored = json.loads((run_copy / run_folder.CONFIG).read_text())
    (run_copy / run_folder.CONFIG).write_text(json.dumps({**stored, "field": {**stored["field"], "width": 8}}))
    assert_refused(capsys, ["train", sphere_dataset, "--out", run_copy, "--resume"],
                   "checkpoint parameters do not match this configuration", tmp_path)


# ------------------------------------------------------------------ bad input: render and eval


@pytest.mark.parametrize("command", ["render", "eval"])
def test_render_and_eval_refuse_a_folder_that_is_not_a_run(sphere_dataset, tmp_path, capsys, command):
    for folder in (sphere_dataset, tmp_path / "absent"):
        assert_refused(capsys, [command, folder], "not a training run", tmp_path, sphere_dataset)
    assert not (tmp_path / "absent").exists()


@pytest.mark.parametrize("command", ["render", "eval"])
def test_render_and_eval_refuse_a_broken_run_config(run_copy, tmp_path, capsys, command):
    stored = json.loads((run_copy / run_folder.CONFIG).read_text())
    for config_text, message in ((json.dumps({key: v for key, v in stored.items() if key != "dataset"}),
                                  "no 'dataset' path"),
                                 (json.dumps({**stored, "dataset": str(tmp_path / "moved")}),
                                  "moved: dataset folder not found"),
                                 ("{", "config.json: not valid JSON")):
        (run_copy / run_folder.CONFIG).write_text(config_text)
        assert_refused(capsys, [command, run_copy, "--split", "val"], message, tmp_path)


@pytest.mark.parametrize("command", ["render", "eval"])
def test_render_and_eval_refuse_an_output_folder_that_cannot_be_written(trained_run, tmp_path, capsys, command):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert_refused(capsys, [command, trained_run, "--split", "val", "--out", blocker / "out"],
                   "cannot create the output folder", tmp_path, trained_run)
    assert_refused(capsys, [command, trained_run, "--split", "val", "--out", blocker],
                   "exists and is not a folder", tmp_path, trained_run)


@pytest.mark.parametrize("arguments, message", [
    (["render", "RUN", "--chunk", "0"], "argument --chunk: expected a positive integer, got 0"),
    (["eval", "RUN", "--views", "0"], "argument --views: expected a positive integer, got 0"),
    (["eval", "RUN", "--split", "holdout"], "argument --split: invalid choice: 'holdout'"),
    (["render"], "the following arguments are required: run"),
    (["eval", "RUN", "--render-threshold", "1"], "argument --render-threshold: expected a number in [0, 1), got 1"),
    (["render", "RUN", "--render-threshold", "low"], "argument --render-threshold: expected a number in [0, 1), got 'low'"),
])
def test_render_and_eval_refuse_bad_options(trained_run, capsys, arguments, message):
    arguments = [trained_run if value == "RUN" else value for value in arguments]
    assert_refused(capsys, arguments, message, trained_run)


# ------------------------------------------------------------------ faults


@pytest.fixture(scope="module")
def small_dataset(make_dataset):
    """16 px `sphere`, 6 train views: the data of the fault and determinism runs."""
    return make_dataset("sphere", 16, 16, (6, 1, 1), spp=4)


FAULT_SETTINGS = [*TINY_TRAIN, "--iters", "60", "--set", "logging.checkpoint_every=10", "--set", "logging.log_every=5"]


def test_json_files_are_strict_json(tmp_path):
    # A view set without valid depth pixels has NaN metrics; the files must still parse as
    # strict JSON (no bare NaN), with null in their place.
    from mi_nerf.data import files

    files.write_json(tmp_path / "metrics.json", {"abs_rel": float("nan"), "values": [float("inf"), 1.5, (2.0, -math.inf)]})

    def refuse(constant):
        raise ValueError(f"non-standard JSON constant {constant}")

    parsed = json.loads((tmp_path / "metrics.json").read_text(), parse_constant=refuse)
    assert parsed == {"abs_rel": None, "values": [None, 1.5, [2.0, None]]}


@pytest.mark.slow
def test_sigkill_mid_training_then_resume_equals_an_uninterrupted_run(small_dataset, tmp_path, capsys):
    killed, whole = tmp_path / "killed", tmp_path / "whole"
    process = subprocess.Popen([sys.executable, "-m", "mi_nerf.cli", "train", str(small_dataset), "--out", str(killed),
                                *FAULT_SETTINGS], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                               env={**os.environ, "PYTHONWARNINGS": "ignore"})
    try:
        # Kill once the first checkpoint exists and a later step was logged, i.e. mid-way
        # between checkpoints, with a metrics tail the resumed run must drop.
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and process.poll() is None:
            lines = (killed / run_folder.METRICS).read_text().splitlines() if (killed / run_folder.METRICS).exists() else []
            if (killed / run_folder.CHECKPOINT).exists() and any('"step": 15' in line for line in lines):
                break
            time.sleep(0.002)
        process.send_signal(signal.SIGKILL)
    finally:
        process.wait()
    assert process.returncode == -signal.SIGKILL, f"the run ended (status {process.returncode}) before the kill"
    with np.load(killed / run_folder.CHECKPOINT) as stored:  # complete and readable, never half-written
        killed_step = int(stored["step"])
        assert all(np.all(np.isfinite(stored[key])) for key in stored.files if key.startswith("parameter/"))
    assert killed_step in (10, 20, 30, 40, 50)
    assert max(record["step"] for record in read_metrics(killed)) > killed_step
    # A writer killed inside atomic_path leaves its temporary behind, named with its process id: simulate one.
    (killed / f".checkpoint.npz.{process.pid}.dead1234.tmp.npz").write_bytes(b"PK\x03\x04 half a checkpoint")

    assert run_cli(["train", small_dataset, "--out", killed, "--resume"]) == 0
    assert run_cli(["train", small_dataset, "--out", whole, *FAULT_SETTINGS]) == 0
    capsys.readouterr()
    resumed, uninterrupted = read_metrics(killed), read_metrics(whole)
    assert [r["step"] for r in resumed] == [r["step"] for r in uninterrupted] == list(range(5, 65, 5))
    np.testing.assert_allclose([r["loss"] for r in resumed], [r["loss"] for r in uninterrupted], rtol=1e-4)
    with np.load(killed / run_folder.CHECKPOINT) as first, np.load(whole / run_folder.CHECKPOINT) as second:
        assert int(first["step"]) == int(second["step"]) == 60
    assert temporaries(killed) == [] and temporaries(whole) == []


def _poison_step(monkeypatch, step):
    """Make the loss of 0-based step ``step`` NaN, so its gradients (and then the parameters) are NaN."""
    original_mse, original_draw = losses.colour_mse, loop.draw_batch
    current = {}

    def draw_batch(run, index, rays):
        current["step"] = index
        return original_draw(run, index, rays)

    def colour_mse(colour, target):
        loss = original_mse(colour, target)
        return loss * float("nan") if current.get("step") == step else loss

    monkeypatch.setattr(loop, "draw_batch", draw_batch)
    monkeypatch.setattr(losses, "colour_mse", colour_mse)


@pytest.mark.parametrize("log_every, checkpoint_every, stop_step", [
    (5, 10, 15),  # the logged loss of step 15 is NaN: caught before any bad checkpoint
    (10, 5, 15),  # no log before the checkpoint of step 15: its parameters are NaN and it is refused
])
def test_non_finite_training_stops_naming_the_step_and_keeps_the_last_good_checkpoint(
        small_dataset, tmp_path, capsys, monkeypatch, log_every, checkpoint_every, stop_step):
    _poison_step(monkeypatch, 12)
    run = tmp_path / "run"
    status = run_cli(["train", small_dataset, "--out", run, *TINY_TRAIN, "--iters", "40",
                      "--set", f"logging.log_every={log_every}", "--set", f"logging.checkpoint_every={checkpoint_every}"])
    last_line = capsys.readouterr().err.strip().splitlines()[-1]
    assert status == 2
    assert last_line.startswith("error: training diverged") and f"at step {stop_step}" in last_line, last_line
    assert "last good checkpoint" in last_line
    with np.load(run / run_folder.CHECKPOINT) as stored:
        assert int(stored["step"]) == 10
        for key in stored.files:
            if key.startswith(("parameter/", "adam_first/", "adam_second/")):
                assert np.all(np.isfinite(stored[key])), key
    assert all(np.isfinite(record["loss"]) for record in read_metrics(run))
    assert temporaries(run) == []
    # The kept checkpoint resumes (the poison is gone), to the end.
    monkeypatch.undo()
    assert run_cli(["train", small_dataset, "--out", run, "--resume"]) == 0
    assert [r["step"] for r in read_metrics(run)][-1] == 40


def test_an_absurd_learning_rate_never_writes_a_broken_checkpoint(small_dataset, tmp_path, capsys):
    # lr = 1e6: Adam's steps are bounded by lr, colours are sigmoids, so the loss stays finite
    # (training just learns nothing); whatever happens, no checkpoint holds NaN.
    run = tmp_path / "run"
    status = run_cli(["train", small_dataset, "--out", run, *TINY_TRAIN, "--iters", "20", "--set", "optimisation.learning_rate=1e6",
                      "--set", "logging.checkpoint_every=5", "--set", "logging.log_every=5"])
    error = capsys.readouterr().err
    assert status == 0 or (status == 2 and "training diverged" in error)
    with np.load(run / run_folder.CHECKPOINT) as stored:
        assert all(np.all(np.isfinite(stored[key])) for key in stored.files if key.startswith("parameter/"))


# ------------------------------------------------------------------ determinism


def _train_losses(dataset, run, extra=()):
    settings = config.resolve("tiny", None, ["logging.validate_every=0", "optimisation.iterations=20", "logging.log_every=5", *extra])
    loop.train_in_folder(dataset, run, settings, progress=False)
    return [record["loss"] for record in read_metrics(run)]


def test_the_same_seed_gives_the_same_losses(small_dataset, tmp_path):
    first = _train_losses(small_dataset, tmp_path / "a", ["sampling.samples_fine=8"])
    second = _train_losses(small_dataset, tmp_path / "b", ["sampling.samples_fine=8"])
    other_seed = _train_losses(small_dataset, tmp_path / "c", ["sampling.samples_fine=8", "seed=1"])
    assert len(first) == 4
    # Not always bitwise: the adjoint of the field's bias broadcast is an atomic scatter-add
    # whose order varies between threads (see docs/robustness.md); measured <= 2e-7 here.
    np.testing.assert_allclose(second, first, rtol=1e-5)
    assert not np.allclose(other_seed, first, rtol=1e-3), "the seed must matter"


def test_deterministic_training_gives_bitwise_identical_losses(small_dataset, tmp_path):
    settings = ["sampling.samples_fine=8", "deterministic=true"]
    first = _train_losses(small_dataset, tmp_path / "a", settings)
    second = _train_losses(small_dataset, tmp_path / "b", settings)
    assert second == first
    with np.load(tmp_path / "a" / run_folder.CHECKPOINT) as one, np.load(tmp_path / "b" / run_folder.CHECKPOINT) as two:
        for key in one.files:
            if key.startswith("parameter/"):
                np.testing.assert_array_equal(one[key], two[key], err_msg=key)
    # ... and so are the images rendered from the two runs (the forward pass is reproducible).
    rendered = [_render_first_view(small_dataset, tmp_path / run) for run in ("a", "b")]
    for key in ("colour", "opacity", "z_depth"):
        assert np.any(getattr(rendered[0], key) != 0), key
        np.testing.assert_array_equal(getattr(rendered[0], key), getattr(rendered[1], key), err_msg=key)


def _render_first_view(dataset, run):
    from mi_nerf.data import splits
    from mi_nerf.data.rays import RayTable
    from mi_nerf.rendering import images

    model, settings, _ = checkpoint.load_trained_model(run)
    split = splits.load_split(dataset, "test")
    return images.render_view(model, RayTable(split), 0, split.intrinsics, settings.chunk)


def test_compositing_gradients_are_bitwise_reproducible():
    # 4096 rays x 96 samples: large enough to be split between threads. The colour is
    # composited without dr.tile, whose scatter-add adjoint summed in a varying order.
    from mi_nerf.rendering import compositing

    generator = np.random.default_rng(0)
    weights = generator.uniform(size=(4096, 96)).astype(np.float32) / 96
    colours = generator.uniform(size=(3, 4096 * 96)).astype(np.float32)
    gradients = []
    for _ in range(3):
        weight_tensor = TensorXf(weights)
        dr.enable_grad(weight_tensor)
        colour = compositing.composite_colour(weight_tensor, TensorXf(colours))
        dr.backward(dr.sum(dr.square(colour) * 0.37, axis=None))
        gradients.append(weight_tensor.grad.numpy())
    assert np.any(gradients[0] != 0)
    for gradient in gradients[1:]:
        np.testing.assert_array_equal(gradient, gradients[0])


def test_one_thread_gives_bitwise_identical_gradients(small_dataset, tmp_path):
    # The remaining non-determinism is the order of atomic adds between threads: with one
    # thread, two evaluations of the same step agree to the bit.
    settings = config.resolve("tiny", None, ["logging.validate_every=0", "sampling.samples_fine=8"])
    run = loop.start(loop.load_training_data(small_dataset), settings)
    table = run.training.table
    threads = dr.thread_count()
    dr.set_thread_count(1)
    try:
        gradients = []
        for _ in range(2):
            batch = table.gather(table.draw(settings.sampling.rays_per_step, np.random.default_rng(0)))
            output = run.sync_model()(batch, rng=dr.rng(seed=5))
            loss = losses.colour_mse(output.coarse.colour, batch.target) + losses.colour_mse(output.fine.colour,
                                                                                                batch.target)
            dr.backward(loss)
            gradients.append({name: value.grad.numpy().copy() for name, value in run.optimizer.items()})
            for value in run.optimizer.values():
                dr.clear_grad(value)
    finally:
        dr.set_thread_count(threads)
    for name in gradients[0]:
        assert np.any(gradients[0][name] != 0), name
        np.testing.assert_array_equal(gradients[1][name], gradients[0][name], err_msg=name)


@pytest.mark.slow
def test_generate_twice_gives_identical_files(tmp_path):
    digests = []
    for name in ("a", "b"):
        out = tmp_path / name
        generate.generate(generate.GenerateOptions("blocks", 16, 16, (2, 1, 1), spp=4, progress=False), out)
        digests.append({path.relative_to(out).as_posix(): hashlib.sha256(path.read_bytes()).hexdigest()
                        for path in sorted(out.rglob("*")) if path.is_file() and path.name != "dataset.json"})
        info = json.loads((out / "dataset.json").read_text())
        info.pop("seconds_per_view_median")
        digests[-1]["dataset.json"] = info
    assert len(digests[0]) == 1 + 3 + 4 * 2 + 1  # dataset.json, 3 transforms, 4 views x (PNG, EXR), surface.npz
    assert digests[0] == digests[1]


# ------------------------------------------------------------------ hard scenes


@pytest.mark.slow
@pytest.mark.parametrize("scene", ["glass", "wires", "plant"])
def test_short_training_on_hard_scenes_stays_finite(make_dataset, tmp_path, scene):
    dataset = make_dataset(scene, 16, 16, (6, 1, 1), spp=4)
    settings = config.resolve("tiny", None, ["optimisation.iterations=20", "logging.log_every=5", "logging.validate_every=10", "sampling.samples_fine=8"])
    loop.train_in_folder(dataset, tmp_path / "run", settings, progress=False)
    records = read_metrics(tmp_path / "run")
    losses = [record["loss"] for record in records if "loss" in record]
    assert len(losses) == 4 and all(np.isfinite(losses))
    assert all(np.isfinite(record["val_psnr"]) for record in records if "val_psnr" in record)
    with np.load(tmp_path / "run" / run_folder.CHECKPOINT) as stored:
        assert all(np.all(np.isfinite(stored[key])) for key in stored.files if key.startswith("parameter/"))
