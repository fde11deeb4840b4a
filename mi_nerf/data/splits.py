"""Read and validate datasets in the Blender / NeRF-synthetic format (see README, "Dataset format").

Three layouts are read:
- mi_nerf datasets: ``transforms_{train,val,test}.json`` with ``camera_angle_x``,
  ``{split}/r_{i}.png`` and ``{split}/r_{i}_depth.exr`` (channels Z, A), ``dataset.json``;
- the original NeRF-synthetic datasets: the same without depth and ``dataset.json``;
- a single ``transforms.json`` with explicit intrinsics (``fl_x``, ``fl_y``, ``cx``, ``cy``,
  ``w``, ``h``), as instant-ngp and nerfstudio write. Every 8th frame (0, 8, 16, ...) is
  held out as both the val and the test split, the rest is the train split.

Every problem is a :class:`~mi_nerf.errors.UserError` whose message names the file (and
frame) and what is wrong.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mi_nerf.data import files
from mi_nerf.data.cameras import Intrinsics, rigidity_error
from mi_nerf.errors import UserError

SPLITS = ("train", "val", "test")
HOLDOUT_EVERY = 8
RIGIDITY_TOLERANCE = 1e-3
DEPTH_SUFFIX = "_depth.exr"


@dataclass
class Split:
    """One split of a dataset, loaded into memory.

    images: (N, H, W, 4) float32 in [0, 1], sRGB colour with straight alpha.
    camera_to_world: (N, 4, 4) float64, Blender/OpenGL convention.
    depth: (N, H, W) float32 z-depth in scene units (0 where no hit), or None.
    depth_mask: (N, H, W) float32, 1 where the pixel-centre ray hits a surface, or None.
    """

    name: str
    images: np.ndarray
    camera_to_world: np.ndarray
    intrinsics: Intrinsics
    file_paths: list[str]
    depth: np.ndarray | None = None
    depth_mask: np.ndarray | None = None
    has_alpha: bool = True
    """Whether the image files have an alpha channel (RGB files get alpha 1)."""

    def __len__(self) -> int:
        return len(self.images)


@dataclass
class SceneBounds:
    """The scene box (2, 3) (min and max corner, scene units) and the near/far range of t."""

    box: np.ndarray
    near: float
    far: float


def scene_bounds(root: str | Path, split: Split | None = None) -> SceneBounds:
    """The dataset's box and near/far from dataset.json, or, without it, a box around the
    origin of the size the cameras frame (radius = 0.6 x the smallest camera distance) of
    ``split`` (loaded from the train split when not given)."""
    info = read_info(root)
    if info is not None and "bounding_box" in info:
        return SceneBounds(np.asarray(info["bounding_box"], dtype=np.float64), float(info["near"]), float(info["far"]))
    if split is None:
        split = load_split(root, "train", with_depth=False)
    distances = np.linalg.norm(split.camera_to_world[:, :3, 3], axis=-1)
    half = 0.6 * float(distances.min()) / math.sqrt(3.0)
    return SceneBounds(np.array([[-half] * 3, [half] * 3]), 0.0, float(distances.max()) + 2.0 * half)


def read_info(root: str | Path) -> dict | None:
    """The contents of ``dataset.json`` (scene, bounding box, near/far, ...), or None if absent."""
    path = Path(root) / "dataset.json"
    if not path.exists():
        return None
    info = files.read_json(path)
    box = info.get("bounding_box")
    if box is not None:
        box_array = np.asarray(box, dtype=np.float64)
        if box_array.shape != (2, 3) or not np.all(np.isfinite(box_array)) or np.any(box_array[1] <= box_array[0]):
            raise UserError(f"{path}: bounding_box must be [[xmin, ymin, zmin], [xmax, ymax, zmax]] with min < max")
    return info


def _transforms_file(root: Path, split: str) -> tuple[Path, slice | None]:
    """The transforms file for ``split`` and, for a shared transforms.json, which frames."""
    if split not in SPLITS:
        raise UserError(f"unknown split {split!r}; choose one of: {', '.join(SPLITS)}")
    if not root.is_dir():
        raise UserError(f"{root}: dataset folder not found")
    per_split = root / f"transforms_{split}.json"
    if per_split.exists():
        return per_split, None
    shared = root / "transforms.json"
    if shared.exists():
        return shared, ("train" if split == "train" else "holdout")
    raise UserError(f"{root}: no transforms_{split}.json or transforms.json; is this a dataset folder?")


def _select_frames(frames: list, selection) -> list:
    if selection is None:
        return frames
    if selection == "train":
        return [frame for index, frame in enumerate(frames) if index % HOLDOUT_EVERY != 0]
    return frames[::HOLDOUT_EVERY]


def _intrinsics(transforms: dict, path: Path, width: int, height: int) -> Intrinsics:
    explicit = [key for key in ("fl_x", "fl_y", "cx", "cy", "w", "h") if key in transforms]
    if explicit:
        missing = [key for key in ("fl_x", "cx", "cy", "w", "h") if key not in transforms]
        if missing:
            raise UserError(f"{path}: explicit intrinsics need keys {', '.join(missing)}")
        try:
            values = {key: float(transforms[key]) for key in ("fl_x", "cx", "cy", "w", "h")}
            values["fl_y"] = float(transforms.get("fl_y", values["fl_x"]))
        except (TypeError, ValueError):
            raise UserError(f"{path}: intrinsics fl_x, fl_y, cx, cy, w, h must be numbers") from None
        if (int(values["w"]), int(values["h"])) != (width, height):
            raise UserError(f"{path}: w x h = {int(values['w'])} x {int(values['h'])} but the images are "
                            f"{width} x {height}")
        if not all(math.isfinite(v) for v in values.values()) or values["fl_x"] <= 0 or values["fl_y"] <= 0:
            raise UserError(f"{path}: focal lengths must be finite and positive")
        return Intrinsics(width, height, values["fl_x"], values["fl_y"], values["cx"], values["cy"])
    if "camera_angle_x" not in transforms:
        raise UserError(f"{path}: missing key 'camera_angle_x' (or explicit fl_x, cx, cy, w, h)")
    angle = transforms["camera_angle_x"]
    if not isinstance(angle, (int, float)) or not 0 < angle < math.pi:
        raise UserError(f"{path}: camera_angle_x must be a number in (0, pi) radians, got {angle!r}")
    return Intrinsics.from_fov_x(width, height, float(angle))


def _frame_matrix(frame, path: Path, index: int) -> np.ndarray:
    where = f"{path}: frame {index}"
    if not isinstance(frame, dict):
        raise UserError(f"{where}: expected an object with file_path and transform_matrix")
    for key in ("file_path", "transform_matrix"):
        if key not in frame:
            raise UserError(f"{where}: missing key '{key}'")
    try:
        matrix = np.asarray(frame["transform_matrix"], dtype=np.float64)
    except (TypeError, ValueError):
        raise UserError(f"{where}: transform_matrix must be a 4x4 array of numbers") from None
    if matrix.shape != (4, 4):
        raise UserError(f"{where}: transform_matrix must be 4x4, got shape {matrix.shape}")
    if not np.all(np.isfinite(matrix)):
        raise UserError(f"{where}: transform_matrix has non-finite values")
    error = rigidity_error(matrix)
    if error > RIGIDITY_TOLERANCE:
        raise UserError(f"{where}: transform_matrix is not a rigid transform (rotation error {error:.3g}); "
                        "cameras must be rotation + translation only")
    return matrix


def _image_path(root: Path, file_path: str) -> Path:
    path = root / file_path
    return path if path.suffix else path.with_name(path.name + ".png")


def _read_frames(root: Path, split: str) -> tuple[Path, dict, list, list[np.ndarray], list[Path]]:
    """(transforms file, its contents, the split's frames, their (4, 4) camera-to-world
    matrices, their image paths), checked, with one-line errors naming the file."""
    path, selection = _transforms_file(root, split)
    transforms = files.read_json(path)
    frames = transforms.get("frames")
    if not isinstance(frames, list):
        raise UserError(f"{path}: missing key 'frames' (a list)")
    frames = _select_frames(frames, selection)
    if not frames:
        raise UserError(f"{path}: split '{split}' has no frames")
    matrices = [_frame_matrix(frame, path, index) for index, frame in enumerate(frames)]
    return path, transforms, frames, matrices, [_image_path(root, str(frame["file_path"])) for frame in frames]


def load_cameras(root: str | Path, split: str) -> tuple[np.ndarray, Intrinsics]:
    """A split's cameras without its images: (N, 4, 4) float64 Blender camera-to-world
    matrices and the intrinsics (the image size read from the first frame)."""
    path, transforms, _, matrices, image_paths = _read_frames(Path(root), split)
    height, width = files.read_png(image_paths[0]).shape[:2]
    return np.stack(matrices), _intrinsics(transforms, path, width, height)


def frame_images(root: str | Path, split: str) -> list[Path]:
    """The image file of every frame of a split, in order, without reading them."""
    return _read_frames(Path(root), split)[4]


def split_size(root: str | Path, split: str, downscale: int = 1) -> tuple[int, int, int]:
    """(views, width, height) of a split without loading its images: the transforms file's
    frame count and the first image's header (full resolution), with the same one-line errors
    as :func:`load_split`, ``downscale`` included."""
    from PIL import Image

    path, _, frames, _, image_paths = _read_frames(Path(root), split)
    try:
        with Image.open(image_paths[0]) as image:
            width, height = image.size
    except FileNotFoundError:
        raise UserError(f"{image_paths[0]}: image file not found") from None
    except Exception as error:  # Pillow raises several types for corrupt files
        raise UserError(f"{image_paths[0]}: cannot read image ({files.first_line(error)})") from None
    check_downscale(path, width, height, downscale)
    return len(frames), width, height


def check_downscale(path: Path, width: int, height: int, downscale: int) -> None:
    """Refuse (UserError naming ``path``) a downscale factor larger than the images' sides."""
    if width < downscale or height < downscale:
        raise UserError(f"{path}: images of {width}x{height} cannot be downscaled by {downscale}; "
                        f"use a --downscale of at most {min(width, height)}")


def load_split(root: str | Path, split: str, with_depth: bool = True, downscale: int = 1) -> Split:
    """Load one split: images, cameras, intrinsics, and ground-truth depth when present.

    Depth is required for mi_nerf datasets (``dataset.json`` names a depth convention) and
    read for others when the first frame's ``<image stem>_depth.exr`` exists; when read,
    every frame must have one, with channels Z and A of the image's size. ``downscale``:
    see :func:`downscale_split`.
    """
    if downscale < 1:
        raise UserError(f"downscale must be a positive integer, got {downscale}")
    root = Path(root)
    path, transforms, frames, matrices, image_paths = _read_frames(root, split)
    images = None
    for index, image_path in enumerate(image_paths):
        image = files.read_png(image_path)
        if images is None:
            # Each image goes straight into the split's array: a list stacked at the end
            # copied 1 GB for 100 views at 800 px and held both (5.5 s of a 12 s load).
            images = np.empty((len(image_paths), *image.shape), dtype=np.float32)
        elif image.shape != images.shape[1:]:
            raise UserError(f"{path}: frame {index} ({image_path.name}) is {image.shape[1]}x{image.shape[0]} "
                            f"but frame 0 is {images.shape[2]}x{images.shape[1]}; "
                            "all images of a split must have one size")
        images[index] = image
    height, width = images.shape[1:3]
    split_data = Split(split, images, np.stack(matrices), _intrinsics(transforms, path, width, height),
                       [str(frame["file_path"]) for frame in frames], has_alpha=files.png_has_alpha(image_paths[0]))
    if with_depth:
        info = read_info(root)
        if (info is not None and "depth_convention" in info) or depth_path(image_paths[0]).exists():
            _attach_depth(split_data, image_paths)
    if downscale > 1:
        check_downscale(path, width, height, downscale)
        split_data = downscale_split(split_data, downscale)
    return split_data


def _blocks(values: np.ndarray, factor: int) -> np.ndarray:
    """(N, H, W, ...) -> (N, H // f, W // f, f * f, ...): each output pixel's f x f block
    (the right and bottom remainders cropped)."""
    count, height, width = values.shape[:3]
    rows, columns = height // factor, width // factor
    cropped = values[:, :rows * factor, :columns * factor]
    blocks = cropped.reshape(count, rows, factor, columns, factor, *values.shape[3:])
    return np.moveaxis(blocks, 3, 2).reshape(count, rows, columns, factor * factor, *values.shape[3:])


def downscale_split(split: Split, factor: int) -> Split:
    """The split at 1 / ``factor`` of its resolution (nerfstudio's downscale factor,
    nerf-pytorch's half_res), with the intrinsics scaled to match
    (:meth:`mi_nerf.data.cameras.Intrinsics.downscaled`).

    Colour is box-filtered in linear light with premultiplied alpha, as a camera with
    larger pixels would see it: a = mean a_i, c = srgb(mean(linear(c_i) a_i) / a) (0 where
    a = 0). Depth cannot be averaged across an edge, so a block counts as a hit (A = 1) only
    where all of its pixel-centre rays hit, with Z the mean of their z-depths; blocks on an
    object's outline are left out of depth scoring (A = 0, Z = 0).
    """
    images = _blocks(split.images, factor)
    alpha = images[..., 3].mean(axis=-1)
    premultiplied = (files.linear_from_srgb(images[..., :3]) * images[..., 3:]).mean(axis=-2)
    colour = np.divide(premultiplied, alpha[..., None], out=np.zeros_like(premultiplied), where=alpha[..., None] > 0)
    downscaled = np.concatenate([files.srgb_from_linear(colour), alpha[..., None]], axis=-1).astype(np.float32)
    depth = mask = None
    if split.depth is not None:
        hit = _blocks(split.depth_mask, factor).min(axis=-1) > 0.5
        mask = hit.astype(np.float32)
        depth = np.where(hit, _blocks(split.depth, factor).mean(axis=-1), 0.0).astype(np.float32)
    return Split(split.name, downscaled, split.camera_to_world, split.intrinsics.downscaled(factor), split.file_paths,
                 depth, mask, split.has_alpha)


def depth_path(image_path: Path) -> Path:
    """``train/r_3.png`` -> ``train/r_3_depth.exr``."""
    return image_path.with_name(image_path.stem + DEPTH_SUFFIX)


def _attach_depth(split: Split, image_paths: list[Path]) -> None:
    height, width = split.images.shape[1:3]
    depth, mask = (np.empty((len(image_paths), height, width), dtype=np.float32) for _ in range(2))
    for index, image_path in enumerate(image_paths):  # straight into the arrays, as the images
        exr_path = depth_path(image_path)
        channels = files.read_exr(exr_path, required=("Z", "A"))
        if channels["Z"].shape != (height, width):
            raise UserError(f"{exr_path}: depth is {channels['Z'].shape[1]}x{channels['Z'].shape[0]} "
                            f"but the image is {width}x{height}")
        depth[index], mask[index] = channels["Z"], channels["A"]
    split.depth, split.depth_mask = depth, mask


def first_views(split: Split, count: int) -> Split:
    """The first ``count`` views of a split (all of them when it has fewer)."""
    keep = slice(0, min(count, len(split)))
    return Split(split.name, split.images[keep], split.camera_to_world[keep], split.intrinsics,
                 split.file_paths[keep], None if split.depth is None else split.depth[keep],
                 None if split.depth_mask is None else split.depth_mask[keep], split.has_alpha)
