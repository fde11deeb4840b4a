"""The training step: one optimisation step on one batch of rays, pure of the loop around it.

The model renders the batch, names its loss terms (:meth:`~mi_nerf.model.NeRFModel.get_loss_dict`),
the step weighs and sums them (:func:`~mi_nerf.model.loss_weights`), back-propagates and takes
one Adam step. A batch too large for the memory budget is split into micro-batches whose
gradients add up to the whole batch's (mi_nerf.memory); their random numbers are the whole
batch's too (:class:`~mi_nerf.training.randomness.SlicedGenerator`), so the split step is the
same step up to float rounding.
"""

from __future__ import annotations

import dataclasses

import drjit as dr

from mi_nerf import backend
from mi_nerf.config import TrainConfig
from mi_nerf.data.rays import RayBatch
from mi_nerf.model import NeRFModel, loss_weights
from mi_nerf.training import randomness


@dataclasses.dataclass
class StepStats:
    """What one step measured (Floats are detached and unevaluated until read)."""

    loss: object
    """Float (1): the weighted sum of the loss terms."""
    terms: dict
    """Name -> Float (1): each unweighted loss term, averaged over the whole batch."""
    samples: tuple[int, int]
    """Samples the coarse and the fine field were evaluated at."""
    micro_batches: int
    """Slices the batch was rendered and back-propagated in."""
    rays: int
    """Rays in the batch."""

    @property
    def samples_per_ray(self) -> float:
        """Evaluated samples per ray (both fields)."""
        return sum(self.samples) / self.rays


def train_step(model: NeRFModel, optimizer: dr.opt.Adam, batch: RayBatch, config: TrainConfig, rng,
               micro_batch_rays: int | None = None, progress: float = 0.0, step: int | None = None) -> StepStats:
    """One optimisation step on ``batch``; returns its :class:`StepStats`.

    loss = sum over terms of weight * term, each term a mean over the batch's rays, with the
    weights of :func:`mi_nerf.model.loss_weights` at ``progress`` (step / iterations). With
    ``micro_batch_rays`` smaller than the batch, the batch is rendered and back-propagated in
    consecutive slices of that many rays, each slice's loss scaled by its share of the rays,
    so the summed gradient is the whole batch's. ``rng``: the step's ``drjit.rng`` generator.
    The learning rate is the optimizer's (set by the caller). ``step``: the 0-based step
    (an SDF field's cos-annealing; None: annealing done).
    """
    rays = len(batch)
    size = rays if micro_batch_rays is None else max(1, min(micro_batch_rays, rays))
    parts = [(start, min(size, rays - start)) for start in range(0, rays, size)]
    # Opaque: a weight that changes with the step (a decaying distortion weight) would, as a
    # literal, compile the loss and backward kernels anew every step.
    weights = {name: dr.opaque(backend.Float, value) for name, value in loss_weights(config.loss, progress).items()}
    shared = randomness.SlicedGenerator(rng, rays) if len(parts) > 1 and rng is not None else None
    model.load_parameters(optimizer)
    totals: dict = {}
    samples = [0, 0]
    for start, count in parts:
        part = batch if len(parts) == 1 else batch.select(start, count)
        part_rng = rng if shared is None else shared.view(start, count)
        output = model(part, rng=part_rng, step=step)
        terms = model.get_loss_dict(output, part)
        share = count / rays
        loss = sum(weights[name] * value for name, value in terms.items()) * share
        # A batch whose samples were all culled (empty space) has a loss without gradient.
        dr.backward(loss, flags=dr.ADFlag.Default | dr.ADFlag.AllowNoGrad)
        for name, value in {"loss": loss, **{name: value * share for name, value in terms.items()}}.items():
            totals[name] = dr.detach(value) if name not in totals else totals[name] + dr.detach(value)
        samples[0] += output.coarse_samples
        samples[1] += output.fine_samples
        if len(parts) > 1:  # bound memory: finish this slice's gradients before the next one
            dr.eval([value.grad for value in _parameter_values(optimizer)])
    optimizer.step()
    loss = totals.pop("loss")
    return StepStats(loss, totals, (samples[0], samples[1]), len(parts), rays)


def _parameter_values(optimizer: dr.opt.Adam) -> list:
    """The optimizer's current value of every parameter (the arrays that hold the gradients)."""
    return [state[0] for state in optimizer.state.values()]
