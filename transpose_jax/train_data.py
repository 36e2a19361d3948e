"""The splits a training run reads, built from ``config.data`` and checked before the first step.

:func:`build_datasets` gives the training split and, where validation or the refinement's
calibration reads it, the validation split; a split of less than one batch, without depth for
a depth network, without a target object or with more objects an image than queries is one
error naming the config key. The test split (which ``bin/evaluate`` scores) is read once too, and
splits sharing images are warned about, so that such mistakes stop the run now, not after it.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from typing import Any

import jax
import ml_collections
import numpy as np

from transpose_jax import config as config_lib

log = logging.getLogger(__name__)


def check_targets(ds: Any, name: str, data_cfg: Mapping[str, Any]) -> None:
    """Refuse a split the detector would learn (or be scored) on without one target object, and
    name the classes it has no target of (a class the training split lacks is never learnt: its
    scores, in the validation split, are those of a class never seen).

    Datasets that can count their targets from their annotation files alone (``target_counts``:
    the BOP layout, which the synthetic fruit use, and YCB-Video's) are checked; the others are
    read as they are.
    """
    if not hasattr(ds, "target_counts"):
        return
    counts = np.asarray(ds.target_counts())
    count = int(counts.sum())
    index = 0 if name == "train" else 1
    where = f"config.data.splits[{index}]={data_cfg['splits'][index]!r}"
    if count == 0:
        of = (
            f"of config.data.obj_ids={data_cfg.get('obj_ids')!r} and "
            if data_cfg.get("dataset") in ("bop", "synthetic")
            else ""
        )
        raise config_lib.ConfigError(
            f"the {name} split ({where}) has {len(ds)} images but no target object: none is "
            f"{of}at least config.data.min_visib_fract={data_cfg.get('min_visib_fract')} "
            "visible; the detector would learn to find nothing"
        )
    log.info("%s split: %d images, %d target objects", name, len(ds), count)
    absent = [str(n) for n, k in zip(ds.class_names, counts, strict=True) if k == 0]
    if absent:
        log.warning("%s split (%s): no target object of %d of its %d classes: %s%s", name, where,
                    len(absent), len(counts), ", ".join(absent[:10]),
                    " (the detector never learns them)" if name == "train" else
                    " (the validation's class means leave them out)")  # fmt: skip


def build_datasets(
    config: ml_collections.ConfigDict, datasets: Mapping[str, Any] | None, networks: tuple[str, ...]
) -> dict[str, Any]:
    """``{"train": ..., "val": ...}``: the given ones, the rest built from ``config.data``
    (``val`` only where validation or the refinement's calibration reads it), each checked: at
    least one batch of images, the model's classes, a target object, no more objects per image
    than queries."""
    from transpose_jax.data import pipeline

    data_cfg = config.data.to_dict()
    global_batch = int(data_cfg["batch_size"])
    given = bool(datasets)
    datasets = dict(datasets or {})
    if "train" not in datasets:
        datasets["train"] = pipeline.build_dataset(data_cfg, data_cfg["splits"][0])
    train_ds = datasets["train"]
    refinement = "detector" in networks and "depth" in networks
    if "val" not in datasets and (int(config.train.eval_every) > 0 or refinement):
        datasets["val"] = pipeline.build_dataset(data_cfg, data_cfg["splits"][1])
    if not given:  # splits passed in need not be the config's
        check_test_split(data_cfg, float(config.eval.min_visib_fract))
        warn_unheld(data_cfg["splits"], str(data_cfg["dataset"]))
    if refinement and data_cfg["splits"][1] == data_cfg["splits"][2]:
        log.warning("config.data.splits: the refinement is calibrated on %r, the split the "
                    "tables report; hold out training scenes instead (e.g. 'train_real:44-47')",
                    data_cfg["splits"][1])  # fmt: skip
    per_process = global_batch // jax.process_count()
    if len(train_ds) < global_batch:
        raise config_lib.ConfigError(
            f"the training split (config.data.splits[0]={data_cfg['splits'][0]!r}) has "
            f"{len(train_ds)} images, fewer than one batch of config.data.batch_size="
            f"{global_batch}"
        )
    if "val" in datasets and len(datasets["val"]) < per_process * jax.process_count():
        raise config_lib.ConfigError(
            f"the validation split (config.data.splits[1]={data_cfg['splits'][1]!r}) has "
            f"{len(datasets['val'])} images, fewer than one batch of config.data.batch_size="
            f"{global_batch}: validation and the refinement's calibration need at least one"
        )
    if "val" in datasets and int(config.train.eval_every) > 0:
        whole = len(datasets["val"]) // global_batch  # validation scores whole batches only
        if whole < int(config.train.eval_batches):
            log.info("validation scores the %d whole batches of %d images the validation split "
                     "(%d images) gives, fewer than config.train.eval_batches=%d", whole,
                     global_batch, len(datasets["val"]), config.train.eval_batches)  # fmt: skip
    if "depth" in networks and not getattr(train_ds, "has_depth", True):
        raise config_lib.ConfigError(
            f"the training split (config.data.splits[0]={data_cfg['splits'][0]!r}) has no "
            f"depth/ folder in any scene: the depth network of config.train.stage="
            f"{config.train.stage!r} would learn from no pixel; train the detector alone "
            "(config.train.stage='detector')"
        )
    if "detector" in networks:
        for name, ds in datasets.items():
            pipeline.check_classes(ds.models, int(config.model.num_classes), name)
            check_targets(ds, name, data_cfg)
        if int(data_cfg["max_objects"]) > int(config.model.num_queries):
            raise config_lib.ConfigError(
                f"config.data.max_objects={data_cfg['max_objects']} exceeds "
                f"config.model.num_queries={config.model.num_queries}: objects beyond the "
                "queries would get no loss; lower data.max_objects (images with more objects "
                "then follow data.overflow, which warns) or raise model.num_queries"
            )
    return datasets


def warn_unheld(splits: Sequence[str], dataset: str) -> None:
    """Warn when ``config.data.splits``' training split shares images with its validation or
    test split: the same name, or for a BOP folder (``bop``, ``synthetic``) scene selections of
    one folder that overlap (``train_real:0-47`` and ``train_real:44-47``,
    ``pipeline.split_scenes``)."""
    from transpose_jax.data import pipeline

    def overlap(a: str, b: str) -> bool:
        if a == b:
            return True
        if dataset not in ("bop", "synthetic"):
            return False
        (fa, sa), (fb, sb) = pipeline.split_scenes(a), pipeline.split_scenes(b)
        return fa == fb and (sa is None or sb is None or bool(set(sa) & set(sb)))

    train, *others = splits
    same = [name for name, split in zip(("validation", "test"), others, strict=False)
            if overlap(train, split)]  # fmt: skip
    if same:
        log.warning("config.data.splits: the training split %r shares images with the %s "
                    "split, whose scores then measure images the networks trained on",
                    train, " and ".join(same))  # fmt: skip


def check_test_split(data_cfg: Mapping[str, Any], min_visib_fract: float) -> None:
    """Read the test split (``data.splits[2]``, which ``bin/evaluate`` scores) once before
    training, as the evaluation reads it (``min_visib_fract``: ``config.eval.min_visib_fract``,
    not the training targets' filter), so that a missing list, folder or ``data.image_ids`` file
    stops the run now, not after it (the readers check their files when built; no image is
    decoded). A test split that reads but holds no image is warned about: the run may be scored
    on another split or dataset later.

    Raises:
      ConfigError: the reader's error, naming the split and its config key.
    """
    from transpose_jax.data import pipeline

    splits = list(data_cfg["splits"])
    if splits[2] in splits[:2]:
        return
    try:
        test = pipeline.build_dataset({**data_cfg, "min_visib_fract": min_visib_fract}, splits[2])
    except config_lib.USER_ERRORS as e:
        raise config_lib.ConfigError(
            f"the test split (config.data.splits[2]={splits[2]!r}), which bin/evaluate scores, "
            f"cannot be read: {e} (fix it before training, or name a split that reads in "
            "data.splits[2]: bin/evaluate --split scores any split)"
        ) from e
    if len(test) == 0:  # a run may be scored later on other data: training goes on
        log.warning(
            "the test split (config.data.splits[2]=%r), which bin/evaluate scores by default, "
            "has no images: evaluate another split (bin/evaluate --split) or data.root after "
            "training",
            splits[2],
        )
