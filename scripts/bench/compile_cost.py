"""One training's step times and, with --count-compiles, the Dr.Jit kernels it compiled: for comparing trees and kernel caches.

    HOME=$(mktemp -d) PYTHONPATH=TREE .venv/bin/python scripts/bench/compile_cost.py DATA [--preset fast]
        [--steps 300] [--warmup 100] [--count-compiles] [--set group.key=value ...] [--threads N]

It trains ``--steps`` steps of the preset on DATA one at a time (``loop.fit``) and prints the
seconds of the first ``--warmup`` steps, of the rest and in all, and the median step after the
warm-up. With ``--count-compiles`` it also records ``drjit.kernel_history()`` every step and
adds up the kernels that missed the kernel cache and their compilation (code generation + LLVM).

To compare two commits, check the other out in a ``git worktree`` and run this script once
with ``PYTHONPATH`` set to each tree, alternated. Dr.Jit keeps compiled kernels in a cache
under ``$HOME``: a fresh ``HOME`` (``HOME=$(mktemp -d)``) measures a first run on a machine,
the same ``HOME`` again a later run. The last line printed is one JSON object.
"""

from __future__ import annotations

import json
import statistics
import time


def main() -> None:
    from mi_nerf import cli

    parser = cli.script_parser(__doc__, "config override of the training")
    parser.add_argument("data")
    parser.add_argument("--preset", default="fast")
    parser.add_argument("--steps", type=cli.positive_int, default=300)
    parser.add_argument("--warmup", type=int, default=100, help="steps timed apart first")
    parser.add_argument("--count-compiles", action="store_true", help="count the kernels compiled (kernel history)")
    arguments = parser.parse_args()
    cli.use_backend(arguments)
    import drjit as dr

    from mi_nerf import config
    from mi_nerf.training import loop

    settings = config.resolve(arguments.preset, None, [*arguments.set, "logging.validate_every=0"])
    run = loop.start(loop.load_training_data(arguments.data), settings)
    seconds, compile_seconds, compiled = [], 0.0, 0
    dr.set_flag(dr.JitFlag.KernelHistory, arguments.count_compiles)
    for _ in range(arguments.steps):
        dr.kernel_history_clear()
        start = time.perf_counter()
        target = run.step + 1
        loop.fit(run, until=lambda run: run.step >= target)
        seconds.append(time.perf_counter() - start)
        for kernel in dr.kernel_history() if arguments.count_compiles else ():
            compile_seconds += (kernel.get("codegen_time", 0.0) + kernel.get("backend_time", 0.0)) / 1000.0
            compiled += kernel["type"] == dr.KernelType.JIT and not kernel["cache_hit"]
    warmup = min(arguments.warmup, arguments.steps)
    record = {"tree": loop.__file__.rsplit("/mi_nerf/", 1)[0], "preset": arguments.preset, "overrides": arguments.set,
              "steps": arguments.steps, "total_seconds": round(sum(seconds), 2),
              "warmup_seconds": round(sum(seconds[:warmup]), 2), "after_seconds": round(sum(seconds[warmup:]), 2),
              "median_step_after_ms": round(1000 * statistics.median(seconds[warmup:]), 1) if seconds[warmup:] else None}
    if arguments.count_compiles:
        record |= {"compile_seconds": round(compile_seconds, 2), "kernels_compiled": compiled}
    print(" | ".join(f"{key} {value}" for key, value in record.items() if key != "overrides"))
    print(json.dumps(record))


if __name__ == "__main__":
    main()
