"""The jitted pipeline (with stand-in networks of known output), intrinsics files, drawing."""

import json
import logging
import pathlib

import flax.linen as nn
import jax.numpy as jnp
import numpy as np
import pytest

from transpose_jax import geometry, predict
from transpose_jax.config import default_config
from transpose_jax.data.io import DatasetError

K = np.array([[100.0, 0.0, 31.5], [0.0, 100.0, 23.5], [0.0, 0.0, 1.0]], np.float32)


class FixedDetector(nn.Module):
    """Three queries with known class scores, boxes and poses."""

    @nn.compact
    def __call__(self, image, mask=None, *, train=False, K=None):
        b = image.shape[0]
        bias = self.param("bias", nn.initializers.zeros, (1,))
        logits = jnp.array([[0.0, 3.0, 0.0], [4.0, 0.0, 0.0], [0.0, 0.0, 5.0]]) + bias
        boxes = jnp.array([[0.5, 0.5, 0.25, 0.25], [0.25, 0.25, 0.1, 0.1], [0.9, 0.9, 0.1, 0.1]])
        R = jnp.broadcast_to(jnp.eye(3), (3, 3, 3))
        t = jnp.array([[0.0, 0.0, 1.0], [0.1, 0.1, 1.2], [0.0, 0.0, 0.8]])
        tile = lambda x: jnp.broadcast_to(x, (b, *x.shape))  # noqa: E731
        return dict(logits=tile(logits), boxes=tile(boxes), R=tile(R), t=tile(t))


class PlaneDepth(nn.Module):
    """A fronto-parallel plane at 0.9 m, invalid (0) in the bottom-right corner."""

    @nn.compact
    def __call__(self, image, *, train=False):
        b, h, w, _ = image.shape
        d = jnp.full((b, h // 4, w // 4), 0.9)
        return d.at[:, 3 * h // 16 :, 3 * w // 16 :].set(0.0)


@pytest.fixture(scope="module")
def outputs():
    fn = predict.make_predict_fn(FixedDetector(), PlaneDepth(), window=1)
    image = jnp.zeros((2, 48, 64, 3))
    variables = dict(
        detector=FixedDetector().init({"params": __import__("jax").random.key(0)}, image),
        depth={},
        w1=jnp.array([0.25, 0.25]),
        depth_offset=jnp.array([0.0, 0.05]),  # class 1 sits 5 cm behind its surface
    )
    return fn(variables, image, jnp.broadcast_to(K, (2, 3, 3)))


def test_predictions_are_sorted_and_scored(outputs):
    e = np.exp
    expected = [e(4) / (e(4) + 2), e(3) / (e(3) + 2), 1 / (e(5) + 2)]
    np.testing.assert_allclose(outputs["scores"][0], expected, rtol=1e-5)
    np.testing.assert_array_equal(outputs["labels"][0], [0, 1, 0])
    assert outputs["labels"].dtype == jnp.int32
    # Boxes come back in pixels of the 64x48 input: query 1 is (0.25, 0.25, 0.1, 0.1).
    np.testing.assert_allclose(outputs["boxes"][0, 0], [12.8, 9.6, 19.2, 14.4], rtol=1e-5)
    np.testing.assert_allclose(outputs["quaternion"][0, 0], [1, 0, 0, 0], atol=1e-6)


def test_refined_translation_fuses_depth_and_regression(outputs):
    t, t1, t2 = (np.asarray(outputs[k][0]) for k in ("t", "t1", "t2"))
    valid = np.asarray(outputs["t1_valid"][0])
    # Query with box centre (32, 24) px (class 1) -> the plane at 0.9 m plus the class's 5 cm
    # offset gives t1 = back-projection at 0.95 m.
    q = int(np.argmin(np.abs(t2[:, 2] - 1.0)))
    uv = np.array([0.5 * 64, 0.5 * 48])
    expected_t1 = np.asarray(geometry.backproject(uv, 0.95, K))
    assert valid[q]
    np.testing.assert_allclose(t1[q], expected_t1, atol=2e-3)
    np.testing.assert_allclose(t[q], 0.25 * t1[q] + 0.75 * t2[q], atol=1e-6)
    # The query whose box sits in the invalid quarter falls back to t2 exactly.
    r = int(np.argmin(np.abs(t2[:, 2] - 0.8)))
    assert not valid[r]
    np.testing.assert_array_equal(t[r], t2[r])


@pytest.mark.parametrize(
    "content, suffix",
    [
        ({"K": K.tolist()}, ".json"),
        ({"cam_K": K.reshape(-1).tolist(), "depth_scale": 1.0}, ".json"),
        ({"fx": 100.0, "fy": 100.0, "cx": 31.5, "cy": 23.5}, ".json"),
        ({"7": {"cam_K": K.reshape(-1).tolist()}}, ".json"),
    ],
)
def test_load_intrinsics_formats(tmp_path, content, suffix):
    path = tmp_path / f"cam{suffix}"
    path.write_text(json.dumps(content))
    np.testing.assert_allclose(predict.load_intrinsics(path), K, rtol=1e-6)


def test_load_intrinsics_ros_yaml_and_bop_entry(tmp_path):
    path = tmp_path / "camera_info.yaml"
    path.write_text("camera_matrix:\n  rows: 3\n  cols: 3\n  data: " + str(K.reshape(-1).tolist()))
    np.testing.assert_allclose(predict.load_intrinsics(path), K, rtol=1e-6)
    scene = tmp_path / "scene_camera.json"
    scene.write_text(json.dumps({"0": {"cam_K": [1, 0, 0, 0, 1, 0, 0, 0, 1]},
                                 "3": {"cam_K": K.reshape(-1).tolist()}}))  # fmt: skip
    np.testing.assert_allclose(predict.load_intrinsics(scene, 3), K, rtol=1e-6)
    with pytest.raises(predict.IntrinsicsError, match="2 entries"):
        predict.load_intrinsics(scene)
    with pytest.raises(predict.IntrinsicsError, match="no entry for image id 5"):
        predict.load_intrinsics(scene, 5)


@pytest.mark.parametrize(
    "content, match",
    [
        ({"K": [1, 2, 3]}, "field 'K' has 3 values"),
        ({"cam_K": "abc"}, "field 'cam_K' is not numeric"),
        ({"K": [[0, 0, 0], [0, 1, 0], [0, 0, 1]]}, "not a valid camera matrix"),
        ({"focal": 3}, "no camera matrix found"),
        # a dataset's classes.json passed by mistake: numbered, but no camera entries
        ({"1": "apple", "2": "avocado"}, "not a camera file: its numbered entries have no 'cam_K'"),
    ],
)
def test_load_intrinsics_errors_name_the_field(tmp_path, content, match):
    path = tmp_path / "cam.json"
    path.write_text(json.dumps(content))
    with pytest.raises(predict.IntrinsicsError, match=match) as e:
        predict.load_intrinsics(path)
    assert str(path) in str(e.value)


def test_load_intrinsics_missing_and_unparsable(tmp_path):
    with pytest.raises(predict.IntrinsicsError, match="not found"):
        predict.load_intrinsics(tmp_path / "none.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(predict.IntrinsicsError, match="cannot parse"):
        predict.load_intrinsics(bad)


def test_list_inputs(tmp_path):
    for name in ("b.png", "a.jpg", "notes.md"):
        (tmp_path / name).write_bytes(b"")
    assert [p.name for p in predict.list_inputs(str(tmp_path))] == ["a.jpg", "b.png"]
    listing = tmp_path / "list.txt"
    listing.write_text("a.jpg\nb.png\n")
    assert len(predict.list_inputs(str(listing))) == 2
    listing.write_text("a.jpg\nmissing.png\n")
    with pytest.raises(FileNotFoundError, match=r"missing\.png"):
        predict.list_inputs(str(listing))
    with pytest.raises(FileNotFoundError, match="no such file"):
        predict.list_inputs(str(tmp_path / "nope.png"))


def test_outputs_of_inputs_sharing_a_stem_keep_apart(tmp_path):
    paths = [tmp_path / "000048" / "rgb" / "000001.png", tmp_path / "000049" / "rgb" / "000001.png",
             tmp_path / "000049" / "rgb" / "000002.png"]  # fmt: skip
    assert predict.output_names(paths) == ["000048_rgb_000001", "000049_rgb_000001",
                                           "000049_rgb_000002"]  # fmt: skip
    assert predict.output_names(paths[1:]) == ["000001", "000002"]  # stems already unique


def test_overlay_draws_inside_the_box_and_depth_colours():
    image = np.zeros((48, 64, 3), np.uint8)
    info = dict(bbox_min=[[-0.02, -0.02, -0.02]], bbox_max=[[0.02, 0.02, 0.02]])
    det = dict(
        label=0,
        score=0.9,
        box=[20, 12, 44, 36],
        R=np.eye(3),
        t=[0.0, 0.0, 0.5],
        **{"class": "apple"},
    )
    out = predict.draw_overlay(image, [det], K.astype(np.float64), info)
    assert out.shape == image.shape and out.any() and not image.any()
    drawn = np.argwhere(out[14:].any(-1))  # below the class/score text
    # The projected cube spans 31.5 ± 100·0.02/0.48 ≈ ±4.2 px around the principal point; the
    # axes reach 0.02 m along x and y from the centre (4 px).
    assert drawn[:, 1].min() >= 24 and drawn[:, 1].max() <= 39  # ±2 px of line width and AA
    d = np.array([[0.0, 1.0], [2.0, 4.0]], np.float32)
    rgb = predict.colour_depth(d)
    assert rgb.dtype == np.uint8 and (rgb[0, 0] == 0).all() and rgb[1, 1].any()


@pytest.mark.parametrize("mode", ["fit", "crop"])
def test_boxes_map_back_through_either_resize_mode(mode):
    """Boxes resized into the network input (pipeline.resize, as training saw them) come back to
    the original image's pixels, the crop window's offset included."""
    from transpose_jax.data import pipeline

    K = np.array([[500.0, 0, 330.5], [0, 510.0, 241.0], [0, 0, 1]])
    boxes = np.array([[250.0, 180.0, 400.0, 300.0], [300.0, 200.0, 340.0, 260.0]])
    record = dict(
        id="r", image=np.zeros((480, 640, 3), np.uint8), depth=np.zeros((480, 640), np.float32),
        K=K, boxes=boxes, labels=np.zeros(2, np.int64), R=np.tile(np.eye(3), (2, 1, 1)),
        t=np.zeros((2, 3)), visib_fract=np.ones(2),
    )  # fmt: skip
    resized, _ = pipeline.resize(record, (120, 120), mode)
    back = predict.input_to_image(resized["boxes"], K, resized["K"])
    np.testing.assert_allclose(back, boxes, atol=1e-6)


def test_load_intrinsics_checks_the_image_size_the_file_declares(tmp_path, caplog):
    bop = tmp_path / "camera.json"  # BOP camera.json: the matrix's image size beside it
    bop.write_text(json.dumps({"fx": 100.0, "fy": 100.0, "cx": 31.5, "cy": 23.5,
                               "width": 64, "height": 48}))  # fmt: skip
    np.testing.assert_allclose(predict.load_intrinsics(bop, image_hw=(48, 64)), K, rtol=1e-6)
    with pytest.raises(predict.IntrinsicsError, match=r"for 64x48 images .*the image is 128x96"):
        predict.load_intrinsics(bop, image_hw=(96, 128))
    ros = tmp_path / "camera_info.yaml"
    ros.write_text("image_width: 64\nimage_height: 48\ncamera_matrix:\n  data: "
                   + str(K.reshape(-1).tolist()))  # fmt: skip
    with pytest.raises(predict.IntrinsicsError, match="fields image_width, image_height"):
        predict.load_intrinsics(ros, image_hw=(24, 32))
    plain = tmp_path / "K.json"  # no size given: only the principal point can tell
    plain.write_text(json.dumps({"K": K.tolist()}))
    with caplog.at_level(logging.WARNING, logger="transpose_jax.predict"):
        np.testing.assert_allclose(predict.load_intrinsics(plain, image_hw=(20, 30)), K)
    assert "principal point (31.5, 23.5) lies outside the 30x20 image" in caplog.text


# ---- bad input ----------------------------------------------------------------------------


def _intrinsics(tmp_path, content, name="cam.json"):
    path = tmp_path / name
    path.write_text(content if isinstance(content, str) else json.dumps(content))
    return path


def test_transposed_camera_matrix_is_refused(tmp_path):
    """MATLAB's IntrinsicMatrix (K transposed) used to pass: cx = cy = 0 lies "inside" the image,
    and the poses came out computed with it."""
    path = _intrinsics(tmp_path, {"K": K.T.tolist()})
    with pytest.raises(predict.IntrinsicsError, match=r"field 'K' is not a valid camera matrix "
                       r"\(the last column is \[0, 0, 1\].*looks transposed") as e:  # fmt: skip
        predict.load_intrinsics(path, image_hw=(48, 64))
    assert str(path) in str(e.value)
    assert isinstance(e.value, DatasetError)  # one line from every entry point (USER_ERRORS)
    skewed = K.astype(np.float64).copy()
    skewed[0, 1] = 0.5  # a skew is allowed
    path = _intrinsics(tmp_path, {"K": skewed.tolist()})
    np.testing.assert_allclose(predict.load_intrinsics(path), skewed)


@pytest.mark.parametrize(
    "content, suffix, field",
    [
        ({"K": K.tolist(), "D": [0.1, -0.05, 0, 0, 0]}, ".json", "D"),
        ({"fx": 100.0, "fy": 100.0, "cx": 31.5, "cy": 23.5, "k1": -0.2}, ".json", "k1"),
        ({"camera_matrix": {"data": K.ravel().tolist()},
          "distortion_coefficients": {"rows": 1, "cols": 5, "data": [0.1, 0, 0, 0, 0]}},
         ".yaml", "distortion_coefficients"),
        ({"3": {"cam_K": K.ravel().tolist(), "dist_coeffs": [0.1, 0, 0, 0]}}, ".json",
         r"3\.dist_coeffs"),
    ],
)  # fmt: skip
def test_distortion_coefficients_are_not_dropped(tmp_path, content, suffix, field):
    """Non-zero distortion beside K was ignored; poses of a distorted image would be wrong."""
    path = _intrinsics(tmp_path, content, f"cam{suffix}")  # JSON is valid YAML
    with pytest.raises(predict.IntrinsicsError, match=rf"field {field} holds non-zero lens "
                       r"distortion .*Undistort the images first") as e:  # fmt: skip
        predict.load_intrinsics(path, 3)
    assert str(path) in str(e.value)


def test_zero_distortion_coefficients_are_accepted(tmp_path):
    path = tmp_path / "camera_info.yaml"  # a ROS camera_info of a rectified stream
    zeros = "\ndistortion_coefficients:\n  data: [0.0, 0.0, 0.0, 0.0, 0.0]\n"
    path.write_text("camera_matrix:\n  data: " + str(K.reshape(-1).tolist()) + zeros)
    np.testing.assert_allclose(predict.load_intrinsics(path), K, rtol=1e-6)


def test_damaged_calibration_names_the_file_and_the_rerun(tmp_path):
    config = default_config()
    path = tmp_path / "calibration.json"
    path.write_text('{"w1": [0.5, 0.5')  # a write cut short
    rerun = r"delete it and run the command .*--config\.train\.steps=4 "
    with pytest.raises(
        DatasetError, match=r"calibration\.json: truncated or invalid JSON .*" + rerun
    ) as e:
        predict._calibration(config, tmp_path, 2, 4)
    assert str(path) in str(e.value)
    path.write_text(json.dumps({"w1": [0.5, 0.5], "depth_offset": [0.0, 0.1, 0.2]}))
    with pytest.raises(
        DatasetError, match=r"field 'depth_offset' is \[0\.0, 0\.1, 0\.2\], expected 1 or 2 finite"
    ):
        predict._calibration(config, tmp_path, 2, 4)
    path.write_text(json.dumps({"w1": [0.5, 0.5]}))
    with pytest.raises(DatasetError, match=r"field 'depth_offset' is missing"):
        predict._calibration(config, tmp_path, 2, 4)
    path.write_text(json.dumps({"w1": 0.5, "depth_offset": [0.0, 0.1]}))  # one w1 for all
    w1, offset = predict._calibration(config, tmp_path, 2, 4)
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
        predict._calibration(config, tmp_path, 2, 4)
    config.refine.fusion = "depth"
    w1, _ = predict._calibration(config, tmp_path, 2, 4)
    np.testing.assert_allclose(w1, [0.4, 0.6])
    path.write_text(json.dumps({"w1": [0.4, 0.6], "depth_offset": 0.0}))  # an older file
    with pytest.raises(DatasetError, match=r"field 'fusion' is 'translation'"):
        predict._calibration(config, tmp_path, 2, 4)


def test_damaged_model_info_names_the_file(tmp_path):
    models = dict(names=["a", "b"], diameter=[0.1, 0.2], symmetric=[False, True],
                  points=np.zeros((2, 4, 3)))  # fmt: skip
    path = predict.save_model_info(tmp_path, models)
    assert predict.load_model_info(tmp_path, 2)["names"] == ["a", "b"]
    (tmp_path / "checkpoints" / "7").mkdir(parents=True)
    text = path.read_text()
    path.write_text(text[: len(text) // 2])
    with pytest.raises(DatasetError, match=r"models\.json: truncated or invalid JSON .*"
                       r"--config\.train\.steps=7 .*models\.json is written again"):  # fmt: skip
        predict.load_model_info(tmp_path)
    path.write_text(text)
    with pytest.raises(DatasetError, match=r"field 'names' is \(2,\), expected shape \(3,\) "
                       r"\(3 classes, config\.model\.num_classes\)"):  # fmt: skip
        predict.load_model_info(tmp_path, 3)
    info = json.loads(text)
    info["bbox_max"] = info["bbox_max"][:1]
    path.write_text(json.dumps(info))
    with pytest.raises(
        DatasetError, match=r"field 'bbox_max' is \(1, 3\), expected shape \(2, 3\)"
    ):
        predict.load_model_info(tmp_path)


def test_empty_input_list_is_refused(tmp_path):
    listing = tmp_path / "empty.txt"
    listing.write_text("\n  \n")
    with pytest.raises(FileNotFoundError, match=r"--input .*empty\.txt: the list names no image"):
        predict.list_inputs(str(listing))


def test_an_image_that_cannot_be_written_raises(tmp_path):
    """cv2.imwrite's False return (full disk, no permission) was ignored: the overlay was lost."""
    (tmp_path / "a_overlay.png").mkdir()  # imwrite cannot write over a folder
    image = np.zeros((48, 64, 3), np.uint8)
    info = dict(bbox_min=[[-0.02] * 3], bbox_max=[[0.02] * 3])
    with pytest.raises(OSError, match=r"a_overlay\.png: "):
        predict._write(tmp_path, "a", image, K, [], np.ones((12, 16)), info, "")
    assert (tmp_path / "a.json").is_file()


def test_out_pointing_at_a_file_is_refused(tmp_path, capsys):
    """``--out FILE`` was a raw ``FileExistsError`` traceback."""
    taken = tmp_path / "afile"
    taken.write_text("")
    argv = ["--config", str(pathlib.Path(__file__).parents[1] / "configs" / "tiny.py"),
            "--workdir", str(tmp_path / "run"), "--input", str(tmp_path / "x.png"),
            "--intrinsics", str(tmp_path / "cam.json"), "--out", str(taken)]  # fmt: skip
    with pytest.raises(SystemExit) as e:
        predict.main(argv)
    assert e.value.code == 2
    assert f"--out {taken}: exists and is not a folder" in capsys.readouterr().err
