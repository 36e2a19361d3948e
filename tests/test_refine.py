"""Depth refinement (eq. 9–14) against hand-computed values and closed forms."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from transpose_jax import refine

K = np.array([[500.0, 0.0, 320.0], [0.0, 510.0, 240.0], [0.0, 0.0, 1.0]], np.float32)
IMAGE_HW = (480, 640)
RNG = np.random.default_rng(0)


def _ramp(h=120, w=160):
    """A depth map whose every pixel differs: depth[r, c] = 1 + 0.01 r + 0.0001 c."""
    r, c = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    return (1.0 + 0.01 * r + 0.0001 * c).astype(np.float32)


def test_constant_depth_plane_gives_exact_t1():
    depth = np.full((120, 160), 2.0, np.float32)
    boxes = np.array([[300, 200, 340, 260], [0, 0, 64, 48], [600, 400, 639, 479]], np.float32)
    centre = np.stack([(boxes[:, 0] + boxes[:, 2]) / 2, (boxes[:, 1] + boxes[:, 3]) / 2], -1)
    expected = np.stack(
        [2.0 * (centre[:, 0] - 320) / 500, 2.0 * (centre[:, 1] - 240) / 510, np.full(3, 2.0)], -1
    )
    for window in (1, 5):
        t1, valid = refine.translation_from_depth(
            boxes, depth, K, IMAGE_HW, window=window, return_valid=True
        )
        np.testing.assert_allclose(t1, expected, rtol=1e-6, atol=1e-7)
        assert np.asarray(valid).all()
    np.testing.assert_allclose(expected[0], [0.0, 2.0 * -10 / 510, 2.0], rtol=1e-6)


def test_patch_scaling_and_centre_follow_eq_9_10():
    # 640x480 -> 160x120 (s = 1/4), box of even sizes: psi = [8, 20, 16, 16]
    psi = refine.box_ops.to_patch(np.array([8.0, 4.0, 24.0, 20.0]))
    psi_d = refine.patch_to_depth(psi, (480, 640), (120, 160))
    np.testing.assert_allclose(psi_d, [1.625, 4.625, 4.0, 4.0], rtol=1e-6)
    np.testing.assert_allclose(refine.patch_centre(psi_d), [3.625, 2.625], rtol=1e-6)
    # odd patch sizes (W = 7, H = 9): psi = [10, 29, 9, 7] -> [2.125, 6.875, 2.25, 1.75]
    psi_d = refine.patch_to_depth([10.0, 29.0, 9.0, 7.0], (480, 640), (120, 160))
    np.testing.assert_allclose(psi_d, [2.125, 6.875, 2.25, 1.75], rtol=1e-6)
    np.testing.assert_allclose(refine.patch_centre(psi_d), [3.0, 5.75], rtol=1e-6)
    # odd image and depth sizes (641 x 481 -> 161 x 121): eq. 9 with s = W_d / W_o, H_d / H_o
    sx, sy = 161 / 641, 121 / 481
    psi = np.array([100.0, 91.0, 41.0, 37.0])
    psi_d = np.asarray(refine.patch_to_depth(psi, (481, 641), (121, 161)))
    hand = [(100.5 * sx) - 0.5, (91.5 * sy) - 0.5, 41 * sy, 37 * sx]
    np.testing.assert_allclose(psi_d, hand, rtol=1e-6)
    # the scaled centre is the original centre (118.5, 70.5) mapped onto the depth map
    np.testing.assert_allclose(
        refine.patch_centre(psi_d), [119.0 * sx - 0.5, 71.0 * sy - 0.5], rtol=1e-6
    )


def test_centre_pixel_is_the_depth_cell_holding_c_d():
    depth = _ramp()
    # C_d = (3.625, 2.625) -> pixel (row 3, col 4); C_d = (3.0, 5.75) -> (row 6, col 3)
    boxes = np.array([[8.0, 4.0, 24.0, 20.0], [10.0, 20.0, 17.0, 29.0]])
    z, valid = refine.centre_depth(boxes, depth, IMAGE_HW)
    np.testing.assert_allclose(z, [depth[3, 4], depth[6, 3]], rtol=1e-6)
    assert np.asarray(valid).all()


def test_window_median_uses_valid_depths_inside_the_patch():
    depth = np.full((12, 16), 3.0, np.float32)
    # box on the depth map's own grid (image = depth size): C_d = (7, 5), a 5x5 window
    box = np.array([5.0, 3.0, 9.0, 7.0], np.float32)
    depth[3:8, 5:10] += np.arange(25, dtype=np.float32).reshape(5, 5) * 0.01
    depth[5, 7] = 9.0  # outlier at the centre
    depth[4, 6] = 0.0  # hole
    z1, _ = refine.centre_depth(box, depth, (12, 16), window=1)
    z5, valid = refine.centre_depth(box, depth, (12, 16), window=5)
    inside = depth[3:8, 5:10]
    assert float(z1) == pytest.approx(depth[5, 7])
    assert float(z5) == pytest.approx(np.median(inside[inside > 0]))
    assert bool(valid)
    # a patch narrower than the window only uses its own pixels (column 7, rows 3..7)
    thin = np.array([7.0, 3.0, 7.2, 7.0], np.float32)
    z_thin, _ = refine.centre_depth(thin, depth, (12, 16), window=5)
    col = depth[3:8, 7]
    assert float(z_thin) == pytest.approx(np.median(col[col > 0]))
    # pixels beyond the map are ignored: a box centred on the corner pixel gets the median of
    # the 3 x 3 of its window that exist (clipped taps would count row and column 0 again: 1.0002)
    ramp = _ramp()
    corner = np.array([-3.0, -3.0, 3.0, 3.0], np.float32)
    z_corner, v_corner = refine.centre_depth(corner, ramp, ramp.shape, window=5)
    assert bool(v_corner) and float(z_corner) == pytest.approx(np.median(ramp[0:3, 0:3]))


def test_invalid_depth_or_outside_patch_falls_back_to_t2():
    depth = np.full((120, 160), 2.0, np.float32)
    depth[59:61, 79:81] = 0.0  # 2x2 hole at the image centre
    depth[0, 0] = np.nan
    boxes = np.array(
        [
            [300, 220, 340, 260],  # centre in the hole
            [-100, -80, -20, -10],  # patch outside the image
            [700, 10, 760, 50],  # patch outside the image
            [50, 50, 50, 90],  # zero width
            [0, 0, 2, 2],  # NaN depth at the centre
            [100, 100, 140, 150],  # fine
        ],
        np.float32,
    )
    t1, valid = refine.translation_from_depth(boxes, depth, K, IMAGE_HW, return_valid=True)
    np.testing.assert_array_equal(valid, [False, False, False, False, False, True])
    assert np.isnan(np.asarray(t1)[:5]).all()
    t2 = RNG.normal(size=(6, 3)).astype(np.float32)
    t = np.asarray(refine.fuse_translation(t1, t2, 0.7))
    np.testing.assert_array_equal(t[:5], t2[:5])
    np.testing.assert_allclose(t[5], 0.7 * np.asarray(t1)[5] + 0.3 * t2[5], rtol=1e-6)
    # an explicit flag also forces the fallback; a window rescues a small hole, not a patch
    # outside the image nor a patch whose only pixel is invalid
    t_flag = refine.fuse_translation(t1, t2, 0.7, valid=np.zeros(6, bool))
    np.testing.assert_array_equal(t_flag, t2)
    _, valid5 = refine.translation_from_depth(
        boxes, depth, K, IMAGE_HW, window=5, return_valid=True
    )
    np.testing.assert_array_equal(valid5, [True, False, False, False, False, True])


def test_fusion_weights_obey_their_constraints():
    t1 = RNG.normal(size=(4, 3)).astype(np.float32)
    t2 = RNG.normal(size=(4, 3)).astype(np.float32)
    np.testing.assert_allclose(refine.fuse_translation(t1, t2, 1.0), t1, rtol=1e-6)
    np.testing.assert_allclose(refine.fuse_translation(t1, t2, 0.0), t2, rtol=1e-6)
    w = np.array([0.0, 0.25, 0.5, 1.0], np.float32)  # per query, e.g. per-class weights[labels]
    t = np.asarray(refine.fuse_translation(t1, t2, w))
    np.testing.assert_allclose(t, w[:, None] * t1 + (1 - w[:, None]) * t2, rtol=1e-5, atol=1e-6)
    # w1 + w2 = 1, w >= 0: the result lies on the segment between t1 and t2
    seg = np.linalg.norm(t - t1, axis=1) + np.linalg.norm(t - t2, axis=1)
    np.testing.assert_allclose(seg, np.linalg.norm(t1 - t2, axis=1), rtol=1e-5)
    for bad in (-0.1, 1.5, [0.5, 2.0, 0.1, 0.1]):
        with pytest.raises(ValueError, match=r"\[0, 1\]"):
            refine.fuse_translation(t1, t2, bad)
    clipped = jax.jit(refine.fuse_translation)(t1, t2, 1.7)  # traced: clipped into [0, 1]
    np.testing.assert_allclose(clipped, t1, rtol=1e-6)


def test_depth_fusion_fuses_the_depth_on_the_patch_centres_ray():
    """fusion="depth": z = w1·z1 + (1 − w1)·z2 and t on t1's pixel ray at that z (x, y not
    mixed with t2's); rows without t1 stay exactly t2; the fusion name is checked."""
    ray = np.array([[0.1, -0.05, 1.0], [-0.2, 0.1, 1.0], [0.0, 0.0, 1.0], [0.3, 0.2, 1.0]])
    t1 = (ray * np.array([[0.5], [0.8], [1.2], [0.6]])).astype(np.float32)
    t2 = (t1 + RNG.normal(scale=0.05, size=(4, 3))).astype(np.float32)
    t1[3] = np.nan  # no depth here
    w = np.array([0.0, 0.3, 1.0, 0.5], np.float32)
    t = np.asarray(refine.fuse_translation(t1, t2, w, fusion="depth"))
    z = w[:3] * t1[:3, 2] + (1 - w[:3]) * t2[:3, 2]
    np.testing.assert_allclose(t[:3, 2], z, rtol=1e-6)
    np.testing.assert_allclose(t[:3], ray[:3] * z[:, None], rtol=1e-5)  # on the ray
    np.testing.assert_array_equal(t[3], t2[3])
    # against eq. 14 on the whole vector: the same depth only where w1 is 0 or 1
    whole = np.asarray(refine.fuse_translation(t1, t2, w))
    np.testing.assert_allclose(whole[2], t[2], rtol=1e-6)
    assert np.abs(whole[1, :2] - t[1, :2]).max() > 1e-4
    with pytest.raises(ValueError, match=r"fusion must be one of \('translation', 'depth'\)"):
        refine.fuse_translation(t1, t2, w, fusion="xyz")


def test_jit_and_vmap_over_images_and_queries():
    depths = np.stack([_ramp(), _ramp()[::-1].copy() * 2.0])
    Ks = np.stack([K, K * np.array([[1.1], [1.1], [1.0]], np.float32)])
    boxes = RNG.uniform(0, 400, size=(2, 3, 2)).astype(np.float32)
    boxes = np.concatenate([boxes, boxes + RNG.uniform(10, 80, size=(2, 3, 2))], -1)
    t2 = RNG.normal(size=(2, 3, 3)).astype(np.float32)
    fn = jax.jit(
        jax.vmap(lambda b, d, k, t: refine.refine_translation(b, d, k, IMAGE_HW, t, 0.6, window=3))
    )
    t, t1, valid = fn(boxes, depths, Ks, t2)
    for i in range(2):
        ref_t1, ref_valid = refine.translation_from_depth(
            boxes[i], depths[i], Ks[i], IMAGE_HW, window=3, return_valid=True
        )
        np.testing.assert_allclose(t1[i], ref_t1, rtol=1e-6)
        np.testing.assert_array_equal(valid[i], ref_valid)
        np.testing.assert_allclose(t[i], refine.fuse_translation(ref_t1, t2[i], 0.6), rtol=1e-6)
    assert np.asarray(valid).all()


def test_bad_input_raises():
    depth = np.ones((12, 16), np.float32)
    with pytest.raises(ValueError, match="window"):
        refine.centre_depth(np.zeros(4), depth, (12, 16), window=4)
    with pytest.raises(ValueError, match="depth"):
        refine.centre_depth(np.zeros(4), depth[None], (12, 16))
    with pytest.raises(ValueError, match="K"):
        refine.translation_from_depth(np.zeros(4), depth, np.eye(4), (12, 16))
    with pytest.raises(ValueError, match="image_hw"):
        refine.centre_depth(np.zeros(4), depth, (12, 16, 3))


def _val_split(n, sigma1, sigma2, seed):
    rng = np.random.default_rng(seed)
    gt = rng.normal(size=(n, 3)) * 0.1 + [0.0, 0.0, 1.0]
    return gt + rng.normal(size=(n, 3)) * sigma1, gt + rng.normal(size=(n, 3)) * sigma2, gt


@pytest.mark.parametrize("method", ["least_squares", "inverse_error"])
def test_calibration_picks_the_lower_error_source(method):
    t1, t2, gt = _val_split(400, 0.005, 0.02, seed=1)
    w = refine.calibrate_weights(t1, t2, gt, method=method)
    assert 0.5 < w <= 1.0
    w_swapped = refine.calibrate_weights(t2, t1, gt, method=method)
    assert 0.0 <= w_swapped < 0.5
    fused = np.asarray(refine.fuse_translation(t1, t2, w))
    err = lambda t: np.mean(np.sum((t - gt) ** 2, axis=1))  # noqa: E731
    assert err(fused) < err(t2)
    if method == "least_squares":  # the MSE minimiser is never worse than the better source
        assert err(fused) <= min(err(t1), err(t2)) * (1.0 + 1e-4)
    else:  # the inverse-error weight under-uses a much better t1
        assert err(fused) > err(t1)


def test_calibration_formulas_by_hand():
    gt = np.zeros((2, 3))
    t1 = np.array([[0.01, 0.0, 0.0], [0.0, -0.01, 0.0]])  # errors 1 cm
    t2 = np.array([[0.0, 0.0, 0.03], [-0.03, 0.0, 0.0]])  # errors 3 cm
    assert refine.calibrate_weights(t1, t2, gt, method="inverse_error") == pytest.approx(0.75)
    # least squares: Σ e2·(t2 − t1) / Σ ‖t2 − t1‖² = (9e-4 + 9e-4) / (1e-3 + 1e-3) = 0.9
    assert refine.calibrate_weights(t1, t2, gt) == pytest.approx(0.9)
    assert refine.calibrate_weights(t1, t1, gt) == pytest.approx(0.5)  # t1 = t2: undetermined
    # fusion="depth": the z errors alone, t1's 0 against t2's 3 and 0 cm: w1 = 9e-4 / 9e-4 = 1
    assert refine.calibrate_weights(t1, t2, gt, fusion="depth") == pytest.approx(1.0)
    with pytest.raises(ValueError, match=r"fusion must be one of"):
        refine.calibrate_weights(t1, t2, gt, fusion="xyz")


def test_calibration_per_class_and_validity():
    a1, a2, ag = _val_split(200, 0.004, 0.03, seed=2)  # class 0: depth better
    b1, b2, bg = _val_split(200, 0.05, 0.01, seed=3)  # class 1: regression better
    t1, t2, gt = (np.concatenate(x) for x in ((a1, b1), (a2, b2), (ag, bg)))
    labels = np.repeat([0, 1], 200)
    t1[::7] = np.nan  # invalid depth translations take no part
    w = refine.calibrate_weights(t1, t2, gt, labels=labels, num_classes=3)
    assert w.shape == (3,) and w.dtype == np.float32
    assert w[0] > 0.5 > w[1]
    assert w[2] == pytest.approx(refine.calibrate_weights(t1, t2, gt))  # no samples: pooled
    valid = np.ones(400, bool)
    valid[:200] = False
    only_b = refine.calibrate_weights(t1[200:], t2[200:], gt[200:])  # only class 1 left
    assert refine.calibrate_weights(t1, t2, gt, valid=valid) == pytest.approx(only_b)
    assert refine.calibrate_weights(t1, t2, gt, valid=np.zeros(400, bool)) == 0.0
    with pytest.raises(ValueError, match="labels and num_classes"):
        refine.calibrate_weights(t1, t2, gt, labels=labels)
    with pytest.raises(ValueError, match="method"):
        refine.calibrate_weights(t1, t2, gt, method="median")
    assert jnp.isfinite(jnp.asarray(w)).all()


def test_depth_offset_moves_t1_along_the_pixel_ray():
    K = np.array([[100.0, 0.0, 31.5], [0.0, 100.0, 23.5], [0.0, 0.0, 1.0]], np.float32)
    depth = np.full((12, 16), 0.5, np.float32)
    box = np.array([[10.0, 8.0, 30.0, 20.0]], np.float32)
    t0 = np.asarray(refine.translation_from_depth(box, depth, K, (48, 64)))
    t1 = np.asarray(refine.translation_from_depth(box, depth, K, (48, 64), depth_offset=0.04))
    np.testing.assert_allclose(t1[:, 2], 0.54, atol=1e-6)
    np.testing.assert_allclose(t1[:, :2], t0[:, :2] * 0.54 / 0.5, atol=1e-6)


def test_calibrate_depth_offset_is_the_median_gap_per_class():
    z1 = np.array([0.50, 0.60, 0.70, 0.40, np.nan])
    t_gt = np.zeros((5, 3))
    t_gt[:, 2] = [0.53, 0.63, 0.80, 0.41, 1.0]
    labels = np.array([0, 0, 0, 1, 1])
    assert refine.calibrate_depth_offset(z1, t_gt) == pytest.approx(0.03)
    per_class = refine.calibrate_depth_offset(z1, t_gt, labels=labels, num_classes=3)
    np.testing.assert_allclose(per_class, [0.03, 0.01, 0.03], atol=1e-6)
    valid = np.array([False, False, True, True, True])  # gaps 0.10 and 0.01 (and a NaN) left
    assert refine.calibrate_depth_offset(z1, t_gt, valid=valid) == pytest.approx(0.055)
    with pytest.raises(ValueError, match=r"t_gt must be \[5, 3\]"):
        refine.calibrate_depth_offset(z1, t_gt[:4])
    # labels of another length broadcast (one label: every sample that class's), silently
    with pytest.raises(ValueError, match=r"labels must be \[5\], got \(1,\)"):
        refine.calibrate_depth_offset(z1, t_gt, labels=[1], num_classes=3)


def test_zero_height_and_non_finite_boxes_have_no_t1():
    """A box of no height, or with a NaN corner, has no depth patch: t1 invalid, t = t2."""
    depth = np.full((120, 160), 2.0, np.float32)
    boxes = np.array(
        [[50, 50, 90, 50], [np.nan, 10, 60, 50], [100, 100, 140, 150]], np.float32
    )  # zero height; a non-finite corner; a real box
    t1, valid = refine.translation_from_depth(boxes, depth, K, (480, 640), return_valid=True)
    np.testing.assert_array_equal(valid, [False, False, True])
    t2 = np.ones((3, 3), np.float32)
    fused = np.asarray(refine.fuse_translation(t1, t2, 0.5, valid))
    np.testing.assert_array_equal(fused[:2], t2[:2])


def test_depth_fusion_keeps_t2_where_t1_is_not_in_front_of_the_camera():
    """``fusion='depth'`` scales t2 along its ray to the fused depth; a t1 at z ≤ 0 (a negative
    depth offset beyond the depth) has none to give: t2 is kept."""
    t1 = np.array([[0.1, 0.0, 0.0], [0.1, 0.0, -0.2], [0.1, 0.0, 0.5]], np.float32)
    t2 = np.array([[0.0, 0.0, 1.0]] * 3, np.float32)
    t = np.asarray(refine.fuse_translation(t1, t2, 0.5, fusion="depth"))
    np.testing.assert_array_equal(t[:2], t2[:2])
    np.testing.assert_allclose(t[2], [0.15, 0.0, 0.75], rtol=1e-6)


def test_calibration_leaves_out_samples_with_a_non_finite_t2():
    """One NaN t2 among the validation detections would make w1 NaN: it is left out, and w1 is
    that of the other two samples (least squares 0.9, inverse error 0.75, by hand)."""
    gt = np.zeros((3, 3))
    t1 = np.array([[0.01, 0.0, 0.0], [0.0, -0.01, 0.0], [0.0, 0.0, 0.01]])
    t2 = np.array([[0.0, 0.0, 0.03], [-0.03, 0.0, 0.0], [np.nan, 0.0, 0.0]])
    assert refine.calibrate_weights(t1, t2, gt) == pytest.approx(0.9, abs=1e-9)
    w = refine.calibrate_weights(t1, t2, gt, method="inverse_error")
    assert w == pytest.approx(0.75, abs=1e-9)


def test_a_t1_behind_the_camera_or_nan_is_not_valid():
    """A depth offset that put t_z1 behind the camera (or a NaN one) left t1 valid: the
    translation fusion averaged a point behind the camera in, and predict's t1_valid said so;
    a traced NaN w1 made t NaN; a non-finite image size read a meaningless depth cell."""
    K = np.array([[100.0, 0.0, 31.5], [0.0, 100.0, 23.5], [0.0, 0.0, 1.0]], np.float32)
    depth = np.full((12, 16), 1.3, np.float32)
    box = np.array([[10.0, 8.0, 30.0, 20.0]], np.float32)
    t2 = np.array([[0.1, -0.05, 1.5]], np.float32)
    for offset in (-2.0, np.nan):
        for fusion in refine.FUSIONS:
            t, _, valid = refine.refine_translation(
                box, depth, K, (48, 64), t2, 0.5, depth_offset=offset, fusion=fusion
            )
            assert not bool(valid[0]), (offset, fusion)
            np.testing.assert_allclose(t, t2)
    t = jax.jit(lambda w: refine.fuse_translation(t2 * 0.9, t2, w))(jnp.float32(np.nan))
    np.testing.assert_allclose(t, t2)  # a traced NaN weight: t2 alone, not NaN
    for hw in ((0, 64), (np.nan, 64)):
        with pytest.raises(ValueError, match=r"image_hw must be two sizes > 0"):
            refine.centre_depth(box, depth, hw)


def test_calibration_drops_non_finite_ground_truth_and_refuses_foreign_labels():
    rng = np.random.default_rng(0)
    t_gt = rng.uniform(0.5, 1.5, (6, 3))
    t1, t2 = t_gt + 0.01, t_gt + 0.03
    t_gt[0] = np.nan
    assert np.isfinite(refine.calibrate_weights(t1, t2, t_gt))
    assert np.isfinite(refine.calibrate_depth_offset(t1[:, 2], t_gt))
    labels = np.array([0, 1, 2, 3, 7, 0])
    with pytest.raises(ValueError, match=r"labels must lie in \[0, 4\) \(num_classes\), got \[7\]"):
        refine.calibrate_weights(t1, t2, t_gt, labels=labels, num_classes=4)
    with pytest.raises(ValueError, match=r"labels must lie in \[0, 4\)"):
        refine.calibrate_depth_offset(t1[:, 2], t_gt, labels=labels, num_classes=4)
