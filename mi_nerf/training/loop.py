"""Training: the loop around the step, with hooks.

- :func:`fit` repeats :func:`mi_nerf.training.step.train_step`: it draws each step's pixels
  and random numbers from (seed, step) (mi_nerf.training.randomness), sets the scheduled
  learning rate, refreshes the occupancy grid, and calls its hooks after every step:
  logging to ``metrics.jsonl``, validation, checkpoints, a sweep's time budgets and
  evaluations (mi_nerf.studies.sweep) are all hooks. Each step draws the rays
  mi_nerf.training.batch_size picks (fixed, or the samples-per-step rule).
- :class:`StepBudget` turns ``train --minutes``'s budget into a step count once, from the
  run's own steps after the grid's warm-up, and stretches the schedule to it from there
  (mi_nerf.training.budget).
- :func:`train_in_folder` is what ``mi-nerf train`` and the pipeline run: a run folder with
  its standard hooks, fresh, resumed or initialised from another run; what the folder holds
  is mi_nerf.training.run_folder's.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import statistics
import sys
import time
from pathlib import Path
from typing import Callable, Protocol, Sequence

import drjit as dr
import numpy as np

from mi_nerf.training import batch_size, budget, checkpoint, randomness, run_folder, sizing
from mi_nerf.training.step import StepStats, train_step
from mi_nerf.data import splits, files
from mi_nerf import memory
from mi_nerf.errors import fault_point
from mi_nerf.evaluation import metrics
from mi_nerf import config as configuration
from mi_nerf.config import TrainConfig, learning_rate_at
from mi_nerf.errors import UserError, library_errors
from mi_nerf.model import NeRFModel
from mi_nerf.data.rays import RayBatch, RayTable


@dataclasses.dataclass
class TrainingData:
    """What a run trains on: the train split's rays, the scene bounds and the val views."""

    dataset: Path
    split: splits.Split
    """The train split (at the training resolution)."""
    bounds: splits.SceneBounds
    table: RayTable
    validation: splits.Split | None = None
    validation_table: RayTable | None = None


def load_training_data(dataset: str | Path, validation_views: int = 0, downscale: int = 1) -> TrainingData:
    """The train split of ``dataset`` as rays, and its first ``validation_views`` val views
    (none when 0), at 1 / ``downscale`` of their resolution (mi_nerf.data.splits.downscale_split).
    A dataset without a val split trains without validation, said once on stderr."""
    dataset = Path(dataset)
    split = splits.load_split(dataset, "train", with_depth=False, downscale=downscale)
    training = TrainingData(dataset, split, splits.scene_bounds(dataset, split), RayTable(split))
    if validation_views > 0:
        try:
            validation = splits.first_views(splits.load_split(dataset, "val", with_depth=False, downscale=downscale),
                                          validation_views)
        except UserError as error:
            print(f"warning: no validation ({error})", file=sys.stderr)
        else:
            training.validation, training.validation_table = validation, RayTable(validation)
    return training


def sized_config(config: TrainConfig, training: TrainingData) -> TrainConfig:
    """``config`` with the scene-sized values of mi_nerf.training.sizing when ``sampling.size_to_scene``."""
    if not config.sampling.size_to_scene:
        return config
    split = training.split
    sized = sizing.scene_sized_settings(training.bounds.box, split.camera_to_world, split.intrinsics, config.double)
    field_changes = ({"finest_resolution": sized["hash_finest_resolution"], "table_size_log2": sized["hash_table_log2"]}
                     if config.field.kind in ("hash", "sdf") else {"position_frequencies": sized["position_frequencies"]})
    return configuration.replace(config, field=field_changes,
                                 sampling={"samples_coarse": sized["samples_coarse"],
                                           "samples_fine": sized["samples_fine"]})


@dataclasses.dataclass
class TrainingRun:
    """The state of one training: model, optimizer, step, time, and the schedule in use."""

    config: TrainConfig
    training: TrainingData
    model: NeRFModel
    optimizer: dr.opt.Adam
    plan: memory.Plan
    step: int = 0
    trained_seconds: float = 0.0
    """Time spent in steps (grid refreshes included; hooks excluded), over every fit of the run."""
    learning_rate: Callable[[int], float] | None = None
    """Step -> learning rate; the config's schedule unless a hook replaced it."""
    total_steps: int | None = None
    """The steps the run expects to take in all (the loss weights' schedules run over them);
    optimisation.iterations unless a hook re-estimated it (time budgets)."""
    last: StepStats | None = None
    recent_batches: list[tuple[int, int]] = dataclasses.field(default_factory=list)
    """(evaluated samples, rays) of the last steps, oldest first, for the samples-per-step
    rule (mi_nerf.training.batch_size); kept in the checkpoint."""
    budget: budget.Budget | None = None
    """A budgeted run's time budget (:class:`StepBudget` decides its step count); None for a run
    of fixed steps."""

    def __post_init__(self):
        if self.learning_rate is None:
            self.learning_rate = lambda step: learning_rate_at(self.config.optimisation, step)
        if self.total_steps is None:
            self.total_steps = self.config.optimisation.iterations

    def final_step(self) -> int | None:
        """The step the run ends at: optimisation.iterations, or a budget's step count; None
        while a budget has not fixed it."""
        if self.budget is None:
            return self.config.optimisation.iterations
        return self.budget.steps

    def schedule_step(self) -> float:
        """The step of the configuration's schedule that the next step follows: the step
        itself, or for a budgeted run from its first decision on, the stretched schedule's
        step u(step) (mi_nerf.training.budget); before it, at most the configuration's
        iterations."""
        recorded = self.budget
        if recorded is None:
            return float(self.step)
        if recorded.in_force(self.step) is None:
            return float(min(self.step, self.config.optimisation.iterations))
        return recorded.schedule_step(self.step)

    def sync_model(self) -> NeRFModel:
        """The model holding the optimizer's current parameters (for rendering)."""
        self.model.load_parameters(self.optimizer)
        return self.model


def start(training: TrainingData, config: TrainConfig, initialise: str | Path | None = None) -> TrainingRun:
    """A new run on ``training`` at step 0, optionally from another run's parameters."""
    config = sized_config(config, training)
    plan = memory.plan(config, training)
    model = NeRFModel(config, training.bounds)
    if initialise is not None:
        checkpoint.initialise_from(initialise, model)
    return TrainingRun(config, training, model, checkpoint.new_optimizer(model, config.optimisation),
                       plan)


def resume(run: TrainingRun, path: str | Path) -> TrainingRun:
    """Continue ``run`` from the checkpoint at ``path``."""
    run.step, run.trained_seconds, run.recent_batches = checkpoint.load_into(path, run.model, run.optimizer)
    return run


def random_backgrounds(config: TrainConfig, training: TrainingData) -> bool:
    """Whether a run composites its targets on random backgrounds: ``loss.random_background``
    and training images with an alpha channel."""
    return config.loss.random_background and training.split.has_alpha


def draw_batch(run: TrainingRun, step: int, rays: int) -> RayBatch:
    """The ``rays`` rays step ``step`` trains on, and their random backgrounds when the run
    uses them (both from mi_nerf.training.randomness.pixels)."""
    table = run.training.table
    generator = randomness.pixels(run.config.seed, step)
    batch = table.gather(table.draw(rays, generator, run.config.sampling.foreground_weight))
    if random_backgrounds(run.config, run.training):
        batch = batch.with_background(generator.random((rays, 3)))
    return batch


def first_refresh(sampling_config) -> int:
    """The step after which :func:`update_grid` first refreshes the grid: the first multiple
    of grid_update_every at or past grid_warmup (steps counted from 1)."""
    every = sampling_config.grid_update_every
    return max(every, -(-sampling_config.grid_warmup // every) * every)


def update_grid(run: TrainingRun) -> None:
    """Refresh the occupancy grid every grid_update_every steps after the warm-up (jitter
    from mi_nerf.training.randomness.grid, so a resumed run refreshes identically)."""
    sampling_config, grid = run.config.sampling, run.model.grid
    if grid is None or run.step < sampling_config.grid_warmup or run.step % sampling_config.grid_update_every:
        return
    grid.update(run.sync_model().density, randomness.grid(run.config.seed, run.step))


class Hook(Protocol):
    """Called by :func:`fit` after every step, outside the timed part. A hook may also have
    a ``close()`` method, which :func:`fit` calls when it returns or fails."""

    def after_step(self, run: TrainingRun) -> None:
        """``run.step`` is the number of steps taken; ``run.last`` the last step's stats."""


def until_iterations(run: TrainingRun) -> bool:
    """The default stopping rule of :func:`fit`: the run's final step is reached (never while
    a budget has not fixed it)."""
    final = run.final_step()
    return final is not None and run.step >= final


def fit(run: TrainingRun, hooks: Sequence[Hook] = (), until: Callable[[TrainingRun], bool] = until_iterations
        ) -> TrainingRun:
    """Train until ``until(run)``; after every step call each hook's ``after_step(run)``."""
    try:
        while not until(run):
            started = time.perf_counter()
            rays = batch_size.next_rays(run.config.sampling, run.step, run.recent_batches)
            with library_errors(f"training step {run.step + 1} of {rays} rays",
                                "lower sampling.rays_per_step (or max_rays_per_step) or optimisation.memory_budget_gb",
                                allocations_only=True):
                batch = draw_batch(run, run.step, rays)
                schedule = run.schedule_step()
                run.optimizer.set_learning_rate(run.learning_rate(schedule))
                run.last = train_step(run.model, run.optimizer, batch, run.config,
                                      randomness.device(run.config.seed, run.step), run.plan.micro_batch_rays,
                                      min(1.0, schedule / run.total_steps), int(schedule))
            run.step += 1
            run.recent_batches = batch_size.remember(run.recent_batches, sum(run.last.samples), rays)
            update_grid(run)
            dr.sync_thread()  # LLVM kernels run asynchronously: the time must include them
            run.trained_seconds += time.perf_counter() - started
            for hook in hooks:
                hook.after_step(run)
            fault_point("step")
    finally:
        for hook in hooks:
            if hasattr(hook, "close"):
                hook.close()
    return run


class StepTimes:
    """Records the training seconds of each step of ``run`` from now on (``durations``, in
    order): the last ``keep`` of them."""

    def __init__(self, run: TrainingRun, keep: int):
        self.durations: collections.deque[float] = collections.deque(maxlen=keep)
        self.previous = run.trained_seconds

    def after_step(self, run: TrainingRun) -> None:
        self.durations.append(run.trained_seconds - self.previous)
        self.previous = run.trained_seconds


class StepBudget:
    """Decides a budgeted run's step count (mi_nerf.training.budget): once the decision due
    (Budget.next_decision) has Budget.timed_steps timed steps behind it, from
    budget.first_timed_step on, it adds the decision to ``run.budget``. A run given a
    budget with decisions at step 0 follows them without timing anything (a replay); a run
    resumed after its first decision keeps its recorded count. At each decision's step the
    run continues as the configuration stretched to its count, and ``decided(run)`` is called
    after one the run made (the run folder writes its checkpoint and config.json)."""

    def __init__(self, run: TrainingRun, decided: Callable[[TrainingRun], None] = lambda run: None):
        self.planned, self.decided = run.config, decided
        recorded = run.budget
        self.replay = recorded is not None and recorded.decided and run.step == 0
        self.deciding = recorded is not None and not recorded.decided
        refresh = first_refresh(run.config.sampling) if run.model.grid is not None else 0
        self.first = budget.first_timed_step(refresh, run.step)
        self.times = StepTimes(run, recorded.timed_steps if recorded is not None else budget.TIMED_STEPS)
        if self.replay and recorded.in_force(0) is not None:  # a record decided at step 0 (older runs)
            self._follow(run, recorded.in_force(0).steps)

    def after_step(self, run: TrainingRun) -> None:
        recorded = run.budget
        if self.replay:
            if any(decision.step == run.step for decision in recorded.decisions):
                self._follow(run, recorded.in_force(run.step).steps)
            return
        if not self.deciding:
            return
        self.times.after_step(run)
        # The last W steps are all timed ones (from self.first on) from this step on.
        if run.step < max(recorded.next_decision(), self.first + recorded.timed_steps - 1):
            return
        run.budget = recorded.with_decision(run.step, run.trained_seconds, statistics.mean(self.times.durations))
        self.deciding = run.budget.next_decision() is not None
        self._follow(run, run.budget.steps)
        self.decided(run)

    def _follow(self, run: TrainingRun, steps: int) -> None:
        run.config = budget.stretched(self.planned, steps)
        run.total_steps = steps


# --------------------------------------------------------------------------- the standard hooks


class MetricsLog:
    """Appends a record to ``metrics.jsonl`` every ``log_every`` steps and at the last one;
    stops the run with a UserError when the loss is not finite."""

    def __init__(self, path: Path):
        self.path = path
        self.last: dict = {}

    def after_step(self, run: TrainingRun) -> None:
        every, last_step = run.config.logging.log_every, run.final_step()
        if run.step % every and run.step != last_step:
            return
        stats = run.last
        loss = float(stats.loss.array[0])
        if not math.isfinite(loss):
            raise UserError(f"training diverged: the loss is {loss} at step {run.step}; the last good checkpoint "
                            f"({self.path.parent / run_folder.CHECKPOINT}) is kept. "
                            "Try a lower optimisation.learning_rate.")
        terms = {name: float(value.array[0]) for name, value in stats.terms.items()}
        self.last = {"step": run.step, "loss": loss, "psnr": metrics.psnr_from_mse(terms["colour"]),
                     "lr": float(run.optimizer.learning_rate()), "rays": stats.rays, "samples": sum(stats.samples),
                     "samples_per_ray": stats.samples_per_ray,
                     "seconds": run.trained_seconds, "terms": terms}
        if run.model.has_surface:
            # NeuS's learnt s (1 / s is the width of the surface's logistic), after this step's update.
            run.model.load_parameters(run.optimizer)
            self.last["sharpness"] = float(run.model.final_field.sharpness.array[0])
        run_folder.append_metrics(self.path, self.last)


class Validation:
    """Mean PSNR on the kept val views every ``validate_every`` steps, appended to the log."""

    def __init__(self, path: Path):
        self.path = path
        self.last: dict = {}

    def after_step(self, run: TrainingRun) -> None:
        every, training = run.config.logging.validate_every, run.training
        if training.validation is None or every == 0 or run.step % every:
            return
        self.last = {"step": run.step, "val_psnr": validation_psnr(run)}
        run_folder.append_metrics(self.path, self.last)


class Checkpoints:
    """Writes the checkpoint every ``checkpoint_every`` steps and at the last step. A write the
    file system refuses (a full disk, a read-only folder) stops the run with a UserError that
    names the last good checkpoint, which the atomic write left in place."""

    def __init__(self, path: Path, saved_step: int | None = None):
        self.path = path
        self.saved_step = saved_step
        """The step of the checkpoint on disk (None: none yet)."""

    def after_step(self, run: TrainingRun) -> None:
        if run.step % run.config.logging.checkpoint_every == 0 or run.step == run.final_step():
            self.save(run)

    def save(self, run: TrainingRun) -> None:
        """Write the checkpoint of ``run`` now."""
        try:
            checkpoint.save(self.path, run.model, run.optimizer, run.step, run.trained_seconds, run.config,
                            run.recent_batches)
        except OSError as error:
            kept = ("no checkpoint was written yet" if self.saved_step is None
                    else f"the last good checkpoint ({self.path}, step {self.saved_step}) is kept")
            raise UserError(f"{self.path}: cannot write the checkpoint of step {run.step} "
                            f"({error.strerror or error}); {kept}. Free space or make the folder writable, then "
                            "continue with --resume") from error
        self.saved_step = run.step


class ProgressBar:
    """A tqdm bar over the run's iterations, showing the last loss, PSNR and val PSNR."""

    def __init__(self, run: TrainingRun, log: MetricsLog, validation: Validation):
        from tqdm import tqdm

        self.log, self.validation = log, validation
        self.bar = tqdm(total=run.final_step(), initial=run.step, desc="train", unit="step", dynamic_ncols=True)

    def after_step(self, run: TrainingRun) -> None:
        if self.bar.total != run.final_step():  # a budget fixed its step count
            self.bar.total = run.final_step()
        self.bar.update()
        if self.log.last.get("step") == run.step or self.validation.last.get("step") == run.step:
            shown = {"loss": f"{self.log.last.get('loss', math.nan):.4f}",
                     "psnr": f"{self.log.last.get('psnr', math.nan):.2f}"}
            if self.validation.last:
                shown["val_psnr"] = f"{self.validation.last['val_psnr']:.2f}"
            self.bar.set_postfix(shown)

    def close(self) -> None:
        self.bar.close()


def validation_psnr(run: TrainingRun) -> float:
    """Mean PSNR of the model on the kept val views (images composited on white)."""
    from mi_nerf.rendering.images import render_view

    model, training = run.sync_model(), run.training
    table, split = training.validation_table, training.validation
    values = [metrics.psnr(render_view(model, table, index, split.intrinsics, run.plan.render_chunk).colour,
                           table.target_image(index, split.intrinsics)) for index in range(len(split))]
    return float(np.mean(values))


def _resumed_budget(folder: Path, config: TrainConfig, announce: Callable[[str], None]) -> budget.Budget | None:
    """The budget a resumed run folder continues under: its recorded one, or None for a run
    of fixed steps, also when ``config`` (--resume --iters N) moved its end away from the
    recorded step count (or the configuration's, while the count is not fixed)."""
    recorded = run_folder.recorded_budget(folder)
    if recorded is None:
        return None
    end = recorded.steps if recorded.decided else run_folder.open_run(folder)[0].optimisation.iterations
    if end == config.optimisation.iterations:
        return recorded
    announce(f"{folder}: continues past its time budget to {config.optimisation.iterations} steps; "
             f"{run_folder.CONFIG} no longer records the budget")
    return None


def train_in_folder(dataset: str | Path, folder: str | Path, config: TrainConfig, resume_run: bool = False,
                    initialise: str | Path | None = None, progress: bool = True,
                    announce: Callable[[str], None] | None = None, downscale: int = 1,
                    time_budget: budget.Budget | None = None, hooks: Sequence[Hook] = ()
                    ) -> tuple[TrainingRun, dict]:
    """Train a run folder to its final step with the standard hooks (metrics log, validation,
    checkpoints) and then ``hooks`` (e.g. the viewer's): a new run, the folder's own run
    resumed (``resume_run``: to its recorded step count, a budgeted run's too; a budgeted run
    resumed to another ``optimisation.iterations`` drops its budget's record), or a new run
    from another run's parameters (``initialise``), on the dataset's images at 1 /
    ``downscale`` of their resolution. ``time_budget``: a new run's budget (:class:`StepBudget`
    decides its step count, each decision recorded in config.json with a checkpoint at its
    step; a budget with decisions is followed as recorded). ``announce`` receives the
    one-line memory estimate (and the budget's lines). Returns the run and its last log record."""
    folder = Path(folder)
    announce = announce or (lambda line: None)
    training = load_training_data(dataset, config.logging.validation_views if config.logging.validate_every else 0,
                                  downscale)
    recorded = _resumed_budget(folder, config, announce) if resume_run else time_budget
    run = start(training, config, initialise)
    if recorded is not None and not recorded.decided:  # the pace and window before the first decision
        every = run.config.sampling.grid_update_every if run.model.grid is not None else 0
        recorded = dataclasses.replace(recorded, planned=run.config.optimisation.iterations,
                                       timed_steps=budget.timed_steps(every))
    run.budget = recorded
    if resume_run:
        resume(run, folder / run_folder.CHECKPOINT)
    announce(run.plan.describe())
    if recorded is not None and run.final_step() is None:
        announce(recorded.describe())
    files.make_output_folder(folder)
    with run_folder.training_lock(folder):
        run_folder.remove_stale_temporaries(folder)
        run_folder.truncate_metrics(folder, run.step)  # a fresh run (step 0) drops a killed run's lines
        run_folder.write_config(folder, run.config, training.dataset, downscale, recorded)
        log = MetricsLog(folder / run_folder.METRICS)
        validation = Validation(folder / run_folder.METRICS)
        checkpoints = Checkpoints(folder / run_folder.CHECKPOINT, run.step if resume_run else None)

        def decided(fixed: TrainingRun) -> None:
            # The checkpoint first: a config.json with a fixed count always has one at or past its step.
            checkpoints.save(fixed)
            run_folder.write_config(folder, fixed.config, training.dataset, downscale, fixed.budget)
            announce(fixed.budget.describe())

        standard = [StepBudget(run, decided), log, validation, checkpoints]
        if progress:
            standard.append(ProgressBar(run, log, validation))
        fit(run, [*standard, *hooks])
    return run, log.last
