"""The depth table: built-in scenes trained with presets, scored on their test views with
both depth estimators (``scripts/reports/depth_table.py`` is the command line).

For every scene a dataset ``DATA_ROOT/<scene><res>`` is generated when missing (``views``
train/val/test, ``spp`` samples per pixel); every (scene, preset) trains in
``OUT/<label>/<scene>-<preset>`` (resumed or skipped when finished) and is scored on all its
test views with each depth estimator it offers (``test-expected/``, ``test-median/``, and
``test-surface/`` for an sdf run). A row holds PSNR, SSIM, depth AbsRel, delta < 1.01,
opacity in and outside the ground-truth mask, per estimator, its default estimator (surface
for an sdf run, else expected), and the training seconds and steps the run logged. Runs trained elsewhere (an earlier version
of mi_nerf: old run folders load) are scored the same way with ``existing``.
"""

from __future__ import annotations

from pathlib import Path

from mi_nerf.training import loop, run_folder
from mi_nerf.data import generate
from mi_nerf.studies.run_scores import run_estimators, score_run, trained_steps
from mi_nerf import config as configuration

COLUMNS = (("PSNR", "psnr", "{:.2f}"), ("SSIM", "ssim", "{:.3f}"), ("AbsRel", "abs_rel", "{:.2%}"),
           ("δ<1.01", "delta_1.01", "{:.1%}"), ("AbsRel inside", "abs_rel_interior", "{:.2%}"),
           ("δ<1.01 inside", "delta_1.01_interior", "{:.1%}"), ("A in mask", "opacity_in_mask", "{:.3f}"),
           ("A outside", "opacity_outside", "{:.3f}"))
"""The columns (label, metrics.json key, format); 'inside' is the mask 2 pixels in from its
edge (mi_nerf.evaluation.metrics), '-' for scores written before it existed."""


def row(scene: str, preset: str, run: Path, dataset: Path) -> dict:
    """One table row: each estimator's metrics, the default one, the training seconds and steps."""
    estimators = run_estimators(run)
    return {"scene": scene, "preset": preset, "run": str(run), "seconds": run_folder.training_seconds(run),
            "steps": trained_steps(run), "default": estimators[0],
            **{depth: score_run(run, dataset, "test", run / f"test-{depth}", depth=depth)["mean"]
               for depth in estimators}}


def train_run(dataset: Path, run: Path, preset: str, overrides: list[str]) -> None:
    """Train (or finish) ``run`` with ``preset`` and ``overrides``."""
    finished = (run / run_folder.CHECKPOINT).exists()
    if finished:
        stored, _ = run_folder.open_run(run)
        records = run_folder.read_metrics(run)
        if records and records[-1].get("step") == stored.optimisation.iterations:
            return
    config = configuration.resolve(preset, None, overrides)
    loop.train_in_folder(dataset, run, config, resume_run=finished, progress=False)


def markdown(rows: list[dict], depth: str = "default") -> str:
    """The table of ``rows`` with the metrics of estimator ``depth``, or with 'default' each
    row's own default estimator (named in a column); rows without that estimator are left out."""
    header = ("| scene | preset | " + ("depth | " if depth == "default" else "")
              + " | ".join(label for label, _, _ in COLUMNS) + " | training s | steps |")
    lines = [header, "|" + "---|" * (header.count("|") - 1)]
    for entry in rows:
        estimator = entry["default"] if depth == "default" else depth
        if estimator not in entry:
            continue
        metrics = entry[estimator]
        cells = [template.format(metrics[key]) if metrics.get(key) is not None else "-" for _, key, template in COLUMNS]
        seconds = "-" if entry["seconds"] is None else f"{entry['seconds']:.0f}"
        named = f"{estimator} | " if depth == "default" else ""
        lines.append(f"| {entry['scene']} | {entry['preset']} | {named}" + " | ".join(cells)
                     + f" | {seconds} | {entry.get('steps') or '-'} |")
    return "\n".join(lines)


def run(scenes: list[str], presets: list[str], out: Path, data_root: Path, resolution: int, views, spp: int,
        overrides: list[str] = (), existing: Path | None = None, log=print) -> list[dict]:
    """Train (unless ``existing``) and score every (scene, preset); returns the rows in order."""
    rows = []
    for preset in presets:
        for scene in scenes:
            dataset = generate.ensure(scene, resolution, data_root, views, spp)
            folder = (existing if existing is not None else out) / f"{scene}-{preset}"
            if existing is None:
                train_run(dataset, folder, preset, list(overrides))
            rows.append(row(scene, preset, folder, dataset))
            log(rows[-1])
    return rows
