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
    root/<split>/<scene:06d>/rgb/<im:06d>.png|jpg, depth/<im:06d>.png (uint16; × depth_scale = mm),
                              mask_visib/<im:06d>_<gt:06d>.png

Everything comes out in metres, as the records of DESIGN.md (see :class:`BOPDataset`).
"""

from __future__ import annotations

import pathlib
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from transpose_jax.data import io
from transpose_jax.data.io import BOX_SOURCES, DatasetError, PathLike
from transpose_jax.data.models import load_mesh, make_models

#: Largest deviation of ``cam_R_m2c`` from a rotation (``|R Rᵀ − I|``, ``|det R − 1|``).
ROTATION_TOLERANCE = 1e-3
#: The three per-scene files, each an object keyed by image id.
SCENE_FILES = ("camera", "gt", "gt_info")


def read_targets(path: PathLike) -> list[tuple[int, int]]:
    """Image ids of a BOP targets file (``test_targets_bop19.json``: ``[{"scene_id", "im_id"}]``).

    Returns:
      Sorted unique ``(scene_id, im_id)`` pairs.
    """
    data = io.read_json(path)
    if not isinstance(data, list):
        raise DatasetError(f"{path}: expected a list of {{scene_id, im_id}} objects")
    pairs = {
        tuple(
            io.as_int(io.require(e, k, file=path, where=f"entry {i}"), file=path, field=k,
                      where=f"entry {i}")
            for k in ("scene_id", "im_id")
        )
        for i, e in enumerate(data)
    }  # fmt: skip
    return sorted(pairs)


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
                "(scene_id, im_id) pair of integers; give pairs such as ((1, 0), (1, 3)), or the "
                "path of a BOP targets JSON (test_targets_bop19.json)"
            )
        pairs.add(pair)
    return pairs


def _check_rotation(R: np.ndarray, *, file: PathLike, where: str) -> None:
    """``cam_R_m2c`` must be a rotation: ``R Rᵀ = I`` and ``det R = +1`` to 1e-3, which JSON's
    decimal rounding of a true rotation stays well inside (BOP writes ≥ 8 significant digits)."""
    orthogonality = float(np.abs(R @ R.T - np.eye(3)).max())
    det = float(np.linalg.det(R))
    if orthogonality > ROTATION_TOLERANCE or abs(det - 1.0) > ROTATION_TOLERANCE:
        hint = " (a reflection: det -1)" if abs(det + 1.0) <= ROTATION_TOLERANCE else ""
        raise DatasetError(
            f"{file}: {where} field 'cam_R_m2c' is not a rotation matrix{hint}: "
            f"max |R Rᵀ - I| = {orthogonality:.3g}, det R = {det:.6g} (expected 0 and 1 within "
            f"{ROTATION_TOLERANCE:g}; 9 numbers, row-major)"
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


def _check_units(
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


class BOPDataset:
    """A BOP split as a sequence of records.

    ``ds[i]`` -> dict(id="<split>/<scene:06d>/<im:06d>", image uint8 [H, W, 3], depth float32
    [H, W] m (0 = invalid), K float64 [3, 3], labels int64 [n] (class ids), R float64 [n, 3, 3],
    t float64 [n, 3] m (``x_cam = R x_model + t``), boxes float64 [n, 4] pixel xyxy
    (``[x, y, x + w, y + h]`` of BOP's ``bbox_visib`` or ``bbox_obj``), masks bool [n, H, W]
    (visible masks; absent with ``masks=False``), visib_fract float64 [n]).

    An object is a target when its ``obj_id`` is one of ``obj_ids``, its visib_fract is at least
    ``min_visib_fract`` and it has a visible pixel (BOP writes ``bbox_visib = -1`` for fully
    hidden objects, which are never targets). An image with no objects is a valid record.

    Args:
      root: the dataset folder (holding ``models/`` and the split folders).
      split: split folder name: ``test``, ``train_pbr``, ``train_real``, ``val``, …
      scenes: scene ids to read (default: every numeric folder of the split).
      image_ids: ``(scene_id, im_id)`` pairs, or the path of a BOP targets JSON, to restrict to.
      min_visib_fract: smallest visible fraction of a target object.
      obj_ids: BOP object ids in class order (class ``c`` is ``obj_ids[c]``); default: every id
        in models_info.json, ascending. Objects of other ids are not targets.
      class_names: names aligned with ``obj_ids``; default from ``root/classes.json``
        (``{"<obj_id>": name}``, written by :mod:`transpose_jax.data.synthetic`) when present,
        else ``obj_XXXXXX``.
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
        three JSON files but not in the others, ``image_ids`` that are not (scene, image) pairs;
        per record, a missing/corrupt image, a depth PNG of the wrong dtype or size, a scene
        JSON missing a field or with a non-numeric one (obj_id, visib_fract, depth_scale,
        diameter), ``cam_K`` not a camera matrix (:func:`io.check_camera_matrix`),
        ``cam_R_m2c`` not a rotation, ``cam_t_m2c`` nearer than a quarter of the object's
        diameter (metres, not mm), an obj_id absent from models_info.json.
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
            raise ValueError(f"box={box!r}: expected one of {BOX_SOURCES}")
        self.box = box
        self.read_masks = bool(masks)
        self.min_visib_fract = float(min_visib_fract)
        self._models_dir = self.root / models_dir
        self._info_path = self._models_dir / "models_info.json"
        info = io.read_json(self._info_path)
        if not isinstance(info, dict):
            raise DatasetError(f"{self._info_path}: expected an object keyed by obj_id")
        self._info = io.int_keys(info, file=self._info_path, what="obj_id")
        self._diameters_mm: dict[int, float] = {}
        self.obj_ids = sorted(self._info) if obj_ids is None else [int(o) for o in obj_ids]
        for o in self.obj_ids:
            if o not in self._info:
                raise DatasetError(f"{self._info_path}: obj_id {o} requested but absent")
        self._symmetric_ids = (
            None if symmetric_obj_ids is None else {int(o) for o in symmetric_obj_ids}
        )
        if self._symmetric_ids is not None and not self._symmetric_ids <= set(self._info):
            absent = sorted(self._symmetric_ids - set(self._info))
            raise DatasetError(
                f"{self._info_path}: symmetric obj_ids {absent} requested but absent"
            )
        if isinstance(class_names, str):
            raise ValueError(f"class_names={class_names!r}: a list of names, one per obj_id")
        if class_names is None:
            names_path = self.root / "classes.json"
            names = io.read_json(names_path) if names_path.is_file() else {}
            class_names = [str(names.get(str(o), f"obj_{o:06d}")) for o in self.obj_ids]
        if len(class_names) != len(self.obj_ids):
            raise ValueError(
                f"class_names has {len(class_names)} names for {len(self.obj_ids)} obj_ids"
            )
        self.class_names = list(class_names)
        self._class_of = {o: c for c, o in enumerate(self.obj_ids)}
        self._num_model_points = int(num_model_points)
        self._model_seed = int(model_seed)
        self._models: dict | None = None

        split_dir = self.root / split
        if not split_dir.is_dir():
            raise DatasetError(f"{split_dir}: split folder not found")
        if scenes is None:
            scene_ids = sorted(int(p.name) for p in split_dir.iterdir() if p.name.isdigit())
        else:
            scene_ids = sorted({int(s) for s in scenes})
        wanted = None
        if image_ids is not None:
            if isinstance(image_ids, str | pathlib.Path):
                wanted = set(read_targets(image_ids))
            else:
                wanted = _image_pairs(image_ids)
        self._scenes: dict[int, dict] = {}
        self._index: list[tuple[int, int]] = []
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
                    f"scenes' scene_camera.json, first (scene_id, im_id) = {missing[0]}"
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
                symmetric.append(
                    o in self._symmetric_ids
                    if self._symmetric_ids is not None
                    else bool(entry.get("symmetries_discrete"))
                    or bool(entry.get("symmetries_continuous"))
                )
                path = self._models_dir / f"obj_{o:06d}.ply"
                meshes.append(load_mesh(path, scale=1e-3))
                _check_units(path, meshes[-1][0], diameters[-1], self._info_path)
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

    def _diameter_mm(self, obj_id: int) -> float:
        """models_info.json's ``diameter`` of ``obj_id``, mm (finite, > 0)."""
        if obj_id not in self._diameters_mm:
            where = f"obj_id {obj_id}"
            value = io.require(self._info[obj_id], "diameter", file=self._info_path, where=where)
            d = io.as_float(value, file=self._info_path, field="diameter", where=where)
            if d <= 0:
                raise DatasetError(
                    f"{self._info_path}: {where} field 'diameter' is {d:g}, expected > 0 (mm)"
                )
            self._diameters_mm[obj_id] = d
        return self._diameters_mm[obj_id]

    def _image_path(self, scene: dict, im: int) -> pathlib.Path:
        base = scene["dir"] / "rgb" / f"{im:06d}"
        for ext in (".png", ".jpg", ".jpeg", ".tif"):
            if base.with_suffix(ext).is_file():
                return base.with_suffix(ext)
        raise DatasetError(f"{base}.png: image file not found (also tried .jpg, .jpeg, .tif)")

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
        bbox = io.require_array(info, "bbox_visib", (4,), file=files["gt_info"], where=where)
        if frac < self.min_visib_fract or frac <= 0 or bbox[2] < 0 or bbox[3] < 0:
            return None
        return obj_id, frac

    def target_count(self) -> int:
        """Target objects over every record, from the scene JSON files alone (no image read).

        Raises:
          DatasetError: as reading the records would, for a malformed obj_id, visib_fract or
            bbox_visib.
        """
        count = 0
        for s, im in self._index:
            files = self._scenes[s]["files"]
            for k, (gt, info) in enumerate(zip(*self._annotations(s, im), strict=True)):
                count += self._target(gt, info, files, f"image {im}, gt {k}") is not None
        return count

    def _annotations(self, s: int, im: int) -> tuple[list, list]:
        """Image ``im`` of scene ``s``: its scene_gt and scene_gt_info lists, checked alike."""
        scene = self._scenes[s]
        gts, infos = scene["gt"][im], scene["gt_info"][im]
        if not isinstance(gts, list) or not isinstance(infos, list) or len(gts) != len(infos):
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
        depth_scale = io.as_float(
            io.require(cam, "depth_scale", file=files["camera"], where=where),
            file=files["camera"], field="depth_scale", where=where,
        )  # fmt: skip
        if depth_scale <= 0:
            raise DatasetError(
                f"{files['camera']}: {where} field 'depth_scale' is {depth_scale:g}, expected > 0 "
                "(mm per depth PNG unit)"
            )
        gts, infos = self._annotations(s, im)

        image = io.read_rgb(self._image_path(scene, im))
        hw = image.shape[:2]
        depth = io.read_uint16_png(
            scene["dir"] / "depth" / f"{im:06d}.png", scale=depth_scale / 1000.0, shape=hw
        )

        labels, Rs, ts, boxes, masks, fracs = [], [], [], [], [], []
        for k, (gt, info) in enumerate(zip(gts, infos, strict=True)):
            w = f"{where}, gt {k}"
            target = self._target(gt, info, files, w)
            if target is None:
                continue
            obj_id, frac = target
            R = io.require_array(gt, "cam_R_m2c", (3, 3), file=files["gt"], where=w)
            _check_rotation(R, file=files["gt"], where=w)
            t = io.require_array(gt, "cam_t_m2c", (3,), file=files["gt"], where=w)
            _check_translation(t, self._diameter_mm(obj_id), file=files["gt"], where=w)
            field = "bbox_visib" if self.box == "visible" else "bbox_obj"
            x, y, bw, bh = io.require_array(info, field, (4,), file=files["gt_info"], where=w)
            if self.read_masks:
                mask_path = scene["dir"] / "mask_visib" / f"{im:06d}_{k:06d}.png"
                masks.append(io.read_label_png(mask_path, shape=hw, what="mask_visib") > 0)
            labels.append(self._class_of[obj_id])
            Rs.append(R)
            ts.append(t / 1000.0)
            boxes.append([x, y, x + bw, y + bh])
            fracs.append(frac)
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
        return record
