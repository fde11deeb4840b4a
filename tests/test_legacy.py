"""Run folders written before the config was nested (flat config.json: depth, gamma,
step_size, hash_*, field = 'nerf' | 'hash') still load, render and resume.

tests/data/legacy/{mlp,hash} were written by mi_nerf at commit da6bab8 (`mi-nerf train`
with the tiny preset + 8 fine samples, and a shrunken fast preset, on a 16 px sphere)."""

import json
import shutil
from pathlib import Path

import pytest

from mi_nerf.training import run_folder
from mi_nerf import cli, config

LEGACY = Path(__file__).parent / "data" / "legacy"


@pytest.fixture
def legacy_run(sphere_dataset, tmp_path, request):
    folder = tmp_path / request.param
    shutil.copytree(LEGACY / request.param, folder)
    stored = json.loads((folder / run_folder.CONFIG).read_text())
    (folder / run_folder.CONFIG).write_text(json.dumps({**stored, "dataset": str(sphere_dataset)}))
    return folder


@pytest.mark.parametrize("legacy_run", ["mlp"], indirect=True)
def test_a_flat_mlp_config_maps_to_the_nested_one(legacy_run):
    stored, _ = run_folder.open_run(legacy_run)
    expected = config.resolve("tiny", None, ["optimisation.iterations=4", "logging.validate_every=0",
                                             "sampling.samples_fine=8"])
    assert stored == expected


@pytest.mark.parametrize("legacy_run", ["hash"], indirect=True)
def test_a_flat_hash_config_keeps_only_what_applied(legacy_run):
    stored, _ = run_folder.open_run(legacy_run)
    field = stored.field
    assert field.kind == "hash" and (field.levels, field.table_size_log2, field.finest_resolution) == (4, 10, 256)
    assert (field.hidden_width, field.colour_width) == (16, 16)  # the old `width` set both
    assert (stored.optimisation.lr_decay, stored.optimisation.decay_steps) == (0.1, 3000)
    assert (stored.sampling.grid_resolution, stored.sampling.rays_per_step) == (8, 32)


@pytest.mark.parametrize("legacy_run", ["mlp", "hash"], indirect=True)
def test_a_legacy_run_renders_and_resumes(legacy_run, tmp_path):
    assert cli.main(["render", str(legacy_run), "--split", "val", "--out", str(tmp_path / "val")]) == 0
    assert (tmp_path / "val" / "r_0_depth.exr").exists()
    steps = {"mlp": 6, "hash": 3}[legacy_run.name]
    dataset = json.loads((legacy_run / run_folder.CONFIG).read_text())["dataset"]
    assert cli.main(["train", dataset, "--out", str(legacy_run), "--resume", "--iters", str(steps)]) == 0
    resumed, _ = run_folder.open_run(legacy_run)
    assert resumed.optimisation.iterations == steps
    assert "field" in json.loads((legacy_run / run_folder.CONFIG).read_text())  # rewritten in the nested form


# Parameters of deterministic runs made at commit 6bb976a, before the modules moved into
# subpackages (the tiny preset; a shrunken fast preset at one thread, since the hash grid's
# gradient is a scatter-add whose order varies between threads), on the same 16 px data.
# They were bitwise equal on the machine that made them. Dr.Jit compiles for the CPU it runs
# on, and another vector width sums its reductions in another order: on an AVX-512 EPYC the
# parameters differed from them by rounding only, at most 1.2e-7 (absolute, hash table) and
# 6e-8 (MLP weights). A change to the training itself moves them by orders of magnitude more.
PARAMETER_TOLERANCE = {"atol": 1e-5, "rtol": 1e-4}
BEFORE_LAYERS = Path(__file__).parent / "data" / "before-layers"
BEFORE_LAYERS_RUNS = {
    "mlp": ("tiny", 2, ["optimisation.iterations=20", "sampling.samples_fine=8"]),
    "hash": ("fast", 1, ["optimisation.iterations=12", "field.levels=4", "field.table_size_log2=10",
                         "field.hidden_width=16", "field.colour_width=16", "sampling.grid_resolution=8",
                         "sampling.rays_per_step=64",
                         # The preset's 32 warm-up samples came after these parameters were pinned.
                         "sampling.warmup_samples=0"]),
}


@pytest.mark.slow
@pytest.mark.parametrize("name", sorted(BEFORE_LAYERS_RUNS))
def test_a_deterministic_run_trains_to_the_parameters_of_before_the_move(name, tmp_path):
    import drjit as dr
    import numpy as np

    from mi_nerf.data import generate
    from mi_nerf.training import loop

    dataset = tmp_path / "sphere16"
    generate.generate(generate.GenerateOptions("sphere", 16, 16, (6, 1, 1), spp=4, surface_points=0, progress=False),
                      dataset)
    preset, threads, settings = BEFORE_LAYERS_RUNS[name]
    resolved = config.resolve(preset, None, ["logging.validate_every=0", "deterministic=true", *settings])
    previous = dr.thread_count()
    dr.set_thread_count(threads)
    try:
        loop.train_in_folder(dataset, tmp_path / "run", resolved, progress=False)
    finally:
        dr.set_thread_count(previous)
    with np.load(BEFORE_LAYERS / f"{name}.npz") as before, np.load(tmp_path / "run" / run_folder.CHECKPOINT) as now:
        assert sorted(before.files) == sorted(key for key in now.files if key.startswith("parameter/"))
        for key in before.files:
            np.testing.assert_allclose(now[key], before[key], err_msg=key, **PARAMETER_TOLERANCE)
