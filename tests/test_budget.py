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
    # The grid's warm-up is over before a budget fixes its count: it stays in steps.
    assert doubled.sampling == fast.sampling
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


def test_decisions_fix_the_count_from_the_remaining_time_and_the_schedule_continues_at_it():
    # 1 minute, 12 s trained by step 40 at 0.1 s a step: 480 more steps.
    first = budget.Budget(1.0, planned=200).with_decision(40, 12.0, 0.1)
    assert first.decisions == (budget.Decision(40, 520, 0.1, 12.0),) and first.steps == 520
    assert budget.Budget(1.0, planned=200).with_decision(40, 61.0, 0.1).steps == 40  # spent: it ends at once
    assert budget.Budget(1.0).next_decision() == 0 and first.next_decision() == 40 + 480 // 2
    # v(k) = k before D; then linear from v(D) = 40 at D to I = 200 at N (hand values).
    assert [first.planned_step(k) for k in (10, 40, 280, 520)] == pytest.approx([10, 40, 120, 200])
    assert first.schedule_step(280) == pytest.approx(120 * 520 / 200)
    # Halfway, 40 s trained at 0.05 s a step: 400 more; the pace goes on from v(280) = 120.
    second = first.with_decision(280, 40.0, 0.05)
    assert second.steps == 680 and second.in_force(279) == first.decisions[0]
    assert [second.planned_step(k) for k in (40, 279, 280, 480, 680)] == pytest.approx(
        [40, 40 + 239 * 160 / 480, 120, 160, 200])
    assert second.schedule_step(480) == pytest.approx(160 * 680 / 200)
    # On the stretched schedules the rate is the planned one at v: continuous at each decision.
    planned = config.resolve("fast", None, ["optimisation.iterations=200", "optimisation.decay_steps=200"])
    for budgeted, step in ((first, 40), (first, 279), (second, 280), (second, 680)):
        stretched = budget.stretched(planned, budgeted.in_force(step).steps).optimisation
        assert learning_rate_at(stretched, budgeted.schedule_step(step)) == pytest.approx(
            learning_rate_at(planned.optimisation, budgeted.planned_step(step)), rel=1e-12)
    third = second.with_decision(480, 50.0, 0.05)
    assert third.next_decision() is None  # DECISIONS made
    assert budget.Budget(1.0, planned=200).with_decision(40, 59.0, 0.05).next_decision() is None  # 20 steps left
    # A planned run shorter than D: the rest of the run at its final rate's step.
    short = budget.Budget(1.0, planned=30).with_decision(40, 12.0, 0.1)
    assert short.schedule_step(40) == short.schedule_step(300) == short.steps
    # A record of a count fixed before training (older runs) is the plain stretched run.
    old = budget.from_record({"minutes": 1.0, "steps": 300, "step_seconds": 0.2, "calibration_seconds": 3.0}, "c")
    assert old.decided and [old.schedule_step(k) for k in (0, 7, 300)] == [0.0, 7.0, 300.0]
    for recorded in (second, budget.Budget(2.0)):
        assert budget.from_record(json.loads(json.dumps(budget.as_record(recorded))), "c") == recorded
    # Timing starts after the grid's first refresh and a restart, each with its compiling steps.
    assert budget.first_timed_step(112, 0) == 118 and budget.first_timed_step(0, 30) == 36
    refreshes = [config.resolve("fast", None, [f"sampling.grid_warmup={warmup}",
                                               "sampling.grid_update_every=16"]).sampling for warmup in (100, 0, 32)]
    assert [loop.first_refresh(sampling) for sampling in refreshes] == [112, 16, 32]
    assert loop.first_refresh(config.resolve("fast", None, []).sampling) == 128  # warm-up 100, every 64


def test_the_timed_window_holds_whole_refresh_periods():
    # Hand values: the smallest multiple of the refresh period that is at least TIMED_STEPS.
    assert [budget.timed_steps(every) for every in (0, 4, 16, 20, 64, 100)] == [32, 32, 32, 40, 64, 100]
    window = budget.Budget(1.0, planned=2000, timed_steps=64)
    assert window.describe() == "budget: 1 min; the step count is fixed after 64 timed steps"
    decided = window.with_decision(197, 10.0, 0.05)
    assert "over steps 134-197" in decided.describe()
    assert window.with_decision(197, 59.0, 0.05).next_decision() is None  # 20 steps left, fewer than 2 W
    assert budget.from_record(json.loads(json.dumps(budget.as_record(decided))), "c") == decided
    # A record written before the window was kept timed TIMED_STEPS.
    old = budget.from_record({"minutes": 1.0, "planned": 2000, "decisions": []}, "c")
    assert old.timed_steps == budget.TIMED_STEPS


def test_a_budget_times_whole_refresh_periods_of_the_grid(sphere_dataset, tmp_path):
    settings = ["sampling.grid_resolution=8", "sampling.grid_warmup=6", "sampling.grid_update_every=40",
                "logging.validate_every=0"]  # the first refresh after step 40, a window of 40 steps
    run, _ = loop.train_in_folder(sphere_dataset, tmp_path / "run", config.resolve("tiny", None, settings),
                                  progress=False, time_budget=budget.Budget(0.05))
    assert run.budget.timed_steps == 40
    assert run.budget.decisions[0].step == 40 + budget.COMPILING_STEPS + 40
    assert run_folder.recorded_budget(tmp_path / "run") == run.budget


# The tiny preset with a learning rate that decays tenfold over its run.
DECAYING = ["--preset", "tiny", "--set", "logging.validate_every=0", "--set", "optimisation.schedule=exponential",
            "--set", "optimisation.lr_decay=0.1", "--set", "optimisation.decay_steps=60"]
FIXED_AT = budget.COMPILING_STEPS + budget.TIMED_STEPS
"""The step a budgeted tiny run (no grid) fixes its count at."""


def test_minutes_fix_the_steps_and_stretch_the_schedule_to_them(sphere_dataset, tmp_path, capsys):
    run = tmp_path / "run"
    assert run_cli(["train", sphere_dataset, "--out", run, *DECAYING, "--set", "logging.log_every=1",
                    "--minutes", "0.1"]) == 0
    assert "budget: 0.1 min -> " in capsys.readouterr().out
    stored = json.loads((run / run_folder.CONFIG).read_text())
    recorded = budget.from_record(stored["budget"], "config.json")
    steps, decisions = recorded.steps, recorded.decisions
    assert (recorded.minutes, recorded.planned, decisions[0].step) == (0.1, 60, FIXED_AT)
    assert 2 <= len(decisions) <= budget.DECISIONS  # a tiny step takes milliseconds: hundreds of steps
    for number, decision in enumerate(decisions):
        earlier = budget.Budget(0.1, 60, decisions[:number])
        assert decision.step >= earlier.next_decision()
        assert earlier.with_decision(decision.step, decision.seconds, decision.step_seconds).decisions[-1] == decision
    assert stored["optimisation"]["iterations"] == steps and stored["optimisation"]["decay_steps"] == steps
    records = [record for record in run_folder.read_metrics(run) if "loss" in record]
    assert [record["step"] for record in records] == list(range(1, steps + 1))
    # Each step at the rate of the planned schedule at v(k): its own pace up to the first
    # decision, then stretched to each decision's count; ending at its final rate.
    rates = [record["lr"] for record in records]
    assert rates[:FIXED_AT] == [5e-3 * 0.1 ** (k / 60) for k in range(FIXED_AT)]
    assert rates == pytest.approx([5e-3 * 0.1 ** (recorded.planned_step(k) / 60) for k in range(steps)], rel=1e-12)
    assert rates[-1] == pytest.approx(5e-3 * 0.1, rel=2.4 / (steps - decisions[-1].step))
    with np.load(run / run_folder.CHECKPOINT) as arrays:
        assert int(arrays["step"]) == steps
    overrides = [item for item in DECAYING[2:] if item != "--set"] + ["logging.log_every=1"]
    requested = config.resolve("tiny", None, overrides)
    assert run_folder.open_run(run)[0] == budget.stretched(requested, steps)


def test_a_budget_times_steps_after_the_grid_first_refresh(sphere_dataset, tmp_path):
    settings = ["sampling.grid_resolution=8", "sampling.grid_warmup=6", "sampling.grid_update_every=4",
                "logging.validate_every=0"]  # the first refresh after step 8
    planned = config.resolve("tiny", None, settings)
    run, _ = loop.train_in_folder(sphere_dataset, tmp_path / "run", planned, progress=False,
                                  time_budget=budget.Budget(0.05))
    assert run.model.grid is not None
    assert run.budget.decisions[0].step == 8 + FIXED_AT and run.step == run.budget.steps
    assert run_folder.recorded_budget(tmp_path / "run") == run.budget


def test_a_killed_budgeted_run_continues_to_its_recorded_steps(sphere_dataset, tmp_path):
    run = tmp_path / "run"
    command = ["train", sphere_dataset, "--out", run, *DECAYING, "--set", "deterministic=true",
               "--set", "optimisation.iterations=1000", "--set", "logging.checkpoint_every=1",
               "--set", "logging.log_every=1", "--minutes", "0.1"]
    # Killed after its 5th step's checkpoint, before the count is fixed: the same command
    # continues the run from that checkpoint and fixes the count after timing steps anew.
    killed = run_cli_process(command, MI_NERF_KILL_AT="step:5")
    assert killed.returncode == -9, killed.stderr[-2000:]
    assert run_folder.recorded_budget(run) == budget.Budget(0.1, planned=1000)
    # Killed again after the first decision (at 5 + FIXED_AT steps).
    killed = run_cli_process(command, MI_NERF_KILL_AT=f"step:{FIXED_AT + 5}")
    assert killed.returncode == -9, killed.stderr[-2000:]
    first = json.loads((run / run_folder.CONFIG).read_text())
    recorded = budget.from_record(first["budget"], "config.json")
    assert [decision.step for decision in recorded.decisions] == [5 + FIXED_AT]
    # The same command continues it without timing anything again (the record is unchanged);
    # killed once more, --resume ends it.
    killed = run_cli_process(command, MI_NERF_KILL_AT="step:3")
    assert killed.returncode == -9, killed.stderr[-2000:]
    assert json.loads((run / run_folder.CONFIG).read_text()) == first
    assert run_cli(["train", sphere_dataset, "--out", run, "--resume"]) == 0
    assert json.loads((run / run_folder.CONFIG).read_text()) == first
    resumed = [record for record in run_folder.read_metrics(run) if "loss" in record]
    assert [record["step"] for record in resumed] == list(range(1, recorded.steps + 1))
    # ... and equals, bitwise, an uninterrupted run that follows the recorded budget.
    _, dataset = run_folder.open_run(run)
    requested = config.resolve("tiny", None, [item for item in command[6:-2] if item != "--set"])
    whole, _ = loop.train_in_folder(dataset, tmp_path / "whole", requested, progress=False, time_budget=recorded)
    assert whole.step == recorded.steps
    assert json.loads((tmp_path / "whole" / run_folder.CONFIG).read_text())["budget"] == first["budget"]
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
    steps = run_folder.recorded_budget(run).steps
    capsys.readouterr()
    assert run_cli(["train", sphere_dataset, "--out", run, "--resume", "--iters", str(steps + 3)]) == 0
    assert "continues past its time budget" in capsys.readouterr().out
    stored = json.loads((run / run_folder.CONFIG).read_text())
    assert "budget" not in stored and stored["optimisation"]["iterations"] == steps + 3
    assert run_folder.recorded_budget(run) is None
    assert [record["step"] for record in run_folder.read_metrics(run) if "loss" in record][-1] == steps + 3
