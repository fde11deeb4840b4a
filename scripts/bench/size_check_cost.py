"""What the up-front size checks cost: the median time of ``train``'s and ``render``'s checks
against the median time of a whole short training, in one process.

    .venv/bin/python scripts/bench/size_check_cost.py DATA [--iters 20] [--repeats 3]
        [--checks 200] [--threads N]

DATA is a dataset folder (e.g. ``mi-nerf generate sphere --res 16 --views 4,1,2 --spp 4``);
the training is the ``tiny`` preset without validation. Prints one line: both checks in ms,
the training in s, and the train check as a percentage of it.
"""

from __future__ import annotations

import contextlib
import io
import statistics
import tempfile
import time


def median_seconds(function, repeats: int) -> float:
    """The median wall time of ``repeats`` calls of ``function()``, in seconds."""
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        function()
        times.append(time.perf_counter() - started)
    return statistics.median(times)


def main() -> None:
    import argparse

    from mi_nerf import cli

    parser = cli.script_parser(__doc__)
    parser.add_argument("data")
    parser.add_argument("--iters", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--checks", type=int, default=200)
    arguments = parser.parse_args()
    cli.use_backend(arguments)
    from mi_nerf import config as configuration

    config = configuration.resolve("tiny", None, ["logging.validate_every=0", *arguments.set])
    render_arguments = argparse.Namespace(split="test", chunk=None)
    train_check = median_seconds(lambda: cli._check_training_sizes(arguments.data, config, 1), arguments.checks)
    render_check = median_seconds(lambda: cli._check_rendering_sizes(render_arguments, config, arguments.data, 1,
                                                                     config.chunk), arguments.checks)

    def train() -> None:
        out = tempfile.mkdtemp() + "/run"
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            assert cli.main(["train", arguments.data, "--out", out, "--preset", "tiny", "--iters", str(arguments.iters),
                             "--set", "logging.validate_every=0"]) == 0

    training = median_seconds(train, arguments.repeats)
    print(f"train check {train_check * 1e3:.3f} ms, render check {render_check * 1e3:.3f} ms (medians of "
          f"{arguments.checks}); {arguments.iters}-step tiny training {training:.2f} s (median of {arguments.repeats}): "
          f"the train check is {100 * train_check / training:.3f}% of it")


if __name__ == "__main__":
    main()
