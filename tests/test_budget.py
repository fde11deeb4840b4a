"""``mi-nerf train --minutes``: a time budget turned into a step count once, the schedule
stretched to it (mi_nerf.training.budget), recorded, resumed, and bad values refused."""

import json

import numpy as np
import pytest
from support import assert_refused, run_cli, run_cli_process

from mi_nerf import config
from mi_nerf.config import learning_rate_at
from mi_nerf.training import budget, loop, run_folder


def test_stretching_scales_everything_counted_in_steps():
    fast = config.resolve("fast")
    doubled = budget.stretched(fast, 6000)
    assert doubled.optimisation.iterations == 6000 and doubled.optimisation.decay_steps == 6000
    assert doubled.sampling.grid_warmup == 200 and doubled.sampling.grid_update_every == fast.sampling.grid_update_every
    assert (doubled.logging.validate_every, doubled.logging.checkpoint_every) == (1000, 1000)
    assert doubled.logging.log_every == fast.logging.log_every
    for step in (0, 500, 2999):  # step k of the stretched run has the original's rate at k / 2
        assert learning_rate_at(doubled.optimisation, 2 * step) == pytest.approx(
            learning_rate_at(fast.optimisation, step), rel=1e-12)
    assert learning_rate_at(doubled.optimisation, 6000) == pytest.approx(fast.optimisation.learning_rate * 0.1)
    surface = budget.stretched(config.resolve("surface"), 1000).field
    assert (surface.cos_anneal_steps, surface.level_every) == (150, 50)
    reference = config.resolve("seed-single")  # StepLR 0.9 every 1000 of 10000 steps
    shortened = budget.stretched(reference, 2500)
    assert shortened.optimisation.decay_steps == 250
    assert learning_rate_at(shortened.optimisation, 2499) == learning_rate_at(reference.optimisation, 9999)
    tiny = budget.stretched(config.resolve("tiny", None, ["logging.validate_every=0"]), 1)
    assert (tiny.optimisation.iterations, tiny.logging.validate_every, tiny.logging.checkpoint_every) == (1, 0, 1)
    assert budget.steps_within(1.0, 0.5, 10.0) == 100 and budget.steps_within(0.1, 1.0, 60.0) == 1


# The tiny preset with a learning rate that decays tenfold over its run.
DECAYING = ["--preset", "tiny", "--set", "logging.validate_every=0", "--set", "optimisation.schedule=exponential",
            "--set", "optimisation.lr_decay=0.1", "--set", "optimisation.decay_steps=60"]


def test_minutes_fix_the_steps_and_stretch_the_schedule_to_them(sphere_dataset, tmp_path, capsys):
    run = tmp_path / "run"
    assert run_cli(["train", sphere_dataset, "--out", run, *DECAYING, "--minutes", "0.1"]) == 0
    assert "budget: 0.1 min -> " in capsys.readouterr().out
    stored = json.loads((run / run_folder.CONFIG).read_text())
    recorded = budget.from_record(stored["budget"], "config.json")
    steps = recorded.steps
    assert recorded.minutes == 0.1 and steps == budget.steps_within(0.1, recorded.step_seconds,
                                                                      recorded.calibration_seconds)
    assert steps > 1  # a tiny step takes tens of milliseconds
    assert stored["optimisation"]["iterations"] == stored["optimisation"]["decay_steps"] == steps
    records = [record for record in run_folder.read_metrics(run) if "loss" in record]
    assert records[-1]["step"] == steps
    assert records[-1]["lr"] == 5e-3 * 0.1 ** ((steps - 1) / steps)  # the last step's scheduled rate
    assert records[-1]["lr"] == pytest.approx(5e-3 * 0.1, rel=2.4 / steps)  # ... the schedule's final one
    with np.load(run / run_folder.CHECKPOINT) as arrays:
        assert int(arrays["step"]) == steps
    requested = config.resolve("tiny", None, [item for item in DECAYING[2:] if item != "--set"])
    assert run_folder.open_run(run)[0] == budget.stretched(requested, steps)


def test_a_killed_budgeted_run_continues_to_its_recorded_steps(sphere_dataset, tmp_path):
    run = tmp_path / "run"
    command = ["train", sphere_dataset, "--out", run, *DECAYING, "--set", "deterministic=true",
               "--set", "optimisation.iterations=1000", "--set", "logging.checkpoint_every=1",
               "--set", "logging.log_every=1", "--minutes", "0.1"]
    # Killed at its 5th real step (the calibration's 20 throwaway steps come first); the
    # stretched checkpoint interval is one step below 1500 steps.
    killed = run_cli_process(command, MI_NERF_KILL_AT=f"step:{budget.CALIBRATION_STEPS + 5}")
    assert killed.returncode == -9, killed.stderr[-2000:]
    first = json.loads((run / run_folder.CONFIG).read_text())
    steps = first["budget"]["steps"]
    # The same command continues it without timing anything again (the record is unchanged);
    # killed once more, --resume ends it.
    killed = run_cli_process(command, MI_NERF_KILL_AT="step:3")
    assert killed.returncode == -9, killed.stderr[-2000:]
    assert json.loads((run / run_folder.CONFIG).read_text()) == first
    assert run_cli(["train", sphere_dataset, "--out", run, "--resume"]) == 0
    assert json.loads((run / run_folder.CONFIG).read_text()) == first
    resumed = [record for record in run_folder.read_metrics(run) if "loss" in record]
    assert [record["step"] for record in resumed] == list(range(1, steps + 1))
    # ... and equals, bitwise, an uninterrupted run of the recorded steps.
    stored, dataset = run_folder.open_run(run)
    whole, _ = loop.train_in_folder(dataset, tmp_path / "whole", stored, progress=False)
    assert whole.step == steps
    uninterrupted = [record for record in run_folder.read_metrics(tmp_path / "whole") if "loss" in record]
    assert [(r["loss"], r["lr"]) for r in resumed] == [(r["loss"], r["lr"]) for r in uninterrupted]


@pytest.mark.parametrize("value", ["0", "-1", "nan", "inf", "-inf", "soon"])
def test_bad_minutes_are_refused_without_writing(sphere_dataset, tmp_path, capsys, value):
    assert_refused(capsys, ["train", sphere_dataset, "--out", tmp_path / "run", "--preset", "tiny",
                            f"--minutes={value}"], "--minutes: expected a positive number of minutes", tmp_path)


def test_minutes_with_iters_or_resume_are_refused_without_writing(trained_run, sphere_dataset, tmp_path, capsys):
    assert_refused(capsys, ["train", sphere_dataset, "--out", tmp_path / "run", "--preset", "tiny", "--iters", "5",
                            "--minutes", "1"], "--minutes decides the step count; drop --iters", tmp_path)
    assert_refused(capsys, ["train", sphere_dataset, "--out", trained_run, "--resume", "--minutes", "1"],
                   "--resume continues to the recorded step count; drop --minutes", trained_run)
    # A budgeted command into a folder of a run of fixed steps is another run.
    assert_refused(capsys, ["train", sphere_dataset, "--out", trained_run, "--preset", "tiny", "--set",
                            "logging.validate_every=0", "--minutes", "1"], "or time budget", trained_run)


def test_resuming_a_budgeted_run_with_iters_drops_its_budget(sphere_dataset, tmp_path, capsys):
    run = tmp_path / "run"
    assert run_cli(["train", sphere_dataset, "--out", run, *DECAYING, "--minutes", "0.05"]) == 0
    steps = json.loads((run / run_folder.CONFIG).read_text())["budget"]["steps"]
    capsys.readouterr()
    assert run_cli(["train", sphere_dataset, "--out", run, "--resume", "--iters", str(steps + 3)]) == 0
    assert "continues past its time budget" in capsys.readouterr().out
    stored = json.loads((run / run_folder.CONFIG).read_text())
    assert "budget" not in stored and stored["optimisation"]["iterations"] == steps + 3
    assert run_folder.recorded_budget(run) is None
    assert [record["step"] for record in run_folder.read_metrics(run) if "loss" in record][-1] == steps + 3
