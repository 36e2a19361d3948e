"""TransPose detector: output contract under jit, padding invariance, options, size, bad input."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from transpose_jax import geometry
from transpose_jax.models import detector
from transpose_jax.models.detector import ROI_LEVELS, TransPose
from transpose_jax.models.resnet import ResNet

TINY = dict(
    num_classes=3, num_queries=5, backbone_depth=18, backbone_width=8, d_model=32, num_heads=4,
    num_encoder_layers=1, num_decoder_layers=2, ffn_dim=64,
)  # fmt: skip
KEYS = ("logits", "boxes", "R", "t")


def count(tree) -> int:
    return int(sum(np.prod(x.shape) for x in jax.tree.leaves(tree)))


@pytest.fixture(scope="module")
def tiny():
    """Initialised tiny model, its jitted apply, and a padded batch: image 0 is 64x64 of 64x96."""
    model = TransPose(**TINY)
    variables = jax.jit(model.init)(jax.random.key(0, impl="rbg"), jnp.zeros((1, 64, 64, 3)))
    rng = np.random.default_rng(0)
    image = rng.normal(size=(2, 64, 96, 3)).astype(np.float32)
    mask = np.ones((2, 64, 96), bool)
    mask[0, :, 64:] = False
    apply = jax.jit(model.apply)
    return model, variables, apply, image, mask, apply(variables, image, mask)


def test_output_contract(tiny):
    *_, out = tiny
    assert sorted(out) == ["R", "aux", "boxes", "logits", "t"]
    shapes = dict(logits=(2, 5, 4), boxes=(2, 5, 4), R=(2, 5, 3, 3), t=(2, 5, 3))
    for k, shape in shapes.items():
        assert out[k].shape == shape and out[k].dtype == jnp.float32, k
        assert out["aux"][k].shape == (1, *shape), k  # L - 1 = 1 intermediate layer
    boxes = np.asarray(out["boxes"])
    assert np.all((boxes > 0) & (boxes < 1))
    R = np.asarray(out["R"], np.float64)
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape),
                               atol=1e-5)  # fmt: skip
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-5)


def test_padded_image_matches_image_alone(tiny):
    _, variables, apply, image, _, out = tiny
    alone = apply(variables, image[:1, :, :64], np.ones((1, 64, 64), bool))
    for k in KEYS:
        np.testing.assert_allclose(out[k][0], alone[k][0], rtol=1e-4, atol=1e-5, err_msg=k)
        np.testing.assert_allclose(out["aux"][k][:, 0], alone["aux"][k][:, 0], rtol=1e-4,
                                   atol=1e-5, err_msg=k)  # fmt: skip


def test_parameter_names_and_pose_head_init(tiny):
    _, variables, *_ = tiny
    params = variables["params"]
    assert sorted(params) == sorted([
        "backbone", "input_proj", "query_embed", "transformer", "class_embed", "bbox_embed",
        "rotation_embed", "translation_embed",
    ])  # fmt: skip
    assert params["query_embed"]["embedding"].shape == (5, 32)
    # DETR's nn.Embedding draws N(0, 1); flax's default, 1/√d (0.18 here), left the queries
    # almost alike and the decoder's output the same for each
    assert 0.8 < float(np.std(params["query_embed"]["embedding"])) < 1.2
    assert params["class_embed"]["kernel"].shape == (32, 4)
    np.testing.assert_array_equal(params["rotation_embed"]["layers_2"]["bias"], [1, 0, 0, 0, 1, 0])
    np.testing.assert_array_equal(params["translation_embed"]["layers_2"]["bias"], [0, 0, 1])
    assert "backbone" in variables["batch_stats"] and len(variables["batch_stats"]) == 1


def test_paper_configuration_parameter_count():
    model = TransPose()  # R101, d 256, 6 + 6 layers, FFN 2048, 21 classes, 21 queries
    shapes = jax.eval_shape(model.init, jax.random.key(0), jnp.zeros((1, 64, 64, 3)))
    params = shapes["params"]
    parts = {k: count(v) for k, v in params.items()}
    total = count(params)
    print(f"\nTransPose paper configuration: {total:,} trainable-shaped parameters")
    for k, v in sorted(parts.items(), key=lambda kv: -kv[1]):
        print(f"  {k:18s} {v:>12,}")
    print(f"  (frozen batch-norm tensors, batch_stats: {count(shapes['batch_stats']):,})")
    # DETR-R101 is about 60 M; the pose heads add two 3-layer MLPs.
    assert 60.0e6 < total < 61.5e6
    assert parts["rotation_embed"] == 2 * (256 * 256 + 256) + 256 * 6 + 6


@pytest.mark.parametrize(
    "options",
    [
        dict(rotation="quaternion"),
        dict(translation="centre_depth"),
        dict(pre_norm=True, dilation=True, dtype="bfloat16"),
        dict(rotation_input="roi", dtype="bfloat16"),
    ],
)
def test_options_keep_the_output_contract(options):
    model = TransPose(**{**TINY, **options})
    image = jnp.zeros((2, 64, 64, 3))
    kw = dict(K=jnp.broadcast_to(jnp.eye(3), (2, 3, 3))) if "translation" in options else {}
    variables = jax.eval_shape(lambda: model.init(jax.random.key(0), image, **kw))
    assert {x.dtype for x in jax.tree.leaves(variables)} == {np.dtype(np.float32)}
    out = jax.eval_shape(lambda v: model.apply(v, image, **kw), variables)
    assert out["R"].shape == (2, 5, 3, 3) and out["t"].shape == (2, 5, 3)
    assert {x.dtype for x in jax.tree.leaves(out)} == {np.dtype(np.float32)}
    if "rotation" in options:
        assert variables["params"]["rotation_embed"]["layers_2"]["bias"].shape == (4,)


def test_encoder_query_selection_contract_and_padding():
    """Queries from the encoder's proposals: token anchors, enc outputs, padding invariance."""
    model = TransPose(**{**TINY, "num_queries": 3, "query_selection": "encoder"})
    rng = np.random.default_rng(1)
    image = rng.normal(size=(2, 64, 96, 3)).astype(np.float32)
    mask = np.ones((2, 64, 96), bool)
    mask[0, :, 64:] = False  # image 0: 2x2 real tokens of the 2x3 map
    variables = jax.jit(model.init)(jax.random.key(0), jnp.zeros((1, 64, 64, 3)))
    assert {"enc_output", "enc_class_embed", "enc_bbox_embed", "query_pos_embed"} <= set(
        variables["params"]
    )
    assert "query_embed" not in variables["params"]
    apply = jax.jit(model.apply)
    out = apply(variables, image, mask)
    enc = out["enc"]
    assert enc["logits"].shape == (2, 6, 4) and enc["boxes"].shape == (2, 6, 4)
    np.testing.assert_array_equal(enc["query_valid"][0], [True, True, False, True, True, False])
    assert out["query_valid"].all()
    assert out["boxes"].shape == (2, 3, 4) and out["aux"]["logits"].shape == (1, 2, 3, 4)
    anchors = np.asarray(detector.token_anchors(jnp.asarray(mask[:, ::32, ::32])))
    np.testing.assert_allclose(anchors[0, 3], [0.25, 0.75, 1.0, 1.0])  # row 1, col 0 of 2x2
    np.testing.assert_allclose(anchors[1, 5], [5 / 6, 0.75, 2 / 3, 1.0])  # row 1, col 2 of 2x3
    alone = apply(variables, image[:1, :, :64], np.ones((1, 64, 64), bool))
    for k in KEYS:
        np.testing.assert_allclose(out[k][0], alone[k][0], rtol=1e-4, atol=1e-5, err_msg=k)
    np.testing.assert_allclose(enc["boxes"][0][enc["query_valid"][0]], alone["enc"]["boxes"][0],
                               rtol=1e-4, atol=1e-5)  # fmt: skip
    # 5 queries, 6 tokens: image 0 (4 real tokens) gets one query on a padded token, ruled out
    model5 = TransPose(**{**TINY, "query_selection": "encoder"})
    out5 = jax.jit(model5.apply)(jax.jit(model5.init)(jax.random.key(0), image, mask), image, mask)
    np.testing.assert_array_equal(out5["query_valid"].sum(1), [4, 5])
    ruled_out = jax.nn.softmax(out5["logits"][0][~out5["query_valid"][0]])
    np.testing.assert_allclose(ruled_out[:, -1], 1.0, atol=1e-6)
    with pytest.raises(ValueError, match="num_queries=5 exceeds the 4 feature tokens"):
        jax.eval_shape(
            TransPose(**{**TINY, "query_selection": "encoder"}).init, jax.random.key(0),
            jnp.zeros((1, 64, 64, 3)),
        )  # fmt: skip


def test_selection_takes_local_maxima_first():
    fmask = np.ones((1, 3, 4), bool)
    fmask[0, :, 3] = False  # last column padded
    score = np.array([[0.9, 0.8, 0.1, 0.99], [0.7, 0.2, 0.3, 0.99], [0.1, 0.1, 0.6, 0.99]])
    key = np.asarray(detector._peaks_first(jnp.asarray(score.reshape(1, 12)), fmask))[0]
    order = np.argsort(-key)
    # peaks 0.9 (0, 0) and 0.6 (2, 2) first; then 0.8, 0.7, ...; padded tokens last
    assert list(order[:4]) == [0, 10, 1, 4]
    assert set(order[-3:]) == {3, 7, 11} and np.all(key[[3, 7, 11]] == -1)


def test_centre_depth_backprojects_the_predicted_centre():
    raw = jnp.asarray(np.random.default_rng(3).normal(size=(2, 2, 4, 3)), jnp.float32)
    K = jnp.asarray([[[500.0, 0, 30], [0, 480, 20], [0, 0, 1]], [[300.0, 0, 50], [0, 310, 40],
                     [0, 0, 1]]])  # fmt: skip
    image = jnp.zeros((2, 64, 96, 3))
    mask = np.ones((2, 64, 96), bool)
    mask[1, 40:], mask[1, :, 80:] = False, False  # image 1 is 40x80 of 64x96
    t = detector._centre_depth(raw, image, jnp.asarray(mask), K)
    uv = geometry.project(t, K[None, :, None])
    size = np.array([[96, 64], [80, 40]], np.float32)[None, :, None]
    np.testing.assert_allclose(uv, jax.nn.sigmoid(raw[..., :2]) * size, rtol=1e-5, atol=1e-3)
    np.testing.assert_allclose(t[..., 2], np.exp(raw[..., 2]), rtol=1e-6)


def test_allocentric_rotation_is_turned_along_the_ray_through_its_box(tiny):
    _, variables, _, image, mask, camera = tiny
    K = jnp.asarray([[[80.0, 0, 30], [0, 90, 25], [0, 0, 1]], [[60.0, 0, 50], [0, 70, 40],
                     [0, 0, 1]]])  # fmt: skip
    allo = TransPose(**TINY, rotation_frame="allocentric")  # the same parameters
    out = jax.jit(allo.apply)(variables, image, mask, K=K)
    size = np.array([[64, 64], [96, 64]], np.float32)  # image 0 is 64 x 64 of 64 x 96
    for R_cam, R, boxes in (
        (camera["R"], out["R"], out["boxes"]),
        (camera["aux"]["R"], out["aux"]["R"], out["aux"]["boxes"]),
    ):
        # The box centre's ray: boxes and K share the pixel-centre convention.
        uv = np.asarray(boxes)[..., :2] * size[:, None]
        ray = np.asarray(geometry.backproject(uv, np.ones(uv.shape[:-1]), K[..., None, :, :]))
        expected = np.asarray(geometry.ray_rotation(ray)) @ np.asarray(R_cam)
        np.testing.assert_allclose(R, expected, atol=1e-5)
    for k in ("logits", "boxes", "t"):  # only the rotation changes
        np.testing.assert_allclose(out[k], camera[k], rtol=1e-5, atol=1e-6, err_msg=k)
        np.testing.assert_allclose(out["aux"][k], camera["aux"][k], rtol=1e-5, atol=1e-6)


def test_per_class_rotation_heads_select_the_predicted_class(tiny):
    """``rotation_per_class``: the shared head's last layer copied into every class's slot gives
    every class the shared rotation; turning one class's slot changes only that class's ``R``,
    and ``R`` is the rotation of the argmax over the object logits, in every decoder layer."""
    _, variables, _, image, mask, shared = tiny
    model = TransPose(**TINY, rotation_per_class=True)
    params = jax.tree.map(np.asarray, variables["params"])
    last = params["rotation_embed"]["layers_2"]
    kernel = np.tile(last["kernel"], (1, 3))  # slot c at columns 6c .. 6c + 5
    bias = np.tile(last["bias"], 3)
    kernel[:, 12:18] *= -1.0  # class 2's slot: another rotation
    bias[12:18] = (0.0, 1.0, 0.0, 1.0, 0.0, 0.0)
    params["rotation_embed"]["layers_2"] = dict(kernel=kernel, bias=bias)
    # Shift class 2's logit so that about half the queries (both layers) predict it.
    logits = np.concatenate(
        [np.asarray(shared["logits"])[None], np.asarray(shared["aux"]["logits"])]
    )
    margin = logits[..., :2].max(-1) - logits[..., 2]
    params["class_embed"]["bias"] = params["class_embed"]["bias"].copy()
    params["class_embed"]["bias"][2] += np.median(margin)
    # ... and "no object" win on about half: R is still read at the best object class.
    logits[..., 2] += np.median(margin)
    params["class_embed"]["bias"][3] += np.median(logits[..., :3].max(-1) - logits[..., 3])
    out = jax.jit(model.apply)({**variables, "params": params}, image, mask)
    picked_2, no_object = [], []
    for R, R_classes, R_shared, logits in (
        (out["R"], out["R_classes"], shared["R"], out["logits"]),
        (out["aux"]["R"], out["aux"]["R_classes"], shared["aux"]["R"], out["aux"]["logits"]),
    ):
        assert R_classes.shape == (*R_shared.shape[:-2], 3, 3, 3)
        for c in (0, 1):
            np.testing.assert_allclose(R_classes[..., c, :, :], R_shared, atol=1e-5)
        assert np.abs(np.asarray(R_classes[..., 2, :, :]) - np.asarray(R_shared)).max() > 0.1
        label = np.argmax(np.asarray(logits)[..., :3], axis=-1)
        picked_2.append(label == 2)
        no_object.append(np.argmax(np.asarray(logits), axis=-1) == 3)
        picked = np.take_along_axis(np.asarray(R_classes), label[..., None, None, None], -3)
        np.testing.assert_allclose(R, picked[..., 0, :, :], atol=0)
    for seen in (picked_2, no_object):  # both kinds of queries are there
        assert 0 < np.mean(np.concatenate([p.ravel() for p in seen])) < 1
    for k in ("boxes", "t"):
        np.testing.assert_allclose(out[k], shared[k], rtol=1e-5, atol=1e-6, err_msg=k)
    # Its own initialisation starts every class at the identity bias, as the shared head.
    own = jax.jit(model.init)(jax.random.key(0, impl="rbg"), jnp.zeros((1, 32, 32, 3)))
    own_last = own["params"]["rotation_embed"]["layers_2"]
    assert own_last["kernel"].shape == kernel.shape
    np.testing.assert_array_equal(own_last["bias"], np.tile(last["bias"], 3))


def test_train_mode_needs_a_dropout_rng():
    model = TransPose(**TINY)
    image = jnp.zeros((1, 64, 64, 3))
    variables = jax.eval_shape(model.init, jax.random.key(0), image)
    with pytest.raises(Exception, match="dropout"):
        jax.eval_shape(lambda v: model.apply(v, image, train=True), variables)
    out = jax.eval_shape(
        lambda v, r: model.apply(v, image, train=True, rngs={"dropout": r}),
        variables, jax.random.key(1),
    )  # fmt: skip
    assert out["logits"].shape == (1, 5, 4)


@pytest.mark.parametrize(
    "options,image_shape,kwargs,match",
    [
        ({}, (64, 64, 3), {}, r"\[B, H, W, 3\]"),
        ({}, (1, 64, 64, 4), {}, "got shape"),
        ({}, (1, 31, 64, 3), {}, "smaller than the backbone's output stride 32"),
        ({}, (1, 64, 64, 3), dict(mask=jnp.ones((1, 64, 32), bool)), "mask must be"),
        (dict(translation="centre_depth"), (1, 64, 64, 3), {}, "needs K"),
        (dict(rotation_frame="allocentric"), (1, 64, 64, 3), {}, "allocentric.*needs K"),
        (dict(rotation_frame="object"), (1, 64, 64, 3), {}, "rotation_frame='object'"),
        (dict(rotation="euler"), (1, 64, 64, 3), {}, "rotation='euler'"),
        (dict(num_heads=5), (1, 64, 64, 3), {}, "num_heads=5"),
        # out of range: flax's Dropout zeroed every sub-layer at 1.5 and scaled by 1/1.2 at
        # -0.2, silently; num_heads=0 raised ZeroDivisionError, num_encoder_layers=-1 built none
        (dict(dropout=1.5), (1, 64, 64, 3), {}, r"dropout=1.5: must be a probability in \[0, 1\)"),
        (dict(dropout=-0.2), (1, 64, 64, 3), {}, "dropout=-0.2"),
        (dict(num_heads=0), (1, 64, 64, 3), {}, "num_heads=0: must be an int >= 1"),
        (dict(num_queries=0), (1, 64, 64, 3), {}, "num_queries=0: must be an int >= 1"),
        (dict(num_encoder_layers=-1), (1, 64, 64, 3), {}, "num_encoder_layers=-1: .* >= 0"),
        (dict(num_decoder_layers=0), (1, 64, 64, 3), {}, "num_decoder_layers=0: .* >= 1"),
        (dict(ffn_dim=0), (1, 64, 64, 3), {}, "ffn_dim=0"),
        (dict(backbone_width=0), (1, 64, 64, 3), {}, "backbone_width=0"),
        (dict(num_queries=2.5), (1, 64, 64, 3), {}, "num_queries=2.5: must be an int"),
        (dict(rotation_input="crop"), (1, 64, 64, 3), {}, "rotation_input='crop'"),
        (dict(rotation_input="roi", roi_level="C4"), (1, 64, 64, 3), {}, "roi_level='C4'"),
        (dict(rotation_input="roi", roi_blocks=0), (1, 64, 64, 3), {}, "roi_blocks=0"),
        (dict(rotation_input="roi", roi_size=12, roi_blocks=3), (1, 64, 64, 3), {}, "roi_size=12"),
        (dict(roi_coords=True), (1, 64, 64, 3), {}, "set rotation_input='roi' too"),
        (dict(query_selection="anchors"), (1, 64, 64, 3), {}, "query_selection='anchors'"),
        (
            dict(query_selection="encoder", d_model=36, num_heads=4),
            (1, 64, 64, 3),
            {},
            "multiple of 8",
        ),
    ],
)
def test_bad_input_raises(options, image_shape, kwargs, match):
    model = TransPose(**{**TINY, **options})
    with pytest.raises(ValueError, match=match):
        jax.eval_shape(lambda: model.init(jax.random.key(0), jnp.zeros(image_shape), **kwargs))


@pytest.mark.parametrize(
    "level,head,shapes",
    [
        # backbone_width 8, basic blocks: C2 = width, C3 = 2 · width; one block: 8 -> 4 cells
        ("C3", {}, {"conv_0": (3, 3, 16, 16), "conv_1": (3, 3, 16, 16), "proj": (16 * 16, 32)}),
        ("C2", {}, {"conv_0": (3, 3, 8, 8), "conv_1": (3, 3, 8, 8), "proj": (8 * 16, 32)}),
        # C1, the stem's map (width channels) at stride 2, on a 16 x 16 grid: 16 -> 8 cells
        (
            "C1",
            dict(roi_size=16),
            {"conv_0": (3, 3, 8, 8), "conv_1": (3, 3, 8, 8), "proj": (8 * 64, 32)},
        ),
        (  # two blocks of width 12 then 24 on a 16 x 16 grid: 16 -> 8 -> 4 cells
            "C2",
            dict(roi_size=16, roi_width=12, roi_blocks=2),
            {
                "conv_0": (3, 3, 8, 12),
                "conv_1": (3, 3, 12, 12),
                "conv_2": (3, 3, 12, 24),
                "conv_3": (3, 3, 24, 24),
                "proj": (24 * 16, 32),
            },
        ),
    ],
)
def test_roi_head_layout_follows_its_level_and_size(level, head, shapes):
    """rotation_input="roi": the RoI head reads C3 (C2, C1) features of the box on an S x S grid,
    in blocks of two convolutions, then projects to d_model beside the query's features."""
    model = TransPose(**{**TINY, "rotation_input": "roi", "roi_level": level, **head})
    image = jax.ShapeDtypeStruct((2, 64, 64, 3), jnp.float32)
    params = jax.eval_shape(model.init, jax.random.key(0), image)["params"]
    assert {k: v["kernel"].shape for k, v in params["rotation_roi"].items()} == shapes
    assert params["rotation_embed"]["layers_0"]["kernel"].shape == (64, 32)


def test_roi_rotation_input_reads_the_box_features(monkeypatch):
    """The RoI head samples the boxes the decoder predicts, every layer's; the rotation depends on
    the RoI head's parameters and gets a gradient through them; the other outputs do not depend on
    them (one level: the layouts above share this code path)."""
    model = TransPose(**{**TINY, "rotation_input": "roi", "roi_level": "C2"})
    image = jnp.asarray(np.random.default_rng(2).normal(size=(2, 64, 64, 3)), jnp.float32)
    variables = jax.jit(model.init)(jax.random.key(0), image)
    roi = variables["params"]["rotation_roi"]
    apply = jax.jit(model.apply)
    out = apply(variables, image)
    changed = jax.tree.map(lambda x: x, variables)
    changed["params"]["rotation_roi"]["proj"]["bias"] = roi["proj"]["bias"] + 1.0
    other = apply(changed, image)
    assert np.abs(np.asarray(other["R"]) - np.asarray(out["R"])).max() > 1e-4
    for k in ("logits", "boxes", "t"):
        np.testing.assert_array_equal(other[k], out[k])

    def rotation_sum(roi_params):  # the gradient of the RoI head alone: a smaller compile
        params = {**variables["params"], "rotation_roi": roi_params}
        return model.apply({**variables, "params": params}, image)["R"][..., 0, 0].sum()

    grads = jax.jit(jax.grad(rotation_sum))(roi)
    assert float(jnp.abs(grads["conv_0"]["kernel"]).max()) > 0

    # What roi_align is given (not jitted: the boxes are arrays): the predicted boxes of the final
    # layer and of the auxiliary ones; a fixed or stale box would pass every check above.
    sampled, roi_align = [], detector.roi_align

    def recording(fmap, boxes, *rest):
        sampled.append(np.asarray(boxes))
        return roi_align(fmap, boxes, *rest)

    monkeypatch.setattr(detector, "roi_align", recording)
    eager = model.apply(variables, image)
    (boxes,) = sampled
    assert boxes.shape == (TINY["num_decoder_layers"], 2, TINY["num_queries"], 4)
    np.testing.assert_array_equal(boxes[-1], eager["boxes"])
    np.testing.assert_array_equal(boxes[:-1], eager["aux"]["boxes"])
    np.testing.assert_allclose(eager["boxes"], out["boxes"], rtol=1e-5, atol=1e-6)


def test_roi_coords_predicts_a_coordinate_map_the_rotation_reads():
    """roi_coords: a 1x1 convolution after the RoI head's first one gives 3 coordinates at each
    of the S x S samples (``coords`` of every decoder layer), and the next convolution reads
    them beside the features, so the rotation depends on them."""
    model = TransPose(**{**TINY, "rotation_input": "roi", "roi_level": "C2", "roi_coords": True})
    image = jnp.asarray(np.random.default_rng(3).normal(size=(2, 64, 64, 3)), jnp.float32)
    variables = jax.jit(model.init)(jax.random.key(0), image)
    roi = variables["params"]["rotation_roi"]
    assert roi["coords"]["kernel"].shape == (1, 1, 8, 3)
    assert roi["conv_1"]["kernel"].shape == (3, 3, 8 + 3, 8)  # features and coordinates
    apply = jax.jit(model.apply)
    out = apply(variables, image)
    assert out["coords"].shape == (2, 5, 8, 8, 3) and out["coords"].dtype == jnp.float32
    assert out["aux"]["coords"].shape == (TINY["num_decoder_layers"] - 1, 2, 5, 8, 8, 3)
    changed = jax.tree.map(lambda x: x, variables)
    changed["params"]["rotation_roi"]["coords"]["bias"] = roi["coords"]["bias"] + 1.0
    other = apply(changed, image)
    assert np.abs(np.asarray(other["coords"]) - np.asarray(out["coords"])).max() > 0.5
    assert np.abs(np.asarray(other["R"]) - np.asarray(out["R"])).max() > 1e-5
    np.testing.assert_array_equal(other["boxes"], out["boxes"])


ENC = {**TINY, "num_queries": 3, "query_selection": "encoder"}


def _shapes_as_random(model, image, seed):
    """Random params (std 0.3) and identity frozen BN for an eval_shape tree (no init compile)."""
    shapes = jax.eval_shape(model.init, jax.random.key(0), image)
    rng = np.random.default_rng(seed)

    def value(path, s):
        if path[0].key == "batch_stats":
            one = path[-1].key in ("var", "scale")
            return (np.ones if one else np.zeros)(s.shape, np.float32)
        return (0.3 * rng.normal(size=s.shape)).astype(np.float32)

    return jax.tree_util.tree_map_with_path(value, shapes)


def _expected_index(enc_logits, fmask, k):
    """The documented rule: the best real-class probability, local maxima first, top k."""
    score = jax.nn.softmax(enc_logits, axis=-1)[..., :-1].max(-1)
    return np.asarray(jax.lax.top_k(detector._peaks_first(score, fmask), k)[1])


class _Selection(TransPose):
    """TransPose's query selection on its own (the same parameter names)."""

    @nn.compact
    def __call__(self, memory, fmask):
        return self._select_queries(memory, fmask, jnp.float32)


def test_encoder_selection_ranks_real_classes_and_stops_the_reference_gradient():
    model = TransPose(**ENC)
    variables = _shapes_as_random(model, jnp.zeros((1, 64, 64, 3)), 0)
    rng = np.random.default_rng(1)
    # class 0 and "no object" carry the signal, so ranking by one or by the other differ
    head = variables["params"]["enc_class_embed"]
    head["kernel"] = np.zeros_like(head["kernel"])
    head["kernel"][:, [0, -1]] = 3 * rng.normal(size=(32, 2))
    memory = jnp.asarray(rng.normal(size=(2, 16, 32)), jnp.float32)
    fmask = np.ones((2, 4, 4), bool)
    fmask[0, :, 3], fmask[0, 3] = False, False

    def select(params):
        v = {**variables, "params": params}
        return _Selection(**ENC).apply(v, memory, fmask)

    _, _, ref, index, enc = jax.jit(select)(variables["params"])
    np.testing.assert_array_equal(index, _expected_index(enc["logits"], fmask, 3))
    np.testing.assert_array_equal(ref, np.take_along_axis(enc["boxes"], index[..., None], 1))
    grads = jax.jit(jax.grad(lambda p: select(p)[2].sum()))(variables["params"])
    assert all(float(jnp.abs(g).max()) == 0 for g in jax.tree.leaves(grads["enc_bbox_embed"]))


def test_encoder_boxes_refine_their_reference_in_logit_space():
    """With bbox_embed's last layer zero every layer's box is its query's reference box
    (sigmoid(0 + logit(ref)) = ref), the proposal of the token the rule picks."""
    model = TransPose(**ENC)
    image = jnp.asarray(np.random.default_rng(2).normal(size=(2, 64, 96, 3)), jnp.float32)
    variables = _shapes_as_random(model, image, 3)
    last = variables["params"]["bbox_embed"]["layers_2"]
    last["kernel"], last["bias"] = np.zeros_like(last["kernel"]), np.zeros_like(last["bias"])
    out = jax.jit(model.apply)(variables, image)
    index = _expected_index(out["enc"]["logits"], np.ones((2, 2, 3), bool), 3)
    ref = np.take_along_axis(np.asarray(out["enc"]["boxes"]), index[..., None], 1)
    # (a reference within 1e-4 of 0 or 1 is clipped there before its logit)
    np.testing.assert_allclose(out["boxes"], ref, atol=2e-4)
    np.testing.assert_allclose(out["aux"]["boxes"][0], ref, atol=2e-4)


def test_token_anchors_count_only_real_rows():
    fmask = np.ones((1, 3, 2), bool)
    fmask[0, 2] = False  # last row padded: 2 real rows
    anchors = np.asarray(detector.token_anchors(jnp.asarray(fmask)))[0]
    np.testing.assert_allclose(anchors[2], [0.25, 0.75, 1.0, 1.0])  # row 1, col 0


def test_roi_levels_are_the_backbone_strides():
    x = jax.ShapeDtypeStruct((1, 64, 64, 3), jnp.float32)
    net = ResNet(18, 8)
    feats = jax.eval_shape(net.apply, jax.eval_shape(net.init, jax.random.key(0), x), x)
    for level, stride in ROI_LEVELS.items():
        assert feats[level].shape[1:3] == (64 // stride, 64 // stride), level


def test_roi_rotation_of_a_padded_image_matches_the_image_alone():
    model = TransPose(**TINY, rotation_input="roi", roi_level="C2")
    rng = np.random.default_rng(4)
    image = rng.normal(size=(2, 64, 96, 3)).astype(np.float32)
    mask = np.ones((2, 64, 96), bool)
    mask[0, :, 64:] = False
    variables = _shapes_as_random(model, image[:1, :, :64], 5)
    apply = jax.jit(model.apply)
    out = apply(variables, image, mask)
    alone = apply(variables, image[:1, :, :64], np.ones((1, 64, 64), bool))
    np.testing.assert_allclose(out["boxes"][0], alone["boxes"][0], rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(out["R"][0], alone["R"][0], rtol=1e-4, atol=1e-5)


def test_rotation_head_starts_at_identity_and_trains_the_decoder():
    """A zero last-layer kernel leaves the bias (1, 0, 0, 0, 1, 0), which must read as R = I;
    the rotation's gradient reaches the decoder's queries (the paper trains end to end)."""
    model = TransPose(**TINY)
    image = jnp.asarray(np.random.default_rng(6).normal(size=(1, 64, 64, 3)), jnp.float32)
    variables = _shapes_as_random(model, image, 7)
    rot = variables["params"]["rotation_embed"]["layers_2"]
    rot["kernel"], rot["bias"] = (
        np.zeros_like(rot["kernel"]),
        np.array([1, 0, 0, 0, 1, 0], np.float32),
    )

    def rotation(query):
        params = {**variables["params"], "query_embed": {"embedding": query}}
        return model.apply({**variables, "params": params}, image)["R"]

    query = variables["params"]["query_embed"]["embedding"]
    np.testing.assert_allclose(jax.jit(rotation)(query), np.broadcast_to(np.eye(3), (1, 5, 3, 3)),
                               atol=1e-6)  # fmt: skip
    rot["kernel"] = (0.3 * np.random.default_rng(8).normal(size=rot["kernel"].shape)).astype(
        np.float32
    )
    grad = jax.jit(jax.grad(lambda q: rotation(q)[..., 0, 1].sum()))(query)
    assert float(jnp.abs(grad).max()) > 0
