"""A time budget as a step count, and a schedule stretched to a step count.

``mi-nerf train --minutes M`` times a few throwaway steps first (mi_nerf.training.loop.calibrate),
then fixes the run's step count once:

    N = max(1, floor((60 M - calibration seconds) / seconds per step))

and stretches the configuration's schedule from its ``optimisation.iterations`` to N
steps (:func:`stretched`). From then on the run is an ordinary run of N steps: its
schedule is a function of the step alone, so it stays deterministic given N, and a
resumed run continues to the recorded N, equal to the uninterrupted one. The time only
decides N; scheduling on elapsed time instead would make every step's learning rate
depend on the machine's speed and a resumed run differ from an uninterrupted one.
The budget is as good as the first steps' speed is for the rest: a machine whose load
changes ends the run early or late, and steps after the occupancy grid's warm-up evaluate
fewer samples and can run faster than the timed first ones.
"""

from __future__ import annotations

import dataclasses
import math

from mi_nerf import config as configuration
from mi_nerf.config import TrainConfig
from mi_nerf.errors import UserError

CALIBRATION_STEPS = 20
"""Throwaway steps timed before a budgeted run."""
COMPILING_STEPS = 5
"""Of those, the first ones, left out of the speed: they compile Dr.Jit's kernels."""


@dataclasses.dataclass(frozen=True)
class Budget:
    """A run's time budget and the steps it was turned into (``budget`` in config.json)."""

    minutes: float
    """The budget asked for, in minutes of training time (calibration included; loading,
    validation and checkpoint writes excluded)."""
    steps: int
    """The step count it was turned into (the run's optimisation.iterations)."""
    step_seconds: float
    """Median seconds of a calibration step (the compiling ones left out)."""
    calibration_seconds: float
    """Seconds the calibration took in all."""

    def describe(self) -> str:
        """One line for the user."""
        return (f"budget: {self.minutes:g} min -> {self.steps} steps ({self.step_seconds:.3f} s a step, timed "
                f"over {CALIBRATION_STEPS} throwaway steps in {self.calibration_seconds:.1f} s)")


def steps_within(minutes: float, step_seconds: float, calibration_seconds: float) -> int:
    """N = max(1, floor((60 minutes - calibration_seconds) / step_seconds))."""
    return max(1, math.floor((60.0 * minutes - calibration_seconds) / step_seconds))


def _scaled(count: int, factor: tuple[int, int], least: int = 1) -> int:
    """count x steps / iterations, ``factor`` = (steps, iterations), rounded half up in
    integers, at least ``least`` (0 stays 0)."""
    steps, iterations = factor
    return 0 if count == 0 else max(least, (2 * count * steps + iterations) // (2 * iterations))


def stretched(config: TrainConfig, steps: int) -> TrainConfig:
    """``config`` with everything counted in steps stretched from ``optimisation.iterations``
    to ``steps``: with f = steps / iterations, iterations = steps and decay_steps,
    sampling.grid_warmup, field.cos_anneal_steps and field.level_every (an 'sdf' field),
    logging.validate_every and checkpoint_every become round(f x value) (at least 1;
    0 stays 0). So the learning rate at step k of the stretched run is the original's at
    k / f, and the run ends at the original's final rate. The distortion weight's decay
    already runs over the iterations. Kept in steps: grid_update_every (a refresh every
    few steps whatever their number) and log_every."""
    factor = (steps, config.optimisation.iterations)
    field = ({"cos_anneal_steps": _scaled(config.field.cos_anneal_steps, factor),
              "level_every": _scaled(config.field.level_every, factor)} if config.field.kind == "sdf" else {})
    return configuration.replace(
        config, field=field,
        optimisation={"iterations": steps, "decay_steps": _scaled(config.optimisation.decay_steps, factor)},
        sampling={"grid_warmup": _scaled(config.sampling.grid_warmup, factor, least=0)},
        logging={"validate_every": _scaled(config.logging.validate_every, factor),
                 "checkpoint_every": _scaled(config.logging.checkpoint_every, factor)})


def as_record(budget: Budget) -> dict:
    """The plain-dict form config.json holds."""
    return dataclasses.asdict(budget)


def from_record(record: dict, source: str) -> Budget:
    """The Budget of a config.json's ``budget`` record (UserError when it is malformed)."""
    try:
        budget = Budget(float(record["minutes"]), int(record["steps"]), float(record["step_seconds"]),
                        float(record["calibration_seconds"]))
    except (KeyError, TypeError, ValueError):
        raise UserError(f"{source}: the 'budget' record must hold minutes, steps, step_seconds and "
                        f"calibration_seconds, got {record!r}") from None
    return budget
