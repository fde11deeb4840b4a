"""What several test modules share: running the CLI and the scripts, refusal checks, and short training options.

Datasets and a tiny trained run are fixtures in conftest.py."""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from pathlib import Path

REPOSITORY = Path(__file__).resolve().parents[1]
SCRIPTS = REPOSITORY / "scripts"

NO_VALIDATION = ["--set", "logging.validate_every=0"]
# `train` options: the tiny preset, no validation renders (add "--iters N").
TINY_TRAIN = ["--preset", "tiny", *NO_VALIDATION]
# Overrides for the report scripts, which take their presets themselves: six steps, no validation.
SIX_STEPS = ["--set", "optimisation.iterations=6", *NO_VALIDATION]
# `train` options: the surface preset shrunk to a seconds-long sdf run (add "--iters N").
TINY_SURFACE = ["--preset", "surface", *NO_VALIDATION, "--set", "logging.log_every=3",
                "--set", "logging.checkpoint_every=6", "--set", "field.levels=4", "--set", "field.table_size_log2=10",
                "--set", "field.finest_resolution=32", "--set", "field.hidden_width=32", "--set", "field.colour_width=16",
                "--set", "sampling.rays_per_step=64", "--set", "sampling.samples_coarse=16",
                "--set", "sampling.termination_threshold=0", "--set", "field.cos_anneal_steps=6", "--set", "optimisation.learning_rate=2e-2"]


def run_cli(arguments) -> int:
    """``mi-nerf`` in this process: its exit status; argparse's own refusals exit through SystemExit(2)."""
    from mi_nerf import cli

    try:
        return cli.main([str(argument) for argument in arguments])
    except SystemExit as exit_info:
        return exit_info.code


def run_cli_captured(arguments, capsys) -> tuple[int, str, str]:
    """(exit status, stdout, stderr) of ``mi-nerf`` in this process."""
    status = run_cli(arguments)
    captured = capsys.readouterr()
    return status, captured.out, captured.err


def run_cli_process(arguments, timeout: float = 120, **environment) -> subprocess.CompletedProcess:
    """``python -m mi_nerf.cli`` in a fresh process (which imports Dr.Jit itself), with
    ``environment`` added to this one's."""
    return subprocess.run([sys.executable, "-m", "mi_nerf.cli", *map(str, arguments)], capture_output=True,
                          text=True, env={**os.environ, **environment}, timeout=timeout)


def run_script(relative_path: str, *arguments, timeout: float = 600, **environment) -> subprocess.CompletedProcess:
    """Run ``scripts/<relative_path>`` in a fresh process, with ``environment`` added to this
    one's; it must exit with status 0."""
    script = SCRIPTS / relative_path
    assert script.is_file(), script
    completed = subprocess.run([sys.executable, str(script), *map(str, arguments)], capture_output=True, text=True,
                               timeout=timeout, env={**os.environ, **environment})
    assert completed.returncode == 0, completed.stderr[-2000:]
    return completed


def load_script(name):
    """The module of ``scripts/<name>``, loaded without running its main()."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(name.replace("/", "_")[:-3], SCRIPTS / name)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def snapshot(*roots):
    """Path -> (sha256, mtime_ns) of every file and None of every folder under ``roots``."""
    state = {}
    for root in roots:
        for path in sorted(Path(root).rglob("*")):
            if path.is_dir():
                state[str(path)] = None
            else:
                state[str(path)] = (hashlib.sha256(path.read_bytes()).hexdigest(), path.stat().st_mtime_ns)
    return state


def without_progress_bars(stderr: str) -> str:
    """``stderr`` without tqdm's progress-bar lines (it redraws them after carriage returns)."""
    return "".join(f"{line}\n" for line in stderr.split("\n") if line and "\r" not in line)


def assert_refused(capsys, arguments, message, *watched):
    """Exit status 2, one stderr line ``error: ...message...`` (besides progress bars), nothing
    under ``watched`` changed."""
    before = snapshot(*watched)
    status = run_cli(arguments)
    error = without_progress_bars(capsys.readouterr().err)
    assert status == 2, error
    assert error.startswith("error: ") and error.count("\n") == 1, error
    assert message in error, error
    assert "Traceback" not in error
    assert snapshot(*watched) == before, "nothing may be written or overwritten"
    return error


def kernels_compiled(function):
    """(function's result, the Dr.Jit kernels it compiled): the JIT kernels that
    ``function()`` launched and missed the kernel cache, from ``drjit.kernel_history()``.
    Evaluate the inputs first, so that only ``function``'s own kernels are counted."""
    import drjit as dr

    dr.sync_thread()
    dr.set_flag(dr.JitFlag.KernelHistory, True)
    try:
        dr.kernel_history_clear()
        result = function()
        dr.eval(result)
        history = [kernel for kernel in dr.kernel_history() if kernel["type"] == dr.KernelType.JIT]
    finally:
        dr.set_flag(dr.JitFlag.KernelHistory, False)
    assert history, "the function launched no kernel: nothing was checked"
    return result, [kernel for kernel in history if not kernel["cache_hit"]]
