"""Training throughput of one preset: network samples per second, step time, GEMM share.

    .venv/bin/python scripts/bench_step.py --preset cpu [--set key=value ...] [--steps 20] [--data DIR] [--threads N]

Runs ``--steps`` timed training steps (after 3 untimed warm-up steps that compile the
kernels) on a dataset (default: a small generated `blocks` dataset in a temporary folder)
and reports the median step time and network samples per second, where samples are those
the fields were evaluated at in a step: rays x (Nc + (Nc + Nf)) for a coarse + fine model
without culling, fewer where an occupancy grid or box clipping removed some.
``gemm_fraction`` is the time the step's own host sgemm calls took (mi_nerf.blas's timers,
on the step's own inputs) over the step time, median over the steps; products left on
Dr.Jit by the route rule are not in it. (The former ``mlp_fraction`` timed the field alone on
random inputs and came out above 1; ``scripts/profile_step.py`` breaks the whole step down.)
The last line printed is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path


def timed(function, repeats: int) -> float:
    """Median wall time in milliseconds of ``function()`` (which must evaluate its work)."""
    durations = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        durations.append(1000.0 * (time.perf_counter() - start))
    return statistics.median(durations)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="cpu")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--data", help="dataset folder (default: a generated 64 px blocks dataset)")
    parser.add_argument("--backend", default="llvm", choices=("llvm", "cuda"))
    parser.add_argument("--threads", type=int, default=None, help="Dr.Jit (and BLAS) threads; default: all cores")
    arguments = parser.parse_args()

    from mi_nerf import backend

    backend.use(arguments.backend)
    import drjit as dr

    from mi_nerf import blas, generate, train
    from mi_nerf import config as configuration

    if arguments.threads:
        dr.set_thread_count(arguments.threads)
    config = configuration.resolve(arguments.preset, None, arguments.set)
    with tempfile.TemporaryDirectory() as folder:
        dataset = arguments.data
        if dataset is None:
            dataset = Path(folder) / "blocks"
            generate.generate(generate.GenerateOptions("blocks", 64, 64, (10, 1, 1), spp=4, progress=False), dataset)
        trainer = train.Trainer(dataset, Path(folder) / "run", config, progress=False)

        gemm_fractions = []

        def step():
            start = time.perf_counter()
            with blas.profile() as records:
                loss, _ = trainer.train_step()
                dr.eval(loss)
                dr.sync_thread()
            gemm_fractions.append(sum(record[5] for record in records) / (time.perf_counter() - start))

        for _ in range(3):
            step()
        gemm_fractions.clear()
        step_ms = timed(step, arguments.steps)
        samples = sum(trainer.evaluated_samples)
    result = {
        "preset": arguments.preset,
        "overrides": arguments.set,
        "backend": arguments.backend,
        "rays_per_step": config.rays_per_step,
        "samples_per_step": samples,
        "step_ms": round(step_ms, 2),
        "samples_per_s": round(samples / (step_ms / 1000.0)),
        "threads": dr.thread_count(),
        "gemm_fraction": round(statistics.median(gemm_fractions), 3),
    }
    print(f"{arguments.preset}: {step_ms:.1f} ms per step, {result['samples_per_s']:,} samples/s, "
          f"host sgemm {100 * result['gemm_fraction']:.0f}% of the step")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
