"""Training configuration: a nested, frozen dataclass, named presets, TOML files and ``--set``.

    TrainConfig
      field         MLPFieldConfig | HashFieldConfig | SDFFieldConfig   (``kind``: 'mlp', 'hash' or 'sdf')
      sampling      SamplingConfig       rays per step, samples per ray, occupancy grid, ...
      optimisation  OptimisationConfig   iterations, Adam's learning rate and its schedule, memory
      loss          LossConfig           the weights of the named loss terms, random backgrounds
      logging       LoggingConfig        metrics, validation and checkpoint intervals
      seed, deterministic, chunk

Precedence, lowest first: the dataclass defaults, the preset, the ``--config`` TOML file
(tables ``[field]``, ``[sampling]``, ...), then each ``--set group.key=value``. Setting
``field.kind`` replaces the whole field group by the defaults of that kind, so it comes
before the field's other keys. Unknown keys, keys that do not apply to the chosen field and
values of the wrong type are errors that name the key.

The presets live in mi_nerf.config.presets. Run folders written before the config was
nested (a flat ``config.json`` with ``depth``, ``gamma``, ``step_size``, ``hash_*``, ``field
= 'nerf' | 'hash'``) still load: :func:`from_dict` maps the old names (mi_nerf.config.legacy).

This module imports no Dr.Jit: the CLI reads it before choosing a backend.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

from mi_nerf.config import legacy, presets
from mi_nerf.errors import UserError


def _check(condition: bool, key: str, requirement: str, value) -> None:
    """Raise ``config: KEY must REQUIREMENT, got VALUE`` unless ``condition``."""
    if not condition:
        raise UserError(f"config: {key} must {requirement}, got {value!r}")


def _positive(group: str, instance, *keys: str) -> None:
    for key in keys:
        _check(getattr(instance, key) > 0, f"{group}.{key}", "be positive", getattr(instance, key))


def _non_negative(group: str, instance, *keys: str) -> None:
    for key in keys:
        _check(getattr(instance, key) >= 0, f"{group}.{key}", "be zero or positive", getattr(instance, key))


@dataclass(frozen=True)
class MLPFieldConfig:
    """The classic NeRF MLP (mi_nerf.fields.mlp_field): a trunk on the encoded position, a density
    head and a view-direction branch."""

    kind: ClassVar[str] = "mlp"
    mlp_depth: int = 8
    """Hidden layers of the MLP trunk."""
    width: int = 256
    """Units per hidden layer of the trunk (and of the feature handed to the colour branch)."""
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
    """'relu' (NeRF) or 'softplus' (smooth, never has a dead zero-gradient region)."""
    density_bias: float = 0.1
    """Initial bias of the density output before its activation, in 1 / scene unit; a small
    positive value keeps the ReLU of most samples alive at the start."""
    view_dependent: bool = True
    """Whether the colour sees the view direction; False: a diffuse-only colour head (the
    direction layer reads the feature alone), which cannot fake shading with view-dependent
    colour."""

    def __post_init__(self):
        _positive("field", self, "mlp_depth", "width", "direction_width")
        _non_negative("field", self, "position_frequencies", "direction_frequencies")
        _check(-1 <= self.skip_layer < self.mlp_depth - 1, "field.skip_layer",
               "be -1 (none) or in [0, mlp_depth - 2]", self.skip_layer)
        _check(self.density_activation in ("relu", "softplus"), "field.density_activation",
               "be relu or softplus", self.density_activation)


@dataclass(frozen=True)
class HashFieldConfig:
    """A multiresolution hash grid and two small MLPs (mi_nerf.fields.hash_field, instant-ngp)."""

    kind: ClassVar[str] = "hash"
    levels: int = 16
    """Resolution levels of the hash grid."""
    features_per_level: int = 2
    """Features stored per grid vertex and level."""
    table_size_log2: int = 15
    """log2 of the table entries per level (2^15-2^17 keep the CPU gradient buffer cheap)."""
    base_resolution: int = 16
    """Cells per side of the coarsest level."""
    finest_resolution: int = 256
    """Cells per side of the finest level."""
    hidden_width: int = 64
    """Units of the density MLP's hidden layer."""
    geometry_features: int = 15
    """Features handed from the density MLP to the colour MLP."""
    colour_width: int = 64
    """Units of the colour MLP's two hidden layers."""
    direction_frequencies: int = 4
    """Positional-encoding frequencies of the view direction."""
    view_dependent: bool = True
    """Whether the colour MLP sees the view direction; False: a diffuse-only colour head."""

    def __post_init__(self):
        _positive("field", self, "levels", "features_per_level", "hidden_width", "geometry_features", "colour_width")
        _non_negative("field", self, "direction_frequencies")
        _check(10 <= self.table_size_log2 <= 24, "field.table_size_log2", "be in [10, 24]", self.table_size_log2)
        _check(2 <= self.base_resolution <= self.finest_resolution, "field.base_resolution",
               "be in [2, finest_resolution]", self.base_resolution)

    @property
    def grid_features(self) -> int:
        """levels x features_per_level."""
        return self.levels * self.features_per_level

    @property
    def per_level_scale(self) -> float:
        """Growth factor b of the resolution per level: finest = base * b^(levels - 1)."""
        if self.levels == 1:
            return 1.0
        return math.exp(math.log(self.finest_resolution / self.base_resolution) / (self.levels - 1))


@dataclass(frozen=True)
class SDFFieldConfig(HashFieldConfig):
    """A surface field (mi_nerf.fields.sdf_field, NeuS on a hash grid): the hash grid and
    the small MLP of 'hash' give a signed distance f (box-normalised units) and geometry
    features; the colour MLP sees (features, normal, view direction). The renderer gets
    NeuS's interval opacities instead of densities; the occupancy grid
    (sampling.grid_resolution) keeps the cells its surface may cross
    (mi_nerf.fields.sdf_field.cell_opacity), and a single field renders packed."""

    kind: ClassVar[str] = "sdf"
    sphere_radius: float = 0.5
    """Radius of the sphere whose SDF the field starts as (geometric initialisation), in
    box-normalised units (the box is [-1, 1]^3)."""
    initial_sharpness: float = 0.3
    """Initial value v_0 of the learnt sharpness variable v, s = exp(10 v) (NeuS: 0.3,
    s = 20 per box-normalised unit)."""
    cos_anneal_steps: int = 500
    """Steps over which NeuS's cos-annealing ratio grows linearly from 0 to 1 (0: 1 from
    the start); the ratio is 1 when rendering."""
    gradient_step: float = 1.0
    """Step h of the finite differences of f (normals, eikonal and curvature terms), in cells
    of the hash grid's finest level (Neuralangelo: one cell)."""
    initial_levels: int = 0
    """Coarse-to-fine training (Neuralangelo): the hash levels active at step 0 (0 = all of
    them from the start); one more becomes active every ``level_every`` steps, and the
    finite-difference step h follows the finest active level. An inactive level's features
    are masked to 0 in training, so its weights stay 0 and rendering, which uses every
    level, sees the same f."""
    level_every: int = 100
    """Steps between two level activations of the coarse-to-fine schedule."""
    differences: str = "central"
    """How grad f is estimated: 'central' (f at the sample and its six neighbours x +- h e_k,
    seven geometry evaluations a sample; gives the Laplacian for loss.curvature_weight) or
    'tetrahedral' (four, at x + h v_k for the tetrahedron's corners v_k: 43% fewer, but first
    order, off by h times the mixed second derivatives; f and the geometry features are then
    those of the four points' mean hidden layer, which differs from the point's by about
    h^2 / 2 of the Laplacian; no curvature term)."""

    def __post_init__(self):
        super().__post_init__()
        _check(0 < self.sphere_radius < 1, "field.sphere_radius", "be in (0, 1)", self.sphere_radius)
        _check(math.isfinite(self.initial_sharpness), "field.initial_sharpness", "be finite", self.initial_sharpness)
        _non_negative("field", self, "cos_anneal_steps")
        _positive("field", self, "gradient_step", "level_every")
        _check(0 <= self.initial_levels <= self.levels, "field.initial_levels", f"be in [0, levels = {self.levels}]",
               self.initial_levels)
        _check(self.differences in ("central", "tetrahedral"), "field.differences", "be central or tetrahedral",
               self.differences)


FIELD_KINDS: dict[str, type] = {"mlp": MLPFieldConfig, "hash": HashFieldConfig, "sdf": SDFFieldConfig}
FieldConfig = MLPFieldConfig | HashFieldConfig | SDFFieldConfig


@dataclass(frozen=True)
class SamplingConfig:
    """Which rays a step trains on and where along them the field is evaluated."""

    rays_per_step: int = 1024
    """Rays (pixels) in each step's batch, drawn at random across all training images (with
    samples_per_step: the first step's)."""
    samples_per_step: int = 0
    """Samples a step should evaluate (instant-ngp's batch rule; 0 = off, every step draws
    rays_per_step rays). The first 16 steps draw rays_per_step rays; then every 16 steps
    the ray count becomes R = clamp(bucket(round(samples_per_step / s)), min_rays_per_step,
    max_rays_per_step), s = evaluated samples / rays summed over the last 16 steps, bucket
    = the next of four sizes per doubling (mi_nerf.training.batch_size)."""
    min_rays_per_step: int = 128
    """The fewest rays the samples_per_step rule draws in a step."""
    max_rays_per_step: int = 16384
    """The most rays the samples_per_step rule draws in a step (the memory plan sizes a step
    by it)."""
    samples_coarse: int = 64
    """Stratified samples per ray for the coarse field (Ns of SingleNeRF, Nc of DoubleNeRF)."""
    samples_fine: int = 0
    """Importance samples per ray for the fine field (Nf); 0 trains a SingleNeRF."""
    foreground_weight: float = 1.0
    """How much likelier a non-background pixel (alpha > 0) is to be drawn; 1 = uniform,
    2 = the reference's data augmentation."""
    grid_resolution: int = 0
    """Cells per side of the occupancy grid over the scene box (0 = no grid, every sample
    is evaluated). Ignored by the 'sdf' field for now (no grid is built)."""
    grid_update_every: int = 16
    """Steps between occupancy-grid refreshes."""
    grid_warmup: int = 256
    """Steps before the first refresh; until then every cell counts as occupied."""
    warmup_samples: int = 0
    """Stratified samples per ray for the coarse field in training steps before the grid's
    first refresh, when every cell counts as occupied and each ray evaluates all its samples
    in the box (0 = samples_coarse; the smaller of the two is used). Renders, and every step
    after the first refresh, take samples_coarse."""
    grid_threshold: float = 0.01
    """Opacity that an interval of the coarse sample spacing (box diagonal / samples_coarse)
    must exceed in a cell for the cell to count as occupied."""
    grid_decay: float = 0.95
    """Decay of each cell's running maximum density at every refresh."""
    termination_threshold: float = 0.0
    """Transmittance below which a ray counts as opaque and stops (0 = off): a coarse + fine
    model skips the fine samples behind the point where the coarse pass reaches it; a
    single-field model marches its samples in segments of segment_samples and stops
    evaluating a ray once its transmittance is below the threshold."""
    packed: bool = True
    """Train a single-field model on its kept samples only, in flat per-ray runs
    (mi_nerf.rendering.packed); false: composite the dense (R, S) layout, zeros at the culled
    samples, as a coarse + fine model always does. Both give the same loss and gradients
    to float rounding. With termination_threshold > 0 the dense layout measured faster
    (a `surface` step 1.24x)."""
    segment_samples: int = 8
    """Kept samples per ray in the first segment of a single-pass march (each next segment
    twice the last): training's with termination_threshold, rendering's with render_threshold."""
    render_threshold: float = 1e-4
    """Rendering a single-field model (no gradients, mi_nerf.rendering.march): transmittance below which
    a ray stops, and weight below which a sample's colour is not evaluated (0 = the full
    evaluation). Each skipped sample would have had weight below it."""
    size_to_scene: bool = False
    """Replace field.position_frequencies (MLP) or field.finest_resolution and
    field.table_size_log2 (hash), samples_coarse and samples_fine (when > 0) by the values
    mi_nerf.training.sizing derives from the scene box and the pixel footprint (the finest detail the
    images can resolve)."""

    def __post_init__(self):
        _positive("sampling", self, "rays_per_step", "samples_coarse", "grid_update_every", "segment_samples",
                  "min_rays_per_step")
        _non_negative("sampling", self, "samples_fine", "grid_resolution", "grid_warmup", "samples_per_step",
                      "warmup_samples")
        _check(self.max_rays_per_step >= self.min_rays_per_step, "sampling.max_rays_per_step",
               f"be at least sampling.min_rays_per_step ({self.min_rays_per_step})", self.max_rays_per_step)
        _check(self.foreground_weight >= 1, "sampling.foreground_weight", "be >= 1", self.foreground_weight)
        _check(0 <= self.grid_threshold < 1, "sampling.grid_threshold", "be in [0, 1)", self.grid_threshold)
        _check(0 < self.grid_decay <= 1, "sampling.grid_decay", "be in (0, 1]", self.grid_decay)
        _check(0 <= self.termination_threshold < 1, "sampling.termination_threshold", "be in [0, 1)",
               self.termination_threshold)
        _check(0 <= self.render_threshold < 1, "sampling.render_threshold", "be in [0, 1)", self.render_threshold)

    @property
    def largest_batch(self) -> int:
        """The most rays a step may draw: max_rays_per_step under the samples_per_step rule,
        else rays_per_step (the memory plan sizes a step by it)."""
        return self.max_rays_per_step if self.samples_per_step else self.rays_per_step


SCHEDULES = ("step", "exponential", "constant")


@dataclass(frozen=True)
class OptimisationConfig:
    """Adam, its learning-rate schedule, and the memory a step may use."""

    iterations: int = 2000
    """Optimisation steps."""
    learning_rate: float = 5e-4
    """Initial Adam learning rate."""
    schedule: str = "step"
    """'step' (StepLR: learning_rate * lr_decay ** floor(step / decay_steps)), 'exponential'
    (learning_rate * lr_decay ** (step / decay_steps)) or 'constant'."""
    lr_decay: float = 0.9
    """Decay factor of the schedule per decay_steps steps."""
    decay_steps: int = 1000
    """Steps per decay of the schedule."""
    adam_beta_2: float = 0.999
    """Adam's second-moment decay (instant-ngp: 0.99)."""
    adam_epsilon: float = 1e-8
    """Adam's epsilon in m / (sqrt(v) + epsilon) (instant-ngp: 1e-15)."""
    memory_budget_gb: float = 0.0
    """Memory one training step (and one render chunk) may use for its activations, in GB
    (10^9 bytes); a step whose estimate exceeds it is split into micro-batches whose
    gradients are summed into one optimizer step. 0 = automatic: half the machine's
    physical memory."""

    def __post_init__(self):
        _positive("optimisation", self, "iterations", "decay_steps")
        _check(self.learning_rate > 0, "optimisation.learning_rate", "be positive", self.learning_rate)
        _check(self.schedule in SCHEDULES, "optimisation.schedule", "be step, exponential or constant",
               self.schedule)
        _check(0 < self.lr_decay <= 1, "optimisation.lr_decay", "be in (0, 1]", self.lr_decay)
        _check(0 <= self.adam_beta_2 < 1, "optimisation.adam_beta_2", "be in [0, 1)", self.adam_beta_2)
        _check(self.adam_epsilon > 0, "optimisation.adam_epsilon", "be positive", self.adam_epsilon)
        _check(self.memory_budget_gb >= 0, "optimisation.memory_budget_gb", "be zero (automatic) or positive",
               self.memory_budget_gb)


@dataclass(frozen=True)
class LossConfig:
    """The loss of a step: the sum of the model's named terms times these weights
    (mi_nerf.model.NeRFModel.get_loss_dict)."""

    coarse_weight: float = 1.0
    """Weight of the coarse pass's colour MSE in a coarse + fine model (the reference: 1)."""
    random_background: bool = True
    """On training images with an alpha channel, composite each ray's target and prediction
    over a random colour b ~ U[0, 1]^3 instead of white (instant-ngp): target c a + (1 - a) b,
    prediction C + (1 - A)(b - 1). White no longer hides a translucent object, so the field
    must become opaque where the object is. Validation, eval and render stay on white."""
    opacity_weight: float = 0.0
    """Weight of the opacity term, mean (A - alpha)^2 of the final pass's accumulated opacity
    against the target alpha."""
    distortion_weight: float = 0.0
    """Weight of mip-NeRF 360's distortion loss of the final pass's weights, with t
    normalised by the scene box's diagonal (mi_nerf.losses.distortion), at the first step."""
    distortion_decay: float = 1.0
    """Factor the distortion weight is multiplied by over the whole run, decaying
    exponentially: weight x distortion_decay^(step / iterations) (1 = constant). A strong
    weight early pulls the field into a surface; a weak one late lets the colour fit."""
    eikonal_weight: float = 0.001
    """Weight of the eikonal term of an 'sdf' field, mean (|grad f| - 1)^2 over the step's
    evaluated samples, grad f by the field's finite differences (mi_nerf.losses.eikonal_residuals;
    other fields have no such term). Beside the colour term's mean squared error (NeuS weighs
    0.1 against an L1 colour loss, whose gradient is 1 / (2 e) times larger at an error e)
    0.1 holds the surface blurred: on blocks at 100 px, 1000 steps, 0.1 / 0.02 / 0.005 / 0.001
    / 0.0003 gave 24.7 / 27.5 / 29.0 / 30.1 / 30.0 dB test PSNR, depth AbsRel 1.75 / 1.07 /
    0.90 / 0.78 / 0.86%, 60.9 / 74.3 / 79.3 / 79.8 / 79.7% of the mask within 1% and opacity
    0.953 / 0.964 / 0.976 / 0.975 / 0.978 in it (docs/measurements.md, "The eikonal weight")."""
    curvature_weight: float = 0.0
    """Weight of Neuralangelo's curvature term of an 'sdf' field, mean |laplacian f| over
    the step's evaluated samples, from the same finite differences
    (mi_nerf.losses.curvature_residuals)."""

    def __post_init__(self):
        _non_negative("loss", self, "coarse_weight", "opacity_weight", "distortion_weight", "eikonal_weight",
                      "curvature_weight")
        _check(0 < self.distortion_decay <= 1, "loss.distortion_decay", "be in (0, 1]", self.distortion_decay)


@dataclass(frozen=True)
class LoggingConfig:
    """What a run writes into its folder (mi_nerf.training.run_folder), and how often; every
    interval counts optimisation steps."""

    log_every: int = 50
    """Steps between lines of metrics.jsonl (loss and training PSNR)."""
    validate_every: int = 500
    """Steps between validation PSNRs on the val split (0 = never); the time they take is not
    counted as training time."""
    validation_views: int = 2
    """Val views rendered at each validation."""
    checkpoint_every: int = 500
    """Steps between checkpoints (one is always written at the end)."""

    def __post_init__(self):
        _positive("logging", self, "log_every", "validation_views", "checkpoint_every")
        _non_negative("logging", self, "validate_every")


@dataclass(frozen=True)
class TrainConfig:
    """Everything that decides a training run (saved as ``config.json`` in the run folder)."""

    field: FieldConfig = dataclasses.field(default_factory=MLPFieldConfig)
    """The radiance field: ``kind = 'mlp'`` (MLPFieldConfig), ``'hash'`` (HashFieldConfig) or
    ``'sdf'`` (SDFFieldConfig)."""
    sampling: SamplingConfig = dataclasses.field(default_factory=SamplingConfig)
    optimisation: OptimisationConfig = dataclasses.field(default_factory=OptimisationConfig)
    loss: LossConfig = dataclasses.field(default_factory=LossConfig)
    logging: LoggingConfig = dataclasses.field(default_factory=LoggingConfig)
    seed: int = 0
    """Seeds the initialisation and every random draw of the run (mi_nerf.training.randomness)."""
    deterministic: bool = False
    """Bitwise-reproducible training of the 'mlp' field with the same seed on one backend
    (MLP biases added by a matrix product, mi_nerf.fields.layers.affine; 10-25% slower).
    The 'hash' field's table gradient is an atomic scatter-add and stays reproducible only
    to rounding."""
    chunk: int = 131072
    """Rays per chunk when rendering whole images (bounds memory; mi_nerf.memory lowers it to
    what the budget allows). Every chunk pays fixed costs: an 800 px view took 10.6 s in
    chunks of 8,192 rays and 4.4 s in chunks of 131,072 (scripts/bench/render_speed.py)."""

    def __post_init__(self):
        _check(self.chunk > 0, "chunk", "be positive", self.chunk)
        if self.loss.curvature_weight > 0 and getattr(self.field, "differences", "central") != "central":
            raise UserError(f"config: loss.curvature_weight = {self.loss.curvature_weight} needs the Laplacian of "
                            "central differences; set field.differences = 'central' or the weight to 0")

    @property
    def double(self) -> bool:
        """A coarse + fine model (the reference's DoubleNeRF)."""
        return self.sampling.samples_fine > 0


GROUPS: dict[str, type] = {"sampling": SamplingConfig, "optimisation": OptimisationConfig, "loss": LossConfig,
                           "logging": LoggingConfig}
TOP_LEVEL = ("seed", "deterministic", "chunk")


# --------------------------------------------------------------------------- keys and values


def _keys(kind: type) -> dict[str, type]:
    """Key -> Python type of a config dataclass's fields (from their defaults)."""
    return {item.name: type(item.default) for item in dataclasses.fields(kind)}


def _known(group: str, values: dict) -> dict[str, type]:
    if group == "field":
        return {"kind": str, **_keys(FIELD_KINDS[values["field"]["kind"]])}
    return _keys(GROUPS[group])


def _coerce(key: str, expected: type, value, source: str):
    if expected is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if type(value) is not expected:
        raise UserError(f"{source}: {key} must be {expected.__name__}, got {value!r}")
    return value


def _parse_text(key: str, expected: type, text: str, source: str):
    """A ``--set`` value's text as the key's type."""
    if expected is bool:
        if text.lower() not in ("true", "false", "1", "0", "yes", "no"):
            raise UserError(f"{source}: {key} must be true or false")
        return text.lower() in ("true", "1", "yes")
    try:
        if expected is int:
            return int(text)
        if expected is float:
            return float(text)
    except ValueError:
        raise UserError(f"{source}: {key} must be {expected.__name__}") from None
    return text


def _suggestion(name: str) -> str:
    """Where a bare or old key name lives now, as a hint for an error message."""
    if name in legacy.LEGACY_NAMES:
        group, key = legacy.LEGACY_NAMES[name]
        return f"; did you mean {group}.{key}?"
    for group in ("field", *GROUPS):
        kinds = FIELD_KINDS.values() if group == "field" else [GROUPS[group]]
        if any(name in _keys(kind) for kind in kinds):
            return f"; did you mean {group}.{name}?"
    return ""


def _unknown(name: str, source: str) -> UserError:
    groups = ", ".join(["field", *GROUPS, *TOP_LEVEL])
    return UserError(f"{source}: unknown config key {name!r}{_suggestion(name)} (keys are group.key with the "
                     f"groups and top-level keys {groups})")


def _set(values: dict, path: str, value, source: str, from_text: bool = False) -> None:
    """Set ``values[group][key]`` (or a top-level key) from ``path`` = 'group.key' or 'key'."""
    group, _, key = path.rpartition(".")
    if not group:
        if key in ("field", "kind"):  # --set field=hash: choose the field's kind
            group, key = "field", "kind"
        elif key not in TOP_LEVEL:
            raise _unknown(key, source)
    if group:
        if group != "field" and group not in GROUPS:
            raise _unknown(path, source)
        known = _known(group, values)
        if key not in known:
            if group == "field" and any(key in _keys(kind) for kind in FIELD_KINDS.values()):
                kind = values["field"]["kind"]
                raise UserError(f"{source}: field.{key} does not apply to the {kind!r} field (its keys: "
                                f"{', '.join(_keys(FIELD_KINDS[kind]))}); set field.kind first to change the field")
            raise _unknown(path, source)
        expected = known[key]
    else:
        expected = {item.name: type(item.default) for item in dataclasses.fields(TrainConfig)}[key]
    if from_text:
        value = _parse_text(path, expected, value, source)
    value = _coerce(path, expected, value, source)
    if group == "field" and key == "kind":
        if value not in FIELD_KINDS:
            raise UserError(f"{source}: field.kind must be one of {', '.join(FIELD_KINDS)}, got {value!r}")
        if value != values["field"]["kind"]:
            values["field"] = {"kind": value, **dataclasses.asdict(FIELD_KINDS[value]())}
        return
    if group:
        values[group][key] = value
    else:
        values[key] = value


def _apply_table(values: dict, table: dict, source: str) -> None:
    """Apply a nested mapping ({'field': {...}, 'seed': 1, ...}); a field's kind goes first."""
    for name, item in table.items():
        if isinstance(item, dict):
            ordered = sorted(item.items(), key=lambda pair: pair[0] != "kind")
            for key, value in ordered:
                _set(values, f"{name}.{key}", value, source)
        else:
            _set(values, name, item, source)


def as_dict(config: TrainConfig) -> dict:
    """The nested plain-dict form of a config (what config.json holds), with the field's kind."""
    values = dataclasses.asdict(config)
    values["field"] = {"kind": config.field.kind, **values["field"]}
    return values


def _build(values: dict) -> TrainConfig:
    field_values = dict(values["field"])
    kind = FIELD_KINDS[field_values.pop("kind")]
    groups = {name: GROUPS[name](**values[name]) for name in GROUPS}
    return TrainConfig(field=kind(**field_values), **groups, **{key: values[key] for key in TOP_LEVEL})


def resolve(preset: str | None = None, config_file: str | None = None, overrides: list[str] = (),
            base: TrainConfig | None = None) -> TrainConfig:
    """Build a validated TrainConfig from a preset name, a TOML file and 'group.key=value'
    strings, applied in that order on top of ``base`` (default: the dataclass defaults)."""
    values = as_dict(TrainConfig() if base is None else base)
    if preset is not None:
        if preset not in presets.PRESETS:
            raise UserError(f"unknown preset {preset!r}; choose one of: {', '.join(presets.PRESETS)}")
        _apply_table(values, presets.PRESETS[preset].values, f"preset {preset}")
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
        _apply_table(values, table, str(path))
    for item in overrides:
        path_text, separator, text = item.partition("=")
        if not separator:
            raise UserError(f"--set {item}: expected group.key=value")
        _set(values, path_text.strip(), text.strip(), f"--set {item}", from_text=True)
    return _build(values)


def replace(config: TrainConfig, **groups) -> TrainConfig:
    """A copy of ``config`` with some keys changed per group, e.g.
    ``replace(config, sampling={'samples_coarse': 32}, seed=1)``."""
    changes = {}
    for name, value in groups.items():
        changes[name] = dataclasses.replace(getattr(config, name), **value) if isinstance(value, dict) else value
    return dataclasses.replace(config, **changes)


def from_dict(stored: dict, source: str) -> TrainConfig:
    """The TrainConfig of a run's config.json: the nested form, or the flat form of runs
    written before the config was nested (mi_nerf.config.legacy)."""
    if legacy.is_flat(stored):
        stored = legacy.nested_form(stored, source, FIELD_KINDS, TOP_LEVEL)
    values = as_dict(TrainConfig())
    _apply_table(values, stored, source)
    return _build(values)


def learning_rate_at(optimisation: OptimisationConfig, step: int) -> float:
    """The scheduled learning rate (a Python float) at 0-based ``step``."""
    if optimisation.schedule == "step":
        return optimisation.learning_rate * optimisation.lr_decay ** (step // optimisation.decay_steps)
    if optimisation.schedule == "exponential":
        return optimisation.learning_rate * optimisation.lr_decay ** (step / optimisation.decay_steps)
    return optimisation.learning_rate
