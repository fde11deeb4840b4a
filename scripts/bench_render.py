"""Render speed of a trained run: seconds per view, samples evaluated per ray and peak memory,
with and without single-pass early termination and at several chunk sizes.

    .venv/bin/python scripts/bench_render.py RUN [--split test] [--views 2] [--repeats 2]
        [--thresholds 0,1e-4] [--chunks 8192,32768] [--downscale N] [--threads N]

For every (termination threshold, chunk) the first ``--views`` views are rendered
``--repeats`` times after one untimed render that compiles the kernels; the median seconds
per view are reported beside the samples the field evaluated per ray, and the largest
difference of the image and depth to the first setting's. The last line printed is a JSON
list of the settings.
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
    parser.add_argument("--thresholds", default="0,1e-4")
    parser.add_argument("--chunks", default="8192,32768")
    parser.add_argument("--downscale", type=int)
    arguments = parser.parse_args()
    cli.use_backend(arguments)
    import numpy as np

    from mi_nerf import checkpoint, data, evaluate, memory
    from mi_nerf import config as configuration
    from mi_nerf.rays import RayTable

    model, stored, dataset = checkpoint.load_trained_model(arguments.run)
    downscale = arguments.downscale or checkpoint.trained_downscale(arguments.run)
    split = data.first_views(data.load_split(dataset, arguments.split, with_depth=False, downscale=downscale),
                             arguments.views)
    table = RayTable(split)
    results, reference = [], None
    for threshold in (float(value) for value in arguments.thresholds.split(",")):
        model.config = configuration.resolve(None, None, [*arguments.set, f"sampling.termination_threshold={threshold}"],
                                             base=stored)
        for chunk in (int(value) for value in arguments.chunks.split(",")):
            evaluate.render_view(model, table, 0, split.intrinsics, chunk)  # compiles the kernels
            seconds, images = [], []
            for _ in range(arguments.repeats):
                for index in range(len(split)):
                    start = time.perf_counter()
                    images.append(evaluate.render_view(model, table, index, split.intrinsics, chunk))
                    seconds.append(time.perf_counter() - start)
            samples = statistics.mean(image.samples_per_ray for image in images)
            if reference is None:
                reference = images[0]
            result = {"threshold": threshold, "chunk": chunk, "seconds_per_view": statistics.median(seconds),
                      "samples_per_ray": samples, "peak_memory_gb": memory.peak_resident_gb(),
                      "colour_difference": float(np.abs(images[0].colour - reference.colour).max()),
                      "depth_difference": float(np.abs(images[0].z_depth - reference.z_depth).max())}
            results.append(result)
            print(f"threshold {threshold:g}, chunk {chunk}: {result['seconds_per_view']:.3f} s per "
                  f"{split.intrinsics.width}x{split.intrinsics.height} view, {samples:.1f} samples per ray, "
                  f"peak {result['peak_memory_gb']:.1f} GB, max difference colour {result['colour_difference']:.1e} "
                  f"depth {result['depth_difference']:.1e}", flush=True)
    print(json.dumps(results))


if __name__ == "__main__":
    main()
