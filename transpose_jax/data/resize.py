"""Records at the network's input size and camera: :func:`resize` (``fit``, ``crop`` or a
virtual camera), the intrinsics algebra it keeps (:func:`scale_intrinsics`,
:func:`network_intrinsics`, :func:`camera_geometry`), its inverse for depth maps
(:func:`unresize_depth`, as depth benchmarks score at the camera's resolution) and the input's
normalisation constants, whose mean is the colour of padding.

Every map here is ``u' = (u + ½) s − ½ − o`` with pixel centres at integers (DESIGN.md's
camera convention), per-axis scales ``s`` and offsets ``o``: ``fx' = s_x fx``,
``cx' = (cx + ½) s_x − ½ − o_x``. Objects a window leaves out are counted
(:func:`note_left_out`), never dropped silently.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping
from typing import Any

import cv2
import numpy as np

log = logging.getLogger(__name__)

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)
#: The 8-bit colour that normalises to 0, the value of padding: a virtual camera's view beyond
#: the image is filled with it.
MEAN_RGB = np.round(IMAGENET_MEAN * 255).astype(np.uint8)
RESIZE_MODES = ("fit", "crop")


#: Objects ``resize`` left out of crop windows, or the in-plane rotation out of the image, in
#: this process, and the count that warns next.
_CROPPED = {"objects": 0, "next": 1}


def note_left_out(record_id: str, count: int, where: str, hint: str, effect: str) -> None:
    """Count objects an example leaves out; a warning whenever the running total reaches the
    next power of two, so the count stays in the log however many there are, without a line
    for each."""
    _CROPPED["objects"] += count
    level = logging.WARNING if _CROPPED["objects"] >= _CROPPED["next"] else logging.DEBUG
    while _CROPPED["objects"] >= _CROPPED["next"]:
        _CROPPED["next"] *= 2
    log.log(level, "%s: %d objects %s left out (%s; %d so far in this process, warned again at "
            "%d)%s", record_id, count, where, effect, _CROPPED["objects"], _CROPPED["next"],
            hint)  # fmt: skip


def scale_intrinsics(
    K: np.ndarray, sx: float, sy: float, ox: float = 0.0, oy: float = 0.0
) -> np.ndarray:
    """K of an image scaled by ``(sx, sy)`` then cropped at ``(ox, oy)``, pixel centres at
    integers: ``u' = (u + ½) s − ½ − o``, so ``fx' = s_x fx``, ``cx' = (cx + ½) s_x − ½ − o_x``
    (same for y; a skew scales with x). Also a stride-s feature map's K, with ``s = 1/stride``."""
    K = np.array(K, dtype=np.float64)
    K[0] *= sx
    K[1] *= sy
    K[0, 2] += 0.5 * sx - 0.5 - ox
    K[1, 2] += 0.5 * sy - 0.5 - oy
    return K


def unresize_depth(
    depth: np.ndarray,
    K_input: np.ndarray,
    K_image: np.ndarray,
    image_hw: tuple[int, int],
    window: tuple[float, float] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """A depth map of the network input ``[H, W]`` (m), or of a stride of it (the depth network's
    quarter resolution, with :func:`scale_intrinsics`' K), brought back to the camera's image
    ``image_hw = (h, w)``: the inverse of :func:`resize`'s ``u' = (u + ½) s − ½ − o``, whose
    scales and offsets are read off the two intrinsics (``fx' = s_x fx``, ``cx' = (cx + ½) s_x −
    ½ − o_x``), sampled bilinearly from the cells over the real image only (a ``fit`` padding
    takes no part; the edge cells extend to the image's border). ``window`` (rows, columns of
    ``depth``'s cells, from its top-left corner): where the input holds the image in a part of
    itself only — a virtual camera's training window, its rest padding — the cells beyond take
    no part either, and the image pixels they would give are not covered.

    Returns:
      (depth float32 [h, w], covered bool [h, w]): covered is False where the image pixel falls
      outside the input (a ``crop`` window's overhang), whose depth is 0.
    """
    K_input, K_image = np.asarray(K_input, np.float64), np.asarray(K_image, np.float64)
    sx, sy = K_input[0, 0] / K_image[0, 0], K_input[1, 1] / K_image[1, 1]
    ox = (K_image[0, 2] + 0.5) * sx - 0.5 - K_input[0, 2]
    oy = (K_image[1, 2] + 0.5) * sy - 0.5 - K_input[1, 2]
    h, w = int(image_hw[0]), int(image_hw[1])
    H, W = np.shape(depth)
    y_end, x_end = h * sy - oy - 0.5, w * sx - ox - 0.5  # the real image's far edge, in cells
    if window is not None:
        y_end, x_end = min(y_end, window[0] - 0.5), min(x_end, window[1] - 0.5)
    rh, rw = min(H, math.ceil(y_end + 0.5 - 1e-6)), min(W, math.ceil(x_end + 0.5 - 1e-6))
    to_input = np.array([[sx, 0, 0.5 * sx - 0.5 - ox], [0, sy, 0.5 * sy - 0.5 - oy]])
    real = np.ascontiguousarray(np.asarray(depth, np.float32)[:rh, :rw])
    out = cv2.warpAffine(real, to_input, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                         borderMode=cv2.BORDER_REPLICATE)  # fmt: skip
    x = to_input[0, 0] * np.arange(w) + to_input[0, 2]
    y = to_input[1, 1] * np.arange(h) + to_input[1, 2]
    covered = ((y >= -0.5) & (y <= min(y_end, H - 0.5)))[:, None] & (
        (x >= -0.5) & (x <= min(x_end, W - 0.5))
    )[None]
    return np.where(covered, out, 0.0).astype(np.float32), covered


def resize_geometry(
    hw: tuple[int, int], image_size: tuple[int, int], mode: str
) -> tuple[int, int, float, float, int, int]:
    """:func:`resize`'s scaled size ``(nh, nw)``, scales ``(sx, sy)`` and crop offset
    ``(ox, oy)`` for an ``hw`` (h, w) image."""
    if mode not in RESIZE_MODES:
        raise ValueError(f"resize mode {mode!r}: expected one of {RESIZE_MODES}")
    (h, w), (H, W) = hw, image_size
    scale = min(H / h, W / w) if mode == "fit" else max(H / h, W / w)
    nh, nw = max(1, round(h * scale)), max(1, round(w * scale))
    oy, ox = (0, 0) if mode == "fit" else ((nh - H) // 2, (nw - W) // 2)
    return nh, nw, nw / w, nh / h, ox, oy


def network_intrinsics(
    K: np.ndarray, hw: tuple[int, int], image_size: tuple[int, int], mode: str = "fit"
) -> np.ndarray:
    """K ``[3, 3]`` at the network input of an ``hw`` (h, w) image of intrinsics ``K``, resized
    to ``image_size`` (H, W) as :func:`resize` does under ``mode``."""
    _, _, sx, sy, ox, oy = resize_geometry(tuple(hw), tuple(image_size), mode)
    return scale_intrinsics(K, sx, sy, ox, oy)


def camera_geometry(K: np.ndarray, camera: np.ndarray) -> tuple[float, float, float, float]:
    """The ``(sx, sy, ox, oy)`` of :func:`resize`'s map ``u' = (u + ½) s − ½ − o`` that takes an
    image of intrinsics ``K`` to the camera ``camera`` at the same centre (``p' = camera K⁻¹ p``:
    ``s = f' / f``, ``o = (c + ½) s − ½ − c'``; offsets of any sign, not whole pixels).

    Raises:
      ValueError: a skewed ``K`` or ``camera`` (the map is then no scaling of the axes), or a
        focal length that is not positive and finite.
    """
    K, camera = np.asarray(K, np.float64), np.asarray(camera, np.float64)
    if K[0, 1] != 0.0 or camera[0, 1] != 0.0:
        raise ValueError(f"a virtual camera needs zero-skew cameras, got K[0, 1] = {K[0, 1]:g} "
                         f"and the camera's {camera[0, 1]:g}")  # fmt: skip
    focal = np.array([K[0, 0], K[1, 1], camera[0, 0], camera[1, 1]])
    if not (np.isfinite(focal).all() and (focal > 0).all()):
        raise ValueError(f"a virtual camera needs positive finite focal lengths, got fx, fy "
                         f"{focal[0]:g}, {focal[1]:g} and the camera's {focal[2]:g}, "
                         f"{focal[3]:g}")  # fmt: skip
    sx, sy = camera[0, 0] / K[0, 0], camera[1, 1] / K[1, 1]
    return (
        sx,
        sy,
        (K[0, 2] + 0.5) * sx - 0.5 - camera[0, 2],
        (K[1, 2] + 0.5) * sy - 0.5 - camera[1, 2],
    )


def camera_coverage(
    K: np.ndarray,
    hw: tuple[int, int],
    camera: np.ndarray,
    image_size: tuple[int, int],
    window: tuple[int, int] | None = None,
) -> float:
    """The share of the pixels of an ``hw`` (h, w) image of intrinsics ``K`` that the virtual
    ``camera`` of an ``image_size`` (H, W) input sees in its ``window`` (rh, rw; None: the whole
    input) (:func:`resize` with ``camera``)."""
    sx, sy, ox, oy = camera_geometry(K, camera)
    (h, w), (H, W) = hw, (image_size if window is None else window)
    u = (np.arange(w) + 0.5) * sx - 0.5 - ox
    v = (np.arange(h) + 0.5) * sy - 0.5 - oy
    return float(((u >= -0.5) & (u <= W - 0.5)).mean() * ((v >= -0.5) & (v <= H - 0.5)).mean())


def _warp(
    image: np.ndarray, hw: tuple[int, int], sx: float, sy: float, ox: float, oy: float,
    size: tuple[int, int], nearest: bool, fill: Any = 0,
) -> np.ndarray:  # fmt: skip
    """``image`` (of size ``hw``) through ``u' = (u + ½) s − ½ − o`` onto a ``size`` canvas,
    ``fill`` beyond it: a shrink first by area averaging (nearest for ``nearest``), the rest by
    one affine warp, bilinear (nearest)."""
    h, w = hw
    if sx < 1.0 or sy < 1.0:
        nh, nw = max(1, round(h * min(sy, 1.0))), max(1, round(w * min(sx, 1.0)))
        flag = cv2.INTER_NEAREST_EXACT if nearest else cv2.INTER_AREA
        image = cv2.resize(image, (nw, nh), interpolation=flag)
        # the resized pixel u1 = (u + ½) nw / w − ½, so u' = (u1 + ½) (w / nw) s − ½ − o
        sx, sy = sx * w / nw, sy * h / nh
    M = np.array([[sx, 0.0, 0.5 * sx - 0.5 - ox], [0.0, sy, 0.5 * sy - 0.5 - oy]])
    flag = cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR
    return cv2.warpAffine(image, M, (size[1], size[0]), flags=flag,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=fill)  # fmt: skip


def resize(
    record: Mapping[str, Any],
    image_size: tuple[int, int],
    mode: str = "fit",
    object_map: bool = False,
    camera: np.ndarray | None = None,
    window: tuple[int, int] | None = None,
) -> tuple[dict, tuple[int, int]]:
    """Resize a record to ``image_size = (H, W)``, updating K and the pixel boxes.

    ``fit`` scales the image to fit inside (H, W), keeping the aspect ratio, and pads the bottom
    and right; ``crop`` scales it to cover (H, W) and keeps the centre window. With per-axis
    scales ``s`` and crop offset ``o`` (pixel centres at integers), ``u' = (u + ½) s − ½ − o``:
    ``fx' = s_x fx``, ``cx' = (cx + ½) s_x − ½ − o_x`` (same for y); boxes map the same way and
    are clipped to the window. A box's corners are pixel centres, so the box covers its pixels'
    area, half a source pixel beyond them (``s/2`` after scaling); objects whose area misses the
    window's (``[−½, w − ½] x [−½, h − ½]``) are removed: none under ``fit`` unless the box lies
    off the image, so ``fit`` keeps every object of the image however small its scale makes it.

    With ``camera`` (``[3, 3]``, intrinsics at ``image_size``) the record is seen through that
    virtual camera at the same centre instead, ``mode`` aside (:func:`camera_geometry`: ``p' =
    camera K⁻¹ p``, exact for a pinhole): what the record's camera sees beyond its view is cut,
    where it sees less the input is the colour of padding (:data:`MEAN_RGB`, 0 once
    normalised) and the depth 0. The ``window`` (rh, rw; None: all of ``image_size``) that a
    training image of that camera filled is real (``mask`` True, the positional encoding then
    that of training), the rest padding, and K is ``camera``. Objects outside the window's
    view are removed as a crop's are, and noted; the record's ``left_out`` (labels, R, t) holds
    them, which evaluation scores as misses.

    Returns:
      (a record with image uint8 [H, W, 3], depth [H, W], K, labels, R, t, boxes, visib_fract,
      ``mask`` bool [H, W] of real pixels and, with ``object_map``, ``obj_map`` int16 [H, W] —
      the index of the object visible at each pixel among those kept, −1 for none — from the
      record's ``masks``, which are not carried), and the ``(h, w)`` of the real (unpadded)
      region.
    """
    H, W = image_size
    image, depth = record["image"], record["depth"]
    h, w = image.shape[:2]
    objects = None
    if object_map:  # the visible masks -> one map of object indices (−1: none)
        objects = np.full((h, w), -1, np.int16)
        for k, m in enumerate(np.asarray(record["masks"], bool)):
            objects[m] = k
    if camera is not None:
        return _through_camera(record, image_size, camera, objects, window)
    nh, nw, sx, sy, ox, oy = resize_geometry((h, w), image_size, mode)
    if (nh, nw) != (h, w):
        interp = cv2.INTER_AREA if nh < h else cv2.INTER_LINEAR
        image = cv2.resize(image, (nw, nh), interpolation=interp)
        # nearest sampling at the pixel centres, as the image and K map: (u + ½)·s − ½
        depth = cv2.resize(depth, (nw, nh), interpolation=cv2.INTER_NEAREST_EXACT)
        if objects is not None:
            objects = cv2.resize(objects, (nw, nh), interpolation=cv2.INTER_NEAREST_EXACT)
    rh, rw = min(nh - oy, H), min(nw - ox, W)
    out_image = np.zeros((H, W, 3), np.uint8)
    out_depth = np.zeros((H, W), np.float32)
    out_image[:rh, :rw] = image[oy : oy + rh, ox : ox + rw]
    out_depth[:rh, :rw] = depth[oy : oy + rh, ox : ox + rw]
    mask = np.zeros((H, W), bool)
    mask[:rh, :rw] = True

    K = scale_intrinsics(record["K"], sx, sy, ox, oy)
    where = "the crop window of data.resize_mode='crop'" if mode == "crop" else "the image"
    hint = "; data.resize_mode='fit' keeps every object" if mode == "crop" else (
        ": their boxes lie off the image")  # fmt: skip
    out = _resized_record(record, out_image, out_depth, K, mask, (sx, sy, ox, oy), (rh, rw),
                          f"outside {where}", hint)  # fmt: skip
    if objects is not None:
        out_objects = np.full((H, W), -1, np.int16)
        window = objects[oy : oy + rh, ox : ox + rw]
        out_objects[:rh, :rw] = renumber_objects(window, out.pop("keep"))
        out["obj_map"] = out_objects
    out.pop("keep", None)
    return out, (rh, rw)


def _resized_record(
    record: Mapping[str, Any], image: np.ndarray, depth: np.ndarray, K: np.ndarray,
    mask: np.ndarray, geometry: tuple[float, float, float, float], real: tuple[int, int],
    where: str, hint: str, effect: str = "no loss in training, not scored in evaluation",
) -> dict[str, Any]:  # fmt: skip
    """The resized record around its new pixels: boxes through ``u' = (u + ½) s − ½ − o``
    (``geometry``), clipped to the ``real`` (rh, rw) window, objects whose box misses it left out
    (noted as ``where`` with ``hint``); ``keep`` (bool [n]) says which stayed."""
    sx, sy, ox, oy = geometry
    rh, rw = real
    scale4 = np.array([sx, sy, sx, sy])
    offset4 = np.array([0.5 * sx - 0.5 - ox, 0.5 * sy - 0.5 - oy] * 2)
    bxs = np.asarray(record["boxes"], dtype=np.float64).reshape(-1, 4) * scale4 + offset4
    # the box's pixel area, [x1 − ½, x2 + ½] before scaling, against the window's [−½, rw − ½]
    half = 0.5 * np.array([sx, sy])
    keep = ((bxs[:, 2:] + half > -0.5) & (bxs[:, :2] - half < [rw - 0.5, rh - 0.5])).all(1)
    if not keep.all():
        note_left_out(record["id"], int((~keep).sum()), where, hint, effect)
    bxs = np.clip(bxs, 0, [rw - 1, rh - 1, rw - 1, rh - 1])
    return dict(
        id=record["id"],
        image=image,
        depth=depth,
        K=K,
        mask=mask,
        boxes=bxs[keep],
        keep=keep,
        **{k: np.asarray(record[k])[keep] for k in ("labels", "R", "t", "visib_fract")},
    )


def _through_camera(
    record: Mapping[str, Any], image_size: tuple[int, int], camera: np.ndarray,
    objects: np.ndarray | None, window: tuple[int, int] | None,
) -> tuple[dict, tuple[int, int]]:  # fmt: skip
    """:func:`resize` with a virtual ``camera`` (its docstring)."""
    camera = np.asarray(camera, np.float64)
    H, W = image_size
    rh, rw = (H, W) if window is None else (int(window[0]), int(window[1]))
    if not (0 < rh <= H and 0 < rw <= W):
        raise ValueError(f"a virtual camera's window {(rh, rw)} must lie in the {(H, W)} input")
    sx, sy, ox, oy = camera_geometry(record["K"], camera)
    hw = record["image"].shape[:2]
    image = _warp(np.asarray(record["image"]), hw, sx, sy, ox, oy, (rh, rw), False,
                  tuple(float(v) for v in MEAN_RGB))  # fmt: skip
    depth = _warp(np.asarray(record["depth"], np.float32), hw, sx, sy, ox, oy, (rh, rw), True)
    out_image = np.zeros((H, W, 3), np.uint8)
    out_image[:] = MEAN_RGB
    out_image[:rh, :rw] = image
    out_depth = np.zeros((H, W), np.float32)
    out_depth[:rh, :rw] = depth
    mask = np.zeros((H, W), bool)
    mask[:rh, :rw] = True
    out = _resized_record(record, out_image, out_depth, camera.copy(), mask, (sx, sy, ox, oy),
                          (rh, rw), "outside the virtual camera's view",
                          ": a camera of a wider view sees more than the run's",
                          "no loss in training, scored as misses in evaluation")  # fmt: skip
    keep = out.pop("keep")
    out["left_out"] = {k: np.asarray(record[k])[~keep] for k in ("labels", "R", "t")}
    if objects is not None:
        warped = _warp(objects, hw, sx, sy, ox, oy, (rh, rw), nearest=True)
        outside = _warp(np.ones(hw, np.uint8), hw, sx, sy, ox, oy, (rh, rw), True) == 0
        out["obj_map"] = np.full((H, W), -1, np.int16)
        out["obj_map"][:rh, :rw] = np.where(outside, -1, renumber_objects(warped, keep))
    return out, (rh, rw)


def split_by_view(
    objects: Mapping[str, np.ndarray], camera: np.ndarray, window: tuple[int, int]
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """``objects`` (labels [n], R [n, 3, 3], t [n, 3] m of the record's camera, which the
    virtual ``camera`` shares its centre with) split into those whose centre t projects inside
    the virtual view's ``window`` (rh, rw) and those beyond it (or behind the camera): a hidden
    object has no box to tell by, and one beyond the view is a miss whatever was detected."""
    t = np.asarray(objects["t"], np.float64).reshape(-1, 3)
    z = t[:, 2]
    uv = (t @ np.asarray(camera, np.float64).T)[:, :2] / np.where(z > 0, z, 1.0)[:, None]
    rh, rw = window
    inside = (z > 0) & (uv[:, 0] >= -0.5) & (uv[:, 0] <= rw - 0.5)
    inside &= (uv[:, 1] >= -0.5) & (uv[:, 1] <= rh - 0.5)
    pick = {k: np.asarray(objects[k]) for k in ("labels", "R", "t")}
    return {k: v[inside] for k, v in pick.items()}, {k: v[~inside] for k, v in pick.items()}


def renumber_objects(obj_map: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """Object indices of ``obj_map`` after keeping the objects where ``keep`` (bool [n]) is True:
    kept ones renumbered in order, dropped ones −1."""
    new = np.where(keep, np.cumsum(keep) - 1, -1).astype(np.int16)
    lookup = np.concatenate([new, np.array([-1], np.int16)])  # index −1 reads the last entry
    return lookup[obj_map]
