"""Data-dependent initialisation of frozen batch-norm statistics, for training without pretrained
weights.

TransPose (like DETR) freezes the backbone's batch norm: with ImageNet weights the statistics are
the pretrained ones. Trained from scratch — the synthetic default needs no download — the freshly
initialised statistics (mean 0, var 1) leave the ResNet un-normalised, and its activations grow
with every residual block. :func:`calibrate_batch_norm` sets every frozen batch norm's ``mean`` and
``var`` to the batch statistics of its convolution's output on one batch of training images, in
one forward pass and in network order (each layer sees the already normalised layers before it),
as LSUV-style initialisations do. The statistics then stay frozen, as the paper prescribes.

The convolutions of :mod:`transpose_jax.models.resnet` fold their batch norm into the kernel; a
method interceptor runs each such convolution unfolded, measures its output, and returns the output
normalised with the new statistics, so the rest of the pass continues as the calibrated network.
Given the batch's ``mask`` of real pixels, the statistics count only the output cells whose first
input pixel is real, so that the zeros of a ``fit`` resize's padding do not enter them.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

import flax
import flax.linen as nn
import jax
import jax.numpy as jnp

from transpose_jax.models.resnet import BN_EPS, Conv


def _bn_name(conv_name: str) -> str | None:
    """The batch norm that torchvision pairs with a convolution (``conv2`` → ``bn2``)."""
    if conv_name.startswith("conv") and conv_name[4:].isdecimal():
        return "bn" + conv_name[4:]
    if conv_name == "downsample_0":
        return "downsample_1"
    return None


def cell_mask(mask: jax.Array, size: tuple[int, int]) -> jax.Array:
    """The real cells of a feature map of ``size`` computed from an image with ``mask``.

    Args:
      mask: bool [B, H, W], True on real (unpadded) pixels.
      size: ``(h, w)`` of the map, ``⌈H/s⌉ × ⌈W/s⌉`` for a power-of-two stride ``s``.
    Returns:
      float32 [B, h, w, 1]: 1 where the cell's first input pixel (``i·s``, ``j·s``) is real.
    """
    out = []
    for axis, n in ((1, size[0]), (2, size[1])):
        full = mask.shape[axis]
        stride = 2 ** round(math.log2(full / n))
        out.append(jnp.minimum(jnp.arange(n) * stride, full - 1))
    return mask[:, out[0][:, None], out[1][None, :]][..., None].astype(jnp.float32)


def calibrate_batch_norm(
    apply: Callable[[Mapping[str, Any]], Any],
    variables: Mapping[str, Any],
    mask: jax.Array | None = None,
) -> dict[str, Any]:
    """New ``batch_stats`` whose frozen batch norms normalise the batch that ``apply`` runs.

    Args:
      apply: ``apply(variables)`` runs the network on a calibration batch, e.g.
        ``lambda v: model.apply(v, images, train=False)``; only its side effects are used.
      variables: ``{"params": ..., "batch_stats": ...}`` of the network (``scale`` and ``bias``
        are kept; ``mean`` and ``var`` are replaced for every batch norm that follows a
        :class:`~transpose_jax.models.resnet.Conv`).
      mask: bool [B, H, W], the real pixels of the batch's images (None: all real); the
        statistics leave padded cells out (:func:`cell_mask`).
    Returns:
      The ``batch_stats`` tree with calibrated ``mean`` / ``var`` (float32). Batch norms that the
      pass does not reach keep their values.
    """
    flat = flax.traverse_util.flatten_dict(flax.core.unfreeze(variables["batch_stats"]))

    def run(variables):
        found: dict[tuple[str, ...], tuple[jax.Array, jax.Array]] = {}

        def interceptor(next_fun, args, kwargs, context):
            module = context.module
            if not isinstance(module, Conv) or context.method_name != "__call__":
                return next_fun(*args, **kwargs)
            bn = _bn_name(module.name or "")
            bn_path = (*module.path[:-1], bn) if bn else None
            if bn_path is None or (*bn_path, "mean") not in flat:
                return next_fun(*args, **kwargs)
            raw = next_fun(args[0]).astype(jnp.float32)  # the convolution without its batch norm
            axes = tuple(range(raw.ndim - 1))
            if mask is None:
                mean, var = jnp.mean(raw, axes), jnp.var(raw, axes)
            else:
                w = cell_mask(mask, raw.shape[1:3])
                n = jnp.sum(w)
                mean = jnp.sum(raw * w, axes) / n
                var = jnp.sum(jnp.square(raw - mean) * w, axes) / n
            found[bn_path] = (mean, var)
            old_m = flat[(*bn_path, "scale")] * jax.lax.rsqrt(flat[(*bn_path, "var")] + BN_EPS)
            new_m = flat[(*bn_path, "scale")] * jax.lax.rsqrt(var + BN_EPS)
            # conv_bn adds the old offset (bias − mean_old · m_old) after this returns.
            out = (raw - mean) * new_m + flat[(*bn_path, "mean")] * old_m
            return out.astype(args[0].dtype)

        with nn.intercept_methods(interceptor):
            apply(variables)
        return found

    found = jax.jit(run)(variables)
    for path, (mean, var) in found.items():
        flat[(*path, "mean")] = mean
        flat[(*path, "var")] = var
    return flax.traverse_util.unflatten_dict(flat)
