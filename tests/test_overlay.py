"""The overlay lands on the projected object; the depth colour map keeps invalid pixels black."""

import cv2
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
    # invalid depth is white, a colour the map does not hold; its near end is nearly black
    assert rgb.dtype == np.uint8 and (rgb[0, 0] == 255).all() and not (rgb[1, 1] == 255).all()
    assert (rgb[0, 1] < 255).any() and (rgb[0, 1] != rgb[0, 0]).any()


def test_a_pose_the_camera_cannot_project_still_marks_its_box():
    """A detection with t_z <= 0 was left out of the overlay without a trace (the JSON has it);
    one whose 3D box straddles the camera plane drew mirrored corners across the image. Both now
    show their 2D box and label."""
    image = np.zeros((48, 64, 3), np.uint8)
    info = dict(bbox_min=[[-0.02, -0.02, -0.02]], bbox_max=[[0.02, 0.02, 0.02]])
    for tz in (-0.5, 0.01):
        det = dict(label=0, score=0.9, box=[20, 12, 44, 36], R=np.eye(3), t=[0.0, 0.0, tz],
                   **{"class": "apple"})  # fmt: skip
        drawn = np.argwhere(
            overlay.draw_overlay(image, [det], K.astype(np.float64), info)[14:].any(-1)
        )
        assert len(drawn), tz
        assert drawn[:, 1].min() >= 19 and drawn[:, 1].max() <= 45, tz  # the 2D box ± AA
        assert drawn[:, 0].max() + 14 <= 37, tz


def test_the_x_axis_is_drawn_along_the_rotated_model_x():
    """R = 60 deg about the camera z: model x points to (cos 60, sin 60, 0), down-right in the
    image (v grows downward); R.T would draw it up-right."""
    a = np.deg2rad(60)
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    info = dict(bbox_min=[[-0.02] * 3] * 4, bbox_max=[[0.02] * 3] * 4)
    det = dict(label=3, score=0.9, box=[0, 0, 63, 47], R=R, t=[0.0, 0.0, 0.2], **{"class": "c"})
    out = overlay.draw_overlay(np.zeros((48, 64, 3), np.uint8), [det], K, info).astype(int)
    red = np.argwhere((out[..., 0] > 150) & (out[..., 1] < 80) & (out[..., 2] < 80))
    assert len(red) > 3
    assert red[:, 0].mean() > 23.5 + 3 and red[:, 1].mean() > 31.5 + 1  # below right of centre


def test_a_class_name_in_another_script_is_drawn_not_question_marks():
    """OpenCV's Hershey font draws each non-ASCII character as '?': 'Äbel' read '??bel'. The
    label is drawn through Pillow now, in the label's place above the box."""
    info = dict(bbox_min=[[-0.02] * 3], bbox_max=[[0.02] * 3])
    det = dict(label=0, score=0.9, box=[8, 30, 40, 46], R=np.eye(3), t=[0.0, 0.0, -0.5])

    def label(name):
        out = overlay.draw_overlay(np.zeros((48, 64, 3), np.uint8), [{**det, "class": name}], K,
                                   info)  # fmt: skip
        return out[:29].any(-1)  # above the 2D box (its top at row 30): the text alone

    umlaut, ascii_name = label("Äbel"), label("Abel")  # no descenders
    assert 20 < umlaut.sum() and 20 < ascii_name.sum()
    rows, cols = np.nonzero(umlaut)
    assert rows.max() <= 28 and cols.min() >= 6  # on the baseline at row 27, from column 8
    assert rows.min() < np.nonzero(ascii_name)[0].min()  # the dots above the Ä
    question = np.zeros((48, 64, 3), np.uint8)
    cv2.putText(question, "??bel 0.90", (8, 27), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (230, 25, 75))
    assert (umlaut != question[:29].any(-1)).mean() > 0.05
