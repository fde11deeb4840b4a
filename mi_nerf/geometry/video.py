"""Render a camera path into an mp4 video and a depth video, resumably and atomically.

``render_frame(camera_to_world (4, 4)) -> (rgb (H, W, 3) in [0, 1], depth (H, W), opacity
(H, W))`` renders one frame (rgb as the images store it, e.g. on white; depth in scene
units). For ``FILE.mp4``:

- every frame i is written to ``FILE.frames/frame_{i:05d}.png`` (rgb) and
  ``FILE.frames/depth_{i:05d}.png`` (depth colour-mapped on the fixed range [low, high]
  with matplotlib's ``turbo``, blended over white by the opacity: white where nothing is hit),
  each atomically; a frame whose two PNGs exist is not rendered again, so an interrupted
  run resumes where it stopped. ``FILE.frames/path.json`` records the poses and the depth
  range; frames of another path or range are refused instead of being mixed in;
- then ``FILE.mp4`` and ``FILE_depth.mp4`` are encoded from the PNGs (H.264, yuv420p, through
  imageio's ffmpeg plugin and the binary that the ``imageio-ffmpeg`` package ships), each
  into a temporary file renamed into place only when complete. yuv420p needs even sizes:
  an odd width or height is padded by repeating the last column or row.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np

from mi_nerf.data import files
from mi_nerf.errors import UserError, fault_point

COLOUR_MAP = "turbo"
QUALITY = 8  # imageio's ffmpeg quality, 0 .. 10


class VideoResult(NamedTuple):
    """The two videos written, frames rendered now and found done, and the seconds spent."""

    video: Path
    depth_video: Path
    rendered: int
    reused: int
    render_seconds: float
    encode_seconds: float


def frames_folder(path: Path) -> Path:
    """``FILE.mp4`` -> ``FILE.frames``."""
    return path.with_suffix(".frames")


def depth_video_path(path: Path) -> Path:
    """``FILE.mp4`` -> ``FILE_depth.mp4``."""
    return path.with_name(f"{path.stem}_depth{path.suffix}")


def depth_picture(depth: np.ndarray, opacity: np.ndarray, depth_range: tuple[float, float]) -> np.ndarray:
    """(H, W, 3) float in [0, 1]: ``turbo`` of (depth - low) / (high - low), clipped, over white
    by the opacity: opacity * turbo + (1 - opacity) * white."""
    import matplotlib

    low, high = depth_range
    mapped = matplotlib.colormaps[COLOUR_MAP](np.clip((depth - low) / (high - low), 0.0, 1.0))[..., :3]
    alpha = np.clip(opacity, 0.0, 1.0)[..., None]
    return alpha * mapped + (1.0 - alpha)


def _check_path_record(folder: Path, record: dict) -> None:
    """Write ``path.json`` in a new frames folder, or check that an existing one matches."""
    stored_path = folder / "path.json"
    if stored_path.exists():
        stored = files.read_json(stored_path)
        if stored != files.json_ready(record):
            raise UserError(f"{folder}: holds frames of another camera path or depth range; delete the "
                            "folder or choose another --out")
    else:
        files.write_json(stored_path, record)


def render_frames(folder: Path, poses: np.ndarray, render_frame: Callable, depth_range: tuple[float, float],
                  progress: bool = True) -> tuple[int, int]:
    """Render the frames of ``poses`` that ``folder`` lacks; returns (rendered, reused)."""
    from tqdm import tqdm

    folder.mkdir(parents=True, exist_ok=True)
    record = {"poses": np.asarray(poses, dtype=np.float64).round(9).tolist(),
              "depth_range": [float(value) for value in depth_range]}
    _check_path_record(folder, record)
    rendered = reused = 0
    for index in tqdm(range(len(poses)), desc="render path", unit="frame", disable=not progress):
        colour_path, depth_path = folder / f"frame_{index:05d}.png", folder / f"depth_{index:05d}.png"
        if colour_path.exists() and depth_path.exists():
            reused += 1
            continue
        rgb, depth, opacity = render_frame(poses[index])
        files.write_png(colour_path, np.asarray(rgb, dtype=np.float64))
        files.write_png(depth_path, depth_picture(np.asarray(depth, np.float64), np.asarray(opacity, np.float64),
                                                  depth_range))
        rendered += 1
        fault_point("frame")
    return rendered, reused


def _even(image: np.ndarray) -> np.ndarray:
    """Pad an (H, W, C) image to even H and W by repeating its last row and column."""
    pad = ((0, image.shape[0] % 2), (0, image.shape[1] % 2), (0, 0))
    return np.pad(image, pad, mode="edge") if any(p[1] for p in pad) else image


def encode(path: Path, pictures: list[Path], fps: float) -> None:
    """Encode the PNGs ``pictures`` (one frame each, in order) into the mp4 ``path``, atomically."""
    import imageio.v2 as imageio

    with files.atomic_path(path) as temporary:
        writer = imageio.get_writer(temporary, format="FFMPEG", fps=fps, codec="libx264", quality=QUALITY,
                                    pixelformat="yuv420p", macro_block_size=1, ffmpeg_log_level="error")
        try:
            for picture in pictures:
                writer.append_data(_even(np.asarray(imageio.imread(picture))[..., :3]))
        finally:  # imageio's __exit__ skips close() after an error, leaving ffmpeg to write the file later
            writer.close()


def write_video(path: str | Path, poses: np.ndarray, render_frame: Callable, depth_range: tuple[float, float],
                fps: float = 30.0, progress: bool = True) -> VideoResult:
    """Render ``poses`` (F, 4, 4) with ``render_frame`` and write ``path`` (an .mp4) and its
    depth video (see the module docstring). ``depth_range``: (low, high) z-depth in scene
    units mapped to the ends of the colour map."""
    path = Path(path)
    if path.suffix.lower() != ".mp4":
        raise UserError(f"{path}: the video must be an .mp4 file")
    if not len(poses):
        raise UserError("a camera path needs at least one frame")
    if not depth_range[0] < depth_range[1]:
        raise UserError(f"depth range must have low < high, got {tuple(depth_range)}")
    folder = frames_folder(path)
    start = time.perf_counter()
    rendered, reused = render_frames(folder, poses, render_frame, depth_range, progress)
    encoding = time.perf_counter()
    count = len(poses)
    encode(path, [folder / f"frame_{index:05d}.png" for index in range(count)], fps)
    encode(depth_video_path(path), [folder / f"depth_{index:05d}.png" for index in range(count)], fps)
    return VideoResult(path, depth_video_path(path), rendered, reused, encoding - start,
                       time.perf_counter() - encoding)
