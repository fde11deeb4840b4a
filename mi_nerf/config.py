"""Training configuration: one flat dataclass, named presets, TOML files and ``--set`` overrides.

Precedence, lowest first: the dataclass defaults, the preset, the ``--config`` TOML file,
then each ``--set key=value``. Unknown keys and values of the wrong type are errors.
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass
from pathlib import Path

from mi_nerf.errors import UserError


@dataclass
class TrainConfig:
    """Everything that decides a training run (saved as ``config.json`` in the run folder)."""

    iterations: int = 2000
    """Optimisation steps."""
    field: str = "nerf"
    """'nerf' (the classic MLP on positional encoding) or 'hash' (hash grid + small MLPs,
    mi_nerf.hash_field; it uses width, direction_frequencies and the hash_* keys)."""
    hash_levels: int = 16
    """Hash grid: resolution levels."""
    hash_table_log2: int = 15
    """Hash grid: log2 of the table entries per level."""
    hash_base_resolution: int = 16
    """Hash grid: cells per side of the coarsest level."""
    hash_finest_resolution: int = 256
    """Hash grid: cells per side of the finest level."""
    rays_per_step: int = 1024
    """Rays (pixels) in each step's batch, drawn at random across all training images."""
    samples_coarse: int = 64
    """Stratified samples per ray for the coarse field (Ns of SingleNeRF, Nc of DoubleNeRF)."""
    samples_fine: int = 0
    """Importance samples per ray for the fine field (Nf); 0 trains a SingleNeRF."""
    depth: int = 8
    """Hidden layers of the MLP trunk."""
    width: int = 256
    """Units per hidden layer."""
    skip_layer: int = 4
    """Index of the trunk layer whose output is concatenated with the encoded position to
    form the next layer's input (4: the reference's skip into the 5th layer; -1: no skip)."""
    direction_width: int = 128
    """Units of the view-direction layer."""
    position_frequencies: int = 10
    """Positional-encoding frequencies L for points (0 = no encoding)."""
    direction_frequencies: int = 4
    """Positional-encoding frequencies L for view directions (0 = no encoding)."""
    density_activation: str = "relu"
    """'relu' or 'softplus'."""
    learning_rate: float = 5e-4
    """Initial Adam learning rate."""
    schedule: str = "step"
    """'step' (StepLR: lr * gamma ** floor(step / step_size)), 'exponential'
    (lr * gamma ** (step / step_size)) or 'constant'."""
    gamma: float = 0.9
    """Decay factor of the schedule."""
    step_size: int = 1000
    """Steps per decay of the schedule."""
    foreground_weight: float = 1.0
    """How much likelier a non-background pixel (alpha > 0) is to be drawn; 1 = uniform,
    2 = the reference's data augmentation."""
    grid_resolution: int = 0
    """Cells per side of the occupancy grid over the scene box (0 = no grid, every sample
    is evaluated)."""
    grid_update_every: int = 16
    """Steps between occupancy-grid refreshes."""
    grid_warmup: int = 256
    """Steps before the first refresh; until then every cell counts as occupied."""
    grid_threshold: float = 0.01
    """Opacity that an interval of the coarse sample spacing (box diagonal / samples_coarse)
    must exceed in a cell for the cell to count as occupied."""
    grid_decay: float = 0.95
    """Decay of each cell's running maximum density at every refresh."""
    termination_threshold: float = 0.0
    """Transmittance below which a ray counts as opaque: fine samples behind the point where
    the coarse pass reaches it are not evaluated (0 = off)."""
    deterministic: bool = False
    """Bitwise-reproducible training of the 'nerf' field with the same seed on one backend
    (MLP biases added by a matrix product, mi_nerf.field.affine; a few percent slower).
    The 'hash' field's table gradient is an atomic scatter-add and stays reproducible only
    to rounding."""
    size_to_scene: bool = False
    """Replace position_frequencies, samples_coarse, samples_fine (when > 0) and
    hash_finest_resolution by the values mi_nerf.sizing derives from the scene box and the
    pixel footprint (the finest detail the images can resolve)."""
    seed: int = 0
    """Seeds the initialisation, the pixel draws and the sample jitter."""
    log_every: int = 50
    """Steps between lines of metrics.jsonl (loss and training PSNR)."""
    validate_every: int = 500
    """Steps between validation PSNRs on the val split (0 = never)."""
    validation_views: int = 2
    """Val views rendered at each validation."""
    checkpoint_every: int = 500
    """Steps between checkpoints (one is always written at the end)."""
    chunk: int = 8192
    """Rays per chunk when rendering whole images (bounds memory)."""


PRESETS: dict[str, dict] = {
    "seed-single": dict(iterations=10000, rays_per_step=4096, samples_coarse=256, samples_fine=0,
                        learning_rate=5e-4, schedule="step", gamma=0.9, step_size=1000),
    "seed-double": dict(iterations=50000, rays_per_step=4096, samples_coarse=96, samples_fine=128,
                        learning_rate=5e-4, schedule="step", gamma=0.9, step_size=1000),
    "cpu": dict(iterations=900, rays_per_step=512, samples_coarse=32, samples_fine=64, depth=4, width=128,
                skip_layer=2, direction_width=64, position_frequencies=8, direction_frequencies=4,
                learning_rate=2e-3, schedule="exponential", gamma=0.1, step_size=900,
                validate_every=300, validation_views=1, checkpoint_every=300),
    "fast": dict(iterations=3000, field="hash", width=64, direction_frequencies=4, rays_per_step=1024,
                 samples_coarse=128, samples_fine=0, grid_resolution=64, grid_warmup=100, grid_update_every=16,
                 learning_rate=1e-2, schedule="exponential", gamma=0.1, step_size=3000,
                 validate_every=500, validation_views=1, checkpoint_every=500),
    "tiny": dict(iterations=60, rays_per_step=256, samples_coarse=16, samples_fine=0, depth=2, width=32,
                 skip_layer=0, direction_width=16, position_frequencies=4, direction_frequencies=2,
                 learning_rate=5e-3, schedule="constant", log_every=10, validate_every=30,
                 validation_views=1, checkpoint_every=30, chunk=1024),
}
PRESET_DESCRIPTIONS = {
    "seed-single": "the reference SingleNeRF: 8x256, Ns = 256, 4096 rays, lr 5e-4, StepLR 0.9 / 1000 (GPU)",
    "seed-double": "the reference DoubleNeRF: 8x256, (Nc, Nf) = (96, 128), 4096 rays, lr 5e-4, StepLR 0.9 / 1000 (GPU)",
    "cpu": "a DoubleNeRF sized for 2 CPU cores: 4x128, (32, 64) samples, 512 rays, about ten minutes",
    "fast": "hash grid (16 levels, 2^15 entries) + 64-wide MLPs, 128 samples per ray culled by a 64^3 occupancy grid",
    "tiny": "a seconds-long SingleNeRF for tests",
}


def _field_types() -> dict[str, type]:
    return {field.name: type(field.default) for field in dataclasses.fields(TrainConfig)}


def _coerce(key: str, value, source: str):
    expected = _field_types()[key]
    if expected is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if type(value) is not expected:
        raise UserError(f"{source}: {key} must be {expected.__name__}, got {value!r}")
    return value


def _parse_text(key: str, text: str):
    expected = _field_types()[key]
    if expected is bool:
        if text.lower() not in ("true", "false", "1", "0", "yes", "no"):
            raise UserError(f"--set {key}={text}: {key} must be true or false")
        return text.lower() in ("true", "1", "yes")
    try:
        if expected is int:
            return int(text)
        if expected is float:
            return float(text)
    except ValueError:
        raise UserError(f"--set {key}={text}: {key} must be {expected.__name__}") from None
    return text


def _apply(values: dict, changes: dict, source: str) -> None:
    known = _field_types()
    for key, value in changes.items():
        if key not in known:
            raise UserError(f"{source}: unknown config key {key!r}; known keys: {', '.join(known)}")
        values[key] = _coerce(key, value, source)


def resolve(preset: str | None = None, config_file: str | None = None, overrides: list[str] = ()) -> TrainConfig:
    """Build a validated TrainConfig from a preset name, a TOML file and 'key=value' strings."""
    values = dataclasses.asdict(TrainConfig())
    if preset is not None:
        if preset not in PRESETS:
            raise UserError(f"unknown preset {preset!r}; choose one of: {', '.join(PRESETS)}")
        _apply(values, PRESETS[preset], f"preset {preset}")
    if config_file is not None:
        path = Path(config_file)
        try:
            table = tomllib.loads(path.read_text())
        except FileNotFoundError:
            raise UserError(f"{path}: config file not found") from None
        except (OSError, UnicodeDecodeError) as error:
            raise UserError(f"{path}: cannot read config file ({error.__class__.__name__})") from None
        except tomllib.TOMLDecodeError as error:
            raise UserError(f"{path}: not valid TOML ({error})") from None
        _apply(values, table, str(path))
    for item in overrides:
        key, separator, text = item.partition("=")
        if not separator:
            raise UserError(f"--set {item}: expected key=value")
        key = key.strip()
        if key not in _field_types():
            _apply(values, {key: text}, f"--set {item}")
        values[key] = _parse_text(key, text.strip())
    config = TrainConfig(**values)
    validate(config)
    return config


def validate(config: TrainConfig) -> None:
    """Refuse values that make no sense, naming the key."""
    positive = ("iterations", "rays_per_step", "samples_coarse", "depth", "width", "direction_width",
                "step_size", "log_every", "checkpoint_every", "chunk", "validation_views")
    for key in positive:
        if getattr(config, key) <= 0:
            raise UserError(f"config: {key} must be positive, got {getattr(config, key)}")
    for key in ("samples_fine", "position_frequencies", "direction_frequencies", "validate_every",
                "grid_resolution", "grid_warmup"):
        if getattr(config, key) < 0:
            raise UserError(f"config: {key} must be zero or positive, got {getattr(config, key)}")
    if not -1 <= config.skip_layer < config.depth - 1:
        raise UserError(f"config: skip_layer must be -1 (none) or in [0, depth - 2], got {config.skip_layer}")
    if config.grid_update_every <= 0:
        raise UserError(f"config: grid_update_every must be positive, got {config.grid_update_every}")
    if not 0 <= config.grid_threshold < 1 or not 0 < config.grid_decay <= 1:
        raise UserError("config: grid_threshold must be in [0, 1) and grid_decay in (0, 1]")
    if not 0 <= config.termination_threshold < 1:
        raise UserError(f"config: termination_threshold must be in [0, 1), got {config.termination_threshold}")
    if not config.learning_rate > 0:
        raise UserError(f"config: learning_rate must be positive, got {config.learning_rate}")
    if not 0 < config.gamma <= 1:
        raise UserError(f"config: gamma must be in (0, 1], got {config.gamma}")
    if not config.foreground_weight >= 1:
        raise UserError(f"config: foreground_weight must be >= 1, got {config.foreground_weight}")
    if config.schedule not in ("step", "exponential", "constant"):
        raise UserError(f"config: schedule must be step, exponential or constant, got {config.schedule!r}")
    if config.field not in ("nerf", "hash"):
        raise UserError(f"config: field must be nerf or hash, got {config.field!r}")
    if config.field == "hash" and not (1 <= config.hash_levels and 10 <= config.hash_table_log2 <= 24
                                       and 2 <= config.hash_base_resolution <= config.hash_finest_resolution):
        raise UserError("config: need hash_levels >= 1, 10 <= hash_table_log2 <= 24 and "
                        "2 <= hash_base_resolution <= hash_finest_resolution")
    if config.density_activation not in ("relu", "softplus"):
        raise UserError(f"config: density_activation must be relu or softplus, got {config.density_activation!r}")


def learning_rate_at(config: TrainConfig, step: int) -> float:
    """The scheduled learning rate (a Python float) at 0-based ``step``."""
    if config.schedule == "step":
        return config.learning_rate * config.gamma ** (step // config.step_size)
    if config.schedule == "exponential":
        return config.learning_rate * config.gamma ** (step / config.step_size)
    return config.learning_rate
