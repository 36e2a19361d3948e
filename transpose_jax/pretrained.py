"""Starting networks from pretrained weights: ``config.train.init_<network>``.

Two sources fill a network of a fresh :class:`~transpose_jax.train.TrainState`:

- a folder of converted PyTorch weights (``bin/convert-weights``, :mod:`transpose_jax.convert`):
  a ``TransPose`` (DETR) checkpoint for the detector, or an ImageNet ``ResNet`` that fills the
  ``backbone`` of either network;
- another training run's folder (its ``--workdir``): the network of its newest checkpoint, which
  is how a ``detector`` run and a ``depth`` run, trained apart as in the paper, are assembled
  into one ``both`` run (``train.steps=0``).

Whatever does not fit is refused before anything is written, as a ``ConfigError`` naming
``config.train.init_<network>``, the tensor, both shapes and the setting or the
``bin/convert-weights`` flag to change.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import pathlib
from collections.abc import Collection, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import flax.linen as nn
import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from transpose_jax import config as config_lib
from transpose_jax import optim, run_files
from transpose_jax.checkpoint import Checkpointer

if TYPE_CHECKING:
    from transpose_jax.train import Task, TrainState

log = logging.getLogger(__name__)


#: Conversion settings that leave every tensor's shape alone but change what it computes.
SHAPELESS_SETTINGS = ("num_heads", "dilation", "pre_norm")


def _check_conversion_settings(path: str, meta: Mapping[str, Any], module: Any, name: str) -> None:
    """Refuse converted DETR weights whose head count, DC5 dilation or norm placement differ from
    the detector they are loaded into: the shapes agree, the features would not. (An ImageNet
    ResNet serves a backbone with or without DC5, as DETR-DC5 starts from it.)"""
    if meta.get("model") != "TransPose":
        return
    section = "model" if name == "detector" else "depth"
    for key in SHAPELESS_SETTINGS:
        if key not in meta.get("kwargs", {}) or not hasattr(module, key):
            continue
        converted, configured = meta["kwargs"][key], getattr(module, key)
        if converted != configured:
            raise config_lib.ConfigError(
                f"config.train.init_{name}={path!r}: the weights were converted with "
                f"{key}={converted!r}, but "
                f"config.{section}.{key}={configured!r}; set --config.{section}.{key}="
                f"{converted!r} (or convert them again)"
            )


#: Network settings that change no tensor and no inference result (compute precision, the
#: training's dropout, flax's own fields).
COMPUTE_ONLY_SETTINGS = ("dtype", "dropout", "parent", "name")


def _run_variables(
    path: str, name: str, module: nn.Module, task: Task, class_names: Sequence[str] | None
) -> tuple[dict[str, Any], int]:
    """The ``name`` network of the training run in folder ``path`` (its newest checkpoint) as
    ``(variables, step)``, refused when that run built it with other settings than ``module``
    (a network loads only into the function it was trained as: ``model.rotation_frame``, say,
    changes what the same tensors mean) or, for a detector, for other classes than
    ``class_names`` (in order). Another ``data.image_size`` is warned about."""
    from transpose_jax.train import build_modules

    where = f"config.train.init_{name}={path!r}"
    ckpt = Checkpointer(pathlib.Path(path) / "checkpoints", keep=1000, async_save=False,
                        read_only=True)  # fmt: skip
    try:
        if ckpt.latest_step() is None:
            raise config_lib.ConfigError(
                f"{where}: that run has no checkpoint yet (it stopped before its first save?)"
            )
    finally:
        ckpt.close()
    run_config = config_lib.load_run_config(path)
    source = build_modules(run_config).get(name)
    if source is None:
        raise config_lib.ConfigError(
            f"config.train.init_{name}={path!r}: that run trained no {name} network "
            f"(its config.train.stage={run_config.train.stage!r})"
        )
    if type(source) is type(module):  # a task of your own modules is checked by its shapes
        section = "model" if name == "detector" else "depth"
        differ = [
            f.name
            for f in dataclasses.fields(module)
            if f.name not in COMPUTE_ONLY_SETTINGS
            and json.dumps(getattr(module, f.name), default=str)
            != json.dumps(getattr(source, f.name), default=str)
        ]
        if differ:
            raise config_lib.ConfigError(
                f"config.train.init_{name}={path!r}: that run's {name} network has "
                + ", ".join(f"config.{section}.{k}={getattr(source, k)!r}" for k in differ)
                + " where this config has "
                + ", ".join(repr(getattr(module, k)) for k in differ)
                + f"; set them to the run's values (its {pathlib.Path(path) / 'config.json'})"
            )
    if name == "detector" and class_names is not None:
        saved = pathlib.Path(path) / run_files.MODEL_INFO_FILE
        if saved.is_file():
            names = list(run_files.load_model_info(path)["names"])
            if names != list(class_names):
                raise config_lib.ConfigError(
                    f"{where}: that run's detector was trained on the classes {names} "
                    f"({saved}), this config's data has {list(class_names)}: the class outputs "
                    "would be mislabelled (same objects, same order: data.obj_ids / "
                    "data.class_names)"
                )
    trained_size = tuple(int(v) for v in run_config.data.image_size)
    if trained_size != tuple(task.image_size):
        log.warning("%s: that run trained at data.image_size=%s, this config has %s", where,
                    trained_size, tuple(task.image_size))  # fmt: skip
    try:
        networks, restored = run_files.restore_networks(run_config, path)
    except (FileNotFoundError, ValueError) as e:  # CheckpointMismatch is a ValueError
        raise config_lib.ConfigError(f"{where}: {e}") from None
    return networks[name], restored.step


#: ``bin/convert-weights`` flags of the detector settings a DETR checkpoint does not store.
CONVERT_FLAGS = {
    "num_classes": "--num-classes",
    "num_queries": "--num-queries",
    "rotation": "--rotation",
    "translation": "--translation",
}
#: The head each of those settings shapes: a setting whose head the weights re-initialised
#: (``model.json`` ``reinitialised``) does not matter, that head is not loaded.
CONVERT_HEADS = {
    "num_classes": "class_embed",
    "num_queries": "query_embed",
    "rotation": "rotation_embed",
    "translation": "translation_embed",
}


def _pretrained_hint(
    meta: Mapping[str, Any],
    module: nn.Module,
    name: str,
    path: tuple[str, ...],
    fresh: Collection[str] = (),
) -> str:
    """What to change when pretrained weights do not fit the ``name`` network: the settings in
    which ``meta`` (a ``model.json``) and ``module`` differ, with the config key or
    ``bin/convert-weights`` flag, leaving out those that only shape a head of ``fresh`` (the
    re-initialised tensors); else a hint from the tensor's path ``path``."""
    section = "model" if name == "detector" else "depth"
    fresh_heads = {entry.split("/")[1] for entry in fresh if entry.count("/") >= 1}
    kwargs = {k: v for k, v in (meta.get("kwargs") or {}).items()
              if CONVERT_HEADS.get(k) not in fresh_heads}  # fmt: skip
    resnet = meta.get("model") == "ResNet"
    pairs = {"depth": "backbone_depth", "width": "backbone_width"} if resnet else {
        k: k for k in kwargs}  # fmt: skip
    hints = []
    for key, field in pairs.items():
        if key not in kwargs or not hasattr(module, field) or field in COMPUTE_ONLY_SETTINGS:
            continue
        converted, configured = kwargs[key], getattr(module, field)
        if converted == configured:
            continue
        if key in CONVERT_FLAGS:
            hints.append(
                f"they were converted with {CONVERT_FLAGS[key]} {converted}, config.{section}."
                f"{field}={configured!r}: convert them again with bin/convert-weights "
                f"{CONVERT_FLAGS[key]} {configured} (or set --config.{section}.{field}="
                f"{converted!r})"
            )
        else:
            what = "ResNet" if resnet else "checkpoint"
            hints.append(
                f"the converted {what} has {key}={converted!r}, config.{section}.{field}="
                f"{configured!r}: set --config.{section}.{field}={converted!r}, or convert a "
                f"{what} of {field}={configured!r}"
            )
    if hints:
        return "; ".join(hints)
    if not str(meta.get("model", "")).startswith(("ResNet", "TransPose")):  # a run's network
        return f"train the source run with this config's config.{section}.* settings"
    top = path[0] if path else ""
    if top == "class_embed" and hasattr(module, "num_classes"):
        return (
            f"config.{section}.num_classes={module.num_classes}: convert them with "
            f"bin/convert-weights --num-classes {module.num_classes}"
        )
    if top == "query_embed" and hasattr(module, "num_queries"):
        return (
            f"config.{section}.num_queries={module.num_queries}: convert them with "
            f"bin/convert-weights --num-queries {module.num_queries}"
        )
    if top == "backbone" and hasattr(module, "backbone_width"):
        return (
            f"this config's backbone is config.{section}.backbone_depth="
            f"{module.backbone_depth}, config.{section}.backbone_width={module.backbone_width}: "
            "set them to the converted ResNet's, or convert a ResNet of that size"
        )
    return f"convert them with the sizes of config.{section}.*"


def _check_converted_values(variables: Mapping[str, Any], where: str) -> None:
    """A converted folder fills something and holds finite values: bin/convert-weights refuses
    NaN, so a NaN here is a file damaged or edited since (it would reach every prediction).

    Raises:
      ConfigError: naming ``where`` and the first tensors at fault.
    """
    from flax import traverse_util

    flat = {
        "/".join((collection, *key)): value
        for collection in ("params", "batch_stats")
        for key, value in traverse_util.flatten_dict(variables.get(collection) or {}).items()
    }
    if not flat:
        raise config_lib.ConfigError(
            f"{where}: the converted weights hold no tensor; convert them again "
            "(bin/convert-weights)"
        )
    bad = [k for k, v in flat.items() if not np.isfinite(np.asarray(v, np.float64)).all()]
    if bad:
        raise config_lib.ConfigError(
            f"{where}: NaN or inf in {len(bad)} converted tensor(s), first {', '.join(bad[:3])}: "
            "the file is damaged; convert the weights again (bin/convert-weights)"
        )


def load_pretrained(
    state: TrainState,
    paths: Mapping[str, str],
    task: Task,
    mesh: Mesh,
    *,
    class_names: Sequence[str] | None = None,
    complete: bool = False,
) -> TrainState:
    """Overwrite a fresh state's networks with pretrained ones.

    The tensors a converted folder's ``model.json`` lists as ``reinitialised`` (heads
    ``bin/convert-weights`` found missing or mis-shaped in the checkpoint, such as the pose
    heads of a DETR) are not loaded: random either way, the network keeps its own
    initialisation, made for this config (``model.rotation_input='roi'``'s wider
    ``rotation_embed``, ``model.translation``'s bias). The log counts them, and ``complete``
    refuses them.

    Weights that hold some tensors of a top-level module (``backbone``, ``transformer``, a head)
    must hold all of it: a ResNet-50 into a ResNet-101 backbone, or a DETR of fewer decoder
    layers, would leave the rest random with the same tensor names and shapes.

    Args:
      state: from :func:`init_state`.
      paths: network name -> a training run's folder (the network of its newest checkpoint,
        trained with the same network settings: the detector of a ``detector`` run and the
        depth network of a ``depth`` run make a ``both`` run), or a folder written by
        ``convert.save_variables`` (``bin/convert-weights``): a ``TransPose`` (DETR) for the
        detector, or a ``ResNet`` (ImageNet), which fills the network's ``backbone``. Empty
        strings are skipped.
      class_names: the classes the detector will be trained or scored on, in order; a run's
        detector trained on others is refused.
      complete: every tensor of each network named must be loaded (``train.steps=0``, which
        trains nothing: a ResNet's backbone alone would leave random heads).
    Raises:
      FileNotFoundError: a folder that is neither a run nor holds converted weights.
      ConfigError: naming ``config.train.init_<name>``: a converted tensor with no counterpart
        or another shape (its path, both shapes and the setting or ``bin/convert-weights`` flag
        to change), a top-level module filled in part (the first tensors left out),
        unreadable converted files, a run without that network or checkpoint,
        trained with other network settings or classes; with ``complete``, a network left
        partly at its initialisation (re-initialised heads named).
    """
    from flax import traverse_util

    from transpose_jax import convert

    params = jax.device_get(state.params)
    batch_stats = jax.device_get(state.batch_stats)
    for name, path in paths.items():
        if not path:
            continue
        where = f"config.train.init_{name}={path!r}"
        if name not in params:
            raise config_lib.ConfigError(f"{where}: the stage trains no {name} network")
        if pathlib.Path(path).is_file():
            given = pathlib.Path(path)
            hint = (f"give its folder, {given.parent}" if given.name in (convert.VARIABLES_FILE,
                    convert.META_FILE) else "convert it first: bin/convert-weights FILE FOLDER, "
                    "then name FOLDER")  # fmt: skip
            raise config_lib.ConfigError(
                f"{where}: a file; this takes a folder (a training run's --workdir, or the output "
                f"folder of bin/convert-weights): {hint}"
            )
        if not pathlib.Path(path).is_dir():
            raise FileNotFoundError(
                f"{where}: no such folder (a training run's --workdir, or the output folder of "
                "bin/convert-weights)"
            )
        if any((pathlib.Path(path) / f).exists() for f in ("checkpoints", "config.json")):
            variables, run_step = _run_variables(path, name, task.modules[name], task,
                                                 class_names)  # fmt: skip
            meta = {"model": f"the run's step {run_step}"}
        else:
            folder = pathlib.Path(path)
            if not (folder / convert.VARIABLES_FILE).is_file():
                inside = next((p for p in folder.parents if (p / "config.json").is_file()), None)
                hint = (f"; {inside} is the run folder it lies in" if inside is not None
                        else "")  # fmt: skip
                raise config_lib.ConfigError(
                    f"{where}: neither a training run's --workdir (no checkpoints/ or "
                    f"config.json) nor a bin/convert-weights output (no {convert.VARIABLES_FILE})"
                    f"{hint}"
                )
            try:
                variables, meta = convert.load_variables(path)
            except (convert.ConversionError, FileNotFoundError) as e:
                raise config_lib.ConfigError(f"{where}: {e}") from None
            _check_conversion_settings(path, meta, task.modules[name], name)
            _check_converted_values(variables, where)
            if meta.get("model") == "TransPose" and name != "detector":
                raise config_lib.ConfigError(
                    f"{where}: a converted DETR (TransPose) fits the detector only "
                    "(config.train.init_detector); the depth network takes a converted ResNet"
                )
            selection = getattr(task.modules[name], "query_selection", "learned")
            if meta.get("model") == "TransPose" and selection != "learned":
                raise config_lib.ConfigError(
                    f"{where}: DETR weights need --config.model.query_selection=learned: with "
                    f"{selection!r} the queries come from the encoder, whose selection layers "
                    "DETR does not have (they would stay random) and its query_embed unused"
                )
        prefix = ("backbone",) if meta.get("model") == "ResNet" else ()
        fresh = set(meta.get("reinitialised") or ())  # "params/rotation_embed/...": not loaded
        module = task.modules[name]
        targets = {"params": traverse_util.flatten_dict(params[name]),
                   "batch_stats": traverse_util.flatten_dict(batch_stats[name])}  # fmt: skip
        filled: set[tuple[str, ...]] = set()  # (collection, *path) of the tensors loaded
        reinitialised = []
        for collection, flat_target in targets.items():
            for key, value in traverse_util.flatten_dict(variables.get(collection, {})).items():
                full = prefix + key
                if "/".join((collection, *key)) in fresh:  # random: this network keeps its own
                    reinitialised.append(full[0])
                    continue
                if full not in flat_target:
                    hint = _pretrained_hint(meta, module, name, full, fresh)
                    if full[0] == "query_embed":
                        hint = "DETR weights need --config.model.query_selection=learned"
                    raise config_lib.ConfigError(
                        f"{where}: {collection}/{'/'.join(full)} has no counterpart in the {name} "
                        f"network of this config ({hint})"
                    )
                if np.shape(value) != np.shape(flat_target[full]):
                    raise config_lib.ConfigError(
                        f"{where}: {collection}/{'/'.join(full)} is {np.shape(value)} in those "
                        f"weights, {np.shape(flat_target[full])} in the {name} network of this "
                        f"config: {_pretrained_hint(meta, module, name, full, fresh)}"
                    )
                flat_target[full] = np.asarray(value, np.float32)
                filled.add((collection, *full))
        provided = {k[1] for k in filled}  # the modules the weights fill must be filled whole
        absent = sorted(
            ((c, *k) for c, flat in targets.items() for k in flat
             if k[0] in provided and (c, *k) not in filled),
            key=lambda k: (k[0] != "params", k),
        )  # fmt: skip
        if absent:
            more = f" and {len(absent) - 3} more" if len(absent) > 3 else ""
            parts = ", ".join(sorted({k[1] for k in absent}))
            hint = _pretrained_hint(meta, module, name, absent[0][1:], fresh)
            raise config_lib.ConfigError(
                f"{where}: those weights fill the {name} network's {parts} only in part: "
                f"{', '.join('/'.join(k) for k in absent[:3])}{more} would stay at this "
                f"config's initialisation ({hint})"
            )
        for collection, flat_target in targets.items():
            unflat = traverse_util.unflatten_dict(flat_target)
            (params if collection == "params" else batch_stats)[name] = unflat
        loaded = len(filled)
        total = len(jax.tree.leaves((params[name], batch_stats[name])))
        heads = ", ".join(sorted(set(reinitialised)))
        fresh_note = (
            f" ({len(reinitialised)} more, of {heads}, were re-initialised by bin/convert-weights: "
            "model.json 'reinitialised')"
            if reinitialised
            else ""
        )
        if complete and loaded < total:
            raise config_lib.ConfigError(
                f"config.train.init_{name}={path!r} fills {loaded} of the {name} network's "
                f"{total} tensors{fresh_note}, and config.train.steps=0 trains none: name a "
                "training run's folder, or train the rest (train.steps >= 1)"
            )
        log.info("%s: %d of %d tensors loaded from %s (%s)%s", name, loaded, total, path,
                 meta.get("model"), fresh_note)  # fmt: skip
    sharding = NamedSharding(mesh, P())
    params, batch_stats = jax.device_put((params, batch_stats), sharding)
    opt_state = optim.restart_params_ema(state.opt_state, params)  # averaged from the weights
    return state.replace(params=params, batch_stats=batch_stats, opt_state=opt_state)
