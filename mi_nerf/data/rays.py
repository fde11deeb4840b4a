"""All pixel-centre rays of a split, and the random batches drawn from them for training.

A :class:`RayTable` stands for every pixel of every image of a split (P = views x H x W,
flattened view-major then row-major) but stores only the split's cameras and its RGBA
images (16 bytes a pixel, shared with the split, no copy): the rays of a batch (origin,
unit direction, the factor that turns distance along the ray into z-depth) and their
targets (colour on white, alpha) are computed on the host for just the indices asked for,
with the same pinhole as :func:`mi_nerf.data.cameras.pixel_rays`, and uploaded. So 100 views of
800 x 800 px cost their images' 1 GB, not the 6 GB a table of every ray's values on host
and device would. Batches are drawn with an explicit ``numpy.random.Generator``
(mi_nerf.training.randomness).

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

from mi_nerf import backend
from mi_nerf.data import cameras
from mi_nerf.data.splits import Split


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
        index = dr.arange(backend.UInt32, count) + start
        values = (self.origins, self.directions, self.z_scale, self.target, self.alpha, self.background)
        return RayBatch(*(None if value is None else dr.gather(type(value), value, index) for value in values))

    def with_background(self, background: np.ndarray) -> "RayBatch":
        """The batch with its targets on per-ray backgrounds b ((R, 3) RGB in [0, 1])
        instead of white: target_b = c a + (1 - a) b = target_white + (1 - a)(b - 1)."""
        colours = device_vectors(background)
        return RayBatch(self.origins, self.directions, self.z_scale,
                        dr.fma(1.0 - self.alpha, colours - 1.0, self.target), self.alpha, colours)


def device_vectors(values: np.ndarray):
    """(R, 3) host values as an Array3f of width R on the device (float32)."""
    return backend.Array3f(*(backend.Float(np.ascontiguousarray(column, dtype=np.float32)) for column in values.T))


def composite_on_white(images: np.ndarray) -> np.ndarray:
    """(..., 4) straight-alpha RGBA -> (..., 3) RGB over a white background: c a + (1 - a)."""
    alpha = images[..., 3:4]
    return images[..., :3] * alpha + (1.0 - alpha)


class RayTable:
    """Every pixel-centre ray of a split (P rays), computed on demand (module docstring)."""

    def __init__(self, split: Split):
        self.camera_to_world = np.asarray(split.camera_to_world, dtype=np.float64)
        self.intrinsics = split.intrinsics
        self.pixels_per_view = split.intrinsics.width * split.intrinsics.height
        self.rgba = split.images.reshape(-1, 4)  # a view of the split's images
        self._groups: tuple[np.ndarray, np.ndarray] | None = None

    def __len__(self) -> int:
        return len(self.rgba)

    @property
    def alpha(self) -> np.ndarray:
        """(P,) alpha of every pixel (a view)."""
        return self.rgba[:, 3]

    def _foreground_and_background(self) -> tuple[np.ndarray, np.ndarray]:
        """uint32 indices of the pixels with alpha > 0 and of the others (built on first use)."""
        if self._groups is None:
            hit = self.alpha > 0
            self._groups = (np.flatnonzero(hit).astype(np.uint32), np.flatnonzero(~hit).astype(np.uint32))
        return self._groups

    def draw(self, count: int, generator: np.random.Generator, foreground_weight: float = 1.0) -> np.ndarray:
        """``count`` pixel indices (uint32), foreground pixels ``foreground_weight`` times as likely."""
        if foreground_weight == 1.0:
            return generator.integers(0, len(self), count).astype(np.uint32)
        foreground, background = self._foreground_and_background()
        if len(foreground) == 0 or len(background) == 0:
            return generator.integers(0, len(self), count).astype(np.uint32)
        weighted = foreground_weight * len(foreground)
        from_foreground = generator.random(count) < weighted / (weighted + len(background))
        chosen_foreground = foreground[generator.integers(0, len(foreground), count)]
        chosen_background = background[generator.integers(0, len(background), count)]
        return np.where(from_foreground, chosen_foreground, chosen_background).astype(np.uint32)

    def rays(self, indices: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(origins (R, 3), unit directions (R, 3), z_scale (R,)) float32 of the pixels ``indices``:
        through pixel centres, direction = R (x, y, -1) / |.| with x = (column + 1/2 - cx) / fx,
        y = -(row + 1/2 - cy) / fy; z_scale = 1 / |(x, y, -1)| = dot(direction, forward)."""
        intrinsics = self.intrinsics
        indices = np.asarray(indices, dtype=np.int64)
        view, pixel = np.divmod(indices, self.pixels_per_view)
        row, column = np.divmod(pixel, intrinsics.width)
        local = np.stack([(column + 0.5 - intrinsics.cx) / intrinsics.fx, -(row + 0.5 - intrinsics.cy) / intrinsics.fy,
                          -np.ones(len(indices))], axis=-1)
        length = np.linalg.norm(local, axis=-1)
        matrices = self.camera_to_world[view]
        directions = np.einsum("rij,rj->ri", matrices[:, :3, :3], local / length[:, None])
        directions /= np.linalg.norm(directions, axis=-1, keepdims=True)
        return (matrices[:, :3, 3].astype(np.float32), directions.astype(np.float32),
                (1.0 / length).astype(np.float32))

    def targets(self, indices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(RGB on white (R, 3), alpha (R,)) float32 of the pixels ``indices``."""
        rgba = self.rgba[np.asarray(indices, dtype=np.int64)]
        return composite_on_white(rgba).astype(np.float32), rgba[:, 3].astype(np.float32)

    def gather(self, indices: np.ndarray) -> RayBatch:
        """The rays at ``indices`` (an integer array of length R), as device arrays."""
        origins, directions, z_scale = self.rays(indices)
        target, alpha = self.targets(indices)
        return RayBatch(device_vectors(origins), device_vectors(directions), backend.Float(z_scale),
                        device_vectors(target), backend.Float(alpha))

    def target_image(self, view_index: int, intrinsics: cameras.Intrinsics) -> np.ndarray:
        """The (H, W, 3) target colour (on white) of image ``view_index``."""
        first = view_index * self.pixels_per_view
        rgba = self.rgba[first:first + self.pixels_per_view]
        return composite_on_white(rgba).reshape(intrinsics.height, intrinsics.width, 3)
