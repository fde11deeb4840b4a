"""Render whole images from a trained model, write them, and score them against the dataset.

Images are rendered in chunks of ``chunk`` rays (bounded memory); the last chunk is padded
to the full size so every chunk reuses the same compiled kernels. Outputs per view:
``r_{i}.png`` (RGB composited on white, 8-bit sRGB like the dataset) and
``r_{i}_depth.exr`` with ``Z`` = the z-depth of the chosen estimator and ``A`` = accumulated
opacity; ``render.json`` in the folder records the estimator:

- ``expected``: sum w z / sum w, the mean termination depth given a hit (0 where the
  opacity is ~0). Right for a surface the field has made opaque; a translucent field, or
  fog in front of or behind the surface, pulls it off the surface.
- ``median``: where the transmittance crosses 1/2 (mi_nerf.render.median_distance; 0 where
  the opacity stays <= 1/2). Robust to thin fog and floaters, and exactly the surface of a
  sharp density step; it cannot average two surfaces (a glass pane in front of an object
  gives the nearer one that blocks half the light).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import drjit as dr
import numpy as np

from mi_nerf import cameras, data, files, metrics
from mi_nerf.model import NeRFModel
from mi_nerf.rays import RayTable

DEPTH_ESTIMATORS = ("expected", "median")


@dataclass
class RenderedImage:
    """colour (H, W, 3) on white in [0, 1]; opacity, z_depth, distance (H, W) float32; the
    samples the fields were evaluated at per rendered ray (the last chunk's padding included)."""

    colour: np.ndarray
    opacity: np.ndarray
    z_depth: np.ndarray
    distance: np.ndarray
    samples_per_ray: float = 0.0


def render_view(model: NeRFModel, table: RayTable, view_index: int, intrinsics: cameras.Intrinsics,
                chunk: int, depth: str = "expected", packed: bool = True) -> RenderedImage:
    """Render image ``view_index`` of ``table`` deterministically (no jitter); ``depth``: the
    estimator of ``z_depth`` (module docstring). ``distance`` is always the expected one.
    ``packed``: see :meth:`NeRFModel.render`."""
    if depth not in DEPTH_ESTIMATORS:
        raise ValueError(f"unknown depth estimator {depth!r}")
    pixels = intrinsics.width * intrinsics.height
    chunk = min(chunk, pixels)
    first = view_index * pixels
    parts = {"colour": [], "opacity": [], "z_depth": [], "distance": []}
    samples = 0
    for start in range(0, pixels, chunk):
        count = min(chunk, pixels - start)
        indices = np.arange(first + start, first + start + chunk, dtype=np.uint32)
        indices[count:] = first + start + count - 1  # pad: same kernel for every chunk
        with dr.suspend_grad():
            batch = table.gather(indices)
            rendered = model.render(batch, packed)
            samples += rendered.coarse_samples + rendered.fine_samples
            output = rendered.final
            z_depth = output.z_depth if depth == "expected" else output.median_distance * batch.z_scale
            dr.eval(output.colour, output.opacity, z_depth, output.distance)  # one launch, not four
            parts["colour"].append(output.colour.numpy()[:, :count].T)
            parts["opacity"].append(output.opacity.numpy()[:count])
            parts["z_depth"].append(z_depth.numpy()[:count])
            parts["distance"].append(output.distance.numpy()[:count])
    shape = (intrinsics.height, intrinsics.width)
    return RenderedImage(np.clip(np.concatenate(parts["colour"]), 0.0, 1.0).reshape(*shape, 3),
                         *(np.concatenate(parts[key]).reshape(shape).astype(np.float32)
                           for key in ("opacity", "z_depth", "distance")),
                         samples / (chunk * len(range(0, pixels, chunk))))


def render_split(model: NeRFModel, split: data.Split, out: str | Path, chunk: int, progress: bool = True,
                 table: RayTable | None = None, depth: str = "expected"):
    """Render every view of ``split`` into folder ``out``; yields (index, RenderedImage).

    ``table``: the split's rays, when the caller already built them.
    """
    from tqdm import tqdm

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files.write_json(out / "render.json", {"split": split.name, "views": len(split), "depth": depth,
                                           "depth_channels": "Z = z-depth of the estimator, A = accumulated opacity"})
    table = RayTable(split) if table is None else table
    for index in tqdm(range(len(split)), desc=f"render {split.name}", unit="view", disable=not progress):
        image = render_view(model, table, index, split.intrinsics, chunk, depth)
        files.write_png(out / f"r_{index}.png", image.colour)
        files.write_exr(out / f"r_{index}_depth.exr", {"Z": image.z_depth, "A": image.opacity})
        yield index, image


def score_view(image: RenderedImage, split: data.Split, table: RayTable, index: int) -> dict:
    """PSNR and SSIM of one rendered view, and the depth metrics of :func:`mi_nerf.metrics.view_metrics`
    (AbsRel, SqRel, RMSE, RMSE-log, MAE, deltas, mask IoU and the invalid-pixel counts) on the
    ground-truth mask when the split has depth."""
    target = table.target_image(index, split.intrinsics)
    scores = {"view": f"r_{index}", "psnr": metrics.psnr(image.colour, target), "ssim": metrics.ssim(image.colour, target)}
    if split.depth is not None:
        scores.update(metrics.view_metrics(image.z_depth, image.opacity, split.depth[index],
                                              split.depth_mask[index]))
    return scores


def score_split(model: NeRFModel, split: data.Split, out: str | Path, chunk: int, progress: bool = True,
                depth: str = "expected") -> dict:
    """Render every view of ``split`` into ``out``, score it, and write ``out/metrics.json``.

    Returns {"split", "depth": the estimator, "mean": :func:`summarise` of the views,
    "views": per-view scores}.
    """
    table = RayTable(split)
    views = [score_view(image, split, table, index)
             for index, image in render_split(model, split, out, chunk, progress, table, depth)]
    result = {"split": split.name, "depth": depth, "mean": summarise(views), "views": views}
    files.write_json(Path(out) / "metrics.json", result)
    return result


def summarise(views: list[dict]) -> dict:
    """Mean of every float metric over views (NaN entries are left out of the mean); integer
    counts (valid_pixels, invalid_prediction, ...) are summed."""
    keys = [key for key, value in views[0].items() if isinstance(value, float)]
    mean = {key: float(np.nanmean([view[key] for view in views])) for key in keys}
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
