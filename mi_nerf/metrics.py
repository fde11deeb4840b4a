"""Image and depth metrics on numpy arrays (evaluation happens on the host, after rendering).

- PSNR = -10 log10(MSE) for images in [0, 1].
- SSIM: scikit-image's ``structural_similarity`` (7x7 window, data range 1), averaged over
  colour channels; images smaller than the window use the largest odd window that fits.
- Depth metrics (AbsRel, SqRel, RMSE, ..., mask IoU, invalid-pixel counts) live in
  :func:`mi_nerf.depth_eval.view_metrics`.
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
