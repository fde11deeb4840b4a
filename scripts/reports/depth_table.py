"""The depth table: built-in scenes, presets, PSNR against depth accuracy and opacity.

    .venv/bin/python scripts/reports/depth_table.py --out REPORT_DIR [--scenes sphere,blocks,...] [--presets fast,cpu]
        [--res 100] [--views 100,2,8] [--spp 64] [--data-root data] [--set group.key=value ...]
        [--existing RUNS_DIR] [--threads N]

Trains every (scene, preset) in REPORT_DIR/<scene>-<preset> (resumed or skipped when done),
scores all test views with each depth estimator the run offers, and writes REPORT_DIR/table.md
(a table of each run's default estimator, surface for sdf runs and expected otherwise, then one
per estimator) and table.json. ``--existing`` scores run folders trained
elsewhere (RUNS_DIR/<scene>-<preset>, e.g. by an earlier mi_nerf) instead of training.
What is in a row: mi_nerf.studies.depth_report.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def main() -> None:
    from mi_nerf import cli

    parser = cli.script_parser(__doc__, "config override for every run")
    parser.add_argument("--out", required=True)
    parser.add_argument("--scenes", default="sphere,blocks,plant,glossy,glass,wires,checker")
    parser.add_argument("--presets", default="fast,cpu")
    parser.add_argument("--res", type=int, default=100)
    parser.add_argument("--views", default="100,2,8")
    parser.add_argument("--spp", type=int, default=64)
    parser.add_argument("--data-root", default="data")
    parser.add_argument("--existing", help="score the run folders in this folder instead of training")
    arguments = parser.parse_args()

    cli.use_backend(arguments)
    from mi_nerf.data import files
    from mi_nerf.studies import depth_report

    out = Path(arguments.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = depth_report.run(arguments.scenes.split(","), arguments.presets.split(","), out, Path(arguments.data_root),
                            arguments.res, [int(value) for value in arguments.views.split(",")], arguments.spp,
                            arguments.set, Path(arguments.existing) if arguments.existing else None,
                            log=lambda entry: print(json.dumps(entry), flush=True))
    command = " ".join(["scripts/reports/depth_table.py", *sys.argv[1:]])
    tables = "\n\n".join(f"{depth} depth:\n\n{depth_report.markdown(rows, depth)}"
                           for depth in ("default", "expected", "median", "surface"))
    files.write_text(out / "table.md", f"Command: `{command}`\n\n{tables}\n")
    files.write_json(out / "table.json", {"command": command, "rows": rows})
    print(tables)


if __name__ == "__main__":
    main()
