"""Packed training against the dense (R, S) layout, side by side in one process: step times by phase.

    .venv/bin/python scripts/bench/packed_speed.py DATA [--steps 1000] [--preset fast] [--set group.key=value ...]
        [--threads N]

Two trainings of the same configuration on DATA, one with ``sampling.packed=false`` and one
with ``sampling.packed=true``, advance one step each in turn (the order swapped every step), so
that a machine whose speed drifts slows both alike. Printed per layout: the seconds and the
median step time of the grid's warm-up (the first ``sampling.grid_warmup`` steps, every
sample in the box evaluated), of the rest, and in all; the last line is one JSON object.
"""

from __future__ import annotations

import json
import statistics
import time


def main() -> None:
    from mi_nerf import cli

    parser = cli.script_parser(__doc__, "config override for both layouts")
    parser.add_argument("data")
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--preset", default="fast")
    arguments = parser.parse_args()
    cli.use_backend(arguments)
    from mi_nerf import config
    from mi_nerf.training import loop

    data = loop.load_training_data(arguments.data)
    runs = {layout: loop.start(data, config.resolve(arguments.preset, None, [
        *arguments.set, "logging.validate_every=0", f"optimisation.iterations={arguments.steps}",
        f"sampling.packed={layout}"])) for layout in ("false", "true")}
    times: dict = {layout: [] for layout in runs}
    for step in range(arguments.steps):
        for layout, run in (list(runs.items()) if step % 2 == 0 else list(runs.items())[::-1]):
            start = time.perf_counter()
            target = run.step + 1
            loop.fit(run, until=lambda run: run.step >= target)
            times[layout].append(time.perf_counter() - start)
    warmup = min(runs["true"].config.sampling.grid_warmup, arguments.steps)
    record = {"data": arguments.data, "steps": arguments.steps, "overrides": arguments.set, "warmup_steps": warmup}
    for layout, seconds in times.items():
        name = "packed" if layout == "true" else "dense"
        phases = {"warm-up": seconds[:warmup], "after": seconds[warmup:]}
        record[name] = {phase: {"seconds": round(sum(values), 2),
                                "median_ms": round(1000 * statistics.median(values), 1) if values else None}
                        for phase, values in phases.items()} | {"total_seconds": round(sum(seconds), 2)}
        print(f"{name:6s}: " + " | ".join(f"{phase} {sum(values):.2f} s (median {1000 * statistics.median(values):.1f} ms)"
                                          for phase, values in phases.items() if values)
              + f" | all {sum(seconds):.2f} s")
    print(json.dumps(record))


if __name__ == "__main__":
    main()
