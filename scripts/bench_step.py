"""Training throughput of one preset: network samples per second, step time, MLP share.

    .venv/bin/python scripts/bench_step.py --preset cpu [--set group.key=value ...] [--steps 20] [--data DIR]
        [--threads N]

Runs ``--steps`` timed training steps (after 3 untimed warm-up steps that compile the
kernels) on a dataset (default: a small generated `blocks` dataset in a temporary folder)
and reports the median step time and network samples per second, where samples are those
the fields were evaluated at in a step: rays x (Nc + (Nc + Nf)) for a coarse + fine model
without culling, fewer where an occupancy grid or box clipping removed some. ``mlp_fraction`` is the median time of the
field's forward + backward pass on the same number of samples, alone, divided by the
median step time. The last line printed is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

WARM_UP = 3


def timed(function, repeats: int) -> float:
    """Median wall time in milliseconds of ``function()`` (which must evaluate its work)."""
    durations = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        durations.append(1000.0 * (time.perf_counter() - start))
    return statistics.median(durations)


def mlp_time(run, repeats: int) -> float:
    """Median ms of forward + backward of the coarse (and fine) field alone, on as many
    random samples as the last step evaluated in each."""
    import drjit as dr
    import numpy as np

    from mi_nerf import backend

    _, _, TensorXf, _ = backend.array_types()
    counts = [count for count in run.last.samples if count > 0]
    generator = np.random.default_rng(0)
    inputs = []
    for field, count in zip(run.model.fields().values(), counts):
        points = TensorXf(generator.uniform(-1, 1, (3, count)).astype(np.float32))
        directions = generator.normal(size=(3, count))
        directions = TensorXf((directions / np.linalg.norm(directions, axis=0)).astype(np.float32))
        inputs.append((field, points, directions))

    def step():
        run.sync_model()
        total = 0
        for field, points, directions in inputs:
            sigma, colour = field.evaluate(points, directions)
            total = total + dr.sum(sigma, axis=None) + dr.sum(colour, axis=None)
        dr.backward(total)
        dr.eval([value.grad for value in run.optimizer.values()])
        dr.sync_thread()
        for value in run.optimizer.values():
            dr.clear_grad(value)

    step()
    return timed(step, repeats)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="cpu")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--data", help="dataset folder (default: a generated 64 px blocks dataset)")
    parser.add_argument("--backend", default="llvm", choices=("llvm", "cuda"))
    parser.add_argument("--threads", type=int, help="Dr.Jit worker threads (default: one per core)")
    arguments = parser.parse_args()

    from mi_nerf import backend

    backend.use(arguments.backend, arguments.threads)
    from mi_nerf import config as configuration
    from mi_nerf import generate, train

    config = configuration.resolve(arguments.preset, None, arguments.set)
    with tempfile.TemporaryDirectory() as folder:
        dataset = arguments.data
        if dataset is None:
            dataset = Path(folder) / "blocks"
            generate.generate(generate.GenerateOptions("blocks", 64, 64, (10, 1, 1), spp=4, progress=False), dataset)
        run = train.start(train.load_training_data(dataset), config)
        train.fit(run, until=lambda run: run.step >= WARM_UP)  # compiles the kernels
        marks = [run.trained_seconds]

        class Mark:
            def after_step(self, run):
                marks.append(run.trained_seconds)

        train.fit(run, [Mark()], until=lambda run: run.step >= WARM_UP + arguments.steps)
        step_ms = 1000.0 * statistics.median(b - a for a, b in zip(marks, marks[1:]))
        samples = sum(run.last.samples)
        network_ms = mlp_time(run, max(3, arguments.steps // 2))
    result = {
        "preset": arguments.preset,
        "overrides": arguments.set,
        "backend": arguments.backend,
        "rays_per_step": config.sampling.rays_per_step,
        "samples_per_step": samples,
        "step_ms": round(step_ms, 2),
        "samples_per_s": round(samples / (step_ms / 1000.0)),
        "mlp_ms": round(network_ms, 2),
        "mlp_fraction": round(network_ms / step_ms, 3),
    }
    print(f"{arguments.preset}: {step_ms:.1f} ms per step, {result['samples_per_s']:,} samples/s, "
          f"MLP {100 * result['mlp_fraction']:.0f}% of the step")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
