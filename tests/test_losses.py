"""Tests for transpose_jax.losses: hand-computed values, ShapeMatch, gradients, composition."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from transpose_jax import losses, matching
from transpose_jax.models.roi import roi_grid, unpadded_size

B, Q, M, C, P, L = 2, 4, 3, 3, 16, 3  # batch, queries, max targets, classes, points, layers


def rotations(rng, *n):
    q, _ = np.linalg.qr(rng.normal(size=(*n, 3, 3)))
    return (q * np.sign(np.linalg.det(q))[..., None, None]).astype(np.float32)


def rot_z(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], np.float32)


def random_boxes(rng, *n):
    return np.concatenate(
        [rng.uniform(0.3, 0.7, (*n, 2)), rng.uniform(0.1, 0.4, (*n, 2))], -1
    ).astype(np.float32)


def layer(rng, *lead):
    return dict(
        logits=rng.normal(size=(*lead, B, Q, C + 1)).astype(np.float32),
        boxes=random_boxes(rng, *lead, B, Q),
        R=rotations(rng, *lead, B, Q),
        t=rng.normal(size=(*lead, B, Q, 3)).astype(np.float32),
    )


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(0)
    outputs = layer(rng)
    outputs["aux"] = layer(rng, L - 1)
    targets = dict(
        labels=np.array([[0, 1, 2], [2, 0, 0]], np.int32),
        boxes=random_boxes(rng, B, M),
        R=rotations(rng, B, M),
        t=rng.normal(size=(B, M, 3)).astype(np.float32),
        valid=np.array([[True, True, True], [True, True, False]]),
    )
    models = dict(
        points=(rng.normal(size=(C, P, 3)) * 0.05).astype(np.float32),
        symmetric=np.array([False, True, False]),
        diameter=np.full(C, 0.1, np.float32),
    )
    return outputs, targets, models


# ----------------------------------------------------------------------------- numpy references


def np_giou(a, b):
    """GIoU of matching pairs of cxcywh boxes, from the definition."""
    a = np.concatenate([a[..., :2] - a[..., 2:] / 2, a[..., :2] + a[..., 2:] / 2], -1)
    b = np.concatenate([b[..., :2] - b[..., 2:] / 2, b[..., :2] + b[..., 2:] / 2], -1)
    area = lambda x: (x[..., 2] - x[..., 0]) * (x[..., 3] - x[..., 1])  # noqa: E731
    wh = np.clip(np.minimum(a[..., 2:], b[..., 2:]) - np.maximum(a[..., :2], b[..., :2]), 0, None)
    inter = wh[..., 0] * wh[..., 1]
    union = area(a) + area(b) - inter
    hull = np.prod(np.maximum(a[..., 2:], b[..., 2:]) - np.minimum(a[..., :2], b[..., :2]), -1)
    return inter / union - (hull - union) / hull


def np_shape_match(R_gt, R_pred, points, symmetric):
    pred, gt = points @ R_pred.T, points @ R_gt.T
    if symmetric:
        return np.linalg.norm(pred[:, None] - gt[None], axis=-1).min(1).mean()
    return np.linalg.norm(pred - gt, axis=-1).mean()


def np_hungarian_loss(out, tgt, models, idx, eos_coef=0.1, s_giou=2.0, s_l1=5.0):
    """Every term of one layer by hand, looping over targets."""
    classes = np.full((B, Q), C)
    giou, l1, rot, trans = [], [], [], []
    for b in range(B):
        for m in range(M):
            q = idx[b, m]
            if not tgt["valid"][b, m] or q < 0:
                continue
            classes[b, q] = tgt["labels"][b, m]
            giou.append(1 - np_giou(out["boxes"][b, q], tgt["boxes"][b, m]))
            l1.append(np.abs(out["boxes"][b, q] - tgt["boxes"][b, m]).sum())
            lab = tgt["labels"][b, m]
            rot.append(
                np_shape_match(
                    tgt["R"][b, m], out["R"][b, q], models["points"][lab], models["symmetric"][lab]
                )
            )
            trans.append(np.linalg.norm(out["t"][b, q] - tgt["t"][b, m]))
    logits = out["logits"].astype(np.float64)
    logp = logits - np.log(np.exp(logits).sum(-1, keepdims=True))
    ce = -np.take_along_axis(logp, classes[..., None], -1)[..., 0]
    w = np.where(classes == C, eos_coef, 1.0)
    n = max(tgt["valid"].sum(), 1)
    terms = dict(giou=sum(giou) / n, l1=sum(l1) / n, rot=sum(rot) / n, trans=sum(trans) / n)
    terms["class"] = (ce * w).sum() / w.sum()
    terms["patch"] = s_giou * terms["giou"] + s_l1 * terms["l1"]
    terms["pose"] = terms["rot"] + terms["trans"]
    return terms


# ----------------------------------------------------------------------------- values


def test_hungarian_loss_equals_numpy(data):
    outputs, targets, models = data
    final = {k: v for k, v in outputs.items() if k != "aux"}
    # Target (1, 1) is real but unmatched (-1): it counts in the normaliser and adds nothing.
    idx = np.array([[2, 0, 3], [1, -1, -1]], np.int32)
    weights = {"class": 1.0, "patch": 1.0, "pose": 0.05}
    fn = jax.jit(lambda o, t, m, i: losses.hungarian_loss(o, t, i, weights=weights, models=m))
    total, logs = fn(final, targets, models, idx)
    expected = np_hungarian_loss(final, targets, models, idx)
    for name, value in expected.items():
        np.testing.assert_allclose(logs[name], value, rtol=2e-5, err_msg=name)
    for name, w in weights.items():
        np.testing.assert_allclose(logs[f"{name}_weighted"], w * expected[name], rtol=2e-5)
    np.testing.assert_allclose(
        total, expected["class"] + expected["patch"] + 0.05 * expected["pose"], rtol=2e-5
    )


def test_options_change_the_terms_as_documented(data):
    outputs, targets, models = data
    final = {k: v for k, v in outputs.items() if k != "aux"}
    idx = np.array([[0, 1, 2], [3, 2, -1]], np.int32)
    options = dict(weights={"class": 1.0, "patch": 1.0}, eos_coef=0.5, sigma_giou=1.0, sigma_l1=3.0)
    _, logs = jax.jit(lambda o, t, i: losses.hungarian_loss(o, t, i, **options))(
        final, targets, idx
    )
    expected = np_hungarian_loss(final, targets, models, idx, eos_coef=0.5, s_giou=1.0, s_l1=3.0)
    for name in ("class", "patch", "giou", "l1"):
        np.testing.assert_allclose(logs[name], expected[name], rtol=2e-5, err_msg=name)
    assert "pose" not in logs  # only the terms named in the weights run
    # rot_weight scales L_R inside the pose term; rot and trans stay logged unweighted.
    options = dict(weights={"pose": 1.0}, rot_weight=20.0)
    _, logs = jax.jit(lambda o, t, m, i: losses.hungarian_loss(o, t, i, models=m, **options))(
        final, targets, models, idx
    )
    for name in ("rot", "trans"):
        np.testing.assert_allclose(logs[name], expected[name], rtol=2e-5, err_msg=name)
    np.testing.assert_allclose(logs["pose"], 20.0 * expected["rot"] + expected["trans"], rtol=2e-5)


def test_rotation_matrix_term_skips_symmetric_classes(data):
    outputs, targets, models = data
    final = {k: v for k, v in outputs.items() if k != "aux"}
    # Target (0, 1) is of the symmetric class 1, target (1, 1) is real but unmatched.
    idx = np.array([[2, 0, 3], [1, -1, -1]], np.int32)
    _, logs = jax.jit(
        lambda o, t, m, i: losses.hungarian_loss(o, t, i, weights={"rot_matrix": 0.5}, models=m)
    )(final, targets, models, idx)
    by_hand = []
    for b, m in ((0, 0), (0, 2), (1, 0)):  # matched targets of the non-symmetric classes 0 and 2
        diff = final["R"][b, idx[b, m]] - targets["R"][b, m]
        by_hand.append((diff**2).sum())
    n = targets["valid"].sum()  # every real target normalises, as the other terms do
    np.testing.assert_allclose(logs["rot_matrix"], sum(by_hand) / n, rtol=2e-5)
    np.testing.assert_allclose(logs["rot_matrix_weighted"], 0.5 * sum(by_hand) / n, rtol=2e-5)
    # 4·(1 − cos θ): a quarter turn costs 4, a half turn 8.
    quarter = losses.rotation_matrix_loss(np.eye(3, dtype=np.float32), rot_z(np.pi / 2))
    half = losses.rotation_matrix_loss(np.eye(3, dtype=np.float32), rot_z(np.pi))
    np.testing.assert_allclose([quarter, half], [4.0, 8.0], rtol=1e-6)
    with pytest.raises(ValueError, match="rot_matrix term needs models"):
        losses.hungarian_loss(final, targets, idx, weights={"rot_matrix": 1.0})


def test_per_class_rotations_are_read_at_the_target_class(data):
    """With ``R_classes`` (``TransPose(rotation_per_class=True)``) both rotation terms score the
    matched query's rotation of the target's class, not ``R`` (the predicted class's)."""
    outputs, targets, models = data
    final = {k: v for k, v in outputs.items() if k != "aux"}
    idx = np.array([[2, 0, 3], [1, 3, -1]], np.int32)
    per_class = rotations(np.random.default_rng(1), B, Q, C)
    for b, m in ((0, 0), (0, 1), (0, 2), (1, 0), (1, 1)):
        per_class[b, idx[b, m], targets["labels"][b, m]] = targets["R"][b, m]
    with_classes = {**final, "R_classes": per_class}
    weights = {"class": 1.0, "patch": 1.0, "pose": 1.0, "rot_matrix": 1.0}
    score = jax.jit(
        lambda o, i: losses.hungarian_loss(o, targets, i, weights=weights, models=models)[1]
    )
    exact, shared = score(with_classes, idx), score(final, idx)
    np.testing.assert_allclose([exact["rot"], exact["rot_matrix"]], 0.0, atol=1e-5)
    assert shared["rot"] > 0.01 and shared["rot_matrix"] > 0.1  # R itself is far off
    for k in ("class", "patch", "trans"):  # nothing else reads R_classes
        np.testing.assert_allclose(exact[k], shared[k], rtol=1e-6, err_msg=k)
    # Another class's rotation at the matched query is what an ignored label would score.
    wrong = per_class.copy()
    wrong[0, 2, 0] = rotations(np.random.default_rng(2), 1)[0]
    assert score({**final, "R_classes": wrong}, idx)["rot"] > 1e-3


def test_detection_loss_reads_every_layers_per_class_rotations(data):
    """Through ``detection_loss`` (final and aux layers, their own matchings): with ``R_classes``
    giving class c the rotation ``rot_c`` at every query, each layer's ShapeMatch is that of the
    targets' class rotations, whichever query each target got (Q ≥ M: every real one is matched)."""
    outputs, targets, models = data
    fixed = rotations(np.random.default_rng(4), C)  # class c's rotation at every query

    def per_class(layer, *lead):
        return {**layer, "R_classes": np.broadcast_to(fixed, (*lead, B, Q, C, 3, 3)).copy()}

    with_classes = per_class({k: v for k, v in outputs.items() if k != "aux"})
    with_classes["aux"] = per_class(outputs["aux"], L - 1)
    _, logs = jax.jit(lambda o: _loss_fn()(o, targets, models))(with_classes)
    expected = []
    for b, m in zip(*np.nonzero(targets["valid"]), strict=True):
        lab = targets["labels"][b, m]
        R_gt, pts, sym = targets["R"][b, m], models["points"][lab], models["symmetric"][lab]
        expected.append(np_shape_match(R_gt, fixed[lab], pts, sym))
    want = sum(expected) / targets["valid"].sum()
    for name in ("rot", *(f"rot_aux_{i}" for i in range(L - 1))):
        np.testing.assert_allclose(logs[name], want, rtol=1e-4, err_msg=name)


def test_no_real_targets_normalises_by_one(data):
    outputs, targets, _ = data
    final = {k: v for k, v in outputs.items() if k != "aux"}
    empty = dict(targets, valid=np.zeros((B, M), bool))
    idx = np.full((B, M), -1, np.int32)
    _, logs = jax.jit(
        lambda o, t, i: losses.hungarian_loss(o, t, i, weights={"class": 1.0, "patch": 1.0})
    )(final, empty, idx)
    assert float(logs["patch"]) == 0.0
    ce = -jax.nn.log_softmax(final["logits"])[..., C]
    np.testing.assert_allclose(logs["class"], ce.mean(), rtol=1e-5)  # all no-object: plain mean


def test_nan_in_padding_reaches_neither_the_loss_nor_its_gradient(data):
    """A padded target (valid False) holding NaN boxes, R and t: the loss and its gradient with
    respect to every output are those of the finitely padded targets."""
    outputs, targets, models = data
    final = {k: v for k, v in outputs.items() if k != "aux"}
    idx = np.array([[2, 0, 3], [1, -1, -1]], np.int32)
    nan = {k: np.array(targets[k]) for k in ("boxes", "R", "t")}
    for x in nan.values():
        x[1, 2] = np.nan  # target (1, 2) is the padding
    weights = {"class": 1.0, "patch": 1.0, "pose": 0.05, "rot_matrix": 0.01}

    def total(o, t):
        return losses.hungarian_loss(o, t, idx, weights=weights, models=models)[0]

    grad = jax.jit(jax.value_and_grad(total))
    value, g = grad(final, targets)
    value_nan, g_nan = grad(final, {**targets, **nan})
    np.testing.assert_allclose(value_nan, value, rtol=1e-6)
    for k in final:
        assert np.isfinite(g_nan[k]).all(), k
        np.testing.assert_allclose(g_nan[k], g[k], rtol=1e-5, atol=1e-8, err_msg=k)


def test_patch_loss_finite_for_zero_area_and_identical_boxes():
    pred = np.array([[0.5, 0.5, 0.0, 0.2], [0.5, 0.5, 0.0, 0.0], [0.3, 0.4, 0.2, 0.1]], np.float32)
    gt = np.array([[0.5, 0.5, 0.0, 0.2], [0.2, 0.2, 0.0, 0.0], [0.3, 0.4, 0.2, 0.1]], np.float32)
    giou, l1 = map(np.asarray, jax.jit(losses.patch_loss)(pred, gt))
    assert np.isfinite(giou).all() and np.isfinite(l1).all()
    np.testing.assert_allclose(giou[2], 0.0, atol=1e-6)  # identical boxes
    np.testing.assert_allclose(l1[[0, 2]], 0.0, atol=1e-7)
    grad = jax.grad(
        lambda p: jnp.sum(2 * losses.patch_loss(p, gt)[0] + losses.patch_loss(p, gt)[1])
    )
    assert np.isfinite(grad(pred)).all()


# ----------------------------------------------------------------------------- ShapeMatch


@pytest.fixture(scope="module")
def revolution_points():
    """Points of a body of revolution about z, sampled every 45° on rings."""
    angles = np.arange(8) * np.pi / 4
    rings = [(0.03, -0.02), (0.05, 0.0), (0.02, 0.04)]
    return np.array(
        [[r * np.cos(a), r * np.sin(a), z] for r, z in rings for a in angles], np.float32
    )


def test_shape_match_of_a_turned_symmetric_object(revolution_points):
    R_gt = rotations(np.random.default_rng(1), 1)[0]
    R_pred = R_gt @ rot_z(3 * np.pi / 4)  # turned about the symmetry axis onto its own samples
    sym = float(losses.shape_match(R_gt, R_pred, revolution_points, True))
    plain = float(losses.shape_match(R_gt, R_pred, revolution_points, False))
    assert sym < 1e-6
    assert plain > 0.02
    np.testing.assert_allclose(plain, np_shape_match(R_gt, R_pred, revolution_points, False), 1e-5)


def test_shape_match_equals_numpy_and_batches(data):
    _, _, models = data
    rng = np.random.default_rng(2)
    R_gt, R_pred = rotations(rng, 2, 3), rotations(rng, 2, 3)
    points = np.stack([models["points"]] * 2)[:, :3]  # [2, 3, P, 3]
    symmetric = np.array([[True, False, True], [False, True, False]])
    got = np.asarray(jax.jit(losses.shape_match)(R_gt, R_pred, points, symmetric))
    assert got.shape == (2, 3)
    for i in range(2):
        for j in range(3):
            ref = np_shape_match(R_gt[i, j], R_pred[i, j], points[i, j], symmetric[i, j])
            np.testing.assert_allclose(got[i, j], ref, rtol=1e-5)
    plain = np.asarray(losses.shape_match(R_gt, R_pred, points, False))
    assert np.all(got <= plain + 1e-7)  # the nearest point is never farther than the same point


def test_gradients_finite_at_coincident_points(revolution_points):
    R = rotations(np.random.default_rng(3), 1)[0]
    duplicated = np.concatenate([revolution_points, revolution_points[:4]])  # argmin ties too
    grad = jax.jit(jax.grad(losses.shape_match, argnums=1))
    for symmetric in (False, True):
        for R_pred in (R, R @ rot_z(np.pi / 2)):
            g = grad(R, R_pred, duplicated, symmetric)
            assert np.isfinite(g).all(), (symmetric, R_pred)
    g = jax.grad(lambda t: losses.translation_loss(t, t))(np.ones(3, np.float32))
    assert np.isfinite(g).all()
    g = jax.grad(lambda t: losses.translation_loss(np.ones(3, np.float32), t))(
        np.ones(3, np.float32)
    )
    np.testing.assert_array_equal(g, 0.0)


# ----------------------------------------------------------------------------- composition


def _loss_fn(backend="scipy", **kw):
    matcher = dict(matching.DEFAULT_MATCHER, backend=backend)
    cfg = losses.default_loss_config()

    def fn(outputs, targets, models):
        return losses.detection_loss(outputs, targets, models, matcher=matcher, loss=cfg, **kw)

    return fn


# One compiled default detection loss per backend, shared by the tests (compiles dominate).
DETECTION_LOSS = {backend: jax.jit(_loss_fn(backend)) for backend in matching.BACKENDS}


def test_detection_loss_gradients_finite_when_predictions_are_exact(data):
    _, targets, models = data
    rng = np.random.default_rng(4)
    exact = layer(rng)
    # Queries 0..M-1 predict the targets exactly (coincident points, identical boxes, t = t̂).
    for key in ("boxes", "R", "t"):
        exact[key][:, :M] = targets[key]
    exact["aux"] = jax.tree.map(lambda x: np.stack([x] * (L - 1)), exact)
    grads = jax.jit(jax.grad(lambda o: _loss_fn()(o, targets, models)[0]))(exact)
    for path, g in jax.tree_util.tree_leaves_with_path(grads):
        assert np.isfinite(g).all(), jax.tree_util.keystr(path)


def test_aux_layers_have_their_own_matching_and_names(data):
    outputs, targets, models = data
    rng = np.random.default_rng(5)
    final = {k: v for k, v in outputs.items() if k != "aux"}
    perm = rng.permutation(Q)
    # aux 0 = the final layer with its queries shuffled: only its own matching gives the same loss.
    aux = {k: np.stack([v[:, perm], outputs["aux"][k][1]]) for k, v in final.items()}
    total, logs = DETECTION_LOSS["scipy"](dict(final, aux=aux), targets, models)
    names = ["class", "patch", "giou", "l1", "pose", "rot", "trans"]
    names += [f"{n}_weighted" for n in ("class", "patch", "pose")]
    assert sorted(logs) == sorted(n + s for n in names for s in ("", "_aux_0", "_aux_1"))
    for n in names:
        np.testing.assert_allclose(logs[f"{n}_aux_0"], logs[n], rtol=1e-5, err_msg=n)
    weighted = [v for k, v in logs.items() if "_weighted" in k]
    np.testing.assert_allclose(total, sum(weighted), rtol=1e-5)

    no_aux = losses.default_loss_config() | {"aux": False}
    matcher = dict(matching.DEFAULT_MATCHER)
    _, logs_final = jax.eval_shape(
        lambda o: losses.detection_loss(o, targets, models, matcher=matcher, loss=no_aux), outputs
    )
    assert sorted(logs_final) == sorted(names)


def test_encoder_proposals_have_their_own_matching_and_skip_padded_tokens(data):
    outputs, targets, models = data
    final = {k: v for k, v in outputs.items() if k != "aux"}
    # Proposals: the final layer's queries, then two padded tokens holding the exact targets
    # (and ruled out), so the proposals' patch term equals the final layer's.
    logits = np.concatenate([final["logits"], np.zeros((B, 2, C + 1), np.float32)], 1)
    boxes = np.concatenate([final["boxes"], targets["boxes"][:, :2]], 1)
    valid = np.arange(Q + 2) < Q
    enc = dict(logits=logits, boxes=boxes, query_valid=np.broadcast_to(valid, (B, Q + 2)))
    total, logs = DETECTION_LOSS["scipy"](dict(outputs, enc=enc), targets, models)
    base_total, base_logs = DETECTION_LOSS["scipy"](outputs, targets, models)
    assert sorted(set(logs) - set(base_logs)) == sorted(
        f"{n}_enc" for n in ("class", "patch", "giou", "l1", "class_weighted", "patch_weighted")
    )
    for n in ("patch", "giou", "l1"):
        np.testing.assert_allclose(logs[f"{n}_enc"], logs[n], rtol=1e-5, err_msg=n)
    np.testing.assert_allclose(
        total, base_total + logs["class_weighted_enc"] + logs["patch_weighted_enc"], rtol=1e-5
    )
    # the padded tokens weigh nothing in the class term either: as if they were not there
    real = {k: v[:, :Q] for k, v in enc.items()}
    _, real_logs = DETECTION_LOSS["scipy"](dict(outputs, enc=real), targets, models)
    np.testing.assert_allclose(logs["class_enc"], real_logs["class_enc"], rtol=1e-5)
    enc["query_valid"] = np.ones((B, Q + 2), bool)  # now the exact boxes are matched
    _, logs = DETECTION_LOSS["scipy"](dict(outputs, enc=enc), targets, models)
    assert logs["l1_enc"] < 0.5 * base_logs["l1"]


@pytest.mark.parametrize("backend", matching.BACKENDS)
def test_ruled_out_queries_are_as_if_absent(data, backend):
    """Decoder queries with query_valid False (on padded tokens): same loss as without them."""
    outputs, targets, models = data
    ruled = dict(outputs, query_valid=np.arange(Q)[None].repeat(B, 0) > 0)  # query 0 ruled out
    ruled["boxes"] = outputs["boxes"].copy()
    ruled["boxes"][:, 0] = targets["boxes"][:, 0]  # ... although it fits a target exactly
    absent = {k: v[:, 1:] for k, v in outputs.items() if k != "aux"}
    absent["aux"] = {k: v[:, :, 1:] for k, v in outputs["aux"].items()}
    total, logs = DETECTION_LOSS[backend](ruled, targets, models)
    want_total, want = DETECTION_LOSS[backend](absent, targets, models)
    np.testing.assert_allclose(total, want_total, rtol=1e-5)
    for k in want:
        np.testing.assert_allclose(logs[k], want[k], rtol=1e-5, atol=1e-7, err_msg=k)


@pytest.mark.parametrize("backend", matching.BACKENDS)
def test_targets_beyond_the_valid_queries_stay_unmatched(backend):
    """Three targets, one valid query (two on padded tokens): the valid query takes its cheapest
    target, the two others are left unmatched (−1), not given to a ruled-out query."""
    cost = np.array([[[3.0, 1.0, 2.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]]], np.float32)
    query_valid = np.array([[True, False, False]])
    idx = np.asarray(losses._match_valid_queries(cost, query_valid, np.ones((1, 3), bool), backend))
    np.testing.assert_array_equal(idx, [[-1, 0, -1]])


def test_detection_loss_jits_and_vmaps_over_a_data_parallel_axis(data):
    """The scipy callback inside jit and vmap (the jax backend's vmap is in test_matching.py)."""
    outputs, targets, models = data
    full_total, full_logs = DETECTION_LOSS["scipy"](outputs, targets, models)

    def shard(x, lead):  # split the batch axis B=2 into 2 "devices" of 1 image each
        return x.reshape(*x.shape[:lead], 2, 1, *x.shape[lead + 1 :]).swapaxes(0, lead)

    sharded_out = {k: shard(v, 0) for k, v in outputs.items() if k != "aux"}
    sharded_out["aux"] = {k: shard(v, 1) for k, v in outputs["aux"].items()}
    sharded_tgt = {k: shard(v, 0) for k, v in targets.items()}
    fn = jax.jit(jax.vmap(_loss_fn(axis_name="dp"), in_axes=(0, 0, None), axis_name="dp"))
    totals, logs = fn(sharded_out, sharded_tgt, models)
    assert totals.shape == (2,)
    # Normalisers are summed over the axis: the per-device values add up to the whole batch's.
    np.testing.assert_allclose(totals.sum(), full_total, rtol=1e-5)
    for name in ("class", "patch", "pose_aux_1"):
        np.testing.assert_allclose(logs[name].sum(), full_logs[name], rtol=1e-5, err_msg=name)


def test_backend_jax_gives_the_same_loss(data):
    outputs, targets, models = data
    cfg = losses.default_loss_config() | {"aux": False}  # the final layer: one compile less work
    matcher = dict(matching.DEFAULT_MATCHER, backend="jax")
    fn = jax.jit(lambda o: losses.detection_loss(o, targets, models, matcher=matcher, loss=cfg))
    _, got = fn(outputs)
    _, expected = DETECTION_LOSS["scipy"](outputs, targets, models)
    for name, value in got.items():
        np.testing.assert_allclose(value, expected[name], rtol=1e-5, err_msg=name)


def test_a_user_term_joins_the_composition(data):
    outputs, targets, models = data

    def center_term(outputs, targets, indices, models):
        pred = losses.gather_matched(outputs["boxes"], indices)
        err = jnp.abs(pred[..., :2] - targets["boxes"][..., :2]).sum(-1)
        return losses.TermValues(err, losses.matched_mask(targets, indices))

    base_total, base = DETECTION_LOSS["scipy"](outputs, targets, models)
    cfg = losses.default_loss_config()
    cfg["weights"]["center"] = 2.0
    total, logs = jax.jit(
        lambda o, t, m: losses.detection_loss(
            o, t, m, matcher=dict(matching.DEFAULT_MATCHER), loss=cfg, terms={"center": center_term}
        )
    )(outputs, targets, models)
    cost = np.asarray(matching.match_cost(outputs, targets, weights={}))
    idx = np.asarray(matching.hungarian_match(cost, targets["valid"]))
    expected = (
        sum(
            np.abs(outputs["boxes"][b, idx[b, m], :2] - targets["boxes"][b, m, :2]).sum()
            for b, m in zip(*np.nonzero(targets["valid"]), strict=True)
        )
        / targets["valid"].sum()
    )
    np.testing.assert_allclose(logs["center"], expected, rtol=1e-5)
    assert "center_aux_1" in logs and "center_weighted_aux_0" in logs
    extra = sum(
        logs[k] for k in ("center_weighted", "center_weighted_aux_0", "center_weighted_aux_1")
    )
    np.testing.assert_allclose(total, base_total + extra, rtol=1e-5)
    np.testing.assert_allclose(logs["class"], base["class"], rtol=1e-6)


def test_bad_configuration_names_the_valid_choices(data):
    outputs, targets, models = data
    default_matcher = dict(matching.DEFAULT_MATCHER)

    def trace(models=models, matcher=default_matcher, loss=None):
        # Tracing is enough: the checks run before anything is computed.
        kw = dict(matcher=matcher, loss=loss or {})
        jax.eval_shape(lambda o: losses.detection_loss(o, targets, models, **kw), outputs)

    bad_term = losses.default_loss_config()
    bad_term["weights"]["shape"] = 1.0
    with pytest.raises(
        ValueError,
        match=r"unknown loss term\(s\) shape.*valid: class, coords, patch, pose, rot_matrix",
    ):
        trace(loss=bad_term)
    with pytest.raises(ValueError, match=r"config.loss; valid: aux, eos_coef"):
        trace(loss={"eos": 0.1})
    with pytest.raises(ValueError, match=r"config.matcher; valid: backend, cost_bbox"):
        trace(matcher={"cost_box": 1.0})
    with pytest.raises(ValueError, match=r"config.matcher.backend='lapjv'; valid: scipy, jax"):
        trace(matcher={"backend": "lapjv"})
    with pytest.raises(ValueError, match="pose term needs models"):
        trace(models=None)


def _coordinate_scene():
    """Two 32 x 40 images with a sloped depth plane: image 0 shows target 0 on its left half and
    target 1 on its right half; image 1 shows target 0 (of the symmetric class 1) everywhere, so
    its target 1 is seen nowhere."""
    rng = np.random.default_rng(7)
    b, h, w, m, s = 2, 32, 40, 2, 4
    K = np.array([[50.0, 0, 19.5], [0, 50.0, 15.5], [0, 0, 1]], np.float32)
    u = np.arange(w, dtype=np.float32)
    depth = np.broadcast_to(0.5 + 0.01 * u, (b, h, w)).astype(np.float32).copy()
    depth[0, :, 8] = 0.0  # no depth there (a sampled column): not a target sample
    obj_map = np.zeros((b, h, w), np.int16)
    obj_map[0, :, 20:] = 1
    targets = dict(
        labels=np.array([[0, 2], [1, 0]], np.int32),
        boxes=random_boxes(rng, b, m),
        R=rotations(rng, b, m),
        t=np.concatenate([rng.normal(0, 0.05, (b, m, 2)), np.full((b, m, 1), 0.5)], -1).astype(
            np.float32
        ),
        valid=np.ones((b, m), bool),
        obj_map=obj_map,
        depth=depth,
        K=np.broadcast_to(K, (b, 3, 3)).copy(),
        mask=np.ones((b, h, w), bool),
    )
    # Query boxes (cx, cy, w, h), normalised: image 0's queries 0 and 1 over each half.
    boxes = np.array(
        [[[0.25, 0.5, 0.5, 0.8], [0.75, 0.5, 0.5, 0.8], [0.5, 0.5, 0.2, 0.2]]] * 2, np.float32
    )
    radius = np.array([0.05, 0.04, 0.1], np.float32)
    directions = rng.normal(size=(3, 16, 3))
    directions /= np.linalg.norm(directions, axis=-1, keepdims=True)
    points = (directions * radius[:, None, None]).astype(np.float32)  # every point at the radius
    models = dict(points=points, symmetric=np.array([False, True, False]))
    return targets, boxes, models, (h, w, s)


def test_coordinate_term_compares_the_seen_surface_in_model_coordinates():
    targets, boxes, models, (h, w, s) = _coordinate_scene()
    idx = np.array([[0, 1], [2, 0]], np.int32)
    gt = np.zeros((2, 3, s, s, 3), np.float32)
    seen = np.zeros((2, 3, s, s), bool)
    K_inv = np.linalg.inv(targets["K"][0])
    for bi in range(2):
        for mi in range(2):
            q = idx[bi, mi]
            cx, cy, bw, bh = boxes[bi, q]
            steps = (np.arange(s) + 0.5) / s - 0.5
            # each sample reads the pixel it falls in (pixel centres at integers)
            rows = np.floor((cy + bh * steps) * h + 0.5).astype(int)
            cols = np.floor((cx + bw * steps) * w + 0.5).astype(int)
            for i, r in enumerate(rows):
                for j, c in enumerate(cols):
                    z = targets["depth"][bi, r, c]
                    cam = z * K_inv @ np.array([c, r, 1.0])
                    model = targets["R"][bi, mi].T @ (cam - targets["t"][bi, mi])
                    gt[bi, q, i, j] = (
                        model
                        / np.linalg.norm(models["points"][targets["labels"][bi, mi]], axis=-1).max()
                    )
                    seen[bi, q, i, j] = targets["obj_map"][bi, r, c] == mi and z > 0
    assert seen[0, 0].sum() == 12 and seen[0, 1].all() and not seen[1, 0].any()  # column 8
    # The truth plus 0.1 on every channel where the target is seen, anything elsewhere: 0.3 per
    # target that counts — image 0's two; image 1's are symmetric or seen nowhere — over 4 targets.
    coords = np.where(seen[..., None], gt + 0.1, 7.0).astype(np.float32)
    outputs = dict(coords=coords, boxes=boxes)
    run = jax.jit(
        lambda o, t, m, i: losses.hungarian_loss(o, t, i, weights={"coords": 2.0}, models=m)
    )
    _, logs = run(outputs, targets, models, idx)
    np.testing.assert_allclose(logs["coords"], 2 * 0.3 / 4, rtol=1e-4)
    np.testing.assert_allclose(logs["coords_weighted"], 2 * 2 * 0.3 / 4, rtol=1e-4)
    # The gradient reaches the seen samples of the counted targets only.
    grad = jax.grad(
        lambda c: losses.hungarian_loss(
            {**outputs, "coords": c}, targets, idx, weights={"coords": 1.0}, models=models
        )[0]
    )(jnp.asarray(coords))
    counted = np.zeros_like(seen)
    counted[0, :2] = seen[0, :2]
    np.testing.assert_array_equal(np.abs(np.asarray(grad)).sum(-1) > 0, counted)
    with pytest.raises(ValueError, match="targets lack obj_map"):
        losses.hungarian_loss(
            outputs, {k: v for k, v in targets.items() if k != "obj_map"}, idx,
            weights={"coords": 1.0}, models=models,
        )  # fmt: skip
    with pytest.raises(ValueError, match=r"model\.roi_coords=True"):
        losses.hungarian_loss(
            dict(boxes=boxes), targets, idx, weights={"coords": 1.0}, models=models
        )


OPTIONS = dict(eos_coef=0.5, sigma_giou=1.0, sigma_l1=3.0, rot_weight=20.0)


def _final(outputs):
    return {k: v for k, v in outputs.items() if k != "aux"}


def test_detection_loss_passes_the_loss_options_to_every_layer_and_the_encoder(data):
    """config.loss.eos_coef / sigma_* / rot_weight reach detection_loss's per-layer losses and
    the encoder proposals' loss: the same logs as hungarian_loss given them directly."""
    outputs, targets, models = data
    final = _final(outputs)
    enc = dict(logits=final["logits"][:, ::-1], boxes=final["boxes"][:, ::-1],
               query_valid=np.ones((B, Q), bool))  # fmt: skip
    cfg = losses.default_loss_config() | {"aux": False, **OPTIONS}
    matcher = dict(matching.DEFAULT_MATCHER)
    _, logs = jax.jit(
        lambda o: losses.detection_loss(o, targets, models, matcher=matcher, loss=cfg)
    )(dict(final, enc=enc))
    weights = dict(cfg["weights"])
    idx = matching.hungarian_match(
        matching.match_cost(final, targets, weights={}), targets["valid"]
    )
    _, want = losses.hungarian_loss(final, targets, idx, weights=weights, models=models, **OPTIONS)
    for k, v in want.items():
        np.testing.assert_allclose(logs[k], v, rtol=1e-5, err_msg=k)
    enc_cost = matching.match_cost(enc, targets, weights={})
    enc_idx = matching.hungarian_match(enc_cost, targets["valid"])
    enc_opts = {k: v for k, v in OPTIONS.items() if k != "rot_weight"}
    _, want_enc = losses.hungarian_loss(
        enc, targets, enc_idx, weights={"class": 1.0, "patch": 1.0}, **enc_opts
    )
    for k, v in want_enc.items():
        np.testing.assert_allclose(logs[f"{k}_enc"], v, rtol=1e-5, err_msg=f"{k}_enc")


def test_detection_loss_matches_with_the_configured_cost_weights(data):
    """config.matcher's cost_* weights drive the matching: a pose-only cost matches differently
    from the default one, and detection_loss follows it."""
    outputs, targets, models = data
    final = _final(outputs)
    pose_only = dict(cost_class=0.0, cost_bbox=0.0, cost_giou=0.0, cost_pose=1.0)
    idx = np.asarray(matching.hungarian_match(
        matching.match_cost(final, targets, weights=pose_only), targets["valid"]))  # fmt: skip
    default = np.asarray(matching.hungarian_match(
        matching.match_cost(final, targets, weights={}), targets["valid"]))  # fmt: skip
    assert not np.array_equal(idx, default)  # the test needs a different matching
    cfg = losses.default_loss_config() | {"aux": False}
    matcher = dict(matching.DEFAULT_MATCHER, **pose_only)
    _, logs = jax.jit(
        lambda o: losses.detection_loss(o, targets, models, matcher=matcher, loss=cfg)
    )(final)
    _, want = losses.hungarian_loss(final, targets, idx, weights=cfg["weights"], models=models)
    for k, v in want.items():
        np.testing.assert_allclose(logs[k], v, rtol=1e-5, err_msg=k)


def test_coordinate_term_divides_by_the_largest_point_radius():
    """Coordinates given as X_m / max_p ‖x_p‖ (the documented normalisation) cost nothing, also
    for models whose points are not all at the same radius."""
    targets, boxes, models, (_, _, s) = _coordinate_scene()
    points = models["points"].copy()
    points[:, ::2] *= 0.5  # half the points at half the radius: mean radius != max radius
    models = dict(models, points=points)
    idx = np.array([[0, 1], [2, 0]], np.int32)
    matched = np.asarray(losses.gather_matched(boxes, idx))
    mask = jnp.asarray(targets["mask"])
    ys, xs = roi_grid(jnp.asarray(matched), unpadded_size(mask.shape, mask), s)
    gt, _ = losses.surface_coordinates(
        targets["obj_map"], targets["depth"], targets["K"], targets["R"], targets["t"], ys, xs
    )
    radius = np.linalg.norm(points, axis=-1).max(-1)[targets["labels"]]  # [B, M]
    coords = np.zeros((2, 3, s, s, 3), np.float32)
    for b in range(2):
        for m in range(2):
            coords[b, idx[b, m]] = np.asarray(gt[b, m]) / radius[b, m]
    _, logs = losses.hungarian_loss(
        dict(coords=coords, boxes=boxes), targets, idx, weights={"coords": 1.0}, models=models
    )
    np.testing.assert_allclose(logs["coords"], 0.0, atol=1e-5)


def test_one_real_target_normalises_by_one(data):
    """An image batch with a single real target: its patch loss is that target's, not a part."""
    outputs, targets, _ = data
    final = _final(outputs)
    one = dict(targets, valid=np.zeros((B, M), bool))
    one["valid"][0, 0] = True
    idx = np.array([[2, -1, -1], [-1, -1, -1]], np.int32)
    _, logs = losses.hungarian_loss(final, one, idx, weights={"patch": 1.0})
    giou, l1 = losses.patch_loss(final["boxes"][0, 2], targets["boxes"][0, 0])
    np.testing.assert_allclose(logs["l1"], l1, rtol=1e-6)
    np.testing.assert_allclose(logs["giou"], giou, rtol=1e-6)
