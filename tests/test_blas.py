"""mi_nerf.fields.blas: the host-sgemm matrix product, its gradients, its route rule and fallbacks."""

import drjit as dr
import numpy as np
import pytest

from mi_nerf import backend
from mi_nerf.backend import Float, TensorXf
from mi_nerf.config import MLPFieldConfig
from mi_nerf.fields import blas
from mi_nerf.fields.mlp_field import MLPField

from support import run_script
from test_mlp_field import numpy_forward, random_inputs


def random(shape, seed=0, scale=1.0):
    return (scale * np.random.default_rng(seed).standard_normal(shape)).astype(np.float32)


def gradients(function, a, b, weights):
    """(C, dL/dA, dL/dB) of L = sum(function(A, B) * weights) for fresh leaf tensors A, B."""
    left, right = TensorXf(a), TensorXf(b)
    dr.enable_grad(left, right)
    product = function(left, right)
    dr.backward(dr.sum(product * TensorXf(weights), axis=None))
    return product.numpy(), left.grad.numpy(), right.grad.numpy()


# ---------------------------------------------------------------- the memory claims it relies on


def test_numpy_view_of_an_evaluated_tensor_is_zero_copy():
    tensor = TensorXf(dr.arange(Float, 12) * 1.0, (3, 4))
    dr.eval(tensor)
    view = tensor.numpy()
    assert view.flags.c_contiguous and view.dtype == np.float32
    assert tensor.numpy().ctypes.data == view.ctypes.data  # the same memory every time
    view[1, 2] = 42.0
    assert tensor.array[6] == 42.0  # a write through the view is seen by Dr.Jit: no copy


def test_tensor_from_a_contiguous_array_wraps_it_and_keeps_it_alive():
    array = random((64, 1000))
    expected = array.copy()
    tensor = TensorXf(array)
    assert tensor.numpy().ctypes.data == array.ctypes.data  # wrapped, not copied
    del array
    scratch = [np.full((64, 1000), 7.0, np.float32) for _ in range(20)]  # would reuse freed memory
    np.testing.assert_array_equal(tensor.numpy(), expected)
    assert len(scratch) == 20


# ---------------------------------------------------------------- agreement with Dr.Jit's @


@pytest.mark.parametrize("shape", [(128, 128, 5000), (64, 51, 3000), (1, 128, 9000), (3, 64, 7000), (37, 29, 1031)])
def test_product_and_both_gradients_match_drjit(shape):
    rows, inner, columns = shape
    a, b, weights = random((rows, inner), 1), random((inner, columns), 2), random((rows, columns), 3)
    with blas.force(True):
        host = gradients(blas.matmul, a, b, weights)
    reference = gradients(lambda x, y: x @ y, a, b, weights)
    exact = (a.astype(np.float64) @ b, (weights.astype(np.float64) @ b.T), a.T.astype(np.float64) @ weights)
    for name, ours, theirs, truth in zip(("C", "dA", "dB"), host, reference, exact):
        scale = np.abs(truth).max()
        np.testing.assert_allclose(ours, truth, atol=2e-6 * scale * np.sqrt(max(shape)), err_msg=name)
        np.testing.assert_allclose(ours, theirs, atol=2e-6 * scale * np.sqrt(max(shape)), err_msg=name)


def test_default_rule_on_the_mlp_shapes_matches_drjit_too():
    # Unforced: the products of 256-wide layers go to the host, the density head's input
    # gradient (inner dimension 1) and every product of narrower layers (the cpu preset's 128,
    # the fast preset's 64) stay on Dr.Jit; the result is the same either way.
    assert blas.host_pays(256, 256, 4096) and blas.host_pays(1, 256, 65536) and blas.host_pays(256, 65536, 63)
    assert not blas.host_pays(256, 1, 65536) and not blas.host_pays(128, 128, 65536)
    assert not blas.host_pays(64, 32, 18000) and not blas.host_pays(3, 64, 18000)
    # Without gradients (rendering) the isolated rule: every product with inner dimension >= 24.
    assert blas.host_pays(64, 32, 18000, differentiated=False) and blas.host_pays(3, 64, 18000, differentiated=False)
    assert not blas.host_pays(256, 1, 65536, differentiated=False)
    a, b, weights = random((1, 256), 4), random((256, 20000), 5), random((1, 20000), 6)
    ours = gradients(blas.matmul, a, b, weights)
    theirs = gradients(lambda x, y: x @ y, a, b, weights)
    for one, other in zip(ours, theirs):  # float32 sums of up to 20,000 terms: scaled tolerance
        np.testing.assert_allclose(one, other, atol=1e-6 * np.sqrt(20000) * np.abs(other).max())


def test_forward_mode_derivative():
    a, b = random((16, 32), 7), random((32, 2000), 8)
    da, db = random((16, 32), 9), random((32, 2000), 10)
    with blas.force(True):
        left, right = TensorXf(a), TensorXf(b)
        dr.enable_grad(left, right)
        product = blas.matmul(left, right)
        dr.set_grad(left, TensorXf(da))
        dr.set_grad(right, TensorXf(db))
        tangent = dr.forward_to(product)
    np.testing.assert_allclose(tangent.numpy(), da.astype(np.float64) @ b + a.astype(np.float64) @ db, rtol=1e-4, atol=1e-4)


# ---------------------------------------------------------------- finite differences


def test_product_gradient_matches_finite_differences():
    # L(A, B) = sum(W * (A @ B))^2 / 2: central differences in float64 of the same function.
    a, b, weights = random((8, 40), 11), random((40, 3000), 12), random((8, 3000), 13, 0.01)

    def loss64(x, y):
        return 0.5 * float(np.sum(weights * (x @ y))) ** 2

    with blas.force(True):
        left, right = TensorXf(a), TensorXf(b)
        dr.enable_grad(left, right)
        value = dr.sum(TensorXf(weights) * blas.matmul(left, right), axis=None)
        dr.backward(0.5 * value * value)
    step = 1e-4
    for tensor, index, which in ((left, (3, 17), 0), (left, (7, 0), 0), (right, (5, 2999), 1), (right, (39, 11), 1)):
        plus, minus = [a.astype(np.float64), b.astype(np.float64)], [a.astype(np.float64), b.astype(np.float64)]
        plus[which][index] += step
        minus[which][index] -= step
        numeric = (loss64(*plus) - loss64(*minus)) / (2 * step)
        assert tensor.grad.numpy()[index] == pytest.approx(numeric, rel=1e-3, abs=1e-5)


def test_two_layer_mlp_gradients_match_finite_differences():
    # y = w2 . softplus(W1 x + b1), loss = mean(y * c): every weight of both layers goes
    # through blas.matmul; softplus keeps the loss smooth for central differences.
    generator = np.random.default_rng(14)
    x = generator.uniform(-1, 1, (27, 4096)).astype(np.float32)
    w1, b1 = random((32, 27), 15, 0.3), random((32,), 16, 0.1)
    w2, c = random((4, 32), 17, 0.3), random((4, 4096), 18)

    def reference(p):
        hidden = np.logaddexp(0.0, p["w1"] @ x + p["b1"][:, None])
        return float(np.mean((p["w2"] @ hidden) * c))

    parameters = {"w1": TensorXf(w1), "b1": TensorXf(b1), "w2": TensorXf(w2)}
    dr.enable_grad(parameters)
    with blas.force(True):
        pre = blas.matmul(parameters["w1"], TensorXf(x)) + dr.reshape(parameters["b1"], (32, 1))
        hidden = dr.maximum(pre, 0.0) + dr.log(1.0 + dr.exp(-dr.abs(pre)))
        loss = dr.mean(blas.matmul(parameters["w2"], hidden) * TensorXf(c), axis=None)
    dr.backward(loss)
    arrays = {"w1": w1.astype(np.float64), "b1": b1.astype(np.float64), "w2": w2.astype(np.float64)}
    step = 1e-5
    for name, index in (("w1", (0, 0)), ("w1", (31, 26)), ("w1", (7, 13)), ("b1", (5,)), ("w2", (3, 31)), ("w2", (0, 9))):
        plus = {**arrays, name: arrays[name].copy()}
        minus = {**arrays, name: arrays[name].copy()}
        plus[name][index] += step
        minus[name][index] -= step
        numeric = (reference(plus) - reference(minus)) / (2 * step)
        assert parameters[name].grad.numpy()[index] == pytest.approx(numeric, rel=2e-3, abs=1e-6), (name, index)


def test_whole_field_on_the_host_route_matches_finite_differences_and_drjit():
    # The NeRF field with every product forced onto the host (the skip layer's weight
    # slices included), against central differences of the float64 reference and against
    # the same field on Dr.Jit's @.
    config = MLPFieldConfig(mlp_depth=4, width=32, skip_layer=1, direction_width=16, position_frequencies=2,
                            direction_frequencies=1)
    positions, directions = random_inputs(config, 64, seed=1)
    generator = np.random.default_rng(2)
    sigma_coefficients, rgb_coefficients = generator.normal(size=64), generator.normal(size=(3, 64))

    def run(route):
        field = MLPField(config, seed=5)
        parameters = field.parameters()
        dr.enable_grad(parameters)
        with blas.force(route):
            sigma, rgb = field(TensorXf(positions), TensorXf(directions))
            loss = dr.sum(sigma * TensorXf(sigma_coefficients.astype(np.float32)), axis=None) + dr.sum(
                rgb * TensorXf(rgb_coefficients.astype(np.float32)), axis=None)
            dr.backward(loss)
        return field, {name: value.grad.numpy() for name, value in parameters.items()}, sigma.numpy(), rgb.numpy()

    field, host, sigma, rgb = run(True)
    _, drjit, sigma_drjit, rgb_drjit = run(False)
    np.testing.assert_allclose(sigma, sigma_drjit, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(rgb, rgb_drjit, rtol=1e-5, atol=1e-6)
    for name in host:
        np.testing.assert_allclose(host[name], drjit[name], rtol=1e-4, atol=1e-5, err_msg=name)

    reference = field.to_numpy()

    def reference_loss(arrays):
        sigma_ref, rgb_ref = numpy_forward(arrays, config, positions, directions)
        return (sigma_ref * sigma_coefficients).sum() + (rgb_ref * rgb_coefficients).sum()

    step = 1e-5
    for name, index in [("trunk.0.weight", (3, 2)), ("trunk.2.weight", (7, 40)), ("trunk.2.weight", (9, 3)),
                        ("direction.weight", (5, 1)), ("direction.weight", (2, 40)), ("feature.weight", (1, 1))]:
        plus = {**reference, name: reference[name].astype(np.float64).copy()}
        minus = {**reference, name: reference[name].astype(np.float64).copy()}
        plus[name][index] += step
        minus[name][index] -= step
        numeric = (reference_loss(plus) - reference_loss(minus)) / (2 * step)
        assert host[name][index] == pytest.approx(numeric, rel=1e-3, abs=1e-4), (name, index)


# ---------------------------------------------------------------- reproducibility


@pytest.mark.parametrize("threads", [1, 2])
def test_host_products_are_bitwise_reproducible(threads):
    # OpenBLAS splits the output between threads, never an inner sum: the same bits every
    # call at a fixed thread count, for the forward product and both gradients.
    previous = dr.thread_count()
    dr.set_thread_count(threads)
    try:
        a, b, weights = random((128, 128), 19), random((128, 50000), 20), random((128, 50000), 21)
        with blas.force(True):
            runs = [gradients(blas.matmul, a, b, weights) for _ in range(3)]
        assert blas.info()["threads"] in (threads, None)
    finally:
        dr.set_thread_count(previous)
    for run in runs[1:]:
        for ours, first in zip(run, runs[0]):
            np.testing.assert_array_equal(ours, first)


# ---------------------------------------------------------------- inputs of every kind


def test_column_slices_of_a_weight_route_their_gradients_to_the_right_columns():
    # layers.affine's skip layer: W[:, :split] @ h + W[:, split:] @ gamma (slices are gathers).
    weight, hidden, extra = random((32, 40), 22), random((30, 5000), 23), random((10, 5000), 24)
    weights = random((32, 5000), 25)

    def split_product(w):
        return blas.matmul(w[:, :30], TensorXf(hidden)) + blas.matmul(w[:, 30:], TensorXf(extra))

    with blas.force(True):
        tensor = TensorXf(weight)
        dr.enable_grad(tensor)
        dr.backward(dr.sum(split_product(tensor) * TensorXf(weights), axis=None))
    full = np.concatenate([hidden, extra]).astype(np.float64)
    np.testing.assert_allclose(tensor.grad.numpy(), weights @ full.T, rtol=1e-4, atol=1e-3)


def test_unevaluated_inputs_and_transposed_views():
    a, b = random((48, 64), 26), random((64, 3000), 27)
    with blas.force(True):
        left = TensorXf(a) * 2.0 + 1.0  # not evaluated yet
        right = dr.transpose(TensorXf(np.ascontiguousarray(b.T)))  # (64, 3000), built from its transpose
        assert left.array.state != dr.VarState.Evaluated
        product = blas.matmul(left, right)
    np.testing.assert_allclose(product.numpy(), (2.0 * a.astype(np.float64) + 1.0) @ b, rtol=1e-4, atol=1e-3)


@pytest.mark.parametrize("shape", [(16, 32, 0), (16, 0, 100), (0, 8, 100)])
def test_zero_width_products_behave_like_drjit(shape):
    # An empty batch (every sample culled) or an empty inner dimension: the same shape and
    # values as Dr.Jit's @ (zeros), and, like it, no gradient edge from an empty tensor.
    rows, inner, columns = shape
    for route in (True, None):
        left, right = TensorXf(random((rows, inner), 28)), TensorXf(random((inner, columns), 29))
        dr.enable_grad(left, right)
        with blas.force(route):
            product = blas.matmul(left, right)
        reference = left @ right
        assert product.shape == reference.shape == (rows, columns)
        np.testing.assert_array_equal(product.numpy(), reference.numpy())
        assert dr.grad_enabled(product) == dr.grad_enabled(reference)
        if rows and columns:  # an empty inner dimension: the gradients are empty or zero
            dr.backward(dr.sum(product, axis=None), flags=dr.ADFlag.Default | dr.ADFlag.AllowNoGrad)
            assert not np.any(left.grad.numpy()) and not np.any(right.grad.numpy())


def test_forward_only_rendering_creates_no_custom_op(monkeypatch):
    a, b = TensorXf(random((64, 64), 31)), TensorXf(random((64, 5000), 32))
    dr.enable_grad(a)

    def no_custom_op(*args, **kwargs):
        raise AssertionError("a CustomOp was created under dr.suspend_grad()")

    monkeypatch.setattr(blas._HostMatMul, "eval", no_custom_op)
    with dr.suspend_grad(), blas.force(True):
        product = blas.matmul(a, b)
    assert not dr.grad_enabled(product)
    np.testing.assert_allclose(product.numpy(), a.numpy().astype(np.float64) @ b.numpy(), rtol=1e-4, atol=1e-3)


def test_cuda_and_unsupported_inputs_fall_back_to_drjit(monkeypatch):
    def no_host(*args, **kwargs):
        raise AssertionError("the host route was taken")

    a, b = TensorXf(random((64, 64), 33)), TensorXf(random((64, 5000), 34))
    with monkeypatch.context() as patch:
        patch.setattr(blas, "host_product", no_host)
        patch.setattr(backend, "active", lambda: "cuda")
        with blas.force(True):
            np.testing.assert_array_equal(blas.matmul(a, b).numpy(), (a @ b).numpy())
    with monkeypatch.context() as patch:
        patch.setattr(blas, "host_product", no_host)
        with blas.force(True), dr.scoped_set_flag(dr.JitFlag.ForbidSynchronization, True):
            product = blas.matmul(a, b)
        np.testing.assert_array_equal(product.numpy(), (a @ b).numpy())
        from drjit.llvm.ad import TensorXf64

        double = TensorXf64(random((8, 8), 35))
        with blas.force(True):
            assert type(blas.matmul(double, double)) is TensorXf64


def test_profile_records_roles_and_shapes():
    a, b = random((32, 48), 36), random((48, 4096), 37)
    with blas.force(True), blas.profile() as records:
        gradients(blas.matmul, a, b, random((32, 4096), 38))
    roles = {(role, rows, inner, columns) for role, rows, inner, columns, *_ in records}
    assert roles == {("forward", 32, 48, 4096), ("grad_a", 32, 4096, 48), ("grad_b", 48, 32, 4096)}
    assert all(value >= 0 for record in records for value in record[4:])


def test_the_step_profile_counts_the_hash_tables_gradient_as_backward_not_adam(sphere_dataset):
    """Dr.Jit defers the hash table's gradient (a scatter-add over points x levels) until Adam
    reads it; the profile evaluates it in the backward stage, so no Adam kernel is wider than
    the largest parameter. 4096 rays x 16 samples x 4 levels of lanes against a table of at
    most 4 x 2^10 x 2 entries, so the scatter would be the wider."""
    import json

    completed = run_script("bench/profile_step.py", "--preset", "tiny", "--data", sphere_dataset, "--steps", "1",
                           "--warmup", "1", "--threads", "2", "--set", "field.kind=hash",
                           "--set", "field.levels=4", "--set", "field.table_size_log2=10",
                           "--set", "sampling.rays_per_step=4096", timeout=300)
    summary = json.loads(completed.stdout.strip().splitlines()[-1])
    largest = summary["largest_kernel_by_stage"]
    scatter = "backward: scatter-adds (hash table and bias gradients, atomics)"
    assert largest[scatter] > 4 * summary["largest_parameter"]
    assert 0 < largest["adam"] <= summary["largest_parameter"]


def test_the_step_profile_runs_and_accounts_for_its_host_products(sphere_dataset):
    """scripts/bench/profile_step.py end to end on the tiny preset, every product on the host: its
    last line is the JSON summary, with every host product's shape and a total that the
    listed products make up."""
    import json

    completed = run_script("bench/profile_step.py", "--preset", "tiny", "--data", sphere_dataset, "--steps", "1",
                           "--warmup", "1", "--threads", "1", "--route", "host", timeout=300)
    summary = json.loads(completed.stdout.strip().splitlines()[-1])
    assert summary["plain_step_ms"] > 0 and summary["gemms"]
    assert {"forward", "dW", "dX"} <= {gemm["role"] for gemm in summary["gemms"]}
    assert sum(gemm["ms"] for gemm in summary["gemms"]) == pytest.approx(summary["host_gemm_ms"], rel=0.01)
