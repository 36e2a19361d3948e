"""bin/evaluate's figures (``transpose_jax/eval_plots.py``): what they draw, for many classes and
for frames without ground-truth depth."""

from __future__ import annotations

import numpy as np

from transpose_jax import eval_plots


def _rx(degrees: float) -> np.ndarray:
    a = np.deg2rad(degrees)
    return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])


def test_quaternion_traces_take_the_sign_nearest_the_ground_truth():
    """Rx(179°) and Rx(181°), 2° apart, plotted at qx = +1 and −1: each was made w ≥ 0 alone."""
    q_gt, q_pr = eval_plots.aligned_quaternions(_rx(179)[None], _rx(181)[None])
    assert q_gt[0, 1] > 0.99 and q_pr[0, 1] > 0.99
    np.testing.assert_allclose(q_gt, q_pr, atol=0.02)
    # an unambiguous pair keeps its own signs
    q_gt, q_pr = eval_plots.aligned_quaternions(_rx(10)[None], _rx(20)[None])
    assert q_gt[0, 0] > 0.9 and q_pr[0, 0] > 0.9


def test_every_class_gets_its_own_colour():
    for n in (5, 10, 15, 21):
        colours = eval_plots.class_colours(n)
        assert colours.shape == (n, 4) and len({tuple(c) for c in colours.round(4)}) == n, n


def test_depth_rows_draw_frames_without_ground_truth_depth(tmp_path):
    rng = np.random.default_rng(0)
    image = rng.normal(size=(16, 20, 3)).astype(np.float32)
    sparse = np.where(rng.random((16, 20)) < 0.2, rng.uniform(1, 40, (16, 20)), 0.0)
    samples = [
        dict(image=image, gt_depth=sparse, pred_depth=np.full((16, 20), 10.0)),
        dict(image=image, gt_depth=np.zeros((16, 20)), pred_depth=np.full((16, 20), 3.0)),
    ]
    path = eval_plots.depth_rows(tmp_path / "depth.png", samples)
    assert path.is_file() and path.stat().st_size > 1000
