"""The reference report's staged pipeline (its Table 2) and its two ablations (its Table 3),
at the reference scale or a CPU scale.

Pipeline stages:
1. SingleNeRF with foreground-weighted pixel sampling (non-background pixels twice as likely);
2. the same model without it;
3. the single model copied into both coarse and fine, trained as a DoubleNeRF;
4. fine-tuning with more samples and a lower learning rate.

Ablations, each trained from scratch: a SingleNeRF without positional encoding for as many
iterations as stages 1 + 2, and a DoubleNeRF for 5/7 of the pipeline's total iterations
(the reference's 50k against 70k).

Each stage or ablation is an ordinary training run in ``OUT/<name>`` (config.json,
metrics.jsonl, checkpoint.npz) that starts from the previous stage's parameters (or from
scratch) with a fresh Adam and schedule, and is scored on the val split (PSNR, SSIM, depth
metrics) into ``OUT/<name>/val/metrics.json``. A finished, scored run is skipped when the
pipeline is rerun; an interrupted one resumes from its checkpoint.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from mi_nerf import config as configuration
from mi_nerf.studies.run_scores import score_run
from mi_nerf.training import loop, run_folder


@dataclass(frozen=True)
class Stage:
    """One training run: a folder name, what it does, and its config overrides."""

    name: str
    description: str
    overrides: tuple[str, ...]


@dataclass(frozen=True)
class Scale:
    """The pipeline and ablations at one scale, on the preset's network."""

    preset: str
    decay_steps: int
    stages: list[Stage]
    ablations: list[Stage]


def _stages(iterations, single_samples, double_samples, finetune_samples, rates, gammas) -> list[Stage]:
    return [
        Stage("1-single-augmented", "SingleNeRF with foreground-weighted sampling",
              (f"optimisation.iterations={iterations[0]}", f"sampling.samples_coarse={single_samples}", "sampling.samples_fine=0",
               "sampling.foreground_weight=2", f"optimisation.learning_rate={rates[0]}", f"optimisation.lr_decay={gammas[0]}")),
        Stage("2-single", "+ SingleNeRF without it",
              (f"optimisation.iterations={iterations[1]}", f"sampling.samples_coarse={single_samples}", "sampling.samples_fine=0",
               f"optimisation.learning_rate={rates[1]}", f"optimisation.lr_decay={gammas[1]}")),
        Stage("3-double", "+ copied into coarse and fine, DoubleNeRF",
              (f"optimisation.iterations={iterations[2]}", f"sampling.samples_coarse={double_samples[0]}",
               f"sampling.samples_fine={double_samples[1]}", f"optimisation.learning_rate={rates[2]}", f"optimisation.lr_decay={gammas[2]}")),
        Stage("4-finetune", "+ fine-tuned with more samples and a lower rate",
              (f"optimisation.iterations={iterations[3]}", f"sampling.samples_coarse={finetune_samples[0]}",
               f"sampling.samples_fine={finetune_samples[1]}", f"optimisation.learning_rate={rates[3]}", f"optimisation.lr_decay={gammas[3]}")),
    ]


def _ablations(iterations, single_samples, double_samples, rate, gamma) -> list[Stage]:
    return [
        Stage("no-encoding", "SingleNeRF without positional encoding",
              (f"optimisation.iterations={iterations[0]}", f"sampling.samples_coarse={single_samples}", "sampling.samples_fine=0",
               "field.position_frequencies=0", "field.direction_frequencies=0", f"optimisation.learning_rate={rate}", f"optimisation.lr_decay={gamma}")),
        Stage("double-scratch", "DoubleNeRF from scratch",
              (f"optimisation.iterations={iterations[1]}", f"sampling.samples_coarse={double_samples[0]}",
               f"sampling.samples_fine={double_samples[1]}", f"optimisation.learning_rate={rate}", f"optimisation.lr_decay={gamma}")),
    ]


SCALES = {
    # The reference's Tables 2 and 3: 8 x 256, 4096 rays, StepLR every 1000 steps.
    "seed": Scale("seed-single", 1000,
                  _stages((10000, 10000, 20000, 30000), 256, (96, 128), (256, 96),
                          (5e-4, 5e-4, 1e-4, 1e-5), (0.9, 0.9, 0.9, 0.99)),
                  _ablations((20000, 50000), 256, (96, 128), 5e-4, 0.9)),
    # The same structure (iterations 1 : 1 : 2 : 3, ablations 2 and 5, the same sample ratios
    # and rates relative to the preset's) on the `cpu` preset's network, StepLR every 100 steps.
    "cpu": Scale("cpu", 100,
                 _stages((200, 200, 400, 600), 64, (24, 32), (64, 24), (2e-3, 2e-3, 4e-4, 4e-5), (0.9, 0.9, 0.9, 0.99)),
                 _ablations((400, 1000), 64, (24, 32), 2e-3, 0.9)),
    # Seconds-long, on the `tiny` preset's network: for tests and smoke runs.
    "tiny": Scale("tiny", 10,
                  _stages((4, 4, 8, 12), 16, (8, 8), (16, 8), (5e-3, 5e-3, 1e-3, 1e-4), (0.9, 0.9, 0.9, 0.99)),
                  _ablations((8, 20), 16, (8, 8), 5e-3, 0.9)),
}
COMMON = ("optimisation.schedule=step", "logging.validate_every=0")


def stage_config(scale: str, stage: Stage, extra: list[str]) -> configuration.TrainConfig:
    """The resolved config of one stage or ablation at ``scale``; ``extra`` overrides come last."""
    chosen = SCALES[scale]
    return configuration.resolve(chosen.preset, None,
                                 [*COMMON, f"optimisation.decay_steps={chosen.decay_steps}", *stage.overrides, *extra])


def run_stage(dataset: Path, folder: Path, config: configuration.TrainConfig, previous: Path | None = None,
              views: int | None = None, progress: bool = True) -> dict:
    """Train one stage (resuming its own checkpoint, or starting from ``previous``'s parameters,
    or from scratch), score it on the val split, and return the mean metrics with
    ``iterations`` and ``train_seconds``. A stage already scored is only read back."""
    if not (folder / "val" / "metrics.json").exists():
        resume = (folder / run_folder.CHECKPOINT).exists()
        initialise = previous / run_folder.CHECKPOINT if previous is not None and not resume else None
        loop.train_in_folder(dataset, folder, config, resume_run=resume, initialise=initialise, progress=progress)
    mean = score_run(folder, dataset, "val", views=views)["mean"]
    return {"iterations": config.optimisation.iterations, "train_seconds": run_folder.training_seconds(folder) or 0.0,
            **mean}


def run(dataset: str | Path, out: str | Path, scale: str = "cpu", extra: list[str] = (), views: int | None = None,
        progress: bool = True) -> list[dict]:
    """Run (or finish) every pipeline stage, each from the previous one; one summary dict per
    stage, with ``cumulative_iterations`` and ``cumulative_seconds`` up to its end."""
    dataset, out = Path(dataset), Path(out)
    summaries, previous, iterations, seconds = [], None, 0, 0.0
    for stage in SCALES[scale].stages:
        summary = run_stage(dataset, out / stage.name, stage_config(scale, stage, list(extra)), previous, views,
                            progress)
        iterations, seconds = iterations + summary["iterations"], seconds + summary["train_seconds"]
        summaries.append({"stage": stage.name, "description": stage.description, **summary,
                          "cumulative_iterations": iterations, "cumulative_seconds": seconds})
        previous = out / stage.name
    return summaries


def run_ablations(dataset: str | Path, out: str | Path, scale: str = "cpu", extra: list[str] = (),
                  views: int | None = None, progress: bool = True) -> list[dict]:
    """Run (or finish) both ablations from scratch; one summary dict each (their cumulative
    iterations and seconds are their own)."""
    dataset, out = Path(dataset), Path(out)
    summaries = []
    for stage in SCALES[scale].ablations:
        summary = run_stage(dataset, out / stage.name, stage_config(scale, stage, list(extra)), None, views, progress)
        summaries.append({"stage": stage.name, "description": stage.description, **summary,
                          "cumulative_iterations": summary["iterations"], "cumulative_seconds": summary["train_seconds"]})
    return summaries


def metric(summary: dict, key: str) -> float:
    """A metric of a summary; NaN where it is missing or null (a view set without valid depth)."""
    value = summary.get(key)
    return math.nan if value is None else float(value)


def markdown_table(pipeline_summaries: list[dict], ablation_summaries: list[dict] = ()) -> str:
    """The reference's Table 4 layout: ablations, then each stage with its PSNR gain over the
    previous stage; plus SSIM, depth AbsRel, delta < 1.01 and training minutes (cumulative
    for the stages)."""
    lines = ["| | model | iterations | training min | val PSNR | gain | SSIM | depth AbsRel | delta < 1.01 |",
             "|---|---|---|---|---|---|---|---|---|"]

    def row(group, summary, gain):
        return (f"| {group} | {summary['description']} | {summary['cumulative_iterations']} | "
                f"{summary['cumulative_seconds'] / 60:.1f} | {summary['psnr']:.2f} | "
                f"{gain} | {metric(summary, 'ssim'):.3f} | {100 * metric(summary, 'abs_rel'):.2f}% | "
                f"{100 * metric(summary, 'delta_1.01'):.1f}% |")

    for summary in ablation_summaries:
        lines.append(row("ablation", summary, ""))
    previous = None
    for summary in pipeline_summaries:
        lines.append(row("pipeline", summary, "" if previous is None else f"{summary['psnr'] - previous:+.2f}"))
        previous = summary["psnr"]
    return "\n".join(lines)
