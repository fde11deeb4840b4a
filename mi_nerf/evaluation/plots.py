"""Every figure mi_nerf draws (matplotlib's object API, no global pyplot state; atomic PNG
writes). Where a colour means a number, the figure has a colour bar; every panel of a grid
has a title.

- depth-eval: :func:`depth_error_heat_map` (its colours, :func:`depth_error_colours`, are also the
  viewer's), :func:`error_histogram`;
- the speed-against-error sweep (mi_nerf.studies.sweep): :func:`psnr_against_time`,
  :func:`pareto_plots` with :func:`pareto_front`;
- the reference experiments (mi_nerf.studies.experiments): :func:`validation_curves`,
  :func:`image_grid`, :func:`encoding_comparison`.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from mi_nerf.data import files

OUTSIDE_COLOUR = (0.85, 0.85, 0.85, 1.0)  # pixels outside the mask
INVALID_COLOUR = (1.0, 0.0, 1.0, 1.0)     # mask pixels excluded as invalid
ERROR_COLOUR_MAP = "viridis"              # relative depth error, 0 .. scale


def _figure(width: float, height: float):
    from matplotlib.figure import Figure

    return Figure(figsize=(width, height), dpi=110, layout="constrained")


def save(figure, path: str | Path) -> None:
    """Write ``figure`` as a PNG, atomically."""
    with files.atomic_path(path) as temporary:
        figure.savefig(temporary, format="png")


def _bare(axis) -> None:
    axis.set_xticks([])
    axis.set_yticks([])


# --------------------------------------------------------------------------- depth-eval


def depth_error_colours(relative: np.ndarray, region: np.ndarray, invalid: np.ndarray, scale: float = 0.1
                        ) -> np.ndarray:
    """RGBA (H, W, 4) in [0, 1] of the relative error (H, W) on the mask, the colours of the
    heat maps: viridis on [0, scale] (clipped above), grey outside ``region``, magenta where
    ``invalid``."""
    import matplotlib

    image = matplotlib.colormaps[ERROR_COLOUR_MAP](np.clip(np.nan_to_num(relative, nan=0.0) / scale, 0.0, 1.0))
    image[~region] = OUTSIDE_COLOUR
    image[invalid] = INVALID_COLOUR
    return image


def depth_error_heat_map(path: Path, relative: np.ndarray, region: np.ndarray, invalid: np.ndarray, title: str,
                         scale: float = 0.1) -> None:
    """A PNG of the relative error on the mask (:func:`depth_error_colours`), with a colour bar."""
    import matplotlib
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    from matplotlib.ticker import PercentFormatter

    colour_map = matplotlib.colormaps[ERROR_COLOUR_MAP]
    norm = Normalize(0.0, scale)
    image = depth_error_colours(relative, region, invalid, scale)
    height, width = relative.shape
    inches = float(np.clip(height / 100, 3.0, 8.0))
    figure = _figure(inches * width / height + 1.6, inches + 0.8)
    axis = figure.add_subplot()
    axis.imshow(image, interpolation="nearest")
    _bare(axis)
    axis.set_title(title, fontsize=9)
    axis.set_xlabel("grey: outside the mask   magenta: invalid (excluded)", fontsize=8)
    bar = figure.colorbar(ScalarMappable(norm, colour_map), ax=axis, extend="max")
    bar.set_label("|p - g| / g")
    bar.ax.yaxis.set_major_formatter(PercentFormatter(1.0))
    save(figure, path)


def error_histogram(path: Path, counts: np.ndarray, edges: np.ndarray, below: int, above: int, title: str) -> None:
    """A PNG histogram of relative depth errors on a log-scale x, with the cumulative fraction.

    counts: pixels per bin of ``edges``; below, above: pixels under the first and at or over
    the last edge (they count in the cumulative fraction).
    """
    figure = _figure(7, 4)
    axis = figure.add_subplot()
    axis.stairs(counts, edges, fill=True, alpha=0.7, label="pixels")
    axis.set_xscale("log")
    axis.set_xlim(edges[0], edges[-1])
    axis.set_xlabel("relative error |p - g| / g")
    axis.set_ylabel("pixels per bin")
    for threshold in (0.01, 0.05, 0.25):
        axis.axvline(threshold, color="grey", linestyle="--", linewidth=0.8)
    total = int(counts.sum()) + below + above
    if total:
        cumulative = axis.twinx()
        cumulative.plot(edges[1:], (below + np.cumsum(counts)) / total, color="black", linewidth=1.0)
        cumulative.set_ylim(0, 1)
        cumulative.set_ylabel("fraction below (line)")
    axis.set_title(title, fontsize=8)
    save(figure, path)


# --------------------------------------------------------------------------- speed against error


def pareto_front(points: list[tuple[float, float]], lower_is_better: bool) -> list[tuple[float, float]]:
    """The (cost, error) points that no other point beats on both: sorted by cost, each
    strictly better in error than every cheaper one."""
    sign = 1.0 if lower_is_better else -1.0
    front, best = [], math.inf
    for cost, value in sorted(points, key=lambda point: (point[0], sign * point[1])):  # the best of equal costs first
        if sign * value < best:
            front.append((cost, value))
            best = sign * value
    return front


def psnr_against_time(results: list[dict], path: Path) -> None:
    """Test PSNR against training minutes, one line per variant of a sweep."""
    figure = _figure(6, 4)
    axis = figure.add_subplot()
    for result in results:
        axis.plot([p["train_seconds"] / 60 for p in result["points"]], [p["psnr"] for p in result["points"]],
                  marker="o", label=result["variant"])
    axis.set_xlabel("training time (min)")
    axis.set_ylabel("test PSNR (dB)")
    axis.grid(alpha=0.3)
    axis.legend(fontsize=8)
    save(figure, path)


def pareto_plots(results: list[dict], key: str, label: str, path: Path) -> None:
    """PSNR and depth AbsRel against ``key`` ('train_seconds': every evaluation point,
    connected per variant, in minutes; 'render_seconds': each variant's final model, log
    scale), with the Pareto front as a dashed black line."""
    figure = _figure(10, 4)
    axes = figure.subplots(1, 2)
    divisor = 60 if key == "train_seconds" else 1
    for axis, metric, scale, lower in ((axes[0], "psnr", 1, False), (axes[1], "abs_rel", 100, True)):
        everything = []
        for result in results:
            points = result["points"] if key == "train_seconds" else result["points"][-1:]
            xs = [p[key] / divisor for p in points]
            ys = [scale * p[metric] for p in points]
            axis.plot(xs, ys, marker="o", markersize=4, label=result["variant"])
            everything += zip(xs, ys)
        front = pareto_front(everything, lower)
        axis.step([x for x, _ in front], [y for _, y in front], where="post", color="black", linestyle="--",
                  linewidth=1, label="Pareto front")
        axis.set_xlabel(label)
        axis.grid(alpha=0.3)
        if key == "render_seconds":
            axis.set_xscale("log")
    axes[0].set_ylabel("test PSNR (dB, higher is better)")
    axes[1].set_ylabel("depth AbsRel (%, lower is better)")
    axes[1].legend(fontsize=7)
    save(figure, path)


# --------------------------------------------------------------------------- the experiments


def validation_curves(title: str, curves: list[tuple[str, list[int], list[float], bool]], boundaries: list[int],
                      path: Path) -> None:
    """Val PSNR against cumulative iteration. curves: (label, steps, PSNRs, dashed); the
    stage boundaries are drawn as thin grey lines."""
    figure = _figure(7, 4)
    axis = figure.add_subplot()
    for label, steps, values, dashed in curves:
        axis.plot(steps, values, linestyle="--" if dashed else "-", marker=None if dashed else ".", label=label)
    for boundary in boundaries:
        axis.axvline(boundary, color="grey", linewidth=0.5)
    axis.set_xlabel("cumulative iteration")
    axis.set_ylabel("val PSNR (dB, first val view)")
    axis.set_title(title)
    axis.grid(alpha=0.3)
    axis.legend(fontsize=7)
    save(figure, path)


def image_grid(title: str, target: np.ndarray, ground_depth: np.ndarray, mask: np.ndarray,
               rows: list[tuple[str, np.ndarray, np.ndarray, np.ndarray, np.ndarray]], error_scale: float,
               path: Path) -> None:
    """One row per model: colour ground truth / prediction / |error| x 4, then depth ground
    truth / prediction / relative error on the mask, with titled columns and colour bars.

    target: (H, W, 3) on white; ground_depth, mask: (H, W); rows: (label, colour (H, W, 3),
    z-depth (H, W), opacity (H, W), relative error (H, W), NaN off the mask).
    """
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize

    hit = ground_depth[mask > 0]
    depth_norm = Normalize(*((float(hit.min()), float(hit.max())) if hit.size else (0.0, 1.0)))
    error_norm = Normalize(0.0, error_scale)
    titles = ("colour: ground truth", "colour: prediction", "colour: |error| x 4", "depth: ground truth",
              "depth: prediction (A > 0.5)", f"depth: relative error (0-{error_scale:.0%})")
    figure = _figure(13, 2.2 * len(rows) + 0.8)
    axes = figure.subplots(len(rows), 6, squeeze=False)
    for row_index, (axes_row, (label, colour, depth, opacity, relative)) in enumerate(zip(axes, rows)):
        panels = (target, colour, np.clip(4 * np.abs(colour - target), 0, 1), np.where(mask > 0, ground_depth, np.nan),
                  np.where(opacity > 0.5, depth, np.nan), relative)
        for column, (axis, panel) in enumerate(zip(axes_row, panels)):
            if column < 3:
                axis.imshow(panel)
            elif column < 5:
                axis.imshow(panel, cmap="viridis", norm=depth_norm)
            else:
                axis.imshow(panel, cmap="magma", norm=error_norm)
            _bare(axis)
            if row_index == 0:
                axis.set_title(titles[column], fontsize=8)
        axes_row[0].set_ylabel(label, fontsize=8)
    figure.colorbar(ScalarMappable(depth_norm, "viridis"), ax=axes[:, 3:5], shrink=0.8, label="z-depth (scene units)")
    figure.colorbar(ScalarMappable(error_norm, "magma"), ax=axes[:, 5], shrink=0.8, label="|p - g| / g", extend="max")
    figure.suptitle(title, fontsize=9)
    save(figure, path)


def encoding_comparison(title: str, views: list[tuple[np.ndarray, np.ndarray, np.ndarray]], labels: tuple[str, str, str],
                        path: Path) -> None:
    """Rows of (ground truth, without encoding, with encoding) images, titled by ``labels``."""
    figure = _figure(7.5, 2.5 * len(views) + 0.4)
    axes = figure.subplots(len(views), 3, squeeze=False)
    for row_index, (axes_row, images) in enumerate(zip(axes, views)):
        for axis, image, label in zip(axes_row, images, labels):
            axis.imshow(image)
            _bare(axis)
            if row_index == 0:
                axis.set_title(label, fontsize=7)
    figure.suptitle(title, fontsize=9)
    save(figure, path)
