"""What the viewer can show of a rendered frame, as 8-bit RGB pictures (H, W, 3) uint8.

- ``colour``: the rendered colour on white;
- ``depth``: the z-depth of the chosen estimator through the turbo colour map on the scene's
  [near, far] (white where nothing was hit);
- ``opacity``: the accumulated opacity, black (0) to white (1);
- ``depth error``: only at a dataset camera with a ground-truth depth EXR: |p - g| / g with
  the colours of ``depth-eval``'s heat maps (mi_nerf.evaluation.plots.depth_error_colours)
  and that view's metrics, computed by the same function depth-eval scores a view with
  (mi_nerf.evaluation.metrics.view_metrics, on the ground-truth mask).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mi_nerf.evaluation import metrics, plots
from mi_nerf.rendering.images import RenderedImage

COLOUR, DEPTH, OPACITY, DEPTH_ERROR = "colour", "depth", "opacity", "depth error"
OUTPUTS = (COLOUR, DEPTH, OPACITY, DEPTH_ERROR)
ERROR_SCALE = 0.1  # relative error at the top of the error colours, as depth-eval's default --plot-max
MISS_DEPTH = 150.0  # scene units: viser's depth compositing puts a pixel that hit nothing behind everything


@dataclass(frozen=True)
class GroundTruth:
    """A dataset view's exact depth: ``depth`` z-depth (H, W) and ``alpha`` A (H, W), float32,
    as read from its EXR; ``name`` says which view (e.g. ``test r_3``)."""

    name: str
    depth: np.ndarray
    alpha: np.ndarray


def to_bytes(image: np.ndarray) -> np.ndarray:
    """[0, 1] float (H, W, C) -> uint8, rounded."""
    return np.round(np.clip(image, 0.0, 1.0) * 255.0).astype(np.uint8)


def depth_colours(z_depth: np.ndarray, near: float, far: float) -> np.ndarray:
    """(H, W, 3) uint8: turbo of (z - near) / (far - near), clipped to [0, 1]; white where z <= 0 (no hit)."""
    import matplotlib

    scaled = np.clip((z_depth - near) / max(far - near, 1e-9), 0.0, 1.0)
    image = matplotlib.colormaps["turbo"](scaled)[..., :3]
    image[~(z_depth > 0)] = 1.0
    return to_bytes(image)


def error_picture(image: RenderedImage, truth: GroundTruth) -> tuple[np.ndarray, dict]:
    """(the relative depth error in depth-eval's heat-map colours (H, W, 3) uint8, the view's
    metrics: METRIC_KEYS of mi_nerf.evaluation.metrics, e.g. ``abs_rel`` and ``delta_1.01``)."""
    arrays = (image.z_depth, image.opacity, truth.depth, truth.alpha)
    relative, region, invalid = metrics.relative_error_map(*arrays)
    return to_bytes(plots.depth_error_colours(relative, region, invalid, ERROR_SCALE)[..., :3]), \
        metrics.view_metrics(*arrays)


def picture(output: str, image: RenderedImage, near: float, far: float) -> np.ndarray:
    """The (H, W, 3) uint8 picture of ``output`` (colour, depth or opacity) of ``image``."""
    if output == COLOUR:
        return to_bytes(image.colour)
    if output == DEPTH:
        return depth_colours(image.z_depth, near, far)
    if output == OPACITY:
        return to_bytes(np.repeat(image.opacity[..., None], 3, axis=-1))
    raise ValueError(f"unknown output {output!r}")


def compositing_depth(image: RenderedImage) -> np.ndarray:
    """(H, W) z-depth for viser to hide scene objects (the box, the frustums) behind the render:
    the rendered z-depth where the opacity is at least 1/2, MISS_DEPTH elsewhere."""
    return np.where(image.opacity >= 0.5, image.z_depth, MISS_DEPTH).astype(np.float32)


def format_metrics(values: dict) -> str:
    """'AbsRel 0.012345 · δ<1.01 0.8123' (NaN where the view has no valid pixel)."""
    def number(key):
        value = values[key]
        return "nan" if not math.isfinite(value) else f"{value:.6f}"

    return f"AbsRel {number('abs_rel')} · δ<1.01 {number('delta_1.01')}"
