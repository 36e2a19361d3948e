"""The splits a run reads, checked before training: classes without a target named, a training
split that shares images with the validation or test split warned about."""

from __future__ import annotations

import logging

import numpy as np
from tiny_runs import BoxesDataset

from transpose_jax import train_data


def test_a_class_without_a_target_is_named(caplog):
    """A class of config.data.obj_ids that no image of the training split shows trained as
    never seen, only the evaluation afterwards saying so."""

    class TwoAbsent(BoxesDataset):
        def target_counts(self) -> np.ndarray:
            return np.array([3, 0, 5, 0, 1])

    data_cfg = {"splits": ("train", "val"), "dataset": "bop"}
    with caplog.at_level(logging.WARNING, logger="transpose_jax.train_data"):
        train_data.check_targets(TwoAbsent(), "train", data_cfg)
        train_data.check_targets(BoxesDataset(), "val", data_cfg)  # no target_counts: not read
    assert [r.getMessage() for r in caplog.records] == [
        "train split (config.data.splits[0]='train'): no target object of 2 of its 5 classes: "
        "class1, class3 (the detector never learns them)"
    ]


def test_a_training_split_scored_as_held_out_is_warned_about(caplog):
    """The same split name, or overlapping scene selections of one BOP folder; other scenes, or
    image sets of a reader without scene selections, are held out."""
    with caplog.at_level(logging.WARNING, logger="transpose_jax.train_data"):
        train_data.warn_unheld(("train_real:0-43", "train_real:44-47", "test"), "bop")
        train_data.warn_unheld(("train_real:0-47", "train_real:44-47", "test"), "ycbv")
        assert not caplog.records
        train_data.warn_unheld(("train", "train", "train"), "synthetic")
        train_data.warn_unheld(("train_real:0-47", "train_real:44-47", "train_real"), "bop")
    assert [r.getMessage() for r in caplog.records] == [
        "config.data.splits: the training split 'train' shares images with the validation and "
        "test split, whose scores then measure images the networks trained on",
        "config.data.splits: the training split 'train_real:0-47' shares images with the "
        "validation and test split, whose scores then measure images the networks trained on",
    ]


def test_fewer_validation_batches_than_asked_are_noted(caplog):
    """config.train.eval_batches=10 of a split of two batches scored two, without a word."""
    from tiny_runs import OVERRIDES, REPO

    from transpose_jax.config import load_config

    config = load_config(REPO / "configs" / "tiny.py", (*OVERRIDES, "train.eval_batches=10"))
    batch = int(config.data.batch_size)
    data = {"train": BoxesDataset(), "val": BoxesDataset(n=2 * batch + 1, seed=1)}
    with caplog.at_level(logging.INFO, logger="transpose_jax.train_data"):
        train_data.build_datasets(config, data, ("detector",))
    assert (
        f"validation scores the 2 whole batches of {batch} images the validation split "
        f"({2 * batch + 1} images) gives, fewer than config.train.eval_batches=10" in caplog.text
    )
