"""A run folder's calibration.json, models.json and camera.json: damaged ones are named
with the rerun."""

import json
import logging

import numpy as np
import pytest

from transpose_jax import run_files
from transpose_jax.config import default_config
from transpose_jax.data.io import DatasetError


def test_damaged_calibration_names_the_file_and_the_rerun(tmp_path):
    config = default_config()
    path = tmp_path / "calibration.json"
    path.write_text('{"w1": [0.5, 0.5')  # a write cut short
    rerun = r"delete it and run the command .*--config\.train\.steps=4 "
    with pytest.raises(
        DatasetError, match=r"calibration\.json: truncated or invalid JSON .*" + rerun
    ) as e:
        run_files._calibration(config, tmp_path, 2, 4)
    assert str(path) in str(e.value)
    path.write_text(json.dumps({"w1": [0.5, 0.5], "depth_offset": [0.0, 0.1, 0.2]}))
    with pytest.raises(
        DatasetError, match=r"field 'depth_offset' is \[0\.0, 0\.1, 0\.2\], expected 1 or 2 finite"
    ):
        run_files._calibration(config, tmp_path, 2, 4)
    path.write_text(json.dumps({"w1": [0.5, 0.5]}))
    with pytest.raises(DatasetError, match=r"field 'depth_offset' is missing"):
        run_files._calibration(config, tmp_path, 2, 4)
    path.write_text(json.dumps({"w1": 0.5, "depth_offset": [0.0, 0.1]}))  # one w1 for all
    w1, offset = run_files._calibration(config, tmp_path, 2, 4)
    np.testing.assert_allclose(w1, [0.5, 0.5])
    np.testing.assert_allclose(offset, [0.0, 0.1])


def test_calibration_fitted_for_another_fusion_is_refused(tmp_path):
    """Weights fitted for one refine.fusion mean something else in the other: the file's
    ``fusion`` field (absent in files made before the option: eq. 14's ``translation``) must be
    the config's, and the message names both and the two ways out."""
    config = default_config()
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps({"fusion": "depth", "w1": [0.4, 0.6], "depth_offset": 0.0}))
    with pytest.raises(
        DatasetError,
        match=r"field 'fusion' is 'depth', but config\.refine\.fusion is 'translation'.*"
        r"--config\.refine\.fusion=depth.*delete it and run the command",
    ):
        run_files._calibration(config, tmp_path, 2, 4)
    config.refine.fusion = "depth"
    w1, _ = run_files._calibration(config, tmp_path, 2, 4)
    np.testing.assert_allclose(w1, [0.4, 0.6])
    path.write_text(json.dumps({"w1": [0.4, 0.6], "depth_offset": 0.0}))  # an older file
    with pytest.raises(DatasetError, match=r"field 'fusion' is 'translation'"):
        run_files._calibration(config, tmp_path, 2, 4)


def test_damaged_model_info_names_the_file(tmp_path):
    models = dict(names=["a", "b"], diameter=[0.1, 0.2], symmetric=[False, True],
                  points=np.zeros((2, 4, 3)))  # fmt: skip
    path = run_files.save_model_info(tmp_path, models)
    assert run_files.load_model_info(tmp_path, 2)["names"] == ["a", "b"]
    (tmp_path / "checkpoints" / "7").mkdir(parents=True)
    text = path.read_text()
    path.write_text(text[: len(text) // 2])
    with pytest.raises(DatasetError, match=r"models\.json: truncated or invalid JSON .*"
                       r"--config\.train\.steps=7 .*models\.json is written again"):  # fmt: skip
        run_files.load_model_info(tmp_path)
    path.write_text(text)
    # a --config.model.num_classes override is the fault, not the file
    with pytest.raises(DatasetError, match=r"config\.model\.num_classes is 3, but the run trained "
                       r"2 classes \(.*models\.json field 'names': a, b\): drop the "
                       r"--config\.model\.num_classes override"):  # fmt: skip
        run_files.load_model_info(tmp_path, 3)
    info = json.loads(text)
    info["bbox_max"] = info["bbox_max"][:1]
    path.write_text(json.dumps(info))
    with pytest.raises(
        DatasetError, match=r"field 'bbox_max' is \(1, 3\), expected shape \(2, 3\)"
    ):
        run_files.load_model_info(tmp_path)


def test_calibration_weights_outside_0_1_are_refused(tmp_path):
    """w1 is the weight of t1 in eq. 14: inside the jitted prediction a value outside [0, 1]
    would be clipped without a word, so the file is refused naming the field."""
    config = default_config()
    path = tmp_path / "calibration.json"
    for bad in ([1.5, 0.5], -0.2):
        path.write_text(json.dumps({"w1": bad, "depth_offset": 0.0}))
        with pytest.raises(
            DatasetError, match=r"field 'w1' is .*, expected 1 or 2 fusion weights in \[0, 1\]"
        ):
            run_files._calibration(config, tmp_path, 2, 4)
    path.write_text(json.dumps({"w1": [0.0, 1.0], "depth_offset": -0.5}))  # the bounds, a shift
    w1, offset = run_files._calibration(config, tmp_path, 2, 4)
    np.testing.assert_array_equal(w1, [0.0, 1.0])
    np.testing.assert_array_equal(offset, [-0.5, -0.5])


def test_calibration_of_another_step_warns_with_the_rerun(tmp_path, caplog):
    """A run calibrated at step 20, trained on and stopped at 30 before its new calibration: the
    file of step 20 serves step 30 with a warning naming both and the command calibrating 30;
    for an older step than the newest there is no such command, and the warning says so."""
    config = default_config()
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps({"w1": 0.5, "depth_offset": 0.0, "step": 20}))
    for step in (20, 30):
        (tmp_path / "checkpoints" / str(step)).mkdir(parents=True)
    with caplog.at_level(logging.WARNING, logger="transpose_jax.run_files"):
        run_files._calibration(config, tmp_path, 2, 20)
        assert not caplog.records
        run_files._calibration(config, tmp_path, 2, 30)
        assert "fitted on the networks of step 20, not on those of step 30" in caplog.text
        assert "--config.train.steps=30" in caplog.text
        caplog.clear()
        path.write_text(json.dumps({"w1": 0.5, "depth_offset": 0.0, "step": 30}))
        run_files._calibration(config, tmp_path, 2, 20)
        assert "bin/train calibrates the newest checkpoint only" in caplog.text
        caplog.clear()
        path.write_text(json.dumps({"w1": 0.5, "depth_offset": 0.0}))  # an older file: no step
        run_files._calibration(config, tmp_path, 2, 30)
        assert not caplog.records


def test_a_failed_rewrite_of_model_info_keeps_the_old_file(tmp_path, monkeypatch):
    """Training rewrites models.json at every start; a write that fails half way (a full disk, a
    kill) truncated the good file, and evaluate and predict then refused the run."""
    import os

    models = dict(names=["a", "b"], diameter=[0.1, 0.2], symmetric=[False, True],
                  points=np.zeros((2, 4, 3)))  # fmt: skip
    run_files.save_model_info(tmp_path, models)

    def full_disk(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", full_disk)
    with pytest.raises(OSError, match="No space left"):
        run_files.save_model_info(tmp_path, {**models, "names": ["c", "d"]})
    monkeypatch.undo()
    assert run_files.load_model_info(tmp_path, 2)["names"] == ["a", "b"]
    assert [p.name for p in tmp_path.iterdir()] == ["models.json"]  # no temporary file left


def test_calibration_settings_that_the_config_changes_are_named(tmp_path, caplog):
    """With a calibration.json present, refine.w1, refine.window and refine.per_class were
    ignored without a word: offsets measured on a 5-pixel median served single pixels. A fixed
    w1 now fuses (the file's offsets kept), another window is refused, another per_class warned
    about; a fusion name that is none is named as such."""
    config = default_config()
    path = tmp_path / "calibration.json"
    saved = {"fusion": "translation", "w1": [0.2, 0.4], "depth_offset": [0.01, 0.02],
             "window": config.refine.window, "per_class": True}  # fmt: skip
    path.write_text(json.dumps(saved))
    config.refine.w1 = 0.3
    w1, offset = run_files._calibration(config, tmp_path, 2, 4)
    np.testing.assert_allclose(w1, [0.3, 0.3])
    np.testing.assert_allclose(offset, [0.01, 0.02])
    config.refine.w1 = -1.0
    with caplog.at_level(logging.WARNING, logger="transpose_jax.run_files"):
        w1, _ = run_files._calibration(config, tmp_path, 2, 4)
    np.testing.assert_allclose(w1, [0.2, 0.4])
    assert "was fitted with refine.per_class=True, config.refine.per_class is False" in caplog.text
    path.write_text(json.dumps({**saved, "window": 1}))
    with pytest.raises(DatasetError, match=r"field 'window' is 1, but config\.refine\.window is "
                       rf"{config.refine.window}.*--config\.refine\.window=1"):  # fmt: skip
        run_files._calibration(config, tmp_path, 2, 4)
    path.write_text(json.dumps({**saved, "fusion": "foo"}))
    with pytest.raises(DatasetError, match=r"'fusion' is 'foo', not one of \('translation', "):
        run_files._calibration(config, tmp_path, 2, 4)


def test_camera_info_round_trips_and_a_damaged_file_is_named(tmp_path):
    """camera.json keeps the training cameras' median K and ranges; a run without it (trained
    before it existed) reads as None; a damaged one names the file, the field and the rerun."""
    assert run_files.load_camera_info(tmp_path) is None
    Ks = np.array([[[100.0, 0, 80], [0, 101, 60], [0, 0, 1]], [[110.0, 0, 81], [0, 111, 59],
                                                               [0, 0, 1]]])  # fmt: skip
    windows = np.array([[90, 160], [120, 160], [90, 160]])  # two 16:9 images of three, fitted
    path = run_files.save_camera_info(tmp_path, np.concatenate([Ks, Ks[:1]]), (120, 160), windows)
    camera = run_files.load_camera_info(tmp_path)
    assert camera["window"] == (90, 160)  # the median
    np.testing.assert_allclose(camera["K"], Ks[0])  # the median of 100, 110, 100: 100
    assert camera["image_size"] == (120, 160) and camera["images_sampled"] == 3
    assert camera["fx"] == (100.0, 110.0) and camera["cy"] == (59.0, 60.0)
    ratio, low, high = run_files.focal_ratio(camera, np.diag([50.0, 50.5, 1.0]))
    assert ratio == pytest.approx(0.5) and (low, high) == pytest.approx(
        (np.sqrt(100 * 101), np.sqrt(110 * 111))
    )
    assert run_files.focal_ratio(camera, Ks[1])[0] == 1.0  # inside the range
    (tmp_path / "checkpoints" / "9").mkdir(parents=True)
    text = path.read_text()
    for damaged, match in [
        (
            text[:20],
            r"camera\.json: truncated or invalid JSON .*--config\.train\.steps=9 .*"
            r"camera\.json is written again",
        ),
        (
            text.replace('"fx": [\n  100.0,\n  110.0\n ]', '"fx": [110.0, 100.0]'),
            r"field 'fx' is \[110\.0, 100\.0\], expected \[low, high\] pixels",
        ),
        (  # a negative focal length made focal_ratio fail with "math domain error"
            json.dumps({**json.loads(text), "fy": [-1.0, 111.0]}),
            r"field 'fy' is \[-1\.0, 111\.0\], expected \[low, high\] pixels, 0 < low ≤ high",
        ),
        (
            json.dumps({**json.loads(text), "window": [130, 160]}),
            r"field 'window' is \[130, 160\], expected \[rh, rw\] within image_size \[120, 160\]",
        ),
        (
            json.dumps({**json.loads(text), "K": [[1, 0, 0], [0, 1, 0], [5, 0, 1]]}),
            r"camera\.json: field 'K' is not a valid camera matrix",
        ),
        (json.dumps({**json.loads(text), "image_size": [120]}), r"field 'image_size' is \[120\]"),
        ("{}", r"camera\.json: missing field 'K'; .*camera\.json is written again"),
    ]:
        path.write_text(damaged)
        with pytest.raises(DatasetError, match=match):
            run_files.load_camera_info(tmp_path)


def test_refinement_source_says_where_the_fusion_weights_come_from(tmp_path):
    """results.json did not record whether its refined tables were of a calibration: a run
    without calibration.json is fused with w1 = 0.5 and no depth offset, a warning only."""
    import json

    from transpose_jax.config import default_config

    config = default_config()
    assert run_files.refinement_source(config, tmp_path) == (
        "no calibration.json: w1 = 0.5, no depth offset (uncalibrated)"
    )
    (tmp_path / "calibration.json").write_text(json.dumps(dict(step=1800, w1=[0.3])))
    assert run_files.refinement_source(config, tmp_path) == "calibration.json (fitted at step 1800)"
    config.refine.w1 = 0.25
    assert run_files.refinement_source(config, tmp_path) == (
        "w1 = config.refine.w1, depth offsets of calibration.json (fitted at step 1800)"
    )
