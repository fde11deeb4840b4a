"""Score rendered views against the dataset: PSNR, SSIM and the depth metrics, per view and averaged."""

from __future__ import annotations

import time
from pathlib import Path

from mi_nerf.data import files, splits
from mi_nerf.errors import fault_point
from mi_nerf.data.rays import RayTable
from mi_nerf.evaluation import metrics
from mi_nerf.model import NeRFModel
from mi_nerf.rendering.images import RenderedImage, chosen_estimator, render_split, render_view


def score_view(image: RenderedImage, split: splits.Split, table: RayTable, index: int) -> dict:
    """PSNR and SSIM of one rendered view, and the depth metrics of :func:`mi_nerf.evaluation.metrics.view_metrics`
    (AbsRel, SqRel, RMSE, RMSE-log, MAE, deltas, mask IoU and the invalid-pixel counts) on the
    ground-truth mask when the split has depth."""
    target = table.target_image(index, split.intrinsics)
    scores = {"view": f"r_{index}", "psnr": metrics.psnr(image.colour, target), "ssim": metrics.ssim(image.colour, target)}
    if split.depth is not None:
        scores.update(metrics.view_metrics(image.z_depth, image.opacity, split.depth[index],
                                              split.depth_mask[index]))
    return scores


def score_views(model: NeRFModel, split: splits.Split, chunk: int, depth: str | None = None,
                out: str | Path | None = None, progress: bool = False,
                table: RayTable | None = None) -> tuple[list[dict], list[float]]:
    """Render every view of ``split`` in chunks of ``chunk`` rays with the ``depth`` estimator
    and score it (:func:`score_view`); with ``out``, the images are also written there
    (mi_nerf.rendering.images.render_split, a progress bar when ``progress``).

    Returns (the per-view scores, each view's seconds from the start of its render to its
    image: the render, and with ``out`` the writing of its files). ``table``: the split's
    rays, when the caller already built them.
    """
    table = RayTable(split) if table is None else table
    if out is None:
        images = ((index, render_view(model, table, index, split.intrinsics, chunk, depth))
                  for index in range(len(split)))
    else:
        images = render_split(model, split, out, chunk, progress, table, depth)
    scores, seconds = [], []
    started = time.perf_counter()
    for index, image in images:
        seconds.append(time.perf_counter() - started)
        scores.append(score_view(image, split, table, index))
        fault_point("view")
        started = time.perf_counter()
    return scores, seconds


def score_split(model: NeRFModel, split: splits.Split, out: str | Path, chunk: int, progress: bool = True,
                depth: str | None = None) -> dict:
    """Render every view of ``split`` into ``out``, score it (:func:`score_views`), and write
    ``out/metrics.json``.

    Returns {"split", "depth": the estimator (``depth``, or when None the model's default,
    mi_nerf.rendering.images.default_estimator), "mean": :func:`summarise` of the views,
    "views": per-view scores}.
    """
    depth = chosen_estimator(model, depth)
    views, _ = score_views(model, split, chunk, depth, out, progress)
    result = {"split": split.name, "depth": depth, "mean": summarise(views), "views": views}
    files.write_json(Path(out) / "metrics.json", result)
    return result


def summarise(views: list[dict]) -> dict:
    """Mean of every float metric over views (NaN entries are left out of the mean); integer
    counts (valid_pixels, invalid_prediction, ...) are summed."""
    keys = [key for key, value in views[0].items() if isinstance(value, float)]
    mean = {key: metrics.nan_mean([view[key] for view in views]) for key in keys}
    counts = [key for key, value in views[0].items() if isinstance(value, int) and not isinstance(value, bool)]
    mean.update({key: int(sum(view[key] for view in views)) for key in counts})
    return mean


def format_summary(result: dict) -> str:
    """A short table of the mean metrics of an evaluation result."""
    mean = result["mean"]
    rows = [("PSNR (dB)", "psnr", "{:.2f}"), ("SSIM", "ssim", "{:.4f}"), ("depth AbsRel", "abs_rel", "{:.4f}"),
            ("depth RMSE", "rmse", "{:.4f}"), ("depth MAE", "mae", "{:.4f}"), ("depth d<1.01", "delta_1.01", "{:.4f}"),
            ("depth d<1.25", "delta_1.25", "{:.4f}"), ("mask IoU", "mask_iou", "{:.4f}"),
            ("A in mask", "opacity_in_mask", "{:.4f}"), ("A outside", "opacity_outside", "{:.4f}"),
            ("invalid depth", "invalid_prediction", "{} px")]
    lines = [f"{result['split']}: {len(result['views'])} views, {result.get('depth', 'expected')} depth"]
    lines += [f"  {label:<13} {template.format(mean[key])}" for label, key, template in rows if key in mean]
    return "\n".join(lines)
