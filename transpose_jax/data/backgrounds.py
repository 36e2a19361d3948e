"""A user's photos as the synthetic generator's table textures (``backgrounds``).

A folder of images (PNG, JPEG, BMP, TIFF, WebP; its subfolders are not read) — photos of the
table, bin or belt the objects will lie on, or any textures — replaces the procedural table
patterns: each image's table wears one of them, tiled across the plane at a random scale and
turn (``scene.background_albedo``). Rendering then sees the surfaces a deployment sees, the
usual sim-to-real domain randomisation. Photos are read once per process, their longer side cut
to :data:`MAX_SIDE` pixels (a table texture needs no more at the generator's image sizes).
"""

from __future__ import annotations

import hashlib
import pathlib

import cv2
import numpy as np

from transpose_jax.data.io import DatasetError, PathLike, as_rgb

#: File suffixes read as photos (lower case).
SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
#: Longer side, pixels, a photo is reduced to when read.
MAX_SIDE = 1024


def photo_files(folder: PathLike) -> list[pathlib.Path]:
    """The photos of ``folder`` (its files of :data:`SUFFIXES`, hidden ones aside), sorted.

    Raises:
      DatasetError: not a folder, or one holding no photo.
    """
    folder = pathlib.Path(folder)
    if not folder.is_dir():
        raise DatasetError(f"{folder}: not a folder (a folder of background photos is expected)")
    files = sorted(
        p
        for p in folder.iterdir()
        if p.is_file() and p.suffix.lower() in SUFFIXES and not p.name.startswith(".")
    )
    if not files:
        raise DatasetError(f"{folder}: holds no photo ({', '.join(SUFFIXES)})")
    return files


def digest(folder: PathLike) -> str:
    """sha256 (hex) over the names and bytes of :func:`photo_files`: a generated dataset
    records it, so that one rendered on other photos is not reused."""
    h = hashlib.sha256()
    for path in photo_files(folder):
        h.update(path.name.encode() + b"\0")
        h.update(path.read_bytes())
    return h.hexdigest()


def load_photos(folder: PathLike) -> list[np.ndarray]:
    """The photos of ``folder`` as uint8 sRGB ``[h, w, 3]``, longer side at most MAX_SIDE (grey
    ones repeated over the channels, alpha dropped, 16-bit ones scaled to 8 bits from the bit
    depth their values use).

    Raises:
      DatasetError: naming a photo that cannot be decoded (and the folder cases of
        :func:`photo_files`).
    """
    photos = []
    for path in photo_files(folder):
        data = np.fromfile(path, np.uint8)
        try:
            image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED) if data.size else None
        except cv2.error as e:
            raise DatasetError(f"{path}: cannot decode the photo (OpenCV: {e.err})") from None
        if image is None:
            raise DatasetError(f"{path}: cannot decode the photo (corrupt or not an image)")
        if image.dtype == np.uint16:  # a camera's 16-bit TIFF or PNG: its bits that are used
            # (12 of a 12-bit sensor's, 8 of 8-bit values stored in 16), whose >> 8 was black
            image = (image >> max(0, int(image.max()).bit_length() - 8)).astype(np.uint8)
        if image.ndim == 3 and image.shape[2] in (3, 4):  # cv2's BGR(A)
            image = image[..., [2, 1, 0, 3][: image.shape[2]]]
        image = as_rgb(image, what=str(path))
        scale = MAX_SIDE / max(image.shape[:2])
        if scale < 1.0:
            size = (max(1, round(image.shape[1] * scale)), max(1, round(image.shape[0] * scale)))
            image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
        photos.append(np.ascontiguousarray(image))
    return photos
