"""Intrinsics files: every accepted format, and each refusal naming the file and the field."""

import json
import logging

import cv2
import numpy as np
import pytest

from transpose_jax import intrinsics
from transpose_jax.data.io import DatasetError

K = np.array([[100.0, 0.0, 31.5], [0.0, 100.0, 23.5], [0.0, 0.0, 1.0]], np.float32)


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
    np.testing.assert_allclose(intrinsics.load_intrinsics(path), K, rtol=1e-6)


def test_load_intrinsics_ros_yaml_and_bop_entry(tmp_path):
    path = tmp_path / "camera_info.yaml"
    path.write_text("camera_matrix:\n  rows: 3\n  cols: 3\n  data: " + str(K.reshape(-1).tolist()))
    np.testing.assert_allclose(intrinsics.load_intrinsics(path), K, rtol=1e-6)
    scene = tmp_path / "scene_camera.json"
    scene.write_text(json.dumps({"0": {"cam_K": [1, 0, 0, 0, 1, 0, 0, 0, 1]},
                                 "3": {"cam_K": K.reshape(-1).tolist()}}))  # fmt: skip
    np.testing.assert_allclose(intrinsics.load_intrinsics(scene, 3), K, rtol=1e-6)
    with pytest.raises(intrinsics.IntrinsicsError, match="2 entries whose cameras differ"):
        intrinsics.load_intrinsics(scene)  # an image with no BOP id, a video's frames
    with pytest.raises(intrinsics.IntrinsicsError, match="no entry for image id 5"):
        intrinsics.load_intrinsics(scene, 5)


def test_a_scene_camera_of_one_fixed_camera_serves_images_without_an_id(tmp_path):
    """A BOP scene recorded with one camera repeats its cam_K in every entry: a video or a
    photo.png takes that camera, where it used to be told to name itself by a BOP id. Entries
    that differ in their declared size are not one camera."""
    scene = tmp_path / "scene_camera.json"
    entry = {"cam_K": K.reshape(-1).tolist(), "depth_scale": 0.1}
    scene.write_text(json.dumps({"0": entry, "1": {**entry, "depth_scale": 1.0}, "7": entry}))
    np.testing.assert_allclose(intrinsics.load_intrinsics(scene), K, rtol=1e-6)
    np.testing.assert_allclose(intrinsics.load_intrinsics(scene, image_hw=(48, 64)), K, rtol=1e-6)
    scene.write_text(json.dumps({"0": entry, "1": {**entry, "width": 320, "height": 240}}))
    with pytest.raises(intrinsics.IntrinsicsError, match="2 entries whose cameras differ"):
        intrinsics.load_intrinsics(scene)


@pytest.mark.parametrize(
    "content, match",
    [
        ({"K": [1, 2, 3]}, "field 'K' has 3 values"),
        ({"cam_K": "abc"}, "field 'cam_K' is not numeric"),
        ({"K": [[0, 0, 0], [0, 1, 0], [0, 0, 1]]}, "not a valid camera matrix"),
        ({"focal": 3}, "no camera matrix found"),
        # fx = 1e-300 read as 0 in float32 and divided by zero in bin/predict's focal check
        (
            {"fx": 1e-300, "fy": 1e-300, "cx": 30.8, "cy": 31.7},
            r"fx = 1e-300, fy = 1e-300 and every entry must lie within 0\.001 to 1e\+08 pixels",
        ),
        ({"K": [[1e300, 0, 30], [0, 1e300, 30], [0, 0, 1]]}, r"must lie within 0\.001 to 1e\+08"),
        (
            {"fx": True, "fy": True, "cx": 30.8, "cy": 31.7},
            r"field 'fx' holds true / false where numbers belong",
        ),
        ({"fx": 100.0, "cx": 30.8, "cy": 31.7}, r"fields fx, cx, cy without fy: give all"),
        (
            {"K": K.tolist(), "fx": 300.0, "fy": 300.0, "cx": 30, "cy": 30},
            r"fields fx, fy, cx, cy \(300\.0, 300\.0, 30, 30\) disagree with field K",
        ),
        # a dataset's classes.json passed by mistake: numbered, but no camera entries
        ({"1": "apple", "2": "avocado"}, "not a camera file: its numbered entries have no 'cam_K'"),
    ],
)
def test_load_intrinsics_errors_name_the_field(tmp_path, content, match):
    path = tmp_path / "cam.json"
    path.write_text(json.dumps(content))
    with pytest.raises(intrinsics.IntrinsicsError, match=match) as e:
        intrinsics.load_intrinsics(path)
    assert str(path) in str(e.value)


def test_fields_written_twice_or_alone_are_refused(tmp_path):
    """A key repeated in a JSON object or a YAML mapping kept its last value silently, and a
    width without its height skipped the size check: each is refused, naming the field."""
    path = tmp_path / "cam.json"
    path.write_text('{"fx": 106.68, "fx": 300.0, "fy": 106.75, "cx": 30.85, "cy": 31.74}')
    with pytest.raises(intrinsics.IntrinsicsError, match=r"cam\.json: key 'fx' appears twice"):
        intrinsics.load_intrinsics(path)
    path = tmp_path / "cam.yaml"
    path.write_text("fx: 106.68\nfy: 106.75\ncx: 30.85\ncy: 31.74\nfx: 300.0\n")
    with pytest.raises(
        intrinsics.IntrinsicsError,
        match=r"cam\.yaml: key 'fx' appears twice in one mapping \(line 5\)",
    ):
        intrinsics.load_intrinsics(path)
    path.write_text("fx: 106.68\nfy: 106.75\ncx: 30.85\ncy: 31.74\n")
    np.testing.assert_allclose(intrinsics.load_intrinsics(path)[0, 0], 106.68)
    agreeing = {"K": K.tolist(), "fx": 100.0, "fy": 100.0, "cx": 31.5, "cy": 23.5}
    np.testing.assert_allclose(intrinsics.load_intrinsics(_intrinsics(tmp_path, agreeing)), K)
    lone = _intrinsics(tmp_path, {"K": K.tolist(), "width": 128})
    with pytest.raises(
        intrinsics.IntrinsicsError, match=r"cam\.json: field width without height: give both"
    ):
        intrinsics.load_intrinsics(lone, image_hw=(64, 64))


def test_load_intrinsics_missing_and_unparsable(tmp_path):
    with pytest.raises(intrinsics.IntrinsicsError, match="not found"):
        intrinsics.load_intrinsics(tmp_path / "none.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(intrinsics.IntrinsicsError, match="cannot parse"):
        intrinsics.load_intrinsics(bad)


def test_load_intrinsics_checks_the_image_size_the_file_declares(tmp_path, caplog):
    bop = tmp_path / "camera.json"  # BOP camera.json: the matrix's image size beside it
    bop.write_text(json.dumps({"fx": 100.0, "fy": 100.0, "cx": 31.5, "cy": 23.5,
                               "width": 64, "height": 48}))  # fmt: skip
    np.testing.assert_allclose(intrinsics.load_intrinsics(bop, image_hw=(48, 64)), K, rtol=1e-6)
    with pytest.raises(intrinsics.IntrinsicsError, match=r"for 64x48 images .*the image is 128x96"):
        intrinsics.load_intrinsics(bop, image_hw=(96, 128))
    ros = tmp_path / "camera_info.yaml"
    ros.write_text("image_width: 64\nimage_height: 48\ncamera_matrix:\n  data: "
                   + str(K.reshape(-1).tolist()))  # fmt: skip
    with pytest.raises(intrinsics.IntrinsicsError, match="fields image_width, image_height"):
        intrinsics.load_intrinsics(ros, image_hw=(24, 32))
    plain = tmp_path / "K.json"  # no size given: only the principal point can tell
    plain.write_text(json.dumps({"K": K.tolist()}))
    with caplog.at_level(logging.WARNING, logger="transpose_jax.intrinsics"):
        np.testing.assert_allclose(intrinsics.load_intrinsics(plain, image_hw=(20, 30)), K)
    assert "principal point (31.5, 23.5) lies outside the 30x20 image" in caplog.text
    caplog.clear()  # K of a 64x48 image for its 40x34 half-size copy: inside, but far off centre
    with caplog.at_level(logging.WARNING, logger="transpose_jax.intrinsics"):
        intrinsics.load_intrinsics(plain, image_hw=(34, 40))
    assert "principal point (31.5, 23.5) lies far from the centre of the 40x34 image" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="transpose_jax.intrinsics"):
        intrinsics.load_intrinsics(plain, image_hw=(48, 64))  # its own size: no warning
    assert not caplog.text


# ---- bad input ----------------------------------------------------------------------------


def _intrinsics(tmp_path, content, name="cam.json"):
    path = tmp_path / name
    path.write_text(content if isinstance(content, str) else json.dumps(content))
    return path


def test_transposed_camera_matrix_is_refused(tmp_path):
    """MATLAB's IntrinsicMatrix (K transposed) used to pass: cx = cy = 0 lies "inside" the image,
    and the poses came out computed with it."""
    path = _intrinsics(tmp_path, {"K": K.T.tolist()})
    with pytest.raises(intrinsics.IntrinsicsError, match=r"field 'K' is not a valid camera matrix "
                       r"\(the last column is \[0, 0, 1\].*looks transposed") as e:  # fmt: skip
        intrinsics.load_intrinsics(path, image_hw=(48, 64))
    assert str(path) in str(e.value)
    assert isinstance(e.value, DatasetError)  # one line from every entry point (USER_ERRORS)
    skewed = K.astype(np.float64).copy()
    skewed[0, 1] = 0.5  # a skew is allowed
    path = _intrinsics(tmp_path, {"K": skewed.tolist()})
    np.testing.assert_allclose(intrinsics.load_intrinsics(path), skewed)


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
    with pytest.raises(intrinsics.IntrinsicsError, match=rf"field {field} holds non-zero lens "
                       r"distortion .*Undistort the images first") as e:  # fmt: skip
        intrinsics.load_intrinsics(path, 3)
    assert str(path) in str(e.value)
    # ROS: K is the raw images'; a rectified stream's camera is P's left 3x3 (the hint said K)
    assert "image_rect stream it is NOT K" in str(e.value) and "projection_matrix / P" in str(
        e.value
    )


def test_zero_distortion_coefficients_are_accepted(tmp_path):
    path = tmp_path / "camera_info.yaml"  # a ROS camera_info of a rectified stream
    zeros = "\ndistortion_coefficients:\n  data: [0.0, 0.0, 0.0, 0.0, 0.0]\n"
    path.write_text("camera_matrix:\n  data: " + str(K.reshape(-1).tolist()) + zeros)
    np.testing.assert_allclose(intrinsics.load_intrinsics(path), K, rtol=1e-6)


def _opencv_yaml(path, *, distortion=(0.0,) * 5, width=64, height=48):
    """A calibration file as OpenCV's calibration sample writes it, with cv2.FileStorage."""
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    storage.write("calibration_time", "Mon Jan  1 00:00:00 2024")
    storage.write("image_width", width)
    storage.write("image_height", height)
    storage.write("camera_matrix", K.astype(np.float64))
    storage.write("distortion_coefficients", np.asarray(distortion, np.float64).reshape(-1, 1))
    storage.write("avg_reprojection_error", 0.25)
    storage.release()
    return path


def test_opencv_filestorage_yaml(tmp_path):
    """cv::FileStorage YAML (!!opencv-matrix, %YAML:1.0) failed in yaml.safe_load."""
    path = _opencv_yaml(tmp_path / "calib.yml")
    assert "!!opencv-matrix" in path.read_text()
    np.testing.assert_allclose(intrinsics.load_intrinsics(path, image_hw=(48, 64)), K, rtol=1e-6)
    with pytest.raises(intrinsics.IntrinsicsError, match=r"for 64x48 images \(fields image_width, "
                       r"image_height\), the image is 128x96"):  # fmt: skip
        intrinsics.load_intrinsics(path, image_hw=(96, 128))
    path = _opencv_yaml(tmp_path / "distorted.yml", distortion=[0.1, -0.05, 0, 0, 0])
    with pytest.raises(intrinsics.IntrinsicsError, match=r"field distortion_coefficients holds "
                       r"non-zero lens distortion"):  # fmt: skip
        intrinsics.load_intrinsics(path)
    old = tmp_path / "old.yaml"  # OpenCV 3's header
    matrix = f"   rows: 3\n   cols: 3\n   dt: d\n   data: {K.ravel().tolist()}\n"
    old.write_text("%YAML:1.0\nimage_width: 64\nimage_height: 48\ncamera_matrix: !!opencv-matrix\n"
                   + matrix)  # fmt: skip
    np.testing.assert_allclose(intrinsics.load_intrinsics(old, image_hw=(48, 64)), K, rtol=1e-6)
    old.write_text("%YAML:1.0\ncamera_matrix: !!opencv-matrix\n   rows: 3\n   data: [1, 2,\n")
    with pytest.raises(intrinsics.IntrinsicsError, match=r"old\.yaml: cannot parse \(.*Parsing"):
        intrinsics.load_intrinsics(old)


@pytest.mark.parametrize("width", ["640px", None, 64.5, True])
def test_declared_image_size_must_be_an_integer(tmp_path, width):
    """int(d[field]) raised a bare ValueError / TypeError naming neither file nor field."""
    path = _intrinsics(tmp_path, {"K": K.tolist(), "width": width, "height": 48})
    with pytest.raises(intrinsics.IntrinsicsError, match=r"cam\.json: field 'width' is .*, "
                       r"expected an integer"):  # fmt: skip
        intrinsics.load_intrinsics(path, image_hw=(48, 64))
    path = _intrinsics(tmp_path, {"3": {"cam_K": K.ravel().tolist(), "width": width,
                                        "height": 48}})  # fmt: skip
    with pytest.raises(intrinsics.IntrinsicsError, match=r"field '3\.width' is"):
        intrinsics.load_intrinsics(path, 3, image_hw=(48, 64))


@pytest.mark.parametrize(
    "cx, warned", [(63.5, False), (63.6, True), (64.0, True), (-0.5, False), (-0.6, True)]
)
def test_principal_point_on_the_far_border_warns(tmp_path, caplog, cx, warned):
    """The bounds were 0 <= cx <= W: cx = W, a column past the image, was not even warned. The
    image spans [−½, W − ½] about its pixel centres, the convention of the resize and the
    generator."""
    path = _intrinsics(tmp_path, {"fx": 100.0, "fy": 100.0, "cx": cx, "cy": 23.5})
    with caplog.at_level(logging.WARNING, logger="transpose_jax.intrinsics"):
        intrinsics.load_intrinsics(path, image_hw=(48, 64))
    assert ("lies outside the 64x48 image" in caplog.text) == warned


@pytest.mark.parametrize("hw", [(1, 1), (2, 400), (400, 2)])
def test_a_centred_principal_point_of_a_tiny_image_does_not_warn(tmp_path, caplog, hw):
    """A 400x2 image's centred cy = 0.5 lay 0.5 px from h / 2, over a fifth of its 2 px."""
    h, w = hw
    path = _intrinsics(tmp_path, {"fx": 50.0, "fy": 50.0, "cx": (w - 1) / 2, "cy": (h - 1) / 2})
    with caplog.at_level(logging.WARNING, logger="transpose_jax.intrinsics"):
        intrinsics.load_intrinsics(path, image_hw=hw)
    assert not caplog.records


def test_integer_keyed_entries_of_a_yaml_file(tmp_path):
    """A SIXD info.yml (BOP's scene_camera entries under YAML integer keys) said "no entry for
    image id 1" for its entry 1: the id was looked up as the string "1"."""
    entry = "  cam_K: " + str(K.ravel().tolist()) + "\n  depth_scale: 1.0\n"
    path = _intrinsics(tmp_path, "0:\n" + entry.replace("100.0", "90.0") + "1:\n" + entry,
                       "info.yml")  # fmt: skip
    np.testing.assert_allclose(intrinsics.load_intrinsics(path, 1), K, rtol=1e-6)
    np.testing.assert_allclose(intrinsics.load_intrinsics(path, 0)[0, 0], 90.0)
    with pytest.raises(intrinsics.IntrinsicsError, match="no entry for image id 5"):
        intrinsics.load_intrinsics(path, 5)
    dup = _intrinsics(tmp_path, {"1": {"cam_K": K.ravel().tolist()}, "01": {"cam_K": [0] * 9}})
    with pytest.raises(intrinsics.IntrinsicsError, match="two keys name image id 1"):
        intrinsics.load_intrinsics(dup, 1)


def _camera_info_echo(k: str, d: str, stamp: int, distortion=(0.0, 0.0, 0.0, 0.0, 0.0)) -> str:
    """A ``sensor_msgs/CameraInfo`` message as ``rostopic echo`` (ROS 1: ``K``, ``D``) or
    ``ros2 topic echo`` (ROS 2: ``k``, ``d``) prints it, ``---`` after it."""
    return (f"header:\n  stamp:\n    sec: {stamp}\n    nanosec: 0\n  frame_id: camera\n"
            f"height: 48\nwidth: 64\ndistortion_model: plumb_bob\n{d}: {list(distortion)}\n"
            f"{k}: {K.reshape(-1).tolist()}\nr: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]\n"
            "---\n")  # fmt: skip


@pytest.mark.parametrize("k, d", [("K", "D"), ("k", "d")], ids=["ros1", "ros2"])
def test_load_intrinsics_reads_an_echoed_camera_info_message(tmp_path, k, d):
    path = tmp_path / "camera_info.yaml"
    path.write_text(_camera_info_echo(k, d, 1))
    np.testing.assert_allclose(intrinsics.load_intrinsics(path, image_hw=(48, 64)), K, rtol=1e-6)
    with pytest.raises(intrinsics.IntrinsicsError, match="for 64x48 images"):
        intrinsics.load_intrinsics(path, image_hw=(96, 128))
    # two messages of a stream differ only in their time stamps: the same K
    path.write_text(_camera_info_echo(k, d, 1) + _camera_info_echo(k, d, 2))
    np.testing.assert_allclose(intrinsics.load_intrinsics(path), K, rtol=1e-6)
    # the ROS 2 lowercase distortion field is read, so a raw stream's is refused
    path.write_text(_camera_info_echo(k, d, 1, distortion=(0.1, 0.0, 0.0, 0.0, 0.0)))
    with pytest.raises(intrinsics.IntrinsicsError, match=f"field {d} holds non-zero lens"):
        intrinsics.load_intrinsics(path)


def test_load_intrinsics_refuses_differing_echoed_messages(tmp_path):
    path = tmp_path / "camera_info.yaml"
    other = _camera_info_echo("k", "d", 2).replace("width: 64", "width: 128")
    path.write_text(_camera_info_echo("k", "d", 1) + other)
    with pytest.raises(intrinsics.IntrinsicsError, match=r"holds 2 YAML documents .* that differ"):
        intrinsics.load_intrinsics(path)


def test_ycbv_meta_and_kitti_calib_are_read(shared_data, tmp_path):
    """The two datasets keep K beside their images in their own formats: a YCB-Video -meta.mat
    (intrinsic_matrix) and a KITTI calib text (P2, the rectified left colour camera of image_2,
    whose left 3×3 block is K). Each failed on a UTF-8 decode or a JSON parse before."""
    import scipy.io

    meta = shared_data / "ycbv_carlocolizzi" / "data" / "0049" / "000001-meta.mat"
    K = intrinsics.load_intrinsics(meta, image_hw=(480, 640))
    np.testing.assert_allclose(K, scipy.io.loadmat(meta)["intrinsic_matrix"])
    calib = shared_data / "kitti_object_kuixu" / "data" / "object" / "training" / "calib"
    text = (calib / "000002.txt").read_text()
    row = next(line for line in text.splitlines() if line.startswith("P2:"))
    P2 = np.asarray(row.split()[1:], np.float64).reshape(3, 4)
    np.testing.assert_allclose(intrinsics.load_intrinsics(calib / "000002.txt"), P2[:, :3])
    raw = tmp_path / "calib_cam_to_cam.txt"  # the raw data's name for the same row
    raw.write_text(text.replace("P2:", "P_rect_02:"))
    np.testing.assert_allclose(intrinsics.load_intrinsics(raw), P2[:, :3])


def test_binary_and_malformed_files_name_the_file_and_the_formats(tmp_path):
    png = tmp_path / "000001-color.png"
    cv2.imwrite(str(png), np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(intrinsics.IntrinsicsError, match=r"color\.png: not a text file .*KITTI"):
        intrinsics.load_intrinsics(png)
    short = tmp_path / "calib.txt"
    short.write_text("P2: 1 0 2 0 1 2 0 0 1\n")
    with pytest.raises(intrinsics.IntrinsicsError, match=r"row 'P2' has 9 values, expected 12"):
        intrinsics.load_intrinsics(short)
    mat = tmp_path / "empty.mat"
    import scipy.io

    scipy.io.savemat(mat, {"factor_depth": 10000})
    with pytest.raises(intrinsics.IntrinsicsError, match=r"empty\.mat: no K / cam_K / intrinsic"):
        intrinsics.load_intrinsics(mat)
    garbage = tmp_path / "camera.json"
    garbage.write_text("{not json")
    with pytest.raises(intrinsics.IntrinsicsError, match=r"cannot parse .*expected one of: JSON"):
        intrinsics.load_intrinsics(garbage)


def test_a_landscape_camera_matrix_does_not_fit_a_portrait_image(tmp_path):
    """A declared size is width x height: K for 64x48 images is refused for a 48x64 one."""
    path = tmp_path / "camera.json"
    path.write_text(json.dumps(dict(fx=100.0, fy=100.0, cx=31.5, cy=23.5, width=64, height=48)))
    intrinsics.load_intrinsics(path, image_hw=(48, 64))
    swapped = r"\(the two sizes swapped: bin/make-dataset's --image-size is H W"
    with pytest.raises(intrinsics.IntrinsicsError,
                       match=r"for 64x48 images .*the image is 48x64; .*" + swapped):  # fmt: skip
        intrinsics.load_intrinsics(path, image_hw=(64, 48))
