"""Memory that is bounded, not hoped for: estimate a run's peak before it starts, split a
step into micro-batches that fit the budget, size render chunks, refuse what cannot fit.

Reverse-mode AD keeps, for the backward pass, the activations of every layer of every
sample of the batch. Per sample a field keeps about

    MLP field:   P + 2 width mlp_depth + 2 width + D + 2 direction_width + 8 floats
                 (P = 3 + 6 L encoded position channels, D = 3 + 6 L_d for the direction;
                 each layer's output before and after its ReLU)
    hash field:  4 levels + levels x features + 2 hidden + 2 (1 + geometry) + D
                 + 4 colour_width + 8 floats (the 4 per level: the interpolation state
                 the table gradient needs)
    sdf field:   P (4 levels + levels x features + 3 hidden + 5) + 2 geometry + 12 + D
                 + 4 colour_width + 8 floats (the geometry runs at P = 7 points, the sample
                 and its six finite-difference neighbours, or at the P = 4 corners of a
                 tetrahedron, mi_nerf.fields.sdf_field, each with its point
                 and the softplus's three hidden-wide values; 12: the gradient, normal,
                 cosine, alpha and residuals)

and the renderer about RENDER_FLOATS more (positions, directions, intervals, alphas,
transmittance, weights, colours and their adjoints). A coarse + fine model evaluates Nc
coarse and Nc + Nf fine samples per ray. Peak step bytes = 4 x ACTIVATION_FACTOR x rays x
sum over passes of samples x (field + render floats); ACTIVATION_FACTOR covers the
backward pass's transient adjoints and Dr.Jit's own copies. A packed step (a single-field
model, mi_nerf.rendering.packed) peaks as the dense one does when every sample is evaluated
(tests/memory_probe.py: every ray crossing the scene box, no grid, no early termination, 3
steps): `surface` at 1024 rays grew the process by 0.78 GB dense and packed (0.81 GB
estimated), `fast` packed by 0.38 GB at 1024 rays (0.45 GB) and 1.48 GB at 4096 (1.80 GB).
A step's own culling (rays that miss the box, the occupancy grid, early termination) only
lowers its peak: where 29% of the rays cross the box, the `surface` steps grew by 0.30 GB.
A render chunk has no AD graph
but keeps several evaluated layer outputs of both passes alive: about FORWARD_FACTOR x
(widest layer + RENDER_FLOATS) floats per sample of the larger pass; a single-field model
renders packed (mi_nerf.rendering.march), about PACKED_FLOATS per interval (its layout's bound: an
800 px ``fast`` render in chunks of 131,072 rays, 537 MB by this, peaked at 1.8 GB in all),
and its segments keep the field's activations under :func:`packed_field_bytes` whatever the
chunk (at 720 samples per ray the same render peaked at 4.7 GB).
Both factors were fitted to peaks measured by ``scripts/bench/memory_peaks.py`` (docs/measurements.md), with a
margin; culled samples (occupancy grid, box clipping) only make the true peak smaller.

The fixed part is the training data in memory: the images (16 bytes a pixel; mi_nerf.data.rays
computes the rays of a batch on demand), plus the hash table with its gradient and Adam
moments.

Sizes checked before a command starts (:class:`Estimate`, :func:`check`): every command that
allocates by a number the user typed estimates its peak from those numbers alone, before it
loads or renders anything, and refuses what exceeds the memory available now
(:func:`available_memory`) in one line naming the estimate, the memory and the option to
turn. The per-item constants below were fitted to measured peaks (:func:`peak_resident_gb`;
tests/test_size_checks.py pins each within 2x of a measured peak's growth).
"""

from __future__ import annotations

import dataclasses
import math
import os
import sys

from mi_nerf.config import HashFieldConfig, MLPFieldConfig, SDFFieldConfig, TrainConfig
from mi_nerf.fields.encoding import encoded_width
from mi_nerf.errors import UserError

GB = 1e9
BYTES_PER_FLOAT = 4
ACTIVATION_FACTOR = 1.5
RENDER_FLOATS = 24
FORWARD_FACTOR = 8.0  # a render chunk keeps several evaluated layer outputs of both passes alive
PACKED_FLOATS = 8  # a packed render's interval pass (ids, mask, position)
PACKED_FIELD_BYTES = 3.0 * GB  # a packed render's field activations, whatever the chunk
BASE_BYTES = 0.6 * GB  # Python, Dr.Jit, Mitsuba and their compiled kernels
MINIMUM_MICRO_BATCH = 32
MACHINE_SHARE = 0.9  # of the physical memory a run may plan to use in all
GENERATE_BYTES_PER_PIXEL = 256  # Mitsuba's film and wavefront, the depth rays (float64), the PNG and EXR
SURFACE_BYTES_PER_POINT = 96  # a ground-truth surface point: position, normal, visibility tests
VIEW_RECORD_BYTES = 2048  # a camera pose and its transforms-JSON frame record as Python objects
LOAD_BYTES_PER_PIXEL = 56  # a loaded pixel: float32 RGBA read, stacked, and the depth channels
DOWNSCALE_BYTES_PER_PIXEL = 64  # a full-resolution pixel while it is box-filtered (float64 linear light)
BATCH_BYTES_PER_RAY = 384  # a drawn ray before micro-batching: indices, float64 camera matrix, ray, target
IMAGE_BYTES_PER_PIXEL = 64  # a rendered view's colour, opacity, depths and their host copies
LATTICE_BYTES_PER_POINT = 12  # a mesh lattice point: density, cavity masks, marching-cubes copy
LATTICE_CHUNK_BYTES_PER_POINT = 96  # a chunk's lattice coordinates (int64 indices, float64 points)
MESH_EVAL_BYTES_PER_POINT = 256  # a sampled or true surface point: float64 position, normal, KD-tree


def peak_resident_gb() -> float:
    """This process's peak resident memory so far, in GB: the kernel's VmHWM
    (/proc/self/status), else ru_maxrss. (ru_maxrss survives exec: a process started by a
    large one reports at least its parent's resident memory at the fork.)"""
    try:
        with open("/proc/self/status") as handle:
            for line in handle:
                if line.startswith("VmHWM:"):
                    return float(line.split()[1]) * 1024 / GB
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / GB


def physical_memory() -> float:
    """Bytes of physical memory of this machine."""
    return float(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))


def field_floats(field: MLPFieldConfig | HashFieldConfig) -> int:
    """Floats one evaluated sample keeps for the backward pass of ``field`` (module docstring)."""
    directions = encoded_width(field.direction_frequencies)
    if isinstance(field, SDFFieldConfig):
        geometry = 4 * field.levels + field.grid_features + 3 * field.hidden_width + 5  # per point, up to f
        return (sdf_points(field) * geometry + 2 * field.geometry_features + 12 + directions + 4 * field.colour_width
                + 8)
    if isinstance(field, HashFieldConfig):
        return (4 * field.levels + field.grid_features + 2 * field.hidden_width + 2 * (1 + field.geometry_features)
                + directions + 4 * field.colour_width + 8)
    return (encoded_width(field.position_frequencies) + 2 * field.width * field.mlp_depth + 2 * field.width
            + directions + 2 * field.direction_width + 8)


def sdf_points(field: SDFFieldConfig) -> int:
    """Geometry points an sdf sample is evaluated at: 7 (itself and its six neighbours, central
    differences) or 4 (the tetrahedron's corners)."""
    return 4 if field.differences == "tetrahedral" else 7


def samples_per_pass(config: TrainConfig) -> list[int]:
    """Samples per ray each field is evaluated at (before culling): [Nc] or [Nc, Nc + Nf]."""
    coarse = config.sampling.samples_coarse
    return [coarse, coarse + config.sampling.samples_fine] if config.double else [coarse]


def trains_packed(config: TrainConfig) -> bool:
    """Whether a training step is packed (a single-field model with ``sampling.packed``,
    mi_nerf.rendering.packed)."""
    return config.sampling.packed and not config.double


def step_bytes_per_ray(config: TrainConfig) -> float:
    """Estimated peak bytes of a training step per ray of the batch, every sample evaluated
    (packed or dense: module docstring)."""
    per_sample = field_floats(config.field) + RENDER_FLOATS
    return BYTES_PER_FLOAT * ACTIVATION_FACTOR * per_sample * sum(samples_per_pass(config))


def widest_layer(field: MLPFieldConfig | HashFieldConfig) -> int:
    """Channels of the field's widest activation."""
    if isinstance(field, MLPFieldConfig):
        return max(field.width, field.direction_width)
    return max(field.hidden_width, field.colour_width, field.grid_features)


def forward_bytes_per_sample(config: TrainConfig) -> float:
    """Bytes of the field's forward pass (no AD graph) at one sample or point: FORWARD_FACTOR x
    (widest layer + RENDER_FLOATS) floats, the widest layer counted at each of an sdf sample's
    geometry points (:func:`sdf_points`)."""
    points = sdf_points(config.field) if isinstance(config.field, SDFFieldConfig) else 1
    return BYTES_PER_FLOAT * FORWARD_FACTOR * (points * widest_layer(config.field) + RENDER_FLOATS)


def render_bytes_per_ray(config: TrainConfig) -> float:
    """Estimated peak bytes of rendering (no AD graph) per ray of a chunk: a single-field
    model renders packed (mi_nerf.rendering.march), PACKED_FLOATS per interval; a coarse + fine one
    dense (module docstring)."""
    if not config.double:
        return BYTES_PER_FLOAT * PACKED_FLOATS * config.sampling.samples_coarse
    return forward_bytes_per_sample(config) * max(samples_per_pass(config))


def packed_field_bytes(config: TrainConfig) -> float:
    """Bytes a packed render's field activations may take: PACKED_FIELD_BYTES, at most half
    the budget."""
    return min(PACKED_FIELD_BYTES, 0.5 * budget(config))


def packed_segment_samples(config: TrainConfig) -> int:
    """The most candidate samples a packed render's segment takes at once (mi_nerf.rendering.march):
    :func:`packed_field_bytes` of the field's activations, :func:`forward_bytes_per_sample` a sample."""
    return max(1, int(packed_field_bytes(config) // forward_bytes_per_sample(config)))


def data_bytes(pixels: int) -> float:
    """Bytes the training data of ``pixels`` pixels holds in memory: the float32 RGBA images
    (the ray table computes rays on demand, mi_nerf.data.rays) and, for foreground-weighted
    sampling, a 4-byte index a pixel."""
    return pixels * (4 + 1) * BYTES_PER_FLOAT


def parameter_bytes(config: TrainConfig) -> float:
    """Bytes of the hash tables with gradient and Adam moments (MLP weights are negligible)."""
    if not isinstance(config.field, HashFieldConfig):
        return 0.0
    field = config.field
    fields = 2 if config.double else 1
    return fields * 5 * BYTES_PER_FLOAT * field.features_per_level * field.levels * 2**field.table_size_log2


@dataclasses.dataclass(frozen=True)
class Plan:
    """How a run uses memory: micro-batches, render chunks and the estimated peak."""

    rays: int
    micro_batch_rays: int
    render_chunk: int
    step_bytes: float
    fixed_bytes: float
    budget_bytes: float

    @property
    def micro_batches(self) -> int:
        return math.ceil(self.rays / self.micro_batch_rays)

    @property
    def peak_bytes(self) -> float:
        """The estimated peak of the whole process."""
        return self.fixed_bytes + self.step_bytes

    def describe(self) -> str:
        """One line for the user."""
        split = (f"{self.micro_batches} micro-batches of {self.micro_batch_rays} rays" if self.micro_batches > 1
                 else f"one batch of {self.rays} rays")
        return (f"memory: about {self.peak_bytes / GB:.1f} GB at peak (data and parameters "
                f"{self.fixed_bytes / GB:.1f} GB, a step {self.step_bytes / GB:.1f} GB as {split}; "
                f"budget {self.budget_bytes / GB:.1f} GB)")


def budget(config: TrainConfig) -> float:
    """The budget in bytes: ``optimisation.memory_budget_gb``, or half the physical memory."""
    requested = config.optimisation.memory_budget_gb
    return requested * GB if requested > 0 else 0.5 * physical_memory()


def render_chunk(config: TrainConfig) -> int:
    """Rays per render chunk: ``config.chunk``, or fewer where the budget needs it (a packed
    render's field activations, :func:`packed_field_bytes`, come off the budget first)."""
    available = budget(config) - (0.0 if config.double else packed_field_bytes(config))
    return max(1, min(config.chunk, int(available // render_bytes_per_ray(config))))


def plan_for(config: TrainConfig, pixels: int, machine_bytes: float | None = None) -> Plan:
    """The memory plan of training ``config`` on ``pixels`` training pixels.

    Micro-batches: the largest equal split of the batch whose step estimate fits the budget.
    Refuses (UserError) when even a micro-batch of MINIMUM_MICRO_BATCH rays does not fit the
    budget, or when the data, the parameters and the step together exceed MACHINE_SHARE of
    the machine's memory (``machine_bytes``, default the physical memory).
    """
    machine_bytes = physical_memory() if machine_bytes is None else machine_bytes
    allowed = budget(config)
    rays = config.sampling.largest_batch
    per_ray = step_bytes_per_ray(config)
    fitting = int(allowed // per_ray)
    if fitting < min(MINIMUM_MICRO_BATCH, rays):
        raise UserError(f"a training step of this configuration needs about {per_ray * MINIMUM_MICRO_BATCH / GB:.1f} "
                        f"GB per {MINIMUM_MICRO_BATCH} rays, more than the memory budget of {allowed / GB:.1f} GB; "
                        "use fewer samples per ray or a smaller field, or raise optimisation.memory_budget_gb")
    parts = math.ceil(rays / max(1, fitting))
    micro_batch = math.ceil(rays / parts)
    fixed = BASE_BYTES + data_bytes(pixels) + parameter_bytes(config)
    result = Plan(rays, micro_batch, render_chunk(config), per_ray * micro_batch, fixed, allowed)
    if result.peak_bytes > MACHINE_SHARE * machine_bytes:
        raise UserError(f"this run needs about {result.peak_bytes / GB:.1f} GB (training data and parameters "
                        f"{fixed / GB:.1f} GB, a step {result.step_bytes / GB:.1f} GB) but this machine has "
                        f"{machine_bytes / GB:.1f} GB; train on fewer or smaller images (--downscale), or lower "
                        "optimisation.memory_budget_gb")
    return result


def plan(config: TrainConfig, training) -> Plan:
    """:func:`plan_for` the pixels of a :class:`mi_nerf.training.loop.TrainingData`."""
    return plan_for(config, len(training.table) + (0 if training.validation_table is None
                                                   else len(training.validation_table)))


# --------------------------------------------------------------------------- sizes checked up front


@dataclasses.dataclass(frozen=True)
class Estimate:
    """The estimated peak of a command, from its sizes alone.

    what: the command and its sizes, for the message; peak_bytes: the estimate in bytes;
    knob: the option that lowers it."""

    what: str
    peak_bytes: float
    knob: str


def available_memory() -> float:
    """Bytes this process may allocate now: the kernel's MemAvailable (/proc/meminfo), or
    MACHINE_SHARE of the physical memory where that cannot be read."""
    try:
        with open("/proc/meminfo") as handle:
            for line in handle:
                if line.startswith("MemAvailable:"):
                    return float(line.split()[1]) * 1024
    except OSError:
        pass
    return MACHINE_SHARE * physical_memory()


def check(estimate: Estimate, available: float | None = None) -> None:
    """Refuse (UserError) an estimate above ``available`` bytes (default
    :func:`available_memory`): one line with the estimate, the memory and the knob."""
    available = available_memory() if available is None else available
    if estimate.peak_bytes > available:
        raise UserError(f"{estimate.what} needs about {estimate.peak_bytes / GB:.1f} GB of memory but "
                        f"{available / GB:.1f} GB is available; {estimate.knob}")


def warn_if_pointless(value: int, useful: int, message: str) -> bool:
    """Print one ``warning:`` line on stderr when ``value`` exceeds ``useful``; whether it did."""
    if value <= useful:
        return False
    print(f"warning: {message}", file=sys.stderr)
    return True


def generate_estimate(width: int, height: int, views: int, surface_points: int) -> Estimate:
    """``mi-nerf generate``: BASE_BYTES + GENERATE_BYTES_PER_PIXEL W H (one view at a time;
    Mitsuba splits large spp into passes, so spp costs time, not memory) +
    SURFACE_BYTES_PER_POINT surface_points + VIEW_RECORD_BYTES views."""
    peak = (BASE_BYTES + GENERATE_BYTES_PER_PIXEL * width * height + SURFACE_BYTES_PER_POINT * surface_points
            + VIEW_RECORD_BYTES * views)
    return Estimate(f"generating {views} views of {width}x{height} with {surface_points} surface points", peak,
                    "lower --res, --views or --surface-points")


def loading_bytes(views: int, width: int, height: int, downscale: int) -> float:
    """Bytes of loading ``views`` images of W x H at 1 / ``downscale``: LOAD_BYTES_PER_PIXEL
    a full-resolution pixel, plus DOWNSCALE_BYTES_PER_PIXEL while it is box-filtered."""
    pixels = views * width * height
    return pixels * (LOAD_BYTES_PER_PIXEL + (DOWNSCALE_BYTES_PER_PIXEL if downscale > 1 else 0))


def grid_bytes(config: TrainConfig) -> float:
    """Bytes of refreshing the occupancy grid: every one of its resolution^3 cells evaluated
    at once, :func:`forward_bytes_per_sample` a cell."""
    return config.sampling.grid_resolution ** 3 * forward_bytes_per_sample(config)


def training_estimate(config: TrainConfig, views: int, width: int, height: int, downscale: int) -> Estimate:
    """``mi-nerf train`` before its data is loaded: BASE_BYTES + loading the train views +
    the training data at the training resolution (:func:`data_bytes`) + the hash tables
    (:func:`parameter_bytes`) + one drawn batch (BATCH_BYTES_PER_RAY a ray) + the grid
    refresh (:func:`grid_bytes`). The step's activations are split into micro-batches that
    fit the budget (:func:`plan_for`), so they are not counted here."""
    rays = config.sampling.largest_batch
    trained_pixels = views * (width // downscale) * (height // downscale)
    peak = (BASE_BYTES + loading_bytes(views, width, height, downscale) + data_bytes(trained_pixels)
            + parameter_bytes(config) + BATCH_BYTES_PER_RAY * rays + grid_bytes(config))
    return Estimate(f"training {rays} rays a step on {views} views of {width}x{height} (downscale {downscale})",
                    peak, "lower sampling.rays_per_step, sampling.grid_resolution or field.table_size_log2, or "
                          "raise --downscale")


def render_estimate(config: TrainConfig, views: int, width: int, height: int, downscale: int, chunk: int,
                    frames: int = 0) -> Estimate:
    """``mi-nerf render``, ``eval`` and ``render --path`` (``frames`` > 0): BASE_BYTES +
    loading the split's ``views`` + one chunk (min(chunk, pixels of a view) x
    :func:`render_bytes_per_ray`; a single-field model's segments add :func:`packed_field_bytes`)
    + one view's images (IMAGE_BYTES_PER_PIXEL a pixel) + VIEW_RECORD_BYTES a frame of the path."""
    view_pixels = (width // downscale) * (height // downscale)
    rays = min(chunk, view_pixels)
    chunk_bytes = rays * render_bytes_per_ray(config) + (0.0 if config.double else packed_field_bytes(config))
    peak = (BASE_BYTES + loading_bytes(views, width, height, downscale) + chunk_bytes
            + IMAGE_BYTES_PER_PIXEL * view_pixels + VIEW_RECORD_BYTES * frames)
    rendered = f"{frames} path frames" if frames else f"{views} views"
    return Estimate(f"rendering {rendered} of {width // downscale}x{height // downscale} in chunks of {rays} rays",
                    peak, "lower --chunk or --frames, or raise --downscale")


def mesh_estimate(config: TrainConfig, resolution: int, chunk: int) -> Estimate:
    """``mi-nerf mesh``: BASE_BYTES + LATTICE_BYTES_PER_POINT R^3 + a chunk of min(chunk, R^3)
    points: LATTICE_CHUNK_BYTES_PER_POINT + the field's forward pass (:func:`forward_bytes_per_sample`),
    a point."""
    points = resolution ** 3
    per_point = LATTICE_CHUNK_BYTES_PER_POINT + forward_bytes_per_sample(config)
    peak = BASE_BYTES + LATTICE_BYTES_PER_POINT * points + per_point * min(chunk, points)
    return Estimate(f"a mesh at resolution {resolution} in chunks of {chunk} points", peak,
                    "lower --resolution or --chunk")


def mesh_eval_estimate(samples: int, truth_points: int) -> Estimate:
    """``mi-nerf mesh-eval``: BASE_BYTES + MESH_EVAL_BYTES_PER_POINT x (mesh samples + true
    points): positions, normals, visibility and the two KD-trees."""
    peak = BASE_BYTES + MESH_EVAL_BYTES_PER_POINT * (samples + truth_points)
    return Estimate(f"scoring {samples} mesh samples against {truth_points} surface points", peak,
                    "lower --samples")
