"""The scores of a trained run folder on a split of its dataset, rendered once and read back
afterwards (the staged pipeline's val scores, the depth table's test scores)."""

from __future__ import annotations

from pathlib import Path

from mi_nerf import memory
from mi_nerf.config import SDFFieldConfig
from mi_nerf.data import files, splits
from mi_nerf.evaluation import scoring
from mi_nerf.rendering import images
from mi_nerf.training import checkpoint, run_folder


def run_estimators(run: Path) -> tuple[str, ...]:
    """The depth estimators ``run`` offers, its default first
    (mi_nerf.rendering.images.offered_estimators), from its config alone."""
    config, _ = run_folder.open_run(run)
    return images.offered_estimators(isinstance(config.field, SDFFieldConfig))


def trained_steps(run: Path) -> int | None:
    """The last step ``run``'s metrics log recorded, None when it has none."""
    steps = [record["step"] for record in run_folder.read_metrics(run) if "step" in record]
    return steps[-1] if steps else None


def score_run(run: Path, dataset: Path, split_name: str, out: Path | None = None, views: int | None = None,
              depth: str | None = None, progress: bool = False) -> dict:
    """The metrics.json of ``run``'s model on split ``split_name`` of ``dataset`` (its first
    ``views`` views when given; ``depth``: the estimator, None for the run's default), in ``out`` (default
    ``run/<split_name>``) with the rendered images (mi_nerf.evaluation.scoring.score_split,
    chunks from the run's memory budget). A folder that already holds a metrics.json is only
    read back, so a rerun skips what is scored. Returns the file's content (non-finite
    values as null)."""
    out = run / split_name if out is None else out
    if not (out / "metrics.json").exists():
        model, config, _ = checkpoint.load_trained_model(run)
        split = splits.load_split(dataset, split_name)
        if views:
            split = splits.first_views(split, views)
        scoring.score_split(model, split, out, memory.render_chunk(config), progress, depth)
    return files.read_json(out / "metrics.json")
