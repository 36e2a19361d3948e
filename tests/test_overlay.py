"""The overlay lands on the projected object; the depth colour map keeps invalid pixels black."""

import numpy as np

from transpose_jax import overlay

K = np.array([[100.0, 0.0, 31.5], [0.0, 100.0, 23.5], [0.0, 0.0, 1.0]], np.float32)


def test_overlay_draws_inside_the_box_and_depth_colours():
    image = np.zeros((48, 64, 3), np.uint8)
    info = dict(bbox_min=[[-0.02, -0.02, -0.02]], bbox_max=[[0.02, 0.02, 0.02]])
    det = dict(
        label=0,
        score=0.9,
        box=[20, 12, 44, 36],
        R=np.eye(3),
        t=[0.0, 0.0, 0.5],
        **{"class": "apple"},
    )
    out = overlay.draw_overlay(image, [det], K.astype(np.float64), info)
    assert out.shape == image.shape and out.any() and not image.any()
    drawn = np.argwhere(out[14:].any(-1))  # below the class/score text
    # The projected cube spans 31.5 ± 100·0.02/0.48 ≈ ±4.2 px around the principal point; the
    # axes reach 0.02 m along x and y from the centre (4 px).
    assert drawn[:, 1].min() >= 24 and drawn[:, 1].max() <= 39  # ±2 px of line width and AA
    d = np.array([[0.0, 1.0], [2.0, 4.0]], np.float32)
    rgb = overlay.colour_depth(d)
    assert rgb.dtype == np.uint8 and (rgb[0, 0] == 0).all() and rgb[1, 1].any()
