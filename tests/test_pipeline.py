"""Input pipeline: resize/K, augmentation, padding, model points, and the Loader's order/resume."""

from __future__ import annotations

import json
import logging
import threading
import time
import typing

import cv2
import numpy as np
import pytest
import trimesh
from small_records import K0, small_record

from transpose_jax.data import pipeline
from transpose_jax.data.io import DatasetError, read_rgb
from transpose_jax.data.pipeline import Loader, build_dataset, make_example, model_arrays
from transpose_jax.data.resize import (
    IMAGENET_MEAN,
    IMAGENET_STD,
    network_intrinsics,
    resize,
    scale_intrinsics,
)

BATCH_KEYS = {
    "image",
    "depth",
    "K",
    "labels",
    "boxes",
    "boxes_xyxy",
    "R",
    "t",
    "valid",
    "mask",
    "id",
}


class ListDataset(list):
    """A dataset backed by a list of records (optionally slow, to test prefetch)."""

    delay = 0.0

    def __getitem__(self, i):
        if self.delay:
            time.sleep(self.delay)
        return super().__getitem__(i)


@pytest.fixture(scope="module")
def records() -> ListDataset:
    return ListDataset(small_record(i, n=1 + i % 4) for i in range(11))


def _flat(lists) -> list:
    return [x for item in lists for x in item]


def _loader(ds, **kw) -> Loader:
    args = dict(batch_size=3, image_size=(60, 80), max_objects=4, process_index=0, process_count=1)
    args.update(kw)
    return Loader(ds, **args)


def test_loader_worker_error_names_the_record_and_keeps_the_position():
    """An error in a worker thread reached the caller as a bare KeyError('visib_fract'), and the
    failed batch was skipped: state() said batch 2 while the next call handed out batch 3."""
    ds = ListDataset(small_record(i) for i in range(5))
    broken = ds[2]
    ds[2] = {k: v for k, v in broken.items() if k != "visib_fract"}
    with _loader(ds, batch_size=1, prefetch=1, num_threads=1) as loader:
        assert [next(loader)["id"] for _ in range(2)] == [["rec000"], ["rec001"]]
        with pytest.raises(KeyError, match="visib_fract") as e:
            next(loader)
        assert "dataset record 2 (id 'rec002'), epoch 0" in " ".join(e.value.__notes__)
        assert loader.state()["batch"] == 2
        ds[2] = broken  # the record repaired: the retry is the batch that failed
        assert [next(loader)["id"] for _ in range(3)] == [["rec002"], ["rec003"], ["rec004"]]


def test_example_normalisation_padding_and_boxes(records):
    rec = records[2]  # 3 objects
    ex = make_example(rec, image_size=(60, 80), max_objects=5)
    resized, (rh, rw) = resize(rec, (60, 80))
    expected = (resized["image"] / 255.0 - IMAGENET_MEAN) / IMAGENET_STD
    np.testing.assert_allclose(ex["image"], expected, atol=1e-5)
    np.testing.assert_array_equal(ex["valid"], [True, True, True, False, False])
    np.testing.assert_array_equal(ex["labels"][:3], rec["labels"])
    np.testing.assert_allclose(ex["t"][:3], rec["t"], rtol=1e-6)
    np.testing.assert_array_equal(ex["R"][3:], np.tile(np.eye(3), (2, 1, 1)))
    np.testing.assert_array_equal(ex["t"][3:], [[0, 0, 1]] * 2)
    batch = pipeline.collate([ex, make_example(records[0], image_size=(60, 80), max_objects=5)])
    assert set(batch) == BATCH_KEYS
    xyxy = batch["boxes_xyxy"][0, :3]
    cx = (xyxy[:, 0] + xyxy[:, 2]) / 2 / rw
    np.testing.assert_allclose(batch["boxes"][0, :3, 0], cx, rtol=1e-6)
    np.testing.assert_allclose(batch["boxes"][0, :3, 3], (xyxy[:, 3] - xyxy[:, 1]) / rh, rtol=1e-6)
    np.testing.assert_allclose(batch["boxes"][0, 3:], [[0.5, 0.5, 1, 1]] * 2)  # dummy = whole image
    assert np.all((batch["boxes"] >= 0) & (batch["boxes"] <= 1))


def test_boxes_are_fractions_of_the_real_region_of_a_padded_input():
    """A 100x200 record fits 60x80 as 40x80 real rows and columns: the normalised boxes divide by
    those (as ``boxes.to_real_pixels`` and the RoI head multiply back), not by the padded 60."""
    from transpose_jax import boxes

    rec = small_record(3, n=2, hw=(100, 200))
    batch = pipeline.collate([make_example(rec, image_size=(60, 80), max_objects=2)])
    xyxy = batch["boxes_xyxy"][0]
    cy = (xyxy[:, 1] + xyxy[:, 3]) / 2 / 40
    np.testing.assert_allclose(batch["boxes"][0, :, 1], cy, rtol=1e-6)
    back = boxes.to_real_pixels(batch["boxes"], batch["mask"], (60, 80))[0]
    np.testing.assert_allclose(back, xyxy, atol=1e-4)


def test_padded_pixels_are_zero_after_normalisation():
    ex = make_example(small_record(3, hw=(100, 200)), image_size=(60, 80), max_objects=2)
    assert np.all(ex["image"][40:] == 0) and ex["image"][:40].std() > 0.3


def test_overflow_keeps_most_visible_with_warning(caplog):
    rec = small_record(4, n=5)
    rec["visib_fract"] = np.array([0.2, 0.9, 0.5, 0.95, 0.1])
    with caplog.at_level(logging.WARNING, logger="transpose_jax.data.pipeline"):
        ex = make_example(rec, image_size=(60, 80), max_objects=3)
    assert "rec004: 5 objects exceed max_objects=3; kept the 3 most visible" in caplog.text
    np.testing.assert_allclose(ex["t"], rec["t"][[1, 2, 3]].astype(np.float32))  # original order
    # a DatasetError, which bin/train reports in one line (after saving), not a traceback
    with pytest.raises(DatasetError, match="rec004: 5 objects exceed max_objects=3"):
        make_example(rec, image_size=(60, 80), max_objects=3, overflow="error")


def test_object_map_follows_the_masks_through_resize_crop_and_overflow(caplog):
    """obj_map: each pixel's object index among the kept, padded targets (−1: none), resized
    with the image; objects a crop or the overflow drops are −1 and the rest renumbered."""
    rec = small_record(5, n=3, hw=(60, 240))
    rec["masks"][0, 10:20, 10:20] = True  # left edge: outside the crop window below
    rec["masks"][1, 30:40, 100:110] = True
    rec["masks"][2, 30:50, 130:140] = True
    rec["boxes"] = np.array([[10.0, 10, 19, 19], [100, 30, 109, 39], [130, 30, 139, 49]])
    ex = make_example(rec, image_size=(30, 120), max_objects=4, object_map=True)
    assert ex["obj_map"].dtype == np.int16 and ex["obj_map"].shape == (30, 120)
    for k in range(3):  # half size, nearest: the same squares at half the coordinates
        rows, cols = np.nonzero(ex["obj_map"] == k)
        y0, y1, x0, x1 = (np.array(rec["boxes"][k])[[1, 3, 0, 2]] // 2).astype(int)
        assert (rows.min(), rows.max(), cols.min(), cols.max()) == (y0, y1, x0, x1)
    assert (ex["obj_map"] >= 0).sum() == (25 + 25 + 50) and ex["obj_map"].min() == -1
    with caplog.at_level(logging.WARNING, logger="transpose_jax.data.pipeline"):
        crop = make_example(rec, image_size=(60, 80), max_objects=4, object_map=True,
                            resize_mode="crop")  # fmt: skip
    assert crop["valid"].sum() == 2 and set(np.unique(crop["obj_map"])) == {-1, 0, 1}
    assert (crop["obj_map"] == 0).sum() == 100 and (crop["obj_map"] == 1).sum() == 200
    rec["visib_fract"] = np.array([0.9, 0.1, 0.5])
    with caplog.at_level(logging.WARNING, logger="transpose_jax.data.pipeline"):
        kept = make_example(rec, image_size=(60, 240), max_objects=2, object_map=True)
    np.testing.assert_allclose(kept["t"], rec["t"][[0, 2]].astype(np.float32))
    assert (kept["obj_map"] == 0).sum() == 100 and (kept["obj_map"] == 1).sum() == 200
    assert "obj_map" not in make_example(rec, image_size=(60, 80), max_objects=4)
    del rec["masks"]
    with pytest.raises(ValueError, match=r"rec005: data\.object_map=True needs the visible masks"):
        make_example(rec, image_size=(60, 80), max_objects=4, object_map=True)


def test_colour_jitter_training_only_and_deterministic(records):
    def first(**kw):
        with _loader(records, **kw) as loader:
            return next(iter(loader))

    plain = first(train=False)
    ref = make_example(records[0], image_size=(60, 80), max_objects=4)
    np.testing.assert_array_equal(plain["image"][0], ref["image"])  # eval: no augmentation
    a = first(train=True, seed=3)
    b = first(train=True, seed=3)
    c = first(train=True, seed=3, augment=False)
    np.testing.assert_array_equal(a["image"], b["image"])
    assert a["id"] == c["id"] and not np.allclose(a["image"], c["image"])
    assert np.abs(a["image"] - c["image"]).mean() < 0.5  # jitter, not a different image
    np.testing.assert_array_equal(a["boxes"], c["boxes"])  # geometry untouched


def test_model_arrays_uniform_and_deterministic():
    cube = trimesh.creation.box(extents=(0.1, 0.1, 0.1))
    long_box = trimesh.creation.box(extents=(0.3, 0.1, 0.1))
    models = dict(
        names=["cube", "box", "points"],
        points=np.random.default_rng(0).normal(size=(3, 50, 3)).astype(np.float32),
        symmetric=np.array([True, False, False]),
        diameter=np.array([0.17, 0.33, 1.0]),
        meshes=[(np.asarray(cube.vertices), np.asarray(cube.faces)),
                (np.asarray(long_box.vertices), np.asarray(long_box.faces)), None],
    )  # fmt: skip
    arrays = model_arrays(models, 4000, seed=1)
    assert set(arrays) == {"points", "symmetric", "diameter"}
    np.testing.assert_array_equal(arrays["symmetric"], [True, False, False])
    np.testing.assert_allclose(arrays["diameter"], [0.17, 0.33, 1.0], rtol=1e-6)
    assert arrays["points"].shape == (3, 4000, 3) and arrays["points"].dtype == np.float32
    np.testing.assert_array_equal(model_arrays(models, 4000, seed=1)["points"], arrays["points"])
    assert not np.array_equal(model_arrays(models, 4000, seed=2)["points"], arrays["points"])
    p = arrays["points"][0]
    assert np.allclose(np.abs(p).max(1), 0.05)  # on the cube's surface
    per_face = np.bincount(
        np.argmax(np.abs(p), 1) * 2 + (p[np.arange(len(p)), np.argmax(np.abs(p), 1)] > 0),
        minlength=6,
    )
    np.testing.assert_allclose(per_face / len(p), 1 / 6, atol=0.025)  # equal-area faces
    q = arrays["points"][1]
    end_caps = np.mean(np.abs(q[:, 0]) > 0.15 - 1e-6)
    np.testing.assert_allclose(end_caps, 2 * 0.01 / (2 * 0.01 + 4 * 0.03), atol=0.02)  # by area
    # Without a mesh: a subset of the given points, none repeated.
    sub = arrays["points"][2][:50]
    assert len(np.unique(sub, axis=0)) == 50
    assert {tuple(x) for x in sub} == {tuple(x) for x in models["points"][2]}


def test_order_shuffle_epochs_and_drop_remainder(records):
    with _loader(records, train=True, seed=0, augment=False) as loader:
        assert len(loader) == 3  # 11 records, batches of 3, drop remainder
        ids = [next(loader)["id"] for _ in range(6)]
    epoch0, epoch1 = _flat(ids[:3]), _flat(ids[3:])
    assert len(set(epoch0)) == 9 and len(set(epoch1)) == 9 and epoch0 != epoch1
    with _loader(records, train=True, seed=0, augment=False) as again:
        assert [next(again)["id"] for _ in range(6)] == ids  # deterministic from the seed
    with _loader(records, train=True, seed=1, augment=False) as other:
        assert [next(other)["id"] for _ in range(3)] != ids[:3]
    with _loader(records, train=False) as ev:
        batches = list(ev)
    assert [len(b["id"]) for b in batches] == [3, 3, 3, 2]  # eval keeps the partial batch
    assert _flat(b["id"] for b in batches) == [r["id"] for r in records]  # natural order


def test_process_shards_are_disjoint_and_equal(records):
    shards = []
    for i in range(3):
        with _loader(records, batch_size=1, train=True, seed=5, augment=False,
                     process_index=i, process_count=3) as loader:  # fmt: skip
            assert len(loader) == 3  # 11 -> 9 usable -> 3 each
            shards.append([next(loader)["id"][0] for _ in range(3)])
    flat = _flat(shards)
    assert len(set(flat)) == 9
    with _loader(records, batch_size=1, train=True, seed=5, augment=False) as single:
        whole = [next(single)["id"][0] for _ in range(9)]
    for i in range(3):  # process i takes every 3rd entry of the same epoch permutation
        assert shards[i] == whole[i::3]


def test_state_restore_resumes_exactly(records):
    with _loader(records, train=True, seed=7) as loader:
        for _ in range(4):  # into the second epoch
            next(loader)
        state = json.loads(json.dumps(loader.state()))
        expected = [next(loader) for _ in range(4)]
    assert state["epoch"] == 1 and state["batch"] == 1
    with _loader(records, train=True, seed=7) as resumed:
        resumed.restore(state)
        got = [next(resumed) for _ in range(4)]
    for a, b in zip(expected, got, strict=True):
        assert a["id"] == b["id"]
        for key in BATCH_KEYS - {"id"}:
            np.testing.assert_array_equal(a[key], b[key])
    with _loader(records, train=True, seed=8) as other, pytest.raises(ValueError, match="seed=7"):
        other.restore(state)


class CountedDataset(ListDataset):
    """Records with the readers' ``target_counts`` (their labels per class, of 4 classes)."""

    def target_counts(self):
        return np.bincount(np.concatenate([r["labels"] for r in self]), minlength=4)


def test_a_resume_onto_other_images_of_the_same_count_is_refused(records):
    """A training split regenerated (or replaced) with as many images resumed silently at the
    saved position onto other data: the target objects per class now tell it apart."""
    counted = CountedDataset(records)
    with _loader(counted, train=True, seed=7) as loader:
        next(loader)
        state = json.loads(json.dumps(loader.state()))
    assert state["targets"] == counted.target_counts().tolist() and sum(state["targets"]) > 0
    with _loader(CountedDataset(records), train=True, seed=7) as same:
        same.restore(state)  # the same records: resumes
    other = CountedDataset(small_record(i, n=1 + (i + 1) % 4) for i in range(11))
    with _loader(other, train=True, seed=7) as loader, pytest.raises(
        ValueError, match=r"target objects per class were \[.*\] when the run was saved and are "
        r"\[.*\] now: its images or their annotations changed",
    ):  # fmt: skip
        loader.restore(state)
    with _loader(records, train=True, seed=7) as uncounted:  # a dataset that cannot count
        uncounted.restore(state)
        assert "targets" not in uncounted.state()


def test_process_0s_state_resumes_every_process_on_its_own_shard(records):
    """A multi-host checkpoint holds process 0's loader state; process 1 resumes from it on its
    own shard (it refused: "process_index=0 does not match"), and another process count is
    refused."""

    def loader(i, count=2):
        return _loader(records, batch_size=1, train=True, seed=3, augment=False,
                       process_index=i, process_count=count)  # fmt: skip

    with loader(0) as first, loader(1) as second:
        for _ in range(2):
            next(first), next(second)
        state = json.loads(json.dumps(first.state()))
        expected = [next(second)["id"] for _ in range(3)]
    with loader(1) as resumed:
        resumed.restore(state)
        assert [next(resumed)["id"] for _ in range(3)] == expected
    with loader(0, count=3) as other, pytest.raises(ValueError, match="process_count=2"):
        other.restore(state)


def test_restore_rewinds_a_running_loader(records):
    with _loader(records, train=True, seed=2, augment=False) as loader:
        start = loader.state()
        first = [next(loader)["id"] for _ in range(5)]
        loader.restore(start)
        assert [next(loader)["id"] for _ in range(5)] == first


def test_num_epochs_stops(records):
    with _loader(records, train=True, num_epochs=2, augment=False) as loader:
        assert len(list(loader)) == 6


def test_native_depth_carries_each_records_own_ground_truth(records):
    """native_depth: every example also carries its record's depth and K as read (its own size),
    as a list that a padded last batch extends like ``id``."""
    with _loader(records, native_depth=True) as loader:
        batches = list(loader)
    last, n = pipeline.pad_batch(batches[-1], 3)
    assert n == 2 and len(last["native_depth"]) == 3 and last["id"][2] == last["id"][1]
    for batch in batches:
        for name, (depth, K) in zip(batch["id"], batch["native_depth"], strict=True):
            rec = records[int(name[3:])]
            np.testing.assert_array_equal(depth, rec["depth"])
            np.testing.assert_array_equal(K, rec["K"])
            assert depth.shape == (120, 160) != batch["depth"].shape[1:]
    with _loader(records) as loader:
        assert "native_depth" not in next(iter(loader))


def test_prefetch_runs_ahead_on_threads():
    ds = ListDataset(small_record(i) for i in range(12))
    ds.delay = 0.05  # 0.15 s per batch of 3, on a worker thread (sleep releases the GIL)
    seen = set()
    original = pipeline.make_example

    def spy(*args, **kwargs):
        seen.add(threading.current_thread().name)
        return original(*args, **kwargs)

    pipeline.make_example = spy
    try:
        with _loader(ds, train=False, prefetch=2, num_threads=2) as loader:
            next(loader)
            time.sleep(0.6)  # a "train step" longer than a batch
            t0 = time.perf_counter()
            next(loader)
            wait = time.perf_counter() - t0
    finally:
        pipeline.make_example = original
    assert wait < 0.05, wait
    assert seen and all(name.startswith("transpose-loader") for name in seen)


def test_loader_rejects_bad_settings(records):
    with pytest.raises(ValueError, match="process_index=3 not in"):
        _loader(records, process_index=3, process_count=2)
    with pytest.raises(ValueError, match="give no batch of 20"):
        _loader(records, batch_size=20, train=True)
    with pytest.raises(ValueError, match="augment keys"):
        _loader(records, augment=dict(blur=1.0))


def test_label_png_with_differing_colour_channels_is_refused(tmp_path):
    """A red-on-black RGB mask passed the channel check (only R and G were compared, both 0)
    and was read as an empty mask."""
    from transpose_jax.data import io

    rgb = np.zeros((8, 8, 3), np.uint8)
    rgb[2:6, 2:6] = (255, 0, 0)
    cv2.imwrite(str(tmp_path / "red.png"), rgb[..., ::-1])
    with pytest.raises(io.DatasetError, match=r"red\.png: mask_visib PNG has 3 channels whose"):
        io.read_label_png(tmp_path / "red.png", shape=(8, 8), what="mask_visib")
    grey = np.repeat((rgb[..., :1] > 0).astype(np.uint8) * 255, 3, axis=-1)
    cv2.imwrite(str(tmp_path / "grey.png"), grey)  # grey stored as RGB: accepted
    mask = io.read_label_png(tmp_path / "grey.png", shape=(8, 8), what="mask_visib")
    assert mask.shape == (8, 8) and (mask > 0).sum() == 16


# ---- build_dataset --------------------------------------------------------------------------


def test_build_dataset_real_samples(shared_data):
    classes = shared_data / "ycbv_densefusion_config" / "dataset_config" / "classes.txt"
    ycbv = build_dataset(
        dict(dataset="ycbv", root=str(shared_data / "ycbv_carlocolizzi"), class_names=str(classes),
             split_files=dict(test=["0049/000001", "0050/000001"])),
        "test",
    )  # fmt: skip
    assert len(ycbv) == 2 and ycbv.models["symmetric"].sum() == 5
    from transpose_jax.config import ConfigError

    with pytest.raises(ConfigError, match=r"split 'myval' \(config.data.splits, or .*--split\): "
                       r".*image_sets/myval\.txt not found"):  # fmt: skip
        build_dataset(dict(dataset="ycbv", root=str(shared_data / "ycbv_carlocolizzi"),
                           class_names=str(classes)), "myval")  # fmt: skip
    kitti = build_dataset(
        dict(
            dataset="kitti",
            root=str(shared_data / "kitti_object_kuixu" / "data" / "object" / "training"),
            split_files=dict(train="all"),
        ),
        "train",
    )
    assert len(kitti) == 3 and kitti.source == "velodyne"
    with Loader(kitti, batch_size=2, image_size=(96, 320), max_objects=2, process_index=0,
                process_count=1) as loader:  # fmt: skip
        batch = next(loader)
    assert set(batch) == BATCH_KEYS and not batch["valid"].any()
    assert batch["image"].shape == (2, 96, 320, 3) and (batch["depth"] > 0).sum() > 1000
    with pytest.raises(ValueError, match=r"data\.dataset='coco'"):
        build_dataset(dict(dataset="coco", root="x"), "train")


def test_build_loader_reads_the_data_section(records):
    import ml_collections

    cfg = ml_collections.ConfigDict(dict(
        batch_size=2, image_size=(48, 64), max_objects=4, seed=4, augment=dict(noise=0.0),
        prefetch=1, num_threads=1, resize_mode="crop", overflow="error",
    ))  # fmt: skip
    with pipeline.build_loader(
        records, cfg, train=True, process_index=0, process_count=1
    ) as loader:
        assert loader.augment == dict(pipeline.DEFAULT_AUGMENT, noise=0.0)
        assert loader.resize_mode == "crop" and loader.overflow == "error" and loader.seed == 4
        batch = next(loader)
    assert batch["image"].shape == (2, 48, 64, 3) and batch["valid"].shape == (2, 4)
    with pytest.raises(ValueError, match="augment='yes'"):
        _loader(records, augment="yes")


def test_split_scenes_selects_scenes_of_one_bop_split(tmp_path, caplog):
    from transpose_jax.config import ConfigError, default_config

    assert pipeline.split_scenes("test") == ("test", None)
    assert pipeline.split_scenes("train_real:0-2,60,62-63") == ("train_real", [0, 1, 2, 60, 62, 63])
    for bad in ("train_real:", "train_real:a-b", "train_real:5-3"):
        with pytest.raises(ConfigError, match=r"data\.splits entry"):
            pipeline.split_scenes(bad)
    data = default_config().data
    data.update(root=str(tmp_path / "ds"), num_images=(6, 1, 1), render_size=(24, 32))
    data.update(objects_per_image=(1, 2), images_per_scene=2)  # train scenes 0, 1, 2
    everything = pipeline.build_dataset(data, "train")
    # a mistyped split names the key and flag, and the splits the dataset has
    message = (
        r"split 'tset' \(config.data.splits, or bin/evaluate's --split\): .*ds/tset not "
        r"found; the dataset has test, train, val"
    )
    with pytest.raises(ConfigError, match=message):
        pipeline.build_dataset(data, "tset")
    # a BOP download (train_pbr/ and test/, no val/): the message shows how to name the splits
    line = pipeline._missing_split("train", tmp_path / "ycbv" / "train", ["test", "train_pbr"])
    assert line.endswith("the dataset has test, train_pbr (data.splits names the train, validation "
                         "and test splits; a split entry may take scenes, e.g. ('train_pbr:0-44', "
                         "'train_pbr:45-49', 'test'))")  # fmt: skip
    held_out = pipeline.build_dataset(data, "train:2")
    rest = pipeline.build_dataset(data, "train:0-1")
    assert len(everything) == 6 and len(held_out) == 2 and len(rest) == 4
    assert {r["id"] for r in (held_out[0], held_out[1])}.isdisjoint(rest[i]["id"] for i in range(4))
    # data.image_ids (a BOP targets file) picks test images; the training split is not cut by it,
    # and building it says so (train, evaluate and the API alike), as information: a config
    # that scores a test list (configs/ycbv_paper.py's keyframes) is no mistake to warn about.
    data.image_ids = [build_dataset(data, "test").image_ids[0]]
    message = "data.image_ids restricts the test split (data.splits[2]='test') only: split 'train'"
    with caplog.at_level(logging.INFO, logger="transpose_jax.data.pipeline"):
        assert len(build_dataset(data, "test")) == 1
        assert message not in caplog.text
        assert len(build_dataset(data, "train")) == 6
    assert message in caplog.text
    for kind in ("ycbv", "kitti"):  # no BOP image ids there: refused, not ignored
        with pytest.raises(ConfigError, match=f"data.image_ids=.* is read for .* not '{kind}'"):
            build_dataset({**data.to_dict(), "dataset": kind}, "train")
    # a reader option of another kind of dataset, set: refused, naming what to use instead
    bop = {**data.to_dict(), "image_ids": None, "dataset": "bop", "symmetric": "bop"}
    with pytest.raises(ConfigError, match=r"data.symmetric='bop' is read for data.dataset 'ycbv' "
                       r"only, not 'bop': BOP datasets take data.symmetric_obj_ids"):  # fmt: skip
        build_dataset(bop, "train")
    unset = {key: pipeline.DEFAULT_READER_KEYS[key] for key in pipeline.READER_KEYS}
    files = {**bop, **unset, "split_files": {"train": "train.txt"}}
    with pytest.raises(ConfigError, match=r"data.split_files=.* not 'bop': a BOP split is its"):
        build_dataset(files, "train")  # once silently ignored
    paper = {**bop, **unset, "dataset": "ycbv", "symmetric_obj_ids": (13, 16)}
    with pytest.raises(ConfigError, match=r"needs --config.data.symmetric_obj_ids=None"):
        build_dataset(paper, "train")
    data.image_ids, data.scenes = None, [0]  # ids of which folder's scenes?
    with pytest.raises(
        ConfigError, match=r"config.data.scenes=\[0\] would select .* test, train, val"
    ):
        build_dataset(data, "train")


def test_depth_range_check_warns_on_a_bound_below_the_data_and_refuses_one_below_all(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """Ground truth at or beyond config.depth.max_depth is left out of the loss: a bound below
    part of the data is a warning naming the key, one below all of it (depth in mm read as m)
    is refused, since the depth network would learn from no pixel."""
    near = np.full((4, 5), 1.5, np.float32)
    far = np.full((4, 5), 50.0, np.float32)
    far[0, 0] = 0.0  # invalid pixels are not counted either way
    depths = np.stack([near, far, np.zeros((4, 5), np.float32)])
    with caplog.at_level(logging.WARNING, logger="transpose_jax.data.pipeline"):
        fraction = pipeline.check_depth_range(depths, 10.0, "train")
    assert fraction == pytest.approx(19 / 39)
    assert "split 'train': 48.7 %" in caplog.text and "config.depth.max_depth=10.0" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="transpose_jax.data.pipeline"):
        assert pipeline.check_depth_range(depths, 80.0, "train") == 0.0
    assert not caplog.records
    with pytest.raises(pipeline.ConfigError, match=r"100\.0 % .*farthest 50\.00 m.*no pixel"):
        pipeline.check_depth_range(far[None], 2.0, "train")
    assert pipeline.check_depth_range(np.zeros((1, 2, 2)), 2.0, "train") == 0.0


def test_read_rgb_returns_rgb_order(tmp_path):
    """OpenCV decodes BGR; the readers hand RGB on (a swap would feed the ImageNet backbone and
    the colour augmentation blue for red)."""
    bgr = np.zeros((2, 3, 3), np.uint8)
    bgr[..., 2] = 255  # red, in OpenCV's BGR order
    bgr[0, 0] = (255, 0, 0)  # one blue pixel
    cv2.imwrite(str(tmp_path / "red.png"), bgr)
    rgb = read_rgb(tmp_path / "red.png")
    np.testing.assert_array_equal(rgb[1, 1], [255, 0, 0])
    np.testing.assert_array_equal(rgb[0, 0], [0, 0, 255])
    cv2.imwrite(str(tmp_path / "red.jpg"), bgr[..., :1].repeat(3, -1))  # grey stays grey
    assert read_rgb(tmp_path / "red.jpg").shape == (2, 3, 3)


def test_exif_orientation_is_read_and_not_applied(tmp_path, exif_jpeg):
    """A phone's portrait JPEG is stored turned, with EXIF orientation 6; the readers hand the
    stored pixels on (what the camera's intrinsics describe) and io.exif_orientation names the
    turn, where cv2.IMREAD_COLOR would have applied it."""
    from transpose_jax.data.io import exif_orientation

    bgr = np.zeros((16, 24, 3), np.uint8)
    bgr[:8] = 255  # a white top half, to tell the stored orientation from a turned one
    for order, turn in (("II", 6), ("MM", 8), ("MM", 3)):
        path = tmp_path / f"{order}{turn}.jpg"
        exif_jpeg(path, bgr, turn, order)
        assert exif_orientation(path) == turn
        assert cv2.imread(str(path), cv2.IMREAD_COLOR).shape[:2] == (
            (24, 16) if turn != 3 else (16, 24)
        )
        rgb = read_rgb(path)
        assert rgb.shape == (16, 24, 3) and rgb[:4].mean() > 200 and rgb[-4:].mean() < 50
    cv2.imwrite(str(tmp_path / "plain.jpg"), bgr)
    cv2.imwrite(str(tmp_path / "plain.png"), bgr)
    exif_jpeg(tmp_path / "odd.jpg", bgr, 9)  # not an orientation
    (tmp_path / "cut.jpg").write_bytes(b"\xff\xd8\xff\xe1\x00\x40Exif\0\0MM")  # cut short
    for name in ("plain.jpg", "plain.png", "odd.jpg", "cut.jpg"):
        assert exif_orientation(tmp_path / name) == 1, name


@pytest.mark.parametrize("mode", ["fit", "crop"])
def test_network_intrinsics_are_the_resized_records_and_sampled_evenly(mode):
    """``network_intrinsics`` gives the K that :func:`resize` gives the record, from its size
    alone; ``sample_cameras`` reads records spread over the dataset, each at the network size,
    with the window of the input its image fills (``resize``'s real region)."""
    rec = small_record(0, n=2, hw=(100, 180))
    out, _ = resize(rec, (60, 80), mode)
    np.testing.assert_allclose(
        network_intrinsics(rec["K"], (100, 180), (60, 80), mode), out["K"], atol=1e-12
    )

    class Cameras(ListDataset):
        read: typing.ClassVar[list[int]] = []

        def __getitem__(self, i):
            self.read.append(i)
            return super().__getitem__(i)

    ds = Cameras(small_record(i, n=1, hw=(120, 160) if i % 2 else (60, 80)) for i in range(9))
    Ks, windows = pipeline.sample_cameras(ds, dict(image_size=(60, 80), resize_mode=mode), count=3)
    assert ds.read == [0, 4, 8] and Ks.shape == (3, 3, 3)
    np.testing.assert_allclose(Ks[:, 0, 0], K0[0, 0])  # 60x80 as read: K as it is
    assert windows.tolist() == [[60, 80]] * 3
    every, _ = pipeline.sample_cameras(ds, dict(image_size=(60, 80)), count=50)
    assert len(every) == 9 and np.allclose(every[1, 0, 0], K0[0, 0] / 2)
    wide = ListDataset([small_record(0, n=1, hw=(90, 160))])  # 16:9 into 60x80: rows 45-59 padding
    _, window = pipeline.sample_cameras(wide, dict(image_size=(60, 80), resize_mode=mode))
    assert window.tolist() == [[45, 80] if mode == "fit" else [60, 80]]
    assert window.tolist() == [list(resize(wide[0], (60, 80), mode)[1])]

    class Unreadable(Cameras):
        def __getitem__(self, i):
            if i == 4:
                raise OSError("rgb/000004.png: cannot decode the image")
            return super().__getitem__(i)

    # passed over: the loader meets it in its turn (on every process alike) and says so there
    assert len(pipeline.sample_cameras(Unreadable(ds), dict(image_size=(60, 80)), count=3)[0]) == 2


def test_a_synthetic_dataset_renders_with_the_configs_camera(tmp_path):
    """``data.intrinsics`` reaches the generator; a file that does not read names the config
    key, and the key is refused for a dataset whose own files give its cameras."""
    from transpose_jax.config import ConfigError

    data = dict(dataset="synthetic", root=str(tmp_path / "ds"), preset="fruit", seed=0,
                num_images=(3, 1, 1), render_size=(48, 64), objects_per_image=(1, 1),
                intrinsics=(70.0, 70.0, 31.5, 23.5), splits=("train", "val", "test"))  # fmt: skip
    ds = pipeline.build_dataset(data, "train")
    np.testing.assert_allclose(ds[0]["K"], [[70, 0, 31.5], [0, 70, 23.5], [0, 0, 1]])
    with pytest.raises(ConfigError, match=r"config.data.intrinsics: intrinsics file not found"):
        pipeline.build_dataset(
            {**data, "root": str(tmp_path / "b"), "intrinsics": "x.yaml"}, "train"
        )
    with pytest.raises(ConfigError, match=r"data.intrinsics=.* is read for data.dataset "
                                          r"'synthetic' only, not 'bop'"):  # fmt: skip
        pipeline.build_dataset({**data, "dataset": "bop", "objects_per_image": None}, "train")


def test_the_loader_hands_objects_out_of_a_virtual_cameras_view_over_apart():
    """Evaluation scores an annotated object the virtual camera cannot see as a miss: the
    loader hands it over in ``outside_view``, neither a target nor one of the readers' hidden
    objects (which a free detection of their class can still match)."""
    rec = small_record(0, n=3)
    rec["t"][2] = [0.9, 0.0, 1.0]  # 180 px right of a 160 px wide image's centre
    uv = (rec["t"] @ K0.T)[:, :2] / rec["t"][:, 2:]
    rec["boxes"] = np.concatenate([uv - 5, uv + 5], 1)
    camera = scale_intrinsics(K0, 0.5, 0.5)  # the record's camera at 60x80
    camera[0, 0] *= 2.0  # twice the focal length: half the view
    loader = _loader(ListDataset([rec]), batch_size=1, camera=camera, hidden=True)
    batch = next(iter(loader))
    loader.close()
    assert batch["valid"][0].sum() == 2 and batch["outside_view"][0]["labels"].tolist() == [2]
    assert not len(batch["hidden"][0]["labels"])
    np.testing.assert_allclose(batch["K"][0], camera, rtol=1e-6)
    plain = _loader(ListDataset([rec]), batch_size=1, hidden=True)
    assert not len(next(iter(plain))["outside_view"][0]["labels"])
    plain.close()
    # a hidden object (no box to tell by) beyond the view is handed over too, by its centre;
    # one inside stays a hidden object
    rec["hidden"] = dict(labels=np.array([3, 4]), R=np.stack([np.eye(3)] * 2),
                         t=np.array([[0.9, 0.0, 1.0], [0.0, 0.0, 1.0]]))  # fmt: skip
    loader = _loader(ListDataset([rec]), batch_size=1, camera=camera, hidden=True)
    batch = next(iter(loader))
    loader.close()
    assert batch["outside_view"][0]["labels"].tolist() == [2, 3]
    assert batch["hidden"][0]["labels"].tolist() == [4]


def test_keys_other_datasets_do_not_read_are_warned_about(caplog):
    """data.num_images, data.cues, … (the synthetic generator's) and a data.split_files entry of
    no split in data.splits were ignored without a word for a BOP, YCB-Video or KITTI dataset."""
    data = dict(dataset="bop", num_images=(100, 10, 10), cues="natural", preset="fruit")
    with caplog.at_level(logging.WARNING, logger="transpose_jax.data.pipeline"):
        pipeline._warn_synthetic_keys(data, "bop")
        pipeline._warn_synthetic_keys(data, "bop")  # once per value
    assert caplog.text.count("config.data.num_images=(100, 10, 10) is read for synthetic") == 1
    assert "config.data.cues='natural' is read for synthetic datasets only: unread for " \
        "data.dataset='bop'" in caplog.text  # fmt: skip
    assert "data.preset" not in caplog.text  # its default
    caplog.clear()
    stray = dict(dataset="ycbv", root="/nowhere", splits=("train", "val", "test"),
                 split_files={"trian": "mine.txt"})  # fmt: skip
    with caplog.at_level(logging.WARNING, logger="transpose_jax.data.pipeline"):
        with pytest.raises(DatasetError, match="data folder not found"):  # warned before
            pipeline.build_dataset(stray, "train")
    assert "config.data.split_files names ['trian'], no split of config.data.splits" in caplog.text


def test_a_class_count_mismatch_points_a_trained_run_at_the_datasets_classes():
    """bin/evaluate of a 5-class run on a 21-class dataset said to set model.num_classes=21,
    which then failed on the checkpoint's shapes."""
    from transpose_jax.config import ConfigError

    models = {"names": [f"c{i}" for i in range(21)]}
    with pytest.raises(ConfigError, match=r"set model\.num_classes=21, or choose"):
        pipeline.check_classes(models, 5, "train")
    with pytest.raises(ConfigError, match=r"num_classes=5; choose the run's 5 classes with "
                       r"data\.obj_ids / data\.class_names \(a trained detector's"):  # fmt: skip
        pipeline.check_classes(models, 5, "test", trained=True)
