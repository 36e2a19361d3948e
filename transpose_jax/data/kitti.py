"""Reader for KITTI depth (Geiger et al. 2012; Uhrig et al. 2017): depth PNGs or Velodyne scans.

Two layouts:

``raw`` — the raw recordings plus the official depth benchmark::

    root/<date>/<drive>/image_02/data/<frame:010d>.png          (image_03 for the right camera)
    root/<date>/<drive>/velodyne_points/data/<frame:010d>.bin   float32 [N, 4] x, y, z, reflectance
    root/<date>/calib_cam_to_cam.txt (P_rect_02, R_rect_00), calib_velo_to_cam.txt (R, T)
    root/[data_depth_annotated/]train|val/<drive>/proj_depth/groundtruth/image_02/<frame:010d>.png
                                                                uint16, ÷ 256 = metres, 0 = none

  (``data_depth_annotated.zip`` unpacks to ``train/`` and ``val/``: into ``root`` or into
  ``root/data_depth_annotated``, or anywhere with ``depth_root``), selected by an Eigen-split list
  in either common format: BTS/AdaBins lines ``<image path> <depth path | None> <focal>`` or
  monodepth2 lines ``<date>/<drive> <frame> l|r``.

``object`` — the 3D object benchmark's frames (``training/`` or ``testing/``), which ship no
depth PNGs (the odometry benchmark's ``sequences/`` layout is not read)::

    root/image_2/<id>.png, root/velodyne/<id>.bin, root/calib/<id>.txt (P2, R0_rect, Tr_velo_to_cam)

  selected by a list of frame ids (one a line, ``000042``), or every frame with ``files="all"``
  (or ``files=None`` when no ``split`` is named).

With ``source="velodyne"`` the depth map is the scan projected through ``P2 · R0_rect ·
Tr_velo_to_cam`` (sparse; the nearest return wins where several hit one pixel). Records have no
objects: labels [0], R [0, 3, 3], t [0, 3], boxes [0, 4], masks [0, H, W], visib_fract [0].
"""

from __future__ import annotations

import logging
import pathlib
from collections.abc import Sequence

import numpy as np

from transpose_jax.data import consistency, io
from transpose_jax.data.bop import check_rotation
from transpose_jax.data.io import DatasetError, PathLike
from transpose_jax.data.models import make_models

log = logging.getLogger(__name__)

DEPTH_SCALE = 1.0 / 256.0  # KITTI depth PNG units per metre: 256
SOURCES = ("png", "velodyne")
ALL = "all"  # files=ALL: every frame of an object-layout folder (a split read whole, on purpose)
OBJECT_DIRS = ("image_2", "velodyne", "calib")


#: Least cosine between the Velodyne's forward (x) and up (z) axes, taken into the camera frame,
#: and the camera's forward (z) and up (−y) axes: KITTI's cameras face the way the car drives.
MIN_AXIS_COSINE = 0.5


def _check_velodyne_axes(Tr: np.ndarray, *, file: PathLike, field: str) -> None:
    """``Tr [3, 4]`` takes Velodyne coordinates (x forward, y left, z up) to the camera's (x
    right, y down, z forward): its rotation sends the Velodyne's x near the camera's z and its z
    near the camera's −y, within 60° (:data:`MIN_AXIS_COSINE`; KITTI's are within 1°). The
    camera-to-Velodyne transform (the inverse, a rotation as well, so :func:`check_rotation`
    passes it) sends the Velodyne's forward axis to the camera's up and projects points beside
    the car into the image: refused, as is a transform with its axes in another order.

    Raises:
      DatasetError: naming ``file`` and ``field``, with the axes it found.
    """
    R = Tr[:, :3]
    forward, up = R[:, 0], R[:, 2]  # where the Velodyne's x and z go, camera coordinates
    if forward[2] < MIN_AXIS_COSINE or -up[1] < MIN_AXIS_COSINE:
        raise DatasetError(
            f"{file}: calibration field {field!r} takes the Velodyne's forward axis (x) to camera "
            f"direction {np.round(forward, 3).tolist()} and its up axis (z) to "
            f"{np.round(up, 3).tolist()}, where KITTI's cameras look forward (z, [0, 0, 1]) "
            "with up at -y ([0, -1, 0]): a camera-to-Velodyne transform (invert it: R -> Rᵀ, "
            "T -> -Rᵀ T) or one with its axes in another order"
        )


def read_calib(path: PathLike) -> dict[str, np.ndarray]:
    """Parse a KITTI calibration file (``KEY: v1 v2 …`` lines) into float64 vectors.

    A line whose values are not all numbers (``calib_time: 09-Jan-2012 …``, or a damaged
    ``P2: 7.2e+02, …``) keeps its words as a ``str`` array, so that reading it as a matrix
    (``io.require_array``) says the field is not numeric rather than missing.
    """
    path = pathlib.Path(path)
    out = {}
    for line in io.read_text(path, "calibration file").splitlines():
        if ":" not in line:
            continue
        key, values = line.split(":", 1)
        try:
            out[key.strip()] = np.array([float(v) for v in values.split()], dtype=np.float64)
        except ValueError:
            out[key.strip()] = np.array(values.split(), dtype=str)
    return out


def velodyne_to_depth(
    scan: np.ndarray, P: np.ndarray, R_rect: np.ndarray, Tr: np.ndarray, hw: tuple[int, int]
) -> np.ndarray:
    """Sparse depth map of a Velodyne scan seen by a rectified camera.

    ``p = P · [R_rect · Tr · [x; 1]; 1]``, pixel ``(round(p0/p2), round(p1/p2))``, depth ``p2``
    (the camera's z, including P's small z offset). Points behind the camera or outside the image
    are dropped; of several points on one pixel the nearest is kept.

    Args:
      scan: ``[N, 3+]`` Velodyne points (metres; extra columns such as reflectance ignored).
      P: ``[3, 4]`` rectified projection (P2 / P_rect_02).
      R_rect: ``[3, 3]`` rectifying rotation (R0_rect / R_rect_00).
      Tr: ``[3, 4]`` Velodyne-to-camera transform.
      hw: image ``(H, W)``.
    Returns:
      ``float32 [H, W]`` metres, 0 where no point landed.
    """
    x = np.asarray(scan, dtype=np.float64)[:, :3]
    cam = (x @ Tr[:, :3].T + Tr[:, 3]) @ R_rect.T
    p = cam @ P[:, :3].T + P[:, 3]
    front = p[:, 2] > 1e-3
    p = p[front]
    u = np.round(p[:, 0] / p[:, 2]).astype(np.int64)
    v = np.round(p[:, 1] / p[:, 2]).astype(np.int64)
    inside = (u >= 0) & (u < hw[1]) & (v >= 0) & (v < hw[0])
    u, v, z = u[inside], v[inside], p[inside, 2]
    # The nearest point of each pixel: ufunc.at is unbuffered, so every point takes part (a
    # fancy-index assignment ``depth[v, u] = z`` leaves which of several points on one pixel
    # is written unspecified, numpy's indexing docs).
    depth = np.full(hw, np.inf, np.float32)
    np.minimum.at(depth, (v, u), z.astype(np.float32))
    depth[np.isinf(depth)] = 0.0
    return depth


def read_scan(path: PathLike) -> np.ndarray:
    """Read a Velodyne ``.bin`` (float32 x, y, z, reflectance) -> ``[N, 4]``."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: Velodyne scan not found")
    size = path.stat().st_size
    if size == 0 or size % 16:  # checked on the bytes: np.fromfile drops a partial float
        raise DatasetError(
            f"{path}: Velodyne scan is {size} bytes, not a non-zero multiple of 16 "
            "(float32 x, y, z, reflectance a point): truncated or empty"
        )
    data = np.fromfile(path, dtype=np.float32).reshape(-1, 4)
    # A Velodyne HDL-64E reaches 120 m; float64 or other data read as float32 gives values far
    # beyond that (or NaN), which would project to a handful of pixels of absurd depth.
    far = ~(np.abs(data[:, :3]) < 1000.0).all(axis=1)
    if far.any():
        raise DatasetError(
            f"{path}: {int(far.sum())} of {len(data)} points are not finite or lie beyond 1 km "
            f"(first {data[far][0, :3].tolist()}): not float32 x, y, z, reflectance in metres"
        )
    return data


def benchmark_depth_path(image: str) -> str:
    """The depth benchmark's annotated depth PNG of a raw image path
    ``<date>/<drive>/image_0X/data/<frame>.png``: ``<drive>/proj_depth/groundtruth/image_0X/
    <frame>.png`` (relative to ``data_depth_annotated`` or its ``train/`` or ``val/``)."""
    parts = pathlib.PurePosixPath(image).parts
    if len(parts) < 5 or parts[2] not in ("image_02", "image_03"):
        return ""  # not a raw image path: refused, with its name, by the reader
    return f"{parts[1]}/proj_depth/groundtruth/{parts[2]}/{pathlib.PurePosixPath(image).stem}.png"


def read_split(path: PathLike) -> list[tuple[str, str | None]]:
    """Parse an Eigen-split list into ``(image path, depth path | None)`` relative paths.

    Accepts BTS/AdaBins lines (``<image> <depth | None> <focal>``; ``None`` marks a frame
    without ground truth), lines of the image path alone (its depth at
    :func:`benchmark_depth_path`) and monodepth2 lines (``<date>/<drive> <frame> l|r``, mapped to
    ``image_02``/``image_03`` PNG paths and their benchmark depth).
    """
    path = pathlib.Path(path)
    entries = []
    for n, line in enumerate(io.read_text(path, "split list").splitlines(), start=1):
        parts = line.split()
        if not parts:
            continue
        if parts[0].endswith((".png", ".jpg")):
            depth = parts[1] if len(parts) > 1 else benchmark_depth_path(parts[0])
            entries.append((parts[0], None if depth == "None" else depth))
        elif len(parts) == 3 and parts[2] in ("l", "r") and parts[1].isdecimal():
            cam = "image_02" if parts[2] == "l" else "image_03"
            image = f"{parts[0].rstrip('/')}/{cam}/data/{int(parts[1]):010d}.png"
            entries.append((image, benchmark_depth_path(image)))
        else:
            raise DatasetError(
                f"{path}: line {n} is {line!r}; expected '<image> <depth|None> <focal>' or "
                "'<date>/<drive> <frame> l|r'"
            )
    return entries


class MissingSplitList(DatasetError):
    """A ``raw``-layout folder opened without the frame list that selects its images."""


def object_folders(root: PathLike) -> list[pathlib.Path]:
    """The object-layout folders (``training/``, ``testing/`` holding ``image_2/`` and ``calib/``)
    at most three levels below ``root`` (``…/data/object/training`` below a download's folder)."""
    root = pathlib.Path(root)
    found = []
    for level in ("", "*/", "*/*/"):
        for name in ("training", "testing"):
            found += [p for p in root.glob(level + name)
                      if all((p / d).is_dir() for d in ("image_2", "calib"))]  # fmt: skip
    return sorted(found)


class KITTIDepth:
    """KITTI frames with metric depth as a sequence of records (no objects).

    ``ds[i]`` -> dict(id, image uint8 [H, W, 3], depth float32 [H, W] m (0 = invalid), K float64
    [3, 3] (left 3×3 of the rectified P of the image's camera), labels int64 [0], R [0, 3, 3],
    t [0, 3], boxes [0, 4], masks bool [0, H, W], visib_fract [0]).

    Args:
      root: the raw-data folder (``raw`` layout) or a benchmark split folder holding ``image_2``,
        ``velodyne`` and ``calib`` (``object`` layout, detected from those folders).
      files: ``raw``: an Eigen-split list path, ``(image, depth | None)`` pairs or image paths
        (their depth at :func:`benchmark_depth_path`) (required);
        ``object``: frame ids, the path of an id list, or ``"all"`` (every image_2/*.png; also
        the default when ``split`` is None).
      depth_root: ``raw`` with ``source="png"``: the depth benchmark folder, where
        ``data_depth_annotated.zip`` was unpacked (default: ``root/data_depth_annotated``, then
        ``root``); each depth path is looked up there, then in its ``train/`` and ``val/``.
      source: ``png`` (official depth maps; ``raw`` only) or ``velodyne`` (projected scans);
        default ``png`` for ``raw``, ``velodyne`` for ``object``. List entries without a depth
        PNG (``None``) are skipped with a warning under ``png``.
      split: the name of the split being read, for a caller that reads several
        (:func:`~transpose_jax.data.pipeline.build_dataset`): ``object`` with ``files=None`` is
        then refused, naming ``root/<split>.txt``, since every split would read the same frames.

    Raises:
      DatasetError: a folder of neither layout (one holding the object benchmark's
        ``training/``, say); a bad ``source``; a missing list, frame or depth PNG; a list that
        selects no frame (empty, or only ``None`` depths under ``png``).
      MissingSplitList: ``raw`` with ``files=None``.
    """

    def __init__(
        self,
        root: PathLike,
        *,
        files: Sequence[str] | Sequence[tuple[str, str | None]] | PathLike | None = None,
        depth_root: PathLike | None = None,
        source: str | None = None,
        split: str | None = None,
    ) -> None:
        self.root = pathlib.Path(root)
        if not self.root.is_dir():
            raise DatasetError(f"{self.root}: KITTI folder not found")
        present = [d for d in OBJECT_DIRS if (self.root / d).is_dir()]
        is_object = "image_2" in present and "calib" in present
        if "image_2" in present and not is_object:
            raise DatasetError(
                f"{self.root}: holds image_2/ but no calib/; the object layout wants a folder "
                "holding image_2/, velodyne/ and calib/ (a raw-layout folder holds <date>/<drive>/)"
            )
        self.layout = "object" if is_object else "raw"
        self.source = source or ("velodyne" if is_object else "png")
        if self.source not in SOURCES:
            raise DatasetError(
                f"source={self.source!r} (config.data.depth_source): expected one of {SOURCES}"
            )
        if is_object and self.source == "png":
            raise DatasetError(
                f"{self.root}: source='png' (config.data.depth_source), but the object layout "
                "has no depth PNGs; use 'velodyne' (its scans projected into image_2)"
            )
        if is_object and "velodyne" not in present:
            raise DatasetError(
                f"{self.root / 'velodyne'}: folder not found (source='velodyne' projects its scans)"
            )
        self.class_names: list[str] = []
        self._models = make_models([], point_sets=[], meshes=[], symmetric=[], diameters=[],
                                   num_points=0)  # fmt: skip
        self._calib_cache: dict[pathlib.Path, tuple] = {}
        where = f"data.split_files[{split!r}]" if split is not None else "files"
        if is_object:
            self._items = self._object_items(files, split, where)
            return
        if files is None:
            if found := object_folders(self.root):
                raise DatasetError(
                    f"{self.root}: holds the object benchmark's "
                    f"{', '.join(str(p.relative_to(self.root)) + '/' for p in found)}: the object "
                    "layout wants the training/ or testing/ folder holding image_2/, velodyne/ "
                    f"and calib/ (data.root={found[0]}); a raw-layout folder holds <date>/<drive>/"
                )
            raise MissingSplitList(
                f"{self.root}: the raw layout needs an Eigen-split list (files=)"
            )
        if isinstance(files, str) and files == ALL:
            raise DatasetError(
                f"{where}={ALL!r} reads every frame of the object layout (image_2/, velodyne/, "
                f"calib/), but {self.root} is a raw-layout folder: name its Eigen-split list"
            )
        if depth_root is None:
            depth_dirs = (self.root / "data_depth_annotated", self.root)
        else:
            depth_dirs = (pathlib.Path(depth_root),)
        self._items = self._raw_items(files, depth_dirs)

    def _object_items(self, files, split: str | None, where: str) -> list[dict]:
        if files is None and split is not None:
            raise DatasetError(
                f"{self.root}: no frame list for split {split!r}: the object layout reads the "
                f"frame ids (one a line, e.g. 000042) in {self.root / (split + '.txt')} or in "
                f"{where} (a list file or ids); without one every split would read the same "
                f"frames. To read every image_2/*.png in this split, set {where}={ALL!r} "
                f"(--config.data.split_files.{split}={ALL})"
            )
        if files is None or (isinstance(files, str) and files == ALL):
            ids = sorted(p.stem for p in (self.root / "image_2").glob("*.png"))
            if not ids:
                raise DatasetError(f"{self.root / 'image_2'}: no .png images")
        elif isinstance(files, str | pathlib.Path):
            text = io.read_text(files, "frame-id list")
            ids = [line.strip() for line in text.splitlines() if line.strip()]
        else:
            ids = [str(f) for f in files]
        source = files if isinstance(files, str | pathlib.Path) else where
        if not ids:
            raise DatasetError(f"{source}: lists no frame ids (one a line, e.g. 000042)")
        io.refuse_repeats(ids, source=source, what="frame id")
        return [
            dict(id=i, image=self.root / "image_2" / f"{i}.png",
                 scan=self.root / "velodyne" / f"{i}.bin", calib=self.root / "calib" / f"{i}.txt")
            for i in ids
        ]  # fmt: skip

    def _raw_items(self, files, depth_dirs: tuple[pathlib.Path, ...]) -> list[dict]:
        name = str(files) if isinstance(files, str | pathlib.Path) else "files"
        if isinstance(files, str | pathlib.Path):
            entries = read_split(files)
        else:
            entries = [(f, benchmark_depth_path(f)) if isinstance(f, str) else (f[0], f[1])
                       for f in files]  # fmt: skip
        if not entries:
            raise DatasetError(f"{name}: lists no frames")
        io.refuse_repeats([str(pathlib.PurePosixPath(e[0])) for e in entries], source=name,
                          what="image")  # fmt: skip
        roots = [r for d in depth_dirs for r in (d, d / "train", d / "val")]
        items, no_depth, missing = [], 0, []
        for image_rel, depth_rel in entries:
            image = self.root / image_rel
            if (
                image.suffix == ".png"
                and not image.is_file()
                and image.with_suffix(".jpg").is_file()
            ):
                image = image.with_suffix(".jpg")  # monodepth2's copy of the raw data (its lines
                # name no extension: the same frame; the depth PNG keeps its name)
            parts = pathlib.PurePosixPath(image_rel).parts
            if len(parts) < 5 or parts[2] not in ("image_02", "image_03"):
                raise DatasetError(
                    f"{name}: image path {image_rel!r} is not <date>/<drive>/image_0X/data/<frame>"
                )
            date, drive, cam, frame = parts[0], parts[1], parts[2], pathlib.Path(parts[-1]).stem
            item = dict(id=f"{drive}/{cam}/{frame}", image=image, cam=cam[-2:],
                        calib=self.root / date)  # fmt: skip
            if self.source == "velodyne":
                item["scan"] = (
                    self.root / date / drive / "velodyne_points" / "data" / f"{frame}.bin"
                )
            elif depth_rel is None:
                no_depth += 1
                continue
            else:
                found = [d / depth_rel for d in roots if (d / depth_rel).is_file()]
                if not found:
                    missing.append(depth_rel)
                    continue
                item["depth"] = found[0]
            items.append(item)
        if missing:
            raise DatasetError(
                f"{name}: {len(missing)} listed depth PNGs not found under "
                f"{' or '.join(str(d) for d in depth_dirs)} (or their train/, val/; "
                f"data.depth_root names another folder), first {missing[0]}"
            )
        if not items:
            raise DatasetError(
                f"{name}: none of its {len(entries)} entries has a depth PNG ('None'); "
                "source='velodyne' (config.data.depth_source) projects the scans instead"
            )
        if no_depth:
            log.warning("%s: %d of %d entries have no depth PNG ('None') and are skipped",
                        name, no_depth, len(entries))  # fmt: skip
        return items

    def __len__(self) -> int:
        return len(self._items)

    @property
    def models(self) -> dict:
        """No object classes: names [], points [0, 0, 3], symmetric [0], diameter [0]."""
        return self._models

    def _camera(self, item: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray, pathlib.Path, str]:
        """(P [3, 4], R_rect [3, 3], Tr_velo_to_cam [3, 4], the file and field of P) of a
        record's camera, checked and cached."""
        key = item["calib"] / item.get("cam", "")
        if key not in self._calib_cache:
            if self.layout == "object":
                file = velo_file = item["calib"]
                c = read_calib(file)
                names = ("P2", "R0_rect", "Tr_velo_to_cam")
                P = io.require_array(c, names[0], (3, 4), file=file)
                R = io.require_array(c, names[1], (3, 3), file=file)
                Tr = io.require_array(c, names[2], (3, 4), file=file)
            else:
                file = item["calib"] / "calib_cam_to_cam.txt"
                velo_file = item["calib"] / "calib_velo_to_cam.txt"
                c = read_calib(file)
                names = (f"P_rect_{item['cam']}", "R_rect_00", "R")
                P = io.require_array(c, names[0], (3, 4), file=file)
                R = io.require_array(c, names[1], (3, 3), file=file)
                Tr = np.zeros((3, 4))
                if self.source == "velodyne":
                    v = read_calib(velo_file)
                    Tr[:, :3] = io.require_array(v, "R", (3, 3), file=velo_file)
                    Tr[:, 3] = io.require_array(v, "T", (3, 1), file=velo_file)[:, 0]
            # P's left 3x3 block is the rectified camera's K, the rest are rotations: a P
            # written transposed or a transform in mm is refused here
            io.check_camera_matrix(P[:, :3], file=file, field=names[0])
            check_rotation(R, file=file, where="calibration", field=names[1])
            if self.source == "velodyne":
                layout = "the left 3x3 of 12 numbers" if self.layout == "object" else "9 numbers"
                check_rotation(Tr[:, :3], file=velo_file, where="calibration", field=names[2],
                               layout=f"{layout}, row-major")  # fmt: skip
                _check_velodyne_axes(Tr, file=velo_file, field=names[2])
            self._calib_cache[key] = (P, R, Tr, file, names[0])
        return self._calib_cache[key]

    def __getitem__(self, i: int) -> dict:
        if not -len(self) <= i < len(self):
            raise IndexError(f"record {i} out of range for {len(self)} records")
        item = self._items[i]
        image = io.read_rgb(item["image"])
        hw = image.shape[:2]
        P, R_rect, Tr, calib_file, field = self._camera(item)
        consistency.check_principal_point(P, hw, file=calib_file, field=field)
        if self.source == "png":
            depth = io.read_uint16_png(item["depth"], scale=DEPTH_SCALE, shape=hw)
        else:
            depth = velodyne_to_depth(read_scan(item["scan"]), P, R_rect, Tr, hw)
        return dict(
            id=item["id"],
            image=image,
            depth=depth,
            K=P[:, :3].copy(),
            labels=np.zeros((0,), np.int64),
            R=np.zeros((0, 3, 3)),
            t=np.zeros((0, 3)),
            boxes=np.zeros((0, 4)),
            masks=np.zeros((0, *hw), bool),
            visib_fract=np.zeros((0,)),
        )
