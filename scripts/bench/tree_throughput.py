"""Training throughput of two source trees (e.g. an older commit's `git worktree` and this one), alternated.

    .venv/bin/python scripts/bench/tree_throughput.py DATA --tree OLD --tree NEW [--iters 600] [--rounds 2]
        [--preset fast] [--set group.key=value ...]

Each round trains the same command, ``mi-nerf train DATA --preset P --iters N`` with a metrics
record every step, once with each tree's ``mi_nerf`` (imported through PYTHONPATH, in this
interpreter, so both trees share its dependencies), in turn and in the order given, so a
machine whose speed drifts slows both alike. From the runs' ``metrics.jsonl`` (cumulative
trained seconds and the field's evaluated samples per step) it prints, per tree and round:

    samples/s after the warm-up = sum of samples over steps W+1..N / (seconds at N - seconds at W),

W being the preset's ``sampling.grid_warmup``, the same over all steps, and the steps' median
time after the warm-up. The last line is one JSON object with the medians over the rounds.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

TRAIN = "import sys; from mi_nerf.cli import main; sys.exit(main())"


def train(tree: Path, data: str, out: Path, iters: int, preset: str, overrides: list[str]) -> list[dict]:
    """The per-step metrics records of one training with ``tree``'s mi_nerf."""
    settings = [item for setting in ["logging.log_every=1", "logging.validate_every=0",
                                     f"logging.checkpoint_every={iters}", *overrides] for item in ("--set", setting)]
    command = [sys.executable, "-c", TRAIN, "train", os.path.abspath(data), "--out", str(out), "--preset", preset,
               "--iters", str(iters), *settings]
    environment = dict(os.environ, PYTHONPATH=str(tree.resolve()))
    finished = subprocess.run(command, cwd=out.parent, env=environment, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True)
    if finished.returncode:
        sys.exit(f"tree_throughput: training with {tree} failed:\n{finished.stderr[-2000:]}")
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    return [record for record in records if "samples" in record]


def throughput(records: list[dict], warmup: int) -> dict:
    """Samples per second after the warm-up and over all steps, and the median step after it (ms)."""
    seconds = {record["step"]: record["seconds"] for record in records}
    after = [record for record in records if record["step"] > warmup]
    steps = [seconds[record["step"]] - seconds[record["step"] - 1] for record in after]
    last = records[-1]["step"]
    return {"steps": last,
            "samples_per_second_after_warmup": sum(record["samples"] for record in after)
            / (seconds[last] - seconds[warmup]),
            "samples_per_second": sum(record["samples"] for record in records) / seconds[last],
            "median_step_ms_after_warmup": 1000 * statistics.median(steps),
            "seconds": seconds[last], "warmup_seconds": seconds[warmup]}


def main() -> None:
    from mi_nerf import cli, config

    parser = cli.script_parser(__doc__, "config override for every tree")
    parser.add_argument("data")
    parser.add_argument("--tree", action="append", required=True, type=Path,
                        help="a source tree holding mi_nerf/ (give two or more)")
    parser.add_argument("--iters", type=int, default=600)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--preset", default="fast")
    arguments = parser.parse_args()
    for tree in arguments.tree:
        if not (tree / "mi_nerf" / "cli.py").is_file():
            sys.exit(f"tree_throughput: {tree} holds no mi_nerf/cli.py; give a source tree (a git worktree)")
    warmup = config.resolve(arguments.preset, None, arguments.set).sampling.grid_warmup
    if not 0 < warmup < arguments.iters - 1:
        sys.exit(f"tree_throughput: --iters {arguments.iters} must exceed the grid warm-up ({warmup} steps) by 2")
    results: dict[str, list[dict]] = {str(tree): [] for tree in arguments.tree}
    with tempfile.TemporaryDirectory() as folder:
        for round_index in range(arguments.rounds):
            for index, tree in enumerate(arguments.tree):
                out = Path(folder) / f"run-{round_index}-{index}"
                measured = throughput(train(tree, arguments.data, out, arguments.iters, arguments.preset,
                                            arguments.set), warmup)
                results[str(tree)].append(measured)
                print(f"round {round_index + 1} {tree}: {measured['samples_per_second_after_warmup']:,.0f} samples/s "
                      f"after the warm-up ({measured['median_step_ms_after_warmup']:.1f} ms a step), "
                      f"{measured['samples_per_second']:,.0f} over all {measured['steps']} steps "
                      f"({measured['seconds']:.1f} s, warm-up {measured['warmup_seconds']:.1f} s)", flush=True)
    summary = {tree: {key: statistics.median(run[key] for run in runs) for key in runs[0]}
               for tree, runs in results.items()}
    print(json.dumps({"data": arguments.data, "preset": arguments.preset, "overrides": arguments.set,
                      "iters": arguments.iters, "rounds": arguments.rounds, "warmup_steps": warmup,
                      "median": summary, "runs": results}))


if __name__ == "__main__":
    main()
