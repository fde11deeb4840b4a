"""Print how far one sized operation raised this process's resident memory, in bytes: its
peak (VmHWM, mi_nerf.memory.peak_resident_gb) less the resident memory just before it (after a tiny warm-up run), for tests/test_size_checks.py: ``python memory_probe.py KIND SIZE [DATASET [DOWNSCALE]]``, KIND one of

- generate: one view of SIZE x SIZE pixels at 1 spp, no surface points;
- surface: SIZE ground-truth surface points (one 8 px view);
- batch: SIZE rays drawn from DATASET's train split and put on the device;
- lattice: a mesh of an analytic sphere on a SIZE^3 lattice;
- load: DATASET's train split at 1 / DOWNSCALE;
- step: three training steps of the `surface` preset on SIZE rays of DATASET, every sample
  evaluated (no grid, no early termination, and the scene box widened to hold the cameras,
  so that every ray crosses it: :func:`every_ray_crossing`), in the preset's dense layout;
- packed-step: the same, packed (mi_nerf.rendering.packed);
- fast-step: the same for the `fast` preset, packed (its own layout).
"""

import json
import os
import shutil
import sys
import tempfile

import numpy as np

from mi_nerf import backend, memory


def resident_bytes() -> float:
    """This process's resident memory now (/proc/self/statm), in bytes."""
    with open("/proc/self/statm") as handle:
        return float(handle.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def warm_up(kind: str, dataset: str = "") -> None:
    """Run ``kind`` once at a tiny size (a load reads one image and one EXR), so that imports
    and compiled kernels are in place before the measurement."""
    if kind == "load":
        from mi_nerf.data import files

        files.read_png(f"{dataset}/train/r_0.png")
        files.read_exr(f"{dataset}/train/r_0_depth.exr")
    else:
        probe(kind, {"generate": 8, "surface": 100, "batch": 16, "lattice": 8, "step": 32, "packed-step": 32,
                     "fast-step": 32}[kind], dataset)


def probe(kind: str, size: int, dataset: str = "", downscale: int = 1) -> None:
    """Run operation ``kind`` of ``size`` (module docstring)."""
    if kind in ("generate", "surface"):
        from mi_nerf.data import generate

        side, points = (size, 0) if kind == "generate" else (8, size)
        generate.generate(generate.GenerateOptions("sphere", side, side, (1, 0, 0), 1, surface_points=points,
                                                   progress=False), tempfile.mkdtemp() + "/dataset")
    elif kind == "batch":
        import drjit as dr

        from mi_nerf.data import rays, splits

        table = rays.RayTable(splits.load_split(dataset, "train", with_depth=False))
        batch = table.gather(table.draw(size, np.random.default_rng(0)))
        dr.eval(batch.origins, batch.directions, batch.target)
    elif kind == "lattice":
        from mi_nerf.geometry import mesh

        mesh.extract_mesh(lambda points: 1.0 - np.linalg.norm(points, axis=1), np.array([[-1.0] * 3, [1.0] * 3]),
                          0.5, size)
    elif kind == "load":
        from mi_nerf.data import splits

        splits.load_split(dataset, "train", downscale=downscale)
    elif kind in STEPS:
        from mi_nerf.training import loop

        config = step_config(size, *STEPS[kind])
        loop.fit(loop.start(loop.load_training_data(dataset), config), [], until=lambda run: run.step >= 3)
    else:
        raise SystemExit(f"unknown probe {kind!r}")


def every_ray_crossing(dataset: str) -> str:
    """A copy of ``dataset`` whose scene box reaches twice the camera distance: the cameras lie
    inside it, so every ray crosses it and no sample is skipped as outside the box."""
    copy = os.path.join(tempfile.mkdtemp(), "dataset")
    shutil.copytree(dataset, copy)
    with open(os.path.join(copy, "dataset.json")) as handle:
        metadata = json.load(handle)
    reach = 2.0 * metadata["camera_distance"]
    metadata["bounding_box"] = [[-reach] * 3, [reach] * 3]
    with open(os.path.join(copy, "dataset.json"), "w") as handle:
        json.dump(metadata, handle)
    return copy


STEPS = {"step": (False, "surface"), "packed-step": (True, "surface"), "fast-step": (True, "fast")}
"""The step kinds: (packed, preset)."""


def step_config(rays: int, packed: bool = False, preset: str = "surface"):
    """``preset`` on ``rays`` rays a step, every sample evaluated (no grid, no early
    termination), no validation; ``packed``: trained packed, else in the dense layout."""
    from mi_nerf import config

    return config.resolve(preset, None, [f"sampling.rays_per_step={rays}", "sampling.termination_threshold=0",
                                            "sampling.grid_resolution=0", "logging.validate_every=0",
                                            f"sampling.packed={str(packed).lower()}"])


if __name__ == "__main__":
    backend.use("llvm")
    kind, data = sys.argv[1], sys.argv[3:4]
    if kind in STEPS:
        data = [every_ray_crossing(*data)]
    warm_up(kind, *data)
    before = resident_bytes()
    probe(kind, int(sys.argv[2]), *data, *map(int, sys.argv[4:5]))
    print(memory.peak_resident_gb() * memory.GB - before)
