"""Depth from a surface itself: the first zero crossing of a signed distance f along each ray.

A surface field's geometry is the level set {f = 0}, f > 0 outside. Along a ray o + t d
clipped to the scene box, [t_start, t_end], f is sampled at the S + 1 uniform edges

    t_k = t_start + (k / S) (t_end - t_start),   k = 0 .. S

(as :func:`mi_nerf.rendering.sampling.uniform_edge`), and the ray's hit is the first k with
f(t_(k-1)) > 0 >= f(t_k): a sign change from outside to inside. A ray whose box entry already
has f(t_0) <= 0 enters the solid there and hits at t_start. The bracket [t_(k-1), t_k] is then
narrowed by ``refinements`` bisection steps, and the hit is the secant (linear interpolation)
of the last bracket [a, b]:

    t* = a - f(a) (b - a) / (f(b) - f(a)),

exact where f is linear across the bracket, and within (b - a)^2 max|f''| / (8 min|f'|) of the
root otherwise. A ray whose samples never change sign gets no hit (distance 0, as the
compositing's depths of empty rays), even if f dips below 0 between two samples: parts
thinner than the spacing (t_end - t_start) / S can be missed.

Rays are searched in segments of edges (sizes ``first_segment``, 2x, 4x, ...,
:func:`mi_nerf.rendering.march.segment_bounds`), each only on the rays that have not crossed
yet, in groups of at most ``budget`` points (:func:`mi_nerf.rendering.march.ray_groups`): a ray
that hits the surface early costs one segment. Nothing here is differentiable.
"""

from __future__ import annotations

from typing import Callable

import drjit as dr

from mi_nerf import backend
from mi_nerf.rendering import march, sampling

REFINEMENTS = 6
"""Bisection steps before the final secant: the bracket shrinks to 1/64 of the spacing."""

SDFFunction = Callable[[object], object]
"""Array3f points (N) in scene units -> Float (N): the signed distance f there (f > 0 outside)."""


def first_zero_crossing(sdf: SDFFunction, origins, directions, t_start, t_end, samples: int, first_segment: int,
                        budget: int, refinements: int = REFINEMENTS):
    """The distance of each ray's first zero crossing of ``sdf`` (module docstring).

    Args:
        sdf: see :data:`SDFFunction`.
        origins, directions: Array3f (R), unit directions, scene units.
        t_start, t_end: Float (R), the rays' part in the scene box (t_end <= t_start: a miss).
        samples: S, intervals per ray; first_segment: edges in the first segment.
        budget: the most points ``sdf`` is called on at once.
        refinements: bisection steps.

    Returns:
        (distance Float (R) along the ray, scene units, 0 where no hit; hit Bool (R)).
        Example: f(x) = |x| - 1, a ray from (0, 0, -3) along +z with [t_start, t_end] = [1, 5]
        and S = 4: f at t = 1, 2, 3, 4, 5 is 1, 0, -1, 0, 1; the first k with f(t_(k-1)) > 0 >=
        f(t_k) is k = 1, and the crossing is at t = 2 exactly.
    """
    with dr.suspend_grad():
        search = _Search(sdf, origins, directions, t_start, t_end, samples)
        search.bracket(first_segment, budget)
        return search.refined(refinements), search.found


class _Search:
    """The per-ray state of one search (Float / Bool (R)): the last sampled edge's t and f, and
    the bracket [low, high] of the rays that have found their crossing."""

    def __init__(self, sdf, origins, directions, t_start, t_end, samples: int):
        self.sdf, self.samples = sdf, samples
        self.origins, self.directions = dr.detach(origins), dr.detach(directions)
        self.t_start, self.span = dr.detach(t_start), dr.detach(t_end - t_start)
        count = dr.width(self.t_start)
        self.found = dr.full(backend.Bool, False, count)
        # Before the box entry the ray is outside: a positive f there makes f(t_0) <= 0 a crossing at t_0.
        self.last_t, self.last_f = backend.Float(self.t_start), dr.full(backend.Float, 1.0, count)
        self.low_t, self.low_f, self.high_t, self.high_f = (dr.zeros(backend.Float, count) for _ in range(4))

    def _at(self, ray, t):
        """f at distance ``t`` (Float) along ``ray`` (UInt32)."""
        origin, direction = (dr.gather(backend.Array3f, vectors, ray) for vectors in (self.origins, self.directions))
        return self.sdf(dr.fma(direction, t, origin))

    def bracket(self, first_segment: int, budget: int) -> None:
        """Sample the edges segment by segment on the rays still searching, recording each
        ray's first sign change."""
        searching = self.span > 0
        for first, end in march.segment_bounds(self.samples + 1, first_segment):
            for rays in march.ray_groups(dr.compress(searching), end - first, budget):
                self._segment(rays, first, end - first)
            searching &= ~self.found

    def _segment(self, rays, first: int, size: int) -> None:
        """Edges k = first .. first + size - 1 of ``rays`` (UInt32 (L))."""
        slot = dr.arange(backend.UInt32, dr.width(rays) * size)
        position = slot % size
        ray = dr.gather(backend.UInt32, rays, slot // size)
        t = sampling.uniform_edge(dr.gather(backend.Float, self.t_start, ray), dr.gather(backend.Float, self.span, ray),
                                  backend.Float(first + position), self.samples)
        f = self._at(ray, t)
        dr.eval(t, f)
        starts = position == 0
        previous_t = dr.select(starts, dr.gather(backend.Float, self.last_t, ray), dr.gather(backend.Float, t, slot - 1, ~starts))
        previous_f = dr.select(starts, dr.gather(backend.Float, self.last_f, ray), dr.gather(backend.Float, f, slot - 1, ~starts))
        crossing = (previous_f > 0) & (f <= 0)
        first_crossing = dr.block_reduce(dr.ReduceOp.Min, dr.select(crossing, position, size), size)
        chosen = crossing & (position == dr.repeat(first_crossing, size))
        for state, value in ((self.low_t, previous_t), (self.low_f, previous_f), (self.high_t, t), (self.high_f, f)):
            dr.scatter(state, value, ray, chosen)
        dr.scatter(self.found, True, ray, chosen)
        ends = position == size - 1
        dr.scatter(self.last_t, t, ray, ends)
        dr.scatter(self.last_f, f, ray, ends)
        dr.eval(self.low_t, self.low_f, self.high_t, self.high_f, self.found, self.last_t, self.last_f)

    def refined(self, refinements: int):
        """Float (R): the secant of each found bracket after ``refinements`` bisections; 0 elsewhere."""
        rays = dr.compress(self.found)
        if dr.width(rays) == 0:
            return dr.zeros(backend.Float, dr.width(self.found))
        low_t, low_f, high_t, high_f = (dr.gather(backend.Float, state, rays)
                                        for state in (self.low_t, self.low_f, self.high_t, self.high_f))
        for _ in range(refinements):
            middle = 0.5 * (low_t + high_t)
            value = self._at(rays, middle)
            outside = value > 0
            low_t, low_f = dr.select(outside, middle, low_t), dr.select(outside, value, low_f)
            high_t, high_f = dr.select(outside, high_t, middle), dr.select(outside, high_f, value)
            dr.eval(low_t, low_f, high_t, high_f)
        # low_f > 0 >= high_f, so the denominator is negative: the secant stays in the bracket.
        hit = low_t - low_f * (high_t - low_t) / (high_f - low_f)
        distance = dr.zeros(backend.Float, dr.width(self.found))
        dr.scatter(distance, hit, rays)
        return distance
