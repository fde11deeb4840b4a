"""Speed against error: train several variants on one dataset for the same training time,
score them at fixed times, and report the table and the Pareto plots
(``scripts/reports/speed_vs_error.py`` is the command line).

Every variant is a preset with overrides (:data:`VARIANTS`). It trains with
:func:`mi_nerf.training.loop.fit` until its budget of training time (evaluation excluded) is spent;
at each time of ``eval_at`` an :class:`EvaluateAt` hook renders the first test views and
records test PSNR, SSIM, depth AbsRel (on the ground-truth hit mask) and the render time per
image. A :class:`StretchSchedule` hook stretches the learning-rate schedule over the steps
the remaining time allows (mi_nerf.training.budget.stretched, re-estimated every 50 steps),
so a faster variant does not decay its learning rate early. (``mi-nerf train --minutes``
fixes the step count once instead, so that its runs resume exactly; a sweep must stop on
time.)
"""

from __future__ import annotations

import math
import statistics
from pathlib import Path

import numpy as np

from mi_nerf import config as configuration
from mi_nerf.training import budget, checkpoint, loop, run_folder
from mi_nerf.data import splits, files
from mi_nerf import memory
from mi_nerf.evaluation import plots, scoring
from mi_nerf.config import learning_rate_at
from mi_nerf.data.rays import RayTable

VARIANTS: dict[str, tuple[str, list[str]]] = {
    "classic": ("cpu", []),
    "classic+grid": ("cpu", ["sampling.grid_resolution=64", "sampling.grid_warmup=200",
                             "sampling.termination_threshold=1e-4"]),
    "classic+grid+sized": ("cpu", ["sampling.grid_resolution=64", "sampling.grid_warmup=200",
                                   "sampling.termination_threshold=1e-4", "sampling.size_to_scene=true"]),
    "fast": ("fast", []),
    "fast-dense": ("fast", ["sampling.packed=false"]),
    "fast+samples": ("fast", ["sampling.samples_per_step=32768"]),
    "fast+sized": ("fast", ["sampling.size_to_scene=true"]),
    "fast+terminate": ("fast", ["sampling.termination_threshold=1e-4"]),
    "fast+sized+terminate": ("fast", ["sampling.size_to_scene=true", "sampling.termination_threshold=1e-4"]),
    "classic-single": ("cpu", ["sampling.samples_fine=0", "sampling.samples_coarse=96"]),
    "classic-no-encoding": ("cpu", ["field.position_frequencies=0", "field.direction_frequencies=0"]),
    "classic-narrow": ("cpu", ["field.width=64", "field.direction_width=32"]),
    "classic-wide": ("cpu", ["field.width=256", "field.direction_width=128"]),
    "classic-deep": ("cpu", ["field.mlp_depth=8", "field.skip_layer=4"]),
    "classic-few-samples": ("cpu", ["sampling.samples_coarse=16", "sampling.samples_fine=32"]),
    "classic-many-samples": ("cpu", ["sampling.samples_coarse=64", "sampling.samples_fine=128"]),
    "fast-large-table": ("fast", ["field.table_size_log2=17"]),
    "surface": ("surface", []),
}
THRESHOLDS = (25.0, 28.0, 30.0)
RECENT_STEPS = 50


def evaluate_views(model, split: splits.Split, table: RayTable, chunk: int, depth: str | None = None) -> dict:
    """Render the kept test views (mi_nerf.evaluation.scoring.score_views, no files written);
    mean PSNR, SSIM, depth AbsRel, delta < 1.01 and opacity in the ground-truth mask
    (``depth``: the estimator), median seconds per image, and the process's peak memory."""
    scores, seconds = scoring.score_views(model, split, chunk, depth, table=table)
    mean = scoring.summarise(scores)
    means = {key: mean[key] for key in ("psnr", "ssim", "abs_rel", "delta_1.01", "opacity_in_mask")}
    return {**means, "render_seconds": float(np.median(seconds)), "peak_memory_gb": memory.peak_resident_gb()}


class StretchSchedule:
    """Re-fits the learning-rate schedule of ``run``'s config (mi_nerf.training.budget.stretched)
    and the run's expected total steps (over which the loss weights' schedules run) to the
    steps the remaining budget allows, every RECENT_STEPS steps:
    expected = steps so far + remaining seconds / median recent step time."""

    def __init__(self, run: loop.TrainingRun, budget_seconds: float):
        self.budget = budget_seconds
        self.requested = run.config
        self.times = loop.StepTimes(run, RECENT_STEPS)

    def after_step(self, run: loop.TrainingRun) -> None:
        self.times.after_step(run)
        if run.step % RECENT_STEPS:
            return
        remaining = self.budget - run.trained_seconds
        expected = max(run.step + int(remaining / statistics.median(self.times.durations)), 1)
        run.total_steps = expected
        schedule = budget.stretched(self.requested, expected).optimisation
        run.learning_rate = lambda step: learning_rate_at(schedule, step)


class EvaluateAt:
    """Scores the model when the training time first passes each of ``times`` (seconds);
    ``done`` once the last one is passed."""

    def __init__(self, name: str, times: list[float], split: splits.Split, chunk: int, log=print,
                 depth: str | None = None):
        self.name, self.times, self.split = name, sorted(times), split
        self.table = RayTable(split)
        self.chunk, self.log, self.depth = chunk, log, depth
        self.points: list[dict] = []
        self.samples: list[float] = []

    def done(self, run: loop.TrainingRun) -> bool:
        return not self.times

    def after_step(self, run: loop.TrainingRun) -> None:
        self.samples.append(run.last.samples_per_ray)
        if run.trained_seconds < self.times[0]:
            return
        self.times.pop(0)
        recent = self.samples[-RECENT_STEPS:]
        point = {"variant": self.name, "step": run.step, "train_seconds": run.trained_seconds,
                 "samples_per_ray": sum(recent) / len(recent),
                 **evaluate_views(run.sync_model(), self.split, self.table, self.chunk, self.depth)}
        self.points.append(point)
        self.log(point)


def run_variant(name: str, dataset: str | Path, minutes: float, eval_at: list[float], eval_views: int,
                overrides: list[str] = (), log=print, depth: str | None = None, keep: Path | None = None) -> dict:
    """Train variant ``name`` of :data:`VARIANTS` for ``minutes`` of training time on
    ``dataset``, scoring it at the minutes of ``eval_at`` (the budget is always one of them)
    with the ``depth`` estimator; with ``keep``, the trained run is saved there as a run
    folder (config.json, with the schedule stretched to the steps taken, and checkpoint.npz,
    for render, eval, mesh). The variant's own iterations are what its schedule is
    stretched from; it stops on time, not at them."""
    preset, own = VARIANTS[name]
    config = configuration.resolve(preset, None, [*own, *overrides, "logging.validate_every=0"])
    run = loop.start(loop.load_training_data(dataset), config)
    split = splits.first_views(splits.load_split(dataset, "test"), eval_views)
    times = sorted({60.0 * value for value in eval_at if value < minutes} | {60.0 * minutes})
    evaluation = EvaluateAt(name, times, split, run.plan.render_chunk, log, depth)
    loop.fit(run, [StretchSchedule(run, 60.0 * minutes), evaluation], until=evaluation.done)
    if keep is not None:
        files.make_output_folder(keep)
        taken = budget.stretched(run.config, run.step)
        run_folder.write_config(keep, taken, Path(dataset))
        checkpoint.save(keep / run_folder.CHECKPOINT, run.model, run.optimizer, run.step, run.trained_seconds, taken,
                        run.recent_batches)
    return {"variant": name, "preset": preset, "overrides": own, "depth": depth, "points": evaluation.points}


def time_to(points: list[dict], threshold: float) -> float | None:
    """Training minutes at the first evaluation whose PSNR reached ``threshold``."""
    for point in points:
        if point["psnr"] >= threshold:
            return point["train_seconds"] / 60.0
    return None


def markdown_table(results: list[dict], minutes: float, eval_views: int, eval_at: str) -> str:
    """The summary table of all variants."""
    header = ("| variant | samples per ray evaluated | " + " | ".join(f"min to {t:g} dB" for t in THRESHOLDS)
              + " | steps | test PSNR | SSIM | depth AbsRel | render s / image |")
    lines = [header, "|" + "---|" * (header.count("|") - 1)]
    for result in results:
        last = result["points"][-1]
        reached = [time_to(result["points"], t) for t in THRESHOLDS]
        lines.append(f"| {result['variant']} | {last['samples_per_ray']:.1f} | "
                     + " | ".join("-" if value is None else f"{value:.1f}" for value in reached)
                     + f" | {last['step']} | {last['psnr']:.2f} | {last['ssim']:.3f} | {100 * last['abs_rel']:.2f}% |"
                     f" {last['render_seconds']:.2f} |")
    lines.append("")
    lines.append(f"Training budget {minutes:g} min per variant (evaluation excluded); test metrics on the "
                 f"first {eval_views} test views; minutes-to-PSNR at the evaluation times "
                 f"{eval_at} min, so they are upper bounds.")
    return "\n".join(lines)


def curve_table(results: list[dict]) -> str:
    """Every evaluation point: training minutes, steps, PSNR, SSIM, depth AbsRel, delta < 1.01,
    opacity in the mask, render seconds per image and peak memory ('-' where a point of an
    older results.json lacks a value)."""
    columns = (("PSNR", "psnr", "{:.2f}"), ("SSIM", "ssim", "{:.3f}"), ("AbsRel", "abs_rel", "{:.2%}"),
               ("δ<1.01", "delta_1.01", "{:.1%}"), ("A in mask", "opacity_in_mask", "{:.3f}"),
               ("render s", "render_seconds", "{:.2f}"), ("peak GB", "peak_memory_gb", "{:.1f}"))
    header = "| variant | training min | steps | " + " | ".join(label for label, _, _ in columns) + " |"
    lines = [header, "|" + "---|" * (header.count("|") - 1)]
    for result in results:
        for point in result["points"]:
            cells = ["-" if point.get(key) is None else template.format(point[key]) for _, key, template in columns]
            lines.append(f"| {result['variant']} | {point['train_seconds'] / 60:.1f} | {point['step']} | "
                         + " | ".join(cells) + " |")
    return "\n".join(lines)


def write_report(results: list[dict], out: Path, minutes: float, eval_views: int, eval_at: str) -> str:
    """results.md (the summary table and every evaluation point), psnr_vs_time.png and the two
    Pareto plots in ``out``."""
    table = markdown_table(results, minutes, eval_views, eval_at) + "\n\nEvery evaluation:\n\n" + curve_table(results)
    files.write_text(out / "results.md", table + "\n")
    plots.psnr_against_time(results, out / "psnr_vs_time.png")
    plots.pareto_plots(results, "train_seconds", "training time (min)", out / "error_vs_training_time.png")
    plots.pareto_plots(results, "render_seconds", "render time per image (s)", out / "error_vs_render_time.png")
    return table


def any_nan(results: list[dict]) -> bool:
    """Whether a variant's final PSNR is NaN."""
    return any(math.isnan(result["points"][-1]["psnr"]) for result in results)
