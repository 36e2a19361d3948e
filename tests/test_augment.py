"""Augmentation: colour jitter, and the in-plane rotation whose labels must stay exact."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from transpose_jax.data import resize
from transpose_jax.data.augment import (
    DEFAULT_AUGMENT,
    colour_jitter,
    in_plane_rotation,
    rotate_in_plane,
)
from transpose_jax.data.pipeline import Loader, make_example

# fx ≠ fy and a principal point off the centre: the pixel map K R_z K⁻¹ is not a plain rotation
K = np.array([[190.0, 0.0, 70.3], [0.0, 230.0, 66.8], [0.0, 0.0, 1.0]])
HW = (120, 160)
# an asymmetric cloud of model points (m)
POINTS = np.random.default_rng(0).uniform(-0.1, 0.1, (1, 16, 3)) * [1.0, 0.6, 0.8]


def _rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q * np.linalg.det(q)


def _project(points: np.ndarray, R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    cam = points @ R.T + t
    uvw = cam @ K.T
    return uvw[:, :2] / uvw[:, 2:], cam[:, 2]


def _splat(ts: list[np.ndarray], Rs: list[np.ndarray], points: np.ndarray = POINTS[0]) -> dict:
    """A record whose objects are the model points drawn as 5×5 white squares (their visible
    mask), with each square's depth the point's z: what a renderer would give, point by point."""
    image = np.zeros((*HW, 3), np.uint8)
    depth = np.zeros(HW, np.float32)
    masks = np.zeros((len(ts), *HW), bool)
    for j, (R, t) in enumerate(zip(Rs, ts, strict=True)):
        uv, z = _project(points, R, t)
        for (u, v), zi in zip(np.rint(uv).astype(int), z, strict=True):
            if 2 <= u < HW[1] - 2 and 2 <= v < HW[0] - 2:
                image[v - 2 : v + 3, u - 2 : u + 3] = 255
                depth[v - 2 : v + 3, u - 2 : u + 3] = zi
                masks[j, v - 2 : v + 3, u - 2 : u + 3] = True
    boxes = []
    for m in masks:
        cols, rows = np.flatnonzero(m.any(0)), np.flatnonzero(m.any(1))
        boxes.append([cols[0], rows[0], cols[-1], rows[-1]])
    n = len(ts)
    return dict(id="splat", image=image, depth=depth, K=K.copy(), labels=np.zeros(n, np.int64),
                R=np.stack(Rs), t=np.stack(ts), boxes=np.asarray(boxes, float), masks=masks,
                visib_fract=np.full(n, 0.8))  # fmt: skip


def test_in_plane_rotation_moves_pixels_and_pose_together() -> None:
    """After the turn, the model points projected with the new pose (R_z R, R_z t) land on the
    rotated image's object pixels, with their depth unchanged, for a K with fx ≠ fy and an
    off-centre principal point; the pose stays a rotation, and the distance is kept."""
    rng = np.random.default_rng(1)
    R, t = _rotation(rng), np.array([0.01, -0.02, 0.6])
    rec = _splat([t], [R])
    uv0 = np.rint(_project(POINTS[0], R, t)[0])
    for degrees in (-70.0, 25.0, 180.0):
        out, dropped = rotate_in_plane(rec, degrees)
        assert dropped == 0
        Rz = in_plane_rotation(degrees)
        np.testing.assert_allclose(out["R"][0], Rz @ R, atol=1e-12)
        np.testing.assert_allclose(out["t"][0], Rz @ t, atol=1e-12)
        np.testing.assert_allclose(out["R"][0] @ out["R"][0].T, np.eye(3), atol=1e-12)
        uv, z = _project(POINTS[0], out["R"][0], out["t"][0])
        px = np.rint(uv).astype(int)
        inside = (px[:, 0] >= 2) & (px[:, 0] < HW[1] - 2) & (px[:, 1] >= 2) & (px[:, 1] < HW[0] - 2)
        assert inside.sum() >= 12
        u, v = px[inside, 0], px[inside, 1]
        assert (out["image"][v, u] == 255).all() and out["masks"][0][v, u].all()
        # a point whose square overlaps no other square keeps its own depth
        d = np.abs(uv0[:, None] - uv0[None]).max(-1) + 9 * np.eye(len(uv0))
        alone = inside & (d.min(1) >= 5)
        assert alone.sum() >= 4
        np.testing.assert_allclose(out["depth"][px[alone, 1], px[alone, 0]], z[alone], rtol=1e-6)
        cols = np.flatnonzero(out["masks"][0].any(0))
        rows = np.flatnonzero(out["masks"][0].any(1))
        np.testing.assert_array_equal(out["boxes"][0], [cols[0], rows[0], cols[-1], rows[-1]])
        assert out["image"].shape == rec["image"].shape and out["depth"].dtype == np.float32
    same, _ = rotate_in_plane(rec, 0.0)
    np.testing.assert_array_equal(same["image"], rec["image"])
    np.testing.assert_array_equal(same["boxes"], rec["boxes"])


def test_full_boxes_come_from_the_projected_model_points() -> None:
    rng = np.random.default_rng(2)
    R, t = _rotation(rng), np.array([-0.02, 0.01, 0.5])
    rec = _splat([t], [R])
    out, _ = rotate_in_plane(rec, 40.0, box="full", points=POINTS)
    uv, _ = _project(POINTS[0], in_plane_rotation(40.0) @ R, in_plane_rotation(40.0) @ t)
    np.testing.assert_allclose(out["boxes"][0], [*uv.min(0), *uv.max(0)], atol=1e-9)
    with pytest.raises(ValueError, match=r"data\.box='full' needs the dataset's model points"):
        rotate_in_plane(rec, 40.0, box="full")
    del rec["masks"]
    with pytest.raises(ValueError, match=r"splat: config\.data\.augment\.rotate needs the objects"):
        rotate_in_plane(rec, 40.0)


def test_an_object_turned_out_of_the_image_is_left_out_and_counted(caplog, monkeypatch) -> None:
    """An object near a corner of the 4:3 image leaves it under a quarter turn: it is dropped
    with a warning, and the one left keeps its label; the part of an object that leaves the
    image lowers its visib_fract."""
    monkeypatch.setattr(resize, "_CROPPED", {"objects": 0, "next": 1})
    eye = np.eye(3)
    corner = np.array([(6 - K[0, 2]) / K[0, 0], (6 - K[1, 2]) / K[1, 1], 1.0]) * 0.8
    centre = np.array([0.0, 0.0, 0.7])
    small = POINTS[0] * 0.1  # a few pixels across
    rec = _splat([corner, centre], [eye, eye], small)
    rec["labels"] = np.array([0, 1])
    out, dropped = rotate_in_plane(rec, 90.0)
    assert dropped == 1
    np.testing.assert_array_equal(out["labels"], [1])
    assert out["masks"].shape == (1, *HW) and len(out["R"]) == len(out["boxes"]) == 1
    assert out["visib_fract"][0] == pytest.approx(0.8)
    edge = rotate_in_plane(_splat([corner * [0.6, 0.6, 1.0]], [eye]), 90.0)[0]  # 50 px across
    assert 0 < edge["visib_fract"][0] < 0.8  # part of it turned out of the image
    aug = dict(DEFAULT_AUGMENT, rotate=180.0)
    with caplog.at_level(logging.WARNING, logger="transpose_jax.data.resize"):
        for seed in range(40):  # some angles turn the corner object out
            make_example(rec, image_size=HW, max_objects=4, rng=np.random.default_rng(seed),
                         augment=aug)  # fmt: skip
    assert "rotated out of the image by data.augment.rotate" in caplog.text


def test_make_example_rotation_is_off_at_zero_and_exact_when_on() -> None:
    """rotate=0 (the default) draws nothing, so colour jitter sees the draws it always saw; a
    rotation draws α ~ U(−rotate, rotate) first and the example's labels follow it."""
    rng = np.random.default_rng(3)
    R, t = _rotation(rng), np.array([0.0, 0.01, 0.55])
    rec = _splat([t], [R])
    colour_only = {k: v for k, v in DEFAULT_AUGMENT.items() if k != "rotate"}
    a = make_example(rec, image_size=HW, max_objects=2, rng=np.random.default_rng(5),
                     augment=dict(DEFAULT_AUGMENT))  # fmt: skip
    b = make_example(rec, image_size=HW, max_objects=2, rng=np.random.default_rng(5),
                     augment=colour_only)  # fmt: skip
    np.testing.assert_array_equal(a["image"], b["image"])
    np.testing.assert_array_equal(a["R"], b["R"])
    turned = make_example(rec, image_size=HW, max_objects=2, rng=np.random.default_rng(5),
                          augment=dict(DEFAULT_AUGMENT, rotate=30.0))  # fmt: skip
    alpha = np.random.default_rng(5).uniform(-30.0, 30.0)
    np.testing.assert_allclose(turned["R"][0], in_plane_rotation(alpha) @ R, atol=1e-6)
    np.testing.assert_allclose(turned["t"][0], in_plane_rotation(alpha) @ t, atol=1e-6)
    assert not np.allclose(turned["R"][0], a["R"][0])


def test_loader_needs_model_points_for_full_boxes() -> None:
    rec = _splat([np.array([0.0, 0.0, 0.6])], [np.eye(3)])
    with pytest.raises(ValueError, match=r"data\.box='full' .* no models\['points'\]"):
        Loader([rec, rec], batch_size=1, image_size=HW, max_objects=2, train=True,
               augment=dict(rotate=10.0), box="full", process_index=0, process_count=1)  # fmt: skip


def test_colour_jitter_identity_and_range():
    rng = np.random.default_rng(0)
    image = rng.random((8, 8, 3), dtype=np.float32)
    zero = dict(brightness=0.0, contrast=0.0, saturation=0.0, hue=0.0, noise=0.0)
    np.testing.assert_allclose(colour_jitter(image, rng, zero), image, atol=1e-6)
    out = colour_jitter(image, rng, dict(DEFAULT_AUGMENT, brightness=0.9))
    assert out.min() >= 0 and out.max() <= 1
    grey = np.full((4, 4, 3), 0.5, np.float32)  # hue and saturation leave grey grey
    out = colour_jitter(grey, rng, dict(zero, hue=0.5, saturation=0.9))
    np.testing.assert_allclose(out, grey, atol=1e-6)


def test_colour_jitter_strength_above_one_never_inverts():
    """Factors were 1 + U(-s, s): a strength of 1.5 (accepted: "≥ 0") drew negative brightness
    (an all-black image after clipping) or negative contrast (the image inverted)."""
    image = np.random.default_rng(0).uniform(0.2, 0.8, (16, 16, 3)).astype(np.float32)
    zero = dict(brightness=0.0, contrast=0.0, saturation=0.0, hue=0.0, noise=0.0)
    for seed in range(60):
        bright = colour_jitter(image, np.random.default_rng(seed), dict(zero, brightness=1.5))
        assert bright.max() > 0
        contrast = colour_jitter(image, np.random.default_rng(seed), dict(zero, contrast=1.5))
        assert np.corrcoef(contrast.ravel(), image.ravel())[0, 1] >= 0 or contrast.std() < 1e-6


class MeshDataset(list):
    """Records in a list, with a reader's ``models``."""

    models: dict


def test_full_boxes_of_a_mesh_dataset_come_from_its_vertices_and_visib_fract_stays_a_fraction():
    """A BOP reader's models carry meshes beside 2,048 surface samples: the samples miss the
    extreme corners (up to 8.5 px on YCB-V's cracker box), the vertices do not. And nearest
    sampling can add a mask pixel: a fully visible object stays at visib_fract 1."""
    rng = np.random.default_rng(4)
    R, t = _rotation(rng), np.array([0.0, 0.0, 0.6])
    rec = _splat([t], [R])
    rec["visib_fract"] = np.ones(1)
    vertices = POINTS[0] * 1.3  # the "mesh" reaches beyond the point sample

    dataset = MeshDataset([rec])
    dataset.models = dict(points=POINTS, meshes=[(vertices, np.zeros((0, 3), np.int32))])
    loader = Loader(dataset, batch_size=1, image_size=HW, max_objects=2, train=True,
                    augment=dict(DEFAULT_AUGMENT, rotate=60.0, noise=0.0), box="full",
                    process_index=0, process_count=1)  # fmt: skip
    with loader:
        batch = next(iter(loader))
    uv, _ = _project(vertices, batch["R"][0, 0], batch["t"][0, 0])
    box = np.clip([*uv.min(0), *uv.max(0)], 0, [HW[1] - 1, HW[0] - 1] * 2)
    np.testing.assert_allclose(batch["boxes_xyxy"][0, 0], box, atol=1e-3)
    for degrees in (10.0, 33.0, 45.0, 77.0):
        assert rotate_in_plane(rec, degrees)[0]["visib_fract"][0] <= 1.0


def test_the_turned_depth_map_takes_only_values_of_the_original():
    """Depth is resampled by nearest neighbour: bilinear sampling would invent depths between 0
    (invalid) and 0.6 m, and between 0.6 and 1.5 m, at the edges — ground truth of no surface."""
    depth = np.zeros((120, 160), np.float32)
    depth[30:90, 40:120] = 0.6
    depth[30:90, 80:120] = 1.5
    rec = dict(id="step", image=np.zeros((120, 160, 3), np.uint8), depth=depth, K=K.copy())
    for degrees in (7.0, 25.0, -63.0):
        out, _ = rotate_in_plane(rec, degrees)
        assert set(np.unique(out["depth"])) <= {0.0, np.float32(0.6), np.float32(1.5)}
