"""Evaluate the field only at the samples that matter, and put the results back in place.

A boolean mask over the N = R x S samples of a batch says which to keep (occupied cells,
rays not yet opaque). :func:`compact` turns it into the M kept indices (``dr.compress``,
which synchronises once to learn M) and the inverse map; the field runs on (C, P)
tensors (M padded to a few bucket sizes so kernels are compiled once), and :func:`expand_columns` gathers its outputs back to (C, N) with zeros at the
removed samples, so compositing keeps its fixed (R, S) layout and a removed sample simply
has zero density. Gathers are used in both directions, so gradients flow back through
their scatter-add adjoints. Without the mask, :func:`pack_in_order` finds each ray's kept
intervals in one lane a ray, in order, and packs them the same way.
"""

from __future__ import annotations

import math

import drjit as dr

from mi_nerf import backend


BUCKETS_PER_OCTAVE = 4


def bucket_size(count: int) -> int:
    """The smallest size 2^(k / 4) (rounded up, k integer) that holds ``count``.

    Dr.Jit's tensor operations bake their shapes into the compiled kernels, so a kept
    count that changes every step would recompile the field's kernels every step (over a
    second each on the CPU). Padding to these sizes bounds the distinct shapes to four per
    doubling of the count, at most 19% wasted work.
    Example: 100 -> 108 (= ceil(2^6.75)), 128 -> 128.
    """
    if count <= 1:
        return count
    exponent = math.ceil(math.log2(count) * BUCKETS_PER_OCTAVE - 1e-9)
    return max(count, math.ceil(2.0 ** (exponent / BUCKETS_PER_OCTAVE)))


def compact(mask):
    """(index UInt32 (P), inverse UInt32 (N), M) for a Bool (N) mask with M True entries.

    ``index`` lists the kept positions in increasing order, padded to P = bucket_size(M)
    entries by repeating the last one (the padding's results are never read back);
    ``inverse[j]`` is the position of sample j among the kept ones (meaningful only where
    ``mask[j]``).
    Example: mask (F, T, T, F) -> index (1, 2), inverse (0, 0, 1, 2), M = 2.
    """
    index = dr.compress(mask)
    kept = dr.width(index)
    inverse = dr.prefix_sum(backend.UInt32(mask))  # exclusive scan
    return padded(index), inverse, kept


def padded(index):
    """``index`` (UInt32 (M)) padded to P = bucket_size(M) entries by repeating its last one,
    as :func:`compact` pads (an empty one stays empty). Example: (1, 2, 5, 7, 9) -> (1, 2, 5, 7, 9, 9)."""
    kept = dr.width(index)
    size = bucket_size(kept)
    if size == kept:
        return index
    last = dr.opaque(backend.UInt32, kept - 1)
    return dr.gather(backend.UInt32, index, dr.minimum(dr.arange(backend.UInt32, size), last))


def pack_in_order(kept, lanes: int, sample_count: int, base=None):
    """Each lane's kept interval numbers, packed lane after lane: (UInt32 (K) entries, UInt32
    (``lanes``) counts), entry base_l + j for every j in 0..S-1 (S = ``sample_count``) of
    lane l where ``kept(j)`` holds, in increasing j, lane l's from offset sum_(m < l) count_m on.

    ``kept`` maps a UInt32 (lanes) interval number to Bool (lanes); it runs in two symbolic
    loops, so everything it reads must be evaluated. One lane loops over its S intervals with
    its data in registers: a first loop counts the kept ones, a second writes them. Laid out
    as one lane an interval (lanes x S lanes, each gathering its ray's data, then a
    compaction) the render's interval pass took 0.70 s of an 800 px `blocks` view, against
    0.26 s so (docs/measurements.md). ``base``: UInt32 (lanes), 0 when None.
    Example: S = 3, kept(j) = j != 1 on two lanes, base (0, 3) -> entries (0, 2, 3, 5), counts (2, 2).
    """
    if lanes == 0:
        return dr.zeros(backend.UInt32, 0), dr.zeros(backend.UInt32, 0)

    def more(sample, _):
        return sample < sample_count

    def count(sample, total):
        return sample + 1, total + backend.UInt32(kept(sample))

    def from_zero():
        """The loops' state at the start: (interval number, running count), 0 in every lane."""
        return dr.zeros(backend.UInt32, lanes), dr.zeros(backend.UInt32, lanes)

    _, counts = dr.while_loop(from_zero(), more, count)
    total = int(dr.sum(counts)[0])
    entries = dr.zeros(backend.UInt32, total)
    if total == 0:
        return entries, counts
    lane_offset = dr.prefix_sum(counts)
    first = dr.zeros(backend.UInt32, lanes) if base is None else base

    def write(sample, written):
        keep = kept(sample)
        dr.scatter(entries, first + sample, lane_offset + written, keep)
        return sample + 1, written + backend.UInt32(keep)

    dr.while_loop(from_zero(), more, write)
    return entries, counts


def _entries(rows: int, columns: int):
    """(row, column) UInt32 of each entry of a (rows, columns) tensor, in order. The column count enters the kernels as an opaque value: compacted sizes change
    from step to step, and as literals each new size would compile the kernels anew."""
    width = dr.opaque(backend.UInt32, columns)
    flat = dr.arange(backend.UInt32, rows * columns)
    row = flat // width
    return row, flat - row * width


def select_columns(tensor, index, active=None):
    """Columns ``index`` (UInt32 of width M) of a (C, N) tensor: TensorXf (C, M); with
    ``active`` (Bool (M)), 0 in the columns where it is False."""
    rows, columns = tensor.shape
    kept = dr.width(index)
    row, column = _entries(rows, kept)
    source = row * dr.opaque(backend.UInt32, columns) + dr.gather(backend.UInt32, index, column)
    mask = True if active is None else dr.gather(backend.Bool, active, column)
    return backend.TensorXf(dr.gather(type(tensor.array), tensor.array, source, mask), (rows, kept))


def place_columns(parts, places, actives, width: int):
    """TensorXf (C, ``width``): column ``places[i][j]`` holds column j of ``parts[i]`` (C, M_i)
    where ``actives[i][j]`` (Bool (M_i)), zeros in every column no part fills.

    ``places`` (UInt32 (M_i) each) must not repeat a column among the active entries. It is
    a permuting scatter of each part, so its adjoint is a gather; every size enters the
    kernels as an opaque value, so parts of new widths reuse the compiled kernels
    (``dr.concat`` bakes each part's width and offset into its kernels, and compacted parts
    change width every step).
    """
    rows = parts[0].shape[0]
    result = dr.zeros(backend.TensorXf, (rows, width))
    result_array = result.array
    width_opaque = dr.opaque(backend.UInt32, width)
    for part, place, active in zip(parts, places, actives):
        row, column = _entries(rows, part.shape[1])
        dr.scatter(result_array, part.array, row * width_opaque + dr.gather(backend.UInt32, place, column),
                   dr.gather(backend.Bool, active, column), mode=dr.ReduceMode.Permute)
    return result


def expand_columns(values, inverse, mask):
    """Put (C, M) ``values`` back at their N positions: TensorXf (C, N), 0 where not ``mask``."""
    rows, kept = values.shape  # kept may include padding columns, which are never read
    count = dr.width(mask)
    row, column = _entries(rows, count)
    active = dr.gather(type(mask), mask, column)
    source = row * dr.opaque(backend.UInt32, kept) + dr.gather(backend.UInt32, inverse, column, active)
    return backend.TensorXf(dr.gather(type(values.array), values.array, source, active), (rows, count))


def stop_distance(edges, weights, threshold: float):
    """Per ray, the far edge of the first interval after which transmittance is below
    ``threshold``: Float (R), +inf for rays that never get that opaque.

    Transmittance after interval i is T_(i+1) = 1 - sum_(j <= i) w_j.
    Example: edges (0, 1, 2, 3), weights (0, 0.99999, 0) and threshold 1e-4 give 2.
    """
    ray_count, interval_count = weights.shape
    flat = dr.arange(backend.UInt32, ray_count * interval_count)
    ray = flat // interval_count
    far_edge = dr.gather(backend.Float, dr.detach(edges.array), flat + ray + 1)
    remaining = 1.0 - dr.block_prefix_sum(dr.detach(weights.array), interval_count, exclusive=False)
    candidate = dr.select(remaining < threshold, far_edge, float("inf"))
    return dr.block_reduce(dr.ReduceOp.Min, candidate, interval_count)
