"""The viewer's frame times on a trained run: what ``mi-nerf view`` pays to load the run, its
first frame (cold kernels: what a new browser tab waits for), and the median time of square
frames at each of ``--sizes``, rendered as the viewer renders them (the packed renderer at the
first test camera, with the viewer's frame chunk), and the process's peak memory.

    .venv/bin/python scripts/bench/viewer_speed.py RUN [--sizes 256,800] [--repeats 3]
        [--depth expected] [--threads N]

The last line printed is a JSON record of the numbers.
"""

from __future__ import annotations

import json
import statistics
import time


def main() -> None:
    started = time.perf_counter()
    from mi_nerf import cli

    parser = cli.script_parser(__doc__, "unused: the run's own configuration is measured")
    parser.add_argument("run")
    parser.add_argument("--sizes", default="256,800", help="frame sides in pixels, comma-separated")
    parser.add_argument("--repeats", type=cli.positive_int, default=3)
    parser.add_argument("--depth", default="expected")
    arguments = parser.parse_args()
    cli.use_backend(arguments)

    from mi_nerf import memory
    from mi_nerf.rendering import images
    from mi_nerf.viewer import serve, session, viewpoints

    source = serve.run_source(arguments.run)
    loaded = time.perf_counter()
    camera = next((camera for camera in source.cameras if camera.split == "test"), source.cameras[0])
    fov = viewpoints.vertical_fov(camera.intrinsics)

    def frame(side: int) -> float:
        view = viewpoints.Viewpoint(camera.camera_to_world, fov, side, side)
        begun = time.perf_counter()
        images.render_camera(source.model, camera.camera_to_world, view.intrinsics(side), source.frame_chunk,
                             arguments.depth)
        return time.perf_counter() - begun

    first = frame(session.LEVELS[0])
    record = {"run": arguments.run, "frame_chunk": source.frame_chunk, "depth": arguments.depth,
              "load_seconds": loaded - started, "first_frame_seconds": first,
              "first_frame_side": session.LEVELS[0], "frames": {}}
    for side in (int(text) for text in arguments.sizes.split(",")):
        frame(side)  # compiles what this size needs
        times = [frame(side) for _ in range(arguments.repeats)]
        record["frames"][f"{side}x{side}"] = {"median_ms": 1000 * statistics.median(times),
                                             "all_ms": [round(1000 * value, 1) for value in times]}
        print(f"{side}x{side}: median {1000 * statistics.median(times):.0f} ms over {len(times)} frames", flush=True)
    record["peak_memory_gb"] = memory.peak_resident_gb()
    print(f"load {record['load_seconds']:.1f} s (imports included), first {session.LEVELS[0]} px frame "
          f"{1000 * first:.0f} ms, peak memory {record['peak_memory_gb']:.2f} GB")
    print(json.dumps(record))


if __name__ == "__main__":
    main()
