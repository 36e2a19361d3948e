"""Sine position encoding of a feature map with a padding mask (DETR's ``PositionEmbeddingSine``).

TransPose (arXiv 2307.05561, Sec. III-A) adds fixed positional encodings to the flattened backbone
features, as DETR does. With ``F = num_features`` per axis, temperature ``T`` and the row/column
index counted over real pixels only and normalised to ``(0, 2π]``:

    y = 2π · cumsum_rows(mask) / (rows_real + 1e-6),  x likewise over columns,
    PE(y)[2i] = sin(y / T^(2i/F)),  PE(y)[2i+1] = cos(y / T^(2i/F)),  i = 0..F/2−1,

and the output is ``concat(PE(y), PE(x))`` (``2F`` channels: y first, as in DETR, so converted DETR
weights see the encoding they were trained with). Normalising by the real extent makes the encoding
of an image padded inside a batch equal to that of the image alone on its real pixels.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp


def sine_position_encoding(
    mask: jax.Array,
    num_features: int = 128,
    *,
    temperature: float = 10000.0,
    scale: float = 2 * math.pi,
    eps: float = 1e-6,
) -> jax.Array:
    """Position encoding of a padded feature map.

    Args:
      mask: ``bool[B, h, w]``, True at real (unpadded) positions, padding at the bottom/right.
      num_features: features per axis (``d_model / 2``); must be even.
      temperature: the wavelength base ``T``.
      scale: the normalised coordinate range (2π).
      eps: keeps the normalisation finite for an all-padding column.
    Returns:
      ``float32[B, h, w, 2 · num_features]`` (y features, then x features).
    Raises:
      ValueError: ``mask`` is not rank 3 or ``num_features`` is odd.
    """
    if mask.ndim != 3:
        raise ValueError(f"sine_position_encoding: mask must be [B, h, w], got {mask.shape}")
    if num_features % 2:
        raise ValueError(f"sine_position_encoding: num_features={num_features} must be even")
    real = mask.astype(jnp.float32)
    y = jnp.cumsum(real, axis=1)
    x = jnp.cumsum(real, axis=2)
    y = y / (y[:, -1:, :] + eps) * scale
    x = x / (x[:, :, -1:] + eps) * scale
    exponent = 2 * (jnp.arange(num_features) // 2) / num_features
    dim_t = jnp.power(temperature, exponent).astype(jnp.float32)

    def encode(coord: jax.Array) -> jax.Array:
        angle = coord[..., None] / dim_t  # [B, h, w, F]
        sin, cos = jnp.sin(angle[..., 0::2]), jnp.cos(angle[..., 1::2])
        return jnp.stack([sin, cos], axis=-1).reshape(*coord.shape, num_features)

    return jnp.concatenate([encode(y), encode(x)], axis=-1)


def box_sine_encoding(
    boxes: jax.Array,
    num_features: int = 64,
    *,
    temperature: float = 10000.0,
    scale: float = 2 * math.pi,
) -> jax.Array:
    """Sine encoding of normalised boxes, the query positions of anchor-based DETRs (DAB-DETR).

    Each coordinate ``c`` of ``(cx, cy, w, h)`` in [0, 1] is encoded like a feature-map position:
    ``PE(c)[2i] = sin(scale·c / T^(2i/F))``, ``PE(c)[2i+1] = cos(...)``, ``F = num_features``, and
    the four encodings are concatenated in the order ``(cy, cx, h, w)`` (y before x, as in
    :func:`sine_position_encoding`).

    Args:
      boxes: ``[..., 4]`` normalised cxcywh.
      num_features: features per coordinate; must be even.
    Returns:
      ``float32[..., 4 · num_features]``.
    """
    if num_features % 2:
        raise ValueError(f"box_sine_encoding: num_features={num_features} must be even")
    exponent = 2 * (jnp.arange(num_features) // 2) / num_features
    dim_t = jnp.power(temperature, exponent).astype(jnp.float32)
    coords = jnp.asarray(boxes, jnp.float32)[..., jnp.array([1, 0, 3, 2])] * scale
    angle = coords[..., None] / dim_t  # [..., 4, F]
    enc = jnp.stack([jnp.sin(angle[..., 0::2]), jnp.cos(angle[..., 1::2])], axis=-1)
    return enc.reshape(*boxes.shape[:-1], 4 * num_features)
