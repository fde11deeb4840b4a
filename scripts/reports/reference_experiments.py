"""The reference report's experiments (its Tables 2-4 and Figures 1, 4-6) on built-in scenes.

    .venv/bin/python scripts/reports/reference_experiments.py --out REPORT_DIR [--scenes plant,blocks,wires]
        [--res 64] [--scale cpu|seed|tiny] [--views 10] [--validate-every 50] [--data-root data]
        [--set group.key=value ...] [--threads N]

What runs and what is written: mi_nerf.studies.experiments.
"""

from __future__ import annotations

import sys
from pathlib import Path


def main() -> None:
    from mi_nerf import cli

    parser = cli.script_parser(__doc__, "config override for every run")
    parser.add_argument("--out", required=True)
    parser.add_argument("--scenes", default="plant,blocks,wires")
    parser.add_argument("--res", type=int, default=64)
    parser.add_argument("--scale", default="cpu", choices=("cpu", "seed", "tiny"))
    parser.add_argument("--views", type=int, default=10, help="val views scored per model")
    parser.add_argument("--validate-every", type=int, default=50)
    parser.add_argument("--data-root", default="data")
    arguments = parser.parse_args()

    cli.use_backend(arguments)
    from mi_nerf.studies import experiments

    report = experiments.run(Path(arguments.out), arguments.scenes.split(","), arguments.res, arguments.scale,
                             arguments.views, arguments.validate_every, Path(arguments.data_root), arguments.set,
                             " ".join(["scripts/reports/reference_experiments.py", *sys.argv[1:]]))
    print(report)


if __name__ == "__main__":
    main()
