"""The jitted pipeline (with stand-in networks of known output) and the bin/predict command line."""

import pathlib

import flax.linen as nn
import jax.numpy as jnp
import numpy as np
import pytest

from transpose_jax import geometry, predict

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


def test_outputs_of_inputs_sharing_a_stem_keep_apart(tmp_path):
    paths = [tmp_path / "000048" / "rgb" / "000001.png", tmp_path / "000049" / "rgb" / "000001.png",
             tmp_path / "000049" / "rgb" / "000002.png"]  # fmt: skip
    assert predict.output_names(paths) == ["000048_rgb_000001", "000049_rgb_000001",
                                           "000049_rgb_000002"]  # fmt: skip
    assert predict.output_names(paths[1:]) == ["000001", "000002"]  # stems already unique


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
