"""Every size a user can type is checked before work starts (mi_nerf.memory's estimates):
what cannot fit is refused in one line and nothing is written, sizes that are legal but
pointless are warned about in one line, and each estimate is pinned against a measured peak."""

import subprocess
import sys
from pathlib import Path

import pytest
from support import TINY_TRAIN, assert_refused, run_cli_captured

from mi_nerf import memory

PROBE = Path(__file__).with_name("memory_probe.py")
HUGE = str(10**11)


@pytest.fixture
def little_memory(monkeypatch):
    """The machine has 2 GB available, whatever it really has."""
    monkeypatch.setattr(memory, "available_memory", lambda: 2e9)


GENERATE_CASES = {
    "resolution": (["--res", "200000"], "generating 1 views of 200000x200000"),
    "views": (["--views", "100000000,0,0"], "generating 100000000 views"),
    "surface points": (["--surface-points", HUGE], f"with {HUGE} surface points"),
}


@pytest.mark.parametrize("case", sorted(GENERATE_CASES))
def test_generate_refuses_sizes_that_cannot_fit(tmp_path, capsys, case):
    options, message = GENERATE_CASES[case]
    base = ["--views", "1,0,0", "--surface-points", "0"]
    error = assert_refused(capsys, ["generate", "sphere", "--out", tmp_path / "data", *base, *options], message,
                           tmp_path)
    assert "GB is available; lower --res, --views or --surface-points" in error
    assert list(tmp_path.iterdir()) == []


TRAIN_CASES = {
    "rays per step": (["--set", "sampling.rays_per_step=400000000"], "training 400000000 rays a step"),
    "grid resolution": (["--set", "sampling.grid_resolution=2000"], "lower sampling.rays_per_step, sampling.grid"),
    "hash table": (["--set", "field.kind=hash", "--set", "field.table_size_log2=24"], "GB is available"),
    "downscale": (["--downscale", "1000"], "cannot be downscaled by 1000; use a --downscale of at most 16"),
}


@pytest.mark.parametrize("case", sorted(TRAIN_CASES))
def test_train_refuses_sizes_that_cannot_fit(sphere_dataset, tmp_path, capsys, little_memory, case):
    options, message = TRAIN_CASES[case]
    assert_refused(capsys, ["train", sphere_dataset, "--out", tmp_path / "run", *TINY_TRAIN, *options], message,
                   tmp_path, sphere_dataset)
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("option, key, rays", [
    ("sampling.rays_per_step=4000", "rays_per_step", 4000),
    # With the samples-per-step rule a step may draw up to max_rays_per_step rays (default 16384).
    ("sampling.samples_per_step=4096", "max_rays_per_step", 16384),
], ids=["rays-per-step", "ray-ceiling-of-the-samples-rule"])
def test_train_warns_about_a_step_larger_than_the_dataset(sphere_dataset, tmp_path, capsys, option, key, rays):
    status, _, error = run_cli_captured(["train", sphere_dataset, "--out", tmp_path / "run", *TINY_TRAIN,
                                         "--iters", "1", "--set", option], capsys)
    assert status == 0, error
    warnings = [line for line in error.splitlines() if line.startswith("warning:")]
    assert warnings == [f"warning: sampling.{key}={rays} is more than the 1152 training pixels: each step "
                        "draws every pixel many times over; lower it to at most 1152"]


@pytest.mark.parametrize("arguments, message", [
    (["render", "--path", "orbit", "--frames", HUGE], f"rendering {HUGE} path frames"),
    (["render", "--downscale", "1000"], "cannot be downscaled by 1000"),
    (["eval", "--downscale", "1000"], "cannot be downscaled by 1000"),
    (["mesh", "--resolution", "100000"], "a mesh at resolution 100000"),
    (["mesh", "--resolution", "256", "--chunk", str(10**9)], "in chunks of 1000000000 points"),
])
def test_commands_on_a_run_refuse_sizes_that_cannot_fit(trained_run, tmp_path, capsys, arguments, message):
    command, *options = arguments
    out = {"render": tmp_path / "video.mp4" if "--path" in options else tmp_path / "images",
           "eval": tmp_path / "scores", "mesh": tmp_path / "mesh.ply"}[command]
    assert_refused(capsys, [command, trained_run, "--out", out, *options], message, tmp_path, trained_run)


def test_mesh_eval_refuses_more_samples_than_fit(sphere_dataset, tmp_path, capsys):
    mesh = tmp_path / "mesh.ply"
    mesh.write_bytes(b"not read: the size check comes first")
    assert_refused(capsys, ["mesh-eval", mesh, sphere_dataset, "--json", tmp_path / "mesh.json", "--samples", HUGE],
                   f"scoring {HUGE} mesh samples against 4000 surface points", tmp_path, sphere_dataset)


@pytest.mark.parametrize("command", ["render", "eval"])
def test_a_chunk_larger_than_a_view_is_warned_about(trained_run, tmp_path, capsys, command):
    status, _, error = run_cli_captured([command, trained_run, "--out", tmp_path / "out", "--views", "1",
                                         "--chunk", HUGE], capsys)
    assert status == 0, error
    assert f"warning: --chunk {HUGE} is more than the 384 pixels of a view; a view renders in one chunk" in error


def test_a_mesh_chunk_larger_than_the_lattice_is_warned_about(trained_run, tmp_path, capsys):
    status, _, error = run_cli_captured(["mesh", trained_run, "--out", tmp_path / "mesh.ply", "--resolution", "8",
                                         "--chunk", "1000", "--threshold", "0.001"], capsys)
    assert "warning: --chunk 1000 is more than the 512 lattice points; the lattice is evaluated in one chunk" in error


def measured_growth(*arguments) -> float:
    """The bytes tests/memory_probe.py's operation raised its resident memory by, in a fresh process."""
    completed = subprocess.run([sys.executable, str(PROBE), *map(str, arguments)], capture_output=True, text=True,
                               timeout=120)
    assert completed.returncode == 0, completed.stderr[-2000:]
    return float(completed.stdout.split()[-1])


PINS = {  # kind: (size, items of that size, bytes an item by the estimate)
    "generate": (768, 768 * 768, memory.GENERATE_BYTES_PER_PIXEL),
    "surface": (2_000_000, 2_000_000, memory.SURFACE_BYTES_PER_POINT),
    "batch": (2_000_000, 2_000_000, memory.BATCH_BYTES_PER_RAY),
    "lattice": (256, 256**3, memory.LATTICE_BYTES_PER_POINT),
}


@pytest.mark.slow
@pytest.mark.parametrize("kind", sorted(PINS))
def test_estimates_are_within_2x_of_the_measured_growth(sphere_dataset, kind):
    """The estimate is within 2x (0.5x to 2x) of the growth of the measured peak over the
    memory before the operation."""
    size, items, per_item = PINS[kind]
    estimated, growth = per_item * items, measured_growth(kind, size, sphere_dataset)
    assert 0.5 <= estimated / growth <= 2.0, (estimated, growth)


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["step", "packed-step", "fast-step"])
def test_the_step_estimate_covers_the_measured_growth_within_2x(sphere_dataset, kind):
    """An sdf step runs its geometry at seven points a sample; a packed step keeps as much as a
    dense one. Measured at 1024 rays on the 24 px sphere, every ray crossing the box: `surface`
    dense and packed 0.78 GB against 0.81 GB estimated, `fast` packed 0.38 against 0.45 GB (the
    packed estimates were 0.38 and 0.21 GB when the plan took a packed step for smaller)."""
    from memory_probe import STEPS, step_config

    estimated = memory.step_bytes_per_ray(step_config(1024, *STEPS[kind])) * 1024
    growth = measured_growth(kind, 1024, sphere_dataset)
    # The plan sizes micro-batches by this estimate: it may be generous, not short.
    assert 0.9 <= estimated / growth <= 2.0, (estimated, growth)


@pytest.mark.slow
@pytest.mark.parametrize("downscale", [1, 4])
def test_the_loading_estimate_is_within_2x_of_the_measured_growth(make_dataset, downscale):
    """Loading 8 views of 384 px (with depth) at 1 / downscale, within 2x (measured 57 MB against
    66 MB at downscale 1, 127 MB against 142 MB at 4)."""
    dataset = make_dataset("sphere", 384, 384, (8, 0, 1), 1)
    estimated, growth = memory.loading_bytes(8, 384, 384, downscale), measured_growth("load", 0, dataset, downscale)
    assert 0.5 <= estimated / growth <= 2.0, (estimated, growth)
