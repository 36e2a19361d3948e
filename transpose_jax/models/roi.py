"""Box-aligned feature sampling (RoIAlign, He et al. 2017) for the detector's rotation head.

:func:`roi_align` samples an ``S × S`` grid of bilinearly interpolated feature vectors inside
each box, so a head sees the object at the feature map's own resolution whatever its size in
the image — the "zoom-in" that pose heads of two-stage estimators rely on.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def bilinear(features: jax.Array, ys: jax.Array, xs: jax.Array) -> jax.Array:
    """Bilinear interpolation of one feature map at continuous cell coordinates.

    Args:
      features: ``[h, w, C]``; cell ``(i, j)`` has its centre at coordinate ``(i, j)``.
      ys, xs: ``[N]`` coordinates in cells; taps outside the map count as zero.
    Returns:
      ``[N, C]`` in the dtype of ``features``.
    """
    h, w = features.shape[:2]
    y0, x0 = jnp.floor(ys), jnp.floor(xs)
    wy, wx = (ys - y0)[:, None], (xs - x0)[:, None]
    y0, x0 = y0.astype(jnp.int32), x0.astype(jnp.int32)

    def tap(yi: jax.Array, xi: jax.Array) -> jax.Array:
        inside = (yi >= 0) & (yi < h) & (xi >= 0) & (xi < w)
        value = features[jnp.clip(yi, 0, h - 1), jnp.clip(xi, 0, w - 1)]
        return value * inside[:, None].astype(features.dtype)

    top = tap(y0, x0) * (1 - wx) + tap(y0, x0 + 1) * wx
    bottom = tap(y0 + 1, x0) * (1 - wx) + tap(y0 + 1, x0 + 1) * wx
    return (top * (1 - wy) + bottom * wy).astype(features.dtype)


def unpadded_size(image_shape: tuple[int, ...], mask: jax.Array | None) -> jax.Array:
    """``[B, 2]`` float32 ``(W, H)`` of each image's real region: the rows and columns of
    ``mask bool [B, H, W]`` holding a real pixel, or the whole ``image_shape [B, H, W, ...]``."""
    if mask is None:
        return jnp.broadcast_to(jnp.asarray(image_shape[2:0:-1], jnp.float32), (image_shape[0], 2))
    width = jnp.sum(jnp.any(mask, axis=1), axis=-1)
    height = jnp.sum(jnp.any(mask, axis=2), axis=-1)
    return jnp.stack([width, height], axis=-1).astype(jnp.float32)


def roi_grid(boxes: jax.Array, image_size: jax.Array, size: int) -> tuple[jax.Array, jax.Array]:
    """Image coordinates of the ``size × size`` sample points of every box (cell centres).

    Args:
      boxes: ``[..., B, Q, 4]`` normalised ``(cx, cy, w, h)`` of the unpadded image.
      image_size: ``[B, 2]`` unpadded ``(W, H)`` in pixels.
      size: grid side S.
    Returns:
      ``(ys, xs)``, each ``[..., B, Q, S]`` in the boxes' pixel coordinates (K's: the centre
      of pixel ``i`` at ``i``, :func:`transpose_jax.data.resize.resize`): sample ``(i, j)``
      of a box sits at ``(ys[..., i], xs[..., j])``.
    """
    scale = jnp.asarray(image_size, boxes.dtype)[:, None, :]  # [B, 1, 2] = (W, H)
    cx, cy = boxes[..., 0] * scale[..., 0], boxes[..., 1] * scale[..., 1]
    bw, bh = boxes[..., 2] * scale[..., 0], boxes[..., 3] * scale[..., 1]
    steps = (jnp.arange(size, dtype=boxes.dtype) + 0.5) / size - 0.5  # [S] in (-½, ½)
    return cy[..., None] + bh[..., None] * steps, cx[..., None] + bw[..., None] * steps


def roi_align(
    features: jax.Array, boxes: jax.Array, image_size: jax.Array, stride: int, size: int
) -> jax.Array:
    """Sample ``size × size`` feature vectors inside every box (one point per grid cell centre,
    :func:`roi_grid`).

    Args:
      features: ``[B, h, w, C]`` feature map of stride ``stride``: cell ``k`` is computed from a
        window centred on pixel ``k·stride`` (the backbone's convolutions and pool pad
        symmetrically, so each stride-2 layer centres its output ``j`` on input ``2j``:
        :func:`~transpose_jax.models.resnet.feature_mask`), so pixel coordinate ``x`` is cell
        ``x / stride``. (torchvision's ``aligned=True`` places the cell at
        ``k·stride + (stride − 1)/2``, ``(stride − 1)/2`` pixels off this network's.)
      boxes: ``[..., B, Q, 4]`` normalised ``(cx, cy, w, h)`` of the unpadded image (the
        detector's patch convention); any leading axes (decoder layers).
      image_size: ``[B, 2]`` unpadded ``(W, H)`` in pixels.
      stride: pixels per feature cell.
      size: grid side S.
    Returns:
      ``[..., B, Q, S, S, C]``.
    """
    lead = boxes.shape[:-3]
    b, q = boxes.shape[-3:-1]
    ys, xs = roi_grid(boxes.reshape(-1, b, q, 4), image_size, size)  # [N, B, Q, S]
    ys, xs = ys / stride, xs / stride
    grid_y = jnp.broadcast_to(ys[..., :, None], (*ys.shape, size))  # [N, B, Q, S, S]
    grid_x = jnp.broadcast_to(xs[..., None, :], (*xs.shape[:-1], size, size))

    def one_image(fmap: jax.Array, gy: jax.Array, gx: jax.Array) -> jax.Array:
        # fmap [h, w, C]; gy, gx [N, Q, S, S]
        return bilinear(fmap, gy.reshape(-1), gx.reshape(-1)).reshape(*gy.shape, -1)

    out = jax.vmap(one_image, in_axes=(0, 1, 1), out_axes=1)(features, grid_y, grid_x)
    return out.reshape(*lead, b, q, size, size, features.shape[-1])
