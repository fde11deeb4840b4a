"""The rays a training step draws: the fixed ``sampling.rays_per_step``, or instant-ngp's
rule that keeps the samples a step evaluates near ``sampling.samples_per_step``.

Culling (occupancy grid, early termination) makes the evaluated samples per ray fall as
a run learns where the scene is empty, so a fixed ray count makes the late steps cheap
and the early ones dear. The rule instead re-chooses the ray count at every step k that
is a multiple of :data:`RECENT_STEPS` (k > 0):

    R = clamp(bucket(round(samples_per_step / s)), min_rays_per_step, max_rays_per_step)

where s = (evaluated samples) / (rays), both summed over the last RECENT_STEPS steps, and
bucket = mi_nerf.rendering.culling.bucket_size, the next of four sizes per doubling; a
window without any evaluated sample gives max_rays_per_step. Steps 0 to RECENT_STEPS - 1
draw rays_per_step clamped to the same bounds, every other step the rays of the step
before. Dr.Jit bakes tensor shapes into its kernels (see bucket_size), so a new ray count
may compile new ones; the buckets and the interval keep a run to a few counts (on `fast`
at 64 px the first change of count cost no visible extra time). R depends on computed sample counts only,
never on time, so a run stays deterministic given its seed; a resumed run needs the
history, which the checkpoint keeps (mi_nerf.training.checkpoint).
"""

from __future__ import annotations

from typing import Sequence

from mi_nerf.config import SamplingConfig
from mi_nerf.rendering.culling import bucket_size

RECENT_STEPS = 16
"""Steps between two choices of the ray count, and the steps whose evaluated samples per
ray a choice averages (one occupancy-grid refresh interval of the presets)."""


def next_rays(sampling: SamplingConfig, step: int, recent: Sequence[tuple[int, int]]) -> int:
    """Rays of 0-based step ``step``, given the (evaluated samples, rays) of the steps before
    it, oldest first (only the last :data:`RECENT_STEPS` count; empty for a run resumed
    from a checkpoint that has none); see the module docstring."""
    if sampling.samples_per_step == 0:
        return sampling.rays_per_step
    window = list(recent)[-RECENT_STEPS:]
    if not window:
        wanted = sampling.rays_per_step
    elif step % RECENT_STEPS:
        return window[-1][1]
    else:
        samples, rays = sum(item[0] for item in window), sum(item[1] for item in window)
        wanted = sampling.max_rays_per_step if samples == 0 else bucket_size(
            max(1, round(sampling.samples_per_step * rays / samples)))
    return min(max(wanted, sampling.min_rays_per_step), sampling.max_rays_per_step)


def remember(recent: list[tuple[int, int]], samples: int, rays: int) -> list[tuple[int, int]]:
    """The history with one more step's (evaluated samples, rays), cut to its last
    :data:`RECENT_STEPS` entries."""
    return [*recent, (int(samples), int(rays))][-RECENT_STEPS:]
