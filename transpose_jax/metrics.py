"""Pose and depth metrics: ADD, ADD-S, the YCB-Video AUC, <0.1d accuracy and the Eigen depth errors.

Pose errors (TransPose, arXiv 2307.05561, §IV; Hinterstoisser et al. 2012; PoseCNN, Xiang et al.
2018), for model points ``x`` (metres) and poses ``x_cam = R @ x + t``:

- ADD = mean_i ‖(R x_i + t) − (R̂ x_i + t̂)‖ (the same model point under both poses);
- ADD-S = mean_i min_j ‖(R x_i + t) − (R̂ x_j + t̂)‖: for every ground-truth point the nearest
  predicted point, exact (no approximate search), as bop_toolkit's ``adi``;
- ADD(-S): ADD-S for the symmetric classes, ADD for the others.

ADD-S is computed in the predicted model frame: ``q_i = R̂ᵀ (R x_i + t − t̂)`` and
``ADD-S = mean_i min_j ‖q_i − x_j‖``. A rotation preserves distances, so this equals the
camera-frame definition, and the reference cloud ``x`` is then the same for every pose (one search
structure per model). The distances use per-coordinate differences ``Σ_c (q_c − x_c)²`` — the
``‖a‖² + ‖b‖² − 2 a·b`` matmul form loses ~1e-7 m to cancellation (../shared/PERF-NOTES.md).

:func:`add`, :func:`add_s`, :func:`add_or_add_s`, :func:`rotation_error`,
:func:`translation_error` and :func:`depth_errors` are pure JAX, batch over leading axes and are
jit- and vmap-safe. :func:`add_s_batch` is the evaluator over many poses: it picks the faster exact
backend for the device (see its docstring). :func:`pose_auc` and :func:`accuracy_below` reduce a
list of errors on the host; :func:`class_mean_auc_interval` gives a bootstrap interval of the
class-mean AUC, the size of the sampling noise of a test split.
"""

from __future__ import annotations

import math
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
from jax.typing import ArrayLike
from scipy.spatial import cKDTree

__all__ = [
    "DEPTH_CROPS",
    "accuracy_below",
    "add",
    "add_or_add_s",
    "add_s",
    "add_s_batch",
    "class_mean_auc_interval",
    "default_add_s_backend",
    "depth_errors",
    "pose_auc",
    "rotation_error",
    "translation_error",
]

# KITTI evaluation crops as fractions (top, bottom, left, right) of the ground-truth image size:
# Garg et al. 2016 and Eigen et al. 2014 (the fractions used by monodepth / monodepth2).
DEPTH_CROPS: dict[str, tuple[float, float, float, float]] = {
    "garg": (0.40810811, 0.99189189, 0.03594771, 0.96405229),
    "eigen": (0.3324324, 0.91351351, 0.0359477, 0.96405229),
}

Backend = Literal["auto", "jax", "kdtree"]


def _check_pose(R: jnp.ndarray, t: jnp.ndarray, name: str) -> None:
    if R.shape[-2:] != (3, 3) or t.shape[-1:] != (3,):
        raise ValueError(
            f"metrics: {name} pose needs R[..., 3, 3] and t[..., 3], got R{R.shape} t{t.shape}"
        )


def _check_points(points: jnp.ndarray) -> None:
    if points.ndim < 2 or points.shape[-1] != 3:
        raise ValueError(f"metrics: points must be [..., P, 3] metres, got shape {points.shape}")


def add(
    R_gt: ArrayLike, t_gt: ArrayLike, R_pred: ArrayLike, t_pred: ArrayLike, points: ArrayLike
) -> jnp.ndarray:
    """ADD: mean distance between the model points under the two poses.

    Args:
      R_gt, R_pred: ``[..., 3, 3]`` rotations; t_gt, t_pred: ``[..., 3]`` translations (m).
      points: ``[P, 3]`` or ``[..., P, 3]`` model points (m), broadcasting with the poses.
    Returns:
      ``[...]`` ADD in metres. Computed as ``‖(R − R̂) x + (t − t̂)‖``, which avoids cancelling
      two camera-frame positions ~1 m from the camera.
    """
    R_gt, t_gt, R_pred, t_pred = map(jnp.asarray, (R_gt, t_gt, R_pred, t_pred))
    points = jnp.asarray(points)
    _check_pose(R_gt, t_gt, "ground-truth")
    _check_pose(R_pred, t_pred, "predicted")
    _check_points(points)
    diff = jnp.einsum("...ij,...pj->...pi", R_gt - R_pred, points) + (t_gt - t_pred)[..., None, :]
    return jnp.mean(jnp.linalg.norm(diff, axis=-1), axis=-1)


def _in_pred_frame(R_gt, t_gt, R_pred, t_pred, points) -> jnp.ndarray:
    """Ground-truth points in the predicted model frame, ``R̂ᵀ (R x + t − t̂)``: ``[..., P, 3]``."""
    R_rel = jnp.einsum("...ji,...jk->...ik", R_pred, R_gt)
    t_rel = jnp.einsum("...ji,...j->...i", R_pred, t_gt - t_pred)
    return jnp.einsum("...ij,...pj->...pi", R_rel, points) + t_rel[..., None, :]


def _nearest_sq(queries: jnp.ndarray, ref: jnp.ndarray) -> jnp.ndarray:
    """Exact squared distance from each query ``[..., Q, 3]`` to its nearest ``ref [..., P, 3]``.

    Laid out as ``[..., P, Q]`` and reduced over P (the query axis stays minor): the fastest
    exact form measured on XLA:CPU, and one fused reduction on GPU (nothing [P, Q] is stored).
    """
    d2 = (
        (ref[..., :, None, 0] - queries[..., None, :, 0]) ** 2
        + (ref[..., :, None, 1] - queries[..., None, :, 1]) ** 2
        + (ref[..., :, None, 2] - queries[..., None, :, 2]) ** 2
    )
    return jnp.min(d2, axis=-2)


def add_s(
    R_gt: ArrayLike,
    t_gt: ArrayLike,
    R_pred: ArrayLike,
    t_pred: ArrayLike,
    points: ArrayLike,
    *,
    chunk: int = 1024,
) -> jnp.ndarray:
    """ADD-S: mean over ground-truth points of the distance to the nearest predicted point (exact).

    Brute force over all point pairs, in the predicted model frame (module docstring), with the
    ground-truth points taken ``chunk`` at a time (``lax.map``) so that at most
    ``batch × chunk × P`` distances exist at once whatever fusion the backend does.

    Args:
      R_gt, R_pred: ``[..., 3, 3]`` rotations; t_gt, t_pred: ``[..., 3]`` translations (m).
      points: ``[P, 3]`` or ``[..., P, 3]`` model points (m), broadcasting with the poses.
      chunk: ground-truth points per step (static).
    Returns:
      ``[...]`` ADD-S in metres.
    """
    R_gt, t_gt, R_pred, t_pred = map(jnp.asarray, (R_gt, t_gt, R_pred, t_pred))
    points = jnp.asarray(points)
    _check_pose(R_gt, t_gt, "ground-truth")
    _check_pose(R_pred, t_pred, "predicted")
    _check_points(points)
    if chunk < 1:
        raise ValueError(f"metrics.add_s: chunk must be >= 1, got {chunk}")
    q = _in_pred_frame(R_gt, t_gt, R_pred, t_pred, points)  # [..., P, 3]
    num = q.shape[-2]
    if num <= chunk:
        d2 = _nearest_sq(q, points)
    else:
        n_chunks = -(-num // chunk)
        pad = n_chunks * chunk - num
        # Padding repeats the first point; its distances are dropped below.
        q = jnp.concatenate([q, jnp.broadcast_to(q[..., :1, :], (*q.shape[:-2], pad, 3))], -2)
        q = jnp.moveaxis(q.reshape(*q.shape[:-2], n_chunks, chunk, 3), -3, 0)
        d2 = jax.lax.map(lambda qc: _nearest_sq(qc, points), q)  # [n_chunks, ..., chunk]
        d2 = jnp.moveaxis(d2, 0, -2).reshape(*d2.shape[1:-1], n_chunks * chunk)[..., :num]
    return jnp.mean(jnp.sqrt(d2), axis=-1)


def add_or_add_s(
    R_gt: ArrayLike,
    t_gt: ArrayLike,
    R_pred: ArrayLike,
    t_pred: ArrayLike,
    points: ArrayLike,
    symmetric: ArrayLike,
    *,
    chunk: int = 1024,
) -> jnp.ndarray:
    """ADD(-S): :func:`add_s` where ``symmetric`` (bool ``[...]``) is true, else :func:`add`.

    Poses ``R_* [..., 3, 3]``, ``t_* [..., 3]`` (m), model ``points [P, 3]`` (m); the errors are
    ``[...]`` metres.

    Both are evaluated (jit/vmap-safe select); for large evaluations use :func:`add` and
    :func:`add_s_batch` and select on the host.
    """
    sym = jnp.asarray(symmetric, dtype=bool)
    return jnp.where(
        sym,
        add_s(R_gt, t_gt, R_pred, t_pred, points, chunk=chunk),
        add(R_gt, t_gt, R_pred, t_pred, points),
    )


def default_add_s_backend() -> str:
    """The exact ADD-S backend :func:`add_s_batch` uses for ``backend="auto"`` on this device.

    ``"kdtree"`` (scipy on the host) when JAX runs on CPU, ``"jax"`` (brute force) on GPU/TPU.
    Measured with benchmarks/bench_metrics.py on 2 CPU cores: one cKDTree per model queried with
    every pose's points is ≈ 3× faster than the XLA:CPU brute force and ≈ 1.4–2× faster than a
    cKDTree per pose (bop_toolkit). On an accelerator the brute force is one fused reduction of
    ``P²`` independent distances per pose, the work a GPU is built for, with no host round trip.
    """
    return "kdtree" if jax.default_backend() == "cpu" else "jax"


@jax.jit
def _add_s_padded(R_gt, t_gt, R_pred, t_pred, points):
    return add_s(R_gt, t_gt, R_pred, t_pred, points)


def add_s_batch(
    R_gt: ArrayLike,
    t_gt: ArrayLike,
    R_pred: ArrayLike,
    t_pred: ArrayLike,
    points: ArrayLike,
    labels: ArrayLike | None = None,
    *,
    backend: Backend = "auto",
    batch_size: int = 256,
) -> np.ndarray:
    """Exact ADD-S of many poses with the faster backend for the device (host-side evaluator).

    Args:
      R_gt, R_pred: ``[N, 3, 3]``; t_gt, t_pred: ``[N, 3]`` (m).
      points: ``[P, 3]`` one model for all poses, or ``[C, P, 3]`` with ``labels``.
      labels: int ``[N]`` class of each pose (required with ``[C, P, 3]`` points).
      backend: ``"kdtree"``: one scipy cKDTree per model over the model points, queried with every
        pose's ground-truth points mapped into the predicted frame (float64, all cores);
        ``"jax"``: :func:`add_s` jitted over fixed blocks of ``batch_size`` poses (the last block
        padded, so one compile per point count); ``"auto"``: :func:`default_add_s_backend`.
    Returns:
      ``float64 [N]`` ADD-S in metres (not jit-safe: this is the evaluation loop, not a kernel).
    """
    R_gt, t_gt, R_pred, t_pred = (np.asarray(a) for a in (R_gt, t_gt, R_pred, t_pred))
    points = np.asarray(points)
    if R_gt.ndim != 3 or R_gt.shape[1:] != (3, 3) or R_pred.shape != R_gt.shape:
        raise ValueError(
            f"metrics.add_s_batch: R_gt and R_pred must both be [N, 3, 3], got {R_gt.shape} "
            f"and {R_pred.shape}"
        )
    n = R_gt.shape[0]
    if t_gt.shape != (n, 3) or t_pred.shape != (n, 3):
        raise ValueError(
            f"metrics.add_s_batch: t_gt and t_pred must be [{n}, 3], got {t_gt.shape} and "
            f"{t_pred.shape}"
        )
    if points.ndim == 2 and points.shape[1] == 3:
        models = points[None]
        labels_np = np.zeros(n, dtype=np.int64)
    elif points.ndim == 3 and points.shape[2] == 3:
        if labels is None:
            raise ValueError("metrics.add_s_batch: points [C, P, 3] needs labels [N]")
        models = points
        labels_np = np.asarray(labels).astype(np.int64)
        if labels_np.shape != (n,):
            raise ValueError(f"metrics.add_s_batch: labels must be [{n}], got {labels_np.shape}")
        if n and (labels_np.min() < 0 or labels_np.max() >= len(models)):
            raise ValueError(
                f"metrics.add_s_batch: labels must lie in [0, {len(models)}), got "
                f"[{labels_np.min()}, {labels_np.max()}]"
            )
    else:
        raise ValueError(
            f"metrics.add_s_batch: points must be [P, 3] or [C, P, 3], got {points.shape}"
        )
    if backend == "auto":
        backend = default_add_s_backend()
    if backend not in ("jax", "kdtree"):
        raise ValueError(
            f"metrics.add_s_batch: backend must be 'auto', 'jax' or 'kdtree', got {backend!r}"
        )
    out = np.zeros(n, dtype=np.float64)
    for c in np.unique(labels_np):
        sel = np.nonzero(labels_np == c)[0]
        args = (R_gt[sel], t_gt[sel], R_pred[sel], t_pred[sel], models[c])
        out[sel] = _add_s_kdtree(*args) if backend == "kdtree" else _add_s_jax(*args, batch_size)
    return out


def _add_s_kdtree(R_gt, t_gt, R_pred, t_pred, points) -> np.ndarray:
    pts = points.astype(np.float64)
    R_rel = np.einsum("nji,njk->nik", R_pred, R_gt, dtype=np.float64)
    t_rel = np.einsum("nji,nj->ni", R_pred, t_gt - t_pred, dtype=np.float64)
    q = np.einsum("nij,pj->npi", R_rel, pts) + t_rel[:, None, :]
    dist, _ = cKDTree(pts).query(q.reshape(-1, 3), k=1, workers=-1)
    return dist.reshape(q.shape[:2]).mean(axis=1)


def _add_s_jax(R_gt, t_gt, R_pred, t_pred, points, batch_size: int) -> np.ndarray:
    if batch_size < 1:
        raise ValueError(f"metrics.add_s_batch: batch_size must be >= 1, got {batch_size}")
    n = len(R_gt)
    out = np.zeros(n, dtype=np.float64)
    pts = jnp.asarray(points, jnp.float32)
    for start in range(0, n, batch_size):
        block = [
            a[start : start + batch_size].astype(np.float32) for a in (R_gt, t_gt, R_pred, t_pred)
        ]
        m = len(block[0])
        if m < batch_size:  # pad with copies of the first pose: one compiled shape
            block = [np.concatenate([a, np.repeat(a[:1], batch_size - m, 0)]) for a in block]
        out[start : start + m] = np.asarray(_add_s_padded(*block, pts))[:m]
    return out


def rotation_error(R_gt: ArrayLike, R_pred: ArrayLike) -> jnp.ndarray:
    """Geodesic rotation error in degrees, ``[..., 3, 3]`` pairs -> ``[...]`` in [0, 180].

    ``θ = atan2(‖A − Aᵀ‖_F / (2√2), (tr A − 1) / 2)`` with ``A = Rᵀ R̂``: the same angle as
    ``arccos((tr A − 1) / 2)`` but accurate near 0° and 180°, where arccos loses half the digits.
    """
    R_gt, R_pred = jnp.asarray(R_gt), jnp.asarray(R_pred)
    if R_gt.shape[-2:] != (3, 3) or R_pred.shape[-2:] != (3, 3):
        raise ValueError(
            f"metrics.rotation_error: R_gt and R_pred must be [..., 3, 3], got {R_gt.shape} and "
            f"{R_pred.shape}"
        )
    A = jnp.einsum("...ji,...jk->...ik", R_gt, R_pred)
    cos = (jnp.trace(A, axis1=-2, axis2=-1) - 1.0) / 2.0
    sin = jnp.linalg.norm(A - jnp.swapaxes(A, -1, -2), axis=(-2, -1)) / (2.0 * math.sqrt(2.0))
    return jnp.degrees(jnp.arctan2(sin, cos))


def translation_error(t_gt: ArrayLike, t_pred: ArrayLike) -> jnp.ndarray:
    """Euclidean translation error ``‖t − t̂‖`` in metres, ``[..., 3]`` pairs -> ``[...]``."""
    t_gt, t_pred = jnp.asarray(t_gt), jnp.asarray(t_pred)
    if t_gt.shape[-1:] != (3,) or t_pred.shape[-1:] != (3,):
        raise ValueError(
            f"metrics.translation_error: t_gt and t_pred must be [..., 3], got {t_gt.shape} and "
            f"{t_pred.shape}"
        )
    return jnp.linalg.norm(t_gt - t_pred, axis=-1)


def _host_errors(errors: ArrayLike, name: str) -> np.ndarray:
    e = np.asarray(errors, dtype=np.float64).reshape(-1)
    if e.size == 0:
        raise ValueError(f"metrics.{name}: errors is empty (no ground-truth objects)")
    if np.isnan(e).any():
        raise ValueError(
            f"metrics.{name}: errors holds {int(np.isnan(e).sum())} NaN values; give misses an "
            "infinite error instead"
        )
    if (e < 0).any():  # a signed difference, not a distance: the AUC would leave [0, 100]
        raise ValueError(
            f"metrics.{name}: errors holds {int((e < 0).sum())} negative values (min "
            f"{e.min():g}); errors are distances in metres, ≥ 0"
        )
    return e


#: Rotation-error shares :func:`rotation_spread` reports (percent of the detected objects): near
#: (below 15° and 30°) and turned over (above 150°, a half turn the image did not resolve).
ROTATION_SHARES = {
    "rot_below_15deg": (0, 15),
    "rot_below_30deg": (0, 30),
    "rot_above_150deg": (150, 180),
}


def rotation_spread(rot_deg: ArrayLike) -> dict[str, float]:
    """The median rotation error (degrees) and the :data:`ROTATION_SHARES` of the detected objects
    (misses, whose error is ``inf``, left out; NaN when none is detected): a mean error of 90° is
    a chance-level rotation or, with half of them near 0° and half near 180°, a half-turn
    ambiguity, which the mean alone does not tell apart."""
    x = np.asarray(rot_deg, np.float64).reshape(-1)
    x = x[np.isfinite(x)]
    out = {"median_rot_deg": float(np.median(x)) if x.size else float("nan")}
    for name, (low, high) in ROTATION_SHARES.items():
        share = ((x >= low) & (x <= high)).mean() * 100 if x.size else float("nan")
        out[name] = float(share)
    return out


def accuracy_below(errors: ArrayLike, threshold: ArrayLike) -> float:
    """Percentage of ``errors [N]`` (m) strictly below ``threshold`` (m, scalar or ``[N]``), e.g.
    ``0.1 · d``.

    The "<0.1d" accuracy of Hinterstoisser et al. takes ``threshold = 0.1 * diameter[labels]``;
    misses (``inf``) count as failures.
    """
    e = _host_errors(errors, "accuracy_below")
    thr = np.asarray(threshold, dtype=np.float64)
    if thr.ndim:
        thr = thr.reshape(-1)
        if thr.shape != e.shape:
            raise ValueError(
                f"metrics.accuracy_below: threshold has {thr.size} values for {e.size} errors"
            )
    return float(100.0 * np.mean(e < thr))


def pose_auc(errors: ArrayLike, max_threshold: float = 0.1) -> float:
    """Area under the accuracy–threshold curve up to ``max_threshold`` (m), in percent.

    The YCB-Video protocol exactly as PoseCNN's ``evaluate_poses_keyframe.m`` / DenseFusion's
    ``eval_ycb`` (``VOCap``): errors above the threshold become ``inf`` (misses are ``inf``
    already), the errors are sorted, ``accuracy_k = k / n`` (k = 1..n) at the finite ones, and with
    ``rec = [0, d_1..d_m, max_threshold]``, ``prec = [0, acc_1..acc_m, acc_m]`` (made
    non-decreasing left to right) the area is ``Σ_i (rec_i − rec_{i−1}) · prec_i`` over the i
    where rec changes, divided by ``max_threshold``. Note that each step takes the accuracy at its
    right end, so a single error of 0.05 m scores 100. All errors above the threshold score 0.

    Args:
      errors: ``[N]`` ADD / ADD-S errors in metres, ``inf`` for a missed object; NaN is an error.
      max_threshold: the curve's end (m, finite and > 0), 0.1 m in YCB-Video.
    Returns:
      AUC in [0, 100].
    Raises:
      ValueError: ``errors`` empty or holding NaN; ``max_threshold`` not finite and positive.
    """
    e = _host_errors(errors, "pose_auc")
    if not (max_threshold > 0 and math.isfinite(max_threshold)):  # inf: an area of inf / inf
        raise ValueError(
            f"metrics.pose_auc: max_threshold must be a finite number > 0 (m), got {max_threshold}"
        )
    d = np.sort(np.where(e > max_threshold, np.inf, e))
    acc = np.arange(1, d.size + 1, dtype=np.float64) / d.size
    finite = np.isfinite(d)
    if not finite.any():
        return 0.0
    rec = np.concatenate([[0.0], d[finite], [max_threshold]])
    prec = np.maximum.accumulate(np.concatenate([[0.0], acc[finite], acc[finite][-1:]]))
    step = np.nonzero(rec[1:] != rec[:-1])[0] + 1
    return float(np.sum((rec[step] - rec[step - 1]) * prec[step]) / max_threshold * 100.0)


def class_mean_auc_interval(
    errors: ArrayLike,
    labels: ArrayLike,
    *,
    images: ArrayLike | None = None,
    max_threshold: float = 0.1,
    level: float = 0.95,
    resamples: int = 1000,
    seed: int = 0,
) -> tuple[float, float]:
    """Percentile bootstrap interval of the class-mean :func:`pose_auc` (percent).

    With ``images`` (the image of each object) every resample draws as many images as there are,
    with replacement, and takes all their objects: the objects of one image share its lighting,
    occlusions and detections, so they are not independent draws. Without, it draws within every
    class as many objects as the class has (stratified). Each resample's figure is the mean over
    the classes it contains of their AUCs; the interval holds the central ``level`` of them. It
    is the test split's sampling noise for a trained model, not the spread over training runs.

    Args:
      errors: ``[N]`` ADD / ADD-S errors in metres (``inf`` = missed); labels: ``int [N]`` classes.
      images: optional ``[N]`` image ids (any hashable numbers) to resample whole images.
      max_threshold: the AUC's end (m); level: in (0, 1); resamples: ≥ 10; seed: of the draws.
    Returns:
      ``(low, high)`` in [0, 100].
    """
    e = _host_errors(errors, "class_mean_auc_interval")
    lab = np.asarray(labels).reshape(-1)
    if lab.shape != e.shape:
        raise ValueError(f"metrics.class_mean_auc_interval: {lab.size} labels for {e.size} errors")
    if not 0.0 < level < 1.0:
        raise ValueError(f"metrics.class_mean_auc_interval: level must be in (0, 1), got {level}")
    if resamples < 10:
        raise ValueError(
            f"metrics.class_mean_auc_interval: resamples must be >= 10, got {resamples}"
        )
    rng = np.random.default_rng(seed)
    if images is None:
        units = [np.nonzero(lab == c)[0] for c in np.unique(lab)]
    else:
        img = np.asarray(images).reshape(-1)
        if img.shape != e.shape:
            raise ValueError(
                f"metrics.class_mean_auc_interval: {img.size} image ids for {e.size} errors"
            )
        _, inverse = np.unique(img, return_inverse=True)
        order = np.argsort(inverse, kind="stable")
        units = np.split(order, np.cumsum(np.bincount(inverse))[:-1])
    means = np.empty(resamples)
    for r in range(resamples):
        if images is None:
            idx = np.concatenate([u[rng.integers(0, u.size, u.size)] for u in units])
        else:
            idx = np.concatenate([units[k] for k in rng.integers(0, len(units), len(units))])
        e_r, lab_r = e[idx], lab[idx]
        means[r] = np.mean([pose_auc(e_r[lab_r == c], max_threshold) for c in np.unique(lab_r)])
    low, high = np.quantile(means, [(1.0 - level) / 2.0, (1.0 + level) / 2.0])
    return float(low), float(high)


def _crop_mask(shape: tuple[int, int], crop: str) -> np.ndarray:
    if crop not in DEPTH_CROPS:
        raise ValueError(
            f"metrics.depth_errors: crop must be None, 'garg' or 'eigen', got {crop!r}"
        )
    h, w = shape
    top, bottom, left, right = DEPTH_CROPS[crop]
    rows = slice(int(top * h), int(bottom * h))
    cols = slice(int(left * w), int(right * w))
    m = np.zeros((h, w), dtype=bool)
    m[rows, cols] = True
    return m


#: The depth errors :func:`depth_errors` returns, in the order of the paper's Table I.
DEPTH_METRICS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")


def depth_errors(
    gt: ArrayLike,
    pred: ArrayLike,
    mask: ArrayLike | None = None,
    *,
    min_depth: float = 1e-3,
    max_depth: float = 80.0,
    crop: Literal["garg", "eigen"] | None = None,
) -> dict[str, jnp.ndarray]:
    """Monocular depth errors of Eigen et al. 2014, per image (Table I of TransPose).

    Over the valid pixels ``V`` (``min_depth < gt < max_depth``, ``mask`` if given, and the KITTI
    ``crop`` if given), with the prediction clipped to ``[min_depth, max_depth]``::

        abs_rel  = mean |d − d*| / d*          sq_rel = mean (d − d*)² / d*
        rmse     = sqrt(mean (d − d*)²)        rmse_log = sqrt(mean (log d − log d*)²)
        a_k      = mean[max(d / d*, d* / d) < 1.25^k],  k = 1, 2, 3  (strict: 1.25 exactly fails)

    with ``d`` the prediction and ``d*`` the ground truth. The relative errors divide by the
    ground truth, as Eigen et al. and every KITTI table do; TransPose's printed equation divides
    by the prediction, a typo — its Table I compares against numbers computed this way.

    Args:
      gt: ``[..., H, W]`` ground-truth depth (m), 0 or out of range = invalid.
      pred: ``[..., H, W]`` predicted depth (m), the same shape (bring it to the ground-truth size
        first).
      mask: optional bool ``[..., H, W]``, True = evaluate this pixel.
      min_depth, max_depth: the valid range (KITTI: 1e-3 and 80 m).
      crop: None, ``"garg"`` or ``"eigen"`` (fractions in :data:`DEPTH_CROPS`).
    Returns:
      dict of ``[...]`` arrays ``abs_rel``, ``sq_rel``, ``rmse``, ``rmse_log``, ``a1``, ``a2``,
      ``a3`` (δ as fractions in [0, 1]); every one NaN for an image without a valid pixel or
      with a NaN or inf prediction at one (not clipped into range). Average over images for a
      dataset figure, as the KITTI protocol does.
    """
    gt, pred = jnp.asarray(gt, jnp.float32), jnp.asarray(pred, jnp.float32)
    if gt.shape != pred.shape or gt.ndim < 2:
        raise ValueError(
            f"metrics.depth_errors: gt {gt.shape} and pred {pred.shape} must have the same "
            "[..., H, W] shape"
        )
    if not 0 < min_depth < max_depth:  # log(0) would make rmse_log infinite
        raise ValueError(
            f"metrics.depth_errors: need 0 < min_depth < max_depth, got {min_depth}, {max_depth}"
        )
    valid = (gt > min_depth) & (gt < max_depth)
    if mask is not None:
        mask = jnp.asarray(mask, bool)
        if mask.shape != gt.shape:
            raise ValueError(f"metrics.depth_errors: mask {mask.shape} must match gt {gt.shape}")
        valid = valid & mask
    if crop is not None:
        valid = valid & jnp.asarray(_crop_mask(gt.shape[-2:], crop))
    broken = jnp.any(valid & ~jnp.isfinite(pred), axis=(-2, -1))  # before the clip hides inf
    pred = jnp.clip(pred, min_depth, max_depth)
    safe_gt = jnp.where(valid, gt, 1.0)
    safe_pred = jnp.where(valid, pred, 1.0)
    count = jnp.sum(valid, axis=(-2, -1))
    n = jnp.where((count > 0) & ~broken, count, jnp.nan).astype(jnp.float32)

    def mean(x):
        return jnp.sum(jnp.where(valid, x, 0.0), axis=(-2, -1)) / n

    diff = safe_pred - safe_gt
    ratio = jnp.maximum(safe_gt / safe_pred, safe_pred / safe_gt)
    log_diff = jnp.log(safe_pred) - jnp.log(safe_gt)
    return dict(
        abs_rel=mean(jnp.abs(diff) / safe_gt),
        sq_rel=mean(diff**2 / safe_gt),
        rmse=jnp.sqrt(mean(diff**2)),
        rmse_log=jnp.sqrt(mean(log_diff**2)),
        a1=mean((ratio < 1.25).astype(jnp.float32)),
        a2=mean((ratio < 1.25**2).astype(jnp.float32)),
        a3=mean((ratio < 1.25**3).astype(jnp.float32)),
    )
