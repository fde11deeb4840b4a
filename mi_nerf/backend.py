"""Pick a working libLLVM before Dr.Jit loads, and the Mitsuba variant, in one place.

Dr.Jit 1.5 looks for libLLVM once, when ``drjit`` is first imported. LLVM 15 and 16 abort
the whole process at the first kernel that uses ``dr.minimum``/``dr.maximum`` (every
Mitsuba render does), and Python cannot catch that abort. So before the first import we
point ``DRJIT_LIBLLVM_PATH`` at the newest libLLVM >= 17 on the system (unless the user set
it), and after the import we check the version Dr.Jit actually loaded.

Every module that needs Mitsuba or Dr.Jit calls :func:`use` (directly or through
:func:`mitsuba`), never ``import mitsuba`` at module level.
"""

from __future__ import annotations

import glob
import importlib
import os
import re
import sys
from typing import TYPE_CHECKING

from mi_nerf.errors import UserError

if TYPE_CHECKING:  # for type checkers: the Dr.Jit array types of either backend
    import drjit.cuda.ad
    import drjit.llvm.ad

    Float = drjit.llvm.ad.Float | drjit.cuda.ad.Float
    UInt32 = drjit.llvm.ad.UInt32 | drjit.cuda.ad.UInt32
    Bool = drjit.llvm.ad.Bool | drjit.cuda.ad.Bool
    Float64 = drjit.llvm.ad.Float64 | drjit.cuda.ad.Float64
    Array3f = drjit.llvm.ad.Array3f | drjit.cuda.ad.Array3f
    Array3u = drjit.llvm.ad.Array3u | drjit.cuda.ad.Array3u
    ArrayXf = drjit.llvm.ad.ArrayXf | drjit.cuda.ad.ArrayXf
    TensorXf = drjit.llvm.ad.TensorXf | drjit.cuda.ad.TensorXf

ARRAY_TYPES = ("Float", "Float64", "UInt32", "Bool", "Array3f", "Array3u", "ArrayXf", "TensorXf")


def __getattr__(name: str):
    """``backend.Float`` etc. at run time: the active backend's type (:func:`_autodiff_module`).

    mi_nerf's record dataclasses (RayBatch, ...) annotate their fields with these names, and
    Dr.Jit resolves a dataclass's annotations when it traverses one (``dr.eval(batch)``).
    The type is then kept as a module attribute (the backend cannot change once active), so
    later look-ups are plain ones and do not come here."""
    if name not in ARRAY_TYPES:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(_autodiff_module(), name)
    globals()[name] = value
    return value

MINIMUM_LLVM = 17
VARIANTS = {"llvm": "llvm_ad_rgb", "cuda": "cuda_ad_rgb"}
LLVM_FIX = (
    "install libLLVM 17 or newer (Debian/Ubuntu: `sudo apt-get install -y libllvm19`, "
    "or run scripts/setup.sh), or set DRJIT_LIBLLVM_PATH to such a libLLVM.so"
)

_active_backend: str | None = None
_autodiff = None  # drjit.<backend>.ad once a backend is active (_autodiff_module)


class BackendError(UserError):
    """The requested compute backend cannot be used (a user-fixable environment problem)."""


def _llvm_major(path: str) -> int | None:
    """Major version encoded in a libLLVM file name, e.g. libLLVM.so.19.1 -> 19."""
    match = re.search(r"libLLVM(?:-(\d+))?[^/]*?\.so(?:\.(\d+))?", os.path.basename(path))
    if not match:
        return None
    major = match.group(1) or match.group(2)
    return int(major) if major else None


def find_libllvm() -> str | None:
    """The newest libLLVM >= 17 in the usual system folders, or None."""
    patterns = [
        "/usr/lib/*-linux-gnu/libLLVM*.so*",
        "/usr/lib/libLLVM*.so*",
        "/usr/lib64/libLLVM*.so*",
        "/usr/local/lib/libLLVM*.so*",
        "/usr/lib/llvm-*/lib/libLLVM*.so*",
    ]
    candidates = []
    for pattern in patterns:
        for path in glob.glob(pattern):
            major = _llvm_major(path)
            if major is not None and major >= MINIMUM_LLVM and os.path.isfile(path):
                candidates.append((major, len(path), path))
    if not candidates:
        return None
    candidates.sort(key=lambda item: (-item[0], item[1]))
    return candidates[0][2]


def prepare_llvm() -> None:
    """Set DRJIT_LIBLLVM_PATH to a working libLLVM unless the user chose one.

    Must run before ``drjit`` is imported; afterwards it has no effect.
    """
    if "drjit" in sys.modules or os.environ.get("DRJIT_LIBLLVM_PATH"):
        return
    path = find_libllvm()
    if path is not None:
        os.environ["DRJIT_LIBLLVM_PATH"] = path


OPENBLAS_THREAD_TIMEOUT = "4"
"""OpenBLAS's idle spin after a product, as log2 of CPU cycles (its range is 4-30; OpenBLAS's
own default, 28, is about 0.1 s here): 2^4 cycles, so its threads sleep as soon as a product
ends. The host products (mi_nerf.fields.blas) alternate with Dr.Jit kernels on the same cores,
and a spinning OpenBLAS thread takes a core from Dr.Jit's pool: on 2 cores an 800 x 800 `fast`
render of `blocks` took 3.35-3.77 s with it against 4.03-5.03 s without (alternated), and the
training step after each occupancy-grid refresh (whose products run on the host) was 47-53 ms
slower than the others without it and not slower with it (docs/measurements.md, "OpenBLAS's
idle spin")."""


def prepare_openblas() -> None:
    """Set OPENBLAS_THREAD_TIMEOUT (:data:`OPENBLAS_THREAD_TIMEOUT`) unless the user chose one.

    OpenBLAS reads it when it loads, with numpy; afterwards this has no effect.
    """
    if "numpy" not in sys.modules:
        os.environ.setdefault("OPENBLAS_THREAD_TIMEOUT", OPENBLAS_THREAD_TIMEOUT)


def _check_llvm(drjit_module) -> None:
    version = drjit_module.detail.llvm_version()
    loaded = os.environ.get("DRJIT_LIBLLVM_PATH", "the default search")
    if not drjit_module.has_backend(drjit_module.JitBackend.LLVM) or version is None:
        raise BackendError(f"Dr.Jit could not load libLLVM (tried {loaded}); {LLVM_FIX}")
    major = version[0] if isinstance(version, tuple) else int(str(version).split(".")[0])
    if major < MINIMUM_LLVM:
        raise BackendError(
            f"Dr.Jit loaded libLLVM {major} from {loaded}, which aborts on x86-64 "
            f"(needs >= {MINIMUM_LLVM}); {LLVM_FIX}"
        )


def use(backend: str = "llvm", threads: int | None = None):
    """Load Mitsuba with the variant for ``backend`` ('llvm' or 'cuda') and return it.

    The first call fixes the backend for the process; asking for another one later is an
    error, because Dr.Jit arrays of two backends cannot be mixed. ``threads``: Dr.Jit's
    worker threads on the CPU (``drjit.set_thread_count``; Dr.Jit reads no environment
    variable for it); None keeps Dr.Jit's default, one per core.
    """
    global _active_backend, _autodiff
    if backend not in VARIANTS:
        raise BackendError(f"unknown backend {backend!r}; choose one of: {', '.join(VARIANTS)}")
    if _active_backend is not None and _active_backend != backend:
        raise BackendError(f"backend {_active_backend!r} is already active; cannot switch to {backend!r}")
    prepare_llvm()
    import drjit
    import mitsuba

    if backend == "llvm":
        _check_llvm(drjit)
    elif not drjit.has_backend(drjit.JitBackend.CUDA):
        raise BackendError("the CUDA backend is not available (no NVIDIA GPU or driver found); use --backend llvm")
    variant = VARIANTS[backend]
    if mitsuba.variant() != variant:
        mitsuba.set_variant(variant)
    if threads is not None:
        drjit.set_thread_count(threads)
    _active_backend = backend
    _autodiff = importlib.import_module(f"drjit.{backend}.ad")
    return mitsuba


def active() -> str:
    """The backend in use, loading the default ('llvm') when none was chosen yet."""
    if _active_backend is None:
        use("llvm")
    return _active_backend  # type: ignore[return-value]


def mitsuba():
    """The Mitsuba module with the active variant set (default backend if none chosen)."""
    return use(active())


def _autodiff_module():
    """``drjit.cuda.ad`` or ``drjit.llvm.ad``: the active backend's array types with autodiff
    (loading the default backend when none was chosen yet). Kept from :func:`use`, so that
    ``backend.Float`` etc. cost a dictionary look-up."""
    if _autodiff is None:
        use(active())
    return _autodiff


def as_columns(vectors):
    """A Dr.Jit vector of C components and width N (an Array3f, a hash grid's ArrayXf of
    features) as the TensorXf (C, N) the fields take: row c holds component c, column j entry j.
    Example: an Array3f of the entries (1, 2, 3) and (4, 5, 6) -> [[1, 4], [2, 5], [3, 6]].

    Written as one permuting scatter per row with N opaque: ``drjit.ravel`` writes N into the
    kernel that computes the vector as a literal, and a field's batch changes size through a
    run (the kept samples, bucketed), so each new size compiled the hash grid's kernels anew
    (0.6-1.4 s each at 16 levels)."""
    import drjit

    module = _autodiff_module()
    rows, count = len(vectors), drjit.width(vectors)
    flat = drjit.zeros(module.Float, rows * count)
    index = drjit.arange(module.UInt32, count)
    width = drjit.opaque(module.UInt32, count)
    for row in range(rows):
        drjit.scatter(flat, vectors[row], index + row * width, mode=drjit.ReduceMode.Permute)
    return module.TensorXf(flat, (rows, count))


def as_array3f(columns):
    """The reverse of :func:`as_columns` for three rows: TensorXf (3, N) -> Array3f of width N
    (gathers with N opaque, as :func:`as_columns`)."""
    import drjit

    module = _autodiff_module()
    count = columns.shape[1]
    index = drjit.arange(module.UInt32, count)
    width = drjit.opaque(module.UInt32, count)
    return module.Array3f(*(drjit.gather(module.Float, columns.array, index + row * width) for row in range(3)))
