"""Score predicted depth EXRs against ground-truth depth EXRs (``mi-nerf depth-eval``).

Both inputs use the dataset's channels: ``Z`` = z-depth, ``A`` = hit mask (ground truth) or
accumulated opacity (prediction). With p the predicted and g the true z-depth:

- The *mask* is the ground-truth hit mask, g's ``A`` > 0.5 (``mask="gt"``); with
  ``mask="both"`` the predicted ``A`` > 0.5 is required too. A NaN ``A`` counts as no hit
  (and such pixels are counted in ``invalid_alpha``).
- Pixels of the mask whose prediction is NaN, +-inf or <= 0 are counted in
  ``invalid_prediction``; pixels of the mask whose ground truth is NaN, +-inf or <= 0 are
  counted in ``invalid_ground_truth`` (a pixel can count in both). Both kinds are excluded
  from the metrics, never averaged; the remaining pixels are ``valid_pixels``.
- On the valid pixels: AbsRel = mean |p - g| / g, SqRel = mean (p - g)^2 / g,
  RMSE = sqrt(mean (p - g)^2), RMSE-log = sqrt(mean (ln p - ln g)^2), MAE = mean |p - g|,
  and delta_t = fraction of pixels with max(p / g, g / p) < t for t = 1.01, 1.05, 1.25.
- ``mask_iou`` = |P and G| / |P or G| over all pixels, with P = predicted ``A`` > 0.5 and
  G = ground-truth ``A`` > 0.5 (1 when both are empty: they agree).
- A view without valid pixels (empty mask, or every mask pixel invalid) gets NaN depth
  metrics; it is listed in ``empty_views`` and left out of the mean.
- ``mean`` is the mean over views of the per-view metrics (each view weighs the same,
  whatever its number of mask pixels; ``mask_iou`` over all views), and its counts are totals.
  ``pooled`` treats all valid pixels of all views as one set (larger views weigh more;
  ``mask_iou`` = total intersection / total union).

Everything is computed in float64. Nothing is written until every file has been read and
checked, so a bad input leaves no partial output.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field, fields
from pathlib import Path

import numpy as np

from mi_nerf import files
from mi_nerf.errors import UserError

DELTA_THRESHOLDS = (1.01, 1.05, 1.25)
DELTA_KEYS = tuple(f"delta_{threshold}" for threshold in DELTA_THRESHOLDS)
METRIC_KEYS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "mae", *DELTA_KEYS)
COUNT_KEYS = ("mask_pixels", "valid_pixels", "invalid_prediction", "invalid_ground_truth", "invalid_alpha")
MASK_MODES = ("gt", "both")
CHANNELS = ("Z", "A")
FILE_PATTERN = re.compile(r"r_(\d+)_depth\.exr")
HISTOGRAM_EDGES = np.logspace(-6, 1, 7 * 20 + 1)  # relative error 1e-6 .. 10, 20 bins per decade


@dataclass
class Sums:
    """Sufficient statistics of one view (or several, added): metrics follow from these."""

    valid: int = 0
    abs_rel: float = 0.0
    sq_rel: float = 0.0
    squared: float = 0.0
    squared_log: float = 0.0
    absolute: float = 0.0
    deltas: tuple[int, ...] = (0,) * len(DELTA_THRESHOLDS)
    intersection: int = 0
    union: int = 0
    mask_pixels: int = 0
    invalid_prediction: int = 0
    invalid_ground_truth: int = 0
    invalid_alpha: int = 0

    def __add__(self, other: Sums) -> Sums:
        values = {}
        for item in fields(self):
            mine, theirs = getattr(self, item.name), getattr(other, item.name)
            values[item.name] = (tuple(a + b for a, b in zip(mine, theirs)) if isinstance(mine, tuple)
                                 else mine + theirs)
        return Sums(**values)

    def metrics(self) -> dict:
        """The metric and count dictionary (NaN metrics when there is no valid pixel)."""
        n = self.valid
        if n == 0:
            result = {key: math.nan for key in METRIC_KEYS}
        else:
            result = {"abs_rel": self.abs_rel / n, "sq_rel": self.sq_rel / n, "rmse": math.sqrt(self.squared / n),
                      "rmse_log": math.sqrt(self.squared_log / n), "mae": self.absolute / n}
            result.update({key: count / n for key, count in zip(DELTA_KEYS, self.deltas)})
        result["mask_iou"] = self.intersection / self.union if self.union else 1.0
        result.update(mask_pixels=self.mask_pixels, valid_pixels=n, invalid_prediction=self.invalid_prediction,
                      invalid_ground_truth=self.invalid_ground_truth, invalid_alpha=self.invalid_alpha)
        return result


@dataclass
class _Masks:
    region: np.ndarray        # pixels scored (before validity): GT hit [and predicted hit]
    valid: np.ndarray         # region pixels with finite, positive p and g
    invalid: np.ndarray       # region pixels excluded for a bad p or g
    predicted_hit: np.ndarray
    true_hit: np.ndarray
    invalid_prediction: int = 0
    invalid_ground_truth: int = 0
    invalid_alpha: int = 0


def _check_mode(mask: str) -> None:
    if mask not in MASK_MODES:
        raise UserError(f"unknown mask {mask!r}; choose one of: {', '.join(MASK_MODES)}")


def _masks(pred_z, pred_a, gt_z, gt_a, mask: str) -> _Masks:
    _check_mode(mask)
    true_hit = gt_a > 0.5          # NaN compares False: no hit
    predicted_hit = pred_a > 0.5
    region = true_hit & predicted_hit if mask == "both" else true_hit
    bad_prediction = region & ~(np.isfinite(pred_z) & (pred_z > 0))
    bad_truth = region & ~(np.isfinite(gt_z) & (gt_z > 0))
    invalid = bad_prediction | bad_truth
    return _Masks(region, region & ~invalid, invalid, predicted_hit, true_hit,
                  int(bad_prediction.sum()), int(bad_truth.sum()),
                  int((~np.isfinite(pred_a) | ~np.isfinite(gt_a)).sum()))


def _as_arrays(*arrays):
    shapes = {np.shape(array) for array in arrays}
    if len(shapes) != 1:
        raise ValueError(f"depth arrays of different shapes: {sorted(shapes)}")
    return [np.asarray(array, np.float64) for array in arrays]


def view_sums(pred_z, pred_a, gt_z, gt_a, mask: str = "gt") -> Sums:
    """The :class:`Sums` of one view from (H, W) arrays (see the module docstring)."""
    pred_z, pred_a, gt_z, gt_a = _as_arrays(pred_z, pred_a, gt_z, gt_a)
    masks = _masks(pred_z, pred_a, gt_z, gt_a, mask)
    p, g = pred_z[masks.valid], gt_z[masks.valid]
    error = p - g
    ratio = np.maximum(p / g, g / p)
    return Sums(valid=int(p.size), abs_rel=float(np.sum(np.abs(error) / g)), sq_rel=float(np.sum(error**2 / g)),
                squared=float(np.sum(error**2)), squared_log=float(np.sum((np.log(p) - np.log(g)) ** 2)),
                absolute=float(np.sum(np.abs(error))),
                deltas=tuple(int(np.count_nonzero(ratio < t)) for t in DELTA_THRESHOLDS),
                intersection=int((masks.predicted_hit & masks.true_hit).sum()),
                union=int((masks.predicted_hit | masks.true_hit).sum()),
                mask_pixels=int(masks.region.sum()), invalid_prediction=masks.invalid_prediction,
                invalid_ground_truth=masks.invalid_ground_truth, invalid_alpha=masks.invalid_alpha)


def view_metrics(pred_z, pred_a, gt_z, gt_a, mask: str = "gt") -> dict:
    """Depth metrics and counts of one view: the keys of METRIC_KEYS, ``mask_iou``, COUNT_KEYS."""
    return view_sums(pred_z, pred_a, gt_z, gt_a, mask).metrics()


def relative_error_map(pred_z, pred_a, gt_z, gt_a, mask: str = "gt"):
    """(H, W) |p - g| / g on valid pixels (NaN elsewhere), the region mask and the invalid mask."""
    pred_z, pred_a, gt_z, gt_a = _as_arrays(pred_z, pred_a, gt_z, gt_a)
    masks = _masks(pred_z, pred_a, gt_z, gt_a, mask)
    relative = np.full(gt_z.shape, np.nan)
    relative[masks.valid] = np.abs(pred_z[masks.valid] - gt_z[masks.valid]) / gt_z[masks.valid]
    return relative, masks.region, masks.invalid


# --- files -----------------------------------------------------------------------------------


@dataclass
class Pair:
    """One view to score: its name and the predicted and ground-truth EXR paths."""

    file: str
    prediction: Path
    ground_truth: Path


def _natural_key(name: str):
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", name)]


def _depth_files(folder: Path) -> dict[str, Path]:
    return {path.name: path for path in folder.iterdir() if FILE_PATTERN.fullmatch(path.name) and path.is_file()}


def _missing_error(missing: list[str], folder: Path, other: Path, what: str) -> UserError:
    missing = sorted(missing, key=_natural_key)
    more = f" and {len(missing) - 1} more" if len(missing) > 1 else ""
    return UserError(f"{folder / missing[0]}: file not found{more} (the {what} folder {other} has it)")


def match_views(prediction: str | Path, ground_truth: str | Path) -> list[Pair]:
    """Pairs of files to score: two EXR files, or two folders matched by ``r_{i}_depth.exr``.

    Folder views are sorted naturally (r_0, r_1, ..., r_10); a file in one folder but not in
    the other is an error naming it.
    """
    prediction, ground_truth = Path(prediction), Path(ground_truth)
    for path in (prediction, ground_truth):
        if not path.exists():
            raise UserError(f"{path}: not found")
    if prediction.is_dir() != ground_truth.is_dir():
        kinds = {True: "a folder", False: "a file"}
        raise UserError(f"PRED and GT must be two EXR files or two folders: {prediction} is "
                        f"{kinds[prediction.is_dir()]}, {ground_truth} is {kinds[ground_truth.is_dir()]}")
    if not prediction.is_dir():
        return [Pair(prediction.name, prediction, ground_truth)]
    predicted, true = _depth_files(prediction), _depth_files(ground_truth)
    for folder, found in ((ground_truth, true), (prediction, predicted)):
        if not found:
            raise UserError(f"{folder}: no r_{{i}}_depth.exr files (give a split folder, e.g. DATA/test)")
    if missing := set(true) - set(predicted):
        raise _missing_error(list(missing), prediction, ground_truth, "ground-truth")
    if missing := set(predicted) - set(true):
        raise _missing_error(list(missing), ground_truth, prediction, "prediction")
    return [Pair(name, predicted[name], true[name]) for name in sorted(true, key=_natural_key)]


def read_pair(pair: Pair) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(pred Z, pred A, gt Z, gt A) of a pair, refusing missing channels and size mismatches."""
    arrays = []
    for path in (pair.prediction, pair.ground_truth):
        channels = files.read_exr(path, required=CHANNELS)
        if channels["Z"].shape != channels["A"].shape or channels["Z"].ndim != 2:
            raise UserError(f"{path}: channels Z and A differ in size ({_size(channels['Z'])} and "
                            f"{_size(channels['A'])})")
        arrays += [channels["Z"], channels["A"]]
    if arrays[0].shape != arrays[2].shape:
        raise UserError(f"{pair.prediction} is {_size(arrays[0])} but {pair.ground_truth} is {_size(arrays[2])} "
                        "(width x height)")
    return tuple(arrays)  # type: ignore[return-value]


def _size(array: np.ndarray) -> str:
    return "x".join(str(n) for n in reversed(array.shape)) if array.ndim else "a scalar"


# --- the whole evaluation ------------------------------------------------------------------


@dataclass
class Evaluation:
    """The result of :func:`evaluate`: ``report`` is JSON-ready (NaN as float NaN)."""

    report: dict
    pairs: list[Pair]
    histogram: np.ndarray = field(default_factory=lambda: np.zeros(len(HISTOGRAM_EDGES) - 1, np.int64))
    below: int = 0   # valid pixels with relative error below the histogram's first edge (incl. 0)
    above: int = 0   # ... at or above its last edge


def evaluate(prediction: str | Path, ground_truth: str | Path, mask: str = "gt") -> Evaluation:
    """Score every view; reads each pair once and keeps only per-view numbers in memory."""
    _check_mode(mask)
    pairs = match_views(prediction, ground_truth)
    histogram = np.zeros(len(HISTOGRAM_EDGES) - 1, np.int64)
    below = above = 0
    views, total = [], Sums()
    for pair in pairs:
        arrays = read_pair(pair)
        sums = view_sums(*arrays, mask=mask)
        total += sums
        views.append({"file": pair.file, **sums.metrics()})
        relative = relative_error_map(*arrays, mask=mask)[0]
        relative = relative[np.isfinite(relative)]
        histogram += np.histogram(relative, HISTOGRAM_EDGES)[0]
        below += int(np.count_nonzero(relative < HISTOGRAM_EDGES[0]))
        above += int(np.count_nonzero(relative >= HISTOGRAM_EDGES[-1]))
    empty = [view["file"] for view in views if view["valid_pixels"] == 0]
    scored = [view for view in views if view["valid_pixels"] > 0]
    mean = {key: float(np.mean([view[key] for view in scored])) if scored else math.nan for key in METRIC_KEYS}
    mean["mask_iou"] = float(np.mean([view["mask_iou"] for view in views]))
    mean.update({key: int(sum(view[key] for view in views)) for key in COUNT_KEYS})
    mean.update(views=len(views), views_scored=len(scored))
    pooled = total.metrics()
    report = {
        "prediction": str(prediction), "ground_truth": str(ground_truth), "mask": mask,
        "mean": mean,
        "pooled": {key: pooled[key] for key in (*METRIC_KEYS, "mask_iou")},
        "empty_views": empty,
        "notes": ("mean: mean over views of the per-view metrics, leaving out the views without valid "
                  "pixels (empty_views); mask_iou over all views; counts are totals. pooled: all valid "
                  "pixels of all views as one set. Invalid pixels (NaN, inf or <= 0 depth in the mask) "
                  "are counted and excluded, never averaged."),
        "views": views,
    }
    return Evaluation(report, pairs, histogram, below, above)


# --- the table ---------------------------------------------------------------------------------

_COLUMNS = (("AbsRel", "abs_rel", "{:.4f}"), ("SqRel", "sq_rel", "{:.4f}"), ("RMSE", "rmse", "{:.4f}"),
            ("RMSElog", "rmse_log", "{:.4f}"), ("MAE", "mae", "{:.4f}"), ("d<1.01", "delta_1.01", "{:.3f}"),
            ("d<1.05", "delta_1.05", "{:.3f}"), ("d<1.25", "delta_1.25", "{:.3f}"), ("IoU", "mask_iou", "{:.3f}"))


def _row(name: str, width: int, values: dict, counts: bool = True) -> str:
    cells = [f"{name:<{width}}", f"{values['valid_pixels']:>9}" if counts else " " * 9]
    for _, key, template in _COLUMNS:
        value = values[key]
        cells.append(f"{'nan' if not math.isfinite(value) else template.format(value):>8}")
    if counts:
        cells.append(f"{values['invalid_prediction']:>7}/{values['invalid_ground_truth']}")
    return " ".join(cells)


def format_table(report: dict, full_limit: int = 20, worst: int = 5) -> str:
    """One line per view (or, beyond ``full_limit`` views, the ``worst`` by AbsRel), mean, pooled."""
    views, mean = report["views"], report["mean"]
    names = {view["file"]: view["file"].removesuffix("_depth.exr") for view in views}
    width = max([len(name) for name in names.values()] + [16])
    where = "ground-truth mask" if report["mask"] == "gt" else "ground-truth mask and predicted A > 0.5"
    lines = [f"depth of {len(views)} view(s) on the {where}",
             " ".join([f"{'view':<{width}}", f"{'valid px':>9}", *(f"{label:>8}" for label, _, _ in _COLUMNS),
                       "invalid p/g"])]
    shown = views
    if len(views) > full_limit:
        ranked = sorted((view for view in views if view["valid_pixels"] > 0), key=lambda view: -view["abs_rel"])
        shown = ranked[:worst]
        lines.append(f"(worst {len(shown)} of {len(views)} views by AbsRel)")
    lines += [_row(names[view["file"]], width, view) for view in shown]
    lines.append(_row("mean (per view)", width, mean))
    lines.append(_row("pooled (pixels)", width, report["pooled"], counts=False))
    if report["empty_views"]:
        empty = [names[name] for name in report["empty_views"]]
        listed = ", ".join(empty[:10]) + (f" and {len(empty) - 10} more" if len(empty) > 10 else "")
        lines.append(f"{len(empty)} view(s) without valid pixels, NaN and left out of the mean: {listed}")
    bad = [view for view in views if view["invalid_prediction"] or view["invalid_ground_truth"]]
    if bad:
        lines.append(f"excluded: {mean['invalid_prediction']} mask pixel(s) with NaN/inf/<=0 prediction, "
                     f"{mean['invalid_ground_truth']} with NaN/inf/<=0 ground truth, in {len(bad)} view(s)")
    if mean["invalid_alpha"]:
        lines.append(f"{mean['invalid_alpha']} pixel(s) with a non-finite A, treated as no hit")
    return "\n".join(lines)


# --- plots ---------------------------------------------------------------------------------------

OUTSIDE_COLOUR = (0.85, 0.85, 0.85, 1.0)  # pixels outside the mask
INVALID_COLOUR = (1.0, 0.0, 1.0, 1.0)     # mask pixels excluded as invalid


def _save(figure, path: Path) -> None:
    with files.atomic_path(path) as temporary:
        figure.savefig(temporary, format="png")


def write_heat_map(path: Path, relative: np.ndarray, region: np.ndarray, invalid: np.ndarray,
                   title: str, scale: float = 0.1) -> None:
    """A PNG of the relative error on the mask, colour-mapped on [0, scale], with a colour bar."""
    import matplotlib
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure
    from matplotlib.ticker import PercentFormatter

    colour_map = matplotlib.colormaps["viridis"]
    norm = Normalize(0.0, scale)
    image = colour_map(norm(np.nan_to_num(relative, nan=0.0)).clip(0.0, 1.0))
    image[~region] = OUTSIDE_COLOUR
    image[invalid] = INVALID_COLOUR
    height, width = relative.shape
    inches = float(np.clip(height / 100, 3.0, 8.0))
    figure = Figure(figsize=(inches * width / height + 1.6, inches + 0.8), dpi=100, layout="constrained")
    axes = figure.add_subplot()
    axes.imshow(image, interpolation="nearest")
    axes.set_xticks([])
    axes.set_yticks([])
    axes.set_title(title, fontsize=9)
    axes.set_xlabel("grey: outside the mask   magenta: invalid (excluded)", fontsize=8)
    bar = figure.colorbar(ScalarMappable(norm, colour_map), ax=axes, extend="max")
    bar.set_label("|p - g| / g")
    bar.ax.yaxis.set_major_formatter(PercentFormatter(1.0))
    _save(figure, path)


def write_histogram(path: Path, evaluation: Evaluation) -> None:
    """A PNG histogram of the relative error of all valid pixels, log-scale x."""
    from matplotlib.figure import Figure

    figure = Figure(figsize=(7, 4), dpi=100, layout="constrained")
    axes = figure.add_subplot()
    counts = evaluation.histogram
    axes.stairs(counts, HISTOGRAM_EDGES, fill=True, alpha=0.7, label="pixels")
    axes.set_xscale("log")
    axes.set_xlim(HISTOGRAM_EDGES[0], HISTOGRAM_EDGES[-1])
    axes.set_xlabel("relative error |p - g| / g")
    axes.set_ylabel("pixels per bin")
    for threshold in (0.01, 0.05, 0.25):
        axes.axvline(threshold, color="grey", linestyle="--", linewidth=0.8)
    total = int(counts.sum()) + evaluation.below + evaluation.above
    if total:
        cumulative = axes.twinx()
        fraction = (evaluation.below + np.cumsum(counts)) / total
        cumulative.plot(HISTOGRAM_EDGES[1:], fraction, color="black", linewidth=1.0)
        cumulative.set_ylim(0, 1)
        cumulative.set_ylabel("fraction below (line)")
    report = evaluation.report
    abs_rel = report["pooled"]["abs_rel"]
    axes.set_title(f"{report['mean']['views']} view(s), {total} valid pixels, pooled AbsRel {abs_rel:.4f}; "
                   f"{evaluation.below} below {HISTOGRAM_EDGES[0]:g}, {evaluation.above} above "
                   f"{HISTOGRAM_EDGES[-1]:g}", fontsize=8)
    _save(figure, path)


def heat_map_name(file: str) -> str:
    """r_3_depth.exr -> r_3_abs_rel.png."""
    return f"{file.removesuffix('.exr').removesuffix('_depth')}_abs_rel.png"


def write_plots(evaluation: Evaluation, folder: str | Path, scale: float = 0.1) -> list[Path]:
    """Per-view heat maps ``r_{i}_abs_rel.png`` and ``error_histogram.png`` in ``folder``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    mask = evaluation.report["mask"]
    for pair, view in zip(evaluation.pairs, evaluation.report["views"]):
        relative, region, invalid = relative_error_map(*read_pair(pair), mask=mask)
        abs_rel = "nan" if not math.isfinite(view["abs_rel"]) else f"{view['abs_rel']:.4f}"
        title = f"{pair.file}: AbsRel {abs_rel}, {int(invalid.sum())} invalid"
        path = folder / heat_map_name(pair.file)
        write_heat_map(path, relative, region, invalid, title, scale)
        written.append(path)
    path = folder / "error_histogram.png"
    write_histogram(path, evaluation)
    written.append(path)
    return written


def run(prediction, ground_truth, mask: str = "gt", json_path=None, plots=None, scale: float = 0.1) -> Evaluation:
    """Evaluate, then (only once everything was read) write plots and the JSON file."""
    if json_path is not None and Path(json_path).is_dir():
        raise UserError(f"{json_path}: is a folder; --json needs a file name")
    if plots is not None and Path(plots).exists() and not Path(plots).is_dir():
        raise UserError(f"{plots}: exists and is not a folder")
    evaluation = evaluate(prediction, ground_truth, mask)
    if plots is not None:
        write_plots(evaluation, plots, scale)
    if json_path is not None:
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        files.write_json(json_path, evaluation.report)
    return evaluation
