"""Checks of a dataset's annotations against each other, shared by the BOP and YCB-Video readers.

A pose, a camera matrix, a box or mask and a depth map describe one scene; where one is in the
wrong unit, of another image or of another object, they disagree in ways that a reader can see
cheaply: the model's image at its pose does not hold its visible box, the depth inside its mask
is not at its distance, its principal point lies outside the image. The readers phrase the
errors in their own files' fields; the geometry is here.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from transpose_jax.data.io import DatasetError, PathLike

#: Pixels a box may overhang the image or the object's possible extent: boxes spanning pixel
#: indices (x + w ≤ W − 1 in the BOP toolkit) or exclusive ends (x + w ≤ W), and rounding.
BOX_MARGIN = 2.0
#: Fraction of the model's projected size a box may pass its projection by, beyond BOX_MARGIN:
#: real annotations' poses are fitted (YCB-Video's to a few mm) and masks drawn.
BOX_SLACK = 0.1
#: Fraction of the model's projected size a visible mask's pixel may lie outside the model's
#: image, beyond BOX_MARGIN (a mask drawn by hand around a fitted pose), and the share of the
#: mask's pixels that may lie farther out before the mask and pose count as disagreeing.
MASK_SLACK = 0.05
MASK_OUTSIDE = 0.05
#: Factor by which the depth inside an object's visible region may miss the object's depth range
#: ``[t_z − diameter, t_z + diameter]`` before it counts as disagreeing (a wrong depth scale is
#: off by a power of ten: 10 or 1000).
DEPTH_TOLERANCE = 3.0
#: Fewest valid depth pixels inside an object's visible region for it to take part in the check.
MIN_DEPTH_PIXELS = 20


def projected_extent(
    points: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray, *, near: float
) -> np.ndarray | None:
    """Pixel bounds ``[u_min, v_min, u_max, v_max]`` of model ``points [N, 3]`` (the convex
    hull's vertices bound the whole model's image) posed by ``x = R p + t`` and projected
    through ``K``; None where a point lies less than ``near`` (the points' unit) in front of the
    camera's plane, where the image is unbounded."""
    cam = points @ R.T + t
    if cam[:, 2].min() < near:
        return None
    uv = cam @ np.asarray(K, float).T
    uv = uv[:, :2] / uv[:, 2:]
    return np.r_[uv.min(0), uv.max(0)]


def box_slack(extent: np.ndarray) -> float:
    """Pixels a box may pass the model's projected ``extent`` by: :data:`BOX_MARGIN` and
    :data:`BOX_SLACK` of the extent's larger side (a hand-fitted pose, a mask drawn by hand)."""
    return BOX_MARGIN + BOX_SLACK * float(max(extent[2] - extent[0], extent[3] - extent[1]))


def beyond(box: np.ndarray, extent: np.ndarray) -> bool:
    """Whether ``box`` (pixel ``[x0, y0, x1, y1]``) passes ``extent`` by more than
    :func:`box_slack` on any side: a box of visible pixels lies inside the model's image."""
    m = box_slack(extent)
    return bool((box[:2] < extent[:2] - m).any() or (box[2:] > extent[2:] + m).any())


_TURNS = np.linspace(0.0, 2 * np.pi, 16, endpoint=False)
#: The 16-gon around the unit disc (its corners at 1 / cos(π/16)).
_AROUND_DISC = np.stack([np.cos(_TURNS), np.sin(_TURNS)], -1) / np.cos(np.pi / 16)


def mask_outside(
    mask: np.ndarray, points: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray, *,
    near: float,
) -> tuple[float, float] | None:  # fmt: skip
    """Share of a visible ``mask [H, W]``'s pixels that lie outside the model's image at its pose
    by more than ``BOX_MARGIN + MASK_SLACK × (the image's larger side)`` pixels, and that margin.

    The model's image is bounded by the convex hull of ``points [N, 3]`` (the 3D hull's vertices)
    posed by ``x = R p + t`` and projected through ``K``; a visible region lies inside it whatever
    occludes it. This is what the box checks cannot see: a rotation written transposed (or the
    camera-to-model one) turns an object's image about its centre, so its extent hardly changes
    while a sixth to a third of an elongated object's mask falls outside (the YCB-Video sample
    frames: 15–34 % per frame, 0 for their true poses). It cannot see it for an object that
    looks alike in both poses (a ball, a can seen along its axis). None where a point lies less
    than ``near`` (the points' unit) in front of the camera's plane, or the mask is empty.
    """
    cols, rows = np.flatnonzero(mask.any(0)), np.flatnonzero(mask.any(1))
    cam = points @ np.asarray(R).T + t
    if cam[:, 2].min() < near or not len(cols):
        return None
    uv = cam @ np.asarray(K, float).T
    uv = uv[:, :2] / uv[:, 2:]
    margin = BOX_MARGIN + MASK_SLACK * float((uv.max(0) - uv.min(0)).max())
    # the hull grown by the margin: its Minkowski sum with the 16-gon around a disc of that
    # radius (convex, within 2 % of the margin), drawn on the mask's box
    hull = cv2.convexHull(uv.astype(np.float32))[:, 0]
    grown = (hull[:, None] + margin * _AROUND_DISC).reshape(-1, 2) - [cols[0], rows[0]]
    region = mask[rows[0] : rows[-1] + 1, cols[0] : cols[-1] + 1]
    inside = np.zeros(region.shape, np.uint8)
    local = np.clip(np.round(grown), -(2**20), 2**20).astype(np.int32)
    cv2.fillConvexPoly(inside, cv2.convexHull(local), 1)
    return float(np.count_nonzero(region & (inside == 0)) / np.count_nonzero(region)), margin


def depth_agrees(z: np.ndarray, t_z: float, diameter: float, min_fraction: float) -> bool | None:
    """Whether at least ``min_fraction`` of the valid depths ``z`` (m) of an object's visible
    region lie in its depth range ``[t_z − d, t_z + d]`` widened by :data:`DEPTH_TOLERANCE`;
    None (no evidence) for fewer than :data:`MIN_DEPTH_PIXELS` valid depths."""
    z = z[z > 0]
    if z.size < MIN_DEPTH_PIXELS or t_z <= 0:
        return None
    low = max(t_z - diameter, 0.0) / DEPTH_TOLERANCE
    high = (t_z + diameter) * DEPTH_TOLERANCE
    return np.count_nonzero((z >= low) & (z <= high)) >= min_fraction * z.size


def depth_ratios(
    samples: Sequence[tuple[np.ndarray, float, float]], min_fraction: float
) -> list[float]:
    """Each object's median depth / ``t_z`` where every object of an image with enough valid
    depth disagrees with its pose (:func:`depth_agrees`), else ``[]``. ``samples``: per object,
    its depths inside its visible region (m; 0 = invalid, left out), its ``t_z`` and diameter
    (m). One object that agrees passes the image, so occlusions, holes in the depth and hidden
    objects do not false-alarm; a wrong depth scale moves every object's depth alike."""
    ratios = []
    for z, t_z, diameter in samples:
        agrees = depth_agrees(z, t_z, diameter, min_fraction)
        if agrees:
            return []
        if agrees is not None:
            ratios.append(float(np.median(z[z > 0])) / t_z)
    return ratios


def units_hint(ratio: float, *, unit: str = "millimetres", poses: str = "cam_t_m2c") -> str:
    """For a depth / ``t_z`` ratio near a power of ten of a unit change: the poses may be in
    another unit than ``unit`` rather than the depth scale wrong (a new depth scale would
    then hide the error)."""
    factors = {"millimetres": ((1000.0, "metres"), (10.0, "centimetres")),
               "metres": ((1e-3, "millimetres"), (1e-2, "centimetres"))}[unit]  # fmt: skip
    for factor, other in factors:
        if abs(np.log(ratio / factor)) < np.log(1.25):
            return (
                f"; a ratio of {factor:g} is also what {poses} and the models written in {other} "
                f"instead of {unit} give: check those first, a new depth scale would hide it"
            )
    return ""


def check_principal_point(
    K: np.ndarray, hw: tuple[int, int], *, file: PathLike, field: str, where: str = ""
) -> None:
    """The principal point ``(K[0, 2], K[1, 2])`` lies inside the ``hw`` (H, W) image, as it does
    for any camera whose images are not cropped off-centre; outside, ``K`` is of another
    resolution (a 1280×960 calibration for 640×480 images) or has cx and cy swapped.

    Raises:
      DatasetError: naming ``file``, the entry and ``field``.
    """
    cx, cy = float(K[0, 2]), float(K[1, 2])
    h, w = hw
    if not (0 <= cx <= w and 0 <= cy <= h):
        place = f" {where}" if where else ""
        raise DatasetError(
            f"{file}:{place} field {field!r} puts the principal point at (cx, cy) = ({cx:g}, "
            f"{cy:g}), outside the {w}x{h} (WxH) image: a camera matrix of another resolution, "
            "or cx and cy swapped"
        )
