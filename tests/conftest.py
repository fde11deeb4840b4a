"""Shared fixtures: the LLVM backend, and tiny generated datasets (each made once per test run).

Helpers that are not fixtures (running the CLI and the scripts, short training options) are
in support.py."""

import shutil

import pytest
from support import TINY_SURFACE, TINY_TRAIN, run_cli

from mi_nerf import backend

backend.use("llvm")


@pytest.fixture(scope="session")
def make_dataset(tmp_path_factory):
    """``make_dataset(scene, width, height, views, spp, surface_points=0, **options)``: the folder
    of a dataset generated with those mi_nerf.data.generate.GenerateOptions (no progress bar).

    Each distinct set of options is generated once per test run and shared: tests must not
    change the folder (copy it first, as ``dataset_copy`` does)."""
    from mi_nerf.data import generate

    made = {}

    def make(scene, width, height, views, spp, surface_points=0, **options):
        key = (scene, width, height, tuple(views), spp, surface_points, tuple(sorted(options.items())))
        if key not in made:
            out = tmp_path_factory.mktemp("datasets") / f"{scene}-{width}x{height}"
            generate.generate(generate.GenerateOptions(scene, width, height, tuple(views), spp,
                                                       surface_points=surface_points, progress=False, **options), out)
            made[key] = out
        return made[key]

    return make


@pytest.fixture(scope="session")
def sphere_dataset(make_dataset):
    """A 24x16 (non-square) dataset of the built-in `sphere` scene: 3 train, 1 val, 2 test views,
    and 4000 ground-truth surface points."""
    return make_dataset("sphere", 24, 16, (3, 1, 2), spp=8, surface_points=4000)


@pytest.fixture
def dataset_copy(sphere_dataset, tmp_path):
    """A private copy of `sphere_dataset` that a test may damage."""
    copy = tmp_path / "dataset"
    shutil.copytree(sphere_dataset, copy)
    return copy


@pytest.fixture(scope="session")
def trained_run(sphere_dataset, tmp_path_factory):
    """A tiny run (4 steps) on `sphere_dataset`; tests copy it (`run_copy`) before damaging it."""
    run = tmp_path_factory.mktemp("robust") / "run"
    assert run_cli(["train", sphere_dataset, "--out", run, *TINY_TRAIN, "--iters", "4"]) == 0
    return run


@pytest.fixture(scope="session")
def surface_run(sphere_dataset, tmp_path_factory):
    """A tiny sdf run (6 steps of the shrunk surface preset) on `sphere_dataset`; tests must not change it."""
    run = tmp_path_factory.mktemp("surface") / "run"
    assert run_cli(["train", sphere_dataset, "--out", run, *TINY_SURFACE, "--iters", "6"]) == 0
    return run


@pytest.fixture
def run_copy(trained_run, tmp_path):
    """A private copy of `trained_run` that a test may damage."""
    copy = tmp_path / "run"
    shutil.copytree(trained_run, copy)
    return copy


def pytest_collection_modifyitems(config, items):
    """Benchmarks run only when a ``-m`` expression names them. pytest keeps the last ``-m``
    only, so ``-m "not slow"`` replaces pyproject's ``-m 'not benchmark'``: without this it
    would run the benchmarks too."""
    if "benchmark" in (config.option.markexpr or ""):
        return
    benchmarks = [item for item in items if item.get_closest_marker("benchmark")]
    if benchmarks:
        config.hook.pytest_deselected(items=benchmarks)
        items[:] = [item for item in items if not item.get_closest_marker("benchmark")]
