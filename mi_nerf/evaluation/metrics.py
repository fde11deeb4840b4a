"""Image and depth metrics on numpy arrays (evaluation happens on the host, after rendering).

Images:
- PSNR = -10 log10(MSE) for images in [0, 1].
- SSIM: scikit-image's ``structural_similarity`` (7x7 window, data range 1), averaged over
  colour channels; images smaller than the window use the largest odd window that fits.

Depth (:func:`view_metrics`), from the dataset's channels ``Z`` = z-depth and ``A`` = hit
mask (ground truth) or accumulated opacity (prediction), with p the predicted and g the
true z-depth:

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
- Translucency: ``opacity_in_mask`` = mean predicted ``A`` over G (1 for an opaque
  surface; a fog that fills the silhouette reads lower), ``opacity_outside`` = mean
  predicted ``A`` off G (floaters); NaN without such pixels. A non-finite ``A`` counts as 0.
- The *interior*: the mask's pixels at least ``INTERIOR_MARGIN`` = 2 pixels from its edge
  (G eroded by a 5 x 5 square; the image border does not count as an edge).
  ``abs_rel_interior`` and ``delta_1.01_interior`` are AbsRel and delta_1.01 on the valid
  pixels there: the surface's error without the silhouette, where a grazing ray moves its
  hit far for a small error in the surface (NaN without such pixels).
- A view without valid pixels (empty mask, or every mask pixel invalid) gets NaN depth
  metrics.

Everything is computed in float64. This module imports neither Dr.Jit nor matplotlib.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from mi_nerf.errors import UserError


def psnr(prediction: np.ndarray, target: np.ndarray) -> float:
    """Peak signal-to-noise ratio in dB of two images in [0, 1] of equal shape (inf if equal)."""
    mse = float(np.mean((np.asarray(prediction, np.float64) - np.asarray(target, np.float64)) ** 2))
    return math.inf if mse == 0.0 else -10.0 * math.log10(mse)


def nan_mean(values) -> float:
    """The mean of ``values`` leaving out NaN (a metric a view does not have), NaN when
    every value is NaN or there is none; without numpy's empty-slice warning."""
    kept = [float(value) for value in values if not math.isnan(value)]
    return float(np.mean(kept)) if kept else math.nan


def psnr_from_mse(mse: float) -> float:
    """-10 log10(mse), inf for 0."""
    return math.inf if mse <= 0.0 else -10.0 * math.log10(mse)


def ssim(prediction: np.ndarray, target: np.ndarray) -> float:
    """Structural similarity of two (H, W, 3) images in [0, 1]."""
    from skimage.metrics import structural_similarity

    window = min(7, *prediction.shape[:2])
    window -= 1 - window % 2  # must be odd
    return float(structural_similarity(prediction, target, channel_axis=-1, data_range=1.0, win_size=window))


# --- depth ----------------------------------------------------------------------------------

DELTA_THRESHOLDS = (1.01, 1.05, 1.25)
DELTA_KEYS = tuple(f"delta_{threshold}" for threshold in DELTA_THRESHOLDS)
INTERIOR_KEYS = ("abs_rel_interior", "delta_1.01_interior")
METRIC_KEYS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "mae", *DELTA_KEYS, *INTERIOR_KEYS)
INTERIOR_MARGIN = 2
OPACITY_KEYS = ("opacity_in_mask", "opacity_outside")
COUNT_KEYS = ("mask_pixels", "valid_pixels", "invalid_prediction", "invalid_ground_truth", "invalid_alpha")
MASK_MODES = ("gt", "both")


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
    interior_valid: int = 0
    interior_abs_rel: float = 0.0
    interior_within: int = 0
    intersection: int = 0
    union: int = 0
    mask_pixels: int = 0
    invalid_prediction: int = 0
    invalid_ground_truth: int = 0
    invalid_alpha: int = 0
    opacity_inside: float = 0.0
    hit_pixels: int = 0
    opacity_outside: float = 0.0
    miss_pixels: int = 0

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
            inner = self.interior_valid
            result["abs_rel_interior"] = self.interior_abs_rel / inner if inner else math.nan
            result["delta_1.01_interior"] = self.interior_within / inner if inner else math.nan
        result["mask_iou"] = self.intersection / self.union if self.union else 1.0
        result["opacity_in_mask"] = self.opacity_inside / self.hit_pixels if self.hit_pixels else math.nan
        result["opacity_outside"] = self.opacity_outside / self.miss_pixels if self.miss_pixels else math.nan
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


def check_mask_mode(mask: str) -> None:
    """Refuse a mask mode other than MASK_MODES with a UserError."""
    if mask not in MASK_MODES:
        raise UserError(f"unknown mask {mask!r}; choose one of: {', '.join(MASK_MODES)}")


def _masks(pred_z, pred_a, gt_z, gt_a, mask: str) -> _Masks:
    check_mask_mode(mask)
    true_hit = gt_a > 0.5          # NaN compares False: no hit
    predicted_hit = pred_a > 0.5
    region = true_hit & predicted_hit if mask == "both" else true_hit
    bad_prediction = region & ~(np.isfinite(pred_z) & (pred_z > 0))
    bad_truth = region & ~(np.isfinite(gt_z) & (gt_z > 0))
    invalid = bad_prediction | bad_truth
    return _Masks(region, region & ~invalid, invalid, predicted_hit, true_hit,
                  int(bad_prediction.sum()), int(bad_truth.sum()),
                  int((~np.isfinite(pred_a) | ~np.isfinite(gt_a)).sum()))


def interior_of(hit: np.ndarray) -> np.ndarray:
    """(H, W) bool: the pixels of the (H, W) bool ``hit`` mask whose (2 m + 1)^2 square
    neighbourhood, m = INTERIOR_MARGIN, lies in it; outside the image counts as in it."""
    from scipy import ndimage

    size = 2 * INTERIOR_MARGIN + 1
    return ndimage.binary_erosion(hit, structure=np.ones((size, size), bool), border_value=1)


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
    inside = interior_of(masks.true_hit)[masks.valid]  # of the valid pixels, those of the interior
    relative = np.abs(error) / g
    opacity = np.where(np.isfinite(pred_a), pred_a, 0.0)
    return Sums(valid=int(p.size), abs_rel=float(np.sum(relative)), sq_rel=float(np.sum(error**2 / g)),
                squared=float(np.sum(error**2)), squared_log=float(np.sum((np.log(p) - np.log(g)) ** 2)),
                absolute=float(np.sum(np.abs(error))),
                deltas=tuple(int(np.count_nonzero(ratio < t)) for t in DELTA_THRESHOLDS),
                interior_valid=int(np.count_nonzero(inside)), interior_abs_rel=float(np.sum(relative[inside])),
                interior_within=int(np.count_nonzero(ratio[inside] < DELTA_THRESHOLDS[0])),
                intersection=int((masks.predicted_hit & masks.true_hit).sum()),
                union=int((masks.predicted_hit | masks.true_hit).sum()),
                mask_pixels=int(masks.region.sum()), invalid_prediction=masks.invalid_prediction,
                invalid_ground_truth=masks.invalid_ground_truth, invalid_alpha=masks.invalid_alpha,
                opacity_inside=float(opacity[masks.true_hit].sum()), hit_pixels=int(masks.true_hit.sum()),
                opacity_outside=float(opacity[~masks.true_hit].sum()), miss_pixels=int((~masks.true_hit).sum()))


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
