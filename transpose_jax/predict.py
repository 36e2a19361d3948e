"""The whole TransPose pipeline as one jitted function, and the ``bin/predict`` command line.

``make_predict_fn`` composes the detection and regression transformer (§III-A), the Depth
Estimation Network (§III-B) and the refinement module (§III-C, eq. 9–14) into one ``jax.jit``:

    image ─► detector ─► logits, boxes, R, t2 ─┐
          └► depth network ─► depth map ───────┴► refinement: t = w1·t1 + (1 − w1)·t2

Per image it returns every query (fixed shapes, sorted by score): the class, its score, the box in
pixels, R, the quaternion (w, x, y, z), the refined t, and t1 / t2. Where the depth at a patch is
invalid or the patch leaves the image, t falls back to t2 and ``t1_valid`` is False.

``bin/predict --workdir RUN --input IMAGES --intrinsics FILE --out DIR`` loads the newest
checkpoint of a training run and writes, per image, ``<name>.json`` (the detections above the
score threshold), ``<name>_overlay.png`` (each object's projected 3D bounding box and axes, class
and score) and ``<name>_depth.png`` (the predicted depth, colour-mapped).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import pathlib
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from transpose_jax import boxes as box_ops
from transpose_jax import geometry, refine
from transpose_jax.data import io
from transpose_jax.data.io import DatasetError

log = logging.getLogger(__name__)

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm")


def make_predict_fn(
    detector: Any | None,
    depth_net: Any | None,
    *,
    window: int = 5,
    top_k: int | None = None,
    fusion: str = "translation",
) -> Callable[..., dict[str, jax.Array]]:
    """The full pipeline as one jitted function ``predict(variables, image, K, mask=None)``.

    Either network may be None, for a run that trained one (``train.stage``): without the depth
    network there is no refinement (``t`` = ``t1`` = ``t2``, ``t1_valid`` False, no ``depth``);
    without the detector only ``depth`` is returned.

    Args:
      detector: a ``TransPose`` module; depth_net: a ``DepthNetwork`` module.
      window: side (depth-map pixels) of the window whose median valid depth gives t_z1; 1 is the
        paper's single centre pixel (eq. 10).
      top_k: keep the best ``top_k`` queries per image (default: all, sorted by score).
      fusion: how t1 and t2 are fused (``refine.FUSIONS``, ``config.refine.fusion``).
    Returns:
      ``predict(variables, image [B,H,W,3] normalised, K [B,3,3], mask [B,H,W] | None)`` with
      ``variables = dict(detector=..., depth=..., w1=[C], depth_offset=[C])`` (flax variables of
      each network, the fusion weight of t1 and the surface-to-centre depth offset per class,
      :mod:`transpose_jax.refine`) returning ``dict(scores [B,k], labels [B,k] int32,
      boxes [B,k,4] xyxy pixels, R [B,k,3,3], quaternion [B,k,4], t [B,k,3], t1, t2,
      t1_valid [B,k] bool, depth [B,H/4,W/4])``.
    """

    if detector is None and depth_net is None:
        raise ValueError("make_predict_fn: give a detector, a depth network or both")

    def predict(variables, image, K, mask=None):
        h, w = image.shape[1:3]
        if depth_net is not None:
            depth = depth_net.apply(variables["depth"], image, train=False)
            if detector is None:
                return dict(depth=depth)
        out = detector.apply(variables["detector"], image, mask, train=False, K=K)
        probs = jax.nn.softmax(out["logits"], axis=-1)[..., :-1]
        scores, labels = probs.max(-1), probs.argmax(-1).astype(jnp.int32)
        xyxy = box_ops.to_real_pixels(out["boxes"], mask, (h, w))
        t2 = out["t"]
        if depth_net is None:
            t, t1, ok = t2, t2, jnp.zeros(t2.shape[:2], bool)
        else:
            w1 = jnp.asarray(variables["w1"], jnp.float32)[labels]
            offset = jnp.asarray(variables["depth_offset"], jnp.float32)[labels]
            t, t1, ok = jax.vmap(
                lambda bx, d, k, t2_i, w_i, o_i: refine.refine_translation(
                    bx, d, k, (h, w), t2_i, w_i, window=window, depth_offset=o_i, fusion=fusion
                )
            )(xyxy, depth, K, t2, w1, offset)
        k = scores.shape[1] if top_k is None else min(top_k, scores.shape[1])
        order = jnp.argsort(-scores, axis=1)[:, :k]

        def take(x):
            idx = order.reshape(*order.shape, *([1] * (x.ndim - 2)))
            return jnp.take_along_axis(x, idx, axis=1)

        R = take(out["R"])
        result = dict(
            scores=take(scores),
            labels=take(labels),
            boxes=take(xyxy),
            R=R,
            quaternion=geometry.matrix_to_quaternion(R),
            t=take(t),
            t1=take(t1),
            t2=take(t2),
            t1_valid=take(ok),
        )
        if depth_net is not None:
            result["depth"] = depth
        return result

    return jax.jit(predict)


# ------------------------------------------------------------------------------ intrinsics


class IntrinsicsError(DatasetError):
    """An intrinsics file that cannot be read; the message names the file and the field."""


#: Fields of an intrinsics file that hold lens distortion: OpenCV / ROS arrays and single terms.
DISTORTION_FIELDS = ("distortion_coefficients", "dist_coeffs", "dist_coeff", "distortion", "dist",
                     "D", "k1", "k2", "k3", "k4", "p1", "p2")  # fmt: skip


def _matrix(value: Any, path: pathlib.Path, field: str) -> np.ndarray:
    """``value`` as a ``[3, 3]`` camera matrix (9 numbers row-major, or 3x3), in pixels.

    Raises:
      IntrinsicsError: non-numeric, not 9 values, or no camera matrix
        (:func:`transpose_jax.data.io.check_camera_matrix`: finite, bottom row [0, 0, 1] (else
        a hint that it is transposed), fx, fy > 0).
    """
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
                "(cv2.undistort with this K and these coefficients, or a rectified ROS "
                "image_rect stream) and give the undistorted images' K with the distortion "
                "field removed or zero"
            )


def _from_mapping(d: Any, path: pathlib.Path, where: str = "") -> np.ndarray | None:
    if not isinstance(d, Mapping):
        return None
    K = None
    for key in ("K", "cam_K", "intrinsic_matrix", "camera_matrix"):
        if key in d:
            value = d[key]
            if isinstance(value, Mapping):  # ROS camera_info / OpenCV YAML: {rows, cols, data}
                if "data" not in value:
                    raise IntrinsicsError(f"{path}: field {where}{key} has no 'data'")
                value = value["data"]
            K = _matrix(value, path, where + key)
            break
    if K is None and all(k in d for k in ("fx", "fy", "cx", "cy")):
        K = _matrix([[d["fx"], 0, d["cx"]], [0, d["fy"], d["cy"]], [0, 0, 1]], path, where + "fx")
    if K is not None:
        _check_distortion(d, path, where)
    return K


#: Fields that give the image size a camera matrix belongs to: (width, height) names.
SIZE_FIELDS = (("width", "height"), ("image_width", "image_height"))


def _check_size(
    K: np.ndarray, d: Any, path: pathlib.Path, image_hw: tuple[int, int] | None
) -> np.ndarray:
    """``K`` if it fits an image of ``image_hw`` (H, W): the size the file declares beside it
    (BOP ``camera.json``'s ``width, height``, ROS ``image_width, image_height``) must be the
    image's, and the principal point must lie inside the image."""
    if image_hw is None:
        return K
    h, w = (int(x) for x in image_hw)
    for fw, fh in SIZE_FIELDS:
        if isinstance(d, Mapping) and fw in d and fh in d and (int(d[fw]), int(d[fh])) != (w, h):
            raise IntrinsicsError(
                f"{path}: the camera matrix is for {d[fw]}x{d[fh]} images (fields {fw}, {fh}), "
                f"the image is {w}x{h}; give the intrinsics of this resolution"
            )
    if not (0 <= K[0, 2] <= w and 0 <= K[1, 2] <= h):
        log.warning("%s: the principal point (%g, %g) lies outside the %dx%d image: a camera "
                    "matrix for another resolution? (a crop of the image may be one)",
                    path, K[0, 2], K[1, 2], w, h)  # fmt: skip
    return K


def load_intrinsics(
    path: str | pathlib.Path, image_id: int | None = None, image_hw: tuple[int, int] | None = None
) -> np.ndarray:
    """Read a ``[3, 3]`` camera matrix from JSON or YAML.

    Accepted: a top-level ``K`` / ``cam_K`` (9 numbers, row-major, or 3x3), ``fx, fy, cx, cy``,
    a ROS ``camera_info`` YAML (``camera_matrix: {data: [...]}``), or a BOP ``scene_camera.json``
    (``{"<im_id>": {"cam_K": [...]}}``: the entry of ``image_id``, or its only entry). With
    ``image_hw`` (H, W) the matrix must fit that image (:data:`SIZE_FIELDS`, principal point).

    Raises:
      IntrinsicsError: naming the file and the missing or malformed field (a matrix that is no
        camera matrix, e.g. a transposed one), non-zero distortion coefficients beside it
        (:data:`DISTORTION_FIELDS`: the images must be undistorted first), or a size mismatch.
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise IntrinsicsError(f"intrinsics file not found: {path}")
    text = path.read_text()
    try:
        if path.suffix.lower() in (".yaml", ".yml"):
            import yaml

            data = yaml.safe_load(text)
        else:
            data = json.loads(text)
    except Exception as e:
        raise IntrinsicsError(f"{path}: cannot parse ({e})") from None
    K = _from_mapping(data, path)
    if K is not None:
        return _check_size(K, data, path, image_hw)
    if isinstance(data, Mapping) and data and all(str(k).isdigit() for k in data):
        if not any(isinstance(v, Mapping) and "cam_K" in v for v in data.values()):
            raise IntrinsicsError(
                f"{path}: not a camera file: its numbered entries have no 'cam_K' (expected a "
                "BOP scene_camera.json or camera.json, a ROS camera_info YAML, or a JSON with K, "
                "camera_matrix or fx/fy/cx/cy)"
            )
        if image_id is None and len(data) > 1:
            raise IntrinsicsError(
                f"{path}: a scene_camera.json with {len(data)} entries; name the image by its "
                "BOP id (file stem such as 000042.png) so that its entry can be chosen"
            )
        key = str(image_id) if image_id is not None else next(iter(data))
        if key not in data:
            raise IntrinsicsError(f"{path}: no entry for image id {key}")
        K = _from_mapping(data[key], path, f"{key}.")
        if K is not None:
            return _check_size(K, data[key], path, image_hw)
        raise IntrinsicsError(f"{path}: entry {key} has no field 'cam_K'")
    raise IntrinsicsError(
        f"{path}: no camera matrix found (expected a field K, cam_K, camera_matrix or fx/fy/cx/cy)"
    )


# ---------------------------------------------------------------------------- loading a run


#: The run's class names, diameters, symmetries and model points (:func:`save_model_info`).
MODEL_INFO_FILE = "models.json"


def load_run(config: Any, workdir: str | pathlib.Path, step: int | None = None) -> dict[str, Any]:
    """The inference variables of a training run: ``dict(detector, depth, w1, depth_offset)``,
    with only the networks the run trained (``config.train.stage``) and the refinement's
    ``w1`` / ``depth_offset`` only when it trained both.

    Restores the newest (or ``step``) checkpoint of ``workdir`` and the refinement calibration
    (``w1`` and ``depth_offset`` per class) from ``workdir/calibration.json``, written at the end
    of training. Without it, ``config.refine.w1`` is used when it is ≥ 0, else an even 0.5, and
    no depth offset, with a warning that gives the command calibrating the run at its step. The
    loss weights of ``config`` play no part: a run trained with your own loss terms loads.

    Raises:
      FileNotFoundError: ``workdir`` holds no checkpoint (or not at ``step``).
      CheckpointMismatch: the checkpoint is of other networks than ``config`` builds.
    """
    workdir = pathlib.Path(workdir)
    out, step_restored = restore_networks(config, workdir, step)
    if "detector" in out and "depth" in out:
        w1, offset = _calibration(config, workdir, int(config.model.num_classes), step_restored)
        out.update(w1=jnp.asarray(w1, jnp.float32), depth_offset=jnp.asarray(offset, jnp.float32))
    return out


def restore_networks(
    config: Any, workdir: str | pathlib.Path, step: int | None = None
) -> tuple[dict[str, dict[str, Any]], int]:
    """``({network: dict(params, batch_stats)}, step)`` of the newest (or ``step``) checkpoint of
    the run in ``workdir``, for the networks ``config.train.stage`` builds.

    Raises:
      FileNotFoundError: ``workdir`` holds no checkpoint (or not at ``step``).
      CheckpointMismatch: the checkpoint is of other networks than ``config`` builds.
    """
    from transpose_jax import train as train_lib
    from transpose_jax.checkpoint import Checkpointer, CheckpointMismatch

    workdir = pathlib.Path(workdir)
    if not (workdir / "checkpoints").is_dir():
        raise FileNotFoundError(
            f"{workdir / 'checkpoints'} not found: is --workdir a training run?"
        )
    task = train_lib.build_task(config, for_training=False)
    mesh = train_lib.make_mesh(jax.local_devices()[:1])
    ckpt = Checkpointer(workdir / "checkpoints", keep=1000, async_save=False, read_only=True)
    try:
        state, _ = ckpt.restore(train_lib.abstract_state(task, mesh), step)
    except CheckpointMismatch as e:
        raise CheckpointMismatch(
            f"{e}. A run evaluates with its own config: leave out --config (then "
            f"{workdir / 'config.json'} is used) or give the config and flags it trained with"
        ) from None
    finally:
        ckpt.close()
    networks = {
        name: dict(params=state.params[name], batch_stats=state.batch_stats[name])
        for name in task.modules
    }
    return networks, int(state.step)


def _newest_step(workdir: pathlib.Path) -> int | None:
    """The step of the newest checkpoint folder of a run (``checkpoints/<step>``), or None."""
    folder = workdir / "checkpoints"
    steps = [int(p.name) for p in folder.iterdir() if p.name.isdigit()] if folder.is_dir() else []
    return max(steps, default=None)


def _retrain_hint(workdir: pathlib.Path, step: int | None, what: str) -> str:
    """How to write a run's ``calibration.json`` / ``models.json`` again (README, train.py): the
    run's own bin/train command at the step its checkpoint holds only calibrates."""
    steps = "STEP (the newest folder in checkpoints/)" if step is None else str(step)
    return (
        f"delete it and run the command that trained the run again with --workdir {workdir} "
        f"--config.train.steps={steps} (bin/train --config <its config file> <its flags>): at "
        f"the step its checkpoint holds, training is not repeated and {what}"
    )


def _calibration(
    config: Any, workdir: pathlib.Path, num_classes: int, step: int
) -> tuple[np.ndarray, np.ndarray]:
    """The refinement's ``(w1, depth_offset)``, ``[num_classes]`` each (depth offset in metres),
    from ``workdir/calibration.json``, else ``config.refine.w1`` (or 0.5) and no offset.

    Raises:
      DatasetError: ``calibration.json`` is truncated or not JSON, or ``w1`` / ``depth_offset``
        are missing, non-numeric, non-finite or not 1 or ``num_classes`` values; the message
        names the file and says how to calibrate the run again.
    """
    path = workdir / "calibration.json"
    if path.is_file():
        hint = _retrain_hint(workdir, step, "the calibration is written again")
        try:
            saved = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise DatasetError(f"{path}: truncated or invalid JSON ({e}); {hint}") from None
        if not isinstance(saved, Mapping):
            raise DatasetError(f"{path}: expected an object with w1 and depth_offset; {hint}")
        fitted = saved.get("fusion", "translation")  # files before the option: eq. 14
        if fitted != config.refine.fusion:
            raise DatasetError(
                f"{path}: field 'fusion' is {fitted!r}, but config.refine.fusion is "
                f"{config.refine.fusion!r}: the weights were fitted for the other fusion. Use "
                f"--config.refine.fusion={fitted}, or, to fit them for "
                f"{config.refine.fusion!r}, {hint} (with --config.refine.fusion="
                f"{config.refine.fusion})"
            )
        values = []
        for key in ("w1", "depth_offset"):
            try:
                v = np.asarray(saved[key], np.float32)
                v = (
                    np.broadcast_to(v, (num_classes,)).copy()
                    if v.size in (1, num_classes)
                    else None
                )
            except (KeyError, TypeError, ValueError):
                v = None
            if v is None or not np.isfinite(v).all():
                got = f"is {saved[key]!r}" if key in saved else "is missing"
                raise DatasetError(
                    f"{path}: field {key!r} {got}, expected 1 or "
                    f"{num_classes} finite numbers (config.model.num_classes); {hint}"
                )
            values.append(v)
        w1, offset = values
        log.info(
            "refinement from %s: w1 %s, depth offset (m) %s",
            path,
            np.round(w1, 3).tolist(),
            np.round(offset, 4).tolist(),
        )
        return w1, offset
    w = float(config.refine.w1)
    if w < 0:
        log.warning(
            "%s missing (the run stopped before its calibration) and config.refine.w1 < 0: "
            "fusing t1 and t2 with w1 = 0.5, no depth offset. To calibrate the run at its step %d "
            "on the validation split: bin/train with its config and --workdir %s "
            "--config.train.steps=%d",
            path, step, workdir, step,
        )  # fmt: skip
        w = 0.5
    return np.full(num_classes, w, np.float32), np.zeros(num_classes, np.float32)


# ------------------------------------------------------------------------- model information


def save_model_info(workdir: str | pathlib.Path, models: Mapping[str, Any]) -> pathlib.Path:
    """Write ``workdir/models.json``: class names, diameters, symmetry flags and the model-frame
    bounding box of each class (for overlays), so that a run predicts without its dataset."""
    points = np.asarray(models["points"], np.float64)
    info = dict(
        names=[str(n) for n in models["names"]],
        diameter=np.asarray(models["diameter"], float).tolist(),
        symmetric=np.asarray(models["symmetric"], bool).tolist(),
        bbox_min=points.min(axis=1).tolist(),
        bbox_max=points.max(axis=1).tolist(),
    )
    path = pathlib.Path(workdir) / MODEL_INFO_FILE
    path.write_text(json.dumps(info, indent=1))
    return path


def load_model_info(workdir: str | pathlib.Path, num_classes: int | None = None) -> dict[str, Any]:
    """Read ``workdir/models.json`` (see :func:`save_model_info`).

    Args:
      workdir: the run folder.
      num_classes: the class count the file must describe (``config.model.num_classes``), or
        None to take the count of its ``names``.
    Raises:
      FileNotFoundError: no ``models.json`` in ``workdir``.
      DatasetError: truncated or invalid JSON, or a field missing or of the wrong length (names,
        diameter and symmetric one per class, bbox_min and bbox_max 3 numbers per class); the
        message names the file and says how bin/train writes it again.
    """
    workdir = pathlib.Path(workdir)
    path = workdir / MODEL_INFO_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path} not found: is {workdir} a training run folder?")
    hint = _retrain_hint(workdir, _newest_step(workdir), "models.json is written again")
    try:
        info = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(f"{path}: truncated or invalid JSON ({e}); {hint}") from None
    if not isinstance(info, Mapping) or not isinstance(info.get("names"), list):
        raise DatasetError(f"{path}: expected an object with a list 'names'; {hint}")
    n = len(info["names"]) if num_classes is None else int(num_classes)
    for key, shape in (("names", (n,)), ("diameter", (n,)), ("symmetric", (n,)),
                       ("bbox_min", (n, 3)), ("bbox_max", (n, 3))):  # fmt: skip
        value = info.get(key)
        try:
            ok = np.shape(value) == shape and (key == "names" or np.isfinite(
                np.asarray(value, np.float64)).all())  # fmt: skip
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise DatasetError(
                f"{path}: field {key!r} is {'missing' if value is None else np.shape(value)}, "
                f"expected shape {shape} ({n} classes"
                + ("" if num_classes is None else ", config.model.num_classes")
                + f"); {hint}"
            )
    return dict(info)


# ------------------------------------------------------------------------------- drawing

_EDGES = [
    (0, 1),
    (1, 3),
    (3, 2),
    (2, 0),
    (4, 5),
    (5, 7),
    (7, 6),
    (6, 4),
    (0, 4),
    (1, 5),
    (2, 6),
    (3, 7),
]
_PALETTE = [
    (230, 25, 75),
    (60, 180, 75),
    (255, 225, 25),
    (0, 130, 200),
    (245, 130, 48),
    (145, 30, 180),
    (70, 240, 240),
    (240, 50, 230),
]


def draw_overlay(
    image: np.ndarray,
    detections: Sequence[Mapping[str, Any]],
    K: np.ndarray,
    info: Mapping[str, Any],
) -> np.ndarray:
    """Draw each detection's projected 3D bounding box, its axes (x red, y green, z blue), class
    and score on a copy of ``image`` (uint8 RGB ``[H, W, 3]``, the frame ``K`` belongs to)."""
    out = np.ascontiguousarray(image.copy())
    for det in detections:
        c = int(det["label"])
        lo, hi = np.asarray(info["bbox_min"][c]), np.asarray(info["bbox_max"][c])
        corners = np.array(
            [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
        )
        R, t = np.asarray(det["R"]), np.asarray(det["t"])
        if t[2] <= 1e-3:
            continue
        axis_len = 0.5 * float(np.max(hi - lo))
        pts3 = np.concatenate([corners, [[0, 0, 0]], np.eye(3) * axis_len]) @ R.T + t
        uv = np.asarray(geometry.project(pts3, K))
        colour = _PALETTE[c % len(_PALETTE)]
        pix = np.round(uv).astype(np.int32)
        for i, j in _EDGES:
            cv2.line(out, tuple(pix[i]), tuple(pix[j]), colour, 1, cv2.LINE_AA)
        for axis, axis_colour in zip(
            range(3), [(255, 0, 0), (0, 255, 0), (0, 0, 255)], strict=True
        ):
            cv2.line(out, tuple(pix[8]), tuple(pix[9 + axis]), axis_colour, 2, cv2.LINE_AA)
        x1, y1 = int(det["box"][0]), int(det["box"][1])
        cv2.putText(
            out,
            f"{det['class']} {det['score']:.2f}",
            (x1, max(10, y1 - 3)),
            cv2.FONT_HERSHEY_SIMPLEX,
            0.35,
            colour,
            1,
            cv2.LINE_AA,
        )
    return out


def colour_depth(depth: np.ndarray, max_depth: float | None = None) -> np.ndarray:
    """Depth in metres ``[H, W]`` (0 = invalid, black) -> uint8 RGB with the turbo colour map."""
    depth = np.asarray(depth, np.float32)
    valid = depth > 0
    top = max_depth if max_depth is not None else (depth[valid].max() if valid.any() else 1.0)
    scaled = np.clip(depth / max(top, 1e-6), 0, 1)
    rgb = cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1]
    rgb = rgb.copy()
    rgb[~valid] = 0
    return rgb


# ------------------------------------------------------------------------------ the predictor


def input_to_image(boxes: np.ndarray, K_image: np.ndarray, K_input: np.ndarray) -> np.ndarray:
    """Pixel boxes ``[..., 4]`` (xyxy) of the resized network input back to the original image.

    The resize (``pipeline.resize``) maps ``u' = (u + ½)·s − ½ − o``; ``s`` and the crop offset
    ``o`` are read off the two intrinsics (``fx' = s·fx``, ``cx' = (cx + ½)·s − ½ − o``), so it
    serves ``fit`` (o = 0) and ``crop`` alike.
    """
    s = np.array([K_input[0, 0] / K_image[0, 0], K_input[1, 1] / K_image[1, 1]])
    o = (np.array([K_image[0, 2], K_image[1, 2]]) + 0.5) * s - 0.5 - K_input[:2, 2]
    s4, o4 = np.tile(s, 2), np.tile(o, 2)
    return (np.asarray(boxes, np.float64) + 0.5 + o4) / s4 - 0.5


class Predictor:
    """A trained run ready for images of any size: resize with K updated, predict, map back.

    Args:
      config: the run's config (``config_lib.load_config``).
      workdir: the training run folder (checkpoints, ``calibration.json``, ``models.json``).
      score_threshold: detections below it are dropped from :meth:`__call__`'s list.
    """

    def __init__(self, config: Any, workdir: str | pathlib.Path, *, score_threshold: float = 0.5):
        from transpose_jax.models.depth import DepthNetwork
        from transpose_jax.models.detector import TransPose

        self.config = config
        self.image_size = tuple(int(s) for s in config.data.image_size)
        self.score_threshold = score_threshold
        self.resize_mode = str(config.data.resize_mode)
        if config.train.stage != "both":
            raise ValueError(
                f"{workdir}: trained config.train.stage={config.train.stage!r}; prediction needs "
                "a run that trained both networks (train.stage=both); bin/evaluate scores "
                "either network alone"
            )
        self.info = load_model_info(workdir, int(config.model.num_classes))
        self.variables = load_run(config, workdir)
        self.fn = make_predict_fn(
            TransPose(**config.model.to_dict()),
            DepthNetwork(**config.depth.to_dict()),
            window=int(config.refine.window),
            fusion=str(config.refine.fusion),
        )

    def prepare(self, image: np.ndarray, K: np.ndarray) -> dict[str, Any]:
        """Resize one image as training did (``config.data.resize_mode``: ``fit`` keeps all of it,
        padding bottom/right; ``crop`` keeps the centre window) and normalise it."""
        from transpose_jax.data import pipeline

        record = dict(
            id="input",
            image=image,
            depth=np.zeros(image.shape[:2], np.float32),
            K=K,
            boxes=np.zeros((0, 4)),
            labels=np.zeros(0, np.int32),
            R=np.zeros((0, 3, 3)),
            t=np.zeros((0, 3)),
            visib_fract=np.zeros(0),
        )
        return pipeline.make_example(
            record, image_size=self.image_size, max_objects=1, resize_mode=self.resize_mode
        )

    def __call__(self, image: np.ndarray, K: np.ndarray) -> tuple[list[dict[str, Any]], np.ndarray]:
        """Detections (above the threshold, best first) and the depth map of one RGB image.

        Args:
          image: uint8 ``[H, W, 3]`` RGB, any size (resized to the config's, K adjusted).
          K: ``[3, 3]`` intrinsics of ``image``.
        Returns:
          (a list of dicts with class, label, score, box (xyxy pixels of ``image``), R,
          quaternion (w, x, y, z), t, t1, t2 (metres), t1_valid; the depth map [H/4, W/4] of
          the network input, metres).
        """
        example = self.prepare(image, K)
        out = self.fn(
            self.variables, example["image"][None], example["K"][None], example["mask"][None]
        )
        out = jax.device_get(out)
        dets = []
        for q in range(out["scores"].shape[1]):
            score = float(out["scores"][0, q])
            if score < self.score_threshold:
                break
            box = input_to_image(out["boxes"][0, q], K, example["K"])
            label = int(out["labels"][0, q])
            dets.append(
                dict(
                    **{"class": self.info["names"][label]},
                    label=label,
                    score=score,
                    box=[float(v) for v in box],
                    R=out["R"][0, q].tolist(),
                    quaternion=out["quaternion"][0, q].tolist(),
                    t=out["t"][0, q].tolist(),
                    t1=out["t1"][0, q].tolist(),
                    t2=out["t2"][0, q].tolist(),
                    t1_valid=bool(out["t1_valid"][0, q]),
                )
            )
        return dets, out["depth"][0]


# ------------------------------------------------------------------------------ command line


def list_inputs(spec: str) -> list[pathlib.Path]:
    """An image, a folder of images, or a text file listing one image path per line.

    Raises:
      FileNotFoundError: naming ``--input``: no such path, a folder without images, a list
        without entries, or listed images that do not exist.
    """
    path = pathlib.Path(spec)
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not files:
            raise FileNotFoundError(f"--input {spec}: folder holds no image ({IMAGE_SUFFIXES})")
        return files
    if not path.is_file():
        raise FileNotFoundError(f"--input {spec}: no such file or folder")
    if path.suffix.lower() == ".txt":
        lines = [ln.strip() for ln in path.read_text().splitlines() if ln.strip()]
        if not lines:
            raise FileNotFoundError(f"--input {spec}: the list names no image (one path a line)")
        files = [
            (path.parent / ln) if not pathlib.Path(ln).is_absolute() else pathlib.Path(ln)
            for ln in lines
        ]
        missing = [str(f) for f in files if not f.is_file()]
        if missing:
            raise FileNotFoundError(f"--input {spec}: listed images not found: {missing[:5]}")
        return files
    return [path]


def output_names(paths: Sequence[pathlib.Path]) -> list[str]:
    """The name each input's outputs take (``<name>.json``, ``_overlay.png``, ``_depth.png``):
    its stem, or where stems repeat (``000001.png`` of several BOP scenes) its path below the
    inputs' common folder, joined with ``_`` (``000048_rgb_000001``), so no output overwrites
    another."""
    stems = [p.stem for p in paths]
    if len(set(stems)) == len(stems):
        return stems
    resolved = [p.absolute() for p in paths]
    common = pathlib.Path(os.path.commonpath([p.parent for p in resolved]))
    return ["_".join(p.relative_to(common).with_suffix("").parts) for p in resolved]


def _image_id(path: pathlib.Path) -> int | None:
    return int(path.stem) if path.stem.isdigit() else None


def build_parser() -> argparse.ArgumentParser:
    from transpose_jax import config as config_lib

    p = argparse.ArgumentParser(
        prog="bin/predict",
        description="Detect objects and estimate their 6D poses in RGB images with a trained run.",
    )
    config_lib.add_arguments(p, config_from_run=True)
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--input", help="an image, a folder of images, or a .txt list of image paths")
    src.add_argument("--video", help="a video file, or a camera device number (e.g. 0)")
    p.add_argument(
        "--intrinsics",
        required=True,
        help="camera matrix: JSON/YAML with K, cam_K, fx/fy/cx/cy or camera_matrix, "
        "or a BOP scene_camera.json (entry chosen by the image's numeric stem)",
    )
    p.add_argument("--out", required=True, help="output folder (JSON, overlay and depth PNGs)")
    p.add_argument(
        "--score-threshold",
        type=float,
        default=0.5,
        help="drop detections scoring below this (default 0.5)",
    )
    p.add_argument(
        "--max-frames",
        type=int,
        default=0,
        help="--video: stop after this many frames (0 = until the end)",
    )
    return p


def _imwrite(path: pathlib.Path, rgb: np.ndarray) -> None:
    """Write a uint8 RGB image; cv2.imwrite's False (a full disk, no permission) raises.

    Raises:
      OSError: naming ``path``.
    """
    try:
        ok = cv2.imwrite(str(path), rgb[..., ::-1])
    except cv2.error as e:
        raise OSError(f"{path}: cannot write the image ({e})") from None
    if not ok:
        raise OSError(f"{path}: cv2.imwrite failed (disk full, no permission, or not a file?)")


def _write(out_dir: pathlib.Path, name: str, image, K, dets, depth, info, note) -> None:
    """Write ``<name>.json``, ``<name>_overlay.png`` and ``<name>_depth.png`` into ``out_dir``.

    Raises:
      OSError: a file that cannot be written, naming it.
    """
    record = dict(image=name, K=np.asarray(K).tolist(), detections=dets)
    if note:
        record["note"] = note
    (out_dir / f"{name}.json").write_text(json.dumps(record, indent=1))
    _imwrite(out_dir / f"{name}_overlay.png", draw_overlay(image, dets, K, info))
    _imwrite(out_dir / f"{name}_depth.png", colour_depth(depth))


def main(argv: Sequence[str] | None = None) -> int:
    from transpose_jax import config as config_lib
    from transpose_jax import logs
    from transpose_jax.data.io import read_rgb

    parser = build_parser()
    args, config = config_lib.parse_args(parser, argv)
    logs.setup_logging(args.verbosity)
    out_dir = pathlib.Path(args.out)
    if out_dir.exists() and not out_dir.is_dir():
        parser.error(f"--out {args.out}: exists and is not a folder; give an output folder")
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        parser.error(f"--out {args.out}: cannot create the output folder ({e})")
    try:
        predictor = Predictor(config, args.workdir, score_threshold=args.score_threshold)
        inputs = list_inputs(args.input) if args.input else []
        if args.input:
            for path, name in zip(inputs, output_names(inputs), strict=True):
                image = read_rgb(path)
                K = load_intrinsics(args.intrinsics, _image_id(path), image.shape[:2])
                note = _resize_note(image.shape[:2], predictor.image_size)
                dets, depth = predictor(image, K)
                _write(out_dir, name, image, K, dets, depth, predictor.info, note)
                log.info("%s: %d detections%s", path.name, len(dets), f" ({note})" if note else "")
            return 0
        return _run_video(args, predictor, out_dir)
    except (OSError, IntrinsicsError, ValueError) as e:  # FileNotFoundError is an OSError
        parser.error(str(e))
    return 2


def _resize_note(hw: tuple[int, int], size: tuple[int, int]) -> str:
    if tuple(hw) == tuple(size):
        return ""
    return f"resized from {hw[1]}x{hw[0]} to fit {size[1]}x{size[0]}; K adjusted"


def _run_video(args: argparse.Namespace, predictor: Predictor, out_dir: pathlib.Path) -> int:
    source = int(args.video) if args.video.isdigit() else args.video
    if not isinstance(source, int) and not pathlib.Path(source).is_file():
        raise FileNotFoundError(f"--video {args.video}: no such file")
    cap = cv2.VideoCapture(source)
    if not cap.isOpened():
        raise ValueError(f"--video {args.video}: cannot be opened")
    K, writer, frames, start = None, None, 0, time.perf_counter()
    try:
        while args.max_frames <= 0 or frames < args.max_frames:
            ok, bgr = cap.read()
            if not ok:
                break
            image = np.ascontiguousarray(bgr[..., ::-1])
            if K is None:  # the frames' size is known from the first one
                K = load_intrinsics(args.intrinsics, image_hw=image.shape[:2])
            dets, _ = predictor(image, K)
            overlay = draw_overlay(image, dets, K, predictor.info)
            if writer is None:
                h, w = overlay.shape[:2]
                writer = cv2.VideoWriter(
                    str(out_dir / "overlay.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 30, (w, h)
                )
                if not writer.isOpened():
                    raise OSError(f"{out_dir / 'overlay.mp4'}: cannot be opened for writing")
            writer.write(overlay[..., ::-1])
            frames += 1
            if frames == 1:
                start = time.perf_counter()  # the first frame includes the compile
            elif frames % 10 == 0:
                log.info(
                    "frame %d: %d detections, %.1f FPS",
                    frames,
                    len(dets),
                    (frames - 1) / (time.perf_counter() - start),
                )
    finally:
        cap.release()
        if writer is not None:
            writer.release()
    fps = (frames - 1) / max(time.perf_counter() - start, 1e-9) if frames > 1 else 0.0
    print(f"{frames} frames, {fps:.1f} FPS (after the first frame) -> {out_dir / 'overlay.mp4'}")
    return 0
