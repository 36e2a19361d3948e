"""Reader for the original YCB-Video layout (Xiang et al., PoseCNN, RSS 2018).

Layout::

    root/data/<video:04d>/<frame:06d>-color.png   uint8 RGB 640×480
    root/data/<video:04d>/<frame:06d>-depth.png   uint16, ÷ meta.factor_depth (10000) = metres
    root/data/<video:04d>/<frame:06d>-label.png   uint8 class index (1..21) per pixel, 0 = none
    root/data/<video:04d>/<frame:06d>-meta.mat    poses [3, 4, n] (x_cam = R x_model + t, m),
                                                  cls_indexes [n, 1] (1-based), intrinsic_matrix
                                                  [3, 3], factor_depth
    root/image_sets/{train,val,keyframe,...}.txt  frame lists ("0048/000001" per line)
    root/image_sets/classes.txt                   class names, line i = class index i (1-based)
    root/models/<name>/points.xyz                 model points in metres

Two symmetric-object sets exist and are never mixed: ``"ycbv"`` (default), the five objects the
YCB-Video ADD-S protocol treats as symmetric (PoseCNN / DenseFusion / TransPose tables), and
``"bop"``, the BOP toolkit's eight ycbv objects with symmetries (``dataset_params.py``).
"""

from __future__ import annotations

import pathlib
import re
from collections.abc import Sequence

import cv2
import numpy as np
import scipy.io

from transpose_jax.data import io
from transpose_jax.data.io import BOX_SOURCES, DatasetError, PathLike
from transpose_jax.data.models import diameter, make_models, read_points

SYMMETRIC_SETS: dict[str, tuple[str, ...]] = {
    "ycbv": ("024_bowl", "036_wood_block", "051_large_clamp", "052_extra_large_clamp",
             "061_foam_brick"),
    # bop_toolkit dataset_params symmetric_obj_ids['ycbv'] = [1, 13, 14, 16, 18, 19, 20, 21]
    "bop": ("002_master_chef_can", "024_bowl", "025_mug", "036_wood_block", "040_large_marker",
            "051_large_clamp", "052_extra_large_clamp", "061_foam_brick"),
}  # fmt: skip
_FRAME = re.compile(r"^\d{4}/\d{6}$")
_META_FIELDS = ("poses", "cls_indexes", "intrinsic_matrix", "factor_depth")


def read_frame_list(path: PathLike) -> list[str]:
    """Frames of an ``image_sets/*.txt`` list (``"0048/000001"`` per line; blank lines skipped)."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: frame list not found")
    frames = []
    for n, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.strip()
        if not line:
            continue
        if not _FRAME.match(line):
            raise DatasetError(f"{path}: line {n} is {line!r}, expected VVVV/FFFFFF")
        frames.append(line)
    return frames


def read_classes(path: PathLike) -> list[str]:
    """Class names from ``classes.txt`` (line i = YCB-Video class index i, 1-based)."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: classes file not found")
    names = [line.strip() for line in path.read_text().splitlines() if line.strip()]
    if not names:
        raise DatasetError(f"{path}: classes file is empty")
    return names


def read_meta(path: PathLike) -> dict[str, np.ndarray]:
    """Load and validate a ``-meta.mat``: poses [n, 3, 4], cls_indexes [n] (1-based), K, factor.

    Raises:
      DatasetError: missing/malformed file, a missing field, fields of the wrong shape, or an
        ``intrinsic_matrix`` that is no camera matrix (:func:`io.check_camera_matrix`).
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise DatasetError(f"{path}: meta file not found")
    try:
        mat = scipy.io.loadmat(path, variable_names=_META_FIELDS)  # skips the vertmap
    except Exception as e:  # scipy raises ValueError, TypeError, MatReadError, ... on bad files
        raise DatasetError(f"{path}: malformed .mat file ({type(e).__name__}: {e})") from None
    for field in _META_FIELDS:
        if field not in mat:
            raise DatasetError(f"{path}: missing field {field!r}")
    cls = np.asarray(mat["cls_indexes"]).reshape(-1)
    n = cls.size
    poses = np.asarray(mat["poses"], dtype=np.float64)
    if poses.ndim == 2 and n == 1:
        poses = poses[..., None]
    if poses.shape != (3, 4, n):
        raise DatasetError(
            f"{path}: field 'poses' has shape {poses.shape}, expected (3, 4, {n}) for "
            f"{n} cls_indexes"
        )
    K = io.as_array(mat["intrinsic_matrix"], (3, 3), file=path, field="intrinsic_matrix")
    K = io.check_camera_matrix(K, file=path, field="intrinsic_matrix")
    factor = io.as_array(mat["factor_depth"], (1,), file=path, field="factor_depth")[0]
    if factor <= 0:
        raise DatasetError(f"{path}: field 'factor_depth' is {factor}, expected > 0")
    return dict(poses=np.moveaxis(poses, -1, 0), cls_indexes=cls.astype(np.int64), K=K,
                factor_depth=factor)  # fmt: skip


def _full_area(points_cam: np.ndarray, K: np.ndarray, mask: np.ndarray, spacing: float) -> int:
    """Pixels of an object's full (amodal) silhouette united with its visible ``mask [H, W]``.

    The silhouette is approximated from the posed model points: they are splatted at their pixels
    and closed with a disc as wide as the model's point spacing at the object's depth, which
    bridges the gaps between neighbouring surface points. Work is confined to the points' box.
    """
    hw = mask.shape
    z = points_cam[:, 2]
    front = z > 1e-6
    if not front.any():
        return int(mask.sum())
    uvw = points_cam[front] @ K.T
    uv = np.round(uvw[:, :2] / uvw[:, 2:]).astype(np.int64)
    uv = uv[(uv[:, 0] >= 0) & (uv[:, 0] < hw[1]) & (uv[:, 1] >= 0) & (uv[:, 1] < hw[0])]
    if len(uv) == 0:
        return int(mask.sum())
    radius = max(1, int(np.ceil(spacing * K[0, 0] / np.median(z[front]))))
    (x0, y0), (x1, y1) = uv.min(0), uv.max(0)
    pad = 2 * radius + 1
    canvas = np.zeros((y1 - y0 + 1 + 2 * pad, x1 - x0 + 1 + 2 * pad), np.uint8)
    canvas[uv[:, 1] - y0 + pad, uv[:, 0] - x0 + pad] = 1
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
    sil = cv2.morphologyEx(canvas, cv2.MORPH_CLOSE, disc)[pad:-pad, pad:-pad].astype(bool)
    overlap = np.count_nonzero(sil & mask[y0 : y1 + 1, x0 : x1 + 1])
    return int(np.count_nonzero(sil) + np.count_nonzero(mask) - overlap)


def _point_spacing(points: np.ndarray) -> float:
    """Gap the splat must bridge: twice the median nearest-neighbour distance (metres)."""
    from scipy.spatial import cKDTree

    d, _ = cKDTree(points).query(points, k=2)
    return 2.0 * float(np.median(d[:, 1]))


class YCBVideo:
    """Original-layout YCB-Video frames as a sequence of records.

    ``ds[i]`` -> dict(id="<video>/<frame>", image uint8 [480, 640, 3], depth float32 m
    (0 = invalid), K float64 [3, 3] (meta intrinsic_matrix), labels int64 [n] (cls_indexes − 1,
    i.e. the line of classes.txt, 0-based), R [n, 3, 3], t [n, 3] m, boxes [n, 4] pixel xyxy,
    masks bool [n, H, W] (``label == cls_index``), visib_fract [n]).

    ``boxes`` are the visible mask's ``[x_min, y_min, x_max, y_max]`` (pixel centres, as BOP's
    bbox_visib) with ``box="visible"``, or the extent of the projected model points with
    ``box="full"``. ``visib_fract`` = visible pixels / pixels of the object's full silhouette,
    where the silhouette is the posed points.xyz splatted and closed over the point spacing
    (YCB-Video ships no visibility; within a few percent of a mesh silhouette, see the tests).
    Objects with no visible pixel are not targets.

    Args:
      root: the YCB_Video_Dataset folder.
      frames: ``["0049/000001", ...]`` or the path of an ``image_sets/*.txt`` list; default every
        frame under ``data/``. Every frame must exist (the error counts the missing ones).
      classes: class names or a classes.txt path; default ``image_sets/classes.txt`` or
        ``classes.txt`` in ``root``.
      symmetric: ``"ycbv"`` (the protocol's five objects) or ``"bop"`` (the toolkit's eight).
      box: ``visible`` or ``full``.
      min_visib_fract: objects less visible than this (``visib_fract``) are left out.
      num_model_points: P of ``models["points"]``; None = the smallest points.xyz (2,620), so
        no point repeats.
      model_seed: seed of the point subsampling.
    """

    def __init__(
        self,
        root: PathLike,
        *,
        frames: Sequence[str] | PathLike | None = None,
        classes: Sequence[str] | PathLike | None = None,
        symmetric: str = "ycbv",
        box: str = "visible",
        min_visib_fract: float = 0.0,
        num_model_points: int | None = None,
        model_seed: int = 0,
    ) -> None:
        self.root = pathlib.Path(root)
        self.min_visib_fract = float(min_visib_fract)
        if symmetric not in SYMMETRIC_SETS:
            raise ValueError(f"symmetric={symmetric!r}: expected one of {tuple(SYMMETRIC_SETS)}")
        if box not in BOX_SOURCES:
            raise ValueError(f"box={box!r}: expected one of {BOX_SOURCES}")
        self.symmetric_set = symmetric
        self.box = box
        self._data = self.root / "data"
        if not self._data.is_dir():
            raise DatasetError(f"{self._data}: data folder not found")
        if classes is None:
            candidates = [self.root / "image_sets" / "classes.txt", self.root / "classes.txt"]
            found = [p for p in candidates if p.is_file()]
            if not found:
                raise DatasetError(f"{candidates[0]}: classes file not found (nor {candidates[1]})")
            classes = found[0]
        if isinstance(classes, str | pathlib.Path):
            classes = read_classes(classes)
        self.class_names = list(classes)

        if frames is None:
            self._frames = sorted(
                f"{p.parent.name}/{p.name[:6]}" for p in self._data.glob("*/*-meta.mat")
            )
        else:
            if isinstance(frames, str | pathlib.Path):
                frames = read_frame_list(frames)
            self._frames = list(frames)
            missing = [f for f in self._frames if not (self._data / f"{f}-meta.mat").is_file()]
            if missing:
                raise DatasetError(
                    f"{self._data}: {len(missing)} of {len(self._frames)} listed frames have no "
                    f"-meta.mat, first {self._data / missing[0]}-meta.mat"
                )
        self._model_seed = int(model_seed)
        self._num_model_points = num_model_points
        self._points: list[np.ndarray] | None = None
        self._spacing: list[float] | None = None
        self._models: dict | None = None

    def __len__(self) -> int:
        return len(self._frames)

    @property
    def frames(self) -> list[str]:
        """The ``"VVVV/FFFFFF"`` id of every record, in order."""
        return list(self._frames)

    def _load_points(self) -> list[np.ndarray]:
        if self._points is None:
            pts = [read_points(self.root / "models" / n / "points.xyz") for n in self.class_names]
            self._spacing = [_point_spacing(p) for p in pts]
            self._points = pts
        return self._points

    @property
    def models(self) -> dict:
        """dict(names, points [C, P, 3] m, symmetric [C], diameter [C] m, meshes = None each)."""
        if self._models is None:
            pts = self._load_points()
            sym = set(SYMMETRIC_SETS[self.symmetric_set])
            self._models = make_models(
                self.class_names,
                point_sets=pts,
                meshes=[None] * len(pts),
                symmetric=[n in sym for n in self.class_names],
                diameters=[diameter(p) for p in pts],
                num_points=self._num_model_points,
                seed=self._model_seed,
            )
        return self._models

    def __getitem__(self, i: int) -> dict:
        if not -len(self) <= i < len(self):
            raise IndexError(f"record {i} out of range for {len(self)} records")
        frame = self._frames[i]
        base = self._data / frame
        meta_path = pathlib.Path(f"{base}-meta.mat")
        meta = read_meta(meta_path)
        image = io.read_rgb(f"{base}-color.png")
        hw = image.shape[:2]
        depth = io.read_uint16_png(f"{base}-depth.png", scale=1.0 / meta["factor_depth"], shape=hw)
        label = io.read_label_png(f"{base}-label.png", shape=hw, what="label")
        K = meta["K"]
        points = self._load_points()
        assert self._spacing is not None

        labels, Rs, ts, boxes, masks, fracs = [], [], [], [], [], []
        for j, cls in enumerate(meta["cls_indexes"]):
            if not 1 <= cls <= len(self.class_names):
                raise DatasetError(
                    f"{meta_path}: field 'cls_indexes' entry {j} is {cls}, expected "
                    f"1..{len(self.class_names)} (classes.txt)"
                )
            mask = label == cls
            cols, rows = np.flatnonzero(mask.any(0)), np.flatnonzero(mask.any(1))
            if len(cols) == 0:
                continue
            R, t = meta["poses"][j][:, :3], meta["poses"][j][:, 3]
            cam = points[cls - 1] @ R.T + t
            visible = np.count_nonzero(mask)
            frac = visible / _full_area(cam, K, mask, self._spacing[cls - 1])
            if frac < self.min_visib_fract:
                continue
            if self.box == "visible":
                boxes.append([cols[0], rows[0], cols[-1], rows[-1]])
            else:
                uvw = cam @ K.T
                uv = uvw[:, :2] / uvw[:, 2:]
                boxes.append([*uv.min(0), *uv.max(0)])
            labels.append(cls - 1)
            Rs.append(R)
            ts.append(t)
            masks.append(mask)
            fracs.append(frac)
        n = len(labels)
        return dict(
            id=frame,
            image=image,
            depth=depth,
            K=K,
            labels=np.asarray(labels, dtype=np.int64).reshape(n),
            R=np.asarray(Rs, dtype=np.float64).reshape(n, 3, 3),
            t=np.asarray(ts, dtype=np.float64).reshape(n, 3),
            boxes=np.asarray(boxes, dtype=np.float64).reshape(n, 4),
            masks=np.asarray(masks, dtype=bool).reshape(n, *hw),
            visib_fract=np.asarray(fracs, dtype=np.float64).reshape(n),
        )
