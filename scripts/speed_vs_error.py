"""Speed against error: train several variants on one dataset, side by side, and score them.

    .venv/bin/python scripts/speed_vs_error.py DATA --out REPORT_DIR [--minutes 10] [--variants a,b,...]
        [--eval-views 2] [--eval-at 1,2,4,6,8,10] [--set key=value ...] [--plot-only]

Every variant trains for the same budget of training time (evaluation excluded) on DATA;
at each time in ``--eval-at`` (minutes of training) it renders the first ``--eval-views``
test views and records test PSNR, depth AbsRel (on the ground-truth hit mask) and the
render time per image. Written to REPORT_DIR: ``results.json`` (every evaluation point),
``results.md`` (the table: samples per ray evaluated, training minutes to reach 25 / 28 /
30 dB, final PSNR, SSIM, AbsRel, render seconds per image), ``psnr_vs_time.png`` and the
Pareto plots ``error_vs_training_time.png`` and ``error_vs_render_time.png``.
``--plot-only`` rewrites the table and plots from an existing ``results.json``.

Variants are named presets with overrides (VARIANTS below); ``--variants`` picks some, and
``--set`` applies to all. Each variant's exponential learning-rate schedule is stretched
over the steps its time budget allows (re-estimated every 50 steps), so a faster variant
does not decay its learning rate early. All variants run in one process, one after another, on the same
machine, so their times compare.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

VARIANTS = {
    "classic": ("cpu", []),
    "classic+grid": ("cpu", ["grid_resolution=64", "grid_warmup=200", "termination_threshold=1e-4"]),
    "classic+grid+sized": ("cpu", ["grid_resolution=64", "grid_warmup=200", "termination_threshold=1e-4",
                                   "size_to_scene=true"]),
    "fast": ("fast", []),
    "fast+sized": ("fast", ["size_to_scene=true"]),
    "classic-single": ("cpu", ["samples_fine=0", "samples_coarse=96"]),
    "classic-no-encoding": ("cpu", ["position_frequencies=0", "direction_frequencies=0"]),
    "classic-narrow": ("cpu", ["width=64", "direction_width=32"]),
    "classic-wide": ("cpu", ["width=256", "direction_width=128"]),
    "classic-deep": ("cpu", ["depth=8", "skip_layer=4"]),
    "classic-few-samples": ("cpu", ["samples_coarse=16", "samples_fine=32"]),
    "classic-many-samples": ("cpu", ["samples_coarse=64", "samples_fine=128"]),
    "fast-large-table": ("fast", ["hash_table_log2=17"]),
}
THRESHOLDS = (25.0, 28.0, 30.0)


def evaluate_views(trainer, split, table, chunk: int) -> dict:
    """Render the kept test views; mean PSNR, SSIM, depth AbsRel and seconds per image."""
    import numpy as np

    from mi_nerf.evaluate import render_view, score_view

    trainer.model.load_parameters(trainer.optimizer)
    scores, seconds = [], []
    for index in range(len(split)):
        start = time.perf_counter()
        image = render_view(trainer.model, table, index, split.intrinsics, chunk)
        seconds.append(time.perf_counter() - start)
        scores.append(score_view(image, split, table, index))
    return {"psnr": float(np.mean([s["psnr"] for s in scores])), "ssim": float(np.mean([s["ssim"] for s in scores])),
            "abs_rel": float(np.nanmean([s["abs_rel"] for s in scores])),
            "render_seconds": float(np.median(seconds))}


def fit_schedule(trainer, remaining_seconds: float, recent_durations: list[float]) -> None:
    """Stretch the learning-rate schedule over the steps the remaining time allows.

    A preset's schedule is written for its own step count; under a time budget a faster
    variant takes more steps and would otherwise decay its learning rate too early. The
    expected total is the steps so far plus the remaining time over the median recent step
    time; 'step_size' (exponential) or 'iterations' scale with it.
    """
    import dataclasses
    import statistics

    expected = trainer.step + int(remaining_seconds / statistics.median(recent_durations))
    changes = {"step_size": max(expected, 1)} if trainer.config.schedule == "exponential" else {}
    trainer.config = dataclasses.replace(trainer.config, **changes)


def run_variant(name: str, preset: str, overrides: list[str], arguments, out: Path) -> dict:
    """Train one variant for the time budget, evaluating at the requested times."""
    import drjit as dr

    from mi_nerf import config as configuration
    from mi_nerf import data, train
    from mi_nerf.rays import RayTable

    config = configuration.resolve(preset, None, overrides + arguments.set + ["iterations=1000000", "validate_every=0",
                                                                                "checkpoint_every=1000000"])
    trainer = train.Trainer(arguments.data, out / "runs" / name, config, progress=False)
    split = data.first_views(data.load_split(arguments.data, "test"), arguments.eval_views)
    table = RayTable(split)
    budget = 60.0 * arguments.minutes
    eval_at = sorted(60.0 * float(value) for value in arguments.eval_at.split(","))
    trained, points, samples, durations = 0.0, [], [], []
    while eval_at:
        start = time.perf_counter()
        loss, _ = trainer.train_step()
        dr.eval(loss)
        dr.sync_thread()
        durations.append(time.perf_counter() - start)
        trained += durations[-1]
        samples.append(trainer.samples_per_ray)
        if trainer.step % 50 == 0:
            fit_schedule(trainer, budget - trained, durations[-50:])
        if trained >= eval_at[0] or trained >= budget:
            eval_at.pop(0)
            point = {"variant": name, "step": trainer.step, "train_seconds": trained,
                     "samples_per_ray": sum(samples[-50:]) / len(samples[-50:]), **evaluate_views(trainer, split, table,
                                                                                             config.chunk)}
            points.append(point)
            print(json.dumps(point), flush=True)
            if trained >= budget:
                break
    return {"variant": name, "preset": preset, "overrides": overrides, "points": points}


def time_to(points: list[dict], threshold: float) -> float | None:
    """Training minutes at the first evaluation whose PSNR reached ``threshold``."""
    for point in points:
        if point["psnr"] >= threshold:
            return point["train_seconds"] / 60.0
    return None


def markdown_table(results: list[dict], arguments) -> str:
    """The summary table of all variants."""
    header = ("| variant | samples per ray evaluated | " + " | ".join(f"min to {t:g} dB" for t in THRESHOLDS)
              + " | steps | test PSNR | SSIM | depth AbsRel | render s / image |")
    lines = [header, "|" + "---|" * (header.count("|") - 1)]
    for result in results:
        last = result["points"][-1]
        reached = [time_to(result["points"], t) for t in THRESHOLDS]
        lines.append(f"| {result['variant']} | {last['samples_per_ray']:.1f} | "
                     + " | ".join("-" if value is None else f"{value:.1f}" for value in reached)
                     + f" | {last['step']} | {last['psnr']:.2f} | {last['ssim']:.3f} | {100 * last['abs_rel']:.2f}% |"
                     f" {last['render_seconds']:.2f} |")
    lines.append("")
    lines.append(f"Training budget {arguments.minutes:g} min per variant (evaluation excluded); test metrics on the "
                 f"first {arguments.eval_views} test views; minutes-to-PSNR at the evaluation times "
                 f"{arguments.eval_at} min, so they are upper bounds.")
    return "\n".join(lines)


def pareto_front(points: list[tuple[float, float]], lower_is_better: bool) -> list[tuple[float, float]]:
    """The (cost, error) points that no other point beats on both: sorted by cost, each
    strictly better in error than every cheaper one."""
    sign = 1.0 if lower_is_better else -1.0
    front, best = [], math.inf
    for cost, value in sorted(points, key=lambda point: (point[0], sign * point[1])):  # the best of equal costs first
        if sign * value < best:
            front.append((cost, value))
            best = sign * value
    return front


def plot(results: list[dict], out: Path) -> None:
    """PSNR against training time, and the Pareto plots of PSNR and depth error against
    training time (every evaluation point of every variant, connected per variant) and
    against render time (each variant's final model); the dashed black line is the front."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figure, axis = plt.subplots(figsize=(6, 4))
    for result in results:
        axis.plot([p["train_seconds"] / 60 for p in result["points"]], [p["psnr"] for p in result["points"]],
                  marker="o", label=result["variant"])
    axis.set_xlabel("training time (min)")
    axis.set_ylabel("test PSNR (dB)")
    axis.grid(alpha=0.3)
    axis.legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(out / "psnr_vs_time.png", dpi=110)
    plt.close(figure)
    for key, divisor, label, name in (("train_seconds", 60, "training time (min)", "error_vs_training_time.png"),
                                      ("render_seconds", 1, "render time per image (s)", "error_vs_render_time.png")):
        figure, axes = plt.subplots(1, 2, figsize=(10, 4))
        for axis, metric, scale, lower in ((axes[0], "psnr", 1, False), (axes[1], "abs_rel", 100, True)):
            everything = []
            for result in results:
                points = result["points"] if key == "train_seconds" else result["points"][-1:]
                xs = [p[key] / divisor for p in points]
                ys = [scale * p[metric] for p in points]
                axis.plot(xs, ys, marker="o", markersize=4, label=result["variant"])
                everything += zip(xs, ys)
            front = pareto_front(everything, lower)
            axis.step([x for x, _ in front], [y for _, y in front], where="post", color="black", linestyle="--",
                      linewidth=1, label="Pareto front")
            axis.set_xlabel(label)
            axis.grid(alpha=0.3)
            if key == "render_seconds":
                axis.set_xscale("log")
        axes[0].set_ylabel("test PSNR (dB, higher is better)")
        axes[1].set_ylabel("depth AbsRel (%, lower is better)")
        axes[1].legend(fontsize=7)
        figure.tight_layout()
        figure.savefig(out / name, dpi=110)
        plt.close(figure)


def write_report(results: list[dict], arguments) -> None:
    """results.md (the table) and the plots in the report folder."""
    from mi_nerf import files

    table = markdown_table(results, arguments)
    files.write_text(Path(arguments.out) / "results.md", table + "\n")
    plot(results, Path(arguments.out))
    print(table)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data")
    parser.add_argument("--out", required=True)
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--variants", default="classic,classic+grid,fast")
    parser.add_argument("--eval-views", type=int, default=2)
    parser.add_argument("--eval-at", default="1,2,4,6,8,10")
    parser.add_argument("--set", action="append", default=[])
    parser.add_argument("--backend", default="llvm", choices=("llvm", "cuda"))
    parser.add_argument("--plot-only", action="store_true",
                        help="train nothing: rewrite the table and plots from REPORT_DIR/results.json")
    arguments = parser.parse_args()
    if arguments.plot_only:
        stored = json.loads((Path(arguments.out) / "results.json").read_text())
        for key in ("minutes", "eval_views", "eval_at"):  # what the stored run used, where it says
            setattr(arguments, key, stored.get(key, getattr(arguments, key)))
        return write_report(stored["results"], arguments)

    from mi_nerf import backend, files

    backend.use(arguments.backend)
    out = Path(arguments.out)
    out.mkdir(parents=True, exist_ok=True)
    names = arguments.variants.split(",")
    unknown = [name for name in names if name not in VARIANTS]
    if unknown:
        parser.error(f"unknown variants {unknown}; known: {', '.join(VARIANTS)}")
    results = []
    for name in names:
        preset, overrides = VARIANTS[name]
        results.append(run_variant(name, preset, overrides, arguments, out))
        files.write_json(out / "results.json", {"data": str(arguments.data), "minutes": arguments.minutes,
                                                "eval_views": arguments.eval_views, "eval_at": arguments.eval_at,
                                                "results": results})
    write_report(results, arguments)
    if any(math.isnan(r["points"][-1]["psnr"]) for r in results):
        raise SystemExit("a variant produced NaN")


if __name__ == "__main__":
    main()
