"""Ground-truth surface samples of a scene, for scoring extracted meshes (``surface.npz``).

Points are drawn uniformly by area over all of the scene's shapes with Mitsuba's own
sampling: each point picks shape k with probability A_k / sum_j A_j (``shape.surface_area()``;
drawn at once as multinomial counts, which is the same distribution), then a uniform point
on it with ``shape.sample_position(time=0, sample=(u, v))``, u, v uniform in [0, 1). The
normal is the one Mitsuba returns there (outward for closed shapes; for an open surface,
such as a leaf, its orientation is arbitrary).

A point is *seen* when at least one training camera sees it: it projects inside the image
(in front of the camera, 0 <= column < W, 0 <= row < H) and nothing lies between the camera
centre o and the point p: the first hit of the ray from o towards p
(``scene.ray_intersect_preliminary``) is at t >= (1 - 1e-4) |p - o| (a miss is t = inf).
The margin absorbs float32 rounding of p and of the intersection. (``scene.ray_test`` with
maxt = (1 - 1e-4) |p - o| would ask the same and is 1.5x faster on meshes, but on grazing
rays its float32 analytic sphere test reported a block 5e-4 before the hit that
``ray_intersect_preliminary`` placed within 1e-5 of p.)

There is no facing test: a closed surface seen from behind is always occluded by its own
front first, and an open surface (a leaf, a card) counts as seen from either side, as the
renders show it.

``surface.npz`` holds ``points`` (N, 3) float32 in scene units, ``normals`` (N, 3) float32
unit vectors and ``seen`` (N,) bool. Reading it needs neither Mitsuba nor Dr.Jit.
"""

from __future__ import annotations

import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mi_nerf import backend
from mi_nerf.data import cameras, files
from mi_nerf.errors import UserError

SURFACE_FILE = "surface.npz"
DEFAULT_POINTS = 1_000_000
CHUNK = 1 << 20  # points per Mitsuba call: bounds memory
CAMERA_GROUP = 8  # cameras per device loop between compactions
OCCLUSION_MARGIN = 1e-4  # relative to the camera-point distance
KEYS = ("points", "normals", "seen")


@dataclass
class SurfaceSamples:
    """points (N, 3) float32 (scene units), normals (N, 3) float32, seen (N,) bool."""

    points: np.ndarray
    normals: np.ndarray
    seen: np.ndarray

    def __len__(self) -> int:
        return len(self.points)


def _shape_areas(shapes) -> np.ndarray:
    """(K,) float64 surface areas of the shapes, scene units squared."""
    areas = []
    for shape in shapes:
        try:
            areas.append(float(shape.surface_area()[0]))
        except RuntimeError as error:  # e.g. instances: "Shape::surface_area(): not implemented!"
            raise UserError(f"shape {shape.id()!r}: Mitsuba cannot sample its surface by area "
                            f"({files.first_line(error)}); generate with --surface-points 0 to skip "
                            f"{SURFACE_FILE}") from None
    return np.asarray(areas, dtype=np.float64)


def _shape_key(shape) -> tuple:
    """Sort key of a shape: its id, then its bounding box (XML shapes often have no id)."""
    box = shape.bbox()
    return (shape.id(), *(float(value) for value in (*box.min, *box.max)))


def sample_surface(scene, count: int, generator: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``count`` points uniform by area over the shapes of a Mitsuba ``scene``, and their normals.

    Returns (points (count, 3), normals (count, 3)), float32, scene units, grouped by shape
    in the order of :func:`_shape_key` (``scene.shapes()`` comes in a different order from
    one load of a scene to the next).
    """
    mi = backend.mitsuba()
    shapes = sorted(scene.shapes(), key=_shape_key)
    areas = _shape_areas(shapes)
    total = areas.sum()
    if not (np.isfinite(total) and total > 0):
        raise UserError(f"the scene's shapes have total area {total}; nothing to sample surface points on")
    per_shape = generator.multinomial(count, areas / total)
    points, normals = [], []
    for shape, shape_count in zip(shapes, per_shape):
        for start in range(0, shape_count, CHUNK):
            size = min(CHUNK, shape_count - start)
            u, v = generator.random((2, size), dtype=np.float32)
            sample = shape.sample_position(0.0, mi.Point2f(mi.Float(u), mi.Float(v)))
            points.append(np.array(sample.p, dtype=np.float32).T)
            normals.append(np.array(sample.n, dtype=np.float32).T)
    empty = [np.zeros((0, 3), np.float32)]
    return np.concatenate(points or empty), np.concatenate(normals or empty)


def _camera_table(camera_to_world: np.ndarray) -> np.ndarray:
    """(K, 4, 4) camera-to-world -> float32 (12 K,): per camera its right, up and back axes
    (the rotation's columns) and its position."""
    matrices = np.asarray(camera_to_world, dtype=np.float64).reshape(-1, 4, 4)
    return matrices[:, :3, :].transpose(0, 2, 1).reshape(-1).astype(np.float32)


def _seen_kernel(scene, points, table, camera_count: int, intrinsics: cameras.Intrinsics):
    """Bool (N): Point3f ``points`` seen by one of the ``camera_count`` cameras of ``table``.

    One symbolic loop over the cameras, which a point leaves once seen. Camera-space
    q = R^T (p - o) (R's columns: right, up, back); in view when depth = -q_z > 0,
    column = cx + fx q_x / depth in [0, W) and row = cy - fy q_y / depth in [0, H).
    """
    import drjit as dr

    mi = backend.mitsuba()

    def unfinished(camera, seen):
        return (camera < camera_count) & ~seen

    def test_camera(camera, seen):
        right, up, back, origin = (mi.Vector3f(*(dr.gather(mi.Float, table, camera * 12 + 3 * axis + row)
                                                 for row in range(3))) for axis in range(4))
        offset = points - origin
        depth = -dr.dot(offset, back)
        column = intrinsics.cx + intrinsics.fx * dr.dot(offset, right) / depth
        row = intrinsics.cy - intrinsics.fy * dr.dot(offset, up) / depth
        in_view = (depth > 0) & (column >= 0) & (column < intrinsics.width) & (row >= 0) & (row < intrinsics.height)
        distance = dr.norm(offset)
        hit = scene.ray_intersect_preliminary(mi.Ray3f(mi.Point3f(origin), offset / distance), active=in_view)
        return camera + 1, seen | (in_view & (hit.t >= (1.0 - OCCLUSION_MARGIN) * distance))

    _, seen = dr.while_loop((mi.UInt32(0), dr.zeros(mi.Bool, dr.width(points))), unfinished, test_camera)
    return seen


def seen_by_cameras(scene, points: np.ndarray, camera_to_world: np.ndarray,
                    intrinsics: cameras.Intrinsics) -> np.ndarray:
    """Bool (N,): each of the (N, 3) points (scene units) is seen by at least one of the
    (K, 4, 4) Blender cameras with ``intrinsics`` (in view and unoccluded, see the module
    docstring).

    Runs on the device in chunks of CHUNK points; after every CAMERA_GROUP cameras the
    points already seen are dropped (a SIMD packet of the loop runs until all its lanes are
    done, so without that the last unseen lane keeps the whole packet busy).
    """
    mi = backend.mitsuba()
    table = _camera_table(camera_to_world)
    count = len(table) // 12
    points = np.asarray(points, dtype=np.float32)
    seen = np.zeros(len(points), dtype=bool)
    for start in range(0, len(points), CHUNK):
        unseen = np.arange(start, min(start + CHUNK, len(points)))
        for first in range(0, count, CAMERA_GROUP):
            group = min(CAMERA_GROUP, count - first)
            block = mi.Point3f(*(mi.Float(column) for column in points[unseen].T))
            cameras_of_group = mi.Float(table[12 * first:12 * (first + group)])
            now_seen = np.array(_seen_kernel(scene, block, cameras_of_group, group, intrinsics), dtype=bool)
            seen[unseen[now_seen]] = True
            unseen = unseen[~now_seen]
            if not len(unseen):
                break
    return seen


def ground_truth(scene, count: int, camera_to_world: np.ndarray, intrinsics: cameras.Intrinsics,
                 generator: np.random.Generator) -> SurfaceSamples:
    """Sample ``count`` surface points (:func:`sample_surface`) and flag those the training
    cameras ``camera_to_world`` (K, 4, 4) see (:func:`seen_by_cameras`)."""
    points, normals = sample_surface(scene, count, generator)
    return SurfaceSamples(points, normals, seen_by_cameras(scene, points, camera_to_world, intrinsics))


def write(path: str | Path, samples: SurfaceSamples) -> None:
    """Write ``surface.npz`` atomically and byte-reproducibly: an uncompressed zip of .npy
    files (random floats do not compress) with a fixed date, so one seed gives one file."""
    arrays = {"points": samples.points.astype(np.float32), "normals": samples.normals.astype(np.float32),
              "seen": samples.seen.astype(bool)}
    with files.atomic_path(path) as temporary:
        with zipfile.ZipFile(temporary, "w") as archive:
            for key, array in arrays.items():
                with archive.open(zipfile.ZipInfo(f"{key}.npy", date_time=(1980, 1, 1, 0, 0, 0)), "w",
                                  force_zip64=True) as handle:
                    np.lib.format.write_array(handle, np.ascontiguousarray(array), allow_pickle=False)


def read(path: str | Path) -> SurfaceSamples:
    """Read and check ``surface.npz``, with one-line errors naming the file and the fix."""
    path = Path(path)
    regenerate = "regenerate the dataset with mi-nerf generate (it writes surface.npz)"
    if not path.is_file():
        raise UserError(f"{path}: file not found; {regenerate}")
    try:
        with np.load(path, allow_pickle=False) as stored:
            missing = [key for key in KEYS if key not in stored.files]
            if missing:
                raise UserError(f"{path}: lacks {', '.join(missing)}; {regenerate}")
            samples = SurfaceSamples(*(np.asarray(stored[key]) for key in KEYS))
    except UserError:
        raise
    except Exception as error:  # zipfile.BadZipFile, ValueError, OSError, EOFError for damaged files
        raise UserError(f"{path}: cannot read surface samples ({files.first_line(error)}); {regenerate}") from None
    count = len(samples.points)
    if count == 0:
        raise UserError(f"{path}: holds no points; {regenerate}")
    if (samples.points.shape != (count, 3) or samples.normals.shape != (count, 3) or samples.seen.shape != (count,)
            or not np.all(np.isfinite(samples.points))):
        raise UserError(f"{path}: expects finite points (N, 3), normals (N, 3) and seen (N,); {regenerate}")
    return SurfaceSamples(samples.points.astype(np.float32), samples.normals.astype(np.float32),
                          samples.seen.astype(bool))
