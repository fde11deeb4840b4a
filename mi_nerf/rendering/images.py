"""Render whole images from a trained model and write them.

Images are rendered in chunks of ``chunk`` rays (bounded memory); the last chunk is padded
to the full size so every chunk reuses the same compiled kernels. Outputs per view:
``r_{i}.png`` (RGB composited on white, 8-bit sRGB like the dataset) and
``r_{i}_depth.exr`` with ``Z`` = the z-depth of the chosen estimator and ``A`` = accumulated
opacity; ``render.json`` in the folder records the estimator:

- ``expected``: sum w z / sum w, the mean termination depth given a hit (0 where the
  opacity is ~0). Right for a surface the field has made opaque; a translucent field, or
  fog in front of or behind the surface, pulls it off the surface.
- ``median``: where the transmittance crosses 1/2 (mi_nerf.rendering.compositing.median_distance; 0 where
  the opacity stays <= 1/2). Robust to thin fog and floaters, and exactly the surface of a
  sharp density step; it cannot average two surfaces (a glass pane in front of an object
  gives the nearer one that blocks half the light).
- ``surface`` (signed-distance runs only): the first zero crossing of f along the ray
  (mi_nerf.rendering.zero_crossing; 0 where the ray never crosses). The geometry itself,
  independent of how opaque the field has made it; the default for those runs
  (:func:`default_estimator`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Protocol

import drjit as dr
import numpy as np

from mi_nerf.data import cameras, files, splits
from mi_nerf.data.rays import RayBatch, RayTable
from mi_nerf.errors import UserError


class RayRenderer(Protocol):
    """What image rendering needs of a model (mi_nerf.model.NeRFModel is one): ``render(batch,
    packed)`` returns an output whose ``final`` holds per-ray colour (3, N), opacity, z_depth,
    distance and median_distance (N), with ``coarse_samples`` and ``fine_samples`` counts;
    ``has_surface`` says whether ``surface_distance(batch)`` (Float (N), 0 where no hit) exists."""

    has_surface: bool

    def render(self, rays: RayBatch, packed: bool = True): ...

    def surface_distance(self, rays: RayBatch): ...


def offered_estimators(has_surface: bool) -> tuple[str, ...]:
    """The depth estimators of a model with (``has_surface``: a signed-distance model) or
    without a surface, its default first: surface, expected, median; or expected, median."""
    return ("surface", "expected", "median") if has_surface else ("expected", "median")


def estimators(model: RayRenderer) -> tuple[str, ...]:
    """The depth estimators ``model`` offers, its default first (:func:`offered_estimators`)."""
    return offered_estimators(model.has_surface)


def default_estimator(model: RayRenderer) -> str:
    """'surface' for a signed-distance model, else 'expected'."""
    return estimators(model)[0]


def chosen_estimator(model: RayRenderer, depth: str | None) -> str:
    """``depth``, or :func:`default_estimator` when None; UserError when ``model`` does not offer it."""
    depth = default_estimator(model) if depth is None else depth
    if depth not in estimators(model):
        raise UserError(f"depth estimator {depth!r} is not available for this run; it offers "
                        f"{', '.join(estimators(model))} (surface depth needs an 'sdf' run)")
    return depth


def _z_depth(model: RayRenderer, output, batch: RayBatch, depth: str):
    """Float (N): the z-depth of estimator ``depth`` for the rendered ``output`` of ``batch``."""
    if depth == "expected":
        return output.z_depth
    distance = output.median_distance if depth == "median" else model.surface_distance(batch)
    return distance * batch.z_scale


@dataclass
class RenderedImage:
    """colour (H, W, 3) on white in [0, 1]; opacity, z_depth, distance (H, W) float32; the
    samples the fields were evaluated at per rendered ray (the last chunk's padding included)."""

    colour: np.ndarray
    opacity: np.ndarray
    z_depth: np.ndarray
    distance: np.ndarray
    samples_per_ray: float = 0.0


def render_view(model: RayRenderer, table: RayTable, view_index: int, intrinsics: cameras.Intrinsics,
                chunk: int, depth: str | None = None, packed: bool = True,
                before_chunk: Callable[[], None] | None = None) -> RenderedImage:
    """Render image ``view_index`` of ``table`` deterministically (no jitter); ``depth``: the
    estimator of ``z_depth`` (module docstring; None: :func:`default_estimator`). ``distance``
    is always the expected one.
    ``packed``: see :meth:`mi_nerf.model.NeRFModel.render`. ``before_chunk`` is called before
    each chunk is rendered; an exception it raises abandons the image (the viewer's way to drop
    a frame the camera has already left)."""
    depth = chosen_estimator(model, depth)
    pixels = intrinsics.width * intrinsics.height
    chunk = min(chunk, pixels)
    first = view_index * pixels
    parts = {"colour": [], "opacity": [], "z_depth": [], "distance": []}
    samples = 0
    for start in range(0, pixels, chunk):
        count = min(chunk, pixels - start)
        indices = np.arange(first + start, first + start + chunk, dtype=np.uint32)
        indices[count:] = first + start + count - 1  # pad: same kernel for every chunk
        if before_chunk is not None:
            before_chunk()
        with dr.suspend_grad():
            batch = table.gather(indices)
            rendered = model.render(batch, packed)
            samples += rendered.coarse_samples + rendered.fine_samples
            output = rendered.final
            z_depth = _z_depth(model, output, batch, depth)
            dr.eval(output.colour, output.opacity, z_depth, output.distance)  # one launch, not four
            parts["colour"].append(output.colour.numpy()[:, :count].T)
            parts["opacity"].append(output.opacity.numpy()[:count])
            parts["z_depth"].append(z_depth.numpy()[:count])
            parts["distance"].append(output.distance.numpy()[:count])
    shape = (intrinsics.height, intrinsics.width)
    return RenderedImage(np.clip(np.concatenate(parts["colour"]), 0.0, 1.0).reshape(*shape, 3),
                         *(np.concatenate(parts[key]).reshape(shape).astype(np.float32)
                           for key in ("opacity", "z_depth", "distance")),
                         samples / (chunk * len(range(0, pixels, chunk))))


def render_camera(model: RayRenderer, camera_to_world: np.ndarray, intrinsics: cameras.Intrinsics, chunk: int,
                  depth: str | None = None, before_chunk: Callable[[], None] | None = None) -> RenderedImage:
    """Render the view of one camera, ``camera_to_world`` (4, 4) Blender/OpenGL, with ``intrinsics``
    (:func:`render_view` on a one-view ray table): camera paths and the viewer render this way."""
    blank = np.zeros((1, intrinsics.height, intrinsics.width, 4), dtype=np.float32)
    view = splits.Split("camera", blank, np.asarray(camera_to_world, dtype=np.float64)[None], intrinsics, ["camera"])
    return render_view(model, RayTable(view), 0, intrinsics, chunk, depth, before_chunk=before_chunk)


def render_split(model: RayRenderer, split: splits.Split, out: str | Path, chunk: int, progress: bool = True,
                 table: RayTable | None = None, depth: str | None = None):
    """Render every view of ``split`` into folder ``out``; yields (index, RenderedImage).
    ``render.json`` is written after the last view: a folder without it is incomplete.

    ``table``: the split's rays, when the caller already built them; ``depth``: the estimator
    (None: :func:`default_estimator`).
    """
    from tqdm import tqdm

    depth = chosen_estimator(model, depth)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    table = RayTable(split) if table is None else table
    for index in tqdm(range(len(split)), desc=f"render {split.name}", unit="view", disable=not progress):
        image = render_view(model, table, index, split.intrinsics, chunk, depth)
        files.write_png(out / f"r_{index}.png", image.colour)
        files.write_exr(out / f"r_{index}_depth.exr", {"Z": image.z_depth, "A": image.opacity})
        yield index, image
    files.write_json(out / "render.json", {"split": split.name, "views": len(split), "depth": depth,
                                           "depth_channels": "Z = z-depth of the estimator, A = accumulated opacity"})
