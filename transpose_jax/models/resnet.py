"""ResNet-18/34/50/101 backbone (torchvision v1.5 layout) with frozen batch norm, NHWC.

The detector's and the depth network's feature extractor (TransPose, arXiv 2307.05561, Sec. III-A:
"a ResNet backbone ... produces a lower-resolution activation map"). Layout and names follow
torchvision so :mod:`transpose_jax.convert` maps a PyTorch state dict by name:

- ``params``: ``conv1/kernel``, ``layer{i}_{j}/conv{k}/kernel``,
  ``layer{i}_{j}/downsample_0/kernel`` (kernels ``[kh, kw, C_in, C_out]``; no conv has a bias).
- ``batch_stats`` (frozen, never trained): ``bn1/{mean,var,scale,bias}``,
  ``layer{i}_{j}/bn{k}/...``, ``layer{i}_{j}/downsample_1/...`` (each ``[C]``).

v1.5 means the stride of a bottleneck sits in its 3×3 conv (``conv2``). Batch norm is the DETR
``FrozenBatchNorm2d``: ``y = (x − mean) · scale / sqrt(var + 1e-5) + bias`` with all four tensors
fixed; its multiplier is folded into the conv kernel (``[C_out]`` multiplies, not ``[B, H, W, C]``).
1×1 convolutions are an einsum over channels (stride by slicing): on XLA CPU the weight gradient
of a lone 1×1 conv is 3–11× faster that way than as ``lax.conv`` (``benchmarks/bench_models.py``;
``PERF-NOTES.md``), and never slower forward.

Convolutions get hand-written weight gradients (``jax.custom_vjp``; the forward and the input
gradient are the usual ones): XLA CPU lowers a conv's weight gradient to a convolution whose
window is the whole feature map and whose "features" are the batch, and an einsum's to a matmul
with a transposed operand, both slower than plain matmuls where the maps are large or the sums
short:

- :func:`conv1x1`, every 1×1: the weight gradient ``xᵀ g`` by
  :func:`transpose_jax.models.matmul.weight_gradient` (a plain matmul on a transposed copy of
  ``x`` over few positions, the transposed-operand matmul otherwise; its module doc);
- :func:`conv_kxk` (3×3), from :data:`TAP_GRAD_MIN_MACS` multiply-adds per tap
  ``B·H_out·W_out·C_in·C_out``: k² matmuls ``gᵀ x_tap`` over the shifted (strided, dilated) views
  of the padded input, on one transposed copy of ``g`` under the same rule. A ResNet stage halves
  the side and doubles the channels, so every 3×3 of a backbone has the same count and they
  switch together: all of ResNet-101's at 640×480, batch 2 (157 M), none at 320×240 (39 M).

Measured on one core, the whole TransPose-R101 train step in separate processes, interleaved A/B
(BENCHMARKS.md "Attempts"): on the 2-core AMD EPYC (AVX2), taps for every 3×3 at 640×480 are
1.12× faster than the earlier rule (4,096 positions: layer 2 only), where XLA's whole-map
convolution took 80–120 ms for each 3×3 weight gradient of layer 3 (2.8 GFLOP); at 320×240 they
were 0.97× (layers 2–4), so small maps keep XLA's.

Padding: given ``mask`` (True = real pixel, padding at the bottom/right), every spatial operation
(the 7×7 stem, the max pool, every 3×3 conv) sees zeros at padded positions, exactly as if the
image were alone and zero-padded by the conv itself. An image padded inside a batch therefore gives
the same features on its real pixels as the image alone, when its real size is a multiple of the
output stride (32, or 16 with ``dilation``). Features at padded positions are zero.
"""

from __future__ import annotations

import functools
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
from jax import lax

from transpose_jax.models import matmul

BN_EPS = 1e-5
#: Multiply-adds of one tap of a 3×3 weight gradient (B·H_out·W_out·C_in·C_out) from which the
#: conv takes :func:`conv_kxk`'s k² tap matmuls; below, XLA's own weight gradient is faster.
TAP_GRAD_MIN_MACS = 2**26
_DIMENSIONS = ("NHWC", "HWIO", "NHWC")

# depth -> (block kind, blocks per stage)
SPECS: dict[int, tuple[str, tuple[int, int, int, int]]] = {
    18: ("basic", (2, 2, 2, 2)),
    34: ("basic", (3, 4, 6, 3)),
    50: ("bottleneck", (3, 4, 6, 3)),
    101: ("bottleneck", (3, 4, 23, 3)),
}
EXPANSION = {"basic": 1, "bottleneck": 4}


def feature_channels(depth: int, width: int = 64) -> dict[str, int]:
    """Channels of the C1..C5 maps of ``ResNet(depth, width)`` (C1, the stem's, = width;
    C5 = 8·width·expansion)."""
    kind, _ = _spec(depth)
    return {"C1": width} | {f"C{i + 2}": width * 2**i * EXPANSION[kind] for i in range(4)}


def output_stride(dilation: bool = False) -> int:
    """Stride of C5: 32, or 16 when the last stage is dilated (DC5)."""
    return 16 if dilation else 32


def feature_mask(mask: jax.Array, stride: int) -> jax.Array:
    """Padding mask ``bool[B, H, W]`` (True = real) at a feature stride → ``[B, ⌈H/s⌉, ⌈W/s⌉]``.

    A feature position is real when the pixel under its receptive-field centre (``i·s``) is real;
    this is also the size every stride-2 layer of the network produces (``⌈H/2⌉``).
    """
    return mask[:, ::stride, ::stride]


def frozen_param_patterns(prefix: str = "backbone") -> tuple[str, ...]:
    """Regexes of the parameters DETR keeps frozen: the stem conv and ``layer1``.

    They are searched in ``"/"``-joined parameter paths (``backbone/layer1_0/conv1/kernel``), the
    convention of ``optim.parameter_labels`` and ``config.optimizer.frozen_patterns``. ``prefix``
    is the ResNet's module name in the enclosing model (``"backbone"`` in
    :class:`~transpose_jax.models.detector.TransPose`); ``""`` anchors them for a bare
    :class:`ResNet`. Batch norm needs no pattern: it lives in ``batch_stats`` and is never trained.
    """
    head = f"{prefix}/" if prefix else "^"
    return (f"{head}conv1/", f"{head}layer1_")


def _spec(depth: int) -> tuple[str, tuple[int, int, int, int]]:
    if depth not in SPECS:
        raise ValueError(f"ResNet depth={depth} is not supported; choose one of {sorted(SPECS)}")
    return SPECS[depth]


def _masked(x: jax.Array, mask: jax.Array | None) -> jax.Array:
    """Zero padded positions; ``mask`` is ``[B, H, W]`` bool at the resolution of ``x``."""
    if mask is None:
        return x
    return x * mask[..., None].astype(x.dtype)


def _strided(x: jax.Array, stride: int) -> jax.Array:
    return x[:, ::stride, ::stride] if stride > 1 else x


@functools.partial(jax.custom_vjp, nondiff_argnums=(2,))
def conv1x1(x: jax.Array, kernel: jax.Array, stride: int = 1) -> jax.Array:
    """1×1 convolution ``x [B, H, W, C_in]``, ``kernel [C_in, C_out]`` →
    ``[B, ⌈H/stride⌉, ⌈W/stride⌉, C_out]``: the einsum over channels of the strided input, with
    the matmul weight gradient of the module doc (reverse mode only, as any ``custom_vjp``)."""
    return jnp.einsum("bhwc,cd->bhwd", _strided(x, stride), kernel)


def _conv1x1_fwd(x: jax.Array, kernel: jax.Array, stride: int):
    return conv1x1(x, kernel, stride), (x, kernel)


def _conv1x1_bwd(stride: int, res: tuple[jax.Array, jax.Array], g: jax.Array):
    x, kernel = res
    dxs = jnp.einsum("bhwd,cd->bhwc", g, kernel)
    dx = jax.vjp(lambda v: _strided(v, stride), x)[1](dxs)[0] if stride > 1 else dxs
    xs = _strided(x, stride)
    # A strided input is not copied: its copy once re-computed a frozen stage's residual chain
    # (71 ms for layer2_0's downsample at 640×480), and since block outputs are computed once
    # (materialised) copying it measures the same (BENCHMARKS.md "Attempts"), so the
    # transposed-operand matmul stays.
    dk = matmul.weight_gradient(
        xs.reshape(-1, x.shape[-1]), g.reshape(-1, g.shape[-1]), stride == 1
    )
    return dx, dk.astype(kernel.dtype)


conv1x1.defvjp(_conv1x1_fwd, _conv1x1_bwd)


def _conv(x: jax.Array, kernel: jax.Array, stride: int, dilation: int) -> jax.Array:
    pad = dilation * (kernel.shape[0] - 1) // 2
    return lax.conv_general_dilated(
        x,
        kernel,
        window_strides=(stride, stride),
        padding=((pad, pad), (pad, pad)),
        rhs_dilation=(dilation, dilation),
        dimension_numbers=_DIMENSIONS,
    )


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def conv_kxk(x: jax.Array, kernel: jax.Array, stride: int = 1, dilation: int = 1) -> jax.Array:
    """k×k convolution ``x [B, H, W, C_in]``, ``kernel [k, k, C_in, C_out]`` (``lax.conv``, padding
    ``dilation·(k−1)/2``) whose weight gradient is the k² matmuls ``gᵀ x_tap`` of the module doc;
    the input gradient is XLA's (reverse mode only, as any ``custom_vjp``)."""
    return _conv(x, kernel, stride, dilation)


def _conv_kxk_fwd(x: jax.Array, kernel: jax.Array, stride: int, dilation: int):
    return conv_kxk(x, kernel, stride, dilation), (x, kernel)


def _conv_kxk_bwd(stride: int, dilation: int, res: tuple[jax.Array, jax.Array], g: jax.Array):
    x, kernel = res
    k, _, c_in, c_out = kernel.shape
    dx = jax.vjp(lambda v: _conv(v, kernel, stride, dilation), x)[1](g)[0]
    pad = dilation * (k - 1) // 2
    xp = jnp.pad(x, ((0, 0), (pad, pad), (pad, pad), (0, 0)))
    h_out, w_out = g.shape[1], g.shape[2]
    g_t = g.reshape(-1, c_out).T  # [C_out, N], shared by the k² taps
    if matmul.copy_gemm(g_t.shape[1], min(c_in, c_out)):
        g_t = lax.optimization_barrier(g_t)  # one transposed copy, k² plain matmuls
    taps = []
    for i in range(k):
        for j in range(k):
            a, b = i * dilation, j * dilation
            rows = slice(a, a + stride * (h_out - 1) + 1, stride)
            cols = slice(b, b + stride * (w_out - 1) + 1, stride)
            taps.append(g_t @ xp[:, rows, cols].reshape(-1, c_in))  # [C_out, C_in]
    dk = lax.optimization_barrier(jnp.stack(taps)).transpose(0, 2, 1)  # [k², C_in, C_out]
    return dx, dk.reshape(kernel.shape).astype(kernel.dtype)


conv_kxk.defvjp(_conv_kxk_fwd, _conv_kxk_bwd)


def _pool_taps(padded: jax.Array, rows: int, cols: int) -> list[jax.Array]:
    """The 9 windows' taps ``[B, rows, cols, C]`` of a 3×3, stride-2 pool, row-major."""
    return [
        padded[:, i : i + 2 * rows - 1 : 2, j : j + 2 * cols - 1 : 2]
        for i in range(3)
        for j in range(3)
    ]


def _pool_padded(x: jax.Array) -> tuple[jax.Array, int, int]:
    rows, cols = -(-x.shape[1] // 2), -(-x.shape[2] // 2)
    pad = ((0, 0), (1, 2 * rows - x.shape[1]), (1, 2 * cols - x.shape[2]), (0, 0))
    return jnp.pad(x, pad, constant_values=-jnp.inf), rows, cols


@jax.custom_vjp
def max_pool(x: jax.Array) -> jax.Array:
    """The stem's 3×3 max pool, stride 2, padding 1 (``-inf``): ``[B, H, W, C]`` →
    ``[B, ⌈H/2⌉, ⌈W/2⌉, C]``, equal to ``nn.max_pool(x, (3, 3), (2, 2), ((1, 1), (1, 1)))``.

    The forward is the maximum of the 9 strided taps; the gradient of each output goes to the
    first tap (row-major) that attains it, as XLA's ``select_and_scatter`` routes it. XLA CPU
    rewrites the reduce-window's gradient into a variadic reduce-window that carries the argmax
    as four ``s32`` index arrays of the input's size, generated by ``iota`` fusions at ~5 ns an
    element: ~50 ms of the 0.53 s demo train step (detector and depth network, 120×160, batch 8,
    one core of the AMD EPYC; traced), for pools whose inputs hold 1.3 M and 0.65 M floats. Here
    the backward is 9 masked, interior-padded copies of the output gradient, summed in one
    fusion: that step 0.506 s against 0.513–0.550 s (three interleaved rounds).
    """
    padded, rows, cols = _pool_padded(x)
    return functools.reduce(jnp.maximum, _pool_taps(padded, rows, cols))


def _max_pool_fwd(x: jax.Array):
    y = max_pool(x)
    return y, (x, y)


def _max_pool_bwd(res: tuple[jax.Array, jax.Array], g: jax.Array):
    x, y = res
    padded, rows, cols = _pool_padded(x)
    taken = jnp.zeros(y.shape, bool)
    dx = jnp.zeros(padded.shape, g.dtype)
    zero = jnp.zeros((), g.dtype)
    for k, tap in enumerate(_pool_taps(padded, rows, cols)):
        chosen = (tap == y) & ~taken
        taken = taken | chosen
        i, j = divmod(k, 3)
        config = (
            (0, 0, 0),
            (i, padded.shape[1] - i - (2 * rows - 1), 1),
            (j, padded.shape[2] - j - (2 * cols - 1), 1),
            (0, 0, 0),
        )
        dx = dx + lax.pad(jnp.where(chosen, g, zero), zero, config)
    return (dx[:, 1 : 1 + x.shape[1], 1 : 1 + x.shape[2]],)


max_pool.defvjp(_max_pool_fwd, _max_pool_bwd)


def materialised(x: jax.Array) -> jax.Array:
    """``x`` unchanged (any shape and dtype), written so that XLA computes it once, not per use.

    XLA CPU's fusion copies a cheap elementwise producer into every consumer that can take it.
    A residual block's output ``relu(conv + identity)`` feeds the next block's convolution (which
    reads it from memory) and the next block's residual add (which can fuse it), so each block's
    output fusion re-computed every earlier block's additions: 324 ops in ResNet-101's largest
    fusion, 674 ms of forward ReLU and 477 ms of backward ``select`` fusions a step in layer 3 at
    640×480 (BENCHMARKS.md, "Attempts"). The fusion pass never duplicates a division, so the block
    output is divided by 1; the 1 sits behind an optimisation barrier so that the simplifier cannot
    fold ``x / 1`` away. ``x / 1.0 == x`` exactly (NaN and ±inf included; denormals flush to zero
    as in every XLA CPU op), and the gradient is ``g / 1`` likewise, which breaks the backward
    chain of the same shape. ResNet-101's largest fusion: 35 ops; its backbone train step at
    320×240, batch 2, one core of the AMD EPYC: 2.73–2.85 s against 3.01–3.04 s.

    The 1 is an array of ``x``'s shape, not a scalar: the simplifier rewrites a division by a
    broadcast scalar into a multiply by its reciprocal (which fusion does duplicate), and CSE then
    shares one reciprocal among all blocks — in the forward-only graph of an evaluation, and in
    training wherever no gradient flows. Behind the barrier the array is not a broadcast, so the
    division stays; CSE keeps one such array per block-output shape. ResNet-101's forward at
    320×240, batch 2, one core: 0.71–0.74 s against 0.90–1.04 s with a scalar 1 (largest fusion 12
    operands against 123).
    """
    one = lax.optimization_barrier(jnp.ones(x.shape, x.dtype))
    return x / one


class FrozenBatchNorm(nn.Module):
    """Batch norm with fixed statistics and affine (DETR's ``FrozenBatchNorm2d``, eps 1e-5).

    All four ``[features]`` tensors live in the ``batch_stats`` collection. Calling it returns the
    per-channel ``(multiplier, offset)`` of ``y = x · multiplier + offset``, which the caller folds
    into its convolution.
    """

    features: int

    @nn.compact
    def __call__(self) -> tuple[jax.Array, jax.Array]:
        """Return ``(scale / sqrt(var + eps), bias − mean · that)``, each ``[features]`` float32."""
        shape = (self.features,)
        mean = self.variable("batch_stats", "mean", jnp.zeros, shape, jnp.float32).value
        var = self.variable("batch_stats", "var", jnp.ones, shape, jnp.float32).value
        scale = self.variable("batch_stats", "scale", jnp.ones, shape, jnp.float32).value
        bias = self.variable("batch_stats", "bias", jnp.zeros, shape, jnp.float32).value
        multiplier = scale * lax.rsqrt(var + BN_EPS)
        return multiplier, bias - mean * multiplier


class Conv(nn.Module):
    """Bias-free square convolution, NHWC/HWIO, torch-style symmetric padding ``dilation·(k−1)/2``.

    A 1×1 runs as :func:`conv1x1` and a 3×3 with at least :data:`TAP_GRAD_MIN_MACS`
    multiply-adds per tap as :func:`conv_kxk`; any other kernel as ``lax.conv``. The numbers are
    the same each way: only the weight gradient is computed differently. ``multiplier
    [features]``, if given, scales the output channels by folding it into the kernel.
    """

    features: int
    kernel_size: int
    stride: int = 1
    dilation: int = 1
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, multiplier: jax.Array | None = None) -> jax.Array:
        """``x [B, H, W, C_in]`` → ``[B, ⌈H/stride⌉, ⌈W/stride⌉, features]`` (for odd kernels)."""
        k = self.kernel_size
        # torchvision: kaiming_normal_(mode="fan_out", nonlinearity="relu")
        init = nn.initializers.variance_scaling(2.0, "fan_out", "normal")
        kernel = self.param("kernel", init, (k, k, x.shape[-1], self.features), jnp.float32)
        if multiplier is not None:
            kernel = kernel * multiplier
        kernel = kernel.astype(self.dtype)
        x = x.astype(self.dtype)
        positions = x.shape[0] * -(-x.shape[1] // self.stride) * -(-x.shape[2] // self.stride)
        if k == 1:
            return conv1x1(x, kernel[0, 0], self.stride)
        if k == 3 and positions * x.shape[-1] * self.features >= TAP_GRAD_MIN_MACS:
            return conv_kxk(x, kernel, self.stride, self.dilation)
        return _conv(x, kernel, self.stride, self.dilation)


def conv_bn(
    x: jax.Array,
    features: int,
    kernel_size: int,
    *,
    stride: int = 1,
    dilation: int = 1,
    dtype: Any,
    conv: str,
    bn: str,
) -> jax.Array:
    """Conv followed by frozen batch norm, folded: ``conv(x; W · m) + b`` (called in a compact
    module; ``conv`` and ``bn`` are the two submodule names, as torchvision names them)."""
    multiplier, offset = FrozenBatchNorm(features, name=bn)()
    y = Conv(features, kernel_size, stride, dilation, dtype, name=conv)(x, multiplier)
    return y + offset.astype(y.dtype)


class BasicBlock(nn.Module):
    """Two 3×3 convs (ResNet-18/34). ``dilation`` > 1 (DC5) is allowed here, unlike torchvision."""

    planes: int
    stride: int = 1
    dilation: int = 1
    downsample: bool = False
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, mask: jax.Array | None) -> jax.Array:
        """``x [B, H, W, C]``, ``mask [B, H, W]`` or None → ``[B, H/stride, W/stride, planes]``."""
        out_mask = None if mask is None else feature_mask(mask, self.stride)
        kw = dict(dilation=self.dilation, dtype=self.dtype)
        out = conv_bn(
            _masked(x, mask), self.planes, 3, stride=self.stride, conv="conv1", bn="bn1", **kw
        )
        out = nn.relu(out)
        out = conv_bn(_masked(out, out_mask), self.planes, 3, conv="conv2", bn="bn2", **kw)
        identity = x
        if self.downsample:
            identity = conv_bn(
                x, self.planes, 1, stride=self.stride, dtype=self.dtype,
                conv="downsample_0", bn="downsample_1",
            )  # fmt: skip
        return materialised(nn.relu(out + identity.astype(out.dtype)))


class Bottleneck(nn.Module):
    """1×1 → 3×3 (stride, dilation) → 1×1 ×4 (ResNet-50/101, torchvision v1.5)."""

    planes: int
    stride: int = 1
    dilation: int = 1
    downsample: bool = False
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array, mask: jax.Array | None) -> jax.Array:
        """``x [B, H, W, C]``, ``mask [B, H, W]`` or None → ``[B, H/s, W/s, 4 · planes]``."""
        dt = self.dtype
        out = nn.relu(conv_bn(x, self.planes, 1, dtype=dt, conv="conv1", bn="bn1"))
        out = conv_bn(
            _masked(out, mask), self.planes, 3, stride=self.stride, dilation=self.dilation,
            dtype=dt, conv="conv2", bn="bn2",
        )  # fmt: skip
        out = conv_bn(nn.relu(out), 4 * self.planes, 1, dtype=dt, conv="conv3", bn="bn3")
        identity = x
        if self.downsample:
            identity = conv_bn(
                x, 4 * self.planes, 1, stride=self.stride, dtype=dt,
                conv="downsample_0", bn="downsample_1",
            )  # fmt: skip
        return materialised(nn.relu(out + identity.astype(out.dtype)))


class ResNet(nn.Module):
    """ResNet backbone returning the C1..C5 feature maps.

    Attributes:
      depth: 18, 34, 50 or 101.
      width: channels of the stem (torchvision: 64); stage ``i`` has ``width · 2^i`` planes, so
        ``width=8`` is a 1/8-width network for CPU tests.
      dilation: DC5 — the last stage keeps stride 16 and dilates its 3×3 convs by 2 (its first
        block keeps dilation 1, as torchvision's ``replace_stride_with_dilation``).
      dtype: compute dtype (``"float32"`` or ``"bfloat16"``); parameters stay float32.
    """

    depth: int = 101
    width: int = 64
    dilation: bool = False
    dtype: str = "float32"

    @nn.compact
    def __call__(self, x: jax.Array, mask: jax.Array | None = None) -> dict[str, jax.Array]:
        """Run the backbone.

        Args:
          x: ``[B, H, W, 3]`` ImageNet-normalised image, H and W at least the output stride.
          mask: optional ``bool[B, H, W]``, True on real pixels (see the module docstring).
        Returns:
          ``dict(C1, C2, C3, C4, C5)``: ``[B, ⌈H/s⌉, ⌈W/s⌉, C]`` at strides 2, 4, 8, 16, 32 (C5
          at 16 with ``dilation``), channels :func:`feature_channels`, in ``dtype``. C1 is the
          stem convolution's output (after its batch norm and ReLU, before the max pool); the
          detector's RoI rotation head may read it, the FPN reads C2..C5.
        Raises:
          ValueError: bad depth, image rank/channels, image smaller than the stride, mask shape.
        """
        kind, blocks = _spec(self.depth)
        check_image(x, mask, output_stride(self.dilation), "ResNet")
        dt = jnp.dtype(self.dtype)
        block_cls = BasicBlock if kind == "basic" else Bottleneck
        expansion = EXPANSION[kind]

        x = conv_bn(_masked(x, mask), self.width, 7, stride=2, dtype=dt, conv="conv1", bn="bn1")
        mask = None if mask is None else feature_mask(mask, 2)
        x = _masked(nn.relu(x), mask)  # post-ReLU zeros at padding = max-pool's -inf padding
        features = {"C1": x}
        x = max_pool(x)
        mask = None if mask is None else feature_mask(mask, 2)

        in_channels, dilation = self.width, 1
        for i, num_blocks in enumerate(blocks):
            planes = self.width * 2**i
            stride = 1 if i == 0 else 2
            first_dilation = dilation
            if self.dilation and i == 3:
                dilation, stride = dilation * stride, 1
            for j in range(num_blocks):
                block_stride = stride if j == 0 else 1
                downsample = j == 0 and (block_stride != 1 or in_channels != planes * expansion)
                x = block_cls(
                    planes, block_stride, first_dilation if j == 0 else dilation, downsample, dt,
                    name=f"layer{i + 1}_{j}",
                )(x, mask)  # fmt: skip
                if mask is not None and block_stride > 1:
                    mask = feature_mask(mask, block_stride)
                in_channels = planes * expansion
            features[f"C{i + 2}"] = _masked(x, mask)
        return features


def check_image(image: Any, mask: Any, stride: int, where: str) -> None:
    """Raise ValueError unless ``image`` is ``[B, H, W, 3]`` with H, W ≥ ``stride`` and ``mask`` is
    None or ``[B, H, W]``; ``where`` names the caller in the message."""
    shape = tuple(image.shape)
    if len(shape) != 4 or shape[-1] != 3:
        raise ValueError(f"{where}: image must be [B, H, W, 3] (NHWC RGB), got shape {shape}")
    if shape[1] < stride or shape[2] < stride:
        raise ValueError(
            f"{where}: image {shape[1]}x{shape[2]} (HxW) is smaller than the backbone's output "
            f"stride {stride}; need H, W >= {stride}"
        )
    if mask is not None and tuple(mask.shape) != shape[:3]:
        raise ValueError(f"{where}: mask must be [B, H, W] = {shape[:3]}, got {tuple(mask.shape)}")
