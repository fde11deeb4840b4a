"""The geometry table: meshes of trained fields scored against the scenes' exact surfaces.

    .venv/bin/python scripts/reports/geometry_table.py --out REPORT_DIR [--scenes blocks,plant,wires,sphere]
        [--presets fast,surface] [--res 200] [--views 100,100,200] [--spp 64] [--resolution 256]
        [--surface-points N] [--eval-views 20] [--data-root data] [--set group.key=value ...] [--threads N]

Trains each (scene, preset) (REPORT_DIR/<scene>-<preset>, resumed or skipped when done),
extracts a mesh at --resolution^3 (the automatic threshold, or an sdf run's zero level set),
scores it with mesh-eval and the first --eval-views test views with the run's default depth,
and writes REPORT_DIR/table.md and table.json. What is in a row: mi_nerf.studies.geometry_report.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def main() -> None:
    from mi_nerf import cli

    parser = cli.script_parser(__doc__, "config override for every run")
    parser.add_argument("--out", required=True)
    parser.add_argument("--scenes", default="blocks,plant,wires,sphere")
    parser.add_argument("--presets", default="fast,surface")
    parser.add_argument("--res", type=int, default=200, help="image size of the generated datasets")
    parser.add_argument("--views", default="100,100,200")
    parser.add_argument("--spp", type=int, default=64)
    parser.add_argument("--resolution", type=int, default=256, help="lattice points per axis of the mesh")
    parser.add_argument("--surface-points", type=int, default=1_000_000,
                        help="ground-truth surface points of the datasets it generates")
    parser.add_argument("--eval-views", type=int, default=20, help="test views scored for the image and depth columns")
    parser.add_argument("--data-root", default="data")
    arguments = parser.parse_args()

    cli.use_backend(arguments)
    from mi_nerf.data import files
    from mi_nerf.studies import geometry_report

    out = Path(arguments.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = geometry_report.run(arguments.scenes.split(","), arguments.presets.split(","), out,
                               Path(arguments.data_root), arguments.resolution, arguments.res,
                               [int(v) for v in arguments.views.split(",")], arguments.spp, arguments.set,
                               arguments.surface_points, arguments.eval_views,
                               log=lambda entry: print(json.dumps(entry), flush=True))
    command = " ".join(["scripts/reports/geometry_table.py", *sys.argv[1:]])
    table = geometry_report.markdown(rows)
    files.write_text(out / "table.md", f"Command: `{command}`\n\n{table}\n")
    files.write_json(out / "table.json", {"command": command, "rows": rows})
    print(table)


if __name__ == "__main__":
    main()
