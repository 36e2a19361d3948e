"""Pictures of predictions: each object's projected 3D box and axes, and colour-mapped depth.

What ``bin/predict`` writes beside its JSON (``<name>_overlay.png``, ``<name>_depth.png``) and the
evaluation's overlay plots draw.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from typing import Any

import cv2
import numpy as np

from transpose_jax import geometry

_EDGES = [
    (0, 1),
    (1, 3),
    (3, 2),
    (2, 0),
    (4, 5),
    (5, 7),
    (7, 6),
    (6, 4),
    (0, 4),
    (1, 5),
    (2, 6),
    (3, 7),
]
_PALETTE = [
    (230, 25, 75),
    (60, 180, 75),
    (255, 225, 25),
    (0, 130, 200),
    (245, 130, 48),
    (145, 30, 180),
    (70, 240, 240),
    (240, 50, 230),
]


def draw_overlay(
    image: np.ndarray,
    detections: Sequence[Mapping[str, Any]],
    K: np.ndarray,
    info: Mapping[str, Any],
) -> np.ndarray:
    """Draw each detection's projected 3D bounding box, its axes (x red, y green, z blue), class
    and score on a copy of ``image`` (uint8 RGB ``[H, W, 3]``, the frame ``K`` belongs to).

    Detections are dicts with ``label``, ``class``, ``score``, ``box`` (xyxy pixels of
    ``image``), ``R`` ``[3, 3]`` and ``t`` ``[3]`` (m); ``info`` gives ``bbox_min`` /
    ``bbox_max`` ``[C, 3]`` (m, model frame). A pose whose 3D box does not lie wholly in front of
    the camera (a corner at ``z <= 1 mm``: no pinhole projection) shows its 2D ``box`` instead, so
    every detection appears.
    """
    out = np.ascontiguousarray(image.copy())
    for det in detections:
        c = int(det["label"])
        lo, hi = np.asarray(info["bbox_min"][c]), np.asarray(info["bbox_max"][c])
        corners = np.array(
            [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
        )
        R, t = np.asarray(det["R"]), np.asarray(det["t"])
        axis_len = 0.5 * float(np.max(hi - lo))
        pts3 = np.concatenate([corners, [[0, 0, 0]], np.eye(3) * axis_len]) @ R.T + t
        colour = _PALETTE[c % len(_PALETTE)]
        x1, y1 = int(det["box"][0]), int(det["box"][1])
        if np.all(pts3[:, 2] > 1e-3):
            pix = np.round(np.asarray(geometry.project(pts3, K))).astype(np.int32)
            for i, j in _EDGES:
                cv2.line(out, tuple(pix[i]), tuple(pix[j]), colour, 1, cv2.LINE_AA)
            for axis, axis_colour in zip(
                range(3), [(255, 0, 0), (0, 255, 0), (0, 0, 255)], strict=True
            ):
                cv2.line(out, tuple(pix[8]), tuple(pix[9 + axis]), axis_colour, 2, cv2.LINE_AA)
        else:
            x2, y2 = int(det["box"][2]), int(det["box"][3])
            cv2.rectangle(out, (x1, y1), (x2, y2), colour, 1, cv2.LINE_AA)
        _put_label(out, f"{det['class']} {det['score']:.2f}", (x1, max(10, y1 - 3)), colour)
    return out


def _put_label(out: np.ndarray, text: str, origin: tuple[int, int], colour: Any) -> None:
    """Write ``text`` on ``out`` (uint8 RGB, in place) with its baseline's left end at
    ``origin``: OpenCV's Hershey font for ASCII; other text (a class name in another script,
    which that font draws as '?') through Pillow with matplotlib's DejaVu Sans, both
    dependencies of the plots already."""
    if text.isascii():
        cv2.putText(out, text, origin, cv2.FONT_HERSHEY_SIMPLEX, 0.35, colour, 1, cv2.LINE_AA)
        return
    from PIL import Image, ImageDraw

    font = _label_font()
    x0, y0, x1, y1 = font.getbbox(text, anchor="ls")
    h, w = out.shape[:2]
    left, top = max(0, origin[0] + x0), max(0, origin[1] + y0)
    right, bottom = min(w, origin[0] + x1 + 1), min(h, origin[1] + y1 + 1)
    if right <= left or bottom <= top:
        return
    patch = Image.fromarray(out[top:bottom, left:right])
    ImageDraw.Draw(patch).text((origin[0] - left, origin[1] - top), text, font=font,
                               fill=tuple(int(c) for c in colour), anchor="ls")  # fmt: skip
    out[top:bottom, left:right] = np.asarray(patch)


@functools.cache
def _label_font() -> Any:
    """DejaVu Sans at the pixel height of the ASCII labels' Hershey font (scale 0.35)."""
    from matplotlib import font_manager
    from PIL import ImageFont

    return ImageFont.truetype(font_manager.findfont("DejaVu Sans"), 11)


def colour_depth(depth: np.ndarray, max_depth: float | None = None) -> np.ndarray:
    """Depth in metres ``[H, W]`` -> uint8 RGB with the turbo colour map from 0 (dark blue) to
    ``max_depth`` (dark red; default: the farthest valid depth); 0 (invalid) is white, a colour
    the map does not hold (its near end is almost black)."""
    depth = np.asarray(depth, np.float32)
    valid = depth > 0
    top = max_depth if max_depth is not None else (depth[valid].max() if valid.any() else 1.0)
    scaled = np.clip(depth / max(top, 1e-6), 0, 1)
    rgb = cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1]
    rgb = rgb.copy()
    rgb[~valid] = 255
    return rgb
