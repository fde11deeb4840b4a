"""Score predicted depth EXRs against ground-truth depth EXRs (``mi-nerf depth-eval``):
match the files, aggregate the per-view metrics of :mod:`mi_nerf.evaluation.metrics`, print the table,
write the JSON and the plots (:mod:`mi_nerf.evaluation.plots`).

- ``mean`` is the mean over views of the per-view metrics (each view weighs the same,
  whatever its number of mask pixels; ``mask_iou`` over all views), and its counts are totals.
  ``pooled`` treats all valid pixels of all views as one set (larger views weigh more;
  ``mask_iou`` = total intersection / total union).
- A view without valid pixels gets NaN depth metrics; it is listed in ``empty_views`` and
  left out of the mean.

Nothing is written until every file has been read and checked, so a bad input leaves no
partial output.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mi_nerf.data import files
from mi_nerf.evaluation import plots
from mi_nerf.errors import UserError
from mi_nerf.evaluation.metrics import (COUNT_KEYS, INTERIOR_MARGIN, METRIC_KEYS, OPACITY_KEYS, Sums, check_mask_mode,
                                        nan_mean, relative_error_map, view_sums)

CHANNELS = ("Z", "A")
FILE_PATTERN = re.compile(r"r_(\d+)_depth\.exr")
HISTOGRAM_EDGES = np.logspace(-6, 1, 7 * 20 + 1)  # relative error 1e-6 .. 10, 20 bins per decade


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
    check_mask_mode(mask)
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
    mean = {key: nan_mean([view[key] for view in scored]) for key in METRIC_KEYS}  # interior: views that have one
    mean["mask_iou"] = float(np.mean([view["mask_iou"] for view in views]))
    for key in OPACITY_KEYS:  # over the views that have such pixels
        mean[key] = nan_mean([view[key] for view in views])
    mean.update({key: int(sum(view[key] for view in views)) for key in COUNT_KEYS})
    mean.update(views=len(views), views_scored=len(scored))
    pooled = total.metrics()
    report = {
        "prediction": str(prediction), "ground_truth": str(ground_truth), "mask": mask,
        "mean": mean,
        "pooled": {key: pooled[key] for key in (*METRIC_KEYS, "mask_iou", *OPACITY_KEYS)},
        "empty_views": empty,
        "notes": ("mean: mean over views of the per-view metrics, leaving out the views without valid "
                  "pixels (empty_views); mask_iou over all views; opacity_in_mask (mean predicted A on the "
                  "ground-truth mask) and opacity_outside (off it) over the views that have such pixels; "
                  "counts are totals. pooled: all valid "
                  "pixels of all views as one set. Invalid pixels (NaN, inf or <= 0 depth in the mask) "
                  "are counted and excluded, never averaged."),
        "views": views,
    }
    return Evaluation(report, pairs, histogram, below, above)


# --- the table ---------------------------------------------------------------------------------

_COLUMNS = (("AbsRel", "abs_rel", "{:.4f}"), ("SqRel", "sq_rel", "{:.4f}"), ("RMSE", "rmse", "{:.4f}"),
            ("RMSElog", "rmse_log", "{:.4f}"), ("MAE", "mae", "{:.4f}"), ("d<1.01", "delta_1.01", "{:.3f}"),
            ("d<1.05", "delta_1.05", "{:.3f}"), ("d<1.25", "delta_1.25", "{:.3f}"),
            ("AbsRel i", "abs_rel_interior", "{:.4f}"), ("d1.01 i", "delta_1.01_interior", "{:.3f}"), ("IoU", "mask_iou", "{:.3f}"),
            ("A mask", "opacity_in_mask", "{:.3f}"), ("A off", "opacity_outside", "{:.3f}"))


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
    lines = [f"depth of {len(views)} view(s) on the {where} (i: its interior, {INTERIOR_MARGIN} px inside its edge)",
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
        plots.depth_error_heat_map(path, relative, region, invalid, title, scale)
        written.append(path)
    path = folder / "error_histogram.png"
    report = evaluation.report
    total = int(evaluation.histogram.sum()) + evaluation.below + evaluation.above
    title = (f"{report['mean']['views']} view(s), {total} valid pixels, pooled AbsRel {report['pooled']['abs_rel']:.4f}; "
             f"{evaluation.below} below {HISTOGRAM_EDGES[0]:g}, {evaluation.above} above {HISTOGRAM_EDGES[-1]:g}")
    plots.error_histogram(path, evaluation.histogram, HISTOGRAM_EDGES, evaluation.below, evaluation.above, title)
    written.append(path)
    return written


def run(prediction, ground_truth, mask: str = "gt", json_path=None, plot_folder=None, scale: float = 0.1
        ) -> Evaluation:
    """Evaluate, then (only once everything was read) write plots and the JSON file."""
    if json_path is not None and Path(json_path).is_dir():
        raise UserError(f"{json_path}: is a folder; --json needs a file name")
    if plot_folder is not None and Path(plot_folder).exists() and not Path(plot_folder).is_dir():
        raise UserError(f"{plot_folder}: exists and is not a folder")
    evaluation = evaluate(prediction, ground_truth, mask)
    if plot_folder is not None:
        write_plots(evaluation, plot_folder, scale)
    if json_path is not None:
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        files.write_json(json_path, evaluation.report)
    return evaluation
