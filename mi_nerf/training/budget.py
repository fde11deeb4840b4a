"""A time budget as a step count, fixed once from the run's own steps, and a schedule stretched to it.

``mi-nerf train --minutes M`` starts the run on the configuration's own schedule (its
``optimisation.iterations`` I steps) and times its steps. Once it has timed
:data:`TIMED_STEPS` steps past the occupancy grid's first refresh (and past the
:data:`COMPILING_STEPS` after it or after a restart, which compile Dr.Jit's kernels), at
step D, it fixes the run's step count once (:func:`decide`):

    N = D + max(0, floor((60 M - t_D) / s))

with t_D the training seconds of the first D steps and s the mean of the timed ones (two
refresh periods of the grid at the presets' refresh every 16 steps, so the refreshes' cost is
in s). The steps are timed after the first refresh because until it every sample in the box
is evaluated: at 800 px a `fast` step before it takes two to three times one after it. From step D on
the run follows the configuration stretched to N steps (:func:`stretched`), entered where
the first D steps left its schedule: step k of the run is step u(k) of the stretched
schedule (:meth:`Budget.schedule_step`),

    u(k) = k N / I                                     for k < D,
    u(k) = a + (k - D) (N - a) / (N - D)                for k >= D, a = min(D, I) N / I,

so the first D steps ran at the configuration's own pace, the rest at the pace that ends
the stretched schedule at step N, and the learning rate is continuous at D.

Why the count is fixed once, and the schedule a function of the step: after D a budgeted
run is deterministic given N, and a resumed run equals the uninterrupted one; a schedule
on elapsed time would make every step's learning rate depend on the machine's load at that
moment. The budget is as good as the timed steps' speed is for the rest: a machine whose
load changes ends the run early or late, and steps get cheaper as the occupancy grid culls
more of a sharpening field, so a run tends to end before its budget.
"""

from __future__ import annotations

import dataclasses
import math

from mi_nerf import config as configuration
from mi_nerf.config import TrainConfig
from mi_nerf.errors import UserError

TIMED_STEPS = 32
"""Steps timed before the step count is fixed."""
COMPILING_STEPS = 5
"""Steps left out before the timed ones, after the grid's first refresh or a restart: they compile kernels."""


@dataclasses.dataclass(frozen=True)
class Budget:
    """A run's time budget and, once fixed, the steps it was turned into (``budget`` in config.json)."""

    minutes: float
    """The budget asked for, in minutes of training time (loading, validation and checkpoint
    writes excluded)."""
    steps: int | None = None
    """N, the step count it was turned into (the run's optimisation.iterations); None until fixed."""
    decided_at: int = 0
    """D, the step at which N was fixed (0 in records written before the count was fixed in the run)."""
    planned: int = 0
    """I, the configuration's own iterations, whose pace the first D steps followed."""
    step_seconds: float = math.nan
    """s, the mean seconds of a timed step."""
    seconds_at_decision: float = math.nan
    """t_D, the training seconds of the first D steps."""

    @property
    def decided(self) -> bool:
        """Whether the step count is fixed."""
        return self.steps is not None

    def schedule_step(self, step: int) -> float:
        """u(step): the step of the schedule stretched to N that run step ``step`` follows
        (module docstring); only for a decided budget."""
        steps, decided_at, planned = self.steps, self.decided_at, self.planned or self.steps
        if step < decided_at:
            return min(step, planned) * steps / planned
        start = min(decided_at, planned) * steps / planned
        return start if steps == decided_at else start + (step - decided_at) * (steps - start) / (steps - decided_at)

    def describe(self) -> str:
        """One line for the user."""
        if not self.decided:
            return f"budget: {self.minutes:g} min; the step count is fixed after {TIMED_STEPS} timed steps"
        return (f"budget: {self.minutes:g} min -> {self.steps} steps ({self.step_seconds:.3f} s a step, timed "
                f"over steps {self.decided_at - TIMED_STEPS + 1}-{self.decided_at}, "
                f"{self.seconds_at_decision:.1f} s trained by then)")


def first_timed_step(first_refresh: int, started: int) -> int:
    """The first step (1-based count of steps taken) a budget times: the one after the
    grid's ``first_refresh`` (0 without a grid) or the (re)start at step ``started``,
    whichever is later, and the COMPILING_STEPS after it. The count is fixed at step
    first + TIMED_STEPS - 1."""
    return max(first_refresh, started) + COMPILING_STEPS + 1


def decide(minutes: float, step: int, seconds: float, step_seconds: float, planned: int) -> Budget:
    """The budget of ``minutes`` fixed at ``step`` after ``seconds`` of training:
    N = step + max(0, floor((60 minutes - seconds) / step_seconds))."""
    remaining = max(0, math.floor((60.0 * minutes - seconds) / step_seconds))
    return Budget(minutes, step + remaining, step, planned, step_seconds, seconds)


def _scaled(count: int, factor: tuple[int, int], least: int = 1) -> int:
    """count x steps / iterations, ``factor`` = (steps, iterations), rounded half up in
    integers, at least ``least`` (0 stays 0)."""
    steps, iterations = factor
    return 0 if count == 0 else max(least, (2 * count * steps + iterations) // (2 * iterations))


def stretched(config: TrainConfig, steps: int) -> TrainConfig:
    """``config`` with its schedule stretched from ``optimisation.iterations`` to ``steps``:
    with f = steps / iterations, iterations = steps and decay_steps, field.cos_anneal_steps
    and field.level_every (an 'sdf' field), logging.validate_every and checkpoint_every
    become round(f x value) (at least 1; 0 stays 0). So the learning rate at step k of the
    stretched run is the original's at k / f, and the run ends at the original's final
    rate. The distortion weight's decay already runs over the iterations. Kept in steps:
    sampling.grid_warmup (a budget is fixed after it), grid_update_every and log_every."""
    factor = (steps, config.optimisation.iterations)
    field = ({"cos_anneal_steps": _scaled(config.field.cos_anneal_steps, factor),
              "level_every": _scaled(config.field.level_every, factor)} if config.field.kind == "sdf" else {})
    return configuration.replace(
        config, field=field,
        optimisation={"iterations": steps, "decay_steps": _scaled(config.optimisation.decay_steps, factor)},
        logging={"validate_every": _scaled(config.logging.validate_every, factor),
                 "checkpoint_every": _scaled(config.logging.checkpoint_every, factor)})


def as_record(budget: Budget) -> dict:
    """The plain-dict form config.json holds (the minutes alone until the count is fixed)."""
    return dataclasses.asdict(budget) if budget.decided else {"minutes": budget.minutes}


def from_record(record: dict, source: str) -> Budget:
    """The Budget of a config.json's ``budget`` record (UserError when it is malformed).
    Records of runs that fixed their count before training (with ``calibration_seconds``)
    read as fixed at step 0."""
    try:
        if "steps" not in record:
            return Budget(float(record["minutes"]))
        steps = int(record["steps"])
        return Budget(float(record["minutes"]), steps, int(record.get("decided_at", 0)),
                      int(record.get("planned", steps)), float(record["step_seconds"]),
                      float(record.get("seconds_at_decision", record.get("calibration_seconds", math.nan))))
    except (KeyError, TypeError, ValueError):
        raise UserError(f"{source}: the 'budget' record must hold minutes, and once fixed steps, decided_at, "
                        f"planned and step_seconds, got {record!r}") from None
