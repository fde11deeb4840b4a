"""The building blocks the fields share: affine maps, activations, initialisation.

Tensors are feature-major: a layer maps a (channels_in, N) TensorXf to (channels_out, N),
N = rays x samples, as one matrix product ``W @ h`` over the whole batch (the fast path on
the CPU). Weights are (out, in), biases (out,).
"""

from __future__ import annotations

from typing import Mapping

import drjit as dr
import numpy as np

from mi_nerf.fields import blas


def relu(values):
    """max(x, 0), element-wise."""
    return dr.maximum(values, 0.0)


def softplus(values):
    """log(1 + e^x), written max(x, 0) + log(1 + e^-|x|) so it never overflows."""
    return dr.maximum(values, 0.0) + dr.log(1.0 + dr.exp(-dr.abs(values)))


def sigmoid(values):
    """1 / (1 + e^-x), written 0.5 tanh(x / 2) + 0.5: its derivative has no inf / inf for x << 0."""
    return dr.fma(dr.tanh(0.5 * values), 0.5, 0.5)


def affine(parameters: Mapping, name: str, inputs, extra_inputs=None, deterministic: bool = False):
    """W @ inputs + b with W = parameters[name + '.weight'] (out, in), b = ...'.bias' (out,).

    With ``extra_inputs`` it computes W @ concat(inputs, extra_inputs) + b with W split by
    columns, which is the same affine map without materialising the (in, N) concatenation.
    The bias is broadcast over the N columns; its gradient then sums N contributions per
    entry with atomic adds, whose order varies between threads. ``deterministic`` adds it as
    the product b @ ones(1, N) instead, whose gradient is a matrix product: bitwise
    reproducible, a few percent slower. The weight products go through
    :func:`mi_nerf.fields.blas.matmul` (the host sgemm on LLVM where that measures faster; Dr.Jit's
    ``@`` otherwise and on CUDA).
    """
    weight = parameters[f"{name}.weight"]
    bias = dr.reshape(parameters[f"{name}.bias"], (weight.shape[0], 1))
    if extra_inputs is None:
        product = blas.matmul(weight, inputs)
    else:
        split = inputs.shape[0]
        product = blas.matmul(weight[:, :split], inputs) + blas.matmul(weight[:, split:], extra_inputs)
    if deterministic:
        return product + bias @ dr.ones(type(product), (1, product.shape[1]))
    return product + bias


def uniform_weights(shape: tuple[int, ...], gain: float, generator: np.random.Generator) -> np.ndarray:
    """U(-sqrt(3 gain / fan_in), +sqrt(3 gain / fan_in)) of ``shape`` (out, in), float32.

    gain = 2 (He/Kaiming) keeps the mean square of ReLU activations constant with depth;
    gain = 1 gives unit-variance linear outputs.
    """
    bound = np.sqrt(3.0 * gain / shape[1])
    return generator.uniform(-bound, bound, size=shape).astype(np.float32)


def check_rows(tensor, rows: int, name: str) -> None:
    """Raise ValueError unless ``tensor`` is a (rows, N) tensor."""
    if len(tensor.shape) != 2 or tensor.shape[0] != rows:
        raise ValueError(f"{name}: expected shape ({rows}, N), got {tuple(tensor.shape)}")
