"""The hand-written weight gradients of transpose_jax.models.matmul against autodiff."""

from __future__ import annotations

import re

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from transpose_jax.models import matmul


def rel_err(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-30))


@pytest.mark.parametrize("copy_depth", [0, 10**9], ids=["transposed-operand", "copy"])
@pytest.mark.parametrize("c_in, c_out", [(7, 4), (4, 7)])
@pytest.mark.parametrize("copy_a", [True, False])
@pytest.mark.parametrize("result_rows", [1, 10**9], ids=["copied-result", "no-copied-result"])
def test_weight_gradient_is_a_transposed_product(
    copy_depth, c_in, c_out, copy_a, result_rows, monkeypatch
):
    monkeypatch.setattr(matmul, "COPY_GEMM_MAX_DEPTH", copy_depth)
    monkeypatch.setattr(matmul, "COPY_RESULT_MIN_ROWS", result_rows)
    rng = np.random.default_rng(0)
    a = rng.normal(size=(13, c_in)).astype(np.float32)
    b = rng.normal(size=(13, c_out)).astype(np.float32)
    got = jax.jit(lambda a, b: matmul.weight_gradient(a, b, copy_a))(a, b)
    assert got.shape == (c_in, c_out)
    assert rel_err(got, a.T @ b) < 1e-6


@pytest.mark.parametrize("copy_depth", [0, 10**9], ids=["transposed-operand", "copy"])
def test_linear_matches_autodiff_over_leading_dimensions(copy_depth, monkeypatch):
    monkeypatch.setattr(matmul, "COPY_GEMM_MAX_DEPTH", copy_depth)
    rng = np.random.default_rng(1)
    x = jnp.asarray(rng.normal(size=(2, 5, 6)), jnp.float32)
    kernel = jnp.asarray(rng.normal(size=(6, 3)), jnp.float32)

    def loss(f):
        return lambda x, kernel: jnp.sum(jnp.sin(f(x, kernel)))

    np.testing.assert_allclose(matmul.linear(x, kernel), x @ kernel, rtol=1e-6)
    got = jax.jit(jax.grad(loss(matmul.linear), (0, 1)))(x, kernel)
    want = jax.grad(loss(jnp.matmul), (0, 1))(x, kernel)
    for g, w in zip(got, want, strict=True):
        assert g.shape == w.shape and rel_err(g, w) < 1e-5


def test_dense_with_the_dot_general_is_the_same_layer():
    """``nn.Dense(dot_general=matmul.dot_general)``: same parameters, outputs and gradients."""
    x = jnp.asarray(np.random.default_rng(2).normal(size=(3, 4, 8)), jnp.float32)
    plain, ours = nn.Dense(5), nn.Dense(5, dot_general=matmul.dot_general)
    variables = plain.init(jax.random.key(0), x)
    assert jax.tree.structure(variables) == jax.tree.structure(ours.init(jax.random.key(0), x))

    def loss(model):
        return lambda v: jnp.sum(model.apply(v, x) ** 2)

    np.testing.assert_allclose(ours.apply(variables, x), plain.apply(variables, x), rtol=1e-6)
    got, want = jax.grad(loss(ours))(variables), jax.grad(loss(plain))(variables)
    for g, w in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        assert rel_err(g, w) < 1e-5


def test_dot_general_passes_other_contractions_to_lax():
    """A batched contraction is not a dense layer: it goes to ``lax.dot_general`` unchanged."""
    rng = np.random.default_rng(3)
    a = jnp.asarray(rng.normal(size=(2, 3, 4)), jnp.float32)
    b = jnp.asarray(rng.normal(size=(2, 4, 5)), jnp.float32)
    dims = (((2,), (1,)), ((0,), (0,)))
    np.testing.assert_allclose(
        matmul.dot_general(a, b, dims), jax.lax.dot_general(a, b, dims), rtol=1e-6
    )
    assert "custom_vjp" not in str(
        jax.make_jaxpr(lambda a, b: matmul.dot_general(a, b, dims))(a, b)
    )


def test_a_dense_layer_over_few_tokens_trains_on_plain_matmuls():
    """The encoder's FFN at 640×480, batch 2 (600 tokens, 256 → 2048): its weight gradient is a
    plain matmul on a copy, never XLA's transposed-lhs matmul (half the speed on CPU)."""
    x = jax.ShapeDtypeStruct((2, 300, 256), jnp.float32)
    kernel = jax.ShapeDtypeStruct((256, 2048), jnp.float32)
    assert matmul.copy_gemm(600, 256)
    loss = jax.grad(lambda k, x: jnp.sum(matmul.linear(x, k) ** 2))
    hlo = jax.jit(loss).lower(kernel, x).compile().as_text()
    dims = re.findall(r" dot\(.*?lhs_contracting_dims=\{(\d+)\}", hlo)
    assert dims and "0" not in dims, dims


def test_a_bottleneck_first_conv_over_many_rows_trains_on_plain_matmuls():
    """Layer 3's first 1×1 at 640×480, batch 2 (2,400 rows, 1024 → 256: ``g`` the narrower
    operand): its weight gradient is a plain matmul on a copy, never XLA's transposed-lhs
    matmul (below ``COPY_RESULT_MIN_ROWS`` it is that one)."""
    x = jax.ShapeDtypeStruct((2400, 1024), jnp.float32)
    kernel = jax.ShapeDtypeStruct((1024, 256), jnp.float32)
    assert matmul.copy_gemm(2400, 256) and 2400 >= matmul.COPY_RESULT_MIN_ROWS
    loss = jax.grad(lambda k, x: jnp.sum(matmul.linear(x, k) ** 2))
    hlo = jax.jit(loss).lower(kernel, x).compile().as_text()
    dims = re.findall(r" dot\(.*?lhs_contracting_dims=\{(\d+)\}", hlo)
    assert dims and "0" not in dims, dims
