"""Training throughput of one preset: network samples per second, step time, GEMM share.

    .venv/bin/python scripts/bench/step_speed.py --preset cpu [--set group.key=value ...] [--steps 20] [--data DIR]
        [--threads N]
    .venv/bin/python scripts/bench/step_speed.py --resume RUN [--set group.key=value ...] [--steps 64]

Runs ``--steps`` timed training steps (after 3 untimed warm-up steps that compile the
kernels) through mi_nerf.training.loop.fit on a dataset (default: a small generated `blocks`
dataset in a temporary folder) and reports the median step time and network samples per
second, where samples are those the fields were evaluated at in a step: rays x (Nc + (Nc +
Nf)) for a coarse + fine model without culling, fewer where an occupancy grid or box
clipping removed some. ``gemm_fraction`` is the time the step's own host sgemm calls took
(mi_nerf.fields.blas's timers, on the step's own inputs) over the step time, median over the
steps; products left on Dr.Jit by the route rule are not in it. (The former
``mlp_fraction`` timed the field alone on random inputs and came out above 1;
``scripts/bench/profile_step.py`` breaks the whole step down.) With ``--resume RUN`` it times
the steps of a trained run folder instead, from its checkpoint, on its dataset and config
(``--set`` applied over that config, e.g. ``sampling.rays_per_step``): the sample counts of
late training, where the occupancy grid has culled the empty space (a new run's first steps
evaluate every sample in the box). The last line printed is one JSON object.
"""

from __future__ import annotations

import json
import statistics
import tempfile
from pathlib import Path

WARM_UP = 3


def main() -> None:
    from mi_nerf import cli

    parser = cli.script_parser(__doc__, "config override")
    parser.add_argument("--preset", default="cpu")
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--data", help="dataset folder (default: a generated 64 px blocks dataset)")
    parser.add_argument("--resume", metavar="RUN", help="time a trained run folder's steps from its checkpoint")
    arguments = parser.parse_args()

    cli.use_backend(arguments)
    import drjit as dr

    from mi_nerf import config as configuration
    from mi_nerf.data import generate
    from mi_nerf.fields import blas
    from mi_nerf.training import loop, run_folder

    if arguments.resume is None:
        config, dataset = configuration.resolve(arguments.preset, None, arguments.set), arguments.data
    else:
        trained, dataset = run_folder.open_run(arguments.resume)
        config = configuration.resolve(None, None, arguments.set, base=trained)
    with tempfile.TemporaryDirectory() as folder:
        if dataset is None:
            dataset = Path(folder) / "blocks"
            generate.generate(generate.GenerateOptions("blocks", 64, 64, (10, 1, 1), spp=4, progress=False), dataset)
        run = loop.start(loop.load_training_data(dataset), config)
        if arguments.resume is not None:
            loop.resume(run, Path(arguments.resume) / run_folder.CHECKPOINT)
        first = run.step
        loop.fit(run, until=lambda run: run.step >= first + WARM_UP)  # compiles the kernels
        with blas.profile() as records:
            marks = [(run.trained_seconds, 0)]

            class Mark:
                def after_step(self, run):
                    marks.append((run.trained_seconds, len(records)))

            loop.fit(run, [Mark()], until=lambda run: run.step >= first + WARM_UP + arguments.steps)
        durations, fractions = [], []
        for (start, first), (end, last) in zip(marks, marks[1:]):
            durations.append(end - start)
            fractions.append(sum(record[5] for record in records[first:last]) / (end - start))
        step_ms = 1000.0 * statistics.median(durations)
        samples = sum(run.last.samples)
    result = {
        "preset": arguments.preset if arguments.resume is None else None,
        "run": arguments.resume,
        "overrides": arguments.set,
        "backend": arguments.backend,
        "rays_per_step": config.sampling.rays_per_step,
        "samples_per_step": samples,
        "step_ms": round(step_ms, 2),
        "samples_per_s": round(samples / (step_ms / 1000.0)),
        "threads": dr.thread_count(),
        "gemm_fraction": round(statistics.median(fractions), 3),
    }
    print(f"{arguments.preset if arguments.resume is None else arguments.resume}: {step_ms:.1f} ms per step, {result['samples_per_s']:,} samples/s, "
          f"host sgemm {100 * result['gemm_fraction']:.0f}% of the step")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
