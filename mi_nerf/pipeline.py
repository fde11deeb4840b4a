"""The reference report's staged pipeline (its Table 2), at the reference scale or a CPU scale.

1. SingleNeRF with foreground-weighted pixel sampling (non-background pixels twice as likely);
2. the same model without it;
3. the single model copied into both coarse and fine, trained as a DoubleNeRF;
4. fine-tuning with more samples and a lower learning rate.

Each stage is an ordinary training run in ``OUT/<stage>`` (config.json, metrics.jsonl,
checkpoint.npz) that starts from the previous stage's parameters with a fresh Adam and
schedule, and is scored on the val split (PSNR, SSIM, depth metrics) into
``OUT/<stage>/val/metrics.json``. A finished stage is skipped when the pipeline is rerun.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from mi_nerf import config as configuration
from mi_nerf import data, evaluate, files, train


@dataclass(frozen=True)
class Stage:
    """One training stage: a folder name, what it does, and its config overrides."""

    name: str
    description: str
    overrides: tuple[str, ...]


def _stages(iterations, single_samples, double_samples, finetune_samples, rates, gammas) -> list[Stage]:
    return [
        Stage("1-single-augmented", "SingleNeRF with foreground-weighted sampling",
              (f"iterations={iterations[0]}", f"samples_coarse={single_samples}", "samples_fine=0",
               "foreground_weight=2", f"learning_rate={rates[0]}", f"gamma={gammas[0]}")),
        Stage("2-single", "+ SingleNeRF without it",
              (f"iterations={iterations[1]}", f"samples_coarse={single_samples}", "samples_fine=0",
               f"learning_rate={rates[1]}", f"gamma={gammas[1]}")),
        Stage("3-double", "+ copied into coarse and fine, DoubleNeRF",
              (f"iterations={iterations[2]}", f"samples_coarse={double_samples[0]}",
               f"samples_fine={double_samples[1]}", f"learning_rate={rates[2]}", f"gamma={gammas[2]}")),
        Stage("4-finetune", "+ fine-tuned with more samples and a lower rate",
              (f"iterations={iterations[3]}", f"samples_coarse={finetune_samples[0]}",
               f"samples_fine={finetune_samples[1]}", f"learning_rate={rates[3]}", f"gamma={gammas[3]}")),
    ]


SCALES = {
    # The reference's Table 2: 8 x 256, 4096 rays, StepLR every 1000 steps.
    "seed": ("seed-single", _stages((10000, 10000, 20000, 30000), 256, (96, 128), (256, 96),
                                    (5e-4, 5e-4, 1e-4, 1e-5), (0.9, 0.9, 0.9, 0.99))),
    # The same structure (iterations 1 : 1 : 2 : 3, the same sample ratios and rates) on the
    # `cpu` preset's network, StepLR every 100 steps.
    "cpu": ("cpu", _stages((200, 200, 400, 600), 64, (24, 32), (64, 24),
                           (2e-3, 2e-3, 4e-4, 4e-5), (0.9, 0.9, 0.9, 0.99))),
}
COMMON = ("schedule=step", "validate_every=0")


def stage_config(scale: str, stage: Stage, extra: list[str]) -> configuration.TrainConfig:
    """The resolved config of one stage at ``scale``."""
    preset, _ = SCALES[scale]
    step_size = "step_size=1000" if scale == "seed" else "step_size=100"
    return configuration.resolve(preset, None, [*COMMON, step_size, *stage.overrides, *extra])


def score(run: Path, dataset: Path, split_name: str = "val", views: int | None = None) -> dict:
    """Render and score a finished run on a split; writes RUN/<split>/metrics.json."""
    model, config, _ = train.load_trained_model(run)
    split = data.load_split(dataset, split_name)
    if views:
        split = data.first_views(split, views)
    return evaluate.score_split(model, split, run / split_name, config.chunk, progress=False)


def run(dataset: str | Path, out: str | Path, scale: str = "cpu", extra: list[str] = (), views: int | None = None,
        progress: bool = True) -> list[dict]:
    """Run (or finish) every stage; returns one summary dict per stage."""
    dataset, out = Path(dataset), Path(out)
    summaries, previous = [], None
    for stage in SCALES[scale][1]:
        folder = out / stage.name
        config = stage_config(scale, stage, list(extra))
        if not (folder / "val" / "metrics.json").exists():
            trainer = train.Trainer(dataset, folder, config, progress=progress)
            if (folder / train.CHECKPOINT).exists():
                trainer.load_checkpoint(folder / train.CHECKPOINT)
            elif previous is not None:
                trainer.initialise_from(previous / train.CHECKPOINT)
            trainer.fit()
            score(folder, dataset, "val", views)
        result = files.read_json(folder / "val" / "metrics.json")
        summaries.append({"stage": stage.name, "description": stage.description, **result["mean"]})
        previous = folder
    return summaries
