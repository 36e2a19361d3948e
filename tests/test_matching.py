"""Tests for transpose_jax.matching: cost values, optimality against brute force, both backends."""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from transpose_jax import matching

SETTINGS = settings(max_examples=25, deadline=None, derandomize=True)
# The jax backend compiles once per shape (~1 s each): draw its cases from a few shapes that cover
# no targets, Q = M, Q > M and Q < M.
JAX_SHAPES = [(3, 0), (1, 1), (3, 3), (4, 2), (2, 4), (5, 5)]

_MATCH = {
    backend: jax.jit(lambda c, v, backend=backend: matching.hungarian_match(c, v, backend=backend))
    for backend in matching.BACKENDS
}


def brute_force(cost: np.ndarray, valid: np.ndarray) -> float:
    """Minimal total cost of a one-to-one assignment of queries to the valid columns."""
    cols = np.flatnonzero(valid)
    num_queries = cost.shape[0]
    if cols.size == 0:
        return 0.0
    if cols.size <= num_queries:
        return min(
            sum(cost[q, c] for q, c in zip(rows, cols, strict=True))
            for rows in itertools.permutations(range(num_queries), cols.size)
        )
    return min(
        sum(cost[q, c] for q, c in enumerate(chosen))
        for chosen in itertools.permutations(cols, num_queries)
    )


def check_assignment(cost: np.ndarray, valid: np.ndarray, idx: np.ndarray) -> float:
    """Assert ``idx`` is a valid matching for one image; return its total cost."""
    assert idx.dtype == np.int32 and idx.shape == valid.shape
    assert np.all(idx[~valid] == -1)
    matched = idx[valid]
    used = matched[matched >= 0]
    assert len(set(used.tolist())) == used.size, "a query matched twice"
    assert np.all(used < cost.shape[0])
    assert used.size == min(int(valid.sum()), cost.shape[0])
    cols = np.flatnonzero(valid & (idx >= 0))
    return float(cost[idx[cols], cols].sum())


@st.composite
def cases(draw, shapes=None):
    if shapes is None:
        num_queries = draw(st.integers(1, 5))
        num_targets = draw(st.integers(0, 5))
    else:
        num_queries, num_targets = draw(st.sampled_from(shapes))
    batch = draw(st.integers(1, 3)) if shapes is None else 2  # fixed: one compile per shape
    rng = np.random.default_rng(draw(st.integers(0, 2**31 - 1)))
    cost = rng.normal(size=(batch, num_queries, num_targets)).astype(np.float32)
    valid = rng.random((batch, num_targets)) < draw(st.sampled_from([0.0, 0.5, 1.0]))
    return cost, valid


def _check_against_brute_force(cost, valid, backend):
    idx = np.asarray(_MATCH[backend](cost, valid))
    assert idx.shape == valid.shape
    for b in range(cost.shape[0]):
        got = check_assignment(cost[b], valid[b], idx[b])
        np.testing.assert_allclose(got, brute_force(cost[b], valid[b]), rtol=1e-5, atol=1e-5)


@SETTINGS
@given(cases())
def test_scipy_matching_equals_brute_force(case):
    _check_against_brute_force(*case, "scipy")


@SETTINGS
@given(cases(JAX_SHAPES))
def test_jax_matching_equals_brute_force(case):
    _check_against_brute_force(*case, "jax")


@SETTINGS
@given(cases(JAX_SHAPES), st.sampled_from(matching.BACKENDS), st.integers(0, 1000))
def test_permuting_queries_permutes_the_matching(case, backend, seed):
    cost, valid = case
    perm = np.random.default_rng(seed).permutation(cost.shape[1])
    idx = np.asarray(_MATCH[backend](cost, valid))
    idx_perm = np.asarray(_MATCH[backend](cost[:, perm], valid))
    # Continuous random costs have a unique optimum: the same queries, renamed by the permutation.
    expected = np.where(idx_perm >= 0, perm[np.maximum(idx_perm, 0)], -1)
    np.testing.assert_array_equal(expected, idx)


def _np_giou(a, b):
    """Pairwise GIoU of cxcywh boxes in numpy, written from the definition."""
    a = np.concatenate([a[:, :2] - a[:, 2:] / 2, a[:, :2] + a[:, 2:] / 2], -1)[:, None]
    b = np.concatenate([b[:, :2] - b[:, 2:] / 2, b[:, :2] + b[:, 2:] / 2], -1)[None]
    area = lambda x: (x[..., 2] - x[..., 0]) * (x[..., 3] - x[..., 1])  # noqa: E731
    inter_wh = np.clip(
        np.minimum(a[..., 2:], b[..., 2:]) - np.maximum(a[..., :2], b[..., :2]), 0, None
    )
    inter = inter_wh[..., 0] * inter_wh[..., 1]
    union = area(a) + area(b) - inter
    hull_wh = np.maximum(a[..., 2:], b[..., 2:]) - np.minimum(a[..., :2], b[..., :2])
    hull = hull_wh[..., 0] * hull_wh[..., 1]
    return inter / union - (hull - union) / hull


@pytest.fixture(scope="module")
def batch():
    rng = np.random.default_rng(0)
    B, Q, M, C = 2, 4, 3, 3

    def boxes(*n):
        return np.concatenate(
            [rng.uniform(0.3, 0.7, (*n, 2)), rng.uniform(0.1, 0.4, (*n, 2))], -1
        ).astype(np.float32)

    def rotations(*n):
        q, _ = np.linalg.qr(rng.normal(size=(*n, 3, 3)))
        return (q * np.sign(np.linalg.det(q))[..., None, None]).astype(np.float32)

    outputs = dict(
        logits=rng.normal(size=(B, Q, C + 1)).astype(np.float32),
        boxes=boxes(B, Q),
        R=rotations(B, Q),
        t=rng.normal(size=(B, Q, 3)).astype(np.float32),
    )
    targets = dict(
        labels=np.array([[0, 2, 0], [1, 1, 0]], np.int32),
        boxes=boxes(B, M),
        R=rotations(B, M),
        t=rng.normal(size=(B, M, 3)).astype(np.float32),
        valid=np.array([[True, True, False], [True, False, False]]),
    )
    return outputs, targets


def test_match_cost_equals_numpy(batch):
    outputs, targets = batch
    w = dict(cost_class=1.5, cost_bbox=5.0, cost_giou=2.0, cost_pose=0.7)
    got = np.asarray(jax.jit(lambda o, t: matching.match_cost(o, t, weights=w))(outputs, targets))
    for b in range(2):
        logits = outputs["logits"][b].astype(np.float64)
        prob = np.exp(logits) / np.exp(logits).sum(-1, keepdims=True)
        ob, tb = outputs["boxes"][b], targets["boxes"][b]
        l1 = np.abs(ob[:, None] - tb[None]).sum(-1)
        trans = np.linalg.norm(outputs["t"][b][:, None] - targets["t"][b][None], axis=-1)
        rel = np.einsum("qji,mjk->qmik", outputs["R"][b], targets["R"][b])
        angle = np.arccos(np.clip((np.trace(rel, axis1=-2, axis2=-1) - 1) / 2, -1, 1))
        expected = (
            -1.5 * prob[:, targets["labels"][b]]
            + 5.0 * l1
            - 2.0 * _np_giou(ob, tb)
            + 0.7 * (trans + np.sin(angle / 2))
        )
        expected[:, ~targets["valid"][b]] = matching.PAD_COST
        np.testing.assert_allclose(got[b], expected, rtol=1e-4, atol=1e-4)


def test_match_cost_reads_each_targets_class_rotation_of_a_per_class_head(batch):
    """``R_classes [B, Q, C, 3, 3]``: the pose cost of (q, m) compares target m's rotation with
    query q's rotation of m's class; ``R`` (the predicted class's) is not read."""
    outputs, targets = batch
    q, _ = np.linalg.qr(np.random.default_rng(3).normal(size=(2, 4, 3, 3, 3)))
    per_class = (q * np.sign(np.linalg.det(q))[..., None, None]).astype(np.float32)
    with_classes = {**outputs, "R_classes": per_class, "R": np.full_like(outputs["R"], np.nan)}
    w = dict(cost_class=1.5, cost_bbox=5.0, cost_giou=2.0, cost_pose=0.7)
    got = np.asarray(matching.match_cost(with_classes, targets, weights=w))
    base = np.asarray(matching.match_cost(outputs, targets, weights={**w, "cost_pose": 0.0}))
    for b in range(2):
        trans = np.linalg.norm(outputs["t"][b][:, None] - targets["t"][b][None], axis=-1)
        R_qm = per_class[b][:, targets["labels"][b]]  # [Q, M, 3, 3]
        rel = np.einsum("qmji,mjk->qmik", R_qm, targets["R"][b])
        angle = np.arccos(np.clip((np.trace(rel, axis1=-2, axis2=-1) - 1) / 2, -1, 1))
        expected = base[b] + 0.7 * (trans + np.sin(angle / 2))
        expected[:, ~targets["valid"][b]] = matching.PAD_COST
        np.testing.assert_allclose(got[b], expected, rtol=1e-4, atol=1e-4)


def test_match_cost_pose_term_is_off_by_default_and_needs_no_pose(batch):
    outputs, targets = batch
    no_pose = {k: v for k, v in outputs.items() if k not in ("R", "t")}
    full = matching.match_cost(outputs, targets, weights=dict(cost_pose=0.0))
    np.testing.assert_allclose(matching.match_cost(no_pose, targets, weights={}), full)
    with pytest.raises(KeyError, match="R, t"):
        matching.match_cost(no_pose, targets, weights=dict(cost_pose=1.0))


def test_match_cost_replaces_nan_and_inf(batch):
    outputs, targets = batch
    bad = dict(outputs)
    bad["logits"] = outputs["logits"].copy()
    bad["logits"][0, 1, 0] = np.nan
    bad["boxes"] = outputs["boxes"].copy()
    bad["boxes"][1, 2] = np.inf
    cost = np.asarray(matching.match_cost(bad, targets, weights={}))
    assert np.isfinite(cost).all() and np.abs(cost).max() <= matching.PAD_COST
    # The broken queries cost PAD_COST for every real target: never preferred to a sound one.
    valid = targets["valid"]
    assert (cost[0, 1, valid[0]] == matching.PAD_COST).all()
    assert (cost[1, 2, valid[1]] == matching.PAD_COST).all()
    for backend in matching.BACKENDS:
        idx = np.asarray(_MATCH[backend](cost, valid))
        for b in range(2):
            check_assignment(cost[b], valid[b], idx[b])
        assert 1 not in idx[0][valid[0]] and 2 not in idx[1][valid[1]]


@pytest.mark.parametrize("backend", matching.BACKENDS)
def test_hungarian_match_cleans_a_raw_cost_itself(backend):
    rng = np.random.default_rng(5)
    raw = rng.normal(size=(2, 5, 3)).astype(np.float32)
    raw[0, 1] = np.nan  # never chosen while a finite query is left
    raw[1, 3, 0] = -np.inf  # the cheapest possible: -PAD_COST
    raw[1, 0, 1] = np.inf
    valid = np.ones((2, 3), bool)
    idx = np.asarray(_MATCH[backend](raw, valid))
    clean = np.where(
        np.isnan(raw), matching.PAD_COST, np.clip(raw, -matching.PAD_COST, matching.PAD_COST)
    )
    np.testing.assert_array_equal(idx, np.asarray(_MATCH[backend](clean, valid)))
    assert 1 not in idx[0] and idx[1, 0] == 3 and idx[1, 1] != 0


@pytest.mark.parametrize("backend", matching.BACKENDS)
def test_a_single_infinite_pair_is_avoided_where_an_assignment_can(backend):
    """NaN / inf in single entries (not whole rows or columns): never matched while a finite
    assignment exists, even where the rest of the assignment through it is much cheaper."""
    cost = np.array([[[np.inf, 10, 10], [10, 0, 10], [10, 10, 0]]] * 2, np.float32)
    cost[1, 0, 0] = np.nan
    valid = np.ones((2, 3), bool)
    # Through (0, 0) the rest costs 0; avoiding it costs 20.
    np.testing.assert_array_equal(np.asarray(_MATCH[backend](cost, valid)), [[2, 1, 0]] * 2)
    rng = np.random.default_rng(6)
    for shape in ((2, 5, 5), (2, 4, 2)):
        raw = rng.normal(size=shape).astype(np.float32)
        raw[rng.random(shape) < 0.3] = np.inf
        raw[rng.random(shape) < 0.1] = np.nan
        valid = rng.random((shape[0], shape[2])) < 0.8
        clean = np.where(
            np.isnan(raw), matching.PAD_COST, np.clip(raw, -matching.PAD_COST, matching.PAD_COST)
        )
        idx = np.asarray(_MATCH[backend](raw, valid))
        for b in range(shape[0]):
            got = check_assignment(clean[b], valid[b], idx[b])
            np.testing.assert_allclose(got, brute_force(clean[b], valid[b]), rtol=1e-6, atol=1e-5)


def test_backends_give_the_same_cost_on_match_costs(batch):
    outputs, targets = batch
    cost = np.asarray(matching.match_cost(outputs, targets, weights={}))
    totals = []
    for backend in matching.BACKENDS:
        idx = np.asarray(_MATCH[backend](cost, targets["valid"]))
        totals.append([check_assignment(cost[b], targets["valid"][b], idx[b]) for b in range(2)])
    np.testing.assert_allclose(totals[0], totals[1], rtol=1e-6)


@pytest.mark.parametrize("backend", matching.BACKENDS)
def test_vmap_over_jit_equals_per_slice(backend):
    rng = np.random.default_rng(3)
    cost = rng.normal(size=(3, 2, 4, 3)).astype(np.float32)
    valid = rng.random((3, 2, 3)) < 0.7
    got = np.asarray(jax.vmap(_MATCH[backend])(cost, valid))
    for i in range(3):
        np.testing.assert_array_equal(got[i], np.asarray(_MATCH[backend](cost[i], valid[i])))
    # An unbatched `valid` (broadcast across the vmapped axis) works too.
    got = np.asarray(jax.vmap(_MATCH[backend], in_axes=(0, None))(cost, valid[0]))
    np.testing.assert_array_equal(got[1], np.asarray(_MATCH[backend](cost[1], valid[0])))


def test_vmapped_scipy_callback_reaches_the_host_once(monkeypatch):
    calls = []
    host = matching._scipy_assign

    def counting(cost, valid):
        calls.append(cost.shape)
        return host(cost, valid)

    monkeypatch.setattr(matching, "_scipy_assign", counting)
    cost = np.random.default_rng(4).normal(size=(5, 2, 4, 3)).astype(np.float32)
    fn = jax.jit(jax.vmap(lambda c, v: matching.hungarian_match(c, v)))
    fn(cost, np.ones((5, 2, 3), bool)).block_until_ready()
    assert calls == [(5, 2, 4, 3)]


@pytest.mark.parametrize("backend", matching.BACKENDS)
def test_matching_carries_no_gradient(backend):
    cost = np.random.default_rng(5).normal(size=(2, 4, 3)).astype(np.float32)
    valid = np.array([[True, True, False], [True, True, True]])

    def matched_cost(c):
        idx = matching.hungarian_match(c, valid, backend=backend)
        picked = jnp.take_along_axis(c, jnp.maximum(idx, 0)[:, None, :], axis=1)[:, 0]
        return jnp.sum(jnp.where(valid, picked, 0.0))

    grad = np.asarray(jax.jit(jax.grad(matched_cost))(cost))
    idx = np.asarray(_MATCH[backend](cost, valid))
    expected = np.zeros_like(cost)
    for b, m in zip(*np.nonzero(valid), strict=True):
        expected[b, idx[b, m], m] = 1.0
    np.testing.assert_array_equal(grad, expected)


def test_bad_arguments_name_the_valid_choices(batch):
    outputs, targets = batch
    with pytest.raises(ValueError, match="valid: cost_class, cost_bbox, cost_giou, cost_pose"):
        matching.match_cost(outputs, targets, weights=dict(cost_boxes=1.0))
    # A NaN weight would make every cost NaN, hence PAD_COST: an arbitrary matching.
    for bad in (float("nan"), np.inf, "1", None, True):
        with pytest.raises(ValueError, match=r"cost_giou=.*config.matcher.cost_giou.*finite"):
            matching.match_cost(outputs, targets, weights=dict(cost_giou=bad))
    # A numpy zero (float32 is no Python float) switches the pose term off as 0.0 does.
    no_pose = {k: v for k, v in outputs.items() if k not in ("R", "t")}
    np.testing.assert_allclose(
        matching.match_cost(no_pose, targets, weights=dict(cost_pose=np.float32(0))),
        matching.match_cost(no_pose, targets, weights={}),
    )
    with pytest.raises(ValueError, match="valid: scipy, jax"):
        matching.hungarian_match(np.zeros((1, 2, 2)), np.ones((1, 2), bool), backend="lapjv")
    with pytest.raises(ValueError, match="valid"):
        matching.hungarian_match(np.zeros((1, 2, 2)), np.ones((1, 3), bool))
