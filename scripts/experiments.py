"""The reference report's experiments (its Tables 2-4 and Figures 1, 4-6) on built-in scenes.

    .venv/bin/python scripts/experiments.py --out REPORT_DIR [--scenes plant,blocks,wires] [--res 64]
        [--scale cpu|seed|tiny] [--views 10] [--validate-every 50] [--data-root data] [--set key=value ...]

For every scene (a dataset ``DATA_ROOT/<scene><res>`` is generated with Mitsuba when missing):
the two ablations (SingleNeRF without positional encoding, DoubleNeRF from scratch) and the
four pipeline stages of :mod:`mi_nerf.pipeline`, each scored on the first ``--views`` val
views. Runs live in ``REPORT_DIR/runs/<scene>/<stage>`` and a rerun skips what is finished.
Written to REPORT_DIR:

- ``report.md``: the mean over scenes, then per scene the results table (val PSNR with the
  gain of each stage, SSIM, depth AbsRel, delta < 1.01, training minutes) and the figures;
- ``psnr_<scene>.png``: validation PSNR against cumulative iteration for the four stages
  (on the first val view, every ``--validate-every`` steps), the ablations dashed;
- ``grid_<scene>.png``: for val view 0, one row per model: ground truth, prediction and
  absolute error of the colour, then ground-truth depth, predicted depth and relative
  depth error on the ground-truth mask;
- ``encoding_<scene>.png``: two val views, ground truth against the SingleNeRF without
  encoding and stage 2 (the SingleNeRF with encoding after as many iterations);
- ``results.json``: every summary.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

DEPTH_ERROR_SCALE = 0.1  # relative depth error shown at full colour


def ensure_dataset(scene: str, resolution: int, root: Path) -> Path:
    """The dataset of a built-in scene at ``resolution`` px, generated when missing."""
    from mi_nerf import generate

    path = root / f"{scene}{resolution}"
    if not (path / "dataset.json").exists():
        generate.generate(generate.GenerateOptions(scene, resolution, resolution), path)
    return path


def validation_curve(run: Path) -> tuple[list[int], list[float]]:
    """(steps, val PSNR) logged by a run."""
    from mi_nerf import train

    records = train.read_metrics(run)
    points = [(record["step"], record["val_psnr"]) for record in records if "val_psnr" in record]
    return [step for step, _ in points], [value for _, value in points]


def plot_curves(scene: str, runs: Path, stages, ablations, path: Path) -> None:
    """Val PSNR against cumulative iteration: the stages one after another, the ablations dashed."""
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(7, 4))
    for stage in stages:
        steps, values = validation_curve(runs / stage["stage"])
        start = stage["cumulative_iterations"] - stage["iterations"]
        axis.plot([start + step for step in steps], values, marker=".", label=stage["description"])
        axis.axvline(stage["cumulative_iterations"], color="grey", linewidth=0.5)
    for ablation in ablations:
        steps, values = validation_curve(runs / ablation["stage"])
        axis.plot(steps, values, linestyle="--", label=ablation["description"])
    axis.set_xlabel("cumulative iteration")
    axis.set_ylabel("val PSNR (dB, first val view)")
    axis.set_title(scene)
    axis.grid(alpha=0.3)
    axis.legend(fontsize=7)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def load_prediction(run: Path, index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A scored run's val view ``index``: colour (H, W, 3), z-depth and opacity (H, W)."""
    from mi_nerf import files

    depth = files.read_exr(run / "val" / f"r_{index}_depth.exr", required=("Z", "A"))
    return files.read_png(run / "val" / f"r_{index}.png")[..., :3], depth["Z"], depth["A"]


def plot_grid(scene: str, split, runs: Path, summaries: list[dict], path: Path, index: int = 0) -> None:
    """One row per model: colour GT / prediction / |error|, depth GT / prediction / relative error."""
    import matplotlib.pyplot as plt

    from mi_nerf import depth_eval
    from mi_nerf.rays import composite_on_white

    target = composite_on_white(split.images[index])
    ground_depth, mask = split.depth[index], split.depth_mask[index]
    hit = ground_depth[mask > 0]
    depth_range = (float(hit.min()), float(hit.max())) if hit.size else (0.0, 1.0)
    titles = ("colour: ground truth", "prediction", "|error| (x4)", "depth: ground truth", "prediction",
              f"relative error (0-{DEPTH_ERROR_SCALE:.0%})")
    figure, axes = plt.subplots(len(summaries), 6, figsize=(12, 2.1 * len(summaries)), squeeze=False)
    for row, summary in zip(axes, summaries):
        colour, depth, opacity = load_prediction(runs / summary["stage"], index)
        relative, _, _ = depth_eval.relative_error_map(depth, opacity, ground_depth, mask)
        masked_depth = np.where(opacity > 0.5, depth, np.nan)
        panels = (target, colour, np.clip(4 * np.abs(colour - target), 0, 1), np.where(mask > 0, ground_depth, np.nan),
                  masked_depth, relative)
        for column, (axis, panel) in enumerate(zip(row, panels)):
            if column < 3:
                axis.imshow(panel)
            elif column < 5:
                axis.imshow(panel, cmap="viridis", vmin=depth_range[0], vmax=depth_range[1])
            else:
                axis.imshow(panel, cmap="magma", vmin=0, vmax=DEPTH_ERROR_SCALE)
            axis.set_xticks([])
            axis.set_yticks([])
            if row is axes[0]:
                axis.set_title(titles[column], fontsize=8)
        row[0].set_ylabel(f"{summary['stage']}\n{summary['psnr']:.2f} dB", fontsize=8)
    figure.suptitle(f"{scene}, val view {index}", fontsize=9)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def plot_encoding(scene: str, split, runs: Path, without: dict, stages: list[dict], path: Path) -> None:
    """Two val views: ground truth, the SingleNeRF without encoding, and with it after as many
    iterations (the end of pipeline stage 2)."""
    import matplotlib.pyplot as plt

    from mi_nerf.rays import composite_on_white

    views = range(min(2, len(split)))
    figure, axes = plt.subplots(len(views), 3, figsize=(7.5, 2.5 * len(views)), squeeze=False)
    for row, index in zip(axes, views):
        images = (composite_on_white(split.images[index]), load_prediction(runs / without["stage"], index)[0],
                  load_prediction(runs / stages[1]["stage"], index)[0])
        labels = ("ground truth", f"without encoding ({without['iterations']} it.): {without['psnr']:.2f} dB",
                  f"with, stages 1-2 ({stages[1]['cumulative_iterations']} it.): "
                  f"{stages[1]['psnr']:.2f} dB")
        for axis, image, label in zip(row, images, labels):
            axis.imshow(image)
            axis.set_xticks([])
            axis.set_yticks([])
            axis.set_title(label, fontsize=7)
    figure.suptitle(f"{scene}: positional encoding", fontsize=9)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def mean_table(results: dict) -> str:
    """Mean over scenes of every model's val PSNR, SSIM, depth AbsRel, delta < 1.01 and
    training minutes (cumulative for the pipeline's stages)."""
    from mi_nerf import pipeline

    models = [result["ablations"] + result["stages"] for result in results.values()]
    lines = ["| model | iterations | training min | val PSNR | SSIM | depth AbsRel | delta < 1.01 |",
             "|---|---|---|---|---|---|---|"]
    for position, name in enumerate(summary["description"] for summary in models[0]):
        rows = [scene[position] for scene in models]
        mean = {key: float(np.nanmean([pipeline.metric(row, key) for row in rows]))
                for key in ("psnr", "ssim", "abs_rel", "delta_1.01", "cumulative_seconds")}
        lines.append(f"| {name} | {rows[0]['cumulative_iterations']} | {mean['cumulative_seconds'] / 60:.1f} | "
                     f"{mean['psnr']:.2f} | {mean['ssim']:.3f} | {100 * mean['abs_rel']:.2f}% | "
                     f"{100 * mean['delta_1.01']:.1f}% |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True)
    parser.add_argument("--scenes", default="plant,blocks,wires")
    parser.add_argument("--res", type=int, default=64)
    parser.add_argument("--scale", default="cpu", choices=("cpu", "seed", "tiny"))
    parser.add_argument("--views", type=int, default=10, help="val views scored per model")
    parser.add_argument("--validate-every", type=int, default=50)
    parser.add_argument("--data-root", default="data")
    parser.add_argument("--set", action="append", default=[], help="config override for every run")
    parser.add_argument("--backend", default="llvm", choices=("llvm", "cuda"))
    arguments = parser.parse_args()

    from mi_nerf import backend

    backend.use(arguments.backend)
    import matplotlib

    matplotlib.use("Agg")
    from mi_nerf import data, files, pipeline

    out = Path(arguments.out)
    out.mkdir(parents=True, exist_ok=True)
    extra = [f"validate_every={arguments.validate_every}", "validation_views=1", *arguments.set]
    results, sections = {}, []
    for scene in arguments.scenes.split(","):
        dataset = ensure_dataset(scene, arguments.res, Path(arguments.data_root))
        runs = out / "runs" / scene
        ablations = pipeline.run_ablations(dataset, runs, arguments.scale, extra, arguments.views)
        stages = pipeline.run(dataset, runs, arguments.scale, extra, arguments.views)
        split = data.first_views(data.load_split(dataset, "val"), 2)
        plot_curves(scene, runs, stages, ablations, out / f"psnr_{scene}.png")
        plot_grid(scene, split, runs, ablations + stages, out / f"grid_{scene}.png")
        plot_encoding(scene, split, runs, ablations[0], stages, out / f"encoding_{scene}.png")
        results[scene] = {"dataset": str(dataset), "ablations": ablations, "stages": stages}
        sections.append(f"## {scene}\n\n{pipeline.markdown_table(stages, ablations)}\n\n"
                        f"![PSNR against iteration](psnr_{scene}.png)\n\n![images](grid_{scene}.png)\n\n"
                        f"![encoding](encoding_{scene}.png)\n")
        files.write_json(out / "results.json", {"scale": arguments.scale, "resolution": arguments.res,
                                                "views": arguments.views, "scenes": results})
    header = (f"# Experiments at the `{arguments.scale}` scale, {arguments.res} px\n\n"
              f"Val metrics on the first {arguments.views} val views; training minutes exclude validation. "
              f"Command: `{' '.join(['scripts/experiments.py', *sys.argv[1:]])}`\n\n"
              f"## Mean over {len(results)} scenes\n\n{mean_table(results)}\n")
    report = "\n".join([header, *sections])
    files.write_text(out / "report.md", report)
    print(report)


if __name__ == "__main__":
    main()
