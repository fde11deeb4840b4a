"""A run folder: the names of its files, its config.json and its metrics log.

A run folder holds:

- ``config.json``: the dataset path, the downscale factor its images were trained at, the
  time budget of a ``--minutes`` run (``budget``: minutes, planned and the decisions on its
  step count, each step, steps, step_seconds, seconds; mi_nerf.training.budget), and the
  nested configuration
  (mi_nerf.config.as_dict); the flat one of runs written before the config was nested
  still reads (mi_nerf.config.legacy);
- ``metrics.jsonl``: one strict-JSON object a line, ``{"step", "loss", "psnr", "lr", "rays",
  "samples", "samples_per_ray", "seconds", "terms"}`` every ``logging.log_every`` steps
  (``rays``: the step's rays, ``samples``: the samples its fields evaluated; ``seconds``:
  training time so far, validation and checkpoint writes excluded, carried across a resume;
  ``terms``: each named loss term; an 'sdf' run adds ``sharpness``, NeuS's learnt s in 1 /
  box-normalised unit) and ``{"step", "val_psnr"}`` at each validation
  (written by the hooks of mi_nerf.training.loop);
- ``checkpoint.npz``: parameters, Adam's state, the occupancy grid and the step
  (mi_nerf.training.checkpoint).

Each is written atomically (mi_nerf.data.files.atomic_path), through a temporary beside it.
A training holds an exclusive lock on the folder itself (:func:`training_lock`), so a second
training of the same folder is refused instead of writing over the first.
"""

from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path

from mi_nerf import config as configuration
from mi_nerf.config import TrainConfig
from mi_nerf.data import files
from mi_nerf.errors import UserError
from mi_nerf.training.budget import Budget, as_record, from_record

CHECKPOINT = "checkpoint.npz"
CONFIG = "config.json"
METRICS = "metrics.jsonl"


def write_config(run: Path, config: TrainConfig, dataset: Path, downscale: int = 1,
                 budget: Budget | None = None) -> None:
    """Write the run's config.json: the dataset path, the downscale factor its images were
    trained at and the time budget of a budgeted run, then the nested config."""
    recorded = {} if budget is None else {"budget": as_record(budget)}
    files.write_json(run / CONFIG, {"dataset": str(Path(dataset).resolve()), "downscale": downscale, **recorded,
                                    **configuration.as_dict(config)})


def open_run(run: str | Path) -> tuple[TrainConfig, Path]:
    """(config, dataset path) of an existing run folder, with clear errors. Reads the nested
    config.json and the flat one of runs written before the config was nested."""
    run = Path(run)
    stored = files.read_json(run / CONFIG) if (run / CONFIG).exists() else None
    if stored is None or not (run / CHECKPOINT).exists():
        raise UserError(f"{run}: not a training run (needs {CONFIG} and {CHECKPOINT}); train one with mi-nerf train")
    dataset = stored.pop("dataset", None)
    stored.pop("downscale", None)
    stored.pop("budget", None)
    if not isinstance(dataset, str):
        raise UserError(f"{run / CONFIG}: no 'dataset' path; is this a run folder written by mi-nerf train?")
    return configuration.from_dict(stored, str(run / CONFIG)), Path(dataset)


def trained_downscale(run: str | Path) -> int:
    """The downscale factor the run's images were trained at (1 for runs that do not say)."""
    value = files.read_json(Path(run) / CONFIG).get("downscale", 1)
    if not isinstance(value, int) or value < 1:
        raise UserError(f"{Path(run) / CONFIG}: downscale must be a positive integer, got {value!r}")
    return value


def recorded_budget(run: str | Path) -> Budget | None:
    """The time budget a run folder's config.json records, or None for a run of fixed steps."""
    record = files.read_json(Path(run) / CONFIG).get("budget")
    return None if record is None else from_record(record, str(Path(run) / CONFIG))


def append_metrics(path: Path, record: dict) -> None:
    """Append one strict-JSON line to a metrics.jsonl file and flush it."""
    with open(path, "a") as handle:
        handle.write(json.dumps(files.json_ready(record), allow_nan=False) + "\n")


def read_metrics(run: str | Path) -> list[dict]:
    """The records of a run's metrics.jsonl, in order; a line cut short by an interruption
    is skipped."""
    records = []
    for line in (Path(run) / METRICS).read_text().splitlines():
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return records


def truncate_metrics(run: Path, step: int) -> None:
    """Drop metrics.jsonl lines logged after ``step`` (an interrupted run's tail past its
    checkpoint), so the resumed run's lines follow on without duplicates."""
    if (run / METRICS).exists():
        kept = [record for record in read_metrics(run) if record.get("step", 0) <= step]
        files.write_text(run / METRICS, "".join(json.dumps(record) + "\n" for record in kept))


@contextlib.contextmanager
def training_lock(run: Path):
    """Hold an exclusive lock (``fcntl.flock``) on the run folder itself while the block runs;
    the kernel releases it when the process ends, however it ends, and no file is left behind.
    Another process (or another open of the folder) already holding it: a UserError, nothing
    touched."""
    import fcntl

    try:
        descriptor = os.open(run, os.O_RDONLY)
    except OSError as error:
        raise UserError(f"{run}: cannot open the run folder to lock it ({error.strerror or error})") from None
    try:
        try:
            fcntl.flock(descriptor, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise UserError(f"{run}: another process is training this run folder; wait for it to finish, "
                            "or choose another --out") from None
        yield
    finally:
        os.close(descriptor)


def remove_stale_temporaries(run: Path) -> None:
    """Delete the temporaries a writer killed mid-write left of the run folder's files
    (mi_nerf.data.files.remove_stale_temporaries: those whose writer process is gone)."""
    for name in (CHECKPOINT, CONFIG, METRICS):
        files.remove_stale_temporaries(run / name)


def training_seconds(run: str | Path) -> float | None:
    """The training time in seconds the run logged last (validation and checkpoint writes
    excluded), or None when its metrics.jsonl has no such record."""
    logged = [record["seconds"] for record in read_metrics(run) if "seconds" in record]
    return logged[-1] if logged else None
