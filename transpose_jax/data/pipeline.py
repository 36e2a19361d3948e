"""Input pipeline: dataset records -> fixed-shape numpy batches for the jitted train/eval steps.

Per example: decode (the reader), an optional in-plane rotation (training only,
:mod:`transpose_jax.data.augment`), resize to the network size with K updated
(:mod:`transpose_jax.data.resize`), colour augmentation (training only), ImageNet
normalisation, ground truth padded to ``max_objects`` with a ``valid`` mask and boxes as
normalised cxcywh (TransPose §III-A: the patch head regresses normalised boxes, DETR-style).
Per dataset: :func:`model_arrays` gives the model points ``[C, P, 3]`` the ShapeMatch loss
(eq. 7) and ADD(-S) use.

:class:`Loader` batches, prefetches on background threads so the train step does not wait,
orders examples deterministically from a seed with a fresh shuffle per epoch, shards them per
process (``process_index`` / ``process_count``) for multi-host runs, and exposes its position as
a JSON-serialisable ``state()`` that ``restore()`` resumes exactly (same batches, same
augmentation), for checkpoint resume.

Batch keys (numpy): image float32 [B, H, W, 3] (ImageNet-normalised, 0 on padding), depth
float32 [B, H, W] (m, 0 = invalid), K float32 [B, 3, 3], labels int32 [B, M], boxes float32
[B, M, 4] (normalised cxcywh of the unpadded image), boxes_xyxy float32 [B, M, 4] (pixels),
R float32 [B, M, 3, 3], t float32 [B, M, 3] (m), valid bool [B, M], mask bool [B, H, W]
(True = real pixel), id list[str]; with ``object_map`` also obj_map int16 [B, H, W] (index m
of the object visible at each pixel, −1 for none); with ``native_depth`` also native_depth
list[(depth float32 [h, w] m, K float64 [3, 3])], the record's own ground truth at the camera's
resolution (:func:`unresize_depth` brings a prediction there, as depth benchmarks score); with
``hidden`` also hidden list[dict(labels int [h], R [h, 3, 3], t [h, 3] m)], the record's annotated
objects without a visible pixel (no box: never targets), which the YCB-Video protocol scores,
and outside_view list[dict(labels, R, t)] alike, the objects a virtual camera's view left out.
Padded objects hold finite dummies (label 0, the whole-image box, R = I, t = (0, 0, 1)) and
``valid = False``.
"""

from __future__ import annotations

import collections
import concurrent.futures
import logging
import os
import pathlib
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import numpy as np

from transpose_jax import boxes as box_ops
from transpose_jax.config import ConfigError
from transpose_jax.data.augment import DEFAULT_AUGMENT, colour_jitter, rotate_in_plane
from transpose_jax.data.io import DatasetError
from transpose_jax.data.models import sample_surface, subsample_points
from transpose_jax.data.resize import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    RESIZE_MODES,
    network_intrinsics,
    note_left_out,
    renumber_objects,
    resize,
    resize_geometry,
    split_by_view,
)

log = logging.getLogger(__name__)

#: Batch keys that stay Python lists (per-image values of their own shapes), not stacked arrays.
LIST_KEYS = ("id", "native_depth", "hidden", "outside_view")
OVERFLOW_POLICIES = ("keep_most_visible", "error")
#: ``hidden`` of a record without hidden objects.
NO_HIDDEN = dict(labels=np.zeros(0, np.int64), R=np.zeros((0, 3, 3)), t=np.zeros((0, 3)))
DATASETS = ("bop", "ycbv", "kitti", "synthetic")
#: Reader options that only some ``data.dataset`` kinds read, with a hint for the others: set to
#: anything but their default (:data:`DEFAULT_READER_KEYS`) for another kind, they are refused
#: rather than ignored.
READER_KEYS: dict[str, tuple[tuple[str, ...], str]] = {
    "image_ids": (("bop", "synthetic"), ": list the frames to read in data.split_files instead"),
    "scenes": (("bop", "synthetic"), ": list the frames to read in data.split_files instead"),
    "obj_ids": (("bop", "synthetic"), ""),
    "symmetric_obj_ids": (("bop", "synthetic"), ": data.symmetric picks YCB-Video's set"),
    "symmetric": (("ycbv",), ": BOP datasets take data.symmetric_obj_ids (None: models_info)"),
    "objects_per_image": (("synthetic",), ""),
    "images_per_scene": (("synthetic",), ""),
    "rgb_noise": (("synthetic",), ""),
    "depth_noise": (("synthetic",), ""),
    "intrinsics": (("synthetic",), ": the dataset's own files give its cameras"),
    "models": (("synthetic",), ": a BOP dataset's models are its root/models folder"),
    "distance": (("synthetic",), ""),
    "backgrounds": (("synthetic",), ""),
    "depth_root": (("kitti",), ""),
    "depth_source": (("kitti",), ""),
    "split_files": (
        ("ycbv", "kitti"),
        ": a BOP split is its folder (select scenes with 'test:48-59' or data.scenes, images "
        "with data.image_ids)",
    ),
}
#: The synthetic generator's parameters that are config keys of the same name (``data.<name>``):
#: its errors about them are ConfigErrors naming the key.
CONFIG_NAMED = (
    "intrinsics", "models", "distance", "cues", "objects_per_image", "textures", "poses",
    "backgrounds",
    "preset", "rgb_noise", "depth_noise", "images_per_scene", "seed",
)  # fmt: skip
#: The values of :data:`READER_KEYS` that mean "not set" (besides None).
DEFAULT_READER_KEYS = {key: None for key in READER_KEYS} | {"symmetric": "ycbv", "split_files": {}}


def split_scenes(split: str) -> tuple[str, list[int] | None]:
    """A BOP split name with an optional scene selection: ``"train_real:0-43,60-91"`` →
    ``("train_real", [0, …, 43, 60, …, 91])``; ``"test"`` → ``("test", None)``. Lets the
    training and validation splits be disjoint scenes of one BOP split folder.

    Raises:
      ConfigError: a selection that is not comma-separated scene ids or ``a-b`` ranges.
    """
    folder, sep, spec = split.partition(":")
    if not sep:
        return split, None
    scenes: list[int] = []
    try:
        for part in spec.split(","):
            low, dash, high = part.strip().partition("-")
            first, last = int(low), int(high) if dash else int(low)
            if last < first:
                raise ValueError(part)
            scenes.extend(range(first, last + 1))
    except ValueError:
        raise ConfigError(
            f"data.splits entry {split!r}: expected <folder>:<scenes>, scenes as ids and "
            "ranges such as 0-43,60-91"
        ) from None
    return folder, scenes


def check_classes(
    models: Mapping[str, Any], num_classes: int, split: str, trained: bool = False
) -> None:
    """Refuse a dataset whose class count is not the detector's ``num_classes``: a label ≥ C
    would be scored as no-object (= C) or read out of range, and names would not line up.

    Args:
      models: the dataset's ``models`` (``names`` in class order).
      num_classes: ``config.model.num_classes``.
      split: the split's name, for the message.
      trained: the detector is a trained run's (``bin/evaluate``): its class count cannot change,
        so the message points at the dataset's classes alone.
    Raises:
      ConfigError: naming both counts and the keys that change either.
    """
    names = list(models["names"])
    if len(names) != int(num_classes):
        fix = (
            f"choose the run's {num_classes} classes with data.obj_ids / data.class_names (a "
            "trained detector's class count is fixed)"
            if trained
            else f"set model.num_classes={len(names)}, or choose the classes with data.obj_ids / "
            "data.class_names"
        )
        raise ConfigError(
            f"split {split!r}: the dataset has {len(names)} classes ({', '.join(map(str, names))}) "
            f"but config.model.num_classes={num_classes}; {fix}"
        )


def check_depth_range(depths: np.ndarray, max_depth: float, split: str) -> float:
    """Check ground-truth depth against the depth network's ``max_depth``: the loss and the
    metrics leave out every pixel at or beyond it (the network cannot predict it), so a bound set
    too low, or depth in the wrong unit, would train on a part of the image only, or on nothing.
    Training checks its first batch (no extra read).

    Args:
      depths: ``[B, H, W]`` metres (0 = invalid), e.g. a batch's ``depth``.
      max_depth: ``config.depth.max_depth``, metres.
      split: the split's name, for the messages.
    Returns:
      The fraction of the valid pixels at or beyond ``max_depth`` (0 without any). From 1 % on
      it is logged as a warning naming the key.
    Raises:
      ConfigError: every valid pixel lies at or beyond ``max_depth``.
    """
    depths = np.asarray(depths, np.float32)
    ok = np.isfinite(depths) & (depths > 0)
    valid = int(ok.sum())
    if valid == 0:
        return 0.0
    beyond = int((ok & (depths >= max_depth)).sum())
    fraction = beyond / valid
    where = (f"split {split!r}: {100 * fraction:.1f} % of the valid ground-truth depth pixels of "
             f"{len(depths)} images (farthest {float(depths[ok].max()):.2f} m) lie at or beyond "
             f"config.depth.max_depth={max_depth} m")  # fmt: skip
    if beyond == valid:
        raise ConfigError(
            f"{where}: the depth network would learn from no pixel; raise depth.max_depth, or "
            "check the depth's unit (BOP: depth_scale, mm a unit; metres expected here)"
        )
    if fraction >= 0.01:
        log.warning("%s: they are left out of the depth loss and the depth metrics; raise "
                    "depth.max_depth to learn them", where)  # fmt: skip
    return fraction


def model_arrays(models: Mapping[str, Any], num_points: int, seed: int) -> dict[str, np.ndarray]:
    """Per-class model arrays for the losses and metrics (jit-safe: numpy only, no names).

    Points are drawn uniformly from each class's surface (area-weighted triangles, uniform
    barycentric coordinates) when the dataset has meshes, else a random subset of its points;
    the draw depends only on ``(seed, class)``.

    Args:
      models: a dataset's ``models`` dict (names, points [C, P0, 3], symmetric, diameter,
        optional meshes).
      num_points: P of the result.
      seed: sampling seed.
    Returns:
      dict(points float32 [C, P, 3] m, symmetric bool [C], diameter float32 [C] m).
    """
    meshes = models.get("meshes") or [None] * len(models["points"])
    rows = [
        sample_surface(mesh, num_points, (seed, c))
        if mesh is not None
        else subsample_points(models["points"][c], num_points, (seed, c))
        for c, mesh in enumerate(meshes)
    ]
    return dict(
        points=np.stack(rows).astype(np.float32) if rows else np.zeros((0, num_points, 3), "f4"),
        symmetric=np.asarray(models["symmetric"], dtype=bool),
        diameter=np.asarray(models["diameter"], dtype=np.float32),
    )


def scoring_resize_mode(data_cfg: Mapping[str, Any], scores_objects: bool) -> str:
    """The resize of images that are scored: ``fit`` wherever objects are (validation, the
    refinement's calibration, ``bin/evaluate``), since ``crop`` would leave the objects outside
    its window unscored; ``data.resize_mode`` where only depth is (a KITTI run's own crop)."""
    mode = str(_cfg_get(data_cfg, "resize_mode", "fit"))
    return "fit" if scores_objects else mode


def sample_cameras(
    dataset: Sequence[Mapping[str, Any]], data_cfg: Mapping[str, Any], count: int = 32
) -> tuple[np.ndarray, np.ndarray]:
    """The network-input intrinsics (:func:`network_intrinsics` under ``data.image_size`` and
    ``data.resize_mode``) of up to ``count`` records spread evenly over ``dataset``, the
    cameras a run trains with, and the real (unpadded) window each image fills there.

    Each record is read (its image's size). A record that does not read is passed over: the
    loader meets it in its turn and says so there (on every process of a multi-host run alike,
    where this runs on the first alone).

    Returns:
      (float64 ``[n, 3, 3]``, int ``[n, 2]`` window ``(rh, rw)`` px), ``n`` the records read.
    """
    n = len(dataset)
    picks = np.unique(np.round(np.linspace(0, n - 1, min(count, n))).astype(int))
    size = tuple(int(v) for v in data_cfg["image_size"])
    mode = str(_cfg_get(data_cfg, "resize_mode", "fit"))
    Ks, windows = [], []
    for i in picks:
        try:
            record = dataset[int(i)]
        except Exception as error:  # the loader reports it, not this
            log.debug("camera of dataset record %d not read (%s)", int(i), error)
            continue
        hw = tuple(np.shape(record["image"])[:2])
        Ks.append(network_intrinsics(record["K"], hw, size, mode))
        nh, nw, _, _, ox, oy = resize_geometry(hw, size, mode)
        windows.append((min(nh - oy, size[0]), min(nw - ox, size[1])))
    if not Ks:
        return np.zeros((0, 3, 3)), np.zeros((0, 2), np.int64)
    return np.stack(Ks), np.asarray(windows, np.int64)


def _joined(
    a: Mapping[str, np.ndarray] | None, b: Mapping[str, np.ndarray]
) -> dict[str, np.ndarray] | None:
    """Two object sets (labels, R, t) as one; None where both are None or empty."""
    if a is None and not len(b["labels"]):
        return None
    if a is None:
        return dict(b)
    return {k: np.concatenate([np.asarray(a[k]).reshape((-1, *np.shape(b[k])[1:])), b[k]])
            for k in ("labels", "R", "t")}  # fmt: skip


def make_example(
    record: Mapping[str, Any],
    *,
    image_size: tuple[int, int],
    max_objects: int,
    rng: np.random.Generator | None = None,
    augment: Mapping | None = None,
    resize_mode: str = "fit",
    overflow: str = "keep_most_visible",
    warned: set[str] | None = None,
    object_map: bool = False,
    box: str = "visible",
    points: Sequence[np.ndarray] | None = None,
    camera: np.ndarray | None = None,
    camera_window: tuple[int, int] | None = None,
) -> dict[str, Any]:
    """One record -> one example of the batch layout (module docstring), without the batch axis.

    Args:
      record: a dataset record.
      image_size: network input ``(H, W)``.
      max_objects: M; GT is padded to it with ``valid``.
      rng: augmentation randomness (needed when ``augment`` is given).
      augment: augmentation strengths (:data:`~transpose_jax.data.augment.DEFAULT_AUGMENT`
        keys), or None for none. A ``rotate`` above 0 first turns the record in plane by
        α ~ U(−rotate, rotate) degrees (:func:`~transpose_jax.data.augment.rotate_in_plane`),
        then colour jitter follows the resize.
      resize_mode: ``fit`` or ``crop`` (see :func:`resize`).
      overflow: more than M objects -> ``keep_most_visible`` (the M with the largest
        visib_fract, in their original order, with a logged warning) or ``error``.
      warned: record ids already warned about (updated); their repeats are logged at debug level
        so that every epoch does not repeat the warning.
      object_map: also give ``obj_map`` int16 [H, W], the index (into the padded targets) of the
        object visible at each pixel, −1 for none — from the record's visible ``masks``, which
        it then needs (the ``coords`` loss term reads it).
      box, points: ``config.data.box`` and, per class, the model's points or mesh vertices
        ``[P_c, 3]`` (m), from which the rotation recomputes full boxes.
      camera: a virtual camera ``[3, 3]`` at ``image_size`` to see the record through instead
        of resizing it (:func:`resize`), or None; camera_window: the ``(rh, rw)`` of the input
        it fills (None: all).
    """
    if overflow not in OVERFLOW_POLICIES:
        raise ValueError(f"overflow={overflow!r}: expected one of {OVERFLOW_POLICIES}")
    if object_map and "masks" not in record:
        raise ValueError(
            f"{record['id']}: data.object_map=True needs the visible masks, and this reader gave "
            "none (the BOP and YCB-Video readers give them; KITTI has no objects)"
        )
    if augment is not None and augment.get("rotate", 0.0) > 0:
        if rng is None:
            raise ValueError("make_example: augment needs an rng")
        degrees = rng.uniform(-augment["rotate"], augment["rotate"])
        record, dropped = rotate_in_plane(record, degrees, box=box, points=points)
        if dropped:
            note_left_out(record["id"], dropped, "rotated out of the image by data.augment."
                           "rotate", "", "no loss in this training example")  # fmt: skip
    rec, (rh, rw) = resize(record, image_size, resize_mode, object_map, camera, camera_window)
    n = len(rec["labels"])
    keep = np.arange(n)
    if n > max_objects:
        if overflow == "error":  # a DatasetError: bin/train says it in one line, saved first
            raise DatasetError(
                f"{rec['id']}: {n} objects exceed max_objects={max_objects} "
                "(raise data.max_objects or set data.overflow='keep_most_visible')"
            )
        order = np.argsort(-np.asarray(rec["visib_fract"]), kind="stable")
        keep = np.sort(order[:max_objects])
        repeat = warned is not None and rec["id"] in warned
        (log.debug if repeat else log.warning)(
            "%s: %d objects exceed max_objects=%d; kept the %d most visible (data.overflow)",
            rec["id"], n, max_objects, max_objects,
        )  # fmt: skip
        if warned is not None:
            warned.add(rec["id"])
        n = max_objects
    extra = {}
    if object_map:
        kept = np.zeros(len(rec["labels"]), bool)
        kept[keep] = True
        extra["obj_map"] = renumber_objects(rec["obj_map"], kept)

    if "left_out" in rec:  # outside a virtual camera's view: the Loader's outside_view
        extra["left_out"] = rec["left_out"]
    image = rec["image"].astype(np.float32)
    image *= np.float32(1 / 255)
    if augment is not None:
        if rng is None:
            raise ValueError("make_example: augment needs an rng")
        image = colour_jitter(image, rng, augment)
    image -= IMAGENET_MEAN
    image *= 1 / IMAGENET_STD
    if not rec["mask"].all():
        image[~rec["mask"]] = 0.0

    M = max_objects
    labels = np.zeros(M, np.int32)
    xyxy = np.tile(np.array([0, 0, rw, rh], np.float32), (M, 1))
    R = np.tile(np.eye(3, dtype=np.float32), (M, 1, 1))
    t = np.tile(np.array([0, 0, 1], np.float32), (M, 1))
    valid = np.zeros(M, bool)
    labels[:n] = rec["labels"][keep]
    xyxy[:n] = rec["boxes"][keep]
    R[:n] = rec["R"][keep]
    t[:n] = rec["t"][keep]
    valid[:n] = True
    return dict(
        id=rec["id"],
        image=image.astype(np.float32),
        depth=rec["depth"],
        K=rec["K"].astype(np.float32),
        labels=labels,
        boxes_xyxy=xyxy,
        image_wh=np.array([rw, rh, rw, rh], np.float32),
        R=R,
        t=t,
        valid=valid,
        mask=rec["mask"],
        **extra,
    )


def collate(examples: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Stack examples into a batch; ``boxes`` = normalised cxcywh of ``boxes_xyxy``."""
    batch = {k: np.stack([e[k] for e in examples]) for k in examples[0] if k not in LIST_KEYS}
    batch.update({k: [e[k] for e in examples] for k in LIST_KEYS if k in examples[0]})
    wh = batch.pop("image_wh")[:, None, :]
    batch["boxes"] = np.asarray(box_ops.xyxy_to_cxcywh(batch["boxes_xyxy"] / wh), np.float32)
    return batch


def pad_batch(batch: Mapping[str, Any], size: int) -> tuple[dict[str, Any], int]:
    """A short (last) batch filled up to ``size`` with copies of its last image whose targets are
    padding (``valid`` False), so a jitted step keeps one shape and the copies add no object;
    returns (batch, the number of real images)."""
    n = len(batch["id"])
    out = dict(batch)
    if n == size:
        return out, n
    for k, v in batch.items():
        if k in LIST_KEYS:
            out[k] = list(v) + [v[-1]] * (size - n)
        else:
            out[k] = np.concatenate([v, np.repeat(v[-1:], size - n, axis=0)])
    if "valid" in out:
        out["valid"][n:] = False
    return out, n


class Loader:
    """Deterministic, shardable, resumable batch iterator with background prefetch.

    Order: epoch ``e`` visits ``permutation(len(dataset))`` drawn from ``(seed, e)`` (or the
    natural order without shuffling); process ``i`` of ``n`` takes every n-th entry starting at
    i (training first trims the permutation to a multiple of n, so every process makes the same
    number of batches). Example ``j`` of epoch ``e`` is augmented with the rng ``(seed, e, j)``,
    so batches do not depend on thread timing. Batches are built on ``num_threads`` worker
    threads, up to ``max(prefetch, num_threads)`` ahead of the consumer (image decoding and
    resizing release the GIL). An error while a worker prepares a batch (a record that cannot be
    read or made an example) is raised by ``next`` with a note naming the record (its index and
    id); the position then stays at that batch, so :meth:`state` and a retry agree.

    Args:
      dataset: a sequence of records (``len``, ``[i]``).
      batch_size: B (per process).
      image_size: network input ``(H, W)``.
      max_objects: M.
      train: training mode: shuffle, drop the last partial batch, colour augmentation, loop
        over epochs forever (each default can be overridden below).
      seed: order and augmentation seed.
      shuffle, drop_remainder: default to ``train``.
      num_epochs: epochs to run; None = forever when training, 1 otherwise.
      augment: augmentation strengths (True = :data:`DEFAULT_AUGMENT`, a dict overrides some,
        False/None = off). Only used when ``train``.
      resize_mode: ``fit`` | ``crop``; overflow: ``keep_most_visible`` | ``error``.
      prefetch: batches prepared ahead; num_threads: worker threads.
      process_index, process_count: this process's shard (default: ``jax.process_index()`` and
        ``jax.process_count()``).
      object_map: batches carry ``obj_map`` (:func:`make_example`; the dataset must give masks).
      native_depth: batches carry ``native_depth``, each record's depth and K as read (module
        docstring), for scoring depth at the camera's resolution.
      hidden: batches carry ``hidden``, each record's annotated objects without a visible pixel
        (module docstring; an empty set for a reader that gives none), and ``outside_view``,
        those outside the view of a virtual ``camera`` (empty without one).
      box: ``config.data.box`` of the dataset's records: how an in-plane rotation
        (``augment["rotate"]``) recomputes their boxes (with ``box="full"`` from the dataset's
        ``models["points"]``).
      camera: a virtual camera ``[3, 3]`` at ``image_size`` every record is seen through
        (:func:`resize`), or None to resize them; camera_window: the ``(rh, rw)`` of the input
        it fills (a training image's real window; None: all).
    """

    def __init__(
        self,
        dataset: Sequence,
        *,
        batch_size: int,
        image_size: tuple[int, int],
        max_objects: int,
        train: bool = False,
        seed: int = 0,
        shuffle: bool | None = None,
        drop_remainder: bool | None = None,
        num_epochs: int | None = None,
        augment: bool | Mapping | None = True,
        resize_mode: str = "fit",
        overflow: str = "keep_most_visible",
        prefetch: int = 2,
        num_threads: int = 2,
        process_index: int | None = None,
        process_count: int | None = None,
        object_map: bool = False,
        native_depth: bool = False,
        box: str = "visible",
        hidden: bool = False,
        camera: np.ndarray | None = None,
        camera_window: tuple[int, int] | None = None,
    ) -> None:
        if process_index is None or process_count is None:
            import jax

            process_index = jax.process_index() if process_index is None else process_index
            process_count = jax.process_count() if process_count is None else process_count
        if not 0 <= process_index < process_count:
            raise ValueError(f"process_index={process_index} not in [0, {process_count})")
        if batch_size < 1 or max_objects < 1:
            raise ValueError(f"batch_size={batch_size} and max_objects={max_objects} must be >= 1")
        if resize_mode not in RESIZE_MODES:
            raise ValueError(f"resize_mode={resize_mode!r}: expected one of {RESIZE_MODES}")
        if overflow not in OVERFLOW_POLICIES:
            raise ValueError(f"overflow={overflow!r}: expected one of {OVERFLOW_POLICIES}")
        self.dataset = dataset
        self.batch_size = int(batch_size)
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.max_objects = int(max_objects)
        self.train = bool(train)
        self.seed = int(seed)
        self.shuffle = self.train if shuffle is None else bool(shuffle)
        self.drop_remainder = self.train if drop_remainder is None else bool(drop_remainder)
        self.num_epochs = num_epochs if num_epochs is not None else (None if train else 1)
        if hasattr(augment, "to_dict"):  # an ml_collections ConfigDict section
            augment = augment.to_dict()
        if augment is True:
            augment = dict(DEFAULT_AUGMENT)
        elif isinstance(augment, Mapping):
            unknown = set(augment) - set(DEFAULT_AUGMENT)
            if unknown:
                raise ValueError(
                    f"augment keys {sorted(unknown)}: valid are {list(DEFAULT_AUGMENT)}"
                )
            augment = {**DEFAULT_AUGMENT, **augment}
        elif augment in (False, None):
            augment = None
        else:
            raise ValueError(f"augment={augment!r}: expected a bool or a dict of strengths")
        self.augment = augment if self.train else None
        self.box = box
        self._points = None
        if self.augment and self.augment["rotate"] > 0 and box == "full":
            models = getattr(dataset, "models", None)
            if not models or "points" not in models:
                raise ValueError(
                    "config.data.augment.rotate with data.box='full' recomputes the boxes from "
                    "the model points, and this dataset has no models['points']"
                )
            # a mesh's vertices hold its projected extent exactly, a point sample only nearly
            meshes = models.get("meshes") or [None] * len(models["points"])
            self._points = [
                np.asarray(models["points"][c] if mesh is None else mesh[0], np.float64)
                for c, mesh in enumerate(meshes)
            ]
        self.resize_mode = resize_mode
        self.camera = None if camera is None else np.asarray(camera, np.float64)
        self.camera_window = None if camera_window is None else tuple(int(v) for v in camera_window)
        self.overflow = overflow
        self.object_map = bool(object_map)
        self.native_depth = bool(native_depth)
        self.hidden = bool(hidden)
        self.process_index, self.process_count = int(process_index), int(process_count)
        self._depth = max(int(prefetch), int(num_threads), 1)
        self._pool = concurrent.futures.ThreadPoolExecutor(
            max_workers=max(1, int(num_threads)), thread_name_prefix="transpose-loader"
        )
        self._epoch, self._batch = 0, 0  # position of the next batch handed out
        self._queued: collections.deque = collections.deque()
        self._next_submit = (0, 0)
        self._orders: dict[int, np.ndarray] = {}
        self._targets: list[int] | None = None  # the dataset's target counts, once asked
        self._warned: set[str] = set()
        if len(self) == 0:
            raise ValueError(
                f"{len(dataset)} records give no batch of {self.batch_size} for process "
                f"{self.process_index}/{self.process_count} (drop_remainder={self.drop_remainder})"
            )

    # ---- order -------------------------------------------------------------------------------
    def _shard(self, epoch: int) -> np.ndarray:
        """Dataset indices this process visits in ``epoch``, in order."""
        if epoch not in self._orders:
            n = len(self.dataset)
            if self.shuffle:
                order = np.random.default_rng([self.seed, epoch]).permutation(n)
            else:
                order = np.arange(n)
            if self.drop_remainder:
                order = order[: n - n % self.process_count]
            if len(self._orders) >= 2:  # the consumer's and the producer's epochs suffice
                self._orders.pop(min(self._orders))
            self._orders[epoch] = order[self.process_index :: self.process_count]
        return self._orders[epoch]

    def __len__(self) -> int:
        """Batches per epoch for this process."""
        n = len(self.dataset)
        used = n - n % self.process_count if self.drop_remainder else n
        size = len(range(self.process_index, used, self.process_count))  # the same every epoch
        return size // self.batch_size if self.drop_remainder else -(-size // self.batch_size)

    def _batch_indices(self, epoch: int, batch: int) -> np.ndarray:
        shard = self._shard(epoch)
        return shard[batch * self.batch_size : (batch + 1) * self.batch_size]

    def _advance(self, pos: tuple[int, int]) -> tuple[int, int]:
        epoch, batch = pos
        return (epoch + 1, 0) if batch + 1 >= len(self) else (epoch, batch + 1)

    def _finished(self, pos: tuple[int, int]) -> bool:
        return self.num_epochs is not None and pos[0] >= self.num_epochs

    # ---- work --------------------------------------------------------------------------------
    def _build(self, epoch: int, indices: np.ndarray) -> dict[str, Any]:
        """The batch of dataset ``indices``; an error of a record (reading it, or
        :func:`make_example`) is raised with a note naming the record: its index and id."""
        examples = []
        for j in indices:
            record = None
            try:
                rng = np.random.default_rng([self.seed, epoch, int(j)]) if self.augment else None
                record = self.dataset[int(j)]
                examples.append(
                    make_example(
                        record,
                        image_size=self.image_size,
                        max_objects=self.max_objects,
                        rng=rng,
                        augment=self.augment,
                        resize_mode=self.resize_mode,
                        camera=self.camera,
                        camera_window=self.camera_window,
                        overflow=self.overflow,
                        warned=self._warned,
                        object_map=self.object_map,
                        box=self.box,
                        points=self._points,
                    )
                )
                if self.native_depth:
                    depth, K = np.asarray(record["depth"], np.float32), record["K"]
                    examples[-1]["native_depth"] = (depth, np.asarray(K, "f8"))
                left_out = examples[-1].pop("left_out", None)
                if self.hidden:
                    hidden = record.get("hidden", NO_HIDDEN)
                    if self.camera is not None:  # hidden objects beyond the view: misses too
                        window = self.camera_window or self.image_size
                        hidden, beyond = split_by_view(hidden, self.camera, window)
                        left_out = _joined(left_out, beyond)
                    examples[-1]["hidden"] = hidden
                    examples[-1]["outside_view"] = NO_HIDDEN if left_out is None else left_out
            except Exception as error:
                name = record.get("id") if isinstance(record, Mapping) else None
                error.add_note(
                    f"loader: while preparing dataset record {int(j)}"
                    + (f" (id {name!r})" if name is not None else "")
                    + f", epoch {epoch}"
                )
                raise
        return collate(examples)

    def _fill(self) -> None:
        while len(self._queued) < self._depth and not self._finished(self._next_submit):
            epoch, batch = self._next_submit
            indices = self._batch_indices(epoch, batch)
            self._queued.append(self._pool.submit(self._build, epoch, indices))
            self._next_submit = self._advance(self._next_submit)

    def __iter__(self) -> Iterator[dict[str, Any]]:
        return self

    def __next__(self) -> dict[str, Any]:
        if self._finished((self._epoch, self._batch)):
            raise StopIteration
        self._fill()
        try:
            batch = self._queued.popleft().result()
        except BaseException:
            # the position stays at the failed batch, so state() and the next call agree: a
            # retry builds that batch again instead of handing out the one after it
            self._reset((self._epoch, self._batch))
            raise
        self._epoch, self._batch = self._advance((self._epoch, self._batch))
        self._fill()
        return batch

    # ---- resume ------------------------------------------------------------------------------
    def state(self) -> dict[str, Any]:
        """JSON-serialisable position: the next batch is batch ``batch`` of epoch ``epoch``.

        The same on every process of a multi-host run (they step together through shards of
        one permutation), so the state process 0 saves resumes each process on its own shard;
        it holds ``process_count``, not this process's index. Where the dataset counts its
        targets (``target_counts``: the BOP and YCB-Video readers), ``targets`` holds them per
        class, so that a resume onto other images of the same count is told apart."""
        if self._targets is None:
            counts = getattr(self.dataset, "target_counts", None)
            self._targets = [int(c) for c in counts()] if callable(counts) else []
        return dict(
            epoch=self._epoch,
            batch=self._batch,
            seed=self.seed,
            num_records=len(self.dataset),
            batch_size=self.batch_size,
            process_count=self.process_count,
            **({"targets": self._targets} if self._targets else {}),
        )

    def restore(self, state: Mapping[str, Any]) -> None:
        """Resume at ``state`` (from :meth:`state`, of any process of the run); the same
        settings are required, and the same target objects per class where both count them
        (a state saved before ``targets`` existed is not compared)."""
        mine = self.state()
        for key in ("seed", "num_records", "batch_size", "process_count"):
            if key not in state or int(state[key]) != mine[key]:
                raise ValueError(
                    f"loader state {key}={state.get(key)!r} does not match this loader's "
                    f"{mine[key]}"
                )
        if "targets" in state and "targets" in mine and list(state["targets"]) != mine["targets"]:
            raise ValueError(
                f"the training split's target objects per class were {list(state['targets'])} "
                f"when the run was saved and are {mine['targets']} now: its images or their "
                "annotations changed"
            )
        epoch, batch = int(state["epoch"]), int(state["batch"])
        if not 0 <= batch < len(self):
            raise ValueError(f"loader state batch={batch} not in [0, {len(self)})")
        self._reset((epoch, batch))

    def _reset(self, pos: tuple[int, int]) -> None:
        """Drop the prepared batches (waiting for those already running) and make ``pos``
        the next batch handed out."""
        for future in self._queued:
            future.cancel()
        for future in self._queued:
            if not future.cancelled():
                concurrent.futures.wait([future])
        self._queued.clear()
        self._epoch, self._batch = pos
        self._next_submit = pos

    def close(self) -> None:
        """Stop the worker threads (pending batches are dropped)."""
        for future in self._queued:
            future.cancel()
        self._queued.clear()
        self._pool.shutdown(wait=True, cancel_futures=True)

    def __enter__(self) -> Loader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _cfg_get(cfg: Mapping, key: str, default: Any = None) -> Any:
    return cfg[key] if key in cfg and cfg[key] is not None else default


def _missing_split(split: str, path: pathlib.Path, present: Sequence[str]) -> str:
    """The message for a split name that names nothing (a typo in ``--split`` or
    ``data.splits``), with the splits the dataset has."""
    have = f"; the dataset has {', '.join(present)}" if present else ""
    example = ""
    if present and len(present) < 3:  # a BOP download: train_pbr and test, no validation folder
        train = next((p for p in present if p.startswith("train")), present[0])
        test = next((p for p in present if p.startswith("test")), present[-1])
        example = (
            f" (data.splits names the train, validation and test splits; a split entry "
            f"may take scenes, e.g. ('{train}:0-44', '{train}:45-49', '{test}'))"
        )
    return (f"split {split!r} (config.data.splits, or bin/evaluate's --split): {path} not "
            f"found{have}{example}")  # fmt: skip


#: ``config.data`` keys the synthetic generator takes beside the image counts, seed, size and
#: preset or models (``synthetic.ensure``'s parameters).
GENERATOR_KEYS = ("objects_per_image", "images_per_scene", "rgb_noise", "depth_noise", "textures",
                  "poses", "cues", "intrinsics", "distance", "backgrounds")  # fmt: skip
#: Every ``config.data`` key that decides what a synthetic dataset's images are.
RENDER_KEYS = ("root", "preset", "models", "num_images", "seed", "render_size", *GENERATOR_KEYS)


def build_dataset(data_cfg: Mapping[str, Any], split: str) -> Sequence[dict[str, Any]]:
    """The dataset of config section ``data`` for ``split`` (a split / image-set name).

    ``data.dataset`` selects the reader:

    - ``bop``: ``BOPDataset(root, split, scenes, image_ids, min_visib_fract, obj_ids,
      class_names, symmetric_obj_ids, box, masks=object_map)``; ``split`` is the BOP split folder
      (``test``, ``train_pbr``, …), optionally with its own scenes (``train_real:44-47``,
      :func:`split_scenes`). ``scenes`` applies to every split, so it is refused when
      ``splits`` name different folders (scene ids are a folder's own); ``image_ids`` (a BOP
      targets JSON, say) restricts the test split ``splits[2]`` only (building another split
      with it set logs a warning that the split is read whole).
    - ``ycbv``: ``YCBVideo(root, frames=split_files[split] or root/image_sets/<split>.txt,
      classes, symmetric, box, min_visib_fract)``.
    - ``kitti``: ``KITTIDepth(root, files=split_files[split] or root/<split>.txt, depth_root,
      source, split)``; in the object layout a split without a list is refused unless its entry
      is ``'all'``.
    - ``synthetic``: ``synthetic.ensure(root, preset, num_images, seed, image_size=render_size)``
      generates the BOP dataset when missing (``num_images`` a total or (train, val, test)
      counts; ``objects_per_image``, ``images_per_scene``, ``rgb_noise``, ``depth_noise``,
      ``textures``, ``poses``, ``cues``, ``intrinsics`` passed when set), then it is opened as
      ``bop`` with ``split`` (train | val | test). A dataset there made with other settings is
      replaced only with ``regenerate`` True; otherwise :class:`ConfigError` names the
      differences.

    Keys that a config does not set (or sets to None) take the readers' defaults.

    Raises:
      ConfigError: ``image_ids`` set for a ``ycbv`` or ``kitti`` dataset, which have no BOP
        image ids; a synthetic dataset in ``root`` made with other settings; bad splits.
    """
    from transpose_jax.data.bop import BOPDataset
    from transpose_jax.data.kitti import KITTIDepth, MissingSplitList
    from transpose_jax.data.ycbv import YCBVideo

    kind = data_cfg["dataset"]
    if kind not in DATASETS:
        raise ValueError(f"data.dataset={kind!r}: expected one of {DATASETS}")
    root = pathlib.Path(data_cfg["root"]).expanduser()  # "--config.data.root=~/d": no shell did
    split_files = dict(_cfg_get(data_cfg, "split_files", {}))
    named = set(_cfg_get(data_cfg, "splits", (split,))) | {split}
    stray = sorted(set(split_files) - named)
    if stray and (tuple(stray), kind) not in _WARNED_SPLIT_FILES:
        _WARNED_SPLIT_FILES.add((tuple(stray), kind))
        log.warning("config.data.split_files names %s, no split of config.data.splits=%s: "
                    "unread (a misspelt split name?)", stray, sorted(named))  # fmt: skip
    for key, (readers, instead) in READER_KEYS.items():
        value = _cfg_get(data_cfg, key)
        if hasattr(value, "to_dict"):  # a ConfigDict compares unequal to a dict
            value = value.to_dict()
        if kind not in readers and value not in (None, DEFAULT_READER_KEYS[key]):
            if key == "symmetric_obj_ids" and kind == "ycbv":  # configs/ycbv_paper.py's BOP set
                instead += "; a BOP config read as ycbv needs --config.data.symmetric_obj_ids=None"
            raise ConfigError(
                f"data.{key}={data_cfg[key]!r} is read for data.dataset "
                f"{' and '.join(repr(r) for r in readers)} only, not {kind!r}{instead}"
            )
    if kind != "synthetic":
        _warn_synthetic_keys(data_cfg, kind)
    image_ids = _cfg_get(data_cfg, "image_ids")
    if kind in ("bop", "synthetic"):
        if kind == "synthetic":
            from transpose_jax.data import synthetic

            num_images = data_cfg["num_images"]
            extra = {}
            if isinstance(num_images, Sequence):  # (train, val, test) image counts
                if len(num_images) != 3 or min(num_images) < 0:
                    raise ValueError(f"data.num_images={num_images!r}: expected (train, val, test)")
                total = int(sum(num_images))
                extra["split_fractions"] = tuple(n / total for n in num_images)
                num_images = total
            for key in GENERATOR_KEYS:
                if _cfg_get(data_cfg, key) is not None:
                    extra[key] = data_cfg[key]
            preset = data_cfg["preset"]
            if _cfg_get(data_cfg, "models") is not None:
                if preset not in (None, "fruit"):
                    raise ConfigError(
                        f"config.data.models={data_cfg['models']!r} and config.data.preset="
                        f"{preset!r}: the objects are a models folder's or a preset's; give one"
                    )
                preset, extra["models"] = None, data_cfg["models"]
            for key in ("models", "backgrounds"):  # the dataset keeps a copy of both
                if key in extra:
                    extra[key] = _or_copy(extra[key], root / key, key)
            try:
                synthetic.ensure(
                    root,
                    replace=bool(_cfg_get(data_cfg, "regenerate", False)),
                    preset=preset,
                    num_images=num_images,
                    seed=data_cfg["seed"],
                    image_size=tuple(data_cfg["render_size"]),
                    **extra,
                )
            except synthetic.DatasetMismatch as e:
                raise ConfigError(
                    f"data.root={str(root)!r} holds a synthetic dataset made with other settings "
                    f"({e.what}); choose another data.root, or set data.regenerate=True to "
                    "replace it (other runs reading it would see the new data)"
                ) from e
            except ValueError as e:
                if str(e).split(":")[0] in CONFIG_NAMED:  # parameters named as data.<name>
                    raise ConfigError(f"config.data.{e}") from None
                raise
        folder, scenes = split_scenes(split)
        splits = list(_cfg_get(data_cfg, "splits", (split,)))
        folders = sorted({split_scenes(s)[0] for s in splits})
        if _cfg_get(data_cfg, "scenes") is not None and len(folders) > 1:
            raise ConfigError(
                f"config.data.scenes={data_cfg['scenes']!r} would select the same scene ids in "
                f"every split, but config.data.splits={tuple(splits)!r} read the folders "
                f"{', '.join(folders)}, whose scenes differ; name each split's scenes in its "
                "entry instead (e.g. 'train_real:0-43')"
            )
        if root.is_dir() and not (root / folder).is_dir():
            present = sorted(
                p.name
                for p in root.iterdir()
                if p.is_dir() and any(c.is_dir() and c.name.isdecimal() for c in p.iterdir())
            )  # scene folders: a split
            raise ConfigError(_missing_split(split, root / folder, present))
        test_split = len(splits) < 3 or split == splits[2]
        if image_ids is not None and not test_split:
            log.info("data.image_ids restricts the test split (data.splits[2]=%r) only: split "
                     "%r is read whole", splits[2], split)  # fmt: skip
        elif test_split and isinstance(image_ids, str | os.PathLike):
            image_ids = _under_root(image_ids, root)
        return BOPDataset(
            root,
            folder,
            scenes=scenes if scenes is not None else _cfg_get(data_cfg, "scenes"),
            image_ids=image_ids if test_split else None,
            min_visib_fract=_cfg_get(data_cfg, "min_visib_fract", 0.0),
            obj_ids=_cfg_get(data_cfg, "obj_ids"),
            class_names=_cfg_get(data_cfg, "class_names"),
            symmetric_obj_ids=_cfg_get(data_cfg, "symmetric_obj_ids"),
            box=_cfg_get(data_cfg, "box", "visible"),
            # the pipeline needs the masks only for data.object_map and, in the training split,
            # the in-plane rotation's boxes: else no mask PNG decoded
            masks=bool(_cfg_get(data_cfg, "object_map", False))
            or (split == splits[0] and rotate_strength(data_cfg) > 0),
        )
    if kind == "ycbv":
        frames = split_files.get(split, root / "image_sets" / f"{split}.txt")
        if split not in split_files and root.is_dir() and not pathlib.Path(frames).is_file():
            sets = root / "image_sets"
            present = sorted(p.stem for p in sets.glob("*.txt")) if sets.is_dir() else []
            raise ConfigError(_missing_split(split, pathlib.Path(frames), present))
        return YCBVideo(
            root,
            frames=frames,
            classes=_cfg_get(data_cfg, "class_names"),
            symmetric=_cfg_get(data_cfg, "symmetric", "ycbv"),
            box=_cfg_get(data_cfg, "box", "visible"),
            min_visib_fract=_cfg_get(data_cfg, "min_visib_fract", 0.0),
        )
    files = split_files.get(split)
    if files is None and (root / f"{split}.txt").is_file():
        files = root / f"{split}.txt"
    try:
        return KITTIDepth(
            root,
            files=files,
            depth_root=_cfg_get(data_cfg, "depth_root"),
            source=_cfg_get(data_cfg, "depth_source"),
            split=split,
        )
    except MissingSplitList as e:
        raise ConfigError(
            f"data.dataset=kitti, split {split!r}: {e}; put the list (BTS/AdaBins lines "
            f"'<image> <depth> <focal>' or monodepth2 lines '<date>/<drive> <frame> l|r') at "
            f"{root / (split + '.txt')}, or name it in data.split_files[{split!r}] in a config file"
        ) from e


#: The synthetic generator's keys that have a value of their own by default (so not in
#: READER_KEYS, whose keys refuse anything but None for other datasets): set otherwise for a
#: ``bop`` / ``ycbv`` / ``kitti`` dataset they are warned about as unread, once per value — a
#: fruit config turned to data.dataset=bop keeps its num_images, which the BOP split ignores.
SYNTHETIC_KEYS = ("preset", "num_images", "render_size", "textures", "poses", "cues",
                  "regenerate")  # fmt: skip
_WARNED_SYNTHETIC: set[tuple[str, str]] = set()
_WARNED_SPLIT_FILES: set[tuple[tuple[str, ...], str]] = set()


def _or_copy(value: str, copy: pathlib.Path, key: str) -> str:
    """``value``, the ``data.<key>`` folder a synthetic dataset was rendered from, or where it is
    not a folder here (evaluating, predicting or resuming on another machine) the dataset's own
    copy of its files, ``copy``, which digests as that folder did."""
    if not pathlib.Path(value).expanduser().is_dir() and copy.is_dir():
        log.warning("config.data.%s=%r is not a folder here: reading %s, the copy of its files in "
                    "data.root's dataset", key, value, copy)  # fmt: skip
        return str(copy)
    return value


def _warn_synthetic_keys(data_cfg: Mapping[str, Any], kind: str) -> None:
    """Warn about the :data:`SYNTHETIC_KEYS` set off their defaults for a ``kind`` dataset."""
    from transpose_jax.config import default_config

    defaults = default_config().data
    for key in SYNTHETIC_KEYS:
        value = _cfg_get(data_cfg, key, defaults[key])
        value = tuple(value) if isinstance(value, list) else value
        if value != defaults[key] and (key, repr(value)) not in _WARNED_SYNTHETIC:
            _WARNED_SYNTHETIC.add((key, repr(value)))
            log.warning("config.data.%s=%r is read for synthetic datasets only: unread for "
                        "data.dataset=%r", key, value, kind)  # fmt: skip


def _under_root(path: str | os.PathLike, root: pathlib.Path) -> pathlib.Path:
    """``config.data.image_ids``'s file: as given, or else under ``data.root`` for a relative
    path (where BOP keeps ``test_targets_bop19.json``).

    Raises:
      ConfigError: neither exists, naming both places and how to score every image instead.
    """
    given = pathlib.Path(path)
    if given.is_file() or given.is_absolute():
        return given
    if (root / given).is_file():
        return root / given
    raise ConfigError(
        f"config.data.image_ids={str(path)!r}: no such file, nor {root / given} under data.root; "
        "give a BOP targets JSON or a YCB-Video frame list (YCB-Video's image_sets/keyframe.txt "
        "lists the protocol's 2,949 test keyframes), or --config.data.image_ids=None to score "
        "every image of the test split"
    )


def rotate_strength(data_cfg: Mapping[str, Any]) -> float:
    """``config.data.augment``'s in-plane rotation strength in degrees (0: off)."""
    augment = _cfg_get(data_cfg, "augment", True)
    if hasattr(augment, "to_dict"):
        augment = augment.to_dict()
    return float(augment.get("rotate", 0.0)) if isinstance(augment, Mapping) else 0.0


def build_loader(
    dataset: Sequence, data_cfg: Mapping[str, Any], *, train: bool, **overrides: Any
) -> Loader:
    """A :class:`Loader` for ``dataset`` with the settings of config section ``data``.

    Reads image_size, max_objects, batch_size, seed, augment, prefetch and (when set)
    num_threads, resize_mode, overflow, object_map, box; ``overrides`` replace any Loader
    argument (e.g. ``batch_size`` for evaluation, ``num_epochs``).
    """
    kwargs: dict[str, Any] = dict(
        batch_size=data_cfg["batch_size"],
        image_size=tuple(data_cfg["image_size"]),
        max_objects=data_cfg["max_objects"],
        train=train,
        seed=data_cfg["seed"],
        augment=_cfg_get(data_cfg, "augment", True),
        prefetch=_cfg_get(data_cfg, "prefetch", 2),
        num_threads=_cfg_get(data_cfg, "num_threads", 2),
        resize_mode=_cfg_get(data_cfg, "resize_mode", "fit"),
        overflow=_cfg_get(data_cfg, "overflow", "keep_most_visible"),
        object_map=bool(_cfg_get(data_cfg, "object_map", False)),
        box=_cfg_get(data_cfg, "box", "visible"),
    )
    kwargs.update(overrides)
    return Loader(dataset, **kwargs)
