"""Training: batches of random rays, Adam with a learning-rate schedule, logs, checkpoints.

A run folder holds:
- ``config.json``: the resolved TrainConfig and the dataset it trains on;
- ``metrics.jsonl``: one JSON object a line, ``{"step", "loss", "psnr", "lr", "seconds"}``
  every ``log_every`` steps (``seconds``: training time so far, validation and checkpoint
  writes excluded, carried across a resume) and ``{"step", "val_psnr", ...}`` at each validation;
- ``checkpoint.npz``: parameters, Adam moments, the step and the pixel generator's state,
  written atomically every ``checkpoint_every`` steps and at the end.

Resuming loads the checkpoint and continues with exactly the state an uninterrupted run
would have: the same pixels are drawn (numpy generator state), the same jitter (a Dr.Jit
generator seeded by (seed, step)) and the same Adam moments.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from pathlib import Path

import drjit as dr
import numpy as np

from mi_nerf import backend, data, files, metrics, sizing
from mi_nerf.config import TrainConfig, learning_rate_at
from mi_nerf.errors import UserError
from mi_nerf.model import NeRFModel, colour_mse
from mi_nerf.rays import RayTable

CHECKPOINT = "checkpoint.npz"
CONFIG = "config.json"
METRICS = "metrics.jsonl"


@dataclasses.dataclass
class SceneBounds:
    """Scene box (2, 3) and the near/far range of t, from dataset.json or the cameras."""

    box: np.ndarray
    near: float
    far: float


def scene_bounds(root: str | Path, split: data.Split | None = None) -> SceneBounds:
    """The dataset's box and near/far, or, without dataset.json, a box around the origin
    of the size the cameras frame (radius = 0.6 x the smallest camera distance) of
    ``split`` (loaded from the train split when not given)."""
    info = data.read_info(root)
    if info is not None and "bounding_box" in info:
        return SceneBounds(np.asarray(info["bounding_box"], dtype=np.float64), float(info["near"]), float(info["far"]))
    if split is None:
        split = data.load_split(root, "train", with_depth=False)
    distances = np.linalg.norm(split.camera_to_world[:, :3, 3], axis=-1)
    half = 0.6 * float(distances.min()) / math.sqrt(3.0)
    return SceneBounds(np.array([[-half] * 3, [half] * 3]), 0.0, float(distances.max()) + 2.0 * half)


def build_model(config: TrainConfig, bounds: SceneBounds) -> NeRFModel:
    """A freshly initialised model for ``config`` over ``bounds``."""
    return NeRFModel(config, bounds.box[0], bounds.box[1], bounds.near, bounds.far)


class Trainer:
    """Owns the model, the optimizer, the ray table and the run folder."""

    def __init__(self, dataset: str | Path, run: str | Path, config: TrainConfig, progress: bool = True):
        self.dataset = Path(dataset)
        self.run = Path(run)
        self.config = config
        self.progress = progress
        self.train_split = data.load_split(self.dataset, "train", with_depth=False)
        self.bounds = scene_bounds(self.dataset, self.train_split)
        if config.size_to_scene:
            config = dataclasses.replace(config, **sizing.scene_sized_settings(
                self.bounds.box, self.train_split.camera_to_world, self.train_split.intrinsics, config.samples_fine > 0))
            self.config = config
        self.table = RayTable(self.train_split)
        self.validation = self._validation_split()
        self.validation_table = None if self.validation is None else RayTable(self.validation)
        self.model = build_model(config, self.bounds)
        self.optimizer = dr.opt.Adam(lr=config.learning_rate)
        self.optimizer.update(self.model.parameters())
        self.generator = np.random.default_rng(config.seed)
        self.step = 0
        self.trained_seconds = 0.0  # time spent in train_step, summed over every fit of this run
        self.samples_per_ray = 0.0
        self.evaluated_samples = (0, 0)  # samples the coarse and fine fields ran on in the last step

    def _validation_split(self):
        if self.config.validate_every == 0:
            return None
        try:
            split = data.load_split(self.dataset, "val", with_depth=False)
        except UserError:
            return None  # a dataset without val views: validation is skipped, as logged
        return data.first_views(split, self.config.validation_views)

    # ------------------------------------------------------------------ state

    def save_checkpoint(self) -> None:
        """Write parameters, Adam state, step and generator state atomically."""
        self.model.load_parameters(self.optimizer)  # the fields still hold the pre-step values
        arrays = {f"parameter/{name}": value for name, value in self.model.to_numpy().items()}
        for name, (_, _, _, (count, first, second, _)) in self.optimizer.state.items():
            arrays[f"adam_first/{name}"] = first.numpy()
            arrays[f"adam_second/{name}"] = second.numpy()
            arrays[f"adam_count/{name}"] = np.array(count.numpy(), dtype=np.uint32)
        if self.model.grid is not None:
            arrays["grid_density"] = self.model.grid.state()
        arrays["step"] = np.array(self.step)
        arrays["trained_seconds"] = np.array(self.trained_seconds)
        arrays["generator"] = np.array(json.dumps(self.generator.bit_generator.state))
        arrays["config"] = np.array(json.dumps(dataclasses.asdict(self.config)))
        broken = [key for key, value in arrays.items()
                  if key.startswith(("parameter/", "adam_")) and not np.all(np.isfinite(value))]
        if broken:  # a NaN gradient can leave the parameters NaN while the loss still looked finite
            raise UserError(f"training diverged: {broken[0]} is not finite at step {self.step}; the last good "
                            f"checkpoint ({self.run / CHECKPOINT}) is kept. Try a lower learning_rate.")
        with files.atomic_path(self.run / CHECKPOINT) as temporary:
            with open(temporary, "wb") as handle:
                np.savez(handle, **arrays)

    def initialise_from(self, path: str | Path) -> None:
        """Start from another run's parameters (step 0, fresh Adam and schedule).

        A SingleNeRF checkpoint loaded into a DoubleNeRF is copied into both the coarse and
        the fine field (the reference pipeline's third stage).
        """
        arrays = read_checkpoint(path)
        if self.model.fine is not None and not any(key.startswith("parameter/fine.") for key in arrays):
            arrays.update({key.replace("parameter/coarse.", "parameter/fine.", 1): value
                           for key, value in list(arrays.items()) if key.startswith("parameter/coarse.")})
        self.model.from_numpy(checkpoint_parameters(arrays, self.model, path))
        self.optimizer = dr.opt.Adam(lr=self.config.learning_rate)
        self.optimizer.update(self.model.parameters())

    def load_checkpoint(self, path: str | Path) -> None:
        """Restore the state written by :meth:`save_checkpoint`."""
        Float, UInt32, _, _ = backend.array_types()
        arrays = read_checkpoint(path)
        parameters = checkpoint_parameters(arrays, self.model, path)
        needed = ["step", "generator"] + [f"adam_{kind}/{name}" for name in parameters
                                          for kind in ("count", "first", "second")]
        missing = [key for key in needed if key not in arrays]
        if missing:
            raise UserError(f"{path}: checkpoint is incomplete (no {missing[0]!r})")
        self.model.from_numpy(parameters)
        self.optimizer = dr.opt.Adam(lr=self.config.learning_rate)
        self.optimizer.update(self.model.parameters())
        for name, (value, promoted, rate, _) in list(self.optimizer.state.items()):
            moments = (UInt32(arrays[f"adam_count/{name}"]), Float(arrays[f"adam_first/{name}"]),
                       Float(arrays[f"adam_second/{name}"]), None)
            self.optimizer.state[name] = (value, promoted, rate, moments)
        if self.model.grid is not None and "grid_density" in arrays:
            self.model.grid.load_state(arrays["grid_density"])
        self.step = int(arrays["step"])
        self.trained_seconds = float(arrays.get("trained_seconds", 0.0))
        self.generator.bit_generator.state = json.loads(str(arrays["generator"]))
        self._truncate_metrics()

    def _truncate_metrics(self) -> None:
        """Drop metrics.jsonl lines logged after the checkpoint (an interrupted run's tail),
        so the resumed run's lines follow on without duplicates."""
        if (self.run / METRICS).exists():
            kept = [record for record in read_metrics(self.run) if record.get("step", 0) <= self.step]
            files.write_text(self.run / METRICS, "".join(json.dumps(record) + "\n" for record in kept))

    # ------------------------------------------------------------------ steps

    def train_step(self):
        """One optimisation step; returns (loss, final-output MSE) as unevaluated Floats."""
        config = self.config
        batch = self.table.gather(self.table.draw(config.rays_per_step, self.generator, config.foreground_weight))
        self.model.load_parameters(self.optimizer)
        output = self.model(batch, rng=dr.rng(seed=config.seed * 1_000_003 + self.step))
        coarse_loss = colour_mse(output.coarse, batch.target)
        loss = coarse_loss if output.fine is None else coarse_loss + colour_mse(output.fine, batch.target)
        # A batch whose samples were all culled (empty space) has a loss without gradient.
        dr.backward(loss, flags=dr.ADFlag.Default | dr.ADFlag.AllowNoGrad)
        self.optimizer.set_learning_rate(learning_rate_at(config, self.step))
        self.optimizer.step()
        self.step += 1
        final_loss = coarse_loss if output.fine is None else colour_mse(output.fine, batch.target)
        self.evaluated_samples = (output.coarse_samples, output.fine_samples)
        self.samples_per_ray = sum(self.evaluated_samples) / config.rays_per_step
        self._update_grid()
        return dr.detach(loss), dr.detach(final_loss)

    def _update_grid(self) -> None:
        """Refresh the occupancy grid every grid_update_every steps after the warm-up, with
        jitter seeded by (seed, step) so a resumed run refreshes identically."""
        config, grid = self.config, self.model.grid
        if grid is None or self.step < config.grid_warmup or self.step % config.grid_update_every != 0:
            return
        self.model.load_parameters(self.optimizer)
        grid.update(self.model.density, np.random.default_rng([config.seed, self.step]))

    def validate(self) -> dict:
        """Mean PSNR of the model on the kept val views (images composited on white)."""
        from mi_nerf.evaluate import render_view

        self.model.load_parameters(self.optimizer)
        table = self.validation_table
        values = []
        for index in range(len(self.validation)):
            image = render_view(self.model, table, index, self.validation.intrinsics, self.config.chunk)
            values.append(metrics.psnr(image.colour, table.target_image(index, self.validation.intrinsics)))
        return {"step": self.step, "val_psnr": float(np.mean(values))}

    def _check_finite(self, loss: float) -> None:
        if not math.isfinite(loss):
            raise UserError(f"training diverged: the loss is {loss} at step {self.step}; the last good checkpoint "
                            f"({self.run / CHECKPOINT}) is kept. Try a lower learning_rate.")

    def fit(self) -> dict:
        """Train to ``config.iterations`` steps; returns the last logged metrics."""
        from tqdm import tqdm

        config = self.config
        self.run.mkdir(parents=True, exist_ok=True)
        for name in (CHECKPOINT, CONFIG, METRICS):  # temporaries of a writer that was killed mid-write
            for stale in self.run.glob(f".{name}.*.tmp{Path(name).suffix}"):
                stale.unlink(missing_ok=True)
        files.write_json(self.run / CONFIG, {"dataset": str(self.dataset.resolve()), **dataclasses.asdict(config)})
        log = open(self.run / METRICS, "a")
        last: dict = {}
        with log, tqdm(total=config.iterations, initial=self.step, desc="train", unit="step",
                       disable=not self.progress, dynamic_ncols=True) as progress:
            while self.step < config.iterations:
                start = time.perf_counter()
                loss, final_loss = self.train_step()
                dr.sync_thread()  # LLVM kernels run asynchronously: keep the progress bar honest
                self.trained_seconds += time.perf_counter() - start
                progress.update()
                if self.step % config.log_every == 0 or self.step == config.iterations:
                    loss_value = float(loss.array[0])
                    self._check_finite(loss_value)
                    last = {"step": self.step, "loss": loss_value, "psnr": metrics.psnr_from_mse(float(final_loss.array[0])),
                            "lr": learning_rate_at(config, self.step - 1), "samples_per_ray": self.samples_per_ray,
                            "seconds": self.trained_seconds}
                    log.write(json.dumps(last) + "\n")
                    log.flush()
                    progress.set_postfix(loss=f"{loss_value:.4f}", psnr=f"{last['psnr']:.2f}")
                if self.validation is not None and self.step % config.validate_every == 0:
                    result = self.validate()
                    log.write(json.dumps(result) + "\n")
                    log.flush()
                    progress.set_postfix(loss=f"{last.get('loss', math.nan):.4f}", val_psnr=f"{result['val_psnr']:.2f}")
                if self.step % config.checkpoint_every == 0 or self.step == config.iterations:
                    log.flush()
                    self.save_checkpoint()
        return last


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


def open_run(run: str | Path):
    """(config, dataset path) of an existing run folder, with clear errors."""
    run = Path(run)
    stored = files.read_json(run / CONFIG) if (run / CONFIG).exists() else None
    if stored is None or not (run / CHECKPOINT).exists():
        raise UserError(f"{run}: not a training run (needs {CONFIG} and {CHECKPOINT}); train one with mi-nerf train")
    dataset = stored.pop("dataset", None)
    if not isinstance(dataset, str):
        raise UserError(f"{run / CONFIG}: no 'dataset' path; is this a run folder written by mi-nerf train?")
    fields = {field.name for field in dataclasses.fields(TrainConfig)}
    return TrainConfig(**{key: value for key, value in stored.items() if key in fields}), Path(dataset)


def load_trained_model(run: str | Path) -> tuple[NeRFModel, TrainConfig, Path]:
    """The trained model of a run folder (for rendering and evaluation)."""
    config, dataset = open_run(run)
    model = build_model(config, scene_bounds(dataset))  # the train images only without dataset.json
    path = Path(run) / CHECKPOINT
    stored = read_checkpoint(path)
    model.from_numpy(checkpoint_parameters(stored, model, path))
    if model.grid is not None and "grid_density" in stored:
        model.grid.load_state(stored["grid_density"])
    return model, config, dataset


def read_checkpoint(path: str | Path) -> dict[str, np.ndarray]:
    """Every array of a checkpoint file, or a one-line UserError when it cannot be read."""
    try:
        with np.load(path) as stored:
            return {key: stored[key] for key in stored.files}
    except Exception as error:  # truncated or corrupt: EOFError, BadZipFile, ValueError, OSError, ...
        raise UserError(f"{path}: cannot read checkpoint ({files.first_line(error)})") from None


def checkpoint_parameters(arrays: dict, model: NeRFModel, path: str | Path) -> dict[str, np.ndarray]:
    """The model's parameters from checkpoint ``arrays``, checking the names and shapes."""
    parameters = {key.split("/", 1)[1]: value for key, value in arrays.items() if key.startswith("parameter/")}
    expected = {name: tuple(value.shape) for name, value in model.parameters().items()}
    if {name: tuple(value.shape) for name, value in parameters.items()} != expected:
        raise UserError(f"{path}: checkpoint parameters do not match this configuration")
    return parameters
