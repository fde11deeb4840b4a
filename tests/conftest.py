"""Shared fixtures: the LLVM backend, and tiny generated datasets (made once per test run)."""

import shutil

import pytest

from mi_nerf import backend

backend.use("llvm")


@pytest.fixture(scope="session")
def sphere_dataset(tmp_path_factory):
    """A 24x16 (non-square) dataset of the built-in `sphere` scene: 3 train, 1 val, 2 test views,
    and 4000 ground-truth surface points."""
    from mi_nerf.data import generate

    out = tmp_path_factory.mktemp("datasets") / "sphere"
    options = generate.GenerateOptions(scene="sphere", width=24, height=16, views=(3, 1, 2), spp=8,
                                       surface_points=4000, progress=False)
    generate.generate(options, out)
    return out


@pytest.fixture
def dataset_copy(sphere_dataset, tmp_path):
    """A private copy of `sphere_dataset` that a test may damage."""
    copy = tmp_path / "dataset"
    shutil.copytree(sphere_dataset, copy)
    return copy
