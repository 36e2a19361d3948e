"""Bipartite matching of predictions to ground truth (TransPose §III-B, eq. 1–2; DETR's matcher).

The cost is computed in JAX (:func:`match_cost`); the assignment that minimises it is solved either
on the host by ``scipy.optimize.linear_sum_assignment`` through :func:`jax.pure_callback`
(``backend="scipy"``, the default) or on the device by ``optax.assignment.hungarian_algorithm``
(``backend="jax"``). Both run inside ``jit`` and under ``vmap``, return fixed-shape int32 arrays and
carry no gradient: the assignment is a constant for the loss (eq. 3).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from types import MappingProxyType

import jax
import jax.numpy as jnp
import numpy as np
import optax
import scipy.optimize
from jax.typing import ArrayLike

from transpose_jax import boxes as box_ops

#: Matcher section of the config: the cost weights of :func:`match_cost` (DETR's 1 / 5 / 2; the pose
#: term is off by default) and the assignment backend of :func:`hungarian_match`.
DEFAULT_MATCHER: Mapping[str, float | str] = MappingProxyType(
    {"cost_class": 1.0, "cost_bbox": 5.0, "cost_giou": 2.0, "cost_pose": 0.0, "backend": "scipy"}
)
COST_WEIGHT_KEYS = ("cost_class", "cost_bbox", "cost_giou", "cost_pose")
BACKENDS = ("scipy", "jax")

#: Cost of a padded target and replacement for NaN / inf entries: large, but finite so every solver
#: accepts it (a padded column is never preferred over a real one).
PAD_COST = 1e6


def _cost_weights(weights: Mapping[str, float]) -> dict[str, float]:
    unknown = sorted(set(weights) - set(COST_WEIGHT_KEYS))
    if unknown:
        raise ValueError(
            f"matching.match_cost: unknown cost weight(s) {', '.join(unknown)}; "
            f"valid: {', '.join(COST_WEIGHT_KEYS)}"
        )
    out = {k: weights.get(k, DEFAULT_MATCHER[k]) for k in COST_WEIGHT_KEYS}
    for k, v in out.items():
        if isinstance(v, jax.Array):  # computed in JAX (perhaps traced): the caller's to check
            continue
        number = isinstance(v, int | float | np.number) and not isinstance(v, bool)
        if not number or not math.isfinite(v):
            # a NaN weight makes every cost NaN, hence PAD_COST: an arbitrary matching
            raise ValueError(
                f"matching.match_cost: cost weight {k}={v!r} (config.matcher.{k}) must be a "
                "finite number"
            )
    return out


def _require(d: Mapping[str, ArrayLike], keys: tuple[str, ...], what: str) -> None:
    missing = [k for k in keys if k not in d]
    if missing:
        raise KeyError(f"matching.match_cost: {what} lacks {', '.join(missing)} (has {sorted(d)})")


def _is_zero(w: float | jax.Array) -> bool:
    return isinstance(w, int | float | np.number) and w == 0


def match_cost(
    outputs: Mapping[str, ArrayLike],
    targets: Mapping[str, ArrayLike],
    *,
    weights: Mapping[str, float],
) -> jnp.ndarray:
    """Matching cost between every query and every target (TransPose eq. 2, DETR's matcher).

    ``C[b, q, m] = cost_class · (−p̂_q(c_m)) + cost_bbox · ‖b̂_q − b_m‖₁
    + cost_giou · (−GIoU(b̂_q, b_m)) + cost_pose · (‖t̂_q − t_m‖₂ + ‖R̂_q − R_m‖_F / (2√2))``,
    with ``R̂_q`` query q's rotation of class ``c_m`` where the head gives one per class

    Boxes are normalised cxcywh (the L1 is over the four coordinates); ``‖R̂ − R‖_F / (2√2)`` is
    ``sin(θ/2)`` of the rotation angle θ between the two, in [0, 1] (it ignores object symmetry:
    the optional pose term is a tie-breaker, off by default). Padded targets (``valid`` False) cost
    :data:`PAD_COST`; NaN and ±inf entries are replaced by ±:data:`PAD_COST`.

    Args:
      outputs: ``logits [..., Q, C+1]``, ``boxes [..., Q, 4]``; ``R [..., Q, 3, 3]`` and
        ``t [..., Q, 3]`` (m) only when ``cost_pose`` is not 0. With ``R_classes
        [..., Q, C, 3, 3]`` (one rotation per class, ``TransPose(rotation_per_class=True)``) the
        pose cost reads each target's class's rotation instead of ``R``.
      targets: ``labels int [..., M]`` (0..C−1), ``boxes [..., M, 4]``, ``valid bool [..., M]``;
        ``R``, ``t`` as above when ``cost_pose`` is not 0.
      weights: any of ``cost_class``, ``cost_bbox``, ``cost_giou``, ``cost_pose`` (missing ones take
        :data:`DEFAULT_MATCHER`'s values), each a finite number (or a JAX array); other keys, and
        a NaN, inf or non-number, raise ``ValueError`` naming the key.
    Returns:
      ``[..., Q, M]`` float cost, finite everywhere.
    """
    w = _cost_weights(weights)
    _require(outputs, ("logits", "boxes"), "outputs")
    _require(targets, ("labels", "boxes", "valid"), "targets")
    logits = jnp.asarray(outputs["logits"])
    pred_boxes = jnp.asarray(outputs["boxes"])
    labels = jnp.asarray(targets["labels"])
    gt_boxes = jnp.asarray(targets["boxes"])
    valid = jnp.asarray(targets["valid"], bool)
    num_classes = logits.shape[-1] - 1
    num_queries, num_targets = logits.shape[-2], labels.shape[-1]
    if pred_boxes.shape[-2:] != (num_queries, 4) or gt_boxes.shape[-2:] != (num_targets, 4):
        raise ValueError(
            f"matching.match_cost: outputs.boxes {pred_boxes.shape} / targets.boxes "
            f"{gt_boxes.shape} must be [..., Q={num_queries}, 4] / [..., M={num_targets}, 4]"
        )

    prob = jax.nn.softmax(logits, axis=-1)  # [..., Q, C+1]
    label_idx = jnp.clip(labels, 0, num_classes - 1)[..., None, :]  # [..., 1, M]
    label_idx = jnp.broadcast_to(label_idx, (*prob.shape[:-1], num_targets))
    cost = -w["cost_class"] * jnp.take_along_axis(prob, label_idx, axis=-1)
    cost = cost + w["cost_bbox"] * jnp.abs(
        pred_boxes[..., :, None, :] - gt_boxes[..., None, :, :]
    ).sum(-1)
    giou = box_ops.generalized_box_iou(
        box_ops.cxcywh_to_xyxy(pred_boxes), box_ops.cxcywh_to_xyxy(gt_boxes)
    )
    cost = cost - w["cost_giou"] * giou
    if not _is_zero(w["cost_pose"]):
        _require(outputs, ("R", "t"), "outputs (cost_pose != 0)")
        _require(targets, ("R", "t"), "targets (cost_pose != 0)")
        t_pred, t_gt = jnp.asarray(outputs["t"]), jnp.asarray(targets["t"])
        R_gt = jnp.asarray(targets["R"])
        if "R_classes" in outputs:  # one rotation per class: each target's class's  [..., Q, M]
            R_pairs = jnp.take_along_axis(
                jnp.asarray(outputs["R_classes"]), label_idx[..., None, None], axis=-3
            )
        else:
            R_pairs = jnp.asarray(outputs["R"])[..., :, None, :, :]
        trans = jnp.linalg.norm(t_pred[..., :, None, :] - t_gt[..., None, :, :], axis=-1)
        rot = jnp.sqrt(jnp.square(R_pairs - R_gt[..., None, :, :, :]).sum((-2, -1))) / (
            2 * math.sqrt(2)
        )
        cost = cost + w["cost_pose"] * (trans + rot)
    cost = jnp.where(jnp.isnan(cost), PAD_COST, jnp.clip(cost, -PAD_COST, PAD_COST))
    return jnp.where(valid[..., None, :], cost, PAD_COST)


def _scipy_assign(cost: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Host side of the callback: ``cost [..., Q, M]``, ``valid [..., M]`` -> int32 ``[..., M]``."""
    cost, valid = np.asarray(cost, np.float64), np.asarray(valid, bool)
    lead, (num_queries, num_targets) = cost.shape[:-2], cost.shape[-2:]
    n = math.prod(lead)
    flat_cost = cost.reshape(n, num_queries, num_targets)
    flat_valid = valid.reshape(n, num_targets)
    out = np.full(flat_valid.shape, -1, np.int32)
    for b in range(flat_cost.shape[0]):
        cols = np.flatnonzero(flat_valid[b])
        if cols.size == 0 or num_queries == 0:
            continue
        rows, sub = scipy.optimize.linear_sum_assignment(flat_cost[b][:, cols])
        out[b, cols[sub]] = rows
    return out.reshape(*lead, num_targets)


def _jax_assign(cost: jnp.ndarray, valid: jnp.ndarray) -> jnp.ndarray:
    """One image on the device: ``cost [Q, M]``, ``valid [M]`` -> int32 ``[M]``.

    The solver sees finite costs on the scale of the real ones (its float32 potentials keep their
    precision): padded columns cost the largest real cost + 1 (with Q ≥ M their constant cost
    cannot change which queries the real targets get, with Q < M they lose to every real entry);
    entries at :data:`PAD_COST` in real columns (NaN / inf, queries ruled out by the caller) cost
    more than any assignment of real entries, ``max + 1 + min(Q, M)·(max − min)``, so one is taken
    only where no assignment avoids it (with Q < M a padded column is preferred to it, and that
    target stays −1).
    """
    num_queries, num_targets = cost.shape
    real = valid[None, :] & (cost < PAD_COST)
    real_max = jnp.max(jnp.where(real, cost, -jnp.inf), initial=-jnp.inf)
    real_min = jnp.min(jnp.where(real, cost, jnp.inf), initial=jnp.inf)
    any_real = jnp.isfinite(real_max)
    padded = jnp.where(any_real, real_max + 1, 0.0)
    excluded = padded + min(num_queries, num_targets) * jnp.where(
        any_real, real_max - real_min, 0.0
    )
    filled = jnp.where(real, cost, jnp.where(valid[None, :], excluded, padded))
    rows, cols = optax.assignment.hungarian_algorithm(filled)
    out = jnp.full(num_targets, -1, jnp.int32).at[cols].set(rows.astype(jnp.int32))
    return jnp.where(valid, out, -1)


def hungarian_match(cost: ArrayLike, valid: ArrayLike, *, backend: str = "scipy") -> jnp.ndarray:
    """Optimal one-to-one assignment of queries to real targets (TransPose eq. 1).

    Minimises ``Σ_m cost[q(m), m]`` over the real targets. ``backend="scipy"`` solves each image
    on the host with ``scipy.optimize.linear_sum_assignment`` through ``jax.pure_callback``
    (``vmap_method="broadcast_all"``: a vmapped call reaches the host as one batched call, the
    fastest of the vmap methods on these machines, see PERF-NOTES.md); ``backend="jax"`` runs
    ``optax.assignment.hungarian_algorithm`` on the device. Both give the same (minimal) total cost,
    taking an entry at :data:`PAD_COST` only where no assignment avoids it (with Q < M the jax
    backend leaves such a target −1 instead where a padded column is free); with ties they may pick
    different queries. The cost is wrapped in ``stop_gradient``.

    Args:
      cost: ``[..., Q, M]`` (e.g. ``[B, Q, M]`` from :func:`match_cost`); NaN / inf are replaced by
        :data:`PAD_COST` first.
      valid: ``bool [..., M]``, True for real targets.
      backend: ``"scipy"`` or ``"jax"``.
    Returns:
      int32 ``[..., M]``: the query matched to each target, −1 for padded targets (and for real
      targets left over when an image has more real targets than queries).
    """
    if backend not in BACKENDS:
        raise ValueError(
            f"matching.hungarian_match: unknown backend {backend!r}; valid: {', '.join(BACKENDS)}"
        )
    cost = jax.lax.stop_gradient(jnp.asarray(cost))
    if cost.ndim < 2:
        raise ValueError(f"matching.hungarian_match: cost must be [..., Q, M], got {cost.shape}")
    lead, num_targets = cost.shape[:-2], cost.shape[-1]
    valid = jnp.asarray(valid, bool)
    if valid.shape[-1:] != (num_targets,):
        raise ValueError(
            f"matching.hungarian_match: valid {valid.shape} must be [..., M={num_targets}] "
            f"for cost {cost.shape}"
        )
    valid = jnp.broadcast_to(valid, (*lead, num_targets))
    cost = jnp.where(jnp.isnan(cost), PAD_COST, jnp.clip(cost, -PAD_COST, PAD_COST))
    if backend == "scipy":
        out_type = jax.ShapeDtypeStruct((*lead, num_targets), jnp.int32)
        return jax.pure_callback(_scipy_assign, out_type, cost, valid, vmap_method="broadcast_all")
    n = math.prod(lead)
    flat = jax.vmap(_jax_assign)(cost.reshape(n, *cost.shape[-2:]), valid.reshape(n, num_targets))
    return flat.reshape(*lead, num_targets)
