"""Decoding of dataset files with validation: images, depth and mask PNGs, JSON fields.

Every reader in ``transpose_jax.data`` goes through these functions, so a missing or corrupt file,
a depth PNG of the wrong dtype or size, or an absent JSON field raises :class:`DatasetError` with a
message that names the file and the field. Nothing here reads the network.
"""

from __future__ import annotations

import json
import pathlib
import re
from collections.abc import Mapping, Sequence
from typing import Any

import cv2
import numpy as np

PathLike = str | pathlib.Path
#: The 2D boxes an object reader can give (its ``box`` argument): the visible mask's extent, or
#: the whole object's (BOP ``bbox_obj``; YCB-Video: the projected model).
BOX_SOURCES = ("visible", "full")

# OpenCV's own thread pool would compete with the loader threads and the train step.
cv2.setNumThreads(1)


class DatasetError(ValueError):
    """A dataset file or field that cannot be used; the message names the file and the field."""


def _decode(path: PathLike, flags: int, what: str, *, lossless: bool = False) -> np.ndarray:
    """Decode an image file; ``lossless``: refuse a JPEG (whatever its name), whose compression
    moves a label's or mask's values at every edge."""
    path = pathlib.Path(path)
    if not path.is_file():
        if path.is_symlink() and not path.exists():
            raise DatasetError(f"{path}: a broken link, no {what} file behind it")
        if path.exists():
            raise DatasetError(f"{path}: not a regular file (a folder, a pipe?), no {what}")
        raise DatasetError(f"{path}: {what} file not found")
    try:
        data = np.fromfile(path, dtype=np.uint8)
    except OSError as e:  # no permission, an I/O error
        raise DatasetError(f"{path}: cannot read the {what} ({e})") from None
    if lossless and data[:3].tobytes() == b"\xff\xd8\xff":
        raise DatasetError(
            f"{path}: the {what} is a JPEG: its lossy compression changes the values at every "
            "edge; store labels and masks as PNG"
        )
    try:
        image = cv2.imdecode(data, flags) if data.size else None
    except cv2.error as e:  # a damaged header, or one past OpenCV's pixel limit
        hint = ""
        if "CV_IO_MAX_IMAGE_PIXELS" in str(e):
            hint = "; the environment variable OPENCV_IO_MAX_IMAGE_PIXELS raises that limit"
        raise DatasetError(f"{path}: cannot decode the {what} (OpenCV: {e.err}){hint}") from None
    if image is None:
        raise DatasetError(f"{path}: cannot decode the {what} (corrupt or not an image)")
    return image


def read_rgb(path: PathLike) -> np.ndarray:
    """Decode a colour image (PNG/JPEG) as ``uint8 [H, W, 3]`` RGB.

    Grey images are repeated over the three channels and an alpha channel is dropped; a 16-bit
    colour image is rejected. The pixels are those stored: a JPEG's EXIF orientation is not
    applied (:func:`exif_orientation` reads it).
    """
    image = _decode(path, cv2.IMREAD_UNCHANGED, "image")
    if image.ndim == 3 and image.shape[2] in (3, 4):  # cv2's BGR(A)
        image = image[..., [2, 1, 0, 3][: image.shape[2]]]
    return as_rgb(image, what=str(path))


#: EXIF orientation values (TIFF tag 274) but 1: how a viewer turns the stored pixels to show them.
EXIF_ORIENTATIONS = {
    2: "mirrored left-right",
    3: "turned 180°",
    4: "mirrored top-bottom",
    5: "mirrored about the main diagonal",
    6: "turned 90° clockwise",
    7: "mirrored about the other diagonal",
    8: "turned 90° counter-clockwise",
}


def exif_orientation(path: PathLike) -> int:
    """The EXIF orientation tag (1-8; 1, the stored pixels upright) of a JPEG, read from its
    APP1 ``Exif`` segment's first IFD; 1 for other files and where the tag is absent or the
    segment malformed.

    :func:`read_rgb` returns the stored pixels, unturned, which are what a camera's intrinsics
    (calibrated on the sensor) describe; a phone's portrait photo is stored turned, and a viewer
    shows it upright by this tag.
    """
    with open(path, "rb") as f:
        data = f.read(1 << 16)  # APP1 comes first, and is at most 64 KiB long
    if data[:2] != b"\xff\xd8":
        return 1
    pos = 2
    while pos + 4 <= len(data) and data[pos] == 0xFF:
        marker, length = data[pos + 1], int.from_bytes(data[pos + 2 : pos + 4], "big")
        if marker == 0xDA or length < 2:  # start of scan: no more metadata
            return 1
        body = data[pos + 4 : pos + 2 + length]
        if marker == 0xE1 and body[:6] == b"Exif\x00\x00":
            return _tiff_orientation(body[6:])
        pos += 2 + length
    return 1


def _tiff_orientation(tiff: bytes) -> int:
    order = {b"II": "little", b"MM": "big"}.get(tiff[:2])
    if order is None or len(tiff) < 8:
        return 1
    ifd = int.from_bytes(tiff[4:8], order)
    if ifd + 2 > len(tiff):
        return 1
    for i in range(int.from_bytes(tiff[ifd : ifd + 2], order)):
        entry = tiff[ifd + 2 + 12 * i : ifd + 14 + 12 * i]
        if len(entry) == 12 and int.from_bytes(entry[:2], order) == 0x0112:
            value = int.from_bytes(entry[8:10], order)  # a SHORT, left-justified in its field
            return value if value in EXIF_ORIENTATIONS else 1
    return 1


def as_rgb(image: Any, *, what: str) -> np.ndarray:
    """An RGB(A) or grey ``uint8`` array as ``uint8 [H, W, 3]`` RGB: grey (``[H, W]`` or
    ``[H, W, 1]``) repeated over the three channels, an alpha channel dropped.

    Raises:
      DatasetError: naming ``what``: another dtype (a float image in [0, 1], 16 bits), or
        another shape.
    """
    image = np.asarray(image)
    if image.dtype != np.uint8:
        hint = ""
        if image.dtype.kind == "f":
            hint = " (a float image in [0, 1]: (image * 255).round().astype(np.uint8))"
        elif image.dtype == np.uint16:
            hint = (" (16 bits a channel: (image >> 8).astype(np.uint8) keeps the top 8 bits, "
                    "cv2.normalize(image, None, 0, 255, cv2.NORM_MINMAX, cv2.CV_8U) stretches "
                    "the image's range)")  # fmt: skip
        raise DatasetError(f"{what}: image dtype is {image.dtype}, expected uint8{hint}")
    if image.ndim == 2:
        image = image[..., None]
    if image.ndim != 3 or min(image.shape[:2]) < 1:
        raise DatasetError(f"{what}: image shape {image.shape}, expected [H, W, 3] RGB")
    if image.shape[2] == 1:
        return np.repeat(image, 3, axis=-1)
    if image.shape[2] == 4:
        image = image[..., :3]
    if image.shape[2] != 3:
        raise DatasetError(f"{what}: image has {image.shape[2]} channels, expected 3")
    return np.ascontiguousarray(image)


def read_uint16_png(
    path: PathLike, *, scale: float, shape: tuple[int, int] | None, what: str = "depth"
) -> np.ndarray:
    """Decode a single-channel uint16 PNG and multiply by ``scale``.

    Used for metric depth (BOP: ``depth_scale / 1000``; YCB-Video: ``1 / factor_depth``;
    KITTI: ``1 / 256``), so the result is ``float32 [H, W]`` in metres with 0 = no measurement.

    Args:
      path: the PNG.
      scale: metres per stored unit.
      shape: expected ``(H, W)`` (the colour image's), or None to accept any size.
      what: the field named in errors.
    Raises:
      DatasetError: missing/corrupt file, dtype other than uint16, several channels, wrong size.
    """
    image = _decode(path, cv2.IMREAD_UNCHANGED, what)
    if image.dtype != np.uint16:
        raise DatasetError(f"{path}: {what} PNG dtype is {image.dtype}, expected uint16")
    if image.ndim != 2:
        raise DatasetError(f"{path}: {what} PNG has {image.shape[2]} channels, expected 1")
    check_shape(path, what, image.shape, shape)
    return image.astype(np.float32) * np.float32(scale)


def read_label_png(path: PathLike, *, shape: tuple[int, int] | None, what: str) -> np.ndarray:
    """Decode a single-channel 8- or 16-bit label or mask PNG as an integer array ``[H, W]``.

    An RGB(A) PNG is accepted when its three colour channels are equal (grey stored as colour).

    Raises:
      DatasetError: missing/corrupt file, a JPEG, dtype other than uint8/uint16, colour
        channels that differ (a colour-coded mask would read as one channel of it), wrong size.
    """
    image = _decode(path, cv2.IMREAD_UNCHANGED, what, lossless=True)
    if image.dtype not in (np.uint8, np.uint16):
        raise DatasetError(f"{path}: {what} PNG dtype is {image.dtype}, expected uint8 or uint16")
    if image.ndim == 3:
        # Some writers store masks as RGB; all three colour channels then carry the same value
        # (an alpha channel is not read).
        colour = image[..., :3]
        if image.shape[2] not in (3, 4) or not (colour == colour[..., :1]).all():
            raise DatasetError(
                f"{path}: {what} PNG has {image.shape[2]} channels whose colours differ; "
                "expected a single-channel (grey) PNG, or RGB with R = G = B"
            )
        image = image[..., 0]
    check_shape(path, what, image.shape, shape)
    return image


def check_shape(
    path: PathLike, what: str, got: Sequence[int], expected: tuple[int, int] | None
) -> None:
    """Raise if an image's ``(H, W)`` differs from the colour image's."""
    if expected is not None and tuple(got[:2]) != tuple(expected):
        raise DatasetError(
            f"{path}: {what} is {got[0]}x{got[1]} (HxW), expected {expected[0]}x{expected[1]} "
            "like the colour image"
        )


class RepeatedKey(ValueError):
    """A JSON object that writes a key twice (the key is the message)."""


def unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    """A JSON object (``json.loads``'s ``object_pairs_hook``), refusing a key written twice
    (``json``'s own keeps the last silently).

    Raises:
      RepeatedKey: the key."""
    out: dict[str, Any] = {}
    for key, value in pairs:
        if key in out:
            raise RepeatedKey(key)
        out[key] = value
    return out


#: Byte-order marks of the UTF-16 text Windows editors save ("Unicode" in Notepad).
_UTF16_BOMS = (b"\xff\xfe", b"\xfe\xff")


def decode_text(data: bytes, path: PathLike, what: str) -> str:
    """A text file's bytes as text: UTF-8 with or without a byte-order mark (which would
    otherwise start the first name), or UTF-16 with one.

    Raises:
      DatasetError: other bytes, naming the file, what it is and the first byte that is not
        UTF-8.
    """
    try:
        if data.startswith(_UTF16_BOMS):
            return data.decode("utf-16")
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise DatasetError(
            f"{path}: the {what} is not UTF-8 text (byte {e.start} is {data[e.start]:#04x}); "
            "save it as UTF-8"
        ) from None


def read_text(path: PathLike, what: str) -> str:
    """The text of a list or calibration file the readers take (:func:`decode_text`).

    Raises:
      DatasetError: a missing or unreadable file, or one that is not text, naming the file and
        ``what`` it is (``"frame list"``).
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: {what} not found")
    try:
        data = path.read_bytes()
    except OSError as e:
        raise DatasetError(f"{path}: cannot read the {what} ({e.strerror or e})") from None
    return decode_text(data, path, what)


def read_json(path: PathLike) -> Any:
    """Parse a JSON file; a missing or malformed file, or an object that repeats a key (an
    image id written twice in a scene_gt.json, whose first entry would vanish), raises
    :class:`DatasetError`."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: file not found")
    try:  # from bytes: UTF-8 with or without a byte-order mark, or UTF-16/32, whatever the locale
        return json.loads(path.read_bytes(), object_pairs_hook=unique_keys)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(f"{path}: malformed JSON ({e})") from None
    except RepeatedKey as e:
        raise DatasetError(
            f"{path}: key {str(e)!r} appears twice in one object; JSON keeps only the last, so "
            "the first's entries would be lost: merge them into one"
        ) from None


def require(mapping: Any, key: str, *, file: PathLike, where: str = "") -> Any:
    """``mapping[key]``, or a :class:`DatasetError` naming ``file``, the entry and ``key``."""
    place = f" {where}" if where else ""
    if not isinstance(mapping, Mapping):
        raise DatasetError(f"{file}:{place} expected an object with field {key!r}")
    if key not in mapping:
        raise DatasetError(f"{file}:{place} missing field {key!r}")
    return mapping[key]


def as_array(
    value: Any, shape: tuple[int, ...], *, file: PathLike, field: str, where: str = ""
) -> np.ndarray:
    """Convert a JSON/.mat value to ``float64`` of exactly ``shape`` (e.g. K to 3×3).

    A flat list of the right length is reshaped row-major (BOP stores ``cam_K`` and ``cam_R_m2c``
    as 9 numbers); anything else of the wrong size, or non-finite, raises :class:`DatasetError`.
    """
    place = f" {where}" if where else ""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise DatasetError(f"{file}:{place} field {field!r} is not numeric") from None
    squeezed = arr.squeeze()
    if arr.size != int(np.prod(shape)) or not (
        arr.shape == shape
        or squeezed.ndim <= 1
        or squeezed.shape == tuple(d for d in shape if d != 1)
    ):
        raise DatasetError(
            f"{file}:{place} field {field!r} has shape {arr.shape}, expected {shape}"
            + (" (row-major)" if len(shape) == 2 else "")
        )
    if not np.all(np.isfinite(arr)):
        raise DatasetError(f"{file}:{place} field {field!r} has non-finite values")
    return arr.reshape(shape)


def require_array(
    mapping: Any, key: str, shape: tuple[int, ...], *, file: PathLike, where: str = ""
) -> np.ndarray:
    """:func:`require` then :func:`as_array`: a required numeric field of exactly ``shape``."""
    value = require(mapping, key, file=file, where=where)
    return as_array(value, shape, file=file, field=key, where=where)


def _place(where: str) -> str:
    return f" {where}" if where else ""


def as_int(value: Any, *, file: PathLike, field: str, where: str = "") -> int:
    """A JSON integer field (an int, an integral float such as ``1.0`` or a decimal string).

    Raises:
      DatasetError: naming ``file``, the entry ``where`` and ``field``, for anything else
        (``"apple"``, ``1.5``, ``true``, ``null``).
    """
    if isinstance(value, bool):
        ok = False
    elif isinstance(value, int | np.integer):
        return int(value)
    elif isinstance(value, float | np.floating):
        ok = bool(np.isfinite(value)) and float(value).is_integer()
    elif isinstance(value, str):
        ok = re.fullmatch(r"[+-]?\d+", value.strip()) is not None
    else:
        ok = False
    if not ok:
        raise DatasetError(
            f"{file}:{_place(where)} field {field!r} is {value!r}, expected an integer"
        )
    return int(float(value)) if isinstance(value, float | np.floating) else int(value)


def as_float(value: Any, *, file: PathLike, field: str, where: str = "") -> float:
    """A finite JSON number (or a numeric string) as ``float``; units are the caller's.

    Raises:
      DatasetError: naming ``file``, the entry ``where`` and ``field``, for a non-numeric value
        (``"84mm"``, ``"high"``, ``null``, ``true``) or NaN / infinity.
    """
    number = None
    if not isinstance(value, bool):
        try:
            number = float(value)
        except (TypeError, ValueError):
            number = None
    if number is None or not np.isfinite(number):
        raise DatasetError(
            f"{file}:{_place(where)} field {field!r} is {value!r}, expected a finite number"
        )
    return number


def min_visible_fraction(value: Any) -> float:
    """A reader's ``min_visib_fract`` (``config.data.min_visib_fract``): a fraction in [0, 1].

    Raises:
      DatasetError: not a finite number, or outside [0, 1] (10 meant as 10 % would leave out
        every object, the scored hidden ones too).
    """
    fraction = as_float(value, file="config.data.min_visib_fract", field="min_visib_fract")
    if not 0.0 <= fraction <= 1.0:
        hint = f"; {fraction / 100:g} for {fraction:g} %" if 1.0 < fraction <= 100.0 else ""
        raise DatasetError(
            f"config.data.min_visib_fract: field 'min_visib_fract' is {fraction:g}, expected a "
            f"fraction of the object's pixels in [0, 1]{hint}"
        )
    return fraction


def int_keys(mapping: Mapping[str, Any], *, file: PathLike, what: str) -> dict[int, Any]:
    """``mapping`` re-keyed by integer id (BOP's JSON objects are keyed by decimal ids, ``"0"``).

    Args:
      mapping: the parsed JSON object.
      file: the file it came from (named in errors).
      what: what a key is (``obj_id``, ``image id``), named in errors.
    Raises:
      DatasetError: a key that is not a decimal integer (``"obj_1"``), or two keys naming the
        same id (``"1"`` and ``"01"``).
    """
    out: dict[int, Any] = {}
    for key, value in mapping.items():
        text = str(key).strip()
        if not text.isdecimal():  # what int() reads (isdigit also takes '²')
            raise DatasetError(
                f'{file}: key {key!r} is not an {what} (BOP keys are decimal integers such as "1")'
            )
        if int(text) in out:
            raise DatasetError(f"{file}: two keys name {what} {int(text)}")
        out[int(text)] = value
    return out


def refuse_repeats(names: Sequence[str], *, source: PathLike, what: str) -> None:
    """Refuse a list that names one entry twice: it would be trained on twice an epoch and count
    twice in every table.

    Args:
      names: the entries in list order.
      source: the list's file, or the config field that gave it (named in the error).
      what: what an entry is (``frame``, ``image``), named in the error.
    Raises:
      DatasetError: naming the first repeated entry and the 1-based positions of both listings.
    """
    first: dict[str, int] = {}
    for i, name in enumerate(names, 1):
        if name in first:
            raise DatasetError(
                f"{source}: {what} {name} is listed twice (entries {first[name]} and {i})"
            )
        first[name] = i


#: Bounds of a camera matrix's focal lengths (and the size of its entries), pixels: far beyond
#: any camera's, and within what the pipeline's float32 arithmetic represents.
FOCAL_RANGE_PX = (1e-3, 1e8)


def check_camera_matrix(
    K: np.ndarray, *, file: PathLike, field: str, where: str = ""
) -> np.ndarray:
    """Check that ``K`` (``[3, 3]``, pixels) is a pinhole camera matrix and return it as float64.

    Required: finite values, ``[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`` with ``fx, fy > 0`` (and
    within :data:`FOCAL_RANGE_PX`, as every entry); the
    skew ``s`` may be anything (zero or not). A matrix whose last *column* is ``[0, 0, 1]``
    instead of its last row is reported as transposed (MATLAB's ``IntrinsicMatrix`` is Kᵀ).
    Whether the principal point lies inside the image is the caller's check (it needs the size).

    Raises:
      DatasetError: naming ``file``, the entry ``where`` and ``field``, with the reason.
    """
    K = np.asarray(K, dtype=np.float64)

    def bad(reason: str) -> DatasetError:
        values = np.round(K, 6).tolist() if K.shape == (3, 3) else K.tolist()
        return DatasetError(
            f"{file}:{_place(where)} field {field!r} is not a valid camera matrix ({reason}): "
            f"{values}"
        )

    if K.shape != (3, 3):
        raise bad(f"shape {K.shape}, expected (3, 3)")
    if not np.isfinite(K).all():
        raise bad("non-finite values")
    if not np.allclose(K[2], [0.0, 0.0, 1.0], rtol=0.0, atol=1e-6):
        if np.allclose(K[:, 2], [0.0, 0.0, 1.0], rtol=0.0, atol=1e-6):
            raise bad(
                "the last column is [0, 0, 1] instead of the last row: the matrix looks "
                "transposed (MATLAB's IntrinsicMatrix is K transposed); give "
                "[[fx, s, cx], [0, fy, cy], [0, 0, 1]]"
            )
        raise bad(f"the bottom row is {K[2].tolist()}, expected [0, 0, 1]")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise bad(f"fx = {K[0, 0]:g} and fy = {K[1, 1]:g} must be > 0 (pixels)")
    low, high = FOCAL_RANGE_PX
    if not (low <= K[0, 0] <= high and low <= K[1, 1] <= high) or np.abs(K).max() > high:
        raise bad(
            f"fx = {K[0, 0]:g}, fy = {K[1, 1]:g} and every entry must lie within {low:g} to "
            f"{high:g} pixels: no camera's focal length is outside (a unit other than pixels?)"
        )
    if abs(K[1, 0]) > 1e-6 * K[1, 1]:
        raise bad(f"K[1][0] = {K[1, 0]:g}, expected 0: [[fx, s, cx], [0, fy, cy], [0, 0, 1]]")
    return K
