"""Resize to the network input: K and boxes through ``u' = (u + ½) s − ½ − o``, its inverse for
depth maps, the objects a window leaves out, and the virtual camera."""

from __future__ import annotations

import logging

import cv2
import numpy as np
import pytest
from small_records import K0, small_record

from transpose_jax.data import resize as resize_module
from transpose_jax.data.pipeline import make_example
from transpose_jax.data.resize import camera_coverage, resize, unresize_depth


@pytest.mark.parametrize("mode", ["fit", "crop"])
@pytest.mark.parametrize("hw", [(120, 160), (100, 180)])
def test_resize_updates_K_and_boxes(mode, hw):
    rec = small_record(0, n=3, hw=hw)
    rec["boxes"] = np.clip(rec["boxes"], 0, [hw[1] - 1, hw[0] - 1] * 2)
    out, (rh, rw) = resize(rec, (60, 80), mode)
    assert out["image"].shape == (60, 80, 3) and out["depth"].shape == (60, 80)
    assert out["mask"].sum() == rh * rw and out["mask"][:rh, :rw].all()
    # A 3D point projects, with the new K, to where the pixel (u, v) went: (u + ½) s − ½ − o.
    s = (rw / hw[1], rh / hw[0]) if mode == "fit" else None
    point = np.array([0.03, -0.02, 1.0])
    uv0 = (K0 @ point)[:2] / point[2]
    uv1 = (out["K"] @ point)[:2] / point[2]
    if mode == "fit":
        np.testing.assert_allclose(uv1, (uv0 + 0.5) * np.array(s) - 0.5, atol=1e-9)
    else:
        scale = max(60 / hw[0], 80 / hw[1])
        nh, nw = round(hw[0] * scale), round(hw[1] * scale)
        offset = np.array([(nw - 80) // 2, (nh - 60) // 2])
        np.testing.assert_allclose(
            uv1, (uv0 + 0.5) * [nw / hw[1], nh / hw[0]] - 0.5 - offset, atol=1e-9
        )
    # Boxes follow the same map (then clipped to the window).
    centres = (out["t"] @ out["K"].T)[:, :2] / out["t"][:, 2:]
    box_centres = (out["boxes"][:, :2] + out["boxes"][:, 2:]) / 2
    inside = (box_centres > 3).all(1) & (box_centres < [rw - 4, rh - 4]).all(1)
    np.testing.assert_allclose(box_centres[inside], centres[inside], atol=1e-6)


@pytest.mark.parametrize("mode", ["fit", "crop"])
@pytest.mark.parametrize("hw", [(120, 160), (100, 180), (90, 60)])
def test_unresize_depth_returns_a_prediction_to_the_camera_image(mode, hw):
    """A depth field known at every input pixel comes back to the record's pixels through the
    two intrinsics alone: exact (bilinear of a linear field) inside, nothing from the padding,
    and a crop's overhang not covered."""
    rec = small_record(0, n=1, hw=hw)
    out, (rh, rw) = resize(rec, (60, 80), mode)
    scale = min(60 / hw[0], 80 / hw[1]) if mode == "fit" else max(60 / hw[0], 80 / hw[1])
    nh, nw = round(hw[0] * scale), round(hw[1] * scale)
    (sy, sx), (oy, ox) = (nh / hw[0], nw / hw[1]), (0, 0)
    if mode == "crop":
        oy, ox = (nh - 60) // 2, (nw - 80) // 2

    def field(u, v):
        return 1.0 + 0.01 * u + 0.005 * v

    y, x = np.mgrid[0:60, 0:80].astype(float)
    pred = field((x + 0.5 + ox) / sx - 0.5, (y + 0.5 + oy) / sy - 0.5).astype(np.float32)
    pred[~out["mask"]] = 99.0  # the network's output over the padding
    back, covered = unresize_depth(pred, out["K"], rec["K"], hw)
    assert back.shape == covered.shape == hw
    v, u = np.mgrid[0 : hw[0], 0 : hw[1]].astype(float)
    xi, yi = (u + 0.5) * sx - 0.5 - ox, (v + 0.5) * sy - 0.5 - oy  # where each pixel went
    want_covered = (xi >= -0.5) & (xi <= rw - 0.5) & (yi >= -0.5) & (yi <= rh - 0.5)
    np.testing.assert_array_equal(covered, want_covered)
    assert covered.all() == (mode == "fit" or hw[0] * 80 == hw[1] * 60)
    inside = (xi >= 0) & (xi <= rw - 1) & (yi >= 0) & (yi <= rh - 1)
    np.testing.assert_allclose(back[inside], field(u, v)[inside], atol=1e-4)
    # At the border an edge pixel extends (half an input pixel): never the padding's 99.
    edge = covered & ~inside
    assert np.abs(back[edge] - field(u, v)[edge]).max(initial=0) < 0.02
    assert not back[~covered].any()


def test_objects_outside_the_crop_window_are_left_out_with_a_warning(caplog, monkeypatch):
    monkeypatch.setattr(resize_module, "_CROPPED", {"objects": 0, "next": 1})
    rec = small_record(0, n=3, hw=(60, 240))  # cropped to its middle third: columns 80-159
    # left edge (out); centre (in); across the window's left border (clipped to it)
    rec["boxes"] = np.array([[2.0, 10, 30, 40], [110, 10, 130, 40], [70, 5, 100, 50]])
    with caplog.at_level(logging.DEBUG, logger="transpose_jax.data.resize"):
        out, _ = resize(rec, (60, 80), "crop")
        for _ in range(4):
            resize(rec, (60, 80), "crop")
    assert len(out["boxes"]) == len(out["labels"]) == 2
    np.testing.assert_allclose(out["boxes"], [[30, 10, 50, 40], [0, 5, 20, 50]])
    np.testing.assert_array_equal(out["labels"], rec["labels"][1:])
    levels = [r.levelno for r in caplog.records if "outside the crop window" in r.message]
    # loud whenever the running count reaches a power of two (1, 2, 4), quiet in between: the
    # total stays in the log (it was warned once, the rest at debug level)
    assert levels == [
        logging.WARNING,
        logging.WARNING,
        logging.DEBUG,
        logging.WARNING,
        logging.DEBUG,
    ]
    assert "4 so far in this process, warned again at 8" in caplog.records[3].message


def test_fit_keeps_objects_at_the_image_border(caplog, monkeypatch):
    """Downscaled 640 -> 80, a box whose pixels lie in the image's last (or first) columns
    was dropped as "outside the crop window" under data.resize_mode='fit': its pixel centres
    map past the last cell's centre, though its pixels' area overlaps the last cell."""
    monkeypatch.setattr(resize_module, "_CROPPED", {"objects": 0, "next": 1})
    rec = small_record(0, n=3, hw=(480, 640))
    rec["boxes"] = np.array([[636.0, 100, 639, 300], [0, 100, 2, 300], [300, 100, 400, 300]])
    with caplog.at_level(logging.DEBUG, logger="transpose_jax.data.resize"):
        out, (rh, rw) = resize(rec, (60, 80), "fit")
    assert not [r for r in caplog.records if "left out" in r.message]
    np.testing.assert_array_equal(out["labels"], rec["labels"])
    assert np.all(out["boxes"] >= 0) and np.all(out["boxes"] <= [rw - 1, rh - 1] * 2)
    np.testing.assert_allclose(out["boxes"][:2, [0, 2]], [[rw - 1, rw - 1], [0, 0]], atol=0.3)
    ex = make_example(rec, image_size=(60, 80), max_objects=4)
    assert ex["valid"].sum() == 3


def test_resize_image_content_and_depth():
    rec = small_record(1, n=1)
    rec["image"][:] = 0
    rec["image"][40:80, 60:100] = 255  # a white square
    # Distinct depths with a hole of no depth (0): nearest-neighbour resizing neither blends
    # depths into values that were never measured nor spreads the hole.
    rng = np.random.default_rng(4)
    rec["depth"] = rng.uniform(0.5, 2.0, rec["depth"].shape).astype(np.float32)
    rec["depth"][40:80, 60:100] = 0
    out, _ = resize(rec, (60, 80), "fit")
    white = np.nonzero(out["image"][..., 0] > 127)
    assert (white[0].min(), white[0].max(), white[1].min(), white[1].max()) == (20, 39, 30, 49)
    assert np.isin(out["depth"], rec["depth"]).all()
    hole = np.zeros((60, 80), bool)
    hole[20:40, 30:50] = True
    np.testing.assert_array_equal(out["depth"] == 0, hole)
    padded, (rh, rw) = resize(small_record(2, hw=(100, 200)), (60, 80), "fit")
    assert (
        (rh, rw) == (40, 80) and not padded["mask"][40:].any() and np.all(padded["depth"][40:] == 0)
    )


def test_resized_depth_and_object_map_sample_the_pixel_centres():
    """Depth and the object map take the source pixel under each output pixel's centre,
    u = (u' + ½)/s − ½, the mapping of the image and K: a 12-wide ramp to 4 reads pixels 1, 4, 7
    and 10 (OpenCV's INTER_NEAREST read 0, 3, 6, 9: half a source pixel off)."""
    rec = small_record(5, n=1, hw=(12, 12))
    rec["depth"] = np.tile(np.arange(1, 13, dtype=np.float32), (12, 1))
    rec["masks"] = np.zeros((1, 12, 12), bool)
    rec["masks"][0, :, 4:] = True
    rec["boxes"] = np.array([[4.0, 0.0, 12.0, 12.0]])
    out, _ = resize(rec, (4, 4), "fit", object_map=True)
    np.testing.assert_array_equal(out["depth"], np.tile([2.0, 5.0, 8.0, 11.0], (4, 1)))
    np.testing.assert_array_equal(out["obj_map"], np.tile([-1, 0, 0, 0], (4, 1)))


def _spot(hw, u, v):
    """A smooth bright spot (a Gaussian of σ 2 px) centred on pixel (u, v), RGB uint8."""
    ys, xs = np.mgrid[: hw[0], : hw[1]]
    spot = 255.0 * np.exp(-((xs - u) ** 2 + (ys - v) ** 2) / 8.0)
    return np.repeat(np.round(spot).astype(np.uint8)[..., None], 3, axis=-1)


def _centroid(image):
    w = image[..., 0].astype(np.float64)
    ys, xs = np.mgrid[: w.shape[0], : w.shape[1]]
    return np.array([(xs * w).sum(), (ys * w).sum()]) / w.sum()


@pytest.mark.parametrize("zoom", [0.5, 1.65])
def test_a_virtual_camera_sees_the_record_through_its_own_intrinsics(zoom):
    """``resize(camera=K')``: a point seen at pixel p lands at K' K⁻¹ p (shrunk by area
    averaging, enlarged bilinearly), the depth goes the same way by nearest sampling, K is K',
    the whole input is real, boxes follow the map, and an object outside the view is left out
    into ``left_out``; ``camera_coverage`` is the share of the image's pixels in view."""
    hw = (90, 120)
    K_src = np.array([[120.0, 0, 60.0], [0, 121.0, 45.0], [0, 0, 1]])
    K_t = np.array([[120.0 * zoom, 0, 30.0], [0, 121.0 * zoom, 22.0], [0, 0, 1]])
    t = np.array([[0.05, 0.02, 1.0], [-0.45, 0.0, 1.0]])  # the second one far off to the left
    uv = (t @ K_src.T)[:, :2] / t[:, 2:]
    record = dict(
        id="r", image=_spot(hw, 70, 50), depth=np.full(hw, 1.5, np.float32), K=K_src,
        labels=np.array([0, 1]), R=np.tile(np.eye(3), (2, 1, 1)), t=t,
        boxes=np.concatenate([uv - 4, uv + 4], 1), visib_fract=np.ones(2),
    )  # fmt: skip
    out, real = resize(record, (48, 64), camera=K_t)
    A = K_t @ np.linalg.inv(K_src)
    assert real == (48, 64) and out["mask"].all() and np.array_equal(out["K"], K_t)
    # the depth: the image's 1.5 m where the camera sees it, 0 (no depth) beyond; the image
    # there the colour of padding
    u = (np.arange(120) - 60.0) * zoom + 30.0
    v = (np.arange(90) - 45.0) * zoom + 22.0
    cols = (u.min() - 0.5 <= np.arange(64)) & (np.arange(64) <= u.max() + 0.5)
    rows = (v.min() - 0.5 <= np.arange(48)) & (np.arange(48) <= v.max() + 0.5)
    inside = rows[:, None] & cols[None]
    padded = np.pad(inside, 1).astype(np.uint8)  # beyond the canvas: outside
    core = cv2.erode(padded, np.ones((3, 3), np.uint8))[1:-1, 1:-1] > 0  # no fill mixed in
    seen = np.where(core[..., None], out["image"], 0)
    np.testing.assert_allclose(_centroid(seen), (A @ [70.0, 50.0, 1.0])[:2], atol=0.05)
    assert (out["image"][~inside] == resize_module.MEAN_RGB).all()
    assert (out["depth"][inside] > 0).mean() > 0.95
    assert (out["depth"][~inside] == 0).all() and set(np.unique(out["depth"])) <= {0.0, 1.5}
    kept_centre = (out["boxes"][0, :2] + out["boxes"][0, 2:]) / 2
    np.testing.assert_allclose(kept_centre, (out["t"][0] @ K_t.T)[:2] / out["t"][0, 2], atol=1e-6)
    if zoom < 1:  # the whole image in view: both kept
        assert out["labels"].tolist() == [0, 1] and not len(out["left_out"]["labels"])
    else:
        assert out["labels"].tolist() == [0] and out["left_out"]["labels"].tolist() == [1]
        np.testing.assert_allclose(out["left_out"]["t"], t[1:])
    share = ((u >= -0.5) & (u <= 63.5)).mean() * ((v >= -0.5) & (v <= 47.5)).mean()
    assert camera_coverage(K_src, hw, K_t, (48, 64)) == pytest.approx(share)
    with pytest.raises(ValueError, match=r"a virtual camera needs zero-skew cameras"):
        skewed = K_src.copy()
        skewed[0, 1] = 1.0
        resize({**record, "K": skewed}, (48, 64), camera=K_t)
    with pytest.raises(ValueError, match=r"positive finite focal lengths, got fx, fy 120, 121 "
                                         r"and the camera's -60, 60.5"):  # fmt: skip
        resize(record, (48, 64), camera=K_t * [[-0.5 / zoom], [0.5 / zoom], [1]])


def test_a_virtual_camera_fills_the_window_a_training_image_filled():
    """Training images of another aspect ratio, fitted, leave padding (mask False) below their
    window; the virtual camera's input was all real, content and objects where training never
    had any. Only the window is real now, the rest padding, objects beyond it left out."""
    hw = (90, 120)
    K_src = np.array([[120.0, 0, 59.5], [0, 120.0, 44.5], [0, 0, 1]])
    K_t = np.array([[64.0, 0, 31.5], [0, 64.0, 17.5], [0, 0, 1]])  # a 36x64 training window
    t = np.array([[0.0, 0.0, 1.0], [0.0, 0.34, 1.0]])  # the second 41 px below the centre
    uv = (t @ K_src.T)[:, :2] / t[:, 2:]
    record = dict(
        id="r", image=np.full((*hw, 3), 200, np.uint8), depth=np.full(hw, 1.0, np.float32),
        K=K_src, labels=np.array([0, 1]), R=np.tile(np.eye(3), (2, 1, 1)), t=t,
        boxes=np.concatenate([uv - 3, uv + 3], 1), visib_fract=np.ones(2),
        masks=np.ones((2, *hw), bool),
    )  # fmt: skip
    out, real = resize(record, (48, 64), camera=K_t, window=(36, 64), object_map=True)
    assert real == (36, 64) and out["mask"][:36].all() and not out["mask"][36:].any()
    assert (out["image"][36:] == resize_module.MEAN_RGB).all() and (out["depth"][36:] == 0).all()
    assert (out["image"][:36] == 200).all() and (out["obj_map"][36:] == -1).all()
    assert out["labels"].tolist() == [0] and out["left_out"]["labels"].tolist() == [1]
    seen = camera_coverage(K_src, hw, K_t, (48, 64), window=(36, 64))
    assert seen == pytest.approx(68 / 90)  # all columns; rows 11-78: v' = 0.53 (v - 44.5) + 17.5
    with pytest.raises(ValueError, match=r"window \(50, 64\) must lie in the \(48, 64\) input"):
        resize(record, (48, 64), camera=K_t, window=(50, 64))
