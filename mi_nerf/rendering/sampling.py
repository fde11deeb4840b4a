"""Where to evaluate the field along each ray: box clipping, stratified interval edges,
inverse-CDF importance sampling, and merging of sorted sample sets.

Layout: R rays, per-ray values are Dr.Jit arrays of width R (``Float``, ``Array3f``);
per-sample values are ``TensorXf`` of shape (R, S) whose flat array holds the samples of
each ray contiguously (index = ray * S + sample), so ``dr.block_sum(x.array, S)`` and
``dr.block_prefix_sum(x.array, S)`` work per ray. ``t`` is the distance along a unit ray.

Randomness: every random function takes ``rng``, a Dr.Jit generator from
``drjit.rng(seed)`` (Philox4x32, counter based; each call advances its counter, and its
state is an opaque JIT variable, so the kernels are not re-traced). ``rng=None`` gives
the deterministic evaluation-time samples.

Sample positions carry no gradient: these functions detach their inputs.
"""

from __future__ import annotations

from typing import Sequence

import drjit as dr

from mi_nerf import backend

# Weight mass below which a ray counts as empty when importance sampling (the weights
# of a ray sum to at most 1).
EMPTY_RAY_WEIGHT = 1e-5
# Stand-in for a zero direction component in the slab test (avoids 0 * inf = NaN).
TINY_DIRECTION = 1e-12


def sample_indices(ray_count: int, sample_count: int):
    """(ray, sample) UInt32 index pair of every entry of an (R, S) layout, each R * S wide."""
    flat = dr.arange(backend.UInt32, ray_count * sample_count)
    ray = flat // sample_count
    return ray, flat - ray * sample_count


def clip_to_box(origins, directions, box_min: Sequence[float], box_max: Sequence[float], near, far):
    """Clip rays to an axis-aligned box with the slab test.

    t_start = max(near, max_axis min(t0, t1)), t_end = min(far, min_axis max(t0, t1)),
    with t0, t1 = (box_min - o) / d, (box_max - o) / d per axis. A ray that starts inside
    the box therefore starts at ``near`` (choose near >= 0).

    Args:
        origins, directions: Array3f of width R (directions need not be unit, but ``t``
            is in units of their length; the project uses unit directions).
        box_min, box_max: three floats each.
        near, far: float or Float (R), the allowed range of t.

    Returns:
        (t_start, t_end, hits): Float (R), Float (R), Bool (R). Rays that miss the box
        (or whose segment is empty) get hits = False and t_start = t_end = near, a
        zero-length segment whose samples all get zero weight.
    """
    tiny = dr.select(directions < 0, -TINY_DIRECTION, TINY_DIRECTION)
    safe = dr.select(dr.abs(directions) < TINY_DIRECTION, tiny, directions)
    inverse = dr.rcp(safe)
    t_low = (backend.Array3f(*[float(value) for value in box_min]) - origins) * inverse
    t_high = (backend.Array3f(*[float(value) for value in box_max]) - origins) * inverse
    t_enter = dr.minimum(t_low, t_high)
    t_exit = dr.maximum(t_low, t_high)
    near = backend.Float(near)
    t_start = dr.maximum(dr.max(t_enter), near)
    t_end = dr.minimum(dr.min(t_exit), backend.Float(far))
    hits = t_end > t_start
    return dr.select(hits, t_start, near), dr.select(hits, t_end, near), hits


def stratified_edges(t_start, t_end, sample_count: int, rng=None):
    """S + 1 interval edges per ray covering [t_start, t_end], one interval per stratum.

    Uniform edges e_k = t_start + (k / S) (t_end - t_start), k = 0..S. With ``rng``, each
    interior edge is moved uniformly within half a stratum either side,
    e_k = t_start + ((k + u_k - 1/2) / S) (t_end - t_start), u_k ~ U[0, 1); the end edges
    stay at t_start and t_end, so the intervals always cover the whole segment, stay
    sorted, and the midpoint of interval k always lies in stratum k.

    Example: t_start = 2, t_end = 4, S = 4, rng None: edges (2, 2.5, 3, 3.5, 4).

    Args:
        t_start, t_end: Float (R).
        sample_count: S >= 1, intervals per ray.
        rng: ``drjit.rng(seed)`` generator or None (deterministic).

    Returns:
        TensorXf (R, S + 1), non-decreasing along axis 1.
    """
    ray_count = dr.width(t_start)
    ray, edge = sample_indices(ray_count, sample_count + 1)
    position = backend.Float(edge)
    if rng is not None:
        interior = (edge > 0) & (edge < sample_count)
        jitter = rng.random(backend.Float, ray_count * (sample_count + 1)) - 0.5
        position += dr.select(interior, jitter, 0.0)
    start = dr.gather(backend.Float, dr.detach(t_start), ray)
    length = dr.gather(backend.Float, dr.detach(t_end), ray) - start
    return backend.TensorXf(uniform_edge(start, length, position, sample_count), (ray_count, sample_count + 1))


def uniform_edge(start, length, position, sample_count: int):
    """Edge number ``position`` of S equal intervals over [t_start, t_start + length]:
    e = t_start + (position / S) length, position = 0..S (fractional when jittered).

    Args: start, length, position: Float (N) (scene units; position unitless); sample_count: S.
    Returns Float (N), scene units. Example: start 2, length 2, position 1, S 4 -> 2.5.
    """
    return dr.fma(position / sample_count, length, start)


def interval_midpoints(edges):
    """Midpoints (e_k + e_(k+1)) / 2 of the intervals: TensorXf (R, S + 1) -> (R, S)."""
    return 0.5 * (edges[:, 1:] + edges[:, :-1])


def interval_lengths(edges):
    """Lengths delta_k = e_(k+1) - e_k of the intervals: TensorXf (R, S + 1) -> (R, S)."""
    return edges[:, 1:] - edges[:, :-1]


def importance_samples(edges, weights, sample_count: int, rng=None, padding: float = 0.01):
    """Draw K sorted positions per ray from the piecewise-constant PDF of the weights.

    The PDF is constant within each interval [e_k, e_(k+1)], with mass
    m_k = w_k + (padding + max(1e-5 - sum_j w_j, 0)) delta_k / (e_S - e_0)
    (the weights plus a uniform density in t of total mass ``padding``; the role of
    mip-NeRF's ``resample_padding``, but as a total rather than per interval, so about
    ``padding`` / (1 + padding) of the samples of a ray with weight sum 1 are spread
    uniformly). A ray with (almost) no weight is sampled uniformly in t, and a
    zero-length ray puts every sample at its single point. With the CDF
    c_k = sum_(j <= k) m_j / sum_j m_j, a level u falls in the interval j with
    c_(j-1) <= u < c_j (found by binary search) and maps linearly inside it:
    t = e_j + (u - c_(j-1)) / (c_j - c_(j-1)) * delta_j.
    Levels: u_k = (k + 1/2) / K without ``rng``; stratified u_k = (k + r_k) / K with it, so
    the samples come out sorted either way.

    Example: edges (0, 1, 2), weights (0, 1), padding 0, K = 2, rng None: u = (1/4, 3/4),
    all mass in [1, 2], samples (1.25, 1.75).

    Args:
        edges: TensorXf (R, S + 1), the intervals the weights belong to.
        weights: TensorXf (R, S), e.g. the coarse compositing weights (detached here).
            Negative weights count as 0; a ray with a NaN or inf weight (or whose sum
            overflows) is sampled as if all its weights were 0.
        sample_count: K >= 1.
        rng: ``drjit.rng(seed)`` generator or None (deterministic).
        padding: total mass of the added uniform density, >= 0.

    Returns:
        TensorXf (R, K) of t values in [e_0, e_S], sorted along axis 1.
    """
    ray_count, interval_count = weights.shape
    if tuple(edges.shape) != (ray_count, interval_count + 1):
        raise ValueError(f"edges {tuple(edges.shape)} do not match weights {tuple(weights.shape)}")
    edge_values = dr.detach(edges.array)
    weight_values = dr.maximum(dr.detach(weights.array), 0.0)
    cdf = _padded_cdf(edge_values, weight_values, ray_count, interval_count, padding)
    sample_ray, sample = sample_indices(ray_count, sample_count)
    level = _levels(sample, sample_count, rng)
    return backend.TensorXf(_invert_cdf(cdf, edge_values, sample_ray, level, interval_count),
                            (ray_count, sample_count))


def _uniform_shares(edge_values, ray_count: int, interval_count: int):
    """Each interval's share of its ray, delta_k / (e_S - e_0) (1 / S on a zero-length ray):
    Float (R * S) from the flat (R * (S + 1)) edges."""
    edge_count = interval_count + 1
    ray, interval = sample_indices(ray_count, interval_count)
    lower_edge = dr.gather(backend.Float, edge_values, ray * edge_count + interval)
    upper_edge = dr.gather(backend.Float, edge_values, ray * edge_count + interval + 1)
    first_edge = dr.gather(backend.Float, edge_values, ray * edge_count)
    ray_length = dr.gather(backend.Float, edge_values, ray * edge_count + interval_count) - first_edge
    return dr.select(ray_length > 0, (upper_edge - lower_edge) / ray_length, 1.0 / interval_count)


def _padded_cdf(edge_values, weight_values, ray_count: int, interval_count: int, padding: float):
    """The CDF c_k = sum_(j <= k) m_j / sum_j m_j of :func:`importance_samples`' masses
    m_k = w_k + (padding + max(1e-5 - sum_j w_j, 0)) delta_k / (e_S - e_0): Float (R * S),
    from the flat edges (R * (S + 1)) and weights w_k >= 0 (R * S); c_(S-1) = 1 exactly."""
    weight_sum = dr.repeat(dr.block_sum(weight_values, interval_count), interval_count)
    # A NaN or inf weight (a diverged field) carries no information: such a ray is sampled
    # like an empty one, uniformly in t (its sum is non-finite, also when it overflows).
    finite = dr.isfinite(weight_sum)
    weight_values = dr.select(finite, weight_values, 0.0)
    weight_sum = dr.select(finite, weight_sum, 0.0)
    uniform_mass = padding + dr.maximum(EMPTY_RAY_WEIGHT - weight_sum, 0.0)
    mass = dr.fma(uniform_mass, _uniform_shares(edge_values, ray_count, interval_count), weight_values)
    cumulative = dr.block_prefix_sum(mass, interval_count, exclusive=False)
    # Divide by the last entry of the scan itself, so the CDF ends at exactly 1.
    ray, _ = sample_indices(ray_count, interval_count)
    return cumulative / dr.gather(backend.Float, cumulative, ray * interval_count + interval_count - 1)


def _levels(sample, sample_count: int, rng):
    """The CDF levels u_k of samples k = ``sample`` (UInt32 (R * K)) of K: (k + 1/2) / K
    without ``rng``, stratified (k + r_k) / K, r_k ~ U[0, 1), with it. Float (R * K)."""
    level = backend.Float(sample)
    level += 0.5 if rng is None else rng.random(backend.Float, dr.width(sample))
    level *= 1.0 / sample_count
    return level


def _invert_cdf(cdf, edge_values, sample_ray, level, interval_count: int):
    """t of each ``level`` (Float (R * K)) of the ray ``sample_ray`` (UInt32 (R * K)): in the
    interval j with c_(j-1) <= u < c_j (binary search), t = e_j + (u - c_(j-1)) /
    (c_j - c_(j-1)) delta_j, clamped to [e_j, e_(j+1)]. ``cdf``: Float (R * S); the edges
    flat (R * (S + 1)). Returns Float (R * K), scene units."""
    edge_count = interval_count + 1
    base = sample_ray * interval_count
    chosen = dr.binary_search(0, interval_count - 1, lambda index: dr.gather(backend.Float, cdf, base + index) <= level)
    cdf_high = dr.gather(backend.Float, cdf, base + chosen)
    cdf_low = dr.gather(backend.Float, cdf, base + chosen - 1, chosen > 0)
    edge_low = dr.gather(backend.Float, edge_values, sample_ray * edge_count + chosen)
    edge_high = dr.gather(backend.Float, edge_values, sample_ray * edge_count + chosen + 1)
    spread = cdf_high - cdf_low
    fraction = dr.clip(dr.select(spread > 0, (level - cdf_low) / spread, 0.0), 0.0, 1.0)
    # The clamp keeps rounding from pushing a sample past the next interval's start.
    return dr.minimum(dr.fma(fraction, edge_high - edge_low, edge_low), edge_high)


def merge_sorted(first, second):
    """Merge two per-ray sorted sample sets into one sorted set per ray.

    Dr.Jit has no merge of segments, and a segmented radix sort (``dr.sort`` on the
    last axis) takes several evaluated passes; both inputs are already sorted, so each
    element's output slot is its own index plus its rank in the other set,
    ``rank = #(second < a)`` for an element a of ``first`` and ``#(first <= b)`` for an
    element b of ``second`` (ties keep ``first`` first), found by binary search within
    the ray, then one scatter places it. No host synchronisation, O((A + B) log) work.

    Typical use: ``merge_sorted(coarse_edges, fine_samples)`` gives S + 1 + K edges, i.e.
    S + K intervals covering the same segment, for the fine network.

    Args:
        first: TensorXf (R, A), sorted along axis 1 (unsorted input gives a wrong result).
        second: TensorXf (R, B), sorted along axis 1.

    Returns:
        TensorXf (R, A + B), sorted along axis 1.
    """
    ray_count, first_count = first.shape
    second_count = second.shape[1]
    if second.shape[0] != ray_count:
        raise ValueError(f"{ray_count} rays in first but {second.shape[0]} in second")
    merged_count = first_count + second_count
    first_values = dr.detach(first.array)
    second_values = dr.detach(second.array)
    merged = dr.zeros(backend.Float, ray_count * merged_count)

    ray, index = sample_indices(ray_count, first_count)
    base = ray * second_count
    rank = dr.binary_search(0, second_count, lambda k: dr.gather(backend.Float, second_values, base + k) < first_values)
    dr.scatter(merged, first_values, ray * merged_count + index + rank)

    ray, index = sample_indices(ray_count, second_count)
    base = ray * first_count
    rank = dr.binary_search(0, first_count, lambda k: dr.gather(backend.Float, first_values, base + k) <= second_values)
    dr.scatter(merged, second_values, ray * merged_count + index + rank)
    return backend.TensorXf(merged, (ray_count, merged_count))


def sample_positions(origins, directions, t):
    """Points o + t d of every sample, as the MLP's (3, R * S) input.

    Args:
        origins, directions: Array3f of width R.
        t: TensorXf (R, S), e.g. interval midpoints.

    Returns:
        TensorXf (3, R * S) in scene units; column ray * S + sample.
    """
    ray_count, sample_count = t.shape
    ray, _ = sample_indices(ray_count, sample_count)
    origin = dr.gather(backend.Array3f, dr.detach(origins), ray)
    direction = dr.gather(backend.Array3f, dr.detach(directions), ray)
    return backend.as_columns(dr.fma(direction, dr.detach(t.array), origin))


def sample_directions(directions, sample_count: int):
    """Each ray's direction repeated for its S samples: Array3f (R) -> TensorXf (3, R * S)."""
    ray_count = dr.width(directions)
    ray, _ = sample_indices(ray_count, sample_count)
    return backend.as_columns(dr.gather(backend.Array3f, dr.detach(directions), ray))
