"""The geometry table: built-in scenes trained with a preset, meshed and scored against the
exact surface of the scene (``scripts/reports/geometry_table.py`` is the command line).

For every scene a dataset ``DATA_ROOT/<scene><res>`` with ``surface.npz`` is generated when
missing; the run trains in ``OUT/<scene>-<preset>`` (mi_nerf.studies.depth_report.train_run), the
mesh is extracted at ``resolution``^3 with the automatic threshold (``mesh.ply``) and scored
with mesh-eval (``mesh.json``, ``mesh.png``). A row holds Chamfer-L1, accuracy and
completeness over the box diagonal, precision, recall and F-score at 1%, normal
consistency, the share of mesh samples a training camera sees (the scored ones), the face
count and the seconds of the extraction.
"""

from __future__ import annotations

import time
from pathlib import Path

from mi_nerf.training import checkpoint
from mi_nerf.studies import depth_report
from mi_nerf.geometry import field_functions, ply
from mi_nerf.data import files, generate
from mi_nerf.evaluation import mesh_eval


def row(scene: str, preset: str, run: Path, dataset: Path, resolution: int) -> dict:
    """Mesh the run (unless ``run/mesh.json`` holds a culled score) and return its table row."""
    report_path = run / "mesh.json"
    report = files.read_json(report_path) if report_path.exists() else {}
    if not report.get("culled"):  # none yet, or scored before mesh-eval culled
        model, _, _ = checkpoint.load_trained_model(run)
        start = time.perf_counter()
        result, threshold = field_functions.model_mesh(model, dataset, resolution)
        seconds = time.perf_counter() - start
        ply.write(run / "mesh.ply", result.mesh)
        report = mesh_eval.run(run / "mesh.ply", dataset, json_path=None, picture=run / "mesh.png")
        report["extraction"] = {"seconds": seconds, "lattice_seconds": result.lattice_seconds,
                                "marching_seconds": result.marching_seconds, "faces": len(result.mesh.faces),
                                "threshold": threshold, "resolution": resolution}
        files.write_json(report_path, report)
    return {"scene": scene, "preset": preset, "run": str(run), **report}


def markdown(rows: list[dict]) -> str:
    """The table: Chamfer-L1, accuracy, completeness (% of the diagonal), F-score at 1% with
    its precision and recall, normal consistency, the scored (seen) share of the mesh
    samples, faces, extraction seconds."""
    header = ("| scene | Chamfer-L1 | accuracy | completeness | F@1% (P / R) | F@0.5% | normal consistency | seen "
              "| faces | mesh s |")
    lines = [header, "|" + "---|" * (header.count("|") - 1)]
    for entry in rows:
        over = entry["distance_over_diagonal"]
        at_1, at_half = entry["f_score"]["0.01"], entry["f_score"]["0.005"]
        extraction = entry["extraction"]
        lines.append(f"| {entry['scene']} | {over['chamfer_l1']:.2%} | {over['accuracy']:.2%} | "
                     f"{over['completeness']:.2%} | {at_1['f_score']:.3f} ({at_1['precision']:.3f} / "
                     f"{at_1['recall']:.3f}) | {at_half['f_score']:.3f} | {entry['normal_consistency']:.3f} | "
                     f"{entry['mesh_samples_scored'] / entry['mesh_samples']:.0%} | {extraction['faces']:,} | "
                     f"{extraction['seconds']:.1f} |")
    return "\n".join(lines)


def run(scenes: list[str], preset: str, out: Path, data_root: Path, resolution: int, image_size: int, views, spp: int,
        overrides: list[str] = (), surface_points: int = generate.GenerateOptions.surface_points,
        log=print) -> list[dict]:
    """Train, mesh and score every scene; returns the rows."""
    rows = []
    for scene in scenes:
        dataset = generate.ensure(scene, image_size, data_root, views, spp, surface_points)
        folder = out / f"{scene}-{preset}"
        depth_report.train_run(dataset, folder, preset, list(overrides))
        rows.append(row(scene, preset, folder, dataset, resolution))
        log({key: rows[-1][key] for key in ("scene", "distance_over_diagonal", "f_score", "extraction")})
    return rows
