"""Score a predicted mesh against a dataset's ground-truth surface (``mi-nerf mesh-eval``).

The DTU / NeuS convention, on point samples: the mesh is sampled uniformly by area
(:func:`sample_mesh`, seeded, as many points as the ground truth has by default) and
compared with ``surface.npz`` (:mod:`mi_nerf.data.surface`) through nearest neighbours
(``scipy.spatial.cKDTree``). With P the mesh samples, G all ground-truth points and
G_seen those a training camera sees, d(x, Y) = min_y |x - y|:

- accuracy     = mean_(p in P_seen) d(p, G): how far the mesh is from the true surface.
  P_seen are the mesh samples a training camera sees, with the mesh itself as the
  occluder (:func:`mi_nerf.geometry.visibility.seen_points`, the test ``surface.npz`` uses for
  G_seen): the visibility culling of MonoSDF and Neuralangelo. A field is never told what
  lies behind its surfaces or where no camera looks, and marching cubes turns that
  unconstrained density into interior sheets, which a gap in an unseen underside (a
  sphere's bottom) connects to the outside; culling leaves them out, and ``cull=False``
  (``--no-cull``) scores every sample.
  Against all of G, seen or not: the true surface is known everywhere, and a mesh that
  closes an object's unseen underside correctly is not wrong there; geometry far from
  every true surface (floaters, fog) that a camera sees counts in full.
- completeness = mean_(g in G_seen) d(g, P): how much of the surface that could be
  reconstructed is. Only the seen points: a camera never saw the rest.
- chamfer_l1   = (accuracy + completeness) / 2.
- precision(tau) = share of P_seen with d(p, G) < tau, recall(tau) = share of G_seen with
  d(g, P) < tau, f_score = 2 precision recall / (precision + recall) (0 when both are 0),
  at tau = 0.5% and 1% of the dataset box's diagonal (``bounding_box`` in dataset.json).
- normal_consistency = (mean_(P_seen) |n_p . n_g(p)| + mean_(G_seen) |n_g . n_p(g)|) / 2, with
  n_g(p) the normal of p's nearest ground-truth point and vice versa; the absolute value
  ignores orientation (open surfaces have none). Mesh samples carry their face's normal.

Distances are reported in scene units and divided by the diagonal. Point sampling puts a
floor under them: two independent samplings of one surface at density n points per unit
area lie about 0.5 / sqrt(n) apart (1e6 points on the unit sphere: 0.0018, 0.05% of its
box's diagonal).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mi_nerf.data import splits, files, surface
from mi_nerf.geometry import ply, visibility
from mi_nerf.errors import UserError
from mi_nerf.geometry.mesh import Mesh

TAU_FRACTIONS = (0.005, 0.01)
PICTURE_POINTS = 30_000  # mesh samples drawn in the picture
VIEWS = ((30.0, 45.0), (-30.0, 225.0))  # (elevation, azimuth) in degrees


def triangle_areas(mesh: Mesh) -> np.ndarray:
    """(F,) float64 area of each face, |(b - a) x (c - a)| / 2."""
    corners = mesh.vertices[mesh.faces].astype(np.float64)
    return 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)


def sample_mesh(mesh: Mesh, count: int, generator: np.random.Generator,
                areas: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``count`` points uniform by area on the mesh and their faces' unit normals.

    A face is drawn with probability area / total area, a point in it with barycentric
    weights (1 - sqrt(r1), sqrt(r1) (1 - r2), sqrt(r1) r2), r1, r2 uniform on [0, 1) (uniform
    on the triangle). ``areas``: :func:`triangle_areas` of the mesh, if the caller has them.
    Returns (count, 3) float64 points and normals.
    """
    areas = triangle_areas(mesh) if areas is None else areas
    total = areas.sum()
    if not total > 0:
        raise ValueError("the mesh has no area")
    face = generator.choice(len(areas), size=count, p=areas / total)
    root, second = np.sqrt(generator.random(count)), generator.random(count)
    weights = np.stack([1.0 - root, root * (1.0 - second), root * second], axis=1)
    corners = mesh.vertices[mesh.faces[face]].astype(np.float64)
    points = np.einsum("nk,nkc->nc", weights, corners)
    normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    return points, normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-300)


def _precision_recall(to_truth: np.ndarray, to_mesh: np.ndarray, tau: float) -> dict:
    precision = float(np.mean(to_truth < tau))
    recall = float(np.mean(to_mesh < tau))
    total = precision + recall
    return {"tau": tau, "precision": precision, "recall": recall,
            "f_score": 2.0 * precision * recall / total if total > 0 else 0.0}


def point_metrics(predicted: np.ndarray, predicted_normals: np.ndarray, truth: np.ndarray,
                  truth_normals: np.ndarray, seen: np.ndarray, diagonal: float) -> tuple[dict, np.ndarray]:
    """The metrics of the module docstring for point sets (all (N, 3), scene units; ``seen``
    (M,) bool over ``truth``; ``diagonal`` in scene units), and d(p, G) for each predicted
    point (N,). Distances are exactly 0 for identical sets."""
    from scipy.spatial import cKDTree

    to_truth, nearest_truth = cKDTree(truth).query(predicted, workers=-1)
    seen_points, seen_normals = truth[seen], truth_normals[seen]
    to_mesh, nearest_mesh = cKDTree(predicted).query(seen_points, workers=-1)
    accuracy, completeness = float(np.mean(to_truth)), float(np.mean(to_mesh))
    distances = {"accuracy": accuracy, "completeness": completeness, "chamfer_l1": 0.5 * (accuracy + completeness)}
    consistency = [float(np.mean(np.abs(np.sum(predicted_normals * truth_normals[nearest_truth], axis=1)))),
                   float(np.mean(np.abs(np.sum(seen_normals * predicted_normals[nearest_mesh], axis=1))))]
    metrics = {
        "distance": distances,
        "distance_over_diagonal": {key: value / diagonal for key, value in distances.items()},
        "f_score": {str(fraction): {"tau_over_diagonal": fraction,
                                    **_precision_recall(to_truth, to_mesh, fraction * diagonal)}
                    for fraction in TAU_FRACTIONS},
        "normal_consistency": float(np.mean(consistency)),
        "normal_consistency_parts": {"mesh_to_truth": consistency[0], "truth_to_mesh": consistency[1]},
    }
    return metrics, to_truth


def _read_inputs(ply_path, dataset_path):
    """(mesh, its face areas, ground truth, diagonal, up axis), with one-line errors for every
    bad input."""
    dataset_path = Path(dataset_path)
    mesh = ply.read(ply_path)
    areas = triangle_areas(mesh)
    if not areas.sum() > 0:
        raise UserError(f"{ply_path}: the mesh is empty ({len(mesh.faces)} faces, no area); nothing to score")
    info = splits.read_info(dataset_path) if dataset_path.is_dir() else None
    if info is None or "bounding_box" not in info:
        raise UserError(f"{dataset_path}: no dataset.json with a bounding_box; give a dataset folder written by "
                        "mi-nerf generate")
    truth = surface.read(dataset_path / surface.SURFACE_FILE)
    if not truth.seen.any():
        raise UserError(f"{dataset_path / surface.SURFACE_FILE}: no point is seen by a training camera; "
                        "completeness is undefined")
    box = np.asarray(info["bounding_box"], dtype=np.float64)
    return mesh, areas, truth, float(np.linalg.norm(box[1] - box[0])), info.get("up_axis", "z")


def evaluate(ply_path, dataset_path, samples: int | None = None, seed: int = 0,
             cull: bool = True) -> tuple[dict, np.ndarray]:
    """Score the mesh in ``ply_path`` against ``dataset_path``'s surface.npz.

    ``samples``: mesh points to draw (default: as many as the ground truth holds); ``cull``:
    score only those a training camera sees (:func:`mi_nerf.geometry.visibility.seen_points`).
    Returns (the JSON-ready report, the scored (M, 3) mesh points with their distance to the
    truth as a 4th column, for :func:`write_picture`).
    """
    mesh, areas, truth, diagonal, up_axis = _read_inputs(ply_path, dataset_path)
    count = len(truth) if samples is None else samples
    points, normals = sample_mesh(mesh, count, np.random.default_rng(seed), areas)
    if cull:
        seen = visibility.seen_points(mesh, points, dataset_path)
        if not seen.any():
            raise UserError(f"{ply_path}: no training camera of {dataset_path} sees the mesh; is it in the "
                            "dataset's scene frame? (--no-cull scores it anyway)")
        points, normals = points[seen], normals[seen]
    metrics, distances = point_metrics(points, normals, truth.points.astype(np.float64),
                                       truth.normals.astype(np.float64), truth.seen, diagonal)
    report = {
        "mesh": str(ply_path), "dataset": str(dataset_path),
        "mesh_vertices": len(mesh.vertices), "mesh_faces": len(mesh.faces),
        "mesh_area": float(areas.sum()),
        "mesh_samples": count, "seed": seed, "culled": cull, "mesh_samples_scored": len(points),
        "ground_truth_points": len(truth), "ground_truth_seen": int(truth.seen.sum()),
        "diagonal": diagonal, "up_axis": up_axis,
        **metrics,
        "notes": ("accuracy: mean distance of the scored mesh samples (culled: those a training camera sees, "
                  "the mesh occluding) to all ground-truth points; completeness: mean "
                  "distance of the seen ground-truth points to the mesh samples; chamfer_l1 their mean; "
                  "precision/recall/f_score at tau = fraction x diagonal; normal_consistency: mean |n . n'| of "
                  "nearest neighbours, both directions averaged."),
    }
    return report, np.concatenate([points, distances[:, None]], axis=1)


def format_summary(report: dict) -> str:
    """A few lines: the distances in scene units and % of the diagonal, F-scores, normals."""
    distance, relative = report["distance"], report["distance_over_diagonal"]
    scored = (f" ({report['mesh_samples_scored']} seen by a training camera)" if report["culled"] else "")
    lines = [f"mesh {report['mesh']}: {report['mesh_faces']} faces, {report['mesh_samples']} samples{scored}; "
             f"ground truth {report['ground_truth_points']} points, {report['ground_truth_seen']} seen; diagonal "
             f"{report['diagonal']:.4f}"]
    for key in ("accuracy", "completeness", "chamfer_l1"):
        lines.append(f"  {key:<13} {distance[key]:.5f} ({100 * relative[key]:.3f}% of the diagonal)")
    for fraction, scores in report["f_score"].items():
        lines.append(f"  tau {100 * float(fraction):.1f}%: precision {scores['precision']:.4f}, recall "
                     f"{scores['recall']:.4f}, F-score {scores['f_score']:.4f}")
    lines.append(f"  normal consistency {report['normal_consistency']:.4f}")
    return "\n".join(lines)


def write_picture(path: str | Path, report: dict, samples: np.ndarray, generator: np.random.Generator) -> None:
    """A PNG of (up to PICTURE_POINTS of) the scored mesh samples coloured by their distance to the
    ground truth, from two views, with a colour bar from 0 to 1% of the diagonal."""
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure

    shown = samples[generator.permutation(len(samples))[:PICTURE_POINTS]]
    points, distance = shown[:, :3], shown[:, 3]
    if report["up_axis"] == "y":  # matplotlib's 3-D axes are z-up: turn y-up scenes a quarter about x
        points = np.stack([points[:, 0], -points[:, 2], points[:, 1]], axis=1)
    size = float(np.clip(0.6 * PICTURE_POINTS / len(points), 0.6, 6.0))  # fewer points, larger dots
    top = TAU_FRACTIONS[-1] * report["diagonal"]
    norm = Normalize(0.0, top)
    figure = Figure(figsize=(11, 5.4), dpi=100, layout="constrained")
    relative = report["distance_over_diagonal"]
    f_score = report["f_score"][str(TAU_FRACTIONS[0])]["f_score"]
    figure.suptitle(f"{Path(report['mesh']).name}: accuracy {100 * relative['accuracy']:.3f}%, completeness "
                    f"{100 * relative['completeness']:.3f}% of the diagonal, F-score "
                    f"(tau {100 * TAU_FRACTIONS[0]:.1f}%) {f_score:.3f}", fontsize=10)
    for index, (elevation, azimuth) in enumerate(VIEWS):
        axes = figure.add_subplot(1, len(VIEWS), index + 1, projection="3d")
        axes.scatter(*points.T, c=distance, cmap="viridis", norm=norm, s=size, linewidths=0)
        axes.view_init(elev=elevation, azim=azimuth)
        axes.set_box_aspect(np.ptp(points, axis=0) + 1e-9)
        axes.set_title(f"seen from elevation {elevation:g}, azimuth {azimuth:g} degrees", fontsize=9)
        axes.set_xticklabels([])
        axes.set_yticklabels([])
        axes.set_zticklabels([])
    bar = figure.colorbar(ScalarMappable(norm, "viridis"), ax=figure.axes, extend="max", shrink=0.8)
    bar.set_label("distance to the ground truth (scene units)")
    with files.atomic_path(path) as temporary:
        figure.savefig(temporary, format="png")


def run(ply_path, dataset_path, json_path=None, picture=None, samples: int | None = None, seed: int = 0,
        cull: bool = True) -> dict:
    """Evaluate, then (only once everything was read) write the picture and the JSON file."""
    for path, flag in ((json_path, "--json"), (picture, "--picture")):
        if path is not None and Path(path).is_dir():
            raise UserError(f"{path}: is a folder; {flag} needs a file name")
    if samples is not None and samples <= 0:
        raise UserError(f"mesh samples must be positive, got {samples}")
    report, mesh_samples = evaluate(ply_path, dataset_path, samples, seed, cull)
    for path in (json_path, picture):
        if path is not None:
            Path(path).parent.mkdir(parents=True, exist_ok=True)
    if picture is not None:
        write_picture(picture, report, mesh_samples, np.random.default_rng(seed))
    if json_path is not None:
        files.write_json(json_path, report)
    return report

