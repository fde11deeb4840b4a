"""Speed against error: train several variants on one dataset, side by side, and score them.

    .venv/bin/python scripts/reports/speed_vs_error.py DATA --out REPORT_DIR [--minutes 10] [--variants a,b,...]
        [--eval-views 2] [--eval-at 1,2,4,6,8,10] [--set group.key=value ...] [--threads N] [--plot-only]

Every variant (mi_nerf.studies.sweep.VARIANTS) trains for the same budget of training time on DATA
and is scored at the times of ``--eval-at`` (minutes of training). Written to REPORT_DIR:
``results.json`` (every evaluation point), ``results.md`` (samples per ray evaluated,
minutes to 25 / 28 / 30 dB, final PSNR, SSIM, AbsRel, render seconds per image),
``psnr_vs_time.png`` and the Pareto plots ``error_vs_training_time.png`` and
``error_vs_render_time.png``. ``--plot-only`` rewrites the table and plots from
``results.json``. All variants run in one process, one after another, so their times compare.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path


def main() -> None:
    from mi_nerf import cli

    parser = cli.script_parser(__doc__, "config override for every variant")
    parser.add_argument("data")
    parser.add_argument("--out", required=True)
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--variants", default="classic,classic+grid,fast")
    parser.add_argument("--eval-views", type=int, default=2)
    parser.add_argument("--eval-at", default="1,2,4,6,8,10")
    parser.add_argument("--depth", choices=("expected", "median", "surface"),
                        help="depth estimator scored (default: each run's own, surface for sdf runs, else expected)")
    parser.add_argument("--keep", action="store_true",
                        help="save each trained variant as a run folder REPORT_DIR/runs/<variant>")
    parser.add_argument("--plot-only", action="store_true",
                        help="train nothing: rewrite the table and plots from REPORT_DIR/results.json")
    arguments = parser.parse_args()
    out = Path(arguments.out)
    if arguments.plot_only:
        from mi_nerf.studies import sweep

        stored = json.loads((out / "results.json").read_text())
        print(sweep.write_report(stored["results"], out, stored.get("minutes", arguments.minutes),
                                 stored.get("eval_views", arguments.eval_views), stored.get("eval_at", arguments.eval_at)))
        return

    cli.use_backend(arguments)
    from mi_nerf.data import files
    from mi_nerf.studies import sweep

    names = arguments.variants.split(",")
    unknown = [name for name in names if name not in sweep.VARIANTS]
    if unknown:
        parser.error(f"unknown variants {unknown}; known: {', '.join(sweep.VARIANTS)}")
    out.mkdir(parents=True, exist_ok=True)
    eval_at = [float(value) for value in arguments.eval_at.split(",")]
    results = []
    for name in names:
        results.append(sweep.run_variant(name, arguments.data, arguments.minutes, eval_at, arguments.eval_views,
                                         arguments.set, log=lambda point: print(json.dumps(point), flush=True),
                                         depth=arguments.depth, keep=out / "runs" / name if arguments.keep else None))
        files.write_json(out / "results.json", {"data": str(arguments.data), "minutes": arguments.minutes,
                                                "eval_views": arguments.eval_views, "eval_at": arguments.eval_at,
                                                "results": results})
    print(sweep.write_report(results, out, arguments.minutes, arguments.eval_views, arguments.eval_at))
    if sweep.any_nan(results):
        sys.exit("a variant produced NaN")


if __name__ == "__main__":
    main()
