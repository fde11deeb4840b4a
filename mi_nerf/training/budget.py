"""A time budget as a step count, decided from the run's own steps, and a schedule stretched to it.

``mi-nerf train --minutes M`` starts the run on the configuration's own schedule (its
``optimisation.iterations`` I steps) and times its steps. Once it has timed
:func:`timed_steps` steps past the occupancy grid's first refresh (and past the
:data:`COMPILING_STEPS` after it or after a restart, which compile Dr.Jit's kernels), at
step D_1, it decides the run's step count (:meth:`Budget.with_decision`):

    N_j = D_j + max(0, floor((60 M - t_j) / s_j))

with t_j the training seconds of the first D_j steps and s_j the mean of the W steps before
D_j, W = :func:`timed_steps`: TIMED_STEPS rounded up to whole refresh periods of the grid, so
that every window holds the same number of refreshes and s_j their share of the cost (at
`fast`'s refresh every 64 steps a window of 32 held one refresh or none: s was 1/64 of a
refresh too high or too low). The steps are timed after the first refresh because until it
every sample in the box is evaluated: at 800 px a `fast` step before it takes two to three
times one after it. Steps keep getting cheaper as the grid culls more of a sharpening field
(on `blocks` at 800 px from 117 ms a step at step 500 to 66 ms at step 4500), so the run
decides again halfway through the steps the last decision left, D_(j+1) = D_j + (N_j - D_j) // 2,
:data:`DECISIONS` times in all.

From D_j on the run follows the configuration stretched to N_j steps (:func:`stretched`),
entered where the steps before left its schedule. In the configuration's own steps, run step
k follows (:meth:`Budget.planned_step`)

    v(k) = min(k, I)                                          before D_1,
    v(k) = v(D_j) + (k - D_j) (I - v(D_j)) / (N_j - D_j)       from D_j on,

and the stretched schedule's step u(k) = v(k) N_j / I (:meth:`Budget.schedule_step`): the
learning rate is continuous at each decision and ends at the schedule's final rate at step N.

Why decisions at steps, and the schedule a function of the step: given its decisions a
budgeted run is deterministic (a run that follows a recorded budget from step 0 equals the
one that made it), and a run resumed after its decisions equals the uninterrupted one; a
schedule on elapsed time would make every step's learning rate depend on the machine's
load at that moment. A run resumed before its first decision times its steps anew; one
resumed after it keeps its recorded step count and decides no more.
"""

from __future__ import annotations

import dataclasses
import math

from mi_nerf import config as configuration
from mi_nerf.config import TrainConfig
from mi_nerf.errors import UserError

TIMED_STEPS = 32
"""The fewest steps timed before each decision on the step count (:func:`timed_steps`)."""
COMPILING_STEPS = 5
"""Steps left out before the timed ones, after the grid's first refresh or a restart: they compile kernels."""
DECISIONS = 3
"""Decisions on the step count a run makes: after its first timed steps, then halfway through
the steps the last decision left, twice."""


@dataclasses.dataclass(frozen=True)
class Decision:
    """One decision on a budgeted run's step count."""

    step: int
    """D_j, the step it was made at."""
    steps: int
    """N_j, the step count it fixed."""
    step_seconds: float
    """s_j, the mean seconds of the :attr:`Budget.timed_steps` steps before it."""
    seconds: float
    """t_j, the training seconds of the first D_j steps."""


@dataclasses.dataclass(frozen=True)
class Budget:
    """A run's time budget and the decisions on its step count (``budget`` in config.json)."""

    minutes: float
    """The budget asked for, in minutes of training time (loading, validation and checkpoint
    writes excluded)."""
    planned: int = 0
    """I, the configuration's own iterations, whose pace the steps before the first decision follow."""
    decisions: tuple[Decision, ...] = ()
    """The decisions so far, in order (none until the first steps are timed)."""
    timed_steps: int = TIMED_STEPS
    """W, the steps timed before each decision (:func:`timed_steps`); a record written before
    W was recorded reads as TIMED_STEPS, what its run timed."""

    @property
    def decided(self) -> bool:
        """Whether a step count is fixed."""
        return bool(self.decisions)

    @property
    def steps(self) -> int | None:
        """N, the step count of the last decision (the run's optimisation.iterations); None before one."""
        return self.decisions[-1].steps if self.decisions else None

    def next_decision(self) -> int | None:
        """The step from which the next decision is due: 0 before the first, then halfway
        through the steps the last one left, D + (N - D) // 2; None after DECISIONS of them,
        or when fewer than 2 W steps were left."""
        if not self.decisions:
            return 0
        last = self.decisions[-1]
        if len(self.decisions) >= DECISIONS or last.steps - last.step < 2 * self.timed_steps:
            return None
        return last.step + (last.steps - last.step) // 2

    def with_decision(self, step: int, seconds: float, step_seconds: float) -> "Budget":
        """This budget with one more decision at ``step`` after ``seconds`` of training, at
        ``step_seconds`` a step: N = step + max(0, floor((60 minutes - seconds) / step_seconds))."""
        remaining = max(0, math.floor((60.0 * self.minutes - seconds) / step_seconds))
        return dataclasses.replace(self, decisions=(*self.decisions, Decision(step, step + remaining, step_seconds,
                                                                               seconds)))

    def in_force(self, step: int) -> Decision | None:
        """The last decision made at or before ``step`` (None before the first)."""
        made = [decision for decision in self.decisions if decision.step <= step]
        return made[-1] if made else None

    def planned_step(self, step: int) -> float:
        """v(step), the step of the configuration's own schedule (of I steps) that run step
        ``step`` follows: min(step, I) before the first decision; from decision j on, linear
        from v(D_j) at D_j to I at N_j (module docstring)."""
        planned = self.planned
        value, previous = None, None
        for decision in self.decisions:
            if decision.step > step:
                break
            value = (min(decision.step, planned) if previous is None else
                     _towards(previous, value, decision.step, planned))
            previous = decision
        return float(min(step, planned)) if previous is None else _towards(previous, value, step, planned)

    def schedule_step(self, step: int) -> float:
        """u(step) = v(step) N_j / I, the step of the schedule stretched to the step count N_j
        in force at ``step`` (:func:`stretched`) that run step ``step`` follows."""
        return self.planned_step(step) * self.in_force(step).steps / self.planned

    def describe(self) -> str:
        """One line for the user on the last decision (or the pending first one)."""
        if not self.decided:
            return f"budget: {self.minutes:g} min; the step count is fixed after {self.timed_steps} timed steps"
        last = self.decisions[-1]
        return (f"budget: {self.minutes:g} min -> {last.steps} steps ({last.step_seconds:.3f} s a step over steps "
                f"{last.step - self.timed_steps + 1}-{last.step}, {last.seconds:.1f} s trained by then)")


def _towards(decision: Decision, start: float, step: int, planned: int) -> float:
    """The planned step at run ``step`` under ``decision``: linear from ``start`` at its step
    to ``planned`` at its step count."""
    if decision.steps == decision.step:
        return start
    return start + (step - decision.step) * (planned - start) / (decision.steps - decision.step)


def timed_steps(refresh_every: int) -> int:
    """W, the steps a budget times before each decision: the smallest multiple of the grid's
    ``refresh_every`` (0 without a grid) that is at least TIMED_STEPS. Any W consecutive steps
    then hold W / refresh_every refreshes. Example: 16 -> 32, 64 -> 64, 20 -> 40, 0 -> 32."""
    if refresh_every <= 0:
        return TIMED_STEPS
    return refresh_every * math.ceil(TIMED_STEPS / refresh_every)


def first_timed_step(first_refresh: int, started: int) -> int:
    """The first step (1-based count of steps taken) a budget times: the one after the
    grid's ``first_refresh`` (0 without a grid) or the (re)start at step ``started``,
    whichever is later, and the COMPILING_STEPS after it."""
    return max(first_refresh, started) + COMPILING_STEPS + 1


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
    """The plain-dict form config.json holds."""
    return dataclasses.asdict(budget)


def from_record(record: dict, source: str) -> Budget:
    """The Budget of a config.json's ``budget`` record (UserError when it is malformed).
    Records of one decision written before the decisions were listed (``steps``, with
    ``decided_at``, or with ``calibration_seconds`` from runs that fixed their count before
    training, i.e. at step 0) read as that one decision."""
    try:
        minutes = float(record["minutes"])
        if "steps" in record:
            steps = int(record["steps"])
            seconds = record.get("seconds_at_decision", record.get("calibration_seconds"))
            decision = Decision(int(record.get("decided_at", 0)), steps, float(record["step_seconds"]), float(seconds))
            return Budget(minutes, int(record.get("planned", steps)), (decision,))
        decisions = tuple(Decision(int(item["step"]), int(item["steps"]), float(item["step_seconds"]),
                                   float(item["seconds"])) for item in record.get("decisions", ()))
        return Budget(minutes, int(record["planned"]) if decisions else int(record.get("planned", 0)), decisions,
                      int(record.get("timed_steps", TIMED_STEPS)))
    except (KeyError, TypeError, ValueError):
        raise UserError(f"{source}: the 'budget' record must hold minutes, planned and decisions (each step, "
                        f"steps, step_seconds, seconds), got {record!r}") from None
