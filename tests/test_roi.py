"""RoIAlign sampling of the rotation head's box features: exact on linear maps, cell centres, zeros
outside the map, boxes in normalised image coordinates."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from transpose_jax.models.roi import bilinear, roi_align


def test_bilinear_is_exact_on_a_linear_map_and_zero_outside():
    h, w = 5, 7
    i, j = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    features = np.stack([2.0 * i + 3.0 * j + 1.0, -i + 0.5 * j], -1).astype(np.float32)
    rng = np.random.default_rng(0)
    ys, xs = rng.uniform(0, h - 1, 50), rng.uniform(0, w - 1, 50)
    out = np.asarray(bilinear(jnp.asarray(features), jnp.asarray(ys), jnp.asarray(xs)))
    np.testing.assert_allclose(out[:, 0], 2 * ys + 3 * xs + 1, rtol=1e-5)
    np.testing.assert_allclose(out[:, 1], -ys + 0.5 * xs, atol=1e-5)
    # Half a cell past the last row: half the last row's value; far outside: zero.
    edge = bilinear(jnp.asarray(features), jnp.array([h - 0.5, -3.0]), jnp.array([2.0, 2.0]))
    np.testing.assert_allclose(edge[0], 0.5 * features[h - 1, 2], rtol=1e-6)
    np.testing.assert_array_equal(edge[1], [0.0, 0.0])


def test_whole_image_box_returns_the_cells_and_sub_boxes_follow_the_image():
    """A box over the whole unpadded image sampled at the feature grid's size gives back every
    cell; in a padded batch the box is relative to each image's own size."""
    rng = np.random.default_rng(1)
    features = rng.normal(size=(2, 4, 6, 3)).astype(np.float32)  # stride 8: 32 x 48 images
    # The whole image in pixel-centre coordinates: centre ((48 − 1)/2, (32 − 1)/2), 48 x 32 px.
    whole = np.array([23.5 / 48, 15.5 / 32, 1.0, 1.0], np.float32)
    boxes = np.tile(whole, (2, 1, 1))  # [B, Q=1, 4]
    size = np.array([[48.0, 32.0], [48.0, 32.0]], np.float32)
    out = np.asarray(roi_align(jnp.asarray(features), jnp.asarray(boxes), size, 8, 4))
    assert out.shape == (2, 1, 4, 4, 3)
    # 4 x 4 samples of a 4 x 6 map: rows exactly the cells, columns at cells 0.25, 1.75, 3.25, 4.75
    cols = np.array([0.25, 1.75, 3.25, 4.75])
    lo = np.floor(cols).astype(int)
    expected = (
        features[:, :, lo] * (1 - (cols - lo))[None, None, :, None]
        + features[:, :, lo + 1] * (cols - lo)[None, None, :, None]
    )
    np.testing.assert_allclose(out[:, 0], expected, rtol=1e-5, atol=1e-6)
    # Image 1 has 24 of its 48 columns real: the same normalised box covers its left half only.
    size[1] = [24.0, 32.0]
    box = np.array([[whole], [[11.5 / 24, 15.5 / 32, 1.0, 1.0]]], np.float32)
    layers = np.stack([box, box])  # a leading decoder-layer axis
    out = np.asarray(roi_align(jnp.asarray(features), jnp.asarray(layers), size, 8, 3))
    assert out.shape == (2, 2, 1, 3, 3, 3)
    np.testing.assert_allclose(out[0], out[1])
    # 3 samples over 24 px = 3 cells: exactly the centres of columns 0, 1, 2; rows at pixels
    # 15.5 + 32 · ((i + ½)/3 − ½), cell (y + ½)/8 − ½
    rows = (15.5 + 32 * ((np.arange(3) + 0.5) / 3 - 0.5) + 0.5) / 8 - 0.5
    r0 = np.floor(rows).astype(int)
    wr = (rows - r0)[:, None, None]
    left = features[1][:, :3]
    expected = left[r0] * (1 - wr) + left[np.minimum(r0 + 1, 3)] * wr
    np.testing.assert_allclose(out[0, 1, 0], expected, rtol=1e-5, atol=1e-6)
