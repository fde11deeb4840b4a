"""The backend guard: a working libLLVM is chosen before Dr.Jit loads, bad ones are refused."""

import glob
import os
import subprocess
import sys

import pytest

from mi_nerf import backend

from support import run_cli_process


@pytest.mark.parametrize("name, major", [("libLLVM.so.19.1", 19), ("libLLVM-19.so", 19), ("libLLVM-15.so.1", 15),
                                         ("libLLVM-14.0.6.so.1", 14), ("libLLVM.so", None)])
def test_llvm_major_from_file_names(name, major):
    assert backend._llvm_major(f"/usr/lib/x86_64-linux-gnu/{name}") == major


def test_the_loaded_llvm_is_new_enough():
    import drjit

    assert drjit.detail.llvm_version()[0] >= backend.MINIMUM_LLVM
    found = backend.find_libllvm()
    assert found is not None and backend._llvm_major(found) >= backend.MINIMUM_LLVM


def test_an_old_llvm_is_refused_with_the_fix_instead_of_aborting(tmp_path):
    old = sorted(glob.glob("/usr/lib/*-linux-gnu/libLLVM-15.so*") + glob.glob("/usr/lib/*-linux-gnu/libLLVM-16.so*"))
    if not old:
        pytest.skip("no libLLVM 15/16 on this machine to try")
    result = run_cli_process(["inspect", tmp_path], DRJIT_LIBLLVM_PATH=old[0])
    assert result.returncode == 2
    assert "aborts on x86-64" in result.stderr and "libllvm19" in result.stderr
    assert "Traceback" not in result.stderr


def test_a_missing_llvm_path_is_refused(tmp_path):
    result = run_cli_process(["inspect", tmp_path], DRJIT_LIBLLVM_PATH=str(tmp_path / "libLLVM.so"))
    assert result.returncode == 2 and "could not load libLLVM" in result.stderr


def _timeout_seen(code: str, **environment: str) -> str:
    """OPENBLAS_THREAD_TIMEOUT as a fresh interpreter sees it after running ``code``."""
    child = {key: value for key, value in os.environ.items() if key != "OPENBLAS_THREAD_TIMEOUT"}
    child.update(environment)
    result = subprocess.run([sys.executable, "-c", f"{code}; import os; print(os.environ.get('OPENBLAS_THREAD_TIMEOUT'))"],
                            env=child, capture_output=True, text=True, check=True)
    return result.stdout.strip()


def test_openblas_threads_stop_spinning_unless_the_user_chose_otherwise():
    assert _timeout_seen("import mi_nerf, numpy") == backend.OPENBLAS_THREAD_TIMEOUT == "4"
    assert _timeout_seen("import mi_nerf", OPENBLAS_THREAD_TIMEOUT="12") == "12"
    # OpenBLAS reads it when numpy loads: set afterwards it would only mislead, so it is not.
    assert _timeout_seen("import numpy, mi_nerf") == "None"


def test_cuda_without_a_gpu_is_a_clear_error(tmp_path):
    import drjit

    if drjit.has_backend(drjit.JitBackend.CUDA):
        pytest.skip("this machine has CUDA; the error path cannot be shown")
    result = run_cli_process(["inspect", tmp_path, "--backend", "cuda"])
    assert result.returncode == 2 and "CUDA backend is not available" in result.stderr


def test_switching_backend_in_one_process_is_refused():
    with pytest.raises(backend.BackendError, match="already active"):
        backend.use("cuda")


def test_dr_eval_traverses_a_record_dataclass():
    """Dr.Jit resolves a dataclass's annotations (``backend.Array3f``, ...) to traverse it."""
    import drjit as dr

    from mi_nerf.data.rays import RayBatch

    Float, Array3f = backend.Float, backend.Array3f
    assert Array3f is dr.llvm.ad.Array3f and backend.TensorXf is dr.llvm.ad.TensorXf  # the active backend's
    batch = RayBatch(Array3f(1, 2, 3) + Array3f(Float(0, 1)), Array3f(0, 0, 1), Float(1, 1) * 2, Array3f(0.5),
                     Float(1, 1) * 0.5)
    assert batch.z_scale.state == dr.VarState.Unevaluated
    dr.eval(batch)
    assert all(value.state == dr.VarState.Evaluated for value in (batch.origins.x, batch.z_scale, batch.alpha))
    with pytest.raises(AttributeError, match="no attribute 'Float16'"):
        backend.Float16


def test_vectors_and_columns_convert_both_ways():
    """An Array3f of R entries is the (3, R) tensor whose column j is entry j, and back."""
    import numpy as np

    vectors = backend.Array3f([1, 4], [2, 5], [3, 6])  # the entries (1, 2, 3) and (4, 5, 6)
    columns = backend.as_columns(vectors)
    assert type(columns) is backend.TensorXf
    np.testing.assert_array_equal(columns.numpy(), [[1, 4], [2, 5], [3, 6]])
    np.testing.assert_array_equal(backend.as_array3f(columns).numpy(), vectors.numpy())
    assert backend._autodiff_module() is backend._autodiff_module()


def test_columns_pass_gradients_and_compile_once_for_any_width():
    """as_columns and as_array3f keep the width out of their kernels: a new width compiles nothing."""
    import drjit as dr
    import numpy as np

    from support import kernels_compiled

    def round_trip(width):
        vectors = backend.Array3f(*(dr.arange(backend.Float, width) + row for row in range(3)))
        dr.enable_grad(vectors)
        dr.eval(vectors)
        return vectors, lambda: backend.as_array3f(backend.as_columns(vectors) * 2.0)

    dr.eval(round_trip(5)[1]())  # compiles
    vectors, function = round_trip(9)
    doubled, compiled = kernels_compiled(function)
    assert compiled == []
    np.testing.assert_array_equal(doubled.numpy(), 2.0 * vectors.numpy())
    dr.backward(dr.sum(doubled))
    np.testing.assert_array_equal(dr.grad(vectors).numpy(), np.full((3, 9), 2.0))
