"""A trained NeRFModel as the numpy callables that mesh extraction and videos take.

This is the one module of the geometry output that knows the model's API (today's
``NeRFModel``: ``coarse``/``fine`` fields with ``density_at`` and ``evaluate`` on box-normalised
(3, N) tensors, ``grid.query``, ``box_min``/``box_max``, ``near``/``far``). The mesh,
camera-path and video modules see only numpy arrays.

- Geometry and colour come from the field the final renders use: the fine field of a
  DoubleNeRF, else the coarse one. (``model.density`` is the coarse field's, which refreshes
  the occupancy grid.)
- Every field call gets exactly ``chunk`` points, the last chunk padded by repeating its
  last point, so Dr.Jit compiles its tensor kernels once.
- The model learns the PNGs' values, i.e. sRGB-encoded colour, so :func:`colour_function`
  decodes it to linear (the mesh module encodes it again for the PLY).
"""

from __future__ import annotations

from pathlib import Path

import drjit as dr
import numpy as np

from mi_nerf import backend
from mi_nerf.errors import library_errors
from mi_nerf.data import cameras, splits, files
from mi_nerf.rendering import images, sampling
from mi_nerf.geometry import mesh
from mi_nerf.fields.encoding import normalize_to_box
from mi_nerf.data.rays import RayTable

THRESHOLD_RAYS = 4096  # training rays marched for the automatic threshold
THRESHOLD_SAMPLES = 256  # samples per marched ray


def _evaluate_in_chunks(function, inputs: list[np.ndarray], chunk: int) -> np.ndarray:
    """``function(*tensors)`` over (N, C) numpy ``inputs`` as (C, chunk) TensorXf, ``chunk``
    rows at a time; returns its (chunk,) or (K, chunk) results as (N,) or (N, K) numpy."""
    count = len(inputs[0])
    parts = []
    for start in range(0, count, chunk):
        rows = np.minimum(np.arange(start, start + chunk), count - 1)  # pad by repeating the last point
        with dr.suspend_grad(), library_errors(f"evaluating the field at {chunk} points at once", "lower --chunk",
                                               allocations_only=True):
            tensors = (backend.TensorXf(np.ascontiguousarray(values[rows].T, dtype=np.float32)) for values in inputs)
            result = function(*tensors)
            values = np.asarray(result.numpy())
        parts.append(values[..., :min(chunk, count - start)])
    return np.concatenate(parts, axis=-1).T if parts else np.zeros(0)


def density_function(model, chunk: int = mesh.DEFAULT_CHUNK):
    """points (N, 3) scene units -> density (N,) of the final field."""
    field = model.final_field

    def density(points):
        return _evaluate_in_chunks(lambda p: field.density_at(normalize_to_box(p, model.box_min, model.box_max)),
                                   [points], chunk)

    return density


def inside_function(model, chunk: int = mesh.DEFAULT_CHUNK):
    """points (N, 3) scene units -> -f (N,) of a signed-distance model's final field (box-normalised
    units, > 0 inside): its surface is the level 0, meshed as a density at threshold 0."""
    field = model.final_field

    def inside(points):
        return -_evaluate_in_chunks(lambda p: field.sdf_at(normalize_to_box(p, model.box_min, model.box_max)),
                                    [points], chunk)

    return inside


def normal_function(model, chunk: int = mesh.DEFAULT_CHUNK):
    """points (N, 3) scene units -> (N, 3) unit outward normals of a signed-distance model: grad f
    by the field's central differences, scaled from box-normalised to scene units, normalised."""
    field = model.final_field
    scale = 2.0 / (np.asarray(model.box_max) - np.asarray(model.box_min))  # d x_n / d x per axis

    def normals(points):
        gradient = _evaluate_in_chunks(
            lambda p: field.gradient_at(normalize_to_box(p, model.box_min, model.box_max)), [points], chunk) * scale
        return (gradient / np.maximum(np.linalg.norm(gradient, axis=1, keepdims=True), 1e-12)).astype(np.float32)

    return normals


def occupied_function(model, chunk: int = mesh.DEFAULT_CHUNK):
    """points (N, 3) -> bool (N,): the occupancy grid's cell is occupied; None without a grid."""
    if model.grid is None:
        return None
    return lambda points: _evaluate_in_chunks(model.grid.query, [points], chunk).astype(bool)


def colour_function(model, chunk: int = mesh.DEFAULT_CHUNK):
    """(points (N, 3), view directions (N, 3)) -> linear RGB (N, 3) of the final field."""
    field = model.final_field

    def colour(points, view_directions):
        rgb = _evaluate_in_chunks(
            lambda p, d: field.evaluate(normalize_to_box(p, model.box_min, model.box_max), d)[1],
            [points, view_directions], chunk)
        return files.linear_from_srgb(np.clip(rgb, 0.0, 1.0))

    return colour


def render_frame_function(model, intrinsics: cameras.Intrinsics, chunk: int):
    """camera_to_world (4, 4) -> (rgb on white (H, W, 3), z-depth (H, W), opacity (H, W)),
    through :func:`mi_nerf.rendering.images.render_camera`."""

    def render_frame(camera_to_world):
        image = images.render_camera(model, camera_to_world, intrinsics, chunk)
        return image.colour, image.z_depth, image.opacity

    return render_frame


def training_half_transmittance_points(model, dataset: str | Path, density, rays: int = THRESHOLD_RAYS,
                                       samples: int = THRESHOLD_SAMPLES, seed: int = 0) -> np.ndarray:
    """Points (M, 3) where ``rays`` random foreground training rays (alpha > 0.5) reach
    transmittance 1/2, marching ``density`` with ``samples`` intervals over each ray's part
    in the scene box (:func:`mi_nerf.geometry.mesh.half_transmittance_points`), for
    :func:`mi_nerf.geometry.mesh.auto_threshold`."""
    table = RayTable(splits.load_split(dataset, "train", with_depth=False))
    foreground = np.flatnonzero(table.alpha > 0.5)
    chosen = np.sort(np.random.default_rng(seed).choice(foreground, min(rays, len(foreground)), replace=False))
    batch = table.gather(chosen.astype(np.uint32))
    t_start, t_end, _ = sampling.clip_to_box(batch.origins, batch.directions, model.box_min, model.box_max,
                                             model.near, model.far)
    origins, directions, _ = table.rays(chosen)
    return mesh.half_transmittance_points(density, origins, directions, t_start.numpy(), t_end.numpy(), samples)


def model_mesh(model, dataset: str | Path, resolution: int, threshold: float | str = "auto",
               chunk: int = mesh.DEFAULT_CHUNK) -> tuple[mesh.Extraction, float]:
    """The coloured mesh of a trained model (what ``mi-nerf mesh`` writes) and its level.

    A density model's surface is {density = ``threshold``}: as given, or 'auto'
    (:func:`mi_nerf.geometry.mesh.auto_threshold` at the training rays' transmittance-1/2
    points). A signed-distance model's is the zero level set {f = 0} (``threshold`` must be
    'auto'; the level returned is 0), with vertex normals from grad f. Vertex colours are
    the colour head's seen along the normal."""
    if model.has_surface:
        if threshold != "auto":
            raise ValueError("a signed-distance model is meshed at its zero level set, not at a threshold")
        result = mesh.extract_mesh(inside_function(model, chunk), [model.box_min, model.box_max], 0.0, resolution,
                                   occupied_function(model, chunk), chunk, quantity="-f")
        result.mesh.normals = normal_function(model, chunk)(result.mesh.vertices)
        threshold = 0.0
    else:
        density = density_function(model, chunk)
        if threshold == "auto":
            threshold = mesh.auto_threshold(density, training_half_transmittance_points(model, dataset, density))
        result = mesh.extract_mesh(density, [model.box_min, model.box_max], threshold, resolution,
                                   occupied_function(model, chunk), chunk)
    result.mesh.colours = mesh.vertex_colours(colour_function(model, chunk), result.mesh.vertices,
                                              result.mesh.normals, chunk)
    return result, float(threshold)
