"""The reference's staged pipeline on one dataset, with a table of every stage's val scores.

    .venv/bin/python scripts/pipeline.py DATA --out DIR [--scale cpu|seed] [--set key=value ...] [--views N]

Stages (mi_nerf.pipeline): SingleNeRF with foreground-weighted sampling, without it, copied
into a DoubleNeRF, fine-tuned. Each keeps its run folder, checkpoint and val metrics in
DIR/<stage>; rerunning skips finished stages. Writes DIR/pipeline.md and DIR/pipeline.json.
"""

from __future__ import annotations

import argparse
import json


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data")
    parser.add_argument("--out", required=True)
    parser.add_argument("--scale", default="cpu", choices=("cpu", "seed"))
    parser.add_argument("--set", action="append", default=[], help="config override for every stage")
    parser.add_argument("--views", type=int, help="score only the first N val views")
    parser.add_argument("--backend", default="llvm", choices=("llvm", "cuda"))
    arguments = parser.parse_args()

    from mi_nerf import backend

    backend.use(arguments.backend)
    from pathlib import Path

    from mi_nerf import files, pipeline

    summaries = pipeline.run(arguments.data, arguments.out, arguments.scale, arguments.set, arguments.views)
    lines = ["| stage | val PSNR | SSIM | depth AbsRel | delta < 1.01 |", "|---|---|---|---|---|"]
    for summary in summaries:
        lines.append(f"| {summary['description']} | {summary['psnr']:.2f} | {summary['ssim']:.3f} | "
                     f"{100 * summary.get('abs_rel', float('nan')):.2f}% | "
                     f"{100 * summary.get('delta_1.01', float('nan')):.1f}% |")
    table = "\n".join(lines)
    files.write_text(Path(arguments.out) / "pipeline.md", table + "\n")
    files.write_json(Path(arguments.out) / "pipeline.json", summaries)
    print(table)
    print(json.dumps(summaries[-1]))


if __name__ == "__main__":
    main()
