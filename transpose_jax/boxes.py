"""Box formats, IoU and generalised IoU, and the paper's patch format ψ.

Formats: ``xyxy`` = (x1, y1, x2, y2); ``cxcywh`` = (centre x, centre y, width, height); the model
works in normalised cxcywh, the API edges in pixel xyxy. The paper's patch (TransPose §III-A,
eq. 9) is ``ψ = [B_x, B_y, H, W]``: the bottom-left corner in image pixels (v grows downwards, so
the bottom edge is y2), then height and width. All functions are jit- and vmap-safe.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax.typing import ArrayLike

_EPS = 1e-7


def cxcywh_to_xyxy(b: ArrayLike) -> jnp.ndarray:
    """``[..., 4]`` (cx, cy, w, h) -> ``[..., 4]`` (x1, y1, x2, y2)."""
    b = jnp.asarray(b)
    cx, cy, w, h = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return jnp.stack([cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2], axis=-1)


def xyxy_to_cxcywh(b: ArrayLike) -> jnp.ndarray:
    """``[..., 4]`` (x1, y1, x2, y2) -> ``[..., 4]`` (cx, cy, w, h)."""
    b = jnp.asarray(b)
    x1, y1, x2, y2 = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return jnp.stack([(x1 + x2) / 2, (y1 + y2) / 2, x2 - x1, y2 - y1], axis=-1)


def to_real_pixels(b: ArrayLike, mask: ArrayLike | None, image_hw: tuple[int, int]) -> jnp.ndarray:
    """The model's normalised cxcywh boxes ``[B, N, 4]`` (fractions of the real image, the
    unpadded region of ``mask`` bool ``[B, H, W]``, which starts at the top left; None: the whole
    ``image_hw``) -> pixel xyxy ``[B, N, 4]`` of the padded input."""
    b = jnp.asarray(b)
    if mask is None:
        real_hw = jnp.broadcast_to(jnp.asarray(image_hw, jnp.float32), (b.shape[0], 2))
    else:
        mask = jnp.asarray(mask)
        real_hw = jnp.stack([mask.any(2).sum(1), mask.any(1).sum(1)], -1).astype(jnp.float32)
    scale = jnp.concatenate([real_hw[:, ::-1], real_hw[:, ::-1]], -1)[:, None, :]
    return cxcywh_to_xyxy(b) * scale


def box_area(b: ArrayLike) -> jnp.ndarray:
    """Area of xyxy boxes ``[..., 4]`` -> ``[...]``; inverted boxes count as zero area."""
    b = jnp.asarray(b)
    return jnp.clip(b[..., 2] - b[..., 0], 0) * jnp.clip(b[..., 3] - b[..., 1], 0)


def _iou_parts(a: jnp.ndarray, b: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Intersection and union of broadcast-compatible xyxy boxes."""
    lt = jnp.maximum(a[..., :2], b[..., :2])
    rb = jnp.minimum(a[..., 2:], b[..., 2:])
    wh = jnp.clip(rb - lt, 0)
    inter = wh[..., 0] * wh[..., 1]
    union = box_area(a) + box_area(b) - inter
    return inter, union


def elementwise_giou(a: ArrayLike, b: ArrayLike) -> jnp.ndarray:
    """Generalised IoU (Rezatofighi et al. 2019) of matching pairs of xyxy boxes.

    ``GIoU = IoU - (|C| - |A ∪ B|) / |C|`` with C the smallest enclosing box. Inputs broadcast
    (``[..., 4]``); the result is in [-1, 1] and finite for zero-area and identical boxes (the
    denominators are clamped at 1e-7).
    """
    a, b = jnp.asarray(a), jnp.asarray(b)
    inter, union = _iou_parts(a, b)
    iou = inter / jnp.maximum(union, _EPS)
    lt = jnp.minimum(a[..., :2], b[..., :2])
    rb = jnp.maximum(a[..., 2:], b[..., 2:])
    wh = jnp.clip(rb - lt, 0)
    enclose = wh[..., 0] * wh[..., 1]
    return iou - (enclose - union) / jnp.maximum(enclose, _EPS)


def box_iou(a: ArrayLike, b: ArrayLike) -> jnp.ndarray:
    """Pairwise IoU of xyxy boxes ``a [..., N, 4]`` and ``b [..., M, 4]`` -> ``[..., N, M]``."""
    a, b = jnp.asarray(a), jnp.asarray(b)
    inter, union = _iou_parts(a[..., :, None, :], b[..., None, :, :])
    return inter / jnp.maximum(union, _EPS)


def generalized_box_iou(a: ArrayLike, b: ArrayLike) -> jnp.ndarray:
    """Pairwise generalised IoU ``a [..., N, 4]``, ``b [..., M, 4]`` (xyxy) -> ``[..., N, M]``."""
    a, b = jnp.asarray(a), jnp.asarray(b)
    return elementwise_giou(a[..., :, None, :], b[..., None, :, :])


def to_patch(b: ArrayLike) -> jnp.ndarray:
    """Pixel xyxy ``[..., 4]`` -> the paper's patch ψ = [B_x, B_y, H, W] (bottom-left corner)."""
    b = jnp.asarray(b)
    x1, y1, x2, y2 = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return jnp.stack([x1, y2, y2 - y1, x2 - x1], axis=-1)


def from_patch(p: ArrayLike) -> jnp.ndarray:
    """The paper's patch ψ = [B_x, B_y, H, W] ``[..., 4]`` -> pixel xyxy ``[..., 4]``."""
    p = jnp.asarray(p)
    bx, by, h, w = p[..., 0], p[..., 1], p[..., 2], p[..., 3]
    return jnp.stack([bx, by - h, bx + w, by], axis=-1)
