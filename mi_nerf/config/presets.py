"""The named presets: each one's description beside the config values it sets.

A preset's values are a nested table like a ``--config`` TOML file's (``{"field": {...},
"sampling": {...}, ..., "chunk": 1024}``), applied over the dataclass defaults by
:func:`mi_nerf.config.resolve`; what a preset does not set keeps its default. The table's
order is the order ``mi-nerf train --help`` lists them in.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Preset:
    """One named configuration."""

    description: str
    """One line for ``mi-nerf train --help``."""
    values: dict
    """Group -> {key: value}, and top-level keys -> value."""


def decay_over_run(iterations: int, learning_rate: float) -> dict:
    """Optimisation values: ``iterations`` steps whose learning rate decays exponentially from
    ``learning_rate`` to a tenth of it at the last step (lr(k) = lr 0.1^(k / iterations))."""
    return dict(iterations=iterations, learning_rate=learning_rate, schedule="exponential", lr_decay=0.1,
                decay_steps=iterations)


def validate_and_save_every(steps: int) -> dict:
    """Logging values: a one-view validation and a checkpoint every ``steps`` steps."""
    return dict(validate_every=steps, validation_views=1, checkpoint_every=steps)


PRESETS: dict[str, Preset] = {
    "fast": Preset(
        "the default: hash grid + 32-wide MLPs, 128 samples per ray culled by a 64^3 occupancy grid (32 until "
        "its first refresh; refreshed every 64 steps), random backgrounds and a distortion loss; about 2 minutes "
        "on 2 CPU cores, the best images and depth per minute",
        {"field": dict(kind="hash", hidden_width=32, colour_width=32, direction_frequencies=4),
         "sampling": dict(rays_per_step=1024, samples_coarse=128, samples_fine=0, grid_resolution=64,
                          grid_warmup=100, grid_update_every=64, grid_decay=0.8145,
                          warmup_samples=32),
         "optimisation": decay_over_run(3000, 1e-2),
         "loss": dict(distortion_weight=0.01),
         "logging": validate_and_save_every(500)}),
    "surface": Preset(
        "a surface: the 'sdf' field (NeuS on an 8-level hash grid, sphere initialisation, eikonal and curvature "
        "terms by central differences), 64 samples per ray culled by a 64^3 occupancy grid, trained packed, "
        "512 rays, random backgrounds; depth is the zero crossing, meshes the zero level set",
        {"field": dict(kind="sdf", levels=8, table_size_log2=15, finest_resolution=128, hidden_width=64,
                       colour_width=64, direction_frequencies=4, cos_anneal_steps=300, differences="central"),
         "sampling": dict(rays_per_step=512, samples_coarse=64, samples_fine=0, grid_resolution=64,
                          grid_warmup=100, grid_update_every=16),
         "optimisation": decay_over_run(2000, 1e-2),
         "loss": dict(eikonal_weight=0.001, curvature_weight=1e-5),
         "logging": validate_and_save_every(500)}),
    "cpu": Preset(
        "the classic coarse + fine NeRF sized for 2 CPU cores: 4x128 MLPs with a softplus density, (32, 64) "
        "samples, 512 rays, random backgrounds and a decaying distortion loss, about six minutes at 100 px",
        {"field": dict(kind="mlp", mlp_depth=4, width=128, skip_layer=2, direction_width=64,
                       position_frequencies=8, direction_frequencies=4, density_activation="softplus"),
         "sampling": dict(rays_per_step=512, samples_coarse=32, samples_fine=64),
         "optimisation": decay_over_run(900, 2e-3),
         "loss": dict(distortion_weight=0.1, distortion_decay=0.3),
         "logging": validate_and_save_every(300)}),
    "seed-single": Preset(
        "the reference SingleNeRF: 8x256, Ns = 256, 4096 rays, lr 5e-4, StepLR 0.9 / 1000 (a GPU)",
        {"sampling": dict(rays_per_step=4096, samples_coarse=256, samples_fine=0),
         "optimisation": dict(iterations=10000, learning_rate=5e-4, schedule="step", lr_decay=0.9,
                              decay_steps=1000)}),
    "seed-double": Preset(
        "the reference DoubleNeRF: 8x256, (Nc, Nf) = (96, 128), 4096 rays, lr 5e-4, StepLR 0.9 / 1000 (a GPU)",
        {"sampling": dict(rays_per_step=4096, samples_coarse=96, samples_fine=128),
         "optimisation": dict(iterations=50000, learning_rate=5e-4, schedule="step", lr_decay=0.9,
                              decay_steps=1000)}),
    "tiny": Preset(
        "a seconds-long SingleNeRF for tests and smoke runs",
        {"field": dict(kind="mlp", mlp_depth=2, width=32, skip_layer=0, direction_width=16,
                       position_frequencies=4, direction_frequencies=2),
         "sampling": dict(rays_per_step=256, samples_coarse=16, samples_fine=0),
         "optimisation": dict(iterations=60, learning_rate=5e-3, schedule="constant"),
         "logging": dict(log_every=10, validate_every=30, validation_views=1, checkpoint_every=30),
         "chunk": 1024}),
}
DEFAULT_PRESET = "fast"
