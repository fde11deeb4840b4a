"""The reference report's experiments (its Tables 2-4 and Figures 1, 4-6) on built-in scenes
(``scripts/reports/reference_experiments.py`` is the command line).

For every scene (a dataset ``DATA_ROOT/<scene><res>`` is generated with Mitsuba when
missing): the two ablations (SingleNeRF without positional encoding, DoubleNeRF from
scratch) and the four pipeline stages of :mod:`mi_nerf.studies.reference_pipeline`, each scored on the first
``views`` val views. Runs live in ``OUT/runs/<scene>/<stage>`` and a rerun skips what is
finished. Written to OUT:

- ``report.md``: the mean over scenes, then per scene the results table (val PSNR with the
  gain of each stage, SSIM, depth AbsRel, delta < 1.01, training minutes) and the figures;
- ``psnr_<scene>.png``: validation PSNR against cumulative iteration for the four stages
  (on the first val view), the ablations dashed;
- ``grid_<scene>.png``: for val view 0, one row per model: ground truth, prediction and
  absolute error of the colour, then ground-truth depth, predicted depth and relative
  depth error on the ground-truth mask (titled columns, colour bars);
- ``encoding_<scene>.png``: two val views, ground truth against the SingleNeRF without
  encoding and stage 2 (the SingleNeRF with encoding after as many iterations);
- ``results.json``: every summary.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mi_nerf.data import splits, files, generate
from mi_nerf.evaluation import metrics, plots
from mi_nerf.studies import reference_pipeline
from mi_nerf.training import run_folder
from mi_nerf.data.rays import composite_on_white

DEPTH_ERROR_SCALE = 0.1  # relative depth error shown at full colour


def validation_curve(run: Path) -> tuple[list[int], list[float]]:
    """(steps, val PSNR) logged by a run."""
    points = [(record["step"], record["val_psnr"]) for record in run_folder.read_metrics(run) if "val_psnr" in record]
    return [step for step, _ in points], [value for _, value in points]


def load_prediction(run: Path, index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A scored run's val view ``index``: colour (H, W, 3), z-depth and opacity (H, W)."""
    depth = files.read_exr(run / "val" / f"r_{index}_depth.exr", required=("Z", "A"))
    return files.read_png(run / "val" / f"r_{index}.png")[..., :3], depth["Z"], depth["A"]


def draw_curves(scene: str, runs: Path, stages: list[dict], ablations: list[dict], path: Path) -> None:
    """Val PSNR against cumulative iteration: the stages one after another, the ablations dashed."""
    curves = []
    for stage in stages:
        steps, values = validation_curve(runs / stage["stage"])
        start = stage["cumulative_iterations"] - stage["iterations"]
        curves.append((stage["description"], [start + step for step in steps], values, False))
    for ablation in ablations:
        curves.append((ablation["description"], *validation_curve(runs / ablation["stage"]), True))
    plots.validation_curves(scene, curves, [stage["cumulative_iterations"] for stage in stages], path)


def draw_grid(scene: str, split: splits.Split, runs: Path, summaries: list[dict], path: Path, index: int = 0) -> None:
    """One row per model of val view ``index``: colour and depth, ground truth, prediction, error."""
    ground_depth, mask = split.depth[index], split.depth_mask[index]
    rows = []
    for summary in summaries:
        colour, depth, opacity = load_prediction(runs / summary["stage"], index)
        relative, _, _ = metrics.relative_error_map(depth, opacity, ground_depth, mask)
        rows.append((f"{summary['stage']}\n{summary['psnr']:.2f} dB", colour, depth, opacity, relative))
    plots.image_grid(f"{scene}, val view {index}", composite_on_white(split.images[index]), ground_depth, mask,
                     rows, DEPTH_ERROR_SCALE, path)


def draw_encoding(scene: str, split: splits.Split, runs: Path, without: dict, stages: list[dict], path: Path) -> None:
    """Two val views: ground truth, the SingleNeRF without encoding, and with it after as many
    iterations (the end of pipeline stage 2)."""
    views = [(composite_on_white(split.images[index]), load_prediction(runs / without["stage"], index)[0],
              load_prediction(runs / stages[1]["stage"], index)[0]) for index in range(min(2, len(split)))]
    labels = ("ground truth", f"without encoding ({without['iterations']} it.): {without['psnr']:.2f} dB",
              f"with, stages 1-2 ({stages[1]['cumulative_iterations']} it.): {stages[1]['psnr']:.2f} dB")
    plots.encoding_comparison(f"{scene}: positional encoding", views, labels, path)


def mean_table(results: dict) -> str:
    """Mean over scenes of every model's val PSNR, SSIM, depth AbsRel, delta < 1.01 and
    training minutes (cumulative for the pipeline's stages)."""
    models = [result["ablations"] + result["stages"] for result in results.values()]
    lines = ["| model | iterations | training min | val PSNR | SSIM | depth AbsRel | delta < 1.01 |",
             "|---|---|---|---|---|---|---|"]
    for position, name in enumerate(summary["description"] for summary in models[0]):
        rows = [scene[position] for scene in models]
        mean = {key: float(np.nanmean([reference_pipeline.metric(row, key) for row in rows]))
                for key in ("psnr", "ssim", "abs_rel", "delta_1.01", "cumulative_seconds")}
        lines.append(f"| {name} | {rows[0]['cumulative_iterations']} | {mean['cumulative_seconds'] / 60:.1f} | "
                     f"{mean['psnr']:.2f} | {mean['ssim']:.3f} | {100 * mean['abs_rel']:.2f}% | "
                     f"{100 * mean['delta_1.01']:.1f}% |")
    return "\n".join(lines)


def run(out: Path, scenes: list[str], resolution: int, scale: str, views: int, validate_every: int,
        data_root: Path, overrides: list[str], command: str) -> str:
    """Run (or finish) every scene's models, draw the figures, write report.md and
    results.json; returns the report."""
    out.mkdir(parents=True, exist_ok=True)
    extra = [f"logging.validate_every={validate_every}", "logging.validation_views=1", *overrides]
    results, sections = {}, []
    for scene in scenes:
        dataset = generate.ensure(scene, resolution, data_root)
        runs = out / "runs" / scene
        ablations = reference_pipeline.run_ablations(dataset, runs, scale, extra, views)
        stages = reference_pipeline.run(dataset, runs, scale, extra, views)
        split = splits.first_views(splits.load_split(dataset, "val"), 2)
        draw_curves(scene, runs, stages, ablations, out / f"psnr_{scene}.png")
        draw_grid(scene, split, runs, ablations + stages, out / f"grid_{scene}.png")
        draw_encoding(scene, split, runs, ablations[0], stages, out / f"encoding_{scene}.png")
        results[scene] = {"dataset": str(dataset), "ablations": ablations, "stages": stages}
        sections.append(f"## {scene}\n\n{reference_pipeline.markdown_table(stages, ablations)}\n\n"
                        f"![PSNR against iteration](psnr_{scene}.png)\n\n![images](grid_{scene}.png)\n\n"
                        f"![encoding](encoding_{scene}.png)\n")
        files.write_json(out / "results.json", {"scale": scale, "resolution": resolution, "views": views,
                                                "scenes": results})
    header = (f"# Experiments at the `{scale}` scale, {resolution} px\n\n"
              f"Val metrics on the first {views} val views; training minutes exclude validation. "
              f"Command: `{command}`\n\n"
              f"## Mean over {len(results)} scenes\n\n{mean_table(results)}\n")
    report = "\n".join([header, *sections])
    files.write_text(out / "report.md", report)
    return report
