"""optim: labels from name patterns, schedules, and the AdamW chain against a numpy reference."""

from __future__ import annotations

import logging

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from transpose_jax import optim
from transpose_jax.config import ConfigError

CFG = dict(
    lr=1e-2,
    weight_decay=1e-2,
    warmup_steps=0,
    schedule="constant",
    decay_factor=0.1,
    decay_at=0.5,
    clip_norm=0.0,
    backbone_lr_mult=0.1,
    backbone_patterns=("backbone/",),
    frozen_patterns=("backbone/conv1/", "backbone/layer1_"),
    ema_decay=0.0,
)


def _params() -> dict:
    rng = np.random.default_rng(0)

    def a(*shape):
        return jnp.asarray(rng.normal(size=shape), jnp.float32)

    return {
        "detector": {
            "backbone": {
                "conv1": {"kernel": a(3, 3)},
                "layer1_0": {"conv1": {"kernel": a(2, 2)}},
                "layer2_0": {"conv1": {"kernel": a(2, 2)}},
            },
            "class_embed": {"kernel": a(4, 2), "bias": a(2)},
        },
        "depth": {"backbone": {"layer2_0": {"kernel": a(3)}}, "head": {"kernel": a(3)}},
    }


def test_labels_from_patterns():
    patterns = {k: CFG[k] for k in ("backbone_patterns", "frozen_patterns")}
    labels = optim.parameter_labels(_params(), **patterns)
    det = labels["detector"]
    assert det["backbone"]["conv1"]["kernel"] == "frozen"
    assert det["backbone"]["layer1_0"]["conv1"]["kernel"] == "frozen"
    assert det["backbone"]["layer2_0"]["conv1"]["kernel"] == "backbone"
    assert det["class_embed"] == {"kernel": "default", "bias": "default"}
    assert labels["depth"] == {"backbone": {"layer2_0": {"kernel": "backbone"}},
                               "head": {"kernel": "default"}}  # fmt: skip


def test_pattern_errors_name_the_field():
    with pytest.raises(ValueError, match=r"frozen_patterns: pattern 'backbone/bn1' matches no"):
        optim.parameter_labels(_params(), backbone_patterns=(), frozen_patterns=("backbone/bn1",))
    with pytest.raises(ValueError, match="backbone_patterns: invalid regex"):
        optim.parameter_labels(_params(), backbone_patterns=("(",), frozen_patterns=())


def test_schedules():
    cos = optim.learning_rate_schedule({**CFG, "schedule": "cosine", "warmup_steps": 10}, 110)
    np.testing.assert_allclose([cos(0), cos(5), cos(10), cos(60), cos(110)],
                               [0.0, 5e-3, 1e-2, 5e-3, 0.0], atol=1e-9)  # fmt: skip
    step = optim.learning_rate_schedule({**CFG, "schedule": "step"}, 100)
    np.testing.assert_allclose([step(0), step(49), step(50), step(99)], [1e-2, 1e-2, 1e-3, 1e-3])
    with pytest.raises(ValueError, match="schedule: 'linear' is not one of"):
        optim.learning_rate_schedule({**CFG, "schedule": "linear"}, 10)
    with pytest.raises(ValueError, match="warmup_steps must be >= 0, got -1"):
        optim.learning_rate_schedule({**CFG, "warmup_steps": -1}, 10)
    # A warmup at least as long as the run is the ramp alone (a run stopped before its warmup
    # ended calibrates with train.steps set to the step it saved).
    ramp = optim.learning_rate_schedule({**CFG, "warmup_steps": 10}, 5)
    np.testing.assert_allclose([ramp(0), ramp(5)], [0.0, 5e-3], atol=1e-9)
    # A run of no step (networks assembled from other runs): lr 0, whatever the warmup.
    none = optim.learning_rate_schedule({**CFG, "warmup_steps": 10}, 0)
    np.testing.assert_array_equal([none(0), none(5)], [0.0, 0.0])


def test_step_decay_within_the_warmup_is_refused_naming_the_keys(caplog):
    """round(decay_at * steps) at or before warmup_steps would drop the lr one step after its
    peak (the schedule clamps it there, which a calibration at a stopped step may build); a run
    that trains on it is refused, the error naming the three settings and their values."""
    step = {**CFG, "schedule": "step", "warmup_steps": 50}
    with pytest.raises(ConfigError, match=(
        r"config.optimizer.decay_at=0.5 of config.train.steps=100 decays at step 50, not after "
        r"config.optimizer.warmup_steps=50"
    )):  # fmt: skip
        optim.check_step_decay(step, 100)
    with pytest.raises(ConfigError, match=r"decay_at=0.4 of config.train.steps=1 decays at step 0"):
        optim.check_step_decay({**step, "warmup_steps": 0, "decay_at": 0.4}, 1)
    clamped = optim.learning_rate_schedule(step, 100)
    np.testing.assert_allclose([clamped(50), clamped(51)], [1e-2, 1e-3])
    for fine in ({**step, "warmup_steps": 10}, {**step, "schedule": "cosine"}):
        optim.check_step_decay(fine, 100)
    optim.check_step_decay(step, 40)  # the ramp outlasts the run: no drop to misplace
    # a drop past the last step never comes: warned (a one-step smoke run of a paper config)
    with caplog.at_level(logging.WARNING, logger="transpose_jax.optim"):
        optim.check_step_decay({**step, "warmup_steps": 0, "decay_at": 0.96}, 10)
    assert "decays at step 10, past the run's steps 0-9: the lr never drops" in caplog.text
    ok = optim.learning_rate_schedule({**step, "warmup_steps": 10}, 100)
    np.testing.assert_allclose([ok(5), ok(10), ok(49), ok(50)], [5e-3, 1e-2, 1e-2, 1e-3])


def _numpy_adamw(params, grads_seq, labels, *, lr, mult, wd, clip):
    """Reference: per-network clipping, then AdamW (torch semantics) on non-frozen leaves."""
    flat_p, tree = jax.tree.flatten(params)
    flat_l = jax.tree.leaves(labels)
    nets = [jax.tree_util.keystr(k[:1]) for k, _ in jax.tree_util.tree_flatten_with_path(params)[0]]
    p = [np.asarray(x, np.float64) for x in flat_p]
    m = [np.zeros_like(x) for x in p]
    v = [np.zeros_like(x) for x in p]
    b1, b2, eps = 0.9, 0.999, 1e-8
    for t, grads in enumerate(grads_seq, start=1):
        g = [np.asarray(x, np.float64) for x in jax.tree.leaves(grads)]
        g = [np.zeros_like(x) if lab == "frozen" else x for x, lab in zip(g, flat_l, strict=True)]
        if clip > 0:
            for net in set(nets):
                idx = [i for i, n in enumerate(nets) if n == net]
                norm = np.sqrt(sum((g[i] ** 2).sum() for i in idx))
                for i in idx:
                    g[i] = g[i] * min(1.0, clip / norm)
        for i, lab in enumerate(flat_l):
            if lab == "frozen":
                continue
            step_lr = lr * (mult if lab == "backbone" else 1.0)
            m[i] = b1 * m[i] + (1 - b1) * g[i]
            v[i] = b2 * v[i] + (1 - b2) * g[i] ** 2
            mhat, vhat = m[i] / (1 - b1**t), v[i] / (1 - b2**t)
            p[i] = p[i] - step_lr * (mhat / (np.sqrt(vhat) + eps) + wd * p[i])
    return jax.tree.unflatten(tree, p)


@pytest.mark.parametrize("clip", [0.0, 0.5])
def test_chain_matches_numpy_adamw(clip):
    params = _params()
    cfg = {**CFG, "clip_norm": clip}
    tx, labels, _ = optim.make_optimizer(cfg, params, total_steps=10)
    rng = np.random.default_rng(1)
    grads_seq = [jax.tree.map(lambda x: jnp.asarray(rng.normal(size=x.shape) * 3, jnp.float32),
                              params) for _ in range(3)]  # fmt: skip

    @jax.jit
    def run(params):
        state = tx.init(params)
        for g in grads_seq:
            updates, state = tx.update(g, state, params)
            params = optax.apply_updates(params, updates)
        return params

    got = run(params)
    want = _numpy_adamw(params, grads_seq, labels, lr=1e-2, mult=0.1, wd=1e-2, clip=clip)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want), strict=True):
        np.testing.assert_allclose(np.asarray(a), b, rtol=1e-5, atol=1e-6)
    # frozen leaves are bit-identical and carry no Adam moments
    np.testing.assert_array_equal(got["detector"]["backbone"]["conv1"]["kernel"],
                                  params["detector"]["backbone"]["conv1"]["kernel"])  # fmt: skip
    n_state = sum(x.size for x in jax.tree.leaves(tx.init(params)))
    n_trainable = sum(x.size for x, lab in zip(jax.tree.leaves(params), jax.tree.leaves(labels),
                                               strict=True) if lab != "frozen")  # fmt: skip
    assert n_state == 2 * n_trainable + 4  # mu and nu; Adam + schedule counts of the 2 groups


def test_clipping_is_per_network():
    """A huge depth gradient leaves the detector's update unchanged."""
    params = _params()
    tx, _, _ = optim.make_optimizer({**CFG, "clip_norm": 0.1}, params, total_steps=10)
    g = jax.tree.map(jnp.ones_like, params)
    g_big = {**g, "depth": jax.tree.map(lambda x: x * 1e6, g["depth"])}
    u1, _ = tx.update(g, tx.init(params), params)
    u2, _ = tx.update(g_big, tx.init(params), params)
    for a, b in zip(jax.tree.leaves(u1["detector"]), jax.tree.leaves(u2["detector"]), strict=True):
        np.testing.assert_array_equal(a, b)


def test_patterns_that_freeze_a_whole_network_are_refused():
    """``frozen_patterns=(".",)`` froze every parameter: the run trained nothing, silently."""
    with pytest.raises(ConfigError, match=r"freeze every parameter of the depth network"):
        optim.make_optimizer({**CFG, "frozen_patterns": ("backbone/", "^depth/")}, _params(), 10)
    optim.make_optimizer(
        {**CFG, "frozen_patterns": ("backbone/",)}, _params(), 10
    )  # the rest trains


def test_clipping_leaves_gradients_under_the_norm_unchanged():
    """Global-norm clipping scales a network's gradient down to max_norm when it is larger and
    leaves it as it is when it is smaller (never scaled up to max_norm)."""
    tx = optim.clip_by_global_norm_per_network(1.0)
    grads = {"detector": {"a": jnp.full(4, 0.1)}, "depth": {"b": jnp.full(4, 3.0)}}
    out, _ = tx.update(grads, tx.init(grads))
    np.testing.assert_allclose(out["detector"]["a"], grads["detector"]["a"], rtol=1e-6)
    np.testing.assert_allclose(jnp.linalg.norm(out["depth"]["b"]), 1.0, rtol=1e-6)
    np.testing.assert_allclose(out["depth"]["b"], jnp.full(4, 0.5), rtol=1e-6)
    assert jax.tree.structure(out) == jax.tree.structure(grads)


def test_the_average_of_the_parameters_follows_its_recurrence_and_leaves_the_updates():
    """ema_n = d_n·ema_{n−1} + (1 − d_n)·θ_n with d_n = min(decay, (1 + n)/(10 + n)), of the
    parameters AdamW makes; the updates are those of the chain without it."""
    params = _params()
    plain, _, _ = optim.make_optimizer(CFG, params, total_steps=10)
    tx, _, _ = optim.make_optimizer({**CFG, "ema_decay": 0.5}, params, total_steps=10)
    rng = np.random.default_rng(2)
    grads_seq = [jax.tree.map(lambda x: jnp.asarray(rng.normal(size=x.shape), jnp.float32),
                              params) for _ in range(4)]  # fmt: skip

    @jax.jit
    def run(params):
        s_plain, s_ema, seen = plain.init(params), tx.init(params), []
        for g in grads_seq:
            u_plain, s_plain = plain.update(g, s_plain, params)
            u_ema, s_ema = tx.update(g, s_ema, params)
            params = optax.apply_updates(params, u_ema)
            seen.append((u_plain, u_ema, params))
        return seen, s_ema

    seen, state = run(params)
    ema = jax.tree.map(np.asarray, params)
    for n, (u_plain, u_ema, new) in enumerate(seen, start=1):
        for a, b in zip(jax.tree.leaves(u_plain), jax.tree.leaves(u_ema), strict=True):
            np.testing.assert_array_equal(a, b)
        d = min(0.5, (1 + n) / (10 + n))  # 2/11, 3/12, 4/13, then 0.5
        ema = jax.tree.map(lambda e, p, d=d: d * e + (1 - d) * np.asarray(p), ema, new)
    got = optim.inference_params(state, seen[-1][2])
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(ema), strict=True):
        np.testing.assert_allclose(np.asarray(a), b, rtol=1e-6, atol=1e-7)
    assert not np.allclose(jax.tree.leaves(got)[-1], jax.tree.leaves(seen[-1][2])[-1])
    frozen = ("detector", "backbone", "conv1", "kernel")  # no update: its average stays exact
    np.testing.assert_array_equal(got[frozen[0]][frozen[1]][frozen[2]][frozen[3]],
                                  params[frozen[0]][frozen[1]][frozen[2]][frozen[3]])  # fmt: skip


def test_inference_params_are_the_average_only_where_one_is_kept():
    params = _params()
    shifted = jax.tree.map(lambda x: x + 1.0, params)
    off, _, _ = optim.make_optimizer(CFG, params, total_steps=10)
    on, _, _ = optim.make_optimizer({**CFG, "ema_decay": 0.9}, params, total_steps=10)
    # ema_decay 0 adds nothing to the state, so the checkpoints of such runs are as before
    assert not any(isinstance(s, optim.ParamsEmaState) for s in off.init(params))
    assert optim.inference_params(off.init(params), params) is params
    state = optim.restart_params_ema(on.init(params), shifted)
    average = optim.inference_params(state, params)
    for a, b in zip(jax.tree.leaves(average), jax.tree.leaves(shifted), strict=True):
        np.testing.assert_array_equal(a, b)
        assert a is not b  # its own buffers: the train step donates the state
    assert optim.inference_params(state, params, use_ema=False) is params
    kept, before = optim.restart_params_ema(off.init(params), shifted), off.init(params)
    assert jax.tree.structure(kept) == jax.tree.structure(before)
    leaves = zip(jax.tree.leaves(kept), jax.tree.leaves(before), strict=True)
    assert all(np.array_equal(a, b) for a, b in leaves)
    with pytest.raises(ConfigError, match="ema_decay"):
        optim.params_ema(1.0)
