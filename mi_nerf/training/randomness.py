"""Every random draw of a training run, derived from (seed, step) alone.

A run's randomness is counter-based: the draws of step k depend only on the run's seed and
k, never on what earlier steps drew. So nothing needs to be stored to resume exactly (a
resumed run draws what an uninterrupted one would), and the draws do not depend on how a
step is split into micro-batches (:class:`SlicedGenerator`).

Per step there are three streams, each seeded by (seed, step, stream):
- ``pixels``: a numpy Generator, the pixels the step trains on (host side);
- ``device``: a ``drjit.rng`` generator (Philox4x32), the stratified jitter, the importance
  levels and the random backgrounds (device side);
- ``grid``: a numpy Generator, the points of an occupancy-grid refresh.
Evaluation takes no generator at all (``rng=None`` is deterministic everywhere).
"""

from __future__ import annotations

import drjit as dr
import numpy as np

from mi_nerf import backend

PIXELS, DEVICE, GRID = 0, 1, 2


def pixels(seed: int, step: int) -> np.random.Generator:
    """The host generator of the pixels step ``step`` draws."""
    return np.random.default_rng([seed, step, PIXELS])


def grid(seed: int, step: int) -> np.random.Generator:
    """The host generator of the occupancy-grid refresh after step ``step``."""
    return np.random.default_rng([seed, step, GRID])


def device(seed: int, step: int):
    """The Dr.Jit generator of step ``step`` (its seed mixes the three numbers with numpy's
    SeedSequence, so nearby seeds and steps give unrelated streams)."""
    mixed = int(np.random.SeedSequence([seed, step, DEVICE]).generate_state(2, np.uint32).view(np.uint64)[0])
    return dr.rng(seed=mixed)


class SlicedGenerator:
    """Hands a micro-batch the same random numbers the whole batch would have drawn.

    The samplers draw per-ray blocks, ray-major: call k of a batch of R rays asks for
    ``R * n_k`` numbers and ray r uses ``[r * n_k, (r + 1) * n_k)``. A micro-batch of rays
    [start, start + count) of the batch gets, at its call k, exactly that ray range of what
    the whole batch's call k would have returned (drawn once, on first use, and shared by
    all micro-batches). The micro-batches must make the same sequence of calls, which they
    do: they run the same model code.
    """

    def __init__(self, generator, total_rays: int):
        self.generator = generator
        self.total_rays = total_rays
        self.draws: list = []

    def view(self, start: int, count: int) -> "_GeneratorView":
        """The generator of the micro-batch of rays [start, start + count)."""
        return _GeneratorView(self, start, count)


class _GeneratorView:
    def __init__(self, parent: SlicedGenerator, start: int, count: int):
        self.parent, self.start, self.count = parent, start, count
        self.calls = 0

    def random(self, dtype, size: int):
        """``size`` uniform numbers in [0, 1): this micro-batch's rays of the batch's draw."""
        if size % self.count:
            raise ValueError(f"{size} numbers do not split into {self.count} rays")
        per_ray = size // self.count
        parent, call = self.parent, self.calls
        self.calls += 1
        if call == len(parent.draws):
            parent.draws.append(parent.generator.random(dtype, per_ray * parent.total_rays))
        return dr.gather(dtype, parent.draws[call], dr.arange(backend.UInt32, size) + self.start * per_ray)
