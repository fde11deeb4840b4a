"""Render Blender-style datasets with Mitsuba: RGBA images and exact ground-truth depth.

For each view the colour comes from Mitsuba's path tracer (emitters hidden, so the
background is transparent) on an RGBA film, and the depth from casting one ray per pixel
centre through the same pinhole with ``scene.ray_intersect``: Z = t * dot(d, forward),
the z-depth of the first surface hit, exact and unfiltered (Mitsuba's depth AOV is both
box-filtered and offset by the near-clip plane). A = 1 where that ray hits, else 0 (Z = 0).

Mitsuba's RGB is premultiplied by coverage; the PNGs hold straight alpha in sRGB like
Blender's: ``srgb(rgb / a)`` (0 where a = 0) and ``a``.

``surface.npz`` holds points sampled uniformly by area on the scene's shapes, their normals
and whether a training camera sees them (:mod:`mi_nerf.data.surface`), for scoring meshes.

The dataset is assembled in a hidden temporary folder next to the output and renamed into
place at the end, so an interrupted run never leaves a complete-looking dataset; what a
killed run left there is cleaned up (or an old dataset moved aside put back) when the next
one starts (mi_nerf.data.files.recover_directory).
"""

from __future__ import annotations

import functools
import math
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mi_nerf import backend
from mi_nerf.data import cameras, files, surface
from mi_nerf.errors import UserError, fault_point, library_errors

BLENDER_CAMERA_ANGLE_X = 0.6911112070083618  # the NeRF-synthetic datasets' field of view
DEFAULT_MAX_DEPTH = 8
SURFACE_STREAM = 1  # the surface samples' generator is seeded by (seed, 1), apart from the poses'
DEFAULT_ENVIRONMENT = {"type": "constant", "radiance": {"type": "rgb", "value": 1.0}}


@dataclass
class GenerateOptions:
    """What to render.

    scene: a built-in scene name or the path of a Mitsuba XML scene.
    width, height: image size in pixels.
    views: number of (train, val, test) views.
    spp: samples per pixel of the path tracer.
    seed: seeds the camera poses and the renderer's samples.
    up_axis: 'z' (built-in scenes, Blender) or 'y' (many Mitsuba XML scenes): where the
        camera hemisphere points.
    camera_angle_x: horizontal field of view in radians.
    surface_points: points sampled uniformly by area on the scene's shapes, with normals and
        whether a training camera sees them, written to ``surface.npz`` for mesh-eval
        (:mod:`mi_nerf.data.surface`); 0 writes none.
    """

    scene: str
    width: int = 200
    height: int = 200
    views: tuple[int, int, int] = (100, 100, 200)
    spp: int = 64
    seed: int = 0
    up_axis: str = "z"
    camera_angle_x: float = BLENDER_CAMERA_ANGLE_X
    surface_points: int = surface.DEFAULT_POINTS
    progress: bool = True
    timings: dict = field(default_factory=dict)


@dataclass
class LoadedScene:
    """A Mitsuba scene ready to render, with what the dataset records about it."""

    name: str
    scene: object
    bounding_box: np.ndarray  # (2, 3): min and max corner
    max_depth: int


def load_scene(name_or_path: str) -> LoadedScene:
    """Load a built-in scene by name or a Mitsuba XML file by path.

    A user scene keeps its shapes and emitters; its sensors are ignored (the dataset's
    cameras replace them). When it has no emitter, a uniform white environment is added.
    """
    mi = backend.mitsuba()
    from mi_nerf.data import scenes

    if name_or_path in scenes.SCENES:
        builtin = scenes.get(name_or_path)
        return LoadedScene(builtin.name, mi.load_dict(builtin.build()),
                           np.asarray(builtin.bounding_box, dtype=np.float64), builtin.max_depth)
    path = Path(name_or_path)
    if path.suffix.lower() != ".xml":
        raise UserError(f"unknown scene {name_or_path!r}: give a built-in scene "
                        f"({', '.join(scenes.SCENES)}) or the path of a Mitsuba .xml file")
    if not path.is_file():
        raise UserError(f"{path}: scene file not found")
    try:
        scene = mi.load_file(str(path))
    except Exception as error:  # Mitsuba raises RuntimeError with a long parser message
        raise UserError(f"{path}: Mitsuba could not load this scene ({files.first_line(error)})") from error
    if not scene.shapes():
        raise UserError(f"{path}: the scene has no shapes to render")
    if not scene.emitters():
        parts = {f"shape_{index}": shape for index, shape in enumerate(scene.shapes())}
        scene = mi.load_dict({"type": "scene", "default_environment": DEFAULT_ENVIRONMENT, **parts})
    bbox = scene.bbox()
    box = np.array([[bbox.min.x, bbox.min.y, bbox.min.z], [bbox.max.x, bbox.max.y, bbox.max.z]], dtype=np.float64)
    if not np.all(np.isfinite(box)):
        raise UserError(f"{path}: the scene's bounding box is not finite (an infinite shape?)")
    return LoadedScene(path.stem, scene, box, DEFAULT_MAX_DEPTH)


def camera_distance(bounding_box: np.ndarray, camera_angle_x: float, aspect: float) -> tuple[float, float, float]:
    """Camera orbit radius and near/far planes that keep the whole box in view.

    The box's bounding sphere (radius r around its centre) must fit the narrower field of
    view phi: distance = 1.05 r / sin(phi / 2). near = distance - r, far = distance + r.
    Returns (distance, near, far) in scene units.
    """
    radius = 0.5 * float(np.linalg.norm(bounding_box[1] - bounding_box[0]))
    half_x = 0.5 * camera_angle_x
    half_y = math.atan(math.tan(half_x) / aspect)
    distance = 1.05 * radius / math.sin(min(half_x, half_y))
    return distance, max(distance - radius, 1e-3), distance + radius


class ViewRenderer:
    """Renders RGBA and exact depth for one camera at a time, reusing one sensor."""

    def __init__(self, loaded: LoadedScene, intrinsics: cameras.Intrinsics, spp: int, near: float):
        self.mi = backend.mitsuba()
        self.loaded = loaded
        self.intrinsics = intrinsics
        self.spp = spp
        self.integrator = self.mi.load_dict({"type": "path", "max_depth": loaded.max_depth, "hide_emitters": True})
        self.sensor = self.mi.load_dict(cameras.mitsuba_sensor(np.eye(4), intrinsics, spp, near_clip=0.5 * near))
        self.sensor_parameters = self.mi.traverse(self.sensor)

    def render(self, camera_to_world: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Returns (RGBA image (H, W, 4) premultiplied linear float32, Z (H, W), A (H, W))."""
        mi = self.mi
        matrix = cameras.to_mitsuba_matrix(camera_to_world)
        self.sensor_parameters["to_world"] = mi.Transform4f(matrix.tolist())
        self.sensor_parameters.update()
        image = np.array(mi.render(self.loaded.scene, sensor=self.sensor, integrator=self.integrator,
                                   spp=self.spp, seed=seed), dtype=np.float32)
        depth, mask = self.depth(camera_to_world)
        return image, depth, mask

    def depth(self, camera_to_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Exact z-depth of the first hit along each pixel-centre ray, and the hit mask."""
        mi = self.mi
        origins, directions, z_scale = cameras.pixel_rays(camera_to_world, self.intrinsics)
        shape = z_scale.shape
        ray = mi.Ray3f(mi.Point3f(*(origins.reshape(-1, 3).T.astype(np.float32))),
                       mi.Vector3f(*(directions.reshape(-1, 3).T.astype(np.float32))))
        interaction = self.loaded.scene.ray_intersect(ray)
        hit = np.array(interaction.is_valid(), dtype=bool).reshape(shape)
        distance = np.array(interaction.t, dtype=np.float64).reshape(shape)
        depth = np.where(hit, distance * z_scale, 0.0).astype(np.float32)
        return depth, hit.astype(np.float32)


def straight_srgb(premultiplied: np.ndarray) -> np.ndarray:
    """Premultiplied linear RGBA (H, W, 4) -> straight-alpha sRGB RGBA in [0, 1]."""
    alpha = np.clip(premultiplied[..., 3:4], 0.0, 1.0)
    colour = np.divide(premultiplied[..., :3], alpha, out=np.zeros_like(premultiplied[..., :3]), where=alpha > 0)
    return np.concatenate([files.srgb_from_linear(colour), alpha], axis=-1)


def _check_options(options: GenerateOptions) -> None:
    if options.width <= 0 or options.height <= 0:
        raise UserError(f"resolution must be positive, got {options.width}x{options.height}")
    if any(count < 0 for count in options.views) or sum(options.views) == 0 or options.views[0] == 0:
        raise UserError(f"views must be non-negative with at least one training view, got {options.views}")
    if options.spp <= 0:
        raise UserError(f"spp must be positive, got {options.spp}")
    if options.up_axis not in cameras.UP_AXES:
        raise UserError(f"up axis must be one of {', '.join(cameras.UP_AXES)}, got {options.up_axis!r}")
    if options.surface_points < 0:
        raise UserError(f"surface points must be 0 (none) or more, got {options.surface_points}")


def _prepare_output(out: Path, overwrite: bool) -> Path:
    """Check ``out`` may be written and return a fresh temporary folder beside it, after
    recovering from a killed run (mi_nerf.data.files.recover_directory)."""
    files.recover_directory(out.resolve())
    if out.exists() and not out.is_dir():
        raise UserError(f"{out}: exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise UserError(f"{out}: folder exists and is not empty; pass --overwrite to replace it")
    try:
        out.resolve().parent.mkdir(parents=True, exist_ok=True)
        return files.staging_directory(out.resolve())
    except OSError as error:
        raise UserError(f"{out}: cannot write here ({error.strerror})") from None


def generate(options: GenerateOptions, out: str | Path, overwrite: bool = False) -> dict:
    """Render the dataset described by ``options`` into folder ``out``; returns dataset.json's content."""
    from tqdm import tqdm

    _check_options(options)
    out = Path(out)
    loaded = load_scene(options.scene)
    staging = _prepare_output(out, overwrite)
    try:
        intrinsics = cameras.Intrinsics.from_fov_x(options.width, options.height, options.camera_angle_x)
        centre = loaded.bounding_box.mean(axis=0)
        distance, near, far = camera_distance(loaded.bounding_box, options.camera_angle_x,
                                              options.width / options.height)
        rng = np.random.default_rng(options.seed)
        poses = {
            "train": cameras.hemisphere_poses(options.views[0], centre, distance, options.up_axis, rng),
            "val": cameras.hemisphere_poses(options.views[1], centre, distance, options.up_axis, rng),
            "test": cameras.orbit_poses(options.views[2], centre, distance, options.up_axis),
        }
        if options.surface_points:
            with library_errors(f"{loaded.name}: Mitsuba could not sample {options.surface_points} surface points",
                                "lower --surface-points or check the scene's shapes"):
                samples = surface.ground_truth(loaded.scene, options.surface_points, poses["train"], intrinsics,
                                               np.random.default_rng([options.seed, SURFACE_STREAM]))
            surface.write(staging / surface.SURFACE_FILE, samples)
        rendering = functools.partial(library_errors, f"{loaded.name}: Mitsuba could not render "
                                      f"{options.width}x{options.height} at {options.spp} spp",
                                      "lower --res or --spp, or check the scene")
        with rendering():
            renderer = ViewRenderer(loaded, intrinsics, options.spp, near)
        seconds = []
        with tqdm(total=sum(options.views), desc=f"generate {loaded.name}", unit="view",
                  disable=not options.progress) as progress:
            for split, matrices in poses.items():
                (staging / split).mkdir()
                frames = []
                for index, matrix in enumerate(matrices):
                    start = time.perf_counter()
                    with rendering():
                        image, depth, mask = renderer.render(matrix, seed=options.seed * 1_000_003 + len(seconds))
                    files.write_png(staging / split / f"r_{index}.png", straight_srgb(image))
                    files.write_exr(staging / split / f"r_{index}_depth.exr", {"Z": depth, "A": mask})
                    seconds.append(time.perf_counter() - start)
                    fault_point("view")
                    frames.append({"file_path": f"./{split}/r_{index}", "rotation": 2 * math.pi / max(len(matrices), 1),
                                   "transform_matrix": matrix.tolist()})
                    progress.update()
                files.write_json(staging / f"transforms_{split}.json",
                                 {"camera_angle_x": options.camera_angle_x, "frames": frames})
        info = _dataset_info(options, loaded, near, far, distance, seconds)
        files.write_json(staging / "dataset.json", info)
        files.replace_directory(staging, out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return info


def _dataset_info(options, loaded, near, far, distance, seconds) -> dict:
    import drjit
    import mitsuba

    return {
        "scene": loaded.name,
        "source": options.scene if loaded.name != options.scene else "builtin",
        "bounding_box": loaded.bounding_box.tolist(),
        "near": near,
        "far": far,
        "camera_distance": distance,
        "up_axis": options.up_axis,
        "resolution": [options.width, options.height],
        "views": dict(zip(("train", "val", "test"), options.views)),
        "spp": options.spp,
        "surface_points": options.surface_points,
        "max_depth": loaded.max_depth,
        "seed": options.seed,
        "depth_convention": "Z = z-depth along the camera's viewing axis (scene units) of the first "
                            "surface hit by the pixel-centre ray; A = 1 on a hit, else 0 with Z = 0",
        "colour": "8-bit sRGB PNG, straight (not premultiplied) alpha",
        "mitsuba_version": mitsuba.__version__,
        "drjit_version": drjit.__version__,
        "backend": backend.active(),
        "seconds_per_view_median": float(np.median(seconds)) if seconds else None,
    }


def ensure(scene: str, resolution: int, root: str | Path, views=(100, 100, 200), spp: int = 64,
           surface_points: int = GenerateOptions.surface_points) -> Path:
    """The dataset ``root/<scene><resolution>`` of a built-in scene, generated when missing."""
    path = Path(root) / f"{scene}{resolution}"
    if not (path / "dataset.json").exists():
        generate(GenerateOptions(scene, resolution, resolution, tuple(views), spp=spp, surface_points=surface_points),
                 path)
    return path
