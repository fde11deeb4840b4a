"""All pixel-centre rays of a split, and the random batches drawn from them for training.

A :class:`RayTable` holds, for every pixel of every image of a split (P = views x H x W),
the ray origin and unit direction, the factor that turns distance along the ray into
z-depth, the target colour composited on white and the alpha. Batches are drawn on the
host with an explicit ``numpy.random.Generator`` (its state goes into checkpoints, so a
resumed run draws the same pixels) and gathered on the device.

Foreground-weighted sampling (the reference's data augmentation): with weight k, every
pixel with alpha > 0 is k times as likely to be drawn as a background pixel. A batch
draws each ray from the foreground with probability k F / (k F + B) (F, B: numbers of
foreground and background pixels), then a pixel uniformly within that group, which gives
each foreground pixel probability k / (k F + B) and each background one 1 / (k F + B).
"""

from __future__ import annotations

from dataclasses import dataclass

import drjit as dr
import numpy as np

from mi_nerf import backend, cameras
from mi_nerf.data import Split


@dataclass
class RayBatch:
    """R rays on the device, with what the training loss compares them to."""

    origins: backend.Array3f
    """Ray origins, scene units."""
    directions: backend.Array3f
    """Unit ray directions."""
    z_scale: backend.Float
    """dot(direction, camera forward): distance along the ray times z_scale is z-depth."""
    target: backend.Array3f
    """RGB the rendered colour is compared with, in the images' own (sRGB-encoded) values as
    NeRF trains on them; on white unless ``background``."""
    alpha: backend.Float
    """Alpha of the target pixel in [0, 1]."""
    background: backend.Array3f | None = None
    """The background the target is composited on, when it is not white (see
    :meth:`with_background`); the loss composites the prediction on the same one."""

    def __len__(self) -> int:
        return dr.width(self.z_scale)

    def select(self, start: int, count: int) -> "RayBatch":
        """The rays [start, start + count) of the batch (a micro-batch)."""
        _, UInt32, _, _ = backend.array_types()
        index = dr.arange(UInt32, count) + start
        values = (self.origins, self.directions, self.z_scale, self.target, self.alpha, self.background)
        return RayBatch(*(None if value is None else dr.gather(type(value), value, index) for value in values))

    def with_background(self, background: np.ndarray) -> "RayBatch":
        """The batch with its targets on per-ray backgrounds b ((R, 3) RGB in [0, 1])
        instead of white: target_b = c a + (1 - a) b = target_white + (1 - a)(b - 1)."""
        Float, _, _, _ = backend.array_types()
        Array3f = backend.array3f_type()
        colours = Array3f(*(Float(np.ascontiguousarray(column, dtype=np.float32)) for column in background.T))
        return RayBatch(self.origins, self.directions, self.z_scale,
                        dr.fma(1.0 - self.alpha, colours - 1.0, self.target), self.alpha, colours)


def composite_on_white(images: np.ndarray) -> np.ndarray:
    """(..., 4) straight-alpha RGBA -> (..., 3) RGB over a white background: c a + (1 - a)."""
    alpha = images[..., 3:4]
    return images[..., :3] * alpha + (1.0 - alpha)


class RayTable:
    """Every pixel-centre ray of a split, flattened view-major then row-major (P rays).

    origins, directions: (P, 3) float32; z_scale, alpha: (P,); target: (P, 3) RGB on white.
    """

    def __init__(self, split: Split):
        origins, directions, z_scales = [], [], []
        for matrix in split.camera_to_world:
            origin, direction, z_scale = cameras.pixel_rays(matrix, split.intrinsics)
            origins.append(origin.reshape(-1, 3))
            directions.append(direction.reshape(-1, 3))
            z_scales.append(z_scale.reshape(-1))
        self.origins = np.concatenate(origins).astype(np.float32)
        self.directions = np.concatenate(directions).astype(np.float32)
        self.z_scale = np.concatenate(z_scales).astype(np.float32)
        self.target = composite_on_white(split.images).reshape(-1, 3).astype(np.float32)
        self.alpha = split.images[..., 3].reshape(-1).astype(np.float32)
        self.foreground = np.flatnonzero(self.alpha > 0)
        self.background = np.flatnonzero(self.alpha <= 0)
        self._device = None

    def __len__(self) -> int:
        return len(self.z_scale)

    def draw(self, count: int, generator: np.random.Generator, foreground_weight: float = 1.0) -> np.ndarray:
        """``count`` pixel indices (uint32), foreground pixels ``foreground_weight`` times as likely."""
        if foreground_weight == 1.0 or len(self.foreground) == 0 or len(self.background) == 0:
            return generator.integers(0, len(self), count).astype(np.uint32)
        weighted = foreground_weight * len(self.foreground)
        from_foreground = generator.random(count) < weighted / (weighted + len(self.background))
        foreground = self.foreground[generator.integers(0, len(self.foreground), count)]
        background = self.background[generator.integers(0, len(self.background), count)]
        return np.where(from_foreground, foreground, background).astype(np.uint32)

    def _on_device(self):
        if self._device is None:
            Float, _, _, _ = backend.array_types()
            Array3f = backend.array3f_type()
            self._device = RayBatch(Array3f(*(Float(column) for column in self.origins.T)),
                                    Array3f(*(Float(column) for column in self.directions.T)),
                                    Float(self.z_scale), Array3f(*(Float(column) for column in self.target.T)),
                                    Float(self.alpha))
        return self._device

    def gather(self, indices: np.ndarray) -> RayBatch:
        """The rays at ``indices`` (uint32 array of length R), as device arrays."""
        _, UInt32, _, _ = backend.array_types()
        index = UInt32(np.ascontiguousarray(indices, dtype=np.uint32))
        table = self._on_device()
        Array3f = backend.array3f_type()
        return RayBatch(*(dr.gather(Array3f if isinstance(field, Array3f) else type(field), field, index)
                          for field in (table.origins, table.directions, table.z_scale, table.target, table.alpha)))

    def target_image(self, view_index: int, intrinsics: cameras.Intrinsics) -> np.ndarray:
        """The (H, W, 3) target colour (on white) of image ``view_index``."""
        pixels = intrinsics.height * intrinsics.width
        return self.target[view_index * pixels:(view_index + 1) * pixels].reshape(intrinsics.height,
                                                                                   intrinsics.width, 3)
