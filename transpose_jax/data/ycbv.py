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

import logging
import pathlib
import re
from collections.abc import Sequence

import cv2
import numpy as np
import scipy.io

from transpose_jax.data import consistency, io
from transpose_jax.data.bop import check_rotation
from transpose_jax.data.io import BOX_SOURCES, DatasetError, PathLike
from transpose_jax.data.models import diameter, hull_points, make_models, read_points

log = logging.getLogger(__name__)

SYMMETRIC_SETS: dict[str, tuple[str, ...]] = {
    "ycbv": ("024_bowl", "036_wood_block", "051_large_clamp", "052_extra_large_clamp",
             "061_foam_brick"),
    # bop_toolkit dataset_params symmetric_obj_ids['ycbv'] = [1, 13, 14, 16, 18, 19, 20, 21]
    "bop": ("002_master_chef_can", "024_bowl", "025_mug", "036_wood_block", "040_large_marker",
            "051_large_clamp", "052_extra_large_clamp", "061_foam_brick"),
}  # fmt: skip
_FRAME = re.compile(r"^\d{4}/\d{6}$")
_META_FIELDS = ("poses", "cls_indexes", "intrinsic_matrix", "factor_depth")
# The YCB objects span 0.09-0.27 m (points.xyz diameters); over 2 m the points are not metres.
MAX_DIAMETER_M = 2.0
#: Fewest points a points.xyz may hold (YCB-Video's hold 2,620 or 2,621).
MIN_MODEL_POINTS = 100


def read_frame_list(path: PathLike) -> list[str]:
    """Frames of an ``image_sets/*.txt`` list (``"0048/000001"`` per line; blank lines skipped)."""
    path = pathlib.Path(path)
    frames = []
    for n, line in enumerate(io.read_text(path, "frame list").splitlines(), start=1):
        line = line.strip()
        if not line:
            continue
        if not _FRAME.match(line):
            raise DatasetError(f"{path}: line {n} is {line!r}, expected VVVV/FFFFFF")
        frames.append(line)
    return frames


def read_classes(path: PathLike) -> list[str]:
    """Class names from ``classes.txt`` (line i = YCB-Video class index i, 1-based; blank lines
    may only end the file).

    Raises:
      DatasetError: a missing or empty file, a blank line before a name (every later class
        would shift by one), a name on two lines; naming the file and the lines.
    """
    path = pathlib.Path(path)
    lines = [line.strip() for line in io.read_text(path, "classes file").splitlines()]
    while lines and not lines[-1]:
        lines.pop()
    if not lines:
        raise DatasetError(f"{path}: classes file is empty")
    if "" in lines:
        raise DatasetError(
            f"{path}: line {lines.index('') + 1} is blank: line i names class index i, so a blank "
            "line shifts every class after it; remove it"
        )
    io.refuse_repeats(lines, source=path, what="class name")
    return lines


def read_meta(path: PathLike) -> dict[str, np.ndarray]:
    """Load and validate a ``-meta.mat``: poses [n, 3, 4], cls_indexes [n] (1-based), K, factor.

    Raises:
      DatasetError: missing/malformed file, a missing field, fields of the wrong shape, a
        ``cls_indexes`` entry that is not an integer, a pose with non-finite values or whose
        ``poses[:, :3, j]`` is no rotation (:func:`bop.check_rotation`), or an
        ``intrinsic_matrix`` that is no camera matrix (:func:`io.check_camera_matrix`).
    """
    path = pathlib.Path(path)
    mat = _load_mat(path, _META_FIELDS)
    cls = _cls_indexes(mat, path)
    n = cls.size
    try:
        poses = np.asarray(mat["poses"], dtype=np.float64)
    except (TypeError, ValueError):
        raise DatasetError(f"{path}: field 'poses' is not numeric") from None
    if poses.ndim == 2 and n == 1:
        poses = poses[..., None]
    if poses.shape != (3, 4, n):
        raise DatasetError(
            f"{path}: field 'poses' has shape {poses.shape}, expected (3, 4, {n}) for "
            f"{n} cls_indexes"
        )
    poses = np.moveaxis(poses, -1, 0)
    for j, pose in enumerate(poses):
        io.as_array(pose, (3, 4), file=path, field="poses", where=f"entry {j}")  # finite
        check_rotation(pose[:, :3], file=path, where=f"entry {j}", field="poses",
                       layout=f"R = poses[:, :3, {j}]")  # fmt: skip
    K = io.as_array(mat["intrinsic_matrix"], (3, 3), file=path, field="intrinsic_matrix")
    K = io.check_camera_matrix(K, file=path, field="intrinsic_matrix")
    factor = io.as_array(mat["factor_depth"], (1,), file=path, field="factor_depth")[0]
    if factor <= 0:
        raise DatasetError(f"{path}: field 'factor_depth' is {factor}, expected > 0")
    return dict(poses=poses, cls_indexes=cls, K=K, factor_depth=factor)


def _load_mat(path: pathlib.Path, fields: Sequence[str]) -> dict:
    """The ``fields`` of a ``.mat`` file, each required. scipy stops reading once it has them
    all, so fields stored before the [480, 640, 3] ``vertmap`` (``cls_indexes``,
    ``factor_depth``, ``intrinsic_matrix``) read in ~0.2 ms, ``poses`` (after it) in ~4 ms."""
    if not path.is_file():
        raise DatasetError(f"{path}: meta file not found")
    try:
        mat = scipy.io.loadmat(path, variable_names=list(fields))  # skips the vertmap
    except Exception as e:  # scipy raises ValueError, TypeError, MatReadError, ... on bad files
        raise DatasetError(f"{path}: malformed .mat file ({type(e).__name__}: {e})") from None
    for field in fields:
        if field not in mat:
            found = sorted(k for k in mat if not k.startswith("__"))
            raise DatasetError(
                f"{path}: missing field {field!r} (of the fields read, it holds {found}; a copy "
                "cut short loses its last fields)"
            )
    return mat


def _cls_indexes(mat: dict, path: pathlib.Path) -> np.ndarray:
    """``cls_indexes`` as ``int64 [n]``: integers, stored as doubles by MATLAB (not truncated)."""
    values = np.asarray(mat["cls_indexes"]).reshape(-1).tolist()
    ints = [io.as_int(v, file=path, field="cls_indexes", where=f"entry {j}")
            for j, v in enumerate(values)]  # fmt: skip
    for j, v in enumerate(ints):
        if v in ints[:j]:  # -label.png cannot tell two instances of one class apart
            raise DatasetError(
                f"{path}: field 'cls_indexes' lists class {v} twice (entries {ints.index(v)} and "
                f"{j}): -label.png gives each class one mask, so YCB-Video frames hold one "
                "instance of each"
            )
    return np.array(ints, dtype=np.int64).reshape(len(ints))


def _label_path(meta_path: pathlib.Path) -> str:
    """The ``-label.png`` beside a frame's ``-meta.mat``."""
    return f"{str(meta_path)[: -len('-meta.mat')]}-label.png"


def _label_classes(label: np.ndarray, cls_indexes: np.ndarray, meta_path: pathlib.Path) -> set[int]:
    """The class values ``-label.png`` shows (0, the background, aside), each of which
    ``cls_indexes`` must list: an object without a pose there would leave the targets unseen.

    Raises:
      DatasetError: naming the label file, the values it shows unlisted and the meta file's
        ``cls_indexes`` (a 0-based list reads every object as another class).
    """
    present = set(np.flatnonzero(np.bincount(label.ravel())).tolist()) - {0}
    unlisted = sorted(present - set(cls_indexes.tolist()))
    if unlisted:
        raise DatasetError(
            f"{_label_path(meta_path)}: shows class values {unlisted}, which {meta_path} field "
            f"'cls_indexes' {cls_indexes.tolist()} does not list: those objects have no pose "
            "(cls_indexes are 1-based, the label's own values)"
        )
    return present


def _full_area(points_cam: np.ndarray, K: np.ndarray, mask: np.ndarray, spacing: float) -> int:
    """Pixels of an object's full (amodal) silhouette united with its visible ``mask [H, W]``.

    The silhouette is approximated from the posed model points: they are splatted at their pixels
    and closed with a disc as wide as the model's point spacing at the object's depth, which
    bridges the gaps between neighbouring surface points. Work is confined to the points' box.
    As BOP's ``px_count_all`` (bop_toolkit ``calc_gt_info.py`` renders on a canvas of three
    times the image's width and height, the image in its middle), the silhouette counts beyond
    the image border, up to one image width and height on each side: a truncated object is
    partly invisible.
    """
    h, w = mask.shape
    visible = int(np.count_nonzero(mask))
    z = points_cam[:, 2]
    front = z > 1e-6
    if not front.any():
        return visible
    uvw = points_cam[front] @ K.T
    uv = np.round(uvw[:, :2] / uvw[:, 2:])
    uv = uv[(uv[:, 0] >= -w) & (uv[:, 0] < 2 * w) & (uv[:, 1] >= -h) & (uv[:, 1] < 2 * h)]
    if len(uv) == 0:
        return visible
    uv = uv.astype(np.int64)
    radius = max(1, int(np.ceil(spacing * K[0, 0] / np.median(z[front]))))
    (x0, y0), (x1, y1) = uv.min(0), uv.max(0)
    pad = 2 * radius + 1
    canvas = np.zeros((y1 - y0 + 1 + 2 * pad, x1 - x0 + 1 + 2 * pad), np.uint8)
    canvas[uv[:, 1] - y0 + pad, uv[:, 0] - x0 + pad] = 1
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
    sil = cv2.morphologyEx(canvas, cv2.MORPH_CLOSE, disc)[pad:-pad, pad:-pad].astype(bool)
    # The visible mask overlaps the silhouette only inside the image.
    u0, v0, u1, v1 = max(x0, 0), max(y0, 0), min(x1, w - 1), min(y1, h - 1)
    overlap = 0
    if u0 <= u1 and v0 <= v1:
        inside = sil[v0 - y0 : v1 - y0 + 1, u0 - x0 : u1 - x0 + 1]
        overlap = np.count_nonzero(inside & mask[v0 : v1 + 1, u0 : u1 + 1])
    return int(np.count_nonzero(sil) + visible - overlap)


def _check_units(path: pathlib.Path, diameter_m: float) -> None:
    """points.xyz is in metres: a model wider than :data:`MAX_DIAMETER_M` is in another unit."""
    if diameter_m > MAX_DIAMETER_M:
        raise DatasetError(
            f"{path}: the model points span {diameter_m:.4g} m (diameter), over "
            f"{MAX_DIAMETER_M:g} m: YCB-Video points.xyz are in metres, and these look like "
            f"millimetres (read as mm the object would span {diameter_m / 1000:.4g} m); divide "
            "them by 1000"
        )


def _check_distance(
    meta_path: pathlib.Path, j: int, t: np.ndarray, diameter_m: float, points_path: pathlib.Path
) -> None:
    """A pose must put the model's origin farther from the camera than a quarter of the object's
    diameter (nearer, the camera would sit inside the object), as BOP's ``cam_t_m2c`` check."""
    distance = float(np.linalg.norm(t))
    if distance < 0.25 * diameter_m:
        raise DatasetError(
            f"{meta_path}: field 'poses' entry {j} puts the object {distance:.4g} m from the "
            f"camera, less than a quarter of its diameter ({diameter_m:.4g} m, {points_path}): "
            "poses and points.xyz are both in metres in YCB-Video (model points in millimetres "
            "read 1000 times too large)"
        )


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
    As BOP's visib_fract, the silhouette counts beyond the image border (see :func:`_full_area`),
    so a truncated object is partly invisible. Objects with no visible pixel are not targets; the
    record's ``hidden`` (labels [h], R [h, 3, 3], t [h, 3] m) carries them for the evaluation,
    which scores them as the toolbox does (none with ``min_visib_fract > 0``).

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
    Raises:
      DatasetError: ``symmetric``, ``box`` or ``min_visib_fract`` (not a finite number) of
        another value, naming its ``config.data`` key; a missing data folder, classes file or
        listed frame, a classes.txt with a blank line before a name or a name twice; per
        record, the files' and fields' errors of :func:`read_meta` and
        :mod:`transpose_jax.data.io` (a label that is a JPEG), a ``cls_indexes`` entry outside
        classes.txt or listed twice, label pixels of a class ``cls_indexes`` does not list, a
        pose nearer than a quarter of the object's diameter or whose model's image does not
        hold its label pixels (poses in mm, classes.txt in another order; a rotation written
        transposed, :func:`consistency.mask_outside`), a principal point
        outside the image, a ``factor_depth`` that puts every object's depth a factor of 3 or
        more off its pose, points.xyz not in metres or of fewer than
        :data:`MIN_MODEL_POINTS` points.
    """

    #: Poses here are in the models' own frame (points.xyz), not BOP ycbv's, whose models are
    #: recentred on their bounding boxes (4–5 mm away on the cracker box and the chef can): a
    #: BOP-toolkit results file of them would be scored against the wrong model frame.
    bop_model_frame = False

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
        self.min_visib_fract = io.min_visible_fraction(min_visib_fract)
        if symmetric not in SYMMETRIC_SETS:
            raise DatasetError(
                f"symmetric={symmetric!r} (config.data.symmetric): expected one of "
                f"{tuple(SYMMETRIC_SETS)}"
            )
        if box not in BOX_SOURCES:
            raise DatasetError(f"box={box!r} (config.data.box): expected one of {BOX_SOURCES}")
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
            found = [p for p in self._data.glob("*/*-meta.mat")]
            self._frames = sorted(
                f
                for f in (f"{p.parent.name}/{p.name[: -len('-meta.mat')]}" for p in found)
                if _FRAME.match(f)
            )
            if len(self._frames) < len(found):
                odd = sorted(str(p.relative_to(self._data)) for p in found
                             if not _FRAME.match(f"{p.parent.name}/{p.name[:-9]}"))  # fmt: skip
                log.warning("%s: %d -meta.mat files are not named VVVV/FFFFFF-meta.mat and are "
                            "left out (first %s: a copied folder, a macOS ._ file?)", self._data,
                            len(odd), odd[0])  # fmt: skip
        else:
            source = frames if isinstance(frames, str | pathlib.Path) else "frames"
            if isinstance(frames, str | pathlib.Path):
                frames = read_frame_list(frames)
            self._frames = list(frames)
            io.refuse_repeats(self._frames, source=source, what="frame")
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
        self._hulls: list[np.ndarray] = []
        self._target_counts: np.ndarray | None = None
        self._diameters: list[float] | None = None
        self._models: dict | None = None

    def __len__(self) -> int:
        return len(self._frames)

    @property
    def frames(self) -> list[str]:
        """The ``"VVVV/FFFFFF"`` id of every record, in order."""
        return list(self._frames)

    def _points_path(self, c: int) -> pathlib.Path:
        return self.root / "models" / self.class_names[c] / "points.xyz"

    def _load_points(self) -> list[np.ndarray]:
        """Every class's points.xyz (metres: :func:`_check_units`), their spacing and diameter."""
        if self._points is None:
            pts, diameters = [], []
            for c in range(len(self.class_names)):
                pts.append(read_points(self._points_path(c)))
                if len(pts[-1]) < MIN_MODEL_POINTS:
                    raise DatasetError(
                        f"{self._points_path(c)}: {len(pts[-1])} model points, fewer than "
                        f"{MIN_MODEL_POINTS}: every class keeps as many as the smallest file "
                        "holds (ADD, ADD-S and the losses average over them), and its diameter "
                        "(the 0.1·d threshold) is measured on them"
                    )
                diameters.append(diameter(pts[-1]))
                _check_units(self._points_path(c), diameters[-1])
            self._spacing = [_point_spacing(p) for p in pts]
            self._hulls = [hull_points(p) for p in pts]
            self._diameters = diameters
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
                diameters=self._diameters,
                num_points=self._num_model_points,
                seed=self._model_seed,
            )
        return self._models

    def _class_index(self, cls: int, j: int, meta_path: pathlib.Path) -> int:
        """The 0-based class of ``cls_indexes`` entry ``j`` (1-based, a line of classes.txt)."""
        if not 1 <= cls <= len(self.class_names):
            raise DatasetError(
                f"{meta_path}: field 'cls_indexes' entry {j} is {cls}, expected "
                f"1..{len(self.class_names)} (classes.txt)"
            )
        return int(cls) - 1

    def _targets(
        self, meta: dict, label: np.ndarray, meta_path: pathlib.Path
    ) -> list[tuple[int, np.ndarray, np.ndarray, float]]:
        """``(j, mask, points_cam, visib_fract)`` of each target object ``j`` of a frame."""
        points = self._load_points()
        assert self._spacing is not None and self._diameters is not None
        targets = []
        for j, cls in enumerate(meta["cls_indexes"]):
            c = self._class_index(cls, j, meta_path)
            R, t = meta["poses"][j][:, :3], meta["poses"][j][:, 3]
            _check_distance(meta_path, j, t, self._diameters[c], self._points_path(c))
            mask = label == cls
            visible = np.count_nonzero(mask)
            if visible == 0:
                continue
            self._check_mask_in_model(mask, c, j, R, t, meta, meta_path)
            cam = points[c] @ R.T + t
            frac = visible / _full_area(cam, meta["K"], mask, self._spacing[c])
            if frac < self.min_visib_fract:
                continue
            targets.append((j, mask, cam, frac))
        return targets

    def _check_mask_in_model(
        self, mask: np.ndarray, c: int, j: int, R: np.ndarray, t: np.ndarray, meta: dict,
        meta_path: pathlib.Path,
    ) -> None:  # fmt: skip
        """A class's pixels in ``-label.png`` lie inside its model's image at its pose (the
        posed points.xyz hull through ``intrinsic_matrix``, to
        :func:`consistency.box_slack`): a pose in millimetres reads the object 1000 times too
        far (its image a dot), a ``classes.txt`` in another order poses another model there;
        and no more than :data:`consistency.MASK_OUTSIDE` of them lie outside the model's image
        itself (:func:`consistency.mask_outside`): a rotation written transposed.

        Raises:
          DatasetError: naming the label and meta files, the class and the ``poses`` entry.
        """
        extent = consistency.projected_extent(self._hulls[c], R, t, meta["K"], near=1e-3)
        cols, rows = np.flatnonzero(mask.any(0)), np.flatnonzero(mask.any(1))
        box = np.array([cols[0], rows[0], cols[-1], rows[-1]], float)
        if extent is None or consistency.beyond(box, extent):
            spans = "spans x {:.1f}..{:.1f}, y {:.1f}..{:.1f}"
            where = (
                "reaches behind the camera"
                if extent is None
                else spans.format(*extent[[0, 2, 1, 3]])
            )
            raise DatasetError(
                f"{_label_path(meta_path)}: the pixels of class {meta['cls_indexes'][j]} "
                f"({self.class_names[c]}) span x {box[0]:g}..{box[2]:g}, y {box[1]:g}..{box[3]:g}, "
                f"outside its model's image at its pose ({meta_path} field 'poses' entry {j}, "
                f"t = {np.round(t, 4).tolist()} m, through intrinsic_matrix: the model {where}): "
                "poses are in metres in YCB-Video (millimetres read 1000 times too far), or "
                "classes.txt is not in the dataset's order (line i = class index i), or the "
                "intrinsic_matrix is of another image size"
            )
        outside = consistency.mask_outside(mask, self._hulls[c], R, t, meta["K"], near=1e-3)
        if outside is not None and outside[0] > consistency.MASK_OUTSIDE:
            raise DatasetError(
                f"{_label_path(meta_path)}: {outside[0]:.0%} of the pixels of class "
                f"{meta['cls_indexes'][j]} ({self.class_names[c]}) lie over {outside[1]:.0f} px "
                f"outside its model's image at its pose ({meta_path} field 'poses' entry {j}, "
                "its rotation through intrinsic_matrix), though their box lies within the "
                "model's extent: the rotation written transposed (column by column, or the "
                "camera-to-model one), or the pose is another object's"
            )

    def target_counts(self) -> np.ndarray:
        """Target objects per class over every record (``int64 [C]``, class ``c``'s count of
        ``ds[i]["labels"] == c``; counted at the first call, then kept), without decoding the
        colour or depth images.

        YCB-Video stores no per-object visibility, so this reads every frame's ``-label.png``
        (whether an object has a visible pixel) and the ``cls_indexes`` of its ``-meta.mat``
        (stored before the vertmap: 0.2 ms of the file's ~4 ms): ~1.7 ms a frame on the
        sample, ~3 minutes per 100,000 frames with the files in the page cache (a record takes
        ~20 ms). With ``min_visib_fract > 0`` it also reads the poses and model points and
        computes each visible object's ``visib_fract`` as the records do: ~8 ms a frame.

        Raises:
          DatasetError: as reading the records would, for a missing or malformed -meta.mat or
            -label.png, a ``cls_indexes`` entry outside classes.txt or a label class that
            ``cls_indexes`` does not list (with
            ``min_visib_fract > 0`` also for the other meta fields and the model points).
        """
        if self._target_counts is None:  # the split's files do not change while it is read
            self._target_counts = self._count_targets()
        return self._target_counts.copy()

    def _count_targets(self) -> np.ndarray:
        counts, hidden = np.zeros(len(self.class_names), np.int64), 0
        for frame in self._frames:
            base = self._data / frame
            meta_path = pathlib.Path(f"{base}-meta.mat")
            label = io.read_label_png(f"{base}-label.png", shape=None, what="label")
            cls_indexes = _cls_indexes(_load_mat(meta_path, ("cls_indexes",)), meta_path)
            classes = [self._class_index(cls, j, meta_path) for j, cls in enumerate(cls_indexes)]
            present = _label_classes(label, cls_indexes, meta_path)
            shown = [int(cls) in present for cls in cls_indexes]
            hidden += shown.count(False)
            if self.min_visib_fract > 0:
                for j, *_ in self._targets(read_meta(meta_path), label, meta_path):
                    counts[classes[j]] += 1
                continue
            # Every visible object is a target: its visib_fract is > 0.
            for c, seen in zip(classes, shown, strict=True):
                counts[c] += seen
        if hidden:
            log.warning("%s: %d objects that -meta.mat lists (cls_indexes) have no pixel in their "
                        "frame's -label.png: no box, so not training targets (bin/evaluate scores "
                        "them as the YCB-Video toolbox does)", self._data, hidden)  # fmt: skip
        return counts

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
        consistency.check_principal_point(K, hw, file=meta_path, field="intrinsic_matrix")

        labels, Rs, ts, boxes, masks, fracs = [], [], [], [], [], []
        targets = self._targets(meta, label, meta_path)  # checks cls_indexes against classes.txt
        _label_classes(label, meta["cls_indexes"], meta_path)
        self._check_depth(depth, targets, meta, meta_path)
        for j, mask, cam, frac in targets:
            if self.box == "visible":
                cols, rows = np.flatnonzero(mask.any(0)), np.flatnonzero(mask.any(1))
                boxes.append([cols[0], rows[0], cols[-1], rows[-1]])
            else:
                uvw = cam @ K.T
                uv = uvw[:, :2] / uvw[:, 2:]
                boxes.append([*uv.min(0), *uv.max(0)])
            labels.append(meta["cls_indexes"][j] - 1)
            Rs.append(meta["poses"][j][:, :3])
            ts.append(meta["poses"][j][:, 3])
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
            hidden=self._hidden(meta, label, meta_path, {j for j, *_ in targets}),
        )

    def _check_depth(
        self, depth: np.ndarray, targets: list, meta: dict, meta_path: pathlib.Path
    ) -> None:
        """The depth PNG divided by ``factor_depth`` puts the frame's objects about where their
        poses do (:func:`consistency.depth_ratios` over their masks): a ``factor_depth`` of 1000
        for 10000 reads every depth 10 times too far.

        Raises:
          DatasetError: naming the meta file's ``factor_depth``, each object's median depth /
            t_z and the factor that would agree.
        """
        assert self._diameters is not None
        samples = [
            (depth[mask], float(meta["poses"][j][2, 3]),
             self._diameters[self._class_index(meta["cls_indexes"][j], j, meta_path)])
            for j, mask, _, _ in targets
        ]  # fmt: skip
        ratios = consistency.depth_ratios(samples, 0.5)
        if ratios:
            ratio = float(np.median(ratios))
            raise DatasetError(
                f"{meta_path}: field 'factor_depth' = {meta['factor_depth']:g} disagrees with the "
                "poses: the median depth inside the objects' label masks is "
                f"{', '.join(f'{r:.3g}' for r in ratios)} times their distance (poses' t_z; "
                f"expected about 1 for at least one of the {len(ratios)} objects with valid "
                f"depth): factor_depth is depth PNG units per metre (10000 in YCB-Video); about "
                f"{meta['factor_depth'] * ratio:.3g} would agree (or the depth PNG is not this "
                f"frame's){consistency.units_hint(ratio, unit='metres', poses='poses')}"
            )

    def _hidden(
        self, meta: dict, label: np.ndarray, meta_path: pathlib.Path, targets: set[int]
    ) -> dict[str, np.ndarray]:
        """The frame's objects that ``-meta.mat`` lists but ``-label.png`` shows no pixel of
        (``labels``, ``R``, ``t`` m): never targets (no box), but the YCB-Video toolbox scores
        them, a miss unless their class is detected. None with ``min_visib_fract > 0``."""
        hidden = [
            j for j, cls in enumerate(meta["cls_indexes"])
            if j not in targets and self.min_visib_fract <= 0 and not (label == cls).any()
        ]  # fmt: skip
        poses = [meta["poses"][j] for j in hidden]
        if hidden:  # scored, so checked as the targets' are
            self._load_points()
            assert self._diameters is not None
            for j in hidden:
                c = self._class_index(meta["cls_indexes"][j], j, meta_path)
                _check_distance(meta_path, j, meta["poses"][j][:, 3], self._diameters[c],
                                self._points_path(c))  # fmt: skip
        return dict(
            labels=np.asarray(
                [self._class_index(meta["cls_indexes"][j], j, meta_path) for j in hidden], np.int64
            ),
            R=np.asarray([p[:, :3] for p in poses], np.float64).reshape(-1, 3, 3),
            t=np.asarray([p[:, 3] for p in poses], np.float64).reshape(-1, 3),
        )
