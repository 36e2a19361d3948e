"""Evaluation: the YCB-Video protocol over a split, the paper's tables and plots, BOP export.

``bin/evaluate --config FILE --workdir RUN [--split test]`` runs the jitted pipeline
(:func:`predict.make_predict_fn`) over the split in batches and, for every ground-truth object,
takes the highest-scoring detection of its class in the image (PoseCNN / YCB-Video protocol; a
class never predicted in the image is a miss with an infinite error). For each object it computes
ADD, ADD-S (exact nearest point; over the dataset's own model points, ``eval.num_points``), the
rotation and translation errors, once with the regressed
translation t2 ("unrefined") and once with the refined t ("refined": eq. 14's
t = w1·t1 + (1 − w1)·t2, or with ``refine.fusion="depth"`` the fused depth on t1's pixel ray).
Per class and over all objects it reports the AUC up to 10 cm of ADD, ADD-S and ADD(-S) (ADD-S
for the symmetric classes) and the accuracy below 0.1 × diameter. The depth network is scored on
the ground-truth depth with the Eigen errors (Table I).

Everything goes to ``RUN/eval_<split>/``: ``results.json`` (keys ``refined`` / ``unrefined`` ->
``classes`` / ``class_mean`` / ``pooled`` with ``add_auc``, ``add_s_auc``, ``add_or_add_s_auc``,
``add_01d`` in percent, ``class_mean_interval`` with the 95 % bootstrap interval of the class-mean
ADD and ADD-S AUC over resampled test images, ``depth``, ``counts``, and ``checkpoint`` with the
``step`` scored and its ``parameters``, ``average`` or ``own``; strict JSON, ``null`` for a figure
of no object), the tables as Markdown, CSV and JSON, the plots (accuracy curves, per-class
translation and quaternion traces, overlays, depth maps) and ``bop_results.csv`` in the BOP
challenge format (not for the original YCB-Video layout, whose model frame is not BOP's).
Annotated objects without a visible pixel (the readers' ``hidden``) are scored too, as the
YCB-Video toolbox scores them: a miss unless their class is detected (``counts.hidden_objects``).
"""

from __future__ import annotations

import argparse
import logging
import math
import pathlib
import time
from collections.abc import Mapping, Sequence
from typing import Any

import cv2
import jax
import numpy as np

from transpose_jax import eval_outputs, metrics, predict, run_files
from transpose_jax.run_files import load_run

log = logging.getLogger(__name__)

POSE_METRICS = ("add_auc", "add_s_auc", "add_or_add_s_auc", "add_01d")
#: Class-mean AUCs that get a 95 % bootstrap interval (``class_mean_interval``).
INTERVAL_METRICS = ("add_auc", "add_s_auc")
#: Ground-truth objects per image the evaluation holds (more is an error naming the image).
EVAL_MAX_OBJECTS = 64


class NonFinitePredictionError(RuntimeError):
    """A network predicted NaN or inf for an image being scored; evaluation stops naming it."""


# ------------------------------------------------------------------------------ the protocol


def pick_batch(
    batch: Mapping[str, np.ndarray], out: Mapping[str, np.ndarray], min_score: float
) -> np.ndarray:
    """:func:`pick_detections` of a batch and its predictions (``predict.make_predict_fn``):
    instances of one class paired with queries by the regressed t2, as validation pairs them,
    so that the refined and unrefined tables score the same detections whatever the depth
    network."""
    return pick_detections(batch["labels"], batch["valid"], out["labels"], out["scores"],
                           batch["t"], out["t2"], min_score=min_score)  # fmt: skip


def pick_detections(
    labels_gt: np.ndarray,
    valid: np.ndarray,
    labels_pred: np.ndarray,
    scores: np.ndarray,
    t_gt: np.ndarray | None = None,
    t_pred: np.ndarray | None = None,
    min_score: float = 0.0,
) -> np.ndarray:
    """For every ground-truth object, the highest-scoring query of its class in its image.

    That is the YCB-Video protocol (one instance per class and image). Where an image holds k
    instances of one class, its k best queries of that class are shared out one each, to the
    instance nearest their translation (a Hungarian assignment on ``‖t̂ − t‖``, when ``t_gt`` and
    ``t_pred`` are given; else in score order), so no detection is scored twice.

    Args:
      labels_gt: int ``[B, M]``; valid: bool ``[B, M]``; labels_pred: int ``[B, Q]``;
      scores: ``[B, Q]``; t_gt: ``[B, M, 3]`` m; t_pred: ``[B, Q, 3]`` m.
      min_score: queries scoring below it are no candidates (``config.eval.score_threshold``).
    Returns:
      int ``[B, M]``: the query index, ``-1`` where no query (scoring at least ``min_score``)
      predicts the class (a miss) or the target is padding. A candidate whose ``t_pred`` is NaN
      or inf is paired all the same (with the largest cost), never dropped.
    """
    from scipy.optimize import linear_sum_assignment

    out = np.full(labels_gt.shape, -1, np.int64)
    for b in range(labels_gt.shape[0]):
        for c in np.unique(labels_gt[b][valid[b]]):
            targets = np.nonzero(valid[b] & (labels_gt[b] == c))[0]
            queries = np.nonzero((labels_pred[b] == c) & (scores[b] >= min_score))[0]
            queries = queries[np.argsort(-scores[b, queries], kind="stable")][: len(targets)]
            if queries.size == 0:
                continue
            if len(targets) == 1:
                out[b, targets[0]] = queries[0]
                continue
            if t_gt is None or t_pred is None:
                rows, cols = np.arange(len(queries)), np.arange(len(queries))
            else:
                cost = np.linalg.norm(t_pred[b, queries][:, None] - t_gt[b, targets][None], axis=-1)
                # A NaN / inf t̂ (scipy refuses it) costs the most: it is assigned all the same
                # (k queries for k or more targets all are), and _check_finite names the image.
                cost = np.where(np.isfinite(cost), cost, _NON_FINITE_COST)
                rows, cols = linear_sum_assignment(cost)
            out[b, targets[cols]] = queries[rows]
    return out


def pick_hidden(
    labels_hidden: np.ndarray,
    labels_pred: np.ndarray,
    scores: np.ndarray,
    taken: np.ndarray,
    min_score: float = 0.0,
) -> np.ndarray:
    """For each annotated object of one image without a visible pixel (a reader's ``hidden``), the
    highest-scoring query of its class that no visible object of the image took: the YCB-Video
    toolbox scores every object its ``-meta.mat`` lists against the detection of its class, so an
    occluded object is a miss unless its class is detected.

    Args:
      labels_hidden: int ``[h]``; labels_pred, scores: ``[Q]``; taken: the queries
        :func:`pick_detections` gave the image's visible objects (−1 entries ignored).
      min_score: ``config.eval.score_threshold``.
    Returns:
      int ``[h]``: the query index, −1 for a miss.
    """
    free = (scores >= min_score) & ~np.isin(np.arange(len(scores)), taken)
    out = np.full(len(labels_hidden), -1, np.int64)
    for i, c in enumerate(labels_hidden):
        queries = np.nonzero(free & (labels_pred == c))[0]
        if queries.size:
            q = queries[np.argmax(scores[queries])]
            out[i], free[q] = q, False
    return out


#: The pairing cost of a non-finite predicted translation (m): above any real distance.
_NON_FINITE_COST = 1e12


def pose_errors(
    R_gt: np.ndarray,
    t_gt: np.ndarray,
    R_pred: np.ndarray,
    t_pred: np.ndarray,
    labels: np.ndarray,
    hit: np.ndarray,
    points: np.ndarray,
) -> dict[str, np.ndarray]:
    """ADD, ADD-S (metres), rotation (degrees) and translation (metres) errors of N objects.

    ``R_gt``, ``R_pred [N, 3, 3]``; ``t_gt``, ``t_pred [N, 3]`` metres; ``labels [N]`` class ids;
    ``hit [N]`` bool; ``points [C, P, 3]`` metres (model frame). Returns ``add``, ``add_s``,
    ``rot_deg``, ``trans``, each ``[N]``; misses (``hit`` False) get ``inf`` in every error.
    """
    n = len(labels)
    out = {k: np.full(n, np.inf) for k in ("add", "add_s", "rot_deg", "trans")}
    idx = np.nonzero(hit)[0]
    if idx.size == 0:
        return out
    Rg, tg, Rp, tp, lab = R_gt[idx], t_gt[idx], R_pred[idx], t_pred[idx], labels[idx]
    out["add"][idx] = _add_in_blocks(Rg, tg, Rp, tp, points, lab)
    out["add_s"][idx] = metrics.add_s_batch(Rg, tg, Rp, tp, points, lab)
    out["rot_deg"][idx] = np.asarray(metrics.rotation_error(Rg, Rp))
    out["trans"][idx] = np.asarray(metrics.translation_error(tg, tp))
    return out


#: Poses per ADD call: fixed, so one compile serves every evaluation, and the model points of a
#: block (``[ADD_BLOCK, P, 3]``, 31 MB for YCB-Video's 2,620 points) bound the memory, not N's.
ADD_BLOCK = 1024


@jax.jit
def _add_labelled(Rg, tg, Rp, tp, points, labels):
    return metrics.add(Rg, tg, Rp, tp, points[labels])


def _add_in_blocks(Rg, tg, Rp, tp, points, labels) -> np.ndarray:
    """:func:`metrics.add` of ``N`` poses with class ``labels`` over ``points [C, P, 3]``, in
    blocks of :data:`ADD_BLOCK` (the last one padded with copies of its first pose)."""
    n = len(labels)
    out = np.empty(n)
    for start in range(0, n, ADD_BLOCK):
        take = np.arange(start, min(start + ADD_BLOCK, n))
        block = np.concatenate([take, np.full(ADD_BLOCK - len(take), take[0])])
        got = _add_labelled(Rg[block], tg[block], Rp[block], tp[block], points, labels[block])
        out[take] = np.asarray(got)[: len(take)]
    return out


def _check_run_classes(workdir: pathlib.Path, names: Sequence[str], split: str) -> None:
    """The run's detector (its ``models.json``) must have been trained on the classes of the
    data it is scored on, in the same order: other data (another ``data.root``, ``obj_ids`` in
    another order) would pair each class output with another object's model and calibration.
    A run without ``models.json`` (written by training) is not checked here.

    Raises:
      ConfigError: both class lists, with the settings that order them.
    """
    from transpose_jax import config as config_lib

    if not (workdir / run_files.MODEL_INFO_FILE).is_file():
        return
    trained = list(run_files.load_model_info(workdir)["names"])
    if trained != list(names):
        raise config_lib.ConfigError(
            f"{workdir / run_files.MODEL_INFO_FILE}: the run's detector was trained on the "
            f"classes {trained}, the {split!r} split's data has {list(names)}: each class "
            "output would be scored against another object (same objects, same order: "
            "config.data.root, data.obj_ids, data.class_names)"
        )


def summarise(
    errors: Mapping[str, np.ndarray],
    labels: np.ndarray,
    models: Mapping[str, Any],
    images: np.ndarray | None = None,
) -> dict[str, Any]:
    """Per-class, class-mean and pooled AUC / <0.1d figures (percent) from per-object errors, and
    ``class_mean_interval``: a 95 % bootstrap interval of the class-mean ADD and ADD-S AUC
    (:func:`metrics.class_mean_auc_interval`; over whole images when ``images [N]`` gives each
    object's image, else over objects within each class)."""
    names = list(models["names"])
    symmetric = np.asarray(models["symmetric"], bool)
    diameter = np.asarray(models["diameter"], np.float64)
    add_or = np.where(symmetric[labels], errors["add_s"], errors["add"])

    def figures(sel: np.ndarray) -> dict[str, float]:
        return dict(
            add_auc=metrics.pose_auc(errors["add"][sel]),
            add_s_auc=metrics.pose_auc(errors["add_s"][sel]),
            add_or_add_s_auc=metrics.pose_auc(add_or[sel]),
            add_01d=metrics.accuracy_below(add_or[sel], 0.1 * diameter[labels[sel]]),
            num_objects=int(sel.sum()),
            misses=int(np.isinf(errors["add"][sel]).sum()),
            mean_rot_deg=_finite_mean(errors["rot_deg"][sel]),
            mean_trans_m=_finite_mean(errors["trans"][sel]),
            **metrics.rotation_spread(errors["rot_deg"][sel]),
        )

    classes = {names[c]: figures(labels == c) for c in range(len(names)) if (labels == c).any()}
    class_mean = {k: float(np.mean([v[k] for v in classes.values()])) for k in POSE_METRICS}
    pooled = figures(np.ones(len(labels), bool)) if len(labels) else {}
    sources = {"add_auc": errors["add"], "add_s_auc": errors["add_s"]}
    interval = {
        k: list(metrics.class_mean_auc_interval(sources[k], labels, images=images))
        for k in INTERVAL_METRICS
    }
    return dict(classes=classes, class_mean=class_mean, pooled=pooled, class_mean_interval=interval)


def _finite_mean(x: np.ndarray) -> float:
    x = x[np.isfinite(x)]
    return float(x.mean()) if x.size else float("nan")


# ------------------------------------------------------------------------------ the run


def native_depth_errors(
    depth: np.ndarray,
    K_input: np.ndarray,
    input_hw: tuple[int, int],
    gt: np.ndarray,
    K_image: np.ndarray,
    config: Any,
    window: tuple[int, int] | None = None,
) -> tuple[dict[str, Any], float]:
    """Table I's errors of one image at the camera's resolution, as the KITTI protocol scores.

    Args:
      depth: the depth network's output ``[H/4, W/4]`` (m; any stride of the input).
      K_input, input_hw: the network input's intrinsics and ``(H, W)``.
      gt: the record's own ground-truth depth ``[h, w]`` (m, 0 = none), with ``K_image``.
      config: reads ``eval.depth_crop`` and ``depth.max_depth``.
      window: the input rows and columns ``(rh, rw)`` the image fills under a virtual camera
        (its training window); the padding beyond is not scored. None: the whole input.
    Returns:
      (``metrics.depth_errors`` of the image, the share of its pixels the prediction covers:
      below 1 only where a ``crop`` resize or a virtual camera's narrower view cut the image).
    """
    from transpose_jax.data import resize

    sy, sx = depth.shape[0] / input_hw[0], depth.shape[1] / input_hw[1]
    K_depth = resize.scale_intrinsics(K_input, sx, sy)
    cells = None if window is None else (window[0] * sy, window[1] * sx)
    pred, covered = resize.unresize_depth(depth, K_depth, K_image, gt.shape, cells)
    return _depth_errors(gt, pred, covered, config), float(covered.mean())


def _depth_errors(
    gt: np.ndarray, pred: np.ndarray, covered: np.ndarray, config: Any
) -> dict[str, Any]:
    """``metrics.depth_errors`` of one image at the camera's resolution ``[h, w]`` (m: the
    record's own ground truth, the prediction brought there by ``resize.unresize_depth``) over
    the pixels the prediction covers and, with ``config.eval.depth_crop``, Garg's or Eigen's
    KITTI crop: fractions of the image the camera took, as the KITTI protocol scores."""
    return metrics.depth_errors(gt, pred, covered, max_depth=float(config.depth.max_depth),
                                crop=config.eval.depth_crop)  # fmt: skip


def _check_cameras(
    workdir: pathlib.Path, dataset: Any, data_cfg: Mapping[str, Any], split: str, resize_mode: str
) -> None:
    """Warn when the split's cameras (``pipeline.sample_cameras``) have another focal length at
    the network input than the run's training images (``camera.json``) by more than
    ``predict.FOCAL_TOLERANCE``: its depths are then scored at a focal length it did not learn;
    or whose pixel aspect ``fx / fy`` differs from theirs by more. ``resize_mode`` is the one the
    evaluation resizes with (``pipeline.scoring_resize_mode``: ``fit`` where a run trained with
    ``crop`` is scored), which gives the cameras it feeds."""
    from transpose_jax.data import pipeline

    camera = run_files.load_camera_info(workdir)
    if camera is None:
        return
    Ks, _ = pipeline.sample_cameras(dataset, {**data_cfg, "resize_mode": resize_mode})
    ratios = [run_files.focal_ratio(camera, K) for K in Ks]
    worst = max(ratios, key=lambda r: abs(math.log(r[0])), default=(1.0, 0.0, 0.0))
    ratio, lo, hi = worst
    if abs(ratio - 1.0) > predict.FOCAL_TOLERANCE:
        log.warning(
            "split %r: its cameras' focal length at the network input is up to %.2f times the "
            "%s px of the images the run trained on (%s): depths regressed from apparent size "
            "come out about %.2f times the true ones, and the tables measure that "
            "(--config.eval.virtual_camera=True sees the images through the training camera)",
            split, ratio, predict.focal_range(lo, hi), run_files.CAMERA_FILE, 1.0 / ratio,
        )  # fmt: skip
    aspect = max((run_files.pixel_aspect_ratio(camera, K) for K in Ks), default=1.0,
                 key=lambda a: abs(math.log(a)))  # fmt: skip
    if abs(aspect - 1.0) > predict.FOCAL_TOLERANCE:
        log.warning(
            "split %r: its cameras' pixel aspect fx/fy at the network input is up to %.2f times "
            "that of the images the run trained on (%s): the networks see things stretched, "
            "unlike anything they trained on (--config.eval.virtual_camera=True scales the axes "
            "apart)", split, aspect, run_files.CAMERA_FILE,
        )  # fmt: skip


def evaluate(
    config: Any,
    workdir: str | pathlib.Path,
    *,
    split: str | None = None,
    max_images: int | None = None,
    out_dir: str | pathlib.Path | None = None,
    step: int | None = None,
) -> dict[str, Any]:
    """Evaluate the newest checkpoint of ``workdir`` (or the one of ``step``) on ``split``
    (default: the config's test split) and write the results, tables and plots to ``out_dir``
    (default: ``workdir/eval_<split>``, ``eval_<split>_step<step>`` for a chosen step, and
    ``_raw`` after it for the step's own parameters of a run that kept their average,
    ``config.eval.use_ema=False``, ``_virtual`` for ``config.eval.virtual_camera``: every image
    seen through the run's training camera, ``camera.json``, objects outside its view scored as
    misses); returns the ``results.json`` content. A split whose cameras' focal length at the
    network input differs from the training images' is warned about.

    A run of ``train.stage=both`` gets Tables I–III with and without the refinement; a
    ``detector`` run Tables II–III of its regressed t2 (``counts.refinement`` False); a ``depth``
    run Table I alone.

    The split's ground truth is read with ``config.eval.min_visib_fract`` (0: every object), not
    the training's ``data.min_visib_fract``, so filtering the training targets never hides test
    objects from the tables.

    Raises:
      ConfigError: ``max_images`` below 1; more than one JAX process; the config's errors
        (``pipeline.build_dataset``); ``eval.virtual_camera`` for a run without ``camera.json``
        or with one of another input size.
      FileNotFoundError: ``workdir`` holds no run, or no checkpoint of ``step`` (naming the
        steps it holds).
    """
    from tqdm import tqdm

    from transpose_jax import config as config_lib
    from transpose_jax.data import pipeline
    from transpose_jax.models.depth import DepthNetwork
    from transpose_jax.models.detector import TransPose

    if max_images is not None and max_images < 1:
        raise config_lib.ConfigError(f"--max-images={max_images}: must be ≥ 1 (images)")
    if jax.process_count() > 1:  # each process would score its shard and write one results.json
        raise config_lib.ConfigError(
            f"evaluate runs in one process, this is process {jax.process_index()} of "
            f"{jax.process_count()} (jax.distributed): evaluate the run's workdir from one host"
        )
    workdir = pathlib.Path(workdir)
    data_cfg = config.data.to_dict()
    data_cfg["min_visib_fract"] = float(config.eval.min_visib_fract)
    if data_cfg["min_visib_fract"] != float(config.data.min_visib_fract):
        log.info("scoring the ground-truth objects at least %.2f visible (eval.min_visib_fract), "
                 "not %.2f (data.min_visib_fract, the training targets' filter)",
                 data_cfg["min_visib_fract"], config.data.min_visib_fract)  # fmt: skip
    split = split or data_cfg["splits"][2]
    # a split with scenes ('train_pbr:45-49') names a folder without the colon (not a file name
    # character on Windows or SMB shares)
    name = f"eval_{split.replace(':', '_')}" + ("" if step is None else f"_step{step}")
    if float(config.optimizer.ema_decay) > 0 and not config.eval.use_ema:
        name += "_raw"  # the step's own parameters: beside the average's results, not over them
    virtual = bool(config.eval.virtual_camera)
    if virtual:
        name += "_virtual"  # beside the resized images' results
    given = out_dir is not None
    out_dir = pathlib.Path(out_dir) if out_dir else workdir / name
    eval_outputs.check_out_dir(out_dir, "--out" if given else "the evaluation folder")
    variables, restored = load_run(config, workdir, step)  # first: a wrong --workdir fails now
    dataset = pipeline.build_dataset(data_cfg, split)
    if len(dataset) == 0:
        raise config_lib.ConfigError(
            f"split {split!r} of config.data.root={data_cfg['root']!r} has no images to score "
            "(--split, or data.splits[2] by default)"
        )
    stage = str(config.train.stage)
    has_detector, has_depth = stage in ("detector", "both"), stage in ("depth", "both")
    if has_detector:
        pipeline.check_classes(dataset.models, int(config.model.num_classes), split, trained=True)
        _check_run_classes(workdir, list(dataset.models["names"]), split)
    if max_images is not None and max_images < len(dataset):
        dataset = _Subset(dataset, max_images)
    camera = window = None
    if virtual:
        info = run_files.virtual_camera_info(workdir, tuple(data_cfg["image_size"]),
                                             "config.eval.virtual_camera=True")  # fmt: skip
        camera, window = info["K"], info["window"]
        log.info("every image seen through the run's training camera (eval.virtual_camera): "
                 "objects outside its view are scored as misses")  # fmt: skip
    else:
        mode = pipeline.scoring_resize_mode(data_cfg, has_detector)
        _check_cameras(workdir, dataset, data_cfg, split, mode)
    # ADD and ADD-S over the dataset's own model points (YCB-Video: points.xyz, as its toolbox
    # scores, cut to the smallest file's 2,620), not the data.num_points subset of the losses
    own = np.shape(dataset.models["points"])[1] if has_detector else data_cfg["num_points"]
    num_points = int(config.eval.num_points) or int(own)
    models = pipeline.model_arrays(dataset.models, num_points, int(data_cfg["seed"]))
    models["names"] = list(dataset.models["names"])
    fn = predict.make_predict_fn(
        TransPose(**config.model.to_dict()) if has_detector else None,
        DepthNetwork(**config.depth.to_dict()) if has_depth else None,
        window=int(config.refine.window),
        fusion=str(config.refine.fusion),
    )
    batch_size = int(config.eval.batch_size)
    # Every ground-truth object is scored: no cap at the training's data.max_objects, and no
    # object left out by a crop (data.resize_mode='crop' scales to cover data.image_size and
    # cuts the overhang, fit pads: the same image where the aspect ratios agree).
    resize_mode = pipeline.scoring_resize_mode(data_cfg, has_detector)
    if resize_mode != data_cfg.get("resize_mode", "fit"):
        log.info("evaluation resizes with data.resize_mode='fit', not %r: objects outside a "
                 "crop would go unscored", data_cfg["resize_mode"])  # fmt: skip
    loader = pipeline.build_loader(
        dataset, data_cfg, train=False, batch_size=batch_size, drop_remainder=False, prefetch=2,
        max_objects=max(int(data_cfg["max_objects"]), EVAL_MAX_OBJECTS), overflow="error",
        resize_mode=resize_mode, native_depth=has_depth, hidden=has_detector, camera=camera,
        camera_window=window,
    )  # fmt: skip
    rows: dict[str, list] = {
        k: []
        for k in (
            "image",
            "id",
            "label",
            "R_gt",
            "t_gt",
            "R",
            "t",
            "t2",
            "t1",
            "t1_valid",
            "score",
            "hit",
            "time",
        )
    }
    depth_rows: list[dict[str, float]] = []
    depth_skipped, depth_without_gt = 0, 0
    covered_shares: list[float] = []
    samples: list[dict[str, Any]] = []
    n_images, n_hidden, n_outside, start = 0, 0, 0, time.perf_counter()
    bar = tqdm(total=len(dataset), desc=f"evaluate {split}", unit="img", dynamic_ncols=True)
    with loader:
        for batch in loader:
            batch, n = pipeline.pad_batch(batch, batch_size)
            inputs = (variables, batch["image"], batch["K"], batch["mask"])
            if n_images == 0:  # compile first: the frame rate and times leave the compile out
                jax.block_until_ready(fn(*inputs))
                start = time.perf_counter()
            t0 = time.perf_counter()
            out = jax.device_get(fn(*inputs))
            per_image_s = (time.perf_counter() - t0) / n
            if has_detector:
                threshold = float(config.eval.score_threshold)
                pick = pick_batch(batch, out, threshold)
                hidden = [
                    pick_hidden(batch["hidden"][b]["labels"], out["labels"][b], out["scores"][b],
                                pick[b], threshold)
                    for b in range(n)
                ]  # fmt: skip
                scored = [np.concatenate([pick[b], hidden[b]]) for b in range(n)]
            _check_finite(batch, out, n, scored if has_detector else None)
            for b in range(n):
                if has_detector:
                    _collect(rows, batch, out, pick, b, n_images + b, per_image_s)
                    _collect_hidden(rows, batch, out, hidden[b], b, n_images + b, per_image_s)
                    n_hidden += len(hidden[b])
                    outside = batch["outside_view"][b]  # misses: the network never saw them
                    _collect_hidden(rows, batch, out, np.full(len(outside["labels"]), -1), b,
                                    n_images + b, per_image_s, key="outside_view")  # fmt: skip
                    n_outside += len(outside["labels"])
                pred_depth = None
                if has_depth:  # at the input's resolution for the plots
                    pred_depth = cv2.resize(out["depth"][b], batch["depth"][b].shape[::-1],
                                            interpolation=cv2.INTER_LINEAR)  # fmt: skip
                    gt_native, K_native = batch["native_depth"][b]
                    depth_without_gt += int(not (gt_native > 0).any())
                if has_depth and (gt_native > 0).any():
                    errs, share = native_depth_errors(
                        out["depth"][b], batch["K"][b], batch["depth"][b].shape, gt_native,
                        K_native, config, window,
                    )  # fmt: skip
                    covered_shares.append(share)
                    row = {k: float(errs[k]) for k in metrics.DEPTH_METRICS}
                    if all(math.isfinite(v) for v in row.values()):
                        depth_rows.append(row)
                    else:  # ground truth only outside (min_depth, depth.max_depth): the
                        depth_skipped += 1  # prediction is finite (_check_finite)
                if len(samples) < int(config.eval.num_plot_frames):
                    samples.append(_sample(batch, out, b, pred_depth,
                                           pick[b] if has_detector else None))  # fmt: skip
            n_images += n
            bar.update(n)
            bar.set_postfix(fps=f"{n_images / (time.perf_counter() - start):.1f}")
    bar.close()
    fps = n_images / (time.perf_counter() - start)
    rows_np = {k: np.asarray(v) for k, v in rows.items()}
    if covered_shares and min(covered_shares) < 1:
        share = 100 * float(np.mean(covered_shares))
        why = ("the training camera's view (eval.virtual_camera)" if virtual else
               "a data.resize_mode='crop' window")  # fmt: skip
        log.info("depth scored over %.1f %% of the image pixels on average: %s leaves the rest "
                 "unpredicted", share, why)  # fmt: skip
    if depth_skipped:
        log.warning(
            "%d of %d images with ground-truth depth have no pixel inside the depth range "
            "(config.depth.max_depth=%s) where the prediction covers the image: left out of the "
            "depth errors",
            depth_skipped, depth_skipped + len(depth_rows), config.depth.max_depth,
        )  # fmt: skip
    if depth_without_gt:
        log.warning("%d of %d images have no ground-truth depth pixel: left out of the depth "
                    "errors (Table I; counts.depth_images_without_gt)", depth_without_gt,
                    n_images)  # fmt: skip
    if has_detector:
        results = _results(rows_np, models, depth_rows, n_images, fps)
        results["counts"]["refinement"] = has_depth
    else:
        results = dict(depth=_mean_depth(depth_rows),
                       counts=dict(images=int(n_images), frames_per_second=float(fps)))  # fmt: skip
    results["counts"]["depth_images"] = len(depth_rows)
    if has_depth:  # what Table I scored: ground truth below the cap, over the crop
        results["counts"]["depth_max_m"] = float(config.depth.max_depth)
        results["counts"]["depth_crop"] = config.eval.depth_crop
    if has_depth:
        results["counts"]["depth_images_without_gt"] = depth_without_gt
        results["counts"]["depth_images_out_of_range"] = depth_skipped
    if has_detector:
        results["counts"]["hidden_objects"] = n_hidden
        if virtual:
            results["counts"]["outside_virtual_view"] = n_outside
            if n_outside:
                log.warning("%d of the objects scored lie outside the training camera's view "
                            "of their image (eval.virtual_camera): scored as misses",
                            n_outside)  # fmt: skip
        if n_hidden:
            log.info("%d of the objects scored have no visible pixel (the readers' hidden ones): "
                     "scored as the YCB-Video toolbox scores them, a miss unless their class is "
                     "detected (eval.min_visib_fract > 0 leaves them out)", n_hidden)  # fmt: skip
        results["counts"]["min_visib_fract"] = data_cfg["min_visib_fract"]
        results["counts"]["model_points"] = num_points
        results["counts"]["score_threshold"] = float(config.eval.score_threshold)
        results["counts"]["symmetric_classes"] = symmetric = [
            n
            for n, sym in zip(models["names"], np.asarray(models["symmetric"]), strict=True)
            if sym
        ]
        # which ones decide ADD(-S) and how ADD-S pairs points: a BOP models_info declares 8 of
        # YCB-Video's 21, its protocol 5 (data.symmetric_obj_ids, configs/ycbv_paper.py)
        log.info("scored as symmetric (ADD-S in ADD(-S)): %s", ", ".join(symmetric) or "none")
        absent = [n for n in models["names"] if n not in results["refined"]["classes"]]
        results["counts"]["classes_absent"] = absent
        if absent:
            log.warning("%d of %d classes have no ground-truth object in the %d images scored, "
                        "so the class means leave them out: %s", len(absent),
                        len(models["names"]), n_images, ", ".join(absent))  # fmt: skip
    results["checkpoint"] = restored._asdict()
    if "w1" in variables:  # both networks: the refined tables' fusion, and where it comes from
        results["refinement"] = dict(
            source=run_files.refinement_source(config, workdir),
            w1=np.asarray(variables["w1"], np.float64).round(4).tolist(),
            depth_offset=np.asarray(variables["depth_offset"], np.float64).round(5).tolist(),
        )
    results["counts"]["virtual_camera"] = virtual
    eval_outputs.write_all(out_dir, results, rows_np, models, samples, dataset)
    log.info("evaluation of %d images (%.1f frames/s) written to %s", n_images, fps, out_dir)
    return results


class _Subset:
    """The first ``n`` records of a dataset; every other attribute (``models``, ``class_names``,
    a BOP reader's ``obj_ids`` for the results CSV, ...) is the dataset's own."""

    def __init__(self, dataset: Sequence, n: int):
        self._dataset, self._n = dataset, n
        self.class_names = getattr(dataset, "class_names", dataset.models["names"])

    def __getattr__(self, name: str) -> Any:
        if name.startswith("__") or name in ("_dataset", "_n"):
            raise AttributeError(name)
        return getattr(self._dataset, name)

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, i: int) -> Any:
        if not 0 <= i < self._n:
            raise IndexError(i)
        return self._dataset[i]


def _check_finite(batch, out, n: int, pick: np.ndarray | None) -> None:
    """Raise :class:`NonFinitePredictionError` naming the first of the batch's ``n`` images whose
    depth map (any pixel), query scores (any query: a NaN score is below every threshold, so its
    objects would pass for misses) or scored detections (rotation, t, t2, or t1 where
    ``t1_valid``: a t1 of no valid depth is NaN by design, t falls back to t2) hold NaN or inf."""
    for b in range(n):
        bad = []
        if "depth" in out and not np.isfinite(out["depth"][b]).all():
            bad.append(f"depth at {int((~np.isfinite(out['depth'][b])).sum())} pixels")
        if "scores" in out and not np.isfinite(out["scores"][b]).all():
            bad.append(f"scores of {int((~np.isfinite(out['scores'][b])).sum())} queries")
        if pick is not None:
            for q in np.unique(pick[b][pick[b] >= 0]):
                keys = [k for k in ("R", "t", "t2") if not np.isfinite(out[k][b, q]).all()]
                valid = out["t1_valid"][b, q] if "t1_valid" in out else True
                if valid and not np.isfinite(out["t1"][b, q]).all():
                    keys.append("t1")
                if keys:
                    bad.append(f"{', '.join(keys)} of query {q}")
        if bad:
            raise NonFinitePredictionError(
                f"image {batch['id'][b]}: the prediction is not finite ({'; '.join(bad)}): "
                "such a model cannot be scored (converted weights that do not fit, or a "
                "model.dtype / depth.dtype of bfloat16 that overflows?)"
            )


def _collect(rows, batch, out, pick, b, image_index, per_image_s) -> None:
    """The rows of image ``b``'s ground-truth objects (``pick`` from :func:`pick_batch`)."""
    for m in np.nonzero(batch["valid"][b])[0]:
        gt = (batch["labels"][b, m], batch["R"][b, m], batch["t"][b, m])
        _append_row(rows, out, b, pick[b, m], image_index, str(batch["id"][b]), *gt, per_image_s)


def _collect_hidden(rows, batch, out, pick_b, b, image_index, per_image_s, key="hidden") -> None:
    """The rows of image ``b``'s hidden objects (``pick_b`` from :func:`pick_hidden`), or of
    another list of objects without a box (``key``: ``outside_view``, ``pick_b`` all −1)."""
    hidden = batch[key][b]
    for i, q in enumerate(pick_b):
        _append_row(rows, out, b, q, image_index, str(batch["id"][b]), hidden["labels"][i],
                    np.asarray(hidden["R"][i], np.float32), np.asarray(hidden["t"][i], np.float32),
                    per_image_s)  # fmt: skip


def _append_row(rows, out, b, q, image_index, image_id, label, R_gt, t_gt, per_image_s) -> None:
    """One scored object: its ground truth and query ``q`` of image ``b`` (−1: a miss)."""
    hit = q >= 0
    q = max(q, 0)
    rows["image"].append(image_index)
    rows["id"].append(image_id)
    rows["label"].append(int(label))
    rows["R_gt"].append(R_gt)
    rows["t_gt"].append(t_gt)
    rows["R"].append(out["R"][b, q])
    rows["t"].append(out["t"][b, q])
    rows["t2"].append(out["t2"][b, q])
    rows["t1"].append(out["t1"][b, q])
    rows["t1_valid"].append(bool(out["t1_valid"][b, q]) and hit)
    rows["score"].append(float(out["scores"][b, q]) if hit else 0.0)
    rows["hit"].append(hit)
    rows["time"].append(per_image_s)


def _sample(batch, out, b, pred_depth, pick_b: np.ndarray | None) -> dict[str, Any]:
    """One frame for the plots: its image and depth and, from a detector, its detections and
    ``picked``: the query :func:`pick_detections` scored for each ground-truth object (``pick_b
    [M]`` over the valid ones; −1 = a miss)."""
    sample = dict(
        id=batch["id"][b],
        image=batch["image"][b],
        mask=batch["mask"][b],
        K=batch["K"][b],
        gt_depth=batch["depth"][b],
        pred_depth=pred_depth,
    )
    if "labels" in out:
        sample.update({k: out[k][b] for k in ("labels", "scores", "boxes", "R", "t")})
        sample["picked"] = np.asarray(pick_b)[batch["valid"][b]]
    return sample


def _mean_depth(depth_rows: Sequence[Mapping[str, float]]) -> dict[str, float]:
    """Table I: each depth error averaged over the images (each image's own mean first)."""
    if not depth_rows:
        return {}
    return {k: float(np.mean([r[k] for r in depth_rows])) for k in metrics.DEPTH_METRICS}


def _results(rows, models, depth_rows, n_images, fps) -> dict[str, Any]:
    labels = rows["label"].astype(np.int64)
    hit = rows["hit"].astype(bool)
    points = np.asarray(models["points"])
    results: dict[str, Any] = {}
    for key, t in (("refined", rows["t"]), ("unrefined", rows["t2"])):
        if len(labels):
            errs = pose_errors(rows["R_gt"], rows["t_gt"], rows["R"], t, labels, hit, points)
            results[key] = summarise(errs, labels, models, images=np.asarray(rows["image"]))
            results[key]["errors"] = errs
        else:
            results[key] = dict(classes={}, class_mean={}, pooled={}, class_mean_interval={})
    results["depth"] = _mean_depth(depth_rows)
    results["counts"] = dict(
        images=int(n_images),
        objects=len(labels),
        misses=int((~hit).sum()),
        t1_fallbacks=int((hit & ~rows["t1_valid"].astype(bool)).sum()) if len(labels) else 0,
        frames_per_second=float(fps),
    )
    return results


# ------------------------------------------------------------------------------ command line


def build_parser() -> argparse.ArgumentParser:
    """``bin/evaluate``'s flags: the config ones (``--workdir``, ``--config``, overrides), split,
    image limit and output folder."""
    from transpose_jax import config as config_lib

    p = argparse.ArgumentParser(
        prog="bin/evaluate",
        description="Evaluate a training run: ADD / ADD-S AUC, <0.1d, depth errors, tables, plots.",
    )
    config_lib.add_arguments(p, config_from_run=True)
    p.add_argument("--split", default=None, help="split to evaluate (default: data.splits[2])")
    p.add_argument("--max-images", type=int, default=None, help="evaluate the first N images only")
    p.add_argument(
        "--out",
        default=None,
        help="output folder (default: WORKDIR/eval_<split>, ':' as '_'; with --step, "
        "WORKDIR/eval_<split>_step<STEP>; _raw appended for a run's own parameters beside its "
        "average (config.eval.use_ema=False), _virtual under config.eval.virtual_camera)",
    )
    p.add_argument(
        "--step",
        type=int,
        default=None,
        help="the checkpoint step to score (default: the newest; the folders in "
        "WORKDIR/checkpoints)",
    )
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """``bin/evaluate``: score a run on a split and write its tables and plots; the exit code
    (0; 1 for a non-finite prediction, naming the image; 2 with a one-line error naming the
    flag, file or field)."""
    from transpose_jax import config as config_lib
    from transpose_jax import logs

    parser = build_parser()
    args, config = config_lib.parse_args(parser, argv)
    logs.setup_logging(args.verbosity)
    config_lib.warn_if_run_differs(args, config)
    if args.split is not None:  # a split folder's name (or BOP's `folder:scenes`), not a path
        parts = pathlib.PurePath(args.split).parts
        if not args.split.strip() or len(parts) != 1 or parts[0] in (".", ".."):
            parser.error(f"--split {args.split!r}: a split's name (test, val, train_real:44-47), "
                         "not a path; give another dataset with --config.data.root")  # fmt: skip
    try:
        evaluate(config, args.workdir, split=args.split, max_images=args.max_images,
                 out_dir=args.out, step=args.step)  # fmt: skip
    except config_lib.USER_ERRORS as e:
        parser.error(str(e))
    except NonFinitePredictionError as e:
        log.error("%s", e)
        return 1
    return 0
