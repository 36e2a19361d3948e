"""Depth refinement of the translation (TransPose, arXiv 2307.05561, §III-D, eq. 9–14).

For each detection, the patch ψ = [B_x, B_y, H, W] (bottom-left corner, original image pixels;
:func:`transpose_jax.boxes.to_patch`) is scaled onto the predicted depth map (eq. 9), the depth at
its centre pixel C_d (eq. 10) gives ``t_z1``, and the pinhole model with K turns the patch centre
in the original image into ``t_x1``, ``t_y1`` (eq. 11–12). The refined translation fuses this
``t1`` with the detector's regressed ``t2``: ``t = w1 t1 + w2 t2``, ``w1 + w2 = 1``, ``w ≥ 0``
(eq. 14); ``fusion="depth"`` fuses the depths alone and keeps t1's pixel ray
(:func:`fuse_translation`). Where the depth is invalid or the patch centre falls outside the
image there is no ``t1`` and ``t`` falls back to ``t2``; the validity flag lets the caller count
those.

Pixel convention (DESIGN.md): pixel centres at integer coordinates, the top-left pixel's centre at
(0, 0). Eq. 9 multiplies ψ by ``W_d / W_o`` and ``H_d / H_o``, which is exact in pixel-*edge*
coordinates; here the corner is shifted by half a pixel before and after (``u_d = (u + ½) s − ½``)
so that the scaled patch covers the same scene as the original one. The depth map must cover
exactly the original image (no padding). Sizes and the centre follow eq. 9–10 verbatim.

Everything except :func:`calibrate_weights` (host-side, run once after training) is pure JAX,
batches over leading query axes and is jit- and vmap-safe (vmap over images for batches).
"""

from __future__ import annotations

import functools
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike

from transpose_jax import boxes as box_ops
from transpose_jax import geometry

__all__ = [
    "FUSIONS",
    "calibrate_depth_offset",
    "calibrate_weights",
    "centre_depth",
    "fuse_translation",
    "patch_centre",
    "patch_to_depth",
    "refine_translation",
    "translation_from_depth",
]


def _hw(image_hw) -> tuple[jnp.ndarray, jnp.ndarray]:
    hw = jnp.asarray(image_hw, jnp.float32)
    if hw.shape != (2,):
        raise ValueError(f"refine: image_hw must be (H_o, W_o), got shape {hw.shape}")
    if not isinstance(hw, jax.core.Tracer) and not bool(jnp.all(jnp.isfinite(hw) & (hw > 0))):
        raise ValueError(f"refine: image_hw must be two sizes > 0 (H_o, W_o), got {image_hw}")
    return hw[0], hw[1]


def patch_to_depth(
    psi: ArrayLike, image_hw: tuple[int, int] | ArrayLike, depth_hw: tuple[int, int] | ArrayLike
) -> jnp.ndarray:
    """Eq. 9: the patch ψ ``[..., 4]`` of the original image scaled onto the depth map.

    Args:
      psi: ``[..., 4]`` ψ = [B_x, B_y, H, W] in original-image pixels.
      image_hw: ``(H_o, W_o)`` of the original image; depth_hw: ``(H_d, W_d)`` of the depth map.
    Returns:
      ``[..., 4]`` ψ_d = [(B_x + ½) s_x − ½, (B_y + ½) s_y − ½, H s_y, W s_x] with
      ``s_x = W_d / W_o``, ``s_y = H_d / H_o`` (module docstring for the half-pixel shifts).
    """
    psi = jnp.asarray(psi, jnp.float32)
    if psi.shape[-1:] != (4,):
        raise ValueError(f"refine.patch_to_depth: psi must be [..., 4], got {psi.shape}")
    h_o, w_o = _hw(image_hw)
    h_d, w_d = _hw(depth_hw)
    sx, sy = w_d / w_o, h_d / h_o
    bx, by, h, w = psi[..., 0], psi[..., 1], psi[..., 2], psi[..., 3]
    return jnp.stack([(bx + 0.5) * sx - 0.5, (by + 0.5) * sy - 0.5, h * sy, w * sx], axis=-1)


def patch_centre(psi: ArrayLike) -> jnp.ndarray:
    """Eq. 10: the centre ``C = (B_x + W / 2, B_y − H / 2)`` ``[..., 2]`` (u, v) of a patch ψ."""
    psi = jnp.asarray(psi, jnp.float32)
    return jnp.stack([psi[..., 0] + psi[..., 3] / 2, psi[..., 1] - psi[..., 2] / 2], axis=-1)


def centre_depth(
    box_xyxy: ArrayLike, depth: ArrayLike, image_hw: tuple[int, int] | ArrayLike, *, window: int = 1
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """The depth at the patch centre C_d (eq. 10) on the depth map, and whether it exists.

    Args:
      box_xyxy: ``[..., 4]`` pixel boxes in the original image.
      depth: ``[H_d, W_d]`` depth map (m) covering the whole original image; values ``<= 0`` or
        non-finite are invalid.
      image_hw: ``(H_o, W_o)``.
      window: odd side of the square around C_d's pixel. 1 = the paper's single pixel; larger =
        the median of the valid depths among the window's pixels whose centres lie inside the
        scaled patch (the centre pixel always counts), robust to edges and holes.
    Returns:
      ``(z [...], valid bool [...])``; valid needs a patch of positive size, C_d inside the depth
      map and at least one valid depth; ``z`` is NaN where invalid.
    """
    if not isinstance(window, int) or window < 1 or window % 2 == 0:
        raise ValueError(f"refine: window must be an odd int >= 1, got {window!r}")
    box = jnp.asarray(box_xyxy, jnp.float32)
    depth = jnp.asarray(depth, jnp.float32)
    if box.shape[-1:] != (4,):
        raise ValueError(f"refine: box_xyxy must be [..., 4], got {box.shape}")
    if depth.ndim != 2:
        raise ValueError(f"refine: depth must be one [H_d, W_d] map, got shape {depth.shape}")
    _hw(image_hw)
    return _centre_depth(box, depth, jnp.asarray(image_hw, jnp.float32), window)


@functools.partial(jax.jit, static_argnums=3)
def _centre_depth(box, depth, image_hw, window):
    h_d, w_d = depth.shape
    psi_d = patch_to_depth(box_ops.to_patch(box), image_hw, (h_d, w_d))
    c_d = patch_centre(psi_d)
    col = jnp.floor(c_d[..., 0] + 0.5).astype(jnp.int32)  # the pixel whose cell holds C_d
    row = jnp.floor(c_d[..., 1] + 0.5).astype(jnp.int32)
    half = window // 2
    off = jnp.arange(-half, half + 1, dtype=jnp.int32)
    rows, cols = row[..., None] + off, col[..., None] + off  # [..., window]
    in_map = ((rows >= 0) & (rows < h_d))[..., :, None] & ((cols >= 0) & (cols < w_d))[..., None, :]
    vals = depth[jnp.clip(rows, 0, h_d - 1)[..., :, None], jnp.clip(cols, 0, w_d - 1)[..., None, :]]
    x1, y1 = psi_d[..., 0], psi_d[..., 1] - psi_d[..., 2]  # ψ_d corners: top-left ...
    x2, y2 = psi_d[..., 0] + psi_d[..., 3], psi_d[..., 1]  # ... and bottom-right
    in_rows = (rows >= y1[..., None]) & (rows <= y2[..., None])
    in_cols = (cols >= x1[..., None]) & (cols <= x2[..., None])
    in_patch = in_rows[..., :, None] & in_cols[..., None, :]
    is_centre = (off == 0)[:, None] & (off == 0)[None, :]
    use = in_map & (in_patch | is_centre) & jnp.isfinite(vals) & (vals > 0)
    flat = jnp.where(use, vals, jnp.inf).reshape(*vals.shape[:-2], window * window)
    n = jnp.sum(use, axis=(-2, -1))
    s = jnp.sort(flat, axis=-1)
    lo = jnp.take_along_axis(s, (jnp.maximum(n - 1, 0) // 2)[..., None], axis=-1)[..., 0]
    hi = jnp.take_along_axis(s, (n // 2)[..., None], axis=-1)[..., 0]
    centre_in_map = (row >= 0) & (row < h_d) & (col >= 0) & (col < w_d)
    sized = (box[..., 2] > box[..., 0]) & (box[..., 3] > box[..., 1])
    valid = centre_in_map & sized & (n > 0) & jnp.all(jnp.isfinite(box), axis=-1)
    z = jnp.where(valid, 0.5 * (lo + hi), jnp.nan)  # lo == hi == inf without a valid depth
    return z, valid


def translation_from_depth(
    box_xyxy: ArrayLike,
    depth: ArrayLike,
    K: ArrayLike,
    image_hw: tuple[int, int] | ArrayLike,
    *,
    window: int = 1,
    depth_offset: ArrayLike = 0.0,
    return_valid: bool = False,
) -> jnp.ndarray | tuple[jnp.ndarray, jnp.ndarray]:
    """The depth-based translation t1 (eq. 9–12) of each detection box.

    ``t_z1`` is :func:`centre_depth` plus ``depth_offset``; ``t_x1 = t_z1 (u_c − c_x) / f_x`` and
    ``t_y1 = t_z1 (v_c − c_y) / f_y`` (:func:`transpose_jax.geometry.backproject`) with
    ``(u_c, v_c)`` the patch centre in the original image (eq. 10 before scaling).

    Args:
      box_xyxy: ``[..., 4]`` pixel boxes in the original image.
      depth: ``[H_d, W_d]`` depth map (m) of that image.
      K: ``[3, 3]`` intrinsics of the original image.
      image_hw: ``(H_o, W_o)``.
      window: see :func:`centre_depth`.
      depth_offset: metres added to the centre depth, scalar or ``[...]`` (e.g. per-class values
        gathered by label). The depth map sees the object's *surface*, the pose's t its model
        origin, about a radius further; 0 is the paper's eq. 10, and
        :func:`calibrate_depth_offset` measures the offset on validation data.
      return_valid: also return the validity flag.
    Returns:
      ``t1 [..., 3]`` metres (NaN where invalid), and with ``return_valid`` ``(t1, valid [...])``.
    """
    z, valid = centre_depth(box_xyxy, depth, image_hw, window=window)
    z = z + jnp.asarray(depth_offset, jnp.float32)
    valid = valid & jnp.isfinite(z) & (z > 0)  # an offset may not put t1 behind the camera
    K = jnp.asarray(K, jnp.float32)
    if K.shape != (3, 3):
        raise ValueError(f"refine: K must be [3, 3] (one image; vmap over images), got {K.shape}")
    uv = patch_centre(box_ops.to_patch(jnp.asarray(box_xyxy, jnp.float32)))
    t1 = geometry.backproject(uv, z, K)
    return (t1, valid) if return_valid else t1


def _check_weight(w1: jnp.ndarray) -> jnp.ndarray:
    if isinstance(w1, jax.core.Tracer):  # traced: cannot raise; w ∈ [0, 1], NaN: t2 alone
        return jnp.where(jnp.isfinite(w1), jnp.clip(w1, 0.0, 1.0), 0.0)
    w = np.asarray(w1)
    if not np.all((w >= 0) & (w <= 1)):
        raise ValueError(f"refine.fuse_translation: w1 must lie in [0, 1] (eq. 14), got {w}")
    return w1


#: How t1 and t2 are fused (``config.refine.fusion``): ``translation`` is eq. 14 on the whole
#: vector; ``depth`` fuses the depths alone, ``z = w1 z1 + (1 − w1) z2``, and takes the point of
#: the patch centre's pixel ray (which t1 lies on) at that depth.
FUSIONS = ("translation", "depth")


def fuse_translation(
    t1: ArrayLike,
    t2: ArrayLike,
    w1: ArrayLike,
    valid: ArrayLike | None = None,
    *,
    fusion: str = "translation",
) -> jnp.ndarray:
    """Eq. 14: ``t = w1 t1 + w2 t2`` with ``w2 = 1 − w1``, falling back to ``t2`` without t1.

    With ``fusion="depth"`` the weight fuses the depths only: ``z = w1 t_z1 + w2 t_z2`` and
    ``t = t1 · z / t_z1``, the point at depth z on the pixel ray through the patch centre (t1 is
    the back-projection of that pixel, eq. 11–12). The patch centre places an object across the
    image better than the regressed t2 does (BENCHMARKS.md, the refinement's fusion), which a
    weight on the whole vector trades away to win depth.

    Args:
      t1: ``[..., 3]`` depth translation (NaN where it does not exist).
      t2: ``[..., 3]`` the detector's translation.
      w1: weight of t1 in [0, 1]: a scalar, or ``[...]`` (e.g. per-class weights gathered by
        label). Concrete values outside [0, 1] raise; traced ones are clipped, and a traced
        NaN is 0 (t2 alone).
      valid: optional bool ``[...]``; rows where it is False, or where t1 is not finite, are t2.
      fusion: one of :data:`FUSIONS`.
    Returns:
      ``[..., 3]`` fused translation (m).
    """
    if fusion not in FUSIONS:
        raise ValueError(
            f"refine.fuse_translation: fusion must be one of {FUSIONS}, got {fusion!r}"
        )
    t1, t2 = jnp.asarray(t1, jnp.float32), jnp.asarray(t2, jnp.float32)
    if t1.shape[-1:] != (3,) or t2.shape[-1:] != (3,):
        raise ValueError(
            f"refine.fuse_translation: t1 and t2 must be [..., 3], got {t1.shape} and {t2.shape}"
        )
    w1 = _check_weight(jnp.asarray(w1, jnp.float32))
    ok = jnp.all(jnp.isfinite(t1), axis=-1)
    if fusion == "depth":
        ok = ok & (t1[..., 2] > 0)
    if valid is not None:
        ok = ok & jnp.asarray(valid, bool)
    t1_safe = jnp.where(ok[..., None], t1, t2)
    w = w1[..., None]
    if fusion == "depth":
        z1 = jnp.where(ok, t1_safe[..., 2], 1.0)
        z = w1 * z1 + (1.0 - w1) * t2[..., 2]
        fused = t1_safe * (z / z1)[..., None]
    else:
        fused = w * t1_safe + (1.0 - w) * t2
    return jnp.where(ok[..., None], fused, t2)  # exactly t2 on fallback


def refine_translation(
    box_xyxy: ArrayLike,
    depth: ArrayLike,
    K: ArrayLike,
    image_hw: tuple[int, int] | ArrayLike,
    t2: ArrayLike,
    w1: ArrayLike,
    *,
    window: int = 1,
    depth_offset: ArrayLike = 0.0,
    fusion: str = "translation",
) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """The whole refinement of one image's detections: ``(t [..., 3], t1 [..., 3], valid [...])``.

    :func:`translation_from_depth` (eq. 9–12: ``box_xyxy [..., 4]`` pixels, ``depth [H_d, W_d]``
    m, ``K [3, 3]``) then :func:`fuse_translation` (eq. 14: the regressed ``t2 [..., 3]`` m, the
    weight ``w1`` scalar or ``[...]``, ``fusion``); ``~valid`` rows are ``t2``. Translations in
    metres.
    """
    t1, valid = translation_from_depth(
        box_xyxy, depth, K, image_hw, window=window, depth_offset=depth_offset, return_valid=True
    )
    return fuse_translation(t1, t2, w1, valid, fusion=fusion), t1, valid


def _weight(e1: np.ndarray, e2: np.ndarray, method: str) -> float | None:
    """One weight from per-sample error vectors ``[n, 3]`` (t − t_gt); None when undetermined."""
    if len(e1) == 0:
        return None
    if method == "least_squares":
        diff = e2 - e1  # = t2 − t1
        den = float(np.sum(diff * diff))
        if den <= 0:
            return 0.5
        return float(np.clip(np.sum(e2 * diff) / den, 0.0, 1.0))
    m1 = float(np.mean(np.linalg.norm(e1, axis=-1)))
    m2 = float(np.mean(np.linalg.norm(e2, axis=-1)))
    return 0.5 if m1 + m2 <= 0 else m2 / (m1 + m2)


def calibrate_weights(
    t1: ArrayLike,
    t2: ArrayLike,
    t_gt: ArrayLike,
    *,
    valid: ArrayLike | None = None,
    labels: ArrayLike | None = None,
    num_classes: int | None = None,
    method: Literal["least_squares", "inverse_error"] = "least_squares",
    fusion: str = "translation",
) -> float | np.ndarray:
    """The fusion weight w1 of eq. 14 from validation errors (host-side, once after training).

    Only samples with a depth translation take part (``valid`` and finite t1). With
    ``e_k = t_k − t_gt``:

    - ``"least_squares"`` (default): ``w1 = clip(Σ e2·(t2 − t1) / Σ ‖t2 − t1‖², 0, 1)``, the w1
      that minimises the validation mean squared error of ``w1 t1 + (1 − w1) t2``. So the fused
      validation error is never above the better source's, and ``w1 > ½`` exactly when t1's RMS
      error is below t2's (the lower-error source gets the larger weight).
    - ``"inverse_error"``: inverse mean error, ``w1 = ē2 / (ē1 + ē2)`` with ``ē_k = mean ‖e_k‖``
      (``= (1/ē1) / (1/ē1 + 1/ē2)``).

    Degenerate cases (``t1 = t2`` everywhere, both errors zero) give 0.5. ``w2 = 1 − w1``.
    With ``fusion="depth"`` (:func:`fuse_translation`) the weight fuses the depths, and is fitted
    to the depth errors alone (the z components of e1, e2).

    Args:
      t1, t2, t_gt: ``[N, 3]`` metres (the matched predictions and ground truth).
      valid: optional bool ``[N]`` where t1 exists.
      labels, num_classes: give both for one weight per class ``[C]``; a class without a valid
        sample takes the pooled weight.
      method: as above.
      fusion: one of :data:`FUSIONS`, as the weight will be used.
    Returns:
      The pooled weight as a float, or float32 ``[C]`` per class. Without any valid sample the
      pooled weight is 0.0 (t2 alone).
    """
    if method not in ("least_squares", "inverse_error"):
        raise ValueError(
            f"refine.calibrate_weights: method must be 'least_squares' or 'inverse_error', "
            f"got {method!r}"
        )
    if fusion not in FUSIONS:
        raise ValueError(
            f"refine.calibrate_weights: fusion must be one of {FUSIONS}, got {fusion!r}"
        )
    t1, t2, t_gt = (np.asarray(a, np.float64) for a in (t1, t2, t_gt))
    if not (t1.shape == t2.shape == t_gt.shape) or t1.ndim != 2 or t1.shape[1] != 3:
        raise ValueError(
            f"refine.calibrate_weights: t1, t2, t_gt must all be [N, 3], got {t1.shape}, "
            f"{t2.shape}, {t_gt.shape}"
        )
    ok = np.all(np.isfinite(t1), axis=1) & np.all(np.isfinite(t2), axis=1)
    ok &= np.all(np.isfinite(t_gt), axis=1)
    if valid is not None:
        ok &= np.asarray(valid, bool).reshape(-1)
    e1, e2 = t1 - t_gt, t2 - t_gt
    if fusion == "depth":
        e1, e2 = e1[:, 2:], e2[:, 2:]
    pooled = _weight(e1[ok], e2[ok], method)
    pooled = 0.0 if pooled is None else pooled
    if labels is None and num_classes is None:
        return pooled
    if labels is None or num_classes is None:
        raise ValueError("refine.calibrate_weights: per-class weights need labels and num_classes")
    labels = np.asarray(labels).reshape(-1)
    if labels.shape != (len(t1),):
        raise ValueError(
            f"refine.calibrate_weights: labels must be [{len(t1)}], got {labels.shape}"
        )
    _check_labels(labels, num_classes, "calibrate_weights")
    out = np.full(num_classes, pooled, dtype=np.float32)
    for c in range(num_classes):
        sel = ok & (labels == c)
        w = _weight(e1[sel], e2[sel], method)
        if w is not None:
            out[c] = w
    return out


def _check_labels(labels: np.ndarray, num_classes: int, name: str) -> None:
    """Class labels in ``[0, num_classes)``: one outside would fall to the pooled value."""
    outside = labels[(labels < 0) | (labels >= num_classes)]
    if outside.size:
        raise ValueError(
            f"refine.{name}: labels must lie in [0, {num_classes}) (num_classes), got "
            f"{sorted(set(outside.tolist()))[:5]}"
        )


def calibrate_depth_offset(
    z1: ArrayLike,
    t_gt: ArrayLike,
    *,
    valid: ArrayLike | None = None,
    labels: ArrayLike | None = None,
    num_classes: int | None = None,
) -> float | np.ndarray:
    """The depth offset of t_z1 from validation data (host-side, once after training).

    The depth map measures the visible surface; the translation is the model origin (the
    bounding-box centre, BOP-style), about one radius behind it. The offset is the median of
    ``t_gt_z − z1`` over the samples with a depth translation, pooled or per class (a class
    without samples takes the pooled value), so that ``z1 + offset`` is unbiased.

    Args:
      z1: ``[N]`` t_z1 computed with no offset (m); t_gt: ``[N, 3]`` matched ground truth.
      valid: optional bool ``[N]`` where t1 exists.
      labels, num_classes: give both for one offset per class ``[C]`` (labels ``[N]``).
    Returns:
      The pooled offset (m) as a float, or float32 ``[C]``; 0.0 without any valid sample.
    Raises:
      ValueError: t_gt not ``[N, 3]``, labels not ``[N]``, or only one of labels / num_classes.
    """
    z1 = np.asarray(z1, np.float64).reshape(-1)
    t_gt = np.asarray(t_gt, np.float64)
    if t_gt.shape != (len(z1), 3):
        raise ValueError(
            f"refine.calibrate_depth_offset: t_gt must be [{len(z1)}, 3], got {t_gt.shape}"
        )
    ok = np.isfinite(z1) & np.isfinite(t_gt[:, 2])
    if valid is not None:
        ok &= np.asarray(valid, bool).reshape(-1)
    gap = t_gt[:, 2] - z1
    pooled = float(np.median(gap[ok])) if ok.any() else 0.0
    if labels is None and num_classes is None:
        return pooled
    if labels is None or num_classes is None:
        raise ValueError(
            "refine.calibrate_depth_offset: per-class offsets need labels and num_classes"
        )
    labels = np.asarray(labels).reshape(-1)
    if labels.shape != (len(z1),):
        raise ValueError(
            f"refine.calibrate_depth_offset: labels must be [{len(z1)}], got {labels.shape}"
        )
    _check_labels(labels, num_classes, "calibrate_depth_offset")
    out = np.full(num_classes, pooled, dtype=np.float32)
    for c in range(num_classes):
        sel = ok & (labels == c)
        if sel.any():
            out[c] = np.median(gap[sel])
    return out
