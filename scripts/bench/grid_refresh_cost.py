"""What the occupancy grid's refresh costs a training: the step that refreshes it, and the steps after.

    .venv/bin/python scripts/bench/grid_refresh_cost.py --data DIR [--preset fast] [--steps 500] [--after 300]
        [--set group.key=value ...] [--threads N]

Trains ``--steps`` steps of ``--preset`` on the dataset through mi_nerf.training.loop.fit and
times every step from the end of the one before (its batch, step, grid refresh and the loop's
own work). Over the steps past ``--after`` (the grid has long been refreshed by then) it
prints the median time of a step at each position in the refresh cycle
(step mod ``sampling.grid_update_every``; 0 is the step that refreshes the grid, 1 the step
after it) and the median refresh alone (mi_nerf.training.loop.update_grid, synchronised).
An ordinary step is the median of the positions other than 0 and 1. The last line printed
is one JSON object.
"""

from __future__ import annotations

import json
import statistics
import time


def main() -> None:
    from mi_nerf import cli

    parser = cli.script_parser(__doc__, "config override")
    parser.add_argument("--data", required=True, help="dataset folder")
    parser.add_argument("--preset", default="fast")
    parser.add_argument("--steps", type=int, default=500)
    parser.add_argument("--after", type=int, default=300)
    arguments = parser.parse_args()
    cli.use_backend(arguments)
    import drjit as dr

    from mi_nerf import config as configuration
    from mi_nerf.training import loop

    config = configuration.resolve(arguments.preset, None, [f"optimisation.iterations={arguments.steps}",
                                                             *arguments.set])
    every = config.sampling.grid_update_every
    if arguments.after >= arguments.steps - every:
        parser.error(f"--after {arguments.after} leaves less than one refresh cycle of --steps {arguments.steps}")
    refresh_seconds = []
    update_grid = loop.update_grid

    def timed_update(run) -> None:
        dr.sync_thread()
        started = time.perf_counter()
        update_grid(run)
        dr.sync_thread()
        if run.step > arguments.after and run.step % every == 0:
            refresh_seconds.append(time.perf_counter() - started)

    loop.update_grid = timed_update
    training = loop.load_training_data(arguments.data)
    run = loop.start(training, loop.sized_config(config, training))
    ends: dict[int, float] = {}

    class StepEnds:
        def after_step(self, run) -> None:
            ends[run.step] = time.perf_counter()

    loop.fit(run, [StepEnds()])
    by_position: dict[int, list[float]] = {position: [] for position in range(every)}
    for step in range(arguments.after + 1, arguments.steps + 1):
        by_position[step % every].append(ends[step] - ends[step - 1])
    medians = {position: 1000.0 * statistics.median(times) for position, times in by_position.items()}
    ordinary = statistics.median(time for position, times in by_position.items() if position > 1 for time in times)
    result = {"preset": arguments.preset, "overrides": arguments.set, "threads": dr.thread_count(),
              "grid_update_every": every, "ordinary_step_ms": round(1000.0 * ordinary, 1),
              "refresh_step_ms": round(medians[0], 1), "step_after_refresh_ms": round(medians[1], 1),
              "refresh_alone_ms": round(1000.0 * statistics.median(refresh_seconds), 1),
              "by_position_ms": {position: round(value, 1) for position, value in medians.items()},
              "occupied_fraction": round(run.model.grid.occupied_fraction(), 4)}
    print(f"ordinary step {result['ordinary_step_ms']} ms, the refreshing step {result['refresh_step_ms']} ms "
          f"(the refresh alone {result['refresh_alone_ms']} ms), the step after it {result['step_after_refresh_ms']} ms")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
