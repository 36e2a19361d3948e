"""The jitted pipeline (with stand-in networks of known output) and the bin/predict command line."""

import logging
import pathlib
import re

import cv2
import flax.linen as nn
import jax.numpy as jnp
import numpy as np
import pytest

from transpose_jax import geometry, predict, run_files
from transpose_jax.config import load_config

#: the class itself, kept where a test replaces ``predict.Predictor`` with a stand-in's factory
PREDICTOR = predict.Predictor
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


def test_a_folder_lists_every_image_suffix_and_says_what_it_skips(tmp_path, caplog):
    """.webp and .ppm images were left out of a folder without a word (given alone, each
    predicted); the files skipped are counted by kind."""
    import cv2

    for name in ("a.webp", "b.png", "c.ppm", "b_overlay.png", "b_depth.png"):
        cv2.imwrite(str(tmp_path / name), np.zeros((8, 8, 3), np.uint8))
    (tmp_path / "notes.md").write_text("x")
    (tmp_path / "b.json").write_text("{}")
    with caplog.at_level(logging.INFO, logger="transpose_jax.predict"):
        names = [p.name for p in predict.list_inputs(str(tmp_path))]
    assert names == ["a.webp", "b.png", "c.ppm"]
    assert "2 files skipped, not images (suffixes .json, .md)" in caplog.text
    assert "2 of its images skipped as this command's own outputs" in caplog.text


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
    (tmp_path / "clip.MP4").write_bytes(b"")
    with pytest.raises(ValueError, match=r"clip\.MP4: a video; give it as --video "):
        predict.list_inputs(str(tmp_path / "clip.MP4"))


def test_lists_with_a_byte_order_mark_comments_or_folders_and_recursive_patterns(tmp_path):
    """A list saved with a byte-order mark read it into the first path, a ``#`` line was taken
    as a path, a folder line was "not found", and ``**`` matched one level only (the images
    deeper were dropped silently)."""
    for name in ("a/x.png", "a/b/y.png", "a/b/c/z.png"):
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_bytes(b"")
    listing = tmp_path / "list.txt"
    listing.write_bytes(b"\xef\xbb\xbf# images of the first shelf\na/x.png\n\na/b/y.png\n")
    assert [p.name for p in predict.list_inputs(str(listing))] == ["x.png", "y.png"]
    listing.write_bytes("a/x.png\na/b/y.png\n".encode("utf-16"))  # Notepad's "Unicode"
    assert [p.name for p in predict.list_inputs(str(listing))] == ["x.png", "y.png"]
    listing.write_text("a/x.png\na/b\n")
    with pytest.raises(FileNotFoundError, match=r"list\.txt: lists folders, not images: .*a/b"):
        predict.list_inputs(str(listing))
    found = predict.list_inputs(str(tmp_path / "a" / "**" / "*.png"))
    assert sorted(p.name for p in found) == ["x.png", "y.png", "z.png"]


def test_a_ycbv_video_folder_gives_its_colour_images(tmp_path, caplog):
    """A YCB-Video video folder holds each frame's -color, -depth and -label PNGs: the depth PNG
    (uint16) stopped the run after the first image, and the label PNGs were predicted as grey
    photos. A folder skips them; a glob picks the colour images as well."""
    for frame in ("000001", "000002"):
        for kind in ("color", "depth", "label"):
            (tmp_path / f"{frame}-{kind}.png").write_bytes(b"")
    with caplog.at_level(logging.INFO, logger="transpose_jax.predict"):
        names = [p.name for p in predict.list_inputs(str(tmp_path))]
    assert names == ["000001-color.png", "000002-color.png"]
    assert "4 of its images skipped as depth or label images" in caplog.text
    (tmp_path / "000001-meta.mat").write_bytes(b"")
    for pattern in ("*-color.png", "*", "0000*"):  # filtered as the folder is
        assert [p.name for p in predict.list_inputs(str(tmp_path / pattern))] == names, pattern
    with pytest.raises(FileNotFoundError, match=r"the pattern matches no image"):
        predict.list_inputs(str(tmp_path / "*.jpg"))


def test_outputs_of_inputs_sharing_a_stem_keep_apart(tmp_path):
    paths = [tmp_path / "000048" / "rgb" / "000001.png", tmp_path / "000049" / "rgb" / "000001.png",
             tmp_path / "000049" / "rgb" / "000002.png"]  # fmt: skip
    assert predict.output_names(paths) == ["000048_rgb_000001", "000049_rgb_000001",
                                           "000049_rgb_000002"]  # fmt: skip
    assert predict.output_names(paths[1:]) == ["000001", "000002"]  # stems already unique
    # a.png beside a.jpg: the same stem and folder, so the second overwrote the first's outputs
    pair = [tmp_path / "a.png", tmp_path / "a.jpg", tmp_path / "b.png"]
    assert predict.output_names(pair) == ["a_png", "a_jpg", "b_png"]
    # "a_b/s.png" and "a/b/s.png" join to the same name even with the suffix: the index is added
    tricky = [tmp_path / "a_b" / "s.png", tmp_path / "a" / "b" / "s.png"]
    assert predict.output_names(tricky) == ["000000_a_b_s_png", "000001_a_b_s_png"]
    with pytest.raises(ValueError, match=r"--input lists 1 image\(s\) twice, e.g. .*a\.png"):
        predict.output_names([tmp_path / "a.png", tmp_path / "a.png"])


def test_resize_note_says_what_a_crop_leaves_unseen():
    assert predict._resize_note((60, 80), (60, 80)) == ""
    assert predict._resize_note((375, 1242), (352, 640), "fit") == (
        "resized from 1242x375 to fit 640x352; K adjusted"
    )
    # scaled by 352/375 to 1166 columns, the centre 640 kept (263-903): source columns 280-962
    note = predict._resize_note((375, 1242), (352, 640), "crop")
    assert (
        "centre-cropped (data.resize_mode='crop'): only source columns 280-962 and rows 0-375"
        in note
    )


@pytest.mark.parametrize("mode", ["fit", "crop"])
def test_boxes_map_back_through_either_resize_mode(mode):
    """Boxes resized into the network input (resize.resize, as training saw them) come back to
    the original image's pixels, the crop window's offset included."""
    from transpose_jax.data import resize

    K = np.array([[500.0, 0, 330.5], [0, 510.0, 241.0], [0, 0, 1]])
    boxes = np.array([[250.0, 180.0, 400.0, 300.0], [300.0, 200.0, 340.0, 260.0]])
    record = dict(
        id="r", image=np.zeros((480, 640, 3), np.uint8), depth=np.zeros((480, 640), np.float32),
        K=K, boxes=boxes, labels=np.zeros(2, np.int64), R=np.tile(np.eye(3), (2, 1, 1)),
        t=np.zeros((2, 3)), visib_fract=np.ones(2),
    )  # fmt: skip
    resized, _ = resize.resize(record, (120, 120), mode)
    back = predict.input_to_image(resized["boxes"], K, resized["K"])
    np.testing.assert_allclose(back, boxes, atol=1e-6)


def test_empty_input_list_is_refused(tmp_path):
    listing = tmp_path / "empty.txt"
    listing.write_text("\n  \n")
    with pytest.raises(FileNotFoundError, match=r"--input .*empty\.txt: the list names no image"):
        predict.list_inputs(str(listing))


def test_an_image_that_cannot_be_written_raises(tmp_path):
    """cv2.imwrite's False return (full disk, no permission) was ignored: the overlay was lost.
    The JSON is written last, so a failed picture leaves no JSON that looks finished."""
    (tmp_path / "a_overlay.png").mkdir()  # no file can be written over a folder
    image = np.zeros((48, 64, 3), np.uint8)
    info = dict(bbox_min=[[-0.02] * 3], bbox_max=[[0.02] * 3])
    with pytest.raises(OSError, match=r"a_overlay\.png: cannot write the image"):
        predict._write(tmp_path, "a", image, K, [], np.ones((12, 16)), info, "")
    assert not (tmp_path / "a.json").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_overlay.png"]  # no temporary left


def test_depths_beyond_the_png_range_are_counted_and_warned(tmp_path, caplog):
    """_depth_mm.png (uint16 mm) clipped depths beyond 65.535 m without a word (KITTI's 80 m)."""
    import json

    image = np.zeros((48, 64, 3), np.uint8)
    depth = np.full((48, 64), 10.0)
    depth[:2] = 70.0
    with caplog.at_level(logging.WARNING):
        predict._write(tmp_path, "a", image, K, [], depth, {}, "", networks=("depth",))
    assert "a: 128 depth pixels beyond 65.535 m saturate a_depth_mm.png" in caplog.text
    assert json.loads((tmp_path / "a.json").read_text())["depth_mm_saturated"] == 128
    mm = cv2.imread(str(tmp_path / "a_depth_mm.png"), cv2.IMREAD_UNCHANGED)
    assert mm[0, 0] == 65535 and mm[10, 0] == 10000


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


def _stand_in_predictor(corrupt=None):
    """A Predictor of the stand-in networks (no run folder): input 64x48, threshold 0, and
    ``corrupt(out) -> out`` applied to the jitted function's outputs."""
    import jax

    p = object.__new__(PREDICTOR)
    p.image_size, p.resize_mode, p.score_threshold = (48, 64), "fit", 0.0
    p.camera, p.virtual_camera, p.seen_fraction, p._focal_warned = None, False, None, set()
    p.networks = ("detector", "depth")
    p.checkpoint = run_files.RestoredCheckpoint(step=0, parameters="own")
    p.info = dict(names=["a", "b"], bbox_min=[[-0.02] * 3] * 2, bbox_max=[[0.02] * 3] * 2)
    p.variables = dict(
        detector=FixedDetector().init({"params": jax.random.key(0)}, jnp.zeros((1, 48, 64, 3))),
        depth={},
        w1=jnp.array([0.25, 0.25]),
        depth_offset=jnp.zeros(2),
    )
    fn = predict.make_predict_fn(FixedDetector(), PlaneDepth(), window=1)
    p.fn = fn if corrupt is None else (lambda *a: corrupt(dict(fn(*a))))
    return p


def _refuse(constant):
    """``json.loads``' parse_constant: NaN and Infinity are not JSON."""
    raise ValueError(f"{constant} in the JSON")


def test_written_json_is_strict_json_without_nan(tmp_path):
    """A query without t1 (its patch on invalid depth) wrote ``"t1": [NaN, NaN, NaN]``, which is
    not JSON (strict parsers refuse it); its t1 is now null beside ``t1_valid: false``."""
    import json

    image = np.zeros((48, 64, 3), np.uint8)
    p = _stand_in_predictor()
    dets, depth = p(image, K)
    assert [d["t1_valid"] for d in dets] == [True, True, False]
    assert dets[2]["t1"] is None and dets[2]["t"] == dets[2]["t2"]
    predict._write(tmp_path, "a", image, K, dets, depth, p.info, "")
    record = json.loads((tmp_path / "a.json").read_text(), parse_constant=_refuse)
    assert record["detections"][2]["t1"] is None
    assert all(np.isfinite(d["t1"]).all() for d in record["detections"][:2])


@pytest.mark.parametrize("key", ["t2", "depth", "scores", "boxes", "quaternion"])
def test_a_non_finite_prediction_is_refused_not_written(key):
    """NaN in a pose or the depth map was written to the JSON and the pictures, exit status 0
    (bin/evaluate stops on it); bin/predict now stops naming what is not finite."""
    from transpose_jax.evaluate import NonFinitePredictionError

    def corrupt(out):
        out[key] = out[key].at[(0,) * out[key].ndim].set(jnp.nan)
        if key == "t2":
            out["t"] = out["t"].at[0, 0, 0].set(jnp.nan)
        return out

    with pytest.raises(NonFinitePredictionError, match=rf"not finite \(.*\b{key}\b"):
        _stand_in_predictor(corrupt)(np.zeros((48, 64, 3), np.uint8), K)


def test_depth_comes_back_at_the_image_size():
    """The depth map was the padded network input's at a quarter resolution (16x12 for any
    image), padding included; it is now the image's own [H, W], 0 where nothing covers it."""
    image = np.zeros((37, 91, 3), np.uint8)  # fit: 64x26 of the 64x48 input is real
    K_odd = np.array([[80.0, 0, 45.0], [0, 80.0, 18.0], [0, 0, 1]])
    _, depth = _stand_in_predictor()(image, K_odd)
    assert depth.shape == (37, 91) and depth.dtype == np.float32
    np.testing.assert_allclose(depth[:10, :10], 0.9, rtol=1e-6)  # PlaneDepth's plane


@pytest.mark.parametrize("value", ["nan", "1.5", "-0.1"])
def test_score_threshold_outside_0_1_is_refused(tmp_path, capsys, value):
    """``--score-threshold nan`` kept every query (nothing scores below NaN), silently."""
    argv = ["--config", str(pathlib.Path(__file__).parents[1] / "configs" / "tiny.py"),
            "--workdir", str(tmp_path / "run"), "--input", str(tmp_path / "x.png"),
            "--intrinsics", str(tmp_path / "cam.json"), "--out", str(tmp_path / "out"),
            "--score-threshold", value]  # fmt: skip
    with pytest.raises(SystemExit) as e:
        predict.main(argv)
    assert e.value.code == 2
    assert f"--score-threshold {value}: must lie in [0, 1]" in capsys.readouterr().err


def test_negative_max_frames_is_refused(tmp_path, capsys):
    """``--max-frames -3`` ran the video to its end, as 0 asks."""
    argv = ["--config", str(pathlib.Path(__file__).parents[1] / "configs" / "tiny.py"),
            "--workdir", str(tmp_path / "run"), "--video", str(tmp_path / "v.mp4"),
            "--intrinsics", str(tmp_path / "cam.json"), "--out", str(tmp_path / "out"),
            "--max-frames", "-3"]  # fmt: skip
    with pytest.raises(SystemExit) as e:
        predict.main(argv)
    assert e.value.code == 2
    assert "--max-frames -3: must be ≥ 0" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_top_k_below_one_is_refused():
    """``top_k=-1`` kept all but the last query (``order[:, :-1]``)."""
    with pytest.raises(ValueError, match=r"top_k must be an int >= 1 or None, got -1"):
        predict.make_predict_fn(FixedDetector(), PlaneDepth(), top_k=-1)


@pytest.mark.parametrize("broken", [False, True])
def test_cli_writes_strict_json_and_image_sized_pictures_or_stops_on_nan(
    tmp_path, monkeypatch, capsys, broken
):
    """bin/predict end to end on the stand-in networks, for a 91x37 image: exit 0 with strict
    JSON and both pictures at the image's size; a NaN pose exits 1 naming the image, unwritten."""
    import json

    import cv2

    def corrupt(out):
        out["t"] = out["t"].at[0, 0].set(jnp.nan)
        return out

    stand_in = _stand_in_predictor(corrupt if broken else None)
    monkeypatch.setattr(predict, "Predictor", lambda *a, **k: stand_in)
    cv2.imwrite(str(tmp_path / "im.png"), np.full((37, 91, 3), 90, np.uint8))
    (tmp_path / "cam.json").write_text(json.dumps(dict(fx=80.0, fy=80.0, cx=45.0, cy=18.0)))
    out = tmp_path / "out"
    argv = ["--config", str(pathlib.Path(__file__).parents[1] / "configs" / "tiny.py"),
            "--workdir", str(tmp_path / "run"), "--input", str(tmp_path / "im.png"),
            "--intrinsics", str(tmp_path / "cam.json"), "--out", str(out),
            "--score-threshold", "0"]  # fmt: skip
    code = predict.main(argv)
    if broken:
        assert code == 1 and not (out / "im.json").exists()
        err = capsys.readouterr().err
        assert f"{tmp_path / 'im.png'}: the prediction is not finite (t of query 0)" in err
        return
    assert code == 0
    record = json.loads((out / "im.json").read_text(), parse_constant=_refuse)
    assert len(record["detections"]) == 3 and record["score_threshold"] == 0.0
    for suffix in ("_overlay.png", "_depth.png"):
        assert cv2.imread(str(out / f"im{suffix}")).shape == (37, 91, 3), suffix
    # no detection above the threshold: the log says which threshold, the best query's score
    # (query 1's class-0 softmax of FixedDetector's logits), and how to see more
    stand_in.score_threshold = 1.0
    capsys.readouterr()
    assert predict.main([*argv[:-1], "1", "--out", str(tmp_path / "none")]) == 0
    err = capsys.readouterr().err
    best = np.exp(4.0) / (np.exp(4.0) + 2.0)
    assert (
        f"im.png: 0 detections scoring ≥ --score-threshold 1.0 (the best query scored "
        f"{best:.3f}; a lower threshold" in err
    ), err
    # the metric depth, in millimetres: PlaneDepth's 0.9 m plane
    mm = cv2.imread(str(out / "im_depth_mm.png"), cv2.IMREAD_UNCHANGED)
    assert (
        mm.dtype == np.uint16
        and mm.shape == (37, 91)
        and mm[:10, :10].tolist() == [[900] * 10] * 10
    )


def test_video_overlay_keeps_the_source_frame_rate(tmp_path):
    """The overlay video was always written at 30 frames per second: a 10 fps clip played 3x
    too fast."""
    import argparse
    import json

    import cv2

    writer = cv2.VideoWriter(
        str(tmp_path / "in.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 10, (64, 48)
    )
    assert writer.isOpened()
    for i in range(3):
        writer.write(np.full((48, 64, 3), 40 * i, np.uint8))
    writer.release()
    (tmp_path / "cam.json").write_text(json.dumps(dict(fx=80.0, fy=80.0, cx=31.5, cy=23.5)))
    args = argparse.Namespace(video=str(tmp_path / "in.mp4"), intrinsics=str(tmp_path / "cam.json"),
                              max_frames=0)  # fmt: skip
    assert predict._run_video(args, _stand_in_predictor(), tmp_path) == 0
    cap = cv2.VideoCapture(str(tmp_path / "overlay.mp4"))
    assert cap.get(cv2.CAP_PROP_FPS) == pytest.approx(10.0)
    assert cap.get(cv2.CAP_PROP_FRAME_COUNT) == 3
    cap.release()


def test_a_missing_intrinsics_file_names_the_flag_before_the_run_loads(tmp_path, capsys):
    """The run folder does not exist either: the intrinsics are checked first, naming the flag."""
    argv = ["--config", str(pathlib.Path(__file__).parents[1] / "configs" / "tiny.py"),
            "--workdir", str(tmp_path / "run"), "--input", str(tmp_path / "x.png"),
            "--intrinsics", str(tmp_path / "cam.json"), "--out", str(tmp_path / "out")]  # fmt: skip
    with pytest.raises(SystemExit) as e:
        predict.main(argv)
    assert e.value.code == 2
    assert f"--intrinsics {tmp_path / 'cam.json'}: no such file" in capsys.readouterr().err
    # --video: the camera file's fields too (they were read at the first frame, after the run)
    (tmp_path / "cam.json").write_text('{"fx": 80, "fy": 80, "cx": 31.5}')
    (tmp_path / "clip.mp4").write_bytes(b"")
    video = [*argv[:4], "--video", str(tmp_path / "clip.mp4"), *argv[6:]]
    with pytest.raises(SystemExit):
        predict.main(video)
    assert "cam.json: fields fx, fy, cx without cy" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_the_predictor_refuses_a_threshold_outside_0_1(tmp_path):
    config = load_config(pathlib.Path(__file__).parents[1] / "configs" / "tiny.py")
    with pytest.raises(ValueError, match=r"score_threshold nan: must lie in \[0, 1\]"):
        predict.Predictor(config, tmp_path / "run", score_threshold=float("nan"))


def test_an_output_that_would_overwrite_an_input_image_is_refused(tmp_path, capsys):
    """--out the inputs' folder, a list naming a.png and a_depth.png: a's depth picture would
    replace the input a_depth.png, refused before the run loads, --overwrite or not. (A folder
    skips a_depth.png as this command's own picture; its outputs existing is refused below.)"""
    import cv2

    images = tmp_path / "images"
    images.mkdir()
    for name in ("a.png", "a_depth.png"):
        cv2.imwrite(str(images / name), np.zeros((8, 8, 3), np.uint8))
    (images / "list.txt").write_text("a.png\na_depth.png\n")
    (tmp_path / "cam.json").write_text('{"fx": 10, "fy": 10, "cx": 4, "cy": 4}')
    argv = ["--config", str(pathlib.Path(__file__).parents[1] / "configs" / "tiny.py"),
            "--workdir", str(tmp_path / "run"), "--input", str(images / "list.txt"),
            "--intrinsics", str(tmp_path / "cam.json"), "--out", str(images)]  # fmt: skip
    for extra in ([], ["--overwrite"]):
        with pytest.raises(SystemExit) as e:
            predict.main(argv + extra)
        assert e.value.code == 2
        assert "a_depth.png would overwrite that input image" in capsys.readouterr().err
    assert sorted(p.name for p in images.iterdir()) == ["a.png", "a_depth.png", "list.txt"]


def _cli(tmp_path, monkeypatch, images, intrinsics, out, *extra):
    """``predict.main`` on the stand-in networks (threshold 0) for ``images`` (name -> array),
    written into ``tmp_path / 'in'``; returns (exit code, the --out folder)."""
    import cv2

    stand_in = _stand_in_predictor()
    monkeypatch.setattr(predict, "Predictor", lambda *a, **k: stand_in)
    (tmp_path / "in").mkdir(exist_ok=True)
    for name, array in images.items():
        cv2.imwrite(str(tmp_path / "in" / name), array)
    argv = ["--config", str(pathlib.Path(__file__).parents[1] / "configs" / "tiny.py"),
            "--workdir", str(tmp_path / "run"), "--input", str(tmp_path / "in"),
            "--intrinsics", str(intrinsics), "--out", str(tmp_path / out),
            "--score-threshold", "0", *extra]  # fmt: skip
    try:
        return predict.main(argv), tmp_path / out
    except SystemExit as e:
        return e.code, tmp_path / out


def test_existing_outputs_are_kept_unless_overwrite_is_given(tmp_path, monkeypatch, capsys):
    """A LabelMe a.json beside a.png, --out that folder: the annotation was replaced by the
    prediction without a word; and a second run into one --out replaced the first's results."""
    import json

    (tmp_path / "cam.json").write_text('{"fx": 80, "fy": 80, "cx": 31.5, "cy": 23.5}')
    (tmp_path / "in").mkdir()
    (tmp_path / "in" / "a.json").write_text('{"shapes": []}')  # the user's annotation
    image = {"a.png": np.full((48, 64, 3), 90, np.uint8)}
    code, out = _cli(tmp_path, monkeypatch, image, tmp_path / "cam.json", "in")
    assert code == 2
    err = capsys.readouterr().err
    assert "--out" in err and "1 of the files this run writes exist already (first a.json); " \
        "give --overwrite" in err, err  # fmt: skip
    assert (tmp_path / "in" / "a.json").read_text() == '{"shapes": []}'
    code, out = _cli(tmp_path, monkeypatch, image, tmp_path / "cam.json", "out")
    assert code == 0 and (out / "a_overlay.png").is_file()
    code, _ = _cli(tmp_path, monkeypatch, image, tmp_path / "cam.json", "out")
    assert code == 2 and "4 of the files this run writes exist already" in capsys.readouterr().err
    (out / "a.json").write_text("stale")
    code, _ = _cli(tmp_path, monkeypatch, image, tmp_path / "cam.json", "out", "--overwrite")
    assert code == 0 and json.loads((out / "a.json").read_text())["image"] == "a"
    # predicted into its own folder and predicted again: its pictures are not read as photos
    code, _ = _cli(tmp_path, monkeypatch, image, tmp_path / "cam.json", "in", "--overwrite")
    assert code == 0 and (tmp_path / "in" / "a_depth_mm.png").is_file()
    assert [p.name for p in predict.list_inputs(str(tmp_path / "in"))] == ["a.png"]


def test_each_image_takes_its_own_camera_file_from_a_folder(tmp_path, monkeypatch, capsys):
    """KITTI's image_2/ holds frames of two sizes and calibrations; one --intrinsics file gave
    every frame the first's K without a word. One file for two sizes is refused; a folder of
    per-image files gives each its own."""
    import json

    images = {"a.png": np.full((48, 64, 3), 90, np.uint8),
              "b.png": np.full((40, 60, 3), 90, np.uint8)}  # fmt: skip
    (tmp_path / "cam.json").write_text('{"fx": 80, "fy": 80, "cx": 31.5, "cy": 23.5}')
    code, out = _cli(tmp_path, monkeypatch, images, tmp_path / "cam.json", "one")
    assert code == 1  # the image of the other size is named and skipped, the first predicted
    err = capsys.readouterr().err
    assert "cam.json: one camera matrix for images of two sizes (a.png 64x48, b.png 60x40)" in err
    assert (out / "a.json").is_file() and not (out / "b.json").exists()
    calib = tmp_path / "calib"
    calib.mkdir()
    (calib / "a.json").write_text('{"fx": 80, "fy": 80, "cx": 31.5, "cy": 23.5}')
    code, out = _cli(tmp_path, monkeypatch, images, calib, "two")
    assert code == 2 and "--intrinsics" in (err := capsys.readouterr().err)
    assert "calib: no camera file for b.png" in err and not out.joinpath("a.json").exists()
    (calib / "b.json").write_text('{"fx": 70, "fy": 70, "cx": 29.5, "cy": 19.5}')
    code, out = _cli(tmp_path, monkeypatch, images, calib, "two")
    assert code == 0
    for name, fx in (("a", 80.0), ("b", 70.0)):
        assert json.loads((out / f"{name}.json").read_text())["K"][0][0] == fx
    # a YCB-Video frame's -meta.mat is found for its -color.png
    (calib / "000001-meta.mat").write_bytes(b"")
    assert predict.intrinsics_file(calib, calib / "000001-color.png").name == "000001-meta.mat"
    (calib / "b.yaml").write_text("")
    with pytest.raises(predict.IntrinsicsError, match=r"2 camera files for b\.png"):
        predict.intrinsics_file(calib, tmp_path / "in" / "b.png")


def test_the_predictor_checks_its_image_and_camera_matrix():
    """The Python API took a float image in [0, 1] or a uint16 one into a uint8 buffer and
    predicted on the wreck; a 9-vector or transposed K failed deep inside, or not at all."""
    from transpose_jax.data.io import DatasetError

    p = _stand_in_predictor()
    rgb = np.full((48, 64, 3), 90, np.uint8)
    dets, _ = p(rgb, K.tolist())  # a list is a matrix too
    assert len(dets) == 3
    grey, _ = p(rgb[..., 0], K)
    rgba, _ = p(np.concatenate([rgb, np.zeros((48, 64, 1), np.uint8)], -1), K)
    assert [d["box"] for d in grey] == [d["box"] for d in rgba] == [d["box"] for d in dets]
    with pytest.raises(DatasetError, match=r"Predictor: image dtype is float64, expected uint8 "
                                           r"\(a float image in \[0, 1\]"):  # fmt: skip
        p(rgb / 255.0, K)
    with pytest.raises(DatasetError, match=r"Predictor: image dtype is uint16, expected uint8 "
                                           r"\(16 bits a channel: \(image >> 8\)"):  # fmt: skip
        p(rgb.astype(np.uint16) * 256, K)
    with pytest.raises(DatasetError, match=r"Predictor: image has 2 channels, expected 3"):
        p(rgb[..., :2], K)
    with pytest.raises(DatasetError, match=r"field 'K' .*\(shape \(9,\), expected \(3, 3\)"):
        p(rgb, K.ravel())
    with pytest.raises(DatasetError, match=r"field 'K' .* looks transposed"):
        p(rgb, K.T)


def test_a_list_that_is_not_text_is_named(tmp_path):
    (tmp_path / "list.txt").write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00")
    with pytest.raises(ValueError, match=r"--input .*list\.txt: not a text list of image paths"):
        predict.list_inputs(str(tmp_path / "list.txt"))


def test_a_scene_camera_json_is_refused_for_another_scenes_images(tmp_path):
    """One scene's scene_camera.json gave every scene's images its camera, silently."""
    for scene in ("000000", "000001"):
        (tmp_path / scene / "rgb").mkdir(parents=True)
        (tmp_path / scene / "scene_camera.json").write_text("{}")
    own = tmp_path / "000000" / "scene_camera.json"
    predict._check_scene_camera([tmp_path / "000000" / "rgb" / "000003.png"], own)
    other = tmp_path / "000001" / "rgb" / "000003.png"
    message = (
        r"000003\.png belongs to the BOP scene .*000001, whose camera is .*000001/scene_camera"
    )
    with pytest.raises(ValueError, match=message):
        predict._check_scene_camera([tmp_path / "000000" / "rgb" / "000003.png", other], own)
    predict._check_scene_camera([other], tmp_path / "cam.json")  # any other file: the user's K


@pytest.mark.parametrize("stage", ["depth", "detector"])
def test_a_run_of_one_network_predicts_what_it_has(stage, tmp_path, capsys):
    """bin/predict refused every run but train.stage=both: a KITTI depth run had no way to give
    the depth of new images. A depth run writes the depth pictures, a detector run the JSON and
    overlay with t = t2 unrefined; the JSON names the networks, and a depth run's --video (no
    detections to draw) is refused with the flag named."""
    import json

    import cv2
    from tiny_runs import stage_run

    run, _ = stage_run(tmp_path / "run", stage, 0.0)
    cv2.imwrite(str(tmp_path / "im.png"), np.full((64, 64, 3), 90, np.uint8))
    (tmp_path / "cam.json").write_text(json.dumps(dict(fx=80.0, fy=80.0, cx=32.0, cy=32.0)))
    out = tmp_path / "out" / "new"
    argv = ["--workdir", str(run), "--input", str(tmp_path / "im.png"), "--intrinsics",
            str(tmp_path / "cam.json"), "--out", str(out), "--score-threshold", "0"]  # fmt: skip
    with pytest.raises(SystemExit):  # --step: that checkpoint, or an error naming those present
        predict.main([*argv, "--step", "7"])
    assert "no checkpoint at step 7 in " in capsys.readouterr().err
    assert not (tmp_path / "out").exists()  # the refused run leaves no empty folders behind
    assert predict.main([*argv, "--step", "40"]) == 0
    record = json.loads((out / "im.json").read_text())
    assert record["networks"] == [stage]
    assert record["checkpoint"] == {"step": 40, "parameters": "own"}
    written = {p.name for p in out.iterdir()}
    if stage == "depth":
        assert written == {"im.json", "im_depth.png", "im_depth_mm.png"}
        assert record["detections"] == []
        mm = cv2.imread(str(out / "im_depth_mm.png"), cv2.IMREAD_UNCHANGED)
        assert mm.dtype == np.uint16 and mm.shape == (64, 64) and mm.max() > 0
        video = [*argv[:2], "--video", str(tmp_path / "im.png"), *argv[4:]]
        with pytest.raises(SystemExit):
            predict.main(video)
        assert "a run of the depth network alone" in capsys.readouterr().err
    else:
        assert written == {"im.json", "im_overlay.png"}
        assert record["detections"]  # threshold 0: every query
        for det in record["detections"]:
            assert det["t"] == det["t2"] and det["t1"] is None and not det["t1_valid"]


def test_the_quarter_resolution_depth_map_registers_to_the_image():
    """PlaneDepth's invalid cells [9:, 12:] of its 12x16 map cover image rows ≥ 36 and columns
    ≥ 48 of an image of the input's size: the map is placed through its own (quarter) K, not
    stretched over the input's."""
    image = np.zeros((48, 64, 3), np.uint8)
    K = np.array([[80.0, 0, 31.5], [0, 80.0, 23.5], [0, 0, 1]])
    _, depth = _stand_in_predictor()(image, K)
    assert depth.shape == (48, 64)
    np.testing.assert_allclose(depth[:34], 0.9, rtol=1e-6)  # rows well above the corner
    np.testing.assert_allclose(depth[:, :46], 0.9, rtol=1e-6)  # columns left of it
    np.testing.assert_array_equal(depth[38:, 50:], 0.0)  # inside it


def test_an_unreadable_image_of_a_folder_is_named_and_the_others_predicted(
    tmp_path, monkeypatch, capsys
):
    """One damaged file stopped a folder run part-way, the images after it unpredicted."""
    (tmp_path / "cam.json").write_text('{"fx": 80, "fy": 80, "cx": 31.5, "cy": 23.5}')
    (tmp_path / "in").mkdir()
    (tmp_path / "in" / "a.png").write_bytes(b"\x89PNG\r\n\x1a\n cut short")
    images = {"b.png": np.full((48, 64, 3), 90, np.uint8)}
    code, out = _cli(tmp_path, monkeypatch, images, tmp_path / "cam.json", "out")
    assert code == 1
    err = capsys.readouterr().err
    assert "a.png: cannot decode the image" in err and "; skipped" in err, err
    assert "1 of 2 images were skipped and have no outputs: a.png" in err
    assert (out / "b.json").is_file() and not (out / "a.json").exists()


def test_a_photo_stored_turned_is_predicted_as_stored_with_a_warning(
    tmp_path, monkeypatch, capsys, exif_jpeg
):
    """A phone's portrait JPEG (EXIF orientation 6) was predicted in its stored orientation
    without a word, the overlay turned from what the user sees."""
    (tmp_path / "cam.json").write_text('{"fx": 80, "fy": 80, "cx": 31.5, "cy": 23.5}')
    (tmp_path / "in").mkdir()
    exif_jpeg(tmp_path / "in" / "portrait.jpg", np.full((48, 64, 3), 90, np.uint8), 6)
    images = {"b.png": np.full((48, 64, 3), 90, np.uint8)}
    code, out = _cli(tmp_path, monkeypatch, images, tmp_path / "cam.json", "out")
    assert code == 0 and (out / "portrait.json").is_file() and (out / "b.json").is_file()
    warned = [line.split(" W transpose_jax.predict: ")[-1]
              for line in capsys.readouterr().err.splitlines() if "EXIF" in line]  # fmt: skip
    assert warned == [
        "portrait.jpg: EXIF orientation 6 (a viewer shows it turned 90° clockwise); predicted as "
        "stored, unturned, so --intrinsics must be the camera's for the stored pixels and the "
        "outputs show them unturned"
    ]


def test_the_pages_of_a_tiff_after_its_first_are_named(tmp_path, monkeypatch, capsys):
    """A multi-page TIFF had its first page predicted and the others dropped without a word."""
    import cv2

    (tmp_path / "cam.json").write_text('{"fx": 80, "fy": 80, "cx": 31.5, "cy": 23.5}')
    (tmp_path / "in").mkdir()
    pages = [np.full((48, 64, 3), 40 * i, np.uint8) for i in range(3)]
    assert cv2.imwritemulti(str(tmp_path / "in" / "stack.tif"), pages)
    code, out = _cli(tmp_path, monkeypatch, {"one.tif": pages[0]}, tmp_path / "cam.json", "out")
    assert code == 0 and (out / "stack.json").is_file() and (out / "one.json").is_file()
    warned = [line.split(" W transpose_jax.predict: ")[-1]
              for line in capsys.readouterr().err.splitlines() if "TIFF" in line]  # fmt: skip
    assert warned == ["stack.tif: a TIFF of 3 pages; its first is predicted, the others not "
                      "(give them as images of their own)"]  # fmt: skip


def _training_camera(p, K_train):
    p.camera = dict(K=np.asarray(K_train, np.float64), image_size=p.image_size, window=p.image_size,
                    fx=(K_train[0, 0],) * 2, fy=(K_train[1, 1],) * 2,
                    cx=(K_train[0, 2],) * 2, cy=(K_train[1, 2],) * 2)  # fmt: skip


def test_another_focal_length_is_warned_and_the_virtual_camera_predicts_through_it(caplog):
    """An image of a camera of another focal length than the run's training images came out
    with every depth off by the ratio, silently. It is warned about, once per ratio, naming
    the factor; with the virtual camera the networks see the image through the training camera:
    no warning, boxes mapped back through the warp, depth only where that camera sees."""
    from transpose_jax.data import resize

    p = _stand_in_predictor()
    K_train = K.astype(np.float64)
    _training_camera(p, K_train)
    rgb = np.full((48, 64, 3), 90, np.uint8)
    with caplog.at_level(logging.WARNING, logger="transpose_jax.predict"):
        same, _ = p(rgb, K_train)
    assert not caplog.records
    K_wide = np.array([[60.0, 0, 31.5], [0, 60.0, 23.5], [0, 0, 1]])
    with caplog.at_level(logging.WARNING, logger="transpose_jax.predict"):
        p(rgb, K_wide, "a.png, camera wide.json")
        p(rgb, K_wide, "b.png, camera wide.json")
    assert len(caplog.records) == 1
    first = "a.png, camera wide.json (and any other image of this camera): the camera's focal"
    assert caplog.records[0].getMessage().startswith(first)  # the first image, its camera file
    assert re.search(r"focal length at the network's 64x48 input is 60.0 px, 0.60 times the "
                     r"100.0 px .*camera.json.* about 1.67 times the true ones; predict with "
                     r"--virtual-camera", caplog.records[0].getMessage())  # fmt: skip
    caplog.clear()
    K_tall = np.array([[100.0 * 1.1, 0, 31.5], [0, 100.0 / 1.1, 23.5], [0, 0, 1]])
    with caplog.at_level(logging.WARNING, logger="transpose_jax.predict"):
        p(rgb, K_tall)  # the focal length as trained, the pixels 1.21 times wider
        p(rgb, K_tall)
    assert len(caplog.records) == 1 and caplog.records[0].getMessage().startswith(
        "the camera's pixel aspect fx/fy at the network input is 1.210, 1.21 times the images the "
        "run trained on"
    )

    p.virtual_camera = True
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="transpose_jax.predict"):
        dets, depth = p(rgb, K_wide)
    assert not caplog.records
    assert p.seen_fraction == pytest.approx(0.6 * 0.6, abs=0.03)
    scale = np.array([0.6, 0.6, 0.6, 0.6])  # input pixels to image pixels about the centres
    centre_in, centre_im = np.tile(K_train[:2, 2], 2), np.tile(K_wide[:2, 2], 2)
    for det, ref in zip(dets, same, strict=True):
        expected = (np.asarray(ref["box"]) - centre_in) * scale + centre_im
        np.testing.assert_allclose(det["box"], expected, atol=1e-4)
    assert depth[24, 32] == pytest.approx(0.9) and depth[0, 0] == 0.0  # a corner: unseen
    assert "% of the image seen" in predict._virtual_note(p)
    # an image twice the size of the training camera's: the virtual camera sees what the
    # resize sees, pixel for pixel (a scene of spots, so a misplaced warp shows)
    ys, xs = np.mgrid[:96, :128]
    scene = (120 + 100 * np.sin(xs / 5.0) * np.cos(ys / 7.0)).astype(np.uint8)
    big = np.stack([scene, scene[::-1], scene[:, ::-1]], -1)
    K_big = resize.scale_intrinsics(K_train, 2.0, 2.0)
    virtual = p.prepare(big, K_big)
    p.virtual_camera = False
    resized = p.prepare(big, K_big)
    assert "left_out" not in virtual and virtual["mask"].all()
    np.testing.assert_allclose(virtual["K"], resized["K"], atol=1e-5)
    np.testing.assert_allclose(virtual["image"], resized["image"], atol=0.02)
    assert np.abs(virtual["image"] - np.roll(resized["image"], 1, axis=1)).max() > 0.5
    assert (
        predict.build_parser()
        .parse_args(
            [
                "--workdir",
                "r",
                "--input",
                "a.png",
                "--intrinsics",
                "k.json",
                "--out",
                "o",
                "--virtual-camera",
            ]
        )
        .virtual_camera
    )


def test_the_virtual_camera_needs_the_runs_camera_file(tmp_path):
    config = load_config(pathlib.Path(__file__).parents[1] / "configs" / "tiny.py")
    models = dict(names=[f"c{i}" for i in range(config.model.num_classes)],
                  diameter=[0.1] * config.model.num_classes,
                  symmetric=[False] * config.model.num_classes,
                  points=np.zeros((config.model.num_classes, 4, 3)))  # fmt: skip
    run_files.save_model_info(tmp_path, models)
    with pytest.raises(ValueError, match=r"virtual camera \(--virtual-camera\): .*camera.json not "
                                         r"found .*--config.train.steps=<its step>"):  # fmt: skip
        predict.Predictor(config, tmp_path, virtual_camera=True)
    run_files.save_camera_info(tmp_path, K[None], (24, 32))
    with pytest.raises(ValueError, match=r"camera.json is of a \[24, 32\] input, "
                                         r"config.data.image_size is \[64, 64\]"):  # fmt: skip
        predict.Predictor(config, tmp_path, virtual_camera=True)
    skewed = K.astype(np.float64).copy()
    skewed[0, 1] = 0.5
    run_files.save_camera_info(tmp_path, skewed[None], (64, 64))
    with pytest.raises(ValueError, match=r"camera.json holds a skewed camera \(K\[0\]\[1\] = "
                                         r"0.5\); a virtual camera needs zero skew"):  # fmt: skip
        predict.Predictor(config, tmp_path, virtual_camera=True)


def _huge_png() -> bytes:
    """A 60-byte PNG whose header declares 50,000 x 50,000 pixels: cv2.imdecode raises."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        crc = zlib.crc32(kind + data) & 0xFFFFFFFF
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", crc)

    header = struct.pack(">IIBBBBB", 50_000, 50_000, 8, 2, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header)
            + chunk(b"IDAT", zlib.compress(b"\0" * 100)) + chunk(b"IEND", b""))  # fmt: skip


def test_images_opencv_refuses_or_that_are_no_files_are_skipped_by_name(
    tmp_path, monkeypatch, capsys, caplog
):
    """A PNG past OpenCV's pixel limit raised cv2.error out of the run (a traceback, the later
    images lost); a broken link, a pipe, a folder or a hidden file named as an image vanished
    from the run without a word. Now the unreadable are named and skipped (exit 1), the folders
    and hidden entries counted in the log."""
    import os

    (tmp_path / "cam.json").write_text('{"fx": 80, "fy": 80, "cx": 31.5, "cy": 23.5}')
    (tmp_path / "in").mkdir()
    (tmp_path / "in" / "b.png").write_bytes(_huge_png())
    (tmp_path / "in" / "c.png").symlink_to(tmp_path / "gone.png")
    os.mkfifo(tmp_path / "in" / "d.png")
    (tmp_path / "in" / "e.png").mkdir()
    (tmp_path / "in" / ".f.png").write_bytes(b"")
    images = {
        "a.png": np.full((48, 64, 3), 90, np.uint8),
        "g.png": np.full((48, 64, 3), 9, np.uint8),
    }
    with caplog.at_level(logging.INFO):
        code, out = _cli(tmp_path, monkeypatch, images, tmp_path / "cam.json", "out")
    assert code == 1
    err = capsys.readouterr().err + caplog.text
    assert "b.png: cannot decode the image (OpenCV: " in err
    assert "OPENCV_IO_MAX_IMAGE_PIXELS raises that limit; skipped" in err
    assert "c.png: a broken link, no image file behind it; skipped" in err
    assert "d.png: not a regular file (a folder, a pipe?), no image; skipped" in err
    assert "1 hidden entries and 1 folders skipped" in err
    assert "3 of 5 images were skipped and have no outputs: b.png, c.png, d.png" in err
    assert sorted(p.name for p in out.glob("*.json")) == ["a.json", "g.json"]


def test_a_camera_file_that_does_not_read_stops_the_run_before_it_writes(
    tmp_path, monkeypatch, capsys
):
    """A per-image camera file without cy was found when the loop reached its image, after the
    images before it were written (and a rerun then refused their outputs); the --out folder was
    created for a command refused at once."""
    calib = tmp_path / "calib"
    calib.mkdir()
    (calib / "a.json").write_text('{"fx": 80, "fy": 80, "cx": 31.5, "cy": 23.5}')
    (calib / "b.json").write_text('{"fx": 80, "fy": 80, "cx": 31.5}')
    images = {
        "a.png": np.full((48, 64, 3), 90, np.uint8),
        "b.png": np.full((48, 64, 3), 9, np.uint8),
    }
    code, _ = _cli(tmp_path, monkeypatch, images, calib, "deep/out")
    assert code == 2
    assert "b.json" in capsys.readouterr().err
    assert not (tmp_path / "deep").exists()


def test_overwrite_removes_an_images_earlier_outputs(tmp_path, monkeypatch, capsys):
    """--overwrite after an image had become unreadable left the earlier run's outputs of it
    beside the new run's, as if predicted."""
    (tmp_path / "cam.json").write_text('{"fx": 80, "fy": 80, "cx": 31.5, "cy": 23.5}')
    images = {
        "a.png": np.full((48, 64, 3), 90, np.uint8),
        "b.png": np.full((48, 64, 3), 9, np.uint8),
    }
    code, out = _cli(tmp_path, monkeypatch, images, tmp_path / "cam.json", "out")
    assert code == 0 and len(list(out.iterdir())) == 8
    (tmp_path / "in" / "b.png").write_bytes(b"\x89PNG\r\n\x1a\n cut short")
    code, out = _cli(tmp_path, monkeypatch, {}, tmp_path / "cam.json", "out", "--overwrite")
    assert code == 1
    assert sorted(p.name for p in out.iterdir()) == [
        "a.json", "a_depth.png", "a_depth_mm.png", "a_overlay.png"
    ]  # fmt: skip


def test_ctrl_c_stops_after_whole_outputs(tmp_path, monkeypatch, capsys):
    """Ctrl-C was a KeyboardInterrupt traceback, possibly over a half-written picture; now the
    run stops naming what it wrote (exit 130), every file it leaves whole."""
    (tmp_path / "cam.json").write_text('{"fx": 80, "fy": 80, "cx": 31.5, "cy": 23.5}')
    stand_in = _stand_in_predictor()
    calls = []

    def interrupted(image, K, source=""):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return PREDICTOR.__call__(stand_in, image, K, source)

    class Interrupted:
        def __getattr__(self, name):
            return getattr(stand_in, name)

        __call__ = staticmethod(interrupted)

    monkeypatch.setattr(predict, "Predictor", lambda *a, **k: Interrupted())
    (tmp_path / "in").mkdir()
    for name in ("a.png", "b.png", "c.png"):
        cv2.imwrite(str(tmp_path / "in" / name), np.full((48, 64, 3), 90, np.uint8))
    argv = ["--config", str(pathlib.Path(__file__).parents[1] / "configs" / "tiny.py"),
            "--workdir", str(tmp_path / "run"), "--input", str(tmp_path / "in"),
            "--intrinsics", str(tmp_path / "cam.json"), "--out", str(tmp_path / "out"),
            "--score-threshold", "0"]  # fmt: skip
    assert predict.main(argv) == 130
    err = capsys.readouterr().err
    assert "interrupted: 1 of 3 images predicted, their outputs written whole" in err
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == [
        "a.json", "a_depth.png", "a_depth_mm.png", "a_overlay.png"
    ]  # fmt: skip


def test_a_video_without_frames_is_an_error_and_leaves_no_file(tmp_path, monkeypatch):
    """A source that opens but delivers no frame (a busy camera) printed '0 frames' and exit 0
    with no overlay.mp4 written."""
    import argparse
    import json

    class NoFrames:
        def __init__(self, source):
            pass

        def isOpened(self):
            return True

        def read(self):
            return False, None

        def get(self, prop):
            return 0.0

        def release(self):
            pass

    monkeypatch.setattr(predict.cv2, "VideoCapture", NoFrames)
    (tmp_path / "cam.json").write_text(json.dumps(dict(fx=80.0, fy=80.0, cx=31.5, cy=23.5)))
    args = argparse.Namespace(video="0", intrinsics=str(tmp_path / "cam.json"), max_frames=0)
    with pytest.raises(ValueError, match="--video 0: no frame could be read"):
        predict._run_video(args, _stand_in_predictor(), tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cam.json"]


def test_a_camera_folder_spelled_another_way_than_the_input_folder(tmp_path, monkeypatch):
    """A YCB-Video folder given as --input 0049 and --intrinsics /abs/.../0049 counted the image
    itself as a second camera file of it ('2 camera files for 000001-color.png')."""
    (tmp_path / "0049").mkdir()
    image = tmp_path / "0049" / "000001-color.png"
    cv2.imwrite(str(image), np.zeros((4, 4, 3), np.uint8))
    (tmp_path / "0049" / "000001-meta.mat").write_bytes(b"")
    monkeypatch.chdir(tmp_path)
    found = predict.intrinsics_file(
        (tmp_path / "0049").absolute(), pathlib.Path("0049") / image.name
    )
    assert found.name == "000001-meta.mat"
