"""The whole TransPose pipeline as one jitted function, and the ``bin/predict`` command line.

``make_predict_fn`` composes the detection and regression transformer (§III-A), the Depth
Estimation Network and the refinement module (§III-D, eq. 9–14) into one ``jax.jit``:

    image ─► detector ─► logits, boxes, R, t2 ─┐
          └► depth network ─► depth map ───────┴► refinement: t = w1·t1 + (1 − w1)·t2
                                                    (or the depths alone: refine.fusion)

Per image it returns every query (fixed shapes, sorted by score): the class, its score, the box in
pixels, R, the quaternion (w, x, y, z), the refined t, and t1 / t2. Where the depth at a patch is
invalid or the patch leaves the image, t falls back to t2 and ``t1_valid`` is False.

``bin/predict --workdir RUN --input IMAGES --intrinsics FILE --out DIR`` loads the newest
checkpoint of a training run and writes, per image, ``<name>.json`` (the detections above the
score threshold: box in the image's pixels, t, t1, t2 in metres, ``t1`` null where
``t1_valid`` is false; strict JSON, no NaN), ``<name>_overlay.png`` (each object's projected 3D
bounding box and axes, class and score), ``<name>_depth.png`` (the predicted depth at the
image's size, colour-mapped, white where the network input does not cover the image) and
``<name>_depth_mm.png`` (the same depth in metres as uint16 millimetres, BOP's depth PNGs with
``depth_scale`` 1; 0 where not covered). A run of one network (``train.stage``) gives what it
has: a detector's JSON and overlay with t = t2, a depth network's depth pictures (the JSON
``networks`` names them, and ``checkpoint`` the step that predicted and whose parameters). A
prediction that is not finite stops it with exit status 1, naming the image. ``--video`` writes
``overlay.mp4`` at the source's frame rate (30 where the source gives none). ``--intrinsics``
may name a folder of per-image camera files (:func:`intrinsics_file`); one file for images of
two sizes is refused. Outputs that exist already are refused unless ``--overwrite`` is given.
"""

from __future__ import annotations

import argparse
import functools
import glob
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
from transpose_jax.atomic import write_atomic
from transpose_jax.intrinsics import FORMATS, IntrinsicsError, load_intrinsics
from transpose_jax.overlay import colour_depth, draw_overlay
from transpose_jax.run_files import (
    CAMERA_FILE,
    focal_ratio,
    load_camera_info,
    load_model_info,
    load_run,
    pixel_aspect_ratio,
    virtual_camera_info,
)

log = logging.getLogger(__name__)

#: The image files a folder or pattern of ``--input`` yields (what ``cv2.imread`` decodes).
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm",
                  ".pnm", ".pbm", ".jp2")  # fmt: skip
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm")
#: Name endings of the images a dataset's folder holds beside its photos, skipped in a folder:
#: YCB-Video's depth and label PNGs (``000001-depth.png``).
COMPANION_ENDINGS = ("-depth", "-label")
#: What this command writes per input (``<name>.json``, ``<name>_overlay.png``, …).
OUTPUT_SUFFIXES = (".json", "_overlay.png", "_depth.png", "_depth_mm.png")
#: Name endings of this command's own pictures, skipped in a folder: a folder predicted into
#: itself (``--out`` the inputs' folder) and predicted again is not read back as photos.
OUTPUT_ENDINGS = ("_overlay", "_depth", "_depth_mm")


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
      top_k: keep the best ``top_k`` (``>= 1``) queries per image (default: all, sorted by
        score).
      fusion: how t1 and t2 are fused (``refine.FUSIONS``, ``config.refine.fusion``).
    Raises:
      ValueError: both networks None, or ``top_k`` not an int >= 1.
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
    if top_k is not None and (not isinstance(top_k, int) or top_k < 1):
        raise ValueError(f"make_predict_fn: top_k must be an int >= 1 or None, got {top_k!r}")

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


# ------------------------------------------------------------------------------ the predictor


def input_to_image(boxes: np.ndarray, K_image: np.ndarray, K_input: np.ndarray) -> np.ndarray:
    """Pixel boxes ``[..., 4]`` (xyxy) of the resized network input back to the original image.

    The resize (``resize.resize``) maps ``u' = (u + ½)·s − ½ − o``; ``s`` and the crop offset
    ``o`` are read off the two intrinsics (``fx' = s·fx``, ``cx' = (cx + ½)·s − ½ − o``), so it
    serves ``fit`` (o = 0) and ``crop`` alike.
    """
    s = np.array([K_input[0, 0] / K_image[0, 0], K_input[1, 1] / K_image[1, 1]])
    o = (np.array([K_image[0, 2], K_image[1, 2]]) + 0.5) * s - 0.5 - K_input[:2, 2]
    s4, o4 = np.tile(s, 2), np.tile(o, 2)
    return (np.asarray(boxes, np.float64) + 0.5 + o4) / s4 - 0.5


#: How far (relative) the focal length at the network input may lie outside the range of the
#: run's training cameras (``camera.json``) before :class:`Predictor` warns: a depth regressed
#: from apparent size scales with it (3 % of 0.5 m is 1.5 cm, twice the 0.1·d accuracy threshold
#: of a 7.5 cm apple).
FOCAL_TOLERANCE = 0.03


class Predictor:
    """A trained run ready for images of any size: resize with K updated, predict, map back.

    Args:
      config: the run's config (``config_lib.load_config``).
      workdir: the training run folder (checkpoints, ``calibration.json``, ``models.json``,
        ``camera.json``).
      score_threshold: detections below it are dropped from :meth:`__call__`'s list.
      step: the checkpoint to predict with (default: the newest).
      virtual_camera: see each image through the camera the run trained with (``camera.json``'s
        K, ``resize.resize`` with ``camera``) instead of resizing it: the networks then see
        things at the size and place they learned, whatever the camera, so t2 and the depth
        map are metric for it; what lies beyond the training camera's view is not seen. Without
        it,
        an image whose focal length at the network input differs from the training cameras'
        by more than :data:`FOCAL_TOLERANCE` is warned about (its depths scale with the ratio).
    Raises:
      ValueError: ``virtual_camera`` for a run without ``camera.json`` (trained before it), or
        whose ``camera.json`` is of another input size than ``config.data.image_size``.
    """

    def __init__(
        self,
        config: Any,
        workdir: str | pathlib.Path,
        *,
        score_threshold: float = 0.5,
        step: int | None = None,
        virtual_camera: bool = False,
    ):
        from transpose_jax.models.depth import DepthNetwork
        from transpose_jax.models.detector import TransPose

        self.config = config
        self.image_size = tuple(int(s) for s in config.data.image_size)
        if not 0.0 <= score_threshold <= 1.0:  # NaN too: nothing scores below it
            raise ValueError(f"score_threshold {score_threshold}: must lie in [0, 1]")
        self.score_threshold = score_threshold
        #: the highest query score of the last :meth:`__call__` (None before one, or for a run of
        #: the depth network alone): how far below the threshold an image with no detections was
        self.best_score: float | None = None
        self.resize_mode = str(config.data.resize_mode)
        stage = str(config.train.stage)
        #: the networks the run trained (``config.train.stage``): a detector alone predicts t2
        #: unrefined, a depth network alone the depth map only
        self.networks = ("detector", "depth") if stage == "both" else (stage,)
        detector = "detector" in self.networks
        self.info = load_model_info(workdir, int(config.model.num_classes)) if detector else None
        #: the network-input camera of the training images (``run_files.load_camera_info``), or
        #: None for a run trained before ``camera.json`` existed
        self.camera = (
            virtual_camera_info(workdir, self.image_size, "virtual camera (--virtual-camera)")
            if virtual_camera
            else load_camera_info(workdir)
        )
        self.virtual_camera = bool(virtual_camera)
        #: the fraction of the last image the virtual camera saw (None without it)
        self.seen_fraction: float | None = None
        self._focal_warned: set[tuple[str, float]] = set()  # (what, ratio) warned about
        self.variables, restored = load_run(config, workdir, step)
        #: which checkpoint predicts (``RestoredCheckpoint``: its step, and whose parameters)
        self.checkpoint = restored
        self.fn = make_predict_fn(
            TransPose(**config.model.to_dict()) if detector else None,
            DepthNetwork(**config.depth.to_dict()) if "depth" in self.networks else None,
            window=int(config.refine.window),
            fusion=str(config.refine.fusion),
        )

    def prepare(self, image: np.ndarray, K: np.ndarray) -> dict[str, Any]:
        """Resize one image as training did (``config.data.resize_mode``: ``fit`` keeps all of it,
        padding bottom/right; ``crop`` keeps the centre window), or with ``virtual_camera`` see
        it through the training camera, and normalise it.

        Args:
          image: uint8 ``[H, W, 3]`` RGB.
          K: ``[3, 3]`` intrinsics of ``image``.
        Returns:
          :func:`transpose_jax.data.pipeline.make_example`'s dict for the network's ``(h, w)``:
          ``image`` float32 ``[h, w, 3]`` (ImageNet-normalised, 0 on padding), ``K [3, 3]``
          adjusted to it, ``mask`` bool ``[h, w]`` (True on the image's pixels), and empty
          ground truth.
        """
        from transpose_jax.data import pipeline, resize

        camera = self.camera["K"] if self.virtual_camera else None
        window = self.camera["window"] if self.virtual_camera else None
        if camera is not None:
            self.seen_fraction = resize.camera_coverage(K, image.shape[:2], camera,
                                                          self.image_size, window)  # fmt: skip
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
        example = pipeline.make_example(
            record, image_size=self.image_size, max_objects=1, resize_mode=self.resize_mode,
            camera=camera, camera_window=window,
        )  # fmt: skip
        example.pop("left_out", None)  # no objects: nothing left out of the view
        return example

    def __call__(
        self, image: np.ndarray, K: np.ndarray, source: str = ""
    ) -> tuple[list[dict[str, Any]], np.ndarray]:
        """Detections (above the threshold, best first) and the depth map of one RGB image.

        Args:
          image: uint8 ``[H, W, 3]`` RGB, any size (resized to the config's, K adjusted); grey
            ``[H, W]`` or RGBA is taken as :func:`transpose_jax.data.io.read_rgb` takes it.
          K: ``[3, 3]`` intrinsics of ``image`` (pixels).
          source: where the image and K come from (``"a.png, camera cam.json"``), named by the
            warnings about the camera (its focal length or pixel aspect unlike the training
            images': each warned once, at the first image that shows it).
        Returns:
          (a list of dicts with class, label, score, box (xyxy pixels of ``image``), R,
          quaternion (w, x, y, z), t, t1, t2 (metres; t1 None where t1_valid is False, t is then
          t2), t1_valid; the depth map float32 ``[H, W]`` of ``image`` in metres,
          ``resize.unresize_depth`` of the network's, 0 where the input does not cover it).
          A run of the depth network alone gives no detections, one of the detector alone no
          depth map (None) and t = t2.
        Raises:
          DatasetError: (a ValueError) an image that is not uint8 grey, RGB or RGBA, or a K
            that is no camera matrix (a transposed one, a 9-vector).
          ValueError: with ``virtual_camera``, a skewed K (the warp scales the axes alone).
          NonFinitePredictionError: (:mod:`transpose_jax.evaluate`) a score, the depth map, or
            a kept detection's box, R, quaternion, t, t2 or valid t1 holds NaN or inf.
        """
        from transpose_jax.data import io, resize
        from transpose_jax.evaluate import NonFinitePredictionError

        image = io.as_rgb(image, what="Predictor")
        K = io.check_camera_matrix(K, file="Predictor", field="K")
        example = self.prepare(image, K)
        if not self.virtual_camera:
            self._check_focal(example["K"], source)
        out = self.fn(
            self.variables, example["image"][None], example["K"][None], example["mask"][None]
        )
        out = jax.device_get(out)
        if "scores" not in out:  # the depth network alone
            out = {**out, "scores": np.zeros((1, 0)), "labels": np.zeros((1, 0), np.int32)}
        scores = np.asarray(out["scores"][0])
        self.best_score = float(scores.max()) if scores.size else None
        keep = int(np.sum(scores >= self.score_threshold))  # sorted: the first `keep` queries
        bad = [] if np.isfinite(scores).all() else ["scores"]
        if "depth" in out and not np.isfinite(out["depth"]).all():
            bad.append(f"depth at {int((~np.isfinite(out['depth'][0])).sum())} pixels")
        for q in range(keep):
            keys = [
                k
                for k in ("boxes", "R", "quaternion", "t", "t2")
                if k in out and not np.isfinite(out[k][0, q]).all()
            ]
            if out["t1_valid"][0, q] and not np.isfinite(out["t1"][0, q]).all():
                keys.append("t1")
            if keys:
                bad.append(f"{', '.join(keys)} of query {q}")
        if bad:
            raise NonFinitePredictionError(
                f"the prediction is not finite ({'; '.join(bad)}): converted weights that do not "
                "fit, or a model.dtype / depth.dtype of bfloat16 that overflows?"
            )
        dets = []
        for q in range(keep):
            box = input_to_image(out["boxes"][0, q], K, example["K"])
            label = int(out["labels"][0, q])
            t1_valid = bool(out["t1_valid"][0, q])
            dets.append(
                dict(
                    **{"class": self.info["names"][label]},
                    label=label,
                    score=float(scores[q]),
                    box=[float(v) for v in box],
                    R=out["R"][0, q].tolist(),
                    quaternion=out["quaternion"][0, q].tolist(),
                    t=out["t"][0, q].tolist(),
                    t1=out["t1"][0, q].tolist() if t1_valid else None,
                    t2=out["t2"][0, q].tolist(),
                    t1_valid=t1_valid,
                )
            )
        if "depth" not in out:  # the detector alone
            return dets, None
        depth = np.asarray(out["depth"][0], np.float32)
        sy, sx = depth.shape[0] / self.image_size[0], depth.shape[1] / self.image_size[1]
        K_depth = resize.scale_intrinsics(example["K"], sx, sy)
        depth, _ = resize.unresize_depth(depth, K_depth, K, image.shape[:2])
        return dets, depth

    def _first_warning(self, what: str, ratio: float) -> bool:
        """Whether ``what`` at ``ratio`` (to 2 decimals) is warned about for the first time."""
        key = (what, round(ratio, 2))
        first = key not in self._focal_warned
        self._focal_warned.add(key)
        return first

    def _check_focal(self, K_input: np.ndarray, source: str = "") -> None:
        """Warn (once per ratio, naming ``source``: the first image showing it) when the focal
        length of ``K_input``, the network input's, lies more than :data:`FOCAL_TOLERANCE`
        outside the training cameras' (``focal_ratio``), or its pixel aspect ``fx / fy`` differs
        from theirs by more (``pixel_aspect_ratio``)."""
        if self.camera is None:
            return
        where = f"{source} (and any other image of this camera): " if source else ""
        aspect = pixel_aspect_ratio(self.camera, K_input)
        if abs(aspect - 1.0) > FOCAL_TOLERANCE and self._first_warning("aspect", aspect):
            log.warning(
                "%sthe camera's pixel aspect fx/fy at the network input is %.3f, %.2f times the "
                "images the run trained on (%s): the networks see things stretched %s by that "
                "factor, unlike anything they trained on; predict with --virtual-camera (which "
                "scales the axes apart), or train on images of this camera",
                where, K_input[0, 0] / K_input[1, 1], aspect, CAMERA_FILE,
                "sideways" if aspect > 1 else "upwards",
            )  # fmt: skip
        ratio, lo, hi = focal_ratio(self.camera, K_input)
        if abs(ratio - 1.0) <= FOCAL_TOLERANCE or not self._first_warning("focal", ratio):
            return
        H, W = self.image_size
        log.warning(
            "%sthe camera's focal length at the network's %dx%d input is %.1f px, %.2f times the "
            "%s px of the images the run trained on (%s): its depths (t2, the depth map, t1) "
            "are learned from apparent sizes at that focal length and come out about %.2f times "
            "the true ones; predict with --virtual-camera (Predictor(virtual_camera=True): each "
            "image warped to the training camera), or train on images of this camera "
            "(bin/make-dataset --intrinsics)",
            where, W, H, ratio * (lo if ratio < 1 else hi), ratio, focal_range(lo, hi), CAMERA_FILE,
            1.0 / ratio,
        )  # fmt: skip


def focal_range(low: float, high: float) -> str:
    """``"266.7"`` or ``"266.7–270.1"``: a range of focal lengths in pixels, for messages."""
    return f"{low:.1f}" if high - low < 0.05 else f"{low:.1f}–{high:.1f}"


# ------------------------------------------------------------------------------ command line


def list_inputs(spec: str) -> list[pathlib.Path]:
    """An image, a folder of images, a glob pattern (``'data/0049/*-color.png'``; ``**`` matches
    folders at any depth), or a text file listing one image path per line (relative to the
    list's folder; blank lines and lines starting with ``#`` skipped). A folder's images ending
    in :data:`COMPANION_ENDINGS` (a YCB-Video frame's ``-depth.png`` and ``-label.png``) or
    :data:`OUTPUT_ENDINGS` (this command's own pictures) are skipped, and so are its files of
    other suffixes, each kind with
    a log line; a pattern's matches are filtered as a folder's.

    Raises:
      FileNotFoundError: naming ``--input``: no such path, a folder without images, a list
        without entries, or listed images that do not exist.
      ValueError: a video file (:data:`VIDEO_SUFFIXES`), which ``--video`` reads; a ``.txt``
        list that is not text.
    """
    path = pathlib.Path(spec)
    pattern = not path.exists() and any(c in spec for c in "*?[")
    if pattern or path.is_dir():
        matches = glob.glob(spec, recursive=True) if pattern else path.iterdir()
        found = [pathlib.Path(p) for p in matches]
        hidden = [p for p in found if p.name.startswith(".")]
        folders = [p for p in found if p.is_dir() and p not in hidden]
        if hidden or folders:
            log.info("--input %s: %d hidden entries and %d folders skipped", spec, len(hidden),
                     len(folders))  # fmt: skip
        # a broken link or a pipe named as an image stays in: it is named and skipped, exit 1
        found = [p for p in found if p not in hidden and p not in folders]
        images = sorted(p for p in found if p.suffix.lower() in IMAGE_SUFFIXES)
        others = sorted({p.suffix.lower() or "(none)" for p in found} - set(IMAGE_SUFFIXES))
        if others:
            log.info("--input %s: %d files skipped, not images (suffixes %s)", spec,
                     len(found) - len(images), ", ".join(others))  # fmt: skip
        files = [p for p in images if not p.stem.endswith(COMPANION_ENDINGS)]
        if len(files) < len(images):
            log.info("--input %s: %d of its images skipped as depth or label images (names "
                     "ending in %s)", spec, len(images) - len(files),
                     ", ".join(COMPANION_ENDINGS))  # fmt: skip
        photos = [p for p in files if not p.stem.endswith(OUTPUT_ENDINGS)]
        if len(photos) < len(files):
            log.info("--input %s: %d of its images skipped as this command's own outputs "
                     "(names ending in %s)", spec, len(files) - len(photos),
                     ", ".join(OUTPUT_ENDINGS))  # fmt: skip
        files = photos
        if not files:
            what = "the pattern matches" if pattern else "folder holds"
            raise FileNotFoundError(f"--input {spec}: {what} no image ({IMAGE_SUFFIXES})")
        return files
    if not path.is_file():
        raise FileNotFoundError(f"--input {spec}: no such file or folder")
    if path.suffix.lower() in VIDEO_SUFFIXES:
        raise ValueError(f"--input {spec}: a video; give it as --video {spec}")
    if path.suffix.lower() == ".txt":
        from transpose_jax.data import io
        from transpose_jax.data.io import DatasetError

        try:  # UTF-8 with or without a byte-order mark, or UTF-16 (Notepad's "Unicode")
            text = io.decode_text(path.read_bytes(), path, "list of image paths")
        except DatasetError:
            raise ValueError(
                f"--input {spec}: not a text list of image paths (not UTF-8 or UTF-16 text); "
                "an image must have an image suffix"
            ) from None
        lines = [ln.strip() for ln in text.splitlines()]
        lines = [ln for ln in lines if ln and not ln.startswith("#")]
        if not lines:
            raise FileNotFoundError(f"--input {spec}: the list names no image (one path a line)")
        files = [
            (path.parent / ln) if not pathlib.Path(ln).is_absolute() else pathlib.Path(ln)
            for ln in lines
        ]
        folders = [str(f) for f in files if f.is_dir()]
        if folders:
            raise FileNotFoundError(f"--input {spec}: lists folders, not images: {folders[:5]} "
                                    "(give a folder as --input itself)")  # fmt: skip
        missing = [str(f) for f in files if not f.is_file()]
        if missing:
            raise FileNotFoundError(f"--input {spec}: listed images not found: {missing[:5]}")
        return files
    return [path]


def output_names(paths: Sequence[pathlib.Path]) -> list[str]:
    """The name each input's outputs take (``<name>.json``, ``_overlay.png``, ``_depth.png``,
    ``_depth_mm.png``):
    its stem, or where stems repeat (``000001.png`` of several BOP scenes) its path below the
    inputs' common folder, joined with ``_`` (``000048_rgb_000001``), where that repeats too
    (``a.png`` beside ``a.jpg``) with its suffix kept (``a_png``), and where even that repeats
    (``a_b/s.png``, ``a/b/s.png``) prefixed with the input's index (``000001_a_b_s_png``), so no
    output overwrites another.

    Raises:
      ValueError: an image listed twice (its outputs would be written twice).
    """
    stems = [p.stem for p in paths]
    if len(set(stems)) == len(stems):
        return stems
    resolved = [p.absolute() for p in paths]
    twice = sorted({str(p) for p in resolved if resolved.count(p) > 1})
    if twice:
        raise ValueError(f"--input lists {len(twice)} image(s) twice, e.g. {twice[0]}")
    common = pathlib.Path(os.path.commonpath([p.parent for p in resolved]))
    names = ["_".join(p.relative_to(common).with_suffix("").parts) for p in resolved]
    if len(set(names)) < len(names):
        names = [
            "_".join(p.relative_to(common).with_suffix("").parts) + "_" + p.suffix.lstrip(".")
            for p in resolved
        ]
    if len(set(names)) < len(names):  # "a_b/s.png" and "a/b/s.png": the input's index added
        names = [f"{i:06d}_{name}" for i, name in enumerate(names)]
    return names


def _check_outputs(
    inputs: Sequence[pathlib.Path],
    names: Sequence[str],
    out_dir: pathlib.Path,
    *,
    video: bool = False,
    overwrite: bool = False,
) -> None:
    """Refuse an ``--out`` where an output would replace an input image (``a_depth.png`` beside
    ``a.png`` with ``--out`` their folder), or, without ``--overwrite``, any file already there
    (an earlier run's results, a LabelMe ``a.json`` beside ``a.png``).

    Raises:
      ValueError: naming the folder, how many outputs exist and the first of them.
    """
    sources = {p.resolve() for p in inputs}
    targets = [out_dir / "overlay.mp4"] if video else []
    targets += [out_dir / f"{name}{suffix}" for name in names for suffix in OUTPUT_SUFFIXES]
    for target in targets:
        if target.resolve() in sources:
            raise ValueError(
                f"--out {out_dir}: {target.name} would overwrite that input image; give an "
                "output folder apart from the inputs"
            )
    existing = [t for t in targets if t.exists()]
    if existing and not overwrite:
        raise ValueError(
            f"--out {out_dir}: {len(existing)} of the files this run writes exist already "
            f"(first {existing[0].name}); give --overwrite to replace them, or another folder"
        )


def intrinsics_file(spec: str | pathlib.Path, image: pathlib.Path) -> pathlib.Path:
    """The camera file of ``image`` under ``--intrinsics``: the file itself, or in a folder of
    per-image files the one named as the image (``calib/000042.txt`` for KITTI's
    ``image_2/000042.png``; a YCB-Video frame's ``000042-meta.mat`` for ``000042-color.png``).

    Raises:
      IntrinsicsError: a folder with no file, or several files, for the image.
    """
    spec = pathlib.Path(spec)
    if not spec.is_dir():
        return spec
    stems = {image.stem, image.stem.removesuffix("-color") + "-meta"}
    folder = spec.resolve()
    by_stem = _files_by_stem(folder, folder.stat().st_mtime_ns)
    found = sorted(p for s in stems for p in by_stem.get(s, ()) if p != image.resolve())
    if len(found) != 1:
        what = "no camera file" if not found else f"{len(found)} camera files"
        raise IntrinsicsError(
            f"--intrinsics {spec}: {what} for {image.name} (a folder of per-image files is "
            f"searched for {' or '.join(sorted(s + '.*' for s in stems))})"
        )
    return found[0]


@functools.lru_cache(maxsize=8)
def _files_by_stem(folder: pathlib.Path, mtime_ns: int) -> dict[str, list[pathlib.Path]]:
    """The files of ``folder`` (resolved) by stem, listed once while the folder's modification
    time ``mtime_ns`` stays (a file added or removed changes it): a folder of per-image camera
    files is searched for every image."""
    out: dict[str, list[pathlib.Path]] = {}
    for p in folder.iterdir():
        if p.is_file():
            out.setdefault(p.stem, []).append(p.resolve())
    return out


def _check_scene_camera(inputs: Sequence[pathlib.Path], intrinsics: pathlib.Path) -> None:
    """Refuse a BOP ``scene_camera.json`` for images of another BOP scene folder
    (``<scene>/rgb/<id>.png`` beside its own ``scene_camera.json``): the entry of the same image
    id there would be another scene's camera (YCB-Video's scenes use two cameras).

    Raises:
      ValueError: naming the image and its scene's own camera file.
    """
    if intrinsics.name != "scene_camera.json":
        return
    own = intrinsics.resolve()
    for path in inputs:
        scene_camera = path.parent.parent / "scene_camera.json"
        if path.parent.name in ("rgb", "gray") and scene_camera.is_file():
            if scene_camera.resolve() != own:
                raise ValueError(
                    f"--intrinsics {intrinsics}: {path} belongs to the BOP scene "
                    f"{path.parent.parent}, whose camera is {scene_camera}; give one scene's "
                    "images per run, with that scene's scene_camera.json"
                )


def _image_id(path: pathlib.Path) -> int | None:
    return int(path.stem) if path.stem.isdecimal() else None


def build_parser() -> argparse.ArgumentParser:
    """``bin/predict``'s flags: the config ones (``--workdir``, ``--config``, overrides), inputs,
    intrinsics, output folder and score threshold."""
    from transpose_jax import config as config_lib

    p = argparse.ArgumentParser(
        prog="bin/predict",
        description="Detect objects and estimate their 6D poses in RGB images with a trained run.",
    )
    config_lib.add_arguments(p, config_from_run=True)
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument(
        "--input", help="an image, a folder of images, a quoted glob, or a .txt list of image paths"
    )
    src.add_argument("--video", help="a video file, or a camera device number (e.g. 0)")
    p.add_argument(
        "--intrinsics",
        required=True,
        help=f"camera matrix: {FORMATS} (a scene_camera.json's entry chosen by the "
        "image's numeric stem); or a folder of one such file per image, named as the image "
        "(KITTI's calib/, a YCB-Video frame's -meta.mat)",
    )
    p.add_argument("--out", required=True, help="output folder (JSON, overlay and depth PNGs)")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace outputs that exist in --out already (refused otherwise)",
    )
    p.add_argument(
        "--score-threshold",
        type=float,
        default=0.5,
        help="drop detections scoring below this (default 0.5)",
    )
    p.add_argument(
        "--step",
        type=int,
        default=None,
        help="the checkpoint step to predict with (default: the newest; the folders in "
        "WORKDIR/checkpoints)",
    )
    p.add_argument(
        "--virtual-camera",
        action="store_true",
        help="warp each image to the camera the run trained with (its camera.json) instead of "
        "resizing it: depths stay metric with another camera's focal length; what lies beyond "
        "the training camera's field of view is not seen",
    )
    p.add_argument(
        "--max-frames",
        type=int,
        default=0,
        help="--video: stop after this many frames (0 = until the end)",
    )
    return p


def _write_png(path: pathlib.Path, image: np.ndarray) -> None:
    """Write ``image`` (uint8 BGR or uint16 grey) as a PNG whole or not at all (encoded, then
    :func:`transpose_jax.atomic.write_atomic`): a full disk or Ctrl-C leaves no truncated file.

    Raises:
      OSError: naming ``path``.
    """
    try:
        ok, data = cv2.imencode(".png", image)
    except cv2.error as e:
        raise OSError(f"{path}: cannot encode the image ({e})") from None
    if not ok:
        raise OSError(f"{path}: cannot encode the image")
    try:
        write_atomic(path, data.tobytes())
    except OSError as e:
        raise OSError(f"{path}: cannot write the image ({e.strerror or e})") from None


def depth_mm(depth: np.ndarray) -> tuple[np.ndarray, int]:
    """``depth`` [H, W] (m, 0 = none) as uint16 millimetres (BOP, ``depth_scale`` 1), rounded,
    and the number of pixels beyond 65.535 m, which saturate at 65535."""
    mm = np.rint(np.asarray(depth, np.float64) * 1000.0)
    return np.clip(mm, 0, 65535).astype(np.uint16), int((mm > 65535).sum())


def _write(
    out_dir: pathlib.Path, name: str, image, K, dets, depth, info, note, score_threshold=None,
    networks: Sequence[str] = ("detector", "depth"), checkpoint: Mapping[str, Any] | None = None,
) -> None:  # fmt: skip
    """Write ``<name>_overlay.png``, ``<name>_depth.png`` (colour-mapped),
    ``<name>_depth_mm.png`` (millimetres) and, last, ``<name>.json`` into ``out_dir``, each whole
    or not at all (a JSON there marks the image done): the overlay only with a detector, the
    depth pictures only with a depth network (``networks``, which the JSON names); the JSON
    records the ``score_threshold`` its detections passed, the ``checkpoint`` (step, whose
    parameters) that predicted them, where given, and ``depth_mm_saturated``, the pixels of the
    depth beyond the PNG's 65.535 m (warned about), where any.

    Raises:
      OSError: a file that cannot be written, naming it.
      ValueError: a NaN or inf in ``dets`` (naming the JSON file; nothing is written).
    """
    record = dict(image=name, K=np.asarray(K).tolist(), networks=list(networks), detections=dets)
    if score_threshold is not None:
        record["score_threshold"] = float(score_threshold)
    if checkpoint is not None:
        record["checkpoint"] = dict(checkpoint)
    if note:
        record["note"] = note
    mm, saturated = depth_mm(depth) if "depth" in networks else (None, 0)
    if saturated:
        record["depth_mm_saturated"] = saturated
        log.warning("%s: %d depth pixels beyond 65.535 m saturate %s_depth_mm.png (its uint16 "
                    "millimetres)", name, saturated, name)  # fmt: skip
    try:  # NaN is no JSON (the Predictor refuses non-finite predictions before this)
        text = json.dumps(record, indent=1, allow_nan=False)
    except ValueError as e:
        raise ValueError(f"{out_dir / f'{name}.json'}: not written, {e}") from None
    if "detector" in networks:
        _write_png(out_dir / f"{name}_overlay.png", draw_overlay(image, dets, K, info)[..., ::-1])
    if "depth" in networks:
        _write_png(out_dir / f"{name}_depth.png", colour_depth(depth)[..., ::-1])
        _write_png(out_dir / f"{name}_depth_mm.png", mm)
    try:
        write_atomic(out_dir / f"{name}.json", text)
    except OSError as e:
        path = out_dir / f"{name}.json"
        raise OSError(f"{path}: cannot be written ({e.strerror or e})") from None


def main(argv: Sequence[str] | None = None) -> int:
    """``bin/predict``: predict every input image or video frame and write its JSON, overlay and
    depth picture; the exit code (0; 1 for a non-finite prediction, naming the image, or for
    input images that cannot be decoded or whose camera does not fit them, each named and
    skipped while the others are predicted; 130 when interrupted, every output written whole;
    or 2 with a one-line error naming the flag or file)."""
    from transpose_jax import config as config_lib
    from transpose_jax import logs
    from transpose_jax.evaluate import NonFinitePredictionError

    parser = build_parser()
    args, config = config_lib.parse_args(parser, argv)
    logs.setup_logging(args.verbosity)
    config_lib.warn_if_run_differs(args, config)
    if not 0.0 <= args.score_threshold <= 1.0:  # NaN too: nothing scores below it
        parser.error(f"--score-threshold {args.score_threshold}: must lie in [0, 1]")
    if args.max_frames < 0:
        parser.error(f"--max-frames {args.max_frames}: must be ≥ 0 (0 = until the video ends)")
    out_dir = pathlib.Path(args.out)
    if out_dir.exists() and not out_dir.is_dir():
        parser.error(f"--out {args.out}: exists and is not a folder; give an output folder")
    intrinsics = pathlib.Path(args.intrinsics)
    if not intrinsics.exists():  # before the run loads and compiles
        parser.error(f"--intrinsics {args.intrinsics}: no such file or folder")
    if args.video and intrinsics.is_dir():
        parser.error(f"--intrinsics {args.intrinsics}: a folder; --video needs one camera file")
    created: list[pathlib.Path] = []  # the output folders this command makes, deepest first
    try:
        inputs = list_inputs(args.input) if args.input else []
        names = output_names(inputs)
        _check_outputs(inputs, names, out_dir, video=bool(args.video), overwrite=args.overwrite)
        cameras = {path: intrinsics_file(intrinsics, path) for path in inputs}
        for path, camera in cameras.items():
            _check_scene_camera([path], camera)
            # the camera file's fields now, before the run loads (its size needs the image)
            load_intrinsics(camera, _image_id(path))
        if args.video:  # its size is checked against the first frame
            load_intrinsics(intrinsics)
        # after the inputs are checked; removed again (where still empty) if the run is refused
        created = [p for p in (out_dir, *out_dir.parents) if not p.exists()]
        try:
            out_dir.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise OSError(f"--out {args.out}: cannot create the output folder ({e})") from None
        predictor = Predictor(config, args.workdir, score_threshold=args.score_threshold,
                              step=args.step, virtual_camera=args.virtual_camera)  # fmt: skip
        if args.input:
            return _predict_images(args, predictor, inputs, names, cameras, out_dir)
        if "detector" not in predictor.networks:
            raise ValueError(
                f"--video {args.video}: a run of the depth network alone "
                f"(config.train.stage='depth') has no detections to draw on the video; give its "
                "frames as images (--input) for their depth maps"
            )
        return _run_video(args, predictor, out_dir)
    except (OSError, IntrinsicsError, ValueError) as e:  # FileNotFoundError is an OSError
        _remove_if_empty(created)
        parser.error(str(e))
    except NonFinitePredictionError as e:
        log.error("%s", e)
        return 1
    return 2


def _remove_if_empty(folders: Sequence[pathlib.Path]) -> None:
    """Remove ``folders`` (this command's new output folder and the parents it created,
    deepest first) where they are still empty, so that a refused command leaves none behind."""
    for folder in folders:
        try:
            folder.rmdir()
        except OSError:  # not empty (an output was written), or already gone
            return


def _predict_images(
    args: argparse.Namespace,
    predictor: Predictor,
    inputs: Sequence[pathlib.Path],
    names: Sequence[str],
    cameras: Mapping[pathlib.Path, pathlib.Path],
    out_dir: pathlib.Path,
) -> int:
    """Predict and write every input image (``bin/predict --input``); an image that cannot be
    read, whose camera does not fit it (another size than the camera file's or the first image
    of a one-file camera, a skewed camera under ``--virtual-camera``) is named and skipped, and
    the others are predicted. Under ``--overwrite`` an image's earlier outputs are removed first,
    so none is left from another run. Ctrl-C stops after the image being written, whole.

    Returns:
      0; 1 when an image was skipped (each named in the log); 130 when interrupted.
    Raises:
      NonFinitePredictionError: naming the image (the model, not the image, is at fault).
      OSError: an output that cannot be written, naming it.
    """
    from transpose_jax.data.io import EXIF_ORIENTATIONS, DatasetError, exif_orientation, read_rgb
    from transpose_jax.evaluate import NonFinitePredictionError

    sizes: dict[pathlib.Path, tuple[pathlib.Path, tuple[int, int]]] = {}
    skipped: list[str] = []
    done = 0
    try:
        for path, name in zip(inputs, names, strict=True):
            if args.overwrite:  # no file of an earlier run stays beside this run's
                for suffix in OUTPUT_SUFFIXES:
                    (out_dir / f"{name}{suffix}").unlink(missing_ok=True)
            camera = cameras[path]
            try:
                image = read_rgb(path)
                first, hw = sizes.setdefault(camera, (path, image.shape[:2]))
                if hw != image.shape[:2] and camera.name != "scene_camera.json":
                    raise IntrinsicsError(
                        f"--intrinsics {camera}: one camera matrix for images of two sizes "
                        f"({first.name} {hw[1]}x{hw[0]}, {path.name} "
                        f"{image.shape[1]}x{image.shape[0]}); give each image its own, "
                        "--intrinsics a folder of files named as the images"
                    )
                K = load_intrinsics(camera, _image_id(path), image.shape[:2])
            except (DatasetError, IntrinsicsError) as e:  # this image only
                log.error("%s; skipped", e)
                skipped.append(path.name)
                continue
            turn = exif_orientation(path)
            if turn != 1:  # a phone's portrait photo: its K is the sensor's, as stored
                log.warning(
                    "%s: EXIF orientation %d (a viewer shows it %s); predicted as stored, "
                    "unturned, so --intrinsics must be the camera's for the stored pixels "
                    "and the outputs show them unturned",
                    path.name, turn, EXIF_ORIENTATIONS[turn],
                )  # fmt: skip
            pages = cv2.imcount(str(path)) if path.suffix.lower() in (".tif", ".tiff") else 1
            if pages > 1:
                log.warning("%s: a TIFF of %d pages; its first is predicted, the others not "
                            "(give them as images of their own)", path.name, pages)  # fmt: skip
            note = _resize_note(image.shape[:2], predictor.image_size, predictor.resize_mode)
            try:
                dets, depth = predictor(image, K, f"{path}, camera {camera}")
            except NonFinitePredictionError as e:
                raise NonFinitePredictionError(f"{path}: {e}") from None
            except ValueError as e:  # a skewed camera under --virtual-camera: this image only
                log.error("%s (--intrinsics %s): %s; skipped", path, camera, e)
                skipped.append(path.name)
                continue
            if predictor.virtual_camera:
                note = _virtual_note(predictor)
            _write(
                out_dir, name, image, K, dets, depth, predictor.info, note,
                predictor.score_threshold, predictor.networks, predictor.checkpoint._asdict(),
            )  # fmt: skip
            done += 1
            if "detector" not in predictor.networks:
                log.info("%s: depth written%s", path.name, f" ({note})" if note else "")
                continue
            hint = "" if dets else (f" scoring ≥ --score-threshold {args.score_threshold} "
                                    f"(the best query scored {predictor.best_score:.3f}; a "
                                    "lower threshold shows the weaker ones)")  # fmt: skip
            log.info("%s: %d detections%s%s", path.name, len(dets), hint,
                     f" ({note})" if note else "")  # fmt: skip
    except KeyboardInterrupt:
        log.error("interrupted: %d of %d images predicted, their outputs written whole; "
                  "rerun with --overwrite (or another --out) for the rest",
                  done, len(inputs))  # fmt: skip
        return 130
    if skipped:
        log.error("%d of %d images were skipped and have no outputs: %s",
                  len(skipped), len(inputs), ", ".join(skipped[:10]))  # fmt: skip
        return 1
    return 0


def _virtual_note(predictor: Predictor) -> str:
    """What ``--virtual-camera`` did to the last image: the camera it was warped to and the
    share of the image that camera sees."""
    K = predictor.camera["K"]
    H, W = predictor.image_size
    return (
        f"warped to the training camera ({CAMERA_FILE}: {W}x{H}, fx {K[0, 0]:.2f}, fy "
        f"{K[1, 1]:.2f}, cx {K[0, 2]:.2f}, cy {K[1, 2]:.2f}): {100 * predictor.seen_fraction:.0f} "
        "% of the image seen"
    )


def _resize_note(hw: tuple[int, int], size: tuple[int, int], mode: str = "fit") -> str:
    """What the resize of :func:`transpose_jax.data.resize.resize` did to an ``hw`` image for
    the network's ``size`` (both (H, W)); under ``crop`` the source rows and columns the network
    saw (objects outside them cannot be detected). Empty for an image of the network's size."""
    if tuple(hw) == tuple(size):
        return ""
    (h, w), (H, W) = hw, size
    if mode != "crop":
        return f"resized from {w}x{h} to fit {W}x{H}; K adjusted"
    scale = max(H / h, W / w)
    nh, nw = max(1, round(h * scale)), max(1, round(w * scale))
    oy, ox = (nh - H) // 2, (nw - W) // 2
    x0, x1 = ox * w / nw, (ox + min(nw - ox, W)) * w / nw
    y0, y1 = oy * h / nh, (oy + min(nh - oy, H)) * h / nh
    return (
        f"resized from {w}x{h} to cover {W}x{H} and centre-cropped (data.resize_mode='crop'): "
        f"only source columns {x0:.0f}-{x1:.0f} and rows {y0:.0f}-{y1:.0f} seen; K adjusted"
    )


def _run_video(args: argparse.Namespace, predictor: Predictor, out_dir: pathlib.Path) -> int:
    from transpose_jax.evaluate import NonFinitePredictionError

    source = int(args.video) if args.video.isdecimal() else args.video
    if not isinstance(source, int) and not pathlib.Path(source).is_file():
        raise FileNotFoundError(f"--video {args.video}: no such file")
    cap = cv2.VideoCapture(source)
    if not cap.isOpened():
        raise ValueError(f"--video {args.video}: cannot be opened")
    K, writer, frames, start = None, None, 0, time.perf_counter()
    target = out_dir / "overlay.mp4"
    partial = out_dir / ".overlay.partial.mp4"  # renamed to overlay.mp4 once the video is whole
    finished = False
    try:
        while args.max_frames <= 0 or frames < args.max_frames:
            ok, bgr = cap.read()
            if not ok:
                break
            image = np.ascontiguousarray(bgr[..., ::-1])
            if K is None:  # the frames' size is known from the first one
                K = load_intrinsics(args.intrinsics, image_hw=image.shape[:2])
            try:
                dets, _ = predictor(image, K, f"--video {args.video}, camera {args.intrinsics}")
            except NonFinitePredictionError as e:
                raise NonFinitePredictionError(
                    f"--video {args.video} frame {frames}: {e}"
                ) from None
            overlay = draw_overlay(image, dets, K, predictor.info)
            if writer is None:
                h, w = overlay.shape[:2]
                rate = cap.get(cv2.CAP_PROP_FPS)  # 0 (or NaN) where unknown, as cameras give
                rate = rate if np.isfinite(rate) and rate > 0 else 30.0
                writer = cv2.VideoWriter(
                    str(partial), cv2.VideoWriter_fourcc(*"mp4v"), rate, (w, h)
                )
                if not writer.isOpened():
                    raise OSError(f"{target}: cannot be opened for writing")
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
        finished = True
    except KeyboardInterrupt:  # the frames so far make a whole video
        log.warning("interrupted after %d frames: %s holds them", frames, target)
        finished = True
    finally:
        cap.release()
        if writer is not None:
            writer.release()
        if finished and frames:
            os.replace(partial, target)
        else:  # a failed frame, or none: no half-written video is left
            partial.unlink(missing_ok=True)
    if not frames:
        raise ValueError(f"--video {args.video}: no frame could be read (a busy camera, an empty "
                         "or unsupported video?)")  # fmt: skip
    fps = (frames - 1) / max(time.perf_counter() - start, 1e-9) if frames > 1 else 0.0
    print(f"{frames} frames, {fps:.1f} FPS (after the first frame) -> {target}")
    return 0
