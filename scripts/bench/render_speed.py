"""Render speed of a trained run: seconds per view, samples evaluated per ray and peak memory,
for the packed and the dense rendering path, with and without early termination, at several
chunk sizes, side by side in one process.

    .venv/bin/python scripts/bench/render_speed.py RUN [--split test] [--views 2] [--repeats 2]
        [--paths packed,dense] [--thresholds 0,1e-4] [--chunks 32768,131072] [--downscale N]
        [--set group.key=value ...] [--threads N]

For every (path, threshold, chunk) the first ``--views`` views are rendered ``--repeats``
times after one untimed render that compiles the kernels; the median seconds per view are
reported beside the samples the field evaluated per ray, the peak memory of the process so
far, and the largest difference of the image and depth to the first setting's. ``packed`` is
what ``render`` and ``eval`` use for a single-field model (mi_nerf.rendering.march, threshold
``sampling.render_threshold``), ``dense`` the training path (NeRFModel.__call__, threshold
``sampling.termination_threshold``). The last line printed is a JSON list of the settings.
"""

from __future__ import annotations

import json
import statistics
import time


def main() -> None:
    from mi_nerf import cli

    parser = cli.script_parser(__doc__, "config override of the loaded run")
    parser.add_argument("run")
    parser.add_argument("--split", default="test")
    parser.add_argument("--views", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--paths", default="packed,dense")
    parser.add_argument("--thresholds", default="0,1e-4")
    parser.add_argument("--chunks", default="32768,131072")
    parser.add_argument("--downscale", type=int)
    arguments = parser.parse_args()
    cli.use_backend(arguments)
    import numpy as np

    from mi_nerf import config as configuration
    from mi_nerf import memory
    from mi_nerf.data import splits
    from mi_nerf.data.rays import RayTable
    from mi_nerf.rendering import images
    from mi_nerf.training import checkpoint, run_folder

    model, stored, dataset = checkpoint.load_trained_model(arguments.run)
    downscale = arguments.downscale or run_folder.trained_downscale(arguments.run)
    split = splits.first_views(splits.load_split(dataset, arguments.split, with_depth=False, downscale=downscale),
                             arguments.views)
    table = RayTable(split)
    results, reference = [], None
    for path in arguments.paths.split(","):
        if path not in ("packed", "dense"):
            parser.error(f"--paths: unknown path {path!r} (packed, dense)")
        for threshold in (float(value) for value in arguments.thresholds.split(",")):
            key = "render_threshold" if path == "packed" else "termination_threshold"
            model.config = configuration.resolve(None, None, [*arguments.set, f"sampling.{key}={threshold}"],
                                                 base=stored)
            for chunk in (int(value) for value in arguments.chunks.split(",")):
                def render(index):
                    return images.render_view(model, table, index, split.intrinsics, chunk, packed=path == "packed")

                render(0)  # compiles the kernels
                seconds, rendered = [], []
                for _ in range(arguments.repeats):
                    for index in range(len(split)):
                        start = time.perf_counter()
                        rendered.append(render(index))
                        seconds.append(time.perf_counter() - start)
                samples = statistics.mean(image.samples_per_ray for image in rendered)
                if reference is None:
                    reference = rendered[0]
                result = {"path": path, "threshold": threshold, "chunk": chunk,
                          "seconds_per_view": statistics.median(seconds), "samples_per_ray": samples,
                          "peak_memory_gb": memory.peak_resident_gb(),
                          "colour_difference": float(np.abs(rendered[0].colour - reference.colour).max()),
                          "depth_difference": float(np.abs(rendered[0].z_depth - reference.z_depth).max())}
                results.append(result)
                print(f"{path}, threshold {threshold:g}, chunk {chunk}: {result['seconds_per_view']:.3f} s per "
                      f"{split.intrinsics.width}x{split.intrinsics.height} view, {samples:.1f} samples per ray, "
                      f"peak {result['peak_memory_gb']:.1f} GB, max difference colour "
                      f"{result['colour_difference']:.1e} depth {result['depth_difference']:.1e}", flush=True)
    print(json.dumps(results))


if __name__ == "__main__":
    main()
