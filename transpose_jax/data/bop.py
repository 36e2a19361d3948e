"""Reader for the BOP layout (YCB-V, LM-O, T-LESS, … and the synthetic generator's output).

Layout (Hodaň et al., BOP: Benchmark for 6D Object Pose Estimation, https://bop.felk.cvut.cz)::

    root/models/obj_XXXXXX.ply          mm
    root/models/models_info.json        {"<obj_id>": {"diameter": mm, "symmetries_discrete": [...],
                                                      "symmetries_continuous": [...], ...}}
    root/<split>/<scene:06d>/scene_camera.json   {"<im_id>": {"cam_K": [9], "depth_scale": s}}
    root/<split>/<scene:06d>/scene_gt.json       {"<im_id>": [{"obj_id", "cam_R_m2c": [9],
                                                               "cam_t_m2c": [3] mm}]}
    root/<split>/<scene:06d>/scene_gt_info.json  {"<im_id>": [{"bbox_obj", "bbox_visib":
                                                               [x, y, w, h], "visib_fract"}]}
    root/<split>/<scene:06d>/rgb/<im:06d>.png|jpg (or gray/<im:06d>.tif: ITODD),
                              depth/<im:06d>.png|tif (uint16; × depth_scale = mm; a scene
                                  without depth/ is RGB-only: depth 0, no depth_scale needed),
                              mask_visib/<im:06d>_<gt:06d>.png
    root/test_targets_bop19.json        [{"scene_id", "im_id", "obj_id", "inst_count"}] (optional)
    root/keyframe.txt                   YCB-Video's test keyframes, "0048/000001" a line (optional)

Everything comes out in metres, as the records of DESIGN.md (see :class:`BOPDataset`).
"""

from __future__ import annotations

import logging
import pathlib
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from transpose_jax.data import consistency, io
from transpose_jax.data.consistency import BOX_MARGIN
from transpose_jax.data.io import BOX_SOURCES, DatasetError, PathLike
from transpose_jax.data.models import hull_points, load_mesh, make_models

log = logging.getLogger(__name__)

#: Largest deviation of ``cam_R_m2c`` from a rotation (``|R Rᵀ − I|``, ``|det R − 1|``).
ROTATION_TOLERANCE = 1e-3
#: The three per-scene files, each an object keyed by image id.
SCENE_FILES = ("camera", "gt", "gt_info")
#: Largest ``visib_fract`` accepted: a fraction, with 1 % of slack for writers that estimate the
#: full silhouette's area (BOP's own is ``px_count_visib / px_count_all`` ≤ 1).
VISIB_FRACT_MAX = 1.01
#: Where a scene's images are, first found first: colour, then grey-scale (ITODD).
IMAGE_FOLDERS = ("rgb", "gray")
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".tif")


def read_frame_list(path: PathLike) -> dict[tuple[int, int], None]:
    """The images of a YCB-Video frame list (``image_sets/keyframe.txt``: the 2,949 test keyframes
    the YCB-Video protocol's tables score), one ``SSSS/NNNNNN`` (video / frame) a line, as BOP
    ycbv ``(scene_id, im_id)`` pairs: BOP's test scenes are the videos and its image ids their
    frame numbers (``0048/000001`` is scene 48, image 1). Every object of a listed image is a
    target.

    Raises:
      DatasetError: a missing file, or a line that is not two integers around a ``/``, naming the
        file and the line.
    """
    path = pathlib.Path(path)
    lines = io.read_text(path, "frame list").splitlines()
    pairs: dict[tuple[int, int], None] = {}
    for n, line in enumerate(lines, 1):
        text = line.strip()
        if not text:
            continue
        parts = text.split("/")
        if len(parts) != 2 or not all(p.isdecimal() for p in parts):
            raise DatasetError(
                f"{path}:{n}: {text!r} is not a YCB-Video frame 'SSSS/NNNNNN' (video/frame)"
            )
        pairs[(int(parts[0]), int(parts[1]))] = None
    return pairs


def read_target_objects(path: PathLike) -> dict[tuple[int, int], dict[int, int | None] | None]:
    """The images and objects of a BOP targets file (``test_targets_bop19.json``), or of a
    YCB-Video frame list (a ``.txt`` file: :func:`read_frame_list`).

    BOP lists ``{"scene_id", "im_id", "obj_id", "inst_count"}``: in image ``(scene_id, im_id)``
    the targets are the ``inst_count`` instances of ``obj_id`` that are at least 10 % visible,
    i.e. its ``inst_count`` most visible ones. An entry without ``obj_id`` (a plain
    ``{"scene_id", "im_id"}`` list) selects every object of its image, and one without
    ``inst_count`` every instance of its ``obj_id``.

    Returns:
      ``{(scene_id, im_id): {obj_id: inst_count, …}}``, the value None for an image whose every
      object is selected and the count None for every instance of that obj_id.
    Raises:
      DatasetError: not a list of objects; a missing or non-integer scene_id / im_id; a
        non-integer obj_id, an inst_count that is not an integer ≥ 1; the same (scene_id, im_id,
        obj_id) in two entries.
    """
    if pathlib.Path(path).suffix == ".txt":
        return read_frame_list(path)
    data = io.read_json(path)
    if not isinstance(data, list):
        raise DatasetError(
            f"{path}: expected a list of {{scene_id, im_id, obj_id, inst_count}} objects"
        )
    listed: dict[tuple[int, int], dict[int, int | None]] = {}
    whole: set[tuple[int, int]] = set()
    first: dict[tuple[int, int, int], int] = {}
    for i, e in enumerate(data):
        where = f"entry {i}"

        def field(key: str, e: Any = e, where: str = where) -> int:
            value = io.require(e, key, file=path, where=where)
            return io.as_int(value, file=path, field=key, where=where)

        pair = (field("scene_id"), field("im_id"))
        objects = listed.setdefault(pair, {})
        if "obj_id" not in e:
            whole.add(pair)
            continue
        obj_id = field("obj_id")
        count = field("inst_count") if "inst_count" in e else None
        if count is not None and count < 1:
            raise DatasetError(
                f"{path}: {where} field 'inst_count' is {count}, expected an integer ≥ 1 (the "
                "number of target instances of obj_id in the image)"
            )
        if (*pair, obj_id) in first:
            raise DatasetError(
                f"{path}: {where} repeats (scene_id, im_id, obj_id) = {(*pair, obj_id)} of entry "
                f"{first[(*pair, obj_id)]}; BOP lists each object of an image once, with its "
                "inst_count"
            )
        first[(*pair, obj_id)] = i
        objects[obj_id] = count
    return {pair: None if pair in whole else objects for pair, objects in listed.items()}


def read_targets(path: PathLike) -> list[tuple[int, int]]:
    """Image ids of a BOP targets file (``[{"scene_id", "im_id", …}]``; see
    :func:`read_target_objects`).

    Returns:
      Sorted unique ``(scene_id, im_id)`` pairs.
    """
    return sorted(read_target_objects(path))


def _image_pairs(image_ids: Iterable[Any]) -> set[tuple[int, int]]:
    """The ``(scene_id, im_id)`` pairs of the ``image_ids`` argument (``config.data.image_ids``).

    Raises:
      DatasetError: an entry that is not a pair of integers (a flat list ``[0, 1]`` of image ids,
        a string), naming ``config.data.image_ids`` and the entry.
    """
    pairs = set()
    for n, entry in enumerate(image_ids):
        pair = None
        is_pair = isinstance(entry, Sequence | np.ndarray) and not isinstance(entry, str | bytes)
        if is_pair and len(entry) == 2:
            try:
                pair = tuple(
                    io.as_int(v, file="config.data.image_ids", field=k, where=f"entry {n}")
                    for v, k in zip(entry, ("scene_id", "im_id"), strict=True)
                )
            except DatasetError:
                pair = None
        if pair is None:
            raise DatasetError(
                f"image_ids (config.data.image_ids): entry {n} is {entry!r}, expected a "
                "(scene_id, im_id) pair of integers; give pairs such as ((1, 0), (1, 3)), the "
                "path of a BOP targets JSON (test_targets_bop19.json) or of a YCB-Video frame "
                "list (keyframe.txt)"
            )
        pairs.add(pair)
    return pairs


def _ids(values: Any, key: str) -> list[int]:
    """The integer ids of the argument ``key`` (``scenes``, ``obj_ids``, …; ``config.data.<key>``).

    Raises:
      DatasetError: not a list, or an entry that is not an integer, naming ``config.data.<key>``.
    """
    if isinstance(values, str | bytes) or not isinstance(values, Iterable):
        raise DatasetError(
            f"{key} (config.data.{key}) = {values!r}: expected a list of integer ids"
        )
    return [
        io.as_int(v, file=f"config.data.{key}", field=key, where=f"entry {n}")
        for n, v in enumerate(values)
    ]


def check_rotation(
    R: np.ndarray,
    *,
    file: PathLike,
    where: str,
    field: str = "cam_R_m2c",
    layout: str = "9 numbers, row-major",
) -> None:
    """``R`` (``[3, 3]``, finite: BOP ``cam_R_m2c``, YCB-Video ``poses``) must be a rotation:
    ``R Rᵀ = I`` and ``det R = +1`` to 1e-3, which JSON's decimal rounding of a true rotation
    stays well inside (BOP writes ≥ 8 significant digits). ``layout`` (how the file stores ``R``)
    ends the message."""
    orthogonality = float(np.abs(R @ R.T - np.eye(3)).max())
    det = float(np.linalg.det(R))
    if orthogonality > ROTATION_TOLERANCE or abs(det - 1.0) > ROTATION_TOLERANCE:
        hint = " (a reflection: det -1)" if abs(det + 1.0) <= ROTATION_TOLERANCE else ""
        raise DatasetError(
            f"{file}: {where} field {field!r} is not a rotation matrix{hint}: "
            f"max |R Rᵀ - I| = {orthogonality:.3g}, det R = {det:.6g} (expected 0 and 1 within "
            f"{ROTATION_TOLERANCE:g}; {layout})"
        )


def _check_translation(t_mm: np.ndarray, diameter_mm: float, *, file: PathLike, where: str) -> None:
    """``cam_t_m2c`` (mm) must put the model's origin farther from the camera than a quarter of
    the object's diameter: nearer, the camera would sit inside the object. A translation written
    in metres (1000 times too small) fails this unless the object lies over diameter/4 metres
    away (25 m for a 100 mm object)."""
    distance = float(np.linalg.norm(t_mm))
    if distance < 0.25 * diameter_mm:
        raise DatasetError(
            f"{file}: {where} field 'cam_t_m2c' = {np.round(t_mm, 6).tolist()} puts the object "
            f"{distance:.4g} mm from the camera, less than a quarter of its diameter "
            f"({diameter_mm:.4g} mm, models_info.json): cam_t_m2c is in mm in BOP (a "
            "translation in metres reads 1000 times too small)"
        )


def check_units(
    path: pathlib.Path, vertices: np.ndarray, diameter_m: float, info_path: pathlib.Path
) -> None:
    """A model's bounding-box diagonal lies between its diameter and √3 times it; far outside
    that, the PLY is not in the millimetres BOP prescribes (or models_info.json disagrees)."""
    diagonal = float(np.linalg.norm(vertices.max(0) - vertices.min(0)))
    if not 0.5 * diameter_m <= diagonal <= 3.0 * diameter_m:
        raise DatasetError(
            f"{path}: the model spans {diagonal * 1000:.4g} mm (bounding-box diagonal, read as "
            f"mm) but {info_path} gives diameter {diameter_m * 1000:.4g} mm: BOP models are in "
            "millimetres (a model in metres reads 1000 times too small)"
        )


#: A ``models_info.json`` diameter under this (mm) is refused: no object is that small, a
#: dataset written in metres instead of BOP's millimetres is (a 78 mm fruit reads 0.078).
MIN_DIAMETER_MM = 1.0
#: Under this (mm) a diameter is warned about: centimetres read as millimetres, or a real
#: object smaller than a fingertip.
SMALL_DIAMETER_MM = 10.0


def model_diameter_mm(info: Mapping[int, Any], obj_id: int, info_path: PathLike) -> float:
    """The ``diameter`` of ``obj_id`` in a models_info.json read as ``info`` (mm, finite, > 0).

    Raises:
      DatasetError: naming ``info_path`` and the obj_id: no diameter, a non-number, one ≤ 0 or
        under MIN_DIAMETER_MM (a dataset written in metres); under SMALL_DIAMETER_MM it warns.
    """
    where = f"obj_id {obj_id}"
    value = io.require(info[obj_id], "diameter", file=info_path, where=where)
    d = io.as_float(value, file=info_path, field="diameter", where=where)
    if d <= 0:
        raise DatasetError(f"{info_path}: {where} field 'diameter' is {d:g}, expected > 0 (mm)")
    if d < MIN_DIAMETER_MM:
        raise DatasetError(
            f"{info_path}: {where} field 'diameter' is {d:.4g} mm, an object under "
            f"{MIN_DIAMETER_MM:g} mm across: BOP's models_info.json, models and "
            "cam_t_m2c are in millimetres (a dataset written in metres reads 1000 times "
            "too small: multiply all three by 1000)"
        )
    if d < SMALL_DIAMETER_MM:
        log.warning(
            "%s: %s field 'diameter' is %.4g mm, an object under %g mm across: if the "
            "dataset is written in centimetres, BOP's millimetres are 10 times that "
            "(models_info.json, models and cam_t_m2c alike; ADD's 10 cm bound would "
            "score it 10 times too leniently)",
            info_path, where, d, SMALL_DIAMETER_MM,
        )  # fmt: skip
    return d


def read_models_info(models_dir: PathLike) -> tuple[pathlib.Path, dict[int, Any]]:
    """``models_dir/models_info.json`` as ``(its path, {obj_id: entry})``.

    Raises:
      DatasetError: the file is missing or unreadable, not an object, or has keys that are not
        decimal obj ids.
    """
    path = pathlib.Path(models_dir) / "models_info.json"
    info = io.read_json(path)
    if not isinstance(info, dict):
        raise DatasetError(f"{path}: expected an object keyed by obj_id")
    return path, io.int_keys(info, file=path, what="obj_id")


#: How the ``class_names`` argument is named in errors (its config key).
CLASS_NAMES = "class_names (config.data.class_names)"


def _read_class_names(path: pathlib.Path, obj_ids: Sequence[int]) -> list[str]:
    """The names of ``obj_ids`` in a ``classes.json`` (``{"<obj_id>": name}``, as
    :mod:`transpose_jax.data.synthetic` writes it); an obj_id it lacks is named ``obj_XXXXXX``,
    with a warning that lists them."""
    data = io.read_json(path)
    if not isinstance(data, dict):
        raise DatasetError(f'{path}: expected an object {{"<obj_id>": name}} (classes.json)')
    names = io.int_keys(data, file=path, what="obj_id")
    for o, name in names.items():
        if not isinstance(name, str):
            raise DatasetError(f"{path}: obj_id {o} has name {name!r}, expected a string")
    missing = [o for o in obj_ids if o not in names]
    if missing:
        log.warning("%s names no class for obj_ids %s: they are named obj_XXXXXX", path, missing)
    return [names.get(o, f"obj_{o:06d}") for o in obj_ids]


def resolve_class_names(
    class_names: Sequence[str] | PathLike | None, obj_ids: Sequence[int], root: pathlib.Path
) -> list[str]:
    """The ``class_names`` argument as one name per obj_id: a list as given, the path of a
    classes.json, or (None) ``root/classes.json`` when present, else ``obj_XXXXXX``.

    Raises:
      DatasetError: naming ``config.data.class_names``: a path that is not a file, entries that
        are not strings, a number of names other than the number of obj_ids; a malformed
        classes.json, naming it; two obj_ids of one name, naming where the names came from.
    """
    if class_names is None:
        path = root / "classes.json"
        if path.is_file():
            return _unique(_read_class_names(path, obj_ids), obj_ids, str(path))
        return [f"obj_{o:06d}" for o in obj_ids]
    if isinstance(class_names, str | pathlib.Path):
        if not pathlib.Path(class_names).is_file():
            raise DatasetError(
                f"{CLASS_NAMES} = {str(class_names)!r} is not a file: give a list of names, one "
                'per obj_id, or the path of a classes.json ({"<obj_id>": name, ...})'
            )
        return _unique(
            _read_class_names(pathlib.Path(class_names), obj_ids), obj_ids, str(class_names)
        )
    names = list(class_names) if isinstance(class_names, Iterable) else [class_names]
    for n, name in enumerate(names):
        if not isinstance(name, str):
            raise DatasetError(f"{CLASS_NAMES}: entry {n} is {name!r}, expected a string")
    if len(names) != len(obj_ids):
        raise DatasetError(
            f"{CLASS_NAMES} has {len(names)} names for the {len(obj_ids)} obj_ids {list(obj_ids)} "
            "(config.data.obj_ids; default every obj_id of models_info.json): give one name per "
            'obj_id in that order, or the path of a classes.json ({"<obj_id>": name, ...})'
        )
    return _unique(names, obj_ids, CLASS_NAMES)


def _unique(names: list[str], obj_ids: Sequence[int], source: str) -> list[str]:
    """``names`` if no two obj_ids share one (the per-class tables are keyed by name, where one
    class's row would hide the other's, and ``bin/predict`` reports classes by name); else a
    DatasetError naming ``source``."""
    seen: dict[str, int] = {}
    for o, name in zip(obj_ids, names, strict=True):
        if name in seen:
            raise DatasetError(
                f"{source}: obj_ids {seen[name]} and {o} are both named {name!r}: give each "
                "class a name of its own"
            )
        seen[name] = o
    return names


def _check_in_image(bbox: np.ndarray, hw: tuple[int, int], *, file: PathLike, where: str) -> None:
    """``bbox_visib`` ``[x, y, w, h]`` spans visible pixels, so it lies inside the image (to
    :data:`BOX_MARGIN`); a box written as ``[x1, y1, x2, y2]`` usually reaches past its
    right or bottom edge. (``bbox_obj`` may pass the border: a truncated object's amodal box.)"""
    x, y, w, h = bbox
    height, width = hw
    m = BOX_MARGIN
    if x < -m or y < -m or x + w > width + m or y + h > height + m:
        raise DatasetError(
            f"{file}: {where} field 'bbox_visib' = {np.round(bbox, 3).tolist()} spans x "
            f"{x:g}..{x + w:g}, y {y:g}..{y + h:g}, outside the {width}x{height} (WxH) image: "
            "bbox_visib is [x, y, w, h] of the visible pixels in BOP (a box written as "
            "[x1, y1, x2, y2] reads too large)"
        )


def _check_box_on_mask(
    bbox: np.ndarray, mask: np.ndarray, mask_path: pathlib.Path, *, file: PathLike, where: str
) -> None:
    """``bbox_visib`` is the extent of ``mask_visib`` (bop_toolkit's ``calc_2d_bbox`` of the same
    visible pixels: ``[x_min, y_min, x_max − x_min, y_max − y_min]``), to :data:`BOX_MARGIN`
    (which admits the ``+ 1`` of other writers). It catches what the image and reach checks let
    through: a box of another object or image, or one written as ``[x1, y1, x2, y2]`` near the
    image's top-left corner."""
    cols, rows = np.flatnonzero(mask.any(0)), np.flatnonzero(mask.any(1))
    extent = np.array([cols[0], rows[0], cols[-1] - cols[0], rows[-1] - rows[0]], float)
    if np.abs(np.asarray(bbox, float) - extent).max() > BOX_MARGIN:
        raise DatasetError(
            f"{file}: {where} field 'bbox_visib' = {np.round(bbox, 3).tolist()} is not the "
            f"extent of its mask {mask_path}, {extent.astype(int).tolist()} ([x, y, w, h] of "
            "its visible pixels, as bop_toolkit writes it): a box of another object or image, "
            "or one written as [x1, y1, x2, y2]"
        )


def _check_mask_in_model(
    mask: np.ndarray, hull_mm: np.ndarray, R: np.ndarray, t_mm: np.ndarray, K: np.ndarray,
    mask_path: pathlib.Path, *, file: PathLike, where: str,
) -> None:  # fmt: skip
    """``mask_visib`` lies inside the model's image at its pose (bop_toolkit renders it from that
    pose): no more than :data:`consistency.MASK_OUTSIDE` of its pixels outside
    (:func:`consistency.mask_outside`). It catches what the box checks let through: a
    ``cam_R_m2c`` written transposed (column-major, or the camera-to-model rotation) turns the
    object's image about its centre within much the same extent."""
    outside = consistency.mask_outside(mask, hull_mm, R, t_mm, K, near=1.0)
    if outside is not None and outside[0] > consistency.MASK_OUTSIDE:
        raise DatasetError(
            f"{mask_path}: {outside[0]:.0%} of the mask_visib PNG's pixels lie over "
            f"{outside[1]:.0f} px outside the model's image at its pose ({file} {where} fields "
            "'cam_R_m2c', 'cam_t_m2c' through cam_K), though its box lies within the model's "
            "extent: cam_R_m2c written transposed (column by column, or the camera-to-model "
            "rotation), or the mask or the pose is another object's"
        )


def _check_in_front(
    hull_mm: np.ndarray, R: np.ndarray, t_mm: np.ndarray, *, file: PathLike, where: str
) -> None:
    """An object with visible pixels has a part in front of the camera: some point of its model
    (``hull_mm``, the convex hull's vertices, mm) posed by ``x = R p + t`` has camera ``z > 0``.
    Wholly behind it, the pose is most likely the inverse one (camera to model, where BOP's
    ``cam_R_m2c`` / ``cam_t_m2c`` take model to camera) or ``t`` has its sign flipped; the
    projection checks that follow cannot tell (nothing behind the camera projects)."""
    front = float((hull_mm @ np.asarray(R).T + t_mm)[:, 2].max())
    if front <= 0.0:
        raise DatasetError(
            f"{file}: {where} fields 'cam_R_m2c', 'cam_t_m2c' (t = "
            f"{np.round(t_mm, 3).tolist()} mm) put the whole object behind the camera (its "
            f"front-most point at camera z = {front:.4g} mm), though it has visible pixels: BOP "
            "poses take model to camera (x_cam = R x_model + t); a camera-to-model pose needs "
            "inverting (R -> Rᵀ, t -> −Rᵀt)"
        )


def _check_box_reach(
    bbox: np.ndarray, extent: np.ndarray | None, *, file: PathLike, where: str
) -> None:
    """``bbox_visib`` spans visible pixels of the object, so it lies inside the model's image at
    its pose (``extent``, :func:`consistency.projected_extent`; None: not checked), to
    :func:`consistency.box_slack`. A box
    written as ``[x1, y1, x2, y2]`` reads ``x1 + x2`` as its right edge (``y1 + y2`` its
    bottom), which passes the model's image unless the object is near the image's left (top)
    edge."""
    if extent is None:
        return
    x, y, w, h = bbox
    if consistency.beyond(np.array([x, y, x + w, y + h], float), extent):
        u0, v0, u1, v1 = np.round(extent, 1).tolist()
        raise DatasetError(
            f"{file}: {where} field 'bbox_visib' = {np.round(bbox, 3).tolist()} spans x "
            f"{x:g}..{x + w:g}, y {y:g}..{y + h:g}, beyond the model's image at its pose (x "
            f"{u0:g}..{u1:g}, y {v0:g}..{v1:g}, cam_R_m2c and cam_t_m2c through cam_K): "
            "bbox_visib is [x, y, w, h] in BOP (a box written as [x1, y1, x2, y2] reads too "
            "large), or the pose or cam_K is another object's or image's"
        )


def _check_amodal_box(
    bbox: np.ndarray, extent: np.ndarray | None, hw: tuple[int, int], *, file: PathLike,
    where: str,
) -> None:  # fmt: skip
    """``bbox_obj`` is the model's image at its pose (bop_toolkit's ``calc_gt_info``: the
    extent of the projected model points, unclipped), so each of its edges lies within
    :func:`consistency.box_slack` of ``extent``'s (an edge at the image's border may stop
    there, as writers that clip the box do). It catches what depth and distance cannot:
    ``cam_t_m2c`` in centimetres (the object read 10 times too near, its image 10 times too
    large), a ``cam_K`` of another resolution or with cx and cy swapped. None: not checked."""
    if extent is None:
        return
    x, y, w, h = bbox
    box = np.array([x, y, x + w, y + h], float)
    m = consistency.box_slack(extent)
    height, width = hw
    clipped = np.array([x <= BOX_MARGIN, y <= BOX_MARGIN, x + w >= width - 1 - BOX_MARGIN,
                        y + h >= height - 1 - BOX_MARGIN])  # fmt: skip
    # a clipped edge may lie inside the extent, where the object runs past the border
    inside = np.where([True, True, False, False], box >= extent - m, box <= extent + m)
    off = (np.abs(box - extent) > m) & ~(clipped & inside)
    if off.any():
        u0, v0, u1, v1 = np.round(extent, 1).tolist()
        ratio = max(u1 - u0, v1 - v0) / max(w, h, 1e-9)
        raise DatasetError(
            f"{file}: {where} field 'bbox_obj' = {np.round(bbox, 3).tolist()} spans x "
            f"{x:g}..{x + w:g}, y {y:g}..{y + h:g}, but the model's image at its pose spans x "
            f"{u0:g}..{u1:g}, y {v0:g}..{v1:g} ({ratio:.3g} times as large; cam_R_m2c and "
            "cam_t_m2c through cam_K): cam_t_m2c is in mm in BOP (one in centimetres puts the "
            "object 10 times too near, its image 10 times too large), or cam_K is of another "
            "image size, or the box is [x1, y1, x2, y2] instead of [x, y, w, h]"
        )


def _check_depth_scale(
    samples: Sequence[tuple[np.ndarray, float, float]], depth_scale: float, in_masks: bool, *,
    file: PathLike, where: str,
) -> None:  # fmt: skip
    """The depth PNG, times ``depth_scale``, must put the image's objects about where their
    poses do. ``samples``: per target, its depths inside its visible region (m; 0 = invalid,
    left out), the depth of its model's centre (its bounding box's) at its pose and its
    diameter (m). Refused when every object with enough valid
    depth disagrees (:func:`consistency.depth_ratios`): fewer than half of the depths inside its
    visible mask (``in_masks``), or fewer than 10 % of those inside its ``bbox_visib`` (masks
    unread: background and occluders may fill most of the box), lie in its depth range widened
    by :data:`consistency.DEPTH_TOLERANCE` (a ``depth_scale`` of 1 for 0.1 moves every object's
    depth alike). The error gives each object's median depth / its centre's depth."""
    ratios = consistency.depth_ratios(samples, 0.5 if in_masks else 0.1)
    if ratios:
        region = "visible masks" if in_masks else "visible boxes (bbox_visib)"
        raise DatasetError(
            f"{file}: {where} field 'depth_scale' = {depth_scale:g} disagrees with the poses: "
            f"the median depth inside the objects' {region} is "
            f"{', '.join(f'{r:.3g}' for r in ratios)} times their distance (their models' "
            "centres at cam_R_m2c, cam_t_m2c; "
            f"expected about 1 for at least one of the {len(ratios)} objects with valid depth): "
            "depth_scale is mm per depth PNG unit (0.1 in BOP's YCB-V, 1 in LM); about "
            f"{depth_scale / float(np.median(ratios)):.3g} would agree (or the depth PNG is not "
            f"this image's){consistency.units_hint(float(np.median(ratios)))}"
        )


def listed_symmetries(entry: Mapping[str, Any], *, file: PathLike, where: str) -> bool:
    """Whether a models_info.json entry lists symmetries, its fields checked: BOP's
    ``symmetries_discrete`` is a list of 4x4 transforms (16 numbers each, row-major, mm),
    ``symmetries_continuous`` a list of ``{"axis": [3], "offset": [3]}``; a string or a
    malformed transform would otherwise count as a symmetry and score the object by ADD-S.

    Raises:
      DatasetError: naming ``file``, the entry and the field.
    """
    shapes = {"symmetries_discrete": None, "symmetries_continuous": ("axis", "offset")}
    found = False
    for field, keys in shapes.items():
        value = entry.get(field)
        if value is None:
            continue
        what = ("a list of 4x4 transforms (16 numbers each, row-major)" if keys is None
                else 'a list of {"axis": [x, y, z], "offset": [x, y, z]}')  # fmt: skip
        if not isinstance(value, list):
            raise DatasetError(f"{file}: {where} field {field!r} is {value!r}, expected {what}")
        for n, item in enumerate(value):
            at = f"{where} {field}[{n}]"
            if keys is None:
                T = io.as_array(item, (4, 4), file=file, field=f"{field}[{n}]", where=where)
                layout = "the upper-left 3x3 of a 4x4 transform, row-major"
                check_rotation(T[:3, :3], file=file, where=where, field=f"{field}[{n}]",
                               layout=layout)  # fmt: skip
                continue
            for key in keys:
                io.require_array(item, key, (3,), file=file, where=at)
            if not np.linalg.norm(np.asarray(item["axis"], float)) > 0:
                raise DatasetError(f"{file}: {at} field 'axis' is {item['axis']}, a zero vector")
        found = found or bool(value)
    return found


class BOPDataset:
    """A BOP split as a sequence of records.

    ``ds[i]`` -> dict(id="<split>/<scene:06d>/<im:06d>", image uint8 [H, W, 3] (RGB; a grey
    image of ``gray/`` repeated over the three channels), depth float32
    [H, W] m (0 = invalid), K float64 [3, 3], labels int64 [n] (class ids), R float64 [n, 3, 3],
    t float64 [n, 3] m (``x_cam = R x_model + t``), boxes float64 [n, 4] pixel xyxy
    (``[x, y, x + w, y + h]`` of BOP's ``bbox_visib`` or ``bbox_obj``), masks bool [n, H, W]
    (visible masks; absent with ``masks=False``), visib_fract float64 [n], hidden: dict(labels
    [h], R [h, 3, 3], t [h, 3] m) of the image's annotated objects of those classes that have no
    visible pixel, which the YCB-Video protocol scores; none with ``min_visib_fract > 0`` or in an
    image a BOP targets file lists obj_ids of).

    An object is a target when its ``obj_id`` is one of ``obj_ids``, its visib_fract is at least
    ``min_visib_fract`` and it has a visible pixel (BOP writes ``bbox_visib = -1`` for fully
    hidden objects, which are never targets); with a BOP targets file as ``image_ids``, also when
    the file lists its obj_id for its image, and as one of that obj_id's ``inst_count`` most
    visible instances there (:func:`read_target_objects`). An image with no objects is a valid
    record.

    Reading a record checks its annotations against each other, cheaply: ``visib_fract`` is a
    fraction, 0 exactly where ``bbox_visib`` is ``-1``; ``bbox_visib`` lies inside the image
    and inside the model's image at its pose (``cam_R_m2c``, ``cam_t_m2c`` through ``cam_K``,
    to :data:`consistency.BOX_SLACK`), and ``bbox_obj`` (where given) is that image (both
    catch boxes written as ``[x1, y1, x2, y2]``; the second a ``cam_t_m2c`` in centimetres or
    a ``cam_K`` of another image); the principal point lies inside the image; a target's
    mask_visib PNG is not blank, ``bbox_visib`` is its extent, and the mask lies inside the
    model's image at its pose (:func:`consistency.mask_outside`: a ``cam_R_m2c`` written
    transposed; read with ``masks`` only, and blind to objects that look alike in both poses);
    and the depth PNG times
    ``depth_scale`` agrees with the poses for at least one object (:func:`_check_depth_scale`:
    a ``depth_scale`` of 1 for 0.1 puts every object 10 times off). A model need not be
    centred on its origin.

    Args:
      root: the dataset folder (holding ``models/`` and the split folders).
      split: split folder name: ``test``, ``train_pbr``, ``train_real``, ``val``, …
      scenes: scene ids to read (default: every numeric folder of the split).
      image_ids: ``(scene_id, im_id)`` pairs, the path of a BOP targets JSON, or of a YCB-Video
        frame list (``keyframe.txt``, ``SSSS/NNNNNN`` lines), to restrict to; pairs and frame
        lists keep every object of their images, a targets JSON only its listed objects.
      min_visib_fract: smallest visible fraction of a target object.
      obj_ids: BOP object ids in class order (class ``c`` is ``obj_ids[c]``); default: every id
        in models_info.json, ascending. Objects of other ids are not targets.
      class_names: names aligned with ``obj_ids``, or the path of a ``classes.json``
        (``{"<obj_id>": name}``, written by :mod:`transpose_jax.data.synthetic`); default
        ``root/classes.json`` when present. An obj_id without a name is ``obj_XXXXXX``.
      symmetric_obj_ids: the object ids trained and scored as symmetric (``models["symmetric"]``);
        default: those with ``symmetries_discrete`` or ``symmetries_continuous`` in
        models_info.json.
      box: ``visible`` (``bbox_visib``, the default) or ``full`` (``bbox_obj``, amodal).
      num_model_points: points per class in ``models["points"]`` (uniform on the surface).
      model_seed: seed of that sampling.
      models_dir: the models folder inside ``root`` (``models``, ``models_eval``, …).
      masks: decode the ``mask_visib`` PNGs into ``masks``; False leaves them unread (the
        training and evaluation pipeline, which uses the boxes and ``visib_fract``).
    Raises:
      DatasetError: a missing folder or file, a malformed models_info.json (a key that is not an
        obj_id), a scene JSON keyed by other than image ids, an image id in one of a scene's
        three JSON files but not in the others, ``image_ids`` that are not (scene, image) pairs
        or a malformed targets file, a targets file whose ``inst_count`` of an obj_id exceeds
        the instances scene_gt.json annotates in that image (another dataset's or split's
        file), ``class_names`` of another length than ``obj_ids`` or a path
        that is not a classes.json, ``box`` not one of :data:`io.BOX_SOURCES`, non-integer or
        repeated ``obj_ids``; per record, a missing/corrupt image, a depth PNG of the wrong
        dtype or size, a scene JSON missing a field or with a non-numeric one (obj_id,
        visib_fract, depth_scale, diameter), ``cam_K`` not a camera matrix
        (:func:`io.check_camera_matrix`), ``cam_R_m2c`` not a rotation, ``cam_t_m2c`` nearer
        than a quarter of the object's diameter (metres, not mm), an obj_id absent from
        models_info.json, ``visib_fract`` outside [0, 1] or disagreeing with ``bbox_visib``,
        malformed ``symmetries_*`` (when :attr:`models` loads), a box outside the image or the
        model's image at its pose, a ``bbox_obj`` that is not that image, a blank mask_visib
        PNG of a target, a ``bbox_visib`` that is not its extent or a mask outside the model's
        image at its pose, a ``depth_scale`` that puts
        every object's depth a factor of 3 or more off its pose.
    """

    def __init__(
        self,
        root: PathLike,
        split: str,
        *,
        scenes: Iterable[int] | None = None,
        image_ids: Iterable[tuple[int, int]] | PathLike | None = None,
        min_visib_fract: float = 0.0,
        obj_ids: Sequence[int] | None = None,
        class_names: Sequence[str] | None = None,
        symmetric_obj_ids: Sequence[int] | None = None,
        box: str = "visible",
        num_model_points: int = 2048,
        model_seed: int = 0,
        models_dir: str = "models",
        masks: bool = True,
    ) -> None:
        self.root = pathlib.Path(root)
        self.split = split
        if box not in BOX_SOURCES:
            raise DatasetError(f"box={box!r} (config.data.box): expected one of {BOX_SOURCES}")
        self.box = box
        self.read_masks = bool(masks)
        self.min_visib_fract = io.min_visible_fraction(min_visib_fract)
        self._models_dir = self.root / models_dir
        self._info_path, self._info = read_models_info(self._models_dir)
        self._diameters_mm: dict[int, float] = {}
        self.obj_ids = sorted(self._info) if obj_ids is None else _ids(obj_ids, "obj_ids")
        if len(set(self.obj_ids)) != len(self.obj_ids):
            raise DatasetError(
                f"obj_ids (config.data.obj_ids) = {self.obj_ids} names an obj_id twice; each is "
                "one class"
            )
        for o in self.obj_ids:
            if o not in self._info:
                raise DatasetError(f"{self._info_path}: obj_id {o} requested but absent")
        self._symmetric_ids = (
            None if symmetric_obj_ids is None else set(_ids(symmetric_obj_ids, "symmetric_obj_ids"))
        )
        if self._symmetric_ids is not None and not self._symmetric_ids <= set(self._info):
            absent = sorted(self._symmetric_ids - set(self._info))
            raise DatasetError(
                f"{self._info_path}: symmetric obj_ids {absent} requested but absent"
            )
        self.class_names = resolve_class_names(class_names, self.obj_ids, self.root)
        self._class_of = {o: c for c, o in enumerate(self.obj_ids)}
        self._num_model_points = int(num_model_points)
        self._model_seed = int(model_seed)
        self._models: dict | None = None
        self._hulls: dict[int, np.ndarray] = {}

        split_dir = self.root / split
        if not split_dir.is_dir():
            raise DatasetError(f"{split_dir}: split folder not found")
        if scenes is None:
            folders = [p.name for p in split_dir.iterdir() if p.is_dir()]
            scene_ids = sorted(int(n) for n in folders if len(n) == 6 and n.isdecimal())
            odd = sorted(n for n in folders if not (len(n) == 6 and n.isdecimal()))
            if odd:
                named = (
                    f"{split_dir}: BOP scene folders are named by their 6-digit ids (000000, "
                    f"000001, ...), {len(odd)} folder(s) here are not: {odd[:5]}"
                )
                if not scene_ids:
                    raise DatasetError(f"{named}; rename them")
                log.warning("%s; their images are left out", named)
        else:
            scene_ids = sorted(set(_ids(scenes, "scenes")))
        wanted = None
        # (scene_id, im_id) -> {obj_id: inst_count or None (all)}, or None (every object)
        self._listed: dict[tuple[int, int], dict[int, int | None] | None] = {}
        if image_ids is not None:
            if isinstance(image_ids, str | pathlib.Path):
                self._listed = read_target_objects(image_ids)
                wanted = set(self._listed)
                for pair, objects in self._listed.items():
                    absent = sorted(set(objects or ()) - set(self._info))
                    if absent:
                        raise DatasetError(
                            f"{image_ids}: (scene_id, im_id) = {pair} lists obj_id {absent[0]}, "
                            f"absent from {self._info_path}: a targets file of another dataset?"
                        )
            else:
                wanted = _image_pairs(image_ids)
            if not wanted:
                raise DatasetError(
                    f"image_ids {image_ids} (config.data.image_ids): no image listed"
                )
        self._scenes: dict[int, dict] = {}
        self._index: list[tuple[int, int]] = []
        self._target_counts: np.ndarray | None = None
        for s in scene_ids:
            scene = self._load_scene(split_dir / f"{s:06d}")
            self._scenes[s] = scene
            ims = sorted(scene["camera"])
            self._index += [(s, i) for i in ims if wanted is None or (s, i) in wanted]
        if wanted is not None:
            missing = sorted(wanted - set(self._index))
            if missing:
                raise DatasetError(
                    f"{split_dir}: {len(missing)} requested images not found in the selected "
                    f"scenes' scene_camera.json, first (scene_id, im_id) = {missing[0]} "
                    f"(config.data.image_ids={str(image_ids)!r})"
                    + (
                        "; for YCB-Video's keyframes: BOP's ycbv_test_bop19 holds 900 test "
                        "images, ycbv_test_all every frame"
                        if pathlib.Path(str(image_ids)).suffix == ".txt"
                        else ""
                    )
                )
        unlisted = [p for sc in self._scenes.values() for p in sc["unlisted"]]
        if unlisted:
            log.warning("%s: %d image files have no entry in their scene's scene_camera.json "
                        "and are not read (first %s): BOP lists each image in scene_camera.json, "
                        "scene_gt.json and scene_gt_info.json", split_dir, len(unlisted),
                        unlisted[0])  # fmt: skip
        #: scene ids without a depth/ folder: their records carry no depth (0 = invalid)
        self.scenes_without_depth = sorted(
            s for s, sc in self._scenes.items() if not sc["has_depth"]
        )
        #: whether any scene has depth (a depth network can learn from the split)
        self.has_depth = len(self.scenes_without_depth) < len(self._scenes)
        if self.scenes_without_depth:
            log.info("%s: %d of %d scenes have no depth/ folder (first %06d): their records "
                     "carry no depth, so only a detector learns from them", split_dir,
                     len(self.scenes_without_depth), len(self._scenes),
                     self.scenes_without_depth[0])  # fmt: skip
        for pair, objects in self._listed.items():
            self._check_inst_counts(pair, objects or {}, image_ids)
        outside = sorted({
            obj_id for objects in self._listed.values() for obj_id in objects or ()
            if obj_id not in self._class_of
        })  # fmt: skip
        if outside:
            entries = sum(
                sum(1 for obj_id in objects or () if obj_id in outside)
                for objects in self._listed.values()
            )
            log.warning("%s: %d of its entries list obj_ids %s, outside the classes read "
                        "(config.data.obj_ids=%s): their objects are not scored, so the scores "
                        "cover the listed targets of the other objects only", image_ids, entries,
                        outside, list(obj_ids) if obj_ids is not None else None)  # fmt: skip
        if self._listed and self.min_visib_fract > 0:
            self._check_targets_visible(image_ids)

    def _check_targets_visible(self, targets: PathLike) -> None:
        """A BOP targets file lists the objects to score (BOP: those ≥ 10 % visible); a
        ``min_visib_fract`` that drops some of them shrinks the scored set, and the recall's
        denominator with it, without a word.

        Raises:
          DatasetError: naming how many listed objects the threshold would drop.
        """
        threshold, self.min_visib_fract = self.min_visib_fract, 0.0
        try:
            listed = sum(len(self._selected(s, im)) for s, im in self._listed)
        finally:
            self.min_visib_fract = threshold
        kept = sum(len(self._selected(s, im)) for s, im in self._listed)
        if kept < listed:
            raise DatasetError(
                f"{targets}: min_visib_fract={threshold:g} (config.eval.min_visib_fract when "
                f"evaluating) leaves out {listed - kept} of the {listed} objects this BOP targets "
                "file lists to score; set it to 0 (the file already holds the objects to score)"
            )

    def _check_inst_counts(
        self, pair: tuple[int, int], objects: Mapping[int, int | None], targets: PathLike
    ) -> None:
        """A targets file's ``inst_count`` of an obj_id counts that object's visible instances
        in the image (BOP: those at least 10 % visible), so it cannot exceed the instances
        scene_gt.json annotates there; more means the file belongs to another dataset or split
        (LM-O's targets read with LM's scene 2, which annotates only the benchvise), whose
        listed objects would drop out of the evaluation without a word."""
        s, im = pair
        files = self._scenes[s]["files"]
        gts, _ = self._annotations(s, im)
        annotated: dict[int, int] = {}
        for k, gt in enumerate(gts):
            where = f"image {im}, gt {k}"
            obj_id = io.as_int(
                io.require(gt, "obj_id", file=files["gt"], where=where),
                file=files["gt"], field="obj_id", where=where,
            )  # fmt: skip
            annotated[obj_id] = annotated.get(obj_id, 0) + 1
        for obj_id, count in objects.items():
            if count is not None and count > annotated.get(obj_id, 0):
                raise DatasetError(
                    f"{targets}: (scene_id, im_id) = {pair} lists inst_count {count} of obj_id "
                    f"{obj_id}, but {files['gt']} annotates {annotated.get(obj_id, 0)} "
                    f"instance(s) of it in image {im} (objects there: "
                    f"{sorted(annotated) or 'none'}): a targets file of another dataset or "
                    "split? (inst_count counts the annotated instances that are visible)"
                )

    @staticmethod
    def _load_scene(scene_dir: pathlib.Path) -> dict:
        """The scene's three JSON files keyed by integer image id, which must be the same ids in
        all three (an image the camera file lacks would otherwise drop out with its objects)."""
        if not scene_dir.is_dir():
            raise DatasetError(f"{scene_dir}: scene folder not found")
        files = {name: scene_dir / f"scene_{name}.json" for name in SCENE_FILES}
        scene: dict[str, Any] = {}
        for name, path in files.items():
            data = io.read_json(path)
            if not isinstance(data, dict):
                raise DatasetError(f"{path}: expected an object keyed by image id")
            scene[name] = io.int_keys(data, file=path, what="image id")
        for name in ("gt", "gt_info"):
            for a, b in ((name, "camera"), ("camera", name)):
                extra = sorted(set(scene[a]) - set(scene[b]))
                if extra:
                    raise DatasetError(
                        f"{files[a]}: {len(extra)} image id(s) absent from {files[b]}, first "
                        f"{extra[:5]}: every image needs an entry in each of "
                        "scene_camera.json, scene_gt.json and scene_gt_info.json (an empty list "
                        "for an image without objects)"
                    )
        scene["files"] = files
        scene["dir"] = scene_dir
        scene["has_depth"] = (scene_dir / "depth").is_dir()
        folder = next((scene_dir / f for f in IMAGE_FOLDERS if (scene_dir / f).is_dir()), None)
        scene["unlisted"] = sorted(
            p for p in (folder.iterdir() if folder is not None else ())
            if p.suffix.lower() in IMAGE_EXTENSIONS and p.stem.isdecimal()
            and int(p.stem) not in scene["camera"]
        )  # fmt: skip
        return scene

    def __len__(self) -> int:
        return len(self._index)

    @property
    def image_ids(self) -> list[tuple[int, int]]:
        """The ``(scene_id, im_id)`` of every record, in order."""
        return list(self._index)

    @property
    def models(self) -> dict:
        """dict(names, points [C, P, 3] m, symmetric [C], diameter [C] m, meshes); loaded once.

        ``symmetric`` is True for the ``symmetric_obj_ids`` given, else where models_info.json
        lists discrete or continuous symmetries.
        """
        if self._models is None:
            meshes, symmetric, diameters = [], [], []
            for o in self.obj_ids:
                entry = self._info[o]
                diameters.append(self._diameter_mm(o) / 1000.0)
                listed = listed_symmetries(entry, file=self._info_path, where=f"obj_id {o}")
                symmetric.append(
                    o in self._symmetric_ids if self._symmetric_ids is not None else listed
                )
                path = self._models_dir / f"obj_{o:06d}.ply"
                meshes.append(load_mesh(path, scale=1e-3))
                check_units(path, meshes[-1][0], diameters[-1], self._info_path)
            self._models = make_models(
                self.class_names,
                point_sets=[None] * len(meshes),
                meshes=meshes,
                symmetric=symmetric,
                diameters=diameters,
                num_points=self._num_model_points,
                seed=self._model_seed,
            )
        return self._models

    def _hull_mm(self, obj_id: int) -> np.ndarray:
        """The convex hull's vertices of ``obj_id``'s model (``float64 [V, 3]``, mm), whose
        projection bounds the model's image (:func:`consistency.projected_extent`); loaded with
        :attr:`models`, once."""
        if obj_id not in self._hulls:
            vertices = self.models["meshes"][self._class_of[obj_id]][0]
            self._hulls[obj_id] = hull_points(vertices) * 1000.0
        return self._hulls[obj_id]

    def _diameter_mm(self, obj_id: int) -> float:
        """models_info.json's ``diameter`` of ``obj_id``, mm (finite, > 0; read once)."""
        if obj_id not in self._diameters_mm:
            self._diameters_mm[obj_id] = model_diameter_mm(self._info, obj_id, self._info_path)
        return self._diameters_mm[obj_id]

    def _image_path(self, scene: dict, im: int) -> pathlib.Path:
        """``rgb/<im>`` (.png; .jpg in train_pbr), else ``gray/<im>`` (ITODD's grey-scale
        images, .tif: bop_toolkit ``dataset_params`` ``im_modalities = ["gray", "depth"]``)."""
        for folder in IMAGE_FOLDERS:
            base = scene["dir"] / folder / f"{im:06d}"
            for ext in IMAGE_EXTENSIONS:
                if base.with_suffix(ext).is_file():
                    return base.with_suffix(ext)
        raise DatasetError(
            f"{scene['dir'] / 'rgb' / f'{im:06d}'}.png: image file not found (also tried "
            f"{', '.join(IMAGE_EXTENSIONS[1:])}, and the same in gray/)"
        )

    @staticmethod
    def _depth_path(scene: dict, im: int) -> pathlib.Path:
        """``depth/<im>.png``, or ``.tif`` (ITODD); the .png path, to be reported, if neither."""
        png = scene["dir"] / "depth" / f"{im:06d}.png"
        tif = png.with_suffix(".tif")
        return tif if not png.is_file() and tif.is_file() else png

    def _target(
        self, gt: Any, info: Any, files: Mapping[str, pathlib.Path], where: str
    ) -> tuple[int, float] | None:
        """``(obj_id, visib_fract)`` of a scene_gt / scene_gt_info entry that is a target (see the
        class docstring), else None."""
        obj_id = io.as_int(
            io.require(gt, "obj_id", file=files["gt"], where=where),
            file=files["gt"], field="obj_id", where=where,
        )  # fmt: skip
        if obj_id not in self._info:
            raise DatasetError(
                f"{files['gt']}: {where} has obj_id {obj_id}, absent from {self._info_path}"
            )
        if obj_id not in self._class_of:
            return None  # not one of the selected classes
        frac = io.as_float(
            io.require(info, "visib_fract", file=files["gt_info"], where=where),
            file=files["gt_info"], field="visib_fract", where=where,
        )  # fmt: skip
        if not 0.0 <= frac <= VISIB_FRACT_MAX:
            raise DatasetError(
                f"{files['gt_info']}: {where} field 'visib_fract' is {frac:g}, expected a fraction "
                "in [0, 1] (visible / whole silhouette's pixels; a percentage reads 100 times too "
                "large)"
            )
        bbox = io.require_array(info, "bbox_visib", (4,), file=files["gt_info"], where=where)
        unseen = bbox[2] < 0 or bbox[3] < 0
        if unseen != (frac <= 0):  # either would make a visible object a hidden one
            raise DatasetError(
                f"{files['gt_info']}: {where} fields 'visib_fract' = {frac:g} and 'bbox_visib' = "
                f"{np.round(bbox, 3).tolist()} disagree: BOP writes visib_fract 0 with bbox_visib "
                "[-1, -1, -1, -1] for an object without a visible pixel, and visib_fract > 0 with "
                "the box of its visible pixels otherwise (a fraction rounded to 0 for a sliver "
                "of an object: write it unrounded)"
            )
        if frac < self.min_visib_fract or unseen:
            return None
        return obj_id, frac

    def target_counts(self) -> np.ndarray:
        """Target objects per class over every record (``int64 [C]``, class ``c``'s count of
        ``ds[i]["labels"] == c``; counted at the first call, then kept), from the scene JSON
        files alone (no image read).

        Raises:
          DatasetError: as reading the records would, for a malformed obj_id, visib_fract or
            bbox_visib.
        """
        if self._target_counts is None:  # the split's files do not change while it is read
            self._target_counts = self._count_targets()
        return self._target_counts.copy()

    def _count_targets(self) -> np.ndarray:
        counts = np.zeros(len(self.obj_ids), np.int64)
        for s, im in self._index:
            for _, obj_id, _ in self._selected(s, im):
                counts[self._class_of[obj_id]] += 1
        return counts

    def _selected(self, s: int, im: int) -> list[tuple[int, int, float]]:
        """``(gt index, obj_id, visib_fract)`` of the targets of image ``im`` of scene ``s``:
        :meth:`_target`'s, then, for an image of a BOP targets file, only its listed obj_ids,
        each's ``inst_count`` most visible instances (all of them if fewer)."""
        files = self._scenes[s]["files"]
        found = []
        for k, (gt, info) in enumerate(zip(*self._annotations(s, im), strict=True)):
            target = self._target(gt, info, files, f"image {im}, gt {k}")
            if target is not None:
                found.append((k, *target))
        listed = self._listed.get((s, im))
        if listed is None:
            return found
        keep = set()
        for obj_id, count in listed.items():
            instances = sorted((e for e in found if e[1] == obj_id), key=lambda e: -e[2])
            keep.update(k for k, _, _ in instances[:count])  # stable: ties keep the gt order
        return [e for e in found if e[0] in keep]

    def _annotations(self, s: int, im: int) -> tuple[list, list]:
        """Image ``im`` of scene ``s``: its scene_gt and scene_gt_info lists, checked alike."""
        scene = self._scenes[s]
        gts, infos = scene["gt"][im], scene["gt_info"][im]
        for name, value in (("gt", gts), ("gt_info", infos)):
            if not isinstance(value, list):
                found = {dict: "an object", str: "a string", bool: "a boolean",
                         type(None): "null"}.get(type(value), "a number")  # fmt: skip
                raise DatasetError(
                    f"{scene['files'][name]}: image {im} is {found}, expected a list of objects "
                    "(one per annotated object; [] for an image without objects)"
                )
        if len(gts) != len(infos):
            raise DatasetError(
                f"{scene['files']['gt_info']}: image {im} has {len(infos)} entries but "
                f"{scene['files']['gt']} has {len(gts)}; they must be lists of the same length"
            )
        return gts, infos

    def __getitem__(self, i: int) -> dict:
        if not -len(self) <= i < len(self):
            raise IndexError(f"record {i} out of range for {len(self)} records")
        s, im = self._index[i]
        scene = self._scenes[s]
        files = scene["files"]
        where = f"image {im}"
        cam = scene["camera"][im]  # the three files hold the same ids (_load_scene)
        K = io.require_array(cam, "cam_K", (3, 3), file=files["camera"], where=where)
        K = io.check_camera_matrix(K, file=files["camera"], field="cam_K", where=where)
        depth_scale = 1.0 if not scene["has_depth"] else io.as_float(
            io.require(cam, "depth_scale", file=files["camera"], where=where),
            file=files["camera"], field="depth_scale", where=where,
        )  # fmt: skip
        if depth_scale <= 0:
            raise DatasetError(
                f"{files['camera']}: {where} field 'depth_scale' is {depth_scale:g}, expected > 0 "
                "(mm per depth PNG unit)"
            )
        gts, infos = self._annotations(s, im)
        selected = self._selected(s, im)

        image = io.read_rgb(self._image_path(scene, im))
        hw = image.shape[:2]
        consistency.check_principal_point(K, hw, file=files["camera"], field="cam_K", where=where)
        if scene["has_depth"]:
            depth = io.read_uint16_png(
                self._depth_path(scene, im), scale=depth_scale / 1000.0, shape=hw
            )
        else:  # an RGB-only scene: no pixel of valid depth
            depth = np.zeros(hw, np.float32)

        labels, Rs, ts, boxes, masks, fracs = [], [], [], [], [], []
        depth_samples = []  # (depths in the visible region, t_z, diameter) for the depth check
        for k, obj_id, frac in selected:
            gt, info, w = gts[k], infos[k], f"{where}, gt {k}"
            R = io.require_array(gt, "cam_R_m2c", (3, 3), file=files["gt"], where=w)
            check_rotation(R, file=files["gt"], where=w)
            t = io.require_array(gt, "cam_t_m2c", (3,), file=files["gt"], where=w)
            diameter_mm = self._diameter_mm(obj_id)
            _check_translation(t, diameter_mm, file=files["gt"], where=w)
            visib = io.require_array(info, "bbox_visib", (4,), file=files["gt_info"], where=w)
            _check_in_image(visib, hw, file=files["gt_info"], where=w)
            _check_in_front(self._hull_mm(obj_id), R, t, file=files["gt"], where=w)
            extent = consistency.projected_extent(self._hull_mm(obj_id), R, t, K, near=1.0)
            _check_box_reach(visib, extent, file=files["gt_info"], where=w)
            amodal = None  # BOP writes bbox_obj always; the visible box needs no other
            if self.box == "full" or "bbox_obj" in info:
                amodal = io.require_array(info, "bbox_obj", (4,), file=files["gt_info"], where=w)
                _check_amodal_box(amodal, extent, hw, file=files["gt_info"], where=w)
            box = visib if self.box == "visible" else amodal
            if self.read_masks:
                mask_path = scene["dir"] / "mask_visib" / f"{im:06d}_{k:06d}.png"
                mask = io.read_label_png(mask_path, shape=hw, what="mask_visib") > 0
                if not mask.any():  # a target has a visible pixel (bbox_visib, visib_fract)
                    count = info.get("px_count_visib")
                    raise DatasetError(
                        f"{mask_path}: the mask_visib PNG has no visible pixel, but "
                        f"{files['gt_info']} {w} gives visib_fract {frac:.3g}, bbox_visib "
                        f"{np.round(visib, 3).tolist()}"
                        + ("" if count is None else f", px_count_visib {count}")
                        + ": a blank mask (BOP's are 255 on the object's visible pixels)"
                    )
                _check_box_on_mask(visib, mask, mask_path, file=files["gt_info"], where=w)
                _check_mask_in_model(mask, self._hull_mm(obj_id), R, t, K, mask_path,
                                     file=files["gt"], where=w)  # fmt: skip
                masks.append(mask)
                region = depth[mask]
            else:  # the visible box: the object's pixels and some background or occluders
                x, y, bw, bh = visib
                rows = slice(max(int(y), 0), int(np.ceil(y + bh)) + 1)
                region = depth[rows, max(int(x), 0) : int(np.ceil(x + bw)) + 1].ravel()
            # the depth of the model's centre, not of its origin (a model need not be centred)
            hull = self._hull_mm(obj_id)
            centre_z = float((R @ ((hull.min(0) + hull.max(0)) / 2) + t)[2])
            depth_samples.append((region, centre_z / 1000.0, diameter_mm / 1000.0))
            labels.append(self._class_of[obj_id])
            Rs.append(R)
            ts.append(t / 1000.0)
            x, y, bw, bh = box
            boxes.append([x, y, x + bw, y + bh])
            fracs.append(frac)
        if scene["has_depth"]:
            _check_depth_scale(
                depth_samples, depth_scale, self.read_masks, file=files["camera"], where=where
            )
        n = len(labels)
        record = dict(
            id=f"{self.split}/{s:06d}/{im:06d}",
            image=image,
            depth=depth,
            K=K,
            labels=np.asarray(labels, dtype=np.int64).reshape(n),
            R=np.asarray(Rs, dtype=np.float64).reshape(n, 3, 3),
            t=np.asarray(ts, dtype=np.float64).reshape(n, 3),
            boxes=np.asarray(boxes, dtype=np.float64).reshape(n, 4),
            visib_fract=np.asarray(fracs, dtype=np.float64).reshape(n),
        )
        if self.read_masks:
            record["masks"] = np.asarray(masks, dtype=bool).reshape(n, *hw)
        record["hidden"] = self._hidden(s, im)
        return record

    def _hidden(self, s: int, im: int) -> dict[str, np.ndarray]:
        """Image ``im``'s annotated objects of the selected classes without a visible pixel
        (``visib_fract`` 0 or ``bbox_visib`` −1: ``labels``, ``R``, ``t`` m): never targets, but
        the YCB-Video toolbox scores them, a miss unless their class is detected. None with
        ``min_visib_fract > 0``, or for an image of a BOP targets file that lists obj_ids (its
        targets are the visible instances)."""
        files = self._scenes[s]["files"]
        found: list[tuple[int, np.ndarray, np.ndarray]] = []
        if self.min_visib_fract <= 0 and self._listed.get((s, im)) is None:
            for k, (gt, info) in enumerate(zip(*self._annotations(s, im), strict=True)):
                w = f"image {im}, gt {k}"
                obj_id = io.as_int(io.require(gt, "obj_id", file=files["gt"], where=w),
                                   file=files["gt"], field="obj_id", where=w)  # fmt: skip
                if obj_id not in self._class_of or self._target(gt, info, files, w) is not None:
                    continue
                R = io.require_array(gt, "cam_R_m2c", (3, 3), file=files["gt"], where=w)
                check_rotation(R, file=files["gt"], where=w)
                t = io.require_array(gt, "cam_t_m2c", (3,), file=files["gt"], where=w)
                _check_translation(t, self._diameter_mm(obj_id), file=files["gt"], where=w)
                found.append((self._class_of[obj_id], R, t / 1000.0))
        return dict(
            labels=np.asarray([c for c, _, _ in found], np.int64),
            R=np.asarray([R for _, R, _ in found], np.float64).reshape(-1, 3, 3),
            t=np.asarray([t for _, _, t in found], np.float64).reshape(-1, 3),
        )
