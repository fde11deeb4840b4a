"""Checkpoints: save, load, initialise from another run, and the trained model of a run folder.

A run folder's ``checkpoint.npz`` (mi_nerf.training.run_folder) holds:

- ``parameter/<name>``: every parameter of the model ('coarse.trunk.0.weight', ...);
- ``adam_count/<name>``, ``adam_first/<name>``, ``adam_second/<name>``: Adam's state;
- ``grid_density``: the occupancy grid's cell densities (when the model has a grid);
- ``step``, ``trained_seconds``, ``config`` (JSON);
- ``recent_batches``: int64 (K, 2), the (evaluated samples, rays) of the last K steps, which
  the samples-per-step rule draws the next step's rays from (mi_nerf.training.batch_size;
  absent in older checkpoints: an empty history).

Every randomness of a run derives from (seed, step) (mi_nerf.training.randomness), so the step is
all a resumed run needs to draw what an uninterrupted one would. Checkpoints are written
atomically and never with non-finite parameters.
"""

from __future__ import annotations

import json
from pathlib import Path

import drjit as dr
import numpy as np

from mi_nerf import backend
from mi_nerf.data import files
from mi_nerf import config as configuration
from mi_nerf.config import OptimisationConfig, TrainConfig
from mi_nerf.data.splits import scene_bounds
from mi_nerf.errors import UserError
from mi_nerf.model import NeRFModel
from mi_nerf.training import run_folder


def new_optimizer(model: NeRFModel, settings: OptimisationConfig) -> dr.opt.Adam:
    """A fresh Adam that owns every parameter of ``model``, at ``settings``' initial learning
    rate, second-moment decay and epsilon."""
    optimizer = dr.opt.Adam(lr=settings.learning_rate, beta_2=settings.adam_beta_2, epsilon=settings.adam_epsilon)
    optimizer.update(model.parameters())
    return optimizer


# --- Adam's state: the one place that knows drjit.opt's internals --------------------------
# Dr.Jit 1.5 keeps, per parameter, ``optimizer.state[name] = (value, promoted, lr, extra)``
# with Adam's ``extra = (t, m_t, v_t, cache)``: the step count (UInt32), the first and second
# moments (flat Float) and a cache that is rebuilt on demand (None is valid). A Dr.Jit upgrade
# that changes this layout only needs these two functions changed.


def adam_state(optimizer: dr.opt.Adam) -> dict[str, np.ndarray]:
    """Adam's step counts and moments as numpy arrays, keyed ``adam_{count,first,second}/name``."""
    arrays = {}
    for name, (_, _, _, (count, first, second, _)) in optimizer.state.items():
        arrays[f"adam_first/{name}"] = first.numpy()
        arrays[f"adam_second/{name}"] = second.numpy()
        arrays[f"adam_count/{name}"] = np.array(count.numpy(), dtype=np.uint32)
    return arrays


def restore_adam_state(optimizer: dr.opt.Adam, arrays: dict[str, np.ndarray]) -> None:
    """Put the moments written by :func:`adam_state` back into ``optimizer``."""
    for name, (value, promoted, rate, _) in list(optimizer.state.items()):
        moments = (backend.UInt32(arrays[f"adam_count/{name}"]), backend.Float(arrays[f"adam_first/{name}"]),
                   backend.Float(arrays[f"adam_second/{name}"]), None)
        optimizer.state[name] = (value, promoted, rate, moments)


# --- checkpoint files -----------------------------------------------------------------------


def save(path: str | Path, model: NeRFModel, optimizer: dr.opt.Adam, step: int, trained_seconds: float,
         config: TrainConfig, recent_batches: list[tuple[int, int]] = ()) -> None:
    """Write parameters, Adam state, grid, step, training time and the recent batches'
    (evaluated samples, rays) atomically.

    Refuses (UserError) to write non-finite parameters or moments: a NaN gradient can leave
    the parameters NaN while the logged loss still looked finite.
    """
    path = Path(path)
    model.load_parameters(optimizer)  # the fields may still hold the pre-step values
    arrays = {f"parameter/{name}": value for name, value in model.to_numpy().items()}
    arrays.update(adam_state(optimizer))
    if model.grid is not None:
        arrays["grid_density"] = model.grid.state()
    arrays["step"] = np.array(step)
    arrays["trained_seconds"] = np.array(trained_seconds)
    arrays["recent_batches"] = np.array(list(recent_batches), dtype=np.int64).reshape(-1, 2)
    arrays["config"] = np.array(json.dumps(configuration.as_dict(config)))
    broken = [key for key, value in arrays.items()
              if key.startswith(("parameter/", "adam_")) and not np.all(np.isfinite(value))]
    if broken:
        raise UserError(f"training diverged: {broken[0]} is not finite at step {step}; the last good "
                        f"checkpoint ({path}) is kept. Try a lower optimisation.learning_rate.")
    with files.atomic_path(path) as temporary:
        with open(temporary, "wb") as handle:
            np.savez(handle, **arrays)


def read(path: str | Path) -> dict[str, np.ndarray]:
    """Every array of a checkpoint file, or a one-line UserError when it cannot be read."""
    try:
        with np.load(path) as stored:
            return {key: stored[key] for key in stored.files}
    except Exception as error:  # truncated or corrupt: EOFError, BadZipFile, ValueError, OSError, ...
        raise UserError(f"{path}: cannot read checkpoint ({files.first_line(error)})") from None


def parameters_of(arrays: dict, model: NeRFModel, path: str | Path) -> dict[str, np.ndarray]:
    """The model's parameters from checkpoint ``arrays``, checking the names and shapes."""
    parameters = {key.split("/", 1)[1]: value for key, value in arrays.items() if key.startswith("parameter/")}
    expected = {name: tuple(value.shape) for name, value in model.parameters().items()}
    if {name: tuple(value.shape) for name, value in parameters.items()} != expected:
        raise UserError(f"{path}: checkpoint parameters do not match this configuration")
    return parameters


def load_into(path: str | Path, model: NeRFModel, optimizer: dr.opt.Adam
              ) -> tuple[int, float, list[tuple[int, int]]]:
    """Restore what :func:`save` wrote into ``model`` and ``optimizer`` (registered on it);
    returns (step, trained seconds, recent batches' (evaluated samples, rays))."""
    arrays = read(path)
    parameters = parameters_of(arrays, model, path)
    needed = ["step"] + [f"adam_{kind}/{name}" for name in parameters for kind in ("count", "first", "second")]
    missing = [key for key in needed if key not in arrays]
    if missing:
        raise UserError(f"{path}: checkpoint is incomplete (no {missing[0]!r})")
    model.from_numpy(parameters)
    optimizer.update(model.parameters())
    restore_adam_state(optimizer, arrays)
    _restore_grid(model, arrays)
    recent = [(int(samples), int(rays)) for samples, rays in arrays.get("recent_batches", np.zeros((0, 2)))]
    return int(arrays["step"]), float(arrays.get("trained_seconds", 0.0)), recent


def initialise_from(path: str | Path, model: NeRFModel) -> None:
    """Take another run's parameters (not its optimizer state, step or grid).

    A SingleNeRF checkpoint loaded into a DoubleNeRF is copied into both the coarse and the
    fine field (the reference pipeline's third stage).
    """
    arrays = read(path)
    if model.fine is not None and not any(key.startswith("parameter/fine.") for key in arrays):
        arrays.update({key.replace("parameter/coarse.", "parameter/fine.", 1): value
                       for key, value in list(arrays.items()) if key.startswith("parameter/coarse.")})
    model.from_numpy(parameters_of(arrays, model, path))


def _restore_grid(model: NeRFModel, arrays: dict) -> None:
    if model.grid is not None and "grid_density" in arrays:
        model.grid.load_state(arrays["grid_density"])


# --- the trained model of a run folder ------------------------------------------------------


def load_trained_model(run: str | Path) -> tuple[NeRFModel, TrainConfig, Path]:
    """The trained model of a run folder (for rendering and evaluation)."""
    config, dataset = run_folder.open_run(run)
    model = NeRFModel(config, scene_bounds(dataset))  # reads the train images only without dataset.json
    path = Path(run) / run_folder.CHECKPOINT
    arrays = read(path)
    model.from_numpy(parameters_of(arrays, model, path))
    _restore_grid(model, arrays)
    return model, config, dataset
