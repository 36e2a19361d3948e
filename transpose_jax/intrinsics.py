"""Camera intrinsics files: the ``[3, 3]`` matrix K of ``bin/predict --intrinsics FILE``.

JSON or YAML: a top-level ``K`` / ``cam_K``, ``fx, fy, cx, cy``, a ROS ``camera_info`` YAML (the
calibration file, or a ``sensor_msgs/CameraInfo`` message as ``rostopic echo`` / ``ros2 topic echo``
print it: ``K``, ``D`` in ROS 1, ``k``, ``d`` in ROS 2, ending in ``---``), an
OpenCV ``cv::FileStorage`` YAML (``%YAML:1.0`` or ``!!opencv-matrix``: ``camera_matrix``,
``distortion_coefficients``, ``image_width`` / ``image_height``, as OpenCV's calibration sample
writes them; read with ``cv2.FileStorage``), a BOP ``scene_camera.json`` / ``camera.json``, a
YCB-Video ``-meta.mat`` (``intrinsic_matrix``) or a KITTI calibration text (``P2:`` of the object
benchmark's ``calib/*.txt``, ``P_rect_02:`` of the raw ``calib_cam_to_cam.txt``: the rectified
left colour camera of ``image_2`` / ``image_02``, whose 3×3 left block is its K). The
pipeline is a pinhole camera (the back-projection of eq. 11–12 uses K alone), so non-zero lens
distortion beside K is refused, and a matrix declared for another image size does not pass.
"""

from __future__ import annotations

import json
import logging
import pathlib
from collections.abc import Mapping
from typing import Any

import cv2
import numpy as np

from transpose_jax.data import io
from transpose_jax.data.io import DatasetError

log = logging.getLogger(__name__)

#: The formats :func:`load_intrinsics` reads, for its messages.
FORMATS = ("JSON or YAML with K, cam_K, camera_matrix or fx/fy/cx/cy; a ROS camera_info YAML or "
           "echoed CameraInfo; an OpenCV FileStorage YAML; a BOP scene_camera.json; a YCB-Video "
           "-meta.mat; a KITTI calib .txt (P2:)")  # fmt: skip
#: KITTI calibration rows of the rectified left colour camera (object benchmark, raw data).
KITTI_ROWS = ("P2", "P_rect_02")


class IntrinsicsError(DatasetError):
    """An intrinsics file that cannot be read; the message names the file and the field."""


#: Fields of an intrinsics file that hold lens distortion: OpenCV / ROS arrays and single terms.
DISTORTION_FIELDS = ("distortion_coefficients", "dist_coeffs", "dist_coeff", "distortion", "dist",
                     "D", "d", "k1", "k2", "k3", "k4", "p1", "p2")  # fmt: skip

#: Fields that hold the camera matrix, first match wins: ``k`` is a ROS 2 ``CameraInfo`` message's.
MATRIX_FIELDS = ("K", "cam_K", "intrinsic_matrix", "camera_matrix", "k")


def _holds_bool(value: Any) -> bool:
    """Whether ``value`` (a number, or nested lists of them) holds a JSON / YAML boolean, which
    numpy would read as 1 or 0."""
    if isinstance(value, bool | np.bool_):
        return True
    return isinstance(value, list | tuple) and any(_holds_bool(v) for v in value)


def _matrix(value: Any, path: pathlib.Path, field: str) -> np.ndarray:
    """``value`` as a ``[3, 3]`` camera matrix (9 numbers row-major, or 3x3), in pixels.

    Raises:
      IntrinsicsError: non-numeric, not 9 values, or no camera matrix
        (:func:`transpose_jax.data.io.check_camera_matrix`: finite, bottom row [0, 0, 1] (else
        a hint that it is transposed), fx, fy > 0).
    """
    if _holds_bool(value):
        raise IntrinsicsError(
            f"{path}: field {field!r} holds true / false where numbers belong: {value!r}"
        )
    try:
        K = np.asarray(value, np.float64)
    except (TypeError, ValueError):
        raise IntrinsicsError(f"{path}: field {field!r} is not numeric") from None
    if K.size != 9:
        raise IntrinsicsError(f"{path}: field {field!r} has {K.size} values, expected 9 (3x3)")
    try:
        return io.check_camera_matrix(K.reshape(3, 3), file=path, field=field)
    except DatasetError as e:
        raise IntrinsicsError(str(e)) from None


def _check_distortion(d: Mapping[str, Any], path: pathlib.Path, where: str) -> None:
    """Refuse non-zero lens distortion beside the camera matrix: the pipeline projects with K
    alone (a pinhole camera), so the poses of a distorted image would be wrong.

    Raises:
      IntrinsicsError: naming the file and the field, saying to undistort the images first.
    """
    for key in DISTORTION_FIELDS:
        if key not in d:
            continue
        value = d[key]
        if isinstance(value, Mapping):  # ROS / OpenCV YAML: {rows, cols, data}
            value = value.get("data", [])
        if value is None:
            continue
        try:
            coeffs = np.asarray(value, np.float64).reshape(-1)
        except (TypeError, ValueError):
            raise IntrinsicsError(
                f"{path}: field {where}{key} (lens distortion) is not numeric: {value!r}"
            ) from None
        if not np.all(np.isfinite(coeffs)) or np.any(np.abs(coeffs) > 1e-12):
            raise IntrinsicsError(
                f"{path}: field {where}{key} holds non-zero lens distortion coefficients "
                f"{coeffs.tolist()}: bin/predict projects with K alone (a pinhole camera), so "
                "the poses of distorted images would be wrong. Undistort the images first "
                "and give the undistorted images' K with the distortion field removed or zero: "
                "after cv2.undistort with this K and these coefficients (no new camera matrix) "
                "that is this K; for a rectified ROS image_rect stream it is NOT K (which "
                "belongs to the raw images) but the left 3x3 of the projection matrix "
                "(projection_matrix / P)"
            )


def _from_mapping(d: Any, path: pathlib.Path, where: str = "") -> np.ndarray | None:
    if not isinstance(d, Mapping):
        return None
    K, field = None, ""
    for key in MATRIX_FIELDS:
        if key in d:
            value = d[key]
            if isinstance(value, Mapping):  # ROS camera_info / OpenCV YAML: {rows, cols, data}
                if "data" not in value:
                    raise IntrinsicsError(f"{path}: field {where}{key} has no 'data'")
                value = value["data"]
            K, field = _matrix(value, path, where + key), key
            break
    terms = [k for k in FOCAL_FIELDS if k in d]
    if terms and len(terms) < len(FOCAL_FIELDS) and K is None:
        missing = [k for k in FOCAL_FIELDS if k not in d]
        raise IntrinsicsError(
            f"{path}: fields {', '.join(where + k for k in terms)} without "
            f"{', '.join(where + k for k in missing)}: give all of fx, fy, cx, cy, or K"
        )
    if len(terms) == len(FOCAL_FIELDS):
        fx, fy, cx, cy = (d[k] for k in FOCAL_FIELDS)
        K_terms = _matrix([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], path, where + "fx")
        if K is None:
            K = K_terms
        elif not np.allclose(K_terms[[0, 1, 0, 1], [0, 1, 2, 2]], K[[0, 1, 0, 1], [0, 1, 2, 2]],
                             rtol=1e-6, atol=1e-6):  # fmt: skip
            raise IntrinsicsError(
                f"{path}: fields {where}fx, fy, cx, cy ({fx}, {fy}, {cx}, {cy}) disagree with "
                f"field {where}{field} {np.round(K, 6).tolist()}: keep the one of this camera"
            )
    if K is not None:
        _check_distortion(d, path, where)
    return K


#: The single-term fields of a camera matrix.
FOCAL_FIELDS = ("fx", "fy", "cx", "cy")

#: Fields that give the image size a camera matrix belongs to: (width, height) names.
SIZE_FIELDS = (("width", "height"), ("image_width", "image_height"))


def _check_size(
    K: np.ndarray,
    d: Any,
    path: pathlib.Path,
    image_hw: tuple[int, int] | None,
    where: str = "",
    strict: bool = False,
) -> np.ndarray:
    """``K`` if it fits an image of ``image_hw`` (H, W): the size the file declares beside it
    (BOP ``camera.json``'s ``width, height``, ROS / OpenCV ``image_width, image_height``; integers)
    must be the image's. A principal point outside the image (``[−½, W − ½] x [−½, H − ½]``,
    pixel centres at integers) only logs a warning (a crop's K may have one); with ``strict``
    (the generator, which renders with the camera) a file declaring no size whose principal
    point lies more than a tenth of the image from its centre is refused.

    Raises:
      IntrinsicsError: a declared size that is not an integer, or not the image's; under
        ``strict`` an undeclared one, the principal point off centre.
    """
    if image_hw is None:
        return K
    h, w = (int(x) for x in image_hw)
    for pair in SIZE_FIELDS:
        given = [f for f in pair if isinstance(d, Mapping) and f in d]
        if len(given) == 1:
            other = next(f for f in pair if f not in given)
            raise IntrinsicsError(
                f"{path}: field {where}{given[0]} without {where}{other}: give both (the image "
                "size the camera matrix is for) or neither"
            )
    declared = any(isinstance(d, Mapping) and fw in d and fh in d for fw, fh in SIZE_FIELDS)
    off = abs(K[0, 2] - (w - 1) / 2) > w / 10 or abs(K[1, 2] - (h - 1) / 2) > h / 10
    if strict and not declared and off:
        raise IntrinsicsError(
            f"{path}: the principal point ({K[0, 2]:g}, {K[1, 2]:g}) lies more than a tenth of "
            f"the {w}x{h} image from its centre and the file declares no image size: a camera "
            "matrix of another resolution? Give the intrinsics of this resolution, or add its "
            f"{SIZE_FIELDS[0][0]} and {SIZE_FIELDS[0][1]} ({w}, {h}) to the file"
        )
    for fw, fh in SIZE_FIELDS:
        if not (isinstance(d, Mapping) and fw in d and fh in d):
            continue
        try:
            size = [io.as_int(d[f], file=path, field=where + f) for f in (fw, fh)]
        except DatasetError as e:
            raise IntrinsicsError(str(e)) from None
        if size != [w, h]:
            swapped = (
                " (the two sizes swapped: bin/make-dataset's --image-size is H W, height first)"
                if size == [h, w]
                else ""
            )
            raise IntrinsicsError(
                f"{path}: the camera matrix is for {size[0]}x{size[1]} images (fields "
                f"{where}{fw}, {where}{fh}), the image is {w}x{h}; give the intrinsics of this "
                f"resolution{swapped}"
            )
    if not (-0.5 <= K[0, 2] <= w - 0.5 and -0.5 <= K[1, 2] <= h - 0.5):
        log.warning("%s: the principal point (%g, %g) lies outside the %dx%d image: a camera "
                    "matrix for another resolution? (a crop of the image may be one)",
                    path, K[0, 2], K[1, 2], w, h)  # fmt: skip
    elif abs(K[0, 2] - (w - 1) / 2) > w / 5 + 0.5 or abs(K[1, 2] - (h - 1) / 2) > h / 5 + 0.5:
        # a K for half the resolution puts it a quarter of the image off centre (the half pixel:
        # centres at (W - 1) / 2 or W / 2, and images a few pixels across)
        log.warning("%s: the principal point (%g, %g) lies far from the centre of the %dx%d "
                    "image (more than a fifth of its size): a camera matrix for another "
                    "resolution? (a crop of the image may have one)",
                    path, K[0, 2], K[1, 2], w, h)  # fmt: skip
    return K


def _read_opencv(path: pathlib.Path) -> Any:
    """An OpenCV ``cv::FileStorage`` file as plain values: maps as dicts (an ``!!opencv-matrix``
    as ``{rows, cols, dt, data}``, the ROS layout), sequences as lists, numbers, strings."""

    def value(node: cv2.FileNode) -> Any:
        if node.isMap():
            return {k: value(node.getNode(k)) for k in node.keys()}
        if node.isSeq():
            return [value(node.at(i)) for i in range(node.size())]
        if node.isInt():
            return int(node.real())
        if node.isReal():
            return node.real()
        return node.string() if node.isString() else None

    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    if not storage.isOpened():
        raise ValueError("cv2.FileStorage cannot open it (its top level must be a map)")
    try:
        return value(storage.root())
    finally:
        storage.release()


def _read_yaml(text: str, path: pathlib.Path) -> Any:
    """A YAML file's one document. A topic echo ends each message with ``---``, so a file may hold
    several documents: the empty ones are dropped, and several messages must be equal (a
    camera's intrinsics do not change while it streams).

    Raises:
      IntrinsicsError: messages that differ, naming how many the file holds.
    """
    import yaml

    class UniqueKeys(yaml.SafeLoader):
        """PyYAML's safe loader, refusing a mapping that writes a key twice (it keeps the last)."""

        def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict:
            seen = set()
            for key_node, _ in node.value:
                key = self.construct_object(key_node, deep=deep)
                if key in seen:
                    raise IntrinsicsError(
                        f"{path}: key {key!r} appears twice in one mapping (line "
                        f"{key_node.start_mark.line + 1}); YAML keeps only the last, silently: "
                        "keep the one of this camera"
                    )
                seen.add(key)
            return super().construct_mapping(node, deep)

    docs = [doc for doc in yaml.load_all(text, Loader=UniqueKeys) if doc is not None]
    if not docs:
        return None

    def body(doc: Any) -> Any:  # a message's header holds its time stamp
        return {k: v for k, v in doc.items() if k != "header"} if isinstance(doc, Mapping) else doc

    first = docs[0]
    if any(body(doc) != body(first) for doc in docs[1:]):
        raise IntrinsicsError(
            f"{path}: holds {len(docs)} YAML documents (messages separated by ---) that differ "
            "beyond their header; keep the one of the camera and resolution the images come "
            "from (rostopic echo -n 1 / ros2 topic echo --once)"
        )
    return first


def _read_mat(path: pathlib.Path) -> np.ndarray:
    """K of a MATLAB file's ``intrinsic_matrix`` (a YCB-Video ``-meta.mat``) or other
    :data:`MATRIX_FIELDS` entry."""
    import scipy.io

    try:
        data = scipy.io.loadmat(path, variable_names=MATRIX_FIELDS)
    except Exception as e:  # scipy raises ValueError / MatReadError for what it cannot read
        raise IntrinsicsError(f"{path}: cannot read as a MATLAB file ({e})") from None
    for key in MATRIX_FIELDS:
        if key in data:
            return _matrix(data[key], path, key)
    raise IntrinsicsError(f"{path}: no {' / '.join(MATRIX_FIELDS)} variable in the MATLAB file")


def _kitti_matrix(text: str, path: pathlib.Path) -> np.ndarray | None:
    """K of a KITTI calibration text (the left 3×3 of its ``P2`` / ``P_rect_02`` projection
    matrix, 12 numbers row-major), or None for another kind of file."""
    for line in text.splitlines():
        key, sep, values = line.partition(":")
        if sep and key.strip() in KITTI_ROWS:
            try:
                P = np.asarray(values.split(), np.float64)
            except ValueError:
                raise IntrinsicsError(f"{path}: row {key.strip()!r} is not numeric") from None
            if P.size != 12:
                raise IntrinsicsError(
                    f"{path}: row {key.strip()!r} has {P.size} values, expected 12 (3x4)"
                )
            return _matrix(P.reshape(3, 4)[:, :3], path, key.strip())
    return None


def _only_camera(entries: Mapping[int, Any], path: pathlib.Path) -> int:
    """The entry of a ``scene_camera.json`` to use for an image without a BOP id (a video
    frame, ``photo.png``): the first, where every entry holds the same camera (one fixed camera,
    as BOP scenes are recorded), otherwise none can be chosen."""
    first = next(iter(entries))
    if len(entries) > 1:
        fields = ("cam_K", *(f for pair in SIZE_FIELDS for f in pair))
        cameras = {
            repr([v.get(f) for f in fields]) if isinstance(v, Mapping) else repr(v)
            for v in entries.values()
        }
        if len(cameras) > 1:
            raise IntrinsicsError(
                f"{path}: a scene_camera.json of {len(entries)} entries whose cameras differ; "
                "name each image by its BOP id (file stem such as 000042.png) so that its entry "
                "is chosen, or give a file of the one camera matrix"
            )
    return first


def load_intrinsics(
    path: str | pathlib.Path,
    image_id: int | None = None,
    image_hw: tuple[int, int] | None = None,
    strict_size: bool = False,
) -> np.ndarray:
    """Read a ``[3, 3]`` camera matrix from JSON, YAML, a MATLAB ``.mat`` or a KITTI calib text.

    Accepted: a top-level ``K`` / ``cam_K`` (9 numbers, row-major, or 3x3), ``fx, fy, cx, cy``,
    a ROS ``camera_info`` YAML (``camera_matrix: {data: [...]}``, or an echoed ``CameraInfo``
    message: ``K`` / ``k``, ``D`` / ``d``, ``width``, ``height``), an OpenCV ``cv::FileStorage``
    YAML (``camera_matrix: !!opencv-matrix``), or a BOP ``scene_camera.json``
    (``{"<im_id>": {"cam_K": [...]}}``, or a SIXD ``info.yml`` of the same entries under integer
    keys: the entry of ``image_id``, or its only entry). With
    ``image_hw`` (H, W) the file's declared size (:data:`SIZE_FIELDS`) must be that image's; a
    principal point outside the image, or more than a fifth of the size from the centre, logs
    a warning. ``strict_size`` (the synthetic generator's) refuses a file that declares no size
    and puts the principal point more than a tenth of the image off centre.

    Raises:
      IntrinsicsError: naming the file and the missing or malformed field (a matrix that is no
        camera matrix, e.g. a transposed one), non-zero distortion coefficients beside it
        (:data:`DISTORTION_FIELDS`: the images must be undistorted first), or a declared size
        that is not an integer or not the image's (with ``strict_size``, an undeclared one
        whose principal point lies off centre).
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise IntrinsicsError(f"intrinsics file not found: {path}")
    if path.suffix.lower() == ".mat":
        return _check_size(_read_mat(path), {}, path, image_hw, strict=strict_size)
    try:
        text = io.decode_text(path.read_bytes(), path, "intrinsics file")
    except DatasetError:
        raise IntrinsicsError(
            f"{path}: not a text file (an image, or a binary format?); expected one of: {FORMATS}"
        ) from None
    kitti = _kitti_matrix(text, path)
    if kitti is not None:
        return _check_size(kitti, {}, path, image_hw, strict=strict_size)
    try:
        if text.startswith("%YAML:") or "!!opencv-matrix" in text:  # PyYAML reads neither
            data = _read_opencv(path)
        elif path.suffix.lower() in (".yaml", ".yml"):
            data = _read_yaml(text, path)
        else:
            data = json.loads(text, object_pairs_hook=io.unique_keys)
    except IntrinsicsError:
        raise
    except io.RepeatedKey as e:
        raise IntrinsicsError(
            f"{path}: key {str(e)!r} appears twice in one object; JSON keeps only the last, "
            "silently: keep the one of this camera"
        ) from None
    except Exception as e:  # cv2 raises SystemError with the cv2.error as its cause
        raise IntrinsicsError(
            f"{path}: cannot parse ({e.__cause__ or e}); expected one of: {FORMATS}"
        ) from None
    K = _from_mapping(data, path)
    if K is not None:
        return _check_size(K, data, path, image_hw, strict=strict_size)
    if isinstance(data, Mapping) and data and all(str(k).isdecimal() for k in data):
        if not any(isinstance(v, Mapping) and "cam_K" in v for v in data.values()):
            raise IntrinsicsError(
                f"{path}: not a camera file: its numbered entries have no 'cam_K' (expected a "
                "BOP scene_camera.json or camera.json, a ROS camera_info YAML, or a JSON with K, "
                "camera_matrix or fx/fy/cx/cy)"
            )
        try:  # JSON keys are strings ("42"), YAML's integers (a SIXD info.yml's 42:)
            entries = io.int_keys(data, file=path, what="image id")
        except DatasetError as e:
            raise IntrinsicsError(str(e)) from None
        key = int(image_id) if image_id is not None else _only_camera(entries, path)
        if key not in entries:
            raise IntrinsicsError(f"{path}: no entry for image id {key}")
        K = _from_mapping(entries[key], path, f"{key}.")
        if K is not None:
            return _check_size(K, entries[key], path, image_hw, f"{key}.", strict_size)
        raise IntrinsicsError(f"{path}: entry {key} has no field 'cam_K'")
    raise IntrinsicsError(
        f"{path}: no camera matrix found (expected a field K, cam_K, camera_matrix or fx/fy/cx/cy)"
    )
