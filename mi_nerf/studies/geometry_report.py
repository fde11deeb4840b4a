"""The geometry table: built-in scenes trained with a preset, meshed and scored against the
exact surface of the scene (``scripts/reports/geometry_table.py`` is the command line).

For every scene a dataset ``DATA_ROOT/<scene><res>`` with ``surface.npz`` is generated when
missing; each (scene, preset) trains in ``OUT/<scene>-<preset>``
(mi_nerf.studies.depth_report.train_run), the mesh is extracted at ``resolution``^3 with the
automatic threshold, or at the zero level set for an sdf run (``mesh.ply``), and scored with
mesh-eval (``mesh.json``, ``mesh.png``); the first ``eval_views`` test views are scored with the
run's default depth estimator (``test-<estimator>/``). A row holds PSNR, SSIM, depth AbsRel,
delta < 1.01 and opacity in the mask; Chamfer-L1, accuracy and completeness over the box
diagonal, precision, recall and F-score at 1% and 0.5%, normal consistency, the share of mesh
samples a training camera sees (the scored ones); the face count, the seconds of the
extraction, and the training seconds and steps.
"""

from __future__ import annotations

import time
from pathlib import Path

from mi_nerf.training import checkpoint, run_folder
from mi_nerf.studies import depth_report
from mi_nerf.studies.run_scores import run_estimators, score_run, trained_steps
from mi_nerf.geometry import field_functions, ply
from mi_nerf.data import files, generate
from mi_nerf.evaluation import mesh_eval


def row(scene: str, preset: str, run: Path, dataset: Path, resolution: int, eval_views: int) -> dict:
    """Mesh the run (unless ``run/mesh.json`` holds a culled score), score its first
    ``eval_views`` test views, and return its table row."""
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
    estimator = run_estimators(run)[0]
    views = score_run(run, dataset, "test", run / f"test-{estimator}", views=eval_views, depth=estimator)
    return {"scene": scene, "preset": preset, "run": str(run), "seconds": run_folder.training_seconds(run),
            "steps": trained_steps(run), "depth": estimator, "views": views["mean"], **report}


def _optional(metrics: dict, key: str, template: str) -> str:
    """``metrics[key]`` formatted, '-' when absent (scores written before the key existed) or null."""
    value = metrics.get(key)
    return "-" if value is None else template.format(value)


def markdown(rows: list[dict]) -> str:
    """The table: PSNR, SSIM, depth AbsRel and delta < 1.01 on the mask and inside it (2 pixels
    in from its edge), opacity in the mask (the run's default estimator); Chamfer-L1 (% of the diagonal), F-score at 1% with its precision and
    recall, F-score at 0.5%, normal consistency, the scored (seen) share of the mesh samples,
    faces, extraction seconds, training seconds and steps."""
    header = ("| scene | preset | PSNR | SSIM | AbsRel | δ<1.01 | AbsRel inside | δ<1.01 inside | A in mask | Chamfer-L1 "
              "| F@1% (P / R) | F@0.5% | normal consistency | seen | faces | mesh s | training s | steps |")
    lines = [header, "|" + "---|" * (header.count("|") - 1)]
    for entry in rows:
        over, views = entry["distance_over_diagonal"], entry["views"]
        at_1, at_half = entry["f_score"]["0.01"], entry["f_score"]["0.005"]
        extraction = entry["extraction"]
        seconds = "-" if entry["seconds"] is None else f"{entry['seconds']:.0f}"
        lines.append(f"| {entry['scene']} | {entry['preset']} | {views['psnr']:.2f} | {views['ssim']:.3f} | "
                     f"{views['abs_rel']:.2%} | {views['delta_1.01']:.1%} | {_optional(views, 'abs_rel_interior', '{:.2%}')} | "
                     f"{_optional(views, 'delta_1.01_interior', '{:.1%}')} | {views['opacity_in_mask']:.3f} | "
                     f"{over['chamfer_l1']:.2%} | {at_1['f_score']:.3f} ({at_1['precision']:.3f} / "
                     f"{at_1['recall']:.3f}) | {at_half['f_score']:.3f} | {entry['normal_consistency']:.3f} | "
                     f"{entry['mesh_samples_scored'] / entry['mesh_samples']:.0%} | {extraction['faces']:,} | "
                     f"{extraction['seconds']:.1f} | {seconds} | {entry['steps'] or '-'} |")
    return "\n".join(lines)


def run(scenes: list[str], presets: list[str], out: Path, data_root: Path, resolution: int, image_size: int, views,
        spp: int, overrides: list[str] = (), surface_points: int = generate.GenerateOptions.surface_points,
        eval_views: int = 20, log=print) -> list[dict]:
    """Train, mesh and score every (scene, preset), presets side by side per scene; returns the rows."""
    rows = []
    for scene in scenes:
        dataset = generate.ensure(scene, image_size, data_root, views, spp, surface_points)
        for preset in presets:
            folder = out / f"{scene}-{preset}"
            depth_report.train_run(dataset, folder, preset, list(overrides))
            rows.append(row(scene, preset, folder, dataset, resolution, eval_views))
            log({key: rows[-1][key] for key in ("scene", "preset", "views", "distance_over_diagonal", "f_score",
                                                "extraction")})
    return rows
