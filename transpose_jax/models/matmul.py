"""Weight gradients as the matmuls XLA CPU runs fastest: the dense layers' and 1×1 convs' kernels.

The weight gradient of ``y = x @ W`` (``x [N, I]``, ``W [I, O]``, N the rows: tokens or output
positions) is ``xᵀ g``, a sum over the N rows. Autodiff lowers it to a matmul with a transposed
operand (``dot`` contracting both operands' first dimension), which XLA CPU runs on Eigen; the
plain ``[m, N] @ [N, M]`` form runs on YNNPACK at the forward's speed. Single matmuls on one
core of the 2-core AMD EPYC, medians of 8–15 (BENCHMARKS.md, "Attempts"):

==================  ============================  =========================  ================
N × I × O           transposed operand, x first   transposed operand, g      plain, on a copy
                                                  first (result transposed)
==================  ============================  =========================  ================
2,400 × 256 × 1,024  30.8 ms                       25.7 ms                    17.2 ms (of x)
2,400 × 1,024 × 256  25.4 ms                       30.6 ms                    17.3 ms (of g)
38,400 × 64 × 256    18.2 ms                       32.8 ms                    29.2 ms (of x)
38,400 × 256 × 64    34.7 ms                       17.7 ms                    22.9 ms (of g)
==================  ============================  =========================  ================

A result computed transposed (``(gᵀ x)ᵀ``) costs again where it is used: XLA fuses the transpose
into each of the optimiser's elementwise updates, which then read the gradient across its rows
(AdamW's fusions of layer 3's ``[1024, 256]`` kernels at 320×240: 62 ms a step against 7.6 ms
read in order). So :func:`weight_gradient` takes the copy only of ``x`` (when it is the narrower
operand and ``N ≤ COPY_GEMM_MAX_DEPTH · I``), the transposed result only over long sums, where
it is small against the matmul, and otherwise the transposed-operand matmul with ``x`` first —
except where ``g`` is the narrower operand over at least ``COPY_RESULT_MIN_ROWS`` rows (the
bottlenecks' first 1×1s at 640×480: 762 ms of a 7.9 s step on Eigen): there the plain matmul on
a copy of ``g`` runs, and its transposed result is written out once in the kernel's order by
dividing it by an array of ones behind an optimisation barrier, which XLA neither folds nor
fuses into several consumers (a scalar 1 it rewrites into a shared reciprocal multiply and
fuses into every AdamW update). TransPose-R101 train step at 640×480, batch 2: 1.015–1.032×;
at 320×240 1.000–1.023× (BENCHMARKS.md, "Attempts").
Whole TransPose-R101 train step, one core: op time 10.1 → 8.1 s at 640×480 and 2.41 → 2.23 s at
320×240, batch 2. :func:`linear` is ``x @ W`` with that weight gradient; :func:`dot_general` is
the same as a drop-in for ``flax.linen.Dense(dot_general=...)``. Both are reverse-mode only, as
any ``jax.custom_vjp``.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from jax import lax

#: A weight gradient over N rows takes the plain matmul on a transposed copy of the narrower
#: operand (m columns) only while N ≤ this · m (module doc).
COPY_GEMM_MAX_DEPTH = 100


#: ... and when ``b`` is the narrower one, only over at least this many rows (module doc).
COPY_RESULT_MIN_ROWS = 2048


def copy_gemm(rows: int, narrow: int) -> bool:
    """Whether a weight gradient summing ``rows`` rows, whose narrower operand has ``narrow``
    columns, runs as a plain matmul on a transposed copy (:data:`COPY_GEMM_MAX_DEPTH`)."""
    return rows <= COPY_GEMM_MAX_DEPTH * narrow


def weight_gradient(a: jax.Array, b: jax.Array, copy_a: bool = True) -> jax.Array:
    """``a [N, I]``, ``b [N, O]`` → ``aᵀ b [I, O]``, the sum over the N rows (module doc).

    ``copy(aᵀ) @ b``, a plain matmul on a transposed copy of ``a``, when ``a`` is the narrower
    operand (I ≤ O), :func:`copy_gemm` holds and ``copy_a``; ``(bᵀ a)ᵀ`` when ``b`` is the narrower
    one over a long sum; ``(copy(bᵀ) @ a)ᵀ`` materialised in ``[I, O]`` order when ``b`` is the
    narrower one over at least :data:`COPY_RESULT_MIN_ROWS` rows (and :func:`copy_gemm`);
    otherwise the transposed-operand matmul ``aᵀ b`` as autodiff writes it.
    Optimisation barriers keep XLA from folding the copy, or the final transpose, back into the
    matmul's dimension numbers.
    """
    n, i, o = a.shape[0], a.shape[1], b.shape[1]
    if copy_a and i <= o and copy_gemm(n, i):
        return lax.optimization_barrier(a.T) @ b
    if o < i and not copy_gemm(n, o):
        return lax.optimization_barrier(lax.dot_general(b, a, (((0,), (0,)), ((), ())))).T
    if o < i and n >= COPY_RESULT_MIN_ROWS:
        # Plain matmul on a copy of bᵀ; the barrier keeps layout assignment from writing its
        # result transposed (which only Eigen's dot can); the transpose is then materialised
        # once, in the kernel's layout, by a division by an array of ones (resnet.materialised).
        t = lax.optimization_barrier(lax.optimization_barrier(b.T) @ a).T
        return t / lax.optimization_barrier(jnp.ones(t.shape, t.dtype))
    return lax.dot_general(a, b, (((0,), (0,)), ((), ())))


@jax.custom_vjp
def linear(x: jax.Array, kernel: jax.Array) -> jax.Array:
    """``x [..., I] @ kernel [I, O]`` → ``[..., O]``, its weight gradient by
    :func:`weight_gradient` over the flattened leading dimensions."""
    return x @ kernel


def _linear_fwd(x: jax.Array, kernel: jax.Array):
    return linear(x, kernel), (x, kernel)


def _linear_bwd(res: tuple[jax.Array, jax.Array], g: jax.Array):
    x, kernel = res
    dx = lax.dot_general(g, kernel, (((g.ndim - 1,), (1,)), ((), ())))
    dk = weight_gradient(x.reshape(-1, x.shape[-1]), g.reshape(-1, g.shape[-1]))
    return dx.astype(x.dtype), dk.astype(kernel.dtype)


linear.defvjp(_linear_fwd, _linear_bwd)


def dot_general(
    lhs: jax.Array,
    rhs: jax.Array,
    dimension_numbers: Any,
    precision: Any = None,
    preferred_element_type: Any = None,
) -> jax.Array:
    """``lax.dot_general`` for ``flax.linen.Dense(dot_general=...)``: the dense contraction
    ``lhs [..., I]`` · ``rhs [I, O]`` runs as :func:`linear`; anything else (a batch dimension, a
    precision or result type) as ``lax.dot_general`` itself."""
    dense = (((lhs.ndim - 1,), (0,)), ((), ()))
    if (
        tuple(map(tuple, dimension_numbers[0])) == dense[0]
        and not dimension_numbers[1][0]
        and rhs.ndim == 2
        and precision is None
        and preferred_element_type is None
    ):
        return linear(lhs, rhs)
    return lax.dot_general(lhs, rhs, dimension_numbers, precision, preferred_element_type)
