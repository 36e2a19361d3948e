"""What a training run's folder holds for inference, read and written.

``checkpoints/`` (the networks, :mod:`transpose_jax.checkpoint`), ``calibration.json`` (the
refinement's fusion weight w1 of eq. 14, or of the depths alone, ``refine.fusion``, and its depth
offset per class, written by ``validation.calibrate_refinement``), ``models.json`` (class names,
diameters, symmetries and model bounding boxes, so that a run predicts without its dataset) and
``camera.json`` (the intrinsics its training images had at the network input: the camera whose
focal length its regressed depth and depth maps are learned for).
``bin/evaluate``, ``bin/predict`` and ``config.train.init_<network>`` read them through here; a
damaged or missing file is named with the command that writes it again.
"""

from __future__ import annotations

import json
import logging
import math
import pathlib
from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from transpose_jax import optim
from transpose_jax.atomic import write_atomic
from transpose_jax.data import io
from transpose_jax.data.io import DatasetError

log = logging.getLogger(__name__)


#: The run's class names, diameters, symmetries and model points (:func:`save_model_info`).
MODEL_INFO_FILE = "models.json"
#: The network-input intrinsics of the run's training images (:func:`save_camera_info`).
CAMERA_FILE = "camera.json"


#: The refinement's weights, written at the end of training (``train._write_calibration``).
CALIBRATION_FILE = "calibration.json"


class RestoredCheckpoint(NamedTuple):
    """Which checkpoint of a run was read: its ``step`` and whose ``parameters``, ``"average"``
    (the moving average of a run with ``optimizer.ema_decay`` > 0) or ``"own"`` (the step's own:
    a run without the average, or ``eval.use_ema=False``). ``bin/evaluate`` records it in
    ``results.json`` and ``bin/predict`` in each image's JSON (``._asdict()``)."""

    step: int
    parameters: str


def load_run(
    config: Any, workdir: str | pathlib.Path, step: int | None = None
) -> tuple[dict[str, Any], RestoredCheckpoint]:
    """The inference variables of a training run, ``dict(detector, depth, w1, depth_offset)``,
    with only the networks the run trained (``config.train.stage``) and the refinement's
    ``w1`` / ``depth_offset`` only when it trained both, and which checkpoint they are
    (:class:`RestoredCheckpoint`).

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
    out, restored = restore_networks(config, workdir, step)
    if "detector" in out and "depth" in out:
        w1, offset = _calibration(config, workdir, int(config.model.num_classes), restored.step)
        out.update(w1=jnp.asarray(w1, jnp.float32), depth_offset=jnp.asarray(offset, jnp.float32))
    return out, restored


def restore_networks(
    config: Any, workdir: str | pathlib.Path, step: int | None = None
) -> tuple[dict[str, dict[str, Any]], RestoredCheckpoint]:
    """``({network: dict(params, batch_stats)}, RestoredCheckpoint)`` of the newest (or
    ``step``) checkpoint of the run in ``workdir``, for the networks ``config.train.stage``
    builds. A run that kept an average of its parameters (``config.optimizer.ema_decay`` > 0)
    gives the average, unless ``config.eval.use_ema`` is False.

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
    use_ema = bool(config.eval.use_ema)
    ckpt = Checkpointer(workdir / "checkpoints", keep=1000, async_save=False, read_only=True)
    try:
        state, _ = ckpt.restore(
            train_lib.abstract_state(task, mesh),
            step,
            only=inference_arrays(use_ema and float(config.optimizer.ema_decay) > 0),
        )
    except CheckpointMismatch as e:
        raise CheckpointMismatch(
            f"{e}. A run evaluates with its own config: leave out --config (then "
            f"{workdir / 'config.json'} is used) or give the config and flags it trained with"
        ) from None
    finally:
        ckpt.close()
    params = optim.inference_params(state.opt_state, state.params, use_ema=use_ema)
    if params is not state.params:
        log.info("%s step %d: the parameters' average (optimizer.ema_decay=%s; "
                 "--config.eval.use_ema=False for the step's own)", workdir, int(state.step),
                 config.optimizer.ema_decay)  # fmt: skip
    elif optim.inference_params(state.opt_state, state.params) is not state.params:
        log.warning("%s step %d: the step's own parameters, not their average "
                    "(eval.use_ema=False); the refinement's calibration.json was fitted with "
                    "the average", workdir, int(state.step))  # fmt: skip
    networks = {
        name: dict(params=params[name], batch_stats=state.batch_stats[name])
        for name in task.modules
    }
    whose = "own" if params is state.params else "average"
    return networks, RestoredCheckpoint(step=int(state.step), parameters=whose)


def inference_arrays(average: bool) -> Callable[[str], bool]:
    """Which checkpoint arrays inference reads (``Checkpointer.restore``'s ``only``): the step,
    the batch statistics, and either the parameters or, with ``average``, their average
    (``optim.ParamsEmaState.params_ema``); never Adam's moments nor the key. Of the paper's
    ``ycbv_paper`` state that is a third, or a quarter with ``optimizer.ema_decay``."""

    def wanted(path: str) -> bool:
        if path == "step" or path.startswith("batch_stats/"):
            return True
        if average:
            return path.startswith("opt_state/") and "/params_ema/" in path
        return path.startswith("params/")

    return wanted


def _newest_step(workdir: pathlib.Path) -> int | None:
    """The step of the newest checkpoint folder of a run (``checkpoints/<step>``), or None."""
    folder = workdir / "checkpoints"
    steps = [int(p.name) for p in folder.iterdir() if p.name.isdecimal()] if folder.is_dir() else []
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


def refinement_source(config: Any, workdir: str | pathlib.Path) -> str:
    """Where :func:`load_run`'s refinement weights come from, in words, for the records of an
    evaluation (``results.json`` ``refinement``): ``calibration.json`` and the step it was
    fitted at, ``config.refine.w1`` fixing the weight, or neither (w1 = 0.5, no depth offset:
    the refined tables are then of no calibration)."""
    path = pathlib.Path(workdir) / CALIBRATION_FILE
    fixed = float(config.refine.w1) >= 0
    if path.is_file():
        step = json.loads(path.read_text()).get("step")  # read and checked by load_run
        at = f"step {step}" if step is not None else "a step it does not record"
        fitted = f"{CALIBRATION_FILE} (fitted at {at})"
        return f"w1 = config.refine.w1, depth offsets of {fitted}" if fixed else fitted
    if fixed:
        return "w1 = config.refine.w1, no depth offset (no calibration.json)"
    return "no calibration.json: w1 = 0.5, no depth offset (uncalibrated)"


def _calibration(
    config: Any, workdir: pathlib.Path, num_classes: int, step: int
) -> tuple[np.ndarray, np.ndarray]:
    """The refinement's ``(w1, depth_offset)``, ``[num_classes]`` each (depth offset in metres),
    from ``workdir/calibration.json``, else ``config.refine.w1`` (or 0.5) and no offset.

    ``step`` is the restored checkpoint's; a file that records another ``step`` (the one it
    was fitted at) is used with a warning saying how to calibrate this one.

    Raises:
      DatasetError: ``calibration.json`` is truncated or not JSON, or ``w1`` / ``depth_offset``
        are missing, non-numeric, non-finite (``w1`` outside [0, 1]) or not 1 or
        ``num_classes`` values; the message names the file and says how to calibrate the run
        again.
    """
    path = workdir / CALIBRATION_FILE
    if path.is_file():
        hint = _retrain_hint(workdir, step, "the calibration is written again")
        try:
            saved = json.loads(path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise DatasetError(f"{path}: truncated or invalid JSON ({e}); {hint}") from None
        if not isinstance(saved, Mapping):
            raise DatasetError(f"{path}: expected an object with w1 and depth_offset; {hint}")
        fitted = saved.get("fusion", "translation")  # files before the option: eq. 14
        from transpose_jax.refine import FUSIONS

        if fitted not in FUSIONS:
            raise DatasetError(
                f"{path}: field 'fusion' is {fitted!r}, not one of {FUSIONS}: a file edited or "
                f"damaged; {hint}"
            )
        if fitted != config.refine.fusion:
            raise DatasetError(
                f"{path}: field 'fusion' is {fitted!r}, but config.refine.fusion is "
                f"{config.refine.fusion!r}: the weights were fitted for the other fusion. Use "
                f"--config.refine.fusion={fitted}, or, to fit them for "
                f"{config.refine.fusion!r}, {hint} (with --config.refine.fusion="
                f"{config.refine.fusion})"
            )
        window = saved.get("window")  # absent in files written before it was recorded
        if window is not None and window != config.refine.window:
            raise DatasetError(
                f"{path}: field 'window' is {window!r}, but config.refine.window is "
                f"{config.refine.window!r}: the depth offsets were measured on a {window}-pixel "
                f"window. Use --config.refine.window={window}, or, to fit them for "
                f"{config.refine.window}, {hint} (with --config.refine.window="
                f"{config.refine.window})"
            )
        if saved.get("per_class") is not None and saved["per_class"] != config.refine.per_class:
            log.warning(
                "%s was fitted with refine.per_class=%s, config.refine.per_class is %s: using the "
                "file's %s values; to calibrate the other way, %s (with "
                "--config.refine.per_class=%s)", path, saved["per_class"],
                config.refine.per_class, "per-class" if saved["per_class"] else "pooled", hint,
                config.refine.per_class,
            )  # fmt: skip
        values = []
        for key, what in (("w1", "fusion weights in [0, 1] (eq. 14)"),
                          ("depth_offset", "finite numbers (m)")):  # fmt: skip
            try:
                v = np.asarray(saved[key], np.float32)
                v = (
                    np.broadcast_to(v, (num_classes,)).copy()
                    if v.size in (1, num_classes)
                    else None
                )
            except (KeyError, TypeError, ValueError):
                v = None
            # a traced w1 outside [0, 1] would be clipped silently (refine.fuse_translation)
            if v is None or not np.isfinite(v).all() or (key == "w1" and not (
                    (v >= 0) & (v <= 1)).all()):  # fmt: skip
                got = f"is {saved[key]!r}" if key in saved else "is missing"
                raise DatasetError(
                    f"{path}: field {key!r} {got}, expected 1 or "
                    f"{num_classes} {what} (config.model.num_classes); {hint}"
                )
            values.append(v)
        w1, offset = values
        if float(config.refine.w1) >= 0:  # a weight given: it, not the file's, fuses
            fitted_w1 = np.round(w1.astype(np.float64), 3).tolist()
            log.info("config.refine.w1=%s fixes the fusion weight (not %s's w1 %s)",
                     config.refine.w1, path, fitted_w1)  # fmt: skip
            w1 = np.full(num_classes, float(config.refine.w1), np.float32)
        fitted_at = saved.get("step")  # absent in files written before it was recorded
        if fitted_at is not None and fitted_at != step:
            # bin/train calibrates the newest checkpoint only
            how = (
                f"to calibrate step {step}, {_retrain_hint(workdir, step, 'it is calibrated')}"
                if step == _newest_step(workdir)
                else "bin/train calibrates the newest checkpoint only"
            )
            log.warning(
                "%s was fitted on the networks of step %s, not on those of step %d restored "
                "here (a run trained on and stopped before its new calibration, or an older "
                "step): using it anyway; %s",
                path, fitted_at, step, how,
            )  # fmt: skip
        log.info(
            "refinement from %s: w1 %s, depth offset (m) %s",
            path,
            np.round(w1.astype(np.float64), 3).tolist(),
            np.round(offset.astype(np.float64), 4).tolist(),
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
    write_atomic(path, json.dumps(info, indent=1) + "\n")  # rewritten at every start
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
    if n != len(info["names"]):
        raise DatasetError(
            f"config.model.num_classes is {n}, but the run trained {len(info['names'])} classes "
            f"({path} field 'names': {', '.join(map(str, info['names'][:5]))}"
            f"{', …' if len(info['names']) > 5 else ''}): drop the --config.model.num_classes "
            "override (a run predicts and evaluates with the classes it trained)"
        )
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


def save_camera_info(
    workdir: str | pathlib.Path,
    Ks: np.ndarray,
    image_size: tuple[int, int],
    windows: np.ndarray | None = None,
) -> pathlib.Path:
    """Write ``workdir/camera.json``: the network-input intrinsics ``Ks`` ``[n, 3, 3]`` of the
    training images (``pipeline.sample_cameras``) at ``image_size`` (H, W) — their median ``K``
    (the camera :class:`~transpose_jax.predict.Predictor`'s ``virtual_camera`` warps images to)
    and the range of each of fx, fy, cx, cy in pixels — and the median ``window`` (rh, rw) of
    the input their pixels fill (``windows`` int ``[n, 2]``; None: all of it). A monocular
    network regresses metric depth from the apparent size of things, so what it learned holds
    for this focal length."""
    Ks = np.asarray(Ks, np.float64).reshape(-1, 3, 3)
    if not len(Ks):
        raise ValueError("save_camera_info: no camera matrix")
    if windows is None:
        windows = np.tile(np.asarray(image_size, np.int64), (len(Ks), 1))
    values = {"fx": Ks[:, 0, 0], "fy": Ks[:, 1, 1], "cx": Ks[:, 0, 2], "cy": Ks[:, 1, 2]}
    K = np.median(Ks, axis=0)
    K[0, 1], K[1, 0], K[2] = np.median(Ks[:, 0, 1]), 0.0, (0.0, 0.0, 1.0)
    info = dict(
        image_size=[int(v) for v in image_size],
        window=[int(v) for v in np.median(np.asarray(windows).reshape(-1, 2), axis=0).round()],
        K=K.round(6).tolist(),
        **{k: [round(float(v.min()), 6), round(float(v.max()), 6)] for k, v in values.items()},
        images_sampled=len(Ks),
    )
    path = pathlib.Path(workdir) / CAMERA_FILE
    write_atomic(path, json.dumps(info, indent=1) + "\n")  # rewritten at every start
    return path


def load_camera_info(workdir: str | pathlib.Path) -> dict[str, Any] | None:
    """Read ``workdir/camera.json`` (:func:`save_camera_info`): ``image_size``, ``window``,
    ``K`` (float64 ``[3, 3]``) and the ``fx``, ``fy``, ``cx``, ``cy`` ranges; None for a run
    trained before the file existed.

    Raises:
      DatasetError: truncated or invalid JSON, or a field missing or malformed (K no camera
        matrix, a window outside ``image_size``, a range not two finite numbers with
        low ≤ high, a focal length range not positive); the message names the file and how
        bin/train writes it again.
    """
    workdir = pathlib.Path(workdir)
    path = workdir / CAMERA_FILE
    if not path.is_file():
        return None
    hint = _retrain_hint(workdir, _newest_step(workdir), "camera.json is written again")
    try:
        info = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(f"{path}: truncated or invalid JSON ({e}); {hint}") from None
    if not isinstance(info, Mapping):
        raise DatasetError(f"{path}: expected an object with K and image_size; {hint}")
    if "K" not in info:
        raise DatasetError(f"{path}: missing field 'K'; {hint}")
    try:
        K = io.check_camera_matrix(np.asarray(info.get("K"), np.float64), file=path, field="K")
    except (DatasetError, TypeError, ValueError) as e:
        raise DatasetError(f"{e}; {hint}") from None
    size = info.get("image_size")
    if not (isinstance(size, list) and len(size) == 2 and all(
            isinstance(v, int) and v > 0 for v in size)):  # fmt: skip
        raise DatasetError(f"{path}: field 'image_size' is {size!r}, expected [H, W]; {hint}")
    window = info.get("window")
    fits = isinstance(window, list) and len(window) == 2
    if not (
        fits and all(isinstance(v, int) and 0 < v <= n for v, n in zip(window, size, strict=True))
    ):
        raise DatasetError(f"{path}: field 'window' is {window!r}, expected [rh, rw] within "
                           f"image_size {size}; {hint}")  # fmt: skip
    out = dict(info, K=K, image_size=tuple(size), window=tuple(window))
    for key in ("fx", "fy", "cx", "cy"):
        value = info.get(key)
        try:
            lo, hi = (float(v) for v in value)
            ok = math.isfinite(lo) and math.isfinite(hi) and lo <= hi
            ok = ok and (lo > 0 or key in ("cx", "cy"))  # a focal length is positive
        except (TypeError, ValueError):
            ok = False
        if not ok:
            what = "0 < low ≤ high" if key in ("fx", "fy") else "low ≤ high"
            raise DatasetError(
                f"{path}: field {key!r} is {value!r}, expected [low, high] pixels, {what}; {hint}"
            )
        out[key] = (lo, hi)
    return out


def pixel_aspect_ratio(camera: Mapping[str, Any], K: np.ndarray) -> float:
    """The pixel aspect ``fx / fy`` of a network-input ``K`` over the training cameras' (the
    median ``K`` of :func:`load_camera_info`): 1.0 for the same shape of pixels; above 1 the
    image looks stretched sideways to the networks against their training images."""
    return (float(K[0, 0]) / float(K[1, 1])) / (camera["K"][0, 0] / camera["K"][1, 1])


def virtual_camera_info(
    workdir: str | pathlib.Path, image_size: tuple[int, int], what: str
) -> dict[str, Any]:
    """The run's ``camera.json`` (:func:`load_camera_info`) for seeing images through its
    training camera (``resize.resize`` with ``camera``), ``what`` naming the option asking.

    Raises:
      ConfigError: no ``camera.json`` (a run trained before it), one of another input size than
        ``image_size`` (H, W), or a skewed training camera (the warp scales the axes alone).
      DatasetError: a damaged file (:func:`load_camera_info`).
    """
    from transpose_jax.config import ConfigError

    workdir = pathlib.Path(workdir)
    path = workdir / CAMERA_FILE
    info = load_camera_info(workdir)
    if info is None:
        raise ConfigError(
            f"{what}: {path} not found (a run trained before it was written): run its bin/train "
            f"command again with --workdir {workdir} --config.train.steps=<its step>, which "
            "trains nothing and writes it"
        )
    size = tuple(int(v) for v in image_size)
    if info["image_size"] != size:
        raise ConfigError(f"{what}: {path} is of a {list(info['image_size'])} input, "
                          f"config.data.image_size is {list(size)}")  # fmt: skip
    if info["K"][0, 1] != 0.0:
        raise ConfigError(f"{what}: {path} holds a skewed camera (K[0][1] = "
                          f"{info['K'][0, 1]:g}); a virtual camera needs zero skew")  # fmt: skip
    return info


def focal_ratio(camera: Mapping[str, Any], K: np.ndarray) -> tuple[float, float, float]:
    """The focal length ``f = √(fx·fy)`` of a network-input ``K`` against the training cameras'
    (:func:`load_camera_info`): ``(ratio, low, high)``, ``ratio`` being ``f`` over the nearer end
    of the range ``[low, high]`` of theirs, 1.0 inside it. A depth regressed from apparent size
    comes out ``1 / ratio`` times the true one."""
    f = math.sqrt(float(K[0, 0]) * float(K[1, 1]))
    low = math.sqrt(camera["fx"][0] * camera["fy"][0])
    high = math.sqrt(camera["fx"][1] * camera["fy"][1])
    return (f / low if f < low else f / high if f > high else 1.0), low, high
