"""Experiment configuration: one default tree, Python config files, typed command-line overrides.

A config file (``configs/*.py``) defines ``get_config()`` returning an ``ml_collections.ConfigDict``
built from :func:`default_config`. Sections mirror constructor or function arguments, so the
defaults live in one place — the constructor itself:

- ``model``       -> ``models.detector.TransPose(**config.model)``
- ``depth``       -> ``models.depth.DepthNetwork(**config.depth)``
- ``depth_loss``  -> ``depth_losses.depth_loss(pred, gt, max_depth, **config.depth_loss)``
- ``matcher``, ``loss`` -> ``losses.detection_loss(..., matcher=..., loss=...)``
- ``data``, ``optimizer``, ``train``, ``refine``, ``eval``: the pipeline, optax, the loop,
  refinement and evaluation settings documented beside each key below.

Overrides use dotted keys, ``--config.train.steps=200``; a mistyped key names the closest valid
keys, and a value of the wrong type names the key and the expected type. Configs are locked: no new
keys can appear after loading. Never pass a ConfigDict into jit: convert a section with
``.to_dict()`` or read the scalars first.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import difflib
import importlib.util
import inspect
import json
import logging
import math
import os
import pathlib
import traceback
from collections.abc import Callable, Sequence
from typing import Any

import ml_collections

from transpose_jax.data.io import DatasetError

log = logging.getLogger(__name__)

PREFIX = "--config."


class ConfigError(ValueError):
    """A config file, key or value that cannot be used; the message names it."""


#: The errors a user's input causes (a config key or value, a checkpoint of other networks, a
#: dataset file or field, a missing or occupied path), each message naming what to fix: the
#: entry points print them as one line and exit with status 2, not with a traceback.
USER_ERRORS = (ConfigError, DatasetError, FileNotFoundError, FileExistsError)


def module_defaults(cls: type) -> dict[str, Any]:
    """Constructor defaults of a flax module (a dataclass), without flax's ``parent``/``name``."""
    out = {}
    for f in dataclasses.fields(cls):
        if f.name in ("parent", "name") or not f.init:
            continue
        if f.default is not dataclasses.MISSING:
            out[f.name] = f.default
        elif f.default_factory is not dataclasses.MISSING:
            out[f.name] = f.default_factory()
    return out


def function_defaults(fn: Callable[..., Any]) -> dict[str, Any]:
    """Keyword-only defaults of a function (how the loss sections mirror their functions)."""
    return {
        name: p.default
        for name, p in inspect.signature(fn).parameters.items()
        if p.kind is inspect.Parameter.KEYWORD_ONLY and p.default is not inspect.Parameter.empty
    }


def default_config() -> ml_collections.ConfigDict:
    """The full default tree; config files start from it and change what they need."""
    from transpose_jax import depth_losses, losses
    from transpose_jax.models import depth, detector, resnet

    c = ml_collections.ConfigDict()
    c.model = module_defaults(detector.TransPose)
    c.depth = module_defaults(depth.DepthNetwork)
    c.depth_loss = function_defaults(depth_losses.depth_loss)
    c.matcher = dict(losses.DEFAULT_MATCHER)
    c.loss = losses.default_loss_config()

    c.data = dict(
        dataset="synthetic",  # synthetic | bop | ycbv | kitti
        root="data/fruit_synthetic",  # dataset folder (synthetic: generated here when missing)
        preset="fruit",  # synthetic preset: fruit | ycbv
        models=None,  # synthetic: a BOP models folder of your own objects, instead of the preset
        num_images=(600, 60, 120),  # synthetic: images in train / val / test
        render_size=(120, 160),  # synthetic: rendered (H, W)
        textures="model",  # synthetic: model (the PLY's texture) | instance (a look per object)
        poses="resting",  # synthetic: resting (stable poses on the table) | uniform (any rotation)
        cues="none",  # synthetic fruit: none (patterns) | natural (+ stems, calyxes, tints)
        regenerate=False,  # synthetic: replace a dataset in root made with other settings
        # synthetic generator options (None = its default; see data/synthetic.generate)
        objects_per_image=None,  # (min, max) objects per image
        images_per_scene=None,  # images per BOP scene folder
        rgb_noise=None,  # std of Gaussian RGB noise, 8-bit levels
        depth_noise=None,  # depth noise std at 1 m (m), growing with z²
        intrinsics=None,  # the camera: (fx, fy, cx, cy) px at render_size, or a camera file
        distance=None,  # (min, max) m from the camera to the table (None: by preset / models)
        backgrounds=None,  # synthetic: a folder of photos the tables wear (None: patterns)
        seed=0,  # synthetic scenes and pipeline order (an int ≥ 0)
        splits=("train", "val", "test"),  # split names for train / validation / test
        image_size=(120, 160),  # network input (H, W); images are resized and K updated
        max_objects=8,  # ground truth padded to this many objects per image
        num_points=500,  # model points per class: ShapeMatch, validation ADD (evaluate: eval.)
        batch_size=8,
        augment=True,  # colour jitter; augment.rotate=DEG turns in plane (training split only)
        min_visib_fract=0.0,  # drop GT objects less visible than this
        # batches queued ahead on background threads: max(prefetch, num_threads), so a value up
        # to num_threads (0 included) queues one batch per worker thread
        prefetch=2,
        num_threads=2,  # loader worker threads (decoding and resizing release the GIL)
        resize_mode="fit",  # fit (keep aspect, pad) | crop (cover, centre crop; objects: fit)
        overflow="keep_most_visible",  # > max_objects: keep the most visible (warns) | error
        object_map=False,  # batches carry obj_map from the visible masks (the coords loss term)
        # Reader options (None = the reader's default); see data/pipeline.build_dataset.
        scenes=None,  # bop: scene ids every split reads (splits of one folder; else 'folder:0-43')
        image_ids=None,  # bop: the test split's (scene, image) pairs, targets JSON or keyframe.txt
        obj_ids=None,  # bop: object ids in class order
        class_names=None,  # bop/ycbv: a list, or a classes.json (bop) / classes.txt (ycbv) path
        box="visible",  # visible | full: which 2D box the patch head learns
        symmetric="ycbv",  # ycbv reader: the protocol's 5 symmetric classes | bop: the toolkit's 8
        symmetric_obj_ids=None,  # bop: obj ids scored and trained as symmetric (None: models_info)
        split_files={},  # ycbv/kitti: split name -> frame list (file or list); set in a config
        # kitti: where data_depth_annotated.zip was unpacked (root/data_depth_annotated, then root)
        depth_root=None,
        depth_source=None,  # kitti: png | velodyne (default: png for raw, velodyne for object)
    )
    c.optimizer = dict(  # optim.make_optimizer: AdamW + schedule + groups (see optim.py)
        lr=1e-4,  # AdamW peak learning rate (paper: 1e-3 decayed; DETR: 1e-4)
        weight_decay=1e-4,  # decoupled, multiplied by the lr (as torch.optim.AdamW)
        warmup_steps=0,  # linear warmup from 0 to lr
        schedule="cosine",  # cosine (to 0 at train.steps) | step | constant
        decay_factor=0.1,  # step schedule: lr multiplier after decay_at
        decay_at=0.66,  # step schedule: fraction of train.steps
        clip_norm=0.1,  # global-norm gradient clipping, per network (0 disables)
        backbone_lr_mult=0.1,  # lr multiplier for parameters matching backbone_patterns
        # regexes searched in parameter paths such as "detector/backbone/layer2_0/conv1/kernel";
        # a pattern that matches no parameter is an error
        backbone_patterns=("backbone/",),
        frozen_patterns=resnet.frozen_param_patterns(),  # stem + layer1 (BN is frozen)
        # > 0: also keep an exponential moving average of the parameters (optim.params_ema),
        # which validation, evaluation, prediction and init_<network> then use; 0: none
        ema_decay=0.0,
    )
    c.train = dict(
        stage="detector",  # detector | depth | both (both: one step on the summed losses)
        steps=1000,  # 0: assemble the init_* networks, calibrate the refinement, no training
        # micro-batches per step (gradient accumulation): the activations of batch_size /
        # accumulate images at a time, one update per batch_size images
        accumulate=1,
        seed=0,  # parameter init and dropout (an int in [0, 2**63))
        log_every=10,  # metrics.jsonl row (average of the interval) and progress bar
        eval_every=200,  # validation loss + ADD(-S) AUC on eval_batches val batches (0 = off)
        eval_batches=4,
        checkpoint_every=200,  # also saved at the end, on Ctrl-C / SIGTERM and on an error
        keep_checkpoints=3,
        plot_every=100,  # redraw plots/loss.png and plots/accuracy.png
        tensorboard=False,  # also write TensorBoard events (tensorboardX, or torch + tensorboard)
        # Start the detector from bin/convert-weights output (DETR or ResNet) or from a training
        # run's folder (its newest checkpoint; the network settings must match).
        init_detector="",
        init_depth="",  # same for the depth network (an ImageNet ResNet fills its backbone)
        calibrate_bn=True,  # networks without init_* weights: frozen BN stats from one batch
        keep_host_memory=True,  # CPU: freed step buffers stay in the process (host_memory.py)
    )
    c.refine = dict(
        window=5,  # depth window (pixels of the depth map) for the robust centre depth; 1 = paper
        w1=-1.0,  # weight of the depth translation t1; < 0 = calibrate on the validation split
        per_class=False,  # calibrate one weight per class
        # translation: eq. 14 on the whole vector; depth: the depths alone, the point on the
        # patch centre's ray at the fused depth (refine.FUSIONS)
        fusion="translation",
    )
    c.eval = dict(
        score_threshold=0.0,  # detections scoring below it count as misses (0: any query counts)
        # ground truth scored: objects at least this visible (0: every one, the YCB-Video
        # protocol; a BOP targets file in data.image_ids already lists the 10 %-visible ones).
        # Not data.min_visib_fract, which filters the training targets.
        min_visib_fract=0.0,
        depth_crop=None,  # Table I over a KITTI crop of the real image: None | garg | eigen
        batch_size=8,
        num_plot_frames=20,
        # model points of ADD / ADD-S; 0: the dataset's own (a YCB-Video points.xyz's 2,620 or
        # 2,621, as its toolbox scores, all cut to 2,620; a BOP reader's 2,048 surface points)
        num_points=0,
        # a run with optimizer.ema_decay > 0: bin/evaluate and bin/predict use the parameters'
        # average (False: the step's own; training's validation always scores the average)
        use_ema=True,
        # see every image through the camera the run trained with (its camera.json), not a
        # resize of it: the networks' depths stay metric for a split of another camera
        virtual_camera=False,
    )
    return c


def load_config(
    path: str | pathlib.Path, overrides: Sequence[str] = ()
) -> ml_collections.ConfigDict:
    """Load ``get_config()`` from a Python file, apply ``key=value`` overrides, and lock it.

    Args:
      path: a config file such as ``configs/fruit_synthetic.py``.
      overrides: ``"train.steps=200"`` or ``"--config.train.steps=200"`` strings.
    Raises:
      ConfigError: the file is missing or has no ``get_config``, or an override is invalid.
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    spec = importlib.util.spec_from_file_location(f"_transpose_config_{path.stem}", path)
    if spec is None or spec.loader is None or path.suffix != ".py":
        hint = "; a run's config.json is read by --workdir alone" if path.suffix == ".json" else ""
        raise ConfigError(f"{path}: not a Python config file (a .py defining get_config()){hint}")
    module = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(module)
        if not hasattr(module, "get_config"):
            raise ConfigError(f"{path}: defines no get_config()")
        config = module.get_config()
    except ConfigError:
        raise
    except Exception as e:  # a syntax error, a value of the wrong type for its key (TypeError)
        raise ConfigError(f"{_file_line(path, e)}: {type(e).__name__}: {e}") from e
    if isinstance(config, ml_collections.FrozenConfigDict):  # overrides need a mutable one
        config = ml_collections.ConfigDict(config)
    if not isinstance(config, ml_collections.ConfigDict):
        raise ConfigError(f"{path}: get_config() returned {type(config).__name__}, not ConfigDict")
    _check_keys(config, default_config(), path)
    for item in overrides:
        apply_override(config, item)
    check_values(config)
    config.lock()
    return config


def load_run_config(
    workdir: str | pathlib.Path, overrides: Sequence[str] = ()
) -> ml_collections.ConfigDict:
    """The config a training run saved (``workdir/config.json``), with overrides, locked.

    The saved values are laid over :func:`default_config`, so the types (tuples, floats) are the
    defaults'; a key the defaults no longer have is an error naming it. A saved config without
    ``data.textures`` (older than that key) rendered per-instance looks and gets ``"instance"``;
    one without ``data.poses`` rendered uniformly random rotations and gets ``"uniform"``. (One
    without ``data.cues`` rendered the fruit without marks: the default, ``"none"``.)
    """
    path = pathlib.Path(workdir) / "config.json"
    if not path.is_file():
        raise ConfigError(f"{path} not found: pass --config, or a --workdir that training wrote")
    try:
        saved = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ConfigError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(saved, dict):
        raise ConfigError(
            f"{path}: expected an object of config sections, got a {type(saved).__name__}"
        )
    config = default_config()
    _lay_over(config, saved, path, "")
    synthetic = config.data.dataset == "synthetic"  # the keys mean nothing for other data
    if synthetic and "textures" not in saved.get("data", {}):
        # Saved before data.textures existed: its synthetic data had per-instance looks.
        config.data.textures = "instance"
    if synthetic and "poses" not in saved.get("data", {}):
        # Saved before data.poses existed: its synthetic objects had uniformly random rotations.
        config.data.poses = "uniform"
    for item in overrides:
        apply_override(config, item)
    check_values(config)
    config.lock()
    return config


def _file_line(path: pathlib.Path, error: BaseException) -> str:
    """``path:line`` of the config file's line that raised ``error`` (``path`` alone if none)."""
    target = path.resolve()
    line = None
    if isinstance(error, SyntaxError) and error.filename:
        if pathlib.Path(error.filename).resolve() == target:
            line = error.lineno
    for frame in traceback.extract_tb(error.__traceback__):
        if pathlib.Path(frame.filename).resolve() == target:
            line = frame.lineno  # the innermost of the file's own frames
    return f"{path}:{line}" if line else str(path)


def _ints(value: Any, n: int | None = None) -> bool:
    return (
        isinstance(value, list | tuple)
        and all(isinstance(v, int) and not isinstance(v, bool) for v in value)
        and (n is None or len(value) == n)
    )


def _number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _finite(value: Any) -> bool:
    """A number that is neither inf nor NaN (``1e400`` parses to inf)."""
    return _number(value) and math.isfinite(value)


def _path(value: Any) -> bool:
    """A non-empty path: a string or an ``os.PathLike`` (``pathlib.Path``)."""
    return isinstance(value, str | os.PathLike) and str(value).strip() != ""


def _numbers(value: Any, n: int) -> bool:
    """A list or tuple of ``n`` ints or floats (not bools)."""
    return (
        isinstance(value, list | tuple)
        and len(value) == n
        and all(isinstance(x, int | float) and not isinstance(x, bool) for x in value)
    )


def _frames(value: Any) -> bool:
    """A ``data.split_files`` entry: a list file's path (or ``'all'``), or the frames listed."""
    return _path(value) or isinstance(value, list | tuple)


def _strings(value: Any) -> bool:
    return isinstance(value, list | tuple) and all(isinstance(v, str) for v in value)


def _augment(value: Any) -> bool:
    if isinstance(value, bool):
        return True
    from transpose_jax.data.augment import DEFAULT_AUGMENT, MAX_ROTATE_DEG

    return hasattr(value, "items") and all(
        k in DEFAULT_AUGMENT and _finite(v) and v >= 0 and (k != "rotate" or v <= MAX_ROTATE_DEG)
        for k, v in value.items()
    )


#: Values whose type or range the defaults cannot show (``None`` defaults, tuples of a fixed
#: length, odd sizes): what each must be, and the test. Checked when a config is loaded, so a bad
#: value fails at once, not in the loader or after minutes of training.
VALUE_CHECKS: dict[str, tuple[str, Callable[[Any], bool]]] = {
    "data.image_size": (
        "(H, W): two positive multiples of 4 (the depth network's stride: its map then covers "
        "the input exactly, as the refinement's eq. 9 scaling and the depth metrics assume)",
        lambda v: _ints(v, 2) and min(v) > 0 and not (v[0] % 4 or v[1] % 4),
    ),
    # the synthetic generator's smallest image (data/synthetic.py)
    "data.render_size": ("(H, W): two ints ≥ 8", lambda v: _ints(v, 2) and min(v) >= 8),
    "data.num_images": (
        "(train, val, test): three ints ≥ 0, train ≥ 1",
        lambda v: _ints(v, 3) and min(v) >= 0 and v[0] >= 1,
    ),
    "data.root": ("a folder path (not empty)", _path),
    "data.batch_size": ("an int ≥ 1", lambda v: _ints([v]) and v >= 1),
    "train.accumulate": ("an int ≥ 1 (micro-batches per step)", lambda v: _ints([v]) and v >= 1),
    "data.splits": (
        "(train, val, test): three split names (a dataset without a test split may name its "
        "validation split twice)",
        lambda v: (
            isinstance(v, list | tuple) and len(v) == 3 and all(isinstance(x, str) and x for x in v)
        ),
    ),
    "data.max_objects": ("an int ≥ 1 (objects per image)", lambda v: _ints([v]) and v >= 1),
    "data.num_points": ("an int ≥ 1 (model points per class)", lambda v: _ints([v]) and v >= 1),
    "data.min_visib_fract": (
        "a fraction in [0, 1] (0.1 keeps the objects at least 10 % visible)",
        lambda v: _number(v) and 0 <= v <= 1,
    ),
    "data.prefetch": (
        "an int ≥ 0 (the loader queues max(prefetch, num_threads) batches: up to num_threads, "
        "0 included, one per worker thread)",
        lambda v: _ints([v]) and v >= 0,
    ),
    "data.num_threads": ("an int ≥ 1", lambda v: _ints([v]) and v >= 1),
    "data.augment": (
        "True, False, or strengths ≥ 0 (finite) named brightness, contrast, saturation, hue, "
        "noise, and rotate (degrees, at most 180)",
        _augment,
    ),
    "data.scenes": ("None or a list of scene ids (ints)", lambda v: v is None or _ints(v)),
    "data.obj_ids": ("None or a list of object ids (ints)", lambda v: v is None or _ints(v)),
    "data.symmetric_obj_ids": (
        "None or a list of object ids (ints)",
        lambda v: v is None or _ints(v),
    ),
    "data.class_names": (
        "None, a list of names or the path of a classes.json (bop) or classes.txt (ycbv)",
        lambda v: (
            v is None
            or isinstance(v, str)
            or (isinstance(v, list | tuple) and all(isinstance(x, str) for x in v))
        ),
    ),
    "data.objects_per_image": (
        "None or (min, max): two ints, 0 ≤ min ≤ max",
        lambda v: v is None or (_ints(v, 2) and 0 <= v[0] <= v[1]),
    ),
    "data.image_ids": (
        "None, a list of (scene_id, im_id) pairs, or the path (as given, or under data.root) of "
        "a BOP targets JSON or a YCB-Video frame list (.txt)",
        lambda v: v is None or _path(v) or isinstance(v, list | tuple),
    ),
    "data.split_files": (
        "split name -> a frame list file (or 'all', kitti) or a list of frames",
        lambda v: hasattr(v, "items") and all(_frames(x) for x in v.values()),
    ),
    "data.depth_root": ("None or a folder path", lambda v: v is None or _path(v)),
    "data.models": (
        "None or the path of a BOP models folder (a string)",
        lambda v: v is None or _path(v),
    ),
    "data.backgrounds": (
        "None or the path of a folder of photos (a string)",
        lambda v: v is None or _path(v),
    ),
    "data.distance": (
        "None or (min, max) metres, 0 < min ≤ max",
        lambda v: v is None or (_numbers(v, 2) and 0 < v[0] <= v[1] < float("inf")),
    ),
    "data.intrinsics": (
        "None (YCB-Video's camera scaled to data.render_size), (fx, fy, cx, cy): four numbers "
        "in pixels of data.render_size, or the path of a camera file (bin/predict --intrinsics)",
        lambda v: v is None or _path(v) or _numbers(v, 4),
    ),
    "data.images_per_scene": ("None or an int ≥ 1", lambda v: v is None or (_ints([v]) and v >= 1)),
    "data.rgb_noise": (
        "None or a number ≥ 0, finite",
        lambda v: v is None or (_finite(v) and v >= 0),
    ),
    "data.depth_noise": (
        "None or a number ≥ 0, finite",
        lambda v: v is None or (_finite(v) and v >= 0),
    ),
    # np.random.default_rng refuses negative seeds, jax.random.key those beyond int64
    "data.seed": ("an int ≥ 0", lambda v: _ints([v]) and v >= 0),
    "train.seed": ("an int in [0, 2**63)", lambda v: _ints([v]) and 0 <= v < 2**63),
    "train.steps": (
        "an int ≥ 1, or 0 to assemble the networks of config.train.init_* without training",
        lambda v: _ints([v]) and v >= 0,
    ),
    "train.keep_checkpoints": ("an int ≥ 1", lambda v: _ints([v]) and v >= 1),
    "train.log_every": ("an int ≥ 1 (steps)", lambda v: _ints([v]) and v >= 1),
    "train.eval_every": ("an int ≥ 0 (steps; 0: no validation)", lambda v: _ints([v]) and v >= 0),
    "train.checkpoint_every": ("an int ≥ 1 (steps)", lambda v: _ints([v]) and v >= 1),
    "train.plot_every": ("an int ≥ 1 (steps)", lambda v: _ints([v]) and v >= 1),
    "optimizer.warmup_steps": ("an int ≥ 0 (steps)", lambda v: _ints([v]) and v >= 0),
    "train.eval_batches": (
        "an int ≥ 1 (validation batches; train.eval_every=0 turns validation off)",
        lambda v: _ints([v]) and v >= 1,
    ),
    "eval.depth_crop": ("None, 'garg' or 'eigen'", lambda v: v in (None, "garg", "eigen")),
    "eval.batch_size": ("an int ≥ 1", lambda v: _ints([v]) and v >= 1),
    "eval.score_threshold": (
        "a score in [0, 1] (detections below it count as misses)",
        lambda v: _number(v) and 0 <= v <= 1,
    ),
    "eval.num_plot_frames": ("an int ≥ 0", lambda v: _ints([v]) and v >= 0),
    "eval.num_points": (
        "an int ≥ 0 (model points of ADD / ADD-S; 0: the dataset's own)",
        lambda v: _ints([v]) and v >= 0,
    ),
    "eval.min_visib_fract": (
        "a fraction in [0, 1] (0 scores every ground-truth object)",
        lambda v: _number(v) and 0 <= v <= 1,
    ),
    # float32 is what the step computes in: 1e39 is inf there, 1e-50 is 0 (the run would not
    # move), both known only after the compile.
    "optimizer.lr": (
        "a learning rate float32 holds, 1e-30 to 3e38",
        lambda v: _finite(v) and 1e-30 <= v <= 3e38,
    ),
    "optimizer.weight_decay": ("a number ≥ 0, finite", lambda v: _finite(v) and v >= 0),
    "optimizer.clip_norm": (
        "a gradient norm ≥ 0, finite (0 disables clipping)",
        lambda v: _finite(v) and v >= 0,
    ),
    "optimizer.backbone_lr_mult": ("a number ≥ 0, finite", lambda v: _finite(v) and v >= 0),
    "optimizer.backbone_patterns": ("a list of regexes (strings)", lambda v: _strings(v)),
    "optimizer.frozen_patterns": ("a list of regexes (strings)", lambda v: _strings(v)),
    "optimizer.ema_decay": (
        "a decay in [0, 1) (0: no average of the parameters)",
        lambda v: _number(v) and 0 <= v < 1,
    ),
    "optimizer.decay_factor": ("a number > 0, finite", lambda v: _finite(v) and v > 0),
    "optimizer.decay_at": (
        "a fraction of train.steps in (0, 1)",
        lambda v: _number(v) and 0 < v < 1,
    ),
    # the sine position encoding gives each image axis d_model / 2 features in sin/cos pairs
    "model.d_model": (
        "a multiple of 4 (the position encoding's d_model / 2 features per image axis come in "
        "sine-cosine pairs)",
        lambda v: _ints([v]) and v % 4 == 0,
    ),
    # matching.match_cost: a negative weight prefers the worse match; NaN or inf fails at the
    # first step, inside jit
    **{
        f"matcher.{name}": ("a cost weight ≥ 0, finite", lambda v: _finite(v) and v >= 0)
        for name in ("cost_class", "cost_bbox", "cost_giou", "cost_pose")
    },
    # losses.detection_loss's options: negative weighs a term's gradient the wrong way (a negative
    # eos_coef zeroes the class loss), inf makes the first step's loss non-finite
    **{
        f"loss.{name}": ("a number ≥ 0, finite", lambda v: _finite(v) and v >= 0)
        for name in ("eos_coef", "sigma_giou", "sigma_l1", "rot_weight")
    },
    "refine.window": (
        "an odd number of pixels ≥ 1 (the window is centred)",
        lambda v: _ints([v]) and v >= 1 and v % 2 == 1,
    ),
    "refine.w1": (
        "a weight in [0, 1], or < 0 (finite) to calibrate it on the validation split",
        lambda v: _finite(v) and v <= 1,
    ),
}


#: Keys that take one of a fixed set of names: the module and the constant that holds them (read
#: when a config is checked, so each list is written once, beside the code that reads the key),
#: and whether None (the reader's default) is allowed.
CHOICES: dict[str, tuple[str, str, bool]] = {
    "data.dataset": ("transpose_jax.data.pipeline", "DATASETS", False),
    "data.preset": ("transpose_jax.data.meshes", "PRESETS", False),
    "data.textures": ("transpose_jax.data.scene", "TEXTURES", False),
    "data.poses": ("transpose_jax.data.synthetic", "POSES", False),
    "data.cues": ("transpose_jax.data.meshes", "CUES", False),
    "data.resize_mode": ("transpose_jax.data.resize", "RESIZE_MODES", False),
    "refine.fusion": ("transpose_jax.refine", "FUSIONS", False),
    "data.overflow": ("transpose_jax.data.pipeline", "OVERFLOW_POLICIES", False),
    "data.box": ("transpose_jax.data.io", "BOX_SOURCES", False),
    "data.symmetric": ("transpose_jax.data.ycbv", "SYMMETRIC_SETS", False),
    "data.depth_source": ("transpose_jax.data.kitti", "SOURCES", True),
    "optimizer.schedule": ("transpose_jax.optim", "SCHEDULES", False),
    "matcher.backend": ("transpose_jax.matching", "BACKENDS", False),
}


def check_values(config: ml_collections.ConfigDict) -> None:
    """Check the :data:`VALUE_CHECKS` and :data:`CHOICES` of ``config``, the networks' own
    settings (``TransPose.check_settings``, ``DepthNetwork.check_settings``), the depth loss's
    weights (``depth_losses.check_weights``), and that a ``coords`` loss weight comes with the
    settings that term reads.

    Raises:
      ConfigError: naming the first key whose value fails, its value and what it must be.
    """
    for key, (module, constant, none_ok) in CHOICES.items():
        section, name = key.split(".")
        value = config[section][name]
        choices = tuple(getattr(importlib.import_module(module), constant))
        if value not in choices and not (none_ok and value is None):
            allowed = ", ".join(repr(c) for c in (*choices, *((None,) if none_ok else ())))
            raise ConfigError(f"config.{key}={value!r}: must be one of {allowed}")
    from transpose_jax.models.depth import DepthNetwork
    from transpose_jax.models.detector import TransPose

    for section, network in (("model", TransPose), ("depth", DepthNetwork)):
        try:
            network(**config[section].to_dict()).check_settings()
        except ValueError as e:
            raise ConfigError(f"config.{section}: {e}") from None
    for key, (what, ok) in VALUE_CHECKS.items():
        section, name = key.split(".")
        value = config[section][name]
        if not ok(value):
            shown = value.to_dict() if isinstance(value, ml_collections.ConfigDict) else value
            raise ConfigError(f"config.{key}={shown!r}: must be {what}")
    lr, mult = config.optimizer.lr, config.optimizer.backbone_lr_mult
    if mult and not 1e-30 <= lr * mult <= 3e38:  # the backbone's rate, in float32 as lr is
        raise ConfigError(
            f"config.optimizer.backbone_lr_mult={mult!r}: times config.optimizer.lr={lr!r} it is "
            f"{lr * mult:g}, outside the 1e-30 to 3e38 float32 holds (0 freezes the backbones)"
        )
    _check_detector_losses(config)
    _check_data_sizes(config)
    if config.data.batch_size % config.train.accumulate:
        raise ConfigError(
            f"config.data.batch_size={config.data.batch_size} must be a multiple of "
            f"config.train.accumulate={config.train.accumulate} (micro-batches per step)"
        )
    from transpose_jax import depth_losses

    try:
        depth_losses.check_weights(**config.depth_loss.to_dict())
    except ValueError as e:
        raise ConfigError(str(e)) from None
    if config.loss.weights.get("coords", 0):
        needed = {"model.rotation_input": "roi", "model.roi_coords": True, "data.object_map": True}
        wrong = [k for k, v in needed.items() if config[k.split(".")[0]][k.split(".")[1]] != v]
        if wrong:
            raise ConfigError(
                f"config.loss.weights.coords={config.loss.weights.coords}: the dense coordinate "
                f"loss needs {', '.join(f'--config.{k}={needed[k]!r}' for k in wrong)} (the "
                "RoI head's coordinate output and the per-pixel object map it is compared with)"
            )


def _stage_networks(config: ml_collections.ConfigDict) -> tuple[str, ...]:
    """The networks ``config.train.stage`` trains (none for an unknown stage, which
    ``train.build_task`` names)."""
    from transpose_jax.train import STAGES

    return STAGES.get(config.train.stage, ())


def _check_detector_losses(config: ml_collections.ConfigDict) -> None:
    """Each ``config.loss.weights`` value a finite number ≥ 0 (the section takes the user's own
    term names, so no default types them); for a stage that trains the detector, not every loss
    weight nor every matching cost 0 (a constant loss, an arbitrary matching)."""
    weights = config.loss.weights
    for name, weight in weights.items():
        if not (_finite(weight) and weight >= 0):
            shown = weight.to_dict() if isinstance(weight, ml_collections.ConfigDict) else weight
            raise ConfigError(
                f"config.loss.weights.{name}={shown!r}: must be a finite weight ≥ 0 (a number; "
                "a negative one ascends its term's gradient)"
            )
    if "detector" not in _stage_networks(config):
        return
    if not any(weights.values()):
        raise ConfigError(
            f"config.loss.weights={weights.to_dict()!r}: no weight above 0, so the detector's "
            "loss would be constant and train nothing"
        )
    from transpose_jax.matching import COST_WEIGHT_KEYS

    if not any(config.matcher[k] for k in COST_WEIGHT_KEYS):
        raise ConfigError(
            f"config.matcher: {', '.join(COST_WEIGHT_KEYS)} are all 0: the Hungarian matching "
            "would pair queries and objects arbitrarily"
        )


def _check_data_sizes(config: ml_collections.ConfigDict) -> None:
    """``data.image_size`` no smaller than the output stride of the backbones the stage runs
    (the ResNet refuses a smaller image inside the networks' first trace), no more queries than
    its feature tokens where ``model.query_selection='encoder'`` picks them, and a synthetic
    dataset's ``data.objects_per_image`` within its preset's classes (each object of an image
    is a distinct class)."""
    from transpose_jax.models.resnet import output_stride

    networks = _stage_networks(config)
    strides = {}
    if "detector" in networks:
        strides["detector"] = output_stride(bool(config.model.dilation))
    if "depth" in networks:
        strides["depth"] = output_stride(False)
    size = tuple(config.data.image_size)
    if strides and min(size) < max(strides.values()):
        stride = max(strides.values())
        names = [n for n, s in strides.items() if s == stride]
        whose = " and ".join(names) + (" networks'" if names[1:] else " network's") + " backbone"
        raise ConfigError(
            f"config.data.image_size={size!r}: H and W must be ≥ {stride}, the output stride "
            f"of the {whose} (config.train.stage={config.train.stage!r})"
        )
    if "detector" in networks and config.model.query_selection == "encoder":
        stride = strides["detector"]
        tokens = math.ceil(size[0] / stride) * math.ceil(size[1] / stride)
        if int(config.model.num_queries) > tokens:
            raise ConfigError(
                f"config.model.num_queries={config.model.num_queries}: more than the {tokens} "
                f"feature tokens of a {size[0]}x{size[1]} input at stride {stride} "
                f"(config.data.image_size, config.model.dilation={config.model.dilation!r}), "
                "from which model.query_selection='encoder' picks the queries; use fewer "
                "queries or a larger image"
            )
    counts = config.data.objects_per_image
    if config.data.dataset == "synthetic" and counts is not None:
        from transpose_jax.data import meshes

        classes = {"fruit": meshes.FRUIT_CLASSES, "ycbv": meshes.YCBV_CLASSES}
        preset = config.data.preset
        if config.data.models is None and preset in classes and counts[1] > len(classes[preset]):
            raise ConfigError(
                f"config.data.objects_per_image={tuple(counts)!r}: at most {len(classes[preset])} "
                f"objects per image, the classes of config.data.preset={preset!r} (each object "
                "of an image is a distinct class)"
            )


#: Sections whose keys are the user's own names (loss terms, split names) or checked where they
#: are read (augmentation strengths), not fixed fields; overrides may add keys to them.
FREE_SECTIONS = ("loss.weights", "data.split_files", "data.augment")


def _check_keys(
    config: ml_collections.ConfigDict, reference: ml_collections.ConfigDict, path: pathlib.Path
) -> None:
    """Refuse keys a config file set that :func:`default_config` does not have (a misspelt key
    would otherwise be carried along unread), suggesting the close ones."""
    known = set(_flat_keys(reference))
    given = _flat_keys(config)
    for key in given:
        if key in known or any(key.startswith(f + ".") for f in FREE_SECTIONS):
            continue
        close = difflib.get_close_matches(key, sorted(known), n=3, cutoff=0.6)
        hint = f"; did you mean {', '.join('config.' + c for c in close)}?" if close else ""
        raise ConfigError(f"{path}: config.{key} is not a config key{hint}")
    missing = [k for k in sorted(known - set(given)) if not any(
        k.startswith(f + ".") for f in FREE_SECTIONS)]  # fmt: skip
    if missing:
        section = missing[0].rsplit(".", 1)[0] if "." in missing[0] else missing[0]
        raise ConfigError(
            f"{path}: config.{missing[0]} is missing ({len(missing)} keys in all): the file "
            f"replaced a section (config.{section} = dict(...)?) or built its config from "
            "nothing; start from default_config() and set keys, or c.<section>.update(...)"
        )


def _lay_over(node: ml_collections.ConfigDict, saved: dict, path: pathlib.Path, where: str) -> None:
    for key, value in saved.items():
        if key not in node and where.rstrip(".") in FREE_SECTIONS:  # the run's own names
            with node.unlocked():
                node[key] = value
            continue
        if key not in node:
            raise ConfigError(f"{path}: config.{where}{key} is not a key of this version")
        current = node[key]
        if isinstance(current, ml_collections.ConfigDict) and current:
            if not isinstance(value, dict):
                raise ConfigError(
                    f"{path}: config.{where}{key} is {value!r}, expected a section (an object)"
                )
            _lay_over(current, value, path, f"{where}{key}.")
            continue
        if isinstance(current, tuple) and isinstance(value, list):
            value = tuple(tuple(v) if isinstance(v, list) else v for v in value)
        elif isinstance(current, float) and isinstance(value, int):
            value = float(value)
        with node.ignore_type():
            node[key] = value


def _flat_keys(config: ml_collections.ConfigDict, prefix: str = "") -> list[str]:
    keys = []
    for k, v in config.items():
        keys.append(prefix + k)
        if isinstance(v, ml_collections.ConfigDict):
            keys.extend(_flat_keys(v, prefix + k + "."))
    return keys


def _none_allowed(key: str) -> bool:
    """Whether ``key`` may be set to None: its :data:`VALUE_CHECKS` entry accepts None, its
    :data:`CHOICES` entry allows None, or (without either) its :func:`default_config` value is
    None — the key's reader takes None as its own default. Any other key's reader expects a
    value of its default's type and would fail later on None."""
    if key in VALUE_CHECKS:
        return bool(VALUE_CHECKS[key][1](None))
    if key in CHOICES:
        return CHOICES[key][2]
    node: Any = default_config()
    for part in key.split("."):
        if not isinstance(node, ml_collections.ConfigDict) or part not in node:
            return False
        node = node[part]
    return node is None


def _parse_value(key: str, raw: str, current: Any) -> Any:
    """Parse ``raw`` into the type of the current value of ``key``.

    ``None`` replaces a value of another type only where :func:`_none_allowed` (so
    ``data.symmetric_obj_ids=None`` undoes a config file's tuple; ``optimizer.frozen_patterns``
    takes ``()`` instead; a text key's other values stay text). A bool is not a number here,
    though Python's bool is an int: ``train.log_every=True`` is refused, not read as 1.
    """
    if current is not None and raw.strip() == "None" and _none_allowed(key):
        return None
    if isinstance(current, bool):
        low = raw.lower()
        if low in ("true", "1", "yes"):
            return True
        if low in ("false", "0", "no"):
            return False
        raise ConfigError(f"config.{key}: expected a bool (true/false), got {raw!r}")
    if isinstance(current, str):
        return raw
    try:
        value = ast.literal_eval(raw)
    except (ValueError, SyntaxError):
        if current is None:
            return raw
        raise ConfigError(f"config.{key}: expected {type(current).__name__}, got {raw!r}") from None
    if value is None and current is not None:
        raise ConfigError(f"config.{key}: expected {type(current).__name__}, got None")
    if isinstance(value, bool) and isinstance(current, int | float):
        raise ConfigError(f"config.{key}: expected {type(current).__name__}, got {raw!r} (bool)")
    if isinstance(current, float) and isinstance(value, int):
        return float(value)
    if isinstance(current, tuple) and isinstance(value, list | tuple):
        return tuple(value)
    if current is not None and not isinstance(value, type(current)):
        raise ConfigError(
            f"config.{key}: expected {type(current).__name__}, got {raw!r} ({type(value).__name__})"
        )
    return value


def apply_override(config: ml_collections.ConfigDict, item: str) -> None:
    """Apply one ``key.path=value`` override in place, with typed parsing and key checking."""
    text = item[len(PREFIX) :] if item.startswith(PREFIX) else item
    if "=" not in text:
        raise ConfigError(f"override {item!r}: expected --config.KEY=VALUE")
    key, raw = text.split("=", 1)
    node = config
    parts = key.split(".")
    free = len(parts) > 1 and ".".join(parts[:-1]) in FREE_SECTIONS  # a new name may join
    for depth, part in enumerate(parts):
        last = depth == len(parts) - 1
        if free and last and isinstance(node, ml_collections.ConfigDict) and part not in node:
            break
        if free and depth == len(parts) - 2 and isinstance(node.get(part), bool):
            # data.augment=True (the default strengths) takes a strength as its own section.
            if not node[part]:
                raise ConfigError(
                    f"config.{key}: config.{'.'.join(parts[:-1])} is False (off); drop the "
                    "override or turn it on"
                )
            with node.ignore_type():
                node[part] = ml_collections.ConfigDict()
        if not isinstance(node, ml_collections.ConfigDict) or part not in node:
            where = ".".join(parts[:depth])
            valid = sorted(node.keys()) if isinstance(node, ml_collections.ConfigDict) else []
            close = difflib.get_close_matches(key, _flat_keys(config), n=3, cutoff=0.5)
            hint = f"; did you mean {', '.join('config.' + c for c in close)}?" if close else ""
            raise ConfigError(
                f"unknown config key config.{key}"
                + (
                    f" (valid keys under config.{where}: {', '.join(valid)})"
                    if where
                    else f" (valid sections: {', '.join(valid)})"
                )
                + hint
            )
        if depth < len(parts) - 1:
            node = node[part]
    current = node[parts[-1]] if parts[-1] in node else None
    if isinstance(current, ml_collections.ConfigDict):
        raise ConfigError(f"config.{key} is a section; override one of its keys")
    value = _parse_value(key, raw, current)
    try:
        if parts[-1] in node:
            node[parts[-1]] = value
        else:  # a new name in a free section; load_config has locked the config by now
            with node.unlocked():
                node[parts[-1]] = value
    except TypeError as e:
        raise ConfigError(f"config.{key}: {e}") from None


def add_arguments(
    parser: argparse.ArgumentParser, *, workdir: bool = True, config_from_run: bool = False
) -> None:
    """Add ``--config``, ``--workdir`` and ``--verbosity`` to an entry point's parser.

    With ``config_from_run`` (evaluate, predict) ``--config`` may be left out: the run's saved
    ``WORKDIR/config.json`` is used.
    """
    parser.add_argument(
        "--config",
        required=not config_from_run,
        help="config file, e.g. configs/fruit_synthetic.py"
        + (" (default: the run's WORKDIR/config.json)" if config_from_run else ""),
    )
    if workdir:
        parser.add_argument(
            "--workdir", required=True, help="run folder: checkpoints, metrics.jsonl, plots, tables"
        )
    parser.add_argument(
        "--verbosity",
        default="info",
        choices=("debug", "info", "warning", "error"),
        help="logging level (default: info)",
    )
    parser.epilog = (
        (parser.epilog or "")
        + " Any config value can be overridden with --config.SECTION.KEY=VALUE,"
        " e.g. --config.train.steps=200."
    )


def parse_args(
    parser: argparse.ArgumentParser, argv: Sequence[str] | None = None
) -> tuple[argparse.Namespace, ml_collections.ConfigDict]:
    """Parse ``argv`` with ``parser`` and the config overrides; returns (args, locked config).

    Errors (an unknown flag, a bad override, a missing config file) exit through ``parser.error``
    with a one-line message naming the flag or key.
    """
    args, rest = parser.parse_known_args(argv)
    overrides, unknown = [], []
    for item in rest:
        (overrides if item.startswith(PREFIX) else unknown).append(item)
    if unknown:
        parser.error(f"unrecognised arguments: {' '.join(unknown)}")
    args.overrides = overrides
    try:
        if args.config is None:
            config = load_run_config(args.workdir, overrides)
        else:
            config = load_config(args.config, overrides)
    except ConfigError as e:
        parser.error(str(e))
    return args, config


def differences_from_run(
    config: ml_collections.ConfigDict, workdir: str | pathlib.Path, overrides: Sequence[str] = ()
) -> list[str]:
    """Where ``config`` differs from the run's saved ``workdir/config.json``, leaving out the
    keys that ``overrides`` set (``--config.KEY=VALUE``: asked for by name).

    ``bin/evaluate`` and ``bin/predict`` log these when ``--config FILE`` is given: a file that
    is not the one the run trained with changes what the networks see (``data.image_size``,
    ``data.resize_mode``, ``refine.*``) without changing a parameter's shape, which only the
    checkpoint's restore would catch.

    Returns:
      ``"KEY: SAVED -> GIVEN"`` per differing leaf, in key order; empty where the run has no
      readable config.json.
    """
    try:
        saved = load_run_config(workdir)
    except ConfigError:
        return []  # the entry point's own load names a missing or damaged config.json
    asked = [item[len(PREFIX) :].split("=", 1)[0] for item in overrides]
    given, kept = config.to_dict(), saved.to_dict()

    def walk(a: Any, b: Any, key: str) -> list[str]:
        if any(key == k or key.startswith(k + ".") for k in asked):
            return []
        if isinstance(a, dict) and isinstance(b, dict):
            return [d for k in sorted(set(a) | set(b))
                    for d in walk(a.get(k), b.get(k), f"{key}.{k}" if key else k)]  # fmt: skip
        same = a == b or (isinstance(a, tuple | list) and isinstance(b, tuple | list)
                          and list(a) == list(b))  # fmt: skip
        return [] if same else [f"{key}: {b!r} -> {a!r}"]

    return walk(given, kept, "")


def warn_if_run_differs(args: argparse.Namespace, config: ml_collections.ConfigDict) -> None:
    """Log a warning naming each key where ``--config FILE`` (``args.config``) differs from the
    run's saved config beyond the ``--config.KEY=VALUE`` overrides (:func:`differences_from_run`);
    nothing without ``--config``, where the saved config is used."""
    if getattr(args, "config", None) is None:
        return
    diffs = differences_from_run(config, args.workdir, getattr(args, "overrides", ()))
    if diffs:
        shown = "; ".join(diffs[:8]) + (f"; and {len(diffs) - 8} more" if len(diffs) > 8 else "")
        log.warning("--config %s differs from the run's %s in %d keys (saved -> used): %s. "
                    "Leave --config out to use the run's own", args.config,
                    pathlib.Path(args.workdir) / "config.json", len(diffs), shown)  # fmt: skip
