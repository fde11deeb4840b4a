"""Where one classic training step spends its time: every GEMM by role and shape, every other kernel by stage.

    .venv/bin/python scripts/bench/profile_step.py [--preset cpu] [--set group.key=value ...] [--data DIR]
                                                   [--threads 1] [--steps 3] [--route host|drjit|rule]

It runs a few warm-up steps, then ``--steps`` profiled steps, and prints per step (medians):

- each host GEMM (mi_nerf.fields.blas) by role and shape, from the op's own timers: forward
  (``W X``), dX (``W^T G``), dW (``G X^T``); GFLOP/s against the 310 GFLOP/s FMA ceiling;
- the GEMMs left on Dr.Jit (``BatchedGemm`` kernels: the thin heads' products, or all of
  them with ``--route drjit``), by the stage that launched them (the density MLP, the colour
  MLP, the backward pass);
- every other Dr.Jit kernel from ``drjit.kernel_history()``, attributed to the stage that
  launched it: ray batch, sampling (the interval pass, the grid query and the compaction,
  dense or packed), encoding (the hash grid's gathers), density MLP and colour MLP (a hash
  field's two halves; bias + activation, fused), compositing (dense or packed), the
  distortion loss (packed), backward (the adjoints of all of those, fused by Dr.Jit; the ones
  that hold a scatter-add, the hash table's and the biases' gradients, are counted apart),
  Adam;
- the kernels each stage launched (a launch costs tracing and code generation even when the
  kernel is cached);
- host syncs (the wait in each host GEMM beyond the kernels it launched), kernel
  compilation (codegen + LLVM time, 0 once cached) and the rest (Python, tracing, AD);
- the occupancy grid's refresh, timed apart (three refreshes, median) and amortised over
  ``sampling.grid_update_every`` steps; a profiled step that happened to refresh it does
  not move the medians.

Stages are marked by evaluating the outputs of the sampling, encoding, field, compositing
and loss functions (wrapped for the profiled steps only), and kernels run with
``JitFlag.LaunchBlocking`` so each is timed alone; the profiled step is therefore a little
slower than a plain one, which is printed beside it. The only call into the training API is
:func:`run_step`. The gradients are evaluated at the end of the backward pass, so a
scatter-add that Dr.Jit defers until Adam reads its result (the hash table's gradient) counts
as backward, not as Adam. The last line printed is one JSON object; beside the times it holds
each stage's largest kernel (lanes) and the largest parameter array (entries).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import statistics
import tempfile
import time
import types
from collections import defaultdict
from pathlib import Path

CEILING = 310.0
ROLE_NAMES = {"forward": "forward", "grad_a": "dW", "grad_b": "dX", "tangent": "tangent"}


def run_step(run) -> None:
    """One training step of ``run`` (a mi_nerf.training.loop.TrainingRun) through mi_nerf.training.loop.fit,
    evaluated; the only call into the training API."""
    from mi_nerf.training import loop

    target = run.step + 1
    loop.fit(run, until=lambda run: run.step >= target)


def scatters(ir: str) -> bool:
    """Whether a kernel's LLVM IR holds a scatter-add: Dr.Jit calls a lane's ``reduce_add`` or,
    for packets (the hash table's rows of features), ``scatter_add_<n>x<type>``."""
    return "reduce_add" in ir or "@scatter_add_" in ir


class StageRecorder:
    """Attributes Dr.Jit kernels to the stage that was running when they were launched."""

    def __init__(self):
        self.stage = "step start"
        self.in_backward = False
        self.kernels: list[tuple[str, dict]] = []
        self.sync_kernel_seconds = 0.0

    def flush(self, stage: str | None = None) -> float:
        """Take the kernels launched so far, label them with the current stage; then switch."""
        import drjit as dr

        seconds = 0.0
        for kernel in dr.kernel_history():
            label = self.stage
            if kernel["type"] == dr.KernelType.BatchedGemm:
                label = f"{'backward' if self.in_backward else self.stage}: Dr.Jit GEMMs"
            elif self.in_backward and "ir" in kernel and scatters(kernel["ir"].getvalue()):
                label = "backward: scatter-adds (hash table and bias gradients, atomics)"
            kernel = {key: value for key, value in kernel.items() if key != "ir"}
            self.kernels.append((label, kernel))
            seconds += kernel.get("execution_time", 0.0) / 1000.0
        if stage is not None:
            self.stage = stage
        return seconds

    def gemm_hook(self, stage: str, role: str) -> None:
        """Called by mi_nerf.fields.blas around the evaluation of each host product's inputs."""
        if stage == "before":
            self.flush()
            self.stage = "backward: elementwise adjoints" if self.in_backward else "field forward: bias + activation"
        else:
            self.sync_kernel_seconds += self.flush()


# The library functions wrapped as stage marks: (module, function, stage). Each is replaced on
# its module for the profiled steps, so it must exist there (stage_functions() checks). The
# loss (mi_nerf.losses.colour_mse), the ray table's gather and Adam's step are wrapped apart.
STAGE_FUNCTIONS = [
    *(("mi_nerf.rendering.sampling", name, "sampling") for name in
      ("clip_to_box", "stratified_edges", "importance_samples", "merge_sorted", "sample_positions",
       "sample_directions", "interval_midpoints", "interval_lengths")),
    *(("mi_nerf.rendering.culling", name, "sampling") for name in
      ("compact", "padded", "pack_in_order", "select_columns", "expand_columns", "stop_distance")),
    ("mi_nerf.model", "_edges_at", "sampling"),
    ("mi_nerf.model", "normalize_to_box", "encoding"),
    ("mi_nerf.fields.mlp_field", "positional_encoding", "encoding"),
    ("mi_nerf.fields.hash_field", "positional_encoding", "encoding"),
    ("mi_nerf.fields.hash_grid", "HashGrid.__call__", "encoding: hash grid (gathers)"),
    ("mi_nerf.fields.hash_field", "HashGridField.density_and_features", "density MLP"),
    ("mi_nerf.fields.hash_field", "HashGridField.colour_from", "colour MLP"),
    ("mi_nerf.rendering.compositing", "composite_rays", "compositing"),
    ("mi_nerf.rendering.compositing", "composite_thickness", "compositing"),
    ("mi_nerf.rendering.packed", "segments_of", "sampling"),
    ("mi_nerf.rendering.packed", "composite", "compositing"),
    ("mi_nerf.rendering.packed", "distortion", "loss: distortion"),
]


class MissingFunction(RuntimeError):
    """A library function this profile wraps is not where it looks for it."""


def library_function(owner, name: str):
    """``owner.name``, a library function (or method of a library object) that the profile
    wraps; MissingFunction, naming both, where there is no such function (renamed or moved)."""
    function = owner
    for part in name.split("."):  # "Class.method" names a method of a class of the module
        function = getattr(function, part, None)
    if not callable(function):
        where = owner.__name__ if isinstance(owner, types.ModuleType) else \
            f"{type(owner).__module__}.{type(owner).__qualname__}"
        raise MissingFunction(f"{__file__} wraps {where}.{name}, but {where} has no function {name!r} "
                              f"(renamed or moved?); update the script's STAGE_FUNCTIONS or stage_markers()")
    return function


def stage_functions():
    """(module, name, function, stage) of every entry of STAGE_FUNCTIONS, all checked first, and
    the loss function is checked too."""
    import importlib

    from mi_nerf import losses

    library_function(losses, "colour_mse")
    functions = []
    for path, name, stage in STAGE_FUNCTIONS:
        module = importlib.import_module(path)
        function = library_function(module, name)
        *classes, attribute = name.split(".")
        owner = getattr(module, classes[0]) if classes else module
        functions.append((owner, attribute, function, stage))
    return functions


@contextlib.contextmanager
def stage_markers(recorder: StageRecorder, run):
    """Wrap the step's stage functions so that each evaluates its output under its label."""
    import drjit as dr

    from mi_nerf import losses

    def marked(function, stage, after=None):
        def wrapper(*args, **kwargs):
            recorder.flush()
            result = function(*args, **kwargs)
            recorder.stage = stage
            dr.eval(result)
            recorder.flush(after or "field kernels (fused, not marked)")
            return result
        return wrapper

    functions = stage_functions()  # every function is found before any is replaced
    table, optimizer = run.training.table, run.optimizer
    original_gather, original_step = library_function(table, "gather"), library_function(optimizer, "step")
    original_mse = library_function(losses, "colour_mse")
    originals = [(module, name, function) for module, name, function, _ in functions]
    for module, name, function, stage in functions:
        setattr(module, name, marked(function, stage))
    table.gather = marked(original_gather, "ray batch")

    def step(*args, **kwargs):  # mi_nerf.training.step.train_step calls it right after the backward pass
        # The gradients are evaluated first, in the backward stage: Dr.Jit defers a scatter-add
        # (the hash table's gradient) until its result is read, here by Adam.
        dr.eval([dr.grad(value) for value in optimizer.values()])
        recorder.flush("adam")
        recorder.in_backward = False
        result = original_step(*args, **kwargs)
        dr.eval(optimizer.values())
        recorder.flush("after adam")
        return result

    def loss_then_backward(*args, **kwargs):  # the loss terms are followed by dr.backward()
        result = original_mse(*args, **kwargs)
        recorder.in_backward = True
        recorder.stage = "backward: elementwise adjoints"
        return result

    optimizer.step, losses.colour_mse = step, loss_then_backward
    try:
        yield
    finally:
        optimizer.step, losses.colour_mse, table.gather = original_step, original_mse, original_gather
        for module, name, function in originals:
            setattr(module, name, function)


def profile_steps(run, steps: int):
    """Profile ``steps`` steps; returns one summary dict per step."""
    import drjit as dr

    from mi_nerf.fields import blas

    summaries = []
    for _ in range(steps):
        recorder = StageRecorder()
        dr.kernel_history_clear()
        with dr.scoped_set_flag(dr.JitFlag.KernelHistory, True), \
                dr.scoped_set_flag(dr.JitFlag.LaunchBlocking, True), \
                blas.profile(recorder.gemm_hook) as records, stage_markers(recorder, run):
            start = time.perf_counter()
            run_step(run)
            wall = time.perf_counter() - start
            recorder.flush()
        summaries.append(summarise(recorder, records, wall))
    return summaries


def summarise(recorder: StageRecorder, records, wall: float) -> dict:
    """Seconds by group, GEMM rows by (role, shape), compile time and the rest."""
    stages: dict = defaultdict(float)
    launches: dict = defaultdict(int)
    largest: dict = defaultdict(int)
    compile_seconds, kernel_seconds, kernels = 0.0, 0.0, 0
    for label, kernel in recorder.kernels:
        seconds = kernel.get("execution_time", 0.0) / 1000.0
        stages[label] += seconds
        launches[label] += 1
        largest[label] = max(largest[label], kernel.get("size", 0))
        kernel_seconds += seconds
        kernels += 1
        compile_seconds += (kernel.get("codegen_time", 0.0) + kernel.get("backend_time", 0.0)) / 1000.0
    gemms: dict = defaultdict(lambda: {"calls": 0, "seconds": 0.0, "gflop": 0.0})
    sync_seconds = 0.0
    for role, rows, inner, columns, sync, gemm, wrap in records:
        entry = gemms[(ROLE_NAMES.get(role, role), rows, inner, columns)]
        entry["calls"] += 1
        entry["seconds"] += gemm + wrap
        entry["gflop"] += 2.0 * rows * inner * columns / 1e9
        sync_seconds += sync
    host_gemm_seconds = sum(entry["seconds"] for entry in gemms.values())
    host_sync = max(0.0, sync_seconds - recorder.sync_kernel_seconds)
    accounted = kernel_seconds + host_gemm_seconds + host_sync + compile_seconds
    return {
        "wall_s": wall,
        "kernels": kernels,
        "stages": dict(stages),
        "launches": dict(launches),
        "largest": dict(largest),
        "gemms": {key: dict(value) for key, value in gemms.items()},
        "host_gemm_s": host_gemm_seconds,
        "host_sync_s": host_sync,
        "compile_s": compile_seconds,
        "other_s": max(0.0, wall - accounted),
    }


def median_summary(summaries: list[dict]) -> dict:
    """The per-key median over the profiled steps."""
    def median(values):
        return statistics.median(values) if values else 0.0

    stage_names = sorted({name for summary in summaries for name in summary["stages"]})
    gemm_keys = sorted({key for summary in summaries for key in summary["gemms"]})
    result = {key: median([summary[key] for summary in summaries])
              for key in ("wall_s", "kernels", "host_gemm_s", "host_sync_s", "compile_s", "other_s")}
    result["stages"] = {name: median([summary["stages"].get(name, 0.0) for summary in summaries]) for name in stage_names}
    result["launches"] = {name: median([summary["launches"].get(name, 0) for summary in summaries])
                          for name in stage_names}
    result["largest"] = {name: max(summary["largest"].get(name, 0) for summary in summaries) for name in stage_names}
    result["gemms"] = {}
    for key in gemm_keys:  # a product in fewer than half the steps (the grid's refresh) has median 0
        entries = [summary["gemms"][key] for summary in summaries if key in summary["gemms"]]
        seconds = median([summary["gemms"][key]["seconds"] if key in summary["gemms"] else 0.0
                          for summary in summaries])
        if seconds > 0:
            result["gemms"][key] = {"calls": entries[0]["calls"], "gflop": entries[0]["gflop"], "seconds": seconds}
    return result


def grid_refresh_seconds(run, repeats: int = 3) -> float:
    """Median seconds of one occupancy-grid refresh of ``run`` (0 without a grid), as the
    training loop makes it every ``sampling.grid_update_every`` steps."""
    from mi_nerf.training import randomness

    grid = run.model.grid
    if grid is None:
        return 0.0
    state = grid.state()
    times = []
    for repeat in range(repeats):
        start = time.perf_counter()
        grid.update(run.sync_model().density, randomness.grid(run.config.seed, run.step + repeat))
        times.append(time.perf_counter() - start)
    grid.load_state(state)
    return statistics.median(times)


def report(profile: dict, plain_step_s: float, samples: int) -> dict:
    """Print the table; return the JSON-able record."""
    wall = profile["wall_s"]
    print(f"plain step {1000 * plain_step_s:.1f} ms ({samples:,} samples, {samples / plain_step_s:,.0f} samples/s); "
          f"profiled step {1000 * wall:.1f} ms, {profile['kernels']:.0f} Dr.Jit kernels")
    print(f"{'host GEMM (role, m x k x n)':44s} {'calls':>5s} {'ms':>8s} {'GFLOP/s':>8s} {'% of 310':>8s} {'% step':>7s}")
    gemm_rows = []
    for (role, rows, inner, columns), entry in sorted(profile["gemms"].items(), key=lambda item: -item[1]["seconds"]):
        rate = entry["gflop"] / entry["seconds"] if entry["seconds"] > 0 else 0.0
        print(f"  {role:8s} {rows:6d} x {inner:6d} x {columns:6d}          {entry['calls']:5d} "
              f"{1000 * entry['seconds']:8.1f} {rate:8.1f} {100 * rate / CEILING:7.0f}% {100 * entry['seconds'] / wall:6.1f}%")
        gemm_rows.append({"role": role, "m": rows, "k": inner, "n": columns, "calls": entry["calls"],
                          "ms": round(1000 * entry["seconds"], 3), "gflops": round(rate, 1)})
    total_flop = sum(entry["gflop"] for entry in profile["gemms"].values())
    if profile["host_gemm_s"] > 0:
        print(f"  {'all host GEMMs':44s} {'':5s} {1000 * profile['host_gemm_s']:8.1f} "
              f"{total_flop / profile['host_gemm_s']:8.1f} {100 * total_flop / profile['host_gemm_s'] / CEILING:7.0f}% "
              f"{100 * profile['host_gemm_s'] / wall:6.1f}%")
    print(f"{'everything else':44s} {'':5s} {'ms':>8s} {'kernels':>8s} {'':8s} {'% step':>7s}")
    rest = dict(profile["stages"])
    rest["host syncs (beyond the kernels they launch)"] = profile["host_sync_s"]
    rest["kernel compilation"] = profile["compile_s"]
    rest["other (Python, tracing, AD bookkeeping)"] = profile["other_s"]
    launches = profile["launches"]
    for name, seconds in sorted(rest.items(), key=lambda item: -item[1]):
        count = f"{launches[name]:8.0f}" if name in launches else f"{'':8s}"
        print(f"  {name:56s} {1000 * seconds:8.1f} {count} {'':8s} {100 * seconds / wall:6.1f}%")
    return {"plain_step_ms": round(1000 * plain_step_s, 2), "profiled_step_ms": round(1000 * wall, 2),
            "samples_per_step": samples, "samples_per_s": round(samples / plain_step_s),
            "host_gemm_ms": round(1000 * profile["host_gemm_s"], 2),
            "host_gemm_gflops": round(total_flop / profile["host_gemm_s"], 1) if profile["host_gemm_s"] else None,
            "gemms": gemm_rows, "rest_ms": {name: round(1000 * seconds, 3) for name, seconds in rest.items()},
            "kernels_by_stage": launches, "largest_kernel_by_stage": profile["largest"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="cpu")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    parser.add_argument("--data", help="dataset folder (default: a generated 64 px blocks dataset)")
    parser.add_argument("--threads", type=int, default=None, help="Dr.Jit (and BLAS) threads; default: all cores")
    parser.add_argument("--steps", type=int, default=3, help="profiled steps (medians are reported)")
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--route", choices=("rule", "host", "drjit"), default="rule",
                        help="products on the host sgemm by the measured rule, always, or never")
    arguments = parser.parse_args()

    from mi_nerf import backend

    backend.use("llvm", arguments.threads)
    import drjit as dr

    from mi_nerf import config as configuration
    from mi_nerf.data import generate
    from mi_nerf.fields import blas
    from mi_nerf.training import loop

    stage_functions()  # every function the profile wraps exists, before anything is trained
    config = configuration.resolve(arguments.preset, None, arguments.set)
    route = blas.ROUTES[arguments.route]
    with tempfile.TemporaryDirectory() as folder, blas.force(route):
        dataset = arguments.data
        if dataset is None:
            dataset = Path(folder) / "blocks"
            generate.generate(generate.GenerateOptions("blocks", 64, 64, (10, 1, 1), spp=4, progress=False), dataset)
        run = loop.start(loop.load_training_data(dataset), config)
        for _ in range(arguments.warmup):
            run_step(run)
        plain = []
        for _ in range(max(3, arguments.steps)):
            start = time.perf_counter()
            run_step(run)
            plain.append(time.perf_counter() - start)
        # The stage marks split kernels differently from a plain step: one profiled step
        # first compiles those kernels, and is left out.
        profile = median_summary(profile_steps(run, arguments.steps + 1)[1:])
        samples = sum(run.last.samples)
        refresh = grid_refresh_seconds(run)
    print(f"preset {arguments.preset} {' '.join(arguments.set)}; Dr.Jit threads {dr.thread_count()}; "
          f"route {arguments.route}; {blas.info()['blas']}")
    record = report(profile, statistics.median(plain), samples)
    every = config.sampling.grid_update_every
    print(f"occupancy-grid refresh (outside the profiled steps): {1000 * refresh:.1f} ms every {every} steps, "
          f"{1000 * refresh / every:.1f} ms a step")
    record["grid_refresh_ms"] = round(1000 * refresh, 2)
    record["largest_parameter"] = max(dr.width(value) for value in run.optimizer.values())
    print(json.dumps({"preset": arguments.preset, "overrides": arguments.set, "threads": dr.thread_count(),
                      "route": arguments.route, **record}))


if __name__ == "__main__":
    main()
