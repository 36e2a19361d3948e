"""AdamW with a warmup + decay schedule, parameter groups from name patterns, and frozen stages.

The optimiser follows the paper (AdamW, lr 1e-3 decayed; TransPose, arXiv 2307.05561, Sec. IV)
and DETR practice (lr 1e-4, backbone lr x 0.1, weight decay 1e-4, global-norm clipping at 0.1):
both are settings of ``config.optimizer``.

Every parameter gets one of three labels from its path, keys joined by ``/``
(``"detector/backbone/layer1_0/conv1/kernel"``); patterns are regular expressions searched
anywhere in that path:

- ``frozen``: matches a ``frozen_patterns`` entry; its update is exactly zero and it carries no
  optimiser state (the train step also stops its gradient, so XLA skips that backward work);
- ``backbone``: matches a ``backbone_patterns`` entry; AdamW at ``lr * backbone_lr_mult``;
- ``default``: everything else; AdamW at ``lr``.

Weight decay (decoupled, ``lr * weight_decay * p`` per step, as ``torch.optim.AdamW``) acts on
every trained parameter, biases, normalisation scales and ``query_embed`` included: DETR builds
its AdamW the same way (no exclusion mask), and the frozen batch norm lives in ``batch_stats``,
outside the optimiser.

Clipping is by global norm per network (the top-level keys of the params tree, ``detector`` and
``depth``), so training both networks together gives each the same updates as training it alone
on the same batches.

With ``ema_decay`` > 0 the optimiser state also holds an exponential moving average of the
parameters (:func:`params_ema`, Polyak averaging as RT-DETR and the YOLO trainers keep it), which
validation, ``bin/evaluate``, ``bin/predict`` and another run's ``train.init_<network>`` use in
place of the last step's parameters (:func:`inference_params`; ``config.eval.use_ema=False``
scores the raw ones).
"""

from __future__ import annotations

import logging
import re
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from transpose_jax.config import ConfigError

log = logging.getLogger(__name__)

SCHEDULES = ("cosine", "step", "constant")


def param_path(path: tuple[Any, ...]) -> str:
    """``"a/b/c"`` for a pytree key path of dict keys (the names the patterns are matched to)."""
    parts = []
    for k in path:
        if isinstance(k, jax.tree_util.DictKey):
            parts.append(str(k.key))
        elif isinstance(k, jax.tree_util.GetAttrKey):
            parts.append(k.name)
        elif isinstance(k, jax.tree_util.SequenceKey):
            parts.append(str(k.idx))
        else:
            parts.append(str(k))
    return "/".join(parts)


def parameter_labels(
    params: Any, *, backbone_patterns: Sequence[str], frozen_patterns: Sequence[str]
) -> Any:
    """The label (``default`` | ``backbone`` | ``frozen``) of every leaf of ``params``.

    Args:
      params: a pytree of arrays (nested dicts, as flax makes them).
      backbone_patterns: regexes (``config.optimizer.backbone_patterns``); searched in the path.
      frozen_patterns: regexes (``config.optimizer.frozen_patterns``); take precedence.
    Returns:
      A pytree of strings with the structure of ``params``.
    Raises:
      ConfigError: a pattern is not a valid regex or matches no parameter (a typo would silently
        train, or freeze, the wrong thing); the message lists some parameter names.
    """
    paths = [param_path(p) for p, _ in jax.tree_util.tree_flatten_with_path(params)[0]]
    compiled = {}
    fields = (("frozen_patterns", frozen_patterns), ("backbone_patterns", backbone_patterns))
    for field, patterns in fields:
        for pat in patterns:
            try:
                rx = re.compile(pat)
            except re.error as e:
                raise ConfigError(f"config.optimizer.{field}: invalid regex {pat!r}: {e}") from None
            if not any(rx.search(p) for p in paths):
                sample = ", ".join(sorted({"/".join(p.split("/")[:3]) for p in paths})[:12])
                raise ConfigError(
                    f"config.optimizer.{field}: pattern {pat!r} matches no parameter "
                    f"(parameter names start like: {sample})"
                )
            compiled.setdefault(field, []).append(rx)

    def label(path: tuple[Any, ...], _: Any) -> str:
        name = param_path(path)
        if any(rx.search(name) for rx in compiled.get("frozen_patterns", [])):
            return "frozen"
        if any(rx.search(name) for rx in compiled.get("backbone_patterns", [])):
            return "backbone"
        return "default"

    return jax.tree_util.tree_map_with_path(label, params)


def learning_rate_schedule(cfg: Mapping[str, Any], total_steps: int) -> optax.Schedule:
    """Linear warmup from 0 to ``lr`` over ``warmup_steps``, then the ``schedule`` decay.

    - ``cosine``: cosine decay from ``lr`` to 0 at ``total_steps``;
    - ``step``: ``lr`` until ``decay_at * total_steps``, then ``lr * decay_factor`` (DETR's drop),
      at the earliest one step after the warmup (:func:`check_step_decay` refuses a run that
      would train on that);
    - ``constant``: ``lr``.

    Args:
      cfg: ``config.optimizer`` as a dict (keys ``lr``, ``warmup_steps``, ``schedule``,
        ``decay_factor``, ``decay_at``).
      total_steps: ``config.train.steps``; 0 (a run that only assembles networks trained
        elsewhere, ``train.init_*``) gets a learning rate of 0 whatever the warmup. A warmup of
        ``total_steps`` or more is the ramp alone, which the run ends before it peaks (so a
        stopped run calibrates at any step it saved, README).
    Raises:
      ConfigError: an unknown ``schedule``, a negative ``train.steps`` or ``warmup_steps``.
    """
    lr, warmup = float(cfg["lr"]), int(cfg["warmup_steps"])
    kind = cfg["schedule"]
    if kind not in SCHEDULES:
        raise ConfigError(
            f"config.optimizer.schedule: {kind!r} is not one of {', '.join(SCHEDULES)}"
        )
    if total_steps < 0:
        raise ConfigError(f"config.train.steps must be >= 0, got {total_steps}")
    if total_steps == 0:  # a run that takes no step (networks assembled from other runs)
        return optax.constant_schedule(0.0)
    if warmup < 0:
        raise ConfigError(f"config.optimizer.warmup_steps must be >= 0, got {warmup}")
    if warmup >= total_steps:  # the ramp outlasts the run (bin/train warns when it trains)
        return optax.linear_schedule(0.0, lr, warmup)
    decay_steps = total_steps - warmup
    if kind == "cosine":
        main = optax.cosine_decay_schedule(lr, decay_steps)
    elif kind == "step":
        boundary = max(1, round(float(cfg["decay_at"]) * total_steps) - warmup)
        main = optax.piecewise_constant_schedule(lr, {boundary: float(cfg["decay_factor"])})
    else:
        main = optax.constant_schedule(lr)
    if warmup == 0:
        return main
    return optax.join_schedules([optax.linear_schedule(0.0, lr, warmup), main], [warmup])


def check_step_decay(cfg: Mapping[str, Any], total_steps: int) -> None:
    """Refuse to train a ``step`` schedule whose drop, ``round(decay_at * total_steps)``, is not
    after the warmup of a run longer than it (:func:`learning_rate_schedule` would drop the lr
    one step after its peak); warn where it falls past the last step (no drop). ``bin/train``
    checks runs that train; a stopped run calibrated at its step (``--config.train.steps=S``,
    README) builds that schedule without training on it.

    Raises:
      ConfigError: naming ``optimizer.decay_at``, ``train.steps`` and ``optimizer.warmup_steps``.
    """
    warmup, decay_at = int(cfg["warmup_steps"]), float(cfg["decay_at"])
    drop = round(decay_at * total_steps)
    if cfg["schedule"] == "step" and warmup < total_steps and drop <= warmup:
        raise ConfigError(
            f"config.optimizer.decay_at={decay_at} of config.train.steps={total_steps} decays at "
            f"step {drop}, not after config.optimizer.warmup_steps={warmup}: the lr would drop "
            "as soon as it peaks; raise decay_at or lower warmup_steps"
        )
    if cfg["schedule"] == "step" and warmup < total_steps and drop >= total_steps:
        log.warning(
            "config.optimizer.decay_at=%s of config.train.steps=%d decays at step %d, past the "
            "run's steps 0-%d: the lr never drops (a smoke run; else lower decay_at)",
            decay_at, total_steps, drop, total_steps - 1,
        )  # fmt: skip


def clip_by_global_norm_per_network(max_norm: float) -> optax.GradientTransformation:
    """Global-norm clipping applied to each top-level entry of the updates separately."""

    def init(params: Any) -> optax.EmptyState:
        del params
        return optax.EmptyState()

    def update(updates: Any, state: Any, params: Any = None) -> tuple[Any, Any]:
        del params
        out = {}
        for key, sub in updates.items():
            norm = optax.tree.norm(sub)
            scale = jnp.minimum(1.0, max_norm / jnp.maximum(norm, 1e-12))
            out[key] = jax.tree.map(lambda g, s=scale: (g * s).astype(g.dtype), sub)
        return out, state

    return optax.GradientTransformation(init, update)


class ParamsEmaState(NamedTuple):
    """:func:`params_ema`'s state: ``count`` (int32, updates averaged) and ``params_ema`` (the
    averaged parameters, the params tree's structure and dtypes)."""

    count: jax.Array
    params_ema: Any


def params_ema(decay: float) -> optax.GradientTransformation:
    """An exponential moving average of the parameters after each update; updates pass unchanged.

    ``ema_n = d_n · ema_{n-1} + (1 − d_n) · θ_n`` with ``θ_n = θ_{n-1} + u_n`` (the parameters the
    update makes), ``d_n = min(decay, (1 + n) / (10 + n))`` (the warm-up of TensorFlow's
    ``ExponentialMovingAverage``: early averages forget the initialisation fast) and
    ``ema_0 = θ_0``. It reads the final updates, so it goes last in a chain.

    Args:
      decay: in (0, 1); about ``1 / (1 − decay)`` recent steps carry the average.
    """
    if not 0.0 < decay < 1.0:
        raise ConfigError(f"config.optimizer.ema_decay must be in (0, 1) to average, got {decay}")

    def init(params: Any) -> ParamsEmaState:
        return ParamsEmaState(jnp.zeros((), jnp.int32), jax.tree.map(jnp.array, params))

    def update(updates: Any, state: ParamsEmaState, params: Any = None) -> tuple[Any, Any]:
        if params is None:
            raise ValueError("params_ema needs the parameters: tx.update(updates, state, params)")
        count = state.count + 1
        n = count.astype(jnp.float32)
        d = jnp.minimum(decay, (1.0 + n) / (10.0 + n))
        new = optax.apply_updates(params, updates)
        # e + (1 − d)(p − e): exact where p == e (a frozen parameter stays bit-identical)
        ema = jax.tree.map(
            lambda e, p: (e + (1.0 - d) * (p - e)).astype(e.dtype), state.params_ema, new
        )
        return updates, ParamsEmaState(count, ema)

    return optax.GradientTransformation(init, update)


def _ema_state(opt_state: Any) -> ParamsEmaState | None:
    found = [
        s
        for s in jax.tree.leaves(opt_state, is_leaf=lambda x: isinstance(x, ParamsEmaState))
        if isinstance(s, ParamsEmaState)
    ]
    return found[0] if found else None


def inference_params(opt_state: Any, params: Any, *, use_ema: bool = True) -> Any:
    """The parameters to predict with: :func:`params_ema`'s average where ``opt_state`` holds
    one (``config.optimizer.ema_decay`` > 0) and ``use_ema``, else ``params``."""
    ema = _ema_state(opt_state)
    return ema.params_ema if use_ema and ema is not None else params


def restart_params_ema(opt_state: Any, params: Any) -> Any:
    """``opt_state`` with its average (if any) started again at a copy of ``params`` (its own
    buffers: a train step donates both): weights loaded into a fresh state after the optimiser
    was initialised (``train.init_<network>``)."""
    return jax.tree.map(
        lambda s: (
            s._replace(params_ema=jax.tree.map(jnp.copy, params))
            if isinstance(s, ParamsEmaState)
            else s
        ),
        opt_state,
        is_leaf=lambda x: isinstance(x, ParamsEmaState),
    )


def make_optimizer(
    cfg: Mapping[str, Any], params: Any, total_steps: int
) -> tuple[optax.GradientTransformation, Any, optax.Schedule]:
    """The AdamW optimiser of ``config.optimizer`` for ``params``.

    Args:
      cfg: ``config.optimizer.to_dict()``.
      params: ``{"detector": ..., "depth": ...}`` (either or both), as the train state holds them.
      total_steps: ``config.train.steps`` (the schedule's length).
    Returns:
      (optimizer, labels, schedule): ``labels`` has the structure of ``params`` (see module doc);
      ``schedule(step)`` is the base learning rate (the backbone gets ``backbone_lr_mult`` of it).
    """
    labels = parameter_labels(
        params,
        backbone_patterns=tuple(cfg["backbone_patterns"]),
        frozen_patterns=tuple(cfg["frozen_patterns"]),
    )
    for network, tree in labels.items():
        if all(lab == "frozen" for lab in jax.tree.leaves(tree)):
            raise ConfigError(
                f"config.optimizer.frozen_patterns={list(cfg['frozen_patterns'])!r} freeze every "
                f"parameter of the {network} network, which would then not train at all; narrow "
                "the patterns (or train another config.train.stage)"
            )
    schedule = learning_rate_schedule(cfg, total_steps)
    mult = float(cfg["backbone_lr_mult"])
    wd = float(cfg["weight_decay"])

    def backbone_schedule(step: jax.Array) -> jax.Array:
        return schedule(step) * mult

    groups = {
        "default": optax.adamw(schedule, weight_decay=wd),
        "backbone": optax.adamw(backbone_schedule, weight_decay=wd),
        "frozen": optax.set_to_zero(),
    }
    present = set(jax.tree.leaves(labels))
    frozen_mask = jax.tree.map(lambda lab: lab == "frozen", labels)
    chain = [optax.masked(optax.set_to_zero(), frozen_mask)]  # frozen grads out of the norm
    if float(cfg["clip_norm"]) > 0:
        chain.append(clip_by_global_norm_per_network(float(cfg["clip_norm"])))
    chain.append(optax.multi_transform({k: v for k, v in groups.items() if k in present}, labels))
    if float(cfg["ema_decay"]) > 0:
        chain.append(params_ema(float(cfg["ema_decay"])))
    return optax.chain(*chain), labels, schedule
