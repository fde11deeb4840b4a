"""Image and depth metrics on numpy arrays (evaluation happens on the host, after rendering).

- PSNR = -10 log10(MSE) for images in [0, 1].
- SSIM: scikit-image's ``structural_similarity`` (7x7 window, data range 1), averaged over
  colour channels; images smaller than the window use the largest odd window that fits.
- Depth, on the ground-truth hit mask only (A = 1) and only where the prediction is finite
  and positive: AbsRel = mean |p - g| / g, RMSE = sqrt(mean (p - g)^2), MAE = mean |p - g|.
"""

from __future__ import annotations

import math

import numpy as np


def psnr(prediction: np.ndarray, target: np.ndarray) -> float:
    """Peak signal-to-noise ratio in dB of two images in [0, 1] of equal shape (inf if equal)."""
    mse = float(np.mean((np.asarray(prediction, np.float64) - np.asarray(target, np.float64)) ** 2))
    return math.inf if mse == 0.0 else -10.0 * math.log10(mse)


def psnr_from_mse(mse: float) -> float:
    """-10 log10(mse), inf for 0."""
    return math.inf if mse <= 0.0 else -10.0 * math.log10(mse)


def ssim(prediction: np.ndarray, target: np.ndarray) -> float:
    """Structural similarity of two (H, W, 3) images in [0, 1]."""
    from skimage.metrics import structural_similarity

    window = min(7, *prediction.shape[:2])
    window -= 1 - window % 2  # must be odd
    return float(structural_similarity(prediction, target, channel_axis=-1, data_range=1.0, win_size=window))


def depth_errors(prediction: np.ndarray, target: np.ndarray, target_mask: np.ndarray) -> dict:
    """Basic depth errors of a predicted (H, W) depth against ground truth on its hit mask.

    Returns {'abs_rel', 'rmse', 'mae', 'valid_pixels', 'invalid_pixels'}, where invalid
    pixels are mask pixels whose prediction is NaN, infinite or <= 0 (excluded, counted).
    """
    mask = np.asarray(target_mask) > 0.5
    prediction = np.asarray(prediction, np.float64)[mask]
    target = np.asarray(target, np.float64)[mask]
    valid = np.isfinite(prediction) & (prediction > 0)
    prediction, target = prediction[valid], target[valid]
    if prediction.size == 0:
        return {"abs_rel": math.nan, "rmse": math.nan, "mae": math.nan, "valid_pixels": 0,
                "invalid_pixels": int((~valid).sum())}
    error = prediction - target
    return {
        "abs_rel": float(np.mean(np.abs(error) / target)),
        "rmse": float(np.sqrt(np.mean(error**2))),
        "mae": float(np.mean(np.abs(error))),
        "valid_pixels": int(valid.sum()),
        "invalid_pixels": int((~valid).sum()),
    }
