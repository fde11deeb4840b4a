"""Differentiable matrix products on the host's optimised sgemm (numpy's BLAS) for the LLVM backend.

On the LLVM backend an evaluated Dr.Jit tensor lives in host memory, ``TensorXf.numpy()`` is
a zero-copy view of it, and ``TensorXf(C-contiguous float32 array)`` wraps the array without
copying (both checked in tests/test_blas.py). So a product can be evaluated by the sgemm that
numpy already carries (OpenBLAS), which on the development machine is 1.5-2.4x faster than
Dr.Jit's own tiled GEMM on the MLP's shapes (``scripts/bench/gemm_speed.py``).

:func:`matmul` is a drop-in for ``a @ b`` on 2-D float32 tensors:

- on CUDA, on other dtypes or ranks, inside symbolic/frozen regions and for shapes where the
  host route does not pay (:func:`host_pays`, a measured rule) it *is* ``a @ b``;
- otherwise it is a ``drjit.CustomOp`` whose ``eval`` evaluates both inputs, waits for the
  Dr.Jit thread pool (one host sync), and has numpy's sgemm write ``A @ B`` straight into
  the memory of a new, Dr.Jit-allocated output tensor (no copy either way); ``backward``
  computes ``dA = G B^T`` and ``dB = A^T G`` the same way (transposes are BLAS flags on
  views, never copies), each routed by its own shape and only for the inputs that need a
  gradient; ``forward`` computes ``dA B + A dB``;
- without any grad-enabled input (rendering under ``dr.suspend_grad()``), no CustomOp is
  created: the product is computed directly, with no AD bookkeeping.

OpenBLAS's sgemm gives bitwise identical results call after call at a fixed thread count
(tested at 1 and 2 threads, forward and both gradients), so ``deterministic=true`` training
stays bitwise reproducible; the thread count follows ``drjit.thread_count()``, so
``drjit.set_thread_count`` sets both pools.
Every call can be timed by role and shape (:func:`profile`) for ``scripts/bench/profile_step.py``.
"""

from __future__ import annotations

import contextlib
import ctypes
import glob
import os
import time
from collections import defaultdict

import drjit as dr
import numpy as np

from mi_nerf import backend

# ---------------------------------------------------------------------- the route rule

MIN_INNER = 24
"""Products with a shorter inner dimension (the input gradients of the density head, k = 1,
and of the colour head, k = 3) stay on Dr.Jit: they are memory-bound outer products, where
the host route measured 0.1-1x (k = 1, 3) and 0.4-1.9x (k = 16) of Dr.Jit's speed."""
MIN_MACS = 1 << 20
"""Products with fewer multiply-adds stay on Dr.Jit: the host sync would dominate them."""
MIN_WIDTH = 256
"""Differentiated products (training) whose middle dimension (of the three, sorted; for an
MLP layer the larger of its two widths, the batch being the largest) is narrower stay on
Dr.Jit. In a training step the host route also costs what Dr.Jit can no longer fuse around
each product (its inputs are evaluated first), a host sync per product and the custom
operation's autodiff bookkeeping, which isolated GEMMs do not show: with
``scripts/bench/profile_step.py`` on 2 cores the ``fast`` preset's MLPs (then 64 wide) stepped in 240 ms
with every product of inner dimension >= 24 on the host against 116 ms on Dr.Jit's, the
``cpu`` preset's 128-wide ones in 905 against 881 ms, and the 256-wide lego config
(``seed-double``, 512 rays) in 7.4 s against 10.0 s. Products without gradients (rendering)
keep the isolated rule: an 800 x 800 ``fast`` view rendered in 17.4 s with them on the host
against 21.6 s on Dr.Jit (medians of 3, alternated)."""

_forced: bool | None = None


def host_pays(rows: int, inner: int, columns: int, differentiated: bool = True) -> bool:
    """Whether the product (rows x inner) @ (inner x columns) takes the host route.

    The rule: isolated, with ``scripts/bench/gemm_speed.py --thin`` at 1024-131072 columns and one
    thread, the host sgemm was 1.0-16x faster than Dr.Jit's on every MLP shape whose inner
    dimension is at least :data:`MIN_INNER`, the density head's (1 x 128) forward product
    included, and that is the rule for products without gradients; ``differentiated``
    products (a training step's forward and gradient products) must also be at least
    :data:`MIN_WIDTH` wide. Forward and gradient products are routed each by its own shape.
    :func:`force` overrides the rule (tests, benchmarks).
    """
    if _forced is not None:
        return _forced
    if inner < MIN_INNER or rows * inner * columns < MIN_MACS:
        return False
    return not differentiated or sorted((rows, inner, columns))[1] >= MIN_WIDTH


ROUTES = {"rule": None, "host": True, "drjit": False}
"""The routes by name, as :func:`force` takes them: by :func:`host_pays`, the host always, never."""


@contextlib.contextmanager
def force(enabled: bool | None):
    """Within the block, take the host route for every eligible product (True), never
    (False), or by :func:`host_pays` (None)."""
    global _forced
    previous, _forced = _forced, enabled
    try:
        yield
    finally:
        _forced = previous


def _eligible(a, b) -> bool:
    """The host route is possible: LLVM, float32 2-D tensors, and no symbolic/frozen region."""
    if backend.active() != "llvm":
        return False
    tensor = backend.TensorXf
    if type(a) is not tensor or type(b) is not tensor or len(a.shape) != 2 or len(b.shape) != 2:
        return False
    if a.shape[1] != b.shape[0]:
        return False  # let Dr.Jit raise its own error
    return not (dr.flag(dr.JitFlag.SymbolicScope) or dr.flag(dr.JitFlag.FreezingScope)
                or dr.flag(dr.JitFlag.ForbidSynchronization))


def matmul(a, b):
    """``a @ b`` for 2-D TensorXf, differentiable; on the host's sgemm where that pays.

    Same result as Dr.Jit's ``@`` to float rounding, in the primal and in both gradients.
    """
    if not _eligible(a, b):
        return a @ b
    needs = (bool(dr.grad_enabled(a)), bool(dr.grad_enabled(b)))
    if not host_pays(a.shape[0], a.shape[1], b.shape[1], differentiated=any(needs)):
        return a @ b
    if not any(needs):
        return host_product(dr.detach(a), dr.detach(b), "forward")
    return dr.custom(_HostMatMul, a, b, needs)


class _HostMatMul(dr.CustomOp):
    """C = A @ B on the host sgemm, with adjoints routed by their own shapes (module docstring)."""

    def eval(self, a, b, needs):
        self.a, self.b, self.needs = a, b, needs
        return host_product(a, b, "forward")

    def backward(self):
        grad = self.grad_out()
        need_a, need_b = self.needs
        if need_a:  # dA = G B^T (m x n)(n x k): inner dimension the batch, the weight gradient
            self.set_grad_in("a", _product(grad, self.b, "grad_a", transpose_b=True))
        if need_b:  # dB = A^T G (k x m)(m x n): the input gradient
            self.set_grad_in("b", _product(self.a, grad, "grad_b", transpose_a=True))

    def forward(self):
        need_a, need_b = self.needs
        result = None
        if need_a:
            result = _product(self.grad_in("a"), self.b, "tangent")
        if need_b:
            term = _product(self.a, self.grad_in("b"), "tangent")
            result = term if result is None else result + term
        if result is not None:
            self.set_grad_out(result)

    def name(self):
        return "blas.matmul"


def _product(a, b, role: str, transpose_a: bool = False, transpose_b: bool = False):
    """op(a) @ op(b) of detached tensors on the host or, where that does not pay, on Dr.Jit."""
    rows = a.shape[1] if transpose_a else a.shape[0]
    inner = a.shape[0] if transpose_a else a.shape[1]
    columns = b.shape[0] if transpose_b else b.shape[1]
    if host_pays(rows, inner, columns):
        return host_product(a, b, role, transpose_a, transpose_b)
    if inner == 1 and _forced is None:
        # An outer product (the density head's input gradient, w^T g): one multiply per
        # entry, which Dr.Jit fuses into its consumer; dr.matmul took 1.8x as long alone.
        left = dr.transpose(a) if transpose_a else a
        right = dr.transpose(b) if transpose_b else b
        return left * right
    return dr.matmul(a, b, At=transpose_a, Bt=transpose_b)


# ---------------------------------------------------------------------- the host product


def host_product(a, b, role: str, transpose_a: bool = False, transpose_b: bool = False):
    """op(a) @ op(b) on the host's sgemm, always (no route rule, no autodiff): the product
    :func:`matmul` takes on the host route, and what ``scripts/bench/gemm_speed.py`` times.

    Evaluates ``a`` and ``b`` and waits for Dr.Jit's threads (one host synchronisation), then
    numpy's BLAS writes the product into a new Dr.Jit-allocated tensor (transposes are BLAS
    flags on zero-copy views). LLVM backend only.

    Args:
        a, b: detached 2-D float32 TensorXf; op(a) is (m, k) and op(b) (k, n), with op(x) = x^T
            where ``transpose_a`` / ``transpose_b``, else x.
        role: what the product is for ('forward', 'grad_a', 'grad_b', 'tangent', or a
            benchmark's label), passed to the hook and the :func:`profile` records.

    Returns:
        TensorXf (m, n) (zeros when m, k or n is 0).
    """
    if _hook is not None:
        _hook("before", role)
    start = time.perf_counter()
    dr.eval(a, b)
    dr.sync_thread()  # the inputs are written by kernels that may still run
    synced = time.perf_counter()
    if _hook is not None:
        _hook("synced", role)
    left, right = _view(a), _view(b)
    if transpose_a:
        left = left.T
    if transpose_b:
        right = right.T
    rows, inner, columns = left.shape[0], left.shape[1], right.shape[1]
    computed = synced
    if rows == 0 or columns == 0 or inner == 0:
        result = dr.zeros(backend.TensorXf, (rows, columns))
    else:
        # The output lives in Dr.Jit's caching allocator: a fresh numpy array of this size
        # is a new mmap whose first touch page-faults (measured: ~10 ms of kernel time for a
        # 128 x 131072 product, 20% of its sgemm); Dr.Jit reuses its freed blocks.
        result = dr.empty(backend.TensorXf, (rows, columns))
        dr.make_opaque(result)
        out = result.numpy()
        _set_threads()
        np.matmul(left, right, out=out)
        computed = time.perf_counter()
    if _records is not None:
        _records.append((role, rows, inner, columns, synced - start, computed - synced,
                         time.perf_counter() - computed))
    return result


def _view(tensor) -> np.ndarray:
    """A zero-copy float32 numpy view of an evaluated 2-D tensor that BLAS can take as is."""
    view = tensor.numpy()
    if view.dtype != np.float32 or view.ndim != 2:
        view = np.asarray(view, dtype=np.float32).reshape(tensor.shape)
    if not (view.flags.c_contiguous or view.flags.f_contiguous):
        view = np.ascontiguousarray(view)  # never the case for a Dr.Jit tensor; kept for safety
    return view


# ---------------------------------------------------------------------- BLAS threads


def _find_openblas():
    """(set_num_threads, get_num_threads, config) of numpy's bundled OpenBLAS, or Nones."""
    folders = [os.path.dirname(np.__file__) + ".libs", os.path.join(os.path.dirname(np.__file__), ".libs")]
    for folder in folders:
        for path in sorted(glob.glob(os.path.join(folder, "*openblas*.so*"))):
            try:
                library = ctypes.CDLL(path)
            except OSError:
                continue
            for prefix, suffix in (("scipy_openblas", "64_"), ("scipy_openblas", ""), ("openblas", "64_"),
                                   ("openblas", "")):
                setter = getattr(library, f"{prefix}_set_num_threads{suffix}", None)
                getter = getattr(library, f"{prefix}_get_num_threads{suffix}", None)
                if setter is not None and getter is not None:
                    config = getattr(library, f"{prefix}_get_config{suffix}", None)
                    corename = getattr(library, f"{prefix}_get_corename{suffix}", None)
                    for function in (config, corename):
                        if function is not None:
                            function.restype = ctypes.c_char_p
                    return setter, getter, config, corename
    return None, None, None, None


_SET_THREADS, _GET_THREADS, _CONFIG, _CORENAME = _find_openblas()
_threads: int | None = None


def _set_threads() -> None:
    """Give OpenBLAS as many threads as Dr.Jit's pool (``drjit.set_thread_count``)."""
    global _threads
    wanted = max(1, int(dr.thread_count()))
    if wanted != _threads and _SET_THREADS is not None:
        _SET_THREADS(ctypes.c_int(wanted))
        _threads = wanted


def info() -> dict:
    """What the host route runs on: the BLAS library, its kernel and thread count."""
    _set_threads()
    return {
        "blas": _CONFIG().decode() if _CONFIG is not None else "unknown (thread count not controlled)",
        "core": _CORENAME().decode() if _CORENAME is not None else "unknown",
        "threads": int(_GET_THREADS()) if _GET_THREADS is not None else None,
        "thread_timeout": os.environ.get("OPENBLAS_THREAD_TIMEOUT"),
        "drjit_threads": int(dr.thread_count()),
        "min_inner": MIN_INNER,
        "min_macs": MIN_MACS,
        "min_width": MIN_WIDTH,
    }


# ---------------------------------------------------------------------- timers

_records: list | None = None
_hook = None


@contextlib.contextmanager
def profile(hook=None):
    """Record every host product made within the block.

    Yields a list that fills with tuples ``(role, rows, inner, columns, sync_s, gemm_s,
    wrap_s)``: role is 'forward', 'grad_a' (dA = G B^T), 'grad_b' (dB = A^T G) or 'tangent';
    sync_s the time to evaluate the inputs and wait for Dr.Jit's queue (kernels that this
    evaluation launches included), gemm_s the sgemm, wrap_s wrapping the result as a tensor.
    ``hook(stage, role)``, if given, is called with stage 'before' (ahead of the input
    evaluation) and 'synced' (after it), so a profiler can attribute Dr.Jit's kernels.
    """
    global _records, _hook
    previous, _records = _records, []
    previous_hook, _hook = _hook, hook
    try:
        yield _records
    finally:
        _records, _hook = previous, previous_hook


def summarise(records) -> dict:
    """(role, rows, inner, columns) -> {'calls', 'sync_s', 'gemm_s', 'wrap_s', 'gflop'}."""
    table: dict = defaultdict(lambda: {"calls": 0, "sync_s": 0.0, "gemm_s": 0.0, "wrap_s": 0.0, "gflop": 0.0})
    for role, rows, inner, columns, sync, gemm, wrap in records:
        entry = table[(role, rows, inner, columns)]
        entry["calls"] += 1
        entry["sync_s"] += sync
        entry["gemm_s"] += gemm
        entry["wrap_s"] += wrap
        entry["gflop"] += 2.0 * rows * inner * columns / 1e9
    return dict(table)
