"""The reference's staged pipeline on one dataset, with a table of every stage's val scores.

    .venv/bin/python scripts/reports/staged_training.py DATA --out DIR [--scale cpu|seed|tiny] [--ablations]
        [--set group.key=value ...] [--views N]

Stages (mi_nerf.studies.reference_pipeline): SingleNeRF with foreground-weighted sampling, without it, copied
into a DoubleNeRF, fine-tuned; ``--ablations`` adds the no-encoding SingleNeRF and the
DoubleNeRF from scratch. Each keeps its run folder, checkpoint and val metrics in
DIR/<stage>; rerunning skips finished stages. Writes DIR/pipeline.md and DIR/pipeline.json.
"""

from __future__ import annotations


def main() -> None:
    from mi_nerf import cli

    parser = cli.script_parser(__doc__, "config override for every stage")
    parser.add_argument("data")
    parser.add_argument("--out", required=True)
    parser.add_argument("--scale", default="cpu", choices=("cpu", "seed", "tiny"))
    parser.add_argument("--ablations", action="store_true", help="also train the two ablations")
    parser.add_argument("--views", type=int, help="score only the first N val views")
    arguments = parser.parse_args()

    cli.use_backend(arguments)
    from pathlib import Path

    from mi_nerf.data import files
    from mi_nerf.studies import reference_pipeline

    stages = reference_pipeline.run(arguments.data, arguments.out, arguments.scale, arguments.set, arguments.views)
    ablations = (reference_pipeline.run_ablations(arguments.data, arguments.out, arguments.scale, arguments.set, arguments.views)
                 if arguments.ablations else [])
    table = reference_pipeline.markdown_table(stages, ablations)
    files.write_text(Path(arguments.out) / "pipeline.md", table + "\n")
    files.write_json(Path(arguments.out) / "pipeline.json", {"stages": stages, "ablations": ablations})
    print(table)


if __name__ == "__main__":
    main()
