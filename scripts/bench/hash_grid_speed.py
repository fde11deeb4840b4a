"""The hash grid's encoding, mi_nerf's one pass over the levels against ``drjit.nn.HashGridEncoding``, side by side.

    .venv/bin/python scripts/bench/hash_grid_speed.py [--points 2048,16384,131072] [--repeats 7]
        [--set field.key=value ...] [--threads N]

For each batch of N random points, with the ``fast`` preset's grid (``--set field.levels=8`` etc.
change it), it times both encodings from the call to the evaluated result, alternating them
in every repeat: ``forward`` (the features, as a render evaluates them) and ``backward`` (the
features, a weighted sum of them and the table's gradient, as a training step). Each call is
traced anew, as in a training step, so the times include Dr.Jit's tracing and autodiff
bookkeeping; kernels are compiled by one untimed call of each first. It checks that the
two give the same features, bit for bit. Medians in ms; the last line printed is one JSON object.
"""

from __future__ import annotations

import json
import statistics
import time


def main() -> None:
    from mi_nerf import cli

    parser = cli.script_parser(__doc__, "field config override (field.levels=8, ...)")
    parser.add_argument("--points", default="2048,16384,131072")
    parser.add_argument("--repeats", type=int, default=7)
    arguments = parser.parse_args()
    cli.use_backend(arguments)
    import drjit as dr
    import numpy as np

    from mi_nerf import backend
    from mi_nerf import config as configuration
    from mi_nerf.fields.hash_field import hash_grid

    field = configuration.resolve("fast", None, arguments.set).field
    grid = hash_grid(field)
    encoding = dr.nn.HashGridEncoding(
        backend.Float, 3, n_levels=field.levels, n_features_per_level=field.features_per_level,
        hashmap_size=2**field.table_size_log2, base_resolution=field.base_resolution,
        per_level_scale=field.per_level_scale)
    generator = np.random.default_rng(0)
    table = backend.Float(generator.uniform(-1, 1, grid.parameter_count).astype(np.float32))

    def ours(values, points):
        return grid(values, points)

    def drjits(values, points):
        encoding.data = values
        return backend.as_columns(encoding(backend.as_array3f(dr.clip(points, 0.0, 1.0))))

    def timed(encode, points, backward: bool) -> float:
        start = time.perf_counter()
        values = backend.Float(table)
        if backward:
            dr.enable_grad(values)
        features = encode(values, points)
        if backward:
            dr.backward(dr.sum(features * features, axis=None))
            dr.eval(dr.grad(values))
        else:
            dr.eval(features)
        dr.sync_thread()
        return time.perf_counter() - start

    results = []
    for count in (int(value) for value in arguments.points.split(",")):
        points = backend.TensorXf(generator.uniform(0, 1, (3, count)).astype(np.float32))
        dr.eval(points)
        if not np.array_equal(ours(table, points).numpy(), drjits(table, points).numpy()):
            raise SystemExit(f"error: the two encodings differ at N = {count}")
        for backward in (False, True):
            times: dict[str, list[float]] = {"mi_nerf": [], "drjit": []}
            for encode in (ours, drjits):
                timed(encode, points, backward)  # compiles
            for _ in range(arguments.repeats):
                times["mi_nerf"].append(timed(ours, points, backward))
                times["drjit"].append(timed(drjits, points, backward))
            medians = {name: 1e3 * statistics.median(values) for name, values in times.items()}
            role = "backward" if backward else "forward"
            print(f"N {count:>7} {role:>8}: mi_nerf {medians['mi_nerf']:8.2f} ms, drjit {medians['drjit']:8.2f} ms, "
                  f"x{medians['drjit'] / medians['mi_nerf']:.2f}")
            results.append({"points": count, "role": role, "mi_nerf_ms": round(medians["mi_nerf"], 3),
                            "drjit_ms": round(medians["drjit"], 3)})
    print(json.dumps({"levels": field.levels, "features_per_level": field.features_per_level,
                      "table_size_log2": field.table_size_log2, "threads": int(dr.thread_count()),
                      "results": results}))


if __name__ == "__main__":
    main()
